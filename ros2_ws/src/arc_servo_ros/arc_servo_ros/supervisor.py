"""Process supervision of a node graph: its environment; starting, watching, stopping nodes.

The policy (which node may be respawned, what a death means, what the error says) is the
caller's: :func:`arc_servo_ros.launcher.launch` and :func:`arc_servo_ros.replay.replay`.
"""

from __future__ import annotations

import ctypes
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
from typing import Callable, Mapping, Sequence

from arc_servo.shm import WORK_PREFIX

from .common import FIFO_AT_START, ros_env_defaults
from .params_file import COMPOSED_PROCESS

STOP_WAIT = 5.0
"""Seconds a node gets to exit after SIGINT before it is killed (unless the caller says)."""


DDS_PORT_BASE, DDS_DOMAIN_GAIN = 7400, 250
"""The RTPS port mapping Fast DDS uses (PB, DG): every participant of domain d binds UDP ports
in 7400 + 250·d ... 7400 + 250·d + 249 (discovery and user traffic, unicast and multicast)."""

DOMAIN_IDS = range(1, 102)
"""The ROS_DOMAIN_IDs a run may take (1–101 work with Fast DDS's default ports)."""


def domains_in_use(tables: Sequence[str] = ('/proc/net/udp', '/proc/net/udp6')) -> set[int]:
    """The DDS domains some participant in this network namespace uses: one of its UDP ports is bound.

    Args:
        tables: The kernel's socket tables to read.

    Returns:
        Domain ids (an unrelated socket in a domain's port range counts too: that domain is
        only left out).
    """
    used = set()
    for table in tables:
        try:
            with open(table) as fh:
                rows = fh.readlines()[1:]
        except OSError:
            continue
        for row in rows:
            port = int(row.split()[1].rsplit(':', 1)[1], 16)
            if port >= DDS_PORT_BASE:
                used.add((port - DDS_PORT_BASE) // DDS_DOMAIN_GAIN)
    return used


def fresh_domain_id() -> int:
    """A ROS_DOMAIN_ID for this run: not the caller's, and not one a live participant uses.

    A graph on the domain of another (a second run at the same time: 1 in 101 when drawn
    blindly) would take its commands and states as its own. Two launchers that draw within
    the same instant, before either graph has bound its ports, can still meet. If every id
    is taken, any but the caller's.
    """
    current = os.environ.get('ROS_DOMAIN_ID')
    mine = [d for d in DOMAIN_IDS if str(d) != current]
    busy = domains_in_use()
    return random.SystemRandom().choice([d for d in mine if d not in busy] or mine)


def work_dir() -> Path:
    """A fresh work folder of this launcher (params file, reason file): ``arc_servo_run_<pid>_*``.

    The pid in its name lets ``arc_servo.shm.clean_shm`` remove it when this process was killed.
    """
    return Path(tempfile.mkdtemp(prefix=f'{WORK_PREFIX}{os.getpid()}_'))


def graph_env(domain: int) -> dict[str, str]:
    """Environment of every process of the graph.

    Its own domain, loopback-only discovery, the project's Fast DDS profile
    (``config/fastdds.xml``) unless the caller set one, and Python's fault handler: a node
    that crashes in native code writes its threads' Python stacks to its log (in a CI run
    a trajectory died of SIGSEGV while starting and its log held nothing).

    Args:
        domain: ROS_DOMAIN_ID of the graph.

    Returns:
        A copy of this process's environment with those settings.
    """
    env = dict(os.environ)
    env.pop(FIFO_AT_START, None)         # start_node's alone: a node without a level must not inherit one
    env['ROS_DOMAIN_ID'] = str(domain)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'     # forced: the graph never leaves loopback
    env.pop('ROS_LOCALHOST_ONLY', None)
    ros_env_defaults(env)
    env['PYTHONUNBUFFERED'] = '1'
    env.setdefault('PYTHONFAULTHANDLER', '1')
    return env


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


class RunLogs:
    """The nodes' logs of a run: beside the bag folder until the recorder creates it, then in ``bag/logs``.

    The folder is renamed, not copied, as soon as the bag exists (:meth:`adopt`, called while
    the run goes): the nodes keep writing through their open files, so the logs are in the
    bag as the run goes and a killed launcher leaves them there. Its name carries the
    launcher's pid, so that the next run can tell a dead launcher's (:meth:`clean_orphans`).

    Args:
        bag: The run's bag folder (not created yet).

    Raises:
        OSError: The folder beside the bag cannot be created.
    """

    PREFIX = '.arc_servo_logs.'

    def __init__(self, bag: Path) -> None:
        self.bag = bag
        self.clean_orphans(bag.parent)
        self.path = bag.parent / f'{self.PREFIX}{os.getpid()}.{bag.name}'
        self.path.mkdir(parents=True)

    @property
    def adopted(self) -> bool:
        """The logs are in the bag folder."""
        return self.path.parent == self.bag

    def adopt(self, procs: Mapping[str, Proc]) -> None:
        """Move the logs into ``bag/logs`` once the bag folder exists (else nothing yet).

        Args:
            procs: The nodes started so far: their log paths follow the move.
        """
        if self.adopted or not self.bag.is_dir():
            return
        dest = self.bag / 'logs'
        try:
            self.path.rename(dest)
        except OSError:
            return                    # (the recorder is still creating the folder: next time)
        self.path = dest
        for p in procs.values():
            p.log = dest / p.log.name

    def close(self, procs: Mapping[str, Proc]) -> None:
        """End of the run: the logs into the bag if it exists now, else removed with their folder."""
        self.adopt(procs)
        if not self.adopted:
            shutil.rmtree(self.path, ignore_errors=True)

    @classmethod
    def clean_orphans(cls, parent: Path) -> int:
        """Logs a killed launcher left beside its bag: into the bag (if it exists and has none), else removed.

        Args:
            parent: The folder of the bags.

        Returns:
            How many folders were moved or removed.
        """
        n = 0
        for d in parent.glob(cls.PREFIX + '*') if parent.is_dir() else ():
            pid, _, name = d.name[len(cls.PREFIX):].partition('.')
            if not pid.isdigit() or Path(f'/proc/{pid}').exists() or not d.is_dir():
                continue
            bag = parent / name
            try:
                if name and bag.is_dir() and not (bag / 'logs').exists():
                    d.rename(bag / 'logs')
                else:
                    shutil.rmtree(d)
                n += 1
            except OSError:
                pass
        return n


def rt_levels(prio: int, plant: str = 'plant_sim') -> dict[str, int]:
    """SCHED_FIFO level of each node for ``--rt-priority prio`` (empty: normal scheduling).

    The recorder gets a FIFO level too, below the loop's: at normal priority the FIFO loop
    starves it for seconds on two cores and its queues overflow (seen: the first 2 s of a
    realtime run missing). In lockstep mode it is the bottleneck anyway (the plant waits
    for it, see ``recorder_lag``).

    The trajectory runs at the loop's level, not below it: one level below, the controller's
    Fast DDS receive thread preempted it at each sample of its bursts (10 every 10 ms) and
    woke once per sample, 3,000-4,600 times a second instead of 1,650-1,800, and the graph
    used about 10 % more CPU (8 pairs of realtime runs, on time 0.9882 below / 0.9887 at the
    loop's level, medians; docs/benchmarks.md, "Threads, wake-ups and preemptions").

    Args:
        prio: Level of plant, controller and trajectory; <= 0: normal scheduling.
        plant: Node name of the plant side.

    Returns:
        node name -> SCHED_FIFO level.
    """
    if prio <= 0:
        return {}
    return {plant: prio, 'arc_controller': prio, 'trajectory': prio,
            'recorder': max(prio - 2, 1)}


LOOP_PROCESSES = ('plant_sim', 'arc_controller', 'trajectory', COMPOSED_PROCESS)
"""The processes a pinned loop puts on its one CPU (:func:`cpu_placement`), with the plant side's
(the three loop nodes, or ``--compose``'s one process of them)."""

MONITOR = 'monitor'
"""The launcher's monitor process, in :func:`cpu_placement`'s result."""


def cpu_placement(loop_cpu: int | None, allowed: Sequence[int] | set[int],
                  plant: str = 'plant_sim') -> dict[str, set[int]]:
    """CPU sets of the graph's processes with the loop on ``loop_cpu`` (empty: no pinning).

    A lockstep step is one chain, state -> command -> next state, through two processes that
    never run at once. On one CPU each hand-over is a switch on a busy CPU; spread over two,
    each is the wake of a halted vCPU, and the recorder's receive thread (woken by nearly every
    sample) preempts the loop's threads wherever they run. So plant_sim, arc_controller and
    the trajectory share ``loop_cpu`` and the recorder and the monitor take the other allowed
    CPUs: lockstep with separate processes ran 1.6x as fast (2026-12-16, 4 alternate pairs,
    2.25 -> 3.72x real time; docs/benchmarks.md, "One CPU for the lockstep chain"). Composed
    (the loop's one process with them), pinning alone gained nothing measurable, but pinned
    and under SCHED_BATCH (:func:`batch_scheduling`) it ran 1.27x as fast as neither (10
    pairs, 6.21 -> 7.91x; "SCHED_BATCH for lockstep"). Not in realtime mode, where plant and
    controller do overlap (on time 0.79-0.96 pinned against 0.88-0.97). The price: a pinned
    process cannot leave its CPU when other work takes it.

    Args:
        loop_cpu: CPU of the loop's processes, or None: no pinning.
        allowed: The CPUs this process may use (``os.sched_getaffinity(0)``).
        plant: Node name of the plant side (a drive's driver: with the loop).

    Returns:
        process name (``plant``, :data:`LOOP_PROCESSES`, ``recorder``, :data:`MONITOR`) -> CPU set.
    """
    if loop_cpu is None:
        return {}
    loop = {loop_cpu}
    rest = set(allowed) - loop or loop       # one CPU only: everything on it
    return {**{name: loop for name in (plant, *LOOP_PROCESSES)}, 'recorder': rest, MONITOR: rest}


SCHED_POLICIES = ('auto', 'normal', 'batch')
"""Choices of ``arc-servo run --sched-policy`` for a graph without ``--rt-priority`` (:func:`batch_scheduling`)."""


def batch_scheduling(sched_policy: str, mode: str) -> bool:
    """Whether a run's processes go under SCHED_BATCH (:data:`SCHED_POLICIES`).

    SCHED_BATCH, which any user may choose, keeps a woken thread from preempting the running
    one at once. A lockstep step hands the state and the command between threads that never
    run at once; under SCHED_OTHER each publish woke the reader's Fast DDS receive thread,
    which preempted the writer before it had published the rest of its step (plant_sim's
    main thread was preempted ~2.2 times a step, the controller's ~2.4). Under SCHED_BATCH
    lockstep with separate processes ran 1.2x as fast (2026-12-16, 8 alternate pairs, 3.74 ->
    4.51x real time; its floor 6.23 -> 7.35x), composed and pinned (:func:`cpu_placement`)
    1.27x (docs/benchmarks.md, "SCHED_BATCH for lockstep"). ``auto`` means batch in lockstep
    only: in realtime the controller's wake-up on a state is the latency the plant measures
    (on time 0.948 normal, 0.940 batch, 4 pairs).

    Args:
        sched_policy: One of :data:`SCHED_POLICIES`.
        mode: ``realtime`` or ``lockstep``.

    Returns:
        True for ``batch``, and for ``auto`` in lockstep.

    Raises:
        ValueError: An unknown policy name.
    """
    if sched_policy not in SCHED_POLICIES:
        raise ValueError(f'unknown scheduling policy {sched_policy!r}; choose from {", ".join(SCHED_POLICIES)}')
    return sched_policy == 'batch' or (sched_policy == 'auto' and mode == 'lockstep')


_PRCTL = ctypes.CDLL(None, use_errno=True).prctl   # resolved here: no dlopen after fork


def preexec(level: int | None, cpus: set[int] | None = None, batch: bool = False) -> Callable[[], None]:
    """A ``preexec_fn`` for a process of the graph (a node, or the monitor).

    It asks the kernel to send the child SIGTERM when the launcher dies
    (PR_SET_PDEATHSIG), so that a killed launcher does not leave a graph running. With CPUs
    it pins the child to them, and with ``batch`` it puts it under SCHED_BATCH
    (:func:`batch_scheduling`), before it execs, so that every thread it ever starts (DDS,
    executor) inherits the CPU set and the policy. A SCHED_FIFO level is only tried here (a
    child that may not use it fails to start) and left again: the node takes it at t = 0
    (:func:`~arc_servo_ros.common.take_fifo_level`, which says why).

    Args:
        level: SCHED_FIFO level to check, or None for normal scheduling.
        cpus: CPU set of the process (:func:`cpu_placement`), or None: the launcher's.
        batch: SCHED_BATCH instead of SCHED_OTHER (no privilege needed; ignored with a level).

    Returns:
        The function to pass as ``preexec_fn``.
    """
    parent = os.getpid()

    def preexec_fn() -> None:
        _PRCTL(1, signal.SIGTERM, 0, 0, 0)               # PR_SET_PDEATHSIG
        if os.getppid() != parent:                        # the launcher died before that call
            os._exit(1)
        if cpus:
            os.sched_setaffinity(0, cpus)
        if level is not None:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(level))    # PermissionError: not started
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        elif batch:
            os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
    return preexec_fn


