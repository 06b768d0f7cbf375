"""Repair of bags whose writer was killed: snapshots, truncation (the SIGKILLed recorder: tests/ros/)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk

from arc_servo.bag import CONFIG_KEY, SIDECAR_FILE, STATUS_KEY, BagWriter, make_custom_data, read_bag, read_with_mcap
from arc_servo.bag.repair import DAMAGED_SUFFIX, REPAIR_KEY, bag_info, repair_bag
from arc_servo.cli import main
from arc_servo.contract import TOPIC_CLOCK, TOPIC_COMMAND, TOPIC_STATE, contract
from arc_servo.errors import BagError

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
    with closed.open('rb') as fh:
        indexes = make_reader(fh).get_summary().chunk_indexes  # type: ignore[union-attr]
    with closed.open('rb') as fh:
        chunks = [r for r in StreamReader(fh, emit_chunks=True).records if isinstance(r, Chunk)]
    assert len(chunks) == len(indexes)
    return [(ix.chunk_start_offset, ix.chunk_start_offset + ix.chunk_length,
             sum(isinstance(r, Message) for r in breakup_chunk(ch))) for ix, ch in zip(indexes, chunks, strict=True)]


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
