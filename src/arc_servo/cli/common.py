"""What the subcommands share: scenario overrides, summary lines, option types, exit codes."""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

import yaml

from ..errors import ScenarioError
from ..runstatus import EXIT_DIVERGED  # (one place: the ROS nodes use it too)

PROG = 'arc-servo'
BAG_DIR = 'bag'
"""Name of the rosbag2 directory inside ``--out``."""
METRICS_FILE = 'metrics.json'
EXIT_DAMAGED = 1
"""Exit code for a damaged bag (:class:`~arc_servo.errors.BagDamagedError`: a CRC or the Statistics
record disagrees with the data, a truncated or unclosed file, an unreadable metadata.yaml).

Not 2: the input exists and is a bag, the command was used right; what failed is the data,
as ``bag info`` has always said with 1. ``arc-servo bag repair`` makes such a bag readable."""
EXIT_ENVELOPE_VIOLATED = 4
"""Exit code of ``simulate`` when the run completed but |s| left the controller's Theorem-1 envelope."""


def outcome_code(m: Mapping[str, Any], *, envelope: bool = True) -> int:
    """Exit code of a run that was recorded, from its metrics: the worst outcome wins.

    Precedence: :data:`EXIT_DIVERGED` (3) over :data:`EXIT_ENVELOPE_VIOLATED` (4) over 0; a
    diverged run has left its envelope too, and divergence is what a script must see first.
    (2, nothing was run, is decided before any run.)

    Args:
        m: Output of :func:`~arc_servo.analysis.metrics.compute_metrics`.
        envelope: Whether a violated envelope counts (``simulate``: yes; ``run``: reported only).

    Returns:
        3, 4 or 0.
    """
    if m.get('diverged'):
        return EXIT_DIVERGED
    if envelope and m.get('envelope_violated'):
        return EXIT_ENVELOPE_VIOLATED
    return 0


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


class CommandError(Exception):
    """A subcommand ends with an exit code and a message.

    :func:`arc_servo.cli.main` prints it on stderr as ``arc-servo COMMAND: message`` and
    returns the code; a handler raises it from a helper instead of printing and returning.

    Attributes:
        code: Exit code (2: nothing was done, e.g. ROS is not available; 1: it failed).
        message: What went wrong, without the program and subcommand name.
    """

    def __init__(self, code: int, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


# --------------------------------------------------------------------------
# overrides


def yaml_numbers(value: Any) -> Any:
    """YAML 1.1 reads ``1e-4`` (no dot) as a string; on the command line it means a number."""
    if isinstance(value, list):
        return [yaml_numbers(v) for v in value]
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
            value = yaml_numbers(yaml.safe_load(text))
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


def merge(base: Any, upd: Any) -> Any:
    """``upd`` merged into ``base`` at every depth (mappings merge, anything else replaces)."""
    if isinstance(base, dict) and isinstance(upd, Mapping):
        out = dict(base)
        for k, v in upd.items():
            out[k] = merge(base.get(k), v)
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
            sections[sec] = {k: merge(current[sec].get(k), v) for k, v in upd.items()}
        else:
            sections[sec] = upd
    new = scenario.with_overrides(**sections)
    from ..control.arc import gain_cap  # noqa: PLC0415 - lazy: keeps numpy off the CLI's start-up

    for name in new.inert_under_gain_cap:
        sec, key = name.split('.')
        if isinstance(overrides.get(sec), Mapping) and key in overrides[sec]:
            print(f'{PROG}: warning: --set {name}={overrides[sec][key]} does not change the command u: the gain cap '
                  f'k_cap = {gain_cap(new.controller, new.bounds.mb.hi):.4g} binds at every sample, so '
                  'u_s1 + u_s2 = -k_cap s whatever k_s1 and epsilon are (they change eps_eff and the envelope '
                  'only; docs/robust_term.md); the stiffness is set by controller.period, gain_margin, '
                  'loop_delay and bounds (mb)_max', file=sys.stderr)
    return new




def fmt(v: Any, spec: str = '.4g') -> str:
    """``v`` formatted with ``spec``, or ``n/a`` for None."""
    return 'n/a' if v is None else format(v, spec)


def summary_lines(m: Mapping[str, Any]) -> list[str]:
    """Short human-readable summary of a metrics dict (:func:`arc_servo.analysis.metrics.compute_metrics`).

    A run that diverged, saturated or left its Theorem-1 envelope ends with one ``WARNING:``
    line each (:func:`~arc_servo.analysis.metrics.outcome_notes`), and the envelope line is
    flagged ``ENVELOPE VIOLATED``.
    """
    from ..analysis.metrics import format_inside, outcome_notes  # noqa: PLC0415 - lazy: keeps numpy off the CLI's start-up

    def inside(v: float | None) -> str:
        return 'n/a' if v is None else format_inside(v)

    w = m['window']
    lines = [f"window {w['rule']}: {m['samples_window']} of {m['samples']} samples"
             + ('' if m['samples_window'] else ' (empty: the record ends before run.transient)')]
    lines.append(f"  max|e| {fmt(m['e_max_abs'])}   rms e {fmt(m['e_rms'])}   "
                 f"max|s| {fmt(m['s_max_abs_window'])}")
    lines.append(f"  max|u| {fmt(m['u_max_abs'])} (window {fmt(m['u_max_abs_window'])})   "
                 f"chatter rms du {fmt(m['du_rms_window'])}")
    lines.append(f"  |s| <= envelope: {inside(m['envelope_frac_inside'])} "
                 f"(window {inside(m['envelope_frac_inside_window'])});   "
                 f"<= (19) with eps={m['paper19_epsilon']:g}: {inside(m['paper19_frac_inside'])}"
                 + ('   ENVELOPE VIOLATED' if m.get('envelope_violated') else ''))
    each = m.get('theta_at_bound_fractions')
    lines.append(f"  theta_hat at a bound of Omega: {fmt(m.get('theta_at_bound_fraction'), '.3f')}"
                 + ('' if not each else ' (per estimate ' + ', '.join(f'{v:.3f}' for v in each) + ')'))
    lines.append(f"  in backlash gap: {fmt(m['gap_fraction'], '.3f')}   "
                 f"wall {fmt(m['wall_time'], '.3f')}{'' if m['wall_time'] is None else ' s'}   "
                 f"real-time factor {fmt(m['real_time_factor'], '.1f')}")
    if (start := m.get('divergence_start')) is not None:
        x = ', '.join(f'{v:.4g}' for v in start['x'])
        lines.append(f"  divergence bounds from the plant's first state x = [{x}] at t = {start['t']:.4g} s "
                     '(no simulator truth: not plant.x0)')
    lines.extend(f'  WARNING: {note}' for note in outcome_notes(m))
    return lines




def int_in_range(text: str, lo: int, hi: int, what: str = '') -> int:
    """An integer option within lo..hi, for argparse types (a usage error otherwise).

    Args:
        text: The option's text.
        lo: Smallest value.
        hi: Largest value.
        what: What the range is, for the message (``the SCHED_FIFO priorities``).

    Returns:
        The integer.

    Raises:
        argparse.ArgumentTypeError: Not an integer, or outside the range.
    """
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'not an integer: {text!r}') from None
    if not lo <= v <= hi:
        raise argparse.ArgumentTypeError(f'{v} is outside {lo}-{hi}' + (f' ({what})' if what else ''))
    return v


