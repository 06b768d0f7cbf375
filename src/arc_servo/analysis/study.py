"""The comparison study behind ``arc-servo compare``: ARC against three baselines.

Cases: every controller of :data:`CONTROLLERS` (the ARC law and the baselines of
:mod:`arc_servo.baselines`) × every noise setting of :data:`NOISE_SETTINGS` × every
engine of :data:`ENGINES`:

* ``offline``: :func:`arc_servo.simulate.simulate`, the run written as a bag with
  :func:`arc_servo.simbag.write_result_bag`;
* ``lockstep``: the ROS 2 node graph in lockstep mode through
  :func:`arc_servo_ros.launcher.launch` (imported lazily: the offline half of the study
  needs no ROS).

Each case's metrics come from the :class:`~arc_servo.metrics.RunSeries` of its run, with
the definitions of :func:`arc_servo.metrics.compute_metrics` (window t ≥ ``run.transient``)
plus the RMS of u in the window (control effort). The offline and lockstep runs of one
controller and noise setting must agree: :func:`agreement` reports the largest sample
difference of u and y between them (the node graph runs the same library calls in the
same order, so it is 0 when all is well).

The noise setting ``on`` (:func:`noise_sensor`) is the sensor the project documents in
README.md and uses in its graph tests: a 4096-count encoder on x1 (q₁ = 2π/4096 rad),
white noise σ₁ = 10⁻⁴ rad on x1 and σ₂ = 10⁻² rad/s on x2, seed 3; docs/comparison.md
gives the reasons.
"""

from __future__ import annotations

import json
import math
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from .sidebyside import TABLE_COLUMNS, _cell
from ..errors import ArcServoError
from .metrics import RunSeries, compute_metrics
from ..scenario import Scenario, load_scenario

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

NOISE_SETTINGS = ('off', 'on')
ENGINES = ('offline', 'lockstep')

SUMMARY_FILE = 'summary.json'
TABLE_FILE = 'comparison.md'
DOCS_BEGIN = '<!-- arc-servo compare: table begin -->'
DOCS_END = '<!-- arc-servo compare: table end -->'
"""Markers in docs/comparison.md between which ``--docs`` replaces the generated part."""

_SHARED = {key: (key, title, fmt) for key, title, fmt in TABLE_COLUMNS}
COLUMNS: tuple[tuple[str, str, str], ...] = (
    _SHARED['e_max_abs'], _SHARED['e_rms'], _SHARED['u_max_abs_window'], ('u_rms_window', 'RMS u', '.4g'),
    _SHARED['du_rms_window'], ('u_max_abs', 'peak \\|u\\| (all t)', '.4g'),
)
"""(metrics key, column title, format) of the results table; titles shared with :mod:`arc_servo.compare`."""


