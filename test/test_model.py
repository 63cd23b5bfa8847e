"""The free-energy model: shapes, gradients, ablations, rollout modes and configuration."""

import math
from pathlib import Path

import pytest
import torch
import yaml

from fep_language_robot.model.attention import Attention, VWM2Transform
from fep_language_robot.model.config import ConfigError, load_config, parse_overrides
from fep_language_robot.model.loss import TERMS, free_energy, gaussian_kl
from fep_language_robot.model.network import Model, to_model_frames, to_uint8_frames

ROOT = Path(__file__).resolve().parents[1]

T = 6
TINY = {'T': T, 'vision_channels': [2, 4, 4], 'proprio_units': [16, 8, 8], 'd_dim': 8,
        'z_dim': 3, 'readout_hidden': 8, 'lang_units': 8, 'pb_dim': 4, 'pb_noun_dims': 2,
        'use_attention': True, 'obs_ratio': 0.1,  # the paper's window and mixing, tested here
        'image_size': 64, 'glimpse_size': 40,     # on the paper's frames
        'pointers': 0, 'pointer_weight': 0.0, 'pointer_blocks': 'none'}  # where a test says so
ABLATIONS = {'full': {}, 'no_vwm1': {'use_vwm1': False}, 'no_vwm2': {'use_vwm2': False},
             'no_attention': {'use_attention': False},
             'none': {'use_vwm1': False, 'use_vwm2': False, 'use_attention': False},
             'paper_convs': {'conv_mode': 'paper'},
             'keypoints': {'keypoints': True, 'keypoints_only': False},
             'keypoints_only': {'keypoints': True, 'keypoints_only': True},
             'scene_keypoints': {'keypoints': True, 'keypoints_only': True, 'scene_keypoints': 3},
             'pointers': {'keypoints': True, 'keypoints_only': True, 'scene_keypoints': 2,
                          'pointers': 2}}


def inputs(cfg, b=2, k=None, seed=0):
    g = torch.Generator().manual_seed(seed)
    k = cfg.T if k is None else k
    frames = to_model_frames(torch.randint(0, 256, (b, k, 3, 64, 64), generator=g,
                                           dtype=torch.uint8))
    joints = torch.rand(b, k, cfg.n_joints, generator=g)
    a_mu = (0.1 * torch.randn(b, cfg.steps, cfg.z_dim, generator=g)).requires_grad_()
    a_sigma = torch.zeros(b, cfg.steps, cfg.z_dim).requires_grad_()
    pb = torch.randn(b, cfg.pb_dim, generator=g).requires_grad_()
    words = torch.randint(0, 14, (b, 5), generator=g)
    return frames, joints, a_mu, a_sigma, pb, words


def loss_of(cfg, model, out, frames, joints, words, pb):
    codes = model.proprio.code.encode(joints[:, 1:])
    return free_energy(cfg, out, frames[:, 1:], codes, words, pb)


@pytest.mark.timeout(60)
def test_rollout_shapes_and_ranges():
    cfg = load_config('cpu', TINY)
    model = Model(cfg)
    frames, joints, a_mu, a_sigma, pb, _ = inputs(cfg)
    out = model.rollout(a_mu, a_sigma, pb, frames, joints)
    b, s = 2, T - 1
    assert out.frames.shape == (b, s, 3, 64, 64)
    assert out.joint_logp.shape == (b, s, 6, cfg.n_ref) and out.joints.shape == (b, s, 6)
    assert out.d.shape == (b, s, cfg.d_dim) and out.pb_tilde.shape == (b, s, cfg.pb_dim)
    for x in (out.mu_q, out.sigma_q, out.mu_p, out.sigma_p):
        assert x.shape == (b, s, cfg.z_dim)
    assert out.word_logits.shape == (b, 5, 20) and out.attention.shape == (b, s, 3)
    assert out.frames.abs().max() <= 1.0 + 1e-5
    assert ((out.joints >= 0) & (out.joints <= 1)).all()
    assert torch.allclose(out.joint_logp.exp().sum(-1), torch.ones(b, s, 6), atol=1e-5)
    # Prior at step 1 is N(0, 1), the posterior follows A.
    assert (out.mu_p[:, 0] == 0).all() and (out.sigma_p[:, 0] == 1).all()
    assert torch.allclose(out.mu_q, torch.tanh(a_mu))
    assert torch.allclose(out.sigma_q, a_sigma.exp())


