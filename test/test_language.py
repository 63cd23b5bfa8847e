"""Parsing, encoding and decoding of the task language."""

import numpy as np
import pytest

from fep_language_robot.core import language as L


def test_grid_has_40_cells_and_20_word_vocabulary():
    assert len(L.ALL_TASKS) == 40
    assert len(L.VOCAB) == L.N_VOCAB == 20
    used = {w for t in L.ALL_TASKS for w in t.words}
    assert len(used) == 14
    assert all(w.startswith('<unused') for w in L.VOCAB if w not in used)


@pytest.mark.parametrize('task', L.ALL_TASKS, ids=str)
def test_round_trip(task):
    idx = L.encode(task.sentence)
    assert idx.shape == (5,) and idx.dtype == np.int64
    assert L.decode(idx) == task
    assert L.decode(L.one_hot(task)) == task
    assert L.parse(task.sentence) == task


def test_padding_with_end_word():
    assert [L.VOCAB[i] for i in L.encode('grasp red')] == ['grasp', 'red', '.', '.', '.']
    assert [L.VOCAB[i] for i in L.encode('move red left')] == ['move', 'red', 'left', '.', '.']
    assert L.one_hot('put red on green').sum(axis=1).tolist() == [1.0] * 5


@pytest.mark.parametrize('text', ['Put RED on  green .', '  put red on green', 'put red on green.',
                                  'put red on green .  ', 'PUT red ON Green.'])
def test_lenient_forms(text):
    assert L.parse(text) == L.Task('red', 'put on green')


@pytest.mark.parametrize('text, fragments', [
    ('put red on orange', ['unknown colour "orange"', 'green, blue, yellow']),
    ('put red on purple', ['a purple cube cannot be the one below', 'green, blue, yellow']),
    ('put red on red .', ['a red cube cannot be the one below', 'needs Y one of green']),
    ('grasp ' + 'x' * 100000, ['unknown colour "xxxxxxxxxx', '... (100000 characters)']),
    ('grasp orange', ['unknown colour "orange"', 'red, green, blue, purple, yellow']),
    ('lift red', ['unknown verb "lift"', 'grasp, move, put']),
    ('move red up', ['unknown direction "up"', 'left, right, front, back']),
    ('move red', ['missing direction', 'left, right, front, back']),
    ('put red', ['missing word', 'on']),
    ('put red on', ['missing colour', 'green, blue, yellow']),
    ('grasp', ['missing colour']),
    ('', ['empty sentence']),
    ('grasp red now', ['unexpected word "now"']),
    ('grasp . red', ['"." may only end']),
])
def test_errors_name_the_problem(text, fragments):
    with pytest.raises(L.SentenceError) as e:
        L.parse(text)
    for f in fragments:
        assert f in str(e.value)
    assert len(str(e.value)) < 200


def test_decode_refuses_non_sentences():
    with pytest.raises(L.SentenceError):
        L.decode([L.WORD_INDEX['.']] * 5)
    with pytest.raises(L.SentenceError, match='reserved'):
        L.decode([0, 19, 13, 13, 13])


def test_put_y_on_y_is_a_cell():
    t = L.parse('put green on green')
    assert t.noun == t.base == 'green' and t in L.ALL_TASKS
