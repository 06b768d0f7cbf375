"""Theorems 1 and 2 in closed loop, the split (7)-(8), and the paper scenario."""

import math

import numpy as np
import pytest

from arc_servo.control.arc import ARCController
from arc_servo.model.backlash import BacklashBounds
from arc_servo.model.bounds import Interval, midpoint_d_c, midpoint_split
from arc_servo.model.plant import PlantSpec
from arc_servo.scenario import load_scenario
from arc_servo.sim.simulate import simulate


@pytest.fixture(scope='module')
def paper():
    sc = load_scenario('paper')
    return sc, simulate(sc)


def _truth(sc):
    p = sc.params
    return p.b, p.backlash.m, p.backlash.B_r, p.backlash.B_l


# ------------------------------------------------------------------ split (7)-(8)


def test_midpoint_split_reproduces_paper_numbers():
    bd = load_scenario('paper').bounds
    sp = midpoint_split(bd.b, bd.backlash, bd.B0)
    assert sp.delta_d == pytest.approx(bd.delta_d, rel=1e-12)
    assert sp.delta_Delta == pytest.approx(bd.delta_Delta, rel=1e-12)
    assert sp.delta_d == pytest.approx(1.05) and sp.delta_Delta == pytest.approx(2.075)


def test_split_bounds_hold_for_random_truth():
    """|d_c| <= delta_d and |b (d_b - mid)| + |Delta| <= delta_Delta over the boxes."""
    rng = np.random.default_rng(21)
    bd = load_scenario('paper').bounds
    sp = midpoint_split(bd.b, bd.backlash, bd.B0)
    bb = bd.backlash
    for _ in range(5000):
        b = rng.uniform(bd.b.lo, bd.b.hi)
        m = rng.uniform(bb.m_min, bb.m_max)
        B_r = rng.uniform(bb.mBr_min, bb.mBr_max) / m
        B_l = rng.uniform(bb.mBl_min, bb.mBl_max) / m
        d_c = midpoint_d_c(b, m, B_r, B_l)
        assert abs(d_c) <= sp.delta_d * (1 + 1e-12)
        d_b = rng.uniform(-m * B_r, -m * B_l)           # any value Lemma 1 allows
        Delta = rng.uniform(-bd.B0, bd.B0)
        assert abs(b * d_b + Delta - d_c) <= sp.delta_Delta * (1 + 1e-12)


def test_split_holds_along_paper_run(paper):
    sc, r = paper
    b, m, B_r, B_l = _truth(sc)
    d_c = midpoint_d_c(b, m, B_r, B_l)
    assert abs(d_c) <= sc.bounds.delta_d
    delta_star = b * r.d_b + r.Delta - d_c
    assert np.all(np.abs(delta_star) <= sc.bounds.delta_Delta)
    # the truth's own (tighter) band: |b (d_b - mid)| <= b m (B_r - B_l)/2, |Delta| <= B0
    assert np.all(np.abs(r.Delta) <= sc.bounds.B0 + 1e-15)
    assert np.all(np.abs(b * r.d_b - d_c) <= b * m * (B_r - B_l) / 2 * (1 + 1e-12))
    # the run visits both lines, so d_b actually spans most of its band
    assert r.d_b.min() == pytest.approx(-m * B_r, abs=1e-9)
    assert r.d_b.max() == pytest.approx(-m * B_l, abs=1e-9)


# ------------------------------------------------------------------ Theorem 1


