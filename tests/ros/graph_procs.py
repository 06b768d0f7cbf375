"""Helpers of the tests that run the node graph as processes and disturb it from outside."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from arc_servo.bag import BagData, read_bag
from arc_servo.contract import TOPIC_COMMAND, TOPIC_STATE
from arc_servo.model.divergence import DivergenceRule
from arc_servo.runstatus import EXIT_DIVERGED
from arc_servo.scenario import load_scenario

ENV = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
PAPER = load_scenario('paper')
NODE_MODULES = ('arc_servo_ros.plant_sim', 'arc_servo_ros.arc_controller', 'arc_servo_ros.trajectory',
                'arc_servo_ros.recorder')


NODE_SCRIPTS = Path(__file__).resolve().parents[2] / 'ros2_ws' / 'install' / 'arc_servo_ros' / 'lib' / 'arc_servo_ros'
"""The workspace's installed console scripts of the nodes (the README's ``$L``)."""


def parent_pid(pid: int | str) -> int:
    """The parent of process ``pid`` (``/proc/<pid>/stat``; OSError when it is gone)."""
    return int(Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()[1])


def children(parent: int) -> list[int]:
    """PIDs of the processes ``parent`` started."""
    out = []
    for pid in filter(str.isdigit, os.listdir('/proc')):
        try:
            if parent_pid(pid) == parent:
                out.append(int(pid))
        except (OSError, IndexError, ValueError):
            continue
    return out


def node_pids(module: str, parent: int | None = None) -> list[int]:
    """PIDs of the processes running ``python -m module`` (children of ``parent`` if given)."""
    out = []
    for pid in children(parent) if parent is not None else map(int, filter(str.isdigit, os.listdir('/proc'))):
        try:
            argv = Path(f'/proc/{pid}/cmdline').read_bytes().split(b'\0')
        except OSError:
            continue
        if b'-m' in argv and module.encode() in argv:
            out.append(pid)
    return out


def per_thread(parent: int, what: Callable[[int], object],
               modules: Sequence[str] = NODE_MODULES) -> dict[str, set[object]]:
    """Process name (``modules`` and the monitor, children of ``parent``) -> ``what(tid)`` over its threads.

    Raises:
        AssertionError: A process is not there, or has not started Fast DDS's threads yet.
    """
    seen = {}
    for module in (*modules, 'arc_servo_ros.monitor'):
        (pid,) = node_pids(module, parent)
        tids = [int(t) for t in os.listdir(f'/proc/{pid}/task')]
        assert len(tids) > 3, module          # the main thread and Fast DDS's
        seen[module.rsplit('.', 1)[1]] = {what(t) for t in tids}
    return seen


def command_lines(*needles: str) -> dict[int, str]:
    """pid -> command line (NULs as spaces) of the processes whose command line contains one of ``needles``."""
    out = {}
    for pid in filter(str.isdigit, os.listdir('/proc')):
        try:
            cmd = Path(f'/proc/{pid}/cmdline').read_bytes().replace(b'\0', b' ').decode()
        except OSError:
            continue
        if any(n in cmd for n in needles):
            out[int(pid)] = cmd
    return out


def graph_processes() -> set[str]:
    """Command lines of the node processes running now (a run must leave none behind)."""
    return set(command_lines(*NODE_MODULES).values())


def raised_divergence_limits(factor: float = 10.0) -> list[str]:
    """``--set`` arguments for a run whose disturbance is the test's own doing (a pause, injected
    stalls) and whose subject is not the tracking: the divergence limits of the paper scenario
    (docs/deviations.md row 27: e, x and the saturation time) ``factor`` times the derived ones.

    Args:
        factor: How far above the derived limits.

    Returns:
        The arguments, for ``arc-servo run``.
    """
    rule = DivergenceRule.from_config(PAPER.to_dict())
    return ['--set', f'run.diverged_e_max={factor * rule.e_max!r}',
            '--set', f'run.diverged_x_max={[factor * x for x in rule.x_max]!r}',
            '--set', f'run.diverged_saturation_time={factor * rule.saturation_time!r}']


def start_run(bag: Path, duration: float, *extra: str) -> subprocess.Popen[str]:
    """``arc-servo run`` (realtime unless ``extra`` says otherwise) in the background."""
    return subprocess.Popen([sys.executable, '-m', 'arc_servo.cli', 'run', '--duration', str(duration),
                             '--bag', str(bag), '--quiet', '--no-figures', *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)


def wait_for_data(bag: Path, proc: subprocess.Popen[str], min_bytes: int = 200_000) -> None:
    """Until the loop has recorded for a while (t > 0): the bag's MCAP file grows."""
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        files = list(bag.glob('*.mcap')) if bag.is_dir() else []
        if files and files[0].stat().st_size > min_bytes:
            return
        time.sleep(0.05)
    raise AssertionError('the run never started recording')


