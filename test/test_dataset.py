"""fep dataset: offline bags with the live topics, rates and markers; shared scenes; Ctrl-C;
regeneration."""

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from fep_language_robot.core.joints import JOINT_NAMES
from fep_language_robot.core.episode import parse_marker
from fep_sim_bridge.bags import TOPIC_TYPES, bag_summary, pair_episodes, read_messages
from fep_sim_bridge.dataset import DemoRunner, generate

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope='module')
def bag(tmp_path_factory):
    out = tmp_path_factory.mktemp('ds') / 'three'
    summary = generate(out, per_cell=1, cells=['grasp red', 'put green on green', 'grasp blue'],
                       grid='test', seed=7, progress=False)
    return out, summary


@pytest.mark.timeout(120)
def test_bag_has_the_live_topics_rates_and_markers(bag):
    out, summary = bag
    assert summary['demos'] == 3 and summary['rejected'] == 0 and not summary['interrupted']
    assert summary['scenes'] == 1 and summary['seeds'] == [7, 7]
    info = bag_summary(out)
    assert info['complete']
    assert {t: v['type'] for t, v in info['topics'].items()} == TOPIC_TYPES
    msgs = list(read_messages(out))
    markers = [(t, parse_marker(m.data)) for topic, t, m in msgs if topic == '/task/episode']
    episodes = pair_episodes(markers)
    assert [e.sentence for e in episodes] == ['grasp red .', 'grasp blue .',
                                              'put green on green .']
    for ep in episodes:
        assert ep.success and ep.start['seed'] == 7 and ep.start['grid'] == 'test'
        assert ep.t_end - ep.t_start == 4_900_000_000
        assert set(ep.start['cells']) >= {'red', 'green', 'blue', 'purple', 'yellow'}
        frames = [(t, m) for topic, t, m in msgs
                  if topic == '/camera/image_raw' and ep.t_start <= t <= ep.t_end]
        joints = [(t, m) for topic, t, m in msgs
                  if topic == '/joint_states' and ep.t_start <= t <= ep.t_end]
        assert len(frames) == len(joints) == 99           # 20 Hz for 4.9 s, both ends
        assert np.all(np.diff([t for t, _ in frames]) == 50_000_000)
        img = frames[0][1]
        assert (img.height, img.width, img.encoding) == (64, 64, 'rgb8')
        assert img.header.stamp.sec * 10**9 + img.header.stamp.nanosec == frames[0][0]
        js = joints[0][1]
        assert list(js.name) == list(JOINT_NAMES) and len(js.velocity) == 6
    scenes = [json.loads(m.data) for topic, t, m in msgs if topic == '/sim/scene']
    assert scenes[0]['seed'] == 7 and scenes[0]['task'] == 'grasp red .'
    assert any(len(s['cubes']) == 6 for s in scenes)      # put Y on Y has a second Y cube
    # One scene, three sentences: the same five cubes (put Y on Y adds green2).
    five = [{k: v for k, v in e.start['cells'].items() if k != 'green2'} for e in episodes]
    assert five[0] == five[1] == five[2]
    assert 'green2' in episodes[2].start['cells']


@pytest.mark.timeout(120)
def test_loader_reads_it_and_markers_regenerate_the_demo(bag):
    from fep_language_robot.data import load_bags
    out, _ = bag
    data = load_bags([out])
    assert tuple(data.frames.shape) == (3, 50, 3, 64, 64)
    assert tuple(data.joints.shape) == (3, 50, 6)
    # The same first frame for the two grasps: only the sentence tells them apart.
    assert np.array_equal(data.frames[0, 0].numpy(), data.frames[1, 0].numpy())
    assert not np.array_equal(data.frames[0, 0].numpy(), data.frames[2, 0].numpy())
    msgs = list(read_messages(out, topics=['/joint_states', '/task/episode']))
    start = next(parse_marker(m.data) for topic, t, m in msgs if topic == '/task/episode')
    t0 = next(t for topic, t, m in msgs if topic == '/task/episode')
    recorded = [np.array(m.position) for topic, t, m in msgs
                if topic == '/joint_states' and t0 <= t <= t0 + 4_900_000_000]
    runner = DemoRunner(render=False)
    try:
        again, _, end = runner.run(start['sentence'], start['seed'], start['grid'], 0)
    finally:
        runner.close()
    regenerated = [p[0] for topic, t, kind, p in again if kind == 'joints'][-99:]
    assert end['success'] and np.array_equal(np.array(recorded), np.array(regenerated))


