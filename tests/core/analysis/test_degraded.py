"""When a realtime run is marked degraded (the scenario's run.degraded_* thresholds)."""

from __future__ import annotations

import dataclasses

import pytest

from arc_servo.analysis.loopstats import degraded_reasons
from arc_servo.errors import ScenarioError
from arc_servo.scenario import load_scenario


def _loop(on_time: float = 0.996, longest: float = 0.008, trips: int = 0) -> dict:
    return {'on_time_fraction': on_time, 'stalls': {'longest': longest}, 'watchdog': {'trips': trips}}


def test_the_fifo_paper_run_passes_the_defaults() -> None:
    run = load_scenario('paper').run
    assert degraded_reasons(_loop(), run) == []
    assert degraded_reasons(_loop(on_time=0.95, longest=0.02, trips=2), run) == []   # the thresholds themselves pass


def test_each_threshold_names_itself() -> None:
    run = load_scenario('paper').run
    assert degraded_reasons(_loop(on_time=0.9312), run) == ['on time 0.9312 < run.degraded_on_time 0.95']
    assert degraded_reasons(_loop(longest=0.0853), run) == [
        'longest plant cycle 85.3 ms > run.degraded_stall 20 ms']
    assert degraded_reasons(_loop(trips=2), run) == []
    assert degraded_reasons(_loop(trips=3), run) == ['3 watchdog trips > run.degraded_trips 2']
    assert len(degraded_reasons(_loop(0.5, 0.5, 5), run)) == 3
    # lockstep / offline: no timing topic, nothing judged
    assert degraded_reasons({'rates': {}}, run) == []


def test_thresholds_come_from_the_scenario() -> None:
    d = load_scenario('paper').to_dict()
    d['run'].update(degraded_on_time=0.9, degraded_stall=0.1, degraded_trips=3)
    run = load_scenario(d).run
    assert (run.degraded_on_time, run.degraded_stall, run.degraded_trips) == (0.9, 0.1, 3)
    assert degraded_reasons(_loop(on_time=0.93, longest=0.0853, trips=2), run) == []
    d['run']['degraded_trips'] = 1.5
    with pytest.raises(ScenarioError, match='run.degraded_trips'):
        load_scenario(d)
    d['run']['degraded_trips'] = 0
    d['run']['degraded_on_time'] = 1.5
    with pytest.raises(ScenarioError, match='run.degraded_on_time'):
        load_scenario(d)
    assert dataclasses.asdict(load_scenario('paper').run)['degraded_stall'] == 0.02
