"""Offline runs pinned to their recorded numbers (relative 1e-9): any change of the math shows.

The offline simulation is deterministic (no noise, fixed-step RK4, the same floating-point
operations every time), so its metrics and samples are pinned, not bounded: a loose band
let a reversed adaptation sign (max |e| 4.7x larger) and a removed projection pass.
Envelope quantities (``envelope*``, ``paper19*``, ``eps_eff``) are not pinned: the
Theorem-1 envelope is checked by tests/core/control/test_theorems.py and
test_adaptation.py against its definition.

The recorded numbers are data, in paper_pinned.json next to this file. A deliberate change
of the results needs a new recording, with the reason in the commit:
``python tests/core/sim/test_paper_pinned.py`` rewrites that file for this version of the code.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from arc_servo.analysis.metrics import metrics_from_result
from arc_servo.scenario import load_scenario
from arc_servo.sim.simulate import SimResult, simulate

# name -> (overrides of the paper scenario, duration in s); short runs: ~0.1-0.2 s each
CASES: dict[str, tuple[dict[str, Any], float]] = {
    'paper': ({}, 6.0),
    'arc_no_robust': ({'controller': {'robust': 'none'}}, 3.0),
    'pid': ({'controller': {'type': 'pid'}}, 3.0),
    'inverse': ({'controller': {'type': 'inverse'}}, 3.0),
    # Γ = 1000 I: ϑ̂_1 hits both ends of Ω (tests/core/control/test_projection_active.py)
    'projection_active': ({'controller': {'gamma': [1000.0] * 4}}, 3.0),
}

METRICS = ('samples', 'samples_window', 'e_max_abs', 'e_rms', 's_max_abs_window', 'u_max_abs',
           'u_max_abs_window', 'du_rms_window', 'gap_fraction', 'u_limited_fraction', 'theta_final', 'theta_true')
SIGNALS = ('x', 'u', 's', 'u_a', 'u_s2', 'theta', 'w', 'd_b')
INDICES = (1, 500, 1999)   # and the last sample
REL = 1e-9
# name -> record(name) when last recorded; NaN there is ϑ of the PID, which has no estimates
PINNED_FILE = Path(__file__).with_name('paper_pinned.json')


def _run(name: str) -> SimResult:
    over, duration = CASES[name]
    return simulate(load_scenario('paper').with_overrides(**over), duration=duration)


def _as_float(v: Any) -> Any:
    if isinstance(v, (list, tuple, np.ndarray)):
        return [_as_float(x) for x in v]
    return v if v is None else float(v)


def record(name: str) -> dict[str, Any]:
    """The pinned quantities of one case, as plain floats."""
    r = _run(name)
    m = metrics_from_result(r)
    idx = INDICES + ((len(r.t) - 1,) if len(r.t) - 1 not in INDICES else ())
    return {
        'metrics': {k: _as_float(m[k]) for k in METRICS},
        'adapt_dt_clamped': r.extra['adapt_dt_clamped'],
        'diverged_at': r.extra['diverged_at'],
        'samples': {i: {sig: _as_float(getattr(r, sig)[i]) for sig in SIGNALS} for i in idx},
    }


def pinned_text() -> str:
    """The content of PINNED_FILE for the current code."""
    return json.dumps({name: record(name) for name in sorted(CASES)}, indent=1, sort_keys=True) + '\n'


def load_pinned() -> dict[str, dict[str, Any]]:
    """PINNED_FILE as record() returns it (JSON object keys are strings: the sample indices made ints again)."""
    pinned = json.loads(PINNED_FILE.read_text())
    for rec in pinned.values():
        rec['samples'] = {int(i): row for i, row in rec['samples'].items()}
    return pinned


@pytest.fixture(scope='module')
def pinned() -> dict[str, dict[str, Any]]:
    return load_pinned()


@pytest.fixture(scope='module', params=sorted(CASES))
def case(request: pytest.FixtureRequest) -> tuple[str, dict[str, Any]]:
    return request.param, record(request.param)


def _same(got: Any, want: Any) -> bool:
    """got equals the pinned want to REL (lists element-wise; None, i.e. NaN in the metrics, exactly)."""
    if want is None or got is None:
        return got is want
    if isinstance(want, list):
        return isinstance(got, list) and len(got) == len(want) and all(map(_same, got, want))
    # NaN (ϑ of the PID) equals NaN; abs=0: a pinned 0.0 must stay exactly 0
    return got == pytest.approx(want, rel=REL, abs=0.0, nan_ok=True)


def test_metrics_pinned(case: tuple[str, dict[str, Any]], pinned: dict[str, dict[str, Any]]) -> None:
    name, got = case
    want = pinned[name]
    assert got['diverged_at'] is None and want['diverged_at'] is None
    assert got['adapt_dt_clamped'] == want['adapt_dt_clamped']
    for key in METRICS:
        assert _same(got['metrics'][key], want['metrics'][key]), (name, key, got['metrics'][key])


def test_samples_pinned(case: tuple[str, dict[str, Any]], pinned: dict[str, dict[str, Any]]) -> None:
    name, got = case
    want = pinned[name]
    assert sorted(got['samples']) == sorted(want['samples'])
    for i, row in want['samples'].items():
        for sig in SIGNALS:
            assert _same(got['samples'][i][sig], row[sig]), (name, i, sig, got['samples'][i][sig])


def test_paper_pins_are_the_documented_run(pinned: dict[str, dict[str, Any]]) -> None:
    """The pinned paper run is the paper's: tracking at the 1e-4 level, estimates inside Ω."""
    m = pinned['paper']['metrics']
    assert 1e-4 < m['e_max_abs'] < 1e-3
    assert m['gap_fraction'] > 0            # the backlash gap is traversed
    box = load_scenario('paper').bounds.theta_bounds()
    assert all(iv.lo < v < iv.hi for v, iv in zip(m['theta_final'], box, strict=True))
    assert all(math.isfinite(v) for v in m['theta_final'])


if __name__ == '__main__':
    PINNED_FILE.write_text(pinned_text())
    print(f'recorded {PINNED_FILE}')
