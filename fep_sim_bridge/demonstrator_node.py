"""demonstrator_node: perform sentences in the running simulator and mark the episodes.

Takes a sentence on ``/demo/command`` (``std_msgs/String``: ``grasp red``, or JSON
``{"sentence": "grasp red", "seed": 3, "grid": "test"}``) and, one command after another:

1. with ``reset_sim`` (default), lays out the scene for it: sets ``sim_node``'s ``seed``,
   ``grid`` and ``task`` parameters and calls ``/sim/reset``.  A plain sentence gets seed
   ``seed`` + the number of earlier commands of the same sentence (sentences sent with one
   seed share its scene, ``sim.layout``); a ``fep dataset`` demo is reproduced by sending the
   sentence, seed and grid of its marker as JSON;
2. plans it (``demonstrator.ScriptedPlanner``, the planner ``fep dataset`` uses) from the latest
   ``/sim/scene`` and sends the trajectory on ``/arm_controller/joint_trajectory``, stamped to
   start ``lead_s`` seconds later;
3. publishes ``/task/episode`` markers (JSON, ``core.episode.episode_marker``): ``start`` at the
   trajectory's start and ``end`` (T - 1) / 10 Hz later, once a joint state stamped then has
   arrived (a simulator behind real time sends its last frames late), with ``success`` judged
   (``success.judge``) from the scene observed then.  The markers' ``stamp_ns`` lie
   ``MARKER_MARGIN_S`` outside the motion so that the first and last frames fall between them.

Unknown sentences, impossible scenes and a simulator that does not answer get a clear log line
and an ``error`` marker; the node keeps running.
"""

import json
import queue
import sys
import threading
import time

from rcl_interfaces.srv import SetParameters
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory

from fep_language_robot.core.episode import GRIDS, episode_duration, episode_marker, marker_json
from fep_language_robot.core.joints import JOINT_NAMES
from fep_language_robot.core.language import SentenceError, parse, shown
from fep_language_robot.core.messages import joint_trajectory, time_ns
from fep_language_robot.core.node_main import Param, declare_params, run_node
from fep_sim_bridge.demonstrator import PlanError, ScriptedPlanner
from fep_sim_bridge.sim_client import SceneWatcher, lay_out
from fep_sim_bridge.success import judge

NAME = 'demonstrator_node'
PARAMS = {
    'seed': Param(0, 'first scene seed; a plain sentence gets seed + its earlier count', 0,
                  2**31 - 1),
    'grid': Param('train', 'object positions: train (10x10) or test (8x8)',
                  choices=('train', 'test')),
    'T': Param(50, 'frames per demo at 10 Hz: the episode lasts (T - 1) / 10 s', 2, 100000),
    'reset_sim': Param(True, 'lay out the scene for every demo (sim_node parameters + '
                             '/sim/reset); false: use the scene as it is'),
    'sim_node': Param('sim_node', 'name of the simulator node whose parameters are set'),
    'lead_s': Param(0.5, 'seconds from sending a trajectory to its start', 0.0, 60.0),
    'timeout_s': Param(10.0, 'seconds to wait for the simulator (services, scene)', 0.01,
                       3600.0),
    'home_tolerance': Param(0.05, 'largest joint error (rad, m) from HOME to start a demo',
                            0.0, 10.0),
}
# Start marker this much before the motion, end marker this much after, so that the frames at
# both ends lie between the markers despite delivery jitter.
MARKER_MARGIN_S = 0.01
# A frame stamped this close before the episode's end counts as its last (rounding of stamps).
STAMP_SLACK_NS = 1_000_000
MAX_QUEUE = 1000
# Seconds to wait for joint states at the home pose before a demo.
HOME_WAIT_S = 1.0


class CommandError(ValueError):
    """A command that cannot be performed; the message says why."""


def parse_command(text, seed, grid, counts):
    """Return (sentence, seed, grid) of a command (sentence or JSON); counts seeds per sentence.

    Raises ``SentenceError`` for an unknown sentence, ``CommandError`` for bad JSON fields.
    """
    text = text.strip()
    if text.startswith('{'):
        try:
            cmd = json.loads(text)
        except json.JSONDecodeError as e:
            raise CommandError(f'command is not valid JSON: {e}')
        if not isinstance(cmd, dict) or 'sentence' not in cmd:
            raise CommandError('a JSON command needs "sentence" (and optionally seed, grid)')
        sentence = parse(cmd['sentence']).sentence
        grid = cmd.get('grid', grid)
        if 'seed' in cmd:
            if not isinstance(cmd['seed'], int):
                raise CommandError(f'seed must be an integer, got {cmd["seed"]!r}')
            demo_seed = cmd['seed']
        else:
            demo_seed = seed + counts.get(sentence, 0)
    else:
        sentence = parse(text).sentence
        demo_seed = seed + counts.get(sentence, 0)
    if grid not in GRIDS:
        raise CommandError(f'unknown grid "{grid}", expected one of {", ".join(GRIDS)}')
    counts[sentence] = counts.get(sentence, 0) + 1
    return sentence, int(demo_seed), grid


