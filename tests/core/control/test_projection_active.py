"""Projection (9) in closed loop where it is active: the estimates reach the ends of Ω and stay.

In the paper run ϑ̂ never comes near a bound (min ϑ̂_1 ≈ 0.75 against 0.37), so "the
estimates stay in Ω" holds there with or without projection. With Γ = 1000 I the
adaptation drives ϑ̂_1 onto both ends of its interval within 3 s. Each test also runs
with the projection replaced by the plain Euler step ϑ̂ + Δt Γτ and shows the estimate
then leaves Ω: the check has the power to see a missing projection.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest

from arc_servo.control import arc, baselines, projection
from arc_servo.control.baselines import inverse_boxes
from arc_servo.model.ops import SCALAR, Ops
from arc_servo.scenario import load_scenario
from arc_servo.sim.simulate import SimResult, simulate

DURATION = 3.0
GAMMA = 1000.0


def _euler(theta_hat: Any, rate: Any, dt: float, lo: Any, hi: Any, ops: Ops = SCALAR) -> tuple[Any, ...]:
    """ϑ̂ + Δt Γτ without projection (SCALAR)."""
    return tuple(th + dt * r for th, r in zip(theta_hat, rate, strict=True))


@pytest.fixture
def steps(monkeypatch: pytest.MonkeyPatch) -> Iterator[Callable[[bool], list[tuple[float, ...]]]]:
    """Record every adaptation step of the ARC and the inverse baseline; optionally unprojected."""
    history: list[tuple[float, ...]] = []
    real = projection.projected_step

    def use(project: bool) -> list[tuple[float, ...]]:
        step = real if project else _euler

        def recorded(theta_hat: Any, rate: Any, dt: float, lo: Any, hi: Any, ops: Ops = SCALAR) -> Any:
            out = step(theta_hat, rate, dt, lo, hi, ops)
            history.append(tuple(float(v) for v in out))
            return out

        # the controllers import the name; patch it where they look it up
        for module in (projection, arc, baselines):
            monkeypatch.setattr(module, 'projected_step', recorded)
        return history

    yield use


def _box(intervals: Any) -> tuple[np.ndarray, np.ndarray]:
    return np.array([iv.lo for iv in intervals]), np.array([iv.hi for iv in intervals])


def _stepped_run(steps: Callable[[bool], list[tuple[float, ...]]], project: bool,
                 inverse: bool) -> tuple[SimResult, np.ndarray, np.ndarray, np.ndarray]:
    """A Γ = 1000 I run of the ARC (or the inverse baseline) with every adaptation step recorded.

    Returns:
        The run, its steps' estimates (one row a step) and the lower and upper ends of their box.
    """
    recorded = steps(project)
    if inverse:
        over = {'controller': {'type': 'inverse'}, 'inverse': {'gamma': [GAMMA] * 5}}
    else:
        over = {'controller': {'gamma': [GAMMA] * 4}}
    r = simulate(load_scenario('paper').with_overrides(**over), duration=DURATION)
    hist = np.array(recorded)
    lo, hi = _box(inverse_boxes(r.scenario.bounds) if inverse else r.scenario.bounds.theta_bounds())
    # one step per sample after the first: the patch is the step the controller uses
    assert len(hist) == len(r.t) - 1
    return r, hist, lo, hi


def test_arc_projection_holds_estimates_on_the_bounds(steps: Callable[[bool], list[tuple[float, ...]]]) -> None:
    r, hist, lo, hi = _stepped_run(steps, project=True, inverse=False)
    for th in (hist, r.theta):
        assert np.all(th >= lo) and np.all(th <= hi)       # P1 at every sample
    # the bounds are reached, not only respected: ϑ̂_1 = 1/(mb) sits on both ends of Ω
    assert np.count_nonzero(r.theta[:, 0] == lo[0]) > 100
    assert np.count_nonzero(r.theta[:, 0] == hi[0]) >= 3
    # and the loop still tracks (the projection keeps the learning controlled)
    assert np.abs(r.error[r.t >= 1.0]).max() < 1e-3


def test_arc_without_projection_leaves_omega(steps: Callable[[bool], list[tuple[float, ...]]]) -> None:
    r, hist, lo, hi = _stepped_run(steps, project=False, inverse=False)
    assert np.any(r.theta[:, 0] > hi[0])          # ϑ̂_1 runs past (mb)_min⁻¹ ...
    assert np.any(r.theta < lo) and np.any(hist < lo) and np.any(hist > hi)   # ... others below Ω
    # unprojected, the same gains track ~100x worse
    assert np.abs(r.error[r.t >= 1.0]).max() > 1e-2


def test_inverse_projection_holds_estimates_on_the_bounds(steps: Callable[[bool], list[tuple[float, ...]]]) -> None:
    r, hist, lo, hi = _stepped_run(steps, project=True, inverse=True)
    assert np.all(hist >= lo) and np.all(hist <= hi)
    # μ̂ = (bm)^ reaches both ends of its box, β̂_r its lower one
    assert np.count_nonzero(hist[:, 2] == lo[2]) > 5 and np.count_nonzero(hist[:, 2] == hi[2]) > 5
    assert np.count_nonzero(hist[:, 3] == lo[3]) > 100
    assert np.abs(r.error[r.t >= 1.0]).max() < 1e-3


def test_inverse_without_projection_leaves_its_boxes(steps: Callable[[bool], list[tuple[float, ...]]]) -> None:
    r, hist, lo, hi = _stepped_run(steps, project=False, inverse=True)
    assert np.any(hist < lo) and np.any(hist > hi)
    assert np.any(hist[:, 2] < lo[2])            # μ̂ below (bm)_min: the inverse divides by it
    assert np.abs(r.error[r.t >= 1.0]).max() > 1e-1
