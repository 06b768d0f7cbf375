"""Backlash operator (2), its linear decomposition (3)–(4) and Lemma 1's bound (5).

The controller's command u is sampled and held, so the backlash sees a piecewise-constant
input. Between two samples u jumps; (2) then moves the output w onto the line the jump
pushes it against, or leaves it where it is when the new u lies inside the gap. That is
the *play operator*, exact for jumps and for any monotone motion of u between samples::

    w_k = clip(w_{k-1}, m (u_k - B_r), m (u_k - B_l))

because ``m (u - B_r)`` (right, upward line) lies below ``m (u - B_l)`` (left line) when
``B_l < B_r``. The same function runs on floats and on arrays (one element per plant).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from ..errors import ModelError
from .ops import SCALAR, Ops

__all__ = ['Backlash', 'BacklashBounds', 'BacklashParams', 'gap_mask', 'model_error', 'play']


@dataclass(frozen=True)
class BacklashParams:
    """Backlash parameters of (2).

    Attributes:
        m: Slope of both lines, m > 0.
        B_r: Right crossing of the upward line, m·B_r > 0 (Assumption 3).
        B_l: Left crossing of the downward line, m·B_l < 0 (Assumption 3).
    """

    m: float
    B_r: float
    B_l: float

    def __post_init__(self) -> None:
        for key in ('m', 'B_r', 'B_l'):
            if not math.isfinite(getattr(self, key)):
                raise ModelError(f'backlash {key} must be finite')
        if self.m <= 0:
            raise ModelError(f'backlash m must be > 0, got {self.m}')
        if self.m * self.B_r <= 0:
            raise ModelError(f'backlash m*B_r must be > 0 (Assumption 3), got {self.m * self.B_r}')
        if self.m * self.B_l >= 0:
            raise ModelError(f'backlash m*B_l must be < 0 (Assumption 3), got {self.m * self.B_l}')

    def lower(self, u: float) -> float:
        """Return the upward (right) line m (u − B_r) at u."""
        return self.m * (u - self.B_r)

    def upper(self, u: float) -> float:
        """Return the downward (left) line m (u − B_l) at u."""
        return self.m * (u - self.B_l)


def play(w_prev: Any, u: Any, m: Any, B_r: Any, B_l: Any, ops: Ops = SCALAR) -> Any:
    """One step of (2) for a held input: the play operator.

    Args:
        w_prev: Output before the step.
        u: New input sample.
        m: Slope.
        B_r: Right crossing.
        B_l: Left crossing.
        ops: Back-end (floats or arrays).

    Returns:
        The new output w.
    """
    return ops.clip(w_prev, m * (u - B_r), m * (u - B_l))


def gap_mask(w: Any, u: Any, m: Any, B_r: Any, B_l: Any, tol: float = 1e-12) -> Any:
    """Whether w lies strictly inside the band between the lines at u (u traversing the gap).

    Works on floats and arrays alike.
    """
    return (w > m * (u - B_r) + tol) & (w < m * (u - B_l) - tol)


def model_error(w: Any, u: Any, m: Any) -> Any:
    """Return d_b = w − m u, the model error of the linear description (3)–(4)."""
    return w - m * u


@dataclass(frozen=True)
class BacklashBounds:
    """Known bounds of Assumption 4.

    Attributes:
        m_min: Lower bound of m (> 0).
        m_max: Upper bound of m.
        mBr_min: Lower bound of m·B_r (> 0).
        mBr_max: Upper bound of m·B_r.
        mBl_min: Lower bound of m·B_l.
        mBl_max: Upper bound of m·B_l (< 0).
    """

    m_min: float
    m_max: float
    mBr_min: float
    mBr_max: float
    mBl_min: float
    mBl_max: float

    def __post_init__(self) -> None:
        if not 0 < self.m_min <= self.m_max:
            raise ModelError('need 0 < m_min <= m_max')
        if not 0 < self.mBr_min <= self.mBr_max:
            raise ModelError('need 0 < mBr_min <= mBr_max')
        if not self.mBl_min <= self.mBl_max < 0:
            raise ModelError('need mBl_min <= mBl_max < 0')

    @property
    def rho(self) -> float:
        """Lemma 1: |d_b| ≤ ρ = max{(mB_r)_max, −(mB_l)_min}.

        On the upward line d_b = −mB_r, on the downward line d_b = −mB_l, and inside the gap
        w lies between the two lines, so d_b ∈ [−mB_r, −mB_l].
        """
        return max(self.mBr_max, -self.mBl_min)

    def contains(self, p: BacklashParams) -> bool:
        """Return whether ``p`` satisfies Assumption 4 with these bounds."""
        mbr, mbl = p.m * p.B_r, p.m * p.B_l
        return (self.m_min <= p.m <= self.m_max and self.mBr_min <= mbr <= self.mBr_max
                and self.mBl_min <= mbl <= self.mBl_max)


class Backlash:
    """Stateful backlash (2) for sampled, piecewise-constant input.

    Args:
        params: Slope and crossings.
        w0: Initial output w(0). It must lie between the two lines at ``u0``.
        u0: Input before the first sample.

    Raises:
        ModelError: ``w0`` outside the band the two lines allow at ``u0``.
    """

    def __init__(self, params: BacklashParams, w0: float, u0: float = 0.0) -> None:
        lo, hi = params.lower(u0), params.upper(u0)
        if not lo <= w0 <= hi:
            raise ModelError(f'w(0)={w0} must lie in [{lo}, {hi}] for u(0)={u0}')
        self.params = params
        self.w = float(w0)
        self.u = float(u0)

    def step(self, u: float) -> float:
        """Apply a new input sample and return the output w held until the next one."""
        p = self.params
        self.u = u
        self.w = play(self.w, u, p.m, p.B_r, p.B_l)
        return self.w

    @property
    def d_b(self) -> float:
        """Current model error d_b = w − m u of (3)."""
        return model_error(self.w, self.u, self.params.m)

    def in_gap(self, tol: float = 1e-12) -> bool:
        """Return whether w is strictly between the lines (the input is inside the gap)."""
        p = self.params
        return bool(gap_mask(self.w, self.u, p.m, p.B_r, p.B_l, tol))
