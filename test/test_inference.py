"""Planner and Describer on a tiny model trained here; fep evaluate and fep bench plan.

The model (T = 10, a few hundred units) is trained once per module for about 10 s on synthetic
sequences of two distinct sentences (``model_synth``); ``fep evaluate`` runs on its checkpoint
in the simulator.
"""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from fep_language_robot.checkpoint import CheckpointError
from fep_language_robot.core.joints import JOINT_LIMITS, JOINT_NAMES, denormalise
from fep_language_robot.inference import Describer, Planner, default_checkpoint
from fep_language_robot.core.language import SentenceError, VOCAB

sys.path.insert(0, str(Path(__file__).resolve().parent))
from model_synth import make_data  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
T = 10
SENTENCES = ('grasp red .', 'move green left .')
TINY = {'T': T, 'vision_channels': [4, 8, 8], 'proprio_units': [16, 16, 8],
        'readout_hidden': 16, 'd_dim': 16, 'z_dim': 2, 'lang_units': 8, 'pb_dim': 2,
        'epochs': 60, 'batch_size': 4, 'checkpoint_every': 1000, 'lr': 1e-2, 'lr_table': 1e-1,
        'num_threads': 1}
FAST = dict(iterations=4, samples=2, device='cpu')


@pytest.fixture(scope='module')
def trained(tmp_path_factory):
    """Return (checkpoint path, training data): a tiny model trained on two sentences."""
    from fep_language_robot.model.config import load_config
    from fep_language_robot.train import train
    out = tmp_path_factory.mktemp('inference') / 'run'
    data = make_data(4, T, seed=0, sentences=SENTENCES)
    train(data, load_config('paper', TINY), out, seed=0, progress=False, log=lambda *a: None)
    return str(out / 'last.pt'), data


def first_observation(data, size=80):
    """Return frames0 (B, size, size, 3) uint8 and joints0 (B, J) radians of the data."""
    import cv2
    frames = data.frames[:, 0].permute(0, 2, 3, 1).numpy()
    frames = np.stack([cv2.resize(f, (size, size)) for f in frames])
    q = denormalise(data.joints[:, 0].double().numpy(), data.joint_ranges.double().numpy())
    return frames, q


@pytest.mark.timeout(120)
def test_plan_shapes_ranges_and_start(trained):
    path, data = trained
    planner = Planner(path, **FAST)
    frames0, q0 = first_observation(data)
    plans = planner.plan(list(SENTENCES), frames0[:2], q0[:2])
    ranges = data.joint_ranges.double().numpy()
    lo = np.maximum(ranges[:, 0], JOINT_LIMITS[:, 0])
    hi = np.minimum(ranges[:, 1], JOINT_LIMITS[:, 1])
    assert planner.joint_names == JOINT_NAMES and planner.T == T and planner.image_size == 64
    for plan, goal, f0, start in zip(plans, SENTENCES, frames0, q0):
        assert plan.sentence == goal
        assert plan.joints.shape == (T, len(JOINT_NAMES)) and plan.joints.dtype == np.float64
        assert plan.frames.shape == (T, 64, 64, 3) and plan.frames.dtype == np.uint8
        np.testing.assert_array_equal(plan.joints[0], start)
        assert np.all(plan.joints[1:] >= lo - 1e-9) and np.all(plan.joints[1:] <= hi + 1e-9)
        # Frame 0 is the observation, resized as the loader does.
        import cv2
        np.testing.assert_array_equal(plan.frames[0], cv2.resize(f0, (64, 64),
                                                                 interpolation=cv2.INTER_AREA))
        assert plan.dt == pytest.approx(0.1) and plan.iterations == FAST['iterations']
        assert set(plan.terms) == {'language', 'binding', 'kl'}
        assert plan.loss == pytest.approx(sum(plan.terms.values()), rel=1e-5)


