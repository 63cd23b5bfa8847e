"""``fep evaluate``: plan in the simulator, execute the plan, judge it; describe the demos.

For every cell (a sentence) and each of ``per_cell`` scenes (scene seeds ``seed``,
``seed + 1``, ...; a scene whose demonstrator demo fails is replaced by the next seed, as
``fep dataset`` does), or for every demo of ``bags`` (its scene laid out again from its
markers, its recording the reference):

1. The demonstrator's reference: ``fep_sim_bridge.dataset.DemoRunner`` runs the scripted demo
   of the scene exactly as ``fep dataset`` records it, and its frames and joints are resampled to
   the model's T frames with the loader's rule (``data.resample``).
2. The plan: the scene is laid out again in the same ``ArmSim`` (bit-identical), the first
   observation (camera frame and joint state at the episode start) is all the planner gets, and
   the planned trajectory (T points, ``Plan.dt`` apart) is executed by the simulator's
   trajectory follower; the success test (``success.judge``) decides.
3. Errors of the plan against the reference from the same scene (paper Table S1): visual error
   = mean squared error of the imagined frames 1..T-1 against the demonstrator's, pixels in
   [0, 1]; proprioceptive error = mean absolute error of the joints 1..T-1 normalised with the
   checkpoint's ranges; ``vp_error`` their sum.  Frame 0 is the observation in both, so it is
   left out.  A ``put Y on Y`` has two demos, one per cube of colour Y carried (the sentence
   names only the colour, ``success.judge`` accepts either): its errors are the nearer demo's
   (``reference_errors``; the scene row's ``reference``: 0 the demo, 1 its twin).
   ``visual_error_arm`` and ``visual_error_cubes``: the same visual error on the pixels where
   the arm (the cubes) is in the demonstrator's frame of each instant (the simulator's
   segmentation mask, recorded with the demo by ``SegmentingRunner``); None for the scenes of
   bags, which hold no mask.
4. Description (unless ``describe`` is off): the ``Describer`` (``describe_method``, default
   ``'compare'``) infers the sentence of the demonstrator's sequence; accuracy is the share of
   exact matches.
5. Contrast: for every two different sentences planned from the same first observation (scene
   seeds are shared by the sentences that fit the seed's first layout), the mean absolute
   difference of their normalised planned joints 1..T-1, beside the same figure of their demos:
   a plan that ignores the sentence has contrast 0.
6. Failure analysis: a failed plan's scene row carries ``failure``, one of
   ``success.FAILURE_TAGS`` (wrong object, wrong verb, wrong direction, wrong base, short,
   nothing moved, swapped), and ``failure_reason``, from the scenes before and after its
   execution (``success.failure_tag``; a plan that is not executable moved nothing); None for
   a success.  The summaries count them per cell, per tag of cells and in all.

Cells are tagged ``U-P`` (a sentence the checkpoint was trained on, at test positions), ``U-C``
(a sentence it never saw) or ``T`` (a trained sentence at training positions, ``--grid
train``), from the sentences of the checkpoint's training table.  Plans of all scenes are made
in batches of ``batch`` goals (one batch of goals x samples rollouts each).

``--replay`` (``evaluate_replay``): the plan of each scene is its own recorded demo, the joints
resampled to T frames by the loader's rule, executed through the same trajectory follower and
judged by the same test: the ceiling of any model trained on such data.  The demos are the
demonstrator's of the cells and seeds as above, or those of ``--bags`` (read by the loader,
which refuses bags of the old gripper semantics; each scene is laid out again from its
markers).  Its errors compare what the replay did (the camera frame and joint state at the T
instants of the execution) with the demo, its failure tags come from the scenes before and
after the replay; there is no description.  Cell tags are the checkpoint's when one is given,
else ``demo``.
"""

import itertools
import json
import os
import sys
import time

import numpy as np

from fep_language_robot.checkpoint import CheckpointError
from fep_language_robot.closed_loop import PERTURBATIONS, execute_closed_loop
from fep_language_robot.core.atomic import write_text
from fep_language_robot.core.episode import DATA_RATE_HZ, DEFAULT_T, GRIDS
from fep_language_robot.core.joints import JOINT_NAMES, denormalise, normalise
from fep_language_robot.core.language import ACTIONS, ALL_TASKS, SentenceError, parse
from fep_language_robot.data import DatasetError, compute_joint_ranges, load_bags, resample
from fep_language_robot.inference import (DEFAULT_DESCRIBE, DEFAULT_HOLD_NOUN,
                                          DEFAULT_ITERATIONS, DEFAULT_LR, DEFAULT_PATIENCE,
                                          DEFAULT_REPLAN_PAST, DEFAULT_SAMPLES, DEFAULT_START,
                                          Describer, Planner, default_checkpoint, resize_frames)
