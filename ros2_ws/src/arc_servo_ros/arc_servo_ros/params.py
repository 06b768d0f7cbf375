"""Parameter declarations of the nodes, with defaults from the paper scenario.

ROS parameter names are the scenario's dotted field names (``controller.k_s1``), so a
scenario file maps 1:1 onto a ``--params-file`` and a validation error names the
parameter to fix.
"""

from __future__ import annotations

from typing import Any

from arc_servo.errors import ScenarioError
from arc_servo.scenario import load_scenario

from .common import MODES, Param, ParameterError, flatten

_PAPER = load_scenario('paper').to_dict()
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
    'sensor.noise_std': 'white measurement noise sigma per state component',
    'sensor.quantization': 'measurement quantization step per state component (0: none)',
    'sensor.seed': 'seed of the measurement noise',
}

_LIMITS = {
    'plant.order': (1, 10), 'plant.substeps': (1, 1000), 'plant.b': (1e-9, _BIG),
    'plant.backlash.m': (1e-9, _BIG), 'plant.backlash.B_r': (1e-12, _BIG), 'plant.backlash.B_l': (-_BIG, -1e-12),
    'controller.period': (1e-5, 1.0), 'controller.lambda': (1e-9, 1e6), 'controller.k_s1': (1e-9, 1e9),
    'controller.epsilon': (1e-12, 1e9), 'controller.loop_delay': (0, 100),
    'controller.gain_margin': (1e-6, 1.0), 'controller.max_adapt_dt': (1e-6, 10.0),
    'sensor.seed': (0, 2**31 - 1),
    'bounds.b_min': (1e-12, _BIG), 'bounds.m_min': (1e-12, _BIG), 'bounds.mBr_min': (1e-12, _BIG),
    'bounds.mBl_max': (-_BIG, -1e-12), 'bounds.B0': (0.0, _BIG), 'bounds.delta_d': (0.0, _BIG),
    'bounds.delta_Delta': (0.0, _BIG),
}


def section_params(section: str, only: tuple[str, ...] | None = None) -> list[Param]:
    """Parameters of one scenario section with the paper's values as defaults.

    Args:
        section: ``plant``, ``sensor``, ``bounds`` or ``controller``.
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
        choices = ('sampled', 'remark1', 'none') if name == 'controller.robust' else ()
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