@pytest.mark.timeout(120)
def test_planning_sees_only_the_first_observation(trained):
    """Every rollout of a plan gets exactly one observed frame and joint state per row."""
    path, data = trained
    planner = Planner(path, **FAST)
    seen = []
    rollout = planner.model.rollout

    def spy(a_mu, a_sigma, pb, frames, joints, *args, **kwargs):
        seen.append((frames.shape[1], joints.shape[1], kwargs.get('obs_ratio')))
        return rollout(a_mu, a_sigma, pb, frames, joints, *args, **kwargs)
    planner.model.rollout = spy
    frames0, q0 = first_observation(data)
    planner.plan([SENTENCES[0]], frames0[:1], q0[:1])
    # 3 posterior-mean rollouts of the start, every iteration, then the final plan.
    assert len(seen) == 3 + FAST['iterations'] + 1
    assert all(k_f == 1 and k_j == 1 for k_f, k_j, _ in seen)
    with pytest.raises(ValueError, match='frames0'):   # a whole sequence is refused
        planner.plan([SENTENCES[0]], data.frames[:1].permute(0, 1, 3, 4, 2).numpy(), q0[:1])


@pytest.mark.timeout(120)
def test_best_iteration_is_the_smallest_goal_loss(trained):
    path, data = trained
    planner = Planner(path, iterations=8, samples=3, device='cpu', seed=1, patience=0)
    frames0, q0 = first_observation(data)
    reports = []
    plan = planner.plan([SENTENCES[1]], frames0[1:2], q0[1:2],
                        progress=lambda i, n, best: reports.append((i, n, best[0])))[0]
    hist = np.array(plan.history)
    assert len(hist) == 8 and plan.best_iteration == int(np.argmin(hist))
    assert plan.loss == pytest.approx(hist.min())
    assert [r[0] for r in reports] == list(range(1, 9)) and all(r[1] == 8 for r in reports)
    best = [r[2] for r in reports]
    assert best == [min(hist[:i + 1]) for i in range(8)]
    assert best[-1] == pytest.approx(plan.loss)


@pytest.mark.timeout(120)
def test_batch_equals_goals_one_by_one_and_seeds_repeat(trained):
    path, data = trained
    planner = Planner(path, **FAST)
    frames0, q0 = first_observation(data)
    goals = [SENTENCES[0], SENTENCES[1], 'put blue on green']
    batch = planner.plan(goals, frames0[:3], q0[:3])
    for i, goal in enumerate(goals):
        alone = planner.plan([goal], frames0[i:i + 1], q0[i:i + 1])[0]
        assert alone.best_iteration == batch[i].best_iteration
        assert alone.loss == pytest.approx(batch[i].loss, rel=1e-4)
        np.testing.assert_allclose(alone.joints, batch[i].joints, atol=1e-4)
    again = planner.plan(goals, frames0[:3], q0[:3])
    for a, b in zip(batch, again):
        np.testing.assert_array_equal(a.joints, b.joints)
        np.testing.assert_array_equal(a.frames, b.frames)
    # Another seed draws other posterior samples, so other losses along the way.
    other = Planner(path, **dict(FAST, seed=7)).plan(goals, frames0[:3], q0[:3])
    assert all(a.history != b.history for a, b in zip(batch, other))


@pytest.mark.timeout(120)
def test_early_stop_per_goal_keeps_batch_equal_to_alone(trained):
    """A goal stops once its best L^g stalls for ``patience`` iterations, alone or in a batch."""
    path, data = trained
    planner = Planner(path, iterations=12, samples=2, device='cpu', patience=2, tol=0.05)
    frames0, q0 = first_observation(data)
    goals = [SENTENCES[0], SENTENCES[1]]
    batch = planner.plan(goals, frames0[:2], q0[:2])
    for i, plan in enumerate(batch):
        hist = np.array(plan.history)
        assert plan.iterations == len(hist) and plan.best_iteration == int(np.argmin(hist))
        if len(hist) < 12:  # stopped: the last 2 iterations gained less than 5 % each
            for j in (len(hist) - 2, len(hist) - 1):
                assert hist[j] >= hist[:j].min() * 0.95
        alone = planner.plan([goals[i]], frames0[i:i + 1], q0[i:i + 1])[0]
        assert alone.iterations == plan.iterations
        assert alone.loss == pytest.approx(plan.loss, rel=1e-4)
        np.testing.assert_allclose(alone.joints, plan.joints, atol=1e-4)
    assert min(p.iterations for p in batch) < 12   # the tolerance makes at least one stop


