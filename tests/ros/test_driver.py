"""The hardware swap: servo_driver over a serial line to the virtual servo device.

``arc-servo device`` (the plant of src/ behind a pseudo-terminal, speaking
arc_servo.protocol) plays the real drive; ``arc-servo run --plant driver --port LINK``
runs the unchanged controller and trajectory against it.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import tty
from itertools import pairwise
from pathlib import Path

import numpy as np
import pytest
import rclpy
from rclpy.parameter import Parameter
from std_msgs.msg import Float64MultiArray

from arc_servo import contract
from arc_servo.bag import CONFIG_KEY, read_bag, read_with_mcap
from arc_servo.hardware import protocol
from arc_servo.shm import clean_shm
from arc_servo_ros.common import QOS_CONTROL, make_executor, multiarray
from arc_servo_ros.servo_driver import ServoDriver

from .graph_procs import (
    ENV,
    assert_commands_answer_states,
    children,
    diverged_run,
    start_run,
    stop_all,
    tracking_error,
    tracks_within,
    wait_for_data,
)

pytestmark = [pytest.mark.ros, pytest.mark.slow]

# The drive and the host side run at SCHED_FIFO 50 where that is permitted, as
# scripts/run_paper.sh runs a loop. The driver path has two processes more than plant_sim
# (the drive and its link), and the driver node alone takes ~50 % of a core. Under normal
# scheduling on 2 cores the controller answered only ~50 % of the states, and once (1 of 6
# clean-clone CI runs) the loop went unstable (u at ±9000). Under FIFO 0-7 % of the states
# were skipped, at the same tracking error. Where FIFO is not permitted, the tests run
# without it.
FIFO = subprocess.run(['chrt', '-f', '1', 'true'], capture_output=True).returncode == 0
RT_RUN = ['--rt-priority', '50'] if FIFO else []
RT_DEVICE = ['chrt', '-f', '50'] if FIFO else []



def _device(link: Path, *extra: str) -> subprocess.Popen[str]:
    p = subprocess.Popen([*RT_DEVICE, sys.executable, '-m', 'arc_servo.cli', 'device', '--link', str(link), *extra],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=ENV)
    deadline = time.monotonic() + 20
    while not link.exists():
        assert p.poll() is None and time.monotonic() < deadline, p.communicate()
        time.sleep(0.05)
    return p


def _stop(p: subprocess.Popen[str]) -> str:
    if p.poll() is None:
        p.send_signal(signal.SIGINT)
    out, _ = p.communicate(timeout=20)
    return out


def _device_and_run(tmp: Path, procs: list, duration: float) -> tuple[Path, subprocess.Popen[str], Path,
                                                                         subprocess.Popen[str]]:
    """Start the virtual drive on a link in ``tmp``, then ``arc-servo run --plant driver`` on it."""
    link, bag = tmp / 'tty', tmp / 'bag'
    dev = _device(link)
    procs.append(dev)
    run = start_run(bag, duration, '--plant', 'driver', '--port', str(link), *RT_RUN)
    procs.append(run)
    return link, dev, bag, run


@pytest.fixture
def procs():
    started: list[subprocess.Popen[str]] = []
    yield started
    stop_all(started)
    assert clean_shm().removed == 0


def _checked_driver_run(tmp: Path, procs: list) -> tuple[Path, dict]:
    """A 5 s driver run whose record is checked (every attempt); returns the bag and its metrics."""
    tmp.mkdir(exist_ok=True)
    link, dev, bag, run = _device_and_run(tmp, procs, 5.0)
    out, err = run.communicate(timeout=120)
    if (m := diverged_run(run, bag)) is not None:
        _stop(dev)
        return bag, m
    assert run.returncode == 0, err + out
    data = read_bag(bag)
    # The drive and the trajectory tick on their own clocks; the controller answers the
    # newest state it holds, and a state that came in the same burst as a newer one over
    # the link is skipped (a loaded CI run: 78 % answered; a quiet machine: 94-97 %).
    for topic in (contract.TOPIC_STATE, contract.TOPIC_DESIRED, contract.TOPIC_PLANT_TIMING):
        assert len(data[topic]) > 0.8 * 5000, topic
    assert_commands_answer_states(data)
    # one diagnostics sample per command (the stop may fall between the two publishes)
    assert abs(len(data[contract.TOPIC_DIAGNOSTICS]) - len(data[contract.TOPIC_COMMAND])) <= 1
    assert contract.TOPIC_TRUTH not in data.topics or len(data[contract.TOPIC_TRUTH]) == 0
    assert json.loads(data.custom_data[CONFIG_KEY])['plant']['order'] == 2
    assert json.loads(data.custom_data['arc_servo.graph'])['plant'] == 'driver'
    counts = read_with_mcap(bag)
    assert all(counts.get(t, 0) == len(s) for t, s in data.topics.items())
    m = json.loads((bag / 'metrics.json').read_text())
    assert m['loop']['invalid_commands'] == 0
    # the drive was idle (drifting) before t = 0: its divergence bounds start where it stood
    first = data[contract.TOPIC_STATE].sorted_by('t')
    assert m['divergence_start'] == {'t': first['t'][0], 'x': [first['x1'][0], first['x2'][0]]}
    summary = _stop(dev)
    assert ' 0 crc errors' in summary, summary
    return bag, m


def test_driver_run_against_virtual_device(tmp_path: Path, procs: list) -> None:
    """Same controller, trajectory and recorder; the bag has the contract's topics but no truth.

    Tracking through the serial link (one period of loop delay plus the pty): measured max
    1.3e-3 after the transient, against 3.8e-4 for plant_sim. A run that misses the bound
    fails, unless the VM disturbed it and its metrics say so (``degraded``; CI, 2026-12-15:
    a 77 ms stall of the loop, 3 watchdog trips, max |e| 7.1e-3): such a run does not
    stand for the loop, and it is run once more (the second must meet the bound).
    """
    tracks_within(lambda n: _checked_driver_run(tmp_path / f'run{n}', procs), 2.0, 5e-3)


def test_driver_reconnects_after_the_device_restarts(tmp_path: Path, procs: list) -> None:
    """The drive goes away for ~1 s and comes back on the same link: the driver re-opens it,
    re-synchronises its time base, and the loop tracks again."""
    link, dev, bag, run = _device_and_run(tmp_path, procs, 12.0)
    wait_for_data(bag, run)
    time.sleep(1.0)
    dev.kill()                               # the drive dies without a word
    dev.communicate()
    time.sleep(1.0)
    dev2 = _device(link)
    procs.append(dev2)
    out, err = run.communicate(timeout=120)
    assert run.returncode == 0, err + out
    log = (bag / 'logs' / 'servo_driver.log').read_text()
    assert 'link to' in log and 'lost' in log
    assert '(connection 2)' in log
    st = read_bag(bag)[contract.TOPIC_STATE].sorted_by('t')['t']
    gap = np.max(np.diff(st))
    assert gap > 0.5                          # no states while the drive was away
    assert np.all(np.diff(st) > 0)            # time base re-synchronised, never back
    e_max, _ = tracking_error(bag, 10.0)      # the new drive started from x0: back on track
    assert e_max < 5e-3, e_max


def test_device_watchdog_when_the_host_dies(tmp_path: Path, procs: list) -> None:
    """SIGKILL the whole host side: the drive's own watchdog applies the safe input."""
    link, dev, bag, run = _device_and_run(tmp_path, procs, 30.0)
    wait_for_data(bag, run)
    nodes = children(run.pid)
    assert len(nodes) >= 4
    run.kill()                                # the launcher; its nodes get SIGTERM (PDEATHSIG)
    run.communicate()
    deadline = time.monotonic() + 20
    while any(Path(f'/proc/{pid}').exists() for pid in nodes):
        assert time.monotonic() < deadline, 'node processes outlived the launcher'
        time.sleep(0.1)
    time.sleep(0.2)
    summary = _stop(dev)
    # The run (30 s) was killed after ~2 s: the trip is the drive's own watchdog reacting
    # to the silence of the dead host, long before any end of the run.
    trips = int(summary.split(' watchdog trips')[0].rsplit(' ', 1)[1])
    assert trips >= 1, summary


