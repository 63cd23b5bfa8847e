"""``fep analyse pb``: the parametric-bias (PB) space of a checkpoint, as the paper's Figure 5.

The points:

- a learned sentence (a cell of the checkpoint's split that has rows in its training table) is
  the mean of its table's PB rows (``Planner.trained_pb``; one row per sentence when the model
  was trained with ``pb_per_sentence``);
- a held-out sentence (an unlearned composition, U-C: a cell of the split's grid that was not
  trained) is the PB the planner starts its plan from (``Planner._goal_start``, start
  ``'model'``: zeros for a sentence never trained, fitted to the sentence's language term and to
  the binding term of a rollout from the first observation).  The first observation is that of
  a simulator scene laid out as ``fep evaluate`` does (``evaluate.observe_start``); the point is
  the mean over ``scenes`` scenes (seeds ``seed``, ``seed + 1``, ...).  The PB after the full
  plan (``Plan.latents``) is not used: the start is what the planner makes of the sentence
  before any rollout is optimised.

The grid (rows = verbs, columns = nouns) is the split's group (``splits.GROUPS``): a verb is
the verb with its direction or base (``grasp``, ``move left``, ``put on green``, ...), a noun
the colour of the manipulated cube.

Kernel PCA (``kernel_pca``): of the learned PBs, with a linear kernel by default (the paper's
choice: "KPCA using linear kernels"; it equals ordinary PCA) or an RBF kernel (``gamma`` 1 /
the median squared distance between learned PBs unless given); the held-out PBs and the
additive predictions are projected into the same components.

How compositional the space is:

- additive fit ``PB ~ V[verb] + N[noun]`` by least squares on the learned PBs: ``r2`` (share of
  the PBs' variance around their mean it explains) beside ``r2_chance``, its expected value for
  PBs without any structure (i.i.d. noise: (rank - 1) / (n - 1) of the one-hot design);
- ``noun_in_verb_span`` (``model/compose.py``): how much of each noun's part lies in the
  span of the verbs' parts, beside its value for random parts (0: the noun is on directions
  no verb uses);
- leave-one-out: each learned PB predicted by the fit to the other learned sentences; ``share``
  = how often the prediction is nearest its own PB among all learned PBs (chance 1 / n);
- each held-out sentence: the distance of its inferred PB to its additive prediction relative
  to the median distance between two learned PBs; the ``rank`` of its own prediction among the
  predictions of every cell of the grid by distance to the inferred PB (1 = nearest); the
  sentence the language LSTM decodes from the PB (the most probable word at each step, as
  ``Describer`` does with method ``'pb'``), and whether its additive prediction decodes to it.
  The planner's start fits PB to the sentence's language term (and to the binding term), so
  decoding right is expected of it; the rank is the test of structure.

The headline, ``compositionality``, is the share of held-out sentences whose inferred PB is
nearest its own additive prediction (rank 1; chance 1 / cells).
"""

import os
import time

import numpy as np
import torch

from fep_language_robot.core.atomic import atomic_path
from fep_language_robot.core.language import SentenceError, Task, decode, encode, parse
from fep_language_robot.evaluate import observe_start
from fep_language_robot.inference import Planner, default_checkpoint
from fep_language_robot.model.compose import additive_fit, noun_in_verb_span
from fep_language_robot.splits import GROUPS, make_split
from fep_sim_bridge.sim import ArmSim, camera_pixel

KERNELS = ('linear', 'rbf')
DEFAULT_KERNEL = 'linear'      # the paper's
DEFAULT_SCENES = 3
DEFAULT_GRID = 'test'          # as fep evaluate: object positions never trained on
DEFAULT_OUT = 'pb_space.png'
NOUN_COLOURS = {'red': '#d62728', 'green': '#2ca02c', 'blue': '#1f77b4', 'purple': '#9467bd',
                'yellow': '#e6b800'}
VERB_MARKERS = {'grasp': 'o', 'move left': '<', 'move right': '>', 'move front': '^',
                'move back': 'v', 'put on green': 's', 'put on blue': 'D', 'put on yellow': 'p'}


class AnalyseError(ValueError):
    """A checkpoint that cannot be analysed (no split, no PBs, ...); the message says why."""


