"""Shared plumbing of the arc_servo nodes: parameters, messages, validation, spinning.

Nothing here does control math; the nodes call the ``arc_servo`` library for that.
"""

from __future__ import annotations

import difflib
import gc
import math
import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, MutableMapping, Sequence

import rclpy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType
from rclpy.clock import ClockType
from rclpy.duration import Duration
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray, Int64, MultiArrayDimension

from arc_servo.contract import ABSURD, SEPARATOR, LayoutCheck

FATAL = '[fatal] '
"""How a node's log line starts that says why it refused to run (exit code 2: bad parameters)."""

TOPIC_START = '/servo/start'
TOPIC_DONE = '/servo/done'
TOPIC_PROGRESS = '/servo/plant/progress'
TOPIC_RECORDER_PROGRESS = '/servo/recorder/progress'

# Lockstep loop readers and the progress topics: reliable, shallow (every lockstep sample is
# the current one; progress is a heartbeat of its own).
QOS_CONTROL = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                         history=HistoryPolicy.KEEP_LAST)
# Realtime loop readers (state at the controller, command at the plant side, reference at
# the controller): best effort. A reliable reader delivers in order, so one sample lost in
# the transport holds back every later one until the writer's next heartbeat repairs it:
# under CPU load that cost the controller 0.66 s of reference, 0.9 s in the recorder's log,
# and the watchdog went safe. A servo loop wants the newest sample, not a repaired old one;
# a lost one is a missed cycle (the plant holds the previous command, and the metrics count
# it). Their writers stay reliable, so the recorder (reliable readers) still loses nothing.
# State and command keep only the newest sample: a loop that falls behind must skip to
# the present, not work through a queue (with depth 10 a CPU-starved controller that barely
# kept up stayed 10 samples, 10 ms, behind for 0.6 s, ten times the loop delay its gain is
# designed for, docs/robust_term.md section 3, and the loop oscillated with |s| up to 15).
# Lockstep keeps the reliable profiles: there every sample is the current one.
QOS_LATEST = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT,
                        history=HistoryPolicy.KEEP_LAST)
# The reference reader keeps the whole preview window (volatile: a best-effort reader gets
# no history, so a controller that joins late waits up to `preview` for its first sample).
QOS_REFERENCE_LIVE = QoSProfile(depth=1000, reliability=ReliabilityPolicy.BEST_EFFORT,
                                history=HistoryPolicy.KEEP_LAST)
# Writer side of every recorded topic: a reliable writer re-sends only what its own history
# still holds, so it must cover a recorder that is up to ~5 s behind (the readers' depth
# does not help if the writer has already overwritten the sample).
QOS_PUBLISH = QoSProfile(depth=5000, reliability=ReliabilityPolicy.RELIABLE,
                         history=HistoryPolicy.KEEP_LAST)
# The reference is published ahead of time (preview, up to 0.3 s): the queue must hold the
# whole window plus what a reliable reader (the recorder) has not acknowledged yet, and a
# reliable reader that matches late (the recorder, a lockstep controller) still gets the
# window already sent (a best-effort one, QOS_REFERENCE_LIVE, does not).
QOS_REFERENCE = QoSProfile(depth=2000, reliability=ReliabilityPolicy.RELIABLE,
                           history=HistoryPolicy.KEEP_LAST, durability=DurabilityPolicy.TRANSIENT_LOCAL)
# Recorder side: deep enough to ride out ~5 s of a starved recorder at 1 kHz without loss.
QOS_RECORD = QoSProfile(depth=5000, reliability=ReliabilityPolicy.RELIABLE,
                        history=HistoryPolicy.KEEP_LAST)
QOS_RECORD_LATCHED = QoSProfile(depth=5000, reliability=ReliabilityPolicy.RELIABLE,
                                history=HistoryPolicy.KEEP_LAST, durability=DurabilityPolicy.TRANSIENT_LOCAL)
# Start/done signals are latched so a late joiner still sees them.
QOS_LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         history=HistoryPolicy.KEEP_LAST, durability=DurabilityPolicy.TRANSIENT_LOCAL)

MODES = ('realtime', 'lockstep')


