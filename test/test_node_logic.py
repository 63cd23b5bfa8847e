"""The nodes' logic, without ROS: buffers, queues, statuses, messages, commands, the scene."""

import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import yaml

from fep_language_robot import describer_node, planner_node
from fep_language_robot.core import messages
from fep_language_robot.core.joints import JOINT_NAMES
from fep_language_robot.observations import ObservationBuffer, SilentTopicError, WindowError

ROOT = Path(__file__).resolve().parents[1]
MS = 1_000_000


def frame(i, size=8):
    return np.full((size, size, 3), i % 256, np.uint8)


def filled(n, period_ms=50, t0=0):
    """Return a buffer with n frames and joint states, one every period_ms from t0 (ms)."""
    buf = ObservationBuffer(1000)
    for i in range(n):
        t = (t0 + i * period_ms) * MS
        buf.add_frame(t, frame(i))
        buf.add_joint_state(t, JOINT_NAMES, [i * 0.01] * 6)
    return buf


# -- observations ---------------------------------------------------------------------------

def test_latest_names_silent_topics():
    buf = ObservationBuffer(10)
    with pytest.raises(SilentTopicError, match='/camera/image_raw and /joint_states'):
        buf.latest()
    buf.add_frame(5, frame(1))
    with pytest.raises(SilentTopicError, match='no message on /joint_states') as e:
        buf.latest()
    assert e.value.topics == ('/joint_states',)
    buf.add_joint_state(6, JOINT_NAMES, np.arange(6.0))
    f, q, tf, tj = buf.latest()
    assert (tf, tj) == (5, 6) and q.tolist() == list(range(6)) and f[0, 0, 0] == 1
    with pytest.raises(SilentTopicError, match='/camera/image_raw and /joint_states lately'):
        buf.latest(after_ns=7, since=' lately')


def test_joint_states_by_name_merged_and_checked():
    buf = ObservationBuffer(10)
    names = list(reversed(JOINT_NAMES)) + ['panda_joint3']
    assert buf.add_joint_state(1, JOINT_NAMES[:3], [1, 2, 3])
    assert not buf.joints                    # not every joint known yet
    assert buf.add_joint_state(2, names[:3], [6, 5, 4])
    assert buf.joints[-1][1].tolist() == [1, 2, 3, 4, 5, 6]
    assert buf.add_joint_state(3, names, [60, 50, 40, 30, 20, 10, 99])
    assert buf.joints[-1][1].tolist() == [10, 20, 30, 40, 50, 60]
    assert not buf.add_joint_state(4, JOINT_NAMES, [0.0] * 5)
    assert not buf.add_joint_state(4, JOINT_NAMES, [np.nan] + [0.0] * 5)
    assert len(buf.joints) == 2


def test_wait_latest_waits_for_a_message():
    buf = ObservationBuffer(10)
    buf.add_joint_state(1, JOINT_NAMES, np.zeros(6))
    threading.Timer(0.2, buf.add_frame, (2, frame(0))).start()
    t = time.monotonic()
    assert buf.wait_latest(None, 3.0)[2] == 2
    assert time.monotonic() - t < 2.0
    t = time.monotonic()
    with pytest.raises(SilentTopicError, match='/camera/image_raw'):
        buf.wait_latest(10, 0.3)
    assert 0.25 < time.monotonic() - t < 2.0


def test_window_resamples_with_the_loader_rule():
    buf = filled(100)                        # 20 Hz for 5 s
    frames, joints = buf.window(0, 4900 * MS, 50)
    assert frames.shape == (50, 8, 8, 3) and joints.shape == (50, 6)
    # 10 Hz targets on 20 Hz messages: every second message.
    assert frames[:, 0, 0, 0].tolist() == list(range(0, 100, 2))
    np.testing.assert_allclose(joints[:, 0], np.arange(0, 100, 2) * 0.01)
    # Ties go to the earlier message, as in the loader (target 50 ms between 40 and 60 ms).
    buf = ObservationBuffer(10)
    for i, t in enumerate([0, 40, 60, 100]):
        buf.add_frame(t * MS, frame(i))
        buf.add_joint_state(t * MS, JOINT_NAMES, [i] * 6)
    frames, joints = buf.window(0, 100 * MS, 3)
    assert frames[:, 0, 0, 0].tolist() == [0, 1, 3] and joints[:, 0].tolist() == [0, 1, 3]


def test_window_errors_say_why():
    buf = filled(100)
    with pytest.raises(WindowError, match='holds 40 camera frames from /camera/image_raw, '
                                          'fewer than T=50'):
        buf.window(0, 1950 * MS, 50)
    with pytest.raises(WindowError, match='empty window'):
        buf.window(10, 10, 50)
    with pytest.raises(WindowError, match='covers only'):
        buf.window(-2000 * MS, 4900 * MS, 50)     # the buffer does not reach back that far
    short = ObservationBuffer(60)             # keeps 3 s of 20 Hz
    for i in range(100):
        short.add_frame(i * 50 * MS, frame(i))
        short.add_joint_state(i * 50 * MS, JOINT_NAMES, np.zeros(6))
    with pytest.raises(WindowError, match='not enough data'):
        short.window(0, 4900 * MS, 50)


