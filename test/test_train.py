"""Training: learning on a tiny set, checkpoints and resume, bad input, CLI, DDP."""

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from model_synth import NO_POINTERS, make_data as make_frames

from fep_language_robot.checkpoint import (export_checkpoint, load_checkpoint, read_checkpoint,
                                           resize_frames)
from fep_language_robot.core.language import parse
from fep_language_robot.model.config import ConfigError, load_config, resume_config
from fep_language_robot.model.network import Model
from fep_language_robot.train import read_resume, train
from fep_language_robot.training.checks import TrainError, check_data
from fep_language_robot.training.table import (additive_basis, init_table, project_pb,
                                               sentence_groups)

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / 'bags' / 'sample'
TINY = {'T': 5, 'vision_channels': [2, 4, 4], 'proprio_units': [16, 8, 8], 'd_dim': 8,
        'z_dim': 3, 'readout_hidden': 8, 'lang_units': 8, 'pb_dim': 4, 'batch_size': 3,
        'pb_noun_dims': 2,
        'num_threads': 1, **NO_POINTERS}


def make_data(*args, size=32, **kwargs):
    """Synthetic demos at the cpu preset's frame size (32 x 32)."""
    return make_frames(*args, size=size, **kwargs)


def metrics(out):
    with open(os.path.join(out, 'metrics.jsonl')) as f:
        return [json.loads(line) for line in f]


def fep(*args, timeout=300):
    return subprocess.run([sys.executable, '-m', 'fep_language_robot.cli', *map(str, args)],
                          cwd=ROOT, capture_output=True, text=True, timeout=timeout)


@pytest.mark.timeout(300)
def test_cpu_preset_overfits_four_sequences_and_separates_pbs(tmp_path):
    """The cpu preset learns 4 short sequences: errors fall 10x, each PB decodes its sentence."""
    cfg = load_config('cpu', {'T': 10, 'batch_size': 4, 'checkpoint_every': 1000,
                              'pointer_weight': 0.0})      # no scene cells in synthetic demos
    data = make_data(4, cfg.T)
    out = tmp_path / 'run'
    train(data, cfg, str(out), epochs=200, progress=False)
    rows = metrics(out)
    first, last = rows[0], rows[-1]
    assert last['vision'] < first['vision'] / 10, (first, last)
    assert last['joints'] < first['joints'] / 10, (first, last)
    assert last['language'] < first['language'] / 4, (first, last)
    # Each verb's free-running error is logged apart (grasp 1, move 2, put 1 sequence) and falls.
    for verb in ('grasp', 'move', 'put'):
        assert last[f'free_mae_{verb}'] < first[f'free_mae_{verb}'] / 2, (verb, first, last)
    assert not [k for k in last if k.startswith('free_mae_') and k[9:] not in
                ('grasp', 'move', 'put')], last
    model, cfg2, extras = load_checkpoint(str(out))
    pb = extras['table']['pb']
    with torch.no_grad():
        words = model.language(pb).argmax(-1)
    assert torch.equal(words, data.words)
    dist = torch.cdist(pb, pb) + 1e3 * torch.eye(4)
    assert dist.min() > 0.2, dist


@pytest.mark.timeout(120)
def test_resume_gives_the_weights_of_an_uninterrupted_run(tmp_path):
    data = make_data(6, 5, seed=1)
    # with a warm-up and a teacher-forcing curriculum, which follow the epoch on resume
    sched = dict(TINY, checkpoint_every=2, lr_warmup_epochs=2, obs_ratio_start=1.0,
                 obs_ratio_epochs=3, T_start=3, T_epochs=3)
    train(data, load_config('cpu', sched), str(tmp_path / 'full'), seed=3, epochs=4,
          progress=False)
    train(data, load_config('cpu', sched), str(tmp_path / 'cut'), seed=3, epochs=2,
          progress=False)
    # A run killed after epoch 3 leaves a metrics line beyond its last checkpoint (epoch 2).
    with open(tmp_path / 'cut' / 'metrics.jsonl', 'a') as f:
        f.write('{"epoch": 3, "vision": 1.0}\n{"epo')
    train(data, load_config('cpu', TINY), str(tmp_path / 'cut'), epochs=4, resume=True,
          progress=False)
    a = read_checkpoint(str(tmp_path / 'full'))
    b = read_checkpoint(str(tmp_path / 'cut'))
    assert a['epoch'] == b['epoch'] == 4
    for k in a['model']:
        assert torch.equal(a['model'][k], b['model'][k]), k
    for k in a['table']:
        assert torch.equal(a['table'][k], b['table'][k]), k
    ra, rb = metrics(tmp_path / 'full'), metrics(tmp_path / 'cut')
    assert [r['epoch'] for r in rb] == [1, 2, 3, 4]
    assert [r['total'] for r in ra] == [r['total'] for r in rb]
    assert [r['lr'] for r in ra] == pytest.approx([1e-3, 2e-3, 3e-3, 3e-3])
    assert [r['obs_ratio'] for r in ra] == pytest.approx([1.0, 2 / 3, 1 / 3, 0.0])
    assert [r['T'] for r in ra] == [3, 4, 4, 5]
    assert (tmp_path / 'cut' / 'loss_curves.png').stat().st_size > 1000