# -- the numbers (plain numpy) ----------------------------------------------------------------


def kernel_matrix(a, b, kernel, gamma=None):
    """Return the kernel matrix (len(a), len(b)) of rows ``a`` and ``b``."""
    if kernel == 'linear':
        return a @ b.T
    if kernel == 'rbf':
        d2 = (a * a).sum(1)[:, None] + (b * b).sum(1)[None] - 2 * a @ b.T
        return np.exp(-float(gamma) * np.maximum(d2, 0.0))
    raise ValueError(f'unknown kernel "{kernel}", expected one of {", ".join(KERNELS)}')


def kernel_pca(x, kernel=DEFAULT_KERNEL, gamma=None, components=2):
    """Fit kernel PCA to the rows of ``x``; return a dict.

    Keys: ``points`` (n, components) the projections of ``x``; ``explained`` the share of the
    centred kernel's eigenvalue sum of each component; ``gamma`` (RBF only); ``transform`` a
    function projecting new rows into the same components.  The kernel matrix is centred in
    feature space and eigendecomposed; the sign of each component is fixed so that its largest
    projection is positive (the same figure on every machine).
    """
    x = np.asarray(x, dtype=np.float64)
    n = len(x)
    if kernel == 'rbf' and gamma is None:
        d2 = ((x[:, None] - x[None]) ** 2).sum(-1)[np.triu_indices(n, 1)]
        med = float(np.median(d2)) if len(d2) else 0.0
        gamma = 1.0 / med if med > 0 else 1.0
    k = kernel_matrix(x, x, kernel, gamma)
    col, total = k.mean(0), k.mean()
    kc = k - col[None] - col[:, None] + total
    w, v = np.linalg.eigh((kc + kc.T) / 2)
    order = np.argsort(w)[::-1]
    w, v = np.maximum(w[order], 0.0), v[:, order]
    c = min(components, n)
    scale = np.sqrt(np.where(w[:c] > 0, w[:c], 1.0))
    points = v[:, :c] * scale
    sign = np.sign(points[np.abs(points).argmax(0), np.arange(c)])
    sign[sign == 0] = 1.0
    points, alphas = points * sign, v[:, :c] / scale * sign
    if c < components:
        points = np.pad(points, ((0, 0), (0, components - c)))
        alphas = np.pad(alphas, ((0, 0), (0, components - c)))

    def transform(y):
        ky = kernel_matrix(np.asarray(y, dtype=np.float64), x, kernel, gamma)
        return (ky - ky.mean(1, keepdims=True) - col[None] + total) @ alphas
    explained = (w[:components] / w.sum()).tolist() if w.sum() > 0 else [0.0] * components
    return {'points': points, 'explained': explained + [0.0] * (components - len(explained)),
            'gamma': None if kernel == 'linear' else float(gamma), 'transform': transform}


def leave_one_out(pbs, tasks, verbs, nouns, noun_dims=0):
    """Predict each learned PB from the fit to the others; return a dict.

    Keys: ``hits`` (predictions nearest their own PB among all learned PBs), ``predictable``
    (sentences whose verb and noun the others determine), ``share`` = hits / predictable,
    ``chance`` = 1 / n, ``r2`` (1 - sum |PB - prediction|^2 / sum |PB - mean|^2 over the
    predictable ones) and ``ranks`` (own PB's rank per sentence; None if not predictable).
    """
    y = np.asarray(pbs, dtype=np.float64)
    n = len(y)
    ranks, err, tot = [], 0.0, 0.0
    for i in range(n):
        rest = [j for j in range(n) if j != i]
        fit = additive_fit(y[rest], [tasks[j] for j in rest], verbs, nouns, noun_dims)
        pred = fit['predict']([tasks[i]])[0]
        if np.isnan(pred).any():
            ranks.append(None)
            continue
        d = np.linalg.norm(y - pred, axis=1)
        ranks.append(int((d < d[i]).sum()) + 1)
        err += float(((y[i] - pred) ** 2).sum())
        tot += float(((y[i] - y[rest].mean(0)) ** 2).sum())
    done = [r for r in ranks if r is not None]
    hits = sum(r == 1 for r in done)
    return {'hits': hits, 'predictable': len(done), 'share': hits / len(done) if done else 0.0,
            'chance': 1.0 / n if n else 0.0, 'r2': 1.0 - err / tot if tot > 0 else 0.0,
            'ranks': ranks}


