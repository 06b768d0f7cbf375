"""Scenario files: one YAML document holds every number of an experiment.

A scenario has the sections ``plant`` (structure and true parameters: what the simulated
plant is, unknown to the controller), ``bounds`` (what the controller may know:
Assumptions 1, 2, 4 and the split (8)), ``controller`` (gains), ``trajectory`` and ``run``.
Every field is checked (numeric ranges: :data:`arc_servo.limits.LIMITS`); a bad file fails
with a :class:`~arc_servo.errors.ScenarioError` naming the field. :meth:`Scenario.to_dict` gives
the complete, normalised configuration (defaults filled in) that is stored in every bag, and
:func:`load_scenario` accepts it back.
"""

from __future__ import annotations

import copy
from dataclasses import MISSING, dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

import yaml

from .control.arc import ControllerConfig, gain_cap, inert_under_gain_cap
from .control.baselines import ANTIWINDUP_KINDS, InverseConfig, PIDConfig, inverse_boxes, inverse_defaults
from .control.factory import CONTROLLER_TYPES
from .control.robust import ROBUST_KINDS
from .errors import ScenarioError
from .limits import steps_error, value_error
from .model.backlash import BacklashBounds, BacklashParams
from .model.bounds import Interval, ParameterBounds, theta_true
from .model.divergence import DIVERGED_FIELDS, DivergenceRule
from .model.plant import PlantParams, PlantSpec
from .model.safety import DEFAULT_WATCHDOG, SafetyConfig, parse_safety
from .model.sensor import SensorConfig, parse_sensor
from .model.trajectory import Trajectory, make_trajectory

_MISSING = object()
SECTIONS = ('name', 'description', 'plant', 'sensor', 'safety', 'bounds', 'controller', 'pid', 'inverse',
            'trajectory', 'run')
DEFAULT_DURATION = 20.0
"""``run.duration`` when a scenario has none (s)."""
DEFAULT_TRANSIENT = 2.0
"""``run.transient`` when a scenario has none: the metrics window starts at t = 2 s."""
# defaults of the optional controller keys: those of the dataclass
_CONTROLLER_DEFAULTS = {f.name: f.default for f in fields(ControllerConfig) if f.default is not MISSING}


def _value(sec: Mapping[str, Any], key: str, field: str, default: Any) -> Any:
    """The field ``field.key`` as given, checked by :func:`~arc_servo.limits.value_error`.

    A number, finite and within its range; an integer where the field takes integers only.
    """
    v = sec.get(key, default)
    name = f'{field}.{key}'
    if v is _MISSING:
        raise ScenarioError(name, 'required field is missing')
    err = value_error(name, v)
    if err is not None:
        raise ScenarioError(name, err)
    return v


def _num(sec: Mapping[str, Any], key: str, field: str, default: Any = _MISSING) -> float:
    """A number, finite and within its range (arc_servo.limits), of the field ``field.key``."""
    return float(_value(sec, key, field, default))


def _int(sec: Mapping[str, Any], key: str, field: str, default: Any = _MISSING) -> int:
    """An integer within its range (arc_servo.limits)."""
    return _value(sec, key, field, default)


def _nums(sec: Mapping[str, Any], key: str, field: str, length: int | None,
          default: Any = _MISSING) -> tuple[float, ...]:
    """A list of numbers, each finite and within the field's range (arc_servo.limits)."""
    v = sec.get(key, default)
    name = f'{field}.{key}'
    if v is _MISSING:
        raise ScenarioError(name, 'required field is missing')
    if not isinstance(v, (list, tuple)):
        raise ScenarioError(name, f'expected a list of numbers, got {type(v).__name__}')
    if length is not None and len(v) != length:
        raise ScenarioError(name, f'expected {length} values, got {len(v)}')
    for i, x in enumerate(v):
        err = value_error(name, x)
        if err is not None:
            raise ScenarioError(f'{name}[{i}]', err)
    return tuple(float(x) for x in v)


def _section(raw: Mapping[str, Any], key: str, allowed: set[str], prefix: str = '') -> Mapping[str, Any]:
    name = f'{prefix}.{key}' if prefix else key
    sec = raw.get(key)
    if sec is None:
        raise ScenarioError(name, 'required section is missing (`arc-servo scenario show paper` prints a '
                            'complete scenario to start from)')
    if not isinstance(sec, Mapping):
        raise ScenarioError(name, f'expected a mapping, got {type(sec).__name__}')
    extra = set(sec) - allowed
    if extra:
        raise ScenarioError(f'{name}.{sorted(extra)[0]}', f'unknown key (allowed: {", ".join(sorted(allowed))})')
    return sec


