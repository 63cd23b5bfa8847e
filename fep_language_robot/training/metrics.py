"""Training's metrics: the per-epoch JSON lines, the loss-curve plot, the free-running error."""

import json
import os

import torch

from fep_language_robot.core.atomic import atomic_path
from fep_language_robot.core.language import parse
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
        vals = [max(r.get(k, 0.0), 1e-8) for r in rows]     # rows of older runs lack new terms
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


def free_errors(model, table, frames, joints, sentences, n=FREE_PROBE, per_verb=VERB_PROBE):
    """Return the joint MAE of generating sequences from frame 0 alone, overall and per verb.

    With the trained latents (posterior means): the planner's regime, logged every epoch next
    to the loss terms (``fep probe`` measures more, on a checkpoint).  ``free_joint_mae``: the
    first ``n`` sequences; ``free_mae_VERB``: the first ``per_verb`` of each verb (a
    sentence's first word), since one number for all hides a verb still at its mean trajectory
    while the others are learned.  One rollout covers both.
    """
    first = list(range(min(n, len(frames))))
    verbs = {}
    for i, s in enumerate(sentences):
        rows = verbs.setdefault(parse(s).action, [])
        if len(rows) < per_verb:
            rows.append(i)
    idx = sorted(set(first).union(*verbs.values()))
    at = {i: k for k, i in enumerate(idx)}
    rows = torch.tensor(idx)
    model.eval()
    gen = generate(model, table['a_mu'][rows], table['a_sigma'][rows], table['pb'][rows],
                   frames[rows], joints[rows])[0]
    model.train()
    err = (gen - joints[rows, 1:]).abs()                            # (len(idx), T - 1, J)

    def mae(sel):
        return round(float(err[[at[i] for i in sel]].mean()), 5)

    return {'free_joint_mae': mae(first),
            **{f'free_mae_{verb}': mae(sel) for verb, sel in sorted(verbs.items())}}
