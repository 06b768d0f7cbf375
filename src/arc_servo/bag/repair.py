"""Inspection and repair of damaged rosbag2 (MCAP) bags: a killed writer, corrupted bytes.

A SIGKILLed :class:`~arc_servo.bag.BagWriter` (the recorder node) leaves an MCAP file
without summary and footer and no ``metadata.yaml``; rosbags cannot open such a folder and
the mcap library's seeking reader refuses the file. What it does leave:

* every chunk closed by :meth:`~arc_servo.bag.BagWriter.flush` (or by rosbags itself at
  1 MiB), as complete records: rosbags writes the schema and channel records into the
  first chunk, so topics and types come back with the messages;
* possibly the start of the chunk being written at the moment of the kill: rosbags writes
  chunks uncompressed, so the complete message records at its start are recovered too;
* :data:`~arc_servo.bag.SIDECAR_FILE` with the custom_data (run configuration) as of open.

A closed bag can be damaged too, by bytes changed on disk: :mod:`arc_servo.bag.integrity`
finds them by the chunk and data-section CRCs (:class:`~arc_servo.bag.writer.CrcMcapWriter`
writes them) and by the Statistics record, which must count what is read.

:func:`repair_bag` reads the file(s) linearly with :func:`~arc_servo.bag.integrity.check_file`:
every chunk whose CRC matches (or, in an older bag without CRCs, whose records parse) is
kept, a chunk that fails is dropped and its messages counted as lost, and a truncated
uncompressed chunk at the end is salvaged record by record; the ``mcap`` library's
:class:`~mcap.stream_reader.StreamReader` parses the records kept. It then writes a new,
closed bag (summary, ``metadata.yaml``, CRCs) with the recovered messages, topics (types,
message definitions, QoS) and custom_data, so ``read_bag``, ``read_with_mcap`` and
``arc-servo analyze`` work on it. :func:`bag_info` reports the same
without writing. Both back the ``arc-servo bag info|repair`` commands.

What a kill loses at most: the messages written after the last flush (the pending chunk
lives in memory) plus what the recorder had not taken from its subscriptions yet. What
corruption loses: the chunks it hit (about 1 MiB each, ~1.5 s of a 1 kHz recording).
"""

from __future__ import annotations

import io
import json
import shutil
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, BinaryIO

import yaml
from rosbags.rosbag2 import Reader, ReaderError
from rosbags.rosbag2.metadata import parse_qos

from ..errors import BagError
from ..runstatus import COMPLETE, DIVERGED, INTERRUPTED, status_kind
from .codec import get_store
from .integrity import (
    CHUNK_HEAD,
    CRC_OK,
    HEAD,
    MAGIC,
    OP_CHUNK,
    REPAIR_HINT,
    U32,
    U64,
    FileCheck,
    check_file,
    metadata_problem,
    stream_records,
)
from .metadata import SIDECAR_FILE, STATUS_KEY
from .writer import BagWriter

if TYPE_CHECKING:
    from collections.abc import Iterator

    from mcap.records import McapRecord

__all__ = ['DAMAGED_SUFFIX', 'MAGIC', 'REPAIR_KEY', 'BagInfo', 'RepairReport', 'TopicInfo', 'bag_info', 'repair_bag']

REPAIR_KEY = 'arc_servo.repair'
"""custom_data key set by :func:`repair_bag`: JSON with what was recovered and lost."""

DAMAGED_SUFFIX = '.damaged'
"""Suffix given to the original files when a bag is repaired in place."""

