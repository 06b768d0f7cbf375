"""Launch-free integration tests: every node of the graph in one process, on one executor."""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rclpy
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
from rclpy.serialization import serialize_message
from std_msgs.msg import Float64MultiArray, Int64, MultiArrayDimension

from arc_servo import contract
from arc_servo.bag import encode_multiarray, read_bag, read_with_mcap
from arc_servo.scenario import load_scenario
from arc_servo.sim.simulate import simulate
from arc_servo_ros.arc_controller import ArcControllerNode
from arc_servo_ros.common import (
    QOS_PUBLISH,
    QOS_REFERENCE,
    TOPIC_START,
    ParameterError,
    make_executor,
    start_publisher,
    wall_ns,
)
from arc_servo_ros.params_file import node_parameters
from arc_servo_ros.plant_sim import PlantSim
from arc_servo_ros.recorder import Recorder
from arc_servo_ros.trajectory import TrajectoryNode, first_burst

pytestmark = pytest.mark.ros


def _overrides(d: dict[str, Any]) -> list[Parameter]:
    return [Parameter(k, value=v) for k, v in d.items()]


NOISY = {'noise_std': [1e-4, 1e-2], 'quantization': [0.0015339807878856412, 0.0], 'seed': 3}


def _graph(mode: str, duration: float, bag: Path, sensor: dict[str, Any] | None = None) -> tuple[list[Any], Any]:
    sc = load_scenario('paper') if sensor is None else load_scenario('paper').with_overrides(sensor=sensor)
    params = node_parameters(sc, mode, duration, bag, 'test')
    nodes = [PlantSim(parameter_overrides=_overrides(params['plant_sim'])),
             ArcControllerNode(parameter_overrides=_overrides(params['arc_controller'])),
             TrajectoryNode(parameter_overrides=_overrides(params['trajectory'])),
             Recorder(parameter_overrides=_overrides(params['recorder']))]
    ex = make_executor()
    for n in nodes:
        ex.add_node(n)
    return nodes, ex


def _run(nodes: list[Any], ex: Any, duration: float, delay: float) -> float:
    plant, recorder = nodes[0], nodes[3]
    start = start_publisher(plant)
    settle = time.monotonic() + 0.3
    while time.monotonic() < settle:
        ex.spin_once(timeout_sec=0.01)
    start.publish(Int64(data=wall_ns(plant) + int(delay * 1e9)))
    t0 = time.monotonic()
    while not plant.finished_run:
        assert time.monotonic() - t0 < 30 * duration + 10, 'graph did not finish'
        ex.spin_once(timeout_sec=0.01)
    wall = time.monotonic() - t0
    recorder.drain(ex)
    recorder.close()
    for n in nodes:
        n.destroy_node()
    return wall


@pytest.mark.parametrize('sensor', [None, NOISY], ids=['exact', 'noisy_sensor'])
def test_lockstep_equals_offline(ros: None, tmp_path: Path, sensor: dict[str, Any] | None) -> None:
    """Lockstep graph = offline simulator, sample by sample, bit for bit (noise included)."""
    dur = 1.5
    nodes, ex = _graph('lockstep', dur, tmp_path / 'bag', sensor)
    _run(nodes, ex, dur, 0.0)
    bag = read_bag(tmp_path / 'bag')
    ref = simulate(load_scenario(bag.config), duration=dur)
    st, cm, dg = bag['/servo/state'], bag['/servo/command'], bag['/servo/controller/diagnostics']
    tr, de = bag['/servo/plant/truth'], bag['/servo/desired']
    assert len(st) == len(cm) == len(dg) == len(tr) == len(ref.t) == 1500
    assert len(de) == 1501                       # the reference grid includes t = duration
    # The same library calls in the same order: equal to the last bit, not just to 1e-9.
    assert np.array_equal(st['t'], ref.t)
    assert np.array_equal(st.data[:, 1:], ref.x)
    assert np.array_equal(cm['u'], ref.u) and np.array_equal(cm['t_state'], ref.t)
    for name in ('s', 'u_a', 'u_s1', 'u_s2', 'envelope', 'eps_eff'):
        assert np.array_equal(dg[name], getattr(ref, name)), name
    theta = np.column_stack([dg[f'theta{i}'] for i in range(1, 5)])
    assert np.array_equal(theta, ref.theta)
    for name in ('w', 'd_b', 'Delta'):
        assert np.array_equal(tr[name], getattr(ref, name)), name
    assert np.array_equal(tr['u_applied'], ref.u)
    assert np.array_equal(de.data[:-1, 1:], ref.xd)


