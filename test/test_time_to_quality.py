"""fep bench time-to-quality on a tiny problem: rows per evaluation, minutes apart, resume."""

import json
import time

import pytest

from fep_language_robot.bench_quality import (PLOT, ROWS, format_result, minutes_to,
                                              resumed_minutes, spread, time_to_quality)
from fep_language_robot.checkpoint import LAST, read_checkpoint
from fep_sim_bridge.dataset import generate

TINY = {'T': 10, 'vision_channels': [2, 4, 4], 'proprio_units': [16, 8, 8], 'd_dim': 8,
        'z_dim': 3, 'readout_hidden': 8, 'lang_units': 8, 'pb_dim': 4, 'batch_size': 2,
        'pb_noun_dims': 2}
CELLS = ['grasp red', 'move blue left']
D2 = ['grasp red', 'move red left', 'put red on green', 'grasp green', 'grasp blue',
      'move blue left']       # the training cells of D2 (seed 0); validation 1: move blue left


def test_minutes_to_target_and_spread():
    rows = [{'epoch': 1, 'train_minutes': 5.0, 'U-P': 0.9, 'T': 0.5},
            {'epoch': 2, 'train_minutes': 9.0, 'U-P': 0.75, 'T': 0.9},
            {'epoch': 3, 'train_minutes': 12.5, 'U-P': 0.8, 'T': 0.8}]
    assert minutes_to(rows, 0.8) == 12.5      # both at once, not each on its own
    assert minutes_to(rows, 0.5) == 5.0 and minutes_to(rows, 0.95) is None
    # Each action in proportion to its share (largest remainders), evenly over its sorted cells.
    moves = [f'move {n} {d}' for n in ('red', 'blue') for d in ('left', 'right', 'front', 'back')]
    puts = ['put red on green', 'put blue on green', 'put red on blue', 'put blue on yellow']
    cells = ['grasp red', 'grasp blue'] + moves + puts           # 2 + 8 + 4 of 14
    assert spread(cells, 7) == sorted(['grasp blue', 'move blue back', 'move blue left',
                                       'move red back', 'move red left', 'put blue on green',
                                       'put red on blue'])
    assert spread(cells, 3) == ['grasp blue', 'move blue back', 'put blue on green']
    assert spread(puts + ['grasp red'], 2) == ['grasp red', 'put blue on green']
    assert spread(['move red left', 'grasp red'], 5) == ['grasp red', 'move red left']
    # Resumed at epoch 3 after rows up to epoch 2: epoch 3's training seconds count too.
    metrics = [{'epoch': e, 'seconds': 60.0 * e} for e in (1, 2, 3)]
    assert resumed_minutes(rows[:2], metrics) == pytest.approx(9.0 + 3.0)
    assert resumed_minutes([], metrics) == pytest.approx(6.0)
    assert resumed_minutes(rows[:2], metrics[:2]) == pytest.approx(9.0)


@pytest.mark.timeout(600)
def test_time_to_quality_evaluates_every_checkpoint_and_resumes(tmp_path):
    bag = tmp_path / 'bag'
    generate(bag, per_cell=1, cells=D2, grid='train', seed=0, T=TINY['T'], progress=False)
    out = tmp_path / 'ttq'
    lines = []
    t = time.perf_counter()
    r = time_to_quality(bag, out, overrides=TINY, split='D2', epochs=2, every=1, cells=2,
                        iterations=2, samples=1, validation=1, progress=False,
                        log=lines.append)
    wall = (time.perf_counter() - t) / 60
    rows = r['rows']
    # The validation cell is not trained and is evaluated as an unlearned composition.
    assert r['validation'] == ['move blue left .'] and r['sequences'] == 5
    assert 'move blue left .' not in read_checkpoint(str(out / 'run' / LAST))['sentences']
    assert [x['epoch'] for x in rows] == [1, 2] and r['cells'] == ['grasp blue .',
                                                                   'move red left .']
    assert all(x['cells'] == r['cells'] for x in rows)
    for x in rows:
        assert all(0.0 <= x[tag] <= 1.0 for tag in ('U-P', 'T', 'U-C')) and x['eval_minutes'] > 0
    # Training minutes exclude the evaluations: with them they make up the wall clock.
    assert 0 < rows[0]['train_minutes'] <= rows[1]['train_minutes']
    counted = rows[-1]['train_minutes'] + sum(x['eval_minutes'] for x in rows)
    assert counted <= wall + 0.02 and rows[-1]['train_minutes'] < wall - 0.5 * sum(
        x['eval_minutes'] for x in rows), (rows, wall)
    assert [json.loads(x) for x in (out / ROWS).read_text().splitlines()] == rows
    assert (out / PLOT).stat().st_size > 1000
    assert any('epoch 2:' in x and 'not counted' in x for x in lines)
    assert '| 2 |' in format_result(r) and r['machine']['cpu_capability']
    # Resumed with more epochs: the run continues, the minutes go on from the last row, and
    # with --every 2 epoch 3 is checkpointed (the run's own cadence, 1) but not evaluated;
    # its evaluations keep the cells of its rows whatever --cells says now.
    again = time_to_quality(bag, out, epochs=4, every=2, cells=1, iterations=2, samples=1,
                            progress=False, log=lines.append)
    assert again['cells'] == r['cells'] and again['rows'][2]['cells'] == r['cells']
    assert [x['epoch'] for x in again['rows']] == [1, 2, 4]
    ck = read_checkpoint(str(out / 'run' / LAST))
    assert ck['epoch'] == 4 and ck['config']['checkpoint_every'] == 1
    assert again['validation'] == r['validation'] and 'U-C' in again['rows'][2]
    assert again['rows'][:2] == rows and again['rows'][2]['train_minutes'] > rows[1][
        'train_minutes']
    assert any('resuming at epoch 2' in x for x in lines)
