"""Recorded demos replayed through the trajectory follower: ``fep evaluate --replay``.

The ceiling of any model trained on the demos: executing a demo's own recorded joints (resampled
to T frames by the loader's rule) must do its task.  Bags of the old gripper semantics are
refused with a message that says so.
"""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from fep_language_robot.data import DatasetError, load_bags
from fep_language_robot.evaluate import evaluate_replay, markdown
from fep_sim_bridge import bags
from fep_sim_bridge.dataset import generate

ROOT = Path(__file__).resolve().parents[1]
EVERY_VERB = ['grasp purple', 'move red left', 'move green right', 'move blue front',
              'move yellow back', 'put red on blue', 'put yellow on yellow']


@pytest.fixture(scope='module')
def bag(tmp_path_factory):
    out = tmp_path_factory.mktemp('replay') / 'two'
    generate(out, per_cell=1, cells=['grasp red', 'move blue left'], grid='train', seed=3,
             progress=False)
    return out


@pytest.mark.timeout(300)
def test_recorded_demos_of_every_verb_replay_successfully():
    report = evaluate_replay(cells=EVERY_VERB, grid='test', per_cell=1, seed=0)
    failed = [(r['sentence'], r['seed'], r['reason']) for r in report['scenes']
              if not r['success']]
    assert not failed and len(report['scenes']) == len(EVERY_VERB)
    # The replay follows its demo closely (measured about 0.005-0.008 here).
    assert all(r['proprio_error'] < 0.03 for r in report['scenes'])
    table = markdown(report)
    assert '--replay' in table and '| **all demo** | demo | 7 | 1.00 |' in table


@pytest.mark.timeout(300)
def test_bag_demos_replay_and_regenerate_their_scenes(bag):
    report = evaluate_replay(bags=[bag])
    assert [r['success'] for r in report['scenes']] == [True, True]
    # Both sentences were demonstrated in one scene, laid out again from its markers.
    seeds = {r['seed'] for r in report['scenes']}
    assert len(seeds) == 1 and min(seeds) >= 3 and report['grid'] == 'train'


def rewrite_markers(src, dst, edit):
    """Copy a bag, passing every episode marker through ``edit``."""
    with bags.BagWriter(dst) as w:
        for m in bags.read_raw(src):
            data = m.data
            if m.topic == '/task/episode':
                marker = json.loads(bags.deserialize(m.data, m.msgtype).data)
                data = bags.serialize(bags.string_msg(json.dumps(edit(marker))))
            w.write_raw(m.topic, m.t_ns, data, m.msgtype)


@pytest.mark.timeout(120)
def test_old_gripper_semantics_bags_are_refused(bag, tmp_path):
    old = tmp_path / 'old'
    rewrite_markers(bag, old, lambda m: {k: v for k, v in m.items() if k != 'gripper'})
    with pytest.raises(DatasetError, match=r'old gripper semantics \(no "gripper" field.*'
                                           r'refused, not converted'):
        load_bags(old)
    other = tmp_path / 'other'
    rewrite_markers(bag, other, lambda m: dict(m, gripper='measured-finger'))
    with pytest.raises(DatasetError, match='gripper "measured-finger"'):
        load_bags(other)
    # A foreign recording (markers without this simulator's source) is taken as it is.
    foreign = tmp_path / 'foreign'
    rewrite_markers(bag, foreign, lambda m: {k: v for k, v in m.items()
                                             if k not in ('gripper', 'source')})
    assert len(load_bags(foreign)) == 2
    assert len(load_bags(bag)) == 2
    r = subprocess.run([sys.executable, '-m', 'fep_language_robot.cli', 'evaluate', '--replay',
                        '--bags', str(old)], cwd=ROOT, capture_output=True, text=True,
                       timeout=100)
    assert r.returncode == 2 and 'old gripper semantics' in r.stderr
    assert 'regenerate them with fep dataset' in r.stderr


@pytest.mark.timeout(240)
def test_model_evaluated_on_the_scenes_of_bags(bag):
    from fep_language_robot.evaluate import evaluate
    r = evaluate(bags=[bag], iterations=1, samples=1, device='cpu', describe=False)
    data = load_bags(bag)
    assert [(s['sentence'], s['seed']) for s in r['scenes']] == [
        (s, m['seed']) for s, m in zip(data.sentences, data.meta)]
    # The planner saw the recorded first frame: the scene was laid out again bit-identically.
    assert all(s['same_start'] for s in r['scenes'])
    assert r['grid'] == 'train' and all(0 <= s['proprio_error'] < 1 for s in r['scenes'])