class ParameterError(Exception):
    """A node parameter is invalid; the message names it."""


@dataclass(frozen=True)
class Param:
    """Declaration of one ROS parameter.

    Attributes:
        name: Parameter name (dots allowed: ``controller.k_s1``).
        default: Default value; its Python type fixes the ROS type.
        description: Shown by ``ros2 param describe``.
        lo: Lower limit (numbers only).
        hi: Upper limit (numbers only).
        choices: Allowed strings.
        live: The node applies a new value while it runs (``arc-servo param set``); every
            other parameter is read-only after start-up, so a set that would change nothing
            is refused instead of reported successful.
    """

    name: str
    default: Any
    description: str
    lo: float | None = None
    hi: float | None = None
    choices: tuple[str, ...] = ()
    live: bool = False

    def descriptor(self) -> ParameterDescriptor:
        """ROS descriptor with type and range."""
        d = ParameterDescriptor(name=self.name, description=self.description, read_only=not self.live)
        v = self.default
        if isinstance(v, bool):
            d.type = ParameterType.PARAMETER_BOOL
        elif isinstance(v, int):
            d.type = ParameterType.PARAMETER_INTEGER
            if self.lo is not None or self.hi is not None:
                d.integer_range = [IntegerRange(from_value=int(self.lo if self.lo is not None else -2**62),
                                                to_value=int(self.hi if self.hi is not None else 2**62), step=0)]
        elif isinstance(v, float):
            d.type = ParameterType.PARAMETER_DOUBLE
            if self.lo is not None or self.hi is not None:
                d.floating_point_range = [FloatingPointRange(
                    from_value=float(self.lo if self.lo is not None else -1e300),
                    to_value=float(self.hi if self.hi is not None else 1e300), step=0.0)]
        elif isinstance(v, str):
            d.type = ParameterType.PARAMETER_STRING
            if self.choices:
                d.additional_constraints = f'one of: {", ".join(self.choices)}'
        elif isinstance(v, (list, tuple)) and v and all(isinstance(x, str) for x in v):
            d.type = ParameterType.PARAMETER_STRING_ARRAY
        elif isinstance(v, (list, tuple)):
            d.type = ParameterType.PARAMETER_DOUBLE_ARRAY
        return d


def declare(node: Node, params: Iterable[Param]) -> dict[str, Any]:
    """Declare parameters and return their values, checked against ranges and choices.

    Args:
        node: The node.
        params: Declarations.

    Returns:
        name -> value (arrays as lists).

    Raises:
        ParameterError: A value outside its range, of the wrong type, or not in ``choices``;
            or an override (params file, -p) of a name the node does not declare.
    """
    out: dict[str, Any] = {}
    for p in params:
        default = list(p.default) if isinstance(p.default, tuple) else p.default
        try:
            value = node.declare_parameter(p.name, default, p.descriptor()).value
        except Exception as exc:  # noqa: BLE001 - rclpy raises several exception types here, each a bad value
            raise ParameterError(f'parameter {p.name!r}: {exc}') from None
        if isinstance(value, (list, tuple)) or hasattr(value, 'tolist'):
            value = list(value)
        if p.choices and value not in p.choices:
            raise ParameterError(f'parameter {p.name!r}: {value!r} is not one of {p.choices}')
        if isinstance(value, float) and not math.isfinite(value):
            raise ParameterError(f'parameter {p.name!r}: must be finite, got {value}')
        out[p.name] = value
    # A misspelt name in a params file or -p would otherwise be dropped without a word
    # and the node run with the default: refuse it, as an invalid value is refused.
    unknown = sorted(n for n in getattr(node, '_parameter_overrides', {}) if not node.has_parameter(n))
    if unknown:
        near = difflib.get_close_matches(unknown[0], list(out), n=1)
        raise ParameterError(f'parameter {unknown[0]!r}: not a parameter of {node.get_name()}'
                             + (f' (did you mean {near[0]!r}?)' if near else '')
                             + f'; unknown: {", ".join(unknown)}')
    return out


