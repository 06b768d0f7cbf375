"""What the subcommands share: scenario overrides, summary lines, option types, exit codes."""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

import yaml

from ..errors import ScenarioError

PROG = 'arc-servo'
BAG_DIR = 'bag'
"""Name of the rosbag2 directory inside ``--out``."""
METRICS_FILE = 'metrics.json'
EXIT_DIVERGED = 3
"""Exit code of a run whose closed loop diverged (its record up to the blow-up is written)."""
EXIT_ENVELOPE_VIOLATED = 4
"""Exit code of ``simulate`` when the run completed but |s| left the controller's Theorem-1 envelope."""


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
    return scenario.with_overrides(**sections)




def fmt(v: Any, spec: str = '.4g') -> str:
    """``v`` formatted with ``spec``, or ``n/a`` for None."""
    return 'n/a' if v is None else format(v, spec)


def summary_lines(m: Mapping[str, Any]) -> list[str]:
    """Short human-readable summary of a metrics dict (:func:`arc_servo.analysis.metrics.compute_metrics`).

    A run that diverged, saturated or left its Theorem-1 envelope ends with one ``WARNING:``
    line each (:func:`~arc_servo.analysis.metrics.outcome_notes`), and the envelope line is
    flagged ``ENVELOPE VIOLATED``.
    """
    from ..analysis.metrics import outcome_notes  # noqa: PLC0415 - lazy: keeps numpy off the CLI's start-up

    w = m['window']
    lines = [f"window {w['rule']}: {m['samples_window']} of {m['samples']} samples"
             + ('' if m['samples_window'] else ' (empty: the run diverged before it)' if m.get('diverged')
                else ' (empty: duration <= run.transient)')]
    lines.append(f"  max|e| {fmt(m['e_max_abs'])}   rms e {fmt(m['e_rms'])}   "
                 f"max|s| {fmt(m['s_max_abs_window'])}")
    lines.append(f"  max|u| {fmt(m['u_max_abs'])} (window {fmt(m['u_max_abs_window'])})   "
                 f"chatter rms du {fmt(m['du_rms_window'])}")
    lines.append(f"  |s| <= envelope: {fmt(m['envelope_frac_inside'], '.3f')} "
                 f"(window {fmt(m['envelope_frac_inside_window'], '.3f')});   "
                 f"<= (19) with eps={m['paper19_epsilon']:g}: {fmt(m['paper19_frac_inside'], '.3f')}"
                 + ('   ENVELOPE VIOLATED' if m.get('envelope_violated') else ''))
    each = m.get('theta_at_bound_fractions')
    lines.append(f"  theta_hat at a bound of Omega: {fmt(m.get('theta_at_bound_fraction'), '.3f')}"
                 + ('' if not each else ' (per estimate ' + ', '.join(f'{v:.3f}' for v in each) + ')'))
    lines.append(f"  in backlash gap: {fmt(m['gap_fraction'], '.3f')}   "
                 f"wall {fmt(m['wall_time'], '.3f')} s   real-time factor {fmt(m['real_time_factor'], '.1f')}")
    lines.extend(f'  WARNING: {note}' for note in outcome_notes(m))
    return lines




def domain_id(text: str) -> int:
    """Argparse type of ``--domain-id``: 0–101 (the range Fast DDS supports on Linux)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'not an integer: {text!r}') from None
    if not 0 <= v <= 101:
        raise argparse.ArgumentTypeError(f'{v} is outside 0-101')
    return v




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
        out.setdefault(node, {})[name] = yaml_numbers(yaml.safe_load(value))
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