from fep_language_robot.montage import montage, png_name, write_png
from fep_sim_bridge.dataset import LEAD_TICKS, START_NS, STEPS_PER_TICK, DemoRunner
from fep_sim_bridge.sim import PHYSICS_HZ, Trajectory, TrajectoryError, layout
from fep_sim_bridge.success import FAILURE_TAGS, failure_tag, judge, task_goal

# Scenes tried per cell beyond ``per_cell`` when demonstrator demos fail.
MAX_EXTRA_SCENES = 10
DEFAULT_BATCH = 8
TAGS = ('U-P', 'U-C', 'T')
CELL_SETS = ('learned', 'unlearned')
MASK_TOPIC = '/camera/segmentation'
PARTS = ('arm', 'cubes')


class SegmentingRunner(DemoRunner):
    """A ``DemoRunner`` that also records, with every camera frame, the frame's part masks.

    Each rendered tick adds ``(MASK_TOPIC, t_ns, 'mask', {'arm', 'cubes'})`` (boolean (H, W)
    masks, ``ArmSim.part_masks``) at the frame's time; the rest of the demo is unchanged (the
    segmentation render does not step the simulation).  Not for ``write_messages``.
    """

    def _tick(self, out, t_ns, last_scene):
        last_scene = super()._tick(out, t_ns, last_scene)
        if self.render:
            out.append((MASK_TOPIC, t_ns, 'mask', self.sim.part_masks()))
        return last_scene


def _pick(messages, topic, T):
    """Return the payloads of ``topic`` at the T instants of the episode (the loader's rule)."""
    marks = [(t, json.loads(p)) for tp, t, kind, p in messages if tp == '/task/episode']
    t0 = next(t for t, m in marks if m['phase'] == 'start')
    t1 = next(t for t, m in marks if m['phase'] == 'end')
    rows = [(t, p) for tp, t, kind, p in messages if tp == topic]
    _, idx = resample([t for t, _ in rows], t0, t1, T)
    return [rows[i][1] for i in idx]


def resample_demo(messages, T):
    """Return (frames (T, H, W, 3) uint8, joints (T, J)) of a ``DemoRunner`` demo.

    The episode runs from its start marker to its end marker; at each of T evenly spaced times
    the nearest frame and joint state recorded between the markers are taken (the loader's
    rule).
    """
    frames = np.stack(_pick(messages, '/camera/image_raw', T))
    joints = np.stack([q for q, _ in _pick(messages, '/joint_states', T)])
    return frames, joints


def resample_masks(messages, T):
    """Return {'arm', 'cubes'}: (T, H, W) bool masks of the frames ``resample_demo`` takes.

    None when the demo holds no masks (not run by a ``SegmentingRunner``).  The masks are
    recorded at the frames' times, so the same rule picks the same instants.
    """
    if not any(topic == MASK_TOPIC for topic, *_ in messages):
        return None
    masks = _pick(messages, MASK_TOPIC, T)
    return {part: np.stack([m[part] for m in masks]) for part in PARTS}


def visual_error(frames, reference, mask=None):
    """Return the MSE (pixels in [0, 1]) of uint8 frames (T, H, W, 3) against ``reference``.

    Frames 1..T-1 only (frame 0 is the observation).  ``mask`` ((T, H, W) bool): only the
    pixels where it is set in each frame count; None if it sets none of frames 1..T-1.
    """
    sq = (frames[1:] / 255.0 - reference[1:] / 255.0) ** 2
    if mask is None:
        return float(np.mean(sq))
    m = np.asarray(mask[1:], dtype=bool)
    if not m.any():
        return None
    return float(sq[m].mean())


def at_size(reference, masks, size):
    """Return the demo's frames (T, H, W, 3) and masks at the model's ``size``.

    A model trained on smaller images (``image_size``) is judged at its own resolution: the
    frames resized as the loader resizes them, each mask pixel set where more than half of its
    area was (so that no pixel is both arm and cube).
    """
    if reference.shape[1] == size:
        return reference, masks
    if masks is not None:
        masks = {part: resize_frames(np.repeat(m[..., None].astype(np.uint8) * 255, 3, -1),
                                     size)[..., 0] > 128 for part, m in masks.items()}
    return resize_frames(reference, size), masks


def part_errors(frames, reference, masks):
    """Return {visual_error_arm, visual_error_cubes} (None each without ``masks``)."""
    return {f'visual_error_{part}': None if masks is None
            else visual_error(frames, reference, masks[part]) for part in PARTS}


