"""Training's metrics: the per-epoch JSON lines, the loss-curve plot, the free-running error."""

import json
import os

import torch

from fep_language_robot.core.atomic import atomic_path
from fep_language_robot.model.loss import TERMS
from fep_language_robot.probe import generate

METRICS = 'metrics.jsonl'
CURVES = 'loss_curves.png'
FREE_PROBE = 20  # sequences whose free-running error is logged every epoch
VERB_PROBE = 8   # sequences of each verb (the sentence's first word) logged apart


def read_metrics(out, upto):
    """Return the metric rows of ``out`` with epoch <= ``upto``."""
    path = os.path.join(out, METRICS)
    if not os.path.exists(path):
        return []
    rows = []
    with open(path) as f:
        for line in f:
            try:
                row = json.loads(line)
            except json.JSONDecodeError:  # a line cut by a kill
                continue
            if row.get('epoch', upto + 1) <= upto:
                rows.append(row)
    return rows


def plot_curves(rows, path):
    """Write a PNG of the loss terms per epoch (log scale), atomically."""
    if not rows:
        return
    # matplotlib is imported here, when a checkpoint is saved: it is slow to import, and its
    # non-interactive backend must be chosen before pyplot is imported.
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 4.5))
    ep = [r['epoch'] for r in rows]
    for k in TERMS + ('total',):
        vals = [max(r[k], 1e-8) for r in rows]
        ax.plot(ep, vals, label=k, lw=2 if k == 'total' else 1)
    ax.set_yscale('log')
    ax.set_xlabel('epoch')
    ax.set_ylabel('loss (mean per sequence)')
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_path(path, '.png') as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)


def free_error(model, table, frames, joints, n=FREE_PROBE):
    """Return the joint MAE of generating the first ``n`` sequences from frame 0 alone.

    With the trained latents (posterior means): the planner's regime, logged every epoch next
    to the loss terms (``fep probe`` measures more, on a checkpoint).
    """
    model.eval()
    k = min(n, len(frames))
    gen = generate(model, table['a_mu'][:k], table['a_sigma'][:k], table['pb'][:k],
                   frames[:k], joints[:k])[0]
    model.train()
    return round(float((gen - joints[:k, 1:]).abs().mean()), 5)


def free_error_by_verb(model, table, frames, joints, sentences, n=VERB_PROBE):
    """Return ``{'free_mae_VERB': MAE}``: ``free_error`` of the first ``n`` sequences per verb.

    The verb is a sentence's first word (grasp, move, put): one number for all sequences hides
    a verb that is still at its mean trajectory while the others are learned.
    """
    rows = {}
    for i, s in enumerate(sentences):
        verb = s.split()[0]
        if len(rows.setdefault(verb, [])) < n:
            rows[verb].append(i)
    model.eval()
    out = {}
    for verb, idx in sorted(rows.items()):
        idx = torch.tensor(idx)
        gen = generate(model, table['a_mu'][idx], table['a_sigma'][idx], table['pb'][idx],
                       frames[idx], joints[idx])[0]
        out[f'free_mae_{verb}'] = round(float((gen - joints[idx, 1:]).abs().mean()), 5)
    model.train()
    return out
