"""Figures of a run: the paper's Figs. 2–4 and the quantities its theorems speak about.

One function draws everything from a :class:`~arc_servo.metrics.RunSeries`
(:func:`plot_series`); :func:`write_figures` accepts a bag (:class:`~arc_servo.bag.BagData`,
so the node graph's recordings are drawn the same way), an offline
:class:`~arc_servo.simulate.SimResult`, or a series. Files (PNG, stable names):

- ``fig2_tracking.png``: y and y_d against t (paper Fig. 2).
- ``fig3_error.png``: tracking error e = y − y_d (Fig. 3).
- ``fig4_control.png``: u (Fig. 4), and a zoom on the metrics window, since the initial
  transient is two orders of magnitude larger.
- ``s_envelope.png``: |s| against the controller's Theorem-1 envelope (with ε_eff) and
  against (19) with the configured ε, log scale.
- ``theta.png``: each ϑ̂_i inside its box Ω (bounds.ParameterBounds.theta_bounds), ϑ_true
  dashed when known.
- ``backlash_loop.png``: w against u with the lines m(u − B_r), m(u − B_l) of (2); needs
  the plant truth and is skipped without it.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, Union

import numpy as np

from ..bag import BagData
from .metrics import RunSeries, mb_range, paper_envelope, series_from_bag, series_from_result, transient
from ..scenario import load_scenario

if TYPE_CHECKING:
    from ..sim.simulate import SimResult

FIGURE_NAMES = ('fig2_tracking.png', 'fig3_error.png', 'fig4_control.png', 's_envelope.png',
                'theta.png', 'backlash_loop.png')
"""File names, in the order written."""

_DPI = 110


def _pyplot() -> Any:
    import matplotlib  # noqa: PLC0415 - keep matplotlib off the import path of the library

    matplotlib.use('Agg')   # files only; never needs a display
    import matplotlib.pyplot as plt  # noqa: PLC0415

    return plt


def _save(plt: Any, fig: Any, path: Path, out: list[Path]) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=_DPI)
    plt.close(fig)
    out.append(path)


def plot_series(run: RunSeries, outdir: Path | str) -> list[Path]:
    """Draw all figures of one run into ``outdir``.

    Args:
        run: The run's arrays and configuration.
        outdir: Directory (created if missing).

    Returns:
        Paths of the files written (the backlash loop only with plant truth).
    """
    plt = _pyplot()
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    cfg = run.config
    name = cfg.get('name', '')
    t, win, t0 = run.t, run.window, transient(cfg)
    e = run.y - run.yd
    out: list[Path] = []

    fig, ax = plt.subplots(figsize=(8, 3.5))
    ax.plot(t, run.yd, 'r--', lw=1.2, label='$y_d$')
    ax.plot(t, run.y, 'b-', lw=0.9, label='$y = x_1$')
    ax.set(xlabel='t (s)', ylabel='position', title=f'Fig. 2: tracking ({name})')
    ax.legend(loc='upper right')
    ax.grid(alpha=0.3)
    _save(plt, fig, outdir / FIGURE_NAMES[0], out)

    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    a1.plot(t, e, 'b-', lw=0.8)
    a1.set(ylabel='e = y − y_d', title='Fig. 3: tracking error')
    a2.plot(t[win], e[win], 'b-', lw=0.8)
    a2.set(xlabel='t (s)', ylabel=f'e, t ≥ {t0:g} s')
    for a in (a1, a2):
        a.grid(alpha=0.3)
    _save(plt, fig, outdir / FIGURE_NAMES[1], out)

    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 5))
    a1.plot(t, run.u, 'b-', lw=0.8)
    a1.set(ylabel='u', title='Fig. 4: control signal u(t)')
    a2.plot(t[win], run.u[win], 'b-', lw=0.8)
    a2.set(xlabel='t (s)', ylabel=f'u, t ≥ {t0:g} s (zoom)')
    for a in (a1, a2):
        a.grid(alpha=0.3)
    _save(plt, fig, outdir / FIGURE_NAMES[2], out)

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
    _save(plt, fig, outdir / FIGURE_NAMES[3], out)

    box = load_scenario(cfg).bounds.theta_bounds()
    q = run.theta.shape[1]
    labels = ['1/(mb)', *(f'a{i}/(mb)' for i in range(1, q - 1)), 'd_c/(mb)']
    fig, axes = plt.subplots(q, 1, figsize=(8, 1.9 * q + 0.6), sharex=True, squeeze=False)
    for i, ax in enumerate(axes[:, 0]):
        ax.plot(t, run.theta[:, i], 'b-', lw=1.0, label='ϑ̂')
        ax.axhline(box[i].lo, color='k', lw=0.8, ls=':')
        ax.axhline(box[i].hi, color='k', lw=0.8, ls=':', label='Ω')
        if run.theta_true is not None:
            ax.axhline(run.theta_true[i], color='r', lw=1.0, ls='--', label='ϑ true')
        ax.set_ylabel(f'ϑ{i + 1} = {labels[i]}', fontsize=8)
        ax.grid(alpha=0.3)
    axes[0, 0].set_title('Parameter estimates inside Ω (projection (9))')
    axes[0, 0].legend(loc='upper right', fontsize=7, ncol=3)
    axes[-1, 0].set_xlabel('t (s)')
    _save(plt, fig, outdir / FIGURE_NAMES[4], out)

    if run.has_truth:
        assert run.u_applied is not None and run.w is not None
        bl = cfg['plant']['backlash']
        fig, axes = plt.subplots(1, 2, figsize=(10, 4))
        for ax, mask, title in ((axes[0], slice(None), 'all samples'),
                                (axes[1], win, f't ≥ {t0:g} s')):
            u, w = run.u_applied[mask], run.w[mask]
            if not len(u):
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
        _save(plt, fig, outdir / FIGURE_NAMES[5], out)
    return out


def write_figures(data: Union[BagData, SimResult, RunSeries], outdir: Path | str) -> list[Path]:
    """Draw the figures of a bag, an offline run or a run series.

    Args:
        data: :class:`~arc_servo.bag.BagData`, :class:`~arc_servo.simulate.SimResult` or
            :class:`~arc_servo.metrics.RunSeries`.
        outdir: Directory (created if missing).

    Returns:
        Paths of the files written.

    Raises:
        BagError: A bag without configuration or required topics (see
            :func:`~arc_servo.metrics.series_from_bag`), or a batch result.
    """
    if isinstance(data, RunSeries):
        run = data
    elif isinstance(data, BagData):
        run = series_from_bag(data)
    else:
        run = series_from_result(data)
    return plot_series(run, outdir)