_TMP_DIR = '.arc_servo_repair'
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
        ok: Closed properly and intact: ``metadata.yaml`` readable, every MCAP file with
            footer, no CRC mismatch, the Statistics record equal to what is read.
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
        checks: The integrity check of each MCAP file (:func:`~arc_servo.bag.integrity.check_file`).
        lost: Messages lost per topic (the Statistics record minus what is recoverable, or
            what the damaged chunks held); empty if none is known to be lost.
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
    checks: tuple[FileCheck, ...] = ()
    lost: dict[str, int] = field(default_factory=dict)

    @property
    def unchecked(self) -> bool:
        """Whether the bag has no CRCs to check (written before arc-servo recorded them)."""
        return bool(self.checks) and all(x.unchecked for x in self.checks)

    @property
    def duration(self) -> float:
        """Seconds between the first and the last message (0 without messages)."""
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) / 1e9

    def run_line(self) -> str:
        """What the bag says of its run's end (``arc_servo.status``, :mod:`arc_servo.runstatus`)."""
        status = self.custom_data.get(STATUS_KEY)
        kind = status_kind(status)
        if kind == COMPLETE:
            return 'complete (the plant side reached the end of the run)'
        if kind in (INTERRUPTED, DIVERGED):
            return f'{kind.upper()}{status[len(kind):]}'
        if status is None:
            return 'unknown (no arc_servo.status)'
        return status

    def lines(self) -> list[str]:
        """Human-readable summary, like ``ros2 bag info``."""
        total = sum(x.count for x in self.topics.values())
        if not self.ok:
            state = 'DAMAGED: ' + '; '.join(self.problems)
        elif self.unchecked:
            state = 'unchecked (no CRCs recorded: an older bag; the Statistics record matches what is read)'
        elif all(c.crc == CRC_OK for x in self.checks for c in x.chunks):
            state = 'ok'
        else:
            state = 'ok (some CRCs not recorded: those parts unchecked)'
        out = [f'bag:        {self.path}', f'status:     {state}', f'run:        {self.run_line()}',
               f'files:      {", ".join(x.name for x in self.files)} ({self.file_bytes} bytes)']
        out.extend(f'integrity:  {x.crc_line()}' for x in self.checks)
        if not self.ok:
            lost = sum(self.lost.values())
            out.append(f'recoverable: {total} messages; {lost} messages and {self.lost_bytes} bytes lost '
                       f'({REPAIR_HINT.format(path=self.path)})')
        out.append(f'duration:   {self.duration:.3f} s (log time: the wall clock while recording)')
        if self.start_ns is not None and self.end_ns is not None:
            out.append(f'start/end:  {self.start_ns / 1e9:.6f} / {self.end_ns / 1e9:.6f} s')
        out.append(f'messages:   {total}')
        width = max((len(x) for x in self.topics), default=0)
        out.append('topics:')
        out.extend(f'  {name:<{width}}  {t.count:>9}  {t.msgtype}'
                   + (f'  ({self.lost[name]} lost)' if self.lost.get(name) else '')
                   for name, t in sorted(self.topics.items()))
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
        lost_messages: Messages lost per topic (see :attr:`BagInfo.lost`).
        dropped_chunks: Chunks dropped for a CRC mismatch or records that do not parse.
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
    lost_messages: dict[str, int] = field(default_factory=dict)
    dropped_chunks: int = 0

    def lines(self) -> list[str]:
        """Human-readable summary."""
        if not self.damaged:
            return [f'{self.path}: not damaged (metadata.yaml, MCAP summary, CRCs and statistics check out); '
                    'nothing changed']
        total = sum(self.messages.values())
        span = ('no messages' if self.start_ns is None or self.end_ns is None
                else f'{(self.end_ns - self.start_ns) / 1e9:.3f} s of log time')
        out = [f'{self.path}: damaged ({"; ".join(self.problems)})',
               f'recovered {total} messages, {span}; {self.lost_bytes} of {self.file_bytes} bytes '
               'not recoverable',
               f'metadata.yaml was {"present" if self.metadata_present else "missing"}; '
               f'custom_data restored from {self.custom_data_from}']
        lost = sum(self.lost_messages.values())
        if lost or self.dropped_chunks:
            out.append(f'dropped {self.dropped_chunks} damaged chunk(s); lost {lost} messages'
                       + ('' if lost else ' (none the file counts)'))
        width = max((len(x) for x in self.messages), default=0)
        out.extend(f'  {name:<{width}}  {n:>9}'
                   + (f'  ({self.lost_messages[name]} lost)' if self.lost_messages.get(name) else '')
                   for name, n in sorted(self.messages.items()))
        out.append(f'wrote {self.out}' + (f' (originals kept: {", ".join(x.name for x in self.kept)})'
                                          if self.kept else ''))
        return out


# --------------------------------------------------------------------------
# reading a possibly truncated MCAP file


