"""Read every intact record of an MCAP file, however damaged: the one MCAP reader of the project.

The file is walked record by record from the start.  A chunk whose data does not decompress or
whose records do not add up is skipped whole (its message index, when it survives, says how many
messages it held); where the record framing itself is broken (a length overwritten, say), the
reader searches forward for the next chunk that parses and goes on from there.  Schemas and
channels come from the chunks and, when the footer survives, from the summary, so messages of a
chunk whose channel records were lost are still read.  Every skipped part is described in the
``Damage`` report, with byte offsets and, where known, the messages lost and their time range.
"""

import mmap
import struct
import zlib
from dataclasses import dataclass, field

import zstandard

MAGIC = b'\x89MCAP0\r\n'
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 1, 2, 3, 4, 5, 6
OP_MESSAGE_INDEX, OP_CHUNK_INDEX, OP_DATA_END = 7, 8, 0x0F
KNOWN_OPS = set(range(1, 0x10))
# The footer record: opcode, length 20, summary start, summary offset start, crc.
FOOTER_BYTES = 1 + 8 + 20
# A chunk's fixed fields before its compression string: start, end, uncompressed size, crc.
_CHUNK_HEAD = struct.Struct('<QQQI')
_U16, _U32, _U64 = struct.Struct('<H'), struct.Struct('<I'), struct.Struct('<Q')


class _Bad(Exception):
    """A record whose fields do not fit its length."""


class Fields:
    """Little-endian field reader over ``buf[pos:end]``; raises ``_Bad`` past the end."""

    def __init__(self, buf, pos, end):
        self.buf, self.pos, self.end = buf, pos, end

    def take(self, n):
        if n < 0 or self.pos + n > self.end:
            raise _Bad('field runs past the record')
        out = self.buf[self.pos:self.pos + n]
        self.pos += n
        return out

    def u16(self):
        return _U16.unpack(self.take(2))[0]

    def u32(self):
        return _U32.unpack(self.take(4))[0]

    def u64(self):
        return _U64.unpack(self.take(8))[0]

    def string(self):
        try:
            return bytes(self.take(self.u32())).decode()
        except UnicodeDecodeError:
            raise _Bad('a string is not UTF-8') from None

    def strmap(self):
        size = self.u32()
        sub = Fields(self.buf, self.pos, self.pos + size)
        self.take(size)
        out = {}
        while sub.pos < sub.end:
            key = sub.string()
            out[key] = sub.string()
        return out


@dataclass
class Channel:
    """An MCAP channel: topic, schema (message type) name, encoding and metadata."""

    topic: str
    msgtype: str
    encoding: str
    metadata: dict
    msgdef: str = ''


@dataclass
class Damage:
    """What a salvage found: complete or not, and every part it had to skip.

    ``problems``: one line each (where in the file, what, messages lost if known);
    ``lost_ranges``: (t0, t1) bag-time ranges (ns) whose messages may be missing;
    ``chunks_read``/``chunks_bad``; ``chunks_indexed``: chunks in the summary (None without one);
    ``messages_lost``: messages counted in the message indexes of skipped chunks (a lower
    bound); ``not_mcap``: no MCAP magic and no record found.
    """

    complete: bool = True
    cut_off: bool = False
    problems: list = field(default_factory=list)
    lost_ranges: list = field(default_factory=list)
    chunks_read: int = 0
    chunks_bad: int = 0
    chunks_indexed: int = None
    messages_lost: int = 0
    orphans: int = 0
    not_mcap: bool = False

    @property
    def damaged(self):
        """Whether any part of the file was skipped or is missing (not just a missing summary)."""
        return bool(self.problems)

    def add(self, text, t0=None, t1=None):
        self.complete = False
        self.problems.append(text)
        if t0 is not None and t1 is not None:
            self.lost_ranges.append((int(t0), int(t1)))

    def summary(self):
        """One line: what was skipped, with counts, or '' when nothing was."""
        if not self.problems:
            return ''
        parts = []
        if self.chunks_bad:
            of = f' of {self.chunks_indexed}' if self.chunks_indexed else ''
            parts.append(f'{self.chunks_bad}{of} chunks unreadable')
        if self.messages_lost:
            parts.append(f'at least {self.messages_lost} messages lost')
        if self.orphans:
            parts.append(f'{self.orphans} messages on unknown channels skipped')
        other = len(self.problems) - self.chunks_bad - bool(self.orphans)
        if other > 0:
            parts.append(f'{other} other damaged part{"s" if other > 1 else ""}')
        return '; '.join(parts) + ': ' + '; '.join(self.problems[:5]) + (
            f'; ... ({len(self.problems) - 5} more)' if len(self.problems) > 5 else '')


