"""planner_node: plan a joint trajectory and the frames it expects to see from a goal sentence.

Subscribes ``/goal`` (``std_msgs/String``), ``/camera/image_raw`` (sensor-data QoS) and
``/joint_states``.  For each goal it plans from the latest observation with the active-inference
planner (``fep_language_robot.inference.Planner``) and publishes

- ``/planner/joint_trajectory`` (``trajectory_msgs/JointTrajectory``): the ``T`` points of the
  plan with the simulator's joint names; header stamp T0 = the time the plan is published (the
  time execution starts); point k at ``time_from_start`` = k * dt (dt = 0.1 s, the data rate),
  so point 0, the observed start, is at 0 s and the last at (T - 1) * dt;
- ``/planner/imagined/image_raw`` (``sensor_msgs/Image``, rgb8): one imagined frame per point,
  stamped T0 + that point's ``time_from_start`` (frame 0 is the observed frame);
- ``/planner/status`` (``std_msgs/String``, JSON, ``state`` one of ``accepted`` (with
  ``position``: goals ahead of it), ``progress`` (iteration, best L^g so far), ``done``
  (planning seconds, L^g and its terms) or ``error`` (``reason``, ``stage``));
- with ``execute`` true, the same trajectory on ``/arm_controller/joint_trajectory``.

Goal policy: goals are planned one at a time, in order, by a worker thread (subscriptions keep
flowing while it plans).  Goals that arrive meanwhile wait in a queue of ``queue_size``; a goal
that finds the queue full is rejected with an ``error`` status (stage ``queue``), never dropped
silently.  A plan starts from the world as it is when its goal arrives: the camera frame and
joint state it is planned from were both received after the goal (arrival stamps of the
middleware, ``core.node_main.receive_ns``), so a frame of the scene before a reset that is
still in the buffer is never used; at 20 Hz this waits at most one camera period.  With
``execute`` the next goal is planned from an observation received after the previous plan's
execution ended (T0 + its duration + ``settle_s``) too.  A sentence that does not
parse gets an ``error`` status naming the problem at once and is not queued; a silent camera or
joint topic gets an ``error`` naming it.  A checkpoint that is missing, corrupt or of another
vocabulary stops the node at start-up with a clear message and exit status 1.
"""

import sys
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np
from rclpy.node import Node
from sensor_msgs.msg import Image
from std_msgs.msg import String
from trajectory_msgs.msg import JointTrajectory

from fep_language_robot.checkpoint import CheckpointError
from fep_language_robot.core.joints import JOINT_LIMITS
from fep_language_robot.core.language import SentenceError, parse, shown
from fep_language_robot.core.messages import (finite, joint_trajectory, rgb8_image, seconds_ns,
                                              status_json)
from fep_language_robot.core.node_main import (Param, declare_params, device_problem,
                                               receive_ns, run_node, topic_problem)
from fep_language_robot.inference import DEFAULT_LR, DEFAULT_PATIENCE, Planner
from fep_language_robot.observations import (ObservationBuffer, SilentTopicError,
                                             subscribe_observations)
from fep_language_robot.worker import WorkerThread