def _range(lo: float, hi: float, field_lo: str, field_hi: str) -> Interval:
    if lo > hi:
        raise ScenarioError(field_lo, f'min {lo} exceeds max {hi} ({field_hi})')
    return Interval(lo, hi)


@dataclass(frozen=True)
class RunSettings:
    """Run length, the metrics window, and when a realtime run counts as degraded.

    The ``degraded_*`` thresholds mark a realtime run of the node graph ``degraded``
    (:func:`arc_servo.analysis.loopstats.degraded_reasons`): its loop did not hold its
    timing well enough for the result to stand for the method. The defaults are passed by
    the paper run on the 2-core development VM under ``--rt-priority 50`` (2026-12-15, 6 of 7
    runs: on time 0.985-0.996, longest stall 4-13 ms, 0-1 watchdog trips; the seventh met a
    40 ms stall of the VM, 3 trips and 5x the max |e|) and failed by the erratic runs of
    issue 14 (watchdog trips with stalls of tens of ms).

    Attributes:
        duration: Experiment length (s).
        transient: Start of the steady-state metrics window (s).
        degraded_on_time: A smaller fraction of cycles with their command on time is degraded.
        degraded_stall: A longer plant cycle (s) is degraded (the default: the default watchdog).
        degraded_trips: More watchdog trips are degraded.
        diverged_e_max: ``run.diverged_e_max`` as given (None: derived; the rule itself is
            :attr:`Scenario.divergence`, :mod:`arc_servo.model.divergence`).
        diverged_x_max: ``run.diverged_x_max`` as given, n entries (None: derived).
        diverged_saturation_time: ``run.diverged_saturation_time`` as given (None: derived).
    """

    duration: float = DEFAULT_DURATION
    transient: float = DEFAULT_TRANSIENT
    degraded_on_time: float = 0.95
    degraded_stall: float = DEFAULT_WATCHDOG
    degraded_trips: int = 2
    diverged_e_max: float | None = None
    diverged_x_max: tuple[float, ...] | None = None
    diverged_saturation_time: float | None = None


@dataclass(frozen=True)
class Scenario:
    """A validated experiment.

    Attributes:
        name: Short name.
        description: Free text.
        spec: Plant structure.
        params: True plant parameters.
        substeps: RK4 steps per control period.
        bounds: Knowledge of the controller.
        controller: Gains.
        trajectory_cfg: Trajectory section (normalised).
        run: Run settings.
        raw: The normalised configuration (see :meth:`to_dict`).
        sensor: Measurement model (ideal unless the scenario has a ``sensor`` section).
        controller_type: ``controller.type``: ``arc`` (default), ``pid`` or ``inverse``
            (:mod:`arc_servo.control.baselines`).
        pid: Gains of the PID baseline (section ``pid``; defaults when type is ``pid``).
        inverse: Settings of the smooth-inverse baseline (section ``inverse``).
        safety: Actuator limit and watchdog of the plant side (section ``safety``,
            :mod:`arc_servo.model.safety`).
    """

    name: str
    description: str
    spec: PlantSpec
    params: PlantParams
    substeps: int
    bounds: ParameterBounds
    controller: ControllerConfig
    trajectory_cfg: Mapping[str, Any]
    run: RunSettings
    raw: Mapping[str, Any]
    sensor: SensorConfig = field(default=None)  # type: ignore[assignment]  # set by _parse
    controller_type: str = 'arc'
    pid: PIDConfig | None = None
    inverse: InverseConfig | None = None
    safety: SafetyConfig = field(default_factory=SafetyConfig)

    @property
    def trajectory(self) -> Trajectory:
        """The reference trajectory."""
        return make_trajectory(self.trajectory_cfg)

    @property
    def period(self) -> float:
        """Control period T (s)."""
        return self.controller.period

    @property
    def divergence(self) -> DivergenceRule:
        """When a run of this scenario counts as diverged (``run.diverged_*``, defaults filled in)."""
        return DivergenceRule.from_config(self.raw)

    @property
    def inert_under_gain_cap(self) -> tuple[str, ...]:
        """Controller fields that do not change the command u here, since the gain cap always binds.

        See :func:`~arc_servo.control.arc.inert_under_gain_cap` (docs/robust_term.md).
        """
        return inert_under_gain_cap(self.controller, self.bounds.mb.hi, self.bounds.delta_bar_max)

    def to_dict(self) -> dict[str, Any]:
        """Complete configuration with defaults filled in; :func:`load_scenario` accepts it."""
        return copy.deepcopy(dict(self.raw))

    def with_overrides(self, **sections: Mapping[str, Any]) -> Scenario:
        """Return a new validated scenario with some section keys replaced.

        Args:
            **sections: ``plant={'a': [...]}`` and the like; keys are merged into the section.

        Returns:
            The new scenario.
        """
        d = self.to_dict()
        for key, upd in sections.items():
            if isinstance(d.get(key), dict) and isinstance(upd, Mapping):
                d[key].update(copy.deepcopy(dict(upd)))
            else:
                d[key] = copy.deepcopy(upd)
        return load_scenario(d)


