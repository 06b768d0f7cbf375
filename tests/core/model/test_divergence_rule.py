"""The divergence rule of the scenario (issue 14, item 3): bounds, defaults, pieces, batch."""

from __future__ import annotations

import numpy as np
import pytest

from arc_servo.errors import ScenarioError
from arc_servo.model.divergence import DivergenceRule
from arc_servo.model.trajectory import SmoothSquare, SumOfSines
from arc_servo.scenario import load_scenario
from arc_servo.sim.simulate import BatchParams, simulate, simulate_batch


def test_paper_defaults_are_derived_from_reference_x0_and_box() -> None:
    sc = load_scenario('paper')
    assert sc.to_dict()['run']['diverged_e_max'] is None          # null: derived
    r = sc.divergence
    # R = (2, 4.4) for the four sines of amplitude 0.5; e(0) = 0.1, ė(0) = 1 - 4.4; λ = 20
    # x_max = 10·(R_j + E_j): 10·(2 + 0.1) and 10·(4.4 + 20·0.1 + 3.4); 1/(2·0.25·8)
    assert (r.e_max, r.x_max, r.saturation_time, r.u_limit, r.period) == (21.0, (21.0, 98.0), 0.25, 1000.0, 0.001)


def test_a_measured_start_replaces_x0() -> None:
    """A hardware drive starts where it stands: e(0) is its first state against y_d at its t."""
    cfg = load_scenario('paper').to_dict()
    # y_d(0) = 0, ẏ_d(0) = 4.4: e(0) = 9.15, ė(0) = 2.85 - 4.4; 10·(2 + 9.15), 10·(4.4 + 20·9.15 + 1.55)
    r = DivergenceRule.from_config(cfg, (0.0, (9.15, 2.85)))
    assert (r.e_max, r.x_max[0], r.saturation_time) == (111.5, 111.5, 0.25)
    assert r.x_max[1] == pytest.approx(1889.5, rel=1e-15)
    assert DivergenceRule.from_config(cfg, (0.0, (0.1, 1.0))) == DivergenceRule.from_config(cfg)
    # on the reference at t = 0.3: no initial error, the bounds are the reference's alone
    sc = load_scenario('paper')
    on_ref = DivergenceRule.from_config(cfg, (0.3, tuple(sc.trajectory.derivatives(0.3, 1))))
    assert (on_ref.e_max, on_ref.x_max) == (20.0, (20.0, 44.0))
    with pytest.raises(ValueError):
        DivergenceRule.from_config(cfg, (0.0, (9.15,)))


def test_stated_bounds_win_and_are_checked() -> None:
    sc = load_scenario('paper').with_overrides(run={'diverged_e_max': 0.5, 'diverged_x_max': [3, 7],
                                                    'diverged_saturation_time': 0.01})
    r = sc.divergence
    assert (r.e_max, r.x_max, r.saturation_time) == (0.5, (3.0, 7.0), 0.01)
    assert sc.to_dict()['run']['diverged_x_max'] == [3.0, 7.0]
    with pytest.raises(ScenarioError, match=r'run.diverged_e_max: must be > 0, got -1'):
        load_scenario('paper').with_overrides(run={'diverged_e_max': -1})
    with pytest.raises(ScenarioError, match=r'run.diverged_x_max: expected 2 values, got 1'):
        load_scenario('paper').with_overrides(run={'diverged_x_max': [1.0]})


def test_reference_bounds() -> None:
    s = SumOfSines((0.5, -0.2), (1.0, 3.0), (0.0, 1.0), offset=0.1)
    assert s.bounds(2) == pytest.approx((0.8, 0.5 + 0.6, 0.5 + 1.8))
    sq = SmoothSquare(-0.5, 0.5, 4.0, 0.5)
    b = sq.bounds(2)
    # the quintic blend's peak slope 15/8 and acceleration 10/sqrt(3), times 1/ramp^k
    assert b[0] == 0.5 and b[1] == pytest.approx(1.875 / 0.5) and b[2] == pytest.approx(5.7735 / 0.25, rel=1e-4)


RULE = DivergenceRule(e_max=1.0, x_max=(2.0, 5.0), saturation_time=0.01, u_limit=10.0, period=0.001)


def test_each_cause_with_its_reason() -> None:
    t = np.arange(100) * 1e-3
    e, x, u = np.zeros(100), np.zeros((100, 2)), np.zeros(100)
    assert RULE.first_diverged(t, e, x, u) == (None, None)
    e[40] = 1.5
    assert RULE.first_diverged(t, e, x, u) == (40, '|e| = 1.5 > run.diverged_e_max = 1')
    x[30, 1] = -6.0
    assert RULE.first_diverged(t, e, x, u) == (30, '|x2| = 6 > run.diverged_x_max[1] = 5')
    u[5:16] = 11.0                 # 11 samples = 11 ms beyond the limit: more than 10 ms at sample 15
    assert RULE.first_diverged(t, e, x, u) == (
        15, 'u beyond safety.u_limit = 10 for more than run.diverged_saturation_time = 0.01 s')
    u[15] = 0.0                    # 10 ms only: not yet
    assert RULE.first_diverged(t, e, x, u)[0] == 30
    u[2] = np.nan
    assert RULE.first_diverged(t, e, x, u) == (2, '|u| = nan non-finite or > 1e+12')


def test_monitor_in_pieces_equals_whole_and_batch_equals_single() -> None:
    rng = np.random.default_rng(4)
    K, N = 3000, 6
    t = np.arange(K) * 1e-3
    u = np.where(rng.random((K, N)) < 0.97, 11.0, 0.0)        # long saturated stretches, some breaks
    e = rng.normal(0, 0.2, (K, N))
    x = rng.normal(0, 0.5, (K, 2, N))
    first, cause = RULE.first_index(t, e, x, u)
    for j in range(N):
        k, _ = RULE.first_diverged(t, e[:, j], x[:, :, j], u[:, j])
        assert first[j] == (K if k is None else k)
    for size in (1, 7, 500):
        mon = RULE.monitor((N,))
        for a in range(0, K, size):
            mon.update(t[a:a + size], e[a:a + size], x[a:a + size], u[a:a + size])
        assert np.array_equal(np.where(mon.first < 0, K, mon.first), first)
        assert np.array_equal(mon.cause[mon.diverged], cause[first < K])


def test_batch_uses_the_scenario_rule() -> None:
    """The batch of one plant: the paper's plant diverged by a tight e bound at the same sample as simulate."""
    sc = load_scenario('paper').with_overrides(run={'diverged_e_max': 0.01})
    single = simulate(sc, duration=0.3)
    p = sc.params
    bl = p.backlash
    one = BatchParams(np.array([[a] for a in p.a]), np.array([p.b]), np.array([bl.m]), np.array([bl.B_r]),
                      np.array([bl.B_l]))
    batch = simulate_batch(sc, one, duration=0.3)
    assert single.extra['diverged_at'] == 0.0              # |e(0)| = 0.1 > 0.01
    assert single.extra['diverged_reason'] == '|e| = 0.1 > run.diverged_e_max = 0.01'
    assert batch.extra['diverged_at'][0] == 0.0
    assert batch.extra['diverged_reason'].startswith('1 of 1 plants: |e| > 0.01, |x| > [21, 98]')
    assert len(single.t) == 300                            # recorded on past the bound
