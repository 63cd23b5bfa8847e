"""Bags: write/read round trip, crash safety, foreign bags in the loader, ``fep inspect``."""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from fep_language_robot.data import (DatasetError, MIN_SPAN, RANGE_MARGIN, compute_joint_ranges,
                                     load_bags, sample_times)
from fep_language_robot.core.joints import JOINT_NAMES, denormalise
from fep_sim_bridge import bags

ROOT = Path(__file__).resolve().parents[1]
RATE_NS = 50_000_000  # 20 Hz, as the live topics
T0 = 1_700_000_000 * 10**9


def joint_values(t_ns):
    """A smooth, distinct trajectory per joint within its limits, as a function of bag time."""
    s = (t_ns - T0) / 1e9
    centre = [0.3, 0.3, -1.5, 1.5, 0.3]
    return np.array([c + 0.2 * np.sin(s + j) for j, c in enumerate(centre)]
                    + [0.02 + 0.01 * np.cos(s)])


def frame(i, size=64):
    """An image that tells its index: a gradient plus the index."""
    yy, xx = np.mgrid[:size, :size]
    img = np.stack([(xx * 4 + i) % 256, (yy * 4 + 2 * i) % 256, np.full_like(xx, i % 256)], -1)
    return img.astype(np.uint8)


def episode_plan(n_episodes=2, frames=100, gap=10, successes=None):
    """Times (frame index i -> t) and markers of back-to-back episodes at 20 Hz."""
    successes = successes or [True] * n_episodes
    markers, i = [], 0
    for k in range(n_episodes):
        start, end = i, i + frames - 1
        info = {'sentence': 'put red on green .' if k % 2 else 'grasp blue .', 'seed': k,
                'grid': 'train'}
        markers.append((start, dict(info, phase='start')))
        markers.append((end, dict(info, phase='end', success=successes[k])))
        i = end + 1 + gap
    return markers, i


def write_sim_bag(path, n_episodes=2, frames=100, successes=None, stamped=False, late=None):
    """A bag as the live nodes record it.  ``stamped``: markers carry ``stamp_ns``; ``late(i)``:
    how many ns after its stamp frame i was heard (a simulator behind real time)."""
    markers, n = episode_plan(n_episodes, frames, successes=successes)
    names = list(JOINT_NAMES)
    out = [(T0, -2, '/sim/scene', bags.string_msg('{"cubes": []}'))]
    for i in range(n):
        t = T0 + i * RATE_NS
        heard = t + (late(i) if late else 0)
        for mi, m in markers:
            if mi == i:
                m = dict(m, stamp_ns=t) if stamped else m
                # a start marker is heard just before its first frame, an end just after
                out.append((t, -1 if m['phase'] == 'start' else 1, '/task/episode',
                            bags.string_msg(json.dumps(m))))
        js = bags.joint_state_msg(t, names, joint_values(t), np.zeros(6))
        out.append((heard, 0, '/joint_states', js))
        out.append((heard, 0, '/camera/image_raw', bags.image_msg(t, frame(i))))
    with bags.BagWriter(path) as w:
        for t, _, topic, msg in sorted(out, key=lambda x: x[:2]):
            w.write(topic, t, msg)
    return markers


def expected_indices(start, end, T):
    """Frame indices the loader must pick: nearest of T evenly spaced times."""
    t = sample_times(T0 + start * RATE_NS, T0 + end * RATE_NS, T)
    return [int(round((x - T0) / RATE_NS)) for x in t]


@pytest.mark.timeout(60)
def test_round_trip(tmp_path):
    path = tmp_path / 'bag'
    write_sim_bag(path, n_episodes=1, frames=60)
    meta = (path / 'metadata.yaml').read_text()
    assert 'version: 9' in meta and 'storage_identifier: mcap' in meta
    got = list(bags.read_messages(path))
    assert [m[0] for m in got[:4]] == ['/sim/scene', '/task/episode', '/joint_states',
                                       '/camera/image_raw']
    js = [(t, m) for topic, t, m in got if topic == '/joint_states']
    assert len(js) == 70  # 60 in the episode, 10 after it
    t, m = js[7]
    assert t == T0 + 7 * RATE_NS and list(m.name) == list(JOINT_NAMES)
    assert m.header.stamp.sec == t // 10**9 and m.header.stamp.nanosec == t % 10**9
    np.testing.assert_array_equal(m.position, joint_values(t))
    img = [m for topic, _, m in got if topic == '/camera/image_raw'][9]
    assert (img.encoding, img.height, img.width, img.step) == ('rgb8', 64, 64, 192)
    np.testing.assert_array_equal(img.data.reshape(64, 64, 3), frame(9))
    # rosbags reads it back through metadata.yaml; the mcap library sees zstd chunks.
    from mcap.reader import make_reader
    from rosbags.rosbag2 import Reader
    with Reader(path) as r:
        assert r.message_count == len(got)
    with open(path / 'bag.mcap', 'rb') as f:
        summary = make_reader(f).get_summary()
    assert {c.compression for c in summary.chunk_indexes} == {'zstd'}
    assert bags.bag_summary(path)['complete']
    with pytest.raises(bags.BagError, match='exists already'):
        bags.BagWriter(path)


