"""planner_node, describer_node and sim_node as separate processes over a private ROS domain.

The checkpoint is ``$FEP_TEST_CHECKPOINT`` if set, else the one shipped in the package when it
exists; otherwise (a clean clone before the model is trained) a tiny model (T = 10, a few
hundred parameters per layer) is trained for two epochs on four freshly generated demos, once
per session.  A trained checkpoint must describe the test episode with a sentence.
"""

import json
import os

import numpy as np
import pytest

from fep_language_robot.core.joints import JOINT_NAMES
from ros_helpers import DOMAIN, Probe, start_node, stop

TINY_T = 10
TINY_CELLS = ['grasp red', 'move blue left', 'put yellow on green', 'grasp green']
TINY_CONFIG = {'T': TINY_T, 'vision_channels': [4, 8, 8], 'proprio_units': [16, 16, 8],
               'readout_hidden': 16, 'd_dim': 16, 'z_dim': 2, 'lang_units': 8, 'pb_dim': 2,
               'epochs': 2, 'batch_size': 4, 'checkpoint_every': 100}
# Small inference for speed: the nodes' logic, not the model, is under test here.
FAST = ('iterations:=3', 'samples:=2')
SHIPPED_DESCRIBE = ('iterations:=20', 'samples:=2')
# Topics that publishers send best effort (sensor-data QoS); the others are reliable.
SENSOR_TOPICS = ('/camera/image_raw', '/joint_states')
pytestmark = pytest.mark.ros


@pytest.fixture(scope='session')
def checkpoint(tmp_path_factory):
    """Return (path, T, trained): $FEP_TEST_CHECKPOINT, the shipped one or a tiny one."""
    from fep_language_robot.inference import default_checkpoint
    path = os.environ.get('FEP_TEST_CHECKPOINT') or default_checkpoint()
    if os.path.isfile(path):
        from fep_language_robot.checkpoint import read_checkpoint
        return path, int(read_checkpoint(path)['config']['T']), True
    from fep_language_robot.data import load_bags
    from fep_language_robot.model.config import load_config
    from fep_language_robot.train import train
    from fep_sim_bridge.dataset import generate
    tmp = tmp_path_factory.mktemp('tiny_checkpoint')
    generate(tmp / 'bag', per_cell=1, cells=TINY_CELLS, grid='train', seed=0, T=TINY_T,
             progress=False)
    cfg = load_config('paper', TINY_CONFIG)
    train(load_bags(tmp / 'bag', T=TINY_T), cfg, tmp / 'run', seed=0, progress=False,
          log=lambda *a: None)
    return str(tmp / 'run' / 'last.pt'), TINY_T, False


def frame_size(path):
    """Return the frame size (pixels) of the checkpoint at ``path``."""
    from fep_language_robot.checkpoint import read_checkpoint
    return int(read_checkpoint(path)['config']['image_size'])


class Listener(Probe):
    """A probe node that records what arrives on the topics it is given."""

    def __init__(self, topics):
        from rclpy.qos import qos_profile_sensor_data
        super().__init__('test_planner_ros')
        for topic, cls in topics.items():
            self.listen(cls, topic, qos_profile_sensor_data if topic in SENSOR_TOPICS else 100)

    def statuses(self, topic):
        return [json.loads(m.data) for _, m in self.got[topic]]


