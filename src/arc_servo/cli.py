"""The ``arc-servo`` command line.

Subcommands are registered in :data:`SUBCOMMANDS` (name → :class:`Subcommand`); adding one
(``run``, ``analyze``, ``bag`` …) means writing an ``add_arguments`` and a ``run`` function
and one entry there, nothing else. Every handler returns an exit code; a library error
(:class:`~arc_servo.errors.ArcServoError`) is printed as one line on stderr and gives 2.

Examples::

    arc-servo simulate --scenario paper --out runs/paper
    arc-servo simulate --scenario paper --duration 5 --set controller.lambda=40 --out runs/l40
    arc-servo scenarios
    arc-servo scenario show paper
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import yaml

from .errors import ArcServoError, BagError, ContractError, ScenarioError
from .robust import ROBUST_KINDS

PROG = 'arc-servo'
BAG_DIR = 'bag'
"""Name of the rosbag2 directory inside ``--out``."""
METRICS_FILE = 'metrics.json'


@dataclass(frozen=True)
class Subcommand:
    """A subcommand of ``arc-servo``.

    Attributes:
        help: One-line help.
        add_arguments: Adds the options to the subcommand's parser.
        run: Handler ``run(args) -> exit code``.
    """

    help: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]


# --------------------------------------------------------------------------
# overrides


def _numbers(value: Any) -> Any:
    """YAML 1.1 reads ``1e-4`` (no dot) as a string; on the command line it means a number."""
    if isinstance(value, list):
        return [_numbers(v) for v in value]
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            return value
    return value


def parse_set(items: Sequence[str]) -> dict[str, Any]:
    """Parse ``--set section.key[.sub]=value`` items into a nested mapping.

    Values are parsed with ``yaml.safe_load`` (``40`` → int, ``[1, 2]`` → list, ``none`` → str).

    Args:
        items: The ``--set`` arguments.

    Returns:
        ``{'controller': {'lambda': 40}, …}``; a key without a dot sets a top-level entry.

    Raises:
        ScenarioError: An item without ``=`` or with an empty key, or a value that is no YAML.
    """
    out: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition('=')
        key = key.strip()
        if not sep or not key or any(not p for p in key.split('.')):
            raise ScenarioError(key, f'--set expects section.key=value, got {item!r}')
        try:
            value = _numbers(yaml.safe_load(text))
        except yaml.YAMLError as exc:
            raise ScenarioError(key, f'value {text!r} is no valid YAML: {exc}') from None
        *path, last = key.split('.')
        node = out
        for i, part in enumerate(path):
            nxt = node.setdefault(part, {})
            if not isinstance(nxt, dict):
                raise ScenarioError('.'.join(path[:i + 1]), f'--set {item!r} conflicts with an earlier --set')
            node = nxt
        node[last] = value
    return out


def _merge(base: Any, upd: Any) -> Any:
    if isinstance(base, dict) and isinstance(upd, Mapping):
        out = dict(base)
        for k, v in upd.items():
            out[k] = _merge(base.get(k), v)
        return out
    return upd


def apply_overrides(scenario: Any, overrides: Mapping[str, Any]) -> Any:
    """Apply nested overrides through :meth:`~arc_servo.scenario.Scenario.with_overrides`.

    with_overrides merges one level deep; a deeper path (``plant.backlash.m``) is merged
    into a copy of the whole section first, so the other keys of ``backlash`` survive.

    Args:
        scenario: A :class:`~arc_servo.scenario.Scenario`.
        overrides: Output of :func:`parse_set` (possibly merged with option values).

    Returns:
        The new, validated scenario.

    Raises:
        ScenarioError: An invalid value, naming the field.
    """
    if not overrides:
        return scenario
    current = scenario.to_dict()
    sections = {}
    for sec, upd in overrides.items():
        if isinstance(upd, Mapping) and isinstance(current.get(sec), dict):
            sections[sec] = {k: _merge(current[sec].get(k), v) for k, v in upd.items()}
        else:
            sections[sec] = upd
    return scenario.with_overrides(**sections)


# --------------------------------------------------------------------------
# simulate


def _add_simulate(p: argparse.ArgumentParser) -> None:
    p.add_argument('--scenario', required=True, metavar='NAME|PATH',
                   help='built-in scenario name (see `arc-servo scenarios`) or a YAML file')
    p.add_argument('--duration', type=float, metavar='S',
                   help='seconds to simulate (sets run.duration; default: the scenario\'s)')
    p.add_argument('--out', required=True, type=Path, metavar='DIR',
                   help=f'output directory: DIR/{BAG_DIR} (rosbag2), DIR/{METRICS_FILE}, figures')
    p.add_argument('--robust', choices=ROBUST_KINDS,
                   help='robust term u_s2 (sets controller.robust): sampled (default), '
                        'remark1 (literal (18)), none')
    p.add_argument('--set', dest='overrides', action='append', default=[], metavar='SECTION.KEY=VALUE',
                   help='override a scenario entry, e.g. controller.lambda=40 (repeatable)')
    p.add_argument('--no-figures', action='store_true', help='do not draw the figures')
    p.add_argument('--force', action='store_true', help=f'replace an existing DIR/{BAG_DIR}')


def _fmt(v: Any, spec: str = '.4g') -> str:
    return 'n/a' if v is None else format(v, spec)


def summary_lines(m: Mapping[str, Any]) -> list[str]:
    """Short human-readable summary of a metrics dict (:func:`arc_servo.metrics.compute_metrics`)."""
    w = m['window']
    lines = [f"window {w['rule']}: {m['samples_window']} of {m['samples']} samples"
             + ('' if m['samples_window'] else ' (empty: duration <= run.transient)')]
    lines.append(f"  max|e| {_fmt(m['e_max_abs'])}   rms e {_fmt(m['e_rms'])}   "
                 f"max|s| {_fmt(m['s_max_abs_window'])}")
    lines.append(f"  max|u| {_fmt(m['u_max_abs'])} (window {_fmt(m['u_max_abs_window'])})   "
                 f"chatter rms du {_fmt(m['du_rms_window'])}")
    lines.append(f"  |s| <= envelope: {_fmt(m['envelope_frac_inside'], '.3f')} "
                 f"(window {_fmt(m['envelope_frac_inside_window'], '.3f')});   "
                 f"<= (19) with eps={m['paper19_epsilon']:g}: {_fmt(m['paper19_frac_inside'], '.3f')}")
    lines.append(f"  in backlash gap: {_fmt(m['gap_fraction'], '.3f')}   "
                 f"wall {_fmt(m['wall_time'], '.3f')} s   real-time factor {_fmt(m['real_time_factor'], '.1f')}")
    if m.get('u_limited_fraction'):
        lines.append(f"  WARNING: {m['u_limited_fraction']:.3f} of the commands exceeded the actuator limit "
                     '(safety.u_limit) and were clamped')
    return lines


def run_simulate(args: argparse.Namespace) -> int:
    """``arc-servo simulate``: run a scenario offline, write bag, metrics and figures.

    Args:
        args: Parsed options.

    Returns:
        Exit code 0.

    Raises:
        ArcServoError: Invalid scenario or override, output bag exists, writing fails.
    """
    from .metrics import metrics_from_result  # noqa: PLC0415
    from .scenario import load_scenario  # noqa: PLC0415
    from .simbag import write_result_bag  # noqa: PLC0415
    from .simulate import simulate  # noqa: PLC0415

    overrides = parse_set(args.overrides)
    if args.robust is not None:
        overrides = _merge(overrides, {'controller': {'robust': args.robust}})
    if args.duration is not None:
        # Recorded in the configuration, so the bag's custom_data describes this run.
        overrides = _merge(overrides, {'run': {'duration': args.duration}})
    scenario = apply_overrides(load_scenario(args.scenario), overrides)
    out: Path = args.out
    bag_path = out / BAG_DIR
    if bag_path.exists():
        if not args.force:
            raise BagError(f'{bag_path} exists already; choose another --out or pass --force to replace it')
    res = simulate(scenario)
    # Only now touch the output, so a failed run leaves an existing bag in place.
    if bag_path.exists():
        shutil.rmtree(bag_path)
    out.mkdir(parents=True, exist_ok=True)
    write_result_bag(res, bag_path)
    metrics = metrics_from_result(res)
    metrics['diverged_at'] = res.extra.get('diverged_at')
    (out / METRICS_FILE).write_text(json.dumps(metrics, indent=2) + '\n')
    figs = []
    if not args.no_figures:
        from .figures import write_figures  # noqa: PLC0415

        figs = write_figures(res, out)
    print(f'{scenario.name}: {metrics["duration"]:g} s, robust={metrics["robust"]} -> {out}')
    for line in summary_lines(metrics):
        print(line)
    print(f'wrote {bag_path}, {out / METRICS_FILE}' + (f', {len(figs)} figures' if figs else ''))
    if res.extra.get('diverged_at') is not None:
        # The literal (18) at T = 1 ms, for instance: the record up to the blow-up is kept.
        print(f'{PROG} simulate: the closed loop DIVERGED at t = {res.extra["diverged_at"]:g} s '
              f'({res.extra["diverged_reason"]}); see docs/robust_term.md', file=sys.stderr)
        return 3
    return 0


# --------------------------------------------------------------------------
# run (the node graph)


def _domain_id(text: str) -> int:
    """argparse type of ``--domain-id``: 0–101 (the range Fast DDS supports on Linux)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'not an integer: {text!r}') from None
    if not 0 <= v <= 101:
        raise argparse.ArgumentTypeError(f'{v} is outside 0-101')
    return v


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
    p.add_argument('--domain-id', type=_domain_id, default=None, metavar='N',
                   help='ROS_DOMAIN_ID of the graph (default: a fresh one), e.g. to attach your own nodes')
    p.add_argument('--stall-timeout', type=float, default=None, metavar='S',
                   help='lockstep only: end the run as stalled after S wall seconds without progress '
                        '(default: LOCKSTEP_STALL of arc_servo_ros.launcher, 30 s)')
    p.add_argument('--no-figures', action='store_true', help='skip the figures')
    p.add_argument('--quiet', action='store_true', help='no progress output')