def test_realtime_closed_loop_tracks(ros: None, tmp_path: Path) -> None:
    """Realtime graph (wall-clock timers, one process) tracks the paper trajectory."""
    dur = 3.0
    nodes, ex = _graph('realtime', dur, tmp_path / 'bag')
    _run(nodes, ex, dur, 0.2)
    bag = read_bag(tmp_path / 'bag')
    st, de = bag['/servo/state'], bag['/servo/desired']
    t = st['t']
    assert t[0] >= 0.0 and t[-1] <= dur
    assert len(st) > 0.5 * dur / 1e-3           # one process: about 80 % of the cycles run
    e = np.abs(st['x1'] - np.interp(t, de['t'], de['yd']))[t >= 1.0]
    # Offline the error after 1 s stays below 1e-3 (4e-4 after 2 s). Here the whole graph
    # shares one process, and the VM stalls it for up to ~85 ms, during which the plant
    # runs on with the held command: single samples reach ~1e-2. Typical tracking must
    # still be at the offline level, and nothing may run away.
    assert np.median(e) < 1e-3
    assert np.sqrt(np.mean(e ** 2)) < 3e-3
    assert np.max(e) < 5e-2
    assert set(contract.contract(2, 2)) <= set(bag.topics)
    assert read_with_mcap(tmp_path / 'bag')[contract.TOPIC_STATE] == len(st)


def test_trajectory_bursts_start_three_quarters_into_a_plant_period(ros: None, tmp_path: Path) -> None:
    """The bursts lie on j·publish_period + burst_phase·period of run time (the plant steps at
    k·period): 12.3 ms into the run the next one is at 20.75 ms."""
    assert first_burst(0.0123, 0.01, 7.5e-4) == 2 * 0.01 + 7.5e-4
    assert first_burst(7.5e-4, 0.01, 7.5e-4) == 7.5e-4                 # on the grid: now
    assert first_burst(0.0, 0.01, 0.0) == 0.0
    params = node_parameters(load_scenario('paper'), 'realtime', 1.0, tmp_path / 'bag', 'test')
    node = TrajectoryNode(parameter_overrides=_overrides(params['trajectory']))
    try:
        node.gate.t0_ns = wall_ns(node) - 12_300_000                     # t = 12.3 ms
        clock = node.burst_clock()
        ahead = clock.next - time.monotonic()
        assert 0.00845 - 5e-4 < ahead <= 0.00845 and clock.period == 0.01     # (phase 0: 0.0077)
    finally:
        node.destroy_node()


