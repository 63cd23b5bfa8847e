"""The model and training configuration: one flat dataclass, read from ``params/<preset>.yaml``.

Every size and hyper-parameter of the model, the loss and the training loop lives here, so that a
checkpoint stores its whole configuration as a plain dict and ``--set key=value`` can change any
of them.  Where the paper is silent the default is the choice made for this project and the
comment says so.
"""

import dataclasses
import math
import os
from dataclasses import dataclass, field

import yaml

from fep_language_robot.core.language import VERBS

PARAMS_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(
    os.path.abspath(__file__)))), 'params')
# The installed package keeps the YAML files under share/; fall back to it when run installed.
_SHARE_PARAMS = os.path.join('share', 'fep_language_robot', 'params')


CONV_MODES = ('paper', 'fused')
PRODUCT_DTYPES = ('float32', 'bfloat16', 'auto')
LR_SCHEDULES = ('constant', 'cosine')
POINTER_BLOCKS = ('none', 'both', 'base')
DRIVE_BLOCKS = ('all', 'verb')


class ConfigError(ValueError):
    """A configuration problem: unknown preset, unknown key or a value of the wrong type."""


@dataclass
class Config:
    """All sizes and hyper-parameters (defaults: the paper's model, ``params/paper.yaml``)."""

    # --- data ---
    T: int = 50                      # frames per sequence; the rollout runs T - 1 steps
    # frames are resized to image_size x image_size RGB (by the loader and the nodes; fep
    # evaluate judges plans at this size)
    image_size: int = 64
    n_joints: int = 6
    n_words: int = 5                 # word steps of a sentence
    n_vocab: int = 20
    # --- vision (ConvLSTM) ---
    # attention window resolution (64 -> 40: factor 0.625); without attention the whole frame
    # at this size
    glimpse_size: int = 40
    vision_channels: list = field(default_factory=lambda: [16, 32, 64])
    kernel: int = 5                  # conv kernel (stride 2 up, padding kernel // 2)
    deconv_kernel: int = 6           # transposed conv kernel (stride 2 down, padding 2)
    # 'paper': per layer a stride-2 conv (bottom-up), a conv (recurrent) and a transposed conv
    # (top-down), as the paper.  'fused': one conv per layer over [space-to-depth(bottom-up),
    # h, nearest-upsampled top-down] and a conv + pixel shuffle decoder: the same connectivity
    # with 4 instead of 10 convolutions per step (a CPU speed choice, see params/cpu.yaml).
    conv_mode: str = 'paper'
    # --- proprioception (LSTM) ---
    proprio_units: list = field(default_factory=lambda: [256, 128, 64])
    n_ref: int = 10                  # softmax code: reference points per joint on [0, 1]
    ref_var: float = 0.01            # p_k ~ exp(-(c_k - x)^2 / ref_var)
    readout_hidden: int = 256        # MLP readouts: one hidden layer + LayerNorm + ReLU
    # --- attention and visual working memories ---
    use_attention: bool = True       # ablation: False = fixed full-image window (resize only)
    use_vwm1: bool = True            # ablation: False = no image-space memory
    use_vwm2: bool = True            # ablation: False = no attended-space memory
    att_scale_min: float = 0.2       # window scale (fraction of the image) in (min, 1)
    att_scale_init: float = 0.9      # initial window scale (choice: near the whole image)
    vwm2_scale_range: float = 0.5    # VWM-2 transform: scale = exp(range * tanh(raw))
    vwm2_shift_range: float = 0.5    # VWM-2 transform: shift = range * tanh(raw) (of half-width)
    # --- associative PV-RNN (MTRNN cell) ---
    d_dim: int = 256
    z_dim: int = 20
    tau: float = 50.0                # time constant (paper silent; the authors' code: 50)
    # --- language ---
    lang_units: int = 40
    pb_dim: int = 10
    # --- the path from the sentence to the arm (beyond the paper; both False = the paper) ---
    # pb_drive: PB also biases the gates of every visual and proprioceptive layer (model/task.py:
    # the task code modulates the layers that place the gripper and the attention).
    pb_drive: bool = False
    # pb_per_sentence: the training table holds one PB per sentence, shared by its sequences
    # (the paper: one PB per sequence).  Each PB then gets an update from every batch that
    # holds its sentence, and the PBs of one sentence cannot drift apart.
    pb_per_sentence: bool = False
    # pb_additive: the training table's PBs are kept at PB = V[verb] + N[noun] (model/compose.py),
    # projected onto that structure after every update (training/table.py), so that a sentence
    # never learned has the PB its words give, and the layers learn from additive PBs only.
    pb_additive: bool = False
    # pb_noun_dims: with pb_additive, k > 0 keeps the verb and the noun on separate dims, PB =
    # [V[verb], N[noun]] with the noun on the last k (training/table.py): additive PBs of 10
    # dims cannot hold A1's 8 verb parts and 5 noun parts apart (7 + 4 contrasts), and the
    # shipped model's nouns lie in its verbs' span as far as random parts would
    # (`fep analyse pb`, noun_in_verb_span).  0: both on every dim.  At 64 pixels measured
    # worse on the validation compositions; at 32, with pointers reading their word's block
    # (pointer_blocks), better: the `cpu` preset has 6 of 16 (docs/experiments.md).
    pb_noun_dims: int = 0
    # keypoints: each proprioceptive layer also reads the soft-argmax (x, y) of every channel of
    # its visual layer (model/keypoints.py), a smooth code of where things are.
    keypoints: bool = False
    # keypoints_only: the proprioceptive layers read vision through the keypoints alone (not the
    # flattened maps), so that the arm can depend on the scene only through where things are.
    keypoints_only: bool = False
    # keypoint_temp: the soft-argmax temperature each channel starts at (learned from there);
    # the maps lie in (-1, 1), and a cube covers a few of a map's pixels
    keypoint_temp: float = 0.1
    # scene_keypoints: C > 0 adds C soft-argmax keypoints of a small convolutional net on the
    # first observed frame, read by every proprioceptive layer at every step (model/keypoints.py,
    # SceneKeypoints): where the cubes are, by a path that only the joints train (0: off)
    scene_keypoints: int = 0
    # scene_fixed: the scene keypoints' convolutions and temperatures keep their random initial
    # values (random features that follow the scene from the start and cannot collapse onto
    # what is the same in every first frame, the arm at home)
    scene_fixed: bool = False
    # pointers: P > 0 adds P soft-argmax positions of the first observed frame whose maps are
    # selected by PB (model/keypoints.py, Pointers): where the cubes the sentence names are,
    # read by every proprioceptive layer at every step; a noun's part of PB picks its cube's
    # colour whatever the verb (0: off)
    pointers: int = 0
    # pointer_weight: with pointers, the weight of a training term that teaches pointer 0 where
    # the sentence's object is in the first frame and pointer 1 a put's base (the scene cells
    # of the training demos' start markers, data.named_cube_points): squared error of (x, y)
    # in [-1, 1].  0: the pointers learn from the joints alone
    pointer_weight: float = 0.0
    # pointer_blocks: with pb_noun_dims k > 0 and 2 pointers, which block of PB each pointer's
    # query reads: 'both': pointer 0 the noun's (its last k dims), pointer 1 the verb's (the
    # rest), the object being named by the noun and a put's base by the verb (``put on
    # green``); 'base': pointer 1 the verb's, pointer 0 all of PB; 'none': both read all.  So
    # that a noun seen as a put's object in one composition only cannot move the base pointer
    pointer_blocks: str = 'none'
    # drive_blocks: with pb_drive and pb_noun_dims k > 0, which of PB the task drive reads:
    # 'all', or 'verb' (the first pb_dim - k dims): the noun then reaches the layers only
    # through where the object pointer lands, so that a noun learned with one put (put yellow
    # on yellow) biases no gate a put on another base never saw
    drive_blocks: str = 'all'
    # --- loss (equation 31) ---
    w: float = 0.05                  # meta-prior on the KL for steps t >= 2
    w_first: float = 1.0             # KL weight at t = 1 (authors' code: 1; paper silent)
    k: float = 100.0                 # binding coefficient
    vision_weight: float = 1.0       # scale of L_v (mean over pixels, summed over steps)
    joint_weight: float = 1.0        # scale of L_m (KL summed over codes, mean over joints)
    language_weight: float = 1.0     # scale of L_S (squared error, summed over words and vocab)
    focal_alpha: float = 1.0         # S1 focal weighting: c = focal_base + alpha * dist^2
    focal_base: float = 1.0          # (choice: base 1 keeps the focal region in the loss)
    focal_epochs: int = -1           # use the focal weighting for the first N epochs (-1: all)
    # --- rollout ---
    obs_ratio: float = 0.1           # closed-loop inputs: obs_ratio * obs + (1 - ratio) * pred
    closed_loop_from: int = 2        # first step (1-based) that mixes in the own prediction
    # A teacher-forcing curriculum (beyond the paper; -1: off): training starts with obs_ratio
    # obs_ratio_start and moves linearly to obs_ratio over the first obs_ratio_epochs epochs,
    # so that the real frames and joints carry the scene to every step before the model has to.
    obs_ratio_start: float = -1.0
    obs_ratio_epochs: int = 0
    # A length curriculum (beyond the paper; 0, or T_start >= T: off): training starts on the
    # first T_start frames of every sequence and lengthens them linearly to T over the first
    # T_epochs epochs, so that the plateau at the mean trajectory is crossed on cheaper, shorter
    # rollouts.
    T_start: int = 0
    T_epochs: int = 0
    # A task curriculum (beyond the paper; '': off): for the first verbs_epochs epochs only the
    # sequences of these verbs are trained (comma-separated, as the verbs are spelt: 'grasp',
    # 'move left', 'put on blue'), so that reaching for the named cube is learned on a few
    # behaviours before the others share it.
    verbs_start: str = ''
    verbs_epochs: int = 0
    # A data curriculum (beyond the paper; 0: off): for the first demos_epochs epochs only the
    # first demos_start sequences of each sentence are trained, so that the epochs of the
    # plateau at the mean trajectory, whose end comes after a number of epochs rather than of
    # updates, cost less; then every sequence.
    demos_start: int = 0
    demos_epochs: int = 0
    # --- training ---
    epochs: int = 5000
    batch_size: int = 5
    lr: float = 5.0e-4               # Adam, weights
    lr_table: float = 1.5e-2         # Adam, per-sequence A and PB (authors: 30 x lr)
    # step-size schedule of both (beyond the paper, whose lr is constant): a linear warm-up over
    # lr_warmup_epochs, then 'constant', or 'cosine' down to lr_min_ratio x lr at the last epoch
    lr_schedule: str = 'constant'
    lr_warmup_epochs: int = 0
    lr_min_ratio: float = 0.1
    # first 0-based epoch of the cosine's descent (-1: where the warm-up ends); until then the
    # full step size.  With ``fep train --resume`` it gives a run a decaying tail of its own.
    lr_decay_start: int = -1
    weight_decay: float = 1.0e-5     # weights only (authors' code)
    adam_beta2: float = 0.999        # Adam's second-moment decay, weights and table (torch's)
    grad_clip: float = 0.2           # l2 norm clip, weights and table clipped separately
    a_sigma_init: float = 0.0        # initial A_sigma (log std of the posterior)
    # added to the forget-gate biases of the visual and proprioceptive LSTMs at initialisation
    # (beyond the paper, which is silent: 0 leaves the forget gates at sigmoid(0) = 0.5, so a
    # step-1 input fades by half every step; Jozefowicz et al. 2015 start them at 1)
    forget_bias: float = 0.0
    pb_init_std: float = 0.1         # PB rows start as N(0, std): distinct per sequence
    checkpoint_every: int = 50       # epochs between checkpoints
    num_threads: int = 0             # torch threads (0: leave torch's default)
    compile: bool = False            # torch.compile the step function
    # dtype of the rollout's per-step matrix products while training (model/shared.py):
    # 'bfloat16' halves the weight traffic of the large maps on CPUs with bf16 matrix units;
    # the weight gradients stay float32 (planning and description are always float32; under
    # compile, whose steps are plain products, the setting has no effect).  'auto': bfloat16
    # on a CPU with bf16 matrix units (AMX-BF16, read from /proc/cpuinfo), float32 elsewhere:
    # emulated bf16 products are slower than float32 on AVX2 CPUs, and AVX512-BF16 without AMX
    # is too (`fep bench train --preset cpu --batch 20`, AMD EPYC: 0.140-0.145 s a sequence
    # against 0.132-0.133, interleaved; docs/experiments.md).
    product_dtype: str = 'float32'

    def lr_scale(self, epoch):
        """Return the factor of lr and lr_table in 0-based ``epoch`` (the schedule)."""
        if epoch < self.lr_warmup_epochs:
            return (epoch + 1) / (self.lr_warmup_epochs + 1)
        begin = max(self.lr_warmup_epochs, self.lr_decay_start)
        if self.lr_schedule == 'constant' or epoch < begin:
            return 1.0
        span = max(self.epochs - 1 - begin, 1)
        done = min((epoch - begin) / span, 1.0)
        cosine = 0.5 * (1.0 + math.cos(math.pi * done))
        return self.lr_min_ratio + (1.0 - self.lr_min_ratio) * cosine

    def obs_ratio_at(self, epoch):
        """Return the training obs_ratio of 0-based ``epoch`` (the curriculum, if any)."""
        if self.obs_ratio_start < 0.0 or epoch >= self.obs_ratio_epochs:
            return self.obs_ratio
        return self.obs_ratio_start + (self.obs_ratio - self.obs_ratio_start) * (
            epoch / self.obs_ratio_epochs)

    def T_at(self, epoch):
        """Return the frames per training sequence in 0-based ``epoch`` (the curriculum)."""
        if not self.T_start or self.T_start >= self.T or epoch >= self.T_epochs:
            return self.T
        return self.T_start + round((self.T - self.T_start) * epoch / self.T_epochs)

    def verbs_at(self, epoch):
        """Return the verbs trained in 0-based ``epoch`` (None: all; the task curriculum)."""
        if not self.verbs_start or epoch >= self.verbs_epochs:
            return None
        return self._verbs_start()

    def demos_at(self, epoch):
        """Return the sequences per sentence trained in 0-based ``epoch`` (None: all)."""
        if not self.demos_start or epoch >= self.demos_epochs:
            return None
        return self.demos_start

    def _verbs_start(self):
        return tuple(v.strip() for v in self.verbs_start.split(',')) if self.verbs_start else ()

    @property
    def steps(self):
        """Return the number of rollout steps of a full sequence (frame t predicts t + 1)."""
        return self.T - 1

    def to_dict(self):
        """Return the configuration as plain data (for checkpoints and JSON)."""
        return dataclasses.asdict(self)

    def validate(self):
        """Raise ConfigError if values are inconsistent."""
        if len(self.vision_channels) != len(self.proprio_units):
            raise ConfigError('vision_channels and proprio_units need the same number of layers, '
                              f'got {len(self.vision_channels)} and {len(self.proprio_units)}')
        size = self.glimpse_size
        for _ in self.vision_channels:
            if size % 2:
                raise ConfigError(f'glimpse_size {self.glimpse_size} must stay even through '
                                  f'{len(self.vision_channels)} stride-2 layers')
            size //= 2
        if self.conv_mode not in CONV_MODES:
            raise ConfigError(f'conv_mode must be one of {", ".join(CONV_MODES)}, '
                              f'got {self.conv_mode!r}')
        if self.product_dtype not in PRODUCT_DTYPES:
            raise ConfigError(f'product_dtype must be one of {", ".join(PRODUCT_DTYPES)}, '
                              f'got {self.product_dtype!r}')
        if self.lr_schedule not in LR_SCHEDULES:
            raise ConfigError(f'lr_schedule must be one of {", ".join(LR_SCHEDULES)}, '
                              f'got {self.lr_schedule!r}')
        if not 0.0 < self.adam_beta2 < 1.0:
            raise ConfigError(f'adam_beta2 must be in (0, 1), got {self.adam_beta2}')
        if not 0.0 <= self.lr_min_ratio <= 1.0:
            raise ConfigError(f'lr_min_ratio must be in [0, 1], got {self.lr_min_ratio}')
        if self.keypoints_only and not self.keypoints:
            raise ConfigError('keypoints_only needs keypoints: true')
        if self.pb_noun_dims and not (self.pb_additive and self.pb_noun_dims < self.pb_dim):
            raise ConfigError(f'pb_noun_dims {self.pb_noun_dims} needs pb_additive: true and '
                              f'fewer dims than pb_dim ({self.pb_dim}), one left for the verb')
        if self.pointer_weight and not self.pointers:
            raise ConfigError('pointer_weight needs pointers > 0')
        if self.pointer_blocks not in POINTER_BLOCKS:
            raise ConfigError(f'pointer_blocks must be one of {", ".join(POINTER_BLOCKS)}, '
                              f'got {self.pointer_blocks!r}')
        if self.pointer_blocks != 'none' and not (self.pointers == 2 and self.pb_noun_dims):
            raise ConfigError('pointer_blocks needs pointers: 2 and pb_noun_dims > 0 (the '
                              f'blocks they read), got {self.pointers} and {self.pb_noun_dims}')
        if self.drive_blocks not in DRIVE_BLOCKS:
            raise ConfigError(f'drive_blocks must be one of {", ".join(DRIVE_BLOCKS)}, '
                              f'got {self.drive_blocks!r}')
        if self.drive_blocks != 'all' and not (self.pb_drive and self.pb_noun_dims):
            raise ConfigError('drive_blocks needs pb_drive: true and pb_noun_dims > 0, got '
                              f'{self.pb_drive} and {self.pb_noun_dims}')
        if self.scene_fixed and not self.scene_keypoints:
            raise ConfigError('scene_fixed needs scene_keypoints > 0')
        if self.T < 2:
            raise ConfigError(f'T must be at least 2, got {self.T}')
        if self.T_start and self.T_start < 2:
            raise ConfigError(f'T_start must be at least 2 (or 0: no curriculum), '
                              f'got {self.T_start}')
        unknown = [v for v in self._verbs_start() if v not in VERBS]
        if unknown:
            raise ConfigError(f'verbs_start: unknown verb {unknown[0]!r}, expected '
                              f'comma-separated verbs of {", ".join(VERBS)}')
        if not 0.0 <= self.obs_ratio <= 1.0:
            raise ConfigError(f'obs_ratio must be in [0, 1], got {self.obs_ratio}')
        if self.obs_ratio_start != -1.0 and not 0.0 <= self.obs_ratio_start <= 1.0:
            raise ConfigError('obs_ratio_start must be in [0, 1] (or -1: no curriculum), '
                              f'got {self.obs_ratio_start}')
        if self.forget_bias != self.forget_bias or abs(self.forget_bias) > 10.0:
            raise ConfigError(f'forget_bias must be in [-10, 10], got {self.forget_bias}')
        for key, low, strict in RANGES:
            value = getattr(self, key)
            values = value if isinstance(value, list) else [value]
            if not values or not all(v > low if strict else v >= low for v in values) \
                    or any(v != v or v in (float('inf'), float('-inf')) for v in values):
                raise ConfigError(f'{key} must be {">" if strict else ">="} {low:g}'
                                  f'{" (each)" if isinstance(value, list) else ""}, got {value}')
        if not 0.0 < self.att_scale_min <= self.att_scale_init <= 1.0:
            raise ConfigError('need 0 < att_scale_min <= att_scale_init <= 1, got '
                              f'{self.att_scale_min} and {self.att_scale_init}')
        return self


