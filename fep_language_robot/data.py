"""The dataset loader: rosbag2 bags of demonstrations in, model-ready tensors out.

This is the one loader used by training, evaluation and the tests.

Conventions (``load_bags``):

- An episode runs from a ``phase: start`` marker on the episode topic (``std_msgs/String`` JSON
  with ``sentence``, ``seed``, ``success``, ...) to the next ``phase: end`` marker.  It becomes
  ``T`` evenly spaced instants from the start marker's bag time to the end marker's; at each the
  camera frame and every joint take the message nearest in bag time (ties: the earlier one)
  among those recorded between the two markers.  Bag time is the episode clock of
  ``bags.stamped``: in live recordings (markers with ``stamp_ns``) the header stamps of
  the frames and joint states and the markers' ``stamp_ns``, so that frames the simulator sent
  late on a loaded machine still fall in their episode; in other bags the time a message was
  recorded (the MCAP log time), the one clock every topic shares.
- Frames: ``rgb8``, ``bgr8``, ``rgba8``, ``bgra8`` and ``mono8`` images of any size become RGB
  at ``image_size`` x ``image_size`` (the whole image resized, cv2 ``INTER_AREA``).
- Joints are picked by name in ``JOINT_NAMES`` order from any JointState messages on the joint
  topic (other joints and other orders are fine; joints may come in separate messages) and
  normalised to [0, 1] per joint.  Ranges are the per-joint min/max over the loaded episodes,
  widened on each side by ``RANGE_MARGIN`` of the span, or more to make the range at least
  ``MIN_SPAN`` wide, then cut back to the hardware limits ``JOINT_LIMITS`` (never inside the
  data), unless ``joint_ranges`` is given.
- Other topics are ignored.  Missing topics or joints, episodes with fewer than ``T`` messages
  of a topic, NaN and unknown sentences raise ``DatasetError`` naming the bag and problem.
- Bags of this project's simulator recorded with the old gripper semantics (uncoupled fingers,
  measured finger position; ``core.episode.check_gripper``) are refused with ``DatasetError``.
- Damaged bags: every intact chunk is read; episodes that overlap a part that could not be read
  are skipped, and a warning names the bag, the parts and the counts.  A bag with nothing
  readable (or not a bag at all) raises ``DatasetError``, or with ``skip_unreadable`` is skipped
  with a warning.
"""

import warnings
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

from fep_language_robot.core.episode import check_gripper, parse_marker
from fep_language_robot.core.joints import JOINT_LIMITS, JOINT_NAMES, normalise
from fep_language_robot.core.language import SentenceError, encode, parse
from fep_sim_bridge.bag_inspect import overlaps
from fep_sim_bridge.bags import (EPISODE_TOPIC, IMAGE_TOPIC, JOINT_TOPIC, BagError, deserialize,
                                 frame_times, header_stamp_ns, pair_episodes, read_raw, stamped,
                                 storage_files)
from fep_sim_bridge.sim import (CUBE_SIZE, IMAGE_SIZE, camera_pixel, grid_positions,
                                named_cubes)

DEFAULT_JOINT_TOPIC, DEFAULT_IMAGE_TOPIC, DEFAULT_EPISODE_TOPIC = (JOINT_TOPIC, IMAGE_TOPIC,
                                                                   EPISODE_TOPIC)
# Joint ranges from data: widened by this fraction of the data's span on each side, so that
# plans slightly beyond the demonstrations stay inside [0, 1]...
RANGE_MARGIN = 0.05
# ... and at least this wide (radians, metres for the finger), so that a joint that never moves
# does not divide by zero.
MIN_SPAN = 0.01
# Channels and the channel order that gives RGB, for each supported image encoding.
ENCODINGS = {'rgb8': (3, [0, 1, 2]), 'bgr8': (3, [2, 1, 0]), 'rgba8': (4, [0, 1, 2]),
             'bgra8': (4, [2, 1, 0]), 'mono8': (1, [0, 0, 0])}


class DatasetError(ValueError):
    """Bags that cannot become a dataset; the message names the bag and the problem."""


class BagDamageWarning(UserWarning):
    """A bag was read with parts skipped (damaged chunks, unreadable bags)."""


def _warn(text):
    warnings.warn(text, BagDamageWarning, stacklevel=3)