def _old_planner_losses(planner, goal, frames0, q0):
    """The planning loop before issue 9, kept as the reference: zeros, all iterations."""
    import torch
    from fep_language_robot.core.language import encode, parse
    from fep_language_robot.model import loss as L
    cfg, k, model = planner.cfg, planner.samples, planner.model
    _, x0 = planner._frames(frames0)
    _, j0 = planner._joints(q0)
    words = torch.as_tensor(encode(parse(goal)))[None].repeat_interleave(k, 0)
    a_mu = torch.zeros(1, cfg.steps, cfg.z_dim, requires_grad=True)
    a_sigma = torch.full((1, cfg.steps, cfg.z_dim), float(cfg.a_sigma_init), requires_grad=True)
    pb = torch.zeros(1, cfg.pb_dim, requires_grad=True)
    opt = torch.optim.Adam([a_mu, a_sigma, pb], lr=planner.lr)
    gen = torch.Generator().manual_seed(planner.seed)
    history = []
    for _ in range(planner.iterations):
        eps = torch.randn((k, cfg.steps, cfg.z_dim), generator=gen)
        out = model.rollout(a_mu.repeat_interleave(k, 0), a_sigma.repeat_interleave(k, 0),
                            pb.repeat_interleave(k, 0), x0[:, None].repeat_interleave(k, 0),
                            j0[:, None].repeat_interleave(k, 0), eps=eps)
        loss = (cfg.language_weight * L.language_error(out.word_logits, words)
                + cfg.k * L.binding_error(out.pb_tilde, pb.repeat_interleave(k, 0))
                + L.kl_term(out, cfg.w, cfg.w_first)).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        history.append(loss.item())
    return history


@pytest.mark.timeout(120)
def test_old_settings_are_the_old_planner(trained):
    """start='zero', patience=0 gives the losses of the loop before issue 9 (kept above)."""
    path, data = trained
    planner = Planner(path, iterations=5, samples=3, device='cpu', start='zero', patience=0)
    frames0, q0 = first_observation(data)
    plan = planner.plan([SENTENCES[1]], frames0[1:2], q0[1:2])[0]
    ref = _old_planner_losses(planner, SENTENCES[1], frames0[1:2], q0[1:2])
    np.testing.assert_allclose(plan.history, ref, rtol=1e-5)
    assert plan.iterations == 5 and plan.loss == pytest.approx(min(ref), rel=1e-5)


def test_model_start_is_the_prior_and_the_fitted_trained_pb(trained):
    """start='model': PB from the table's mean PB of the sentence, refitted; A at the prior."""
    import torch
    from fep_language_robot.model import loss as L
    from fep_language_robot.core.language import encode, parse
    path, data = trained
    new = Planner(path, device='cpu')
    old = Planner(path, device='cpu', start='zero', patience=0)
    ckpt = torch.load(path, weights_only=True)
    rows = [i for i, s in enumerate(ckpt['sentences']) if s == SENTENCES[0]]
    torch.testing.assert_close(new.trained_pb[SENTENCES[0]], ckpt['table']['pb'][rows].mean(0))
    frames0, q0 = first_observation(data)
    _, x0 = new._frames(frames0[:1])
    _, j0 = new._joints(q0[:1])
    tasks = [parse(SENTENCES[0])]
    words = torch.as_tensor(np.stack([encode(t) for t in tasks]))
    cfg = new.cfg

    def goal_terms(start):
        a_mu, a_sigma, pb = start
        with torch.no_grad():
            out = new.model.rollout(a_mu, a_sigma, pb, x0[:, None], j0[:, None], sample=False)
            return (L.kl_term(out, cfg.w, cfg.w_first).item(),
                    (cfg.language_weight * L.language_error(out.word_logits, words)
                     + cfg.k * L.binding_error(out.pb_tilde, pb)).item())
    kl_new, goal_new = goal_terms(new._goal_start(tasks, x0, j0, words))
    kl_old, goal_old = goal_terms(old._goal_start(tasks, x0, j0, words))
    table_pb = new.trained_pb[SENTENCES[0]][None]
    a_mu, a_sigma, _ = new._goal_start(tasks, x0, j0, words)
    _, goal_table = goal_terms((a_mu, a_sigma, table_pb))
    assert kl_new < 0.1 * kl_old, (kl_new, kl_old)
    assert goal_new < goal_table and goal_new < goal_old, (goal_new, goal_table, goal_old)
    with pytest.raises(ValueError, match='start'):
        Planner(path, device='cpu', start='random')


