"""Active inference with a trained model: plan from a goal sentence, describe a behaviour.

Both inferences keep the network's weights frozen (``requires_grad_(False)``) and optimise only
fresh per-sequence variables, the adaptive variables A (``a_mu``, ``a_sigma`` over the T - 1
steps) and the parametric bias PB, with Adam (paper Algorithms 2 and 3).

Planning (``Planner.plan``) sees the goal sentence and the first observation only (the camera
frame and the joint state at the start): the rollout is pure generation from frame 0 (the model
feeds itself its own predictions), so no later observation, and no ground truth of any kind, can
enter the plan or the choice of the best iteration.  It minimises the expected free energy

    L^g = language_weight * L_S + k * binding + w-weighted KL        (paper eq. 29)

(``model.loss.goal_free_energy``, next to training's).  Every iteration rolls out ``samples``
posterior samples of each goal in one batch (A and PB expanded over the samples) and scores a
goal by the mean of its samples' L^g; the A and PB of the iteration with the smallest L^g are
kept.  The final plan is generated from them with the posterior means (``sample=False``): a
deterministic plan, the expected trajectory of the best posterior (a choice; the paper says "the
sequences generated from the final latent states").  A batch of goals is one batch of
goals x samples rollouts; each goal's loss is summed (not averaged) into the objective and every
goal uses the same noise stream (drawn from ``seed``), so a goal planned in a batch gets the
same plan as planned alone with the same seed, up to float rounding of batched kernels.

Description (``Describer.describe``) explains an observed sequence by the free energy of vision
and joints, ``vision_weight * L_v + joint_weight * L_m + k * binding + KL`` (paper eq. 30,
``model.loss.observation_free_energy``), in one of two ways (``method``):

- ``'compare'`` (the default): Bayesian model comparison over the sentences of the language
  (``candidates``).  Each candidate gets the planner's informed start from the observed first
  frame and joints and its posterior-mean rollout (the plan it would make); the observation's
  free energy under that rollout scores it, and the least names the sentence.  ``softmax(-F)``
  over the candidates is the posterior: ``confidence`` is the named sentence's probability,
  ``word_probs`` the mass of the candidates that share each word, ``ranking`` the best five.
  No optimisation: one batch of 4 rollouts per sequence.  Measured (docs/planning.md) it names
  far more behaviours right than the PB fit on this project's models.
- ``'pb'``: the paper's Algorithm 3.  Minimise eq. 30 over A and PB with the rollout fed the
  observed frames and joints as in training (``obs_ratio``, default the checkpoint's); the best
  iteration is the one with the smallest loss (the sentence is never looked at).  The sentence
  is decoded from the language LSTM with the best PB: the most probable word at each of the 5
  steps; ``confidence`` is the product of the 5 word probabilities.

Where the variables start (``start``):

- ``'model'``: from what the model knows.  PB starts at the mean of the trained PBs
  of the goal sentence in the checkpoint's table (zeros for a sentence it was not trained on).
  A rollout with the posterior means (no gradient) gives the prior of every step, and A is set
  to it: ``a_mu = atanh(mu_p)``, ``a_sigma = log(sigma_p)``; twice, since the prior depends on
  A through d (posterior close to prior: the KL starts near zero).  A third such rollout from
  that A gives PB-tilde.  Then PB alone is fitted to the goal terms that need no rollout,
  ``language_weight * L_S(PB) + k * |PB-tilde - PB|^2`` with PB-tilde held fixed (``PB_STEPS``
  Adam steps of the 5-word language LSTM; the best PB of each goal is kept).  A description's
  PB starts at the mean PB-tilde (the minimiser of its binding term; no sentence is known).
- ``'compose'`` (the default): as ``'model'``, but a sentence the model was not trained on
  starts its PB where the word-wise structure of the trained PBs puts it
  (``model.compose.additive_fit``: ``V[verb] + N[noun]`` fitted by least squares on the trained
  sentences' PBs; zeros where the fit does not determine the cell), then the same PB-only fit.
  ``'compose-only'``: the same start without the PB-only fit for such sentences (their PB
  stays at the prediction).
- ``'zero'``: A = 0 (posterior mean 0), A_sigma = the checkpoint's ``a_sigma_init``, PB = 0.

Holding the noun (``hold_noun``, default on): with PB in blocks (``pb_noun_dims`` k > 0: PB =
[V[verb], N[noun]], the noun on the last k dims), a goal whose PB starts from the table (a
trained sentence's PB, or an unlearned one's composed PB) keeps the noun's block at N[noun]
through the PB-only fit, the plan and its replans: only the verb's block and A are fitted.  The
sentence names its noun, and the table holds that noun's part as every trained sentence with it
learned it; the fit would only move the object pointer off it (put yellow on green: onto blue).
On the checkpoint shipped 2026-12-23, the held-out compositions 41/48 either way, their vp
error 0.019 / 0.017 against 0.027 / 0.029 and their descriptions 44/48 against 42/48, the
learned sentences unchanged (docs/experiments.md).  A description by PB inference (``'pb'``)
fits all of PB.

Stopping (``patience``): a sequence stops once its best loss has not improved by more than
``tol`` (relative) for ``patience`` iterations in a row (its best is kept; the loop ends when
all have stopped); ``patience=0`` runs all ``iterations``.  The old settings
(``start='zero', patience=0``) reproduce the earlier planner exactly.  Seeds: the same seed,
inputs and options give the same result on the same machine.
"""

