"""``fep bench train``: the seconds and memory of training steps on random data."""

import resource
import time

import torch

from fep_language_robot.core.language import T_WORDS
from fep_language_robot.device import pick_device
from fep_language_robot.model.config import cpu_bf16_units, product_dtype
from fep_language_robot.model.network import Model
from fep_language_robot.training.step import TrainState, make_optimizers, train_step
from fep_language_robot.training.table import init_table


def peak_memory_mb(device):
    """Return the peak memory of this process in MiB (GPU memory on CUDA, else peak RSS)."""
    if device.type == 'cuda':
        return torch.cuda.max_memory_allocated(device) / 2 ** 20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def bench_train(cfg, batch, steps=3, seed=0):
    """Time ``steps`` training steps (after one warm-up) at ``batch``; return the figures."""
    if batch < 1 or steps < 1:
        raise ValueError('batch and steps must be at least 1')
    device = pick_device(local_rank=0)
    if cfg.num_threads > 0:
        torch.set_num_threads(cfg.num_threads)
    torch.manual_seed(seed)
    model = Model(cfg).to(device)
    g = torch.Generator().manual_seed(seed)
    frames = torch.randint(0, 256, (batch, cfg.T, 3, cfg.image_size, cfg.image_size),
                           generator=g, dtype=torch.uint8).to(device)
    joints = torch.rand(batch, cfg.T, cfg.n_joints, generator=g).to(device)
    words = torch.randint(0, 14, (batch, T_WORDS), generator=g).to(device)
    codes = model.proprio.code.encode(joints)
    table = {k: v.to(device) for k, v in init_table(cfg, batch, seed).items()}
    optimizer, table_opt = make_optimizers(cfg, model, table)
    state = TrainState(cfg=cfg, model=model, ddp_model=model, optimizer=optimizer,
                       table_opt=table_opt, table=table, frames=frames,
                       joints=joints, codes=codes, words=words, seed=seed)
    rows = torch.arange(batch)
    epoch = max(cfg.T_epochs, cfg.obs_ratio_epochs)     # after every curriculum: whole sequences
    times = []
    for i in range(steps + 1):
        if device.type == 'cuda':
            torch.cuda.synchronize(device)
        t0 = time.perf_counter()
        train_step(state, rows, epoch, i, True)
        if device.type == 'cuda':
            torch.cuda.synchronize(device)
        times.append(time.perf_counter() - t0)
    step_s = sum(times[1:]) / steps
    return {'batch': batch, 'steps': steps, 'seconds_per_step': round(step_s, 4),
            'seconds_per_sequence': round(step_s / batch, 4),
            'peak_memory_mb': round(peak_memory_mb(device), 1), 'device': str(device),
            'threads': torch.get_num_threads(), 'torch': torch.__version__,
            'params': sum(p.numel() for p in model.parameters()), 'T': cfg.T_at(epoch),
            'product_dtype': product_dtype(cfg), 'compile': cfg.compile,
            'cpu_bf16_units': cpu_bf16_units()}


def format_bench(r):
    """Return the text line of ``fep bench train``."""
    return (f'batch {r["batch"]}: {r["seconds_per_step"]:.3f} s/step, '
            f'{r["seconds_per_sequence"]:.4f} s/sequence, peak memory {r["peak_memory_mb"]:.0f} '
            f'MiB ({r["device"]}, {r["threads"]} threads, torch {r["torch"]}, '
            f'{r["params"]:,} parameters, T = {r["T"]}, {r["product_dtype"]} step products'
            f'{", compiled" if r["compile"] else ""})')
