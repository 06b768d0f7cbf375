"""What a bag says about the end of its run (arc_servo.runstatus)."""

from __future__ import annotations

import math
import signal
from pathlib import Path

from arc_servo.runstatus import DONE_DIVERGED, read_reason, run_status, status_kind, write_reason


def test_complete_only_when_the_plant_side_announced_the_end() -> None:
    assert run_status(done=10000, t_reached=9.999, duration=10.0) == 'complete'
    # what came after the end (a Ctrl-C while the graph stops) loses nothing
    assert run_status(done=10000, t_reached=9.999, duration=10.0, reason='stopped by SIGINT') == 'complete'
    assert run_status(done=0, t_reached=math.nan, duration=10.0) == 'complete'


def test_interrupted_with_the_t_reached_and_why() -> None:
    killed = run_status(done=None, t_reached=6.1, duration=10.0, stop_signal=signal.SIGTERM)
    assert killed == ('interrupted: the recorder got SIGTERM before the plant side finished (a killed launcher '
                      'sends it); t reached 6.100 of 10 s')
    assert run_status(done=None, t_reached=2.8, duration=10.0, stop_signal=signal.SIGINT).startswith(
        'interrupted: the recorder was stopped (SIGINT)')
    said = run_status(done=None, t_reached=2.8, duration=10.0, reason='stopped by SIGINT\n(Ctrl-C)',
                      stop_signal=signal.SIGINT)
    assert said == 'interrupted: stopped by SIGINT (Ctrl-C); t reached 2.800 of 10 s'
    assert run_status(done=None, t_reached=-1.0, duration=4.0) == (
        'interrupted: the plant side never announced the end of the run; no plant sample of the 4 s run')


def test_diverged_from_the_plant_side_or_the_launcher() -> None:
    assert run_status(done=DONE_DIVERGED, t_reached=1.25, duration=10.0) == (
        'diverged: the plant side stopped the loop (it blew up); t reached 1.250 of 10 s')
    by_launcher = 'diverged: plant_sim stopped the loop (exit code 3)'
    for done in (None, DONE_DIVERGED):
        assert run_status(done=done, t_reached=1.25, duration=10.0, reason=by_launcher) == (
            f'{by_launcher}; t reached 1.250 of 10 s')


def test_status_kind_reads_every_form() -> None:
    assert [status_kind(s) for s in ('complete', 'interrupted: x; t', 'diverged: y', "aborted: ValueError('a: b')",
                                     'repaired', None, '', 'weird')] == [
        'complete', 'interrupted', 'diverged', 'aborted', 'repaired', 'unknown', 'unknown', 'unknown']


def test_reason_file_round_trip(tmp_path: Path) -> None:
    f = tmp_path / 'stop_reason'
    assert read_reason('') == '' and read_reason(str(f)) == ''
    write_reason(f, 'node trajectory died\n (exit code 1)')
    assert read_reason(str(f)) == 'node trajectory died (exit code 1)'
    assert not list(tmp_path.glob('*.tmp'))
