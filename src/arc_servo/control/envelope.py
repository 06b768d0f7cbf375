"""The Theorem-1 envelope (19) for an unknown mb and a time-varying ε_eff.

Between samples k and k+1 (interval Δt_k, ε_eff of sample k held) the comparison system
of (21) for E ≥ s² is one step of

    E_{k+1} = f(E_k, mb) = c_k + (E_k − c_k)·a(mb),   c_k = ε_eff,k / k_s1,
    a(mb) = exp(−2 mb k_s1 Δt_k) ∈ (0, 1),   E_0 = s(0)².

mb is unknown in [(mb)_min, (mb)_max]. f is increasing in E_k (a > 0) and affine in a, so
over the box its maximum sits at an end: (mb)_min where E_k ≥ c_k, (mb)_max where E_k < c_k.
The sequence U_{k+1} = max(f(U_k, (mb)_min), f(U_k, (mb)_max)), U_0 = s(0)², therefore
bounds E_k(mb) for every mb of the box (induction: E_{k+1}(mb) = f(E_k(mb), mb) ≤ f(U_k, mb)
≤ U_{k+1}), and |s| ≤ √U_k. Propagating the two ends separately bounds the box only for a
constant ε (docs/robust_term.md section 4 has the derivation and the numbers).

The step is written once against the ops back-ends (:mod:`arc_servo.model.ops`), so the
scalar loop and the batch simulator evaluate the same formula.
"""

from __future__ import annotations

import math
from typing import Any

from ..errors import ModelError
from ..model.ops import SCALAR, Ops

__all__ = ['Theorem1Envelope', 'envelope_step']


def envelope_step(E: Any, target: Any, decay_lo: float, decay_hi: float, ops: Ops = SCALAR) -> Any:
    """One step of the worst case over the box: c + max((E − c)·a_lo, (E − c)·a_hi).

    Args:
        E: Bound U_k on s² (float, or (N,) array on ARRAY).
        target: c_k = ε_eff,k / k_s1 (same shape).
        decay_lo: a((mb)_min) = exp(−2 (mb)_min k_s1 Δt).
        decay_hi: a((mb)_max).
        ops: Back-end.

    Returns:
        U_{k+1}.
    """
    d = E - target
    return target + ops.maximum(d * decay_lo, d * decay_hi)


class Theorem1Envelope:
    """The running bound √U_k on |s| of (19), valid for every mb in the box.

    Args:
        k_s1: Gain of u_s1, > 0.
        mb_lo: (mb)_min, > 0.
        mb_hi: (mb)_max, ≥ mb_lo.
        ops: Back-end.

    Raises:
        ModelError: A gain or bound out of range.
    """

    def __init__(self, k_s1: float, mb_lo: float, mb_hi: float, ops: Ops = SCALAR) -> None:
        if not (k_s1 > 0 and 0 < mb_lo <= mb_hi):
            raise ModelError(f'envelope needs k_s1 > 0 and 0 < mb_lo <= mb_hi, got {k_s1}, {mb_lo}, {mb_hi}')
        self.k_s1 = k_s1
        self.mb = (mb_lo, mb_hi)
        self.ops = ops
        self.reset()

    def reset(self) -> None:
        """Start again: the next :meth:`update` sets U_0 = s²."""
        self._E: Any = None
        self._t = 0.0
        self._eps: Any = None

    def update(self, t: float, s: Any, eps_eff: Any) -> Any:
        """Advance the bound to the sample taken at t.

        Args:
            t: Time of the sample (s); a t not after the previous one does not advance U.
            s: Sliding variable of this sample (sets U_0 on the first call).
            eps_eff: ε with which (17) holds for this sample; it acts over the interval
                to the next sample.

        Returns:
            √U at t, the bound on |s|.
        """
        if self._E is None:
            self._E = s * s
        else:
            dt = t - self._t
            if dt > 0:
                k = self.k_s1
                lo, hi = self.mb
                self._E = envelope_step(self._E, self._eps / k, math.exp(-2.0 * lo * k * dt),
                                        math.exp(-2.0 * hi * k * dt), self.ops)
        self._t = t
        self._eps = eps_eff
        return self.ops.sqrt(self._E)
