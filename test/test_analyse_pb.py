"""fep analyse pb: a compositional PB space is told from an unstructured one; the figure is drawn.

The checkpoints are built directly (a tiny random model, no training): the training table of the
A1 split's 32 learned cells, two sequences per cell, gets PB rows set by hand, either
``V[verb] + N[noun]`` plus small noise or pure noise.  The PBs come from a seeded numpy
generator (PCG64 gives the same numbers on every machine), so the measured scores differ across
CPUs only by float rounding (~1e-12); the margins asserted are > 0.2 (see each assertion).
"""

import json

import numpy as np
import pytest
import torch

from fep_language_robot.analyse import (cells_of, heldout_scores, kernel_pca,
                                        leave_one_out)
from fep_language_robot.model.compose import additive_fit, noun_in_verb_span
from fep_language_robot.inference import _composer
from fep_language_robot.checkpoint import atomic_save, make_checkpoint
from fep_language_robot.cli import main
from fep_language_robot.core.language import Task, encode
from fep_language_robot.model.config import load_config
from fep_language_robot.model.network import Model
from fep_language_robot.splits import make_split
from fep_language_robot.training.table import init_table, sentence_groups

TINY = {'T': 8, 'vision_channels': [2, 4, 4], 'proprio_units': [16, 8, 8], 'd_dim': 8,
        'z_dim': 3, 'readout_hidden': 8, 'lang_units': 8, 'pb_dim': 4, 'num_threads': 1,
        'pb_noun_dims': 0, 'pointer_blocks': 'none',   # PBs on all dims, set by hand below
        'drive_blocks': 'all',
        'pb_drive': True, 'obs_ratio': 0.0, 'use_attention': False, 'keypoints': False,
        'keypoints_only': False, 'pb_per_sentence': True, 'compile': False,
        'pointers': 0, 'pointer_weight': 0.0}          # pointers where a test says so
SPLIT = make_split('A1', 0)
NOISE = 0.05    # of the compositional PBs, against verb and noun parts of scale 1


def pb_rows(tasks, compositional, dim, seed=0):
    """Return one PB per task: V[verb] + N[noun] + noise, or noise of the same overall scale."""
    rng = np.random.default_rng(seed)
    if not compositional:
        return rng.normal(0.0, np.sqrt(2.0), (len(tasks), dim))
    verbs, nouns = SPLIT.verbs, SPLIT.nouns
    v, n = rng.normal(size=(len(verbs), dim)), rng.normal(size=(len(nouns), dim))
    return np.stack([v[verbs.index(t.verb)] + n[nouns.index(t.noun)]
                     + rng.normal(0.0, NOISE, dim) for t in tasks])


def checkpoint(path, compositional, split=True, pb=True, **cfg_keys):
    """Write a tiny checkpoint of the A1 split's training cells with hand-set PB rows."""
    cfg = load_config('cpu', dict(TINY, **cfg_keys))
    torch.manual_seed(0)
    model = Model(cfg)
    sentences = [t.sentence for t in SPLIT.train for _ in range(2)]
    table = init_table(cfg, len(sentences), seed=0, groups=sentence_groups(sentences))
    per_cell = pb_rows(SPLIT.train, compositional, cfg.pb_dim)
    table['pb'] = torch.as_tensor(np.repeat(per_cell, 2, axis=0), dtype=torch.float32)
    if not pb:
        del table['pb']
    words = np.stack([encode(s) for s in sentences])
    ck = make_checkpoint(cfg, model, table, torch.tensor([[-1.0, 1.0]] * 6), sentences, words,
                         epoch=1, seed=0,
                         split=({'group': 'A1', 'seed': 0,
                                 'train': [t.sentence for t in SPLIT.train]} if split else None))
    atomic_save(ck, path)
    return path