import os
import time
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch

from fep_language_robot.checkpoint import CheckpointError, load_checkpoint
from fep_language_robot.core.episode import DATA_RATE_HZ
from fep_language_robot.core.joints import JOINT_LIMITS, JOINT_NAMES, denormalise, normalise
from fep_language_robot.core.language import (ALL_TASKS, VOCAB, SentenceError, decode, encode,
                                              parse)
from fep_language_robot.device import pick_device
from fep_language_robot.model import loss as L
from fep_language_robot.model.compose import additive_fit
from fep_language_robot.model.network import to_model_frames, to_uint8_frames

__all__ = ['CheckpointError', 'Plan', 'PlanCancelled', 'Planner', 'Description', 'Describer',
           'default_checkpoint', 'SentenceError']

DEFAULT_ITERATIONS = 50
DEFAULT_SAMPLES = 5
# Adam step size for A and PB (the authors' planner uses 0.15; on the test model of
# test/test_inference.py 0.02 .. 0.15 reach the same best L^g in 50 iterations, 0.3 a worse one).
DEFAULT_LR = 0.1
# Where A and PB start and when the loop stops (see the module doc); the informed start and the
# early stop measured by ``fep bench plan --quality`` (docs/benchmarks.md), the composed PB of
# unlearned sentences chosen on ``fep bench compose`` (lower vp error and more descriptions of
# its held-out sentences than 'model'; learned sentences start as with 'model'; with or without
# the language fit after it, 'compose-only', measured alike within the counts' noise on
# validation compositions and the shipped model; docs/experiments.md).
DEFAULT_START = 'compose'
STARTS = ('model', 'zero', 'compose', 'compose-only')
DEFAULT_PATIENCE = 3
DEFAULT_TOL = 1e-3
DEFAULT_HOLD_NOUN = True
# Iterations of one replanning cycle (warm-started from the plan being executed), and how the
# observed past enters it (``Planner.replan``).
DEFAULT_REPLAN_ITERATIONS = 3
REPLAN_PASTS = ('inputs', 'errors')
DEFAULT_REPLAN_PAST = 'errors'
# How a Describer infers the sentence (see the module doc); candidates listed in a ranking.
DESCRIBE_METHODS = ('compare', 'pb')
DEFAULT_DESCRIBE = 'compare'
RANKING = 5
PB_STEPS = 300       # Adam steps of the PB-only fit (the language LSTM alone, no rollout)
PB_LR = 0.1
# torch CPU threads for inference (``threads`` option; 0 leaves torch's setting).  Measured on
# the shared 2-core machine with other jobs running (load 3-5): one paper-preset iteration takes
# 2.8 s with 1 thread and 40-60 s with 2 (OpenMP threads spinning against the other processes).
# The process-wide setting (torch.set_num_threads) is applied when a Planner/Describer is built.
DEFAULT_CPU_THREADS = 1
CHECKPOINT_FILE = os.path.join(os.path.dirname(os.path.abspath(__file__)), 'pretrained',
                               'checkpoint.pt')


class PlanCancelled(Exception):
    """``Planner.plan`` stopped early because its ``should_stop()`` said so; no plan is made.

    ``iterations``: the planning iterations done before the stop (0: stopped before the first).
    """

    def __init__(self, iterations):
        self.iterations = int(iterations)
        super().__init__(f'planning stopped after {self.iterations} iterations')


def default_checkpoint():
    """Return the path of the checkpoint shipped in the package."""
    return CHECKPOINT_FILE


@dataclass
class Plan:
    """A plan for one goal: the joint trajectory and the imagined frames, T points each."""

    sentence: str           # canonical goal sentence
    joints: np.ndarray      # (T, J) float64, radians / metres, JOINT_NAMES order; row 0 = start
    #                         (rows 1.. inside the checkpoint's ranges and the hardware limits)
    frames: np.ndarray      # (T, H, W, 3) uint8 RGB imagined frames; frame 0 = observed frame
    dt: float               # seconds between consecutive points (the training data rate)
    loss: float             # best L^g (mean over the samples of the best iteration)
    terms: dict             # its terms: language, binding, kl
    iterations: int
    seconds: float
    best_iteration: int = 0                         # 0-based iteration of the best L^g
    history: list = field(default_factory=list)     # L^g of every iteration
    # The best (a_mu (S, z), a_sigma (S, z), pb (pb_dim,)), CPU tensors: a replan starts here.
    latents: tuple = None
    observed: int = 1       # leading points that were observed (1: the start; replans: k)


@dataclass
class Description:
    """The sentence inferred for one observed sequence."""

    sentence: object        # str, or None when the decoded words are not a sentence
    words: list             # the 5 decoded words
    word_probs: np.ndarray  # (5,) probability of each decoded word
    confidence: float       # the product of word_probs
    loss: float             # best free energy of the observation (vision, joints, binding, kl)
    seconds: float
    terms: dict = field(default_factory=dict)
    best_iteration: int = 0
    history: list = field(default_factory=list)
    # 'compare': the best candidates, (sentence, free energy, posterior probability) each
    ranking: list = field(default_factory=list)


