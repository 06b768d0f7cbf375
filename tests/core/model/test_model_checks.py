"""Argument checks and small accessors of the model: Backlash, Interval, the paper's bounds."""

from __future__ import annotations

import pytest

from arc_servo.errors import ModelError
from arc_servo.model.backlash import Backlash, BacklashBounds, BacklashParams, gap_mask
from arc_servo.model.bounds import Interval, ParameterBounds, paper_theta_bounds
from arc_servo.model.plant import Plant, PlantParams, PlantSpec
from arc_servo.scenario import load_scenario


def test_backlash_state_before_and_after_a_step():
    p = BacklashParams(1.2, 0.5, -0.8)
    bl = Backlash(p, 0.3, 0.2)
    assert bl.u == 0.2 and bl.w == 0.3
    assert bl.d_b == pytest.approx(0.3 - 1.2 * 0.2)
    assert bl.in_gap()                       # 1.2 (0.2 - 0.5) < 0.3 < 1.2 (0.2 + 0.8)
    bl.step(2.0)                             # onto the right line
    assert bl.w == pytest.approx(1.8) and not bl.in_gap()
    assert bl.in_gap(tol=-1e-9)              # a negative tolerance counts the line as inside
    bl.step(1.9)
    assert bl.in_gap() and bl.w == pytest.approx(1.8)


def test_backlash_rejects_w0_with_its_band_in_the_message():
    with pytest.raises(ModelError, match=r'w\(0\)=5.0 must lie in \[-0.6, 0.96\] for u\(0\)=0.0'):
        Backlash(BacklashParams(1.2, 0.5, -0.8), 5.0, 0.0)


def test_interval_checks_and_products():
    assert Interval(-1.0, 2.0) * Interval(-3.0, 0.5) == Interval(-6.0, 3.0)
    assert Interval(0.25, 2.0).reciprocal() == Interval(0.5, 4.0)
    assert Interval(1.0, 3.0).width == 2.0
    assert 1.0 in Interval(1.0, 3.0) and 3.0 in Interval(1.0, 3.0) and 3.5 not in Interval(1.0, 3.0)
    for lo, hi in ((0.0, 1.0), (-1.0, 0.0), (-1.0, 1.0)):
        with pytest.raises(ModelError, match='reciprocal of an interval containing 0'):
            Interval(lo, hi).reciprocal()
    with pytest.raises(ModelError, match=r'empty interval \[2.0, 1.0\]'):
        Interval(2.0, 1.0)
    with pytest.raises(ModelError, match='must be finite'):
        Interval(0.0, float('inf'))


def test_paper_theta_bounds_d_c_component():
    """Remark 1 literally: theta_max,4 = delta_d/(mb)_min, theta_min,4 = -delta_d/(mb)_max."""
    bd = load_scenario('paper').bounds
    t_min, t_max = paper_theta_bounds(bd)
    assert t_max[3] == pytest.approx(1.05 / 0.25)
    assert t_min[3] == pytest.approx(-1.05 / 2.7)
    assert t_max[0] == pytest.approx(1 / 0.25) and t_min[0] == pytest.approx(1 / 2.7)


def test_backlash_defaults_to_u0_zero():
    bl = Backlash(BacklashParams(1.2, 0.5, -0.8), 0.0)
    assert bl.u == 0.0 and bl.d_b == 0.0


def test_gap_mask_is_strict_by_its_tolerance():
    # lines at u = 0.5: m (u - B_r) = 0.1, m (u - B_l) = 0.9 (m = 1, B_r = 0.4, B_l = -0.4)
    assert gap_mask(0.5, 0.5, 1.0, 0.4, -0.4)                    # default tol 1e-12
    assert not gap_mask(0.5, 0.5, 1.0, 0.4, -0.4, tol=0.5)
    # exactly tol above the right line (0 + 1e-12 at u = B_r): not strictly inside
    assert not gap_mask(1e-12, 0.5, 1.0, 0.5, -0.5)
    assert not gap_mask(1.0 - 1e-12, 0.5, 1.0, 0.5, -0.5)
    assert gap_mask(2e-12, 0.5, 1.0, 0.5, -0.5)


def _plant(**kw):
    spec = PlantSpec(2, ('x1',))
    params = PlantParams((-1.0,), 2.0, BacklashParams(1.0, 0.5, -0.5), (0.3, -0.2), w0=0.1, u0=0.2)
    return Plant.from_params(spec, params, **{'period': 1e-3, 'substeps': 2, **kw})


def test_plant_starts_from_u0_w0():
    p = _plant()
    assert (p.u, p.w, p.x, p.t) == (0.2, 0.1, (0.3, -0.2), 0.0)
    assert p.d_b == pytest.approx(0.1 - 0.2)
    assert p.h_max == pytest.approx(5e-4)


