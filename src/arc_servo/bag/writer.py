"""Rosbag2 (version 9, MCAP storage) writer of servo-loop data."""

from __future__ import annotations

import json
import operator
import os
import struct
import zlib
from dataclasses import dataclass
from io import BytesIO
from itertools import chain
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer, WriterError
from rosbags.rosbag2.storage_mcap import (
    McapWriter,
    write_record,
    write_string,
    write_uint16,
    write_uint32,
    write_uint64,
)

from ..contract import CLOCK_MSGTYPE, MSGTYPE, TOPIC_CLOCK
from ..errors import BagError
from .codec import MultiArrayCodec, encode_clock, get_codec, get_store
from .integrity import DATA_END, FOOTER, MAGIC, OP_CHUNK, OP_DATA_END, OP_FOOTER, OP_MESSAGE, OP_MESSAGE_INDEX
from .metadata import SIDECAR_FILE, STATUS_KEY, VERSION_KEY, package_version

if TYPE_CHECKING:
    from collections.abc import Mapping, Sequence
    from types import TracebackType
    from typing import Literal, Self

    from numpy.typing import NDArray
    from rosbags.interfaces import Connection, Qos

__all__ = ['BagWriter', 'CrcMcapWriter']


# --------------------------------------------------------------------------
# MCAP storage with CRCs

_MESSAGE_HEAD = struct.Struct('<BQHIQQ')
"""A Message record's opcode, length and fields before the data (MCAP specification)."""