@pytest.mark.timeout(150)
def test_planner_plans_executes_and_survives_bad_input(checkpoint):
    from sensor_msgs.msg import Image, JointState
    from std_msgs.msg import String
    from trajectory_msgs.msg import JointTrajectory
    path, T, _ = checkpoint
    topics = {'/planner/status': String, '/planner/joint_trajectory': JointTrajectory,
              '/planner/imagined/image_raw': Image, '/joint_states': JointState}
    ros = Listener(topics)
    planner = start_node('fep_language_robot.planner_node', f'checkpoint:={path}', *FAST)
    sim = None
    try:
        pub = ros.node.create_publisher(String, '/goal', 10)
        ros.spin_until(lambda: pub.get_subscription_count() > 0, 60, 'the planner', [planner])

        def states():
            return ros.statuses('/planner/status')

        # No simulator yet: the error names both silent topics.
        pub.publish(String(data='grasp red .'))
        ros.spin_until(lambda: any(s['state'] == 'error' for s in states()), 20,
                       'the silent-topic error', [planner])
        err = [s for s in states() if s['state'] == 'error'][0]
        assert err['stage'] == 'observation' and err['goal_id'] == 1
        assert err['silent'] == ['/camera/image_raw', '/joint_states'], err

        sim = start_node('fep_sim_bridge.sim_node', 'seed:=3')
        ros.spin_until(lambda: len(ros.got['/joint_states']) > 10, 60, 'the simulator',
                       [planner, sim])
        # A bad sentence: an error naming the word, then the next good goal is planned.
        pub.publish(String(data='grasp pink .'))
        pub.publish(String(data='move green left'))
        ros.spin_until(lambda: any(s['state'] == 'done' for s in states()), 60, 'the plan',
                       [planner, sim])
        by_id = {}
        for s in states():
            by_id.setdefault(s['goal_id'], []).append(s)
        assert [s['state'] for s in by_id[2]] == ['error'], by_id
        assert by_id[2][0]['stage'] == 'parse' and 'unknown colour "pink"' in by_id[2][0]['reason']
        kinds = [s['state'] for s in by_id[3]]
        assert kinds[0] == 'accepted' and kinds[-1] == 'done' and 'progress' in kinds, kinds
        done = by_id[3][-1]
        assert done['sentence'] == 'move green left .' and done['iterations'] == 3
        assert done['points'] == T and np.isfinite(done['loss']) and done['seconds'] > 0
        assert set(done['terms']) == {'language', 'binding', 'kl'}

        ros.spin_until(lambda: len(ros.got['/planner/imagined/image_raw']) >= T
                       and ros.got['/planner/joint_trajectory'], 10, 'the plan messages')
        traj = ros.got['/planner/joint_trajectory'][0][1]
        assert list(traj.joint_names) == list(JOINT_NAMES) and len(traj.points) == T
        tfs = [p.time_from_start.sec + p.time_from_start.nanosec * 1e-9 for p in traj.points]
        np.testing.assert_allclose(tfs, np.arange(T) * 0.1, atol=1e-9)
        t0 = traj.header.stamp.sec * 10**9 + traj.header.stamp.nanosec
        assert t0 == done['t0_ns']
        images = [m for _, m in ros.got['/planner/imagined/image_raw']]
        assert len(images) == T
        stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in images]
        assert [s - t0 for s in stamps] == [round(t * 1e9) for t in tfs]
        size = frame_size(path)
        assert all((m.encoding, m.height, m.width) == ('rgb8', size, size) for m in images)

        # Executed on the arm: the joints end at the plan's final point.
        final = np.array(traj.points[-1].positions)
        start = np.array(traj.points[0].positions)
        t_end = t0 + int((tfs[-1] + 1.5) * 1e9)
        ros.spin_until(lambda: ros.got['/joint_states'][-1][0] > t_end, 30, 'the execution',
                       [planner, sim])
        q = np.array(ros.got['/joint_states'][-1][1].position)
        err = np.abs(q - final)
        assert np.max(err[:5]) < 0.05, (q, final, start)
        moved = np.max(np.abs(final - start)[:5])
        assert moved < 0.05 or np.max(err[:5]) < 0.5 * moved
    finally:
        outs = [stop(p) for p in (planner, sim) if p is not None]
        ros.close()
    assert 'Traceback' not in ''.join(outs), outs


@pytest.mark.timeout(60)
def test_bad_checkpoint_fails_at_start_up(tmp_path):
    bad = tmp_path / 'bad.pt'
    bad.write_bytes(b'not a checkpoint')
    for module, path in (('fep_language_robot.planner_node', bad),
                         ('fep_language_robot.describer_node', tmp_path / 'missing.pt')):
        proc = start_node(module, f'checkpoint:={path}')
        try:
            out, _ = proc.communicate(timeout=40)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(5)
        assert proc.returncode == 1, out
        assert str(path) in out and 'error' in out and 'Traceback' not in out, out


