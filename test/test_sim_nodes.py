"""sim_node and demonstrator_node as separate processes, over a private ROS domain."""

import json
import math

import numpy as np
import pytest

from fep_language_robot.core.joints import JOINT_NAMES
from ros_helpers import start_node, stop

pytestmark = pytest.mark.ros


def trajectory(names, points, stamp_ns=0):
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint
    msg = JointTrajectory()
    msg.header.stamp.sec, msg.header.stamp.nanosec = stamp_ns // 10**9, stamp_ns % 10**9
    msg.joint_names = list(names)
    for t, q in points:
        pt = JointTrajectoryPoint(positions=[float(x) for x in q])
        pt.time_from_start.sec, pt.time_from_start.nanosec = int(t), int((t % 1) * 1e9)
        msg.points.append(pt)
    return msg


def rate(stamps_ns):
    return (len(stamps_ns) - 1) / ((stamps_ns[-1] - stamps_ns[0]) / 1e9)


@pytest.mark.timeout(90)
def test_sim_node_publishes_at_20_hz_follows_trajectories_and_survives_bad_ones(probe):
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Image, JointState
    from trajectory_msgs.msg import JointTrajectory
    sim = start_node('fep_sim_bridge.sim_node', 'rate:=20.0')
    try:
        probe.listen(JointState, '/joint_states')
        probe.listen(Image, '/camera/image_raw', qos_profile_sensor_data)
        pub = probe.node.create_publisher(JointTrajectory, '/arm_controller/joint_trajectory', 10)
        js, img = probe.got['/joint_states'], probe.got['/camera/image_raw']
        assert probe.spin(30, lambda: len(js) > 5 and len(img) > 5), 'no data from sim_node'
        js.clear()
        img.clear()
        probe.spin(4.0)
        assert rate([t for t, _ in js]) == pytest.approx(20.0, rel=0.1)
        assert rate([t for t, _ in img]) == pytest.approx(20.0, rel=0.1)
        m = img[-1][1]
        assert (m.height, m.width, m.encoding, len(m.data)) == (64, 64, 'rgb8', 64 * 64 * 3)
        assert list(js[-1][1].name) == list(JOINT_NAMES)

        ok = [0.3, 0.0, -2.0, 2.0, 1.2, 0.02]
        bad = [trajectory(['panda_joint1', 'shoulder'], [(1.0, [0.0, 0.0])]),
               trajectory(JOINT_NAMES, [(1.0, [0.0, 0.0, -2.0, 2.0, 0.0, 0.5])]),
               trajectory(JOINT_NAMES, [(1.0, [math.nan, 0.0, -2.0, 2.0, 0.0, 0.02])]),
               trajectory(JOINT_NAMES, [])]
        for msg in bad:
            pub.publish(msg)
        probe.spin(0.5)
        pub.publish(trajectory(JOINT_NAMES, [(0.5, [0.2, -0.1, -2.3, 2.2, 1.0, 0.03]),
                                             (1.5, ok)]))
        probe.spin(3.0)
        final = np.array(js[-1][1].position)
        assert np.max(np.abs(final - ok)) < 0.01, final
        assert sim.poll() is None, 'sim_node died'
        js.clear()
        probe.spin(1.0)
        assert len(js) >= 15, 'sim_node stopped publishing'
    finally:
        out = stop(sim)
    assert out.count('rejected trajectory') == 4, out
    for what in ('unknown joints', 'outside its limits', 'NaN', 'empty trajectory'):
        assert what in out, out


@pytest.mark.timeout(120)
def test_demonstrator_performs_sentences_and_survives_unknown_ones(probe):
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String
    sim = start_node('fep_sim_bridge.sim_node', 'render:=false')
    demo = start_node('fep_sim_bridge.demonstrator_node', 'seed:=4', 'grid:=test')
    try:
        probe.listen(String, '/task/episode')
        probe.listen(JointState, '/joint_states')
        pub = probe.node.create_publisher(String, '/demo/command', 10)
        eps = probe.got['/task/episode']
        assert probe.spin(30, lambda: pub.get_subscription_count() > 0
                          and probe.got['/joint_states']), 'nodes did not come up'
        probe.spin(1.0)         # let discovery finish both ways before the first command
        for text in ('grasp pink', '{"sentence": "move red up"}', 'grasp red'):
            pub.publish(String(data=text))
        probe.spin(40, lambda: any(json.loads(m.data)['phase'] == 'end' for _, m in eps))
        markers = [json.loads(m.data) for _, m in eps]
        assert [m['phase'] for m in markers] == ['error', 'error', 'start', 'end'], markers
        assert 'unknown colour "pink"' in markers[0]['error']
        assert 'unknown direction "up"' in markers[1]['error']
        start, end = markers[2], markers[3]
        assert start['sentence'] == end['sentence'] == 'grasp red .'
        assert (start['seed'], start['grid'], start['source']) == (4, 'test', 'live')
        assert end['success'] is True, end
        t_start, t_end = eps[2][0] / 1e9, eps[3][0] / 1e9
        assert t_end - t_start == pytest.approx(4.9 + 0.02, abs=0.2)
        assert demo.poll() is None and sim.poll() is None
    finally:
        out = stop(demo) + stop(sim)
    assert 'unknown command "grasp pink"' in out, out
