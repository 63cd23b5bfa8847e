"""Training by minimising free energy (paper eq. 31), with checkpoints, resume and DDP.

``train(data, cfg, out, ...)`` trains a ``Model`` on a ``SequenceData``; ``fep train`` reads bags
and calls it.  Choices where the paper is silent:

- The per-sequence adaptive variables A (a_mu, a_sigma) and PB live in a table outside the model
  and are updated by a row-wise ("lazy") Adam: only the rows of the sequences in a batch move, so
  momentum never drifts the others (torch Adam over the whole table would).  Their learning rate
  is ``lr_table`` (the authors: 30 x ``lr``); weights use Adam with ``lr`` and ``weight_decay``.
  Gradient norms are clipped at ``grad_clip`` for the weights and for the table separately.
- PB rows start as distinct N(0, ``pb_init_std``) draws; A starts at a_mu = 0,
  a_sigma = ``a_sigma_init``.
- Randomness is stateless: the order of epoch e comes from a generator seeded with (seed, e) and
  the posterior noise of step i of epoch e from one seeded with (seed, e, i), fresh at every step.
  So ``--resume`` repeats an uninterrupted run exactly, and DDP ranks draw the same noise for a
  sequence as a single process would.
- Distributed (``torchrun``): every rank holds the whole table and the same model; each global
  batch is split over the ranks; DDP averages the weight gradients, the table gradients of the
  batch rows are summed across ranks with one all-reduce, and every rank applies the same update,
  so the tables stay identical.  Rank 0 writes the files.
"""

import json
import math
import os
import sys
import time

import torch
import torch.distributed as dist

from fep_language_robot.checkpoint import (LAST, CheckpointError, atomic_save, make_checkpoint,
                                           read_checkpoint)
from fep_language_robot.core.atomic import atomic_path, write_text
from fep_language_robot.core.language import N_VOCAB, T_WORDS, parse
from fep_language_robot.data import DatasetError, load_bags
from fep_language_robot.device import pick_device
from fep_language_robot.model.config import ConfigError, from_dict, load_config
from fep_language_robot.model.loss import TERMS, free_energy
from fep_language_robot.model.network import Model, to_model_frames
from fep_language_robot.probe import generate
from fep_language_robot.splits import make_split

METRICS = 'metrics.jsonl'
CURVES = 'loss_curves.png'
_MIX = 1000003  # seed mixing for the stateless generators
FREE_PROBE = 20  # sequences whose free-running error is logged every epoch


class TrainError(ValueError):
    """Bad training input (data, split, output folder); the message names the problem."""


# ---------------------------------------------------------------------------------------------
# Input validation (before anything is written).

def check_data(data, cfg):
    """Raise TrainError if ``data`` (a SequenceData) does not fit ``cfg``."""
    n = len(data)
    if n == 0:
        raise TrainError('no training sequences')
    f, j, w = data.frames, data.joints, data.words
    if f.dtype != torch.uint8 or f.dim() != 5 or f.shape[2] != 3:
        raise TrainError(f'frames must be uint8 (N, T, 3, H, W), got {f.dtype} {tuple(f.shape)}')
    if f.shape[3:] != (cfg.image_size, cfg.image_size):
        raise TrainError(f'frames are {f.shape[3]}x{f.shape[4]}, the model expects '
                         f'{cfg.image_size}x{cfg.image_size} (image_size)')
    if f.shape[1] < cfg.T:
        raise TrainError(f'sequences have {f.shape[1]} frames, shorter than T = {cfg.T}')
    if f.shape[1] != cfg.T:
        raise TrainError(f'sequences have {f.shape[1]} frames but T = {cfg.T}; load them with '
                         f'T = {cfg.T} or set T')
    if j.shape != (n, f.shape[1], cfg.n_joints):
        raise TrainError(f'joints must be (N, T, J) = {(n, f.shape[1], cfg.n_joints)}, '
                         f'got {tuple(j.shape)}')
    bad = ~torch.isfinite(j).reshape(n, -1).all(1)
    if bad.any():
        raise TrainError(f'NaN or infinite joint values in sequence(s) '
                         f'{bad.nonzero().flatten().tolist()[:10]}')
    if j.min() < -1e-4 or j.max() > 1 + 1e-4:
        raise TrainError(f'joints must be normalised to [0, 1], found [{j.min():.3f}, '
                         f'{j.max():.3f}]')
    if w.shape != (n, T_WORDS) or w.min() < 0 or w.max() >= N_VOCAB:
        raise TrainError(f'words must be (N, {T_WORDS}) indices in [0, {N_VOCAB})')
    if cfg.n_words != T_WORDS or cfg.n_vocab != N_VOCAB:
        raise TrainError(f'n_words/n_vocab must be {T_WORDS}/{N_VOCAB} for the task language')