@pytest.mark.timeout(60)
def test_length_curriculum_trains_on_the_first_frames_only(tmp_path):
    # T_start 3 of T 5: the rollout runs 2 steps, so the posterior variables of steps 3-4 get no
    # gradient and keep their initial values while those of steps 1-2 move.
    data = make_data(3, 5)
    cfg = dict(TINY, T_start=3, T_epochs=10)
    train(data, load_config('cpu', cfg), str(tmp_path / 'a'), seed=0, epochs=1, progress=False)
    first = init_table(load_config('cpu', cfg), len(data), 0,
                       sentence_groups(data.sentences))['a_mu']
    a_mu = read_checkpoint(str(tmp_path / 'a'))['table']['a_mu']
    assert torch.equal(a_mu[:, 2:], first[:, 2:])
    assert (a_mu[:, :2] - first[:, :2]).abs().min() > 0
    assert metrics(tmp_path / 'a')[0]['T'] == 3
    with pytest.raises(ConfigError, match='T_start must be at least 2'):
        load_config('cpu', dict(TINY, T_start=1))
    assert load_config('cpu', dict(TINY, T_start=9, T_epochs=4)).T_at(0) == TINY['T']   # off


@pytest.mark.timeout(120)
def test_a_resumed_run_takes_a_new_step_size_schedule_and_nothing_else(tmp_path):
    """``--resume --set`` changes the schedule (a decaying tail from epoch 2), not the model."""
    data = make_data(3, 5)
    out = str(tmp_path / 'a')
    train(data, load_config('cpu', TINY), out, seed=0, epochs=2, progress=False)
    point = read_resume(out)
    with pytest.raises(ConfigError, match=r'--set z_dim: a resumed run keeps the configuration '
                                          r'of its checkpoint \(z_dim=3\)'):
        resume_config(point.cfg, ['z_dim=4', 'lr=0.01'])
    with pytest.raises(ConfigError, match='unknown key bogus'):
        resume_config(point.cfg, ['bogus=1'])
    same = resume_config(point.cfg, ['z_dim=3', 'T=5'])      # the command that started it
    assert same.to_dict() == point.cfg.to_dict()
    point.cfg = resume_config(point.cfg, ['lr=0.01', 'lr_schedule=cosine', 'lr_decay_start=2',
                                          'lr_min_ratio=0.1'])
    train(data, point.cfg, out, epochs=5, resume=point, progress=False)
    lrs = [r['lr'] for r in metrics(out)]
    assert lrs[:2] == pytest.approx([load_config('cpu', TINY).lr] * 2)   # the run before
    assert lrs[2:] == pytest.approx([0.01, 0.0055, 0.001])            # cosine over epochs 3-5
    assert read_resume(out).cfg.lr_schedule == 'cosine'               # kept by the checkpoint
    r = fep('train', '--bags', SAMPLE, '--out', out, '--resume', '--set', 'pb_dim=9', timeout=60)
    assert r.returncode == 2 and '--set pb_dim: a resumed run keeps' in r.stderr, r.stderr


