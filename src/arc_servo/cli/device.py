"""``arc-servo device``: the virtual servo drive behind a pseudo-terminal."""

from __future__ import annotations

import argparse
import signal

from ..hardware.device import DEFAULT_LINK, DeviceConfig, VirtualServo
from .common import EXIT_DIVERGED, PROG, Subcommand, apply_overrides, parse_set


def _add_device(p: argparse.ArgumentParser) -> None:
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


def _given_or(value: float | None, default: float) -> float:
    """An option's value, or the scenario's when the option was not given."""
    return default if value is None else value


def run_device(args: argparse.Namespace) -> int:
    """``arc-servo device``: the simulated plant as a serial servo drive behind a pseudo-terminal.

    Args:
        args: Parsed options.

    Returns:
        Exit code 0 (3 if the simulated plant diverged).

    Raises:
        ArcServoError: Invalid scenario, override or option; no pseudo-terminal or link.
    """
    from ..scenario import load_scenario  # noqa: PLC0415 - lazy: only this subcommand needs it

    scenario = apply_overrides(load_scenario(args.scenario), parse_set(args.overrides))
    sf = scenario.safety
    config = DeviceConfig(link=args.link, u_limit=_given_or(args.u_limit, sf.u_limit),
                          watchdog=_given_or(args.watchdog, sf.watchdog), safe_u=_given_or(args.safe_u, sf.safe_u),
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
    return EXIT_DIVERGED if stats.diverged else 0


COMMANDS: dict[str, Subcommand] = {
    'device': Subcommand('virtual servo drive: the scenario\'s plant behind a pseudo-terminal, speaking '
                         'the serial protocol (docs/protocol.md)', _add_device, run_device),
}
"""The subcommands of this module (registered in :data:`arc_servo.cli.SUBCOMMANDS`)."""