def select_split(data, group=None, seed=0):
    """Return (data of the training cells of ``group``, split info), or all data if no group."""
    if group is None:
        return data, None
    try:
        split = make_split(group, seed)
    except ValueError as e:
        raise TrainError(str(e)) from None
    train = set(split.train)
    index = [i for i, s in enumerate(data.sentences) if parse(s) in train]
    if not index:
        raise TrainError(f'none of the {len(data)} sequences is in a training cell of {group} '
                         f'(seed {seed})')
    return data.subset(index), {'group': split.group, 'seed': split.seed,
                                'train': [t.sentence for t in split.train]}


def check_out(out, resume):
    """Raise TrainError if ``out`` cannot be used.

    Without ``resume`` the folder must not exist or be empty (a run's files, even one that
    never saved a checkpoint, are never trained over); with it ``out/last.pt`` must exist.
    """
    last = os.path.join(out, LAST)
    if resume:
        if not os.path.isfile(last):
            raise TrainError(f'--resume: no checkpoint {last}')
    elif os.path.exists(out) and not os.path.isdir(out):
        raise TrainError(f'--out {out} exists and is not a folder')
    elif os.path.exists(last):
        raise TrainError(f'{out} already holds a run ({LAST}); use --resume or another --out')
    elif os.path.isdir(out) and os.listdir(out):
        raise TrainError(f'{out} already holds files ({", ".join(sorted(os.listdir(out))[:3])}) '
                         'but no checkpoint to resume; give another --out or remove it')


def check_epochs(epochs, start=0):
    """Raise TrainError unless ``epochs`` (total) is at least 1 and beyond ``start`` (resume)."""
    if epochs is None:
        return
    if isinstance(epochs, bool) or not isinstance(epochs, int) or epochs < 1:
        raise TrainError(f'--epochs must be a whole number >= 1, got {epochs}')
    if start and epochs <= start:
        raise TrainError(f'--resume: the run has trained {start} epochs already; give --epochs '
                         f'more than {start} to continue it')


# ---------------------------------------------------------------------------------------------
# Per-sequence variables and their optimiser.

def init_table(cfg, n, seed, groups=None):
    """Return the initial per-sequence table {a_mu, a_sigma, pb} for ``n`` sequences.

    ``groups`` (n,): the sentence index of each sequence; with ``cfg.pb_per_sentence`` the
    sequences of a sentence start with the same PB row (and stay tied, see ``tie_pb_grads``).
    """
    g = torch.Generator().manual_seed(seed * _MIX + 1)
    pb = cfg.pb_init_std * torch.randn(n, cfg.pb_dim, generator=g)
    if cfg.pb_per_sentence and groups is not None:
        groups = groups.cpu()
        pb = pb[first_of_group(groups)[groups]]
    return {'a_mu': torch.zeros(n, cfg.steps, cfg.z_dim),
            'a_sigma': torch.full((n, cfg.steps, cfg.z_dim), float(cfg.a_sigma_init)),
            'pb': pb}


def sentence_groups(sentences):
    """Return the sentence index (n,) of each sequence, in order of first appearance."""
    index = {}
    return torch.tensor([index.setdefault(s, len(index)) for s in sentences], dtype=torch.long)


def first_of_group(groups):
    """Return, per group index, the first sequence that belongs to it."""
    first = torch.full((int(groups.max()) + 1,), -1, dtype=torch.long)
    for i in reversed(range(len(groups))):
        first[groups[i]] = i
    return first


def tie_pb_grads(groups, batch, grad):
    """Return (rows, grads): the PB gradient of each sentence in ``batch``, for all its rows.

    The gradients of a batch's sequences are summed per sentence, and every training sequence
    of those sentences gets the sum, so that the tied rows (and their Adam moments) stay equal.
    """
    g = groups.to(batch.device)
    uniq, inv = g[batch].unique(return_inverse=True)
    per_sentence = grad.new_zeros(len(uniq), grad.shape[1]).index_add_(0, inv, grad)
    member = (g.unsqueeze(1) == uniq).nonzero()  # (rows, 2): sequence, position in uniq
    return member[:, 0], per_sentence[member[:, 1]]


