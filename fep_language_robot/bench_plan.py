"""``fep bench plan``: seconds per plan and peak memory of the active-inference planner.

A randomly initialised model of a preset (no checkpoint needed: the cost of a plan does not
depend on the weights) plans one goal from a synthetic first observation with the planner's
defaults (5 samples x 50 iterations, one batch).  One short warm-up plan (1 iteration) runs
first, so that one-off allocations and kernel selection are not counted; then ``repeats`` whole
plans are timed.  Peak memory: the process's peak resident set on CPU (``ru_maxrss``, which
includes the model and the Python runtime), the peak CUDA allocation on a GPU.
"""

import os
import platform
import resource
import sys
import time

import numpy as np

BENCH_GOAL = 'put red on green .'
BENCH_SEED = 0


def bench(preset='cpu', device='auto', iterations=None, samples=None, repeats=1, threads=None,
          overrides=None):
    """Time whole plans of a random model of ``preset``; return the figures as a dict."""
    import torch

    from fep_language_robot.inference import (DEFAULT_ITERATIONS, DEFAULT_SAMPLES, Planner,
                                              pick_device)
    from fep_language_robot.joints import JOINT_LIMITS
    from fep_language_robot.model.config import load_config
    from fep_language_robot.model.network import Model

    cfg = load_config(preset, overrides)
    torch.manual_seed(BENCH_SEED)
    model = Model(cfg)
    dev = pick_device(device)
    iterations = iterations or DEFAULT_ITERATIONS
    samples = samples or DEFAULT_SAMPLES
    opts = dict(model=model, joint_ranges=JOINT_LIMITS, device=str(dev), samples=samples,
                seed=BENCH_SEED, threads=threads)
    rng = np.random.default_rng(BENCH_SEED)
    frame0 = rng.integers(0, 256, (1, cfg.image_size, cfg.image_size, 3), dtype=np.uint8)
    q0 = JOINT_LIMITS.mean(axis=1)[None]
    Planner(iterations=1, **opts).plan([BENCH_GOAL], frame0, q0)
    planner = Planner(iterations=iterations, **opts)
    if dev.type == 'cuda':
        torch.cuda.synchronize(dev)
        torch.cuda.reset_peak_memory_stats(dev)
    times = []
    for _ in range(int(repeats)):
        t = time.perf_counter()
        plan = planner.plan([BENCH_GOAL], frame0, q0)[0]
        if dev.type == 'cuda':
            torch.cuda.synchronize(dev)
        times.append(time.perf_counter() - t)
    seconds = float(np.median(times))
    if dev.type == 'cuda':
        peak_mb = torch.cuda.max_memory_allocated(dev) / 2 ** 20
        memory = 'peak CUDA allocation'
        name = torch.cuda.get_device_name(dev)
    else:
        peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        memory = 'peak resident set of the process'
        name = platform.processor() or platform.machine()
    return {'preset': preset, 'device': str(dev), 'device_name': name,
            'threads': torch.get_num_threads() if dev.type == 'cpu' else None,
            'parameters': sum(p.numel() for p in model.parameters()),
            'iterations': iterations, 'samples': samples, 'goals': 1, 'repeats': int(repeats),
            'seconds_per_plan': round(seconds, 3),
            'seconds_per_iteration': round(seconds / iterations, 4),
            'all_seconds': [round(s, 3) for s in times],
            'peak_memory_mb': round(peak_mb, 1), 'memory': memory,
            'loss': round(plan.loss, 4), 'torch': torch.__version__,
            'python': sys.version.split()[0], 'cpus': os.cpu_count(),
            'load_average': [round(x, 2) for x in os.getloadavg()]}


def format_result(r):
    """Return the one-line summary printed by ``fep bench plan``."""
    return (f'{r["preset"]} preset ({r["parameters"] / 1e6:.2f} M parameters) on '
            f'{r["device"]} ({r["device_name"]}, threads {r["threads"]}): '
            f'{r["seconds_per_plan"]:.2f} s per plan ({r["samples"]} samples x '
            f'{r["iterations"]} iterations, {r["seconds_per_iteration"] * 1000:.1f} ms per '
            f'iteration), {r["memory"]} {r["peak_memory_mb"]:.0f} MB; load average '
            f'{r["load_average"][0]}')
