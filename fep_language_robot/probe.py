"""``fep probe``: measure whether a trained model uses its latent variables and its sentence.

A falling training loss does not say whether planning can work.  The probe measures, for a
checkpoint and demos (its training data or others), what planning needs:

- ``train_regime`` / ``free``: joint MAE (normalised joints) and visual MSE (pixels in [0, 1]) of
  the rollout with the trained latents (posterior means), fed the observations as in training
  (``obs_ratio`` of the checkpoint) and generating from frame 0 only (the planner's regime);
  ``free_by_action``: the free joint MAE of each action's sequences (grasp, move, put), which
  tells an action still at its mean trajectory from the others;
- ``sensitivity``: how much the generated joints move (mean absolute difference) when A is set
  to zero (the prior's start) or when PB is replaced by the PB of another sentence;
- ``spread``: the spread of generated trajectories across the scenes of one sentence and across
  the sentences of one scene, as a fraction of the demos' same spread;
- ``language``: the share of training PBs that decode to their sentence, and of PB-tildes (mean
  over the steps of the free rollout) whose nearest training PB belongs to the right sentence;
- ``kl_nats``: KL(posterior || prior) per sequence, summed over steps and units, unweighted;
- ``plans`` (``plan_scenes`` > 0): the planner run on every sentence of scenes that several
  sentences share; ``contrast`` is the mean absolute difference between the plans of two
  different sentences of one scene, ``error`` their joint MAE against the scene's own demos.

Trained latents exist only for sequences of the checkpoint's training table (matched by
sentence, seed, grid and start time); for other demos those measures are absent.
"""

import itertools
import json

import numpy as np
import torch

from fep_language_robot.checkpoint import load_checkpoint
from fep_language_robot.core.joints import denormalise, normalise
from fep_language_robot.core.language import decode, parse
from fep_language_robot.inference import Planner
from fep_language_robot.model import loss as L
from fep_language_robot.model.network import to_model_frames

BATCH = 20


def _key(meta, sentence):
    """Identify a demo across loads: its sentence, scene seed, grid and start time."""
    return (sentence, meta.get('seed'), meta.get('grid'), meta.get('t_start_ns'))


def _scene(meta):
    """Identify a demo's initial scene: seed, grid and the cubes' cells."""
    return (meta.get('seed'), meta.get('grid'), json.dumps(meta.get('cells'), sort_keys=True))


def match_table(extras, data):
    """Return the table row of each sequence of ``data`` (-1 where it was not trained on)."""
    rows = {_key(m, s): i for i, (m, s) in enumerate(zip(extras['meta'], extras['sentences']))}
    return np.array([rows.get(_key(m, s), -1) for m, s in zip(data.meta, data.sentences)])


@torch.no_grad()
def generate(model, a_mu, a_sigma, pb, frames, joints, obs_ratio=0.0, free=True):
    """Roll out in batches with posterior means; return (joints, frames in [0, 1], rollouts)."""
    outs_j, outs_f, pbt, kls = [], [], [], []
    for s in range(0, len(a_mu), BATCH):
        sl = slice(s, s + BATCH)
        x = to_model_frames(frames[sl])
        j = joints[sl]
        if free:
            x, j = x[:, :1], j[:, :1]
        out = model.rollout(a_mu[sl], a_sigma[sl], pb[sl], x, j, obs_ratio=obs_ratio,
                            sample=False)
        outs_j.append(out.joints)
        outs_f.append((out.frames + 1.0) * 0.5)
        pbt.append(out.pb_tilde.mean(1))
        kls.append(L.gaussian_kl(out.mu_q, out.sigma_q, out.mu_p, out.sigma_p).sum((1, 2)))
    return (torch.cat(outs_j), torch.cat(outs_f), torch.cat(pbt), torch.cat(kls))


def errors(gen_j, gen_f, data):
    """Return {joint_mae, visual_mse} of generated steps 1..S against the demos."""
    target_j = data.joints[:, 1:]
    target_f = data.frames[:, 1:].float() / 255.0
    return {'joint_mae': _sig((gen_j - target_j).abs().mean()),
            'visual_mse': _sig((gen_f - target_f).pow(2).mean())}


def spread(traj, groups):
    """Return the mean over groups of the per-instant std across a group's trajectories."""
    vals = [traj[idx].std(0).mean() for idx in groups if len(idx) > 1]
    return float(torch.stack(vals).mean()) if vals else None


def _ratio(a, b):
    """Return a / b, or None when either is missing or b is zero."""
    return None if a is None or not b else _sig(a / b)


def _sig(x):
    """Return ``x`` as a float rounded to 4 significant digits (exact zeros stay zero)."""
    return float(f'{float(x):.4g}')


