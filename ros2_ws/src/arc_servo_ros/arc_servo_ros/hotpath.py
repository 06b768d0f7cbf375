"""The 1 kHz path of the loop nodes without the per-message executor path.

Measured on the 2-core VM (2026-12-15): every message an rclpy executor hands to a
callback, and every timer tick, costs about 130 us of CPU (EventsExecutor, ``spin_once``),
and the graph handles about ten per cycle: 1.55 of the 2 cores at 1 kHz. The loop nodes
therefore take their hot messages themselves, shaped like ros2_control's
controller_manager:

- :class:`Deadlines`: absolute deadlines on the monotonic clock, overruns counted (a cycle
  that starts more than one period late skips to the present instead of catching up).
- :class:`RawReader`: takes serialized messages straight from a subscription's handle and
  decodes the contract's layout with :mod:`struct` (the project's CDR codec); anything
  that is not the canonical layout goes the long way, through ``deserialize_message`` and
  the node's :class:`~arc_servo_ros.common.Validator`, so the checks are the same.
- :class:`RawWriter`: publishes pre-serialized bytes (the codec's bytes equal rclpy's:
  ``tests`` check it), about 2.4 us instead of 5.6 us per publish, and no message object.
- :class:`Waiter`: blocks on a few subscriptions with one rcl wait set, so a controller is
  woken by a state and nothing else.
- :class:`ExecutorGate`: the 20 Hz executor pass only when it has something to do.
- :class:`FileWriter`: a file the loop keeps up to date (a checkpoint), written by a thread.

:class:`RawReader`, :class:`RawWriter` and :func:`raw_publish` call the rclpy handle's method
directly, not through ``Publisher.publish`` and ``with handle:``: the context manager's enter
and exit alone cost 0.8-0.9 µs per call here, more than an empty take (0.5 µs); a publish went
from 4.5-5.1 to 3.1-3.4 µs, and the composed lockstep loop without a recorder from 95 to 61 µs
of CPU per step (medians of 8 pairs; 2026-12-16). The guard keeps a destroy from another thread
out of a call; the installed rclpy's ``publish_raw`` and ``take_message`` hold the GIL
throughout (seen in gdb: no release around rcl's publish or take), so no destroy can come in
between, and a call on a destroyed handle raises ``RCLError`` ("publisher pointer is invalid")
instead of ``InvalidHandle``: never a dangling pointer.

No allocation-heavy work and no I/O happen in the loop's thread (``FileWriter`` writes from its
own); the callers keep the logging throttled (``common.LogThrottle``).
"""

from __future__ import annotations

import os
import struct
import threading
import time
from itertools import chain
from pathlib import Path
from typing import Any, Callable, Sequence

from rclpy.executors import SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.serialization import deserialize_message
from std_msgs.msg import Float64, Float64MultiArray, Int64

from arc_servo.bag.codec import get_codec
from arc_servo.contract import PLANT_TIMING_FIELDS, TOPIC_COMMAND, TOPIC_PLANT_TIMING

from .common import QOS_CONTROL, QOS_LATCHED, QOS_LATEST, QOS_PUBLISH, TOPIC_DONE, TOPIC_PROGRESS

__all__ = ['SERVICE_PERIOD', 'Deadlines', 'ExecutorGate', 'FileWriter', 'RawReader', 'RawWriter', 'Waiter',
           'deadline_loop', 'plant_side_topics', 'raw_publish', 'serve_loop', 'take_message']

SERVICE_PERIOD = 0.05
"""Seconds between the executor passes of a node in its own loop (start stamp, parameter and
lifecycle services, the 1 Hz ``/diagnostics`` timer): 20 Hz, against 1 kHz of hot messages
that it takes itself."""


class Deadlines:
    """Absolute cycle deadlines on ``time.monotonic``.

    Args:
        period: Cycle length (s).
        start: Monotonic time of the first deadline (default: now).

    Attributes:
        overruns: Cycles that began more than one period after their deadline.
        missed: Deadlines skipped because of overruns.
    """

    def __init__(self, period: float, start: float | None = None) -> None:
        self.period = period
        self.next = time.monotonic() if start is None else start
        self.overruns = 0
        self.missed = 0

    def sleep(self) -> None:
        """Sleep until the next deadline, then move it one period on (skipping missed ones)."""
        delay = self.next - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        elif delay < -self.period:
            # a stall: the drive runs on from now, as controller_manager does after an
            # overrun, instead of firing the missed cycles back to back
            skipped = int(-delay / self.period)
            self.overruns += 1
            self.missed += skipped
            self.next += skipped * self.period
        self.next += self.period


