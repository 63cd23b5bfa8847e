"""Training's input checks, all made before anything is written."""

import os

import torch

from fep_language_robot.checkpoint import LAST
from fep_language_robot.core.language import N_VOCAB, T_WORDS, parse
from fep_language_robot.splits import make_split, validation_cells


class TrainError(ValueError):
    """Bad training input (data, split, output folder); the message names the problem."""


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


def select_split(data, group=None, seed=0, per_cell=None, validation=0):
    """Return (data of the training cells of ``group``, split info), or all data if no group.

    ``per_cell``: keep only the first that many sequences of each sentence (in bag order), e.g.
    to measure how many demos an epoch needs; ``validation``: set that many of the training
    cells aside too (``splits.validation_cells``), as unlearned compositions to choose recipes
    on.  The split info records both.
    """
    if validation and group is None:
        raise TrainError('--validation needs a split (--split GROUP)')
    if per_cell is not None and (isinstance(per_cell, bool) or int(per_cell) != per_cell
                                 or per_cell < 1):
        raise TrainError(f'--demos-per-cell must be a whole number >= 1, got {per_cell}')
    info = None
    index = range(len(data))
    if group is not None:
        try:
            split = make_split(group, seed)
            held = validation_cells(split, validation)
        except ValueError as e:
            raise TrainError(str(e)) from None
        train = set(split.train) - set(held)
        index = [i for i in index if parse(data.sentences[i]) in train]
        if not index:
            raise TrainError(f'none of the {len(data)} sequences is in a training cell of '
                             f'{group} (seed {seed})')
        info = {'group': split.group, 'seed': split.seed,
                'train': [t.sentence for t in split.train if t in train]}
        if held:
            info['validation'] = [t.sentence for t in held]
    if per_cell is not None:
        index = first_of_each(data.sentences, index, per_cell)
        if info is not None:
            info['demos_per_cell'] = int(per_cell)
    if info is None and per_cell is None:
        return data, None
    return data.subset(list(index)), info


def first_of_each(sentences, index, n):
    """Return the indices of ``index`` that are among the first ``n`` of their sentence."""
    kept, count = [], {}
    for i in index:
        count[sentences[i]] = count.get(sentences[i], 0) + 1
        if count[sentences[i]] <= n:
            kept.append(i)
    return kept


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
