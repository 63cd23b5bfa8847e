"""rosbag2 bags in MCAP storage: writing, crash-safe reading and repair, without ROS.

Bags are written with ``rosbags`` in the standard rosbag2 layout (a directory with
``metadata.yaml`` version 9 and one ``.mcap`` file, CDR messages, ``ros2msg`` schemas), which is
what ``ros2 bag play`` on Jazzy reads.  Chunks are zstd-compressed.

Crash safety: rosbags writes ``metadata.yaml`` and the MCAP summary only on close, and keeps the
current chunk in memory.  ``BagWriter`` therefore closes and flushes a chunk whenever it holds
``chunk_bytes`` of messages or (if ``flush_s`` is set, as the recorder does) ``flush_s`` seconds
have passed, so a process that dies loses at most the last unflushed chunk.  Reading never needs
``metadata.yaml`` or the MCAP footer: ``read_raw`` reads every intact chunk of a cut-off or
damaged file and reports what it skipped, and ``repair`` writes such a bag's messages into a new,
complete bag.
"""

import os
import shutil
import struct
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml
from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness, QosReliability,
                                QosTime)
from rosbags.rosbag2 import CompressionFormat, CompressionMode, Reader, StoragePlugin, Writer
from rosbags.rosbag2.errors import ReaderError
from rosbags.rosbag2.metadata import parse_qos
from rosbags.typesys import Stores, get_typestore

from fep_sim_bridge.mcap_salvage import Salvage

# The topics of a recording (other names: the --*-topic options and topic parameters).
JOINT_TOPIC, IMAGE_TOPIC, EPISODE_TOPIC = '/joint_states', '/camera/image_raw', '/task/episode'
TOPIC_TYPES = {'/joint_states': 'sensor_msgs/msg/JointState',
               '/camera/image_raw': 'sensor_msgs/msg/Image',
               '/task/episode': 'std_msgs/msg/String',
               '/sim/scene': 'std_msgs/msg/String'}
# How each topic is published in this project (reliable, transient local, depth), as sim_node
# and demonstrator_node do: stored as the offered QoS of bags written offline, and offered by
# player_node for bags that recorded none.
TOPIC_QOS = {'/joint_states': (True, False, 10), '/camera/image_raw': (False, False, 5),
             '/task/episode': (True, False, 10), '/sim/scene': (True, True, 1)}
# A chunk is closed (compressed, written and flushed to the OS) when it holds this many bytes.
CHUNK_BYTES = 1 << 20
METADATA = 'metadata.yaml'
BAG_VERSION = 9

_typestore = None


class BagError(ValueError):
    """A bag that cannot be read or written; the message names the bag and the problem."""


def typestore():
    """Return the ROS 2 Jazzy message typestore of rosbags (created once)."""
    global _typestore
    if _typestore is None:
        _typestore = get_typestore(Stores.ROS2_JAZZY)
    return _typestore


def qos_profile(reliable=True, latched=False, depth=10):
    """Return a rosbags ``Qos`` (keep last ``depth``, other policies default) for a bag."""
    default = QosTime(0, 0)
    return Qos(QosHistory.KEEP_LAST, int(depth),
               QosReliability.RELIABLE if reliable else QosReliability.BEST_EFFORT,
               QosDurability.TRANSIENT_LOCAL if latched else QosDurability.VOLATILE,
               default, default, QosLiveliness.AUTOMATIC, default, False)


def serialize(msg, msgtype=None):
    """Serialise a rosbags message object to CDR bytes (exact size, little endian)."""
    return bytes(typestore().serialize_cdr(msg, msgtype or msg.__msgtype__))


def deserialize(data, msgtype):
    """Deserialise CDR bytes of ``msgtype`` (e.g. ``sensor_msgs/msg/Image``)."""
    try:
        return typestore().deserialize_cdr(data, msgtype)
    except KeyError:
        raise BagError(f'message type {msgtype} is not known to the Jazzy typestore') from None