@pytest.mark.timeout(60)
def test_task_curriculum_trains_the_first_verbs_only(tmp_path):
    # verbs_start 'grasp' for 2 epochs: the PBs of the other sentences keep their initial values
    # while those of grasp sentences move; from epoch 3 every sequence is trained.
    data = make_data(3, 5)
    verbs = [parse(s).verb for s in data.sentences]
    assert 'grasp' in verbs and set(verbs) != {'grasp'}
    cfg = dict(TINY, verbs_start='grasp', verbs_epochs=2)
    train(data, load_config('cpu', cfg), str(tmp_path / 'a'), seed=0, epochs=2, progress=False)
    first = init_table(load_config('cpu', cfg), len(data), 0,
                       sentence_groups(data.sentences))['pb']
    pb = read_checkpoint(str(tmp_path / 'a'))['table']['pb']
    grasp = torch.tensor([v == 'grasp' for v in verbs])
    assert torch.equal(pb[~grasp], first[~grasp])
    assert (pb[grasp] - first[grasp]).abs().amax(1).min() > 0
    train(data, load_config('cpu', cfg), str(tmp_path / 'a'), epochs=3, resume=True,
          progress=False)
    n = [r['sequences'] for r in metrics(tmp_path / 'a')]
    assert n == [int(grasp.sum())] * 2 + [len(data)]
    with pytest.raises(ConfigError, match="unknown verb 'jump'"):
        load_config('cpu', dict(TINY, verbs_start='grasp, jump'))
    with pytest.raises(TrainError, match='no training sequence has the verbs put on blue'):
        train(data, load_config('cpu', dict(cfg, verbs_start='put on blue')), str(tmp_path / 'b'),
              epochs=1, progress=False)
    assert not (tmp_path / 'b').exists()


def test_data_curriculum_trains_the_first_demos_of_each_sentence_first(tmp_path):
    # demos_start 1 for 1 epoch: the second sequences of the first two sentences (rows 4, 5)
    # keep their initial posterior variables while the first of each sentence move.
    data = make_data(6, 5)
    cfg = load_config('cpu', dict(TINY, demos_start=1, demos_epochs=1))
    assert (cfg.demos_at(0), cfg.demos_at(1)) == (1, None)
    train(data, cfg, str(tmp_path / 'a'), seed=0, epochs=1, progress=False)
    a_mu = read_checkpoint(str(tmp_path / 'a'))['table']['a_mu']
    assert torch.equal(a_mu[4:], torch.zeros_like(a_mu[4:]))
    assert a_mu[:4].flatten(1).abs().amax(1).min() > 0
    train(data, cfg, str(tmp_path / 'a'), epochs=2, resume=True, progress=False)
    assert [r['sequences'] for r in metrics(tmp_path / 'a')] == [4, 6]
    with pytest.raises(ConfigError, match='demos_start must be >= 0'):
        load_config('cpu', dict(TINY, demos_start=-1))


def test_demos_per_cell_keeps_the_first_demos_of_each_sentence():
    from fep_language_robot.splits import make_split
    from fep_language_robot.training.checks import select_split
    data = make_data(10, 3)                      # 4 sentences in turn: 3, 3, 2, 2 sequences
    kept, info = select_split(data, per_cell=2)
    assert [m['i'] for m in kept.meta] == list(range(8)) and info is None
    assert torch.equal(kept.frames, data.frames[:8])
    train = {t.sentence for t in make_split('A1', 0).train}
    kept, info = select_split(data, 'A1', 0, per_cell=1)
    assert kept.sentences == [s for s in data.sentences[:4] if s in train]
    assert info['group'] == 'A1' and info['demos_per_cell'] == 1
    assert 'demos_per_cell' not in select_split(data, 'A1', 0)[1]
    for bad in (0, -2, 1.5, True):
        with pytest.raises(TrainError, match='--demos-per-cell must be a whole number >= 1'):
            select_split(data, per_cell=bad)
    # Validation cells (A1 seed 0, 8 of them, "grasp red ." first) are set aside as well.
    kept, info = select_split(data, 'A1', 0, validation=8)
    assert 'grasp red .' in info['validation'] and 'grasp red .' not in kept.sentences
    assert len(info['validation']) == 8 and len(info['train']) == 24
    assert not set(info['validation']) & set(info['train'])
    with pytest.raises(TrainError, match='--validation needs a split'):
        select_split(data, validation=2)


@pytest.mark.timeout(60)
def test_checkpoint_holds_everything_and_loads_weights_only(tmp_path):
    data = make_data(3, 5)
    cfg = load_config('cpu', TINY)
    train(data, cfg, str(tmp_path / 'r'), epochs=1, progress=False, split={'group': 'A1'})
    ckpt = torch.load(tmp_path / 'r' / 'last.pt', weights_only=True)
    for key in ('config', 'model', 'table', 'optimizer', 'table_optimizer', 'joint_ranges',
                'vocab', 'sentences', 'words', 'epoch', 'rng', 'seed', 'split'):
        assert key in ckpt, key
    model, cfg2, extras = load_checkpoint(str(tmp_path / 'r' / 'last.pt'))
    assert cfg2.to_dict() == dict(cfg.to_dict(), epochs=1)
    assert extras['sentences'] == data.sentences and len(extras['vocab']) == 20
    assert torch.equal(extras['joint_ranges'], data.joint_ranges)
    assert extras['table']['a_mu'].shape == (3, 4, 3) and extras['split'] == {'group': 'A1'}
    assert not model.training
    with pytest.raises(ValueError, match='no checkpoint'):
        load_checkpoint(str(tmp_path / 'nothing'))
    (tmp_path / 'bad.pt').write_bytes(b'not a checkpoint')
    with pytest.raises(ValueError, match='not a readable checkpoint'):
        load_checkpoint(str(tmp_path / 'bad.pt'))


