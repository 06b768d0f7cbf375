"""ros2_control_bridge: one joint of a ros2_control robot behind the servo topics.

In plant_sim's place (``arc-servo run --plant ros2_control --joint NAME``): the controller,
trajectory and recorder run unchanged, and the robot's ros2_control stack is the plant.

* **State.** Each ``sensor_msgs/JointState`` on ``state_topic`` (joint_state_broadcaster:
  any number of joints, in any order) gives the named joint's position and velocity as
  x1, x2, at t = header stamp − start stamp; it goes out on ``/servo/state`` at once,
  pre-serialized (:class:`arc_servo_ros.hotpath.RawWriter`). The hardware runs on its own
  clock and may have started before the graph: a state stamped before t = 0 is not
  forwarded, nor is one whose stamp is far from this machine's clock, lacks the joint, has
  arrays of the wrong length, NaN, or a stamp that does not advance; each is counted and
  logged at most once a second (:class:`arc_servo_ros.ros2_control_io.JointStateReader`).
  Without velocities x2 is differentiated from the positions (said once).
* **Command.** Each valid ``/servo/command`` answering a state this node published goes
  through the safety layer (:class:`arc_servo.model.safety.ActuatorGuard`: the actuator
  limit, and the watchdog) and out at once as a ``std_msgs/Float64MultiArray`` on
  ``command_topic``: one value, or the joint's slot of ``joints_in_command`` (the others
  0.0), as a forward command controller takes it. No valid command for
  ``safety.watchdog`` s: ``safety.safe_u`` is sent every period until one comes; at the end
  of the run and on shutdown too.
* **Timing.** ``/servo/plant/timing`` per state, as servo_driver fills it: dt between the
  stamps, on_time = the command answering the previous state was forwarded before this
  state arrived here, latency = forwarded − state stamp. What the hardware did with the
  command, and when, is not seen from here.

Realtime mode only. As a process of its own (``main``) the node runs one loop that blocks on
both subscriptions (a wait set, at most one period) and takes the messages itself; the
executor serves the start stamp and parameter services at 20 Hz
(:mod:`arc_servo_ros.hotpath`). In a shared executor (tests) the callbacks take them and a
timer at the period runs the watchdog.
"""

from __future__ import annotations

import math
import time
from collections import deque
from typing import Any, Callable

from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray, Int64

from arc_servo import contract
from arc_servo.contract import command_fields, state_fields
from arc_servo.errors import ScenarioError
from arc_servo.health import Window
from arc_servo.model.safety import ActuatorGuard, parse_safety

from . import common
from .common import (
    LogThrottle,
    Param,
    ParameterError,
    StartGate,
    Validator,
    declare,
    log_watchdog,
    nest,
    run_node,
    wall_ns,
)
from .diagnostics import DiagnosticsPublisher, LoopWindow
from .hotpath import RawWriter, plant_side_topics, serve_loop, take_message
from .managed import ManagedLoopNode
from .params import hardware_side_params, scenario_error
from .ros2_control_io import (
    QOS_HARDWARE,
    REJECT_REASONS,
    JointCommandWriter,
    JointStateReader,
    Ros2ControlSetup,
    ros2_control_params,
)

RECENT_STATES = 256
"""States whose commands are forwarded: a command for an older one, or for a state this node
never published (a stray publisher), does not reach the motor."""


