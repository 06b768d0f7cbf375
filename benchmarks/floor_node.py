"""The transport floor of the node graph: its topology with nothing in it but the messages.

The same processes, topics, layouts, QoS and loop shapes as ``arc-servo run`` on the paper
scenario (plant_sim's deadline loop, arc_controller's wait set, trajectory's bursts every
10 ms and, in lockstep, on the plant's progress every 100 steps, the recorder's takes every
50 ms, 10 ms in lockstep), but no math, no input checks, no /diagnostics, no launcher and no
bag. ``benchmarks/bench_graph.py`` runs it in each repeat beside the graph: what it costs is
what rclpy and Fast DDS shared memory cost on the machine for this topology, the floor under
the graph's CPU, on-time fraction and lockstep speed.

Run by the benchmark (``python benchmarks/floor_node.py ROLE MODE DURATION [LINK]``):

- ROLE ``plant`` | ``controller`` | ``trajectory`` | ``recorder``, or ``composed`` (plant,
  controller and trajectory as three nodes of one process and one loop, as ``--compose``),
  or for the driver path (realtime only) ``device`` and ``driver`` with the pty's LINK path:
  the virtual drive's link traffic without its plant (a STATE frame every period from a
  deadline loop, the COMMAND frames read and decoded) and servo_driver's shape (a reader
  thread that parses STATE frames and publishes state and timing, the ROS thread waiting on
  commands and writing COMMAND frames);
- MODE ``realtime`` | ``lockstep``.

The plant side (``plant``, ``composed``, ``driver``) prints ``start`` when its loop begins and
one JSON line at the end (realtime: cycles, state rate, on-time fraction, latency median;
lockstep: steps per second); the other roles run until SIGTERM.
"""

from __future__ import annotations

import json
import os
import select
import signal
import struct
import sys
import termios
import threading
import time
import tty
from pathlib import Path
from typing import Any

import rclpy
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64, Float64MultiArray

