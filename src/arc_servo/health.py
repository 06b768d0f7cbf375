"""Health of a running loop: the OK / WARN / ERROR rules behind the nodes' ``/diagnostics``.

ROS-free, so the nodes and the tests apply the same rules (``arc-servo analyze`` reports the
levels the nodes recorded: :mod:`arc_servo.analysis.health_report`). A node
collects a :class:`Window` of counters over one diagnostics period (1 s), and
:func:`assess` turns it into a level and the reasons, with :class:`Thresholds` a user can
set per node (ROS parameters ``diagnostics.<name>``, see :data:`THRESHOLD_FIELDS`).

Levels are those of ``diagnostic_msgs/DiagnosticStatus``: OK 0, WARN 1, ERROR 2, STALE 3.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Mapping

__all__ = ['ERROR', 'LEVEL_NAMES', 'OK', 'STALE', 'THRESHOLD_FIELDS', 'WARN', 'Thresholds', 'Window', 'assess',
           'level_name']

OK, WARN, ERROR, STALE = 0, 1, 2, 3
LEVEL_NAMES = {OK: 'OK', WARN: 'WARN', ERROR: 'ERROR', STALE: 'STALE'}


def level_name(level: int) -> str:
    """``'OK'``, ``'WARN'``, ``'ERROR'`` or ``'STALE'`` (``'level N'`` for anything else)."""
    return LEVEL_NAMES.get(level, f'level {level}')


@dataclass(frozen=True)
class Thresholds:
    """Where a window's figures turn WARN or ERROR.

    Attributes:
        rate_warn: WARN below this fraction of the nominal rate (1/period).
        rate_error: ERROR below this fraction.
        on_time_warn: WARN below this on-time fraction (commands in before the next cycle).
        on_time_error: ERROR below this on-time fraction.
        latency_warn: WARN when the state→command latency median exceeds this many periods.
        missed_warn: WARN from this many missed deadlines in the window (this VM alone stalls
            a process for more than 2 ms 3-5 times a second).
        envelope_error: ERROR when this fraction of the window's samples has |s| above its
            envelope; fewer are a WARN (a stall of the loop process breaks the sampled-data
            assumptions the envelope rests on, docs/robust_term.md).
        invalid_warn: WARN from this many invalid inputs in the window.
        stale_warn: WARN from this many stale inputs in the window.
    """

    rate_warn: float = 0.98
    rate_error: float = 0.90
    on_time_warn: float = 0.95
    on_time_error: float = 0.80
    latency_warn: float = 1.0
    missed_warn: int = 10
    envelope_error: float = 0.01
    invalid_warn: int = 1
    stale_warn: int = 1

    @classmethod
    def from_mapping(cls, values: Mapping[str, float]) -> Thresholds:
        """Thresholds from ``{name: value}`` (missing names keep their defaults)."""
        return cls(**{f.name: type(getattr(cls(), f.name))(values[f.name]) for f in fields(cls) if f.name in values})


THRESHOLD_FIELDS = {f.name: f.default for f in fields(Thresholds)}
"""Name -> default of every threshold (the nodes declare ``diagnostics.<name>`` from it)."""


@dataclass
class Window:
    """What a loop node counted over one diagnostics window (NaN / None: not measured by it).

    Attributes:
        seconds: Length of the window (wall clock).
        cycles: Cycles (plant side) or commands (controller) in the window.
        period: Nominal loop period (s).
        on_time: Fraction of the window's cycles whose command came before the next one.
        latency_median: State→command latency median in the window (s).
        missed: Deadlines missed (overruns) in the window.
        watchdog_active: The safe command is applied now.
        watchdog_trips: Watchdog trips in the window.
        invalid: Invalid inputs dropped in the window.
        stale: Stale inputs (old state, extrapolated reference) in the window.
        outside_envelope: Samples with |s| above its Theorem-1 envelope in the window.
        realtime: Rates and timing apply (False in lockstep: simulated time, and while
            the loop waits for its start or has finished).
        check_rate: The cycles should come at 1/period (the plant side); a controller, which
            skips states that arrive together by design, reports its rate without a verdict.
    """

    seconds: float
    cycles: int = 0
    period: float = 0.001
    on_time: float = math.nan
    latency_median: float = math.nan
    missed: int = 0
    watchdog_active: bool = False
    watchdog_trips: int = 0
    invalid: int = 0
    stale: int = 0
    outside_envelope: int = 0
    realtime: bool = True
    check_rate: bool = True

    @property
    def rate(self) -> float:
        """Achieved cycles per second."""
        return self.cycles / self.seconds if self.seconds > 0 else math.nan


def assess(w: Window, th: Thresholds) -> tuple[int, list[str]]:
    """The level of one window and its reasons, worst first.

    Args:
        w: The window's counters.
        th: The thresholds.

    Returns:
        (level, reasons): OK with no reason, or the highest level with one line per finding.
    """
    found: list[tuple[int, str]] = []
    if w.watchdog_active:
        found.append((ERROR, 'watchdog: the safe command is applied'))
    elif w.watchdog_trips:
        found.append((WARN, f'watchdog tripped {w.watchdog_trips} time(s)'))
    if w.outside_envelope:
        # Theorem 1 bounds |s| by the envelope for a plant (and a loop) that meets the assumptions
        level = ERROR if w.outside_envelope >= th.envelope_error * max(w.cycles, 1) else WARN
        found.append((level, f'|s| above its envelope in {w.outside_envelope} sample(s)'))
    if w.realtime and w.check_rate:
        nominal = 1.0 / w.period
        if w.rate < th.rate_error * nominal:
            found.append((ERROR, f'rate {w.rate:.0f} Hz < {th.rate_error:g} x {nominal:.0f} Hz'))
        elif w.rate < th.rate_warn * nominal:
            found.append((WARN, f'rate {w.rate:.0f} Hz < {th.rate_warn:g} x {nominal:.0f} Hz'))
    if w.realtime:
        if w.on_time < th.on_time_error:
            found.append((ERROR, f'on time {w.on_time:.3f} < {th.on_time_error:g}'))
        elif w.on_time < th.on_time_warn:
            found.append((WARN, f'on time {w.on_time:.3f} < {th.on_time_warn:g}'))
        if w.latency_median > th.latency_warn * w.period:
            found.append((WARN, f'latency median {w.latency_median * 1e3:.3f} ms > {th.latency_warn:g} period(s)'))
        if w.missed >= th.missed_warn > 0:
            found.append((WARN, f'{w.missed} deadline(s) missed'))
    if w.invalid >= th.invalid_warn > 0:
        found.append((WARN, f'{w.invalid} invalid input(s)'))
    if w.stale >= th.stale_warn > 0:
        found.append((WARN, f'{w.stale} stale input(s)'))
    found.sort(key=lambda f: -f[0])
    return (found[0][0] if found else OK), [text for _, text in found]
