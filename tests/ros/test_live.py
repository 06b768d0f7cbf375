"""``arc-servo run --live`` / ``replay --live``: the Foxglove view of a run, seen by a client of the protocol.

The client speaks the Foxglove WebSocket protocol itself (subprotocol ``foxglove.sdk.v1``):
serverInfo, advertise, subscribe, then binary message-data frames (opcode 1, subscription
id u32, log time u64, payload). Every wait is bounded.
"""

from __future__ import annotations

import asyncio
import json
import os
import socket
import struct
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pytest
from mcap.reader import make_reader
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake
from websockets.typing import Subprotocol

from arc_servo.bag import read_bag
from arc_servo.contract import MSGTYPE, PLANT_TIMING_FIELDS, contract, desired_fields
from arc_servo.model.trajectory import SumOfSines
from arc_servo.shm import clean_shm
from arc_servo_ros.live import LAYOUT_FILE, LiveFeed, channel_fields, layout_text, parse_address
from arc_servo_ros.params import DEFAULT_HOST, DEFAULT_PORT, DEFAULT_RATE

from .graph_procs import command_lines

pytestmark = [pytest.mark.ros, pytest.mark.slow]

SUBPROTOCOL = Subprotocol('foxglove.sdk.v1')
MESSAGE_DATA = 1
FRAME = struct.Struct('<BIQ')          # opcode, subscription id, log time (ns)
LIMIT = 120.0                          # wall seconds any one run or replay may take here
ESTIMATES = 4                          # the paper scenario: p = 2


@dataclass
class Seen:
    """What the client got."""

    info: dict[str, Any] | None = None
    channels: dict[str, dict[str, Any]] = field(default_factory=dict)       # topic -> advertised channel
    messages: dict[str, list[tuple[int, dict[str, Any]]]] = field(default_factory=dict)   # topic -> (log time, msg)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return int(s.getsockname()[1])