def run_graph(args: argparse.Namespace) -> int:
    """``arc-servo run``: the node graph as separate processes, recorded to an MCAP bag."""
    import time as _time  # noqa: PLC0415

    from .bag import read_bag  # noqa: PLC0415
    from .loopstats import loop_stats  # noqa: PLC0415
    from .metrics import metrics_from_bag  # noqa: PLC0415
    from .scenario import load_scenario  # noqa: PLC0415
    from .shm import clean_shm  # noqa: PLC0415

    try:
        from arc_servo_ros.launcher import LaunchError, UsageError, launch  # noqa: PLC0415
    except ImportError as exc:
        print(f'{PROG} run: the ROS workspace is not available ({exc}); '
              'run `source scripts/env.sh` (after scripts/setup.sh) first', file=sys.stderr)
        return 2
    overrides = parse_set(args.overrides)
    if args.duration is not None:
        overrides = _merge(overrides, {'run': {'duration': args.duration}})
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
    from .contract import TOPIC_STATE  # noqa: PLC0415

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
        from .figures import write_figures  # noqa: PLC0415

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


def parse_node_params(items: Sequence[str]) -> dict[str, dict[str, Any]]:
    """``['arc_controller.trigger=timer']`` -> ``{'arc_controller': {'trigger': 'timer'}}``.

    Raises:
        ScenarioError: An item without ``NODE.NAME=VALUE`` form.
    """
    out: dict[str, dict[str, Any]] = {}
    for item in items:
        key, sep, value = item.partition('=')
        node, dot, name = key.partition('.')
        if not sep or not dot or not node or not name:
            raise ScenarioError('--param', f'expected NODE.NAME=VALUE, got {item!r}')
        out.setdefault(node, {})[name] = _numbers(yaml.safe_load(value))
    return out


