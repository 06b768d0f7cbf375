"""The nodes' 1 kHz path (arc_servo_ros.hotpath) and the processes that use it.

- Deadlines: absolute deadlines, overruns counted and skipped (a fake clock: exact counts).
- LogThrottle: the nodes' own log throttle (rclpy's costs 163 µs per suppressed call).
- ExecutorGate: an executor pass only for a due timer, a request, or a non-hot message.
- FileWriter: the checkpoint written by a thread, the newest text last, errors kept.
- RawReader: the fast path (our own canonical bytes) and the long way (another writer's
  bytes, rclpy's deserializer and the Validator) give the same values and the same verdicts.
- RawWriter and RawReader without rclpy's handle guard: delivered, and a clean error once destroyed.
- The recorder's per-message loss count (sequence gaps per publisher).
- wall_ns: the system clock read directly, /clock's time under use_sim_time.
- The separate-process graph (deadline loop, wait-set controller, raw messages) and the
  composed one (--compose) in lockstep equal the offline simulator bit for bit.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Iterator

import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.parameter import Parameter
from rclpy.serialization import serialize_message
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from arc_servo.bag import read_bag
from arc_servo.contract import TOPIC_ROS_DIAGNOSTICS, TOPIC_STATE, state_fields
from arc_servo.scenario import load_scenario
from arc_servo.sim.simulate import simulate
from arc_servo_ros import hotpath
from arc_servo_ros.common import QOS_LATEST, LogThrottle, Validator, wall_ns
from arc_servo_ros.hotpath import Deadlines, ExecutorGate, FileWriter, RawReader, RawWriter
from arc_servo_ros.recorder import Recorder


class FakeClock:
    """time.monotonic and time.sleep of the hotpath module, driven by hand."""

    def __init__(self) -> None:
        self.now = 100.0
        self.slept: list[float] = []

    def monotonic(self) -> float:
        return self.now

    def sleep(self, s: float) -> None:
        self.slept.append(s)
        self.now += s


def test_deadlines_sleep_to_absolute_deadlines_and_count_overruns(monkeypatch: pytest.MonkeyPatch) -> None:
    clock = FakeClock()
    monkeypatch.setattr(hotpath.time, 'monotonic', clock.monotonic)
    monkeypatch.setattr(hotpath.time, 'sleep', clock.sleep)
    d = Deadlines(0.001, start=100.0)
    d.sleep()                               # the first deadline is now: no sleep
    assert clock.slept == [] and d.next == pytest.approx(100.001)
    clock.now += 0.0004                     # a cycle of work: sleep the rest of the period
    d.sleep()
    assert clock.slept == [pytest.approx(0.0006)] and clock.now == pytest.approx(100.001)
    clock.now += 0.0015                     # late by 0.5 period: no overrun, no sleep
    d.sleep()
    assert len(clock.slept) == 1 and d.overruns == 0 and d.next == pytest.approx(100.003)
    clock.now = 100.0075                    # a stall of 4.5 periods past the deadline
    d.sleep()
    assert d.overruns == 1 and d.missed == 4
    # the missed deadlines are skipped, not fired back to back: the next one is in the future
    assert d.next > clock.now and d.next == pytest.approx(100.008)


@pytest.fixture
def node(ros: None) -> Iterator[rclpy.node.Node]:
    n = rclpy.create_node('hotpath_test')
    try:
        yield n
    finally:
        n.destroy_node()


def _message(values: list[float], label: str, stride: int) -> Float64MultiArray:
    m = Float64MultiArray()
    m.layout.dim = [MultiArrayDimension(label=label, size=len(values), stride=stride)]
    m.data = values
    return m


def test_log_throttle_lets_one_message_per_key_and_period_through() -> None:
    now = [10.0]
    every = LogThrottle(clock=lambda: now[0])
    assert every('stale') and not every('stale')          # the first one, then suppressed
    assert every('no reference')                          # keys throttle independently
    now[0] = 10.999
    assert not every('stale')
    now[0] = 11.0
    assert every('stale') and not every('stale')          # one period after the last one let through
    assert every('link', 5.0)
    now[0] = 15.9
    assert not every('link', 5.0) and every('stale')
    now[0] = 16.0
    assert every('link', 5.0)


def test_file_writer_keeps_the_newest_text_and_reports_a_failed_write(tmp_path: Path) -> None:
    target = tmp_path / 'estimates.json'
    w = FileWriter(target)
    for i in range(200):
        w.submit(f'{{"k": {i}}}')
    w.close()
    assert json.loads(target.read_text()) == {'k': 199} and w.error is None
    assert sorted(p.name for p in tmp_path.iterdir()) == ['estimates.json']     # renamed, no .tmp left
    w = FileWriter(target)
    w.submit('{"k": 200}')
    end = time.monotonic() + 5
    while json.loads(target.read_text()) != {'k': 200} and time.monotonic() < end:
        time.sleep(0.01)                                   # written without close: by the thread
    assert json.loads(target.read_text()) == {'k': 200}
    w.close()
    bad = FileWriter(tmp_path / 'missing' / 'estimates.json')
    bad.submit('{}')
    bad.close()
    assert isinstance(bad.error, FileNotFoundError)


def _ready_within(gate: ExecutorGate, seconds: float) -> bool:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if gate.ready():
            return True
        time.sleep(0.005)
    return False


def test_executor_gate_wakes_for_timers_requests_and_other_topics_not_for_hot_ones(node: rclpy.node.Node) -> None:
    from rcl_interfaces.srv import GetParameters  # noqa: PLC0415 - this test only

    hot = node.create_subscription(Float64MultiArray, '/gate_hot', lambda _: None, QOS_LATEST, raw=True)
    gate = ExecutorGate(node, [hot])
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    pub = node.create_publisher(Float64MultiArray, '/gate_hot', QOS_LATEST)
    for _ in range(50):                                    # matched and delivered (the same participant)
        pub.publish(_message([0.0], 't', 1))
        time.sleep(0.01)
        if hot.handle.take_message(hot.msg_type, True) is not None:
            break
    pub.publish(_message([0.0], 't', 1))
    assert not _ready_within(gate, 0.3)                    # a hot message and a node at rest: no pass
    other = node.create_subscription(Float64MultiArray, '/gate_other', lambda _: None, 10)
    node.create_publisher(Float64MultiArray, '/gate_other', 10).publish(_message([0.0], 't', 1))
    assert _ready_within(gate, 2.0)                        # a new entity is seen, and its message
    for _ in range(3):                                     # one callback per pass: the hot one may come first
        executor.spin_once(timeout_sec=0.0)
    assert not gate.ready()                                # the passes took it
    node.destroy_subscription(other)
    fired: list[int] = []
    timer = node.create_timer(0.2, lambda: fired.append(1))
    assert not gate.ready() and _ready_within(gate, 1.0)   # a timer once it is due
    executor.spin_once(timeout_sec=0.0)
    assert fired == [1] and not gate.ready()               # and not again before its next period
    node.destroy_timer(timer)
    client = node.create_client(GetParameters, f'{node.get_fully_qualified_name()}/get_parameters')
    assert client.wait_for_service(5.0)
    client.call_async(GetParameters.Request(names=['use_sim_time']))
    assert _ready_within(gate, 2.0)                        # a parameter request
    executor.remove_node(node)


def test_raw_reader_fast_path_equals_the_long_way(node: rclpy.node.Node) -> None:
    fields = state_fields(2)
    sub = node.create_subscription(Float64MultiArray, '/hp', lambda _: None, QOS_LATEST, raw=True)
    fast = RawReader(sub, Validator(node, '/hp', fields))
    slow = RawReader(sub, Validator(node, '/hp', fields))
    pub = node.create_publisher(Float64MultiArray, '/hp_out', 10)
    writer = RawWriter(pub, fields)
    values = [0.25, -1.5, 3.0e-7]
    ours = writer._prefix + writer._pack(*values)     # what RawWriter publishes
    # rclpy's own serialization of the same message: equal to ours but for padding bytes
    theirs = serialize_message(_message(values, ','.join(fields), 3))
    assert len(ours) == len(theirs)
    assert list(fast.decode(ours)) == values
    # another writer: spaces in the label and stride 0 (both accepted by the contract)
    other = serialize_message(_message([0.5, 1.0, 2.0], 't, x1, x2', 0))
    assert not other.startswith(writer._prefix)           # it takes the long way ...
    assert list(slow.decode(other)) == [0.5, 1.0, 2.0]    # ... to the same values
    # and the verdicts match the executor path's Validator on every kind of bad input
    for bad in ([math.nan, 0.0, 0.0], [1e300, 0.0, 0.0], [0.1, 0.0, 0.0]):   # 0.1 < last t: backwards
        v_raw, v_msg = Validator(node, '/a', fields), Validator(node, '/b', fields)
        v_raw.last_t = v_msg.last_t = 0.2
        r = RawReader(sub, v_raw)
        got_raw = r.decode(writer._prefix + writer._pack(*bad))
        got_msg = v_msg(_message(bad, ','.join(fields), 3))
        assert got_raw is None and got_msg is None and v_raw.invalid == v_msg.invalid == 1, bad
    v = Validator(node, '/c', fields)
    assert RawReader(sub, v).decode(b'\x00\x01\x00\x00garbage') is None and v.invalid == 1
    assert RawReader(sub, v).decode(serialize_message(_message([1.0, 2.0], 't,x1', 2))) is None
    assert v.invalid == 2                                   # wrong layout: counted too


def test_raw_writer_and_reader_deliver_and_fail_cleanly_once_destroyed(node: rclpy.node.Node) -> None:
    """They skip rclpy's ``with handle:`` guard: a message still goes through, and a destroyed
    publisher or subscription raises rclpy's error instead of touching freed memory."""
    fields = state_fields(2)
    pub = node.create_publisher(Float64MultiArray, '/hp_raw', 10)
    sub = node.create_subscription(Float64MultiArray, '/hp_raw', lambda _: None, 10, raw=True)
    writer, reader = RawWriter(pub, fields), RawReader(sub, Validator(node, '/hp_raw', fields))
    writer.publish((0.5, -1.0, 2.0))
    got = reader.take()
    assert got is not None and list(reader.decode(got[0])) == [0.5, -1.0, 2.0] and got[1] > 0
    assert reader.take() is None
    node.destroy_publisher(pub)
    node.destroy_subscription(sub)
    with pytest.raises(_rclpy.RCLError, match='publisher pointer is invalid'):
        writer.publish((1.0, 0.0, 0.0))
    with pytest.raises(_rclpy.RCLError, match='subscription pointer is invalid'):
        reader.take()


