"""Node parameters over ROS: refusals at start-up (one line, exit 1) and at run time (a reason)."""

import os
import subprocess
import sys

import pytest
import yaml

from ros_helpers import DOMAIN, ROOT, stop

pytestmark = pytest.mark.ros


def run_node(module, *ros_args, timeout=60):
    env = dict(os.environ, ROS_DOMAIN_ID=str(DOMAIN))
    return subprocess.run([sys.executable, '-m', module, '--ros-args', *ros_args], cwd=ROOT,
                          env=env, capture_output=True, text=True, timeout=timeout)


@pytest.mark.timeout(120)
def test_bad_start_up_parameters_give_one_line_and_exit_1():
    cases = [('fep_sim_bridge.sim_node', 'rate:=0.0', 'parameter rate: must be in [0.1'),
             ('fep_sim_bridge.sim_node', 'grid:=moon', 'parameter grid: must be one of train'),
             ('fep_sim_bridge.sim_node', 'seed:=-3', 'parameter seed: must be in [0, '),
             ('fep_language_robot.planner_node', 'iterations:=-5', 'parameter iterations: '),
             ('fep_language_robot.planner_node', 'itrations:=10',
              'unknown parameter itrations (did you mean iterations?)'),
             ('fep_sim_bridge.player_node', 'rate:=2', 'parameter rate: must be a floating')]
    for module, param, message in cases:
        r = run_node(module, '-p', param)
        name = module.rsplit('.', 1)[1]
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 1, (param, r.stdout, r.stderr)
        assert lines == [lines[0]] and lines[0].startswith(f'{name}: error: ') \
            and message in lines[0], (param, r.stderr)


@pytest.mark.timeout(90)
def test_run_time_changes_are_refused_with_a_reason_and_yaml_survives_renames(probe, tmp_path):
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import GetParameters, SetParameters
    data = yaml.safe_load((ROOT / 'params' / 'sim_node.yaml').read_text())
    data['/**']['ros__parameters'].update(seed=5, render=False)
    (tmp_path / 'sim.yaml').write_text(yaml.safe_dump(data))
    env = dict(os.environ, ROS_DOMAIN_ID=str(DOMAIN))
    sim = subprocess.Popen([sys.executable, '-m', 'fep_sim_bridge.sim_node', '--ros-args', '-r',
                            '__node:=sim2', '--params-file', str(tmp_path / 'sim.yaml')],
                           cwd=ROOT, env=env, stdout=subprocess.PIPE,
                           stderr=subprocess.STDOUT, text=True)
    try:
        node = probe.node
        setter = node.create_client(SetParameters, '/sim2/set_parameters')
        getter = node.create_client(GetParameters, '/sim2/get_parameters')
        probe.spin_until(lambda: setter.service_is_ready() and getter.service_is_ready(), 40,
                         'the renamed sim_node', [sim])

        def call(client, request):
            # A service reports ready before its reply can reach a new client (seen once under
            # load: no reply in 10 s); these requests can be sent again, so send up to 3 times.
            for attempt in range(3):
                future = client.call_async(request)
                if probe.spin(5, future.done) or attempt == 2:
                    break
                client.remove_pending_request(future)
            probe.spin_until(future.done, 10, 'a parameter service reply', [sim])
            return future.result()

        got = call(getter, GetParameters.Request(names=['seed', 'render'])).values
        assert (got[0].integer_value, got[1].bool_value) == (5, False)  # the /** file applied

        def value(v):
            if isinstance(v, float):
                return ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=v)
            if isinstance(v, int):
                return ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=v)
            return ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=v)

        def set_one(name, v):
            req = SetParameters.Request(parameters=[Parameter(name=name, value=value(v))])
            return call(setter, req).results[0]
        for name, v, reason in (('rate', 5.0, 'read-only'), ('grid', 'moon', 'one of train'),
                                ('seed', -3, 'out of range'),
                                ('task', 'put red on red .', 'cannot be the one below')):
            r = set_one(name, v)
            assert not r.successful and reason in r.reason, (name, r.reason)
        assert set_one('seed', 7).successful and set_one('grid', 'test').successful
        got = call(getter, GetParameters.Request(names=['seed', 'grid', 'rate'])).values
        assert (got[0].integer_value, got[1].string_value, got[2].double_value) == \
            (7, 'test', 20.0)
        assert sim.poll() is None
    finally:
        stop(sim)


