"""The comparison study (arc_servo.study, ``arc-servo compare``): cases, numbers, engines."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from arc_servo.analysis import study as st
from arc_servo.analysis import study_report as rep
from arc_servo.analysis.metrics import series_from_bag
from arc_servo.bag import read_bag
from arc_servo.cli import main
from arc_servo.scenario import Scenario, load_scenario
from arc_servo.sim.simulate import simulate

DURATION, TRANSIENT = 1.5, 0.5


def _base() -> Scenario:
    return load_scenario('paper').with_overrides(run={'transient': TRANSIENT})


@pytest.fixture(scope='module')
def offline_study(tmp_path_factory: pytest.TempPathFactory) -> st.StudyResult:
    return st.run_study(_base(), DURATION, tmp_path_factory.mktemp('study'), lockstep=None)


def test_table_has_every_case(offline_study: st.StudyResult) -> None:
    labels = {r.case.label for r in offline_study.results}
    want = {f'{c}/noise_{nz}/offline' for c in st.CONTROLLERS for nz in st.NOISE_SETTINGS}
    assert labels == want and len(offline_study.results) == len(want) == 8
    table = rep.results_table(offline_study)
    rows = [line for line in table.splitlines()[2:] if line.startswith('|')]
    assert len(rows) == 8
    for c in st.CONTROLLERS:
        for nz in st.NOISE_SETTINGS:
            assert any(f'| {nz} | {c} | offline |' in row for row in rows), (c, nz)
    assert '—' not in table                  # every metric computed (window not empty)
    assert not offline_study.agreement      # offline only: nothing to compare


@pytest.mark.parametrize('controller', sorted(st.CONTROLLERS))
@pytest.mark.parametrize('noise', st.NOISE_SETTINGS)
def test_numbers_match_a_direct_simulate(offline_study: st.StudyResult, controller: str, noise: str) -> None:
    """The study's metrics equal ones recomputed here from simulate() of the same case."""
    over = dict(st.CONTROLLERS[controller])
    if noise == 'on':
        over['sensor'] = st.noise_sensor(2)
    res = simulate(_base().with_overrides(**over), duration=DURATION)
    win = res.t >= TRANSIENT
    e, u = res.error[win], res.u[win]
    m = offline_study.get(controller, noise, 'offline').metrics
    assert m['e_max_abs'] == pytest.approx(np.max(np.abs(e)), rel=1e-12)
    assert m['e_rms'] == pytest.approx(np.sqrt(np.mean(e ** 2)), rel=1e-12)
    assert m['u_max_abs_window'] == pytest.approx(np.max(np.abs(u)), rel=1e-12)
    assert m['u_rms_window'] == pytest.approx(np.sqrt(np.mean(u ** 2)), rel=1e-12)
    assert m['du_rms_window'] == pytest.approx(np.sqrt(np.mean(np.diff(u) ** 2)), rel=1e-12)
    assert m['u_max_abs'] == pytest.approx(np.max(np.abs(res.u)), rel=1e-12)
    assert offline_study.get(controller, noise, 'offline').diverged is (res.extra['diverged_at'] is not None)


@pytest.mark.parametrize('controller', sorted(st.CONTROLLERS))
def test_noise_changes_the_run(offline_study: st.StudyResult, controller: str) -> None:
    off = offline_study.get(controller, 'off', 'offline')
    on = offline_study.get(controller, 'on', 'offline')
    assert off.series is not None and on.series is not None
    assert not np.array_equal(off.series.u, on.series.u)
    assert on.metrics['du_rms_window'] > off.metrics['du_rms_window']   # noise shows up as chatter
    cfg = on.series.config['sensor']
    assert cfg['quantization'][0] == pytest.approx(2 * np.pi / st.ENCODER_COUNTS)
    assert off.series.config['sensor']['noise_std'] == [0.0, 0.0]


def test_bags_hold_the_same_numbers(offline_study: st.StudyResult) -> None:
    """Each case's bag reproduces its metrics (the bag is what `arc-servo analyze` reads)."""
    r = offline_study.get('pid', 'on', 'offline')
    assert r.bag == st.bag_path(r.bag.parent.parent, r.case)
    again = st.case_metrics(series_from_bag(read_bag(r.bag)))
    for key, _, _ in st.COLUMNS:
        assert again[key] == r.metrics[key], key


def test_docs_block_replaced_not_duplicated(offline_study: st.StudyResult, tmp_path: Path) -> None:
    doc = tmp_path / 'comparison.md'
    doc.write_text(f'# Title\n\nintro\n\n{rep.DOCS_BEGIN}\nold table\n{rep.DOCS_END}\n\n## Discussion\nkept\n')
    rep.update_docs(offline_study, doc, tmp_path / 'figures')
    text = doc.read_text()
    assert 'old table' not in text and text.count(rep.DOCS_BEGIN) == 1
    assert text.startswith('# Title\n\nintro') and text.endswith('## Discussion\nkept\n')
    assert '| on | inverse | offline |' in text
    assert sorted(p.name for p in (tmp_path / 'figures').iterdir()) == ['compare_noise_off.png',
                                                                        'compare_noise_on.png']
    assert '](figures/compare_noise_on.png)' in text


def test_cli_offline(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / 'cmp'
    argv = ['compare', '--no-lockstep', '--duration', '0.8', '--set', 'run.transient=0.2', '--out', str(out),
            '--no-figures', '--quiet']
    assert main(argv) == 0
    summary = json.loads((out / rep.SUMMARY_FILE).read_text())
    assert len(summary['cases']) == 8 and summary['duration'] == 0.8
    assert '| off | arc | offline |' in capsys.readouterr().out
    assert main(argv) == 2                   # bags of the earlier study are in the way
    assert 'exists already' in capsys.readouterr().err
    assert main([*argv, '--force']) == 0


def test_bad_options() -> None:
    with pytest.raises(st.StudyError, match='duration'):
        st.run_study('paper', 0.0, 'unused', lockstep=None)
    with pytest.raises(st.StudyError, match='controller: lqr'):
        st.cases(['lqr'])
