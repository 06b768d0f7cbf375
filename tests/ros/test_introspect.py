"""/diagnostics of a running graph, and the ros2-CLI-like commands against it.

One realtime run on a private domain with an injected plant stall (300 ms every 2 s); while
it runs, `arc-servo topic | node | param` ask it what `ros2 topic | node | param` would; after
it, the bag's /diagnostics must show the stall as WARN/ERROR windows of plant_sim, in
metrics.json and in `arc-servo analyze`.
"""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import time
from types import SimpleNamespace
from typing import Callable, Iterator

import pytest
import yaml

from arc_servo.bag import read_bag, read_messages
from arc_servo.contract import TOPIC_ROS_DIAGNOSTICS
from arc_servo.scenario import load_scenario
from arc_servo_ros import introspect
from arc_servo_ros.supervisor import fresh_domain_id

from .graph_procs import raised_divergence_limits

DURATION = 60.0


def _cli(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    # listings spin the CLI's default 3 s: a participant that started earlier is heard from at its
    # next periodic announcement (every 3 s); with 2 s, three `node list` in a row missed the
    # recorder in a CI run
    return subprocess.run([sys.executable, '-m', 'arc_servo.cli', *args], capture_output=True, text=True,
                          timeout=timeout, env=dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST'))


@pytest.fixture(scope='module')
def running(tmp_path_factory: pytest.TempPathFactory):
    # The stalls are this test's own doing, its subject the tools and /diagnostics: the
    # divergence limits are ten times the derived ones (on a VM 5x slower than usual, twice in
    # a row u stayed beyond its limit for over 0.25 s at t = 22-32 s, and the run exited 3).
    domain = fresh_domain_id()
    bag = tmp_path_factory.mktemp('introspect') / 'bag'
    proc = subprocess.Popen([sys.executable, '-m', 'arc_servo.cli', 'run', '--mode', 'realtime', '--duration',
                             str(DURATION), '--domain-id', str(domain), '--bag', str(bag), '--quiet', '--no-figures',
                             '--param', 'plant_sim.inject.stall_period=2.0',
                             '--param', 'plant_sim.inject.stall_duration=0.3', *raised_divergence_limits()],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST'))
    deadline = time.monotonic() + 30
    while not (bag / 'metadata.yaml').exists() and not list(bag.glob('*.mcap')) and time.monotonic() < deadline:
        time.sleep(0.2)          # the recorder has opened the bag: the graph is being discovered
    yield str(domain), bag, proc
    if proc.poll() is None:
        proc.kill()
        proc.wait(30)


def test_topic_node_param_on_a_running_graph(running) -> None:
    domain, _, _ = running
    for _ in range(3):          # discovery of a new participant takes 2-3 s here now and then
        topics = _cli('topic', 'list', '-t', '--domain-id', domain)
        assert topics.returncode == 0, topics.stderr
        if '/servo/state' in topics.stdout:
            break
    assert '/servo/state [std_msgs/msg/Float64MultiArray]' in topics.stdout.splitlines()
    assert '/diagnostics [diagnostic_msgs/msg/DiagnosticArray]' in topics.stdout.splitlines()
    graph = {'/plant_sim', '/arc_controller', '/trajectory', '/recorder'}
    for _ in range(3):          # each call is a new participant: it may discover part of the graph
        nodes = _cli('node', 'list', '--domain-id', domain).stdout.split()
        if graph <= set(nodes):
            break
    assert graph <= set(nodes)
    assert not any(n.startswith('/_') for n in nodes)                 # the tool's own node is hidden
    hz = _cli('topic', 'hz', '/servo/state', '--duration', '2.5', '--domain-id', domain)
    assert hz.returncode == 0, hz.stderr
    rates = [float(line.split()[-1]) for line in hz.stdout.splitlines() if line.startswith('average rate:')]
    assert rates and 300 < rates[-1] < 1100            # 1 kHz, less the injected stalls
    echo = _cli('topic', 'echo', '/servo/command', '--once', '--timeout', '10', '--domain-id', domain)
    assert echo.returncode == 0, echo.stderr
    msg = next(yaml.safe_load_all(echo.stdout))
    assert msg['layout']['dim'][0]['label'] == 't,u,t_state' and len(msg['data']) == 3
    field = _cli('topic', 'echo', '/servo/command', '--once', '--timeout', '10', '--field', 'layout.dim',
                 '--domain-id', domain)
    assert field.returncode == 0, field.stderr
    assert next(yaml.safe_load_all(field.stdout))[0]['size'] == 3
    k_s1 = load_scenario('paper').controller.k_s1
    get = _cli('param', 'get', 'arc_controller', 'controller.k_s1', '--domain-id', domain)
    assert get.returncode == 0 and get.stdout.strip() == f'Double value is: {float(k_s1)}', get.stdout + get.stderr
    # a parameter the node reads at start-up only is refused, not reported as set
    ro = _cli('param', 'set', 'arc_controller', 'controller.k_s1', '3.0', '--domain-id', domain)
    assert ro.returncode == 1 and 'read-only' in ro.stderr and 'Traceback' not in ro.stderr, ro.stderr
    live = _cli('param', 'set', 'plant_sim', 'diagnostics.on_time_warn', '0.9', '--domain-id', domain)
    assert live.returncode == 0 and live.stdout.strip() == 'Set parameter successful', live.stderr
    after = _cli('param', 'get', 'plant_sim', 'diagnostics.on_time_warn', '--domain-id', domain)
    assert after.stdout.strip() == 'Double value is: 0.9'
    dump = _cli('param', 'dump', 'trajectory', '--domain-id', domain)
    params = yaml.safe_load(dump.stdout)['/trajectory']['ros__parameters']
    assert params['mode'] == 'realtime' and params['duration'] == DURATION
    missing = _cli('param', 'get', 'no_such_node', 'x', '--domain-id', domain, '--wait', '0.5', timeout=90)
    assert missing.returncode == 1 and 'Traceback' not in missing.stderr
    assert missing.stderr.strip().endswith("node '/no_such_node' not found (no /no_such_node/get_parameters "
                                           "service within 0.5 s)"), missing.stderr


def _late_stream(silence: float, count: int) -> Callable[..., Iterator[tuple[bytes, int]]]:
    """A stand-in for ``introspect._messages``: nothing for ``silence`` s (the writer has not
    matched the reader yet), then ``count`` messages 1 ms apart, each asking ``stop()`` first."""
    def messages(_s: object, _topic: str, stop: Callable[[], bool]) -> Iterator[tuple[bytes, int]]:
        end = time.monotonic() + silence
        while time.monotonic() < end:
            if stop():
                return
            time.sleep(0.01)
        for _ in range(count):
            if stop():
                return
            time.sleep(0.001)
            yield b'', time.time_ns()
    return messages


def test_topic_hz_counts_its_duration_from_the_first_message(monkeypatch: pytest.MonkeyPatch) -> None:
    """A publisher known before its writer matches the reader: the clock starts at the first
    message, which is waited for up to the session's ``wait`` (then a one-line error)."""
    session = SimpleNamespace(wait=2.0)
    monkeypatch.setattr(introspect, '_messages', _late_stream(0.6, 100_000))
    out = io.StringIO()
    t0 = time.monotonic()
    rate = introspect.topic_hz(session, '/x', duration=1.2, out=out)
    took = time.monotonic() - t0
    assert rate is not None and 200 < rate < 1100 and out.getvalue().count('average rate:') == 1
    assert 1.8 <= took < 3.0                         # 0.6 s of silence, then 1.2 s of messages
    monkeypatch.setattr(introspect, '_messages', _late_stream(10.0, 0))
    t0 = time.monotonic()
    with pytest.raises(introspect.IntrospectionError, match='^no message on /x within 2 s$'):
        introspect.topic_hz(session, '/x', duration=1.2, out=out)
    assert 2.0 <= time.monotonic() - t0 < 3.0


def test_diagnostics_report_the_injected_stalls(running) -> None:
    _, bag, proc = running
    out, err = proc.communicate(timeout=DURATION + 90)
    assert proc.returncode == 0, err + out
    msgs = read_messages(bag, TOPIC_ROS_DIAGNOSTICS)
    by_node: dict[str, list[int]] = {}
    for _, array in msgs:
        for st in array.status:
            by_node.setdefault(st.name, []).append(int(st.level))        # rosbags decodes a byte as int
            values = {kv.key: kv.value for kv in st.values}
            assert {'rate_hz', 'on_time', 'missed_cycles', 'watchdog_trips', 'outside_envelope'} <= set(values)
    assert {'plant_sim: loop', 'arc_controller: loop'} <= set(by_node)
    assert len(by_node['plant_sim: loop']) >= DURATION - 3               # about 1 Hz
    # a 300 ms stall every 2 s: windows with 300 missed deadlines, 700 cycles (< 0.9 x 1 kHz)
    assert max(by_node['plant_sim: loop']) == 2                          # ERROR
    assert 'eps_eff' in {kv.key for _, a in msgs for st in a.status for kv in st.values}
    metrics = json.loads((bag / 'metrics.json').read_text())
    assert metrics['diagnostics']['worst'] == 'ERROR'
    assert metrics['diagnostics']['statuses']['plant_sim: loop']['worst'] == 'ERROR'
    assert '/diagnostics: worst level ERROR' in out
    assert read_bag(bag).message_counts[TOPIC_ROS_DIAGNOSTICS] == len(msgs)
    analyze = _cli('analyze', str(bag), '--no-figures', '--out', str(bag.parent / 'analyzed'))
    assert analyze.returncode == 0 and '/diagnostics: worst level ERROR' in analyze.stdout, analyze.stderr
