"""live: the loop's signals on a Foxglove WebSocket server (``arc-servo run --live``, ``replay --live``).

A viewer beside the loop, not a part of it. :class:`LiveFeed` is the view without ROS: the
Foxglove channels and server, fed with the samples that came; at ``rate`` > 0 it shows one
sample per ``1/rate`` (the newest of a poll at that rate, or :meth:`LiveFeed.pick`'s choice
by receive time), at ``rate`` 0 every sample.
Fields are read by name from each message's layout label, so a layout with more fields
(``eps_eff`` after ``envelope``) or fewer works; a field a message lacks is left out of its
channel (or null). Nothing is encoded for a channel nobody has subscribed to, and nothing
decoded but the reference (:meth:`LiveFeed.wanted`).

Who feeds it:

* ``arc-servo run --live``: the **recorder** (parameters ``live.*``), which takes every
  message of the loop anyway, and feeds the view at each of its 50 ms polls. One more
  reader on the six 1 kHz topics would make every publish of the loop dearer: measured on
  the 2-core VM (2026-12-15), a live view with readers of its own cost the graph 0.16 core
  (0.10 in its own process), and on time fell 0.969 → 0.958; hosted by the recorder it
  costs 0.03 core and no on-time fraction. The Foxglove SDK is built for this, one context logging to a file and a live
  server (docs/benchmarks.md, "Live view").
* ``arc-servo replay --live``: :class:`LiveView`, a node of its own with best-effort readers
  (the replay has no recorder), taking its messages raw in a poll loop at the output rate,
  without an executor.

Channels (JSON encoding, one object per sample; ``t`` is the source sample's experiment
time, the log time its receive time here, as the recorder stamps a bag; non-finite values
are null):

=====================  =================================================================
``/live/tracking``     t, y (x1 of /servo/state), y_d (/servo/desired at the state's t,
                       as the controller looks it up), e = y − y_d
``/live/command``      t, u
``/live/controller``   t, s, envelope, envelope_neg (−envelope), eps_eff (if the
                       diagnostics carry it), stale, theta1 … theta{p+2}
``/live/truth``        t, w, u_applied (simulation only)
``/live/timing``       (realtime) over the plant cycles since the previous sample: on_time (fraction
                       on time), latency and latency_max (of the fresh commands), safe (1
                       if the watchdog held the safe command in any); running totals: missed
                       (cycles, as :func:`arc_servo.analysis.loopstats.missed_cycles`),
                       late_total, invalid_total, watchdog_trips, limited_total
=====================  =================================================================

``config/foxglove_layout.json`` (:func:`foxglove_layout`) plots these, and the same signals
of a recorded bag from its /servo topics. Regenerate it after changing a channel::

    python -c "from arc_servo_ros.live import write_layout; write_layout()"
"""

from __future__ import annotations

import json
import math
import socket
from collections import deque
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import foxglove
import numpy as np
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray

from arc_servo import contract
from arc_servo.analysis.loopstats import missed_cycles
from arc_servo.bag.codec import MultiArrayCodec, decode_multiarray, get_codec
from arc_servo.contract import command_fields, desired_fields, diagnostics_fields, state_fields, truth_fields
from arc_servo.errors import BagError, ContractError

from .arc_controller import ReferenceBuffer
from .common import QOS_LATEST, ParameterError, declare, run_node
from .hotpath import Deadlines
from .params import DEFAULT_HOST, DEFAULT_PORT, PAPER, live_params
from .params_file import LIVE_VIEW

FULL_RATE_POLL = 0.02
"""Seconds between polls at ``rate`` 0 (every sample that came meanwhile is sent)."""
REFERENCE_WAIT = 0.1
"""Experiment seconds a state waits for its reference sample before y_d is extrapolated."""

