"""The three free energies, each term returned separately with the total.

- ``free_energy``: training, equation 31 (every modality, the network's weights learn);
- ``goal_free_energy``: planning, equation 29 (the goal sentence, binding and complexity);
- ``observation_free_energy``: description, equation 30 (the observed frames and joints,
  binding and complexity);
- ``replan_free_energy``: replanning during execution, eq. 30's accuracy terms over the observed
  past plus eq. 29's goal terms (the past explained, the goal for the future).

Reductions (the paper writes sums without saying over what; these are the choices, all summed over
the rollout steps and averaged over the batch):

- vision L_v: squared error of frames in [-1, 1], averaged over channels and pixels, weighted per
  pixel by the focal weighting c_att of S1: c = focal_base + focal_alpha * |focus - pixel|^2 with
  positions in [0, 1].  The focus keeps its gradient, which pulls the attention toward large
  errors (what the authors' code does with an auxiliary loss); ``focal=False`` gives plain MSE.
- joints L_m: KL(target code || predicted code) summed over the reference points, averaged over
  the joints.
- language L_S: squared error between one-hot words and the softmax, summed over word steps and
  vocabulary (eq. 27; one sentence per sequence, so not summed over steps).
- binding L_pb: k * sum_t mean_dims (PB-tilde_t - PB)^2.
- kl: sum over z of KL(q || p) at each step, weighted by ``w_first`` at step 1 and ``w`` after
  (true Gaussian KL with standard deviations; the authors' code mixed variances and stds).

``total`` is vision_weight * L_v + joint_weight * L_m + language_weight * L_S + L_pb + kl
(eq. 31), language_weight * L_S + L_pb + kl (eq. 29), vision_weight * L_v + joint_weight * L_m
+ L_pb + kl (eq. 30; plain MSE, without the focal weighting, which is a training aid).
"""

import torch
import torch.nn.functional as F

TERMS = ('vision', 'joints', 'language', 'binding', 'kl', 'pointers')


def gaussian_kl(mu_q, sigma_q, mu_p, sigma_p):
    """Return KL(N(mu_q, sigma_q^2) || N(mu_p, sigma_p^2)) element-wise."""
    ratio = (sigma_q / sigma_p) ** 2
    return 0.5 * (ratio + ((mu_q - mu_p) / sigma_p) ** 2 - 1.0 - torch.log(ratio))


def focal_weights(focus, size, alpha, base):
    """Return c_att (B, S, size, size) from focal positions (B, S, 2) as (x, y) in [0, 1]."""
    pos = torch.arange(size, device=focus.device, dtype=focus.dtype) / size
    dx = (focus[..., 0:1] - pos) ** 2      # (B, S, W)
    dy = (focus[..., 1:2] - pos) ** 2      # (B, S, H)
    return base + alpha * (dy.unsqueeze(-1) + dx.unsqueeze(-2))


class _WeightedSquaredError(torch.autograd.Function):
    """sum_{s,h,w} c * mean_channels((pred - target)^2) / (H W) per sequence, in few passes.

    The frames are the largest tensors of a rollout and element-wise passes over them are
    memory-bound on a CPU; this does two passes forward and one backward (autograd: about eight).
    """

    @staticmethod
    def forward(ctx, pred, target, c):
        diff = pred - target
        sq = diff.mul(diff).sum(2)  # (B, S, H, W)
        norm = diff.shape[2] * diff.shape[3] * diff.shape[4]
        ctx.save_for_backward(diff, sq, c)
        ctx.norm = norm
        return (sq * c).sum((1, 2, 3)) / norm

    @staticmethod
    def backward(ctx, grad):
        diff, sq, c = ctx.saved_tensors
        scale = (grad / ctx.norm).view(-1, 1, 1, 1)
        grad_pred = diff * (2.0 * scale * c).unsqueeze(2) if ctx.needs_input_grad[0] else None
        grad_c = sq * scale if ctx.needs_input_grad[2] else None
        return grad_pred, None, grad_c


def vision_error(pred, target, focus=None, alpha=0.0, base=1.0):
    """Return L_v per sequence (B,): focal-weighted MSE per step, summed over steps."""
    if focus is not None and alpha:
        c = focal_weights(focus, pred.shape[-1], alpha, base)
    else:
        c = pred.new_ones(()).expand(pred.shape[:2] + pred.shape[3:])
    return _WeightedSquaredError.apply(pred, target.detach(), c)


def joint_error(logp, target_codes):
    """Return L_m per sequence (B,): KL(target || prediction) of the joint codes."""
    kl = target_codes * (torch.log(target_codes.clamp_min(1e-12)) - logp)
    return kl.sum(-1).mean(-1).sum(1)


def language_error(word_logits, words):
    """Return L_S per sequence (B,) against word indices (B, n_words)."""
    target = F.one_hot(words, word_logits.shape[-1]).to(word_logits.dtype)
    return (torch.softmax(word_logits, -1) - target).pow(2).sum((-2, -1))


def binding_error(pb_tilde, pb):
    """Return sum_t mean_dims (PB-tilde_t - PB)^2 per sequence (B,), without k."""
    return (pb_tilde - pb.unsqueeze(1)).pow(2).mean(-1).sum(1)


def kl_term(out, w, w_first):
    """Return the weighted complexity term per sequence (B,)."""
    kl = gaussian_kl(out.mu_q, out.sigma_q, out.mu_p, out.sigma_p).sum(-1)  # (B, S)
    weights = torch.full_like(kl[0], w)
    weights[0] = w_first
    return (kl * weights).sum(1)


