"""``fep bench time-to-quality``: minutes of training until the plans do the tasks.

Trains a recipe from scratch on bags (as ``fep train`` does, split included) and, after every
``every`` epochs, plans and executes a fixed small set of new scenes of learned sentences as
``fep evaluate`` does (each plan from the scene's first observation, executed in the simulator,
judged by the demonstrator's success test): ``U-P`` on the test grid and ``T`` on the training
grid, the same cells and scene seeds at every evaluation; with ``validation`` cells set aside
from the split's training cells (``splits.validation_cells``), those too as ``U-C`` on both
grids (unlearned compositions to choose recipes on; the split's held-out cells stay unseen).
Each evaluation gives one row: epoch, training minutes (wall clock of training alone: the
evaluations' own time is counted apart, in ``eval_minutes``), U-P, T (and U-C) success.
The figure to improve is ``minutes_to_target``: the training minutes at the first evaluation
where U-P and T both reach ``target``; the training loss is not the measure.

Files in ``OUT``: ``run/`` (the training run: ``last.pt``, metrics), ``quality.jsonl`` (one row
per evaluation) and ``time_to_quality.png`` (success against training minutes).  An ``OUT``
whose ``run/last.pt`` exists is resumed: training continues from it and the minutes from its
last row plus the epochs trained after that row (their seconds in ``run/metrics.jsonl``).
"""

import json
import math
import os
import sys
import time

import torch

from fep_language_robot.checkpoint import LAST
from fep_language_robot.core.atomic import atomic_path, write_text
from fep_language_robot.core.language import parse
from fep_language_robot.data import load_bags
from fep_language_robot.evaluate import evaluate
from fep_language_robot.model.config import load_config
from fep_language_robot.train import read_resume, train
from fep_language_robot.training.checks import select_split
from fep_language_robot.training.metrics import read_metrics

ROWS = 'quality.jsonl'
PLOT = 'time_to_quality.png'
TARGET = 0.8
EVERY = 4
CELLS = 8
# Scene seeds of the evaluation scenes: far from the training data's (fep dataset's seeds).
EVAL_SEED = 500_000


def spread(sentences, n):
    """Return ``n`` of ``sentences`` (all if fewer), sorted, each action by its share of them.

    The counts are the largest-remainder shares of ``n`` (every action at least one when ``n``
    allows), each action's sentences taken evenly over their sorted order: with 8 of split A1's
    32 learned cells, 1 grasp, 4 moves and 3 puts (spread over all 32 sorted, 2 puts of 11).
    """
    sentences = sorted(set(sentences))
    if len(sentences) <= n:
        return sentences
    groups = {}
    for s in sentences:
        groups.setdefault(parse(s).action, []).append(s)
    share = {a: n * len(g) / len(sentences) for a, g in groups.items()}
    take = {a: int(q) for a, q in share.items()}
    for a in sorted(share, key=lambda a: take[a] - share[a])[:n - sum(take.values())]:
        take[a] += 1
    for a in (a for a in groups if take[a] == 0 and n >= len(groups)):
        take[max(take, key=take.get)] -= 1
        take[a] = 1
    return sorted(g[int(i * len(g) / take[a])] for a, g in groups.items()
                  for i in range(take[a]))


def read_rows(out):
    """Return the rows of ``out/quality.jsonl`` (empty when there is none)."""
    path = os.path.join(out, ROWS)
    if not os.path.exists(path):
        return []
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def resumed_minutes(rows, metrics):
    """Return the training minutes a resumed run goes on from.

    Its last row's minutes, plus the seconds (``metrics.jsonl``) of the epochs trained after
    that row and before the stop, which no row counted.
    """
    last = rows[-1] if rows else {'epoch': 0, 'train_minutes': 0.0}
    later = sum(m.get('seconds', 0.0) for m in metrics if m['epoch'] > last['epoch'])
    return last['train_minutes'] + later / 60