def fep(*args, **kw):
    return subprocess.run([sys.executable, '-m', 'fep_language_robot.cli', *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=120, **kw)


@pytest.mark.timeout(60)
def test_cli_errors_name_the_problem(tmp_path):
    r = fep('dataset', '--out', str(tmp_path / 'x'), '--cells', 'grasp pink')
    assert r.returncode == 2 and 'unknown colour "pink"' in r.stderr
    r = fep('dataset', '--out', str(tmp_path), '--cells', 'grasp red')
    assert r.returncode == 2 and 'exists already' in r.stderr
    assert not (tmp_path / 'x').exists()


@pytest.mark.timeout(120)
def test_ctrl_c_leaves_a_readable_bag(tmp_path):
    out = tmp_path / 'cut'
    proc = subprocess.Popen([sys.executable, '-m', 'fep_language_robot.cli', 'dataset', '--out',
                             str(out), '--per-cell', '20', '--cells', 'grasp red', '--json'],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (out / 'cut.mcap').exists():
            time.sleep(0.1)
        time.sleep(3.0)
        proc.send_signal(signal.SIGINT)
        stdout, _ = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 130
    summary = json.loads(stdout)
    assert summary['interrupted'] and 0 < summary['demos'] < 20
    info = bag_summary(out)
    assert info['complete']
    markers = [(t, parse_marker(m.data)) for _, t, m in read_messages(out, ['/task/episode'])]
    episodes = pair_episodes(markers)
    assert len(episodes) == summary['demos'] and all(e.complete and e.success for e in episodes)


def test_splits_select_sentences_not_scenes(bag):
    """A1 seed 0 holds out "grasp blue": its demo goes, its scene's other sentences stay."""
    from fep_language_robot.data import load_bags
    from fep_language_robot.splits import make_split
    from fep_language_robot.training.checks import select_split
    out, _ = bag
    data = load_bags([out])
    assert 'grasp blue .' in [t.sentence for t in make_split('A1', 0).test]
    train, info = select_split(data, 'A1', 0)
    assert train.sentences == ['grasp red .', 'put green on green .']
    assert {m['seed'] for m in train.meta} == {m['seed'] for m in data.meta} == {7}


@pytest.mark.timeout(120)
def test_share_1_gives_every_scene_one_sentence(tmp_path):
    cells = ['grasp red', 'grasp blue']
    one = generate(tmp_path / 'one', per_cell=2, cells=cells, seed=0, progress=False,
                   render=False, share=1)
    shared = generate(tmp_path / 'shared', per_cell=2, cells=cells, seed=0, progress=False,
                      render=False)
    assert (one['scenes'], one['seeds']) == (4, [0, 3])
    assert (shared['scenes'], shared['seeds'], shared['sentences_per_scene']) == (2, [0, 1], 2.0)
    with pytest.raises(ValueError, match='--share must be at least 1'):
        generate(tmp_path / 'bad', cells=cells, share=0, progress=False)


def test_sigint_is_held_until_a_demo_is_written():
    import os
    from fep_sim_bridge.dataset import sigint_deferred
    done = []
    with pytest.raises(KeyboardInterrupt):
        with sigint_deferred():
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)
            done.append('written')       # still runs: Ctrl-C waits for the block
    assert done == ['written']
