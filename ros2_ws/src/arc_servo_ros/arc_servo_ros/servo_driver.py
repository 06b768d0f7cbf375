"""servo_driver: a serial servo drive behind the servo topics (the hardware twin of plant_sim).

The node meets plant_sim's topic contract (/servo/state, /servo/plant/timing, progress
and done; no /servo/plant/truth: a real drive has no ground truth), so arc_controller,
trajectory and the recorder run unchanged. It talks to the drive over a serial line
(pyserial) in the protocol of :mod:`arc_servo.hardware.protocol` (docs/protocol.md): the drive
sends one STATE frame per period, the driver answers with COMMAND frames.

* A reader thread blocks on the port and publishes each STATE as soon as it arrives
  (a polling timer would add up to a period of latency). t is the drive's clock mapped
  into the run's time base: offset = host time − drive time, taken at the first frame
  after (re)connecting or after a drive reset, and lowered whenever a frame arrives
  with less delay (the smallest delay is the best estimate of the true offset).
* Commands are validated (layout, finite, time), put through the safety layer
  (:class:`arc_servo.model.safety.ActuatorGuard`: limit, watchdog) and sent at once, stamped
  with the drive time of the state they answer.
* Watchdog: checked once per period, sends ``safety.safe_u`` when no valid command arrived
  for ``safety.watchdog`` seconds (the drive has its own watchdog for a dead host).
* As a process of its own (``main``) the ROS side is one loop that blocks on the command
  subscription (a wait set, at most one period) and takes the commands itself, so neither
  a 1 kHz timer nor a per-message executor pass is paid (:mod:`arc_servo_ros.hotpath`); the
  executor serves the start stamp and parameter services at 20 Hz. In a shared executor
  (tests) a timer at the period runs the watchdog and the callbacks take the commands.
* Link: no STATE for ``link_timeout`` seconds, a read error or a vanished port close
  the port; the reader re-opens it every ``reconnect_period`` seconds, asks for HELLO
  and checks the drive's order, period and scaling against this node's parameters.

Realtime mode only: a drive does not run in simulated time.
"""

from __future__ import annotations

import math
import os
import select
import threading
import time
from collections import OrderedDict
from typing import Any, Callable

from std_msgs.msg import Float64, Float64MultiArray, Int64

from arc_servo import contract
from arc_servo.contract import command_fields, state_fields
from arc_servo.errors import ArcServoError, ScenarioError
from arc_servo.hardware.protocol import (
    FLAG_RANGE,
    FLAG_RESET,
    FLAG_WATCHDOG,
    TYPE_HELLO,
    TYPE_STATE,
    FrameParser,
    ProtocolSpec,
    SeqTracker,
    check_hello,
    decode_hello,
    decode_state,
    encode_command,
    encode_info_request,
    next_seq,
)
from arc_servo.health import Window
from arc_servo.model.safety import ActuatorGuard, parse_safety

from . import common
from .common import LogThrottle, Param, ParameterError, StartGate, Validator, declare, log_watchdog, nest, run_node
from .diagnostics import DiagnosticsPublisher, LoopWindow
from .hotpath import RawWriter, plant_side_topics, serve_loop
from .managed import ManagedLoopNode
from .params import hardware_side_params, scenario_error

LINK_DEFAULTS = {'baud': 1000000, 'link_timeout': 0.1, 'reconnect_period': 0.5, 'hello_timeout': 1.0,
                 'protocol.x_scale': [0.0], 'protocol.u_scale': 0.0}
"""Defaults of the link parameters (also written into params files by the launcher)."""
READ_TIMEOUT = 0.02
"""Seconds the reader waits for bytes before it checks the link's timeout again."""
READ_CHUNK = 4096
"""Bytes taken from the port per read (a STATE frame of order 2 is 31)."""
OFFSET_CREEP = 5e-4
"""How fast (s per s of drive time) the clock offset may rise: 10× a crystal's 50 ppm."""


