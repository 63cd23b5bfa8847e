"""Training by minimising free energy (paper eq. 31), with checkpoints, resume and DDP.

``train(data, cfg, out, ...)`` trains a ``Model`` on a ``SequenceData``; ``fep train`` reads bags
and calls it (``run_from_cli``).  This module is the loop; its parts live in
``fep_language_robot.training`` by role: input checks (``checks``), the per-sequence table and
its row-wise Adam (``table``), one optimisation step (``step``), stateless randomness
(``seeds``), DDP (``distributed``), metrics and plots (``metrics``) and ``fep bench train``
(``bench``).  Choices where the paper is
silent:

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
from dataclasses import dataclass

import torch
from tqdm import tqdm

from fep_language_robot.checkpoint import (FRAME_KEYS, LAST, CheckpointError, atomic_save,
                                           make_checkpoint, read_checkpoint, resize_frames)
from fep_language_robot.core.atomic import write_text
from fep_language_robot.core.language import parse
from fep_language_robot.data import DatasetError, load_bags, named_cube_points
from fep_language_robot.device import pick_device
from fep_language_robot.model.config import (ConfigError, from_dict, load_config, parse_overrides,
                                             resume_config)
from fep_language_robot.model.loss import TERMS
from fep_language_robot.model.network import Model
from fep_language_robot.training.checks import (TrainError, check_data, check_epochs, check_out,
                                                first_of_each, select_split)
from fep_language_robot.training.distributed import dist_env, init_distributed, wrap_model
from fep_language_robot.training.metrics import (CURVES, METRICS, free_errors, plot_curves,
                                                 read_metrics)
from fep_language_robot.training.seeds import epoch_batches
from fep_language_robot.training.step import TrainState, make_optimizers, train_step
from fep_language_robot.training.table import (additive_basis, init_table, project_pb,
                                               sentence_groups)


@dataclass
class Resume:
    """A run to continue: its last checkpoint, read once, and the configuration it decides."""

    checkpoint: dict
    cfg: object
    seed: int
    split: dict
    epoch: int

    @property
    def joint_ranges(self):
        """The joint ranges of the run's data (numpy (J, 2))."""
        return self.checkpoint['joint_ranges'].numpy()


def trained_rows(sentences, verbs, per_sentence=None):
    """Return the indices of the sequences an epoch trains (the curricula).

    Those of ``verbs`` (all if None), and of each sentence only its first ``per_sentence``
    (all if None).
    """
    rows = [i for i, s in enumerate(sentences) if verbs is None or parse(s).verb in verbs]
    if per_sentence is not None:
        rows = first_of_each(sentences, rows, per_sentence)
    if not rows:
        raise TrainError(f'verbs_start: no training sequence has the verbs {", ".join(verbs)}')
    return torch.tensor(rows)


def read_resume(out, overrides=None):
    """Read ``out/last.pt`` for ``--resume``; TrainError if it cannot be used.

    ``overrides`` (``key=value`` strings or a dict): the schedule may change (``resume_config``),
    and a new ``image_size`` / ``glimpse_size`` resizes the checkpoint (``resize_frames``: the
    switch of a resolution curriculum, the run going on with frames of the new size).
    """
    path = os.path.join(out, LAST)
    try:
        ckpt = read_checkpoint(path)
        values = overrides if isinstance(overrides, dict) else parse_overrides(overrides)
        frames = {k: values[k] for k in FRAME_KEYS
                  if k in values and values[k] != ckpt['config'][k]}
        if frames:
            ckpt = resize_frames(ckpt, frames)
    except CheckpointError as e:
        raise TrainError(str(e)) from None
    cfg = resume_config(from_dict(ckpt['config'], where=path), values)
    return Resume(ckpt, cfg, ckpt['seed'], ckpt['split'], ckpt['epoch'])


