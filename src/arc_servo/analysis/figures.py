"""Figures of a run: the paper's Figs. 2–4 and the quantities its theorems speak about.

One function draws everything from a :class:`~arc_servo.analysis.metrics.RunSeries`
(:func:`plot_series`); :func:`write_figures` accepts a bag (:class:`~arc_servo.bag.BagData`,
so the node graph's recordings are drawn the same way), an offline
:class:`~arc_servo.sim.simulate.SimResult`, or a series. Files (PNG, stable names):

- ``fig2_tracking.png``: y and y_d against t (paper Fig. 2).
- ``fig3_error.png``: tracking error e = y − y_d (Fig. 3).
- ``fig4_control.png``: u (Fig. 4), and a zoom on the metrics window, since the initial
  transient is two orders of magnitude larger.
- ``s_envelope.png``: |s| against the controller's Theorem-1 envelope (with ε_eff) and
  against (19) with the configured ε, log scale.
- ``theta.png``: one panel per ϑ̂_i on its own y scale (a box Ω many times wider than the
  estimate's motion would flatten it), its bounds of Ω (bounds.ParameterBounds.theta_bounds)
  dotted where they fall in view and written in the panel with the fraction of time ϑ̂_i
  sat on one, ϑ_true dashed when known.
- ``backlash_loop.png``: w against u with the lines m(u − B_r), m(u − B_l) of (2); needs
  the plant truth and is skipped without it.

A run that diverged, saturated the actuator or left its envelope carries the notes of
:func:`~arc_servo.analysis.metrics.outcome_notes` in red above every figure; a panel of the
metrics window that has no samples (a run that ended early) says so instead of staying empty.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping, Union

import numpy as np

from ..bag import BagData
from ..scenario import load_scenario
from .metrics import (
    RunSeries,
    compute_metrics,
    mb_range,
    outcome_notes,
    paper_envelope,
    series_from_bag,
    series_from_result,
    theta_at_bound,
    transient,
)
from .plotting import pyplot

if TYPE_CHECKING:
    from ..sim.simulate import SimResult

__all__ = ['FIGURE_NAMES', 'plot_series', 'write_figures']

FIGURE_NAMES = ('fig2_tracking.png', 'fig3_error.png', 'fig4_control.png', 's_envelope.png',
                'theta.png', 'backlash_loop.png')
"""File names, in the order written."""

_DPI = 110


def _save(plt: Any, fig: Any, path: Path, out: list[Path], note: str = '') -> None:
    if note:      # what must not be missed (divergence, saturation, violation), above the plot
        fig.suptitle(note, color='crimson', fontsize=9, fontweight='bold')
    fig.tight_layout()
    fig.savefig(path, dpi=_DPI)
    plt.close(fig)
    out.append(path)


def _no_window(ax: Any, t: np.ndarray, t0: float) -> None:
    """Say why a panel of the metrics window is empty (the record ends before t0)."""
    end = f'the record ends at t = {t[-1]:g} s' if len(t) else 'no samples'
    ax.text(0.5, 0.5, f'no samples with t ≥ {t0:g} s: {end}', transform=ax.transAxes,
            ha='center', va='center', color='crimson')


def _run_and_window(plt: Any, t: np.ndarray, values: np.ndarray, win: np.ndarray, t0: float,
                    labels: tuple[str, str], window_label: str, *, sharex: bool) -> Any:
    """A figure of two panels: ``values`` over the whole run, then over the metrics window (t ≥ t0).

    Args:
        plt: The pyplot module.
        t: Sample times.
        values: One value a sample.
        win: Mask of the samples in the metrics window.
        t0: Start of the window.
        labels: y label and title of the upper panel.
        window_label: y label of the lower panel.
        sharex: Whether the panels share the t axis.

    Returns:
        The figure, not yet saved.
    """
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 5), sharex=sharex)
    a1.plot(t, values, 'b-', lw=0.8)
    a1.set(ylabel=labels[0], title=labels[1])
    a2.plot(t[win], values[win], 'b-', lw=0.8)
    a2.set(xlabel='t (s)', ylabel=window_label)
    if not win.any():
        _no_window(a2, t, t0)
    for a in (a1, a2):
        a.grid(alpha=0.3)
    return fig


def _own_scale(ax: Any, values: np.ndarray, lo: float, hi: float, truth: float | None) -> None:
    """y limits of a ϑ̂ panel: the estimate (and ϑ_true), padded; Ω's bounds only if close by."""
    v = values[np.isfinite(values)]
    if not v.size:
        return
    a, b = float(v.min()), float(v.max())
    if truth is not None:
        a, b = min(a, truth), max(b, truth)
    pad = 0.08 * (b - a) if b > a else 0.05 * max(abs(a), 1e-3)
    ax.set_ylim(a - pad, b + pad)
    ax.text(0.01, 0.95, f'Ω = [{lo:.4g}, {hi:.4g}]', transform=ax.transAxes, fontsize=7, va='top',
            bbox={'facecolor': 'white', 'alpha': 0.8, 'edgecolor': 'none'})


