"""The committed sample dataset ``bags/sample``: 40 successful demos, one per cell, up to date."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fep_language_robot.core.language import ALL_TASKS

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / 'bags' / 'sample'
MAX_MB = 5.0


@pytest.mark.timeout(60)
def test_fep_inspect_lists_40_successful_episodes():
    out = subprocess.run([sys.executable, '-m', 'fep_language_robot.cli', 'inspect', str(SAMPLE),
                          '--json'], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    info = json.loads(out.stdout)
    assert info['complete'] and info['successes'] == 40 and len(info['episodes']) == 40
    assert sorted(e['sentence'] for e in info['episodes']) == sorted(t.sentence
                                                                     for t in ALL_TASKS)
    assert all(e['duration_s'] == 4.9 and e['frames'] == 99 for e in info['episodes'])
    size = sum(f.stat().st_size for f in SAMPLE.iterdir()) / 1e6
    assert size < MAX_MB, f'{SAMPLE} is {size:.1f} MB'


@pytest.mark.timeout(120)
def test_sample_loads_and_matches_the_generator(tmp_path):
    from fep_language_robot.data import load_bags
    from fep_sim_bridge import bags
    from fep_language_robot.core.episode import GRIPPER_SEMANTICS
    from fep_sim_bridge.sim import five_cubes
    data = load_bags(SAMPLE)
    assert data.frames.shape == (40, 50, 3, 64, 64) and data.joints.shape == (40, 50, 6)
    assert {m['grid'] for m in data.meta} == {'train'}
    assert {m['gripper'] for m in data.meta} == {GRIPPER_SEMANTICS}
    # Scenes shared by sentences: 10 scenes of 4 sentences each, the same five cubes.
    by_seed = {}
    for m in data.meta:
        by_seed.setdefault(m['seed'], []).append(m)
    assert sorted(len(v) for v in by_seed.values()) == [4] * 10
    for seed, ms in by_seed.items():
        five = {k: list(v) for k, v in five_cubes(seed, 'train').items()}
        assert all({k: m['cells'][k] for k in five} == five for m in ms)
    # The README's command regenerates it: its first demo (the first scene's first sentence)
    # comes out the same, message for message.  Fails when the simulator changed: regenerate
    # the sample.
    first = data.meta[0]
    fresh = tmp_path / 'fresh'
    proc = subprocess.run([sys.executable, '-m', 'fep_language_robot.cli', 'dataset', '--out',
                           str(fresh), '--per-cell', '1', '--seed', str(first['seed']),
                           '--cells', first['sentence'], '--json'], cwd=ROOT,
                          capture_output=True, text=True, timeout=100)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)['seeds'] == [first['seed']] * 2
    new = list(bags.read_raw(fresh))
    old = []
    for m in bags.read_raw(SAMPLE):
        if m.t_ns > new[-1].t_ns:
            break
        old.append(m)
    assert len(old) == len(new)
    for a, b in zip(old, new):
        assert (a.topic, a.t_ns) == (b.topic, b.t_ns)
        assert a.data == b.data, f'{a.topic} at {a.t_ns} differs: regenerate bags/sample'
    again = load_bags(fresh)
    np.testing.assert_array_equal(again.frames[0].numpy(), data.frames[0].numpy())
