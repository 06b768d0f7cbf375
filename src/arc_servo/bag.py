"""Rosbag2 (MCAP) writing and reading of servo-loop data, without rclpy.

Bags are rosbag2 version 9 directories with one MCAP file, written with
:mod:`rosbags`. They can be played with ``ros2 bag play`` and read with the
``mcap`` library. Servo topics follow :mod:`arc_servo.contract`.

The run configuration is stored in the bag's ``custom_data`` (see
:func:`make_custom_data`) under :data:`CONFIG_KEY` as a JSON string, next to
:data:`VERSION_KEY` and :data:`SOURCE_KEY`.

CDR encoding of ``Float64MultiArray`` is done here with :mod:`struct`: the
bytes before ``data`` only depend on the field labels, so they are built once
per label list. The result is byte-identical to the rosbags typestore
serializer, and to rclpy's ``serialize_message`` except for alignment padding
bytes, which rclpy (Fast CDR) leaves uninitialized while we write zeros.

"""

from __future__ import annotations

import importlib
import json
import operator
import os
import struct
from collections import defaultdict
from dataclasses import dataclass, field
from functools import lru_cache
from importlib import metadata
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from rosbags.rosbag2 import Reader, ReaderError, StoragePlugin, Writer, WriterError
from rosbags.serde import SerdeError
from rosbags.typesys import Stores, get_typestore

from .contract import CLOCK_MSGTYPE, MSGTYPE, TOPIC_CLOCK, join_labels, parse_labels
from .errors import BagError, ContractError

if TYPE_CHECKING:
    from collections.abc import Iterable, Mapping, Sequence
    from types import TracebackType
    from typing import Any, Literal, Self

    from numpy.typing import NDArray
    from rosbags.interfaces import Connection, Qos
    from rosbags.typesys.store import Typestore

CONFIG_KEY = 'arc_servo.config'
"""custom_data key of the run configuration (JSON string)."""

VERSION_KEY = 'arc_servo.version'
"""custom_data key of the arc_servo version that wrote the bag."""

SOURCE_KEY = 'arc_servo.source'
"""custom_data key of the producer, e.g. ``'simulate'`` or ``'node_graph'``."""

STATUS_KEY = 'arc_servo.status'
"""custom_data key set by :class:`BagWriter`: ``'complete'`` or ``'aborted: ...'``."""

SIDECAR_FILE = 'arc_servo_custom_data.json'
"""File in the bag folder with the custom_data and topics, written by :class:`BagWriter` at open.

JSON ``{"custom_data": {key: value}, "topics": {name: msgtype}}``, replaced atomically
whenever it changes (open, :meth:`BagWriter.set_custom_data`, :meth:`BagWriter.add_topic`,
close). See :meth:`BagWriter.open` for why it exists; :mod:`arc_servo.repair` reads it.
"""

CDR_LE = b'\x00\x01\x00\x00'
"""CDR encapsulation header, little endian."""

_U32 = struct.Struct('<I')
_U32X2 = struct.Struct('<II')
_U32X4 = struct.Struct('<IIII')
_CLOCK = struct.Struct('<4siI')
_NS = 1_000_000_000


@lru_cache(maxsize=1)
def get_store() -> Typestore:
    """Return the (cached) rosbags typestore used for all bags.

    ``Stores.ROS2_KILTED`` if the installed rosbags has it, else the newest
    ROS 2 store.

    Returns:
        Typestore.

    """
    store = getattr(Stores, 'ROS2_KILTED', None)
    if store is None:  # pragma: no cover - depends on rosbags version
        store = [x for x in Stores if x.name.startswith('ROS2_')][-1]
    return get_typestore(store)


def _package_version() -> str:
    try:
        return metadata.version('arc-servo')
    except metadata.PackageNotFoundError:
        package = importlib.import_module(__package__ or 'arc_servo')
        return str(getattr(package, '__version__', '0+unknown'))


