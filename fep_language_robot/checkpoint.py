"""Checkpoints of the free-energy model: written atomically, read with ``weights_only=True``.

A checkpoint is a dict of tensors and plain data only (no pickled objects), enough to plan,
describe and resume on its own:

- ``config``: the model/training configuration as a dict; ``model``: the weights;
- ``table``: the per-sequence adaptive variables ``a_mu``, ``a_sigma`` (N, S, z) and ``pb``
  (N, pb_dim) of the training sequences, with ``words`` (N, 5) and ``sentences``;
- ``optimizer`` (weights) and ``table_optimizer`` (row-wise Adam moments) states, ``epoch``
  (epochs completed), ``seed``, ``split``, ``rng`` (torch generator states);
- ``joint_ranges`` (J, 2) that normalised the joints, ``joint_names`` and ``vocab``;
- ``meta_json``: the sequences' metadata as a JSON string.
"""

import json
import os
import pickle
import re
import zipfile

import torch
import torch.nn.functional as F

from fep_language_robot.core.atomic import atomic_path
from fep_language_robot.core.joints import JOINT_NAMES
from fep_language_robot.core.language import VOCAB
from fep_language_robot.model.config import ConfigError, from_dict, parse_overrides
from fep_language_robot.model.network import Model

FORMAT = 1
LAST = 'last.pt'


class CheckpointError(ValueError):
    """A checkpoint that cannot be read or does not fit; the message names the problem."""


def atomic_save(obj, path):
    """torch.save ``obj`` to ``path`` through a temporary file in the same folder and a rename."""
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def make_checkpoint(cfg, model, table, joint_ranges, sentences, words, epoch, seed, split=None,
                    optimizer=None, table_optimizer=None, meta=None, rng=None):
    """Assemble the checkpoint dict (see the module docstring)."""
    return {
        'format': FORMAT, 'config': cfg.to_dict(), 'model': model.state_dict(),
        'table': {k: v.detach().cpu() for k, v in table.items()},
        'optimizer': optimizer.state_dict() if optimizer is not None else None,
        'table_optimizer': table_optimizer, 'epoch': int(epoch), 'seed': int(seed),
        'split': split, 'rng': rng or {}, 'joint_ranges': torch.as_tensor(joint_ranges).cpu(),
        'joint_names': list(JOINT_NAMES), 'vocab': list(VOCAB), 'sentences': list(sentences),
        'words': torch.as_tensor(words).cpu(), 'meta_json': json.dumps(meta or [], default=str),
    }


def export_checkpoint(src, dst):
    """Write ``src`` without its optimiser states to ``dst`` (atomically); return ``dst``.

    An export plans, describes and can be inspected like the run's checkpoint, at about a third
    of its size (the shipped checkpoint is one); ``--resume`` needs the run's own ``last.pt``.
    """
    ckpt = read_checkpoint(src)
    ckpt['optimizer'] = ckpt['table_optimizer'] = None
    os.makedirs(os.path.dirname(os.path.abspath(dst)), exist_ok=True)
    atomic_save(ckpt, dst)
    return dst


FRAME_KEYS = ('image_size', 'glimpse_size')


def _resample(maps, size, scale=1.0):
    """Resample maps (N, C, S, S) to (N, C, size, size) over one field of view, times scale."""
    same = maps.shape[-1] == size
    out = maps if same else F.interpolate(maps, size=(size, size), mode='bilinear',
                                          align_corners=False, antialias=size < maps.shape[-1])
    return out * scale