def start_node(name: str, module: str, *, params_file: Path, env: Mapping[str, str], work: Path,
               level: int | None = None, cpus: set[int] | None = None, batch: bool = False,
               ros_args: Sequence[str] = ()) -> Proc:
    """Start a node in a process (and session) of its own, its output in ``work/<name>.log``.

    A restarted node appends to the log of its predecessor.

    Args:
        name: Node name (``__node:=``), or :data:`~arc_servo_ros.params_file.COMPOSED_PROCESS`.
        module: Python module of the node (``python -m``).
        params_file: The graph's ``--params-file``.
        env: The graph's environment (:func:`graph_env`).
        work: Folder of the logs.
        level: SCHED_FIFO level (:func:`rt_levels`) the node takes at t = 0, or None.
        cpus: CPU set (:func:`cpu_placement`), or None.
        batch: Under SCHED_BATCH (:func:`batch_scheduling`).
        ros_args: More ``--ros-args`` (remappings).

    Returns:
        The running node.

    Raises:
        subprocess.SubprocessError: The child could not be set up (SCHED_FIFO not permitted).
    """
    log = work / f'{name}.log'
    with open(log, 'ab') as fh:
        # a process of several nodes (--compose) keeps their own names: __node:= would rename all
        rename = ['-r', f'__node:={name}'] if name != COMPOSED_PROCESS else []
        cmd = [sys.executable, '-m', module, '--ros-args', '--params-file', str(params_file), *rename, *ros_args]
        env = {**env, FIFO_AT_START: str(level)} if level is not None else env
        popen = subprocess.Popen(cmd, env=env, stdout=fh, stderr=subprocess.STDOUT,
                                 start_new_session=True, preexec_fn=preexec(level, cpus, batch))
    return Proc(name, popen, log)


