"""CDR encoding of ``Float64MultiArray`` and ``rosgraph_msgs/Clock`` with :mod:`struct`.

The bytes before ``data`` only depend on the field labels, so they are built once
per label list. The result is byte-identical to the rosbags typestore
serializer, and to rclpy's ``serialize_message`` except for alignment padding
bytes, which rclpy (Fast CDR) leaves uninitialized while we write zeros.
"""

from __future__ import annotations

import operator
import struct
from dataclasses import dataclass, field
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np
from rosbags.serde import SerdeError
from rosbags.typesys import Stores, get_typestore

from ..contract import MSGTYPE, join_labels, parse_labels
from ..errors import BagError, ContractError

if TYPE_CHECKING:
    from collections.abc import Sequence

    from numpy.typing import NDArray
    from rosbags.typesys.store import Typestore

__all__ = [
    'CDR_LE', 'MultiArrayCodec', 'decode_multiarray', 'encode_clock', 'encode_float64', 'encode_multiarray',
    'get_codec', 'get_store',
]


CDR_LE = b'\x00\x01\x00\x00'
"""CDR encapsulation header, little endian."""

_U32 = struct.Struct('<I')
_U32X2 = struct.Struct('<II')
_U32X4 = struct.Struct('<IIII')
_CLOCK = struct.Struct('<4siI')
_FLOAT64 = struct.Struct('<4sd')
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
    """Return the codec of a label list: :meth:`MultiArrayCodec.build`'s, built once per list (same errors)."""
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


def encode_float64(value: float) -> bytes:
    """Serialize a std_msgs/msg/Float64 (the progress topics).

    Args:
        value: The data.

    Returns:
        CDR bytes (the double follows the header at offset 0: no padding).
    """
    return _FLOAT64.pack(CDR_LE, value)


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


