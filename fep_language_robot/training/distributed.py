"""Distributed training (``torchrun``): the process's place, DDP and the gradient all-reduces.

Every rank holds the whole table and the same model; each global batch is split over the ranks;
DDP averages the weight gradients, the table gradients of the batch rows are summed across
ranks with one all-reduce, and every rank applies the same update, so the tables stay identical.
"""

import os

import torch
import torch.distributed as dist


def dist_env():
    """Return (rank, world size, local rank) from torchrun's environment (single process: 0, 1)."""
    world = int(os.environ.get('WORLD_SIZE', '1'))
    if world <= 1:
        return 0, 1, 0
    return int(os.environ['RANK']), world, int(os.environ.get('LOCAL_RANK', '0'))


def init_distributed(world):
    """Start the process group of a distributed run (nccl on GPUs, else gloo); once."""
    if world > 1 and not dist.is_initialized():
        dist.init_process_group('nccl' if torch.cuda.is_available() else 'gloo')


def wrap_model(model, world, device):
    """Return ``model`` wrapped in DistributedDataParallel for a distributed run, else itself."""
    if world <= 1:
        return model
    return torch.nn.parallel.DistributedDataParallel(
        model, device_ids=[device.index] if device.type == 'cuda' else None)


def mean_over_ranks(flat, world):
    """All-reduce a flat tensor in place to its mean over the ranks (nothing for one process)."""
    if world > 1:
        dist.all_reduce(flat)
        flat /= world
    return flat