def reference_errors(plan, references, ranges):
    """Return the errors of a ``Plan`` against the nearest of its demos (least ``vp_error``).

    ``references``: dicts of a demo's ``frames_model``, ``masks_model`` (``at_size``) and
    ``joints``; a ``put Y on Y`` has two, one per cube of colour Y that may be carried.
    Return {visual_error, visual_error_arm, visual_error_cubes, proprio_error, vp_error,
    reference}: 0 the scene's demo, 1 its twin.
    """
    out = []
    for i, ref in enumerate(references):
        vis = visual_error(plan.frames, ref['frames_model'])
        prop = proprio_error(plan.joints, ref['joints'], ranges)
        out.append({'visual_error': vis,
                    **part_errors(plan.frames, ref['frames_model'], ref['masks_model']),
                    'proprio_error': prop, 'vp_error': vis + prop, 'reference': i})
    return min(out, key=lambda e: e['vp_error'])


def start_scene(messages):
    """Return the last scene dict published before the episode's start marker."""
    t0 = next(t for topic, t, kind, p in messages
              if topic == '/task/episode' and json.loads(p)['phase'] == 'start')
    return json.loads([p for topic, t, kind, p in messages
                       if topic == '/sim/scene' and t <= t0][-1])


def proprio_error(joints_a, joints_b, ranges):
    """Mean |difference| of two joint trajectories (radians, (T, J)), normalised, steps 1..T-1."""
    a, b = normalise(joints_a[1:], ranges), normalise(joints_b[1:], ranges)
    return float(np.mean(np.abs(a - b)))


def observe_start(sim, sentence, seed, grid):
    """Lay out the scene and run the lead-in as a recording does; return (frame, joints)."""
    sim.reset(seed, grid, sentence)
    sim.step(LEAD_TICKS * STEPS_PER_TICK)
    return sim.render(), sim.joint_state()[0]


def execute(sim, plan, goal):
    """Execute a model ``Plan`` from the current state; return (success, reason)."""
    times = np.arange(len(plan.joints)) * plan.dt
    try:
        traj = Trajectory(JOINT_NAMES, times, plan.joints)
    except TrajectoryError as e:
        return False, f'not executable: {e}'
    sim.follow(traj)
    sim.step(int(round(traj.duration * PHYSICS_HZ)))
    return judge(goal, sim.scene())


def replay(sim, demo_joints, goal, dt):
    """Execute recorded demo joints (T, J) as the plan from the current state.

    Return (success, reason, frames (T, H, W, 3), joints (T, J)): the camera and the joint state
    at each of the T instants of the execution.
    """
    try:
        traj = Trajectory(JOINT_NAMES, np.arange(len(demo_joints)) * dt, demo_joints)
    except TrajectoryError as e:
        return False, f'not executable: {e}', None, None
    sim.follow(traj)
    frames, joints = [sim.render()], [sim.joint_state()[0]]
    steps = int(round(dt * PHYSICS_HZ))
    for _ in range(len(demo_joints) - 1):
        sim.step(steps)
        frames.append(sim.render())
        joints.append(sim.joint_state()[0])
    ok, reason = judge(goal, sim.scene())
    return ok, reason, np.stack(frames), np.stack(joints)


def bag_demos(bags, T, indices=None):
    """Return the demos of ``bags`` as scenes: sentence, seed, grid, frames, joints (radians).

    Loaded by the loader (successful episodes only; old-gripper bags are refused); each must
    carry the seed, grid and cells of this simulator's markers, and its cells must be today's
    layout of (seed, grid, sentence), so that the scene can be laid out again.  ``indices``:
    only these episodes (a list or a slice of the loader's order; default all).
    """
    data = load_bags(bags, T=T)
    q = denormalise(data.joints.double().numpy(), data.joint_ranges.double().numpy())
    if indices is None or isinstance(indices, slice):
        indices = range(len(data))[indices or slice(None)]
    elif not indices or min(indices) < 0 or max(indices) >= len(data):
        raise ValueError(f'scenes must be episode indices in 0..{len(data) - 1}, got '
                         f'{list(indices)}')
    scenes = []
    for i in indices:
        m = data.meta[i]
        where = f'{m["bag"]}: episode {m["episode"]} ("{data.sentences[i]}")'
        if m.get('seed') is None or m.get('grid') is None:
            raise DatasetError(f'{where} has no seed and grid: its scene cannot be laid out')
        cells = {k: list(v) for k, v in layout(m['seed'], m['grid'], data.sentences[i]).items()}
        if m.get('cells') and m['cells'] != cells:
            raise DatasetError(f'{where}: its cells {m["cells"]} are not the layout of seed '
                               f'{m["seed"]} in this simulator ({cells}); regenerate the bag')
        scenes.append({'sentence': data.sentences[i], 'seed': int(m['seed']),
                       'grid': m['grid'], 'frames': data.frames[i].numpy().transpose(0, 2, 3, 1),
                       'joints': q[i]})
    return scenes


