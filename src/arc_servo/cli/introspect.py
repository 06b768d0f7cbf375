"""``arc-servo topic | node | param | lifecycle``: poke a running graph as ros2cli would.

The wheels have no ros2cli. These subcommands take the same words and print what their
namesakes print (``average rate: ...``, ``Double value is: ...``, a params-file YAML), on
the shell's ROS_DOMAIN_ID or ``--domain-id``; a graph started by ``arc-servo run
--domain-id N`` is reached with the same N. The ROS side is :mod:`arc_servo_ros.introspect`,
imported through :func:`arc_servo.cli.graph.ros_module` (the one module that imports ROS).

Examples::

    arc-servo run --mode realtime --duration 30 --domain-id 42 &
    arc-servo topic list --domain-id 42
    arc-servo topic hz /servo/state --domain-id 42 --duration 3
    arc-servo param get arc_controller controller.k_s1 --domain-id 42
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
from typing import Any, Iterator

import yaml

from . import graph
from .common import CommandError, Subcommand, domain_id, yaml_numbers

SPIN_TIME = 3.0
"""Default seconds of discovery before a listing (2-3 s here; there is no ros2 daemon)."""
WAIT = 10.0
"""Default longest wait, in seconds, for a named node's service or a named topic's publisher."""


def _common(p: argparse.ArgumentParser, named: bool = True) -> None:
    """The options every subcommand has; ``named``: it names a node or a topic (not a listing).

    A listing needs the fixed discovery spin (``--spin-time``, 3 s); a command that names a
    node or topic needs none (default 0) and waits for what it names instead (``--wait``).
    """
    p.add_argument('--domain-id', type=domain_id, default=None, metavar='N',
                   help='ROS_DOMAIN_ID of the graph (default: the environment\'s)')
    spin = 0.0 if named else SPIN_TIME
    p.add_argument('--spin-time', type=float, default=spin, metavar='S',
                   help=f'seconds of discovery before the graph is asked (default {spin:g})')
    if named:
        p.add_argument('--wait', type=float, default=WAIT, metavar='S',
                       help=f'longest wait for the node or topic to be discovered (default {WAIT:g})')
    p.add_argument('-a', '--include-hidden', action='store_true', help='also hidden topics and nodes (_name)')


@contextlib.contextmanager
def _session(args: argparse.Namespace) -> Iterator[tuple[Any, Any]]:
    """The ROS module and the open Session (its node: ``session.node``) for the options.

    The domain is set first. The session spins ``--spin-time``, then a command naming a
    node or topic waits up to ``--wait`` for it. An IntrospectionError (no such topic, node,
    parameter or transition; no answer) ends the command with its message.

    Raises:
        CommandError: A negative ``--spin-time`` or a ``--wait`` not > 0 (exit code 2); an
            IntrospectionError (exit code 1).
    """
    if args.domain_id is not None:
        os.environ['ROS_DOMAIN_ID'] = str(args.domain_id)
    if not args.spin_time >= 0:
        raise CommandError(2, f'--spin-time must be >= 0, got {args.spin_time}')
    wait = getattr(args, 'wait', WAIT)          # (a listing names nothing to wait for)
    if not wait > 0:
        raise CommandError(2, f'--wait must be > 0, got {wait}')
    ros = graph.ros_module('arc_servo_ros.introspect')
    session = ros.Session(args.spin_time, wait)
    try:
        with session:
            yield ros, session
    except ros.IntrospectionError as exc:
        raise CommandError(1, str(exc)) from None


def _add_topic(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest='action', metavar='ACTION', required=True)
    ls = sub.add_parser('list', help='topics of the graph')
    ls.add_argument('-t', '--show-types', action='store_true', help='with their message types')
    echo = sub.add_parser('echo', help='print the messages of a topic as YAML')
    echo.add_argument('topic', metavar='TOPIC')
    echo.add_argument('--once', action='store_true', help='print one message and exit')
    echo.add_argument('--field', default=None, metavar='FIELD', help='print only this field, e.g. data')
    echo.add_argument('--flow-style', action='store_true', help='lists on one line')
    echo.add_argument('--count', type=int, default=0, metavar='N', help='exit after N messages')
    echo.add_argument('--timeout', type=float, default=0.0, metavar='S',
                      help='exit 1 if no message came within S seconds (default: wait)')
    hz = sub.add_parser('hz', help='rate of a topic, printed once a second')
    hz.add_argument('topic', metavar='TOPIC')
    hz.add_argument('--window', type=int, default=10000, metavar='N', help='arrivals the statistics use')
    hz.add_argument('--duration', type=float, default=0.0, metavar='S',
                    help='exit S seconds after the first message (waited for up to --wait; default: Ctrl-C)')
    _common(ls, named=False)
    for q in (echo, hz):
        _common(q)


def run_topic(args: argparse.Namespace) -> int:
    """``arc-servo topic list | echo TOPIC | hz TOPIC``."""
    with _session(args) as (ros, session):
        if args.action == 'list':
            for line in ros.topic_list(session.node, show_types=args.show_types, hidden=args.include_hidden):
                print(line)
        elif args.action == 'echo':
            ros.topic_echo(session, args.topic, once=args.once, field=args.field, flow_style=args.flow_style,
                           count=args.count, timeout=args.timeout)
        else:
            rate = ros.topic_hz(session, args.topic, window=args.window, duration=args.duration)
            if rate is None and args.duration > 0:
                raise CommandError(1, f'fewer than two messages on {args.topic} in the {args.duration:g} s '
                                      'after the first')
    return 0


def _add_node(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest='action', metavar='ACTION', required=True)
    _common(sub.add_parser('list', help='nodes of the graph'), named=False)


def run_node_cmd(args: argparse.Namespace) -> int:
    """``arc-servo node list``."""
    with _session(args) as (ros, session):
        for name in ros.node_list(session.node, hidden=args.include_hidden):
            print(name)
    return 0


def _add_param(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest='action', metavar='ACTION', required=True)
    get = sub.add_parser('get', help='one parameter of a node')
    get.add_argument('node', metavar='NODE')
    get.add_argument('name', metavar='NAME')
    st = sub.add_parser('set', help='set one parameter (most are read-only while a node runs)')
    st.add_argument('node', metavar='NODE')
    st.add_argument('name', metavar='NAME')
    st.add_argument('value', metavar='VALUE', help='parsed as YAML: 0.5, true, [1, 2], text')
    dump = sub.add_parser('dump', help='every parameter of a node, as a params file')
    dump.add_argument('node', metavar='NODE')
    for q in (get, st, dump):
        _common(q)


def run_param(args: argparse.Namespace) -> int:
    """``arc-servo param get NODE NAME | set NODE NAME VALUE | dump NODE``."""
    with _session(args) as (ros, session):
        if args.action == 'get':
            print(ros.param_get(session, args.node, args.name))
        elif args.action == 'set':
            print(ros.param_set(session, args.node, args.name, yaml_numbers(yaml.safe_load(args.value))))
        else:
            sys.stdout.write(ros.param_dump(session, args.node))
    return 0


def _add_lifecycle(p: argparse.ArgumentParser) -> None:
    p.add_argument('node', metavar='NODE', help='a managed node: plant_sim, arc_controller, servo_driver, ...')
    p.add_argument('action', choices=('get', 'configure', 'activate', 'deactivate', 'cleanup', 'shutdown'),
                   help='get: its state; else the transition to request')
    _common(p)


def run_lifecycle(args: argparse.Namespace) -> int:
    """``arc-servo lifecycle NODE get|configure|activate|deactivate|cleanup|shutdown``."""
    with _session(args) as (ros, session):
        if args.action == 'get':
            print(ros.lifecycle_get(session, args.node))
        else:
            print(ros.lifecycle_set(session, args.node, args.action))
    return 0


COMMANDS: dict[str, Subcommand] = {
    'topic': Subcommand('topics of a running graph: `topic list`, `topic echo TOPIC`, `topic hz TOPIC` '
                        '(as ros2 topic)', _add_topic, run_topic),
    'node': Subcommand('nodes of a running graph: `node list` (as ros2 node)', _add_node, run_node_cmd),
    'param': Subcommand('parameters of a running node: `param get|set|dump NODE [NAME [VALUE]]` (as ros2 param)',
                        _add_param, run_param),
    'lifecycle': Subcommand('state and transitions of a managed node: `lifecycle NODE get|configure|activate|'
                            'deactivate|cleanup|shutdown` (as ros2 lifecycle)', _add_lifecycle, run_lifecycle),
}
"""The subcommands of this module (registered in :data:`arc_servo.cli.SUBCOMMANDS`)."""