async def _watch(port: int, alive: Callable[[], bool], limit: float) -> Seen:
    """Connect (retrying while the server comes up), subscribe to every channel, collect until it closes."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + limit
    seen = Seen()
    while True:
        try:
            ws = await connect(f'ws://127.0.0.1:{port}', subprotocols=[SUBPROTOCOL], open_timeout=2.0,
                               close_timeout=2.0, max_size=None)
            break
        except (OSError, InvalidHandshake, TimeoutError):
            if not alive() or loop.time() > deadline:
                return seen
            await asyncio.sleep(0.1)
    assert ws.subprotocol == SUBPROTOCOL
    topics: dict[int, str] = {}            # subscription id -> topic
    async with ws:
        while (left := deadline - loop.time()) > 0:
            try:
                frame = await asyncio.wait_for(ws.recv(), left)
            except (ConnectionClosed, TimeoutError):
                break
            if isinstance(frame, str):
                op = json.loads(frame)
                if op['op'] == 'serverInfo':
                    seen.info = op
                elif op['op'] == 'advertise':
                    subs = []
                    for ch in op['channels']:
                        seen.channels[ch['topic']] = ch
                        topics[len(topics) + 1] = ch['topic']
                        subs.append({'id': len(topics), 'channelId': ch['id']})
                    await ws.send(json.dumps({'op': 'subscribe', 'subscriptions': subs}))
            else:
                opcode, sub, log_time = FRAME.unpack_from(frame)
                if opcode == MESSAGE_DATA:
                    seen.messages.setdefault(topics[sub], []).append((log_time, json.loads(frame[FRAME.size:])))
    return seen


def _watched(cmd: list[str]) -> tuple[subprocess.CompletedProcess[str], Seen]:
    """Run an ``arc-servo`` command with ``--live`` on a free port and watch it."""
    port = _free_port()
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    full = [sys.executable, '-m', 'arc_servo.cli', *cmd, '--live', f'127.0.0.1:{port}']
    proc = subprocess.Popen(full, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        seen = asyncio.run(_watch(port, lambda: proc.poll() is None, LIMIT))
        out, err = proc.communicate(timeout=LIMIT)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return subprocess.CompletedProcess(full, proc.returncode, out, err), seen


def _by_t(series: Any, name: str) -> dict[float, float]:
    return dict(zip(series['t'].tolist(), series[name].tolist(), strict=True))


def _rate(msgs: list[tuple[int, dict[str, Any]]]) -> float:
    times = np.array([lt for lt, _ in msgs], float) * 1e-9
    return (len(times) - 1) / (times[-1] - times[0])


def _check_against_bag(seen: Seen, bag: Path, rate: float, timing: bool) -> None:
    fields = channel_fields(ESTIMATES)
    assert set(seen.channels) == set(fields)
    for ch in seen.channels.values():
        assert ch['encoding'] == 'json' and ch['schemaEncoding'] == 'jsonschema'
        assert set(json.loads(ch['schema'])['properties']) == set(fields[ch['topic']])
    assert seen.info is not None and seen.info['name'] == 'arc-servo'
    # /servo/plant/timing: realtime only
    assert set(seen.messages) == set(fields) - (set() if timing else {'/live/timing'}), seen.messages.keys()
    for topic, msgs in seen.messages.items():
        assert len(msgs) > 10, topic
        # one message per poll: about the decimated rate (fewer when a poll found nothing new)
        assert 0.5 * rate <= _rate(msgs) <= 1.2 * rate, (topic, _rate(msgs), len(msgs))
        assert np.all(np.diff([m['t'] for _, m in msgs]) > 0), topic
    data = read_bag(bag)
    x1 = _by_t(data['/servo/state'], 'x1')
    desired = data['/servo/desired'].sorted_by('t')      # recorded in arrival order
    for _, m in seen.messages['/live/tracking']:
        assert m['y'] == x1[m['t']]                    # the very sample the bag holds
        assert m['y_d'] == pytest.approx(np.interp(m['t'], desired['t'], desired['yd']), rel=1e-9, abs=1e-12)
        assert m['e'] == pytest.approx(m['y'] - m['y_d'], rel=1e-12, abs=1e-15)
    u = _by_t(data['/servo/command'], 'u')
    assert all(m['u'] == u[m['t']] for _, m in seen.messages['/live/command'])
    diag = data['/servo/controller/diagnostics']
    s, env, theta1 = _by_t(diag, 's'), _by_t(diag, 'envelope'), _by_t(diag, 'theta1')
    for _, m in seen.messages['/live/controller']:
        assert m['s'] == s[m['t']] and m['theta1'] == theta1[m['t']]
        assert m['envelope'] == env[m['t']] and m['envelope_neg'] == -env[m['t']]
        assert ('eps_eff' in m) == ('eps_eff' in diag.fields)      # read by name: either layout
    w = _by_t(data['/servo/plant/truth'], 'w')
    assert all(m['w'] == w[m['t']] for _, m in seen.messages['/live/truth'])
    if timing:
        late = _by_t(data['/servo/plant/timing'], 'late_total')
        cycles = [m for _, m in seen.messages['/live/timing']]
        assert all(m['late_total'] == late[m['t']] and 0.0 <= m['on_time'] <= 1.0 for m in cycles)
        assert np.all(np.diff([m['missed'] for m in cycles]) >= 0)
    # the recorder hosts the view of a run: no reader of its own on the loop's topics
    log = (bag / 'logs' / 'recorder.log').read_text()
    assert 'Foxglove WebSocket server on ws://127.0.0.1:' in log and 'live view closed' in log
    assert not (bag / 'logs' / 'live.log').exists()


def _live_processes() -> set[str]:
    return set(command_lines('arc_servo_ros.live').values())


@pytest.mark.parametrize(('mode', 'rate'), [('realtime', None), ('lockstep', 20.0)])
def test_live_run_matches_its_bag(tmp_path: Path, mode: str, rate: float | None) -> None:
    before = _live_processes()
    bag = tmp_path / 'bag'
    cmd = ['run', '--mode', mode, '--duration', '3', '--bag', str(bag), '--quiet', '--no-figures',
           *(['--live-rate', f'{rate:g}'] if rate is not None else [])]
    proc, seen = _watched(cmd)
    assert proc.returncode == 0, proc.stderr + proc.stdout
    _check_against_bag(seen, bag, DEFAULT_RATE if rate is None else rate, timing=mode == 'realtime')
    assert _live_processes() <= before
    assert clean_shm().removed == 0


def test_bag_schemas_are_ones_foxglove_decodes(tmp_path: Path) -> None:
    """The layout's bag half needs ros2msg schemas with the whole definition (cdr messages)."""
    bag = _record_lockstep(tmp_path, 0.5)
    (mcap_file,) = bag.glob('*.mcap')
    with mcap_file.open('rb') as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    schemas = {s.name: s for s in summary.schemas.values()}
    assert all(s.encoding == 'ros2msg' for s in schemas.values())
    text = schemas[MSGTYPE].data.decode()
    assert text.startswith('std_msgs/MultiArrayLayout layout\nfloat64[] data\n')
    assert 'MSG: std_msgs/MultiArrayDimension\nstring label\nuint32 size\nuint32 stride' in text
    assert {c.message_encoding for c in summary.channels.values()} == {'cdr'}