@pytest.mark.timeout(180)
def test_planning_lowers_the_goal_loss_of_a_trained_model(trained):
    """On the model trained on two sentences, 30 iterations beat the starting point.

    The best of 30 noisy evaluations is below the first one even without any step, so the
    gain is held against that luck: the same planner with a step size of 1e-6 (measured on an
    AMD EPYC: gain 0.12 of a start of 2.5-3.3 against a luck of 0.009; the language term, 2.35
    and 3.13, is the tiny model's floor and stays, the binding and KL terms, 0.14, fall to
    0.03).  The margins (a gain 4x the luck and over 0.02) hold whatever the CPU's kernels do
    to the trained weights, where a fixed ratio of the start (0.95) failed on one CPU (0.951).
    """
    path, data = trained
    frames0, q0 = first_observation(data)
    settings = dict(iterations=30, samples=5, device='cpu', start='zero', patience=0)
    old = Planner(path, **settings).plan(list(SENTENCES), frames0[:2], q0[:2])
    still = Planner(path, lr=1e-6, **settings).plan(list(SENTENCES), frames0[:2], q0[:2])
    for plan, ref in zip(old, still):
        gain, luck = plan.history[0] - plan.loss, ref.history[0] - ref.loss
        assert gain > 0.02 and gain > 4 * luck, (plan.history, ref.history)
    # The defaults (the model's start, early stop) do at least as well in fewer iterations.
    new = Planner(path, iterations=30, samples=5, device='cpu').plan(list(SENTENCES),
                                                                     frames0[:2], q0[:2])
    for plan, ref in zip(new, old):
        assert plan.loss <= ref.loss * 1.05, (plan.history, ref.history)
        assert plan.iterations < 30


def test_bad_sentences_raise_before_any_work(trained):
    path, data = trained
    planner = Planner(path, **FAST)
    frames0, q0 = first_observation(data)
    calls = []
    with pytest.raises(SentenceError, match='pink'):
        planner.plan(['grasp red', 'grasp pink'], frames0[:2], q0[:2],
                     progress=lambda *a: calls.append(a))
    with pytest.raises(SentenceError, match='sideways'):
        planner.plan(['move red sideways'], frames0[:1], q0[:1])
    assert calls == []


@pytest.mark.timeout(120)
@pytest.mark.parametrize('method', ['compare', 'pb'])
def test_describer_returns_sentences_and_probabilities(trained, method):
    path, data = trained
    describer = Describer(path, **FAST, method=method)
    frames = data.frames.permute(0, 1, 3, 4, 2).numpy()
    q = denormalise(data.joints.double().numpy(), data.joint_ranges.double().numpy())
    descs = describer.describe(frames, q, progress=lambda *a: None)
    assert len(descs) == len(data)
    for d in descs:
        assert len(d.words) == 5 and all(w in VOCAB for w in d.words)
        assert d.word_probs.shape == (5,) and np.all((d.word_probs > 0) & (d.word_probs <= 1))
        assert np.isfinite(d.loss) and d.loss == pytest.approx(min(d.history))
        if method == 'pb':
            assert d.confidence == pytest.approx(float(np.prod(d.word_probs)))
            assert d.sentence is None or isinstance(d.sentence, str)
        else:   # a candidate: the best of the ranking, and every word at least that likely
            assert d.sentence == d.ranking[0][0] and d.loss == d.ranking[0][1]
            assert d.confidence == d.ranking[0][2] and np.all(d.word_probs >= d.confidence)
            assert [r[1] for r in d.ranking] == sorted(r[1] for r in d.ranking)
    with pytest.raises(ValueError, match='method'):
        Describer(path, device='cpu', method='guess')
    with pytest.raises(SentenceError, match='pink'):
        Describer(path, device='cpu', candidates=['grasp red .', 'grasp pink .'])
    with pytest.raises(ValueError, match='T = 10'):
        describer.describe(frames[:, :5], q[:, :5])