def nest(flat: dict[str, Any], prefix: str) -> dict[str, Any]:
    """Turn ``{'plant.backlash.m': 1.2}`` into ``{'backlash': {'m': 1.2}}`` for one prefix."""
    root: dict[str, Any] = {}
    for key, value in flat.items():
        if not key.startswith(prefix + '.'):
            continue
        parts = key[len(prefix) + 1:].split('.')
        d = root
        for part in parts[:-1]:
            d = d.setdefault(part, {})
        d[parts[-1]] = value
    return root


def flatten(d: dict[str, Any], prefix: str) -> dict[str, Any]:
    """Inverse of :func:`nest`: nested mapping -> dotted names."""
    out: dict[str, Any] = {}
    for key, value in d.items():
        name = f'{prefix}.{key}'
        if isinstance(value, dict):
            out.update(flatten(value, name))
        else:
            out[name] = value
    return out


def multiarray(labels: Sequence[str]) -> Float64MultiArray:
    """A message with the contract's layout for ``labels``; callers refill ``data``."""
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=SEPARATOR.join(labels), size=len(labels),
                                          stride=len(labels))]
    msg.layout.data_offset = 0
    return msg


class Validator:
    """Checks incoming Float64MultiArray messages against an expected layout.

    An invalid message is counted and logged (throttled) and never reaches the math.

    Args:
        node: For logging.
        topic: Topic name (in messages).
        labels: Expected field names.
        limit: Largest magnitude accepted for any field (absurd values are rejected).
    """

    def __init__(self, node: Node, topic: str, labels: Sequence[str], limit: float = ABSURD) -> None:
        self.node = node
        self.topic = topic
        self.fields = tuple(labels)
        self.labels = SEPARATOR.join(labels)
        self.size = len(labels)
        self.limit = limit
        self.invalid = 0
        self.last_t = -math.inf
        self._last_log = 0.0
        self._layout_error = LayoutCheck(labels).message_error    # the contract's rule (arc_servo.contract)

    def __call__(self, msg: Float64MultiArray) -> Sequence[float] | None:
        """Return the data if valid, else None (after counting and logging)."""
        data = msg.data
        if len(data) != self.size:
            return self.reject(f'{len(data)} values, expected {self.size} ({self.labels})')
        reason = self._layout_error(msg)
        if reason is not None:
            return self.reject(reason)
        return self.check_values(data)

    def check_values(self, data: Sequence[float]) -> Sequence[float] | None:
        """The values of a message whose layout is right: checked, or None (counted, logged)."""
        for v in data:
            if not (-self.limit <= v <= self.limit):   # False for NaN too
                return self.reject(f'non-finite or absurd value {v!r}')
        if data[0] < self.last_t:
            return self.reject(f't went backwards: {data[0]} after {self.last_t}')
        self.last_t = data[0]
        return data

    def reject(self, reason: str) -> None:
        """Count and log (throttled) one invalid message; returns None for the caller."""
        self.invalid += 1
        now = time.monotonic()
        if now - self._last_log > 1.0:
            self._last_log = now
            self.node.get_logger().warning(
                f'dropped invalid message on {self.topic}: {reason} ({self.invalid} so far)')
        return None


def fastdds_profile() -> Path | None:
    """The project's Fast DDS profile (share/arc_servo_ros/config/fastdds.xml), if installed."""
    for prefix in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        path = Path(prefix) / 'share' / 'arc_servo_ros' / 'config' / 'fastdds.xml'
        if prefix and path.is_file():
            return path
    return None


def ros_env_defaults(env: MutableMapping[str, str]) -> None:
    """Fill in what every process of the project runs with, unless the caller set it.

    Loopback-only discovery, Fast DDS, and the project's Fast DDS profile
    (``config/fastdds.xml``, whose comment says what it sets and why). For ``os.environ``
    this must run before ``rclpy.init``.

    Args:
        env: The environment to complete (``os.environ``, or a child's copy).
    """
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    env.setdefault('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')
    profile = fastdds_profile()
    if profile is not None:
        env.setdefault('FASTDDS_DEFAULT_PROFILES_FILE', str(profile))


