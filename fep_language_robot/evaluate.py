"""``fep evaluate``: plan in the simulator, execute the plan, judge it; describe the demos.

For every cell (a sentence) and each of ``per_cell`` scenes (scene seeds ``seed``,
``seed + 1``, ...; a scene whose demonstrator demo fails is replaced by the next seed, as
``fep dataset`` does):

1. The demonstrator's reference: ``fep_sim_bridge.dataset.DemoRunner`` runs the scripted demo
   of the scene exactly as ``fep dataset`` records it, and its frames and joints are resampled to
   the model's T frames with the loader's rule (``data.sample_times`` / ``data.nearest``).
2. The plan: the scene is laid out again in the same ``ArmSim`` (bit-identical), the first
   observation (camera frame and joint state at the episode start) is all the planner gets, and
   the planned trajectory (T points, ``Plan.dt`` apart) is executed by the simulator's
   trajectory follower; the demonstrator's success test (``demonstrator.judge``) decides.
3. Errors of the plan against the reference from the same scene (paper Table S1): visual error
   = mean squared error of the imagined frames 1..T-1 against the demonstrator's, pixels in
   [0, 1]; proprioceptive error = mean absolute error of the joints 1..T-1 normalised with the
   checkpoint's ranges; ``vp_error`` their sum.  Frame 0 is the observation in both, so it is
   left out.
4. Description: the ``Describer`` infers the sentence of the demonstrator's sequence; accuracy is
   the share of exact matches.

Cells are tagged ``U-P`` (a sentence the checkpoint was trained on, at test positions), ``U-C``
(a sentence it never saw) or ``T`` (a trained sentence at training positions, ``--grid
train``), from the sentences of the checkpoint's training table.  Plans of all scenes are made
in batches of ``batch`` goals (one batch of goals x samples rollouts each).
"""

import json
import os
import sys
import time

import numpy as np

from fep_language_robot.atomic import write_text
from fep_language_robot.joints import normalise

# Scenes tried per cell beyond ``per_cell`` when demonstrator demos fail.
MAX_EXTRA_SCENES = 10
DEFAULT_BATCH = 8
TAGS = ('U-P', 'U-C', 'T')


def resample_demo(messages, T):
    """Return (frames (T, H, W, 3) uint8, joints (T, J)) of a ``DemoRunner`` demo.

    The episode runs from its start marker to its end marker; at each of T evenly spaced times
    the nearest frame and joint state recorded between the markers are taken (the loader's
    rule).
    """
    from fep_language_robot.data import nearest, sample_times
    marks = [(t, json.loads(p)) for topic, t, kind, p in messages if topic == '/task/episode']
    t0 = next(t for t, m in marks if m['phase'] == 'start')
    t1 = next(t for t, m in marks if m['phase'] == 'end')
    targets = sample_times(t0, t1, T)

    def pick(topic):
        rows = [(t, p) for tp, t, kind, p in messages if tp == topic and t0 <= t <= t1]
        idx = nearest([t for t, _ in rows], targets)
        return [rows[i][1] for i in idx]
    frames = np.stack(pick('/camera/image_raw'))
    joints = np.stack([q for q, _ in pick('/joint_states')])
    return frames, joints


def start_scene(messages):
    """Return the last scene dict published before the episode's start marker."""
    t0 = next(t for topic, t, kind, p in messages
              if topic == '/task/episode' and json.loads(p)['phase'] == 'start')
    return json.loads([p for topic, t, kind, p in messages
                       if topic == '/sim/scene' and t <= t0][-1])


def observe_start(sim, sentence, seed, grid):
    """Lay out the scene and run the lead-in as a recording does; return (frame, joints)."""
    from fep_sim_bridge.dataset import LEAD_TICKS, STEPS_PER_TICK
    sim.reset(seed, grid, sentence)
    sim.step(LEAD_TICKS * STEPS_PER_TICK)
    return sim.render(), sim.joint_state()[0]


