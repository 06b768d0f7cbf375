"""Scenario validation: every bad field fails with a ScenarioError naming it."""

import copy

import pytest
import yaml

from arc_servo.errors import ExpressionError, ScenarioError
from arc_servo.scenario import Scenario, builtin_scenarios, load_scenario


@pytest.fixture(scope='module')
def base():
    return load_scenario('paper').to_dict()


def _mutate(d, path, value):
    """Set d[path] (path: tuple of keys/indices) on a deep copy; value _DEL deletes."""
    d = copy.deepcopy(d)
    obj = d
    for key in path[:-1]:
        obj = obj[key]
    if value is _DEL:
        del obj[path[-1]]
    else:
        obj[path[-1]] = value
    return d


_DEL = object()


def test_paper_loads():
    sc = load_scenario('paper')
    assert isinstance(sc, Scenario)
    assert 'paper' in builtin_scenarios()
    assert sc.spec.order == 2 and sc.spec.p == 2
    assert sc.params.a == (1.0, -2.0) and sc.params.b == 1.0
    assert (sc.params.backlash.m, sc.params.backlash.B_r, sc.params.backlash.B_l) == (1.2, 0.5, -0.8)
    assert sc.period == 0.001
    assert sc.controller.k_s1 == 8.0 and sc.controller.epsilon == 0.01
    assert len(sc.controller.gamma) == 4 and len(sc.controller.theta0) == 4
    # theta0 from m_hat = b_hat = 1, a_hat = [1, -2], d_c_hat = 0
    assert sc.controller.theta0 == pytest.approx((1.0, 1.0, -2.0, 0.0))
    assert sc.trajectory.derivatives(0.0, 2)[1] == pytest.approx(0.5 * (1 + 1.6 + 2.7 + 3.5))


BAD = [
    # (path, value, expected field)
    (('bounds', 'a_min'), [2.0, -3.0], 'bounds.a_min[0]'),
    (('bounds', 'a_max'), [1.5, -4.0], 'bounds.a_min[1]'),
    (('bounds', 'm_min'), 2.0, 'bounds.m_min'),
    (('bounds', 'mBr_min'), 1.3, 'bounds.mBr_min'),
    (('bounds', 'b_min'), 0.0, 'bounds.b_min'),
    (('bounds', 'b_min'), -0.5, 'bounds.b_min'),
    (('bounds', 'b_min'), 1.6, 'bounds.b_min'),              # b_min > b_max
    (('bounds', 'm_min'), 0.0, 'bounds.m_min'),
    (('bounds', 'mBl_max'), 0.1, 'bounds.mBl_max'),
    (('bounds', 'B0'), -0.1, 'bounds.B0'),
    (('controller', 'epsilon'), 0.0, 'controller.epsilon'),
    (('controller', 'epsilon'), -0.01, 'controller.epsilon'),
    (('controller', 'k_s1'), 0.0, 'controller.k_s1'),
    (('controller', 'period'), -1e-3, 'controller.period'),
    (('controller', 'theta0'), [10.0, 1.0, -2.0, 0.0], 'controller.theta0[0]'),
    (('controller', 'theta0'), [1.0, 1.0, -0.2, 0.0], 'controller.theta0[2]'),
    (('controller', 'theta0'), [1.0, 1.0, -2.0, 5.0], 'controller.theta0[3]'),
    (('controller', 'theta0'), [1.0, 1.0, -2.0], 'controller.theta0'),
    (('controller', 'theta0'), {'m_hat': 1.0, 'b_hat': 1.0, 'a_hat': [1.0, -2.0], 'x': 0}, 'controller.theta0.x'),
    (('controller', 'gamma'), [10.0, 10.0, 10.0], 'controller.gamma'),
    (('controller', 'gamma'), [10.0, -1.0, 10.0, 10.0], 'controller.gamma[1]'),
    (('controller', 'robust'), 'strong', 'controller.robust'),
    (('controller', 'gain_margin'), 1.5, 'controller.gain_margin'),
    (('controller', 'k_s1'), 1000.0, 'controller.k_s1'),       # above the sampled gain cap
    # unknown keys
    (('bogus',), 1, 'bogus'),
    (('bounds', 'bogus'), 1, 'bounds.bogus'),
    (('controller', 'kp'), 1, 'controller.kp'),
    (('plant', 'backlash', 'gap'), 1, 'plant.backlash.gap'),
    (('run', 'bogus'), 1, 'run.bogus'),
    (('trajectory', 'bogus'), 1, 'trajectory.bogus'),
    # wrong types
    (('controller', 'k_s1'), '8', 'controller.k_s1'),
    (('plant', 'b'), True, 'plant.b'),
    (('bounds', 'B0'), False, 'bounds.B0'),
    (('plant', 'order'), 2.0, 'plant.order'),
    (('plant', 'order'), True, 'plant.order'),
    (('plant', 'a'), [1.0], 'plant.a'),
    (('plant', 'a'), [1.0, 'x'], 'plant.a[1]'),
    (('plant', 'x0'), [0.1, 1.0, 0.0], 'plant.x0'),
    (('bounds', 'a_min'), [0.5], 'bounds.a_min'),
    (('plant', 'backlash'), 1.2, 'plant.backlash'),
    (('plant', 'backlash', 'm'), 'big', 'plant.backlash.m'),
    (('plant', 'backlash', 'B_l'), 0.3, 'plant.backlash.B_l'),
    (('plant', 'regressors'), 'x1', 'plant.regressors'),
    (('trajectory', 'amplitudes'), [0.5, 0.5], 'trajectory.frequencies'),
    (('trajectory', 'type'), 'ramp', 'trajectory.type'),
    (('run', 'duration'), 'long', 'run.duration'),
    (('plant', 'w0'), 5.0, 'plant.w0'),                         # outside the backlash band
    # truth outside what the controller is told
    (('plant', 'a'), [2.0, -2.0], 'plant.a[0]'),
    (('plant', 'b'), 2.0, 'plant.b'),
    (('plant', 'backlash'), {'m': 1.2, 'B_r': 2.0, 'B_l': -0.8}, 'plant.backlash'),
    # missing
    (('controller', 'epsilon'), _DEL, 'controller.epsilon'),
    (('plant', 'backlash'), _DEL, 'plant.backlash'),
    (('bounds',), _DEL, 'bounds'),
]


