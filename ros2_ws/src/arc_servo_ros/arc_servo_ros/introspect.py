"""What ``ros2 topic``, ``node``, ``param`` and ``lifecycle`` do, for the wheels that have no ros2cli.

``arc-servo topic list | echo TOPIC | hz TOPIC``, ``arc-servo node list``, ``arc-servo
param get | set | dump`` and ``arc-servo lifecycle`` (:mod:`arc_servo.cli.introspect`)
call these. Each opens one short-lived, hidden node (``_arc_servo_cli_<pid>``, hidden as
ros2cli's own) on the caller's ROS_DOMAIN_ID with loopback-only discovery and prints what
ros2cli prints where that makes sense. There is no ros2 daemon here, and discovery takes up to 2–3 s on this
machine: the session spins ``spin_time`` seconds first (a listing needs it), and a command
that names a node or a topic then waits for that node's service or that topic's publisher
(at most ``wait`` seconds), as ros2cli's ``--timeout`` does.
"""

from __future__ import annotations

import importlib
import os
import statistics
import sys
import time
from collections import deque
from typing import Any, Callable, Iterator, TextIO

import rclpy
import yaml
from lifecycle_msgs.srv import ChangeState, GetAvailableTransitions, GetState
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import GetParameters, ListParameters, SetParameters
from rclpy.executors import SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.parameter import Parameter, parameter_value_to_python
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message

from . import managed
from .common import ros_env_defaults

__all__ = ['ANSWER_TIMEOUT', 'TRANSITIONS', 'IntrospectionError', 'Session', 'lifecycle_get', 'lifecycle_set',
           'node_list', 'param_dump', 'param_get', 'param_set', 'topic_echo', 'topic_hz', 'topic_list']

TRANSITIONS = ('configure', 'activate', 'deactivate', 'cleanup', 'shutdown')
"""The transitions ``arc-servo lifecycle NODE ...`` requests (their labels in lifecycle_msgs)."""


class IntrospectionError(Exception):
    """The graph does not have what was asked for (no such topic, node or parameter); the message says so."""


