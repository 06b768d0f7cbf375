"""recorder: writes every /servo topic (and /clock) to a rosbag2 bag with MCAP storage.

Messages are subscribed in raw form and the bytes rclpy received are stored unchanged
(no deserialisation, no re-serialisation), stamped with the middleware's receive time
(in a shared executor, with the callback's time).
The run's configuration goes into the bag's custom_data. The bag is flushed every
``flush_period`` seconds, which bounds what a SIGKILL of this process can lose; on SIGINT
the node drains what is still queued before it closes the bag.

As a process of its own (``main``), the recorder does not wake up for every message: it
takes whatever is queued every ``poll_period`` (the subscriptions' queues hold 5000
samples per topic). On this machine each wake-up of an rclpy process costs 0.1–0.3 ms of
CPU, and six topics at 1 kHz would otherwise keep a whole core busy beside the loop.
Gaps in the publishers' sequence numbers are counted as lost messages, and the total goes
into custom_data (``arc_servo.recorder_lost``) when the bag closes. After each take the
recorder publishes on /servo/recorder/progress the t up to which it holds every
``progress_topics`` stream (the smallest newest t among them; delivery is in order per
topic, not across topics). In lockstep mode plant_sim does not run more than
``recorder_lag`` seconds of simulated time ahead of it, so a loop faster than the recorder
cannot overflow its queues; at the end of every run the launcher waits until this
progress reaches the plant's last step before it stops the writers. Inside a shared
executor (tests), the subscriptions' callbacks write the messages instead.

The bag's ``arc_servo.status`` is the recorder's own finding (:mod:`arc_servo.runstatus`):
``complete`` only once the plant side announced the end of the run on /servo/done, else
``interrupted`` or ``diverged`` with the t reached and why (the launcher's reason from
``stop_reason_file``, or the signal that stopped the recorder: SIGTERM when the launcher
was killed), so a bag says the truth when nobody is left to say it.
"""

from __future__ import annotations

import json
import math
import time
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64, Float64MultiArray, Int64

from arc_servo.bag import CONFIG_KEY, SOURCE_KEY, BagWriter, decode_multiarray
from arc_servo.bag.codec import encode_float64
from arc_servo.contract import (
    ABSURD,
    CLOCK_MSGTYPE,
    DIAGNOSTICS_MSGTYPE,
    MSGTYPE,
    TOPIC_CLOCK,
    TOPIC_COMMAND,
    TOPIC_DESIRED,
    TOPIC_DIAGNOSTICS,
    TOPIC_PLANT_TIMING,
    TOPIC_ROS_DIAGNOSTICS,
    TOPIC_STATE,
    TOPIC_TRUTH,
    contract,
)
from arc_servo.errors import BagError, ContractError
from arc_servo.runstatus import DIVERGED, read_reason, run_status, status_kind
from arc_servo.sim.result_bag import DIVERGENCE_KEY

from .common import (
    QOS_CONTROL,
    QOS_LATCHED,
    QOS_RECORD,
    QOS_RECORD_LATCHED,
    TOPIC_DONE,
    TOPIC_RECORDER_PROGRESS,
    LogThrottle,
    Param,
    ParameterError,
    StartGate,
    declare,
    nest,
    run_node,
    wall_ns,
)
from .hotpath import raw_publish, take_message
from .params import WAIT_MATCHED, live_params

SINCE_FIRST = frozenset({TOPIC_ROS_DIAGNOSTICS})
"""Topics whose writers publish before the graph is matched: loss counted from the first sample received."""
GRAPH_KEY = 'arc_servo.graph'
LOST_KEY = 'arc_servo.recorder_lost'
DEFAULT_TOPICS = [TOPIC_DESIRED, TOPIC_STATE, TOPIC_COMMAND, TOPIC_DIAGNOSTICS, TOPIC_TRUTH,
                  TOPIC_PLANT_TIMING, TOPIC_CLOCK, TOPIC_ROS_DIAGNOSTICS]
