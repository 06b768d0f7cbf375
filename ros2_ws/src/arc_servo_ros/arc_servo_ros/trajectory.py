"""trajectory: publishes the reference y_d and its derivatives on /servo/desired.

Samples lie on the grid t_j = j·period. The node publishes each sample ``preview``
seconds ahead of its time, so the controller always holds the sample (or the two around
it) that belongs to a state's time stamp instead of the one that arrived last; a
reference one period stale would cost |ẏ_d|·T ≈ 4e-3 of tracking error here. In realtime
mode it publishes in bursts every ``publish_period``: as a process on absolute deadlines of
its own loop (no executor timer, docs/node_graph.md "The 1 kHz path"), each starting
``burst_phase`` of a period after a plant step (off the state -> command path); in a shared
executor on a timer. In lockstep mode the plant's progress messages (every 100 steps) pace
it, with at least 0.25 s of preview, which keeps the trajectory off the
plant→controller→plant critical path of a lockstep step.
"""

from __future__ import annotations

import math
import time
from typing import Any, Callable

from rclpy.node import Node
from std_msgs.msg import Float64, Float64MultiArray

from arc_servo.contract import TOPIC_DESIRED, desired_fields
from arc_servo.errors import ScenarioError
from arc_servo.model.trajectory import TRAJECTORY_KEYS, TRAJECTORY_TYPES, make_trajectory, trajectory_defaults

from .common import (
    QOS_CONTROL,
    QOS_REFERENCE,
    TOPIC_PROGRESS,
    Param,
    ParameterError,
    StartGate,
    declare,
    make_executor,
    run_node,
    spin_until,
)
from .hotpath import Deadlines, RawWriter, deadline_loop
from .params import PAPER, common_params, limits, scenario_error, scenario_param

LOCKSTEP_MIN_PREVIEW = 0.25
"""Seconds of reference a lockstep run keeps ahead of the plant at least (it is paced by progress every 100 steps)."""

# what each trajectory key means (the keys per type and their defaults are the library's)
_MEANING = {'amplitudes': 'amplitudes', 'frequencies': 'frequencies (rad/s)', 'phases': 'phases (rad)',
            'offset': 'offset', 'value': 'set-point', 'low': 'lower level', 'high': 'upper level',
            'period': 'period (s)', 'ramp': 'transition time (s)'}


def trajectory_params() -> list[Param]:
    """Declarations of the trajectory's own parameters (paper's sum of sines by default).

    One ``trajectory.<key>`` per key of every type (:data:`~arc_servo.model.trajectory.TRAJECTORY_KEYS`);
    defaults: the paper scenario's reference, the trajectory classes' defaults for the other types.
    """
    defaults = {**trajectory_defaults(), **PAPER['trajectory']}
    return [
        Param('order', PAPER['plant']['order'], 'plant order n: derivatives published up to y_d^(n)',
              *limits('plant.order')),
        # 0.3 s: with 20 ms a trajectory process starved for 170 ms left the controller
        # without a reference; with 100 ms a controller under CPU load that took its events
        # ~150 ms late (the keep-last-1 state is always the newest, the reference is not)
        # found no reference for 1 s (|e| up to 5). The samples are known in advance, and a
        # longer preview costs no latency.
        Param('preview', 0.3, 'how far ahead of time samples are published (s); the controller '
              'reader holds 1000 samples, which must cover preview plus any backlog: at most '
              '0.3 s, and at most 900 periods with one burst', 0.0, 0.3),
        Param('publish_period', 0.01, 'realtime: seconds between bursts of samples (<= preview/2)', 1e-4, 1.0),
        # 0.75: a burst (ten samples to two readers, ~0.5 ms of CPU on this 2-core VM) that
        # starts with the plant's state competes with the state -> command exchange (median
        # 0.3 ms): 56-104 late cycles per 11 s in the 1 ms slot after it against ~30 in the
        # others. Three quarters into the period the command is mostly in; the slot's excess
        # fell from 31 to 13 (medians of 10 pairs; docs/benchmarks.md, "The trajectory's
        # burst phase")
        Param('burst_phase', 0.75, 'realtime: where in the loop period a burst starts, as a fraction of '
              'the period after the plant\'s state (the plant steps at t = k*period)', 0.0, 1.0),
        scenario_param('trajectory.type', defaults['type'], ' | '.join(TRAJECTORY_TYPES)),
        *(scenario_param(f'trajectory.{key}', defaults[key], f'{kind}: {_MEANING.get(key, key)}')
          for kind, keys in TRAJECTORY_KEYS.items() for key in keys),
    ]