class CrcMcapWriter(McapWriter):
    """rosbags' MCAP storage writer, with the CRCs the MCAP specification provides for.

    rosbags writes 0 ("not recorded") into every CRC field. This writer stores

    * ``uncompressed_crc`` of each Chunk: CRC-32 (:func:`zlib.crc32`) of the chunk's
      uncompressed records, computed once when the chunk is closed (every 1 MiB or at
      :meth:`BagWriter.flush`), never per message;
    * ``data_section_crc`` of the DataEnd record: CRC-32 of every byte from the start of
      the file (leading magic included) up to the DataEnd record, accumulated chunk by
      chunk as the file is written;
    * ``summary_crc`` of the Footer: CRC-32 of the summary and summary-offset sections and
      the footer's fields before it.

    Every chunk of a SIGKILLed writer thus carries its CRC; the DataEnd and Footer CRCs
    exist only in a file that was closed. The layout is rosbags' own, byte for byte, except
    for these fields.
    """

    def __init__(self, path: Path, compression: object) -> None:
        """Open the file (magic and header written by rosbags) and start the data-section CRC.

        Args:
            path: Bag directory; the file is ``<path>/<name>.mcap``.
            compression: rosbags' compression mode.
        """
        super().__init__(path, compression)  # type: ignore[arg-type]
        self._crc = 0
        self._crc_upto = 0
        self._crc_catch_up()

    def write(self, connection: Connection, timestamp: int, data: bytes | memoryview) -> None:
        """Append one Message record to the open chunk: rosbags' bytes, packed in one call.

        rosbags builds each record in a BytesIO of its own with six writes; the recorder
        writes ~6,000 messages a second, so the record is packed by one :mod:`struct` call
        instead: ``BagWriter.write_raw`` 2.9 → 1.7 µs a message (2026-12-15, the 2-core VM),
        the same bytes (``tests/core/bag``).

        Args:
            connection: The message's connection (its id is the MCAP channel id).
            timestamp: Log time (ns), also written as the publish time, as rosbags does.
            data: The serialized message.
        """
        if timestamp < self.message_start_time:
            self.message_start_time = timestamp
        if timestamp > self.message_end_time:
            self.message_end_time = timestamp
        cid = connection.id
        self.channel_stats[cid] += 1
        chunk = self.chunk
        if timestamp < chunk.message_start_time:
            chunk.message_start_time = timestamp
        if timestamp > chunk.message_end_time:
            chunk.message_end_time = timestamp
        bio = chunk.bio
        chunk.msgs[cid].append((timestamp, bio.tell()))
        # op, record length, channel id, sequence 0, log time, publish time
        bio.write(_MESSAGE_HEAD.pack(OP_MESSAGE, _MESSAGE_HEAD.size - 9 + len(data), cid, 0, timestamp, timestamp))
        bio.write(data)
        if bio.tell() > 2**20:
            self.close_chunk()

    def _crc_catch_up(self) -> None:
        """Add the bytes written to the file since the last update to the data-section CRC."""
        pos = self.bio.tell()
        if pos == self._crc_upto:
            return
        self.bio.flush()
        with self.path.open('rb') as stream:
            stream.seek(self._crc_upto)
            self._crc = zlib.crc32(stream.read(pos - self._crc_upto), self._crc)
        self._crc_upto = pos

    def _crc_write(self, data: bytes | memoryview) -> None:
        self.bio.write(data)
        self._crc = zlib.crc32(data, self._crc)
        self._crc_upto += len(data)

    def close_chunk(self) -> None:
        """Write the pending chunk with its CRC, its message indexes, and start a new chunk."""
        self._crc_catch_up()
        pending = self.chunk
        raw = pending.bio.getbuffer()
        compressed = self.compressor(raw)  # type: ignore[arg-type]
        head = BytesIO()
        write_uint64(head, pending.message_start_time)
        write_uint64(head, pending.message_end_time)
        write_uint64(head, len(raw))
        write_uint32(head, zlib.crc32(raw))
        write_string(head, self.compression)
        write_uint64(head, len(compressed))
        chunk_start = self.bio.tell()
        self._crc_write(bytes([OP_CHUNK]) + (head.tell() + len(compressed)).to_bytes(8, 'little') + head.getvalue())
        self._crc_write(compressed)
        chunk_end = self.bio.tell()

        index = BytesIO()
        offsets: list[tuple[int, int]] = []
        for cid, msgs in pending.msgs.items():
            offsets.append((cid, chunk_end + index.tell()))
            rec = BytesIO()
            write_uint16(rec, cid)
            write_uint32(rec, len(msgs) * 16)
            rec.write(struct.pack(f'<{2 * len(msgs)}Q', *chain.from_iterable(msgs)))   # (time, offset) pairs
            write_record(index, OP_MESSAGE_INDEX, rec)   # type: ignore[arg-type]
        self._crc_write(index.getbuffer())

        rec = BytesIO()
        write_uint64(rec, pending.message_start_time)
        write_uint64(rec, pending.message_end_time)
        write_uint64(rec, chunk_start)
        write_uint64(rec, chunk_end - chunk_start)
        write_uint32(rec, len(offsets) * 10)
        for cid, offset in offsets:
            write_uint16(rec, cid)
            write_uint64(rec, offset)
        write_uint64(rec, self.bio.tell() - chunk_end)
        write_string(rec, self.compression)
        write_uint64(rec, len(compressed))
        write_uint64(rec, pending.bio.tell())
        self.chunks.append(rec)
        self.chunk = type(pending)(2**63 - 1, 0, BytesIO(), type(pending.msgs)(list))

    def close(self, version: int, metadata: str) -> None:
        """Write summary and footer (rosbags), then fill in the DataEnd and Footer CRCs.

        Args:
            version: rosbag2 version.
            metadata: Serialized rosbag2 metadata, stored in an MCAP metadata record.
        """
        if self.chunk.bio.tell():
            self.close_chunk()
        self._crc_catch_up()
        crc, upto = self._crc, self._crc_upto
        super().close(version, metadata)
        with self.path.open('r+b') as stream:
            size = stream.seek(0, os.SEEK_END)
            at = size - len(MAGIC) - FOOTER.size
            stream.seek(at)
            op, length, summary_start, _, _ = FOOTER.unpack(stream.read(FOOTER.size))
            data_end = (summary_start or at) - DATA_END.size
            stream.seek(data_end)
            if (op, length) != (OP_FOOTER, 20) or DATA_END.unpack(stream.read(DATA_END.size))[:2] != (OP_DATA_END, 4):
                return                            # not the layout this class knows: leave the CRCs 0
            stream.seek(upto)
            crc = zlib.crc32(stream.read(data_end - upto), crc)     # the rosbag2 metadata record
            stream.seek(data_end + DATA_END.size - 4)
            stream.write(crc.to_bytes(4, 'little'))
            if summary_start:
                stream.seek(summary_start)
                summary = stream.read(at + FOOTER.size - 4 - summary_start)
                stream.write(zlib.crc32(summary).to_bytes(4, 'little'))