class RowAdam:
    """Adam over rows of the table: only the rows given to ``step`` are updated (lazy Adam).

    Each row keeps its own step count for the bias correction.  ``state_dict`` is tensors only.
    """

    def __init__(self, table, lr, betas=(0.9, 0.999), eps=1e-8):
        self.table, self.lr, self.betas, self.eps = table, lr, betas, eps
        self.m = {k: torch.zeros_like(v) for k, v in table.items()}
        self.v = {k: torch.zeros_like(v) for k, v in table.items()}
        self.t = {k: torch.zeros(v.shape[0], dtype=torch.long, device=v.device)
                  for k, v in table.items()}

    @torch.no_grad()
    def step(self, rows, grads):
        """Apply one Adam step with ``grads`` {name: grads of rows}.

        ``rows``: one index tensor for every name, or a dict {name: index tensor}.
        """
        b1, b2 = self.betas
        for k, g in grads.items():
            r = rows[k] if isinstance(rows, dict) else rows
            self.t[k][r] += 1
            t = self.t[k][r].to(g.dtype)
            shape = (-1,) + (1,) * (g.dim() - 1)
            m = self.m[k][r].mul_(b1).add_(g, alpha=1 - b1)
            v = self.v[k][r].mul_(b2).addcmul_(g, g, value=1 - b2)
            self.m[k][r], self.v[k][r] = m, v
            mhat = m / (1 - b1 ** t).view(shape)
            vhat = v / (1 - b2 ** t).view(shape)
            self.table[k][r] -= self.lr * mhat / (vhat.sqrt() + self.eps)

    def state_dict(self):
        """Return the moments and step counts (tensors)."""
        return {'m': {k: v.cpu() for k, v in self.m.items()},
                'v': {k: v.cpu() for k, v in self.v.items()},
                't': {k: v.cpu() for k, v in self.t.items()}}

    def load_state_dict(self, state):
        """Restore the moments and step counts."""
        dev = next(iter(self.m.values())).device
        self.m = {k: v.to(dev) for k, v in state['m'].items()}
        self.v = {k: v.to(dev) for k, v in state['v'].items()}
        t = state['t']  # one counter for all names in checkpoints before per-name counters
        self.t = {k: (t[k] if isinstance(t, dict) else t).to(dev) for k in self.m}


def clip_(grads, max_norm):
    """Scale the tensors of ``grads`` in place so that their joint l2 norm is at most max_norm."""
    norm = torch.sqrt(sum((g.float() ** 2).sum() for g in grads))
    scale = (max_norm / (norm + 1e-6)).clamp(max=1.0)
    for g in grads:
        g.mul_(scale)
    return norm


# ---------------------------------------------------------------------------------------------
# Distributed setup.

def dist_env():
    """Return (rank, world size, local rank) from torchrun's environment (single process: 0, 1)."""
    world = int(os.environ.get('WORLD_SIZE', '1'))
    if world <= 1:
        return 0, 1, 0
    return int(os.environ['RANK']), world, int(os.environ.get('LOCAL_RANK', '0'))


def epoch_batches(n, batch_size, seed, epoch, world):
    """Return the global batches (index tensors) of an epoch: a seeded shuffle split evenly."""
    g = torch.Generator().manual_seed(seed * _MIX + 7919 * (epoch + 1))
    perm = torch.randperm(n, generator=g)
    n_batches = math.ceil(n / batch_size)
    batches = list(torch.tensor_split(perm, n_batches))
    if min(len(b) for b in batches) < world:
        raise TrainError(f'batches of {min(len(b) for b in batches)} sequences cannot be split '
                         f'over {world} processes: use more sequences or a larger batch_size')
    return batches


def step_noise(cfg, batch, seed, epoch, step):
    """Return the posterior noise (batch, S, z) of one training step (stateless, seeded)."""
    g = torch.Generator().manual_seed(seed * _MIX * _MIX + epoch * _MIX + step + 3)
    return torch.randn(batch, cfg.steps, cfg.z_dim, generator=g)


# ---------------------------------------------------------------------------------------------
# Metrics files.

def read_metrics(out, upto):
    """Return the metric rows of ``out`` with epoch <= ``upto``."""
    path = os.path.join(out, METRICS)
    if not os.path.exists(path):
        return []
    rows = []
    with open(path) as f:
        for line in f:
            try:
                row = json.loads(line)
            except json.JSONDecodeError:  # a line cut by a kill
                continue
            if row.get('epoch', upto + 1) <= upto:
                rows.append(row)
    return rows


