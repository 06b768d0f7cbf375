"""The virtual servo drive behind a pseudo-terminal, driven through pyserial like a host would."""

from __future__ import annotations

import copy
import os
import signal
import subprocess
import sys
import threading
import time
from itertools import pairwise
from pathlib import Path

import pytest

from arc_servo.errors import DeviceError
from arc_servo.hardware import protocol
from arc_servo.hardware.device import DeviceConfig, VirtualServo
from arc_servo.scenario import load_scenario

serial = pytest.importorskip('serial')   # the host side talks pyserial; without it: skipped

SPEC = protocol.ProtocolSpec.default(2)
U_TOL = 1e-4 / 2 + 1e-12           # half a count


class Host:
    """A minimal host on the link: pyserial, a parser, a SEQ counter."""

    def __init__(self, link: str) -> None:
        self.ser = serial.Serial(link, timeout=0.01)
        self.parser = protocol.FrameParser()
        self.seq = 0
        self.tracker = protocol.SeqTracker()

    def send(self, data: bytes) -> None:
        self.ser.write(data)
        self.seq = protocol.next_seq(self.seq)

    def command(self, t_state_us: int, u: float) -> None:
        self.send(protocol.encode_command(SPEC, self.seq, t_state_us, u))

    def frames(self, seconds: float, answer: float | None = None, until=None) -> list:
        """Frames received for `seconds` (or until `until(frame)`); answer each STATE with u=answer."""
        out = []
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            data = self.ser.read(max(1, self.ser.in_waiting))
            for f in self.parser.feed(data):
                self.tracker.update(f.seq)
                out.append(f)
                if f.type == protocol.TYPE_STATE and answer is not None:
                    self.command(protocol.decode_state(SPEC, f).t_us, answer)
                if until is not None and until(f):
                    return out
        return out

    def states(self, frames: list) -> list[protocol.StateFrame]:
        return [protocol.decode_state(SPEC, f) for f in frames if f.type == protocol.TYPE_STATE]

    def close(self) -> None:
        self.ser.close()


@pytest.fixture
def device(tmp_path: Path):
    """start(**config) -> (servo, link); the servo runs in a thread and is stopped at teardown."""
    started = []

    def start(**kw) -> tuple[VirtualServo, str]:
        link = str(tmp_path / 'tty')
        servo = VirtualServo(load_scenario('paper'), DeviceConfig(link=link, **kw))
        th = threading.Thread(target=servo.run, daemon=True)
        th.start()
        assert servo.ready.wait(10)
        started.append((servo, th))
        return servo, link

    yield start
    for servo, th in started:
        servo.stop()
        th.join(10)
        servo.close()
        assert not th.is_alive()


def test_hello_and_states_at_the_period(device) -> None:
    servo, link = device()
    host = Host(link)
    try:
        host.send(protocol.encode_info_request(host.seq))        # pyserial flushed the start HELLO on open
        frames = host.frames(1.0)
    finally:
        host.close()
    hellos = [protocol.decode_hello(f) for f in frames if f.type == protocol.TYPE_HELLO]
    assert hellos, 'no HELLO in answer to INFO_REQUEST'
    protocol.check_hello(SPEC, hellos[0], 1000)
    states = host.states(frames)
    assert len(states) >= 250                           # 1 kHz nominal; generous on a busy machine
    t = [s.t_us for s in states]
    assert all(b > a for a, b in pairwise(t))
    span = (t[-1] - t[0]) * 1e-6
    assert len(states) >= 0.5 * span / 1e-3             # about one STATE per period
    assert host.tracker.duplicates == 0 and host.tracker.out_of_order == 0
    for s in states:                                    # never commanded: safe input, fresh device
        assert s.has(protocol.FLAG_WATCHDOG) and s.has(protocol.FLAG_RESET) and s.u_applied == 0.0
    assert servo.stats.info_requests == 1 and servo.stats.crc_errors == 0


