"""Files and console output of ``arc-servo montecarlo``: the writers of a Monte Carlo result.

The result comes from :func:`arc_servo.analysis.montecarlo.run_montecarlo`; the files, in
the output folder of the command:

- :data:`SUMMARY_FILE`: the summary as JSON (written by the command, with the worst-case
  files and the ``--verify`` checks added); :func:`summary_table` prints it;
- :data:`PER_PLANT_FILE`: drawn parameters and metrics of every plant
  (:func:`write_per_plant_csv`);
- :data:`WORST_DIR`/``<name>.yaml``: the worst cases as scenario files
  (:func:`write_worst_cases`);
- :data:`HISTOGRAM_FILE`: histograms of the metrics (:func:`write_histograms`).

:func:`progress_bar` is the console callback of the batch loop.
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path
from typing import Any, Callable, Mapping, TextIO

import numpy as np
import yaml

from .montecarlo import QUANTILES, MonteCarloResult
from .plotting import pyplot

__all__ = [
    'HISTOGRAM_FILE', 'PER_PLANT_FILE', 'WORST_DIR', 'progress_bar', 'summary_table', 'write_histograms',
    'write_per_plant_csv', 'write_worst_cases',
]

SUMMARY_FILE = 'summary.json'
"""The summary (:meth:`~arc_servo.analysis.montecarlo.MonteCarloResult.summary`) as JSON."""

PER_PLANT_FILE = 'per_plant.csv'
"""One row per plant (:func:`write_per_plant_csv`)."""

HISTOGRAM_FILE = 'histograms.png'
"""The histograms (:func:`write_histograms`)."""

WORST_DIR = 'worst'
"""Folder of the worst-case scenario files (:func:`write_worst_cases`)."""


def write_per_plant_csv(result: MonteCarloResult, path: Path | str) -> Path:
    """Write one CSV row per plant (:meth:`MonteCarloResult.rows`; floats at full precision).

    Args:
        result: The Monte Carlo result.
        path: File to write.

    Returns:
        The path.
    """
    path = Path(path)
    rows = result.rows()
    with path.open('w', newline='') as fh:
        wr = csv.DictWriter(fh, fieldnames=list(rows[0]))
        wr.writeheader()
        for row in rows:
            wr.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in row.items()})
    return path


def write_worst_cases(result: MonteCarloResult, directory: Path | str) -> list[Path]:
    """Write each worst case as ``directory/<name>.yaml`` (loadable by ``--scenario FILE``).

    Args:
        result: The Monte Carlo result.
        directory: Created if missing.

    Returns:
        The files written.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    out = []
    for case in result.worst:
        path = directory / f'{case.name}.yaml'
        # yaml writes floats with repr, so the file gives back the same doubles
        path.write_text(yaml.safe_dump(case.config, sort_keys=False, allow_unicode=True, width=100))
        out.append(path)
    return out


