"""Inspection and repair of rosbag2 (MCAP) bags whose writer was killed.

A SIGKILLed :class:`~arc_servo.bag.BagWriter` (the recorder node) leaves an MCAP file
without summary and footer and no ``metadata.yaml``; rosbags cannot open such a folder and
the mcap library's seeking reader refuses the file. What it does leave:

* every chunk closed by :meth:`~arc_servo.bag.BagWriter.flush` (or by rosbags itself at
  1 MiB), as complete records: rosbags writes the schema and channel records into the
  first chunk, so topics and types come back with the messages;
* possibly the start of the chunk being written at the moment of the kill: rosbags writes
  chunks uncompressed, so the complete message records at its start are recovered too;
* :data:`~arc_servo.bag.SIDECAR_FILE` with the custom_data (run configuration) as of open.

:func:`repair_bag` reads the file(s) linearly: a framing pass over the record headers finds
the last complete top-level record, the ``mcap`` library's :class:`~mcap.stream_reader.StreamReader`
reads up to there (its :class:`~mcap.exceptions.EndOfFile` at a file without footer is
expected and caught), and a truncated uncompressed chunk at the end is salvaged record by
record. It then writes a new, closed bag (summary, ``metadata.yaml``) with the recovered
messages, topics (types, message definitions, QoS) and custom_data, so ``read_bag``,
``read_with_mcap`` and ``arc-servo analyze`` work on it. :func:`bag_info` reports the same
without writing. Both back the ``arc-servo bag info|repair`` commands.

What a kill loses at most: the messages written after the last flush (the pending chunk
lives in memory) plus what the recorder had not taken from its subscriptions yet.
"""

from __future__ import annotations

import io
import json
import shutil
import struct
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, BinaryIO

import yaml
from rosbags.rosbag2 import Reader, ReaderError
from rosbags.rosbag2.metadata import parse_qos

from ..errors import BagError
from .codec import get_store
from .metadata import SIDECAR_FILE, STATUS_KEY
from .writer import BagWriter

if TYPE_CHECKING:
    from collections.abc import Iterator

    from mcap.records import McapRecord

MAGIC = b'\x89MCAP0\r\n'
"""MCAP magic bytes (start and end of a file)."""

REPAIR_KEY = 'arc_servo.repair'
"""custom_data key set by :func:`repair_bag`: JSON with what was recovered and lost."""

DAMAGED_SUFFIX = '.damaged'
"""Suffix given to the original files when a bag is repaired in place."""

_TMP_DIR = '.arc_servo_repair'
_OP_CHUNK = 0x06
_OP_FOOTER = 0x02
_HEAD = struct.Struct('<BQ')
_CHUNK_HEAD = struct.Struct('<QQQI')
_U32 = struct.Struct('<I')
_U64 = struct.Struct('<Q')
_NO_HASH = 'RIHS01_' + '0' * 64


# --------------------------------------------------------------------------
# reports


@dataclass(frozen=True)
class TopicInfo:
    """One topic of a bag.

    Attributes:
        msgtype: Message type.
        count: Number of (recoverable) messages.
    """

    msgtype: str
    count: int