@pytest.mark.timeout(120)
def test_describer_describes_an_episode(checkpoint, tmp_path):
    from std_msgs.msg import Empty, String
    from fep_sim_bridge.dataset import generate
    path, T, shipped = checkpoint
    generate(tmp_path / 'bag', per_cell=1, cells=['grasp red'], grid='train', seed=5, T=T,
             progress=False)
    ros = Listener({'/describer/status': String, '/describer/sentence': String,
                    '/task/episode': String})
    # The trained model gets enough iterations to find a sentence.
    describer = start_node('fep_language_robot.describer_node', f'checkpoint:={path}',
                           *(SHIPPED_DESCRIBE if shipped else FAST))
    player = None
    try:
        req = ros.node.create_publisher(Empty, '/describer/request', 10)
        ros.spin_until(lambda: req.get_subscription_count() > 0, 60, 'the describer',
                       [describer])
        # Nothing seen yet: a request gets an error saying so.
        req.publish(Empty())
        ros.spin_until(lambda: ros.got['/describer/status'], 20, 'the request status',
                       [describer])
        s = ros.statuses('/describer/status')[0]
        assert s['state'] == 'error' and s['trigger'] == 'request'
        assert 'not enough data' in s['reason'] and '/camera/image_raw' in s['reason']
        player = start_node('fep_sim_bridge.player_node', f'bag:={tmp_path / "bag"}',
                            'delay_s:=3.0')
        ros.spin_until(lambda: any(x['trigger'] == 'episode'
                                   for x in ros.statuses('/describer/status')), 60,
                       'the description of the episode', [describer])
        s = [x for x in ros.statuses('/describer/status') if x['trigger'] == 'episode'][0]
        assert s['state'] in ('done', 'error')
        assert s['reference'] == 'grasp red .' and s['success'] is True
        # The window runs between the markers' arrivals (as this probe saw them too); the
        # player's wake-ups on a loaded machine make it differ from the recorded 4.9 s.
        marks = [t for t, _ in ros.got['/task/episode']]
        assert len(marks) == 2
        assert s['window']['start_ns'] == pytest.approx(marks[0], abs=0.02e9)
        assert s['window']['end_ns'] == pytest.approx(marks[1], abs=0.02e9)
        assert s['window']['seconds'] == pytest.approx((T - 1) * 0.1, abs=0.25)
        assert 'words' in s, s
        assert len(s['words']) == 5 and len(s['word_probs']) == 5
        assert 0 <= s['confidence'] <= 1 and s['seconds'] > 0
        if shipped or s['state'] == 'done':
            assert s['state'] == 'done', s
            ros.spin_until(lambda: ros.got['/describer/sentence'], 10, 'the sentence')
            assert ros.got['/describer/sentence'][0][1].data == s['sentence']
        else:   # the tiny model decodes words that are no sentence
            assert s['sentence'] is None and 'not a sentence' in s['reason'], s
    finally:
        outs = [stop(p) for p in (describer, player) if p is not None]
        ros.close()
    assert 'Traceback' not in ''.join(outs), outs


