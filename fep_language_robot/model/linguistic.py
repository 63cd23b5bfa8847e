"""The linguistic pathway: one LSTM with a parametric bias PB added to its gates (paper eq. 9).

s_i = LSTM(s_{i-1}, PB) for the ``n_words`` word steps, then a linear layer and a softmax over the
vocabulary (eq. 24).  The LSTM is driven by PB alone (no word input): the sentence is generated
from PB the same way in training, planning and description, so nothing is teacher-forced (a
choice: the paper's eq. 3 lists word inputs but eq. 9 only the previous state and PB).  PB's
contribution to the gates is the same at every word step and is computed once.
"""

import torch
from torch import nn

from fep_language_robot.model.vision import lstm_update


class Linguistic(nn.Module):
    """The language LSTM with parametric bias and its word readout."""

    def __init__(self, cfg):
        super().__init__()
        self.units, self.n_words = cfg.lang_units, cfg.n_words
        self.pb_in = nn.Linear(cfg.pb_dim, 4 * cfg.lang_units)
        self.rec = nn.Linear(cfg.lang_units, 4 * cfg.lang_units, bias=False)
        self.out = nn.Linear(cfg.lang_units, cfg.n_vocab)

    def forward(self, pb):
        """Return word logits (B, n_words, n_vocab) generated from PB (B, pb_dim)."""
        bias = self.pb_in(pb)
        h = c = pb.new_zeros(pb.shape[0], self.units)
        hs = []
        for _ in range(self.n_words):
            h, c = lstm_update(bias + self.rec(h), c)
            hs.append(h)
        return self.out(torch.stack(hs, 1))
