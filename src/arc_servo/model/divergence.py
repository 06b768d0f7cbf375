"""When a loop counts as diverged: one rule for the simulators, the nodes, the metrics and the bags.

Two questions, one module:

**Can the next sample be computed?** (the simulators, plant_sim and the virtual drive stop
when not). No, when computing a sample raised an arithmetic error (``OverflowError``,
``FloatingPointError``, ``ZeroDivisionError``) or a math-domain ``ValueError`` (``sqrt(-1)``,
``sin(inf)``), or when a state component or the command is non-finite or beyond
:data:`DIVERGENCE_LIMIT`. Any other exception, a :class:`~arc_servo.errors.ModelError` or any
other ``ValueError`` included, is a bug or a bad input, not a blow-up, and must propagate.
Callers catch :data:`DIVERGENCE_ERRORS` and re-raise what :func:`is_divergence` rejects::

    try:
        plant.advance(dt)
    except DIVERGENCE_ERRORS as exc:
        if not is_divergence(exc):
            raise
        ...                                   # stop the run: diverged

**Did the run diverge?** (:class:`DivergenceRule`, applied to a record: the offline run,
each plant of a batch, a bag of the node graph). A run has diverged at its first sample where

* a state component or the command is non-finite or beyond :data:`DIVERGENCE_LIMIT` (the
  loop could not go on), or
* |e| = |x1 − y_d| exceeds ``run.diverged_e_max``, or
* |x_i| exceeds ``run.diverged_x_max[i-1]``, or
* the command has stayed beyond the actuator limit ``safety.u_limit`` (clamped) for longer
  than ``run.diverged_saturation_time``: the limit, not the law, then drives the plant.

A field left out (``null``) takes the default :meth:`DivergenceRule.from_config` derives from
the reference, the initial state and the parameter box (docs/deviations.md, row 27):

* ``diverged_x_max[j]`` = :data:`DIVERGENCE_FACTOR` · (R_j + E_j), j = 0..n−1, with R_j the
  bound on |y_d⁽ʲ⁾| of the reference (``Trajectory.bounds``) and E_j = Σ_k C(j,k) λ^(j−k)
  |e⁽ᵏ⁾(0)| the size of (d/dt + λ)ʲ e at t = 0: on the controller's error filter (10) the
  j-th derivative of e starts at that scale and decays. A loop that tracks keeps x_{j+1} within
  R_j + E_j; ten times that is lost tracking, not a transient.
* ``diverged_e_max`` = :data:`DIVERGENCE_FACTOR` · (R_0 + |e(0)|), the bound on x1 above.
* ``diverged_saturation_time`` = 1 / (2 (mb)_min k_s1): the slowest time constant of the
  Theorem-1 envelope (19) over the parameter box. A command clamped for longer than the
  envelope takes to contract is no longer the law's.

e(0) is the configuration's ``plant.x0`` against the reference at t = 0, except for a record
whose plant side is not the simulator (no truth topic: a hardware drive, which sits wherever
it was when the run began): there it is the first state the plant side reported
(``start`` of :meth:`DivergenceRule.from_config`). A virtual drive left idle for 9 s before a
run starts at x1 = 9.15 instead of 0.1; judged from ``plant.x0``, the controller's pull-in
(|x2| up to 98.7) was called a divergence.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from ..contract import ABSURD
from .trajectory import make_trajectory

__all__ = [
    'DIVERGED_FIELDS', 'DIVERGENCE_ERRORS', 'DIVERGENCE_FACTOR', 'DIVERGENCE_LIMIT', 'DivergenceMonitor',
    'DivergenceRule', 'beyond_limit', 'is_divergence',
]

DIVERGENCE_LIMIT = ABSURD
"""|x_i| or |u| above this (or non-finite) counts as divergence (the contract's absurd value)."""

DIVERGENCE_ERRORS = (OverflowError, FloatingPointError, ZeroDivisionError, ValueError)
"""Exceptions to catch around the plant/controller math; :func:`is_divergence` sorts them."""

DIVERGENCE_FACTOR = 10.0
"""How far beyond the reference's own size the default bounds of :class:`DivergenceRule` lie."""

DIVERGED_FIELDS = ('diverged_e_max', 'diverged_x_max', 'diverged_saturation_time')
"""The keys of the scenario's ``run`` section that state the rule (``null``: derived)."""

# cause of a divergence at a sample, in the order they are reported when several coincide
_ABSURD, _STATE, _SATURATED = range(3)


def is_divergence(exc: BaseException) -> bool:
    """Whether an exception raised while computing a sample means the loop blew up.

    Args:
        exc: The exception.

    Returns:
        True for arithmetic errors and math-domain ``ValueError``s, False for anything else.
    """
    if isinstance(exc, (OverflowError, FloatingPointError, ZeroDivisionError)):
        return True
    return isinstance(exc, ValueError) and 'math domain' in str(exc)


def beyond_limit(values: Iterable[float]) -> bool:
    """Whether any value is non-finite or larger than :data:`DIVERGENCE_LIMIT` in magnitude.

    Args:
        values: State components (or a command as a one-element sequence).

    Returns:
        True if the loop cannot go on from this sample.
    """
    lim = DIVERGENCE_LIMIT
    return not all(-lim <= v <= lim for v in values)     # False for NaN too


@dataclass(frozen=True)
class DivergenceRule:
    """When a recorded run has diverged (module docstring): the scenario's bounds, resolved.

    Attributes:
        e_max: Bound on |e| = |x1 − y_d|.
        x_max: Bound on |x_i|, one per state component.
        saturation_time: Longest time the command may stay beyond ``u_limit`` (s).
        u_limit: The actuator limit ``safety.u_limit`` (``inf``: none).
        period: Sample period T (s): a saturated stretch of k samples lasts k·T.
    """

    e_max: float
    x_max: tuple[float, ...]
    saturation_time: float
    u_limit: float
    period: float

    @classmethod
    def from_config(cls, config: Mapping[str, Any],
                    start: tuple[float, Sequence[float]] | None = None) -> DivergenceRule:
        """The rule of a normalised scenario (:meth:`~arc_servo.scenario.Scenario.to_dict`, a bag's config).

        Args:
            config: The configuration; ``run.diverged_*`` missing or ``null`` take the defaults
                of the module docstring (a bag recorded before these fields existed too).
            start: ``(t, x)`` of the first state the plant side reported, for a plant whose
                start is not the configuration's ``plant.x0`` (a hardware drive sits wherever
                it was when the run began): the defaults then take e(0) from that state
                against y_d(t). None: ``plant.x0`` at t = 0.

        Returns:
            The rule.

        Raises:
            ValueError: ``start`` does not have one value per state component.
        """
        pl, ct, bd = config['plant'], config['controller'], config['bounds']
        run = config.get('run') or {}
        n = int(pl['order'])
        lam = float(ct['lambda'])
        traj = make_trajectory(config['trajectory'])
        size = traj.bounds(n - 1)
        t0, x0 = (0.0, pl['x0']) if start is None else (float(start[0]), start[1])
        e0 = [float(x) - yd for x, yd in zip(x0, traj.derivatives(t0, n - 1), strict=True)]
        scale = [size[j] + sum(math.comb(j, k) * lam ** (j - k) * abs(e0[k]) for k in range(j + 1))
                 for j in range(n)]
        x_max = run.get('diverged_x_max')
        e_max = run.get('diverged_e_max')
        sat = run.get('diverged_saturation_time')
        return cls(
            e_max=DIVERGENCE_FACTOR * (size[0] + abs(e0[0])) if e_max is None else float(e_max),
            x_max=tuple(DIVERGENCE_FACTOR * v for v in scale) if x_max is None else tuple(float(v) for v in x_max),
            saturation_time=(1.0 / (2.0 * bd['m_min'] * bd['b_min'] * float(ct['k_s1'])) if sat is None
                             else float(sat)),
            u_limit=float((config.get('safety') or {}).get('u_limit', math.inf)),
            period=float(ct['period']))

    @classmethod
    def limit_only(cls, n: int, period: float) -> DivergenceRule:
        """The rule without scenario bounds: only non-finite or absurd (> :data:`DIVERGENCE_LIMIT`) values.

        Args:
            n: Plant order.
            period: Sample period (s).

        Returns:
            The rule.
        """
        return cls(math.inf, (math.inf,) * n, math.inf, math.inf, period)

    def monitor(self, shape: tuple[int, ...] = ()) -> DivergenceMonitor:
        """A :class:`DivergenceMonitor` of this rule, for a record that arrives in pieces.

        Args:
            shape: ``()`` for one run, ``(N,)`` for a batch of N plants.

        Returns:
            A monitor that has seen no sample yet.
        """
        return DivergenceMonitor(self, shape)

    def first_index(self, t: np.ndarray, e: np.ndarray, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Index and cause of the first diverged sample of a whole record (one :meth:`DivergenceMonitor.update`).

        Args:
            t: Sample times (K,).
            e: Tracking error x1 − y_d (K,) or (K, N).
            x: State (K, n) or (K, n, N); with fewer than n columns the first bounds are used.
            u: The controller's command (K,) or (K, N).

        Returns:
            (first, cause) of the trailing shape (``()`` or ``(N,)``): the index, K where no
            sample diverged, and a cause code (:meth:`first_diverged` words it).
        """
        mon = self.monitor(np.shape(u)[1:])
        mon.update(t, e, x, u)
        return np.where(mon.first < 0, len(t), mon.first), mon.cause

    def first_diverged(self, t: np.ndarray, e: np.ndarray, x: np.ndarray,
                       u: np.ndarray) -> tuple[int | None, str | None]:
        """The first diverged sample of one run, and why.

        Args:
            t: Sample times (K,).
            e: Tracking error (K,).
            x: State (K, n) (or (K, 1): x1 only).
            u: The controller's command (K,).

        Returns:
            (index, reason such as ``'|e| = 25.3 > run.diverged_e_max = 21'``), or (None, None).
        """
        first, cause = self.first_index(t, e, x, u)
        k = int(first)
        if k >= len(t):
            return None, None
        if cause == _ABSURD:
            vals = [('u', float(u[k]))] + [(f'x{i + 1}', float(x[k, i])) for i in range(x.shape[1])]
            name, v = next((nm, v) for nm, v in vals if not abs(v) <= DIVERGENCE_LIMIT)
            return k, f'|{name}| = {abs(v):.3g} non-finite or > {DIVERGENCE_LIMIT:g}'
        if cause == _STATE:
            if abs(e[k]) > self.e_max:
                return k, f'|e| = {abs(e[k]):.3g} > run.diverged_e_max = {self.e_max:.4g}'
            i = next(i for i in range(x.shape[1]) if abs(x[k, i]) > self.x_max[i])
            return k, f'|x{i + 1}| = {abs(x[k, i]):.3g} > run.diverged_x_max[{i}] = {self.x_max[i]:.4g}'
        return k, (f'u beyond safety.u_limit = {self.u_limit:g} for more than run.diverged_saturation_time = '
                   f'{self.saturation_time:.4g} s')

    def verdict(self, t: np.ndarray, e: np.ndarray, x: np.ndarray, u: np.ndarray,
                stop: tuple[float | None, str | None] = (None, None)) -> tuple[float | None, str | None]:
        """When and why one run diverged: the rule on its record, or where its producer stopped.

        A simulator (or a node) also stops on a sample it could not compute, which leaves no
        trace in the record; that stop counts when it comes before anything the rule finds.

        Args:
            t: Sample times (K,).
            e: Tracking error (K,).
            x: State (K, n) (or (K, 1): x1 only).
            u: The controller's command (K,).
            stop: (t, why) of the producer's own stop, or (None, None).

        Returns:
            (t of the first diverged sample, reason), or (None, None).
        """
        k, why = self.first_diverged(t, e, x, u)
        if stop[0] is not None and (k is None or float(stop[0]) < float(t[k])):
            return float(stop[0]), stop[1]
        return (None, None) if k is None else (float(t[k]), why)

    def describe(self) -> str:
        """The rule in one line, for a batch's reason: ``|e| > 21, |x| > [21, 98], u at the limit > 0.25 s``."""
        return (f'|e| > {self.e_max:.4g}, |x| > [{", ".join(f"{v:.4g}" for v in self.x_max)}], '
                f'u beyond {self.u_limit:g} for > {self.saturation_time:.4g} s, or non-finite / > '
                f'{DIVERGENCE_LIMIT:g}')


class DivergenceMonitor:
    """The :class:`DivergenceRule` applied to a record piece by piece (a streaming batch, a long run).

    ``update`` takes the next samples (one or many) and remembers what a saturated stretch
    that runs on into the next piece needs, so feeding a record in pieces finds the same
    first diverged sample as feeding it whole.

    Args:
        rule: The rule.
        shape: ``()`` for one run, ``(N,)`` for N plants.

    Attributes:
        first: Index of each plant's first diverged sample, −1 while none.
        cause: Its cause code (meaningful where ``first >= 0``).
        samples: Samples seen so far.
    """

    def __init__(self, rule: DivergenceRule, shape: tuple[int, ...] = ()) -> None:
        self.rule = rule
        self.first = np.full(shape, -1)
        self.cause = np.zeros(shape, dtype=int)
        self.samples = 0
        self._none = np.full(shape, np.nan)    # no stretch running (never written into)
        self._since = self._none               # start time of a saturated stretch still running

    @property
    def diverged(self) -> np.ndarray:
        """Whether each plant has diverged so far."""
        return self.first >= 0

    def update(self, t: np.ndarray, e: np.ndarray, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Take the next samples.

        Args:
            t: Their times (K,).
            e: Tracking error (K,) or (K, N).
            x: State (K, n) or (K, n, N).
            u: The controller's command (K,) or (K, N).

        Returns:
            :attr:`diverged` after them.
        """
        rule = self.rule
        t = np.asarray(t, dtype=float)
        K = len(t)
        if K == 0:
            return self.diverged
        with np.errstate(invalid='ignore', over='ignore'):
            au = np.abs(u)
            absurd = ~(au <= DIVERGENCE_LIMIT)
            state = np.abs(e) > rule.e_max
            for i in range(x.shape[1]):
                xi = np.abs(x[:, i])
                absurd |= ~(xi <= DIVERGENCE_LIMIT)
                state |= xi > rule.x_max[i]
            sat = au > rule.u_limit
        bad = absurd | state
        # a piece without a saturated sample (the usual one, fed a sample at a time) ends every
        # stretch and adds none: what follows would give saturated = False and _since = NaN
        if sat.any():
            tcol = t.reshape(-1, *([1] * (sat.ndim - 1)))
            idx = np.arange(K).reshape(tcol.shape)
            # the saturated stretch each sample is in began one past the last unsaturated sample,
            # or, with none in this piece, where the stretch running at its start began
            after = np.maximum.accumulate(np.where(sat, -1, idx), axis=0) + 1
            began = np.where(after == 0, np.where(np.isnan(self._since), t[0], self._since),
                             t[np.minimum(after, K - 1)])
            with np.errstate(invalid='ignore'):
                bad |= sat & (tcol - began + rule.period > rule.saturation_time + 1e-6 * rule.period)
            self._since = np.where(sat[-1], began[-1], np.nan)
        else:
            self._since = self._none
        if not bad.any():          # nothing diverged in this piece: first and cause stay
            self.samples += K
            return self.diverged
        new = bad.any(axis=0) & (self.first < 0)
        k = np.argmax(bad, axis=0)

        def at_k(a: np.ndarray) -> np.ndarray:
            return np.take_along_axis(a, np.asarray(k)[None], axis=0)[0]

        cause = np.where(at_k(absurd), _ABSURD, np.where(at_k(state), _STATE, _SATURATED))
        self.first = np.where(new, self.samples + k, self.first)
        self.cause = np.where(new, cause, self.cause)
        self.samples += K
        return self.diverged