from arc_servo.analysis.loopstats import STALL_THRESHOLD
from arc_servo.bag.codec import encode_clock
from arc_servo.contract import (
    PLANT_TIMING_FIELDS,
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
from arc_servo.hardware.protocol import (
    TYPE_COMMAND,
    TYPE_STATE,
    FrameParser,
    ProtocolSpec,
    decode_command,
    decode_state,
    encode_command,
    encode_state,
    next_seq,
)
from arc_servo.scenario import load_scenario
from arc_servo_ros.common import (
    QOS_CONTROL,
    QOS_LATEST,
    QOS_PUBLISH,
    QOS_RECORD,
    QOS_RECORD_LATCHED,
    QOS_REFERENCE,
    QOS_REFERENCE_LIVE,
    TOPIC_PROGRESS,
)
from arc_servo_ros.hotpath import Deadlines, RawWriter, Waiter
from arc_servo_ros.params_file import node_parameters
from arc_servo_ros.recorder import DEFAULT_TOPICS, POLL_PERIOD
from arc_servo_ros.trajectory import LOCKSTEP_MIN_PREVIEW, trajectory_params

SPEC = load_scenario('paper')
PERIOD = SPEC.period
LAYOUTS = {**contract(SPEC.spec.order, SPEC.spec.p), TOPIC_PLANT_TIMING: PLANT_TIMING_FIELDS}
_TRAJECTORY = {p.name: p.default for p in trajectory_params()}
BURST = _TRAJECTORY['publish_period']
PREVIEW = _TRAJECTORY['preview']
_LAST = struct.Struct('<d')


def _zeros(topic: str, t: float) -> tuple[float, ...]:
    return (t, *([0.0] * (len(LAYOUTS[topic]) - 1)))


def _take(sub: Any) -> tuple[bytes, int] | None:
    """The oldest queued message (bytes, receive time ns), as ``RawReader.take`` (no ``with handle:``)."""
    got = sub.handle.take_message(sub.msg_type, True)
    return None if got is None else (got[0], got[1]['received_timestamp'])


def _writer(node: Node, topic: str, qos: Any = QOS_PUBLISH) -> RawWriter:
    return RawWriter(node.create_publisher(Float64MultiArray, topic, qos), LAYOUTS[topic])


def _sub(node: Node, topic: str, qos: Any, cls: Any = Float64MultiArray) -> Any:
    return node.create_subscription(cls, topic, lambda _: None, qos, raw=True)


def _first(raw: bytes, topic: str) -> float:
    """The first field of a canonical serialized message of ``topic`` (its t)."""
    return _LAST.unpack_from(raw, len(raw) - 8 * len(LAYOUTS[topic]))[0]


def _t_state(raw: bytes) -> float:
    """t_state of a canonical serialized command (its last field)."""
    return _LAST.unpack_from(raw, len(raw) - 8)[0]


class Plant:
    """plant_sim's messages: the newest command in, state, truth and timing out (and /clock, progress)."""

    def __init__(self, node: Node, lockstep: bool) -> None:
        self.state = _writer(node, TOPIC_STATE)
        self.truth = _writer(node, TOPIC_TRUTH)
        self.timing = _writer(node, TOPIC_PLANT_TIMING)
        self.clock = node.create_publisher(Clock, TOPIC_CLOCK, QOS_PUBLISH) if lockstep else None
        self.progress = node.create_publisher(Float64, TOPIC_PROGRESS, QOS_CONTROL)
        self.commands = _sub(node, TOPIC_COMMAND, QOS_CONTROL if lockstep else QOS_LATEST)
        self.waiter = Waiter(node, [self.commands])
        self.k = 0
        self.last_state_t = -1.0
        self.sent_ns = 0
        self.on_time = 0
        self.latency: list[float] = []

    def publish_state(self, t: float) -> None:
        """State (then /clock in lockstep), and the progress every 100 steps, as plant_sim."""
        self.sent_ns = time.time_ns()
        self.state.publish(_zeros(TOPIC_STATE, t))
        self.last_state_t = t
        if self.clock is not None:
            self.clock.publish(encode_clock(int(round(t * 1e9))))
        if self.k % 100 == 0:
            self.progress.publish(Float64(data=t))

    def tick(self, t: float) -> None:
        """One realtime cycle: the newest command (on time if it answers the last state), then publish."""
        newest = None
        while (got := _take(self.commands)) is not None:
            newest = got
        if newest is not None and self.k > 0 and _t_state(newest[0]) == self.last_state_t:
            self.on_time += 1
            self.latency.append((newest[1] - self.sent_ns) * 1e-9)
        self.publish_state(t)
        self.truth.publish(_zeros(TOPIC_TRUTH, t))
        self.timing.publish(_zeros(TOPIC_PLANT_TIMING, t))
        self.k += 1

    def step(self, raw: bytes) -> bool:
        """Lockstep: the command for step k ends it; publish state k + 1 and truth k. Did it?"""
        if _t_state(raw) != self.k * PERIOD:
            return False
        t = self.k * PERIOD
        self.k += 1
        self.publish_state(self.k * PERIOD)
        self.truth.publish(_zeros(TOPIC_TRUTH, t))
        return True


class Controller:
    """arc_controller's messages: reference samples and state in, command and internals out."""

    def __init__(self, node: Node, lockstep: bool) -> None:
        self.cmd = _writer(node, TOPIC_COMMAND)
        self.diag = _writer(node, TOPIC_DIAGNOSTICS)
        self.states = _sub(node, TOPIC_STATE, QOS_CONTROL if lockstep else QOS_LATEST)
        self.desired = _sub(node, TOPIC_DESIRED, QOS_REFERENCE if lockstep else QOS_REFERENCE_LIVE)
        self.waiter = Waiter(node, [self.states, self.desired])

    def serve(self) -> None:
        """Take what is queued; a command and an internals message for each state."""
        while _take(self.desired) is not None:
            pass
        while (got := _take(self.states)) is not None:
            t_s = _first(got[0], TOPIC_STATE)
            self.cmd.publish((t_s, 0.0, t_s))
            self.diag.publish(_zeros(TOPIC_DIAGNOSTICS, t_s))


class Trajectory:
    """trajectory's messages: the samples up to ``t + preview``, in bursts."""

    def __init__(self, node: Node, lockstep: bool) -> None:
        self.preview = max(PREVIEW, LOCKSTEP_MIN_PREVIEW) if lockstep else PREVIEW
        self.out = _writer(node, TOPIC_DESIRED, QOS_REFERENCE)
        self.progress = _sub(node, TOPIC_PROGRESS, QOS_CONTROL, Float64) if lockstep else None
        self.j = 0

    def burst(self, t: float) -> None:
        """Publish the samples not yet sent up to ``t + preview``."""
        while self.j * PERIOD <= t + self.preview:
            self.out.publish(_zeros(TOPIC_DESIRED, self.j * PERIOD))
            self.j += 1


N = SPEC.spec.order
PROTOCOL = ProtocolSpec.default(N)


class Drive:
    """The virtual drive's link without its plant: a STATE frame each period, the COMMAND frames decoded.

    Args:
        link: Where to put the symlink to the pty (as ``arc-servo device --link``).
    """

    def __init__(self, link: Path) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave, termios.TCSANOW)
        os.set_blocking(self.master, False)
        os.symlink(os.ttyname(self.slave), link)
        self.parser = FrameParser()
        self.seq = 0
        self.x = (0.0,) * N

    def cycle(self, t: float) -> None:
        """Read what came, decode the COMMANDs; send the STATE of device time t."""
        try:
            data = os.read(self.master, 4096)
        except BlockingIOError:
            data = b''
        for frame in self.parser.feed(data):
            if frame.type == TYPE_COMMAND:
                decode_command(PROTOCOL, frame)
        try:
            os.write(self.master, encode_state(PROTOCOL, self.seq, int(round(t * 1e6)), 0, self.x, 0.0))
        except BlockingIOError:           # no reader yet: drop the stale output, as the device does
            termios.tcflush(self.slave, termios.TCIFLUSH)
        self.seq = next_seq(self.seq)


