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
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

from ..errors import ScenarioError
from ..limits import value_error
from .ops import SCALAR, Ops

__all__ = ['DEFAULT_U_LIMIT', 'SAFETY_KEYS', 'ActuatorGuard', 'SafetyConfig', 'parse_safety']

SAFETY_KEYS = {'u_limit', 'watchdog', 'safe_u'}
DEFAULT_U_LIMIT = 1000.0
"""Default |u| limit: 3× the paper scenario's largest command (327, at t = 0), so the
paper's results are untouched while a runaway command is still cut off."""


@dataclass(frozen=True)
class SafetyConfig:
    """Settings of the safety layer (scenario section ``safety``).

    Attributes:
        u_limit: Actuator limit, |u| ≤ u_limit (> 0).
        watchdog: Seconds without a valid command before ``safe_u`` is applied (> 0).
        safe_u: Command applied while the watchdog has tripped (|safe_u| ≤ u_limit).
    """

    u_limit: float = DEFAULT_U_LIMIT
    watchdog: float = 0.02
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
            if not self.active:
                self.active = True
                self.trips += 1
            return self.config.safe_u, True
        self.active = False
        return self.u, False
