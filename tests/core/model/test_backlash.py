"""Backlash (2)-(5): play operator, stateful Backlash, Lemma 1 bound, back-end equality."""

import numpy as np
import pytest

from arc_servo.errors import ModelError
from arc_servo.model.backlash import Backlash, BacklashBounds, BacklashParams, model_error, play
from arc_servo.model.ops import ARRAY, SCALAR

# Relative round-off allowance of one clip against lines computed from the same inputs.
TOL = 1e-12


def _random_params(rng, box=None):
    """Backlash parameters satisfying Assumption 3 (and Assumption 4 for ``box``)."""
    if box is None:
        m = rng.uniform(0.2, 3.0)
        mbr = rng.uniform(0.01, 2.0)
        mbl = rng.uniform(-2.0, -0.01)
    else:
        m = rng.uniform(box.m_min, box.m_max)
        mbr = rng.uniform(box.mBr_min, box.mBr_max)
        mbl = rng.uniform(box.mBl_min, box.mBl_max)
    return BacklashParams(m, mbr / m, mbl / m)


def _random_input(rng, n):
    """Mixture of random walk, large jumps and dwell: exercises both lines and the gap."""
    steps = rng.normal(0.0, 0.3, n)
    jumps = rng.random(n) < 0.05
    steps[jumps] = rng.normal(0.0, 3.0, jumps.sum())
    dwell = rng.random(n) < 0.1
    steps[dwell] = 0.0
    return np.cumsum(steps)


def _run(p, w0, u0, us):
    bl = Backlash(p, w0, u0)
    ws, dbs = [], []
    for u in us:
        ws.append(bl.step(float(u)))
        dbs.append(bl.d_b)
    return np.array(ws), np.array(dbs)


@pytest.mark.parametrize('seed', range(8))
def test_output_between_lines(seed):
    rng = np.random.default_rng(seed)
    p = _random_params(rng)
    u0 = rng.normal()
    w0 = rng.uniform(p.lower(u0), p.upper(u0))
    us = _random_input(rng, 2000)
    ws, _ = _run(p, w0, u0, us)
    lo = p.m * (us - p.B_r)
    hi = p.m * (us - p.B_l)
    scale = TOL * (1.0 + np.abs(lo) + np.abs(hi))
    assert np.all(lo - scale <= ws)
    assert np.all(ws <= hi + scale)
    # Both lines and the gap actually occur in these sequences.
    on_lo = np.abs(ws - lo) <= scale
    on_hi = np.abs(ws - hi) <= scale
    assert on_lo.any() and on_hi.any() and (~on_lo & ~on_hi).any()


@pytest.mark.parametrize('seed', range(6))
@pytest.mark.parametrize(('direction', 'seeds'), [(1.0, 100), (-1.0, 200)],
                         ids=['increasing_right_line', 'decreasing_left_line'])
def test_monotone_input_follows_its_line(direction, seeds, seed):
    """Non-decreasing u ends on the right line m(u − B_r), non-increasing u on the left one m(u − B_l)."""
    rng = np.random.default_rng(seeds + seed)
    p = _random_params(rng)
    u0 = rng.normal()
    w0 = rng.uniform(p.lower(u0), p.upper(u0))
    us = u0 + direction * np.cumsum(rng.uniform(0.0, 0.05, 600))   # monotone in that direction
    ws, dbs = _run(p, w0, u0, us)
    crossing = p.B_r if direction > 0 else p.B_l
    line = p.m * (us - crossing)
    on = np.abs(ws - line) <= TOL * (1 + np.abs(line))
    # Once crossed the gap (u moved by more than B_r - B_l) it must be on the line.
    crossed = direction * (us - u0) >= (p.B_r - p.B_l) + 1e-9
    assert crossed.any()
    assert np.all(on[crossed])
    # Once it touches the line it never leaves it.
    first = np.argmax(on)
    assert on[first]
    assert np.all(on[first:])
    assert np.allclose(dbs[first:], -p.m * crossing, rtol=0, atol=1e-12)
    # Before touching, w is held at w0 (gap traversal).
    assert np.all(ws[:first] == w0)


@pytest.mark.parametrize('seed', range(6))
def test_holds_inside_gap(seed):
    rng = np.random.default_rng(300 + seed)
    p = _random_params(rng)
    w0 = rng.normal()
    # lower(u) <= w0 <= upper(u)  <=>  w0/m + B_l <= u <= w0/m + B_r
    u_lo, u_hi = w0 / p.m + p.B_l, w0 / p.m + p.B_r
    u0 = 0.5 * (u_lo + u_hi)
    bl = Backlash(p, w0, u0)
    for u in rng.uniform(u_lo, u_hi, 500):
        assert bl.step(float(u)) == w0
        assert bl.d_b == pytest.approx(w0 - p.m * u, abs=1e-12)
    # Leaving the gap to the right moves w (the test above can fail).
    assert bl.step(u_hi + 0.1) > w0


