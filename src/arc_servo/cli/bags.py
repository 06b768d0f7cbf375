"""``arc-servo analyze`` and ``arc-servo bag info|repair``: bags after the run.

``analyze`` with several bags adds the side-by-side comparison of
:mod:`arc_servo.analysis.sidebyside`. It checks every bag first
(:func:`~arc_servo.bag.verify_bag`: CRCs, statistics, metadata) and analyses none if one is
damaged (exit :data:`~arc_servo.cli.common.EXIT_DAMAGED`): numbers from data that is not
what was recorded must not pass as a run's results. A repaired bag is analysed, with a
warning and ``bag_repair`` in its metrics, since it lacks what the repair could not recover.

An existing ``metrics.json`` in the output folder (the one ``arc-servo run`` or
``simulate`` wrote) is merged into, not replaced (:func:`merge_metrics`): the run's own
fields, which the bag does not hold (``wall_time`` and ``real_time_factor`` of a graph run,
``mode``, ``recorder_lost``, ``restarts``, ``status`` …), survive; what analyze computes
from the bag replaces the old values. Merging rather than an ``analysis.json`` beside it
keeps one metrics file per run, the one every tool and the README name.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from ..contract import TOPIC_PLANT_TIMING, TOPIC_STATE
from ..errors import BagDamagedError, BagError, ContractError, ScenarioError
from .common import EXIT_DAMAGED, METRICS_FILE, CommandError, Subcommand, loop_lines, record_lines, summary_lines

__all__ = ['COMMANDS', 'RUN_FIELDS', 'merge_metrics', 'repair_note', 'run_analyze', 'run_bag']

RUN_FIELDS = ('wall_time', 'real_time_factor')
"""Fields analyze computes only where the bag records them (an offline run's wall time).

For a graph run the launcher measured them and the bag does not hold them: analyze's
``None`` then does not replace the run's value in ``metrics.json``."""


def _add_analyze(p: argparse.ArgumentParser) -> None:
    p.add_argument('bags', nargs='+', type=Path, metavar='BAG',
                   help='rosbag2 folders (offline, graph or hardware runs); each is checked first (CRCs, '
                        'statistics, metadata) and none is analysed if one is damaged (exit 1: repair it with '
                        '`arc-servo bag repair BAG`)')
    p.add_argument('--out', type=Path, default=None, metavar='DIR',
                   help='where to write (default: each bag\'s own folder; the comparison of several '
                        'bags goes to DIR, default ./comparison). A metrics.json already there (the run\'s own) is '
                        'merged into: what analyze computes from the bag replaces its values, every other field '
                        '(wall_time, real_time_factor, mode, recorder_lost, restarts, ...) is kept')
    p.add_argument('--labels', nargs='+', default=None, metavar='LABEL', help='names of the runs in the comparison')
    p.add_argument('--no-figures', action='store_true', help='metrics only')


def run_analyze(args: argparse.Namespace) -> int:
    """``arc-servo analyze BAG [BAG…]``: metrics.json and figures from bags alone, and a comparison."""
    from ..analysis.health_report import diagnostics_lines, diagnostics_summary  # noqa: PLC0415 - lazy: only this subcommand needs it
    from ..analysis.loopstats import loop_stats  # noqa: PLC0415 - lazy: only this subcommand needs it
    from ..analysis.metrics import compute_metrics, series_from_bag  # noqa: PLC0415 - lazy: only this subcommand needs it
    from ..analysis.sidebyside import COMPARISON_FILE, Run, metrics_table, write_comparison  # noqa: PLC0415 - lazy: only this subcommand needs it
    from ..bag import SOURCE_KEY, STATUS_KEY, read_bag, verify_bag  # noqa: PLC0415 - lazy: only this subcommand needs it
    from ..scenario import RunSettings, load_scenario  # noqa: PLC0415 - lazy: only this subcommand needs it

    labels = args.labels or [b.name for b in args.bags]
    if len(labels) != len(args.bags):
        raise ScenarioError('--labels', f'{len(labels)} labels for {len(args.bags)} bags')
    for bag_path in args.bags:        # all before any is analysed: a damaged one stops everything
        try:
            verify_bag(bag_path)
        except BagDamagedError as exc:
            raise CommandError(EXIT_DAMAGED, f'{" ".join(str(exc).split())} (nothing analysed)') from None
    runs = []
    for bag_path, label in zip(args.bags, labels, strict=True):
        data = read_bag(bag_path, verify=False)
        series = series_from_bag(data)
        metrics = compute_metrics(series)
        repaired = repair_note(data.custom_data)
        if repaired is not None:
            metrics['bag_repair'] = repaired[0]
        if TOPIC_PLANT_TIMING in data.topics and len(data.topics[TOPIC_PLANT_TIMING]) > 1:
            metrics['loop'] = loop_stats(data, float(series.config['controller']['period']))
        try:
            run = load_scenario(series.config).run if series.config else RunSettings()
        except ScenarioError:             # a bag from an older version: the default thresholds
            run = RunSettings()
        warnings = record_lines(metrics, data.custom_data.get(STATUS_KEY), run)
        diagnostics = diagnostics_summary(bag_path)     # None: an offline bag, or one from before /diagnostics
        if diagnostics is not None:
            metrics['diagnostics'] = diagnostics
        outdir = bag_path if args.out is None else (args.out / label if len(args.bags) > 1 else args.out)
        outdir.mkdir(parents=True, exist_ok=True)
        merged, kept = merge_metrics(outdir / METRICS_FILE, metrics)
        (outdir / METRICS_FILE).write_text(json.dumps(merged, indent=2) + '\n')
        figs = []
        if not args.no_figures:
            from ..analysis.figures import plot_series  # noqa: PLC0415 - lazy: matplotlib only for figures

            figs = plot_series(series, outdir, metrics=metrics)
        wrote = ('wrote' if kept is None else 'merged into' if not kept
                 else f'merged into (kept the run\'s own {", ".join(kept)})')
        print(f'{label}: {bag_path} ({data.custom_data.get(SOURCE_KEY, "unknown source")}, '
              f'{"with" if series.has_truth else "no"} plant truth) -> {wrote} {outdir / METRICS_FILE}'
              + (f', {len(figs)} figures' if figs else ''))
        if repaired is not None:
            print(f'  WARNING: {repaired[1]}')
        for line in summary_lines(metrics):
            print(line)
        for line in warnings:
            print(line)
        if 'loop' in metrics:
            for line in loop_lines(metrics['loop']):
                print(line)
        for line in diagnostics_lines(diagnostics):
            print(line)
        runs.append(Run(label, series, metrics, data.custom_data.get(SOURCE_KEY, '')))
    if len(runs) > 1:
        outdir = args.out or Path('comparison')
        write_comparison(runs, outdir, figures=not args.no_figures)
        print(f'comparison of {len(runs)} runs -> {outdir / COMPARISON_FILE}')
        print(metrics_table(runs), end='')
    return 0


def merge_metrics(path: Path, metrics: dict[str, Any]) -> tuple[dict[str, Any], list[str] | None]:
    """``metrics`` merged into the metrics file at ``path``, if there is one.

    Every key of ``metrics`` replaces the old value, except a :data:`RUN_FIELDS` entry that
    analyze could not compute (``None``) where the run recorded one; every other key of
    the old file is kept.

    Args:
        path: The ``metrics.json`` to merge into.
        metrics: What analyze computed.

    Returns:
        (merged, kept): the metrics to write and the old keys kept as they were; ``kept`` is
        None if there was no file.

    Raises:
        CommandError: The file exists but holds no JSON object (exit 2; it is left as it is).
    """
    if not path.exists():
        return metrics, None
    try:
        old = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        old = exc
    if not isinstance(old, dict):
        what = f'no JSON ({old})' if isinstance(old, Exception) else f'a JSON {type(old).__name__}, not an object'
        raise CommandError(2, f'{path} exists and is {what}; not overwriting it: move it away or use --out')
    merged = {**old, **metrics}
    kept = [k for k in old if k not in metrics]
    for key in RUN_FIELDS:
        if metrics.get(key) is None and old.get(key) is not None:
            merged[key] = old[key]
            kept.append(key)
    return merged, kept


def repair_note(custom_data: dict[str, str]) -> tuple[dict[str, Any], str] | None:
    """What a repaired bag lost, for its metrics and a warning.

    Args:
        custom_data: The bag's custom_data.

    Returns:
        (the repair record of :data:`~arc_servo.bag.repair.REPAIR_KEY`, a warning line), or
        None for a bag that was not repaired.
    """
    from ..bag.repair import REPAIR_KEY  # noqa: PLC0415 - lazy: only this subcommand needs it

    text = custom_data.get(REPAIR_KEY)
    if text is None:
        return None
    try:
        record = json.loads(text)
    except ValueError:
        record = None
    if not isinstance(record, dict):
        return {'unreadable': text}, f'a repaired bag whose repair record is unreadable ({REPAIR_KEY})'
    lost = record.get('lost_messages') or {}
    what = '; '.join(record.get('problems') or ()) or 'unknown damage'
    loss = (f'{sum(lost.values())} messages lost ({", ".join(f"{k} {v}" for k, v in sorted(lost.items()))})'
            if lost else 'the messages after its last intact record are lost')
    return record, f'a repaired bag ({what}): {loss}; these metrics cover only what was recovered'


def _add_bag(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest='action', metavar='ACTION', required=True)
    info = sub.add_parser('info', help='topics, message counts, duration, custom_data keys, and the integrity '
                                       'checks (chunk and data-section CRCs, the Statistics record against what is '
                                       'read): ok, unchecked (an older bag without CRCs) or DAMAGED with what is '
                                       'lost (exit 1)')
    info.add_argument('bag', type=Path, metavar='DIR', help='bag folder')
    rep = sub.add_parser('repair', help='recover a damaged bag: a killed recorder (no metadata.yaml, truncated '
                                        'MCAP: up to its last flushed data) or corrupted bytes (every chunk whose '
                                        'CRC matches is kept, the others dropped and their messages counted as lost)')
    rep.add_argument('bag', type=Path, metavar='DIR', help='bag folder (repaired in place, originals '
                                                           'kept as *.damaged, unless --out)')
    rep.add_argument('--out', type=Path, default=None, metavar='DIR2',
                     help='write the repaired bag here instead and leave DIR unchanged')


def run_bag(args: argparse.Namespace) -> int:
    """``arc-servo bag info|repair DIR``: inspect a bag, or repair a damaged one.

    Args:
        args: Parsed options.

    Returns:
        Exit code: 0 (``info`` of a damaged bag: :data:`~arc_servo.cli.common.EXIT_DAMAGED`).

    Raises:
        BagError: No bag folder, no MCAP file, nothing recoverable, ``--out`` exists.
    """
    from ..bag import read_bag  # noqa: PLC0415 - lazy: only this subcommand needs it
    from ..bag.repair import TopicInfo, bag_info, repair_bag  # noqa: PLC0415 - lazy: only this subcommand needs it

    if args.action == 'info':
        info = bag_info(args.bag)
        lines = info.lines()
        if info.ok and info.topics.get(TOPIC_STATE, TopicInfo('', 0)).count:
            # the experiment's own time base (t), which in lockstep runs faster than the wall clock
            at = next(i for i, line in enumerate(lines) if line.startswith('duration:')) + 1
            try:
                t = read_bag(args.bag, topics=[TOPIC_STATE], verify=False)[TOPIC_STATE]['t']
            except (BagError, ContractError, KeyError) as exc:
                lines.insert(at, f'experiment: unknown ({TOPIC_STATE} has no readable t: {exc})')
            else:
                lines.insert(at, f'experiment: t = {t.min():.3f} .. {t.max():.3f} s ({len(t)} states)')
        print('\n'.join(lines))
        return 0 if info.ok else EXIT_DAMAGED
    print('\n'.join(repair_bag(args.bag, out=args.out).lines()))
    return 0


COMMANDS: dict[str, Subcommand] = {
    'analyze': Subcommand('metrics.json and figures for any bag, from the bag alone; with several bags '
                          'also a comparison table and overlaid plots', _add_analyze, run_analyze),
    'bag': Subcommand('inspect and check a bag (`bag info DIR`) or repair a damaged one: a killed recorder, '
                      'corrupted chunks (`bag repair DIR [--out DIR2]`)', _add_bag, run_bag),
}
"""The subcommands of this module (registered in :data:`arc_servo.cli.SUBCOMMANDS`)."""
