"""Controllers: the ARC law (9)-(18) with projection and robust term, the baselines, the factory.

Modules: :mod:`~arc_servo.control.arc` (the law, and the pieces the baselines share),
:mod:`~arc_servo.control.projection` (9), :mod:`~arc_servo.control.robust` (u_s2, the gain cap),
:mod:`~arc_servo.control.envelope` (the Theorem-1 envelope over the mb box),
:mod:`~arc_servo.control.baselines` (PID, smooth backlash inverse), :mod:`~arc_servo.control.factory`
(the :class:`Controller` interface and :func:`make_controller`).
"""

# each module names its public API in its __all__; the package re-exports them (PEP 8's use of import *)
from . import arc, baselines, envelope, factory, projection, robust
from .arc import *  # noqa: F403
from .baselines import *  # noqa: F403
from .envelope import *  # noqa: F403
from .factory import *  # noqa: F403
from .projection import *  # noqa: F403
from .robust import *  # noqa: F403

__all__ = [*arc.__all__, *baselines.__all__, *envelope.__all__, *factory.__all__, *projection.__all__, *robust.__all__]