def test_checkpoint_errors(trained, tmp_path):
    path, _ = trained
    with pytest.raises(CheckpointError, match='no checkpoint'):
        Planner(tmp_path / 'missing.pt', device='cpu')
    corrupt = tmp_path / 'corrupt.pt'
    corrupt.write_bytes(Path(path).read_bytes()[:1000])
    with pytest.raises(CheckpointError):
        Describer(corrupt, device='cpu')
    ckpt = torch.load(path, weights_only=True)
    ckpt['vocab'] = list(VOCAB[:-1]) + ['banana']
    foreign = tmp_path / 'foreign.pt'
    torch.save(ckpt, foreign)
    with pytest.raises(CheckpointError, match='vocabulary'):
        Planner(foreign, device='cpu')
    assert default_checkpoint().endswith('fep_language_robot/pretrained/checkpoint.pt')


@pytest.mark.timeout(180)
def test_fep_evaluate_json_and_markdown(trained, tmp_path):
    path, _ = trained
    md = tmp_path / 'eval.md'
    proc = subprocess.run(
        [sys.executable, '-m', 'fep_language_robot.cli', 'evaluate', '--checkpoint', path,
         '--cells', 'grasp red', 'put blue on green', '--iterations', '2', '--samples', '2',
         '--device', 'cpu', '--json', '--markdown', str(md), '--montage', str(tmp_path / 'm')],
        cwd=ROOT, capture_output=True, text=True, timeout=170)
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    # Progress goes to stderr with --json too (stdout is the report alone).
    assert 'planning 2/2' in proc.stderr and 'describing 2/2' in proc.stderr, proc.stderr
    # One picture per scene: the imagined row above the demonstrator's, which shows a scene.
    import cv2
    pngs = sorted((tmp_path / 'm').glob('*.png'))
    assert [p.name for p in pngs] == ['01_grasp_red_seed0.png', '02_put_blue_on_green_seed0.png']
    img = cv2.imread(str(pngs[0]))
    assert img.shape[0] == 2 * 64 * 3 + 4 and img[64 * 3 + 4:].std() > 10
    cells = {c['sentence']: c for c in report['cells']}
    assert set(cells) == {'grasp red .', 'put blue on green .'}
    assert cells['grasp red .']['tag'] == 'U-P' and cells['put blue on green .']['tag'] == 'U-C'
    for c in cells.values():
        assert c['n'] == 1 and 0 <= c['success'] <= 1 and 0 <= c['description_accuracy'] <= 1
        assert 0 < c['visual_error'] < 1 and 0 < c['proprio_error'] < 1
        assert c['vp_error'] == pytest.approx(c['visual_error'] + c['proprio_error'])
    assert all(s['same_start'] for s in report['scenes'])
    table = md.read_text()
    assert '| cell | tag | n | success |' in table and '| grasp red . | U-P | 1 |' in table
    assert report['planner'] == {'start': 'compose', 'patience': 3, 'lr': 0.1,
                                 'hold_noun': True}
    assert 'patience' not in table.splitlines()[0]
    from fep_language_robot.evaluate import evaluate, markdown
    plan_only = evaluate(path, cells=['grasp red'], iterations=1, samples=1, device='cpu',
                         describe=False, start='zero', patience=0, lr=0.05)
    assert plan_only['planner'] == {'start': 'zero', 'patience': 0, 'lr': 0.05,
                                    'hold_noun': True}
    assert 'start zero, patience 0, lr 0.05' in markdown(plan_only).splitlines()[0]
    with pytest.raises(ValueError, match='patience'):
        evaluate(path, cells=['grasp red'], patience=-1)
    assert plan_only['cells'][0]['description_accuracy'] is None
    assert plan_only['scenes'][0]['described'] is None
    assert 0 <= plan_only['cells'][0]['success'] <= 1
    bad = subprocess.run([sys.executable, '-m', 'fep_language_robot.cli', 'evaluate',
                          '--checkpoint', path, '--cells', 'grasp pink'],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and 'pink' in bad.stderr
    bad = subprocess.run([sys.executable, '-m', 'fep_language_robot.cli', 'evaluate',
                          '--checkpoint', path, '--cells', 'learned', '--actions', 'jump'],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and 'unknown action "jump"' in bad.stderr


def test_cli_starts_are_the_planners():
    """The CLI's copy of the starts (kept free of torch for --help) is the planner's."""
    from fep_language_robot import cli, inference
    assert cli.STARTS == inference.STARTS and cli.DEFAULT_START == inference.DEFAULT_START


@pytest.mark.timeout(120)
def test_fep_bench_plan_json():
    proc = subprocess.run(
        [sys.executable, '-m', 'fep_language_robot.cli', 'bench', 'plan', '--preset', 'cpu',
         '--set', 'T=5', '--device', 'cpu', '--compare', '--replan', '--json'],
        cwd=ROOT, capture_output=True, text=True, timeout=110)
    assert proc.returncode == 0, proc.stderr
    r = json.loads(proc.stdout)
    assert r['preset'] == 'cpu' and r['iterations'] == 50 and r['samples'] == 5
    assert r['seconds_per_plan'] > 0 and r['peak_memory_mb'] > 0 and r['device'] == 'cpu'
    assert 1 <= r['iterations_run'] <= 50 and r['old']['iterations_run'] == 50
    assert r['speedup'] == pytest.approx(r['old']['seconds_per_plan'] / r['seconds_per_plan'],
                                         rel=0.01)
    p = r['replan']
    assert p['observed'] == 2 and p['default']['iterations'] == 3
    assert p['default']['seconds_per_cycle'] > 0 and p['one_iteration']['seconds_per_cycle'] > 0


@pytest.mark.timeout(120)
def test_quality_check_plans_fixed_scenes_old_and_new(trained, monkeypatch):
    from fep_language_robot import bench_plan
    from fep_language_robot.bench_plan import format_quality, quality
    path, _ = trained
    judged, real = [], bench_plan.execute

    def execute(sim, plan, goal):  # the simulator's judgement, recorded
        judged.append((plan.sentence, real(sim, plan, goal)[0]))
        return judged[-1][1], ''
    monkeypatch.setattr(bench_plan, 'execute', execute)
    q = quality(path, bags=str(ROOT / 'bags' / 'sample'), stride=20, device='cpu',
                iterations=3, samples=2, describe=True)
    from fep_language_robot.data import load_bags
    sample = load_bags(ROOT / 'bags' / 'sample', T=T)
    assert q['scenes'] == 2 and q['goals'] == [sample.sentences[0], sample.sentences[20]]
    assert q['old']['iterations_run'] == 3 and q['old']['settings']['start'] == 'zero'
    for name in ('old', 'new'):
        rows = q[name]['per_scene']
        assert q[name]['loss'] == pytest.approx(np.mean([r['loss'] for r in rows]), abs=1e-3)
        assert all(0 <= r['proprio_error'] <= 1 for r in rows)
    # every plan of both settings was executed and judged in its scene, in order
    assert [s for s, _ in judged] == q['goals'] * 2
    for name, part in (('old', judged[:2]), ('new', judged[2:])):
        assert [r['success'] for r in q[name]['per_scene']] == [ok for _, ok in part]
        assert q[name]['successes'] == sum(ok for _, ok in part)
        assert 0 <= q[name]['describe']['accuracy'] <= 1
    assert q['old']['describe']['iterations_run'] == 3
    assert 'L^g' in format_quality(q) and 'accuracy' in format_quality(q)
    assert f"{q['new']['successes']}/2" in format_quality(q)
    with pytest.raises(ValueError, match='no bags'):
        quality(path, bags='/nonexistent', device='cpu')
    with pytest.raises(ValueError, match='episode indices in 0..39'):
        quality(path, bags=str(ROOT / 'bags' / 'sample'), scenes=[40], device='cpu')


def test_evaluate_contrast_compares_sentences_of_one_first_frame():
    from types import SimpleNamespace
    from fep_language_robot.evaluate import contrast
    ranges = np.array([[0.0, 1.0]] * 2)
    f0, f1 = np.zeros((4, 4, 3), np.uint8), np.ones((4, 4, 3), np.uint8)

    def scene(sentence, frame0, plan, demo):
        return {'sentence': sentence, 'frame0': frame0, 'joints': np.array(demo, float),
                'plan': SimpleNamespace(joints=np.array(plan, float))}
    scenes = [scene('grasp red .', f0, [[0, 0], [0.5, 0.5]], [[0, 0], [1.0, 1.0]]),
              scene('grasp blue .', f0, [[0, 0], [0.5, 0.7]], [[0, 0], [0.0, 0.0]]),
              scene('grasp blue .', f1, [[0, 0], [0.9, 0.9]], [[0, 0], [0.5, 0.5]]),
              scene('grasp red .', f0, [[0, 0], [0.5, 0.5]], [[0, 0], [1.0, 1.0]])]
    c = contrast(scenes, ranges)
    # Pairs (0, 1) and (1, 3): different sentences, same first frame; scene 2 is another frame.
    assert c['pairs'] == 2
    assert c['plans'] == pytest.approx(0.1)  # |d| 0 and 0.2 on the two joints of step 1
    assert c['demos'] == pytest.approx(1.0)
    assert contrast(scenes[2:3], ranges) == {'pairs': 0, 'plans': None, 'demos': None}


@pytest.mark.timeout(120)
def test_describer_reads_put_y_on_y_both_ways():
    """A put Y on Y candidate is scored by the better of two readings, its pointers as they fall
    and swapped (either cube of colour Y may be the one carried); other candidates by one."""
    from fep_language_robot.core.language import encode
    from fep_language_robot.model import loss as L
    from fep_language_robot.model.config import load_config
    from fep_language_robot.model.network import Model
    cfg = load_config('cpu', dict(TINY, pointers=2, pb_noun_dims=1))
    torch.manual_seed(0)
    model = Model(cfg)
    data = make_data(1, T, seed=3, sentences=('put blue on yellow .',))
    frames = data.frames.permute(0, 1, 3, 4, 2).numpy()
    ranges = data.joint_ranges.double().numpy()
    q = denormalise(data.joints.double().numpy(), ranges)
    describer = Describer(model=model, joint_ranges=ranges, iterations=1, samples=1,
                          device='cpu', candidates=['put blue on blue .', 'grasp red .'])
    ranked = {s: f for s, f, _ in describer.describe(frames, q)[0].ranking}
    # The two readings, rolled out here from the describer's own start.
    x, j = describer._frames(frames)[1], describer._joints(q)[1]
    tasks = describer.candidates
    x0, j0 = x[:, 0].expand(2, -1, -1, -1), j[:, 0].expand(2, -1)
    words = torch.as_tensor(np.stack([encode(t) for t in tasks]))
    a_mu, a_sigma, pb = describer._goal_start(tasks, x0, j0, words)
    codes = model.proprio.code.encode(j[:, 1:])
    with torch.no_grad():
        where = model.pointers(x0, pb).view(2, -1, 2)

        def free(i, pointers):
            gen = model.rollout(a_mu[i:i + 1], a_sigma[i:i + 1], pb[i:i + 1], x0[i:i + 1, None],
                                j0[i:i + 1, None], sample=False, pointers=pointers[None])
            return float(L.observation_free_energy(cfg, gen, x[:, 1:], codes,
                                                   pb[i:i + 1])['total'])
        both = [free(0, where[0]), free(0, where[0].flip(0))]
        assert free(1, where[1]) == pytest.approx(ranked['grasp red .'], rel=1e-4)
    # The readings differ (by 9e-4 of the free energy on this random model), by more than the
    # tolerance of a batch of 3 against rows rolled out alone (1e-4, float noise about 1e-6).
    assert abs(both[0] - both[1]) > 3e-4 * abs(both[0])
    assert ranked['put blue on blue .'] == pytest.approx(min(both), rel=1e-4)
