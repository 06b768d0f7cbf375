"""Parameter declarations of the nodes, with defaults from the paper scenario.

ROS parameter names are the scenario's dotted field names (``controller.k_s1``), so a
scenario file maps 1:1 onto a ``--params-file`` and a validation error names the
parameter to fix. The ranges in the descriptors are the library's
(:data:`arc_servo.limits.LIMITS`), which validates the values again when a node parses them.
"""

from __future__ import annotations

from typing import Any

from arc_servo.control.baselines import ANTIWINDUP_KINDS
from arc_servo.control.factory import CONTROLLER_TYPES
from arc_servo.control.robust import ROBUST_KINDS
from arc_servo.errors import ScenarioError
from arc_servo.limits import FIELD_HELP, LIMITS, is_integer
from arc_servo.model.trajectory import TRAJECTORY_TYPES
from arc_servo.scenario import DEFAULT_DURATION, load_scenario

from .common import MODES, Param, ParameterError, flatten
from .diagnostics import diagnostics_params
from .managed import lifecycle_params

PAPER = load_scenario('paper').to_dict()
"""The paper scenario, normalised: the parameters' defaults."""
# the baseline sections (arc_servo.control.baselines) with their defaults for the paper's bounds
PAPER.update({k: v for k, v in load_scenario({**PAPER, 'pid': {}, 'inverse': {}}).to_dict().items()
              if k in ('pid', 'inverse')})


_CHOICES = {'controller.robust': ROBUST_KINDS, 'controller.type': CONTROLLER_TYPES,
            'pid.antiwindup': ANTIWINDUP_KINDS, 'trajectory.type': TRAJECTORY_TYPES}


def limits(name: str) -> tuple[float | None, float | None]:
    """Inclusive range of a scenario field for its ROS descriptor (None, None: no range).

    Args:
        name: Dotted scenario name (``controller.k_s1``).

    Returns:
        (lo, hi) of :data:`arc_servo.limits.LIMITS`, an open end moved to the next float.
    """
    lim = LIMITS.get(name)
    return (None, None) if lim is None else lim.closed()


def scenario_param(name: str, default: Any, description: str | None = None) -> Param:
    """Declaration of the ROS parameter of one scenario field.

    Args:
        name: Dotted scenario name; also the parameter's name.
        default: Its default (numbers other than the integer fields become floats, so the
            ROS type is double).
        description: Shown by ``ros2 param describe`` (default: :data:`arc_servo.limits.FIELD_HELP`).

    Returns:
        The declaration, with the library's range and choices.
    """
    if isinstance(default, int) and not isinstance(default, bool) and not is_integer(name):
        default = float(default)
    if isinstance(default, list) and default and not isinstance(default[0], str):
        default = [float(v) for v in default]
    lo, hi = limits(name)
    return Param(name, default, description or FIELD_HELP.get(name, name), lo, hi, _CHOICES.get(name, ()))


def section_params(section: str, only: tuple[str, ...] | None = None) -> list[Param]:
    """Parameters of one scenario section with the paper's values as defaults.

    Args:
        section: ``plant``, ``sensor``, ``safety``, ``bounds``, ``controller``, ``pid`` or ``inverse``.
        only: Restrict to these keys of the section.

    Returns:
        Declarations.
    """
    flat = flatten(PAPER[section], section)
    out = []
    for name, default in flat.items():
        key = name.split('.', 1)[1]
        if only is not None and key.split('.')[0] not in only:
            continue
        out.append(scenario_param(name, default))
    return out


START_IMMEDIATELY = Param('start_immediately', False, 'start at once instead of waiting for /servo/start')
WAIT_MATCHED = Param('wait_matched', '', 'listen for /servo/start only once this node\'s endpoints on these topics '
                     'are matched with as many peers as the graph has: "TOPIC:PUBLISHERS:SUBSCRIBERS ..." '
                     '(arc-servo run sets it; empty: listen at once)')


def common_params(default_period: float = 0.001) -> list[Param]:
    """Parameters every loop node has."""
    return [
        Param('mode', 'realtime', 'realtime (wall-clock timers) or lockstep (simulated time)', choices=MODES),
        Param('period', default_period, 'loop period (s)', *limits('controller.period')),
        Param('duration', DEFAULT_DURATION, 'experiment length (s); the node stops publishing after it',
              *limits('run.duration')),
        START_IMMEDIATELY, WAIT_MATCHED,
    ]


def hardware_side_params() -> list[Param]:
    """Parameters of a plant side in front of hardware (servo_driver, the ros2_control bridge).

    The loop's (:func:`common_params`), the plant order, the safety layer, the ``/diagnostics``
    thresholds and ``autostart``; each node adds its link's own.
    """
    return (common_params() + section_params('plant', only=('order',)) + section_params('safety')
            + diagnostics_params() + lifecycle_params())


DEFAULT_HOST = '127.0.0.1'
"""Where a live view's server listens unless told: loopback, nobody else on the network sees it."""
DEFAULT_PORT = 8765
"""Foxglove's usual WebSocket port."""
DEFAULT_RATE = 50.0
"""Live view messages per second and channel: what a screen shows; the loop runs at 1 kHz."""
RATE_RANGE = (0.0, 1000.0)
"""Allowed live view ``rate`` (Hz); 0 sends every sample."""


def live_params(prefix: str = '', host: str = DEFAULT_HOST) -> list[Param]:
    """Parameters of a live view (:mod:`arc_servo_ros.live`).

    Args:
        prefix: Before each name: ``live.`` in the recorder, which hosts the view of a run.
        host: Default of ``host`` (the recorder's is ``''``: no view).

    Returns:
        Declarations.
    """
    return [
        Param(prefix + 'host', host, 'address the Foxglove WebSocket server listens on (loopback: '
              'this machine only' + ('; empty: no live view)' if not host else ')')),
        Param(prefix + 'port', DEFAULT_PORT, 'its TCP port', 1, 65535),
        Param(prefix + 'rate', DEFAULT_RATE, 'messages per second and channel (0: every sample)', *RATE_RANGE),
        Param(prefix + 'period', PAPER['controller']['period'], 'the loop period T (s), to count missed cycles',
              *limits('controller.period')),
        Param(prefix + 'estimates', len(PAPER['plant']['regressors']) + 2,
              'parameter estimates theta1 ... in the channel schema (p + 2)', 0, 1000),
    ]


def scenario_error(exc: ScenarioError) -> ParameterError:
    """Turn a library validation error into one naming the ROS parameter."""
    name = exc.field.split('[')[0] if exc.field else '?'
    return ParameterError(f'parameter {name!r}: {exc}')