def resize_frames(frames, size):
    """Return uint8 RGB frames (..., H, W, 3) at ``size`` x ``size`` (cv2 INTER_AREA, as loaded).

    The loader (``data.image_to_rgb``) resizes camera images the same way.
    """
    frames = np.asarray(frames)
    if frames.dtype != np.uint8 or frames.ndim < 3 or frames.shape[-1] != 3:
        raise ValueError(f'frames must be uint8 RGB (..., H, W, 3), got {frames.dtype} '
                         f'{frames.shape}')
    if frames.shape[-3:-1] == (size, size):
        return np.ascontiguousarray(frames)
    flat = frames.reshape(-1, *frames.shape[-3:])
    out = np.stack([cv2.resize(f, (size, size), interpolation=cv2.INTER_AREA) for f in flat])
    return out.reshape(*frames.shape[:-3], size, size, 3)


class _Inference:
    """What both inferences share: the frozen model, its ranges, the options and the loop."""

    def __init__(self, checkpoint=None, device='auto', iterations=DEFAULT_ITERATIONS,
                 samples=DEFAULT_SAMPLES, seed=0, lr=DEFAULT_LR, threads=None, model=None,
                 joint_ranges=None, split=None, sentences=(), start=DEFAULT_START,
                 patience=DEFAULT_PATIENCE, tol=DEFAULT_TOL, table=None,
                 hold_noun=DEFAULT_HOLD_NOUN):
        if int(iterations) < 1 or int(samples) < 1:
            raise ValueError(f'iterations and samples must be at least 1, got {iterations} '
                             f'and {samples}')
        if start not in STARTS:
            raise ValueError(f'start must be one of {", ".join(STARTS)}, got {start!r}')
        if int(patience) < 0 or float(tol) < 0:
            raise ValueError(f'patience and tol must not be negative, got {patience} and {tol}')
        self.iterations, self.samples, self.seed = int(iterations), int(samples), int(seed)
        self.lr = float(lr)
        self.start, self.patience, self.tol = start, int(patience), float(tol)
        self.hold_noun = bool(hold_noun)
        self.device = pick_device(device)
        if threads is None and self.device.type == 'cpu':
            threads = DEFAULT_CPU_THREADS
        if threads:
            torch.set_num_threads(int(threads))
        if model is None:
            path = default_checkpoint() if checkpoint is None else os.fspath(checkpoint)
            model, _, extras = _load(path, self.device)
            joint_ranges, split = extras['joint_ranges'], extras.get('split')
            sentences = extras.get('sentences') or []
            table = extras.get('table')
            self.checkpoint = path
        else:  # a model in memory (benchmarks, tests): the caller gives its ranges
            if joint_ranges is None:
                raise ValueError('a model given directly needs its joint_ranges')
            self.checkpoint = None
        self.model = model.to(self.device).eval()
        self.model.requires_grad_(False)
        self.cfg = model.cfg
        self.joint_ranges = np.asarray(torch.as_tensor(joint_ranges).cpu(), dtype=np.float64)
        self.split = split                      # the checkpoint's data split, if recorded
        self.sentences = tuple(sentences)       # the sentences it was trained on
        self.table = table                      # the training table (A, PB rows), if any
        self.trained_pb = _sentence_means(table, sentences, self.device)
        self.composed = _composer(self.trained_pb, self.cfg.pb_noun_dims)
        self.joint_names = tuple(JOINT_NAMES)
        self.T = int(self.cfg.T)
        self.image_size = int(self.cfg.image_size)
        self.dt = 1.0 / DATA_RATE_HZ  # the data rate of training: one point per frame

    # -- inputs -------------------------------------------------------------------------------

    def _frames(self, frames):
        """Return uint8 (..., N, N, 3) frames resized and the model tensor (..., 3, N, N)."""
        rgb = resize_frames(frames, self.image_size)
        x = torch.from_numpy(rgb).to(self.device)
        return rgb, to_model_frames(x.movedim(-1, -3))

    def _joints(self, q):
        """Return joints (..., J) in radians/metres as float64 and normalised on the device."""
        q = np.asarray(q, dtype=np.float64)
        if q.shape[-1:] != (len(JOINT_NAMES),):
            raise ValueError(f'joints must have {len(JOINT_NAMES)} values in the order '
                             f'{", ".join(JOINT_NAMES)}, got shape {q.shape}')
        if not np.all(np.isfinite(q)):
            raise ValueError('joints hold NaN or infinite values')
        x = torch.as_tensor(normalise(q, self.joint_ranges), dtype=torch.float32)
        return q, x.to(self.device)

    # -- the optimisation loop ----------------------------------------------------------------

    def _variables(self, n):
        """Return fresh (a_mu, a_sigma, pb) leaves for ``n`` sequences."""
        cfg, dev = self.cfg, self.device
        a_mu = torch.zeros(n, cfg.steps, cfg.z_dim, device=dev, requires_grad=True)
        a_sigma = torch.full((n, cfg.steps, cfg.z_dim), float(cfg.a_sigma_init), device=dev,
                             requires_grad=True)
        pb = torch.zeros(n, cfg.pb_dim, device=dev, requires_grad=True)
        return a_mu, a_sigma, pb

    def _prior_start(self, rollout, a_mu, a_sigma):
        """Return A (a_mu, a_sigma) at the prior of a posterior-mean ``rollout(a_mu, a_sigma)``.

        The prior of step t depends on d_{t-1} and so on A; two rollouts (the first from the
        given A, the second from its prior) bring the posterior close to the prior.
        """
        with torch.no_grad():
            for _ in range(2):
                out = rollout(a_mu, a_sigma)
                a_mu = torch.atanh(out.mu_p.clamp(-0.999, 0.999))
                a_sigma = torch.log(out.sigma_p)
            return a_mu, a_sigma, rollout(a_mu, a_sigma).pb_tilde

    def _optimise(self, start, loss_fn, progress, pb_free=None):
        """Minimise ``loss_fn`` over A and PB from ``start``; keep each sequence's best.

        ``start``: the initial (a_mu, a_sigma, pb) of the ``n`` sequences.  ``loss_fn(a_mu,
        a_sigma, pb, eps)`` gets the variables expanded over the samples ((n * samples, ...),
        sample-major within a sequence) and returns per-sequence losses (n,) and a dict of
        per-sequence terms.  Return the best variables, losses, terms, the best iteration of
        each sequence and each one's loss history (a list per sequence: the iterations it ran;
        with ``patience`` a sequence stops on its own, so a batch equals its goals alone).
        ``pb_free`` (n, pb_dim), 1 where PB is fitted and 0 where it is held (``_pb_free``).
        """
        k = self.samples
        n = start[0].shape[0]
        a_mu, a_sigma, pb = (v.detach().clone().requires_grad_(True) for v in start)
        opt = torch.optim.Adam([a_mu, a_sigma, pb], lr=self.lr)
        gen = torch.Generator().manual_seed(self.seed)
        best = [v.detach().clone() for v in (a_mu, a_sigma, pb)]
        best_loss = torch.full((n,), float('inf'), device=self.device)
        best_terms, best_iter = None, torch.zeros(n, dtype=torch.long, device=self.device)
        history = []
        stalled = torch.zeros(n, dtype=torch.long, device=self.device)
        runs = torch.zeros(n, dtype=torch.long, device=self.device)
        shape = (k, self.cfg.steps, self.cfg.z_dim)
        for it in range(self.iterations):
            # The same noise for every sequence: a batch equals its sequences planned alone.
            eps = torch.randn(shape, generator=gen).to(self.device).repeat(n, 1, 1)
            losses, terms = loss_fn(a_mu.repeat_interleave(k, 0),
                                    a_sigma.repeat_interleave(k, 0),
                                    pb.repeat_interleave(k, 0), eps)
            opt.zero_grad(set_to_none=True)
            losses.sum().backward()
            if pb_free is not None:
                pb.grad.mul_(pb_free)
            with torch.no_grad():
                # A sequence that has stopped keeps its best (the batch goes on for the others).
                active = stalled < self.patience if self.patience else torch.ones_like(
                    stalled, dtype=torch.bool)
                runs += active
                better = (losses < best_loss) & active
                gained = torch.isinf(best_loss) | (losses < best_loss
                                                   - self.tol * best_loss.abs())
                stalled = torch.where(gained, 0, stalled + 1)
                best_loss = torch.where(better, losses, best_loss)
                best_iter = torch.where(better, torch.full_like(best_iter, it), best_iter)
                for b, v in zip(best, (a_mu, a_sigma, pb)):
                    b.copy_(torch.where(better.view(-1, *[1] * (v.dim() - 1)), v, b))
                if best_terms is None:
                    best_terms = {key: t.detach().clone() for key, t in terms.items()}
                else:
                    for key, t in terms.items():
                        best_terms[key] = torch.where(better, t, best_terms[key])
            history.append(losses.detach())
            if progress is not None:
                progress(it + 1, self.iterations, best_loss.tolist())
            if self.patience and bool((stalled >= self.patience).all()):
                break
            opt.step()
        hist = torch.stack(history).cpu().numpy()
        runs = runs.cpu().numpy()
        return (best, best_loss.cpu().numpy(), {key: t.cpu().numpy() for key, t in
                                                best_terms.items()},
                best_iter.cpu().numpy(), [hist[:r, i].tolist() for i, r in enumerate(runs)])

    def _goal_start(self, tasks, x0, j0, words):
        """Return the initial (a_mu, a_sigma, pb) of goals from x0, j0 (``start``, module doc)."""
        a_mu, a_sigma, pb = self._variables(len(tasks))
        if self.start == 'zero':
            return a_mu, a_sigma, pb
        cfg = self.cfg
        composing = self.start in ('compose', 'compose-only')
        starts = []
        for i, t in enumerate(tasks):
            if t.sentence in self.trained_pb:
                starts.append(self.trained_pb[t.sentence])
            elif composing and self.composed(t) is not None:
                starts.append(self.composed(t))
            else:
                starts.append(pb[i].detach())
        pb = torch.stack(starts)
        free = self._pb_free(tasks)
        a_mu, a_sigma, pb_tilde = self._prior_start(
            lambda m, s: self.model.rollout(m, s, pb, x0[:, None], j0[:, None], sample=False),
            a_mu.detach(), a_sigma.detach())
        best_pb, best = pb.clone(), torch.full((len(tasks),), float('inf'), device=self.device)
        pb = pb.clone().requires_grad_(True)
        opt = torch.optim.Adam([pb], lr=PB_LR)
        for _ in range(PB_STEPS + 1):  # the goal terms that need no rollout; keep each best
            loss = (cfg.language_weight * L.language_error(self.model.language(pb), words)
                    + cfg.k * L.binding_error(pb_tilde, pb))
            with torch.no_grad():
                better = loss < best
                best = torch.where(better, loss, best)
                best_pb = torch.where(better[:, None], pb, best_pb)
            opt.zero_grad(set_to_none=True)
            loss.sum().backward()
            pb.grad.mul_(free)
            opt.step()
        if self.start == 'compose-only':    # an unlearned sentence keeps its composed PB
            keep = torch.tensor([t.sentence not in self.trained_pb
                                 and self.composed(t) is not None for t in tasks],
                                device=self.device)
            best_pb = torch.where(keep[:, None], torch.stack(starts), best_pb)
        return a_mu, a_sigma, best_pb.detach()

    def _pb_free(self, tasks):
        """Return (n, pb_dim): 0 on the noun's block of goals whose PB starts from the table.

        With ``hold_noun`` and PB in blocks (module doc); 1 everywhere else (PB fitted).
        """
        free = torch.ones(len(tasks), self.cfg.pb_dim, device=self.device)
        k = self.cfg.pb_noun_dims
        if not (self.hold_noun and k and self.start != 'zero'):
            return free
        for i, t in enumerate(tasks):
            if t.sentence in self.trained_pb or (self.start in ('compose', 'compose-only')
                                                 and self.composed(t) is not None):
                free[i, -k:] = 0.0
        return free

    def _mean_over_samples(self, per_row):
        """Average per-row values (n * samples,) over each sequence's samples: (n,)."""
        return per_row.view(-1, self.samples).mean(1)