def bag_scenes(runner, bags, T, indices=None):
    """Return ``bag_demos`` with each scene's first observation and goal.

    Each scene is laid out in ``runner``'s simulator: frame0, q0 and goal (what ``judge`` needs).
    """
    scenes = bag_demos(bags, T, indices)
    for c in scenes:
        c['frame0'], c['q0'] = observe_start(runner.sim, c['sentence'], c['seed'], c['grid'])
        c['goal'] = task_goal(c['sentence'], runner.sim.scene())
    return scenes


def select_tasks(cells=None, trained=None, actions=None):
    """Return the tasks that ``cells`` and ``actions`` name, in the order given, without repeats.

    ``cells``: sentences, or ``learned`` / ``unlearned`` (the cells whose sentence is in
    ``trained``, the checkpoint's, / the others, in the order of ``ALL_TASKS``); None: all 40.
    The order matters: it decides which plans share a batch.  ``actions``: keep only cells
    of these actions (grasp, move, put); None: all.  So ``learned`` with ``put`` are the puts
    a model was trained on.  Raises ``SentenceError`` for a bad sentence and ``ValueError``
    for a bad action, a set without ``trained``, or nothing selected.
    """
    bad = [a for a in actions or () if a not in ACTIONS]
    if bad:
        raise ValueError(f'unknown action "{bad[0]}", expected one of {", ".join(ACTIONS)}')
    picked = []
    for c in cells or [t.sentence for t in ALL_TASKS]:
        if c in CELL_SETS:
            if trained is None:
                raise ValueError(f'--cells {c} needs a checkpoint (its trained sentences)')
            picked += [t for t in ALL_TASKS if (t.sentence in trained) == (c == 'learned')]
        else:
            picked.append(parse(c))
    tasks = [t for t in dict.fromkeys(picked) if not actions or t.action in actions]
    if not tasks:
        raise ValueError(f'no cells selected by --cells {" ".join(cells or ["(all)"])}'
                         + (f' and --actions {" ".join(actions)}' if actions else ''))
    return tasks


def evaluate_replay(checkpoint=None, cells=None, grid='test', per_cell=1, seed=0, bags=None,
                    log=None, actions=None):
    """Replay every scene's own demo as its plan (see the module docstring); return the report.

    Scenes are the demonstrator's demos of ``cells`` (``per_cell`` scenes each, seeds from
    ``seed``) on ``grid``, or the demos of ``bags``.  ``checkpoint`` (optional) gives T, the
    joint ranges of the errors and the tags.
    """
    if grid not in GRIDS:
        raise ValueError(f'unknown grid "{grid}", expected one of {", ".join(GRIDS)}')
    if int(per_cell) < 1:
        raise ValueError(f'--per-cell must be at least 1, got {per_cell}')
    say = log or (lambda text: None)
    started = time.perf_counter()
    T, ranges, trained = DEFAULT_T, None, None
    if checkpoint is not None:
        model = Planner(os.fspath(checkpoint), device='cpu')
        T, ranges, trained = model.T, model.joint_ranges, set(model.sentences)
    runner = SegmentingRunner(T)
    try:
        if bags:
            scenes = bag_scenes(runner, bags, T)
        else:
            scenes = demo_scenes(runner, select_tasks(cells, trained, actions), grid, per_cell,
                                 seed, T, say)
        if not scenes:
            raise ValueError('no scenes to replay: every demonstrator demo failed')
        for k, c in enumerate(scenes):
            observe_start(runner.sim, c['sentence'], c['seed'], c['grid'])
            before = runner.sim.scene()
            ok, reason, frames, joints = replay(runner.sim, c['joints'], c['goal'],
                                                1.0 / DATA_RATE_HZ)
            tag, why = failure_tag(c['goal'], before, runner.sim.scene())
            c.update(success=bool(ok), reason=reason, replay_frames=frames,
                     replay_joints=joints, failure=None if ok else tag,
                     failure_reason=None if ok else why)
            if not ok:
                say(f'{c["sentence"]} seed {c["seed"]} ({c["grid"]}): replay failed: {reason}')
            if (k + 1) % 10 == 0:
                say(f'replayed {k + 1}/{len(scenes)}')
    finally:
        runner.close()
    if ranges is None:
        ranges = compute_joint_ranges(np.stack([c['joints'] for c in scenes]))
    rows = []
    for c in scenes:
        row = {'sentence': c['sentence'], 'seed': c['seed'], 'grid': c['grid'],
               'tag': 'demo' if trained is None else tag_of(c['sentence'], trained, c['grid']),
               'success': c['success'], 'reason': c['reason'], 'failure': c['failure'],
               'failure_reason': c['failure_reason'], 'visual_error': None,
               'visual_error_arm': None, 'visual_error_cubes': None,
               'proprio_error': None, 'vp_error': None, 'plan_loss': None, 'plan_seconds': 0.0,
               'described': None, 'described_ok': None, 'confidence': None}
        if c['replay_frames'] is not None:
            vis = visual_error(c['replay_frames'], c['frames'])
            prop = proprio_error(c['replay_joints'], c['joints'], ranges)
            row.update(visual_error=vis, proprio_error=prop, vp_error=vis + prop,
                       **part_errors(c['replay_frames'], c['frames'], c.get('masks')))
        rows.append(row)
    grids = sorted({c['grid'] for c in scenes})
    return {'checkpoint': 'replay of the demos' + (f' of {", ".join(map(str, bags))}'
                                                   if bags else ''),
            'replay': True, 'grid': ', '.join(grids), 'seed': int(seed),
            'per_cell': int(per_cell), 'iterations': 0, 'samples': 0, 'device': 'cpu',
            'split': None, 'T': int(T), 'cells': summarise(rows, key='sentence'),
            'tags': summarise(rows, key='tag'), 'failures': count_failures(rows),
            'scenes': rows, 'success': float(np.mean([r['success'] for r in rows])),
            'seconds': round(time.perf_counter() - started, 2)}