def loop_lines(loop: dict[str, Any]) -> list[str]:
    """Human-readable lines of :func:`~arc_servo.loopstats.loop_stats`."""
    lines = ['  rates (Hz): ' + ', '.join(f'{k.rsplit("/", 1)[-1]} {v:.1f}' for k, v in loop['rates'].items()
                                      if v is not None)]
    if 'on_time_fraction' in loop:
        lat = loop['latency']
        ms = (lambda v: f'{v * 1e3:.3f} ms' if v is not None else 'n/a')
        lines.append(f'  on time: {loop["on_time_fraction"]:.4f} of cycles; late commands {loop["late_commands"]}, '
                     f'missed cycles {loop["missed_cycles"]}, invalid commands {loop["invalid_commands"]}')
        lines.append(f'  state->command latency: median {ms(lat["median"])}, p99 {ms(lat["p99"])}, '
                     f'max {ms(lat["max"])}')
        st = loop['stalls']
        lines.append(f'  stalls > {st["threshold"] * 1e3:.0f} ms: {st["count"]}, longest {ms(st["longest"])}')
        if 'skipped_states' in loop:
            lines.append(f'  states no command answered: {loop["skipped_states"]}')
        wd = loop.get('watchdog')
        if wd is not None:
            lines.append(f'  watchdog: {wd["trips"]} trips, {wd["safe_cycles"]} cycles ({ms(wd["safe_time"])}) '
                         f'at the safe command; {wd["limited_commands"]} commands clamped at the actuator limit')
    return lines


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
    from .scenario import load_scenario  # noqa: PLC0415

    try:
        from arc_servo_ros.launcher import node_parameters, write_params_file  # noqa: PLC0415
    except ImportError as exc:
        print(f'{PROG} params: the ROS workspace is not available ({exc}); source scripts/env.sh', file=sys.stderr)
        return 2
    overrides = parse_set(args.overrides)
    if args.duration is not None:
        overrides = _merge(overrides, {'run': {'duration': args.duration}})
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