def median_distance(pbs):
    """Return the median Euclidean distance between two different rows of ``pbs``."""
    y = np.asarray(pbs, dtype=np.float64)
    d = np.linalg.norm(y[:, None] - y[None], axis=-1)[np.triu_indices(len(y), 1)]
    return float(np.median(d)) if len(d) else 0.0


def heldout_scores(inferred, heldout, fit, cells, learned_pbs, learned):
    """Score each held-out sentence's inferred PB against the additive fit; return rows.

    Each row: ``distance`` to its own prediction, ``relative_distance`` (over the median
    distance between two learned PBs), ``rank`` of its own prediction among those of all
    ``cells`` (1 = nearest; None when the fit does not determine it), ``nearest_prediction``
    and ``nearest_learned`` (the sentences nearest the inferred PB).
    """
    preds = fit['predict'](cells)
    ok = ~np.isnan(preds).any(1)
    scale = median_distance(learned_pbs)
    rows = []
    for pb, task in zip(np.asarray(inferred, dtype=np.float64), heldout):
        k = cells.index(task)
        own = preds[k]
        d_all = np.where(ok, np.linalg.norm(np.nan_to_num(preds) - pb, axis=1), np.inf)
        d_learned = np.linalg.norm(np.asarray(learned_pbs) - pb, axis=1)
        row = {'sentence': task.sentence,
               'nearest_prediction': cells[int(d_all.argmin())].sentence if ok.any() else None,
               'nearest_learned': learned[int(d_learned.argmin())].sentence}
        if np.isnan(own).any():
            row.update(distance=None, relative_distance=None, rank=None)
        else:
            # d_all's own entry, not a norm of its own: the two can differ in the last bit
            # (by CPU kind), and the own prediction must never count as nearer than itself
            dist = float(d_all[k])
            row.update(distance=dist, relative_distance=dist / scale if scale > 0 else None,
                       rank=int((d_all < dist).sum()) + 1)
        rows.append(row)
    return rows


# -- the model's side: PBs from the checkpoint and the planner --------------------------------


def cells_of(split, sentences):
    """Return (verbs, nouns, learned tasks, held-out tasks) of a checkpoint's split.

    ``split``: the checkpoint's ``split`` dict (group, seed, train[, test]); ``sentences``:
    those with PB rows in its table.  The grid is the group's; learned are the grid's cells with
    rows, held-out the split's test cells (``make_split`` when the dict has none) without rows,
    or its validation cells when it set some aside (then the test cells stay out of sight).
    """
    if not split or not split.get('group'):
        raise AnalyseError('the checkpoint records no data split (trained without --split), '
                           'so it has no held-out compositions (U-C) to analyse')
    try:
        made = make_split(split['group'], int(split.get('seed', 0)))
    except ValueError as e:
        raise AnalyseError(f'the checkpoint\'s split: {e}') from None
    nouns, verbs = GROUPS[made.group[0]]
    cells = [Task(n, v) for v in verbs for n in nouns]
    have = {parse(s) for s in sentences}
    test = split.get('validation') or split.get('test')
    test = {parse(s) for s in test} if test is not None else set(made.test)
    learned = [c for c in cells if c in have]
    heldout = [c for c in cells if c in test and c not in have]
    if len(learned) < 2:
        raise AnalyseError(f'the training table holds PBs of {len(learned)} cell(s) of group '
                           f'{made.group}; at least 2 are needed')
    return list(verbs), list(nouns), learned, heldout


def decode_pbs(model, pbs):
    """Return the sentence the language LSTM decodes from each PB (None: not a sentence)."""
    if len(pbs) == 0:
        return []
    p = next(model.parameters())
    with torch.no_grad():
        words = model.language(torch.as_tensor(np.asarray(pbs), dtype=p.dtype,
                                               device=p.device)).argmax(-1).cpu().numpy()
    out = []
    for w in words:
        try:
            out.append(decode(w).sentence)
        except SentenceError:
            out.append(None)
    return out


