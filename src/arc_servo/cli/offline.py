"""``arc-servo simulate`` and ``arc-servo montecarlo``: the offline simulators (no ROS)."""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path

from ..control.robust import ROBUST_KINDS
from ..errors import ArcServoError, BagError
from .common import (
    BAG_DIR,
    EXIT_DIVERGED,
    EXIT_ENVELOPE_VIOLATED,
    METRICS_FILE,
    PROG,
    Subcommand,
    apply_overrides,
    fmt,
    merge,
    outcome_code,
    parse_set,
    summary_lines,
)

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




def run_simulate(args: argparse.Namespace) -> int:
    """``arc-servo simulate``: run a scenario offline, write bag, metrics and figures.

    Args:
        args: Parsed options.

    Returns:
        :func:`~arc_servo.cli.common.outcome_code`: 0; :data:`~arc_servo.cli.common.EXIT_DIVERGED`
        (3) if the loop diverged (scenario's rule, :mod:`arc_servo.model.divergence`), before
        :data:`~arc_servo.cli.common.EXIT_ENVELOPE_VIOLATED` (4) if |s| left the controller's
        Theorem-1 envelope. Bag, metrics and figures are written in every case.

    Raises:
        ArcServoError: Invalid scenario or override, output bag exists, writing fails.
    """
    from ..analysis.metrics import envelope_outside, metrics_from_result  # noqa: PLC0415 - lazy: only this subcommand needs it
    from ..scenario import load_scenario  # noqa: PLC0415 - lazy: only this subcommand needs it
    from ..sim.result_bag import write_result_bag  # noqa: PLC0415 - lazy: only this subcommand needs it
    from ..sim.simulate import simulate  # noqa: PLC0415 - lazy: only this subcommand needs it

    overrides = parse_set(args.overrides)
    if args.robust is not None:
        overrides = merge(overrides, {'controller': {'robust': args.robust}})
    if args.duration is not None:
        # Recorded in the configuration, so the bag's custom_data describes this run.
        overrides = merge(overrides, {'run': {'duration': args.duration}})
    scenario = apply_overrides(load_scenario(args.scenario), overrides)
    out: Path = args.out
    bag_path = out / BAG_DIR
    created = not out.exists()
    _check_out(out)
    if bag_path.exists():
        if not args.force:
            raise BagError(f'{bag_path} exists already; choose another --out or pass --force to replace it')
    try:
        res = simulate(scenario)
    except ArcServoError:
        if created:
            out.rmdir()            # the folder _check_out made, still empty
        raise
    metrics = metrics_from_result(res)
    figs = []
    try:
        # Only now touch the output, so a failed run leaves an existing bag in place.
        if bag_path.exists():
            shutil.rmtree(bag_path)
        write_result_bag(res, bag_path)
        (out / METRICS_FILE).write_text(json.dumps(metrics, indent=2) + '\n')
        if not args.no_figures:
            from ..analysis.figures import write_figures  # noqa: PLC0415 - lazy: matplotlib only for figures

            figs = write_figures(res, out)
    except OSError as exc:
        raise ArcServoError(f'cannot write the results into --out {out}: {exc.strerror or exc}'
                            + (f' ({exc.filename})' if exc.filename else '')) from None
    print(f'{scenario.name}: {metrics["duration"]:g} s, robust={metrics["robust"]} -> {out}')
    for line in summary_lines(metrics):
        print(line)
    print(f'wrote {bag_path}, {out / METRICS_FILE}' + (f', {len(figs)} figures' if figs else ''))
    code = outcome_code(metrics)
    if code == EXIT_DIVERGED:
        # |e| or |x| beyond run.diverged_*, u at the actuator limit too long (the literal (18)),
        # or a blow-up: the whole record is kept, to show it.
        print(f'{PROG} simulate: the closed loop DIVERGED at t = {metrics["diverged_at"]:g} s '
              f'({metrics["diverged_reason"]}); see docs/deviations.md, row 27', file=sys.stderr)
    elif code == EXIT_ENVELOPE_VIOLATED:
        # The run is complete, but the controller's own guarantee failed: not a result to
        # pass on as a success.
        print(f'{PROG} simulate: ENVELOPE VIOLATED: |s| above the Theorem-1 envelope in '
              f'{envelope_outside(metrics)} of {metrics["samples"]} samples; see docs/robust_term.md', file=sys.stderr)
    return code