def _add_analyze(p: argparse.ArgumentParser) -> None:
    p.add_argument('bags', nargs='+', type=Path, metavar='BAG', help='rosbag2 folders (offline, graph or hardware runs)')
    p.add_argument('--out', type=Path, default=None, metavar='DIR',
                   help='where to write (default: each bag\'s own folder; the comparison of several '
                        'bags goes to DIR, default ./comparison)')
    p.add_argument('--labels', nargs='+', default=None, metavar='LABEL', help='names of the runs in the comparison')
    p.add_argument('--no-figures', action='store_true', help='metrics only')


def run_analyze(args: argparse.Namespace) -> int:
    """``arc-servo analyze BAG [BAG…]``: metrics.json and figures from bags alone, and a comparison."""
    from .bag import SOURCE_KEY, read_bag  # noqa: PLC0415
    from .compare import Run, metrics_table, write_comparison  # noqa: PLC0415
    from .contract import TOPIC_PLANT_TIMING  # noqa: PLC0415
    from .loopstats import loop_stats  # noqa: PLC0415
    from .metrics import compute_metrics, series_from_bag  # noqa: PLC0415

    labels = args.labels or [b.name for b in args.bags]
    if len(labels) != len(args.bags):
        raise ScenarioError('--labels', f'{len(labels)} labels for {len(args.bags)} bags')
    runs = []
    for bag_path, label in zip(args.bags, labels):
        data = read_bag(bag_path)
        series = series_from_bag(data)
        metrics = compute_metrics(series)
        if TOPIC_PLANT_TIMING in data.topics and len(data.topics[TOPIC_PLANT_TIMING]) > 1:
            metrics['loop'] = loop_stats(data, float(series.config['controller']['period']))
        outdir = bag_path if args.out is None else (args.out / label if len(args.bags) > 1 else args.out)
        outdir.mkdir(parents=True, exist_ok=True)
        (outdir / METRICS_FILE).write_text(json.dumps(metrics, indent=2) + '\n')
        figs = []
        if not args.no_figures:
            from .figures import plot_series  # noqa: PLC0415

            figs = plot_series(series, outdir)
        print(f'{label}: {bag_path} ({data.custom_data.get(SOURCE_KEY, "unknown source")}, '
              f'{"with" if series.has_truth else "no"} plant truth) -> {outdir / METRICS_FILE}'
              + (f', {len(figs)} figures' if figs else ''))
        for line in summary_lines(metrics):
            print(line)
        if 'loop' in metrics:
            for line in loop_lines(metrics['loop']):
                print(line)
        runs.append(Run(label, series, metrics, data.custom_data.get(SOURCE_KEY, '')))
    if len(runs) > 1:
        outdir = args.out or Path('comparison')
        if args.no_figures:
            outdir.mkdir(parents=True, exist_ok=True)
            (outdir / 'comparison.md').write_text('# Comparison\n\n' + metrics_table(runs))
        else:
            write_comparison(runs, outdir)
        print(f'comparison of {len(runs)} runs -> {outdir / "comparison.md"}')
        print(metrics_table(runs), end='')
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
    p.add_argument('--domain-id', type=_domain_id, default=None, metavar='N',
                   help='ROS_DOMAIN_ID to play on (default: a fresh one); with --no-controller, start your '
                        'controller on it (localhost discovery)')
    p.add_argument('--quiet', action='store_true', help='no progress output')


