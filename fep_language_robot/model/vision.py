"""The visual pathway: stacked ConvLSTM layers with layer-normalised gates (paper eq. 7).

Layer l receives bottom-up input from layer l-1 at the same step (a stride-2 convolution halves
the resolution), top-down input from layer l+1 at the previous step (a stride-2 transposed
convolution doubles it; the top layer gets the associative state a_{t-1} instead) and a lateral
input from proprioceptive layer l at the previous step.  Vector inputs (lateral, associative) are
projected to gate maps by one linear map, which equals a transposed convolution whose kernel covers
the whole map (the paper: "kernel sizes selected to match the feature dimensionality").
"""

import torch
from torch import nn
import torch.nn.functional as F

from fep_language_robot.model.shared import StepLinear

N_GATES = 4  # input, forget, output, candidate


def lstm_update(pre, c, units_dim=1):
    """Apply the LSTM cell non-linearities to gate pre-activations; return (h, c).

    The gates are stacked along ``units_dim`` in the order input, forget, output, candidate.
    """
    n = pre.shape[units_dim] // N_GATES
    sig, g = pre.split([3 * n, n], units_dim)  # split, not slices: one cheap backward node
    i, f, o = torch.sigmoid(sig).chunk(3, units_dim)
    g = torch.tanh(g)
    c = torch.addcmul(f * c, i, g)
    return o * torch.tanh(c), c


def add_forget_bias(bias, value):
    """Add ``value`` to the forget-gate part of a gate bias vector (gate order of lstm_update)."""
    n = bias.shape[0] // N_GATES
    with torch.no_grad():
        bias[n:2 * n] += value


def deconv_padding(kernel):
    """Return the padding that makes a stride-2 transposed conv exactly double the size."""
    return (kernel - 2) // 2


class ConvLSTMLayer(nn.Module):
    """One ConvLSTM layer at ``size`` x ``size`` with ``channels`` maps.

    ``in_channels``: channels of the bottom-up input (at twice the resolution).
    ``topdown_channels``: channels of the layer above (at half the resolution), or 0 for the top
    layer, whose top-down input is the vector part.  ``vec_dim``: size of the vector inputs
    (lateral proprioceptive state, plus the associative state for the top layer).
    """

    def __init__(self, in_channels, channels, size, kernel, deconv_kernel, topdown_channels,
                 vec_dim, fused=False, forget_bias=0.0):
        super().__init__()
        self.channels, self.size, self.fused = channels, size, fused
        gates = N_GATES * channels
        self.vec = StepLinear(vec_dim, gates * size * size, bias=False)
        # Layer normalisation of each gate's pre-activation over (channels, height, width).
        self.norm = nn.GroupNorm(N_GATES, gates)
        add_forget_bias(self.norm.bias, forget_bias)
        if fused:  # one conv over [space-to-depth(x), h, upsampled top-down]
            self.conv = nn.Conv2d(4 * in_channels + channels + topdown_channels, gates, kernel,
                                  padding=kernel // 2)
            return
        self.conv_in = nn.Conv2d(in_channels, gates, kernel, stride=2, padding=kernel // 2)
        self.conv_h = nn.Conv2d(channels, gates, kernel, padding=kernel // 2, bias=False)
        self.topdown = (nn.ConvTranspose2d(topdown_channels, gates, deconv_kernel, stride=2,
                                           padding=deconv_padding(deconv_kernel), bias=False)
                        if topdown_channels else None)

    def forward(self, x, vec, h, c, topdown=None, bias=None):
        """Return (h, c) at this step from the bottom-up input and the previous-step inputs.

        ``bias`` (B, 4 * channels, 1, 1): added to the normalised gates (the task drive).
        """
        if self.fused:
            parts = [F.pixel_unshuffle(x, 2), h]
            if topdown is not None:
                parts.append(F.interpolate(topdown, scale_factor=2.0, mode='nearest'))
            pre = self.conv(torch.cat(parts, 1)) + self.vec(vec).view(
                -1, N_GATES * self.channels, self.size, self.size)
        else:
            pre = self.conv_in(x) + self.conv_h(h)
            pre = pre + self.vec(vec).view(-1, N_GATES * self.channels, self.size, self.size)
            if self.topdown is not None:
                pre = pre + self.topdown(topdown)
        pre = self.norm(pre)
        return lstm_update(pre if bias is None else pre + bias, c)


class VisionPathway(nn.Module):
    """The stack of ConvLSTM layers and the decoder of the attended image and the masks.

    The decoder is one transposed convolution from the lowest layer to the glimpse resolution with
    3 RGB channels (tanh, eq. 16) and ``n_masks`` sigmoid mask channels (eqs. 17-18); each output
    channel has its own weights.
    """

    def __init__(self, cfg, n_masks):
        super().__init__()
        chans = cfg.vision_channels
        self.sizes = [cfg.glimpse_size // 2 ** (i + 1) for i in range(len(chans))]
        layers = []
        for i, ch in enumerate(chans):
            top = i == len(chans) - 1
            vec_dim = cfg.proprio_units[i] + (cfg.d_dim if top else 0)
            layers.append(ConvLSTMLayer(3 if i == 0 else chans[i - 1], ch, self.sizes[i],
                                        cfg.kernel, cfg.deconv_kernel,
                                        0 if top else chans[i + 1], vec_dim,
                                        cfg.conv_mode == 'fused', cfg.forget_bias))
        self.layers = nn.ModuleList(layers)
        self.n_masks = n_masks
        self.fused = cfg.conv_mode == 'fused'
        if self.fused:  # conv to 4x the channels at the low resolution, then pixel shuffle
            self.decoder = nn.Conv2d(chans[0], 4 * (3 + n_masks), cfg.kernel,
                                     padding=cfg.kernel // 2)
        else:
            self.decoder = nn.ConvTranspose2d(chans[0], 3 + n_masks, cfg.deconv_kernel,
                                              stride=2, padding=deconv_padding(cfg.deconv_kernel))

    def state_shapes(self):
        """Return the (channels, size, size) of each layer's state."""
        return [(layer.channels, s, s) for layer, s in zip(self.layers, self.sizes)]

    def decode(self, h0):
        """Return the attended image v_net (B, 3, G, G) in [-1, 1] and masks (B, n_masks, G, G)."""
        out = self.decoder(h0)
        if self.fused:
            out = F.pixel_shuffle(out, 2)
        rgb, masks = out.split([3, self.n_masks], 1)
        return torch.tanh(rgb), torch.sigmoid(masks)


def flat(x):
    """Flatten all but the batch dimension."""
    return x.flatten(1)
