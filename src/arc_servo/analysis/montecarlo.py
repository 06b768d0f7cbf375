"""Monte Carlo over the uncertainty box: many plants, one controller, the batch simulator.

:func:`run_montecarlo` draws N plants uniformly from the boxes of Assumptions 1 and 4, plant
i from its own random stream (:func:`~arc_servo.sim.simulate.draw_plants`:
``SeedSequence(entropy=seed, spawn_key=(i,))``), so plant i is the same for any N and any
split of the study. It cuts the plants into shards (:class:`ShardTask`) and runs each
(:func:`run_shard`) through :func:`~arc_servo.sim.simulate.stream_batch` — the controller,
backlash and RK4 code of a single run and of the nodes, on arrays — which hands every
sample to a :class:`MetricsStream` instead of recording it: memory does not grow with the
duration or N. The shards run in this process, on a local process pool or on a Dask
cluster (:mod:`arc_servo.analysis.parallel`); with a store directory each finished shard is
saved at once (:func:`save_shard`), so an interrupted study continues (``resume``) and a
dead worker costs its shard only. The per-plant metrics:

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
- ``diverged`` / ``diverged_at``: the first diverged sample by the scenario's rule
  (:attr:`~arc_servo.scenario.Scenario.divergence`, :mod:`arc_servo.model.divergence`: |e|
  or |x_i| beyond ``run.diverged_*``, the command beyond ``safety.u_limit`` for longer than
  ``run.diverged_saturation_time``, or a non-finite or absurd state or command), fed to a
  :class:`~arc_servo.model.divergence.DivergenceMonitor` sample by sample: the sample
  :func:`~arc_servo.sim.simulate.simulate_batch` finds on the record, and the one
  :func:`~arc_servo.sim.simulate.simulate` finds for the plant's scenario (the rule does not
  depend on the true plant).

For a diverged plant the reductions run over the samples up to and including its first
diverged one, so its values show the blow-up; the quantiles of the summary are taken over
the plants that did not diverge, and the diverged ones are counted apart.

Every reduction is elementwise per plant and sequential in time, so a plant's metrics do
not depend on which other plants share its shard: ``per_plant.csv`` and ``summary.json``
are byte-identical for any number of workers, shard size or cluster (tested).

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
histograms, progress).
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np

from ..errors import ModelError
from ..scenario import Scenario, load_scenario
from ..sim.simulate import BatchParams, SimResult, check_batch, draw_plants, simulate, stream_batch
from .metrics import metrics_from_result
from .parallel import RunStats, check_scheduler, run_tasks

__all__ = [
    'DEFAULT_N', 'DEFAULT_SHARD_SIZE', 'DEFAULT_WORST', 'METRIC_NAMES', 'PLAN_FILE', 'QUANTILES', 'SHARD_DIR',
    'VERIFY_TOL', 'MetricsStream', 'MonteCarloResult', 'PlantMetrics', 'ShardResult', 'ShardTask', 'StudyInterrupted',
    'WorstCase', 'case_config', 'load_shard', 'plant_metrics', 'run_montecarlo', 'run_shard', 'save_shard',
    'select_worst', 'shard_ranges', 'verify_worst',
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

DEFAULT_SHARD_SIZE = 4000
"""Largest default shard (plants per batch); the batch kernel gains little beyond (docs/montecarlo.md)."""

SHARD_DIR = 'shards'
"""Folder of the store with the finished shards and the plan."""

PLAN_FILE = 'plan.json'
"""The settings of a stored study (in :data:`SHARD_DIR`); ``resume`` requires the same."""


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

    @classmethod
    def concat(cls, parts: Sequence[PlantMetrics]) -> PlantMetrics:
        """The metrics of consecutive groups of plants as one (plant order kept).

        Args:
            parts: Metrics of the groups, in plant order (at least one).

        Returns:
            The joined metrics; ``has_envelope`` if any group had one (the envelope of the
            first sample, finite unless ``robust: none``, decides it for every plant alike).
        """
        names = (*METRIC_NAMES, 'diverged', 'diverged_at')
        cols = {k: np.concatenate([getattr(m, k) for m in parts]) for k in names}
        return cls(**cols, has_envelope=any(m.has_envelope for m in parts))


class MetricsStream:
    """The per-plant metrics of the module docstring, reduced one sample at a time.

    Each :meth:`update` folds sample k of every plant into running maxima, sums and counts
    (sequentially in k, as a reduction over the time axis of recorded (K, N) arrays would);
    a plant's samples after its first diverged one are left out. Nothing grows with K.

    Args:
        size: N, the number of plants.
        transient: Start of the metrics window (s).
    """

    def __init__(self, size: int, transient: float) -> None:
        self.size = size
        self.transient = transient
        nan = np.full(size, np.nan)
        self.e_max, self.u_max, self.ratio_max, self.diverged_at = nan, nan.copy(), nan.copy(), nan.copy()
        self.e_sq, self.du_sq = np.zeros(size), np.zeros(size)
        self.e_n, self.du_n = np.zeros(size, np.int64), np.zeros(size, np.int64)
        self.viol, self.viol_w = np.zeros(size, np.int64), np.zeros(size, np.int64)
        self.comp, self.comp_w = np.zeros(size, np.int64), np.zeros(size, np.int64)
        self.alive = np.ones(size, dtype=bool)
        self.n_alive = size
        self.any_envelope = False
        self._u_prev: np.ndarray | None = None

    def update(self, k: int, t: float, x1: Any, yd: float, u: Any, s: Any, envelope: Any, bad: np.ndarray) -> bool:
        """Fold in sample k.

        Args:
            k: Sample index (0, 1, … in order).
            t: Its time.
            x1: Output x1 of every plant (N,).
            yd: Reference y_d(t).
            u: The controller's command (N,).
            s: Sliding variable (N,).
            envelope: The controller's envelope (N,).
            bad: Per plant, whether it has diverged by this sample (this one included;
                :attr:`~arc_servo.model.divergence.DivergenceMonitor.diverged`): its first
                diverged sample is the last one folded in.

        Returns:
            Whether any plant is still running (has not diverged).
        """
        comp = self.alive          # computed: up to and including a plant's first diverged sample
        masked = self.n_alive < self.size
        win = t >= self.transient
        au = np.abs(u)
        np.fmax(self.u_max, np.where(comp, au, np.nan) if masked else au, out=self.u_max)
        if win:
            e = x1 - yd
            e2 = e * e
            ok = e2 == e2              # not NaN (nanmean's count)
            ae = np.abs(e)
            if masked:
                ok &= comp
                ae = np.where(comp, ae, np.nan)
            np.fmax(self.e_max, ae, out=self.e_max)
            self.e_sq += np.where(ok, e2, 0.0)
            self.e_n += ok
            if self._u_prev is not None:
                d = u - self._u_prev
                d2 = d * d
                okd = d2 == d2
                if masked:
                    okd &= comp
                self.du_sq += np.where(okd, d2, 0.0)
                self.du_n += okd
            self._u_prev = u
        abs_s = np.abs(s)
        if not self.any_envelope:
            self.any_envelope = bool(np.any(~np.isnan(envelope) & comp))
        viol = ~(abs_s <= envelope)     # a NaN |s| or envelope counts as outside
        if masked:
            viol &= comp
        self.viol += viol
        self.comp += comp
        if win:
            self.viol_w += viol
            self.comp_w += comp
        if k >= 1:          # the envelope starts at |s(0)|: a ratio of 1 by construction
            ratio = np.where(envelope > 0, abs_s / envelope, np.where(abs_s > 0, np.inf, 0.0))
            np.fmax(self.ratio_max, np.where(comp, ratio, np.nan) if masked else ratio, out=self.ratio_max)
        newly = bad & comp
        if newly.any():
            self.diverged_at[newly] = t
            self.alive = comp & ~bad
            self.n_alive = int(self.alive.sum())
        return self.n_alive > 0

    def result(self) -> PlantMetrics:
        """The metrics of the samples folded in so far (NaN where a plant had no sample to reduce)."""
        with np.errstate(all='ignore'):      # 0/0: a plant without samples in the window
            e_rms = np.sqrt(self.e_sq / self.e_n)
            du_rms = np.sqrt(self.du_sq / self.du_n)
            frac = self.viol / self.comp
            frac_w = self.viol_w / self.comp_w          # NaN, as frac: no sample in the window is not "never violated"
        ratio = self.ratio_max
        if not self.any_envelope:
            frac = frac_w = ratio = np.full(self.size, np.nan)
        return PlantMetrics(self.e_max.copy(), e_rms, self.u_max.copy(), du_rms, frac, frac_w, ratio.copy(),
                            np.isfinite(self.diverged_at), self.diverged_at.copy(), self.any_envelope)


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
        seed: Seed of the study (plant i: ``SeedSequence(entropy=seed, spawn_key=(i,))``).
        duration: Simulated seconds per plant.
        steps: Control periods per plant.
        params: The drawn parameters.
        metrics: Per-plant metrics.
        worst: The worst cases.
        wall_time: Seconds the batch loops of all shards took, summed (busy worker time).
        extra: ``diverged_reason``; ``timing``: how the study ran (:meth:`timing`).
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
        """N × steps / summed wall time of the batch loops: plant-steps per second per busy worker."""
        return self.n * self.steps / self.wall_time if self.wall_time > 0 else math.nan

    def summary(self) -> dict[str, Any]:
        """JSON-serialisable summary: settings, quantiles, counts, worst cases (no timing).

        Nothing in it depends on how the study was split or where it ran (timing is in
        :meth:`timing`), so the same settings give the same summary byte for byte.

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
            'draw': f'plant i: draw_parameters(scenario, 1, np.random.default_rng('
                    f'np.random.SeedSequence(entropy={self.seed}, spawn_key=(i,))))',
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
            'worst': [{'index': w.index, 'name': w.name, 'e_max_abs': _json_num(w.e_max_abs),
                       'diverged': w.diverged, 'clipped': w.clipped} for w in self.worst],
        }

    def timing(self) -> dict[str, Any]:
        """How the study ran: workers, shards, wall times, rates (varies from run to run).

        Returns:
            ``elapsed`` (s, this call of :func:`run_montecarlo`), ``batch_wall_time`` (the
            batch loops of all shards, summed), ``plant_steps_per_s`` (plant-steps of the
            shards run in this call / elapsed), ``plant_steps_per_s_per_worker``
            (:attr:`plant_steps_per_s`), the backend, workers, shard size and counts
            (``shards_resumed``: taken from the store), ``restarts`` after dead workers.
        """
        out = dict(self.extra.get('timing', {}))
        out['batch_wall_time'] = self.wall_time
        out['plant_steps_per_s_per_worker'] = _json_num(self.plant_steps_per_s)
        return out

    def parameter_columns(self) -> dict[str, np.ndarray]:
        """Drawn parameters by column name: a1…ap, b, m, B_r, B_l, mB_r, mB_l."""
        p = self.params
        cols = {f'a{i + 1}': p.a[i] for i in range(p.a.shape[0])}
        cols.update(b=p.b, m=p.m, B_r=p.B_r, B_l=p.B_l, mB_r=p.m * p.B_r, mB_l=p.m * p.B_l)
        return cols

    def iter_rows(self) -> Iterator[dict[str, Any]]:
        """One dict per plant, in index order: index, drawn parameters, metrics, diverged, diverged_at."""
        cols = self.parameter_columns()
        mt = self.metrics
        for j in range(self.n):
            row: dict[str, Any] = {'index': j}
            row.update({k: float(v[j]) for k, v in cols.items()})
            row.update({k: float(mt.column(k)[j]) for k in METRIC_NAMES})
            row['diverged'] = int(mt.diverged[j])
            row['diverged_at'] = float(mt.diverged_at[j])
            yield row

    def rows(self) -> list[dict[str, Any]]:
        """:meth:`iter_rows` as a list."""
        return list(self.iter_rows())