def _record_at(buf, pos, n):
    """Return (opcode, content start, content end) of a well-framed record at ``pos``, or None."""
    if pos + 9 > n:
        return None
    op = buf[pos]
    length = _U64.unpack(buf[pos + 1:pos + 9])[0]
    if op not in KNOWN_OPS or pos + 9 + length > n:
        return None
    return op, pos + 9, pos + 9 + length


def _chunk_fields(buf, start, end):
    """Parse a chunk record's fields: (t0, t1, size, crc, compression, data) or raise _Bad."""
    f = Fields(buf, start, end)
    t0, t1, size, crc = _CHUNK_HEAD.unpack(f.take(_CHUNK_HEAD.size))
    compression = f.string()
    data = f.take(f.u64())
    if f.pos != end:
        raise _Bad('chunk fields do not fill the record')
    if compression not in ('', 'zstd', 'lz4') or t0 > t1 and t0 != 2**63 - 1:
        raise _Bad('not a chunk header')
    return t0, t1, size, crc, compression, data


def _decompress(compression, data, size, crc):
    if compression == 'zstd':
        try:
            out = zstandard.ZstdDecompressor().decompress(bytes(data), max_output_size=size)
        except zstandard.ZstdError as e:
            raise _Bad(f'zstd: {e}') from None
    elif compression == 'lz4':
        try:
            import lz4.frame   # only for lz4-compressed bags (this project writes zstd)
        except ImportError:
            raise _Bad('lz4-compressed (install lz4 to read it)') from None
        try:
            out = lz4.frame.decompress(bytes(data))
        except RuntimeError as e:
            raise _Bad(f'lz4: {e}') from None
    else:
        out = bytes(data)
    if len(out) != size:
        raise _Bad(f'{len(out)} bytes after decompression, the header says {size}')
    if crc and zlib.crc32(out) != crc:
        raise _Bad('CRC mismatch')
    return out


def _resync(buf, pos, n):
    """Return the offset of the next well-formed chunk record after ``pos``, or None."""
    p = pos
    while True:
        p = buf.find(b'\x06', p + 1)
        if p < 0:
            return None
        rec = _record_at(buf, p, n)
        if rec is None:
            continue
        try:
            _chunk_fields(buf, rec[1], rec[2])
        except (_Bad, struct.error):
            continue
        return p


