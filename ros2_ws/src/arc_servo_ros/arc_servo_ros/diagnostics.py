"""``/diagnostics`` of the loop nodes: one DiagnosticStatus per node, once a second.

diagnostic_updater has no wheel here, so this is the small part of it the nodes need: a
1 Hz timer (served by the executor; in a node's own loop at the 20 Hz service rate) that
takes the node's counters over the last window, lets :func:`arc_servo.health.assess`
decide OK / WARN / ERROR with the node's ``diagnostics.*`` thresholds, and publishes a
``diagnostic_msgs/DiagnosticArray`` with the reasons as message and every figure as a
key/value pair, as ``ros2 topic echo /diagnostics`` users expect.
"""

from __future__ import annotations

import math
from array import array
from dataclasses import replace
from typing import Any, Callable, Mapping

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node

from arc_servo.contract import TOPIC_ROS_DIAGNOSTICS
from arc_servo.health import THRESHOLD_FIELDS, Thresholds, Window, assess, level_name

from .common import QOS_CONTROL, LogThrottle, Param

__all__ = ['DIAGNOSTICS_PERIOD', 'DiagnosticsPublisher', 'LoopWindow', 'diagnostics_params']

DIAGNOSTICS_PERIOD = 1.0
"""Seconds between two ``/diagnostics`` messages of a node (diagnostic_updater's default)."""

_HELP = {
    'rate_warn': 'WARN below this fraction of the nominal rate 1/period',
    'rate_error': 'ERROR below this fraction of the nominal rate',
    'on_time_warn': 'WARN below this on-time fraction (plant side)',
    'on_time_error': 'ERROR below this on-time fraction (plant side)',
    'latency_warn': 'WARN when the state->command latency median exceeds this many periods',
    'missed_warn': 'WARN from this many missed deadlines in a window (0: never)',
    'envelope_error': 'ERROR when this fraction of a window has |s| above its envelope (fewer: WARN)',
    'invalid_warn': 'WARN from this many invalid inputs in a window (0: never)',
    'stale_warn': 'WARN from this many stale inputs in a window (0: never)',
}