POLL_PERIOD = 0.05
"""Default seconds between the recorder's takes of its queues (``poll_period``, process mode)."""
# the message class and bag type of the topics that are not Float64MultiArray
_OTHER_TYPES = {TOPIC_CLOCK: (Clock, CLOCK_MSGTYPE), TOPIC_ROS_DIAGNOSTICS: (DiagnosticArray, DIAGNOSTICS_MSGTYPE)}


def _contract_layouts(config: dict[str, Any]) -> dict[str, tuple[str, ...]]:
    """The contract's field lists for the plant of a run configuration.

    Args:
        config: The run configuration (a scenario as a dict), possibly empty.

    Returns:
        Topic -> fields for the plant's n and p; {} if the configuration names no plant.
    """
    try:
        plant = config['plant']
        return contract(int(plant['order']), len(plant['regressors']))
    except (KeyError, TypeError, ValueError, ContractError):
        return {}


class Recorder(Node):
    """Bag recorder node (see the module docstring).

    Keyword arguments go to rclpy's Node; a ParameterError at construction means
    no bag path, an existing bag, or bad configuration JSON.
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__('recorder', **kwargs)
        self.log_every = LogThrottle()
        values = declare(self, [
            Param('bag', '', 'bag folder to create (must not exist)'),
            Param('topics', DEFAULT_TOPICS, 'topics to record'),
            Param('config_json', '{}', 'run configuration (JSON) stored in custom_data'),
            Param('graph_json', '{}', 'how the graph ran (mode, plant, domain), stored in custom_data'),
            Param('source', 'node_graph', 'what produced the bag, stored in custom_data'),
            Param('flush_period', 0.1, 'seconds between flushes: a SIGKILL loses about this much', 0.01, 60.0),
            Param('progress_topics', [TOPIC_STATE, TOPIC_COMMAND, TOPIC_DIAGNOSTICS, TOPIC_TRUTH],
                  'topics whose newest t bounds the progress this recorder reports (each must '
                  'also be recorded; the launcher drops truth for a hardware plant)'),
            # 50 ms: one wake-up takes ~300 queued messages at once, and the progress it then
            # publishes (to the launcher's monitor and, in lockstep, plant_sim's flow control)
            # stays at <= 20 Hz (at 5 ms: up to 200 Hz, each a wake-up of the monitor)
            Param('poll_period', POLL_PERIOD, 'seconds between takes of the queued messages (process mode)', 1e-4, 1.0),
            Param('stop_reason_file', '', 'file in which the launcher says why it ends the run early, read when '
                  'the bag closes (arc_servo.runstatus; empty: none)'),
            WAIT_MATCHED,
        ] + live_params('live.', host=''))
        if not values['bag']:
            raise ParameterError("parameter 'bag': a bag folder is required")
        for key in ('config_json', 'graph_json'):
            try:
                json.loads(values[key])
            except ValueError as exc:
                raise ParameterError(f'parameter {key!r}: invalid JSON ({exc})') from None
        config = json.loads(values['config_json'])
        run = config.get('run') if isinstance(config, dict) else None
        try:
            self.duration = float(run['duration'])     # the run's end, for the status
        except (KeyError, TypeError, ValueError):
            self.duration = math.nan
        self.stop_reason_file = values['stop_reason_file']
        self.stop_signal: int | None = None             # set by run_node when a signal stops the node
        self.done: int | None = None                    # /servo/done: the plant side reached the end
        try:
            self.writer = BagWriter(values['bag'], {}, custom_data={
                CONFIG_KEY: values['config_json'], GRAPH_KEY: values['graph_json'],
                SOURCE_KEY: values['source']})
            for topic in values['topics']:
                self.writer.add_topic(topic, _OTHER_TYPES.get(topic, (None, MSGTYPE))[1])
            self.writer.open()
        except Exception as exc:  # noqa: BLE001 - any failure to create the bag is this parameter's fault
            raise ParameterError(f"parameter 'bag': {exc}") from None
        missing = [t for t in values['progress_topics'] if t not in values['topics']]
        if missing:
            raise ParameterError(f"parameter 'progress_topics': {missing} not in 'topics'")
        self.counts = {t: 0 for t in values['topics']}
        self.newest = {t: -1.0 for t in values['progress_topics']}
        # The layout each progress topic must have: the contract's for the run's plant, or,
        # without a configuration to take n and p from, the topic's first usable layout.
        layouts = _contract_layouts(json.loads(values['config_json']))
        self._labels: dict[str, Any] = {t: f for t, f in layouts.items() if t in self.newest}
        self.foreign = {t: 0 for t in self.newest}    # recorded, but not counted in the progress
        self.lost = {t: 0 for t in values['topics']}
        self._seq: dict[tuple[str, bytes], list[int]] = {}   # [highest seq, received] per publisher
        self.last_rx = time.monotonic()
        self.closed = False
        self.flush_period = values['flush_period']
        self.flush_max = 0.0
        self.poll_period = values['poll_period']
        self.subs = []
        for topic in values['topics']:
            cls = _OTHER_TYPES.get(topic, (Float64MultiArray, MSGTYPE))[0]
            qos = QOS_RECORD_LATCHED if topic == TOPIC_DESIRED else QOS_RECORD   # match the writer's
            self.subs.append((topic, self.create_subscription(cls, topic, self._writer_for(topic),
                                                              qos, raw=True)))
        self.done_sub = self.create_subscription(Int64, TOPIC_DONE, self._on_done, QOS_LATCHED)
        self.live: Any = None     # the live view of `arc-servo run --live` (arc_servo_ros.live.LiveFeed)
        if values['live.host']:
            self._start_live(nest(values, 'live'))
        self.create_timer(self.flush_period, self._flush)
        self.pub_progress = self.create_publisher(Float64, TOPIC_RECORDER_PROGRESS, QOS_CONTROL)
        # pre-serialized: as a message object a progress publish took 380 µs (median; up to 100
        # a second in lockstep), pre-serialized 112 against 194 µs in a micro-benchmark
        # (docs/benchmarks.md, "rclpy's handle guard")
        self.publish_progress = raw_publish(self.pub_progress)
        self.state_t = -1.0     # the progress: every progress topic is held up to here
        # In a launched run the recorder listens for the start stamp too, once its readers are
        # matched, so that t = 0 waits for it as for the loop nodes (StartGate); it needs no
        # stamp itself, and started by hand it does not listen (`arc-servo start --expect 3`).
        self.gate = (StartGate(self, lambda: None, wait_matched=values['wait_matched'])
                     if values['wait_matched'] else None)
        self.get_logger().info(f'recording {len(self.counts)} topics to {values["bag"]}')

    def _start_live(self, values: dict[str, Any]) -> None:
        """Host the live view: its server, fed from the messages this recorder takes anyway."""
        from .live import WATCHED, FieldDecoder, start_feed  # noqa: PLC0415 - foxglove only for a live view

        self.live = start_feed(values)
        self.live_decoders = {t: FieldDecoder() for t in WATCHED if t in self.counts}
        self.live_raw: dict[str, list[tuple[bytes, int]]] = {t: [] for t in self.live_decoders}
        # fed at every poll with the samples picked by receive time at the view's rate: the
        # recorder keeps its 50 ms polls (a screen gets 20 updates a second, of 50 Hz data)
        self.create_timer(self.poll_period, self._feed_live)     # in a shared executor
        self.get_logger().info(self.live.describe(values['host']))

    def _feed_live(self) -> None:
        """Give the live view what came since the last feed (decoded only for watched channels)."""
        wanted = self.live.wanted()
        samples = {}
        for topic, raws in self.live_raw.items():
            if raws and topic in wanted:
                samples[topic] = self.live_decoders[topic].decode(self.live.pick(topic, raws))
            raws.clear()
        if samples:
            self.live.feed(samples)

    def _writer_for(self, topic: str) -> Any:
        write = self.writer.write_raw
        counts = self.counts

        def on_msg(raw: bytes) -> None:
            now = wall_ns(self)
            write(topic, now, raw)
            counts[topic] += 1
            if self.live is not None and topic in self.live_raw:
                self.live_raw[topic].append((raw, now))
            self.last_rx = time.monotonic()
            if topic in self.newest:   # (no message info here: loss is counted in poll() only)
                self._advance(topic, raw)
        return on_msg

    def _on_done(self, msg: Int64) -> None:
        self.done = int(msg.data)

    def _advance(self, topic: str, raw: bytes) -> None:
        """The newest message of a progress topic arrived: publish the progress if it moved.

        Every message is recorded as received, malformed ones too; but only a usable t (the
        message decodes, one value per field, the topic's layout, t finite and within
        ABSURD) counts, and the progress of a topic never goes back: a malformed message
        neither crashes the node nor moves (or, in lockstep, stalls) the progress.
        """
        try:
            labels, data = decode_multiarray(raw)
        except (BagError, ContractError):
            return
        if not len(data) or len(data) != len(labels) or not -ABSURD <= data[0] <= ABSURD:
            return
        expected = self._labels.setdefault(topic, labels)
        if expected != labels:                  # not the layout this topic has
            self.foreign[topic] += 1
            # said aloud: in lockstep a topic whose every message is refused stalls the run
            if self.log_every(topic):
                self.get_logger().warning(
                    f'{topic}: layout {",".join(labels)} is not {",".join(expected)}: recorded, but it does '
                    f'not count as progress ({self.foreign[topic]} such messages)')
            return
        self.newest[topic] = max(self.newest[topic], float(data[0]))
        t = min(self.newest.values())
        if t > self.state_t:
            self.state_t = t
            self.publish_progress(encode_float64(t))

    def poll(self) -> int:
        """Take and write every queued message; returns how many."""
        n = 0
        last = None
        write = self.writer.write_raw
        # the live view's share, only of the topics a subscribed channel needs (none: nothing kept)
        wanted = self.live.wanted() if self.live is not None else ()
        live = {t: raws for t, raws in self.live_raw.items() if t in wanted} if wanted else {}
        for topic, sub in self.subs:
            keep = live.get(topic)          # the live view's share (LiveFeed.pick decimates it)
            handle = sub.handle             # (a property: once per topic, not per message)
            take, mtype = handle.take_message, sub.msg_type
            with handle:
                while True:
                    got = take(mtype, True)
                    if got is None:
                        break
                    raw, info = got
                    rx = info['received_timestamp']
                    write(topic, rx, raw)
                    self.counts[topic] += 1
                    self._check_seq(topic, info)
                    n += 1
                    last = raw
                    if keep is not None:
                        keep.append((raw, rx))
            if topic in self.newest and last is not None:
                self._advance(topic, last)
            last = None
        if n:
            self.last_rx = time.monotonic()
        if self.live is not None:
            self._feed_live()
        if self.done is None:
            if (msg := take_message(self.done_sub)) is not None:
                self._on_done(msg)
        return n

    def _check_seq(self, topic: str, info: dict[str, Any]) -> None:
        """Track each publisher's sequence numbers: lost = highest seen − received.

        A writer numbers its samples 1, 2, …; samples repaired late by the reliable
        protocol arrive out of order but are not lost, while samples the writer's history
        no longer held (or sent before this reader matched) never arrive at all. The loop's
        topics start at t = 0, after every reader is matched, so a missing first sample is a
        loss; /diagnostics is published from a node's start on, before anyone waits for the
        recorder, so there the count starts at the first sample received.
        """
        seq = info.get('publication_sequence_number')
        if seq is None:
            return
        key = (topic, bytes(info['publisher_gid']['data']))
        entry = self._seq.get(key)
        if entry is None:       # [highest seen, received]; a SINCE_FIRST topic counts from this sample
            entry = self._seq[key] = [seq - 1 if topic in SINCE_FIRST else 0, 0]
        top, got = entry
        before = top - got if top > got else 0
        if seq > top:
            entry[0] = top = seq
        entry[1] = got = got + 1
        # incremental (per message, ~6,000 a second): the sum over every publisher cost O(publishers)
        self.lost[topic] += (top - got if top > got else 0) - before

    def spin_polling(self, stop: Any) -> None:
        """Process mode: take queued messages every ``poll_period`` until ``stop()``, then drain."""
        next_flush = time.monotonic() + self.flush_period
        while not stop():
            if self.gate is not None:
                # its timer and reader need the executor, which this loop does not run; the
                # stamp brings the launcher's FIFO level (StartGate)
                self.gate.poll()
                self.gate.take()
            self.poll()
            now = time.monotonic()
            if now >= next_flush:
                self._flush()
                next_flush = time.monotonic() + self.flush_period
            time.sleep(self.poll_period)
        idle_since = time.monotonic()
        while time.monotonic() - idle_since < 0.3:
            if self.poll():
                idle_since = time.monotonic()
            time.sleep(0.01)

    def _flush(self) -> None:
        # A plain method: the executor inspects a timer callback's signature.
        t0 = time.monotonic()
        self.writer.flush()
        took = time.monotonic() - t0
        self.flush_max = max(self.flush_max, took)
        if took > 0.1:     # the disk held the recorder (and, in lockstep, the loop) up
            self.get_logger().warning(f'flushing the bag took {took * 1e3:.0f} ms')

    def drain(self, executor: Any, idle: float = 0.3, limit: float = 5.0) -> None:
        """Keep receiving until nothing arrived for ``idle`` seconds (at most ``limit``)."""
        start = time.monotonic()
        while time.monotonic() - self.last_rx < idle and time.monotonic() - start < limit:
            executor.spin_once(timeout_sec=0.02)

    def status(self) -> str:
        """The bag's ``arc_servo.status``: what this recorder saw of the run's end (arc_servo.runstatus)."""
        reached = self.newest.get(TOPIC_STATE, max(self.newest.values(), default=-1.0))
        return run_status(done=self.done, t_reached=reached, duration=self.duration,
                          reason=read_reason(self.stop_reason_file), stop_signal=self.stop_signal)

    def close(self) -> None:
        """Close the bag (writes the MCAP summary and metadata.yaml) with the run's status."""
        if not self.closed:
            self.closed = True
            self.writer.set_custom_data(LOST_KEY, str(sum(self.lost.values())))
            if self.live is not None:
                self.get_logger().info(self.live.close())
            status = self.status()
            if status_kind(status) == DIVERGED:
                # the producer's stop (its /servo/done, or the launcher's word when the done did
                # not reach this recorder first), as an offline run records it: every reader of
                # the bag (analyze, compare, the metrics) then judges the run diverged, not only `run`
                self.writer.set_custom_data(DIVERGENCE_KEY, json.dumps({
                    'diverged_at': self.newest.get(TOPIC_STATE, -1.0),
                    'diverged_reason': 'the plant side stopped the loop after this sample: its state could not '
                                       'be computed (exit code 3)'}))
            self.writer.close(status=status)
            self.get_logger().info(f'run status: {status}')
            total = sum(self.counts.values())
            self.get_logger().info(f'bag closed: {total} messages ({self.counts}); '
                                   f'lost (sequence gaps): {sum(self.lost.values())} {self.lost}; '
                                   f'longest flush {self.flush_max * 1e3:.1f} ms')


def main(args: list[str] | None = None) -> int:
    """Console script ``recorder``."""
    return run_node(Recorder, args, polling=True)


if __name__ == '__main__':
    raise SystemExit(main())
