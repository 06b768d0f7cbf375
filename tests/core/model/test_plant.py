"""Plant class (1): user-defined plants, RK4 accuracy, advance() with long intervals."""

import math

import numpy as np
import pytest

from arc_servo.errors import ModelError
from arc_servo.model.backlash import BacklashParams
from arc_servo.model.ops import ARRAY
from arc_servo.model.plant import Plant, PlantParams, PlantSpec
from arc_servo.scenario import load_scenario
from arc_servo.sim.simulate import BatchParams, simulate, simulate_batch


def test_user_defined_third_order_plant_simulates(third_order_dict):
    sc = load_scenario(third_order_dict)
    assert sc.spec.order == 3 and sc.spec.p == 1
    r = simulate(sc)
    K = int(round(8.0 / 0.001))
    assert r.x.shape == (K, 3) and r.xd.shape == (K, 4) and r.theta.shape == (K, 3)
    for arr in (r.x, r.u, r.s, r.theta, r.envelope):
        assert np.all(np.isfinite(arr))
    # s = lambda^2 e + 2 lambda e' + e'' (Lambda of (10) for n = 3)
    e = r.x - r.xd[:, :3]
    assert np.allclose(r.s, 9.0 * e[:, 0] + 6.0 * e[:, 1] + e[:, 2], rtol=0, atol=1e-12)
    # closed loop behaves: Theorem-1 envelope of the controller holds, estimates in Omega
    assert np.all(np.abs(r.s) <= r.envelope * (1 + 1e-6) + 1e-9)
    for j, iv in enumerate(sc.bounds.theta_bounds()):
        assert np.all((iv.lo <= r.theta[:, j]) & (r.theta[:, j] <= iv.hi))
    late = r.t >= sc.run.transient
    assert np.abs(r.error[late]).max() < 0.05 * np.abs(r.xd[:, 0]).max()


def _oscillator(w0=0.4, disturbance='0', period=1e-3, substeps=1):
    spec = PlantSpec(2, ('x1',), disturbance)
    bl = BacklashParams(1.0, 0.5, -0.5)
    params = PlantParams((-1.0,), 2.0, bl, (0.3, -0.2), w0=w0, u0=0.0)
    return Plant.from_params(spec, params, period=period, substeps=substeps)


def _exact(t, x0=0.3, v0=-0.2, c=0.8, forced=False):
    """x'' = -x + c (+ cos 2t): x = c + A cos t + B sin t (- cos(2t)/3)."""
    p0, pd0 = (-1.0 / 3.0, 0.0) if forced else (0.0, 0.0)
    A = x0 - c - p0
    B = v0 - pd0
    x = c + A * math.cos(t) + B * math.sin(t)
    v = -A * math.sin(t) + B * math.cos(t)
    if forced:
        x += -math.cos(2 * t) / 3.0
        v += 2.0 * math.sin(2 * t) / 3.0
    return x, v


@pytest.mark.parametrize('forced', [False, True])
def test_rk4_accuracy_harmonic_oscillator(forced):
    T = 1e-3
    plant = _oscillator(disturbance='cos(2 * t)' if forced else '0', period=T, substeps=1)
    for _ in range(1000):
        plant.advance(T)
    assert plant.t == pytest.approx(1.0, abs=1e-12)
    x, v = _exact(1.0, c=2.0 * 0.4, forced=forced)
    assert abs(plant.x[0] - x) <= 1e-9
    assert abs(plant.x[1] - v) <= 1e-9


@pytest.mark.parametrize('forced', [False, True])
def test_rk4_fourth_order_convergence(forced):
    """Halving h divides the global error by ~16 (would be ~4 for a 2nd-order slip, e.g. wrong stage times)."""
    def err(h):
        plant = _oscillator(disturbance='cos(2 * t)' if forced else '0', period=h, substeps=1)
        for _ in range(int(round(2.0 / h))):
            plant.advance(h)
        x, _ = _exact(2.0, c=0.8, forced=forced)
        return abs(plant.x[0] - x)
    e1, e2 = err(0.1), err(0.05)
    assert e1 > 1e-9
    assert 12 < e1 / e2 < 20


def test_advance_long_interval_matches_repeated_periods():
    T = 1e-3
    a = _oscillator(disturbance='0.3 * sin(5 * t) + 0.1 * x2', period=T, substeps=3)
    b = _oscillator(disturbance='0.3 * sin(5 * t) + 0.1 * x2', period=T, substeps=3)
    for k in range(20):
        u = 0.5 * math.sin(0.7 * k)
        a.apply(u)
        b.apply(u)
        a.advance(7 * T)
        for _ in range(7):
            b.advance(T)
        assert a.w == b.w
        assert a.t == pytest.approx(b.t, abs=1e-12)
        for xa, xb in zip(a.x, b.x, strict=True):
            assert xa == pytest.approx(xb, abs=1e-12)
    # and the state actually moved
    assert abs(a.x[0] - 0.3) > 1e-2