# -- planner logic -------------------------------------------------------------------------

def goal(i, sentence='grasp red .'):
    return planner_node.Goal(i, sentence, sentence, 0)


def test_goal_queue_bounded_fifo_with_positions():
    q = planner_node.GoalQueue(2)
    assert q.put(goal(1)) == 0
    assert q.get(0.01).goal_id == 1          # being planned
    assert q.put(goal(2)) == 1 and q.put(goal(3)) == 2
    with pytest.raises(planner_node.QueueFull, match='2 goals already wait behind "grasp red ."'):
        q.put(goal(4))
    q.done()
    assert q.get(0.01).goal_id == 2
    assert q.put(goal(5)) == 2
    assert [q.get(0.01).goal_id for _ in range(2)] == [3, 5]
    q.done()
    assert q.get(0.01) is None


def test_goal_intake_statuses():
    sent = []
    intake = planner_node.GoalIntake(planner_node.GoalQueue(1), sent.append, lambda: 42)
    g = intake.receive('Put red on green')
    assert g.sentence == 'put red on green .' and g.received_ns == 42
    assert sent[-1] == {'state': 'accepted', 'goal_id': 1, 'sentence': 'put red on green .',
                        'position': 0}
    assert intake.receive('grasp pink .') is None
    assert sent[-1]['state'] == 'error' and sent[-1]['stage'] == 'parse'
    assert 'unknown colour "pink"' in sent[-1]['reason'] and sent[-1]['goal_id'] == 2
    intake.queue.get(0.01)
    assert intake.receive('grasp blue') is not None and sent[-1]['position'] == 1
    assert intake.receive('grasp green') is None
    assert sent[-1]['stage'] == 'queue' and 'rejected' in sent[-1]['reason']
    assert [s['goal_id'] for s in sent] == [1, 2, 3, 4]
    json.loads(messages.status_json(sent[-1]))
    assert intake.receive('grasp ' + 'red ' * 25000) is None     # a 100 kB sentence
    text = messages.status_json(sent[-1])
    assert len(text) < 600 and '(100006 characters)' in text


def test_plan_points_are_clipped_to_what_the_controller_accepts():
    from fep_language_robot.core.joints import JOINT_LIMITS, JOINT_NAMES
    from fep_sim_bridge.sim import Trajectory
    joints = np.tile(JOINT_LIMITS.mean(axis=1), (50, 1))
    joints[0, 5] = 0.0407          # an observed start: the finger a little past its 0.04 m
    joints[10, 2] = 0.2            # and a planned point past a limit
    plan = SimpleNamespace(joints=joints, dt=0.1)
    points = planner_node.plan_points(plan)
    assert points[0][1][5] == 0.04 and points[10][1][2] == 0.0
    assert points[1][1] == joints[1].tolist()
    Trajectory(JOINT_NAMES, [t for t, _ in points], [q for _, q in points])  # accepted


def test_plan_points_and_message_fields():
    from fep_language_robot.core.joints import JOINT_LIMITS
    lo, hi = JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1]
    joints = lo + (hi - lo) * np.linspace(0, 1, 50 * 6).reshape(50, 6)
    plan = SimpleNamespace(joints=joints, dt=0.1)
    points = planner_node.plan_points(plan)
    assert len(points) == 50 and points[0] == (0.0, joints[0].tolist())
    times = [t for t, _ in points]
    assert times[-1] == pytest.approx(4.9) and np.all(np.diff(times) > 0)
    ns = [messages.seconds_ns(t) for t in times]
    assert ns[:3] == [0, 100 * MS, 200 * MS] and ns[-1] == 4900 * MS
    assert messages.time_fields(1_700_000_000_123_456_789) == (1_700_000_000, 123_456_789)
    img = np.arange(4 * 5 * 3, dtype=np.uint8).reshape(4, 5, 3)
    m = messages.rgb8_image(img, 1_700_000_000_123_456_789, 'imagined')
    assert (m.height, m.width, m.step, m.encoding) == (4, 5, 15, 'rgb8')
    assert bytes(m.data) == img.tobytes() and m.header.frame_id == 'imagined'
    assert (m.header.stamp.sec, m.header.stamp.nanosec) == (1_700_000_000, 123_456_789)
    with pytest.raises(ValueError):
        messages.rgb8_image(np.zeros((4, 4), np.uint8), 0)
    traj = messages.joint_trajectory(['a', 'b'], times[:2], [[1, 2], [3, 4]], 5 * 10**9 + 7)
    assert list(traj.joint_names) == ['a', 'b'] and traj.header.stamp.sec == 5
    assert traj.header.stamp.nanosec == 7 and list(traj.points[1].positions) == [3.0, 4.0]
    d = traj.points[1].time_from_start
    assert (d.sec, d.nanosec) == (0, 100 * MS)


