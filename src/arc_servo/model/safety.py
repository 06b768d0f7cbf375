"""The plant-side safety layer: actuator limit and command watchdog.

Every node that drives a plant (plant_sim, servo_driver, the virtual servo device) puts
the commands it receives through an :class:`ActuatorGuard` before they reach the
actuator:

* **actuator limit**: u is clamped to ±``u_limit`` (a real drive saturates, and a
  controller bug must not reach the motor at full scale);
* **watchdog**: when no valid command has arrived for ``watchdog`` seconds (default
  20 ms, twenty control periods), the guard applies ``safe_u`` (default 0) until a
  valid command arrives again. A dead controller, a stalled process or a lost link
  all end up here.

The offline simulator applies the same limit (:meth:`ActuatorGuard.limit`) so that a
lockstep run of the graph and the simulator still match sample for sample; the watchdog
only acts in realtime (in simulated time the plant waits for its command).

A drive's watchdog is a hardware timer: it trips ``watchdog`` s after the last valid
command whether or not the drive's software looks. An emulated drive that could not run for
a while (a stalled process) integrates the gap the same way: the held command up to the
trip (:meth:`ActuatorGuard.trip_within`), the safe command from there (:meth:`ActuatorGuard.trip`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

from ..errors import ScenarioError
from ..limits import value_error
from .ops import SCALAR, Ops

__all__ = ['DEFAULT_U_LIMIT', 'DEFAULT_WATCHDOG', 'SAFETY_KEYS', 'ActuatorGuard', 'SafetyConfig', 'parse_safety']

SAFETY_KEYS = {'u_limit', 'watchdog', 'safe_u'}
DEFAULT_U_LIMIT = 1000.0
"""Default |u| limit: 3× the paper scenario's largest command (327, at t = 0), so the
paper's results are untouched while a runaway command is still cut off."""
DEFAULT_WATCHDOG = 0.02
"""Default watchdog time (s): twenty control periods of the paper's 1 kHz loop."""


@dataclass(frozen=True)
class SafetyConfig:
    """Settings of the safety layer (scenario section ``safety``).

    Attributes:
        u_limit: Actuator limit, |u| ≤ u_limit (> 0).
        watchdog: Seconds without a valid command before ``safe_u`` is applied (> 0).
        safe_u: Command applied while the watchdog has tripped (|safe_u| ≤ u_limit).
    """

    u_limit: float = DEFAULT_U_LIMIT
    watchdog: float = DEFAULT_WATCHDOG
    safe_u: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        """Normalised ``safety`` section."""
        return {'u_limit': self.u_limit, 'watchdog': self.watchdog, 'safe_u': self.safe_u}


def parse_safety(sec: Mapping[str, Any] | None) -> SafetyConfig:
    """Parse the optional ``safety`` section of a scenario.

    Args:
        sec: The section, or None (defaults).

    Returns:
        The validated settings.

    Raises:
        ScenarioError: Unknown keys, non-numbers, out-of-range values (the field is named).
    """
    if sec is None:
        return SafetyConfig()
    if not isinstance(sec, Mapping):
        raise ScenarioError('safety', f'expected a mapping, got {type(sec).__name__}')
    extra = set(sec) - SAFETY_KEYS
    if extra:
        raise ScenarioError(f'safety.{sorted(extra)[0]}', f'unknown key (allowed: {", ".join(sorted(SAFETY_KEYS))})')
    d = SafetyConfig().to_dict()
    for key in SAFETY_KEYS:
        v = sec.get(key, d[key])
        err = value_error(f'safety.{key}', v)
        if err is not None:
            raise ScenarioError(f'safety.{key}', err)
        d[key] = float(v)
    if abs(d['safe_u']) > d['u_limit']:
        raise ScenarioError('safety.safe_u', f'|{d["safe_u"]}| exceeds u_limit {d["u_limit"]}')
    return SafetyConfig(**d)


class ActuatorGuard:
    """Actuator limit plus watchdog between the command topic and the actuator.

    Usage in a realtime plant-side node: :meth:`command` for every *valid* command when it
    reaches the actuator (it returns the limited value), then :meth:`output` once per drive
    cycle for the value to apply.

    Args:
        config: The settings.
        ops: Back-end for :meth:`limit` (arrays in the batch simulator).

    Attributes:
        limited: Commands clamped so far.
        trips: Times the watchdog has tripped (entries into the safe state).
        active: True while the safe command is applied.
    """

    def __init__(self, config: SafetyConfig, ops: Ops = SCALAR) -> None:
        self.config = config
        self.ops = ops
        self.limited = 0
        self.trips = 0
        self.active = False
        self.last_valid = -math.inf
        self.u = config.safe_u

    def limit(self, u: Any) -> Any:
        """u clamped to ±u_limit (no bookkeeping: the offline simulator's path)."""
        lim = self.config.u_limit
        return self.ops.clip(u, -lim, lim)

    def command(self, u: float, t: float) -> float:
        """A valid command arrived at t: limit it and feed the watchdog.

        Args:
            u: The commanded value.
            t: Arrival time (s, the node's time base).

        Returns:
            The value the actuator may apply.
        """
        lim = self.config.u_limit
        if u > lim or u < -lim:
            self.limited += 1
            u = lim if u > lim else -lim
        self.last_valid = t
        self.u = u
        return u

    def arm(self, t: float) -> None:
        """t = 0 of a run, or an activation: the controller gets one watchdog time for its first command.

        Args:
            t: Now (before t = 0 counts as 0).
        """
        self.last_valid = max(t, 0.0)

    def trip_within(self, t0: float, t1: float, fed: Sequence[float] = ()) -> float | None:
        """When the watchdog trips inside the gap (t0, t1) of an emulated drive, if it does.

        Args:
            t0: Start of the gap (the plant's time).
            t1: Its end (now).
            fed: Arrival times of the valid commands that came in the gap, to be latched at
                t1: each fed the watchdog when it arrived (default: none came).

        Returns:
            The first instant ``watchdog`` s after a feed (the last valid command, then each
            arrival) with no feed in between, if it lies strictly inside (t0, t1) and the
            watchdog has not tripped already; else None.
        """
        last = self.last_valid
        if self.active or last + self.config.watchdog >= t1:   # (every cycle while commands flow: no allocation)
            return None
        for arrival in (*sorted(fed), t1):
            t_trip = last + self.config.watchdog
            if t_trip < arrival:            # nothing fed it in time
                return t_trip if t0 < t_trip < t1 else None
            last = max(last, arrival)
        return None

    def trip(self) -> float:
        """Trip the watchdog now (at the instant :meth:`trip_within` gave): count it.

        Returns:
            ``safe_u``, the command that acts from the trip on.
        """
        self.active = True
        self.trips += 1
        return self.config.safe_u

    def output(self, t: float) -> tuple[float, bool]:
        """What the actuator applies at t.

        Args:
            t: Now (same time base as :meth:`command`).

        Returns:
            ``(u_apply, safe)``: the last command given to :meth:`command` (limited), or
            ``safe_u`` with ``safe`` True when no valid command arrived for longer than
            ``watchdog``.
        """
        if t - self.last_valid > self.config.watchdog:
            return (self.config.safe_u if self.active else self.trip()), True
        self.active = False
        return self.u, False
