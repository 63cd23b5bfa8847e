"""Visual attention, its inverse, and the two visual working memories (paper eqs. 1, 16-22).

The attention transformer is an affine spatial transformer parameterised by a scale s (fraction
of the image width the window covers) and a focal position (cx, cy) in [-1, 1] image coordinates:
it samples a ``glimpse_size`` window of the ``image_size`` image (64 -> 40 at s = 1 is the paper's
0.625 downscale).  Its inverse maps the window back into image space with zeros outside it, so that
inverse-attended masks leave the image outside the window to VWM-1.  (The authors' code uses a
foveated warp instead; the paper describes scale and focal position, which this is.)

VWM-2 lives in window space and is moved by its own affine transform (scale and shift, identity
at zero parameters).  The fusion of equations 19-22, with masks from the visual decoder:

- eq. 21: v_att = g_net * v_net + (1 - g_net) * TRAN(vwm2)
- eq. 22: v_pred = g_pred * ATT^-1(v_att) + (1 - g_pred) * vwm1      (masks inverse-attended)
- eq. 19: vwm1' = (1 - g_vwm1) * vwm1 + g_vwm1 * ATT^-1(v_att)
- eq. 20: vwm2' = g_vwm2 * TRAN(vwm2) + (1 - g_vwm2) * v_att

Ablations drop a memory (its masks and fusion disappear) or the attention (the window is then the
fixed whole image, a plain resize).
"""

import math

import torch
from torch import nn


def inverse_params(params):
    """Return the (scale, x, y) of the inverse map of ``params``: (1/s, -x/s, -y/s)."""
    inv_s = params[:, :1].reciprocal()
    return torch.cat([inv_s, -params[:, 1:] * inv_s], 1)


def warp_weights(params, n, size):
    """Return the 1-D bilinear weights (B, 2, size, n) of the map ``params`` (see ``warp``).

    Row 0 interpolates the output columns, row 1 the output rows: output pixel centre u in
    [-1, 1] samples the input at s u + x (columns) and s u + y (rows).
    """
    u = (torch.arange(size, device=params.device, dtype=params.dtype) * 2 + 1) / size - 1
    scale, shift = params.split([1, 2], 1)
    # Source pixel coordinates (B, 2, size) of the output columns (row 0) and rows (row 1).
    pix = torch.addcmul(shift.unsqueeze(-1) * (n / 2) + (n - 1) / 2, scale.unsqueeze(-1),
                        u * (n / 2))
    # Bilinear weights: (1 - f) on tap floor(p), f on floor(p) + 1 (grid_sample's gradient
    # convention: one-sided at integer positions, so an identity map still has a gradient).
    left = pix.detach().floor().unsqueeze(-1)
    frac = pix.unsqueeze(-1) - left
    taps = torch.arange(n, device=params.device, dtype=params.dtype)
    return torch.where(taps == left, 1 - frac, torch.where(taps == left + 1, frac, 0.0))


def warp(img, params, size):
    """Sample ``img`` (B, C, N, N) through the map of ``params`` into (B, C, size, size).

    ``params`` (B, 3) = (s, x, y): output pixel centre u in [-1, 1] samples the input at s u + x
    (columns) and s u + y (rows), bilinearly, zero outside the input: exactly what
    ``affine_grid`` + ``grid_sample(align_corners=False)`` compute for the matrix
    [[s, 0, x], [0, s, y]].  The map is separable, so it is done as two small matrix products
    with 1-D hat-function interpolation matrices, which is several times faster on a CPU.
    """
    n = img.shape[-1]
    cols, rows = warp_weights(params, n, size).unbind(1)      # (B, size, n) each
    b, c = img.shape[:2]
    out = (img.reshape(b, c * n, n) @ cols.transpose(1, 2)).view(b, c, n, size)
    return rows.unsqueeze(1) @ out


def resize(img, weights):
    """Apply one fixed separable map (``weights`` (size, n), the same for rows and columns).

    ``warp`` for a map shared by the whole batch: one matrix product per axis over all images.
    """
    b, c, n, _ = img.shape
    size = weights.shape[0]
    out = img.reshape(b * c * n, n) @ weights.t()                  # columns: (B C N, size)
    out = out.view(b, c, n, size).transpose(2, 3).reshape(b * c * size, n) @ weights.t()
    return out.view(b, c, size, size).transpose(2, 3)              # rows


