"""Elementwise math back-ends, so one implementation of the math serves one plant or many.

Every model and control law in the library is written once against an *ops* object.
:data:`SCALAR` runs it on Python floats (fast for a single 1 kHz loop: no small-array
overhead); :data:`ARRAY` runs the same code on NumPy arrays of shape ``(N,)``, one
element per plant, for the batch simulator. Nothing else differs between the two paths.
"""

from __future__ import annotations

import math
from typing import Any, Callable

import numpy as np


class Ops:
    """Namespace of elementwise functions used by the library's math.

    Attributes:
        name: ``'scalar'`` or ``'array'``.
        functions: Functions an expression in a scenario file may call.
    """

    name: str = ''
    functions: dict[str, Callable[..., Any]] = {}

    @staticmethod
    def clip(v: Any, lo: Any, hi: Any) -> Any:  # pragma: no cover - overridden
        raise NotImplementedError

    @staticmethod
    def minimum(a: Any, b: Any) -> Any:  # pragma: no cover - overridden
        raise NotImplementedError

    @staticmethod
    def maximum(a: Any, b: Any) -> Any:  # pragma: no cover - overridden
        raise NotImplementedError

    @staticmethod
    def where(cond: Any, a: Any, b: Any) -> Any:  # pragma: no cover - overridden
        raise NotImplementedError


def _sclip(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else (hi if v > hi else v)


def _smin(a: float, b: float) -> float:
    return a if a < b else b


def _smax(a: float, b: float) -> float:
    return a if a > b else b


def _swhere(cond: bool, a: float, b: float) -> float:
    return a if cond else b


def _ssign(v: float) -> float:
    return (v > 0.0) - (v < 0.0)


def _ssat(v: float) -> float:
    return -1.0 if v < -1.0 else (1.0 if v > 1.0 else v)


class ScalarOps(Ops):
    """Python-float back-end (math module)."""

    name = 'scalar'
    clip = staticmethod(_sclip)
    minimum = staticmethod(_smin)
    maximum = staticmethod(_smax)
    where = staticmethod(_swhere)
    sqrt = staticmethod(math.sqrt)
    functions = {
        'sin': math.sin, 'cos': math.cos, 'tan': math.tan, 'exp': math.exp, 'log': math.log,
        'sqrt': math.sqrt, 'tanh': math.tanh, 'sinh': math.sinh, 'cosh': math.cosh,
        'atan': math.atan, 'atan2': math.atan2, 'asin': math.asin, 'acos': math.acos,
        'abs': abs, 'sign': _ssign, 'sat': _ssat, 'min': _smin, 'max': _smax,
    }


def _aclip(v: Any, lo: Any, hi: Any) -> Any:
    return np.minimum(np.maximum(v, lo), hi)


def _asat(v: Any) -> Any:
    return np.minimum(np.maximum(v, -1.0), 1.0)


class ArrayOps(Ops):
    """NumPy back-end: every value is an array of shape ``(N,)`` (or broadcastable)."""

    name = 'array'
    clip = staticmethod(_aclip)
    minimum = staticmethod(np.minimum)
    maximum = staticmethod(np.maximum)
    where = staticmethod(np.where)
    sqrt = staticmethod(np.sqrt)
    functions = {
        'sin': np.sin, 'cos': np.cos, 'tan': np.tan, 'exp': np.exp, 'log': np.log,
        'sqrt': np.sqrt, 'tanh': np.tanh, 'sinh': np.sinh, 'cosh': np.cosh,
        'atan': np.arctan, 'atan2': np.arctan2, 'asin': np.arcsin, 'acos': np.arccos,
        'abs': np.abs, 'sign': np.sign, 'sat': _asat, 'min': np.minimum, 'max': np.maximum,
    }


SCALAR = ScalarOps()
ARRAY = ArrayOps()
