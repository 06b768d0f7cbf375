"""``arc-servo replay``: a fresh controller against recorded data, with a check that can fail."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from itertools import pairwise
from pathlib import Path

import pytest
import rclpy
from rclpy.parameter import Parameter
from std_msgs.msg import Float64MultiArray

from arc_servo.bag import CONFIG_KEY, BagWriter, read_bag
from arc_servo.cli import main
from arc_servo_ros.bag_player import BagPlayer
from arc_servo_ros.common import QOS_CONTROL, make_executor

from .graph_procs import ENV, per_thread, stop_all

pytestmark = pytest.mark.ros


@pytest.fixture(scope='module')
def sim_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp('replay') / 'run'
    assert main(['simulate', '--scenario', 'paper', '--duration', '2', '--out', str(out), '--no-figures']) == 0
    return out / 'bag'


def _replay(*args: str) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    return subprocess.run([sys.executable, '-m', 'arc_servo.cli', 'replay', *args, '--quiet'],
                          capture_output=True, text=True, env=env, timeout=180)


def test_lockstep_replay_reproduces_commands(sim_bag: Path) -> None:
    proc = _replay(str(sim_bag), '--mode', 'lockstep', '--check')
    assert proc.returncode == 0, proc.stderr + proc.stdout
    assert 'replayed 2000 states' in proc.stdout and '2000 commands came back' in proc.stdout
    assert 'max |u_new - u_recorded| = 0 ' in proc.stdout    # the same law on the same inputs


def test_check_fails_for_another_controller(sim_bag: Path, tmp_path: Path) -> None:
    """The same recording replayed to a controller with λ = 21 instead of 20 must not pass.

    (Not k_s1: with the sampled robust term at its cap, k_s1 + k2 = k_cap and u does not
    depend on k_s1 at all: a k_s1 of 9 changes u by 6e-14, only the envelope moves.)
    """
    data = read_bag(sim_bag)
    cfg = dict(data.config)
    cfg['controller'] = dict(cfg['controller'], **{'lambda': 21.0})
    other = tmp_path / 'other'
    with BagWriter(other, {k: v.fields for k, v in data.topics.items()},
                   custom_data={**data.custom_data, CONFIG_KEY: json.dumps(cfg)}) as w:
        for name, ts in data.topics.items():
            for stamp, row in zip(ts.log_time_ns, ts.data, strict=True):
                w.write(name, int(stamp), row)
    proc = _replay(str(other), '--mode', 'lockstep', '--check')
    assert proc.returncode == 1
    assert 'FAILED' in proc.stdout


def test_realtime_replay_options(sim_bag: Path) -> None:
    """Original timing at twice the speed from t = 1 s, with /clock: every state is played."""
    t0 = time.monotonic()
    proc = _replay(str(sim_bag), '--mode', 'realtime', '--rate', '2', '--start', '1.0', '--clock')
    assert proc.returncode == 0, proc.stderr
    assert 'replayed 1000 states' in proc.stdout
    assert time.monotonic() - t0 < 60


def test_player_loop_keeps_time_increasing(ros: None, sim_bag: Path) -> None:
    player = BagPlayer(parameter_overrides=[Parameter('bag', value=str(sim_bag)),
                                            Parameter('loop', value=True), Parameter('rate', value=20.0),
                                            Parameter('start_immediately', value=True)])
    sink = rclpy.create_node('sink')
    got: list[float] = []
    sink.create_subscription(Float64MultiArray, '/servo/state', lambda m: got.append(m.data[0]), QOS_CONTROL)
    ex = make_executor()
    ex.add_node(player)
    ex.add_node(sink)
    deadline = time.monotonic() + 30
    while player.lap < 2 and time.monotonic() < deadline:
        ex.spin_once(timeout_sec=0.01)
    for _ in range(50):
        ex.spin_once(timeout_sec=0.01)
    assert player.lap >= 2 and player.sent >= 4000
    # The sink (depth 10, 20 kHz) sees only part of it, but what it sees goes on past the
    # recording's 2 s and never jumps back at a lap.
    assert len(got) > 100 and got[-1] > 2.0
    assert all(b > a for a, b in pairwise(got))
    player.destroy_node()
    sink.destroy_node()


def test_replay_refuses_a_start_past_the_end(sim_bag: Path) -> None:
    """A usage error (exit 2, nothing started), not a failed replay (exit 1)."""
    proc = _replay(str(sim_bag), '--mode', 'lockstep', '--start', '5')
    assert proc.returncode == 2, proc.stderr
    assert '--start 5 s: the recording ends at t = 1.999 s' in proc.stderr


def test_lockstep_replay_runs_player_and_controller_on_one_cpu_under_sched_batch(tmp_path: Path) -> None:
    """A lockstep replay is the run's chain: bag_player and arc_controller on the first CPU, the
    monitor on the others, every thread of each under SCHED_BATCH (arc-servo run's lockstep defaults)."""
    allowed = os.sched_getaffinity(0)
    if len(allowed) < 2:
        pytest.skip('needs two CPUs')
    out = tmp_path / 'run'
    assert main(['simulate', '--scenario', 'paper', '--duration', '40', '--out', str(out), '--no-figures']) == 0
    proc = subprocess.Popen([sys.executable, '-m', 'arc_servo.cli', 'replay', str(out / 'bag'), '--mode', 'lockstep',
                             '--quiet'], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
    modules = ('arc_servo_ros.bag_player', 'arc_servo_ros.arc_controller')
    try:
        deadline = time.monotonic() + 60
        while True:                         # until every process has started its DDS threads
            assert proc.poll() is None, proc.communicate()
            try:
                seen = per_thread(proc.pid, lambda t: (frozenset(os.sched_getaffinity(t)), os.sched_getscheduler(t)),
                                  modules)
                break
            except (AssertionError, ValueError, FileNotFoundError, ProcessLookupError):
                assert time.monotonic() < deadline, 'the replay\'s processes did not come up'
                time.sleep(0.2)
    finally:
        stop_all([proc])
    loop = frozenset({min(allowed)})
    batch = os.SCHED_BATCH
    assert seen == {'bag_player': {(loop, batch)}, 'arc_controller': {(loop, batch)},
                    'monitor': {(frozenset(allowed) - loop, batch)}}
