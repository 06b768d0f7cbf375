"""The side-by-side comparison of bags behind ``arc-servo analyze BAG BAG …``.

A Markdown metrics table and overlaid plots of several runs. Every run is a
:class:`~arc_servo.analysis.metrics.RunSeries` with its metrics, so offline, node graph
and hardware bags compare alike (a bag without plant truth simply has no gap fraction).
(The baseline study of ``arc-servo compare`` is :mod:`arc_servo.analysis.study`; it shares
:data:`TABLE_COLUMNS` and :func:`format_cell`.)
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from .metrics import RunSeries, format_inside, outcome_notes
from .plotting import pyplot

__all__ = [
    'COMPARISON_FILE', 'COMPARISON_PLOT', 'INSIDE', 'TABLE_COLUMNS', 'Run', 'format_cell', 'metrics_table',
    'write_comparison',
]

COMPARISON_FILE = 'comparison.md'
"""The metrics table (:func:`write_comparison`)."""

COMPARISON_PLOT = 'comparison.png'
"""The overlaid plots (:func:`write_comparison`)."""

INSIDE = 'inside'
"""The format of a fraction of samples inside a bound: :func:`~arc_servo.analysis.metrics.format_inside`."""

TABLE_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ('e_max_abs', 'max \\|e\\|', '.3e'),
    ('e_rms', 'RMS e', '.3e'),
    ('s_max_abs_window', 'max \\|s\\|', '.3e'),
    ('u_max_abs_window', 'max \\|u\\|', '.4g'),
    ('du_rms_window', 'chatter RMS Δu', '.4g'),
    ('envelope_frac_inside_window', 'in envelope', INSIDE),
    ('gap_fraction', 'in gap', '.3f'),
)
"""(metrics key, column title, format) of the table's columns."""


@dataclass(frozen=True)
class Run:
    """One run to compare.

    Attributes:
        label: Name in the table and legends.
        series: Its signals.
        metrics: Its metrics (:func:`~arc_servo.analysis.metrics.compute_metrics`).
        source: What produced it (``simulate``, ``node_graph``, …).
    """

    label: str
    series: RunSeries
    metrics: Mapping[str, Any]
    source: str = ''


def format_cell(v: Any, fmt: str) -> str:
    """One table cell: ``format(v, fmt)``, or ``—`` for a missing (None) value.

    Args:
        v: The value (None when a metric could not be computed).
        fmt: Format specification, e.g. ``.3e``, or :data:`INSIDE`.

    Returns:
        The cell text.
    """
    if v is None:
        return '—'
    return format_inside(v) if fmt == INSIDE else format(v, fmt)


def metrics_table(runs: Sequence[Run]) -> str:
    """Markdown table of the main metrics, one row per run (window: each run's own)."""
    head = ['run', 'scenario', 'source', 'window', *(title for _, title, _ in TABLE_COLUMNS)]
    lines = ['| ' + ' | '.join(head) + ' |', '|' + '---|' * len(head)]
    for r in runs:
        m = r.metrics
        cells = [r.label, str(r.series.config.get('name', '')), r.source or '—', m['window']['rule'],
                 *(format_cell(m.get(key), fmt) for key, _, fmt in TABLE_COLUMNS)]
        lines.append('| ' + ' | '.join(cells) + ' |')
    return '\n'.join(lines) + '\n'


def write_comparison(runs: Sequence[Run], outdir: Path | str, figures: bool = True) -> list[Path]:
    """Write :data:`COMPARISON_FILE` and (optionally) overlaid plots of e, u and |s| into ``outdir``.

    A run that diverged, saturated or left its envelope is named above the plots with its
    :func:`~arc_servo.analysis.metrics.outcome_notes`, in red.

    Args:
        runs: The runs, at least one.
        outdir: Directory (created if missing).
        figures: Also draw :data:`COMPARISON_PLOT`.

    Returns:
        The files written.
    """
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    out = [outdir / COMPARISON_FILE]
    out[0].write_text('# Comparison\n\n' + metrics_table(runs))
    if not figures:
        return out
    plt = pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    for r in runs:
        s, win = r.series, r.series.window
        axes[0].plot(s.t[win], (s.y - s.yd)[win], lw=0.8, label=r.label)
        axes[1].plot(s.t[win], s.u[win], lw=0.8, label=r.label)
        axes[2].semilogy(s.t, np.abs(s.s) + 1e-12, lw=0.8, label=r.label)
    axes[0].set(ylabel='e = y − y_d (window)', title='Comparison')
    axes[1].set(ylabel='u (window)')
    axes[2].set(ylabel='|s|', xlabel='t (s)')
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend(loc='upper right', fontsize=8)
    notes = [f'{r.label}: {"; ".join(outcome_notes(r.metrics))}' for r in runs if outcome_notes(r.metrics)]
    if notes:     # as on every figure of one run (analysis.figures): what must not be missed, in red
        fig.suptitle('\n'.join(notes), color='crimson', fontsize=8, fontweight='bold')
    fig.tight_layout()
    path = outdir / COMPARISON_PLOT
    fig.savefig(path, dpi=110)
    plt.close(fig)
    out.append(path)
    return out
