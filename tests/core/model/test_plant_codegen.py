"""The generated plant functions: names, source, shared subexpressions computed once, step count."""

from __future__ import annotations

import pytest

from arc_servo.errors import ModelError
from arc_servo.model.backlash import BacklashParams
from arc_servo.model.plant import Plant, PlantParams, PlantSpec


def _spec() -> PlantSpec:
    return PlantSpec(2, ('sin(x1) * x2', 'sin(x1) + x2'), '0.1 * cos(t)')


def test_compiled_functions_are_named_and_keep_their_spec():
    spec = _spec()
    c = spec.compile()
    assert c.spec is spec
    assert (c.regressors.__name__, c.disturbance.__name__, c.accel.__name__, c.rk4.__name__) == (
        'regressors', 'disturbance', 'accel', 'rk4')
    assert c.rk4.source.startswith('def rk4(t, h, x1, x2, w, a1, a2, b):')
    assert c.regressors.source.startswith('def regressors(x1, x2):')


def test_repeated_subexpressions_are_computed_once():
    """sin(x1) appears in both regressors: evaluated once; b * w appears in all four RK4 stages:
    evaluated once; Δ at t + h/2 serves stages 2 and 3: evaluated once."""
    c = _spec().compile()
    src = c.regressors.source
    assert src.count('sin(x1)') == 1
    assert c.regressors(0.5, 2.0) == pytest.approx((0.958851077208406, 2.479425538604203))
    rk = c.rk4.source
    assert rk.count('b * w') == 1
    assert rk.count('cos(t2)') == 1 and rk.count('cos(t4)') == 1 and rk.count('cos(t)') == 1
    assert rk.count('t4 = t + h') == 1 and rk.index('t4 = t + h') > rk.index('t2 = t + hh')


def _plant() -> Plant:
    params = PlantParams((-1.0, 0.5), 2.0, BacklashParams(1.0, 0.5, -0.5), (0.3, -0.2), w0=0.1, u0=0.2)
    return Plant.from_params(_spec(), params, period=1e-3, substeps=2)


def test_advance_by_h_max_is_one_rk4_step():
    p = _plant()
    want = p.compiled.rk4(0.0, 5e-4, 0.3, -0.2, 0.1, -1.0, 0.5, 2.0)
    p.advance(5e-4)
    assert p.x == want                       # one step of h = h_max, bit for bit
    two = _plant()
    two.advance(1e-3)                        # two steps of h_max
    x1 = two.compiled.rk4(0.0, 5e-4, 0.3, -0.2, 0.1, -1.0, 0.5, 2.0)
    assert two.x == two.compiled.rk4(5e-4, 5e-4, *x1, 0.1, -1.0, 0.5, 2.0)


def test_plant_rejects_bad_steps_with_their_message():
    p = _plant()
    with pytest.raises(ModelError, match=r'^dt must be > 0, got -0.1$'):
        p.advance(-0.1)
    with pytest.raises(ModelError, match=r'^h_max must be > 0, got 0.0$'):
        Plant(p.compiled, p.a, p.b, p.m, p.B_r, p.B_l, p.x0, p.w0, p.u0, 0.0)