def _stamp(t_ns):
    ts = typestore()
    return ts.types['builtin_interfaces/msg/Time'](sec=int(t_ns // 10**9),
                                                   nanosec=int(t_ns % 10**9))


def _header(t_ns, frame_id=''):
    return typestore().types['std_msgs/msg/Header'](stamp=_stamp(t_ns), frame_id=frame_id)


def joint_state_msg(t_ns, names, positions, velocities):
    """Return a ``sensor_msgs/msg/JointState`` stamped ``t_ns`` (no efforts)."""
    return typestore().types['sensor_msgs/msg/JointState'](
        header=_header(t_ns), name=list(names),
        position=np.asarray(positions, dtype=np.float64),
        velocity=np.asarray(velocities, dtype=np.float64),
        effort=np.zeros(0, dtype=np.float64))


def image_msg(t_ns, rgb, frame_id='camera'):
    """Return a ``sensor_msgs/msg/Image`` in ``rgb8`` from a uint8 (H, W, 3) array."""
    rgb = np.ascontiguousarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f'image must be uint8 (H, W, 3), got {rgb.dtype} {rgb.shape}')
    h, w, _ = rgb.shape
    return typestore().types['sensor_msgs/msg/Image'](
        header=_header(t_ns, frame_id), height=h, width=w, encoding='rgb8', is_bigendian=0,
        step=w * 3, data=rgb.reshape(-1))


def string_msg(text):
    """Return a ``std_msgs/msg/String``."""
    return typestore().types['std_msgs/msg/String'](data=str(text))


class BagWriter:
    """Write a rosbag2 bag (MCAP storage, zstd chunks) with rosbags; a context manager.

    ``topics`` ({topic: msgtype}) are registered up front (with their ``TOPIC_QOS``);
    ``write_raw`` registers others on first use.  Thread-safe.  Leaving the ``with`` block
    closes the bag even on an exception or Ctrl-C, so an interrupted job leaves a complete bag.
    ``flush_s`` (seconds, None = only by size) bounds what a crash can lose.
    """

    def __init__(self, path, topics=TOPIC_TYPES, compress=True, chunk_bytes=CHUNK_BYTES,
                 flush_s=None):
        self.path = Path(path)
        if self.path.exists():
            raise BagError(f'{self.path} exists already; bags are never overwritten')
        self.chunk_bytes = chunk_bytes
        self.flush_s = flush_s
        self._lock = threading.Lock()
        self._last_flush = time.monotonic()
        self._conns = {}
        self._writer = Writer(self.path, version=BAG_VERSION, storage_plugin=StoragePlugin.MCAP)
        if compress:
            self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        self._writer.open()
        self._storage = self._writer.storage
        if not (hasattr(self._storage, 'close_chunk') and hasattr(self._storage, 'chunk')):
            raise BagError('this rosbags version has no MCAP chunk control; pin rosbags 0.11')
        self.count = 0
        for topic, msgtype in topics.items():
            spec = TOPIC_QOS.get(topic)
            self.add_topic(topic, msgtype, qos=[qos_profile(*spec)] if spec else ())

    def add_topic(self, topic, msgtype, msgdef=None, rihs01=None, qos=()):
        """Register ``topic`` with ``msgtype`` (a Jazzy type, or one given by its definition).

        ``qos``: the publishers' offered QoS (rosbags ``Qos`` profiles), stored as rosbag2 does
        (``offered_qos_profiles``) so that a player can offer them again.
        """
        with self._lock:
            return self._add(topic, msgtype, msgdef, rihs01, qos)

    def _add(self, topic, msgtype, msgdef=None, rihs01=None, qos=()):
        conn = self._conns.get(topic)
        if conn is None:
            if msgdef is None and msgtype not in typestore().types:
                raise BagError(f'message type {msgtype} of {topic} is not in the Jazzy typestore')
            if msgdef is not None and rihs01 is None:
                rihs01 = 'RIHS01_' + '0' * 64
            conn = self._writer.add_connection(topic, msgtype, typestore=typestore(),
                                               msgdef=msgdef, rihs01=rihs01,
                                               offered_qos_profiles=list(qos or ()))
            self._conns[topic] = conn
        elif conn.msgtype != msgtype:
            raise BagError(f'{topic} was registered as {conn.msgtype}, not {msgtype}')
        return conn

    def write(self, topic, t_ns, msg):
        """Write a rosbags message object on ``topic`` at time ``t_ns``."""
        self.write_raw(topic, t_ns, serialize(msg), msg.__msgtype__)

    def write_raw(self, topic, t_ns, data, msgtype=None):
        """Write already-serialised CDR bytes; ``msgtype`` is needed for a new topic."""
        with self._lock:
            conn = self._conns.get(topic)
            if conn is None or (msgtype and conn.msgtype != msgtype):
                if msgtype is None:
                    raise BagError(f'topic {topic} is not registered; give its msgtype')
                conn = self._add(topic, msgtype)
            self._writer.write(conn, int(t_ns), bytes(data))
            self.count += 1
            if self._storage.chunk.bio.tell() >= self.chunk_bytes or (
                    self.flush_s is not None
                    and time.monotonic() - self._last_flush >= self.flush_s):
                self._flush()

    def flush(self):
        """Close the current chunk and hand it to the OS, so that it survives a crash."""
        with self._lock:
            if self._writer.storage is not None:
                self._flush()

    def _flush(self):
        if self._storage.chunk.bio.tell():
            self._storage.close_chunk()
        self._storage.bio.flush()
        self._last_flush = time.monotonic()

    def close(self):
        """Finish the MCAP file (summary, footer) and write ``metadata.yaml``; idempotent."""
        with self._lock:
            if self._writer.storage is not None:
                self._writer.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


