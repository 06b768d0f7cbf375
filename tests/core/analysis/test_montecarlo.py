"""Monte Carlo over the uncertainty box: reproducibility, worst cases, CLI files, counts."""

from __future__ import annotations

import csv
import io
import json
import re
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from arc_servo.analysis.metrics import metrics_from_result
from arc_servo.analysis.montecarlo import (
    METRIC_NAMES,
    MonteCarloResult,
    case_config,
    plant_metrics,
    run_montecarlo,
    select_worst,
)
from arc_servo.analysis.montecarlo_report import StudyProgress
from arc_servo.cli import main
from arc_servo.errors import ModelError
from arc_servo.scenario import Scenario, load_scenario
from arc_servo.sim.simulate import (
    BatchParams,
    draw_parameters,
    draw_plants,
    plant_stream,
    simulate,
    simulate_batch,
    stream_batch,
)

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
    # and plant i is draw_parameters on its own stream of that seed
    p3 = draw_parameters(scenario, 1, plant_stream(8, 3))
    assert other.params.B_r[3] == p3.B_r[0] and np.array_equal(other.params.a[:, 3], p3.a[:, 0])


def test_plant_i_is_the_same_for_any_n(scenario: Scenario) -> None:
    small, big = draw_plants(scenario, 1, 0, 5), draw_plants(scenario, 1, 0, 200)
    for name in ('b', 'm', 'B_r', 'B_l'):
        assert np.array_equal(getattr(small, name), getattr(big, name)[:5]), name
    assert np.array_equal(small.a, big.a[:, :5])
    mid = draw_plants(scenario, 1, 3, 5)
    assert np.array_equal(mid.m, small.m[3:5])
    # pinned: plant 0 of seed 1 (SeedSequence(entropy=1, spawn_key=(0,)))
    assert small.b[0] == draw_parameters(scenario, 1, np.random.default_rng(
        np.random.SeedSequence(1).spawn(1)[0])).b[0]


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
    assert 'wall_time' not in s and 'plant_steps_per_s' not in s      # timing is apart: timing()
    tm = result.timing()
    assert tm['backend'] == 'serial' and tm['shards'] == 1 and tm['shard_size'] == N
    assert tm['plant_steps_per_s_per_worker'] == pytest.approx(N * s['steps'] / tm['batch_wall_time'])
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
    assert main([*argv, '--workers', '1']) == 0
    cap = capsys.readouterr()
    assert 'progress: 100% 6/6 plants' in cap.err                    # not a terminal: plain lines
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
    assert summary['worst_files'] == [f'worst/{w["name"]}.yaml' for w in summary['worst']]
    timing = json.loads((out / 'timing.json').read_text())
    assert timing['shards'] == 1 and timing['workers'] == 1
    # a second run into the same DIR needs --force; then it replaces the worst files
    assert main(argv) == 2
    assert 'exists already' in capsys.readouterr().err
    assert main([*argv[:-2], '--worst', '1', '--force', '--quiet', '--workers', '1', '--out', str(out)]) == 0
    assert len(list((out / 'worst').glob('*.yaml'))) == 1


def test_cli_library_errors_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # window t >= 2 s empty in a 1 s run; n < 1; a bad override; bad seed, workers, shard size,
    # scheduler address; nothing to resume; a sensor section
    for extra in (['--duration', '1'], ['--n', '0', '--duration', '3'], ['--set', 'controller.k_s1=-1'],
                  ['--seed', '-1', '--duration', '3'], ['--workers', '0', '--duration', '3'],
                  ['--shard-size', '0', '--duration', '3'], ['--scheduler', 'nohost', '--duration', '3'],
                  ['--resume', '--duration', '3'], ['--resume', '--force', '--duration', '3'],
                  ['--set', 'sensor.noise_std=[0.001,0.0]', '--duration', '3']):
        assert main(['montecarlo', '--quiet', '--out', str(tmp_path / 'x'), *extra]) == 2, extra
        err = capsys.readouterr().err
        assert 'error' in err and 'Traceback' not in err and len(err.strip().splitlines()) == 1, (extra, err)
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


