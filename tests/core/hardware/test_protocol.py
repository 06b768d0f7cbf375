"""Serial protocol v1: CRC, frame round trips, scaling, parser resync and fuzz, SEQ tracking."""

from __future__ import annotations

import math
import random
import struct

import pytest

from arc_servo.errors import ArcServoError, ProtocolError
from arc_servo.hardware import protocol

SPEC2 = protocol.ProtocolSpec.default(2)


def crc_reference(data: bytes) -> int:
    """Bitwise CRC-16/CCITT-FALSE, straight from its definition."""
    crc = 0xFFFF
    for b in data:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def parse_all(data: bytes) -> list[protocol.Frame]:
    return protocol.FrameParser().feed(data)


def frame_crc_ok(frame: protocol.Frame) -> bool:
    body = struct.pack('<BBH', len(frame.payload), frame.type, frame.seq) + frame.payload
    raw = protocol.encode_frame(frame.type, frame.seq, frame.payload)
    return raw[2:-2] == body and protocol.crc16(body) == struct.unpack('<H', raw[-2:])[0]


# -- CRC ----------------------------------------------------------------------

def test_crc_check_value() -> None:
    assert protocol.crc16(b'123456789') == 0x29B1
    assert crc_reference(b'123456789') == 0x29B1
    assert protocol.crc16(b'') == 0xFFFF


def test_crc_matches_reference_on_random_data() -> None:
    rng = random.Random(3)
    for _ in range(300):
        data = rng.randbytes(rng.randrange(0, 64))
        assert protocol.crc16(data) == crc_reference(data)


def test_frame_layout_by_hand() -> None:
    raw = protocol.encode_frame(0x02, 0x1234, b'\x01\x02\x03')
    assert raw[:2] == protocol.SYNC == b'\xA5\x5A'
    assert raw[2] == 3 and raw[3] == 0x02 and raw[4:6] == b'\x34\x12' and raw[6:9] == b'\x01\x02\x03'
    assert struct.unpack('<H', raw[9:11])[0] == crc_reference(raw[2:9])
    assert len(raw) == 3 + 8


# -- round trips ----------------------------------------------------------------

def test_state_round_trip() -> None:
    raw = protocol.encode_state(SPEC2, 7, 123_456_789, protocol.FLAG_RESET | protocol.FLAG_WATCHDOG, (0.123456, -1.5),
                                0.25)
    (frame,) = parse_all(raw)
    assert frame.type == protocol.TYPE_STATE and frame.seq == 7
    st = protocol.decode_state(SPEC2, frame)
    assert st.seq == 7 and st.t_us == 123_456_789
    assert st.flags == protocol.FLAG_RESET | protocol.FLAG_WATCHDOG
    assert st.has(protocol.StateFlag.RESET) and not st.has(protocol.StateFlag.LIMITED)
    assert st.x == pytest.approx((0.123456, -1.5), abs=1e-12)
    assert st.u_applied == pytest.approx(0.25, abs=1e-12)


def test_state_round_trip_higher_order_and_big_stamp() -> None:
    spec = protocol.ProtocolSpec.default(4)
    assert spec.x_scale == (1e-6, 1e-5, 1e-4, 1e-3) and spec.u_scale == 1e-4
    t_us = 2**64 - 1
    st = protocol.decode_state(spec, parse_all(protocol.encode_state(spec, 65535, t_us, 0, (1, -2, 3, -4), -7.0))[0])
    assert st.t_us == t_us and st.seq == 65535
    assert st.x == pytest.approx((1, -2, 3, -4)) and st.u_applied == pytest.approx(-7.0)


def test_rounding_to_nearest_count() -> None:
    st = protocol.decode_state(SPEC2, parse_all(protocol.encode_state(SPEC2, 0, 0, 0, (0.4e-6, 0.6e-5), 1.49e-4))[0])
    assert st.x == (0.0, pytest.approx(1e-5)) and st.u_applied == pytest.approx(1e-4)


def test_command_round_trip() -> None:
    raw = protocol.encode_command(SPEC2, 65535, 42_000, -3.14159)
    (frame,) = parse_all(raw)
    cmd = protocol.decode_command(SPEC2, frame)
    assert isinstance(cmd, protocol.CommandFrame)
    assert cmd.seq == 65535 and cmd.t_state_us == 42_000 and cmd.u == pytest.approx(-3.1416, abs=1e-12)


