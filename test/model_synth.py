"""Synthetic, learnable demonstrations for the model tests (no simulator needed).

Each sequence shows a coloured square on a grey table moving in a direction set by its sentence,
and joints that ramp from a random start toward a sentence-dependent target, so that both the
visual and the proprioceptive streams depend on the sentence and on the start state.
"""

import torch

from fep_language_robot.data import SequenceData
from fep_language_robot.core.language import encode

SENTENCES = ('grasp red .', 'move green left .', 'put blue on yellow .', 'move yellow back .')
COLOURS = {'red': (220, 40, 40), 'green': (40, 200, 60), 'blue': (40, 60, 220),
           'yellow': (230, 220, 40)}
SQUARE = 10
# Synthetic demos record no scene cells, which the pointers' training term needs.
NO_POINTERS = {'pointers': 0, 'pointer_weight': 0.0, 'pointer_blocks': 'none'}


def make_data(n, T, seed=0, size=64, sentences=SENTENCES):
    """Return a SequenceData of ``n`` sequences of ``T`` frames, sentences taken in turn."""
    g = torch.Generator().manual_seed(seed)
    frames = torch.full((n, T, 3, size, size), 110, dtype=torch.uint8)
    joints = torch.zeros(n, T, 6)
    words, names = [], []
    for i in range(n):
        s = sentences[i % len(sentences)]
        k = sentences.index(s)
        colour = torch.tensor(COLOURS[[w for w in s.split() if w in COLOURS][0]],
                              dtype=torch.uint8)
        start = torch.randint(size // 4, size - size // 4 - SQUARE, (2,), generator=g)
        direction = torch.tensor([[1, 0], [0, 1], [-1, 0], [0, -1]][k])
        q0 = 0.2 + 0.6 * torch.rand(6, generator=g)
        target = torch.linspace(0.1, 0.9, 6).roll(k)
        for t in range(T):
            y, x = (start + direction * (12 * t) // max(T - 1, 1)).tolist()
            frames[i, t, :, y:y + SQUARE, x:x + SQUARE] = colour.view(3, 1, 1)
            a = t / max(T - 1, 1)
            joints[i, t] = (1 - a) * q0 + a * target
        words.append(torch.from_numpy(encode(s)))
        names.append(s)
    return SequenceData(frames, joints, torch.tensor([[-1.0, 1.0]] * 6), torch.stack(words),
                        names, [{'i': i} for i in range(n)])
