"""Allowed ranges of the scenario's numeric fields: one table for every place that checks them.

The scenario parser (:mod:`arc_servo.scenario` and the ``sensor``/``safety`` parsers), the
configuration dataclasses (:class:`~arc_servo.control.arc.ControllerConfig`, the baselines'
``PIDConfig``/``InverseConfig``) and the ROS parameter descriptors of the nodes
(``arc_servo_ros.params``) all read :data:`LIMITS`, so the offline tools and the node graph
accept the same values. A field not listed has no range of its own; it is checked against
other fields instead (ϑ̂(0) against Ω, min ≤ max, w(0) against the backlash band, …).

Names are the dotted scenario names (``controller.k_s1``); for a list field (``controller.gamma``)
the range holds for every entry.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from importlib import resources
from typing import Any, Mapping

import yaml


@dataclass(frozen=True)
class Limit:
    """A range lo ≤ v ≤ hi (or lo < v, v < hi), either end optional.

    Attributes:
        lo: Lower end (None: none).
        hi: Upper end (None: none).
        lo_open: v must exceed ``lo`` (``> 0`` rather than ``>= 0``).
        hi_open: v must stay below ``hi``.
        note: Why, appended to the error message (``Assumption 1``).
        integer: The field takes integers only.
    """

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    note: str = ''
    integer: bool = False

    def contains(self, v: float) -> bool:
        """Whether v lies in the range (False for NaN)."""
        if self.lo is not None and not (v > self.lo if self.lo_open else v >= self.lo):
            return False
        if self.hi is not None and not (v < self.hi if self.hi_open else v <= self.hi):
            return False
        return not math.isnan(v)

    def describe(self) -> str:
        """The rule as text: ``must be > 0``, ``must be in (0, 1]``."""
        if self.lo is not None and self.hi is not None:
            rule = (f'must be in {"(" if self.lo_open else "["}{_fmt(self.lo)}, {_fmt(self.hi)}'
                    f'{")" if self.hi_open else "]"}')
        elif self.lo is not None:
            rule = f'must be {">" if self.lo_open else ">="} {_fmt(self.lo)}'
        elif self.hi is not None:
            rule = f'must be {"<" if self.hi_open else "<="} {_fmt(self.hi)}'
        else:
            rule = 'any value'
        return f'{rule} ({self.note})' if self.note else rule

    def closed(self) -> tuple[float | None, float | None]:
        """The range with inclusive ends (an open end moved to the next float inward).

        For interfaces that know only inclusive ranges (ROS parameter descriptors); an
        integer range is returned unchanged (integer limits are inclusive).
        """
        lo = math.nextafter(self.lo, math.inf) if self.lo is not None and self.lo_open else self.lo
        hi = math.nextafter(self.hi, -math.inf) if self.hi is not None and self.hi_open else self.hi
        return lo, hi


def _fmt(x: float) -> str:
    return str(x) if isinstance(x, int) else f'{x:g}'


_POSITIVE = Limit(0.0, lo_open=True)
_NONNEG = Limit(0.0)
_GAIN = Limit(0.0, 1e9, lo_open=True)   # the gains k_s1, inverse.k and ε of (17): in (0, 1e9]

LIMITS: Mapping[str, Limit] = {
    # plant: the truth
    'plant.order': Limit(1, 10, integer=True),
    'plant.substeps': Limit(1, 1000, integer=True),
    'plant.b': _POSITIVE,
    'plant.backlash.m': _POSITIVE,
    'plant.backlash.B_r': _POSITIVE,
    'plant.backlash.B_l': Limit(hi=0.0, hi_open=True, note='Assumption 3: m B_l < 0'),
    # bounds: what the controller knows
    'bounds.b_min': Limit(0.0, lo_open=True, note='Assumption 1'),
    'bounds.m_min': Limit(0.0, lo_open=True, note='Assumption 4'),
    'bounds.mBr_min': Limit(0.0, lo_open=True, note='Assumption 4'),
    'bounds.mBl_max': Limit(hi=0.0, hi_open=True, note='Assumption 4'),
    'bounds.B0': _NONNEG,
    'bounds.delta_d': _NONNEG,
    'bounds.delta_Delta': _NONNEG,
    # controller: the ARC law (period: 100 kHz at most, 1 Hz at least)
    'controller.period': Limit(1e-5, 1.0),
    'controller.lambda': Limit(0.0, 1e6, lo_open=True),
    'controller.k_s1': _GAIN,
    'controller.epsilon': _GAIN,
    'controller.gamma': _POSITIVE,
    'controller.theta0.m_hat': _POSITIVE,
    'controller.theta0.b_hat': _POSITIVE,
    'controller.loop_delay': Limit(0, 100, integer=True),
    'controller.gain_margin': Limit(0.0, 1.0, lo_open=True),
    'controller.max_adapt_dt': Limit(0.0, 10.0, lo_open=True),
    # baselines
    'pid.kp': _POSITIVE,
    'pid.ki': _NONNEG,
    'pid.kd': _NONNEG,
    'pid.i_clamp': _POSITIVE,
    'pid.u_max': _POSITIVE,
    'pid.tracking_time': _NONNEG,
    'inverse.k': _GAIN,
    'inverse.kappa': _POSITIVE,
    'inverse.gamma': _POSITIVE,
    # measurement and safety layer
    'sensor.noise_std': _NONNEG,
    'sensor.quantization': _NONNEG,
    'sensor.seed': Limit(0, 2**31 - 1, integer=True),
    'safety.u_limit': Limit(0.0, 1e20, lo_open=True),
    'safety.watchdog': Limit(1e-4, 10.0),
    # reference and run
    'trajectory.period': _POSITIVE,
    'trajectory.ramp': _POSITIVE,
    'run.duration': _POSITIVE,
    'run.transient': _NONNEG,
    'run.diverged_e_max': _POSITIVE,
    'run.diverged_x_max': _POSITIVE,
    'run.diverged_saturation_time': _POSITIVE,
    'run.degraded_on_time': Limit(0.0, 1.0),
    'run.degraded_stall': _POSITIVE,
    'run.degraded_trips': Limit(0, 10**9, integer=True),
}
"""Range of each numeric scenario field that has one of its own."""


MAX_STEPS = 10**8
"""Most RK4 steps one run may take: run.duration / controller.period × plant.substeps.