def watch(monitor: subprocess.Popen[bytes], procs: Mapping[str, Proc],
          exited: Callable[[Proc, int], None], each: Callable[[], None] | None = None) -> None:
    """Wait until the monitor process ends, checking the nodes every 50 ms.

    Args:
        monitor: The monitor process (:func:`arc_servo_ros.monitor.start_monitor`).
        procs: The nodes (re-read on every check: ``exited`` may replace one).
        exited: Called with a node that exited and its exit code; it raises to end the
            run, or restarts the node into ``procs``.
        each: Called on every check (e.g. :meth:`RunLogs.adopt`).
    """
    while monitor.poll() is None:
        for p in list(procs.values()):
            rc = p.popen.poll()
            if rc is not None:
                exited(p, rc)
        if each is not None:
            each()
        time.sleep(0.05)


def stop(p: Proc, wait: float) -> int | None:
    """Stop a node: SIGINT, wait, then SIGKILL.

    Args:
        p: The node.
        wait: Seconds to wait for it after SIGINT.

    Returns:
        Its exit code (None if it had to be killed).
    """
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


@dataclass
class Stopped:
    """What :func:`shut_down` found.

    Attributes:
        exit_codes: node -> exit code (None: killed after its wait).
        tails: node -> last lines of its log.
    """

    exit_codes: dict[str, int | None] = field(default_factory=dict)
    tails: dict[str, str] = field(default_factory=dict)


