"""Offline datasets: demos generated with ``ArmSim`` stepped directly, written as a rosbag2 bag.

The bag holds exactly what a live recording of ``sim_node`` + ``demonstrator_node`` +
``recorder_node`` holds (same topics, types, rates and markers, see ``core.episode``),
only generated faster than real time:

- ``/joint_states`` (``sensor_msgs/JointState``, the 6 joints in ``JOINT_NAMES`` order, position
  and velocity) and ``/camera/image_raw`` (``sensor_msgs/Image`` rgb8 64x64) every 1 / 20 Hz,
  stamped with their bag time;
- ``/sim/scene`` (``std_msgs/String``) after every reset and at a tick whenever it changed;
- ``/task/episode`` (``std_msgs/String``) start and end markers.

Timeline of one demo (bag time; the first reset is at ``START_NS``): reset (scene) at t_r,
``LEAD_TICKS`` frames of the arm at rest at t_r + k / 20 Hz, then at t0 = t_r + LEAD_TICKS / 20 Hz
the start marker and the trajectory's time 0, frames at t0 + k / 20 Hz up to the end marker at
t0 + (T - 1) / 10 Hz (also a frame time), then the next reset one tick later.  The plan is made
from the last scene published before t0, as ``demonstrator_node`` does live.

Scenes shared by sentences (``scene_groups``): the demos of a round (one attempt of every
cell still short of ``per_cell``) are grouped into scenes of up to ``share`` sentences, so that
the same initial scene is demonstrated with several sentences and only the sentence tells the
tasks apart.  The cells are taken in an order shuffled per round (``default_rng([seed,
round])``, so partners change); each joins the first scene of the round with room whose
layout it shares (``sim.shares_scene``: the same five cubes as draw 0 of the scene's seed) and
otherwise opens a scene on the next unused seed it shares (seeds it would not share are
skipped and stay unused).  Scene seeds therefore run ``seed``, ``seed + 1``, ... over the whole
bag, about demos / ``share`` of them; ``share`` 1 gives every scene one sentence.  A failed demo
(its success test fails, see ``success.judge``) is not written, counted as rejected, and
its cell tries again in the next round (at most ``per_cell + MAX_EXTRA_ATTEMPTS`` attempts per
cell).  Rounds visit every cell, so a bag cut short by Ctrl-C holds about as many demos of
every cell.  Only whole, successful demos are ever written, and the bag is closed properly on
Ctrl-C.
"""

import contextlib
import shutil
import signal
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from fep_language_robot.core.episode import (DEFAULT_T, GRIDS, LIVE_RATE_HZ, episode_marker,
                                             marker_json, scene_json)
from fep_language_robot.core.joints import JOINT_NAMES
from fep_language_robot.core.language import ALL_TASKS, parse
from fep_sim_bridge.bags import BagError, BagWriter, image_msg, joint_state_msg, string_msg
from fep_sim_bridge.demonstrator import PlanError, ScriptedPlanner
from fep_sim_bridge.sim import PHYSICS_HZ, ArmSim, shares_scene, twin_scene
from fep_sim_bridge.success import judge

START_NS = 1_000_000_000
LEAD_TICKS = 4
MAX_EXTRA_ATTEMPTS = 20
DEFAULT_SHARE = 4
# Seeds tried for a scene of its own before a task takes its own draw of the next seed.
MAX_SEED_SKIPS = 200
TICK_NS = int(round(1e9 / LIVE_RATE_HZ))
STEPS_PER_TICK = int(round(PHYSICS_HZ / LIVE_RATE_HZ))