def run_replay(args: argparse.Namespace) -> int:
    """``arc-servo replay BAG``: a fresh arc_controller against the recorded state and reference."""
    from .shm import clean_shm  # noqa: PLC0415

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


def _add_bag(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest='action', metavar='ACTION', required=True)
    info = sub.add_parser('info', help='topics, message counts, duration, custom_data keys, ok or damaged '
                                       '(exit 1 if damaged)')
    info.add_argument('bag', type=Path, metavar='DIR', help='bag folder')
    rep = sub.add_parser('repair', help='recover a bag whose recorder was killed (no metadata.yaml, '
                                        'truncated MCAP) up to its last flushed data')
    rep.add_argument('bag', type=Path, metavar='DIR', help='bag folder (repaired in place, originals '
                                                           'kept as *.damaged, unless --out)')
    rep.add_argument('--out', type=Path, default=None, metavar='DIR2',
                     help='write the repaired bag here instead and leave DIR unchanged')


def run_bag(args: argparse.Namespace) -> int:
    """``arc-servo bag info|repair DIR``: inspect a bag, or repair one whose writer was killed.

    Args:
        args: Parsed options.

    Returns:
        Exit code: 0 (``info`` of a damaged bag: 1).

    Raises:
        BagError: No bag folder, no MCAP file, nothing recoverable, ``--out`` exists.
    """
    from .bag import read_bag  # noqa: PLC0415
    from .contract import TOPIC_STATE  # noqa: PLC0415
    from .repair import TopicInfo, bag_info, repair_bag  # noqa: PLC0415

    if args.action == 'info':
        info = bag_info(args.bag)
        lines = info.lines()
        if info.ok and info.topics.get(TOPIC_STATE, TopicInfo('', 0)).count:
            # the experiment's own time base (t), which in lockstep runs faster than the wall clock
            at = next(i for i, line in enumerate(lines) if line.startswith('duration:')) + 1
            try:
                t = read_bag(args.bag, topics=[TOPIC_STATE])[TOPIC_STATE]['t']
            except (BagError, ContractError, KeyError) as exc:
                lines.insert(at, f'experiment: unknown ({TOPIC_STATE} has no readable t: {exc})')
            else:
                lines.insert(at, f'experiment: t = {t.min():.3f} .. {t.max():.3f} s ({len(t)} states)')
        print('\n'.join(lines))
        return 0 if info.ok else 1
    print('\n'.join(repair_bag(args.bag, out=args.out).lines()))
    return 0


def _add_montecarlo(p: argparse.ArgumentParser) -> None:
    p.add_argument('--scenario', default='paper', metavar='NAME|PATH',
                   help='scenario whose uncertainty box is sampled (built-in name or YAML file)')
    p.add_argument('--n', type=int, default=1000, metavar='N', help='number of plants drawn (default 1000)')
    p.add_argument('--seed', type=int, default=1, help='seed of numpy.random.default_rng (default 1)')
    p.add_argument('--duration', type=float, default=None, metavar='S',
                   help='seconds per plant (default: the scenario\'s run.duration)')
    p.add_argument('--worst', type=int, default=5, metavar='K',
                   help='write the K plants with the largest max|e| (and up to K diverged ones) '
                        'as scenario files (default 5)')
    p.add_argument('--out', required=True, type=Path, metavar='DIR',
                   help='output directory: summary.json, per_plant.csv, histograms.png, worst/*.yaml')
    p.add_argument('--set', dest='overrides', action='append', default=[], metavar='SECTION.KEY=VALUE',
                   help='override a scenario entry before sampling, e.g. plant.substeps=1 (repeatable)')
    p.add_argument('--verify', action='store_true',
                   help='re-run each worst case with the single-plant simulator and compare max|e|')
    p.add_argument('--no-figures', action='store_true', help='do not draw histograms.png')
    p.add_argument('--quiet', action='store_true', help='no progress bar')
    p.add_argument('--force', action='store_true', help='overwrite the results of an earlier run in DIR')


