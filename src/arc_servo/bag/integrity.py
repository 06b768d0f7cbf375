"""Integrity of MCAP files: chunk, data-section and summary CRCs, and the Statistics record against what is read.

The MCAP specification gives every Chunk an ``uncompressed_crc`` (CRC-32 of its records),
the DataEnd record a ``data_section_crc`` (CRC-32 of every byte of the file before it,
leading magic included) and the Footer a ``summary_crc``; 0 means "not recorded".
:class:`~arc_servo.bag.writer.CrcMcapWriter` writes all three; bags written before it
(and rosbags' own writer) have none, and their CRCs are reported ``unchecked``, not ``ok``.

:func:`check_file` reads a file once, record by record:

* each Chunk is checked against its CRC and its records are walked; an intact chunk's
  messages are counted per channel (what a reader gets), a damaged one is listed with what
  it held, from the message index records that follow it and from the chunk index;
* the data-section CRC is recomputed and compared with DataEnd's;
* the counts read are compared with the Statistics record of the summary, in total and
  per channel.

A record whose header is garbage breaks the chain of record lengths; the check then goes
on at the next chunk the summary's chunk index knows. Any mismatch makes the file
damaged; :attr:`FileCheck.problems` says what is lost (which chunks, messages per topic,
log-time ranges). :func:`~arc_servo.bag.read_bag` refuses a damaged file
(:class:`~arc_servo.errors.BagDamagedError`), ``arc-servo bag info`` reports it, and
:func:`~arc_servo.bag.repair.repair_bag` keeps every intact chunk and drops the others.
"""

from __future__ import annotations

import io
import struct
import zlib
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO

import yaml

from ..errors import BagDamagedError, BagError

if TYPE_CHECKING:
    from collections.abc import Iterable, Iterator, Sequence

    from mcap.records import McapRecord

__all__ = [
    'CRC_MISMATCH', 'CRC_MISSING', 'CRC_OK', 'CRC_UNCHECKED', 'CRC_UNREADABLE', 'MAGIC', 'REPAIR_HINT', 'ChunkCheck',
    'FileCheck', 'bag_files', 'check_file', 'damage_line', 'metadata_problem', 'rosbag2_metadata', 'stream_records',
]

MAGIC = b'\x89MCAP0\r\n'
"""MCAP magic bytes (start and end of a file)."""

CRC_OK = 'ok'
"""The stored CRC matches the bytes."""
CRC_UNCHECKED = 'unchecked'
"""No CRC was recorded (stored 0, as the MCAP specification allows): nothing to check against."""
CRC_MISMATCH = 'mismatch'
"""The stored CRC does not match: the bytes changed after they were written."""
CRC_UNREADABLE = 'unreadable'
"""A chunk whose header or records do not parse (no CRC recorded to tell more)."""
CRC_MISSING = 'missing'
"""No record to hold the CRC: no DataEnd (or no summary) in a file the writer did not close."""

REPAIR_HINT = 'repair it with `arc-servo bag repair {path}`'
"""What to do about a damaged bag (``{path}``: the bag folder)."""

OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE = 0x01, 0x02, 0x03, 0x04, 0x05
OP_CHUNK, OP_MESSAGE_INDEX, OP_METADATA, OP_DATA_END = 0x06, 0x07, 0x0C, 0x0F
HEAD = struct.Struct('<BQ')
"""Record header: opcode, content length."""
CHUNK_HEAD = struct.Struct('<QQQI')
"""Start of a Chunk: message_start_time, message_end_time, uncompressed_size, uncompressed_crc."""
FOOTER = struct.Struct('<BQQQI')
"""Footer record with its header: opcode, length 20, summary_start, summary_offset_start, summary_crc."""
DATA_END = struct.Struct('<BQI')
"""DataEnd record with its header: opcode, length 4, data_section_crc."""
U16 = struct.Struct('<H')
U32 = struct.Struct('<I')
U64 = struct.Struct('<Q')
_MI_HEAD = struct.Struct('<HI')
_MESSAGE_AT = struct.Struct('<HIQ')     # channel_id, sequence, log_time


