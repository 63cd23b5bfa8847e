"""recorder_node and player_node as separate processes, talking over a private ROS domain."""

import json
import signal
import time

import numpy as np
import pytest

from fep_language_robot.core.joints import JOINT_NAMES
from fep_sim_bridge import bags
from ros_helpers import start_node, stop


def frame(i):
    img = np.zeros((64, 64, 3), np.uint8)
    img[:, :, 0], img[i % 64, :, 1] = i, 255
    return img


@pytest.mark.timeout(60)
def test_recorder_records_and_survives_sigkill(probe, tmp_path):
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Image, JointState
    from std_msgs.msg import String
    path = tmp_path / 'live'
    rec = start_node('fep_sim_bridge.recorder_node', f'bag:={path}', 'flush_s:=0.2')
    try:
        pub_js = probe.node.create_publisher(JointState, '/joint_states', 10)
        pub_img = probe.node.create_publisher(Image, '/camera/image_raw',
                                              qos_profile_sensor_data)
        pub_ep = probe.node.create_publisher(String, '/task/episode', 10)
        probe.spin_until(lambda: all(p.get_subscription_count()
                                     for p in (pub_js, pub_img, pub_ep)),
                         20, 'the recorder to subscribe')
        marker = {'sentence': 'grasp red .', 'seed': 3}
        pub_ep.publish(String(data=json.dumps(dict(marker, phase='start'))))
        sent = []
        for i in range(40):
            js = JointState(name=list(JOINT_NAMES), position=[i * 0.01] * 6, velocity=[0.0] * 6)
            js.header.stamp.sec, js.header.stamp.nanosec = 1000 + i, 7
            sent.append(probe.now_ns())
            pub_js.publish(js)
            img = Image(height=64, width=64, encoding='rgb8', step=192,
                        data=frame(i).tobytes())
            img.header.stamp.sec = 1000 + i
            pub_img.publish(img)
            time.sleep(0.05)
        pub_ep.publish(String(data=json.dumps(dict(marker, phase='end', success=True))))
        # Wait (a loaded machine may delay the recorder) until a flush has put the end marker on
        # disk, then kill the recorder: everything flushed must survive SIGKILL.

        def on_disk():
            topics = [topic for topic, _, _ in bags.read_messages(
                path, topics=['/joint_states', '/task/episode'])]
            return topics.count('/joint_states') == 40 and topics.count('/task/episode') == 2

        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline and not on_disk():
            time.sleep(0.2)
        out = stop(rec, signal.SIGKILL)
    finally:
        stop(rec, signal.SIGKILL)
    assert rec.returncode == -signal.SIGKILL, out
    assert not (path / 'metadata.yaml').exists()
    got = {}
    for topic, t, msg in bags.read_messages(path):
        got.setdefault(topic, []).append((t, msg))
    js = got['/joint_states']
    assert [m.header.stamp.sec for _, m in js] == list(range(1000, 1040))
    assert [m.position[0] for _, m in js] == pytest.approx([i * 0.01 for i in range(40)])
    assert list(js[0][1].name) == list(JOINT_NAMES)
    images = got['/camera/image_raw']
    assert len(images) >= 36  # best effort; nothing is lost on loopback in practice
    for _, m in images:
        i = m.header.stamp.sec - 1000
        np.testing.assert_array_equal(m.data.reshape(64, 64, 3), frame(i))
    phases = [json.loads(m.data)['phase'] for _, m in got['/task/episode']]
    assert phases == ['start', 'end']
    # Receive times (not the header stamps, 1000 + i s): after each publish, monotonic.  How
    # long after depends on the load (a stalled recorder or disk once made it 2.4 s).
    t = np.array([t for t, _ in js])
    lag = (t - np.array(sent)) / 1e9
    assert np.all(np.diff(t) > 0) and np.all(lag > 0) and np.all(lag < 10), lag