class Ros2ControlBridge(ManagedLoopNode):
    """Bridge between the servo topics and one joint of ros2_control (see the module docstring).

    Keyword arguments go to rclpy's Node; a ParameterError at construction means
    an invalid parameter (the message names it), or lockstep mode.
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__('ros2_control_bridge', **kwargs)
        self.log_every = LogThrottle()
        values = declare(self, hardware_side_params() + ros2_control_params() + [
            Param('stamp_tolerance', 0.5, 'largest |JointState stamp - this machine\'s clock| accepted (s)',
                  1e-3, 3600.0),
            Param('state_timeout', 0.1, 'seconds without a usable JointState before the silence is reported',
                  1e-3, 60.0),
        ])
        if values['mode'] != 'realtime':
            raise ParameterError("parameter 'mode': ros2_control_bridge runs in realtime mode only "
                                 '(the hardware does not follow simulated time)')
        self.period = values['period']
        self.duration = values['duration']
        self.n = int(values['plant.order'])
        self.setup = Ros2ControlSetup.from_values(values).checked(self.n)
        try:
            self.guard = ActuatorGuard(parse_safety(nest(values, 'safety')))
        except ScenarioError as exc:
            raise scenario_error(exc) from None
        self.state_timeout = values['state_timeout']
        self.k = 0
        self.late_total = 0
        self.unknown_state = 0
        self.silences = 0                 # times the JointState stream stopped for state_timeout
        self.finished_run = False
        self.safe = False
        self.own_loop = False             # set by spin_polling: the loop, not a timer, runs the watchdog
        self.last_state_t = math.nan
        self.answered_t = math.nan        # t_state of the newest command forwarded
        self.latency = math.nan
        self.last_rx = time.monotonic()
        self._silent = False
        self._recent: deque[float] = deque(maxlen=RECENT_STATES)

        js = self.setup
        self.joint_states = JointStateReader(self, js.state_topic, js.joint, self.n, values['stamp_tolerance'])
        self.cmd_valid = Validator(self, contract.TOPIC_COMMAND, command_fields())
        self.out_state = RawWriter(self.create_publisher(Float64MultiArray, contract.TOPIC_STATE, common.QOS_PUBLISH),
                                   state_fields(self.n))
        self.out_command = JointCommandWriter(self.create_publisher(Float64MultiArray, js.command_topic,
                                                                    QOS_HARDWARE),
                                              js.joints_in_command, js.joint_index)
        self.out_timing, self.pub_done, self.pub_progress, self.commands = plant_side_topics(
            self, self.cmd_valid, self.on_command_raw)
        # keep-last 1, best effort: a bridge that falls behind takes the newest state, as the controller does
        self.state_sub = self.create_subscription(JointState, js.state_topic, self.on_joint_state, common.QOS_LATEST)
        self.gate = StartGate(self, self.on_start, values['start_immediately'], values['wait_matched'])
        self.window = LoopWindow(self.period)
        self._silences = 0
        self.diagnostics = DiagnosticsPublisher(self, values, self._diagnostics_window,
                                                hardware_id=f'{js.joint} ({js.state_topic})')
        self.watchdog_timer = None
        self.start_managed(values['autostart'])

    # -- state ------------------------------------------------------------------
    def on_joint_state(self, msg: JointState) -> None:
        """One JointState: the joint's state on /servo/state, and the cycle's timing."""
        if not self.gate.started or self.finished_run:
            return
        x = self.joint_states(msg, self.gate.t0_ns, wall_ns(self))
        if x is None:
            return
        self.last_rx = time.monotonic()
        if self._silent:
            self._silent = False
            self.get_logger().info(f'JointState of {self.setup.joint!r} again at t = {x[0]:.3f} s')
        t = x[0]
        if t >= self.duration - 0.5 * self.period:
            self.finish()
            return
        prev = self.last_state_t
        dt = t - prev if prev == prev else 0.0        # (NaN: the first state)
        self.last_state_t = t
        self._recent.append(t)
        # on time: the command answering the previous state was forwarded before this state came
        on_time = 1.0 if self.answered_t == prev else 0.0
        if self.k > 0 and not on_time:
            self.late_total += 1
        self.out_state.publish(x)
        self.out_timing.publish((t, dt, on_time, on_time, self.latency, t - self.answered_t, float(self.late_total),
                                 float(self.cmd_valid.invalid), float(self.guard.active), float(self.guard.trips),
                                 float(self.guard.limited)))
        if self.k % 100 == 0:
            self.pub_progress.publish(Float64(data=t))
        self.k += 1

    # -- command ----------------------------------------------------------------
    def on_command_raw(self, raw: bytes) -> None:
        """Validate, limit and forward a serialized command to the joint's controller."""
        data = self.commands.decode(raw)
        if data is None or self.finished_run or not self.gate.started or not self.active:
            return
        _, u, t_state = data
        if t_state not in self._recent:
            self.unknown_state += 1
            if self.log_every('unknown state'):
                self.get_logger().warning(f'command for a state not published by this bridge (t_state = {t_state}); '
                                          f'not forwarded ({self.unknown_state} so far)')
            return
        now = self.gate.now()
        self.out_command.publish(self.guard.command(u, now))
        if not t_state <= self.answered_t:              # newer (or the first: NaN)
            self.answered_t = t_state
            self.latency = now - t_state
            self.window.latency(self.latency)

    def on_watchdog(self) -> None:
        """Once a period: the safe command after ``safety.watchdog`` s without a valid one; a silent hardware."""
        if self.finished_run:
            return
        now = self.gate.now()
        silent = time.monotonic() - self.last_rx
        if now >= self.duration + self.period:      # no state stamped at the end came (a simulated robot stops)
            self.finish()
            return
        if silent > self.state_timeout and not self._silent and now > self.state_timeout:
            self._silent = True
            self.silences += 1
            self.get_logger().warning(f'no usable JointState of {self.setup.joint!r} on {self.setup.state_topic} '
                                      f'for {silent:.3f} s at t = {now:.3f} s (is the hardware running, on this '
                                      f'ROS_DOMAIN_ID?)')
        if not self.active:                    # the deactivate sent the safe command already
            return
        u, safe = self.guard.output(now)
        if safe:
            self.out_command.publish(u)
        if safe != self.safe:
            self.safe = safe
            log_watchdog(self, safe, now, u, self.guard)

    def on_loop_deactivate(self) -> None:
        """Deactivate: the joint's controller gets the safe command now; commands are ignored until activate."""
        self.out_command.publish(self.guard.config.safe_u)

    def on_loop_activate(self) -> None:
        """Activate: the controller gets one watchdog time for its first command, as at t = 0."""
        if self.gate.started:
            self.guard.arm(self.gate.now())

    # -- run --------------------------------------------------------------------
    def on_start(self) -> None:
        """t = 0: arm the watchdog (the controller gets one watchdog time for its first command)."""
        js = self.setup
        self.get_logger().info(f'start: realtime, joint {js.joint!r} from {js.state_topic}, commands to '
                               f'{js.command_topic} (slot {js.joint_index} of {js.joints_in_command}), '
                               f'{self.duration} s')
        self.guard.arm(self.gate.now())
        self.last_rx = time.monotonic()
        if not self.own_loop:
            self.watchdog_timer = self.create_timer(self.period, self.on_watchdog)

    def finish(self) -> None:
        """End of the run: safe command, announce done."""
        if self.finished_run:
            return
        self.finished_run = True
        self.out_command.publish(self.guard.config.safe_u)
        self.pub_progress.publish(Float64(data=self.last_state_t))
        self.pub_done.publish(Int64(data=self.k))
        counts = ', '.join(f'{v} {k}' for k, v in self.joint_states.counts.items())
        self.get_logger().info(
            f'done after {self.k} states; JointState dropped: {counts}; {self.joint_states.before_start} before '
            f'the start; {self.joint_states.differentiated} velocities from positions; {self.cmd_valid.invalid} '
            f'invalid commands, {self.unknown_state} for unknown states, {self.late_total} late, '
            f'{self.guard.trips} watchdog trips')

    def close(self) -> None:
        """Shutdown: leave the joint at the safe command."""
        self.out_command.publish(self.guard.config.safe_u)

    def _diagnostics_window(self, seconds: float) -> tuple[Window, dict[str, str]]:
        """Counters of the last diagnostics window (arc_servo_ros.diagnostics)."""
        window = self.window.close(seconds, self.gate.started and not self.finished_run,
                                   {'cycles': self.k, 'late': self.late_total,
                                    'invalid': self.cmd_valid.invalid + self.joint_states.invalid + self.unknown_state,
                                    'trips': self.guard.trips}, watchdog_active=self.safe)
        silences, self._silences = self.silences - self._silences, self.silences
        js = self.joint_states
        extra = {'joint': self.setup.joint, 'silences': str(silences), 'before_start': str(js.before_start),
                 'velocity': 'from positions' if js.differentiated else 'measured',
                 'commands_for_unknown_states': str(self.unknown_state)}
        extra.update({f'jointstate_{k}': str(js.counts[k]) for k in REJECT_REASONS})
        return window, extra

    def spin_polling(self, stop: Callable[[], bool]) -> None:
        """Process mode: wait for states and commands (at most a period), forward them, run the watchdog.

        Args:
            stop: True once SIGINT/SIGTERM arrived.
        """
        self.own_loop = True

        def take() -> None:
            while (msg := take_message(self.state_sub)) is not None:
                self.on_joint_state(msg)
            while (got := self.commands.take()) is not None:
                self.on_command_raw(got[0])

        serve_loop(self, [self.state_sub, self.commands.subscription], stop, take, period=self.period,
                   on_period=self.on_watchdog)


def main(args: list[str] | None = None) -> int:
    """Console script ``ros2_control_bridge``."""
    return run_node(Ros2ControlBridge, args, polling=True)


if __name__ == '__main__':
    raise SystemExit(main())
