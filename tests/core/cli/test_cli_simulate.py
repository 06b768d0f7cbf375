"""End-to-end test of ``arc-servo simulate``: bag, configuration, metrics and figures."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from arc_servo.analysis.figures import FIGURE_NAMES
from arc_servo.analysis.metrics import METRIC_KEYS
from arc_servo.bag import CONFIG_KEY, SOURCE_KEY, read_bag, read_with_mcap
from arc_servo.cli import main
from arc_servo.contract import TOPIC_COMMAND, TOPIC_STATE, TOPIC_TRUTH, contract
from arc_servo.scenario import load_scenario
from arc_servo.sim.simulate import simulate

DURATION = 2.0


@pytest.fixture(scope='module')
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp('sim') / 'tmp'
    assert main(['simulate', '--scenario', 'paper', '--duration', str(DURATION), '--out', str(out)]) == 0
    return out


def test_bag_topics_and_layout(run_dir: Path) -> None:
    bag = read_bag(run_dir / 'bag')
    expected = contract(2, 2)
    assert set(bag.topics) == set(expected)
    for topic, fields in expected.items():
        assert bag[topic].fields == fields
        assert len(bag[topic]) == 2000
    st = bag[TOPIC_STATE]
    # log time = round(t * 1e9) ns, sample k at t = k T
    assert np.array_equal(st.log_time_ns, np.round(st['t'] * 1e9).astype(np.int64))
    assert np.allclose(np.diff(st['t']), 1e-3)
    assert np.array_equal(bag[TOPIC_COMMAND]['t_state'], bag[TOPIC_COMMAND]['t'])
    assert np.array_equal(bag[TOPIC_TRUTH]['u_applied'], bag[TOPIC_COMMAND]['u'])
    counts = read_with_mcap(run_dir / 'bag')
    assert counts == {topic: 2000 for topic in expected}


def test_bag_config(run_dir: Path) -> None:
    bag = read_bag(run_dir / 'bag')
    # --duration is recorded as run.duration, so the stored config reproduces the run.
    want = load_scenario('paper').with_overrides(run={'duration': DURATION}).to_dict()
    assert bag.config == want
    assert json.loads(bag.custom_data[CONFIG_KEY]) == want
    assert bag.custom_data[SOURCE_KEY] == 'simulate'
    load_scenario(bag.config)   # accepted back


def test_metrics_and_figures(run_dir: Path) -> None:
    m = json.loads((run_dir / 'metrics.json').read_text())
    assert set(m) == set(METRIC_KEYS) | {'diverged_at'}   # offline runs also say whether they blew up
    assert m['diverged_at'] is None
    assert m['samples'] == 2000
    assert set(m['window']) == {'rule', 't_start', 't_end'}
    # window t >= 2 s is empty for a 2 s run: reported, not an error
    assert m['samples_window'] == 0 and m['e_max_abs'] is None
    assert m['u_max_abs'] > 0 and m['wall_time'] > 0
    for name in FIGURE_NAMES:
        assert (run_dir / name).stat().st_size > 1000


def test_existing_bag_refused(run_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(['simulate', '--scenario', 'paper', '--duration', '0.01', '--out', str(run_dir), '--no-figures'])
    assert rc == 2
    assert 'exists' in capsys.readouterr().err


def test_bad_scenario_path(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / 'missing.yaml'
    rc = main(['simulate', '--scenario', str(missing), '--duration', '0.01', '--out', str(tmp_path / 'o')])
    assert rc == 2
    err = capsys.readouterr().err
    assert str(missing) in err and 'cannot read' in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / 'o').exists()


def test_bad_override(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(['simulate', '--scenario', 'paper', '--set', 'controller.epsilon=-1', '--out', str(tmp_path)])
    assert rc == 2
    assert 'controller.epsilon' in capsys.readouterr().err


def test_scenarios_listing(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(['scenarios']) == 0
    assert 'paper' in capsys.readouterr().out
    assert main(['scenario', 'show', 'paper']) == 0

    assert yaml.safe_load(capsys.readouterr().out) == load_scenario('paper').to_dict()


def test_literal_remark1_divergence_reported(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """(18) literally at T = 1 ms, actuator unlimited: exit 3, the record up to the blow-up
    kept, metrics say when."""
    out = tmp_path / 'literal'
    assert main(['simulate', '--scenario', 'paper', '--robust', 'remark1', '--duration', '0.2',
                 '--set', 'safety.u_limit=1e15', '--out', str(out), '--no-figures']) == 3
    assert 'DIVERGED' in capsys.readouterr().err
    metrics = json.loads((out / 'metrics.json').read_text())
    assert metrics['diverged_at'] is not None and metrics['diverged_at'] < 0.01
    u = read_bag(out / 'bag')[TOPIC_COMMAND]['u']
    assert 0 < len(u) < 200 and np.max(np.abs(u)) > 1e12


def test_literal_remark1_bounded_only_by_the_actuator_limit(tmp_path: Path) -> None:
    """With the default limit the plant stays bounded, but (18) commands far beyond it and
    the applied u is bang-bang at ±u_limit."""
    sc = load_scenario('paper').with_overrides(controller={'robust': 'remark1'})
    res = simulate(sc, duration=0.5)
    lim = sc.safety.u_limit
    assert res.extra['diverged_at'] is None
    assert np.max(np.abs(res.u)) > 100 * lim
    assert np.max(np.abs(res.u_applied)) == lim
    assert np.mean(np.abs(res.u_applied[100:]) == lim) > 0.5
    ok = simulate(load_scenario('paper'), duration=0.5)
    assert np.array_equal(ok.u, ok.u_applied)          # the sampled law never meets the limit