class _Writer(Writer):
    """rosbags' rosbag2 writer with :class:`CrcMcapWriter` as its MCAP storage."""

    STORAGE_PLUGINS = {**Writer.STORAGE_PLUGINS, StoragePlugin.MCAP: CrcMcapWriter}


# --------------------------------------------------------------------------
# Writer


@dataclass
class _Topic:
    name: str
    msgtype: str
    codec: MultiArrayCodec | None
    msgdef: str | None = None
    rihs01: str | None = None
    qos: Sequence[Qos] = ()
    connection: Connection | None = None


class BagWriter:
    """Rosbag2 (version 9, MCAP storage) writer of servo-loop data.

    Use as context manager. Leaving the context with an exception still
    finalizes the bag (so data written so far stays readable) and records
    the exception under :data:`STATUS_KEY`.

    Data safety: rosbags keeps the current MCAP chunk in memory until it
    exceeds 1 MiB; the summary and ``metadata.yaml`` are written only by
    :meth:`close`, the custom_data also at :meth:`open`, to :data:`SIDECAR_FILE`.
    See :meth:`flush` for what survives a SIGKILL. Every chunk carries its CRC, and the
    closed file its data-section and summary CRCs (:class:`CrcMcapWriter`), which
    :func:`~arc_servo.bag.read_bag` and ``arc-servo bag info`` check.

    """

    def __init__(
        self,
        path: Path | str,
        topics: Mapping[str, Sequence[str]],
        *,
        custom_data: Mapping[str, str] | None = None,
        include_clock: bool = False,
    ) -> None:
        """Initialize writer, :meth:`open` (or ``with``) creates the bag.

        Args:
            path: Bag directory to create.
            topics: Float64MultiArray topics and their field names.
            custom_data: Initial custom_data entries (see :func:`make_custom_data`).
            include_clock: Also add ``/clock`` (rosgraph_msgs/msg/Clock).

        Raises:
            BagError: Path exists, or invalid custom_data.
            ContractError: Invalid field name.

        """
        self.path = Path(path)
        if self.path.exists():
            msg = f'{self.path} exists already, not overwriting.'
            raise BagError(msg)
        self._writer: Writer | None = None
        self._closed = False
        self._topics: dict[str, _Topic] = {}
        self.custom_data: dict[str, str] = {}
        for name, labels in topics.items():
            self.add_topic(name, MSGTYPE, labels=labels)
        if include_clock:
            self.add_topic(TOPIC_CLOCK, CLOCK_MSGTYPE)
        for key, value in (custom_data or {}).items():
            self.set_custom_data(key, value)
        self.custom_data.setdefault(VERSION_KEY, package_version())

    @property
    def topics(self) -> dict[str, str]:
        """Topic name -> msgtype of all added topics."""
        return {x.name: x.msgtype for x in self._topics.values()}

    def fields(self, topic: str) -> tuple[str, ...]:
        """Field names of a Float64MultiArray topic.

        Args:
            topic: Topic name.

        Returns:
            Field names.

        Raises:
            BagError: Unknown topic or no field list.

        """
        codec = self._get(topic).codec
        if codec is None:
            msg = f'{topic} has no field list.'
            raise BagError(msg)
        return codec.labels

    def open(self) -> None:
        """Create the bag directory, add all topics and write :data:`SIDECAR_FILE`.

        rosbags writes custom_data only at :meth:`close` (into ``metadata.yaml``
        and an MCAP metadata record), so a SIGKILLed writer would lose the run
        configuration. It is therefore also kept in a small JSON sidecar in the
        bag folder, complete from the start and replaced atomically (temporary
        file + rename), so a kill at any moment leaves either the old or the
        new version. A sidecar rather than an extra MCAP metadata record
        written at open: rosbags' summary (metadata index, statistics) only
        knows its own record, so an extra one would be unindexed and make the
        statistics wrong, and custom_data set later (status, recorder losses)
        could not be updated in place in an append-only file. rosbags,
        ``ros2 bag`` and the mcap tools ignore files that ``metadata.yaml``
        does not list.

        Raises:
            BagError: Path exists, bag already opened, or the sidecar cannot be written.

        """
        if self._writer is not None or self._closed:
            msg = f'{self.path} was opened already.'
            raise BagError(msg)
        try:
            writer = _Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
            writer.open()
        except (WriterError, OSError) as exc:
            msg = f'Cannot create bag {self.path}: {exc}'
            raise BagError(msg) from exc
        self._writer = writer
        for topic in self._topics.values():
            self._connect(topic)
        self._write_sidecar()

    def _write_sidecar(self) -> None:
        """Replace :data:`SIDECAR_FILE` atomically with the current custom_data and topics."""
        text = json.dumps({'custom_data': self.custom_data, 'topics': self.topics}, indent=1, sort_keys=True)
        tmp = self.path / f'.{SIDECAR_FILE}.tmp'
        try:
            tmp.write_text(text + '\n', 'utf8')
            tmp.replace(self.path / SIDECAR_FILE)
        except OSError as exc:
            msg = f'Cannot write {self.path / SIDECAR_FILE}: {exc}'
            raise BagError(msg) from exc

    def _connect(self, topic: _Topic) -> None:
        assert self._writer is not None
        try:
            if topic.msgdef is not None and topic.rihs01 is not None:
                topic.connection = self._writer.add_connection(
                    topic.name,
                    topic.msgtype,
                    msgdef=topic.msgdef,
                    rihs01=topic.rihs01,
                    offered_qos_profiles=topic.qos,
                )
            else:
                topic.connection = self._writer.add_connection(
                    topic.name,
                    topic.msgtype,
                    typestore=get_store(),
                    offered_qos_profiles=topic.qos,
                )
        except (WriterError, KeyError) as exc:
            msg = f'Cannot add topic {topic.name} ({topic.msgtype}): {exc!r}'
            raise BagError(msg) from exc

    def add_topic(
        self,
        name: str,
        msgtype: str,
        *,
        labels: Sequence[str] | None = None,
        msgdef: str | None = None,
        rihs01: str | None = None,
        offered_qos_profiles: Sequence[Qos] = (),
    ) -> None:
        """Add a topic, before or after opening.

        Args:
            name: Topic name.
            msgtype: Message type, e.g. ``'std_msgs/msg/String'``.
            labels: Field names, required to use :meth:`write` on a
                Float64MultiArray topic.
            msgdef: Message definition (ros2msg), with ``rihs01``, for types the
                rosbags typestore does not know.
            rihs01: Type hash ``RIHS01_...``.
            offered_qos_profiles: QoS profiles stored in the metadata.

        Raises:
            BagError: Topic exists, labels given for another msgtype, or the
                message type is unknown.
            ContractError: Invalid field name.

        """
        if name in self._topics:
            msg = f'Topic {name} was added already.'
            raise BagError(msg)
        if labels is not None and msgtype != MSGTYPE:
            msg = f'{name}: labels are only supported for {MSGTYPE}, not {msgtype}.'
            raise BagError(msg)
        if (msgdef is None or rihs01 is None) and msgtype not in get_store().fielddefs:
            msg = f'{name}: message type {msgtype} is unknown, pass msgdef and rihs01.'
            raise BagError(msg)
        codec = get_codec(labels) if labels is not None else None
        topic = _Topic(name, msgtype, codec, msgdef, rihs01, tuple(offered_qos_profiles))
        if self._writer is not None:
            self._connect(topic)
        self._topics[name] = topic
        if self._writer is not None:
            self._write_sidecar()

    def _get(self, topic: str) -> _Topic:
        try:
            return self._topics[topic]
        except KeyError:
            msg = f'Unknown topic {topic}; add it with add_topic() first.'
            raise BagError(msg) from None

    def _store(self, topic: _Topic, t_ns: int, data: bytes | memoryview) -> None:
        if self._writer is None or topic.connection is None:
            msg = f'Bag {self.path} is not open.'
            raise BagError(msg)
        t_ns = operator.index(t_ns)
        if not 0 <= t_ns < 2**63:
            msg = f'{topic.name}: timestamp {t_ns} ns out of range.'
            raise BagError(msg)
        self._writer.write(topic.connection, t_ns, data)

    def write(
        self,
        topic: str,
        t_ns: int,
        values: Sequence[float] | NDArray[np.floating],
    ) -> None:
        """Encode and write one Float64MultiArray message.

        Args:
            topic: Topic name, added with field names.
            t_ns: Log timestamp (ns).
            values: One value per field.

        Raises:
            BagError: Unknown topic, topic without field names, or bag not open.
            ContractError: Number of values does not match the fields.

        """
        entry = self._get(topic)
        if entry.codec is None:
            msg = f'{topic} has no field list, use write_raw().'
            raise BagError(msg)
        self._store(entry, t_ns, entry.codec.encode(values, topic))

    def write_raw(self, topic: str, t_ns: int, data: bytes | memoryview) -> None:
        """Write an already serialized message unchanged.

        Args:
            topic: Topic name.
            t_ns: Log timestamp (ns).
            data: CDR bytes, e.g. as received by rclpy with ``raw=True``.

        Raises:
            BagError: Unknown topic or bag not open.

        """
        self._store(self._get(topic), t_ns, data)

    def write_clock(self, t_ns: int, clock_ns: int) -> None:
        """Write a ``/clock`` message.

        Args:
            t_ns: Log timestamp (ns).
            clock_ns: Clock value (ns).

        Raises:
            BagError: ``/clock`` not added or bag not open.

        """
        self._store(self._get(TOPIC_CLOCK), t_ns, encode_clock(clock_ns))

    def set_custom_data(self, key: str, value: str) -> None:
        """Set a custom_data entry, stored in the metadata on :meth:`close` (and in :data:`SIDECAR_FILE` now).

        Args:
            key: Key.
            value: String value.

        Raises:
            BagError: Value is not a string.

        """
        if not isinstance(key, str) or not isinstance(value, str):
            msg = f'custom_data key and value must be strings, got {key!r}: {value!r}.'
            raise BagError(msg)
        self.custom_data[key] = value
        if self._writer is not None:
            self._write_sidecar()

    def flush(self, *, fsync: bool = False) -> None:
        """Push all messages written so far into the MCAP file.

        Closes the pending MCAP chunk (rosbags buffers up to 1 MiB per chunk in
        memory) and flushes the file buffer. After ``flush()`` returns, a
        SIGKILL loses only messages written after it: flushed chunks are
        complete records in the file. The killed bag has no MCAP summary,
        footer or ``metadata.yaml`` though (the custom_data is in
        :data:`SIDECAR_FILE`), so it must be read linearly, e.g. with
        ``read_with_mcap(path, allow_truncated=True)``, or be repaired with
        ``arc-servo bag repair`` (:func:`arc_servo.bag.repair.repair_bag`). Without
        ``flush()``, a SIGKILL loses up to the last ~1 MiB of messages. ``fsync=True`` also survives an OS
        crash or power loss. Each flush adds a chunk (~100 bytes overhead on
        disk and of index in memory), so flush periodically (e.g. every
        second), not after each message.

        Args:
            fsync: Also fsync the file.

        Raises:
            BagError: Bag not open, or the rosbags storage does not support it.

        """
        storage = self._writer.storage if self._writer is not None else None
        if storage is None:
            msg = f'Bag {self.path} is not open.'
            raise BagError(msg)
        chunk = getattr(storage, 'chunk', None)
        bio = getattr(storage, 'bio', None)
        if chunk is None or bio is None or not hasattr(storage, 'close_chunk'):
            msg = 'flush() is not supported by the installed rosbags MCAP writer.'  # pragma: no cover
            raise BagError(msg)  # pragma: no cover
        if chunk.msgs:
            storage.close_chunk()
        bio.flush()
        if fsync:
            os.fsync(bio.fileno())

    def close(self, *, status: str = 'complete') -> None:
        """Write index, custom_data and metadata.yaml, and close the bag.

        Args:
            status: Value stored under :data:`STATUS_KEY`.

        Raises:
            BagError: Bag not open.

        """
        writer, self._writer = self._writer, None
        if writer is None:
            msg = f'Bag {self.path} is not open.'
            raise BagError(msg)
        self._closed = True
        self.custom_data[STATUS_KEY] = status
        for key, value in self.custom_data.items():
            writer.set_custom_data(key, value)
        try:
            writer.close()
        except (WriterError, OSError) as exc:
            msg = f'Cannot finalize bag {self.path}: {exc}'
            raise BagError(msg) from exc
        self._write_sidecar()

    def __enter__(self) -> Self:
        """Open the bag."""
        self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc_val: BaseException | None,
        exc_tb: TracebackType | None,
    ) -> Literal[False]:
        """Close the bag, also after an exception."""
        if self._writer is not None:
            status = 'complete' if exc_val is None else f'aborted: {exc_val!r}'
            self.close(status=status)
        return False


