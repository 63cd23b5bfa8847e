"""The closed loop on this machine: say a sentence, plan, execute, judge, describe (``make demo``).

Starts ``sim_node``, ``planner_node`` and ``describer_node`` as processes (as a launch file
would; their logs go to ``OUT/logs/``), then for each goal sentence:

1. lays out a scene for it (``sim_node``'s ``seed``, ``grid`` and ``task`` parameters, then
   ``/sim/reset``; goal i gets seed ``seed + i``) and waits for the arm at home;
2. sends the sentence on ``/goal`` and waits for the planner's ``done`` status, its trajectory
   and its imagined frames; the planner executes the plan on the arm;
3. records the camera while the arm moves, resampled to the plan's T instants with the loader's
   rule, and judges the task with the success test (``success.judge``): its goal comes from the
   sentence and the ``/sim/scene`` before, the verdict from the ``/sim/scene`` after;
4. waits for the describer's sentence for that trajectory.

It prints a table (sentence, whether the cell was trained or held out, planning seconds, task
success, described sentence), writes ``OUT/NN_<sentence>.png`` per goal (imagined frames above
the frames the camera saw, every ``FRAME_EVERY``-th instant, upscaled) and ``OUT/results.json``.
Plans and descriptions default to 20 iterations x 5 samples (the library's default is 50) so
that the demo ends in a few minutes on a CPU.  Ctrl-C, SIGTERM or an error stops every process
it started.
"""

import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import rclpy
from rcl_interfaces.srv import SetParameters
from rclpy.executors import MultiThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import String
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory

from fep_language_robot.checkpoint import read_checkpoint
from fep_language_robot.core.atomic import write_text
from fep_language_robot.core.language import parse
from fep_language_robot.core.node_main import receive_ns
from fep_language_robot.data import image_to_rgb
from fep_language_robot.inference import default_checkpoint, resize_frames
from fep_language_robot.montage import montage, png_name, write_png
from fep_language_robot.observations import SENSOR_QOS, ObservationBuffer, WindowError
from fep_language_robot.splits import make_split
from fep_sim_bridge.sim_client import SceneWatcher, lay_out
from fep_sim_bridge.success import judge, task_goal

DEFAULT_OUT = 'runs/demo'
# Default goals: this many training cells and held-out cells of the checkpoint's split.
N_TRAIN_GOALS = 2
N_HELD_OUT_GOALS = 2
# Seconds to wait: for the nodes to come up, for a plan, for a description, for a reset.
START_TIMEOUT_S = 120.0
PLAN_TIMEOUT_S = 300.0
DESCRIBE_TIMEOUT_S = 300.0
RESET_TIMEOUT_S = 20.0
# After the trajectory's last point, the arm and the cubes settle this long before judging.
SETTLE_S = 0.5
HOME_TOLERANCE = 0.05
# A plan's frame 0 (the frame it was planned from) and the camera at the start of its execution
# show the same resting scene: they differ by rendering noise (< 0.1 of 255 measured), where two
# layouts of the five cubes differ by 5-8.  Above this the plan is flagged.
FRAME0_TOLERANCE = 2.0
NODES = (('sim_node', 'fep_sim_bridge.sim_node'),
         ('planner_node', 'fep_language_robot.planner_node'),
         ('describer_node', 'fep_language_robot.describer_node'))


class DemoError(RuntimeError):
    """The demo cannot go on; the message says why (and where the logs are)."""


@dataclass
class GoalResult:
    """What happened to one goal."""

    sentence: str
    cell: str                 # 'train', 'held out' or '' (no split in the checkpoint)
    seed: int
    planning_s: float = None
    loss: float = None
    success: bool = None
    reason: str = ''
    described: str = None
    confidence: float = None
    png: str = ''
    error: str = ''
    frame0_diff: float = None  # mean |imagined frame 0 - camera at execution start|, 0-255


def frame0_differs(result):
    """Whether the plan started from another scene than the camera showed as it executed."""
    return result.frame0_diff is not None and result.frame0_diff > FRAME0_TOLERANCE


def default_goals(split, n_train=N_TRAIN_GOALS, n_held_out=N_HELD_OUT_GOALS):
    """Pick goals from a split ({'train': [...], 'test': [...]}): spread over its cells.

    Without a split, one sentence of each verb kind.
    """
    if not split or not split.get('train'):
        return ['grasp red .', 'move blue left .', 'put yellow on green .']

    def spread(cells, n):
        cells = list(cells)
        if len(cells) <= n:
            return cells
        return [cells[int(i * len(cells) / n)] for i in range(n)]
    train, test = spread(split['train'], n_train), spread(split.get('test') or [], n_held_out)
    out = []
    for i in range(max(len(train), len(test))):
        out += train[i:i + 1] + test[i:i + 1]
    return out


