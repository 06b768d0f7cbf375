"""The nodes' 1 kHz path (arc_servo_ros.hotpath) and the processes that use it.

- Deadlines: absolute deadlines, overruns counted and skipped (a fake clock: exact counts).
- RawReader: the fast path (our own canonical bytes) and the long way (another writer's
  bytes, rclpy's deserializer and the Validator) give the same values and the same verdicts.
- The separate-process graph (deadline loop, wait-set controller, raw messages) and the
  composed one (--compose) in lockstep equal the offline simulator bit for bit.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path
from typing import Iterator

import numpy as np
import pytest
import rclpy
from rclpy.serialization import serialize_message
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from arc_servo.bag import read_bag
from arc_servo.contract import state_fields
from arc_servo.scenario import load_scenario
from arc_servo.sim.simulate import simulate
from arc_servo_ros import hotpath
from arc_servo_ros.common import QOS_LATEST, Validator
from arc_servo_ros.hotpath import Deadlines, RawReader, RawWriter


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
def node() -> Iterator[rclpy.node.Node]:
    rclpy.init()
    n = rclpy.create_node('hotpath_test')
    try:
        yield n
    finally:
        n.destroy_node()
        rclpy.shutdown()


def _message(values: list[float], label: str, stride: int) -> Float64MultiArray:
    m = Float64MultiArray()
    m.layout.dim = [MultiArrayDimension(label=label, size=len(values), stride=stride)]
    m.data = values
    return m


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