NAME = 'planner_node'
PARAMS = {
    'checkpoint': Param('', 'model checkpoint (.pt); empty: the one shipped with the package'),
    'execute': Param(True, 'also send each plan to the arm on command_topic'),
    'iterations': Param(50, 'planning iterations per goal', 1, 100000),
    'samples': Param(5, 'stochastic samples per iteration (one batch)', 1, 10000),
    'lr': Param(DEFAULT_LR, 'Adam step size of A and PB (0.03: a lower L^g in 4x the '
                            'iterations, no better joints; README, issue 9)', 1e-6, 10.0),
    'patience': Param(DEFAULT_PATIENCE, 'a goal stops after this many iterations without '
                                        'improvement; 0: run all iterations', 0, 100000),
    'device': Param('auto', 'torch device: auto, cpu, cuda, cuda:N', check=device_problem),
    'seed': Param(0, 'random seed of the planner (the same seed gives the same plan)', 0,
                  2**31 - 1),
    'queue_size': Param(4, 'goals that may wait while one is planned; more are rejected', 0,
                        10000),
    'progress_every': Param(5, 'publish a progress status every this many iterations', 1,
                            100000),
    'settle_s': Param(0.3, 'seconds after a plan\'s execution ends before the next goal\'s '
                           'observation is taken', 0.0, 60.0),
    'max_age_s': Param(1.0, 'an observation older than this (seconds) counts as silent', 0.01,
                       3600.0),
    'observation_timeout_s': Param(3.0, 'seconds to wait for a recent camera frame and joint '
                                        'state before reporting the silent topic', 0.01, 3600.0),
    'goal_topic': Param('/goal', 'goal sentences (std_msgs/String)', check=topic_problem),
    'image_topic': Param('/camera/image_raw', 'camera (sensor_msgs/Image)', check=topic_problem),
    'joint_topic': Param('/joint_states', 'joint states (sensor_msgs/JointState)',
                         check=topic_problem),
    'trajectory_topic': Param('/planner/joint_trajectory', 'planned trajectories',
                              check=topic_problem),
    'imagined_topic': Param('/planner/imagined/image_raw', 'imagined frames, one per point',
                            check=topic_problem),
    'status_topic': Param('/planner/status', 'JSON status of every goal', check=topic_problem),
    'command_topic': Param('/arm_controller/joint_trajectory', 'the arm controller\'s input',
                           check=topic_problem),
}
# Publisher depth of the imagined frames: a whole plan's frames fit, for late readers.
IMAGINED_DEPTH = 100
STATUS_DEPTH = 100
# How often (seconds) the worker looks at its stop flag while it waits.
POLL_S = 0.05


@dataclass
class Goal:
    """A parsed goal: its id (order of arrival), canonical sentence and receive time."""

    goal_id: int
    sentence: str
    text: str
    received_ns: int


class QueueFull(RuntimeError):
    """The goal queue holds ``queue_size`` goals already."""


class GoalQueue:
    """Goals waiting to be planned, first in first out, at most ``size`` (plus the active one)."""

    def __init__(self, size):
        if int(size) < 0:
            raise ValueError(f'queue size must be >= 0, got {size}')
        self.size = int(size)
        self.pending = deque()
        self.active = None
        self._cond = threading.Condition()

    def put(self, goal):
        """Queue ``goal``; return its position (goals ahead of it, the active one included).

        Raises ``QueueFull`` when ``size`` goals are already waiting.
        """
        with self._cond:
            if len(self.pending) >= self.size and (self.active is not None or self.pending):
                behind = f' behind "{self.active.sentence}"' if self.active else ''
                raise QueueFull(f'{len(self.pending)} goals already wait{behind} '
                                f'(queue_size {self.size})')
            position = len(self.pending) + (self.active is not None)
            self.pending.append(goal)
            self._cond.notify_all()
            return position

    def get(self, timeout_s):
        """Take the next goal and make it the active one; None if none came in ``timeout_s``."""
        with self._cond:
            if not self.pending:
                self._cond.wait(timeout_s)
            if not self.pending:
                return None
            self.active = self.pending.popleft()
            return self.active

    def done(self):
        """Mark the active goal finished."""
        with self._cond:
            self.active = None

    def __len__(self):
        with self._cond:
            return len(self.pending)


def status(state, goal=None, **fields):
    """Return a ``/planner/status`` dict: state, goal id and sentence, and ``fields``."""
    out = {'state': state}
    if goal is not None:
        out.update(goal_id=goal.goal_id, sentence=goal.sentence)
    out.update(fields)
    return out


def plan_points(plan):
    """Return [(time_from_start seconds, positions list)] of a plan: point k at k * dt.

    Every point, the observed start (point 0) included, is clipped to the joint limits that the
    controller checks (``JOINT_LIMITS``): a recorded finger can read slightly past its limit,
    and a controller refuses a whole trajectory with one point outside.
    """
    lo, hi = JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1]
    return [(k * float(plan.dt), [float(q) for q in np.clip(row, lo, hi)])
            for k, row in enumerate(np.asarray(plan.joints, dtype=np.float64))]


