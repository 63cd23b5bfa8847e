"""The task language of the paper: grammar, 20-word one-hot vocabulary, parsing and encoding.

Sentences are ``grasp X .``, ``move X left|right|front|back .`` and ``put X on Y .``; X is one of
five colours (the nouns) and Y one of three.  Each sentence is 5 word steps, padded with ``.``.

The vocabulary has 20 one-hot slots as in the paper.  The grammar uses 14 words; slots 14-19
(``<unused14>`` .. ``<unused19>``) are reserved and never appear in a sentence, so that the
one-hot size matches the paper's model.

``put Y on Y`` (e.g. ``put green on green .``) is a valid cell of the 5x8 grid: scenes for it hold
a second cube of colour Y (the simulator builds it).
"""

from dataclasses import dataclass

import numpy as np

NOUNS = ('red', 'green', 'blue', 'purple', 'yellow')
ACTIONS = ('grasp', 'move', 'put')
BASES = ('green', 'blue', 'yellow')
DIRECTIONS = ('left', 'right', 'front', 'back')
VERBS = (('grasp',) + tuple(f'move {d}' for d in DIRECTIONS)
         + tuple(f'put on {b}' for b in BASES))
T_WORDS = 5
END = '.'
N_VOCAB = 20
_WORDS = ACTIONS + ('on',) + DIRECTIONS + NOUNS + (END,)
VOCAB = _WORDS + tuple(f'<unused{i}>' for i in range(len(_WORDS), N_VOCAB))
WORD_INDEX = {w: i for i, w in enumerate(VOCAB)}


class SentenceError(ValueError):
    """A sentence that is not in the task language; the message names the problem."""


@dataclass(frozen=True, order=True)
class Task:
    """One cell of the noun x verb grid: a noun (colour) and a verb (see ``VERBS``)."""

    noun: str
    verb: str

    def __post_init__(self):
        if self.noun not in NOUNS:
            raise SentenceError(
                f'unknown colour "{self.noun}", expected one of {", ".join(NOUNS)}')
        if self.verb not in VERBS:
            raise SentenceError(f'unknown verb "{self.verb}", expected one of {", ".join(VERBS)}')

    @property
    def action(self):
        """The first word: grasp, move or put."""
        return self.verb.split()[0]

    @property
    def direction(self):
        """For move tasks, left/right/front/back; else None."""
        return self.verb.split()[1] if self.action == 'move' else None

    @property
    def base(self):
        """For put tasks, the colour of the cube below; else None."""
        return self.verb.split()[2] if self.action == 'put' else None

    @property
    def words(self):
        """The sentence as its words, final "." included, without padding."""
        if self.action == 'grasp':
            return ('grasp', self.noun, END)
        if self.action == 'move':
            return ('move', self.noun, self.direction, END)
        return ('put', self.noun, 'on', self.base, END)

    @property
    def sentence(self):
        """The canonical text, e.g. ``put red on green .``."""
        return ' '.join(self.words)

    def __str__(self):
        return self.sentence


ALL_TASKS = tuple(Task(n, v) for n in NOUNS for v in VERBS)


# Words and texts longer than this are cut in error messages (they end up in logs).
SHOW_CHARS = 40


def shown(text, limit=SHOW_CHARS):
    """Return ``text`` cut to ``limit`` characters for a message (with its length if cut)."""
    text = str(text)
    return text if len(text) <= limit else f'{text[:limit]}... ({len(text)} characters)'


def _expect(word, allowed, what):
    if word is None:
        raise SentenceError(f'missing {what}, expected one of {", ".join(allowed)}')
    if word not in allowed:
        raise SentenceError(f'unknown {what} "{shown(word)}", expected one of '
                            f'{", ".join(allowed)}')
    return word


def parse(text):
    """Parse a sentence into a ``Task``.

    Case, extra spaces and a missing or attached final "." are accepted; anything else raises
    ``SentenceError`` naming the offending word or missing part and what is allowed.
    """
    if isinstance(text, Task):
        return text
    if not isinstance(text, str):
        raise SentenceError(f'a sentence must be text, got {type(text).__name__}')
    words = text.lower().replace('.', ' . ').split()
    if words and words[-1] == END:
        words.pop()
    if END in words:
        raise SentenceError(f'"." may only end the sentence: "{shown(text.strip())}"')
    if not words:
        raise SentenceError('empty sentence, expected "grasp X", "move X DIR" or "put X on Y"')
    it = iter(words)

    def nxt():
        return next(it, None)
    action = _expect(nxt(), ACTIONS, 'verb')
    noun = _expect(nxt(), NOUNS, 'colour')
    if action == 'grasp':
        verb = 'grasp'
    elif action == 'move':
        verb = 'move ' + _expect(nxt(), DIRECTIONS, 'direction')
    else:
        _expect(nxt(), ('on',), 'word')
        base = nxt()
        if base in NOUNS and base not in BASES:
            raise SentenceError(f'a {base} cube cannot be the one below: "put X on Y" needs Y '
                                f'one of {", ".join(BASES)}')
        verb = 'put on ' + _expect(base, BASES, 'colour')
    extra = nxt()
    if extra is not None:
        done = ' '.join(Task(noun, verb).words[:-1])
        raise SentenceError(f'unexpected word "{shown(extra)}" after "{done}", '
                            'expected the end of the sentence')
    return Task(noun, verb)


def encode(task):
    """Word indices of a sentence, padded with "." to ``T_WORDS`` steps (int64 array)."""
    words = parse(task).words
    words = words + (END,) * (T_WORDS - len(words))
    return np.array([WORD_INDEX[w] for w in words], dtype=np.int64)


def one_hot(task):
    """Return the sentence as a (T_WORDS, N_VOCAB) float32 one-hot matrix."""
    out = np.zeros((T_WORDS, N_VOCAB), dtype=np.float32)
    out[np.arange(T_WORDS), encode(task)] = 1.0
    return out


def decode(indices):
    """Turn word indices (or a (T_WORDS, N_VOCAB) score matrix) back into a ``Task``.

    Raises ``SentenceError`` if the words are not a sentence of the language.
    """
    arr = np.asarray(indices)
    if arr.ndim == 2:
        arr = arr.argmax(axis=-1)
    words = [VOCAB[int(i)] for i in arr]
    bad = [w for w in words if w.startswith('<unused')]
    if bad:
        raise SentenceError(f'decoded a reserved vocabulary slot {bad[0]}')
    while len(words) > 1 and words[-1] == END and words[-2] == END:
        words.pop()
    return parse(' '.join(words))
