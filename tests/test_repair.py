"""Repair of bags whose writer was killed: ROS-free (snapshots, truncation) and end-to-end."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from arc_servo.bag import (CONFIG_KEY, SIDECAR_FILE, STATUS_KEY, BagWriter, make_custom_data, read_bag,
                           read_with_mcap)
from arc_servo.cli import main
from arc_servo.contract import TOPIC_CLOCK, TOPIC_COMMAND, TOPIC_STATE, contract
from arc_servo.errors import BagError
from arc_servo.bag.repair import DAMAGED_SUFFIX, REPAIR_KEY, bag_info, repair_bag

CONFIG = {'run': {'duration': 1.0}, 'controller': {'period': 0.001}}


def _open_writer(path: Path) -> BagWriter:
    writer = BagWriter(path, contract(2, 2), custom_data=make_custom_data(CONFIG, source='test'),
                       include_clock=True)
    writer.open()
    return writer


def _write(writer: BagWriter, start: int, stop: int) -> None:
    for i in range(start, stop):
        writer.write(TOPIC_STATE, i * 1000, [i * 1e-3, 1.0, 2.0])
        writer.write(TOPIC_COMMAND, i * 1000 + 1, [i * 1e-3, 0.5, i * 1e-3])
        writer.write_clock(i * 1000, i * 1000)


def _snapshot(src: Path, dst: Path) -> None:
    """What a SIGKILL leaves: the folder's files as they are on disk now."""
    shutil.copytree(src, dst)


def _check_readable(bag: Path) -> dict[str, int]:
    """Both libraries read the repaired bag and agree; returns the counts of the non-empty topics."""
    data = read_bag(bag)
    counts = {k: v for k, v in data.message_counts.items() if v}
    assert read_with_mcap(bag) == counts
    assert (bag / 'metadata.yaml').is_file()
    return counts


def test_repair_snapshot_of_open_writer(tmp_path: Path) -> None:
    """Copied while open after a flush: every flushed message comes back, custom_data too."""
    writer = _open_writer(tmp_path / 'bag')
    flushed = {TOPIC_STATE: 0, TOPIC_COMMAND: 0, TOPIC_CLOCK: 0}
    for k in range(4):
        _write(writer, k * 300, (k + 1) * 300)
        writer.flush()
        for topic in flushed:
            flushed[topic] += 300
    _write(writer, 1200, 1250)            # not flushed: lost by the kill
    killed = tmp_path / 'killed'
    _snapshot(tmp_path / 'bag', killed)
    writer.close()
    assert not (killed / 'metadata.yaml').exists()
    info = bag_info(killed)
    assert not info.ok and info.custom_data_from == 'sidecar'
    assert {k: v.count for k, v in info.topics.items() if v.count} == flushed

    report = repair_bag(killed)
    assert report.damaged and not report.metadata_present
    assert report.messages == flushed
    assert report.start_ns == 0 and report.end_ns == 1199 * 1000 + 1
    assert [p.name for p in report.kept] == [f'bag.mcap{DAMAGED_SUFFIX}']
    assert _check_readable(killed) == flushed
    data = read_bag(killed)
    assert data.config == CONFIG
    assert data.custom_data[STATUS_KEY] == 'repaired'
    assert REPAIR_KEY in data.custom_data
    np.testing.assert_array_equal(data[TOPIC_STATE]['t'], np.arange(1200) * 1e-3)
    assert bag_info(killed).ok

    # analyze works on the repaired bag alone: the configuration survived the kill
    complete = read_bag(tmp_path / 'bag')
    assert complete.config == data.config


def test_undamaged_bag_unchanged(tmp_path: Path) -> None:
    writer = _open_writer(tmp_path / 'bag')
    _write(writer, 0, 100)
    writer.close()
    before = {p.name: p.read_bytes() for p in (tmp_path / 'bag').iterdir()}
    report = repair_bag(tmp_path / 'bag')
    assert not report.damaged and report.out is None
    assert 'not damaged' in report.lines()[0]
    assert {p.name: p.read_bytes() for p in (tmp_path / 'bag').iterdir()} == before
    assert bag_info(tmp_path / 'bag').ok