@pytest.mark.parametrize('conv_mode', ['paper', 'fused'])
def test_module_shapes(conv_mode):
    cfg = load_config('cpu', dict(TINY, conv_mode=conv_mode))
    model = Model(cfg)
    assert model.vision.state_shapes() == [(2, 20, 20), (4, 10, 10), (4, 5, 5)]
    h, c = model.vision.layers[0](torch.zeros(3, 3, 40, 40), torch.zeros(3, 16),
                                  torch.zeros(3, 2, 20, 20), torch.zeros(3, 2, 20, 20),
                                  torch.zeros(3, 4, 10, 10))
    assert h.shape == c.shape == (3, 2, 20, 20)
    v, m = model.vision.decode(h)
    assert v.shape == (3, 3, 40, 40) and m.shape == (3, 4, 40, 40)
    code = model.proprio.code.encode(torch.tensor([[0.0, 0.35, 1.0, 0.5, 0.2, 0.9]]))
    assert code.shape == (1, 6, 10)
    assert torch.allclose(model.proprio.code.decode(code),
                          torch.tensor([[0.0, 0.35, 1.0, 0.5, 0.2, 0.9]]), atol=0.03)
    assert model.language(torch.zeros(3, cfg.pb_dim)).shape == (3, 5, 20)
    att = Attention(cfg)
    p = att.params(torch.tensor([att.init_bias] * 3))
    assert torch.allclose(p[:, 0], torch.full((3,), cfg.att_scale_init))
    img = torch.rand(3, 3, 64, 64)
    win = att.glimpse(img, p)
    assert win.shape == (3, 3, 40, 40) and att.inverse(win, p).shape == (3, 3, 64, 64)
    # The inverse of a full-image window gives the image back (up to resampling blur).
    full = torch.tensor([[1.0, 0.0, 0.0]]).expand(3, 3)
    smooth = torch.nn.functional.avg_pool2d(img, 9, 1, 4)
    assert (att.inverse(att.glimpse(smooth, full), full) - smooth).abs().mean() < 0.02
    tran = VWM2Transform(cfg)
    assert torch.allclose(tran(win, tran.params(torch.zeros(3, 3))), win, atol=1e-5)


@pytest.mark.timeout(60)
def test_gradients_reach_every_parameter_and_a_and_pb():
    cfg = load_config('cpu', TINY)
    torch.manual_seed(0)
    model = Model(cfg)
    frames, joints, a_mu, a_sigma, pb, words = inputs(cfg)
    # The attention and VWM-2 readouts start with zero last layers (identity transforms), so
    # their hidden layers get gradients from the second step on: take one step first.
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    for _ in range(2):
        opt.zero_grad()
        for x in (a_mu, a_sigma, pb):
            x.grad = None
        out = model(a_mu, a_sigma, pb, frames, joints)
        loss_of(cfg, model, out, frames, joints, words, pb)['total'].backward()
        opt.step()
    for name, p in model.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    for x in (a_mu, a_sigma, pb):
        assert x.grad is not None and x.grad.abs().sum() > 0
    # A of the last step only reaches the KL and binding terms; A of step 1 reaches the frames.
    frames2, joints2, a_mu2, a_sigma2, pb2, _ = inputs(cfg)
    out = model(a_mu2, a_sigma2, pb2, frames2, joints2)
    out.frames[:, -1].sum().backward()
    assert a_mu2.grad[:, 0].abs().sum() > 0


@pytest.mark.timeout(120)
@pytest.mark.parametrize('name', sorted(ABLATIONS))
def test_each_ablation_builds_and_trains_one_step(name):
    cfg = load_config('cpu', dict(TINY, **ABLATIONS[name]))
    torch.manual_seed(0)
    model = Model(cfg)
    frames, joints, a_mu, a_sigma, pb, words = inputs(cfg)
    opt = torch.optim.Adam(list(model.parameters()) + [a_mu, a_sigma, pb], lr=1e-2)
    losses = []
    eps = torch.randn(a_mu.shape, generator=torch.Generator().manual_seed(1))
    for _ in range(2):
        out = model(a_mu, a_sigma, pb, frames, joints, eps=eps)
        terms = loss_of(cfg, model, out, frames, joints, words, pb)
        assert set(terms) == set(TERMS) | {'total'}
        assert all(torch.isfinite(v) for v in terms.values())
        opt.zero_grad()
        terms['total'].backward()
        opt.step()
        losses.append(terms['total'].item())
    assert losses[1] < losses[0]
    n_masks = 2 * int(cfg.use_vwm1) + 2 * int(cfg.use_vwm2)
    v, m = model.vision.decode(torch.zeros(1, 2, 20, 20))
    assert v.shape == (1, 3, 40, 40) and m.shape == (1, n_masks, 40, 40)
    assert (model.proprio.attention is None) == (not cfg.use_attention)
    assert (model.proprio.vwm2 is None) == (not cfg.use_vwm2)


@pytest.mark.timeout(60)
def test_rollout_with_an_observed_past_then_generation():
    """K observed frames (1 < K < S): steps 2..K take them as they are, later steps generate."""
    cfg = load_config('cpu', TINY)
    torch.manual_seed(0)
    model = Model(cfg)
    model.requires_grad_(False)
    frames, joints, a_mu, a_sigma, pb, _ = inputs(cfg)
    k = 3
    past = model.rollout(a_mu, a_sigma, pb, frames[:, :k], joints[:, :k], sample=False)
    gen = model.rollout(a_mu, a_sigma, pb, frames[:, :1], joints[:, :1], sample=False)
    full = model.rollout(a_mu, a_sigma, pb, frames, joints, obs_ratio=1.0, sample=False)
    assert past.frames.shape == gen.frames.shape        # every step is still predicted
    # Step 1 sees frame 0 in all three; steps 2..K see the observed frames 1..K-1 exactly as
    # teacher forcing does (obs_ratio 1), whatever the checkpoint's obs_ratio is.
    assert torch.equal(past.frames[:, 0], gen.frames[:, 0])
    assert torch.allclose(past.frames[:, :k], full.frames[:, :k], atol=1e-6)
    assert not torch.allclose(past.frames[:, 1], gen.frames[:, 1])
    # After the past, the model feeds itself: a later observation changes nothing.
    other = frames.clone()
    other[:, k:] = -other[:, k:]
    again = model.rollout(a_mu, a_sigma, pb, other[:, :k], joints[:, :k], sample=False)
    assert torch.equal(again.frames, past.frames)
    changed = frames[:, :k].clone()
    changed[:, k - 1] = -changed[:, k - 1]
    moved = model.rollout(a_mu, a_sigma, pb, changed, joints[:, :k], sample=False)
    assert torch.equal(moved.frames[:, :k - 1], past.frames[:, :k - 1])
    assert not torch.allclose(moved.frames[:, k:], past.frames[:, k:])


