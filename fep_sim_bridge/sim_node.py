"""sim_node: the PyBullet arm stepped in real time, as a ROS 2 robot driver with a camera.

Publishes ``/joint_states`` (``sensor_msgs/JointState``: the 6 joints by name, position and
velocity) and ``/camera/image_raw`` (``sensor_msgs/Image`` rgb8 64x64, sensor-data QoS) at
``rate`` Hz, and ``/sim/scene`` (``std_msgs/String`` JSON, see ``core.episode``;
reliable, transient local so late subscribers get the last one) after every reset and at a
tick whenever it changed.  Executes ``trajectory_msgs/JointTrajectory`` from
``/arm_controller/joint_trajectory`` as a joint trajectory controller does (positions
interpolated linearly by ``time_from_start``; a non-zero ``header.stamp`` is the start time;
a new trajectory replaces the running one).  ``/sim/reset`` (``std_srvs/Trigger``) lays out a
new scene from the ``seed``, ``grid`` and ``task`` parameters (settable at run time).

One thread owns PyBullet (``SimLoop``); callbacks hand it work through a queue.  Ticks are
1 / rate apart; a trajectory starts on a tick, which is moved to its start time, so that frames
fall at start + k / rate exactly as in ``fep dataset``.  Joint states and images are stamped
with their tick's time, as a driver stamps a measurement.  A loop that falls behind real time
(a loaded machine) catches up tick by tick while a trajectory runs, so that every frame of it
is published with its stamp, late; when idle it skips ahead.  Bad trajectories (unknown joints,
positions outside the limits, NaN, no points) are logged and ignored.
"""

import queue
import sys
import threading
import time

from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import String
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory

from fep_language_robot.core.episode import GRIDS, scene_json
from fep_language_robot.core.joints import JOINT_NAMES
from fep_language_robot.core.language import SentenceError, parse
from fep_language_robot.core.messages import rgb8_image, stamp, time_ns
from fep_language_robot.core.node_main import Param, declare_params, run_node
from fep_sim_bridge.sim import PHYSICS_HZ, ArmSim, Trajectory, TrajectoryError

NAME = 'sim_node'


def task_problem(text):
    """Return why ``text`` is no task sentence (None for a sentence or empty)."""
    try:
        if text.strip():
            parse(text)
    except SentenceError as e:
        return str(e)
    return None


# seed, grid and task are read at every /sim/reset, so they may change at run time.
PARAMS = {
    'rate': Param(20.0, 'Hz of /joint_states and /camera/image_raw', 0.1, 1000.0),
    'seed': Param(0, 'scene seed of the layout made at start-up and by /sim/reset', 0,
                  2**31 - 1, read_only=False),
    'grid': Param('train', 'object positions: train (10x10 grid) or test (8x8 grid)',
                  choices=('train', 'test'), read_only=False),
    'task': Param('', 'sentence the scene is laid out for ("put Y on Y" adds a second Y cube, '
                      '"move" keeps the target free); empty: the five cubes only',
                  check=task_problem, read_only=False),
    'render': Param(True, 'publish camera images (false: joint states and scenes only)'),
    'frame_id': Param('camera', 'frame_id of the camera images'),
}
# Behind real time by more than this (seconds) and idle, the loop skips ahead instead of
# catching up (while a trajectory runs it always catches up).
MAX_LAG_S = 0.5
RESET_TIMEOUT_S = 10.0