@pytest.mark.parametrize(('node', 'name', 'value', 'needle'), [
    (PlantSim, 'plant.b', -1.0, 'plant.b'),
    (PlantSim, 'plant.backlash.B_l', 0.3, 'plant.backlash.B_l'),
    (PlantSim, 'plant.x0', [0.1], 'plant.x0'),
    (PlantSim, 'plant.regressors', ['x1', '__import__("os")'], 'plant.regressors'),
    (PlantSim, 'mode', 'fast', 'mode'),
    (PlantSim, 'period', 0.0, 'period'),
    (ArcControllerNode, 'controller.epsilon', 0.0, 'controller.epsilon'),
    (ArcControllerNode, 'controller.theta0', [1.0, 1.0, -20.0, 0.0], 'controller.theta0'),
    (ArcControllerNode, 'bounds.a_min', [2.0, -3.0], 'bounds.a_min'),
    (ArcControllerNode, 'controller.robust', 'huge', 'controller.robust'),
    (ArcControllerNode, 'controller.k_s1', 1e5, 'controller.k_s1'),
    (TrajectoryNode, 'trajectory.type', 'ramp', 'trajectory.type'),
    (TrajectoryNode, 'trajectory.amplitudes', [0.5, 0.5], 'trajectory'),
    (Recorder, 'bag', '', 'bag'),
    (TrajectoryNode, 'wait_matched', '/servo/desired:1', 'wait_matched'),
    (PlantSim, 'wait_matched', 'servo/state:1:2', 'wait_matched'),
])
def test_invalid_parameter_stops_node(ros: None, node: Any, name: str, value: Any, needle: str) -> None:
    """An invalid value stops the node at start-up with a message naming the parameter."""
    with pytest.raises(ParameterError, match=needle.replace('.', r'\.')):
        node(parameter_overrides=[Parameter(name, value=value)])


@pytest.mark.parametrize(('node', 'name', 'needle'), [
    (ArcControllerNode, 'trigerr', "did you mean 'trigger'"),
    (PlantSim, 'run.duration', "'run.duration': not a parameter of plant_sim"),
])
def test_unknown_parameter_stops_node(ros: None, node: Any, name: str, needle: str) -> None:
    """A misspelt parameter is refused at start-up, not silently dropped."""
    with pytest.raises(ParameterError, match=needle):
        node(parameter_overrides=[Parameter(name, value=1.0)])


def test_controller_drops_malformed_input(ros: None) -> None:
    """Wrong length, NaN, inf, time going back: dropped and counted, never reach the law."""
    ctrl = ArcControllerNode(parameter_overrides=_overrides({'start_immediately': True}))
    pub_node = rclpy.create_node('fuzzer')
    pub_s = pub_node.create_publisher(Float64MultiArray, contract.TOPIC_STATE, 10)
    # as trajectory offers it
    pub_d = pub_node.create_publisher(Float64MultiArray, contract.TOPIC_DESIRED, QOS_REFERENCE)
    ex = make_executor()
    ex.add_node(ctrl)
    ex.add_node(pub_node)

    def msg(label: str, data: list[float]) -> Float64MultiArray:
        m = Float64MultiArray()
        m.layout.dim = [MultiArrayDimension(label=label, size=len(data), stride=len(data))]
        m.data = data
        return m

    deadline = time.monotonic() + 5
    while min(pub_s.get_subscription_count(), pub_d.get_subscription_count()) < 1 \
            and time.monotonic() < deadline:
        ex.spin_once(timeout_sec=0.01)
    pub_d.publish(msg('t,yd,yd_d1,yd_d2', [0.0, 0.0, 4.4, 0.0]))
    pub_d.publish(msg('t,yd,yd_d1,yd_d2', [0.001, 0.0044, 4.4, 0.0]))
    while len(ctrl.refs.t) < 2 and time.monotonic() < deadline:
        ex.spin_once(timeout_sec=0.01)
    bad = [msg('t,x1,x2', [0.0, 0.1]), msg('t,x1,x2', [0.0, math.nan, 1.0]),
           msg('t,x1,x2', [0.0, math.inf, 1.0]), msg('t,x2,x1', [0.0, 0.1, 1.0]),
           msg('t,x1,x2', [0.0, 1e300, 1.0])]

    def handled() -> int:
        return ctrl.v_state.invalid + ctrl.computed

    # one at a time: the realtime state reader keeps only the newest sample (QOS_LATEST)
    for m in [*bad, msg('t,x1,x2', [0.001, 0.1, 1.0]), msg('t,x1,x2', [0.0005, 0.1, 1.0])]:   # last: time back
        before = handled()
        pub_s.publish(m)
        deadline = time.monotonic() + 5
        while handled() == before and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.01)
    assert ctrl.v_state.invalid == 6
    assert ctrl.computed == 1
    assert all(math.isfinite(v) for v in ctrl.ctrl.theta)
    ctrl.destroy_node()
    pub_node.destroy_node()


