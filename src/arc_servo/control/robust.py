"""The robust term u_s2 of (13): Remark 1's law (18) and a sampled-data variant.

Both satisfy (16) s·u_s2 ≤ 0, being −k₂ s with k₂ ≥ 0. They differ in how large k₂ may be.

* ``remark1``: k₂ = (‖ϑ̃_max‖‖φ‖ + Δ̄_max)² / (4ε), exactly (18). It meets (17) with the
  chosen ε in continuous time. With the paper's bounds k₂ ≈ 1.4·10⁵ s⁻¹ (median; 1.5·10⁴ to
  3·10⁷) along the paper trajectory, while a loop sampled with period T and plant gain mb ≤ (mb)_max is stable
  only for T·mb·(k_s1 + k₂) < 2: at T = 1 ms that is k₂ ≲ 740. The literal law therefore
  diverges at 1 ms (see docs/robust_term.md for the figures).
* ``sampled`` (default): the bound h(φ, ϑ̂) ≥ |ϑ̃ᵀφ + Δ̄| is taken component-wise,
  h = Σ max(ϑ̂_i − ϑ_i,min, ϑ_i,max − ϑ̂_i)|φ_i| + Δ̄_max ≤ ‖ϑ̃_max‖‖φ‖ + Δ̄_max, and the total
  gain is capped so the sampled loop keeps its stability margin for a loop delay of d
  samples: k_s1 + k₂ ≤ k_cap = c·a*(d)/(T (mb)_max), a*(d) = 2 sin(π/(4d + 2)) the
  stability limit of s⁺ = s − a s₋d, c ≤ 1 a margin. Where the cap is not active (17)
  holds with ε; where it is, it holds with ε_eff = h²/(4k₂) > ε, which the controller
  reports, and which enters its Theorem-1 envelope.
* ``none``: u_s2 = 0 (a baseline, ARC without robust term; no envelope is promised).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

from ..errors import ModelError
from ..model.ops import ARRAY, SCALAR, Ops

__all__ = ['ROBUST_KINDS', 'RobustTerm', 'delay_gain_limit']

ROBUST_KINDS = ('sampled', 'remark1', 'none')


def delay_gain_limit(delay: int) -> float:
    """Stability limit a*(d) of s_{k+1} = s_k − a s_{k−d}: 2 sin(π / (4d + 2))."""
    if delay < 0:
        raise ModelError(f'loop delay must be >= 0 samples, got {delay}')
    return 2.0 * math.sin(math.pi / (4 * delay + 2))


@dataclass(frozen=True)
class RobustTerm:
    """A robust term u_s2 = −k₂ s with its parameters.

    Attributes:
        kind: One of :data:`ROBUST_KINDS`.
        epsilon: ε of (17), > 0.
        lo: ϑ_min (box Ω).
        hi: ϑ_max.
        delta_bar_max: Δ̄_max of Remark 1.
        k_s1: Gain of u_s1 (needed for the cap).
        k_cap: Cap of k_s1 + k₂ (``sampled`` only; ``inf`` for the others).
    """

    kind: str
    epsilon: float
    lo: tuple[float, ...]
    hi: tuple[float, ...]
    delta_bar_max: float
    k_s1: float
    k_cap: float = math.inf

    def __post_init__(self) -> None:
        if self.kind not in ROBUST_KINDS:
            raise ModelError(f'robust term must be one of {ROBUST_KINDS}, got {self.kind!r}')
        if not self.epsilon > 0:
            raise ModelError(f'epsilon must be > 0, got {self.epsilon}')
        if self.kind == 'sampled' and not self.k_cap > self.k_s1:
            raise ModelError(f'gain cap {self.k_cap:.4g} must exceed k_s1={self.k_s1}: '
                             'lower k_s1 or the period, or raise gain_margin')
        # ϑ_min, ϑ_max as vectors of each back-end (not fields: derived, excluded from ==)
        object.__setattr__(self, '_boxes', {o.name: (o.cvec(self.lo), o.cvec(self.hi))
                                            for o in (SCALAR, ARRAY)})
        object.__setattr__(self, '_width_norm',
                           math.sqrt(sum((hi - lo) ** 2 for lo, hi in zip(self.lo, self.hi, strict=True))))

    @property
    def width_norm(self) -> float:
        """‖ϑ̃_max‖ = ‖ϑ_max − ϑ_min‖ of Remark 1."""
        return self._width_norm

    def __call__(self, s: Any, phi: Sequence[Any], theta_hat: Sequence[Any],
                 ops: Ops = SCALAR) -> tuple[Any, Any]:
        """Return (u_s2, ε_eff) for the current sample.

        Args:
            s: Sliding variable (10).
            phi: Regressor φ of (12).
            theta_hat: Current estimate (inside Ω).
            ops: Back-end.

        Returns:
            u_s2 and the ε with which (17) holds for it (``inf`` for ``none``).
        """
        if self.kind == 'none':
            return 0.0 * s, math.inf
        if self.kind == 'remark1':
            norm_phi = ops.sqrt(ops.sum_sq(phi))
            h = self.width_norm * norm_phi + self.delta_bar_max
            return -(h * h / (4.0 * self.epsilon)) * s, self.epsilon + 0.0 * s
        lo, hi = self._boxes[ops.name]
        h = ops.slack_abs_sum(self.delta_bar_max, theta_hat, lo, hi, phi)
        h2 = h * h
        k2_cap = self.k_cap - self.k_s1
        k2 = ops.minimum(h2 / (4.0 * self.epsilon), k2_cap)
        # k2 below the cap: (17) holds with ε; at the cap with h²/(4 k2_cap) > ε.
        return -k2 * s, ops.maximum(self.epsilon, h2 / (4.0 * k2_cap))
