"""A live recording (sim_node + demonstrator_node + recorder_node) against ``fep dataset``.

One live session performs two demos; the recorded bag must list them in ``fep inspect`` and
give the same joint trajectory as the offline generator for the same seed: frame for frame,
the recorded 20 Hz joint states of the episode agree within ``LIVE_TOL`` (radians; metres for
the finger).  Both runs step the same physics from the same scene with the same plan, so the
states agree.  Episodes are cut by header stamps (the markers carry ``stamp_ns``): on this
loaded 2-core machine sim_node can fall behind real time, and then it catches up and sends the
frames late, stamped on time, and the demonstrator ends the episode once the last has come.
"""

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from fep_language_robot.core.episode import parse_marker
from fep_language_robot.core.joints import JOINT_LIMITS, JOINT_NAMES
from fep_language_robot.data import load_bags
from fep_sim_bridge import bags
from ros_helpers import ROOT, Probe, start_node, stop

pytestmark = pytest.mark.ros

LIVE_TOL = 1e-3
# The 20 Hz frames of an episode: (T - 1) / 10 Hz = 4.9 s.
FRAMES = 99
DEMOS = [('grasp red .', 0), ('put blue on yellow .', 0)]


@pytest.fixture(scope='module')
def live_bag(tmp_path_factory):
    """Record DEMOS performed live; return the bag."""
    from std_msgs.msg import String
    path = tmp_path_factory.mktemp('live') / 'live'
    procs = []
    ros = Probe('live_test')
    node = ros.node
    markers = []
    node.create_subscription(String, '/task/episode', lambda m: markers.append(m.data), 10)
    try:
        procs.append(start_node('fep_sim_bridge.sim_node'))
        procs.append(start_node('fep_sim_bridge.demonstrator_node'))
        rec = start_node('fep_sim_bridge.recorder_node', f'bag:={path}')
        procs.append(rec)
        pub = node.create_publisher(String, '/demo/command', 10)
        probe = node.create_publisher(String, '/task/episode', 10)
        assert ros.spin(30, lambda: pub.get_subscription_count() > 0
                        and probe.get_subscription_count() > 1), 'nodes did not come up'
        # The recorder must hear the camera and joints before the first demo starts.
        time.sleep(1.0)
        for sentence, seed in DEMOS:
            pub.publish(String(data=json.dumps({'sentence': sentence, 'seed': seed,
                                                'grid': 'train'})))

        def ended():
            return sum(json.loads(m)['phase'] == 'end' for m in markers) == len(DEMOS)
        assert ros.spin(60, ended), f'demos did not end: {markers}'
        # A loaded machine can leave the recorder a second behind: stop it once the bag on disk
        # holds the last end marker and a joint state stamped at it (or after 20 s).
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline and not recorded(path):
            time.sleep(0.2)
        time.sleep(0.5)
        out = stop(rec)
        assert rec.returncode == 0, out
    finally:
        for p in procs:   # shown with a failing test ("Captured stdout setup")
            print(f'--- {p.args[2]}:\n{stop(p, signal.SIGKILL)}')
        print('--- markers heard:', *markers, sep='\n')
        ros.close()
    return path


@pytest.mark.timeout(120)
def test_demonstrator_and_recorder_make_a_bag_fep_inspect_lists(live_bag):
    out = subprocess.run([sys.executable, '-m', 'fep_language_robot.cli', 'inspect',
                          str(live_bag), '--json'], cwd=ROOT, capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    info = json.loads(out.stdout)
    assert info['complete']
    assert {'/joint_states', '/camera/image_raw', '/task/episode', '/sim/scene'} \
        <= set(info['topics'])
    eps = info['episodes']
    assert [(e['sentence'], e['seed'], e['success']) for e in eps] == \
        [(s, seed, True) for s, seed in DEMOS]
    for e in eps:
        assert e['duration_s'] == pytest.approx(4.92, abs=0.05)
        assert 95 <= e['frames'] <= 101  # 20 Hz over 4.9 s


def recorded(bag):
    """Whether the (unfinished) bag holds every demo's end marker and the frames up to it."""
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')      # an unfinished bag is read up to its last chunk
        ends = [m for _, m in live_markers(bag) if m['phase'] == 'end']
        if len(ends) < len(DEMOS):
            return False
        last = max(int(m['stamp_ns']) for m in ends)
        return any(bags.header_stamp_ns(m.data) >= last
                   for m in bags.read_raw(bag, ['/joint_states']))


def live_markers(bag):
    """The (bag time, marker) pairs of a bag."""
    return [(m.t_ns, parse_marker(bags.deserialize(m.data, m.msgtype).data))
            for m in bags.read_raw(bag, ['/task/episode'])]


def episode_joints(bag, k):
    """The /joint_states positions (JOINT_NAMES order) within episode k, in order.

    Cut as the loader cuts episodes: by header stamps where the markers carry ``stamp_ns``
    (live), else by the bag's times (offline, where they are the stamps).
    """
    markers, log_t, stamp_t, joints = [], [], [], []
    for m in bags.read_raw(bag, ['/task/episode', '/joint_states']):
        msg = bags.deserialize(m.data, m.msgtype)
        if m.topic == '/task/episode':
            marker = parse_marker(msg.data)
            if marker is not None:
                markers.append((m.t_ns, marker))
        else:
            q = dict(zip(msg.name, msg.position))
            log_t.append(m.t_ns)
            stamp_t.append(bags.header_stamp_ns(m.data))
            joints.append([q[n] for n in JOINT_NAMES])
    t = bags.frame_times(log_t, stamp_t, bags.stamped(markers))
    order = np.argsort(t, kind='stable')
    t, joints = t[order], np.array(joints)[order]
    ep = bags.pair_episodes(markers)[k]
    return joints[(t >= ep.t_start) & (t <= ep.t_end)]


@pytest.mark.timeout(120)
def test_live_and_offline_give_the_same_joint_trajectory(live_bag, tmp_path):
    from fep_sim_bridge.dataset import generate
    for k, (sentence, seed) in enumerate(DEMOS):
        off_bag = tmp_path / f'offline{k}'
        summary = generate(off_bag, per_cell=1, cells=[sentence], seed=seed, progress=False)
        assert summary['demos'] == 1 and summary['rejected'] == 0
        live, off = episode_joints(live_bag, k), episode_joints(off_bag, 0)
        assert bags.stamped(live_markers(live_bag)) and not bags.stamped(live_markers(off_bag))
        assert len(off) == FRAMES and abs(len(live) - FRAMES) <= 1, (len(live), len(off))
        # Line the two up (a frame at either end may fall outside the live markers) and compare.
        best = None
        for shift in (-1, 0, 1):
            a = live[max(0, -shift):]
            b = off[max(0, shift):]
            n = min(len(a), len(b))
            err = np.abs(a[:n] - b[:n]).max()
            if best is None or err < best[0]:
                best = (err, shift, n)
        err, shift, n = best
        print(f'{sentence}: live vs offline max error {err:.2e} over {n} frames, shift {shift}')
        assert n >= FRAMES - 2
        assert err < LIVE_TOL, f'{sentence}: live and offline differ by {err} (shift {shift})'
    # The live bag loads like an offline one.
    data = load_bags(live_bag, joint_ranges=JOINT_LIMITS)
    assert data.sentences == [s for s, _ in DEMOS] and data.joints.shape == (2, 50, 6)