def test_worker_reports_the_silent_topic_and_waits_for_execution():
    sent = []
    now = [10**9]
    worker = planner_node.PlanWorker(None, planner_node.GoalQueue(1), ObservationBuffer(4),
                                     None, sent.append, lambda: now[0],
                                     observation_timeout_s=0.1)
    worker.handle(goal(7))
    assert sent[-1]['state'] == 'error' and sent[-1]['stage'] == 'observation'
    assert sent[-1]['silent'] == ['/camera/image_raw', '/joint_states']
    assert ('no message on /camera/image_raw and /joint_states in the last 1 s'
            in sent[-1]['reason'])
    # A previous plan still executing: the worker waits until its end, then wants fresh data.
    worker.observations.add_frame(now[0], frame(0))
    worker.observations.add_joint_state(now[0], JOINT_NAMES, np.zeros(6))
    worker.busy_until_ns = now[0] + 200 * MS
    threading.Timer(0.2, lambda: now.__setitem__(0, now[0] + 300 * MS)).start()
    t = time.monotonic()
    worker.handle(goal(8))
    assert time.monotonic() - t > 0.15
    assert 'since the previous plan was executed' in sent[-1]['reason']


def test_a_plan_starts_from_an_observation_received_after_its_goal():
    """A frame of the scene before a reset, still the newest when the goal arrives, is not used.

    The worker must wait for the first frame and joint state received after the goal.
    """
    used = []

    class Recorder:       # records what the worker plans from; the planning is not under test
        def plan(self, goals, frames0, joints0, progress=None, should_stop=None):
            used.append((frames0[0, 0, 0, 0], joints0[0, 0]))
            return [SimpleNamespace(joints=np.zeros((3, 6)), dt=0.1, seconds=0.0, loss=1.0,
                                    terms={}, iterations=1)]

    now = [10**9]
    sent = []
    buf = ObservationBuffer(8)
    worker = planner_node.PlanWorker(Recorder(), planner_node.GoalQueue(1), buf,
                                     lambda plan, t0, execute: None, sent.append,
                                     lambda: now[0], execute=False, observation_timeout_s=2.0)
    buf.add_frame(now[0] - 10 * MS, frame(1))           # the old scene, 10 ms before the goal
    buf.add_joint_state(now[0] - 10 * MS, JOINT_NAMES, [0.1] * 6)

    def new_scene():
        buf.add_frame(now[0] + 40 * MS, frame(2))
        buf.add_joint_state(now[0] + 40 * MS, JOINT_NAMES, [0.2] * 6)
    threading.Timer(0.2, new_scene).start()
    worker.handle(planner_node.Goal(1, 'grasp red .', 'grasp red .', now[0]))
    assert used == [(2, 0.2)], (used, sent)
    assert sent[-1]['state'] == 'done'
    # Nothing after the goal: the error says so.
    worker.observation_timeout_s = 0.1
    worker.handle(planner_node.Goal(2, 'grasp red .', 'grasp red .', now[0] + 100 * MS))
    assert sent[-1]['state'] == 'error' and 'since the goal arrived' in sent[-1]['reason']
    assert len(used) == 1


# -- the planner's action logic (no ROS: ActionLink, the queue's preemption, the worker) -----

class StepPlanner:
    """Keeps Planner.plan's contract: progress and should_stop after each iteration."""

    iterations = 50

    def __init__(self, step_s=0.01, on_iteration=None):
        self.step_s, self.on_iteration = step_s, on_iteration

    def plan(self, goals, frames0, joints0, progress=None, should_stop=None):
        from fep_language_robot.inference import PlanCancelled
        for i in range(1, self.iterations + 1):
            time.sleep(self.step_s)
            if progress is not None:
                progress(i, self.iterations, [1.0 / i])
            if self.on_iteration is not None:
                self.on_iteration(i)
            if should_stop is not None and should_stop():
                raise PlanCancelled(i)
        return [SimpleNamespace(joints=np.zeros((3, 6)), dt=0.1, seconds=0.5, loss=0.02,
                                terms={}, iterations=self.iterations)]


def action_goal(i, sentence='grasp red .', execute=None, cancel=lambda: False):
    """Return (Goal with an ActionLink, the feedback list it collects)."""
    fb = []
    link = planner_node.ActionLink(lambda phase, **f: fb.append(dict(f, phase=phase)), cancel)
    return planner_node.Goal(i, sentence, sentence, 0, execute, link), fb


def action_worker(planner, sent, now, held=None, execute=False):
    buf = ObservationBuffer(8)
    worker = planner_node.PlanWorker(
        planner, planner_node.GoalQueue(2), buf,
        lambda plan, t0, ex: SimpleNamespace(t0=t0, executed=ex),   # a message, no JSON
        lambda d: sent.append(json.loads(messages.status_json(d))), lambda: now[0],
        execute=execute, observation_timeout_s=1.0,
        settle_s=0.3, publish_hold=(lambda: held.append(now[0])) if held is not None else None)

    def feed():       # observations received after any goal of these tests
        buf.add_frame(now[0] + 10 * MS, frame(1))
        buf.add_joint_state(now[0] + 10 * MS, JOINT_NAMES, [0.1] * 6)
    threading.Timer(0.05, feed).start()
    return worker


def test_action_link_finishes_once_and_names_its_stop():
    cancel = [False]
    link = planner_node.ActionLink(cancel_requested=lambda: cancel[0])
    assert link.stop_reason() is None
    link.preempted_by = goal(9)
    assert link.stop_reason() == 'preempted'
    cancel[0] = True
    assert link.stop_reason() == 'canceled'            # the client's cancel comes first
    assert link.finish('canceled', 'why', iterations=2) and link.finished.is_set()
    assert not link.finish('succeeded')
    assert link.outcome == {'status': 'canceled', 'reason': 'why', 'iterations': 2}


