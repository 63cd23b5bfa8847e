"""Each free-energy term of eq. 31 against values computed by hand on tiny inputs."""

import math

import pytest
import torch

from fep_language_robot.model import loss as L
from fep_language_robot.model.config import load_config
from fep_language_robot.model.network import Rollout


def test_focal_weights_by_hand():
    # size 4: pixel positions 0, .25, .5, .75; focus x = 0.5, y = 0.25
    c = L.focal_weights(torch.tensor([[[0.5, 0.25]]]), 4, alpha=2.0, base=1.0)[0, 0]
    assert c.shape == (4, 4)
    assert c[1, 2].item() == pytest.approx(1.0)                      # at the focus
    assert c[0, 0].item() == pytest.approx(1.0 + 2.0 * (0.25 ** 2 + 0.5 ** 2))
    assert c[3, 0].item() == pytest.approx(1.0 + 2.0 * (0.5 ** 2 + 0.5 ** 2))


def test_vision_error_weights_pixels_and_sums_steps():
    pred = torch.zeros(1, 2, 3, 2, 2)
    target = torch.zeros(1, 2, 3, 2, 2)
    target[0, 0, :, 0, 0] = 1.0     # step 1: one pixel off by 1 in all 3 channels
    target[0, 1, 0, 1, 1] = 2.0     # step 2: one channel of one pixel off by 2
    plain = L.vision_error(pred, target)
    # mean over 3 channels x 4 pixels: step 1 = 3 / 12, step 2 = 4 / 12
    assert plain.item() == pytest.approx(3 / 12 + 4 / 12)
    focus = torch.tensor([[[0.0, 0.0], [0.0, 0.0]]])   # focus on pixel (0, 0)
    weighted = L.vision_error(pred, target, focus, alpha=1.0, base=1.0)
    # pixel (0, 0) has weight 1; pixel (1, 1) at (0.5, 0.5) has 1 + 0.25 + 0.25
    assert weighted.item() == pytest.approx(3 / 12 + 1.5 * 4 / 12)


def test_joint_error_is_kl_summed_over_codes_mean_over_joints():
    target = torch.tensor([[[[0.5, 0.5], [1.0, 0.0]]]])             # (B, S, J=2, R=2)
    logp = torch.log(torch.tensor([[[[0.25, 0.75], [0.5, 0.5]]]]))
    kl0 = 0.5 * math.log(0.5 / 0.25) + 0.5 * math.log(0.5 / 0.75)
    kl1 = math.log(1.0 / 0.5)
    assert L.joint_error(logp, target).item() == pytest.approx((kl0 + kl1) / 2)


def test_language_error_squared_softmax_error():
    logits = torch.zeros(1, 2, 4)            # uniform softmax 0.25 over 4 words, 2 word steps
    words = torch.tensor([[1, 3]])
    per_step = 0.75 ** 2 + 3 * 0.25 ** 2
    assert L.language_error(logits, words).item() == pytest.approx(2 * per_step)


def test_binding_error_mean_over_dims_sum_over_steps():
    pb_tilde = torch.tensor([[[1.0, 0.0], [0.0, 0.0], [0.5, 0.5]]])  # (B, S=3, 2)
    pb = torch.tensor([[0.0, 0.0]])
    assert L.binding_error(pb_tilde, pb).item() == pytest.approx(0.5 + 0.0 + 0.25)


def rollout(mu_q, sigma_q):
    b, s, z = mu_q.shape
    zeros = torch.zeros
    return Rollout(frames=zeros(b, s, 3, 2, 2), joint_logp=zeros(b, s, 1, 2).log_softmax(-1),
                   joints=zeros(b, s, 1), d=zeros(b, s, 1), pb_tilde=zeros(b, s, 2),
                   mu_q=mu_q, sigma_q=sigma_q, mu_p=zeros(b, s, z), sigma_p=torch.ones(b, s, z),
                   word_logits=zeros(b, 5, 20), attention=zeros(b, s, 3))


def test_kl_term_weights_the_first_step_apart():
    # KL(N(1, 1) || N(0, 1)) = 0.5; KL(N(0, 2^2) || N(0, 1)) = 0.5 (4 - 1 - ln 4)
    mu = torch.tensor([[[1.0], [1.0], [0.0]]])
    sigma = torch.tensor([[[1.0], [1.0], [2.0]]])
    kl2 = 0.5 * (4.0 - 1.0 - math.log(4.0))
    out = rollout(mu, sigma)
    assert L.kl_term(out, w=0.05, w_first=1.0).item() == pytest.approx(0.5 + 0.05 * (0.5 + kl2))
    assert L.kl_term(out, w=0.05, w_first=0.0).item() == pytest.approx(0.05 * (0.5 + kl2))


def test_free_energy_total_weights_each_term():
    cfg = load_config('cpu', {'vision_weight': 2.0, 'joint_weight': 3.0, 'language_weight': 5.0,
                              'k': 7.0, 'w': 0.5, 'w_first': 1.0})
    out = rollout(torch.tensor([[[1.0], [0.0]]]), torch.ones(1, 2, 1))
    out.pb_tilde = torch.ones(1, 2, 2)
    frames = torch.ones(1, 2, 3, 2, 2)                          # error 1 everywhere
    codes = torch.tensor([[[[1.0, 0.0]], [[1.0, 0.0]]]])        # against a uniform prediction
    words = torch.zeros(1, 5, dtype=torch.long)
    pb = torch.zeros(1, 2)
    t = L.free_energy(cfg, out, frames, codes, words, pb, focal=False)
    assert t['vision'].item() == pytest.approx(2.0)              # 1 per step, 2 steps
    assert t['joints'].item() == pytest.approx(2 * math.log(2.0))
    assert t['language'].item() == pytest.approx(5 * (0.95 ** 2 + 19 * 0.05 ** 2))
    assert t['binding'].item() == pytest.approx(7.0 * 2.0)       # k * (1 per step) * 2 steps
    assert t['kl'].item() == pytest.approx(0.5)                  # step 1 only (w_first = 1)
    expected = (2.0 * t['vision'] + 3.0 * t['joints'] + 5.0 * t['language'] + t['binding']
                + t['kl'])
    assert t['total'].item() == pytest.approx(expected.item())
