"""Performance metrics of a closed-loop run, the same for an offline run and a recorded bag.

Everything is computed by one function, :func:`compute_metrics`, from a :class:`RunSeries`
of plain arrays. :func:`metrics_from_result` (an offline :class:`~arc_servo.sim.simulate.SimResult`)
and :func:`metrics_from_bag` (a bag read back with :func:`~arc_servo.bag.read_bag`) only
build that series, so a run and its bag give identical numbers.

The steady-state window is t ≥ ``run.transient`` of the configuration; the output says
which window was used. Non-finite results (a diverged run, a NaN envelope) are ``None``
so the dict stays valid JSON.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import numpy as np

from ..bag.metadata import WALL_TIME_KEY
from ..contract import TOPIC_COMMAND, TOPIC_DESIRED, TOPIC_DIAGNOSTICS, TOPIC_STATE, TOPIC_TRUTH
from ..errors import ArcServoError, BagError
from ..model.backlash import gap_mask
from ..model.bounds import midpoint_d_c, theta_true
from ..model.divergence import DivergenceRule
from ..scenario import DEFAULT_TRANSIENT, parse_bounds
from ..sim.result_bag import divergence_from_custom_data

if TYPE_CHECKING:
    from ..bag import BagData
    from ..sim.simulate import SimResult

__all__ = [
    'BOUND_TOL', 'GAP_TOL', 'METRIC_KEYS', 'RunSeries', 'compute_metrics', 'divergence', 'envelope_outside',
    'format_inside', 'in_gap', 'mb_range',
    'metrics_from_bag', 'metrics_from_result', 'outcome_notes', 'paper_envelope', 'series_from_bag',
    'series_from_result', 'theta_at_bound', 'theta_true_from_config', 'transient',
]


GAP_TOL = 1e-12
"""Tolerance of the 'strictly inside the gap' test, as in :meth:`arc_servo.model.plant.Plant.in_gap`."""

METRIC_KEYS = (
    'window', 'samples', 'samples_window', 'duration', 'period', 'robust',
    'e_max_abs', 'e_rms', 'u_max_abs', 'u_max_abs_window', 'du_rms_window', 's_max_abs_window',
    'envelope_frac_inside', 'envelope_frac_inside_window',
    'paper19_epsilon', 'paper19_frac_inside', 'paper19_frac_inside_window',
    'envelope_violated', 'gap_fraction', 'u_limited_fraction', 'theta_at_bound_fraction',
    'theta_at_bound_fractions', 'theta_final', 'theta_true', 'diverged', 'diverged_at', 'diverged_reason',
    'divergence_start', 'wall_time', 'real_time_factor',
)
"""Keys of the dict :func:`compute_metrics` returns (documented in its docstring)."""

BOUND_TOL = 1e-12
"""Relative tolerance of 'ϑ̂_i sits at a bound of Ω' (the projection clips to the bound exactly)."""


@dataclass
class RunSeries:
    """Plain arrays of one run, one row per control sample.

    Attributes:
        config: Normalised scenario (:meth:`~arc_servo.scenario.Scenario.to_dict`).
        t: Sample times (K,).
        y: Output x1 (K,).
        yd: Reference y_d (K,).
        u: Command (K,).
        s: Sliding variable (10) (K,).
        envelope: Controller's Theorem-1 bound on |s| (K,) (NaN: none promised).
        theta: Estimates used for u (K, p + 2).
        x: Full state (K, n), for plots only; may be ``None``.
        u_applied: Input the plant applied (truth), or ``None``.
        w: Backlash output (truth), or ``None``.
        theta_true: True ϑ of (12), or ``None``.
        wall_time: Seconds the run took, or ``None``.
        eps_eff: ε with which (17) held per sample (K,), or ``None`` (a bag recorded before
            the diagnostics had the field).
        extra: ``diverged_at`` / ``diverged_reason`` when the producer knows them (an
            offline run, a bag of one); otherwise :func:`divergence` finds them in the data.
        start: ``(t, x)`` of the plant side's first reported state when the record has no
            simulator truth (a hardware drive starts wherever it was, not at ``plant.x0``):
            the divergence rule's e(0) (:meth:`~arc_servo.model.divergence.DivergenceRule.from_config`).
            None: ``plant.x0``.
    """

    config: Mapping[str, Any]
    t: np.ndarray
    y: np.ndarray
    yd: np.ndarray
    u: np.ndarray
    s: np.ndarray
    envelope: np.ndarray
    theta: np.ndarray
    x: np.ndarray | None = None
    u_applied: np.ndarray | None = None
    w: np.ndarray | None = None
    theta_true: Sequence[float] | None = None
    wall_time: float | None = None
    eps_eff: np.ndarray | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    start: tuple[float, tuple[float, ...]] | None = None

    @property
    def window(self) -> np.ndarray:
        """Boolean mask of the steady-state window t ≥ run.transient."""
        return self.t >= transient(self.config)

    @property
    def has_truth(self) -> bool:
        """Whether the plant truth (w, u_applied) is available."""
        return self.w is not None and self.u_applied is not None


def transient(config: Mapping[str, Any]) -> float:
    """Start of the metrics window (``run.transient``, default 2 s as in the scenario loader)."""
    return float(config.get('run', {}).get('transient', DEFAULT_TRANSIENT))


def theta_true_from_config(config: Mapping[str, Any]) -> tuple[float, ...]:
    """True ϑ of (12) from the plant section, with d_c of the midpoint split (bounds.midpoint_d_c).

    Args:
        config: Normalised scenario.

    Returns:
        [1/(mb), a_1/(mb), …, a_p/(mb), d_c/(mb)].
    """
    pl = config['plant']
    bl = pl['backlash']
    a, b, m = tuple(pl['a']), pl['b'], bl['m']
    return theta_true(a, b, m, midpoint_d_c(b, m, bl['B_r'], bl['B_l']))


def mb_range(config: Mapping[str, Any]) -> tuple[float, float]:
    """[(mb)_min, (mb)_max] of Assumptions 1 and 4 (m, b > 0, so the endpoint products)."""
    bd = config['bounds']
    return bd['m_min'] * bd['b_min'], bd['m_max'] * bd['b_max']


def paper_envelope(t: np.ndarray, s0: float, k_s1: float, epsilon: float,
                   mb: tuple[float, float]) -> np.ndarray:
    """Theorem 1's bound (19) on |s| with a constant ε, conservative over the unknown mb.

    s²(t) ≤ ε/k + (s(0)² − ε/k) e^{−2 mb k t}; the right side is monotone in mb, so the
    larger of its values at (mb)_min and (mb)_max bounds it for every mb in the box.

    Args:
        t: Times (s); the bound starts at t[0].
        s0: s at t[0].
        k_s1: Gain k_s1.
        epsilon: ε of (17).
        mb: ((mb)_min, (mb)_max).

    Returns:
        The bound on |s| at each t.
    """
    tau = np.asarray(t, dtype=float) - (t[0] if len(t) else 0.0)
    target = epsilon / k_s1
    env2 = np.maximum.reduce([target + (s0 * s0 - target) * np.exp(-2.0 * m * k_s1 * tau) for m in mb])
    return np.sqrt(env2)


def in_gap(u: np.ndarray, w: np.ndarray, backlash: Mapping[str, float], tol: float = GAP_TOL) -> np.ndarray:
    """Whether w lies strictly between the lines m(u − B_r) and m(u − B_l) of (2).

    Args:
        u: Applied input.
        w: Backlash output.
        backlash: ``{'m', 'B_r', 'B_l'}`` (plant truth).
        tol: Tolerance.

    Returns:
        Boolean array.
    """
    return gap_mask(w, u, backlash['m'], backlash['B_r'], backlash['B_l'], tol)


def _num(v: Any) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def _max_abs(a: np.ndarray) -> float | None:
    if a.size == 0:
        return None
    with np.errstate(invalid='ignore', over='ignore'):
        return _num(np.max(np.abs(a)))


def _rms(a: np.ndarray) -> float | None:
    if a.size == 0:
        return None
    with np.errstate(invalid='ignore', over='ignore'):
        return _num(np.sqrt(np.mean(a * a)))


def _frac(mask: np.ndarray) -> float | None:
    return float(np.mean(mask)) if mask.size else None


def _inside(s: np.ndarray, env: np.ndarray) -> np.ndarray | None:
    """|s| ≤ envelope per sample, or None if no envelope is given (all NaN)."""
    if env.size == 0 or np.all(np.isnan(env)):
        return None
    with np.errstate(invalid='ignore'):
        return np.abs(s) <= env   # NaN |s| or NaN envelope counts as outside


def divergence(run: RunSeries) -> tuple[float | None, str | None]:
    """When and why the run diverged, by the rule of :mod:`arc_servo.model.divergence`.

    The configuration's :class:`~arc_servo.model.divergence.DivergenceRule` applied to the
    data (|e|, |x| beyond ``run.diverged_*``, u at the actuator limit too long, non-finite or
    absurd values), or the producer's word (``run.extra['diverged_at']``: the simulator also
    stops on a sample it could not compute, which leaves no trace in the data), whichever
    comes first.

    Args:
        run: The run.

    Returns:
        (t of the first diverged sample, reason), or (None, None).
    """
    x = run.x if run.x is not None else run.y[:, None]
    return DivergenceRule.from_config(run.config, run.start).verdict(
        run.t, run.y - run.yd, x, run.u, (run.extra.get('diverged_at'), run.extra.get('diverged_reason')))


def theta_at_bound(run: RunSeries) -> np.ndarray | None:
    """Per sample and estimate, whether ϑ̂_i sits on a bound of Ω (to :data:`BOUND_TOL`) or beyond it.

    The ARC's projection (9) never leaves Ω; the estimates a baseline maps to ϑ may.

    Args:
        run: The run (Ω from its configuration's ``bounds``).

    Returns:
        (K, p + 2) booleans, or None if the configuration's bounds cannot be read or the
        estimates are not the ARC's (all NaN: the PID baseline).
    """
    if run.theta.size == 0 or np.all(np.isnan(run.theta)):
        return None
    try:
        bounds = parse_bounds(run.config['bounds'], run.theta.shape[1] - 2)
    except (ArcServoError, KeyError, TypeError):
        return None
    box = bounds.theta_bounds()
    cols = []
    for i, iv in enumerate(box):
        th = run.theta[:, i]
        tol_lo, tol_hi = BOUND_TOL * max(1.0, abs(iv.lo)), BOUND_TOL * max(1.0, abs(iv.hi))
        cols.append((th <= iv.lo + tol_lo) | (th >= iv.hi - tol_hi))
    return np.column_stack(cols)


def envelope_outside(m: Mapping[str, Any]) -> int | None:
    """How many samples lie above the controller's Theorem-1 envelope (None without one).

    Counted from ``samples`` and ``envelope_frac_inside`` (a mean over exactly those samples,
    so the count is exact): a fraction printed to three digits says 1.000, or 100 %, for a run
    with one sample outside in a few thousand, next to the word VIOLATED.

    Args:
        m: Output of :func:`compute_metrics`.

    Returns:
        The number of samples outside, or None if the run has no envelope.
    """
    frac, n = m.get('envelope_frac_inside'), m.get('samples')
    if frac is None or not n:
        return None
    return int(n) - round(float(frac) * int(n))


def format_inside(frac: float) -> str:
    """A fraction of samples inside a bound, to three decimals rounded down.

    Rounded down so that a run with samples outside never reads 1.000 (one sample in 4,868
    would round to it).

    Args:
        frac: The fraction, 0-1.

    Returns:
        For example ``'0.999'``.
    """
    return f'{math.floor(frac * 1000 + 1e-9) / 1000:.3f}'


def outcome_notes(m: Mapping[str, Any]) -> list[str]:
    """What a reader must not miss about a run, from its metrics: divergence, saturation, a violated envelope.

    One wording for the summary lines of the CLI and the notes on the figures. (How often
    ϑ̂ sits at a bound of Ω is reported, not flagged: the projection (9) is meant to act.)

    Args:
        m: Output of :func:`compute_metrics`.

    Returns:
        Short notes such as ``'DIVERGED at t = 0.357 s: |e| = 25.3 > run.diverged_e_max = 21'``,
        ``'u saturated 98.8 % of the time (beyond safety.u_limit, clamped)'``,
        ``'ENVELOPE VIOLATED: |s| above its envelope in 2326 of 2500 samples (93 %)'``; empty for
        a clean run.
    """
    def pct(v: float) -> str:
        return f'{100 * v:.3g} %'

    notes = []
    if m.get('diverged'):
        why = m.get('diverged_reason')
        notes.append(f"DIVERGED at t = {m['diverged_at']:g} s" + (f': {why}' if why else ''))
    if m.get('u_limited_fraction'):
        notes.append(f"u saturated {pct(m['u_limited_fraction'])} of the time (beyond safety.u_limit, clamped)")
    if m.get('envelope_violated'):
        out, n = envelope_outside(m), m['samples']
        notes.append(f'ENVELOPE VIOLATED: |s| above its envelope in {out} of {n} samples ({pct(out / n)})')
    return notes


def compute_metrics(run: RunSeries) -> dict[str, Any]:
    """Compute the metrics of one run (the single implementation behind both adapters).

    Keys (see :data:`METRIC_KEYS`); "window" quantities use t ≥ ``run.transient``:

    - ``window``: ``{'rule', 't_start', 't_end'}`` of the samples used (t values ``None``
      when the window is empty); ``samples``, ``samples_window``: sample counts;
      ``duration``: samples × T; ``period``: T; ``robust``: the u_s2 variant.
    - ``e_max_abs``, ``e_rms``: max |e| and RMS e of e = x1 − y_d in the window.
    - ``u_max_abs`` (all samples), ``u_max_abs_window``; ``du_rms_window``: chatter, the RMS
      of the successive differences u_k − u_{k−1} inside the window.
    - ``s_max_abs_window``: max |s| in the window.
    - ``envelope_frac_inside[_window]``: fraction of samples with |s| ≤ the controller's
      reported Theorem-1 envelope (``None`` if it reports none, e.g. ``robust: none``).
    - ``paper19_epsilon``, ``paper19_frac_inside[_window]``: the same against (19) with the
      configured ε (the paper's 0.01), s(0) of the first sample and both ends of the mb box.
    - ``gap_fraction``: fraction of samples with w strictly inside the backlash gap (needs
      the plant truth; ``None`` without it).
    - ``u_limited_fraction``: fraction of commands beyond the actuator limit
      ``safety.u_limit`` (clamped by the plant side; ``None`` if the configuration has no
      ``safety`` section).
    - ``envelope_violated``: whether any sample lies outside the controller's envelope
      (``None`` without one): Theorem 1's bound did not hold for this run.
    - ``theta_at_bound_fraction``: fraction of samples with at least one ϑ̂_i on a bound of
      Ω; ``theta_at_bound_fractions``: the same per estimate (``None`` without ARC estimates).
    - ``theta_final``: last ϑ̂; ``theta_true``: true ϑ when known, else ``None``.
    - ``diverged`` (bool), ``diverged_at`` (t of the first diverged sample, or ``None``),
      ``diverged_reason``: see :func:`divergence`; ``divergence_start``: ``{'t', 'x'}`` of
      the measured state the rule's bounds start from (``run.start``), ``None`` when they
      start from ``plant.x0``.
    - ``wall_time``, ``real_time_factor`` (duration / wall time): ``None`` when unknown.

    Args:
        run: The run's arrays and configuration.

    Returns:
        JSON-serialisable dict.

    Raises:
        BagError: Arrays of different lengths.
    """
    cfg = run.config
    K = len(run.t)
    for name in ('y', 'yd', 'u', 's', 'envelope', 'theta'):
        if len(getattr(run, name)) != K:
            raise BagError(f'metrics: {name} has {len(getattr(run, name))} samples, t has {K}')
    if run.eps_eff is not None and len(run.eps_eff) != K:
        raise BagError(f'metrics: eps_eff has {len(run.eps_eff)} samples, t has {K}')
    ct = cfg['controller']
    T = float(ct['period'])
    t0 = transient(cfg)
    win = run.window
    tw = run.t[win]
    e = run.y - run.yd
    u, s = run.u, run.s
    uw = u[win]
    inside = _inside(s, run.envelope)
    eps = float(ct['epsilon'])
    paper = paper_envelope(run.t, float(s[0]), float(ct['k_s1']), eps, mb_range(cfg)) if K else run.t
    inside19 = _inside(s, paper)
    at_bound = theta_at_bound(run) if K else None
    diverged_at, diverged_reason = divergence(run)
    gap = None
    if run.has_truth:
        assert run.u_applied is not None and run.w is not None
        gap = _frac(in_gap(run.u_applied, run.w, cfg['plant']['backlash']))
    duration = K * T
    wall = run.wall_time
    return {
        'window': {'rule': f't >= run.transient = {t0:g} s',
                   't_start': float(tw[0]) if tw.size else None,
                   't_end': float(tw[-1]) if tw.size else None},
        'samples': K,
        'samples_window': int(np.count_nonzero(win)),
        'duration': duration,
        'period': T,
        'robust': ct.get('robust'),
        'e_max_abs': _max_abs(e[win]),
        'e_rms': _rms(e[win]),
        'u_max_abs': _max_abs(u),
        'u_max_abs_window': _max_abs(uw),
        'du_rms_window': _rms(np.diff(uw)) if uw.size > 1 else None,
        's_max_abs_window': _max_abs(s[win]),
        'envelope_frac_inside': None if inside is None else _frac(inside),
        'envelope_frac_inside_window': None if inside is None else _frac(inside[win]),
        'paper19_epsilon': eps,
        'paper19_frac_inside': None if inside19 is None else _frac(inside19),
        'paper19_frac_inside_window': None if inside19 is None else _frac(inside19[win]),
        'envelope_violated': None if inside is None else bool(not np.all(inside)),
        'gap_fraction': gap,
        'u_limited_fraction': (_frac(np.abs(u) > float(cfg['safety']['u_limit'])) if 'safety' in cfg and K
                               else None),
        'theta_at_bound_fraction': None if at_bound is None else _frac(at_bound.any(axis=1)),
        'theta_at_bound_fractions': None if at_bound is None else [float(v) for v in at_bound.mean(axis=0)],
        'theta_final': [_num(v) for v in run.theta[-1]] if K else None,
        'theta_true': None if run.theta_true is None else [float(v) for v in run.theta_true],
        'diverged': diverged_at is not None,
        'diverged_at': diverged_at,
        'diverged_reason': diverged_reason,
        'divergence_start': None if run.start is None else {'t': run.start[0], 'x': list(run.start[1])},
        'wall_time': None if wall is None else float(wall),
        'real_time_factor': duration / wall if wall else None,
    }


def series_from_result(res: SimResult) -> RunSeries:
    """Arrays of an offline single-plant run.

    Args:
        res: Result of :func:`~arc_servo.sim.simulate.simulate`.

    Returns:
        The run series (truth included).

    Raises:
        BagError: A batch result (one series per plant is needed).
    """
    if res.x.ndim != 2:
        raise BagError('metrics need a single-plant result, not a batch')
    cfg = res.scenario.to_dict()
    th_true = res.extra.get('theta_true')
    return RunSeries(cfg, res.t, res.x[:, 0], res.xd[:, 0], res.u, res.s, res.envelope, res.theta,
                     x=res.x, u_applied=res.u_applied, w=res.w,
                     theta_true=theta_true_from_config(cfg) if th_true is None else th_true,
                     wall_time=res.wall_time, eps_eff=res.eps_eff,
                     extra={'diverged_at': res.extra.get('diverged_at'),
                            'diverged_reason': res.extra.get('diverged_reason')})


def _aligned(t: np.ndarray, series_t: np.ndarray, topic: str) -> np.ndarray | slice:
    """Row indices of ``series_t`` matching each t (exact match to 1 ns), or a full slice."""
    if len(series_t) == len(t) and np.array_equal(series_t, t):
        return slice(None)
    idx = np.searchsorted(series_t, t)
    idx = np.minimum(idx, len(series_t) - 1)
    ok = np.abs(series_t[idx] - t) <= 1e-9
    if len(series_t) == 0 or not ok.all():
        raise BagError(f'{topic}: no sample at t={t[~ok][0] if len(series_t) else t[0]:.9g} '
                       'of the state topic')
    return idx


def _matches(t: np.ndarray, other: np.ndarray) -> np.ndarray:
    """Which entries of ``t`` occur in the sorted ``other`` (to 1 ns)."""
    if len(other) == 0:
        return np.zeros(len(t), dtype=bool)
    idx = np.minimum(np.searchsorted(other, t - 1e-9), len(other) - 1)
    return np.abs(other[idx] - t) <= 1e-9


def series_from_bag(bag: BagData) -> RunSeries:
    """Arrays of a recorded run, aligned on the ``t`` field of ``/servo/state``.

    Args:
        bag: Bag read with :func:`~arc_servo.bag.read_bag`.

    Returns:
        The run series; truth fields only if ``/servo/plant/truth`` is in the bag.

    Raises:
        BagError: No configuration in custom_data, a required topic is missing, or the
            topics do not share the state's sample times.
    """
    if bag.config is None:
        raise BagError(f'{bag.path}: no run configuration in custom_data, cannot compute metrics')
    cfg = bag.config
    try:
        st, de, di = (bag[x].sorted_by('t') for x in (TOPIC_STATE, TOPIC_DESIRED, TOPIC_DIAGNOSTICS))
        co = bag[TOPIC_COMMAND].sorted_by('t_state')
    except KeyError as exc:
        raise BagError(f'{bag.path}: {exc.args[0]}') from None
    q = len(cfg['controller']['theta0'])
    n = int(cfg['plant']['order'])
    # A realtime run may have state samples the controller never answered (before the
    # first reference, or lost): keep the samples that have a command and diagnostics.
    keep = (_matches(st['t'], co['t_state']) & _matches(st['t'], di['t']))
    has_truth = TOPIC_TRUTH in bag.topics and len(bag.topics[TOPIC_TRUTH]) > 0
    tr = bag[TOPIC_TRUTH].sorted_by('t') if has_truth else None
    if tr is not None:
        keep &= _matches(st['t'], tr['t'])
    if not keep.any():
        raise BagError(f'{bag.path}: no state sample has a command, diagnostics and truth sample')
    t = st['t'][keep]
    i_co = _aligned(t, co['t_state'], TOPIC_COMMAND)   # u computed from the state at t_state
    i_di = _aligned(t, di['t'], TOPIC_DIAGNOSTICS)
    # The reference lies on its own grid; where state times fall between grid points
    # (realtime), interpolate as the controller does.
    yd = de['yd'][_aligned(t, de['t'], TOPIC_DESIRED)] if _matches(t, de['t']).all() \
        else np.interp(t, de['t'], de['yd'])
    theta = np.column_stack([di[f'theta{i}'][i_di] for i in range(1, q + 1)])
    x = np.column_stack([st[f'x{i}'][keep] for i in range(1, n + 1)])
    u_app = w = th_true = None
    if tr is not None:
        i_tr = _aligned(t, tr['t'], TOPIC_TRUTH)
        u_app, w = tr['u_applied'][i_tr], tr['w'][i_tr]
        th_true = theta_true_from_config(cfg)
    wall = bag.custom_data.get(WALL_TIME_KEY)
    # read by name: bags recorded before the diagnostics carried eps_eff have no such field
    eps_eff = di['eps_eff'][i_di] if 'eps_eff' in di.fields else None
    # Without the simulator's truth the plant side is hardware (or a stand-in for it): it
    # started wherever it was, so the divergence rule starts from its first reported state
    # (the first finite one: NaN bounds would let every sample pass).
    start = None
    if tr is None:
        xs = np.column_stack([st[f'x{i}'] for i in range(1, n + 1)])
        finite = np.flatnonzero(np.isfinite(xs).all(axis=1) & np.isfinite(st['t']))
        if finite.size:
            k = int(finite[0])
            start = (float(st['t'][k]), tuple(float(v) for v in xs[k]))
    return RunSeries(cfg, t, st['x1'][keep], yd, co['u'][i_co], di['s'][i_di],
                     di['envelope'][i_di], theta, x=x, u_applied=u_app, w=w, theta_true=th_true,
                     wall_time=None if wall is None else float(wall), eps_eff=eps_eff,
                     extra=divergence_from_custom_data(bag.custom_data), start=start)


def metrics_from_result(res: SimResult) -> dict[str, Any]:
    """Metrics of an offline run (see :func:`compute_metrics`)."""
    return compute_metrics(series_from_result(res))


def metrics_from_bag(bag: BagData) -> dict[str, Any]:
    """Metrics of a recorded run (see :func:`compute_metrics`).

    Raises:
        BagError: See :func:`series_from_bag`.
    """
    return compute_metrics(series_from_bag(bag))
