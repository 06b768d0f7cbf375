"""Elementwise math back-ends, so one implementation of the math serves one plant or many.

Every model and control law in the library is written once against an *ops* object.
:data:`SCALAR` runs it on Python floats (fast for a single 1 kHz loop: no small-array
overhead); :data:`ARRAY` runs the same code on NumPy arrays of shape ``(N,)``, one
element per plant, for the batch simulator. Nothing else differs between the two paths.
"""

from __future__ import annotations

import math
from typing import Any, Callable, Sequence

import numpy as np

__all__ = ['ARRAY', 'SCALAR', 'ArrayOps', 'Ops', 'ScalarOps']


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
        """v limited to [lo, hi], elementwise."""
        raise NotImplementedError

    @staticmethod
    def minimum(a: Any, b: Any) -> Any:  # pragma: no cover - overridden
        """The smaller of a and b, elementwise."""
        raise NotImplementedError

    @staticmethod
    def maximum(a: Any, b: Any) -> Any:  # pragma: no cover - overridden
        """The larger of a and b, elementwise."""
        raise NotImplementedError

    @staticmethod
    def where(cond: Any, a: Any, b: Any) -> Any:  # pragma: no cover - overridden
        """a where cond holds, else b, elementwise."""
        raise NotImplementedError

    @staticmethod
    def sqrt(v: Any) -> Any:  # pragma: no cover - overridden
        """√v, elementwise."""
        raise NotImplementedError

    # Vector helpers. A *vector* (ϑ̂, φ, Γ, the box ends) is a tuple of floats on SCALAR and
    # a (q, N) array on ARRAY (row i = component i of every plant; constants are (q, 1)).
    # Each helper is one formula with a float loop and a whole-array version that performs
    # the same operations in the same order (reductions run over the rows one after the
    # other, as the float loop does), so both back-ends round identically.

    @staticmethod
    def vec(items: Sequence[Any]) -> Any:  # pragma: no cover - overridden
        """Pack components (floats, or (N,) arrays) into a vector."""
        raise NotImplementedError

    @staticmethod
    def cvec(values: Sequence[float]) -> Any:  # pragma: no cover - overridden
        """A constant vector (the same for every plant)."""
        raise NotImplementedError

    @staticmethod
    def vmul3(a: Any, b: Any, c: Any) -> Any:  # pragma: no cover - overridden
        """Componentwise (a_i * b_i) * c, c one value per plant."""
        raise NotImplementedError

    @staticmethod
    def vclip_axpy(x: Any, alpha: float, y: Any, lo: Any, hi: Any) -> Any:  # pragma: no cover
        """Componentwise clip(x_i + alpha * y_i, lo_i, hi_i)."""
        raise NotImplementedError

    @staticmethod
    def neg_dot(a: Any, b: Any) -> Any:  # pragma: no cover - overridden
        """−aᵀb, accumulated as ((0 − a_1 b_1) − a_2 b_2) − … ."""
        raise NotImplementedError

    @staticmethod
    def sum_sq(v: Any) -> Any:  # pragma: no cover - overridden
        """Σ v_i², accumulated left to right."""
        raise NotImplementedError

    @staticmethod
    def slack_abs_sum(h0: Any, x: Any, lo: Any, hi: Any, v: Any) -> Any:  # pragma: no cover
        """h0 + Σ max(x_i − lo_i, hi_i − x_i)·|v_i|, accumulated left to right."""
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


def _svec(items: Sequence[Any]) -> tuple[Any, ...]:
    return tuple(items)


def _scvec(values: Sequence[float]) -> tuple[float, ...]:
    return tuple(float(v) for v in values)


# The vector helpers run every control step: they zip with strict=False, since the sizes are
# fixed (and checked) when a controller is built, and a strict zip costs a few per cent of a step.


def _svmul3(a: Sequence[float], b: Sequence[float], c: float) -> list[float]:
    return [x * y * c for x, y in zip(a, b, strict=False)]


def _svclip_axpy(x: Sequence[float], alpha: float, y: Sequence[float], lo: Sequence[float],
                 hi: Sequence[float]) -> tuple[float, ...]:
    return tuple(_sclip(xi + alpha * yi, lo_i, hi_i) for xi, yi, lo_i, hi_i in zip(x, y, lo, hi, strict=False))


def _sneg_dot(a: Sequence[float], b: Sequence[float]) -> float:
    acc = 0.0
    for x, y in zip(a, b, strict=False):
        acc = acc - x * y
    return acc


def _ssum_sq(v: Sequence[float]) -> float:
    acc = 0.0      # what sum() does on Python 3.11 (3.12 compensates); explicit, so stable
    for f in v:
        acc = acc + f * f
    return acc


def _sslack_abs_sum(h0: float, x: Sequence[float], lo: Sequence[float], hi: Sequence[float],
                    v: Sequence[float]) -> float:
    h = h0
    for xi, lo_i, hi_i, vi in zip(x, lo, hi, v, strict=False):
        a, b = xi - lo_i, hi_i - xi
        h = h + (a if a > b else b) * abs(vi)
    return h