def run_cli(argv, capsys):
    """Return (exit status, stdout, stderr) of ``fep`` with ``argv``."""
    try:
        rc = main(argv)
    except SystemExit as e:
        rc = e.code
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_compositional_pb_space_is_told_from_an_unstructured_one(tmp_path, capsys):
    reports = {}
    for name, comp in (('compositional', True), ('random', False)):
        path = checkpoint(tmp_path / f'{name}.pt', comp)
        png = tmp_path / f'{name}.png'
        rc, out, err = run_cli(['analyse', 'pb', '--checkpoint', str(path), '--out', str(png),
                                '--scenes', '1', '--json'], capsys)
        assert rc == 0, err
        assert 'inferring the PBs' in err          # progress on stderr, JSON alone on stdout
        reports[name] = r = json.loads(out)
        # The PNG is whole and a valid image of the figure's size.
        import matplotlib.image
        image = matplotlib.image.imread(png)
        assert image.ndim == 3 and image.shape[0] > 300 and image.shape[1] > 300
        assert png.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
        assert not list(tmp_path.glob('*.tmp*'))
        assert len(r['learned']) == 32 and len(r['heldout']) == 8
        assert {p['sentence'] for p in r['heldout']} == {t.sentence for t in SPLIT.test}
        assert all(1 <= p['rank'] <= 40 for p in r['heldout'])
        assert 0.0 <= r['compositionality'] <= 1.0
    comp, rand = reports['compositional'], reports['random']
    # Additive structure plus 5% noise: R^2 ~ 1 - 0.05^2 / 2 ~ 0.999 (measured 0.9988); pure
    # noise: expected (rank - 1) / (n - 1) = 11 / 31 ~ 0.35 (its chance figure), std ~ 0.06
    # over 4 dimensions (measured 0.397).
    assert comp['additive']['r2'] > 0.95
    assert rand['additive']['r2'] < 0.7
    assert rand['additive']['r2_chance'] == pytest.approx(11 / 31, abs=1e-3)
    # Leave-one-out: with 5% noise every prediction lands by its own PB (the next PB is ~1.5
    # away; measured 32/32); for noise, nearest-own is chance (1/32 each; measured 1/32).
    assert comp['additive']['loo']['share'] > 0.9
    assert rand['additive']['loo']['share'] < 0.5
    assert comp['additive']['loo']['predictable'] == 32
    rc, out, _ = run_cli(['analyse', 'pb', '--checkpoint', str(tmp_path / 'random.pt'),
                          '--out', '', '--scenes', '1'], capsys)
    assert rc == 0 and 'compositionality = ' in out and 'leave-one-out' in out
    assert "noun parts inside the verb parts' span" in out
    assert set(comp['additive']['noun_in_verb_span']) == set(SPLIT.nouns)


def blocks(tasks, verbs, nouns, seed=1):
    """Return PB = [V[verb] (10 dims), N[noun] (6 dims)] of random parts, one per task."""
    rng = np.random.default_rng(seed)
    v, n = rng.normal(size=(len(verbs), 10)), rng.normal(size=(len(nouns), 6))
    return np.stack([np.concatenate([v[verbs.index(t.verb)], n[nouns.index(t.noun)]])
                     for t in tasks])


def test_noun_in_verb_span_tells_separate_parts_from_shared_ones():
    """Verb and noun on separate dims: 0; in 4 dims 7 verb contrasts span them all: 1."""
    verbs, nouns, tasks = list(SPLIT.verbs), list(SPLIT.nouns), SPLIT.train

    def span(pbs, noun_dims=0):
        return noun_in_verb_span(additive_fit(pbs, tasks, verbs, nouns, noun_dims), tasks,
                                 verbs, nouns)
    apart, chance = span(blocks(tasks, verbs, nouns))
    assert set(apart) == set(nouns) and max(apart.values()) < 1e-6
    assert 0.6 < chance < 0.7             # sqrt(7 / 16)
    assert max(span(blocks(tasks, verbs, nouns), noun_dims=6)[0].values()) < 1e-6
    shared, chance = span(pb_rows(tasks, True, 4))
    assert min(shared.values()) > 1 - 1e-6 and chance > 1 - 1e-6
    # 16 shared dims: random parts overlap partly (7 + 4 directions of 16), near chance
    mixed, chance = span(pb_rows(tasks, True, 16))
    assert 0.2 < np.mean(list(mixed.values())) < 0.95
    # Parts that are not tied by any trained cell are left out, not measured at random:
    # C3's 6 cells fall into unconnected parts; with blocks the measure stays 0.
    c3 = make_split('C3', 0)
    part, _ = noun_in_verb_span(additive_fit(blocks(c3.train, verbs, nouns), c3.train, verbs,
                                             nouns), c3.train, verbs, nouns)
    assert max(part.values(), default=0.0) < 1e-6


