"""The report of ``arc-servo compare``: tables, figures, ``summary.json``, docs/comparison.md.

Everything here formats a :class:`~arc_servo.analysis.study.StudyResult` of
:func:`~arc_servo.analysis.study.run_study`; nothing runs a case. Files:
:data:`SUMMARY_FILE` and :data:`TABLE_FILE` in the output folder (:func:`write_outputs`),
``compare_noise_<off|on>.png`` overlays (:func:`write_study_figures`), and the generated
block of docs/comparison.md between :data:`DOCS_BEGIN` and :data:`DOCS_END`
(:func:`update_docs`).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Sequence

from .plotting import pyplot
from .sidebyside import format_cell
from .study import COLUMNS, ENCODER_COUNTS, NOISE_SEED, NOISE_STD, CaseResult, StudyResult, noise_sensor

__all__ = [
    'DOCS_BEGIN', 'DOCS_END', 'TABLE_FILE', 'agreement_table', 'describe', 'progress_line', 'report_markdown',
    'results_table', 'study_summary', 'update_docs', 'write_outputs', 'write_study_figures',
]

SUMMARY_FILE = 'summary.json'
"""The summary (:func:`study_summary`) as JSON, in the output folder."""

TABLE_FILE = 'comparison.md'
"""The report (:func:`report_markdown`), in the output folder."""

DOCS_BEGIN = '<!-- arc-servo compare: table begin -->'
DOCS_END = '<!-- arc-servo compare: table end -->'
"""Markers in docs/comparison.md between which ``--docs`` replaces the generated part."""


def progress_line(r: CaseResult) -> str:
    """One console line for a finished case: its main metrics and bag (the ``progress`` of ``run_study``).

    Args:
        r: The case's result.

    Returns:
        The line, without newline.
    """
    m = r.metrics
    if not m:
        return f'{r.case.label}: no result ({r.note})'
    return (f'{r.case.label}: max|e| {format_cell(m.get("e_max_abs"), ".3e")}, '
            f'RMS e {format_cell(m.get("e_rms"), ".3e")}, chatter {format_cell(m.get("du_rms_window"), ".4g")}'
            + (' DIVERGED' if r.diverged else '') + f' -> {r.bag}')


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
        cells = [c.noise, c.controller, c.engine, *(format_cell(m.get(k), f) for k, _, f in COLUMNS), div]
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
        lines.append('| ' + ' | '.join([a['noise'], a['controller'], n, format_cell(a['max_abs_du'], '.3g'),
                                         format_cell(a['max_abs_dy'], '.3g'),
                                         format_cell(a['max_abs_metric_diff'], '.3g')]) + ' |')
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
        rel = f.name if figure_dir is None else os.path.relpath(f, figure_dir)
        lines += [f'![{f.stem}]({rel})', '']
    return '\n'.join(lines).rstrip('\n') + '\n'


def write_study_figures(study: StudyResult, outdir: Path | str, prefix: str = 'compare_',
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
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    plt = pyplot()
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


def study_summary(study: StudyResult) -> dict[str, Any]:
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
    figs = write_study_figures(study, out) if figures else []
    (out / SUMMARY_FILE).write_text(json.dumps(study_summary(study), indent=2) + '\n')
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
    figs = write_study_figures(study, figure_dir)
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