@pytest.mark.timeout(60)
def test_export_drops_optimiser_states_and_keeps_the_model(tmp_path):
    data = make_data(3, 5)
    train(data, load_config('cpu', TINY), str(tmp_path / 'r'), epochs=1, progress=False)
    out = export_checkpoint(str(tmp_path / 'r'), str(tmp_path / 'x' / 'ck.pt'))
    full, small = read_checkpoint(str(tmp_path / 'r')), read_checkpoint(out)
    assert small['optimizer'] is None and small['table_optimizer'] is None
    assert os.path.getsize(out) < os.path.getsize(tmp_path / 'r' / 'last.pt')
    for k, v in full['model'].items():
        assert torch.equal(small['model'][k], v), k
    assert torch.equal(small['table']['pb'], full['table']['pb'])
    load_checkpoint(out)
    # An export cannot be resumed from: the optimiser moments are gone.
    os.replace(out, tmp_path / 'r' / 'last.pt')
    with pytest.raises(TrainError, match='no optimiser state'):
        train(data, load_config('cpu', TINY), str(tmp_path / 'r'), epochs=2, resume=True,
              progress=False)


def smaller_frames(data, size):
    """The same sequences with frames shrunk to ``size`` (the loader's area resize)."""
    n, t = data.frames.shape[:2]
    small = torch.nn.functional.interpolate(data.frames.flatten(0, 1).float(), size=(size, size),
                                            mode='area').round().to(torch.uint8)
    return dataclasses.replace(data, frames=small.view(n, t, 3, size, size))


@pytest.mark.timeout(120)
def test_resize_carries_a_run_on_small_frames_over_to_larger_ones(tmp_path):
    """A run trained on 32 x 32 frames resumes on 64 x 64 (resized) with what it learned."""
    data = make_data(6, 5, seed=1, size=64)
    small = dict(TINY, image_size=32, glimpse_size=32, checkpoint_every=60)
    out = str(tmp_path / 'a')
    train(smaller_frames(data, 32), load_config('cpu', small), out, epochs=60, progress=False)
    r = fep('resize', out, tmp_path / 'b.pt', '--set', 'image_size=64', '--set',
            'glimpse_size=40', timeout=60)
    assert r.returncode == 0 and 'epoch 60, frames 64 x 64, glimpse 40' in r.stdout, r.stderr
    assert load_checkpoint(str(tmp_path / 'b.pt'))[1].glimpse_size == 40
    # The curriculum's switch: --resume with the new frame size resizes the run's checkpoint.
    point = read_resume(out, ['image_size=64', 'glimpse_size=40', 'lr=0.002'])
    assert (point.cfg.image_size, point.cfg.glimpse_size, point.cfg.lr) == (64, 40, 0.002)
    resumed = train(data, point.cfg, out, epochs=61, resume=point, progress=False)
    fresh = train(data, load_config('cpu', dict(TINY, image_size=64, glimpse_size=40)),
                  str(tmp_path / 'c'),
                  epochs=1, progress=False)
    # The first epoch on the larger frames starts from what the small ones taught.
    for k in ('vision', 'joints'):
        assert resumed[k] < 0.5 * fresh[k], (k, resumed, fresh)
    after = read_checkpoint(out)
    assert after['epoch'] == 61 and after['config']['image_size'] == 64
    assert [row['epoch'] for row in metrics(out)] == list(range(1, 62))

    r = fep('resize', out, tmp_path / 'b.pt', '--set', 'z_dim=4', timeout=60)
    assert r.returncode == 2 and 'fep resize changes only image_size and glimpse_size' in r.stderr
    with pytest.raises(ConfigError, match='--set z_dim: a resumed run keeps'):
        read_resume(out, ['image_size=32', 'glimpse_size=32', 'z_dim=4'])


