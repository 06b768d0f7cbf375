"""Offline closed-loop simulation, for one plant or a batch of plants.

The loop is the one the node graph runs, sample by sample: at t_k = kT the controller
reads the state x(t_k) and the reference at t_k, computes u_k; the plant passes u_k
through the backlash and integrates over [t_k, t_{k+1}] with w held. A lockstep run of the
node graph follows the same order and therefore matches this simulator exactly.

:func:`simulate` runs one plant on Python floats; :func:`simulate_batch` runs N plants at
once on NumPy arrays. Both call :func:`run_loop`, so the control law, the backlash and the
integrator are the same code in either path.

Divergence (:mod:`arc_servo.model.divergence`). A run whose loop blows up (the literal (18)
at T = 1 ms, a bad gain) stops instead of raising once the next sample cannot be computed
(an arithmetic error or a math-domain ``ValueError`` on the float path, or a state or
command that is non-finite or larger than :data:`DIVERGENCE_LIMIT`; plant_sim and the
virtual drive stop by the same test). Whether and when it *diverged* is the scenario's
:class:`~arc_servo.model.divergence.DivergenceRule` applied to the record (|e|, |x| beyond
``run.diverged_*``, u at the actuator limit too long, or that stop), the same rule the
metrics apply to a bag of the run: ``res.extra['diverged_at']`` is the time of the first
diverged sample (``None`` if there was none) and ``res.extra['diverged_reason']`` says why.
:func:`simulate` records on after a bound is crossed and *truncates* the arrays only where it
stopped: they hold every sample that was computed, the first absurd one included when it
could be computed (so the blow-up is visible), and then ``len(res.t) < steps``.
:func:`simulate_batch` cannot stop for one plant, so it keeps the full length and fills each
diverged plant's samples after its first diverged sample with NaN; there ``diverged_at`` is an
(N,) array, NaN for the plants that did not diverge.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

from ..control.arc import ARCController
from ..control.factory import Controller, make_controller
from ..errors import ModelError
from ..limits import steps_error
from ..model.backlash import gap_mask, model_error
from ..model.bounds import midpoint_d_c, theta_true
from ..model.divergence import DIVERGENCE_ERRORS, DIVERGENCE_LIMIT, DivergenceRule, is_divergence
from ..model.ops import ARRAY, SCALAR, Ops
from ..model.plant import Plant
from ..model.safety import ActuatorGuard
from ..model.sensor import Sensor
from ..scenario import Scenario


@dataclass
class SimResult:
    """Sampled signals of a closed-loop run, one row per control period.

    Attributes:
        scenario: The scenario that was run.
        t: Sample times (K,).
        x: State at t (K, n) — or (K, n, N) for a batch.
        xd: Reference and derivatives at t (K, n + 1).
        u: Command (K,) [(K, N)].
        s, u_a, u_s1, u_s2, envelope, eps_eff: Controller diagnostics.
        theta: Estimates used for u (K, p + 2) [(K, p + 2, N)].
        w, d_b, Delta: Plant truth: backlash output, model error, disturbance.
        u_applied: The command that reached the backlash (u after the actuator limit of
            the ``safety`` section).
        in_gap: Whether w was inside the gap over the period.
        phi: Regressor φ of (12) used for u (K, p + 2) [(K, p + 2, N)].
        wall_time: Seconds the loop took.
        extra: ``diverged_at`` / ``diverged_reason`` (see the module docstring), and for a
            single run ``adapt_dt_clamped`` and ``theta_true``.
    """

    scenario: Scenario
    t: np.ndarray
    x: np.ndarray
    xd: np.ndarray
    u: np.ndarray
    s: np.ndarray
    u_a: np.ndarray
    u_s1: np.ndarray
    u_s2: np.ndarray
    theta: np.ndarray
    envelope: np.ndarray
    eps_eff: np.ndarray
    w: np.ndarray
    d_b: np.ndarray
    Delta: np.ndarray
    in_gap: np.ndarray
    u_applied: np.ndarray
    phi: np.ndarray = field(default_factory=lambda: np.empty((0, 0)))
    wall_time: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def error(self) -> np.ndarray:
        """Tracking error y − y_d."""
        return self.x[:, 0] - self.xd[:, 0]


_SIGNALS = ('u', 'u_applied', 's', 'u_a', 'u_s1', 'u_s2', 'envelope', 'eps_eff', 'w', 'd_b', 'Delta')


def available_memory() -> int | None:
    """Bytes of memory available to a new allocation (``MemAvailable`` of /proc/meminfo), or None if unknown."""
    try:
        with open('/proc/meminfo') as f:
            for line in f:
                if line.startswith('MemAvailable:'):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf('SC_AVPHYS_PAGES') * os.sysconf('SC_PAGE_SIZE')
    except (OSError, ValueError, AttributeError):
        return None


_USE_PER_RECORD = {(): 8, 'batch': 2}
"""Memory a run takes per byte of its record: a single run's is written as a bag (every message
held encoded until the bag closes), then metrics and figures copy it: 1.6 kB per sample of the
paper run in all, against 224 B of record, so 8; a batch is reduced, not written: 2."""


def _check_memory(steps: int, n: int, q: int, shape: tuple[int, ...]) -> None:
    """Refuse a record that cannot fit before allocating it.

    The record is what :func:`_allocate` makes (the signals, x, ϑ̂, φ, x_true, in_gap, x_d, t);
    what the run then needs is :data:`_USE_PER_RECORD` times that, and it must fit into the
    memory available now.

    Raises:
        ModelError: It would not fit, with the numbers.
    """
    per_plant = len(_SIGNALS) + 2 * n + 2 * q + 1
    record = 8 * steps * (per_plant * math.prod(shape) + n + 2)
    need = record * _USE_PER_RECORD[() if not shape else 'batch']
    avail = available_memory()
    if avail is not None and need > avail:
        raise ModelError(f'a run of {steps:.4g} samples'
                         + (f' x {math.prod(shape)} plants' if shape else '')
                         + f' needs ~{need / 2**30:.3g} GiB (its record and '
                         + ('what is reduced from it' if shape else 'its bag') + f'), more than the '
                         f'{avail / 2**30:.3g} GiB available: shorten run.duration'
                         + (' or draw fewer plants' if shape else ''))


def _allocate(steps: int, n: int, q: int, shape: tuple[int, ...], period: float) -> dict[str, np.ndarray]:
    _check_memory(steps, n, q, shape)
    rec = {k: np.empty((steps, *shape)) for k in _SIGNALS}
    rec['x'] = np.empty((steps, n, *shape))
    rec['theta'] = np.empty((steps, q, *shape))
    rec['phi'] = np.empty((steps, q, *shape))
    rec['in_gap'] = np.empty((steps, *shape), dtype=bool)
    rec['xd'] = np.empty((steps, n + 1))
    rec['t'] = np.arange(steps) * period
    return rec


def _recorder(rec: dict[str, np.ndarray], n: int) -> Callable[[int, Sequence[Any], Sequence[float], Any, Plant],
                                                              None]:
    """The per-sample recording both loops share: sample k's x, x_d, controller outputs, u_applied, w.

    Args:
        rec: Arrays from :func:`_allocate`.
        n: Plant order.

    Returns:
        ``record(k, x, xd, out, plant)``, called after ``plant.apply`` (u_applied is the plant's u).
    """
    r_u, r_s, r_ua, r_us1, r_us2 = rec['u'], rec['s'], rec['u_a'], rec['u_s1'], rec['u_s2']
    r_env, r_eps, r_w, r_uap = rec['envelope'], rec['eps_eff'], rec['w'], rec['u_applied']
    r_x, r_th, r_phi, r_xd = rec['x'], rec['theta'], rec['phi'], rec['xd']

    def record(k: int, x: Sequence[Any], xd: Sequence[float], out: Any, plant: Plant) -> None:
        r_uap[k] = plant.u
        rk = r_x[k]
        for i in range(n):                  # componentwise: floats, or (N,) arrays of a batch
            rk[i] = x[i]
        r_xd[k] = xd
        r_u[k] = out.u
        r_s[k] = out.s
        r_ua[k] = out.u_a
        r_us1[k] = out.u_s1
        r_us2[k] = out.u_s2
        r_th[k] = out.theta
        r_phi[k] = out.phi
        r_env[k] = out.envelope
        r_eps[k] = out.eps_eff
        r_w[k] = plant.w

    return record


def run_loop(ctrl: Controller, plant: Plant, ref: Callable[[float], Sequence[float]], steps: int,
             period: float, ops: Ops, shape: tuple[int, ...],
             sense: Callable[[Sequence[float]], Sequence[float]] | None = None,
             progress: Callable[[int, int], None] | None = None,
             limit: Callable[[Any], Any] | None = None,
             rule: DivergenceRule | None = None) -> dict[str, Any]:
    """Run ``steps`` control periods of the closed loop and record every signal.

    Args:
        ctrl: Controller (its back-end must be ``ops``).
        plant: Plant (same back-end).
        ref: Reference as a function of t, returning n + 1 values.
        steps: Number of samples.
        period: Control period T.
        ops: Back-end.
        shape: ``()`` for one plant, ``(N,)`` for a batch.

        sense: Measurement of the state (:class:`~arc_servo.model.sensor.Sensor`); None: exact.
            One plant only. The recorded ``x`` is then what the sensor reported (what
            /servo/state carries) and ``x_true`` the plant's state.

        progress: Called as ``progress(done, steps)`` every 500 samples (batch only).
        limit: The actuator limit between controller and plant
            (:meth:`~arc_servo.model.safety.ActuatorGuard.limit`); None: none. ``u`` records
            the controller's command, ``u_applied`` what reached the backlash.
        rule: When a plant of a batch counts as diverged (the scenario's
            :attr:`~arc_servo.scenario.Scenario.divergence`); None: non-finite or absurd
            values only. One plant: :func:`simulate` applies the rule to the record.

    Returns:
        Arrays of the recorded signals (see :class:`SimResult`), plus ``diverged_at`` and
        ``diverged_reason`` (module docstring).
    """
    lim = limit if limit is not None else (lambda u: u)
    if ops.name == 'scalar':
        return _loop_scalar(ctrl, plant, ref, steps, period, sense, lim)
    return _loop_array(ctrl, plant, ref, steps, period, shape, progress, lim,
                       rule or DivergenceRule.limit_only(ctrl.n, period))


def _loop_scalar(ctrl: Controller, plant: Plant, ref: Callable[[float], Sequence[float]],
                 steps: int, period: float,
                 sense: Callable[[Sequence[float]], Sequence[float]] | None,
                 limit: Callable[[Any], Any]) -> dict[str, Any]:
    """One plant on floats: record per sample, stop at the first diverged sample."""
    n, q = ctrl.n, len(ctrl.theta)
    rec = _allocate(steps, n, q, (), period)
    step, apply, advance = ctrl.step, plant.apply, plant.advance
    record = _recorder(rec, n)
    r_db, r_D, r_gap = rec['d_b'], rec['Delta'], rec['in_gap']
    lim = DIVERGENCE_LIMIT
    done, diverged_at, reason = steps, None, None
    r_xt = rec['x_true'] = np.empty_like(rec['x']) if sense is not None else rec['x']
    for k in range(steps):
        t = k * period
        try:
            x = plant.x
            xd = ref(t)
            if sense is not None:
                r_xt[k] = x
                x = sense(x)                    # the controller sees the measurement only
            out = step(t, x, xd)
            u = out.u
            apply(limit(u))
            record(k, x, xd, out, plant)
            r_db[k] = plant.d_b
            r_D[k] = plant.disturbance()
            r_gap[k] = plant.in_gap()
        except DIVERGENCE_ERRORS as exc:       # sample k could not be computed
            if not is_divergence(exc):
                raise
            done, diverged_at, reason = k, t, f'{type(exc).__name__}: {exc}'
            break
        # model.divergence.beyond_limit, inlined: this loop is the simulator's hot path
        if not abs(u) <= lim:
            done, diverged_at, reason = k + 1, t, f'|u| = {abs(u):.3g} > {lim:g}'
            break
        for v in x:
            if not abs(v) <= lim:
                done, diverged_at, reason = k + 1, t, f'|x| = {abs(v):.3g} > {lim:g}'
                break
        if diverged_at is not None:
            break
        try:
            advance(period)
        except DIVERGENCE_ERRORS as exc:       # the state of sample k + 1 could not be computed
            if not is_divergence(exc):
                raise
            done, diverged_at, reason = k + 1, (k + 1) * period, f'{type(exc).__name__}: {exc}'
            break
    if done < steps:
        rec = {key: (v[:done] if isinstance(v, np.ndarray) else v) for key, v in rec.items()}
    rec['diverged_at'] = diverged_at
    rec['diverged_reason'] = reason
    return rec


BatchObserver = Callable[[int, float, Sequence[Any], Sequence[float], Any, Plant], bool]
"""``observe(k, t, x, xd, out, plant) -> bool`` of :func:`stream_batch`: sample k seen; False stops the loop."""


def _batch_samples(ctrl: ARCController, plant: Plant, ref: Callable[[float], Sequence[float]], steps: int,
                   period: float, limit: Callable[[Any], Any], observe: BatchObserver) -> int:
    """The sample loop of a batch, the one both the recording and the streaming batch run.

    Per sample k: the controller reads x(t_k) and x_d(t_k), its command passes the actuator
    limit into the backlash, ``observe`` sees the sample, and the plant integrates to t_{k+1}
    (the order of :func:`_loop_scalar` and of the node graph).

    Args:
        ctrl: Controller on the array back-end.
        plant: Plant on the array back-end.
        ref: Reference as a function of t, returning n + 1 values.
        steps: Number of samples.
        period: Control period T.
        limit: The actuator limit between controller and plant.
        observe: ``observe(k, t, x, xd, out, plant)`` after the command of sample k reached
            the backlash, before the plant integrates; False stops the loop.

    Returns:
        Samples run: ``steps``, or k + 1 where ``observe`` stopped it at sample k.
    """
    step, apply, advance = ctrl.step, plant.apply, plant.advance
    with np.errstate(all='ignore'):       # diverging plants become inf/NaN; the observer finds them
        for k in range(steps):
            t = k * period
            x = plant.x
            xd = ref(t)
            out = step(t, x, xd)
            apply(limit(out.u))
            if not observe(k, t, x, xd, out, plant):
                return k + 1
            advance(period)
    return steps


def _loop_array(ctrl: ARCController, plant: Plant, ref: Callable[[float], Sequence[float]],
                steps: int, period: float, shape: tuple[int, ...],
                progress: Callable[[int, int], None] | None, limit: Callable[[Any], Any],
                rule: DivergenceRule) -> dict[str, Any]:
    """N plants on arrays: same calls per sample; the truth signals are evaluated after the loop.

    d_b, Δ and in_gap are elementwise functions of recorded signals (w, u, x, t), so they
    are computed once on the whole (K, N) arrays with the same functions the plant uses
    per sample (the values are the same, the per-sample array calls are saved).
    """
    n, q = ctrl.n, len(ctrl.theta)
    rec = _allocate(steps, n, q, shape, period)
    record = _recorder(rec, n)

    def observe(k: int, t: float, x: Sequence[Any], xd: Sequence[float], out: Any, plant: Plant) -> bool:
        record(k, x, xd, out, plant)
        if progress is not None and k % 500 == 499:
            progress(k + 1, steps)
        # every plant's command non-finite or absurd (diverged by any rule): nothing left to run
        return not (k % 1024 == 1023 and not np.any(np.abs(out.u) <= DIVERGENCE_LIMIT))

    done = _batch_samples(ctrl, plant, ref, steps, period, limit, observe)
    with np.errstate(all='ignore'):       # diverging plants became inf/NaN; found below
        if done < steps:
            for key, v in rec.items():
                if key not in ('t', 'xd', 'in_gap') and v.dtype.kind == 'f':
                    v[done:] = np.nan
            rec['xd'][done:] = [ref(k * period) for k in range(done, steps)]
        # plant truth, from the recorded signals (same functions as Plant.d_b, .disturbance, .in_gap)
        u, w, X = rec['u_applied'], rec['w'], rec['x']
        rec['d_b'][...] = model_error(w, u, plant.m)
        tcol = rec['t'].reshape(-1, *([1] * len(shape)))
        rec['Delta'][...] = plant.compiled.disturbance(tcol, *(X[:, i] for i in range(n)))
        rec['in_gap'][...] = gap_mask(w, u, plant.m, plant.B_r, plant.B_l)
        # divergence, per plant: its first diverged sample by the rule (arc_servo.model.divergence)
        first, _ = rule.first_index(rec['t'], X[:, 0] - rec['xd'][:, :1], X, rec['u'])
        any_bad = first < steps
        diverged_at = np.where(any_bad, rec['t'][np.minimum(first, steps - 1)], np.nan)
        if any_bad.any():
            after = np.arange(steps)[:, None] > first[None, :]
            for key, v in rec.items():
                if key in ('t', 'xd') or v.dtype.kind != 'f':
                    continue
                if v.ndim == 2:
                    v[after] = np.nan
                else:
                    for i in range(v.shape[1]):
                        v[:, i][after] = np.nan
    rec['diverged_at'] = diverged_at
    rec['diverged_reason'] = None if not any_bad.any() else (
        f'{int(any_bad.sum())} of {any_bad.size} plants: {rule.describe()}')
    return rec


def _reference(scenario: Scenario) -> Callable[[float], tuple[float, ...]]:
    traj, n = scenario.trajectory, scenario.spec.order
    return lambda t: traj.derivatives(t, n)


def simulate(scenario: Scenario, duration: float | None = None) -> SimResult:
    """Run one plant in closed loop at the controller's sampling period.

    Args:
        scenario: The experiment.
        duration: Seconds to simulate (default: the scenario's ``run.duration``).

    Returns:
        The recorded run; truncated where the next sample could not be computed, and
        ``extra['diverged_at']`` at the first sample the scenario's
        :attr:`~arc_servo.scenario.Scenario.divergence` calls diverged (module docstring).

    Raises:
        ModelError: ``duration`` asks for more than :data:`~arc_servo.limits.MAX_STEPS` RK4
            steps, or for a record larger than the memory can hold.
    """
    T = scenario.period
    dur = scenario.run.duration if duration is None else duration
    err = steps_error(dur, T, scenario.substeps)
    if err is not None:
        raise ModelError(err)
    steps = int(round(dur / T))
    ctrl = make_controller(scenario, SCALAR)
    plant = Plant.from_params(scenario.spec, scenario.params, period=T, substeps=scenario.substeps)
    t0 = time.perf_counter()
    sense = None if scenario.sensor.ideal else Sensor(scenario.sensor)
    rec = run_loop(ctrl, plant, _reference(scenario), steps, T, SCALAR, (), sense,
                   limit=ActuatorGuard(scenario.safety).limit)
    wall = time.perf_counter() - t0
    stop = rec.pop('diverged_at'), rec.pop('diverged_reason')
    # the verdict on the record (what a bag of it shows), or the loop's own stop
    diverged_at, reason = scenario.divergence.verdict(rec['t'], rec['x'][:, 0] - rec['xd'][:, 0], rec['x'],
                                                      rec['u'], stop)
    x_true = rec.pop('x_true')
    res = SimResult(scenario, wall_time=wall, **rec)
    res.extra['x_true'] = x_true
    res.extra['diverged_at'] = diverged_at
    res.extra['diverged_reason'] = reason
    res.extra['adapt_dt_clamped'] = ctrl.adapt_dt_clamped
    p, bl = scenario.params, scenario.params.backlash
    res.extra['theta_true'] = theta_true(p.a, p.b, bl.m, midpoint_d_c(p.b, bl.m, bl.B_r, bl.B_l))
    return res


@dataclass(frozen=True)
class BatchParams:
    """True parameters of N plants, one array entry each.

    Attributes:
        a: (p, N) array of a_i.
        b: (N,) array.
        m: (N,) backlash slopes.
        B_r: (N,) right crossings.
        B_l: (N,) left crossings.
    """

    a: np.ndarray
    b: np.ndarray
    m: np.ndarray
    B_r: np.ndarray
    B_l: np.ndarray

    @property
    def size(self) -> int:
        """N."""
        return int(self.b.shape[0])

    @classmethod
    def concat(cls, parts: Sequence[BatchParams]) -> BatchParams:
        """The plants of ``parts``, in order, as one batch.

        Args:
            parts: Batches of the same scenario (same p).

        Returns:
            One batch of all their plants.
        """
        return cls(np.concatenate([d.a for d in parts], axis=1),
                   *(np.concatenate([getattr(d, k) for d in parts]) for k in ('b', 'm', 'B_r', 'B_l')))


def draw_parameters(scenario: Scenario, count: int, rng: np.random.Generator) -> BatchParams:
    """Draw plants uniformly from the boxes of Assumptions 1 and 4.

    m, mB_r and mB_l are drawn in their own boxes (Assumption 4 bounds products), then
    B_r = mB_r/m and B_l = mB_l/m.

    Args:
        scenario: Supplies the bounds.
        count: N.
        rng: Random generator (the caller owns the seed).

    Returns:
        The drawn parameters.
    """
    bd = scenario.bounds
    bb = bd.backlash
    a = np.stack([rng.uniform(iv.lo, iv.hi, count) for iv in bd.a]) if bd.a else np.empty((0, count))
    b = rng.uniform(bd.b.lo, bd.b.hi, count)
    m = rng.uniform(bb.m_min, bb.m_max, count)
    mbr = rng.uniform(bb.mBr_min, bb.mBr_max, count)
    mbl = rng.uniform(bb.mBl_min, bb.mBl_max, count)
    return BatchParams(a, b, m, mbr / m, mbl / m)


def plant_stream(seed: int, index: int) -> np.random.Generator:
    """The random stream of plant ``index`` of a study with ``seed``: its own child of one SeedSequence.

    ``SeedSequence(entropy=seed, spawn_key=(index,))`` is ``SeedSequence(seed).spawn(n)[index]``
    for every n > index, so plant i is the same whatever the number of plants and however
    the study is split.

    Args:
        seed: Seed of the study (an integer >= 0).
        index: Plant index (>= 0).

    Returns:
        A generator (PCG64) for that plant alone.
    """
    return np.random.default_rng(np.random.SeedSequence(entropy=seed, spawn_key=(index,)))


def draw_plants(scenario: Scenario, seed: int, start: int, stop: int) -> BatchParams:
    """Plants ``start … stop − 1`` of a study: plant i is ``draw_parameters(scenario, 1, plant_stream(seed, i))``.

    Args:
        scenario: Supplies the bounds.
        seed: Seed of the study (>= 0).
        start: First plant index.
        stop: One past the last.

    Returns:
        The parameters of the stop − start plants, in index order.

    Raises:
        ModelError: A negative seed or an empty range.
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ModelError(f'the seed must be an integer >= 0, got {seed!r}')
    if not 0 <= start < stop:
        raise ModelError(f'need 0 <= start < stop, got {start}, {stop}')
    one = [draw_parameters(scenario, 1, plant_stream(int(seed), i)) for i in range(start, stop)]
    return BatchParams.concat(one)


def check_batch(scenario: Scenario, duration: float | None = None) -> None:
    """Raise unless the batch simulator can run ``scenario`` for ``duration``.

    Args:
        scenario: The scenario.
        duration: Seconds per plant (default: the scenario's ``run.duration``).

    Raises:
        ModelError: A controller other than ARC, a sensor section, or a duration of more
            than :data:`~arc_servo.limits.MAX_STEPS` RK4 steps per plant (as :func:`simulate`).
    """
    if scenario.controller_type != 'arc':
        raise ModelError(f'the batch simulator runs controller.type arc only, got '
                         f'{scenario.controller_type!r}; simulate() runs the baselines one plant at a time')
    if not scenario.sensor.ideal:
        raise ModelError('the batch simulator models an exact measurement; remove the sensor section '
                         '(noise and quantization are simulated by simulate() and plant_sim)')
    err = steps_error(scenario.run.duration if duration is None else duration, scenario.period, scenario.substeps)
    if err is not None:
        raise ModelError(err)


def _batch_loop_parts(scenario: Scenario, params: BatchParams, duration: float | None
                      ) -> tuple[ARCController, Plant, Callable[[Any], Any], int]:
    """Controller, plant, actuator limit and step count of a batch run (checks as :func:`simulate_batch`)."""
    dur = scenario.run.duration if duration is None else duration
    check_batch(scenario, dur)
    T = scenario.period
    N = params.size
    steps = int(round(dur / T))
    p0 = scenario.params
    lo, hi = params.m * (p0.u0 - params.B_r), params.m * (p0.u0 - params.B_l)
    if not np.all((lo <= p0.w0) & (p0.w0 <= hi)):
        bad = int(np.argmax(~((lo <= p0.w0) & (p0.w0 <= hi))))
        raise ModelError(f'w(0)={p0.w0} lies outside the backlash band [{lo[bad]:.4g}, {hi[bad]:.4g}] '
                         f'of plant {bad} at u(0)={p0.u0}')
    ones = np.ones(N)
    theta0 = tuple(th * ones for th in scenario.controller.theta0)
    ctrl = make_controller(scenario, ARRAY)
    ctrl.reset(theta0)
    plant = Plant(scenario.spec.compile(ARRAY), tuple(params.a), params.b, params.m, params.B_r,
                  params.B_l, tuple(v * ones for v in p0.x0), p0.w0 * ones, p0.u0 * ones,
                  T / scenario.substeps)
    return ctrl, plant, ActuatorGuard(scenario.safety, ARRAY).limit, steps


def simulate_batch(scenario: Scenario, params: BatchParams, duration: float | None = None,
                   progress: Callable[[int, int], None] | None = None) -> SimResult:
    """Run N plants with the scenario's controller, initial state and reference.

    Args:
        scenario: Controller, structure, reference and initial conditions.
        params: True parameters of the N plants.
        duration: Seconds (default: the scenario's).

        progress: Called as ``progress(done, steps)`` every 500 samples (a progress bar).

    Returns:
        Signals with a trailing plant axis of length N; ``extra['diverged_at']`` is (N,),
        NaN for the plants that did not diverge (module docstring).

    Raises:
        ModelError: Not an ARC controller, a sensor section, more than
            :data:`~arc_servo.limits.MAX_STEPS` RK4 steps, w(0) outside a plant's band, or a
            record larger than the memory can hold.
    """
    ctrl, plant, limit, steps = _batch_loop_parts(scenario, params, duration)
    t0 = time.perf_counter()
    rec = run_loop(ctrl, plant, _reference(scenario), steps, scenario.period, ARRAY, (params.size,),
                   progress=progress, limit=limit, rule=scenario.divergence)
    wall = time.perf_counter() - t0
    diverged_at, reason = rec.pop('diverged_at'), rec.pop('diverged_reason')
    res = SimResult(scenario, wall_time=wall, **rec)
    res.extra['diverged_at'] = diverged_at
    res.extra['diverged_reason'] = reason
    return res


def stream_batch(scenario: Scenario, params: BatchParams, observe: BatchObserver,
                 duration: float | None = None) -> tuple[int, float]:
    """Run N plants like :func:`simulate_batch`, handing each sample to ``observe`` instead of recording it.

    The loop is :func:`simulate_batch`'s, the same function (same controller, backlash,
    actuator limit and RK4 calls in the same order); nothing of size K × N is kept, so memory
    does not grow with the duration. ``observe(k, t, x, xd, out, plant)`` is called after the
    command of sample k reached the backlash (``plant.u`` is u_applied, ``plant.w`` the
    backlash output) and before the plant integrates to sample k + 1; it reduces the sample
    (per-plant metrics; divergence by the scenario's rule, fed to a
    ``scenario.divergence.monitor((N,))`` sample by sample, finds what
    :func:`simulate_batch` finds) and returns False to stop early (every plant has diverged).

    Args:
        scenario: Controller, structure, reference and initial conditions.
        params: True parameters of the N plants.
        observe: The per-sample reduction.
        duration: Seconds (default: the scenario's).

    Returns:
        (samples run, wall time of the loop in s).

    Raises:
        ModelError: As :func:`simulate_batch`.
    """
    ctrl, plant, limit, steps = _batch_loop_parts(scenario, params, duration)
    t0 = time.perf_counter()
    done = _batch_samples(ctrl, plant, _reference(scenario), steps, scenario.period, limit, observe)
    return done, time.perf_counter() - t0
