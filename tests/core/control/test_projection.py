"""Projection (9) with P1/P2, and the box Omega of theta derived in bounds.py."""

import itertools

import numpy as np
import pytest

from arc_servo.control.projection import proj, projected_step
from arc_servo.model.backlash import BacklashBounds
from arc_servo.model.bounds import Interval, ParameterBounds, midpoint_split, paper_theta_bounds, theta_true
from arc_servo.model.ops import ARRAY, SCALAR
from arc_servo.scenario import load_scenario


def _box(rng, q):
    lo = rng.uniform(-5, 5, q)
    hi = lo + rng.uniform(0.01, 5, q)
    return lo, hi


def _in_box_with_boundary(rng, lo, hi, p_edge=0.35):
    """A point of the box; each component sits exactly on lo or hi with prob. p_edge each."""
    x = rng.uniform(lo, hi)
    r = rng.random(lo.shape)
    x = np.where(r < p_edge, lo, x)
    x = np.where((r >= p_edge) & (r < 2 * p_edge), hi, x)
    return x


def _draw_case(rng):
    """A random box of 1-5 components, an estimate in it (edges included), Γ and τ."""
    q = int(rng.integers(1, 6))
    lo, hi = _box(rng, q)
    th = _in_box_with_boundary(rng, lo, hi)
    gamma = 10 ** rng.uniform(-2, 3, q)
    tau = rng.normal(0, 1, q) * 10 ** rng.uniform(-3, 3, q)
    return lo, hi, th, gamma, tau


# ---------------------------------------------------------------- sampled projection


def test_projected_step_P1_and_discrete_P2():
    rng = np.random.default_rng(1)
    clipped = 0
    for _ in range(3000):
        lo, hi, th, gamma, tau = _draw_case(rng)
        dt = 10 ** rng.uniform(-4, -1)
        rate = gamma * tau
        new = np.array(projected_step(tuple(th), tuple(rate), dt, tuple(lo), tuple(hi)))
        # P1
        assert np.all(lo <= new) and np.all(new <= hi)
        unconstrained = th + dt * rate
        clipped += int(np.any(new != unconstrained))
        # inside the box nothing is changed
        inside = (unconstrained >= lo) & (unconstrained <= hi)
        assert np.all(new[inside] == unconstrained[inside])
        # discrete P2 for random theta in Omega, vertices included
        for _ in range(4):
            theta = _in_box_with_boundary(rng, lo, hi, p_edge=0.5)
            val = np.sum((theta - new) * (new - th - dt * rate) / gamma)
            scale = np.sum(np.abs(theta - new) * np.abs(new - th - dt * rate) / gamma)
            assert val >= -1e-12 * (1 + scale)
    assert clipped > 500          # the constraint is active often


def test_projected_step_array_backend_matches_scalar():
    rng = np.random.default_rng(2)
    q, N = 4, 200
    lo, hi = _box(rng, q)
    th = np.stack([_in_box_with_boundary(rng, lo, hi) for _ in range(N)], axis=1)   # (q, N)
    rate = rng.normal(0, 100, (q, N))
    arr = projected_step(tuple(th), tuple(rate), 1e-2, tuple(lo), tuple(hi), ARRAY)
    for j in range(N):
        sc = projected_step(tuple(th[:, j]), tuple(rate[:, j]), 1e-2, tuple(lo), tuple(hi), SCALAR)
        assert tuple(a[j] for a in arr) == sc


# ---------------------------------------------------------------- continuous projection


def test_proj_P2_and_boundary_behaviour():
    rng = np.random.default_rng(3)
    n_edge_active = 0
    for _ in range(4000):
        lo, hi, th_hat, gamma, tau = _draw_case(rng)
        out = np.array(proj(tuple(th_hat), tuple(gamma * tau), tuple(lo), tuple(hi)))
        # never points out of the box on the boundary (continuous P1)
        assert np.all(out[th_hat >= hi] <= 0)
        assert np.all(out[th_hat <= lo] >= 0)
        # interior components are passed through unchanged
        interior = (th_hat > lo) & (th_hat < hi)
        assert np.all(out[interior] == (gamma * tau)[interior])
        n_edge_active += int(np.any(out != gamma * tau))
        for _ in range(4):
            theta = _in_box_with_boundary(rng, lo, hi, p_edge=0.5)
            val = np.sum((theta - th_hat) * (tau - out / gamma))
            scale = np.sum(np.abs(theta - th_hat) * (np.abs(tau) + np.abs(out / gamma)))
            assert val <= 1e-12 * (1 + scale)
    assert n_edge_active > 1000    # boundary cases with active projection occur often


def test_proj_exact_boundary_cases():
    lo, hi = (0.0, -1.0), (1.0, 1.0)
    assert proj((1.0, 0.0), (2.0, -3.0), lo, hi) == (0.0, -3.0)
    assert proj((0.0, -1.0), (-2.0, -3.0), lo, hi) == (0.0, 0.0)
    assert proj((0.0, 1.0), (2.0, -3.0), lo, hi) == (2.0, -3.0)   # pointing inward: kept