QOS_LIVE_QUEUE = QoSProfile(depth=1000, reliability=ReliabilityPolicy.BEST_EFFORT, history=HistoryPolicy.KEEP_LAST)
"""Readers whose every sample is used (timing; all at rate 0): 1 s at 1 kHz, best effort."""
QOS_LIVE_REFERENCE = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
"""The reference reader: reliable, so y_d is the controller's (a lost sample would widen the
interpolation); its writer, the trajectory, publishes ahead in bursts, off the loop's 1 kHz path."""

TOPIC_LIVE_TRACKING = '/live/tracking'
TOPIC_LIVE_COMMAND = '/live/command'
TOPIC_LIVE_CONTROLLER = '/live/controller'
TOPIC_LIVE_TRUTH = '/live/truth'
TOPIC_LIVE_TIMING = '/live/timing'
TIMING_TOTALS = ('late_total', 'invalid_total', 'watchdog_trips', 'limited_total')
"""Running counters of /servo/plant/timing passed on as they are."""
WATCHED = (contract.TOPIC_STATE, contract.TOPIC_DESIRED, contract.TOPIC_COMMAND, contract.TOPIC_DIAGNOSTICS,
           contract.TOPIC_TRUTH, contract.TOPIC_PLANT_TIMING)
"""The loop's topics the live view subscribes to."""


def channel_fields(estimates: int) -> dict[str, tuple[str, ...]]:
    """Fields of each live channel (the module docstring says what they are).

    Args:
        estimates: Number of parameter estimates (p + 2).

    Returns:
        Channel topic -> field names.
    """
    return {
        TOPIC_LIVE_TRACKING: ('t', 'y', 'y_d', 'e'),
        TOPIC_LIVE_COMMAND: ('t', 'u'),
        TOPIC_LIVE_CONTROLLER: ('t', 's', 'envelope', 'envelope_neg', 'eps_eff', 'stale',
                                *(f'theta{i}' for i in range(1, estimates + 1))),
        TOPIC_LIVE_TRUTH: ('t', 'w', 'u_applied'),
        TOPIC_LIVE_TIMING: ('t', 'on_time', 'latency', 'latency_max', 'safe', 'missed', *TIMING_TOTALS),
    }


def parse_address(spec: str) -> tuple[str, int]:
    """``[HOST:]PORT`` as ``--live`` takes it; empty: the defaults.

    Args:
        spec: ``8765``, ``127.0.0.1:8765``, ``[::1]:8765``, or ``''``.

    Returns:
        (host, port).

    Raises:
        ValueError: Not of that form, or the port out of 1–65535.
    """
    spec = spec.strip()
    if not spec:
        return DEFAULT_HOST, DEFAULT_PORT
    host, sep, port = spec.rpartition(':')
    host = host.strip().removeprefix('[').removesuffix(']') if sep else DEFAULT_HOST
    if not host or not port.strip().isdigit() or not 1 <= int(port) <= 65535:
        raise ValueError(f'expected [HOST:]PORT with a port in 1-65535 (e.g. {DEFAULT_HOST}:{DEFAULT_PORT}), '
                         f'got {spec!r}')
    return host, int(port)


def check_address(host: str, port: int) -> None:
    """Whether a server could listen on host:port now (before anything is started).

    Raises:
        ValueError: The host is unknown, or the port is taken or not permitted.
    """
    try:
        family, kind, proto, _, addr = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0]
    except socket.gaierror as exc:
        raise ValueError(f'unknown host {host!r} ({exc.strerror})') from None
    with socket.socket(family, kind, proto) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)    # as a server does
        try:
            probe.bind(addr)
        except OSError as exc:
            raise ValueError(f'cannot listen on {host}:{port} ({exc.strerror})') from None


def watched(endpoints: dict[str, tuple[int, int]]) -> dict[str, tuple[int, int]]:
    """A graph's expected endpoints with the live view's readers: one subscriber more on each.

    Waiting for them before t = 0 means the view misses no first sample.

    Args:
        endpoints: topic -> (publishers, subscribers), as the monitor takes them.

    Returns:
        The same, one more subscriber on each of :data:`WATCHED` present.
    """
    return {t: (pubs, subs + (t in WATCHED)) for t, (pubs, subs) in endpoints.items()}


