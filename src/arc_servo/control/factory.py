"""The controller a scenario selects, and the interface every controller has.

``controller.type`` picks the law (docs/baselines.md): ``arc`` (default, the paper's
:class:`~arc_servo.control.arc.ARCController`), ``pid`` or ``inverse``
(:mod:`arc_servo.control.baselines`). Callers (:func:`arc_servo.sim.simulate.run_loop`, the
arc_controller node) program against :class:`Controller` only.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol, Sequence

from ..errors import ModelError
from ..model.bounds import ParameterBounds
from ..model.ops import SCALAR, Ops
from ..model.plant import PlantSpec
from .arc import ARCController, ControllerConfig, ControlOutput
from .baselines import InverseConfig, InverseController, PIDConfig, PIDController, inverse_defaults

if TYPE_CHECKING:
    from ..scenario import Scenario

__all__ = ['CONTROLLER_TYPES', 'Controller', 'ControllerParts', 'make_controller']

CONTROLLER_TYPES = ('arc', 'pid', 'inverse')
"""Values of ``controller.type``."""


class Controller(Protocol):
    """What run_loop and the node need from a controller.

    Attributes:
        n: Plant order (states the law reads).
        config: The shared ``controller`` section (period, λ, max_adapt_dt).
        adapt_dt_clamped: Adaptation steps whose interval was capped at ``max_adapt_dt``.
    """

    n: int
    config: ControllerConfig
    adapt_dt_clamped: int

    @property
    def theta(self) -> Any:
        """The current parameter estimates, as the ARC's ϑ (p + 2 values; NaN where a law has none)."""

    def step(self, t: float, x: Sequence[Any], xd: Sequence[Any], adapt: bool = True) -> ControlOutput:
        """Compute the command for the state sample taken at time t.

        Args:
            t: Time of the state sample (s).
            x: State (n components).
            xd: Reference [y_d, …, y_d⁽ⁿ⁾] at t (n + 1 components).
            adapt: False on stale inputs: the law's memory (estimates, integrator) holds.

        Returns:
            The command and its diagnostics.
        """

    def reset(self) -> None:
        """Forget the past: back to the initial estimates / integrator state."""


@dataclass(frozen=True)
class ControllerParts:
    """What :func:`make_controller` needs when there is no whole scenario (the node).

    Attributes:
        spec: Plant structure known to the controller.
        bounds: Parameter bounds.
        controller: The ``controller`` section.
        type: One of :data:`CONTROLLER_TYPES`.
        pid: PID gains (type ``pid``).
        inverse: Smooth-inverse settings (type ``inverse``).
    """

    spec: PlantSpec
    bounds: ParameterBounds
    controller: ControllerConfig
    type: str = 'arc'
    pid: PIDConfig | None = None
    inverse: InverseConfig | None = None


def make_controller(source: Scenario | ControllerParts, ops: Ops = SCALAR) -> Controller:
    """The controller a scenario (or :class:`ControllerParts`) selects with ``controller.type``.

    Args:
        source: A :class:`~arc_servo.scenario.Scenario` or :class:`ControllerParts`.
        ops: Back-end; the baselines need SCALAR.

    Returns:
        An :class:`~arc_servo.control.arc.ARCController`, :class:`PIDController` or
        :class:`InverseController`.

    Raises:
        ModelError: Unknown type, a missing section, or a baseline on the ARRAY back-end.
    """
    kind = getattr(source, 'controller_type', None) or getattr(source, 'type', 'arc')
    spec, bounds, cfg = source.spec, source.bounds, source.controller
    if kind == 'arc':
        return ARCController(spec, bounds, cfg, ops)
    if ops.name != 'scalar':
        raise ModelError(f'controller.type {kind!r} runs on the SCALAR back-end only '
                         '(the batch simulator supports type arc)')
    if kind == 'pid':
        return PIDController(spec, cfg, source.pid or PIDConfig(), spec.p + 2, ops)
    if kind == 'inverse':
        inv = source.inverse
        if inv is None:
            d = inverse_defaults(bounds)
            inv = InverseConfig(d['k'], d['kappa'], tuple(d['gamma']), tuple(d['a_hat0']),
                                d['bm_hat0'], d['bmBr_hat0'], d['bmBl_hat0'])
        return InverseController(spec, bounds, cfg, inv, ops)
    raise ModelError(f'controller.type must be one of {CONTROLLER_TYPES}, got {kind!r}')