def minutes_to(rows, target):
    """Return the training minutes of the first row where U-P and T both reach ``target``."""
    for r in rows:
        if r['U-P'] >= target and r['T'] >= target:
            return r['train_minutes']
    return None


def plot(rows, path, target, title=''):
    """Write the PNG of U-P and T success against training minutes, atomically."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 4.5))
    minutes = [r['train_minutes'] for r in rows]
    for tag, style in (('U-P', 'o-'), ('T', 's--'), ('U-C', '^:')):
        if all(tag in r for r in rows):
            ax.plot(minutes, [100 * r[tag] for r in rows], style, label=f'{tag} success')
    ax.axhline(100 * target, color='grey', lw=0.8, ls=':', label=f'target {target:.0%}')
    ax.set_xlabel('training minutes (evaluations not counted)')
    ax.set_ylabel('task success, new scenes (%)')
    ax.set_ylim(-5, 105)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_path(path, '.png') as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)


def time_to_quality(bags, out, preset='cpu', overrides=None, split='A1', split_seed=0, seed=0,
                    epochs=None, every=EVERY, cells=CELLS, per_cell=1, iterations=None,
                    samples=None, target=TARGET, demos_per_cell=None, validation=0,
                    progress=True, log=None):
    """Train and evaluate as the module docstring says; return the report dict."""
    log = log or (lambda text: print(text, file=sys.stderr, flush=True))
    if int(every) < 1 or int(cells) < 1 or int(per_cell) < 1:
        raise ValueError(f'--every, --cells and --per-cell must be at least 1, got {every}, '
                         f'{cells} and {per_cell}')
    if not 0 < float(target) <= 1:
        raise ValueError(f'--target must be in (0, 1], got {target}')
    run = os.path.join(out, 'run')
    # the run's checkpoint decides the configuration, but for its schedule and frame size
    resume = (read_resume(run, dict(overrides or {})) if os.path.isfile(os.path.join(run, LAST))
              else False)
    cfg = resume.cfg if resume else load_config(preset, dict(overrides or {}))
    if resume:
        split, split_seed = ((resume.split['group'], resume.split['seed']) if resume.split
                             else (None, 0))
        demos_per_cell = (resume.split or {}).get('demos_per_cell', demos_per_cell)
        validation = len((resume.split or {}).get('validation', []))
    # A checkpoint at every evaluation and at least as often as the preset's, so that a
    # stopped run loses little; the evaluations stay every ``every`` epochs (and at the last).
    cfg.checkpoint_every = math.gcd(int(every), int(cfg.checkpoint_every))
    last_epoch = epochs or cfg.epochs
    t = time.perf_counter()
    data = load_bags(bags, T=cfg.T, image_size=cfg.image_size,
                     joint_ranges=resume.joint_ranges if resume else None)
    data, split_info = select_split(data, split, split_seed, demos_per_cell, validation)
    held = (split_info or {}).get('validation', [])
    data_minutes = (time.perf_counter() - t) / 60
    rows = [r for r in read_rows(out) if r['epoch'] <= resume.epoch] if resume else []
    # A resumed run keeps the cells its rows were judged on.
    chosen = (rows[-1]['cells'] if rows and 'cells' in rows[-1]
              else spread([parse(s).sentence for s in data.sentences], cells))
    offset = resumed_minutes(rows, read_metrics(run, resume.epoch)) if resume else 0.0
    log(f'time to quality: {len(data)} training sequences; every {every} epochs, '
        f'{len(chosen)} learned sentences'
        + (f' and {len(held)} validation compositions' if held else '')
        + f' x {per_cell} new scene(s) on each grid'
        + (f'; resuming at epoch {resume.epoch}' if resume else ''))
    clock = {'start': time.perf_counter(), 'eval': 0.0}

    def on_checkpoint(epoch, path):
        if epoch % int(every) and epoch != last_epoch:
            return
        t = time.perf_counter()
        threads = torch.get_num_threads()    # the planner sets its own; training keeps its
        success = {}
        for grid in ('test', 'train'):
            report = evaluate(path, cells=chosen + held, grid=grid, per_cell=per_cell,
                              seed=EVAL_SEED, iterations=iterations, samples=samples,
                              device='cpu', describe=False)
            for r in report['scenes']:
                success.setdefault(r['tag'], []).append(r['success'])
        success = {tag: float(sum(v) / len(v)) for tag, v in sorted(success.items())}
        torch.set_num_threads(threads)
        clock['eval'] += time.perf_counter() - t
        train_s = time.perf_counter() - clock['start'] - clock['eval']
        row = {'epoch': epoch, 'train_minutes': round(offset + train_s / 60, 2),
               'eval_minutes': round((time.perf_counter() - t) / 60, 2), **success,
               'cells': chosen}
        rows.append(row)
        write_text(os.path.join(out, ROWS), ''.join(json.dumps(r) + '\n' for r in rows))
        plot(rows, os.path.join(out, PLOT), target, title)
        log(f'epoch {epoch}: {row["train_minutes"]:.1f} min of training, '
            + ', '.join(f'{tag} {v:.0%}' for tag, v in success.items())
            + f' (evaluation {row["eval_minutes"]:.1f} min, not counted)')

    title = f'{preset} preset{" (resumed)" if resume else ""}, split {split or "none"}'
    os.makedirs(out, exist_ok=True)
    train(data, cfg, run, seed=seed, epochs=epochs, resume=resume, split=split_info,
          progress=progress, log=log, on_checkpoint=on_checkpoint)
    return {'bags': str(bags), 'out': str(out), 'preset': preset,
            'overrides': dict(overrides or {}), 'split': split_info and split_info['group'],
            'sequences': len(data), 'demos_per_cell': demos_per_cell, 'cells': chosen,
            'validation': held, 'per_cell': int(per_cell),
            'every': int(every), 'target': float(target), 'rows': rows,
            'data_minutes': round(data_minutes, 2),
            'minutes_to_target': minutes_to(rows, target),
            'machine': machine()}


def machine():
    """Return the CPU model, its vector extensions torch uses, and the load average."""
    model = ''
    try:
        with open('/proc/cpuinfo') as f:
            model = next((line.split(':', 1)[1].strip() for line in f
                          if line.startswith('model name')), '')
    except OSError:
        pass
    return {'cpu': model, 'cpu_capability': torch.backends.cpu.get_cpu_capability(),
            'cpus': os.cpu_count(), 'torch': torch.__version__,
            'load_average': [round(x, 2) for x in os.getloadavg()]}


def format_result(r):
    """Return the report as a few lines of text and a table."""
    lines = [f'time to quality: {r["preset"]} preset, split {r["split"]}, {r["sequences"]} '
             f'sequences; evaluated on {len(r["cells"])} learned sentences x {r["per_cell"]} new '
             f'scene(s) per grid every {r["every"]} epochs ({r["machine"]["cpu"]}, '
             f'{r["machine"]["cpu_capability"]})', '',
             '| epoch | training min | U-P | T | U-C (validation) | evaluation min |',
             '|---:|---:|---:|---:|---:|---:|']
    for row in r['rows']:
        uc = f'{row["U-C"]:.0%}' if 'U-C' in row else '-'
        lines.append(f'| {row["epoch"]} | {row["train_minutes"]:.1f} | {row["U-P"]:.0%} | '
                     f'{row["T"]:.0%} | {uc} | {row["eval_minutes"]:.1f} |')
    m = r['minutes_to_target']
    lines += ['', f'U-P and T >= {r["target"]:.0%} after '
              + (f'{m:.1f} minutes of training' if m is not None else 'no evaluation yet')
              + f'; {os.path.join(r["out"], PLOT)}']
    return '\n'.join(lines)
