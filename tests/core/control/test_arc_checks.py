"""The ARC controller's argument checks and its edge cases (s = 0, robust ``none``), and proj's sizes."""

from __future__ import annotations

import math

import pytest

from arc_servo.control.arc import ARCController, ControllerConfig
from arc_servo.control.projection import proj, projected_step
from arc_servo.control.robust import RobustTerm, delay_gain_limit
from arc_servo.errors import ModelError
from arc_servo.model.plant import PlantSpec
from arc_servo.scenario import load_scenario


def _cfg(**over):
    c = load_scenario('paper').controller
    kw = dict(period=c.period, lam=c.lam, k_s1=c.k_s1, epsilon=c.epsilon, gamma=c.gamma, theta0=c.theta0)
    kw.update(over)
    return ControllerConfig(**kw)


def test_controller_keeps_its_inputs():
    sc = load_scenario('paper')
    ctrl = ARCController(sc.spec, sc.bounds, sc.controller)
    assert ctrl.spec is sc.spec and ctrl.bounds is sc.bounds and ctrl.config is sc.controller
    assert (ctrl.bounds.mb.lo, ctrl.bounds.mb.hi) == pytest.approx((0.25, 2.7))
    assert ctrl.n == 2 and ctrl.Lam == (20.0, 1.0)


@pytest.mark.parametrize(('spec', 'over', 'message'), [
    (PlantSpec(2, ('x1',)), {}, 'bounds give 2 regressor parameters, the plant has 1'),
    (None, {'gamma': (1.0,) * 3}, r'gamma and theta0 need p \+ 2 = 4 entries'),
    (None, {'theta0': (1.0, 1.0, -2.0)}, r'gamma and theta0 need p \+ 2 = 4 entries'),
    (None, {'theta0': (1.0, 1.0, -2.0, 5.0)}, r'theta0\[3\]=5.0 lies outside Omega \[-4.2, 4.2\]'),
])
def test_controller_rejects(spec, over, message):
    sc = load_scenario('paper')
    with pytest.raises(ModelError, match=message):
        ARCController(spec or sc.spec, sc.bounds, _cfg(**over))


def test_theta0_on_the_ends_of_omega_is_accepted():
    sc = load_scenario('paper')
    box = sc.bounds.theta_bounds()
    for end in ('lo', 'hi'):
        th0 = tuple(getattr(iv, end) for iv in box)
        assert ARCController(sc.spec, sc.bounds, _cfg(theta0=th0)).theta == th0


@pytest.mark.parametrize('robust', ['sampled', 'remark1', 'none'])
def test_step_on_the_reference_has_s_zero(robust):
    """x = x_d gives s = 0 exactly: no division by s anywhere, u = u_a."""
    sc = load_scenario('paper')
    ctrl = ARCController(sc.spec, sc.bounds, _cfg(robust=robust))
    out = ctrl.step(0.0, (0.3, 0.2), (0.3, 0.2, 0.0))
    assert out.s == 0.0 and out.u_s1 == 0.0 and out.u_s2 == 0.0
    assert out.phi[-1] == 1.0
    assert out.u == out.u_a
    if robust == 'none':
        assert math.isnan(out.envelope) and out.eps_eff == math.inf   # no Theorem-1 promise
    else:
        assert out.envelope == 0.0 and out.eps_eff > 0


def test_robust_none_reports_no_envelope_later_either():
    sc = load_scenario('paper')
    ctrl = ARCController(sc.spec, sc.bounds, _cfg(robust='none'))
    for k in range(3):
        out = ctrl.step(k * 1e-3, (0.1, 0.0), (0.0, 0.0, 0.0))
        assert math.isnan(out.envelope) and out.u_s2 == 0.0


def test_projection_sizes_must_match():
    with pytest.raises(ValueError):
        proj((0.0, 0.0), (1.0,), (0.0, 0.0), (1.0, 1.0))
    with pytest.raises(ValueError):
        proj((0.0,), (1.0,), (0.0, 0.0), (1.0, 1.0))
    assert projected_step((0.5,), (10.0,), 0.1, (0.0,), (1.0,)) == (1.0,)


@pytest.mark.parametrize(('make', 'message'), [
    (lambda: delay_gain_limit(-1), r'^loop delay must be >= 0 samples, got -1$'),
    (lambda: RobustTerm('bogus', 0.1, (0.0,), (1.0,), 0.0, 1.0),
     r"^robust term must be one of \('sampled', 'remark1', 'none'\), got 'bogus'$"),
    (lambda: RobustTerm('remark1', 0.0, (0.0,), (1.0,), 0.0, 1.0), r'^epsilon must be > 0, got 0.0$'),
    (lambda: RobustTerm('sampled', 0.1, (0.0,), (1.0,), 0.0, 5.0, 5.0),
     r'^gain cap 5 must exceed k_s1=5.0: lower k_s1 or the period, or raise gain_margin$'),
])
def test_robust_term_messages(make, message):
    with pytest.raises(ModelError, match=message):
        make()


def test_robust_term_box_sizes_must_match():
    with pytest.raises(ValueError):
        RobustTerm('remark1', 0.1, (0.0,), (1.0, 2.0), 0.0, 1.0)
    assert RobustTerm('remark1', 0.1, (0.0, 1.0), (3.0, 5.0), 0.0, 1.0).width_norm == 5.0