def raw_publish(publisher: Any) -> Callable[[bytes], None]:
    """The publisher's own ``publish_raw``: serialized bytes out without rclpy's wrapper (module docstring).

    Args:
        publisher: An rclpy publisher.

    Returns:
        A function publishing one serialized message of the publisher's type.
    """
    return publisher.handle.publish_raw


class RawWriter:
    """Publishes one contract layout as pre-serialized CDR.

    Args:
        publisher: An rclpy publisher of ``Float64MultiArray``.
        labels: The layout's field names (:mod:`arc_servo.contract`).

    Attributes:
        last: The values of the newest message published (empty before the first).
    """

    def __init__(self, publisher: Any, labels: Sequence[str]) -> None:
        codec = get_codec(labels)
        self.publisher = publisher
        self._publish = raw_publish(publisher)
        self._prefix = codec.prefix
        self._pack = codec.packer.pack
        self.last: Sequence[float] = ()

    def publish(self, values: Sequence[float]) -> None:
        """Publish one message.

        Args:
            values: One float per field.

        Raises:
            struct.error: Wrong number of values (a programming error, not input).
        """
        self._publish(self._prefix + self._pack(*values))
        self.last = values          # what went out last, for diagnostics and tests


class RawReader:
    """Takes messages of one contract layout from a subscription without the executor.

    The subscription must be created with ``raw=True``; its callback is never called while
    this reader drains it.

    Args:
        subscription: An rclpy subscription (``raw=True``) of ``Float64MultiArray``.
        validator: The node's validator of this topic (counts, logs and checks values).
    """

    def __init__(self, subscription: Any, validator: Any) -> None:
        codec = get_codec(validator.fields)
        self.subscription = subscription
        self.validator = validator
        self._take = subscription.handle.take_message      # without ``with handle:`` (module docstring)
        self._type = subscription.msg_type
        self._prefix = codec.prefix
        self._offset = len(codec.prefix)
        self._size = codec.size
        self._unpack = struct.Struct(f'<{len(validator.fields)}d').unpack_from

    def take(self) -> tuple[bytes, int] | None:
        """The oldest queued message: (serialized bytes, middleware receive time in ns), or None.

        The receive time is the system clock's (the time base of realtime runs): a loop that
        takes a message at its next cycle still knows when it arrived.
        """
        got = self._take(self._type, True)
        return None if got is None else (got[0], got[1]['received_timestamp'])

    def decode(self, raw: bytes) -> Sequence[float] | None:
        """Checked values of one serialized message, or None (counted and logged as invalid).

        Our own writers produce the canonical bytes (zero padding), which take the fast
        path; other writers (Fast CDR leaves padding uninitialized, or another layout)
        are deserialized and checked field by field, as the executor path did.
        """
        if len(raw) == self._size and raw.startswith(self._prefix):
            return self.validator.check_values(self._unpack(raw, self._offset))
        try:
            msg = deserialize_message(raw, Float64MultiArray)
        except Exception:  # noqa: BLE001 - any undecodable bytes: counted as an invalid message
            return self.validator.reject(f'undecodable message of {len(raw)} bytes')
        return self.validator(msg)


def take_message(subscription: Any) -> Any:
    """The oldest queued message of any subscription (bytes if it is raw), or None; no executor.

    Args:
        subscription: An rclpy subscription whose callback the caller's loop stands in for.

    Returns:
        The message, or None when nothing is queued.
    """
    got = subscription.handle.take_message(subscription.msg_type, subscription.raw)
    return None if got is None else got[0]


def plant_side_topics(node: Any, validator: Any, on_command: Callable[..., None],
                      lockstep: bool = False) -> tuple[RawWriter, Any, Any, RawReader]:
    """The contract's topics of a plant side besides its state (plant_sim, servo_driver, the bridge).

    Args:
        node: The plant-side node.
        validator: Its validator of /servo/command.
        on_command: The command subscription's callback (a shared executor; a node in its own
            loop takes the messages through the reader).
        lockstep: Commands reliable and queued (every step's command counts), not keep-last 1.

    Returns:
        ``(timing, done, progress, commands)``: /servo/plant/timing pre-serialized, the latched
        /servo/done and the /servo/progress publishers, and the reader of /servo/command.
    """
    timing = RawWriter(node.create_publisher(Float64MultiArray, TOPIC_PLANT_TIMING, QOS_PUBLISH), PLANT_TIMING_FIELDS)
    done = node.create_publisher(Int64, TOPIC_DONE, QOS_LATCHED)
    progress = node.create_publisher(Float64, TOPIC_PROGRESS, QOS_CONTROL)
    commands = RawReader(node.create_subscription(Float64MultiArray, TOPIC_COMMAND, on_command,
                                                  QOS_CONTROL if lockstep else QOS_LATEST, raw=True), validator)
    return timing, done, progress, commands


