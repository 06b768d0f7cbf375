"""The node graph's run (``arc-servo run``): start the nodes as separate processes, record, stop.

There is no ``launch`` package on this platform, so the project launches itself;
:func:`launch`

1. writes one ``--params-file`` for all nodes from the scenario (:mod:`.params_file`);
2. gives the run a fresh ROS_DOMAIN_ID and loopback-only discovery, for every process;
3. starts plant_sim, arc_controller, trajectory and recorder, each in its own process
   (:mod:`.supervisor`: tied to the launcher's life; with a SCHED_FIFO level taken at t = 0);
4. waits until every publisher/subscriber pair of the graph is matched, then publishes
   the latched start stamp (t = 0 of the experiment) so that no first sample is lost;
5. shows progress until plant_sim announces the end of the run (4 and 5 run in a
   short-lived monitor process, :mod:`.monitor`, so the launcher itself maps no DDS
   shared memory);
6. stops the loop nodes, then the recorder, with SIGINT, and waits for the bag to close;
7. raises :class:`LaunchError` naming the node if any died; else returns where the bag
   is. ``arc_servo.cli.graph.run_graph`` then writes metrics.json and the figures into
   the bag folder.

The replay of a bag (``arc-servo replay``) is :mod:`.replay`.
"""

from __future__ import annotations

import json
import os
import subprocess
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

from arc_servo.runstatus import DIVERGED, EXIT_DIVERGED, write_reason
from arc_servo.scenario import Scenario
from arc_servo.shm import CKPT_PREFIX

from .common import FATAL, format_matched
from .monitor import expected_endpoints, start_monitor
from .params import RATE_RANGE
from .params_file import COMPOSED_PROCESS, LIVE_VIEW, PLANTS, node_parameters, plant_node, write_params_file
from .supervisor import (
    MONITOR,
    Proc,
    RunLogs,
    batch_scheduling,
    cpu_placement,
    fresh_domain_id,
    graph_env,
    rt_levels,
    say,
    shut_down,
    start_node,
    watch,
    work_dir,
)

if TYPE_CHECKING:
    from .ros2_control_io import Ros2ControlSetup

MAX_RESTARTS = 5
"""Respawns allowed per node and run (a node that keeps dying ends the run)."""
LOCKSTEP_STALL = 30.0
"""Lockstep: default wall seconds without a progress message (every 100 steps) before the
run is declared stalled, instead of waiting out the whole time limit (``stall_timeout``)."""


class LaunchError(Exception):
    """The graph could not be started or a node died; the message names the node."""


class UsageError(LaunchError):
    """The arguments cannot make a run; the message says which.

    Found before anything starts, or by a node that refused its parameters (exit code 2:
    ``common.run_node``), such as a ``--param`` the node does not declare.
    """


class _Diverged(Exception):
    """The plant side stopped the loop because it blew up (exit code 3): the run ends, its bag stands."""


@dataclass
class RunResult:
    """What a launch produced."""

    bag: Path
    exit_codes: dict[str, int | None] = field(default_factory=dict)
    wall_time: float = 0.0
    domain: int = 0
    restarts: dict[str, int] = field(default_factory=dict)
    diverged: str = ''
    """The plant-side node that stopped the loop because it diverged (exit code 3), or ''."""