def test_goal_queue_replaces_and_removes():
    q = planner_node.GoalQueue(1)
    a, b, c, d = goal(1), goal(2), goal(3), goal(4)
    assert q.put(a) == 0 and q.get(0.01) is a
    assert q.put(b) == 1 and 'already wait' in q.full()
    assert q.put_in_place_of(c, b) == (1, 'waiting')     # c takes b's place: no bound
    assert q.put_in_place_of(d, a) == (1, 'active')      # a being planned: d waits first
    assert list(q.pending) == [d, c]
    assert q.remove(c) and not q.remove(c) and list(q.pending) == [d]
    with pytest.raises(planner_node.QueueFull):           # neither waiting nor active: a put
        q.put_in_place_of(goal(5), b)


def test_a_new_action_goal_preempts_a_waiting_one_in_its_place():
    sent = []
    q = planner_node.GoalQueue(1)
    intake = planner_node.GoalIntake(q, sent.append, lambda: 42)
    topic = intake.receive('grasp blue')                     # being planned
    q.get(0.01)
    old, old_fb = action_goal(0)
    first = intake.receive('grasp red', link=old.link)
    assert first.link is old.link and old_fb == [{'phase': 'queued'}]
    assert sent[-1] == {'state': 'accepted', 'goal_id': 2, 'sentence': 'grasp red .',
                        'position': 1, 'source': 'action'}
    new, _ = action_goal(0)
    second = intake.receive('move green left', link=new.link, replace=first)
    assert list(q.pending) == [second] and q.active is topic
    assert old.link.outcome['status'] == 'preempted'
    assert 'preempted by goal 3 ("move green left .") while waiting in the queue' in (
        old.link.outcome['reason'])
    assert [s['state'] for s in sent[-2:]] == ['preempted', 'accepted']
    assert sent[-2]['goal_id'] == 2 and sent[-2]['stage'] == 'queue'
    # A bad sentence: an error status with the reason, the link aborted with it.
    bad, _ = action_goal(0)
    assert intake.receive('grasp pink', link=bad.link) is None
    assert sent[-1]['state'] == 'error' and sent[-1]['source'] == 'action'
    assert bad.link.outcome['status'] == 'aborted' and 'pink' in bad.link.outcome['reason']


def test_action_goals_rejected_at_goal_time_say_why():
    node = SimpleNamespace(execute=False, _action_lock=threading.Lock(), action_goal=None,
                           queue=planner_node.GoalQueue(0))

    def problem(sentence, execute=False):
        request = SimpleNamespace(sentence=sentence, execute=execute)
        return planner_node.PlannerNode.action_problem(node, request)
    stage, reason = problem('grasp pink')
    assert stage == 'parse' and 'unknown colour "pink"' in reason
    stage, reason = problem('grasp red', execute=True)
    assert stage == 'execute' and 'execute:=false' in reason
    assert problem('grasp red') is None
    node.queue.put(goal(1))
    node.queue.get(0.01)                     # one being planned, room for none
    stage, reason = problem('grasp red')
    assert stage == 'queue' and reason.startswith('goal rejected: 0 goals already wait')
    node.action_goal, _ = action_goal(2)     # a live action goal: the new one replaces it
    assert problem('grasp red') is None


def test_worker_feeds_back_every_iteration_and_finishes_an_action_goal():
    sent, now = [], [10**9]
    worker = action_worker(StepPlanner(), sent, now)
    g, fb = action_goal(1)
    worker.handle(g)
    assert [f['phase'] for f in fb[:2]] == ['observing', 'planning']
    planning = [f for f in fb if f['phase'] == 'planning']
    assert [f['iteration'] for f in planning] == list(range(1, 51))
    assert planning[-1]['best_loss'] == pytest.approx(1 / 50)
    out = g.link.outcome
    assert out['status'] == 'succeeded'
    assert out['trajectory'] == SimpleNamespace(t0=now[0], executed=False)
    assert out['loss'] == 0.02 and out['iterations'] == 50
    assert sent[-1]['state'] == 'done' and sent[-1]['executed'] is False


def test_worker_stops_a_cancelled_plan_within_one_iteration():
    sent, now = [], [10**9]
    cancel = [False]
    planner = StepPlanner(on_iteration=lambda i: cancel.__setitem__(0, i >= 4))
    worker = action_worker(planner, sent, now)
    g, fb = action_goal(1, cancel=lambda: cancel[0])
    worker.handle(g)
    assert [f['iteration'] for f in fb if f['phase'] == 'planning'] == [1, 2, 3, 4]
    out = g.link.outcome
    assert out['status'] == 'canceled' and out['iterations'] == 4
    assert out['reason'] == 'canceled by the client while planning'
    assert sent[-1]['state'] == 'canceled' and sent[-1]['stage'] == 'planning'
    assert not any(s['state'] == 'done' for s in sent)
    # Preempted by a newer goal: the same stop, its own status and reason.
    newer = goal(2, 'grasp blue .')
    planner.on_iteration = lambda i: setattr(g2.link, 'preempted_by', newer if i >= 2 else None)
    g2, _ = action_goal(3)
    worker.observations.add_frame(now[0] + 20 * MS, frame(1))
    worker.observations.add_joint_state(now[0] + 20 * MS, JOINT_NAMES, [0.1] * 6)
    worker.handle(g2)
    assert g2.link.outcome['status'] == 'preempted' and g2.link.outcome['iterations'] == 2
    assert 'preempted by goal 2 ("grasp blue .") while planning' in g2.link.outcome['reason']


