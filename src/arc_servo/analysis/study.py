"""The baseline study behind ``arc-servo compare``: ARC against three baselines.

Cases: every controller of :data:`CONTROLLERS` (the ARC law and the baselines of
:mod:`arc_servo.control.baselines`) × every noise setting of :data:`NOISE_SETTINGS` × every
engine of :data:`ENGINES`:

* ``offline``: :func:`arc_servo.sim.simulate.simulate`, the run written as a bag with
  :func:`arc_servo.sim.result_bag.write_result_bag`;
* ``lockstep``: the ROS 2 node graph in lockstep mode, through a :class:`LockstepRunner`
  the caller hands to :func:`run_study`. This library does not import ROS: the CLI, which
  starts node graphs, provides the runner (:func:`arc_servo.cli.graph.lockstep_runner`).

Each case's metrics come from the :class:`~arc_servo.analysis.metrics.RunSeries` of its
run, with the definitions of :func:`arc_servo.analysis.metrics.compute_metrics` (window
t ≥ ``run.transient``) plus the RMS of u in the window (control effort). The offline and
lockstep runs of one controller and noise setting must agree: :func:`agreement` reports
the largest sample difference of u and y between them (the node graph runs the same
library calls in the same order, so it is 0 when all is well).

The noise setting ``on`` (:func:`noise_sensor`) is the sensor the project documents in
README.md and uses in its graph tests: a 4096-count encoder on x1 (q₁ = 2π/4096 rad),
white noise σ₁ = 10⁻⁴ rad on x1 and σ₂ = 10⁻² rad/s on x2, seed 3; docs/comparison.md
gives the reasons.

This module runs the cases; :mod:`arc_servo.analysis.study_report` writes the tables,
figures, ``summary.json`` and the generated part of docs/comparison.md. (The side-by-side
comparison of bags, ``arc-servo analyze``, is :mod:`arc_servo.analysis.sidebyside`.)
"""

from __future__ import annotations

import math
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Protocol, Sequence

import numpy as np

from ..bag import read_bag
from ..errors import ArcServoError
from ..scenario import Scenario, load_scenario
from ..sim.result_bag import write_result_bag
from ..sim.simulate import simulate
from .metrics import RunSeries, compute_metrics, divergence, series_from_bag, series_from_result
from .sidebyside import TABLE_COLUMNS

__all__ = [
    'AGREEMENT_TOL', 'COLUMNS', 'CONTROLLERS', 'ENCODER_COUNTS', 'ENGINES', 'NOISE_SEED', 'NOISE_SETTINGS', 'NOISE_STD',
    'Case', 'CaseResult', 'LockstepRunError', 'LockstepRunner', 'LockstepUsageError', 'StudyError', 'StudyResult',
    'agreement', 'agreement_ok', 'bag_path', 'case_metrics', 'case_scenario', 'cases', 'noise_sensor',
    'run_lockstep_case', 'run_offline_case', 'run_study',
]

CONTROLLERS: dict[str, dict[str, Any]] = {
    'arc': {'controller': {'type': 'arc'}},
    'arc_no_robust': {'controller': {'type': 'arc', 'robust': 'none'}},
    'pid': {'controller': {'type': 'pid'}},
    'inverse': {'controller': {'type': 'inverse'}},
}
"""Controller name → scenario overrides (the baselines' own sections keep their defaults)."""

ENCODER_COUNTS = 4096
"""Counts per revolution of the encoder on x1 in the noisy setting."""

NOISE_STD = (1e-4, 1e-2)
"""σ of the white noise on x1 (rad) and x2 (rad/s) in the noisy setting."""

NOISE_SEED = 3
"""Seed of the sensor noise in the noisy setting."""

NOISE_SETTINGS = ('off', 'on')
"""Noise settings: exact measurement, or :func:`noise_sensor`."""

ENGINES = ('offline', 'lockstep')
"""Engines: the offline simulator, the node graph in lockstep mode (a :class:`LockstepRunner`)."""

_SHARED = {key: (key, title, fmt) for key, title, fmt in TABLE_COLUMNS}
COLUMNS: tuple[tuple[str, str, str], ...] = (
    _SHARED['e_max_abs'], _SHARED['e_rms'], _SHARED['u_max_abs_window'], ('u_rms_window', 'RMS u', '.4g'),
    _SHARED['du_rms_window'], ('u_max_abs', 'peak \\|u\\| (all t)', '.4g'),
)
"""(metrics key, column title, format) of the results table; titles shared with :mod:`arc_servo.analysis.sidebyside`."""

AGREEMENT_TOL = 1e-9
"""Largest offline/lockstep sample difference of u and y that :func:`agreement_ok` accepts."""