def _theorem1_scenario():
    """Paper plant and reference with tight bounds so that the literal (18) has k2 ~ 1e2.

    mb in [1.0925, 1.3125], |theta_tilde_max| ~ 0.6, ||phi|| ~ 15 along the run, eps = 0.05:
    k2 = (0.6*15 + 0.84)^2/(4*0.05) ~ 3e2..5e2.  With T = 2e-5 s, T (mb)_max (k_s1 + k2) ~ 1e-2,
    so the sampled loop is close to the continuous one the theorem is about.
    lambda = 5 and x0 = [0.1, 4.4] (4.4 = y_d'(0)) keep phi_1 = lambda e_2 - y_d'' moderate
    while s(0) = 0.5 is well above sqrt(eps/k_s1) = 0.079, so the decaying part of (19) is tested.
    """
    b_iv = Interval(0.95, 1.05)
    bb = BacklashBounds(m_min=1.15, m_max=1.25, mBr_min=0.55, mBr_max=0.65, mBl_min=-1.0, mBl_max=-0.9)
    B0 = 0.05
    sp = midpoint_split(b_iv, bb, B0)     # delta_d, delta_Delta that really bound the truth's split
    return load_scenario('paper').with_overrides(
        plant={'x0': [0.1, 4.4], 'substeps': 1},
        bounds={'a_min': [0.95, -2.05], 'a_max': [1.05, -1.95], 'b_min': b_iv.lo, 'b_max': b_iv.hi,
                'm_min': bb.m_min, 'm_max': bb.m_max, 'mBr_min': bb.mBr_min, 'mBr_max': bb.mBr_max,
                'mBl_min': bb.mBl_min, 'mBl_max': bb.mBl_max, 'B0': B0,
                'delta_d': sp.delta_d, 'delta_Delta': sp.delta_Delta},
        controller={'period': 2e-5, 'lambda': 5.0, 'epsilon': 0.05, 'robust': 'remark1',
                    'theta0': {'m_hat': 1.18, 'b_hat': 0.97, 'a_hat': [1.03, -1.97], 'd_c_hat': 0.0}},
        run={'duration': 1.0, 'transient': 0.5})


def test_theorem1_envelope_literal_remark1():
    sc = _theorem1_scenario()
    r = simulate(sc)
    b, m, B_r, B_l = _truth(sc)
    cfg = sc.controller
    k, eps = cfg.k_s1, cfg.epsilon
    # Preconditions of the theorem / of the test
    d_c = midpoint_d_c(b, m, B_r, B_l)
    assert abs(d_c) <= sc.bounds.delta_d
    assert np.all(np.abs(b * r.d_b + r.Delta - d_c) <= sc.bounds.delta_Delta)
    nz = r.s != 0
    k2 = -r.u_s2[nz] / r.s[nz]
    # (18) along the run: k2 = (||theta_max - theta_min|| ||phi|| + Delta_bar_max)^2 / (4 eps),
    # Delta_bar_max = delta_Delta / (mb)_min (Remark 1), written from the scenario's numbers
    bd = sc.bounds
    width = np.array([iv.hi - iv.lo for iv in bd.theta_bounds()])
    dbar_max = bd.delta_Delta / (bd.backlash.m_min * bd.b.lo)
    k2_18 = (np.linalg.norm(width) * np.linalg.norm(r.phi[nz], axis=1) + dbar_max) ** 2 / (4 * eps)
    assert k2 == pytest.approx(k2_18, rel=1e-9)
    assert 0 < k2.max() <= 2e3
    assert cfg.period * sc.bounds.mb.hi * (k + k2.max()) < 0.05
    assert np.all(np.isfinite(r.s))
    # (19) with the TRUE mb
    mb = m * b
    s0 = r.s[0]
    assert s0 ** 2 > 10 * eps / k
    decay = np.exp(-2 * mb * k * r.t)
    env = np.sqrt(decay * s0 ** 2 + eps / k * (1 - decay))
    assert np.all(np.abs(r.s) <= env * (1 + 1e-6) + 1e-9)
    # the controller's own envelope uses the worse end of [(mb)_min, (mb)_max]; it must not be
    # tighter than the true-mb envelope (E decreases with mb while s0^2 > eps/k)
    assert np.all(r.envelope >= env * (1 - 1e-12))
    assert np.all(np.abs(r.s) <= r.envelope * (1 + 1e-6) + 1e-9)
    # after the transient the steady-state precision sqrt(eps/k_s1) is reached
    late = r.t >= sc.run.transient
    assert np.abs(r.s[late]).max() <= math.sqrt(eps / k)