class Waiter:
    """Blocks until one of a few subscriptions has a message (one rcl wait set).

    Args:
        node: The node (for its context).
        subscriptions: The subscriptions to wait on.
    """

    def __init__(self, node: Any, subscriptions: Sequence[Any]) -> None:
        self._subs = [s.handle for s in subscriptions]
        self._ws = _rclpy.WaitSet(len(self._subs), 0, 0, 0, 0, 0, node.context.handle)

    def wait(self, timeout: float) -> bool:
        """Wait up to ``timeout`` seconds; True if a subscription has data."""
        ws = self._ws
        ws.clear_entities()
        for h in self._subs:
            ws.add_subscription(h)
        ws.wait(int(timeout * 1e9))
        return bool(ws.get_ready_entities('subscription'))


class ExecutorGate:
    """Whether a node has work for its executor besides the hot subscriptions its loop takes itself.

    An executor pass (``spin_once(timeout_sec=0)``) over a managed node's entities (parameter
    and lifecycle services, timers, QoS event handlers) took 430-460 µs here (median; p90
    0.9 ms, 8 % of passes over 1 ms, up to 14 ms), 20 times a second: in a 12 s realtime run
    those passes covered 67 of plant_sim's cycles and 117 of arc_controller's (2026-12-15). One
    rcl wait set over the node's timers, services, clients and other subscriptions, waited on
    with a zero timeout, says whether a pass would find anything. The 1 Hz /diagnostics timer
    still brings one pass a second, which also serves what is not in the set (QoS events,
    guard conditions).

    Args:
        node: The node.
        hot: The subscriptions the loop takes from itself (never a reason for a pass).
    """

    def __init__(self, node: Any, hot: Sequence[Any]) -> None:
        self._node = node
        self._hot = {id(s) for s in hot}
        self._key: tuple[Any, ...] = ()
        self._entities: list[tuple[Callable[[Any], None], Any]] = []
        self._ws: Any = None

    def _build(self) -> None:
        node = self._node
        subs = [s.handle for s in node.subscriptions if id(s) not in self._hot]
        timers = [t.handle for t in node.timers]
        clients = [c.handle for c in node.clients]
        services = [s.handle for s in node.services]
        self._ws = _rclpy.WaitSet(len(subs), 0, len(timers), len(clients), len(services), 0, node.context.handle)
        ws = self._ws
        self._entities = ([(ws.add_subscription, h) for h in subs] + [(ws.add_timer, h) for h in timers]
                          + [(ws.add_client, h) for h in clients] + [(ws.add_service, h) for h in services])

    def ready(self) -> bool:
        """True if a timer is due, a request or a reply is waiting, or a non-hot subscription has data."""
        node = self._node
        # entities come and go (the start gate's one-shot timer, a respawn's autostart)
        # (the entities themselves, not their ids: the key keeps them alive, so no id is reused)
        key = tuple(chain(node.subscriptions, node.timers, node.clients, node.services))
        if key != self._key:
            self._key = key
            self._build()
        ws = self._ws
        ws.clear_entities()
        for add, handle in self._entities:
            add(handle)
        ws.wait(0)
        return any(ws.get_ready_entities(kind) for kind in ('subscription', 'timer', 'client', 'service'))


class FileWriter:
    """Keeps a file at the newest text handed to it, written atomically by a thread of its own.

    arc_controller's estimates checkpoint (10 Hz) used to be written in the 1 kHz path: write
    and rename took 472 µs (median) and 5.1 ms at p99 on this VM's disk (2026-12-15), each one
    a late command or more. The loop now only hands the text over (no I/O); the thread writes
    the newest text it finds and skips any it missed. The write releases the GIL.

    Args:
        path: The file (written as ``path.tmp``, then renamed over it, so a crash mid-write
            leaves the previous version).

    Attributes:
        error: The first ``OSError`` of a write (then the writer stops), or None.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.error: OSError | None = None
        self._text: str | None = None
        self._closed = False
        self._lock = threading.Lock()        # the hand-over of a text (a submit during the swap)
        self._wake = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f'write {path.name}', daemon=True)
        self._thread.start()

    def submit(self, text: str) -> None:
        """Hand over the file's next content (cheap: no I/O in the caller)."""
        with self._lock:
            self._text = text
        self._wake.set()

    def close(self, timeout: float = 2.0) -> None:
        """Write what was handed over last, then stop the thread (waits up to ``timeout`` s)."""
        self._closed = True
        self._wake.set()
        self._thread.join(timeout)

    def _run(self) -> None:
        tmp = self.path.with_suffix('.tmp')
        while self.error is None:
            self._wake.wait()
            self._wake.clear()
            with self._lock:
                text, self._text = self._text, None
            if text is not None:
                try:
                    tmp.write_text(text)
                    os.replace(tmp, self.path)
                except OSError as exc:
                    self.error = exc
            if self._closed and self._text is None:      # a text handed over before close is written
                return


