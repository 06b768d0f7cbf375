"""``arc-servo run``: start the node graph as separate processes, record, stop, analyse.

There is no ``launch`` package on this platform, so the project launches itself:

1. writes one ``--params-file`` for all nodes from the scenario;
2. gives the run a fresh ROS_DOMAIN_ID and loopback-only discovery, for every process;
3. starts plant_sim, arc_controller, trajectory and recorder, each in its own process;
4. waits until every publisher/subscriber pair of the graph is matched, then publishes
   the latched start stamp (t = 0 of the experiment) so that no first sample is lost;
5. shows progress until plant_sim announces the end of the run (4 and 5 run in a
   short-lived monitor process, so the launcher itself maps no DDS shared memory);
6. stops the loop nodes, then the recorder, with SIGINT, and waits for the bag to close;
7. exits non-zero naming the node if any died; else writes metrics.json and the figures
   into the bag folder.
"""

from __future__ import annotations

import ctypes
import inspect
import json
import math
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import yaml

from arc_servo.contract import (TOPIC_CLOCK, TOPIC_COMMAND, TOPIC_DESIRED, TOPIC_DIAGNOSTICS, TOPIC_PLANT_TIMING,
                                TOPIC_STATE, TOPIC_TRUTH)
from arc_servo.scenario import Scenario
from arc_servo.shm import CKPT_PREFIX

from .common import TOPIC_DONE, TOPIC_PROGRESS, TOPIC_RECORDER_PROGRESS, TOPIC_START, flatten, ros_env_defaults

PLANTS = {'sim': 'arc_servo_ros.plant_sim', 'driver': 'arc_servo_ros.servo_driver'}
"""``--plant`` choice -> module of the plant-side node (its node name is the module's)."""
MAX_RESTARTS = 5
"""Respawns allowed per node and run (a node that keeps dying ends the run)."""
LOCKSTEP_STALL = 30.0
"""Lockstep: default wall seconds without a progress message (every 100 steps) before the
run is declared stalled, instead of waiting out the whole time limit (``stall_timeout``)."""


def plant_node(plant: str) -> str:
    """Node name of a ``--plant`` choice (``plant_sim``, ``servo_driver``)."""
    return PLANTS[plant].rsplit('.', 1)[1]


class LaunchError(Exception):
    """The graph could not be started or a node died; the message names the node."""


class UsageError(LaunchError):
    """The arguments cannot make a run (nothing was started); the message says which."""


def node_parameters(sc: Scenario, mode: str, duration: float, bag: Path, source: str,
                    extra: dict[str, Any] | None = None, plant: str = 'sim',
                    port: str | None = None) -> dict[str, dict[str, Any]]:
    """ROS parameters of each node for a scenario (the content of the params file).

    Args:
        sc: Scenario.
        mode: ``realtime`` or ``lockstep``.
        duration: Seconds.
        bag: Bag folder for the recorder.
        source: Stored in the bag's custom_data.
        extra: Additional run information stored with the configuration.
        plant: ``sim`` (plant_sim) or ``driver`` (servo_driver on ``port``).
        port: Serial device of the drive (``driver``).

    Returns:
        node name -> parameters.
    """
    d = sc.to_dict()
    d['run']['duration'] = duration
    common = {'mode': mode, 'period': sc.period, 'duration': duration,
              'use_sim_time': False}
    traj = {f'trajectory.{k}': v for k, v in d['trajectory'].items()}
    out = {
        'plant_sim': {**common, **flatten(d['plant'], 'plant'), **flatten(d['sensor'], 'sensor'),
                      **flatten(d['safety'], 'safety'),
                      'state_subscribers': 2,
                      'recorder_lag': 0.5 if mode == 'lockstep' else 0.0},
        'arc_controller': {**common, 'plant.order': d['plant']['order'],
                           'plant.regressors': d['plant']['regressors'],
                           **flatten(d['bounds'], 'bounds'), **flatten(d['controller'], 'controller'),
                           **{k: v for sec in ('pid', 'inverse') if sec in d
                              for k, v in flatten(d[sec], sec).items()}},
        'trajectory': {**common, 'order': d['plant']['order'], **traj},
        'recorder': {'bag': str(bag), 'config_json': json.dumps(d, sort_keys=True),
                     'graph_json': json.dumps({'mode': mode, **(extra or {})}, sort_keys=True),
                     'source': source, 'use_sim_time': False},
    }
    if plant == 'driver':
        from .servo_driver import LINK_DEFAULTS  # noqa: PLC0415 - only for a drive

        # A drive has no ground truth: no truth topic, and the recorder's progress
        # (flow control, end of run) does not wait for one.
        del out['plant_sim']
        out = {'servo_driver': {**common, 'plant.order': d['plant']['order'], **flatten(d['safety'], 'safety'),
                                'port': str(port or ''), **LINK_DEFAULTS}, **out}
        out['recorder']['progress_topics'] = [TOPIC_STATE, TOPIC_COMMAND, TOPIC_DIAGNOSTICS]
    return out