def _better_reading(terms, twins, c):
    """Return the terms (C,) of ``c`` candidates from rows (C + len(twins),) of two readings.

    Row ``c + k`` is the second reading of candidate ``twins[k]``; each twin keeps the terms of
    its reading with the smaller ``total``.
    """
    if not twins:
        return terms
    idx = torch.as_tensor(twins, device=terms['total'].device)
    second = terms['total'][c:] < terms['total'][idx]
    out = {}
    for key, v in terms.items():
        first = v[:c].clone()
        first[idx] = torch.where(second, v[c:], v[idx])
        out[key] = first
    return out


def _sentence_means(table, sentences, device):
    """Return {sentence: mean trained PB (pb_dim,)} of a checkpoint's table ({} without one)."""
    if not table or 'pb' not in table or len(sentences) != len(table['pb']):
        return {}
    pbs = torch.as_tensor(table['pb'], dtype=torch.float32)
    rows = {}
    for i, sentence in enumerate(sentences):
        rows.setdefault(sentence, []).append(i)
    return {s: pbs[idx].mean(0).to(device) for s, idx in rows.items()}


def _composer(trained_pb, noun_dims=0):
    """Return ``task -> PB`` (tensor) of ``V[verb] + N[noun]`` fitted to ``trained_pb``.

    ``noun_dims``: the checkpoint's ``pb_noun_dims`` (the blocks' structure, ``additive_fit``).

    None for a task whose verb and noun the trained sentences do not determine (or with fewer
    than two trained sentences).
    """
    if len(trained_pb) < 2:
        return lambda task: None
    tasks = [parse(s) for s in trained_pb]
    verbs = sorted({t.verb for t in tasks})
    nouns = sorted({t.noun for t in tasks})
    pbs = torch.stack(list(trained_pb.values()))
    fit = additive_fit(pbs.cpu().double().numpy(), tasks, verbs, nouns, noun_dims)
    cache = {}

    def composed(task):
        if task.sentence not in cache:
            ok = (task.verb in verbs and task.noun in nouns
                  and fit['estimable'](task.verb, task.noun))
            cache[task.sentence] = (torch.as_tensor(fit['predict']([task])[0],
                                                    dtype=pbs.dtype, device=pbs.device)
                                    if ok else None)
        return cache[task.sentence]
    return composed