def run_montecarlo(args: argparse.Namespace) -> int:
    """``arc-servo montecarlo``: N plants from the uncertainty box through the batch simulator.

    Args:
        args: Parsed options.

    Returns:
        Exit code 0 (1 if ``--verify`` finds a worst case that does not reproduce).

    Raises:
        ArcServoError: Invalid scenario, override or option, results already in DIR.
    """
    from . import montecarlo as mc  # noqa: PLC0415
    from .scenario import load_scenario  # noqa: PLC0415

    scenario = apply_overrides(load_scenario(args.scenario), parse_set(args.overrides))
    out: Path = args.out
    if (out / mc.SUMMARY_FILE).exists() and not args.force:
        raise ArcServoError(f'{out / mc.SUMMARY_FILE} exists already; choose another --out or pass --force')
    bar = None if args.quiet else mc.progress_bar(scenario.period)
    try:
        result = mc.run_montecarlo(scenario, args.n, args.seed, args.duration, args.worst, progress=bar)
    finally:
        if bar is not None:
            sys.stderr.write('\n')
    out.mkdir(parents=True, exist_ok=True)
    worst_dir = out / mc.WORST_DIR
    if args.force and worst_dir.is_dir():
        for old in worst_dir.glob('*.yaml'):     # files of the earlier run
            old.unlink()
    summary = result.summary()
    files = mc.write_worst_cases(result, worst_dir)
    summary['worst_files'] = [str(f) for f in files]
    status = 0
    if args.verify:
        summary['verify'] = mc.verify_worst(result)
        status = 0 if all(chk['ok'] for chk in summary['verify']) else 1
    (out / mc.SUMMARY_FILE).write_text(json.dumps(summary, indent=2) + '\n')
    mc.write_per_plant_csv(result, out / mc.PER_PLANT_FILE)
    if not args.no_figures:
        mc.write_histograms(result, out / mc.HISTOGRAM_FILE)
    for line in mc.summary_table(summary):
        print(line)
    for case in result.worst:
        tag = 'DIVERGED' if case.diverged else f'max|e| {case.e_max_abs:.4g}'
        print(f'  worst: {worst_dir / (case.name + ".yaml")}  ({tag}'
              + (', a parameter moved into its box by rounding' if case.clipped else '') + ')')
    for chk in summary.get('verify', []):
        d = chk['abs_diff']
        print(f"  verify {chk['name']}: single run max|e| {_fmt(chk['single_e_max_abs'])}, "
              f"|diff| {_fmt(d, '.3g')} -> {'OK' if chk['ok'] else 'MISMATCH'}")
    print(f'wrote {out / mc.SUMMARY_FILE}, {out / mc.PER_PLANT_FILE}'
          + ('' if args.no_figures else f', {out / mc.HISTOGRAM_FILE}') + f', {len(files)} files in {worst_dir}')
    return status


def _add_compare(p: argparse.ArgumentParser) -> None:
    p.add_argument('--scenario', default='paper', metavar='NAME|PATH',
                   help='base scenario (built-in name or YAML file; default paper)')
    p.add_argument('--duration', type=float, default=20.0, metavar='S', help='seconds per case (default 20)')
    p.add_argument('--out', type=Path, default=Path('bags/compare'), metavar='DIR',
                   help='bags (DIR/noise_<off|on>/<controller>_<engine>), summary.json, comparison.md, '
                        'figures (default bags/compare)')
    p.add_argument('--set', dest='overrides', action='append', default=[], metavar='SECTION.KEY=VALUE',
                   help='override a base-scenario entry for every case (repeatable)')
    flags = {'--no-lockstep': 'offline simulator only (no ROS needed)',
             '--docs': 'also write the table into docs/comparison.md (between its markers) and the '
                       'figures to docs/figures/compare_*.png',
             '--no-figures': 'no figures in DIR', '--force': 'replace the bags of an earlier study in DIR',
             '--quiet': 'no per-case progress lines'}
    for flag, text in flags.items():
        p.add_argument(flag, action='store_true', help=text)