def execute(sim, plan, demo_plan):
    """Execute a model ``Plan`` from the current state; return (success, reason)."""
    from fep_language_robot.joints import JOINT_NAMES
    from fep_sim_bridge.demonstrator import judge
    from fep_sim_bridge.sim import PHYSICS_HZ, Trajectory, TrajectoryError
    times = np.arange(len(plan.joints)) * plan.dt
    try:
        traj = Trajectory(JOINT_NAMES, times, plan.joints)
    except TrajectoryError as e:
        return False, f'not executable: {e}'
    sim.follow(traj)
    sim.step(int(round(traj.duration * PHYSICS_HZ)))
    return judge(demo_plan, sim.scene())


def tag_of(sentence, trained, grid):
    """Return the cell's tag: U-P / T for a trained sentence (test / train grid), else U-C."""
    if sentence not in trained:
        return 'U-C'
    return 'U-P' if grid == 'test' else 'T'


def evaluate(checkpoint=None, cells=None, grid='test', per_cell=1, seed=0, iterations=None,
             samples=None, device='auto', batch=DEFAULT_BATCH, log=None):
    """Run the evaluation (see the module docstring); return the report as a dict."""
    from fep_language_robot.inference import (DEFAULT_ITERATIONS, DEFAULT_SAMPLES, Describer,
                                              Planner, default_checkpoint)
    from fep_sim_bridge.dataset import START_NS, DemoRunner, cell_tasks
    from fep_sim_bridge.demonstrator import PlanError
    from fep_sim_bridge.sim import GRIDS
    if grid not in GRIDS:
        raise ValueError(f'unknown grid "{grid}", expected one of {", ".join(GRIDS)}')
    if int(per_cell) < 1:
        raise ValueError(f'--per-cell must be at least 1, got {per_cell}')
    tasks = cell_tasks(cells)
    path = default_checkpoint() if checkpoint is None else os.fspath(checkpoint)
    opts = dict(device=device, iterations=iterations or DEFAULT_ITERATIONS,
                samples=samples or DEFAULT_SAMPLES, seed=seed)
    planner = Planner(path, **opts)
    describer = Describer(model=planner.model, joint_ranges=planner.joint_ranges, **opts)
    trained = set(planner.sentences)
    say = log or (lambda text: None)
    started = time.perf_counter()
    runner = DemoRunner(planner.T)
    scenes = []
    try:
        # 1. Reference demos and first observations.
        for task in tasks:
            kept, tried = 0, 0
            while kept < per_cell and tried < per_cell + MAX_EXTRA_SCENES:
                s = seed + tried
                tried += 1
                messages, _, end = runner.run(task.sentence, s, grid, START_NS)
                if not end['success']:
                    say(f'{task.sentence} seed {s}: demonstrator failed ({end["reason"]}), '
                        'next seed')
                    continue
                frames, joints = resample_demo(messages, planner.T)
                try:
                    demo_plan = runner.planner.plan(task.sentence, start_scene(messages),
                                                    planner.T)
                except PlanError as e:  # pragma: no cover - the demo just succeeded
                    say(f'{task.sentence} seed {s}: {e}')
                    continue
                frame0, q0 = observe_start(runner.sim, task.sentence, s, grid)
                scenes.append({'sentence': task.sentence, 'seed': s, 'frames': frames,
                               'joints': joints, 'demo_plan': demo_plan, 'frame0': frame0,
                               'q0': q0})
                kept += 1
        # 2. Plans in batches, each executed and judged in its own scene.
        for i in range(0, len(scenes), int(batch)):
            chunk = scenes[i:i + int(batch)]
            say(f'planning {i + len(chunk)}/{len(scenes)}')
            plans = planner.plan([c['sentence'] for c in chunk],
                                 np.stack([c['frame0'] for c in chunk]),
                                 np.stack([c['q0'] for c in chunk]))
            for c, plan in zip(chunk, plans):
                observe_start(runner.sim, c['sentence'], c['seed'], grid)
                ok, reason = execute(runner.sim, plan, c['demo_plan'])
                c.update(plan=plan, success=bool(ok), reason=reason)
        # 3. Descriptions of the demonstrator's sequences.
        for i in range(0, len(scenes), int(batch)):
            chunk = scenes[i:i + int(batch)]
            say(f'describing {i + len(chunk)}/{len(scenes)}')
            descs = describer.describe(np.stack([c['frames'] for c in chunk]),
                                       np.stack([c['joints'] for c in chunk]))
            for c, d in zip(chunk, descs):
                c['description'] = d
    finally:
        runner.close()
    ranges = planner.joint_ranges
    rows = []
    for c in scenes:
        plan, d = c['plan'], c['description']
        vis = float(np.mean((plan.frames[1:] / 255.0 - c['frames'][1:] / 255.0) ** 2))
        prop = float(np.mean(np.abs(normalise(plan.joints[1:], ranges)
                                    - normalise(c['joints'][1:], ranges))))
        rows.append({'sentence': c['sentence'], 'seed': c['seed'],
                     'tag': tag_of(c['sentence'], trained, grid), 'success': c['success'],
                     'reason': c['reason'], 'visual_error': vis, 'proprio_error': prop,
                     'vp_error': vis + prop, 'plan_loss': plan.loss,
                     'plan_seconds': plan.seconds, 'described': d.sentence,
                     'described_ok': d.sentence == c['sentence'],
                     'confidence': d.confidence,
                     # The planner's observation is the demonstrator's first frame and state.
                     'same_start': bool(np.array_equal(c['frame0'], c['frames'][0])
                                        and np.allclose(c['q0'], c['joints'][0]))})
    return {'checkpoint': path, 'grid': grid, 'seed': int(seed), 'per_cell': int(per_cell),
            'iterations': planner.iterations, 'samples': planner.samples,
            'device': str(planner.device), 'split': planner.split,
            'cells': summarise(rows, key='sentence'), 'tags': summarise(rows, key='tag'),
            'scenes': rows, 'seconds': round(time.perf_counter() - started, 2)}