@pytest.mark.timeout(150)
def test_demo_runs_the_closed_loop(checkpoint, tmp_path, capsys):
    from fep_language_robot.demo import run_demo
    path, T, _ = checkpoint
    results = run_demo(goals=['put red on green'], checkpoint=path, seed=2, grid='test',
                       iterations=3, samples=2, out=tmp_path, domain=DOMAIN)
    out = capsys.readouterr().out
    assert len(results) == 1, out
    r = results[0]
    assert r.sentence == 'put red on green .' and not r.error, (r, out)
    assert r.planning_s > 0 and r.success in (True, False) and r.reason
    assert r.described is not None
    assert '| put red on green . |' in out and 'task success' in out
    import cv2
    img = cv2.imread(r.png)
    n = len(set(range(0, T, 5)) | {T - 1})     # instants shown
    from fep_language_robot.montage import UPSCALE
    cell = UPSCALE * frame_size(path)           # a frame as drawn
    assert img.shape == (2 * cell + 4, n * cell + (n - 1) * 4, 3)
    # The camera row shows the scene: not black, not one colour, and its first frame is the
    # frame the plan started from (the same resting scene: rendering noise only).
    camera = img[cell + 4:, :cell].astype(float)
    assert camera.mean() > 20 and camera.std() > 10, (camera.mean(), camera.std())
    from fep_language_robot.demo import FRAME0_TOLERANCE
    assert r.frame0_diff is not None and r.frame0_diff < FRAME0_TOLERANCE, r
    assert json.loads((tmp_path / 'results.json').read_text())[0]['png'] == r.png
    # Every node was stopped cleanly.
    for name in ('sim_node', 'planner_node', 'describer_node'):
        log = (tmp_path / 'logs' / f'{name}.log').read_text()
        assert 'Traceback' not in log, log


@pytest.mark.timeout(150)
def test_a_goal_sent_right_after_a_reset_is_planned_from_the_new_scene(checkpoint):
    """Reset the scene, send a goal at once: the plan's frame 0 is the new scene's camera frame.

    A frame of the old layout is still the newest in the planner's buffer when the goal
    arrives (the camera runs at 20 Hz); the planner must wait for one received after the goal.
    """
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import Image
    from std_msgs.msg import String
    from std_srvs.srv import Trigger
    from fep_language_robot.data import image_to_rgb
    path, T, _ = checkpoint
    ros = Listener({'/planner/status': String, '/planner/imagined/image_raw': Image,
                    '/camera/image_raw': Image})
    planner = start_node('fep_language_robot.planner_node', f'checkpoint:={path}',
                         'execute:=false', *FAST)
    sim = start_node('fep_sim_bridge.sim_node', 'seed:=3')
    try:
        pub = ros.node.create_publisher(String, '/goal', 10)
        setter = ros.node.create_client(SetParameters, '/sim_node/set_parameters')
        reset = ros.node.create_client(Trigger, '/sim/reset')
        ros.spin_until(lambda: pub.get_subscription_count() > 0 and reset.service_is_ready()
                       and setter.service_is_ready() and len(ros.got['/camera/image_raw']) > 5,
                       60, 'the planner and the simulator', [planner, sim])
        done = setter.call_async(SetParameters.Request(
            parameters=[Parameter('seed', value=11).to_parameter_msg()]))
        ros.spin_until(done.done, 20, 'the seed parameter', [sim])
        ros.spin(1.0)                  # the planner's buffer fills with frames of seed 3
        size = frame_size(path)       # the camera's frames as the planner sees them
        old = image_to_rgb(ros.got['/camera/image_raw'][-1][1], size).astype(float)
        done = reset.call_async(Trigger.Request())
        ros.spin_until(done.done, 20, 'the reset', [sim])
        pub.publish(String(data='grasp red .'))
        t_goal = ros.now_ns()
        assert done.result().success, done.result().message
        ros.spin_until(lambda: any(s['state'] in ('done', 'error')
                                   for s in ros.statuses('/planner/status')), 60, 'the plan',
                       [planner, sim])
        ros.spin_until(lambda: len(ros.got['/planner/imagined/image_raw']) >= T, 10,
                       'the imagined frames')
        status = ros.statuses('/planner/status')[-1]
        assert status['state'] == 'done', status
        frame0 = image_to_rgb(ros.got['/planner/imagined/image_raw'][0][1]).astype(float)
        new = image_to_rgb([m for t, m in ros.got['/camera/image_raw'] if t > t_goal][-1], size)
        # The arm rests at home, so every frame of a layout is the same (to rendering noise);
        # two layouts differ by their five cubes, a few percent of the pixels.
        d_new = np.abs(frame0 - new.astype(float)).mean()
        d_old = np.abs(frame0 - old).mean()
        d_layouts = np.abs(new.astype(float) - old).mean()
        assert d_layouts > 0.5, d_layouts
        assert d_new < 0.1 * d_layouts and d_old > 0.5 * d_layouts, (d_new, d_old, d_layouts)
    finally:
        outs = [stop(p) for p in (planner, sim)]
        ros.close()
    assert 'Traceback' not in ''.join(outs), outs