def test_blocks_compose_every_cell_of_a_trained_verb_and_noun():
    """pb_noun_dims: any trained verb and noun fix a PB, linked by trained cells or not."""
    c3 = make_split('C3', 0)
    verbs, nouns = list(c3.verbs), list(c3.nouns)
    pbs = blocks(c3.train + c3.test, verbs, nouns)
    trained = {t.sentence: torch.as_tensor(p) for t, p in zip(c3.train, pbs)}
    plain, split = _composer(trained), _composer(trained, noun_dims=6)
    got = [split(t) for t in c3.test]
    assert all(g is not None for g in got)
    for g, want in zip(got, pbs[len(c3.train):]):
        assert torch.allclose(g, torch.as_tensor(want), atol=1e-6)
    assert sum(plain(t) is None for t in c3.test) > 0    # the sums need linked cells


def test_heldout_ranks_and_kernel_pca():
    train, test = list(SPLIT.train), list(SPLIT.test)
    cells = [Task(n, v) for v in SPLIT.verbs for n in SPLIT.nouns]
    for comp in (True, False):
        pbs = pb_rows(train + test, comp, 4, seed=1)
        learned, inferred = pbs[:len(train)], pbs[len(train):]
        fit = additive_fit(learned, train, list(SPLIT.verbs), list(SPLIT.nouns))
        rows = heldout_scores(inferred, test, fit, cells, learned, train)
        ranks = [r['rank'] for r in rows]
        if comp:   # each held-out PB is its own additive sum + 5% noise: nearest its own
            assert ranks == [1] * len(test), rows
            assert max(r['relative_distance'] for r in rows) < 0.3
        else:      # unrelated to the fit: rank 1 by chance (1/40 each), far from all 8
            assert sum(r == 1 for r in ranks) <= 3, rows
    loo = leave_one_out(learned, train, list(SPLIT.verbs), list(SPLIT.nouns))
    assert loo['predictable'] == 32
    # Linear kernel PCA is PCA: the same variance shares as the SVD of the centred PBs, and
    # the training rows project onto their own points.
    x = pb_rows(train, True, 4, seed=2)
    pca = kernel_pca(x, 'linear')
    s = np.linalg.svd(x - x.mean(0), compute_uv=False) ** 2
    assert pca['explained'] == pytest.approx((s[:2] / s.sum()).tolist(), abs=1e-9)
    assert pca['transform'](x) == pytest.approx(pca['points'], abs=1e-9)
    rbf = kernel_pca(x, 'rbf')
    assert rbf['gamma'] > 0 and rbf['transform'](x) == pytest.approx(rbf['points'], abs=1e-9)


def test_a_validation_split_analyses_its_validation_cells_not_the_test():
    from fep_language_robot.splits import validation_cells
    held = [t.sentence for t in validation_cells(SPLIT, 6)]
    train = [t.sentence for t in SPLIT.train if t.sentence not in held]
    split = {'group': 'A1', 'seed': 0, 'train': train, 'validation': held}
    _, _, learned, heldout = cells_of(split, train)
    assert sorted(t.sentence for t in heldout) == sorted(held) and len(learned) == 26
    _, _, _, heldout = cells_of({'group': 'A1', 'seed': 0, 'train': train}, train)
    assert {t.sentence for t in heldout} == {t.sentence for t in SPLIT.test}


