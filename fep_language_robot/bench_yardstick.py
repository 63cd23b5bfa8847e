"""``fep bench yardstick``: the small problem that a model change is held to before a long run.

The four "grasp" sentences, each demonstrated in the same 80 scenes (``fep dataset --share 4``),
so that only the sentence tells the four tasks apart; trained in the planning regime (nothing of
the observations mixed in after frame 0) for 40 epochs (1,280 updates at batch 10).

Then the test that matters to a user: scenes the model never saw.  The four sentences are
demonstrated in ``heldout`` new scenes of the training grid (``OUT/heldout``, scene seeds from
``HELDOUT_SEED``); ``fep evaluate`` plans them from each first frame, executes the plans in the
simulator and judges them.  A recipe passes when at least ``SUCCESS_GOAL`` of those
plans succeed and plans of two sentences from one new scene differ by at least
``CONTRAST_GOAL`` (mean absolute difference of normalised joints).  The report also gives the
new scenes' joint error beside two plans that need no model (``probe.baselines``: the
sentence's mean training trajectory, the demo of the nearest training scene), the training
joint loss, and ``fep probe``'s measures on the training demos.

The data are generated once into ``OUT/data``; the run lives in ``OUT/run`` and resumes there,
so the benchmark can be stopped and continued, or extended with more epochs.  ``scenes`` sets
how many scenes are demonstrated (fewer scenes are memorised: see the README).
"""

import json
import os

from fep_language_robot.checkpoint import LAST, read_checkpoint
from fep_language_robot.core.atomic import write_text
from fep_language_robot.data import load_bags
from fep_language_robot.evaluate import evaluate
from fep_language_robot.model.config import load_config
from fep_language_robot.probe import baselines, format_report, probe
from fep_language_robot.train import train
from fep_language_robot.training.metrics import read_metrics
from fep_sim_bridge.dataset import generate

SENTENCES = ('grasp red', 'grasp green', 'grasp blue', 'grasp yellow')
SCENES = 80
EPOCHS = 40
SUCCESS_GOAL = 0.8
CONTRAST_GOAL = 0.05
JOINT_GOAL = 2.0     # reported: the first epoch whose training joint loss is below it
HELDOUT = 5
# Scene seeds of the new scenes: far above any training scene's (seed, seed + 1, ...).
HELDOUT_SEED = 100_000
# The planning regime, whatever the preset says.
OVERRIDES = {'obs_ratio': 0.0}


def yardstick(out, preset='cpu', overrides=None, epochs=EPOCHS, seed=0, plan_scenes=2,
              scenes=SCENES, heldout=HELDOUT, progress=True, log=print):
    """Generate the data if needed, train (or resume) to ``epochs``, probe; return the report."""
    bag = os.path.join(out, 'data')
    run = os.path.join(out, 'run')
    if not os.path.exists(bag):
        log(f'generating {len(SENTENCES)} x {scenes} demos in shared scenes into {bag}')
        generate(bag, per_cell=int(scenes), cells=list(SENTENCES), grid='train', seed=seed,
                 progress=progress, share=len(SENTENCES))
    cfg = load_config(preset, {**OVERRIDES, **(overrides or {})})
    data = load_bags(bag, T=cfg.T, image_size=cfg.image_size)
    last = os.path.join(run, LAST)
    resume = os.path.isfile(last)
    if not resume or read_checkpoint(last)['epoch'] < epochs:   # a finished run is only probed
        train(data, cfg, run, seed=seed, epochs=epochs, resume=resume, progress=progress)
    rows = read_metrics(run, epochs)
    report = probe(run, data, plan_scenes=plan_scenes, seed=seed)
    first_below = next((r['epoch'] for r in rows if r['joints'] < JOINT_GOAL), None)
    new_scenes = {}
    if heldout > 0:
        new = os.path.join(out, 'heldout')
        if not os.path.exists(new):
            log(f'generating {len(SENTENCES)} x {heldout} demos in new scenes into {new}')
            generate(new, per_cell=int(heldout), cells=list(SENTENCES), grid='train',
                     seed=HELDOUT_SEED + seed, progress=progress, share=len(SENTENCES))
        log(f'planning, executing and judging the demos of {new}')
        ev = evaluate(run, bags=[new], device='cpu', describe=False)
        report['new_scenes'] = new_scenes = {
            'plans': len(ev['scenes']), 'success': ev['tags'][0]['success'],
            'joint_mae': ev['tags'][0]['proprio_error'], 'contrast': ev['contrast']['plans'],
            'demo_contrast': ev['contrast']['demos'],
            'baselines': baselines(data, load_bags(new, T=cfg.T, image_size=cfg.image_size,
                                                   joint_ranges=data.joint_ranges.numpy()))}
    report['yardstick'] = {
        'epochs': rows[-1]['epoch'], 'scenes': int(scenes), 'joint_loss': rows[-1]['joints'],
        'first_epoch_below_goal': first_below,
        'seconds_per_epoch': round(sum(r['seconds'] for r in rows) / len(rows), 2),
        'passed': bool(new_scenes.get('success', 0.0) >= SUCCESS_GOAL
                       and (new_scenes.get('contrast') or 0.0) >= CONTRAST_GOAL),
        'goals': {'new_scene_success_at_least': SUCCESS_GOAL,
                  'new_scene_contrast_at_least': CONTRAST_GOAL}}
    write_text(os.path.join(out, 'yardstick.json'), json.dumps(report, indent=1))
    return report


def format_result(r):
    """Return the benchmark's summary line, then the probe's report."""
    y = r['yardstick']
    head = (f'yardstick: {"PASSED" if y["passed"] else "not passed"} after {y["epochs"]} epochs '
            f'on {y["scenes"]} scenes ({y["seconds_per_epoch"]} s each): training joint loss '
            f'{y["joint_loss"]:.3g} (first below {JOINT_GOAL} at epoch '
            f'{y["first_epoch_below_goal"]})')
    n = r.get('new_scenes')
    if n:
        head += (f'\nnew scenes: {n["plans"]} plans executed, success {n["success"]:.2f} (goal >= '
                 f'{SUCCESS_GOAL}), contrast {_f(n["contrast"])} (goal >= {CONTRAST_GOAL}; demos '
                 f'{_f(n["demo_contrast"])}), joint MAE {n["joint_mae"]:.4f} (no model: mean '
                 f'trajectory {_f(n["baselines"]["mean_trajectory"])}, nearest training scene '
                 f'{_f(n["baselines"]["nearest_scene"])})')
    return head + '\n' + format_report(r)


def _f(value):
    return '-' if value is None else f'{value:.4f}'