def test_a_cancel_during_execution_holds_the_arm_where_it_is():
    sent, now, held = [], [10**9], []
    cancel = [False]
    worker = action_worker(StepPlanner(step_s=0.0), sent, now, held, execute=True)
    g, fb = action_goal(1, execute=True, cancel=lambda: cancel[0])
    threading.Timer(0.4, lambda: cancel.__setitem__(0, True)).start()
    t = time.monotonic()
    worker.handle(g)                    # the plan's 0.2 s from t0, on a clock that stands still
    assert time.monotonic() - t > 0.3
    assert fb[-1]['phase'] == 'executing' and len(held) == 1
    out = g.link.outcome
    assert out['status'] == 'canceled'
    assert out['reason'] == 'canceled by the client while executing its plan'
    assert out['trajectory'].executed is True and sent[-1]['stage'] == 'execution'
    assert worker.busy_until_ns == held[0] + 300 * MS       # settle from the stop, not the plan
    # Not cancelled: the goal ends when the execution does (no hold).
    g2, fb2 = action_goal(2, execute=True)
    worker.busy_until_ns = None
    worker.observations.add_frame(now[0] + 20 * MS, frame(1))
    worker.observations.add_joint_state(now[0] + 20 * MS, JOINT_NAMES, [0.1] * 6)
    threading.Timer(0.3, lambda: now.__setitem__(0, now[0] + 1000 * MS)).start()
    worker.handle(g2)
    assert g2.link.outcome['status'] == 'succeeded' and len(held) == 1
    # execute false for one goal of an executing node: planned, not sent, ends at once.
    g3, fb3 = action_goal(3, execute=False)
    worker.busy_until_ns = None
    worker.observations.add_frame(now[0] + 20 * MS, frame(1))
    worker.observations.add_joint_state(now[0] + 20 * MS, JOINT_NAMES, [0.1] * 6)
    worker.handle(g3)
    assert g3.link.outcome['trajectory'].executed is False and worker.busy_until_ns is None
    assert 'executing' not in [f['phase'] for f in fb3]


# -- describer logic -----------------------------------------------------------------------

def marker(phase, **kw):
    return json.dumps(dict(kw, phase=phase))


def test_triggers_make_windows():
    tr = describer_node.Triggers(50, 0.1, settle_s=0.3)
    missed = tr.on_marker(1, marker('end', sentence='grasp red .'))   # its start was missed
    sent = []
    describer_node.DescribeWorker(None, filled(1), sent.append, lambda: 0, 50).handle(missed)
    assert sent[0]['state'] == 'error' and 'without a start marker' in sent[0]['reason']
    assert sent[0]['reference'] == 'grasp red .' and 'error' not in sent[0]
    assert tr.on_marker(2, 'not json') is None
    assert tr.on_marker(10, marker('start', sentence='grasp red .', seed=3)) is None
    job = tr.on_marker(4910, marker('end', success=True))
    assert (job.trigger, job.t0_ns, job.t1_ns, job.due_ns) == ('episode', 10, 4910, 4910)
    assert job.info == {'reference': 'grasp red .', 'seed': 3, 'success': True}
    job = tr.on_trajectory(10**9, 4.9)
    assert (job.t0_ns, job.t1_ns, job.due_ns) == (10**9, 5.9e9, 6.2e9)
    job = tr.on_request(10 * 10**9)
    assert (job.t0_ns, job.t1_ns) == (5.1e9, 10e9) and job.window()['seconds'] == 4.9
    only = describer_node.Triggers(50, 0.1, enabled=['request'])
    assert only.on_trajectory(0, 1.0) is None and only.on_marker(0, marker('start')) is None
    with pytest.raises(ValueError, match='unknown trigger'):
        describer_node.Triggers(50, 0.1, enabled=['bogus'])


def test_job_queue_due_order_bound_and_supersede():
    sent = []
    w = describer_node.DescribeWorker(None, filled(10), sent.append, lambda: 0, 50,
                                      queue_size=2)
    tr = describer_node.Triggers(50, 0.1, settle_s=0.0)
    first = tr.on_trajectory(0, 4.9)
    w.submit(first)
    w.submit(tr.on_trajectory(2 * 10**9, 4.9))             # replaces the running one
    assert sent[-1]['state'] == 'error' and 'superseded' in sent[-1]['reason']
    assert sent[-1]['job_id'] == first.job_id
    w.submit(tr.on_request(10**9))
    w.submit(tr.on_request(10**9))
    assert 'rejected' in sent[-1]['reason'] and len(w.queue) == 2
    assert w.queue.take_due(10**9, 0.01).trigger == 'request'
    assert w.queue.take_due(10**9, 0.01) is None           # the trajectory is not due yet
    assert w.queue.take_due(7 * 10**9, 0.01).trigger == 'trajectory'