def _load(path, device):
    """Load a checkpoint's model and extras; CheckpointError if it does not fit this project."""
    try:
        model, cfg, extras = load_checkpoint(path, device)
    except CheckpointError:
        raise
    except (KeyError, RuntimeError, TypeError, ValueError) as e:
        raise CheckpointError(f'{path} is not a usable checkpoint: {e}') from None
    vocab = list(extras.get('vocab') or [])
    if vocab != list(VOCAB):
        diff = next((i for i, (a, b) in enumerate(zip(vocab, VOCAB)) if a != b),
                    min(len(vocab), len(VOCAB)))
        raise CheckpointError(f'{path} was trained with another vocabulary ({len(vocab)} words, '
                              f'first difference at slot {diff}: '
                              f'{vocab[diff] if diff < len(vocab) else None!r} vs '
                              f'{VOCAB[diff] if diff < len(VOCAB) else None!r})')
    names = list(extras.get('joint_names') or [])
    if names != list(JOINT_NAMES):
        raise CheckpointError(f'{path} was trained with joints {names}, expected '
                              f'{list(JOINT_NAMES)}')
    if cfg.n_vocab != len(VOCAB) or cfg.n_joints != len(JOINT_NAMES):
        raise CheckpointError(f'{path}: model sizes n_vocab={cfg.n_vocab}, '
                              f'n_joints={cfg.n_joints} do not fit the language and the arm')
    ranges = torch.as_tensor(extras.get('joint_ranges'))
    if tuple(ranges.shape) != (len(JOINT_NAMES), 2):
        raise CheckpointError(f'{path}: joint_ranges of shape {tuple(ranges.shape)}, expected '
                              f'({len(JOINT_NAMES)}, 2)')
    return model, cfg, extras