def write_params_file(params: dict[str, dict[str, Any]], path: Path) -> None:
    """Write a ROS 2 params file (``node: {ros__parameters: …}``)."""
    doc = {name: {'ros__parameters': p} for name, p in params.items()}
    path.write_text(yaml.dump(doc, Dumper=_NoAliasDumper, sort_keys=False))


class _NoAliasDumper(yaml.SafeDumper):
    """rcl's params parser rejects YAML anchors/aliases, which shared lists would produce."""

    def ignore_aliases(self, data: Any) -> bool:
        return True


def fresh_domain_id() -> int:
    """A ROS_DOMAIN_ID for this run, different from the caller's (1–101 work with Fast DDS)."""
    current = os.environ.get('ROS_DOMAIN_ID')
    while True:
        d = random.SystemRandom().randint(1, 101)
        if str(d) != current:
            return d


def graph_env(domain: int) -> dict[str, str]:
    """Environment of every process of the graph: own domain, loopback-only discovery, and
    the project's Fast DDS profile (50 ms heartbeats) unless the caller set one."""
    env = dict(os.environ)
    env['ROS_DOMAIN_ID'] = str(domain)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'     # forced: the graph never leaves loopback
    env.pop('ROS_LOCALHOST_ONLY', None)
    ros_env_defaults(env)
    env['PYTHONUNBUFFERED'] = '1'
    return env


def expected_endpoints(mode: str, plant: str = 'sim') -> dict[str, tuple[int, int]]:
    """topic -> (publishers, subscribers) the graph must show before t = 0."""
    exp = {TOPIC_STATE: (1, 2), TOPIC_COMMAND: (1, 2), TOPIC_DESIRED: (1, 2),
           TOPIC_DIAGNOSTICS: (1, 1), TOPIC_TRUTH: (1, 1) if plant == 'sim' else (0, 1),
           TOPIC_PLANT_TIMING: (1, 1), TOPIC_START: (1, 3)}
    if mode == 'lockstep':
        exp[TOPIC_CLOCK] = (1, 1)
    return exp


@dataclass
class Proc:
    """A node process and its log."""

    name: str
    popen: subprocess.Popen[bytes]
    log: Path

    def tail(self, lines: int = 15) -> str:
        """Last lines of the node's output."""
        try:
            return '\n'.join(self.log.read_text(errors='replace').splitlines()[-lines:])
        except OSError:
            return ''


@dataclass
class RunResult:
    """What a launch produced."""

    bag: Path
    exit_codes: dict[str, int | None] = field(default_factory=dict)
    wall_time: float = 0.0
    domain: int = 0
    restarts: dict[str, int] = field(default_factory=dict)