def write_bag(path, n=40):
    t0 = 1_700_000_000 * 10**9
    with bags.BagWriter(path) as w:
        w.write('/sim/scene', t0, bags.string_msg('{"cubes": []}'))
        w.write('/task/episode', t0, bags.string_msg(json.dumps(
            {'phase': 'start', 'sentence': 'grasp red .', 'seed': 1})))
        for i in range(n):
            t = t0 + i * 50_000_000
            js = bags.joint_state_msg(t, JOINT_NAMES, [i / n] * 6, [0.0] * 6)
            w.write('/joint_states', t, js)
            w.write('/camera/image_raw', t, bags.image_msg(t, frame(i)))
        w.write('/task/episode', t, bags.string_msg(json.dumps(
            {'phase': 'end', 'sentence': 'grasp red .', 'seed': 1, 'success': True})))


@pytest.mark.timeout(60)
def test_player_replays_into_recorder(tmp_path):
    src, dst = tmp_path / 'src', tmp_path / 'dst'
    write_bag(src)
    rec = start_node('fep_sim_bridge.recorder_node', f'bag:={dst}')
    player = None
    try:
        # No start delay needed: the player waits until the recorder has subscribed.
        player = start_node('fep_sim_bridge.player_node', f'bag:={src}', 'rate:=2.0',
                            'delay_s:=0.0')
        player.wait(30)  # the player ends by itself once the bag is played
        played = player.stdout.read()
        assert player.returncode == 0, played
        assert 'at 2.0x' in played, played
        time.sleep(0.5)
        out = stop(rec)
    finally:
        stop(rec, signal.SIGKILL)
        if player is not None:
            stop(player, signal.SIGKILL)
    assert rec.returncode == 0, out
    assert (dst / 'metadata.yaml').exists()  # closed properly on Ctrl-C
    original, replayed = {}, {}
    for d, store in ((src, original), (dst, replayed)):
        for m in bags.read_raw(d):
            # Canonical CDR (DDS may pad the end of a message to 4 bytes).
            data = bags.serialize(bags.deserialize(m.data, m.msgtype), m.msgtype)
            store.setdefault(m.topic, []).append((m.t_ns, data))
    assert set(replayed) == set(original)
    for topic in original:
        # The same messages, recorded header stamps included, in the same order.
        assert [d for _, d in replayed[topic]] == [d for _, d in original[topic]], topic
    t = np.array([t for t, _ in replayed['/joint_states']])
    span = (original['/joint_states'][-1][0] - original['/joint_states'][0][0]) / 1e9
    # Twice as fast: never ahead of the schedule (the pacing itself is tested without ROS, in
    # test_playback_timing_without_ros; on a loaded machine the player can fall behind by a
    # second, so the upper bound only rules out a gross error).
    assert 0.8 * span / 2.0 < (t[-1] - t[0]) / 1e9 < 2.0 * span
    # The recorder stored the QoS the player offered: the recorded ones again.
    from rosbags.interfaces import QosDurability, QosReliability
    qos = bags.offered_qos(dst)
    assert [q.durability for q in qos['/sim/scene']] == [QosDurability.TRANSIENT_LOCAL]
    assert [q.durability for q in qos['/joint_states']] == [QosDurability.VOLATILE]
    assert all(q.reliability == QosReliability.RELIABLE for qs in qos.values() for q in qs)


@pytest.mark.timeout(60)
def test_player_offers_recorded_qos_and_loses_nothing_at_rate_4(probe, tmp_path):
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String
    src = tmp_path / 'src'
    write_bag(src)
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)   # as demonstrator_node
    probe.listen(String, '/sim/scene', latched)
    # Depth for all 40: a probe that spins late on a loaded machine must not drop what the
    # player delivered (that would be the probe's loss, not the player's).
    probe.listen(JointState, '/joint_states', 100)
    player = start_node('fep_sim_bridge.player_node', f'bag:={src}', 'rate:=4.0',
                        'delay_s:=0.0', "topics:=['/sim/scene', '/joint_states']")
    try:
        got = probe.got
        # The player ends once its subscribers acknowledged everything, which can be before
        # this probe's executor has taken it all: its exit is not a failure here (checked after).
        probe.spin_until(lambda: len(got['/joint_states']) == 40 and got['/sim/scene'], 30,
                         'every replayed message')
        assert got['/sim/scene'][0][1].data == '{"cubes": []}'
        assert [m.position[0] for _, m in got['/joint_states']] == [i / 40 for i in range(40)]
        player.wait(10)
    finally:
        out = stop(player)
    assert player.returncode == 0, out