@pytest.mark.timeout(60)
def test_rollout_modes_teacher_forcing_generation_and_samples():
    cfg = load_config('cpu', TINY)
    torch.manual_seed(0)
    model = Model(cfg)
    model.requires_grad_(False)
    frames, joints, a_mu, a_sigma, pb, _ = inputs(cfg)
    # Generation uses the first observation only: later frames do not matter.
    gen = model.rollout(a_mu, a_sigma, pb, frames[:, :1], joints[:, :1], sample=False)
    other = frames.clone()
    other[:, 1:] = -other[:, 1:]
    gen2 = model.rollout(a_mu, a_sigma, pb, other[:, :1], joints[:, :1], sample=False)
    assert torch.equal(gen.frames, gen2.frames)
    # With observations, the closed-loop mixing makes later frames matter from step 2 on...
    tf = model.rollout(a_mu, a_sigma, pb, frames, joints, sample=False)
    tf2 = model.rollout(a_mu, a_sigma, pb, other, joints, sample=False)
    assert torch.equal(tf.frames[:, 0], tf2.frames[:, 0])
    assert not torch.allclose(tf.frames[:, 2:], tf2.frames[:, 2:])
    # ...and obs_ratio = 0 is generation again.
    zero = model.rollout(a_mu, a_sigma, pb, frames, joints, obs_ratio=0.0, sample=False)
    assert torch.allclose(zero.frames, gen.frames, atol=1e-6)
    # Five samples of one plan are a batch of five with expanded variables; noise differs.
    a = a_mu[:1].expand(5, -1, -1)
    s = a_sigma[:1].expand(5, -1, -1)
    out = model.rollout(a, s, pb[:1].expand(5, -1), frames[:1, :1].expand(5, -1, -1, -1, -1),
                        joints[:1, :1].expand(5, -1, -1),
                        generator=torch.Generator().manual_seed(0))
    assert out.frames.shape[0] == 5 and not torch.allclose(out.d[0], out.d[1])
    same = model.rollout(a, s, pb[:1].expand(5, -1), frames[:1, :1].expand(5, -1, -1, -1, -1),
                         joints[:1, :1].expand(5, -1, -1),
                         generator=torch.Generator().manual_seed(0))
    assert torch.equal(out.frames, same.frames)
    with pytest.raises(ValueError, match='frames hold 3 steps but joints 2'):
        model.rollout(a_mu, a_sigma, pb, frames[:, :3], joints[:, :2])


def test_separable_warp_is_grid_sample():
    from fep_language_robot.model.attention import inverse_params, warp
    g = torch.Generator().manual_seed(0)
    img = torch.rand(4, 3, 64, 64, generator=g)
    params = torch.tensor([[1.0, 0, 0], [0.5, 0.2, -0.3], [0.8, -0.19, 0.1], [0.3, 0.6, 0.6]])
    for size, src, p in ((40, img, params), (64, img[:, :, :40, :40], inverse_params(params))):
        theta = torch.zeros(4, 2, 3)
        theta[:, 0, 0] = theta[:, 1, 1] = p[:, 0]
        theta[:, :, 2] = p[:, 1:]
        grid = torch.nn.functional.affine_grid(theta, (4, 3, size, size), align_corners=False)
        ref = torch.nn.functional.grid_sample(src, grid, align_corners=False)
        assert torch.allclose(warp(src, p, size), ref, atol=1e-5)


def _count_nodes(fn, name):
    """Count the autograd nodes called ``name`` in the graph of ``fn``."""
    seen, todo = set(), [fn]
    while todo:
        node = todo.pop()
        if node is not None and node not in seen:
            seen.add(node)
            todo.extend(n for n, _ in node.next_functions)
    return sum(type(n).__name__ == name for n in seen)


def _training_rollout_inputs(preset):
    """A model of ``preset`` (T = 6) and seeded inputs of a training rollout of 2 sequences."""
    cfg = load_config(preset, ['T=6'])
    torch.manual_seed(0)
    model = Model(cfg)
    g = torch.Generator().manual_seed(1)
    x = {'a_mu': torch.randn(2, 5, cfg.z_dim, generator=g).requires_grad_(True),
         'a_sigma': torch.full((2, 5, cfg.z_dim), -1.0, requires_grad=True),
         'pb': torch.randn(2, cfg.pb_dim, generator=g).requires_grad_(True),
         'frames': torch.rand(2, 6, 3, cfg.image_size, cfg.image_size, generator=g) * 2 - 1,
         'joints': torch.rand(2, 6, cfg.n_joints, generator=g),
         'eps': torch.randn(2, 5, cfg.z_dim, generator=g),
         'words': torch.randint(0, 14, (2, 5), generator=g)}
    x['codes'] = model.proprio.code.encode(x['joints'][:, 1:])
    return model, x


