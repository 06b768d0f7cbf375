"""End-to-end: ``arc-servo run`` starts the graph as processes, records, stops, analyses."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from arc_servo.analysis.figures import FIGURE_NAMES
from arc_servo.bag import CONFIG_KEY, read_bag, read_with_mcap
from arc_servo.contract import contract
from arc_servo.scenario import load_scenario
from arc_servo.shm import clean_shm
from arc_servo.sim.result_bag import DIVERGENCE_KEY
from arc_servo_ros import launcher
from arc_servo_ros.common import FIFO_AT_START
from arc_servo_ros.params_file import COMPOSED_PROCESS
from arc_servo_ros.supervisor import fresh_domain_id

from .graph_procs import (
    ENV,
    NODE_MODULES,
    NODE_SCRIPTS,
    assert_commands_answer_states,
    command_lines,
    graph_processes,
    per_thread,
    start_run,
    stop_all,
    wait_for_data,
)

pytestmark = [pytest.mark.ros, pytest.mark.slow]


def _run(tmp_path: Path, mode: str, duration: float, prio: int) -> tuple[subprocess.CompletedProcess[str], Path]:
    bag = tmp_path / f'bag_{mode}'
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    proc = subprocess.run([sys.executable, '-m', 'arc_servo.cli', 'run', '--mode', mode, '--duration',
                           str(duration), '--bag', str(bag), '--quiet', '--rt-priority', str(prio)],
                          capture_output=True, text=True, env=env, timeout=300)
    return proc, bag


def _can_fifo() -> bool:
    return subprocess.run(['chrt', '-f', '1', 'true'], capture_output=True).returncode == 0


@pytest.mark.parametrize(('mode', 'duration', 'prio'), [('lockstep', 3.0, 0), ('realtime', 3.0, 0),
                                                        ('lockstep', 3.0, 50), ('realtime', 3.0, 50)])
def test_run_records_bag(tmp_path: Path, mode: str, duration: float, prio: int) -> None:
    """Every topic present with its samples, config in the metadata, readable by rosbags and mcap."""
    if prio and not _can_fifo():
        pytest.skip('SCHED_FIFO not permitted here (needs root or CAP_SYS_NICE)')
    before = graph_processes()
    proc, bag = _run(tmp_path, mode, duration, prio)
    assert proc.returncode == 0, proc.stderr + proc.stdout
    data = read_bag(bag)
    for topic, fields in contract(2, 2).items():
        assert topic in data.topics, topic
        assert data.topics[topic].fields == fields
    n_state = len(data['/servo/state'])
    assert np.all(np.diff(data['/servo/state'].sorted_by('t')['t']) > 0)
    if mode == 'lockstep':
        for topic in contract(2, 2):
            # the reference grid runs to t = duration inclusive: one sample more
            expected = 3001 if topic == '/servo/desired' else 3000
            assert len(data[topic]) == expected, topic
        assert data.message_counts['/clock'] == 3000
    else:
        # The plant ticks on a wall-clock timer: on this VM some cycles are missed, and the
        # run reports them; but at least half must run.
        assert n_state > 0.5 * duration / 1e-3
        assert_commands_answer_states(data)
        st = data['/servo/state']['t']
        assert 0.0 <= st[0] < 0.1 and st[-1] > duration - 0.1
    counts = read_with_mcap(bag)
    for topic in contract(2, 2):
        assert counts[topic] == len(data[topic])
    assert data.custom_data['arc_servo.recorder_lost'] == '0'     # no sequence gap on any topic
    assert data.custom_data['arc_servo.status'] == 'complete'
    assert (bag / 'logs' / 'recorder.log').is_file() and not list(tmp_path.glob('.arc_servo_logs.*'))
    # every node listened for the start stamp only once its own endpoints were matched
    for name in ('plant_sim', 'arc_controller', 'trajectory', 'recorder'):
        assert 'listening for the start stamp' in (bag / 'logs' / f'{name}.log').read_text(), name
    cfg = json.loads(data.custom_data[CONFIG_KEY])
    expected_cfg = load_scenario('paper').to_dict()
    expected_cfg['run']['duration'] = duration
    assert cfg == expected_cfg
    metrics = json.loads((bag / 'metrics.json').read_text())
    assert metrics['mode'] == mode and metrics['samples'] > 0
    assert metrics['status'] == 'complete'
    if mode == 'lockstep':        # no loop timing to judge (realtime: tests/core/analysis/test_degraded.py)
        assert metrics['degraded'] is False and metrics['degraded_reasons'] == []
    assert metrics['e_max_abs'] is not None and np.isfinite(metrics['e_max_abs'])
    if mode == 'lockstep':
        assert metrics['e_max_abs'] < 1e-3     # lockstep = offline: 3.7e-4 after 2 s
    if mode == 'realtime':
        loop = metrics['loop']
        assert 0.0 <= loop['on_time_fraction'] <= 1.0
        assert loop['latency']['median'] is not None and loop['latency']['median'] > 0
        assert loop['skipped_states'] == n_state - len(data['/servo/command'])
    for name in FIGURE_NAMES:
        assert (bag / name).is_file(), name
    # No process and no shared-memory segment outlives the run.
    assert graph_processes() <= before
    assert clean_shm().removed == 0


def test_a_parameter_the_node_does_not_declare_is_a_one_line_usage_error(tmp_path: Path) -> None:
    """The node refuses it at its start (exit code 2): the launcher says so in one line, exits 2, and the bag
    says why the run ended."""
    bag = tmp_path / 'bag'
    proc = subprocess.run([sys.executable, '-m', 'arc_servo.cli', 'run', '--mode', 'realtime', '--duration', '2',
                           '--bag', str(bag), '--quiet', '--no-figures', '--param', 'arc_controller.nope=1'],
                          capture_output=True, text=True, env=ENV, timeout=300)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.splitlines() == ["arc-servo run: arc_controller: parameter 'nope': not a parameter of "
                                        'arc_controller; unknown: nope']
    assert read_bag(bag).custom_data['arc_servo.status'].startswith(
        "interrupted: arc_controller: parameter 'nope': not a parameter of arc_controller")


def test_progress_is_a_line_per_second_when_stderr_is_no_terminal(tmp_path: Path) -> None:
    """In a log or a pipe the progress is one line a second, not one line rewritten with carriage returns."""
    proc = subprocess.run([sys.executable, '-m', 'arc_servo.cli', 'run', '--mode', 'realtime', '--duration', '2.5',
                           '--bag', str(tmp_path / 'bag'), '--no-figures'], capture_output=True, env=ENV, timeout=300)
    err = proc.stderr.decode()        # bytes: text mode would turn every \r into \n
    assert proc.returncode == 0, err
    assert '\r' not in err
    ticks = [line for line in err.split('\n') if line.startswith('[run] t = ')]
    assert len(ticks) >= 2 and all(line.endswith(' s)') for line in ticks), err


def test_a_loop_cpu_this_process_may_not_use_is_a_usage_error(tmp_path: Path) -> None:
    cpu = max(os.sched_getaffinity(0)) + 1
    proc = subprocess.run([sys.executable, '-m', 'arc_servo.cli', 'run', '--mode', 'lockstep', '--duration', '1',
                           '--bag', str(tmp_path / 'bag'), '--loop-cpu', str(cpu)], capture_output=True, text=True,
                          env=ENV, timeout=120)
    allowed = ', '.join(map(str, sorted(os.sched_getaffinity(0))))
    assert proc.returncode == 2
    assert proc.stderr.splitlines() == [f'arc-servo run: --loop-cpu {cpu}: not a CPU this process may use ({allowed})']
    assert not (tmp_path / 'bag').exists()                       # nothing started


def _sched(tid: int) -> tuple[int, int]:
    """(policy, priority) of a thread."""
    return os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority


@pytest.mark.parametrize('compose', [False, True], ids=['separate', 'composed'])
def test_rt_priority_puts_every_thread_of_each_node_at_its_level(tmp_path: Path, compose: bool) -> None:
    """--rt-priority 50: plant_sim, arc_controller and the trajectory (or their one --compose
    process) at FIFO 50 (the trajectory at the loop's level: supervisor.rt_levels), the recorder
    at 48, the monitor unchanged; every thread, the DDS threads too (taken when the start stamp
    comes by every thread there is, inherited by those made later; before it, while they
    discover each other, under normal scheduling). Realtime: no process pinned to a CPU."""
    if not _can_fifo():
        pytest.skip('SCHED_FIFO not permitted here (needs root or CAP_SYS_NICE)')
    bag = tmp_path / 'bag'
    proc = start_run(bag, 8.0, '--rt-priority', '50', *(['--compose'] if compose else []))
    modules = ('arc_servo_ros.compose', 'arc_servo_ros.recorder') if compose else NODE_MODULES
    loop = ('compose',) if compose else ('plant_sim', 'arc_controller', 'trajectory')
    try:
        deadline = time.monotonic() + 60
        while True:                          # as soon as every process has its DDS threads
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            seen_from = time.time()
            try:
                early = per_thread(proc.pid, _sched, modules)
                break
            except (AssertionError, ValueError, FileNotFoundError, ProcessLookupError):
                time.sleep(0.05)
        seen_until = time.time()
        wait_for_data(bag, proc)
        levels = per_thread(proc.pid, _sched, modules)
        cpus = per_thread(proc.pid, lambda t: frozenset(os.sched_getaffinity(t)), modules)
    finally:
        stop_all([proc])
    fifo, normal = os.SCHED_FIFO, {(os.SCHED_OTHER, 0)}
    # Each process took its level when its log says so (once, whatever number of nodes it
    # has): one seen at it early had said so by then, one seen under normal scheduling said
    # so afterwards; at least one was seen before t = 0 (the poll above ran during discovery).
    for name in (*loop, 'recorder'):
        log = bag / 'logs' / f'{COMPOSED_PROCESS if name == "compose" else name}.log'
        lines = [ln for ln in log.read_text().splitlines() if 'SCHED_FIFO' in ln]
        assert len(lines) == 1 and 'for the loop' in lines[0], (name, lines)
        took = float(lines[0].split('] [', 2)[1].split(']')[0])
        assert (took < seen_until) if early[name] != normal else (took > seen_from), \
            (name, early[name], took, seen_from)
    assert any(early[name] == normal for name in (*loop, 'recorder')), early
    assert levels == {**dict.fromkeys(loop, {(fifo, 50)}), 'recorder': {(fifo, 48)}, 'monitor': normal}
    everywhere = {frozenset(os.sched_getaffinity(0))}
    assert cpus == dict.fromkeys(levels, everywhere)
    assert json.loads(read_bag(bag).custom_data['arc_servo.graph'])['sched_policy'] == 'fifo'


def test_a_node_takes_its_fifo_level_at_t0_not_before(tmp_path: Path) -> None:
    """A node started as the launcher starts it under ``--rt-priority`` (common.FIFO_AT_START)
    waits for the stamp under normal scheduling, every thread, and puts every thread under its
    SCHED_FIFO level when the stamp comes (docs/node_graph.md, "Realtime priority")."""
    if not _can_fifo():
        pytest.skip('SCHED_FIFO not permitted here (needs root or CAP_SYS_NICE)')
    env = _private_domain()
    params, log = tmp_path / 'params.yaml', tmp_path / 'trajectory.log'
    made = _cli('params', '--scenario', 'paper', '--mode', 'realtime', '--duration', '3', '--bag',
                str(tmp_path / 'bag'), '--out', str(params), env=env)
    assert made.returncode == 0, made.stderr

    def policies() -> set[tuple[int, int]]:
        tids = os.listdir(f'/proc/{node.pid}/task')
        assert len(tids) > 3                  # Fast DDS's threads are up
        return {_sched(int(t)) for t in tids}

    with open(log, 'wb') as fh:                # listening at once: no partners to wait for
        node = subprocess.Popen([str(NODE_SCRIPTS / 'trajectory'), '--ros-args', '--params-file', str(params),
                                 '-p', "wait_matched:=''"], stdout=fh, stderr=subprocess.STDOUT,
                                env={**env, FIFO_AT_START: '7'})
    try:
        deadline = time.monotonic() + 60
        while len(os.listdir(f'/proc/{node.pid}/task')) <= 3:
            assert node.poll() is None and time.monotonic() < deadline, log.read_text()
            time.sleep(0.1)
        time.sleep(1.0)                        # discovery going on: what a FIFO start-up livelocked in
        before = policies()
        started = _cli('start', '--expect', '1', env=env)
        assert started.returncode == 0, started.stderr
        while b'SCHED_FIFO 7 for the loop' not in log.read_bytes():
            assert node.poll() is None and time.monotonic() < deadline, log.read_text()
            time.sleep(0.1)
        after = policies()
    finally:
        node.send_signal(signal.SIGINT)
        try:
            node.wait(30)
        except subprocess.TimeoutExpired:
            node.kill()
            node.wait()
    assert before == {(os.SCHED_OTHER, 0)}
    assert after == {(os.SCHED_FIFO, 7)}


@pytest.mark.parametrize(('loop_cpu', 'compose'), [('auto', False), ('1', False), ('auto', True)])
def test_lockstep_runs_the_loop_on_one_cpu_and_the_recorder_on_the_others(tmp_path: Path, loop_cpu: str,
                                                                          compose: bool) -> None:
    """Lockstep: plant_sim, arc_controller and trajectory (or their one --compose process) on one
    CPU (the first by default), the recorder and the monitor on the rest, every thread
    (supervisor.cpu_placement); by default every thread under SCHED_BATCH (supervisor.batch_scheduling)."""
    allowed = os.sched_getaffinity(0)
    if len(allowed) < 2 or (loop_cpu != 'auto' and int(loop_cpu) not in allowed):
        pytest.skip('needs two CPUs (0 and 1)')
    bag = tmp_path / 'bag'
    proc = start_run(bag, 60.0, '--mode', 'lockstep', '--loop-cpu', loop_cpu, *(['--compose'] if compose else []))
    modules = ('arc_servo_ros.compose', 'arc_servo_ros.recorder') if compose else NODE_MODULES
    try:
        wait_for_data(bag, proc)
        cpus = per_thread(proc.pid, lambda t: frozenset(os.sched_getaffinity(t)), modules)
        policies = per_thread(proc.pid, os.sched_getscheduler, modules)
    finally:
        stop_all([proc])
    loop = frozenset({min(allowed) if loop_cpu == 'auto' else int(loop_cpu)})
    rest = frozenset(allowed) - loop
    loop_nodes = ('compose',) if compose else ('plant_sim', 'arc_controller', 'trajectory')
    assert cpus == {**dict.fromkeys(loop_nodes, {loop}), 'recorder': {rest}, 'monitor': {rest}}
    assert policies == dict.fromkeys(cpus, {os.SCHED_BATCH})
    graph = json.loads(read_bag(bag).custom_data['arc_servo.graph'])
    assert (graph['loop_cpu'], graph['sched_policy']) == (min(loop), 'batch')


@pytest.mark.parametrize(('mode', 'sched_policy', 'policy', 'recorded'), [
    ('lockstep', 'normal', os.SCHED_OTHER, 'normal'),
    ('realtime', 'batch', os.SCHED_BATCH, 'batch'),
    ('realtime', 'auto', os.SCHED_OTHER, 'normal'),
])
def test_sched_policy_sets_the_policy_of_every_thread(tmp_path: Path, mode: str, sched_policy: str, policy: int,
                                                   recorded: str) -> None:
    """--sched-policy: every thread of every process under the policy it names (auto: SCHED_BATCH in
    lockstep only, above), and the bag says which."""
    bag = tmp_path / 'bag'
    proc = start_run(bag, 60.0 if mode == 'lockstep' else 8.0, '--mode', mode, '--sched-policy', sched_policy)
    try:
        wait_for_data(bag, proc)
        policies = per_thread(proc.pid, os.sched_getscheduler)
    finally:
        stop_all([proc])
    assert policies == dict.fromkeys(('plant_sim', 'arc_controller', 'trajectory', 'recorder', 'monitor'), {policy})
    assert json.loads(read_bag(bag).custom_data['arc_servo.graph'])['sched_policy'] == recorded


def test_an_unknown_sched_policy_is_a_usage_error_of_the_launcher(tmp_path: Path) -> None:
    """launch() called from Python (the CLI's choices never let one through): refused before anything starts."""
    with pytest.raises(launcher.UsageError,
                       match=r"^--sched-policy: unknown scheduling policy 'fifo'; choose from auto, normal, batch$"):
        launcher.launch(load_scenario('paper'), mode='lockstep', duration=1.0, bag=tmp_path / 'bag',
                        sched_policy='fifo')
    assert not (tmp_path / 'bag').exists()


def test_run_rejects_invalid_scenario(tmp_path: Path) -> None:
    """An invalid field stops the run before any node starts, naming the field."""
    bag = tmp_path / 'bag'
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    proc = subprocess.run([sys.executable, '-m', 'arc_servo.cli', 'run', '--mode', 'lockstep', '--duration',
                           '1', '--bag', str(bag), '--quiet', '--set', 'plant.substeps=0'],
                          capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 2
    assert 'plant.substeps' in proc.stderr


def test_run_refuses_existing_bag(tmp_path: Path) -> None:
    """An existing bag folder is never overwritten."""
    bag = tmp_path / 'bag'
    bag.mkdir()
    proc = subprocess.run([sys.executable, '-m', 'arc_servo.cli', 'run', '--bag', str(bag), '--quiet'],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert 'exists' in proc.stderr


def test_run_refuses_a_non_positive_stall_timeout(tmp_path: Path) -> None:
    bag = tmp_path / 'bag'
    proc = subprocess.run([sys.executable, '-m', 'arc_servo.cli', 'run', '--mode', 'lockstep', '--bag', str(bag),
                           '--quiet', '--stall-timeout', '0'], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert '--stall-timeout must be > 0 s' in proc.stderr
    rt = subprocess.run([sys.executable, '-m', 'arc_servo.cli', 'run', '--mode', 'realtime', '--bag', str(bag),
                         '--quiet', '--stall-timeout', '5'], capture_output=True, text=True, timeout=60)
    assert rt.returncode == 2 and 'lockstep runs only' in rt.stderr, rt.stderr


@pytest.mark.parametrize('sig', [signal.SIGKILL, signal.SIGSEGV], ids=['killed', 'crashed'])
def test_run_reports_killed_node(tmp_path: Path, sig: signal.Signals) -> None:
    """A node that dies mid-run makes ``arc-servo run`` exit non-zero, naming the node; one that
    crashes leaves its Python stacks in its log, which the error shows (the graph's fault handler)."""
    bag = tmp_path / 'bag'
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    before = graph_processes()
    proc = subprocess.Popen([sys.executable, '-m', 'arc_servo.cli', 'run', '--mode', 'realtime', '--duration',
                             '20', '--bag', str(bag), '--quiet', '--no-figures'],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    victim = None
    deadline = time.monotonic() + 60
    while victim is None and time.monotonic() < deadline:
        time.sleep(0.2)
        for pid, cmd in command_lines('arc_servo_ros.arc_controller').items():
            if cmd not in before:
                victim = pid
    assert victim is not None, 'controller process never appeared'
    time.sleep(3.0)                          # mid-run
    os.kill(victim, sig)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 1, err
    assert f'node arc_controller died (exit code {-sig})' in err
    log = (bag / 'logs' / 'arc_controller.log').read_text()
    # the error's tail of the log shows where each thread was (its header is further up)
    assert ('Fatal Python error: Segmentation fault' in log) is ('most recent call first' in log) \
        is ('arc_servo_ros/' in err) is (sig == signal.SIGSEGV), err
    assert graph_processes() <= before
    assert clean_shm().removed == 0          # the launcher already removed the dead node's segments


def test_run_stops_on_divergence(tmp_path: Path) -> None:
    """The literal (18) at T = 1 ms blows up (actuator unlimited): plant_sim stops the loop, the run exits 3."""
    bag = tmp_path / 'bag'
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    before = graph_processes()
    proc = subprocess.run([sys.executable, '-m', 'arc_servo.cli', 'run', '--mode', 'lockstep', '--duration', '2',
                           '--bag', str(bag), '--quiet', '--no-figures', '--set', 'controller.robust=remark1',
                           '--set', 'safety.u_limit=1e15'],
                          capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 3, proc.stderr          # the bag stands and is analysed
    assert 'DIVERGED' in proc.stdout and json.loads((bag / 'metrics.json').read_text())['diverged'] is True
    custom = read_bag(bag).custom_data
    assert custom['arc_servo.status'].startswith('diverged: plant_sim stopped the loop (exit code 3); t reached ')
    assert 'could not be computed' in json.loads(custom[DIVERGENCE_KEY])['diverged_reason']   # the bag says so
    assert graph_processes() <= before


def test_injected_stall_is_survived_and_reported(tmp_path: Path) -> None:
    """plant_sim stalls itself for 100 ms every second: the loop rides through, the metrics say so."""
    bag = tmp_path / 'bag'
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    proc = subprocess.run([sys.executable, '-m', 'arc_servo.cli', 'run', '--mode', 'realtime', '--duration', '4',
                           '--bag', str(bag), '--quiet', '--no-figures',
                           '--param', 'plant_sim.inject.stall_period=1.0',
                           '--param', 'plant_sim.inject.stall_duration=0.1'],
                          capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 0, proc.stderr
    m = json.loads((bag / 'metrics.json').read_text())
    assert m['loop']['stalls']['longest'] >= 0.1                # reported, not hidden
    assert m['loop']['stalls']['count'] >= 3
    # a drive's watchdog is a hardware timer: 20 ms into a 100 ms stall the safe command acts
    # (unless a late command, e.g. from a controller held up by a loaded machine, arrived in it)
    assert m['loop']['watchdog']['trips'] >= 1 and m['loop']['watchdog']['safe_time'] >= 0.08
    assert m['degraded'] is True and any('longest plant cycle' in r for r in m['degraded_reasons'])
    # During 100 ms with the command held the error grows to ~1e-2 (the plant does not
    # wait); afterwards the loop recovers: nothing runs away.
    assert m['e_max_abs'] is not None and m['e_max_abs'] < 0.1
    assert m['s_max_abs_window'] < 5.0


def _cli(*args: str, env: dict[str, str], timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, '-m', 'arc_servo.cli', *args], capture_output=True, text=True,
                          env=env, timeout=timeout)


def _private_domain() -> dict[str, str]:
    """The test's environment on a domain of its own: no other node can answer."""
    return dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', ROS_DOMAIN_ID=str(fresh_domain_id()))


def test_nodes_started_one_by_one_as_in_the_readme(tmp_path: Path) -> None:
    """The README's manual procedure: a params file, the four installed console scripts,
    ``arc-servo start``, SIGINT after plant_sim's "done" (the recorder last): a full bag."""
    env = _private_domain()
    bag, params = tmp_path / 'bag', tmp_path / 'params.yaml'
    made = _cli('params', '--scenario', 'paper', '--mode', 'realtime', '--duration', '3', '--bag', str(bag),
                '--out', str(params), env=env)
    assert made.returncode == 0, made.stderr
    nodes: dict[str, subprocess.Popen[bytes]] = {}
    logs = {name: tmp_path / f'{name}.log' for name in ('recorder', 'plant_sim', 'arc_controller', 'trajectory')}
    try:
        for name, log in logs.items():
            with open(log, 'wb') as fh:
                nodes[name] = subprocess.Popen([str(NODE_SCRIPTS / name), '--ros-args', '--params-file', str(params)],
                                               stdout=fh, stderr=subprocess.STDOUT, env=env)
        started = _cli('start', '--expect', '3', env=env)     # the recorder needs no start stamp
        assert started.returncode == 0, started.stderr
        assert '3 node(s) subscribed' in started.stdout
        deadline = time.monotonic() + 60
        while 'done after' not in logs['plant_sim'].read_text():
            assert time.monotonic() < deadline and all(p.poll() is None for p in nodes.values()), \
                {n: log.read_text()[-300:] for n, log in logs.items()}
            time.sleep(0.1)
        for name in ('plant_sim', 'arc_controller', 'trajectory', 'recorder'):     # the recorder last
            nodes[name].send_signal(signal.SIGINT)
            assert nodes[name].wait(30) == 0, logs[name].read_text()[-500:]
            assert logs[name].read_text().rstrip().endswith('stopped (exit code 0)'), name
    finally:
        if any(p.poll() is None for p in nodes.values()):
            for p in nodes.values():
                if p.poll() is None:
                    p.kill()
                    p.wait()
            clean_shm()                  # what the killed nodes left must not fail later tests
    data = read_bag(bag)
    n_state = len(data['/servo/state'])
    assert n_state > 0.5 * 3000
    assert_commands_answer_states(data)
    # the loop closed from t = 0 (the params file's wait_matched): the controller's first
    # command answers one of the first states, not one after a late match
    assert data['/servo/command'].sorted_by('t')['t_state'][0] < 0.2
    expected_cfg = load_scenario('paper').to_dict()
    expected_cfg['run']['duration'] = 3.0
    assert json.loads(data.custom_data[CONFIG_KEY]) == expected_cfg
    assert clean_shm().removed == 0
    analyzed = _cli('analyze', str(bag), '--no-figures', env=env)          # the README's last step
    assert analyzed.returncode == 0, analyzed.stderr
    m = json.loads((bag / 'metrics.json').read_text())
    assert 0.5 * n_state <= m['samples'] <= n_state      # the states a command answered
    assert m['loop']['on_time_fraction'] is not None     # the realtime loop statistics, from the bag alone


def test_hand_started_nodes_wait_for_their_loop_partners(tmp_path: Path) -> None:
    """With the params file's ``wait_matched``, plant_sim and trajectory started without the
    controller (and the recorder) do not listen for the stamp: ``arc-servo start`` gets no
    listener and publishes nothing; each node's log names the partner it waits for."""
    env = _private_domain()
    params = tmp_path / 'params.yaml'
    made = _cli('params', '--scenario', 'paper', '--mode', 'realtime', '--duration', '3', '--bag',
                str(tmp_path / 'bag'), '--out', str(params), env=env)
    assert made.returncode == 0, made.stderr
    logs = {name: tmp_path / f'{name}.log' for name in ('plant_sim', 'trajectory')}
    nodes = []
    try:
        for name, log in logs.items():
            with open(log, 'wb') as fh:
                nodes.append(subprocess.Popen([str(NODE_SCRIPTS / name), '--ros-args', '--params-file', str(params)],
                                              stdout=fh, stderr=subprocess.STDOUT, env=env))
        started = _cli('start', '--expect', '1', '--timeout', '4', env=env)
        assert started.returncode == 1 and 'only 0 of 1 node(s) listened' in started.stderr, started.stderr
    finally:
        for p in nodes:
            p.send_signal(signal.SIGINT)
        codes = [p.wait(30) for p in nodes]
    assert codes == [0, 0], {n: log.read_text()[-500:] for n, log in logs.items()}     # waiting is no fault
    assert '/servo/command reader: 0/1 writers' in logs['plant_sim'].read_text()
    assert '/servo/desired writer: 0/2 readers' in logs['trajectory'].read_text()


def test_start_without_listeners_fails() -> None:
    """Nobody on the domain: ``arc-servo start`` says so and exits 1 instead of printing a count."""
    env = _private_domain()
    quick = _cli('start', '--wait', '0.1', env=env)
    assert quick.returncode == 1 and 'no node got it' in quick.stderr, quick.stderr
    waited = _cli('start', '--expect', '2', '--timeout', '1', env=env)
    assert waited.returncode == 1 and 'only 0 of 2 node(s) listened within 1 s' in waited.stderr, waited.stderr