# ------------------------------------------------------------------ Theorem 2


def _theorem2_scenario():
    """Single-slope operation with Delta = 0.

    Plant: x'' = a1 x' + b w, a1 = -1 (viscous friction), b = 1; backlash m = 1.2, B_r = 0.5,
    B_l = -0.8; w(0) = m (u0 - B_r) = -0.6: it starts on the right (upward) line.
    Reference: y_d = 40 (1 - cos(0.05 t)) (sines: amplitude 40, omega 0.05, phase -pi/2, offset
    40). The required input w = (y_d'' - a1 y_d')/b = 0.1 cos(0.05 t) + 2 sin(0.05 t) has slope
    0.005 (cos - 0.05 sin) > 0 for 0.05 t < atan(20) = 1.52, i.e. up to t = 30 s: the command
    only has to increase over the 20 s run, so w stays on the right line and b d_b = -b m B_r is
    a constant the adaptation absorbs into d_c (delta_d = 1.8 >= b_max (mB_r)_max covers it).
    x0 = [-0.05, 0] gives s(0) = -0.25 < 0, so the first commands push u up (not into the gap).
    Gamma = 2000 makes the adaptation fast enough for s to decay markedly within 20 s.
    """
    return load_scenario({
        'name': 'theorem2',
        'plant': {'order': 2, 'regressors': ['x2'], 'disturbance': '0', 'a': [-1.0], 'b': 1.0,
                  'backlash': {'m': 1.2, 'B_r': 0.5, 'B_l': -0.8}, 'x0': [-0.05, 0.0],
                  'u0': 0.0, 'w0': -0.6, 'substeps': 2},
        'bounds': {'a_min': [-1.5], 'a_max': [-0.5], 'b_min': 0.5, 'b_max': 1.5,
                   'm_min': 0.5, 'm_max': 1.8, 'mBr_min': 0.1, 'mBr_max': 1.2,
                   'mBl_min': -1.5, 'mBl_max': -0.5, 'B0': 0.0, 'delta_d': 1.8, 'delta_Delta': 0.0},
        'controller': {'period': 0.001, 'lambda': 5.0, 'k_s1': 8.0, 'epsilon': 0.01,
                       'gamma': [2000.0] * 3,
                       'theta0': {'m_hat': 1.0, 'b_hat': 1.0, 'a_hat': [-1.0], 'd_c_hat': 0.0},
                       'robust': 'sampled'},
        'trajectory': {'type': 'sines', 'amplitudes': [40.0], 'frequencies': [0.05],
                       'phases': [-math.pi / 2], 'offset': 40.0},
        'run': {'duration': 20.0, 'transient': 0.5},
    })


def test_theorem2_single_slope_asymptotic_tracking():
    sc = _theorem2_scenario()
    r = simulate(sc)
    b, m, B_r, _ = _truth(sc)
    assert np.all(r.Delta == 0.0)
    after = r.t >= sc.run.transient
    # single-slope operation: the command keeps increasing, w stays on the right line
    assert np.all(np.diff(r.u[after]) > 0)
    assert np.all(np.abs(r.d_b[after] + m * B_r) <= 1e-12)
    assert not r.in_gap[after].any()
    # the constant b d_b is inside the adaptation's range of d_c
    assert abs(b * m * B_r) <= sc.bounds.delta_d
    # s -> 0: the last 2 s are far below the value at 1 s, and tiny in absolute terms
    s_1 = abs(r.s[np.searchsorted(r.t, 1.0)])
    tail = np.abs(r.s[r.t >= r.t[-1] - 2.0]).max()
    assert tail < 1e-2 * s_1
    assert tail < 1e-4
    assert tail < 1e-4 * abs(r.s[0])
    # and it keeps decreasing (not merely bounded): [14, 16] s vs [4, 6] s
    mid = np.abs(r.s[(r.t >= 4) & (r.t < 6)]).max()
    late = np.abs(r.s[(r.t >= 14) & (r.t < 16)]).max()
    assert late < 0.5 * mid
    # position tracking
    assert np.abs(r.error[r.t >= r.t[-1] - 2.0]).max() < 1e-4 / sc.controller.lam