class Session:
    """A hidden node on the current domain.

    Args:
        spin_time: Seconds to spin before the graph is asked (discovery, for a listing).
        wait: Longest wait for a named node's service or topic's publisher.
    """

    def __init__(self, spin_time: float, wait: float) -> None:
        self.spin_time = spin_time
        self.wait = wait

    def __enter__(self) -> Node:
        ros_env_defaults(os.environ)
        rclpy.init(args=['--ros-args', '--disable-rosout-logs'],
                   signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
        self.node = rclpy.create_node(f'_arc_servo_cli_{os.getpid()}')
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self.spin(self.spin_time)
        return self.node

    def spin(self, seconds: float) -> None:
        """Serve the node for ``seconds``."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=min(0.05, max(end - time.monotonic(), 0.0)))

    def __exit__(self, *exc: object) -> None:
        self.executor.remove_node(self.node)
        self.node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()


def _visible(name: str, hidden: bool) -> bool:
    return hidden or not any(part.startswith('_') for part in name.split('/') if part)


def topic_list(node: Node, *, show_types: bool = False, hidden: bool = False) -> list[str]:
    """``ros2 topic list [-t]``: the topics of the graph, sorted."""
    out = []
    for name, types in sorted(node.get_topic_names_and_types()):
        if _visible(name, hidden):
            out.append(f'{name} [{", ".join(types)}]' if show_types else name)
    return out


def node_list(node: Node, *, hidden: bool = False) -> list[str]:
    """``ros2 node list``: fully qualified names of the graph's nodes (this tool's own left out)."""
    own = node.get_fully_qualified_name()
    names = {('/' + ns.strip('/') + '/' + n).replace('//', '/') for n, ns in node.get_node_names_and_namespaces()}
    return sorted(n for n in names if n != own and _visible(n, hidden))


def _message_class(s: Session, topic: str) -> Any:
    """The message class of ``topic``, waiting up to ``s.wait`` for a publisher (as ros2 topic echo does)."""
    end = time.monotonic() + s.wait
    while not (types := dict(s.node.get_topic_names_and_types()).get(topic)):
        if time.monotonic() >= end:
            raise IntrospectionError(f'topic {topic!r} does not appear to be published (no publisher '
                                     f'within {s.spin_time + s.wait:g} s)')
        s.spin(0.1)
    pkg, _, name = types[0].rpartition('/')
    return getattr(importlib.import_module(pkg.replace('/', '.')), name)


def to_plain(msg: Any) -> Any:
    """A message as nested dicts and lists (for YAML), in field order."""
    if hasattr(msg, 'get_fields_and_field_types'):
        return {f: to_plain(getattr(msg, f)) for f in msg.get_fields_and_field_types()}
    if isinstance(msg, (bytes, bytearray)):
        return list(msg)
    if isinstance(msg, (list, tuple)) or hasattr(msg, 'tolist'):
        return [to_plain(v) for v in (msg.tolist() if hasattr(msg, 'tolist') else msg)]
    return msg


def _field(value: Any, path: str) -> Any:
    for part in path.split('.'):
        if not isinstance(value, dict) or part not in value:
            raise IntrospectionError(f'field {path!r} not in the message (fields: {", ".join(value)})')
        value = value[part]
    return value


def _messages(s: Session, topic: str, stop: Callable[[], bool]) -> Iterator[tuple[bytes, int]]:
    """(serialized message, middleware receive time in ns) of ``topic`` as they come, until ``stop()``.

    Best effort and deep, so the reader matches any writer and keeps up with 1 kHz; taken from
    the subscription directly (one wait set), not one executor pass per message.
    """
    cls = _message_class(s, topic)
    sub = s.node.create_subscription(cls, topic, lambda _msg: None,
                                     QoSProfile(depth=1000, reliability=ReliabilityPolicy.BEST_EFFORT), raw=True)
    wait_set = _rclpy.WaitSet(1, 0, 0, 0, 0, 0, s.node.context.handle)
    while not stop():
        wait_set.clear_entities()
        wait_set.add_subscription(sub.handle)
        wait_set.wait(50_000_000)
        while True:
            with sub.handle:
                got = sub.handle.take_message(sub.msg_type, True)
            if got is None:
                break
            yield got[0], got[1]['received_timestamp']


def topic_echo(s: Session, topic: str, *, once: bool = False, field: str | None = None, flow_style: bool = False,
               count: int = 0, timeout: float = 0.0, out: TextIO = sys.stdout) -> int:
    """``ros2 topic echo TOPIC``: print messages as YAML documents separated by ``---``.

    Args:
        s: The session.
        topic: Topic name.
        once: Print one message and return.
        field: Print only this (dotted) field, e.g. ``data``.
        flow_style: YAML flow style (lists on one line).
        count: Stop after this many messages (0: until Ctrl-C).
        timeout: Give up when no message came within this many seconds (0: wait for ever).
        out: Where to print.

    Returns:
        How many messages were printed.

    Raises:
        IntrospectionError: No such topic, no such field, or nothing came within ``timeout``.
    """
    cls = _message_class(s, topic)
    printed = 0
    limit = 1 if once else count
    start = time.monotonic()

    def stop() -> bool:
        return (0 < limit <= printed) or (timeout > 0 and not printed and time.monotonic() - start > timeout)

    for raw, _ in _messages(s, topic, stop):
        value = to_plain(deserialize_message(raw, cls))
        if field:
            value = _field(value, field)
        out.write(yaml.safe_dump(value, default_flow_style=flow_style, sort_keys=False) + '---\n')
        out.flush()
        printed += 1
        if 0 < limit <= printed:
            break
    if not printed and timeout > 0:
        raise IntrospectionError(f'no message on {topic} within {timeout:g} s')
    return printed


def topic_hz(s: Session, topic: str, *, window: int = 10000, duration: float = 0.0,
             out: TextIO = sys.stdout) -> float | None:
    """``ros2 topic hz TOPIC``: the rate of arrival, printed once a second from the first message.

    The clock starts at the first message, not when the publisher is known: the writer
    matches this reader only after its own discovery of it, which took up to 3 s here (a
    2.5 s count from the start once caught no message at all, 2026-12-16).

    Args:
        s: The session (``s.wait``: with a ``duration``, the longest wait for the first message).
        topic: Topic name.
        window: Arrivals the statistics are taken over (ros2's ``--window``).
        duration: Stop this many seconds after the first message (0: until Ctrl-C).
        out: Where to print.

    Returns:
        The last average rate (Hz), None if fewer than two messages came.

    Raises:
        IntrospectionError: No such topic, or (with a ``duration``) no message within ``s.wait``.
    """
    arrivals: deque[float] = deque(maxlen=window + 1)
    start = time.monotonic()
    first: list[float] = []             # monotonic time of the first message

    def stop() -> bool:
        now = time.monotonic()
        if not first:
            return duration > 0 and now - start > s.wait
        return duration > 0 and now >= first[0] + duration

    rate = None
    for _, received_ns in _messages(s, topic, stop):
        if not first:
            first.append(time.monotonic())
            next_print = first[0] + 1.0
        arrivals.append(received_ns * 1e-9)
        if time.monotonic() >= next_print and len(arrivals) > 1:
            next_print += 1.0
            gaps = [b - a for a, b in zip(list(arrivals)[:-1], list(arrivals)[1:], strict=True)]
            rate = 1.0 / statistics.fmean(gaps)
            out.write(f'average rate: {rate:.3f}\n\tmin: {min(gaps):.3f}s max: {max(gaps):.3f}s '
                      f'std dev: {statistics.pstdev(gaps):.5f}s window: {len(gaps)}\n')
            out.flush()
    if not first and duration > 0:
        raise IntrospectionError(f'no message on {topic} within {s.wait:g} s')
    return rate


def _client(s: Session, node_name: str, srv: Any, suffix: str) -> Any:
    """A client of the node's service, once the service is there.

    Args:
        s: The session (``s.wait``: the longest wait).
        node_name: The node.
        srv: The service type.
        suffix: The service's name under the node (``get_state``).

    Returns:
        The client.

    Raises:
        IntrospectionError: The service did not appear within ``s.wait``.
    """
    name = node_name if node_name.startswith('/') else '/' + node_name
    client = s.node.create_client(srv, f'{name}/{suffix}')
    end = time.monotonic() + s.wait
    while not client.service_is_ready():      # spinning, so the client's own endpoints match meanwhile
        if time.monotonic() >= end:
            raise IntrospectionError(f'node {name!r} not found (no {name}/{suffix} service within '
                                     f'{s.spin_time + s.wait:g} s)')
        s.spin(0.05)
    return client


ANSWER_TIMEOUT = 10.0
"""Seconds a node has to answer a request (asked again meanwhile, ``managed.ANSWER_WAIT``)."""


def _call(s: Session, node_name: str, srv: Any, suffix: str, request: Any, timeout: float = ANSWER_TIMEOUT) -> Any:
    """The answer of a service whose request can be repeated (a query, or setting a value).

    A request not answered within ``managed.ANSWER_WAIT`` is sent again: rmw_fastrtps drops a
    response the server could not match to the client within 100 ms (``managed.request_transition``).
    The first answer to any of the requests counts (a slow node's is not thrown away).

    Args:
        s: The session.
        node_name: The node.
        srv: The service type.
        suffix: The service's name under the node.
        request: The request.
        timeout: Seconds for an answer.

    Returns:
        The response.

    Raises:
        IntrospectionError: No such service (``_client``), or no answer within ``timeout``.
    """
    client = _client(s, node_name, srv, suffix)
    end = time.monotonic() + timeout
    futures: list[Any] = []
    while time.monotonic() < end:
        futures.append(client.call_async(request))
        until = min(end, time.monotonic() + managed.ANSWER_WAIT)
        while time.monotonic() < until:
            for future in futures:
                if future.done():
                    return future.result()
            s.executor.spin_once(timeout_sec=0.05)
    raise IntrospectionError(f'{client.service_name} did not answer within {timeout:g} s')


_TYPE_WORDS = {ParameterType.PARAMETER_BOOL: 'Boolean', ParameterType.PARAMETER_INTEGER: 'Integer',
               ParameterType.PARAMETER_DOUBLE: 'Double', ParameterType.PARAMETER_STRING: 'String',
               ParameterType.PARAMETER_BYTE_ARRAY: 'Byte values', ParameterType.PARAMETER_BOOL_ARRAY: 'Boolean values',
               ParameterType.PARAMETER_INTEGER_ARRAY: 'Integer values',
               ParameterType.PARAMETER_DOUBLE_ARRAY: 'Double values',
               ParameterType.PARAMETER_STRING_ARRAY: 'String values'}


def param_get(s: Session, node_name: str, name: str) -> str:
    """``ros2 param get NODE NAME``: ``Double value is: 0.001``.

    Raises:
        IntrospectionError: No such node or parameter.
    """
    res = _call(s, node_name, GetParameters, 'get_parameters', GetParameters.Request(names=[name]))
    value = res.values[0] if res.values else ParameterValue()
    if value.type == ParameterType.PARAMETER_NOT_SET:
        raise IntrospectionError(f'parameter {name!r} not set on {node_name}')
    return f'{_TYPE_WORDS.get(value.type, "Value")} value is: {parameter_value_to_python(value)}'


def param_set(s: Session, node_name: str, name: str, value: Any) -> str:
    """``ros2 param set NODE NAME VALUE`` (VALUE parsed as YAML): ``Set parameter successful``.

    Raises:
        IntrospectionError: No such node, or the node refused the value (the reason is given).
    """
    param = Parameter(name, value=value).to_parameter_msg()
    res = _call(s, node_name, SetParameters, 'set_parameters', SetParameters.Request(parameters=[param]))
    result = res.results[0]
    if not result.successful:
        raise IntrospectionError(f'Setting parameter failed: {result.reason}')
    return 'Set parameter successful'


def param_dump(s: Session, node_name: str) -> str:
    """``ros2 param dump NODE``: the node's parameters as a params file (YAML)."""
    names = _call(s, node_name, ListParameters, 'list_parameters', ListParameters.Request()).result.names
    values = _call(s, node_name, GetParameters, 'get_parameters', GetParameters.Request(names=list(names))).values
    flat = {n: parameter_value_to_python(v) for n, v in zip(names, values, strict=True)}
    tree: dict[str, Any] = {}
    for key in sorted(flat):
        d = tree
        parts = key.split('.')
        for part in parts[:-1]:
            d = d.setdefault(part, {})
        d[parts[-1]] = flat[key]
    name = node_name if node_name.startswith('/') else '/' + node_name
    return yaml.safe_dump({name: {'ros__parameters': tree}}, sort_keys=False, default_flow_style=None)


def lifecycle_get(s: Session, node_name: str) -> str:
    """``ros2 lifecycle get NODE``: ``active [3]``.

    Raises:
        IntrospectionError: No such node, or it is not a managed (lifecycle) node.
    """
    state = _call(s, node_name, GetState, 'get_state', GetState.Request()).current_state
    return f'{state.label} [{state.id}]'


def lifecycle_set(s: Session, node_name: str, transition: str) -> str:
    """``ros2 lifecycle set NODE TRANSITION``: ``Transitioning successful``.

    Args:
        s: The session.
        node_name: The managed node.
        transition: One of :data:`TRANSITIONS`.

    Returns:
        The outcome line.

    Raises:
        IntrospectionError: No such node; the transition is not available from its current
            state (the available ones are named); the node's callback refused it; or it was
            not made within :data:`ANSWER_TIMEOUT`.
    """
    # the transition's clients first: they match while the node answers the query
    change = _client(s, node_name, ChangeState, 'change_state')
    get = _client(s, node_name, GetState, 'get_state')
    available = _call(s, node_name, GetAvailableTransitions, 'get_available_transitions',
                      GetAvailableTransitions.Request()).available_transitions
    ids = {t.transition.label: t.transition.id for t in available}
    if transition not in ids:
        state = lifecycle_get(s, node_name)
        raise IntrospectionError(f'cannot {transition} {node_name} in state {state}; available: '
                                 f'{", ".join(sorted(ids)) or "none"}')
    failed = managed.request_transition(s.executor, change, get, node_name.lstrip('/'), transition,
                                        ids[transition], ANSWER_TIMEOUT)
    if failed is not None:
        try:
            state = lifecycle_get(s, node_name)
        except IntrospectionError:
            state = 'unknown (no answer)'
        raise IntrospectionError(f'{failed}; it is {state}')
    return 'Transitioning successful'