def first_observations(tasks, scenes, seed, grid, log):
    """Return the first observation of each task's first ``scenes`` scenes.

    (frames (n * scenes, H, W, 3), joints (n * scenes, J), cubes): ``cubes`` one dict per scene,
    {cube id: its (column, row) in the camera image, in pixels}.
    """
    sim = ArmSim()
    frames, joints, cubes = [], [], []
    try:
        for i, task in enumerate(tasks):
            log(f'scenes of {task.sentence} ({i + 1}/{len(tasks)})')
            for s in range(scenes):
                f, q = observe_start(sim, task.sentence, seed + s, grid)
                frames.append(f)
                joints.append(q)
                cubes.append({c['id']: camera_pixel(c['position'])
                              for c in sim.scene()['cubes']})
    finally:
        sim.close()
    return np.stack(frames), np.stack(joints), cubes


def inferred_pbs(planner, tasks, scenes=DEFAULT_SCENES, seed=0, grid=DEFAULT_GRID, log=None):
    """Return the planner's start PB of each task (mean over ``scenes`` scenes; (n, pb_dim)).

    The planner's own informed start (``Planner._goal_start`` with start ``'model'``), from the
    first observation of each scene, all in one batch.
    """
    log = log or (lambda text: None)
    if not tasks:
        return np.zeros((0, planner.cfg.pb_dim))
    frames, joints, _ = first_observations(tasks, scenes, seed, grid, log)
    goals = [t for t in tasks for _ in range(scenes)]
    log(f'inferring the PBs of {len(tasks)} held-out sentence(s) x {scenes} scene(s)')
    _, x0 = planner._frames(frames)
    _, j0 = planner._joints(joints)
    words = torch.as_tensor(np.stack([encode(t) for t in goals]), device=planner.device)
    start = planner.start
    planner.start = 'model'
    try:
        pb = planner._goal_start(goals, x0, j0, words)[2]
    finally:
        planner.start = start
    return pb.detach().cpu().double().numpy().reshape(len(tasks), scenes, -1).mean(1)


def load_for_scenes(checkpoint, scenes, grid, device, log, **planner_keys):
    """Check an analysis' scene options and return (path, Planner) of ``checkpoint``."""
    if int(scenes) < 1:
        raise AnalyseError(f'scenes must be at least 1, got {scenes}')
    if grid not in ('train', 'test'):
        raise AnalyseError(f'unknown grid "{grid}", expected train or test')
    path = default_checkpoint() if checkpoint is None else os.fspath(checkpoint)
    log(f'loading {path}')
    return path, Planner(path, device=device, **planner_keys)


