"""plant_sim: the simulated plant, backlash (2) plus dynamics (1), behind the servo topics.

Realtime mode: a wall-clock timer at 1/period. At each tick the plant integrates over
the *real* elapsed time with the held w (a stalled process does not stop the physics; a
gap longer than ``safety.watchdog`` switches to the safe command at the watchdog's time,
as a drive's hardware watchdog would), then latches the newest valid command (a drive
that updates its output once per cycle: the command computed from state k acts from
tick k+1, one period of loop delay), and
publishes /servo/state, /servo/plant/truth and /servo/plant/timing.

As a process of its own (``main``) the realtime plant runs a deadline loop instead of the
timer (:mod:`arc_servo_ros.hotpath`): absolute deadlines on the monotonic clock, overruns
counted, the newest command taken from the subscription directly, and the three loop
topics published as pre-serialized CDR; the executor only serves the start stamp and the
parameter services, at 20 Hz. In a shared executor (tests) the timer drives the ticks.

Lockstep mode: simulated time. Step k publishes /clock and /servo/state at t = kT, waits
for the command computed from that state, applies it at t_k (no loop delay), integrates
T and moves on: deterministic, and sample for sample the offline simulator.

``interface:=ros2_control`` (realtime): plant_sim plays a ros2_control robot for
:mod:`arc_servo_ros.ros2_control_bridge`: it publishes ``sensor_msgs/JointState`` of
``joint`` on ``state_topic`` (the sensor's x1, x2; stamp = wall time of the sample) instead of
/servo/state, and takes the joint's value of the ``Float64MultiArray`` on ``command_topic``
instead of /servo/command; truth stays, timing, progress and done are the bridge's.
"""

from __future__ import annotations

import math
import time
from collections import deque
from typing import Any, Callable

from rclpy.serialization import deserialize_message
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray, Int64

from arc_servo.bag.codec import encode_clock
from arc_servo.contract import (
    TOPIC_CLOCK,
    TOPIC_COMMAND,
    TOPIC_STATE,
    TOPIC_TRUTH,
    command_fields,
    state_fields,
    truth_fields,
)
from arc_servo.errors import ScenarioError
from arc_servo.health import Window
from arc_servo.model.divergence import DIVERGENCE_ERRORS, beyond_limit, is_divergence
from arc_servo.model.plant import Plant
from arc_servo.model.safety import ActuatorGuard, parse_safety
from arc_servo.model.sensor import Sensor, parse_sensor
from arc_servo.runstatus import DONE_DIVERGED, EXIT_DIVERGED
from arc_servo.scenario import PLANT_KEYS, parse_plant_spec, parse_plant_truth

from . import common
from .common import Param, ParameterError, StartGate, Validator, declare, log_watchdog, nest, run_node
from .diagnostics import DiagnosticsPublisher, LoopWindow, diagnostics_params
from .hotpath import Deadlines, RawWriter, deadline_loop, plant_side_topics, raw_publish, serve_loop, take_message
from .managed import ManagedLoopNode, lifecycle_params
from .params import common_params, scenario_error, section_params
from .ros2_control_io import (
    INTERFACES,
    QOS_HARDWARE,
    JointCommandCheck,
    JointCommandReader,
    JointStateWriter,
    NoTopic,
    Ros2ControlSetup,
    ros2_control_params,
)