class DemoRunner:
    """Run demos offline and return their messages: [(topic, t_ns, kind, payload)].

    ``kind`` is ``joints`` (positions, velocities), ``image`` (uint8 RGB) or ``text`` (JSON
    string); ``write_messages`` turns them into bag messages.
    """

    def __init__(self, T=DEFAULT_T, render=True):
        self.T = int(T)
        self.render = render
        self.sim = ArmSim()
        self.planner = ScriptedPlanner()

    def close(self):
        """Release both PyBullet connections."""
        self.sim.close()
        self.planner.close()

    def _tick(self, out, t_ns, last_scene):
        q, v, rgb, scene, last_scene = self.sim.observe(last_scene, self.render)
        out.append(('/joint_states', t_ns, 'joints', (q, v)))
        if rgb is not None:
            out.append(('/camera/image_raw', t_ns, 'image', rgb))
        if scene is not None:
            out.append(('/sim/scene', t_ns, 'text', scene_json(scene)))
        return last_scene

    def run(self, sentence, seed, grid, t_reset_ns, twin=False):
        """Run one demo from its reset at ``t_reset_ns``; return (messages, end_ns, end marker).

        ``twin``: for ``put Y on Y``, carry the other cube of colour Y (``sim.twin_scene``).
        """
        sentence = parse(sentence).sentence
        sim, out = self.sim, []
        sim.reset(seed, grid, sentence)
        scene = sim.scene()
        out.append(('/sim/scene', t_reset_ns, 'text', scene_json(scene)))
        t = t_reset_ns
        for _ in range(LEAD_TICKS):
            scene = self._tick(out, t, scene)
            sim.step(STEPS_PER_TICK)
            t += TICK_NS
        cells = {c['id']: c['cell'] for c in scene['cubes']}
        try:
            plan = self.planner.plan(sentence, twin_scene(sentence, scene) if twin else scene,
                                     self.T)
        except PlanError as e:
            end = episode_marker('end', sentence, seed, grid, cells, self.T, success=False,
                                 reason=f'no plan: {e}')
            return [], t, end
        start = episode_marker('start', sentence, seed, grid, cells, self.T)
        out.append(('/task/episode', t, 'text', marker_json(start)))
        sim.follow(plan.trajectory())
        n_ticks = int(round(plan.duration * LIVE_RATE_HZ))
        for k in range(n_ticks + 1):
            scene = self._tick(out, t, scene)
            if k < n_ticks:
                sim.step(STEPS_PER_TICK)
                t += TICK_NS
        ok, reason = judge(plan.goal, sim.scene())
        end = episode_marker('end', sentence, seed, grid, cells, self.T, success=ok,
                             reason=reason)
        out.append(('/task/episode', t, 'text', marker_json(end)))
        return out, t, end