# -- the planning action (fep_interfaces/action/PlanSentence on /planner/plan_sentence) ---------

ACTION = '/planner/plan_sentence'


class ActionProbe(Listener):
    """A Listener with an action client of the planner; feedback kept with its arrival time."""

    def __init__(self, topics):
        from fep_interfaces.action import PlanSentence
        from rclpy.action import ActionClient
        from rclpy.qos import QoSProfile
        super().__init__(topics)
        self.client = ActionClient(self.node, PlanSentence, ACTION,
                                   feedback_sub_qos_profile=QoSProfile(depth=100))

    def wait_ready(self, procs):
        self.spin_until(lambda: self.client.server_is_ready()
                        and len(self.got['/joint_states']) > 10, 60,
                        'the planner and the simulator', procs)
        # server_is_ready says the client sees the server; the server's replies need it to have
        # seen the client too (discovery runs both ways): a goal sent at once on a loaded
        # machine got no response within 20 s once in a CI run.
        self.spin(1.0)

    def send(self, sentence, execute=False, procs=()):
        """Send a goal; return (goal handle, feedback list of (monotonic s, Feedback))."""
        import time
        from fep_interfaces.action import PlanSentence
        feedback = []
        future = self.client.send_goal_async(
            PlanSentence.Goal(sentence=sentence, execute=execute),
            feedback_callback=lambda m: feedback.append((time.monotonic(), m.feedback)))
        self.spin_until(future.done, 20, f'the goal response to "{sentence}"', procs)
        return future.result(), feedback

    def result(self, handle, timeout, procs=()):
        """Wait for a goal's result; return (GetResult response, monotonic s of its arrival)."""
        import time
        future = handle.get_result_async()
        self.spin_until(future.done, timeout, 'the result', procs)
        return future.result(), time.monotonic()


def planning(feedback):
    return [f for _, f in feedback if f.phase == 'planning']


def action_nodes(path, *params):
    """Start planner_node (with ``params``) and sim_node; return both processes."""
    planner = start_node('fep_language_robot.planner_node', f'checkpoint:={path}', 'samples:=2',
                         'patience:=0', *params)
    return planner, start_node('fep_sim_bridge.sim_node', 'seed:=3')