def _json_num(v: Any) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def plant_metrics(res: SimResult, transient: float) -> PlantMetrics:
    """Reduce a recorded run to per-plant metrics with :class:`MetricsStream`, sample by sample.

    The divergence of each plant is the result's own (``res.extra['diverged_at']``).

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
    if not np.any(t >= transient):
        raise ModelError(f'the metrics window t >= run.transient = {transient:g} s is empty: '
                         f'the run ends at t = {t[-1] if t.size else 0:g} s; lengthen the duration '
                         'or lower run.transient')
    acc = MetricsStream(x1.shape[1], transient)
    with np.errstate(all='ignore'):
        for k in range(len(t)):
            tk = float(t[k])
            if not acc.update(k, tk, x1[k], float(res.xd[k, 0]), u[k], s[k], env[k], diverged_at == tk):
                break
    return replace(acc.result(), diverged=np.isfinite(diverged_at), diverged_at=diverged_at)


@dataclass(frozen=True)
class ShardTask:
    """Plants ``start … stop − 1`` of a study, as a picklable task for :func:`run_shard`.

    Attributes:
        config: ``scenario.to_dict()`` (every worker loads the same scenario from it).
        seed: Seed of the study.
        start: First plant index.
        stop: One past the last.
        duration: Seconds per plant.
    """

    config: dict[str, Any]
    seed: int
    start: int
    stop: int
    duration: float


@dataclass
class ShardResult:
    """The drawn parameters and metrics of one shard.

    Attributes:
        start: First plant index.
        stop: One past the last.
        params: The drawn parameters.
        metrics: Their metrics.
        wall_time: Seconds of the batch loop.
        pid: Process that ran it.
    """

    start: int
    stop: int
    params: BatchParams
    metrics: PlantMetrics
    wall_time: float
    pid: int = 0


_SCENARIOS: dict[str, Scenario] = {}


def _scenario_of(config: dict[str, Any]) -> Scenario:
    """``load_scenario(config)``, once per process and configuration (a worker runs many shards)."""
    key = json.dumps(config, sort_keys=True)
    if key not in _SCENARIOS:
        _SCENARIOS.clear()
        _SCENARIOS[key] = load_scenario(config)
    return _SCENARIOS[key]


def run_shard(task: ShardTask) -> ShardResult:
    """Draw and simulate the plants of one shard, reducing each sample as it comes.

    Args:
        task: The shard.

    Returns:
        Parameters and metrics of its plants.

    Raises:
        ModelError: A scenario or duration the batch simulator cannot run (:func:`~arc_servo.sim.simulate.check_batch`).
        ScenarioError: The configuration does not load.
    """
    sc = _scenario_of(task.config)
    params = draw_plants(sc, task.seed, task.start, task.stop)
    acc = MetricsStream(params.size, sc.run.transient)
    monitor = sc.divergence.monitor((params.size,))     # the rule simulate_batch applies to its record

    def observe(k: int, t: float, x: Sequence[Any], xd: Sequence[float], out: Any, plant: Any) -> bool:
        u = out.u
        bad = monitor.update(np.array((t,)), (x[0] - xd[0])[None], np.stack(x)[None], u[None])
        return acc.update(k, t, x[0], xd[0], u, out.s, out.envelope, bad)

    _, wall = stream_batch(sc, params, observe, task.duration)
    return ShardResult(task.start, task.stop, params, acc.result(), wall, os.getpid())


def shard_ranges(n: int, shard_size: int) -> list[tuple[int, int]]:
    """The shards of N plants: [0, S), [S, 2S), …, the last one shorter.

    Args:
        n: Number of plants.
        shard_size: S.

    Returns:
        (start, stop) pairs.
    """
    return [(a, min(a + shard_size, n)) for a in range(0, n, shard_size)]


def _shard_path(store: Path, start: int, stop: int) -> Path:
    return store / SHARD_DIR / f'{start:09d}-{stop:09d}.npz'


_SHARD_FIELDS = (*METRIC_NAMES, 'diverged', 'diverged_at')


def save_shard(result: ShardResult, store: Path | str) -> Path:
    """Write a finished shard into ``store/shards`` (atomically: a file there is complete).

    Args:
        result: The shard.
        store: The study's directory.

    Returns:
        The file.
    """
    path = _shard_path(Path(store), result.start, result.stop)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f'.{path.name}.{os.getpid()}.tmp')
    p, mt = result.params, result.metrics
    with tmp.open('wb') as fh:
        np.savez(fh, start=result.start, stop=result.stop, a=p.a, b=p.b, m=p.m, B_r=p.B_r, B_l=p.B_l,
                 has_envelope=mt.has_envelope, wall_time=result.wall_time,
                 **{k: getattr(mt, k) for k in _SHARD_FIELDS})
    os.replace(tmp, path)
    return path


def load_shard(path: Path | str) -> ShardResult:
    """Read a shard written by :func:`save_shard`.

    Args:
        path: The file.

    Returns:
        The shard (floats exactly as computed).

    Raises:
        ModelError: The file is not a readable shard.
    """
    try:
        with np.load(path, allow_pickle=False) as z:
            params = BatchParams(z['a'], z['b'], z['m'], z['B_r'], z['B_l'])
            mt = PlantMetrics(**{k: z[k] for k in _SHARD_FIELDS}, has_envelope=bool(z['has_envelope']))
            return ShardResult(int(z['start']), int(z['stop']), params, mt, float(z['wall_time']))
    except (OSError, KeyError, ValueError) as exc:
        raise ModelError(f'cannot read the shard {path}: {exc}; delete it to have it re-run') from None


class StudyInterrupted(KeyboardInterrupt):
    """Ctrl-C stopped :func:`run_montecarlo`; the shards finished before are in the store.

    Attributes:
        done: Shards finished (stored, if there is a store).
        total: Shards of the study.
        store: The directory (None: nothing was kept).
    """

    def __init__(self, done: int, total: int, store: Path | None) -> None:
        super().__init__(f'{done} of {total} shards done')
        self.done, self.total, self.store = done, total, store


def _plan(scenario: Scenario, seed: int, duration: float, shard_size: int) -> dict[str, Any]:
    return {'seed': int(seed), 'duration': float(duration), 'shard_size': int(shard_size),
            'scenario': scenario.to_dict()}


def _open_store(store: Path, plan: dict[str, Any], resume: bool, shard_size_given: bool) -> dict[str, Any]:
    """Write (or, resuming, check and adopt) the plan of a stored study."""
    path = store / SHARD_DIR / PLAN_FILE
    if resume and path.is_file():
        try:
            old = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise ModelError(f'cannot read {path}: {exc}') from None
        if not shard_size_given:
            plan = {**plan, 'shard_size': old.get('shard_size')}
        for key in ('seed', 'duration', 'shard_size', 'scenario'):
            if json.dumps(old.get(key), sort_keys=True) != json.dumps(plan[key], sort_keys=True):
                raise ModelError(f'cannot resume: {key} differs from the stored study in {store} '
                                 f'({old.get(key) if key != "scenario" else "the scenario"!s}); '
                                 'use the same settings, or another directory')
        return plan
    if resume:
        raise ModelError(f'nothing to resume in {store}: no {SHARD_DIR}/{PLAN_FILE}')
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(plan, indent=2) + '\n')
    return plan


def run_montecarlo(scenario: Scenario, n: int = DEFAULT_N, seed: int = 1, duration: float | None = None,
                   worst: int = DEFAULT_WORST, *, workers: int = 1, scheduler: str | None = None,
                   shard_size: int | None = None, store: Path | str | None = None, resume: bool = False,
                   progress: Callable[[int, int], None] | None = None) -> MonteCarloResult:
    """Run N plants drawn from the uncertainty box of ``scenario`` and summarise them.

    Args:
        scenario: Supplies the boxes (``bounds``), the controller, reference, initial
            conditions and metrics window; its own true plant is not used.
        n: Number of plants.
        seed: Seed of the study (>= 0); plant i is drawn from its own stream of it, so the
            same seed gives the same plants, and the metrics bit for bit, whatever N and
            however the work is split.
        duration: Seconds per plant (default: the scenario's ``run.duration``).
        worst: Number of worst cases to turn into scenarios (module docstring).
        workers: Local worker processes (1: this process), or the size of a ``'local'``
            Dask cluster (:func:`~arc_servo.analysis.parallel.run_tasks`).
        scheduler: None, ``'local'`` or a Dask scheduler address.
        shard_size: Plants per shard (default: N / workers, at most :data:`DEFAULT_SHARD_SIZE`;
            resuming: the stored study's).
        store: Directory to keep the plan and the finished shards in (``store/shards``).
        resume: Reuse the shards already in ``store`` (same scenario, seed, duration and
            shard size; a different N reuses the shards it shares).
        progress: ``progress(plants_done, n)``, at the start and as each shard finishes.

    Returns:
        The result; its worst cases are validated scenarios.

    Raises:
        ModelError: n < 1, worst < 0, a negative seed, a non-positive duration or shard
            size, a duration of more than :data:`~arc_servo.limits.MAX_STEPS` RK4 steps per
            plant, an empty metrics window, a scenario the batch simulator cannot run (a
            sensor section), settings that differ from the stored study on ``resume``.
        StudyInterrupted: Ctrl-C (finished shards are in ``store``).
        ScenarioError: A worst-case dictionary does not validate (would be a bug: the
            draws lie inside the boxes the scenario checks).
    """
    def count(v: Any, what: str, least: int) -> int:
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < least:
            raise ModelError(f'{what} must be an integer >= {least}, got {v!r}')
        return int(v)

    n = count(n, 'the number of plants', 1)
    worst = count(worst, 'the number of worst cases', 0)
    seed = count(seed, 'the seed', 0)
    workers = count(workers, 'the number of workers', 1)
    dur = scenario.run.duration if duration is None else float(duration)
    if not (math.isfinite(dur) and dur > 0):
        raise ModelError(f'the duration must be > 0, got {dur}')
    steps = int(round(dur / scenario.period))
    if steps * scenario.period <= scenario.run.transient:
        raise ModelError(f'the metrics window t >= run.transient = {scenario.run.transient:g} s is empty '
                         f'for a {dur:g} s run; lengthen --duration or lower run.transient')
    check_batch(scenario, dur)
    check_scheduler(scheduler)
    given = shard_size is not None
    size = count(shard_size, 'the shard size', 1) if given else min(DEFAULT_SHARD_SIZE, -(-n // workers))
    plan = _plan(scenario, seed, dur, size)
    root = None if store is None else Path(store)
    if root is not None:
        plan = _open_store(root, plan, resume, given)
        size = int(plan['shard_size'])
    ranges = shard_ranges(n, size)
    shards: dict[int, ShardResult] = {}
    for start, stop in ranges:
        path = None if root is None or not resume else _shard_path(root, start, stop)
        if path is not None and path.is_file():
            shards[start] = load_shard(path)
    resumed = len(shards)
    todo = [(a, b) for a, b in ranges if a not in shards]
    cfg = plan['scenario']
    tasks = [ShardTask(cfg, seed, a, b, dur) for a, b in todo]
    done_plants = sum(r.stop - r.start for r in shards.values())
    if progress is not None:
        progress(done_plants, n)

    def on_done(i: int, res: ShardResult) -> None:
        nonlocal done_plants
        if root is not None:
            save_shard(res, root)
        shards[res.start] = res
        done_plants += res.stop - res.start
        if progress is not None:
            progress(done_plants, n)

    t0 = time.perf_counter()
    try:
        stats = run_tasks(run_shard, tasks, on_done, workers=workers, scheduler=scheduler)
    except KeyboardInterrupt:
        raise StudyInterrupted(len(shards), len(ranges), root) from None
    elapsed = time.perf_counter() - t0
    parts = [shards[a] for a, _ in ranges]
    params = BatchParams.concat([r.params for r in parts])
    mt = PlantMetrics.concat([r.metrics for r in parts])
    n_div = int(mt.diverged.sum())
    reason = f'{n_div} of {n} plants: {scenario.divergence.describe()}' if n_div else None
    cases = []
    for j in select_worst(mt, worst):
        name = f'{scenario.name}_mc{seed}_{j}'
        what = (f'diverged at t = {mt.diverged_at[j]:g} s' if mt.diverged[j]
                else f'max|e| = {mt.e_max_abs[j]:.4g} in t >= {scenario.run.transient:g} s')
        desc = (f'Monte Carlo worst case: plant {j} of {n} drawn (seed {seed}) from the boxes of '
                f'{scenario.name}; in the batch it {what}.')
        c, moved = case_config(scenario, params, j, name, dur, desc)
        cases.append(WorstCase(j, name, c, load_scenario(c), float(mt.e_max_abs[j]), bool(mt.diverged[j]), moved))
    run_now = sum(b - a for a, b in todo)
    timing = {'elapsed': elapsed, 'plant_steps_per_s': _json_num(run_now * steps / elapsed) if elapsed > 0 else None,
              **_stats_dict(stats), 'shard_size': size, 'shards': len(ranges), 'shards_resumed': resumed}
    return MonteCarloResult(scenario, n, seed, dur, steps, params, mt, cases, sum(r.wall_time for r in parts),
                            {'diverged_reason': reason, 'timing': timing})


def _stats_dict(stats: RunStats) -> dict[str, Any]:
    return {'backend': stats.backend, 'workers': stats.workers, 'scheduler': stats.address,
            'restarts': stats.restarts, 'rerun': stats.rerun}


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
