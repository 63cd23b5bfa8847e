"""Stateless randomness of training: the same (seed, epoch, step) gives the same draw anywhere.

The order of epoch e comes from a generator seeded with (seed, e) and the posterior noise of
step i of epoch e from one seeded with (seed, e, i), fresh at every step; so ``--resume``
repeats an uninterrupted run exactly, and DDP ranks draw the same noise for a sequence as a
single process would.
"""

import math

import torch

from fep_language_robot.training.checks import TrainError

MIX = 1000003  # seed mixing for the stateless generators


def epoch_batches(n, batch_size, seed, epoch, world):
    """Return the global batches (index tensors) of an epoch: a seeded shuffle split evenly."""
    g = torch.Generator().manual_seed(seed * MIX + 7919 * (epoch + 1))
    perm = torch.randperm(n, generator=g)
    n_batches = math.ceil(n / batch_size)
    batches = list(torch.tensor_split(perm, n_batches))
    if min(len(b) for b in batches) < world:
        raise TrainError(f'batches of {min(len(b) for b in batches)} sequences cannot be split '
                         f'over {world} processes: use more sequences or a larger batch_size')
    return batches


def step_noise(cfg, batch, seed, epoch, step):
    """Return the posterior noise (batch, S, z) of one training step (stateless, seeded)."""
    g = torch.Generator().manual_seed(seed * MIX * MIX + epoch * MIX + step + 3)
    return torch.randn(batch, cfg.steps, cfg.z_dim, generator=g)