def plot_curves(rows, path):
    """Write a PNG of the loss terms per epoch (log scale), atomically."""
    if not rows:
        return
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 4.5))
    ep = [r['epoch'] for r in rows]
    for k in TERMS + ('total',):
        vals = [max(r[k], 1e-8) for r in rows]
        ax.plot(ep, vals, label=k, lw=2 if k == 'total' else 1)
    ax.set_yscale('log')
    ax.set_xlabel('epoch')
    ax.set_ylabel('loss (mean per sequence)')
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_path(path, '.png') as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------
# The training loop.

def free_error(model, table, frames, joints, n=FREE_PROBE):
    """Return the joint MAE of generating the first ``n`` sequences from frame 0 alone.

    With the trained latents (posterior means): the planner's regime, logged every epoch next
    to the loss terms (``fep probe`` measures more, on a checkpoint).
    """
    model.eval()
    k = min(n, len(frames))
    gen = generate(model, table['a_mu'][:k], table['a_sigma'][:k], table['pb'][:k],
                   frames[:k], joints[:k])[0]
    model.train()
    return round(float((gen - joints[:k, 1:]).abs().mean()), 5)


def train_step(cfg, model, ddp_model, optimizer, table_opt, table, frames, joints, codes, words,
               batch, rank, world, seed, epoch, step, focal, groups=None):
    """Run one optimisation step on a global batch; return its loss terms (floats)."""
    device = frames.device
    local = batch[rank::world]
    eps = step_noise(cfg, len(batch), seed, epoch, step)[rank::world].to(device)
    rows = {k: table[k][local].clone().requires_grad_(True) for k in table}
    x = to_model_frames(frames[local])
    j = joints[local]
    out = ddp_model(rows['a_mu'], rows['a_sigma'], rows['pb'], x, j, eps=eps)
    terms = free_energy(cfg, out, x[:, 1:], codes[local][:, 1:], words[local], rows['pb'],
                        focal=focal, batch_total=len(batch) / world)
    optimizer.zero_grad(set_to_none=True)
    terms['total'].backward()
    # Table gradients of the whole global batch, identical on every rank.
    grads = {}
    for k, r in rows.items():
        g = torch.zeros((len(batch),) + r.shape[1:], device=device)
        g[rank::world] = r.grad
        grads[k] = g
    if world > 1:
        flat = torch.cat([g.flatten() for g in grads.values()])
        dist.all_reduce(flat)
        flat /= world
        off = 0
        for k, g in grads.items():
            grads[k] = flat[off:off + g.numel()].view_as(g)
            off += g.numel()
    clip_(list(grads.values()), cfg.grad_clip)
    rows = batch.to(device)
    if cfg.pb_per_sentence and groups is not None:
        pb_rows, grads['pb'] = tie_pb_grads(groups, rows, grads['pb'])
        rows = {'a_mu': rows, 'a_sigma': rows, 'pb': pb_rows}
    table_opt.step(rows, grads)
    torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
    optimizer.step()
    vals = torch.stack([terms[k].detach() for k in TERMS + ('total',)])
    if world > 1:
        dist.all_reduce(vals)
        vals /= world
    return dict(zip(TERMS + ('total',), vals.tolist()))


