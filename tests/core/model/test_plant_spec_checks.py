"""PlantSpec, PlantParams and ControllerConfig: normalised fields and checks with their messages.

The scenario loader checks the same fields first; these classes are also built directly
(the nodes, the tests), so their own checks are tested here.
"""

from __future__ import annotations

import math

import pytest

from arc_servo.control.arc import ControllerConfig, gain_cap
from arc_servo.errors import ExpressionError, ModelError
from arc_servo.model.backlash import BacklashParams
from arc_servo.model.plant import PlantParams, PlantSpec


def test_spec_formulas_are_normalised():
    spec = PlantSpec(2, ('x1*x2',), 'sin(t)*x1')
    assert spec.regressors == ('x1 * x2',) and spec.disturbance == 'sin(t) * x1'


@pytest.mark.parametrize(('args', 'field'), [
    ((2, ('t*x1',)), 'plant.regressors[0]'),           # t is not allowed in a regressor
    ((2, ('x1', 'bogus(x1)')), 'plant.regressors[1]'),
    ((2, ('x1',), 'x3'), 'plant.disturbance'),
])
def test_spec_names_the_bad_formula(args, field):
    with pytest.raises(ExpressionError) as info:
        PlantSpec(*args)
    assert info.value.field == field


def test_spec_order_message():
    with pytest.raises(ModelError, match=r"^plant order must be an integer >= 1, got 0$"):
        PlantSpec(0, ('x1',))


BL = BacklashParams(1.0, 0.5, -0.5)


def test_params_are_tuples_of_floats():
    p = PlantParams([1, 2], 1.0, BL, [0, 1])
    assert p.a == (1.0, 2.0) and p.x0 == (0.0, 1.0)
    assert all(type(v) is float for v in (*p.a, *p.x0))


def test_params_w0_may_sit_on_either_line():
    PlantParams((1.0,), 1.0, BL, (0.0, 0.0), w0=-0.5, u0=0.0)     # m (u0 - B_r)
    PlantParams((1.0,), 1.0, BL, (0.0, 0.0), w0=0.5, u0=0.0)      # m (u0 - B_l)


@pytest.mark.parametrize(('kw', 'message'), [
    ({'a': (math.nan,)}, r'^plant parameters and initial conditions must be finite$'),
    ({'b': 0.0}, r'^b must be > 0 \(its sign is known, Section II\), got 0.0$'),
    ({'w0': 0.6}, r'^w\(0\)=0.6 must lie in \[-0.5, 0.5\] for u\(0\)=0.0$'),
])
def test_params_messages(kw, message):
    args = {'a': (1.0,), 'b': 1.0, 'backlash': BL, 'x0': (0.0, 0.0), **kw}
    with pytest.raises(ModelError, match=message):
        PlantParams(**args)


def _cfg(**kw):
    args = {'period': 1e-3, 'lam': 20.0, 'k_s1': 8.0, 'epsilon': 0.01, 'gamma': (10.0,) * 4,
            'theta0': (1.0, 1.0, -2.0, 0.0), **kw}
    return ControllerConfig(**args)


@pytest.mark.parametrize(('kw', 'field'), [
    ({'gamma': (10.0, -1.0, 10.0, 10.0)}, 'controller.gamma'), ({'period': 0.0}, 'controller.period'),
    ({'lam': -1.0}, 'controller.lambda'), ({'epsilon': math.inf}, 'controller.epsilon'),
    ({'gain_margin': 1.5}, 'controller.gain_margin'), ({'loop_delay': 1.5}, 'controller.loop_delay'),
])
def test_controller_config_names_the_field(kw, field):
    with pytest.raises(ModelError, match=f'^{field}: '):
        _cfg(**kw)


def test_gain_cap_uses_the_delay_limit():
    """c a*(d) / (T (mb)_max), a*(d) = 2 sin(pi/(4d + 2)); d = 1 gives a* = 1, so try d = 0 and 2."""
    for d in (0, 2):
        want = 0.5 * 2 * math.sin(math.pi / (4 * d + 2)) / (1e-3 * 2.7)
        assert gain_cap(_cfg(loop_delay=d), 2.7) == pytest.approx(want, rel=1e-12)
    assert gain_cap(_cfg(robust='remark1'), 2.7) == math.inf