def _json_default(obj: object) -> object:
    if isinstance(obj, np.generic | np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    msg = f'Object of type {type(obj).__name__} is not JSON serializable.'
    raise TypeError(msg)


def make_custom_data(
    config: Mapping[str, Any],
    *,
    source: str,
    version: str | None = None,
) -> dict[str, str]:
    """Build the arc_servo custom_data entries of a bag.

    Args:
        config: Run configuration, JSON serializable (numpy scalars and arrays
            are converted to lists).
        source: Producer of the bag, e.g. ``'simulate'`` or ``'node_graph'``.
        version: arc_servo version, defaults to the installed one.

    Returns:
        Mapping with :data:`CONFIG_KEY`, :data:`VERSION_KEY`, :data:`SOURCE_KEY`.

    Raises:
        BagError: config is not JSON serializable.

    """
    try:
        text = json.dumps(dict(config), sort_keys=True, default=_json_default)
    except (TypeError, ValueError) as exc:
        msg = f'Run configuration is not JSON serializable: {exc}'
        raise BagError(msg) from exc
    return {
        CONFIG_KEY: text,
        VERSION_KEY: version if version is not None else _package_version(),
        SOURCE_KEY: source,
    }


# --------------------------------------------------------------------------
# CDR codec


@dataclass(frozen=True)
class MultiArrayCodec:
    """Fixed-layout CDR codec of a Float64MultiArray with one dimension.

    Build it with :func:`get_codec`, which caches one instance per label list.

    Attributes:
        labels: Field names.
        prefix: Bytes of a message before the float64 data.
        size: Total message length in bytes.
        check: Offsets of the non-padding bytes of ``prefix``; padding bytes are
            not compared when decoding, since rclpy leaves them uninitialized.

    """

    labels: tuple[str, ...]
    prefix: bytes
    size: int
    check: NDArray[np.intp]
    packer: struct.Struct = field(repr=False)

    @classmethod
    def build(cls, labels: Sequence[str]) -> MultiArrayCodec:
        """Build a codec; prefer the cached :func:`get_codec`.

        Args:
            labels: Field names.

        Returns:
            Codec.

        Raises:
            ContractError: Invalid field name.

        """
        labels = tuple(labels)
        count = len(labels)
        label = join_labels(labels).encode()
        keep: list[tuple[int, int]] = []
        parts = [CDR_LE, _U32X2.pack(1, len(label) + 1), label, b'\x00']
        keep.append((0, 13 + len(label)))
        pos = 9 + len(label)  # offsets relative to the end of the CDR header
        pad = -pos % 4
        parts.append(b'\x00' * pad)
        pos += pad
        parts.append(_U32X4.pack(count, count, 0, count))
        keep.append((4 + pos, 4 + pos + 16))
        pos += 16
        # rosbags omits the float64 alignment for an empty sequence, Fast CDR
        # (rclpy) adds it; follow rosbags so empty arrays match its serializer.
        if count:
            pad = -pos % 8
            parts.append(b'\x00' * pad)
            pos += pad
        prefix = b''.join(parts)
        check = np.concatenate([np.arange(a, b) for a, b in keep]).astype(np.intp)
        return cls(labels, prefix, len(prefix) + 8 * count, check, struct.Struct(f'<{count}d'))

    def encode(self, values: Sequence[float] | NDArray[np.floating], topic: str = '') -> bytes:
        """Serialize one message.

        Args:
            values: One value per field.
            topic: Topic name for the error message.

        Returns:
            CDR bytes.

        Raises:
            ContractError: Number of values does not match the fields.

        """
        if isinstance(values, np.ndarray):
            if values.shape != (len(self.labels),):
                self._mismatch(values.shape, topic)
            return self.prefix + values.astype('<f8', copy=False).tobytes()
        if not isinstance(values, list | tuple):
            values = tuple(values)
        if len(values) != len(self.labels):
            self._mismatch(len(values), topic)
        try:
            return self.prefix + self.packer.pack(*values)
        except struct.error as exc:
            msg = f'{topic or "message"}: values must be numbers: {exc}'
            raise ContractError(msg) from exc

    def _mismatch(self, got: object, topic: str) -> None:
        msg = (
            f'{topic or "message"}: {len(self.labels)} values expected for fields '
            f'{",".join(self.labels)!r}, got {got}.'
        )
        raise ContractError(msg)

    def decode_many(self, raws: Sequence[bytes]) -> NDArray[np.float64] | None:
        """Decode many messages of this layout at once.

        Args:
            raws: Serialized messages.

        Returns:
            (N, k) float64 array, or None if any message has another layout.

        """
        if any(len(x) != self.size for x in raws):
            return None
        buf = np.frombuffer(b''.join(raws), np.uint8).reshape(len(raws), self.size)
        expect = np.frombuffer(self.prefix, np.uint8)[self.check]
        if not (buf[:, self.check] == expect).all():
            return None
        return np.ascontiguousarray(buf[:, len(self.prefix) :]).view('<f8').astype(np.float64, copy=False)


@lru_cache(maxsize=1024)
def _cached_codec(labels: tuple[str, ...]) -> MultiArrayCodec:
    return MultiArrayCodec.build(labels)


def get_codec(labels: Sequence[str]) -> MultiArrayCodec:
    """Return the cached codec of a label list.

    Args:
        labels: Field names.

    Returns:
        Codec.

    Raises:
        ContractError: Invalid field name.

    """
    return _cached_codec(tuple(labels))


def encode_multiarray(
    labels: Sequence[str],
    values: Sequence[float] | NDArray[np.floating],
) -> bytes:
    """Serialize a Float64MultiArray per the topic contract.

    Args:
        labels: Field names, stored comma-separated in ``layout.dim[0].label``.
        values: One value per field.

    Returns:
        CDR bytes (little endian), as rclpy's ``serialize_message`` gives.

    Raises:
        ContractError: Invalid field name or wrong number of values.

    """
    return get_codec(labels).encode(values)


def _decode_fast(raw: bytes | memoryview) -> tuple[str, NDArray[np.float64]] | None:
    """Decode a little-endian one-dimension message with struct, else None."""
    if len(raw) < 12 or bytes(raw[:4]) != CDR_LE:
        return None
    ndim, slen = _U32X2.unpack_from(raw, 4)
    if ndim != 1 or slen < 1:
        return None
    pos = 8 + slen  # relative to body
    if 4 + pos + 16 > len(raw):
        return None
    label = bytes(raw[12 : 12 + slen - 1]).decode()
    pos += -pos % 4
    (count,) = _U32.unpack_from(raw, 4 + pos + 12)
    pos += 16
    if count:
        pos += -pos % 8
    end = 4 + pos + 8 * count
    if not 0 <= len(raw) - end < 8:
        return None
    return label, np.frombuffer(raw, '<f8', count, 4 + pos).astype(np.float64)


def decode_multiarray(raw: bytes | memoryview) -> tuple[tuple[str, ...], NDArray[np.float64]]:
    """Deserialize a Float64MultiArray.

    Args:
        raw: CDR bytes.

    Returns:
        Field names parsed from ``layout.dim[0].label`` (empty if there is no
        dimension) and the data as float64 array.

    Raises:
        BagError: Bytes are no valid Float64MultiArray.
        ContractError: Label contains an empty field name.

    """
    try:
        fast = _decode_fast(raw)
    except (struct.error, UnicodeDecodeError):
        fast = None
    if fast is not None:
        label, data = fast
    else:
        try:
            msg = get_store().deserialize_cdr(raw, MSGTYPE)
        except SerdeError as exc:
            text = f'Cannot decode {MSGTYPE}: {exc}'
            raise BagError(text) from exc
        dims = msg.layout.dim  # type: ignore[attr-defined]
        label = dims[0].label if dims else ''
        data = np.asarray(msg.data, dtype=np.float64)  # type: ignore[attr-defined]
    return parse_labels(label), data


def encode_clock(clock_ns: int) -> bytes:
    """Serialize a rosgraph_msgs/msg/Clock.

    Args:
        clock_ns: Clock value in nanoseconds.

    Returns:
        CDR bytes.

    Raises:
        BagError: Value does not fit builtin_interfaces/Time.

    """
    sec, nanosec = divmod(operator.index(clock_ns), _NS)
    try:
        return _CLOCK.pack(CDR_LE, sec, nanosec)
    except struct.error as exc:
        msg = f'Clock value {clock_ns} ns out of range: {exc}'
        raise BagError(msg) from exc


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
    See :meth:`flush` for what survives a SIGKILL.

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
        self.custom_data.setdefault(VERSION_KEY, _package_version())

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
            writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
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
        ``arc-servo bag repair`` (:func:`arc_servo.repair.repair_bag`). Without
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


# --------------------------------------------------------------------------
# Reader


@dataclass(frozen=True)
class TopicSeries:
    """Messages of one Float64MultiArray topic.

    Attributes:
        fields: Field names.
        log_time_ns: (N,) int64 log timestamps.
        data: (N, k) float64 values, one column per field.

    """

    fields: tuple[str, ...]
    log_time_ns: NDArray[np.int64]
    data: NDArray[np.float64]

    def __len__(self) -> int:
        """Number of messages."""
        return len(self.log_time_ns)

    def __getitem__(self, name: str) -> NDArray[np.float64]:
        """Column of a field.

        Args:
            name: Field name.

        Returns:
            (N,) float64 array.

        Raises:
            KeyError: Unknown field.

        """
        try:
            return self.data[:, self.fields.index(name)]
        except ValueError:
            msg = f'No field {name!r}; fields are {self.fields}.'
            raise KeyError(msg) from None

    def sorted_by(self, name: str) -> TopicSeries:
        """The same messages ordered by a field (e.g. ``t``) instead of by log time.

        A reliable transport repairs a lost sample by sending it again, so it can be logged
        after newer ones; analysis orders by the time the sample describes.
        """
        order = np.argsort(self[name], kind='stable')
        return TopicSeries(self.fields, self.log_time_ns[order], self.data[order])


@dataclass(frozen=True)
class BagData:
    """Contents of a bag.

    Attributes:
        path: Bag path.
        custom_data: custom_data of the bag metadata.
        config: Parsed run configuration (:data:`CONFIG_KEY`), if present.
        topics: Float64MultiArray topics.
        message_counts: Message count of every topic, of any msgtype.
        msgtypes: Message type of every topic.

    """

    path: Path
    custom_data: dict[str, str]
    config: dict[str, Any] | None
    topics: dict[str, TopicSeries]
    message_counts: dict[str, int]
    msgtypes: dict[str, str]

    def __getitem__(self, topic: str) -> TopicSeries:
        """Series of a topic.

        Args:
            topic: Topic name.

        Returns:
            Series.

        Raises:
            KeyError: Topic not in bag (or filtered out).

        """
        try:
            return self.topics[topic]
        except KeyError:
            msg = f'No Float64MultiArray topic {topic!r}; topics are {sorted(self.topics)}.'
            raise KeyError(msg) from None


def _series(topic: str, stamps: list[int], raws: list[bytes]) -> TopicSeries:
    log_time = np.asarray(stamps, dtype=np.int64)
    if not raws:
        return TopicSeries((), log_time, np.empty((0, 0), dtype=np.float64))
    labels, _ = decode_multiarray(raws[0])
    data = None
    try:
        data = get_codec(labels).decode_many(raws)
    except ContractError:
        pass
    if data is None:
        rows = []
        for i, raw in enumerate(raws):
            row_labels, row = decode_multiarray(raw)
            if row_labels != labels:
                msg = f'{topic}: message {i} has fields {row_labels}, first message {labels}.'
                raise BagError(msg)
            if len(row) != len(labels):
                msg = f'{topic}: message {i} has {len(row)} values for fields {labels}.'
                raise BagError(msg)
            rows.append(row)
        data = np.stack(rows).reshape(len(raws), len(labels))
    return TopicSeries(labels, log_time, data)


def read_bag(path: Path | str, *, topics: Iterable[str] | None = None) -> BagData:
    """Read a bag written by :class:`BagWriter` or ``ros2 bag record``.

    Only Float64MultiArray topics are decoded; other topics are only counted.

    Args:
        path: Bag directory (or a single .mcap/.db3 file, without custom_data).
        topics: Decode only these topics.

    Returns:
        Bag contents.

    Raises:
        BagError: Path missing, not a bag, or messages not decodable.

    """
    path = Path(path)
    if not path.exists():
        msg = f'{path} does not exist.'
        raise BagError(msg)
    if path.is_dir() and not (path / 'metadata.yaml').exists():
        hint = ''
        if any(path.glob('*.mcap')):
            hint = (
                ' It has an .mcap file: probably a recording that was not closed; '
                'repair it with `arc-servo bag repair DIR`, or read it with '
                'read_with_mcap(path, allow_truncated=True).'
            )
        msg = f'{path} is not a rosbag2 directory (no metadata.yaml).{hint}'
        raise BagError(msg)
    wanted = set(topics) if topics is not None else None
    try:
        with Reader(path) as reader:
            meta = getattr(reader.storage, 'metadata', None)
            custom = dict(getattr(meta, 'custom', None) or {})
            counts: dict[str, int] = defaultdict(int)
            msgtypes: dict[str, str] = {}
            for conn in reader.connections:
                counts[conn.topic] += conn.msgcount
                msgtypes[conn.topic] = conn.msgtype
            selected = [
                x
                for x in reader.connections
                if x.msgtype == MSGTYPE and (wanted is None or x.topic in wanted)
            ]
            stamps: dict[str, list[int]] = {x.topic: [] for x in selected}
            raws: dict[str, list[bytes]] = {x.topic: [] for x in selected}
            if selected:
                for conn, stamp, raw in reader.messages(connections=selected):
                    stamps[conn.topic].append(stamp)
                    raws[conn.topic].append(raw)
    except (ReaderError, OSError, KeyError, ValueError) as exc:
        msg = f'Cannot read bag {path}: {exc}'
        raise BagError(msg) from exc

    try:
        series = {name: _series(name, stamps[name], raws[name]) for name in sorted(stamps)}
    except ContractError as exc:
        msg = f'Cannot decode {path}: {exc}'
        raise BagError(msg) from exc
    config = None
    if CONFIG_KEY in custom:
        try:
            config = json.loads(custom[CONFIG_KEY])
        except json.JSONDecodeError as exc:
            msg = f'{path}: custom_data {CONFIG_KEY} is no valid JSON: {exc}'
            raise BagError(msg) from exc
    return BagData(path, custom, config, series, dict(counts), msgtypes)


def read_with_mcap(path: Path | str, *, allow_truncated: bool = False) -> dict[str, int]:
    """Decode every message with the ``mcap`` library and count per topic.

    Independent of rosbags, to check bags are readable by other tools.

    Args:
        path: Bag directory or .mcap file.
        allow_truncated: Read linearly and stop at the end of the last complete
            record, for files of a writer that was killed (no summary/footer).

    Returns:
        Topic name -> number of decoded messages.

    Raises:
        BagError: No .mcap file, or a message cannot be read or decoded.

    """
    from mcap.exceptions import EndOfFile, McapError  # noqa: PLC0415
    from mcap.reader import NonSeekingReader, make_reader  # noqa: PLC0415
    from mcap_ros2.decoder import DecoderFactory  # noqa: PLC0415

    path = Path(path)
    files = sorted(path.glob('*.mcap')) if path.is_dir() else [path]
    if not files or not all(x.is_file() for x in files):
        msg = f'No .mcap file in {path}.'
        raise BagError(msg)
    counts: dict[str, int] = defaultdict(int)
    for file in files:
        with file.open('rb') as stream:
            factories = [DecoderFactory()]
            reader = (
                NonSeekingReader(stream, decoder_factories=factories)
                if allow_truncated
                else make_reader(stream, decoder_factories=factories)
            )
            try:
                for _, channel, _, decoded in reader.iter_decoded_messages(log_time_order=False):
                    if decoded is None:  # pragma: no cover - decoders return objects
                        msg = f'{file}: message on {channel.topic} not decoded.'
                        raise BagError(msg)
                    counts[channel.topic] += 1
            except EndOfFile as exc:
                if not allow_truncated:
                    msg = f'{file} ends early (unfinished recording? try allow_truncated=True)'
                    raise BagError(msg) from exc
            except (McapError, ValueError, struct.error) as exc:
                hint = '' if allow_truncated else ' (unfinished recording? try allow_truncated=True)'
                msg = f'Cannot read {file} with the mcap library{hint}: {exc!r}'
                raise BagError(msg) from exc
    return dict(counts)