class GoalIntake:
    """Turn received texts into queued goals, with an accepted or error status for each."""

    def __init__(self, queue, publish_status, clock_ns):
        self.queue, self.publish_status, self.clock_ns = queue, publish_status, clock_ns
        self.count = 0
        self._lock = threading.Lock()

    def receive(self, text, received_ns=None):
        """Parse and queue ``text``; return the Goal, or None if it was rejected.

        ``received_ns``: when the goal arrived (default: the clock now).
        """
        with self._lock:
            self.count += 1
            goal_id = self.count
        try:
            task = parse(text)
        except SentenceError as e:
            self.publish_status({'state': 'error', 'goal_id': goal_id,
                                 'sentence': shown(text, 200), 'stage': 'parse',
                                 'reason': str(e)})
            return None
        goal = Goal(goal_id, task.sentence, text,
                    self.clock_ns() if received_ns is None else int(received_ns))
        try:
            position = self.queue.put(goal)
        except QueueFull as e:
            self.publish_status(status('error', goal, stage='queue',
                                       reason=f'goal rejected: {e}'))
            return None
        self.publish_status(status('accepted', goal, position=position))
        return goal


class PlanWorker(WorkerThread):
    """Plan the queued goals one at a time on a thread of its own.

    ``planner``: an ``inference.Planner``.  ``publish_plan(plan, t0_ns)`` sends the messages of
    a plan; ``publish_status(dict)`` a status; ``clock_ns()`` is the node's clock.  With
    ``execute``, the next goal waits until the previous plan has been executed.
    """

    name = 'planner'

    def __init__(self, planner, queue, observations, publish_plan, publish_status, clock_ns,
                 execute=True, settle_s=0.3, max_age_s=1.0, observation_timeout_s=3.0,
                 progress_every=5):
        self.planner, self.queue, self.observations = planner, queue, observations
        self.publish_plan, self.publish_status, self.clock_ns = (publish_plan, publish_status,
                                                                 clock_ns)
        self.execute, self.settle_ns = bool(execute), int(settle_s * 1e9)
        self.max_age_ns = int(max_age_s * 1e9)
        self.observation_timeout_s = float(observation_timeout_s)
        self.progress_every = max(1, int(progress_every))
        self.busy_until_ns = None
        super().__init__()

    def next_item(self):
        """Return the next queued goal, or None after a short wait."""
        return self.queue.get(POLL_S * 4)

    def on_error(self, goal, e):
        """Report an unexpected failure of a goal as an ``error`` status."""
        self.publish_status(status('error', goal, stage='internal',
                                   reason=f'{type(e).__name__}: {e}'))

    def item_done(self, goal):
        """Free the goal's place in the queue."""
        self.queue.done()

    def wait_for_execution(self):
        """Sleep until the previous plan's execution (plus ``settle_s``) is over."""
        while (self.busy_until_ns is not None and not self.stopped.is_set()
               and self.clock_ns() < self.busy_until_ns):
            time.sleep(min(POLL_S, (self.busy_until_ns - self.clock_ns()) / 1e9 + 1e-3))

    def handle(self, goal):
        """Plan one goal and publish its plan and statuses; never raises."""
        self.wait_for_execution()
        after = self.clock_ns() - self.max_age_ns
        since = f' in the last {self.max_age_ns / 1e9:g} s'
        if goal.received_ns > after:
            after, since = goal.received_ns, ' since the goal arrived'
        if self.busy_until_ns is not None and self.busy_until_ns > after:
            after, since = self.busy_until_ns, ' since the previous plan was executed'
        try:
            frame, q, _, _ = self.observations.wait_latest(after, self.observation_timeout_s,
                                                           self.stopped, since)
        except SilentTopicError as e:
            if self.stopped.is_set():   # shutting down: nobody is listening any more
                return
            self.publish_status(status('error', goal, stage='observation', reason=str(e),
                                       silent=list(e.topics)))
            return

        def progress(iteration, iterations, best_losses):
            if iteration % self.progress_every == 0 or iteration == iterations:
                self.publish_status(status('progress', goal, iteration=int(iteration),
                                           iterations=int(iterations),
                                           loss=finite(np.min(best_losses))))
        try:
            plan = self.planner.plan([goal.sentence], frame[None], q[None], progress)[0]
        except SentenceError as e:
            self.publish_status(status('error', goal, stage='parse', reason=str(e)))
            return
        except Exception as e:  # a planning failure must not take the node down
            self.publish_status(status('error', goal, stage='planning',
                                       reason=f'{type(e).__name__}: {e}'))
            return
        t0 = self.clock_ns()
        duration = (len(plan.joints) - 1) * float(plan.dt)
        try:
            self.publish_plan(plan, t0)
        except Exception as e:
            self.publish_status(status('error', goal, stage='publish',
                                       reason=f'{type(e).__name__}: {e}'))
            return
        if self.execute:
            self.busy_until_ns = t0 + seconds_ns(duration) + self.settle_ns
        self.publish_status(status(
            'done', goal, seconds=round(float(plan.seconds), 4), loss=finite(plan.loss),
            terms={k: finite(v) for k, v in plan.terms.items()},
            iterations=int(plan.iterations), points=len(plan.joints), dt=float(plan.dt),
            duration=duration, t0_ns=t0, executed=self.execute,
            waited_s=round((t0 - goal.received_ns) / 1e9 - float(plan.seconds), 4)))


