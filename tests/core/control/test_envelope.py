"""The Theorem-1 envelope bounds |s| for every mb of the box, with a time-varying eps_eff."""

import math

import numpy as np
import pytest

from arc_servo.control.envelope import Theorem1Envelope, envelope_step
from arc_servo.errors import ModelError
from arc_servo.model.ops import ARRAY, SCALAR
from arc_servo.scenario import load_scenario
from arc_servo.sim.simulate import simulate

REL = 1e-12      # rounding slack of comparing recursions evaluated in different orders


def _two_ends(t, s, eps, k, lo, hi):
    """The envelope before this fix: E propagated at (mb)_min and (mb)_max separately, the larger
    reported. A bound over the box only for a constant eps; kept here as the reference it replaced."""
    E = (s[0] ** 2, s[0] ** 2)
    out = [math.sqrt(E[0])]
    for i in range(1, len(t)):
        dt = t[i] - t[i - 1]
        c = eps[i - 1] / k
        E = tuple(c + (e - c) * math.exp(-2.0 * mb * k * dt) for e, mb in zip(E, (lo, hi), strict=True))
        out.append(math.sqrt(max(E)))
    return np.array(out)


def _grid(t, s, eps, k, mbs):
    """Brute force: the comparison recursion of (21) for each constant mb of the grid, (K, len(mbs)) of E."""
    E = np.full(len(mbs), s[0] ** 2)
    out = np.empty((len(t), len(mbs)))
    out[0] = E
    for i in range(1, len(t)):
        c = eps[i - 1] / k
        E = c + (E - c) * np.exp(-2.0 * mbs * k * (t[i] - t[i - 1]))
        out[i] = E
    return out


def _run(env, t, s, eps):
    return np.array([env.update(ti, si, ei) for ti, si, ei in zip(t, s, eps, strict=True)])


@pytest.fixture(scope='module')
def paper_run():
    sc = load_scenario('paper')
    return sc, simulate(sc, 8.0)        # past t = 7.64 s, where the two ends fell shortest


def test_paper_run_envelope_bounds_every_mb_of_the_box(paper_run):
    """The recorded envelope >= brute force over 401 mb in [(mb)_min, (mb)_max] at every sample.

    The two-end envelope it replaced is exceeded by the same grid (in ~22 % of the samples,
    by up to 0.034 in |s|): the run's eps_eff varies, and then an mb inside the box can end
    above both ends."""
    sc, r = paper_run
    k, lo, hi = sc.controller.k_s1, sc.bounds.mb.lo, sc.bounds.mb.hi
    assert np.ptp(r.eps_eff) > 1.0                           # eps_eff does vary along the run
    brute = np.sqrt(_grid(r.t, r.s, r.eps_eff, k, np.linspace(lo, hi, 401)).max(axis=1))
    old = _two_ends(r.t, r.s, r.eps_eff, k, lo, hi)
    short = brute - old
    assert np.mean(short > REL * old) > 0.1 and short.max() > 0.03     # the old one was no bound
    assert np.all(brute <= r.envelope * (1 + REL))
    assert np.all(r.envelope >= old * (1 - REL))
    assert np.all(np.abs(r.s) <= r.envelope)


def test_square_wave_eps_bounded_for_every_mb():
    """Synthetic: eps_eff jumping between two levels (a cap that switches on and off), jittered
    sample times; brute force over a fine grid never exceeds the new envelope, the old one does."""
    rng = np.random.default_rng(7)
    K, k, lo, hi = 3000, 8.0, 0.25, 2.7
    t = np.cumsum(np.r_[0.0, rng.uniform(0.5e-3, 1.5e-3, K - 1)])
    eps = np.where((np.arange(K) // 150) % 2 == 0, 0.05, 5.0)
    s = np.r_[1.2, np.zeros(K - 1)]                  # only s(0) enters the envelope
    new = _run(Theorem1Envelope(k, lo, hi), t, s, eps)
    brute = np.sqrt(_grid(t, s, eps, k, np.linspace(lo, hi, 801)).max(axis=1))
    old = _two_ends(t, s, eps, k, lo, hi)
    assert np.any(brute > old * (1 + 1e-6))
    assert np.all(brute <= new * (1 + REL))
    assert np.all(new >= old * (1 - REL))


def test_constant_eps_equals_the_two_ends():
    """With a constant eps the solution is monotone in mb: the new envelope is the old one, bit for bit."""
    t = np.arange(2000) * 1e-3
    for s0, eps in ((1.4, 0.01), (0.001, 0.5)):          # decaying from above, rising from below
        s = np.r_[s0, np.zeros(len(t) - 1)]
        e = np.full(len(t), eps)
        assert np.array_equal(_run(Theorem1Envelope(8.0, 0.25, 2.7), t, s, e), _two_ends(t, s, e, 8.0, 0.25, 2.7))


def test_array_back_end_equals_scalar():
    """The batch simulator's ARRAY path evaluates the same step: equal to the last bit per plant."""
    rng = np.random.default_rng(3)
    K, N = 500, 6
    t = np.arange(K) * 1e-3
    s = rng.normal(0.0, 1.0, (K, N))
    eps = rng.uniform(0.01, 3.0, (K, N))
    arr = Theorem1Envelope(8.0, 0.25, 2.7, ARRAY)
    got = np.array([arr.update(t[i], s[i], eps[i]) for i in range(K)])
    for j in range(N):
        assert np.array_equal(got[:, j], _run(Theorem1Envelope(8.0, 0.25, 2.7, SCALAR), t, s[:, j], eps[:, j]))


def test_step_takes_the_worst_end():
    a_lo, a_hi = math.exp(-2 * 0.25 * 8 * 1e-3), math.exp(-2 * 2.7 * 8 * 1e-3)
    assert envelope_step(2.0, 1.0, a_lo, a_hi) == 1.0 + (2.0 - 1.0) * a_lo     # above c: slowest decay
    assert envelope_step(0.5, 1.0, a_lo, a_hi) == 1.0 + (0.5 - 1.0) * a_hi     # below c: fastest rise


def test_time_not_advancing_and_reset():
    env = Theorem1Envelope(8.0, 0.25, 2.7)
    assert env.update(0.0, -1.5, 2.0) == 1.5
    assert env.update(0.0, 0.0, 2.0) == 1.5            # no interval, no step
    assert env.update(-1.0, 0.0, 2.0) == 1.5
    env.reset()
    assert env.update(5.0, 0.3, 2.0) == pytest.approx(0.3)


def test_invalid_arguments():
    for args in ((0.0, 0.25, 2.7), (8.0, 0.0, 2.7), (8.0, 3.0, 2.7)):
        with pytest.raises(ModelError):
            Theorem1Envelope(*args)