def domain_id(text: str) -> int:
    """Argparse type of ``--domain-id``: 0–101 (the range Fast DDS supports on Linux)."""
    return int_in_range(text, 0, 101)




def parse_node_params(items: Sequence[str]) -> dict[str, dict[str, Any]]:
    """``['arc_controller.trigger=timer']`` -> ``{'arc_controller': {'trigger': 'timer'}}``.

    ``NODE.NAME=`` sets the empty string (``arc_controller.resume_file=``: no checkpoint);
    YAML's null is no parameter value (ROS would take the parameter as not set, and a string
    parameter came out as the text ``null``).

    Raises:
        ScenarioError: An item without ``NODE.NAME=VALUE`` form, or a null value.
    """
    out: dict[str, dict[str, Any]] = {}
    for item in items:
        key, sep, value = item.partition('=')
        node, dot, name = key.partition('.')
        if not sep or not dot or not node or not name:
            raise ScenarioError('--param', f'expected NODE.NAME=VALUE, got {item!r}')
        parsed = yaml_numbers(yaml.safe_load(value)) if value.strip() else ''
        if parsed is None:
            raise ScenarioError('--param', f'{key}: {value.strip()!r} is no value (for an empty string: {key}=)')
        out.setdefault(node, {})[name] = parsed
    return out


def loop_lines(loop: dict[str, Any]) -> list[str]:
    """Human-readable lines of :func:`~arc_servo.analysis.loopstats.loop_stats`."""
    lines = ['  rates (Hz): ' + ', '.join(f'{k.rsplit("/", 1)[-1]} {v:.1f}' for k, v in loop['rates'].items()
                                      if v is not None)]
    if 'on_time_fraction' in loop:
        lat = loop['latency']

        def ms(v: float | None) -> str:
            return f'{v * 1e3:.3f} ms' if v is not None else 'n/a'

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




def record_lines(metrics: dict[str, Any], status: str | None, run: Any) -> list[str]:
    """Say what a bag's record claims: its run's status, and whether a realtime loop was degraded.

    Sets ``status``, ``degraded`` and ``degraded_reasons`` in ``metrics`` (``arc-servo run`` and
    ``analyze`` alike).

    Args:
        metrics: The run's metrics (with ``loop`` for a realtime run).
        status: The bag's ``arc_servo.status`` (:mod:`arc_servo.runstatus`), None if it has none.
        run: The scenario's :class:`~arc_servo.scenario.RunSettings` (the ``degraded_*`` thresholds).

    Returns:
        Warning lines for the summary (empty: a complete record of a loop that held its timing).
    """
    from ..analysis.loopstats import degraded_reasons  # noqa: PLC0415 - lazy: numpy only where a bag is read
    from ..runstatus import COMPLETE, status_kind  # noqa: PLC0415 - lazy: as the import above

    metrics['status'] = status
    reasons = degraded_reasons(metrics.get('loop', {}), run)
    metrics['degraded'] = bool(reasons)
    metrics['degraded_reasons'] = reasons
    out = []
    if status_kind(status) != COMPLETE:
        out.append(f'  WARNING: the record is not complete: {status}')
    if reasons:
        out.append(f'  DEGRADED: the loop did not hold its timing ({"; ".join(reasons)}); the result does not '
                   'stand for the method (docs/benchmarks.md: --rt-priority, --compose)')
    return out