def load_planner(p):
    """Build the ``inference.Planner`` from the node's parameters (raises CheckpointError)."""
    return Planner(p['checkpoint'] or None, device=p['device'], iterations=int(p['iterations']),
                   samples=int(p['samples']), seed=int(p['seed']), lr=float(p['lr']),
                   patience=int(p['patience']))


class PlannerNode(Node):
    """Plan the goals of ``goal_topic`` (see the module doc); ``PlanWorker`` does the work."""

    def __init__(self):
        super().__init__(NAME)
        p = declare_params(self, PARAMS)
        self.planner = load_planner(p)
        self.observations = ObservationBuffer(8, p['image_topic'], p['joint_topic'])
        self.queue = GoalQueue(p['queue_size'])
        self.pub_traj = self.create_publisher(JointTrajectory, p['trajectory_topic'], 10)
        self.pub_img = self.create_publisher(Image, p['imagined_topic'], IMAGINED_DEPTH)
        self.pub_status = self.create_publisher(String, p['status_topic'], STATUS_DEPTH)
        self.pub_cmd = (self.create_publisher(JointTrajectory, p['command_topic'], 10)
                        if p['execute'] else None)
        self.intake = GoalIntake(self.queue, self.send_status, self.now_ns)
        self.worker = PlanWorker(
            self.planner, self.queue, self.observations, self.send_plan, self.send_status,
            self.now_ns, execute=p['execute'], settle_s=p['settle_s'],
            max_age_s=p['max_age_s'], observation_timeout_s=p['observation_timeout_s'],
            progress_every=p['progress_every'])
        self.create_subscription(String, p['goal_topic'], lambda m, info: self.intake.receive(
            m.data, receive_ns(self, info)), 10)
        subscribe_observations(self, self.observations, p['image_topic'], p['joint_topic'])
        self.worker.start()
        ckpt = p['checkpoint'] or 'the shipped checkpoint'
        self.get_logger().info(
            f'planning goals from {p["goal_topic"]} with {ckpt} ({p["iterations"]} '
            f'iterations x {p["samples"]} samples); execute={p["execute"]}')

    def now_ns(self):
        return self.get_clock().now().nanoseconds

    def send_status(self, d):
        if not self.context.ok():
            return
        text = status_json(d)
        if d['state'] == 'error':
            self.get_logger().error(text)
        elif d['state'] != 'progress':
            self.get_logger().info(text)
        self.pub_status.publish(String(data=text))

    def send_plan(self, plan, t0_ns):
        """Publish a plan's trajectory (and command) and its imagined frames, starting t0_ns."""
        points = plan_points(plan)
        msg = joint_trajectory(self.planner.joint_names, [t for t, _ in points],
                               [q for _, q in points], t0_ns)
        if self.pub_cmd is not None:
            self.pub_cmd.publish(msg)
        self.pub_traj.publish(msg)
        for (t, _), rgb in zip(points, plan.frames):
            self.pub_img.publish(rgb8_image(rgb, t0_ns + seconds_ns(t), 'imagined'))

    def close(self):
        self.worker.stop()


def main(argv=None):
    """Run the planner node; exit status 1 with a clear message for a bad checkpoint."""
    return run_node(PlannerNode, NAME, __doc__, PARAMS, argv, fatal=(CheckpointError,))


if __name__ == '__main__':
    sys.exit(main())
