"""A run's bag says how it ended: interrupted by SIGINT, by a killed launcher, or complete.

The bag's ``arc_servo.status`` is set by the recorder itself (arc_servo.runstatus): the
launcher's reason when it lives, what the recorder saw when it is gone. The nodes' logs
are in the bag folder while the run goes, so a killed launcher leaves them there.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from arc_servo.bag import read_bag
from arc_servo.contract import TOPIC_STATE
from arc_servo.shm import WORK_PREFIX, clean_shm

from .graph_procs import ENV, NODE_MODULES, node_pids, start_run, stop_all, wait_for_data

pytestmark = [pytest.mark.ros, pytest.mark.slow]


@pytest.fixture
def runs():
    procs: list = []
    yield procs
    stop_all(procs)


def _t_reached(status: str) -> float:
    return float(re.search(r't reached ([0-9.]+) of 10 s$', status).group(1))


def _sigint_default() -> None:
    # a background job of a non-interactive shell inherits SIGINT ignored, and Python keeps
    # an inherited SIG_IGN: the launcher must see Ctrl-C as a terminal would send it
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_sigint_to_the_launcher_marks_the_bag_interrupted(tmp_path: Path, runs: list) -> None:
    bag = tmp_path / 'bag'
    proc = subprocess.Popen([sys.executable, '-m', 'arc_servo.cli', 'run', '--duration', '10', '--bag', str(bag),
                             '--quiet', '--no-figures'], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=ENV, preexec_fn=_sigint_default)
    runs.append(proc)
    wait_for_data(bag, proc)
    assert (bag / 'logs' / 'plant_sim.log').is_file()     # the logs are in the bag while it runs
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and 'Traceback' not in err, err
    data = read_bag(bag)
    status = data.custom_data['arc_servo.status']
    assert status.startswith('interrupted: stopped by SIGINT (Ctrl-C) to the launcher; t reached '), status
    assert abs(_t_reached(status) - data[TOPIC_STATE]['t'].max()) < 1e-3 < 10.0 - _t_reached(status)
    for node in ('plant_sim', 'arc_controller', 'trajectory', 'recorder'):
        assert (bag / 'logs' / f'{node}.log').read_text().rstrip().endswith('stopped (exit code 0)'), node
    assert not list(tmp_path.glob('.arc_servo_logs.*'))
    # analyze of the bag says so too
    seen = subprocess.run([sys.executable, '-m', 'arc_servo.cli', 'analyze', str(bag), '--no-figures'],
                          capture_output=True, text=True, env=ENV, timeout=120)
    assert seen.returncode == 0 and f'WARNING: the record is not complete: {status}' in seen.stdout, seen.stdout


def test_a_killed_launcher_leaves_an_interrupted_bag_with_its_logs(tmp_path: Path, runs: list) -> None:
    bag = tmp_path / 'bag'
    proc = start_run(bag, 10.0)
    runs.append(proc)
    wait_for_data(bag, proc)
    time.sleep(1.0)
    launcher = proc.pid
    proc.kill()                         # the graph gets SIGTERM (PR_SET_PDEATHSIG)
    proc.communicate(timeout=30)
    deadline = time.monotonic() + 30
    while any(node_pids(m) for m in NODE_MODULES) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(node_pids(m) for m in NODE_MODULES)
    data = read_bag(bag)
    status = data.custom_data['arc_servo.status']
    assert status.startswith('interrupted: the recorder got SIGTERM before the plant side finished'), status
    assert 0.5 < _t_reached(status) < 9.0
    log = (bag / 'logs' / 'recorder.log').read_text()
    assert 'run status: interrupted' in log and log.rstrip().endswith('stopped (exit code 0)')
    # the launcher's work folder (its params file) is left; the next clean-up removes it
    work = [p for p in Path(tempfile.gettempdir()).glob(f'{WORK_PREFIX}{launcher}_*')]
    assert work
    assert clean_shm().work_removed >= 1 and not any(p.exists() for p in work)
    assert os.path.exists(bag / 'metadata.yaml')
