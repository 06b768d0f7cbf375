"""Divergence handling, φ recording, and the vector helpers of the two back-ends."""

import math
import warnings

import numpy as np
import pytest

from arc_servo.model.ops import ARRAY, SCALAR
from arc_servo.scenario import load_scenario
from arc_servo.sim.simulate import DIVERGENCE_LIMIT, BatchParams, simulate, simulate_batch


def _remark1():
    return load_scenario('paper').with_overrides(controller={'robust': 'remark1'}, safety={'u_limit': 1e15})


def test_simulate_remark1_stops_at_divergence_and_truncates():
    sc = _remark1()
    with warnings.catch_warnings():
        warnings.simplefilter('error')          # no stray numpy/overflow warnings either
        r = simulate(sc, 0.2)
    t_div = r.extra['diverged_at']
    assert t_div is not None and 0.0 < t_div < 0.2
    # at T = 1 ms the second command is already |u| ~ 3e20: caught on u, before the plant
    assert r.extra['diverged_reason'].startswith('|u|')
    K = len(r.t)
    assert K < int(round(0.2 / sc.period))
    # truncated consistently; the first diverged sample is kept (it shows the blow-up)
    for name in ('x', 'u', 's', 'theta', 'phi', 'w', 'd_b', 'Delta', 'in_gap', 'xd', 'envelope'):
        assert len(getattr(r, name)) == K, name
    assert r.t[-1] == pytest.approx(t_div)
    assert np.all(np.isfinite(r.u[:-1])) and np.all(np.abs(r.u[:-1]) <= DIVERGENCE_LIMIT)
    assert (not np.isfinite(r.u[-1])) or abs(r.u[-1]) > DIVERGENCE_LIMIT or np.abs(r.x[-1]).max() > 1e3


def test_simulate_without_divergence_reports_none():
    r = simulate(load_scenario('paper'), 0.05)
    assert r.extra['diverged_at'] is None and r.extra['diverged_reason'] is None
    assert len(r.t) == 50


def test_batch_divergence_is_per_plant_and_nan_filled():
    sc = load_scenario('paper')
    p = sc.params
    bl = p.backlash
    N = 2
    params = BatchParams(np.array([[p.a[0]] * N, [p.a[1]] * N]), np.full(N, p.b), np.full(N, bl.m),
                         np.full(N, bl.B_r), np.full(N, bl.B_l))
    with warnings.catch_warnings():
        warnings.simplefilter('error')
        r = simulate_batch(_remark1(), params, duration=0.05)
        ok = simulate_batch(sc, params, duration=0.05)
    assert r.x.shape == (50, 2, N)
    d = r.extra['diverged_at']
    assert d.shape == (N,) and np.all(np.isfinite(d)) and np.all(d < 0.01)
    k = int(round(d[0] / sc.period))
    assert np.all(np.isnan(r.u[k + 1:])) and np.all(np.isnan(r.x[k + 1:]))
    assert np.all(np.isnan(ok.extra['diverged_at']))
    assert np.all(np.isfinite(ok.u))


def test_phi_recorded_and_consistent():
    sc = load_scenario('paper')
    r = simulate(sc, 0.2)
    q = sc.spec.p + 2
    assert r.phi.shape == (len(r.t), q)
    # u_a = -theta^T phi row by row, phi_{p+2} = 1, phi_2.. = Y(x)
    assert np.allclose(r.u_a, -np.einsum('kq,kq->k', r.theta, r.phi), rtol=1e-12, atol=1e-12)
    assert np.all(r.phi[:, -1] == 1.0)
    x1, x2 = r.x[:, 0], r.x[:, 1]
    assert np.allclose(r.phi[:, 1], (1 - np.exp(-x1)) / (1 + np.exp(-x1)), rtol=1e-14, atol=1e-15)
    assert np.allclose(r.phi[:, 2], x2 * np.sin(x1), rtol=1e-14, atol=1e-15)
    lam = sc.controller.lam
    assert np.allclose(r.phi[:, 0], lam * (x2 - r.xd[:, 1]) - r.xd[:, 2], rtol=1e-12, atol=1e-12)
    # batch: (K, p + 2, N) and per plant equal to the single run
    pp = sc.params
    bl = pp.backlash
    params = BatchParams(np.array([[pp.a[0]], [pp.a[1]]]), np.array([pp.b]), np.array([bl.m]),
                         np.array([bl.B_r]), np.array([bl.B_l]))
    b = simulate_batch(sc, params, duration=0.2)
    assert b.phi.shape == (len(r.t), q, 1)
    assert np.allclose(b.phi[:, :, 0], r.phi, rtol=0, atol=1e-10)


def test_vector_helpers_array_equals_scalar_exactly():
    rng = np.random.default_rng(5)
    q, N = 4, 300
    lo = rng.uniform(-3, 0, q)
    hi = lo + rng.uniform(0.1, 4, q)
    th = rng.uniform(lo[:, None], hi[:, None], (q, N))
    phi = rng.normal(0, 1, (q, N)) * 10 ** rng.uniform(-3, 4, (q, N))
    s = rng.normal(0, 1, N)
    gam = rng.uniform(1, 20, q)
    A = ARRAY
    res = {
        'neg_dot': A.neg_dot(th, phi),
        'sum_sq': A.sum_sq(phi),
        'slack': A.slack_abs_sum(0.7, th, A.cvec(lo), A.cvec(hi), phi),
        'vmul3': A.vmul3(A.cvec(gam), phi, s),
        'clip': A.vclip_axpy(th, 1e-2, phi, A.cvec(lo), A.cvec(hi)),
    }
    for j in range(N):
        tj, fj = tuple(th[:, j]), tuple(phi[:, j])
        assert res['neg_dot'][j] == SCALAR.neg_dot(tj, fj)
        assert res['sum_sq'][j] == SCALAR.sum_sq(fj)
        assert res['slack'][j] == SCALAR.slack_abs_sum(0.7, tj, tuple(lo), tuple(hi), fj)
        assert tuple(res['vmul3'][:, j]) == tuple(SCALAR.vmul3(tuple(gam), fj, float(s[j])))
        assert tuple(res['clip'][:, j]) == SCALAR.vclip_axpy(tj, 1e-2, fj, tuple(lo), tuple(hi))


def test_compiled_rk4_equals_stagewise_accel():
    """The fused RK4 (accel inlined, repeats computed once) is bit-identical to calling accel."""
    sc = load_scenario('paper')
    c = sc.spec.compile(SCALAR)
    rng = np.random.default_rng(9)
    for _ in range(200):
        t, h = float(rng.uniform(0, 20)), 2.5e-4
        x1, x2, w = (float(v) for v in rng.normal(0, 2, 3))
        a1, a2, b = 1.1, -2.2, 0.9
        F = c.accel
        hh = 0.5 * h
        k1 = (x2, F(t, x1, x2, w, a1, a2, b))
        y = (x1 + hh * k1[0], x2 + hh * k1[1])
        k2 = (y[1], F(t + hh, *y, w, a1, a2, b))
        y = (x1 + hh * k2[0], x2 + hh * k2[1])
        k3 = (y[1], F(t + hh, *y, w, a1, a2, b))
        y = (x1 + h * k3[0], x2 + h * k3[1])
        k4 = (y[1], F(t + h, *y, w, a1, a2, b))
        ref = tuple(xi + h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
                    for i, xi in enumerate((x1, x2)))
        assert c.rk4(t, h, x1, x2, w, a1, a2, b) == ref
    assert math.isfinite(ref[0])