@pytest.mark.parametrize('seed', range(6))
def test_lemma1_rho_bounds_model_error(seed):
    rng = np.random.default_rng(400 + seed)
    mbr_lo = rng.uniform(0.01, 1.0)
    mbl_hi = -rng.uniform(0.01, 1.0)
    box = BacklashBounds(m_min=rng.uniform(0.1, 1.0), m_max=rng.uniform(1.0, 3.0),
                         mBr_min=mbr_lo, mBr_max=mbr_lo + rng.uniform(0, 1.5),
                         mBl_min=mbl_hi - rng.uniform(0, 1.5), mBl_max=mbl_hi)
    assert box.rho == max(box.mBr_max, -box.mBl_min)
    worst = 0.0
    for _ in range(20):
        p = _random_params(rng, box)
        assert box.contains(p)
        u0 = rng.normal()
        w0 = rng.uniform(p.lower(u0), p.upper(u0))
        us = _random_input(rng, 300)
        _, dbs = _run(p, w0, u0, us)
        # d_b lies in [-mB_r, -mB_l] and hence |d_b| <= rho
        assert np.all(dbs >= -p.m * p.B_r - 1e-12 * (1 + np.abs(p.m * us)))
        assert np.all(dbs <= -p.m * p.B_l + 1e-12 * (1 + np.abs(p.m * us)))
        assert np.all(np.abs(dbs) <= box.rho + 1e-12 * (1 + np.abs(p.m * us)))
        worst = max(worst, np.abs(dbs).max() / box.rho)
    assert worst > 0.3   # the sequences reach a sizeable part of the bound


def test_contains_rejects_params_outside_box():
    box = BacklashBounds(1.0, 2.0, 0.1, 0.5, -1.0, -0.2)
    assert box.contains(BacklashParams(1.5, 0.2, -0.4))
    assert not box.contains(BacklashParams(2.5, 0.1, -0.1))     # m too large
    assert not box.contains(BacklashParams(1.0, 0.6, -0.4))     # mB_r too large
    assert not box.contains(BacklashParams(1.0, 0.3, -1.2))     # mB_l too small


@pytest.mark.parametrize('seed', range(3))
def test_array_backend_matches_scalar(seed):
    rng = np.random.default_rng(500 + seed)
    N, K = 25, 400
    ps = [_random_params(rng) for _ in range(N)]
    m = np.array([p.m for p in ps])
    B_r = np.array([p.B_r for p in ps])
    B_l = np.array([p.B_l for p in ps])
    u0 = rng.normal(size=N)
    w0 = rng.uniform(m * (u0 - B_r), m * (u0 - B_l))
    U = np.stack([_random_input(rng, K) for _ in range(N)], axis=1)   # (K, N)
    w_arr = w0.copy()
    W_arr = np.empty((K, N))
    for k in range(K):
        w_arr = play(w_arr, U[k], m, B_r, B_l, ARRAY)
        W_arr[k] = w_arr
    for j in range(N):
        w = float(w0[j])
        bl = Backlash(ps[j], w, float(u0[j]))
        for k in range(K):
            w = play(w, float(U[k, j]), ps[j].m, ps[j].B_r, ps[j].B_l, SCALAR)
            assert w == W_arr[k, j]
            assert bl.step(float(U[k, j])) == w
    d_arr = model_error(W_arr, U, m)
    d_sc = np.array([[model_error(W_arr[k, j], U[k, j], ps[j].m) for j in range(N)]
                     for k in range(K)])
    assert np.array_equal(d_arr, d_sc)


def test_params_accept_valid():
    p = BacklashParams(1.2, 0.5, -0.8)
    assert p.lower(1.0) == pytest.approx(0.6)
    assert p.upper(1.0) == pytest.approx(2.16)


@pytest.mark.parametrize('m, B_r, B_l', [
    (0.0, 0.5, -0.8),          # m = 0
    (-1.2, -0.5, 0.8),         # m < 0 (products still of the "right" sign)
    (1.2, 0.0, -0.8),          # m B_r = 0
    (1.2, -0.1, -0.8),         # m B_r < 0
    (1.2, 0.5, 0.0),           # m B_l = 0
    (1.2, 0.5, 0.3),           # m B_l > 0
    (float('nan'), 0.5, -0.8),
    (1.2, float('inf'), -0.8),
])
def test_params_reject_assumption3_violations(m, B_r, B_l):
    with pytest.raises(ModelError):
        BacklashParams(m, B_r, B_l)


def test_backlash_rejects_w0_outside_band():
    p = BacklashParams(1.2, 0.5, -0.8)
    u0 = 0.3
    lo, hi = p.lower(u0), p.upper(u0)
    Backlash(p, lo, u0)                    # both lines are allowed
    Backlash(p, hi, u0)
    Backlash(p, 0.5 * (lo + hi), u0)
    for w0 in (lo - 1e-9, hi + 1e-9, lo - 10, hi + 10):
        with pytest.raises(ModelError):
            Backlash(p, w0, u0)


@pytest.mark.parametrize('kw', [
    dict(m_min=0.0, m_max=1.0, mBr_min=0.1, mBr_max=0.2, mBl_min=-0.2, mBl_max=-0.1),
    dict(m_min=2.0, m_max=1.0, mBr_min=0.1, mBr_max=0.2, mBl_min=-0.2, mBl_max=-0.1),
    dict(m_min=1.0, m_max=2.0, mBr_min=0.0, mBr_max=0.2, mBl_min=-0.2, mBl_max=-0.1),
    dict(m_min=1.0, m_max=2.0, mBr_min=0.3, mBr_max=0.2, mBl_min=-0.2, mBl_max=-0.1),
    dict(m_min=1.0, m_max=2.0, mBr_min=0.1, mBr_max=0.2, mBl_min=-0.2, mBl_max=0.0),
    dict(m_min=1.0, m_max=2.0, mBr_min=0.1, mBr_max=0.2, mBl_min=-0.1, mBl_max=-0.2),
])
def test_bounds_reject_assumption4_violations(kw):
    with pytest.raises(ModelError):
        BacklashBounds(**kw)
