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

- :data:`TIMING_FILE`: how the study ran (workers, shards, wall times, plant-steps/s), apart
  from the summary so that the summary does not change from run to run.

:class:`StudyProgress` is the console progress of a study, across all its shards.
"""

from __future__ import annotations

import csv
import itertools
import sys
import time
from pathlib import Path
from typing import Any, Callable, Mapping, TextIO

import numpy as np
import yaml

from .montecarlo import QUANTILES, MonteCarloResult
from .plotting import pyplot

__all__ = [
    'HISTOGRAM_FILE', 'PER_PLANT_FILE', 'TIMING_FILE', 'WORST_DIR', 'StudyProgress', 'summary_table',
    'write_histograms', 'write_per_plant_csv', 'write_worst_cases',
]

SUMMARY_FILE = 'summary.json'
"""The summary (:meth:`~arc_servo.analysis.montecarlo.MonteCarloResult.summary`) as JSON."""

PER_PLANT_FILE = 'per_plant.csv'
"""One row per plant (:func:`write_per_plant_csv`)."""

HISTOGRAM_FILE = 'histograms.png'
"""The histograms (:func:`write_histograms`)."""

WORST_DIR = 'worst'
"""Folder of the worst-case scenario files (:func:`write_worst_cases`)."""

TIMING_FILE = 'timing.json'
"""How the study ran (:meth:`~arc_servo.analysis.montecarlo.MonteCarloResult.timing`)."""


def write_per_plant_csv(result: MonteCarloResult, path: Path | str) -> Path:
    """Write one CSV row per plant (:meth:`MonteCarloResult.iter_rows`; floats at full precision, ``repr``).

    Args:
        result: The Monte Carlo result.
        path: File to write.

    Returns:
        The path.
    """
    path = Path(path)
    rows = result.iter_rows()
    first = next(rows)
    with path.open('w', newline='') as fh:
        wr = csv.DictWriter(fh, fieldnames=list(first))
        wr.writeheader()
        for row in itertools.chain((first,), rows):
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


def summary_table(summary: Mapping[str, Any], timing: Mapping[str, Any] | None = None) -> list[str]:
    """Lines of a plain-text table of :meth:`MonteCarloResult.summary`.

    Args:
        summary: The summary dict.
        timing: :meth:`MonteCarloResult.timing`, for a last line on speed (optional).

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
    if timing is not None:
        where = timing['backend'] + (f" at {timing['scheduler']}" if timing.get('scheduler') else '')
        lines.append(f"{timing['elapsed']:.2f} s on {timing['workers']} worker(s) ({where}), "
                     f"{timing['shards']} shards of {timing['shard_size']} ({timing['shards_resumed']} resumed, "
                     f"{timing['rerun']} re-run): {fmt(timing['plant_steps_per_s'])} plant-steps/s, "
                     f"{fmt(timing['plant_steps_per_s_per_worker'])} per busy worker")
    return lines


def _clock(seconds: float) -> str:
    s = int(round(seconds))
    return f'{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}'


class StudyProgress:
    r"""Progress of a study across all its shards: the ``progress(done, total)`` callback of run_montecarlo.

    On a terminal it rewrites one line,
    ``\r[############..................]  40% 400/1000 plants, 52.3 plants/s, 0:00:11 left``;
    elsewhere (a log, a pipe) it writes the same text as a plain line at most every
    ``interval`` seconds, and on the first and the last call. The rate counts the plants
    simulated since the first call (shards taken from a store are not).

    Args:
        stream: Where to write (default: ``sys.stderr`` at call time).
        tty: Draw the bar (default: whether the stream is a terminal).
        interval: Seconds between plain lines.
        width: Characters of the bar.
        clock: Monotonic time source (seconds).
    """

    def __init__(self, stream: TextIO | None = None, tty: bool | None = None, interval: float = 10.0,
                 width: int = 30, clock: Callable[[], float] = time.monotonic) -> None:
        self.stream, self.tty, self.interval, self.width, self.clock = stream, tty, interval, width, clock
        self._start: tuple[float, int] | None = None
        self._last = -float('inf')
        self._drawn = False

    def _out(self) -> TextIO:
        return sys.stderr if self.stream is None else self.stream

    def text(self, done: int, total: int, now: float) -> str:
        """The progress text for ``done`` of ``total`` plants at time ``now``."""
        t0, d0 = self._start if self._start is not None else (now, done)
        frac = done / total if total else 1.0
        rate = (done - d0) / (now - t0) if now > t0 and done > d0 else None
        left = '' if rate is None else f', {rate:.1f} plants/s, {_clock((total - done) / rate)} left'
        return f'{frac * 100:3.0f}% {done}/{total} plants{left}'

    def __call__(self, done: int, total: int) -> None:
        """Report ``done`` of ``total`` plants."""
        now = self.clock()
        if self._start is None:
            self._start = (now, done)
        out = self._out()
        tty = self.tty if self.tty is not None else bool(getattr(out, 'isatty', lambda: False)())
        text = self.text(done, total, now)
        if tty:
            full = int(round(self.width * (done / total if total else 1.0)))
            out.write(f'\r[{"#" * full}{"." * (self.width - full)}] {text}\033[K')
            self._drawn = True
        elif done >= total or now - self._last >= self.interval:
            out.write(f'progress: {text}\n')
            self._last = now
        out.flush()

    def close(self) -> None:
        """End the bar's line (nothing for plain lines)."""
        if self._drawn:
            self._out().write('\n')
            self._out().flush()
            self._drawn = False
