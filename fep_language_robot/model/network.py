"""The whole model: vision, proprioception, associative PV-RNN and language, wired as in the paper.

API (stable; the planner and the training loop build on it)::

    model = Model(cfg)                       # cfg: config.Config
    out = model.rollout(a_mu, a_sigma, pb, frames, joints, obs_ratio=None, eps=None,
                        generator=None, sample=True, pointers=None)
    # or model(...), the same call (so that DistributedDataParallel can wrap it)

- ``a_mu``, ``a_sigma``: (B, S, z) adaptive variables A of the posterior (A_sigma is a log std);
  S, the number of steps, is ``a_mu.shape[1]`` (``cfg.T - 1`` for a whole sequence: step t
  predicts frame t from frame t - 1).  ``pb``: (B, pb_dim) parametric bias.  The model holds no
  per-sequence variables: training keeps a table of them, planning optimises fresh ones with the
  weights frozen (``model.requires_grad_(False)``).  For several stochastic samples of one plan,
  expand the variables over the batch (``a_mu.expand(5, -1, -1)``) and pass frames of batch 5.
  A rollout sets per-rollout state on the model's step maps while it runs (``model/shared.py``,
  deferred weight gradients): one rollout at a time per model.
- ``frames``: (B, K, 3, N, N) float in [-1, 1] (``to_model_frames`` turns uint8 into this);
  ``joints``: (B, K, J) normalised to [0, 1].  K = 1: pure generation from the first observation
  (planning: nothing observed after t = 0).  K >= S: observations for the inputs of steps 2..S,
  mixed as ``obs_ratio * observation + (1 - obs_ratio) * own prediction`` from step
  ``cfg.closed_loop_from`` on (``obs_ratio`` defaults to ``cfg.obs_ratio``; 1 = teacher forcing).
  1 < K < S: an observed past (replanning during execution): steps 2..K take the observed
  frames 1..K-1 as they are (the world as it was seen, whatever ``obs_ratio``), the steps after
  generate from their own predictions, and the pointers (``cfg.pointers``) read frame K-1, not
  frame 0.
- ``pointers``: (B, P, 2) positions the pointers (``cfg.pointers``) take instead of reading a
  frame (the describer's second reading of put Y on Y, ``inference.Describer``); None: read.
- ``eps``: (B, S, z) posterior noise; drawn from ``generator`` when None and ``sample`` is True;
  ``sample=False`` uses the posterior means.

It returns a ``Rollout`` of predictions for frames 1..S (see its fields): predicted frames,
joint-code log-probabilities and decoded joints, the deterministic states d, PB-tilde, posterior
and prior statistics, the word logits of the language LSTM and the attention parameters; the loss
terms of ``loss.free_energy`` (and the planner's goal terms) are computed from it.

Time indices (eqs. 7, 8, 13): at step t every layer gets its bottom-up input at t and its lateral
and top-down inputs at t - 1; the associative cell gets the top layers and its own output at
t - 1 and z_t.  The attention window that reads frame t - 1 at step t was produced at step t - 1;
the write-back into image space uses the parameters of step t.  Initial states are zero; VWM-1
starts as frame 0 and VWM-2 as its glimpse.
"""

from dataclasses import dataclass

import torch
from torch import nn
import torch.nn.functional as F

from fep_language_robot.model.associative import Associative
from fep_language_robot.model.attention import Attention, FixedWindow, VWM2Transform, fuse, n_masks
from fep_language_robot.model.config import product_dtype
from fep_language_robot.model.keypoints import Keypoints, Pointers, SceneKeypoints
from fep_language_robot.model.linguistic import Linguistic
from fep_language_robot.model.proprio import ProprioPathway
from fep_language_robot.model.shared import StepLinear
from fep_language_robot.model.task import TaskDrive
from fep_language_robot.model.vision import VisionPathway, flat


def to_model_frames(frames):
    """Map uint8 RGB frames (any leading shape, 3, H, W) to float in [-1, 1]."""
    return frames.float().mul_(1.0 / 127.5).sub_(1.0)


