"""Robust term u_s2: conditions (16)-(17), the sampled gain cap, and the delay stability limit."""

import math

import numpy as np
import pytest

from arc_servo.control.arc import ARCController
from arc_servo.errors import ModelError
from arc_servo.model.ops import ARRAY
from arc_servo.control.robust import RobustTerm, delay_gain_limit
from arc_servo.scenario import load_scenario


def _case(rng):
    q = int(rng.integers(2, 6))
    lo = rng.uniform(-5, 5, q)
    hi = lo + rng.uniform(0.01, 5, q)
    eps = 10 ** rng.uniform(-3, 0)
    k_s1 = rng.uniform(0.5, 20)
    dbm = rng.uniform(0, 3) if rng.random() < 0.8 else 0.0
    k_cap = k_s1 + 10 ** rng.uniform(-1, 7)
    return q, lo, hi, eps, k_s1, dbm, k_cap


def _point(rng, lo, hi, p_edge=0.3):
    x = rng.uniform(lo, hi)
    r = rng.random(lo.shape)
    return np.where(r < p_edge, lo, np.where(r < 2 * p_edge, hi, x))


def _phi(rng, q):
    phi = rng.normal(0, 1, q) * 10 ** rng.uniform(-2, 6, q)   # up to |phi| ~ 1e6
    phi[rng.random(q) < 0.1] = 0.0
    return phi


@pytest.mark.parametrize('kind', ['remark1', 'sampled'])
def test_conditions_16_17(kind):
    rng = np.random.default_rng(11 if kind == 'remark1' else 12)
    n_cap = n_free = 0
    for _ in range(2500):
        q, lo, hi, eps, k_s1, dbm, k_cap = _case(rng)
        rt = RobustTerm(kind, eps, tuple(lo), tuple(hi), dbm, k_s1,
                        k_cap if kind == 'sampled' else math.inf)
        th_hat = _point(rng, lo, hi)
        phi = _phi(rng, q)
        u1, eps1 = rt(1.0, tuple(phi), tuple(th_hat))
        k2 = -u1
        assert k2 >= 0
        # worst-case theta (vertex) and Delta_bar for either sign of s
        th_up = np.where(phi > 0, hi, lo)
        th_dn = np.where(phi > 0, lo, hi)
        h_up = float((th_up - th_hat) @ phi) + dbm
        h_dn = float((th_dn - th_hat) @ phi) - dbm
        s_list = list(rng.normal(0, 1, 3) * 10 ** rng.uniform(-6, 2, 3))
        if k2 > 0:
            s_list += [h_up / (2 * k2), h_dn / (2 * k2)]   # maximisers of s*h - k2*s^2
        for s in s_list:
            u_s2, eps_eff = rt(s, tuple(phi), tuple(th_hat))
            assert u_s2 == pytest.approx(-k2 * s, rel=1e-12, abs=0)
            assert eps_eff == eps1                      # depends on phi, theta_hat only
            assert s * u_s2 <= 0                        # (16)
            cands = [(th_up, dbm), (th_dn, -dbm), (_point(rng, lo, hi, 0.5), rng.uniform(-dbm, dbm))]
            for theta, dbar in cands:
                unc = float((theta - th_hat) @ phi) + dbar
                lhs = s * (u_s2 + unc)
                tol = 1e-9 * (abs(s * u_s2) + abs(s * unc)) + 1e-300
                assert lhs <= eps_eff + tol, (lhs, eps_eff)   # (17)
        if kind == 'remark1':
            assert eps1 == eps
            h = math.sqrt(np.sum((hi - lo) ** 2)) * np.linalg.norm(phi) + dbm
            assert k2 == pytest.approx(h * h / (4 * eps), rel=1e-12)
        else:
            h = dbm + float(np.sum(np.maximum(th_hat - lo, hi - th_hat) * np.abs(phi)))
            assert k_s1 + k2 <= k_cap * (1 + 1e-15)
            if h * h / (4 * eps) < (k_cap - k_s1) * (1 - 1e-12):
                n_free += 1
                assert eps1 == eps
                assert k2 == pytest.approx(h * h / (4 * eps), rel=1e-12)
            else:
                n_cap += 1
                assert k2 == pytest.approx(k_cap - k_s1, rel=1e-12)
                assert eps1 == pytest.approx(h * h / (4 * (k_cap - k_s1)), rel=1e-12)
                assert eps1 >= eps * (1 - 1e-12)
    if kind == 'sampled':
        assert n_cap > 200 and n_free > 200          # both regimes exercised