def test_resize_keeps_the_input_a_scene_gives_the_associative_cell():
    """The top-map columns are resampled and scaled: a smooth map gives the same input."""
    ckpt = {'config': load_config('cpu', dict(TINY, image_size=32, glimpse_size=32)).to_dict(),
            'model': Model(load_config('cpu', dict(TINY, image_size=32, glimpse_size=32))
                           ).state_dict()}
    w = ckpt['model']['associative.input.weight']
    lead, ch = TINY['d_dim'] + TINY['z_dim'], TINY['vision_channels'][-1]
    y, x = torch.meshgrid(torch.arange(4.0), torch.arange(4.0), indexing='ij')
    ramps = torch.randn(w.shape[0], ch, 3, 1, 1)          # weights smooth over the map
    w[:, lead:lead + ch * 16] = (ramps[:, :, 0] + ramps[:, :, 1] * x + ramps[:, :, 2] * y
                                 ).flatten(1)
    new = resize_frames(ckpt, ['image_size=64', 'glimpse_size=40'])
    w2 = new['model']['associative.input.weight']
    assert w2.shape == (w.shape[0], w.shape[1] + ch * 9)
    maps = torch.randn(ch)                                 # a scene: one value a channel
    old_in = w[:, lead:lead + ch * 16] @ maps.repeat_interleave(16)
    new_in = w2[:, lead:lead + ch * 25] @ maps.repeat_interleave(25)
    assert torch.allclose(new_in, old_in, rtol=1e-4, atol=1e-4), (old_in, new_in)
    assert torch.equal(w2[:, :lead], w[:, :lead]) and torch.equal(w2[:, -8:], w[:, -8:])
    Model(load_config('cpu', dict(TINY, glimpse_size=40))).load_state_dict(new['model'])
    with pytest.raises(ConfigError, match='must stay even'):
        resize_frames(ckpt, {'glimpse_size': 38})


def test_bad_data_is_refused_before_writing(tmp_path):
    cfg = load_config('cpu', TINY)
    good = make_data(3, 5)
    bad = make_data(3, 5)
    bad.joints[1, 2, 3] = float('nan')
    with pytest.raises(TrainError, match=r'NaN .* sequence\(s\) \[1\]'):
        check_data(bad, cfg)
    with pytest.raises(TrainError, match='shorter than T = 5'):
        check_data(make_data(3, 4), cfg)
    with pytest.raises(TrainError, match='64x64'):
        check_data(make_data(3, 5, size=64), cfg)
    out = tmp_path / 'run'
    with pytest.raises(TrainError, match='NaN'):
        train(bad, cfg, str(out), epochs=1, progress=False)
    assert not out.exists()
    with pytest.raises(TrainError, match='no checkpoint'):
        train(good, cfg, str(out), epochs=1, resume=True, progress=False)
    assert not out.exists()
    train(good, cfg, str(out), epochs=1, progress=False)
    with pytest.raises(TrainError, match='already holds a run'):
        train(good, cfg, str(out), epochs=1, progress=False)


def renamed_bag(path, names):
    """The sample bag with its topics renamed (``names``: {old: new}), as another robot's."""
    from fep_sim_bridge import bags
    with bags.BagWriter(path, topics={}) as w:
        for m in bags.read_raw(SAMPLE):
            w.write_raw(names.get(m.topic, m.topic), m.t_ns, m.data, m.msgtype)
    return path


