"""The plant class (1): x⁽ⁿ⁾ = Σ a_i Y_i(x) + b w + Δ(x, t), with w = B(u) the backlash (2).

A plant is described by a :class:`PlantSpec` (order n, the regressors Y_i and the
disturbance Δ as formulas) and :class:`PlantParams` (the true, unknown a_i, b, backlash,
initial conditions). :meth:`PlantSpec.compile` turns the formulas into functions for one
back-end; the same compiled regressors serve the plant and the controller, which knows
Y_i (Section II) but not a_i, b, m, B_r, B_l.

Integration: fixed-step classical RK4 with ``substeps`` steps per control period, the
backlash output w held constant over the period (zero-order hold of u, and w a static
function of the held u). The state is in companion form x = [x, ẋ, …, x⁽ⁿ⁻¹⁾].
"""

from __future__ import annotations

import ast
import copy
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

from ..errors import ModelError
from .backlash import BacklashParams, gap_mask, model_error, play
from .expressions import CONSTANTS, compile_function, parse, state_names
from .ops import SCALAR, Ops

__all__ = ['CompiledPlant', 'Plant', 'PlantParams', 'PlantSpec']


@dataclass(frozen=True)
class PlantSpec:
    """Structure of a plant of class (1): what the controller is allowed to know.

    Attributes:
        order: n ≥ 1.
        regressors: Formulas of Y_1 … Y_p in ``x1 … xn``.
        disturbance: Formula of Δ(x, t) in ``x1 … xn`` and ``t`` (truth only).
    """

    order: int
    regressors: tuple[str, ...]
    disturbance: str = '0'

    def __post_init__(self) -> None:
        if not isinstance(self.order, int) or self.order < 1:
            raise ModelError(f'plant order must be an integer >= 1, got {self.order!r}')
        regs = tuple(parse(r, self.order, field=f'plant.regressors[{i}]', allow_t=False)
                     for i, r in enumerate(self.regressors))
        object.__setattr__(self, 'regressors', regs)
        object.__setattr__(self, 'disturbance',
                           parse(self.disturbance, self.order, field='plant.disturbance', allow_t=True))

    @property
    def p(self) -> int:
        """Number of regressors."""
        return len(self.regressors)

    def compile(self, ops: Ops = SCALAR) -> CompiledPlant:
        """Compile the formulas for back-end ``ops``.

        Args:
            ops: :data:`~arc_servo.model.ops.SCALAR` or :data:`~arc_servo.model.ops.ARRAY`.

        Returns:
            The compiled functions.
        """
        return CompiledPlant.build(self, ops)


@dataclass
class CompiledPlant:
    """Functions generated from a :class:`PlantSpec` for one back-end.

    Attributes:
        spec: The source spec.
        ops: Back-end.
        regressors: ``Y(x1, …, xn) -> (Y_1, …, Y_p)``.
        disturbance: ``Δ(t, x1, …, xn)``.
        accel: ``F(t, x1, …, xn, w, a_1, …, a_p, b)`` = x⁽ⁿ⁾.
        rk4: ``rk4(t, h, x1, …, xn, w, a_1, …, a_p, b) -> (x1, …, xn)``: one RK4 step.
    """

    spec: PlantSpec
    ops: Ops
    regressors: Callable[..., tuple[Any, ...]]
    disturbance: Callable[..., Any]
    accel: Callable[..., Any]
    rk4: Callable[..., tuple[Any, ...]]

    @classmethod
    def build(cls, spec: PlantSpec, ops: Ops) -> CompiledPlant:
        """Generate and compile the functions (see the class docstring)."""
        n, p = spec.order, spec.p
        xs = state_names(n)
        a_s = [f'a{i + 1}' for i in range(p)]
        regressors = _compile_regressors(spec, ops)
        disturbance = compile_function(['t', *xs], f'({spec.disturbance}) + 0.0 * x1', ops,
                                       name='disturbance')
        terms = [f'{a} * ({r})' for a, r in zip(a_s, spec.regressors, strict=True)]
        accel_body = ' + '.join([*terms, 'b * w', f'({spec.disturbance})'])
        accel_args = ['t', *xs, 'w', *a_s, 'b']
        accel = compile_function(accel_args, accel_body, ops, name='accel')
        rk4 = _compile_rk4(spec, ops)
        return cls(spec, ops, regressors, disturbance, accel, rk4)


class _Rename(ast.NodeTransformer):
    """Replace names (x1 … xn, t) by other names."""

    def __init__(self, mapping: dict[str, str]) -> None:
        self.mapping = mapping

    def visit_Name(self, node: ast.Name) -> ast.AST:
        new = self.mapping.get(node.id)
        return ast.Name(new, ast.Load()) if new is not None else node


def _expr(source: str, mapping: dict[str, str] | None = None) -> ast.expr:
    tree = ast.parse(source, mode='eval').body
    return _Rename(mapping).visit(tree) if mapping else tree