def test_commands_followed_then_watchdog(device) -> None:
    servo, link = device(safe_u=0.05, watchdog=0.02)
    host = Host(link)
    try:
        host.frames(0.05)
        for u in (0.3, -0.2):
            frames = host.frames(3.0, answer=u,
                                 until=lambda f, u=u: f.type == protocol.TYPE_STATE
                                 and abs(protocol.decode_state(SPEC, f).u_applied - u) < U_TOL)
            last = host.states(frames)[-1]
            assert abs(last.u_applied - u) < U_TOL, f'u_applied never followed {u}'
            assert not last.has(protocol.FLAG_WATCHDOG) and not last.has(protocol.FLAG_RESET)
            more = host.states(host.frames(0.2, answer=u))
            # While answered, the drive keeps the command (allow a rare stall-induced trip).
            share = sum(abs(s.u_applied - u) < U_TOL for s in more) / max(1, len(more))
            assert more and share > 0.8
        # The host goes silent: after the watchdog time the drive applies safe_u.
        quiet = host.states(host.frames(0.3))
    finally:
        host.close()
    assert quiet[-1].has(protocol.FLAG_WATCHDOG) and quiet[-1].u_applied == pytest.approx(0.05, abs=U_TOL)
    tail = [s for s in quiet if s.t_us >= quiet[0].t_us + 100_000]
    assert tail and all(s.has(protocol.FLAG_WATCHDOG) and abs(s.u_applied - 0.05) < U_TOL for s in tail)
    assert servo.stats.watchdog_trips >= 1 and servo.stats.commands > 50
    assert servo.plant.u == pytest.approx(0.05)


def test_limit_clamps_and_flags(device) -> None:
    servo, link = device(u_limit=0.5)
    host = Host(link)
    try:
        for u, want in ((2.0, 0.5), (-3.0, -0.5)):
            frames = host.frames(3.0, answer=u,
                                 until=lambda f, want=want: f.type == protocol.TYPE_STATE
                                 and abs(protocol.decode_state(SPEC, f).u_applied - want) < U_TOL)
            last = host.states(frames)[-1]
            assert abs(last.u_applied - want) < U_TOL and last.has(protocol.FLAG_LIMITED)
        frames = host.frames(3.0, answer=0.1,
                             until=lambda f: f.type == protocol.TYPE_STATE
                             and abs(protocol.decode_state(SPEC, f).u_applied - 0.1) < U_TOL)
        assert not host.states(frames)[-1].has(protocol.FLAG_LIMITED)
    finally:
        host.close()
    assert servo.stats.limited_cycles > 0


def test_physics_runs_on_real_time(device) -> None:
    servo, link = device()
    time.sleep(0.3)
    # No host at all: the device keeps integrating the plant (and drops unread output).
    assert servo.plant.t > 0.15
    assert servo.plant.x != (0.1, 1.0)


def test_link_removed_after_stop(tmp_path: Path) -> None:
    link = tmp_path / 'tty'
    servo = VirtualServo(load_scenario('paper'), DeviceConfig(link=str(link)))
    th = threading.Thread(target=servo.run)
    th.start()
    assert servo.ready.wait(10)
    assert link.is_symlink() and os.readlink(link) == servo.slave_name
    servo.stop()
    th.join(10)
    servo.close()
    assert not link.exists() and not link.is_symlink()


def test_stale_link_replaced_regular_file_refused(tmp_path: Path) -> None:
    link = tmp_path / 'tty'
    link.symlink_to('/dev/pts/does-not-exist')
    with VirtualServo(load_scenario('paper'), DeviceConfig(link=str(link))) as servo:
        assert os.readlink(link) == servo.slave_name
    assert not link.is_symlink()
    link.write_text('not a tty')
    with pytest.raises(DeviceError, match='not a symlink'):
        VirtualServo(load_scenario('paper'), DeviceConfig(link=str(link))).open()
    assert link.read_text() == 'not a tty'


def test_config_validation() -> None:
    with pytest.raises(DeviceError):
        DeviceConfig(watchdog=0.0)
    with pytest.raises(DeviceError):
        DeviceConfig(u_limit=1.0, safe_u=2.0)
    with pytest.raises(DeviceError):
        DeviceConfig(u_limit=float('nan'))
    with pytest.raises(DeviceError, match='n=3'):
        VirtualServo(load_scenario('paper'), spec=protocol.ProtocolSpec.default(3))