def test_live_replay(tmp_path: Path) -> None:
    """``arc-servo replay BAG --live``: the replayed states, the new controller's commands."""
    bag = _record_lockstep(tmp_path, 2.0)
    proc, seen = _watched(['replay', str(bag), '--quiet'])
    assert proc.returncode == 0, proc.stderr + proc.stdout
    x1 = _by_t(read_bag(bag)['/servo/state'], 'x1')
    tracking = seen.messages['/live/tracking']
    assert len(tracking) > 20 and all(m['y'] == x1[m['t']] for _, m in tracking)
    assert len(seen.messages['/live/command']) > 20
    assert 0.5 * DEFAULT_RATE <= _rate(tracking) <= 1.2 * DEFAULT_RATE
    refused = _cli('replay', str(bag), '--mode', 'lockstep', '--quiet', '--live', f'127.0.0.1:{_free_port()}')
    assert refused.returncode == 2 and 'realtime replay' in refused.stderr, refused.stderr


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, '-m', 'arc_servo.cli', *args], capture_output=True, text=True,
                          timeout=LIMIT)


def _record_lockstep(tmp_path: Path, duration: float) -> Path:
    """tmp_path/bag, recorded by a lockstep ``arc-servo run`` without the live view."""
    bag = tmp_path / 'bag'
    rec = _cli('run', '--mode', 'lockstep', '--duration', f'{duration:g}', '--bag', str(bag), '--quiet',
               '--no-figures')
    assert rec.returncode == 0, rec.stderr
    return bag


def test_live_usage_errors(tmp_path: Path) -> None:
    """Exit 2 before anything starts: a rate without --live, a bad address, a taken port."""
    bag = str(tmp_path / 'bag')
    proc = _cli('run', '--bag', bag, '--quiet', '--live-rate', '10')
    assert proc.returncode == 2 and '--live-rate needs --live' in proc.stderr
    proc = _cli('run', '--bag', bag, '--quiet', '--live', 'localhost')
    assert proc.returncode == 2 and 'expected [HOST:]PORT' in proc.stderr
    proc = _cli('run', '--bag', bag, '--quiet', '--live', '8765', '--live-rate', '-1')
    assert proc.returncode == 2 and '--live-rate must be in' in proc.stderr
    with socket.socket() as taken:
        taken.bind(('127.0.0.1', 0))
        taken.listen()
        port = taken.getsockname()[1]
        t0 = time.monotonic()
        proc = _cli('run', '--bag', bag, '--quiet', '--live', f'127.0.0.1:{port}')
    assert proc.returncode == 2 and 'cannot listen on 127.0.0.1' in proc.stderr, proc.stderr
    assert time.monotonic() - t0 < 30 and not Path(bag).exists()