def _training_free_energy(model, x):
    """The training free energy (eq. 31) of one rollout of ``x``."""
    out = model.rollout(x['a_mu'], x['a_sigma'], x['pb'], x['frames'], x['joints'], eps=x['eps'])
    return free_energy(model.cfg, out, x['frames'][:, 1:], x['codes'], x['words'],
                       x['pb'])['total']


@pytest.mark.parametrize('preset', ['cpu', 'paper'])
def test_deferred_weight_gradients_equal_autograd(preset):
    # The weights used at every step get their gradient once per rollout (model/shared.py):
    # the same gradients as autograd's per-step sums, for every parameter and the table rows.
    model, x = _training_rollout_inputs(preset)
    leaves = list(model.parameters()) + [x['a_mu'], x['a_sigma'], x['pb']]
    grads, tokens = {}, {}
    for defer in (True, False):
        model.defer_weight_grads = defer
        total = _training_free_energy(model, x)
        tokens[defer] = _count_nodes(total.grad_fn, '_TokenBackward')
        grads[defer] = torch.autograd.grad(total, leaves)
    # one token per map used at every step (the model's StepLinears and the two readout products)
    assert tokens == {True: len(model.step_linears()) + 2, False: 0}
    for a, b in zip(grads[True], grads[False]):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-6 * b.abs().max().item())


def test_bfloat16_products_track_float32():
    # cfg.product_dtype bfloat16: the step products of training in bf16, the weight gradients
    # formed in float32; the loss and every gradient close to float32's, planning untouched.
    model, x = _training_rollout_inputs('paper')
    leaves = list(model.parameters()) + [x['a_mu'], x['a_sigma'], x['pb']]
    loss, grads = {}, {}
    for dtype in ('float32', 'bfloat16'):
        model.cfg.product_dtype = dtype
        total = _training_free_energy(model, x)
        loss[dtype], grads[dtype] = total.item(), torch.autograd.grad(total, leaves)
        model.requires_grad_(False)  # planning, description: frozen weights, float32 products
        plan = model.rollout(x['a_mu'], x['a_sigma'], x['pb'], x['frames'][:, :1],
                             x['joints'][:, :1], eps=x['eps'])
        model.requires_grad_(True)
        if dtype == 'float32':
            plan32 = plan.joints
        else:
            assert torch.equal(plan.joints, plan32)
    assert loss['bfloat16'] != loss['float32']           # the products did change dtype
    assert loss['bfloat16'] == pytest.approx(loss['float32'], rel=1e-2)
    for a, b in zip(grads['bfloat16'], grads['float32']):
        assert torch.linalg.vector_norm(a - b) <= 0.05 * torch.linalg.vector_norm(b) + 1e-8
    with pytest.raises(ConfigError, match='product_dtype'):
        load_config('paper', ['product_dtype=float16'])


def test_step_product_is_a_linear_map_used_at_every_step():
    from fep_language_robot.model.shared import StepProduct
    g = torch.Generator().manual_seed(0)
    w = torch.randn(3, 6, generator=g, requires_grad=True)
    b = torch.randn(3, generator=g, requires_grad=True)
    x = torch.randn(2, 3, generator=g, requires_grad=True)

    def recurrence(linear):  # three steps through the same map
        y = torch.zeros(2, 3)
        for _ in range(3):
            y = torch.tanh(linear(torch.cat([y, x], 1)))
        return y.sum()
    want = torch.autograd.grad(recurrence(lambda v: torch.nn.functional.linear(v, w, b)),
                               (w, b, x))
    lin = StepProduct(w, b)
    assert lin.defer
    loss = recurrence(lin)
    # a backward that stops short of the weights keeps nothing for them
    assert torch.allclose(torch.autograd.grad(loss, x, retain_graph=True)[0], want[2])
    assert lin.rows == []
    for got, ref in zip(torch.autograd.grad(loss, (w, b, x)), want):
        assert torch.allclose(got, ref, atol=1e-6)
    with torch.no_grad():
        assert not StepProduct(w, b).defer      # nothing to defer without a graph
    assert not StepProduct(w.detach(), b).defer  # nor for a frozen weight (planning)