@dataclass(frozen=True)
class ChunkCheck:
    """One Chunk record of an MCAP file.

    Attributes:
        index: Number of the chunk in the file (0-based, file order).
        offset: File offset of the record.
        length: Bytes of the record, opcode and length included.
        crc: :data:`CRC_OK`, :data:`CRC_UNCHECKED`, :data:`CRC_MISMATCH` or :data:`CRC_UNREADABLE`.
        start_ns: First log time of its messages (chunk index if the file has one, else the chunk header).
        end_ns: Last log time of its messages.
        messages: Channel id -> messages: read from the chunk if intact, else as its message
            index records list them (empty if those are damaged too).
    """

    index: int
    offset: int
    length: int
    crc: str
    start_ns: int
    end_ns: int
    messages: dict[int, int] = field(default_factory=dict)

    @property
    def intact(self) -> bool:
        """Whether the chunk's messages can be used (CRC ok, or none recorded and its records parse)."""
        return self.crc in (CRC_OK, CRC_UNCHECKED)


@dataclass(frozen=True)
class FileCheck:
    """What :func:`check_file` found in one MCAP file.

    Attributes:
        file: The file.
        size: Its size in bytes.
        complete: Footer and closing magic found, with a readable summary (or none at all).
        chunks: Every chunk found, in file order.
        data_crc: The data-section CRC: ``ok``, ``unchecked``, ``mismatch``, or ``missing``
            (no DataEnd record: the writer did not close the file).
        summary_crc: The Footer's summary CRC: ``ok``, ``unchecked``, ``mismatch``, or ``missing``.
        statistics: Channel id -> message count of the Statistics record, None without one.
        channels: Channel id -> topic (summary, else the channel records of the data section).
        read: Channel id -> messages of the intact chunks.
        problems: Why the file is damaged, one line each; empty if it is not.
        records: (opcode, offset, length) of every usable top-level record of the data
            section, in order: intact chunks, schema, channel and metadata records.
        summary: (start, end) of the summary section in the file, None without one.
        partial: (offset, opcode) of a record cut off by the end of the file, if any.
        lost_bytes: Bytes of the file that no usable record covers.
    """

    file: Path
    size: int
    complete: bool
    chunks: tuple[ChunkCheck, ...]
    data_crc: str
    summary_crc: str
    statistics: dict[int, int] | None
    channels: dict[int, str]
    read: dict[int, int]
    problems: tuple[str, ...]
    records: tuple[tuple[int, int, int], ...] = ()
    summary: tuple[int, int] | None = None
    partial: tuple[int, int] | None = None
    lost_bytes: int = 0

    @property
    def damaged(self) -> bool:
        """Whether anything is wrong: a chunk, a CRC, the statistics, an unfinished file."""
        return bool(self.problems)

    @property
    def dropped(self) -> tuple[ChunkCheck, ...]:
        """The chunks whose messages cannot be used."""
        return tuple(x for x in self.chunks if not x.intact)

    def lost(self) -> dict[str, int]:
        """Messages lost per topic: the Statistics record minus what was read, else what the dropped chunks held."""
        out: dict[str, int] = defaultdict(int)
        if self.statistics is not None:
            for cid, n in self.statistics.items():
                if n > self.read.get(cid, 0):
                    out[self.channels.get(cid, f'channel {cid}')] += n - self.read.get(cid, 0)
        else:
            for chunk in self.dropped:
                for cid, n in chunk.messages.items():
                    out[self.channels.get(cid, f'channel {cid}')] += n
        return dict(out)

    @property
    def unchecked(self) -> bool:
        """Whether no CRC at all was recorded (a bag written before the CRCs, or by another writer)."""
        return all(x.crc == CRC_UNCHECKED for x in self.chunks) and self.data_crc in (CRC_UNCHECKED, CRC_MISSING)

    def crc_line(self) -> str:
        """One line on the checks: chunk CRCs, data-section and summary CRCs, statistics."""
        states = [x.crc for x in self.chunks]
        bad = sum(not x.intact for x in self.chunks)
        if not states:
            chunks = 'no chunks'
        elif bad:
            chunks = f'{bad} of {len(states)} chunks damaged'
        elif all(s == CRC_OK for s in states):
            chunks = f'{len(states)} chunk CRCs ok'
        elif all(s == CRC_UNCHECKED for s in states):
            chunks = f'{len(states)} chunks, CRCs unchecked (none recorded)'
        else:
            chunks = f'{states.count(CRC_OK)} chunk CRCs ok, {states.count(CRC_UNCHECKED)} unchecked (none recorded)'
        if self.partial is not None:
            chunks += f', a record cut off at byte {self.partial[0]}'
        stats = ('no statistics record' if self.statistics is None
                 else 'statistics match' if _nonzero(self.statistics) == _nonzero(self.read) else 'statistics DIFFER')
        return (f'{self.file.name}: {chunks}; data section CRC {self.data_crc}; summary CRC {self.summary_crc}; '
                f'{stats} ({sum(self.read.values())} messages read)')


