"""Monte Carlo over the uncertainty box: reproducibility, worst cases, CLI files, counts."""

from __future__ import annotations

import csv
import io
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml

from arc_servo.analysis.metrics import metrics_from_result
from arc_servo.analysis.montecarlo import METRIC_NAMES, MonteCarloResult, case_config, run_montecarlo, select_worst
from arc_servo.analysis.montecarlo_report import progress_bar
from arc_servo.cli import main
from arc_servo.errors import ModelError
from arc_servo.scenario import Scenario, load_scenario
from arc_servo.sim.simulate import BatchParams, draw_parameters, simulate

N = 8
DURATION = 2.0
TRANSIENT = 1.0     # the paper's 2 s window would be empty in a 2 s run


@pytest.fixture(scope='module')
def scenario() -> Scenario:
    return load_scenario('paper').with_overrides(run={'transient': TRANSIENT})


@pytest.fixture(scope='module')
def result(scenario: Scenario) -> MonteCarloResult:
    return run_montecarlo(scenario, N, seed=7, duration=DURATION, worst=3)


def test_same_seed_same_metrics_exactly(scenario: Scenario, result: MonteCarloResult) -> None:
    again = run_montecarlo(scenario, N, seed=7, duration=DURATION, worst=3)
    for name in ('a', 'b', 'm', 'B_r', 'B_l'):
        assert np.array_equal(getattr(again.params, name), getattr(result.params, name))
    for name in METRIC_NAMES:
        assert np.array_equal(again.metrics.column(name), result.metrics.column(name)), name
    assert np.array_equal(again.metrics.diverged, result.metrics.diverged)
    assert [w.index for w in again.worst] == [w.index for w in result.worst]
    assert [w.config for w in again.worst] == [w.config for w in result.worst]
    s1, s2 = again.summary(), result.summary()
    for key in ('quantiles', 'envelope_violated', 'diverged', 'worst'):
        assert s1[key] == s2[key]


def test_different_seed_different_draws(scenario: Scenario, result: MonteCarloResult) -> None:
    other = run_montecarlo(scenario, N, seed=8, duration=TRANSIENT + 0.1, worst=0)
    for name in ('b', 'm', 'B_r', 'B_l'):
        assert not np.array_equal(getattr(other.params, name), getattr(result.params, name)), name
    assert not np.array_equal(other.params.a, result.params.a)
    # and they are the draws of draw_parameters with that seed
    p8 = draw_parameters(scenario, N, np.random.default_rng(8))
    assert np.array_equal(p8.B_r, other.params.B_r) and np.array_equal(p8.a, other.params.a)


def test_metrics_shapes_and_summary_counts(result: MonteCarloResult) -> None:
    mt = result.metrics
    assert mt.size == N and result.n == N
    for name in METRIC_NAMES:
        assert mt.column(name).shape == (N,)
    s = result.summary()
    assert s['n'] == N and s['steps'] == int(round(DURATION / 1e-3))
    assert s['diverged'] == int(mt.diverged.sum()) == len(s['diverged_indices'])
    assert s['envelope_violated'] == int((mt.envelope_violation_frac > 0).sum()) == \
        len(s['envelope_violated_indices'])
    assert s['envelope_violated_window'] <= s['envelope_violated'] <= N
    q = s['quantiles']['e_max_abs']
    ok = mt.e_max_abs[~mt.diverged]
    assert q['min'] == ok.min() and q['max'] == ok.max()
    assert q['min'] <= q['p5'] <= q['median'] <= q['p95'] <= q['max']
    assert s['plant_steps_per_s'] == pytest.approx(N * s['steps'] / s['wall_time'])
    # worst cases: the largest max|e| first
    idx = [w.index for w in result.worst]
    assert idx == list(np.argsort(-mt.e_max_abs, kind='stable')[:3])
    assert len(result.rows()) == N


def test_worst_case_rerun_matches_batch_column(result: MonteCarloResult, tmp_path: Path) -> None:
    case = result.worst[0]
    path = tmp_path / f'{case.name}.yaml'
    path.write_text(yaml.safe_dump(case.config, sort_keys=False))
    sc = load_scenario(path)                         # the file, as `simulate --scenario` reads it
    assert sc.name == case.name and sc.run.duration == DURATION
    j = case.index
    assert sc.params.b == result.params.b[j] and sc.params.backlash.m == result.params.m[j]
    m = metrics_from_result(simulate(sc))
    assert abs(m['e_max_abs'] - result.metrics.e_max_abs[j]) <= 1e-9
    assert abs(m['e_rms'] - result.metrics.e_rms[j]) <= 1e-9
    assert abs(m['du_rms_window'] - result.metrics.du_rms_window[j]) <= 1e-9
    assert m['envelope_frac_inside'] == pytest.approx(1.0 - result.metrics.envelope_violation_frac[j], abs=1e-12)