def demo_scenes(runner, tasks, grid, per_cell, seed, T, say, twins=False):
    """Run the demonstrator's demos of ``tasks``: ``per_cell`` successful scenes each.

    Return scenes (sentence, seed, grid, frames, joints resampled to T, goal, frame0,
    q0, masks: ``resample_masks``, None unless ``runner`` is a ``SegmentingRunner``); a scene
    whose demo fails is replaced by the next seed.  With ``twins``, a ``put Y on Y`` scene also
    holds ``twin``: {frames, joints, masks} of the demo that carries the other cube of colour Y
    (``DemoRunner.run(twin=True)``), when that demo succeeds.
    """
    scenes = []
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
            frames, joints = resample_demo(messages, T)
            goal = task_goal(task.sentence, start_scene(messages))
            frame0, q0 = observe_start(runner.sim, task.sentence, s, grid)
            scene = {'sentence': task.sentence, 'seed': s, 'grid': grid,
                     'frames': frames, 'joints': joints, 'goal': goal,
                     'frame0': frame0, 'q0': q0, 'masks': resample_masks(messages, T)}
            if twins and task.action == 'put' and task.base == task.noun:   # its second demo
                messages, _, end = runner.run(task.sentence, s, grid, START_NS, twin=True)
                if end['success']:
                    frames, joints = resample_demo(messages, T)
                    scene['twin'] = {'frames': frames, 'joints': joints,
                                     'masks': resample_masks(messages, T)}
            scenes.append(scene)
            kept += 1
    return scenes


def tag_of(sentence, trained, grid):
    """Return the cell's tag: U-P / T for a trained sentence (test / train grid), else U-C."""
    if sentence not in trained:
        return 'U-C'
    return 'U-P' if grid == 'test' else 'T'


