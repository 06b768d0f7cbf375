"""Parameter bounds: Assumptions 1, 2, 4, the split (7)–(8), and the box Ω of ϑ.

The controller adapts ϑ = [1/(mb), a_1/(mb), …, a_p/(mb), d_c/(mb)] (12). Its box Ω is
derived here from the physical bounds by interval arithmetic. The paper's Remark 1 writes
ϑ_max = [a_i,max/(mb)_min, …] and ϑ_min = [a_i,min/(mb)_max, …]; that is right only for
a_i ≥ 0. For a_2 ∈ [−3, −1] and mb ∈ [0.25, 2.7] it gives ϑ_min = −1.11 > ϑ_max = −4, an
empty interval; the true range is [−12, −0.37]. :func:`paper_theta_bounds` keeps the
paper's formula for comparison only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..errors import ModelError
from .backlash import BacklashBounds

__all__ = ['Interval', 'ParameterBounds', 'Split', 'midpoint_d_c', 'midpoint_split', 'paper_theta_bounds', 'theta_true']


@dataclass(frozen=True)
class Interval:
    """A closed interval [lo, hi] with lo ≤ hi."""

    lo: float
    hi: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lo) and math.isfinite(self.hi)):
            raise ModelError(f'interval bounds must be finite, got [{self.lo}, {self.hi}]')
        if self.lo > self.hi:
            raise ModelError(f'empty interval [{self.lo}, {self.hi}]')

    def __mul__(self, other: Interval) -> Interval:
        """Interval product: min/max over the four endpoint products."""
        c = (self.lo * other.lo, self.lo * other.hi, self.hi * other.lo, self.hi * other.hi)
        return Interval(min(c), max(c))

    def reciprocal(self) -> Interval:
        """1/[lo, hi] for an interval that excludes 0."""
        if self.lo <= 0 <= self.hi:
            raise ModelError(f'reciprocal of an interval containing 0: [{self.lo}, {self.hi}]')
        return Interval(1.0 / self.hi, 1.0 / self.lo)

    @property
    def width(self) -> float:
        """hi − lo."""
        return self.hi - self.lo

    def __contains__(self, v: float) -> bool:
        return self.lo <= v <= self.hi


@dataclass(frozen=True)
class ParameterBounds:
    """Everything the controller knows about the plant's parameters.

    Attributes:
        a: Bounds of a_1 … a_p (Assumption 1).
        b: Bounds of b, 0 < b_min (Assumption 1).
        backlash: Bounds of m, mB_r, mB_l (Assumption 4).
        B0: Bound of |Δ(x, t)| (Assumption 2).
        delta_d: Bound of |d_c| (8).
        delta_Delta: Bound of |Δ*(t)| (8).
    """

    a: tuple[Interval, ...]
    b: Interval
    backlash: BacklashBounds
    B0: float
    delta_d: float
    delta_Delta: float

    def __post_init__(self) -> None:
        if self.b.lo <= 0:
            raise ModelError(f'b_min must be > 0, got {self.b.lo}')
        for key in ('B0', 'delta_d', 'delta_Delta'):
            v = getattr(self, key)
            if not (math.isfinite(v) and v >= 0):
                raise ModelError(f'{key} must be finite and >= 0, got {v}')

    @property
    def p(self) -> int:
        """Number of regressors."""
        return len(self.a)

    @property
    def mb(self) -> Interval:
        """Bounds of the product m·b (both positive)."""
        return Interval(self.backlash.m_min, self.backlash.m_max) * self.b

    def theta_bounds(self) -> tuple[Interval, ...]:
        """Box Ω of ϑ by interval arithmetic: p + 2 intervals."""
        inv = self.mb.reciprocal()
        dc = Interval(-self.delta_d, self.delta_d)
        return (inv, *(ai * inv for ai in self.a), dc * inv)

    @property
    def delta_bar_max(self) -> float:
        """Δ̄_max = δ_Δ/(mb)_min, the bound of |Δ*/(mb)| of Remark 1."""
        return self.delta_Delta / self.mb.lo


def theta_true(a: tuple[float, ...], b: float, m: float, d_c: float) -> tuple[float, ...]:
    """ϑ of (12) for given true parameters."""
    mb = m * b
    return (1.0 / mb, *(ai / mb for ai in a), d_c / mb)


def paper_theta_bounds(bounds: ParameterBounds) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The paper's ϑ_min, ϑ_max of Remark 1, literally (not an Interval: it can be empty).

    Returns:
        (ϑ_min, ϑ_max) as the paper writes them.
    """
    mb = bounds.mb
    t_max = (1 / mb.lo, *(ai.hi / mb.lo for ai in bounds.a), bounds.delta_d / mb.lo)
    t_min = (1 / mb.hi, *(ai.lo / mb.hi for ai in bounds.a), -bounds.delta_d / mb.hi)
    return t_min, t_max


@dataclass(frozen=True)
class Split:
    """The split (7) of b·d_b + Δ into a constant d_c and a bounded Δ*(t).

    Attributes:
        delta_d: Bound of |d_c|.
        delta_Delta: Bound of |Δ*|.
    """

    delta_d: float
    delta_Delta: float


def midpoint_split(b: Interval, backlash: BacklashBounds, B0: float) -> Split:
    """Split (7) that puts the centre of the d_b band in d_c and the rest in Δ*.

    d_b ∈ [−mB_r, −mB_l] (Lemma 1). Taking d_c = b·(−mB_r − mB_l)/2, the band's midpoint,
    minimises the worst |Δ*| = |b (d_b − mid)| + |Δ| ≤ b (mB_r − mB_l)/2 + B0. Over the
    boxes: δ_d = b_max · max|mB_r + mB_l|/2 and δ_Δ = b_max ((mB_r)_max − (mB_l)_min)/2 + B0.

    Args:
        b: Bounds of b.
        backlash: Bounds of Assumption 4.
        B0: Bound of |Δ| (Assumption 2).

    Returns:
        The bounds δ_d, δ_Δ of (8).
    """
    s_lo = backlash.mBr_min + backlash.mBl_min
    s_hi = backlash.mBr_max + backlash.mBl_max
    delta_d = b.hi * max(abs(s_lo), abs(s_hi)) / 2.0
    delta_Delta = b.hi * (backlash.mBr_max - backlash.mBl_min) / 2.0 + B0
    return Split(delta_d, delta_Delta)


def midpoint_d_c(b: float, m: float, B_r: float, B_l: float) -> float:
    """True d_c of the midpoint split: b·(−mB_r − mB_l)/2."""
    return -b * m * (B_r + B_l) / 2.0
