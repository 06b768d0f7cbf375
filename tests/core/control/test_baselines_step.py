"""The baselines' single steps against their equations (docs/baselines.md), and their checks.

tests/core/control/test_baselines.py runs them in closed loop; tests/core/sim/test_paper_pinned.py
pins those runs. Here each step's diagnostics, clamps, anti-windup edges and error messages
are checked directly, with the values written from the equations.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from arc_servo.control import baselines
from arc_servo.control.arc import ControllerConfig
from arc_servo.errors import ModelError
from arc_servo.model.ops import ARRAY
from arc_servo.model.plant import PlantSpec
from arc_servo.scenario import load_scenario

LAM = 20.0


def _config(order: int = 2, max_adapt_dt: float = 0.005) -> ControllerConfig:
    q = 3 if order == 1 else 4
    return ControllerConfig(period=1e-3, lam=LAM, k_s1=8.0, epsilon=0.01, gamma=(1.0,) * q,
                            theta0=(1.0,) + (0.0,) * (q - 1), max_adapt_dt=max_adapt_dt)


def _pid(order: int = 2, max_adapt_dt: float = 0.005, **kw: float | str) -> baselines.PIDController:
    spec = PlantSpec(order, ('x1',)) if order == 1 else load_scenario('paper').spec
    return baselines.PIDController(spec, _config(order, max_adapt_dt), baselines.PIDConfig(**kw),
                                   3 if order == 1 else 4)


# ------------------------------------------------------------------ PID


def test_pid_step_diagnostics():
    pid = _pid(kp=3.0, ki=0.0, kd=0.5, u_max=100.0)
    x, xd = (0.4, -0.1), (0.1, 0.3, 2.0)
    out = pid.step(0.0, x, xd)
    e, de = 0.3, -0.4
    assert out.u == pytest.approx(-3.0 * e - 0.5 * de)
    assert out.s == pytest.approx(LAM * e + de)                   # the ARC's s, for comparable plots
    assert (out.u_a, out.u_s1, out.u_s2) == (0.0, pytest.approx(out.u), pytest.approx(0.0))
    assert len(out.theta) == 4 and all(math.isnan(v) for v in out.theta)
    assert len(out.phi) == 4 and all(math.isnan(v) for v in out.phi)
    assert math.isnan(out.envelope) and out.eps_eff == math.inf
    assert pid.q == 4 and len(pid.theta) == 4


def test_pid_first_order_uses_backward_difference():
    pid = _pid(order=1, kp=2.0, ki=0.0, kd=0.1, u_max=100.0)
    assert pid.step(1.0, (0.5,), (0.0, 0.0)).u == pytest.approx(-1.0)              # de = 0 first
    assert pid.step(1.01, (0.3,), (0.0, 0.0)).u == pytest.approx(-0.6 - 0.1 * (-20.0))
    assert pid.step(1.01, (0.2,), (0.0, 0.0)).u == pytest.approx(-0.4)             # same t: de = 0
    assert pid.step(1.005, (0.2,), (0.0, 0.0)).u == pytest.approx(-0.4)            # earlier t: de = 0


def test_pid_integrator_interval_and_clamp_count():
    pid = _pid(kp=1.0, ki=10.0, kd=0.0, i_clamp=1e3, u_max=1e3, max_adapt_dt=0.005)
    x, xd = (0.2, 0.0), (0.0, 0.0, 0.0)
    pid.step(0.0, x, xd)
    pid.step(0.002, x, xd)
    assert pid.u_i == pytest.approx(-0.002 * 10.0 * 0.2) and pid.adapt_dt_clamped == 0
    pid.step(1.0, x, xd)                                          # a stall: capped at 5 ms
    pid.step(2.0, x, xd)
    assert pid.u_i == pytest.approx(-0.012 * 10.0 * 0.2) and pid.adapt_dt_clamped == 2
    pid.step(3.0, x, xd, adapt=False)                            # stale: the integrator holds
    before = pid.u_i
    pid.step(3.001, x, xd)
    assert pid.u_i == before
    pid.reset()
    assert pid.u_i == 0.0 and pid.adapt_dt_clamped == 0


def test_pid_clamps_both_signs():
    pid = _pid(kp=100.0, ki=1000.0, kd=0.0, i_clamp=5.0, u_max=2.0, antiwindup='none')
    for k in range(200):
        out = pid.step(k * 1e-3, (1.0, 0.0), (0.0, 0.0, 0.0))   # e = +1: u pushed down
        assert out.u == -2.0
        assert out.u_s2 == pytest.approx(-2.0 - (out.u_a + out.u_s1))
    assert pid.u_i == -5.0
    assert pid.step(0.3, (-1.0, 0.0), (0.0, 0.0, 0.0)).u == 2.0


@pytest.mark.parametrize('side', [1.0, -1.0])
def test_pid_conditional_antiwindup_edges(side):
    """Saturated at +u_max (side 1) or -u_max: a small increment (|ki e| dt with 0 < |ki e| < 1)
    further into saturation is skipped, one out of it is taken."""
    pid = _pid(kp=100.0, ki=0.5, kd=0.0, i_clamp=5.0, u_max=2.0, antiwindup='conditional')
    xd = (0.0, 0.0, 0.0)
    x_sat = (-side * 1.0, 0.0)                                    # u_unsat = 100 side > u_max
    pid.step(0.0, x_sat, xd)
    pid.step(1e-3, x_sat, xd)
    assert pid.u_i == 0.0                                         # rate = 0.5 side, pushing further
    pid.step(2e-3, (side * 1.0, 0.0), xd)                         # e reversed: rate = -0.5 side
    assert pid.u_i == pytest.approx(-1e-3 * 0.5 * side)


# ------------------------------------------------------------------ smooth inverse


def _paper_inverse(**over: object) -> tuple[baselines.InverseController, baselines.InverseConfig]:
    sc = load_scenario('paper')
    d = baselines.inverse_defaults(sc.bounds)
    d.update(over)
    inv = baselines.InverseConfig(d['k'], d['kappa'], tuple(d['gamma']), tuple(d['a_hat0']), d['bm_hat0'],
                        d['bmBr_hat0'], d['bmBl_hat0'])
    return baselines.InverseController(sc.spec, sc.bounds, sc.controller, inv), inv


def test_inverse_defaults_from_the_paper_bounds():
    """Box centres: a_hat0 = [1, -2]; b_c = 1, m_c = 1.15; mB_r, mB_l at their centres 0.65, -1."""
    d = baselines.inverse_defaults(load_scenario('paper').bounds)
    assert d == {'k': 100.0, 'kappa': 1.0, 'gamma': [1.0, 1.0, 10.0, 1.0, 1.0], 'a_hat0': [1.0, -2.0],
                 'bm_hat0': pytest.approx(1.15), 'bmBr_hat0': pytest.approx(0.65),
                 'bmBl_hat0': pytest.approx(-1.0)}
    box = baselines.inverse_boxes(load_scenario('paper').bounds)
    ends = [end for iv in box for end in (iv.lo, iv.hi)]
    assert ends == pytest.approx([0.5, 1.5, -3.0, -1.0, 0.25, 2.7, 0.05, 1.8, -2.25, -0.25])


def test_inverse_step_matches_its_equations():
    ctrl, inv = _paper_inverse()
    x, xd = (0.3, 0.5), (0.1, 0.2, -1.0)
    out = ctrl.step(0.0, x, xd)
    e, de = 0.2, 0.3
    s, phi0 = LAM * e + de, LAM * de - xd[2]
    Y = ((1 - math.exp(-0.3)) / (1 + math.exp(-0.3)), 0.5 * math.sin(0.3))
    model = -phi0 - inv.a_hat0[0] * Y[0] - inv.a_hat0[1] * Y[1]
    chi_r = chi_l = 0.5                                           # first sample: dv = 0
    mu = inv.bm_hat0
    assert out.s == pytest.approx(s)
    assert out.u_a == pytest.approx((model + inv.bmBr_hat0 * chi_r + inv.bmBl_hat0 * chi_l) / mu)
    assert out.u_s1 == pytest.approx(-inv.k * s / mu)
    assert out.u_s2 == 0.0 and out.u == pytest.approx(out.u_a + out.u_s1)
    assert out.phi == pytest.approx((phi0, *Y, 1.0))
    assert math.isnan(out.envelope) and out.eps_eff == math.inf
    th = (1 / mu, inv.a_hat0[0] / mu, inv.a_hat0[1] / mu, -0.5 * (inv.bmBr_hat0 + inv.bmBl_hat0) / mu)
    assert out.theta == pytest.approx(th)
    # a repeated time stamp: dv = 0 again (no division by a zero interval), no adaptation
    again = ctrl.step(0.0, x, xd)
    assert again.u == pytest.approx(out.u) and ctrl.estimates == pytest.approx(ctrl.est0)


def test_inverse_adaptation_signs_and_interval():
    """â̇ = γ Y s, μ̂̇ = γ u s, β̂̇_r = −γ χ_r s, β̂̇_l = −γ χ_l s over the actual interval."""
    ctrl, inv = _paper_inverse(gamma=[1.0, 2.0, 3.0, 4.0, 5.0], k=1.0)
    x, xd = (0.3, 0.5), (0.1, 0.2, -1.0)
    out = ctrl.step(0.0, x, xd)
    Y = out.phi[1:3]
    s, u, chi = out.s, out.u, 0.5
    est0 = np.array(ctrl.est0)
    ctrl.step(2e-3, x, xd)
    reg = np.array([Y[0], Y[1], u, -chi, -chi])
    assert np.array(ctrl.estimates) == pytest.approx(est0 + 2e-3 * np.array(inv.gamma) * reg * s, rel=1e-9)
    assert ctrl.adapt_dt_clamped == 0
    ctrl.step(1.0, x, xd)
    ctrl.step(2.0, x, xd)
    assert ctrl.adapt_dt_clamped == 2
    stale = ctrl.step(3.0, x, xd, adapt=False)
    held = ctrl.estimates
    ctrl.step(3.001, x, xd)
    assert ctrl.estimates == held and stale.s == pytest.approx(s)
    ctrl.reset()
    assert ctrl.estimates == ctrl.est0 and ctrl.adapt_dt_clamped == 0


@pytest.mark.parametrize('e1', [-0.01, 0.01])
def test_inverse_smooth_switch_uses_v_dot(e1):
    """χ_r = (1 + tanh(κ v̇))/2 with v̇ the backward difference of v = −k s − φ₀ − âᵀY."""
    ctrl, inv = _paper_inverse(kappa=0.02)
    a1, a2 = inv.a_hat0
    xd = (0.0, 0.0, 0.0)

    def v(x):
        y1 = (1 - math.exp(-x[0])) / (1 + math.exp(-x[0]))
        s, phi0 = LAM * x[0] + x[1], LAM * x[1]
        return -inv.k * s - phi0 - a1 * y1 - a2 * x[1] * math.sin(x[0])

    x0, x1 = (0.0, 0.0), (e1, 0.0)
    ctrl.step(0.0, x0, xd, adapt=False)          # stale: the next step does not adapt
    out = ctrl.step(1e-3, x1, xd)
    chi_r = 0.5 * (1 + math.tanh(inv.kappa * (v(x1) - v(x0)) / 1e-3))
    assert (chi_r > 0.5) == (e1 < 0)
    want = (v(x1) + inv.k * (LAM * e1) + inv.bmBr_hat0 * chi_r + inv.bmBl_hat0 * (1 - chi_r)) / inv.bm_hat0
    assert out.u_a == pytest.approx(want, rel=1e-12)


def test_inverse_estimates_on_the_box_ends_are_accepted():
    box = baselines.inverse_boxes(load_scenario('paper').bounds)
    for j, key in ((2, 'bm_hat0'), (3, 'bmBr_hat0'), (4, 'bmBl_hat0')):
        for end in (box[j].lo, box[j].hi):
            ctrl, _ = _paper_inverse(**{key: end})
            assert ctrl.est0[j] == end


@pytest.mark.parametrize(('over', 'field'), [
    ({'bm_hat0': 10.0}, r'^inverse\.bm_hat0=10'), ({'bmBr_hat0': 5.0}, r'^inverse\.bmBr_hat0=5'),
    ({'bmBl_hat0': 0.5}, r'^inverse\.bmBl_hat0=0.5'), ({'a_hat0': [9.0, -2.0]}, r'^inverse\.a_hat0\[0\]=9'),
    ({'gamma': [1.0] * 4}, 'p \\+ 3 = 5'), ({'a_hat0': [1.0]}, 'p \\+ 3 = 5'),
])
def test_inverse_controller_rejects(over, field):
    with pytest.raises(ModelError, match=field):
        _paper_inverse(**over)


def test_baselines_reject_array_backend_and_bad_bounds():
    sc = load_scenario('paper')
    with pytest.raises(ModelError, match='^the pid baseline runs on the SCALAR back-end only$'):
        baselines.PIDController(sc.spec, sc.controller, baselines.PIDConfig(), 4, ARRAY)
    d = baselines.inverse_defaults(sc.bounds)
    inv = baselines.InverseConfig(d['k'], d['kappa'], tuple(d['gamma']), tuple(d['a_hat0']), d['bm_hat0'],
                        d['bmBr_hat0'], d['bmBl_hat0'])
    with pytest.raises(ModelError, match='^the inverse baseline runs on the SCALAR back-end only$'):
        baselines.InverseController(sc.spec, sc.bounds, sc.controller, inv, ARRAY)
    with pytest.raises(ModelError, match='bounds give 2 regressor parameters, the plant has 1'):
        baselines.InverseController(PlantSpec(2, ('x1',)), sc.bounds, sc.controller, inv)


@pytest.mark.parametrize(('make', 'field'), [
    (lambda: baselines.PIDConfig(kp=-1.0), 'pid.kp'), (lambda: baselines.PIDConfig(ki=-1.0), 'pid.ki'),
    (lambda: baselines.PIDConfig(kd=-1.0), 'pid.kd'), (lambda: baselines.PIDConfig(i_clamp=0.0), 'pid.i_clamp'),
    (lambda: baselines.PIDConfig(u_max=0.0), 'pid.u_max'),
    (lambda: baselines.PIDConfig(tracking_time=-1.0), 'pid.tracking_time'),
    (lambda: baselines.PIDConfig(antiwindup='clamp'), 'pid.antiwindup must be one of'),
    (lambda: baselines.InverseConfig(-1.0, 1.0, (1.0,), (), 1.0, 0.5, -0.5), 'inverse.k'),
    (lambda: baselines.InverseConfig(1.0, 0.0, (1.0,), (), 1.0, 0.5, -0.5), 'inverse.kappa'),
    (lambda: baselines.InverseConfig(1.0, 1.0, (1.0, -1.0), (), 1.0, 0.5, -0.5), 'inverse.gamma'),
])
def test_baseline_configs_name_the_field(make, field):
    with pytest.raises(ModelError, match=field):
        make()


def test_pid_tracking_time_defaults():
    assert baselines.PIDConfig(kp=2.0, ki=8.0, kd=0.5).t_track == pytest.approx(0.25)      # sqrt(kd/ki)
    assert baselines.PIDConfig(kp=2.0, ki=8.0, kd=0.0).t_track == pytest.approx(0.25)      # kp/ki
    assert baselines.PIDConfig(ki=0.0).t_track == math.inf
    assert baselines.PIDConfig(tracking_time=0.3).t_track == 0.3