class FieldDecoder:
    """Reads the fields of serialized Float64MultiArray messages by name.

    A message of the layout seen last is unpacked with that layout's codec (the canonical
    bytes of the project's writers); anything else is decoded in full, and its layout
    becomes the one expected next.

    Attributes:
        invalid: Messages that did not decode (skipped).
    """

    def __init__(self) -> None:
        self._codec: MultiArrayCodec | None = None
        self.invalid = 0

    def fields(self, raw: bytes) -> dict[str, float] | None:
        """The fields of one serialized message by name, or None (counted in ``invalid``)."""
        codec = self._codec
        if codec is not None and len(raw) == codec.size and raw.startswith(codec.prefix):
            return dict(zip(codec.labels, codec.packer.unpack_from(raw, len(codec.prefix)), strict=True))
        try:
            labels, data = decode_multiarray(raw)
            if not labels or len(labels) != len(data):
                raise ContractError(f'{len(labels)} labels for {len(data)} values')
            self._codec = get_codec(labels)
        except (BagError, ContractError):
            self.invalid += 1
            return None
        return dict(zip(labels, data.tolist(), strict=True))

    def decode(self, raws: Sequence[tuple[bytes, int]]) -> list[tuple[dict[str, float], int]]:
        """(fields, receive time) of each (message, receive time) that decodes, in order."""
        out = []
        for raw, rx in raws:
            fields = self.fields(raw)
            if fields is not None:
                out.append((fields, rx))
        return out


class FieldReader(FieldDecoder):
    """Takes one topic's serialized Float64MultiArray messages and reads their fields by name.

    The subscription's callback is never called (no executor spins it).

    Args:
        subscription: An rclpy subscription (``raw=True``) of ``Float64MultiArray``.

    Attributes:
        taken: Messages taken.
    """

    def __init__(self, subscription: Any) -> None:
        super().__init__()
        self._handle = subscription.handle
        self._type = subscription.msg_type
        self.taken = 0

    def take(self, newest_only: bool = False) -> list[tuple[dict[str, float], int]]:
        """Drain the queue.

        Args:
            newest_only: Decode only the newest message (the others are dropped).

        Returns:
            (fields by name, receive time in ns) of each message that decoded, oldest first.
        """
        raws = []
        with self._handle:
            while (got := self._handle.take_message(self._type, True)) is not None:
                raws.append(got)
        self.taken += len(raws)
        if newest_only:
            raws = raws[-1:]
        return self.decode([(raw, info['received_timestamp']) for raw, info in raws])


def _finite(v: float | None) -> float | None:
    return v if v is not None and math.isfinite(v) else None


NEWEST = (contract.TOPIC_STATE, contract.TOPIC_COMMAND, contract.TOPIC_DIAGNOSTICS, contract.TOPIC_TRUTH)
"""Topics of which a decimated view needs only the newest sample of each poll (the reference
and the plant's timing are used whole: y_d is looked up, the timing summarised)."""
CHANNEL_SOURCES: dict[str, tuple[str, ...]] = {
    TOPIC_LIVE_TRACKING: (contract.TOPIC_STATE, contract.TOPIC_DESIRED),
    TOPIC_LIVE_COMMAND: (contract.TOPIC_COMMAND,), TOPIC_LIVE_CONTROLLER: (contract.TOPIC_DIAGNOSTICS,),
    TOPIC_LIVE_TRUTH: (contract.TOPIC_TRUTH,), TOPIC_LIVE_TIMING: (contract.TOPIC_PLANT_TIMING,)}
"""The loop topics each live channel is made of."""