def launch(sc: Scenario, *, mode: str, duration: float, bag: Path, plant: str = 'sim',
           progress: bool = True, timeout: float = 30.0, rt_priority: int = 0,
           node_params: dict[str, dict[str, Any]] | None = None, port: str | None = None,
           respawn: Sequence[str] = (), domain: int | None = None,
           stall_timeout: float | None = None) -> RunResult:
    """Run the node graph once and record it.

    The ROS side of the launcher (waiting for the graph, the start stamp, progress, the end
    of the run) runs in a short-lived monitor process (:func:`monitor`): this process is no
    DDS participant, maps no shared-memory segment, and can therefore remove those a
    killed node leaves behind.

    Args:
        sc: Scenario.
        mode: ``realtime`` or ``lockstep``.
        duration: Experiment seconds.
        bag: Bag folder to create (must not exist).
        plant: Plant-side node: ``sim`` (plant_sim) or ``driver`` (servo_driver, realtime only).
        progress: Print progress to stderr.
        timeout: Seconds allowed for discovery.
        rt_priority: If > 0, run plant and controller under SCHED_FIFO at this priority
            (trajectory one below), as a servo loop would be; needs root or CAP_SYS_NICE.
        node_params: Extra parameters per node (``{'arc_controller': {'trigger': 'timer'}}``);
            the node checks them like any other.
        port: Serial device of the drive (``plant='driver'``).
        respawn: Nodes restarted when they die (as launch_ros' ``respawn=True``); each
            restart is counted in ``RunResult.restarts`` and logged. Other nodes that die
            end the run with an error.
        domain: ROS_DOMAIN_ID of the graph (default: a fresh one, different from the
            caller's), e.g. to attach your own nodes.
        stall_timeout: Lockstep only: wall seconds without progress before the run is
            ended as stalled (a step whose command never comes holds simulated time
            forever); default :data:`LOCKSTEP_STALL`.

    Returns:
        Where the bag is, with exit codes.

    Raises:
        UsageError: The arguments cannot make a run (before anything starts).
        LaunchError: A node died, discovery timed out, a node did not stop, or the
            realtime priority could not be set.
    """
    if plant not in PLANTS:
        raise UsageError(f'unknown plant {plant!r}; choose from {", ".join(PLANTS)}')
    if plant == 'driver' and mode != 'realtime':
        raise UsageError('--plant driver runs in realtime mode only (a drive does not follow simulated time)')
    if plant == 'driver' and not port:
        raise UsageError('--plant driver needs --port (the drive\'s serial device, e.g. the link of '
                          '`arc-servo device`)')
    pnode = plant_node(plant)
    names = (pnode, 'arc_controller', 'trajectory', 'recorder')
    bad = sorted(set(respawn) - set(names))
    if bad:
        raise UsageError(f'--respawn: unknown node {bad[0]!r}; nodes: {", ".join(names)}')
    if 'recorder' in respawn:
        raise UsageError('--respawn recorder: a new recorder cannot continue the bag; repair it '
                          'with `arc-servo bag repair` after the run')
    if respawn and mode != 'realtime':
        raise UsageError('--respawn works in realtime mode only (in lockstep a restarted node '
                          'cannot rejoin the simulated clock)')
    if stall_timeout is not None and mode != 'lockstep':
        raise UsageError('--stall-timeout applies to lockstep runs only (realtime runs end on the wall clock)')
    stall_timeout = LOCKSTEP_STALL if stall_timeout is None else stall_timeout
    if not stall_timeout > 0:
        raise UsageError(f'--stall-timeout must be > 0 s, got {stall_timeout}')
    if bag.exists():
        raise UsageError(f'{bag} exists already; choose another --bag')
    domain = fresh_domain_id() if domain is None else domain
    env = graph_env(domain)
    params = node_parameters(sc, mode, duration, bag, 'node_graph',
                             {'plant': plant, 'domain_id': domain, 'rt_priority': rt_priority,
                              'node_params': node_params or {}, **({'port': port} if port else {})},
                             plant=plant, port=port)
    for node, extra in (node_params or {}).items():
        if node not in params:
            raise UsageError(f'--param: unknown node {node!r}; nodes: {", ".join(params)}')
        params[node].update(extra)
    bag.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix='arc_servo_run_'))
    params_file = work / 'params.yaml'
    # A respawned controller resumes from its predecessor's checkpoint (this run's only),
    # kept in memory (tmpfs): on a disk, the rename that makes each write atomic can block
    # the controller for 100+ ms in ext4's writeback (seen here as watchdog trips).
    shm = Path('/dev/shm')
    ckpt = Path(tempfile.mkdtemp(prefix=f'{CKPT_PREFIX}{os.getpid()}_', dir=shm if shm.is_dir() else None))
    params['arc_controller'].setdefault('resume_file', str(ckpt / 'arc_controller_estimates.json'))
    write_params_file(params, params_file)
    modules = {pnode: PLANTS[plant], 'arc_controller': 'arc_servo_ros.arc_controller',
               'trajectory': 'arc_servo_ros.trajectory', 'recorder': 'arc_servo_ros.recorder'}
    procs: dict[str, Proc] = {}
    result = RunResult(bag, domain=domain)
    mon = None
    failed = ''
    try:
        levels = _rt_levels(rt_priority, pnode)

        def start(name: str) -> None:
            log = work / f'{name}.log'
            with open(log, 'ab') as fh:
                cmd = [sys.executable, '-m', modules[name], '--ros-args', '--params-file', str(params_file),
                       '-r', f'__node:={name}']
                try:
                    popen = subprocess.Popen(cmd, env=env, stdout=fh, stderr=subprocess.STDOUT,
                                             start_new_session=True, preexec_fn=_preexec(levels.get(name)))
                except subprocess.SubprocessError as exc:
                    raise LaunchError(f'cannot start {name} under SCHED_FIFO priority {levels.get(name)} '
                                      f'({exc}; needs root or CAP_SYS_NICE): run without --rt-priority') from None
            procs[name] = Proc(name, popen, log)

        for name in modules:
            start(name)
        mon = _start_monitor(env, mode=mode, duration=duration, timeout=timeout, progress=progress,
                             endpoints=expected_endpoints(mode, plant), stall=stall_timeout)
        while mon.poll() is None:
            for p in list(procs.values()):
                rc = p.popen.poll()
                if rc is None:
                    continue
                # a crash (signal, or an unexpected code) is respawned; a node that stopped
                # for a reason (2: bad parameters, 3: the loop diverged) is not
                if p.name in respawn and rc not in (0, 2, 3) and result.restarts.get(p.name, 0) < MAX_RESTARTS:
                    result.restarts[p.name] = result.restarts.get(p.name, 0) + 1
                    _say(progress, f'\n[run] {p.name} died (exit code {rc}); respawning '
                                   f'(restart {result.restarts[p.name]})')
                    start(p.name)
                    continue
                raise LaunchError(f'node {p.name} died (exit code {rc}) before the run ended:\n'
                                  f'{p.tail()}')
            time.sleep(0.05)
        out = mon.stdout.read().decode() if mon.stdout else ''
        if mon.returncode != 0:       # reported with the nodes' logs once they are stopped
            failed = out.strip() or f'monitor exited with code {mon.returncode}'
        else:
            result.wall_time = float(json.loads(out.strip().splitlines()[-1])['wall_time'])
    finally:
        if mon is not None and mon.poll() is None:
            mon.kill()
            mon.wait()
        # Loop nodes first, then the recorder, so it can drain what they sent last.
        for name in names:
            if name in procs:
                result.exit_codes[name] = _stop(procs[name], 15.0 if name == 'recorder' else 5.0)
        tails = {name: p.tail() for name, p in procs.items()}
        if bag.is_dir():
            logs = bag / 'logs'
            logs.mkdir(exist_ok=True)
            for p in procs.values():
                if p.log.exists():
                    (logs / p.log.name).write_bytes(p.log.read_bytes())
        shutil.rmtree(work, ignore_errors=True)
        shutil.rmtree(ckpt, ignore_errors=True)
    if failed:
        detail = '\n'.join(f'--- {k}:\n{tails[k]}' for k in tails)
        raise LaunchError(f'{failed}\nlast log lines of the nodes:\n{detail}')
    bad = {k: v for k, v in result.exit_codes.items() if v != 0}
    if bad:
        detail = '\n'.join(f'--- {k} (exit {v}):\n{tails[k]}' for k, v in bad.items())
        raise LaunchError(f'node(s) {", ".join(bad)} exited abnormally:\n{detail}')
    return result