class Planner(_Inference):
    """Plan joint trajectories and imagined frames from goal sentences (see the module doc).

    Options: ``lr`` (Adam step size, default ``DEFAULT_LR``), ``threads`` (torch CPU threads,
    default ``DEFAULT_CPU_THREADS`` on CPU; 0 leaves torch's setting), ``start``, ``patience``
    and ``tol`` (where the variables start and when the loop stops, see the module doc),
    ``model`` + ``joint_ranges`` (plan with a model in memory instead of a checkpoint; ``table``
    and ``sentences``, a training table and its sentences, then give the trained PBs).
    """

    def plan(self, goals, frames0, joints0, progress=None, should_stop=None):
        """Return one ``Plan`` per goal, planned together in one batch.

        ``goals``: sentences (str or Task); ``frames0``: uint8 (B, H, W, 3) RGB at the start;
        ``joints0``: (B, J) radians/metres in ``JOINT_NAMES`` order.  ``progress(iteration,
        iterations, best_losses)`` is called after every iteration.  Bad sentences raise
        ``SentenceError`` before any work.  ``should_stop()`` (a cooperative stop, e.g. a
        cancel request from another thread) is asked before the first iteration and after each
        one (after ``progress``); when it returns true, planning ends there and
        ``PlanCancelled`` is raised (no plan: the batch is abandoned).
        """
        if isinstance(goals, str):
            goals = [goals]
        tasks = [parse(g) for g in goals]
        n = len(tasks)
        if n == 0:
            return []
        rgb0, x0 = self._frames(frames0)
        q0, j0 = self._joints(joints0)
        if rgb0.ndim != 4 or len(rgb0) != n or q0.shape != (n, len(JOINT_NAMES)):
            raise ValueError(f'{n} goals need frames0 (B, H, W, 3) and joints0 (B, J) with '
                             f'B = {n}, got {np.shape(frames0)} and {np.shape(joints0)}')
        started = time.perf_counter()
        cfg, k = self.cfg, self.samples
        words = torch.as_tensor(np.stack([encode(t) for t in tasks]), device=self.device)
        words_k = words.repeat_interleave(k, 0)
        frames_k = x0[:, None].repeat_interleave(k, 0)
        joints_k = j0[:, None].repeat_interleave(k, 0)

        def goal_loss(a_mu, a_sigma, pb, eps):
            out = self.model.rollout(a_mu, a_sigma, pb, frames_k, joints_k, eps=eps)
            terms = L.goal_free_energy(cfg, out, words_k, pb, self._mean_over_samples)
            return terms.pop('total'), terms

        def step(iteration, iterations, best_losses):
            if progress is not None:
                progress(iteration, iterations, best_losses)
            if should_stop is not None and should_stop():
                raise PlanCancelled(iteration)
        if should_stop is not None and should_stop():
            raise PlanCancelled(0)
        (a_mu, a_sigma, pb), losses, terms, best_iter, hist = self._optimise(
            self._goal_start(tasks, x0, j0, words), goal_loss, step, self._pb_free(tasks))
        with torch.no_grad():
            out = self.model.rollout(a_mu, a_sigma, pb, x0[:, None], j0[:, None], sample=False)
        # Decoded joints lie inside the checkpoint's ranges; the clip to the hardware limits
        # only matters for ranges wider than the arm (never so for ranges computed from data).
        q = np.clip(denormalise(out.joints.double().cpu().numpy(), self.joint_ranges),
                    JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1])
        imagined = to_uint8_frames(out.frames).movedim(-3, -1).cpu().numpy()
        seconds = time.perf_counter() - started
        return [Plan(sentence=t.sentence,
                     joints=np.concatenate([q0[i:i + 1], q[i]]),
                     frames=np.concatenate([rgb0[i:i + 1], imagined[i]]),
                     dt=self.dt, loss=float(losses[i]),
                     terms={key: float(v[i]) for key, v in terms.items()},
                     iterations=len(hist[i]), seconds=seconds,
                     best_iteration=int(best_iter[i]), history=hist[i],
                     latents=(a_mu[i].cpu(), a_sigma[i].cpu(), pb[i].cpu()))
                for i, t in enumerate(tasks)]

    def replan(self, plan, frames, joints, iterations=DEFAULT_REPLAN_ITERATIONS, progress=None,
               past=DEFAULT_REPLAN_PAST):
        """Plan the rest of ``plan`` from what was observed while it executed; return a Plan.

        ``frames``: uint8 (k, H, W, 3) and ``joints`` (k, J): the camera and the joint state at
        the plan's instants 0..k-1 (k - 1 of its steps executed, 2 <= k <= T - 2).  Minimises the
        replanning free energy (``loss.replan_free_energy``: the observed past's vision and
        joint errors, the goal's language, binding and KL) over A and PB, warm-started from
        ``plan.latents``, for ``iterations`` iterations (patience as the planner's).  ``past``:
        how the observations enter: ``'errors'`` (default; error regression as in PV-RNN: the
        rollout generates from frame 0 and the past enters only through its prediction errors)
        or ``'inputs'`` (the rollout is also fed the observed past, ``Model.rollout`` with
        K = k).  Measured (docs/experiments.md): ``'inputs'`` recovers a few moved cubes but
        costs success on unperturbed scenes (a model trained on its own predictions as inputs
        is fed real frames); ``'errors'`` costs nothing and recovers none.  The new Plan has T
        points: rows 0..k-1 the observations, rows k.. the new remainder, which starts one
        ``dt`` after the last observation; ``observed`` = k.
        """
        if plan.latents is None:
            raise ValueError('replan needs a Plan made by Planner.plan or replan (latents)')
        task = parse(plan.sentence)
        rgb, x = self._frames(frames)
        q, j = self._joints(joints)
        k_obs = len(rgb)
        if (rgb.ndim != 4 or not 2 <= k_obs < self.cfg.steps
                or q.shape != (k_obs, len(JOINT_NAMES))):
            raise ValueError(f'replan needs 2 .. {self.cfg.steps - 1} observed frames '
                             f'(k, H, W, 3) and joints (k, J), got {np.shape(frames)} and '
                             f'{np.shape(joints)}')
        started = time.perf_counter()
        cfg, k = self.cfg, self.samples
        words_k = torch.as_tensor(encode(task), device=self.device)[None].repeat(k, 1)
        frames_k = x[None].repeat_interleave(k, 0)
        joints_k = j[None].repeat_interleave(k, 0)
        past_codes = self.model.proprio.code.encode(joints_k[:, 1:])

        if past not in REPLAN_PASTS:
            raise ValueError(f'past must be one of {", ".join(REPLAN_PASTS)}, got {past!r}')
        # 'inputs': the rollout is fed the observed past; 'errors': it generates from frame 0
        # and the past enters only through its prediction errors (error regression).
        fed = (frames_k, joints_k) if past == 'inputs' else (frames_k[:, :1], joints_k[:, :1])

        def replan_loss(a_mu, a_sigma, pb, eps):
            out = self.model.rollout(a_mu, a_sigma, pb, *fed, eps=eps)
            terms = L.replan_free_energy(cfg, out, words_k, pb, frames_k[:, 1:], past_codes,
                                         self._mean_over_samples)
            return terms.pop('total'), terms

        start = tuple(v[None].to(self.device) for v in plan.latents)
        saved, self.iterations = self.iterations, max(1, int(iterations))
        try:
            (a_mu, a_sigma, pb), losses, terms, best_iter, hist = self._optimise(
                start, replan_loss, progress, self._pb_free([task]))
        finally:
            self.iterations = saved
        with torch.no_grad():
            out = self.model.rollout(a_mu, a_sigma, pb, *(v[:1] for v in fed), sample=False)
        future = np.clip(denormalise(out.joints[0, k_obs - 1:].double().cpu().numpy(),
                                     self.joint_ranges), JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1])
        imagined = to_uint8_frames(out.frames[0, k_obs - 1:]).movedim(-3, -1).cpu().numpy()
        return Plan(sentence=task.sentence, joints=np.concatenate([q, future]),
                    frames=np.concatenate([rgb, imagined]), dt=self.dt, loss=float(losses[0]),
                    terms={key: float(v[0]) for key, v in terms.items()},
                    iterations=len(hist[0]), seconds=time.perf_counter() - started,
                    best_iteration=int(best_iter[0]), history=hist[0],
                    latents=(a_mu[0].cpu(), a_sigma[0].cpu(), pb[0].cpu()), observed=k_obs)