class LiveFeed:
    """The live channels and their Foxglove WebSocket server, fed with the loop's samples (no ROS).

    Whoever holds the loop's messages feeds it (:meth:`feed`): the recorder of ``arc-servo run
    --live`` at each of its polls, with :meth:`pick`'s samples (it takes every message anyway,
    so the view adds no reader to the 1 kHz topics); or the :class:`LiveView` node of
    ``arc-servo replay --live``, polling at the output rate.

    Args:
        host: Address the server listens on.
        port: Its TCP port (0: any free one).
        rate: Messages per second and channel (0: every sample).
        period: The loop period T (s), to count missed cycles.
        estimates: Parameter estimates in the controller channel's schema (p + 2).

    Raises:
        RuntimeError: The server cannot listen on host:port.
    """

    def __init__(self, host: str, port: int, rate: float, period: float, estimates: int) -> None:
        self.rate = rate
        self.every = rate == 0
        self.poll_period = FULL_RATE_POLL if self.every else 1.0 / rate
        self.step_ns = 0 if self.every else int(round(1e9 / rate))     # output period, in receive time
        self._due: dict[str, int] = {}                                   # per topic: next receive time to pick
        self._held: list[tuple[dict[str, float], int]] = []              # timing samples of the open period
        self.period = period
        self.tol = 1e-6 * period           # two reference times this close are one sample (as the controller)
        self.refs: ReferenceBuffer | None = None
        self.pending: deque[tuple[dict[str, float], int]] = deque()     # states waiting for their reference
        self.missed = 0
        self.fox = foxglove.Context()
        self.channels = {topic: foxglove.Channel(topic, context=self.fox, schema={
            'title': f'arc_servo.live.{topic.rsplit("/", 1)[1]}', 'type': 'object',
            'properties': {f: {'type': ['number', 'null']} for f in fields}})
            for topic, fields in channel_fields(estimates).items()}
        self.sent = dict.fromkeys(self.channels, 0)
        self.server = foxglove.start_server(name='arc-servo', host=host, port=port, context=self.fox)
        self.closed = False

    def describe(self, host: str) -> str:
        """``Foxglove WebSocket server on ws://HOST:PORT, 50 Hz on /live/...`` for the log."""
        return (f'Foxglove WebSocket server on ws://{host}:{self.server.port}, '
                f'{"every sample" if self.every else f"{self.rate:g} Hz"} on {", ".join(self.channels)}')

    def wanted(self) -> set[str]:
        """The loop topics to decode now: the reference always, the others while a channel needs them.

        The reference is kept whether anyone watches or not: a viewer who subscribes later
        gets states whose reference samples came before it did (in lockstep the trajectory
        runs 0.25 s or more ahead), and their y_d was then extrapolated backwards from the
        oldest sample the view had, 10⁻³ off (a CI run, 2026-12-16). Decoding and keeping a
        sample costs 2.5 µs here, 0.0025 core at 1 kHz. Nobody watching, the other topics are
        not decoded at all.
        """
        return {contract.TOPIC_DESIRED} | {src for topic, ch in self.channels.items() if ch.has_sinks()
                                           for src in CHANNEL_SOURCES[topic]}

    def newest_only(self, topic: str) -> bool:
        """Whether a poll at the output rate needs only the newest sample of ``topic``."""
        return not self.every and topic in NEWEST

    def pick(self, topic: str, items: Sequence[tuple[Any, int]]) -> Sequence[tuple[Any, int]]:
        """Of the messages of a :meth:`newest_only` topic, one per output period of receive time.

        For a feeder that takes messages less often than the output rate (the recorder:
        every 50 ms) and still wants the view at its rate; other topics pass whole.

        Args:
            topic: The loop topic.
            items: (message, receive time in ns), oldest first.

        Returns:
            The items to feed, at most one per ``1/rate`` of receive time.
        """
        if not self.newest_only(topic):
            return items
        out = []
        due = self._due.get(topic, 0)
        for item in items:
            if item[1] >= due:
                out.append(item)
                due = item[1] + self.step_ns
        self._due[topic] = due
        return out

    def _send(self, topic: str, log_time: int, payload: dict[str, float | None]) -> None:
        channel = self.channels[topic]
        if channel.has_sinks():       # nobody watches it: nothing to encode
            channel.log(json.dumps({k: _finite(v) for k, v in payload.items()}).encode(), log_time=log_time)
            self.sent[topic] += 1

    def feed(self, samples: Mapping[str, Sequence[tuple[dict[str, float], int]]]) -> None:
        """Publish what came since the last feed on the channels.

        Args:
            samples: Loop topic -> (fields by name, receive time in ns) of its messages since
                the last feed, oldest first (of a :meth:`newest_only` topic only those to
                show: the newest of a poll at the output rate, or :meth:`pick`'s); a topic
                may be missing.
        """
        for fields, _ in samples.get(contract.TOPIC_DESIRED, ()):
            self._add_reference(fields)
        self.pending.extend(s for s in samples.get(contract.TOPIC_STATE, ()) if 't' in s[0])
        while self.pending:
            fields, rx = self.pending[0]
            if self._reference_due(fields['t']):
                break
            self.pending.popleft()
            self._send(*self._tracking(fields, rx))
        for topic, publish in ((contract.TOPIC_COMMAND, self._command), (contract.TOPIC_DIAGNOSTICS, self._controller),
                               (contract.TOPIC_TRUTH, self._truth)):
            for fields, rx in samples.get(topic, ()):
                if 't' in fields:
                    self._send(*publish(fields, rx))
        for window in self._windows(samples.get(contract.TOPIC_PLANT_TIMING, ())):
            self._send(TOPIC_LIVE_TIMING, window[-1][1], self._timing([f for f, _ in window]))

    def _windows(self, timing: Sequence[tuple[dict[str, float], int]]) -> list[list[tuple[dict[str, float], int]]]:
        """The plant's timing samples as complete output periods of receive time (each its own at rate 0).

        The samples of the period still open are held until a later one arrives, so that a
        period split between two feeds is still one message.
        """
        if self.every:
            return [[s] for s in timing]
        out: list[list[tuple[dict[str, float], int]]] = []
        held = self._held
        for s in timing:
            if held and s[1] // self.step_ns != held[0][1] // self.step_ns:
                out.append(held)
                held = []
            held.append(s)
        self._held = held
        return out

    def _reference_due(self, t: float) -> bool:
        """Whether a state at t should wait for its reference sample, which is still to come.

        The reference comes ahead of the state (the trajectory's preview), but a reader may
        get the state first (the first burst of the reference can come after the first
        state); a state waits until its reference came, or until a state REFERENCE_WAIT newer
        has come (the trajectory stopped or there is none: y_d is then extrapolated, as the
        controller does, or null).
        """
        if self.refs is not None and self.refs.newest() >= t - self.tol:
            return False
        return self.pending[-1][0]['t'] - t < REFERENCE_WAIT

    def _add_reference(self, fields: dict[str, float]) -> None:
        t = fields.get('t')
        values = [v for k, v in fields.items() if k != 't']
        if t is None or not values:
            return
        if self.refs is None or self.refs.n != len(values) - 1:     # first sample, or another order
            self.refs = ReferenceBuffer(len(values) - 1)
        if t > self.refs.newest():          # the buffer is looked up by bisection
            self.refs.add(t, values)

    def _tracking(self, f: dict[str, float], rx: int) -> tuple[str, int, dict[str, float | None]]:
        y = f.get('x1')
        ref = self.refs.at(f['t'], self.tol)[0] if self.refs is not None else None
        yd = ref[0] if ref else None
        e = y - yd if y is not None and yd is not None else None
        return TOPIC_LIVE_TRACKING, rx, {'t': f['t'], 'y': y, 'y_d': yd, 'e': e}

    @staticmethod
    def _command(f: dict[str, float], rx: int) -> tuple[str, int, dict[str, float | None]]:
        return TOPIC_LIVE_COMMAND, rx, {'t': f['t'], 'u': f.get('u')}

    @staticmethod
    def _controller(f: dict[str, float], rx: int) -> tuple[str, int, dict[str, float | None]]:
        env = f.get('envelope')
        out = {'t': f['t'], 's': f.get('s'), 'envelope': env, 'envelope_neg': None if env is None else -env}
        if 'eps_eff' in f:
            out['eps_eff'] = f['eps_eff']
        out['stale'] = f.get('stale')
        out.update((k, v) for k, v in f.items() if k.startswith('theta'))
        return TOPIC_LIVE_CONTROLLER, rx, out

    @staticmethod
    def _truth(f: dict[str, float], rx: int) -> tuple[str, int, dict[str, float | None]]:
        return TOPIC_LIVE_TRUTH, rx, {'t': f['t'], 'w': f.get('w'), 'u_applied': f.get('u_applied')}

    def _timing(self, fs: Sequence[dict[str, float]]) -> dict[str, float | None]:
        """One /live/timing sample from the plant cycles of one poll."""
        last = fs[-1]
        on = [f['on_time'] for f in fs if 'on_time' in f]
        lat = [f['latency'] for f in fs if f.get('fresh', 1.0) > 0.5 and math.isfinite(f.get('latency', math.nan))]
        dts = [f['dt'] for f in fs if 'dt' in f]
        if dts:
            self.missed += missed_cycles(np.asarray(dts), self.period)
        safe = [f['safe'] for f in fs if 'safe' in f]
        out = {'t': last.get('t'), 'on_time': sum(on) / len(on) if on else None,
               'latency': sum(lat) / len(lat) if lat else None, 'latency_max': max(lat) if lat else None,
               'safe': max(safe) if safe else None, 'missed': float(self.missed)}
        out.update((k, last[k]) for k in TIMING_TOTALS if k in last)
        return out

    def close(self) -> str:
        """Stop the server (its clients see the connection close); what was sent, for the log."""
        if not self.closed:
            self.closed = True
            self.server.stop()
        return f'live view closed: sent {self.sent}'