class SimLoop:
    """Step an ``ArmSim`` in real time in its own thread; other threads submit work.

    ``publish(q, v, rgb, scene, t)`` is called from the loop's thread at every tick (``scene``
    is None unless it changed; ``t`` the tick's time on ``clock``), and
    ``publish(None, None, None, scene, t)`` right after a reset.
    ``log(level, text)`` reports problems.
    """

    def __init__(self, publish, rate=20.0, seed=0, grid='train', task=None, render=True,
                 log=None, clock=time.monotonic):
        if not rate > 0:
            raise ValueError(f'rate must be > 0, got {rate}')
        self.publish, self.rate, self.render = publish, float(rate), render
        self.log = log or (lambda level, text: None)
        self.clock = clock
        self.physics_hz = PHYSICS_HZ
        self.work = queue.Queue()
        self.stopped = threading.Event()
        self.ready = threading.Event()
        self.error = None
        self.first = (seed, grid, task)
        self.thread = threading.Thread(target=self._run, name='sim_loop', daemon=True)
        self.thread.start()
        self.ready.wait(RESET_TIMEOUT_S)
        if self.error is not None:
            raise self.error

    def stop(self):
        """Stop the loop and release PyBullet."""
        self.stopped.set()
        self.thread.join(RESET_TIMEOUT_S)

    def follow(self, trajectory, start=None):
        """Start ``trajectory`` at the loop clock's ``start`` (None: now, on an extra tick)."""
        self.work.put(('follow', trajectory, start))

    def reset(self, seed, grid, task, timeout=RESET_TIMEOUT_S):
        """Lay out a new scene; return its scene dict (raises what the reset raised)."""
        done = {'event': threading.Event()}
        self.work.put(('reset', (seed, grid, task), done))
        if not done['event'].wait(timeout):
            raise TimeoutError(f'the simulator did not reset within {timeout} s')
        if 'error' in done:
            raise done['error']
        return done['scene']

    def _reset(self, layout, done):
        """Reset the scene (in the loop's thread), publish it and wake the caller."""
        scene = None
        try:
            self.sim.reset(*layout)
            scene = self.sim.scene()
            done['scene'] = scene
            self.publish(None, None, None, scene, self.clock())
        except Exception as e:   # handed to the caller of reset()
            done['error'] = e
        done['event'].set()
        return scene

    def _run(self):
        try:
            self.sim = ArmSim()
            self.sim.reset(*self.first)
        except Exception as e:   # reported to the constructor's caller
            self.error = e
            self.ready.set()
            return
        self.ready.set()
        sim = self.sim
        period = 1.0 / self.rate
        step_s = 1.0 / self.physics_hz
        last_scene = sim.scene()
        self.publish(None, None, None, last_scene, self.clock())
        pending = None              # (trajectory, start time on the loop clock)
        tick = self.clock()
        late = False                # warned about catching up during this trajectory
        try:
            while not self.stopped.is_set():
                # Hand work over: a reset happens now, a trajectory at its start.
                while True:
                    try:
                        item = self.work.get_nowait()
                    except queue.Empty:
                        break
                    if item[0] == 'reset':
                        pending, last_scene = None, self._reset(item[1], item[2])
                    else:
                        pending = (item[1], self.clock() if item[2] is None else item[2])
                # The next tick: one period on, or earlier at a trajectory's start.
                nxt = tick + period
                if pending is not None:
                    nxt = min(nxt, max(pending[1], tick + step_s))
                wait = nxt - self.clock()
                if wait > 0 and self.stopped.wait(wait):
                    break
                sim.step(max(1, int(round((nxt - tick) * self.physics_hz))))
                tick = nxt
                if pending is not None and pending[1] <= tick + 1e-6:
                    sim.follow(pending[0])
                    pending = None
                q, v, rgb, scene, last_scene = sim.observe(last_scene, self.render)
                self.publish(q, v, rgb, scene, tick)
                lag = self.clock() - tick
                following = pending is not None or not sim.trajectory_done
                if lag > MAX_LAG_S and not following:
                    self.log('warn', f'{lag:.2f} s behind real time: skipping ahead')
                    tick = self.clock()
                elif lag > MAX_LAG_S and not late:
                    self.log('warn', f'{lag:.2f} s behind real time during a trajectory: '
                                     'catching up (its frames come late, stamped on time)')
                    late = True
                late = late and following
        except Exception as e:
            self.log('error', f'simulation loop stopped: {type(e).__name__}: {e}')
            raise
        finally:
            sim.close()


def trajectory_from_msg(msg):
    """Turn a ``trajectory_msgs/JointTrajectory`` into (``sim.Trajectory``, start ns or None).

    Raises ``TrajectoryError`` naming the problem.
    """
    if not msg.points:
        raise TrajectoryError('empty trajectory: no points')
    names = list(msg.joint_names)
    for i, p in enumerate(msg.points):
        if len(p.positions) != len(names):
            raise TrajectoryError(f'point {i} has {len(p.positions)} positions for '
                                  f'{len(names)} joints')
    times = [p.time_from_start.sec + p.time_from_start.nanosec * 1e-9 for p in msg.points]
    positions = [list(p.positions) for p in msg.points]
    start_ns = time_ns(msg.header.stamp)
    return Trajectory(names, times, positions), (start_ns or None)