def probe(checkpoint, data, plan_scenes=2, iterations=50, samples=5, seed=0, planner=None):
    """Return the probe's measures (a dict, see the module doc) for a checkpoint and demos.

    Runs on one CPU thread (on a shared CPU more threads are much slower, see inference.py).
    """
    torch.set_num_threads(1)
    model, cfg, extras = load_checkpoint(checkpoint)
    model.requires_grad_(False)
    rows = match_table(extras, data)
    report = {'checkpoint': str(checkpoint), 'epoch': extras['epoch'], 'sequences': len(data),
              'sentences': len(set(data.sentences)), 'trained_sequences': int((rows >= 0).sum())}
    by_sentence, by_scene = {}, {}
    for i, (m, s) in enumerate(zip(data.meta, data.sentences)):
        by_sentence.setdefault(s, []).append(i)
        by_scene.setdefault(_scene(m), []).append(i)
    demo = data.joints[:, 1:]
    sentence_groups = list(by_sentence.values())
    scene_groups = [g for g in by_scene.values() if len({data.sentences[i] for i in g}) > 1]
    report['spread_demos'] = {'across_scenes': spread(demo, sentence_groups),
                              'across_sentences': spread(demo, scene_groups)}

    table = extras['table']
    pbs = table['pb']
    words = model.language(pbs).argmax(-1)
    decoded = []
    for w in words:
        try:
            decoded.append(decode(w.tolist()).sentence)
        except ValueError:
            decoded.append(None)
    report['language'] = {'pb_decodes': _sig(np.mean(
        [d == s for d, s in zip(decoded, extras['sentences'])]))}

    trained = np.nonzero(rows >= 0)[0]
    if len(trained):
        sub = data.subset(trained.tolist())
        r = torch.as_tensor(rows[trained])
        a_mu, a_sigma, pb = table['a_mu'][r], table['a_sigma'][r], pbs[r]
        tj, tf, _, _ = generate(model, a_mu, a_sigma, pb, sub.frames, sub.joints,
                                cfg.obs_ratio, free=False)
        fj, ff, pbt, kl = generate(model, a_mu, a_sigma, pb, sub.frames, sub.joints)
        report['train_regime'] = errors(tj, tf, sub)
        report['free'] = errors(fj, ff, sub)
        by_action = {}
        for i, s in enumerate(sub.sentences):
            by_action.setdefault(parse(s).action, []).append(i)
        report['free_by_action'] = {a: _sig((fj[idx] - sub.joints[idx, 1:]).abs().mean())
                                    for a, idx in sorted(by_action.items())}
        report['kl_nats'] = _sig(kl.mean())
        zj = generate(model, torch.zeros_like(a_mu), a_sigma, pb, sub.frames, sub.joints)[0]
        # PB of another sentence: the next sequence (in table order) of a different sentence.
        other = []
        for i, s in enumerate(sub.sentences):
            j = next((k for k in itertools.chain(range(i + 1, len(sub)), range(i))
                      if sub.sentences[k] != s), i)
            other.append(j)
        oj = generate(model, a_mu, a_sigma, pb[other], sub.frames, sub.joints)[0]
        report['sensitivity'] = {'a_to_zero': _sig((zj - fj).abs().mean()),
                                 'pb_of_other_sentence': _sig((oj - fj).abs().mean())}
        s_groups = {}
        c_groups = {}
        for i, (m, s) in enumerate(zip(sub.meta, sub.sentences)):
            s_groups.setdefault(s, []).append(i)
            c_groups.setdefault(_scene(m), []).append(i)
        c_groups = [g for g in c_groups.values() if len({sub.sentences[i] for i in g}) > 1]
        sd = {'across_scenes': spread(sub.joints[:, 1:], list(s_groups.values())),
              'across_sentences': spread(sub.joints[:, 1:], c_groups)}
        sg = {'across_scenes': spread(fj, list(s_groups.values())),
              'across_sentences': spread(fj, c_groups)}
        report['spread_free'] = {k: _ratio(sg[k], sd[k]) for k in sg}
        dist = torch.cdist(pbt, pbs)
        nearest = [extras['sentences'][int(k)] for k in dist.argmin(1)]
        report['language']['pb_tilde_nearest'] = _sig(np.mean(
            [n == s for n, s in zip(nearest, sub.sentences)]))

    if plan_scenes > 0 and scene_groups:
        report['plans'] = plan_contrast(checkpoint, data, scene_groups[:plan_scenes],
                                        iterations, samples, seed, planner)
    return report