def _complete_records(data: bytes) -> int:
    """Length of the run of complete records at the start of ``data`` (the inside of a chunk)."""
    pos = 0
    while pos + HEAD.size <= len(data):
        op, length = HEAD.unpack_from(data, pos)
        if op == 0 or pos + HEAD.size + length > len(data):
            break
        pos += HEAD.size + length
    return pos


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
    if size - offset <= HEAD.size:
        return b'', offset
    stream.seek(offset + HEAD.size)
    body = stream.read(size - offset - HEAD.size)
    fixed = CHUNK_HEAD.size
    if len(body) < fixed + 4:
        return b'', offset
    (clen,) = U32.unpack_from(body, fixed)
    data_at = fixed + 4 + clen + U64.size
    if clen != 0 or len(body) < data_at:          # compressed: cannot decode a part
        return b'', offset
    n = _complete_records(body[data_at:])
    return body[data_at:data_at + n], offset + HEAD.size + data_at + n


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
    checks: list[FileCheck] = field(default_factory=list)
    lost: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    dropped: int = 0


def _scan_file(file: Path, index: int, rec: _Recovered, writer: BagWriter | None,
               check: FileCheck | None = None) -> bool:
    """Read the usable records of one MCAP file; count (and write) every message.

    Usable: what :func:`~arc_servo.bag.integrity.check_file` found intact (chunks with a
    matching CRC, or none recorded and records that parse; schema, channel and metadata
    records), the summary's schemas and channels (so a dropped first chunk does not take
    the topics with it), and the complete records at the start of a chunk cut off by a kill.

    Args:
        file: MCAP file.
        index: Number of the file (channel ids are per file).
        rec: Accumulates topics, counts, bytes and losses.
        writer: Where to write the messages, None to only count.
        check: The file's check, if done already.

    Returns:
        Whether the file was complete (footer present).

    Raises:
        BagError: Not an MCAP file.
    """
    from mcap.records import Channel, Message, Metadata, Schema  # noqa: PLC0415 - lazy: mcap only to scan a file record by record

    check = check or check_file(file)
    rec.checks.append(check)
    rec.file_bytes += check.size
    rec.problems.extend(check.problems)
    rec.dropped += len(check.dropped)
    for topic, n in check.lost().items():
        rec.lost[topic] += n
    schemas: dict[int, Schema] = {}
    with file.open('rb') as stream:
        tail, lost = b'', check.lost_bytes
        if check.partial is not None and check.partial[1] == OP_CHUNK:
            tail, used = _salvage_chunk(stream, check.partial[0], check.size)
            lost -= used - check.partial[0]
        rec.lost_bytes += lost

        def pieces() -> Iterator[bytes]:
            if check.summary is not None:
                stream.seek(check.summary[0])
                yield stream.read(check.summary[1] - check.summary[0])
            for _, offset, length in check.records:
                stream.seek(offset)
                yield stream.read(length)
            yield tail

        def records() -> Iterator[McapRecord]:
            for piece in pieces():
                yield from stream_records(io.BytesIO(piece), skip_magic=True)

        try:
            for item in records():
                if isinstance(item, Schema):
                    schemas.setdefault(item.id, item)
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
    return check.complete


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
    if not (path / 'metadata.yaml').is_file():
        return False, ['metadata.yaml missing (writer did not close the bag)'], None
    info, problem = metadata_problem(path)
    if info is None:
        return True, [problem], None
    custom = {str(k): str(v) for k, v in (info.get('custom_data') or {}).items()}
    listed = {path / str(x) for x in info.get('relative_file_paths') or []}
    problems = [f'metadata.yaml lists missing file {x.name}' for x in sorted(listed) if not x.exists()]
    problems += [f'{x.name} is not listed in metadata.yaml' for x in files if x not in listed]
    if not problems:
        try:
            with Reader(path):
                pass
        except (ReaderError, OSError, KeyError, ValueError, TypeError, AttributeError) as exc:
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