def _run(bag: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    return subprocess.run([sys.executable, '-m', 'arc_servo.cli', 'run', '--mode', 'lockstep', '--duration', '1.5',
                           '--bag', str(bag), '--quiet', '--no-figures', *extra],
                          capture_output=True, text=True, env=env, timeout=300)


@pytest.mark.parametrize('compose', [False, True], ids=['processes', 'composed'])
def test_lockstep_processes_equal_offline(tmp_path: Path, compose: bool) -> None:
    """Raw messages, own loops or one composed process: still the offline run, to the last bit."""
    bag = tmp_path / 'bag'
    proc = _run(bag, *(['--compose'] if compose else []))
    assert proc.returncode == 0, proc.stderr + proc.stdout
    data = read_bag(bag)
    ref = simulate(load_scenario(data.config), duration=1.5)
    # in the order of t (the recorder logs them in the order they reached it, topic by topic)
    st, cm = data['/servo/state'].sorted_by('t'), data['/servo/command'].sorted_by('t_state')
    dg = data['/servo/controller/diagnostics'].sorted_by('t')
    assert len(st) == len(cm) == len(ref.t) == 1500
    assert np.array_equal(st['t'], ref.t) and np.array_equal(st.data[:, 1:], ref.x)
    assert np.array_equal(cm['u'], ref.u) and np.array_equal(cm['t_state'], ref.t)
    assert np.array_equal(dg['envelope'], ref.envelope)
    assert np.array_equal(dg['eps_eff'], ref.eps_eff)
    logs = {p.stem for p in (bag / 'logs').glob('*.log')}
    assert logs == ({'graph', 'recorder'} if compose else {'plant_sim', 'arc_controller', 'trajectory', 'recorder'})
    metrics = json.loads((bag / 'metrics.json').read_text())
    assert metrics['mode'] == 'lockstep'


def test_compose_refuses_a_drive_and_respawn(tmp_path: Path) -> None:
    cases = ((['--plant', 'driver', '--port', '/dev/null'], '--compose'), (['--respawn', 'plant_sim'], '--respawn'))
    for extra, word in cases:
        proc = subprocess.run([sys.executable, '-m', 'arc_servo.cli', 'run', '--mode', 'realtime', '--compose',
                               '--bag', str(tmp_path / 'b'), '--quiet', *extra], capture_output=True, text=True,
                              timeout=60)
        assert proc.returncode == 2 and word in proc.stderr and 'Traceback' not in proc.stderr, proc.stderr
        assert not (tmp_path / 'b').exists()


def test_recorder_counts_sequence_gaps_per_publisher() -> None:
    """The recorder's loss count (``arc_servo.recorder_lost``) per message: a gap is lost until
    its sample arrives late (a reliable repair), each publisher counts from its sample 1, and
    /diagnostics from the first sample received (it is published before the recording)."""
    rec = SimpleNamespace(_seq={}, lost={TOPIC_STATE: 0, TOPIC_ROS_DIAGNOSTICS: 0})

    def got(topic: str, gid: int, seq: int) -> int:
        Recorder._check_seq(rec, topic, {'publication_sequence_number': seq,     # type: ignore[arg-type]
                                         'publisher_gid': {'data': [gid] * 24}})
        return rec.lost[topic]

    assert [got(TOPIC_STATE, 1, s) for s in (1, 2, 4, 3, 6, 7)] == [0, 0, 1, 0, 1, 1]
    assert got(TOPIC_STATE, 2, 3) == 3            # a second writer: its samples 1 and 2 never came
    assert got(TOPIC_STATE, 2, 1) == 2
    assert [got(TOPIC_ROS_DIAGNOSTICS, 1, s) for s in (10, 11, 13, 12)] == [0, 0, 1, 0]
    Recorder._check_seq(rec, TOPIC_STATE, {})     # a middleware without sequence numbers: nothing
    assert rec.lost[TOPIC_STATE] == 2


def test_wall_ns_reads_the_system_clock_unless_the_node_runs_on_sim_time(ros: None) -> None:
    """The loop nodes' clock read: the system clock without ``Clock.now()`` (``time.time_ns``,
    the same CLOCK_REALTIME as rcl's), but /clock's time for a node with ``use_sim_time``."""
    node = rclpy.create_node('wall_probe')
    sim = rclpy.create_node('sim_probe', parameter_overrides=[Parameter('use_sim_time', value=True)])
    pub = node.create_publisher(Clock, '/clock', 10)
    ex = SingleThreadedExecutor()
    ex.add_node(sim)
    try:
        before = time.time_ns()
        got = wall_ns(node)
        assert before <= got <= time.time_ns()
        assert abs(got - node.get_clock().now().nanoseconds) < 50_000_000
        deadline = time.monotonic() + 10
        while wall_ns(sim) != 1_234_000_000_042 and time.monotonic() < deadline:
            msg = Clock()
            msg.clock.sec, msg.clock.nanosec = 1234, 42
            pub.publish(msg)
            ex.spin_once(timeout_sec=0.05)
        assert wall_ns(sim) == sim.get_clock().now().nanoseconds == 1_234_000_000_042
    finally:
        ex.remove_node(sim)
        sim.destroy_node()
        node.destroy_node()
