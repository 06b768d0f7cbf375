"""A virtual servo drive: the simulated plant and backlash behind a pseudo-terminal.

:class:`VirtualServo` opens a pseudo-terminal, links its slave side to a path
(``/tmp/arc_servo_tty``) and speaks :mod:`arc_servo.hardware.protocol` on it like a real drive:
a host opens the link as a serial port (pyserial) and sees one STATE frame per period.

Each cycle, on absolute deadlines of the scenario period (1 kHz):

1. integrate the plant over the *real* elapsed time with the held input (a stalled
   process does not stop the physics, as in ``plant_sim``'s realtime mode);
2. read the received bytes and latch the newest valid COMMAND (a command answering
   state k acts from cycle k + 1: one period of loop delay);
3. apply it, or the safe input ``safe_u`` when no valid COMMAND arrived for
   ``watchdog`` seconds (flag WATCHDOG); clamp at ``u_limit`` (flag LIMITED);
4. send a STATE frame: the sensor model's measurement of x, the applied u, the flags.

HELLO is sent at start and in answer to INFO_REQUEST. The drive clock t_us counts from
the device start (time.monotonic).
"""

from __future__ import annotations

import errno
import math
import os
import termios
import threading
import time
import tty
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import DeviceError, ProtocolError
from ..model.divergence import DIVERGENCE_ERRORS, beyond_limit, is_divergence
from ..model.plant import Plant
from ..model.safety import ActuatorGuard, SafetyConfig
from ..model.sensor import Sensor
from .protocol import (
    FLAG_LIMITED,
    FLAG_RESET,
    FLAG_WATCHDOG,
    TYPE_COMMAND,
    TYPE_INFO_REQUEST,
    FrameParser,
    ProtocolSpec,
    decode_command,
    encode_hello,
    encode_state,
    next_seq,
)

__all__ = ['DEFAULT_LINK', 'READ_CHUNK', 'DeviceConfig', 'DeviceStats', 'VirtualServo']

DEFAULT_LINK = '/tmp/arc_servo_tty'
READ_CHUNK = 4096


@dataclass(frozen=True)
class DeviceConfig:
    """Settings of the virtual drive.

    Attributes:
        link: Path of the symlink to the pseudo-terminal's slave (the "serial port").
        u_limit: Largest |u| the drive applies (clamped, flag LIMITED); None: no limit.
        watchdog: Seconds without a valid COMMAND after which ``safe_u`` is applied (> 0).
        safe_u: Input applied by the watchdog (and before the first command).
        duration: Seconds to run (None: until :meth:`VirtualServo.stop`).
        overrun: A cycle starting more than this many seconds after its deadline is an overrun.

    Raises:
        DeviceError: A value out of range (non-finite, watchdog ≤ 0, |safe_u| > u_limit).
    """

    link: str = DEFAULT_LINK
    u_limit: float | None = None
    watchdog: float = 0.02
    safe_u: float = 0.0
    duration: float | None = None
    overrun: float = 0.002

    def __post_init__(self) -> None:
        if self.u_limit is not None and not (math.isfinite(self.u_limit) and self.u_limit > 0):
            raise DeviceError(f'u_limit must be finite and > 0 (or None), got {self.u_limit!r}')
        if not (math.isfinite(self.watchdog) and self.watchdog > 0):
            raise DeviceError(f'watchdog must be finite and > 0, got {self.watchdog!r}')
        if not math.isfinite(self.safe_u):
            raise DeviceError(f'safe_u must be finite, got {self.safe_u!r}')
        if self.u_limit is not None and abs(self.safe_u) > self.u_limit:
            raise DeviceError(f'|safe_u| = {abs(self.safe_u)} exceeds u_limit = {self.u_limit}')
        if self.duration is not None and not (math.isfinite(self.duration) and self.duration > 0):
            raise DeviceError(f'duration must be finite and > 0 (or None), got {self.duration!r}')
        if not (math.isfinite(self.overrun) and self.overrun > 0):
            raise DeviceError(f'overrun must be finite and > 0, got {self.overrun!r}')