PID_KEYS = {'kp', 'ki', 'kd', 'i_clamp', 'u_max', 'antiwindup', 'tracking_time'}
INVERSE_KEYS = {'k', 'kappa', 'gamma', 'a_hat0', 'bm_hat0', 'bmBr_hat0', 'bmBl_hat0'}
PLANT_KEYS = {'order', 'regressors', 'disturbance', 'a', 'b', 'backlash', 'x0', 'w0', 'u0', 'substeps'}
BOUNDS_KEYS = {'a_min', 'a_max', 'b_min', 'b_max', 'm_min', 'm_max', 'mBr_min', 'mBr_max', 'mBl_min',
               'mBl_max', 'B0', 'delta_d', 'delta_Delta'}
CONTROLLER_KEYS = {'type', 'period', 'lambda', 'k_s1', 'epsilon', 'gamma', 'theta0', 'robust', 'loop_delay',
                   'gain_margin', 'max_adapt_dt'}


def parse_plant_spec(pl: Mapping[str, Any], *, with_disturbance: bool = True) -> PlantSpec:
    """Parse the structure of the plant (order, regressors and, for the truth, Δ).

    Args:
        pl: The ``plant`` section.
        with_disturbance: Read ``disturbance`` (the controller does not know Δ).

    Returns:
        The plant structure.

    Raises:
        ScenarioError: A missing or bad field.
    """
    n = _int(pl, 'order', 'plant')
    regs = pl.get('regressors')
    if not isinstance(regs, (list, tuple)) or not all(isinstance(r, str) for r in regs):
        raise ScenarioError('plant.regressors', 'expected a list of formula strings')
    dist = pl.get('disturbance', '0') if with_disturbance else '0'
    if not isinstance(dist, (str, int, float)) or isinstance(dist, bool):
        raise ScenarioError('plant.disturbance', 'expected a formula string')
    return PlantSpec(n, tuple(regs), str(dist))


def parse_plant_truth(pl: Mapping[str, Any], spec: PlantSpec) -> tuple[PlantParams, int]:
    """Parse the true plant parameters and initial conditions.

    Args:
        pl: The ``plant`` section.
        spec: Its structure (from :func:`parse_plant_spec`).

    Returns:
        The parameters and the RK4 substeps per period.

    Raises:
        ScenarioError: A missing or bad field.
    """
    n, p = spec.order, spec.p
    a = _nums(pl, 'a', 'plant', p)
    b = _num(pl, 'b', 'plant')
    if not isinstance(pl.get('backlash'), Mapping):
        raise ScenarioError('plant.backlash', 'required mapping with m, B_r, B_l')
    bsec = _section(pl, 'backlash', {'m', 'B_r', 'B_l'}, 'plant')
    m = _num(bsec, 'm', 'plant.backlash')
    B_r = _num(bsec, 'B_r', 'plant.backlash')
    B_l = _num(bsec, 'B_l', 'plant.backlash')
    backlash = BacklashParams(m, B_r, B_l)
    x0 = _nums(pl, 'x0', 'plant', n)
    u0 = _num(pl, 'u0', 'plant', 0.0)
    w0 = _num(pl, 'w0', 'plant', 0.0)
    if not backlash.lower(u0) <= w0 <= backlash.upper(u0):
        raise ScenarioError('plant.w0', f'w(0)={w0} must lie in [{backlash.lower(u0)}, '
                            f'{backlash.upper(u0)}] (between the lines at u(0)={u0})')
    substeps = _int(pl, 'substeps', 'plant', 4)
    return PlantParams(a, b, backlash, x0, w0, u0), substeps