def test_realtime_controller_skips_to_the_newest_state(ros: None) -> None:
    """A controller that falls behind computes on the newest state, not on a queue of old
    ones (each would add a period of loop delay; with depth 10 a starved controller stayed
    10 ms behind and the loop oscillated). Lockstep still gets every state."""
    traj = load_scenario('paper').trajectory
    for mode, expected in (('realtime', 1), ('lockstep', 8)):
        ctrl = ArcControllerNode(parameter_overrides=_overrides({'start_immediately': True, 'mode': mode}))
        pub_node = rclpy.create_node('plant_side')
        pub_s = pub_node.create_publisher(Float64MultiArray, contract.TOPIC_STATE, QOS_PUBLISH)
        ex = make_executor()
        ex.add_node(ctrl)
        ex.add_node(pub_node)
        try:
            deadline = time.monotonic() + 5
            while pub_s.get_subscription_count() < 1 and time.monotonic() < deadline:
                ex.spin_once(timeout_sec=0.01)
            t0 = ctrl.gate.now()
            for k in range(-5, 400):
                ctrl.refs.add(t0 + k * 1e-3, traj.derivatives(t0 + k * 1e-3, 2))
            for k in range(8):                     # a burst while the controller does not run
                m = Float64MultiArray()
                m.layout.dim = [MultiArrayDimension(label='t,x1,x2', size=3, stride=3)]
                m.data = [t0 + k * 1e-4, 0.0, 4.4]
                pub_s.publish(m)
            time.sleep(0.2)                        # all delivered to the reader's history
            deadline = time.monotonic() + 0.5
            while time.monotonic() < deadline:
                ex.spin_once(timeout_sec=0.01)
            assert ctrl.computed == expected, mode
            assert ctrl.out_cmd.last[2] == t0 + 7e-4          # the newest state's stamp
        finally:
            ctrl.destroy_node()
            pub_node.destroy_node()


@pytest.mark.parametrize('mode', ['realtime', 'lockstep'])
def test_loop_reader_qos_follows_the_mode(ros: None, mode: str) -> None:
    """Realtime: the loop's readers are best effort, the reference reader volatile;
    lockstep: reliable, the reference transient-local (docs/node_graph.md, QoS)."""


    nodes = [ArcControllerNode(parameter_overrides=_overrides({'mode': mode})),
             PlantSim(parameter_overrides=_overrides({'mode': mode}))]
    try:
        def qos(node: Any, topic: str) -> Any:
            infos = [i for i in node.get_subscriptions_info_by_topic(topic) if i.node_name == node.get_name()]
            assert len(infos) == 1, (node.get_name(), topic)
            return infos[0].qos_profile

        rt = mode == 'realtime'
        want = ReliabilityPolicy.BEST_EFFORT if rt else ReliabilityPolicy.RELIABLE
        for node, topic in ((nodes[0], contract.TOPIC_STATE), (nodes[1], contract.TOPIC_COMMAND)):
            q = qos(node, topic)
            assert q.reliability == want, topic      # (discovery does not carry the depth: the
        q = qos(nodes[0], contract.TOPIC_DESIRED)              # burst test below covers keep-last 1)
        assert q.reliability == want
        assert q.durability == (DurabilityPolicy.VOLATILE if rt else DurabilityPolicy.TRANSIENT_LOCAL)
    finally:
        for n in nodes:
            n.destroy_node()