def wall_ns(node: Node) -> int:
    """Current ROS time of the node in nanoseconds (system time unless use_sim_time).

    The system clock is read with :func:`time.time_ns`: rcl's system time is the same
    ``CLOCK_REALTIME``, and ``Clock.now()`` builds a ``Time`` object around it (2.4–3.0 µs
    against 0.95 µs here, called in every cycle of the loop nodes). A ROS clock driven by
    /clock (``use_sim_time``) and a steady clock are asked as before.
    """
    clock = node.get_clock()
    if clock.clock_type is ClockType.SYSTEM_TIME or (clock.clock_type is ClockType.ROS_TIME
                                                     and not clock.ros_time_is_active):
        return time.time_ns()
    return clock.now().nanoseconds


def make_executor() -> Any:
    """The EventsExecutor when available (much better 1 kHz timing here), else single-threaded."""
    try:
        from rclpy.experimental import EventsExecutor  # noqa: PLC0415 - optional: older rclpy has none
        return EventsExecutor()
    except ImportError:  # pragma: no cover - older rclpy
        return SingleThreadedExecutor()


def spin_until(executor: Any, stop: Callable[[], bool], timeout: float = 0.05) -> None:
    """Spin with spin_once until ``stop()`` (EventsExecutor.spin() hangs in these wheels)."""
    while rclpy.ok() and not stop():
        executor.spin_once(timeout_sec=timeout)


def run_node(factory: Callable[[], Node] | Sequence[Callable[[], Node]], args: list[str] | None = None, *,
             polling: bool = False, loop: Callable[[list[Node], Callable[[], bool]], None] | None = None) -> int:
    """Console-script body: init, build the node(s), spin until SIGINT/SIGTERM, shut down cleanly.

    Args:
        factory: Builds the node (after rclpy.init); a sequence of factories runs several
            nodes in this process on one executor, as a component container does
            (``arc-servo run --compose``).
        args: Command-line arguments (ROS arguments included).
        polling: The node runs its own loop (``spin_polling(stop)``) instead of an executor
            (one node only).
        loop: Runs the nodes instead of an executor: ``loop(nodes, stop)`` (a composed loop).

    Returns:
        Exit code: 0 normal, 2 invalid parameters, else the first non-zero exit code of a node.
    """
    factories = [factory] if callable(factory) else list(factory)
    ros_env_defaults(os.environ)        # also for a node started by hand, without env.sh
    rclpy.init(args=args, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    stop: dict[str, Any] = {'flag': False}

    def _handler(signum: int, frame: Any) -> None:
        stop['flag'] = True
        stop.setdefault('signum', signum)       # the first: what stopped the node

    def _code() -> int:
        return next((c for c in (getattr(n, 'exit_code', 0) for n in nodes) if c), 0)

    signal.signal(signal.SIGINT, _handler)
    signal.signal(signal.SIGTERM, _handler)
    code = 0
    nodes: list[Node] = []
    try:
        for make in factories:
            nodes.append(make())
        if loop is not None or (polling and len(nodes) == 1):
            if loop is not None:
                loop(nodes, lambda: stop['flag'])
            else:
                nodes[0].spin_polling(lambda: stop['flag'])
            code = _code()
            return code
        executor = make_executor()
        for node in nodes:
            executor.add_node(node)
        spin_until(executor, lambda: stop['flag'] or _code() != 0)
        code = _code()
        for node in nodes:
            drain = getattr(node, 'drain', None)
            if drain is not None:
                drain(executor)
            executor.remove_node(node)
    except ParameterError as exc:
        print(f'{FATAL}{exc}', flush=True)
        code = 2
    except BaseException:
        code = 1                   # a crash: no "stopped (exit code 0)" on the way out
        raise
    finally:
        for node in nodes:
            if hasattr(node, 'stop_signal'):      # a node that reports what stopped it (the recorder)
                node.stop_signal = stop.get('signum')
            close = getattr(node, 'close', None)
            if close is not None:
                close()
            if not wait_acked(node):
                node.get_logger().warning(f'readers did not acknowledge every sample within {ACK_WAIT:g} s: '
                                          'a sample lost in transit may be missing from the bag')
            node.get_logger().info(f'stopped (exit code {code})')
            node.destroy_node()
        nodes.clear()
        gc.collect()        # a LifecycleNode frees its DDS participant (and its shared memory) only here
        if rclpy.ok():
            rclpy.shutdown()
    return code


ACK_WAIT = 1.0
"""Seconds a stopping node waits, over all its publishers, until their reliable readers (the
recorder) have acknowledged every sample: a sample lost in transit is repaired only by its
writer, after the writer's next heartbeat (``config/fastdds.xml``), so a writer that exits at
once can leave a hole in the bag that the run did not have."""


def wait_acked(node: Node, budget: float = ACK_WAIT) -> bool:
    """Wait until every reliable reader has acknowledged what ``node`` published (at most ``budget`` s).

    Args:
        node: The node about to be destroyed.
        budget: Seconds for all its publishers together.

    Returns:
        True if every publisher's samples were acknowledged in time (a best-effort publisher,
        or one whose readers are gone, at once).
    """
    end = time.monotonic() + budget
    for pub in node.publishers:
        left = end - time.monotonic()
        if left <= 0.0 or not pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9))):
            return False
    return True


