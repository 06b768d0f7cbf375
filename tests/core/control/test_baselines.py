"""Baseline controllers (arc_servo.baselines): tracking, PID clamp/anti-windup, validation
(the node: tests/ros/test_baselines_node.py).

The tracking bounds are ~2.5-3x the max |e| measured on the noise-free paper scenario,
6 s, window t >= 2 s (docs/baselines.md, "Test bounds"): ARC without robust term 7.4e-3,
PID 1.8e-4, smooth inverse 4.0e-5.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from arc_servo.control.arc import ARCController
from arc_servo.control.baselines import InverseController, PIDConfig, PIDController
from arc_servo.control.factory import make_controller
from arc_servo.errors import ModelError, ScenarioError
from arc_servo.model.ops import ARRAY
from arc_servo.model.plant import Plant
from arc_servo.scenario import load_scenario
from arc_servo.sim.simulate import draw_parameters, simulate, simulate_batch

DURATION, WINDOW = 6.0, 2.0

# name -> (overrides, bound on max |e| for t >= 2 s, measured max |e|)
TRACKING = {
    'arc_no_robust': ({'controller': {'robust': 'none'}}, 2.0e-2, 7.38e-3),
    'pid': ({'controller': {'type': 'pid'}}, 5.0e-4, 1.77e-4),
    'inverse': ({'controller': {'type': 'inverse'}}, 1.0e-4, 4.04e-5),
}


@pytest.mark.parametrize('name', sorted(TRACKING))
def test_baseline_tracks_paper_trajectory(name: str) -> None:
    """Each baseline tracks the paper trajectory within its documented bound (noise-free)."""
    over, bound, measured = TRACKING[name]
    assert 2.0 <= bound / measured <= 3.0          # the bound follows from the measurement
    res = simulate(load_scenario('paper').with_overrides(**over), duration=DURATION)
    assert res.extra['diverged_at'] is None
    assert len(res.t) == int(DURATION * 1000)
    e = np.abs(res.error[res.t >= WINDOW])
    assert np.max(e) < bound
    assert np.all(np.isfinite(res.u))


def test_factory_selects_by_type() -> None:
    sc = load_scenario('paper')
    assert type(make_controller(sc)) is ARCController
    assert type(make_controller(sc.with_overrides(controller={'type': 'pid'}))) is PIDController
    assert type(make_controller(sc.with_overrides(controller={'type': 'inverse'}))) is InverseController


def test_arc_default_unchanged() -> None:
    """type arc (the default) is the ARCController, bit for bit."""
    sc = load_scenario('paper')
    a = simulate(sc, duration=0.3)
    direct = ARCController(sc.spec, sc.bounds, sc.controller)
    u = []
    plant = Plant.from_params(sc.spec, sc.params, period=sc.period, substeps=sc.substeps)
    traj = sc.trajectory
    for k in range(300):
        out = direct.step(k * sc.period, plant.x, traj.derivatives(k * sc.period, 2))
        plant.apply(out.u)
        u.append(out.u)
        plant.advance(sc.period)
    assert np.array_equal(np.array(u), a.u)


def _pid(**kw: Any) -> PIDController:
    sc = load_scenario('paper')
    return PIDController(sc.spec, sc.controller, PIDConfig(**kw), 4)


def test_pid_output_clamp_and_conditional_antiwindup() -> None:
    """A step the output cannot follow: u stays at u_max and the integrator does not wind."""
    pid = _pid(kp=100.0, ki=1000.0, kd=0.0, i_clamp=5.0, u_max=2.0, antiwindup='conditional')
    xd = (1.0, 0.0, 0.0)                       # step of the reference to 1, plant at rest at 0
    for k in range(200):
        out = pid.step(k * 1e-3, (0.0, 0.0), xd)
        assert out.u == 2.0
        assert out.u_a + out.u_s1 + out.u_s2 == pytest.approx(out.u)
    assert pid.u_i == 0.0                       # integration stopped while saturated
    # error reversed: integration resumes at once (it drives out of saturation)
    pid.step(0.2, (1.5, 0.0), xd)
    assert pid.u_i == pytest.approx(-1e-3 * 1000.0 * 0.5)


def test_pid_without_antiwindup_winds_to_the_clamp() -> None:
    pid = _pid(kp=100.0, ki=1000.0, kd=0.0, i_clamp=5.0, u_max=2.0, antiwindup='none')
    for k in range(200):
        pid.step(k * 1e-3, (0.0, 0.0), (1.0, 0.0, 0.0))
    assert pid.u_i == 5.0                       # wound up to i_clamp (1000 * 1 * 0.199 s > 5)


def test_pid_back_calculation_settles_below_the_clamp() -> None:
    """Back-calculation: u_i settles where −ki e + (u_sat − u)/T_t = 0, far below windup."""
    pid = _pid(kp=100.0, ki=1000.0, kd=0.0, i_clamp=500.0, u_max=2.0, antiwindup='back_calculation',
               tracking_time=0.01)
    vals = []
    for k in range(400):
        pid.step(k * 1e-3, (0.0, 0.0), (1.0, 0.0, 0.0))
        vals.append(pid.u_i)
    # fixed point: 1000 + (2 − (100 + u_i))/0.01 = 0 → u_i = −88
    assert vals[-1] == pytest.approx(-88.0, abs=1e-6)
    assert abs(vals[-1]) < 500.0


def test_pid_derivative_on_measured_velocity() -> None:
    pid = _pid(kp=1.0, ki=0.0, kd=10.0, u_max=100.0)
    out = pid.step(0.0, (0.0, 2.0), (0.0, 0.5, 0.0))
    assert out.u == pytest.approx(-10.0 * 1.5)
    assert all(math.isnan(v) for v in out.theta) and math.isnan(out.envelope)


@pytest.mark.parametrize(('section', 'value', 'field'), [
    ('pid', {'kp': -1.0}, 'pid.kp'),
    ('pid', {'ki': -1.0}, 'pid.ki'),
    ('pid', {'u_max': 0.0}, 'pid.u_max'),
    ('pid', {'i_clamp': 'big'}, 'pid.i_clamp'),
    ('pid', {'antiwindup': 'clamp'}, 'pid.antiwindup'),
    ('pid', {'gain': 1.0}, 'pid.gain'),
    ('pid', [1, 2], 'pid'),
    ('inverse', {'kappa': 0.0}, 'inverse.kappa'),
    ('inverse', {'k': -5.0}, 'inverse.k'),
    ('inverse', {'gamma': [1.0, 1.0]}, 'inverse.gamma'),
    ('inverse', {'gamma': [1.0, 1.0, -1.0, 1.0, 1.0]}, 'inverse.gamma[2]'),
    ('inverse', {'bm_hat0': 10.0}, 'inverse.bm_hat0'),
    ('inverse', {'bmBl_hat0': 0.5}, 'inverse.bmBl_hat0'),
    ('inverse', {'a_hat0': [9.0, -2.0]}, 'inverse.a_hat0[0]'),
    ('inverse', {'m_hat': 1.0}, 'inverse.m_hat'),
    ('controller', {'type': 'lqr'}, 'controller.type'),
])
def test_invalid_baseline_field_named(section: str, value: Any, field: str) -> None:
    d = load_scenario('paper').to_dict()
    if section == 'controller':
        d['controller'].update(value)
    else:
        d['controller']['type'] = section
        d[section] = value
    with pytest.raises(ScenarioError) as info:
        load_scenario(d)
    assert info.value.field == field


def test_normalised_form_round_trips() -> None:
    paper = load_scenario('paper').to_dict()
    assert paper['controller']['type'] == 'arc' and 'pid' not in paper and 'inverse' not in paper
    assert load_scenario(paper).to_dict() == paper
    for kind in ('pid', 'inverse'):
        d = load_scenario('paper').with_overrides(controller={'type': kind}).to_dict()
        assert kind in d                       # defaults filled in
        assert load_scenario(d).to_dict() == d
    d = load_scenario('paper').with_overrides(controller={'type': 'pid'}, pid={'kp': 1000.0}).to_dict()
    assert d['pid']['kp'] == 1000.0 and d['pid']['kd'] == PIDConfig().kd


def test_batch_simulator_rejects_baselines() -> None:
    sc = load_scenario('paper').with_overrides(controller={'type': 'pid'})
    params = draw_parameters(sc, 2, np.random.default_rng(0))
    with pytest.raises(ModelError, match='controller.type arc only'):
        simulate_batch(sc, params, duration=0.01)
    with pytest.raises(ModelError, match='SCALAR'):
        make_controller(sc, ARRAY)