class StudyError(ArcServoError):
    """The study cannot run: no ROS for the lockstep half, bags in the way, bad options."""


class LockstepUsageError(StudyError):
    """A :class:`LockstepRunner` refused the case before starting anything: the study is misconfigured."""


class LockstepRunError(StudyError):
    """A :class:`LockstepRunner` started the run, but it did not finish: a result of the case.

    A node died, or the graph stopped on an unusable command (an unstable law); the bag
    may be incomplete. :func:`run_lockstep_case` records it as a diverged case.
    """


class LockstepRunner(Protocol):
    """The ``lockstep`` engine: runs one scenario on the node graph in lockstep mode into a bag.

    :func:`arc_servo.cli.graph.lockstep_runner` returns the one of the ROS 2 workspace
    (``arc_servo_ros.launcher``); tests may pass their own.
    """

    def __call__(self, scenario: Scenario, bag: Path, *, progress: bool = False) -> None:
        """Run ``scenario`` for ``scenario.run.duration`` simulated seconds, recorded to ``bag``.

        Args:
            scenario: The case's scenario (:func:`case_scenario`).
            bag: Bag folder to create (it does not exist; its parent does).
            progress: Let the engine print its progress.

        Raises:
            LockstepUsageError: The engine refused the case; nothing ran.
            LockstepRunError: The run started but did not finish.
        """


@dataclass(frozen=True)
class Case:
    """One run of the study.

    Attributes:
        controller: Key of :data:`CONTROLLERS`.
        noise: ``off`` or ``on``.
        engine: ``offline`` or ``lockstep``.
    """

    controller: str
    noise: str
    engine: str

    @property
    def label(self) -> str:
        """``<controller>/noise_<noise>/<engine>``."""
        return f'{self.controller}/noise_{self.noise}/{self.engine}'


@dataclass
class CaseResult:
    """What one case produced.

    Attributes:
        case: The case.
        bag: Its bag folder.
        series: Its signals (read back from the bag for lockstep), None if the graph failed.
        metrics: :func:`case_metrics` of the series (empty if there is none).
        diverged: Whether the loop diverged (or the graph stopped on an unusable command).
        note: Why, when something went wrong.
    """

    case: Case
    bag: Path
    series: RunSeries | None
    metrics: dict[str, Any]
    diverged: bool
    note: str = ''


@dataclass
class StudyResult:
    """All cases of one study.

    Attributes:
        scenario: Name of the base scenario.
        duration: Seconds per case.
        transient: Start of the metrics window (s).
        results: One entry per case, in run order.
        agreement: :func:`agreement` of the offline and lockstep runs (empty offline only).
    """

    scenario: str
    duration: float
    transient: float
    results: list[CaseResult] = field(default_factory=list)
    agreement: list[dict[str, Any]] = field(default_factory=list)

    def get(self, controller: str, noise: str, engine: str) -> CaseResult:
        """The result of one case.

        Raises:
            KeyError: The case was not run.
        """
        for r in self.results:
            c = r.case
            if (c.controller, c.noise, c.engine) == (controller, noise, engine):
                return r
        raise KeyError(f'{controller}/noise_{noise}/{engine}')


def noise_sensor(order: int) -> dict[str, Any]:
    """The ``sensor`` section of the noisy setting for a plant of this order.

    Args:
        order: n; x3 … xn (if any) are measured exactly.

    Returns:
        ``{'noise_std', 'quantization', 'seed'}`` with n entries each.
    """
    std = [*NOISE_STD[:order], *([0.0] * max(0, order - len(NOISE_STD)))]
    quant = [2.0 * math.pi / ENCODER_COUNTS] + [0.0] * (order - 1)
    return {'noise_std': std, 'quantization': quant, 'seed': NOISE_SEED}


def case_scenario(base: Scenario, controller: str, noise: str, duration: float) -> Scenario:
    """The scenario of one case: base + controller overrides + sensor + duration.

    Args:
        base: Base scenario (its plant, bounds, reference, ARC settings).
        controller: Key of :data:`CONTROLLERS`.
        noise: ``off`` (exact measurement, whatever the base says) or ``on``.
        duration: Seconds (recorded as ``run.duration``).

    Returns:
        The validated scenario.

    Raises:
        StudyError: Unknown controller or noise setting.
        ScenarioError: The overrides do not fit the base scenario.
    """
    if controller not in CONTROLLERS:
        raise StudyError(f'unknown controller {controller!r}; choose from {", ".join(CONTROLLERS)}')
    if noise not in NOISE_SETTINGS:
        raise StudyError(f'unknown noise setting {noise!r}; choose from {", ".join(NOISE_SETTINGS)}')
    n = base.spec.order
    sensor = noise_sensor(n) if noise == 'on' else {'noise_std': [0.0] * n, 'quantization': [0.0] * n, 'seed': 0}
    return base.with_overrides(**CONTROLLERS[controller], sensor=sensor, run={'duration': float(duration)})