def run_compare(args: argparse.Namespace) -> int:
    """``arc-servo compare``: ARC and the baselines, noise off/on, offline and lockstep.

    Args:
        args: Parsed options.

    Returns:
        Exit code 0; 1 if offline and lockstep disagree (above 1e-9) for some controller.

    Raises:
        ArcServoError: Invalid scenario or option, bags in the way, no ROS for the lockstep half.
    """
    from . import study as st  # noqa: PLC0415
    from .scenario import load_scenario  # noqa: PLC0415

    base = apply_overrides(load_scenario(args.scenario), parse_set(args.overrides))
    if args.duration <= base.run.transient:
        print(f'{PROG} compare: warning: --duration {args.duration:g} s <= run.transient = {base.run.transient:g} s: '
              'the metrics window is empty (lower it with --set run.transient=...)', file=sys.stderr)
    say = None if args.quiet else (lambda line: print(line, file=sys.stderr, flush=True))
    result = st.run_study(base, args.duration, args.out, lockstep=not args.no_lockstep, force=args.force,
                          progress=say)
    files = st.write_outputs(result, args.out, figures=not args.no_figures)
    if args.docs:
        cmd = f'{PROG} compare --scenario {args.scenario} --duration {args.duration:g} --docs' \
            + (' --no-lockstep' if args.no_lockstep else '')
        files += st.update_docs(result, Path('docs') / 'comparison.md', Path('docs') / 'figures', cmd)
    for line in st.describe(result):
        print(line)
    print('wrote ' + ', '.join(str(f) for f in files))
    if result.agreement and not st.agreement_ok(result):
        print(f'{PROG} compare: offline and lockstep runs DISAGREE (see the agreement table)', file=sys.stderr)
        return 1
    return 0


def _add_device(p: argparse.ArgumentParser) -> None:
    from .device import DEFAULT_LINK  # noqa: PLC0415

    p.add_argument('--scenario', default='paper', metavar='NAME|PATH', help='built-in name or YAML file')
    p.add_argument('--link', default=DEFAULT_LINK, metavar='PATH',
                   help=f'symlink to the pseudo-terminal, the "serial port" (default {DEFAULT_LINK})')
    p.add_argument('--u-limit', type=float, default=None, metavar='U',
                   help='largest |u| applied; beyond it u is clamped and LIMITED set '
                        '(default: the scenario\'s safety.u_limit)')
    p.add_argument('--watchdog', type=float, default=None, metavar='S',
                   help='apply --safe-u after S seconds without a valid command (default: safety.watchdog, 0.02)')
    p.add_argument('--safe-u', type=float, default=None, metavar='U',
                   help='input applied by the watchdog (default: safety.safe_u, 0)')
    p.add_argument('--duration', type=float, default=None, metavar='S',
                   help='seconds to run (default: until SIGINT/SIGTERM)')
    p.add_argument('--set', dest='overrides', action='append', default=[], metavar='SECTION.KEY=VALUE',
                   help='override a scenario entry, e.g. plant.backlash.m=1.0 (repeatable)')


