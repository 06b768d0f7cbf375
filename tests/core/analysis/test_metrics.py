"""Tests of arc_servo.metrics: bag and offline run agree; hand-checked small cases."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from arc_servo.analysis.loopstats import loop_stats
from arc_servo.analysis.metrics import (
    METRIC_KEYS,
    RunSeries,
    compute_metrics,
    envelope_outside,
    metrics_from_bag,
    metrics_from_result,
    outcome_notes,
    paper_envelope,
)
from arc_servo.analysis.sidebyside import INSIDE, format_cell
from arc_servo.bag import TopicSeries, read_bag
from arc_servo.cli.common import summary_lines
from arc_servo.scenario import load_scenario
from arc_servo.sim.result_bag import write_result_bag
from arc_servo.sim.simulate import simulate


def _close(a: object, b: object) -> bool:
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_close(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and isinstance(b, float):
        return math.isclose(a, b, rel_tol=1e-12, abs_tol=1e-12)
    return a == b


@pytest.fixture(scope='module')
def run_and_bag(tmp_path_factory: pytest.TempPathFactory) -> tuple[object, Path]:
    sc = load_scenario('paper').with_overrides(run={'duration': 1.0, 'transient': 0.5})
    res = simulate(sc)
    path = write_result_bag(res, tmp_path_factory.mktemp('m') / 'bag')
    return res, path


def test_bag_equals_result(run_and_bag: tuple[object, Path]) -> None:
    res, path = run_and_bag
    m_res = metrics_from_result(res)  # type: ignore[arg-type]
    m_bag = metrics_from_bag(read_bag(path))
    assert set(m_res) == set(m_bag) == set(METRIC_KEYS)
    for key in m_res:
        assert _close(m_res[key], m_bag[key]), key
    assert m_res['samples_window'] == 500
    assert m_res['window']['t_start'] == 0.5
    assert m_res['theta_true'] == pytest.approx(list(res.extra['theta_true']))  # type: ignore[attr-defined]
    # the gap test agrees with the plant's own record
    assert m_res['gap_fraction'] == pytest.approx(float(np.mean(res.in_gap)))  # type: ignore[attr-defined]


def test_bag_without_truth(run_and_bag: tuple[object, Path]) -> None:
    _, path = run_and_bag
    bag = read_bag(path, topics=['/servo/desired', '/servo/state', '/servo/command',
                                 '/servo/controller/diagnostics'])
    m = metrics_from_bag(bag)
    assert m['gap_fraction'] is None and m['theta_true'] is None
    assert m['e_max_abs'] is not None
    # no truth: the plant side may be a drive, judged from the first state it reported
    assert m['divergence_start'] == {'t': 0.0, 'x': [0.1, 1.0]}
    assert metrics_from_bag(read_bag(path))['divergence_start'] is None


def test_the_measured_start_is_the_first_finite_state(tmp_path: Path) -> None:
    """A drive's first frame without a usable state (NaN) does not make NaN bounds, which nothing exceeds."""
    res = simulate(load_scenario('paper').with_overrides(run={'duration': 0.05, 'transient': 0.0}))
    second = [float(v) for v in res.x[1]]
    res.x[0, 1] = np.nan
    path = write_result_bag(res, tmp_path / 'bag')
    bag = read_bag(path, topics=['/servo/desired', '/servo/state', '/servo/command', '/servo/controller/diagnostics'])
    assert metrics_from_bag(bag)['divergence_start'] == {'t': 0.001, 'x': second}


def test_divergence_judged_from_the_measured_start() -> None:
    """A drive that starts at x1 = 30 (e(0) = 30 > 21 = e_max of plant.x0) has not diverged there."""
    K = 100
    x = np.column_stack([np.full(K, 30.0), np.zeros(K)])
    from_x0 = compute_metrics(_series(K, y=x[:, 0], x=x))
    assert from_x0['diverged_reason'] == '|e| = 30 > run.diverged_e_max = 21' and from_x0['diverged_at'] == 0.0
    measured = compute_metrics(_series(K, y=x[:, 0], x=x, start=(0.0, (30.0, 0.0))))
    assert not measured['diverged'] and measured['divergence_start'] == {'t': 0.0, 'x': [30.0, 0.0]}
    assert "  divergence bounds from the plant's first state x = [30, 0] at t = 0 s (no simulator truth: " \
           'not plant.x0)' in summary_lines(measured)
    assert not any('divergence bounds' in line for line in summary_lines(from_x0))


def _series(K: int = 100, **kw: object) -> RunSeries:
    cfg = load_scenario('paper').with_overrides(run={'duration': K * 1e-3, 'transient': 0.05}).to_dict()
    t = np.arange(K) * 1e-3
    args: dict[str, object] = dict(config=cfg, t=t, y=np.full(K, 0.1), yd=np.zeros(K), u=np.zeros(K),
                                   s=np.zeros(K), envelope=np.ones(K), theta=np.zeros((K, 4)))
    args.update(kw)
    return RunSeries(**args)  # type: ignore[arg-type]


def test_constant_error() -> None:
    m = compute_metrics(_series())
    assert m['e_max_abs'] == pytest.approx(0.1) and m['e_rms'] == pytest.approx(0.1)
    assert m['samples'] == 100 and m['samples_window'] == 50
    assert m['window']['t_start'] == pytest.approx(0.05) and m['window']['t_end'] == pytest.approx(0.099)
    assert m['du_rms_window'] == 0.0 and m['envelope_frac_inside'] == 1.0
    assert m['gap_fraction'] is None and m['wall_time'] is None and m['real_time_factor'] is None