def test_fixed_window_is_the_identity_warp():
    # The no-attention window resizes with matrices made once: the same values and gradients
    # as the warp of the identity map (with zeros outside the window on the way back).
    from fep_language_robot.model.attention import FixedWindow, warp
    win = FixedWindow(load_config('cpu', {'image_size': 64, 'glimpse_size': 40}))
    g = torch.Generator().manual_seed(0)
    identity = torch.tensor([[1.0, 0.0, 0.0]]).expand(3, 3)
    for fn, size, n in ((win.glimpse, 40, 64), (win.inverse, 64, 40)):
        img = torch.rand(3, 5, n, n, generator=g, requires_grad=True)
        ref = warp(img, identity, size)
        out = fn(img, identity)
        assert out.shape == (3, 5, size, size)
        assert torch.allclose(out, ref, atol=1e-6)
        upstream = torch.rand(ref.shape, generator=g)
        assert torch.allclose(torch.autograd.grad(out, img, upstream)[0],
                              torch.autograd.grad(ref, img, upstream)[0], atol=1e-5)
    assert win.inverse(torch.ones(1, 1, 40, 40), identity)[0, 0, 0, 0] < 1  # zero padding
    # At glimpse_size == image_size the warp of the identity is the identity, and it is skipped.
    same = FixedWindow(load_config('cpu', {'image_size': 32, 'glimpse_size': 32}))
    img = torch.rand(3, 5, 32, 32, generator=g)
    assert torch.allclose(warp(img, identity, 32), img, atol=1e-5)
    assert same.glimpse(img, identity) is img and same.inverse(img, identity) is img


def test_gaussian_kl_and_frame_conversion():
    mu_q, s_q = torch.tensor([0.3]), torch.tensor([0.5])
    mu_p, s_p = torch.tensor([-0.2]), torch.tensor([2.0])
    q = torch.distributions.Normal(mu_q, s_q)
    p = torch.distributions.Normal(mu_p, s_p)
    assert torch.allclose(gaussian_kl(mu_q, s_q, mu_p, s_p),
                          torch.distributions.kl_divergence(q, p))
    u8 = torch.arange(256, dtype=torch.uint8).view(1, 1, 16, 16).expand(1, 3, 16, 16)
    assert torch.equal(to_uint8_frames(to_model_frames(u8)), u8)


def test_config_presets_overrides_and_errors():
    paper = load_config('paper')
    assert (paper.lr, paper.w, paper.k) == (5e-4, 0.05, 100.0)
    assert (paper.grad_clip, paper.epochs) == (0.2, 5000)
    assert (paper.d_dim, paper.z_dim, paper.lang_units, paper.pb_dim) == (256, 20, 40, 10)
    assert paper.vision_channels == [16, 32, 64] and paper.proprio_units == [256, 128, 64]
    cpu = yaml.safe_load((ROOT / 'params' / 'cpu.yaml').read_text())
    assert cpu.pop('base') == 'paper'   # an overlay: only the keys that differ from paper.yaml
    same = {k: v for k, v in cpu.items() if getattr(paper, k) == v}
    assert not same, f'cpu.yaml repeats paper values: {same}'
    assert {k: getattr(load_config('cpu'), k) for k in cpu} == cpu
    assert load_config('cpu').T == paper.T == 50 and load_config('cpu').n_ref == 10
    cfg = load_config('cpu', ['w=0.1', 'vision_channels=[2, 4, 4]', 'use_vwm1=false', 'tau=5'])
    assert cfg.w == 0.1 and cfg.vision_channels == [2, 4, 4] and cfg.use_vwm1 is False
    assert isinstance(cfg.tau, float)
    assert load_config('cpu', ['lr=3e-3']).lr == 3e-3     # YAML would read 3e-3 as a string
    with pytest.raises(ConfigError, match='lr must be of type float'):
        load_config('cpu', ['lr=fast'])
    with pytest.raises(ConfigError, match=r'unknown key bogus .*valid keys: T, image_size'):
        load_config('cpu', ['bogus=1'])
    with pytest.raises(ConfigError, match='unknown preset "nope"'):
        load_config('nope')
    with pytest.raises(ConfigError, match='d_dim must be of type int'):
        load_config('cpu', ['d_dim=big'])
    with pytest.raises(ConfigError, match='key=value'):
        parse_overrides(['novalue'])
    with pytest.raises(ConfigError, match='same number of layers'):
        load_config('cpu', ['vision_channels=[4, 8]'])


def test_keypoints_only_proprio_reads_two_numbers_per_visual_channel():
    both = Model(load_config('cpu', dict(TINY, keypoints=True, keypoints_only=False)))
    only = Model(load_config('cpu', dict(TINY, keypoints=True, keypoints_only=True)))
    for c, a, b in zip(TINY['vision_channels'], both.proprio.layers, only.proprio.layers):
        assert b.split[1] == 2 * c < a.split[1]   # lateral input: the (x, y) of each channel
    sharp = Model(load_config('cpu', dict(TINY, keypoints=True, keypoint_temp=0.02)))
    n = sharp.vision.state_shapes()[0][1]
    h = torch.full((1, 2, n, n), -0.5)
    h[0, :, n - 2, 1] = 0.5             # one bright pixel near the bottom-left corner
    spot = torch.tensor([-1 + 2 / (n - 1), 1 - 2 / (n - 1)] * 2)
    err = [(m.keypoints(0, h) - spot).abs().max() for m in (only, sharp)]
    assert err[1] < 0.01 < err[0]       # a sharper start finds the pixel; 0.1 averages the map
    with pytest.raises(ConfigError, match='keypoint_temp must be > 0'):
        load_config('cpu', dict(TINY, keypoint_temp=0.0))
    with pytest.raises(ConfigError, match='keypoints_only needs keypoints'):
        load_config('cpu', dict(TINY, keypoints=False, keypoints_only=True))


