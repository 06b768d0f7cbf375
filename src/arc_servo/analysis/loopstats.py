"""Timing statistics of a realtime servo-loop run, from its bag.

plant_sim publishes ``/servo/plant/timing`` once per drive cycle with the fields
``t, dt, on_time, fresh, latency, cmd_age, late_total, invalid_total, safe,
watchdog_trips, limited_total``:

* ``dt``: real time since the previous cycle (a stall shows as a long dt, and the plant
  integrated over it);
* ``on_time``: 1 when the command computed from the previous state arrived before this
  cycle (it is then applied here, one period after its state);
* ``fresh``: 1 when a new command was latched in this cycle;
* ``latency``: arrival time − t_state of the latched command (state → command at the plant);
* ``safe``: 1 while the watchdog applies the safe command (:mod:`arc_servo.model.safety`);
  ``watchdog_trips`` and ``limited_total`` count trips and clamped commands so far.

These are turned into the numbers the run reports next to its tracking metrics.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Mapping

import numpy as np

from ..bag import BagData
from ..contract import TOPIC_COMMAND, TOPIC_DESIRED, TOPIC_DIAGNOSTICS, TOPIC_PLANT_TIMING, TOPIC_STATE, TOPIC_TRUTH

if TYPE_CHECKING:
    from ..scenario import RunSettings

__all__ = ['STALL_THRESHOLD', 'degraded_reasons', 'loop_stats', 'missed_cycles']

STALL_THRESHOLD = 0.002     # s: a cycle this late counts as a stall of the process


def _q(a: np.ndarray, q: float) -> float | None:
    return float(np.quantile(a, q)) if len(a) else None


def _total(counter: np.ndarray) -> int:
    """Total of a running counter that restarts from 0 when its node is respawned."""
    steps = np.diff(counter, prepend=0.0)
    return int(np.sum(np.where(steps >= 0, steps, counter)))      # a drop: a new count from 0


def missed_cycles(dt: np.ndarray, period: float) -> int:
    """Cycles the plant did not run on time, from its cycle lengths: Σ max(round(dt/T) − 1, 0)."""
    return int(np.sum(np.maximum(np.round(dt / period) - 1, 0)))


def loop_stats(bag: BagData, period: float) -> dict[str, Any]:
    """Loop statistics of a recorded run.

    Args:
        bag: The run's bag.
        period: Nominal loop period T (s).

    Returns:
        ``rates`` (Hz per topic, from the recorder's receive times: messages over the span
        of the plant's states plus one period; the reference over its own), ``longest_gap``
        (s per topic, within that span: a topic that fell silent before the end has that
        silence),
        ``on_time_fraction``, ``latency`` (median, p99, max in s),
        ``missed_cycles`` (cycles the plant did not run on time: Σ round(dt/T) − 1),
        ``late_commands``, ``stalls`` (count and longest dt above 2 ms) and
        ``invalid_commands``, ``watchdog`` (trips, cycles and seconds in the safe state,
        clamped commands), and ``skipped_states`` (states no command answered: a realtime
        controller that falls behind answers only the newest state it holds; a lost state,
        one without a reference or one before the start stamp gets none either).
        Missing timing topic (offline or lockstep run): only rates, gaps and skipped states.
    """
    out: dict[str, Any] = {'rates': {}, 'longest_gap': {}, 'period': period}
    # Every topic that follows the states is judged over their span (its own span without
    # them): a respawned controller that never started (a fault test, 2026-12-16) left the
    # commands at t = 1.9 s of 16, and over their own span they had 813 Hz and a longest
    # gap of 0.03 s.
    clock = bag.topics.get(TOPIC_STATE)
    loop_span = (clock.log_time_ns[[0, -1]] * 1e-9) if clock is not None and len(clock) >= 2 else None
    for topic in (TOPIC_STATE, TOPIC_COMMAND, TOPIC_DESIRED, TOPIC_DIAGNOSTICS, TOPIC_TRUTH,
                  TOPIC_PLANT_TIMING):
        if topic not in bag.topics or len(bag.topics[topic]) < 2:
            continue
        ts = bag.topics[topic].log_time_ns * 1e-9
        # (the reference goes out `preview` ahead, so it ends that long before the states)
        first, last = (ts[0], ts[-1]) if loop_span is None or topic == TOPIC_DESIRED else loop_span
        # n messages over n periods: a loop topic on every cycle has exactly 1/T
        out['rates'][topic] = float(len(ts) / (last - first + period))
        # the silence before a topic's first message and after its last one counts too
        out['longest_gap'][topic] = float(np.max(np.diff(np.concatenate(([first], ts, [last])))))
    if TOPIC_STATE in bag.topics and len(bag.topics[TOPIC_STATE]):
        cmd = bag.topics.get(TOPIC_COMMAND)
        answered = (np.isin(bag.topics[TOPIC_STATE]['t'], cmd['t_state']) if cmd is not None and len(cmd)
                    else np.zeros(len(bag.topics[TOPIC_STATE]), bool))
        out['skipped_states'] = int(np.sum(~answered))
    if TOPIC_PLANT_TIMING not in bag.topics or len(bag.topics[TOPIC_PLANT_TIMING]) < 2:
        return out
    tm = bag.topics[TOPIC_PLANT_TIMING]
    dt = tm['dt'][1:]
    on_time = tm['on_time'][1:]
    fresh = tm['fresh'] > 0.5
    lat = tm['latency'][fresh]
    lat = lat[np.isfinite(lat)]
    out.update({
        'cycles': int(len(tm)),
        'on_time_fraction': float(np.mean(on_time)) if len(on_time) else None,
        'late_commands': int(np.sum(on_time < 0.5)),
        'latency': {'median': _q(lat, 0.5), 'p99': _q(lat, 0.99),
                    'max': float(lat.max()) if len(lat) else None, 'samples': int(len(lat))},
        'missed_cycles': missed_cycles(dt, period),
        'stalls': {'count': int(np.sum(dt > STALL_THRESHOLD)),
                   'longest': float(dt.max()) if len(dt) else None,
                   'threshold': STALL_THRESHOLD},
        'invalid_commands': _total(tm['invalid_total']),
    })
    if 'safe' in tm.fields:                    # bags from before the safety layer lack these
        safe = tm['safe'] > 0.5
        out['watchdog'] = {'trips': _total(tm['watchdog_trips']), 'safe_cycles': int(np.sum(safe)),
                           'safe_time': float(np.sum(tm['dt'][safe])),
                           'limited_commands': _total(tm['limited_total'])}
    return out


def degraded_reasons(loop: Mapping[str, Any], run: RunSettings) -> list[str]:
    """Why a realtime run's loop did not hold its timing, by the scenario's ``run.degraded_*``.

    Args:
        loop: :func:`loop_stats` of the run (without the plant's timing topic, nothing is judged).
        run: The scenario's run settings (the thresholds).

    Returns:
        One reason per threshold crossed, e.g. ``'on time 0.9312 < run.degraded_on_time 0.95'``;
        empty: the run is not degraded.
    """
    out = []
    on_time = loop.get('on_time_fraction')
    if on_time is not None and on_time < run.degraded_on_time:
        out.append(f'on time {on_time:.4f} < run.degraded_on_time {run.degraded_on_time:g}')
    longest = loop.get('stalls', {}).get('longest')
    if longest is not None and longest > run.degraded_stall:
        out.append(f'longest plant cycle {longest * 1e3:.1f} ms > run.degraded_stall {run.degraded_stall * 1e3:g} ms')
    trips = loop.get('watchdog', {}).get('trips')
    if trips is not None and trips > run.degraded_trips:
        out.append(f'{trips} watchdog trips > run.degraded_trips {run.degraded_trips}')
    return out