def test_checkpoints_that_cannot_be_analysed_are_named(tmp_path, capsys):
    rc, _, err = run_cli(['analyse', 'pb', '--checkpoint', str(tmp_path / 'none.pt')], capsys)
    assert rc == 2 and 'no checkpoint at' in err
    path = checkpoint(tmp_path / 'nosplit.pt', True, split=False)
    rc, _, err = run_cli(['analyse', 'pb', '--checkpoint', str(path), '--out', ''], capsys)
    assert rc == 2 and 'records no data split' in err, err
    path = checkpoint(tmp_path / 'nopb.pt', True, pb=False)
    rc, _, err = run_cli(['analyse', 'pb', '--checkpoint', str(path), '--out', ''], capsys)
    assert rc == 2 and 'holds no PBs' in err, err
    (tmp_path / 'junk.pt').write_bytes(b'not a checkpoint')
    rc, _, err = run_cli(['analyse', 'pb', '--checkpoint', str(tmp_path / 'junk.pt')], capsys)
    assert rc == 2 and 'not a readable checkpoint' in err, err


def test_planner_composes_the_pb_of_a_sentence_never_learned(tmp_path):
    """start='compose-only' puts a held-out sentence's PB at V[verb] + N[noun] of the trained
    PBs; 'model' starts it at zero (then only the language fit moves it).

    The true parts come from the same seeded generator as the table; the fit recovers them to
    the noise (0.05 per dimension: distance ~0.1), where the zero start is ~2.8 away (parts of
    scale 1 in 4 dimensions); the margins are 3x and more.
    """
    from fep_language_robot.inference import Planner
    from fep_language_robot.model.network import to_model_frames
    path = checkpoint(tmp_path / 'c.pt', True)
    rng = np.random.default_rng(0)
    v, n = rng.normal(size=(len(SPLIT.verbs), 4)), rng.normal(size=(len(SPLIT.nouns), 4))
    truth = np.stack([v[SPLIT.verbs.index(t.verb)] + n[SPLIT.nouns.index(t.noun)]
                      for t in SPLIT.test])
    g = torch.Generator().manual_seed(0)
    x0 = to_model_frames(torch.randint(0, 256, (len(SPLIT.test), 3, 32, 32), generator=g,
                                       dtype=torch.uint8))
    j0 = torch.rand(len(SPLIT.test), 6, generator=g)
    words = torch.as_tensor(np.stack([encode(t) for t in SPLIT.test]))
    dist = {}
    for start in ('compose-only', 'compose', 'model'):
        planner = Planner(str(path), device='cpu', start=start)
        _, _, pb = planner._goal_start(list(SPLIT.test), x0, j0, words)
        dist[start] = np.linalg.norm(pb.numpy() - truth, axis=1)
        if start == 'compose-only':    # exactly the additive prediction of the trained PBs
            assert planner.composed(SPLIT.test[0]) is not None
            np.testing.assert_allclose(pb[0].numpy(), planner.composed(SPLIT.test[0]).numpy())
    assert dist['compose-only'].max() < 0.3, dist
    assert dist['model'].min() > 1.0, dist