def launch(sc: Scenario, *, mode: str, duration: float, bag: Path, plant: str = 'sim',
           progress: bool = True, timeout: float = 30.0, rt_priority: int = 0,
           node_params: dict[str, dict[str, Any]] | None = None, port: str | None = None,
           respawn: Sequence[str] = (), domain: int | None = None,
           stall_timeout: float | None = None, compose: bool = False, live: str | None = None,
           live_rate: float | None = None, ros2_control: Ros2ControlSetup | None = None,
           loop_cpu: int | str | None = 'auto', sched_policy: str = 'auto') -> RunResult:
    """Run the node graph once and record it.

    The ROS side of the launcher (waiting for the graph, the start stamp, progress, the end
    of the run) runs in a short-lived monitor process (:mod:`arc_servo_ros.monitor`): this
    process is no DDS participant, maps no shared-memory segment, and can therefore remove
    those a killed node leaves behind.

    Args:
        sc: Scenario.
        mode: ``realtime`` or ``lockstep``.
        duration: Experiment seconds.
        bag: Bag folder to create (must not exist).
        plant: Plant-side node: ``sim`` (plant_sim) or ``driver`` (servo_driver, realtime only).
        progress: Print progress to stderr.
        timeout: Seconds allowed for discovery.
        rt_priority: If > 0, run plant and controller under SCHED_FIFO at this priority
            (the trajectory too, the recorder two below), as a servo loop would be; needs root
            or CAP_SYS_NICE.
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
        compose: Run plant_sim, arc_controller and trajectory as nodes of one process on one
            executor (:mod:`arc_servo_ros.compose`, as a component container would), the
            recorder in its own.
        live: ``[HOST:]PORT`` of a Foxglove live view (:mod:`arc_servo_ros.live`, hosted by
            the recorder; ``''``: its default address), or None.
        live_rate: Its messages per second and channel (0: every sample; default its own).
        ros2_control: Joint and topics of ``plant='ros2_control'`` (ros2_control_bridge,
            realtime only); ``simulated``: plant_sim plays the robot, else the robot must be
            on ``domain``.
        loop_cpu: The CPU of the loop's processes, the recorder and the monitor on the
            launcher's other CPUs (:func:`~arc_servo_ros.supervisor.cpu_placement` says why);
            ``'auto'``: the first of them in lockstep, else none;
            None or ``'none'``: no pinning.
        sched_policy: The policy of the graph's processes without ``rt_priority``
            (:func:`~arc_servo_ros.supervisor.batch_scheduling`: ``auto``, SCHED_BATCH in
            lockstep; ``normal``; ``batch``); with it, SCHED_FIFO.

    Returns:
        Where the bag is, with exit codes; ``diverged`` names the plant-side node if it
        stopped the loop because it blew up (exit code 3: the run ends, the bag stands).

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
    ros2_control = ros2_control_usage(plant, ros2_control, mode, domain)
    pnode = plant_node(plant)
    names = (pnode, 'arc_controller', 'trajectory', 'recorder')
    if ros2_control is not None and ros2_control.simulated:
        names = (pnode, 'plant_sim', *names[1:])        # the robot, simulated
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
    if compose and plant != 'sim':
        raise UsageError(f'--compose runs plant_sim with the controller and trajectory; the plant side of '
                         f'--plant {plant} stays a process of its own')
    if compose and respawn:
        raise UsageError('--respawn restarts a node\'s process; with --compose the loop nodes share one')
    stall_timeout = LOCKSTEP_STALL if stall_timeout is None else stall_timeout
    if not stall_timeout > 0:
        raise UsageError(f'--stall-timeout must be > 0 s, got {stall_timeout}')
    if bag.exists():
        raise UsageError(f'{bag} exists already; choose another --bag')
    pinned = resolve_loop_cpu(loop_cpu, mode)
    try:
        batch = batch_scheduling(sched_policy, mode) and rt_priority <= 0
    except ValueError as exc:
        raise UsageError(f'--sched-policy: {exc}') from None
    view = live_view(live, live_rate)
    domain = fresh_domain_id() if domain is None else domain
    env = graph_env(domain)
    params = node_parameters(sc, mode, duration, bag, 'node_graph',
                             {'plant': plant, 'domain_id': domain, 'rt_priority': rt_priority, 'loop_cpu': pinned,
                              'sched_policy': 'batch' if batch else 'fifo' if rt_priority > 0 else 'normal',
                              'node_params': node_params or {}, **({'port': port} if port else {}),
                              **({'ros2_control': dict(vars(ros2_control))} if ros2_control else {})},
                             plant=plant, port=port, live=view, ros2_control=ros2_control)
    for node, extra in (node_params or {}).items():
        if node not in params:
            raise UsageError(f'--param: unknown node {node!r}; nodes: {", ".join(params)}')
        params[node].update(extra)
    # The plant side and the controller are managed nodes: they wait unconfigured and the
    # monitor configures and activates them before t = 0 (unless --param ...autostart=true).
    for name in (pnode, 'arc_controller'):
        params[name].setdefault('autostart', False)
    managed = [name for name in (pnode, 'arc_controller') if params[name]['autostart'] is False]
    bag.parent.mkdir(parents=True, exist_ok=True)
    work = work_dir()
    logs = RunLogs(bag)             # in the bag folder as soon as the recorder has made it
    params_file = work / 'params.yaml'
    # why the run ends early, for the bag's status (arc_servo.runstatus); the recorder reads it as it closes
    reason_file = work / 'stop_reason'
    params['recorder']['stop_reason_file'] = str(reason_file)
    # A respawned controller resumes from its predecessor's checkpoint (this run's only),
    # kept in memory (tmpfs): on a disk, the rename that makes each write atomic can block
    # the controller for 100+ ms in ext4's writeback (seen here as watchdog trips).
    shm = Path('/dev/shm')
    ckpt = Path(tempfile.mkdtemp(prefix=f'{CKPT_PREFIX}{os.getpid()}_', dir=shm if shm.is_dir() else None))
    params['arc_controller'].setdefault('resume_file', str(ckpt / 'arc_controller_estimates.json'))
    if view is not None:
        # the recorder hosts the view (arc_servo_ros.live): one more reader on the 1 kHz topics costs the loop
        params['recorder'].update({f'live.{k}': v for k, v in params.pop(LIVE_VIEW).items()})
    endpoints = expected_endpoints(mode, plant, ros2_control)
    for name in params:
        # each node listens for the start stamp only once its own endpoints are matched as
        # the monitor expects the graph (common.StartGate): the monitor's view alone is not enough
        params[name].setdefault('wait_matched', format_matched(endpoints))
    write_params_file(params, params_file)
    modules = {pnode: PLANTS[plant], 'arc_controller': 'arc_servo_ros.arc_controller',
               'trajectory': 'arc_servo_ros.trajectory', 'recorder': 'arc_servo_ros.recorder'}
    if 'plant_sim' in names and pnode != 'plant_sim':
        modules['plant_sim'] = PLANTS['sim']
    if compose:
        modules = {COMPOSED_PROCESS: 'arc_servo_ros.compose', 'recorder': 'arc_servo_ros.recorder'}
        names = (COMPOSED_PROCESS, 'recorder')
    procs: dict[str, Proc] = {}
    result = RunResult(bag, domain=domain)
    mon = None
    failed = ''
    ending: list[str] = []          # why the run ended early (the first reason counts)
    try:
        levels = rt_levels(rt_priority, pnode)
        if compose and pnode in levels:
            levels[COMPOSED_PROCESS] = levels[pnode]      # the loop's process: the plant's level
        if 'plant_sim' in modules and pnode in levels:
            levels.setdefault('plant_sim', levels[pnode])  # the simulated robot: the plant side's level
        cpus = cpu_placement(pinned, os.sched_getaffinity(0), pnode)

        def start(name: str, respawned: bool = False) -> None:
            # a respawned managed node activates itself: the monitor brought up its predecessor
            extra = ['-p', 'autostart:=true'] if respawned and name in managed else []
            try:
                procs[name] = start_node(name, modules[name], params_file=params_file, env=env, work=logs.path,
                                         level=levels.get(name), cpus=cpus.get(name), batch=batch,
                                         ros_args=extra)
            except subprocess.SubprocessError as exc:
                raise LaunchError(f'cannot start {name} under SCHED_FIFO priority {levels.get(name)} '
                                  f'({exc}; needs root or CAP_SYS_NICE): run without --rt-priority') from None

        def exited(p: Proc, rc: int) -> None:
            # a crash (signal, or an unexpected code) is respawned; a node that stopped
            # for a reason (2: bad parameters, 3: the loop diverged) is not
            if p.name in respawn and rc not in (0, 2, EXIT_DIVERGED) and result.restarts.get(p.name, 0) < MAX_RESTARTS:
                result.restarts[p.name] = result.restarts.get(p.name, 0) + 1
                say(progress, f'\n[run] {p.name} died (exit code {rc}); respawning '
                              f'(restart {result.restarts[p.name]})')
                start(p.name, respawned=True)
                return
            if rc == EXIT_DIVERGED and p.name in (pnode, COMPOSED_PROCESS):
                ending.append(f'{DIVERGED}: {p.name} stopped the loop (exit code 3)')
                result.diverged = p.name
                raise _Diverged
            if rc == 2:         # the node refused its parameters: bad input, said in one line
                fatal = [line[len(FATAL):] for line in p.tail().splitlines() if line.startswith(FATAL)]
                raise UsageError(f'{p.name}: {fatal[-1] if fatal else "refused its parameters (exit code 2)"}')
            ending.append(f'{p.name} died (exit code {rc}) before the run ended')
            raise LaunchError(f'node {p.name} died (exit code {rc}) before the run ended:\n'
                              f'{p.tail()}')

        for name in modules:
            start(name)
        mon = start_monitor(env, cpus=cpus.get(MONITOR), batch=batch, mode=mode, duration=duration,
                            timeout=timeout, progress=progress, endpoints=endpoints, stall=stall_timeout,
                            managed=managed)
        watch(mon, procs, exited, each=lambda: logs.adopt(procs))
        out = mon.stdout.read().decode() if mon.stdout else ''
        if mon.returncode != 0:       # reported with the nodes' logs once they are stopped
            failed = out.strip() or f'monitor exited with code {mon.returncode}'
            ending.append(failed.splitlines()[-1])
        else:
            result.wall_time = float(json.loads(out.strip().splitlines()[-1])['wall_time'])
    except _Diverged:
        say(progress, f'\n[run] {result.diverged} stopped the loop: it diverged (exit code 3)')
    except KeyboardInterrupt:
        ending.append('stopped by SIGINT (Ctrl-C) to the launcher')
        raise
    except BaseException as exc:
        ending.append(str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
        raise
    finally:
        if ending:
            try:
                write_reason(reason_file, ending[0])
            except OSError:
                pass                  # the recorder then says what it saw itself
        # Loop nodes first, then the recorder, so it can drain what they sent last and
        # close the bag.
        logs.adopt(procs)
        stopped = shut_down(procs, names, monitor=mon, waits={'recorder': 15.0}, bag=bag, remove=(work, ckpt))
        logs.close(procs)
        result.exit_codes = stopped.exit_codes
        tails = stopped.tails
    if failed:
        detail = '\n'.join(f'--- {k}:\n{tails[k]}' for k in tails)
        raise LaunchError(f'{failed}\nlast log lines of the nodes:\n{detail}')
    bad = {k: v for k, v in result.exit_codes.items() if v != 0 and not (k == result.diverged and v == EXIT_DIVERGED)}
    if bad:
        detail = '\n'.join(f'--- {k} (exit {v}):\n{tails[k]}' for k, v in bad.items())
        raise LaunchError(f'node(s) {", ".join(bad)} exited abnormally:\n{detail}')
    return result


def resolve_loop_cpu(loop_cpu: int | str | None, mode: str) -> int | None:
    """The CPU to pin the loop's processes to for ``--loop-cpu`` (None: no pinning).

    Args:
        loop_cpu: A CPU number, ``'auto'`` (lockstep with at least two CPUs: the first;
            otherwise none), or None / ``'none'``.
        mode: ``realtime`` or ``lockstep``.

    Returns:
        The CPU, or None.

    Raises:
        UsageError: A CPU this process may not use, or a value that is none of these.
    """
    allowed = sorted(os.sched_getaffinity(0))
    if loop_cpu == 'auto':
        return allowed[0] if mode == 'lockstep' and len(allowed) > 1 else None
    if loop_cpu is None or loop_cpu == 'none':
        return None
    if isinstance(loop_cpu, bool) or not isinstance(loop_cpu, int):
        raise UsageError(f"--loop-cpu must be a CPU number, 'auto' or 'none', got {loop_cpu!r}")
    if loop_cpu not in allowed:
        raise UsageError(f'--loop-cpu {loop_cpu}: not a CPU this process may use '
                         f'({", ".join(map(str, allowed))})')
    return loop_cpu


def live_view(address: str | None, rate: float | None) -> dict[str, Any] | None:
    """The live view's parameters for ``--live [HOST:]PORT`` and ``--live-rate`` (checked now).

    Args:
        address: ``[HOST:]PORT``, ``''`` for the default address, or None: no live view.
        rate: Messages per second and channel, or None for the node's default.

    Returns:
        ``host``, ``port`` (and ``rate``) for :func:`~arc_servo_ros.params_file.node_parameters`,
        or None.

    Raises:
        UsageError: ``--live-rate`` without ``--live``, a malformed address, a port that is
            taken or an unknown host, a rate out of range.
    """
    if address is None:
        if rate is not None:
            raise UsageError('--live-rate needs --live')
        return None
    from . import live  # noqa: PLC0415 - foxglove only for a live view

    try:
        host, port = live.parse_address(address)
        live.check_address(host, port)
    except ValueError as exc:
        raise UsageError(f'--live {address}: {exc}') from None
    lo, hi = RATE_RANGE
    if rate is not None and not lo <= rate <= hi:           # NaN too
        raise UsageError(f'--live-rate must be in {lo:g}-{hi:g} Hz (0: every sample), got {rate:g}')
    return {'host': host, 'port': port, **({'rate': float(rate)} if rate is not None else {})}


def ros2_control_usage(plant: str, setup: Ros2ControlSetup | None, mode: str, domain: int | None,
                       *, need_domain: bool = True) -> Ros2ControlSetup | None:
    """The setup of ``--plant ros2_control``, checked before anything starts.

    Args:
        plant: The ``--plant`` choice.
        setup: From the options (None: none given; for ros2_control the defaults, which name no joint).
        mode: ``realtime`` or ``lockstep``.
        domain: ``--domain-id``, or None.
        need_domain: A real robot needs ``--domain-id`` (a fresh domain has none on it); not
            for ``arc-servo params``, whose nodes run on the caller's domain.

    Returns:
        The setup (None for another plant).

    Raises:
        UsageError: Options of ros2_control for another plant; lockstep, a setup with a
            :meth:`~Ros2ControlSetup.problem` (named by its option), or a real robot without
            ``--domain-id``.
    """
    if plant != 'ros2_control':
        if setup is not None:
            raise UsageError('--joint, --state-topic, --command-topic, --joints-in-command, --joint-index and --sim '
                             'apply to --plant ros2_control only')
        return None
    from .ros2_control_io import Ros2ControlSetup  # noqa: PLC0415 - sensor_msgs only for ros2_control

    setup = setup or Ros2ControlSetup()
    if mode != 'realtime':
        raise UsageError('--plant ros2_control runs in realtime mode only (the hardware does not follow '
                         'simulated time)')
    bad = setup.problem()
    if bad is not None:
        raise UsageError(f'--plant ros2_control: --{bad[0].replace("_", "-")}: {bad[1]}')
    if need_domain and not setup.simulated and domain is None:
        raise UsageError('--plant ros2_control drives a robot on its own ROS domain: name it with --domain-id N '
                         '(ros2_control running on this machine), or simulate the robot with --sim')
    return setup