@dataclass(frozen=True)
class BagInfo:
    """What :func:`bag_info` found.

    Attributes:
        path: Bag folder.
        ok: Closed properly: ``metadata.yaml`` readable, every MCAP file with footer.
        problems: Why the bag is damaged (empty if ``ok``).
        files: The MCAP files.
        topics: Topic -> type and message count (for a damaged bag: recoverable messages).
        start_ns: First log time, None without messages.
        end_ns: Last log time, None without messages.
        custom_data: custom_data (for a damaged bag: what can be restored).
        custom_data_from: Where custom_data came from: ``metadata.yaml``,
            ``mcap metadata``, ``sidecar`` or ``none``.
        file_bytes: Total size of the MCAP files.
        lost_bytes: Bytes of the MCAP files that cannot be recovered.
    """

    path: Path
    ok: bool
    problems: tuple[str, ...]
    files: tuple[Path, ...]
    topics: dict[str, TopicInfo]
    start_ns: int | None
    end_ns: int | None
    custom_data: dict[str, str]
    custom_data_from: str
    file_bytes: int
    lost_bytes: int

    @property
    def duration(self) -> float:
        """Seconds between the first and the last message (0 without messages)."""
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) / 1e9

    def lines(self) -> list[str]:
        """Human-readable summary, like ``ros2 bag info``."""
        total = sum(x.count for x in self.topics.values())
        state = 'ok' if self.ok else 'DAMAGED: ' + '; '.join(self.problems)
        out = [f'bag:        {self.path}', f'status:     {state}',
               f'files:      {", ".join(x.name for x in self.files)} ({self.file_bytes} bytes)']
        if not self.ok:
            out.append(f'recoverable: {total} messages; {self.lost_bytes} bytes lost '
                       '(repair with `arc-servo bag repair DIR`)')
        out.append(f'duration:   {self.duration:.3f} s (log time: the wall clock while recording)')
        if self.start_ns is not None and self.end_ns is not None:
            out.append(f'start/end:  {self.start_ns / 1e9:.6f} / {self.end_ns / 1e9:.6f} s')
        out.append(f'messages:   {total}')
        width = max((len(x) for x in self.topics), default=0)
        out.append('topics:')
        out.extend(f'  {name:<{width}}  {t.count:>9}  {t.msgtype}' for name, t in sorted(self.topics.items()))
        keys = ', '.join(sorted(self.custom_data)) or '(none)'
        out.append(f'custom_data ({self.custom_data_from}): {keys}')
        return out


@dataclass(frozen=True)
class RepairReport:
    """What :func:`repair_bag` did.

    Attributes:
        path: The damaged bag folder.
        out: The repaired bag (``path`` when repaired in place), None if nothing was done.
        damaged: False if the bag was fine and left unchanged.
        problems: Why the bag was damaged.
        metadata_present: The damaged bag still had a ``metadata.yaml``.
        custom_data_from: Where the restored custom_data came from (see :class:`BagInfo`).
        messages: Messages recovered per topic.
        start_ns: First recovered log time, None without messages.
        end_ns: Last recovered log time, None without messages.
        file_bytes: Size of the damaged MCAP file(s).
        lost_bytes: Bytes of the damaged file(s) not recovered.
        kept: Originals kept next to the repaired bag (in-place repair), e.g. ``*.mcap.damaged``.
    """

    path: Path
    out: Path | None
    damaged: bool
    problems: tuple[str, ...]
    metadata_present: bool
    custom_data_from: str
    messages: dict[str, int]
    start_ns: int | None
    end_ns: int | None
    file_bytes: int
    lost_bytes: int
    kept: tuple[Path, ...] = ()

    def lines(self) -> list[str]:
        """Human-readable summary."""
        if not self.damaged:
            return [f'{self.path}: not damaged (metadata.yaml and MCAP summary present); nothing changed']
        total = sum(self.messages.values())
        span = ('no messages' if self.start_ns is None or self.end_ns is None
                else f'{(self.end_ns - self.start_ns) / 1e9:.3f} s of log time')
        out = [f'{self.path}: damaged ({"; ".join(self.problems)})',
               f'recovered {total} messages, {span}; {self.lost_bytes} of {self.file_bytes} bytes '
               'not recoverable',
               f'metadata.yaml was {"present" if self.metadata_present else "missing"}; '
               f'custom_data restored from {self.custom_data_from}']
        width = max((len(x) for x in self.messages), default=0)
        out.extend(f'  {name:<{width}}  {n:>9}' for name, n in sorted(self.messages.items()))
        out.append(f'wrote {self.out}' + (f' (originals kept: {", ".join(x.name for x in self.kept)})'
                                          if self.kept else ''))
        return out