def test_describe_worker_reports_short_windows():
    sent = []
    w = describer_node.DescribeWorker(None, filled(30), sent.append, lambda: 0, 50)
    w.handle(describer_node.Triggers(50, 0.1).on_request(1450 * MS))
    assert sent[-1]['state'] == 'error' and sent[-1]['trigger'] == 'request'
    assert 'not enough data' in sent[-1]['reason'] and sent[-1]['window']['seconds'] == 4.9


def test_describe_worker_waits_for_messages_still_in_the_executor():
    # The window ends at a marker's arrival; frames that arrived before it may be buffered a
    # little later (the executor runs one callback at a time): the worker waits for them.
    buf, got = filled(90), []               # 0 .. 4.45 s; the window runs to 4.9 s
    d = SimpleNamespace(sentence='grasp red .', words=['grasp', 'red', '.', '.', '.'],
                        word_probs=np.ones(5), confidence=0.9, loss=1.0, seconds=0.1,
                        ranking=[])
    describer = SimpleNamespace(describe=lambda f, j: got.append((f, j)) or [d])
    sent = []
    w = describer_node.DescribeWorker(describer, buf, sent.append, lambda: 0, 50)

    def late():
        time.sleep(0.1)
        for i in range(90, 100):             # 4.5 .. 4.95 s
            buf.add_frame(i * 50 * MS, frame(i))
            buf.add_joint_state(i * 50 * MS, JOINT_NAMES, [i * 0.01] * 6)
    threading.Thread(target=late).start()
    w.handle(describer_node.Triggers(50, 0.1).on_request(4900 * MS))
    assert sent[-1]['state'] == 'done', sent[-1]
    frames, joints = got[0]
    assert frames.shape[1] == 50 and frames[0, -1, 0, 0, 0] == 98   # the frame at 4.9 s
    assert joints[0, -1, 0] == pytest.approx(0.98)


def test_observation_times_never_go_back():
    buf = filled(3)                          # 0, 50, 100 ms
    buf.add_frame(20 * MS, frame(7))
    buf.add_joint_state(20 * MS, JOINT_NAMES, [0.5] * 6)
    assert buf.frames[-1][0] == buf.joints[-1][0] == 100 * MS


def test_description_status():
    job = describer_node.Job(3, 'episode', 0, 4900 * MS, 0, {'reference': 'grasp red .'})
    d = SimpleNamespace(sentence='grasp red .', words=['grasp', 'red', '.', '.', '.'],
                        word_probs=np.array([0.9, 0.8, 1.0, 1.0, 1.0]), confidence=0.72,
                        loss=1.5, seconds=0.25,
                        ranking=[('grasp red .', 1.5, 0.72), ('grasp blue .', 2.0, 0.28)])
    s = describer_node.description_status(job, d)
    assert s['state'] == 'done' and s['sentence'] == 'grasp red .'
    assert s['ranking'] == [['grasp red .', 1.5, 0.72], ['grasp blue .', 2.0, 0.28]]
    assert s['word_probs'] == [0.9, 0.8, 1.0, 1.0, 1.0] and s['reference'] == 'grasp red .'
    assert s['window'] == {'start_ns': 0, 'end_ns': 4900 * MS, 'seconds': 4.9}
    json.dumps(s, allow_nan=False)
    d.sentence, d.words = None, ['grasp', 'on', '.', '.', '.']
    s = describer_node.description_status(job, d)
    assert s['state'] == 'error' and 'grasp on . . . are not a sentence' in s['reason']


# -- parameters and --help -------------------------------------------------------------------

NODES = ['fep_language_robot.planner_node', 'fep_language_robot.describer_node',
         'fep_sim_bridge.sim_node', 'fep_sim_bridge.demonstrator_node',
         'fep_sim_bridge.recorder_node', 'fep_sim_bridge.player_node']


@pytest.mark.parametrize('name', NODES)
def test_params_yaml_matches_the_declared_parameters(name):
    import importlib
    module = importlib.import_module(name)
    data = yaml.safe_load((ROOT / 'params' / f'{module.NAME}.yaml').read_text())
    assert list(data) == ['/**'], 'keyed by /** so that renamed nodes keep their values'
    values = data['/**']['ros__parameters']
    assert values == {k: p.default for k, p in module.PARAMS.items()}
    for key, value in values.items():
        p = module.PARAMS[key]
        assert p.description and p.problem(value) is None, key
        d = p.descriptor()
        if isinstance(p.default, (int, float)) and not isinstance(p.default, bool):
            assert p.low is not None, f'{key}: a number without a range'
            rng = (d.integer_range or d.floating_point_range)[0]
            assert (rng.from_value, rng.to_value) == (p.low, p.high)