# (key, bound, strict): every numeric key with a range, checked by validate() before any use.
RANGES = [(k, 0, True) for k in (
    'image_size', 'n_joints', 'n_words', 'n_vocab', 'glimpse_size', 'vision_channels', 'kernel',
    'deconv_kernel', 'proprio_units', 'n_ref', 'ref_var', 'readout_hidden', 'd_dim', 'z_dim',
    'lang_units', 'pb_dim', 'epochs', 'batch_size', 'lr', 'lr_table', 'grad_clip',
    'checkpoint_every', 'keypoint_temp')] + [(k, 0, False) for k in (
        'vwm2_scale_range', 'vwm2_shift_range', 'w', 'w_first',
        'k', 'vision_weight', 'joint_weight', 'language_weight', 'focal_alpha', 'focal_base',
        'weight_decay', 'pb_init_std', 'num_threads', 'obs_ratio_epochs', 'T_epochs',
        'verbs_epochs', 'demos_start', 'demos_epochs',
        'lr_warmup_epochs', 'scene_keypoints', 'pb_noun_dims', 'pointers', 'pointer_weight')] + [
    ('tau', 1, False), ('closed_loop_from', 1, False), ('focal_epochs', -1, False),
    ('lr_decay_start', -1, False)]


FIELDS = {f.name: f for f in dataclasses.fields(Config)}