# --------------------------------------------------------------------------
# reading a possibly truncated MCAP file


@dataclass
class _Frame:
    """Outcome of the framing pass over one sequence of records."""

    end: int                      # end of the last complete record
    complete: bool = False        # footer and closing magic found, nothing after
    partial: tuple[int, int] | None = None   # (offset, opcode) of a truncated last record
    problem: str = ''


def _frame(stream: BinaryIO, start: int, size: int, *, top: bool) -> _Frame:
    """Walk record headers (opcode, u64 length) from ``start`` without reading the bodies.

    Args:
        stream: Seekable binary stream.
        start: Offset of the first record.
        size: Number of bytes available.
        top: Top level of a file (footer and magic expected), not the inside of a chunk.

    Returns:
        The framing.
    """
    pos = start
    while pos < size:
        stream.seek(pos)
        head = stream.read(_HEAD.size)
        if len(head) < _HEAD.size:
            return _Frame(pos, partial=(pos, head[0]), problem=f'truncated record header at byte {pos}')
        op, length = _HEAD.unpack(head)
        end = pos + _HEAD.size + length
        if op == 0 or (top and op > 0x7F):
            return _Frame(pos, problem=f'invalid record (opcode {op:#x}) at byte {pos}')
        if end > size:
            return _Frame(pos, partial=(pos, op), problem=f'record truncated at byte {pos} ({size - pos} of '
                                                          f'{end - pos} bytes)')
        pos = end
        if top and op == _OP_FOOTER:
            stream.seek(pos)
            if stream.read(len(MAGIC)) == MAGIC and pos + len(MAGIC) == size:
                return _Frame(size, complete=True)
            return _Frame(pos, problem='bytes after the footer are not the closing magic')
    return _Frame(pos, problem='no footer (writer did not close the file)' if top else '')


class _Window(io.RawIOBase):
    """Read-only view of ``stream`` that ends at ``end``, so a reader sees a clean end of file."""

    def __init__(self, stream: BinaryIO, start: int, end: int) -> None:
        super().__init__()
        stream.seek(start)
        self._stream = stream
        self._left = end - start

    def readable(self) -> bool:
        """Always readable."""
        return True

    def readinto(self, buffer: memoryview) -> int:  # type: ignore[override]
        """Read up to the window's end."""
        n = min(len(buffer), self._left)
        if n <= 0:
            return 0
        got = self._stream.readinto(memoryview(buffer)[:n])  # type: ignore[attr-defined]
        self._left -= got
        return int(got)


def _stream_records(raw: io.RawIOBase | BinaryIO, *, skip_magic: bool) -> Iterator[McapRecord]:
    """Records of the mcap StreamReader up to the end of ``raw``; its EndOfFile there is expected.

    Raises:
        BagError: A record cannot be parsed although it is complete.
    """
    from mcap.exceptions import EndOfFile, McapError  # noqa: PLC0415 - lazy: mcap only to scan a file record by record
    from mcap.stream_reader import StreamReader  # noqa: PLC0415 - lazy: mcap only to scan a file record by record

    reader = StreamReader(raw, skip_magic=skip_magic)  # type: ignore[arg-type]
    try:
        yield from reader.records
    except EndOfFile:
        return
    except (McapError, ValueError, struct.error, UnicodeDecodeError) as exc:
        msg = f'corrupt record: {exc!r}'
        raise BagError(msg) from exc


