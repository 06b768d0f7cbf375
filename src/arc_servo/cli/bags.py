"""``arc-servo analyze`` and ``arc-servo bag info|repair``: bags after the run.

``analyze`` with several bags adds the side-by-side comparison of
:mod:`arc_servo.analysis.sidebyside`.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ..contract import TOPIC_PLANT_TIMING, TOPIC_STATE
from ..errors import BagError, ContractError, ScenarioError
from .common import METRICS_FILE, Subcommand, loop_lines, summary_lines


def _add_analyze(p: argparse.ArgumentParser) -> None:
    p.add_argument('bags', nargs='+', type=Path, metavar='BAG',
                   help='rosbag2 folders (offline, graph or hardware runs)')
    p.add_argument('--out', type=Path, default=None, metavar='DIR',
                   help='where to write (default: each bag\'s own folder; the comparison of several '
                        'bags goes to DIR, default ./comparison)')
    p.add_argument('--labels', nargs='+', default=None, metavar='LABEL', help='names of the runs in the comparison')
    p.add_argument('--no-figures', action='store_true', help='metrics only')


def run_analyze(args: argparse.Namespace) -> int:
    """``arc-servo analyze BAG [BAG…]``: metrics.json and figures from bags alone, and a comparison."""
    from ..analysis.health_report import diagnostics_lines, diagnostics_summary  # noqa: PLC0415 - lazy: only this subcommand needs it
    from ..analysis.loopstats import loop_stats  # noqa: PLC0415 - lazy: only this subcommand needs it
    from ..analysis.metrics import compute_metrics, series_from_bag  # noqa: PLC0415 - lazy: only this subcommand needs it
    from ..analysis.sidebyside import COMPARISON_FILE, Run, metrics_table, write_comparison  # noqa: PLC0415 - lazy: only this subcommand needs it
    from ..bag import SOURCE_KEY, read_bag  # noqa: PLC0415 - lazy: only this subcommand needs it

    labels = args.labels or [b.name for b in args.bags]
    if len(labels) != len(args.bags):
        raise ScenarioError('--labels', f'{len(labels)} labels for {len(args.bags)} bags')
    runs = []
    for bag_path, label in zip(args.bags, labels, strict=True):
        data = read_bag(bag_path)
        series = series_from_bag(data)
        metrics = compute_metrics(series)
        if TOPIC_PLANT_TIMING in data.topics and len(data.topics[TOPIC_PLANT_TIMING]) > 1:
            metrics['loop'] = loop_stats(data, float(series.config['controller']['period']))
        diagnostics = diagnostics_summary(bag_path)     # None: an offline bag, or one from before /diagnostics
        if diagnostics is not None:
            metrics['diagnostics'] = diagnostics
        outdir = bag_path if args.out is None else (args.out / label if len(args.bags) > 1 else args.out)
        outdir.mkdir(parents=True, exist_ok=True)
        (outdir / METRICS_FILE).write_text(json.dumps(metrics, indent=2) + '\n')
        figs = []
        if not args.no_figures:
            from ..analysis.figures import plot_series  # noqa: PLC0415 - lazy: matplotlib only for figures

            figs = plot_series(series, outdir, metrics=metrics)
        print(f'{label}: {bag_path} ({data.custom_data.get(SOURCE_KEY, "unknown source")}, '
              f'{"with" if series.has_truth else "no"} plant truth) -> {outdir / METRICS_FILE}'
              + (f', {len(figs)} figures' if figs else ''))
        for line in summary_lines(metrics):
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
    from ..bag import read_bag  # noqa: PLC0415 - lazy: only this subcommand needs it
    from ..bag.repair import TopicInfo, bag_info, repair_bag  # noqa: PLC0415 - lazy: only this subcommand needs it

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


COMMANDS: dict[str, Subcommand] = {
    'analyze': Subcommand('metrics.json and figures for any bag, from the bag alone; with several bags '
                          'also a comparison table and overlaid plots', _add_analyze, run_analyze),
    'bag': Subcommand('inspect a bag (`bag info DIR`) or repair one whose recorder was killed '
                      '(`bag repair DIR [--out DIR2]`)', _add_bag, run_bag),
}
"""The subcommands of this module (registered in :data:`arc_servo.cli.SUBCOMMANDS`)."""