@pytest.mark.timeout(150)
def test_action_round_trip_with_feedback_then_a_cancelled_execution(checkpoint):
    """A goal planned with a feedback per iteration and executed; a cancel then stops the arm."""
    from action_msgs.msg import GoalStatus
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String
    from trajectory_msgs.msg import JointTrajectory
    path, T, _ = checkpoint
    ros = ActionProbe({'/planner/status': String, '/planner/joint_trajectory': JointTrajectory,
                       '/arm_controller/joint_trajectory': JointTrajectory,
                       '/joint_states': JointState})
    procs = action_nodes(path, 'iterations:=5')
    try:
        ros.wait_ready(procs)
        handle, feedback = ros.send('put red on green', execute=True, procs=procs)
        assert handle.accepted
        response, _ = ros.result(handle, 60, procs)
        done_ns = ros.now_ns()
        r = response.result
        assert response.status == GoalStatus.STATUS_SUCCEEDED, r
        assert (r.status, r.reason, r.sentence) == ('succeeded', '', 'put red on green .')
        assert r.iterations == 5 and np.isfinite(r.loss) and r.planning_seconds > 0
        # Feedback: queued, observing, one per iteration with its best L^g, executing.
        phases = [f.phase for _, f in feedback]
        assert phases == ['queued', 'observing'] + ['planning'] * 5 + ['executing'], phases
        steps = planning(feedback)
        assert [f.iteration for f in steps] == list(range(1, r.iterations + 1))
        assert all(f.iterations == 5 and f.replans == 0 for f in steps)
        assert steps[-1].best_loss == pytest.approx(r.loss, rel=1e-6)
        assert all(a.best_loss >= b.best_loss for a, b in zip(steps, steps[1:]))
        # The result's trajectory is the plan published and executed; it came once executed.
        assert list(r.trajectory.joint_names) == list(JOINT_NAMES)
        assert len(r.trajectory.points) == T
        ros.spin_until(lambda: ros.got['/planner/joint_trajectory'], 10, 'the trajectory')
        sent = ros.got['/planner/joint_trajectory'][0][1]
        assert sent.header.stamp == r.trajectory.header.stamp
        positions = [list(p.positions) for p in r.trajectory.points]
        assert [list(p.positions) for p in sent.points] == positions
        t0 = r.trajectory.header.stamp.sec * 10**9 + r.trajectory.header.stamp.nanosec
        assert done_ns >= t0 + (T - 1) * 0.1e9
        done = [s for s in ros.statuses('/planner/status') if s['state'] == 'done']
        assert done[0]['goal_id'] == r.goal_id and done[0]['t0_ns'] == t0

        # A second goal, cancelled while the arm executes it: the arm holds where it is.
        handle, feedback = ros.send('grasp blue', execute=True, procs=procs)
        ros.spin_until(lambda: feedback and feedback[-1][1].phase == 'executing', 60,
                       'the execution', procs)
        ros.spin(min(1.0, (T - 1) * 0.1 / 3))
        cancel = handle.cancel_goal_async()
        ros.spin_until(cancel.done, 10, 'the cancel response', procs)
        assert len(cancel.result().goals_canceling) == 1
        response, _ = ros.result(handle, 10, procs)
        r = response.result
        assert response.status == GoalStatus.STATUS_CANCELED, r
        assert r.status == 'canceled' and 'while executing' in r.reason
        assert len(r.trajectory.points) == T
        # The hold is published before the result, but topics are not ordered with each other.
        arm = ros.got['/arm_controller/joint_trajectory']
        ros.spin_until(lambda: len(arm[-1][1].points) == 1, 5, 'the hold', procs)
        hold = arm[-1][1]
        assert len(hold.points) == 1 and list(hold.joint_names) == list(JOINT_NAMES)
        ros.spin(0.5)
        since = ros.now_ns()
        ros.spin(0.6)
        q = np.array([m.position for t, m in ros.got['/joint_states'] if t > since])
        assert len(q) > 5 and np.max(np.abs(q - hold.points[0].positions)[:, :5]) < 0.02, q
        stopped = ros.statuses('/planner/status')[-1]
        assert stopped['state'] == 'canceled' and stopped['stage'] == 'execution'
    finally:
        outs = [stop(p) for p in procs]
        ros.close()
    assert 'Traceback' not in ''.join(outs), outs


