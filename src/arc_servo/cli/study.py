"""``arc-servo compare``: the baseline study (ARC against PID, no robust term, smooth inverse)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .common import PROG, Subcommand, apply_overrides, parse_set
from .graph import lockstep_runner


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
        Exit code 0; 1 if offline and lockstep disagree (above ``AGREEMENT_TOL``, 1e-9) for some controller.

    Raises:
        ArcServoError: Invalid scenario or option, bags in the way, no ROS for the lockstep half.
    """
    from ..analysis import study as st  # noqa: PLC0415 - lazy: only this subcommand needs it
    from ..analysis import study_report as rep  # noqa: PLC0415 - lazy: only this subcommand needs it
    from ..scenario import load_scenario  # noqa: PLC0415 - lazy: only this subcommand needs it

    base = apply_overrides(load_scenario(args.scenario), parse_set(args.overrides))
    if args.duration <= base.run.transient:
        print(f'{PROG} compare: warning: --duration {args.duration:g} s <= run.transient = {base.run.transient:g} s: '
              'the metrics window is empty (lower it with --set run.transient=...)', file=sys.stderr)
    # the lockstep engine checks for ROS here, before the offline half runs
    lockstep = None if args.no_lockstep else lockstep_runner()
    say = None if args.quiet else (lambda r: print(rep.progress_line(r), file=sys.stderr, flush=True))
    result = st.run_study(base, args.duration, args.out, lockstep=lockstep, force=args.force, progress=say)
    files = rep.write_outputs(result, args.out, figures=not args.no_figures)
    if args.docs:
        cmd = f'{PROG} compare --scenario {args.scenario} --duration {args.duration:g} --docs' \
            + (' --no-lockstep' if args.no_lockstep else '')
        files += rep.update_docs(result, Path('docs') / 'comparison.md', Path('docs') / 'figures', cmd)
    for line in rep.describe(result):
        print(line)
    print('wrote ' + ', '.join(str(f) for f in files))
    if result.agreement and not st.agreement_ok(result):
        print(f'{PROG} compare: offline and lockstep runs DISAGREE (see the agreement table)', file=sys.stderr)
        return 1
    return 0


COMMANDS: dict[str, Subcommand] = {
    'compare': Subcommand('comparison study: ARC and the baselines (ARC without robust term, PID, smooth '
                          'inverse), noise off/on, offline and lockstep; table, figures, agreement check',
                          _add_compare, run_compare),
}
"""The subcommands of this module (registered in :data:`arc_servo.cli.SUBCOMMANDS`)."""
