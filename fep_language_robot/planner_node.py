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
  (planning seconds, L^g and its terms), ``error`` (``reason``, ``stage``), or for an action
  goal ``canceled`` / ``preempted`` (``reason``, ``stage``: where it was stopped));
- with ``execute`` true, the same trajectory on ``/arm_controller/joint_trajectory``.

Replanning (``replan_hz`` > 0, with ``execute``): while a plan executes, every ``1 / replan_hz``
seconds (or as fast as a cycle goes) the planner resamples the camera and joint states received
since T0 to the plan's instants 0..k-1 and plans the rest from that observed past
(``Planner.replan``, ``replan_iterations`` iterations warm-started from the running plan); the
remainder, from the first instant still ahead once it is published (``first``, stamped T0 +
first * dt, the plan's own timeline), goes out on the trajectory, imagined and command topics
and replaces the running trajectory from then on, with a ``replanned`` status (``replan``: its
number, ``observed``: k, ``first``, ``seconds``, ``loss``).  The action's result keeps the first
plan's trajectory, L^g and figures; its feedback counts the replans.

The same planning is served as the action ``/planner/plan_sentence``
(``fep_interfaces/action/PlanSentence``, ``action_name``): goal = sentence and ``execute``;
feedback ``queued``, ``observing``, one ``planning`` feedback per iteration (iteration, best
L^g) and ``executing``; result = status (``succeeded``, ``canceled``, ``preempted``,
``aborted``), reason, the trajectory (the message of ``/planner/joint_trajectory``), L^g,
planning seconds and iterations.  A sentence that does not parse (or ``execute`` asked of a node
with ``execute`` false, or a full queue) is rejected at goal time; since a rejection carries no
reason to the client, the reason goes out as an ``error`` status (``source``: ``action``).
Accepted goals go through the same queue and worker as ``/goal``'s and publish the same
statuses.  Cancel is accepted: planning stops after the current iteration, a goal still queued
leaves the queue, and a plan being executed is stopped where the arm is (a one-point trajectory
at the current joints, as a trajectory controller's stop).  As nav2's servers, a new action goal
preempts the running (or waiting) action goal, which ends aborted with status ``preempted``,
and takes its place: it is planned next.  With ``execute`` the action goal ends when its plan
has been executed (its T0 + duration); without, when it is planned.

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
from dataclasses import dataclass, replace

import numpy as np
from fep_interfaces.action import PlanSentence
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.node import Node
from rclpy.qos import QoSProfile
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
from fep_language_robot.inference import (DEFAULT_LR, DEFAULT_PATIENCE,
                                          DEFAULT_REPLAN_ITERATIONS, DEFAULT_REPLAN_PAST,
                                          REPLAN_PASTS, PlanCancelled, Planner)
from fep_language_robot.observations import (DEFAULT_MAX_EDGE_GAP_S, ObservationBuffer,
                                             SilentTopicError, WindowError,
                                             subscribe_observations)
from fep_language_robot.worker import WorkerThread

NAME = 'planner_node'
PARAMS = {
    'checkpoint': Param('', 'model checkpoint (.pt); empty: the one shipped with the package'),
    'execute': Param(True, 'also send each plan to the arm on command_topic'),
    'iterations': Param(50, 'planning iterations per goal', 1, 100000),
    'samples': Param(5, 'stochastic samples per iteration (one batch)', 1, 10000),
    'lr': Param(DEFAULT_LR, 'Adam step size of A and PB (0.03: a lower L^g in 4x the '
                            'iterations, no better joints; docs/experiments.md)', 1e-6, 10.0),
    'patience': Param(DEFAULT_PATIENCE, 'a goal stops after this many iterations without '
                                        'improvement; 0: run all iterations', 0, 100000),
    'device': Param('auto', 'torch device: auto, cpu, cuda, cuda:N', check=device_problem),
    'seed': Param(0, 'random seed of the planner (the same seed gives the same plan)', 0,
                  2**31 - 1),
    'queue_size': Param(4, 'goals that may wait while one is planned; more are rejected', 0,
                        10000),
    'replan_hz': Param(0.0, 'while a plan executes, replan from the observed past this often '
                            '(Hz; each cycle as fast as it goes); 0: execute the first plan blind',
                       0.0, 10.0),
    'replan_iterations': Param(DEFAULT_REPLAN_ITERATIONS, 'iterations of one replanning cycle '
                               '(warm-started from the plan being executed)', 1, 1000),
    'replan_past': Param(DEFAULT_REPLAN_PAST, 'how the observed past enters a replan: errors '
                         '(its prediction errors only) or inputs (also fed to the rollout)',
                         choices=REPLAN_PASTS),
    'progress_every': Param(5, 'publish a progress status every this many iterations', 1,
                            100000),
    'settle_s': Param(0.3, 'seconds after a plan\'s execution ends before the next goal\'s '
                           'observation is taken', 0.0, 60.0),
    'max_age_s': Param(1.0, 'an observation older than this (seconds) counts as silent', 0.01,
                       3600.0),
    'observation_timeout_s': Param(3.0, 'seconds to wait for a recent camera frame and joint '
                                        'state before reporting the silent topic', 0.01, 3600.0),
    'goal_topic': Param('/goal', 'goal sentences (std_msgs/String)', check=topic_problem),
    'action_name': Param('/planner/plan_sentence', 'the planning action '
                         '(fep_interfaces/action/PlanSentence)', check=topic_problem),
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
# Messages per topic the observation buffer keeps with replanning: 10 s at 20 Hz.
REPLAN_BUFFER = 200
# A replanned remainder starts at least this long after it is published (its stamp ahead).
REPLAN_LEAD_S = 0.05
# Depth of the action's feedback publisher: a feedback per iteration, in bursts on a fast model.
FEEDBACK_DEPTH = 100
# Seconds ``close`` waits for the action's execute callbacks to return their results.
CLOSE_WAIT_S = 2.0
# Result statuses and feedback phases of the action (fep_interfaces/action/PlanSentence).
SUCCEEDED, CANCELED, PREEMPTED, ABORTED = 'succeeded', 'canceled', 'preempted', 'aborted'
QUEUED, OBSERVING, PLANNING, EXECUTING = 'queued', 'observing', 'planning', 'executing'
SHUTDOWN = 'shutdown'
# Where a goal was when it was stopped: the ``stage`` of its status, in words.
STAGE_WORDS = {'queue': 'waiting in the queue', 'observation': 'waiting for an observation',
               'planning': 'planning', 'execution': 'executing its plan'}


@dataclass(eq=False)
class Goal:
    """A parsed goal: its id (order of arrival), canonical sentence and receive time.

    ``execute``: the goal's own choice (an action goal's), None: the node's ``execute``;
    ``link``: the ``ActionLink`` of an action goal, None for a ``goal_topic`` goal.
    """

    goal_id: int
    sentence: str
    text: str
    received_ns: int
    execute: bool = None
    link: object = None


class ActionLink:
    """What ties an action goal to the worker: its feedback, its stop and its outcome.

    ``feedback(phase, **fields)`` sends a feedback (fields: ``iteration``, ``iterations``,
    ``best_loss``); ``cancel_requested()`` says whether the client asked to cancel.  The goal
    stops when that is true, or when ``preempted_by`` (the newer Goal) is set.  ``finish``
    records the outcome once (later calls are ignored) and sets ``finished``, which the
    action's execute callback waits on.  Plain Python (no ROS).
    """

    def __init__(self, feedback=None, cancel_requested=None):
        self.feedback = feedback or (lambda phase, **fields: None)
        self.cancel_requested = cancel_requested or (lambda: False)
        self.preempted_by = None
        self.finished = threading.Event()
        self.outcome = None
        self._lock = threading.Lock()

    def stop_reason(self):
        """Return ``CANCELED`` or ``PREEMPTED`` when the goal must stop, else None."""
        if self.cancel_requested():
            return CANCELED
        return PREEMPTED if self.preempted_by is not None else None

    def finish(self, status, reason='', **result):
        """Record the outcome (``status``, ``reason`` and result fields); False if it was."""
        with self._lock:
            if self.finished.is_set():
                return False
            self.outcome = dict(result, status=status, reason=reason)
            self.finished.set()
            return True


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
            problem = self._full()
            if problem:
                raise QueueFull(problem)
            position = len(self.pending) + (self.active is not None)
            self.pending.append(goal)
            self._cond.notify_all()
            return position

    def _full(self):
        if len(self.pending) >= self.size and (self.active is not None or self.pending):
            behind = f' behind "{self.active.sentence}"' if self.active else ''
            return f'{len(self.pending)} goals already wait{behind} (queue_size {self.size})'
        return None

    def full(self):
        """Return why ``put`` would raise ``QueueFull`` now, or None."""
        with self._cond:
            return self._full()

    def put_in_place_of(self, goal, old):
        """Queue ``goal`` in the place of ``old``; return (position, where ``old`` was).

        ``old`` waiting: it leaves the queue and ``goal`` waits where it was (``'waiting'``);
        ``old`` being planned: ``goal`` waits first in line (``'active'``).  Either way no bound
        is checked (one goal for another).  Otherwise ``goal`` is put as by ``put`` (None).
        """
        with self._cond:
            for i, g in enumerate(self.pending):
                if g is old:
                    self.pending[i] = goal
                    self._cond.notify_all()
                    return i + (self.active is not None), 'waiting'
            if self.active is old:
                self.pending.appendleft(goal)
                self._cond.notify_all()
                return 1, 'active'
        return self.put(goal), None

    def remove(self, goal):
        """Take ``goal`` out of the waiting goals; return whether it was waiting."""
        with self._cond:
            for g in self.pending:
                if g is goal:
                    self.pending.remove(g)
                    return True
            return False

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

    def _next_id(self):
        with self._lock:
            self.count += 1
            return self.count

    def reject(self, text, stage, reason, **fields):
        """Publish the ``error`` status of a goal refused before it was queued (a new id)."""
        self.publish_status({'state': 'error', 'goal_id': self._next_id(),
                             'sentence': shown(text, 200), 'stage': stage, 'reason': reason,
                             **fields})

    def receive(self, text, received_ns=None, execute=None, link=None, replace=None):
        """Parse and queue ``text``; return the Goal, or None if it was rejected.

        ``received_ns``: when the goal arrived (default: the clock now).  An action goal comes
        with its ``execute`` flag and ``ActionLink`` (finished ``aborted`` if it is rejected
        here) and may ``replace`` the previous action goal: preemption, which takes the old
        goal's place in the queue (``GoalQueue.put_in_place_of``); a waiting old goal ends
        ``preempted`` here, a running one is told to stop (``ActionLink.preempted_by``).
        """
        fields = {'source': 'action'} if link is not None else {}
        try:
            task = parse(text)
        except SentenceError as e:
            self.reject(text, 'parse', str(e), **fields)
            if link is not None:
                link.finish(ABORTED, str(e))
            return None
        goal = Goal(self._next_id(), task.sentence, text,
                    self.clock_ns() if received_ns is None else int(received_ns),
                    execute, link)
        if link is not None:
            link.feedback(QUEUED)
        try:
            if replace is None:
                position, was = self.queue.put(goal), None
            else:
                position, was = self.queue.put_in_place_of(goal, replace)
        except QueueFull as e:
            self.publish_status(status('error', goal, stage='queue',
                                       reason=f'goal rejected: {e}', **fields))
            if link is not None:
                link.finish(ABORTED, f'goal rejected: {e}')
            return None
        if replace is not None:
            replace.link.preempted_by = goal
            if was == 'waiting':
                end_stopped(replace, PREEMPTED, 'queue', self.publish_status)
        self.publish_status(status('accepted', goal, position=position, **fields))
        return goal


def stop_reason_text(goal, why, stage):
    """Return the reason of a goal stopped by a cancel or a preemption at ``stage``."""
    where = STAGE_WORDS.get(stage, stage)
    if why == PREEMPTED:
        new = goal.link.preempted_by
        return f'preempted by goal {new.goal_id} ("{new.sentence}") while {where}'
    return f'canceled by the client while {where}'


def end_stopped(goal, why, stage, publish_status, trajectory=None, **fields):
    """End a goal stopped at ``stage`` by ``why`` (``CANCELED``, ``PREEMPTED``, ``SHUTDOWN``).

    Publishes its ``canceled`` / ``preempted`` status with ``fields`` and finishes its action
    link with them and the ``trajectory`` message (if one was planned); at shutdown only the
    link is finished (``aborted``): nobody listens any more.
    """
    if why == SHUTDOWN:
        if goal.link is not None:
            goal.link.finish(ABORTED, 'the planner node is shutting down',
                             trajectory=trajectory, **fields)
        return
    reason = stop_reason_text(goal, why, stage)
    publish_status(status(why, goal, stage=stage, reason=reason,
                          **{k: finite(v) if isinstance(v, float) else v
                             for k, v in fields.items()}))
    if goal.link is not None:
        goal.link.finish(why, reason, trajectory=trajectory, **fields)


class PlanWorker(WorkerThread):
    """Plan the queued goals one at a time on a thread of its own.

    ``planner``: an ``inference.Planner``.  ``publish_plan(plan, t0_ns, execute)`` sends the
    messages of a plan (to the arm too with ``execute``) and returns its trajectory message;
    ``publish_status(dict)`` a status; ``clock_ns()`` is the node's clock; ``publish_hold()``
    stops the arm where it is (a cancelled execution).  With ``execute``, the next goal waits
    until the previous plan has been executed.  An action goal (``Goal.link``) also gets
    feedback, stops within one iteration (or one ``POLL_S`` while waiting) when cancelled or
    preempted, stays with its plan until its execution ends, and gets its outcome.
    """

    name = 'planner'

    def __init__(self, planner, queue, observations, publish_plan, publish_status, clock_ns,
                 execute=True, settle_s=0.3, max_age_s=1.0, observation_timeout_s=3.0,
                 progress_every=5, publish_hold=None, replan_hz=0.0,
                 replan_iterations=DEFAULT_REPLAN_ITERATIONS, replan_past=DEFAULT_REPLAN_PAST):
        self.planner, self.queue, self.observations = planner, queue, observations
        self.publish_plan, self.publish_status, self.clock_ns = (publish_plan, publish_status,
                                                                 clock_ns)
        self.publish_hold = publish_hold
        self.execute, self.settle_ns = bool(execute), int(settle_s * 1e9)
        self.max_age_ns = int(max_age_s * 1e9)
        self.observation_timeout_s = float(observation_timeout_s)
        self.progress_every = max(1, int(progress_every))
        self.replan_hz, self.replan_iterations = float(replan_hz), int(replan_iterations)
        self.replan_past = replan_past
        self.busy_until_ns = None
        super().__init__()

    def next_item(self):
        """Return the next queued goal, or None after a short wait."""
        return self.queue.get(POLL_S * 4)

    def on_error(self, goal, e):
        """Report an unexpected failure of a goal as an ``error`` status."""
        reason = f'{type(e).__name__}: {e}'
        self.publish_status(status('error', goal, stage='internal', reason=reason))
        self.fail(goal, reason)

    def item_done(self, goal):
        """Free the goal's place in the queue; an action goal gets an outcome in any case."""
        self.queue.done()
        self.fail(goal, 'the planner ended the goal without a result')

    @staticmethod
    def fail(goal, reason, **fields):
        """Finish an action goal ``aborted`` (nothing for a topic goal or a finished one)."""
        if goal.link is not None:
            goal.link.finish(ABORTED, reason, **fields)

    def stop_reason(self, goal):
        """Return why ``goal`` must stop (``SHUTDOWN``, ``CANCELED``, ``PREEMPTED``) or None."""
        if self.stopped.is_set():
            return SHUTDOWN
        return goal.link.stop_reason() if goal.link is not None else None

    def wait_for_execution(self, stop=None):
        """Sleep until the previous plan's execution (plus ``settle_s``) is over.

        ``stop()`` (true: stop waiting) is asked every ``POLL_S``.
        """
        while (self.busy_until_ns is not None and not self.stopped.is_set()
               and self.clock_ns() < self.busy_until_ns and not (stop and stop())):
            time.sleep(min(POLL_S, (self.busy_until_ns - self.clock_ns()) / 1e9 + 1e-3))

    def handle(self, goal):
        """Plan one goal and publish its plan and statuses; never raises."""
        link = goal.link
        execute = self.execute and goal.execute is not False
        stop = _Flag(lambda: self.stop_reason(goal) is not None)
        if link is not None:
            link.feedback(OBSERVING)
        self.wait_for_execution(stop.is_set)
        why = self.stop_reason(goal)
        if why is not None:
            return end_stopped(goal, why, 'queue', self.publish_status)
        after = self.clock_ns() - self.max_age_ns
        since = f' in the last {self.max_age_ns / 1e9:g} s'
        if goal.received_ns > after:
            after, since = goal.received_ns, ' since the goal arrived'
        if self.busy_until_ns is not None and self.busy_until_ns > after:
            after, since = self.busy_until_ns, ' since the previous plan was executed'
        try:
            frame, q, _, _ = self.observations.wait_latest(after, self.observation_timeout_s,
                                                           stop, since)
        except SilentTopicError as e:
            why = self.stop_reason(goal)
            if why is not None:     # shutting down, cancelled or preempted while waiting
                return end_stopped(goal, why, 'observation', self.publish_status)
            self.publish_status(status('error', goal, stage='observation', reason=str(e),
                                       silent=list(e.topics)))
            return self.fail(goal, str(e))

        def progress(iteration, iterations, best_losses):
            best = float(np.min(best_losses))
            if iteration % self.progress_every == 0 or iteration == iterations:
                self.publish_status(status('progress', goal, iteration=int(iteration),
                                           iterations=int(iterations), loss=finite(best)))
            if link is not None:
                link.feedback(PLANNING, iteration=iteration, iterations=iterations,
                              best_loss=best)
        started = time.perf_counter()
        try:
            plan = self.planner.plan([goal.sentence], frame[None], q[None], progress,
                                     should_stop=stop.is_set)[0]
        except PlanCancelled as e:
            return end_stopped(goal, self.stop_reason(goal) or SHUTDOWN, 'planning',
                               self.publish_status, iterations=e.iterations,
                               planning_seconds=time.perf_counter() - started)
        except SentenceError as e:
            self.publish_status(status('error', goal, stage='parse', reason=str(e)))
            return self.fail(goal, str(e))
        except Exception as e:  # a planning failure must not take the node down
            reason = f'{type(e).__name__}: {e}'
            self.publish_status(status('error', goal, stage='planning', reason=reason))
            return self.fail(goal, reason)
        t0 = self.clock_ns()
        duration = (len(plan.joints) - 1) * float(plan.dt)
        try:
            msg = self.publish_plan(plan, t0, execute)
        except Exception as e:
            reason = f'{type(e).__name__}: {e}'
            self.publish_status(status('error', goal, stage='publish', reason=reason))
            return self.fail(goal, reason)
        if execute:
            self.busy_until_ns = t0 + seconds_ns(duration) + self.settle_ns
        self.publish_status(status(
            'done', goal, seconds=round(float(plan.seconds), 4), loss=finite(plan.loss),
            terms={k: finite(v) for k, v in plan.terms.items()},
            iterations=int(plan.iterations), points=len(plan.joints), dt=float(plan.dt),
            duration=duration, t0_ns=t0, executed=execute,
            waited_s=round((t0 - goal.received_ns) / 1e9 - float(plan.seconds), 4)))
        replans = 0
        if execute and self.replan_hz > 0:    # the result keeps the first plan's figures
            replans = self.replan_during_execution(goal, plan, t0, t0 + seconds_ns(duration))
        if link is not None:
            self.follow_execution(goal, plan, msg, t0 + seconds_ns(duration) if execute else t0,
                                  replans)

    def replan_during_execution(self, goal, plan, t0, end_ns):
        """Replan from the observed past every ``1 / replan_hz`` s while ``plan`` executes.

        At each cycle the camera frames and joint states received since ``t0`` are resampled
        to the plan's instants 0..k-1 (the loader's rule, ``ObservationBuffer.window``),
        ``Planner.replan`` plans the rest, and its points from the first instant still ahead
        (``first``: at least ``REPLAN_LEAD_S`` after the replan is done, stamped at
        ``t0 + first * dt``, on the plan's own timeline) replace the running trajectory on the
        arm from then on, with their imagined frames; a ``replanned`` status says so.  Return
        the number of replans.  Stops when the goal is cancelled or preempted (the caller
        holds the arm), or when fewer than two points are left to plan.
        """
        dt_ns = seconds_ns(plan.dt)
        period_ns = seconds_ns(1.0 / self.replan_hz)
        next_ns, replans = t0 + period_ns, 0
        steps = int(self.planner.cfg.steps)
        while self.stop_reason(goal) is None:
            while self.clock_ns() < next_ns and self.stop_reason(goal) is None:
                time.sleep(POLL_S)
            now = self.clock_ns()
            k = int((now - t0) // dt_ns) + 1          # instants 0..k-1 have been observed
            if self.stop_reason(goal) is not None or k + 1 >= steps or now >= end_ns:
                break
            next_ns = now + period_ns
            if k < 2:
                continue
            t1 = t0 + (k - 1) * dt_ns
            try:    # instant k-1's messages may still be on their way (a loaded simulator)
                self.observations.wait_latest(t1, DEFAULT_MAX_EDGE_GAP_S)
            except SilentTopicError:
                pass    # window() says what is missing
            try:
                frames, joints = self.observations.window(t0, t1, k)
                new = self.planner.replan(plan, frames, joints, self.replan_iterations,
                                          past=self.replan_past)
            except (WindowError, ValueError) as e:
                self.publish_status(status('error', goal, stage='replan', reason=str(e)))
                continue
            # The first instant still ahead once published: a stamp in the past would start
            # the remainder late (a controller starts a past trajectory at once).
            ahead_ns = self.clock_ns() + seconds_ns(REPLAN_LEAD_S)
            first = max(k, -(-(ahead_ns - t0) // dt_ns))
            if first >= len(new.joints) - 1 or self.stop_reason(goal) is not None:
                break
            start_ns = t0 + first * dt_ns
            rest = replace(new, joints=new.joints[first:], frames=new.frames[first:])
            self.publish_plan(rest, start_ns, True)
            plan, replans = new, replans + 1
            self.publish_status(status('replanned', goal, replan=replans, observed=k,
                                       first=int(first), seconds=round(float(new.seconds), 4),
                                       loss=finite(new.loss), t0_ns=start_ns,
                                       points=len(rest.joints)))
            if goal.link is not None:
                goal.link.feedback(EXECUTING, iteration=new.iterations,
                                   iterations=self.replan_iterations, best_loss=new.loss,
                                   replans=replans)
        return replans

    def follow_execution(self, goal, plan, msg, end_ns, replans=0):
        """Keep an action goal until its plan's execution ends at ``end_ns``, then finish it.

        A cancel or preemption meanwhile stops the arm where it is (``publish_hold``), and the
        next goal then waits ``settle_s`` from now instead of the rest of the plan.
        """
        result = dict(trajectory=msg, loss=float(plan.loss), iterations=int(plan.iterations),
                      planning_seconds=float(plan.seconds))
        if self.clock_ns() < end_ns:
            goal.link.feedback(EXECUTING, iteration=plan.iterations,
                               iterations=getattr(self.planner, 'iterations', plan.iterations),
                               best_loss=plan.loss, replans=replans)
        while self.clock_ns() < end_ns:
            why = self.stop_reason(goal)
            if why is not None:
                if why != SHUTDOWN and self.publish_hold is not None:
                    self.publish_hold()
                    self.busy_until_ns = self.clock_ns() + self.settle_ns
                return end_stopped(goal, why, 'execution', self.publish_status, **result)
            time.sleep(min(POLL_S, (end_ns - self.clock_ns()) / 1e9 + 1e-3))
        goal.link.finish(SUCCEEDED, '', **result)


class _Flag:
    """An object with ``is_set()`` (as a ``threading.Event``) that asks ``check()``."""

    def __init__(self, check):
        self.check = check

    def is_set(self):
        return bool(self.check())


def load_planner(p):
    """Build the ``inference.Planner`` from the node's parameters (raises CheckpointError)."""
    return Planner(p['checkpoint'] or None, device=p['device'], iterations=int(p['iterations']),
                   samples=int(p['samples']), seed=int(p['seed']), lr=float(p['lr']),
                   patience=int(p['patience']))


class PlannerNode(Node):
    """Plan the goals of ``goal_topic`` and ``action_name`` (module doc); ``PlanWorker`` plans."""

    def __init__(self):
        super().__init__(NAME)
        p = declare_params(self, PARAMS)
        self.planner = load_planner(p)
        self.execute = bool(p['execute'])
        # Replanning cuts windows of the whole execution (5 s of 20 Hz camera and joints).
        self.observations = ObservationBuffer(REPLAN_BUFFER if p['replan_hz'] > 0 else 8,
                                              p['image_topic'], p['joint_topic'])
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
            progress_every=p['progress_every'], publish_hold=self.send_hold,
            replan_hz=p['replan_hz'], replan_iterations=p['replan_iterations'],
            replan_past=p['replan_past'])
        self.create_subscription(String, p['goal_topic'], lambda m, info: self.intake.receive(
            m.data, receive_ns(self, info)), 10)
        subscribe_observations(self, self.observations, p['image_topic'], p['joint_topic'])
        # The action: its execute callbacks wait for the worker (reentrant: they may overlap
        # one another and the goal, cancel and result requests).
        self.action_goal = None             # the newest action goal (it preempts the one before)
        self._action_lock = threading.Lock()
        self._waiting = set()               # ActionLinks whose execute callback still waits
        self.closing = threading.Event()
        self.action = ActionServer(
            self, PlanSentence, p['action_name'], execute_callback=self.execute_action,
            goal_callback=self.on_action_goal,
            cancel_callback=lambda handle: CancelResponse.ACCEPT,
            callback_group=ReentrantCallbackGroup(),
            feedback_pub_qos_profile=QoSProfile(depth=FEEDBACK_DEPTH))
        self.worker.start()
        ckpt = p['checkpoint'] or 'the shipped checkpoint'
        self.get_logger().info(
            f'planning goals from {p["goal_topic"]} and the action {p["action_name"]} with '
            f'{ckpt} ({p["iterations"]} iterations x {p["samples"]} samples); '
            f'execute={p["execute"]}')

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

    def send_plan(self, plan, t0_ns, execute=True):
        """Publish a plan's trajectory (and command) and its imagined frames, starting t0_ns.

        Return the trajectory message.
        """
        points = plan_points(plan)
        msg = joint_trajectory(self.planner.joint_names, [t for t, _ in points],
                               [q for _, q in points], t0_ns)
        if execute and self.pub_cmd is not None:
            self.pub_cmd.publish(msg)
        self.pub_traj.publish(msg)
        for (t, _), rgb in zip(points, plan.frames):
            self.pub_img.publish(rgb8_image(rgb, t0_ns + seconds_ns(t), 'imagined'))
        return msg

    def send_hold(self):
        """Stop the arm where it is: one point at the latest joint state, at once."""
        if self.pub_cmd is None:
            return
        try:
            _, q, _, _ = self.observations.latest()
        except SilentTopicError as e:
            self.get_logger().error(f'cannot stop the arm where it is: {e}')
            return
        q = np.clip(q, JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1])
        self.pub_cmd.publish(joint_trajectory(self.planner.joint_names, [0.0], [q], 0))
        self.get_logger().info('execution stopped: holding the current joints')

    # -- the action ---------------------------------------------------------------------------

    def action_problem(self, request):
        """Return (stage, reason) why an action goal must be rejected at goal time, or None."""
        try:
            parse(request.sentence)
        except SentenceError as e:
            return 'parse', str(e)
        if request.execute and not self.execute:
            return 'execute', (f'execute requested, but {NAME} runs with execute:=false '
                               '(it sends nothing to the arm)')
        with self._action_lock:
            replaces = self.action_goal is not None and not self.action_goal.link.finished.is_set()
        full = None if replaces else self.queue.full()
        return ('queue', f'goal rejected: {full}') if full else None

    def on_action_goal(self, request):
        """Accept or reject an action goal; a rejection's reason goes out as a status."""
        problem = self.action_problem(request)
        if problem is None:
            return GoalResponse.ACCEPT
        self.intake.reject(request.sentence, *problem, source='action')
        return GoalResponse.REJECT

    def send_feedback(self, handle, phase, iteration=0, iterations=0, best_loss=float('nan'),
                      replans=0):
        handle.publish_feedback(PlanSentence.Feedback(
            phase=phase, iteration=int(iteration), iterations=int(iterations),
            best_loss=float(best_loss), replans=int(replans)))

    def execute_action(self, handle):
        """Queue an accepted action goal for the worker and wait for its outcome (no planning)."""
        link = ActionLink(lambda phase, **f: self.send_feedback(handle, phase, **f),
                          lambda: handle.is_cancel_requested)
        self._waiting.add(link)
        try:
            try:
                with self._action_lock:
                    old = self.action_goal
                    if old is not None and old.link.finished.is_set():
                        old = None
                    goal = self.intake.receive(handle.request.sentence, self.now_ns(),
                                               bool(handle.request.execute), link, replace=old)
                    if goal is not None:
                        self.action_goal = goal
            except Exception as e:  # never leave an accepted goal without a result
                goal = None
                link.finish(ABORTED, f'{type(e).__name__}: {e}')
            while not link.finished.wait(POLL_S):
                if self.closing.is_set():
                    link.finish(ABORTED, 'the planner node is shutting down')
                elif handle.is_cancel_requested and self.queue.remove(goal):
                    end_stopped(goal, CANCELED, 'queue', self.send_status)
            return self.finish_action(handle, goal, link.outcome)
        finally:
            self._waiting.discard(link)

    def finish_action(self, handle, goal, outcome):
        """Set the goal handle's final state from ``outcome`` and return the result message."""
        result = PlanSentence.Result(
            status=outcome['status'], reason=outcome['reason'],
            goal_id=goal.goal_id if goal is not None else 0,
            sentence=goal.sentence if goal is not None else handle.request.sentence,
            loss=float(outcome.get('loss', float('nan'))),
            planning_seconds=float(outcome.get('planning_seconds', 0.0)),
            iterations=int(outcome.get('iterations', 0)))
        if outcome.get('trajectory') is not None:
            result.trajectory = outcome['trajectory']
        try:
            if outcome['status'] == SUCCEEDED:
                handle.succeed()
            elif outcome['status'] == CANCELED and handle.is_cancel_requested:
                handle.canceled()
            else:
                handle.abort()
        except Exception as e:  # the server is gone (shutting down)
            if not self.closing.is_set():
                self.get_logger().error(f'action goal {result.goal_id}: {e}')
        return result

    def close(self):
        self.closing.set()      # first: the context is shut down, results cannot go out
        self.worker.stop()
        end = time.monotonic() + CLOSE_WAIT_S
        while self._waiting and time.monotonic() < end:
            time.sleep(POLL_S)


def main(argv=None):
    """Run the planner node; exit status 1 with a clear message for a bad checkpoint."""
    return run_node(PlannerNode, NAME, __doc__, PARAMS, argv, fatal=(CheckpointError,))


if __name__ == '__main__':
    sys.exit(main())