def plot_series(run: RunSeries, outdir: Path | str, *, metrics: Mapping[str, Any] | None = None) -> list[Path]:
    """Draw all figures of one run into ``outdir``.

    Args:
        run: The run's arrays and configuration.
        outdir: Directory (created if missing).
        metrics: The run's :func:`~arc_servo.analysis.metrics.compute_metrics` (computed here
            if not given), for the notes above the figures.

    Returns:
        Paths of the files written (the backlash loop only with plant truth).
    """
    plt = pyplot()
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    cfg = run.config
    name = cfg.get('name', '')
    t, win, t0 = run.t, run.window, transient(cfg)
    out: list[Path] = []
    note = '\n'.join(outcome_notes(compute_metrics(run) if metrics is None else metrics))

    fig, ax = plt.subplots(figsize=(8, 3.5))
    ax.plot(t, run.yd, 'r--', lw=1.2, label='$y_d$')
    ax.plot(t, run.y, 'b-', lw=0.9, label='$y = x_1$')
    ax.set(xlabel='t (s)', ylabel='position', title=f'Fig. 2: tracking ({name})')
    ax.legend(loc='upper right')
    ax.grid(alpha=0.3)
    _save(plt, fig, outdir / FIGURE_NAMES[0], out, note)

    fig = _run_and_window(plt, t, run.y - run.yd, win, t0, ('e = y − y_d', 'Fig. 3: tracking error'),
                          f'e, t ≥ {t0:g} s', sharex=True)
    _save(plt, fig, outdir / FIGURE_NAMES[1], out, note)

    fig = _run_and_window(plt, t, run.u, win, t0, ('u', 'Fig. 4: control signal u(t)'),
                          f'u, t ≥ {t0:g} s (zoom)', sharex=False)
    _save(plt, fig, outdir / FIGURE_NAMES[2], out, note)

    ct = cfg['controller']
    fig, ax = plt.subplots(figsize=(8, 4))
    with np.errstate(divide='ignore', invalid='ignore'):
        ax.semilogy(t, np.abs(run.s), 'b-', lw=0.7, label='|s|')
        if not np.all(np.isnan(run.envelope)):
            ax.semilogy(t, run.envelope, 'g-', lw=1.2, label='envelope reported (19) with ε_eff')
        if len(t):
            pe = paper_envelope(t, float(run.s[0]), float(ct['k_s1']), float(ct['epsilon']), mb_range(cfg))
            ax.semilogy(t, pe, 'r--', lw=1.2, label=f'(19) with ε = {ct["epsilon"]:g}')
    ax.set(xlabel='t (s)', ylabel='|s|', title='s(t) and the Theorem-1 envelope (19)')
    ax.legend(loc='upper right')
    ax.grid(alpha=0.3, which='both')
    _save(plt, fig, outdir / FIGURE_NAMES[3], out, note)

    box = load_scenario(cfg).bounds.theta_bounds()
    q = run.theta.shape[1]
    labels = ['1/(mb)', *(f'a{i}/(mb)' for i in range(1, q - 1)), 'd_c/(mb)']
    at_bound = theta_at_bound(run)
    fig, axes = plt.subplots(q, 1, figsize=(8, 1.9 * q + 0.6), sharex=True, squeeze=False)
    for i, ax in enumerate(axes[:, 0]):
        truth = None if run.theta_true is None else float(run.theta_true[i])
        ax.plot(t, run.theta[:, i], 'b-', lw=1.0, label='ϑ̂')
        ax.axhline(box[i].lo, color='k', lw=0.8, ls=':')
        ax.axhline(box[i].hi, color='k', lw=0.8, ls=':', label='bound of Ω')
        if truth is not None:
            ax.axhline(truth, color='r', lw=1.0, ls='--', label='ϑ true')
        _own_scale(ax, run.theta[:, i], box[i].lo, box[i].hi, truth)
        if at_bound is not None and at_bound[:, i].any():
            ax.text(0.99, 0.05, f'at a bound {100 * at_bound[:, i].mean():.3g} % of the time',
                    transform=ax.transAxes, fontsize=7, ha='right', va='bottom', color='crimson',
                    bbox={'facecolor': 'white', 'alpha': 0.8, 'edgecolor': 'none'})
        ax.set_ylabel(f'ϑ{i + 1} = {labels[i]}', fontsize=8)
        ax.grid(alpha=0.3)
    axes[0, 0].set_title('Parameter estimates, each on its own scale, inside Ω (projection (9))')
    axes[0, 0].legend(loc='upper right', fontsize=7, ncol=3)
    axes[-1, 0].set_xlabel('t (s)')
    _save(plt, fig, outdir / FIGURE_NAMES[4], out, note)

    if run.has_truth:
        assert run.u_applied is not None and run.w is not None
        bl = cfg['plant']['backlash']
        fig, axes = plt.subplots(1, 2, figsize=(10, 4))
        for ax, mask, title in ((axes[0], slice(None), 'all samples'),
                                (axes[1], win, f't ≥ {t0:g} s')):
            u, w = run.u_applied[mask], run.w[mask]
            if not len(u):
                _no_window(ax, t, t0)
                continue
            lo, hi = float(np.nanmin(u)), float(np.nanmax(u))
            pad = 0.1 * (hi - lo) + 0.1
            uu = np.array([lo - pad, hi + pad])
            ax.plot(uu, bl['m'] * (uu - bl['B_r']), 'r--', lw=1.0, label='m(u − B_r)')
            ax.plot(uu, bl['m'] * (uu - bl['B_l']), 'g--', lw=1.0, label='m(u − B_l)')
            ax.plot(u, w, 'b-', lw=0.6, label='w')
            ax.set(xlabel='u', ylabel='w', title=f'Backlash loop (2), {title}')
            ax.grid(alpha=0.3)
            ax.legend(loc='upper left', fontsize=8)
        _save(plt, fig, outdir / FIGURE_NAMES[5], out, note)
    return out


def write_figures(data: Union[BagData, SimResult, RunSeries], outdir: Path | str) -> list[Path]:
    """Draw the figures of a bag, an offline run or a run series.

    Args:
        data: :class:`~arc_servo.bag.BagData`, :class:`~arc_servo.sim.simulate.SimResult` or
            :class:`~arc_servo.analysis.metrics.RunSeries`.
        outdir: Directory (created if missing).

    Returns:
        Paths of the files written.

    Raises:
        BagError: A bag without configuration or required topics (see
            :func:`~arc_servo.analysis.metrics.series_from_bag`), or a batch result.
    """
    if isinstance(data, RunSeries):
        run = data
    elif isinstance(data, BagData):
        run = series_from_bag(data)
    else:
        run = series_from_result(data)
    return plot_series(run, outdir)