class ServoDriver(ManagedLoopNode):
    """Serial servo-drive node (see the module docstring).

    Keyword arguments go to rclpy's Node; a ParameterError at construction means
    an invalid parameter (the message names it), or lockstep mode.
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__('servo_driver', **kwargs)
        self.log_every = LogThrottle()
        values = declare(self, hardware_side_params() + [
            Param('port', '/tmp/arc_servo_tty', 'serial device of the drive (or the virtual drive\'s link)'),
            Param('baud', LINK_DEFAULTS['baud'], 'baud rate (ignored by pseudo-terminals and USB CDC)',
                  1200, 100000000),
            Param('link_timeout', LINK_DEFAULTS['link_timeout'], 'seconds without a STATE frame before the link '
                  'counts as lost', 0.005, 60.0),
            Param('reconnect_period', LINK_DEFAULTS['reconnect_period'], 'seconds between attempts to re-open '
                  'a lost link', 0.01, 60.0),
            Param('hello_timeout', LINK_DEFAULTS['hello_timeout'], 'seconds to wait for the drive\'s HELLO after '
                  'opening', 0.01, 60.0),
            Param('protocol.x_scale', LINK_DEFAULTS['protocol.x_scale'],
                  'state units per count, one per component ([0.0]: ProtocolSpec.default)'),
            Param('protocol.u_scale', LINK_DEFAULTS['protocol.u_scale'],
                  'command units per count (0: ProtocolSpec.default)', 0.0, 1e9),
        ])
        self.mode = values['mode']
        if self.mode != 'realtime':
            raise ParameterError("parameter 'mode': servo_driver runs in realtime mode only "
                                 '(a drive does not follow simulated time)')
        self.period = values['period']
        self.duration = values['duration']
        self.n = int(values['plant.order'])
        try:
            self.guard = ActuatorGuard(parse_safety(nest(values, 'safety')))
        except ScenarioError as exc:
            raise scenario_error(exc) from None
        default = ProtocolSpec.default(self.n)
        xs = values['protocol.x_scale']
        try:
            self.spec = ProtocolSpec(self.n, default.x_scale if xs == [0.0] else tuple(float(v) for v in xs),
                                     values['protocol.u_scale'] or default.u_scale)
        except ArcServoError as exc:
            raise ParameterError(f"parameter 'protocol.x_scale': {exc}") from None
        self.port_name = values['port']
        if not self.port_name:
            raise ParameterError("parameter 'port': a serial device is required")
        self.baud = values['baud']
        self.link_timeout = values['link_timeout']
        self.reconnect_period = values['reconnect_period']
        self.hello_timeout = values['hello_timeout']
        self.period_us = int(round(self.period * 1e6))

        self.lock = threading.Lock()          # serial writes and the shared state below
        self.last_rx = time.monotonic()
        self.ser: Any = None
        self.parser = FrameParser()
        self.seqs = SeqTracker()
        self.tx_seq = 0
        self.offset: float | None = None       # host t − drive t
        self.sent_states: OrderedDict[float, int] = OrderedDict()   # published t -> drive t_us
        self.last_state_t = math.nan
        self.last_t_us = -1
        self.answered_t = math.nan            # t_state of the newest command sent
        self.latency = math.nan
        self.t_prev_dev = math.nan
        self.k = 0
        self.late_total = 0
        self.finished_run = False
        self.safe = False
        self.links = 0                         # successful (re)connections
        self.link_losses = 0
        self.resets = 0
        self.range_flags = 0
        self.unknown_state = 0
        self._link_error: str | None = None    # set by a failed write; the reader drops the link

        self.cmd_valid = Validator(self, contract.TOPIC_COMMAND, command_fields())
        # pre-serialized (arc_servo_ros.hotpath): the reader thread publishes 2 messages per cycle
        self.out_state = RawWriter(self.create_publisher(Float64MultiArray, contract.TOPIC_STATE, common.QOS_PUBLISH),
                                   state_fields(self.n))
        self.out_timing, self.pub_done, self.pub_progress, self.commands = plant_side_topics(
            self, self.cmd_valid, self.on_command_raw)
        self.gate = StartGate(self, self.on_start, values['start_immediately'], values['wait_matched'])
        self.window = LoopWindow(self.period)
        self._links_lost = 0
        self.diagnostics = DiagnosticsPublisher(self, values, self._diagnostics_window, hardware_id=self.port_name)
        self.watchdog_timer = None
        self.own_loop = False       # set by spin_polling: the loop, not a timer, runs the watchdog
        self._running = True
        self.reader = threading.Thread(target=self._reader_loop, name='servo_driver_reader', daemon=True)
        self.reader.start()
        self.start_managed(values['autostart'])

    # -- helpers ----------------------------------------------------------------
    def _send(self, u: float, t_state: float | None) -> bool:
        """Write one COMMAND frame answering the state published at t_state.

        ``t_state`` None: the node's own (safe) command, stamped with the newest state. A
        command for a state this node does not know (older than the last 256, or from a
        stray publisher) is not sent: stamped as current it would pass for on time.
        """
        with self.lock:
            if self.ser is None or self._link_error:
                return False
            t_us = self.last_t_us if t_state is None else self.sent_states.get(t_state)
            if t_us is None:
                self.unknown_state += 1
                if self.log_every('unknown state'):
                    self.get_logger().warning(f'command for a state not sent by this drive (t_state = {t_state}); '
                                              f'not forwarded ({self.unknown_state} so far)')
                return False
            frame = encode_command(self.spec, self.tx_seq, max(t_us, 0), u)
            self.tx_seq = next_seq(self.tx_seq)
            try:
                self._write(frame)
            except Exception as exc:          # noqa: BLE001 - pyserial raises several types
                # only the reader thread closes the port (it may be blocked in read())
                self._link_error = f'write failed: {exc}'
                return False
        return True

    def _write(self, frame: bytes) -> None:
        """Write one frame to the port (lock held): one ``os.write``; pyserial only for a full buffer.

        pyserial's ``write`` follows every write with a ``select`` for writability and its
        timeout objects, once per command at 1 kHz; the port is non-blocking, so a write that
        does not fit now goes to pyserial, which waits up to ``write_timeout``.

        Raises:
            OSError: The port failed (``serial.SerialException`` from pyserial's wait).
        """
        try:
            n = os.write(self.ser.fileno(), frame)
        except BlockingIOError:
            n = 0
        if n < len(frame):
            self.ser.write(frame[n:])

    # -- link -------------------------------------------------------------------
    def _open(self) -> bool:
        """Open the port, ask for HELLO and check it; True on success."""
        import serial  # noqa: PLC0415 - pyserial, only the driver needs it

        try:
            ser = serial.Serial(self.port_name, self.baud, timeout=READ_TIMEOUT, write_timeout=0.05)
        except (serial.SerialException, OSError, ValueError) as exc:
            if self.log_every('cannot open', 5.0):
                self.get_logger().warning(f'cannot open {self.port_name}: {exc}; retrying every '
                                          f'{self.reconnect_period} s')
            return False
        parser = FrameParser()
        deadline = time.monotonic() + self.hello_timeout
        try:
            ser.reset_input_buffer()
            ser.write(encode_info_request(0))   # pyserial drops pending input on open: ask again
            while time.monotonic() < deadline and self._running:
                for frame in parser.feed(ser.read(ser.in_waiting or 1)):
                    if frame.type == TYPE_HELLO and self._running:
                        check_hello(self.spec, decode_hello(frame), self.period_us)
                        with self.lock:
                            self.ser, self.parser, self._link_error = ser, parser, None
                            self._new_epoch()
                            self.last_rx = time.monotonic()
                        self.links += 1
                        self.get_logger().info(f'link up on {self.port_name} (connection {self.links})')
                        return True
        except ArcServoError as exc:
            self.get_logger().error(f'drive on {self.port_name} does not match this node: {exc}')
        except (serial.SerialException, OSError) as exc:
            if self.log_every('link error', 5.0):
                self.get_logger().warning(f'{self.port_name}: {exc}')
        else:
            if self.log_every('no hello'):
                self.get_logger().warning(f'no HELLO from {self.port_name} within {self.hello_timeout} s')
        ser.close()
        return False

    def _new_epoch(self) -> None:
        """A new link or a restarted drive: its clock and SEQ start over (lock held)."""
        self.seqs.reset()
        self.offset = None
        self.sent_states.clear()
        self.t_prev_dev = math.nan
        self.last_t_us = -1

    def _drop_link_locked(self, why: str) -> None:
        """Close the port (lock held); the reader re-opens it."""
        if self.ser is not None:
            try:
                self.ser.close()
            except Exception:                 # noqa: BLE001
                pass
            self.ser = None
            self.link_losses += 1
            self.get_logger().error(f'link to {self.port_name} lost ({why}); reconnecting')

    def _reader_loop(self) -> None:
        """Thread: keep the link up, parse frames, publish states."""
        while self._running:
            if self.ser is None:
                if not self._open():
                    time.sleep(self.reconnect_period)
                continue
            if self._link_error:
                with self.lock:
                    self._drop_link_locked(self._link_error)
                continue
            try:
                data = self._read_available()
            except Exception as exc:          # noqa: BLE001 - SerialException, OSError, TypeError on close
                with self.lock:
                    if self.ser is not None:
                        self._drop_link_locked(f'read failed: {exc}')
                continue
            now = time.monotonic()
            if data:
                for frame in self.parser.feed(data):
                    if frame.type == TYPE_STATE:
                        self.last_rx = now
                        self._on_frame(frame)
                    elif frame.type == TYPE_HELLO:      # unasked: the drive (re)booted
                        self._drive_reset('HELLO while linked')
            if now - self.last_rx > self.link_timeout:
                with self.lock:
                    self._drop_link_locked(f'no STATE for {now - self.last_rx:.3f} s')

    def _read_available(self) -> bytes:
        """The bytes the port holds, after waiting up to ``READ_TIMEOUT`` for the first (reader thread).

        One ``select`` and one ``os.read`` on the port's descriptor instead of pyserial's
        ``read`` (a Python loop around select with its timeout objects, two calls per STATE
        frame): the reader's CPU per frame from the virtual drive went from 77 to 58 µs
        (medians of 3 × 3,000 frames, 2026-12-15, the 2-core VM), and it holds the GIL the
        ROS thread needs for less. pyserial still opens and configures the port.

        Raises:
            OSError: The port failed or vanished (the caller drops the link).
            serial.SerialException: Readable, but no data: the device was disconnected.
        """
        fd = self.ser.fileno()
        if not select.select([fd], [], [], READ_TIMEOUT)[0]:
            return b''
        try:
            data = os.read(fd, READ_CHUNK)
        except BlockingIOError:               # the port is non-blocking: nothing after all
            return b''
        if not data:
            import serial  # noqa: PLC0415 - pyserial, only the driver needs it
            raise serial.SerialException('readable but no data (device disconnected?)')
        return data

    def _on_frame(self, frame: Any) -> None:
        """One STATE frame: map its time, publish /servo/state and the cycle's timing."""
        try:
            st = decode_state(self.spec, frame)
        except ArcServoError as exc:
            if self.log_every('bad frame'):
                self.get_logger().error(f'bad STATE frame: {exc}')
            return
        if 0 <= st.t_us < self.last_t_us and (st.has(FLAG_RESET) or self.last_t_us - st.t_us > 100_000):
            self._drive_reset('its clock went back')
        if not self.seqs.update(st.seq):
            return                            # duplicate or out of order
        host = self.gate.now() if self.gate.started else math.nan
        t_dev = st.t_us * 1e-6
        if st.has(FLAG_RANGE):
            self.range_flags += 1
            if self.log_every('range'):
                self.get_logger().error(f'drive reports a value beyond the i32 range ({self.range_flags} frames)')
        if not self.gate.started or self.finished_run:
            self.last_t_us = st.t_us
            return
        dt = t_dev - self.t_prev_dev if self.t_prev_dev == self.t_prev_dev else 0.0   # (NaN: first frame)
        self.t_prev_dev = t_dev
        if self.offset is None:
            self.offset = host - t_dev
        else:
            # The least-delayed frame gives the offset; it may creep up by OFFSET_CREEP
            # (s/s) so that a drive clock slower than the host's is followed.
            self.offset = min(self.offset + OFFSET_CREEP * max(dt, 0.0), host - t_dev)
        t = t_dev + self.offset
        if t < 0.0 or t <= self.last_state_t:
            # before t = 0, or a lower offset estimate would move t back: skip the frame
            self.last_t_us = st.t_us
            return
        if t >= self.duration - 0.5 * self.period:
            self.finish()
            return
        with self.lock:
            self.sent_states[t] = st.t_us
            while len(self.sent_states) > 256:
                self.sent_states.popitem(last=False)
            self.last_t_us = st.t_us
            prev_state = self.last_state_t
            self.last_state_t = t
        # on time: the command answering the previous state was sent before this state came
        on_time = 1.0 if self.answered_t == prev_state else 0.0
        if self.k > 0 and not on_time:
            self.late_total += 1
        self.out_state.publish((t, *st.x))
        safe = self.guard.active or st.has(FLAG_WATCHDOG)
        self.out_timing.publish((t, dt, on_time, on_time, self.latency, t - self.answered_t, float(self.late_total),
                                 float(self.cmd_valid.invalid), float(safe), float(self.guard.trips),
                                 float(self.guard.limited)))
        if self.k % 100 == 0:
            self.pub_progress.publish(Float64(data=t))
        self.k += 1

    # -- ROS side ---------------------------------------------------------------
    def _drive_reset(self, why: str) -> None:
        """The drive restarted behind an open link: start a new epoch of its clock and SEQ."""
        with self.lock:
            self._new_epoch()
        self.resets += 1
        self.get_logger().warning(f'drive restarted ({why}); re-synchronising (reset {self.resets})')

    def _diagnostics_window(self, seconds: float) -> tuple[Window, dict[str, str]]:
        """Counters of the last diagnostics window (arc_servo_ros.diagnostics)."""
        window = self.window.close(seconds, self.gate.started and not self.finished_run,
                                   {'cycles': self.k, 'late': self.late_total, 'invalid': self.cmd_valid.invalid,
                                    'trips': self.guard.trips},
                                   watchdog_active=self.safe)
        lost, self._links_lost = self.link_losses - self._links_lost, self.link_losses
        return window, {'link_losses': str(lost), 'connections': str(self.links), 'resets': str(self.resets),
                        'state_frames_lost': str(self.seqs.lost), 'crc_errors': str(self.parser.crc_errors)}

    def on_start(self) -> None:
        """t = 0: arm the watchdog timer."""
        self.get_logger().info(f'start: realtime, drive on {self.port_name}, {self.duration} s')
        self.guard.arm(self.gate.now())
        if not self.own_loop:
            self.watchdog_timer = self.create_timer(self.period, self.on_watchdog)

    def on_loop_activate(self) -> None:
        """Activate: the controller gets one watchdog time for its first command, as at t = 0."""
        if self.gate.started:
            self.guard.arm(self.gate.now())

    def on_command_raw(self, raw: bytes) -> None:
        """Validate, limit and forward a serialized command to the drive."""
        data = self.commands.decode(raw)
        if data is None or self.finished_run or not self.gate.started or not self.active:
            return
        _, u, t_state = data
        now = self.gate.now()
        u = self.guard.command(u, now)
        if self._send(u, t_state):
            if t_state > self.answered_t or self.answered_t != self.answered_t:
                self.answered_t = t_state
                self.latency = now - t_state
                self.window.latency(self.latency)      # the window's median, not the newest value

    def on_loop_deactivate(self) -> None:
        """Deactivate: the drive gets the safe command now; commands are ignored until activate."""
        self._send(self.guard.config.safe_u, None)

    def on_watchdog(self) -> None:
        """No valid command for safety.watchdog seconds: send the safe command."""
        if self.finished_run:
            return
        now = self.gate.now()
        if now >= self.duration + 0.5:            # the drive fell silent at the end: end anyway
            self.finish()
            return
        if not self.active:                       # the deactivate sent the safe command already
            return
        u, safe = self.guard.output(now)
        if safe:
            self._send(u, None)
        if safe != self.safe:
            self.safe = safe
            log_watchdog(self, safe, now, u, self.guard)

    def finish(self) -> None:
        """End of the run: safe command, announce done."""
        if self.finished_run:
            return
        self.finished_run = True
        self._send(self.guard.config.safe_u, None)
        self.pub_progress.publish(Float64(data=self.last_state_t))
        self.pub_done.publish(Int64(data=self.k))
        self.get_logger().info(
            f'done after {self.k} states; {self.cmd_valid.invalid} invalid commands, {self.late_total} late, '
            f'{self.guard.trips} watchdog trips, {self.links} connections, {self.link_losses} link losses, '
            f'{self.seqs.lost} STATE frames lost, {self.parser.crc_errors} CRC errors')

    def close(self) -> None:
        """Shutdown: leave the drive at the safe command and close the port."""
        self._running = False
        self._send(self.guard.config.safe_u, None)
        self.reader.join(timeout=self.hello_timeout + self.reconnect_period + 1.0)
        with self.lock:
            if self.ser is not None:
                self.ser.close()
                self.ser = None


    def spin_polling(self, stop: Callable[[], bool]) -> None:
        """Process mode: wait for commands (at most a period), forward them, run the watchdog; until ``stop()``.

        Args:
            stop: True once SIGINT/SIGTERM arrived.
        """
        self.own_loop = True

        def take() -> None:
            while (got := self.commands.take()) is not None:
                self.on_command_raw(got[0])

        serve_loop(self, [self.commands.subscription], stop, take, period=self.period, on_period=self.on_watchdog)


def main(args: list[str] | None = None) -> int:
    """Console script ``servo_driver``."""
    return run_node(ServoDriver, args, polling=True)


if __name__ == '__main__':
    raise SystemExit(main())