def parse_bounds(bd: Mapping[str, Any], p: int) -> ParameterBounds:
    """Parse the ``bounds`` section (Assumptions 1, 2, 4 and (8)).

    Args:
        bd: The section.
        p: Number of regressors.

    Returns:
        The bounds.

    Raises:
        ScenarioError: A missing or bad field, min > max, a sign condition violated.
    """
    a_min, a_max = _nums(bd, 'a_min', 'bounds', p), _nums(bd, 'a_max', 'bounds', p)
    a_iv = tuple(_range(lo, hi, f'bounds.a_min[{i}]', f'bounds.a_max[{i}]')
                 for i, (lo, hi) in enumerate(zip(a_min, a_max, strict=True)))
    b_iv = _range(_num(bd, 'b_min', 'bounds'), _num(bd, 'b_max', 'bounds'), 'bounds.b_min', 'bounds.b_max')
    vals = {k: _num(bd, k, 'bounds') for k in ('m_min', 'm_max', 'mBr_min', 'mBr_max', 'mBl_min', 'mBl_max')}
    for q in ('m', 'mBr', 'mBl'):
        _range(vals[f'{q}_min'], vals[f'{q}_max'], f'bounds.{q}_min', f'bounds.{q}_max')
    return ParameterBounds(a_iv, b_iv, BacklashBounds(**vals), _num(bd, 'B0', 'bounds'),
                           _num(bd, 'delta_d', 'bounds'), _num(bd, 'delta_Delta', 'bounds'))


def parse_controller(ct: Mapping[str, Any], bounds: ParameterBounds) -> ControllerConfig:
    """Parse the ``controller`` section and check it against Ω.

    Args:
        ct: The section.
        bounds: Parsed bounds (they fix Ω and the gain cap).

    Returns:
        The controller configuration.

    Raises:
        ScenarioError: A missing or bad field, ϑ̂(0) outside Ω, k_s1 above the gain cap.
    """
    q = bounds.p + 2
    g = ct.get('gamma', _MISSING)
    if isinstance(g, (int, float)) and not isinstance(g, bool):
        gamma = (_num(ct, 'gamma', 'controller'),) * q
    else:
        gamma = _nums(ct, 'gamma', 'controller', q)
    th = ct.get('theta0', _MISSING)
    if isinstance(th, Mapping):
        extra = set(th) - {'m_hat', 'b_hat', 'a_hat', 'd_c_hat'}
        if extra:
            raise ScenarioError(f'controller.theta0.{sorted(extra)[0]}', 'unknown key')
        a_hat = _nums(th, 'a_hat', 'controller.theta0', bounds.p)
        theta0 = theta_true(a_hat, _num(th, 'b_hat', 'controller.theta0'),
                            _num(th, 'm_hat', 'controller.theta0'),
                            _num(th, 'd_c_hat', 'controller.theta0', 0.0))
    else:
        theta0 = _nums(ct, 'theta0', 'controller', q)
    for i, (t0, iv) in enumerate(zip(theta0, bounds.theta_bounds(), strict=True)):
        if t0 not in iv:
            raise ScenarioError(f'controller.theta0[{i}]', f'{t0:.6g} outside Omega [{iv.lo:.6g}, {iv.hi:.6g}]')
    d = _CONTROLLER_DEFAULTS
    robust = ct.get('robust', d['robust'])
    if robust not in ROBUST_KINDS:
        raise ScenarioError('controller.robust', f'must be one of {ROBUST_KINDS}, got {robust!r}')
    # every field is checked against its range here, so ControllerConfig's own check passes
    cfg = ControllerConfig(
        period=_num(ct, 'period', 'controller'),
        lam=_num(ct, 'lambda', 'controller'),
        k_s1=_num(ct, 'k_s1', 'controller'),
        epsilon=_num(ct, 'epsilon', 'controller'),
        gamma=gamma, theta0=theta0, robust=robust,
        loop_delay=_int(ct, 'loop_delay', 'controller', d['loop_delay']),
        gain_margin=_num(ct, 'gain_margin', 'controller', d['gain_margin']),
        max_adapt_dt=_num(ct, 'max_adapt_dt', 'controller', d['max_adapt_dt']))
    k_cap = gain_cap(cfg, bounds.mb.hi)
    if k_cap <= cfg.k_s1:
        raise ScenarioError('controller.k_s1', f'{cfg.k_s1} exceeds the sampled-loop gain cap {k_cap:.4g}')
    return cfg


