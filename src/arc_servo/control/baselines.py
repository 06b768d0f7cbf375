"""Baseline controllers to compare the ARC law with.

Selected by the scenario's ``controller.type`` through :func:`arc_servo.control.factory.make_controller`
(docs/baselines.md gives the equations, their sources, the tuning and the measured results):

* ``arc`` (default): :class:`~arc_servo.control.arc.ARCController`, the paper's law.
  ``type: arc`` with ``controller.robust: none`` is the baseline "ARC without robust term".
* ``pid``: :class:`PIDController`, a linear PID in the manner of control_toolbox's ``Pid``:
  proportional on e = x1 − y_d, derivative on the measured velocity error x2 − ẏ_d (n ≥ 2),
  integral with a clamp (``i_clamp``) and anti-windup (conditional integration or
  back-calculation), output clamp ``u_max``. Pure linear feedback: no model, no
  feedforward; a constant offset only through the integrator (what the paper's ref. [8]
  calls a linear controller).
* ``inverse``: :class:`InverseController`, adaptive control with a smooth backlash inverse
  in the style of Zhou, Zhang & Wen (IEEE TAC 52(3), 2007): u = (v + β̂_r χ_r + β̂_l χ_l)/μ̂
  with χ_r = e^{κv̇}/(e^{κv̇} + e^{−κv̇}), χ_l = 1 − χ_r, v a sliding-mode/backstepping
  control on the ARC's s, and projected adaptation of â, μ̂ = (bm)^, β̂_r = (b·mB_r)^,
  β̂_l = (b·mB_l)^.

Every controller has the interface the callers (:func:`arc_servo.sim.simulate.run_loop`, the
arc_controller node) use, :class:`arc_servo.control.factory.Controller`:
``step(t, x, xd) -> ControlOutput``, ``reset()``, and the
attributes ``n``, ``theta`` (p + 2 values), ``config`` (the shared ``controller`` section:
period, λ, max_adapt_dt) and ``adapt_dt_clamped``. Diagnostics keep the meaning
u = u_a + u_s1 + u_s2; ``envelope`` is NaN (no Theorem-1 promise) and ``eps_eff`` inf: they
have no robust term designed to (17), so no finite ε is guaranteed, the value ARC without robust
term (``robust: none``) reports too (:class:`~arc_servo.control.robust.RobustTerm`).

The baselines run on :data:`~arc_servo.model.ops.SCALAR` only (the batch simulator stays ARC-only
and raises :class:`~arc_servo.errors.ModelError` for them).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

from ..errors import ModelError
from ..limits import value_error
from ..model.bounds import Interval, ParameterBounds
from ..model.ops import SCALAR, Ops
from ..model.plant import PlantSpec
from .arc import ControllerConfig, ControlOutput, adaptation_interval, lambda_coefficients, sliding_variable
from .projection import projected_step

__all__ = [
    'ANTIWINDUP_KINDS', 'InverseConfig', 'InverseController', 'PIDConfig', 'PIDController', 'inverse_boxes',
    'inverse_defaults',
]

ANTIWINDUP_KINDS = ('conditional', 'back_calculation', 'none')
NAN = math.nan


def _check(name: str, v: float) -> None:
    """Raise ModelError if v is not a number in the range :data:`arc_servo.limits.LIMITS` gives name."""
    err = value_error(name, v)
    if err is not None:
        raise ModelError(f'{name}: {err}')


# --------------------------------------------------------------------------------------
# PID


@dataclass(frozen=True)
class PIDConfig:
    """Gains of the PID baseline (scenario section ``pid``).

    Attributes:
        kp: Proportional gain on e = x1 − y_d (> 0).
        ki: Integral gain (≥ 0; 0: PD).
        kd: Derivative gain on x2 − ẏ_d (≥ 0).
        i_clamp: Bound of the integral term |u_i| (> 0), control_toolbox's i_min/i_max.
        u_max: Output clamp |u| ≤ u_max (> 0), control_toolbox's u_min/u_max.
        antiwindup: ``conditional`` (do not integrate while the output is saturated and
            the error drives it further), ``back_calculation`` (feed u_sat − u back into the
            integrator with time constant ``tracking_time``), ``none`` (i_clamp only).
        tracking_time: T_t of back-calculation (s); 0 picks control_toolbox's default
            sqrt(kd/ki) (kp/ki when kd = 0).
    """

    kp: float = 3700.0
    ki: float = 222000.0
    kd: float = 185.0
    i_clamp: float = 20.0
    u_max: float = 50.0
    antiwindup: str = 'conditional'
    tracking_time: float = 0.0

    def __post_init__(self) -> None:
        for key in ('kp', 'ki', 'kd', 'i_clamp', 'u_max', 'tracking_time'):
            _check(f'pid.{key}', getattr(self, key))
        if self.antiwindup not in ANTIWINDUP_KINDS:
            raise ModelError(f'pid.antiwindup must be one of {ANTIWINDUP_KINDS}, got {self.antiwindup!r}')

    @property
    def t_track(self) -> float:
        """Back-calculation time constant actually used."""
        if self.tracking_time > 0:
            return self.tracking_time
        if self.ki <= 0:
            return math.inf
        return math.sqrt(self.kd / self.ki) if self.kd > 0 else self.kp / self.ki

    def to_dict(self) -> dict[str, Any]:
        """Normalised ``pid`` section."""
        return {'kp': self.kp, 'ki': self.ki, 'kd': self.kd, 'i_clamp': self.i_clamp,
                'u_max': self.u_max, 'antiwindup': self.antiwindup, 'tracking_time': self.tracking_time}


class PIDController:
    """Linear PID with integral clamp, anti-windup and output clamp (see the module docstring).

    u = clip(u_p + u_d + u_i, ±u_max), u_p = −kp e, u_d = −kd ė, ė = x2 − ẏ_d (n ≥ 2; for
    n = 1 the backward difference of e), u_i the integral term. At each sample the
    integrator first advances over the actual interval Δt (capped at
    ``config.max_adapt_dt``, counted in ``adapt_dt_clamped``), forward Euler with the
    current error as control_toolbox does: u_i ← clip(u_i − Δt ki e + aw, ±i_clamp), where

    * ``conditional``: the increment is skipped when the previous output was clamped and
      −ki e pushes further in the same direction;
    * ``back_calculation``: aw = Δt (u_sat − u_unsat)_{k−1} / T_t.

    Diagnostics: u_a = u_i (the only "offset" the PID has), u_s1 = u_p + u_d, u_s2 = the
    clamp's correction u − (u_a + u_s1); s is the ARC's s = Λᵀ X_e (λ of the controller
    section) for comparable plots; ϑ and φ: NaN (no model).

    Args:
        spec: Plant structure (only the order is used).
        config: The shared ``controller`` section (period, λ, max_adapt_dt).
        pid: Gains.
        q: Number of ϑ entries to report (p + 2).
        ops: Must be SCALAR.
    """

    def __init__(self, spec: PlantSpec, config: ControllerConfig, pid: PIDConfig, q: int,
                 ops: Ops = SCALAR) -> None:
        if ops.name != 'scalar':
            raise ModelError('the pid baseline runs on the SCALAR back-end only')
        self.spec, self.config, self.pid, self.ops = spec, config, pid, ops
        self.n = spec.order
        self.q = q
        self.Lam = lambda_coefficients(self.n, config.lam)
        self._nan = (NAN,) * q
        self.reset()

    @property
    def theta(self) -> tuple[float, ...]:
        """No parameter estimates: p + 2 NaN."""
        return self._nan

    def reset(self) -> None:
        """Integrator to 0, no previous sample."""
        self.u_i = 0.0
        self._prev: tuple[float, float, float, float] | None = None   # t, e, u_unsat, u_sat
        self.adapt_dt_clamped = 0

    def step(self, t: float, x: Sequence[float], xd: Sequence[float], adapt: bool = True) -> ControlOutput:
        """Command for the state sample taken at t (as :meth:`~arc_servo.control.factory.Controller.step`).

        x: n values, xd: n + 1 values; adapt=False: stale inputs, the integrator holds.
        """
        p, n = self.pid, self.n
        e = x[0] - xd[0]
        if n >= 2:
            de = x[1] - xd[1]
        else:
            de = 0.0 if self._prev is None or t <= self._prev[0] else (e - self._prev[1]) / (t - self._prev[0])
        if self._prev is not None and adapt:
            t0, _, u_un0, u_sat0 = self._prev
            dt, capped = adaptation_interval(t, t0, self.config.max_adapt_dt)
            if capped:
                self.adapt_dt_clamped += 1
            if dt > 0:
                rate = -p.ki * e
                if p.antiwindup == 'conditional':
                    if (u_un0 > u_sat0 and rate > 0) or (u_un0 < u_sat0 and rate < 0):
                        rate = 0.0
                elif p.antiwindup == 'back_calculation' and math.isfinite(p.t_track):
                    rate = rate + (u_sat0 - u_un0) / p.t_track
                ui = self.u_i + dt * rate
                self.u_i = -p.i_clamp if ui < -p.i_clamp else (p.i_clamp if ui > p.i_clamp else ui)
        u_pd = -p.kp * e - p.kd * de
        u_un = u_pd + self.u_i
        u = -p.u_max if u_un < -p.u_max else (p.u_max if u_un > p.u_max else u_un)
        s, _ = sliding_variable(self.Lam, x, xd)
        self._prev = (t, e, u_un, u) if adapt else None
        return ControlOutput(u, s, self.u_i, u_pd, u - (self.u_i + u_pd), self._nan, NAN, math.inf,
                             self._nan)


# --------------------------------------------------------------------------------------
# adaptive smooth backlash inverse


@dataclass(frozen=True)
class InverseConfig:
    """Settings of the smooth-inverse baseline (scenario section ``inverse``).

    The estimates are of the products with the plant gain b (so the law stays linear in
    them): μ = b m, β_r = b m B_r, β_l = b m B_l, and a.

    Attributes:
        k: Feedback gain of v = −k s − … (s⁻¹, > 0).
        kappa: κ of the smooth switching χ_r = e^{κv̇}/(e^{κv̇} + e^{−κv̇}) (s, > 0).
        gamma: Adaptation rates of [a_1 … a_p, μ, β_r, β_l] (p + 3 entries > 0).
        a_hat0: â(0) (p entries), inside the a box.
        bm_hat0: μ̂(0), inside [(mb)_min, (mb)_max].
        bmBr_hat0: β̂_r(0), inside [b_min (mB_r)_min, b_max (mB_r)_max].
        bmBl_hat0: β̂_l(0), inside [b_max (mB_l)_min, b_min (mB_l)_max].
    """

    k: float
    kappa: float
    gamma: tuple[float, ...]
    a_hat0: tuple[float, ...]
    bm_hat0: float
    bmBr_hat0: float
    bmBl_hat0: float

    def __post_init__(self) -> None:
        _check('inverse.k', self.k)
        _check('inverse.kappa', self.kappa)
        for g in self.gamma:
            _check('inverse.gamma', g)

    def to_dict(self) -> dict[str, Any]:
        """Normalised ``inverse`` section."""
        return {'k': self.k, 'kappa': self.kappa, 'gamma': list(self.gamma), 'a_hat0': list(self.a_hat0),
                'bm_hat0': self.bm_hat0, 'bmBr_hat0': self.bmBr_hat0, 'bmBl_hat0': self.bmBl_hat0}


def inverse_boxes(bounds: ParameterBounds) -> tuple[Interval, ...]:
    """Boxes of [a_1 … a_p, μ = bm, β_r = b mB_r, β_l = b mB_l] (interval arithmetic)."""
    bb = bounds.backlash
    return (*bounds.a, bounds.mb, bounds.b * Interval(bb.mBr_min, bb.mBr_max),
            bounds.b * Interval(bb.mBl_min, bb.mBl_max))


def inverse_defaults(bounds: ParameterBounds) -> dict[str, Any]:
    """Default ``inverse`` section: the tuned gains, estimates at the ARC's ϑ̂(0) choices.

    â(0) and the backlash products at their box centres (b̂ = 1 would be the ARC's choice
    for b; the centre of b's box is used so the defaults follow any bounds), μ̂(0) = m̂ b̂
    with m̂, b̂ at their centres.
    """
    bb = bounds.backlash
    bc = 0.5 * (bounds.b.lo + bounds.b.hi)
    mc = 0.5 * (bb.m_min + bb.m_max)
    p = len(bounds.a)
    return {'k': 100.0, 'kappa': 1.0, 'gamma': [1.0] * p + [10.0, 1.0, 1.0],
            'a_hat0': [0.5 * (iv.lo + iv.hi) for iv in bounds.a],
            'bm_hat0': _clip(bc * mc, bounds.mb), 'bmBr_hat0': _clip(bc * 0.5 * (bb.mBr_min + bb.mBr_max),
                                                                      inverse_boxes(bounds)[p + 1]),
            'bmBl_hat0': _clip(bc * 0.5 * (bb.mBl_min + bb.mBl_max), inverse_boxes(bounds)[p + 2])}


def _clip(v: float, iv: Interval) -> float:
    return min(max(v, iv.lo), iv.hi)


class InverseController:
    """Adaptive control with a smooth backlash inverse (module docstring; docs/baselines.md).

    With w = m u − m B_r χ_r − m B_l χ_l + d (χ_r = 1 moving right, χ_l = 1 moving left, d
    the bounded inversion error inside the gap and from the smoothing), the s-dynamics
    (11) read ṡ = φ₀ + aᵀY + μ u − β_r χ_r − β_l χ_l + b d + Δ, φ₀ = Λ_vᵀX_e − x_d⁽ⁿ⁾. The law

        v   = −k s − φ₀ − âᵀY                       (desired b·w)
        u   = (v + β̂_r χ_r + β̂_l χ_l) / μ̂          (smooth inverse)
        χ_r = e^{κv̇}/(e^{κv̇} + e^{−κv̇}), χ_l = 1 − χ_r, v̇ by backward difference of v

    gives ṡ = −k s + ãᵀY + μ̃ u − β̃_r χ_r − β̃_l χ_l + b d + Δ, and with
    V = s²/2 + Σ θ̃_i²/(2γ_i) the adaptation â̇ = γ Y s, μ̂̇ = γ u s, β̂̇_r = −γ χ_r s,
    β̂̇_l = −γ χ_l s, projected into the boxes (:func:`inverse_boxes`; sampled as in the ARC:
    forward Euler over the actual interval, capped at ``config.max_adapt_dt``, then clip).

    Diagnostics: u_a = (−φ₀ − âᵀY + β̂_r χ_r + β̂_l χ_l)/μ̂, u_s1 = −k s/μ̂, u_s2 = 0;
    ``theta`` the estimates mapped to the ARC's ϑ = [1/(mb), a/(mb), d_c/(mb)] with
    d_c = −(β_r + β_l)/2 (the midpoint split), for comparable plots; ``estimates`` the raw
    [â, μ̂, β̂_r, β̂_l].

    Args:
        spec: Plant structure (order and Y_i, known to the controller).
        bounds: Parameter bounds (they fix the boxes).
        config: The shared ``controller`` section (period, λ, max_adapt_dt).
        inv: Settings.
        ops: Must be SCALAR.
    """

    def __init__(self, spec: PlantSpec, bounds: ParameterBounds, config: ControllerConfig,
                 inv: InverseConfig, ops: Ops = SCALAR) -> None:
        if ops.name != 'scalar':
            raise ModelError('the inverse baseline runs on the SCALAR back-end only')
        p = spec.p
        if bounds.p != p:
            raise ModelError(f'bounds give {bounds.p} regressor parameters, the plant has {p}')
        if len(inv.gamma) != p + 3 or len(inv.a_hat0) != p:
            raise ModelError(f'inverse.gamma needs p + 3 = {p + 3} entries and inverse.a_hat0 p = {p}')
        box = inverse_boxes(bounds)
        self.lo = tuple(iv.lo for iv in box)
        self.hi = tuple(iv.hi for iv in box)
        names = [f'inverse.a_hat0[{i}]' for i in range(p)] + ['inverse.bm_hat0', 'inverse.bmBr_hat0',
                                                               'inverse.bmBl_hat0']
        self.est0 = (*inv.a_hat0, inv.bm_hat0, inv.bmBr_hat0, inv.bmBl_hat0)
        for name, v, lo, hi in zip(names, self.est0, self.lo, self.hi, strict=True):
            if not lo <= v <= hi:
                raise ModelError(f'{name}={v} lies outside its box [{lo:.6g}, {hi:.6g}]')
        self.spec, self.bounds, self.config, self.inv, self.ops = spec, bounds, config, inv, ops
        self.n, self.p = spec.order, p
        self.regressors = spec.compile(ops).regressors
        self.Lam = lambda_coefficients(self.n, config.lam)
        self.reset()

    @property
    def theta(self) -> tuple[float, ...]:
        """The estimates as the ARC's ϑ (p + 2 values)."""
        est = self.estimates
        mu = est[self.p]
        return (1.0 / mu, *(a / mu for a in est[:self.p]), -0.5 * (est[self.p + 1] + est[self.p + 2]) / mu)

    def reset(self) -> None:
        """Estimates back to their initial values, no previous sample."""
        self.estimates: tuple[float, ...] = tuple(self.est0)
        self._prev: tuple[float, float, tuple[float, ...]] | None = None   # t, s, regressor of the rate
        self._v_prev: tuple[float, float] | None = None
        self.adapt_dt_clamped = 0

    def step(self, t: float, x: Sequence[float], xd: Sequence[float], adapt: bool = True) -> ControlOutput:
        """Command for the state sample taken at t (as :meth:`~arc_servo.control.factory.Controller.step`).

        x: n values, xd: n + 1 values; adapt=False: stale inputs, the estimates hold.
        """
        inv, p, n = self.inv, self.p, self.n
        if self._prev is not None:            # a fresh sample (stale ones are not kept)
            t0, s0, reg0 = self._prev
            dt, capped = adaptation_interval(t, t0, self.config.max_adapt_dt)
            if capped:
                self.adapt_dt_clamped += 1
            if dt > 0:
                # strict=False here and below: every step, sizes checked in __init__ (p + 3, p)
                rate = [g * r * s0 for g, r in zip(inv.gamma, reg0, strict=False)]
                self.estimates = projected_step(self.estimates, rate, dt, self.lo, self.hi)
        est = self.estimates
        a_hat, mu, br, bl = est[:p], est[p], est[p + 1], est[p + 2]
        s, phi0 = sliding_variable(self.Lam, x, xd)
        Y = self.regressors(*x[:n])
        model = -phi0
        for ai, yi in zip(a_hat, Y, strict=False):
            model = model - ai * yi
        v = -inv.k * s + model
        if self._v_prev is None or t <= self._v_prev[0]:
            dv = 0.0
        else:
            dv = (v - self._v_prev[1]) / (t - self._v_prev[0])
        self._v_prev = (t, v)
        z = inv.kappa * dv
        chi_r = 0.5 * (1.0 + math.tanh(z))           # e^{z}/(e^{z} + e^{−z}), overflow-free
        chi_l = 1.0 - chi_r
        u_a = (model + br * chi_r + bl * chi_l) / mu
        u_s1 = -inv.k * s / mu
        u = u_a + u_s1
        # regressor of the rate (ã: Y s; μ̃: u s; β̃_r: −χ_r s; β̃_l: −χ_l s)
        self._prev = (t, s, (*Y, u, -chi_r, -chi_l)) if adapt else None
        phi = (phi0, *Y, 1.0)
        return ControlOutput(u, s, u_a, u_s1, 0.0, self.theta, NAN, math.inf, phi)