def test_scene_keypoints_give_the_first_step_the_first_frame():
    """Step 1 sees frame 0 only through the scene keypoints (its visual states are zero)."""
    frames, joints, a_mu, a_sigma, pb, _ = inputs(load_config('cpu', TINY), b=1)
    moved = frames.clone()
    moved[:, 0] = frames[:, 0].roll(20, -1)     # the same first frame, shifted 20 pixels
    for c in (0, 4):
        torch.manual_seed(0)
        model = Model(load_config('cpu', dict(TINY, scene_keypoints=c)))
        step1 = [model.rollout(a_mu, a_sigma, pb, x[:, :1], joints[:, :1],
                               sample=False).joints[0, 0] for x in (frames, moved)]
        assert ((step1[0] - step1[1]).abs().max() > 1e-4) == (c > 0)
    assert model.proprio.layers[0].split[1] == 2 * TINY['vision_channels'][0] + 2 * 4
    kp = model.scene(frames[:, 0])
    assert kp.shape == (1, 8) and kp.abs().max() <= 1.0
    with pytest.raises(ConfigError, match='scene_keypoints must be >= 0'):
        load_config('cpu', dict(TINY, scene_keypoints=-1))
    with pytest.raises(ConfigError, match='scene_fixed needs scene_keypoints'):
        load_config('cpu', dict(TINY, scene_fixed=True))


def test_pointers_find_the_cube_their_pb_names():
    """A pointer is where the map its PB selects peaks: trained to name two cubes, each PB's
    pointer lands on its own cube and follows it when the frame moves."""
    from fep_language_robot.model.keypoints import Pointers
    cfg = load_config('cpu', dict(TINY, pointers=1))
    torch.manual_seed(0)
    ptr = Pointers(cfg)
    frame = torch.full((1, 3, 64, 64), -1.0)
    frame[0, 0, 8:14, 8:14] = 1.0               # a red cube centred on pixel (10.5, 10.5)
    frame[0, 1, 40:46, 48:54] = 1.0             # a green cube centred on (50.5, 42.5)
    centre = torch.tensor([[10.5, 10.5], [50.5, 42.5]]) / 63 * 2 - 1     # (x, y) in [-1, 1]
    pb = torch.randn(2, cfg.pb_dim, generator=torch.Generator().manual_seed(1))
    opt = torch.optim.Adam(ptr.parameters(), lr=0.02)
    for _ in range(150):
        loss = (ptr(frame.expand(2, -1, -1, -1), pb) - centre).square().sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        where = ptr(frame.expand(2, -1, -1, -1), pb)
        moved = ptr(frame.roll(8, -1).expand(2, -1, -1, -1), pb)   # both cubes 8 pixels right
    assert (where - centre).abs().max() < 0.08
    shift = moved - where
    assert torch.allclose(shift[:, 0], torch.full((2,), 16 / 63), atol=0.06)
    assert shift[:, 1].abs().max() < 0.06
    assert Model(cfg).proprio.layers[0].split[1] == 2 * TINY['vision_channels'][0] + 2
    with pytest.raises(ConfigError, match='pointers must be >= 0'):
        load_config('cpu', dict(TINY, pointers=-1))


def test_outside_training_each_pointer_reads_its_own_peak():
    """Two cubes of one colour (put Y on Y): the whole map's soft-argmax lies between them,
    the peak rule puts pointer 0 on the cube its map prefers and pointer 1 on the other; with
    one cube both rules agree.  Pointers use the peak rule in eval mode only."""
    from fep_language_robot.model.keypoints import Pointers, peak_argmax, pixel_grid, \
        soft_argmax
    grid, temp = pixel_grid(64, 64), torch.full((2,), math.log(0.25))
    h = torch.zeros(1, 2, 64, 64)
    h[0, :, 8:14, 8:14] = 4.0                   # both maps: a cube at (10.5, 10.5) ...
    h[0, :, 40:46, 48:54] = 4.0                 # ... and one of its colour at (50.5, 42.5)
    h[0, 0, 10, 10] += 0.5                      # pointer 0's map prefers the first
    a, b = torch.tensor([10.5, 10.5]) / 63 * 2 - 1, torch.tensor([50.5, 42.5]) / 63 * 2 - 1
    whole, peaks = soft_argmax(h, temp, grid).view(2, 2), peak_argmax(h, temp, grid).view(2, 2)
    assert (whole[1] - (a + b) / 2).abs().max() < 0.05
    assert (peaks[0] - a).abs().max() < 0.05 and (peaks[1] - b).abs().max() < 0.05
    one = h.clone()
    one[0, :, 40:46, 48:54] = 0.0
    assert torch.allclose(peak_argmax(one, temp, grid), soft_argmax(one, temp, grid), atol=0.02)
    cfg = load_config('cpu', dict(TINY, pointers=2))
    ptr, frame, pb = Pointers(cfg), torch.rand(2, 3, 64, 64) * 2 - 1, torch.randn(2, cfg.pb_dim)
    with torch.no_grad():
        trained = ptr(frame, pb)
        ptr.eval()
        assert torch.allclose(ptr(frame, pb),
                              peak_argmax(ptr.maps(frame, pb), ptr.log_temp, ptr.grid))
        assert not torch.allclose(ptr(frame, pb), trained)


