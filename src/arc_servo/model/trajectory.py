"""Desired trajectories y_d(t) with their derivatives up to order n.

The paper's reference is a sum of sines (Section IV). Each trajectory returns
(y_d, ẏ_d, …, y_d⁽ᵏ⁾) analytically, so the controller never differentiates numerically.

A scenario's ``trajectory`` section names the ``type`` (:data:`TRAJECTORY_TYPES`) and that
type's keys (:data:`TRAJECTORY_KEYS`, the fields of its class); :func:`trajectory_defaults`
gives the keys that have a default (the trajectory node declares one ROS parameter per key).
"""

from __future__ import annotations

import math
from dataclasses import MISSING, dataclass, fields
from typing import Any, Mapping, Protocol

from ..errors import ScenarioError
from ..limits import limit_error

__all__ = [
    'TRAJECTORY_KEYS', 'TRAJECTORY_TYPES', 'Constant', 'SmoothSquare', 'SumOfSines', 'Trajectory', 'make_trajectory',
    'trajectory_defaults',
]


class Trajectory(Protocol):
    """A reference: ``derivatives(t, order)`` returns order + 1 values."""

    def derivatives(self, t: float, order: int) -> tuple[float, ...]:
        """Return y_d and its first ``order`` derivatives at t."""

    def bounds(self, order: int) -> tuple[float, ...]:
        """Return bounds on sup_t |y_d⁽ᵏ⁾(t)| for k = 0..order (the reference's size)."""


@dataclass(frozen=True)
class SumOfSines:
    """y_d = offset + Σ A_j sin(ω_j t + φ_j) (ω in rad/s).

    Attributes:
        amplitudes: A_j.
        frequencies: ω_j (rad/s).
        phases: φ_j (rad).
        offset: Constant offset.
    """

    amplitudes: tuple[float, ...]
    frequencies: tuple[float, ...]
    phases: tuple[float, ...]
    offset: float = 0.0

    def derivatives(self, t: float, order: int) -> tuple[float, ...]:
        """k-th derivative: Σ A ωᵏ sin(ω t + φ + kπ/2), i.e. A ωᵏ·(sin, cos, −sin, −cos)[k mod 4]."""
        out = [self.offset] + [0.0] * order
        # strict=False: every step; make_trajectory checks the three lengths once
        for a, w, ph in zip(self.amplitudes, self.frequencies, self.phases, strict=False):
            x = w * t + ph
            sc = (math.sin(x), math.cos(x))
            g = a
            for k in range(order + 1):
                v = sc[k & 1]
                out[k] += g * (v if k & 2 == 0 else -v)
                g *= w
        return tuple(out)

    def bounds(self, order: int) -> tuple[float, ...]:
        """|offset| + Σ|A_j| for k = 0, Σ|A_j| |ω_j|ᵏ above (the triangle inequality)."""
        return tuple((abs(self.offset) if k == 0 else 0.0)
                     + sum(abs(a) * abs(w) ** k for a, w in zip(self.amplitudes, self.frequencies, strict=False))
                     for k in range(order + 1))


@dataclass(frozen=True)
class Constant:
    """y_d = value (a set-point).

    Attributes:
        value: The set-point.
    """

    value: float = 0.0

    def derivatives(self, t: float, order: int) -> tuple[float, ...]:
        """Set-point and zero derivatives."""
        return (self.value, *([0.0] * order))

    def bounds(self, order: int) -> tuple[float, ...]:
        """|value|, then zeros."""
        return (abs(self.value), *([0.0] * order))