def test_playback_timing_without_ros(tmp_path):
    from fep_sim_bridge.player_node import Playback
    write_bag(tmp_path / 'b', n=10)
    now = [0.0]
    sent = []

    class FakeEvent:
        def is_set(self):
            return False

        def wait(self, s):
            now[0] += s
            return False

    pb = Playback(tmp_path / 'b', lambda topic, data, t: sent.append((topic, now[0], t)),
                  rate=4.0, clock=lambda: now[0])
    pb.stopped = FakeEvent()
    assert pb.play() == 23
    t0 = sent[0][2]
    for topic, wall, t in sent:
        assert wall == pytest.approx((t - t0) / 1e9 / 4.0)
    with pytest.raises(ValueError, match='rate must be > 0'):
        Playback(tmp_path / 'b', print, rate=0)


@pytest.mark.timeout(150)
def test_repeated_signals_during_close_leave_a_complete_bag(probe, tmp_path):
    from sensor_msgs.msg import JointState
    path = tmp_path / 'twice'
    rec = start_node('fep_sim_bridge.recorder_node', f'bag:={path}', "topics:=['/joint_states']")
    try:
        pub = probe.node.create_publisher(JointState, '/joint_states', 100)
        probe.spin_until(lambda: pub.get_subscription_count(), 60, 'the recorder to subscribe',
                         [rec])
        for i in range(100):
            pub.publish(JointState(name=list(JOINT_NAMES), position=[i * 0.01] * 6))
            probe.spin(0.01)
        probe.spin(1.0)
        # Ctrl-C, then more of them while the recorder closes the bag (as timeout -s INT does).
        end = time.monotonic() + 20.0
        while rec.poll() is None and time.monotonic() < end:
            rec.send_signal(signal.SIGINT)
            time.sleep(0.0005)
        rec.wait(30)
        out = rec.stdout.read()
    finally:
        stop(rec, signal.SIGKILL)
    assert rec.returncode == 0 and 'Traceback' not in out, out
    assert bags.bag_summary(path)['complete'] and (path / 'metadata.yaml').exists()
    js = [m.position[0] for _, _, m in bags.read_messages(path)]
    assert len(js) > 10 and np.all(np.diff(js) > 0)  # a loaded machine may drop some on the wire
    from rosbags.rosbag2 import Reader
    with Reader(path) as r:                           # rosbags: strict, needs the summary
        assert r.message_count == len(js)


@pytest.mark.timeout(60)
def test_recorder_writes_what_is_still_queued_at_shutdown(tmp_path):
    # A recorder behind on a loaded machine has messages queued that its executor has not run
    # when Ctrl-C stops it; closing takes them from the queues, so the bag loses nothing.
    import rclpy
    from rclpy.duration import Duration
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import String
    from fep_sim_bridge.recorder_node import RecorderNode
    from ros_helpers import DOMAIN
    ctx = rclpy.Context()
    rclpy.init(args=['--ros-args', '-p', f'bag:={tmp_path / "bag"}', '-p',
                     "topics:=['/task/episode']"], context=ctx, domain_id=DOMAIN)
    try:
        rec = RecorderNode(context=ctx)
        sender = rclpy.create_node('sender', context=ctx)
        pub = sender.create_publisher(String, '/task/episode', 100)
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(rec)
        deadline = time.monotonic() + 20
        while not rec.subs or pub.get_subscription_count() == 0:   # discovered
            assert time.monotonic() < deadline, 'the recorder did not subscribe'
            ex.spin_once(timeout_sec=0.05)
        for i in range(30):
            pub.publish(String(data=str(i)))
        assert pub.wait_for_all_acked(Duration(seconds=10))   # delivered, not yet handed over
        rec.close()
        sender.destroy_node()
        rec.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
    got = [m.data for _, _, m in bags.read_messages(tmp_path / 'bag')]
    assert got == [str(i) for i in range(30)]