def parse_controller_type(ct: Mapping[str, Any]) -> str:
    """``controller.type``: which law runs (default ``arc``)."""
    kind = ct.get('type', 'arc')
    if kind not in CONTROLLER_TYPES:
        raise ScenarioError('controller.type', f'must be one of {CONTROLLER_TYPES}, got {kind!r}')
    return kind


def parse_pid(sec: Mapping[str, Any] | None) -> PIDConfig:
    """Parse the ``pid`` section (missing keys: the tuned defaults of docs/baselines.md).

    Raises:
        ScenarioError: An unknown key or a bad value, naming the field.
    """
    sec = {} if sec is None else _section({'pid': sec}, 'pid', PID_KEYS)
    d = PIDConfig()
    aw = sec.get('antiwindup', d.antiwindup)
    if aw not in ANTIWINDUP_KINDS:
        raise ScenarioError('pid.antiwindup', f'must be one of {ANTIWINDUP_KINDS}, got {aw!r}')
    return PIDConfig(kp=_num(sec, 'kp', 'pid', d.kp), ki=_num(sec, 'ki', 'pid', d.ki),
                     kd=_num(sec, 'kd', 'pid', d.kd), i_clamp=_num(sec, 'i_clamp', 'pid', d.i_clamp),
                     u_max=_num(sec, 'u_max', 'pid', d.u_max), antiwindup=aw,
                     tracking_time=_num(sec, 'tracking_time', 'pid', d.tracking_time))


def parse_inverse(sec: Mapping[str, Any] | None, bounds: ParameterBounds) -> InverseConfig:
    """Parse the ``inverse`` section against the bounds (missing keys: :func:`inverse_defaults`).

    Raises:
        ScenarioError: An unknown key, a bad value, an initial estimate outside its box.
    """
    sec = {} if sec is None else _section({'inverse': sec}, 'inverse', INVERSE_KEYS)
    d = inverse_defaults(bounds)
    p = bounds.p
    g = sec.get('gamma', d['gamma'])
    if isinstance(g, (int, float)) and not isinstance(g, bool):
        gamma = (_num(sec, 'gamma', 'inverse'),) * (p + 3)
    else:
        gamma = _nums(sec, 'gamma', 'inverse', p + 3, d['gamma'])
    a_hat0 = _nums(sec, 'a_hat0', 'inverse', p, d['a_hat0'])
    box = inverse_boxes(bounds)
    for i, (v, iv) in enumerate(zip(a_hat0, box[:p], strict=True)):
        if v not in iv:
            raise ScenarioError(f'inverse.a_hat0[{i}]', f'{v} outside the bounds [{iv.lo}, {iv.hi}]')
    est = {}
    for j, key in enumerate(('bm_hat0', 'bmBr_hat0', 'bmBl_hat0')):
        v = _num(sec, key, 'inverse', d[key])
        iv = box[p + j]
        if v not in iv:
            raise ScenarioError(f'inverse.{key}', f'{v} outside its box [{iv.lo:.6g}, {iv.hi:.6g}] '
                                '(interval products of the bounds)')
        est[key] = v
    return InverseConfig(k=_num(sec, 'k', 'inverse', d['k']),
                         kappa=_num(sec, 'kappa', 'inverse', d['kappa']),
                         gamma=gamma, a_hat0=a_hat0, **est)


def controller_dict(cfg: ControllerConfig) -> dict[str, Any]:
    """Normalised ``controller`` section of a configuration."""
    return {'period': cfg.period, 'lambda': cfg.lam, 'k_s1': cfg.k_s1, 'epsilon': cfg.epsilon,
            'gamma': list(cfg.gamma), 'theta0': list(cfg.theta0), 'robust': cfg.robust,
            'loop_delay': cfg.loop_delay, 'gain_margin': cfg.gain_margin,
            'max_adapt_dt': cfg.max_adapt_dt}