def test_cli_writes_the_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / 'mc'
    argv = ['montecarlo', '--n', '6', '--seed', '3', '--duration', '1.5', '--worst', '2',
            '--set', 'run.transient=0.5', '--out', str(out)]
    assert main(argv) == 0
    cap = capsys.readouterr()
    assert '100% 1.5/1.5 s' in cap.err and '\r[' in cap.err          # the progress bar
    assert 'e_max_abs' in cap.out and 'plant-steps/s' in cap.out     # the summary table
    summary = json.loads((out / 'summary.json').read_text())
    assert summary['n'] == 6 and summary['seed'] == 3 and len(summary['worst']) == 2
    rows = list(csv.DictReader((out / 'per_plant.csv').open()))
    assert len(rows) == 6 and [int(r['index']) for r in rows] == list(range(6))
    assert {'a1', 'a2', 'b', 'm', 'B_r', 'B_l', *METRIC_NAMES, 'diverged'} <= set(rows[0])
    assert sum(int(r['diverged']) for r in rows) == summary['diverged']
    assert sum(float(r['envelope_violation_frac']) > 0 for r in rows) == summary['envelope_violated']
    assert (out / 'histograms.png').stat().st_size > 10_000
    files = sorted((out / 'worst').glob('*.yaml'))
    assert [f.stem for f in files] == sorted(w['name'] for w in summary['worst'])
    assert all(f.stem.startswith('paper_mc3_') for f in files)
    # a worst-case file runs with `simulate` and reproduces its row
    w = summary['worst'][0]
    sim_out = tmp_path / 'rerun'
    assert main(['simulate', '--scenario', str(out / 'worst' / f"{w['name']}.yaml"), '--no-figures',
                 '--out', str(sim_out)]) == 0
    m = json.loads((sim_out / 'metrics.json').read_text())
    assert abs(m['e_max_abs'] - float(rows[w['index']]['e_max_abs'])) <= 1e-9
    # a second run into the same DIR needs --force; then it replaces the worst files
    assert main(argv) == 2
    assert 'exists already' in capsys.readouterr().err
    assert main([*argv[:-2], '--worst', '1', '--force', '--quiet', '--out', str(out)]) == 0
    assert len(list((out / 'worst').glob('*.yaml'))) == 1


def test_cli_library_errors_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # window t >= 2 s empty in a 1 s run; n < 1; a bad override
    for extra in (['--duration', '1'], ['--n', '0', '--duration', '3'], ['--set', 'controller.k_s1=-1']):
        assert main(['montecarlo', '--quiet', '--out', str(tmp_path / 'x'), *extra]) == 2
        assert 'arc-servo: error:' in capsys.readouterr().err
    assert not (tmp_path / 'x').exists()


def test_divergence_counted_and_written_first(scenario: Scenario) -> None:
    """The literal (18) diverges at T = 1 ms for every plant: counted, quantiles None, files first."""
    sc = scenario.with_overrides(controller={'robust': 'remark1'}, run={'transient': 0.002},
                             safety={'u_limit': 1e15})
    res = run_montecarlo(sc, 4, seed=1, duration=0.01, worst=2)
    s = res.summary()
    assert s['diverged'] == 4 and s['quantiles']['e_max_abs']['median'] is None
    assert [w.diverged for w in res.worst] == [True, True]
    assert all(w.name.startswith('paper_mc1_') for w in res.worst)


def test_select_worst_orders_diverged_then_largest_error(result: MonteCarloResult) -> None:
    mt = result.metrics
    div = np.zeros(N, dtype=bool)
    div[[2, 5]] = True
    at = np.where(div, np.array([0, 0, 0.3, 0, 0, 0.1, 0, 0]), np.nan)
    sel = select_worst(replace(mt, diverged=div, diverged_at=at), 1)
    ok = [i for i in np.argsort(-mt.e_max_abs, kind='stable') if i not in (2, 5)]
    assert sel == [5, ok[0]]


def test_case_config_moves_a_rounded_crossing_into_the_box(scenario: Scenario) -> None:
    bb = scenario.bounds.backlash
    m = 1.3
    B_r = bb.mBr_max / m
    while m * B_r <= bb.mBr_max:        # one ulp too far: m·B_r tests outside Assumption 4
        B_r = float(np.nextafter(B_r, np.inf))
    params = BatchParams(np.array([[1.0], [-2.0]]), np.array([1.0]), np.array([m]), np.array([B_r]),
                         np.array([-0.6 / m]))
    cfg, moved = case_config(scenario, params, 0, 'edge', 1.0)
    assert moved
    assert m * cfg['plant']['backlash']['B_r'] <= bb.mBr_max
    assert abs(cfg['plant']['backlash']['B_r'] - B_r) <= 4 * np.spacing(B_r)
    load_scenario(cfg)


def test_invalid_arguments(scenario: Scenario) -> None:
    with pytest.raises(ModelError, match='number of plants'):
        run_montecarlo(scenario, 0, 1, duration=2.0)
    with pytest.raises(ModelError, match='worst'):
        run_montecarlo(scenario, 2, 1, duration=2.0, worst=-1)
    with pytest.raises(ModelError, match='window'):
        run_montecarlo(scenario, 2, 1, duration=TRANSIENT)


def test_progress_bar_text() -> None:
    buf = io.StringIO()
    bar = progress_bar(0.001, buf, width=10)
    bar(8000, 20000)
    assert buf.getvalue() == '\r[####......]  40% 8.0/20 s'
