"""Safe compilation of the plant expressions of a scenario file.

A scenario defines the regressors Y_i(x) of (1) and the disturbance Δ(x, t) as short
formulas (``"x2 * sin(x1)"``). They are parsed with :mod:`ast`, checked against a white
list (numbers, ``x1 … xn``, ``t``, ``pi``, ``e``, arithmetic and the functions of
:mod:`arc_servo.model.ops`), and compiled into one Python function per back-end, so the same
formula runs on floats in a node and on arrays in the batch simulator.
"""

from __future__ import annotations

import ast
import math
from typing import Any, Callable, Sequence

from ..errors import ExpressionError
from .ops import ARRAY, SCALAR, Ops

__all__ = ['CONSTANTS', 'compile_function', 'state_names']

_BINOPS = (ast.Add, ast.Sub, ast.Mult, ast.Div, ast.Pow)
_UNOPS = (ast.UAdd, ast.USub)
CONSTANTS = {'pi': math.pi, 'e': math.e}
"""Named constants a formula may use."""


def _check(node: ast.AST, names: set[str], field: str, source: str) -> None:
    """Raise ExpressionError unless every node of the tree is white-listed."""
    for sub in ast.walk(node):
        if isinstance(sub, (ast.Expression, ast.Load)) or isinstance(sub, _BINOPS + _UNOPS):
            continue
        if isinstance(sub, ast.BinOp) and isinstance(sub.op, _BINOPS):
            continue
        if isinstance(sub, ast.UnaryOp) and isinstance(sub.op, _UNOPS):
            continue
        if isinstance(sub, ast.Constant) and type(sub.value) in (int, float):
            continue
        if isinstance(sub, ast.Call):
            if not isinstance(sub.func, ast.Name) or sub.func.id not in SCALAR.functions:
                raise ExpressionError(field, f'call not allowed in {source!r}; allowed functions: '
                                      f'{", ".join(sorted(SCALAR.functions))}')
            if sub.keywords:
                raise ExpressionError(field, f'keyword arguments not allowed in {source!r}')
            continue
        if isinstance(sub, ast.Name):
            if sub.id in names or sub.id in CONSTANTS or sub.id in SCALAR.functions:
                continue
            raise ExpressionError(field, f'unknown name {sub.id!r} in {source!r}; '
                                  f'allowed: {", ".join(sorted(names | set(CONSTANTS)))}')
        raise ExpressionError(field, f'{type(sub).__name__} not allowed in {source!r}')


def state_names(n: int) -> list[str]:
    """Return the names ``x1 … xn`` a formula may use for the state."""
    return [f'x{i + 1}' for i in range(n)]


def parse(source: str, n: int, *, field: str, allow_t: bool) -> str:
    """Validate one formula and return it normalised (as Python source).

    Args:
        source: The formula text.
        n: Plant order (the formula may use ``x1 … xn``).
        field: Scenario field name, for error messages.
        allow_t: Whether ``t`` may appear.

    Returns:
        The formula, unparsed from its syntax tree.

    Raises:
        ExpressionError: Syntax error or a name/construct outside the white list.
    """
    if not isinstance(source, (str, int, float)) or isinstance(source, bool):
        raise ExpressionError(field, f'expected a formula string, got {type(source).__name__}')
    text = str(source)
    try:
        tree = ast.parse(text, mode='eval')
    except SyntaxError as exc:
        raise ExpressionError(field, f'syntax error in {text!r}: {exc.msg}') from None
    names = set(state_names(n)) | ({'t'} if allow_t else set())
    _check(tree, names, field, text)
    return ast.unparse(tree)


def compile_function(args: Sequence[str], body: str, ops: Ops, *, name: str) -> Callable[..., Any]:
    """Compile ``def name(*args): return body`` against the functions of ``ops``.

    Args:
        args: Argument names.
        body: A validated Python expression (tuples allowed).
        ops: Back-end whose functions the expression calls.
        name: Function name (shows in tracebacks).

    Returns:
        The compiled function.
    """
    src = f'def {name}({", ".join(args)}):\n    return {body}\n'
    namespace: dict[str, Any] = dict(ops.functions)
    namespace.update(CONSTANTS)
    exec(compile(src, f'<arc_servo:{name}>', 'exec'), namespace)  # noqa: S102 - white-listed above
    return namespace[name]


def backends() -> tuple[Ops, Ops]:
    """Return the two back-ends every formula is compiled for."""
    return SCALAR, ARRAY
