"""Error classes of arc_servo.

Every error raised on purpose by the library derives from
:class:`ArcServoError`, so callers can catch all of them with one clause.

"""

from __future__ import annotations


class ArcServoError(Exception):
    """Base class of all arc_servo errors."""


class ContractError(ArcServoError):
    """A message or field list does not follow the topic contract."""


class BagError(ArcServoError):
    """A bag cannot be written or read."""


class BagDamagedError(BagError):
    """A bag is damaged: a CRC or the Statistics record disagrees with its data, or it is truncated or unfinished.

    Unlike other bag errors this is not a usage error: the input exists and is a bag, but
    what it holds is not what was written. The message says what is lost and how to
    repair it (``arc-servo bag repair``).
    """


class ScenarioError(ArcServoError):
    """A scenario file or dictionary is invalid.

    Attributes:
        field: Dotted name of the offending field (``controller.epsilon``), or ``''``.
    """

    def __init__(self, field: str, message: str) -> None:
        self.field = field
        super().__init__(f'{field}: {message}' if field else message)


class ExpressionError(ScenarioError):
    """A plant expression (regressor or disturbance) cannot be compiled safely."""


class ModelError(ArcServoError):
    """Parameters of a model object are out of range or inconsistent."""


class InputError(ArcServoError):
    """A runtime input (state, reference, time) is malformed: wrong length, NaN/inf, time going back."""


class ProtocolError(ArcServoError):
    """A serial-protocol frame cannot be encoded or decoded (bad value, length, type or version)."""


class DeviceError(ArcServoError):
    """The virtual servo device cannot be set up or run (pseudo-terminal, link, configuration)."""