def to_uint8_frames(frames):
    """Map model frames in [-1, 1] back to uint8."""
    return ((frames.detach().clamp(-1, 1) + 1.0) * 127.5).round().to(torch.uint8)


@dataclass
class Rollout:
    """Everything a rollout predicts, for steps 1..S (all batch-first)."""

    frames: torch.Tensor       # (B, S, 3, N, N) predicted frames 1..S in [-1, 1]
    joint_logp: torch.Tensor   # (B, S, J, R) log-probabilities of the joint code
    joints: torch.Tensor       # (B, S, J) decoded joint values in [0, 1]
    d: torch.Tensor            # (B, S, d_dim) associative states d_1..d_S
    pb_tilde: torch.Tensor     # (B, S, pb_dim)
    mu_q: torch.Tensor         # (B, S, z) posterior mean
    sigma_q: torch.Tensor      # (B, S, z) posterior std
    mu_p: torch.Tensor         # (B, S, z) prior mean
    sigma_p: torch.Tensor      # (B, S, z) prior std
    word_logits: torch.Tensor  # (B, n_words, n_vocab)
    attention: torch.Tensor    # (B, S, 3) attention (scale, x, y) that wrote frame t
    pointers: torch.Tensor = None   # (B, P, 2) where the pointers point (cfg.pointers)