def run_device(args: argparse.Namespace) -> int:
    """``arc-servo device``: the simulated plant as a serial servo drive behind a pseudo-terminal.

    Args:
        args: Parsed options.

    Returns:
        Exit code 0 (3 if the simulated plant diverged).

    Raises:
        ArcServoError: Invalid scenario, override or option; no pseudo-terminal or link.
    """
    import signal  # noqa: PLC0415

    from .device import DeviceConfig, VirtualServo  # noqa: PLC0415
    from .scenario import load_scenario  # noqa: PLC0415

    scenario = apply_overrides(load_scenario(args.scenario), parse_set(args.overrides))
    sf = scenario.safety
    pick = (lambda v, default: default if v is None else v)  # noqa: E731
    config = DeviceConfig(link=args.link, u_limit=pick(args.u_limit, sf.u_limit),
                          watchdog=pick(args.watchdog, sf.watchdog), safe_u=pick(args.safe_u, sf.safe_u),
                          duration=args.duration)
    servo = VirtualServo(scenario, config)
    old = {sig: signal.signal(sig, lambda *_: servo.stop()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        slave = servo.open()
        print(f'{PROG} device: {scenario.name} (n={servo.spec.n}, period {servo.period_us} us) on '
              f'{config.link} -> {slave}', flush=True)
        stats = servo.run()
    finally:
        servo.close()
        for sig, handler in old.items():
            signal.signal(sig, handler)
    print(f'{PROG} device: {stats.summary()}', flush=True)
    return 3 if stats.diverged else 0


# --------------------------------------------------------------------------
# scenarios


def _add_scenarios(p: argparse.ArgumentParser) -> None:
    del p   # no options


def run_scenarios(args: argparse.Namespace) -> int:
    """``arc-servo scenarios``: list the built-in scenarios with their descriptions."""
    from .scenario import builtin_scenarios, load_scenario  # noqa: PLC0415

    del args
    for name in builtin_scenarios():
        desc = ' '.join(load_scenario(name).description.split())
        print(f'{name}\t{desc}' if desc else name)
    return 0


def _add_scenario(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest='action', metavar='ACTION', required=True)
    show = sub.add_parser('show', help='print the normalised scenario (defaults filled in) as YAML')
    show.add_argument('name', metavar='NAME|PATH')


def run_scenario(args: argparse.Namespace) -> int:
    """``arc-servo scenario show NAME``: print the normalised YAML."""
    from .scenario import load_scenario  # noqa: PLC0415

    cfg = load_scenario(args.name).to_dict()
    sys.stdout.write(yaml.safe_dump(cfg, sort_keys=False, allow_unicode=True, width=100))
    return 0


SUBCOMMANDS: dict[str, Subcommand] = {
    'simulate': Subcommand('run a scenario offline; write bag, metrics.json and figures',
                           _add_simulate, run_simulate),
    'run': Subcommand('run the ROS 2 node graph (separate processes), record an MCAP bag, '
                      'write metrics and figures into it', _add_run, run_graph),
    'analyze': Subcommand('metrics.json and figures for any bag, from the bag alone; with several bags '
                          'also a comparison table and overlaid plots', _add_analyze, run_analyze),
    'replay': Subcommand('play a bag\'s state and reference to a fresh arc_controller (realtime or '
                         'lockstep), optionally checking the new commands against the recorded ones',
                         _add_replay, run_replay),
    'bag': Subcommand('inspect a bag (`bag info DIR`) or repair one whose recorder was killed '
                      '(`bag repair DIR [--out DIR2]`)', _add_bag, run_bag),
    'params': Subcommand('write the nodes\' --params-file for a scenario (to start nodes by hand)',
                         _add_params, run_params),
    'start': Subcommand('publish the start stamp t = 0 for nodes started by hand', _add_start, run_start),
    'device': Subcommand('virtual servo drive: the scenario\'s plant behind a pseudo-terminal, speaking '
                         'the serial protocol (docs/protocol.md)', _add_device, run_device),
    'scenarios': Subcommand('list the built-in scenarios', _add_scenarios, run_scenarios),
    'scenario': Subcommand('inspect a scenario (`scenario show NAME`)', _add_scenario, run_scenario),
    'montecarlo': Subcommand('Monte Carlo over the uncertainty box with the batch simulator: '
                             'distributions of tracking error and envelope violations, worst cases '
                             'as scenario files', _add_montecarlo, run_montecarlo),
    'compare': Subcommand('comparison study: ARC and the baselines (ARC without robust term, PID, smooth '
                          'inverse), noise off/on, offline and lockstep; table, figures, agreement check',
                          _add_compare, run_compare),
}
"""Extension point: subcommand name → definition (``run``, ``analyze``, ``bag`` go here)."""


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every entry of :data:`SUBCOMMANDS`."""
    parser = argparse.ArgumentParser(prog=PROG, description='Adaptive robust control of a plant '
                                     'behind an unknown backlash: simulation and analysis.')
    sub = parser.add_subparsers(dest='command', metavar='COMMAND', required=True)
    for name, cmd in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=cmd.help, description=cmd.help)
        cmd.add_arguments(p)
        p.set_defaults(_handler=cmd.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``arc-servo``.

    Args:
        argv: Arguments without the program name (default: ``sys.argv[1:]``).

    Returns:
        Exit code: 0 success, 2 usage or library error.
    """
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:   # argparse: --help (0) or a usage error (2)
        return exc.code if isinstance(exc.code, int) else 2
    try:
        return int(args._handler(args))
    except KeyboardInterrupt:      # Ctrl-C: the launcher has stopped its nodes on the way out
        print(f'{PROG}: interrupted', file=sys.stderr)
        return 130
    except ArcServoError as exc:
        msg = ' '.join(str(exc).split())
        print(f'{PROG}: error: {msg}', file=sys.stderr)
        return 2


if __name__ == '__main__':  # pragma: no cover
    sys.exit(main())