def _cse_function(name: str, args: Sequence[str], statements: Sequence[tuple[str, ast.expr]],
                  result: ast.expr, ops: Ops, extra: dict[str, Any] | None = None) -> Callable[..., Any]:
    """Compile straight-line code, computing each repeated subexpression once.

    ``statements`` assign names once each (single assignment), so two syntactically equal
    subtrees have equal values: the second one is replaced by a local holding the first.
    Every remaining expression keeps its tree, i.e. the same floating-point operations in
    the same order; only duplicates are dropped. (The formulas are white-listed pure
    arithmetic and functions, see :mod:`arc_servo.model.expressions`.)
    """
    counts: dict[str, int] = {}

    def count(node: ast.AST) -> None:
        if isinstance(node, (ast.Name, ast.Constant)):
            return
        key = ast.dump(node)
        counts[key] = counts.get(key, 0) + 1
        if counts[key] == 1:          # nested parts of a repeat are computed with it, once
            for child in ast.iter_child_nodes(node):
                if isinstance(child, ast.expr):
                    count(child)

    for _, e in statements:
        count(e)
    count(result)
    lines: list[str] = []
    hoisted: dict[str, str] = {}

    class Emit(ast.NodeTransformer):
        def generic_visit(self, node: ast.AST) -> ast.AST:
            if not isinstance(node, ast.expr) or isinstance(node, (ast.Name, ast.Constant)):
                return node
            key = ast.dump(node)
            if key in hoisted:
                return ast.Name(hoisted[key], ast.Load())
            node = super().generic_visit(node)
            if counts.get(key, 0) > 1 and not isinstance(node, ast.Tuple):
                tmp = f'_c{len(hoisted)}'
                lines.append(f'    {tmp} = {ast.unparse(node)}')
                hoisted[key] = tmp
                return ast.Name(tmp, ast.Load())
            return node

    emit = Emit()
    for target, e in statements:
        e = emit.visit(copy.deepcopy(e))
        lines.append(f'    {target} = {ast.unparse(e)}')
    res = emit.visit(copy.deepcopy(result))
    lines.append(f'    return {ast.unparse(res)}')
    src = f'def {name}({", ".join(args)}):\n' + '\n'.join(lines) + '\n'
    namespace: dict[str, Any] = dict(ops.functions)
    namespace.update(CONSTANTS)
    namespace.update(extra or {})
    exec(compile(src, f'<arc_servo:{name}>', 'exec'), namespace)  # noqa: S102 - white-listed formulas
    fn = namespace[name]
    fn.source = src
    return fn


def _compile_regressors(spec: PlantSpec, ops: Ops) -> Callable[..., tuple[Any, ...]]:
    """``Y(x1, …, xn) -> (Y_1, …, Y_p)`` with shared subexpressions computed once."""
    body = _expr('(' + ''.join(f'({r}), ' for r in spec.regressors) + ')')
    return _cse_function('regressors', state_names(spec.order), [], body, ops)


def _compile_rk4(spec: PlantSpec, ops: Ops) -> Callable[..., tuple[Any, ...]]:
    """Generate an unrolled RK4 step for the companion-form system of order n.

    The right-hand side F (the ``accel`` formula) is inlined into the four stages and
    subexpressions shared between them (b·w, Δ at t + h/2 for stages 2 and 3, …) or inside
    one formula are computed once (:func:`_cse_function`). Each stage evaluates exactly the
    operations ``accel`` would, so the step is bit-identical to calling ``accel``; it saves
    the calls and the repeats, which dominate the cost on floats (a 1 kHz loop) and the
    number of array operations on a batch.
    """
    n, p = spec.order, spec.p
    xs = state_names(n)
    a_s = [f'a{i + 1}' for i in range(p)]
    terms = [f'{a} * ({r})' for a, r in zip(a_s, spec.regressors, strict=True)]
    accel_src = ' + '.join([*terms, 'b * w', f'({spec.disturbance})'])
    stmts: list[tuple[str, ast.expr]] = [('hh', _expr('0.5 * h'))]

    def stage(k: int, tt: str, ys: list[str]) -> None:
        # dx_i/dt = x_{i+1} (i < n), dx_n/dt = F(...)
        for i in range(n - 1):
            stmts.append((f'k{k}_{i}', _expr(ys[i + 1])))
        mapping = dict(zip(xs, ys, strict=True))
        mapping['t'] = tt
        stmts.append((f'k{k}_{n - 1}', _expr(accel_src, mapping)))

    stage(1, 't', xs)
    for k, (coef, tt) in enumerate((('hh', 't2'), ('hh', 't2'), ('h', 't4')), start=2):
        if k == 2:
            stmts.append(('t2', _expr('t + hh')))
        if k == 4:
            stmts.append(('t4', _expr('t + h')))
        ys = [f'y{k}_{i}' for i in range(n)]
        for i in range(n):
            stmts.append((ys[i], _expr(f'{xs[i]} + {coef} * k{k - 1}_{i}')))
        stage(k, tt, ys)
    outs = [f'{xs[i]} + h / 6.0 * (k1_{i} + 2.0 * k2_{i} + 2.0 * k3_{i} + k4_{i})' for i in range(n)]
    result = _expr('(' + ''.join(f'{o}, ' for o in outs) + ')')
    return _cse_function('rk4', ['t', 'h', *xs, 'w', *a_s, 'b'], stmts, result, ops)