def damage_line(path: Path | str, checks: Iterable[FileCheck], extra: Sequence[str] = ()) -> str:
    """A one-line description of a damaged bag, with what is lost and the repair hint.

    Args:
        path: Bag folder (or file).
        checks: The checks of its MCAP files.
        extra: Further problems (e.g. of ``metadata.yaml``), put first.

    Returns:
        ``'PATH is DAMAGED: …; N messages lost (topic n, …); repair it with …'``.
    """
    checks = list(checks)
    lost: dict[str, int] = defaultdict(int)
    for check in checks:
        for topic, n in check.lost().items():
            lost[topic] += n
    problems = [*extra, *(p for c in checks for p in c.problems)]
    text = f'{path} is DAMAGED: {"; ".join(problems)}'
    if lost:
        text += f'; {sum(lost.values())} messages lost ({", ".join(f"{k} {v}" for k, v in sorted(lost.items()))})'
    return f'{text}; {REPAIR_HINT.format(path=path)}'


def _nonzero(counts: dict[int, int]) -> dict[int, int]:
    return {k: v for k, v in counts.items() if v}


# --------------------------------------------------------------------------
# metadata.yaml


def metadata_problem(path: Path) -> tuple[dict[str, Any] | None, str]:
    """The ``rosbag2_bagfile_information`` mapping of a bag folder's ``metadata.yaml``, or why there is none.

    Args:
        path: Bag folder.

    Returns:
        (mapping, ``''``), or (None, what is wrong: the file cannot be read, is no YAML,
        holds no such mapping (e.g. a string), or its ``custom_data``,
        ``relative_file_paths`` or ``topics_with_message_count`` have the wrong type).
    """
    meta = path / 'metadata.yaml'
    try:
        doc = yaml.safe_load(meta.read_text())
    except OSError as exc:
        return None, f'metadata.yaml cannot be read ({exc.strerror})'
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        return None, f'metadata.yaml is no valid YAML ({" ".join(str(getattr(exc, "problem", None) or exc).split())})'
    info = doc.get('rosbag2_bagfile_information') if isinstance(doc, dict) else None
    if not isinstance(info, dict):
        what = type(doc).__name__ if not isinstance(doc, dict) else 'mapping without it'
        return None, f'metadata.yaml is no rosbag2 metadata (a {what}, not the mapping rosbag2_bagfile_information)'
    for key, kind in (('custom_data', dict), ('relative_file_paths', list), ('topics_with_message_count', list)):
        if info.get(key) is not None and not isinstance(info[key], kind):
            return None, f'metadata.yaml: {key} is a {type(info[key]).__name__}, not a {kind.__name__}'
    return info, ''


def rosbag2_metadata(path: Path) -> dict[str, Any]:
    """The ``rosbag2_bagfile_information`` mapping of a bag folder's ``metadata.yaml``.

    Args:
        path: Bag folder.

    Returns:
        The mapping.

    Raises:
        BagDamagedError: It cannot be had (:func:`metadata_problem`); the message names the
            file and the repair.
    """
    info, problem = metadata_problem(path)
    if info is None:
        raise BagDamagedError(damage_line(path, [], [problem]))
    return info