class StudyError(ArcServoError):
    """The study cannot run: no ROS for the lockstep half, bags in the way, bad options."""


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
    """Metrics of one case: :func:`~arc_servo.metrics.compute_metrics` plus ``u_rms_window``.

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
    if len(series.t) < steps:
        return True
    return not (np.all(np.isfinite(series.u)) and np.all(np.isfinite(series.y)))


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
    from .metrics import series_from_result  # noqa: PLC0415
    from ..sim.result_bag import write_result_bag  # noqa: PLC0415
    from ..sim.simulate import simulate  # noqa: PLC0415

    res = simulate(scenario)
    write_result_bag(res, bag)
    series = series_from_result(res)
    at = res.extra.get('diverged_at')
    note = '' if at is None else f'diverged at t = {at:g} s ({res.extra.get("diverged_reason")})'
    return CaseResult(case, bag, series, case_metrics(series), at is not None, note)


def _launcher() -> Any:
    try:
        from arc_servo_ros import launcher  # noqa: PLC0415
    except ImportError as exc:
        raise StudyError(f'the lockstep half of the study needs the ROS 2 workspace ({exc}); '
                         'run `source scripts/env.sh` (after scripts/setup.sh), or pass --no-lockstep') from None
    return launcher


def run_lockstep_case(case: Case, scenario: Scenario, bag: Path, progress: bool = False) -> CaseResult:
    """Run one case on the node graph in lockstep mode (separate processes) and read its bag.

    Args:
        case: The case (engine ``lockstep``).
        scenario: Its scenario (:func:`case_scenario`).
        bag: Bag folder to create (must not exist).
        progress: Let the launcher print progress.

    Returns:
        The result. A graph that stops on an unusable command (an unstable law) gives
        ``diverged`` with the launcher's message as ``note`` and no series.

    Raises:
        StudyError: ROS is not available, or the launcher refused the case (a usage error).
        BagError: The bag cannot be read.
    """
    from ..bag import read_bag  # noqa: PLC0415
    from .metrics import series_from_bag  # noqa: PLC0415
    from ..shm import clean_shm  # noqa: PLC0415

    launcher = _launcher()
    try:
        launcher.launch(scenario, mode='lockstep', duration=scenario.run.duration, bag=bag, progress=progress)
    except launcher.UsageError as exc:       # not a result of the case: the study is misconfigured
        raise StudyError(f'case {case}: {exc}') from None
    except launcher.LaunchError as exc:
        return CaseResult(case, bag, None, {}, True, ' '.join(str(exc).split())[:300])
    finally:
        clean_shm()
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
              lockstep: bool = True, force: bool = False, progress: Callable[[str], None] | None = None,
              graph_progress: bool = False) -> StudyResult:
    """Run every case and compare the engines.

    Args:
        scenario: Base scenario or the name/path of one.
        duration: Seconds per case (> 0).
        out: Output folder; each case's bag goes to :func:`bag_path`.
        controllers: Which controllers (default all four).
        noises: Which noise settings (default both).
        lockstep: Also run the node graph (needs ROS).
        force: Replace bags of an earlier study in ``out``.
        progress: Called with one line per finished case.
        graph_progress: Let the launcher print its progress bar.

    Returns:
        The results, with the offline/lockstep agreement when ``lockstep``.

    Raises:
        StudyError: duration ≤ 0, unknown names, bags in the way without ``force``, no ROS.
        ArcServoError: A bad scenario, a bag that cannot be written or read.
    """
    if not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0):
        raise StudyError(f'duration must be a number > 0, got {duration!r}')
    base = load_scenario(scenario) if not isinstance(scenario, Scenario) else scenario
    out = Path(out)
    todo = cases(controllers, noises, ENGINES if lockstep else ('offline',))
    if lockstep:
        _launcher()      # fail before the first run, not after the offline half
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
            r = run_lockstep_case(case, sc, path, graph_progress)
        study.results.append(r)
        if progress is not None:
            progress(_progress_line(r))
    if lockstep:
        study.agreement = agreement(study)
    return study


def _progress_line(r: CaseResult) -> str:
    m = r.metrics
    if not m:
        return f'{r.case.label}: no result ({r.note})'
    return (f'{r.case.label}: max|e| {_cell(m.get("e_max_abs"), ".3e")}, RMS e {_cell(m.get("e_rms"), ".3e")}, '
            f'chatter {_cell(m.get("du_rms_window"), ".4g")}' + (' DIVERGED' if r.diverged else '') + f' -> {r.bag}')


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


def results_table(study: StudyResult) -> str:
    """Markdown table, one row per case (noise setting, controller, engine).

    Args:
        study: The results.

    Returns:
        The table, ending in a newline.
    """
    head = ['noise', 'controller', 'engine', *(t for _, t, _ in COLUMNS), 'diverged']
    lines = ['| ' + ' | '.join(head) + ' |', '|' + '---|' * len(head)]
    for r in study.results:
        c, m = r.case, r.metrics
        div = ('yes' + (f' ({r.note})' if r.note else '')) if r.diverged else 'no'
        cells = [c.noise, c.controller, c.engine, *(_cell(m.get(k), f) for k, _, f in COLUMNS), div]
        lines.append('| ' + ' | '.join(cells) + ' |')
    return '\n'.join(lines) + '\n'


def agreement_table(study: StudyResult) -> str:
    """Markdown table of :attr:`StudyResult.agreement` (empty string when there is none)."""
    if not study.agreement:
        return ''
    head = ['noise', 'controller', 'samples (offline, lockstep)', 'max \\|Δu\\|', 'max \\|Δy\\|',
            'max \\|Δ metric\\|']
    lines = ['| ' + ' | '.join(head) + ' |', '|' + '---|' * len(head)]
    for a in study.agreement:
        n = '—' if a['samples'] is None else f'{a["samples"][0]}, {a["samples"][1]}'
        lines.append('| ' + ' | '.join([a['noise'], a['controller'], n, _cell(a['max_abs_du'], '.3g'),
                                         _cell(a['max_abs_dy'], '.3g'),
                                         _cell(a['max_abs_metric_diff'], '.3g')]) + ' |')
    return '\n'.join(lines) + '\n'


def report_markdown(study: StudyResult, figures: Sequence[Path] = (), figure_dir: Path | None = None) -> str:
    """The generated part of the report: settings, the results table, the agreement table, figures.

    Args:
        study: The results.
        figures: Figure files to link.
        figure_dir: Links are relative to this folder (default: the figures' own names).

    Returns:
        Markdown text.
    """
    nz = noise_sensor(2)
    lines = [f'Scenario `{study.scenario}`, {study.duration:g} s per case, metrics window '
             f't ≥ {study.transient:g} s (max \\|u\\|, RMS u and chatter in the window; "peak \\|u\\|" over '
             f'the whole run, initial transient included). Noise `on`: encoder of {ENCODER_COUNTS} counts '
             f'(q₁ = {nz["quantization"][0]:.4g} rad) and white noise σ = {NOISE_STD[0]:g} rad on x1, '
             f'{NOISE_STD[1]:g} rad/s on x2, seed {NOISE_SEED}.', '', results_table(study)]
    if study.agreement:
        lines += ['Offline vs lockstep node graph (largest difference over all samples):', '',
                  agreement_table(study)]
    for f in figures:
        rel = f.name if figure_dir is None else _relpath(f, figure_dir)
        lines += [f'![{f.stem}]({rel})', '']
    return '\n'.join(lines).rstrip('\n') + '\n'


def _relpath(path: Path, start: Path) -> str:
    import os  # noqa: PLC0415

    return os.path.relpath(path, start)


def write_figures(study: StudyResult, outdir: Path | str, prefix: str = 'compare_',
                  engine: str = 'offline') -> list[Path]:
    """Overlay figures of e and u, one file per noise setting: ``<prefix>noise_<noise>.png``.

    Rows: e in the window; u in the window; u over the last 0.5 s (chatter visible).

    Args:
        study: The results.
        outdir: Folder (created if missing).
        prefix: File name prefix.
        engine: Which engine's runs to plot (offline and lockstep agree).

    Returns:
        The files written.
    """
    from .figures import _pyplot  # noqa: PLC0415 - matplotlib only when plotting

    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    plt = _pyplot()
    files = []
    for noise in dict.fromkeys(r.case.noise for r in study.results):
        runs = [r for r in study.results if r.case.noise == noise and r.case.engine == engine and r.series is not None]
        if not runs:
            continue
        fig, axes = plt.subplots(3, 1, figsize=(9, 9))
        for r in runs:
            s = r.series
            assert s is not None
            win = s.window
            axes[0].plot(s.t[win], (s.y - s.yd)[win], lw=0.7, label=r.case.controller)
            axes[1].plot(s.t[win], s.u[win], lw=0.7, label=r.case.controller)
            last = s.t >= s.t[-1] - 0.5 if len(s.t) else win
            axes[2].plot(s.t[last], s.u[last], lw=0.8, label=r.case.controller)
        axes[0].set(ylabel='e = y − y_d (rad)', title=f'{study.scenario}: noise {noise}, {engine}')
        axes[1].set(ylabel='u (window)')
        axes[2].set(ylabel='u (last 0.5 s)', xlabel='t (s)')
        for ax in axes:
            ax.grid(alpha=0.3)
        axes[0].legend(loc='upper right', fontsize=8, ncol=len(runs))
        fig.tight_layout()
        path = outdir / f'{prefix}noise_{noise}.png'
        fig.savefig(path, dpi=100)
        plt.close(fig)
        files.append(path)
    return files


def summary(study: StudyResult) -> dict[str, Any]:
    """JSON-serialisable summary: settings, per-case metrics (table columns), agreement."""
    keys = [k for k, _, _ in COLUMNS]
    return {
        'scenario': study.scenario, 'duration': study.duration, 'transient': study.transient,
        'noise_on': noise_sensor(2),
        'cases': [{'controller': r.case.controller, 'noise': r.case.noise, 'engine': r.case.engine,
                   'bag': str(r.bag), 'diverged': r.diverged, 'note': r.note,
                   **{k: r.metrics.get(k) for k in keys}} for r in study.results],
        'agreement': study.agreement,
    }


def write_outputs(study: StudyResult, out: Path | str, figures: bool = True) -> list[Path]:
    """Write ``summary.json``, ``comparison.md`` and (optionally) the figures into ``out``.

    Args:
        study: The results.
        out: Folder.
        figures: Draw the overlay figures.

    Returns:
        The files written.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    figs = write_figures(study, out) if figures else []
    (out / SUMMARY_FILE).write_text(json.dumps(summary(study), indent=2) + '\n')
    (out / TABLE_FILE).write_text('# Comparison study\n\n' + report_markdown(study, figs, out))
    return [out / SUMMARY_FILE, out / TABLE_FILE, *figs]


def update_docs(study: StudyResult, doc: Path | str, figure_dir: Path | str, command: str = '') -> list[Path]:
    """Write the figures to ``figure_dir`` and the generated part into ``doc``.

    The generated part replaces what lies between :data:`DOCS_BEGIN` and :data:`DOCS_END`
    in ``doc``, so the hand-written discussion around it survives a regeneration; a
    missing file (or one without the markers) gets a title, the command and the
    generated part (appended after the existing text).

    Args:
        study: The results.
        doc: The Markdown file (docs/comparison.md).
        figure_dir: Where the figures go (docs/figures); ``compare_*.png``.
        command: The command that regenerates the file (shown in a new file).

    Returns:
        The files written.
    """
    doc, figure_dir = Path(doc), Path(figure_dir)
    figs = write_figures(study, figure_dir)
    block = f'{DOCS_BEGIN}\n{report_markdown(study, figs, doc.parent)}{DOCS_END}'
    text = doc.read_text() if doc.exists() else ''
    if DOCS_BEGIN in text and DOCS_END in text:
        head, rest = text.split(DOCS_BEGIN, 1)
        tail = rest.split(DOCS_END, 1)[1]
        text = head + block + tail
    elif text:
        text = text.rstrip('\n') + '\n\n' + block + '\n'
    else:
        text = ('# Comparison with baselines\n\n' + (f'Regenerate: `{command}`\n\n' if command else '')
                + block + '\n')
    doc.parent.mkdir(parents=True, exist_ok=True)
    doc.write_text(text)
    return [doc, *figs]


def describe(study: StudyResult) -> list[str]:
    """Console lines: the table and the agreement check."""
    lines = results_table(study).splitlines()
    if study.agreement:
        lines += ['', *agreement_table(study).splitlines()]
    return lines


def agreement_ok(study: StudyResult, tol: float = 1e-9) -> bool:
    """Whether every offline/lockstep pair agrees sample for sample within ``tol``."""
    return all(a['same_times'] and a['max_abs_du'] is not None and a['max_abs_du'] <= tol
               and a['max_abs_dy'] is not None and a['max_abs_dy'] <= tol for a in study.agreement)