def test_start_gate_listens_only_once_the_nodes_own_endpoints_are_matched(ros: None) -> None:
    """With ``wait_matched`` (as `arc-servo run` sets it) a node subscribes to /servo/start
    only when each of its endpoints on those topics has the graph's peers, so the monitor's
    start waits for the node's own discovery, not only for its own view of the graph."""
    ctrl = ArcControllerNode(parameter_overrides=_overrides({
        'mode': 'realtime', 'wait_matched': '/servo/state:1:2 /servo/command:1:2 /servo/desired:1:2 /servo/start:1:4'}))
    peer = rclpy.create_node('peer')
    ex = make_executor()
    ex.add_node(ctrl)
    ex.add_node(peer)

    def spin(seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            ex.spin_once(timeout_sec=0.01)

    try:
        spin(0.3)
        assert not ctrl.gate.listening and ctrl.count_subscribers(TOPIC_START) == 0
        peer.create_publisher(Float64MultiArray, contract.TOPIC_STATE, QOS_PUBLISH)
        peer.create_publisher(Float64MultiArray, contract.TOPIC_DESIRED, QOS_REFERENCE)
        peer.create_subscription(Float64MultiArray, contract.TOPIC_COMMAND, lambda _: None, QOS_PUBLISH)
        spin(0.3)
        # the command writer has one of its two readers (the plant's; the recorder's is missing)
        assert not ctrl.gate.listening
        peer.create_subscription(Float64MultiArray, contract.TOPIC_COMMAND, lambda _: None, QOS_PUBLISH)
        spin(0.3)
        # every endpoint matched, but the stamp's writer is not known yet: its latched stamp
        # could come after t = 0
        assert not ctrl.gate.listening
        start = start_publisher(peer)
        spin(0.3)
        assert ctrl.gate.listening and ctrl.count_subscribers(TOPIC_START) == 1
        start.publish(Int64(data=wall_ns(peer)))
        spin(0.3)
        assert ctrl.gate.started
    finally:
        ex.shutdown()
        peer.destroy_node()
        ctrl.destroy_node()


def test_controller_sends_nothing_before_it_knows_t0(ros: None) -> None:
    """A late joiner (respawn) that sees states before the latched start stamp computes
    nothing: its clock would stamp the command with wall time (seen as t = 1.8e9 in a bag)."""
    ctrl = ArcControllerNode(parameter_overrides=_overrides({'mode': 'realtime'}))
    try:
        ctrl.refs.add(0.0, (0.0, 4.4, 0.0))
        ctrl.compute((0.0, 0.1, 1.0))
        assert ctrl.computed == 0 and ctrl.before_start == 1
        ctrl.gate._on_msg(Int64(data=ctrl.get_clock().now().nanoseconds))    # the start stamp arrives
        ctrl.compute((0.0, 0.1, 1.0))
        assert ctrl.computed == 1 and abs(ctrl.out_cmd.last[0]) < 1.0
    finally:
        ctrl.destroy_node()
    # Lockstep: the state's own t is the time base, and step 0 may come before the stamp;
    # dropping it stalled a lockstep run for good (found by bench_graph).
    ctrl = ArcControllerNode(parameter_overrides=_overrides({'mode': 'lockstep'}))
    try:
        ctrl.refs.add(0.0, (0.0, 4.4, 0.0))
        ctrl.compute((0.0, 0.1, 1.0))
        assert ctrl.computed == 1 and ctrl.before_start == 0 and ctrl.out_cmd.last[0] == 0.0
    finally:
        ctrl.destroy_node()


def test_recorder_progress_ignores_a_foreign_layout(ros: None, tmp_path: Path) -> None:
    """The recorder's progress (the flow control of lockstep, the end-of-run hand-over) is
    the smallest newest t over the loop topics; a message of the right length with the
    wrong labels is recorded but moves nothing, even as a topic's first message."""

    params = node_parameters(load_scenario('paper'), 'lockstep', 1.0, tmp_path / 'bag', 'test')['recorder']
    rec = Recorder(parameter_overrides=_overrides(params))
    fields = {contract.TOPIC_STATE: contract.state_fields(2), contract.TOPIC_COMMAND: contract.command_fields(),
              contract.TOPIC_DIAGNOSTICS: contract.diagnostics_fields(2), contract.TOPIC_TRUTH: contract.truth_fields()}
    assert set(rec.newest) == set(fields)

    def feed(topic: str, t: float, labels: tuple[str, ...] | None = None) -> None:
        f = labels or fields[topic]
        rec._advance(topic, encode_multiarray(f, [t] + [0.0] * (len(f) - 1)))

    try:
        feed(contract.TOPIC_STATE, 0.05, ('t', 'x2', 'x1'))       # a foreign first message does not set the layout
        for topic in fields:
            feed(topic, 0.1)
        assert rec.state_t == 0.1
        for topic in fields:
            if topic != contract.TOPIC_STATE:
                feed(topic, 0.5)
        feed(contract.TOPIC_STATE, 0.5, ('t', 'x2', 'x1'))        # right length, labels swapped
        feed(contract.TOPIC_STATE, 0.7, ('t', 'u', 't_state'))    # another topic's layout
        assert rec.state_t == 0.1
        feed(contract.TOPIC_STATE, 0.5)
        assert rec.state_t == 0.5
    finally:
        rec.close()
        rec.destroy_node()
    # Without a configuration (a recorder started alone) the first usable layout is the topic's.
    params.update(bag=str(tmp_path / 'bag2'), config_json='{}')
    rec = Recorder(parameter_overrides=_overrides(params))
    try:
        feed(contract.TOPIC_STATE, 0.05, ('t', 'x2', 'x1'))
        for topic in fields:
            feed(topic, 0.1)
        assert rec.state_t == 0.05                    # the state topic's layout is now ('t', 'x2', 'x1')
    finally:
        rec.close()
        rec.destroy_node()


def test_controller_survives_extreme_state(ros: None) -> None:
    """A finite state that overflows a regressor (exp(-x1), x1 = -800) costs one command, not the node."""
    ctrl = ArcControllerNode(parameter_overrides=_overrides({'start_immediately': True}))
    ctrl.refs.add(0.0, (0.0, 4.4, 0.0))
    ctrl.compute((0.0, -800.0, 0.0))
    assert ctrl.failed == 1 and ctrl.computed == 0
    ctrl.compute((0.001, 0.1, 1.0))
    assert ctrl.computed == 1
    ctrl.destroy_node()


def test_controller_flags_stale_inputs_and_does_not_adapt(ros: None) -> None:
    """Realtime: a state older than stale_timeout, or a reference extrapolated further, is
    flagged in the diagnostics and leaves ϑ̂ where it was; fresh inputs adapt again."""
    ctrl = ArcControllerNode(parameter_overrides=_overrides({'start_immediately': True, 'mode': 'realtime',
                                                             'stale_timeout': 0.005}))
    traj = load_scenario('paper').trajectory
    try:
        for k in range(400):                       # a reference preview that covers the test
            ctrl.refs.add(k * 1e-3, traj.derivatives(k * 1e-3, 2))
        time.sleep(0.05)                           # now t ≈ 0.05 s

        def stale() -> float:
            return ctrl.out_diag.last[-1]

        ctrl.compute((0.0, 0.1, 1.0))              # 50 ms old: stale
        ctrl.compute((0.001, 0.1, 1.0))            # stale too
        assert stale() == contract.STALE_STATE and ctrl.stale_state == 2
        before = tuple(ctrl.ctrl.theta)
        ctrl.compute((0.002, 0.1, 1.0))
        assert tuple(ctrl.ctrl.theta) == before    # no adaptation on stale data
        t = ctrl.gate.now()                        # fresh: not integrated over the stale interval,
        ctrl.compute((t, 0.1, 1.0))
        assert stale() == 0 and tuple(ctrl.ctrl.theta) == before
        time.sleep(0.002)                          # the next fresh sample adapts
        t = ctrl.gate.now()
        ctrl.compute((t, 0.1, 1.0))
        assert stale() == 0 and tuple(ctrl.ctrl.theta) != before
        ctrl.refs = type(ctrl.refs)(ctrl.n)        # the trajectory node lags: newest sample 20 ms old
        ctrl.refs.add(t - 0.02, traj.derivatives(t - 0.02, 2))
        ctrl.compute((ctrl.gate.now(), 0.1, 1.0))  # (integrates the interval after the fresh one)
        assert stale() == contract.STALE_DESIRED and ctrl.stale_desired == 1
        before = tuple(ctrl.ctrl.theta)
        t = ctrl.gate.now()                        # the reference is back: this fresh sample does
        for k in range(-5, 300):                   # not integrate the stale one's Γφs
            ctrl.refs.add(t + k * 1e-3, traj.derivatives(t + k * 1e-3, 2))
        ctrl.compute((t, 0.1, 1.0))
        assert stale() == 0 and tuple(ctrl.ctrl.theta) == before
        ctrl.refs = type(ctrl.refs)(ctrl.n)        # the trajectory node died: beyond max_extrapolation
        now = ctrl.gate.now()
        ctrl.refs.add(now - 0.2, traj.derivatives(now - 0.2, 2))
        sent = ctrl.computed
        ctrl.compute((now, 0.1, 1.0))
        assert ctrl.computed == sent and ctrl.reference_lost == 1      # no command at all
        lo, hi = ctrl.ctrl._lo, ctrl.ctrl._hi      # and ϑ̂ in Ω all along
        assert all(a <= v <= b for v, a, b in zip(ctrl.ctrl.theta, lo, hi, strict=True))
    finally:
        ctrl.destroy_node()


def test_delayed_command_is_applied_only_when_it_reaches_the_drive(ros: None) -> None:
    """inject.command_delay (a slow link): a command acts, and feeds the watchdog, only once
    it has aged by the delay. After a watchdog trip the plant stays at the safe input until
    the next command has aged: the command from before the outage is never applied again."""
    sc = load_scenario('paper')
    delay, watchdog, safe_u = 0.005, sc.safety.watchdog, sc.safety.safe_u
    plant = PlantSim(parameter_overrides=_overrides({'mode': 'realtime', 'start_immediately': True,
                                                     'inject.command_delay': delay}))
    clock = {'t': 0.0}
    plant.gate.now = lambda: clock['t']            # drive the node's time by hand, no executor
    plant.on_start()

    def command(u: float, t_state: float) -> None:
        m = Float64MultiArray()
        m.layout.dim = [MultiArrayDimension(label='t,u,t_state', size=3, stride=3)]
        m.data = [clock['t'], u, t_state]
        plant.on_command_raw(serialize_message(m))

    def tick(t: float) -> float:
        clock['t'] = t
        plant.on_tick()
        return plant.plant.u

    try:
        u0 = plant.plant.u
        command(1.0, 0.0)                          # arrives at t = 0, reaches the drive at 5 ms
        assert [tick(k * 1e-3) for k in range(1, 5)] == [u0] * 4
        assert tick(delay) == 1.0
        t_trip = delay + watchdog                  # no command after it: the watchdog trips
        assert tick(t_trip - 1e-3) == 1.0 and not plant.safe
        assert tick(t_trip + 1e-3) == safe_u and plant.safe and plant.guard.trips == 1
        clock['t'] = t_arr = t_trip + 2e-3
        command(2.0, t_arr)                        # a new command, not yet at the drive
        held = [tick(t_arr + k * 1e-3) for k in range(1, 5)]
        assert held == [safe_u] * 4 and plant.safe
        assert tick(t_arr + delay) == 2.0 and not plant.safe
    finally:
        plant.destroy_node()
