"""``arc-servo run | params | start | replay``: the node graph.

The only module of the library that imports ``arc_servo_ros`` (lazily, so the rest of the
CLI works without ROS); it also hands the lockstep engine to ``arc-servo compare``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from ..errors import ArcServoError
from .common import (
    METRICS_FILE,
    PROG,
    Subcommand,
    apply_overrides,
    domain_id,
    loop_lines,
    merge,
    parse_node_params,
    parse_set,
    summary_lines,
)


def _add_run(p: argparse.ArgumentParser) -> None:
    p.add_argument('--mode', choices=('realtime', 'lockstep'), default='realtime',
                   help='realtime: wall-clock 1 kHz timers; lockstep: simulated time, deterministic')
    p.add_argument('--scenario', default='paper', metavar='NAME|PATH', help='built-in name or YAML file')
    p.add_argument('--duration', type=float, default=None, metavar='S', help='seconds (default: the scenario)')
    p.add_argument('--bag', type=Path, default=None, metavar='DIR',
                   help='bag folder to create (default: bags/<scenario>_<mode>_<time>)')
    p.add_argument('--plant', choices=('sim', 'driver'), default='sim',
                   help='plant-side node: sim (plant_sim) or driver (servo_driver: a serial drive on --port, '
                        'e.g. the virtual drive of `arc-servo device`; realtime only)')
    p.add_argument('--port', default=None, metavar='DEV', help='serial device of the drive (--plant driver)')
    p.add_argument('--respawn', action='append', default=[], metavar='NODE',
                   help='restart this node if it dies during the run (repeatable), as launch_ros respawn')
    p.add_argument('--set', dest='overrides', action='append', default=[], metavar='SECTION.KEY=VALUE',
                   help='override a scenario field (repeatable)')
    p.add_argument('--param', dest='node_params', action='append', default=[], metavar='NODE.NAME=VALUE',
                   help='set one node parameter that is not part of the scenario, e.g. '
                        'arc_controller.trigger=timer or trajectory.preview=0.05 (repeatable)')
    p.add_argument('--rt-priority', type=int, default=0, metavar='N',
                   help='run plant and controller under SCHED_FIFO priority N (1-99; needs root)')
    p.add_argument('--domain-id', type=domain_id, default=None, metavar='N',
                   help='ROS_DOMAIN_ID of the graph (default: a fresh one), e.g. to attach your own nodes')
    p.add_argument('--stall-timeout', type=float, default=None, metavar='S',
                   help='lockstep only: end the run as stalled after S wall seconds without progress '
                        '(default: LOCKSTEP_STALL of arc_servo_ros.launcher, 30 s)')
    p.add_argument('--no-figures', action='store_true', help='skip the figures')
    p.add_argument('--quiet', action='store_true', help='no progress output')


def run_graph(args: argparse.Namespace) -> int:
    """``arc-servo run``: the node graph as separate processes, recorded to an MCAP bag."""
    import time as _time  # noqa: PLC0415

    from ..analysis.loopstats import loop_stats  # noqa: PLC0415
    from ..analysis.metrics import metrics_from_bag  # noqa: PLC0415
    from ..bag import read_bag  # noqa: PLC0415
    from ..scenario import load_scenario  # noqa: PLC0415
    from ..shm import clean_shm  # noqa: PLC0415

    try:
        from arc_servo_ros.launcher import LaunchError, UsageError, launch  # noqa: PLC0415
    except ImportError as exc:
        print(f'{PROG} run: the ROS workspace is not available ({exc}); '
              'run `source scripts/env.sh` (after scripts/setup.sh) first', file=sys.stderr)
        return 2
    overrides = parse_set(args.overrides)
    if args.duration is not None:
        overrides = merge(overrides, {'run': {'duration': args.duration}})
    scenario = apply_overrides(load_scenario(args.scenario), overrides)
    duration = scenario.run.duration
    bag = args.bag or Path('bags') / f'{scenario.name}_{args.mode}_{_time.strftime("%Y%m%d-%H%M%S")}'
    try:
        result = launch(scenario, mode=args.mode, duration=duration, bag=bag, plant=args.plant,
                        progress=not args.quiet, rt_priority=args.rt_priority,
                        node_params=parse_node_params(args.node_params), port=args.port,
                        respawn=args.respawn, domain=args.domain_id, stall_timeout=args.stall_timeout)
    except UsageError as exc:          # nothing started
        print(f'{PROG} run: {exc}', file=sys.stderr)
        return 2
    except LaunchError as exc:         # a node died, or the run did not finish
        print(f'{PROG} run: {exc}', file=sys.stderr)
        return 1
    finally:
        clean_shm()
    from ..contract import TOPIC_STATE  # noqa: PLC0415

    try:
        data = read_bag(result.bag)
        metrics = metrics_from_bag(data) if len(data.topics.get(TOPIC_STATE, ())) else None
    except ArcServoError as exc:    # the run happened: its bag is what went wrong, not the usage
        print(f'{PROG} run: the run ended, but its bag {result.bag} cannot be analysed: {exc}', file=sys.stderr)
        return 1
    if metrics is None:
        print(f'{PROG} run: no /servo/state was recorded: the plant side ({args.plant}) never produced a '
              f'state{" (is the drive on " + str(args.port) + "?)" if args.plant == "driver" else ""}; '
              f'see {result.bag / "logs"}', file=sys.stderr)
        return 1
    metrics['wall_time'] = result.wall_time
    metrics['real_time_factor'] = duration / result.wall_time if result.wall_time > 0 else None
    metrics['mode'] = args.mode
    metrics['loop'] = loop_stats(data, scenario.period)
    lost = data.custom_data.get('arc_servo.recorder_lost')
    metrics['recorder_lost'] = None if lost is None else int(lost)
    metrics['restarts'] = result.restarts
    (result.bag / METRICS_FILE).write_text(json.dumps(metrics, indent=2) + '\n')
    figs = []
    if not args.no_figures:
        from ..analysis.figures import write_figures  # noqa: PLC0415

        figs = write_figures(data, result.bag)
    print(f'{scenario.name}: node graph, {args.mode}, {duration:g} s in {result.wall_time:.1f} s wall -> {result.bag}')
    for line in summary_lines(metrics):
        print(line)
    for line in loop_lines(metrics['loop']):
        print(line)
    for name, count in result.restarts.items():
        print(f'  WARNING: {name} died and was respawned {count} time(s)')
    if metrics['recorder_lost']:
        print(f'  WARNING: the recorder lost {metrics["recorder_lost"]} messages (sequence gaps)')
    print(f'wrote {result.bag / METRICS_FILE}' + (f', {len(figs)} figures' if figs else ''))
    return 0




def _add_params(p: argparse.ArgumentParser) -> None:
    p.add_argument('--scenario', default='paper', metavar='NAME|PATH', help='built-in name or YAML file')
    p.add_argument('--mode', choices=('realtime', 'lockstep'), default='realtime')
    p.add_argument('--duration', type=float, default=None, metavar='S')
    p.add_argument('--bag', type=Path, default=Path('bags/manual'), metavar='DIR', help='bag folder for the recorder')
    p.add_argument('--set', dest='overrides', action='append', default=[], metavar='SECTION.KEY=VALUE')
    p.add_argument('--plant', choices=('sim', 'driver'), default='sim',
                   help='plant-side node: plant_sim, or servo_driver (with --port)')
    p.add_argument('--port', default=None, metavar='DEV', help='serial device of the drive (--plant driver)')
    p.add_argument('--out', type=Path, required=True, metavar='FILE', help='params file to write')


def run_params(args: argparse.Namespace) -> int:
    """``arc-servo params``: write the ``--params-file`` of every node for a scenario."""
    from ..scenario import load_scenario  # noqa: PLC0415

    try:
        from arc_servo_ros.launcher import node_parameters, write_params_file  # noqa: PLC0415
    except ImportError as exc:
        print(f'{PROG} params: the ROS workspace is not available ({exc}); source scripts/env.sh', file=sys.stderr)
        return 2
    overrides = parse_set(args.overrides)
    if args.duration is not None:
        overrides = merge(overrides, {'run': {'duration': args.duration}})
    sc = apply_overrides(load_scenario(args.scenario), overrides)
    if args.plant == 'driver' and not args.port:
        print(f'{PROG} params: --plant driver needs --port (the drive\'s serial device)', file=sys.stderr)
        return 2
    params = node_parameters(sc, args.mode, sc.run.duration, args.bag, 'manual', plant=args.plant, port=args.port)
    write_params_file(params, args.out)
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
    try:
        from arc_servo_ros.launcher import publish_start  # noqa: PLC0415
    except ImportError as exc:
        print(f'{PROG} start: the ROS workspace is not available ({exc}); source scripts/env.sh', file=sys.stderr)
        return 2
    if args.expect < 0 or not args.timeout > 0 or not args.delay >= 0 or not args.wait >= 0:   # NaN too
        print(f'{PROG} start: --expect, --delay and --wait must be >= 0, --timeout > 0', file=sys.stderr)
        return 2
    domain = os.environ.get('ROS_DOMAIN_ID', '0')
    published, n = publish_start(args.delay, args.wait, args.expect, args.timeout)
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


def run_replay(args: argparse.Namespace) -> int:
    """``arc-servo replay BAG``: a fresh arc_controller against the recorded state and reference."""
    from ..shm import clean_shm  # noqa: PLC0415

    try:
        from arc_servo_ros.launcher import LaunchError, UsageError, replay  # noqa: PLC0415
    except ImportError as exc:
        print(f'{PROG} replay: the ROS workspace is not available ({exc}); source scripts/env.sh', file=sys.stderr)
        return 2
    try:
        report = replay(args.bag, mode=args.mode, rate=args.rate, loop=args.loop, start_offset=args.start,
                        clock=args.clock, check=args.check, remaps=args.remap,
                        controller=not args.no_controller, progress=not args.quiet, domain=args.domain_id)
    except UsageError as exc:          # nothing started
        print(f'{PROG} replay: {exc}', file=sys.stderr)
        return 2
    except LaunchError as exc:         # a node died, or the run did not finish
        print(f'{PROG} replay: {exc}', file=sys.stderr)
        return 1
    finally:
        clean_shm()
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