def start_feed(values: Mapping[str, Any]) -> LiveFeed:
    """A :class:`LiveFeed` from the values of :func:`~arc_servo_ros.params.live_params`.

    Raises:
        ParameterError: The server cannot listen on host:port.
    """
    try:
        return LiveFeed(values['host'], values['port'], values['rate'], values['period'], values['estimates'])
    except RuntimeError as exc:
        raise ParameterError(f"parameters 'host', 'port': cannot listen on "
                             f"{values['host']}:{values['port']} ({exc})") from None


class LiveView(Node):
    """The live view as a node of its own, with its own readers (``arc-servo replay --live``).

    Keyword arguments go to rclpy's Node; a ParameterError at construction means
    a parameter out of range, or the server cannot listen on host:port.
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(LIVE_VIEW, **kwargs)
        values = declare(self, live_params())
        self.feed = start_feed(values)
        newest = QOS_LIVE_QUEUE if self.feed.every else QOS_LATEST
        qos = {contract.TOPIC_DESIRED: QOS_LIVE_REFERENCE, contract.TOPIC_PLANT_TIMING: QOS_LIVE_QUEUE}
        self.readers = {topic: FieldReader(self.create_subscription(Float64MultiArray, topic, self._unused,
                                                                    qos.get(topic, newest), raw=True))
                        for topic in WATCHED}
        self.get_logger().info(self.feed.describe(values['host']))

    @staticmethod
    def _unused(raw: bytes) -> None:
        """Subscription callback; never called: the poll loop takes the messages."""

    def poll(self) -> None:
        """Take what came since the last poll and publish it on the channels."""
        self.feed.feed({topic: r.take(newest_only=self.feed.newest_only(topic)) for topic, r in self.readers.items()})

    def spin_polling(self, stop: Callable[[], bool]) -> None:
        """Process mode: poll at the output rate until ``stop()``."""
        deadlines = Deadlines(self.feed.poll_period)
        while not stop():
            deadlines.sleep()
            self.poll()

    def close(self) -> None:
        """Stop the server (its clients see the connection close)."""
        if not self.feed.closed:
            sent = self.feed.close()
            invalid = {t: r.invalid for t, r in self.readers.items() if r.invalid}
            self.get_logger().info(f'{sent}; took {({t: r.taken for t, r in self.readers.items()})}'
                                   + (f'; undecodable messages skipped: {invalid}' if invalid else ''))


# --------------------------------------------------------------------------
# the Foxglove layout: these channels live, the same signals from a bag's /servo topics

LAYOUT_FILE = Path(__file__).resolve().parents[1] / 'config' / 'foxglove_layout.json'
"""The layout in the package's sources (installed to share/arc_servo_ros/config)."""
FOLLOW_SECONDS = 10.0
"""Width of the plots' time window while following a live source."""


