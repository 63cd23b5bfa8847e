"""The per-sequence table of training (A and PB of every sequence) and its row-wise Adam.

Only the rows of the sequences in a batch move, so momentum never drifts the others (torch
Adam over the whole table would).
"""

import torch

from fep_language_robot.core.language import NOUNS, VERBS, parse
from fep_language_robot.model.compose import design
from fep_language_robot.training.seeds import MIX


def init_table(cfg, n, seed, groups=None):
    """Return the initial per-sequence table {a_mu, a_sigma, pb} for ``n`` sequences.

    ``groups`` (n,): the sentence index of each sequence; with ``cfg.pb_per_sentence`` the
    sequences of a sentence start with the same PB row (and stay tied, see ``tie_pb_grads``).
    """
    g = torch.Generator().manual_seed(seed * MIX + 1)
    pb = cfg.pb_init_std * torch.randn(n, cfg.pb_dim, generator=g)
    if cfg.pb_per_sentence and groups is not None:
        groups = groups.cpu()
        pb = pb[first_of_group(groups)[groups]]
    return {'a_mu': torch.zeros(n, cfg.steps, cfg.z_dim),
            'a_sigma': torch.full((n, cfg.steps, cfg.z_dim), float(cfg.a_sigma_init)),
            'pb': pb}


def additive_basis(sentences, device='cpu', noun_dims=0):
    """Return the projection of ``cfg.pb_additive``: a list of (dims, X, X+) blocks of the PB.

    ``X @ (X+ @ pb[:, dims])`` is the least-squares fit of the word-wise structure to those
    dims of the table's PBs (``model/compose.py``): the nearest PBs that have it.  With
    ``noun_dims`` 0 one block, PB = V[verb] + N[noun] on every dim; with ``noun_dims`` k
    (``cfg.pb_noun_dims``) two, PB = [V[verb], N[noun]]: the verb on all dims but the last k,
    the noun alone on those.
    """
    x = torch.as_tensor(design([parse(s) for s in sentences], list(VERBS), list(NOUNS)),
                        dtype=torch.float64)
    if noun_dims:
        blocks = [(slice(0, -noun_dims), x[:, :len(VERBS)]),
                  (slice(-noun_dims, None), x[:, len(VERBS):])]
    else:
        blocks = [(slice(None), x)]
    return [(dims, b.float().to(device), torch.linalg.pinv(b).float().to(device))
            for dims, b in blocks]


@torch.no_grad()
def project_pb(table, basis):
    """Replace the table's PBs by their word-wise fit (``additive_basis``), in place."""
    pb = table['pb']
    for dims, x, x_pinv in basis:
        pb[:, dims] = x @ (x_pinv @ pb[:, dims])


def sentence_groups(sentences):
    """Return the sentence index (n,) of each sequence, in order of first appearance."""
    index = {}
    return torch.tensor([index.setdefault(s, len(index)) for s in sentences], dtype=torch.long)


def first_of_group(groups):
    """Return, per group index, the first sequence that belongs to it."""
    first = torch.full((int(groups.max()) + 1,), -1, dtype=torch.long)
    for i in reversed(range(len(groups))):
        first[groups[i]] = i
    return first


def tie_pb_grads(groups, batch, grad):
    """Return (rows, grads): the PB gradient of each sentence in ``batch``, for all its rows.

    The gradients of a batch's sequences are summed per sentence, and every training sequence
    of those sentences gets the sum, so that the tied rows (and their Adam moments) stay equal.
    """
    g = groups.to(batch.device)
    uniq, inv = g[batch].unique(return_inverse=True)
    per_sentence = grad.new_zeros(len(uniq), grad.shape[1]).index_add_(0, inv, grad)
    member = (g.unsqueeze(1) == uniq).nonzero()  # (rows, 2): sequence, position in uniq
    return member[:, 0], per_sentence[member[:, 1]]


class RowAdam:
    """Adam over rows of the table: only the rows given to ``step`` are updated (lazy Adam).

    Each row keeps its own step count for the bias correction.  ``state_dict`` is tensors only.
    """

    def __init__(self, table, lr, betas=(0.9, 0.999), eps=1e-8):
        self.table, self.lr, self.betas, self.eps = table, lr, betas, eps
        self.m = {k: torch.zeros_like(v) for k, v in table.items()}
        self.v = {k: torch.zeros_like(v) for k, v in table.items()}
        self.t = {k: torch.zeros(v.shape[0], dtype=torch.long, device=v.device)
                  for k, v in table.items()}

    @torch.no_grad()
    def step(self, rows, grads):
        """Apply one Adam step with ``grads`` {name: grads of rows}.

        ``rows``: one index tensor for every name, or a dict {name: index tensor}.
        """
        b1, b2 = self.betas
        for k, g in grads.items():
            r = rows[k] if isinstance(rows, dict) else rows
            self.t[k][r] += 1
            t = self.t[k][r].to(g.dtype)
            shape = (-1,) + (1,) * (g.dim() - 1)
            m = self.m[k][r].mul_(b1).add_(g, alpha=1 - b1)
            v = self.v[k][r].mul_(b2).addcmul_(g, g, value=1 - b2)
            self.m[k][r], self.v[k][r] = m, v
            mhat = m / (1 - b1 ** t).view(shape)
            vhat = v / (1 - b2 ** t).view(shape)
            self.table[k][r] -= self.lr * mhat / (vhat.sqrt() + self.eps)

    def state_dict(self):
        """Return the moments and step counts (tensors)."""
        return {'m': {k: v.cpu() for k, v in self.m.items()},
                'v': {k: v.cpu() for k, v in self.v.items()},
                't': {k: v.cpu() for k, v in self.t.items()}}

    def load_state_dict(self, state):
        """Restore the moments and step counts."""
        dev = next(iter(self.m.values())).device
        self.m = {k: v.to(dev) for k, v in state['m'].items()}
        self.v = {k: v.to(dev) for k, v in state['v'].items()}
        t = state['t']  # one counter for all names in checkpoints before per-name counters
        self.t = {k: (t[k] if isinstance(t, dict) else t).to(dev) for k in self.m}


def clip_(grads, max_norm):
    """Scale the tensors of ``grads`` in place so that their joint l2 norm is at most max_norm."""
    norm = torch.sqrt(sum((g.float() ** 2).sum() for g in grads))
    scale = (max_norm / (norm + 1e-6)).clamp(max=1.0)
    for g in grads:
        g.mul_(scale)
    return norm