def _rt_levels(prio: int, plant: str = 'plant_sim') -> dict[str, int]:
    """SCHED_FIFO level of each node for ``--rt-priority prio`` (empty: normal scheduling).

    The recorder gets a FIFO level too, below the loop's: at normal priority the FIFO loop
    starves it for seconds on two cores and its queues overflow (seen: the first 2 s of a
    realtime run missing). In lockstep mode it is the bottleneck anyway (the plant waits
    for it, see ``recorder_lag``).
    """
    if prio <= 0:
        return {}
    return {plant: prio, 'arc_controller': prio, 'trajectory': max(prio - 1, 1),
            'recorder': max(prio - 2, 1)}


_PRCTL = ctypes.CDLL(None, use_errno=True).prctl   # resolved here: no dlopen after fork


def _preexec(level: int | None) -> Any:
    """A ``preexec_fn`` for a node process.

    It asks the kernel to send the node SIGTERM when the launcher dies
    (PR_SET_PDEATHSIG), so that a killed launcher does not leave a graph running. With a
    level, it also puts the child under SCHED_FIFO before it execs, so that every thread
    it ever starts (DDS, executor) inherits the policy.
    """
    parent = os.getpid()

    def preexec() -> None:
        _PRCTL(1, signal.SIGTERM, 0, 0, 0)               # PR_SET_PDEATHSIG
        if os.getppid() != parent:                        # the launcher died before that call
            os._exit(1)
        if level is not None:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(level))
    return preexec