def bag_files(path: Path, info: dict[str, Any]) -> list[Path]:
    """The MCAP files ``metadata.yaml`` lists (what rosbags reads).

    Args:
        path: Bag folder.
        info: Its :func:`rosbag2_metadata`.

    Returns:
        The listed ``.mcap`` files.

    Raises:
        BagDamagedError: A listed file is missing.
    """
    files = [path / str(x) for x in info.get('relative_file_paths') or ()]
    missing = [x.name for x in files if not x.is_file()]
    if missing:
        raise BagDamagedError(damage_line(path, [], [f'metadata.yaml lists missing file(s) {", ".join(missing)}']))
    return [x for x in files if x.suffix == '.mcap']


# --------------------------------------------------------------------------
# the summary section


@dataclass
class _Summary:
    start: int                    # summary_start (0: the file has none)
    footer: int                   # offset of the footer record
    crc: str
    statistics: dict[int, int] | None = None
    channels: dict[int, str] = field(default_factory=dict)
    chunk_index: dict[int, tuple[int, int]] = field(default_factory=dict)   # chunk offset -> (start_ns, end_ns)
    problem: str = ''


def stream_records(raw: io.RawIOBase | BinaryIO, *, skip_magic: bool) -> Iterator[McapRecord]:
    """Records of the mcap StreamReader up to the end of ``raw``; its EndOfFile there is expected.

    Args:
        raw: Stream of records (a file, a window of one, or a chunk's records).
        skip_magic: The stream does not start with the MCAP magic.

    Yields:
        The records, chunks broken up into theirs.

    Raises:
        BagError: A record cannot be parsed although it is complete.
    """
    from mcap.exceptions import EndOfFile, McapError  # noqa: PLC0415 - lazy: mcap only to parse records
    from mcap.stream_reader import StreamReader  # noqa: PLC0415 - lazy: mcap only to parse records

    reader = StreamReader(raw, skip_magic=skip_magic)  # type: ignore[arg-type]
    try:
        yield from reader.records
    except EndOfFile:
        return
    except (McapError, ValueError, struct.error, UnicodeDecodeError) as exc:
        msg = f'corrupt record: {exc!r}'
        raise BagError(msg) from exc


def _read_summary(stream: BinaryIO, size: int) -> _Summary | None:
    """The footer and summary of a closed file; None if the end of the file is no footer."""
    from mcap.records import Channel, ChunkIndex, Statistics  # noqa: PLC0415 - lazy: mcap only to parse records

    at = size - len(MAGIC) - FOOTER.size
    if at < len(MAGIC):
        return None
    stream.seek(at)
    tail = stream.read(FOOTER.size + len(MAGIC))
    op, length, start, _, stored = FOOTER.unpack_from(tail)
    if (op, length) != (OP_FOOTER, 20) or tail[FOOTER.size:] != MAGIC:
        return None
    if start == 0:
        return _Summary(0, at, CRC_MISSING)
    if not len(MAGIC) < start <= at:
        return _Summary(0, at, CRC_MISSING, problem=f'footer points to a summary at byte {start}, outside the file')
    stream.seek(start)
    body = stream.read(at + FOOTER.size - 4 - start)
    crc = CRC_UNCHECKED if stored == 0 else CRC_OK if zlib.crc32(body) == stored else CRC_MISMATCH
    out = _Summary(start, at, crc)
    if crc == CRC_MISMATCH:
        out.problem = f'summary CRC mismatch (stored {stored:#010x}, computed {zlib.crc32(body):#010x})'
    try:
        for rec in stream_records(io.BytesIO(body[:at - start]), skip_magic=True):
            if isinstance(rec, Statistics):
                out.statistics = dict(rec.channel_message_counts)
            elif isinstance(rec, Channel):
                out.channels[rec.id] = rec.topic
            elif isinstance(rec, ChunkIndex):
                out.chunk_index[rec.chunk_start_offset] = (rec.message_start_time, rec.message_end_time)
    except BagError as exc:
        out.problem = f'summary unreadable ({exc})'
    return out


