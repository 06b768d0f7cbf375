"""The servo serial protocol, version 1: framing, CRC, scaling, stream parser.

A host (the ROS ``servo_driver`` node) and a drive (a real one, or
:class:`arc_servo.hardware.device.VirtualServo`) exchange binary frames over a byte stream
(UART, RS-485, USB-CDC, a pseudo-terminal)::

    0xA5 0x5A | LEN u8 | TYPE u8 | SEQ u16 | PAYLOAD (LEN bytes) | CRC u16

All integers are little-endian. The CRC is CRC-16/CCITT-FALSE (poly 0x1021, init
0xFFFF, no reflection, xorout 0; check value ``crc16(b'123456789') == 0x29B1``) over
LEN..PAYLOAD, i.e. everything after the two sync bytes and before the CRC. SEQ counts
the frames of one sender (all types share the counter) and wraps at 65536.

Frame types (payloads, see docs/protocol.md):

* STATE 0x01, drive → host: ``t_us u64 | flags u16 | n u8 | n × x_i i32 | u_applied i32``
* COMMAND 0x02, host → drive: ``t_state_us u64 | u i32``
* HELLO 0x03, drive → host: ``version u8 | n u8 | period_us u32 | (n+1) × scale f64``
* INFO_REQUEST 0x04, host → drive: empty

Physical values travel as integer counts, value = counts × scale
(:class:`ProtocolSpec`); conversion rounds to nearest and saturates to the i32 range.
"""

from __future__ import annotations

import binascii
import enum
import math
import struct
from dataclasses import dataclass, field
from typing import Sequence

from ..errors import ProtocolError

__all__ = [
    'COMMAND_PAYLOAD_SIZE', 'FLAG_LIMITED', 'FLAG_RANGE', 'FLAG_RESET', 'FLAG_WATCHDOG', 'HEADER_SIZE', 'I32_MAX',
    'I32_MIN', 'MAX_PAYLOAD', 'OVERHEAD', 'PROTOCOL_VERSION', 'SEQ_MOD', 'SYNC', 'TYPE_COMMAND', 'TYPE_HELLO',
    'TYPE_INFO_REQUEST', 'TYPE_NAMES', 'TYPE_STATE', 'U64_MAX', 'CommandFrame', 'Frame', 'FrameParser', 'HelloFrame',
    'ProtocolSpec', 'SeqTracker', 'StateFlag', 'StateFrame', 'check_hello', 'crc16', 'decode_command', 'decode_hello',
    'decode_state', 'encode_command', 'encode_frame', 'encode_hello', 'encode_info_request', 'encode_state',
    'from_counts', 'hello_payload_size', 'max_order', 'next_seq', 'state_payload_size', 'to_counts',
]

PROTOCOL_VERSION = 1
SYNC = b'\xA5\x5A'
MAX_PAYLOAD = 200
"""Largest LEN a parser accepts (a larger LEN byte is garbage, not a frame)."""
HEADER_SIZE = 6          # sync (2) + LEN + TYPE + SEQ (2)
OVERHEAD = HEADER_SIZE + 2   # + CRC
SEQ_MOD = 1 << 16
I32_MIN = -(1 << 31)
I32_MAX = (1 << 31) - 1
U64_MAX = (1 << 64) - 1

TYPE_STATE = 0x01
TYPE_COMMAND = 0x02
TYPE_HELLO = 0x03
TYPE_INFO_REQUEST = 0x04
TYPE_NAMES = {TYPE_STATE: 'STATE', TYPE_COMMAND: 'COMMAND', TYPE_HELLO: 'HELLO',
              TYPE_INFO_REQUEST: 'INFO_REQUEST'}


class StateFlag(enum.IntFlag):
    """Bits of the ``flags`` field of a STATE frame.

    Attributes:
        WATCHDOG: No valid COMMAND for the watchdog time: the drive applies its safe command.
        LIMITED: The applied u was clamped at the drive's limit.
        RESET: The drive started recently (set until its first valid COMMAND is latched).
        RANGE: A value of this frame saturated the i32 range of its field.
    """

    WATCHDOG = 0x0001
    LIMITED = 0x0002
    RESET = 0x0004
    RANGE = 0x0008