def test_hello_round_trip_and_check() -> None:
    spec = protocol.ProtocolSpec(3, (1e-7, 2e-5, 0.5), 0.001)
    (frame,) = parse_all(protocol.encode_hello(spec, 9, 1000))
    hello = protocol.decode_hello(frame)
    assert hello == protocol.HelloFrame(protocol.PROTOCOL_VERSION, 3, 1000, (1e-7, 2e-5, 0.5), 0.001)
    assert hello.seq == 9
    assert protocol.ProtocolSpec.from_hello(hello) == spec
    protocol.check_hello(spec, hello, 1000)
    with pytest.raises(ProtocolError, match='period'):
        protocol.check_hello(spec, hello, 500)
    with pytest.raises(ProtocolError, match='n=3'):
        protocol.check_hello(SPEC2, hello)
    with pytest.raises(ProtocolError, match='x2 scale'):
        protocol.check_hello(protocol.ProtocolSpec(3, (1e-7, 1e-5, 0.5), 0.001), hello)
    with pytest.raises(ProtocolError, match='u scale'):
        protocol.check_hello(protocol.ProtocolSpec(3, (1e-7, 2e-5, 0.5), 0.01), hello)


def test_info_request_round_trip() -> None:
    raw = protocol.encode_info_request(300)
    assert len(raw) == 8
    (frame,) = parse_all(raw)
    assert frame == protocol.Frame(protocol.TYPE_INFO_REQUEST, 300, b'')


# -- decode errors ------------------------------------------------------------------

def test_decode_rejects_wrong_type_length_and_n() -> None:
    state = parse_all(protocol.encode_state(SPEC2, 0, 0, 0, (0, 0), 0))[0]
    with pytest.raises(ProtocolError, match='n=2'):
        protocol.decode_state(protocol.ProtocolSpec.default(3), state)
    with pytest.raises(ProtocolError, match='COMMAND'):
        protocol.decode_command(SPEC2, state)
    with pytest.raises(ProtocolError, match='HELLO'):
        protocol.decode_hello(state)
    with pytest.raises(ProtocolError, match='bytes'):
        protocol.decode_state(SPEC2, protocol.Frame(protocol.TYPE_STATE, 0, state.payload + b'\x00'))
    with pytest.raises(ProtocolError, match='too short'):
        protocol.decode_state(SPEC2, protocol.Frame(protocol.TYPE_STATE, 0, b'\x00' * 5))
    with pytest.raises(ProtocolError, match='bytes'):
        protocol.decode_command(SPEC2, protocol.Frame(protocol.TYPE_COMMAND, 0, b'\x00' * 11))
    hello = parse_all(protocol.encode_hello(SPEC2, 0, 1000))[0]
    with pytest.raises(ProtocolError, match='bytes'):
        protocol.decode_hello(protocol.Frame(protocol.TYPE_HELLO, 0, hello.payload[:-1]))
    with pytest.raises(ProtocolError, match='version 2'):
        protocol.decode_hello(protocol.Frame(protocol.TYPE_HELLO, 0, b'\x02' + hello.payload[1:]))


def test_encode_rejects_out_of_range_fields() -> None:
    with pytest.raises(ProtocolError):
        protocol.encode_frame(1, 65536, b'')
    with pytest.raises(ProtocolError):
        protocol.encode_frame(256, 0, b'')
    with pytest.raises(ProtocolError):
        protocol.encode_frame(1, 0, b'\x00' * (protocol.MAX_PAYLOAD + 1))
    with pytest.raises(ProtocolError):
        protocol.encode_state(SPEC2, 0, -1, 0, (0, 0), 0)
    with pytest.raises(ProtocolError):
        protocol.encode_state(SPEC2, 0, 0, 0x10000, (0, 0), 0)
    with pytest.raises(ProtocolError, match='2 state values'):
        protocol.encode_state(SPEC2, 0, 0, 0, (0, 0, 0), 0)
    with pytest.raises(ProtocolError):
        protocol.encode_hello(SPEC2, 0, 2**32)
    assert issubclass(ProtocolError, ArcServoError)


def test_spec_validation() -> None:
    with pytest.raises(ProtocolError):
        protocol.ProtocolSpec(0, (), 1e-4)
    with pytest.raises(ProtocolError):
        protocol.ProtocolSpec(2, (1e-6,), 1e-4)
    with pytest.raises(ProtocolError):
        protocol.ProtocolSpec(1, (0.0,), 1e-4)
    with pytest.raises(ProtocolError):
        protocol.ProtocolSpec(1, (1e-6,), math.nan)
    with pytest.raises(ProtocolError):
        protocol.ProtocolSpec.default(protocol.max_order() + 1)
    spec = protocol.ProtocolSpec.default(protocol.max_order())           # the longest HELLO still fits
    assert protocol.decode_hello(parse_all(protocol.encode_hello(spec, 0, 1000))[0]).n == protocol.max_order()