WRITER_CHILD = '''
import sys, numpy as np
from fep_sim_bridge import bags
with bags.BagWriter(sys.argv[1], chunk_bytes=1 << 16) as w:
    i = 0
    while True:
        t = i * 1000
        w.write('/joint_states', t, bags.joint_state_msg(t, ['a'], [float(i)], [0.0]))
        w.write('/camera/image_raw', t, bags.image_msg(t, np.full((64, 64, 3), i % 256,
                                                                 np.uint8)))
        i += 1
        if i % 7 == 0:
            w.flush()
            print(i, flush=True)
'''


@pytest.mark.timeout(60)
def test_killed_writer_leaves_readable_bag(tmp_path):
    path = tmp_path / 'cut'
    proc = subprocess.Popen([sys.executable, '-c', WRITER_CHILD, str(path)], cwd=ROOT,
                            stdout=subprocess.PIPE, text=True)
    try:
        flushed = 0
        while flushed < 300:
            flushed = int(proc.stdout.readline())
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        proc.kill()
    assert not (path / 'metadata.yaml').exists()
    report = {}
    got = list(bags.read_messages(path, ['/joint_states'], report=report))
    assert report['complete'] is False
    # Every flushed message is there, in order, intact: a prefix of what was written.
    assert len(got) >= flushed
    assert [m.position[0] for _, _, m in got] == [float(i) for i in range(len(got))]
    images = [m for _, _, m in bags.read_messages(path, ['/camera/image_raw'])]
    assert len(images) >= flushed and images[-1].data[0] == (len(images) - 1) % 256
    # repair writes a complete bag that rosbags (strict, needs metadata.yaml) reads.
    r = bags.repair(path)
    n, fixed = r['messages'], r['out']
    assert n >= 2 * flushed and r['cut_off'] and fixed == str(tmp_path / 'cut_repaired')
    from rosbags.rosbag2 import Reader
    with Reader(fixed) as r:
        assert r.message_count == n
    assert bags.bag_summary(fixed)['complete'] and not (path / 'metadata.yaml').exists()