def _parse(raw: Mapping[str, Any]) -> Scenario:
    if not isinstance(raw, Mapping):
        raise ScenarioError('', f'a scenario must be a mapping, got {type(raw).__name__}')
    extra = set(raw) - set(SECTIONS)
    if extra:
        raise ScenarioError(sorted(extra)[0], f'unknown section (allowed: {", ".join(SECTIONS)})')
    name = raw.get('name', 'unnamed')
    if not isinstance(name, str):
        raise ScenarioError('name', 'expected a string')
    desc = raw.get('description', '')
    if not isinstance(desc, str):
        raise ScenarioError('description', 'expected a string')
    pl = _section(raw, 'plant', PLANT_KEYS)
    spec = parse_plant_spec(pl)
    params, substeps = parse_plant_truth(pl, spec)
    sensor = parse_sensor(raw.get('sensor'), spec.order)
    safety = parse_safety(raw.get('safety'))
    if abs(params.u0) > safety.u_limit:
        raise ScenarioError('plant.u0', f'|{params.u0}| exceeds safety.u_limit {safety.u_limit}')
    bounds = parse_bounds(_section(raw, 'bounds', BOUNDS_KEYS), spec.p)
    # The truth must satisfy what the controller is told (Assumptions 1 and 4).
    for i, (ai, iv) in enumerate(zip(params.a, bounds.a, strict=True)):
        if ai not in iv:
            raise ScenarioError(f'plant.a[{i}]', f'true value {ai} outside bounds [{iv.lo}, {iv.hi}]')
    if params.b not in bounds.b:
        raise ScenarioError('plant.b', f'true value {params.b} outside bounds [{bounds.b.lo}, {bounds.b.hi}]')
    bl = params.backlash
    if not bounds.backlash.contains(bl):
        raise ScenarioError('plant.backlash', _assumption4_failure(bl, bounds.backlash))
    ct = _section(raw, 'controller', CONTROLLER_KEYS)
    cfg = parse_controller(ct, bounds)
    ctype = parse_controller_type(ct)
    # a baseline section is validated when given, and filled with defaults when the type needs it
    pid = parse_pid(raw.get('pid')) if raw.get('pid') is not None or ctype == 'pid' else None
    inverse = (parse_inverse(raw.get('inverse'), bounds) if raw.get('inverse') is not None
               or ctype == 'inverse' else None)
    tr = raw.get('trajectory')
    if not isinstance(tr, Mapping):
        raise ScenarioError('trajectory', 'expected a mapping')
    make_trajectory(tr)
    run_fields = fields(RunSettings)
    rn = _section(raw, 'run', {f.name for f in run_fields}) if 'run' in raw else {}
    run = RunSettings(**{f.name: (_int if f.type == 'int' else _num)(rn, f.name, 'run', f.default)
                         for f in run_fields if f.name not in DIVERGED_FIELDS},
                      **dict(zip(DIVERGED_FIELDS, _diverged_fields(rn, spec.order), strict=True)))
    err = steps_error(run.duration, cfg.period, substeps)
    if err is not None:
        raise ScenarioError('run.duration', err)
    bb = bounds.backlash
    norm = {
        'name': name, 'description': desc,
        'plant': {'order': spec.order, 'regressors': list(spec.regressors),
                  'disturbance': spec.disturbance, 'a': list(params.a), 'b': params.b,
                  'backlash': {'m': bl.m, 'B_r': bl.B_r, 'B_l': bl.B_l},
                  'x0': list(params.x0), 'w0': params.w0, 'u0': params.u0, 'substeps': substeps},
        'sensor': sensor.to_dict(),
        'safety': safety.to_dict(),
        'bounds': {'a_min': [iv.lo for iv in bounds.a], 'a_max': [iv.hi for iv in bounds.a],
                   'b_min': bounds.b.lo, 'b_max': bounds.b.hi, 'm_min': bb.m_min, 'm_max': bb.m_max,
                   'mBr_min': bb.mBr_min, 'mBr_max': bb.mBr_max, 'mBl_min': bb.mBl_min,
                   'mBl_max': bb.mBl_max, 'B0': bounds.B0, 'delta_d': bounds.delta_d,
                   'delta_Delta': bounds.delta_Delta},
        'controller': {'type': ctype, **controller_dict(cfg)},
        **({'pid': pid.to_dict()} if pid is not None else {}),
        **({'inverse': inverse.to_dict()} if inverse is not None else {}),
        'trajectory': copy.deepcopy(dict(tr)),
        'run': {f.name: _plain(getattr(run, f.name)) for f in run_fields},
    }
    return Scenario(name, desc, spec, params, substeps, bounds, cfg, norm['trajectory'], run, norm, sensor,
                    ctype, pid, inverse, safety)