@pytest.mark.timeout(60)
def test_action_cancel_stops_planning_within_an_iteration(checkpoint):
    import time
    from action_msgs.msg import GoalStatus
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String
    path, T, _ = checkpoint
    ros = ActionProbe({'/planner/status': String, '/joint_states': JointState})
    procs = action_nodes(path, 'iterations:=500', 'execute:=false')
    try:
        ros.wait_ready(procs)
        handle, feedback = ros.send('move blue left', procs=procs)
        assert handle.accepted
        ros.spin_until(lambda: len(planning(feedback)) >= 2, 40, 'two iterations', procs)
        times = [t for t, f in feedback if f.phase == 'planning']
        iteration_s = times[1] - times[0]
        sent = time.monotonic()
        cancel = handle.cancel_goal_async()
        response, arrived = ros.result(handle, 20, procs)
        r = response.result
        print(f'one iteration {iteration_s:.3f} s; cancel to result {arrived - sent:.3f} s')
        assert response.status == GoalStatus.STATUS_CANCELED, r
        assert r.status == 'canceled' and r.reason == 'canceled by the client while planning'
        assert arrived - sent < 2 * iteration_s + 1.0, (arrived - sent, iteration_s)
        assert r.iterations == len(planning(feedback)) < 500 and len(r.trajectory.points) == 0
        assert cancel.done() and len(cancel.result().goals_canceling) == 1
        ros.spin_until(lambda: ros.statuses('/planner/status')[-1]['state'] == 'canceled', 5,
                       'the canceled status')
        s = ros.statuses('/planner/status')[-1]
        assert s['stage'] == 'planning' and s['goal_id'] == r.goal_id
        assert not any(x['state'] == 'done' for x in ros.statuses('/planner/status'))
    finally:
        outs = [stop(p) for p in procs]
        ros.close()
    assert 'Traceback' not in ''.join(outs), outs


@pytest.mark.timeout(75)
def test_a_new_action_goal_preempts_the_running_one(checkpoint):
    from action_msgs.msg import GoalStatus
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String
    path, T, _ = checkpoint
    ros = ActionProbe({'/planner/status': String, '/joint_states': JointState})
    procs = action_nodes(path, 'iterations:=6', 'execute:=false')
    try:
        ros.wait_ready(procs)
        first, first_fb = ros.send('grasp red', procs=procs)
        ros.spin_until(lambda: planning(first_fb), 40, 'the first goal planning', procs)
        second, second_fb = ros.send('grasp green', procs=procs)
        assert first.accepted and second.accepted
        response, first_end = ros.result(first, 20, procs)
        r1 = response.result
        assert response.status == GoalStatus.STATUS_ABORTED, r1
        assert r1.status == 'preempted' and r1.iterations < 6
        assert f'preempted by goal {r1.goal_id + 1} ("grasp green .") while planning' in r1.reason
        response, _ = ros.result(second, 50, procs)
        r2 = response.result
        assert response.status == GoalStatus.STATUS_SUCCEEDED, r2
        assert r2.status == 'succeeded' and r2.iterations == 6 and len(r2.trajectory.points) == T
        assert r2.goal_id == r1.goal_id + 1 and r2.sentence == 'grasp green .'
        # Planned next, after the first had stopped: its iterations all came after that.
        assert [f.iteration for f in planning(second_fb)] == list(range(1, 7))
        assert min(t for t, f in second_fb if f.phase == 'planning') > first_end - 0.5
        # The status topic is not ordered with the action's result: wait for its 'done'.
        ros.spin_until(lambda: any(s['goal_id'] == r2.goal_id and s['state'] == 'done'
                                   for s in ros.statuses('/planner/status')), 5,
                       'the second goal\'s done status')
        by_id = {}
        for s in ros.statuses('/planner/status'):
            by_id.setdefault(s['goal_id'], []).append(s['state'])
        assert by_id[r1.goal_id][-1] == 'preempted' and by_id[r2.goal_id][-1] == 'done', by_id
    finally:
        outs = [stop(p) for p in procs]
        ros.close()
    assert 'Traceback' not in ''.join(outs), outs


