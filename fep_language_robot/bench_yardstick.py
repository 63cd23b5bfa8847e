"""``fep bench yardstick``: the small problem that a model change is held to before a long run.

The four "grasp" sentences, each demonstrated in the same 20 scenes (``fep dataset --share 4``),
so that only the sentence tells the four tasks apart; trained in the planning regime (nothing of
the observations mixed in after frame 0).  A recipe passes (issue 8) when, within 150 epochs,
the joint loss falls below ``JOINT_GOAL`` and plans of two grasp sentences from one scene differ
by at least ``CONTRAST_GOAL`` (mean absolute difference of normalised joints, ``fep probe``).

Then the test that matters to a user: scenes the model never saw.  The four sentences are
demonstrated in ``heldout`` new scenes of the training grid (``OUT/heldout``, scene seeds from
``HELDOUT_SEED``); ``fep evaluate`` plans them from each first frame, executes the plans in the
simulator and judges them.  Its success, joint error and plan contrast are reported
(``new_scenes``) beside two plans that need no model (``probe.baselines``): the sentence's mean
training trajectory and the demo of the nearest training scene.

The data are generated once into ``OUT/data``; the run lives in ``OUT/run`` and resumes there,
so the benchmark can be stopped and continued, or extended with more epochs.  ``scenes`` sets
how many scenes are demonstrated (20 by default; more scenes, same updates: see ``--scenes``).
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
SCENES = 20
EPOCHS = 150
JOINT_GOAL = 2.0
CONTRAST_GOAL = 0.05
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
    data = load_bags(bag)
    last = os.path.join(run, LAST)
    resume = os.path.isfile(last)
    cfg = load_config(preset, {**OVERRIDES, **(overrides or {})})
    if not resume or read_checkpoint(last)['epoch'] < epochs:   # a finished run is only probed
        train(data, cfg, run, seed=seed, epochs=epochs, resume=resume, progress=progress)
    rows = read_metrics(run, epochs)
    report = probe(run, data, plan_scenes=plan_scenes, seed=seed)
    first_below = next((r['epoch'] for r in rows if r['joints'] < JOINT_GOAL), None)
    contrast = report.get('plans', {}).get('contrast')
    if heldout > 0:
        new = os.path.join(out, 'heldout')
        if not os.path.exists(new):
            log(f'generating {len(SENTENCES)} x {heldout} demos in new scenes into {new}')
            generate(new, per_cell=int(heldout), cells=list(SENTENCES), grid='train',
                     seed=HELDOUT_SEED + seed, progress=progress, share=len(SENTENCES))
        log(f'planning, executing and judging the demos of {new}')
        ev = evaluate(run, bags=[new], device='cpu', describe=False)
        report['new_scenes'] = {
            'plans': len(ev['scenes']), 'success': ev['tags'][0]['success'],
            'joint_mae': ev['tags'][0]['proprio_error'], 'contrast': ev['contrast']['plans'],
            'demo_contrast': ev['contrast']['demos'],
            'baselines': baselines(data, load_bags(new, joint_ranges=data.joint_ranges.numpy()))}
    report['yardstick'] = {
        'epochs': rows[-1]['epoch'], 'scenes': int(scenes), 'joint_loss': rows[-1]['joints'],
        'first_epoch_below_goal': first_below,
        'seconds_per_epoch': round(sum(r['seconds'] for r in rows) / len(rows), 2),
        'passed': bool(first_below is not None and contrast is not None
                       and contrast >= CONTRAST_GOAL),
        'goals': {'joint_loss_below': JOINT_GOAL, 'plan_contrast_at_least': CONTRAST_GOAL,
                  'within_epochs': EPOCHS}}
    write_text(os.path.join(out, 'yardstick.json'), json.dumps(report, indent=1))
    return report


def format_result(r):
    """Return the benchmark's summary line, then the probe's report."""
    y = r['yardstick']
    contrast = r.get('plans', {}).get('contrast')
    head = (f'yardstick: {"PASSED" if y["passed"] else "not passed"} after {y["epochs"]} epochs '
            f'({y["seconds_per_epoch"]} s each): joint loss {y["joint_loss"]:.3g} (goal < '
            f'{JOINT_GOAL}, first below at epoch {y["first_epoch_below_goal"]}), plan contrast '
            f'{contrast} (goal >= {CONTRAST_GOAL})')
    n = r.get('new_scenes')
    if n:
        head += (f'\nnew scenes: {n["plans"]} plans executed, success {n["success"]:.2f}, joint '
                 f'MAE {n["joint_mae"]:.4f}, contrast {_f(n["contrast"])} (demos '
                 f'{_f(n["demo_contrast"])}); no model: mean trajectory '
                 f'{_f(n["baselines"]["mean_trajectory"])}, nearest training scene '
                 f'{_f(n["baselines"]["nearest_scene"])}')
    return head + '\n' + format_report(r)


def _f(value):
    return '-' if value is None else f'{value:.4f}'