def _plain(v: Any) -> Any:
    """A value of the normalised configuration: tuples as lists (YAML and JSON)."""
    return list(v) if isinstance(v, tuple) else v


def _assumption4_failure(bl: BacklashParams, bb: BacklashBounds) -> str:
    """Which bound of Assumption 4 the true backlash breaks, with the numbers."""
    checks = (('m', 'm', bl.m, bb.m_min, bb.m_max), ('mB_r', 'mBr', bl.m * bl.B_r, bb.mBr_min, bb.mBr_max),
              ('mB_l', 'mBl', bl.m * bl.B_l, bb.mBl_min, bb.mBl_max))
    fails = [f'{name} = {v:.6g} ' + (f'< bounds.{key}_min = {lo:g}' if v < lo else f'> bounds.{key}_max = {hi:g}')
             for name, key, v, lo, hi in checks if not lo <= v <= hi]
    return '; '.join(fails) + f' (Assumption 4; m = {bl.m:g}, B_r = {bl.B_r:g}, B_l = {bl.B_l:g})'


def _diverged_fields(rn: Mapping[str, Any], n: int) -> tuple[float | None, tuple[float, ...] | None, float | None]:
    """``run.diverged_e_max``, ``diverged_x_max`` (n entries), ``diverged_saturation_time``; None: derived."""
    e_max, x_max, sat = (rn.get(k) for k in DIVERGED_FIELDS)
    return (None if e_max is None else _num(rn, 'diverged_e_max', 'run'),
            None if x_max is None else _nums(rn, 'diverged_x_max', 'run', n),
            None if sat is None else _num(rn, 'diverged_saturation_time', 'run'))


def builtin_scenarios() -> list[str]:
    """Names of the scenarios shipped with the library."""
    files = resources.files('arc_servo') / 'scenarios'
    return sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith('.yaml'))


def load_scenario(source: str | Path | Mapping[str, Any]) -> Scenario:
    """Load and validate a scenario.

    Args:
        source: A built-in name (``'paper'``), a path to a YAML file, or a mapping.

    Returns:
        The validated scenario.

    Raises:
        ScenarioError: Unknown name, unreadable file, or any invalid field.
    """
    if isinstance(source, Mapping):
        return _parse(source)
    text: str
    path = Path(source)
    if path.suffix in ('.yaml', '.yml') or path.exists():
        try:
            text = path.read_text()
        except OSError as exc:
            raise ScenarioError('', f'cannot read scenario file {path}: {exc.strerror}') from None
        except UnicodeDecodeError as exc:
            raise ScenarioError('', f'{path} is no scenario file: not UTF-8 text (byte {exc.start}: '
                                f'{exc.reason})') from None
        return _own_name(_parse(_yaml(text, source)), path)
    else:
        res = resources.files('arc_servo') / 'scenarios' / f'{source}.yaml'
        if not res.is_file():
            raise ScenarioError('', f'unknown scenario {str(source)!r}; built-in: '
                                f'{", ".join(builtin_scenarios())}, or give a path to a .yaml file')
        text = res.read_text()
    return _parse(_yaml(text, source))


def _yaml(text: str, source: str | Path) -> Any:
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ScenarioError('', f'invalid YAML in {source}: {exc}') from None


def _body(config: Mapping[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in config.items() if k not in ('name', 'description')}


def _own_name(sc: Scenario, path: Path) -> Scenario:
    """A file that carries a built-in's name but not its content is named after the file.

    ``arc-servo scenario show paper > my_plant.yaml`` copies ``name: paper``; once the plant is
    edited, the runs and bags of that file (``bags/<name>_<mode>_<time>``) must not pass for
    the paper's. An unchanged copy keeps the name: it is that scenario.
    """
    if sc.name not in builtin_scenarios() or _body(sc.raw) == _body(load_scenario(sc.name).raw):
        return sc
    return _parse({**sc.raw, 'name': path.stem})