def test_plant_in_gap_near_either_line():
    p = _plant()
    p.apply(-0.2)                   # lines at -0.7 and 0.3, w = 0.1 held: inside
    assert p.in_gap() and p.w == 0.1
    p.apply(-0.4)                   # left line at 0.1 = w: on it, not inside ...
    assert not p.in_gap()
    assert p.in_gap(tol=-1e-9)      # ... unless the tolerance counts the line in


@pytest.mark.parametrize(('kw', 'message'), [
    ({'period': 0.0}, r'^need period > 0 and substeps >= 1$'),
    ({'substeps': 0}, r'^need period > 0 and substeps >= 1$'),
])
def test_plant_from_params_rejects(kw, message):
    with pytest.raises(ModelError, match=message):
        _plant(**kw)


def test_plant_from_params_rejects_sizes():
    spec = PlantSpec(2, ('x1',))
    bl = BacklashParams(1.0, 0.5, -0.5)
    with pytest.raises(ModelError, match=r'^need 1 values of a and 2 of x0$'):
        Plant.from_params(spec, PlantParams((1.0, 2.0), 1.0, bl, (0.0, 0.0)), period=1e-3, substeps=1)
    with pytest.raises(ModelError, match=r'^need 1 values of a and 2 of x0$'):
        Plant.from_params(spec, PlantParams((1.0,), 1.0, bl, (0.0,)), period=1e-3, substeps=1)


@pytest.mark.parametrize(('args', 'message'), [
    ((0.0, 0.5, -0.8), r'^backlash m must be > 0, got 0.0$'),
    ((float('nan'), 0.5, -0.8), r'^backlash m must be finite$'),
    ((1.0, -0.5, -0.8), r'^backlash m\*B_r must be > 0 \(Assumption 3\), got -0.5$'),
    ((1.0, 0.5, 0.8), r'^backlash m\*B_l must be < 0 \(Assumption 3\), got 0.8$'),
])
def test_backlash_params_messages(args, message):
    with pytest.raises(ModelError, match=message):
        BacklashParams(*args)


def test_backlash_bounds_may_be_points_and_contain_their_corners():
    box = BacklashBounds(1.0, 1.0, 0.5, 0.5, -0.8, -0.8)        # every bound a point: allowed
    assert box.contains(BacklashParams(1.0, 0.5, -0.8))
    box = BacklashBounds(1.0, 2.0, 0.5, 1.0, -0.8, -0.4)
    for m in (1.0, 2.0):
        for mbr in (0.5, 1.0):
            for mbl in (-0.8, -0.4):
                assert box.contains(BacklashParams(m, mbr / m, mbl / m)), (m, mbr, mbl)


@pytest.mark.parametrize(('args', 'message'), [
    ((0.0, 1.0, 0.1, 0.2, -0.2, -0.1), r'^need 0 < m_min <= m_max$'),
    ((1.0, 2.0, 0.3, 0.2, -0.2, -0.1), r'^need 0 < mBr_min <= mBr_max$'),
    ((1.0, 2.0, 0.1, 0.2, -0.1, -0.2), r'^need mBl_min <= mBl_max < 0$'),
])
def test_backlash_bounds_messages(args, message):
    with pytest.raises(ModelError, match=message):
        BacklashBounds(*args)


def _bounds(**kw):
    args = {'a': (Interval(0.5, 1.5),), 'b': Interval(0.5, 1.5),
            'backlash': BacklashBounds(0.5, 1.8, 0.1, 1.2, -1.5, -0.5), 'B0': 0.05, 'delta_d': 1.0,
            'delta_Delta': 2.0}
    args.update(kw)
    return ParameterBounds(**args)


def test_parameter_bounds_accept_points_and_zero_bounds():
    assert Interval(1.0, 1.0).width == 0.0
    bd = _bounds(B0=0.0, delta_d=0.0, delta_Delta=0.0)
    assert bd.delta_bar_max == 0.0 and bd.p == 1


@pytest.mark.parametrize(('kw', 'message'), [
    ({'b': Interval(0.0, 1.0)}, r'^b_min must be > 0, got 0.0$'),
    ({'B0': -1.0}, r'^B0 must be finite and >= 0, got -1.0$'),
    ({'delta_d': float('inf')}, r'^delta_d must be finite and >= 0, got inf$'),
    ({'delta_Delta': float('nan')}, r'^delta_Delta must be finite and >= 0, got nan$'),
])
def test_parameter_bounds_messages(kw, message):
    with pytest.raises(ModelError, match=message):
        _bounds(**kw)