def _coerce(key, value):
    """Check ``value`` against the type of field ``key``; return it (ints promoted to float)."""
    default = getattr(Config(), key)
    if isinstance(default, bool):
        ok = isinstance(value, bool)
    elif isinstance(default, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(default, float):
        if isinstance(value, str):  # YAML 1.1 reads 3e-3 (no dot) as a string
            try:
                value = float(value)
            except ValueError:
                pass
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        value = float(value) if ok else value
    elif isinstance(default, str):
        ok = isinstance(value, str)
    elif isinstance(default, list):
        ok = isinstance(value, list) and all(isinstance(v, int) for v in value)
    else:  # pragma: no cover
        ok = True
    if not ok:
        raise ConfigError(f'{key} must be of type {type(default).__name__} '
                          f'(like {default!r}), got {value!r}')
    return value


def from_dict(values, where='config'):
    """Build a Config from a dict, refusing unknown keys by name."""
    unknown = sorted(set(values) - set(FIELDS))
    if unknown:
        raise ConfigError(f'unknown key{"s" if len(unknown) > 1 else ""} '
                          f'{", ".join(unknown)} in {where}; valid keys: '
                          f'{", ".join(FIELDS)}')
    if isinstance(values.get('pointer_blocks'), bool):     # the runs of 2026-12-22 (a bool)
        values = {**values, 'pointer_blocks': 'both' if values['pointer_blocks'] else 'none'}
    return Config(**{k: _coerce(k, v) for k, v in values.items()}).validate()


def preset_path(preset):
    """Return the YAML file of a preset name (or the path itself if it is a file)."""
    if os.path.isfile(preset):
        return preset
    for root in (PARAMS_DIR, os.path.join(os.sys.prefix, _SHARE_PARAMS)):
        path = os.path.join(root, f'{preset}.yaml')
        if os.path.isfile(path):
            return path
    names = sorted(n[:-5] for n in os.listdir(PARAMS_DIR)
                   if n.endswith('.yaml') and n[:-5] in PRESETS) if os.path.isdir(PARAMS_DIR) \
        else list(PRESETS)
    raise ConfigError(f'unknown preset "{preset}", expected one of {", ".join(names)}')


PRESETS = ('paper', 'cpu')


def parse_overrides(items):
    """Turn ``['key=value', ...]`` into a dict with values typed as YAML (``3``, ``[1, 2]``)."""
    out = {}
    for item in items or ():
        key, sep, text = item.partition('=')
        key = key.strip()
        if not sep or not key:
            raise ConfigError(f'--set expects key=value, got "{item}"')
        try:
            out[key] = yaml.safe_load(text)
        except yaml.YAMLError as e:
            raise ConfigError(f'--set {key}: value "{text}" is not valid YAML ({e})')
    return out


def preset_values(preset, _seen=()):
    """Return the key: value mapping of a preset, its ``base`` preset's keys under its own.

    A preset file may name ``base: <preset>`` and list only the keys it changes (``cpu.yaml``
    overlays ``paper.yaml``); keys no file names keep the ``Config`` defaults.
    """
    path = preset_path(preset)
    with open(path) as f:
        values = yaml.safe_load(f) or {}
    if not isinstance(values, dict):
        raise ConfigError(f'{path} must hold a mapping of key: value')
    base = values.pop('base', None)
    from_dict(values, where=path)
    if base is None:
        return values
    if base in _seen or base == preset:
        raise ConfigError(f'{path}: base "{base}" leads back to itself')
    return dict(preset_values(str(base), _seen + (preset,)), **values)


def load_config(preset='paper', overrides=None):
    """Read ``params/<preset>.yaml`` and apply ``overrides`` (a dict or ``key=value`` strings)."""
    path = preset_path(preset)
    values = preset_values(preset)
    if overrides is not None and not isinstance(overrides, dict):
        overrides = parse_overrides(overrides)
    values.update(overrides or {})
    return from_dict(values, where=f'{path} + --set overrides')


# The keys a resumed run may change (``--resume --set``): the step sizes and their schedule and
# how the run executes; the model, the data and the batches stay those of its checkpoint.
RESUME_KEYS = ('lr', 'lr_table', 'lr_schedule', 'lr_min_ratio', 'lr_decay_start', 'grad_clip',
               'checkpoint_every', 'num_threads', 'compile')


def resume_config(cfg, overrides):
    """Return a resumed run's ``cfg`` with ``overrides`` (``key=value`` strings or a dict).

    A key may change only if it is in RESUME_KEYS; one set to the value the checkpoint already
    has is accepted whatever it is, so that the command that started a run also resumes it.
    """
    values = overrides if isinstance(overrides, dict) else parse_overrides(overrides)
    current = cfg.to_dict()
    new = from_dict({**current, **values}, where='the checkpoint + --set overrides')
    changed = sorted(k for k in values if k not in RESUME_KEYS and getattr(new, k) != current[k])
    if changed:
        raise ConfigError(f'--set {", ".join(changed)}: a resumed run keeps the configuration '
                          f'of its checkpoint ({", ".join(f"{k}={current[k]}" for k in changed)});'
                          f' on --resume only {", ".join(RESUME_KEYS)} can change')
    return new


def cpu_bf16_units():
    """Return whether this CPU has bf16 matrix units (the AMX-BF16 flag; see product_dtype)."""
    try:
        with open('/proc/cpuinfo') as f:
            flags = next((line.split(':', 1)[1].split() for line in f
                          if line.startswith('flags')), [])
    except OSError:
        return False
    return 'amx_bf16' in flags


def product_dtype(cfg):
    """Return the torch dtype name of ``cfg.product_dtype`` on this machine ('auto' resolved)."""
    if cfg.product_dtype != 'auto':
        return cfg.product_dtype
    return 'bfloat16' if cpu_bf16_units() else 'float32'
