"""The associative PV-RNN: a single-layer MTRNN cell with stochastic units (paper eqs. 10-15).

d_t = (1 - 1/tau) d_{t-1} + (1/tau) (W a_{t-1} + W z_t + W v_{L,t-1} + W m_{L,t-1}),
a_t = tanh(d_t) (the four input maps are one fused linear map).  The prior is N(0, 1) at t = 1 and
N(tanh(W d_{t-1}), exp(W d_{t-1})) after; the approximate posterior is N(tanh(A_mu_t),
exp(A_sigma_t)) with A given per sequence and step (A_sigma is a log standard deviation).
PB-tilde_t = tanh(W d_t).  Because neither the posterior nor the prior feeds back into the
recurrence except through z, the posterior samples are drawn for all steps before the loop and
the prior and PB-tilde are computed for all steps after it, in one batched product each.
"""

import torch
from torch import nn

from fep_language_robot.model.shared import StepLinear


class Associative(nn.Module):
    """The MTRNN cell, the prior network and the PB-tilde readout."""

    def __init__(self, cfg, vision_top_flat):
        super().__init__()
        self.d_dim, self.z_dim, self.tau = cfg.d_dim, cfg.z_dim, cfg.tau
        self.input = StepLinear(cfg.d_dim + cfg.z_dim + vision_top_flat + cfg.proprio_units[-1],
                                cfg.d_dim)
        self.prior = nn.Linear(cfg.d_dim, 2 * cfg.z_dim)
        self.pb = nn.Linear(cfg.d_dim, cfg.pb_dim)

    def step(self, d, inputs):
        """Return d_t from d_{t-1} and the concatenated [a_{t-1}, z_t, v_{L,t-1}, m_{L,t-1}]."""
        return torch.lerp(d, self.input(inputs), 1.0 / self.tau)

    @staticmethod
    def posterior(a_mu, a_sigma, eps=None):
        """Return (mu_q, sigma_q, z_q) for all steps; z_q = mu_q when ``eps`` is None."""
        mu, sigma = torch.tanh(a_mu), torch.exp(a_sigma)
        return mu, sigma, (mu if eps is None else torch.addcmul(mu, sigma, eps))

    def prior_stats(self, d):
        """Return the prior (mu_p, sigma_p) (B, S, z) from d_1..d_S (B, S, d_dim).

        Step 1 is N(0, 1); step t > 1 uses d_{t-1}.
        """
        out = self.prior(d[:, :-1])
        b = d.shape[0]
        mu = torch.cat([d.new_zeros(b, 1, self.z_dim), torch.tanh(out[..., :self.z_dim])], 1)
        sigma = torch.cat([d.new_ones(b, 1, self.z_dim), torch.exp(out[..., self.z_dim:])], 1)
        return mu, sigma

    def pb_tilde(self, d):
        """Return PB-tilde (B, S, pb_dim) from d (B, S, d_dim)."""
        return torch.tanh(self.pb(d))