def _salvage_chunk(stream: BinaryIO, offset: int, size: int) -> tuple[bytes, int]:
    """The complete inner records at the start of a truncated, uncompressed chunk.

    Args:
        stream: The MCAP file.
        offset: Offset of the chunk record.
        size: File size.

    Returns:
        (records, end): bytes of the complete inner records and the file offset after them;
        ``(b'', offset)`` if nothing can be salvaged (compressed, header cut).
    """
    if size - offset <= _HEAD.size:
        return b'', offset
    stream.seek(offset + _HEAD.size)
    body = stream.read(size - offset - _HEAD.size)
    fixed = _CHUNK_HEAD.size
    if len(body) < fixed + 4:
        return b'', offset
    (clen,) = _U32.unpack_from(body, fixed)
    data_at = fixed + 4 + clen + _U64.size
    if clen != 0 or len(body) < data_at:          # compressed: cannot decode a part
        return b'', offset
    inner = io.BytesIO(body[data_at:])
    frame = _frame(inner, 0, len(body) - data_at, top=False)
    return body[data_at:data_at + frame.end], offset + _HEAD.size + data_at + frame.end


@dataclass
class _Recovered:
    """What was read from the MCAP file(s) of a bag."""

    channels: dict[tuple[int, int], tuple[str, str, str, list]] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    start_ns: int | None = None
    end_ns: int | None = None
    file_bytes: int = 0
    lost_bytes: int = 0
    rosbag2_meta: dict | None = None
    problems: list[str] = field(default_factory=list)


def _scan_file(file: Path, index: int, rec: _Recovered, writer: BagWriter | None) -> bool:
    """Read one MCAP file as far as it is complete; count (and write) every message.

    Args:
        file: MCAP file.
        index: Number of the file (channel ids are per file).
        rec: Accumulates topics, counts and bytes.
        writer: Where to write the messages, None to only count.

    Returns:
        Whether the file was complete (footer present).

    Raises:
        BagError: Not an MCAP file.
    """
    from mcap.records import Channel, Message, Metadata, Schema  # noqa: PLC0415 - lazy: mcap only to scan a file record by record

    size = file.stat().st_size
    rec.file_bytes += size
    schemas: dict[int, Schema] = {}
    with file.open('rb') as stream:
        magic = stream.read(len(MAGIC))
        if magic != MAGIC[:len(magic)] or (size >= len(MAGIC) and magic != MAGIC):
            msg = f'{file} is not an MCAP file (bad magic {magic[:8]!r}).'
            raise BagError(msg)
        if size <= len(MAGIC):
            rec.problems.append(f'{file.name}: empty (killed before the first flush)')
            rec.lost_bytes += size
            return False
        frame = _frame(stream, len(MAGIC), size, top=True)
        if frame.problem:
            rec.problems.append(f'{file.name}: {frame.problem}')
        used = frame.end
        tail = b''
        if frame.partial is not None and frame.partial[1] == _OP_CHUNK:
            tail, used = _salvage_chunk(stream, frame.partial[0], size)
        rec.lost_bytes += size - used

        def records() -> Iterator[McapRecord]:
            yield from _stream_records(_Window(stream, 0, frame.end), skip_magic=False)
            if tail:
                yield from _stream_records(io.BytesIO(tail), skip_magic=True)

        try:
            for item in records():
                if isinstance(item, Schema):
                    schemas[item.id] = item
                elif isinstance(item, Channel) and (index, item.id) not in rec.channels:
                    _add_channel(file, index, item, schemas, rec, writer)
                elif isinstance(item, Message):
                    _add_message(index, item, rec, writer)
                elif isinstance(item, Metadata) and item.name == 'rosbag2':
                    try:
                        rec.rosbag2_meta = yaml.safe_load(item.metadata.get('serialized_metadata', ''))
                    except yaml.YAMLError:
                        pass
        except BagError as exc:
            rec.problems.append(f'{file.name}: {exc} (stopped there)')
    return frame.complete


def _add_channel(file: Path, index: int, channel: object, schemas: dict, rec: _Recovered,
                 writer: BagWriter | None) -> None:
    schema = schemas.get(channel.schema_id)  # type: ignore[attr-defined]
    topic: str = channel.topic  # type: ignore[attr-defined]
    if schema is None:
        rec.problems.append(f'{file.name}: channel {topic} without schema, its messages are dropped')
        return
    msgtype = schema.name
    msgdef = schema.data.decode()
    try:
        qos = parse_qos(channel.metadata.get('offered_qos_profiles', ''))  # type: ignore[attr-defined]
    except ReaderError:
        qos = []
    rec.channels[(index, channel.id)] = (topic, msgtype, msgdef, qos)  # type: ignore[attr-defined]
    if writer is not None and topic not in writer.topics:
        _writer_topic(writer, topic, msgtype, msgdef, qos)


