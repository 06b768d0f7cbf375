"""Faults while the node graph runs: killed and respawned nodes, stalled processes.

Each test runs ``arc-servo run`` (realtime, separate processes), injects the fault from
outside with a signal, and checks the bag and the run's metrics:

* controller SIGKILLed and respawned: the plant goes to the safe command within the
  watchdog time and stays there until the new controller commands; tracking recovers;
* plant SIGKILLed and respawned: the controller re-synchronises on the new plant's states;
* controller and plant each stopped for 100 ms (SIGSTOP/SIGCONT): no divergence, the
  stall and the watchdog trip are in the metrics.

A respawned node needs 4–6 s here before it commands (Python start-up plus 2–3 s of DDS
discovery on this machine), hence the long runs.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from arc_servo.bag import read_bag
from arc_servo.contract import TOPIC_COMMAND, TOPIC_PLANT_TIMING, TOPIC_STATE, TOPIC_TRUTH
from arc_servo.shm import clean_shm

from .graph_procs import (
    NODE_MODULES,
    PAPER,
    node_pids,
    start_run,
    stop_all,
    tracking_error,
    tracks_within,
    wait_for_data,
)

pytestmark = [pytest.mark.ros, pytest.mark.slow]

WATCHDOG = PAPER.safety.watchdog
PERIOD = PAPER.period


@pytest.fixture
def runs():
    """Started runs; any still going when the test ends (a failed assertion) is stopped."""
    procs: list[subprocess.Popen[str]] = []
    yield procs
    stop_all(procs)


def kill_during_run(bag: Path, duration: float, module: str, runs: list,
                    *extra: str) -> tuple[dict[str, Any], Any]:
    """Run with ``--respawn`` of the node, SIGKILL it 1.5 s into the recording, wait for the end.

    Returns the run's metrics and its bag, after checking that the run ended well with
    exactly one restart, of that node.
    """
    node = module.rsplit('.', 1)[1]
    proc = start_run(bag, duration, '--respawn', node, *extra)
    runs.append(proc)
    wait_for_data(bag, proc)
    time.sleep(1.5)
    (pid,) = node_pids(module, proc.pid)
    os.kill(pid, signal.SIGKILL)
    out, err = proc.communicate(timeout=180)
    assert proc.returncode == 0, err + out
    m = json.loads((bag / 'metrics.json').read_text())
    assert m['restarts'] == {node: 1}
    return m, read_bag(bag)


@pytest.fixture
def no_leaks():
    before = {m: set(node_pids(m)) for m in NODE_MODULES}
    yield
    assert not [m for m in NODE_MODULES if set(node_pids(m)) - before[m]], 'node processes left behind'
    # the launcher removed what the killed nodes left: nothing stale remains to clean
    assert clean_shm().removed == 0, 'Fast DDS segments left in /dev/shm'


def test_controller_killed_plant_goes_safe_and_respawn_recovers(tmp_path: Path, no_leaks: None, runs: list) -> None:
    bag = tmp_path / 'bag'
    # The outage lasts as long as the respawn takes (2-3.6 s here under CI load) and the plant
    # drifts to |e| ~5; recovering from that held u at the limit for 0.33 s at a stretch in CI,
    # which the default divergence rule (0.25 s, docs/deviations.md row 27) calls diverged
    # (exit 3). A 4.4 s outage in a loaded CI run let the open-loop plant reach |x2| = 98.5,
    # past the derived bound of 98, so the state bounds are wide here too: the drift is the
    # fault's, not the method's. Recovery is judged below, by the tracking error after it.
    for attempt in (1, 2):
        m, data = kill_during_run(bag, 16.0, 'arc_servo_ros.arc_controller', runs,
                                  '--set', 'run.diverged_saturation_time=1.0', '--set', 'run.diverged_e_max=1e4',
                                  '--set', 'run.diverged_x_max=[1e4, 1e4]')
        log = (bag / 'logs' / 'arc_controller.log').read_text()
        if log.count('[arc_controller]: start: ') == 2 or attempt == 2:
            break
        # Once in 16 respawns here (2026-12-16) the new process matched every endpoint and
        # received nothing, neither the start stamp nor a state, to the end of the run: Fast
        # DDS's shared memory after a SIGKILL (docs/node_graph.md, "Respawn"). That known
        # limitation is said, and the test judges one more run; a second one fails below.
        print('the respawned controller never started (no start stamp, no state): run once more')
        bag = tmp_path / 'bag2'
    cmd = data[TOPIC_COMMAND].sorted_by('t')['t']
    gaps = np.diff(cmd)
    i = int(np.argmax(gaps))
    t_last = cmd[i]
    assert gaps[i] > 1.0                                 # the outage
    # The plant's record of every command it latched: t_state = t - cmd_age, arrival at the
    # drive = t_state + latency (the watchdog counts from arrivals).
    tm = data[TOPIC_PLANT_TIMING].sorted_by('t')
    fresh = tm['fresh'] > 0.5
    t_state = tm['t'] - tm['cmd_age']
    # Back when the plant latched a command of the new instance, one answering a state after
    # the kill (the recorder may match the new writer after the plant did and miss its first
    # commands: seen in CI, 15 ms of them). Not any latched command: in a CI run one was
    # latched 0.25 s into the outage, which no new instance can answer that soon (most
    # likely the old one's last, late at a starved plant); it fed the watchdog once more.
    back = tm['t'][fresh & (t_state > t_last + 0.1)]
    assert len(back), 'the respawned controller never commanded'
    t_back = float(back[0])
    arrivals = (t_state + tm['latency'])[fresh]
    times = tm['t'][fresh]
    out_ = (tm['t'] > t_last) & (tm['t'] < t_back)
    t_out = tm['t'][out_]
    # each cycle of the outage against the newest arrival the plant had latched by then
    newest = arrivals[np.searchsorted(times, t_out, side='right') - 1]
    expect_safe = t_out - newest > WATCHDOG
    assert np.array_equal(tm['safe'][out_] > 0.5, expect_safe)     # safe exactly when due
    truth = data[TOPIC_TRUTH].sorted_by('t')
    # the truth sample of a cycle has its timing sample's t (one cycle, one clock reading)
    on_safe = np.isin(truth['t'], t_out[expect_safe])
    dead = truth['t'][on_safe]
    # the safe command held over more than half a second of the plant's time (a count of cycles
    # would also judge the load: with the respawn's start-up on a core, a CI run had 457 cycles
    # in a 1 s outage, the plant skipping the deadlines it missed)
    assert on_safe.sum() > 100 and dead[-1] - dead[0] > 0.5
    assert np.all(truth['u_applied'][on_safe] == PAPER.safety.safe_u)   # on every cycle until it is back
    assert m['loop']['watchdog']['trips'] >= 1
    # The new instance resumed its predecessor's estimates (checkpoint file) ...
    assert log.count('resumed the estimates') == 1
    # ... and tracking recovers from the plant's drift during the outage (|e| > 0.5). The
    # huge s right after it still kicks the estimates, so the last 4 s are judged by the
    # median (measured 7.5e-4; a VM stall of the controller in the window shows as a
    # spike of ~0.1, the maximum, which is bounded only loosely here).
    assert t_back < 16.0 - 4.0, 'the respawned controller came back too late to judge recovery'
    e_out, _ = tracking_error(bag, t_last, t_back)
    e_med, _ = tracking_error(bag, 12.0, q=0.5)
    e_max, _ = tracking_error(bag, 12.0)
    assert e_out > 0.5
    assert e_med < 2e-3 and e_max < 0.5, (e_med, e_max)


def test_plant_killed_controller_resynchronises(tmp_path: Path, no_leaks: None, runs: list) -> None:
    def attempt(n: int) -> tuple[Path, dict[str, Any]]:
        bag = tmp_path / f'bag{n}'
        m, data = kill_during_run(bag, 16.0, 'arc_servo_ros.plant_sim', runs)
        st = data[TOPIC_STATE].sorted_by('t')['t']
        i = int(np.argmax(np.diff(st)))
        t_gone, t_new = st[i], st[i + 1]
        assert t_new - t_gone > 1.0
        # the controller answers the new plant's states (t_state of commands after the gap)
        cmd = data[TOPIC_COMMAND].sorted_by('t')
        answered = cmd['t_state'][cmd['t_state'] >= t_new]
        assert len(answered) > 0.5 * (16.0 - t_new) / PERIOD
        assert np.all(np.isin(answered, st))                # each one a state the new plant sent
        assert t_new < 16.0 - 4.0
        return bag, m

    # the new plant starts at x0 and the controller keeps its adapted estimates: back to the
    # undisturbed run's level (measured max 3.0e-4 over the last 2 s; 3.2-5.5e-4 in three runs
    # of 2026-12-16 whose new plant came back at t = 3.2-3.9 s). A VM stall in those 2 s of a
    # run already degraded by the respawn is a spike (a CI run: 1.8e-3): run once more.
    tracks_within(attempt, 14.0, 1e-3)


def test_stalled_processes_survive_and_are_reported(tmp_path: Path, no_leaks: None, runs: list) -> None:
    """The controller, then plant_sim, stopped for 100 ms (SIGSTOP) in a realtime run: the
    stalls are reported, the watchdog acts, the loop recovers.

    The plant's own 100 ms stall trips its watchdog 20 ms in (a drive's hardware timer):
    u = safe_u = 0 for ~80 ms, measured max |e| 2.0e-2 (1.8e-3 when the held command acted
    through the whole stall); afterwards the loop recovers to the undisturbed level. The two
    stalls cost ~200 of 7,000 cycles; a run on time in fewer than ``run.degraded_on_time`` of
    its cycles was held up by the machine as well (CI, 2026-12-17, a VM 5x slower than usual:
    max |e| 0.059) and is run once more, as ``graph_procs.tracks_within`` does; the second
    must meet the bounds.
    """
    for n in (1, 2):
        bag = tmp_path / f'bag{n}'
        proc = start_run(bag, 7.0)
        runs.append(proc)
        wait_for_data(bag, proc)
        time.sleep(0.5)
        for module in ('arc_servo_ros.arc_controller', 'arc_servo_ros.plant_sim'):
            (pid,) = node_pids(module, proc.pid)
            os.kill(pid, signal.SIGSTOP)
            time.sleep(0.1)
            os.kill(pid, signal.SIGCONT)
            time.sleep(1.5)
        out, err = proc.communicate(timeout=180)
        assert proc.returncode == 0, err + out
        m = json.loads((bag / 'metrics.json').read_text())
        loop = m['loop']
        assert loop['stalls']['longest'] >= 0.1               # the plant's own stall, integrated over
        # the controller's stall and the plant's own (its watchdog trips inside the gap, 20 ms in)
        assert loop['watchdog']['trips'] >= 2
        assert loop['watchdog']['safe_time'] >= 0.05
        assert loop['longest_gap'][TOPIC_COMMAND] >= 0.1
        assert np.all(np.isfinite(read_bag(bag)[TOPIC_STATE]['x1']))
        e_max, _ = tracking_error(bag, 2.0)
        e_end, _ = tracking_error(bag, 5.5)
        held_up = loop['on_time_fraction'] < PAPER.run.degraded_on_time
        print(f'attempt {n}: max |e| {e_max:.3g}, after 5.5 s {e_end:.3g}; on time {loop["on_time_fraction"]:.3f}')
        if (e_max < 0.05 and e_end < 1e-3) or not held_up:
            break
    assert e_max < 0.05, (e_max, loop['on_time_fraction'])
    assert e_end < 1e-3, (e_end, loop['on_time_fraction'])


def test_lockstep_run_with_a_stopped_controller_ends_as_stalled(tmp_path: Path, no_leaks: None,
                                                               runs: list) -> None:
    """SIGSTOP the controller of a lockstep run: simulated time waits for its command forever,
    so the launcher ends the run after --stall-timeout instead of its time limit (30 + 50 s
    per simulated second), and the stopped node still shuts down cleanly."""
    bag = tmp_path / 'bag'
    proc = start_run(bag, 60.0, '--mode', 'lockstep', '--stall-timeout', '2')
    runs.append(proc)
    wait_for_data(bag, proc)
    (pid,) = node_pids('arc_servo_ros.arc_controller', proc.pid)
    os.kill(pid, signal.SIGSTOP)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 1, err + out
    assert 'lockstep run stalled at t = ' in err and 'no progress for 2 s' in err, err
    # the launcher woke the stopped node to take its SIGINT (not SIGKILLed after 5 s)
    log = (bag / 'logs' / 'arc_controller.log').read_text()
    assert log.rstrip().splitlines()[-1].endswith('stopped (exit code 0)'), log[-500:]
    data = read_bag(bag)
    st = data[TOPIC_STATE]['t']                    # the bag was closed properly
    assert 0 < st.max() < 60.0
    assert data.custom_data['arc_servo.status'].startswith('interrupted: lockstep run stalled at t = ')
    # it stalled where the controller stopped: at the last state (progress comes every 0.1 s)
    t_stall = float(err.split('stalled at t = ')[1].split()[0])
    assert st.max() - 0.15 < t_stall <= st.max(), (t_stall, st.max())