@pytest.mark.timeout(300)
def test_fep_train_on_bags_and_its_errors(tmp_path):
    out = tmp_path / 'run'
    small = ['--set', 'T=5', '--set', 'vision_channels=[2, 4, 4]', '--set', 'd_dim=8']
    names = {'/joint_states': '/arm/joints', '/camera/image_raw': '/cam/rgb',
             '/task/episode': '/ep'}
    other = renamed_bag(tmp_path / 'other', names)
    r = fep('train', '--preset', 'cpu', '--bags', other, '--split', 'D3', '--epochs', '1',
            *small, '--out', out, '--no-progress', '--joint-topic', '/arm/joints',
            '--image-topic', '/cam/rgb', '--episode-topic', '/ep')
    assert r.returncode == 0, r.stderr
    assert 'training on 3 sequences of 3 sentences (split D3, seed 0)' in r.stdout
    assert {p.name for p in out.iterdir()} == {'last.pt', 'metrics.jsonl', 'loss_curves.png'}
    _, cfg, extras = load_checkpoint(str(out))
    assert cfg.T == 5 and extras['split']['group'] == 'D3' and len(extras['sentences']) == 3
    # Unknown key, bag without the needed topics: exit 2, named problem, nothing written.
    r = fep('train', '--bags', SAMPLE, '--set', 'bogus=1', '--out', tmp_path / 'x')
    assert r.returncode == 2 and 'unknown key bogus' in r.stderr and not (tmp_path / 'x').exists()
    from fep_sim_bridge import bags
    with bags.BagWriter(tmp_path / 'nocam', topics={'/task/episode': 'std_msgs/msg/String'}) as w:
        w.write('/task/episode', 1, bags.string_msg('{"phase": "start"}'))
    r = fep('train', '--bags', tmp_path / 'nocam', '--out', tmp_path / 'y')
    assert r.returncode == 2 and 'missing topic' in r.stderr, r.stderr
    assert not (tmp_path / 'y').exists()
    # Without the topic options the renamed bag's topics are missing, named as such.
    r = fep('train', '--bags', other, '--out', tmp_path / 'y')
    assert r.returncode == 2 and 'missing topic(s) /joint_states' in r.stderr, r.stderr
    # fep inspect reads the renamed topics too.
    r = fep('inspect', other, '--json', '--joint-topic', '/arm/joints', '--image-topic',
            '/cam/rgb', '--episode-topic', '/ep')
    eps = json.loads(r.stdout)['episodes']
    assert len(eps) == 40 and all(e['frames'] == e['joint_states'] == 99 for e in eps)


@pytest.mark.timeout(120)
def test_fep_train_refuses_bad_numbers_and_used_folders(tmp_path):
    out = tmp_path / 'run'
    for args, message in ((['--epochs', '0'], '--epochs must be a whole number >= 1, got 0'),
                          (['--epochs', '-1'], '--epochs must be a whole number >= 1, got -1'),
                          (['--set', 'lr=-1'], 'lr must be > 0, got -1.0'),
                          (['--set', 'batch_size=0'], 'batch_size must be > 0, got 0'),
                          (['--set', 'tau=0'], 'tau must be >= 1')):
        r = fep('train', '--bags', SAMPLE, '--out', out, *args, timeout=60)
        assert r.returncode == 2 and message in r.stderr, (args, r.stderr)
        assert not out.exists(), args
    # A folder with a run's files but no checkpoint is not trained over without --resume.
    out.mkdir()
    (out / 'metrics.jsonl').write_text('')
    r = fep('train', '--bags', SAMPLE, '--out', out, timeout=60)
    assert r.returncode == 2 and 'already holds files (metrics.jsonl)' in r.stderr
    assert [p.name for p in out.iterdir()] == ['metrics.jsonl']
    cfg = load_config('cpu', TINY)
    with pytest.raises(TrainError, match='already holds files'):
        train(make_data(3, 5), cfg, str(out), epochs=1, progress=False)


@pytest.mark.timeout(120)
def test_model_info_and_bench_train():
    r = fep('model-info', '--preset', 'paper', '--json')
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert 21_000_000 < info['total_params'] < 22_000_000
    names = {layer['name'] for layer in info['layers']}
    assert {'vision.layers.0.conv_h', 'proprio.layers.0.gates', 'associative.input',
            'language.pb_in', 'proprio.attention.out'} <= names
    assert sum(layer['params'] for layer in info['layers']) == info['total_params']
    r = fep('model-info', '--preset', 'cpu', '--set', 'use_vwm1=false')
    ablation = [line for line in r.stdout.splitlines() if line.startswith('ablation: ')]
    assert r.returncode == 0 and ablation and 'use_vwm1 = False' in ablation[0]
    r = fep('bench', 'train', '--preset', 'cpu', '--batch', '2', '--steps', '1', '--set', 'T=6',
            '--set', 'T_start=3', '--set', 'T_epochs=2', '--json')
    assert r.returncode == 0, r.stderr
    bench = json.loads(r.stdout)
    assert bench['batch'] == 2 and bench['seconds_per_sequence'] > 0
    assert bench['T'] == 6              # whole sequences, not the length curriculum's first
    assert bench['peak_memory_mb'] > 0
    assert (bench['product_dtype'], bench['compile']) == ('float32', False)