class SimNode(Node):
    """The simulator as a robot driver (see the module doc); ``SimLoop`` does the work."""

    def __init__(self):
        super().__init__(NAME)
        self.p = declare_params(self, PARAMS)
        self.pub_joints = self.create_publisher(JointState, '/joint_states', 10)
        self.pub_image = self.create_publisher(Image, '/camera/image_raw',
                                               qos_profile_sensor_data)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.pub_scene = self.create_publisher(String, '/sim/scene', latched)
        seed, grid, task = self.layout_params()
        # Loop clock (monotonic s) + offset = ROS time (ns): stamps and trajectory starts.
        self.offset_ns = self.get_clock().now().nanoseconds - int(time.monotonic() * 1e9)
        self.loop = SimLoop(self.on_tick, rate=float(self.p['rate']), seed=seed, grid=grid,
                            task=task, render=bool(self.p['render']), log=self.log,
                            clock=time.monotonic)
        self.create_subscription(JointTrajectory, '/arm_controller/joint_trajectory',
                                 self.on_trajectory, 10)
        self.create_service(Trigger, '/sim/reset', self.on_reset,
                            callback_group=ReentrantCallbackGroup())
        self.get_logger().info(f'simulating at {self.p["rate"]} Hz: seed {seed}, grid '
                               f'{grid}, task {task or "none"}')

    def log(self, level, text):
        getattr(self.get_logger(), level)(text)

    def layout_params(self):
        """Return (seed, grid, task) from the parameters; ValueError if one is bad."""
        seed = int(self.get_parameter('seed').value)
        grid = str(self.get_parameter('grid').value)
        text = str(self.get_parameter('task').value).strip()
        task = parse(text).sentence if text else None
        if grid not in GRIDS:
            raise ValueError(f'unknown grid "{grid}", expected one of {", ".join(GRIDS)}')
        return seed, grid, task

    def on_tick(self, q, v, rgb, scene, t):
        if not self.context.ok():
            return        # shutting down: the loop stops next
        try:
            self.publish_tick(q, v, rgb, scene, self.offset_ns + int(round(t * 1e9)))
        except Exception:
            if self.context.ok():
                raise

    def publish_tick(self, q, v, rgb, scene, t_ns):
        if scene is not None:
            self.pub_scene.publish(String(data=scene_json(scene)))
        if q is None:
            return
        js = JointState()
        js.header.stamp = stamp(t_ns)
        js.name = list(JOINT_NAMES)
        js.position = [float(x) for x in q]
        js.velocity = [float(x) for x in v]
        self.pub_joints.publish(js)
        if rgb is not None:
            self.pub_image.publish(rgb8_image(rgb, t_ns, str(self.p['frame_id'])))

    def on_trajectory(self, msg):
        try:
            traj, stamp_ns = trajectory_from_msg(msg)
        except (TrajectoryError, ValueError) as e:
            self.get_logger().error(f'rejected trajectory: {e}')
            return
        start = None
        if stamp_ns is not None:
            ahead = (stamp_ns - self.get_clock().now().nanoseconds) * 1e-9
            if ahead > 0:
                start = (stamp_ns - self.offset_ns) * 1e-9
        self.loop.follow(traj, start)
        self.get_logger().info(f'following {len(traj.times)} points over '
                               f'{traj.duration:.2f} s'
                               + (f', starting in {ahead:.3f} s' if start else ''))

    def on_reset(self, request, response):
        try:
            seed, grid, task = self.layout_params()
            scene = self.loop.reset(seed, grid, task)
        except (SentenceError, ValueError, RuntimeError, TimeoutError) as e:
            response.success, response.message = False, f'reset failed: {e}'
            self.get_logger().error(response.message)
            return response
        response.success = True
        response.message = (f'seed {seed}, grid {grid}, task {task or "none"}: '
                            + ', '.join(f'{c["id"]} {c["cell"]}' for c in scene['cubes']))
        self.get_logger().info(f'reset: {response.message}')
        return response

    def close(self):
        self.loop.stop()


def main(argv=None):
    """Run the simulator node."""
    return run_node(SimNode, NAME, __doc__, PARAMS, argv)


if __name__ == '__main__':
    sys.exit(main())