class TrajectoryNode(Node):
    """Reference generator node (see the module docstring).

    Keyword arguments go to rclpy's Node; a ParameterError at construction means
    an invalid parameter (the message names it).
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__('trajectory', **kwargs)
        values = declare(self, common_params() + trajectory_params())
        self.mode = values['mode']
        self.period = values['period']
        self.duration = values['duration']
        self.preview = values['preview']
        if values['publish_period'] > self.preview / 2 and self.mode == 'realtime':
            raise ParameterError(f"parameter 'publish_period': {values['publish_period']} exceeds "
                                 f'preview/2 = {self.preview / 2}; samples would arrive late')
        self.publish_period = values['publish_period']
        self.burst_phase = values['burst_phase']
        window = (self.preview + self.publish_period) / self.period
        if window > 1000 - 100 and self.mode == 'realtime':
            # the controller's reference reader keeps 1000 samples (QOS_REFERENCE_LIVE); leave
            # it room for a backlog
            raise ParameterError(f"parameter 'preview': {self.preview} s + one burst is {window:.0f} samples "
                                 f'at period {self.period} s; at most 900 fit the controller\'s reader')
        self.n = values['order']
        kind = values['trajectory.type']
        cfg = {'type': kind, **{k: values[f'trajectory.{k}'] for k in TRAJECTORY_KEYS[kind]}}
        self.kind = kind
        try:
            self.traj = make_trajectory(cfg)
        except ScenarioError as exc:
            raise scenario_error(exc) from None
        self.pub = self.create_publisher(Float64MultiArray, TOPIC_DESIRED, QOS_REFERENCE)
        self.out = RawWriter(self.pub, desired_fields(self.n))    # pre-serialized: no message object
        self.j = 0                  # next grid sample to publish
        self.last = int(round(self.duration / self.period))
        self.progress = None        # lockstep: the plant's progress (a composed loop takes from it itself)
        if self.mode == 'lockstep':
            # Paced by the plant's progress (every 100 steps), not by each /clock tick:
            # a lockstep step then costs one message less on a saturated 2-core machine.
            self.lockstep_preview = max(self.preview, LOCKSTEP_MIN_PREVIEW)
            self.progress = self.create_subscription(Float64, TOPIC_PROGRESS, self.on_progress, QOS_CONTROL)
        self.own_loop = False       # set by a composed loop (arc_servo_ros.compose), which ticks it
        self.gate = StartGate(self, self.on_start, values['start_immediately'], values['wait_matched'])

    def publish(self, j: int) -> None:
        """Publish grid sample j."""
        t = j * self.period
        self.out.publish((t, *self.traj.derivatives(t, self.n)))

    def on_start(self) -> None:
        """Realtime: start the timer (and publish the preview window at once)."""
        ahead = self.preview if self.mode == 'realtime' else self.lockstep_preview
        self.get_logger().info(f'start: {self.kind} trajectory, mode={self.mode}, samples {ahead:g} s ahead')
        if self.mode == 'realtime':
            # Bursts every publish_period instead of a 1 kHz timer: each wake-up of a
            # process costs ~0.1–0.3 ms of CPU here, and the preview covers the gap.
            if not self.own_loop:           # in a composed loop the loop calls on_tick
                self.create_timer(self.publish_period, self.on_tick)
            self.on_tick()
        else:
            self.publish_until(int(round(self.lockstep_preview / self.period)))

    def on_tick(self) -> None:
        """Publish every sample due within the preview horizon."""
        self.publish_until(int((self.gate.now() + self.preview) / self.period + 1e-9))

    def on_progress(self, msg: Float64) -> None:
        """Lockstep: keep the reference ``lockstep_preview`` ahead of the plant's simulated time."""
        self.publish_until(int(round((msg.data + self.lockstep_preview) / self.period)))

    def publish_until(self, j_max: int) -> None:
        """Publish the samples not yet sent, up to grid index ``j_max``."""
        while self.j <= min(j_max, self.last):
            self.publish(self.j)
            self.j += 1

    def burst_clock(self) -> Deadlines:
        """Realtime: the bursts' deadlines, from now on, each ``burst_phase`` of a period after a plant step."""
        now = self.gate.now()
        first = first_burst(now, self.publish_period, self.burst_phase * self.period)
        return Deadlines(self.publish_period, time.monotonic() + (first - now))

    def spin_polling(self, stop: Callable[[], bool]) -> None:
        """Process mode: realtime bursts on deadlines of its own; lockstep under the executor; until ``stop()``.

        Args:
            stop: True once SIGINT/SIGTERM arrived.
        """
        if self.mode == 'lockstep':          # paced by the plant's progress messages
            executor = make_executor()
            executor.add_node(self)
            spin_until(executor, stop)
            executor.remove_node(self)
            return
        deadline_loop(self, stop, self.on_tick, self.burst_clock,
                      until=lambda: self.j > self.last)       # every sample out: stay until SIGINT


def first_burst(now: float, publish_period: float, offset: float) -> float:
    """The first burst time at or after ``now`` on the grid ``j * publish_period + offset`` (run time, s).

    With ``publish_period`` a whole number of loop periods every burst then starts ``offset``
    after a plant step (the plant steps at t = k·period from the start stamp).

    Args:
        now: Run time (s since t = 0).
        publish_period: Seconds between bursts.
        offset: Seconds after a plant step.

    Returns:
        The run time of the first burst.
    """
    return math.ceil((now - offset) / publish_period - 1e-9) * publish_period + offset


def main(args: list[str] | None = None) -> int:
    """Console script ``trajectory``."""
    return run_node(TrajectoryNode, args, polling=True)


if __name__ == '__main__':
    raise SystemExit(main())