The paper run takes 80,000; 10⁸ is some 7 simulated hours of it at 1 kHz and several
minutes of wall time offline, so a duration, period or substep count that asks for more is a
typo (``1e9`` for ``1e3``), refused before anything runs instead of running for hours.
"""


def steps_error(duration: float, period: float, substeps: int) -> str | None:
    """Why a run of ``duration`` s at ``period`` with ``substeps`` RK4 steps a period is too long.

    Args:
        duration: ``run.duration`` (s).
        period: ``controller.period`` (s).
        substeps: ``plant.substeps``.

    Returns:
        ``'duration/period x substeps = 4e+12 RK4 steps exceeds 1e+08 (limits.MAX_STEPS)'``,
        or None if the run fits.
    """
    steps = duration / period * substeps
    if steps <= MAX_STEPS:
        return None
    return (f'duration/period x substeps = {duration:g}/{period:g} x {substeps} = {steps:.3g} RK4 steps '
            f'exceeds {MAX_STEPS:.0e} (limits.MAX_STEPS)')


def limit_error(name: str, value: float) -> str | None:
    """Why a number breaks the range of a field.

    Args:
        name: Dotted field name (``controller.k_s1``; no index for a list entry).
        value: The number.

    Returns:
        ``'must be > 0, got 0'`` and the like, or None if it lies in the range (or the
        field has none).
    """
    lim = LIMITS.get(name)
    if lim is None or lim.contains(value):
        return None
    return f'{lim.describe()}, got {value}'


def is_integer(name: str) -> bool:
    """Whether a numeric field takes integers only (``plant.order``, ``sensor.seed``, …)."""
    lim = LIMITS.get(name)
    return lim is not None and lim.integer


def value_error(name: str, value: Any) -> str | None:
    """Why a value is not allowed for a numeric field.

    Not a number (an integer where :func:`is_integer`), not finite, out of range.

    Args:
        name: Dotted field name (see :func:`limit_error`).
        value: The value as given (``True`` is not a number here).

    Returns:
        The reason, or None if the value is allowed.
    """
    integer = is_integer(name)
    if isinstance(value, bool) or not isinstance(value, int if integer else (int, float)):
        kind = 'an integer' if integer else 'a number'
        return f'expected {kind}, got {type(value).__name__} {value!r}'
    if not math.isfinite(value):
        return f'must be finite, got {value}'
    return limit_error(name, value)


FIELD_HELP: Mapping[str, str] = yaml.safe_load(resources.files(__package__).joinpath('field_help.yaml').read_text())
"""Dotted field name -> what it means, in a few words (data: ``field_help.yaml`` beside this module)."""
