"""The data splits of Experiment I: counts of Table 1, coverage, determinism and the CLI."""

import json
import subprocess
import sys

import pytest

from fep_language_robot.splits import (GROUP_NAMES, GROUPS, make_split, TRAIN_COUNTS,
                                       validation_cells)

TABLE_1 = {'A': (40, (32, 24, 16)), 'B': (30, (24, 18, 12)), 'C': (15, (12, 9, 6)),
           'D': (9, (7, 6, 3))}


@pytest.mark.parametrize('group', GROUP_NAMES)
def test_counts_of_table_1(group):
    total, counts = TABLE_1[group[0]]
    s = make_split(group, 0)
    assert len(s.train) == counts[int(group[1]) - 1]
    assert len(s.train) + len(s.test) == total
    assert not set(s.train) & set(s.test)
    assert TRAIN_COUNTS[group[0]] == counts


@pytest.mark.parametrize('group', GROUP_NAMES)
def test_every_noun_and_verb_is_trained_for_seeds_0_to_99(group):
    nouns, verbs = GROUPS[group[0]]
    for seed in range(100):
        s = make_split(group, seed)
        assert {t.noun for t in s.train} == set(nouns), (group, seed)
        assert {t.verb for t in s.train} == set(verbs), (group, seed)


def test_deterministic_and_seed_dependent():
    assert make_split('A1', 3) == make_split('A1', 3)
    distinct = {tuple(make_split('A1', s).test) for s in range(10)}
    assert len(distinct) == 10
    # Pinned: the hash ordering must give the same split on every machine and Python version.
    assert [t.sentence for t in make_split('D3', 1).train] == [
        'grasp red .', 'put green on green .', 'move blue left .']


def test_validation_cells_leave_every_word_trained_and_spread_over_verbs():
    nouns, verbs = GROUPS['A']
    for seed in range(10):
        s = make_split('A1', seed)
        held = validation_cells(s, 8)
        rest = set(s.train) - set(held)
        assert len(set(held)) == 8 and set(held) <= set(s.train) and len(rest) == 24
        assert {t.noun for t in rest} == set(nouns) and {t.verb for t in rest} == set(verbs)
        assert len({t.verb for t in held}) == 8, (seed, held)    # one per verb when there is room
        assert validation_cells(s, 8) == held and validation_cells(s, 0) == ()
    d2 = make_split('D2', 0)
    assert len(validation_cells(d2, 2)) == 2
    with pytest.raises(ValueError, match=r'D2 \(seed 0\) has room for 2 validation cells, not 3'):
        validation_cells(d2, 3)
    with pytest.raises(ValueError, match='--validation must be a whole number >= 0'):
        validation_cells(d2, -1)


def test_bad_arguments():
    with pytest.raises(ValueError, match='unknown group "E1"'):
        make_split('E1', 0)
    with pytest.raises(ValueError, match='seed'):
        make_split('A1', -1)


def test_cli_json_and_grid():
    out = subprocess.run([sys.executable, '-m', 'fep_language_robot.cli', 'splits', '--group',
                          'A1', '--seed', '0', '--json'],
                         capture_output=True, text=True, check=True)
    data = json.loads(out.stdout)
    assert data['group'] == 'A1' and data['seed'] == 0
    assert len(data['train']) == 32 and len(data['test']) == 8
    assert data == make_split('A1', 0).to_json()
    grid = subprocess.run([sys.executable, '-m', 'fep_language_robot.cli', 'splits', '--group',
                           'B2'], capture_output=True, text=True, check=True).stdout
    assert grid.count('T') - grid.count('T =') >= 18 and 'purple' in grid
    bad = subprocess.run([sys.executable, '-m', 'fep_language_robot.cli', 'splits', '--group',
                          'Q9'], capture_output=True, text=True)
    assert bad.returncode == 2 and 'unknown group "Q9"' in bad.stderr