def _bag(topic: str, fields: Sequence[str], name: str) -> str:
    return f'{topic}.data[{list(fields).index(name)}]'


def _plot(title: str, series: Sequence[tuple[str, str]], hidden: Sequence[str] = ()) -> dict[str, Any]:
    return {'foxglovePanelTitle': title,
            'paths': [{'value': path, 'label': label, 'enabled': label not in hidden,
                       'timestampMethod': 'receiveTime'} for path, label in series],
            'showXAxisLabels': True, 'showYAxisLabels': True, 'showLegend': True, 'legendDisplay': 'floating',
            'showPlotValuesInLegend': False, 'isSynced': True, 'xAxisVal': 'timestamp',
            'followingViewWidth': FOLLOW_SECONDS, 'sidebarDimension': 240}


def foxglove_layout(p: int = len(PAPER['plant']['regressors'])) -> dict[str, Any]:
    """The Foxglove layout (``Import from file``) of the live channels and of a bag.

    Each plot lists the live channel's series and, labelled ``(bag)``, the same signal of a
    recorded bag (``/servo/state.data[1]`` is x1 = y); a source shows the series it has.
    The bag has no e (y and y_d are on two topics) and no missed-cycle count.

    Args:
        p: Number of regressors (the bag's diagnostics hold p + 2 estimates).

    Returns:
        The layout, as Foxglove exports one.
    """
    diag, timing = diagnostics_fields(p), contract.PLANT_TIMING_FIELDS
    live = channel_fields(p + 2)
    x1, yd = _bag(contract.TOPIC_STATE, state_fields(1), 'x1'), _bag(contract.TOPIC_DESIRED, desired_fields(1), 'yd')
    env = _bag(contract.TOPIC_DIAGNOSTICS, diag, 'envelope')
    plots = {
        'Plot!tracking': _plot('tracking: y, y_d', [
            (f'{TOPIC_LIVE_TRACKING}.y', 'y'), (f'{TOPIC_LIVE_TRACKING}.y_d', 'y_d'),
            (x1, 'y (bag)'), (yd, 'y_d (bag)')]),
        'Plot!error': _plot('error: e, s, ±envelope', [
            (f'{TOPIC_LIVE_TRACKING}.e', 'e'), (f'{TOPIC_LIVE_CONTROLLER}.s', 's'),
            (f'{TOPIC_LIVE_CONTROLLER}.envelope', '+envelope'), (f'{TOPIC_LIVE_CONTROLLER}.envelope_neg', '-envelope'),
            (f'{TOPIC_LIVE_CONTROLLER}.eps_eff', 'eps_eff'),
            (_bag(contract.TOPIC_DIAGNOSTICS, diag, 's'), 's (bag)'), (env, '+envelope (bag)'),
            (f'{env}.@negative', '-envelope (bag)')], hidden=('eps_eff',)),
        'Plot!control': _plot('control: u, w', [
            (f'{TOPIC_LIVE_COMMAND}.u', 'u'), (f'{TOPIC_LIVE_TRUTH}.w', 'w'),
            (f'{TOPIC_LIVE_TRUTH}.u_applied', 'u_applied'),
            (_bag(contract.TOPIC_COMMAND, command_fields(), 'u'), 'u (bag)'),
            (_bag(contract.TOPIC_TRUTH, truth_fields(), 'w'), 'w (bag)'),
            (_bag(contract.TOPIC_TRUTH, truth_fields(), 'u_applied'), 'u_applied (bag)')],
            hidden=('u_applied', 'u_applied (bag)')),
        'Plot!estimates': _plot('estimates: theta_hat', [
            *((f'{TOPIC_LIVE_CONTROLLER}.{k}', k) for k in live[TOPIC_LIVE_CONTROLLER] if k.startswith('theta')),
            *((_bag(contract.TOPIC_DIAGNOSTICS, diag, k), f'{k} (bag)') for k in diag if k.startswith('theta'))]),
        'Plot!timing': _plot('loop timing: on time, latency (s)', [
            (f'{TOPIC_LIVE_TIMING}.on_time', 'on_time'), (f'{TOPIC_LIVE_TIMING}.latency', 'latency'),
            (f'{TOPIC_LIVE_TIMING}.latency_max', 'latency_max'),
            (_bag(contract.TOPIC_PLANT_TIMING, timing, 'on_time'), 'on_time (bag)'),
            (_bag(contract.TOPIC_PLANT_TIMING, timing, 'latency'), 'latency (bag)')]),
        'Plot!counts': _plot('missed, late; watchdog', [
            (f'{TOPIC_LIVE_TIMING}.missed', 'missed'), (f'{TOPIC_LIVE_TIMING}.late_total', 'late_total'),
            (f'{TOPIC_LIVE_TIMING}.safe', 'safe'), (f'{TOPIC_LIVE_TIMING}.watchdog_trips', 'watchdog_trips'),
            (_bag(contract.TOPIC_PLANT_TIMING, timing, 'late_total'), 'late_total (bag)'),
            (_bag(contract.TOPIC_PLANT_TIMING, timing, 'safe'), 'safe (bag)'),
            (_bag(contract.TOPIC_PLANT_TIMING, timing, 'watchdog_trips'), 'watchdog_trips (bag)')]),
    }

    def row(a: str, b: str) -> dict[str, Any]:
        return {'direction': 'row', 'first': a, 'second': b, 'splitPercentage': 50}

    tree = {'direction': 'column', 'first': 'Plot!tracking', 'splitPercentage': 25, 'second': {
        'direction': 'column', 'first': 'Plot!error', 'splitPercentage': 33, 'second': {
            'direction': 'column', 'splitPercentage': 50,
            'first': row('Plot!control', 'Plot!estimates'), 'second': row('Plot!timing', 'Plot!counts')}}}
    return {'configById': plots, 'globalVariables': {}, 'userNodes': {}, 'linkedGlobalVariables': [],
            'playbackConfig': {'speed': 1}, 'layout': tree}


def layout_text(p: int = len(PAPER['plant']['regressors'])) -> str:
    """:func:`foxglove_layout` as the file holds it."""
    return json.dumps(foxglove_layout(p), indent=2, ensure_ascii=False) + '\n'


def write_layout(path: Path = LAYOUT_FILE) -> None:
    """Write the paper scenario's layout (:func:`layout_text`) to ``path``."""
    path.write_text(layout_text(), encoding='utf-8')


def main(args: list[str] | None = None) -> int:
    """Console script ``live``."""
    return run_node(LiveView, args, polling=True)


if __name__ == '__main__':
    raise SystemExit(main())