def test_hand_cases() -> None:
    K = 100
    u = np.where(np.arange(K) % 2 == 0, 1.0, -1.0)           # |Δu| = 2 every sample
    u[0] = 50.0                                               # transient peak, outside the window
    s = np.where(np.arange(K) < 75, 0.5, 2.0)                # last quarter outside envelope 1
    env = np.ones(K)
    # truth: w inside the gap for the first 10 samples only (B_r = 0.5, B_l = -0.8, m = 1.2)
    ua = np.zeros(K)
    w = np.where(np.arange(K) < 10, 0.0, 1.2 * (0 - 0.5))
    m = compute_metrics(_series(u=u, s=s, envelope=env, u_applied=ua, w=w, wall_time=0.01))
    assert m['u_max_abs'] == 50.0 and m['u_max_abs_window'] == 1.0
    assert m['du_rms_window'] == pytest.approx(2.0)
    assert m['envelope_frac_inside'] == pytest.approx(0.75)
    assert m['envelope_frac_inside_window'] == pytest.approx(0.5)
    assert m['s_max_abs_window'] == 2.0
    assert m['gap_fraction'] == pytest.approx(0.1)
    assert m['real_time_factor'] == pytest.approx(0.1 / 0.01)
    nan = compute_metrics(_series(envelope=np.full(K, np.nan)))
    assert nan['envelope_frac_inside'] is None and nan['envelope_frac_inside_window'] is None


def test_one_sample_outside_in_thousands_is_not_printed_as_all_inside() -> None:
    """A fraction to three digits reads 1.000 (100 %) for 4867 of 4868: the count and a rounded-down share say it."""
    K = 4868
    s = np.zeros(K)
    s[3000] = 2.0                                             # one sample above envelope 1, in the window
    m = compute_metrics(_series(K, s=s))
    assert m['envelope_violated'] is True and envelope_outside(m) == 1
    assert outcome_notes(m) == ['ENVELOPE VIOLATED: |s| above its envelope in 1 of 4868 samples (0.0205 %)']
    (line,) = [x for x in summary_lines(m) if x.startswith('  |s| <= envelope:')]
    assert line.startswith('  |s| <= envelope: 0.999 (window 0.999);') and line.endswith('ENVELOPE VIOLATED')
    assert format_cell(m['envelope_frac_inside_window'], INSIDE) == '0.999'   # arc-servo compare's table
    clean = compute_metrics(_series(K))
    assert envelope_outside(clean) == 0 and outcome_notes(clean) == []
    assert any(x.startswith('  |s| <= envelope: 1.000 (window 1.000);') for x in summary_lines(clean))
    assert envelope_outside(compute_metrics(_series(K, envelope=np.full(K, np.nan)))) is None
    mostly = np.full(K, 2.0)
    mostly[:55] = 0.0                                         # 55/4868 * 4868 is 54.99999… in floating point
    assert envelope_outside(compute_metrics(_series(K, s=mostly))) == K - 55


def test_paper_envelope() -> None:
    t = np.array([0.0, 1.0, 100.0])
    env = paper_envelope(t, 2.0, 8.0, 0.01, (0.25, 2.7))
    assert env[0] == pytest.approx(2.0)
    # slowest decay (mb_min) dominates when s(0)^2 > eps/k
    assert env[1] == pytest.approx(math.sqrt(0.01 / 8 + (4 - 0.01 / 8) * math.exp(-2 * 0.25 * 8)))
    assert env[2] == pytest.approx(math.sqrt(0.01 / 8))


def test_loop_stats_counts_states_without_a_command(run_and_bag: tuple[object, Path]) -> None:
    """Offline, every state is answered; drop every third command and those states count."""
    _, path = run_and_bag
    bag = read_bag(path)
    assert loop_stats(bag, 1e-3)['skipped_states'] == 0
    cmd = bag['/servo/command']
    keep = np.arange(len(cmd)) % 3 != 0
    thinned = dataclasses.replace(bag, topics={**bag.topics, '/servo/command': TopicSeries(
        cmd.fields, cmd.log_time_ns[keep], cmd.data[keep])})
    assert loop_stats(thinned, 1e-3)['skipped_states'] == int(np.sum(~keep)) > 0


def test_loop_stats_judge_a_topic_that_fell_silent_over_the_whole_loop(run_and_bag: tuple[object, Path]) -> None:
    """Rates and gaps are over the states' span: commands that stop early show it."""
    _, path = run_and_bag
    bag = read_bag(path)
    state = bag['/servo/state'].log_time_ns * 1e-9
    span = state[-1] - state[0] + 1e-3
    full = loop_stats(bag, 1e-3)
    assert full['rates']['/servo/state'] == len(state) / span
    assert full['longest_gap']['/servo/command'] == float(np.max(np.diff(bag['/servo/command'].log_time_ns * 1e-9)))
    # the controller gone after its first 300 commands (a respawn that never came back)
    cmd = bag['/servo/command']
    keep = np.arange(len(cmd)) < 300
    cut = dataclasses.replace(bag, topics={**bag.topics, '/servo/command': TopicSeries(
        cmd.fields, cmd.log_time_ns[keep], cmd.data[keep])})
    loop = loop_stats(cut, 1e-3)
    assert loop['rates']['/servo/command'] == 300 / span
    assert loop['longest_gap']['/servo/command'] == state[-1] - cmd.log_time_ns[299] * 1e-9 > 0.6
    # the reference, published `preview` ahead (all of it 0.3 s early here), keeps its own span
    ref = bag['/servo/desired']
    early = dataclasses.replace(bag, topics={**bag.topics, '/servo/desired': TopicSeries(
        ref.fields, ref.log_time_ns - 300_000_000, ref.data)})
    assert loop_stats(early, 1e-3)['longest_gap']['/servo/desired'] == float(np.max(np.diff(ref.log_time_ns * 1e-9)))