def case_metrics(series: RunSeries) -> dict[str, Any]:
    """Metrics of one case: :func:`~arc_servo.analysis.metrics.compute_metrics` plus ``u_rms_window``.

    Args:
        series: The run.

    Returns:
        The metrics dict with ``u_rms_window`` (RMS of u for t ≥ run.transient; None if the
        window is empty or the value is not finite).
    """
    m = compute_metrics(series)
    uw = series.u[series.window]
    rms = float(np.sqrt(np.mean(uw * uw))) if uw.size else math.nan
    m['u_rms_window'] = rms if math.isfinite(rms) else None
    return m


def _diverged(series: RunSeries, steps: int) -> bool:
    """A lockstep case diverged: the graph stopped early, or by the rule of :mod:`arc_servo.model.divergence`."""
    return len(series.t) < steps or divergence(series)[0] is not None


def run_offline_case(case: Case, scenario: Scenario, bag: Path) -> CaseResult:
    """Run one case on the offline simulator and write its bag.

    Args:
        case: The case (engine ``offline``).
        scenario: Its scenario (:func:`case_scenario`).
        bag: Bag folder to create (must not exist).

    Returns:
        The result; ``diverged`` from ``simulate``'s ``extra['diverged_at']``.

    Raises:
        BagError: The bag cannot be written.
    """
    res = simulate(scenario)
    write_result_bag(res, bag)
    series = series_from_result(res)
    at = res.extra.get('diverged_at')
    note = '' if at is None else f'diverged at t = {at:g} s ({res.extra.get("diverged_reason")})'
    return CaseResult(case, bag, series, case_metrics(series), at is not None, note)


def run_lockstep_case(case: Case, scenario: Scenario, bag: Path, runner: LockstepRunner,
                      progress: bool = False) -> CaseResult:
    """Run one case on the node graph in lockstep mode (``runner``) and read its bag.

    Args:
        case: The case (engine ``lockstep``).
        scenario: Its scenario (:func:`case_scenario`).
        bag: Bag folder to create (must not exist).
        runner: The lockstep engine.
        progress: Let the engine print its progress.

    Returns:
        The result. A run that did not finish (:class:`LockstepRunError`, e.g. a graph that
        stops on an unusable command of an unstable law) gives ``diverged`` with the
        engine's message as ``note`` and no series.

    Raises:
        StudyError: The engine refused the case (:class:`LockstepUsageError`: a usage error).
        BagError: The bag cannot be read.
    """
    try:
        runner(scenario, bag, progress=progress)
    except LockstepUsageError as exc:       # not a result of the case: the study is misconfigured
        raise StudyError(f'case {case}: {exc}') from None
    except LockstepRunError as exc:
        return CaseResult(case, bag, None, {}, True, ' '.join(str(exc).split())[:300])
    series = series_from_bag(read_bag(bag))
    steps = int(round(scenario.run.duration / scenario.period))
    div = _diverged(series, steps)
    note = f'{len(series.t)} of {steps} samples recorded' if div else ''
    return CaseResult(case, bag, series, case_metrics(series), div, note)


def cases(controllers: Sequence[str] = tuple(CONTROLLERS), noises: Sequence[str] = NOISE_SETTINGS,
          engines: Sequence[str] = ENGINES) -> list[Case]:
    """The cases of a study, engine fastest-varying (offline, then lockstep of the same run).

    Args:
        controllers: Keys of :data:`CONTROLLERS`.
        noises: Noise settings.
        engines: Engines.

    Returns:
        Every combination.

    Raises:
        StudyError: An unknown name.
    """
    for name, allowed, values in (('controller', CONTROLLERS, controllers), ('noise', NOISE_SETTINGS, noises),
                                  ('engine', ENGINES, engines)):
        bad = [v for v in values if v not in allowed]
        if bad or not values:
            raise StudyError(f'{name}: {bad[0] if bad else "none given"}; choose from {", ".join(allowed)}')
    return [Case(c, nz, en) for nz in noises for c in controllers for en in engines]


def bag_path(out: Path, case: Case) -> Path:
    """``out/noise_<noise>/<controller>_<engine>``: the bag folder of a case."""
    return out / f'noise_{case.noise}' / f'{case.controller}_{case.engine}'