class Describer(_Inference):
    """Infer the sentence that describes observed sequences (see the module doc).

    Options as ``Planner``'s, plus ``method`` (``'compare'``, the default: the candidate
    sentence whose plan from the first observation explains the observation best; ``'pb'``: the
    PB that minimises eq. 30, read by the language LSTM), ``candidates`` (the sentences
    ``'compare'`` weighs; default every sentence of the language) and ``obs_ratio`` (how much of
    each observation the ``'pb'`` rollout's inputs take from the data; default the checkpoint's
    ``obs_ratio``, as in training).
    """

    def __init__(self, checkpoint=None, device='auto', iterations=DEFAULT_ITERATIONS,
                 samples=DEFAULT_SAMPLES, seed=0, obs_ratio=None, method=DEFAULT_DESCRIBE,
                 candidates=None, **options):
        super().__init__(checkpoint, device, iterations, samples, seed, **options)
        if method not in DESCRIBE_METHODS:
            raise ValueError(f'method must be one of {", ".join(DESCRIBE_METHODS)}, got '
                             f'{method!r}')
        self.method = method
        self.candidates = tuple(parse(c) for c in candidates) if candidates is not None \
            else ALL_TASKS
        if not self.candidates:
            raise ValueError('candidates: give at least one sentence')
        self.obs_ratio = self.cfg.obs_ratio if obs_ratio is None else float(obs_ratio)

    def describe(self, frames, joints, progress=None):
        """Return one ``Description`` per observed sequence.

        ``frames``: uint8 (B, T, H, W, 3) RGB; ``joints``: (B, T, J) radians/metres, both at
        the data rate (T = the model's T).  ``progress(done, total, best_losses)`` is called
        after every iteration (``'pb'``) or every sequence (``'compare'``).
        """
        rgb, x = self._frames(frames)
        q, j = self._joints(joints)
        if rgb.ndim != 5 or q.ndim != 3 or rgb.shape[:2] != q.shape[:2] \
                or rgb.shape[1] != self.T:
            raise ValueError(f'frames (B, T, H, W, 3) and joints (B, T, J) with T = {self.T} '
                             f'(the data rate), got {np.shape(frames)} and {np.shape(joints)}')
        if len(rgb) == 0:
            return []
        if self.method == 'compare':
            return self._compare(x, j, progress)
        return self._describe_pb(x, j, progress)

    def _compare(self, x, j, progress):
        """Weigh every candidate sentence by the free energy of the observation under its plan.

        For each candidate, the planner's informed start (``_goal_start``: the prior's A and
        the sentence's PB fitted to its language and binding terms) from the observed first
        frame and joints; its posterior-mean rollout from there (pure generation, as a plan);
        the observation's free energy under it (eq. 30: vision, joints, binding, KL).  The
        least free energy names the sentence; ``softmax(-F)`` over the candidates gives
        ``confidence`` (its posterior probability) and each word's probability (the mass of
        the candidates that agree on it).  All candidates of a sequence run in one batch.

        A put Y on Y (two cubes of one colour, ``cfg.pointers`` >= 2) is read both ways: its
        plan with the pointers as they fall (object on one cube, base on the other) and with
        the two swapped; the sentence names only the colour, so either cube may be the one that
        moved, and the candidate is scored by the reading that explains the observation better.
        """
        cfg, tasks = self.cfg, self.candidates
        c = len(tasks)
        cand_words = np.stack([encode(t) for t in tasks])              # (C, 5)
        words = torch.as_tensor(cand_words, device=self.device)
        twins = [i for i, t in enumerate(tasks) if t.action == 'put' and t.noun == t.base] \
            if cfg.pointers >= 2 else []
        rows = list(range(c)) + twins                                   # R rows, twins again
        out = []
        for i in range(len(x)):
            started = time.perf_counter()
            x0, j0 = x[i, :1].expand(c, *x.shape[2:]), j[i, :1].expand(c, j.shape[-1])
            a_mu, a_sigma, pb = self._goal_start(tasks, x0, j0, words)
            with torch.no_grad():
                where = None
                if twins:       # (R, P, 2): the twins' second reading has pointers 0, 1 swapped
                    where = self.model.pointers(x0, pb).view(c, -1, 2)
                    second = where[twins].clone()
                    second[:, [0, 1]] = second[:, [1, 0]]
                    where = torch.cat([where, second])
                a_mu, a_sigma, pb = a_mu[rows], a_sigma[rows], pb[rows]
                gen = self.model.rollout(a_mu, a_sigma, pb, x0[rows, None], j0[rows, None],
                                         sample=False, pointers=where)
                n = len(rows)
                target = x[i:i + 1, 1:].expand(n, -1, -1, -1, -1)       # (R, S, 3, N, N)
                codes = self.model.proprio.code.encode(j[i:i + 1, 1:]).expand(n, -1, -1, -1)
                terms = L.observation_free_energy(cfg, gen, target, codes, pb)
                terms = _better_reading(terms, twins, c)
                free = terms.pop('total')
                post = torch.softmax(-free.double(), 0).cpu().numpy()
            best = int(np.argmax(post))
            idx = cand_words[best]
            word_probs = np.minimum(1.0, [post[cand_words[:, w] == idx[w]].sum()
                                          for w in range(len(idx))])
            free = free.cpu().numpy()
            out.append(Description(
                sentence=tasks[best].sentence, words=[VOCAB[int(w)] for w in idx],
                word_probs=word_probs, confidence=float(post[best]), loss=float(free[best]),
                seconds=time.perf_counter() - started,
                terms={key: float(v[best]) for key, v in terms.items()}, best_iteration=0,
                history=[float(free[best])],
                ranking=[(tasks[r].sentence, float(free[r]), float(post[r]))
                         for r in np.argsort(free)[:RANKING]]))
            if progress is not None:
                progress(i + 1, len(x), [d.loss for d in out])
        return out

    def _describe_pb(self, x, j, progress):
        """Describe as the paper does: minimise eq. 30 over A and PB, read the sentence off PB."""
        n = len(x)
        started = time.perf_counter()
        cfg, k = self.cfg, self.samples
        frames_k = x.repeat_interleave(k, 0)
        joints_k = j.repeat_interleave(k, 0)
        target_codes = self.model.proprio.code.encode(joints_k[:, 1:])

        def obs_loss(a_mu, a_sigma, pb, eps):
            out = self.model.rollout(a_mu, a_sigma, pb, frames_k, joints_k,
                                     obs_ratio=self.obs_ratio, eps=eps)
            terms = L.observation_free_energy(cfg, out, frames_k[:, 1:], target_codes, pb,
                                              self._mean_over_samples)
            return terms.pop('total'), terms

        start = self._variables(n)
        if self.start != 'zero':
            a_mu, a_sigma, pb_tilde = self._prior_start(
                lambda m, s: self.model.rollout(m, s, start[2], x, j, obs_ratio=self.obs_ratio,
                                                sample=False),
                start[0].detach(), start[1].detach())
            start = a_mu, a_sigma, pb_tilde.mean(1)
        (_, _, pb), losses, terms, best_iter, hist = self._optimise(start, obs_loss, progress)
        with torch.no_grad():
            probs = torch.softmax(self.model.language(pb), -1).cpu().numpy()
        seconds = time.perf_counter() - started
        out = []
        for i in range(n):
            idx = probs[i].argmax(-1)
            word_probs = probs[i][np.arange(len(idx)), idx]
            try:
                sentence = decode(idx).sentence
            except SentenceError:
                sentence = None
            out.append(Description(sentence=sentence, words=[VOCAB[int(w)] for w in idx],
                                   word_probs=word_probs.astype(np.float64),
                                   confidence=float(np.prod(word_probs)),
                                   loss=float(losses[i]), seconds=seconds,
                                   terms={key: float(v[i]) for key, v in terms.items()},
                                   best_iteration=int(best_iter[i]),
                                   history=hist[i]))
        return out
