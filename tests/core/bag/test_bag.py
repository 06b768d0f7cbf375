"""Tests of arc_servo.bag and arc_servo.contract."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from arc_servo.bag import (
    CONFIG_KEY,
    SOURCE_KEY,
    STATUS_KEY,
    VERSION_KEY,
    BagWriter,
    decode_multiarray,
    encode_clock,
    encode_float64,
    encode_multiarray,
    get_codec,
    get_store,
    make_custom_data,
    read_bag,
    read_with_mcap,
)
from arc_servo.contract import (
    MSGTYPE,
    TOPIC_CLOCK,
    TOPIC_COMMAND,
    TOPIC_DESIRED,
    TOPIC_DIAGNOSTICS,
    TOPIC_STATE,
    TOPIC_TRUTH,
    contract,
    parse_labels,
    validate_layout,
)
from arc_servo.errors import ArcServoError, BagError, ContractError

CONFIG = {'n': 2, 'p': 2, 'gains': [1.5, 2.0], 'plant': {'name': 'dc_motor'}}


def typestore_bytes(labels: tuple[str, ...], values: list[float]) -> bytes:
    """Serialize with the rosbags typestore (reference implementation)."""
    store = get_store()
    msg = store.types[MSGTYPE](
        layout=store.types['std_msgs/msg/MultiArrayLayout'](
            dim=[
                store.types['std_msgs/msg/MultiArrayDimension'](
                    label=','.join(labels),
                    size=len(labels),
                    stride=len(labels),
                ),
            ],
            data_offset=0,
        ),
        data=np.asarray(values, dtype=np.float64),
    )
    return bytes(store.serialize_cdr(msg, MSGTYPE, little_endian=True))


# Label strings of length 0..9 cover all string padding (0..3 bytes) and
# float64 alignment (0 or 4 bytes) cases; the contract's own lists follow.
LABEL_CASES: list[tuple[str, ...]] = [
    (),
    ('a',),
    ('ab',),
    ('t', 'u'),
    ('t', 'x1'),
    ('t', 'x12'),
    ('t', 'x1', 'w'),
    ('t', 'x1', 'x2'),
    ('t', 'x1', 'x23'),
    ('t', 'yd', 'yd_d'),
    *contract(3, 2).values(),
]


def write_sample(path: Path, rows: int = 50) -> dict[str, np.ndarray]:
    """Write a bag per contract(2, 2), return the values per topic."""
    topics = contract(2, 2)
    rng = np.random.default_rng(0)
    written = {}
    with BagWriter(
        path,
        topics,
        custom_data=make_custom_data(CONFIG, source='simulate'),
        include_clock=True,
    ) as writer:
        for topic, fields in topics.items():
            values = rng.normal(size=(rows, len(fields)))
            values[:, 0] = np.arange(rows) * 1e-3
            written[topic] = values
        for i in range(rows):
            writer.write_clock(i * 1_000_000, i * 1_000_000)
            for topic, values in written.items():
                row = values[i]
                writer.write(topic, i * 1_000_000, row if i % 2 else row.tolist())
    return written


def test_contract_fields() -> None:
    fields = contract(2, 2)
    assert fields[TOPIC_DESIRED] == ('t', 'yd', 'yd_d1', 'yd_d2')
    assert fields[TOPIC_STATE] == ('t', 'x1', 'x2')
    assert fields[TOPIC_COMMAND] == ('t', 'u', 't_state')
    assert fields[TOPIC_DIAGNOSTICS] == (
        't', 's', 'u_a', 'u_s1', 'u_s2', 'theta1', 'theta2', 'theta3', 'theta4', 'envelope', 'eps_eff', 'stale',
    )  # fmt: skip
    assert fields[TOPIC_TRUTH] == ('t', 'u_applied', 'w', 'd_b', 'Delta')
    assert parse_labels('t, x1,x2') == ('t', 'x1', 'x2')
    assert parse_labels('') == ()
    validate_layout(TOPIC_STATE, ('t', 'x1', 'x2'), 3, fields[TOPIC_STATE])
    with pytest.raises(ContractError, match='missing'):
        validate_layout(TOPIC_STATE, ('t', 'x1'), 2, fields[TOPIC_STATE])
    with pytest.raises(ContractError, match='size 4'):
        validate_layout(TOPIC_STATE, ('t', 'x1', 'x2'), 4, fields[TOPIC_STATE])
    with pytest.raises(ContractError):
        contract(0, 2)
    with pytest.raises(ContractError):
        parse_labels('t,,x1')
    assert issubclass(BagError, ArcServoError)
    assert issubclass(ContractError, ArcServoError)


def test_round_trip(tmp_path: Path) -> None:
    written = write_sample(tmp_path / 'bag')
    data = read_bag(tmp_path / 'bag')

    assert data.config == CONFIG
    assert json.loads(data.custom_data[CONFIG_KEY]) == CONFIG
    assert data.custom_data[SOURCE_KEY] == 'simulate'
    assert data.custom_data[VERSION_KEY]
    assert data.custom_data[STATUS_KEY] == 'complete'
    assert data.message_counts[TOPIC_CLOCK] == 50
    assert data.msgtypes[TOPIC_CLOCK] == 'rosgraph_msgs/msg/Clock'
    assert TOPIC_CLOCK not in data.topics
    assert set(data.topics) == set(contract(2, 2))
    for topic, fields in contract(2, 2).items():
        series = data[topic]
        assert series.fields == fields
        assert series.data.dtype == np.float64
        np.testing.assert_array_equal(series.data, written[topic])
        np.testing.assert_array_equal(series.log_time_ns, np.arange(50) * 1_000_000)
        assert series.log_time_ns.dtype == np.int64
        np.testing.assert_array_equal(series['t'], written[topic][:, 0])
        np.testing.assert_array_equal(series[fields[-1]], written[topic][:, -1])
    with pytest.raises(KeyError):
        data[TOPIC_STATE]['x3']

    only = read_bag(tmp_path / 'bag', topics=[TOPIC_STATE])
    assert set(only.topics) == {TOPIC_STATE}
    assert only.message_counts == data.message_counts


def test_mcap_library_decodes_every_message(tmp_path: Path) -> None:
    write_sample(tmp_path / 'bag', rows=20)
    counts = read_with_mcap(tmp_path / 'bag')
    assert counts == {**dict.fromkeys(contract(2, 2), 20), TOPIC_CLOCK: 20}


@pytest.mark.parametrize('labels', LABEL_CASES, ids=lambda x: f'len{len(",".join(x))}')
def test_encode_matches_typestore(labels: tuple[str, ...]) -> None:
    values = [float(i) + 0.25 for i in range(len(labels))]
    raw = encode_multiarray(labels, values)
    assert raw == typestore_bytes(labels, values)
    assert encode_multiarray(labels, np.asarray(values)) == raw
    decoded_labels, decoded = decode_multiarray(raw)
    assert decoded_labels == labels
    np.testing.assert_array_equal(decoded, values)
    store = get_store()
    assert list(store.deserialize_cdr(raw, MSGTYPE).data) == values  # type: ignore[attr-defined]


def test_clock_matches_typestore() -> None:
    store = get_store()
    clock = store.types['rosgraph_msgs/msg/Clock'](
        clock=store.types['builtin_interfaces/msg/Time'](sec=12, nanosec=345_000_678),
    )
    reference = bytes(store.serialize_cdr(clock, 'rosgraph_msgs/msg/Clock', little_endian=True))
    assert encode_clock(12_345_000_678) == reference


def test_float64_matches_typestore() -> None:
    store = get_store()
    for value in (0.0, 1.5, -2.25e-300, math.inf):
        reference = bytes(store.serialize_cdr(store.types['std_msgs/msg/Float64'](data=value), 'std_msgs/msg/Float64',
                                              little_endian=True))
        assert encode_float64(value) == reference


def test_raw_messages_with_padding_garbage(tmp_path: Path) -> None:
    """Bytes as received from rclpy (garbage padding) are stored and decoded."""
    labels = ('t', 'x1', 'x23')  # 3 bytes string padding and 4 bytes float alignment
    codec = get_codec(labels)
    pad = np.setdiff1d(np.arange(len(codec.prefix)), codec.check)
    assert len(pad) == 7
    raws = []
    for i in range(10):
        raw = bytearray(encode_multiarray(labels, [i * 0.1, -float(i), 2.0]))
        for j in pad:
            raw[j] = (i * 7 + int(j)) % 256 or 1
        raws.append(bytes(raw))
    assert all(raw[: len(codec.prefix)] != codec.prefix for raw in raws)
    fast = codec.decode_many(raws)
    assert fast is not None
    np.testing.assert_array_equal(fast[:, 1], -np.arange(10.0))
    with BagWriter(tmp_path / 'bag', {}) as writer:
        writer.add_topic('/raw', MSGTYPE)
        writer.add_topic('/text', 'std_msgs/msg/String')
        for i, raw in enumerate(raws):
            writer.write_raw('/raw', 1000 + i, raw)
        store = get_store()
        text = store.serialize_cdr(store.types['std_msgs/msg/String'](data='hi'), 'std_msgs/msg/String')
        writer.write_raw('/text', 5, text)
    data = read_bag(tmp_path / 'bag')
    series = data['/raw']
    assert series.fields == labels
    np.testing.assert_array_equal(series['x1'], -np.arange(10.0))
    np.testing.assert_array_equal(series['x23'], np.full(10, 2.0))
    np.testing.assert_array_equal(series.log_time_ns, 1000 + np.arange(10))
    assert data.message_counts == {'/raw': 10, '/text': 1}
    assert '/text' not in data.topics
    assert data.config is None
    assert read_with_mcap(tmp_path / 'bag') == {'/raw': 10, '/text': 1}


def test_wrong_length_raises_contract_error(tmp_path: Path) -> None:
    with BagWriter(tmp_path / 'bag', contract(2, 2)) as writer:
        with pytest.raises(ContractError, match='3 values expected'):
            writer.write(TOPIC_STATE, 0, [0.0, 1.0])
        with pytest.raises(ContractError, match='3 values expected'):
            writer.write(TOPIC_STATE, 0, np.zeros(4))
        with pytest.raises(ContractError):
            writer.write(TOPIC_STATE, 0, [0.0, 1.0, 'x'])  # type: ignore[list-item]
        with pytest.raises(BagError, match='Unknown topic'):
            writer.write('/nope', 0, [0.0])
        with pytest.raises(BagError, match='/clock'):
            writer.write_clock(0, 0)
        writer.write(TOPIC_STATE, 0, [0.0, 1.0, 2.0])
    assert read_bag(tmp_path / 'bag').message_counts[TOPIC_STATE] == 1
    with pytest.raises(ContractError):
        encode_multiarray(('t', 'x,1'), [0.0, 1.0])


def test_existing_path_raises_bag_error(tmp_path: Path) -> None:
    with pytest.raises(BagError, match='exists'):
        BagWriter(tmp_path, contract(2, 2))
    writer = BagWriter(tmp_path / 'bag', contract(2, 2))
    (tmp_path / 'bag').mkdir()  # created after the check, before open()
    with pytest.raises(BagError, match='exists'):
        writer.open()


def test_read_non_bag_raises_bag_error(tmp_path: Path) -> None:
    with pytest.raises(BagError, match='does not exist'):
        read_bag(tmp_path / 'missing')
    with pytest.raises(BagError, match='no metadata.yaml'):
        read_bag(tmp_path)
    (tmp_path / 'notes.txt').write_text('hello')
    with pytest.raises(BagError):
        read_bag(tmp_path / 'notes.txt')
    (tmp_path / 'fake').mkdir()
    (tmp_path / 'fake' / 'metadata.yaml').write_text('hello: [1, 2\n')
    with pytest.raises(BagError):
        read_bag(tmp_path / 'fake')
    with pytest.raises(BagError, match='No .mcap'):
        read_with_mcap(tmp_path / 'fake')


def test_exception_in_context_still_finalizes(tmp_path: Path) -> None:
    with pytest.raises(RuntimeError), BagWriter(tmp_path / 'bag', contract(1, 0)) as writer:
        writer.write(TOPIC_STATE, 1, [0.0, 1.0])
        raise RuntimeError('boom')
    data = read_bag(tmp_path / 'bag')
    assert data.custom_data[STATUS_KEY].startswith('aborted: RuntimeError')
    assert len(data[TOPIC_STATE]) == 1


KILL_SCRIPT = textwrap.dedent(
    """
    import os, signal, sys
    from arc_servo.bag import BagWriter
    from arc_servo.contract import contract
    writer = BagWriter(sys.argv[1], contract(2, 2), include_clock=True)
    writer.open()
    for i in range(300):
        writer.write('/servo/state', i, [i, 1.0, 2.0])
        writer.write_clock(i, i)
    writer.flush()
    for i in range(300, 400):
        writer.write('/servo/state', i, [i, 1.0, 2.0])
    os.kill(os.getpid(), signal.SIGKILL)
    """
)


def test_flush_survives_sigkill(tmp_path: Path) -> None:
    env = {**os.environ, 'PYTHONPATH': os.pathsep.join(sys.path)}
    proc = subprocess.run(
        [sys.executable, '-c', KILL_SCRIPT, str(tmp_path / 'bag')],
        env=env,
        check=False,
        capture_output=True,
        timeout=60,
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()
    with pytest.raises(BagError, match='not closed'):
        read_bag(tmp_path / 'bag')
    with pytest.raises(BagError, match='allow_truncated'):
        read_with_mcap(tmp_path / 'bag')
    counts = read_with_mcap(tmp_path / 'bag', allow_truncated=True)
    assert counts == {TOPIC_STATE: 300, TOPIC_CLOCK: 300}