class Attention(nn.Module):
    """Map the raw attention readout (B, 3) to (scale, x, y) and apply it or its inverse.

    scale = s_min + (1 - s_min) * sigmoid(raw_0); (x, y) = (1 - scale) * tanh(raw_1, raw_2) keeps
    the window inside the image (a choice; the paper gives no parameterisation).
    """

    def __init__(self, cfg):
        super().__init__()
        self.image_size, self.glimpse_size = cfg.image_size, cfg.glimpse_size
        self.s_min = cfg.att_scale_min
        frac = (cfg.att_scale_init - self.s_min) / (1.0 - self.s_min)
        self.init_bias = [math.log(frac / (1.0 - frac)), 0.0, 0.0]

    def params(self, raw):
        """Return (scale, x, y) (B, 3) from the raw readout."""
        s = self.s_min + (1.0 - self.s_min) * torch.sigmoid(raw[:, :1])
        return torch.cat([s, (1.0 - s) * torch.tanh(raw[:, 1:])], 1)

    def glimpse(self, img, params):
        """Return the attended window of ``img`` (B, C, G, G)."""
        return warp(img, params, self.glimpse_size)

    def inverse(self, win, params):
        """Map a window (B, C, G, G) back to image space (B, C, N, N), zero outside it."""
        return warp(win, inverse_params(params), self.image_size)


class FixedWindow(nn.Module):
    """The no-attention ablation: the window is always the whole image (a bilinear resize).

    The map is the identity (1, 0, 0) of ``warp``, the same for every image and step, so its
    interpolation matrices are made once; at ``glimpse_size == image_size`` it is the identity
    and is skipped.
    """

    def __init__(self, cfg):
        super().__init__()
        self.image_size, self.glimpse_size = cfg.image_size, cfg.glimpse_size
        self.same = cfg.image_size == cfg.glimpse_size
        identity = torch.tensor([[1.0, 0.0, 0.0]])
        self.register_buffer('down', warp_weights(identity, cfg.image_size,
                                                  cfg.glimpse_size)[0, 0], persistent=False)
        self.register_buffer('up', warp_weights(identity, cfg.glimpse_size,
                                                cfg.image_size)[0, 0], persistent=False)

    def params(self, batch, like):
        """Return identity (1, 0, 0) parameters for ``batch`` rows."""
        return like.new_tensor([1.0, 0.0, 0.0]).expand(batch, 3)

    def glimpse(self, img, params):
        """Return the whole image resized to the window resolution."""
        return img if self.same else resize(img, self.down)

    def inverse(self, win, params):
        """Return the window resized back to the image resolution."""
        return win if self.same else resize(win, self.up)


class VWM2Transform(nn.Module):
    """The affine transform TRAN of VWM-2: scale exp(r * tanh(raw_0)), shift r' * tanh(raw_1:3)."""

    def __init__(self, cfg):
        super().__init__()
        self.size = cfg.glimpse_size
        self.scale_range, self.shift_range = cfg.vwm2_scale_range, cfg.vwm2_shift_range

    def params(self, raw):
        """Return (scale, x, y) of the transform from the raw readout (identity at zero)."""
        t = torch.tanh(raw)
        return torch.cat([torch.exp(self.scale_range * t[:, :1]), self.shift_range * t[:, 1:]], 1)

    def forward(self, vwm2, params):
        """Return TRAN(vwm2)."""
        return warp(vwm2, params, self.size)


def fuse(cfg, v_net, masks, vwm1, vwm2, tran, att, att_params):
    """Apply equations 19-22; return (v_pred, vwm1', vwm2').

    ``masks`` holds, in order, (g_net, g_vwm2) when VWM-2 is used, then (g_vwm1, g_pred) when VWM-1
    is used.  ``tran`` is TRAN(vwm2) (None without VWM-2).  Absent memories come back as None.
    """
    if cfg.use_vwm2:
        g_net, g_vwm2, masks = masks.split([1, 1, masks.shape[1] - 2], 1)
        v_att = torch.lerp(tran, v_net, g_net)                     # eq. 21
        vwm2 = torch.lerp(v_att, tran, g_vwm2)                     # eq. 20
    else:
        v_att = v_net
    if cfg.use_vwm1:
        back = att.inverse(torch.cat([v_att, masks], 1), att_params)
        v_back, g_vwm1, g_pred = back.split([3, 1, 1], 1)
        v_pred = torch.lerp(vwm1, v_back, g_pred)                  # eq. 22
        vwm1 = torch.lerp(vwm1, v_back, g_vwm1)                    # eq. 19
    else:
        v_pred = att.inverse(v_att, att_params)
    return v_pred, vwm1, (vwm2 if cfg.use_vwm2 else None)


def n_masks(cfg):
    """Return the number of mask channels the decoder needs for this configuration."""
    return 2 * int(cfg.use_vwm1) + 2 * int(cfg.use_vwm2)
