"""``fep bench plan``: seconds per plan and peak memory of the planner, and a quality check.

Timing (``bench``): a randomly initialised model of a preset (or a checkpoint's model with
``checkpoint``) plans one goal from a synthetic first observation, 5 samples per iteration in one
batch, with the planner's defaults (``inference``: start from the model's prior and the trained
PBs, stop when L^g has stopped improving, at most 50 iterations).  ``compare`` also times the
settings of the planner before the speed work (``OLD``: A = 0, PB = 0, all 50 iterations), each
timed plan of one alternating with one of the other in the same process, so that both see the
same load.  One short warm-up plan (1 iteration) runs first, so that one-off allocations and
kernel selection are not counted.  Besides wall time the process's CPU time is reported
(``time.process_time``, all threads): on a CPU shared with other jobs it counts the work, not
the waiting.  Peak memory: the process's peak resident set on CPU
(``ru_maxrss``, which includes the model and the Python runtime), the peak CUDA allocation on a
GPU.

Quality (``quality``): a fixed set of scenes, every ``stride``-th demo of a bag (default
``bags/sample``: 40 demos, one per cell), each laid out again in the simulator, planned from its
first observation with a trained checkpoint (default the shipped one) with the old and the new
settings, all goals of a setting in one batch, and each plan executed in its scene as ``fep
evaluate`` does; for each setting the mean best L^g, its terms, task success, the
proprioceptive error of the plan against the demonstrator's joints of the same scene (mean
absolute error of normalised joints, steps 1..T-1, as ``fep evaluate``), the iterations run and
the seconds; optionally the same for descriptions of those demos (accuracy of the inferred
sentence).
"""

import os
import platform
import resource
import sys
import time

import numpy as np
import torch

from fep_language_robot.core.joints import JOINT_LIMITS
from fep_language_robot.device import pick_device
from fep_language_robot.evaluate import bag_scenes, execute, observe_start, proprio_error
from fep_language_robot.inference import (DEFAULT_ITERATIONS, DEFAULT_REPLAN_ITERATIONS,
                                          DEFAULT_SAMPLES, Describer, Planner)
from fep_language_robot.model.config import load_config
from fep_language_robot.model.network import Model
from fep_sim_bridge.dataset import DemoRunner

BENCH_GOAL = 'put red on green .'
BENCH_SEED = 0
# The planner's settings before the speed work: zeros to start, every iteration run.
OLD = {'start': 'zero', 'patience': 0}
SETTINGS = {'new': {}, 'old': OLD}
# What a Describer adds to SETTINGS: the old one read the sentence off the fitted PB.
DESCRIBE_SETTINGS = {'new': {}, 'old': {'method': 'pb'}}
QUALITY_BAGS = os.path.join('bags', 'sample')
QUALITY_STRIDE = 5


def _opts(device, samples, threads, seed=BENCH_SEED):
    return dict(device=device, samples=samples or DEFAULT_SAMPLES, seed=seed, threads=threads)