def _frame_maps(old, new):
    """Return {weight name: function(tensor, power) -> tensor} for the weights sized by frames.

    A ConvLSTM layer's vector map (gates x S x S, vec) gives each pixel of each gate its own
    row: resampled over the map, unscaled.  The associative input's columns of the flattened top
    maps (C x S x S) are summed over the map: resampled and scaled by the ratio of pixel counts,
    so that a map of the same scene at the new size gives the same input.  ``power`` 2 is for
    Adam's second moments (of the squared gradients).
    """
    fns = {}
    sizes = [(old.glimpse_size // 2 ** (i + 1), new.glimpse_size // 2 ** (i + 1))
             for i in range(len(old.vision_channels))]
    for i, (ch, (s0, s1)) in enumerate(zip(old.vision_channels, sizes)):
        def vec(w, power, g=4 * ch, s0=s0, s1=s1):        # (g s0 s0, d) -> (g s1 s1, d)
            d = w.shape[1]
            maps = w.reshape(g, s0, s0, d).permute(3, 0, 1, 2)
            return _resample(maps, s1).permute(1, 2, 3, 0).reshape(g * s1 * s1, d)
        fns[f'vision.layers.{i}.vec.weight'] = vec
    (s0, s1), ch = sizes[-1], old.vision_channels[-1]
    lead = old.d_dim + old.z_dim                           # columns [a, z | v_top | m_top]

    def assoc(w, power):
        out = w.shape[0]
        top = w[:, lead:lead + ch * s0 * s0].reshape(out, ch, s0, s0)
        top = _resample(top, s1, (s0 * s0 / (s1 * s1)) ** power).reshape(out, ch * s1 * s1)
        return torch.cat([w[:, :lead], top, w[:, lead + ch * s0 * s0:]], 1)
    fns['associative.input.weight'] = assoc
    return fns


def resize_frames(ckpt, overrides):
    """Return a copy of checkpoint dict ``ckpt`` for frames of another size (``overrides``).

    The switch of a resolution curriculum: a run trained on small frames goes on with larger
    ones (``fep resize``, then ``--resume``).  Only ``image_size`` and ``glimpse_size`` change;
    the weights whose shape depends on them (the vector-to-map products of the ConvLSTM layers
    and the associative input's top-map columns) are resampled over the same field of view, with
    their Adam moments, and everything else is kept (convolutions, PBs, the step count).
    """
    values = overrides if isinstance(overrides, dict) else parse_overrides(overrides)
    other = sorted(set(values) - set(FRAME_KEYS))
    if other:
        raise ConfigError(f'--set {", ".join(other)}: fep resize changes only '
                          f'{" and ".join(FRAME_KEYS)}')
    old = from_dict(ckpt['config'], where='the checkpoint')
    new = from_dict({**ckpt['config'], **values}, where='the checkpoint + --set overrides')
    fns = _frame_maps(old, new)
    want = Model(new).state_dict()
    unknown = [k for k, v in ckpt['model'].items()
               if want[k].shape != v.shape and k not in fns]
    if unknown:                            # a part sized by frames that this code does not know
        raise CheckpointError(f'fep resize cannot resample {", ".join(unknown)}')
    out = dict(ckpt, config=new.to_dict(), model=dict(ckpt['model']))
    for k, fn in fns.items():
        out['model'][k] = fn(ckpt['model'][k], 1)
    if ckpt.get('optimizer'):
        names = [n for n, _ in Model(old).named_parameters()]   # Adam's order of the weights
        index = [i for g in ckpt['optimizer']['param_groups'] for i in g['params']]
        state = dict(ckpt['optimizer']['state'])
        for i, name in zip(index, names):
            if name in fns and i in state:
                state[i] = dict(state[i], exp_avg=fns[name](state[i]['exp_avg'], 1),
                                exp_avg_sq=fns[name](state[i]['exp_avg_sq'], 2))
        out['optimizer'] = dict(ckpt['optimizer'], state=state)
    return out


def read_checkpoint(path, device='cpu'):
    """Load a checkpoint dict with ``weights_only=True``; raise CheckpointError if unusable."""
    if os.path.isdir(path):
        path = os.path.join(path, LAST)
    if not os.path.isfile(path):
        raise CheckpointError(f'no checkpoint at {path}')
    try:
        ckpt = torch.load(path, map_location=device, weights_only=True)
    except Exception as e:  # a truncated or foreign file
        raise CheckpointError(f'{path} is not a readable checkpoint: {unreadable_reason(path, e)}'
                              ) from None
    if not isinstance(ckpt, dict) or ckpt.get('format') != FORMAT:
        raise CheckpointError(f'{path} is not a checkpoint of this project (format {FORMAT})')
    return ckpt


def unreadable_reason(path, error):
    """Say in this project's words why torch could not load ``path`` (never torch's advice)."""
    size = os.path.getsize(path)
    if size == 0:
        return 'the file is empty (0 bytes; an interrupted copy or download?)'
    with open(path, 'rb') as f:
        head = f.read(4)
    if head != b'PK\x03\x04':
        return (f'it is not a torch checkpoint (those are zip archives; this {size}-byte file '
                f'starts with {head!r})')
    text = str(error)
    unsafe = re.search(r'Unsupported global: GLOBAL ([\w.]+)', text)
    if isinstance(error, pickle.UnpicklingError) or unsafe:
        return ('it holds pickled Python objects, not only tensors and plain data'
                + (f' ({unsafe.group(1)})' if unsafe else '')
                + '; checkpoints of this project never do, and such files are not loaded')
    if 'central directory' in text or isinstance(error, (EOFError, zipfile.BadZipFile)):
        return f'the archive is incomplete or corrupt ({size} bytes; cut off while copying?)'
    return f'{type(error).__name__}: {text.splitlines()[0] if text else "no details"}'


def load_checkpoint(path, device='cpu'):
    """Return ``(model, config, extras)`` from a checkpoint file or run folder.

    The model is in eval mode with the trained weights on ``device``.  ``extras`` holds the rest
    of the checkpoint: ``table`` (a_mu, a_sigma, pb of the training sequences), ``joint_ranges``,
    ``joint_names``, ``vocab``, ``sentences``, ``words``, ``epoch``, ``seed``, ``split``, ``meta``.
    """
    ckpt = read_checkpoint(path, device)
    cfg = from_dict(ckpt['config'], where=f'checkpoint {path}')
    cfg.compile = False
    model = Model(cfg).to(device)
    model.load_state_dict(ckpt['model'])
    model.eval()
    extras = {k: ckpt[k] for k in ('table', 'joint_ranges', 'joint_names', 'vocab', 'sentences',
                                   'words', 'epoch', 'seed', 'split')}
    extras['meta'] = json.loads(ckpt['meta_json'])
    return model, cfg, extras