def pointer_error(pointers, targets, mask):
    """Return sum over the named cubes of the squared (x, y) error of its pointer, per sequence.

    ``pointers`` (B, P, 2), ``targets`` (B, 2, 2) and ``mask`` (B, 2) as
    ``data.named_cube_points``: pointer 0 the object, pointer 1 a put's base (when P > 1).
    """
    k = min(pointers.shape[1], targets.shape[1])
    sq = (pointers[:, :k] - targets[:, :k]).square().sum(-1)      # (B, k)
    return (sq * mask[:, :k]).sum(-1)


def free_energy(cfg, out, frames, codes, words, pb, focal=True, batch_total=None,
                cubes=None):
    """Return a dict of the loss terms (batch means) and their weighted ``total``.

    ``out``: a ``Rollout`` of S steps; ``frames`` (B, S, 3, N, N) the observed frames 1..S in
    [-1, 1]; ``codes`` (B, S, J, R) the observed joint codes of frames 1..S; ``words`` (B, 5);
    ``pb`` (B, pb_dim).  ``batch_total``: divide the batch sums by this instead of B (a shard
    of a larger batch, as in distributed training).  ``cubes``: (targets (B, 2, 2), mask
    (B, 2)) of ``data.named_cube_points`` for the pointers' term (beyond eq. 31, weighted by
    ``cfg.pointer_weight``; 0 without them).
    """
    focus = (out.attention[..., 1:] + 1.0) * 0.5 if focal else None
    terms = {
        'vision': vision_error(out.frames, frames, focus, cfg.focal_alpha, cfg.focal_base),
        'joints': joint_error(out.joint_logp, codes),
        'language': language_error(out.word_logits, words),
        'binding': cfg.k * binding_error(out.pb_tilde, pb),
        'kl': kl_term(out, cfg.w, cfg.w_first),
        'pointers': (pointer_error(out.pointers, *cubes) if cubes is not None
                     else out.frames.new_zeros(())),
    }
    n = out.frames.shape[0] if batch_total is None else batch_total
    terms = {k: v.sum() / n for k, v in terms.items()}
    terms['total'] = (cfg.vision_weight * terms['vision'] + cfg.joint_weight * terms['joints']
                      + cfg.language_weight * terms['language'] + terms['binding'] + terms['kl']
                      + cfg.pointer_weight * terms['pointers'])
    return terms


def _total(terms, reduce):
    """Return ``terms`` reduced by ``reduce`` (None: as they are) with their sum as ``total``."""
    if reduce is not None:
        terms = {k: reduce(v) for k, v in terms.items()}
    total = None
    for v in terms.values():
        total = v if total is None else total + v
    return dict(terms, total=total)


def goal_free_energy(cfg, out, words, pb, reduce=None):
    """Return the planner's free energy (eq. 29) per sequence: its weighted terms and ``total``.

    ``out``: a ``Rollout``; ``words`` (B, 5) the goal sentence; ``pb`` (B, pb_dim).
    ``reduce``: applied to each term (B,) before the total (e.g. a mean over samples).
    """
    return _total({'language': cfg.language_weight * language_error(out.word_logits, words),
                   'binding': cfg.k * binding_error(out.pb_tilde, pb),
                   'kl': kl_term(out, cfg.w, cfg.w_first)}, reduce)


def observation_free_energy(cfg, out, frames, codes, pb, reduce=None):
    """Return the describer's free energy (eq. 30) per sequence: its weighted terms and ``total``.

    ``frames`` (B, S, 3, N, N) the observed frames 1..S in [-1, 1]; ``codes`` (B, S, J, R) their
    joint codes; ``pb`` (B, pb_dim); ``reduce`` as in ``goal_free_energy``.
    """
    return _total({'vision': cfg.vision_weight * vision_error(out.frames, frames),
                   'joints': cfg.joint_weight * joint_error(out.joint_logp, codes),
                   'binding': cfg.k * binding_error(out.pb_tilde, pb),
                   'kl': kl_term(out, cfg.w, cfg.w_first)}, reduce)


def replan_free_energy(cfg, out, words, pb, past_frames, past_codes, reduce=None):
    """Return the replanner's free energy per sequence: its weighted terms and ``total``.

    While a plan executes, k - 1 of its steps have been observed (frames and joints 1..k-1,
    ``past_frames`` (B, k-1, 3, N, N), ``past_codes`` (B, k-1, J, R)); the rest is the future.
    The free energy of the whole sequence is eq. 30's accuracy terms on the observed past, where
    there are observations, and eq. 29's terms on what only the goal speaks of, the sentence
    (language) and binding, with the complexity (KL) over every step:

        vision_weight * L_v(past) + joint_weight * L_m(past) + language_weight * L_S
        + k * binding + w-weighted KL

    ``out``: a rollout fed the observed past (``Model.rollout`` with K = k frames).
    """
    past = past_frames.shape[1]
    return _total({'vision': cfg.vision_weight * vision_error(out.frames[:, :past], past_frames),
                   'joints': cfg.joint_weight * joint_error(out.joint_logp[:, :past],
                                                            past_codes),
                   'language': cfg.language_weight * language_error(out.word_logits, words),
                   'binding': cfg.k * binding_error(out.pb_tilde, pb),
                   'kl': kl_term(out, cfg.w, cfg.w_first)}, reduce)