# -- saturation and NaN ---------------------------------------------------------------

def test_to_counts_saturates_and_reports() -> None:
    assert protocol.to_counts(0.5, 1e-4) == (5000, False)
    assert protocol.to_counts(1e9, 1e-4) == (protocol.I32_MAX, True)
    assert protocol.to_counts(-1e9, 1e-4) == (protocol.I32_MIN, True)
    assert protocol.to_counts(1e308, 1e-300) == (protocol.I32_MAX, True)     # overflow to inf in the division
    assert protocol.to_counts(protocol.I32_MAX * 1e-4, 1e-4) == (protocol.I32_MAX, False)
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(ProtocolError, match='non-finite'):
            protocol.to_counts(bad, 1e-4)
    with pytest.raises(ProtocolError):
        protocol.to_counts('x', 1e-4)  # type: ignore[arg-type]


def test_state_saturation_sets_range_flag() -> None:
    ok = protocol.decode_state(SPEC2, parse_all(protocol.encode_state(SPEC2, 0, 0, protocol.FLAG_LIMITED, (1.0, 2.0),
                                                                      3.0))[0])
    assert not ok.has(protocol.FLAG_RANGE) and ok.has(protocol.FLAG_LIMITED)
    st = protocol.decode_state(SPEC2, parse_all(protocol.encode_state(SPEC2, 0, 0, protocol.FLAG_LIMITED, (5000.0, 2.0),
                                                                      3.0))[0])
    assert st.has(protocol.FLAG_RANGE) and st.has(protocol.FLAG_LIMITED)
    assert st.x[0] == pytest.approx(protocol.I32_MAX * 1e-6)
    st = protocol.decode_state(SPEC2, parse_all(protocol.encode_state(SPEC2, 0, 0, 0, (0.0, 0.0), -1e6))[0])
    assert st.has(protocol.FLAG_RANGE) and st.u_applied == pytest.approx(protocol.I32_MIN * 1e-4)
    cmd = protocol.decode_command(SPEC2, parse_all(protocol.encode_command(SPEC2, 0, 0, 1e12))[0])
    assert cmd.u == pytest.approx(protocol.I32_MAX * 1e-4)


def test_nan_raises_on_encode() -> None:
    with pytest.raises(ProtocolError):
        protocol.encode_state(SPEC2, 0, 0, 0, (math.nan, 0.0), 0.0)
    with pytest.raises(ProtocolError):
        protocol.encode_state(SPEC2, 0, 0, 0, (0.0, 0.0), math.inf)
    with pytest.raises(ProtocolError):
        protocol.encode_command(SPEC2, 0, 0, math.nan)
    with pytest.raises(ProtocolError):
        protocol.encode_command(SPEC2, 0, 0, -math.inf)


# -- parser ---------------------------------------------------------------------------

def _sample_frames() -> list[bytes]:
    return [protocol.encode_state(SPEC2, 1, 1000, protocol.FLAG_RESET, (0.1, 1.0), 0.0),
            protocol.encode_command(SPEC2, 2, 1000, 0.5),
            protocol.encode_hello(SPEC2, 3, 1000),
            protocol.encode_info_request(4)]


