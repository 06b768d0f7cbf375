"""``--plant ros2_control``: ros2_control_bridge between the servo topics and one joint of JointState.

plant_sim plays the ros2_control robot (``interface:=ros2_control``). The fuzz tests run the
bridge in-process: JointState messages with every defect the bridge must survive, judged by
an oracle of their own (not the bridge's reader), and nothing invalid may reach /servo/state.
"""

from __future__ import annotations

import json
import math
import random
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rclpy
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from arc_servo import contract
from arc_servo.bag import read_bag
from arc_servo.scenario import load_scenario
from arc_servo_ros.common import ParameterError, Validator, make_executor, multiarray, wall_ns
from arc_servo_ros.monitor import expected_endpoints
from arc_servo_ros.params_file import node_parameters
from arc_servo_ros.plant_sim import PlantSim
from arc_servo_ros.ros2_control_bridge import Ros2ControlBridge
from arc_servo_ros.ros2_control_io import QOS_HARDWARE, REJECT_REASONS, Ros2ControlSetup

from .graph_procs import ENV, assert_commands_answer_states, diverged_run, start_run, stop_all, tracks_within

pytestmark = pytest.mark.ros

JOINT = 'elbow'
OTHERS = ('shoulder_pan', 'shoulder_lift', 'wrist_1', 'wrist_2', 'wrist_3', 'gripper', 'j7', 'j8', 'j9', 'j10')
QOS_PROBE = QoSProfile(depth=5000, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
NS = 1_000_000_000


def _overrides(d: dict[str, Any]) -> list[Parameter]:
    return [Parameter(k, value=v) for k, v in d.items()]


def _params(setup: Ros2ControlSetup, **extra: Any) -> dict[str, dict[str, Any]]:
    params = node_parameters(load_scenario('paper'), 'realtime', 100.0, Path('/nonexistent'), 'test',
                             plant='ros2_control', ros2_control=setup)
    for node in params.values():
        node.update(extra)
    return params


def joint_state(stamp_ns: int, names: list[str], pos: list[float], vel: list[float]) -> JointState:
    """A JointState as ros2_control's broadcaster sends it (effort empty)."""
    m = JointState()
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(stamp_ns, NS)
    m.name, m.position, m.velocity = names, pos, vel
    return m


KINDS = ('valid', 'no_velocity', 'missing_joint', 'nonfinite', 'lengths', 'stamp_back', 'before_start', 'off_clock')


class JointStateFuzzer:
    """Seeded JointState messages of one kind each, and what a correct bridge makes of them.

    The oracle follows the JointState rules (names in any order, arrays as long as the names
    or empty) and the bridge's documented ones, with state of its own: the t and position of
    the newest sample it expects forwarded.

    Args:
        seed: Random seed.
        t0_ns: The run's start stamp.
        tolerance: The bridge's ``stamp_tolerance`` (s).
    """

    def __init__(self, seed: int, t0_ns: int, tolerance: float) -> None:
        self.rng = random.Random(seed)
        self.t0_ns = t0_ns
        self.tolerance = tolerance
        self.last_t = -math.inf
        self.last_x1 = math.nan
        self.expected: list[tuple[float, ...]] = []
        self.counts = dict.fromkeys(REJECT_REASONS, 0)
        self.before_start = 0
        self.differentiated = 0
        self.kinds = dict.fromkeys(KINDS, 0)

    def _names(self) -> list[str]:
        r = self.rng
        names = r.sample(OTHERS, r.randrange(0, len(OTHERS) + 1)) + [JOINT]
        r.shuffle(names)
        return names

    def _junk(self) -> float:
        return self.rng.choice([math.nan, math.inf, -math.inf, 1e13, -1e300])

    def make(self, kind: str | None = None) -> JointState:
        """One message; records what the bridge must do with it."""
        r = self.rng
        if kind is None:
            kind = 'valid' if not math.isfinite(self.last_t) else r.choice(KINDS)
        self.kinds[kind] += 1
        names = self._names()
        i = names.index(JOINT)
        # other joints' values may be anything: only the named joint's are used
        pos = [self._junk() if r.random() < 0.1 else r.gauss(0, 1) for _ in names]
        vel = [self._junk() if r.random() < 0.1 else r.gauss(0, 1) for _ in names]
        pos[i], vel[i] = r.uniform(-2, 2), r.uniform(-5, 5)
        t = max(self.last_t, 0.0) + r.uniform(1e-4, 3e-3)
        if kind == 'no_velocity':
            vel = []
        elif kind == 'missing_joint':
            del names[i], pos[i], vel[i]
        elif kind == 'nonfinite':
            if r.random() < 0.5:
                pos[i] = self._junk()
            else:
                vel[i] = self._junk()
        elif kind == 'lengths':                       # one array too long or too short (not emptied)
            arr = pos if r.random() < 0.5 else vel
            if r.random() < 0.5 or (arr is vel and len(vel) == 1):
                arr.extend(r.gauss(0, 1) for _ in range(r.randrange(1, 4)))
            else:
                del arr[-1]
        elif kind == 'stamp_back':
            t = self.last_t - r.choice([0.0, r.uniform(0.0, min(self.last_t, 0.5))])
        elif kind == 'before_start':
            t = -r.uniform(1e-3, 0.4)
        elif kind == 'off_clock':
            t = r.choice([-1.0, 1.0]) * (2 * self.tolerance + r.uniform(0, 100))
        stamp_ns = self.t0_ns + int(round(t * NS))
        t_seen = (stamp_ns - self.t0_ns) * 1e-9
        msg = joint_state(stamp_ns, names, pos, vel)
        self._judge(kind, t_seen, pos, vel, i)
        return msg

    def _judge(self, kind: str, t: float, pos: list[float], vel: list[float], i: int) -> None:
        if kind in REJECT_REASONS:
            self.counts[kind] += 1
            return
        if kind == 'before_start':
            self.before_start += 1
            return
        x1 = pos[i]
        if kind == 'valid':
            self.expected.append((t, x1, vel[i]))
        elif math.isnan(self.last_x1):
            pass                                     # no velocity and nothing before: starts the quotient
        else:
            self.expected.append((t, x1, (x1 - self.last_x1) / (t - self.last_t)))
            self.differentiated += 1
        self.last_t, self.last_x1 = t, x1


def _bridge(setup: Ros2ControlSetup, **extra: Any) -> Ros2ControlBridge:
    return Ros2ControlBridge(parameter_overrides=_overrides(_params(setup, **extra)['ros2_control_bridge']))


def _spin_until(ex: Any, done: Any, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not done():
        assert time.monotonic() < deadline, 'timed out'
        ex.spin_once(timeout_sec=0.01)


def test_fuzzed_joint_states_and_commands(ros: None) -> None:
    """3000 JointStates of every kind into the bridge's handler: exactly the valid ones reach
    /servo/state (checked against the oracle and, on the topic, against the contract), every
    defect is counted under its reason; commands go into their slot, limited, and the watchdog
    sends the safe command."""
    setup = Ros2ControlSetup(joint=JOINT, command_topic='/arm_controller/commands', joints_in_command=3,
                             joint_index=1)
    tol = 3600.0          # the fuzzer's t runs ahead of the wall clock; off-clock stamps lie 2 h away
    bridge = _bridge(setup, start_immediately=True, stamp_tolerance=tol)
    probe = rclpy.create_node('probe')
    on_topic: list[list[float]] = []
    commands: list[list[float]] = []
    check = Validator(probe, contract.TOPIC_STATE, contract.state_fields(2))
    probe.create_subscription(Float64MultiArray, contract.TOPIC_STATE,
                              lambda m: on_topic.append(list(m.data)) if check(m) is not None else None, QOS_PROBE)
    probe.create_subscription(Float64MultiArray, setup.command_topic, lambda m: commands.append(list(m.data)),
                              QOS_PROBE)
    ex = make_executor()
    for node in (bridge, probe):
        ex.add_node(node)
    _spin_until(ex, lambda: bridge.watchdog_timer is not None and
                bridge.count_subscribers(contract.TOPIC_STATE) >= 1 and
                probe.count_publishers(setup.command_topic) >= 1)
    bridge.destroy_timer(bridge.watchdog_timer)          # the test calls the watchdog itself
    end = time.monotonic() + 0.1
    while time.monotonic() < end:                        # the safe commands it sent so far
        ex.spin_once(timeout_sec=0.01)
    commands.clear()
    published: list[tuple[float, ...]] = []
    publish = bridge.out_state.publish
    bridge.out_state.publish = lambda x: (publish(x), published.append(tuple(x)))   # type: ignore[method-assign]

    fuzz = JointStateFuzzer(seed=7, t0_ns=bridge.gate.t0_ns, tolerance=tol)
    for _ in range(3000):
        bridge.on_joint_state(fuzz.make())
    print(f'kinds {fuzz.kinds}; bridge counts {bridge.joint_states.counts}')
    assert all(fuzz.kinds.values())
    assert published == fuzz.expected
    assert bridge.joint_states.counts == fuzz.counts and all(fuzz.counts.values())
    assert bridge.joint_states.before_start == fuzz.before_start > 0
    assert bridge.joint_states.differentiated == fuzz.differentiated > 0
    assert bridge.k == len(published)
    _spin_until(ex, lambda: len(on_topic) >= len(published))
    assert check.invalid == 0 and [tuple(x) for x in on_topic] == published

    # commands: the slot of the joint, limited; none for an unknown state or an invalid message
    last = bridge.last_state_t
    cmd = multiarray(contract.command_fields())

    def send(t: float, u: float, t_state: float) -> None:
        cmd.data = [t, u, t_state]
        bridge.on_command_raw(serialize_message(cmd))

    send(last + 1e-3, 5.0, last)
    send(last + 2e-3, 5000.0, last)                    # beyond u_limit: clamped
    send(last + 3e-3, 1.0, last + 0.5e-3)              # no such state: not forwarded
    send(last + 4e-3, math.nan, last)                  # invalid: dropped
    assert bridge.guard.limited == 1 and bridge.unknown_state == 1 and bridge.cmd_valid.invalid == 1
    bridge.on_watchdog()
    assert not bridge.safe
    trips = bridge.guard.trips
    time.sleep(bridge.guard.config.watchdog + 0.01)
    bridge.on_watchdog()                               # no valid command for 20 ms: the safe command
    assert bridge.safe and bridge.guard.trips == trips + 1
    _spin_until(ex, lambda: len(commands) >= 3)
    assert commands == [[0.0, 5.0, 0.0], [0.0, 1000.0, 0.0], [0.0, bridge.guard.config.safe_u, 0.0]]
    for node in (bridge, probe):
        ex.remove_node(node)
        node.destroy_node()
    ex.shutdown()


def test_fuzzed_joint_states_over_dds(ros: None) -> None:
    """A fuzzer node publishes ~2000 JointStates of every kind to the bridge on one executor:
    whatever the transport drops, what reaches /servo/state meets the contract, and t only
    increases."""
    setup = Ros2ControlSetup(joint=JOINT)
    tol = 30.0            # before-start stamps stay within it however long discovery takes
    bridge = _bridge(setup, start_immediately=True, stamp_tolerance=tol)
    fuzzer = rclpy.create_node('joint_state_fuzzer')
    pub = fuzzer.create_publisher(JointState, setup.state_topic, QOS_HARDWARE)
    on_topic: list[list[float]] = []
    check = Validator(fuzzer, contract.TOPIC_STATE, contract.state_fields(2))
    fuzzer.create_subscription(Float64MultiArray, contract.TOPIC_STATE,
                               lambda m: on_topic.append(list(m.data)) if check(m) is not None else None, QOS_PROBE)
    ex = make_executor()
    for node in (bridge, fuzzer):
        ex.add_node(node)
    _spin_until(ex, lambda: pub.get_subscription_count() >= 1 and bridge.count_subscribers(contract.TOPIC_STATE) >= 1
                and bridge.watchdog_timer is not None)
    # valid stamps follow the wall clock
    fuzz = JointStateFuzzer(seed=11, t0_ns=bridge.gate.t0_ns, tolerance=tol)
    begin = time.monotonic()
    for _ in range(2000):
        fuzz.last_t = max(fuzz.last_t, (wall_ns(bridge) - bridge.gate.t0_ns) * 1e-9 - 2e-3)
        pub.publish(fuzz.make())
        ex.spin_once(timeout_sec=0.0)
    _spin_until(ex, lambda: time.monotonic() > begin + 3.0 or len(on_topic) >= bridge.k)
    ex.spin_once(timeout_sec=0.1)
    got = bridge.joint_states
    print(f'kinds {fuzz.kinds}; bridge counts {got.counts}, {got.before_start} before start, {bridge.k} forwarded')
    assert check.invalid == 0 and len(on_topic) > 0
    t = np.array([x[0] for x in on_topic])
    assert np.all(np.diff(t) > 0) and np.all(np.isfinite(on_topic))
    assert all(got.counts.values()) and got.before_start > 0
    for node in (bridge, fuzzer):
        ex.remove_node(node)
        node.destroy_node()
    ex.shutdown()


def test_plant_sim_as_ros2_control_hardware(ros: None) -> None:
    """plant_sim with interface:=ros2_control: JointState of the joint stamped with the sample's wall
    time, the joint's slot of the command array applied; no servo topics of its own."""
    setup = Ros2ControlSetup(joint=JOINT, joints_in_command=2, joint_index=1, simulated=True)
    params = _params(setup, start_immediately=True)['plant_sim']
    plant = PlantSim(parameter_overrides=_overrides(params))
    probe = rclpy.create_node('hardware_probe')
    states: list[JointState] = []
    probe.create_subscription(JointState, setup.state_topic, states.append, QOS_PROBE)
    cmd_pub = probe.create_publisher(Float64MultiArray, setup.command_topic, QOS_HARDWARE)
    ex = make_executor()
    for node in (plant, probe):
        ex.add_node(node)
    _spin_until(ex, lambda: len(states) >= 50 and cmd_pub.get_subscription_count() >= 1)
    for topic in (contract.TOPIC_STATE, contract.TOPIC_PLANT_TIMING):
        assert probe.count_publishers(topic) == 0, topic
    assert probe.count_subscribers(contract.TOPIC_COMMAND) == 0
    m = states[-1]
    assert list(m.name) == [JOINT] and len(m.position) == len(m.velocity) == 1
    stamp = m.header.stamp.sec * NS + m.header.stamp.nanosec
    assert 0 <= wall_ns(probe) - stamp < 0.5 * NS
    assert abs((stamp - plant.gate.t0_ns) * 1e-9 - plant.last_state_t) < 0.1
    cmd_pub.publish(Float64MultiArray(data=[99.0, 7.0]))
    _spin_until(ex, lambda: plant.guard.u == 7.0)              # its slot, latched by the drive cycle
    cmd_pub.publish(Float64MultiArray(data=[7.0]))             # wrong length: dropped
    _spin_until(ex, lambda: plant.cmd_valid.invalid == 1)
    assert plant.guard.u == 7.0
    for node in (plant, probe):
        ex.remove_node(node)
        node.destroy_node()
    ex.shutdown()


@pytest.mark.parametrize(('node', 'extra', 'message'), [
    ('ros2_control_bridge', {'joint': ''}, "parameter 'joint'"),
    ('ros2_control_bridge', {'joint_index': 1}, "parameter 'joint_index'"),
    ('ros2_control_bridge', {'mode': 'lockstep'}, "parameter 'mode'"),
    ('plant_sim', {'mode': 'lockstep'}, "parameter 'interface'"),
])
def test_bad_parameters_are_refused(ros: None, node: str, extra: dict[str, Any], message: str) -> None:
    params = _params(Ros2ControlSetup(joint=JOINT, simulated=True))[node]
    params.update(extra)
    with pytest.raises(ParameterError, match=message):
        (Ros2ControlBridge if node == 'ros2_control_bridge' else PlantSim)(parameter_overrides=_overrides(params))


def test_expected_endpoints_cover_the_hardware_topics() -> None:
    setup = Ros2ControlSetup(joint=JOINT, state_topic='/robot/joint_states', command_topic='/robot/effort/commands')
    real = expected_endpoints('realtime', 'ros2_control', setup)
    sim = expected_endpoints('realtime', 'ros2_control', Ros2ControlSetup(**{**vars(setup), 'simulated': True}))
    # a real robot may come up after t = 0: only the bridge's own ends are waited for; /servo/start:
    # the loop nodes and the recorder listen (each once its own endpoints are matched)
    assert real['/robot/joint_states'] == (0, 1) and real['/robot/effort/commands'] == (1, 0)
    assert real[contract.TOPIC_TRUTH] == (0, 1) and real['/servo/start'] == (1, 4)
    assert sim['/robot/joint_states'] == (1, 1) and sim['/robot/effort/commands'] == (1, 1)
    assert sim[contract.TOPIC_TRUTH] == (1, 1) and sim['/servo/start'] == (1, 5)
    assert sim[contract.TOPIC_STATE] == sim[contract.TOPIC_COMMAND] == (1, 2)


@pytest.mark.parametrize(('args', 'message'), [
    ([], '--joint: the joint to drive is required'),
    (['--joint', JOINT], 'name it with --domain-id N'),
    (['--joint', JOINT, '--sim', '--mode', 'lockstep'], 'realtime mode only'),
    (['--joint', JOINT, '--sim', '--joints-in-command', '2', '--joint-index', '2'], '--joint-index: must be in 0..1'),
    (['--joint', JOINT, '--sim', '--state-topic', 'two words'], "--state-topic: 'two words' is not a topic name"),
])
def test_cli_usage_errors(tmp_path: Path, args: list[str], message: str) -> None:
    """Exit 2 before anything starts, one line, no traceback."""
    proc = subprocess.run([sys.executable, '-m', 'arc_servo.cli', 'run', '--plant', 'ros2_control', '--quiet',
                           '--bag', str(tmp_path / 'bag'), *args], capture_output=True, text=True, env=ENV,
                          timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert message in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert 'Traceback' not in proc.stderr and not (tmp_path / 'bag').exists()


def test_cli_options_need_the_plant(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, '-m', 'arc_servo.cli', 'run', '--joint', JOINT, '--quiet', '--bag',
                           str(tmp_path / 'bag')], capture_output=True, text=True, env=ENV, timeout=60)
    assert proc.returncode == 2 and 'apply to --plant ros2_control only' in proc.stderr, proc.stderr
    params = subprocess.run([sys.executable, '-m', 'arc_servo.cli', 'params', '--plant', 'ros2_control', '--out',
                             str(tmp_path / 'p.yaml')], capture_output=True, text=True, env=ENV, timeout=60)
    assert params.returncode == 2 and '--joint' in params.stderr and 'Traceback' not in params.stderr


def _checked_ros2_control_run(bag: Path) -> tuple[Path, dict[str, Any]]:
    """A 5 s run through the bridge whose record is checked (every attempt); returns the bag and its metrics."""
    run = start_run(bag, 5.0, '--plant', 'ros2_control', '--sim', '--joint', JOINT, '--joints-in-command', '3',
                    '--joint-index', '1', '--command-topic', '/arm_controller/commands')
    try:
        out, err = run.communicate(timeout=120)
    finally:
        stop_all([run])
    if (m := diverged_run(run, bag)) is not None:
        return bag, m
    assert run.returncode == 0, err + out
    data = read_bag(bag)
    for topic in (contract.TOPIC_STATE, contract.TOPIC_DESIRED, contract.TOPIC_PLANT_TIMING, contract.TOPIC_TRUTH):
        assert len(data[topic]) > 0.5 * 5000, topic
    # one timing row per forwarded state: the bridge's (plant_sim as hardware publishes none)
    assert abs(len(data[contract.TOPIC_PLANT_TIMING]) - len(data[contract.TOPIC_STATE])) <= 1
    assert_commands_answer_states(data)
    graph = json.loads(data.custom_data['arc_servo.graph'])
    assert graph['plant'] == 'ros2_control' and graph['ros2_control']['joint_index'] == 1
    assert data.custom_data['arc_servo.recorder_lost'] == '0'
    m = json.loads((bag / 'metrics.json').read_text())
    assert m['loop']['invalid_commands'] == 0 and m['loop']['latency']['median'] > 0
    logs = bag / 'logs'
    bridge_log = (logs / 'ros2_control_bridge.log').read_text()
    assert 'done after' in bridge_log and '0 missing_joint' in bridge_log, bridge_log[-2000:]
    assert 'dropped invalid command' not in (logs / 'plant_sim.log').read_text()
    return bag, m


@pytest.mark.slow
def test_realtime_run_against_simulated_ros2_control(tmp_path: Path) -> None:
    """``arc-servo run --plant ros2_control --sim``: the bridge (its own loop) against plant_sim as the
    robot, the joint in slot 1 of a 3-joint command, tracks as a run with plant_sim does.

    plant_sim through the bridge, one more hop and process than plant_sim alone (3.8e-4 after
    2 s, test_driver): measured 3.1e-4 to 5.8e-4, once 2.8e-3 (a VM stall) in 4 runs; the bound
    is the driver path's (test_driver), an order of magnitude inside the graph tests' 5e-2. As
    there, a run that misses it while its metrics say it was degraded is run once more (CI,
    2026-12-16: the controller matched the bridge's states only 2.1 s after t = 0, on time
    0.48, max |e| 0.95, marked degraded); a run that kept its timing and misses it fails.
    """
    tracks_within(lambda n: _checked_ros2_control_run(tmp_path / f'bag{n}'), 2.0, 5e-3)
