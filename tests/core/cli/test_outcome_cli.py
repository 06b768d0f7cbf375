"""``simulate`` and ``analyze`` say when a run diverged, saturated or left its envelope; exit codes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from arc_servo.cli import main
from arc_servo.cli.common import EXIT_DIVERGED, summary_lines


def test_literal_18_with_the_actuator_limit_exits_3(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Bounded by the limit, but at it for longer than the saturation time: diverged (before violated), exit 3."""
    out = tmp_path / 'lit'
    rc = main(['simulate', '--scenario', 'paper', '--robust', 'remark1', '--duration', '2.5', '--out', str(out),
               '--no-figures'])
    cap = capsys.readouterr()
    assert rc == EXIT_DIVERGED == 3
    assert cap.err == ('arc-servo simulate: the closed loop DIVERGED at t = 0.731 s (u beyond safety.u_limit = 1000 '
                       'for more than run.diverged_saturation_time = 0.25 s); see docs/deviations.md, row 27\n')
    lines = cap.out.splitlines()
    assert lines[-4].startswith('  WARNING: DIVERGED at t = 0.731 s: u beyond safety.u_limit')
    assert any(line.startswith('  |s| <= envelope:') and line.endswith('ENVELOPE VIOLATED') for line in lines)
    assert any(line.startswith('  WARNING: u saturated ') for line in lines)
    assert any(line.startswith('  WARNING: ENVELOPE VIOLATED: |s| above its envelope in ') for line in lines)
    assert any(line.startswith('  theta_hat at a bound of Omega: ') for line in lines)
    m = json.loads((out / 'metrics.json').read_text())
    assert m['envelope_violated'] is True and m['u_limited_fraction'] > 0.9
    assert (m['diverged'], m['diverged_at']) == (True, 0.731)
    assert m['theta_at_bound_fraction'] > 0.5
    # analyze of the bag flags the same, and (an inspection tool) exits 0
    assert main(['analyze', str(out / 'bag'), '--out', str(tmp_path / 'a'), '--no-figures']) == 0
    again = capsys.readouterr().out
    assert 'ENVELOPE VIOLATED' in again and 'u saturated' in again and 'DIVERGED at t = 0.731 s' in again
    m2 = json.loads((tmp_path / 'a' / 'metrics.json').read_text())
    assert {k: m2[k] for k in m} == m


def test_diverged_run_exits_3_and_says_so_everywhere(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / 'div'
    rc = main(['simulate', '--scenario', 'paper', '--robust', 'remark1', '--duration', '0.2',
               '--set', 'safety.u_limit=1e15', '--out', str(out)])
    cap = capsys.readouterr()
    assert rc == EXIT_DIVERGED == 3
    assert '  WARNING: DIVERGED at t = 0.001 s: |u| = 3.16e+20 non-finite or > 1e+12' in cap.out.splitlines()
    assert '(empty: the record ends before run.transient)' in cap.out
    m = json.loads((out / 'metrics.json').read_text())
    assert m['diverged'] is True and m['diverged_at'] == 0.001
    assert (out / 'fig4_control.png').is_file()
    assert main(['analyze', str(out / 'bag'), '--out', str(tmp_path / 'a'), '--no-figures']) == 0
    m2 = json.loads((tmp_path / 'a' / 'metrics.json').read_text())
    assert (m2['diverged'], m2['diverged_at'], m2['diverged_reason']) == (True, 0.001, m['diverged_reason'])


def test_clean_run_exits_0_without_warnings(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / 'ok'
    assert main(['simulate', '--scenario', 'paper', '--duration', '2.5', '--out', str(out), '--no-figures']) == 0
    text = capsys.readouterr().out
    assert 'WARNING' not in text and 'VIOLATED' not in text
    assert '  theta_hat at a bound of Omega: 0.000 (per estimate 0.000, 0.000, 0.000, 0.000)' in text.splitlines()
    m = json.loads((out / 'metrics.json').read_text())
    assert (m['diverged'], m['diverged_at'], m['envelope_violated']) == (False, None, False)


def test_summary_lines_of_a_metrics_dict_without_the_new_keys() -> None:
    """A metrics dict of an older version (no envelope_violated, theta_at_bound_*) still prints."""
    m = {'window': {'rule': 't >= run.transient = 2 s'}, 'samples': 10, 'samples_window': 5, 'e_max_abs': 0.1,
         'e_rms': 0.1, 's_max_abs_window': 0.1, 'u_max_abs': 1.0, 'u_max_abs_window': 1.0, 'du_rms_window': 0.0,
         'envelope_frac_inside': 1.0, 'envelope_frac_inside_window': 1.0, 'paper19_epsilon': 0.01,
         'paper19_frac_inside': 1.0, 'gap_fraction': None, 'wall_time': None, 'real_time_factor': None}
    lines = summary_lines(m)
    assert '  theta_hat at a bound of Omega: n/a' in lines and not any('WARNING' in x for x in lines)
    assert lines[-1] == '  in backlash gap: n/a   wall n/a   real-time factor n/a'   # no unit after n/a