# --------------------------------------------------------------------------
# chunks


def _chunk_records(body: bytes) -> tuple[int, int, int, int, str, memoryview] | None:
    """(start, end, uncompressed size, stored CRC, compression, records) of a Chunk's content.

    Returns:
        The fields, None if the content does not parse.
    """
    if len(body) < CHUNK_HEAD.size + 4:
        return None
    start, end, usize, stored = CHUNK_HEAD.unpack_from(body)
    (clen,) = U32.unpack_from(body, CHUNK_HEAD.size)
    at = CHUNK_HEAD.size + 4 + clen
    if at + U64.size > len(body):
        return None
    (rlen,) = U64.unpack_from(body, at)
    if at + U64.size + rlen != len(body):
        return None
    try:
        compression = bytes(body[CHUNK_HEAD.size + 4:at]).decode()
    except UnicodeDecodeError:
        return None
    return start, end, usize, stored, compression, memoryview(body)[at + U64.size:]


def _decompress(data: memoryview, compression: str, usize: int) -> bytes | memoryview | None:
    """A chunk's uncompressed records, None if they cannot be had."""
    if compression == '':
        return data
    try:
        if compression == 'zstd':
            from rosbags.rosbag2.storage_mcap import DECOMPRESSORS  # noqa: PLC0415 - lazy: only compressed bags need it

            return DECOMPRESSORS['zstd'](bytes(data), usize)
        if compression == 'lz4':
            import lz4.frame  # noqa: PLC0415 - lazy: only compressed bags need it

            return lz4.frame.decompress(data)
    except Exception:  # noqa: BLE001 - any failure of a decompressor means: unreadable chunk
        return None
    return None


def _count_messages(raw: bytes | memoryview, counts: dict[int, int], channels: dict[int, str]) -> bool:
    """Walk a chunk's records, count its messages per channel and note its channel records.

    Returns:
        Whether the records fill the chunk exactly (a garbled chunk does not).
    """
    pos, size = 0, len(raw)
    head, message, u16, u32 = HEAD.unpack_from, _MESSAGE_AT.unpack_from, U16.unpack_from, U32.unpack_from
    while pos < size:
        if pos + HEAD.size > size:
            return False
        op, length = head(raw, pos)
        end = pos + HEAD.size + length
        if op == 0 or end > size:
            return False
        if op == OP_MESSAGE:
            if length < _MESSAGE_AT.size + 8:
                return False
            counts[message(raw, pos + HEAD.size)[0]] += 1
        elif op == OP_CHANNEL and length >= 8:
            (cid,) = u16(raw, pos + HEAD.size)
            (tlen,) = u32(raw, pos + HEAD.size + 4)
            at = pos + HEAD.size + 8
            channels.setdefault(cid, bytes(raw[at:at + tlen]).decode(errors='replace'))
        pos = end
    return True


def _check_chunk(index: int, offset: int, body: bytes, times: tuple[int, int] | None,
                 channels: dict[int, str]) -> ChunkCheck:
    parsed = _chunk_records(body)
    length = HEAD.size + len(body)
    if parsed is None:
        start, end = times or (0, 0)
        return ChunkCheck(index, offset, length, CRC_UNREADABLE, start, end)
    start, end, usize, stored, compression, data = parsed
    start, end = times or (start, end)
    raw = _decompress(data, compression, usize)
    if raw is None or len(raw) != usize:
        return ChunkCheck(index, offset, length, CRC_UNREADABLE, start, end)
    if stored and zlib.crc32(raw) != stored:
        return ChunkCheck(index, offset, length, CRC_MISMATCH, start, end)
    counts: dict[int, int] = defaultdict(int)
    found: dict[int, str] = {}
    if not _count_messages(raw, counts, found):
        return ChunkCheck(index, offset, length, CRC_MISMATCH if stored else CRC_UNREADABLE, start, end)
    for cid, topic in found.items():
        channels.setdefault(cid, topic)
    return ChunkCheck(index, offset, length, CRC_OK if stored else CRC_UNCHECKED, start, end, dict(counts))