def test_param_problems_name_the_reason():
    from fep_language_robot.core.node_main import Param, unknown_overrides
    from fep_sim_bridge import sim_node
    from fep_language_robot.core.episode import GRIDS
    assert sim_node.PARAMS['grid'].choices == tuple(GRIDS)
    assert 'must be in [0.1, 1000.0], got 0.0' in sim_node.PARAMS['rate'].problem(0.0)
    assert 'must be one of train, test' in sim_node.PARAMS['grid'].problem('moon')
    assert 'must be in [0, ' in sim_node.PARAMS['seed'].problem(-3)
    assert 'colour' in sim_node.PARAMS['task'].problem('grasp black .')
    assert 'with a point: 20.0' in sim_node.PARAMS['rate'].problem(20)
    assert 'must be in [1, ' in planner_node.PARAMS['iterations'].problem(-5)
    assert 'not a valid topic name' in planner_node.PARAMS['goal_topic'].problem('/a b')
    assert 'some of episode' in describer_node.PARAMS['triggers'].problem(['episode', 'x'])
    assert Param(1, 'x', 0, 2).problem(True) is not None
    text = unknown_overrides(['itrations', 'use_sim_time', 'qos_overrides./x.depth'],
                             planner_node.PARAMS)
    assert text.startswith('unknown parameter itrations (did you mean iterations?)')


@pytest.mark.timeout(60)
@pytest.mark.parametrize('module', ['planner_node', 'describer_node'])
def test_help_exits_0_without_ros(module):
    # The node classes import rclpy with the module; --help must not initialise ROS.
    code = ('import sys; sys.argv[1:] = ["--help"]; import rclpy; inits = []; '
            'rclpy.init = lambda *a, **k: inits.append(a); from fep_language_robot import '
            + module + ' as m; r = m.main(); assert not inits, "initialised ROS"; sys.exit(r)')
    out = subprocess.run([sys.executable, '-c', code], cwd=ROOT, capture_output=True,
                         text=True, timeout=50)
    assert out.returncode == 0, out.stderr
    assert 'checkpoint (default: \'\')' in out.stdout and 'parameters:' in out.stdout


# -- demo helpers ------------------------------------------------------------------------------

def test_demo_default_goals_mix_training_and_held_out_cells():
    from fep_language_robot.demo import cell_kind, default_goals
    from fep_language_robot.splits import make_split
    split = make_split('A1', 0).to_json()
    goals = default_goals(split)
    kinds = [cell_kind(g, split) for g in goals]
    assert len(goals) == 4 and len(set(goals)) == 4
    assert kinds == ['train', 'held out', 'train', 'held out']
    assert len({g.split()[0] for g in goals}) > 1      # not all of one verb
    assert default_goals(None) and cell_kind('grasp red .', None) == ''


def test_demo_montage_and_table(tmp_path):
    from fep_language_robot import demo, montage
    imagined = np.stack([frame(i) for i in range(12)])
    observed = np.stack([frame(100 + i) for i in range(12)])
    img = montage.montage(imagined, observed, every=5, scale=2, gap=1)
    # Instants 0, 5, 10 and the last (11), 8x8 frames upscaled to 16x16.
    assert img.shape == (2 * 16 + 1, 4 * 16 + 3, 3)
    assert img[0, 0, 0] == 0 and img[0, 17, 0] == 5 and img[0, -1, 0] == 11
    assert img[17, 0, 0] == 100 and img[-1, -1, 0] == 111
    montage.write_png(tmp_path / 'x.png', img)
    import cv2
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / 'x.png'))[:, :, ::-1], img)
    assert montage.png_name(0, 'put red on green .') == '01_put_red_on_green.png'
    results = [demo.GoalResult('grasp red .', 'train', 0, 1.234, 2.0, True, 'held',
                               'grasp red .', 0.9),
               demo.GoalResult('grasp blue .', 'held out', 1, error='no message on /goal')]
    table = demo.format_table(results)
    assert '| grasp red . | train | 1.23 | yes | grasp red . (0.90) |' in table
    assert 'error: no message on /goal' in table
    assert ('task success 1/2, described correctly 1/2, planned from another scene than the '
            'camera showed 0/2') in table
    # A plan whose frame 0 is not the scene the camera showed is flagged.
    results[0].frame0_diff = 7.4
    assert 'planned from another scene (frame 0 differs by 7.4)' in demo.format_table(results)
    assert 'camera showed 1/2' in demo.format_table(results)
    results[0].frame0_diff = 0.05
    assert 'another scene (' not in demo.format_table(results)
    # No camera frames: the imagined row alone, never a black row.
    assert montage.montage(imagined, None, every=5, scale=2, gap=1).shape == (16, 4 * 16 + 3, 3)


@pytest.mark.timeout(60)
def test_run_node_reports_fatal_errors_with_exit_status_1(capsys):
    from fep_language_robot.core.node_main import run_node

    def bad_node():
        raise FileNotFoundError('no checkpoint at x.pt')
    handlers = [signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)]
    assert run_node(bad_node, 'x_node', 'doc', {}, ['x_node'], fatal=(FileNotFoundError,)) == 1
    assert capsys.readouterr().err == 'x_node: error: no checkpoint at x.pt\n'
    with pytest.raises(FileNotFoundError):
        run_node(bad_node, 'x_node', 'doc', {}, ['x_node'])
    # No node ran: the caller's Ctrl-C handling is as it was (a CLI or a test goes on).
    assert [signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)] == handlers