def mcap_ros2_bag(path, joint_order, extra_topic=True, image_topic='/camera/image_raw',
                  size=128, drop_joint=None, nan_at=None):
    """A bag as another tool writes it: the mcap library's ROS 2 writer, bgr8 images."""
    from mcap_ros2.writer import Writer
    ts = bags.typestore()
    path.mkdir()
    markers, n = episode_plan(2, 100)
    names = [x for x in joint_order if x != drop_joint]
    with open(path / 'robot_0.mcap', 'wb') as f:
        w = Writer(f)
        sch = {t: w.register_msgdef(t, ts.generate_msgdef(t, ros_version=2)[0])
               for t in ('sensor_msgs/msg/JointState', 'sensor_msgs/msg/Image',
                         'std_msgs/msg/String', 'std_msgs/msg/Float64')}
        for i in range(n):
            t = T0 + i * RATE_NS
            stamp = {'sec': t // 10**9, 'nanosec': t % 10**9}
            for mi, m in markers:
                if mi == i and m['phase'] == 'start':
                    w.write_message('/task/episode', sch['std_msgs/msg/String'],
                                    {'data': json.dumps(m)}, log_time=t)
            q = dict(zip(JOINT_NAMES, joint_values(t)), panda_finger_joint2=0.5)
            if nan_at == i:
                q['panda_joint4'] = float('nan')
            w.write_message('/joint_states', sch['sensor_msgs/msg/JointState'], {
                'header': {'stamp': stamp, 'frame_id': ''}, 'name': names,
                'position': [q[x] for x in names], 'velocity': [0.0] * len(names),
                'effort': []}, log_time=t)
            if extra_topic:
                w.write_message('/robot/temperature', sch['std_msgs/msg/Float64'],
                                {'data': 30.0 + i}, log_time=t)
            rgb = cv2.resize(frame(i), (size, size), interpolation=cv2.INTER_NEAREST)
            w.write_message(image_topic, sch['sensor_msgs/msg/Image'], {
                'header': {'stamp': stamp, 'frame_id': 'cam'}, 'height': size, 'width': size,
                'encoding': 'bgr8', 'is_bigendian': 0, 'step': size * 3,
                'data': rgb[:, :, ::-1].tobytes()}, log_time=t + 1000)
            for mi, m in markers:
                if mi == i and m['phase'] == 'end':
                    w.write_message('/task/episode', sch['std_msgs/msg/String'],
                                    {'data': json.dumps(m)}, log_time=t + 2000)
        w.finish()
    return markers


SHUFFLED = ['panda_finger_joint1', 'panda_joint6', 'panda_finger_joint2', 'panda_joint1',
            'panda_joint7', 'panda_joint4', 'panda_joint2']


@pytest.mark.timeout(60)
def test_loader_reads_foreign_bag(tmp_path):
    path = tmp_path / 'robot'
    markers = mcap_ros2_bag(path, SHUFFLED)
    data = load_bags(path, T=50, image_size=64)
    assert data.frames.shape == (2, 50, 3, 64, 64) and data.joints.shape == (2, 50, 6)
    assert data.sentences == ['grasp blue .', 'put red on green .']
    assert data.meta[1]['seed'] == 1 and data.meta[1]['grid'] == 'train'
    for k in range(2):
        start, end = markers[2 * k][0], markers[2 * k + 1][0]
        idx = expected_indices(start, end, 50)
        want = np.stack([cv2.resize(cv2.resize(frame(i), (128, 128),
                                               interpolation=cv2.INTER_NEAREST),
                                    (64, 64), interpolation=cv2.INTER_AREA) for i in idx])
        np.testing.assert_array_equal(data.frames[k].numpy(), want.transpose(0, 3, 1, 2))
        q = denormalise(data.joints[k].double().numpy(), data.joint_ranges.double().numpy())
        want_q = np.stack([joint_values(T0 + i * RATE_NS) for i in idx])
        np.testing.assert_allclose(q, want_q, atol=1e-6)
    # Joint ranges come from the data with the documented margin.
    raw = np.concatenate([np.stack([joint_values(T0 + i * RATE_NS)
                                    for i in expected_indices(markers[2 * k][0],
                                                              markers[2 * k + 1][0], 50)])
                          for k in range(2)])
    lo, hi = raw.min(0), raw.max(0)
    np.testing.assert_allclose(data.joint_ranges[:, 0].numpy(), lo - RANGE_MARGIN * (hi - lo),
                               rtol=1e-6, atol=1e-6)
    assert float(data.joints.min()) >= 0.0 and float(data.joints.max()) <= 1.0
    # A checkpoint's ranges are used as given.
    ranges = np.array([[-3, 3]] * 5 + [[0, 0.04]], dtype=np.float64)
    again = load_bags(path, joint_ranges=ranges)
    np.testing.assert_allclose(again.joint_ranges.numpy(), ranges)
    np.testing.assert_allclose(denormalise(again.joints.double().numpy(), ranges)[-1], want_q,
                               atol=1e-6)


@pytest.mark.timeout(60)
def test_loader_names_missing_topic_and_joint(tmp_path):
    mcap_ros2_bag(tmp_path / 'a', SHUFFLED, image_topic='/camera/color/image_raw')
    with pytest.raises(DatasetError, match='missing topic.*/camera/image_raw'):
        load_bags(tmp_path / 'a')
    data = load_bags(tmp_path / 'a', image_topic='/camera/color/image_raw', T=20)
    assert data.frames.shape == (2, 20, 3, 64, 64)
    mcap_ros2_bag(tmp_path / 'b', SHUFFLED, drop_joint='panda_joint7')
    with pytest.raises(DatasetError, match='missing joint.*panda_joint7'):
        load_bags(tmp_path / 'b')


@pytest.mark.timeout(60)
def test_loader_errors_and_skips(tmp_path):
    mcap_ros2_bag(tmp_path / 'nan', SHUFFLED, nan_at=5)
    with pytest.raises(DatasetError, match='episode 0.*panda_joint4 is nan at 0.250 s'):
        load_bags(tmp_path / 'nan')
    write_sim_bag(tmp_path / 'sim', n_episodes=3, frames=40, successes=[True, False, True])
    with pytest.raises(DatasetError, match='40 camera frames.*fewer than T=50'):
        load_bags(tmp_path / 'sim')
    data = load_bags(tmp_path / 'sim', T=40)
    assert len(data) == 2 and [m['episode'] for m in data.meta] == [0, 2]
    assert len(load_bags(tmp_path / 'sim', T=40, require_success=False)) == 3
    # A folder of bags loads them all.
    (tmp_path / 'all').mkdir()
    os.rename(tmp_path / 'sim', tmp_path / 'all' / 'sim')
    assert len(load_bags(tmp_path / 'all', T=40)) == 2


def test_joint_ranges_margin_and_min_span():
    q = np.zeros((10, 6))
    q[:, 0] = np.linspace(-1, 1, 10)
    q[:, 5] = 0.0  # the closed gripper, at its lower limit, never moving
    r = compute_joint_ranges(q)
    np.testing.assert_allclose(r[0], [-1 - 2 * RANGE_MARGIN, 1 + 2 * RANGE_MARGIN])
    np.testing.assert_allclose(r[1], [-MIN_SPAN / 2, MIN_SPAN / 2])
    assert r[5, 0] == pytest.approx(0.0) and r[5, 1] - r[5, 0] >= MIN_SPAN / 2
    assert (r[:, 1] > r[:, 0]).all()


@pytest.mark.timeout(60)
def test_fep_inspect(tmp_path):
    path = tmp_path / 'bag'
    write_sim_bag(path, n_episodes=2, frames=50, successes=[True, False])
    out = subprocess.run([sys.executable, '-m', 'fep_language_robot.cli', 'inspect', str(path),
                          '--json'], cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    info = json.loads(out.stdout)
    assert info['complete'] and info['successes'] == 1
    assert [(e['sentence'], e['frames'], e['duration_s'], e['success'], e['seed'])
            for e in info['episodes']] == [('grasp blue .', 50, 2.45, True, 0),
                                           ('put red on green .', 50, 2.45, False, 1)]
    text = subprocess.run([sys.executable, '-m', 'fep_language_robot.cli', 'inspect',
                           str(path)], cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert 'episodes: 2, successful: 1' in text.stdout and 'put red on green .' in text.stdout
    bad = subprocess.run([sys.executable, '-m', 'fep_language_robot.cli', 'inspect',
                          str(tmp_path / 'nothing')], cwd=ROOT, capture_output=True, text=True,
                         timeout=30)
    assert bad.returncode == 2 and 'no bag at' in bad.stderr


@pytest.mark.timeout(60)
def test_stamped_bag_keeps_frames_heard_late_in_their_episode(tmp_path):
    """The last 20 frames of episode 0 heard 0.7 s late, after its end marker: in a bag whose
    markers carry ``stamp_ns`` the loader and ``fep inspect`` cut episodes by header stamps."""
    from fep_sim_bridge.bag_inspect import inspect_bag

    def late(i):
        return 700_000_000 if 80 <= i < 100 else 0
    write_sim_bag(tmp_path / 'on_time', stamped=True)
    write_sim_bag(tmp_path / 'late', stamped=True, late=late)
    write_sim_bag(tmp_path / 'late_unstamped', late=late)
    a, b = load_bags(tmp_path / 'on_time'), load_bags(tmp_path / 'late')
    assert torch.equal(a.frames, b.frames) and torch.equal(a.joints, b.joints)
    assert [e['frames'] for e in inspect_bag(tmp_path / 'late')['episodes']] == [100, 100]
    # Without stamp_ns receive times rule: 14 late frames fall after episode 0's end marker,
    # 4 of them into episode 1 (it starts 0.5 s later).
    assert [e['frames'] for e in inspect_bag(tmp_path / 'late_unstamped')['episodes']] == \
        [86, 104]
    assert bags.header_stamp_ns(next(bags.read_raw(tmp_path / 'late', ['/camera/image_raw'])
                                     ).data) == T0


@pytest.mark.timeout(60)
def test_inspect_and_load_cut_off_bag(tmp_path):
    from fep_sim_bridge.bag_inspect import inspect_bag
    full = tmp_path / 'full'
    write_sim_bag(full, n_episodes=3, frames=60)
    cut = tmp_path / 'cut'
    cut.mkdir()
    data = (full / 'full.mcap').read_bytes()
    (cut / 'cut.mcap').write_bytes(data[:int(len(data) * 0.8)])  # no metadata.yaml, no footer
    info = inspect_bag(cut)
    assert not info['complete']
    eps = info['episodes']
    assert [e['complete'] for e in eps] == [True, True, False]
    assert [e['frames'] for e in eps[:2]] == [60, 60] and 0 < eps[2]['frames'] < 60
    data = load_bags(cut, T=50)  # the unfinished episode is skipped
    assert [m['episode'] for m in data.meta] == [0, 1]


@pytest.mark.timeout(60)
def test_sqlite3_bag_is_read(tmp_path):
    from rosbags.rosbag2 import StoragePlugin, Writer
    path = tmp_path / 'db'
    with Writer(path, version=9, storage_plugin=StoragePlugin.SQLITE3) as w:
        conn = w.add_connection('/task/episode', 'std_msgs/msg/String',
                                typestore=bags.typestore())
        w.write(conn, 5, bags.serialize(bags.string_msg('{"phase": "start"}')))
    assert [(t, m.data) for _, t, m in bags.read_messages(path)] == [(5, '{"phase": "start"}')]