def stop_all(procs: list[subprocess.Popen[str]]) -> None:
    """SIGINT what still runs (a failed assertion), then SIGKILL what does not stop."""
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
            try:
                p.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.communicate()


def tracking_error(bag: Path, after: float, before: float = np.inf, q: float | None = None) -> tuple[float, float]:
    """max (or the q-quantile) and RMS of |x1 − y_d| (paper trajectory) over after ≤ t < before."""
    st = read_bag(bag)[TOPIC_STATE].sorted_by('t')
    t = st['t']
    sel = (t >= after) & (t < before)
    e = st['x1'][sel] - np.array([PAPER.trajectory.derivatives(tt, 0)[0] for tt in t[sel]])
    a = np.abs(e)
    return float(np.max(a) if q is None else np.quantile(a, q)), float(np.sqrt(np.mean(e * e)))


def tracks_within(attempt: Callable[[int], tuple[Path, dict[str, Any]]], after: float, bound: float) -> float:
    """The slow tracking tests' policy: max |x1 − y_d| after ``after`` s must stay under ``bound``.

    A run that misses it while its metrics say the machine degraded it (``degraded``: a VM
    stall, a late match at the start) does not stand for the loop and is run once more; the
    second must meet it. A run that kept its timing and misses it fails. A run the divergence
    rule ended (exit 3, :func:`diverged_run`) is a miss like any other (CI, 2026-12-17: a
    ros2_control run at on time 0.21 diverged at t = 3.6 s and failed on its exit code alone).

    Args:
        attempt: Runs attempt 1 or 2 (checking its record unless it diverged) and returns its
            bag and metrics.
        after: Start of the tracking window (s).
        bound: The bound on max |e|.

    Returns:
        The max |e| of the run that counted.
    """
    for n in (1, 2):
        bag, m = attempt(n)
        e_max, rms = tracking_error(bag, after)
        e_max = math.inf if m['diverged'] else e_max
        print(f'attempt {n}: max |e| {e_max:.3g}, rms {rms:.3g} after {after:g} s; diverged: {m["diverged"]}')
        if e_max < bound or not m['degraded']:
            break
    assert e_max < bound, (e_max, m.get('diverged_reason'), m['degraded_reasons'])
    return e_max


def diverged_run(run: subprocess.CompletedProcess[str] | subprocess.Popen[str], bag: Path) -> dict[str, Any] | None:
    """The metrics of a run the divergence rule ended (exit 3: its bag stands, short), else None.

    For :func:`tracks_within`'s attempts: such a run has no full record to check and is
    judged as a miss.

    Args:
        run: The finished ``arc-servo run``.
        bag: Its bag.

    Returns:
        Its metrics.json, or None if it did not exit 3.
    """
    if run.returncode != EXIT_DIVERGED:
        return None
    m = json.loads((bag / 'metrics.json').read_text())
    assert m['diverged'] is True, m
    return m


def assert_commands_answer_states(data: BagData, min_fraction: float = 0.5) -> float:
    """The realtime loop's invariant under keep-last-1 readers; returns the answered fraction.

    A realtime controller answers the newest state it holds: one that falls behind, or that
    gets two states in one burst (a stalled process, a serial link), skips the older state
    instead of answering it late. So not every state gets a command (a loaded CI run: 76 %
    with plant_sim, 78 % through the serial link; a quiet machine: 94-97 %). What must hold:
    each command answers a state the plant sent, newer than the one before, and the loop
    stays alive. How well it tracks is each test's own tracking bound.

    Args:
        data: The run's bag.
        min_fraction: Commands per state at least (the loop is alive).

    Returns:
        Commands per state.
    """
    cmd = data[TOPIC_COMMAND].sorted_by('t')
    states = data[TOPIC_STATE]['t']
    assert np.all(np.isin(cmd['t_state'], states)), 'a command answers a state the plant never sent'
    assert np.all(np.diff(cmd['t_state']) > 0), 'a command answers an older state than the one before'
    fraction = len(cmd) / len(states)
    assert fraction >= min_fraction, fraction
    return fraction