def write_histograms(result: MonteCarloResult, path: Path | str) -> Path:
    """Draw histograms of max |e|, RMS e, the envelope-violation fraction and max |s|/envelope (Agg).

    Args:
        result: The Monte Carlo result.
        path: PNG file to write.

    Returns:
        The path.
    """
    plt = pyplot()
    mt = result.metrics
    ok = ~mt.diverged
    fig, grid = plt.subplots(2, 2, figsize=(11, 7.5))
    axes = grid.ravel()
    note = f'{int(ok.sum())} of {result.n} plants' + (f' ({int(mt.diverged.sum())} diverged, not shown)'
                                                        if mt.diverged.any() else '')
    for ax, name, label in ((axes[0], 'e_max_abs', 'max |e| (t ≥ transient)'),
                            (axes[1], 'e_rms', 'RMS e (t ≥ transient)')):
        vals = mt.column(name)[ok]
        vals = vals[np.isfinite(vals)]
        if vals.size:
            lo, hi = float(vals.min()), float(vals.max())
            if lo > 0 and hi / lo > 20:       # wide spread: log bins
                bins: Any = np.geomspace(lo, hi, 41)
                ax.set_xscale('log')
            else:
                bins = 40
            ax.hist(vals, bins=bins, color='tab:blue')
        ax.set_xlabel(label)
        ax.set_ylabel('plants')
        ax.set_title(note, fontsize=9)
    for ax in axes[2:]:
        ax.set_ylabel('plants')
    if mt.has_envelope:
        frac = mt.envelope_violation_frac
        frac = frac[np.isfinite(frac)]
        axes[2].hist(frac, bins=40, range=(0.0, max(float(frac.max(initial=0.0)), 0.01)), color='tab:red')
        axes[2].set_title(f'{int((frac > 0).sum())} of {result.n} plants ever above the envelope', fontsize=9)
        ratio = mt.envelope_ratio_max[ok]
        ratio = ratio[np.isfinite(ratio)]
        axes[3].hist(ratio, bins=40, color='tab:purple')
        axes[3].axvline(1.0, color='k', ls='--', lw=1)
        axes[3].set_title('max |s| / envelope after the first sample (> 1: violated)', fontsize=9)
    else:
        for ax in axes[2:]:
            ax.text(0.5, 0.5, 'no envelope (robust: none)', ha='center', va='center', transform=ax.transAxes)
    axes[2].set_xlabel('fraction of samples with |s| > Theorem-1 envelope')
    axes[3].set_xlabel('max |s| / envelope')
    fig.suptitle(f'Monte Carlo: {result.scenario.name}, N = {result.n}, seed {result.seed}, '
                 f'{result.duration:g} s', fontsize=10)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def summary_table(summary: Mapping[str, Any]) -> list[str]:
    """Lines of a plain-text table of :meth:`MonteCarloResult.summary`.

    Args:
        summary: The summary dict.

    Returns:
        Lines, without newlines.
    """
    def fmt(v: Any) -> str:
        return 'n/a' if v is None else f'{v:.4g}'

    head = f'{"metric":<32}' + ''.join(f'{q:>12}' for q, _ in QUANTILES)
    lines = [f"{summary['scenario']}: {summary['n']} plants x {summary['duration']:g} s, seed {summary['seed']}, "
             f"window {summary['window']}; quantiles over {summary['quantiles_over']}", head, '-' * len(head)]
    for name, qs in summary['quantiles'].items():
        lines.append(f'{name:<32}' + ''.join(f'{fmt(qs[q]):>12}' for q, _ in QUANTILES))
    ev = summary['envelope_violated']
    lines.append(f"plants with |s| > envelope at some sample: {'n/a' if ev is None else ev} "
                 f"(in the window: {'n/a' if ev is None else summary['envelope_violated_window']}); "
                 f"diverged: {summary['diverged']}")
    lines.append(f"batch wall time {summary['wall_time']:.2f} s, {fmt(summary['plant_steps_per_s'])} plant-steps/s")
    return lines


def progress_bar(period: float, stream: TextIO | None = None, width: int = 30) -> Callable[[int, int], None]:
    r"""A plain-text progress bar for the ``progress(done, steps)`` callback of the batch loop.

    It rewrites one line, ``\r[#########.....................]  30% 6.0/20 s``; the caller
    ends the line when the run is over.

    Args:
        period: Control period T (s), to show simulated seconds.
        stream: Where to write (default: ``sys.stderr`` at call time).
        width: Characters of the bar.

    Returns:
        The callback.
    """
    def show(done: int, steps: int) -> None:
        out = sys.stderr if stream is None else stream
        frac = done / steps if steps else 1.0
        full = int(round(width * frac))
        out.write(f'\r[{"#" * full}{"." * (width - full)}] {frac * 100:3.0f}% '
                  f'{done * period:.1f}/{steps * period:g} s')
        out.flush()

    return show