def _writer_topic(writer: BagWriter, topic: str, msgtype: str, msgdef: str | None, qos: list) -> None:
    """Add a topic to the output, with the recorded definition if the typestore does not know the type."""
    if msgtype in get_store().fielddefs or msgdef is None:
        writer.add_topic(topic, msgtype, offered_qos_profiles=qos)
        return
    writer.add_topic(topic, msgtype, msgdef=msgdef, rihs01=_NO_HASH, offered_qos_profiles=qos)


def _add_message(index: int, message: object, rec: _Recovered, writer: BagWriter | None) -> None:
    key = (index, message.channel_id)  # type: ignore[attr-defined]
    if key not in rec.channels:
        return
    topic = rec.channels[key][0]
    t_ns: int = message.log_time  # type: ignore[attr-defined]
    if writer is not None:
        writer.write_raw(topic, t_ns, message.data)  # type: ignore[attr-defined]
    rec.counts[topic] += 1
    rec.start_ns = t_ns if rec.start_ns is None else min(rec.start_ns, t_ns)
    rec.end_ns = t_ns if rec.end_ns is None else max(rec.end_ns, t_ns)


# --------------------------------------------------------------------------
# bag folder


def _mcap_files(path: Path) -> list[Path]:
    """The MCAP files of a bag folder.

    Raises:
        BagError: Not a folder or no MCAP file.
    """
    if not path.is_dir():
        msg = f'{path} is not a bag folder (no such directory).'
        raise BagError(msg)
    files = sorted(x for x in path.glob('*.mcap') if x.is_file())
    if not files:
        hint = ''
        if any(path.glob(f'*.mcap{DAMAGED_SUFFIX}*')):
            hint = f' (only *.mcap{DAMAGED_SUFFIX} originals: repaired already?)'
        elif any(path.glob('*.db3')):
            hint = ' (an sqlite3 bag: only MCAP bags can be repaired)'
        msg = f'{path}: no .mcap file in the folder{hint}.'
        raise BagError(msg)
    return files


def _closed_metadata(path: Path, files: list[Path]) -> tuple[bool, list[str], dict[str, str] | None]:
    """Whether ``metadata.yaml`` is there and rosbags opens the bag with it.

    Returns:
        (present, problems, custom_data from the yaml if it parses).
    """
    meta = path / 'metadata.yaml'
    if not meta.is_file():
        return False, ['metadata.yaml missing (writer did not close the bag)'], None
    custom: dict[str, str] | None = None
    try:
        info = yaml.safe_load(meta.read_text()).get('rosbag2_bagfile_information', {})
        custom = {str(k): str(v) for k, v in (info.get('custom_data') or {}).items()}
        listed = {path / x for x in info.get('relative_file_paths', [])}
    except (yaml.YAMLError, AttributeError, OSError) as exc:
        return True, [f'metadata.yaml unreadable: {exc}'], None
    problems = [f'metadata.yaml lists missing file {x.name}' for x in sorted(listed) if not x.exists()]
    problems += [f'{x.name} is not listed in metadata.yaml' for x in files if x not in listed]
    if not problems:
        try:
            with Reader(path):
                pass
        except (ReaderError, OSError, KeyError, ValueError) as exc:
            problems.append(f'rosbags cannot open it: {exc}')
    return True, problems, custom