@pytest.mark.timeout(240)
def test_ddp_two_processes_match_one_process(tmp_path):
    """torchrun with gloo and 2 CPU processes gives the loss curve of one process."""
    worker = str(ROOT / 'test' / 'model_ddp_worker.py')
    env = dict(os.environ, OMP_NUM_THREADS='1')
    single = subprocess.run([sys.executable, worker, str(tmp_path / 'one')], cwd=ROOT, env=env,
                            capture_output=True, text=True, timeout=120)
    assert single.returncode == 0, single.stderr
    ddp = subprocess.run([sys.executable, '-m', 'torch.distributed.run', '--standalone',
                          '--nproc_per_node', '2', worker, str(tmp_path / 'two')], cwd=ROOT,
                         env=env, capture_output=True, text=True, timeout=180)
    assert ddp.returncode == 0, ddp.stderr[-3000:]
    one, two = metrics(tmp_path / 'one'), metrics(tmp_path / 'two')
    assert len(one) == len(two) == 3
    for a, b in zip(one, two):
        for k in ('vision', 'joints', 'language', 'binding', 'kl', 'total'):
            assert b[k] == pytest.approx(a[k], rel=1e-3, abs=1e-5), (k, a, b)
    wa = read_checkpoint(str(tmp_path / 'one'))
    wb = read_checkpoint(str(tmp_path / 'two'))
    for k in wa['model']:
        assert torch.allclose(wa['model'][k], wb['model'][k], atol=1e-4), k
    assert torch.allclose(wa['table']['pb'], wb['table']['pb'], atol=1e-4)


@pytest.mark.timeout(120)
def test_one_pb_per_sentence_stays_tied_and_apart(tmp_path):
    """pb_per_sentence: the sequences of a sentence share one PB row through training."""
    from fep_language_robot.training.table import sentence_groups, tie_pb_grads
    data = make_data(6, 5, seed=2, sentences=('grasp red .', 'grasp blue .'))
    cfg = load_config('cpu', dict(TINY, pb_per_sentence=True, pb_init_std=1.0, batch_size=2))
    train(data, cfg, str(tmp_path / 'run'), epochs=3, progress=False)
    pb = read_checkpoint(str(tmp_path / 'run'))['table']['pb']
    assert torch.equal(pb[0], pb[2]) and torch.equal(pb[0], pb[4])
    assert torch.equal(pb[1], pb[3]) and torch.equal(pb[1], pb[5])
    assert (pb[0] - pb[1]).abs().max() > 0.1
    # The gradient of a batch's sequences is summed per sentence and given to all its rows.
    groups = sentence_groups(['a', 'b', 'a', 'c', 'a'])
    assert groups.tolist() == [0, 1, 0, 2, 0]
    rows, grads = tie_pb_grads(groups, torch.tensor([0, 2, 1]),
                               torch.tensor([[1.0], [2.0], [5.0]]))
    got = dict(zip(rows.tolist(), grads[:, 0].tolist()))
    assert got == {0: 3.0, 2: 3.0, 4: 3.0, 1: 5.0}


FOUR_CELLS = ('grasp red .', 'grasp blue .', 'move red left .', 'move blue left .')


@pytest.mark.timeout(120)
def test_additive_pbs_stay_a_verb_part_plus_a_noun_part(tmp_path):
    """pb_additive: the trained PBs stay V[verb] + N[noun] (a constraint on a 2 x 2 grid)."""
    big = make_data(8, 5, seed=4, sentences=FOUR_CELLS)
    cfg = load_config('cpu', dict(TINY, pb_additive=True, pb_init_std=1.0, batch_size=2))
    train(big, cfg, str(tmp_path / 'four'), epochs=2, progress=False)
    pb = read_checkpoint(str(tmp_path / 'four'))['table']['pb'][:4]
    # with four cells the additive structure is a constraint: PB(mr) - PB(gr) = PB(mb) - PB(gb)
    assert torch.allclose(pb[2] - pb[0], pb[3] - pb[1], atol=1e-5)
    assert torch.allclose(read_checkpoint(str(tmp_path / 'four'))['table']['pb'][4:], pb,
                          atol=1e-5)      # one PB per sentence, whatever pb_per_sentence
    cfg0 = load_config('cpu', dict(TINY, pb_additive=False, pb_noun_dims=0, pb_init_std=1.0,
                                   drive_blocks='all', batch_size=2))
    train(big, cfg0, str(tmp_path / 'free'), epochs=2, progress=False)
    pb0 = read_checkpoint(str(tmp_path / 'free'))['table']['pb'][:4]
    assert not torch.allclose(pb0[2] - pb0[0], pb0[3] - pb0[1], atol=1e-2)