def test_advance_uses_steps_no_longer_than_h_max():
    """A non-multiple interval is split into steps <= h_max: same result as a fine reference."""
    T = 1e-3
    p = _oscillator(period=T, substeps=1)
    p.advance(0.0375)                  # 37.5 periods: 38 steps of h <= T
    x, v = _exact(0.0375, c=0.8)
    assert abs(p.x[0] - x) < 1e-12 and abs(p.x[1] - v) < 1e-12
    with pytest.raises(ModelError):
        p.advance(0.0)


def test_plant_backlash_and_model_error():
    p = _oscillator(w0=0.0)
    assert p.apply(0.2) == 0.0                  # inside the gap [-0.5, 0.5]
    assert p.in_gap()
    assert p.d_b == pytest.approx(-0.2)
    assert p.apply(1.5) == pytest.approx(1.0)   # on the right line m (u - B_r)
    assert not p.in_gap()
    assert p.d_b == pytest.approx(-0.5)
    assert p.apply(1.2) == pytest.approx(1.0)   # reversing inside the gap: held
    assert p.apply(-1.0) == pytest.approx(-0.5)  # left line m (u - B_l)
    assert p.d_b == pytest.approx(0.5)


def test_plant_params_validation():
    bl = BacklashParams(1.0, 0.5, -0.5)
    with pytest.raises(ModelError):
        PlantParams((1.0,), 0.0, bl, (0.0, 0.0))
    with pytest.raises(ModelError):
        PlantParams((1.0,), 1.0, bl, (0.0, 0.0), w0=0.6, u0=0.0)
    with pytest.raises(ModelError):
        PlantParams((float('nan'),), 1.0, bl, (0.0, 0.0))
    spec = PlantSpec(2, ('x1',))
    with pytest.raises(ModelError):
        Plant.from_params(spec, PlantParams((1.0, 2.0), 1.0, bl, (0.0, 0.0)), period=1e-3, substeps=1)
    with pytest.raises(ModelError):
        Plant.from_params(spec, PlantParams((1.0,), 1.0, bl, (0.0, 0.0)), period=1e-3, substeps=0)
    with pytest.raises(ModelError):
        PlantSpec(0, ('x1',))


def test_array_plant_matches_scalar():
    """The batch (ARRAY) path gives the scalar result for each plant."""
    sc = load_scenario('paper')
    p = sc.params
    bl = p.backlash
    N = 3
    b = np.array([p.b, 0.8, 1.3])
    m = np.array([bl.m, 1.0, 1.5])
    B_r = np.array([bl.B_r, 0.3, 0.6])
    B_l = np.array([bl.B_l, -0.6, -0.9])
    a = np.array([[p.a[0], 0.7, 1.2], [p.a[1], -1.5, -2.5]])
    batch = simulate_batch(sc, BatchParams(a, b, m, B_r, B_l), duration=1.0)
    for j in range(N):
        sj = sc.with_overrides(plant={'a': list(a[:, j]), 'b': float(b[j]),
                                      'backlash': {'m': float(m[j]), 'B_r': float(B_r[j]),
                                                   'B_l': float(B_l[j])}})
        r = simulate(sj, duration=1.0)
        assert np.allclose(batch.s[:, j], r.s, rtol=0, atol=1e-10)
        assert np.allclose(batch.x[:, :, j], r.x, rtol=0, atol=1e-10)
        assert np.allclose(batch.d_b[:, j], r.d_b, rtol=0, atol=1e-10)


def test_compiled_plant_backends_agree():
    spec = PlantSpec(3, ('sin(x1)', 'x2 * x3', 'sat(x3)'), '0.1 * sin(t) * x1')
    sc_fn, ar_fn = spec.compile(), spec.compile(ARRAY)
    rng = np.random.default_rng(7)
    X = rng.normal(0, 2, (3, 50))
    ya = ar_fn.regressors(*X)
    for j in range(50):
        ys = sc_fn.regressors(*X[:, j])
        assert all(abs(ya[i][j] - ys[i]) <= 1e-15 * (1 + abs(ys[i])) for i in range(3))
    fa = ar_fn.accel(0.3, *X, 0.5, 1.0, -2.0, 0.5, 1.2)
    fs = [sc_fn.accel(0.3, *X[:, j], 0.5, 1.0, -2.0, 0.5, 1.2) for j in range(50)]
    assert np.allclose(fa, fs, rtol=1e-14, atol=1e-15)
    # accel = sum a_i Y_i + b w + Delta
    j = 0
    x1, x2, x3 = X[:, j]
    expect = (1.0 * math.sin(x1) - 2.0 * x2 * x3 + 0.5 * max(-1, min(1, x3)) + 1.2 * 0.5
              + 0.1 * math.sin(0.3) * x1)
    assert fs[0] == pytest.approx(expect, rel=1e-14)
