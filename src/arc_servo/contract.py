"""Topic contract of the arc-servo servo loop.

This module is the interface a hardware driver (or any other node) has to
meet to take part in the servo loop or to be recorded and evaluated.

Message type
    Every servo topic uses ``std_msgs/msg/Float64MultiArray`` (:data:`MSGTYPE`)
    with exactly one layout dimension:

    - ``layout.dim[0].label``: the field names, in order, comma-separated,
      without spaces, e.g. ``'t,x1,x2'``.
    - ``layout.dim[0].size``: the number of fields (= ``len(data)``).
    - ``layout.dim[0].stride``: equal to ``size``.
    - ``layout.data_offset``: 0.
    - ``data``: one float64 value per field, in label order.

    The first field is always ``t``: seconds since the experiment started.

Symbols
    ``n`` is the plant order (number of states), ``p`` the number of
    regressors of the controller.

Topics
    =================================  ===================================================
    topic                              fields
    =================================  ===================================================
    ``/servo/desired``                 ``t,yd,yd_d1,...,yd_d{n}``: desired output y_d and
                                       its derivatives y_d^(1) ... y_d^(n)
    ``/servo/state``                   ``t,x1,...,x{n}``: measured plant state
    ``/servo/command``                 ``t,u,t_state``: control input u and the ``t`` of
                                       the state sample it was computed from
    ``/servo/controller/diagnostics``  ``t,s,u_a,u_s1,u_s2,theta1,...,theta{p+2},envelope,eps_eff,stale``:
                                       error variable s, model compensation u_a, robust
                                       terms u_s1 and u_s2, parameter estimates
                                       theta_hat_1 ... theta_hat_{p+2}, the
                                       guaranteed error envelope (bound on |s|), the
                                       epsilon with which (17) holds for the sample;
                                       stale-input flags
    ``/servo/plant/truth``             ``t,u_applied,w,d_b,Delta``: input actually applied
                                       and the ground-truth disturbance / uncertainty
                                       terms of the plant model (simulation only; a
                                       hardware driver does not publish it)
    ``/clock``                         ``rosgraph_msgs/msg/Clock`` (simulated time only)
    ``/servo/plant/timing``            ``t,dt,on_time,fresh,latency,cmd_age,late_total,
                                       invalid_total,safe,watchdog_trips,limited_total``:
                                       cycle timing and safety layer of a realtime
                                       plant side, optional
                                       (:mod:`arc_servo.analysis.loopstats`)
    ``/servo/start``                   ``std_msgs/msg/Int64``, latched: t = 0 of the
                                       experiment in ROS-time nanoseconds
    ``/servo/done``                    ``std_msgs/msg/Int64``, latched: the plant side
                                       finished the run (number of steps)
    =================================  ===================================================

A hardware driver publishes ``/servo/state`` and subscribes to
``/servo/command``; everything else is produced by the arc-servo nodes.

Rules a subscriber enforces (and a publisher must meet): the label and size as above
(:class:`LayoutCheck`; a stride of 0, left unset, is accepted too), every value finite and
at most :data:`ABSURD` in magnitude, t never decreasing. One exception: a controller that
promises no Theorem-1 bound (no robust term, the baselines) publishes ``envelope`` NaN and
``eps_eff`` inf.

QoS: publishers offer reliable. Writers of recorded topics keep 5000 samples, so a recorder
that is a few seconds behind can still be repaired. ``/servo/desired`` is transient-local
(depth 2000): the reference is published ahead of time, and the recorder (and a lockstep
controller) that matches late must still get it; its publisher must therefore offer
transient-local durability. In realtime the loop's own readers (state and reference at the
controller, command at the plant side) are best effort, state and command keep-last 1: a
reliable reader holds every sample behind a lost one until it is repaired, and a servo
loop wants the newest sample, not a repaired old one.

"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from .errors import ContractError

if TYPE_CHECKING:
    from collections.abc import Sequence

MSGTYPE = 'std_msgs/msg/Float64MultiArray'
"""Message type of every servo topic."""

CLOCK_MSGTYPE = 'rosgraph_msgs/msg/Clock'
"""Message type of :data:`TOPIC_CLOCK`."""

TOPIC_DESIRED = '/servo/desired'
TOPIC_STATE = '/servo/state'
TOPIC_COMMAND = '/servo/command'
TOPIC_DIAGNOSTICS = '/servo/controller/diagnostics'
STALE_STATE = 1
"""Diagnostics ``stale`` flag: the state sample was older than the controller's ``stale_timeout``."""
STALE_DESIRED = 2
"""Diagnostics ``stale`` flag: no reference sample within ``stale_timeout`` of the state's t
(the reference was extrapolated further)."""
TOPIC_TRUTH = '/servo/plant/truth'
TOPIC_CLOCK = '/clock'
TOPIC_ROS_DIAGNOSTICS = '/diagnostics'
"""Where every loop node publishes its health once a second (ROS convention, as diagnostic_updater)."""
DIAGNOSTICS_MSGTYPE = 'diagnostic_msgs/msg/DiagnosticArray'
"""Message type of :data:`TOPIC_ROS_DIAGNOSTICS` (levels and rules: :mod:`arc_servo.health`)."""