def _scan(path: Path, writer: BagWriter | None = None,
          checks: tuple[FileCheck, ...] | None = None) -> tuple[_Recovered, bool]:
    """Scan every MCAP file of a bag; returns what was recovered and whether all files were complete."""
    rec = _Recovered()
    complete = True
    for i, file in enumerate(_mcap_files(path)):
        complete &= _scan_file(file, i, rec, writer, checks[i] if checks is not None else None)
    return rec, complete


def _info_ok(path: Path, files: list[Path], custom: dict[str, str] | None, checks: tuple[FileCheck, ...]) -> BagInfo:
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
    size = sum(x.size for x in checks)
    return BagInfo(path, True, (), tuple(files), topics, start, end, custom or {},
                   'metadata.yaml', size, 0, checks)


def bag_info(path: Path | str) -> BagInfo:
    """Topics, counts, duration and custom_data of a bag, and whether it is damaged.

    Every MCAP file is checked (:func:`~arc_servo.bag.integrity.check_file`: chunk and
    data-section CRCs, the Statistics record against what is read). A damaged bag (see
    :func:`repair_bag`) is scanned as the repair would read it, so the counts are what a
    repair recovers, and :attr:`BagInfo.lost` what it cannot.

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
    checks = tuple(check_file(x) for x in files)
    if not problems and not any(x.damaged for x in checks):
        return _info_ok(path, files, yaml_custom, checks)
    rec, _ = _scan(path, checks=checks)
    custom, source = _restored_custom(path, yaml_custom, rec)
    topics = {name: TopicInfo(msgtype, rec.counts.get(name, 0)) for name, msgtype, _, _ in rec.channels.values()}
    _, side_topics = _sidecar(path)
    for name, msgtype in side_topics.items():
        topics.setdefault(name, TopicInfo(msgtype, 0))
    all_problems = tuple(problems + rec.problems) or ('incomplete MCAP file',)
    return BagInfo(path, False, all_problems, tuple(files), topics, rec.start_ns, rec.end_ns,
                   custom, source, rec.file_bytes, rec.lost_bytes, checks, dict(rec.lost))


def _free_name(path: Path) -> Path:
    """``path`` + :data:`DAMAGED_SUFFIX`, numbered if taken."""
    cand = path.with_name(path.name + DAMAGED_SUFFIX)
    n = 2
    while cand.exists():
        cand = path.with_name(f'{path.name}{DAMAGED_SUFFIX}{n}')
        n += 1
    return cand


def repair_bag(path: Path | str, *, out: Path | str | None = None) -> RepairReport:
    """Recover a damaged bag (a killed writer, corrupted bytes) into a valid, closed rosbag2 bag.

    Every complete message of the MCAP file(s) is kept (see the module docstring), with
    its topic, type, QoS and log time; a chunk that fails its CRC is dropped, and its
    messages are counted as lost (:attr:`RepairReport.lost_messages`). The custom_data is restored from
    ``metadata.yaml``, the MCAP metadata record or :data:`~arc_servo.bag.SIDECAR_FILE`
    (in that order). The new bag also gets :data:`~arc_servo.bag.STATUS_KEY` =
    ``'repaired'`` (``'repaired: <the status it had>'`` when that was still readable) and
    :data:`REPAIR_KEY` (what was lost). A bag that is not damaged is left unchanged.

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
    before = custom.pop(STATUS_KEY, None)      # how the run ended, if the bag still said it
    writer = BagWriter(target, {}, custom_data=custom)
    try:
        writer.open()
        rec, _ = _scan(path, writer, info.checks)
        for name, t in info.topics.items():          # topics known only from the sidecar
            if name not in writer.topics and t.msgtype in get_store().fielddefs:
                _writer_topic(writer, name, t.msgtype, None, [])
        writer.set_custom_data(REPAIR_KEY, json.dumps({
            'problems': list(info.problems), 'lost_bytes': rec.lost_bytes, 'file_bytes': rec.file_bytes,
            'metadata_present': present, 'custom_data_from': info.custom_data_from,
            'lost_messages': dict(rec.lost), 'dropped_chunks': rec.dropped}, sort_keys=True))
        writer.close(status=f'repaired: {before}' if before else 'repaired')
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
                        rec.start_ns, rec.end_ns, rec.file_bytes, rec.lost_bytes, tuple(kept), dict(rec.lost),
                        rec.dropped)
