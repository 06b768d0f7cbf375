"""The plant and what surrounds it: formulas, dynamics (1), backlash (2)-(5), bounds, sensor, safety, reference.

Modules: :mod:`~arc_servo.model.ops` (float and array back-ends), :mod:`~arc_servo.model.expressions`
(safe formulas), :mod:`~arc_servo.model.plant` (the dynamics (1)), :mod:`~arc_servo.model.backlash`,
:mod:`~arc_servo.model.bounds` (Assumptions 1, 2, 4 and the split (8)), :mod:`~arc_servo.model.sensor`,
:mod:`~arc_servo.model.safety` (actuator limit, watchdog), :mod:`~arc_servo.model.trajectory` (y_d),
:mod:`~arc_servo.model.divergence` (when a simulated loop has blown up).
"""

# each module names its public API in its __all__; the package re-exports them (PEP 8's use of import *)
from . import backlash, bounds, divergence, expressions, ops, plant, safety, sensor, trajectory
from .backlash import *  # noqa: F403
from .bounds import *  # noqa: F403
from .divergence import *  # noqa: F403
from .expressions import *  # noqa: F403
from .ops import *  # noqa: F403
from .plant import *  # noqa: F403
from .safety import *  # noqa: F403
from .sensor import *  # noqa: F403
from .trajectory import *  # noqa: F403

__all__ = [
    *backlash.__all__, *bounds.__all__, *divergence.__all__, *expressions.__all__, *ops.__all__, *plant.__all__,
    *safety.__all__, *sensor.__all__, *trajectory.__all__,
]
