"""No traceback for any input (issue 14, item 6): one line on stderr, exit 2, nothing lost."""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
from pathlib import Path

import pytest

from arc_servo.cli import main
from arc_servo.cli.common import parse_node_params
from arc_servo.limits import MAX_STEPS

sim_module = importlib.import_module('arc_servo.sim.simulate')     # the module, not the function of arc_servo.sim


def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, '-m', 'arc_servo.cli', *args], capture_output=True, text=True,
                          cwd=cwd, timeout=120)


def _one_line(err: str) -> str:
    assert 'Traceback' not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return lines[0]


def test_binary_scenario_file(tmp_path: Path) -> None:
    (tmp_path / 'bin.yaml').write_bytes(bytes(range(256)) * 4)
    proc = _cli('simulate', '--scenario', 'bin.yaml', '--out', 'out', cwd=tmp_path)
    assert proc.returncode == 2
    assert _one_line(proc.stderr) == ('arc-servo: error: bin.yaml is no scenario file: not UTF-8 text (byte 128: '
                                      'invalid start byte)')
    assert not (tmp_path / 'out').exists()


@pytest.mark.parametrize(('args', 'message'), [
    (['--rt-priority', '100'], 'argument --rt-priority: 100 is outside 0-99 (the SCHED_FIFO priorities 1-99, or 0 '
                               'for normal scheduling)'),
    (['--sched-policy', 'fifo'], "argument --sched-policy: invalid choice: 'fifo' (choose from 'auto', 'normal', "
                                 "'batch')"),
])
def test_a_run_option_out_of_its_range_is_a_usage_error(tmp_path: Path, args: list[str], message: str) -> None:
    proc = _cli('run', *args, '--duration', '1', cwd=tmp_path)
    assert proc.returncode == 2 and 'Traceback' not in proc.stderr
    assert proc.stderr.splitlines()[-1] == f'arc-servo run: error: {message}'
    assert not (tmp_path / 'bags').exists()                       # nothing started


@pytest.mark.parametrize('value', ['x', '-1', '1.5'])
def test_a_loop_cpu_that_is_no_cpu_number_is_a_usage_error(tmp_path: Path, value: str) -> None:
    proc = _cli('run', '--loop-cpu', value, '--duration', '1', cwd=tmp_path)
    assert proc.returncode == 2 and 'Traceback' not in proc.stderr
    assert proc.stderr.splitlines()[-1] == ("arc-servo run: error: argument --loop-cpu: expected a CPU number, "
                                            f"'auto' or 'none', got {value!r}")
    assert not (tmp_path / 'bags').exists()


@pytest.mark.parametrize(('sets', 'message'), [
    (['run.duration=1e9'], 'run.duration: duration/period x substeps = 1e+09/0.001 x 4 = 4e+12 RK4 steps '
                           'exceeds 1e+08 (limits.MAX_STEPS)'),
    (['controller.period=1e-5', 'plant.substeps=1000'],
     'run.duration: duration/period x substeps = 20/1e-05 x 1000 = 2e+09 RK4 steps exceeds 1e+08 (limits.MAX_STEPS)'),
    (['plant.substeps=1e9'], 'plant.substeps: expected an integer, got float 1000000000.0'),
    (['controller.period=1e-9'], 'controller.period: must be in [1e-05, 1], got 1e-09'),
])
def test_too_long_runs_are_refused_before_they_start(sets: list[str], message: str, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    args = [a for s in sets for a in ('--set', s)]
    assert main(['simulate', '--scenario', 'paper', *args, '--out', str(tmp_path / 'out')]) == 2
    assert _one_line(capsys.readouterr().err) == f'arc-servo: error: {message}'
    assert not (tmp_path / 'out').exists()
    assert MAX_STEPS == 10**8


def test_a_record_larger_than_memory_is_refused_before_allocating(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(sim_module, 'available_memory', lambda: 2**30)        # 1 GiB available
    out = tmp_path / 'out'
    assert main(['simulate', '--scenario', 'paper', '--duration', '1000', '--out', str(out)]) == 2
    # 10^6 samples x (8 B x (11 + 4 + 8 + 1 + 4)) x 8 for the bag and what follows it
    assert _one_line(capsys.readouterr().err) == (
        'arc-servo: error: a run of 1e+06 samples needs ~1.67 GiB (its record and its bag), more than the '
        '1 GiB available: shorten run.duration')
    assert not out.exists()                                   # the folder made for it is gone again


def test_out_is_a_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / 'results'
    f.write_text('keep me')
    assert main(['simulate', '--scenario', 'paper', '--duration', '0.01', '--out', str(f)]) == 2
    assert _one_line(capsys.readouterr().err) == (f'arc-servo: error: --out {f} is a file, not a folder; name a '
                                                  'folder for the bag, metrics and figures')
    assert f.read_text() == 'keep me'


def test_out_cannot_be_created(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / 'a_file'
    f.write_text('x')
    assert main(['simulate', '--scenario', 'paper', '--duration', '0.01', '--out', str(f / 'sub')]) == 2
    assert _one_line(capsys.readouterr().err) == (f'arc-servo: error: --out {f / "sub"}: cannot create the folder: '
                                                  'Not a directory')


def test_out_not_writable(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ro = tmp_path / 'ro'
    ro.mkdir()
    ro.chmod(0o500)
    if os.geteuid() == 0:         # root writes into a read-only folder, but not into sysfs
        ro = Path('/sys/kernel')
    try:
        assert main(['simulate', '--scenario', 'paper', '--duration', '0.01', '--out', str(ro)]) == 2
        assert _one_line(capsys.readouterr().err).startswith(f'arc-servo: error: --out {ro}: the folder is not '
                                                             'writable (')
    finally:
        (tmp_path / 'ro').chmod(0o700)


def test_param_null_is_refused_and_an_empty_value_is_the_empty_string(tmp_path: Path) -> None:
    """``--param NODE.NAME=`` is the empty string; YAML's null is no value (a string parameter
    came out as the text 'null', and the controller wrote its checkpoint to a file ./null)."""
    assert parse_node_params(['arc_controller.resume_file=', 'trajectory.preview=0.05']) == {
        'arc_controller': {'resume_file': ''}, 'trajectory': {'preview': 0.05}}
    proc = _cli('run', '--duration', '1', '--param', 'arc_controller.resume_file=null', cwd=tmp_path)
    assert proc.returncode == 2
    assert _one_line(proc.stderr) == ("arc-servo: error: --param: arc_controller.resume_file: 'null' is no value "
                                      '(for an empty string: arc_controller.resume_file=)')
    assert not (tmp_path / 'bags').exists()                       # nothing started


@pytest.mark.parametrize(('args', 'message'), [
    (['param', 'get', 'plant_sim', 'period', '--wait', '0'], 'arc-servo param: --wait must be > 0, got 0.0'),
    (['lifecycle', 'plant_sim', 'get', '--wait', 'nan'], 'arc-servo lifecycle: --wait must be > 0, got nan'),
    (['topic', 'list', '--spin-time', '-1'], 'arc-servo topic: --spin-time must be >= 0, got -1.0'),
])
def test_introspection_waits_out_of_range_are_usage_errors(args: list[str], message: str, tmp_path: Path) -> None:
    """Checked before any ROS is imported: one line, exit 2."""
    proc = _cli(*args, cwd=tmp_path)
    assert proc.returncode == 2 and _one_line(proc.stderr) == message
