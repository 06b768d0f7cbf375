"""Monte Carlo over the uncertainty box: many plants, one controller, the batch simulator.

:func:`run_montecarlo` draws N plants uniformly from the boxes of Assumptions 1 and 4
(:func:`~arc_servo.sim.simulate.draw_parameters` with ``np.random.default_rng(seed)``), runs
them through :func:`~arc_servo.sim.simulate.simulate_batch` — the controller, backlash and RK4
code of a single run and of the nodes, on arrays — and reduces the (K, N) signals to one
row of metrics per plant (:func:`plant_metrics`):

- ``e_max_abs``, ``e_rms``: max |e| and RMS e of e = x1 − y_d in the window
  t ≥ ``run.transient`` (the definitions of :func:`arc_servo.analysis.metrics.compute_metrics`);
- ``u_max_abs``: max |u| over the whole run; ``du_rms_window``: chatter, the RMS of
  u_k − u_{k−1} inside the window;
- ``envelope_violation_frac`` (all samples) and ``envelope_violation_frac_window``: the
  fraction of samples with |s| above the controller's Theorem-1 envelope (19) as it reports
  it (``SimResult.envelope``: ε_eff, both ends of the mb box); a NaN |s| or envelope counts
  as a violation, as in :mod:`arc_servo.analysis.metrics`. ``envelope_ratio_max``: the largest
  |s|/envelope from the second sample on (the envelope starts at |s(0)|, ratio 1 by
  construction); ≤ 1: never violated, and how close it came. NaN when the controller
  promises no envelope (``robust: none``);
- ``diverged`` / ``diverged_at``: whether ``res.extra['diverged_at']`` is finite.

For a diverged plant the reductions run over the samples that were computed (the batch
fills the rest with NaN), so its values show the blow-up; the quantiles of the summary are
taken over the plants that did not diverge, and the diverged ones are counted apart.

The worst cases — the ``worst`` non-diverged plants with the largest max |e|, and up to
``worst`` diverged plants (earliest divergence first) — become scenario dictionaries:
the scenario with that plant's a, b and backlash and ``run.duration`` of the Monte Carlo,
named ``<name>_mc<seed>_<index>``. Each is validated with
:func:`~arc_servo.scenario.load_scenario`; ``arc-servo simulate --scenario FILE`` (and
``arc-servo run --scenario FILE``) re-runs it, and the single run reproduces the batch
column (same code, same floating-point operations up to NumPy's vs math's last bit);
:func:`verify_worst` checks that.

This module computes; :mod:`arc_servo.analysis.montecarlo_report` writes the results
(``arc-servo montecarlo``: summary table, per-plant CSV, worst-case scenario files,
histograms).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from ..errors import ModelError
from ..scenario import Scenario, load_scenario
from ..sim.simulate import BatchParams, SimResult, draw_parameters, simulate, simulate_batch
from .metrics import metrics_from_result

__all__ = [
    'DEFAULT_N', 'DEFAULT_WORST', 'METRIC_NAMES', 'QUANTILES', 'VERIFY_TOL', 'MonteCarloResult', 'PlantMetrics',
    'WorstCase', 'case_config', 'plant_metrics', 'run_montecarlo', 'select_worst', 'verify_worst',
]

QUANTILES: tuple[tuple[str, float], ...] = (('min', 0.0), ('p5', 0.05), ('median', 0.5),
                                            ('p95', 0.95), ('max', 1.0))
"""Names and levels of the quantiles in the summary."""

METRIC_NAMES: tuple[str, ...] = ('e_max_abs', 'e_rms', 'u_max_abs', 'du_rms_window',
                                 'envelope_violation_frac', 'envelope_violation_frac_window',
                                 'envelope_ratio_max')
"""Per-plant metrics, in the column order of ``per_plant.csv``."""

DEFAULT_N = 1000
"""Default number of plants."""

DEFAULT_WORST = 5
"""Default number of worst cases written out."""


@dataclass(frozen=True)
class PlantMetrics:
    """Metrics of N plants, one array entry each (module docstring).

    Attributes:
        e_max_abs: Max |e| in the window (N,).
        e_rms: RMS e in the window (N,).
        u_max_abs: Max |u|, all samples (N,).
        du_rms_window: RMS of Δu in the window (N,).
        envelope_violation_frac: Fraction of samples with |s| > envelope (N,).
        envelope_violation_frac_window: The same inside the window (N,).
        envelope_ratio_max: Max |s|/envelope from the second sample on (N,).
        diverged: Whether the plant diverged (N,) bool.
        diverged_at: Time of its first diverged sample, NaN if none (N,).
        has_envelope: Whether the controller reported an envelope at all.
    """

    e_max_abs: np.ndarray
    e_rms: np.ndarray
    u_max_abs: np.ndarray
    du_rms_window: np.ndarray
    envelope_violation_frac: np.ndarray
    envelope_violation_frac_window: np.ndarray
    envelope_ratio_max: np.ndarray
    diverged: np.ndarray
    diverged_at: np.ndarray
    has_envelope: bool = True

    @property
    def size(self) -> int:
        """N."""
        return int(self.diverged.shape[0])

    def column(self, name: str) -> np.ndarray:
        """The (N,) array of metric ``name`` (one of :data:`METRIC_NAMES`)."""
        if name not in METRIC_NAMES:
            raise ModelError(f'unknown Monte Carlo metric {name!r} (known: {", ".join(METRIC_NAMES)})')
        return getattr(self, name)


@dataclass(frozen=True)
class WorstCase:
    """One worst-case plant, as a re-runnable scenario.

    Attributes:
        index: Column of the plant in the batch.
        name: Scenario name ``<name>_mc<seed>_<index>``.
        config: The scenario dictionary (load_scenario accepts it; write it as YAML).
        scenario: ``load_scenario(config)``.
        e_max_abs: The plant's batch max |e| in the window.
        diverged: Whether the plant diverged in the batch.
        clipped: Whether a parameter had to be moved back into its box (by rounding only).
    """

    index: int
    name: str
    config: dict[str, Any]
    scenario: Scenario
    e_max_abs: float
    diverged: bool
    clipped: bool = False


@dataclass
class MonteCarloResult:
    """Result of :func:`run_montecarlo`.

    Attributes:
        scenario: The scenario whose box was sampled (controller, reference, x0 from it).
        n: Number of plants.
        seed: Seed of ``np.random.default_rng``.
        duration: Simulated seconds per plant.
        steps: Control periods per plant.
        params: The drawn parameters.
        metrics: Per-plant metrics.
        worst: The worst cases.
        wall_time: Seconds the batch simulation took (the loop only).
        extra: ``diverged_reason`` of the batch.
    """

    scenario: Scenario
    n: int
    seed: int
    duration: float
    steps: int
    params: BatchParams
    metrics: PlantMetrics
    worst: list[WorstCase]
    wall_time: float
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def plant_steps_per_s(self) -> float:
        """N × steps / wall time of the batch loop."""
        return self.n * self.steps / self.wall_time if self.wall_time > 0 else math.nan

    def summary(self) -> dict[str, Any]:
        """JSON-serialisable summary: settings, quantiles, counts, timing, worst cases.

        Returns:
            ``quantiles[metric][min|p5|median|p95|max]`` over the plants that did not
            diverge (``None`` if every plant diverged, or for the envelope metrics when the
            controller reports no envelope), the counts ``envelope_violated`` (plants with
            at least one sample above the envelope), ``envelope_violated_window``,
            ``diverged``, and the worst cases.
        """
        mt = self.metrics
        ok = ~mt.diverged
        quant: dict[str, dict[str, float | None]] = {}
        for name in METRIC_NAMES:
            vals = mt.column(name)[ok]
            finite = bool(vals.size) and bool(np.all(np.isfinite(vals)))
            quant[name] = {q: (_json_num(np.quantile(vals, lv)) if finite else None) for q, lv in QUANTILES}
        viol = (mt.envelope_violation_frac > 0) if mt.has_envelope else None
        viol_w = (mt.envelope_violation_frac_window > 0) if mt.has_envelope else None
        sc = self.scenario
        return {
            'scenario': sc.name,
            'n': self.n,
            'seed': self.seed,
            'draw': f'draw_parameters(scenario, {self.n}, np.random.default_rng({self.seed}))',
            'duration': self.duration,
            'steps': self.steps,
            'period': sc.period,
            'substeps': sc.substeps,
            'robust': sc.controller.robust,
            'window': f't >= run.transient = {sc.run.transient:g} s',
            'quantiles_over': f'{int(ok.sum())} plants that did not diverge (of {self.n})',
            'quantiles': quant,
            'envelope_violated': None if viol is None else int(viol.sum()),
            'envelope_violated_window': None if viol_w is None else int(viol_w.sum()),
            'envelope_violated_indices': None if viol is None else [int(i) for i in np.flatnonzero(viol)],
            'diverged': int(mt.diverged.sum()),
            'diverged_indices': [int(i) for i in np.flatnonzero(mt.diverged)],
            'diverged_reason': self.extra.get('diverged_reason'),
            'wall_time': self.wall_time,
            'plant_steps_per_s': _json_num(self.plant_steps_per_s),
            'worst': [{'index': w.index, 'name': w.name, 'e_max_abs': _json_num(w.e_max_abs),
                       'diverged': w.diverged, 'clipped': w.clipped} for w in self.worst],
        }

    def parameter_columns(self) -> dict[str, np.ndarray]:
        """Drawn parameters by column name: a1…ap, b, m, B_r, B_l, mB_r, mB_l."""
        p = self.params
        cols = {f'a{i + 1}': p.a[i] for i in range(p.a.shape[0])}
        cols.update(b=p.b, m=p.m, B_r=p.B_r, B_l=p.B_l, mB_r=p.m * p.B_r, mB_l=p.m * p.B_l)
        return cols

    def rows(self) -> list[dict[str, Any]]:
        """One dict per plant: index, drawn parameters, metrics, diverged, diverged_at."""
        cols = self.parameter_columns()
        mt = self.metrics
        out = []
        for j in range(self.n):
            row: dict[str, Any] = {'index': j}
            row.update({k: float(v[j]) for k, v in cols.items()})
            row.update({k: float(mt.column(k)[j]) for k in METRIC_NAMES})
            row['diverged'] = int(mt.diverged[j])
            row['diverged_at'] = float(mt.diverged_at[j])
            out.append(row)
        return out


def _json_num(v: Any) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def plant_metrics(res: SimResult, transient: float) -> PlantMetrics:
    """Reduce a batch result to per-plant metrics, vectorised over the (K, N) arrays.

    Args:
        res: Result of :func:`~arc_servo.sim.simulate.simulate_batch` (a single run of
            :func:`~arc_servo.sim.simulate.simulate` is taken as N = 1).
        transient: Start of the metrics window (s).

    Returns:
        The metrics (module docstring).

    Raises:
        ModelError: The window t ≥ transient holds no sample.
    """
    t = res.t
    x1, s, u, env = res.x[:, 0], res.s, res.u, res.envelope
    if x1.ndim == 1:    # single run: one column
        x1, s, u, env = x1[:, None], s[:, None], u[:, None], env[:, None]
        dv = res.extra.get('diverged_at')
        diverged_at = np.array([np.nan if dv is None else float(dv)])
    else:
        diverged_at = np.asarray(res.extra['diverged_at'], dtype=float)
    win = t >= transient
    if not win.any():
        raise ModelError(f'the metrics window t >= run.transient = {transient:g} s is empty: '
                         f'the run ends at t = {t[-1] if t.size else 0:g} s; lengthen the duration '
                         'or lower run.transient')
    diverged = np.isfinite(diverged_at)
    # samples that were computed: up to and including the first diverged one (NaN after it)
    computed = ~(t[:, None] > np.where(diverged, diverged_at, np.inf)[None, :])
    has_env = not bool(np.all(np.isnan(env)))
    with np.errstate(all='ignore'), warnings.catch_warnings():
        warnings.simplefilter('ignore', RuntimeWarning)     # all-NaN windows of diverged plants
        e = x1[win] - res.xd[win, 0][:, None]
        e_max = np.nanmax(np.abs(e), axis=0)
        e_rms = np.sqrt(np.nanmean(e * e, axis=0))
        u_max = np.nanmax(np.abs(u), axis=0)
        du = np.diff(u[win], axis=0)
        du_rms = np.sqrt(np.nanmean(du * du, axis=0)) if du.shape[0] else np.full(e_max.shape, np.nan)
        abs_s = np.abs(s)
        if has_env:
            viol = ~(abs_s <= env) & computed           # NaN |s| or envelope counts as outside
            frac = viol.sum(axis=0) / computed.sum(axis=0)
            cw = computed[win]
            frac_w = viol[win].sum(axis=0) / np.maximum(cw.sum(axis=0), 1)
            ratio = np.where(env > 0, abs_s / env, np.where(abs_s > 0, np.inf, 0.0))
            # from the second sample on: the envelope starts at |s(0)|, a ratio of 1 by construction
            ratio_max = np.nanmax(np.where(computed, ratio, np.nan)[1:], axis=0) if len(t) > 1 \
                else np.full(e_max.shape, np.nan)
        else:
            frac = frac_w = ratio_max = np.full(e_max.shape, np.nan)
    return PlantMetrics(e_max, e_rms, u_max, du_rms, frac.astype(float), frac_w.astype(float),
                        ratio_max, diverged, diverged_at, has_env)


def _into_box(scenario: Scenario, params: BatchParams, j: int) -> tuple[dict[str, Any], bool]:
    """The plant section entries of draw ``j``, inside the boxes; and whether any moved.

    a, b, m are uniform draws inside their intervals and never move. B_r = mB_r/m and
    B_l = mB_l/m are quotients: m·B_r can miss the drawn mB_r by an ulp, so a draw within an
    ulp of a bound of Assumption 4 could test outside it. Such a B_r (B_l) is stepped back
    by ulps until m·B_r (m·B_l) is inside; the change is ~1e-16 relative, and ``clipped``
    reports it.
    """
    bd, bb = scenario.bounds, scenario.bounds.backlash
    moved = False

    def clip(v: float, lo: float, hi: float) -> float:
        nonlocal moved
        c = min(max(v, lo), hi)
        moved |= c != v
        return c

    a = [clip(float(params.a[i, j]), iv.lo, iv.hi) for i, iv in enumerate(bd.a)]
    b = clip(float(params.b[j]), bd.b.lo, bd.b.hi)
    m = clip(float(params.m[j]), bb.m_min, bb.m_max)

    def into(v: float, lo: float, hi: float) -> float:
        nonlocal moved
        for _ in range(64):
            if lo <= m * v <= hi:
                return v
            v = float(np.nextafter(v, (lo + hi) / (2 * m)))
            moved = True
        raise ModelError(f'cannot bring the drawn backlash crossing {v!r} into [{lo}, {hi}]/m')

    B_r = into(float(params.B_r[j]), bb.mBr_min, bb.mBr_max)
    B_l = into(float(params.B_l[j]), bb.mBl_min, bb.mBl_max)
    return {'a': a, 'b': b, 'backlash': {'m': m, 'B_r': B_r, 'B_l': B_l}}, moved


def case_config(scenario: Scenario, params: BatchParams, j: int, name: str, duration: float,
                description: str = '') -> tuple[dict[str, Any], bool]:
    """Scenario dictionary of draw ``j``: ``scenario.to_dict()`` with its plant, name, duration.

    Args:
        scenario: The Monte Carlo scenario.
        params: The draws.
        j: Plant index.
        name: New scenario name.
        duration: ``run.duration`` to record (the Monte Carlo duration).
        description: New description.

    Returns:
        The dictionary and whether a parameter had to be moved into its box.
    """
    cfg = scenario.to_dict()
    plant, moved = _into_box(scenario, params, j)
    cfg['plant'].update(plant)
    cfg['name'] = name
    cfg['description'] = description
    cfg['run']['duration'] = float(duration)
    return cfg, moved


def select_worst(metrics: PlantMetrics, count: int) -> list[int]:
    """Indices of the worst cases: up to ``count`` diverged plants, then ``count`` others.

    Diverged plants come first, earliest divergence first; then the non-diverged plants by
    decreasing max |e| (ties: lower index first).

    Args:
        metrics: Per-plant metrics.
        count: How many of each kind.

    Returns:
        Plant indices.
    """
    idx = np.arange(metrics.size)
    div = idx[metrics.diverged]
    div = div[np.argsort(metrics.diverged_at[div], kind='stable')][:count]
    ok = idx[~metrics.diverged]
    ok = ok[np.argsort(-metrics.e_max_abs[ok], kind='stable')][:count]
    return [int(i) for i in div] + [int(i) for i in ok]


def run_montecarlo(scenario: Scenario, n: int = DEFAULT_N, seed: int = 1, duration: float | None = None,
                   worst: int = DEFAULT_WORST,
                   progress: Callable[[int, int], None] | None = None) -> MonteCarloResult:
    """Run N plants drawn from the uncertainty box of ``scenario`` and summarise them.

    Args:
        scenario: Supplies the boxes (``bounds``), the controller, reference, initial
            conditions and metrics window; its own true plant is not used.
        n: Number of plants.
        seed: Seed of ``np.random.default_rng``; the same seed gives the same draws and,
            the simulation being deterministic, the same metrics bit for bit.
        duration: Seconds per plant (default: the scenario's ``run.duration``).
        worst: Number of worst cases to turn into scenarios (module docstring).
        progress: ``progress(done, steps)`` from the batch loop, every 500 samples.

    Returns:
        The result; its worst cases are validated scenarios.

    Raises:
        ModelError: n < 1, worst < 0, a non-positive duration, an empty metrics window, or
            a scenario the batch simulator cannot run (a sensor section).
        ScenarioError: A worst-case dictionary does not validate (would be a bug: the
            draws lie inside the boxes the scenario checks).
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ModelError(f'the number of plants must be an integer >= 1, got {n!r}')
    if isinstance(worst, bool) or not isinstance(worst, (int, np.integer)) or worst < 0:
        raise ModelError(f'the number of worst cases must be an integer >= 0, got {worst!r}')
    dur = scenario.run.duration if duration is None else float(duration)
    if not (math.isfinite(dur) and dur > 0):
        raise ModelError(f'the duration must be > 0, got {dur}')
    steps = int(round(dur / scenario.period))
    if steps * scenario.period <= scenario.run.transient:
        raise ModelError(f'the metrics window t >= run.transient = {scenario.run.transient:g} s is empty '
                         f'for a {dur:g} s run; lengthen --duration or lower run.transient')
    params = draw_parameters(scenario, int(n), np.random.default_rng(seed))
    res = simulate_batch(scenario, params, duration=dur, progress=progress)
    mt = plant_metrics(res, scenario.run.transient)
    reason = res.extra.get('diverged_reason')
    wall = res.wall_time
    del res                                  # (K, N) arrays: ~3.5 GB for 1,000 × 20 s
    cases = []
    for j in select_worst(mt, int(worst)):
        name = f'{scenario.name}_mc{seed}_{j}'
        what = (f'diverged at t = {mt.diverged_at[j]:g} s' if mt.diverged[j]
                else f'max|e| = {mt.e_max_abs[j]:.4g} in t >= {scenario.run.transient:g} s')
        desc = (f'Monte Carlo worst case: plant {j} of {n} drawn (seed {seed}) from the boxes of '
                f'{scenario.name}; in the batch it {what}.')
        cfg, moved = case_config(scenario, params, j, name, dur, desc)
        cases.append(WorstCase(j, name, cfg, load_scenario(cfg), float(mt.e_max_abs[j]),
                               bool(mt.diverged[j]), moved))
    return MonteCarloResult(scenario, int(n), seed, dur, steps, params, mt, cases, wall,
                            {'diverged_reason': reason})


VERIFY_TOL = 1e-9
"""Largest accepted |max|e| single − max|e| batch| in :func:`verify_worst`."""


def verify_worst(result: MonteCarloResult, tol: float = VERIFY_TOL) -> list[dict[str, Any]]:
    """Re-run each worst case with the single-plant simulator and compare with its batch column.

    Args:
        result: The Monte Carlo result.
        tol: Accepted absolute difference of max |e|.

    Returns:
        Per case: ``name``, ``batch_e_max_abs``, ``single_e_max_abs``, ``abs_diff``,
        ``diverged`` (the single run), ``ok`` (max |e| within ``tol``; for a plant that
        diverged in the batch: the single run diverges too).
    """
    checks = []
    for case in result.worst:
        single = simulate(case.scenario)
        e1 = metrics_from_result(single)['e_max_abs']
        div1 = single.extra.get('diverged_at') is not None
        diff = None if e1 is None or case.diverged else abs(e1 - case.e_max_abs)
        ok = div1 if case.diverged else (diff is not None and diff <= tol)
        checks.append({'name': case.name, 'batch_e_max_abs': _json_num(case.e_max_abs), 'single_e_max_abs': e1,
                       'abs_diff': diff, 'diverged': div1, 'ok': bool(ok)})
    return checks