class LogThrottle:
    """At most one message per key every ``period`` seconds, decided before rclpy is called.

    rclpy's ``throttle_duration_sec`` finds the caller (``inspect``, a ``stat`` of its source
    file) on every call, the suppressed ones too: 163 µs each on the project's VM
    (2026-12-15), a sixth of a 1 kHz cycle paid on every cycle of exactly the runs that are
    already behind (stale states, late or foreign commands). This check costs well under a µs,
    and the message is not even formatted while it is suppressed.

    Args:
        clock: Monotonic seconds (injectable for tests).
    """

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self._next: dict[str, float] = {}

    def __call__(self, key: str, period: float = 1.0) -> bool:
        """Whether a message of ``key`` may be logged now (then the next one after ``period`` s).

        Args:
            key: What the message is about (one throttle per key).
            period: Seconds to suppress further messages of ``key`` after this one.

        Returns:
            True at most once per ``period`` for each key.
        """
        now = self._clock()
        if now < self._next.get(key, -math.inf):
            return False
        self._next[key] = now + period
        return True


def log_watchdog(node: Node, safe: bool, t: float, u: float, guard: Any, verb: str = 'sending') -> None:
    """Log a change of the watchdog's state (the safety layer's ``ActuatorGuard``).

    Args:
        node: The plant-side node.
        safe: The safe command applies from now (else valid commands came back).
        t: The run's time.
        u: The safe command.
        guard: The node's ``ActuatorGuard`` (watchdog time, trips).
        verb: ``sending`` (to a drive) or ``applying`` (a simulated plant).
    """
    if safe:
        node.get_logger().warning(f'watchdog: no valid command for {guard.config.watchdog} s at t = {t:.3f} s, '
                                  f'{verb} safe u = {u} (trip {guard.trips})')
    else:
        node.get_logger().info(f'watchdog: valid commands again at t = {t:.3f} s')


def start_publisher(node: Node) -> Any:
    """Publisher of the latched start signal (Int64: experiment t = 0 in ROS-time ns)."""
    return node.create_publisher(Int64, TOPIC_START, QOS_LATCHED)


FIFO_AT_START = 'ARC_SERVO_FIFO_AT_START'
"""Environment variable with the SCHED_FIFO level a node's process takes when the start stamp
comes (:func:`take_fifo_level`); set by the launcher for ``--rt-priority`` (``supervisor.start_node``)."""