def _index_counts(body: bytes, chunk: ChunkCheck) -> None:
    """Add what a message index record (after a dropped chunk) lists to the chunk's messages."""
    if len(body) < _MI_HEAD.size:
        return
    cid, rlen = _MI_HEAD.unpack_from(body)
    if _MI_HEAD.size + rlen == len(body) and rlen % 16 == 0:
        chunk.messages[cid] = chunk.messages.get(cid, 0) + rlen // 16


# --------------------------------------------------------------------------
# one file


def _header_problem(head: bytes, length: int, left: int, *, closed: bool) -> str:
    """What is wrong with a top-level record header, ``''`` if nothing.

    Args:
        head: The header bytes read (opcode, u64 length).
        length: Bytes of the whole record according to the header.
        left: Bytes left in the data section (a closed file) or the file.
        closed: The file has a footer.

    Returns:
        The problem, or ``''``.
    """
    if len(head) < HEAD.size:
        return 'truncated record header'
    if head[0] == 0:          # (0x80-0xFF are private records: valid, skipped by their length)
        return f'invalid record (opcode {head[0]:#x})'
    if length > left:
        return (f'a record overruns the data section ({length} bytes)' if closed
                else f'the file ends inside a record ({left} of {length} bytes: truncated)')
    return ''


def _seconds(ns: int, origin: int) -> str:
    return f'{(ns - origin) / 1e9:+.3f}'


def check_file(file: Path | str) -> FileCheck:
    """Check one MCAP file: chunk, data-section and summary CRCs, and statistics against what is read.

    Args:
        file: The MCAP file.

    Returns:
        What was found; :attr:`FileCheck.problems` is empty for an intact, closed file.

    Raises:
        BagError: The file cannot be read or is no MCAP file (bad magic).
    """
    file = Path(file)
    try:
        with file.open('rb') as stream:
            return _check_stream(file, stream)
    except OSError as exc:
        msg = f'Cannot read {file}: {exc}'
        raise BagError(msg) from exc