def plan_contrast(checkpoint, data, scenes, iterations, samples, seed, planner=None):
    """Plan every sentence of each scene from its first frame; return contrast and error."""
    if planner is None:
        planner = Planner(checkpoint, iterations=iterations, samples=samples, seed=seed)
    idx = [i for g in scenes for i in g]
    ranges = data.joint_ranges.double().numpy()
    frames0 = data.frames[idx, 0].permute(0, 2, 3, 1).numpy()
    joints0 = denormalise(data.joints[idx, 0].double().numpy(), ranges)
    plans = planner.plan([data.sentences[i] for i in idx], frames0, joints0)
    norm = {i: torch.as_tensor(normalise(p.joints, planner.joint_ranges), dtype=torch.float32)
            for i, p in zip(idx, plans)}
    diffs, errs = [], []
    for g in scenes:
        for a, b in itertools.combinations(g, 2):
            if data.sentences[a] != data.sentences[b]:
                diffs.append(float((norm[a][1:] - norm[b][1:]).abs().mean()))
        for i in g:
            errs.append(float((norm[i][1:] - data.joints[i, 1:]).abs().mean()))
    return {'scenes': len(scenes), 'plans': len(idx), 'contrast': _sig(np.mean(diffs)),
            'joint_mae': _sig(np.mean(errs)),
            'demo_contrast': _sig(np.mean([
                float((data.joints[a, 1:] - data.joints[b, 1:]).abs().mean())
                for g in scenes for a, b in itertools.combinations(g, 2)
                if data.sentences[a] != data.sentences[b]])),
            'seconds': _sig(plans[0].seconds)}


def baselines(train, test):
    """Return the joint MAE on ``test`` demos of two plans that need no model.

    ``mean_trajectory``: the mean training demo of the same sentence (ignores the scene);
    ``nearest_scene``: the training demo of the same sentence whose frame 0 is nearest (pixel
    MSE): a lookup of the training scenes.  A model that generalises beats both.  ``test``'s
    joints must be normalised with ``train``'s ranges; sentences missing from ``train`` are left
    out.
    """
    means, near = [], []
    for i, s in enumerate(test.sentences):
        idx = [k for k, x in enumerate(train.sentences) if x == s]
        if not idx:
            continue
        target = test.joints[i, 1:]
        means.append(float((train.joints[idx, 1:].mean(0) - target).abs().mean()))
        d = (train.frames[idx, 0].float() - test.frames[i, 0].float()).pow(2).mean((1, 2, 3))
        near.append(float((train.joints[idx[int(d.argmin())], 1:] - target).abs().mean()))
    return {'mean_trajectory': _sig(np.mean(means)) if means else None,
            'nearest_scene': _sig(np.mean(near)) if near else None}


def format_report(r):
    """Return the probe's report as text lines."""
    def f(v):
        return '-' if v is None else (f'{v:.4g}' if isinstance(v, float) else str(v))
    lines = [f'{r["checkpoint"]} (epoch {r["epoch"]}): {r["sequences"]} demos of '
             f'{r["sentences"]} sentences, {r["trained_sequences"]} of them trained on']
    for name in ('train_regime', 'free'):
        if name in r:
            lines.append(f'  {name:<13} joint MAE {f(r[name]["joint_mae"])}, visual MSE '
                         f'{f(r[name]["visual_mse"])}')
    if 'free_by_action' in r:
        lines.append('  free by action joint MAE ' + ', '.join(
            f'{a} {f(v)}' for a, v in r['free_by_action'].items()))
    if 'sensitivity' in r:
        s = r['sensitivity']
        lines.append(f'  sensitivity   A -> 0: {f(s["a_to_zero"])}, PB of another sentence: '
                     f'{f(s["pb_of_other_sentence"])} (mean |d joints|)')
    if 'spread_free' in r:
        s = r['spread_free']
        lines.append(f'  spread        across scenes {f(s["across_scenes"])}, across sentences '
                     f'{f(s["across_sentences"])} (of the demos\')')
    lang = r['language']
    lines.append(f'  language      PBs decoding their sentence {f(lang["pb_decodes"])}, '
                 f'PB-tilde nearest right {f(lang.get("pb_tilde_nearest"))}')
    if 'kl_nats' in r:
        lines.append(f'  KL            {f(r["kl_nats"])} nats per sequence')
    if 'plans' in r:
        p = r['plans']
        lines.append(f'  plans         {p["plans"]} plans in {p["scenes"]} shared scenes: '
                     f'contrast '
                     f'{f(p["contrast"])} (demos {f(p["demo_contrast"])}), joint MAE '
                     f'{f(p["joint_mae"])}, {f(p["seconds"])} s')
    return '\n'.join(lines)
