"""``arc-servo run | params | start | replay``: the node graph.

The only module of the library that imports ``arc_servo_ros`` (lazily, so the rest of the
CLI works without ROS); it also hands the lockstep engine to ``arc-servo compare``.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Iterator

from ..bag.metadata import STATUS_KEY
from ..contract import TOPIC_STATE
from ..errors import ArcServoError
from ..shm import clean_shm
from .common import (
    METRICS_FILE,
    PROG,
    CommandError,
    Subcommand,
    apply_overrides,
    domain_id,
    int_in_range,
    loop_lines,
    merge,
    outcome_code,
    parse_node_params,
    parse_set,
    record_lines,
    summary_lines,
)

if TYPE_CHECKING:
    from ..analysis.study import LockstepRunner
    from ..scenario import Scenario

ROS_HINT = 'source scripts/env.sh'
"""How to make the ROS workspace available (the end of the message when it is not)."""


def ros_module(name: str, hint: str = ROS_HINT) -> ModuleType:
    """Import a module of the ROS package, or end the subcommand with exit code 2.

    Args:
        name: Module (``arc_servo_ros.launcher``).
        hint: What to do about it, ending the error message.

    Returns:
        The module.

    Raises:
        CommandError: Code 2: the colcon overlay is not sourced (or not built).
    """
    try:
        return importlib.import_module(name)
    except ImportError as exc:
        raise CommandError(2, f'the ROS workspace is not available ({exc}); {hint}') from None


@contextmanager
def launcher_errors() -> Iterator[None]:
    """Around a graph run or replay: its errors as exit codes, and no shared memory left behind.

    Raises:
        CommandError: Code 2 for a :class:`~arc_servo_ros.launcher.UsageError` (the arguments
            cannot make a run: found before the start, or a node refused its parameters), 1 for
            a :class:`~arc_servo_ros.launcher.LaunchError` (a node died, or the run did not
            finish).
    """
    launcher = ros_module('arc_servo_ros.launcher')
    try:
        yield
    except launcher.UsageError as exc:
        raise CommandError(2, str(exc)) from None
    except launcher.LaunchError as exc:
        raise CommandError(1, str(exc)) from None
    finally:
        clean_shm()


def rt_priority(text: str) -> int:
    """Argparse type of ``--rt-priority``: a SCHED_FIFO priority 1-99, or 0 (the default): normal scheduling."""
    return int_in_range(text, 0, 99, 'the SCHED_FIFO priorities 1-99, or 0 for normal scheduling')


def loop_cpu(text: str) -> int | str:
    """Argparse type of ``--loop-cpu``: ``auto``, ``none`` or a CPU number."""
    if text in ('auto', 'none'):
        return text
    try:
        cpu = int(text)
    except ValueError:
        cpu = -1
    if cpu < 0:
        raise argparse.ArgumentTypeError(f"expected a CPU number, 'auto' or 'none', got {text!r}")
    return cpu


def _add_live(p: argparse.ArgumentParser) -> None:
    p.add_argument('--live', nargs='?', const='', default=None, metavar='[HOST:]PORT',
                   help='serve the loop\'s signals to Foxglove on a WebSocket, ws://HOST:PORT (default '
                        '127.0.0.1:8765: this machine only, unless you name a host); a process of its own, '
                        'see "Watching a run live" in the README')
    p.add_argument('--live-rate', type=float, default=None, metavar='HZ',
                   help='with --live: messages per second and channel (default 50; 0: every sample)')


_ROS2_CONTROL_OPTIONS: dict[str, tuple[type, str, str]] = {
    'joint': (str, 'NAME', 'the joint to drive, as named in the JointState messages (required)'),
    'state_topic': (str, 'TOPIC', 'sensor_msgs/JointState topic of the robot (default /joint_states)'),
    'command_topic': (str, 'TOPIC', 'Float64MultiArray command topic of its forward command controller '
                      '(default /effort_controller/commands)'),
    'joints_in_command': (int, 'N', 'values in one command: the joints of that controller (default 1)'),
    'joint_index': (int, 'I', 'the joint\'s slot in the command, 0-based (default 0; the other slots are sent as 0)'),
}
"""``Ros2ControlSetup`` field → type, metavar, help of its option (``--state-topic`` …; not given: the setup's)."""


def _add_ros2_control(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group('--plant ros2_control (README "Running against ros2_control hardware"; '
                             'defaults: Ros2ControlSetup of arc_servo_ros.ros2_control_io)')
    for name, (kind, metavar, text) in _ROS2_CONTROL_OPTIONS.items():
        g.add_argument('--' + name.replace('_', '-'), type=kind, default=None, metavar=metavar, help=text)
    g.add_argument('--sim', action='store_true',
                   help='plant_sim plays the robot (JointState out, command array in); without it the robot\'s '
                        'ros2_control must run on this machine, on --domain-id')


def _ros2_control(args: argparse.Namespace) -> object | None:
    """The ``Ros2ControlSetup`` of the options (None: no option given and another plant)."""
    given = {k: getattr(args, k) for k in _ROS2_CONTROL_OPTIONS if getattr(args, k) is not None}
    if args.plant != 'ros2_control' and not given and not args.sim:
        return None
    return ros_module('arc_servo_ros.ros2_control_io').Ros2ControlSetup(**given, simulated=args.sim)


def _add_run(p: argparse.ArgumentParser) -> None:
    p.add_argument('--mode', choices=('realtime', 'lockstep'), default='realtime',
                   help='realtime: wall-clock 1 kHz timers; lockstep: simulated time, deterministic')
    p.add_argument('--scenario', default='paper', metavar='NAME|PATH', help='built-in name or YAML file')
    p.add_argument('--duration', type=float, default=None, metavar='S', help='seconds (default: the scenario)')
    p.add_argument('--bag', type=Path, default=None, metavar='DIR',
                   help='bag folder to create (default: bags/<scenario>_<mode>_<time>)')
    p.add_argument('--plant', choices=('sim', 'driver', 'ros2_control'), default='sim',
                   help='plant-side node: sim (plant_sim), driver (servo_driver: a serial drive on --port, '
                        'e.g. the virtual drive of `arc-servo device`; realtime only) or ros2_control '
                        '(ros2_control_bridge: one --joint of a ros2_control robot; realtime only)')
    p.add_argument('--port', default=None, metavar='DEV', help='serial device of the drive (--plant driver)')
    _add_ros2_control(p)
    p.add_argument('--respawn', action='append', default=[], metavar='NODE',
                   help='restart this node if it dies during the run (repeatable), as launch_ros respawn')
    p.add_argument('--set', dest='overrides', action='append', default=[], metavar='SECTION.KEY=VALUE',
                   help='override a scenario field (repeatable)')
    p.add_argument('--param', dest='node_params', action='append', default=[], metavar='NODE.NAME=VALUE',
                   help='set one node parameter that is not part of the scenario, e.g. '
                        'arc_controller.trigger=timer or trajectory.preview=0.05 (repeatable)')
    p.add_argument('--rt-priority', type=rt_priority, default=0, metavar='N',
                   help='run plant and controller under SCHED_FIFO priority N (1-99; needs root; 0, the default: '
                        'normal scheduling)')
    p.add_argument('--loop-cpu', type=loop_cpu, default='auto', metavar='CPU',
                   help='pin plant_sim, arc_controller and trajectory (or their --compose process) to this '
                        'CPU and the recorder and the monitor to the others (no privilege needed); auto, the '
                        'default: the first CPU in lockstep, where the chain state -> command -> state runs '
                        'faster on one CPU, no pinning otherwise; none: no pinning')
    p.add_argument('--sched-policy', choices=('auto', 'normal', 'batch'), default='auto',
                   help='policy of the processes without --rt-priority (no privilege needed): batch, '
                        'SCHED_BATCH, where a woken thread does not preempt the running one; normal, '
                        'SCHED_OTHER; auto, the default: batch in lockstep, where only throughput counts, '
                        'normal in realtime')
    p.add_argument('--domain-id', type=domain_id, default=None, metavar='N',
                   help='ROS_DOMAIN_ID of the graph (default: a fresh one), e.g. to attach your own nodes')
    p.add_argument('--stall-timeout', type=float, default=None, metavar='S',
                   help='lockstep only: end the run as stalled after S wall seconds without progress '
                        '(default: LOCKSTEP_STALL of arc_servo_ros.launcher, 30 s)')
    p.add_argument('--compose', action='store_true',
                   help='plant_sim, arc_controller and trajectory as nodes of one process on one executor, '
                        'as a component container runs them (the recorder stays separate)')
    p.add_argument('--no-figures', action='store_true', help='skip the figures')
    p.add_argument('--quiet', action='store_true', help='no progress output')
    _add_live(p)


def run_graph(args: argparse.Namespace) -> int:
    """``arc-servo run``: the node graph as separate processes, recorded to an MCAP bag."""
    from ..analysis.loopstats import loop_stats  # noqa: PLC0415 - lazy: only this subcommand needs it
    from ..analysis.metrics import metrics_from_bag  # noqa: PLC0415 - lazy: only this subcommand needs it
    from ..bag import read_bag  # noqa: PLC0415 - lazy: only this subcommand needs it
    from ..scenario import load_scenario  # noqa: PLC0415 - lazy: only this subcommand needs it

    launcher = ros_module('arc_servo_ros.launcher', f'run `{ROS_HINT}` (after scripts/setup.sh) first')
    overrides = parse_set(args.overrides)
    if args.duration is not None:
        overrides = merge(overrides, {'run': {'duration': args.duration}})
    scenario = apply_overrides(load_scenario(args.scenario), overrides)
    duration = scenario.run.duration
    bag = args.bag or Path('bags') / f'{scenario.name}_{args.mode}_{time.strftime("%Y%m%d-%H%M%S")}'
    with launcher_errors():
        result = launcher.launch(scenario, mode=args.mode, duration=duration, bag=bag, plant=args.plant,
                                 progress=not args.quiet, rt_priority=args.rt_priority,
                                 node_params=parse_node_params(args.node_params), port=args.port,
                                 respawn=args.respawn, domain=args.domain_id, stall_timeout=args.stall_timeout,
                                 compose=args.compose, live=args.live, live_rate=args.live_rate,
                                 ros2_control=_ros2_control(args), loop_cpu=args.loop_cpu,
                                 sched_policy=args.sched_policy)
    try:
        data = read_bag(result.bag)
        metrics = metrics_from_bag(data) if len(data.topics.get(TOPIC_STATE, ())) else None
    except ArcServoError as exc:    # the run happened: its bag is what went wrong, not the usage
        print(f'{PROG} run: the run ended, but its bag {result.bag} cannot be analysed: {exc}', file=sys.stderr)
        return 1
    if metrics is None:
        print(f'{PROG} run: no /servo/state was recorded: the plant side ({args.plant}) never produced a '
              f'state{" (is the drive on " + str(args.port) + "?)" if args.plant == "driver" else ""}'
              f'{" (does the robot publish JointState of --joint?)" if args.plant == "ros2_control" else ""}; '
              f'see {result.bag / "logs"}', file=sys.stderr)
        return 1
    metrics['wall_time'] = result.wall_time
    metrics['real_time_factor'] = duration / result.wall_time if result.wall_time > 0 else None
    metrics['mode'] = args.mode
    metrics['loop'] = loop_stats(data, scenario.period)
    lost = data.custom_data.get('arc_servo.recorder_lost')
    metrics['recorder_lost'] = None if lost is None else int(lost)
    metrics['restarts'] = result.restarts
    warnings = record_lines(metrics, data.custom_data.get(STATUS_KEY), scenario.run)
    from ..analysis.health_report import diagnostics_lines, diagnostics_summary  # noqa: PLC0415 - lazy: as the other analysis imports

    metrics['diagnostics'] = diagnostics_summary(result.bag)
    (result.bag / METRICS_FILE).write_text(json.dumps(metrics, indent=2) + '\n')
    figs = []
    if not args.no_figures:
        from ..analysis.figures import plot_series  # noqa: PLC0415 - lazy: matplotlib only for figures
        from ..analysis.metrics import series_from_bag  # noqa: PLC0415 - lazy: as the import above

        figs = plot_series(series_from_bag(data), result.bag, metrics=metrics)   # the notes of these metrics
    print(f'{scenario.name}: node graph, {args.mode}, {duration:g} s in {result.wall_time:.1f} s wall -> {result.bag}')
    for line in summary_lines(metrics):
        print(line)
    for line in loop_lines(metrics['loop']) + diagnostics_lines(metrics['diagnostics']):
        print(line)
    for line in warnings:
        print(line)
    for name, count in result.restarts.items():
        print(f'  WARNING: {name} died and was respawned {count} time(s)')
    if metrics['recorder_lost']:
        print(f'  WARNING: the recorder lost {metrics["recorder_lost"]} messages (sequence gaps)')
    print(f'wrote {result.bag / METRICS_FILE}' + (f', {len(figs)} figures' if figs else ''))
    return outcome_code(metrics, envelope=False)     # 3 if the loop diverged (arc_servo.model.divergence)




def _add_params(p: argparse.ArgumentParser) -> None:
    p.add_argument('--scenario', default='paper', metavar='NAME|PATH', help='built-in name or YAML file')
    p.add_argument('--mode', choices=('realtime', 'lockstep'), default='realtime')
    p.add_argument('--duration', type=float, default=None, metavar='S')
    p.add_argument('--bag', type=Path, default=Path('bags/manual'), metavar='DIR', help='bag folder for the recorder')
    p.add_argument('--set', dest='overrides', action='append', default=[], metavar='SECTION.KEY=VALUE')
    p.add_argument('--plant', choices=('sim', 'driver', 'ros2_control'), default='sim',
                   help='plant-side node: plant_sim, servo_driver (with --port) or ros2_control_bridge (with --joint)')
    p.add_argument('--port', default=None, metavar='DEV', help='serial device of the drive (--plant driver)')
    _add_ros2_control(p)
    p.add_argument('--out', type=Path, required=True, metavar='FILE', help='params file to write')


def run_params(args: argparse.Namespace) -> int:
    """``arc-servo params``: write the ``--params-file`` of every node for a scenario."""
    from ..scenario import load_scenario  # noqa: PLC0415 - lazy: only this subcommand needs it

    params_file = ros_module('arc_servo_ros.params_file')
    overrides = parse_set(args.overrides)
    if args.duration is not None:
        overrides = merge(overrides, {'run': {'duration': args.duration}})
    sc = apply_overrides(load_scenario(args.scenario), overrides)
    if args.plant == 'driver' and not args.port:
        print(f'{PROG} params: --plant driver needs --port (the drive\'s serial device)', file=sys.stderr)
        return 2
    hw = _ros2_control(args)
    if hw is not None:
        launcher = ros_module('arc_servo_ros.launcher')
        try:
            hw = launcher.ros2_control_usage(args.plant, hw, args.mode, None, need_domain=False)
        except launcher.UsageError as exc:
            print(f'{PROG} params: {exc}', file=sys.stderr)
            return 2
    params = params_file.node_parameters(sc, args.mode, sc.run.duration, args.bag, 'manual', plant=args.plant,
                                         port=args.port, ros2_control=hw)
    # the loop nodes listen for `arc-servo start` only once matched with their partners; not
    # the recorder, which needs no stamp (`--expect 3` counts the loop nodes)
    loop = ros_module('arc_servo_ros.common').format_matched(ros_module('arc_servo_ros.monitor').LOOP_ENDPOINTS)
    for name in params:
        if name != 'recorder':
            params[name]['wait_matched'] = loop
    params_file.write_params_file(params, args.out)
    print(f'wrote {args.out} (nodes: {", ".join(params)})')
    return 0


def _add_start(p: argparse.ArgumentParser) -> None:
    p.add_argument('--delay', type=float, default=0.5, metavar='S',
                   help='t = 0 this many seconds after the stamp is published')
    p.add_argument('--wait', type=float, default=2.0, metavar='S',
                   help='seconds to keep the latched stamp available to late joiners')
    p.add_argument('--expect', type=int, default=0, metavar='N',
                   help='publish only once N nodes listen (3 in the graph: plant_sim or the driver, '
                        'arc_controller, trajectory; the recorder needs no stamp); exit 1 if they do '
                        'not within --timeout')
    p.add_argument('--timeout', type=float, default=30.0, metavar='S',
                   help='seconds to wait for --expect nodes (default 30)')


def run_start(args: argparse.Namespace) -> int:
    """``arc-servo start``: publish the latched start stamp (t = 0) for nodes started by hand."""
    monitor = ros_module('arc_servo_ros.monitor')
    if args.expect < 0 or not args.timeout > 0 or not args.delay >= 0 or not args.wait >= 0:   # NaN too
        print(f'{PROG} start: --expect, --delay and --wait must be >= 0, --timeout > 0', file=sys.stderr)
        return 2
    domain = os.environ.get('ROS_DOMAIN_ID', '0')
    published, n = monitor.publish_start(args.delay, args.wait, args.expect, args.timeout)
    if not published or n == 0:
        what = (f'only {n} of {args.expect} node(s) listened within {args.timeout:g} s: nothing published'
                if not published else 'no node got it')
        print(f'{PROG} start: {what} (ROS_DOMAIN_ID={domain}; are the nodes running, on this domain?)',
              file=sys.stderr)
        return 1
    print(f'start stamp published on ROS_DOMAIN_ID={domain}; {n} node(s) subscribed to /servo/start')
    return 0




def _add_replay(p: argparse.ArgumentParser) -> None:
    p.add_argument('bag', type=Path, metavar='BAG', help='a bag with /servo/state and /servo/desired')
    p.add_argument('--mode', choices=('realtime', 'lockstep'), default='realtime',
                   help='realtime: original timing; lockstep: each state waits for the previous command')
    p.add_argument('--rate', type=float, default=1.0, help='realtime playback speed factor')
    p.add_argument('--loop', action='store_true', help='play again at the end (t keeps increasing)')
    p.add_argument('--start', type=float, default=0.0, metavar='S', help='skip the first S seconds')
    p.add_argument('--clock', action='store_true', help='publish /clock')
    p.add_argument('--remap', action='append', default=[], metavar='FROM:=TO',
                   help='remap a player topic (then bring your own controller: --no-controller)')
    p.add_argument('--no-controller', action='store_true', help='play only; do not start arc_controller')
    p.add_argument('--check', action='store_true',
                   help='compare the new commands with the recorded ones (exit 1 above --tolerance)')
    p.add_argument('--tolerance', type=float, default=1e-9,
                   help='largest accepted |u_new - u_recorded| (default 1e-9)')
    p.add_argument('--domain-id', type=domain_id, default=None, metavar='N',
                   help='ROS_DOMAIN_ID to play on (default: a fresh one); with --no-controller, start your '
                        'controller on it (localhost discovery)')
    p.add_argument('--quiet', action='store_true', help='no progress output')
    _add_live(p)


def run_replay(args: argparse.Namespace) -> int:
    """``arc-servo replay BAG``: a fresh arc_controller against the recorded state and reference."""
    replay = ros_module('arc_servo_ros.replay')
    with launcher_errors():
        report = replay.replay(args.bag, mode=args.mode, rate=args.rate, loop=args.loop, start_offset=args.start,
                               clock=args.clock, check=args.check, remaps=args.remap,
                               controller=not args.no_controller, progress=not args.quiet, domain=args.domain_id,
                               live=args.live, live_rate=args.live_rate)
    print(f'replayed {report["states_sent"]} states of {args.bag} ({args.mode}); '
          f'{report["commands"]} commands came back')
    if args.check:
        diff = report['max_abs_u_diff']
        ok = diff is not None and diff <= args.tolerance and report['unmatched_commands'] == 0 \
            and report['commands'] == report['states_sent']
        print(f'check: max |u_new - u_recorded| = {diff:.3g} over {report["commands"]} commands '
              f'({report["unmatched_commands"]} without a recorded command) -> '
              + ('OK' if ok else f'FAILED (tolerance {args.tolerance:g})'))
        return 0 if ok else 1
    return 0


COMMANDS: dict[str, Subcommand] = {
    'run': Subcommand('run the ROS 2 node graph (separate processes), record an MCAP bag, '
                      'write metrics and figures into it', _add_run, run_graph),
    'replay': Subcommand('play a bag\'s state and reference to a fresh arc_controller (realtime or '
                         'lockstep), optionally checking the new commands against the recorded ones',
                         _add_replay, run_replay),
    'params': Subcommand('write the nodes\' --params-file for a scenario (to start nodes by hand)',
                         _add_params, run_params),
    'start': Subcommand('publish the start stamp t = 0 for nodes started by hand', _add_start, run_start),
}
"""The subcommands of this module (registered in :data:`arc_servo.cli.SUBCOMMANDS`)."""


# --------------------------------------------------------------------------
# the lockstep engine of `arc-servo compare` (the module stays importable without ROS)


def lockstep_runner() -> LockstepRunner:
    """The ``lockstep`` engine of the baseline study: one scenario on the node graph, lockstep mode.

    It wraps :func:`arc_servo_ros.launcher.launch` for
    :func:`arc_servo.analysis.study.run_study`, which does not import ROS itself.

    Returns:
        A :class:`~arc_servo.analysis.study.LockstepRunner`: the launcher's ``UsageError``
        (nothing started) becomes a ``LockstepUsageError``, its ``LaunchError`` (a node died,
        the run did not finish) a ``LockstepRunError``; Fast DDS shared memory is cleaned
        after every run.

    Raises:
        StudyError: The ROS 2 workspace is not available; raised here, so a study fails
            before its offline half rather than after it.
    """
    from ..analysis.study import LockstepRunError, LockstepUsageError, StudyError  # noqa: PLC0415 - lazy: only `compare`
    try:
        from arc_servo_ros import launcher  # noqa: PLC0415 - lazy: needs the ROS overlay, the CLI does not
    except ImportError as exc:
        raise StudyError(f'the lockstep half of the study needs the ROS 2 workspace ({exc}); '
                         'run `source scripts/env.sh` (after scripts/setup.sh), or pass --no-lockstep') from None

    def run(scenario: Scenario, bag: Path, *, progress: bool = False) -> None:
        try:
            launcher.launch(scenario, mode='lockstep', duration=scenario.run.duration, bag=bag, progress=progress)
        except launcher.UsageError as exc:
            raise LockstepUsageError(str(exc)) from None
        except launcher.LaunchError as exc:
            raise LockstepRunError(str(exc)) from None
        finally:
            clean_shm()

    return run