class PlantSim(ManagedLoopNode):
    """Simulated plant node (see the module docstring).

    Keyword arguments go to rclpy's Node; a ParameterError at construction means
    an invalid parameter (the message names it).
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__('plant_sim', **kwargs)
        values = declare(self, common_params() + section_params('plant') + section_params('sensor')
                         + section_params('safety') + diagnostics_params() + lifecycle_params() + [
            Param('state_subscribers', 1, 'lockstep: readers of /servo/state to wait for before step 0', 0, 100),
            Param('inject.command_delay', 0.0, 'realtime: extra seconds before a command can be '
                  'latched (a slow link)', 0.0, 1.0),
            Param('inject.stall_period', 0.0, 'realtime: stall the plant process every this many '
                  'seconds (0: never)', 0.0, 1e6),
            Param('inject.stall_duration', 0.0, 'realtime: length of each injected stall (s)', 0.0, 10.0),
            Param('recorder_lag', 0.0, 'lockstep: simulated seconds the plant may run ahead of '
                  'the recorder (0: do not wait for a recorder)', 0.0, 1e6),
            Param('interface', INTERFACES[0], 'servo: /servo/state and /servo/command; ros2_control: realtime, '
                  'the hardware side of ros2_control_bridge (JointState on state_topic, commands from '
                  'command_topic)', choices=INTERFACES),
        ] + ros2_control_params())
        self.state_subscribers = values['state_subscribers']
        self.recorder_lag = values['recorder_lag']
        self.recorder_t = -math.inf
        self.held_state: float | None = None
        self.mode = values['mode']
        self.period = values['period']
        self.duration = values['duration']
        pl = nest(values, 'plant')
        try:
            spec = parse_plant_spec({k: v for k, v in pl.items() if k in PLANT_KEYS})
            params, substeps = parse_plant_truth(pl, spec)
            self.sensor = Sensor(parse_sensor(nest(values, 'sensor'), spec.order))
            self.guard = ActuatorGuard(parse_safety(nest(values, 'safety')))
        except ScenarioError as exc:
            raise scenario_error(exc) from None
        self.plant = Plant.from_params(spec, params, period=self.period, substeps=substeps)
        self.safe = False
        self.n = spec.order
        self.steps = int(round(self.duration / self.period))
        self.k = 0
        self.finished_run = False
        self.pending: deque[tuple[float, float, float]] = deque(maxlen=1000)   # (u, t_state, t_arrival)
        self.fed: list[float] = []          # arrivals of the commands latched at this tick (reused: no allocation)
        self.command_delay = values['inject.command_delay']
        self.stall_period = values['inject.stall_period']
        self.stall_duration = values['inject.stall_duration']
        self.next_stall = self.stall_period if self.stall_period > 0 else math.inf
        self.stalls_injected = 0
        self.applied_t_state = math.nan
        self.applied_latency = math.nan
        self.last_state_t = math.nan
        self.late_total = 0
        self.exit_code = 0
        self.interface = values['interface']
        if self.interface == 'ros2_control':   # the robot behind arc_servo_ros.ros2_control_bridge
            if self.mode != 'realtime':
                raise ParameterError("parameter 'interface': ros2_control runs in realtime mode only")
            hw = Ros2ControlSetup.from_values(values).checked(self.n)
            self.cmd_valid = JointCommandCheck(self, hw.command_topic, hw.joints_in_command, hw.joint_index)
            self.pub_state = self.create_publisher(JointState, hw.state_topic, QOS_HARDWARE)
            self.out_state = JointStateWriter(self.pub_state, hw.joint, self.n, lambda: self.gate.t0_ns)
        else:
            self.cmd_valid = Validator(self, TOPIC_COMMAND, command_fields())
            self.pub_state = self.create_publisher(Float64MultiArray, TOPIC_STATE, common.QOS_PUBLISH)
            self.out_state = RawWriter(self.pub_state, state_fields(self.n))
        self.out_truth = RawWriter(self.create_publisher(Float64MultiArray, TOPIC_TRUTH, common.QOS_PUBLISH),
                                   truth_fields())
        if self.interface == 'ros2_control':
            # hardware: its commands carry no stamp and it announces no run; the bridge, the plant
            # side of the loop, publishes the timing, progress and done
            self.out_timing = self.pub_done = self.pub_progress = NoTopic()
            self.commands = JointCommandReader(self.create_subscription(
                Float64MultiArray, hw.command_topic, self.on_command_raw, common.QOS_LATEST, raw=True),
                self.cmd_valid, lambda: self.last_state_t)
        else:
            self.out_timing, self.pub_done, self.pub_progress, self.commands = plant_side_topics(
                self, self.cmd_valid, self.on_command_raw, lockstep=self.mode == 'lockstep')
        self.pub_clock = (self.create_publisher(Clock, TOPIC_CLOCK, common.QOS_PUBLISH)
                          if self.mode == 'lockstep' else None)
        self.publish_clock = raw_publish(self.pub_clock) if self.pub_clock is not None else None   # once per step
        self.recorder_progress = (
            self.create_subscription(Float64, common.TOPIC_RECORDER_PROGRESS, self.on_recorder, common.QOS_CONTROL)
            if self.mode == 'lockstep' and self.recorder_lag > 0 else None)
        self.timer = None
        self.deadlines: Deadlines | None = None
        self.own_loop = False       # set by spin_polling: the deadline loop, not the timer, ticks
        # the window of /diagnostics: counters at its start, latencies of its latched commands
        self.window = LoopWindow(self.period)
        self.diagnostics = DiagnosticsPublisher(self, values, self._diagnostics_window)
        self.gate = StartGate(self, self.on_start, values['start_immediately'], values['wait_matched'])
        self.start_managed(values['autostart'])

    # -- common -----------------------------------------------------------------
    def on_start(self) -> None:
        """t = 0: publish the first state (lockstep) or start the wall-clock timer."""
        self.get_logger().info(f'start: mode={self.mode}, {self.steps} steps of {self.period} s')
        now = max(self.gate.now(), 0.0)
        if self.mode == 'realtime' and now > 0.0:
            # Started (or restarted) after t = 0: the plant starts from x0 now, in the run's
            # time base, instead of integrating the time it did not exist.
            self.plant.t = now
            self.get_logger().warning(f'joined the run at t = {now:.3f} s')
        self.guard.arm(now)
        if self.mode == 'lockstep':
            # Step 0 only once its readers are matched: the gate opened when the launcher
            # saw the graph, but this writer's own matching may lag, and a lost step 0
            # would stop the loop for good (reliable delivery covers every later step).
            self.timer = self.create_timer(0.01, self.lockstep_begin)
        elif not self.own_loop:
            self.timer = self.create_timer(self.period, self.on_tick)

    def _diagnostics_window(self, seconds: float) -> tuple[Window, dict[str, str]]:
        """Counters of the last diagnostics window (arc_servo_ros.diagnostics)."""
        missed = self.deadlines.missed if self.deadlines is not None else 0
        window = self.window.close(seconds, self.gate.started and not self.finished_run,
                                   {'cycles': self.k, 'late': self.late_total, 'invalid': self.cmd_valid.invalid,
                                    'trips': self.guard.trips, 'missed': missed},
                                   realtime=self.mode == 'realtime', watchdog_active=self.safe)
        state = 'done' if self.finished_run else ('running' if self.gate.started else 'waiting for the start stamp')
        return window, {'state': state, 'mode': self.mode, 't': f'{self.last_state_t:.3f}',
                        'steps': str(self.k), 'limited_commands': str(self.guard.limited)}

    def on_loop_activate(self) -> None:
        """Activate: the controller gets one watchdog time for its first command, as at t = 0."""
        if self.gate.started:
            self.guard.arm(self.gate.now())

    def on_loop_deactivate(self) -> None:
        """Deactivate: the safe command acts from now (realtime; in lockstep the plant waits)."""
        self.pending.clear()
        if self.mode == 'realtime' and self.gate.started and not self.finished_run:
            self.plant.apply(self.guard.config.safe_u)
            self.safe = True

    def on_recorder(self, msg: Float64) -> None:
        """Lockstep flow control: release a held step once the recorder is close enough."""
        self.recorder_t = max(self.recorder_t, msg.data)
        if self.held_state is not None and self.held_state - self.recorder_t <= self.recorder_lag:
            t, self.held_state = self.held_state, None
            self.publish_state(t)

    def lockstep_begin(self) -> None:
        """Lockstep: publish step 0 once ``state_subscribers`` readers are matched."""
        if self.pub_state.get_subscription_count() >= self.state_subscribers:
            self.timer.cancel()
            self.publish_state(0.0)

    def publish_state(self, t: float) -> None:
        """Publish x(t) (and then /clock in lockstep: the state is on the critical path)."""
        self.out_state.publish((t, *self.sensor(self.plant.x)))   # what the sensor reports
        self.last_state_t = t
        if self.publish_clock is not None:
            self.publish_clock(encode_clock(int(round(t * 1e9))))
        if self.k % 100 == 0:
            self.pub_progress.publish(Float64(data=t))

    def truth(self, t: float) -> list[float]:
        """What acts on the plant from t: u applied, w, d_b, Δ (simulation truth)."""
        pl = self.plant
        return [t, pl.u, pl.w, pl.d_b, pl.disturbance()]

    def publish_truth(self, row: list[float]) -> None:
        """Publish one truth row."""
        self.out_truth.publish(row)

    def finish(self) -> None:
        """Stop stepping and announce the end of the run."""
        self.finished_run = True
        if self.timer is not None:
            self.timer.cancel()
        self.pub_progress.publish(Float64(data=self.last_state_t))   # the final t, for the launcher
        # the step count; a diverged loop says so (arc_servo.runstatus: the bag is not complete)
        self.pub_done.publish(Int64(data=DONE_DIVERGED if self.exit_code == EXIT_DIVERGED else self.k))
        overruns = (f'; {self.deadlines.overruns} overruns ({self.deadlines.missed} deadlines missed)'
                    if self.deadlines is not None else '')
        self.get_logger().info(f'done after {self.k} steps; {self.cmd_valid.invalid} invalid commands, '
                               f'{self.late_total} late{overruns}')

    def diverge(self, t: float, why: str) -> None:
        """The simulated loop blew up: stop the run and exit with code 3 (no quiet garbage)."""
        self.get_logger().error(f'closed loop diverged at t={t:.4f} s ({why}); stopping')
        self.exit_code = EXIT_DIVERGED
        self.finish()

    def integrate(self, dt: float, t: float) -> bool:
        """Advance the plant by dt; False (and the run stopped) if the state blew up."""
        try:
            self.plant.advance(dt)
        except DIVERGENCE_ERRORS as exc:
            if not is_divergence(exc):     # a bug, not a blow-up (arc_servo.model.divergence)
                raise
            self.diverge(t, f'{type(exc).__name__}: {exc}, u={self.plant.u!r}')
            return False
        if beyond_limit(self.plant.x):
            self.diverge(t, f'state {self.plant.x!r}, u={self.plant.u!r}')
            return False
        return True

    def integrate_gap(self, t: float, fed: list[float]) -> bool:
        """Integrate from the last tick to t; False (and the run stopped) if the state blew up.

        A drive's watchdog is a hardware timer: when the gap (a stalled process) outlasts
        it, the held command acts up to the trip and the safe command after it, and the
        trip is counted (``ActuatorGuard.trip_within``), instead of the held command acting
        over the whole gap.

        Args:
            t: Now.
            fed: When the commands latched at t arrived: each fed the watchdog.
        """
        pl = self.plant
        t_trip = self.guard.trip_within(pl.t, t, fed) if self.active else None
        if t_trip is not None:
            if not self.integrate(t_trip - pl.t, t_trip):
                return False
            u_safe = self.guard.trip()
            pl.apply(u_safe)
            self.safe = True
            log_watchdog(self, True, t_trip, u_safe, self.guard, 'applying')
        return self.integrate(t - pl.t, t)

    def on_command_message(self, raw: bytes, info: Any) -> None:
        """The command subscription's callback in the node's own loop: with the middleware's receive time.

        A command that an executor pass takes instead of the loop must keep its arrival time:
        with the time of the pass instead, one answered just before an injected 100 ms stall
        counted as arriving at its end, fed the watchdog then, and the stall showed no safe
        command (tests/ros/test_ros_e2e.py). Only for rclpy's SingleThreadedExecutor: the
        EventsExecutor of a shared executor (the in-process tests) cannot call a callback with
        message info on a raw subscription (``SystemError``), and calls back on arrival anyway.

        Args:
            raw: The serialized message.
            info: rclpy's message info (``received_timestamp``, ns of the system clock).
        """
        self.on_command_raw(raw, info['received_timestamp'])

    def own_commands(self) -> None:
        """A loop of this node's own (SingleThreadedExecutor) serves it: commands keep their arrival time."""
        self.commands.subscription.callback = self.on_command_message      # see on_command_message

    def on_command_raw(self, raw: bytes, received_ns: int | None = None) -> None:
        """Validate a serialized command; lockstep applies it, realtime keeps it for the next tick.

        Args:
            raw: The serialized message.
            received_ns: When the middleware received it (system clock); default: now.
        """
        data = self.commands.decode(raw)
        if self.finished_run or not self.gate.started or not self.active:   # not active: no command acts
            return
        if data is None:
            if self.mode != 'lockstep':
                return
            try:
                values = deserialize_message(raw, Float64MultiArray).data
            except Exception:  # noqa: BLE001 - undecodable: not a command for this step either
                return
            if (len(values) == 3
                    and abs(values[2] - self.k * self.period) <= 1e-7 * self.period):
                # The only command for this step is unusable: the loop cannot go on.
                self.diverge(self.k * self.period, f'invalid command {list(values)!r} for the current step')
            return
        _, u, t_state = data
        if self.mode == 'lockstep':
            t_k = self.k * self.period
            if abs(t_state - t_k) > 1e-7 * self.period:
                return                      # not for the current step
            self.plant.apply(self.guard.command(u, t_k))    # the limit; no watchdog in simulated time
            truth = self.truth(t_k)
            if not self.integrate(self.period, t_k):
                return
            self.k += 1
            if self.k < self.steps:
                t_next = self.k * self.period
                if self.recorder_lag > 0 and t_next - self.recorder_t > self.recorder_lag:
                    self.held_state = t_next          # flow control: let the recorder catch up
                else:
                    self.publish_state(t_next)        # next step first: critical path
            self.publish_truth(truth)
            if self.k >= self.steps:
                self.finish()
        else:
            now = self.gate.now() if received_ns is None else (received_ns - self.gate.t0_ns) * 1e-9
            self.pending.append((u, t_state, now))

    # -- realtime ---------------------------------------------------------------
    def on_tick(self) -> None:
        """One drive cycle: integrate the real elapsed time, latch the command, publish."""
        t = self.gate.now()
        if t < 0.0:
            return
        if t >= self.duration - 0.5 * self.period:
            self.finish()
            return
        pl = self.plant
        dt = t - pl.t
        # The newest command that has arrived (and, with an injected delay, aged enough): it
        # acts from this tick on, as a drive updates its output once per cycle.
        latched = None
        if not self.active:              # managed and not active: nothing is latched
            self.pending.clear()
        fed = self.fed
        fed.clear()
        while self.pending and self.pending[0][2] + self.command_delay <= t:
            latched = self.pending.popleft()
            fed.append(latched[2] + self.command_delay)      # each arrival fed the drive's watchdog
        if dt > 0 and not self.integrate_gap(t, fed):     # with w held since the last tick
            return
        on_time = fresh = 0.0
        if latched is not None:
            fresh = 1.0
            u, t_state, t_arr = latched
            on_time = 1.0 if t_state == self.last_state_t else 0.0
            # the command reaches the drive now (after the injected link delay): it feeds the
            # watchdog and is limited from here
            self.guard.command(u, t_arr + self.command_delay)
            self.applied_t_state, self.applied_latency = t_state, t_arr + self.command_delay - t_state
            self.window.latency(self.applied_latency)
        # Watchdog: no valid command for safety.watchdog seconds -> safe_u.
        u_out, safe = self.guard.output(t)
        if not self.active:
            u_out, safe = self.guard.config.safe_u, True
        if latched is not None or safe != self.safe:
            pl.apply(u_out)
            if safe != self.safe:
                self.safe = safe
                if not self.active:
                    self.get_logger().info(f'not active: safe u = {u_out} applied at t = {t:.3f} s')
                else:
                    log_watchdog(self, safe, t, u_out, self.guard, 'applying')
        if self.k > 0 and not on_time:
            self.late_total += 1
        self.publish_state(t)
        self.publish_truth(self.truth(t))
        self.out_timing.publish((t, dt, on_time, fresh, self.applied_latency, t - self.applied_t_state,
                                 float(self.late_total), float(self.cmd_valid.invalid), float(safe),
                                 float(self.guard.trips), float(self.guard.limited)))
        self.k += 1
        if t >= self.next_stall:                  # injected stall: the process stops, physics goes on
            self.next_stall += self.stall_period
            self.stalls_injected += 1
            time.sleep(self.stall_duration)


    def spin_polling(self, stop: Callable[[], bool]) -> None:
        """Process mode: the realtime deadline loop, or the lockstep wait-set loop, until ``stop()``.

        Args:
            stop: True once SIGINT/SIGTERM arrived.
        """
        if self.mode == 'lockstep':
            # Event-driven: each step waits for its command, taken from the reader like the
            # controller's states (the same speed as an executor dispatch per command here,
            # docs/benchmarks.md; one loop shape for every plant side).
            hot = [self.commands.subscription]
            if self.recorder_progress is not None:
                hot.append(self.recorder_progress)

            def take() -> None:
                if self.recorder_progress is not None:
                    while (msg := take_message(self.recorder_progress)) is not None:
                        self.on_recorder(msg)
                while (got := self.commands.take()) is not None:
                    self.on_command_raw(got[0])

            serve_loop(self, hot, lambda: stop() or self.exit_code != 0, take)
            return

        def clock() -> Deadlines:
            # first deadline at t = 0 (the stamp lies ahead of the graph's start)
            self.deadlines = Deadlines(self.period, time.monotonic() + max(-self.gate.now(), 0.0))
            return self.deadlines

        def cycle() -> None:
            while (got := self.commands.take()) is not None:
                self.on_command_raw(*got)
            self.on_tick()

        self.own_commands()

        # done (or diverged): stay until SIGINT, as under the executor, so the reliable
        # writers outlive the delivery of the last samples to the recorder
        deadline_loop(self, stop, cycle, clock, hot=[self.commands.subscription],
                      until=lambda: self.finished_run or self.shut_down,
                      linger=lambda: self.exit_code == 0 and not self.shut_down)


def main(args: list[str] | None = None) -> int:
    """Console script ``plant_sim``."""
    return run_node(PlantSim, args, polling=True)


if __name__ == '__main__':
    raise SystemExit(main())