def _check_out(out: Path) -> None:
    """Refuse an ``--out`` that cannot take the results, before anything runs.

    Raises:
        ArcServoError: ``out`` (or a parent) is a file, or the folder cannot be created or written.
    """
    if out.exists() and not out.is_dir():
        raise ArcServoError(f'--out {out} is a file, not a folder; name a folder for the bag, metrics and figures')
    try:
        out.mkdir(parents=True, exist_ok=True)     # an empty folder is all a later failure leaves
    except OSError as exc:
        raise ArcServoError(f'--out {out}: cannot create the folder: {exc.strerror or exc}') from None
    try:                          # a probe, not os.access: root passes that check for any folder
        with tempfile.TemporaryFile(dir=out):
            pass
    except OSError as exc:
        raise ArcServoError(f'--out {out}: the folder is not writable ({exc.strerror or exc})') from None




def _add_montecarlo(p: argparse.ArgumentParser) -> None:
    p.add_argument('--scenario', default='paper', metavar='NAME|PATH',
                   help='scenario whose uncertainty box is sampled (built-in name or YAML file)')
    p.add_argument('--n', type=int, default=1000, metavar='N', help='number of plants drawn (default 1000)')
    p.add_argument('--seed', type=int, default=1,
                   help='seed of the study, >= 0; plant i is drawn from SeedSequence(seed, spawn_key=(i,)) (default 1)')
    p.add_argument('--duration', type=float, default=None, metavar='S',
                   help='seconds per plant (default: the scenario\'s run.duration)')
    p.add_argument('--worst', type=int, default=5, metavar='K',
                   help='write the K plants with the largest max|e| (and up to K diverged ones) '
                        'as scenario files (default 5)')
    p.add_argument('--out', required=True, type=Path, metavar='DIR',
                   help='output directory: summary.json, timing.json, per_plant.csv, histograms.png, worst/*.yaml, '
                        'shards/ (the finished shards, for --resume)')
    p.add_argument('--set', dest='overrides', action='append', default=[], metavar='SECTION.KEY=VALUE',
                   help='override a scenario entry before sampling, e.g. plant.substeps=1 (repeatable)')
    p.add_argument('--workers', type=int, default=None, metavar='N',
                   help='local worker processes (default: every CPU this process may use; 1: this process only); '
                        'with --scheduler local, the size of the Dask cluster')
    p.add_argument('--scheduler', default=None, metavar='tcp://HOST:PORT|local',
                   help='run the shards on the Dask cluster of this scheduler (default: $DASK_SCHEDULER_ADDRESS, '
                        'else a local process pool); "local": a Dask LocalCluster on 127.0.0.1 '
                        "(needs pip install 'arc-servo[cluster]')")
    p.add_argument('--shard-size', type=int, default=None, metavar='S',
                   help='plants per shard (default: N / workers, at most 4000; results do not depend on it)')
    p.add_argument('--resume', action='store_true',
                   help='continue the study in DIR: keep its finished shards, run the rest (same settings)')
    p.add_argument('--verify', action='store_true',
                   help='re-run each worst case with the single-plant simulator and compare max|e|')
    p.add_argument('--no-figures', action='store_true', help='do not draw histograms.png')
    p.add_argument('--quiet', action='store_true', help='no progress output')
    p.add_argument('--force', action='store_true', help='discard the results and shards of an earlier run in DIR')