@pytest.mark.parametrize('path, value, field', BAD, ids=[f'{b[2]}-{i}' for i, b in enumerate(BAD)])
def test_bad_field_is_named(base, path, value, field):
    with pytest.raises(ScenarioError) as ei:
        load_scenario(_mutate(base, path, value))
    assert ei.value.field == field
    assert field in str(ei.value)


FORMULAS = [
    ('__import__("os")', 'regressors'),
    ('x1.real', 'regressors'),
    ('y', 'regressors'),
    ('x3', 'regressors'),                   # order 2: no x3
    ('t * x1', 'regressors'),               # t is allowed only in the disturbance
    ('(lambda: 1)()', 'regressors'),
    ('x1 if x2 else 0', 'regressors'),
    ('sin(x1, k=1)', 'regressors'),
    ('"abc"', 'regressors'),
    ('x1 +', 'regressors'),                 # syntax error
    ('open("f")', 'disturbance'),
    ('y * sin(t)', 'disturbance'),
    ('[x1][0]', 'disturbance'),
    ('x1 < x2', 'disturbance'),
]


@pytest.mark.parametrize('formula, where', FORMULAS)
def test_unsafe_or_unknown_formula(base, formula, where):
    if where == 'regressors':
        d = _mutate(base, ('plant', 'regressors'), [formula, 'x2 * sin(x1)'])
        field = 'plant.regressors[0]'
    else:
        d = _mutate(base, ('plant', 'disturbance'), formula)
        field = 'plant.disturbance'
    with pytest.raises(ExpressionError) as ei:
        load_scenario(d)
    assert isinstance(ei.value, ScenarioError)
    assert ei.value.field == field


def test_allowed_formulas_accepted(base):
    d = _mutate(base, ('plant', 'regressors'), ['tanh(x1) + pi * e', 'abs(x2) ** 2 * sat(x1)'])
    d['plant']['disturbance'] = '0.05 * sin(t) * cos(x1)'
    sc = load_scenario(d)
    assert sc.spec.p == 2


def test_round_trip(base):
    sc = load_scenario('paper')
    d = sc.to_dict()
    assert load_scenario(d).to_dict() == d
    assert d == base
    # to_dict returns a copy: mutating it does not change the scenario
    d['controller']['k_s1'] = 99.0
    assert sc.to_dict()['controller']['k_s1'] == 8.0
    # a modified scenario round-trips too
    sc2 = sc.with_overrides(controller={'robust': 'remark1', 'epsilon': 0.5})
    assert sc2.controller.robust == 'remark1' and sc2.controller.epsilon == 0.5
    assert load_scenario(sc2.to_dict()).to_dict() == sc2.to_dict()
    assert sc2.to_dict()['plant'] == base['plant']


def test_yaml_file_path(tmp_path, base):
    d = _mutate(base, ('controller', 'k_s1'), 5.0)
    f = tmp_path / 'my.yaml'
    f.write_text(yaml.safe_dump(d))
    sc = load_scenario(f)
    assert sc.controller.k_s1 == 5.0
    assert load_scenario(str(f)).to_dict() == sc.to_dict()
    g = tmp_path / 'other.yml'
    g.write_text(yaml.safe_dump(base))
    assert load_scenario(g).to_dict() == base


def test_yaml_file_bad_field_named(tmp_path, base):
    f = tmp_path / 'bad.yaml'
    f.write_text(yaml.safe_dump(_mutate(base, ('controller', 'epsilon'), -1.0)))
    with pytest.raises(ScenarioError) as ei:
        load_scenario(f)
    assert ei.value.field == 'controller.epsilon'


def test_missing_and_invalid_yaml_file(tmp_path):
    with pytest.raises(ScenarioError, match='cannot read'):
        load_scenario(tmp_path / 'nope.yaml')
    bad = tmp_path / 'broken.yaml'
    bad.write_text('plant: [1, 2\n')
    with pytest.raises(ScenarioError, match='invalid YAML'):
        load_scenario(bad)
    lst = tmp_path / 'list.yaml'
    lst.write_text('- 1\n- 2\n')
    with pytest.raises(ScenarioError, match='mapping'):
        load_scenario(lst)


def test_unknown_scenario_name():
    with pytest.raises(ScenarioError) as ei:
        load_scenario('no_such_scenario')
    msg = str(ei.value)
    assert 'no_such_scenario' in msg
    assert 'paper' in msg            # lists the built-in ones
    assert ei.value.field == ''