def _sidecar(path: Path) -> tuple[dict[str, str] | None, dict[str, str]]:
    """custom_data and topics of :data:`~arc_servo.bag.SIDECAR_FILE`, (None, {}) if absent or broken."""
    try:
        side = json.loads((path / SIDECAR_FILE).read_text())
        custom = {str(k): str(v) for k, v in side.get('custom_data', {}).items()}
        topics = {str(k): str(v) for k, v in side.get('topics', {}).items()}
    except (OSError, ValueError, AttributeError):
        return None, {}
    return custom, topics


def _restored_custom(path: Path, yaml_custom: dict[str, str] | None,
                     rec: _Recovered) -> tuple[dict[str, str], str]:
    """custom_data to restore: metadata.yaml, else the MCAP 'rosbag2' record, else the sidecar."""
    if yaml_custom:
        return yaml_custom, 'metadata.yaml'
    mcap_custom = (rec.rosbag2_meta or {}).get('custom_data') if isinstance(rec.rosbag2_meta, dict) else None
    if mcap_custom:
        return {str(k): str(v) for k, v in mcap_custom.items()}, 'mcap metadata'
    side, _ = _sidecar(path)
    if side is not None:
        return side, 'sidecar'
    return {}, 'none'


def _scan(path: Path, writer: BagWriter | None = None) -> tuple[_Recovered, bool]:
    """Scan every MCAP file of a bag; returns what was recovered and whether all files were complete."""
    rec = _Recovered()
    complete = True
    for i, file in enumerate(_mcap_files(path)):
        complete &= _scan_file(file, i, rec, writer)
    return rec, complete


def _has_footer(file: Path) -> bool:
    """Cheap check (record headers only) that an MCAP file was closed."""
    with file.open('rb') as stream:
        if stream.read(len(MAGIC)) != MAGIC:
            return False
        return _frame(stream, len(MAGIC), file.stat().st_size, top=True).complete


def _info_ok(path: Path, files: list[Path], custom: dict[str, str] | None) -> BagInfo:
    try:
        with Reader(path) as reader:
            topics: dict[str, TopicInfo] = {}
            for conn in reader.connections:
                old = topics.get(conn.topic)
                topics[conn.topic] = TopicInfo(conn.msgtype, conn.msgcount + (old.count if old else 0))
            count = reader.message_count
            start = reader.start_time if count else None
            end = reader.end_time if count else None
    except (ReaderError, OSError, KeyError, ValueError) as exc:  # pragma: no cover - checked before
        msg = f'Cannot read bag {path}: {exc}'
        raise BagError(msg) from exc
    size = sum(x.stat().st_size for x in files)
    return BagInfo(path, True, (), tuple(files), topics, start, end, custom or {},
                   'metadata.yaml', size, 0)


def bag_info(path: Path | str) -> BagInfo:
    """Topics, counts, duration and custom_data of a bag, and whether it is damaged.

    A damaged bag (see :func:`repair_bag`) is scanned as the repair would read it, so the
    counts are what a repair recovers.

    Args:
        path: Bag folder.

    Returns:
        The information.

    Raises:
        BagError: No folder, no .mcap file in it, or a file that is no MCAP.
    """
    path = Path(path)
    files = _mcap_files(path)
    _, problems, yaml_custom = _closed_metadata(path, files)
    if not problems and all(_has_footer(x) for x in files):
        return _info_ok(path, files, yaml_custom)
    rec, _ = _scan(path)
    custom, source = _restored_custom(path, yaml_custom, rec)
    topics = {name: TopicInfo(msgtype, rec.counts.get(name, 0)) for name, msgtype, _, _ in rec.channels.values()}
    _, side_topics = _sidecar(path)
    for name, msgtype in side_topics.items():
        topics.setdefault(name, TopicInfo(msgtype, 0))
    all_problems = tuple(problems + rec.problems) or ('incomplete MCAP file',)
    return BagInfo(path, False, all_problems, tuple(files), topics, rec.start_ns, rec.end_ns,
                   custom, source, rec.file_bytes, rec.lost_bytes)