def test_cycles_by_hand_latch_watchdog_and_stale_commands(tmp_path: Path) -> None:
    """Deterministic: cycle(t) called directly, the host end opened with os.open."""
    link = str(tmp_path / 'tty')
    with VirtualServo(load_scenario('paper'), DeviceConfig(link=link, watchdog=0.02, safe_u=0.0)) as servo:
        fd = os.open(link, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        parser = protocol.FrameParser()

        def read_states() -> list[protocol.StateFrame]:
            try:
                data = os.read(fd, 65536)
            except BlockingIOError:
                data = b''
            return [protocol.decode_state(SPEC, f) for f in parser.feed(data) if f.type == protocol.TYPE_STATE]

        try:
            servo.cycle(0.0)
            (s0,) = read_states()
            assert s0.t_us == 0 and s0.has(protocol.FLAG_RESET) and s0.has(protocol.FLAG_WATCHDOG)
            os.write(fd, protocol.encode_command(SPEC, 0, s0.t_us, 0.4))
            servo.cycle(0.001)                              # latched at the next cycle
            (s1,) = read_states()
            assert s1.u_applied == pytest.approx(0.4) and not s1.has(protocol.FLAG_WATCHDOG | protocol.FLAG_RESET)
            os.write(fd, protocol.encode_command(SPEC, 1, 999_999, 0.9))          # answers a future state
            os.write(fd, protocol.encode_frame(0x02, 2, b'\x00' * 3))           # bad COMMAND payload
            os.write(fd, b'\xA5\x5A\x0c\x02' + b'garbage-' * 3)   # CRC error
            servo.cycle(0.002)
            (s2,) = read_states()
            assert s2.u_applied == pytest.approx(0.4)
            assert servo.stats.invalid_commands == 2 and servo.stats.crc_errors >= 1
            servo.cycle(0.021)                              # 20 ms after the latch: still fresh
            assert not read_states()[0].has(protocol.FLAG_WATCHDOG)
            servo.cycle(0.0215)
            (s3,) = read_states()
            assert s3.has(protocol.FLAG_WATCHDOG) and s3.u_applied == 0.0 and servo.stats.watchdog_trips == 1
            os.write(fd, protocol.encode_command(SPEC, 3, s2.t_us, 0.1))          # late but valid
            servo.cycle(0.0225)
            (s4,) = read_states()
            assert s4.u_applied == pytest.approx(0.1) and not s4.has(protocol.FLAG_WATCHDOG)
            assert servo.stats.late_commands == 1
            assert servo.plant.t == pytest.approx(0.0225)
        finally:
            os.close(fd)


def test_a_stalled_drive_trips_its_watchdog_inside_the_gap(tmp_path: Path) -> None:
    """A 0.5 s gap between cycles: held input up to the watchdog time, safe_u after it, one trip."""
    link = str(tmp_path / 'tty')
    with VirtualServo(load_scenario('paper'), DeviceConfig(link=link, watchdog=0.02, safe_u=0.0)) as servo:
        fd = os.open(link, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        try:
            servo.cycle(0.0)
            os.write(fd, protocol.encode_command(SPEC, 0, 0, 0.4))
            servo.cycle(0.001)                      # latched: the watchdog is fed at 0.001
            ref = copy.deepcopy(servo.plant)
            servo.cycle(0.5)
            ref.advance(0.021 - ref.t)              # the held 0.4 until the trip ...
            ref.apply(0.0)
            ref.advance(0.5 - 0.021)                # ... then safe_u
            assert servo.plant.x == ref.x and servo.plant.t == ref.t
            assert servo.stats.watchdog_trips == 1 and servo.guard.trips == 2   # (the first: before any command)
            assert servo.held.watchdog and servo.held.u == 0.0
            servo.cycle(0.501)                      # still tripped: not counted again
            assert servo.stats.watchdog_trips == 1
        finally:
            os.close(fd)


def _cli(*args: str) -> list[str]:
    return [sys.executable, '-m', 'arc_servo.cli', 'device', *args]


def test_cli_duration_and_sigterm(tmp_path: Path) -> None:
    link = tmp_path / 'tty'
    res = subprocess.run(_cli('--link', str(link), '--duration', '0.3', '--u-limit', '2',
                              '--set', 'plant.backlash.m=1.0'),
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert 'cycles' in res.stdout and 'watchdog trips' in res.stdout and 'overruns' in res.stdout
    assert not link.is_symlink()
    proc = subprocess.Popen(_cli('--link', str(link)), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        end = time.monotonic() + 30
        while not link.is_symlink() and time.monotonic() < end and proc.poll() is None:
            time.sleep(0.02)
        assert link.is_symlink()
        time.sleep(0.1)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert 'cycles' in out.splitlines()[-1]
    assert not link.is_symlink()


def test_cli_rejects_bad_options(tmp_path: Path) -> None:
    res = subprocess.run(_cli('--link', str(tmp_path / 'tty'), '--u-limit', '1', '--safe-u', '2',
                              '--duration', '0.1'), capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and 'safe_u' in res.stderr
    res = subprocess.run(_cli('--link', str(tmp_path / 'tty'), '--set', 'plant.b=-1', '--duration', '0.1'),
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