@dataclass
class DeviceStats:
    """Counters of one run of the virtual drive.

    Attributes:
        cycles: Cycles run (STATE frames built).
        states_sent: STATE frames written completely.
        hellos_sent: HELLO frames written.
        commands: Valid COMMAND frames received.
        invalid_commands: COMMAND frames with a bad payload or answering a state not sent yet.
        late_commands: Latched commands that did not answer the latest STATE.
        other_frames: Valid frames of a type the drive does not take.
        info_requests: INFO_REQUEST frames received.
        crc_errors: Candidate frames with a bad CRC (from the parser).
        rx_bytes_dropped: Received bytes not part of a valid frame.
        tx_bytes_dropped: Bytes that could not be written (buffer full, no reader).
        watchdog_trips: Times the watchdog took over after commands had arrived.
        limited_cycles: Cycles with u clamped at u_limit.
        overruns: Cycles starting later than ``overrun`` after their deadline.
        skipped_deadlines: Deadlines passed without a cycle (after a stall).
        max_stall: Longest time between two cycles (s).
        max_lateness: Largest delay of a cycle after its deadline (s).
        diverged: Why the simulated plant stopped (non-finite or absurd state), or None.
    """

    cycles: int = 0
    states_sent: int = 0
    hellos_sent: int = 0
    commands: int = 0
    invalid_commands: int = 0
    late_commands: int = 0
    other_frames: int = 0
    info_requests: int = 0
    crc_errors: int = 0
    rx_bytes_dropped: int = 0
    tx_bytes_dropped: int = 0
    watchdog_trips: int = 0
    limited_cycles: int = 0
    overruns: int = 0
    skipped_deadlines: int = 0
    max_stall: float = 0.0
    max_lateness: float = 0.0
    diverged: str | None = None

    def summary(self) -> str:
        """One line for the end of a run."""
        line = (f'{self.cycles} cycles, {self.commands} commands, {self.crc_errors} crc errors, '
                f'{self.watchdog_trips} watchdog trips, {self.overruns} overruns, '
                f'max stall {self.max_stall * 1e3:.2f} ms')
        extra = []
        if self.invalid_commands:
            extra.append(f'{self.invalid_commands} invalid commands')
        if self.tx_bytes_dropped:
            extra.append(f'{self.tx_bytes_dropped} bytes not sent')
        if self.diverged:
            extra.append(f'DIVERGED: {self.diverged}')
        return line + (f' ({", ".join(extra)})' if extra else '')


@dataclass
class _Held:
    """The drive's output state between cycles."""

    u: float                      # what is applied
    cmd_u: float | None = None    # newest valid command (before clamping; its time: guard.last_valid)
    commanded: bool = False       # a valid command was ever latched
    watchdog: bool = True
    limited: bool = False