def monitor(mode: str, duration: float, timeout: float, progress: bool,
            endpoints: dict[str, tuple[int, int]] | None = None, stall: float = LOCKSTEP_STALL,
            t_end: float | None = None, wall_limit: float | None = None, label: str = 'run') -> int:
    """The launcher's ROS side, in a process of its own (``python -m arc_servo_ros.launcher monitor``).

    Waits until every publisher/subscriber pair of the graph is matched, publishes the
    latched start stamp, shows progress, and returns when plant_sim reports the end of the
    run. Prints ``{"wall_time": …}`` on stdout, or an error message.

    Args:
        mode: ``realtime`` or ``lockstep``.
        duration: Experiment seconds the run covers.
        timeout: Seconds allowed for discovery.
        progress: Print progress to stderr.
        endpoints: Topic -> (publishers, subscribers) to wait for (default: the run's graph).
        stall: Lockstep: wall seconds without progress before the run is ended as stalled.
        t_end: The experiment t at which the run ends, shown with the progress t (default
            ``duration``; a replay from ``--start`` ends later).
        wall_limit: Wall seconds allowed for the run (default: ``duration`` + 15 s in
            realtime, 30 s + 50 per experiment second in lockstep).
        label: Prefix of the progress lines (``run``, ``replay``).

    Returns:
        0 on success, 4 if discovery timed out, 5 if the run did not finish in time.
    """
    import rclpy
    from std_msgs.msg import Float64, Int64

    from .common import QOS_CONTROL, QOS_LATCHED

    rclpy.init(args=['--ros-args', '--disable-rosout-logs'])
    node = rclpy.create_node('arc_servo_launcher')
    try:
        start_pub = node.create_publisher(Int64, TOPIC_START, QOS_LATCHED)
        t_end = duration if t_end is None else t_end
        state = {'done': False, 't': t_end - duration, 'rec': -1.0}    # t: the newest progress
        node.create_subscription(Int64, TOPIC_DONE, lambda m: state.update(done=True), QOS_LATCHED)
        node.create_subscription(Float64, TOPIC_PROGRESS, lambda m: state.update(t=m.data), QOS_CONTROL)
        node.create_subscription(Float64, TOPIC_RECORDER_PROGRESS, lambda m: state.update(rec=m.data),
                                 QOS_CONTROL)
        # Wait for every publisher/subscriber pair (discovery here can take 2–3 s).
        deadline = time.monotonic() + timeout
        exp = expected_endpoints(mode) if endpoints is None else endpoints
        while True:
            missing = [f'{t} (pub {node.count_publishers(t)}/{np_}, sub {node.count_subscribers(t)}/{ns})'
                       for t, (np_, ns) in exp.items()
                       if node.count_publishers(t) < np_ or node.count_subscribers(t) < ns]
            if not missing:
                break
            if time.monotonic() > deadline:
                print('graph not matched after {:.0f} s: {}'.format(timeout, '; '.join(missing)), flush=True)
                return 4
            rclpy.spin_once(node, timeout_sec=0.05)
        settle = time.monotonic() + 0.5          # the peers' own matching completes too
        while time.monotonic() < settle:
            rclpy.spin_once(node, timeout_sec=0.05)
        t0 = node.get_clock().now().nanoseconds + (int(0.3e9) if mode == 'realtime' else 0)
        start_pub.publish(Int64(data=t0))
        domain = os.environ.get('ROS_DOMAIN_ID')
        _say(progress, f'[{label}] graph matched on ROS_DOMAIN_ID={domain}; t = {t_end - duration:g} '
                       f'({mode}, {duration:g} s)')
        t_start = time.monotonic()
        limit = wall_limit if wall_limit is not None else (
            duration + 15.0 if mode == 'realtime' else 30.0 + 50.0 * duration)
        last_print = 0.0
        moved_t, moved_at = state['t'], t_start
        while not state['done']:
            rclpy.spin_once(node, timeout_sec=0.05)
            now = time.monotonic()
            if now - t_start > limit:
                print(f'run did not finish within {limit:.0f} s (the plant-side node never reported done)', flush=True)
                return 5
            if state['t'] != moved_t:
                moved_t, moved_at = state['t'], now
            elif mode == 'lockstep' and now - moved_at > stall:
                # simulated time waits for every command: one that never comes stops the run
                print(f'lockstep run stalled at t = {moved_t:.3f} s: no progress for {stall:g} s '
                      '(a step whose command never came; see the nodes\' logs)', flush=True)
                return 5
            if progress and now - last_print >= 1.0:
                last_print = now
                _say(progress, f'[{label}] t = {state["t"]:6.2f} / {t_end:.2f} s   '
                               f'(wall {now - t_start:5.1f} s)', end='\r')
        wall = time.monotonic() - t_start
        _say(progress, '')
        # The writers must outlive the delivery of their last samples: a stopped process
        # takes its unsent history with it. So wait until the recorder holds every loop
        # topic up to the plant's last step (the final progress precedes done).
        if node.count_publishers(TOPIC_RECORDER_PROGRESS):
            settle = time.monotonic() + 0.2
            while time.monotonic() < settle:
                rclpy.spin_once(node, timeout_sec=0.02)
            deadline = time.monotonic() + 20.0
            moved_rec, moved_at = state['rec'], time.monotonic()
            while state['rec'] < state['t'] - 1e-9 and time.monotonic() < deadline:
                rclpy.spin_once(node, timeout_sec=0.05)
                if state['rec'] != moved_rec:
                    moved_rec, moved_at = state['rec'], time.monotonic()
                elif mode == 'realtime' and time.monotonic() - moved_at > 1.0:
                    # Realtime loop readers are best effort: the controller may never answer
                    # the last state (lost, or skipped), so its topics need not reach the
                    # plant's last t; a recorder at normal pace has all the rest within 1 s.
                    break
            if state['rec'] < state['t'] - (0.05 if mode == 'realtime' else 1e-9):
                print(f'warning: the recorder holds data up to t = {state["rec"]:.3f} s only '
                      f'(plant reached {state["t"]:.3f} s)', file=sys.stderr, flush=True)
        print(json.dumps({'wall_time': wall}), flush=True)
        return 0
    finally:
        node.destroy_node()
        rclpy.shutdown()