def shut_down(procs: Mapping[str, Proc], order: Sequence[str], *, monitor: subprocess.Popen[bytes] | None = None,
              waits: Mapping[str, float] | None = None, bag: Path | None = None,
              remove: Sequence[Path] = ()) -> Stopped:
    """End a graph, however far it got: the clean-up of every run and replay.

    Kills the monitor if it still runs, stops the nodes one by one (:func:`stop`), keeps
    the last lines of their logs, copies the logs into ``bag/logs`` (if the bag folder
    exists) and removes the work folders.

    Args:
        procs: The nodes started so far.
        order: Node names in the order to stop them (names not in ``procs`` are skipped).
        monitor: The monitor process, if it was started.
        waits: node -> seconds it gets after SIGINT (default :data:`STOP_WAIT`).
        bag: Bag folder of the run, to keep the logs with.
        remove: Folders to delete (the logs, the params file, checkpoints).

    Returns:
        Exit codes and log tails of the nodes.
    """
    if monitor is not None and monitor.poll() is None:
        monitor.kill()
        monitor.wait()
    out = Stopped()
    for name in order:
        if name in procs:
            out.exit_codes[name] = stop(procs[name], (waits or {}).get(name, STOP_WAIT))
    out.tails = {name: p.tail() for name, p in procs.items()}
    if bag is not None and bag.is_dir():
        logs = bag / 'logs'
        logs.mkdir(exist_ok=True)
        for p in procs.values():
            if p.log.exists() and p.log.parent != logs:
                (logs / p.log.name).write_bytes(p.log.read_bytes())
    for folder in remove:
        shutil.rmtree(folder, ignore_errors=True)
    return out


def say(enabled: bool, text: str, end: str = '\n') -> None:
    """Print a progress line on stderr, if ``enabled``."""
    if enabled:
        print(text, end=end, file=sys.stderr, flush=True)
