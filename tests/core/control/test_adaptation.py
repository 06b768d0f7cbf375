"""The adaptation law (14) step by step, and the ε the Theorem-1 envelope is built on.

(14) reads dϑ̂/dt = Proj(Γ φ s): with ϑ̃ = ϑ − ϑ̂ it cancels the term s ϑ̃ᵀφ in V̇ of
Theorem 2. Sampled: ϑ̂_k = clip(ϑ̂_{k−1} + Δt Γ φ_{k−1} s_{k−1}, Ω), Δt the actual interval
(at most ``max_adapt_dt``). s and φ are written here from (10) and (12) for the paper's
plant (n = 2, Y_1 = (1 − e^{−x1})/(1 + e^{−x1}), Y_2 = x2 sin x1), not taken from the code.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from arc_servo.control.arc import ARCController, ControllerConfig
from arc_servo.errors import ModelError
from arc_servo.scenario import load_scenario
from arc_servo.sim.simulate import simulate

GAMMA = (3.0, 5.0, 7.0, 11.0)          # distinct rates: a swapped or shared Γ_i shows
THETA0 = (1.2, 0.9, -1.8, 0.1)         # inside Ω, away from its ends


def _controller(**over: float) -> ARCController:
    sc = load_scenario('paper')
    c = sc.controller
    cfg = ControllerConfig(period=c.period, lam=c.lam, k_s1=c.k_s1, epsilon=c.epsilon, gamma=GAMMA,
                           theta0=THETA0, robust=c.robust, loop_delay=c.loop_delay,
                           gain_margin=c.gain_margin, max_adapt_dt=over.get('max_adapt_dt', c.max_adapt_dt))
    return ARCController(sc.spec, sc.bounds, cfg)


def _s_phi(lam: float, x: tuple[float, float], xd: tuple[float, float, float]) -> tuple[float, np.ndarray]:
    """(10) and (12) for n = 2: s = λ e + ė, φ = [λ ė − ÿ_d, Y_1, Y_2, 1]."""
    e, de = x[0] - xd[0], x[1] - xd[1]
    y1 = (1.0 - math.exp(-x[0])) / (1.0 + math.exp(-x[0]))
    return lam * e + de, np.array([lam * de - xd[2], y1, x[1] * math.sin(x[0]), 1.0])


def _cases(seed: int, count: int) -> list[tuple[tuple[float, float], tuple[float, float, float]]]:
    rng = np.random.default_rng(seed)
    return [(tuple(rng.normal(0, 0.5, 2)), tuple(rng.normal(0, 0.5, 3))) for _ in range(count)]


@pytest.mark.parametrize(('x', 'xd'), _cases(41, 12))
def test_one_step_moves_theta_by_plus_gamma_phi_s_dt(x, xd):
    ctrl = _controller()
    lam = ctrl.config.lam
    s, phi = _s_phi(lam, x, xd)
    out0 = ctrl.step(0.0, x, xd)
    assert out0.s == pytest.approx(s, rel=1e-12, abs=1e-14)
    assert tuple(out0.theta) == THETA0               # u uses ϑ̂ before its update
    dt = 7e-4                                          # not the period: the actual interval counts
    out1 = ctrl.step(dt, (0.0, 0.0), (0.0, 0.0, 0.0))
    delta = np.array(out1.theta) - np.array(THETA0)
    expect = dt * np.array(GAMMA) * phi * s
    assert np.all((np.array(ctrl.lo) < THETA0 + expect) & (THETA0 + expect < np.array(ctrl.hi)))   # unclipped
    assert delta == pytest.approx(expect, rel=1e-9, abs=1e-15)
    # the direction of (14): each component moves with sign(φ_i s)
    moving = np.abs(expect) > 1e-12
    assert np.all(np.sign(delta[moving]) == np.sign(phi[moving] * s))


def test_adaptation_direction_lowers_theorem2_lyapunov_term():
    """V_θ = ϑ̃ᵀΓ⁻¹ϑ̃ after one step δ = Δt Γ φ s changes by −2Δt s ϑ̃ᵀφ + Δt² s² φᵀΓφ: it falls
    when s ϑ̃ᵀφ > Δt s² φᵀΓφ / 2 and rises when s ϑ̃ᵀφ < 0. A reversed sign does the opposite."""
    theta = np.array((0.9, 0.8, -1.7, 0.15))          # a ϑ in Ω, the "truth" of this check
    gamma, dt = np.array(GAMMA), 1e-3
    seen = {1: 0, -1: 0}
    for x, xd in _cases(42, 40):
        ctrl = _controller()
        s, phi = _s_phi(ctrl.config.lam, x, xd)
        ctrl.step(0.0, x, xd)
        new = np.array(ctrl.step(dt, x, xd).theta)
        v0 = np.sum((theta - np.array(THETA0)) ** 2 / gamma)
        v1 = np.sum((theta - new) ** 2 / gamma)
        drive = s * float((theta - np.array(THETA0)) @ phi)
        if drive > dt * s * s * float(phi @ (gamma * phi)):
            seen[1] += 1
            assert v1 < v0
        elif drive < 0:
            seen[-1] += 1
            assert v1 > v0
    assert seen[1] > 5 and seen[-1] > 5


def test_interval_is_the_actual_one_capped_at_max_adapt_dt():
    x, xd = (0.3, -0.2), (0.1, 0.4, -0.5)
    for dt, used, clamped in ((2e-3, 2e-3, 0), (5e-3, 5e-3, 0), (0.02, 5e-3, 1), (1.0, 5e-3, 1)):
        ctrl = _controller(max_adapt_dt=5e-3)
        s, phi = _s_phi(ctrl.config.lam, x, xd)
        ctrl.step(0.0, x, xd)
        out = ctrl.step(dt, x, xd)
        expect = np.array(THETA0) + used * np.array(GAMMA) * phi * s
        assert np.array(out.theta) == pytest.approx(expect, rel=1e-9, abs=1e-15), dt
        assert ctrl.adapt_dt_clamped == clamped
    ctrl.step(2.0, x, xd)                              # a second stall: counted again
    assert ctrl.adapt_dt_clamped == 2
    ctrl.reset()
    assert ctrl.adapt_dt_clamped == 0 and tuple(ctrl.theta) == THETA0
    # a repeated (or earlier) time stamp integrates nothing
    ctrl = _controller()
    ctrl.step(1.0, x, xd)
    assert tuple(ctrl.step(1.0, x, xd).theta) == THETA0
    assert tuple(ctrl.step(0.5, x, xd).theta) == THETA0


def test_stale_sample_is_not_integrated():
    (xa, xda), (xb, xdb), (xc, xdc) = _cases(43, 3)
    ctrl = _controller()
    lam = ctrl.config.lam
    ctrl.step(0.0, xa, xda, adapt=False)
    assert tuple(ctrl.step(1e-3, xb, xdb).theta) == THETA0       # a's φ s is not integrated
    s_b, phi_b = _s_phi(lam, xb, xdb)
    out = ctrl.step(2e-3, xc, xdc)
    expect = np.array(THETA0) + 1e-3 * np.array(GAMMA) * phi_b * s_b
    assert np.array(out.theta) == pytest.approx(expect, rel=1e-9, abs=1e-15)
    # reset forgets both the estimates and the pending step
    ctrl.reset()
    assert tuple(ctrl.step(3e-3, xa, xda).theta) == THETA0


def test_set_estimates_projects_into_omega():
    ctrl = _controller()
    lo, hi = ctrl.lo, ctrl.hi
    held = ctrl.set_estimates((100.0, -100.0, 0.0, 0.5))
    assert held == (hi[0], lo[1], hi[2], 0.5)
    assert tuple(ctrl.step(0.0, (0.1, 0.0), (0.0, 0.0, 0.0)).theta) == held
    with pytest.raises(ModelError, match='finite'):
        ctrl.set_estimates((1.0, math.nan, 0.0, 0.0))
    with pytest.raises(ModelError, match='4 finite'):
        ctrl.set_estimates((1.0, 0.0, 0.0))


# ------------------------------------------------------------------ the ε of the envelope


def test_envelope_is_built_on_eps_eff_not_epsilon():
    """In the paper run the gain cap is active at every sample (ε_eff ≥ 0.25 ≫ ε = 0.01), so a
    Theorem-1 envelope with the guaranteed ε_eff cannot fall below √(min ε_eff / k_s1) = 0.18
    once s(0)² = 1.96 has decayed; one built on ε would approach √(ε/k_s1) = 0.035."""
    sc = load_scenario('paper')
    r = simulate(sc, duration=3.0)
    k = sc.controller.k_s1
    floor = math.sqrt(r.eps_eff.min() / k)
    assert floor > 3 * math.sqrt(sc.controller.epsilon / k)
    assert np.all(r.envelope >= floor * (1 - 1e-9))
    assert np.all(np.abs(r.s) <= r.envelope)
