"""Parameter declarations of the nodes, with defaults from the paper scenario.

ROS parameter names are the scenario's dotted field names (``controller.k_s1``), so a
scenario file maps 1:1 onto a ``--params-file`` and a validation error names the
parameter to fix.
"""

from __future__ import annotations

from typing import Any

from arc_servo.control.baselines import ANTIWINDUP_KINDS, CONTROLLER_TYPES
from arc_servo.errors import ScenarioError
from arc_servo.control.robust import ROBUST_KINDS
from arc_servo.scenario import load_scenario

from .common import MODES, Param, ParameterError, flatten

_PAPER = load_scenario('paper').to_dict()
# the baseline sections (arc_servo.baselines) with their defaults for the paper's bounds
_PAPER.update({k: v for k, v in load_scenario({**_PAPER, 'pid': {}, 'inverse': {}}).to_dict().items()
               if k in ('pid', 'inverse')})
_BIG = 1e9

_DESCRIPTIONS = {
    'plant.order': 'plant order n', 'plant.regressors': 'formulas of Y_1..Y_p in x1..xn',
    'plant.disturbance': 'formula of Delta(x, t) (simulation truth)', 'plant.a': 'true a_i',
    'plant.b': 'true b > 0', 'plant.backlash.m': 'true backlash slope m > 0',
    'plant.backlash.B_r': 'true right crossing B_r > 0', 'plant.backlash.B_l': 'true left crossing B_l < 0',
    'plant.x0': 'initial state', 'plant.w0': 'initial backlash output w(0)', 'plant.u0': 'initial command u(0)',
    'plant.substeps': 'RK4 steps per period',
    'controller.period': 'sampling period T (s)', 'controller.lambda': 'lambda of (10)',
    'controller.k_s1': 'gain of u_s1 (14)', 'controller.epsilon': 'epsilon of (17)',
    'controller.gamma': 'diagonal of Gamma (p+2)', 'controller.theta0': 'theta_hat(0), inside Omega (p+2)',
    'controller.robust': 'robust term: sampled | remark1 | none', 'controller.loop_delay': 'samples of loop delay the gain cap allows',
    'controller.gain_margin': 'fraction of the sampled-loop stability limit used',
    'controller.max_adapt_dt': 'longest interval one adaptation step covers (s)',
    'controller.type': 'control law: arc | pid | inverse (docs/baselines.md)',
    'pid.kp': 'PID proportional gain on e = x1 - yd', 'pid.ki': 'PID integral gain',
    'pid.kd': 'PID derivative gain on x2 - yd_d1', 'pid.i_clamp': 'bound of the PID integral term',
    'pid.u_max': 'PID output clamp', 'pid.antiwindup': 'conditional | back_calculation | none',
    'pid.tracking_time': 'back-calculation time constant (s); 0: sqrt(kd/ki)',
    'inverse.k': 'smooth-inverse feedback gain on s (1/s)', 'inverse.kappa': 'kappa of the smooth switching',
    'inverse.gamma': 'adaptation rates of [a_1..a_p, bm, bmB_r, bmB_l]', 'inverse.a_hat0': 'a_hat(0)',
    'inverse.bm_hat0': '(bm)_hat(0)', 'inverse.bmBr_hat0': '(b m B_r)_hat(0)',
    'inverse.bmBl_hat0': '(b m B_l)_hat(0)',
    'sensor.noise_std': 'white measurement noise sigma per state component',
    'sensor.quantization': 'measurement quantization step per state component (0: none)',
    'sensor.seed': 'seed of the measurement noise',
    'safety.u_limit': 'actuator limit |u| <= u_limit applied by the plant side',
    'safety.watchdog': 'realtime: seconds without a valid command before safe_u is applied',
    'safety.safe_u': 'command applied while the watchdog has tripped',
}

_LIMITS = {
    'plant.order': (1, 10), 'plant.substeps': (1, 1000), 'plant.b': (1e-9, _BIG),
    'plant.backlash.m': (1e-9, _BIG), 'plant.backlash.B_r': (1e-12, _BIG), 'plant.backlash.B_l': (-_BIG, -1e-12),
    'controller.period': (1e-5, 1.0), 'controller.lambda': (1e-9, 1e6), 'controller.k_s1': (1e-9, 1e9),
    'controller.epsilon': (1e-12, 1e9), 'controller.loop_delay': (0, 100),
    'controller.gain_margin': (1e-6, 1.0), 'controller.max_adapt_dt': (1e-6, 10.0),
    'sensor.seed': (0, 2**31 - 1),
    'safety.u_limit': (1e-9, 1e20), 'safety.watchdog': (1e-4, 10.0), 'safety.safe_u': (-_BIG, _BIG),
    'pid.kp': (1e-12, _BIG), 'pid.ki': (0.0, _BIG), 'pid.kd': (0.0, _BIG), 'pid.i_clamp': (1e-12, _BIG),
    'pid.u_max': (1e-12, _BIG), 'pid.tracking_time': (0.0, _BIG),
    'inverse.k': (1e-9, 1e9), 'inverse.kappa': (1e-12, _BIG),
    'bounds.b_min': (1e-12, _BIG), 'bounds.m_min': (1e-12, _BIG), 'bounds.mBr_min': (1e-12, _BIG),
    'bounds.mBl_max': (-_BIG, -1e-12), 'bounds.B0': (0.0, _BIG), 'bounds.delta_d': (0.0, _BIG),
    'bounds.delta_Delta': (0.0, _BIG),
}


_CHOICES = {'controller.robust': ROBUST_KINDS, 'controller.type': CONTROLLER_TYPES,
            'pid.antiwindup': ANTIWINDUP_KINDS}


def section_params(section: str, only: tuple[str, ...] | None = None) -> list[Param]:
    """Parameters of one scenario section with the paper's values as defaults.

    Args:
        section: ``plant``, ``sensor``, ``safety``, ``bounds``, ``controller``, ``pid`` or ``inverse``.
        only: Restrict to these keys of the section.

    Returns:
        Declarations.
    """
    flat = flatten(_PAPER[section], section)
    out = []
    for name, default in flat.items():
        key = name.split('.', 1)[1]
        if only is not None and key.split('.')[0] not in only:
            continue
        if isinstance(default, int) and not isinstance(default, bool) and name not in (
                'plant.order', 'plant.substeps', 'controller.loop_delay', 'sensor.seed'):
            default = float(default)
        if isinstance(default, list) and default and not isinstance(default[0], str):
            default = [float(v) for v in default]
        lo, hi = _LIMITS.get(name, (None, None))
        choices = _CHOICES.get(name, ())
        out.append(Param(name, default, _DESCRIPTIONS.get(name, name), lo, hi, choices))
    return out


def common_params(default_period: float = 0.001) -> list[Param]:
    """Parameters every loop node has."""
    return [
        Param('mode', 'realtime', 'realtime (wall-clock timers) or lockstep (simulated time)', choices=MODES),
        Param('period', default_period, 'loop period (s)', 1e-5, 1.0),
        Param('duration', 20.0, 'experiment length (s); the node stops publishing after it', 1e-3, 1e7),
        Param('start_immediately', False, 'start at once instead of waiting for /servo/start'),
    ]


def scenario_error(exc: ScenarioError) -> ParameterError:
    """Turn a library validation error into one naming the ROS parameter."""
    name = exc.field.split('[')[0] if exc.field else '?'
    return ParameterError(f'parameter {name!r}: {exc}')