class Model(nn.Module):
    """The free-energy model of vision, proprioception and language."""

    defer_weight_grads = True  # form the step weights' gradients once per rollout (shared.py)

    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        self.vision = VisionPathway(cfg, n_masks(cfg))
        vision_flat = [c * h * w for c, h, w in self.vision.state_shapes()]
        self.keypoints = Keypoints(cfg, self.vision.state_shapes()) if cfg.keypoints else None
        lateral = vision_flat
        if cfg.keypoints:
            lateral = [k + (0 if cfg.keypoints_only else f)
                       for f, k in zip(vision_flat, self.keypoints.dims())]
        self.scene = SceneKeypoints(cfg) if cfg.scene_keypoints else None
        if self.scene is not None and cfg.scene_fixed:
            self.scene.requires_grad_(False)
        if self.scene is not None:
            lateral = [n + self.scene.dims() for n in lateral]
        self.pointers = Pointers(cfg) if cfg.pointers else None
        if self.pointers is not None:
            lateral = [n + self.pointers.dims() for n in lateral]
        self.att = Attention(cfg) if cfg.use_attention else FixedWindow(cfg)
        self.proprio = ProprioPathway(cfg, lateral,
                                      self.att.init_bias if cfg.use_attention else None)
        self.vwm2_tf = VWM2Transform(cfg) if cfg.use_vwm2 else None
        self.associative = Associative(cfg, vision_flat[-1])
        self.language = Linguistic(cfg)
        self.task = TaskDrive(cfg) if cfg.pb_drive else None
        self._readout_split = ([cfg.n_joints * cfg.n_ref] + [3] * int(cfg.use_attention)
                               + [3] * int(cfg.use_vwm2))
        self._step_fn = self._step
        if cfg.compile:
            self._step_fn = torch.compile(self._step, dynamic=False)
        self._step_linears = tuple(m for m in self.modules() if isinstance(m, StepLinear))

    def forward(self, *args, **kwargs):
        """Run ``rollout`` (the module call, so that DDP can wrap the model)."""
        return self.rollout(*args, **kwargs)

    def _step(self, fused, x_img, code_in, z, drive, scene, vh, vc, mh, mc, d, a, att_p, vwm1,
              vwm2):
        """Advance every pathway by one step; return the new state and this step's outputs.

        ``drive``: the task drive's gate biases per layer (``model.task``), or None; ``scene``:
        the first frame's keypoints (``cfg.scene_keypoints``) and pointers (``cfg.pointers``),
        or None.
        """
        cfg, n_layers = self.cfg, len(vh)
        v_bias, m_bias = drive if drive is not None else ([None] * n_layers, [None] * n_layers)
        window = self.att.glimpse(x_img, att_p)
        # Visual pathway, bottom-up within the step (eq. 7).
        new_vh, new_vc, inp = [], [], window
        for i, layer in enumerate(self.vision.layers):
            top = i == n_layers - 1
            vec = torch.cat([mh[i], a], 1) if top else mh[i]
            h, c = layer(inp, vec, vh[i], vc[i], None if top else vh[i + 1], v_bias[i])
            new_vh.append(h)
            new_vc.append(c)
            inp = h
        # Proprioceptive pathway (eq. 8).
        new_mh, new_mc, inp = [], [], code_in
        for i, layer in enumerate(self.proprio.layers):
            td = mh[i + 1] if i + 1 < n_layers else a
            lat = (([] if cfg.keypoints_only else [flat(vh[i])])
                   + ([self.keypoints(i, vh[i])] if cfg.keypoints else [])
                   + ([scene] if scene is not None else []))
            h, c = layer(torch.cat([inp] + lat + [td, mh[i]], 1), mc[i], m_bias[i])
            new_mh.append(h)
            new_mc.append(c)
            inp = h
        # Associative PV-RNN (eq. 13) from the previous step's top layers.
        d = self.associative.step(d, torch.cat([a, z, flat(vh[-1]), mh[-1]], 1))
        a = torch.tanh(d)
        # Readouts (eqs. 4-6) and the visual output (eqs. 16-22).
        r = self.proprio.apply_readout(fused, new_mh[0]).split(self._readout_split, 1)
        logp = F.log_softmax(r[0].view(-1, cfg.n_joints, cfg.n_ref), -1)
        if cfg.use_attention:
            att_p = self.att.params(r[1])
        v_net, masks = self.vision.decode(new_vh[0])
        tran = None
        if cfg.use_vwm2:
            tran = self.vwm2_tf(vwm2, self.vwm2_tf.params(r[-1]))
        # Contiguous images, whichever layout the resizes left: one compiled variant.
        v_pred, vwm1, vwm2 = (x if x is None else x.contiguous()
                              for x in fuse(cfg, v_net, masks, vwm1, vwm2, tran, self.att, att_p))
        return new_vh, new_vc, new_mh, new_mc, d, a, att_p, vwm1, vwm2, v_pred, logp

    def initial_attention(self, fused, batch, like):
        """Return the attention parameters before step 1 (the readouts of a zero state)."""
        if not self.cfg.use_attention:
            return self.att.params(batch, like)
        jr = self.cfg.n_joints * self.cfg.n_ref
        h0 = like.new_zeros(1, self.cfg.proprio_units[0])
        raw = self.proprio.apply_readout(fused, h0)[:, jr:jr + 3]
        return self.att.params(raw).expand(batch, 3)

    def step_linears(self):
        """Return the linear maps used at every step (``shared.StepLinear``)."""
        return self._step_linears

    def rollout(self, a_mu, a_sigma, pb, frames, joints, obs_ratio=None, eps=None,
                generator=None, sample=True, pointers=None):
        """Run the model for ``a_mu.shape[1]`` steps; return a ``Rollout`` (see the module doc).

        The gradients of the weights used at every step are formed once per rollout
        (``model/shared.py``), except under ``cfg.compile``.
        """
        defer = self.defer_weight_grads and not self.cfg.compile
        low = getattr(torch, product_dtype(self.cfg))
        low = None if low == torch.float32 else low
        for m in self.step_linears():
            m.begin(defer, low)
        try:
            return self._rollout(a_mu, a_sigma, pb, frames, joints, obs_ratio, eps, generator,
                                 sample, defer, low, pointers)
        finally:
            for m in self.step_linears():
                m.end()

    def _rollout(self, a_mu, a_sigma, pb, frames, joints, obs_ratio, eps, generator, sample,
                 defer, low, pointers):
        cfg = self.cfg
        b, steps = a_mu.shape[:2]
        k_obs = frames.shape[1]
        past = 1 < k_obs < steps        # an observed past, then generation (module doc)
        if joints.shape[1] != k_obs:
            raise ValueError(f'frames hold {k_obs} steps but joints {joints.shape[1]}')
        ratio = cfg.obs_ratio if obs_ratio is None else float(obs_ratio)
        if sample and eps is None:  # drawn on the generator's device, then moved
            where = generator.device if generator is not None else a_mu.device
            eps = torch.randn(a_mu.shape, generator=generator, device=where,
                              dtype=a_mu.dtype).to(a_mu.device)
        mu_q, sigma_q, z = self.associative.posterior(a_mu, a_sigma, eps if sample else None)
        codes = self.proprio.code.encode(joints[:, :k_obs]).flatten(2)
        fused = self.proprio.fused_readout(defer, low)
        # Initial state.
        zeros = frames.new_zeros
        vh = [zeros(b, *s) for s in self.vision.state_shapes()]
        vc = [zeros(b, *s) for s in self.vision.state_shapes()]
        mh = [zeros(b, u) for u in cfg.proprio_units]
        mc = [zeros(b, u) for u in cfg.proprio_units]
        d = a = zeros(b, cfg.d_dim)
        att_p = self.initial_attention(fused, b, frames)
        x_img, code_in = frames[:, 0], codes[:, 0]
        vwm1 = x_img if cfg.use_vwm1 else None
        vwm2 = self.att.glimpse(x_img, att_p) if cfg.use_vwm2 else None
        preds, logps, ds, atts = [], [], [], []
        zs = z.unbind(1)
        drive = self.task(pb) if cfg.pb_drive else None
        scene = self.scene(frames[:, 0]) if self.scene is not None else None   # (B, 2C)
        where = None
        if self.pointers is not None:   # read beside the scene keypoints: (B, 2C + 2P)
            # With an observed past, the latest frame: a cube moved since frame 0 is where it is.
            where = (self.pointers(frames[:, k_obs - 1 if past else 0], pb) if pointers is None
                     else pointers.reshape(b, -1))
            scene = where if scene is None else torch.cat([scene, where], 1)
        for t in range(steps):  # step t + 1 predicts frame t + 1
            # Step 1 runs eagerly: its zero state needs no gradient, and a compiled variant of
            # its own would take two of dynamo's eight recompiles (one with, one without grad).
            step = self._step if t == 0 else self._step_fn
            vh, vc, mh, mc, d, a, att_p, vwm1, vwm2, v_pred, logp = step(
                fused, x_img, code_in, zs[t], drive, scene, vh, vc, mh, mc, d, a, att_p, vwm1,
                vwm2)
            preds.append(v_pred)
            logps.append(logp)
            ds.append(d)
            atts.append(att_p)
            if t + 1 == steps:
                break
            # Inputs of step t + 2.
            x_img, code_in = v_pred, logp.exp().flatten(1)
            if past:
                if t + 1 < k_obs:   # contiguous like v_pred: one compiled variant for both
                    x_img, code_in = frames[:, t + 1].contiguous(), codes[:, t + 1]
            elif k_obs > 1 and t + 2 < cfg.closed_loop_from:
                x_img, code_in = frames[:, t + 1].contiguous(), codes[:, t + 1]
            elif k_obs > 1 and ratio > 0.0:
                x_img = torch.lerp(x_img, frames[:, t + 1], ratio)
                code_in = torch.lerp(code_in, codes[:, t + 1], ratio)
        logp = torch.stack(logps, 1)
        d = torch.stack(ds, 1)
        mu_p, sigma_p = self.associative.prior_stats(d)
        return Rollout(frames=torch.stack(preds, 1), joint_logp=logp,
                       joints=self.proprio.code.decode(logp.exp()), d=d,
                       pb_tilde=self.associative.pb_tilde(d), mu_q=mu_q, sigma_q=sigma_q,
                       mu_p=mu_p, sigma_p=sigma_p, word_logits=self.language(pb),
                       attention=torch.stack(atts, 1),
                       pointers=None if where is None else where.view(b, -1, 2))