def publish_start(delay: float, linger: float, expect: int = 0, timeout: float = 30.0) -> tuple[bool, int]:
    """Publish the latched start stamp from a short-lived node (``arc-servo start``).

    Args:
        delay: t = 0 lies this many seconds after now (counted from the publish).
        linger: Seconds to keep the node alive so late joiners get the latched stamp.
        expect: Publish only once this many nodes subscribe to /servo/start (discovery
            here can take 2–3 s); 0: after 1 s of discovery, whoever is there.
        timeout: Seconds to wait for ``expect`` subscribers.

    Returns:
        (published, subscribers): whether the stamp went out (not when fewer than
        ``expect`` nodes listened within ``timeout``), and how many listened then.
    """
    import rclpy
    from std_msgs.msg import Int64

    from .common import QOS_LATCHED

    ros_env_defaults(os.environ)
    rclpy.init(args=['--ros-args', '--disable-rosout-logs'])
    try:
        node = rclpy.create_node('arc_servo_start')
        pub = node.create_publisher(Int64, TOPIC_START, QOS_LATCHED)
        end = time.monotonic() + (timeout if expect > 0 else 1.0)
        while time.monotonic() < end and not 0 < expect <= pub.get_subscription_count():
            rclpy.spin_once(node, timeout_sec=0.05)     # let discovery find the nodes first
        count = pub.get_subscription_count()
        published = count >= expect
        if published:
            pub.publish(Int64(data=node.get_clock().now().nanoseconds + int(delay * 1e9)))
            end = time.monotonic() + linger
            while time.monotonic() < end:
                rclpy.spin_once(node, timeout_sec=0.05)
            count = max(count, pub.get_subscription_count())    # late joiners got it too
        node.destroy_node()
    finally:
        rclpy.shutdown()
    return published, count


