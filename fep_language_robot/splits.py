"""The data splits of Experiment I (paper Table 1, Figures S3-S5).

A group is a set of noun x verb cells; a split keeps a number of its cells for training and holds
out the rest as unlearned compositions (U-C).  Subsets chosen once for this project (the paper's
figures fix its own; ours are documented here):

- A: 5 nouns x 8 verbs (40 cells)
- B: 5 nouns x 6 verbs: grasp, move left, move right, move front, put on green, put on blue
- C: 5 nouns x 3 verbs: grasp, move left, put on green
- D: 3 nouns (red, green, blue) x 3 verbs: grasp, move left, put on green

A split is a pure function of (group, ratio, seed): cells are ordered by a SHA-256 hash of
``"group:seed:attempt:sentence"`` (stable across machines and Python versions), the first ``n``
form the training set, and an attempt is retried with the next counter until every noun and every
verb of the group has at least one training cell.

Validation cells (``validation_cells``): training cells set aside as unlearned compositions of
their own, to choose recipes on without looking at the split's held-out cells (the test).
"""

import hashlib
from dataclasses import dataclass

from fep_language_robot.core.language import NOUNS, Task, VERBS

GROUPS = {
    'A': (NOUNS, VERBS),
    'B': (NOUNS, ('grasp', 'move left', 'move right', 'move front', 'put on green',
                  'put on blue')),
    'C': (NOUNS, ('grasp', 'move left', 'put on green')),
    'D': (('red', 'green', 'blue'), ('grasp', 'move left', 'put on green')),
}
TRAIN_COUNTS = {'A': (32, 24, 16), 'B': (24, 18, 12), 'C': (12, 9, 6), 'D': (7, 6, 3)}
GROUP_NAMES = tuple(f'{g}{r}' for g in GROUPS for r in (1, 2, 3))


@dataclass(frozen=True)
class Split:
    """Training and held-out cells of one group, ratio and seed."""

    group: str
    seed: int
    nouns: tuple
    verbs: tuple
    train: tuple
    test: tuple

    def to_json(self):
        """Return the split as plain data: group, seed and the sentences of each side."""
        return {'group': self.group, 'seed': self.seed,
                'train': [t.sentence for t in self.train],
                'test': [t.sentence for t in self.test]}

    def grid(self):
        """Return a text grid, nouns down, verbs across, cells marked T (train) or . (test)."""
        train = set(self.train)
        width = max(len(v) for v in self.verbs)
        head = ' ' * 8 + ' '.join(v.rjust(width) for v in self.verbs)
        rows = [head]
        for n in self.nouns:
            marks = ('T' if Task(n, v) in train else '.' for v in self.verbs)
            rows.append(n.ljust(8) + ' '.join(m.rjust(width) for m in marks))
        rows.append(f'T = training cell ({len(self.train)}), . = held out ({len(self.test)})')
        return '\n'.join(rows)


def _rank(group, seed, attempt, task):
    key = f'{group}:{seed}:{attempt}:{task.sentence}'.encode()
    return hashlib.sha256(key).hexdigest()


def make_split(group, seed=0):
    """Return the split of a group such as ``A1`` (letter + ratio index 1-3) for a seed."""
    if not isinstance(group, str) or group.upper() not in GROUP_NAMES:
        raise ValueError(f'unknown group "{group}", expected one of {", ".join(GROUP_NAMES)}')
    group = group.upper()
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f'seed must be a non-negative integer, got {seed!r}')
    letter, ratio = group[0], int(group[1])
    nouns, verbs = GROUPS[letter]
    n_train = TRAIN_COUNTS[letter][ratio - 1]
    cells = [Task(n, v) for n in nouns for v in verbs]
    for attempt in range(10000):
        order = sorted(cells, key=lambda t: _rank(group, seed, attempt, t))
        train = order[:n_train]
        if ({t.noun for t in train} == set(nouns) and {t.verb for t in train} == set(verbs)):
            test = order[n_train:]
            return Split(group, seed, nouns, verbs, tuple(sorted(train, key=cells.index)),
                         tuple(sorted(test, key=cells.index)))
    raise RuntimeError(f'no covering split found for {group} seed {seed}')  # pragma: no cover


def validation_cells(split, n):
    """Return ``n`` training cells of ``split`` to set aside as validation compositions.

    Spread over verbs and nouns (each pick takes the cell whose verb, then noun, has been
    picked least, ties in a hashed order as ``make_split``'s), never leaving a noun or a verb
    without a training cell; a ValueError if ``n`` cannot be met.
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 0:
        raise ValueError(f'--validation must be a whole number >= 0, got {n!r}')
    kept, chosen = list(split.train), []
    while len(chosen) < n:
        def covers(task):
            rest = [t for t in kept if t != task]
            return ({t.noun for t in rest} == set(split.nouns)
                    and {t.verb for t in rest} == set(split.verbs))
        free = [t for t in kept if covers(t)]
        if not free:
            raise ValueError(f'{split.group} (seed {split.seed}) has room for {len(chosen)} '
                             f'validation cells, not {n}')
        task = min(free, key=lambda t: (sum(c.verb == t.verb for c in chosen),
                                        sum(c.noun == t.noun for c in chosen),
                                        _rank(split.group, split.seed, 'validation', t)))
        kept.remove(task)
        chosen.append(task)
    return tuple(sorted(chosen, key=split.train.index))