# ------------------------------------------------------------------ paper scenario


def test_paper_tracking_within_promised_precision(paper):
    sc, r = paper
    cfg = sc.controller
    late = r.t >= sc.run.transient
    assert late.sum() > 0.8 * len(r.t)
    s_bound = math.sqrt(r.eps_eff[late].max() / cfg.k_s1)
    assert np.abs(r.s[late]).max() <= s_bound
    assert np.abs(r.error[late]).max() <= s_bound / cfg.lam
    # Theorem-1 envelope reported by the controller holds at every sample
    assert np.all(np.abs(r.s) <= r.envelope * (1 + 1e-6) + 1e-9)


def test_paper_robust_term_is_the_capped_sampled_bound(paper):
    """u_s2 and eps_eff along the paper run, from the formulas (docs/robust_term.md):
    h = sum_i max(th_hat_i - th_min_i, th_max_i - th_hat_i) |phi_i| + Delta_bar_max,
    k_cap = c 2 sin(pi/(4d + 2)) / (T (mb)_max), k2 = min(h^2/(4 eps), k_cap - k_s1),
    eps_eff = h^2 / (4 k2) where the cap binds. It binds at every sample here: the gain cap,
    not eps, sets the precision."""
    sc, r = paper
    cfg, bd = sc.controller, sc.bounds
    lo = np.array([iv.lo for iv in bd.theta_bounds()])
    hi = np.array([iv.hi for iv in bd.theta_bounds()])
    mb_min, mb_max = bd.backlash.m_min * bd.b.lo, bd.backlash.m_max * bd.b.hi
    h = np.sum(np.maximum(r.theta - lo, hi - r.theta) * np.abs(r.phi), axis=1) + bd.delta_Delta / mb_min
    k_cap = cfg.gain_margin * 2 * math.sin(math.pi / (4 * cfg.loop_delay + 2)) / (cfg.period * mb_max)
    assert k_cap == pytest.approx(0.5 / (1e-3 * 2.7))
    k2_cap = k_cap - cfg.k_s1
    assert np.all(h * h / (4 * cfg.epsilon) > k2_cap)          # the cap binds everywhere
    assert r.u_s2 == pytest.approx(-k2_cap * r.s, rel=1e-12, abs=1e-15)
    assert r.eps_eff == pytest.approx(h * h / (4 * k2_cap), rel=1e-9)
    assert r.eps_eff.min() > 20 * cfg.epsilon


def test_paper_estimates_never_reach_the_ends_of_omega(paper):
    """In the paper run the projection is never active (min theta_hat_1 ~ 0.75 against 0.37), so
    "estimates in Omega" says nothing about it here: tests/core/control/test_projection_active.py
    drives theta_hat onto the bounds and shows the check fails without the projection."""
    sc, r = paper
    box = sc.bounds.theta_bounds()
    for j, iv in enumerate(box):
        margin = 0.1 * (iv.hi - iv.lo)
        assert np.all(r.theta[:, j] > iv.lo + margin) and np.all(r.theta[:, j] < iv.hi - margin), j
    # the adaptation does move
    assert np.ptp(r.theta, axis=0).max() > 1e-3


