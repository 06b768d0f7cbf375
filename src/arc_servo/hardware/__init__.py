"""Hardware: the serial protocol and the virtual servo drive that speaks it.

- :mod:`.protocol`: frames, CRC, scaling and the stream parser of the servo serial
  protocol (docs/protocol.md), used by the ROS ``servo_driver`` node and the drive;
- :mod:`.device`: :class:`VirtualServo`, a simulated drive behind a pseudo-terminal
  (``arc-servo device``).
"""

# each module names its public API in its __all__; the package re-exports them (PEP 8's use of import *)
from . import device, protocol
from .device import *  # noqa: F403
from .protocol import *  # noqa: F403

__all__ = [*device.__all__, *protocol.__all__]
