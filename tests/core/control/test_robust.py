"""Robust term u_s2: conditions (16)-(17), the sampled gain cap, and the delay stability limit."""

import math

import numpy as np
import pytest

from arc_servo.control.arc import ARCController
from arc_servo.control.robust import RobustTerm, delay_gain_limit
from arc_servo.errors import ModelError
from arc_servo.model.ops import ARRAY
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


def _expected(kind, eps, lo, hi, dbm, k_s1, k_cap, th_hat, phi):
    """(k2, eps_eff) written from the formulas: (18) for remark1; for sampled the component-wise
    bound h = sum_i max(th_hat_i - lo_i, hi_i - th_hat_i) |phi_i| + dbm, k2 = min(h^2/(4 eps), k_cap - k_s1),
    and where the cap binds (17) holds with h^2/(4 k2) (the maximum of s h - k2 s^2 over s)."""
    if kind == 'remark1':
        h = math.sqrt(np.sum((hi - lo) ** 2)) * np.linalg.norm(phi) + dbm
        return h * h / (4 * eps), eps
    h = dbm + float(np.sum(np.maximum(th_hat - lo, hi - th_hat) * np.abs(phi)))
    if h * h / (4 * eps) <= k_cap - k_s1:
        return h * h / (4 * eps), eps
    return k_cap - k_s1, h * h / (4 * (k_cap - k_s1))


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
        k2, eps_want = _expected(kind, eps, lo, hi, dbm, k_s1, k_cap, th_hat, phi)
        if kind == 'sampled':
            assert k_s1 + k2 <= k_cap * (1 + 1e-15)
            if eps_want == eps:
                n_free += 1
            else:
                n_cap += 1
                assert eps_want > eps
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
            assert eps_eff == pytest.approx(eps_want, rel=1e-12)
            assert s * u_s2 <= 0                        # (16)
            cands = [(th_up, dbm), (th_dn, -dbm), (_point(rng, lo, hi, 0.5), rng.uniform(-dbm, dbm))]
            for theta, dbar in cands:
                unc = float((theta - th_hat) @ phi) + dbar
                lhs = s * (u_s2 + unc)
                tol = 1e-9 * (abs(s * u_s2) + abs(s * unc)) + 1e-300
                assert lhs <= eps_eff + tol, (lhs, eps_eff)   # (17)
    if kind == 'sampled':
        assert n_cap > 200 and n_free > 200          # both regimes exercised


@pytest.mark.parametrize('capped', [False, True])
def test_sampled_eps_eff_is_attained(capped):
    """eps_eff is the least eps of (17), not just an upper bound: with th_hat at the centre of
    Omega, theta at the vertex sign(phi) and Delta_bar = Delta_bar_max, s = h/(2 k2) gives
    s (u_s2 + theta_tilde^T phi + Delta_bar) = h^2/(4 k2) = eps_eff (and so > epsilon under the cap)."""
    rng = np.random.default_rng(15 + capped)
    for _ in range(300):
        q = int(rng.integers(1, 6))
        lo = rng.uniform(-5, 5, q)
        hi = lo + rng.uniform(0.01, 5, q)
        th_hat = 0.5 * (lo + hi)
        phi = rng.normal(0, 1, q) * 10 ** rng.uniform(-1, 2, q)
        eps, k_s1, dbm = 0.01, 2.0, rng.uniform(0, 2)
        h = float(np.sum(0.5 * (hi - lo) * np.abs(phi))) + dbm
        k2_free = h * h / (4 * eps)
        k_cap = k_s1 + (0.1 if capped else 10.0) * k2_free     # binds, or leaves room
        rt = RobustTerm('sampled', eps, tuple(lo), tuple(hi), dbm, k_s1, k_cap)
        k2 = min(k2_free, k_cap - k_s1)
        for sign in (1.0, -1.0):
            s = sign * h / (2 * k2)
            u_s2, eps_eff = rt(s, tuple(phi), tuple(th_hat))
            theta = np.where(phi * sign > 0, hi, lo)
            lhs = s * (u_s2 + float((theta - th_hat) @ phi) + sign * dbm)
            assert lhs == pytest.approx(eps_eff, rel=1e-9)
            assert eps_eff == pytest.approx(h * h / (4 * k2), rel=1e-12)
            assert (eps_eff > 5 * eps) if capped else (eps_eff == pytest.approx(eps, rel=1e-12))


def test_remark1_eps_is_attained_in_one_dimension():
    """(18) with q = 1 and th_hat on an end of Omega: ||theta_tilde_max|| |phi| is the true worst
    case, so the maximum over s of s (u_s2 + theta_tilde phi + Delta_bar) is eps itself."""
    eps, dbm = 0.05, 0.3
    rt = RobustTerm('remark1', eps, (-1.0,), (2.0,), dbm, 1.0)
    for phi in (0.7, -4.0, 25.0):
        h = 3.0 * abs(phi) + dbm
        k2 = h * h / (4 * eps)
        s = h / (2 * k2)
        theta = 2.0 if phi > 0 else -1.0                 # th_hat = -1 (phi > 0) or 2 (phi < 0)
        th_hat = -1.0 if phi > 0 else 2.0
        u_s2, eps_eff = rt(s, (phi,), (th_hat,))
        assert u_s2 == pytest.approx(-k2 * s, rel=1e-12)
        assert s * (u_s2 + (theta - th_hat) * phi + dbm) == pytest.approx(eps, rel=1e-12)
        assert eps_eff == pytest.approx(eps, rel=1e-12)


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