def analyse(checkpoint=None, out=DEFAULT_OUT, kernel=DEFAULT_KERNEL, gamma=None,
            scenes=DEFAULT_SCENES, seed=0, grid=DEFAULT_GRID, device='cpu', log=None):
    """Analyse the PB space of ``checkpoint`` (see the module doc); return the report dict.

    ``out``: the figure's path (None: no figure).  Raises ``CheckpointError`` for a checkpoint
    that cannot be read, ``AnalyseError`` for one without a split or PBs.
    """
    if kernel not in KERNELS:
        raise AnalyseError(f'unknown kernel "{kernel}", expected one of {", ".join(KERNELS)}')
    log = log or (lambda text: None)
    started = time.perf_counter()
    path, planner = load_for_scenes(checkpoint, scenes, grid, device, log, start='model')
    if not planner.trained_pb:
        raise AnalyseError(f'{path} holds no PBs of its training sequences (its table has no '
                           f'"pb" rows matching its sentences)')
    verbs, nouns, learned, heldout = cells_of(planner.split, planner.trained_pb)
    cells = [Task(n, v) for v in verbs for n in nouns]
    learned_pbs = np.stack([planner.trained_pb[t.sentence].double().cpu().numpy()
                            for t in learned])
    inferred = inferred_pbs(planner, heldout, int(scenes), int(seed), grid, log)
    noun_dims = planner.cfg.pb_noun_dims
    fit = additive_fit(learned_pbs, learned, verbs, nouns, noun_dims)
    loo = leave_one_out(learned_pbs, learned, verbs, nouns, noun_dims)
    overlap, overlap_chance = noun_in_verb_span(fit, learned, verbs, nouns)
    rows = heldout_scores(inferred, heldout, fit, cells, learned_pbs, learned)
    for row, d in zip(rows, decode_pbs(planner.model, inferred)):
        row.update(decoded=d, decodes=d == row['sentence'])
    learned_decoded = decode_pbs(planner.model, learned_pbs)
    pca = kernel_pca(learned_pbs, kernel, gamma)
    preds = fit['predict'](heldout) if heldout else np.zeros((0, learned_pbs.shape[1]))
    proj = pca['transform']
    pred_decoded = decode_pbs(planner.model, np.nan_to_num(preds))
    for row, pb, xy, pred, d in zip(rows, inferred, proj(inferred) if heldout else [],
                                    preds, pred_decoded):
        known = not np.isnan(pred).any()
        row.update(noun=parse(row['sentence']).noun, verb=parse(row['sentence']).verb,
                   pb=_r(pb), xy=_r(xy), prediction_xy=_r(proj(pred[None])[0]) if known
                   else None, prediction_decodes=known and d == row['sentence'])
    ranked = [r['rank'] for r in rows if r['rank'] is not None]
    report = {
        'checkpoint': path, 'group': planner.split['group'],
        'split_seed': int(planner.split.get('seed', 0)), 'verbs': verbs, 'nouns': nouns,
        'kernel': kernel, 'gamma': pca['gamma'], 'explained': _r(pca['explained']),
        'scenes': int(scenes), 'grid': grid, 'seed': int(seed), 'device': str(planner.device),
        'learned': [{'sentence': t.sentence, 'noun': t.noun, 'verb': t.verb, 'pb': _r(pb),
                     'xy': _r(xy), 'decoded': d, 'decodes': d == t.sentence}
                    for t, pb, xy, d in zip(learned, learned_pbs, pca['points'],
                                            learned_decoded)],
        'heldout': rows,
        'median_learned_distance': _r(median_distance(learned_pbs)),
        'additive': {'r2': _r(fit['r2']), 'r2_chance': _r(fit['r2_chance']),
                     'loo': {k: _r(v) for k, v in loo.items()},
                     'noun_in_verb_span': {k: _r(v) for k, v in overlap.items()},
                     'noun_in_verb_span_chance': _r(overlap_chance)},
        'learned_decode_share': _r(np.mean([d == t.sentence
                                            for d, t in zip(learned_decoded, learned)])),
        'heldout_summary': {
            'rank1': sum(r == 1 for r in ranked), 'ranked': len(ranked),
            'mean_rank': _r(np.mean(ranked)) if ranked else None,
            'median_relative_distance': _r(np.median([r['relative_distance'] for r in rows
                                                      if r['relative_distance'] is not None]))
            if ranked else None,
            'decode_share': _r(np.mean([r['decodes'] for r in rows])) if rows else None,
            'prediction_decode_share': _r(np.mean([r['prediction_decodes'] for r in rows]))
            if rows else None,
            'chance': _r(1.0 / len(cells))},
        'compositionality': _r(sum(r == 1 for r in ranked) / len(rows)) if rows else None,
    }
    if out:
        log(f'drawing {out}')
        plot_pb_space(report, out)
    report['figure'] = os.fspath(out) if out else None
    report['seconds'] = round(time.perf_counter() - started, 2)
    return report


