"""The ARC law (10)–(18) for a plant of class (1) behind an unknown backlash.

At each sample k the controller

1. completes the adaptation (14) of the previous sample over the *actual* interval
   t_k − t_{k−1} (capped at ``max_adapt_dt`` so a stall or a gap in the data does not
   become one huge step): ϑ̂_k = clip(ϑ̂_{k−1} + Δt Γ φ_{k−1} s_{k−1}, Ω);
2. forms s = Λᵀ X_e (10) and φ = [Λ_vᵀ X_e − x_d⁽ⁿ⁾, Y_1, …, Y_p, 1] (12);
3. returns u = u_a + u_s1 + u_s2 with u_a = −ϑ̂ᵀφ, u_s1 = −k_s1 s (13)–(14) and u_s2 from
   :mod:`arc_servo.control.robust`.

Steps 1 and 2 are the functions :func:`adaptation_interval` and :func:`sliding_variable`, which
the baselines (:mod:`arc_servo.control.baselines`) share, and :func:`gain_cap` is the cap of
the ``sampled`` robust term that the scenario validation checks k_s1 against.

The diagnostics carry the ϑ̂ used for u (before its update), the ε the robust term
guarantees for this sample (``ε_eff``) and the Theorem-1 envelope (19) with it, started from
the first sample's s. Because mb is unknown and ε_eff varies, the envelope propagates the
worst case of each step over [(mb)_min, (mb)_max] (:mod:`arc_servo.control.envelope`), so it
bounds |s| for every mb of the box.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

from ..errors import ModelError
from ..limits import value_error
from ..model.bounds import ParameterBounds
from ..model.ops import SCALAR, Ops
from ..model.plant import PlantSpec
from .envelope import Theorem1Envelope
from .projection import projected_step
from .robust import RobustTerm, delay_gain_limit

__all__ = [
    'ARCController', 'ControllerConfig', 'ControlOutput', 'adaptation_interval', 'gain_cap', 'inert_under_gain_cap',
    'lambda_coefficients', 'sliding_variable',
]

# attribute -> scenario key of the ControllerConfig fields with a range (arc_servo.limits)
_SCENARIO_KEYS = {'period': 'period', 'lam': 'lambda', 'k_s1': 'k_s1', 'epsilon': 'epsilon',
                  'loop_delay': 'loop_delay', 'gain_margin': 'gain_margin', 'max_adapt_dt': 'max_adapt_dt'}


@dataclass(frozen=True)
class ControllerConfig:
    """Gains and settings of the ARC law.

    Attributes:
        period: Nominal sampling period T (s).
        lam: λ of (10), > 0.
        k_s1: Gain of u_s1, > 0.
        epsilon: ε of (17), > 0.
        gamma: Diagonal of Γ, p + 2 positive entries.
        theta0: ϑ̂(0), inside Ω.
        robust: ``sampled``, ``remark1`` or ``none``.
        loop_delay: Samples of delay the ``sampled`` gain cap allows for.
        gain_margin: Fraction c ∈ (0, 1] of the sampled-loop stability limit used.
        max_adapt_dt: Longest interval one adaptation step integrates over (s).

    Raises:
        ModelError: A value outside its range (:data:`arc_servo.limits.LIMITS`).
    """

    period: float
    lam: float
    k_s1: float
    epsilon: float
    gamma: tuple[float, ...]
    theta0: tuple[float, ...]
    robust: str = 'sampled'
    loop_delay: int = 1
    gain_margin: float = 0.5
    max_adapt_dt: float = 0.005

    def __post_init__(self) -> None:
        checks = [(key, getattr(self, attr)) for attr, key in _SCENARIO_KEYS.items()]
        checks.extend(('gamma', g) for g in self.gamma)
        for key, v in checks:
            err = value_error(f'controller.{key}', v)
            if err is not None:
                raise ModelError(f'controller.{key}: {err}')


@dataclass
class ControlOutput:
    """Result of one controller step (one row of the diagnostics topic).

    Attributes:
        u: Command.
        s: Sliding variable (10).
        u_a: Model compensation −ϑ̂ᵀφ.
        u_s1: −k_s1 s.
        u_s2: Robust term.
        theta: ϑ̂ used for this u.
        envelope: Theorem-1 bound on |s| at this sample, for every mb of the box (NaN: none
            promised).
        eps_eff: ε with which (17) holds for this sample (inf: no robust term, no finite ε).
        phi: Regressor φ of (12), p + 2 entries (the one used for u and for the next
            adaptation step).

    Vectors (``theta``, ``phi``) are tuples of floats on the SCALAR back-end and (p + 2, N)
    arrays on ARRAY (iterating over one gives its p + 2 components either way).
    """

    u: Any
    s: Any
    u_a: Any
    u_s1: Any
    u_s2: Any
    theta: tuple[Any, ...]
    envelope: Any
    eps_eff: Any
    phi: tuple[Any, ...] = ()


def lambda_coefficients(n: int, lam: float) -> tuple[float, ...]:
    """Λ of (10): coefficient of x_e⁽ⁱ⁾ in (d/dt + λ)ⁿ⁻¹ x_e, i = 0 … n−1."""
    return tuple(math.comb(n - 1, i) * lam ** (n - 1 - i) for i in range(n))


def sliding_variable(Lam: Sequence[float], x: Sequence[Any], xd: Sequence[Any]) -> tuple[Any, Any]:
    """s = Λᵀ X_e (10) and φ₀ = Λ_vᵀ X_e − x_d⁽ⁿ⁾, the first entry of φ in (12).

    Args:
        Lam: Λ (n entries, :func:`lambda_coefficients`).
        x: State (at least n components).
        xd: Reference [y_d, …, y_d⁽ⁿ⁾] (n + 1 components).

    Returns:
        (s, φ₀), floats or arrays as the inputs are.
    """
    n = len(Lam)
    e = [x[i] - xd[i] for i in range(n)]
    s = Lam[n - 1] * e[n - 1]
    v = -xd[n]
    for i in range(n - 1):
        s = s + Lam[i] * e[i]
        v = v + Lam[i] * e[i + 1]          # Λ_vᵀ X_e: Λ shifted by one derivative
    return s, v


def adaptation_interval(t: float, t_prev: float, max_dt: float) -> tuple[float, bool]:
    """The interval one adaptation (integrator) step covers: t − t_prev, at most ``max_dt``.

    The cap keeps a stall or a gap in the data from becoming one huge Euler step.

    Args:
        t: Time of the current sample (s).
        t_prev: Time of the sample whose rate is integrated (s).
        max_dt: Longest interval (``controller.max_adapt_dt``).

    Returns:
        (Δt, whether it was capped); Δt ≤ 0 means no step.
    """
    dt = t - t_prev
    if dt > max_dt:
        return max_dt, True
    return dt, False


def gain_cap(config: ControllerConfig, mb_max: float) -> float:
    """Cap on k_s1 + k₂ of the ``sampled`` robust term: c·a*(d)/(T (mb)_max).

    Args:
        config: Gains (robust kind, gain margin c, loop delay d, period T).
        mb_max: (mb)_max of the bounds.

    Returns:
        The cap; ``inf`` for the other robust kinds (no cap).
    """
    if config.robust != 'sampled':
        return math.inf
    return config.gain_margin * delay_gain_limit(config.loop_delay) / (config.period * mb_max)


def inert_under_gain_cap(config: ControllerConfig, mb_max: float, delta_bar_max: float) -> tuple[str, ...]:
    """Fields that do not change u because the gain cap of the ``sampled`` term binds at every sample.

    u_s2's gain is k₂ = min(h²/(4ε), k_cap − k_s1) with h ≥ Δ̄_max (the slack sum is ≥ 0), so
    when Δ̄_max²/(4ε) ≥ k_cap − k_s1 the cap binds always and u_s1 + u_s2 = −k_cap s: neither
    k_s1 nor ε enters the command (to rounding); they change only ε_eff and the Theorem-1
    envelope (docs/robust_term.md). The stiffness is then set by k_cap (T, (mb)_max,
    ``loop_delay``, ``gain_margin``).

    Args:
        config: Gains.
        mb_max: (mb)_max of the bounds.
        delta_bar_max: Δ̄_max of Remark 1 (``ParameterBounds.delta_bar_max``).

    Returns:
        ``('controller.k_s1', 'controller.epsilon')`` when the cap always binds, else ``()``.
    """
    k_cap = gain_cap(config, mb_max)
    if delta_bar_max * delta_bar_max / (4.0 * config.epsilon) >= k_cap - config.k_s1:
        return ('controller.k_s1', 'controller.epsilon')
    return ()


class ARCController:
    """Adaptive robust controller (13)–(14) with projection (9).

    Args:
        spec: Plant structure (order and regressors Y_i, known to the controller).
        bounds: Known parameter bounds; they fix Ω and Δ̄_max.
        config: Gains.
        ops: Back-end: floats for one loop, arrays for a batch of plants.

    Raises:
        ModelError: Sizes that do not match p + 2, or ϑ̂(0) outside Ω.
    """

    def __init__(self, spec: PlantSpec, bounds: ParameterBounds, config: ControllerConfig,
                 ops: Ops = SCALAR) -> None:
        q = spec.p + 2
        if bounds.p != spec.p:
            raise ModelError(f'bounds give {bounds.p} regressor parameters, the plant has {spec.p}')
        if len(config.gamma) != q or len(config.theta0) != q:
            raise ModelError(f'gamma and theta0 need p + 2 = {q} entries')
        box = bounds.theta_bounds()
        self.lo = tuple(iv.lo for iv in box)
        self.hi = tuple(iv.hi for iv in box)
        for i, (th, lo, hi) in enumerate(zip(config.theta0, self.lo, self.hi, strict=True)):
            if not lo <= th <= hi:
                raise ModelError(f'theta0[{i}]={th} lies outside Omega [{lo:.6g}, {hi:.6g}]')
        self.spec = spec
        self.bounds = bounds
        self.config = config
        self.ops = ops
        self.n = spec.order
        self.regressors = spec.compile(ops).regressors
        self.Lam = lambda_coefficients(self.n, config.lam)
        self._envelope = Theorem1Envelope(config.k_s1, bounds.mb.lo, bounds.mb.hi, ops)
        self.robust = RobustTerm(config.robust, config.epsilon, self.lo, self.hi,
                                 bounds.delta_bar_max, config.k_s1, gain_cap(config, bounds.mb.hi))
        # Γ and the box as vectors of the back-end (tuples on SCALAR, (q, 1) on ARRAY)
        self._gamma = ops.cvec(config.gamma)
        self._lo, self._hi = ops.cvec(self.lo), ops.cvec(self.hi)
        self._packed = ops.name != 'scalar'
        self.reset()

    @property
    def k_cap(self) -> float:
        """Cap on k_s1 + k₂ of the ``sampled`` robust term (``inf`` otherwise)."""
        return self.robust.k_cap

    def reset(self, theta: Sequence[Any] | None = None) -> None:
        """Forget the past: ϑ̂ back to ϑ̂(0) (or ``theta``), no pending adaptation."""
        th = self.config.theta0 if theta is None else theta
        # ARRAY: a (q, N) array (a constant ϑ̂(0) gives (q, 1) and broadcasts on the first step)
        self.theta: Any = tuple(th) if self.ops.name == 'scalar' else self.ops.vec(th)
        self._prev: tuple[float, Any, tuple[Any, ...]] | None = None
        self._envelope.reset()
        self.adapt_dt_clamped = 0

    def set_estimates(self, theta: Sequence[float]) -> tuple[float, ...]:
        """Take over estimates from elsewhere (a restarted controller resuming), projected into Ω.

        Args:
            theta: p + 2 values.

        Returns:
            The estimates now held (clipped to Ω, so P1 holds whatever was given).

        Raises:
            ModelError: Wrong length or a non-finite value.
        """
        if len(theta) != len(self._lo) or not all(math.isfinite(v) for v in theta):
            raise ModelError(f'need {len(self._lo)} finite estimates, got {list(theta)!r}')
        self.theta = tuple(min(max(float(v), lo), hi) for v, lo, hi in zip(theta, self._lo, self._hi, strict=True))
        self._prev = None
        return self.theta

    def step(self, t: float, x: Sequence[Any], xd: Sequence[Any], adapt: bool = True) -> ControlOutput:
        """Compute the command for the state sample taken at time t.

        Args:
            t: Time of the state sample (s).
            x: State [x, ẋ, …, x⁽ⁿ⁻¹⁾] (n components).
            xd: Reference [y_d, ẏ_d, …, y_d⁽ⁿ⁾] at t (n + 1 components).
            adapt: False on stale inputs: this sample's φ and s are not integrated (the
                next interval, which (14) would take them for, starts at the next fresh
                sample instead); the interval before it, from the previous fresh sample,
                still is. The estimates stay in Ω either way.

        Returns:
            The command and its diagnostics.
        """
        cfg, n, ops = self.config, self.n, self.ops
        if self._prev is not None:            # a fresh sample (stale ones are not kept)
            t0, s0, phi0 = self._prev
            dt, capped = adaptation_interval(t, t0, cfg.max_adapt_dt)
            if capped:
                self.adapt_dt_clamped += 1
            if dt > 0:
                rate = ops.vmul3(self._gamma, phi0, s0)          # Γ φ s, componentwise
                self.theta = projected_step(self.theta, rate, dt, self._lo, self._hi, ops)
        s, v = sliding_variable(self.Lam, x, xd)
        phi = (v, *self.regressors(*x[:n]), 1.0 + 0.0 * s)
        if self._packed:
            phi = ops.vec(phi)                               # ARRAY: one (q, N) array
        theta = self.theta
        u_a = ops.neg_dot(theta, phi)                        # −ϑ̂ᵀφ
        u_s1 = -cfg.k_s1 * s
        u_s2, eps_eff = self.robust(s, phi, theta, ops)
        # no robust term, no ε: Theorem 1 promises nothing
        envelope = math.nan + 0.0 * s if self.robust.kind == 'none' else self._envelope.update(t, s, eps_eff)
        # Forward Euler integrates a sample's Γφs over the interval after it: a stale
        # sample is not kept for that, adaptation restarts from the next fresh one.
        self._prev = (t, s, phi) if adapt else None
        return ControlOutput(u_a + u_s1 + u_s2, s, u_a, u_s1, u_s2, theta, envelope, eps_eff, phi)
