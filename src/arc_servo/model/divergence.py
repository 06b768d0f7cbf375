"""When a simulated loop counts as diverged: one rule for the simulator, plant_sim and the virtual drive.

A loop has diverged when

* computing a sample raised an arithmetic error (``OverflowError``, ``FloatingPointError``,
  ``ZeroDivisionError``) or a math-domain ``ValueError`` (``sqrt(-1)``, ``sin(inf)``), or
* a state component or the command is non-finite or beyond :data:`DIVERGENCE_LIMIT`.

Any other exception, a :class:`~arc_servo.errors.ModelError` or any other ``ValueError``
included, is a bug or a bad input, not a blow-up, and must propagate. Callers catch
:data:`DIVERGENCE_ERRORS` and re-raise what :func:`is_divergence` rejects::

    try:
        plant.advance(dt)
    except DIVERGENCE_ERRORS as exc:
        if not is_divergence(exc):
            raise
        ...                                   # stop the run: diverged
"""

from __future__ import annotations

from typing import Iterable

from ..contract import ABSURD

__all__ = ['DIVERGENCE_ERRORS', 'DIVERGENCE_LIMIT', 'beyond_limit', 'is_divergence']

DIVERGENCE_LIMIT = ABSURD
"""|x_i| or |u| above this (or non-finite) counts as divergence (the contract's absurd value)."""

DIVERGENCE_ERRORS = (OverflowError, FloatingPointError, ZeroDivisionError, ValueError)
"""Exceptions to catch around the plant/controller math; :func:`is_divergence` sorts them."""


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
        True if the loop has diverged by this sample.
    """
    lim = DIVERGENCE_LIMIT
    return not all(-lim <= v <= lim for v in values)     # False for NaN too