def test_driver_refuses_lockstep_and_needs_a_port(tmp_path: Path) -> None:
    for args, needle in ((['--mode', 'lockstep', '--port', '/dev/null'], 'realtime mode only'),
                         ([], 'needs --port')):
        p = subprocess.run([sys.executable, '-m', 'arc_servo.cli', 'run', '--plant', 'driver', '--duration', '1',
                            '--bag', str(tmp_path / 'b'), '--quiet', *args],
                           capture_output=True, text=True, env=ENV, timeout=60)
        assert p.returncode == 2 and needle in p.stderr, p.stderr     # a usage error: nothing started


class _FakeDrive:
    """The test plays the drive on a pseudo-terminal: it answers INFO_REQUEST, sends STATE
    frames by hand and collects the driver's COMMAND frames."""

    def __init__(self) -> None:

        self.master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(self.master, False)
        self.slave, self.path = slave, os.ttyname(slave)
        self.spec = protocol.ProtocolSpec.default(2)
        self.parser = protocol.FrameParser()
        self.commands: list = []

    def pump(self) -> None:
        """Read what the driver wrote: answer INFO_REQUEST with HELLO, keep COMMANDs."""
        try:
            data = os.read(self.master, 65536)
        except BlockingIOError:
            return
        for f in self.parser.feed(data):
            if f.type == protocol.TYPE_INFO_REQUEST:
                os.write(self.master, protocol.encode_hello(self.spec, 0, 1000))
            elif f.type == protocol.TYPE_COMMAND:
                self.commands.append(protocol.decode_command(self.spec, f))

    def state(self, seq: int, t_us: int, flags: int = 0) -> None:
        os.write(self.master, protocol.encode_state(self.spec, seq, t_us, flags, (0.1, 0.0), 0.0))

    def close(self) -> None:
        os.close(self.master)
        os.close(self.slave)


