"""``fep bench compose``: the small problem that measures unlearned compositions.

Group ``C1`` of Experiment I (``splits``): 5 nouns x 3 verbs (grasp, move left, put on green),
12 cells trained and 3 held out, each held-out verb and noun learned in other compositions.  The
12 training cells are demonstrated in scenes shared by up to 3 sentences (``fep dataset
--share 3``) and trained in the planning regime (the ``cpu`` preset) for 80 epochs (measured
too few to rank recipes by task success: docs/experiments.md).  The held-out
sentences never reach training in any form: not their demos, not their sentences.

Then the user's regime: scenes the model never saw, on both grids.  Each held-out sentence is
planned from the first frame of ``scenes`` new scenes per grid, executed in the simulator and
judged (``fep evaluate``), once per planner start in ``starts`` (how the PB of a sentence never
learned is found: ``inference`` module doc; the describer's candidate plans start the same
way), with the learned sentences (one new scene each per grid) beside them.  The report gives
task success, the visuo-proprioceptive error and the description accuracy per group (U-C, U-P,
T) and start, and ``fep analyse pb``'s numbers of the PB space.

The data are generated once into ``OUT/data``; the run lives in ``OUT/run`` and resumes there.
"""

import json
import os

from fep_language_robot.analyse import analyse
from fep_language_robot.checkpoint import LAST, read_checkpoint
from fep_language_robot.core.atomic import write_text
from fep_language_robot.data import load_bags
from fep_language_robot.evaluate import evaluate
from fep_language_robot.model.config import load_config
from fep_language_robot.splits import make_split
from fep_language_robot.train import train
from fep_language_robot.training.checks import select_split
from fep_sim_bridge.dataset import generate

GROUP = 'C1'
SPLIT_SEED = 0
PER_CELL = 20
SHARE = 3
EPOCHS = 80
SCENES = 3
STARTS = ('model', 'compose', 'compose-only')
GRIDS = ('train', 'test')
# Scene seeds of the new scenes: far above any training scene's.
NEW_SEED = 200_000
OVERRIDES = {'obs_ratio': 0.0}


def _group_figures(report, tag):
    """Return success, vp error and description accuracy of one tag of an evaluate report."""
    rows = [t for t in report['tags'] if t['tag'] == tag]
    if not rows:
        return None
    t = rows[0]
    return {'n': t['n'], 'success': t['success'], 'vp_error': t['vp_error'],
            'description_accuracy': t['description_accuracy']}


def compose_bench(out, preset='cpu', overrides=None, epochs=EPOCHS, seed=0, per_cell=PER_CELL,
                  scenes=SCENES, starts=STARTS, describe=True, progress=True, log=print):
    """Generate the data if needed, train (or resume) to ``epochs``, evaluate; the report."""
    split = make_split(GROUP, SPLIT_SEED)
    learned = [t.sentence for t in split.train]
    heldout = [t.sentence for t in split.test]
    bag, run = os.path.join(out, 'data'), os.path.join(out, 'run')
    if not os.path.exists(bag):
        log(f'generating {len(learned)} learned cells x {per_cell} demos in shared scenes into '
            f'{bag}')
        generate(bag, per_cell=int(per_cell), cells=learned, grid='train', seed=seed,
                 progress=progress, share=SHARE)
    cfg = load_config(preset, {**OVERRIDES, **(overrides or {})})
    data = load_bags(bag, T=cfg.T, image_size=cfg.image_size)
    data, split_info = select_split(data, GROUP, SPLIT_SEED)
    last = os.path.join(run, LAST)
    resume = os.path.isfile(last)
    if not resume or read_checkpoint(last)['epoch'] < epochs:
        train(data, cfg, run, seed=seed, epochs=epochs, resume=resume, split=split_info,
              progress=progress)
    epoch = read_checkpoint(last)['epoch']
    results = {}
    for grid in GRIDS:
        log(f'learned sentences, new scenes of the {grid} grid')
        ev = evaluate(run, cells=learned, grid=grid, per_cell=1, seed=NEW_SEED, device='cpu',
                      describe=describe)
        results[f'learned {grid}'] = _group_figures(ev, 'T' if grid == 'train' else 'U-P')
        for start in starts:
            log(f'held-out sentences, start {start}, {scenes} new scenes each of the {grid} '
                'grid')
            ev = evaluate(run, cells=heldout, grid=grid, per_cell=scenes, seed=NEW_SEED,
                          device='cpu', describe=describe, start=start, describe_start=start)
            figures = _group_figures(ev, 'U-C')
            figures['cells'] = {c['sentence']: c['success'] for c in ev['cells']}
            results[f'held out {grid} {start}'] = figures
    pb = analyse(run, out=os.path.join(out, 'pb_space.png'), grid='train')
    report = {'group': GROUP, 'split_seed': SPLIT_SEED, 'learned': learned, 'heldout': heldout,
              'sequences': len(data), 'epochs': epoch, 'preset': preset,
              'overrides': dict(overrides or {}), 'scenes': int(scenes), 'results': results,
              'pb': {k: pb[k] for k in ('compositionality', 'additive', 'heldout_summary')}}
    write_text(os.path.join(out, 'compose.json'), json.dumps(report, indent=1, default=str))
    return report


def format_result(r):
    """Return the report as a Markdown table."""
    lines = [f'compose yardstick: group {r["group"]} (held out: {", ".join(r["heldout"])}), '
             f'{r["sequences"]} sequences, {r["epochs"]} epochs, {r["preset"]} preset', '',
             '| group | n | task success | vp error | description |', '|---|---:|---:|---:|---:|']
    for name, f in r['results'].items():
        if f is None:
            continue
        desc = '-' if f['description_accuracy'] is None else f'{f["description_accuracy"]:.2f}'
        lines.append(f'| {name} | {f["n"]} | {f["success"]:.2f} | {f["vp_error"]:.4f} | '
                     f'{desc} |')
    lines.append('')
    lines.append(f'PB space: {json.dumps(r["pb"], default=str)}')
    return '\n'.join(lines)
