"""plant_sim: the simulated plant, backlash (2) plus dynamics (1), behind the servo topics.

Realtime mode: a wall-clock timer at 1/period. At each tick the plant integrates over
the *real* elapsed time with the held w (a stalled process does not stop the physics),
then latches the newest valid command (a drive that updates its output once per cycle:
the command computed from state k acts from tick k+1, one period of loop delay), and
publishes /servo/state, /servo/plant/truth and /servo/plant/timing.

Lockstep mode: simulated time. Step k publishes /clock and /servo/state at t = kT, waits
for the command computed from that state, applies it at t_k (no loop delay), integrates
T and moves on: deterministic, and sample for sample the offline simulator.
"""

from __future__ import annotations

import math
import time
from collections import deque
from typing import Any

from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64, Float64MultiArray, Int64

from arc_servo.contract import (ABSURD, PLANT_TIMING_FIELDS, TOPIC_CLOCK, TOPIC_COMMAND, TOPIC_PLANT_TIMING,
                                TOPIC_STATE, TOPIC_TRUTH, command_fields, state_fields, truth_fields)
from arc_servo.errors import ScenarioError
from arc_servo.model.plant import Plant
from arc_servo.model.safety import ActuatorGuard, parse_safety
from arc_servo.scenario import PLANT_KEYS, parse_plant_spec, parse_plant_truth
from arc_servo.model.sensor import Sensor, parse_sensor

from .common import (QOS_CONTROL, QOS_LATCHED, QOS_LATEST, QOS_PUBLISH, TOPIC_DONE, TOPIC_PROGRESS,
                     TOPIC_RECORDER_PROGRESS, Param, StartGate, Validator, declare, multiarray, nest, run_node)
from .params import common_params, scenario_error, section_params