@dataclass(frozen=True)
class PlantParams:
    """True (unknown to the controller) parameters and initial conditions of a plant.

    Attributes:
        a: a_1 … a_p.
        b: Control gain b > 0.
        backlash: Backlash (2).
        x0: Initial state [x(0), ẋ(0), …].
        w0: Initial backlash output w(0).
        u0: Initial command u(0).
    """

    a: tuple[float, ...]
    b: float
    backlash: BacklashParams
    x0: tuple[float, ...]
    w0: float = 0.0
    u0: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, 'a', tuple(float(v) for v in self.a))
        object.__setattr__(self, 'x0', tuple(float(v) for v in self.x0))
        vals = [*self.a, self.b, *self.x0, self.w0, self.u0]
        if not all(math.isfinite(v) for v in vals):
            raise ModelError('plant parameters and initial conditions must be finite')
        if self.b <= 0:
            raise ModelError(f'b must be > 0 (its sign is known, Section II), got {self.b}')
        bl = self.backlash
        lo, hi = bl.lower(self.u0), bl.upper(self.u0)
        if not lo <= self.w0 <= hi:
            raise ModelError(f'w(0)={self.w0} must lie in [{lo}, {hi}] for u(0)={self.u0}')


@dataclass
class Plant:
    """A simulated plant: backlash followed by the dynamics (1), integrated with RK4.

    For the batch simulator the parameters and state are arrays of shape ``(N,)`` and
    ``ops`` is :data:`~arc_servo.model.ops.ARRAY`; the code is the same.

    Args:
        compiled: Functions of the spec for this back-end.
        a: a_i (floats or arrays).
        b: b.
        m: Backlash slope.
        B_r: Backlash right crossing.
        B_l: Backlash left crossing.
        x0: Initial state components.
        w0: Initial backlash output.
        u0: Initial command.
        h_max: Largest RK4 step (control period / substeps).
    """

    compiled: CompiledPlant
    a: tuple[Any, ...]
    b: Any
    m: Any
    B_r: Any
    B_l: Any
    x0: tuple[Any, ...]
    w0: Any
    u0: Any
    h_max: float
    t: float = 0.0
    x: tuple[Any, ...] = field(init=False)
    w: Any = field(init=False)
    u: Any = field(init=False)

    def __post_init__(self) -> None:
        if not self.h_max > 0:
            raise ModelError(f'h_max must be > 0, got {self.h_max}')
        self.x = tuple(self.x0)
        self.w = self.w0
        self.u = self.u0

    @classmethod
    def from_params(cls, spec: PlantSpec, params: PlantParams, *, period: float, substeps: int,
                    ops: Ops = SCALAR) -> Plant:
        """Build a single plant from true parameters.

        Args:
            spec: Plant structure.
            params: True parameters.
            period: Control period T (seconds).
            substeps: RK4 steps per period (≥ 1).
            ops: Back-end.

        Returns:
            The plant at t = 0.

        Raises:
            ModelError: Bad period, substeps or parameter count.
        """
        if substeps < 1 or period <= 0:
            raise ModelError('need period > 0 and substeps >= 1')
        if len(params.a) != spec.p or len(params.x0) != spec.order:
            raise ModelError(f'need {spec.p} values of a and {spec.order} of x0')
        bl = params.backlash
        return cls(spec.compile(ops), params.a, params.b, bl.m, bl.B_r, bl.B_l, params.x0,
                   params.w0, params.u0, period / substeps)

    def apply(self, u: Any) -> Any:
        """Pass a new command sample through the backlash (2); returns w, held until the next."""
        self.u = u
        self.w = play(self.w, u, self.m, self.B_r, self.B_l, self.compiled.ops)
        return self.w

    def advance(self, dt: float) -> None:
        """Integrate over ``dt`` with w held, in RK4 steps no longer than ``h_max``.

        A realtime plant calls this with the real elapsed time, which may be several
        periods after a stall; the step count grows so accuracy does not degrade.
        """
        if not dt > 0:
            raise ModelError(f'dt must be > 0, got {dt}')
        steps = max(1, math.ceil(dt / self.h_max - 1e-9))
        h = dt / steps
        rk4, t, x = self.compiled.rk4, self.t, self.x
        for i in range(steps):
            x = rk4(t + i * h, h, *x, self.w, *self.a, self.b)
        self.x = x
        self.t = t + dt

    @property
    def d_b(self) -> Any:
        """Backlash model error d_b = w − m u (3)."""
        return model_error(self.w, self.u, self.m)

    def disturbance(self) -> Any:
        """Δ(x, t) at the current state and time."""
        return self.compiled.disturbance(self.t, *self.x)

    def in_gap(self, tol: float = 1e-12) -> Any:
        """Whether w lies strictly inside the backlash band (u traversing the gap)."""
        return gap_mask(self.w, self.u, self.m, self.B_r, self.B_l, tol)