def run_study(scenario: Scenario | str = 'paper', duration: float = 20.0, out: Path | str = 'bags/compare', *,
              controllers: Sequence[str] = tuple(CONTROLLERS), noises: Sequence[str] = NOISE_SETTINGS,
              lockstep: LockstepRunner | None = None, force: bool = False,
              progress: Callable[[CaseResult], None] | None = None, graph_progress: bool = False) -> StudyResult:
    """Run every case and compare the engines.

    Args:
        scenario: Base scenario or the name/path of one.
        duration: Seconds per case (> 0).
        out: Output folder; each case's bag goes to :func:`bag_path`.
        controllers: Which controllers (default all four).
        noises: Which noise settings (default both).
        lockstep: The lockstep engine (:func:`arc_servo.cli.graph.lockstep_runner`), or None
            for the offline half only.
        force: Replace bags of an earlier study in ``out``.
        progress: Called with each finished case
            (:func:`arc_servo.analysis.study_report.progress_line` formats one).
        graph_progress: Let the lockstep engine print its progress bar.

    Returns:
        The results, with the offline/lockstep agreement when ``lockstep`` is given.

    Raises:
        StudyError: duration ≤ 0, unknown names, bags in the way without ``force``, a case
            the lockstep engine refused.
        ArcServoError: A bad scenario, a bag that cannot be written or read.
    """
    if not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0):
        raise StudyError(f'duration must be a number > 0, got {duration!r}')
    base = load_scenario(scenario) if not isinstance(scenario, Scenario) else scenario
    out = Path(out)
    todo = cases(controllers, noises, ENGINES if lockstep is not None else ('offline',))
    for case in todo:
        path = bag_path(out, case)
        if path.exists():
            if not force:
                raise StudyError(f'{path} exists already; choose another --out or pass --force')
            shutil.rmtree(path)
    study = StudyResult(base.name, float(duration), float(base.run.transient))
    for case in todo:
        sc = case_scenario(base, case.controller, case.noise, duration)
        path = bag_path(out, case)
        path.parent.mkdir(parents=True, exist_ok=True)
        if case.engine == 'offline':
            r = run_offline_case(case, sc, path)
        else:
            assert lockstep is not None
            r = run_lockstep_case(case, sc, path, lockstep, graph_progress)
        study.results.append(r)
        if progress is not None:
            progress(r)
    if lockstep is not None:
        study.agreement = agreement(study)
    return study


def agreement(study: StudyResult) -> list[dict[str, Any]]:
    """Offline vs lockstep, per controller and noise setting.

    Args:
        study: Results holding both engines of some runs.

    Returns:
        One dict per pair: ``controller``, ``noise``, ``samples`` (offline, lockstep),
        ``same_times``, ``max_abs_du`` and ``max_abs_dy`` (largest sample difference of u
        and of y = x1; None when the sample times differ or a series is missing),
        ``max_abs_metric_diff`` (largest difference of the table's metrics).
    """
    out = []
    seen = []
    for r in study.results:
        key = (r.case.controller, r.case.noise)
        if key in seen:
            continue
        seen.append(key)
        try:
            off, ls = study.get(*key, 'offline'), study.get(*key, 'lockstep')
        except KeyError:
            continue
        row: dict[str, Any] = {'controller': key[0], 'noise': key[1], 'samples': None, 'same_times': False,
                               'max_abs_du': None, 'max_abs_dy': None, 'max_abs_metric_diff': None}
        if off.series is not None and ls.series is not None:
            a, b = off.series, ls.series
            row['samples'] = [len(a.t), len(b.t)]
            row['same_times'] = len(a.t) == len(b.t) and bool(np.all(np.abs(a.t - b.t) <= 1e-9))
            if row['same_times']:
                row['max_abs_du'] = float(np.max(np.abs(a.u - b.u))) if len(a.t) else 0.0
                row['max_abs_dy'] = float(np.max(np.abs(a.y - b.y))) if len(a.t) else 0.0
            diffs = [abs(off.metrics[k] - ls.metrics[k]) for k, _, _ in COLUMNS
                     if off.metrics.get(k) is not None and ls.metrics.get(k) is not None]
            row['max_abs_metric_diff'] = max(diffs) if diffs else None
        out.append(row)
    return out


def agreement_ok(study: StudyResult, tol: float = AGREEMENT_TOL) -> bool:
    """Whether every offline/lockstep pair agrees sample for sample within ``tol``."""
    return all(a['same_times'] and a['max_abs_du'] is not None and a['max_abs_du'] <= tol
               and a['max_abs_dy'] is not None and a['max_abs_dy'] <= tol for a in study.agreement)