@dataclass(frozen=True)
class BagMessage:
    """One recorded message: topic, type, bag time (ns) and CDR bytes."""

    topic: str
    msgtype: str
    t_ns: int
    data: bytes


def storage_files(path):
    """Return ``(storage, [files])`` of a bag directory or a single ``.mcap`` / ``.db3`` file."""
    path = Path(path)
    if not path.exists():
        raise BagError(f'no bag at {path}')
    if path.is_file():
        if path.suffix not in ('.mcap', '.db3'):
            raise BagError(f'{path} is not a bag: expected a directory, .mcap or .db3 file')
        return ('mcap' if path.suffix == '.mcap' else 'sqlite3'), [path]
    meta = _read_metadata(path)
    if meta is not None:
        storage = meta.get('storage_identifier', 'mcap')
        files = [path / f for f in meta.get('relative_file_paths', [])]
        if all(f.exists() for f in files) and files:
            return storage, files
    for storage, ext in (('mcap', '.mcap'), ('sqlite3', '.db3')):
        files = sorted(path.glob('*' + ext))
        if files:
            return storage, files
    raise BagError(f'{path} holds no .mcap or .db3 file')


def _read_metadata(path):
    meta = Path(path) / METADATA
    if not meta.exists():
        return None
    try:
        return yaml.safe_load(meta.read_text())['rosbag2_bagfile_information']
    except (yaml.YAMLError, KeyError, TypeError) as e:
        raise BagError(f'{meta} is not rosbag2 metadata: {e}') from None


def read_raw(path, topics=None, report=None):
    """Yield every intact ``BagMessage`` of a bag in file order, optionally only ``topics``.

    MCAP files are read record by record (``mcap_salvage``): a bag without ``metadata.yaml``,
    cut off by a crash or damaged in the middle yields every message of its intact chunks.
    ``report`` (a dict, if given) gets ``complete`` (False for a cut-off, unfinished or damaged
    file), ``damaged``, ``problems`` (one line per skipped part), ``lost_ranges`` (bag-time
    ranges whose messages may be missing), ``messages_lost``, ``chunks_read``, ``chunks_bad``,
    ``cut_off``, ``error`` (one line) and ``channels`` ({topic: mcap_salvage.Channel}).  A file
    that is not MCAP at all raises BagError.  sqlite3 bags are read with rosbags.
    """
    storage, files = storage_files(path)
    wanted = None if topics is None else set(topics)
    report = {} if report is None else report
    report.update(complete=True, damaged=False, problems=[], lost_ranges=[], messages_lost=0,
                  chunks_read=0, chunks_bad=0, cut_off=False, error=None, channels={})
    if storage == 'sqlite3':
        yield from _read_sqlite(path, wanted)
        return
    if storage != 'mcap':
        raise BagError(f'{path}: unsupported storage "{storage}" (mcap or sqlite3)')
    for fname in files:
        salvage = Salvage(fname)
        try:
            for ch, t, data in salvage.messages():
                report['channels'].setdefault(ch.topic, ch)
                if wanted is None or ch.topic in wanted:
                    if ch.encoding != 'cdr':
                        raise BagError(f'{fname}: {ch.topic} is {ch.encoding}-encoded, '
                                       'expected cdr')
                    yield BagMessage(ch.topic, ch.msgtype, t, data)
        except FileNotFoundError:
            raise BagError(f'{fname} vanished while reading') from None
        dmg = salvage.damage
        if dmg.not_mcap:
            if not fname.stat().st_size:
                raise BagError(f'{fname} is empty (0 bytes): not an MCAP file yet')
            raise BagError(f'{fname} is not an MCAP file (no MCAP magic and no MCAP record '
                           'in it)')
        report['complete'] &= dmg.complete
        report['cut_off'] |= dmg.cut_off
        report['damaged'] |= dmg.damaged
        report['problems'] += [f'{fname.name}: {p}' for p in dmg.problems]
        report['lost_ranges'] += dmg.lost_ranges
        for key in ('messages_lost', 'chunks_read', 'chunks_bad'):
            report[key] += getattr(dmg, key)
        if dmg.damaged:
            report['error'] = f'{fname.name}: {dmg.summary()}'
        elif not dmg.complete and report['error'] is None:
            report['error'] = f'{fname.name}: cut off, no MCAP footer (the writer did not finish)'