def _check_stream(file: Path, stream: BinaryIO) -> FileCheck:
    size = stream.seek(0, io.SEEK_END)
    stream.seek(0)
    magic = stream.read(len(MAGIC))
    name = file.name
    problems: list[str] = []
    if magic != MAGIC[:len(magic)] or (size >= len(MAGIC) and magic != MAGIC):
        if not (size > len(MAGIC) and stream.read(1) == bytes([OP_HEADER])):
            msg = f'{file} is not an MCAP file (bad magic {magic[:8]!r}).'
            raise BagError(msg)
        problems.append(f'{name}: leading magic damaged ({magic!r}); the records after it are read')
    summary = _read_summary(stream, size)
    if summary is not None and summary.problem:
        problems.append(f'{name}: {summary.problem}')
    limit = size if summary is None else (summary.start or summary.footer)
    starts = sorted(summary.chunk_index) if summary is not None else []
    channels: dict[int, str] = dict(summary.channels) if summary is not None else {}
    chunks: list[ChunkCheck] = []
    records: list[tuple[int, int, int]] = []
    data_crc, partial, lost = CRC_MISSING, None, 0
    if size <= len(MAGIC):
        problems.append(f'{name}: empty (killed before the first flush)')
    crc, contiguous = zlib.crc32(MAGIC), True
    pos = len(MAGIC)
    after_dropped: ChunkCheck | None = None
    loose: dict[int, int] = defaultdict(int)         # messages outside chunks, per channel
    while pos < limit:
        stream.seek(pos)
        head = stream.read(HEAD.size)
        op, length = HEAD.unpack(head) if len(head) == HEAD.size else (head[0] if head else 0, 0)
        end = pos + HEAD.size + length
        bad = _header_problem(head, end - pos, limit - pos, closed=summary is not None)
        if bad:
            nxt = next((x for x in starts if x > pos), None)
            if summary is not None and pos in summary.chunk_index:     # a chunk whose header is garbage
                chunks.append(ChunkCheck(len(chunks), pos, (nxt or limit) - pos, CRC_UNREADABLE,
                                         *summary.chunk_index[pos]))
            if nxt is not None:
                problems.append(f'{name}: {bad} at byte {pos}; {nxt - pos} bytes skipped to the next chunk')
                lost += nxt - pos
                contiguous, pos = False, nxt
                continue
            problems.append(f'{name}: {bad} at byte {pos}')
            if summary is None and (end > limit or len(head) < HEAD.size):
                partial = (pos, op)
            lost += limit - pos
            break
        if op == OP_DATA_END:
            stored = U32.unpack(stream.read(4))[0] if length >= 4 else 0
            data_crc = (CRC_UNCHECKED if stored == 0 else CRC_OK if contiguous and crc == stored else CRC_MISMATCH)
            if data_crc == CRC_MISMATCH:
                problems.append(f'{name}: data section CRC mismatch')
            pos = end
            break
        body = stream.read(length)
        if contiguous:
            crc = zlib.crc32(body, zlib.crc32(head, crc))
        if op == OP_CHUNK:
            times = summary.chunk_index.get(pos) if summary is not None else None
            chunk = _check_chunk(len(chunks), pos, body, times, channels)
            chunks.append(chunk)
            after_dropped = None if chunk.intact else chunk
            if chunk.intact:
                records.append((op, pos, end - pos))
            else:
                lost += end - pos
        elif op == OP_MESSAGE_INDEX:
            if after_dropped is not None:
                _index_counts(body, after_dropped)
        elif op == OP_MESSAGE:        # outside any chunk: an unchunked file (rosbag2's fastwrite preset)
            if len(body) >= 2:
                loose[U16.unpack_from(body)[0]] += 1
                records.append((op, pos, end - pos))
        elif op in (OP_SCHEMA, OP_CHANNEL, OP_METADATA):
            records.append((op, pos, end - pos))
            if op == OP_CHANNEL and len(body) >= 8:
                (tlen,) = U32.unpack_from(body, 4)
                channels.setdefault(U16.unpack_from(body)[0], body[8:8 + tlen].decode(errors='replace'))
        elif op == OP_FOOTER:
            break
        pos = end
    if summary is None and size > len(MAGIC):
        problems.append(f'{name}: no footer (writer did not close the file)')
    elif summary is not None and data_crc == CRC_MISSING and not summary.problem:
        problems.append(f'{name}: no DataEnd record')
    read: dict[int, int] = defaultdict(int, loose)
    for chunk in chunks:
        if chunk.intact:
            for cid, n in chunk.messages.items():
                read[cid] += n
    origin = min((c.start_ns for c in chunks if c.intact), default=min((c.start_ns for c in chunks), default=0))
    for chunk in chunks:
        if not chunk.intact:
            problems.append(
                f'{name}: chunk {chunk.index} (bytes {chunk.offset}..{chunk.offset + chunk.length}) '
                f'{"CRC mismatch" if chunk.crc == CRC_MISMATCH else "unreadable"}: log time '
                f'{_seconds(chunk.start_ns, origin)}..{_seconds(chunk.end_ns, origin)} s (from the first message) lost')
    statistics = summary.statistics if summary is not None else None
    if statistics is not None and _nonzero(read) != _nonzero(statistics):
        problems.append(f'{name}: the Statistics record lists {sum(statistics.values())} messages, '
                        f'{sum(read.values())} read')
    summary_crc = CRC_MISSING if summary is None or not summary.start else summary.crc
    return FileCheck(file, size, summary is not None and not summary.problem, tuple(chunks), data_crc, summary_crc,
                     statistics, channels, dict(read), tuple(problems), tuple(records),
                     None if summary is None or not summary.start else (summary.start, summary.footer),
                     partial, lost)