def bench(preset='cpu', device='auto', iterations=None, samples=None, repeats=1, threads=None,
          overrides=None, compare=False, checkpoint=None, replan=False):
    """Time whole plans of a model of ``preset`` (or ``checkpoint``); return a dict of figures.

    ``replan``: also time replanning cycles (``Planner.replan``) of the new settings' plan, from
    its own first quarter taken as the observed past, with the default iterations and with one.
    """
    dev = pick_device(device)
    iterations = iterations or DEFAULT_ITERATIONS
    opts = _opts(str(dev), samples, threads)
    if checkpoint is None:
        cfg = load_config(preset, overrides)
        torch.manual_seed(BENCH_SEED)
        model = Model(cfg)
        opts.update(model=model, joint_ranges=JOINT_LIMITS)
        warm = Planner(iterations=1, **opts)
    else:
        warm = Planner(checkpoint, iterations=1, **opts)
        model, cfg, preset = warm.model, warm.cfg, os.fspath(checkpoint)
        opts.update(model=model, joint_ranges=warm.joint_ranges)
    rng = np.random.default_rng(BENCH_SEED)
    frame0 = rng.integers(0, 256, (1, cfg.image_size, cfg.image_size, 3), dtype=np.uint8)
    q0 = JOINT_LIMITS.mean(axis=1)[None]
    warm.plan([BENCH_GOAL], frame0, q0)
    names = list(SETTINGS) if compare else ['new']
    planners = {name: Planner(iterations=iterations, **opts, **SETTINGS[name]) for name in names}
    if checkpoint is not None:  # the trained PBs of the checkpoint's table
        for p in planners.values():
            p.trained_pb = warm.trained_pb
    if dev.type == 'cuda':
        torch.cuda.synchronize(dev)
        torch.cuda.reset_peak_memory_stats(dev)
    times = {name: [] for name in names}
    cpu = {name: [] for name in names}
    plans = {}
    for _ in range(int(repeats)):
        for name in names:  # interleaved: old and new see the same load
            t, c = time.perf_counter(), time.process_time()
            plans[name] = planners[name].plan([BENCH_GOAL], frame0, q0)[0]
            if dev.type == 'cuda':
                torch.cuda.synchronize(dev)
            times[name].append(time.perf_counter() - t)
            cpu[name].append(time.process_time() - c)
    if dev.type == 'cuda':
        peak_mb = torch.cuda.max_memory_allocated(dev) / 2 ** 20
        memory = 'peak CUDA allocation'
        name = torch.cuda.get_device_name(dev)
    else:
        peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        memory = 'peak resident set of the process'
        name = platform.processor() or platform.machine()

    def figures(key):
        seconds = float(np.median(times[key]))
        plan = plans[key]
        return {'seconds_per_plan': round(seconds, 3), 'iterations_run': plan.iterations,
                'seconds_per_iteration': round(seconds / plan.iterations, 4),
                'cpu_seconds_per_plan': round(float(np.median(cpu[key])), 3),
                'all_seconds': [round(s, 3) for s in times[key]], 'loss': round(plan.loss, 4)}
    r = {'preset': preset, 'device': str(dev), 'device_name': name,
         'threads': torch.get_num_threads() if dev.type == 'cpu' else None,
         'parameters': sum(p.numel() for p in model.parameters()),
         'iterations': iterations, 'samples': planners['new'].samples, 'goals': 1,
         'repeats': int(repeats), **figures('new'),
         'peak_memory_mb': round(peak_mb, 1), 'memory': memory, 'torch': torch.__version__,
         'python': sys.version.split()[0], 'cpus': os.cpu_count(),
         'load_average': [round(x, 2) for x in os.getloadavg()]}
    if compare:
        r['old'] = figures('old')
        r['speedup'] = round(r['old']['seconds_per_plan'] / r['seconds_per_plan'], 2)
    if replan:
        r['replan'] = replan_figures(planners['new'], plans['new'], repeats, dev)
    return r