def test_sampled_gain_not_above_remark1():
    """Component-wise h <= ||theta_tilde_max|| ||phi|| + Delta_bar_max (docstring claim)."""
    rng = np.random.default_rng(13)
    for _ in range(1000):
        q, lo, hi, eps, k_s1, dbm, _ = _case(rng)
        args = (eps, tuple(lo), tuple(hi), dbm, k_s1)
        th_hat = tuple(_point(rng, lo, hi))
        phi = tuple(_phi(rng, q))
        k_r = -RobustTerm('remark1', *args)(1.0, phi, th_hat)[0]
        k_s = -RobustTerm('sampled', *args, math.inf)(1.0, phi, th_hat)[0]
        assert k_s <= k_r * (1 + 1e-12)


@pytest.mark.parametrize('kind', ['remark1', 'sampled', 'none'])
def test_array_backend_matches_scalar(kind):
    rng = np.random.default_rng(14)
    q, lo, hi, eps, k_s1, dbm, k_cap = _case(rng)
    rt = RobustTerm(kind, eps, tuple(lo), tuple(hi), dbm, k_s1,
                    k_cap if kind == 'sampled' else math.inf)
    N = 100
    s = rng.normal(0, 1, N)
    phi = rng.normal(0, 1, (q, N)) * 10 ** rng.uniform(-2, 3, (q, 1))
    th = np.stack([_point(rng, lo, hi) for _ in range(N)], axis=1)
    u_a, e_a = rt(s, tuple(phi), tuple(th), ARRAY)
    for j in range(N):
        u_j, e_j = rt(float(s[j]), tuple(phi[:, j]), tuple(th[:, j]))
        assert np.broadcast_to(u_a, (N,))[j] == pytest.approx(u_j, rel=1e-13, abs=1e-300)
        assert np.broadcast_to(e_a, (N,))[j] == pytest.approx(e_j, rel=1e-13)


def test_none_kind():
    rt = RobustTerm('none', 0.1, (0.0,), (1.0,), 0.5, 1.0)
    u, e = rt(3.0, (100.0,), (0.5,))
    assert u == 0.0 and e == math.inf


def test_robust_term_validation():
    with pytest.raises(ModelError):
        RobustTerm('bogus', 0.1, (0.0,), (1.0,), 0.0, 1.0)
    with pytest.raises(ModelError):
        RobustTerm('remark1', 0.0, (0.0,), (1.0,), 0.0, 1.0)
    with pytest.raises(ModelError):
        RobustTerm('sampled', 0.1, (0.0,), (1.0,), 0.0, 5.0, 5.0)   # cap must exceed k_s1


def test_controller_gain_cap_formula():
    sc = load_scenario('paper')
    ctrl = ARCController(sc.spec, sc.bounds, sc.controller)
    cfg = sc.controller
    expected = cfg.gain_margin * delay_gain_limit(cfg.loop_delay) / (cfg.period * sc.bounds.mb.hi)
    assert ctrl.k_cap == pytest.approx(expected)
    assert ctrl.k_cap == pytest.approx(0.5 * 1.0 / (1e-3 * 2.7))


# ---------------------------------------------------------------- delay stability limit


def test_delay_gain_limit_values():
    assert delay_gain_limit(0) == pytest.approx(2.0, abs=1e-15)
    assert delay_gain_limit(1) == pytest.approx(1.0, abs=1e-15)
    assert all(delay_gain_limit(d + 1) < delay_gain_limit(d) for d in range(10))
    with pytest.raises(ModelError):
        delay_gain_limit(-1)


def _spectral_radius(a, d):
    # s_{k+1} = s_k - a s_{k-d}  <=>  z^{d+1} - z^d + a = 0
    coeffs = np.zeros(d + 2)
    coeffs[0], coeffs[1] = 1.0, -1.0
    coeffs[-1] += a
    return np.abs(np.roots(coeffs)).max()


@pytest.mark.parametrize('d', range(5))
def test_delay_gain_limit_is_stability_boundary(d):
    a_star = delay_gain_limit(d)
    for a in np.linspace(0.02, 0.999, 25) * a_star:
        assert _spectral_radius(a, d) < 1.0
    assert _spectral_radius(1.001 * a_star, d) > 1.0
    assert _spectral_radius(1.05 * a_star, d) > 1.0
    assert _spectral_radius(a_star, d) == pytest.approx(1.0, abs=1e-9)


@pytest.mark.parametrize('d', range(4))
def test_delay_gain_limit_by_simulation(d):
    """Iterate the recursion itself just below / above the limit."""
    a_star = delay_gain_limit(d)

    def run(a, n=4000):
        hist = [1.0] * (d + 1)
        for _ in range(n):
            hist.append(hist[-1] - a * hist[-1 - d])
        return abs(hist[-1]) + abs(hist[-2])

    assert run(0.97 * a_star) < 1e-3
    assert run(1.03 * a_star) > 1e3