def _chunk_layout(closed: Path) -> list[tuple[int, int, int]]:
    """(start, end, messages) of every chunk of a closed MCAP file, from its summary."""
    from mcap.reader import make_reader
    from mcap.records import Chunk, Message
    from mcap.stream_reader import StreamReader, breakup_chunk

    with closed.open('rb') as fh:
        indexes = make_reader(fh).get_summary().chunk_indexes  # type: ignore[union-attr]
    with closed.open('rb') as fh:
        chunks = [r for r in StreamReader(fh, emit_chunks=True).records if isinstance(r, Chunk)]
    assert len(chunks) == len(indexes)
    return [(ix.chunk_start_offset, ix.chunk_start_offset + ix.chunk_length,
             sum(isinstance(r, Message) for r in breakup_chunk(ch))) for ix, ch in zip(indexes, chunks)]


def test_repair_truncated_at_many_offsets(tmp_path: Path) -> None:
    """Cut anywhere: complete chunks always come back, a cut chunk in part, in order, readable."""
    writer = _open_writer(tmp_path / 'bag')
    for k in range(5):
        _write(writer, k * 200, (k + 1) * 200)
        writer.flush()
    killed = tmp_path / 'snap'
    _snapshot(tmp_path / 'bag', killed)
    writer.close()
    full = (tmp_path / 'bag' / 'bag.mcap').read_bytes()
    snap = (killed / 'bag.mcap').read_bytes()
    assert full.startswith(snap)              # the writer only appends
    layout = [c for c in _chunk_layout(tmp_path / 'bag' / 'bag.mcap') if c[1] <= len(snap)]
    reference = read_bag(tmp_path / 'bag')
    cuts = {len(snap), 40}
    for start, end, _ in layout:
        cuts |= {start, start + 5, start + 60, (start + end) // 2, end - 1, end}
    previous = -1
    for cut in sorted(cuts):
        case = tmp_path / f'cut_{cut}'
        case.mkdir()
        shutil.copy(killed / SIDECAR_FILE, case / SIDECAR_FILE)
        (case / 'bag.mcap').write_bytes(snap[:cut])
        low = sum(n for _, end, n in layout if end <= cut)
        high = low + sum(n for start, end, n in layout if start < cut < end)
        report = repair_bag(case, out=tmp_path / f'out_{cut}')
        total = sum(report.messages.values())
        assert low <= total <= high, (cut, low, total, high)
        assert total >= previous                      # more bytes never recover less
        previous = total
        assert 0 <= report.lost_bytes <= cut
        assert (case / 'bag.mcap').read_bytes() == snap[:cut]     # --out leaves the original alone
        out = tmp_path / f'out_{cut}'
        counts = _check_readable(out)
        data = read_bag(out)
        assert data.config == CONFIG
        for topic, n in counts.items():          # what came back is the beginning of each topic
            if topic in reference.topics:
                np.testing.assert_array_equal(data[topic].data, reference[topic].data[:n])
        if cut == len(snap):
            assert counts == {TOPIC_STATE: 1000, TOPIC_COMMAND: 1000, TOPIC_CLOCK: 1000}
            assert report.lost_bytes == 0
        if any(start + 60 < cut < end - 200 for start, end, _ in layout):
            assert total > low                       # the cut chunk's start was salvaged


def test_errors_are_clear(tmp_path: Path) -> None:
    with pytest.raises(BagError, match='no such directory'):
        repair_bag(tmp_path / 'missing')
    (tmp_path / 'empty').mkdir()
    with pytest.raises(BagError, match=r'no \.mcap file'):
        repair_bag(tmp_path / 'empty')
    (tmp_path / 'garbage').mkdir()
    (tmp_path / 'garbage' / 'x.mcap').write_bytes(os.urandom(2000))
    with pytest.raises(BagError, match='not an MCAP file'):
        bag_info(tmp_path / 'garbage')
    (tmp_path / 'nothing').mkdir()
    (tmp_path / 'nothing' / 'x.mcap').write_bytes(b'')
    with pytest.raises(BagError, match='nothing to recover'):
        repair_bag(tmp_path / 'nothing')
    writer = _open_writer(tmp_path / 'bag')
    _write(writer, 0, 10)
    writer.flush()
    _snapshot(tmp_path / 'bag', tmp_path / 'killed')
    writer.close()
    (tmp_path / 'taken').mkdir()
    with pytest.raises(BagError, match='exists'):
        repair_bag(tmp_path / 'killed', out=tmp_path / 'taken')
    assert main(['bag', 'repair', str(tmp_path / 'empty')]) == 2


def test_cli_info_and_repair(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    writer = _open_writer(tmp_path / 'bag')
    _write(writer, 0, 50)
    writer.flush()
    _snapshot(tmp_path / 'bag', tmp_path / 'killed')
    writer.close()
    assert main(['bag', 'info', str(tmp_path / 'killed')]) == 1
    out = capsys.readouterr().out
    assert 'DAMAGED' in out and CONFIG_KEY in out and TOPIC_STATE in out
    assert main(['bag', 'repair', str(tmp_path / 'killed'), '--out', str(tmp_path / 'fixed')]) == 0
    assert 'recovered 150 messages' in capsys.readouterr().out
    assert main(['bag', 'info', str(tmp_path / 'fixed')]) == 0
    out = capsys.readouterr().out
    assert 'status:     ok' in out
    assert 'experiment: t = 0.000 .. 0.049 s (50 states)' in out     # the states' t, not log time
    assert main(['bag', 'repair', str(tmp_path / 'fixed')]) == 0
    assert 'not damaged' in capsys.readouterr().out


# --------------------------------------------------------------------------
# end-to-end: SIGKILL the recorder of `arc-servo run`


def _pids(pattern: str) -> set[int]:
    """Pids whose command line contains ``pattern`` (only to find the one process to kill)."""
    out = subprocess.run(['pgrep', '-f', pattern], capture_output=True, text=True).stdout
    return {int(x) for x in out.split()}


@pytest.mark.ros
@pytest.mark.slow
def test_killed_recorder_bag_is_repaired(tmp_path: Path) -> None:
    """SIGKILL the recorder mid-run: the launcher says so, the repair recovers up to the last flush."""
    pytest.importorskip('rclpy')
    pytest.importorskip('arc_servo_ros')
    from test_ros_e2e import _graph_processes

    from arc_servo.shm import clean_shm
    from arc_servo_ros.recorder import Recorder  # noqa: F401  (the overlay is there)

    flush_period = 0.1   # the recorder's default (recorder.py)
    bag = tmp_path / 'bag'
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    before = set(_graph_processes())
    old_recorders = _pids('arc_servo_ros.recorder')
    proc = subprocess.Popen([sys.executable, '-m', 'arc_servo.cli', 'run', '--mode', 'realtime', '--duration',
                             '6', '--bag', str(bag), '--quiet', '--no-figures'],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        deadline = time.monotonic() + 60
        while not list(bag.glob('*.mcap')) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert list(bag.glob('*.mcap')), 'the recorder never created its MCAP file'
        time.sleep(2.5)
        found = _pids('arc_servo_ros.recorder') - old_recorders
        parents = {int(Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()[1]) for pid in found}
        leaves = found - parents        # the node itself, not a wrapper that started it
        assert len(leaves) == 1, f'recorder process not found: {found}'
        victim = leaves.pop()
        kill_ns = time.time_ns()
        os.kill(victim, signal.SIGKILL)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode != 0
    assert 'recorder' in err and 'died' in err, err
    assert not (bag / 'metadata.yaml').exists()

    report = repair_bag(bag)
    assert report.damaged and report.messages.get(TOPIC_STATE, 0) > 0
    counts = _check_readable(bag)
    assert counts == report.messages
    data = read_bag(bag)
    assert data.config is not None and data.config['run']['duration'] == 6.0
    state = data[TOPIC_STATE]
    newest = int(max(s.log_time_ns.max() for s in data.topics.values() if len(s)))
    loss = (kill_ns - newest) / 1e9
    print(f'\nkill lost the last {loss * 1e3:.0f} ms (flush period {flush_period * 1e3:.0f} ms); '
          f'{report.lost_bytes} bytes of {report.file_bytes} not recoverable; recovered {report.messages}')
    # /servo/state covers (in log time, the recorder's receive time) up to kill − 2 flush periods
    assert state.log_time_ns.max() >= kill_ns - 2 * flush_period * 1e9
    assert np.all(np.diff(state.sorted_by('t')['t']) > 0)
    # analyze works from the repaired bag alone
    assert main(['analyze', str(bag), '--no-figures']) == 0
    assert set(_graph_processes()) <= before
    assert clean_shm().removed == 0