@dataclass
class SequenceData:
    """Demonstrations as tensors, in the model's conventions.

    frames: uint8 (N, T, 3, H, W), RGB.  joints: float32 (N, T, J) normalised to [0, 1] per joint
    in ``JOINT_NAMES`` order with ``joint_ranges`` (J, 2) of (low, high) in radians / metres.
    words: int64 (N, 5) word indices of each sentence.  meta: one dict per sequence (bag, seed,
    grid, scene cells, ...) so that a demo can be regenerated.
    """

    frames: torch.Tensor
    joints: torch.Tensor
    joint_ranges: torch.Tensor
    words: torch.Tensor
    sentences: list
    meta: list = field(default_factory=list)

    def __len__(self):
        return self.frames.shape[0]

    def subset(self, index):
        """Return the sequences at ``index`` (a list of ints) as a new SequenceData."""
        idx = torch.as_tensor(index, dtype=torch.long)
        return SequenceData(self.frames[idx], self.joints[idx], self.joint_ranges,
                            self.words[idx], [self.sentences[i] for i in index],
                            [self.meta[i] for i in index] if self.meta else [])


def bag_paths(paths):
    """Expand ``paths`` (one or a list) into bags: a folder holding bag folders gives each."""
    if isinstance(paths, (str, Path)):
        paths = [paths]
    out = []
    for p in map(Path, paths):
        if not p.exists():
            raise DatasetError(f'no bag at {p}')
        if p.is_dir() and not any(p.glob('*.mcap')) and not any(p.glob('*.db3')):
            subs = sorted(d for d in p.iterdir() if d.is_dir()
                          and (any(d.glob('*.mcap')) or any(d.glob('*.db3'))))
            if not subs:
                raise DatasetError(f'{p} is neither a bag nor a folder of bags')
            out.extend(subs)
        else:
            storage_files(p)
            out.append(p)
    return out


def compute_joint_ranges(q):
    """Per-joint (low, high) ranges (J, 2) of joint values q (..., J); see ``RANGE_MARGIN``."""
    q = np.asarray(q, dtype=np.float64).reshape(-1, len(JOINT_NAMES))
    dmin, dmax = q.min(axis=0), q.max(axis=0)
    margin = np.maximum(RANGE_MARGIN * (dmax - dmin), (MIN_SPAN - (dmax - dmin)) / 2)
    lo = np.maximum(dmin - margin, np.minimum(JOINT_LIMITS[:, 0], dmin))
    hi = np.minimum(dmax + margin, np.maximum(JOINT_LIMITS[:, 1], dmax))
    return np.stack([lo, hi], axis=1)