def _aclip(v: Any, lo: Any, hi: Any) -> Any:
    return np.minimum(np.maximum(v, lo), hi)


def _asat(v: Any) -> Any:
    return np.minimum(np.maximum(v, -1.0), 1.0)


def _avec(items: Sequence[Any]) -> np.ndarray:
    if isinstance(items, np.ndarray):
        return items if items.ndim >= 2 else items.reshape(-1, 1)
    shape: tuple[int, ...] = (1,)
    for v in items:
        sh = np.shape(v)
        if len(sh) > 0 and sh != (1,):
            shape = sh
            break
    out = np.empty((len(items), *shape))
    for i, v in enumerate(items):
        out[i] = v
    return out


def _acvec(values: Sequence[float]) -> np.ndarray:
    return np.array(values, dtype=float).reshape(-1, 1)


def _avmul3(a: Any, b: Any, c: Any) -> np.ndarray:
    return np.multiply(a, b) * c


def _col(v: Any) -> Any:
    """Constants given as a flat sequence (one value per component) become a (q, 1) column."""
    return v if isinstance(v, np.ndarray) and v.ndim == 2 else _acvec(v)


def _avclip_axpy(x: Any, alpha: float, y: Any, lo: Any, hi: Any) -> np.ndarray:
    # the float version's clip: lo if v < lo else (hi if v > hi else v) = min(max(v, lo), hi)
    v = np.multiply(alpha, y)
    v += x
    np.maximum(v, _col(lo), out=v)
    return np.minimum(v, _col(hi), out=v)


def _aneg_dot(a: Any, b: Any) -> np.ndarray:
    # ((0 − p_1) − p_2) − … equals −((p_1 + p_2) + …) exactly (rounding is odd-symmetric;
    # only the sign of an all-zero result can differ); np.add.reduce over axis 0 adds the
    # rows one after the other, like the float loop.
    return -np.add.reduce(np.multiply(a, b), axis=0)


def _asum_sq(v: Any) -> np.ndarray:
    v = np.asarray(v)
    return np.add.reduce(v * v, axis=0)


def _aslack_abs_sum(h0: Any, x: Any, lo: Any, hi: Any, v: Any) -> np.ndarray:
    lo, hi = _col(lo), _col(hi)
    a = np.subtract(x, lo)
    b = np.subtract(hi, x)
    np.maximum(a, b, out=a)
    a *= np.abs(v)
    if np.ndim(h0) == 0:
        return np.add.reduce(a, axis=0, initial=h0)
    out = h0 + a[0]
    for row in a[1:]:
        out += row
    return out


# The two back-ends side by side, one row per name: (float version, array version).
_OPERATIONS: dict[str, tuple[Callable[..., Any], Callable[..., Any]]] = {
    'clip': (_sclip, _aclip), 'minimum': (_smin, np.minimum), 'maximum': (_smax, np.maximum),
    'where': (_swhere, np.where), 'sqrt': (math.sqrt, np.sqrt), 'vec': (_svec, _avec),
    'cvec': (_scvec, _acvec), 'vmul3': (_svmul3, _avmul3), 'vclip_axpy': (_svclip_axpy, _avclip_axpy),
    'neg_dot': (_sneg_dot, _aneg_dot), 'sum_sq': (_ssum_sq, _asum_sq),
    'slack_abs_sum': (_sslack_abs_sum, _aslack_abs_sum),
}
# What a formula in a scenario file may call, in the same two columns.
_FORMULA_FUNCTIONS: dict[str, tuple[Callable[..., Any], Callable[..., Any]]] = {
    'sin': (math.sin, np.sin), 'cos': (math.cos, np.cos), 'tan': (math.tan, np.tan),
    'exp': (math.exp, np.exp), 'log': (math.log, np.log), 'sqrt': (math.sqrt, np.sqrt),
    'tanh': (math.tanh, np.tanh), 'sinh': (math.sinh, np.sinh), 'cosh': (math.cosh, np.cosh),
    'atan': (math.atan, np.arctan), 'atan2': (math.atan2, np.arctan2),
    'asin': (math.asin, np.arcsin), 'acos': (math.acos, np.arccos),
    'abs': (abs, np.abs), 'sign': (_ssign, np.sign), 'sat': (_ssat, _asat),
    'min': (_smin, np.minimum), 'max': (_smax, np.maximum),
}
_FLOAT, _ARRAY = 0, 1       # the columns


def _install(cls: type[Ops], column: int) -> type[Ops]:
    """Give a back-end class its column of the tables (static methods and ``functions``)."""
    for name, impls in _OPERATIONS.items():
        setattr(cls, name, staticmethod(impls[column]))
    cls.functions = {name: impls[column] for name, impls in _FORMULA_FUNCTIONS.items()}
    return cls


class ScalarOps(Ops):
    """Python-float back-end (math module)."""

    name = 'scalar'


class ArrayOps(Ops):
    """NumPy back-end: every value is an array of shape ``(N,)`` (or broadcastable)."""

    name = 'array'


_install(ScalarOps, _FLOAT)
_install(ArrayOps, _ARRAY)
SCALAR = ScalarOps()
ARRAY = ArrayOps()
