"""``bag info`` says how the bag's run ended (arc_servo.status), beside the file's integrity."""

from __future__ import annotations

from pathlib import Path

import pytest

from arc_servo.bag import BagWriter
from arc_servo.bag.repair import bag_info
from arc_servo.contract import MSGTYPE
from arc_servo.runstatus import run_status


def _bag(path: Path, status: str | None) -> Path:
    writer = BagWriter(path, {})
    writer.add_topic('/raw', MSGTYPE)
    writer.open()
    if status is None:
        writer.close()
    else:
        writer.close(status=status)
    return path


@pytest.mark.parametrize(('status', 'line'), [
    (None, 'complete (the plant side reached the end of the run)'),
    (run_status(done=None, t_reached=2.8, duration=10.0, reason='stopped by SIGINT (Ctrl-C) to the launcher'),
     'INTERRUPTED: stopped by SIGINT (Ctrl-C) to the launcher; t reached 2.800 of 10 s'),
    ('diverged: plant_sim stopped the loop (exit code 3); t reached 1.250 of 10 s',
     'DIVERGED: plant_sim stopped the loop (exit code 3); t reached 1.250 of 10 s'),
    ('repaired', 'repaired'),
])
def test_info_has_the_run_line(tmp_path: Path, status: str | None, line: str) -> None:
    info = bag_info(_bag(tmp_path / 'bag', status))
    assert info.ok                          # the file is fine either way
    assert info.lines()[1:3] == ['status:     ok', f'run:        {line}']
