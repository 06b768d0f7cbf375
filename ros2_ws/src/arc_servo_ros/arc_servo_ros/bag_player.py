"""bag_player: plays the recorded /servo/state and /servo/desired of a bag to a fresh controller.

It stands where plant_sim or a hardware driver stands (the ros2_control split): the
controller cannot tell. Two ways to play:

- **realtime**: the original timing, by the recorder's log times, scaled by ``rate``, with
  ``loop``, ``start_offset`` and optional /clock (the options ``ros2 bag play`` users expect;
  topic remapping is ROS's own ``-r /servo/state:=/other``). Looping shifts every t by the
  recording's span, so the controller never sees time go back.
- **lockstep**: state k is sent only after the command for state k-1 came back, with the
  reference kept ``preview`` ahead; the controller then sees exactly the recorded inputs.

``check`` compares each new command with the recorded one of the same ``t_state`` and
writes the largest difference to ``report`` (JSON). For a bag recorded in lockstep (or by
the offline simulator) the difference must be at most 1e-9: the same law on the same inputs.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64, Float64MultiArray, Int64

from arc_servo.bag import read_bag
from arc_servo.contract import (
    TOPIC_CLOCK,
    TOPIC_COMMAND,
    TOPIC_DESIRED,
    TOPIC_STATE,
    command_fields,
    desired_fields,
    state_fields,
)
from arc_servo.errors import ArcServoError

from . import common
from .common import Param, ParameterError, StartGate, Validator, declare, multiarray, run_node
from .params import START_IMMEDIATELY, WAIT_MATCHED


class BagPlayer(Node):
    """Bag player node (see the module docstring).

    Keyword arguments go to rclpy's Node; a ParameterError at construction means
    no or unreadable bag, or an invalid option.
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__('bag_player', **kwargs)
        v = declare(self, [
            Param('bag', '', 'bag folder to play'),
            Param('mode', 'realtime', 'realtime (original timing) or lockstep (wait for each command)',
                  choices=common.MODES),
            Param('rate', 1.0, 'realtime: playback speed factor', 1e-3, 1e3),
            Param('loop', False, 'realtime: start again at the end (t keeps increasing)'),
            Param('start_offset', 0.0, 'skip the first seconds of the recording', 0.0, 1e7),
            Param('clock', False, 'publish /clock with the recording\'s t'),
            Param('preview', 0.25, 'lockstep: reference published this far ahead (s)', 0.0, 0.3),
            Param('check', False, 'compare the new commands with the recorded ones'),
            Param('report', '', 'JSON file for the check result and counts (optional)'),
            START_IMMEDIATELY, WAIT_MATCHED,
        ])
        if not v['bag']:
            raise ParameterError("parameter 'bag': a bag folder is required")
        if v['check'] and v['loop']:
            raise ParameterError("parameter 'loop': cannot be combined with 'check'")
        try:
            data = read_bag(v['bag'])
            st = data[TOPIC_STATE].sorted_by('t')
            de = data[TOPIC_DESIRED].sorted_by('t')
            cm = data[TOPIC_COMMAND].sorted_by('t_state') if TOPIC_COMMAND in data.topics else None
        except (ArcServoError, KeyError) as exc:
            raise ParameterError(f"parameter 'bag': {exc}") from None
        self.n = len(st.fields) - 1
        if st.fields != state_fields(self.n) or de.fields != desired_fields(self.n):
            raise ParameterError(f"parameter 'bag': layouts {st.fields} / {de.fields} are not the contract's")
        keep = st['t'] >= v['start_offset'] - 1e-12
        self.states = st.data[keep]
        self.state_log = st.log_time_ns[keep]
        self.desired = de.data
        self.desired_log = de.log_time_ns
        if len(self.states) == 0:
            raise ParameterError(f"parameter 'start_offset': {v['start_offset']} s is past the recording")
        self.recorded = ({float(ts): float(u) for ts, u in zip(cm['t_state'], cm['u'], strict=True)}
                         if cm is not None else {})
        self.mode, self.rate, self.loop = v['mode'], v['rate'], v['loop']
        self.preview, self.check, self.report = v['preview'], v['check'], v['report']
        self.span = float(self.states[-1, 0] - self.states[0, 0]) + (
            float(np.median(np.diff(self.states[:, 0]))) if len(self.states) > 1 else 0.0)
        self.state_msg = multiarray(state_fields(self.n))
        self.desired_msg = multiarray(desired_fields(self.n))
        self.pub_state = self.create_publisher(Float64MultiArray, TOPIC_STATE, common.QOS_PUBLISH)
        self.pub_desired = self.create_publisher(Float64MultiArray, TOPIC_DESIRED, common.QOS_REFERENCE)
        self.pub_clock = self.create_publisher(Clock, TOPIC_CLOCK, common.QOS_PUBLISH) if v['clock'] else None
        self.pub_done = self.create_publisher(Int64, common.TOPIC_DONE, common.QOS_LATCHED)
        self.pub_progress = self.create_publisher(Float64, common.TOPIC_PROGRESS, common.QOS_CONTROL)
        self.cmd_valid = Validator(self, TOPIC_COMMAND, command_fields())
        self.create_subscription(Float64MultiArray, TOPIC_COMMAND, self.on_command, common.QOS_CONTROL)
        self.i_state = 0            # next state row
        self.i_desired = 0          # next desired row
        self.lap = 0
        self.sent = 0
        self.answered = 0
        self.max_diff = 0.0
        self.unmatched = 0
        self.finished_run = False
        self.ending_at = math.inf
        self.timer = None
        self.gate = StartGate(self, self.on_start, v['start_immediately'], v['wait_matched'])

    # -- publishing -------------------------------------------------------------
    def _offset(self) -> float:
        return self.lap * self.span

    def _send_desired(self, row: np.ndarray) -> None:
        self.desired_msg.data = [float(row[0]) + self._offset(), *map(float, row[1:])]
        self.pub_desired.publish(self.desired_msg)

    def _send_state(self, row: np.ndarray) -> None:
        t = float(row[0]) + self._offset()
        self.state_msg.data = [t, *map(float, row[1:])]
        self.pub_state.publish(self.state_msg)
        self.sent += 1
        if self.sent % 100 == 1:
            self.pub_progress.publish(Float64(data=t))
        if self.pub_clock is not None:
            clock = Clock()
            clock.clock.sec, clock.clock.nanosec = divmod(int(round(t * 1e9)), 1_000_000_000)
            self.pub_clock.publish(clock)

    def on_start(self) -> None:
        """Start playing."""
        self.get_logger().info(f'playing {len(self.states)} states ({self.mode}, rate {self.rate})')
        if self.mode == 'lockstep':
            self.timer = self.create_timer(0.01, self._lockstep_begin)
        else:
            self.t_wall0 = time.monotonic()
            self.log0 = int(min(self.state_log[0], self.desired_log[0]))
            last = int(max(self.state_log[-1], self.desired_log[-1]))
            step = int(np.median(np.diff(self.state_log))) if len(self.state_log) > 1 else 0
            self.lap_ns = last - self.log0 + step
            self.timer = self.create_timer(0.0005, self.on_tick)

    # -- realtime ---------------------------------------------------------------
    def on_tick(self) -> None:
        """Publish every recorded message whose (scaled) log time has come."""
        if self.i_state >= len(self.states):
            if time.monotonic() >= self.ending_at:
                self.finish()                  # the last commands have had time to come back
            return
        now_ns = int((time.monotonic() - self.t_wall0) * self.rate * 1e9) - self.lap * self.lap_ns
        limit = self.log0 + now_ns
        while self.i_desired < len(self.desired) and self.desired_log[self.i_desired] <= limit:
            self._send_desired(self.desired[self.i_desired])
            self.i_desired += 1
        while self.i_state < len(self.states) and self.state_log[self.i_state] <= limit:
            self._send_state(self.states[self.i_state])
            self.i_state += 1
        if self.i_state >= len(self.states):
            if self.loop:
                self.lap += 1                  # t and the timeline go on from the end
                self.i_state = self.i_desired = 0
            else:
                self.ending_at = time.monotonic() + 0.3

    # -- lockstep ---------------------------------------------------------------
    def _lockstep_begin(self) -> None:
        if self.pub_state.get_subscription_count() >= 1:
            self.timer.cancel()
            self._lockstep_next()

    def _lockstep_next(self) -> None:
        if self.i_state >= len(self.states):
            self.finish()
            return
        row = self.states[self.i_state]
        horizon = row[0] + self.preview
        while self.i_desired < len(self.desired) and self.desired[self.i_desired, 0] <= horizon + 1e-12:
            self._send_desired(self.desired[self.i_desired])
            self.i_desired += 1
        self._send_state(row)

    # -- commands ---------------------------------------------------------------
    def on_command(self, msg: Float64MultiArray) -> None:
        """Compare with the recording (check) and, in lockstep, release the next state."""
        data = self.cmd_valid(msg)
        if data is None or self.finished_run:
            return
        _, u, t_state = data
        self.answered += 1
        if self.check:
            ref = self.recorded.get(t_state)
            if ref is None:
                self.unmatched += 1
            else:
                self.max_diff = max(self.max_diff, abs(u - ref))
        if self.mode == 'lockstep' and self.i_state < len(self.states) \
                and abs(t_state - self.states[self.i_state, 0]) <= 1e-9:
            self.i_state += 1
            self._lockstep_next()

    def finish(self) -> None:
        """End of the recording: report and announce."""
        if self.finished_run:
            return
        self.finished_run = True
        if self.timer is not None:
            self.timer.cancel()
        result = {'states_sent': self.sent, 'commands': self.answered, 'laps': self.lap + 1,
                  'check': self.check, 'max_abs_u_diff': self.max_diff if self.check else None,
                  'unmatched_commands': self.unmatched if self.check else None,
                  'recorded_commands': len(self.recorded)}
        if self.report:
            Path(self.report).write_text(json.dumps(result, indent=2) + '\n')
        self.get_logger().info(f'done: {result}')
        self.pub_done.publish(Int64(data=self.sent))


def main(args: list[str] | None = None) -> int:
    """Console script ``bag_player``."""
    return run_node(BagPlayer, args)


if __name__ == '__main__':
    raise SystemExit(main())