def summarise(rows, key):
    """Average the per-scene rows grouped by ``key`` (sentence or tag), in first-seen order."""
    groups = {}
    for r in rows:
        groups.setdefault(r[key], []).append(r)
    out = []
    for name, rs in groups.items():
        out.append({key: name, 'tag': rs[0]['tag'], 'n': len(rs),
                    'success': float(np.mean([r['success'] for r in rs])),
                    'visual_error': float(np.mean([r['visual_error'] for r in rs])),
                    'proprio_error': float(np.mean([r['proprio_error'] for r in rs])),
                    'vp_error': float(np.mean([r['vp_error'] for r in rs])),
                    'description_accuracy': float(np.mean([r['described_ok'] for r in rs])),
                    'plan_seconds': float(np.mean([r['plan_seconds'] for r in rs]))})
    return out


def markdown(report):
    """Return the report as a Markdown table: one row per cell, then one per tag."""
    head = ('| cell | tag | n | success | visual error | proprio error | vis + prop '
            '| description | plan s |')
    lines = [f'`fep evaluate` of {report["checkpoint"]} on the {report["grid"]} grid, '
             f'seed {report["seed"]}, {report["iterations"]} iterations x '
             f'{report["samples"]} samples, {report["device"]}', '', head,
             '|---' * (head.count('|') - 1) + '|']
    for r in report['cells'] + [dict(t, sentence=f'**all {t["tag"]}**')
                                for t in report['tags']]:
        lines.append(f'| {r["sentence"]} | {r["tag"]} | {r["n"]} | {r["success"]:.2f} '
                     f'| {r["visual_error"]:.4f} | {r["proprio_error"]:.4f} '
                     f'| {r["vp_error"]:.4f} | {r["description_accuracy"]:.2f} '
                     f'| {r["plan_seconds"]:.1f} |')
    return '\n'.join(lines) + '\n'


def run_from_cli(args, error):
    """Run ``fep evaluate`` from parsed arguments; raise ``error`` for user errors."""
    from fep_language_robot.inference import CheckpointError
    from fep_language_robot.language import SentenceError

    def log(text):
        if not args.json:
            print(text, file=sys.stderr, flush=True)
    try:
        report = evaluate(args.checkpoint, cells=args.cells, grid=args.grid,
                          per_cell=args.per_cell, seed=args.seed, iterations=args.iterations,
                          samples=args.samples, device=args.device, batch=args.batch, log=log)
    except (CheckpointError, SentenceError, ValueError) as e:
        raise error(str(e))
    table = markdown(report)
    if args.markdown:
        write_text(args.markdown, table)
    print(json.dumps(report) if args.json else table)
