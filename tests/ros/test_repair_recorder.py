"""Repair of a bag whose recorder was SIGKILLed in `arc-servo run` (end-to-end)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from arc_servo.bag import read_bag
from arc_servo.bag.repair import repair_bag
from arc_servo.cli import main
from arc_servo.contract import TOPIC_STATE
from arc_servo.shm import clean_shm
from arc_servo_ros.recorder import Recorder  # noqa: F401 - fails early if the overlay lacks the recorder

from ..core.bag.test_repair import _check_readable
from .graph_procs import graph_processes, parent_pid


def _pids(pattern: str) -> set[int]:
    """Pids whose command line contains ``pattern`` (only to find the one process to kill)."""
    out = subprocess.run(['pgrep', '-f', pattern], capture_output=True, text=True).stdout
    return {int(x) for x in out.split()}


@pytest.mark.ros
@pytest.mark.slow
def test_killed_recorder_bag_is_repaired(tmp_path: Path) -> None:
    """SIGKILL the recorder mid-run: the launcher says so, the repair recovers up to the last flush."""

    flush_period = 0.1   # the recorder's default (recorder.py)
    bag = tmp_path / 'bag'
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    before = graph_processes()
    old_recorders = _pids('arc_servo_ros.recorder')
    proc = subprocess.Popen([sys.executable, '-m', 'arc_servo.cli', 'run', '--mode', 'realtime', '--duration',
                             '6', '--bag', str(bag), '--quiet', '--no-figures'],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        deadline = time.monotonic() + 60
        while not list(bag.glob('*.mcap')) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert list(bag.glob('*.mcap')), 'the recorder never created its MCAP file'
        # mid-run: once the loop's data reaches the file (t = 0 waits for discovery, which a
        # fixed 2.5 s once did not cover in CI), then 1 s more of the 6 s run
        while next(bag.glob('*.mcap')).stat().st_size < 100_000 and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(1.0)
        found = _pids('arc_servo_ros.recorder') - old_recorders
        parents = {parent_pid(pid) for pid in found}
        leaves = found - parents        # the node itself, not a wrapper that started it
        assert len(leaves) == 1, f'recorder process not found: {found}'
        victim = leaves.pop()
        kill_ns = time.time_ns()
        os.kill(victim, signal.SIGKILL)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode != 0
    assert 'recorder' in err and 'died' in err, err
    assert not (bag / 'metadata.yaml').exists()

    report = repair_bag(bag)
    assert report.damaged and report.messages.get(TOPIC_STATE, 0) > 0
    counts = _check_readable(bag)
    assert counts == report.messages
    data = read_bag(bag)
    assert data.config is not None and data.config['run']['duration'] == 6.0
    state = data[TOPIC_STATE]
    newest = int(max(s.log_time_ns.max() for s in data.topics.values() if len(s)))
    loss = (kill_ns - newest) / 1e9
    print(f'\nkill lost the last {loss * 1e3:.0f} ms (flush period {flush_period * 1e3:.0f} ms); '
          f'{report.lost_bytes} bytes of {report.file_bytes} not recoverable; recovered {report.messages}')
    # /servo/state covers (in log time, the recorder's receive time) up to kill − 2 flush periods
    assert state.log_time_ns.max() >= kill_ns - 2 * flush_period * 1e9
    assert np.all(np.diff(state.sorted_by('t')['t']) > 0)
    # analyze works from the repaired bag alone
    assert main(['analyze', str(bag), '--no-figures']) == 0
    assert graph_processes() <= before
    assert clean_shm().removed == 0