def test_progress_bar_and_lines() -> None:
    now = [100.0]
    buf = io.StringIO()
    bar = StudyProgress(buf, tty=True, width=10, clock=lambda: now[0])
    bar(0, 1000)
    now[0] = 110.0
    bar(400, 1000)
    bar.close()
    assert buf.getvalue() == ('\r[..........]   0% 0/1000 plants\033[K'
                              '\r[####......]  40% 400/1000 plants, 40.0 plants/s, 0:00:15 left\033[K\n')
    buf = io.StringIO()
    lines = StudyProgress(buf, tty=False, interval=10.0, clock=lambda: now[0])
    now[0] = 0.0
    lines(100, 1000)          # resumed: 100 plants from the store, not counted in the rate
    now[0] = 5.0
    lines(300, 1000)          # within the interval: no line
    now[0] = 10.0
    lines(500, 1000)
    now[0] = 12.0
    lines(1000, 1000)         # the last one always
    assert buf.getvalue().splitlines() == [
        'progress:  10% 100/1000 plants', 'progress:  50% 500/1000 plants, 40.0 plants/s, 0:00:12 left',
        'progress: 100% 1000/1000 plants, 75.0 plants/s, 0:00:00 left']


@pytest.mark.parametrize('overrides', [
    {'safety': {'u_limit': 380.0}, 'run': {'transient': 0.5, 'diverged_saturation_time': 0.002}},
    {'run': {'transient': 0.5, 'diverged_x_max': [21.0, 4.0]}},
])
def test_a_plant_diverges_by_the_scenario_rule_as_its_single_run_does(overrides: dict[str, Any]) -> None:
    """The rule of the scenario (u at its limit too long, |x2| beyond a bound), not only a blow-up:
    the plants the Monte Carlo calls diverged, at the sample where ``simulate`` of each plant's
    scenario and the recorded batch do."""
    sc = load_scenario('paper').with_overrides(**overrides)
    res = run_montecarlo(sc, 6, seed=5, duration=0.6, worst=6)
    mt = res.metrics
    assert 0 < mt.diverged.sum() < 6                       # some, not all: the others run on
    rec = plant_metrics(simulate_batch(sc, res.params, duration=0.6), 0.5)
    for name in (*METRIC_NAMES, 'diverged', 'diverged_at'):
        assert np.array_equal(getattr(mt, name), getattr(rec, name), equal_nan=True), name
    for j in range(6):
        cfg, _ = case_config(sc, res.params, j, f'p{j}', 0.6)
        single = simulate(load_scenario(cfg)).extra['diverged_at']
        assert (single is None and np.isnan(mt.diverged_at[j])) or single == mt.diverged_at[j], (j, single)
    assert res.summary()['diverged_reason'] == f'{int(mt.diverged.sum())} of 6 plants: {sc.divergence.describe()}'
    assert [w.diverged for w in res.worst][:int(mt.diverged.sum())] == [True] * int(mt.diverged.sum())


def test_a_duration_beyond_the_step_limit_is_refused(scenario: Scenario, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    msg = 'duration/period x substeps = 1e+09/0.001 x 4 = 4e+12 RK4 steps exceeds 1e+08 (limits.MAX_STEPS)'
    with pytest.raises(ModelError, match=re.escape(msg)):
        run_montecarlo(scenario, 2, 1, duration=1e9)
    with pytest.raises(ModelError, match=re.escape(msg)):
        stream_batch(scenario, draw_plants(scenario, 1, 0, 2), lambda *a: True, duration=1e9)
    out = tmp_path / 'mc'
    assert main(['montecarlo', '--quiet', '--n', '2', '--duration', '1e9', '--out', str(out)]) == 2
    err = capsys.readouterr().err
    assert err.strip().splitlines() == [f'arc-servo: error: {msg}']
    assert not out.exists()                                # refused before the store is made