@pytest.mark.timeout(120)
def test_pb_noun_dims_keep_the_verb_and_the_noun_on_their_own_dims(tmp_path):
    """pb_noun_dims 2: the first two dims carry the verb alone, the last two the noun alone."""
    big = make_data(8, 5, seed=4, sentences=FOUR_CELLS)
    cfg2 = load_config('cpu', dict(TINY, pb_additive=True, pb_noun_dims=2, pb_init_std=1.0,
                                   batch_size=2))
    train(big, cfg2, str(tmp_path / 'blocks'), epochs=2, progress=False)
    pb2 = read_checkpoint(str(tmp_path / 'blocks'))['table']['pb'][:4]  # gr, gb, mr, mb
    assert torch.allclose(pb2[0, :2], pb2[1, :2], atol=1e-5)          # grasp
    assert torch.allclose(pb2[2, :2], pb2[3, :2], atol=1e-5)          # move left
    assert torch.allclose(pb2[0, 2:], pb2[2, 2:], atol=1e-5)          # red
    assert torch.allclose(pb2[1, 2:], pb2[3, 2:], atol=1e-5)          # blue
    assert (pb2[0] - pb2[3]).abs().min() > 1e-3                      # and they differ


def test_pb_blocks_are_the_nearest_word_wise_pbs():
    """project_pb with noun dims: each block the mean of its word's rows; idempotent."""
    sentences = ['grasp red .', 'grasp blue .', 'move red left .', 'move blue left .',
                 'grasp red .', 'move red left .']
    basis = additive_basis(sentences, noun_dims=2)
    table = {'pb': torch.randn(6, 5, generator=torch.Generator().manual_seed(0))}
    before = table['pb'].clone()
    project_pb(table, basis)
    pb = table['pb']
    grasp = before[[0, 1, 4], :3].mean(0)
    assert torch.allclose(pb[[0, 1, 4], :3], grasp.expand(3, 3), atol=1e-5)
    blue = before[[1, 3], 3:].mean(0)
    assert torch.allclose(pb[[1, 3], 3:], blue.expand(2, 2), atol=1e-5)
    again = {'pb': pb.clone()}
    project_pb(again, basis)
    assert torch.allclose(again['pb'], pb, atol=1e-5)
    with pytest.raises(ConfigError, match='fewer dims than pb_dim'):
        load_config('cpu', {'pb_additive': True, 'pb_dim': 4, 'pb_noun_dims': 4})
    with pytest.raises(ConfigError, match='pb_noun_dims 2 needs pb_additive'):
        load_config('cpu', {'pb_additive': False, 'pb_noun_dims': 2})


@pytest.mark.timeout(120)
def test_fixed_scene_keypoints_keep_their_random_weights(tmp_path):
    data = make_data(4, 5, seed=5)
    for fixed in (False, True):
        cfg = load_config('cpu', dict(TINY, scene_keypoints=2, scene_fixed=fixed))
        train(data, cfg, str(tmp_path / str(fixed)), epochs=2, progress=False)
        torch.manual_seed(0)
        start = Model(cfg).state_dict()
        end = read_checkpoint(str(tmp_path / str(fixed)))['model']
        moved = {k: not torch.equal(start[k], end[k]) for k in end}
        assert moved['proprio.layers.0.gates.weight']
        assert moved['scene.conv1.weight'] != fixed and moved['scene.log_temp'] != fixed


@pytest.mark.timeout(60)
def test_checkpoint_errors_say_why_in_our_words(tmp_path):
    import argparse
    shipped = (ROOT / 'fep_language_robot' / 'pretrained' / 'checkpoint.pt').read_bytes()
    torch.save({'format': 1, 'args': argparse.Namespace(lr=1)}, tmp_path / 'pickled.pt')
    files = {'empty.pt': b'', 'random.pt': bytes(range(256)) * 8,
             'cut.pt': shipped[:len(shipped) // 2],
             'pickled.pt': (tmp_path / 'pickled.pt').read_bytes()}
    reasons = {'empty.pt': 'the file is empty (0 bytes',
               'random.pt': 'it is not a torch checkpoint (those are zip archives',
               'cut.pt': 'the archive is incomplete or corrupt',
               'pickled.pt': 'it holds pickled Python objects, not only tensors and plain data '
                             '(argparse.Namespace)'}
    for name, data in files.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(ValueError) as e:
            read_checkpoint(str(tmp_path / name))
        text = str(e.value)
        assert reasons[name] in text, text
        assert 'weights_only' not in text and 'PyTorch' not in text, text