def _free_name(path: Path) -> Path:
    """``path`` + :data:`DAMAGED_SUFFIX`, numbered if taken."""
    cand = path.with_name(path.name + DAMAGED_SUFFIX)
    n = 2
    while cand.exists():
        cand = path.with_name(f'{path.name}{DAMAGED_SUFFIX}{n}')
        n += 1
    return cand


def repair_bag(path: Path | str, *, out: Path | str | None = None) -> RepairReport:
    """Recover a bag whose writer was killed into a valid, closed rosbag2 bag.

    Every complete message of the MCAP file(s) is kept (see the module docstring), with
    its topic, type, QoS and log time, and the custom_data is restored from
    ``metadata.yaml``, the MCAP metadata record or :data:`~arc_servo.bag.SIDECAR_FILE`
    (in that order). The new bag also gets :data:`~arc_servo.bag.STATUS_KEY` =
    ``'repaired'`` and :data:`REPAIR_KEY` (what was lost). A bag that is not damaged is
    left unchanged.

    Args:
        path: Bag folder.
        out: Write the repaired bag here (must not exist) and leave ``path`` as it is.
            Default: repair in place; the damaged MCAP file(s) and ``metadata.yaml`` are
            kept as ``*.damaged`` next to the new ones.

    Returns:
        What was recovered.

    Raises:
        BagError: No folder, no .mcap file, a file that is no MCAP, nothing recoverable
            (no topic at all), ``out`` exists, or writing fails.
    """
    path = Path(path)
    info = bag_info(path)
    present = (path / 'metadata.yaml').is_file()
    if info.ok:
        return RepairReport(path, None, False, (), present, info.custom_data_from,
                            {k: v.count for k, v in info.topics.items()}, info.start_ns, info.end_ns,
                            info.file_bytes, 0)
    if not info.topics:
        msg = (f'{path}: nothing to recover (no topic in the MCAP file and no {SIDECAR_FILE}): '
               f'{"; ".join(info.problems)}')
        raise BagError(msg)
    if out is not None:
        target = Path(out)
        if target.exists():
            msg = f'{target} exists already, not overwriting.'
            raise BagError(msg)
        tmp_root = None
    else:
        tmp_root = path / _TMP_DIR
        if tmp_root.exists():
            shutil.rmtree(tmp_root)       # left by an interrupted repair
        # rosbags names the file after the folder: keep the original file name if there is one
        target = tmp_root / (info.files[0].stem if len(info.files) == 1 else path.name)
    custom = dict(info.custom_data)
    custom.pop(STATUS_KEY, None)
    writer = BagWriter(target, {}, custom_data=custom)
    try:
        writer.open()
        rec, _ = _scan(path, writer)
        for name, t in info.topics.items():          # topics known only from the sidecar
            if name not in writer.topics and t.msgtype in get_store().fielddefs:
                _writer_topic(writer, name, t.msgtype, None, [])
        writer.set_custom_data(REPAIR_KEY, json.dumps({
            'problems': list(info.problems), 'lost_bytes': rec.lost_bytes, 'file_bytes': rec.file_bytes,
            'metadata_present': present, 'custom_data_from': info.custom_data_from}, sort_keys=True))
        writer.close(status='repaired')
    except BagError:
        shutil.rmtree(tmp_root if tmp_root is not None else target, ignore_errors=True)
        raise
    kept: list[Path] = []
    if tmp_root is not None:
        try:
            for old in [*info.files, *([path / 'metadata.yaml'] if present else [])]:
                dst = _free_name(old)
                old.rename(dst)
                kept.append(dst)
            for new in target.iterdir():
                new.replace(path / new.name)
            shutil.rmtree(tmp_root)
        except OSError as exc:
            msg = f'Cannot move the repaired bag into {path}: {exc} (it is in {target})'
            raise BagError(msg) from exc
        target = path
    return RepairReport(path, target, True, info.problems, present, info.custom_data_from, dict(rec.counts),
                        rec.start_ns, rec.end_ns, rec.file_bytes, rec.lost_bytes, tuple(kept))