def test_every_single_bit_flip_is_detected() -> None:
    clean = protocol.encode_state(SPEC2, 5, 999, 0, (0.1, -0.2), 0.3)
    tail = [clean] * 10           # enough bytes that a corrupted LEN cannot hold the parser waiting
    for frame in _sample_frames() + [clean]:
        for bit in range(len(frame) * 8):
            bad = bytearray(frame)
            bad[bit // 8] ^= 1 << (bit % 8)
            p = protocol.FrameParser()
            out = p.feed(bytes(bad) + b''.join(tail))
            assert out == [parse_all(clean)[0]] * 10, (frame.hex(), bit)
            assert p.bytes_dropped >= 1


def test_split_feeding_byte_by_byte() -> None:
    stream = b''.join(_sample_frames())
    p = protocol.FrameParser()
    out = []
    for b in stream:
        out += p.feed(bytes([b]))
    assert [f.seq for f in out] == [1, 2, 3, 4] and p.bytes_dropped == 0 and p.pending == 0
    assert p.frames == 4 and p.crc_errors == 0


def test_resync_after_random_garbage() -> None:
    rng = random.Random(11)
    frames = _sample_frames()
    for _ in range(200):
        stream, expect = b'', []
        for k in range(5):
            stream += rng.randbytes(rng.randrange(0, 40))
            if rng.random() < 0.3:
                stream += protocol.SYNC                         # a false start in the garbage
            f = frames[k % len(frames)]
            stream += f
            expect.append(parse_all(f)[0])
        p = protocol.FrameParser()
        out = []
        pos = 0
        while pos < len(stream):                       # random chunking
            step = rng.randrange(1, 50)
            out += p.feed(stream[pos:pos + step])
            pos += step
        # Random garbage may, with CRC-16 odds, form a frame; require the real ones in order.
        it = iter(out)
        assert all(any(e == o for o in it) for e in expect)
        assert all(frame_crc_ok(o) for o in out)


def test_resync_after_truncated_frames() -> None:
    frames = _sample_frames()
    good = protocol.encode_command(SPEC2, 77, 5, 0.1)
    for f in frames:
        for cut in range(1, len(f)):
            p = protocol.FrameParser()
            out = p.feed(f[:cut] + good + good)
            assert out[-2:] == [parse_all(good)[0]] * 2, (f.hex(), cut)
            assert len(out) == 2


def test_length_bound_rejected() -> None:
    p = protocol.FrameParser()
    fake = protocol.SYNC + bytes([protocol.MAX_PAYLOAD + 1]) + b'\x01\x00\x00'
    good = protocol.encode_info_request(1)
    assert p.feed(fake + good) == [parse_all(good)[0]]
    assert p.length_errors == 1


def test_fuzz_never_raises_never_yields_bad_frames() -> None:
    rng = random.Random(2024)
    frames = _sample_frames() + [protocol.encode_state(protocol.ProtocolSpec.default(3), 9, 5, 0, (1, 2, 3), 4)]
    p = protocol.FrameParser()
    total = 0
    for i in range(4000):
        if i % 2:
            data = rng.randbytes(rng.randrange(0, 120))
        else:
            data = bytearray(rng.choice(frames))
            for _ in range(rng.randrange(1, 4)):       # mutate: flips, deletions, insertions
                op = rng.random()
                if op < 0.5 and data:
                    data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
                elif op < 0.75 and data:
                    del data[rng.randrange(len(data))]
                else:
                    data.insert(rng.randrange(len(data) + 1), rng.randrange(256))
            data = bytes(data)
        out = p.feed(data) + protocol.FrameParser().feed(data)
        for f in out:
            assert frame_crc_ok(f) and len(f.payload) <= protocol.MAX_PAYLOAD
            total += 1
            for dec in (lambda fr: protocol.decode_state(SPEC2, fr), lambda fr: protocol.decode_command(SPEC2, fr),
                        protocol.decode_hello):
                try:
                    dec(f)
                except ProtocolError:
                    pass
    assert p.pending <= protocol.MAX_PAYLOAD + 8
    assert p.crc_errors > 0 and p.bytes_dropped > 0
    assert total < 100            # mutated frames essentially never pass


# -- SEQ ------------------------------------------------------------------------------

def test_next_seq_wraps() -> None:
    assert protocol.next_seq(65534) == 65535 and protocol.next_seq(65535) == 0


def test_seq_tracker_counts_with_wrap_around() -> None:
    tr = protocol.SeqTracker()
    seqs = [65530 + i for i in range(6)] + [0, 1, 2]      # wraps: no loss
    assert all(tr.update(s % 65536) for s in seqs)
    assert tr.lost == 0 and tr.accepted == 9 and tr.last == 2
    assert tr.update(5)                                 # 3, 4 lost
    assert tr.lost == 2
    assert not tr.update(5) and tr.duplicates == 1
    assert not tr.update(4) and tr.out_of_order == 1
    assert tr.update(65535 + 0) is False                # far behind (across the wrap): old
    assert tr.out_of_order == 2
    assert tr.update(6) and tr.received == 14
    tr2 = protocol.SeqTracker(last=65535)
    assert tr2.update(3) and tr2.lost == 3              # 0, 1, 2 lost across the wrap
    tr2.reset()
    assert tr2.update(100) and tr2.lost == 3
