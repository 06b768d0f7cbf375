"""Runs that fail say so: divergence, saturation, a violated envelope, estimates at a bound; eps_eff recorded."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from arc_servo.analysis import figures
from arc_servo.analysis.metrics import (
    RunSeries,
    compute_metrics,
    divergence,
    metrics_from_bag,
    metrics_from_result,
    outcome_notes,
    series_from_bag,
)
from arc_servo.bag import BagWriter, make_custom_data, read_bag
from arc_servo.contract import TOPIC_DIAGNOSTICS, contract, diagnostics_fields
from arc_servo.scenario import load_scenario
from arc_servo.sim.result_bag import DIVERGENCE_KEY, result_rows, write_result_bag
from arc_servo.sim.simulate import simulate


@pytest.fixture(scope='module')
def paper() -> object:
    return simulate(load_scenario('paper'), duration=2.5)


@pytest.fixture(scope='module')
def literal() -> object:
    """(18) literally with the default actuator limit: bounded, but saturated: diverged by the saturation rule."""
    return simulate(load_scenario('paper').with_overrides(controller={'robust': 'remark1'}), duration=2.5)


@pytest.fixture(scope='module')
def diverged() -> object:
    """(18) literally, actuator unlimited: diverges in the second sample."""
    sc = load_scenario('paper').with_overrides(controller={'robust': 'remark1'}, safety={'u_limit': 1e15})
    return simulate(sc, duration=0.2)


def test_clean_run_has_no_notes(paper: object) -> None:
    m = metrics_from_result(paper)  # type: ignore[arg-type]
    assert m['diverged'] is False and m['diverged_at'] is None and m['diverged_reason'] is None
    assert m['envelope_violated'] is False and m['u_limited_fraction'] == 0.0
    assert m['theta_at_bound_fraction'] == 0.0 and m['theta_at_bound_fractions'] == [0.0] * 4
    assert outcome_notes(m) == []


def test_literal_18_saturated_and_violated(literal: object) -> None:
    m = metrics_from_result(literal)  # type: ignore[arg-type]
    # u beyond the limit from t = 0.481 s on for longer than 1/(2 (mb)_min k_s1) = 0.25 s
    assert (m['diverged'], m['diverged_at']) == (True, 731 * 1e-3)
    assert m['diverged_reason'] == ('u beyond safety.u_limit = 1000 for more than run.diverged_saturation_time '
                                    '= 0.25 s')
    assert len(literal.t) == 2500                     # type: ignore[attr-defined]  # recorded to the end
    assert m['envelope_violated'] is True and m['envelope_frac_inside'] < 0.5
    assert m['u_limited_fraction'] > 0.9
    assert m['theta_at_bound_fraction'] > 0.5
    assert m['theta_at_bound_fraction'] >= max(m['theta_at_bound_fractions'])
    notes = outcome_notes(m)
    assert notes[0] == f"DIVERGED at t = 0.731 s: {m['diverged_reason']}"
    assert notes[1].startswith('u saturated ') and notes[2].startswith('ENVELOPE VIOLATED')
    outside = int(np.count_nonzero(~(np.abs(literal.s) <= literal.envelope)))  # type: ignore[attr-defined]
    assert notes[2] == (f'ENVELOPE VIOLATED: |s| above its envelope in {outside} of 2500 samples '
                        f'({100 * outside / 2500:.3g} %)')


def test_diverged_run_metrics_and_its_bag(diverged: object, tmp_path: Path) -> None:
    m = metrics_from_result(diverged)  # type: ignore[arg-type]
    assert m['diverged'] is True and m['diverged_at'] == pytest.approx(0.001)
    assert m['diverged_reason'] == '|u| = 3.16e+20 non-finite or > 1e+12'
    assert outcome_notes(m)[0] == 'DIVERGED at t = 0.001 s: |u| = 3.16e+20 non-finite or > 1e+12'
    path = write_result_bag(diverged, tmp_path / 'bag')  # type: ignore[arg-type]
    bag = read_bag(path)
    assert DIVERGENCE_KEY in bag.custom_data
    mb = metrics_from_bag(bag)
    assert (mb['diverged'], mb['diverged_at'], mb['diverged_reason']) == (True, m['diverged_at'], m['diverged_reason'])


def test_divergence_found_in_the_data_without_a_record() -> None:
    """A bag of the node graph has no divergence record: the first absurd sample is found."""
    cfg = load_scenario('paper').to_dict()
    K = 10
    t = np.arange(K) * 1e-3
    u = np.zeros(K)
    u[6] = 3e13
    x = np.zeros((K, 2))
    x[8, 1] = math.nan
    run = RunSeries(cfg, t, np.zeros(K), np.zeros(K), u, np.zeros(K), np.ones(K), np.ones((K, 4)), x=x)
    at, reason = divergence(run)
    assert at == t[6] and '|u| = 3e+13' in reason
    run.u[6] = 0.0
    assert divergence(run)[0] == t[8]
    run.x[8, 1] = 0.0
    assert divergence(run) == (None, None)


def test_eps_eff_recorded_after_envelope(paper: object, tmp_path: Path) -> None:
    assert diagnostics_fields(2)[-3:] == ('envelope', 'eps_eff', 'stale')
    res = paper
    assert np.all(res.eps_eff >= load_scenario('paper').controller.epsilon)  # type: ignore[attr-defined]
    rows = result_rows(res)[TOPIC_DIAGNOSTICS]  # type: ignore[arg-type]
    assert np.array_equal(rows[:, diagnostics_fields(2).index('eps_eff')], res.eps_eff)  # type: ignore[attr-defined]
    bag = read_bag(write_result_bag(res, tmp_path / 'bag'))  # type: ignore[arg-type]
    assert np.array_equal(series_from_bag(bag).eps_eff, res.eps_eff)  # type: ignore[arg-type, attr-defined]


def _old_layout_bag(res: object, path: Path) -> Path:
    """The bag as it was written before the diagnostics had eps_eff."""
    fields = dict(contract(2, 2))
    full = fields[TOPIC_DIAGNOSTICS]
    fields[TOPIC_DIAGNOSTICS] = tuple(f for f in full if f != 'eps_eff')
    keep = [i for i, f in enumerate(full) if f != 'eps_eff']
    rows = result_rows(res)  # type: ignore[arg-type]
    rows[TOPIC_DIAGNOSTICS] = rows[TOPIC_DIAGNOSTICS][:, keep]
    sc = res.scenario  # type: ignore[attr-defined]
    with BagWriter(path, fields, custom_data=make_custom_data(sc.to_dict(), source='simulate')) as w:
        for k, t in enumerate(res.t):  # type: ignore[attr-defined]
            for topic in fields:
                w.write(topic, int(round(t * 1e9)), rows[topic][k])
    return path


def test_old_layout_bag_still_analysed(paper: object, tmp_path: Path) -> None:
    old = read_bag(_old_layout_bag(paper, tmp_path / 'old'))
    assert 'eps_eff' not in old[TOPIC_DIAGNOSTICS].fields
    series = series_from_bag(old)
    assert series.eps_eff is None
    m_old = compute_metrics(series)
    m_new = metrics_from_result(paper)  # type: ignore[arg-type]
    for key in m_new:
        if key not in ('wall_time', 'real_time_factor'):
            assert m_old[key] == m_new[key], key


def test_figures_carry_the_notes_and_fill_empty_zooms(diverged: object, tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    seen: dict[str, tuple[str, list[str]]] = {}
    original = figures._save

    def spy(plt, fig, path, out, note=''):  # type: ignore[no-untyped-def]
        original(plt, fig, path, out, note)          # sets the note; the closed figure keeps its texts
        sup = fig._suptitle.get_text() if fig._suptitle is not None else ''
        seen[path.name] = (sup, [txt.get_text() for ax in fig.axes for txt in ax.texts])

    monkeypatch.setattr(figures, '_save', spy)
    files = figures.write_figures(diverged, tmp_path)  # type: ignore[arg-type]
    assert {f.name for f in files} == set(figures.FIGURE_NAMES)
    for name, (sup, _) in seen.items():
        assert sup.startswith('DIVERGED at t = 0.001 s'), name
    for name in ('fig3_error.png', 'fig4_control.png', 'backlash_loop.png'):
        assert any(txt.startswith('no samples with t ≥ 2 s') for txt in seen[name][1]), name


def test_theta_panels_on_their_own_scale(literal: object, paper: object, tmp_path: Path,
                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """Each panel spans its estimate, not the whole of Omega; time at a bound is written in the panel."""
    limits: dict[str, list[tuple[float, float]]] = {}
    texts: dict[str, list[str]] = {}
    original = figures._save

    def spy(plt, fig, path, out, note=''):  # type: ignore[no-untyped-def]
        if path.name == 'theta.png':
            limits[str(path.parent.name)] = [ax.get_ylim() for ax in fig.axes]
            texts[str(path.parent.name)] = [txt.get_text() for ax in fig.axes for txt in ax.texts]
        original(plt, fig, path, out, note)

    monkeypatch.setattr(figures, '_save', spy)
    figures.write_figures(paper, tmp_path / 'paper')  # type: ignore[arg-type]
    figures.write_figures(literal, tmp_path / 'literal')  # type: ignore[arg-type]
    box = load_scenario('paper').bounds.theta_bounds()
    th = paper.theta  # type: ignore[attr-defined]
    for i, (lo, hi) in enumerate(limits['paper']):
        assert lo <= th[:, i].min() and th[:, i].max() <= hi
        if i:      # theta_hat_2..4 move over a few % of their box (theta_hat_1 spans most of it at t ~ 0)
            assert hi - lo < 0.1 * (box[i].hi - box[i].lo), i
    assert sum(f'Ω = [{iv.lo:.4g}, {iv.hi:.4g}]' in texts['paper'] for iv in box) == 4
    assert not any('at a bound' in x for x in texts['paper'])
    assert any(x.startswith('at a bound ') for x in texts['literal'])