def evaluate(checkpoint=None, cells=None, grid='test', per_cell=1, seed=0, iterations=None,
             samples=None, device='auto', batch=DEFAULT_BATCH, describe=True, bags=None,
             describe_method=DEFAULT_DESCRIBE, start=DEFAULT_START, patience=DEFAULT_PATIENCE,
             lr=DEFAULT_LR, log=None, perturb='none', replan_every=0,
             describe_start=DEFAULT_START, montage_dir=None, replan_past=DEFAULT_REPLAN_PAST,
             actions=None, hold_noun=DEFAULT_HOLD_NOUN):
    """Run the evaluation (see the module docstring); return the report as a dict.

    ``cells``, ``actions``: which cells (``select_tasks``; ``learned`` and ``unlearned`` by the
    checkpoint's trained sentences).

    ``bags``: evaluate on the scenes of these recorded demos instead of the cells' new scenes.
    ``start``, ``patience``, ``lr``: the planner's settings (``inference.Planner``);
    ``describe_start``: where the describer's candidate plans start (its ``start``).
    ``hold_noun``: the planner's and the describer's (``inference``, module doc).
    ``montage_dir``: write one PNG per scene there, the imagined frames above the
    demonstrator's (``NN_<sentence>_seed<S>.png``, every 5th instant).
    ``perturb`` (``closed_loop.PERTURBATIONS``): a perturbation during each execution;
    ``replan_every`` k > 0: each plan is executed a second time, from the same start with the
    same perturbation, replanning every k instants (``closed_loop.execute_closed_loop``; the
    observed past entering as ``replan_past`` says, ``Planner.replan``);
    ``success`` stays the open-loop execution's, ``success_replan`` is the second's.
    """
    if grid not in GRIDS:
        raise ValueError(f'unknown grid "{grid}", expected one of {", ".join(GRIDS)}')
    if int(per_cell) < 1:
        raise ValueError(f'--per-cell must be at least 1, got {per_cell}')
    if perturb not in PERTURBATIONS or int(replan_every) < 0:
        raise ValueError(f'--perturb must be one of {", ".join(PERTURBATIONS)} and '
                         f'--replan-every >= 0, got {perturb!r} and {replan_every}')
    path = default_checkpoint() if checkpoint is None else os.fspath(checkpoint)
    opts = dict(device=device, iterations=iterations or DEFAULT_ITERATIONS,
                samples=samples or DEFAULT_SAMPLES, seed=seed, hold_noun=hold_noun)
    planner = Planner(path, start=start, patience=patience, lr=lr, **opts)
    describer = Describer(model=planner.model, joint_ranges=planner.joint_ranges,
                          sentences=planner.sentences, table=planner.table,
                          method=describe_method, start=describe_start, **opts)
    trained = set(planner.sentences)
    tasks = select_tasks(cells, trained, actions)
    say = log or (lambda text: None)
    started = time.perf_counter()
    runner = SegmentingRunner(planner.T)
    try:
        # 1. Reference demos and first observations.
        if bags:
            scenes = bag_scenes(runner, bags, planner.T)
        else:
            scenes = demo_scenes(runner, tasks, grid, per_cell, seed, planner.T, say,
                                 twins=True)
        if not scenes:
            raise ValueError('no scenes to evaluate')
        # 2. Plans in batches, each executed and judged in its own scene.
        for i in range(0, len(scenes), int(batch)):
            chunk = scenes[i:i + int(batch)]
            say(f'planning {i + len(chunk)}/{len(scenes)}')
            plans = planner.plan([c['sentence'] for c in chunk],
                                 np.stack([c['frame0'] for c in chunk]),
                                 np.stack([c['q0'] for c in chunk]))
            for c, plan in zip(chunk, plans):
                observe_start(runner.sim, c['sentence'], c['seed'], c['grid'])
                before, goal = runner.sim.scene(), c['goal']
                if perturb == 'none' and not replan_every:
                    ok, reason = execute(runner.sim, plan, goal)
                else:   # judged as the replanned run is: after the perturbation, settled
                    r = execute_closed_loop(runner.sim, planner, plan, perturb, 0, c['seed'])
                    ok, reason, before, goal = (r['success'], r['reason'], r['scene_start'],
                                                r['goal'])
                    c['perturbation'] = r['perturbation']
                tag, why = failure_tag(goal, before, runner.sim.scene())
                if replan_every:
                    observe_start(runner.sim, c['sentence'], c['seed'], c['grid'])
                    r = execute_closed_loop(runner.sim, planner, plan, perturb,
                                            int(replan_every), c['seed'], past=replan_past)
                    c.update(success_replan=r['success'], reason_replan=r['reason'],
                             replans=r['replans'], replan_seconds=(
                                 float(np.mean(r['cycle_seconds'])) if r['cycle_seconds']
                                 else None))
                c.update(plan=plan, success=bool(ok), reason=reason,
                         failure=None if ok else tag, failure_reason=None if ok else why)
        # 3. Descriptions of the demonstrator's sequences.
        for i in range(0, len(scenes) if describe else 0, int(batch)):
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
        size = c['plan'].frames.shape[1]
        c['frames_model'], c['masks_model'] = at_size(c['frames'], c.get('masks'), size)
        if 'twin' in c:
            t = c['twin']
            t['frames_model'], t['masks_model'] = at_size(t['frames'], t['masks'], size)
    for i, c in enumerate(scenes if montage_dir else ()):
        name = png_name(i, c['sentence']).replace('.png', f'_seed{c["seed"]}.png')
        os.makedirs(montage_dir, exist_ok=True)
        write_png(os.path.join(montage_dir, name), montage(c['plan'].frames, c['frames_model']))
    for c in scenes:
        plan, d = c['plan'], c.get('description')
        errors = reference_errors(plan, [c] + ([c['twin']] if 'twin' in c else []), ranges)
        rows.append({'sentence': c['sentence'], 'seed': c['seed'],
                     'tag': tag_of(c['sentence'], trained, c['grid']),
                     'success': c['success'], 'reason': c['reason'],
                     'failure': c['failure'], 'failure_reason': c['failure_reason'],
                     'perturbation': c.get('perturbation'),
                     'success_replan': c.get('success_replan'),
                     'reason_replan': c.get('reason_replan'), 'replans': c.get('replans'),
                     'replan_seconds': c.get('replan_seconds'),
                     **errors, 'plan_loss': plan.loss,
                     'plan_seconds': plan.seconds,
                     'described': d and d.sentence,
                     'described_ok': d and d.sentence == c['sentence'],
                     'confidence': d and d.confidence,
                     # The planner's observation is the demonstrator's first frame and state.
                     'same_start': bool(np.array_equal(c['frame0'], c['frames'][0])
                                        and np.allclose(c['q0'], c['joints'][0]))})
    grids = ', '.join(sorted({c['grid'] for c in scenes}))
    return {'checkpoint': path, 'grid': grids, 'seed': int(seed), 'per_cell': int(per_cell),
            'iterations': planner.iterations, 'samples': planner.samples,
            'planner': {'start': planner.start, 'patience': planner.patience,
                        'lr': planner.lr, 'hold_noun': planner.hold_noun},
            'device': str(planner.device), 'split': planner.split,
            'cells': summarise(rows, key='sentence'), 'tags': summarise(rows, key='tag'),
            'failures': count_failures(rows), 'contrast': contrast(scenes, ranges),
            'scenes': rows, 'perturb': perturb, 'replan_every': int(replan_every),
            'replan_past': replan_past if replan_every else None,
            'seconds': round(time.perf_counter() - started, 2)}


