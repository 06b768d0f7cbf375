"""The ``arc-servo`` command line.

Subcommands are registered in :data:`SUBCOMMANDS` (name → :class:`Subcommand`); adding one
(``run``, ``analyze``, ``bag`` …) means writing an ``add_arguments`` and a ``run`` function,
one entry in its module's ``COMMANDS`` and its name in the list there, nothing else. Every
handler returns an exit code, or raises :class:`CommandError` (printed as ``arc-servo COMMAND:
message``, its code returned); a library error (:class:`~arc_servo.errors.ArcServoError`) is
printed as one line on stderr and gives 2, a damaged bag 1 (:data:`~arc_servo.cli.common.EXIT_DAMAGED`).

Examples::

    arc-servo simulate --scenario paper --out runs/paper
    arc-servo simulate --scenario paper --duration 5 --set controller.lambda=40 --out runs/l40
    arc-servo scenarios
    arc-servo scenario show paper
"""

from __future__ import annotations

import argparse
import sys
from typing import Sequence

from ..errors import ArcServoError, BagDamagedError
from . import bags, device, graph, introspect, offline, scenarios, study
from .common import EXIT_DAMAGED, PROG, CommandError, Subcommand

__all__ = ['SUBCOMMANDS', 'CommandError', 'Subcommand', 'build_parser', 'main']

_MODULE_COMMANDS = {**offline.COMMANDS, **graph.COMMANDS, **bags.COMMANDS, **device.COMMANDS,
                    **scenarios.COMMANDS, **study.COMMANDS, **introspect.COMMANDS}
SUBCOMMANDS: dict[str, Subcommand] = {name: _MODULE_COMMANDS[name] for name in (   # in the order of --help
    'simulate', 'run', 'analyze', 'replay', 'bag', 'params', 'start', 'device', 'scenarios', 'scenario',
    'montecarlo', 'compare', 'topic', 'node', 'param', 'lifecycle')}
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
        Exit code: 0 success, 2 usage or library error, 1 (``EXIT_DAMAGED``) a damaged bag
        (:class:`~arc_servo.errors.BagDamagedError`), or the handler's (a
        :class:`CommandError`'s) code.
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
    except CommandError as exc:
        print(f'{PROG} {args.command}: {exc.message}', file=sys.stderr)
        return exc.code
    except BagDamagedError as exc:     # the data is damaged, not the usage
        print(f'{PROG} {args.command}: {" ".join(str(exc).split())}', file=sys.stderr)
        return EXIT_DAMAGED
    except ArcServoError as exc:
        msg = ' '.join(str(exc).split())
        print(f'{PROG}: error: {msg}', file=sys.stderr)
        return 2


if __name__ == '__main__':  # pragma: no cover
    sys.exit(main())