def _r(value, digits=4):
    """Round floats (in lists, arrays and dicts too) for the report."""
    if isinstance(value, dict):
        return {k: _r(v, digits) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [_r(v, digits) for v in value]
    if value is None or isinstance(value, (bool, np.bool_, int, np.integer)):
        return value if not isinstance(value, (np.bool_, np.integer)) else value.item()
    return round(float(value), digits)


# -- the figure and the text ------------------------------------------------------------------


def plot_pb_space(report, path):
    """Draw the PB space of ``report`` (colour = noun, marker = verb) to ``path``, atomically.

    Learned sentences are filled markers; held-out ones (U-C) are hollow with a black edge,
    labelled, and joined by a dotted line to their additive prediction (a small cross).
    """
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    markers = dict(VERB_MARKERS)
    spare = iter('hH*Xd8P')
    for v in report['verbs']:
        markers.setdefault(v, next(spare, 'o'))
    fig, ax = plt.subplots(figsize=(9, 7))
    for p in report['learned']:
        ax.scatter(*p['xy'], marker=markers[p['verb']], s=90, zorder=3,
                   color=NOUN_COLOURS.get(p['noun'], 'grey'), edgecolors='none')
    for i, p in enumerate(report['heldout'], 1):
        colour = NOUN_COLOURS.get(p['noun'], 'grey')
        if p['prediction_xy'] is not None:
            ax.plot(*zip(p['xy'], p['prediction_xy']), ls=':', lw=1, color='0.4', zorder=2)
            ax.scatter(*p['prediction_xy'], marker='x', s=40, color=colour, zorder=2)
        ax.scatter(*p['xy'], marker=markers[p['verb']], s=140, zorder=4, facecolors='white',
                   edgecolors='black', linewidths=1.6)
        ax.scatter(*p['xy'], marker=markers[p['verb']], s=40, zorder=5, color=colour,
                   edgecolors='none')
    _number_heldout(ax, report)
    ev = report['explained']
    kind = 'linear' if report['kernel'] == 'linear' else f'RBF, gamma {report["gamma"]:.3g}'
    ax.set_xlabel(f'KPCA component 1 ({100 * ev[0]:.1f}% of the variance)')
    ax.set_ylabel(f'KPCA component 2 ({100 * ev[1]:.1f}%)')
    comp = report['compositionality']
    ax.set_title(f'PB space, group {report["group"]} ({kind} kernel): '
                 f'{len(report["learned"])} learned, {len(report["heldout"])} held-out (U-C)\n'
                 f'additive fit R$^2$ {report["additive"]["r2"]:.2f}, compositionality '
                 f'{"-" if comp is None else f"{comp:.2f}"}', fontsize=10)
    verb_handles = [Line2D([], [], ls='none', marker=markers[v], color='0.45', markersize=8,
                           label=v) for v in report['verbs']]
    noun_handles = [Line2D([], [], ls='none', marker='o', color=NOUN_COLOURS.get(n, 'grey'),
                           markersize=8, label=n) for n in report['nouns']]
    extra = [Line2D([], [], ls='none', marker='o', markerfacecolor='white',
                    markeredgecolor='black', markersize=9, label='U-C (inferred)'),
             Line2D([], [], ls=':', marker='x', color='0.4', label='additive prediction')]
    first = ax.legend(handles=verb_handles, title='verb', loc='upper left',
                      bbox_to_anchor=(1.01, 1.0), fontsize=8, title_fontsize=9)
    ax.add_artist(first)
    second = ax.legend(handles=noun_handles + extra, title='noun', loc='center left',
                       bbox_to_anchor=(1.01, 0.45), fontsize=8, title_fontsize=9)
    if report['heldout']:
        ax.add_artist(second)
        rank = '(rank of its own prediction)'
        held = [Line2D([], [], ls='none', label=f'{i} {p["sentence"].rstrip(" .")} '
                       + ('(-)' if p['rank'] is None else f'({p["rank"]})'))
                for i, p in enumerate(report['heldout'], 1)]
        ax.legend(handles=held, title=f'U-C {rank}', loc='lower left',
                  bbox_to_anchor=(1.01, 0.0), fontsize=8, title_fontsize=8, handlelength=0,
                  handletextpad=0)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_path(path, os.path.splitext(os.fspath(path))[1] or '.png') as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def _number_heldout(ax, report):
    """Write each held-out point's number beside it, where it covers the fewest markers."""
    ax.set_xlim(ax.get_xlim())      # fix the limits: the offsets are measured on screen
    ax.set_ylim(ax.get_ylim())
    to_px = ax.transData.transform
    marks = [to_px(p['xy']) for p in report['learned'] + report['heldout']]
    marks += [to_px(p['prediction_xy']) for p in report['heldout'] if p['prediction_xy']]
    pt = ax.figure.dpi / 72.0
    around = [(dx, dy) for dy in (9, 0, -9) for dx in (-11, 0, 11) if (dx, dy) != (0, 0)]
    for i, p in enumerate(report['heldout'], 1):
        at = to_px(p['xy'])
        best = max(around, key=lambda o: min(np.hypot(*(at + np.multiply(o, pt) - m))
                                             for m in marks))
        ax.annotate(str(i), p['xy'], xytext=best, textcoords='offset points', fontsize=8,
                    weight='bold', ha='center', va='center', zorder=6)
        marks.append(at + np.multiply(best, pt))


def format_report(r):
    """Return the report as text: the fit, leave-one-out, each held-out sentence, headline."""
    a, loo, h = r['additive'], r['additive']['loo'], r['heldout_summary']
    ev = r['explained']
    kind = 'linear' if r['kernel'] == 'linear' else f'RBF, gamma {r["gamma"]:.4g}'
    n_cells = len(r['verbs']) * len(r['nouns'])
    lines = [
        f'PB space of {r["checkpoint"]}',
        f'  group {r["group"]} (split seed {r["split_seed"]}): {len(r["verbs"])} verbs x '
        f'{len(r["nouns"])} nouns, {len(r["learned"])} learned, {len(r["heldout"])} held-out '
        f'(U-C)',
        f'  kernel PCA ({kind}): components 1 and 2 explain {100 * ev[0]:.1f}% + '
        f'{100 * ev[1]:.1f}% = {100 * (ev[0] + ev[1]):.1f}%',
        f'  additive fit PB = V[verb] + N[noun] on the learned PBs: R^2 {a["r2"]:.3f} '
        f'(chance for unstructured PBs {a["r2_chance"]:.3f})',
        f'  leave-one-out: {loo["hits"]}/{loo["predictable"]} learned PBs predicted nearest '
        f'their own (chance {loo["chance"]:.3f}), predictive R^2 {loo["r2"]:.3f}',
        '  noun parts inside the verb parts\' span: '
        + (', '.join(f'{n} {v:.2f}' for n, v in a['noun_in_verb_span'].items()) or '-')
        + f' (random parts: about {a["noun_in_verb_span_chance"]:.2f}; 0: on directions no '
        'verb uses)',
        f'  learned PBs decoding their sentence: {r["learned_decode_share"]:.3f}; median '
        f'distance between two learned PBs {r["median_learned_distance"]:.3f}',
    ]
    if r['heldout']:
        lines.append(f'  held-out PBs: the planner\'s start, mean of {r["scenes"]} '
                     f'{r["grid"]}-grid scene(s) each')
        width = max(len(p['sentence']) for p in r['heldout'])
        near = max(len(p['nearest_learned']) for p in r['heldout'])
        lines.append(f'    {"sentence".ljust(width)}  rel.dist   rank  '
                     f'{"nearest learned PB".ljust(near)}  decodes to')
        for p in r['heldout']:
            rel = '-' if p['relative_distance'] is None else f'{p["relative_distance"]:.2f}'
            rank = '-' if p['rank'] is None else f'{p["rank"]}/{n_cells}'
            dec = 'itself' if p['decodes'] else str(p['decoded'])
            lines.append(f'    {p["sentence"].ljust(width)}  {rel:>8}  {rank:>5}  '
                         f'{p["nearest_learned"].ljust(near)}  {dec}')
        lines.append(f'  held-out: median relative distance {h["median_relative_distance"]}, '
                     f'mean rank {h["mean_rank"]}, inferred PBs decoding their sentence '
                     f'{h["decode_share"]:.3f}, additive predictions decoding it '
                     f'{h["prediction_decode_share"]:.3f}')
        lines.append(f'compositionality = {r["compositionality"]:.3f} ({h["rank1"]}/'
                     f'{len(r["heldout"])} held-out sentences whose inferred PB is nearest its '
                     f'own additive prediction; chance {h["chance"]:.3f})')
    else:
        lines.append('compositionality = - (the split holds out no composition)')
    if r.get('figure'):
        lines.append(f'figure: {r["figure"]}')
    return '\n'.join(lines)