@pytest.mark.timeout(90)
def test_a_bad_action_goal_is_rejected_with_its_reason_and_the_docs_client_is_served(
        checkpoint):
    """A sentence that does not parse is rejected, with its reason on /planner/status.

    Then the client snippet of docs/planning.md plans and executes the next goal on that node.
    """
    import re
    import subprocess
    import sys
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String
    from ros_helpers import ROOT
    path, T, _ = checkpoint
    ros = ActionProbe({'/planner/status': String, '/joint_states': JointState})
    procs = action_nodes(path, 'iterations:=3')
    client = None
    try:
        ros.wait_ready(procs)
        handle, _ = ros.send('grasp pink .', procs=procs)
        assert not handle.accepted
        ros.spin_until(lambda: ros.statuses('/planner/status'), 10, 'the error status', procs)
        err = ros.statuses('/planner/status')[-1]
        assert (err['state'], err['stage'], err['source']) == ('error', 'parse', 'action')
        assert 'unknown colour "pink"' in err['reason'] and err['sentence'] == 'grasp pink .'
        # The node is up and serves the next goal: the documented client, as a user runs it.
        docs = (ROOT / 'docs' / 'planning.md').read_text()
        code = re.search(r'```python\n(# plan_client\.py.*?)```', docs, re.S).group(1)
        env = dict(os.environ, ROS_DOMAIN_ID=str(DOMAIN))
        client = subprocess.Popen([sys.executable, '-c', code], cwd=ROOT, env=env,
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        ros.spin_until(lambda: client.poll() is not None, 60, 'the docs client', procs)
        out = client.stdout.read()
        assert client.returncode == 0, out
        lines = out.strip().splitlines()
        assert [x.split()[0] for x in lines[:-1]] == (['queued', 'observing'] + ['planning'] * 3
                                                      + ['executing']), out
        status_, *rest = lines[-1].split()
        assert status_ == 'succeeded' and rest[-2:] == ['3', str(T)], out
        assert procs[0].poll() is None
    finally:
        if client is not None and client.poll() is None:
            client.kill()
        outs = [stop(p) for p in procs]
        ros.close()
    assert 'Traceback' not in ''.join(outs), outs


@pytest.mark.timeout(150)
def test_planner_replans_during_execution(checkpoint):
    """replan_hz: while the plan executes, remainders planned from the observed past replace it."""
    from sensor_msgs.msg import Image
    from std_msgs.msg import String
    from trajectory_msgs.msg import JointTrajectory
    path, T, _ = checkpoint
    ros = Listener({'/planner/status': String, '/arm_controller/joint_trajectory': JointTrajectory,
                    '/planner/imagined/image_raw': Image})
    planner = start_node('fep_language_robot.planner_node', f'checkpoint:={path}', *FAST,
                         'replan_hz:=2.0', 'replan_iterations:=1')
    sim = start_node('fep_sim_bridge.sim_node', 'seed:=3')
    try:
        pub = ros.node.create_publisher(String, '/goal', 10)
        ros.spin_until(lambda: pub.get_subscription_count() > 0, 60, 'the planner', [planner])
        ros.spin(2.0)                                  # the simulator's first messages
        pub.publish(String(data='grasp red .'))

        def done():
            return [s for s in ros.statuses('/planner/status') if s['state'] == 'done']
        ros.spin_until(done, 60, 'the plan', [planner, sim])
        t0 = done()[0]['t0_ns']
        ros.spin_until(lambda: ros.now_ns() > t0 + int((T - 1) * 0.1e9) + 10**9, 30,
                       'the end of the execution', [planner, sim])
        replans = [s for s in ros.statuses('/planner/status') if s['state'] == 'replanned']
        assert replans, ros.statuses('/planner/status')
        assert [s['replan'] for s in replans] == list(range(1, len(replans) + 1))
        cmds = [m for _, m in ros.got['/arm_controller/joint_trajectory']]
        assert len(cmds) == 1 + len(replans)
        stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in cmds]
        for s, m, stamp in zip(replans, cmds[1:], stamps[1:]):
            # The remainder starts at an instant still ahead of the observed past, on the
            # plan's own timeline, and runs to the plan's end.
            assert s['first'] >= s['observed']
            assert stamp == s['t0_ns'] == t0 + s['first'] * 10**8
            assert len(m.points) == s['points'] == T - s['first']
        assert stamps == sorted(stamps)
        # Its imagined frames follow the plan's: one per point of each remainder.
        n = T + sum(s['points'] for s in replans)
        ros.spin_until(lambda: len(ros.got['/planner/imagined/image_raw']) >= n, 10,
                       'the imagined frames')
    finally:
        outs = [stop(p) for p in (planner, sim)]
        ros.close()
    assert 'Traceback' not in ''.join(outs), outs