# ---------------------------------------------------------------- the box Omega


def _random_bounds(rng, p):
    a = []
    for _ in range(p):
        c = rng.uniform(-3, 3)
        w = rng.uniform(0.0, 3)
        a.append(Interval(c - w, c + w))       # signs: positive, negative and straddling 0
    b_lo = rng.uniform(0.1, 2)
    b = Interval(b_lo, b_lo + rng.uniform(0, 2))
    m_lo = rng.uniform(0.1, 2)
    r_lo = rng.uniform(0.01, 1)
    l_hi = -rng.uniform(0.01, 1)
    bb = BacklashBounds(m_lo, m_lo + rng.uniform(0, 2), r_lo, r_lo + rng.uniform(0, 1),
                        l_hi - rng.uniform(0, 1), l_hi)
    sp = midpoint_split(b, bb, 0.1)
    return ParameterBounds(tuple(a), b, bb, 0.1, sp.delta_d, sp.delta_Delta)


def _draw_truth(rng, bd):
    """Random true (a, b, m, d_c) from the boxes; ~1/3 of components at an end point."""
    def pick(lo, hi):
        r = rng.random()
        return lo if r < 0.15 else hi if r < 0.3 else rng.uniform(lo, hi)
    a = tuple(pick(iv.lo, iv.hi) for iv in bd.a)
    return (a, pick(bd.b.lo, bd.b.hi), pick(bd.backlash.m_min, bd.backlash.m_max),
            pick(-bd.delta_d, bd.delta_d))


# theta_true divides by m*b, theta_bounds multiplies by 1/(mb) interval ends: a few ulp.
REL = 1e-13


def _inside(v, iv):
    return iv.lo - REL * abs(iv.lo) <= v <= iv.hi + REL * abs(iv.hi)


@pytest.mark.parametrize('which', ['paper', 'random'])
def test_theta_box_contains_true_theta(which):
    rng = np.random.default_rng(4)
    paper = load_scenario('paper').bounds
    for i in range(3000):
        bd = paper if which == 'paper' else _random_bounds(rng, 1 + i % 3)
        box = bd.theta_bounds()
        assert len(box) == bd.p + 2
        a, b, m, d_c = _draw_truth(rng, bd)
        th = theta_true(a, b, m, d_c)
        for v, iv in zip(th, box, strict=True):
            assert _inside(v, iv), (v, iv)


def test_theta_box_is_tight():
    """Each end of each interval is reached by some vertex of the parameter box."""
    rng = np.random.default_rng(5)
    for _ in range(30):
        bd = _random_bounds(rng, 2)
        box = bd.theta_bounds()
        ends = [(iv.lo, iv.hi) for iv in bd.a]
        verts = [theta_true(a, b, m, d)
                 for *a, b, m, d in itertools.product(*ends, (bd.b.lo, bd.b.hi),
                                                     (bd.backlash.m_min, bd.backlash.m_max),
                                                     (-bd.delta_d, bd.delta_d))]
        verts = np.array(verts)
        for j, iv in enumerate(box):
            assert verts[:, j].min() == pytest.approx(iv.lo, rel=1e-12, abs=1e-15)
            assert verts[:, j].max() == pytest.approx(iv.hi, rel=1e-12, abs=1e-15)


def test_paper_formula_gives_inverted_interval_for_negative_a2():
    bd = load_scenario('paper').bounds
    t_min, t_max = paper_theta_bounds(bd)
    # a_2 in [-3, -1]: component 2 of theta (after 1/(mb) and a_1/(mb))
    assert bd.a[1].lo == -3.0 and bd.a[1].hi == -1.0
    assert t_min[2] > t_max[2]              # documents the error of Remark 1
    assert t_min[2] == pytest.approx(-3.0 / 2.7)     # a_2,min/(mb)_max
    assert t_max[2] == pytest.approx(-1.0 / 0.25)    # a_2,max/(mb)_min
    # the correct interval (interval arithmetic) is [-12, -0.37]
    box = bd.theta_bounds()
    assert box[2].lo == pytest.approx(-3.0 / 0.25)
    assert box[2].hi == pytest.approx(-1.0 / 2.7)
    # for components with non-negative bounds the paper's formula agrees
    for j in (0, 1):
        assert t_min[j] == pytest.approx(box[j].lo)
        assert t_max[j] == pytest.approx(box[j].hi)
    # for d_c/(mb) the paper's lower end -delta_d/(mb)_max is too high: d_c = -delta_d with
    # mb = (mb)_min is feasible and lies below it.
    worst = theta_true((1.0, -2.0), bd.b.lo, bd.backlash.m_min, -bd.delta_d)[3]
    assert worst < t_min[3]
    assert _inside(worst, box[3])


def test_mb_interval_and_delta_bar_max():
    bd = load_scenario('paper').bounds
    assert bd.mb.lo == pytest.approx(0.25) and bd.mb.hi == pytest.approx(2.7)
    assert bd.delta_bar_max == pytest.approx(bd.delta_Delta / 0.25)