class LoopWindow:
    """A loop node's counters turned into one :class:`~arc_servo.health.Window` per diagnostics period.

    The node reports cumulative counters (cycles, late, invalid, ...); this keeps the values
    at the window's start, the latencies of the window (preallocated: the 1 kHz path only
    stores a float), and whether the loop ran through the whole window: rates and timing
    are judged only then, not in the window the run starts or ends in.

    Args:
        period: Nominal loop period (s).
        size: Latencies kept per window.
    """

    def __init__(self, period: float, size: int = 2048) -> None:
        self.period = period
        self._start: dict[str, int] = {}
        self._latencies = array('d', bytes(8 * size))
        self._n = 0
        self._running = False

    def latency(self, seconds: float) -> None:
        """Note one state→command latency of this window (allocation-free)."""
        if self._n < len(self._latencies):
            self._latencies[self._n] = seconds
            self._n += 1

    def close(self, seconds: float, running: bool, counters: Mapping[str, int], *, realtime: bool = True,
              **fields: Any) -> Window:
        """End the window: the counters' growth since its start, as a Window.

        Args:
            seconds: Length of the window.
            running: The loop runs now (started, not finished).
            counters: Cumulative ``cycles`` and, as the node has them, ``late``, ``invalid``,
                ``stale``, ``trips`` (watchdog), ``missed`` (deadlines), ``outside_envelope``.
            realtime: Rates and timing apply in this mode (False in lockstep).
            **fields: Further :class:`~arc_servo.health.Window` fields (``watchdog_active``, ...).

        Returns:
            The window.
        """
        d = {k: v - self._start.get(k, 0) for k, v in counters.items()}
        self._start = dict(counters)
        lat = sorted(self._latencies[:self._n])
        self._n = 0
        whole, self._running = running and self._running, running
        cycles = d.get('cycles', 0)
        fields.setdefault('on_time', 1.0 - d['late'] / cycles if 'late' in d and cycles else math.nan)
        fields.setdefault('latency_median', lat[len(lat) // 2] if lat else math.nan)
        return Window(seconds=seconds, cycles=cycles, period=self.period, missed=d.get('missed', 0),
                      watchdog_trips=d.get('trips', 0), invalid=d.get('invalid', 0), stale=d.get('stale', 0),
                      outside_envelope=d.get('outside_envelope', 0), realtime=whole and realtime, **fields)


def diagnostics_params() -> list[Param]:
    """The thresholds as node parameters ``diagnostics.<name>`` (defaults: :class:`arc_servo.health.Thresholds`)."""
    return [Param(f'diagnostics.{name}', default, _HELP[name], 0.0 if isinstance(default, float) else 0,
                  1e6 if name == 'latency_warn' else (1.0 if isinstance(default, float) else 1_000_000), live=True)
            for name, default in THRESHOLD_FIELDS.items()]


class DiagnosticsPublisher:
    """Publishes a node's health on ``/diagnostics`` every :data:`DIAGNOSTICS_PERIOD`.

    Args:
        node: The node (its name names the status: ``<node>: loop``).
        values: The node's declared parameters (the ``diagnostics.*`` thresholds among them).
        window: Called once per period with the seconds since the last call; returns the
            window's counters and extra key/values to show (``{'eps_eff': '0.01'}``).
        hardware_id: What the status describes (``plant_sim``, the drive's port, ...).
    """

    def __init__(self, node: Node, values: Mapping[str, Any],
                 window: Callable[[float], tuple[Window, Mapping[str, str]]], hardware_id: str = '') -> None:
        self.node = node
        self.thresholds = Thresholds.from_mapping({k.split('.', 1)[1]: v for k, v in values.items()
                                                   if k.startswith('diagnostics.')})
        self._window = window
        self._log_every = LogThrottle()
        self._hardware_id = hardware_id or node.get_name()
        self._pub = node.create_publisher(DiagnosticArray, TOPIC_ROS_DIAGNOSTICS, QOS_CONTROL)
        self._last = node.get_clock().now()
        self.timer = node.create_timer(DIAGNOSTICS_PERIOD, self.publish)
        node.add_on_set_parameters_callback(self._on_set)

    def _on_set(self, params: list[Any]) -> SetParametersResult:
        """``param set NODE diagnostics.<name> V``: the new thresholds apply from the next window."""
        ours = {p.name.split('.', 1)[1]: p.value for p in params if p.name.startswith('diagnostics.')}
        if ours:
            self.thresholds = replace(self.thresholds, **ours)
        return SetParametersResult(successful=True)

    def publish(self) -> None:
        """Assess the window since the last message and publish it."""
        now = self.node.get_clock().now()
        seconds = (now - self._last).nanoseconds * 1e-9
        self._last = now
        window, extra = self._window(seconds)
        level, reasons = assess(window, self.thresholds)
        figures = {'rate_hz': window.rate, 'on_time': window.on_time,
                   'latency_median_ms': window.latency_median * 1e3, 'missed_cycles': window.missed,
                   'watchdog_active': window.watchdog_active, 'watchdog_trips': window.watchdog_trips,
                   'invalid_inputs': window.invalid, 'stale_inputs': window.stale,
                   'outside_envelope': window.outside_envelope}
        kv = [KeyValue(key=k, value=_text(v)) for k, v in figures.items()]
        kv += [KeyValue(key=k, value=str(v)) for k, v in extra.items()]
        status = DiagnosticStatus(level=bytes([level]), name=f'{self.node.get_name()}: loop',
                                  message='; '.join(reasons) or 'OK', hardware_id=self._hardware_id, values=kv)
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = now.to_msg()
        self._pub.publish(msg)
        if level and self._log_every('level', 5.0):
            self.node.get_logger().warning(f'diagnostics {level_name(level)}: {status.message}')


def _text(v: object) -> str:
    if isinstance(v, float):
        return 'nan' if math.isnan(v) else f'{v:.6g}'
    return str(v).lower() if isinstance(v, bool) else str(v)