def test_paper_literal_remark1_diverges_at_1ms():
    """(18) with the paper's bounds gives k2 ~ 1e5 >> 2/(T (mb)_max): the sampled loop blows up
    (an unlimited actuator; the default safety.u_limit turns it into bang-bang instead)."""
    sc = load_scenario('paper').with_overrides(controller={'robust': 'remark1'}, safety={'u_limit': 1e15})
    r = simulate(sc, 0.1)
    # simulate stops at the first diverged sample and says when: within two samples here
    assert r.extra['diverged_at'] is not None and r.extra['diverged_at'] <= 2 * sc.period
    assert np.abs(r.u).max() > 1e12 and np.abs(r.s).max() > 1e3


# ------------------------------------------------------------------ the law (10)-(14) itself


def test_controller_step_matches_equations_10_to_14(third_order_dict):
    """s = Lambda^T X_e, phi = [Lambda_v^T X_e - x_d^(n), Y, 1], u = -theta^T phi - k s + u_s2."""
    sc = load_scenario(third_order_dict)
    spec = PlantSpec(3, ('sin(x1)',))
    ctrl = ARCController(spec, sc.bounds, sc.controller)
    lam, k = sc.controller.lam, sc.controller.k_s1
    rng = np.random.default_rng(31)
    for _ in range(20):
        x = tuple(rng.normal(0, 1, 3))
        xd = tuple(rng.normal(0, 1, 4))
        e = np.subtract(x, xd[:3])
        s = lam ** 2 * e[0] + 2 * lam * e[1] + e[2]
        phi = np.array([lam ** 2 * e[1] + 2 * lam * e[2] - xd[3], math.sin(x[0]), 1.0])
        # u_a = -theta^T phi for unit vectors theta = e_j reveals phi_j
        for j in range(3):
            ctrl.reset(tuple(1.0 if i == j else 0.0 for i in range(3)))
            out = ctrl.step(0.0, x, xd)
            assert out.s == pytest.approx(s, rel=1e-12, abs=1e-12)
            assert out.u_a == pytest.approx(-phi[j], rel=1e-12, abs=1e-12)
        th0 = np.array(sc.controller.theta0)
        ctrl.reset()
        out = ctrl.step(0.0, x, xd)
        assert out.u_a == pytest.approx(-th0 @ phi, rel=1e-12, abs=1e-12)
        assert out.u_s1 == pytest.approx(-k * s, rel=1e-12)
        # sampled u_s2 from the numbers of the scenario: Omega by interval arithmetic, mb in
        # [0.9 * 0.8, 1.3 * 1.2], Delta_bar_max = delta_Delta/(mb)_min, k_cap = 0.5 * 1/(T (mb)_max)
        mb_lo, mb_hi = 0.9 * 0.8, 1.3 * 1.2
        lo = np.array([1 / mb_hi, -2.0 / mb_lo, -0.5 / mb_lo])
        hi = np.array([1 / mb_lo, 0.0, 0.5 / mb_lo])
        h = np.sum(np.maximum(th0 - lo, hi - th0) * np.abs(phi)) + 0.5 / mb_lo
        k2_cap = 0.5 * 1.0 / (1e-3 * mb_hi) - k
        k2 = min(h * h / (4 * sc.controller.epsilon), k2_cap)
        assert out.u_s2 == pytest.approx(-k2 * s, rel=1e-12, abs=1e-15)
        assert out.eps_eff == pytest.approx(max(sc.controller.epsilon, h * h / (4 * k2_cap)), rel=1e-12)
        assert out.u == pytest.approx(out.u_a + out.u_s1 + out.u_s2, rel=1e-12, abs=1e-12)
        assert out.envelope == pytest.approx(abs(s), rel=1e-12)    # E(0) = s(0)^2
        # adaptation (14) over the next interval: clip(theta + dt Gamma phi s, Omega)
        dt = 0.002
        out2 = ctrl.step(dt, x, xd)
        box = sc.bounds.theta_bounds()
        expect = [min(max(t + dt * g * f * s, iv.lo), iv.hi)
                  for t, g, f, iv in zip(th0, sc.controller.gamma, phi, box, strict=True)]
        assert out2.theta == pytest.approx(expect, rel=1e-12, abs=1e-15)