class VirtualServo:
    """The virtual drive (see the module docstring).

    Use as a context manager or call :meth:`open`, :meth:`run`, :meth:`close`;
    :meth:`stop` (from another thread or a signal handler) ends :meth:`run`.

    Args:
        scenario: A :class:`~arc_servo.scenario.Scenario`: plant, sensor, period, substeps.
        config: Drive settings.
        spec: Scaling (default :meth:`ProtocolSpec.default` of the plant order).

    Raises:
        DeviceError: spec.n differs from the plant order.
    """

    def __init__(self, scenario: Any, config: DeviceConfig | None = None,
                 spec: ProtocolSpec | None = None) -> None:
        self.scenario = scenario
        self.config = config or DeviceConfig()
        n = scenario.spec.order
        self.spec = spec or ProtocolSpec.default(n)
        if self.spec.n != n:
            raise DeviceError(f'protocol spec has n={self.spec.n}, plant order is {n}')
        self.period = float(scenario.period)
        self.period_us = int(round(self.period * 1e6))
        self.plant = Plant.from_params(scenario.spec, scenario.params, period=self.period,
                                       substeps=scenario.substeps)
        self.sensor = Sensor(scenario.sensor)
        self.parser = FrameParser()
        self.stats = DeviceStats()
        self.seq = 0
        self.master: int | None = None
        self.slave: int | None = None
        self.slave_name = ''
        self._linked = False
        self._stop = threading.Event()
        self._t0 = 0.0
        self._last_state_us = -1
        self._hello_pending = False
        self.held = _Held(u=self.config.safe_u)
        self.guard = ActuatorGuard(SafetyConfig(
            u_limit=math.inf if self.config.u_limit is None else self.config.u_limit,
            watchdog=self.config.watchdog, safe_u=self.config.safe_u))
        self.ready = threading.Event()
        """Set once the link exists (for a host started in another thread)."""

    # -- set-up -----------------------------------------------------------------
    def open(self) -> str:
        """Create the pseudo-terminal and the link.

        Returns:
            The slave device name (``/dev/pts/N``).

        Raises:
            DeviceError: No pseudo-terminal, or the link path is taken by a non-link.
        """
        if self.master is not None:
            return self.slave_name
        try:
            master, slave = os.openpty()
        except OSError as exc:
            raise DeviceError(f'cannot open a pseudo-terminal: {exc.strerror}') from None
        self.master, self.slave = master, slave
        try:
            tty.setraw(slave, termios.TCSANOW)      # no echo, no line discipline
            os.set_blocking(master, False)
            self.slave_name = os.ttyname(slave)
            self._make_link()
        except BaseException:
            self.close()
            raise
        return self.slave_name

    def _make_link(self) -> None:
        link = Path(self.config.link)
        if link.exists() or link.is_symlink():
            if not link.is_symlink():
                raise DeviceError(f'{link} exists and is not a symlink; choose another --link')
        tmp = link.with_name(f'.{link.name}.{os.getpid()}.tmp')
        try:
            if tmp.is_symlink():
                tmp.unlink()
            os.symlink(self.slave_name, tmp)
            os.replace(tmp, link)                   # atomic; replaces a stale link
        except OSError as exc:
            raise DeviceError(f'cannot create the link {link}: {exc.strerror}') from None
        self._linked = True

    def close(self) -> None:
        """Remove the link (if it is still ours) and close the pseudo-terminal."""
        if self._linked:
            self._linked = False
            link = Path(self.config.link)
            try:
                if link.is_symlink() and os.readlink(link) == self.slave_name:
                    link.unlink()
            except OSError:
                pass
        for fd in (self.master, self.slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self.master = self.slave = None

    def __enter__(self) -> VirtualServo:
        self.open()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def stop(self) -> None:
        """Ask :meth:`run` to return after the current cycle (thread- and signal-safe)."""
        self._stop.set()

    # -- I/O --------------------------------------------------------------------
    def _write(self, data: bytes) -> bool:
        """Write a frame; False (bytes counted as dropped) when the buffer is full."""
        assert self.master is not None
        try:
            n = os.write(self.master, data)
        except OSError as exc:
            if exc.errno not in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EIO):
                raise
            n = 0
        if n < len(data):
            self.stats.tx_bytes_dropped += len(data) - n
            # Nobody reads: drop the stale output so that a host connecting later gets
            # fresh frames first (the parser of a reading host resyncs on the cut frame).
            try:
                termios.tcflush(self.slave, termios.TCIFLUSH)
            except (OSError, termios.error):
                pass
            return False
        return True

    def _read(self) -> bytes:
        assert self.master is not None
        chunks = []
        while True:
            try:
                chunk = os.read(self.master, READ_CHUNK)
            except OSError as exc:
                if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EIO):
                    break
                raise
            if not chunk:
                break
            chunks.append(chunk)
            if len(chunk) < READ_CHUNK:
                break
        return b''.join(chunks)

    def _send_hello(self) -> None:
        if self._write(encode_hello(self.spec, self.seq, self.period_us)):
            self.stats.hellos_sent += 1
        self.seq = next_seq(self.seq)

    # -- one cycle --------------------------------------------------------------
    def _receive(self, t: float) -> None:
        """Parse the received bytes; latch the newest valid COMMAND."""
        data = self._read()
        if not data:
            return
        st, h = self.stats, self.held
        latched = None
        for frame in self.parser.feed(data):
            if frame.type == TYPE_COMMAND:
                try:
                    cmd = decode_command(self.spec, frame)
                except ProtocolError:
                    st.invalid_commands += 1
                    continue
                if cmd.t_state_us > self._last_state_us:     # answers a state never sent
                    st.invalid_commands += 1
                    continue
                st.commands += 1
                latched = cmd
            elif frame.type == TYPE_INFO_REQUEST:
                st.info_requests += 1
                self._hello_pending = True
            else:
                st.other_frames += 1
        st.crc_errors = self.parser.crc_errors
        st.rx_bytes_dropped = self.parser.bytes_dropped
        if latched is not None:
            if latched.t_state_us != self._last_state_us:
                st.late_commands += 1
            h.cmd_u, h.commanded = latched.u, True
            self.guard.command(latched.u, t)

    def _output(self, t: float) -> None:
        """Choose the applied u: newest command or safe_u (watchdog), clamped at u_limit.

        The same safety layer as plant_sim and servo_driver (:class:`ActuatorGuard`).
        """
        h, st, guard = self.held, self.stats, self.guard
        was_safe = guard.active
        u, safe = guard.output(t)
        if safe and not was_safe and h.commanded:
            st.watchdog_trips += 1            # (not the state before the first command)
        h.watchdog = safe
        h.limited = not safe and h.cmd_u is not None and abs(h.cmd_u) > guard.config.u_limit
        if h.limited:
            st.limited_cycles += 1
        if u != self.plant.u:
            self.plant.apply(u)
        h.u = u

    def _integrate(self, t: float) -> bool:
        """Advance the plant to device time t; False if it blew up (stats.diverged set).

        The watchdog is a hardware timer: a gap that outlasts it (a stalled process) gets
        the held input up to the trip and ``safe_u`` after it, and the trip is counted.
        """
        t_trip = self.guard.trip_within(self.plant.t, t)
        if t_trip is not None:
            if not self._advance(t_trip):
                return False
            h = self.held
            h.u = self.guard.trip()
            self.plant.apply(h.u)
            h.watchdog, h.limited = True, False
            if h.commanded:                   # (not the state before the first command)
                self.stats.watchdog_trips += 1
        return self._advance(t)

    def _advance(self, t: float) -> bool:
        """Advance the plant to t with the held input; False if it blew up (stats.diverged set)."""
        dt = t - self.plant.t
        if dt <= 0:
            return True
        try:
            self.plant.advance(dt)
        except DIVERGENCE_ERRORS as exc:
            if not is_divergence(exc):
                raise
            self.stats.diverged = f't={t:.4f} s: {type(exc).__name__}: {exc}'
            return False
        if beyond_limit(self.plant.x):
            self.stats.diverged = f't={t:.4f} s: state {self.plant.x!r}'
            return False
        return True

    def cycle(self, t: float) -> bool:
        """Run one drive cycle at device time t (s since start).

        Args:
            t: Device time; never decreasing.

        Returns:
            False when the plant diverged (the run should stop).
        """
        if not self._integrate(t):
            return False
        self._receive(t)
        self._output(t)
        if self._hello_pending:
            self._hello_pending = False
            self._send_hello()
        h = self.held
        flags = ((FLAG_WATCHDOG if h.watchdog else 0) | (FLAG_LIMITED if h.limited else 0)
                 | (0 if h.commanded else FLAG_RESET))
        t_us = int(round(t * 1e6))
        frame = encode_state(self.spec, self.seq, t_us, flags, self.sensor(self.plant.x), h.u)
        self.seq = next_seq(self.seq)
        self._last_state_us = t_us
        self.stats.cycles += 1
        if self._write(frame):
            self.stats.states_sent += 1
        return True

    # -- the loop ---------------------------------------------------------------
    def run(self) -> DeviceStats:
        """Open (if needed) and run the realtime loop until stop(), the duration, or divergence.

        Returns:
            The counters (also in :attr:`stats`).

        Raises:
            DeviceError: The pseudo-terminal or link cannot be set up.
        """
        self.open()
        self.ready.set()
        cfg, st, period = self.config, self.stats, self.period
        self.plant.apply(cfg.safe_u)                 # power-on: the safe input
        self._t0 = t0 = time.monotonic()
        self._send_hello()
        deadline = t0
        last = None
        while not self._stop.is_set():
            now = time.monotonic()
            t = now - t0
            if cfg.duration is not None and t >= cfg.duration:
                break
            late = now - deadline
            st.max_lateness = max(st.max_lateness, late)
            if late > cfg.overrun:
                st.overruns += 1
            if last is not None:
                st.max_stall = max(st.max_stall, now - last)
            last = now
            if not self.cycle(t):
                break
            deadline += period
            now = time.monotonic()
            if now > deadline + period:              # stalled: skip the missed deadlines
                skip = int((now - deadline) / period)
                st.skipped_deadlines += skip
                deadline += skip * period
            delay = deadline - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        return st