class Salvage:
    """Walk one MCAP file and read what is intact.

    ``messages()`` yields ``(channel, log_time, data)`` of every intact message in file order
    and fills ``damage``.
    """

    def __init__(self, path):
        self.path = path
        self.damage = Damage()
        self.schemas = {}
        self.channels = {}

    def _schema(self, f):
        sid, name = f.u16(), f.string()
        f.string()
        data = bytes(f.take(f.u32()))
        try:
            self.schemas[sid] = (name, data.decode())
        except UnicodeDecodeError:
            raise _Bad('a schema is not UTF-8 text') from None

    def _channel(self, f):
        cid, sid, topic, enc = f.u16(), f.u16(), f.string(), f.string()
        meta = f.strmap()
        name, msgdef = self.schemas.get(sid, ('', ''))
        self.channels[cid] = Channel(topic, name, enc, meta, msgdef)

    def _summary(self, buf, n):
        """Read schemas, channels and the chunk count from the summary, if the footer survives."""
        if n < 8 + FOOTER_BYTES + 8 or buf[n - 8:n] != MAGIC:
            return False
        foot = n - 8 - FOOTER_BYTES
        rec = _record_at(buf, foot, n - 8)
        if rec is None or rec[0] != OP_FOOTER:
            return False
        start = _U64.unpack(buf[rec[1]:rec[1] + 8])[0]
        if not start:
            return True
        pos, chunks = start, 0
        while pos < foot:
            rec = _record_at(buf, pos, foot)
            if rec is None:
                return False
            op, a, b = rec
            try:
                if op == OP_SCHEMA:
                    self._schema(Fields(buf, a, b))
                elif op == OP_CHANNEL:
                    self._channel(Fields(buf, a, b))
                elif op == OP_CHUNK_INDEX:
                    chunks += 1
            except (_Bad, struct.error):
                return False
            pos = b
        self.damage.chunks_indexed = chunks
        return True

    def messages(self):
        """Yield ``(Channel, log_time_ns, data bytes)``; see the class docstring."""
        with open(self.path, 'rb') as fh:
            try:
                buf = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
            except ValueError:      # an empty file cannot be mapped
                buf = b''
            try:
                yield from self._walk(buf, len(buf))
            finally:
                if buf:
                    buf.close()

    def _walk(self, buf, n):
        dmg = self.damage
        has_magic = n >= 8 and bytes(buf[:8]) == MAGIC
        self._summary(buf, n)
        pos = 8
        if not has_magic:
            rec = _record_at(buf, 8, n)
            if rec is None or rec[0] != OP_HEADER:
                pos = _resync(buf, 0, n)
                if pos is None:
                    dmg.complete, dmg.not_mcap = False, True
                    return
            dmg.add('bytes 0-8: the MCAP magic is damaged; the records were read anyway')
        last_t = None       # log time of the last message read
        gap = None          # log time before an unreadable stretch, until the next message
        bad, lost = None, 0  # the last unreadable chunk's problem index, its messages lost
        end_ok = False
        while pos < n:
            rec = _record_at(buf, pos, n)
            if rec is None:
                nxt = _resync(buf, pos, n)
                if nxt is None:
                    self._tail(buf, pos, n, last_t)
                    break
                dmg.add(f'bytes {pos}-{nxt}: unreadable, skipped to the next chunk')
                gap = (last_t or 0) if gap is None else gap
                pos = nxt
                continue
            op, a, b = rec
            if bad is not None and op != OP_MESSAGE_INDEX:
                self._lost(bad, lost)
                bad, lost = None, 0
            items = ()
            try:
                if op == OP_CHUNK:
                    t0, t1, size, crc, comp, data = _chunk_fields(buf, a, b)
                    try:
                        items = self._inner(_decompress(comp, data, size, crc))
                        dmg.chunks_read += 1
                    except (_Bad, struct.error) as e:
                        dmg.chunks_bad += 1
                        dmg.add(f'bytes {pos}-{b}: a chunk is unreadable ({e})', t0, t1)
                        bad = len(dmg.problems) - 1
                elif op in (OP_SCHEMA, OP_CHANNEL, OP_MESSAGE):
                    items = self._one(op, buf, a, b)
                elif op == OP_MESSAGE_INDEX and bad is not None:
                    f = Fields(buf, a, b)
                    f.u16()
                    lost += f.u32() // 16
                elif op == OP_FOOTER:
                    end_ok = b + 8 == n and bytes(buf[b:n]) == MAGIC
            except (_Bad, struct.error) as e:
                dmg.add(f'bytes {pos}-{b}: a record (opcode {op}) is unreadable ({e})')
            for item in items:
                if gap is not None:
                    dmg.lost_ranges.append((gap, item[1]))
                    gap = None
                yield item
                last_t = item[1]
            pos = b
            if op == OP_FOOTER:
                if not end_ok:
                    dmg.add(f'bytes {b}-{n}: the end of the file (footer, closing magic) is '
                            'damaged')
                break
        if bad is not None:
            self._lost(bad, lost)
        if gap is not None:
            dmg.lost_ranges.append((gap, 2**63 - 1))
        if not end_ok:
            dmg.complete = False
            dmg.cut_off = dmg.cut_off or not dmg.problems

    def _lost(self, index, lost):
        """Add the message count of the message indexes after an unreadable chunk."""
        if lost:
            self.damage.messages_lost += lost
            self.damage.problems[index] += f', {lost} messages lost'

    def _tail(self, buf, pos, n, last_t):
        """Describe an unreadable end of the file: a record cut off, or damage to the end."""
        dmg = self.damage
        if buf[pos] in KNOWN_OPS and (pos + 9 > n or
                                      pos + 9 + _U64.unpack(buf[pos + 1:pos + 9])[0] > n):
            dmg.cut_off = True
            dmg.add(f'bytes {pos}-{n}: cut off in the middle of a record (the writer did not '
                    'finish)', last_t or 0, 2**63 - 1)
        else:
            dmg.add(f'bytes {pos}-{n}: unreadable to the end of the file', last_t or 0,
                    2**63 - 1)

    def _inner(self, data):
        """Parse a chunk's records; raise _Bad unless they fill it exactly."""
        pos, n, out = 0, len(data), []
        while pos < n:
            rec = _record_at(data, pos, n)
            if rec is None or rec[0] not in (OP_SCHEMA, OP_CHANNEL, OP_MESSAGE):
                raise _Bad(f'a record at byte {pos} of the chunk does not parse')
            out.extend(self._one(rec[0], data, rec[1], rec[2]))
            pos = rec[2]
        return out

    def _one(self, op, buf, a, b):
        f = Fields(buf, a, b)
        if op == OP_SCHEMA:
            self._schema(f)
            return ()
        if op == OP_CHANNEL:
            self._channel(f)
            return ()
        cid = f.u16()
        f.u32()
        t = f.u64()
        f.u64()
        ch = self.channels.get(cid)
        if ch is None:
            self.damage.orphans += 1
            if self.damage.orphans == 1:
                self.damage.add(f'messages on channel {cid}, whose channel record was lost')
            return ()
        return ((ch, t, bytes(buf[f.pos:b])),)