class Driver:
    """servo_driver's messages: STATE frames in (reader thread) to state and timing; commands to COMMAND frames.

    Args:
        node: The node.
        link: The pty's link (waited for up to 20 s).
    """

    def __init__(self, node: Node, link: Path) -> None:
        deadline = time.monotonic() + 20
        while not link.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        self.fd = os.open(link, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        tty.setraw(self.fd, termios.TCSANOW)
        self.state = _writer(node, TOPIC_STATE)
        self.timing = _writer(node, TOPIC_PLANT_TIMING)
        self.progress = node.create_publisher(Float64, TOPIC_PROGRESS, QOS_CONTROL)
        self.commands = _sub(node, TOPIC_COMMAND, QOS_LATEST)
        self.waiter = Waiter(node, [self.commands])
        self.parser = FrameParser()
        self.seq = 0
        self.k = 0
        self.on_time = 0
        self.last_state_t = -1.0
        self.answered_t = -2.0
        self.sent_ns = 0
        self.latency: list[float] = []
        self.running = False
        self.t0_us: int | None = None

    def read(self) -> None:
        """Thread: parse STATE frames; publish the state, and the timing with the on-time flag."""
        while self.running:
            if not select.select([self.fd], [], [], 0.1)[0]:
                continue
            try:
                data = os.read(self.fd, 4096)
            except BlockingIOError:
                continue
            for frame in self.parser.feed(data):
                if frame.type != TYPE_STATE:
                    continue
                st = decode_state(PROTOCOL, frame)
                if self.t0_us is None:
                    self.t0_us = st.t_us
                t = (st.t_us - self.t0_us) * 1e-6
                # on time: the command answering the previous state was sent before this state came
                on_time = self.answered_t == self.last_state_t
                self.on_time += self.k > 0 and on_time
                self.sent_ns = time.time_ns()
                self.last_state_t = t
                self.state.publish((t, *st.x))
                self.timing.publish((t, *[float(on_time)] * (len(LAYOUTS[TOPIC_PLANT_TIMING]) - 1)))
                if self.k % 100 == 0:
                    self.progress.publish(Float64(data=t))
                self.k += 1

    def serve(self) -> None:
        """Wait for commands (at most a period); forward the newest as a COMMAND frame."""
        self.waiter.wait(PERIOD)
        newest = None
        while (got := _take(self.commands)) is not None:
            newest = got
        if newest is None or self.t0_us is None:
            return
        t_state = _t_state(newest[0])
        os.write(self.fd, encode_command(PROTOCOL, self.seq, self.t0_us + int(round(t_state * 1e6)), 0.0))
        self.seq = next_seq(self.seq)
        if t_state > self.answered_t:
            self.answered_t = t_state
            self.latency.append((newest[1] - self.sent_ns) * 1e-9)


def run_driver(driver: Driver, duration: float, stop: list[int]) -> dict[str, float]:
    """The driver's two threads for ``duration`` s; its figures (as the plant side's)."""
    termios.tcflush(driver.fd, termios.TCIFLUSH)       # the frames sent while the graph was discovered
    driver.running = True
    reader = threading.Thread(target=driver.read, daemon=True)
    reader.start()
    t0 = time.monotonic()
    while time.monotonic() - t0 < duration and not stop:
        driver.serve()
    driver.running = False
    wall = time.monotonic() - t0
    reader.join(1.0)
    lat = sorted(driver.latency)
    return {'cycles': driver.k, 'wall': wall, 'state_rate': driver.k / wall,
            'on_time_fraction': driver.on_time / max(driver.k - 1, 1),
            'latency_median': lat[len(lat) // 2] if lat else float('nan')}


def _wait_for_graph(plant: Plant) -> bool:
    """Until the state has its two readers (controller, recorder) and the truth its one (30 s)."""
    deadline = time.monotonic() + 30
    while plant.state.publisher.get_subscription_count() < 2 or plant.truth.publisher.get_subscription_count() < 1:
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    time.sleep(0.5)
    return True


def run_plant_side(plant: Plant, ctrl: Controller | None, traj: Trajectory | None, lockstep: bool,
                   duration: float, stop: list[int]) -> dict[str, float]:
    """The plant's loop (with controller and trajectory in it when composed); its figures."""
    t0 = time.monotonic()
    if lockstep:
        steps = int(round(duration / PERIOD))
        if traj is not None:
            traj.burst(0.0)
        plant.publish_state(0.0)
        while plant.k < steps and not stop:
            if ctrl is not None:
                ctrl.serve()                  # composed: the state is in its reader after the write call
            got = _take(plant.commands)
            if got is None:
                if ctrl is None:
                    plant.waiter.wait(0.05)
                continue
            if plant.step(got[0]) and traj is not None and plant.k % 100 == 0:
                traj.burst(plant.k * PERIOD)
        wall = time.monotonic() - t0
        return {'steps': plant.k, 'wall': wall, 'steps_per_s': plant.k / wall,
                'real_time_factor': plant.k * PERIOD / wall}
    deadlines = Deadlines(PERIOD, t0)
    next_burst = t0
    last = 0.0
    stalls = 0                            # cycles > STALL_THRESHOLD after the previous one (the graph's metric)
    while time.monotonic() - t0 < duration and not stop:
        deadlines.sleep()
        t = time.monotonic() - t0
        stalls += t - last > STALL_THRESHOLD
        last = t
        plant.tick(t)
        if traj is not None and time.monotonic() >= next_burst:
            next_burst += BURST
            traj.burst(time.monotonic() - t0)
        if ctrl is not None:
            ctrl.serve()
    wall = time.monotonic() - t0
    lat = sorted(plant.latency)
    return {'cycles': plant.k, 'wall': wall, 'state_rate': plant.k / wall,
            'on_time_fraction': plant.on_time / max(plant.k - 1, 1),
            'latency_median': lat[len(lat) // 2] if lat else float('nan'), 'missed': deadlines.missed,
            'stalls': stalls}


def main() -> int:
    role, mode, duration = sys.argv[1], sys.argv[2], float(sys.argv[3])
    lockstep = mode == 'lockstep'
    stop: list[int] = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    if role == 'device':                  # no ROS: the drive's deadline loop
        drive = Drive(Path(sys.argv[4]))
        deadlines = Deadlines(PERIOD)
        t0 = time.monotonic()
        while not stop:
            deadlines.sleep()
            drive.cycle(time.monotonic() - t0)
        return 0
    rclpy.init(signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    roles = ('plant', 'controller', 'trajectory') if role == 'composed' else (role,)
    by = {r: rclpy.create_node(f'floor_{r}') for r in roles}
    if role == 'driver':
        driver = Driver(by['driver'], Path(sys.argv[4]))
        deadline = time.monotonic() + 30
        while driver.state.publisher.get_subscription_count() < 2:      # controller, recorder
            if time.monotonic() > deadline:
                print(json.dumps({'error': 'graph not discovered within 30 s'}), flush=True)
                return 1
            time.sleep(0.05)
        time.sleep(0.5)
        print('start', flush=True)
        print(json.dumps(run_driver(driver, duration, stop)), flush=True)
        return 0
    if role == 'recorder':
        node = by['recorder']
        # the recorder's topics, QoS and poll period, as arc-servo run configures it
        subs = [_sub(node, t, QOS_RECORD_LATCHED if t == TOPIC_DESIRED else QOS_RECORD,
                     Clock if t == TOPIC_CLOCK else Float64MultiArray)
                for t in DEFAULT_TOPICS if t != TOPIC_ROS_DIAGNOSTICS]
        poll = node_parameters(SPEC, mode, duration, Path('floor'), 'floor')['recorder'].get('poll_period', POLL_PERIOD)
        while not stop:
            time.sleep(poll)
            for s in subs:
                while _take(s) is not None:
                    pass
        return 0
    ctrl = Controller(by['controller'], lockstep) if 'controller' in by else None
    traj = Trajectory(by['trajectory'], lockstep) if 'trajectory' in by else None
    if role == 'controller':
        assert ctrl is not None
        while not stop:
            if ctrl.waiter.wait(0.05):
                ctrl.serve()
        return 0
    if role == 'trajectory':
        assert traj is not None
        if lockstep:                      # on the plant's progress, as the node's on_progress
            waiter = Waiter(by['trajectory'], [traj.progress])
            while not stop:
                waiter.wait(0.05)
                while (got := _take(traj.progress)) is not None:
                    traj.burst(struct.unpack_from('<d', got[0], 4)[0])
            return 0
        t0 = next_burst = time.monotonic()
        while not stop:
            time.sleep(max(next_burst - time.monotonic(), 0.0))
            next_burst += BURST
            traj.burst(time.monotonic() - t0)
        return 0
    plant = Plant(by['plant'], lockstep)
    if not _wait_for_graph(plant):
        print(json.dumps({'error': 'graph not discovered within 30 s'}), flush=True)
        return 1
    print('start', flush=True)
    print(json.dumps(run_plant_side(plant, ctrl, traj, lockstep, duration, stop)), flush=True)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