def _stop(p: Proc, wait: float) -> int | None:
    """SIGINT, wait, then SIGKILL; return the exit code (None if it had to be killed)."""
    if p.popen.poll() is not None:
        return p.popen.returncode
    p.popen.send_signal(signal.SIGINT)
    # A stopped node (SIGSTOP, a debugger) must run to handle SIGINT: killed instead, it
    # would leave its Fast DDS segments in /dev/shm.
    p.popen.send_signal(signal.SIGCONT)
    try:
        return p.popen.wait(wait)
    except subprocess.TimeoutExpired:
        p.popen.kill()
        p.popen.wait()
        return None


def _say(enabled: bool, text: str, end: str = '\n') -> None:
    if enabled:
        print(text, end=end, file=sys.stderr, flush=True)



def _start_monitor(env: dict[str, str], **kwargs: Any) -> subprocess.Popen[bytes]:
    """:func:`monitor` in a process of its own.

    Args:
        env: The graph's environment.
        **kwargs: Arguments of :func:`monitor` (JSON-serialisable).

    Returns:
        The process; its stdout is piped.

    Raises:
        TypeError: ``kwargs`` do not fit :func:`monitor` (checked here: in the child the
            error would only show as an exit code).
    """
    inspect.signature(monitor).bind(**kwargs)
    args = [sys.executable, '-m', 'arc_servo_ros.launcher', 'monitor', json.dumps(kwargs)]
    return subprocess.Popen(args, env=env, stdout=subprocess.PIPE, start_new_session=True, preexec_fn=_preexec(None))