SEPARATOR = ','
"""Separator of the field names in ``layout.dim[0].label``."""

ABSURD = 1e12
"""Largest magnitude a field may have: a subscriber drops a message with a larger (or
non-finite) value, and the simulator calls a run diverged past it."""

TOPIC_PLANT_TIMING = '/servo/plant/timing'
PLANT_TIMING_FIELDS = ('t', 'dt', 'on_time', 'fresh', 'latency', 'cmd_age', 'late_total', 'invalid_total',
                       'safe', 'watchdog_trips', 'limited_total')
"""Cycle timing of a realtime plant_sim (see :mod:`arc_servo.analysis.loopstats`); not required of a driver."""


def _check_order(name: str, value: int, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        msg = f'{name} must be an integer >= {minimum}, got {value!r}.'
        raise ContractError(msg)


def desired_fields(n: int) -> tuple[str, ...]:
    """Fields of :data:`TOPIC_DESIRED`.

    Args:
        n: Plant order.

    Returns:
        ``('t', 'yd', 'yd_d1', ..., 'yd_d{n}')``.

    Raises:
        ContractError: n is not a positive integer.

    """
    _check_order('n', n, 1)
    return ('t', 'yd', *(f'yd_d{i}' for i in range(1, n + 1)))


def state_fields(n: int) -> tuple[str, ...]:
    """Fields of :data:`TOPIC_STATE`.

    Args:
        n: Plant order.

    Returns:
        ``('t', 'x1', ..., 'x{n}')``.

    Raises:
        ContractError: n is not a positive integer.

    """
    _check_order('n', n, 1)
    return ('t', *(f'x{i}' for i in range(1, n + 1)))


def command_fields() -> tuple[str, ...]:
    """Fields of :data:`TOPIC_COMMAND`.

    Returns:
        ``('t', 'u', 't_state')``.

    """
    return ('t', 'u', 't_state')


def diagnostics_fields(p: int) -> tuple[str, ...]:
    """Fields of :data:`TOPIC_DIAGNOSTICS`.

    Args:
        p: Number of regressors.

    Returns:
        ``('t', 's', 'u_a', 'u_s1', 'u_s2', 'theta1', ..., 'theta{p+2}', 'envelope', 'eps_eff',
        'stale')``; ``envelope`` is the Theorem-1 bound on |s| (NaN: none promised),
        ``eps_eff`` the ε with which (17) holds for this sample (≥ the configured ε; inf: no
        robust term); ``stale`` holds the flags :data:`STALE_STATE` | :data:`STALE_DESIRED`
        (0: fresh inputs; otherwise the estimates were not adapted for this sample). Bags
        recorded before ``eps_eff`` existed lack that field.

    Raises:
        ContractError: p is not a non-negative integer.

    """
    _check_order('p', p, 0)
    return (
        't',
        's',
        'u_a',
        'u_s1',
        'u_s2',
        *(f'theta{i}' for i in range(1, p + 3)),
        'envelope',
        'eps_eff',
        'stale',
    )


def truth_fields() -> tuple[str, ...]:
    """Fields of :data:`TOPIC_TRUTH`.

    Returns:
        ``('t', 'u_applied', 'w', 'd_b', 'Delta')``.

    """
    return ('t', 'u_applied', 'w', 'd_b', 'Delta')


def contract(n: int, p: int) -> dict[str, tuple[str, ...]]:
    """Field lists of all Float64MultiArray servo topics.

    Args:
        n: Plant order.
        p: Number of regressors.

    Returns:
        Mapping topic name -> field names (``/clock`` is not included, it is
        not a Float64MultiArray).

    Raises:
        ContractError: n or p out of range.

    """
    return {
        TOPIC_DESIRED: desired_fields(n),
        TOPIC_STATE: state_fields(n),
        TOPIC_COMMAND: command_fields(),
        TOPIC_DIAGNOSTICS: diagnostics_fields(p),
        TOPIC_TRUTH: truth_fields(),
    }


def join_labels(labels: Sequence[str]) -> str:
    """Build the ``layout.dim[0].label`` string of a field list.

    Args:
        labels: Field names.

    Returns:
        Comma-separated field names.

    Raises:
        ContractError: A field name is empty, contains a comma or whitespace.

    """
    for label in labels:
        if not isinstance(label, str) or not label or SEPARATOR in label or label != label.strip():
            msg = f'Invalid field name {label!r}: must be a non-empty string without commas.'
            raise ContractError(msg)
    return SEPARATOR.join(labels)


def parse_labels(label: str) -> tuple[str, ...]:
    """Split a ``layout.dim[0].label`` string into field names.

    Whitespace around the names is ignored, so ``'t, x1'`` is accepted.

    Args:
        label: Comma-separated field names.

    Returns:
        Field names; empty tuple for an empty label.

    Raises:
        ContractError: The label contains an empty field name.

    """
    if not label.strip():
        return ()
    fields = tuple(x.strip() for x in label.split(SEPARATOR))
    if not all(fields):
        msg = f'Empty field name in layout label {label!r}.'
        raise ContractError(msg)
    return fields


class LayoutCheck:
    """The layout rule of one topic's field list, for checking every received message.

    The conforming case costs one string comparison (the label as the contract spells it);
    a label with other spacing (``'t, x1'``) is parsed and accepted when the names match.

    Args:
        expected: Field names the contract requires for the topic.

    Attributes:
        fields: The expected field names.
        label: Their ``layout.dim[0].label``.
        size: Their number.
    """

    __slots__ = ('fields', 'label', 'size')

    def __init__(self, expected: Sequence[str]) -> None:
        self.fields = tuple(expected)
        self.label = SEPARATOR.join(self.fields)
        self.size = len(self.fields)

    def __call__(self, label: str | None, size: int, stride: int = 0, data_offset: int = 0) -> str | None:
        """Why a received layout breaks the contract.

        Args:
            label: ``layout.dim[0].label``; None when the message has no dimension.
            size: ``layout.dim[0].size``.
            stride: ``layout.dim[0].stride`` (0, unset, is accepted).
            data_offset: ``layout.data_offset``.

        Returns:
            The reason (``'layout size 4, expected 3'``), or None if the layout is the contract's.
        """
        if label is None:
            return f'no layout dimension, expected labels {self.label!r}'
        if label != self.label:                  # slow path: same names, other spacing?
            try:
                names = parse_labels(label)
            except ContractError as exc:         # an empty name and the like
                return f'bad layout label {label!r}: {exc}'
            if names != self.fields:
                return f'layout label {label!r}, expected {self.label!r} ({_difference(names, self.fields)})'
        if size != self.size:
            return f'layout size {size}, expected {self.size}'
        if data_offset != 0:                     # the fields would start elsewhere: misread
            return f'layout data_offset {data_offset}, expected 0'
        if stride not in (0, self.size):         # 0: publishers that leave it unset
            return f'layout stride {stride}, expected {self.size}'
        return None

    def message_error(self, msg: Any) -> str | None:
        """:meth:`__call__` for a Float64MultiArray-like message (rclpy's or rosbags').

        Args:
            msg: Has ``layout.dim`` (items with ``label``, ``size``, ``stride``) and
                ``layout.data_offset``.

        Returns:
            The reason, or None if the layout is the contract's.
        """
        layout = msg.layout
        dims = layout.dim
        if not dims:
            return self(None, 0)
        dim = dims[0]
        return self(dim.label, dim.size, dim.stride, layout.data_offset)


def _difference(labels: tuple[str, ...], expected: tuple[str, ...]) -> str:
    missing = [x for x in expected if x not in labels]
    extra = [x for x in labels if x not in expected]
    detail = []
    if missing:
        detail.append(f'missing {missing}')
    if extra:
        detail.append(f'unexpected {extra}')
    return '; '.join(detail) or 'wrong order'


def validate_layout(
    topic: str,
    labels: Sequence[str],
    size: int,
    expected: Sequence[str],
    *,
    stride: int = 0,
    data_offset: int = 0,
) -> None:
    """Check a received layout against the contract (:class:`LayoutCheck`, raising).

    Args:
        topic: Topic name, used in the error message.
        labels: Field names parsed from ``layout.dim[0].label``.
        size: ``layout.dim[0].size`` (or ``len(data)``).
        expected: Field names the contract requires for this topic.
        stride: ``layout.dim[0].stride`` (0: unset).
        data_offset: ``layout.data_offset``.

    Raises:
        ContractError: Field names, size, stride or offset do not match.

    """
    reason = LayoutCheck(expected)(join_labels(labels), size, stride, data_offset)
    if reason is not None:
        msg = f'{topic}: {reason}.'
        raise ContractError(msg)