def test_parse_address() -> None:
    assert parse_address('') == (DEFAULT_HOST, DEFAULT_PORT)
    assert parse_address('9000') == (DEFAULT_HOST, 9000)
    assert parse_address('0.0.0.0:9001') == ('0.0.0.0', 9001)
    assert parse_address('[::1]:9002') == ('::1', 9002)
    for bad in ('host', ':', 'x:0', 'x:70000', 'x:-1', ':80'):
        with pytest.raises(ValueError, match=r'\[HOST:\]PORT'):
            parse_address(bad)


def test_layout_file_is_current_and_names_real_fields() -> None:
    """The checked-in layout is the generated one; each path names a live field or a bag field."""
    assert LAYOUT_FILE.read_text(encoding='utf-8') == layout_text()
    layout = json.loads(layout_text())
    fields = channel_fields(ESTIMATES)
    bag_fields = {**contract(2, 2), '/servo/plant/timing': PLANT_TIMING_FIELDS}
    paths = [p['value'] for cfg in layout['configById'].values() for p in cfg['paths']]
    assert len(paths) > 20
    for path in paths:
        topic, _, rest = path.partition('.')
        if topic.startswith('/live/'):
            assert rest in fields[topic], path
        else:
            index = int(rest.removeprefix('data[').split(']')[0])
            assert index < len(bag_fields[topic]), path
    # the mosaic names exactly the panels it configures
    def leaves(node: Any) -> list[str]:
        return [node] if isinstance(node, str) else leaves(node['first']) + leaves(node['second'])
    assert sorted(leaves(layout['layout'])) == sorted(layout['configById'])


def test_feed_keeps_the_reference_before_anyone_watches() -> None:
    """A viewer who subscribes mid-run gets states whose reference came before it did: the
    exact y_d, not an extrapolation from the first sample taken once it watched."""
    feed = LiveFeed('127.0.0.1', 0, 50.0, 0.001, ESTIMATES)
    try:
        assert feed.wanted() == {'/servo/desired'}            # nobody watches: the reference only
        traj = SumOfSines((0.5, 0.5), (1.0, 2.7), (0.0, 0.0))
        feed.feed({'/servo/desired': [(dict(zip(desired_fields(2), (t, *traj.derivatives(t, 2)),
                                                strict=True)), 0) for t in (i * 0.001 for i in range(300))]})
        _, _, msg = feed._tracking({'t': 0.0, 'x1': 0.25}, 0)
        assert msg['y_d'] == 0.0 and msg['e'] == 0.25       # the sample at t = 0 itself
        _, _, msg = feed._tracking({'t': 0.0505, 'x1': 0.0}, 0)
        y0, y1 = traj.derivatives(0.050, 2)[0], traj.derivatives(0.051, 2)[0]
        assert msg['y_d'] == pytest.approx(0.5 * (y0 + y1), rel=1e-12)    # between two samples
    finally:
        feed.close()


def test_feed_picks_one_sample_per_output_period_of_receive_time() -> None:
    """The recorder feeds the view what each 50 ms poll took: 50 Hz of it, by receive time."""
    feed = LiveFeed('127.0.0.1', 0, 50.0, 0.001, ESTIMATES)
    try:
        ms = 1_000_000
        first = feed.pick('/servo/state', [(i, i * ms) for i in range(50)])          # one poll
        assert [i for i, _ in first] == [0, 20, 40]
        again = feed.pick('/servo/state', [(i, i * ms) for i in range(50, 100)])    # the next poll goes on
        assert [i for i, _ in again] == [60, 80]
        late = feed.pick('/servo/state', [(100, 100 * ms + 3 * ms), (101, 101 * ms + 3 * ms)])
        assert [i for i, _ in late] == [100]
        whole = [(i, i * ms) for i in range(50)]
        assert feed.pick('/servo/desired', whole) == whole                  # the reference: every sample
        assert feed.pick('/servo/plant/timing', whole) == whole             # (summarised per period)
    finally:
        feed.close()
    every = LiveFeed('127.0.0.1', 0, 0.0, 0.001, ESTIMATES)
    try:
        assert every.pick('/servo/state', whole) == whole                   # rate 0: every sample
    finally:
        every.close()