def _read_sqlite(path, wanted):
    with Reader(path) as reader:
        conns = [c for c in reader.connections if wanted is None or c.topic in wanted]
        for conn, t, data in reader.messages(connections=conns):
            yield BagMessage(conn.topic, conn.msgtype, t, bytes(data))


def read_messages(path, topics=None, report=None):
    """Yield ``(topic, t_ns, message)`` with messages deserialised by the Jazzy typestore."""
    for m in read_raw(path, topics, report):
        yield m.topic, m.t_ns, deserialize(m.data, m.msgtype)


def bag_summary(path):
    """Return topics ({topic: {type, count}}), start/end times (ns), completeness and damage.

    ``complete``: the MCAP file is whole and ``metadata.yaml`` is there; ``error`` says what is
    missing or damaged (None when complete); ``report`` is ``read_raw``'s report.
    """
    report = {}
    topics, t0, t1 = {}, None, None
    for m in read_raw(path, report=report):
        entry = topics.setdefault(m.topic, {'type': m.msgtype, 'count': 0})
        entry['count'] += 1
        t0 = m.t_ns if t0 is None else min(t0, m.t_ns)
        t1 = m.t_ns if t1 is None else max(t1, m.t_ns)
    path = Path(path)
    has_meta = path.is_dir() and (path / METADATA).exists()
    error = report['error']
    if error is None and not has_meta and path.is_dir():
        error = f'no {METADATA} (the recorder did not finish; fep repair writes a complete bag)'
    return {'topics': topics, 'start_ns': t0, 'end_ns': t1,
            'complete': report['complete'] and (has_meta or path.is_file()),
            'metadata': has_meta, 'error': error, 'report': report}


def offered_qos(path):
    """Return {topic: [rosbags Qos]} offered when the bag was recorded (rosbag2's metadata).

    From ``metadata.yaml`` (``offered_qos_profiles``) when it is there, else from the MCAP
    channels' metadata; topics recorded without QoS get ``[]``.
    """
    path = Path(path)
    found = {}
    meta = _read_metadata(path) if path.is_dir() else None
    for t in (meta or {}).get('topics_with_message_count', []):
        info = t.get('topic_metadata', {})
        found[info.get('name')] = info.get('offered_qos_profiles', '')
    if not found:
        report = {}
        for _ in read_raw(path, topics=(), report=report):
            pass
        found = {t: ch.metadata.get('offered_qos_profiles', '')
                 for t, ch in report['channels'].items()}
    out = {}
    for topic, text in found.items():
        try:
            out[topic] = parse_qos(text)
        except (ReaderError, KeyError, TypeError, ValueError):
            raise BagError(f'{path}: the offered QoS of {topic} cannot be read') from None
    return out


def repair_name(path):
    """Return the default output of ``repair``: ``NAME_repaired`` beside the bag."""
    path = Path(path)
    return path.with_name((path.stem if path.is_file() else path.name) + '_repaired')