@pytest.mark.timeout(90)
def test_readme_sender_reaches_a_late_subscriber(probe):
    import re
    import time
    from std_msgs.msg import String
    text = (ROOT / 'README.md').read_text()
    code = re.search(r"python - <<'PY'[^\n]*\n(.*?)\nPY\n", text, re.S).group(1)
    env = dict(os.environ, ROS_DOMAIN_ID=str(DOMAIN))
    sender = subprocess.Popen([sys.executable, '-c', code], cwd=ROOT, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        time.sleep(2.5)             # the demonstrator comes up late (a loaded machine)
        probe.listen(String, '/demo/command')
        probe.spin_until(lambda: len(probe.got['/demo/command']) == 2, 30, 'both commands')
        sender.wait(30)
    finally:
        out = stop(sender)
    assert sender.returncode == 0, out
    assert [m.data for _, m in probe.got['/demo/command']] == ['put red on green', 'grasp blue']


def test_observations_are_timed_by_arrival_not_by_a_late_callback(probe):
    """A busy executor runs callbacks late; the buffer keeps the middleware's arrival times."""
    import time
    from rclpy.parameter import Parameter
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Image, JointState
    from fep_language_robot.core.joints import JOINT_NAMES
    from fep_language_robot.core.node_main import receive_ns
    from fep_language_robot.observations import ObservationBuffer, subscribe_observations
    buf = ObservationBuffer(10)
    subscribe_observations(probe.node, buf, '/recv/image', '/recv/joints')
    img = probe.node.create_publisher(Image, '/recv/image', qos_profile_sensor_data)
    js = probe.node.create_publisher(JointState, '/recv/joints', qos_profile_sensor_data)
    probe.spin_until(lambda: img.get_subscription_count() and js.get_subscription_count(), 10,
                     'the subscriptions')
    sent = probe.now_ns()
    img.publish(Image(height=2, width=2, encoding='rgb8', step=6, data=bytes(12)))
    js.publish(JointState(name=list(JOINT_NAMES), position=[0.0] * len(JOINT_NAMES)))
    time.sleep(0.5)                                      # the executor is busy elsewhere
    probe.spin_until(lambda: buf.frames and buf.joints, 10, 'the messages')
    spun = probe.now_ns()
    for t, _ in (buf.frames[-1], buf.joints[-1]):
        assert sent <= t < sent + 200_000_000 < spun, (sent, t, spun)
    # Without a middleware stamp, or under sim time, the node's clock at the callback.
    assert spun <= receive_ns(probe.node, {'received_timestamp': 0}) <= probe.now_ns()
    assert receive_ns(probe.node, {'received_timestamp': 123}) == 123
    probe.node.set_parameters([Parameter('use_sim_time', value=True)])
    assert receive_ns(probe.node, {'received_timestamp': 123}) == 0    # no /clock yet


@pytest.mark.timeout(240)
def test_readme_quick_start_plans_executes_and_describes(tmp_path):
    """The README's quick start, as a newcomer runs it: the three nodes with their YAML files,
    then its goal script: statuses printed, imagined.png written, the describer's answer."""
    import re
    from ros_helpers import start_node
    text = (ROOT / 'README.md').read_text()
    code = re.search(r"python - <<'GOAL'[^\n]*\n(.*?)\nGOAL\n", text, re.S).group(1)
    # The nodes' defaults are their YAML files' (test_node_logic checks it); fewer iterations.
    nodes = [start_node(m, *p) for m, p in (
        ('fep_sim_bridge.sim_node', []),
        ('fep_language_robot.planner_node', ['iterations:=5', 'samples:=2']),
        ('fep_language_robot.describer_node', []))]
    env = dict(os.environ, ROS_DOMAIN_ID=str(DOMAIN))
    try:
        proc = subprocess.run([sys.executable, '-c', code], cwd=tmp_path, env=env,
                              capture_output=True, text=True, timeout=200)
    finally:
        outs = [stop(n) for n in nodes]
    assert proc.returncode == 0, proc.stdout + proc.stderr + ''.join(outs)
    assert '"state": "done"' in proc.stdout and 'describer:' in proc.stdout, proc.stdout
    import cv2
    img = cv2.imread(str(tmp_path / 'imagined.png'))
    from fep_language_robot.checkpoint import read_checkpoint
    from fep_language_robot.inference import default_checkpoint
    size = read_checkpoint(default_checkpoint())['config']['image_size']   # the model's frames
    assert img is not None and img.shape[0] == size and img.shape[1] >= size * 7, proc.stdout