def take_fifo_level() -> tuple[int, int] | None:
    """Put every thread of this process under SCHED_FIFO at the level :data:`FIFO_AT_START` names.

    The launcher's nodes take their level here, at t = 0, not before they exec, so that
    construction and discovery run under normal scheduling (a FIFO start-up livelocked once:
    docs/node_graph.md, "Realtime priority"). Threads made later inherit the level from the
    thread that makes them; one whose creation was under way while its parent moved can
    stay behind (a window of microseconds). All or nothing: on an error the threads already
    moved go back. The variable is removed (once per process).

    Returns:
        (level, threads moved), or None when no level was asked for.

    Raises:
        OSError: A thread could not be moved (PermissionError: this process may not use
            SCHED_FIFO; the launcher checks before it starts a node). None is left moved.
        ValueError: The variable is not an integer.
    """
    text = os.environ.pop(FIFO_AT_START, '')
    if not text:
        return None
    param = os.sched_param(int(text))
    seen: set[int] = set()
    moved: list[int] = []
    try:
        while todo := {int(t) for t in os.listdir('/proc/self/task')} - seen:   # a thread made meanwhile too
            seen |= todo
            for tid in todo:
                try:
                    os.sched_setscheduler(tid, os.SCHED_FIFO, param)
                except ProcessLookupError:
                    continue                           # ended since the listing
                moved.append(tid)
    except OSError:
        for tid in moved:
            try:
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
            except OSError:
                pass                                   # ended meanwhile
        raise
    return param.sched_priority, len(moved)


def enter_fifo(node: Node) -> None:
    """:func:`take_fifo_level` for ``node``'s process, said in its log (an error leaves it unchanged).

    Args:
        node: The node (for its logger).
    """
    try:
        taken = take_fifo_level()
    except (OSError, ValueError) as exc:
        node.get_logger().error(f'cannot take the SCHED_FIFO level asked for ({exc}): normal scheduling')
    else:
        if taken is not None:
            node.get_logger().info(f'SCHED_FIFO {taken[0]} for the loop: {taken[1]} threads')


MATCH_POLL = 0.05
"""Seconds between a node's checks of its own endpoints' matches before it listens for the start stamp."""
MATCH_NOTE = 2.0
"""Seconds of waiting for matches after which a node says what it still waits for (then every 5 s)."""


def parse_matched(text: str) -> dict[str, tuple[int, int]]:
    """The ``wait_matched`` parameter: ``'TOPIC:PUBLISHERS:SUBSCRIBERS …'`` as a table.

    Args:
        text: Space-separated ``TOPIC:PUBLISHERS:SUBSCRIBERS`` items ('' for none).

    Returns:
        topic -> (publishers, subscribers) the run's graph has on it.

    Raises:
        ParameterError: An item not of that form (counts are integers >= 0).
    """
    out: dict[str, tuple[int, int]] = {}
    for item in text.split():
        topic, _, counts = item.partition(':')
        pubs, _, subs = counts.partition(':')
        if not (topic.startswith('/') and pubs.isdigit() and subs.isdigit()):
            raise ParameterError(f"parameter 'wait_matched': {item!r} is not TOPIC:PUBLISHERS:SUBSCRIBERS "
                                 "(e.g. /servo/state:1:2)")
        out[topic] = (int(pubs), int(subs))
    return out


def format_matched(table: dict[str, tuple[int, int]]) -> str:
    """Inverse of :func:`parse_matched` (the launcher writes it into every node's parameters)."""
    return ' '.join(f'{topic}:{pubs}:{subs}' for topic, (pubs, subs) in sorted(table.items()))


def unmatched(node: Node, expected: dict[str, tuple[int, int]]) -> list[str]:
    """This node's endpoints on ``expected`` topics that are matched with fewer peers than the graph has.

    Args:
        node: The node.
        expected: topic -> (publishers, subscribers) of the run's graph.

    Returns:
        One description per endpoint still short of its peers ([] when all are matched).
    """
    out = []
    for pub in node.publishers:
        want = expected.get(pub.topic_name, (0, 0))[1]
        if (got := pub.get_subscription_count()) < want:
            out.append(f'{pub.topic_name} writer: {got}/{want} readers')
    for sub in node.subscriptions:
        want = expected.get(sub.topic_name, (0, 0))[0]
        if (got := sub.get_publisher_count()) < want:
            out.append(f'{sub.topic_name} reader: {got}/{want} writers')
    return out