def image_to_rgb(msg, size=None):
    """Turn a ``sensor_msgs/Image`` (rgb8, bgr8, rgba8, bgra8, mono8) into uint8 RGB (H, W, 3).

    With ``size``, resize to ``size`` x ``size`` with cv2 ``INTER_AREA``.
    """
    enc = msg.encoding.lower()
    if enc not in ENCODINGS:
        raise DatasetError(f'image encoding "{msg.encoding}" is not supported '
                           f'(expected one of {", ".join(ENCODINGS)})')
    ch, order = ENCODINGS[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if h == 0 or w == 0 or step < w * ch or data.size < h * step:
        raise DatasetError(f'image of {h}x{w} {enc} with step {step} holds only '
                           f'{data.size} bytes')
    img = data[:h * step].reshape(h, step)[:, :w * ch].reshape(h, w, ch)[:, :, order]
    if size is not None and (h, w) != (size, size):
        img = cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(img)


def nearest(times, targets):
    """Index into sorted ``times`` of the nearest entry to each target (ties: the earlier)."""
    times, targets = np.asarray(times), np.asarray(targets)
    if len(times) == 1:
        return np.zeros(len(targets), dtype=np.int64)
    i = np.clip(np.searchsorted(times, targets), 1, len(times) - 1)
    return np.where(targets - times[i - 1] <= times[i] - targets, i - 1, i)


def sample_times(t_start, t_end, T):
    """``T`` evenly spaced bag times (int64 ns) from ``t_start`` to ``t_end`` inclusive."""
    k = np.arange(T, dtype=np.int64)
    return t_start + (k * (t_end - t_start)) // max(T - 1, 1)


@dataclass
class _BagIndex:
    """What the first pass over a bag finds: markers, joint samples and image times.

    Joint samples are (receive ns, stamp ns, value) lists per joint, image times (receive ns,
    stamp ns) lists; ``_episode_clock`` turns them into the times episodes are cut by.
    """

    topics: dict = field(default_factory=dict)
    markers: list = field(default_factory=list)
    joints: dict = field(default_factory=dict)
    image_times: tuple = field(default_factory=lambda: ([], []))


def _index_bag(path, joint_topic, image_topic, episode_topic, report):
    idx = _BagIndex(joints={name: ([], [], []) for name in JOINT_NAMES})
    wanted = set(JOINT_NAMES)
    for m in read_raw(path, report=report):
        idx.topics.setdefault(m.topic, m.msgtype)
        if m.topic == joint_topic:
            msg = deserialize(m.data, m.msgtype)
            if len(msg.position) != len(msg.name):
                raise DatasetError(f'{path}: a JointState on {joint_topic} has '
                                   f'{len(msg.name)} names but {len(msg.position)} positions')
            t_stamp = header_stamp_ns(m.data)
            for name, q in zip(msg.name, msg.position):
                if name in wanted:
                    idx.joints[name][0].append(m.t_ns)
                    idx.joints[name][1].append(t_stamp)
                    idx.joints[name][2].append(float(q))
        elif m.topic == image_topic:
            idx.image_times[0].append(m.t_ns)
            idx.image_times[1].append(header_stamp_ns(m.data))
        elif m.topic == episode_topic:
            marker = parse_marker(deserialize(m.data, m.msgtype).data)
            if marker is not None:
                idx.markers.append((m.t_ns, marker))
    return idx


def _episode_clock(idx):
    """Put the index on the episode clock (``bags.stamped``), each series sorted by time.

    Joints become {name: (times, values)}, image times (times, ordinals in the bag).
    """
    use_stamps = stamped(idx.markers)
    for name in JOINT_NAMES:
        log_t, stamp_t, v = idx.joints[name]
        t = frame_times(log_t, stamp_t, use_stamps)
        order = np.argsort(t, kind='stable')
        idx.joints[name] = (t[order], np.asarray(v)[order])
    img_t = frame_times(*idx.image_times, use_stamps)
    order = np.argsort(img_t, kind='stable')
    idx.image_times = (img_t[order], order)


def _check_bag(path, idx, joint_topic, image_topic, episode_topic):
    expected = {joint_topic: 'sensor_msgs/msg/JointState', image_topic: 'sensor_msgs/msg/Image',
                episode_topic: 'std_msgs/msg/String'}
    missing = [t for t in expected if t not in idx.topics]
    if missing:
        raise DatasetError(f'{path}: missing topic(s) {", ".join(missing)}; the bag has '
                           f'{", ".join(sorted(idx.topics)) or "no topics"}')
    for topic, msgtype in expected.items():
        if idx.topics[topic] != msgtype:
            raise DatasetError(f'{path}: {topic} is {idx.topics[topic]}, expected {msgtype}')
    absent = [n for n in JOINT_NAMES if not idx.joints[n][0]]
    if absent:
        raise DatasetError(f'{path}: missing joint(s) {", ".join(absent)} on {joint_topic}; '
                           f'needed: {", ".join(JOINT_NAMES)}')


def resample(times, t_start, t_end, T):
    """Resample messages to T instants: the one rule of the loader, the nodes and evaluation.

    ``times``: sorted message times (ns).  Return (the slice of ``times`` within [t_start,
    t_end], the indices into ``times`` of the message nearest to each of the ``T`` evenly
    spaced instants ``sample_times(t_start, t_end, T)``, taken among those in the slice; empty
    when the slice is).  Callers check that the slice holds at least T messages.
    """
    times = np.asarray(times, dtype=np.int64)
    w = slice(int(np.searchsorted(times, t_start, 'left')),
              int(np.searchsorted(times, t_end, 'right')))
    if w.stop <= w.start:
        return w, np.zeros(0, dtype=np.int64)
    return w, w.start + nearest(times[w], sample_times(int(t_start), int(t_end), T))


def _sample_episode(path, k, ep, idx, T, what):
    """Pick, for each of the T instants, the image ordinal and every joint's value."""
    img_t, img_order = idx.image_times
    win, picks = resample(img_t, ep.t_start, ep.t_end, T)
    n_frames = win.stop - win.start
    if n_frames < T:
        raise DatasetError(f'{path}: episode {k} ({what}) has {n_frames} camera frames between '
                           f'its markers, fewer than T={T}')
    images = img_order[picks]
    q = np.empty((T, len(JOINT_NAMES)))
    for j, name in enumerate(JOINT_NAMES):
        t, v = idx.joints[name]
        w, picks = resample(t, ep.t_start, ep.t_end, T)
        if w.stop - w.start < T:
            raise DatasetError(f'{path}: episode {k} ({what}) has {w.stop - w.start} samples '
                               f'of {name} between its markers, fewer than T={T}')
        bad = np.flatnonzero(~np.isfinite(v[w]))
        if len(bad):
            raise DatasetError(f'{path}: episode {k} ({what}): {name} is {v[w][bad[0]]} at '
                               f'{(t[w][bad[0]] - ep.t_start) / 1e9:.3f} s')
        q[:, j] = v[picks]
    return images, q, n_frames


def _decode_images(path, image_topic, wanted, image_size):
    """Second pass: decode the image messages whose ordinals are in ``wanted``."""
    out = {}
    for i, m in enumerate(read_raw(path, [image_topic])):
        if i in wanted:
            try:
                out[i] = image_to_rgb(deserialize(m.data, m.msgtype), image_size)
            except DatasetError as e:
                raise DatasetError(f'{path}: {image_topic}: {e}') from None
    return out


def load_bags(paths, T=50, image_size=64, joint_ranges=None, require_success=True,
              joint_topic=DEFAULT_JOINT_TOPIC, image_topic=DEFAULT_IMAGE_TOPIC,
              episode_topic=DEFAULT_EPISODE_TOPIC, skip_unreadable=False, warn=_warn):
    """Load the episodes of rosbag2 bags as a ``SequenceData`` (see the module docstring).

    ``paths``: a bag, a folder of bags, or a list of them.  ``joint_ranges`` (J, 2): use these
    ranges (a checkpoint's) instead of computing them.  ``require_success``: skip episodes whose
    end marker does not say ``success: true``.  Episodes without an end marker (a cut-off bag)
    are always skipped.  ``*_topic``: the topics of a bag recorded under other names.
    ``skip_unreadable``: skip (with a warning) a bag with nothing readable instead of raising.
    ``warn(text)`` reports damage (default: a ``BagDamageWarning``).
    """
    if T < 2:
        raise DatasetError(f'T must be at least 2, got {T}')
    frames, joints, words, sentences, meta = [], [], [], [], []
    skipped = {'incomplete': 0, 'unsuccessful': 0, 'damaged': 0, 'unreadable bags': 0}
    for path in bag_paths(paths):
        report = {}
        try:
            idx = _index_bag(path, joint_topic, image_topic, episode_topic, report)
            if report['damaged'] and not idx.topics:
                raise BagError(f'{path}: nothing readable ({report["error"]})')
        except BagError as e:
            if not skip_unreadable:
                raise DatasetError(str(e)) from None
            warn(f'skipped {e}')
            skipped['unreadable bags'] += 1
            continue
        if report['damaged']:
            warn(f'{path} is damaged, read what is intact: {report["error"]}')
        _check_bag(path, idx, joint_topic, image_topic, episode_topic)
        _episode_clock(idx)
        picks = []
        for k, ep in enumerate(pair_episodes(idx.markers)):
            if not ep.complete:
                skipped['incomplete'] += 1
                continue
            old = check_gripper(ep.start) or check_gripper(ep.end)
            if old:
                raise DatasetError(f'{path}: episode {k} ("{ep.sentence}") was {old}')
            if require_success and not ep.success:
                skipped['unsuccessful'] += 1
                continue
            if overlaps(report['lost_ranges'], ep.t_start, ep.t_end):
                warn(f'{path}: skipped episode {k} ("{ep.sentence}"): it overlaps a damaged '
                     'part of the bag')
                skipped['damaged'] += 1
                continue
            what = f'"{ep.sentence}"'
            try:
                task = parse(ep.sentence)
            except SentenceError as e:
                raise DatasetError(f'{path}: episode {k}: {e}') from None
            images, q, n_frames = _sample_episode(path, k, ep, idx, T, what)
            picks.append(images)
            joints.append(q)
            words.append(encode(task))
            sentences.append(task.sentence)
            info = {key: v for key, v in ep.start.items() if key != 'phase'}
            info.update({key: v for key, v in ep.end.items() if key != 'phase'})
            info.update(bag=str(path), episode=k, t_start_ns=int(ep.t_start),
                        t_end_ns=int(ep.t_end), n_frames=int(n_frames))
            meta.append(info)
        wanted = set(int(i) for p in picks for i in p)
        decoded = _decode_images(path, image_topic, wanted, image_size)
        for p in picks:
            frames.append(np.stack([decoded[int(i)] for i in p]).transpose(0, 3, 1, 2))
    if not frames:
        raise DatasetError(f'no usable episodes in {paths} (skipped '
                           + ', '.join(f'{v} {k}' for k, v in skipped.items()) + ')')
    q = np.stack(joints)
    if joint_ranges is None:
        ranges = compute_joint_ranges(q)
    else:
        ranges = np.asarray(joint_ranges, dtype=np.float64)
        if ranges.shape != (len(JOINT_NAMES), 2) or not (ranges[:, 1] > ranges[:, 0]).all():
            raise DatasetError(f'joint_ranges must be ({len(JOINT_NAMES)}, 2) with high > low, '
                               f'got {ranges.tolist()}')
    return SequenceData(frames=torch.from_numpy(np.stack(frames)),
                        joints=torch.from_numpy(normalise(q, ranges).astype(np.float32)),
                        joint_ranges=torch.from_numpy(ranges.astype(np.float32)),
                        words=torch.from_numpy(np.stack(words)), sentences=sentences,
                        meta=meta)


def named_cube_points(data, image_size):
    """Return where each sequence's named cubes are in its first frame, in model coordinates.

    ``targets`` float32 (N, 2, 2): the (x, y) in [-1, 1] (the soft-argmax grid of a model frame
    of ``image_size`` pixels, ``model.keypoints.pixel_grid``) of the sentence's object and of a
    put's base, from the scene cells the demo's start marker records (the cubes rest on the
    table until the arm moves them); ``mask`` float32 (N, 2): 0 where a sentence names no base.
    The targets of the pointers' training term (``cfg.pointer_weight``).
    """
    targets = np.zeros((len(data), 2, 2), np.float32)
    mask = np.zeros((len(data), 2), np.float32)
    for i, (sentence, m) in enumerate(zip(data.sentences, data.meta or [{}] * len(data))):
        if 'cells' not in m or m.get('grid') not in ('train', 'test'):
            raise DatasetError(f'{m.get("bag", "sequence")} episode {m.get("episode", i)}: its '
                               'start marker records no scene cells and grid, so where its '
                               'cubes are is unknown (pointer_weight needs them)')
        names = named_cubes(parse(sentence))
        pos = grid_positions(m['grid'])
        for k, name in enumerate(names):
            if name not in m['cells']:
                raise DatasetError(f'{m.get("bag", "sequence")} episode {m.get("episode", i)}: '
                                   f'"{sentence}" names a {name} cube its scene lacks')
            xy = pos[tuple(m['cells'][name])]
            targets[i, k] = camera_to_model(
                camera_pixel((float(xy[0]), float(xy[1]), CUBE_SIZE / 2)), image_size)
            mask[i, k] = 1.0
    return torch.from_numpy(targets), torch.from_numpy(mask)


def camera_to_model(pixel, image_size):
    """Return camera image (column, row) in pixels as (x, y) in [-1, 1] of a model frame.

    The model's soft-argmax grid (``model.keypoints.pixel_grid``) puts -1 and 1 on the centres
    of the first and last of ``image_size`` pixels; the camera's pixels are ``IMAGE_SIZE``
    across, continuous (pixel i spans [i, i + 1]).
    """
    idx = np.asarray(pixel, dtype=np.float64) * image_size / IMAGE_SIZE - 0.5
    return idx / (image_size - 1) * 2 - 1


def model_to_camera(xy, image_size):
    """Return (x, y) in [-1, 1] of a model frame as camera (column, row) in pixels."""
    idx = (np.asarray(xy, dtype=np.float64) + 1) / 2 * (image_size - 1)
    return (idx + 0.5) * IMAGE_SIZE / image_size