def test_demonstrator_commands_parse_and_count_seeds():
    from fep_language_robot.core.language import SentenceError
    from fep_sim_bridge.demonstrator_node import CommandError, parse_command
    counts = {}
    assert parse_command('grasp red', 4, 'train', counts) == ('grasp red .', 4, 'train')
    assert parse_command('grasp red .', 4, 'train', counts) == ('grasp red .', 5, 'train')
    assert parse_command('{"sentence": "move blue left", "seed": 9, "grid": "test"}', 4,
                         'train', counts) == ('move blue left .', 9, 'test')
    for text, error, why in (('{"seed": 1}', CommandError, 'needs "sentence"'),
                             ('{"sentence": "grasp red", "seed": "x"}', CommandError,
                              'seed must be an integer'),
                             ('{"sentence": "grasp red", "grid": "moon"}', CommandError,
                              'unknown grid "moon"'),
                             ('{not json', CommandError, 'not valid JSON'),
                             ('fly red', SentenceError, '')):
        with pytest.raises(error, match=why or None):
            parse_command(text, 0, 'train', counts)


def test_scene_watcher_waits_for_the_scene_and_the_arm_at_home():
    from fep_sim_bridge.sim import HOME
    from fep_sim_bridge.sim_client import SceneWatcher, scene_matches
    w = SceneWatcher()
    with pytest.raises(ValueError, match='not JSON'):
        w.on_scene('{')
    with pytest.raises(TimeoutError, match='no /joint_states'):
        w.wait_home(0.05, 0.05, TimeoutError)
    w.on_joints(['panda_joint1'], [0.0])              # not every joint: not kept
    assert w.joints is None
    far = np.array(HOME) + [0.2, 0, 0, 0, 0, 0]
    w.on_joints(list(JOINT_NAMES)[::-1], far[::-1])   # by name, any order
    with pytest.raises(TimeoutError, match='0.200 from its home pose'):
        w.wait_home(0.05, 0.05, TimeoutError)
    threading.Timer(0.05, lambda: w.on_joints(JOINT_NAMES, HOME)).start()
    w.wait_home(0.05, 10.0, TimeoutError)
    assert np.allclose(w.joints, HOME)
    w.on_scene(json.dumps({'seed': 2, 'grid': 'test', 'task': None}))
    later = json.dumps({'seed': 3, 'grid': 'test', 'task': 'grasp red .'})
    threading.Timer(0.05, lambda: w.on_scene(later)).start()
    scene = w.wait_scene(lambda s: scene_matches(s, 3, 'test', 'grasp red .'), 10.0,
                         TimeoutError)
    assert scene['seed'] == 3
    w.clear()
    assert w.scene is None and w.joints is None
    with pytest.raises(TimeoutError, match='no matching /sim/scene within 0.05 s'):
        w.wait_scene(lambda s: True, 0.05, TimeoutError)


def test_sim_loop_catches_up_a_trajectory_and_skips_ahead_only_when_idle():
    """A stalled sim_node (the clock jumps 1 s) publishes every frame of a running trajectory,
    stamped start + k / rate, late; idle, it skips ahead instead."""
    from fep_sim_bridge.sim import HOME, PHYSICS_HZ, Trajectory
    from fep_sim_bridge.sim_node import SimLoop
    jump, ticks, logs = [0.0], [], []

    def clock():
        return time.monotonic() + jump[0]

    def publish(q, v, rgb, scene, t):
        if q is not None:
            ticks.append(t)

    def log(level, text):       # with the last tick published before it (loop's thread)
        logs.append((text, ticks[-1] if ticks else None))

    loop = SimLoop(publish, rate=20.0, render=False, clock=clock, log=log)
    try:
        start = clock() + 0.2
        target = np.array(HOME) + [0.1, 0.0, 0.0, 0.0, 0.0, 0.0]
        loop.follow(Trajectory(JOINT_NAMES, [0.5, 1.0], [target, HOME]), start)
        while clock() < start + 0.4:
            time.sleep(0.01)
        jump[0] = 1.0              # a 1 s stall, 0.4 s into the trajectory
        # Until the loop has published the trajectory's end (it catches up as fast as it
        # can; a loaded machine takes longer than a fixed wait, so wait for the fact, <= 20 s).
        deadline = time.monotonic() + 20.0
        while not (ticks and ticks[-1] >= start + 1.05) and time.monotonic() < deadline:
            time.sleep(0.01)
        # Never skipped during the trajectory; right after its last frame (start + 1.0) a
        # loaded machine may still be > MAX_LAG_S behind, and then skipping ahead is right.
        assert any('catching up' in x for x, _ in logs), logs
        assert not any('skipping' in x and t < start + 1.0 - 0.025 for x, t in logs), logs
        jump[0] = 2.0              # a stall with no trajectory running
        time.sleep(0.3)
    finally:
        loop.stop()
    # The trajectory starts on the first tick at or after its start (at most a physics step
    # later), and its 21 frames follow 1 / rate apart, none skipped.
    first = next(i for i, t in enumerate(ticks) if t >= start - 1e-6)
    during = ticks[first:first + 21]
    assert 0 <= during[0] - start <= 1 / PHYSICS_HZ + 1e-6
    assert np.allclose(np.diff(during), 0.05), during
    assert any('skipping ahead' in x for x, _ in logs), logs