class PlantSim(Node):
    """Simulated plant node (see the module docstring).

    Args:
        **kwargs: Passed to rclpy's Node (``parameter_overrides`` etc.).

    Raises:
        ParameterError: An invalid parameter (the message names it).
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__('plant_sim', **kwargs)
        values = declare(self, common_params() + section_params('plant') + section_params('sensor')
                         + section_params('safety') + [
            Param('state_subscribers', 1, 'lockstep: readers of /servo/state to wait for before step 0', 0, 100),
            Param('inject.command_delay', 0.0, 'realtime: extra seconds before a command can be '
                  'latched (a slow link)', 0.0, 1.0),
            Param('inject.stall_period', 0.0, 'realtime: stall the plant process every this many '
                  'seconds (0: never)', 0.0, 1e6),
            Param('inject.stall_duration', 0.0, 'realtime: length of each injected stall (s)', 0.0, 10.0),
            Param('recorder_lag', 0.0, 'lockstep: simulated seconds the plant may run ahead of '
                  'the recorder (0: do not wait for a recorder)', 0.0, 1e6),
        ])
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
        self.cmd_valid = Validator(self, TOPIC_COMMAND, command_fields())
        self.state_msg = multiarray(state_fields(self.n))
        self.truth_msg = multiarray(truth_fields())
        self.timing_msg = multiarray(PLANT_TIMING_FIELDS)
        self.pub_state = self.create_publisher(Float64MultiArray, TOPIC_STATE, QOS_PUBLISH)
        self.pub_truth = self.create_publisher(Float64MultiArray, TOPIC_TRUTH, QOS_PUBLISH)
        self.pub_timing = self.create_publisher(Float64MultiArray, TOPIC_PLANT_TIMING, QOS_PUBLISH)
        self.pub_done = self.create_publisher(Int64, TOPIC_DONE, QOS_LATCHED)
        self.pub_progress = self.create_publisher(Float64, TOPIC_PROGRESS, QOS_CONTROL)
        self.pub_clock = (self.create_publisher(Clock, TOPIC_CLOCK, QOS_PUBLISH)
                          if self.mode == 'lockstep' else None)
        self.create_subscription(Float64MultiArray, TOPIC_COMMAND, self.on_command,
                                 QOS_LATEST if self.mode == 'realtime' else QOS_CONTROL)
        if self.mode == 'lockstep' and self.recorder_lag > 0:
            self.create_subscription(Float64, TOPIC_RECORDER_PROGRESS, self.on_recorder, QOS_CONTROL)
        self.timer = None
        self.gate = StartGate(self, self.on_start, values['start_immediately'])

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
        self.guard.last_valid = now        # the controller gets one watchdog time for its first command
        if self.mode == 'lockstep':
            # Step 0 only once its readers are matched: the gate opened when the launcher
            # saw the graph, but this writer's own matching may lag, and a lost step 0
            # would stop the loop for good (reliable delivery covers every later step).
            self.timer = self.create_timer(0.01, self.lockstep_begin)
        else:
            self.timer = self.create_timer(self.period, self.on_tick)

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
        self.state_msg.data = [t, *self.sensor(self.plant.x)]   # what the sensor reports
        self.pub_state.publish(self.state_msg)
        self.last_state_t = t
        if self.pub_clock is not None:
            ns = int(round(t * 1e9))
            clock = Clock()
            clock.clock.sec, clock.clock.nanosec = divmod(ns, 1_000_000_000)
            self.pub_clock.publish(clock)
        if self.k % 100 == 0:
            self.pub_progress.publish(Float64(data=t))

    def truth(self, t: float) -> list[float]:
        """What acts on the plant from t: u applied, w, d_b, Δ (simulation truth)."""
        pl = self.plant
        return [t, pl.u, pl.w, pl.d_b, pl.disturbance()]

    def publish_truth(self, row: list[float]) -> None:
        """Publish one truth row."""
        self.truth_msg.data = row
        self.pub_truth.publish(self.truth_msg)

    def finish(self) -> None:
        """Stop stepping and announce the end of the run."""
        self.finished_run = True
        if self.timer is not None:
            self.timer.cancel()
        self.pub_progress.publish(Float64(data=self.last_state_t))   # the final t, for the launcher
        self.pub_done.publish(Int64(data=self.k))
        self.get_logger().info(f'done after {self.k} steps; {self.cmd_valid.invalid} invalid commands, '
                               f'{self.late_total} late')

    def diverge(self, t: float, why: str) -> None:
        """The simulated loop blew up: stop the run and exit with code 3 (no quiet garbage)."""
        self.get_logger().error(f'closed loop diverged at t={t:.4f} s ({why}); stopping')
        self.exit_code = 3
        self.finish()

    def integrate(self, dt: float, t: float) -> bool:
        """Advance the plant by dt; False (and the run stopped) if the state blew up."""
        try:
            self.plant.advance(dt)
        except (OverflowError, FloatingPointError, ZeroDivisionError, ValueError) as exc:
            self.diverge(t, f'{type(exc).__name__}: {exc}, u={self.plant.u!r}')
            return False
        if not all(-ABSURD <= v <= ABSURD for v in self.plant.x):    # False for NaN too
            self.diverge(t, f'state {self.plant.x!r}, u={self.plant.u!r}')
            return False
        return True

    def on_command(self, msg: Float64MultiArray) -> None:
        """Validate a command; lockstep applies it, realtime keeps it for the next tick."""
        data = self.cmd_valid(msg)
        if self.finished_run or not self.gate.started:
            return
        if data is None:
            raw = msg.data
            if (self.mode == 'lockstep' and len(raw) == 3
                    and abs(raw[2] - self.k * self.period) <= 1e-7 * self.period):
                # The only command for this step is unusable: the loop cannot go on.
                self.diverge(self.k * self.period, f'invalid command {list(raw)!r} for the current step')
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
            now = self.gate.now()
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
        if dt > 0 and not self.integrate(dt, t):     # with w held since the last tick
            return
        on_time = fresh = 0.0
        # Latch the newest command that has arrived (and, with an injected delay, aged enough).
        latched = None
        while self.pending and self.pending[0][2] + self.command_delay <= t:
            latched = self.pending.popleft()
        if latched is not None:
            fresh = 1.0
            u, t_state, t_arr = latched
            on_time = 1.0 if t_state == self.last_state_t else 0.0
            # the command reaches the drive now (after the injected link delay): it feeds the
            # watchdog and is limited from here
            self.guard.command(u, t_arr + self.command_delay)
            self.applied_t_state, self.applied_latency = t_state, t_arr + self.command_delay - t_state
        # Watchdog: no valid command for safety.watchdog seconds -> safe_u.
        u_out, safe = self.guard.output(t)
        if latched is not None or safe != self.safe:
            pl.apply(u_out)
            if safe != self.safe:
                self.safe = safe
                if safe:
                    self.get_logger().warning(f'watchdog: no valid command for {self.guard.config.watchdog} s '
                                              f'at t = {t:.3f} s, applying safe u = {u_out} '
                                              f'(trip {self.guard.trips})')
                else:
                    self.get_logger().info(f'watchdog: valid commands again at t = {t:.3f} s')
        if self.k > 0 and not on_time:
            self.late_total += 1
        self.publish_state(t)
        self.publish_truth(self.truth(t))
        self.timing_msg.data = [t, dt, on_time, fresh, self.applied_latency, t - self.applied_t_state,
                                float(self.late_total), float(self.cmd_valid.invalid), float(safe),
                                float(self.guard.trips), float(self.guard.limited)]
        self.pub_timing.publish(self.timing_msg)
        self.k += 1
        if t >= self.next_stall:                  # injected stall: the process stops, physics goes on
            self.next_stall += self.stall_period
            self.stalls_injected += 1
            time.sleep(self.stall_duration)


def main(args: list[str] | None = None) -> int:
    """Console script ``plant_sim``."""
    return run_node(PlantSim, args)


if __name__ == '__main__':
    raise SystemExit(main())