def train(data, cfg, out, seed=0, epochs=None, resume=False, split=None, progress=True,
          log=print):
    """Train on ``data`` (a SequenceData already restricted to the training cells).

    Writes ``out/last.pt`` every ``cfg.checkpoint_every`` epochs and at the end, one JSON line per
    epoch to ``out/metrics.jsonl`` and ``out/loss_curves.png``.  ``resume``: continue from
    ``out/last.pt`` (its configuration and seed are used; ``epochs`` may extend the run).  Returns
    the last epoch's metrics.  Validates everything before writing anything.
    """
    rank, world, local_rank = dist_env()
    check_out(out, resume)
    check_epochs(epochs)
    start, ckpt = 0, None
    if resume:
        try:
            ckpt = read_checkpoint(os.path.join(out, LAST))
        except CheckpointError as e:
            raise TrainError(str(e)) from None
        saved = from_dict(ckpt['config'], where=os.path.join(out, LAST))
        if epochs is None:
            epochs = saved.epochs
        cfg, seed, start = saved, ckpt['seed'], ckpt['epoch']
        split = ckpt['split']
        if len(data) != ckpt['table']['pb'].shape[0] or ckpt['sentences'] != list(data.sentences):
            raise TrainError(f'--resume: the data ({len(data)} sequences) are not the ones of '
                             f'{out} ({ckpt["table"]["pb"].shape[0]} sequences)')
    epochs = cfg.epochs if epochs is None else int(epochs)
    check_epochs(epochs, start)
    cfg.epochs = epochs
    check_data(data, cfg)
    epoch_batches(len(data), cfg.batch_size, seed, 0, world)  # fails early if unsplittable

    if world > 1 and not dist.is_initialized():
        dist.init_process_group('nccl' if torch.cuda.is_available() else 'gloo')
    device = pick_device(local_rank=local_rank)
    if cfg.num_threads > 0:
        torch.set_num_threads(cfg.num_threads)
    torch.manual_seed(seed)
    model = Model(cfg).to(device)
    groups = sentence_groups(data.sentences).to(device)
    table = {k: v.to(device) for k, v in init_table(cfg, len(data), seed, groups).items()}
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    table_opt = RowAdam(table, cfg.lr_table)
    if ckpt is not None:
        model.load_state_dict(ckpt['model'])
        for k in table:
            table[k].copy_(ckpt['table'][k])
        if ckpt['optimizer'] is None or ckpt['table_optimizer'] is None:
            raise TrainError('--resume: the checkpoint holds no optimiser state (an export); '
                             'resume from the run\'s own last.pt')
        optimizer.load_state_dict(ckpt['optimizer'])
        table_opt.load_state_dict(ckpt['table_optimizer'])
    ddp_model = model
    if world > 1:
        ddp_model = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == 'cuda' else None)

    frames = data.frames.to(device)
    joints = data.joints.to(device)
    codes = model.proprio.code.encode(joints)
    words = data.words.to(device)
    writer = rank == 0
    if writer:
        os.makedirs(out, exist_ok=True)
        rows = read_metrics(out, start)
        write_text(os.path.join(out, METRICS), ''.join(json.dumps(r) + '\n' for r in rows))
        metrics_file = open(os.path.join(out, METRICS), 'a')

    def save(epoch):
        if not writer:
            return
        ck = make_checkpoint(cfg, model, table, data.joint_ranges, data.sentences, data.words,
                             epoch, seed, split, optimizer, table_opt.state_dict(), data.meta,
                             rng={'torch': torch.get_rng_state()})
        atomic_save(ck, os.path.join(out, LAST))
        plot_curves(read_metrics(out, epoch), os.path.join(out, CURVES))

    bar = None
    if writer and progress:
        from tqdm import tqdm
        bar = tqdm(total=epochs, initial=start, desc='train', unit='epoch', dynamic_ncols=True)
    last = {}
    try:
        for epoch in range(start, epochs):
            t0 = time.time()
            model.train()
            sums, n = {}, 0
            focal = cfg.focal_epochs < 0 or epoch < cfg.focal_epochs
            for step, batch in enumerate(epoch_batches(len(data), cfg.batch_size, seed, epoch,
                                                       world)):
                vals = train_step(cfg, model, ddp_model, optimizer, table_opt, table, frames,
                                  joints, codes, words, batch, rank, world, seed, epoch, step,
                                  focal, groups)
                for k, v in vals.items():
                    sums[k] = sums.get(k, 0.0) + v * len(batch)
                n += len(batch)
            last = {'epoch': epoch + 1, **{k: v / n for k, v in sums.items()},
                    'free_joint_mae': free_error(model, table, frames, joints),
                    'seconds': round(time.time() - t0, 3)}
            if not all(math.isfinite(last[k]) for k in TERMS):
                raise TrainError(f'the loss became non-finite at epoch {epoch + 1}: {last}')
            if writer:
                metrics_file.write(json.dumps(last) + '\n')
                metrics_file.flush()
            if bar is not None:
                bar.update(1)
                bar.set_postfix({k[:4]: f'{last[k]:.3g}' for k in TERMS + ('total',)})
            if (epoch + 1) % cfg.checkpoint_every == 0 or epoch + 1 == epochs:
                save(epoch + 1)
    finally:
        if bar is not None:
            bar.close()
        if writer:
            metrics_file.close()
    return last


# ---------------------------------------------------------------------------------------------
# Command line and benchmark.