class DemonstratorNode(Node):
    """Perform the sentences of ``/demo/command`` one after another (see the module doc)."""

    def __init__(self):
        super().__init__(NAME)
        self.p = declare_params(self, PARAMS)
        self.T = int(self.p['T'])
        episode_duration(self.T)   # validates T
        group = ReentrantCallbackGroup()
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.watcher = SceneWatcher()
        self.create_subscription(String, '/sim/scene', self.on_scene, latched,
                                 callback_group=group)
        self.create_subscription(JointState, '/joint_states',
                                 self.on_joints, 10,
                                 callback_group=group)
        # Its own mutually exclusive group: commands are parsed, counted and queued one at a
        # time, in the order they arrive (in the reentrant group two could swap).
        self.create_subscription(String, '/demo/command', self.on_command, 10,
                                 callback_group=MutuallyExclusiveCallbackGroup())
        self.pub_traj = self.create_publisher(JointTrajectory,
                                              '/arm_controller/joint_trajectory', 10)
        self.pub_episode = self.create_publisher(String, '/task/episode', 10)
        sim = str(self.p['sim_node']).strip('/')
        self.set_params = self.create_client(SetParameters, f'/{sim}/set_parameters',
                                             callback_group=group)
        self.reset = self.create_client(Trigger, '/sim/reset', callback_group=group)
        self.counts = {}
        self.commands = queue.Queue(MAX_QUEUE)
        self.stopping = threading.Event()
        self.worker = threading.Thread(target=self.work, name='demonstrator', daemon=True)
        self.worker.start()
        self.get_logger().info('waiting for sentences on /demo/command')

    # -- callbacks (executor threads) --------------------------------------------------------

    def on_scene(self, msg):
        """Keep the latest scene."""
        try:
            self.watcher.on_scene(msg.data)
        except ValueError as e:
            self.get_logger().error(f'ignored {e}')

    def on_joints(self, msg):
        """Keep the latest joint state and its stamp."""
        self.watcher.on_joints(msg.name, msg.position, time_ns(msg.header.stamp))

    def on_command(self, msg):
        """Queue a command, or publish an error marker for one that cannot be performed."""
        try:
            sentence, seed, grid = parse_command(msg.data, int(self.p['seed']),
                                                 str(self.p['grid']), self.counts)
        except (SentenceError, CommandError) as e:
            text = shown(msg.data, 200)      # a 100 kB command must not fill the logs
            self.fail(text, None, None, f'unknown command "{text}": {e}')
            return
        try:
            self.commands.put_nowait((sentence, seed, grid))
        except queue.Full:
            self.fail(sentence, seed, grid, f'{MAX_QUEUE} commands queued already')
            return
        self.get_logger().info(f'queued "{sentence}" (seed {seed}, grid {grid})')

    def fail(self, sentence, seed, grid, error):
        """Log ``error`` and publish it as an ``error`` marker."""
        self.get_logger().error(error)
        self.publish_marker(episode_marker('error', sentence, seed, grid, {}, self.T,
                                           success=False, reason=error, source='live',
                                           error=error))

    def publish_marker(self, marker):
        """Publish an episode marker on ``/task/episode``."""
        self.pub_episode.publish(String(data=marker_json(marker)))

    # -- the worker thread: one demo at a time -----------------------------------------------

    def work(self):
        """Perform queued commands until the node closes."""
        planner = ScriptedPlanner()    # its PyBullet connection belongs to this thread
        try:
            while not self.stopping.is_set():
                try:
                    sentence, seed, grid = self.commands.get(timeout=0.2)
                except queue.Empty:
                    continue
                try:
                    self.perform(planner, sentence, seed, grid)
                except (CommandError, PlanError) as e:
                    self.fail(sentence, seed, grid, f'"{sentence}" (seed {seed}): {e}')
        finally:
            planner.close()

    def sleep_until(self, t_ns):
        """Sleep until the node's clock reads ``t_ns`` (or the node closes)."""
        while not self.stopping.is_set():
            left = (t_ns - self.get_clock().now().nanoseconds) * 1e-9
            if left <= 0:
                return
            time.sleep(min(left, 0.05))

    def perform(self, planner, sentence, seed, grid):
        """Lay out, plan, send and mark one demo; judge it from the scene at its end."""
        timeout = float(self.p['timeout_s'])
        if bool(self.p['reset_sim']):
            scene = lay_out(self.set_params, self.reset, self.watcher, seed, grid, sentence,
                            timeout, CommandError)
        else:
            scene = self.watcher.wait_scene(lambda s: True, timeout, CommandError)
            seed, grid = scene['seed'], scene['grid']
        self.watcher.wait_home(float(self.p['home_tolerance']), HOME_WAIT_S, CommandError,
                               self.stopping)
        plan = planner.plan(sentence, scene, self.T)
        start_ns = self.get_clock().now().nanoseconds + int(float(self.p['lead_s']) * 1e9)
        self.pub_traj.publish(joint_trajectory(JOINT_NAMES, plan.times, plan.positions,
                                               start_ns))
        margin = int(MARKER_MARGIN_S * 1e9)
        end_ns = start_ns + int(round(plan.duration * 1e9))
        self.sleep_until(start_ns - margin)
        self.publish_marker(episode_marker('start', sentence, seed, grid, plan.cells, self.T,
                                           source='live', stamp_ns=start_ns - margin))
        self.get_logger().info(f'performing "{sentence}" (seed {seed}, grid {grid})')
        self.sleep_until(end_ns + margin)
        self.watcher.wait_stamp(end_ns - STAMP_SLACK_NS, timeout, CommandError, self.stopping)
        ok, reason = judge(plan.goal, self.watcher.scene)
        self.publish_marker(episode_marker('end', sentence, seed, grid, plan.cells, self.T,
                                           success=ok, reason=reason, source='live',
                                           stamp_ns=end_ns + margin))
        log = self.get_logger().info if ok else self.get_logger().warn
        log(f'"{sentence}" (seed {seed}): {"success" if ok else "failure"}: {reason}')

    def close(self):
        """Stop the worker thread."""
        self.stopping.set()
        self.worker.join(5.0)


def main(argv=None):
    """Run the demonstrator node."""
    return run_node(DemonstratorNode, NAME, __doc__, PARAMS, argv)


if __name__ == '__main__':
    sys.exit(main())