class StartGate:
    """Waits for the experiment's t = 0 and converts ROS time into experiment time.

    Every node takes t from the same start stamp, so all share one time base (the
    machine's system clock in realtime mode, /clock in lockstep mode).

    With ``wait_matched`` (set by the launcher) the node listens for the stamp only once
    each of its own endpoints on those topics is matched with as many peers as the graph
    has: the launcher's monitor publishes the stamp when it has seen the graph *and* every
    node of the run listens, but each pair of participants discovers the other on its own,
    and one node once missed two others for a whole run while the monitor saw them all
    (docs/node_graph.md, "Start"); ``arc-servo params`` writes the loop's own table for nodes
    started by hand. Without it the node listens at once.

    When the stamp comes, the process takes the SCHED_FIFO level the launcher asked for
    (:func:`enter_fifo`), then ``on_start`` runs.

    Args:
        node: The node.
        on_start: Called once when the start stamp is known.
        immediate: Start now instead of waiting for /servo/start (a node run alone).
        wait_matched: The ``wait_matched`` parameter (:func:`parse_matched`).

    Raises:
        ParameterError: ``wait_matched`` is malformed.
    """

    def __init__(self, node: Node, on_start: Callable[[], None], immediate: bool = False,
                 wait_matched: str = '') -> None:
        self.node = node
        self.t0_ns: int | None = None
        self._on_start = on_start
        self._expected = parse_matched(wait_matched)
        self._since = time.monotonic()
        self._note = LogThrottle()
        self._sub: Any = None
        self._poll_timer: Any = None
        if immediate:
            self.t0_ns = wall_ns(node)
            # Fire from the executor, once construction of the node has finished.
            self._timer = node.create_timer(0.001, self._fire_once)
        elif self._expected:
            self._poll_timer = node.create_timer(MATCH_POLL, self.poll)
        else:
            self._listen()

    def _listen(self) -> None:
        self._sub = self.node.create_subscription(Int64, TOPIC_START, self._on_msg, QOS_LATCHED)

    @property
    def listening(self) -> bool:
        """Whether the node subscribes to /servo/start (its endpoints are matched, or it waits for none)."""
        return self._sub is not None

    def poll(self) -> None:
        """Listen for the stamp once the node's endpoints are matched.

        Its timer calls this; a node whose loop does not run the executor before t = 0 (the
        recorder) calls it itself.
        """
        if self.listening or self.t0_ns is not None:
            return
        short = unmatched(self.node, self._expected)
        # The stamp's writer known to this participant already, so the reader made below is
        # matched with it at once: else the latched stamp can come after t = 0 (a ros2_control
        # run: plant_sim got it 0.7 s after the other nodes and joined at t = 0.42 s).
        if (got := self.node.count_publishers(TOPIC_START)) < (want := self._expected.get(TOPIC_START, (0, 0))[0]):
            short.append(f'{TOPIC_START} writer: {got}/{want} seen')
        waited = time.monotonic() - self._since
        if short:
            if waited > MATCH_NOTE and self._note('unmatched', 5.0):
                self.node.get_logger().info(f'still not matched after {waited:.1f} s, not listening for the '
                                            f'start stamp yet: {"; ".join(short)}')
            return
        if self._poll_timer is not None:
            self._poll_timer.cancel()
            self.node.destroy_timer(self._poll_timer)
            self._poll_timer = None
        self.node.get_logger().info(f'endpoints matched after {waited:.2f} s; listening for the start stamp')
        self._listen()

    def take(self) -> None:
        """Take the stamp from the node's reader itself: for a loop that never runs the executor (the recorder)."""
        if self._sub is not None and self.t0_ns is None:
            got = self._sub.handle.take_message(Int64, False)
            if got is not None:
                self._on_msg(got[0])

    def _fire_once(self) -> None:
        self._timer.cancel()
        self.node.destroy_timer(self._timer)
        self._start()

    def _on_msg(self, msg: Int64) -> None:
        if self.t0_ns is None:
            self.t0_ns = int(msg.data)
            self._start()

    def _start(self) -> None:
        enter_fifo(self.node)
        self._on_start()

    @property
    def started(self) -> bool:
        """Whether t = 0 is known."""
        return self.t0_ns is not None

    def now(self) -> float:
        """Experiment time (s); negative before t = 0."""
        return (wall_ns(self.node) - (self.t0_ns or 0)) * 1e-9
