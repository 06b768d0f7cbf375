"""The watchdog of the plant-side safety layer in a gap (a stalled drive process)."""

from __future__ import annotations

import math

from arc_servo.model.safety import ActuatorGuard, SafetyConfig


def test_trip_within_a_gap_at_the_watchdog_time() -> None:
    guard = ActuatorGuard(SafetyConfig(watchdog=0.02, safe_u=0.25))
    guard.command(1.0, 0.1)
    assert guard.trip_within(0.1, 0.12) is None          # 0.12 is the trip itself: not inside
    assert guard.trip_within(0.1, 0.5) == 0.1 + 0.02
    assert guard.trip_within(0.13, 0.5) is None          # tripped before the gap: output's job
    # commands that came in the gap fed it when they arrived: the first lapse of 20 ms trips it
    assert guard.trip_within(0.1, 0.5, fed=[0.2]) == 0.1 + 0.02        # it tripped before 0.2
    assert guard.trip_within(0.1, 0.5, fed=[0.11, 0.125]) == 0.125 + 0.02
    assert guard.trip_within(0.1, 0.15, fed=[0.115, 0.13]) is None      # fed in time up to the end
    assert guard.trip_within(0.1, 0.5, fed=[0.49, 0.115]) == 0.115 + 0.02   # in any order
    assert guard.trip() == 0.25 and guard.trips == 1 and guard.active
    assert guard.trip_within(0.1, 0.5) is None           # no second trip while tripped
    assert guard.output(0.5) == (0.25, True) and guard.trips == 1
    guard.command(0.5, 0.5)
    assert guard.output(0.5) == (0.5, False)


def test_no_trip_before_any_command() -> None:
    guard = ActuatorGuard(SafetyConfig(watchdog=0.02))
    assert guard.last_valid == -math.inf and guard.trip_within(0.0, 10.0) is None