@contextlib.contextmanager
def sigint_deferred():
    """Hold Ctrl-C (SIGINT) until the block has run; then act on it as the process would have.

    Main thread only (Python runs signal handlers there; elsewhere the block just runs).
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    got = []
    old = signal.signal(signal.SIGINT, lambda signum, frame: got.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)
    if got and callable(old):
        old(signal.SIGINT, None)        # the default handler raises KeyboardInterrupt
    elif got and old == signal.SIG_DFL:
        raise KeyboardInterrupt


def write_messages(writer, messages):
    """Write ``DemoRunner`` messages into a ``bags.BagWriter``."""
    for topic, t_ns, kind, payload in messages:
        if kind == 'joints':
            msg = joint_state_msg(t_ns, JOINT_NAMES, payload[0], payload[1])
        elif kind == 'image':
            msg = image_msg(t_ns, payload)
        else:
            msg = string_msg(payload)
        writer.write(topic, t_ns, msg)


def cell_tasks(cells):
    """Return the tasks of ``cells`` (sentences; None or empty: all 40), without repeats."""
    if not cells:
        return list(ALL_TASKS)
    tasks = []
    for c in cells:
        t = parse(c)
        if t not in tasks:
            tasks.append(t)
    return tasks


def scene_groups(tasks, grid, next_seed, share, order_seed):
    """Group one demo of each of ``tasks`` into shared scenes (see the module docstring).

    Return ([(scene seed, [tasks])], the next unused seed).  ``order_seed`` seeds the order in
    which the tasks are taken.
    """
    order = [tasks[i] for i in np.random.default_rng(order_seed).permutation(len(tasks))]
    groups = []
    for task in order:
        for seed, members in groups:
            if len(members) < share and shares_scene(task, seed, grid):
                members.append(task)
                break
        else:
            seed = next_seed
            while (not shares_scene(task, seed, grid)
                   and seed < next_seed + MAX_SEED_SKIPS):
                seed += 1
            groups.append((seed, [task]))
            next_seed = seed + 1
    return groups, next_seed


def generate(out, per_cell=10, cells=None, grid='train', seed=0, T=DEFAULT_T, progress=True,
             render=True, share=DEFAULT_SHARE):
    """Generate ``per_cell`` successful demos of every cell into a new bag ``out``.

    Scenes are shared by up to ``share`` sentences (see the module docstring).  Return a
    summary dict: demos kept, attempts, rejected demos (sentence, seed, reason), cells that fell
    short, scenes and the sentences per scene, the seeds used, seconds and demos per second.
    Raises ``SentenceError`` for a bad cell, ``ValueError`` for a bad grid or count and
    ``bags.BagError`` if ``out`` exists.
    """
    if grid not in GRIDS:
        raise ValueError(f'unknown grid "{grid}", expected one of {", ".join(GRIDS)}')
    if int(per_cell) < 1:
        raise ValueError(f'--per-cell must be at least 1, got {per_cell}')
    if int(share) < 1:
        raise ValueError(f'--share must be at least 1, got {share}')
    tasks = cell_tasks(cells)
    out = Path(out)
    if out.exists():
        raise BagError(f'{out} exists already; bags are never overwritten')
    out.parent.mkdir(parents=True, exist_ok=True)
    kept = {t.sentence: 0 for t in tasks}
    tried = {t.sentence: 0 for t in tasks}
    rejected = []
    scenes = {}
    limit = per_cell + MAX_EXTRA_ATTEMPTS
    runner = DemoRunner(T, render=render)
    bar = None
    if progress:
        bar = tqdm(total=per_cell * len(tasks), unit='demo', desc=out.name)
    t_ns = START_NS
    next_seed = int(seed)
    started = time.perf_counter()
    interrupted = False
    try:
        with BagWriter(out) as writer:
            for r in range(limit):
                short = [t for t in tasks
                         if kept[t.sentence] < per_cell and tried[t.sentence] < limit]
                if not short:
                    break
                groups, next_seed = scene_groups(short, grid, next_seed, int(share),
                                                 [int(seed), r])
                for scene_seed, members in groups:
                    for task in members:
                        s = task.sentence
                        tried[s] += 1
                        messages, t_end, end = runner.run(s, scene_seed, grid, t_ns)
                        if end['success']:
                            with sigint_deferred():   # a demo whole in the bag, and counted
                                write_messages(writer, messages)
                                t_ns = t_end + TICK_NS
                                kept[s] += 1
                                scenes.setdefault(scene_seed, []).append(s)
                            if bar:
                                bar.update(1)
                            continue
                        rejected.append({'sentence': s, 'seed': scene_seed,
                                         'reason': end['reason']})
                        if bar:
                            bar.set_postfix(rejected=len(rejected))
    except KeyboardInterrupt:
        interrupted = True
    finally:
        if bar:
            bar.close()
        runner.close()
    seconds = time.perf_counter() - started
    short = [{'sentence': s, 'kept': k} for s, k in kept.items() if k < per_cell]
    n = sum(kept.values())
    attempts = sum(tried.values())
    return {'out': str(out), 'grid': grid, 'seed': int(seed), 'T': int(T),
            'per_cell': int(per_cell), 'cells': len(tasks), 'share': int(share), 'demos': n,
            'attempts': attempts, 'rejected': len(rejected), 'rejected_demos': rejected,
            'short_cells': short, 'scenes': len(scenes),
            'sentences_per_scene': round(n / len(scenes), 3) if scenes else None,
            'seeds': [min(scenes), max(scenes)] if scenes else None,
            'interrupted': interrupted, 'seconds': round(seconds, 3),
            'demos_per_s': round(attempts / seconds, 3) if seconds > 0 else None}


def format_summary(s):
    """Return the human-readable summary printed by ``fep dataset``."""
    lines = [f'{s["out"]}: {s["demos"]} demos kept of {s["attempts"]} attempts '
             f'({s["cells"]} cells x {s["per_cell"]}, grid {s["grid"]}, seed {s["seed"]}), '
             f'{s["rejected"]} rejected, {s["seconds"]:.1f} s '
             f'({s["demos_per_s"]} demos/s)']
    if s['scenes']:
        lines.append(f'  {s["scenes"]} scenes (seeds {s["seeds"][0]}..{s["seeds"][1]}), '
                     f'{s["sentences_per_scene"]} sentences per scene (--share {s["share"]})')
    for r in s['rejected_demos']:
        lines.append(f'  rejected: {r["sentence"]} seed {r["seed"]}: {r["reason"]}')
    for c in s['short_cells']:
        lines.append(f'  short: {c["sentence"]} has {c["kept"]} demos')
    if s['interrupted']:
        lines.append('  interrupted: the bag holds the demos finished before Ctrl-C')
    return '\n'.join(lines)


def bench(per_cell=1, grid='train', seed=0):
    """Time ``per_cell`` demos of each of the 40 cells, written to a temporary bag.

    Return figures: demos, seconds, demos per second, seconds per demo and the extrapolated
    time of a 400-demo dataset.
    """
    tmp = Path(tempfile.mkdtemp(prefix='fep_bench_'))
    try:
        s = generate(tmp / 'bench', per_cell=per_cell, cells=None, grid=grid, seed=seed,
                     progress=False)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    per_demo = s['seconds'] / s['attempts']
    return {'demos': s['attempts'], 'kept': s['demos'], 'seconds': s['seconds'],
            'demos_per_s': round(1.0 / per_demo, 3), 's_per_demo': round(per_demo, 4),
            'minutes_for_400': round(400 * per_demo / 60.0, 2), 'grid': grid, 'seed': seed,
            'rendered': True}