def test_pointer_blocks_read_the_noun_for_the_object_and_the_verb_for_the_base():
    """pointer_blocks 'both': pointer 0's map follows the noun's block of PB only and pointer
    1's the verb's; 'base': pointer 1 as with 'both', pointer 0 both blocks; 'none': a change
    of either block moves both."""
    from fep_language_robot.model.keypoints import Pointers
    keys = dict(TINY, pb_dim=6, pb_additive=True, pb_noun_dims=2, pointers=2)
    frame = torch.rand(1, 3, 64, 64) * 2 - 1
    pb = torch.randn(1, 6)
    verb, noun = pb.clone(), pb.clone()
    verb[0, :4] += 1.0                          # another verb, the same noun
    noun[0, 4:] += 1.0                          # another noun, the same verb
    # Which pointer's map a change of (verb, noun) moves: [[p0, p1] for the verb, the noun].
    expected = {'both': [[False, True], [True, False]], 'base': [[True, True], [True, False]],
                'none': [[True, True], [True, True]]}
    for blocks, follows in expected.items():
        torch.manual_seed(0)
        ptr = Pointers(load_config('cpu', dict(keys, pointer_blocks=blocks)))
        with torch.no_grad():
            m, m_verb, m_noun = (ptr.maps(frame, p) for p in (pb, verb, noun))
        for a, row in zip((m_verb, m_noun), follows):
            for i, moves in enumerate(row):
                change = float((a[0, i] - m[0, i]).abs().max())
                assert change > 1e-2 if moves else change < 1e-5, (blocks, i, change)
    with pytest.raises(ConfigError, match='pointer_blocks needs pointers: 2 and pb_noun_dims'):
        load_config('cpu', dict(TINY, pointers=2, pb_noun_dims=0, pointer_blocks='base'))
    with pytest.raises(ConfigError, match='pointer_blocks must be one of none, both, base'):
        load_config('cpu', dict(keys, pointer_blocks='verb'))


def test_drive_blocks_verb_keeps_the_noun_out_of_every_gate():
    """drive_blocks 'verb': the task drive's gate biases follow the verb's block of PB and not
    the noun's; 'all': both move them."""
    from fep_language_robot.model.task import TaskDrive
    keys = dict(TINY, pb_dim=6, pb_additive=True, pb_noun_dims=2)
    pb = torch.randn(3, 6)
    verb, noun = pb.clone(), pb.clone()
    verb[:, :4] += 1.0
    noun[:, 4:] += 1.0
    for blocks, noun_moves in (('verb', False), ('all', True)):
        torch.manual_seed(0)
        drive = TaskDrive(load_config('cpu', dict(keys, drive_blocks=blocks)))
        with torch.no_grad():
            base, by_verb, by_noun = (torch.cat([b.flatten(1) for b in sum(drive(p), [])], 1)
                                      for p in (pb, verb, noun))
        assert float((by_verb - base).abs().max()) > 1e-2
        change = float((by_noun - base).abs().max())
        assert change > 1e-2 if noun_moves else change < 1e-6, (blocks, change)
    with pytest.raises(ConfigError, match='drive_blocks needs pb_drive: true and pb_noun_dims'):
        load_config('cpu', dict(TINY, pb_noun_dims=0, pointer_blocks='none', drive_blocks='verb'))
    with pytest.raises(ConfigError, match='drive_blocks must be one of all, verb'):
        load_config('cpu', dict(keys, drive_blocks='noun'))


def test_the_pointers_term_counts_the_named_cubes_only():
    """Pointer 0 is held to the object, pointer 1 to a put's base; a move's base is masked."""
    from fep_language_robot.model.loss import pointer_error
    cfg = load_config('cpu', dict(TINY, pointers=2, pointer_weight=3.0))
    torch.manual_seed(0)
    model = Model(cfg)
    frames, joints, a_mu, a_sigma, pb, words = inputs(cfg)
    out = model(a_mu, a_sigma, pb, frames, joints)
    assert out.pointers.shape == (2, 2, 2)
    targets = torch.tensor([[[0.5, -0.5], [0.0, 0.0]], [[-0.5, 0.5], [0.9, 0.9]]])
    mask = torch.tensor([[1.0, 0.0], [1.0, 1.0]])
    per_seq = pointer_error(out.pointers, targets, mask)
    sq = (out.pointers - targets).square().sum(-1)
    assert torch.allclose(per_seq, torch.stack([sq[0, 0], sq[1, 0] + sq[1, 1]]))
    codes = model.proprio.code.encode(joints[:, 1:])
    with_term = free_energy(cfg, out, frames[:, 1:], codes, words, pb, cubes=(targets, mask))
    without = free_energy(cfg, out, frames[:, 1:], codes, words, pb)
    assert float(without['pointers']) == 0.0
    assert torch.allclose(with_term['total'] - without['total'], 3.0 * per_seq.mean())
    with_term['pointers'].backward()            # the term trains the pointers and the PB
    assert model.pointers.query.weight.grad.abs().sum() > 0 and pb.grad.abs().sum() > 0
    with pytest.raises(ConfigError, match='pointer_weight needs pointers'):
        load_config('cpu', dict(TINY, pointer_weight=1.0))