def repair(path, out=None):
    """Write every intact message of a bag cut off by a crash or damaged into a new, complete bag.

    The original is never changed: the new bag (MCAP summary, ``metadata.yaml``, the topics'
    offered QoS) goes to ``out`` (default ``NAME_repaired`` beside it), built in a temporary
    folder and renamed into place.  Return ``read_raw``'s report of the original with
    ``out`` and ``messages`` (messages written) added.  Raises BagError if ``out`` exists or
    nothing could be recovered.
    """
    path = Path(path)
    out = Path(out) if out is not None else repair_name(path)
    storage, _ = storage_files(path)
    if storage != 'mcap':
        raise BagError(f'{path}: only mcap bags can be repaired')
    if out.exists():
        raise BagError(f'{out} exists already; give another output (--out)')
    qos = offered_qos(path) if path.is_dir() and (path / METADATA).exists() else {}
    tmp = out.with_name(out.name + '.partial')
    if tmp.exists():
        shutil.rmtree(tmp)
    report, n = {}, 0
    try:
        with BagWriter(tmp, topics={}) as w:
            for m in read_raw(path, report=report):
                if m.topic not in w._conns:
                    ch = report['channels'][m.topic]
                    msgdef = None if m.msgtype in typestore().types else ch.msgdef
                    profiles = qos.get(m.topic) or _channel_qos(ch)
                    w.add_topic(m.topic, m.msgtype, msgdef=msgdef, qos=profiles)
                w.write_raw(m.topic, m.t_ns, m.data)
                n += 1
        if n == 0:
            raise BagError(f'{path}: no message could be recovered'
                           + (f' ({report["error"]})' if report.get('error') else ''))
        # rosbags names the file after the directory: name it after the new bag.
        (tmp / f'{tmp.name}.mcap').rename(tmp / f'{out.name}.mcap')
        meta = (tmp / METADATA).read_text().replace(f'{tmp.name}.mcap', f'{out.name}.mcap')
        (tmp / METADATA).write_text(meta)
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    report.update(out=str(out), messages=n)
    return report


def _channel_qos(channel):
    try:
        return parse_qos(channel.metadata.get('offered_qos_profiles', ''))
    except (ReaderError, KeyError, TypeError, ValueError):
        return []


@dataclass
class Episode:
    """One episode of a bag: the start and end markers and their times (ns, ``pair_episodes``)."""

    start: dict
    end: dict
    t_start: int
    t_end: int

    @property
    def sentence(self):
        """The sentence of the episode as given in its start marker."""
        return self.start.get('sentence', (self.end or {}).get('sentence'))

    @property
    def success(self):
        """The end marker's verdict (False if the episode never ended)."""
        return bool(self.end.get('success', False)) if self.end else False

    @property
    def complete(self):
        """Whether the episode has an end marker."""
        return self.end is not None


def header_stamp_ns(data):
    """Return the ``header.stamp`` (ns) of a CDR message that starts with a ``std_msgs/Header``.

    Read from the bytes (4-byte encapsulation, then int32 sec and uint32 nanosec), so that image
    stamps cost nothing to index.  0 for a message too short to hold one.
    """
    if len(data) < 12:
        return 0
    sec, nanosec = struct.unpack_from('<iI' if data[1] == 1 else '>iI', data, 4)
    return sec * 1_000_000_000 + nanosec


def stamped(markers):
    """Whether a bag's episodes are timed by stamps: every ``(t_ns, marker)`` has ``stamp_ns``.

    Markers of the live nodes carry ``stamp_ns`` (``core.episode``), the time of the start or
    end on the clock of the publishers' header stamps.  Then the loader and ``fep inspect`` take a
    frame's time from its header stamp, not from when the recorder heard it, so that a
    simulator running late on a loaded machine, or a replay, still puts every frame in its
    episode.  Other bags (offline ones, whose bag times are the stamps, and those of other
    tools) use the bag's receive times.
    """
    return bool(markers) and all('stamp_ns' in m for _, m in markers)


def frame_times(log_ns, stamp_ns, use_stamps):
    """Return the episode clock of messages (int64 ns).

    Header stamps (where non-zero) if ``use_stamps``, else the bag's receive times; both
    arguments are sequences of int ns.
    """
    log_ns = np.asarray(log_ns, dtype=np.int64)
    if not use_stamps:
        return log_ns
    stamp_ns = np.asarray(stamp_ns, dtype=np.int64)
    return np.where(stamp_ns > 0, stamp_ns, log_ns)


def pair_episodes(markers):
    """Pair ``(t_ns, marker)`` items into ``Episode``s: each start with the next end.

    A start followed by another start, or by nothing (the bag was cut off), is an incomplete
    episode (``end`` None, ``t_end`` the last time seen); an end without a start is ignored.
    In a ``stamped`` bag the markers' ``stamp_ns`` are the times, else the given ``t_ns``.
    """
    if stamped(markers):
        markers = [(int(m['stamp_ns']), m) for _, m in markers]
    episodes, open_ep = [], None
    for t, m in sorted(markers, key=lambda x: x[0]):
        if m['phase'] == 'start':
            if open_ep is not None:
                episodes.append(open_ep)
            open_ep = Episode(m, None, t, t)
        elif open_ep is not None:
            open_ep.end, open_ep.t_end = m, t
            episodes.append(open_ep)
            open_ep = None
    if open_ep is not None:
        episodes.append(open_ep)
    return episodes