def replan_figures(planner, plan, repeats, dev):
    """Median seconds of a replanning cycle from ``plan``'s first quarter as the past."""
    k = max(2, planner.T // 4)
    out = {'observed': k}
    for name, iterations in (('default', DEFAULT_REPLAN_ITERATIONS), ('one_iteration', 1)):
        times = []
        for _ in range(int(repeats)):
            t = time.perf_counter()
            planner.replan(plan, plan.frames[:k], plan.joints[:k], iterations=iterations)
            if dev.type == 'cuda':
                torch.cuda.synchronize(dev)
            times.append(time.perf_counter() - t)
        out[name] = {'iterations': iterations,
                     'seconds_per_cycle': round(float(np.median(times)), 3)}
    return out


def quality(checkpoint=None, bags=QUALITY_BAGS, stride=QUALITY_STRIDE, device='auto',
            iterations=None, samples=None, threads=None, describe=False, scenes=None,
            settings=('old', 'new'), log=None):
    """Plan fixed scenes of ``bags`` with the old and the new settings; return the figures.

    ``log(text)``: progress lines (each stage as it starts).

    ``scenes``: episode indices of the bags (default every ``stride``-th); ``settings``: which
    of ``SETTINGS`` to run.  ``describe``: also describe the demos of those scenes (accuracy,
    free energy, iterations, seconds).
    """
    if not os.path.exists(bags):
        raise ValueError(f'quality check: no bags at {bags} (run from the repository root or '
                         'pass --bags)')
    if int(stride) < 1:
        raise ValueError(f'--stride must be at least 1, got {stride}')
    log = log or (lambda text: None)
    opts = _opts(device, samples, threads)
    iterations = iterations or DEFAULT_ITERATIONS
    first = Planner(checkpoint, iterations=iterations, **opts)
    planners = {'new': first, 'old': Planner(model=first.model, joint_ranges=first.joint_ranges,
                                             iterations=iterations, **opts, **OLD)}
    unknown = sorted(set(settings) - set(SETTINGS))
    if unknown or not settings:
        raise ValueError(f'settings must be some of {", ".join(SETTINGS)}, got {settings}')
    runner = DemoRunner(first.T)
    try:
        # The chosen demos, each laid out again in the simulator: first observation and goal.
        chosen = bag_scenes(runner, bags, first.T, slice(0, None, int(stride)) if scenes is None
                            else [int(i) for i in scenes])
        goals = [c['sentence'] for c in chosen]
        out = {'checkpoint': first.checkpoint, 'bags': bags, 'scenes': len(chosen),
               'goals': goals, 'iterations': iterations, 'samples': first.samples,
               'load_average': [round(x, 2) for x in os.getloadavg()]}
        for name in settings:
            log(f'quality: planning and executing {len(chosen)} scenes, {name} settings ...')
            out[name] = _plan_quality(planners[name], chosen, runner)
    finally:
        runner.close()
    if describe:
        frames = np.stack([c['frames'] for c in chosen])
        joints = np.stack([c['joints'] for c in chosen])
        for name in settings:
            describer = Describer(model=first.model, joint_ranges=first.joint_ranges,
                                  sentences=first.sentences, table=first.table,
                                  iterations=iterations, **opts, **SETTINGS[name],
                                  **DESCRIBE_SETTINGS[name])
            log(f'quality: describing {len(chosen)} demos, {name} settings ...')
            t = time.perf_counter()
            descs = describer.describe(frames, joints)
            seconds = time.perf_counter() - t
            out[name]['describe'] = {
                'seconds_per_sequence': round(seconds / len(chosen), 2),
                'loss': round(float(np.mean([d.loss for d in descs])), 4),
                'accuracy': round(float(np.mean([d.sentence == g
                                                 for d, g in zip(descs, goals)])), 3),
                'iterations_run': round(float(np.mean([len(d.history) for d in descs])), 1),
                'sentences': [d.sentence for d in descs]}
    out['load_average_end'] = [round(x, 2) for x in os.getloadavg()]
    return out


def _plan_quality(planner, scenes, runner):
    """Plan ``scenes`` (one batch), execute each plan in its scene; return the figures.

    As ``fep evaluate`` does: the plan from the scene's first observation, executed by the
    simulator from the same start and judged on the final state; the proprioceptive error
    against the demonstrator's joints of the scene.
    """
    t, c = time.perf_counter(), time.process_time()
    plans = planner.plan([s['sentence'] for s in scenes], np.stack([s['frame0'] for s in scenes]),
                         np.stack([s['q0'] for s in scenes]))
    seconds, cpu = time.perf_counter() - t, time.process_time() - c
    prop = [proprio_error(p.joints, s['joints'], planner.joint_ranges)
            for p, s in zip(plans, scenes)]
    success = []
    for p, s in zip(plans, scenes):
        observe_start(runner.sim, s['sentence'], s['seed'], s['grid'])
        success.append(bool(execute(runner.sim, p, s['goal'])[0]))
    return {
        'settings': {'start': planner.start, 'patience': planner.patience, 'lr': planner.lr},
        'seconds': round(seconds, 2), 'seconds_per_goal': round(seconds / len(scenes), 2),
        'cpu_seconds': round(cpu, 2),
        'loss': round(float(np.mean([p.loss for p in plans])), 4),
        'terms': {k: round(float(np.mean([p.terms[k] for p in plans])), 4)
                  for k in plans[0].terms},
        'proprio_error': round(float(np.mean(prop)), 4),
        'proprio_error_median': round(float(np.median(prop)), 4),
        'success': round(float(np.mean(success)), 3), 'successes': int(sum(success)),
        'iterations_run': round(float(np.mean([p.iterations for p in plans])), 1),
        'per_scene': [{'sentence': s['sentence'], 'loss': round(p.loss, 4),
                       'proprio_error': round(e, 4), 'success': ok, 'iterations': p.iterations}
                      for s, p, e, ok in zip(scenes, plans, prop, success)]}


def format_result(r):
    """Return the summary printed by ``fep bench plan``."""
    line = (f'{r["preset"]} ({r["parameters"] / 1e6:.2f} M parameters) on '
            f'{r["device"]} ({r["device_name"]}, threads {r["threads"]}): '
            f'{r["seconds_per_plan"]:.2f} s per plan ({r["samples"]} samples x '
            f'{r["iterations_run"]} of at most {r["iterations"]} iterations, '
            f'{r["seconds_per_iteration"] * 1000:.1f} ms per iteration), {r["memory"]} '
            f'{r["peak_memory_mb"]:.0f} MB; load average {r["load_average"][0]}')
    if 'old' in r:
        o = r['old']
        line += (f'\nold settings (A = 0, PB = 0, all iterations): {o["seconds_per_plan"]:.2f} s '
                 f'per plan ({o["iterations_run"]} iterations); speed-up {r["speedup"]}x')
    line += f'\nprocess CPU time per plan: {r["cpu_seconds_per_plan"]:.2f} s' + (
        f' (old settings {r["old"]["cpu_seconds_per_plan"]:.2f} s)' if 'old' in r else '')
    if 'replan' in r:
        p = r['replan']
        line += (f'\nreplanning from {p["observed"]} observed instants: '
                 f'{p["default"]["seconds_per_cycle"]:.2f} s a cycle of '
                 f'{p["default"]["iterations"]} iterations, '
                 f'{p["one_iteration"]["seconds_per_cycle"]:.2f} s of one')
    return line


def format_quality(q):
    """Return the quality check as a small text table."""
    rows = [f'quality check: {q["scenes"]} scenes of {q["bags"]}, {q["checkpoint"]}, '
            f'{q["samples"]} samples, at most {q["iterations"]} iterations, load '
            f'{q["load_average"][0]}-{q["load_average_end"][0]}',
            f'{"settings":<9}{"L^g":>8}{"language":>10}{"binding":>9}{"kl":>8}'
            f'{"proprio":>9}{"success":>9}{"iters":>7}{"s/goal":>8}']
    for name in [n for n in SETTINGS if n in q]:
        s = q[name]
        t = s['terms']
        rows.append(f'{name:<9}{s["loss"]:>8.3f}{t["language"]:>10.3f}{t["binding"]:>9.3f}'
                    f'{t["kl"]:>8.4f}{s["proprio_error"]:>9.4f}'
                    f'{s["successes"]:>6}/{q["scenes"]:<2}{s["iterations_run"]:>7.1f}'
                    f'{s["seconds_per_goal"]:>8.2f}')
    names = [n for n in SETTINGS if n in q and 'describe' in q[n]]
    if names:
        rows.append(f'{"describe":<9}{"F":>8}{"accuracy":>10}{"iters":>9}{"s/seq":>8}')
        for name in names:
            d = q[name]['describe']
            rows.append(f'{name:<9}{d["loss"]:>8.3f}{d["accuracy"]:>10.3f}'
                        f'{d["iterations_run"]:>9.1f}{d["seconds_per_sequence"]:>8.2f}')
    return '\n'.join(rows)