def contrast(scenes, ranges):
    """Return {pairs, plans, demos}: how much plans of different sentences differ.

    The mean |difference| of normalised joints 1..T-1 between the plans (and between the demos)
    of two different sentences from the same first frame.
    """
    pairs = [(a, b) for a, b in itertools.combinations(scenes, 2)
             if a['sentence'] != b['sentence'] and np.array_equal(a['frame0'], b['frame0'])]
    plans = [proprio_error(a['plan'].joints, b['plan'].joints, ranges) for a, b in pairs]
    demos = [proprio_error(a['joints'], b['joints'], ranges) for a, b in pairs]
    return {'pairs': len(pairs), 'plans': float(np.mean(plans)) if pairs else None,
            'demos': float(np.mean(demos)) if pairs else None}


def count_failures(rows):
    """Return {failure tag: number of rows}, every tag of ``FAILURE_TAGS`` (0 included)."""
    return {t: sum(r.get('failure') == t for r in rows) for t in FAILURE_TAGS}


def summarise(rows, key):
    """Average the per-scene rows grouped by ``key`` (sentence or tag), in first-seen order.

    ``failures``: the failure tags of the group counted (``count_failures``).
    """
    groups = {}
    for r in rows:
        groups.setdefault(r[key], []).append(r)
    out = []

    def mean(rs, name):
        values = [r.get(name) for r in rs if r.get(name) is not None]
        return float(np.mean(values)) if values else None
    for name, rs in groups.items():
        out.append({key: name, 'tag': rs[0]['tag'], 'n': len(rs),
                    'success': mean(rs, 'success'), 'visual_error': mean(rs, 'visual_error'),
                    'visual_error_arm': mean(rs, 'visual_error_arm'),
                    'visual_error_cubes': mean(rs, 'visual_error_cubes'),
                    'proprio_error': mean(rs, 'proprio_error'), 'vp_error': mean(rs, 'vp_error'),
                    'description_accuracy': mean(rs, 'described_ok'),
                    'plan_seconds': mean(rs, 'plan_seconds'), 'failures': count_failures(rs),
                    'success_replan': mean(rs, 'success_replan'),
                    'replan_seconds': mean(rs, 'replan_seconds')})
    return out


def _cell(value, spec):
    return '-' if value is None else format(value, spec)