@dataclass(frozen=True)
class SmoothSquare:
    """Square wave between ``low`` and ``high``, with quintic (minimum-jerk) transitions.

    Attributes:
        low: Lower level.
        high: Upper level.
        period: Full period (s).
        ramp: Duration of each transition (s), at most half the period.
    """

    low: float = -0.5
    high: float = 0.5
    period: float = 4.0
    ramp: float = 0.5

    def derivatives(self, t: float, order: int) -> tuple[float, ...]:
        """Levels with a quintic blend σ(τ) = 10τ³ − 15τ⁴ + 6τ⁵ at each switch."""
        half = self.period / 2
        tt = t % self.period
        rising = tt < half
        tau = (tt if rising else tt - half) / self.ramp
        a, b = (self.low, self.high) if rising else (self.high, self.low)
        if tau >= 1.0:
            return (b, *([0.0] * order))
        # derivatives of σ with respect to τ, then chain rule d/dt = (1/ramp) d/dτ
        poly = [0.0, 0.0, 0.0, 10.0, -15.0, 6.0]
        out = []
        for k in range(order + 1):
            c = poly
            for _ in range(k):
                c = [i * c[i] for i in range(1, len(c))] or [0.0]
            val = sum(ci * tau ** i for i, ci in enumerate(c))
            out.append((a if k == 0 else 0.0) + (b - a) * val / self.ramp ** k)
        return tuple(out)

    def bounds(self, order: int) -> tuple[float, ...]:
        """max(|low|, |high|), then the largest |derivative| over one transition (τ on a grid of 1001).

        The blend's derivatives are polynomials in τ ∈ [0, 1]; their extremes lie at the ends
        or inside, and the grid of 1001 points finds them to far better than the factor
        the divergence bounds put on top (:mod:`arc_servo.model.divergence`).
        """
        taus = [i / 1000 for i in range(1001)]
        peak = [0.0] * (order + 1)
        for tau in taus:
            t = tau * self.ramp
            peak = [max(p, abs(v)) for p, v in zip(peak, self.derivatives(t, order), strict=True)]
        return (max(abs(self.low), abs(self.high)), *peak[1:])


_CLASSES = {'sines': SumOfSines, 'constant': Constant, 'smooth_square': SmoothSquare}
TRAJECTORY_TYPES = tuple(_CLASSES)
"""Values of ``trajectory.type``."""
TRAJECTORY_KEYS: Mapping[str, tuple[str, ...]] = {
    kind: tuple(f.name for f in fields(cls)) for kind, cls in _CLASSES.items()}
"""Keys of each type's section besides ``type`` (the fields of its class)."""


def trajectory_defaults() -> dict[str, Any]:
    """Default of every trajectory key that has one, over all types (the classes' defaults).

    A scenario section must still give the keys :func:`make_trajectory` requires; these
    are for interfaces that need a value for every key (the trajectory node's parameters).

    Returns:
        key -> default (``amplitudes``, ``frequencies`` and ``phases`` have none).
    """
    return {f.name: f.default for cls in _CLASSES.values() for f in fields(cls) if f.default is not MISSING}


def _floats(cfg: Mapping[str, Any], key: str, field: str) -> tuple[float, ...]:
    v = cfg.get(key)
    if not isinstance(v, (list, tuple)) or not v or not all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v):
        raise ScenarioError(f'{field}.{key}', 'expected a non-empty list of finite numbers')
    return tuple(float(x) for x in v)


def _float(cfg: Mapping[str, Any], key: str, field: str) -> float:
    v = cfg.get(key)
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
        raise ScenarioError(f'{field}.{key}', f'expected a finite number, got {v!r}')
    err = limit_error(f'trajectory.{key}', v)      # the range of the key, whatever the section's name
    if err is not None:
        raise ScenarioError(f'{field}.{key}', err)
    return float(v)


def make_trajectory(cfg: Mapping[str, Any], field: str = 'trajectory') -> Trajectory:
    """Build a trajectory from its scenario section.

    Args:
        cfg: Mapping with ``type`` and the type's fields.
        field: Name of the section, for error messages.

    Returns:
        The trajectory.

    Raises:
        ScenarioError: Unknown type, missing or bad fields, unknown keys.
    """
    kind = cfg.get('type')
    if kind not in TRAJECTORY_KEYS:
        raise ScenarioError(f'{field}.type', f'must be one of {TRAJECTORY_TYPES}, got {kind!r}')
    extra = set(cfg) - set(TRAJECTORY_KEYS[kind]) - {'type'}
    if extra:
        raise ScenarioError(f'{field}.{sorted(extra)[0]}', f'unknown key for type {kind!r}')
    if kind == 'sines':
        amp = _floats(cfg, 'amplitudes', field)
        freq = _floats(cfg, 'frequencies', field)
        ph = _floats(cfg, 'phases', field) if 'phases' in cfg else (0.0,) * len(amp)
        if not len(amp) == len(freq) == len(ph):
            raise ScenarioError(f'{field}.frequencies', 'amplitudes, frequencies and phases differ in length')
        off = _float(cfg, 'offset', field) if 'offset' in cfg else 0.0
        return SumOfSines(amp, freq, ph, off)
    if kind == 'constant':
        return Constant(_float(cfg, 'value', field))
    period = _float(cfg, 'period', field)
    ramp = _float(cfg, 'ramp', field)
    if ramp > period / 2:
        raise ScenarioError(f'{field}.ramp', f'must be at most period/2 = {period / 2}')
    return SmoothSquare(_float(cfg, 'low', field), _float(cfg, 'high', field), period, ramp)