FLAG_WATCHDOG = int(StateFlag.WATCHDOG)
FLAG_LIMITED = int(StateFlag.LIMITED)
FLAG_RESET = int(StateFlag.RESET)
FLAG_RANGE = int(StateFlag.RANGE)

_HDR = struct.Struct('<BBH')          # LEN, TYPE, SEQ
_CRC = struct.Struct('<H')
_STATE_HEAD = struct.Struct('<QHB')   # t_us, flags, n
_COMMAND = struct.Struct('<Qi')       # t_state_us, u
_HELLO_HEAD = struct.Struct('<BBI')   # version, n, period_us


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE of ``data``.

    Args:
        data: The bytes (for a frame: LEN..PAYLOAD).

    Returns:
        The CRC, 0 … 0xFFFF (``crc16(b'123456789') == 0x29B1``).
    """
    # binascii.crc_hqx is the non-reflected poly-0x1021 CRC with a given init, xorout 0.
    return binascii.crc_hqx(data, 0xFFFF)


def next_seq(seq: int) -> int:
    """The SEQ after ``seq`` (wraps at 65536)."""
    return (seq + 1) % SEQ_MOD


# --------------------------------------------------------------------------
# scaling


def to_counts(value: float, scale: float) -> tuple[int, bool]:
    """Convert a physical value to i32 counts: round to nearest, saturate.

    Args:
        value: The value (units of the plant's state or input).
        scale: Value of one count (> 0).

    Returns:
        ``(counts, saturated)``; ``saturated`` is True when the value was outside the i32
        range and was clamped (the caller sets :attr:`StateFlag.RANGE`).

    Raises:
        ProtocolError: ``value`` is NaN or infinite, or not a number.
    """
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ProtocolError(f'expected a number, got {value!r}') from None
    if not math.isfinite(v):
        raise ProtocolError(f'cannot encode a non-finite value ({v})')
    q = v / scale
    if not math.isfinite(q):          # a huge finite value over a tiny scale
        return (I32_MAX, True) if q > 0 else (I32_MIN, True)
    c = round(q)                      # nearest (ties to even)
    if c > I32_MAX:
        return I32_MAX, True
    if c < I32_MIN:
        return I32_MIN, True
    return int(c), False


def from_counts(counts: int, scale: float) -> float:
    """Physical value of ``counts`` (counts × scale)."""
    return counts * scale


@dataclass(frozen=True)
class ProtocolSpec:
    """Scaling of the values in the frames; host and drive must agree (HELLO carries it).

    Attributes:
        n: Plant order: number of state components in a STATE frame (1 … 23).
        x_scale: Value of one count of each state component x_1 … x_n (> 0).
        u_scale: Value of one count of the input u (> 0).

    Raises:
        ProtocolError: n out of range, wrong number of scales, a scale not finite or ≤ 0.
    """

    n: int
    x_scale: tuple[float, ...]
    u_scale: float

    def __post_init__(self) -> None:
        if isinstance(self.n, bool) or not isinstance(self.n, int) or not 1 <= self.n <= max_order():
            raise ProtocolError(f'n must be an integer in 1 … {max_order()}, got {self.n!r}')
        xs = tuple(float(s) for s in self.x_scale)
        if len(xs) != self.n:
            raise ProtocolError(f'need {self.n} x scales, got {len(xs)}')
        object.__setattr__(self, 'x_scale', xs)
        object.__setattr__(self, 'u_scale', float(self.u_scale))
        for s in (*xs, self.u_scale):
            if not (math.isfinite(s) and s > 0):
                raise ProtocolError(f'scales must be finite and > 0, got {s!r}')

    @classmethod
    def default(cls, n: int) -> ProtocolSpec:
        """Default scaling: x_scale = (1e-6, 1e-5, 1e-4, …), u_scale = 1e-4.

        Position in 1e-6 units (±2147 units), velocity in 1e-5 (±21474 units/s), each
        higher derivative ten times coarser; u in 1e-4 (±214748).

        Args:
            n: Plant order.

        Returns:
            The spec.
        """
        if isinstance(n, bool) or not isinstance(n, int):
            raise ProtocolError(f'n must be an integer, got {n!r}')
        return cls(n, tuple(float(f'1e{i - 6}') for i in range(n)), 1e-4)

    @classmethod
    def from_hello(cls, hello: HelloFrame) -> ProtocolSpec:
        """The spec a drive announces in its HELLO."""
        return cls(hello.n, hello.x_scale, hello.u_scale)

    def x_to_counts(self, x: Sequence[float]) -> tuple[tuple[int, ...], bool]:
        """State to counts.

        Args:
            x: n values.

        Returns:
            ``(counts, saturated)``.

        Raises:
            ProtocolError: Wrong length, NaN or infinite values.
        """
        if len(x) != self.n:
            raise ProtocolError(f'expected {self.n} state values, got {len(x)}')
        out, sat = [], False
        for v, s in zip(x, self.x_scale, strict=True):
            c, si = to_counts(v, s)
            out.append(c)
            sat = sat or si
        return tuple(out), sat

    def u_to_counts(self, u: float) -> tuple[int, bool]:
        """Input to counts; ``(counts, saturated)``; ProtocolError on NaN/inf."""
        return to_counts(u, self.u_scale)


def max_order() -> int:
    """Largest n whose HELLO (the longest payload, 14 + 8 n bytes) fits MAX_PAYLOAD."""
    return (MAX_PAYLOAD - 14) // 8


def state_payload_size(n: int) -> int:
    """Payload bytes of a STATE frame of order n."""
    return _STATE_HEAD.size + 4 * n + 4


def hello_payload_size(n: int) -> int:
    """Payload bytes of a HELLO frame of order n."""
    return _HELLO_HEAD.size + 8 * (n + 1)


COMMAND_PAYLOAD_SIZE = _COMMAND.size


# --------------------------------------------------------------------------
# frames


@dataclass(frozen=True)
class Frame:
    """A frame whose CRC checked out, payload not yet interpreted.

    Attributes:
        type: TYPE byte.
        seq: SEQ of the sender.
        payload: PAYLOAD bytes.
    """

    type: int
    seq: int
    payload: bytes


@dataclass(frozen=True)
class StateFrame:
    """A decoded STATE frame.

    Attributes:
        seq: SEQ.
        t_us: Drive clock (µs since the drive started) when x was sampled.
        flags: :class:`StateFlag` bits.
        x: Measured state, physical units.
        u_applied: The input the drive applies from t_us on, physical units.
    """

    seq: int
    t_us: int
    flags: int
    x: tuple[float, ...]
    u_applied: float

    def has(self, flag: int) -> bool:
        """Whether ``flag`` (a :class:`StateFlag`) is set."""
        return bool(self.flags & flag)


@dataclass(frozen=True)
class CommandFrame:
    """A decoded COMMAND frame.

    Attributes:
        seq: SEQ.
        t_state_us: t_us of the STATE this command answers.
        u: Commanded input, physical units.
    """

    seq: int
    t_state_us: int
    u: float


@dataclass(frozen=True)
class HelloFrame:
    """A decoded HELLO frame: what the drive is configured for.

    Attributes:
        version: Protocol version (1).
        n: Plant order.
        period_us: Drive cycle (one STATE per period), µs.
        x_scale: Scales of x_1 … x_n.
        u_scale: Scale of u.
        seq: SEQ of the frame.
    """

    version: int
    n: int
    period_us: int
    x_scale: tuple[float, ...]
    u_scale: float
    seq: int = field(default=0, compare=False)


def _check_u(name: str, v: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= hi:
        raise ProtocolError(f'{name} must be an integer in 0 … {hi}, got {v!r}')
    return v


def encode_frame(type: int, seq: int, payload: bytes) -> bytes:  # noqa: A002 - protocol name
    """Build a frame: sync, header, payload, CRC.

    Args:
        type: TYPE byte (0 … 255).
        seq: SEQ (0 … 65535).
        payload: At most :data:`MAX_PAYLOAD` bytes.

    Returns:
        The frame bytes.

    Raises:
        ProtocolError: A field out of range or a payload that is too long.
    """
    _check_u('type', type, 0xFF)
    _check_u('seq', seq, SEQ_MOD - 1)
    payload = bytes(payload)
    if len(payload) > MAX_PAYLOAD:
        raise ProtocolError(f'payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}')
    body = _HDR.pack(len(payload), type, seq) + payload
    return SYNC + body + _CRC.pack(crc16(body))


def encode_state(spec: ProtocolSpec, seq: int, t_us: int, flags: int, x: Sequence[float],
                 u_applied: float) -> bytes:
    """Build a STATE frame.

    A value outside the i32 range is saturated and :attr:`StateFlag.RANGE` is added to
    ``flags`` (use :meth:`ProtocolSpec.x_to_counts` to learn it beforehand).

    Args:
        spec: Scaling.
        seq: SEQ.
        t_us: Drive clock, µs (0 … 2⁶⁴ − 1).
        flags: :class:`StateFlag` bits (0 … 0xFFFF).
        x: n state values.
        u_applied: Applied input.

    Returns:
        The frame bytes.

    Raises:
        ProtocolError: NaN/inf values, wrong length, a field out of range.
    """
    _check_u('t_us', t_us, U64_MAX)
    _check_u('flags', flags, 0xFFFF)
    xc, sat_x = spec.x_to_counts(x)
    uc, sat_u = spec.u_to_counts(u_applied)
    if sat_x or sat_u:
        flags |= FLAG_RANGE
    payload = _STATE_HEAD.pack(t_us, flags, spec.n) + struct.pack(f'<{spec.n + 1}i', *xc, uc)
    return encode_frame(TYPE_STATE, seq, payload)


def encode_command(spec: ProtocolSpec, seq: int, t_state_us: int, u: float) -> bytes:
    """Build a COMMAND frame (u beyond the i32 range is saturated; the drive clamps it anyway).

    Args:
        spec: Scaling.
        seq: SEQ.
        t_state_us: t_us of the STATE this command answers.
        u: Commanded input.

    Returns:
        The frame bytes.

    Raises:
        ProtocolError: u NaN/inf, a field out of range.
    """
    _check_u('t_state_us', t_state_us, U64_MAX)
    uc, _ = spec.u_to_counts(u)
    return encode_frame(TYPE_COMMAND, seq, _COMMAND.pack(t_state_us, uc))


def encode_hello(spec: ProtocolSpec, seq: int, period_us: int) -> bytes:
    """Build a HELLO frame announcing version, order, period and scales.

    Args:
        spec: Scaling.
        seq: SEQ.
        period_us: Drive cycle, µs (0 … 2³² − 1).

    Returns:
        The frame bytes.

    Raises:
        ProtocolError: A field out of range.
    """
    _check_u('period_us', period_us, 0xFFFFFFFF)
    payload = (_HELLO_HEAD.pack(PROTOCOL_VERSION, spec.n, period_us)
               + struct.pack(f'<{spec.n + 1}d', *spec.x_scale, spec.u_scale))
    return encode_frame(TYPE_HELLO, seq, payload)


def encode_info_request(seq: int) -> bytes:
    """Build an INFO_REQUEST frame (the drive answers with a HELLO)."""
    return encode_frame(TYPE_INFO_REQUEST, seq, b'')


def _expect(frame: Frame, type_: int) -> None:
    if frame.type != type_:
        raise ProtocolError(f'expected a {TYPE_NAMES[type_]} frame, got type 0x{frame.type:02X}')


def decode_state(spec: ProtocolSpec, frame: Frame) -> StateFrame:
    """Interpret a STATE frame.

    Args:
        spec: Scaling (its n must match the frame's).
        frame: From :class:`FrameParser`.

    Returns:
        The state in physical units.

    Raises:
        ProtocolError: Wrong type, wrong payload length, n different from spec.n.
    """
    _expect(frame, TYPE_STATE)
    p = frame.payload
    if len(p) < _STATE_HEAD.size:
        raise ProtocolError(f'STATE payload of {len(p)} bytes is too short')
    t_us, flags, n = _STATE_HEAD.unpack_from(p)
    if n != spec.n:
        raise ProtocolError(f'STATE has n={n}, configured n={spec.n}')
    if len(p) != state_payload_size(n):
        raise ProtocolError(f'STATE payload of {len(p)} bytes, expected {state_payload_size(n)} for n={n}')
    counts = struct.unpack_from(f'<{n + 1}i', p, _STATE_HEAD.size)
    x = tuple(c * s for c, s in zip(counts[:n], spec.x_scale, strict=True))
    return StateFrame(frame.seq, t_us, flags, x, counts[n] * spec.u_scale)


def decode_command(spec: ProtocolSpec, frame: Frame) -> CommandFrame:
    """Interpret a COMMAND frame.

    Args:
        spec: Scaling.
        frame: From :class:`FrameParser`.

    Returns:
        The command in physical units.

    Raises:
        ProtocolError: Wrong type or payload length.
    """
    _expect(frame, TYPE_COMMAND)
    if len(frame.payload) != _COMMAND.size:
        raise ProtocolError(f'COMMAND payload of {len(frame.payload)} bytes, expected {_COMMAND.size}')
    t_state_us, uc = _COMMAND.unpack(frame.payload)
    return CommandFrame(frame.seq, t_state_us, uc * spec.u_scale)


def decode_hello(frame: Frame) -> HelloFrame:
    """Interpret a HELLO frame.

    Args:
        frame: From :class:`FrameParser`.

    Returns:
        The drive's announcement.

    Raises:
        ProtocolError: Wrong type, unsupported version, payload length not matching n.
    """
    _expect(frame, TYPE_HELLO)
    p = frame.payload
    if len(p) < _HELLO_HEAD.size:
        raise ProtocolError(f'HELLO payload of {len(p)} bytes is too short')
    version, n, period_us = _HELLO_HEAD.unpack_from(p)
    if version != PROTOCOL_VERSION:
        raise ProtocolError(f'drive speaks protocol version {version}, this host version {PROTOCOL_VERSION}')
    if len(p) != hello_payload_size(n):
        raise ProtocolError(f'HELLO payload of {len(p)} bytes, expected {hello_payload_size(n)} for n={n}')
    scales = struct.unpack_from(f'<{n + 1}d', p, _HELLO_HEAD.size)
    return HelloFrame(version, n, period_us, tuple(scales[:n]), scales[n], frame.seq)


def check_hello(spec: ProtocolSpec, hello: HelloFrame, period_us: int | None = None,
                rel_tol: float = 1e-9) -> None:
    """Verify that a drive's HELLO matches the host's configuration.

    Args:
        spec: The host's scaling.
        hello: The drive's HELLO.
        period_us: The host's expected period (None: not checked).
        rel_tol: Relative tolerance on the scales.

    Raises:
        ProtocolError: Naming the first mismatch.
    """
    if hello.n != spec.n:
        raise ProtocolError(f'drive has n={hello.n}, host n={spec.n}')
    if period_us is not None and hello.period_us != period_us:
        raise ProtocolError(f'drive period {hello.period_us} us, host {period_us} us')
    for i, (a, b) in enumerate(zip(hello.x_scale, spec.x_scale, strict=True)):
        if not math.isclose(a, b, rel_tol=rel_tol):
            raise ProtocolError(f'x{i + 1} scale: drive {a!r}, host {b!r}')
    if not math.isclose(hello.u_scale, spec.u_scale, rel_tol=rel_tol):
        raise ProtocolError(f'u scale: drive {hello.u_scale!r}, host {spec.u_scale!r}')


# --------------------------------------------------------------------------
# stream parsing


class FrameParser:
    """Incremental frame parser for a byte stream, resynchronising on garbage.

    It scans for the sync bytes, rejects a LEN above ``max_payload``, waits for the whole
    frame and checks the CRC; on any failure it skips one byte and scans again, so a
    valid frame following garbage or a truncated frame is still found. An incomplete
    candidate followed by a complete valid frame is taken as truncated and skipped at
    once (the stream is not held up until LEN bytes have arrived). Never raises on
    input data; every byte that is not part of a valid frame is counted as dropped.

    Args:
        max_payload: Largest accepted LEN (default :data:`MAX_PAYLOAD`).

    Attributes:
        frames: Valid frames returned.
        crc_errors: Candidate frames with a wrong CRC.
        length_errors: Candidates with LEN > max_payload.
        truncated: Incomplete candidates skipped because a valid frame followed.
        bytes_dropped: Bytes discarded (garbage, skipped sync candidates).
    """

    def __init__(self, max_payload: int = MAX_PAYLOAD) -> None:
        self.max_payload = max_payload
        self._buf = bytearray()
        self.frames = 0
        self.crc_errors = 0
        self.length_errors = 0
        self.truncated = 0
        self.bytes_dropped = 0

    @property
    def pending(self) -> int:
        """Bytes buffered (start of a frame not complete yet)."""
        return len(self._buf)

    def reset(self) -> None:
        """Discard the buffered bytes (counted as dropped); counters stay."""
        self.bytes_dropped += len(self._buf)
        self._buf.clear()

    def feed(self, data: bytes) -> list[Frame]:
        """Add received bytes; return the frames completed by them, in order.

        Args:
            data: Any bytes.

        Returns:
            The valid frames (possibly none).
        """
        buf = self._buf
        buf += data
        out: list[Frame] = []
        i, end = 0, len(buf)
        while True:
            j = buf.find(SYNC, i)
            if j < 0:
                keep = end - 1 if end > i and buf[end - 1] == SYNC[0] else end   # a split sync
                self.bytes_dropped += keep - i
                i = keep
                break
            self.bytes_dropped += j - i
            i = j
            if end - i < 3:
                break
            length = buf[i + 2]
            if length > self.max_payload:
                self.length_errors += 1
                self.bytes_dropped += 1
                i += 1
                continue
            total = length + OVERHEAD
            if end - i < total:
                # Incomplete. If a complete valid frame starts later in the buffer, this
                # candidate was truncated (or its LEN is garbage): skip it now instead of
                # holding the stream until LEN bytes have arrived.
                k = self._next_valid(buf, i + 1, end)
                if k < 0:
                    break
                self.truncated += 1
                self.bytes_dropped += k - i
                i = k
                continue
            frame = self._check(buf, i, length)
            if frame is None:
                self.crc_errors += 1
                self.bytes_dropped += 1
                i += 1
                continue
            out.append(frame)
            self.frames += 1
            i += total
        del buf[:i]
        return out

    def _check(self, buf: bytearray, i: int, length: int) -> Frame | None:
        """The frame at i (complete, LEN given) if its CRC is right, else None."""
        total = length + OVERHEAD
        body = bytes(buf[i + 2:i + HEADER_SIZE + length])
        crc_rx = buf[i + total - 2] | (buf[i + total - 1] << 8)
        if crc16(body) != crc_rx:
            return None
        return Frame(body[1], body[2] | (body[3] << 8), body[4:])

    def _next_valid(self, buf: bytearray, start: int, end: int) -> int:
        """Index of the next complete, valid frame at or after start, or -1."""
        k = buf.find(SYNC, start)
        while 0 <= k and end - k >= OVERHEAD:
            length = buf[k + 2]
            if (length <= self.max_payload and end - k >= length + OVERHEAD
                    and self._check(buf, k, length) is not None):
                return k
            k = buf.find(SYNC, k + 1)
        return -1


@dataclass
class SeqTracker:
    """Counts lost, duplicate and out-of-order frames of one sender from their SEQ.

    A SEQ up to ``window − 1`` ahead (mod 65536) of the last accepted one is new (the
    frames in between are counted lost); equal is a duplicate; behind is out of order.

    Attributes:
        window: Half the SEQ space by default.
        received: Frames seen (every call of :meth:`update`).
        accepted: Frames in order (new).
        lost: Frames skipped by SEQ jumps.
        duplicates: Repeats of the last SEQ.
        out_of_order: Frames older than the last accepted one.
        last: The last accepted SEQ (None before the first frame).
    """

    window: int = SEQ_MOD // 2
    received: int = 0
    accepted: int = 0
    lost: int = 0
    duplicates: int = 0
    out_of_order: int = 0
    last: int | None = None

    def update(self, seq: int) -> bool:
        """Register a received SEQ.

        Args:
            seq: 0 … 65535.

        Returns:
            True if the frame is new (use it), False for a duplicate or an old frame.
        """
        self.received += 1
        seq %= SEQ_MOD
        if self.last is None:
            self.last = seq
            self.accepted += 1
            return True
        d = (seq - self.last) % SEQ_MOD
        if d == 0:
            self.duplicates += 1
            return False
        if d < self.window:
            self.lost += d - 1
            self.last = seq
            self.accepted += 1
            return True
        self.out_of_order += 1
        return False

    def reset(self) -> None:
        """Forget the last SEQ (the sender restarted); counters stay."""
        self.last = None