def cell_kind(sentence, split):
    """Return 'train', 'held out' or '' for a sentence and a split."""
    if not split:
        return ''
    if sentence in split.get('train', []):
        return 'train'
    return 'held out' if sentence in split.get('test', []) else 'not in split'


def format_table(results):
    """Return the results as a Markdown table."""
    rows = ['| goal | cell | planning (s) | task success | described as |',
            '|---|---|---|---|---|']
    for r in results:
        plan = f'{r.planning_s:.2f}' if r.planning_s is not None else '-'
        if r.error:
            ok = f'error: {r.error}'
        else:
            ok = ('yes' if r.success else f'no ({r.reason})') if r.success is not None else '-'
        said = r.described if r.described is not None else '-'
        if r.confidence is not None:
            said += f' ({r.confidence:.2f})'
        if frame0_differs(r):
            ok += f'; planned from another scene (frame 0 differs by {r.frame0_diff:.1f})'
        rows.append(f'| {r.sentence} | {r.cell or "-"} | {plan} | {ok} | {said} |')
    done = [r for r in results if r.success is not None]
    right = [r for r in results if r.described == r.sentence]
    rows.append('')
    stale = sum(frame0_differs(r) for r in results)
    rows.append(f'task success {sum(r.success for r in done)}/{len(results)}, described '
                f'correctly {len(right)}/{len(results)}, planned from another scene than the '
                f'camera showed {stale}/{len(results)}')
    return '\n'.join(rows)