def test_replanning_pointers_read_the_latest_observed_frame():
    """Planning reads frame 0; with an observed past (replanning) the pointers read its last
    frame, where a cube moved since frame 0 now is."""
    cfg = load_config('cpu', dict(TINY, pointers=2))
    torch.manual_seed(0)
    model = Model(cfg).eval()
    frames, joints, a_mu, a_sigma, pb, _ = inputs(cfg, k=3)
    with torch.no_grad():
        past = model(a_mu, a_sigma, pb, frames, joints, sample=False).pointers
        first = model(a_mu, a_sigma, pb, frames[:, :1], joints[:, :1], sample=False).pointers
        expect = model.pointers(frames[:, 2], pb).view_as(past)
        assert torch.allclose(past, expect, atol=1e-6)
        assert torch.allclose(first, model.pointers(frames[:, 0], pb).view_as(first), atol=1e-6)
        assert (past - first).abs().max() > 1e-3


def test_auto_product_dtype_follows_the_cpu():
    """'auto' gives bf16 step products only where the CPU has bf16 matrix units."""
    from fep_language_robot.model.config import cpu_bf16_units, product_dtype
    flags = next((line for line in open('/proc/cpuinfo') if line.startswith('flags')), '')
    has = 'amx_bf16' in flags.split()     # AVX512-BF16 alone measured slower than float32
    assert cpu_bf16_units() == has
    assert product_dtype(load_config('cpu', {'product_dtype': 'auto'})) == (
        'bfloat16' if has else 'float32')
    assert product_dtype(load_config('cpu', {'product_dtype': 'bfloat16'})) == 'bfloat16'
    with pytest.raises(ConfigError, match='product_dtype'):
        load_config('cpu', {'product_dtype': 'float16'})


def test_forget_bias_shifts_only_the_forget_gates_and_the_curriculum_moves_to_obs_ratio():
    torch.manual_seed(0)
    plain = Model(load_config('cpu', dict(TINY, forget_bias=0.0)))
    torch.manual_seed(0)
    shifted = Model(load_config('cpu', dict(TINY, forget_bias=1.5)))
    pairs = ([(a.gates.bias, b.gates.bias)
              for a, b in zip(plain.proprio.layers, shifted.proprio.layers)]
             + [(a.norm.bias, b.norm.bias)
                for a, b in zip(plain.vision.layers, shifted.vision.layers)])
    for a, b in pairs:
        n = a.shape[0] // 4     # gates: input, forget, output, candidate
        delta = (b - a).detach()
        assert torch.allclose(delta[n:2 * n], torch.full((n,), 1.5))
        assert torch.equal(delta[:n], torch.zeros(n)) and torch.equal(delta[2 * n:],
                                                                      torch.zeros(2 * n))
    cfg = load_config('cpu', dict(TINY, obs_ratio=0.0, obs_ratio_start=1.0, obs_ratio_epochs=4))
    assert [cfg.obs_ratio_at(e) for e in range(6)] == [1.0, 0.75, 0.5, 0.25, 0.0, 0.0]
    assert load_config('cpu', TINY).obs_ratio_at(0) == TINY['obs_ratio']   # no curriculum
    with pytest.raises(ConfigError, match='obs_ratio_start must be in'):
        load_config('cpu', dict(TINY, obs_ratio_start=1.5))
    with pytest.raises(ConfigError, match='forget_bias must be in'):
        load_config('cpu', dict(TINY, forget_bias=50.0))


def test_lr_schedule_warms_up_then_decays_to_its_floor():
    cfg = load_config('cpu', dict(TINY, lr_schedule='cosine', lr_warmup_epochs=2,
                                  lr_min_ratio=0.1, epochs=7, lr_decay_start=-1))
    scales = [cfg.lr_scale(e) for e in range(7)]
    assert scales[:3] == pytest.approx([1 / 3, 2 / 3, 1.0])
    assert scales[-1] == pytest.approx(0.1) and scales[4] == pytest.approx(0.55)
    assert all(a > b for a, b in zip(scales[2:], scales[3:]))
    assert load_config('cpu', dict(TINY, lr_schedule='constant')).lr_scale(100) == 1.0
    late = load_config('cpu', dict(TINY, lr_schedule='cosine', lr_decay_start=4, epochs=7))
    assert [late.lr_scale(e) for e in range(4)] == [1.0] * 4 and late.lr_scale(6) == \
        pytest.approx(late.lr_min_ratio)
    with pytest.raises(ConfigError, match='lr_decay_start must be >= -1'):
        load_config('cpu', dict(TINY, lr_decay_start=-2))
    with pytest.raises(ConfigError, match=r'adam_beta2 must be in \(0, 1\)'):
        load_config('cpu', dict(TINY, adam_beta2=1.0))
    with pytest.raises(ConfigError, match='lr_schedule must be one of constant, cosine'):
        load_config('cpu', dict(TINY, lr_schedule='step'))
