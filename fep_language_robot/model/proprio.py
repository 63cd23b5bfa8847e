"""The proprioceptive pathway: stacked LSTMs, the softmax joint code and the MLP readouts.

Joint angles (normalised to [0, 1]) enter and leave as a softmax code of ``n_ref`` reference
points per joint (paper eqs. 2 and 23): p_k proportional to exp(-(c_k - x)^2 / ref_var), decoded
as sum_k p_k c_k.  Layer l at step t gets the layer below at t (bottom-up), visual layer l at t-1
(lateral, flattened) and the layer above at t-1 (top-down; the associative state a_{t-1} for the
top layer, eq. 8).  All four inputs of a layer go through one fused linear map.

The readouts (eqs. 4-6) are MLPs on the first layer, one hidden layer of ``readout_hidden`` units
with LayerNorm and ReLU: joint code logits, attention parameters, VWM-2 transform parameters (the
last two only when those modules exist).  For speed the rollout evaluates them as one matrix
product, a group norm (= one LayerNorm per MLP) and one block-diagonal product.
"""

import torch
from torch import nn
import torch.nn.functional as F

from fep_language_robot.model.shared import StepLinear, StepProduct
from fep_language_robot.model.vision import add_forget_bias, lstm_update


class JointCode(nn.Module):
    """The softmax code of joint angles and its inverse."""

    def __init__(self, n_ref, ref_var):
        super().__init__()
        self.register_buffer('ref', torch.linspace(0.0, 1.0, n_ref), persistent=False)
        self.ref_var = ref_var

    def encode(self, x):
        """Return the code (..., J, R) of normalised joint values x (..., J)."""
        return torch.softmax(-(self.ref - x.unsqueeze(-1)) ** 2 / self.ref_var, -1)

    def decode(self, probs):
        """Return joint values (..., J) from code probabilities (..., J, R)."""
        return probs @ self.ref


class LSTMLayer(nn.Module):
    """One LSTM layer whose gates are one linear map of [bottom-up, lateral, top-down, h]."""

    def __init__(self, in_dim, lateral_dim, topdown_dim, units, forget_bias=0.0):
        super().__init__()
        self.units = units
        self.gates = StepLinear(in_dim + lateral_dim + topdown_dim + units, 4 * units)
        add_forget_bias(self.gates.bias, forget_bias)
        self.split = (in_dim, lateral_dim, topdown_dim, units)

    def forward(self, inputs, c, bias=None):
        """Return (h, c) from the concatenated inputs (B, sum(split)); ``bias``: the task drive."""
        pre = self.gates(inputs)
        return lstm_update(pre if bias is None else pre + bias, c)

    def extra_repr(self):
        """Name the parts of the fused input."""
        return 'inputs (bottom-up, lateral, top-down, recurrent) = {}'.format(self.split)


class Readout(nn.Module):
    """An MLP: Linear -> LayerNorm -> ReLU -> Linear."""

    def __init__(self, in_dim, hidden, out_dim, zero_last=False, bias=None):
        super().__init__()
        self.hidden = nn.Linear(in_dim, hidden)
        self.norm = nn.LayerNorm(hidden)
        self.out = nn.Linear(hidden, out_dim)
        if zero_last:  # start at the given bias (attention and VWM-2 start near identity)
            nn.init.zeros_(self.out.weight)
            with torch.no_grad():
                self.out.bias.copy_(torch.tensor(bias))

    def forward(self, x):
        """Apply the MLP."""
        return self.out(F.relu(self.norm(self.hidden(x))))


class ProprioPathway(nn.Module):
    """The LSTM stack, the joint code and the readouts."""

    def __init__(self, cfg, vision_flat, att_bias):
        super().__init__()
        units = cfg.proprio_units
        self.code = JointCode(cfg.n_ref, cfg.ref_var)
        self.n_joints, self.n_ref = cfg.n_joints, cfg.n_ref
        layers = []
        for i, u in enumerate(units):
            in_dim = cfg.n_joints * cfg.n_ref if i == 0 else units[i - 1]
            top = units[i + 1] if i + 1 < len(units) else cfg.d_dim
            layers.append(LSTMLayer(in_dim, vision_flat[i], top, u, cfg.forget_bias))
        self.layers = nn.ModuleList(layers)
        self.joints = Readout(units[0], cfg.readout_hidden, cfg.n_joints * cfg.n_ref)
        self.attention = (Readout(units[0], cfg.readout_hidden, 3, True, att_bias)
                          if cfg.use_attention else None)
        self.vwm2 = (Readout(units[0], cfg.readout_hidden, 3, True, [0.0, 0.0, 0.0])
                     if cfg.use_vwm2 else None)

    def readouts(self):
        """Return the readout MLPs in use, in output order (joints, attention, VWM-2)."""
        return [r for r in (self.joints, self.attention, self.vwm2) if r is not None]

    def fused_readout(self, defer=True, low=None):
        """Return the readouts' weights stacked for one-shot evaluation (see ``apply_readout``).

        The two products are ``StepProduct``s: used at every step, their gradients are formed
        once per rollout (``defer``), their products in dtype ``low`` (None: the weights').
        """
        mlps = self.readouts()
        w1 = torch.cat([m.hidden.weight for m in mlps])
        b1 = torch.cat([m.hidden.bias for m in mlps])
        g = torch.cat([m.norm.weight for m in mlps])
        b = torch.cat([m.norm.bias for m in mlps])
        w2 = torch.block_diag(*[m.out.weight for m in mlps])
        b2 = torch.cat([m.out.bias for m in mlps])
        return (len(mlps), StepProduct(w1, b1, defer, low), g, b,
                StepProduct(w2, b2, defer, low), mlps[0].norm.eps)

    @staticmethod
    def apply_readout(fused, h):
        """Evaluate all readouts on h (B, units[0]); return the concatenated outputs."""
        n, hidden, g, b, out, eps = fused
        return out(F.relu(F.group_norm(hidden(h), n, g, b, eps)))