def run_from_cli(args, error):
    """Run ``fep train`` from parsed arguments; raise ``error`` (CliError) on bad input."""
    try:
        cfg = load_config(args.preset, args.set or [])
        check_out(args.out, args.resume)
        check_epochs(args.epochs)
        ranges = None
        if args.resume:
            ckpt = read_checkpoint(os.path.join(args.out, LAST))
            cfg = from_dict(ckpt['config'])
            ranges = ckpt['joint_ranges'].numpy()
            split = ckpt['split']
            group, split_seed = (split['group'], split['seed']) if split else (None, 0)
        else:
            group, split_seed = args.split, args.seed
        data = load_bags(args.bags, T=cfg.T, image_size=cfg.image_size, joint_ranges=ranges,
                         joint_topic=args.joint_topic, image_topic=args.image_topic,
                         episode_topic=args.episode_topic, skip_unreadable=args.skip_unreadable,
                         warn=lambda text: print(f'fep train: warning: {text}', file=sys.stderr))
        data, split = select_split(data, group, split_seed)
        rank, _, _ = dist_env()
        if rank == 0:
            print(f'training on {len(data)} sequences of {len(set(data.sentences))} sentences'
                  + (f' (split {split["group"]}, seed {split["seed"]})' if split else ''))
        last = train(data, cfg, args.out, seed=args.seed, epochs=args.epochs,
                     resume=args.resume, split=split, progress=not args.no_progress)
    except (ConfigError, DatasetError, TrainError, CheckpointError) as e:
        raise error(str(e))
    if dist_env()[0] == 0 and last:
        print('epoch {epoch}: '.format(**last)
              + ', '.join(f'{k} {last[k]:.4g}' for k in TERMS + ('total',))
              + f'; checkpoint {os.path.join(args.out, LAST)}')


def peak_memory_mb(device):
    """Return the peak memory of this process in MiB (GPU memory on CUDA, else peak RSS)."""
    if device.type == 'cuda':
        return torch.cuda.max_memory_allocated(device) / 2 ** 20
    import resource
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def bench_train(cfg, batch, steps=3, seed=0):
    """Time ``steps`` training steps (after one warm-up) at ``batch``; return the figures."""
    if batch < 1 or steps < 1:
        raise ValueError('batch and steps must be at least 1')
    device = pick_device(local_rank=0)
    if cfg.num_threads > 0:
        torch.set_num_threads(cfg.num_threads)
    torch.manual_seed(seed)
    model = Model(cfg).to(device)
    g = torch.Generator().manual_seed(seed)
    frames = torch.randint(0, 256, (batch, cfg.T, 3, cfg.image_size, cfg.image_size),
                           generator=g, dtype=torch.uint8).to(device)
    joints = torch.rand(batch, cfg.T, cfg.n_joints, generator=g).to(device)
    words = torch.randint(0, 14, (batch, T_WORDS), generator=g).to(device)
    codes = model.proprio.code.encode(joints)
    table = {k: v.to(device) for k, v in init_table(cfg, batch, seed).items()}
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    table_opt = RowAdam(table, cfg.lr_table)
    rows = torch.arange(batch)
    times = []
    for i in range(steps + 1):
        if device.type == 'cuda':
            torch.cuda.synchronize(device)
        t0 = time.perf_counter()
        train_step(cfg, model, model, optimizer, table_opt, table, frames, joints, codes, words,
                   rows, 0, 1, seed, 0, i, True)
        if device.type == 'cuda':
            torch.cuda.synchronize(device)
        times.append(time.perf_counter() - t0)
    step_s = sum(times[1:]) / steps
    return {'batch': batch, 'steps': steps, 'seconds_per_step': round(step_s, 4),
            'seconds_per_sequence': round(step_s / batch, 4),
            'peak_memory_mb': round(peak_memory_mb(device), 1), 'device': str(device),
            'threads': torch.get_num_threads(), 'torch': torch.__version__,
            'params': sum(p.numel() for p in model.parameters()), 'T': cfg.T}


def format_bench(r):
    """Return the text line of ``fep bench train``."""
    return (f'batch {r["batch"]}: {r["seconds_per_step"]:.3f} s/step, '
            f'{r["seconds_per_sequence"]:.4f} s/sequence, peak memory {r["peak_memory_mb"]:.0f} '
            f'MiB ({r["device"]}, {r["threads"]} threads, torch {r["torch"]}, '
            f'{r["params"]:,} parameters, T = {r["T"]})')