def test_driver_resync_after_drive_reboot_and_host_safety(ros: None) -> None:
    """In one process, against a scripted drive: (1) the drive reboots behind the open link
    (SEQ and clock start over, RESET set): the driver re-synchronises and keeps publishing,
    with t never going back; (2) commands are limited to safety.u_limit and a command for a
    state the drive never sent is not forwarded; (3) without commands the driver sends
    safe_u after the watchdog time and reports it in /servo/plant/timing."""


    drive = _FakeDrive()
    node = ServoDriver(parameter_overrides=[Parameter('port', value=drive.path),
                                            Parameter('start_immediately', value=True),
                                            Parameter('duration', value=30.0),
                                            Parameter('link_timeout', value=5.0)])   # pauses here are not losses
    probe = rclpy.create_node('probe')
    states, timing = [], []
    probe.create_subscription(Float64MultiArray, contract.TOPIC_STATE, lambda m: states.append(tuple(m.data)),
                              QOS_CONTROL)
    probe.create_subscription(Float64MultiArray, contract.TOPIC_PLANT_TIMING, lambda m: timing.append(tuple(m.data)),
                              QOS_CONTROL)
    pub = probe.create_publisher(Float64MultiArray, contract.TOPIC_COMMAND, QOS_CONTROL)
    ex = make_executor()
    ex.add_node(node)
    ex.add_node(probe)

    def run(frames: list[tuple[int, int, int]]) -> None:
        for seq, t_us, flags in frames:
            drive.pump()
            drive.state(seq, t_us, flags)
            end = time.monotonic() + 0.001
            while time.monotonic() < end:
                ex.spin_once(timeout_sec=0.0005)
        end = time.monotonic() + 0.2
        while time.monotonic() < end:
            drive.pump()
            ex.spin_once(timeout_sec=0.01)

    try:
        deadline = time.monotonic() + 10
        while node.links == 0 or pub.get_subscription_count() < 1 or probe.count_publishers(contract.TOPIC_STATE) < 1:
            assert time.monotonic() < deadline, 'driver never linked'
            drive.pump()
            ex.spin_once(timeout_sec=0.01)
        run([(30000 + i, 5_000_000 + 1000 * i, 0) for i in range(300)])    # up for 5 s already
        before = len(states)
        assert before > 200
        run([(1 + i, 1000 * i, protocol.FLAG_RESET) for i in range(300)])            # rebooted: all over again
        after = states[before:]
        assert node.resets == 1 and node.links == 1
        assert len(after) > 200                                              # not dropped as old SEQ
        ts = [s[0] for s in states]
        assert all(b > a for a, b in pairwise(ts))                        # t never went back
        # (2) limit and unknown states
        cmd = multiarray(('t', 'u', 't_state'))
        n0 = len(drive.commands)
        # one at a time: the driver's command reader keeps only the newest (QOS_LATEST)
        for data, done in (([states[-1][0], 5000.0, states[-1][0]], lambda: node.guard.limited),
                           ([states[-1][0] + 1e-4, 1.0, 123.456], lambda: node.unknown_state)):   # never sent
            cmd.data = data
            pub.publish(cmd)
            deadline = time.monotonic() + 5
            while not done() and time.monotonic() < deadline:
                drive.pump()
                ex.spin_once(timeout_sec=0.01)
        run([(301 + i, 301_000 + 1000 * i, 0) for i in range(5)])
        fwd = [c for c in drive.commands[n0:] if c.u != 0.0]
        assert [c.u for c in fwd] == [node.guard.config.u_limit]
        assert node.guard.limited == 1 and node.unknown_state == 1
        # (3) no more commands: the driver sends safe_u and says so
        run([(306 + i, 306_000 + 1000 * i, 0) for i in range(60)])
        assert drive.commands[-1].u == node.guard.config.safe_u
        assert node.guard.trips >= 1 and timing[-1][8] == 1.0               # 'safe'
    finally:
        node.close()
        node.destroy_node()
        probe.destroy_node()
        drive.close()