@pytest.mark.timeout(120)
def test_planner_holds_the_noun_block_of_pb_and_fits_the_verb_block(tmp_path):
    """With PB in blocks (pb_noun_dims), a plan keeps the noun's block where the table puts it
    (the composed PB of an unlearned sentence, the trained PB of a learned one) and fits the
    verb's block; ``hold_noun=False`` fits both; a goal from zero (start 'zero') fits both."""
    from fep_language_robot.inference import Planner
    path = checkpoint(tmp_path / 'c.pt', True, pb_noun_dims=2)
    g = torch.Generator().manual_seed(0)
    frames = torch.randint(0, 256, (2, 32, 32, 3), generator=g, dtype=torch.uint8).numpy()
    joints = np.zeros((2, 6))
    goals = [SPLIT.test[0].sentence, SPLIT.train[0].sentence]     # unlearned, learned
    moved = {}
    for hold in (True, False):
        planner = Planner(str(path), device='cpu', iterations=3, samples=1, patience=0,
                          hold_noun=hold)
        plans = planner.plan(goals, frames, joints)
        starts = torch.stack([planner.composed(SPLIT.test[0]),
                              planner.trained_pb[SPLIT.train[0].sentence]]).numpy()
        ends = np.stack([p.latents[2] for p in plans])
        moved[hold] = np.abs(ends - starts)
        assert moved[hold][:, :2].max() > 1e-3, moved    # the verb's block is fitted
    assert moved[True][:, 2:].max() < 1e-7, moved        # the noun's block is held
    assert moved[False][:, 2:].max() > 1e-3, moved
    zero = Planner(str(path), device='cpu', start='zero', hold_noun=True)
    assert zero._pb_free([SPLIT.train[0]]).min() == 1.0


def test_pointer_scores_count_the_named_cubes():
    """A pointer is on a named cube when the cube nearest it has that cube's colour."""
    from fep_language_robot.analyse_pointers import score, summary
    cubes = [{'red': (10.0, 10.0), 'green': (40.0, 40.0), 'blue': (10.0, 40.0)},
             {'red': (50.0, 10.0), 'green': (20.0, 20.0), 'blue': (30.0, 50.0)},
             {'green': (10.0, 10.0), 'green2': (40.0, 40.0), 'red': (25.0, 50.0)}]
    tasks = [Task('red', 'put on green'), Task('green', 'put on green')]
    # Scene 0: both on target; scene 1: object on green (wrong), base 3 px from green.
    pixels = np.array([[[11.0, 10.0], [40.0, 43.0]], [[20.0, 21.0], [22.0, 20.0]],
                       [[39.0, 40.0], [10.0, 12.0]], [[39.0, 40.0], [10.0, 12.0]]])
    rows = score(tasks, 2, pixels, cubes[:2] + [cubes[2], cubes[2]])
    assert rows[0]['object'] == 0.5 and rows[0]['base'] == 1.0
    assert rows[0]['object_px'] == pytest.approx((1.0 + np.hypot(30.0, 11.0)) / 2)
    assert rows[0]['pointer0_nearest'] in ('red', 'green')
    # Put green on green: either green cube counts for either pointer.
    assert rows[1]['object'] == 1.0 and rows[1]['base'] == 1.0
    moves = score([Task('blue', 'move left')], 1, pixels[:1, :1], cubes[:1])
    assert moves[0]['object'] == 0.0 and moves[0]['base'] is None
    assert summary(rows + moves)['base'] == 1.0 and summary([])['object'] is None


def test_analyse_pointers_reports_every_cell_and_draws_them(tmp_path, capsys):
    path = checkpoint(tmp_path / 'ptr.pt', True, pointers=2)
    png = tmp_path / 'ptr.png'
    rc, out, err = run_cli(['analyse', 'pointers', '--checkpoint', str(path), '--out', str(png),
                            '--scenes', '1', '--json'], capsys)
    assert rc == 0, err
    r = json.loads(out)
    assert r['learned']['cells'] == 32 and r['heldout']['cells'] == 8
    assert all(0.0 <= c['object'] <= 1.0 for c in r['cells'])
    assert {c['sentence'] for c in r['cells'] if c['tag'] == 'held-out'} == {
        t.sentence for t in SPLIT.test}
    assert all((c['base'] is None) == (not c['sentence'].startswith('put')) for c in r['cells'])
    import matplotlib.image
    image = matplotlib.image.imread(png)       # 8 tiles of 192 pixels a row, 5 rows
    assert image.shape[:2] == (5 * (192 + 16), 8 * 192)
    rc, _, err = run_cli(['analyse', 'pointers', '--checkpoint',
                          str(checkpoint(tmp_path / 'none.pt', True)), '--out', ''], capsys)
    assert rc == 2 and 'has no pointers' in err, err