def deadline_loop(node: Any, stop: Callable[[], bool], cycle: Callable[[], None], deadlines: Callable[[], Deadlines], *,
                  hot: Sequence[Any] = (), until: Callable[[], bool] = lambda: False,
                  linger: Callable[[], bool] = lambda: True) -> None:
    """A node's own loop on absolute deadlines (plant_sim, the trajectory in realtime).

    Until t = 0 the executor serves the node (the start stamp); then each cycle sleeps to its
    deadline and calls ``cycle``, and the executor gets a pass at 20 Hz when the node's
    :class:`ExecutorGate` finds work. Once ``until()``, the executor serves the node while
    ``linger()`` (the writers outlive the delivery of their last samples).

    Args:
        node: The node (with ``gate``; ``own_loop`` is set, so it starts no timer of its own).
        stop: True once SIGINT/SIGTERM arrived.
        cycle: One cycle's work.
        deadlines: Called at t = 0: the cycle clock.
        hot: The subscriptions ``cycle`` takes from itself.
        until: True when the loop is done.
        linger: Whether to go on serving the node after the loop, until ``stop()``.
    """
    # Not the EventsExecutor: it queues one event per message the loop takes itself.
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    node.own_loop = True
    while not (stop() or node.gate.started):
        executor.spin_once(timeout_sec=0.05)
    clock = deadlines()
    gate = ExecutorGate(node, hot)
    serve = time.monotonic()
    while not (stop() or until()):
        clock.sleep()
        cycle()
        if time.monotonic() >= serve:           # parameter and lifecycle services, timers: 20 Hz
            serve = time.monotonic() + SERVICE_PERIOD
            if gate.ready():
                executor.spin_once(timeout_sec=0.0)
    while not stop() and linger():
        executor.spin_once(timeout_sec=SERVICE_PERIOD)
    executor.remove_node(node)


def serve_loop(node: Any, subscriptions: Sequence[Any], stop: Callable[[], bool], on_wake: Callable[[], None], *,
               period: float | None = None, on_period: Callable[[], None] | None = None,
               taken: Sequence[Any] = ()) -> None:
    """A node's own loop: woken by its hot subscriptions, the executor served at 20 Hz.

    Each pass waits on ``subscriptions`` (at most ``period``, or :data:`SERVICE_PERIOD`),
    then calls ``on_wake`` (which takes the messages), ``on_period`` once per ``period``
    after t = 0 (a watchdog), and gives the executor one pass every :data:`SERVICE_PERIOD`
    (every pass before t = 0, which is when the start stamp comes). Ends on ``stop()`` or
    after a lifecycle shutdown (``node.shut_down``).

    Args:
        node: The node (with ``gate`` and ``shut_down``).
        subscriptions: What wakes the loop.
        stop: True once SIGINT/SIGTERM arrived.
        on_wake: Called after every wake-up.
        period: Longest wait, and the interval of ``on_period``.
        on_period: Called once per ``period`` after t = 0.
        taken: Further subscriptions ``on_wake`` takes from without waking the loop (never a
            reason for an executor pass either).
    """
    # Not the EventsExecutor: it would queue one event per message the loop takes itself.
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    waiter = Waiter(node, subscriptions)
    gate = ExecutorGate(node, [*subscriptions, *taken])
    wait = SERVICE_PERIOD if period is None else period
    serve = next_period = 0.0
    while not (stop() or node.shut_down):
        waiter.wait(wait if node.gate.started else 0.01)
        on_wake()
        now = time.monotonic()
        if on_period is not None and node.gate.started and now >= next_period:
            next_period = now + wait
            on_period()
        if now >= serve or not node.gate.started:
            serve = now + SERVICE_PERIOD
            if not node.gate.started or gate.ready():
                executor.spin_once(timeout_sec=0.0)
    executor.remove_node(node)
