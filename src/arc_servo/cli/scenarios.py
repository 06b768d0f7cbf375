"""``arc-servo scenarios`` and ``arc-servo scenario show``."""

from __future__ import annotations

import argparse
import sys

import yaml

from .common import Subcommand

# --------------------------------------------------------------------------
# scenarios


def _add_scenarios(p: argparse.ArgumentParser) -> None:
    del p   # no options


def run_scenarios(args: argparse.Namespace) -> int:
    """``arc-servo scenarios``: list the built-in scenarios with their descriptions."""
    from ..scenario import builtin_scenarios, load_scenario  # noqa: PLC0415 - lazy: only this subcommand needs it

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
    from ..scenario import load_scenario  # noqa: PLC0415 - lazy: only this subcommand needs it

    cfg = load_scenario(args.name).to_dict()
    sys.stdout.write(yaml.safe_dump(cfg, sort_keys=False, allow_unicode=True, width=100))
    return 0


COMMANDS: dict[str, Subcommand] = {
    'scenarios': Subcommand('list the built-in scenarios', _add_scenarios, run_scenarios),
    'scenario': Subcommand('inspect a scenario (`scenario show NAME`)', _add_scenario, run_scenario),
}
"""The subcommands of this module (registered in :data:`arc_servo.cli.SUBCOMMANDS`)."""