def replay(bag: Path, *, mode: str, rate: float = 1.0, loop: bool = False, start_offset: float = 0.0,
           clock: bool = False, check: bool = False, remaps: list[str] | None = None,
           controller: bool = True, progress: bool = True, timeout: float = 30.0,
           domain: int | None = None) -> dict[str, Any]:
    """Re-run a fresh arc_controller against a bag's recorded state and reference.

    Args:
        bag: The bag (its custom_data configures the controller).
        mode: ``realtime`` (original timing) or ``lockstep``.
        rate: Realtime playback speed factor.
        loop: Play again at the end (realtime, not with ``check``).
        start_offset: Seconds of the recording to skip.
        clock: Publish /clock.
        check: Compare the new commands with the recorded ones.
        remaps: ROS remapping rules for the player (``/servo/state:=/other``).
        controller: Start arc_controller (False: bring your own, on ``domain``; the player
            waits for a subscriber of its (remapped) state topic).
        progress: Print progress.
        timeout: Seconds allowed for discovery.
        domain: ROS_DOMAIN_ID to play on (default: a fresh one).

    Returns:
        The player's report (states sent, commands, ``max_abs_u_diff`` …).

    Raises:
        UsageError: The bag cannot be replayed, or ``start_offset`` lies past its end.
        LaunchError: A node died, discovery or the run timed out.
    """
    from arc_servo.bag import read_bag
    from arc_servo.scenario import load_scenario

    data = read_bag(bag)
    if data.config is None:
        raise UsageError(f'{bag}: no configuration in custom_data, cannot configure the controller')
    sc = load_scenario(data.config)
    if TOPIC_STATE not in data.topics or not len(data.topics[TOPIC_STATE]):
        raise UsageError(f'{bag}: no /servo/state in the bag, nothing to replay')
    st = data[TOPIC_STATE]['t']
    if start_offset >= st.max():
        raise UsageError(f'--start {start_offset:g} s: the recording ends at t = {st.max():.3f} s')
    duration = float(st.max() - max(st.min(), start_offset))
    domain = fresh_domain_id() if domain is None else domain
    env = graph_env(domain)
    work = Path(tempfile.mkdtemp(prefix='arc_servo_replay_'))
    report = work / 'report.json'
    params = node_parameters(sc, mode, duration, work / 'unused_bag', 'replay')
    params = {'arc_controller': params['arc_controller'],
              'bag_player': {'bag': str(bag), 'mode': mode, 'rate': rate, 'loop': loop,
                             'start_offset': start_offset, 'clock': clock, 'check': check,
                             'report': str(report)}}
    params_file = work / 'params.yaml'
    write_params_file(params, params_file)
    names = ['bag_player'] + (['arc_controller'] if controller else [])
    procs: dict[str, Proc] = {}
    mon = None
    try:
        for name in names:
            log = work / f'{name}.log'
            extra = [a for r in (remaps or []) for a in ('-r', r)] if name == 'bag_player' else []
            with open(log, 'wb') as fh:
                cmd = [sys.executable, '-m', f'arc_servo_ros.{name}', '--ros-args', '--params-file',
                       str(params_file), '-r', f'__node:={name}', *extra]
                procs[name] = Proc(name, subprocess.Popen(cmd, env=env, stdout=fh, stderr=subprocess.STDOUT,
                                                          start_new_session=True, preexec_fn=_preexec(None)), log)
        endpoints = {TOPIC_START: (1, len(names))}
        if controller and not remaps:
            endpoints.update({TOPIC_STATE: (1, 1), TOPIC_DESIRED: (1, 1), TOPIC_COMMAND: (1, 1)})
        if not controller:
            state_topic = next((r.split(':=', 1)[1] for r in remaps or [] if r.startswith(TOPIC_STATE + ':=')),
                               TOPIC_STATE)
            endpoints[state_topic] = (1, 1)          # somebody must listen before t = 0
            _say(progress, f'[replay] ROS_DOMAIN_ID={domain}: waiting up to {timeout:g} s for your '
                           f'controller to subscribe to {state_topic}')
        # progress in the bag's own t (from --start to the recording's end); the time
        # limit in wall seconds of playback
        mon = _start_monitor(env, mode=mode, duration=duration, timeout=timeout, progress=progress,
                             endpoints=endpoints, t_end=float(st.max()), label='replay',
                             wall_limit=(math.inf if loop else (float(st.max() - st.min()) / rate + 15.0)
                                         if mode == 'realtime' else None))
        while mon.poll() is None:
            for p in procs.values():
                rc = p.popen.poll()
                if rc is not None:
                    raise LaunchError(f'node {p.name} died (exit code {rc}) during the replay:\n{p.tail()}')
            time.sleep(0.05)
        if mon.returncode != 0:
            out = mon.stdout.read().decode() if mon.stdout else ''
            raise LaunchError(out.strip() or f'monitor exited with code {mon.returncode}')
        deadline = time.monotonic() + 5.0
        while not report.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        if not report.exists():
            raise LaunchError(f'bag_player wrote no report:\n{procs["bag_player"].tail()}')
        return json.loads(report.read_text())
    finally:
        if mon is not None and mon.poll() is None:
            mon.kill()
            mon.wait()
        for name in names:
            if name in procs:
                _stop(procs[name], 5.0)
        shutil.rmtree(work, ignore_errors=True)

if __name__ == '__main__':
    if len(sys.argv) == 3 and sys.argv[1] == 'monitor':
        kw = json.loads(sys.argv[2])
        if kw.get('endpoints') is not None:
            kw['endpoints'] = {k: tuple(v) for k, v in kw['endpoints'].items()}
        raise SystemExit(monitor(**kw))
    raise SystemExit('usage: python -m arc_servo_ros.launcher monitor \'{"mode": …, "duration": …, '
                     '"timeout": …, "progress": …}\' (the arguments of monitor() as JSON)')
