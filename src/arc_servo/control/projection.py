"""Projection-type adaptation (9) on the box Ω, in continuous and sampled time.

Γ is diagonal (the paper's (9) projects component by component, which keeps P2 only for
a diagonal Γ), so the box projection in the Γ⁻¹ metric is plain clipping.
"""

from __future__ import annotations

from typing import Any, Sequence

from ..model.ops import SCALAR, Ops

__all__ = ['proj', 'projected_step']


def proj(theta_hat: Sequence[float], v: Sequence[float], lo: Sequence[float],
         hi: Sequence[float]) -> tuple[float, ...]:
    """Continuous-time projection (9): zero the components that would leave the box.

    Args:
        theta_hat: Current estimate, inside [lo, hi].
        v: Unprojected rate Γ τ.
        lo: Lower bounds ϑ_min.
        hi: Upper bounds ϑ_max.

    Returns:
        Proj_ϑ̂(v).
    """
    out = []
    for th, vi, lo_i, hi_i in zip(theta_hat, v, lo, hi, strict=True):
        if (th >= hi_i and vi > 0) or (th <= lo_i and vi < 0):
            out.append(0.0)
        else:
            out.append(vi)
    return tuple(out)


def projected_step(theta_hat: Sequence[Any], rate: Sequence[Any], dt: float,
                   lo: Sequence[float], hi: Sequence[float], ops: Ops = SCALAR) -> tuple[Any, ...]:
    """Sampled-time counterpart of (9): ϑ̂⁺ = clip(ϑ̂ + dt·Γτ, ϑ_min, ϑ_max).

    Clipping is the Euclidean (and, for diagonal Γ, Γ⁻¹-weighted) projection onto the box,
    so P1 holds at every sample, and P2 holds in its discrete form
    (ϑ − ϑ̂⁺)ᵀ Γ⁻¹ (ϑ̂⁺ − ϑ̂ − dt Γτ) ≥ 0 for every ϑ in Ω.

    Args:
        theta_hat: Estimate before the step.
        rate: Unprojected rate Γ τ, component-wise.
        dt: Step length (seconds).
        lo: Lower bounds.
        hi: Upper bounds.
        ops: Back-end.

    Returns:
        The estimate after the step, inside the box: a tuple of floats on SCALAR, a (q, N)
        array on ARRAY (it iterates as q rows, like a tuple of (N,) arrays).
    """
    return ops.vclip_axpy(theta_hat, dt, rate, lo, hi)