def run_montecarlo(args: argparse.Namespace) -> int:
    """``arc-servo montecarlo``: N plants from the uncertainty box through the batch simulator, in shards.

    Args:
        args: Parsed options.

    Returns:
        Exit code 0 (1 if ``--verify`` finds a worst case that does not reproduce; 130 after
        Ctrl-C, the finished shards kept for ``--resume``).

    Raises:
        ArcServoError: Invalid scenario, override or option, results already in DIR, a
            scheduler that cannot be reached, settings that differ from the study resumed.
    """
    from ..analysis import montecarlo as mc  # noqa: PLC0415 - lazy: only this subcommand needs it
    from ..analysis import montecarlo_report as mcr  # noqa: PLC0415 - lazy: only this subcommand needs it
    from ..analysis.parallel import default_workers, resolve_scheduler  # noqa: PLC0415 - lazy: as above
    from ..scenario import load_scenario  # noqa: PLC0415 - lazy: only this subcommand needs it

    scenario = apply_overrides(load_scenario(args.scenario), parse_set(args.overrides))
    out: Path = args.out
    if args.resume and args.force:
        raise ArcServoError('--resume keeps the shards in DIR, --force discards them: pass one of the two')
    if not (args.force or args.resume):
        if (out / mcr.SUMMARY_FILE).exists():
            raise ArcServoError(f'{out / mcr.SUMMARY_FILE} exists already; choose another --out or pass --force')
        if (out / mc.SHARD_DIR).exists():
            raise ArcServoError(f'{out / mc.SHARD_DIR} holds the shards of an unfinished study; '
                                'pass --resume to continue it or --force to start over')
    scheduler = resolve_scheduler(args.scheduler)
    workers = default_workers() if args.workers is None else args.workers
    if args.force and (out / mc.SHARD_DIR).is_dir():
        shutil.rmtree(out / mc.SHARD_DIR)
    bar = None if args.quiet else mcr.StudyProgress()
    try:
        result = mc.run_montecarlo(scenario, args.n, args.seed, args.duration, args.worst, workers=workers,
                                   scheduler=scheduler, shard_size=args.shard_size, store=out,
                                   resume=args.resume, progress=bar)
    except mc.StudyInterrupted as exc:
        if bar is not None:
            bar.close()
        print(f'{PROG} montecarlo: interrupted; {exc.done} of {exc.total} shards done and kept in '
              f'{out / mc.SHARD_DIR}; continue with the same options and --resume', file=sys.stderr)
        return 130
    finally:
        if bar is not None:
            bar.close()
    worst_dir = out / mcr.WORST_DIR
    if worst_dir.is_dir():
        for old in worst_dir.glob('*.yaml'):     # files of an earlier run
            old.unlink()
    summary = result.summary()
    files = mcr.write_worst_cases(result, worst_dir)
    summary['worst_files'] = [str(f.relative_to(out)) for f in files]
    status = 0
    if args.verify:
        summary['verify'] = mc.verify_worst(result)
        status = 0 if all(chk['ok'] for chk in summary['verify']) else 1
    (out / mcr.SUMMARY_FILE).write_text(json.dumps(summary, indent=2) + '\n')
    timing = result.timing()
    (out / mcr.TIMING_FILE).write_text(json.dumps(timing, indent=2) + '\n')
    mcr.write_per_plant_csv(result, out / mcr.PER_PLANT_FILE)
    if not args.no_figures:
        mcr.write_histograms(result, out / mcr.HISTOGRAM_FILE)
    for line in mcr.summary_table(summary, timing):
        print(line)
    for case in result.worst:
        tag = 'DIVERGED' if case.diverged else f'max|e| {case.e_max_abs:.4g}'
        print(f'  worst: {worst_dir / (case.name + ".yaml")}  ({tag}'
              + (', a parameter moved into its box by rounding' if case.clipped else '') + ')')
    for chk in summary.get('verify', []):
        d = chk['abs_diff']
        print(f"  verify {chk['name']}: single run max|e| {fmt(chk['single_e_max_abs'])}, "
              f"|diff| {fmt(d, '.3g')} -> {'OK' if chk['ok'] else 'MISMATCH'}")
    print(f'wrote {out / mcr.SUMMARY_FILE}, {out / mcr.TIMING_FILE}, {out / mcr.PER_PLANT_FILE}'
          + ('' if args.no_figures else f', {out / mcr.HISTOGRAM_FILE}') + f', {len(files)} files in {worst_dir}')
    return status


COMMANDS: dict[str, Subcommand] = {
    'simulate': Subcommand('run a scenario offline; write bag, metrics.json and figures',
                           _add_simulate, run_simulate),
    'montecarlo': Subcommand('Monte Carlo over the uncertainty box with the batch simulator: '
                             'distributions of tracking error and envelope violations, worst cases '
                             'as scenario files', _add_montecarlo, run_montecarlo),
}
"""The subcommands of this module (registered in :data:`arc_servo.cli.SUBCOMMANDS`)."""