def markdown(report):
    """Return the report as Markdown: a row per cell, then per tag; the failures counted.

    The visual error also on the arm's and the cubes' pixels (``-`` without masks); after the
    table the failure tags per tag of cells and in all, and the failed scenes one a line.
    """
    head = ('| cell | tag | n | success | visual error | visual arm | visual cubes '
            '| proprio error | vis + prop | description | plan s |')
    if report.get('replay'):
        title = (f'`fep evaluate --replay`: {report["checkpoint"]} (the ceiling of a model '
                 f'trained on them) on the {report["grid"]} grid, seed {report["seed"]}, '
                 f'T {report["T"]}, success {report["success"]:.3f}')
    else:
        title = (f'`fep evaluate` of {report["checkpoint"]} on the {report["grid"]} grid, '
                 f'seed {report["seed"]}, {report["iterations"]} iterations x '
                 f'{report["samples"]} samples, {_settings(report)}{report["device"]}')
    lines = [title, '', head, '|---' * (head.count('|') - 1) + '|']
    for r in report['cells'] + [dict(t, sentence=f'**all {t["tag"]}**')
                                for t in report['tags']]:
        lines.append(f'| {r["sentence"]} | {r["tag"]} | {r["n"]} | {r["success"]:.2f} '
                     f'| {_cell(r["visual_error"], ".4f")} '
                     f'| {_cell(r.get("visual_error_arm"), ".4f")} '
                     f'| {_cell(r.get("visual_error_cubes"), ".4f")} '
                     f'| {_cell(r["proprio_error"], ".4f")} | {_cell(r["vp_error"], ".4f")} '
                     f'| {_cell(r["description_accuracy"], ".2f")} '
                     f'| {r["plan_seconds"]:.1f} |')
    if report.get('replan_every'):
        lines += ['', f'Perturbation: {report["perturb"]}; open loop against replanning every '
                      f'{report["replan_every"]} instants ({report["replan_every"] / 10:g} s; '
                      f'the past as {report.get("replan_past")}), the same scenes and plans:',
                  '',
                  '| group | n | open loop | replanning | s per replan |', '|---|---|---|---|---|']
        for t in report['tags']:
            lines.append(f'| {t["tag"]} | {t["n"]} | {t["success"]:.2f} | '
                         f'{_cell(t["success_replan"], ".2f")} | '
                         f'{_cell(t["replan_seconds"], ".2f")} |')
    elif report.get('perturb', 'none') != 'none':
        lines += ['', f'Perturbation: {report["perturb"]} (open loop).']
    c = report.get('contrast')
    if c and c['pairs']:
        lines += ['', f'Plan contrast (two sentences, one first frame; {c["pairs"]} pairs): '
                      f'{c["plans"]:.4f} (demos {c["demos"]:.4f}).']
    return '\n'.join(lines + _failure_lines(report)) + '\n'


def _failure_lines(report):
    """Return the Markdown lines of the failure tags: counts per tag of cells, failed scenes."""
    failed = [s for s in report['scenes'] if not s['success']]
    if not failed:
        return ['', 'Failures: none.']
    groups = [t for t in report['tags'] if 'failures' in t]
    head = '| failure | ' + ' | '.join(t['tag'] for t in groups) + ' | all |'
    lines = ['', f'Failures ({len(failed)} of {len(report["scenes"])} scenes, '
                 '`success.failure_tag`):', '', head, '|---' * (head.count('|') - 1) + '|']
    for name in FAILURE_TAGS:
        lines.append(f'| {name} | ' + ' | '.join(str(t['failures'][name]) for t in groups)
                     + f' | {report["failures"][name]} |')
    lines.append('')
    lines += [f'- {s["sentence"]} seed {s["seed"]} ({s["tag"]}): **{s["failure"]}**, '
              f'{s["failure_reason"]}' for s in failed]
    return lines


def _settings(report):
    """Return the planner's settings for the title when they are not the defaults."""
    p = report.get('planner')
    defaults = (DEFAULT_START, DEFAULT_PATIENCE, DEFAULT_LR)
    noun = '' if not p or p.get('hold_noun', DEFAULT_HOLD_NOUN) else 'noun fitted, '
    if not p or (p['start'], p['patience'], p['lr']) == defaults:
        return noun
    return f'start {p["start"]}, patience {p["patience"]}, lr {p["lr"]:g}, {noun}'


def run_from_cli(args, error):
    """Run ``fep evaluate`` from parsed arguments; raise ``error`` for user errors."""

    def log(text):      # progress on stderr, with --json too (stdout holds only the report)
        print(text, file=sys.stderr, flush=True)
    if args.replay and (args.perturb != 'none' or args.replan_every or args.montage
                        or args.describe_start != DEFAULT_START):
        raise error('--replay executes the recorded demos: --perturb, --replan-every, '
                    '--montage and --describe-start are for plans')
    try:
        if args.replay:
            report = evaluate_replay(args.checkpoint, cells=args.cells, grid=args.grid,
                                     per_cell=args.per_cell, seed=args.seed, bags=args.bags,
                                     log=log, actions=args.actions)
        else:
            report = evaluate(args.checkpoint, cells=args.cells, grid=args.grid,
                              per_cell=args.per_cell, seed=args.seed,
                              iterations=args.iterations, samples=args.samples,
                              device=args.device, batch=args.batch,
                              describe=not args.no_describe, bags=args.bags, log=log,
                              describe_method=args.describe_method, perturb=args.perturb,
                              describe_start=args.describe_start, montage_dir=args.montage,
                              replan_past=args.replan_past,
                              replan_every=args.replan_every, actions=args.actions,
                              hold_noun=not args.fit_noun,
                              **{k: getattr(args, k) for k in ('start', 'patience', 'lr')
                                 if getattr(args, k) is not None})
    except (CheckpointError, SentenceError, ValueError) as e:
        raise error(str(e))
    table = markdown(report)
    if args.markdown:
        write_text(args.markdown, table)
    print(json.dumps(report) if args.json else table)
