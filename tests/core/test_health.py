"""The OK / WARN / ERROR rules of the loop nodes' /diagnostics (arc_servo.health)."""

from __future__ import annotations

import math

import pytest

from arc_servo.health import ERROR, OK, THRESHOLD_FIELDS, WARN, Thresholds, Window, assess, level_name

TH = Thresholds()


def healthy(**changes: object) -> Window:
    """One second of a plant side at 1 kHz that met every threshold."""
    w = Window(seconds=1.0, cycles=1000, period=0.001, on_time=0.99, latency_median=3e-4)
    for k, v in changes.items():
        setattr(w, k, v)
    return w


def test_a_healthy_window_is_ok() -> None:
    assert assess(healthy(), TH) == (OK, [])


@pytest.mark.parametrize(('changes', 'level', 'words'), [
    ({'cycles': 979}, WARN, 'rate 979 Hz < 0.98'),          # 0.98 x 1000 is the edge: 980 passes
    ({'cycles': 899}, ERROR, 'rate 899 Hz < 0.9'),
    ({'on_time': 0.949}, WARN, 'on time 0.949 < 0.95'),
    ({'on_time': 0.799}, ERROR, 'on time 0.799 < 0.8'),
    ({'latency_median': 1.1e-3}, WARN, 'latency median 1.100 ms > 1 period'),
    ({'missed': 10}, WARN, '10 deadline(s) missed'),
    ({'watchdog_trips': 2}, WARN, 'watchdog tripped 2 time(s)'),
    ({'watchdog_active': True}, ERROR, 'the safe command is applied'),
    ({'invalid': 1}, WARN, '1 invalid input(s)'),
    ({'stale': 3}, WARN, '3 stale input(s)'),
    ({'outside_envelope': 9}, WARN, '|s| above its envelope in 9 sample(s)'),     # < 1 % of 1000
    ({'outside_envelope': 10}, ERROR, '|s| above its envelope in 10 sample(s)'),
])
def test_each_rule_turns_its_level_at_its_threshold(changes: dict, level: int, words: str) -> None:
    got, reasons = assess(healthy(**changes), TH)
    assert got == level and len(reasons) == 1 and words in reasons[0], reasons


def test_just_inside_every_threshold_is_ok() -> None:
    w = healthy(cycles=980, on_time=0.95, latency_median=1e-3, missed=9, outside_envelope=0)
    assert assess(w, TH) == (OK, [])


def test_the_worst_finding_decides_and_comes_first() -> None:
    level, reasons = assess(healthy(on_time=0.9, watchdog_active=True, invalid=2), TH)
    assert level == ERROR and reasons[0].startswith('watchdog') and len(reasons) == 3


def test_lockstep_and_partial_windows_judge_no_rate_or_timing() -> None:
    w = healthy(cycles=3, on_time=0.1, latency_median=1.0, missed=50, realtime=False)
    assert assess(w, TH) == (OK, [])
    assert assess(healthy(invalid=1, realtime=False), TH)[0] == WARN     # inputs are judged in any mode


def test_a_controller_reports_its_rate_without_a_verdict() -> None:
    assert assess(healthy(cycles=700, on_time=math.nan, latency_median=math.nan, check_rate=False), TH) == (OK, [])


def test_thresholds_are_user_set_and_zero_disables_a_count_rule() -> None:
    th = Thresholds.from_mapping({'on_time_warn': 0.5, 'on_time_error': 0.4, 'invalid_warn': 0, 'missed_warn': 100})
    assert th.on_time_warn == 0.5 and th.rate_warn == TH.rate_warn
    assert assess(healthy(on_time=0.6, invalid=5, missed=99), th) == (OK, [])
    assert isinstance(Thresholds.from_mapping({'missed_warn': 3.0}).missed_warn, int)
    assert set(THRESHOLD_FIELDS) == {'rate_warn', 'rate_error', 'on_time_warn', 'on_time_error', 'latency_warn',
                                     'missed_warn', 'envelope_error', 'invalid_warn', 'stale_warn'}


def test_level_names() -> None:
    assert [level_name(x) for x in (0, 1, 2, 3, 7)] == ['OK', 'WARN', 'ERROR', 'STALE', 'level 7']