def train(data, cfg, out, seed=0, epochs=None, resume=False, split=None, progress=True,
          log=print, on_checkpoint=None):
    """Train on ``data`` (a SequenceData already restricted to the training cells).

    Writes ``out/last.pt`` every ``cfg.checkpoint_every`` epochs and at the end, one JSON line per
    epoch to ``out/metrics.jsonl`` and ``out/loss_curves.png``.  ``resume``: continue from
    ``out/last.pt`` (its configuration and seed are used; ``epochs`` may extend the run; a
    ``Resume`` already read by ``read_resume`` is used as it is).  ``on_checkpoint(epoch,
    path)`` is called after each checkpoint is written (e.g. to evaluate it).  Returns
    the last epoch's metrics.  Validates everything before writing anything.
    """
    rank, world, local_rank = dist_env()
    check_out(out, resume)
    check_epochs(epochs)
    start, ckpt = 0, None
    if resume:
        point = resume if isinstance(resume, Resume) else read_resume(out)
        ckpt = point.checkpoint
        if epochs is None:
            epochs = point.cfg.epochs
        cfg, seed, start, split = point.cfg, point.seed, point.epoch, point.split
        if len(data) != ckpt['table']['pb'].shape[0] or ckpt['sentences'] != list(data.sentences):
            raise TrainError(f'--resume: the data ({len(data)} sequences) are not the ones of '
                             f'{out} ({ckpt["table"]["pb"].shape[0]} sequences)')
    epochs = cfg.epochs if epochs is None else int(epochs)
    check_epochs(epochs, start)
    cfg.epochs = epochs
    check_data(data, cfg)
    epoch_batches(len(data), cfg.batch_size, seed, 0, world)  # fails early if unsplittable
    trained_rows(data.sentences, cfg.verbs_at(start), cfg.demos_at(start))  # an empty curriculum

    init_distributed(world)
    device = pick_device(local_rank=local_rank)
    if cfg.num_threads > 0:
        torch.set_num_threads(cfg.num_threads)
    torch.manual_seed(seed)
    model = Model(cfg).to(device)
    groups = sentence_groups(data.sentences).to(device)
    table = {k: v.to(device) for k, v in init_table(cfg, len(data), seed, groups).items()}
    basis = (additive_basis(data.sentences, device, cfg.pb_noun_dims) if cfg.pb_additive
             else None)
    if basis is not None:
        project_pb(table, basis)
    optimizer, table_opt = make_optimizers(cfg, model, table)
    if ckpt is not None:
        model.load_state_dict(ckpt['model'])
        for k in table:
            table[k].copy_(ckpt['table'][k])
        if ckpt['optimizer'] is None or ckpt['table_optimizer'] is None:
            raise TrainError('--resume: the checkpoint holds no optimiser state (an export); '
                             'resume from the run\'s own last.pt')
        optimizer.load_state_dict(ckpt['optimizer'])
        table_opt.load_state_dict(ckpt['table_optimizer'])
    joints = data.joints.to(device)
    state = TrainState(cfg=cfg, model=model, ddp_model=wrap_model(model, world, device),
                       optimizer=optimizer, table_opt=table_opt, table=table,
                       frames=data.frames.to(device), joints=joints,
                       codes=model.proprio.code.encode(joints), words=data.words.to(device),
                       seed=seed, groups=groups, pb_basis=basis, rank=rank, world=world,
                       cubes=(tuple(c.to(device) for c in named_cube_points(data, cfg.image_size))
                              if cfg.pointer_weight else None))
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
        bar = tqdm(total=epochs, initial=start, desc='train', unit='epoch', dynamic_ncols=True)
    last = {}
    try:
        for epoch in range(start, epochs):
            t0 = time.time()
            model.train()
            scale = cfg.lr_scale(epoch)
            for group in optimizer.param_groups:
                group['lr'] = cfg.lr * scale
            table_opt.lr = cfg.lr_table * scale
            sums, n = {}, 0
            focal = cfg.focal_epochs < 0 or epoch < cfg.focal_epochs
            active = trained_rows(data.sentences, cfg.verbs_at(epoch), cfg.demos_at(epoch))
            for step, batch in enumerate(epoch_batches(len(active), cfg.batch_size, seed, epoch,
                                                       world)):
                batch = active[batch]
                vals = train_step(state, batch, epoch, step, focal)
                for k, v in vals.items():
                    sums[k] = sums.get(k, 0.0) + v * len(batch)
                n += len(batch)
            last = {'epoch': epoch + 1, **{k: v / n for k, v in sums.items()},
                    **free_errors(model, table, state.frames, joints, data.sentences),
                    'lr': cfg.lr * scale, 'obs_ratio': cfg.obs_ratio_at(epoch),
                    'T': cfg.T_at(epoch), 'sequences': n,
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
                if writer and on_checkpoint is not None:
                    on_checkpoint(epoch + 1, os.path.join(out, LAST))
    finally:
        if bar is not None:
            bar.close()
        if writer:
            metrics_file.close()
    return last


def run_from_cli(args, error):
    """Run ``fep train`` from parsed arguments; raise ``error`` (CliError) on bad input."""
    try:
        cfg = load_config(args.preset, args.set or [])
        check_out(args.out, args.resume)
        check_epochs(args.epochs)
        ranges, resume = None, False
        if args.resume:
            resume = read_resume(args.out, args.set)    # the checkpoint's configuration
            cfg, ranges, split = resume.cfg, resume.joint_ranges, resume.split
            group, split_seed = (split['group'], split['seed']) if split else (None, 0)
            per_cell = (split or {}).get('demos_per_cell', args.demos_per_cell)
            validation = len((split or {}).get('validation', []))
        else:
            group, split_seed, per_cell = args.split, args.seed, args.demos_per_cell
            validation = args.validation
        data = load_bags(args.bags, T=cfg.T, image_size=cfg.image_size, joint_ranges=ranges,
                         joint_topic=args.joint_topic, image_topic=args.image_topic,
                         episode_topic=args.episode_topic, skip_unreadable=args.skip_unreadable,
                         warn=lambda text: print(f'fep train: warning: {text}', file=sys.stderr))
        data, split = select_split(data, group, split_seed, per_cell, validation)
        rank, _, _ = dist_env()
        if rank == 0:
            print(f'training on {len(data)} sequences of {len(set(data.sentences))} sentences'
                  + (f' (split {split["group"]}, seed {split["seed"]})' if split else '')
                  + (f'; validation compositions set aside: {", ".join(split["validation"])}'
                     if split and split.get('validation') else ''))
        last = train(data, cfg, args.out, seed=args.seed, epochs=args.epochs,
                     resume=resume, split=split, progress=not args.no_progress)
    except (ConfigError, DatasetError, TrainError, CheckpointError) as e:
        raise error(str(e))
    if dist_env()[0] == 0 and last:
        print('epoch {epoch}: '.format(**last)
              + ', '.join(f'{k} {last[k]:.4g}' for k in TERMS + ('total',))
              + f'; checkpoint {os.path.join(args.out, LAST)}')