class Processes:
    """Child processes of the demo, stopped together (SIGINT, then SIGKILL)."""

    def __init__(self, log_dir, env):
        self.log_dir, self.env = Path(log_dir), env
        self.procs = {}

    def start(self, name, module, params):
        """Start ``python -m module --ros-args -p k:=v ...`` with its log in ``log_dir``."""
        self.log_dir.mkdir(parents=True, exist_ok=True)
        args = [sys.executable, '-m', module, '--ros-args']
        for k, v in params.items():
            args += ['-p', f'{k}:={json.dumps(v) if isinstance(v, bool) else v}']
        log = open(self.log_dir / f'{name}.log', 'w')
        self.procs[name] = (subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT,
                                             env=self.env, start_new_session=True), log)

    def log_tail(self, name, lines=15):
        """Return the last lines of a process's log."""
        path = self.log_dir / f'{name}.log'
        text = path.read_text(errors='replace') if path.exists() else ''
        return '\n'.join(text.splitlines()[-lines:])

    def check(self):
        """Raise DemoError if a process has ended."""
        for name, (p, _) in self.procs.items():
            if p.poll() is not None:
                raise DemoError(f'{name} exited with status {p.returncode}; its log '
                                f'({self.log_dir / (name + ".log")}) ends with:\n'
                                + self.log_tail(name))

    def stop(self, timeout_s=10.0):
        """Stop every process: SIGINT, wait, then SIGKILL what is left."""
        for p, _ in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        end = time.monotonic() + timeout_s
        for p, log in self.procs.values():
            try:
                p.wait(max(0.1, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
            log.close()


class DemoNode(Node):
    """The demo's own ROS node, in its own context on ``domain``, spinning on a thread.

    It talks to the simulator, planner and describer; ``close()`` stops it.
    """

    def __init__(self, domain):
        context = rclpy.Context()
        rclpy.init(context=context, domain_id=domain)
        super().__init__('demo', context=context)
        self.lock = threading.Condition()
        self.camera = ObservationBuffer(2000)
        self.sim = SceneWatcher()
        self.planner_status, self.describer_status = [], []
        self.trajectories, self.imagined = [], []
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.create_subscription(Image, '/camera/image_raw', self.on_image,
                                 SENSOR_QOS)
        self.create_subscription(JointState, '/joint_states', self.on_joints,
                                 SENSOR_QOS)
        self.create_subscription(String, '/sim/scene', lambda m: self.sim.on_scene(m.data),
                                 latched)
        self.create_subscription(String, '/planner/status',
                                 lambda m: self.add(self.planner_status, json.loads(m.data)),
                                 100)
        self.create_subscription(String, '/describer/status',
                                 lambda m: self.add(self.describer_status, json.loads(m.data)),
                                 100)
        self.create_subscription(JointTrajectory, '/planner/joint_trajectory',
                                 lambda m: self.add(self.trajectories, m), 10)
        self.create_subscription(Image, '/planner/imagined/image_raw',
                                 lambda m: self.add(self.imagined, m), 100)
        self.pub_goal = self.create_publisher(String, '/goal', 10)
        self.set_params = self.create_client(SetParameters, '/sim_node/set_parameters')
        self.reset_srv = self.create_client(Trigger, '/sim/reset')
        self.spin_executor = MultiThreadedExecutor(num_threads=2, context=context)
        self.spin_executor.add_node(self)
        self.spinner = threading.Thread(target=self.spin_executor.spin, daemon=True)
        self.spinner.start()

    def close(self):
        """Stop spinning and shut the node's context down."""
        context = self.context
        self.spin_executor.shutdown(timeout_sec=2.0)
        self.destroy_node()
        rclpy.try_shutdown(context=context)

    def now_ns(self):
        """Return the node's clock in nanoseconds."""
        return self.get_clock().now().nanoseconds

    def add(self, items, item):
        """Append ``item`` to a list of received messages and wake the waiters."""
        with self.lock:
            items.append(item)
            self.lock.notify_all()

    def on_image(self, msg, info):
        """Keep a camera frame, timed by its arrival."""
        self.camera.add_frame(receive_ns(self, info), image_to_rgb(msg))

    def on_joints(self, msg, info):
        """Keep a joint state, timed by its arrival."""
        self.camera.add_joint_state(receive_ns(self, info), msg.name, msg.position)
        self.sim.on_joints(msg.name, msg.position)

    def wait(self, cond, timeout_s, what, procs=None):
        """Wait until ``cond()`` (called under the lock) is true; DemoError after timeout_s."""
        end = time.monotonic() + timeout_s
        with self.lock:
            while True:
                value = cond()
                if value:
                    return value
                if procs is not None:
                    procs.check()
                left = end - time.monotonic()
                if left <= 0:
                    raise DemoError(f'timed out after {timeout_s:.0f} s waiting for {what}')
                self.lock.wait(min(left, 0.2))

    def lay_out(self, seed, grid, sentence):
        """Set sim_node's layout parameters, reset it, wait for the scene and the arm at home."""
        scene = lay_out(self.set_params, self.reset_srv, self.sim, seed, grid, sentence,
                        RESET_TIMEOUT_S, DemoError)
        t_reset = self.now_ns()
        self.sim.wait_home(HOME_TOLERANCE, RESET_TIMEOUT_S, DemoError)
        self.camera.wait_latest(t_reset, RESET_TIMEOUT_S)
        return scene


def load_split(checkpoint):
    """Return the split a checkpoint was trained on ({'train': [...], 'test': [...]}) or None."""
    split = read_checkpoint(checkpoint).get('split')
    if not isinstance(split, dict) or 'group' not in split:
        return None
    return make_split(split['group'], int(split.get('seed', 0))).to_json()


def run_goal(client, procs, i, sentence, seed, grid, split, out):
    """Plan, execute, judge and describe one goal; return its GoalResult."""
    result = GoalResult(sentence=sentence, cell=cell_kind(sentence, split), seed=seed)
    scene0 = client.lay_out(seed, grid, sentence)
    try:
        goal = task_goal(sentence, scene0)      # what success means in this scene
    except KeyError as e:
        result.error = f'no goal for the success test: {e.args[0]}'
        return result
    with client.lock:
        n_status, n_desc = len(client.planner_status), len(client.describer_status)
        n_traj, n_img = len(client.trajectories), len(client.imagined)
    client.pub_goal.publish(String(data=sentence))
    print(f'[{i + 1}] "{sentence}" (seed {seed}): planning ...', flush=True)

    def final_status():
        for s in client.planner_status[n_status:]:
            if s.get('sentence') == sentence and s['state'] in ('done', 'error'):
                return s
    status = client.wait(final_status, PLAN_TIMEOUT_S, f'the plan of "{sentence}"', procs)
    if status['state'] == 'error':
        result.error = status['reason']
        return result
    result.planning_s, result.loss = status['seconds'], status['loss']
    T = status['points']
    client.wait(lambda: len(client.trajectories) > n_traj
                and len(client.imagined) >= n_img + T, 10.0, 'the plan\'s messages', procs)
    with client.lock:
        imagined = client.imagined[n_img:n_img + T]
    imagined = np.stack([image_to_rgb(m) for m in imagined])
    t0, duration = status['t0_ns'], status['duration']
    end = t0 + int((duration + SETTLE_S) * 1e9)
    print(f'[{i + 1}] planned in {status["seconds"]:.2f} s (L^g {status["loss"]:.3f}); '
          f'executing {duration:.1f} s ...', flush=True)
    client.wait(lambda: client.now_ns() >= end, duration + 30.0, 'the end of the execution',
                procs)
    result.success, result.reason = judge(goal, client.sim.scene)
    try:
        observed, _ = client.camera.window(t0, t0 + int(duration * 1e9), T)
    except WindowError as e:      # the PNG gets no camera row, the table says why
        observed = None
        result.error = f'no camera frames of the execution: {e}'
    if observed is not None:      # at the model's resolution, as fep evaluate compares them
        observed = resize_frames(observed, imagined.shape[1])
        result.frame0_diff = round(float(np.abs(imagined[0].astype(np.float32)
                                                - observed[0].astype(np.float32)).mean()), 3)
    if frame0_differs(result):
        print(f'[{i + 1}] warning: the plan\'s frame 0 differs from the camera at the start '
              f'of its execution by {result.frame0_diff:.1f} (of 255; the same scene: < '
              f'{FRAME0_TOLERANCE:g}): planned from another scene', flush=True)

    def description():
        for s in client.describer_status[n_desc:]:
            if s.get('trigger') == 'trajectory' and s['window']['start_ns'] >= t0 - 10**9:
                return s
    d = client.wait(description, DESCRIBE_TIMEOUT_S, 'the description', procs)
    if d['state'] == 'done':
        result.described, result.confidence = d['sentence'], d['confidence']
    else:
        result.described = f'({d["reason"]})'
    path = Path(out) / png_name(i, sentence)
    write_png(path, montage(imagined, observed))
    result.png = str(path)
    print(f'[{i + 1}] success: {result.success} ({result.reason}); described as '
          f'"{result.described}"', flush=True)
    return result


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def run_demo(goals=None, checkpoint=None, seed=0, grid='test', iterations=20, samples=5,
             out=DEFAULT_OUT, domain=None, device='auto'):
    """Run the demo (see the module docstring); return the list of GoalResults."""
    checkpoint = checkpoint or default_checkpoint()
    split = load_split(checkpoint)
    goals = [parse(g).sentence for g in (goals or default_goals(split))]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if domain is None:
        domain = int(os.environ.get('ROS_DOMAIN_ID', '0'))
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain))
    env['PYTHONPATH'] = os.pathsep.join(
        [str(Path(__file__).resolve().parents[1])] + env.get('PYTHONPATH', '').split(os.pathsep))
    procs = Processes(out / 'logs', env)
    client = None
    results = []
    t_start = time.monotonic()
    # SIGTERM (e.g. from timeout or CI) stops the nodes as Ctrl-C does.
    main_thread = threading.current_thread() is threading.main_thread()
    old_term = signal.signal(signal.SIGTERM, _interrupt) if main_thread else None
    try:
        model = {'checkpoint': str(checkpoint), 'iterations': iterations, 'samples': samples,
                 'device': device}
        procs.start('sim_node', NODES[0][1], {'seed': seed, 'grid': grid})
        procs.start('planner_node', NODES[1][1], dict(model, execute=True))
        procs.start('describer_node', NODES[2][1], dict(model, triggers='[trajectory]'))
        print(f'started {", ".join(n for n, _ in NODES)} (ROS domain {domain}, logs in '
              f'{out / "logs"}); checkpoint {checkpoint}', flush=True)
        client = DemoNode(domain)
        client.wait(lambda: client.pub_goal.get_subscription_count() > 0
                    and client.count_publishers('/describer/status') > 0
                    and client.sim.joints is not None, START_TIMEOUT_S, 'the nodes to start',
                    procs)
        print(f'nodes up after {time.monotonic() - t_start:.1f} s', flush=True)
        for i, sentence in enumerate(goals):
            results.append(run_goal(client, procs, i, sentence, seed + i, grid, split, out))
    finally:
        if client is not None:
            client.close()
        procs.stop()
        if main_thread:
            signal.signal(signal.SIGTERM, old_term)
    write_text(out / 'results.json', json.dumps([asdict(r) for r in results], indent=1))
    print()
    print(format_table(results))
    print(f'\n{len(results)} goals in {time.monotonic() - t_start:.0f} s; imagined (top) and '
          f'camera (bottom) frames: {out}/*.png; results: {out / "results.json"}')
    return results
