"""fep probe: a model whose latents are cut off and one that uses them are told apart."""

import pytest
import torch

from model_synth import NO_POINTERS, make_data

from fep_language_robot.checkpoint import atomic_save, make_checkpoint
from fep_language_robot.model.config import load_config
from fep_language_robot.model.network import Model
from fep_language_robot.probe import format_report, probe
from fep_language_robot.training.table import init_table

TINY = {**NO_POINTERS, 'T': 8, 'vision_channels': [2, 4, 4], 'proprio_units': [16, 8, 8],
        'd_dim': 8, 'z_dim': 3, 'readout_hidden': 8, 'lang_units': 8, 'pb_dim': 4,
        'pb_noun_dims': 2, 'image_size': 64, 'glimpse_size': 40,
        'num_threads': 1, 'pb_drive': True, 'obs_ratio': 0.0, 'use_attention': True,
        'keypoints': False, 'keypoints_only': False, 'pb_init_std': 0.1}


def shared_data():
    """Four demos: two scenes, each demonstrated with two sentences."""
    data = make_data(4, TINY['T'], sentences=('grasp red .', 'move blue left .'))
    data.meta = [{'seed': i // 2, 'grid': 'train', 'cells': {'red': [i // 2, 0]},
                  't_start_ns': i} for i in range(4)]
    for a, b in ((1, 0), (3, 2)):     # the same first observation within a scene
        data.frames[a, 0] = data.frames[b, 0]
        data.joints[a, 0] = data.joints[b, 0]
    return data


def checkpoint(tmp_path, live):
    cfg = load_config('cpu', TINY)
    torch.manual_seed(0)
    model = Model(cfg)
    data = shared_data()
    table = init_table(cfg, len(data), seed=0)
    with torch.no_grad():
        z_cols = slice(cfg.d_dim, cfg.d_dim + cfg.z_dim)  # input order: a, z, vision, proprio
        if live:
            for m in model.task.modules():
                if isinstance(m, torch.nn.Linear):
                    m.weight.mul_(20.0)
            model.associative.input.weight[:, z_cols].mul_(50.0)
            table['a_mu'].normal_(0.0, 2.0)
        else:
            for p in model.task.parameters():
                p.zero_()
            model.associative.input.weight[:, z_cols].zero_()
    ck = make_checkpoint(cfg, model, table, data.joint_ranges, data.sentences, data.words,
                         epoch=1, seed=0, meta=data.meta)
    path = tmp_path / ('live.pt' if live else 'dead.pt')
    atomic_save(ck, path)
    return path, data


def test_probe_tells_a_dead_latent_from_a_live_one(tmp_path):
    dead_path, data = checkpoint(tmp_path, live=False)
    live_path, _ = checkpoint(tmp_path, live=True)
    dead = probe(dead_path, data, plan_scenes=2, iterations=10, samples=1)
    live = probe(live_path, data, plan_scenes=2, iterations=10, samples=1)
    assert dead['trained_sequences'] == live['trained_sequences'] == 4
    # A dead path leaves only float rounding: the same rollout computed in another batch row
    # or order differs by a few float32 ulps of joints of order 1 (measured: 0 to 3e-9 for the
    # contrast, 1.5e-8 for the spread, depending on the CPU's kernels), so NOISE = 1e-6 is far
    # above any rounding and far below what the live model gives (7e-5 .. 0.12 measured;
    # its weights are set by hand here, not trained, so they are the same on every CPU).
    NOISE = 1e-6
    assert all(v < NOISE for v in dead['sensitivity'].values()), dead['sensitivity']
    assert live['sensitivity']['a_to_zero'] > 10 * NOISE, live['sensitivity']
    assert live['sensitivity']['pb_of_other_sentence'] > 1e-3, live['sensitivity']
    # Plans of two sentences from one scene: identical without a path from PB and A.
    assert dead['plans']['contrast'] < NOISE and dead['plans']['plans'] == 4
    assert live['plans']['contrast'] > 100 * NOISE
    assert dead['spread_free']['across_sentences'] < NOISE
    assert live['spread_free']['across_sentences'] > 1000 * NOISE
    assert live['kl_nats'] > dead['kl_nats'] >= 0.0
    # The training regime and generation from frame 0 agree when nothing is mixed in.
    assert abs(live['train_regime']['joint_mae'] - live['free']['joint_mae']) < 1e-6
    # Per action: one number per action of the data, whose mean over the (here equally
    # many) sequences of each action is the overall error.
    acts = live['free_by_action']
    n = {a: sum(s.split()[0] == a for s in data.sentences) for a in acts}
    assert set(acts) == {'grasp', 'move'} and abs(acts['grasp'] - acts['move']) > 1e-4
    overall = sum(acts[a] * n[a] for a in acts) / sum(n.values())
    assert abs(overall - live['free']['joint_mae']) < 1e-3 * live['free']['joint_mae']
    text = format_report(live)
    assert 'sensitivity' in text and 'contrast' in text and 'free by action' in text


def test_probe_of_demos_not_in_the_table_measures_plans_only(tmp_path):
    path, data = checkpoint(tmp_path, live=True)
    for m in data.meta:
        m['t_start_ns'] += 100   # other recordings of the same scenes
    r = probe(path, data, plan_scenes=1, iterations=1, samples=1)
    assert r['trained_sequences'] == 0
    assert 'free' not in r and 'sensitivity' not in r
    assert r['plans']['plans'] == 2


def test_baselines_mean_trajectory_and_nearest_scene():
    from fep_language_robot.probe import baselines
    train = make_data(4, TINY['T'], sentences=('grasp red .', 'grasp blue .'))
    red = [i for i, s in enumerate(train.sentences) if s == 'grasp red .']
    test = train.subset([red[0]])
    # The demo itself is its nearest scene (error 0); the mean of the red demos is not (> 0).
    b = baselines(train, test)
    assert b['nearest_scene'] == 0.0
    expected = (train.joints[red, 1:].mean(0) - test.joints[0, 1:]).abs().mean()
    assert b['mean_trajectory'] == pytest.approx(float(expected), rel=1e-3) and expected > 0
    blue_only = train.subset([i for i in range(4) if i not in red])
    assert baselines(blue_only, test) == {'mean_trajectory': None, 'nearest_scene': None}