def test_driver_port_io_reads_what_is_there_and_writes_whole_frames() -> None:
    """The reader takes what the port holds in one read (nothing after its timeout), and a
    command frame that does not fit the port's buffer now is finished by pyserial's waiting
    write, never cut. A pipe stands in for the port (non-blocking, as pyserial opens one)."""
    r, w = os.pipe()
    os.set_blocking(r, False)
    os.set_blocking(w, False)
    written: list[bytes] = []

    class Port:
        def __init__(self, fd: int) -> None:
            self.fd = fd

        def fileno(self) -> int:
            return self.fd

        def write(self, data: bytes) -> None:      # pyserial's waiting write
            written.append(bytes(data))

    try:
        drv = type('Drv', (), {'ser': Port(r)})()
        assert ServoDriver._read_available(drv) == b''          # type: ignore[arg-type]
        os.write(w, b'abc')
        os.write(w, b'def')
        assert ServoDriver._read_available(drv) == b'abcdef'    # type: ignore[arg-type]
        drv.ser = Port(w)
        frame = bytes(range(31))
        ServoDriver._write(drv, frame)                          # type: ignore[arg-type]
        assert written == [] and os.read(r, 100) == frame
        while True:                                             # fill the pipe's buffer
            try:
                os.write(w, b'x' * 4096)
            except BlockingIOError:
                break
        while True:                                             # and byte by byte: no room left
            try:
                os.write(w, b'x')
            except BlockingIOError:
                break
        ServoDriver._write(drv, frame)                          # type: ignore[arg-type]
        assert written == [frame]
    finally:
        os.close(r)
        os.close(w)
