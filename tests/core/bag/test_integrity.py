"""Bag integrity: CRCs written and checked, the Statistics record compared, damaged bags refused and repaired.

Bags come from the offline simulator's result bag (`arc-servo simulate`), so no ROS is needed;
the recorder node writes through the same :class:`~arc_servo.bag.BagWriter`.
"""

from __future__ import annotations

import json
import random
import shutil
import struct
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import Chunk, DataEnd, Footer, Message, MessageIndex
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType
from mcap.writer import Writer as McapLibWriter
from rosbags.rosbag2 import Writer

from arc_servo.bag import BagWriter, make_custom_data, read_bag, read_with_mcap, verify_bag, writer
from arc_servo.bag.integrity import CRC_MISMATCH, CRC_OK, CRC_UNCHECKED, check_file
from arc_servo.bag.repair import REPAIR_KEY, bag_info, repair_bag
from arc_servo.cli import main
from arc_servo.cli.common import EXIT_DAMAGED
from arc_servo.contract import TOPIC_STATE, contract
from arc_servo.errors import BagDamagedError

DURATION = '5'     # 5 s of the paper scenario: 25,000 messages in 4 chunks of ~1 MiB


def _simulate(out: Path) -> Path:
    assert main(['simulate', '--scenario', 'paper', '--duration', DURATION, '--out', str(out), '--no-figures']) == 0
    return out / 'bag'


@pytest.fixture(scope='module')
def sim_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _simulate(tmp_path_factory.mktemp('integrity') / 'run')


@pytest.fixture(scope='module')
def old_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The same run written as before the CRCs: rosbags' own MCAP writer, every CRC 0."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(writer, '_Writer', Writer)
        return _simulate(tmp_path_factory.mktemp('integrity_old') / 'run')


def _copy(bag: Path, dst: Path) -> tuple[Path, Path]:
    shutil.copytree(bag, dst)
    return dst, next(dst.glob('*.mcap'))


def _layout(file: Path) -> list[tuple[int, int, dict[str, int]]]:
    """(start, end, messages per topic) of every chunk, read by the mcap library from the intact file."""
    with file.open('rb') as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    topics = {cid: ch.topic for cid, ch in summary.channels.items()}
    out = []
    for ix in summary.chunk_indexes:
        with file.open('rb') as fh:
            fh.seek(ix.chunk_start_offset)
            counts: dict[str, int] = {}
            for rec in StreamReader(fh, skip_magic=True).records:
                if isinstance(rec, Message):
                    counts[topics[rec.channel_id]] = counts.get(topics[rec.channel_id], 0) + 1
                elif isinstance(rec, MessageIndex):
                    break
        out.append((ix.chunk_start_offset, ix.chunk_start_offset + ix.chunk_length, counts))
    return out


def _lost_in(layout: list[tuple[int, int, dict[str, int]]], lo: int, hi: int) -> dict[str, int]:
    """Messages of the chunks that bytes [lo, hi) touch."""
    lost: dict[str, int] = {}
    for start, end, counts in layout:
        if start < hi and lo < end:
            for topic, n in counts.items():
                lost[topic] = lost.get(topic, 0) + n
    return lost


def _one_line_error(err: str) -> str:
    assert 'Traceback' not in err
    lines = [x for x in err.splitlines() if x.strip()]
    assert len(lines) == 1, err
    return lines[0]


def test_writer_stores_crcs_the_mcap_library_accepts(sim_bag: Path) -> None:
    file = next(sim_bag.glob('*.mcap'))
    with file.open('rb') as fh:
        records = list(StreamReader(fh, emit_chunks=True, validate_crcs=True).records)   # raises on a bad CRC
    chunks = [r for r in records if isinstance(r, Chunk)]
    assert len(chunks) == 4 and all(c.uncompressed_crc == zlib.crc32(c.data) for c in chunks)
    data_end = next(r for r in records if isinstance(r, DataEnd))
    footer = next(r for r in records if isinstance(r, Footer))
    raw = file.read_bytes()
    assert data_end.data_section_crc == zlib.crc32(raw[:footer.summary_start - 13])
    assert footer.summary_crc == zlib.crc32(raw[footer.summary_start:len(raw) - 8 - 4])
    with file.open('rb') as fh:
        assert sum(1 for _ in make_reader(fh, validate_crcs=True).iter_messages()) == 25_000
    check = check_file(file)
    assert not check.problems and check.complete
    assert [c.crc for c in check.chunks] == [CRC_OK] * 4
    assert (check.data_crc, check.summary_crc) == (CRC_OK, CRC_OK)
    assert check.read == check.statistics and sum(check.read.values()) == 25_000
    info = bag_info(sim_bag)
    assert info.ok and info.lines()[1] == 'status:     ok'


def test_flushed_chunks_carry_their_crc(tmp_path: Path) -> None:
    """What the recorder leaves on a SIGKILL: every flushed chunk already has its CRC."""
    w = BagWriter(tmp_path / 'bag', contract(2, 2), custom_data=make_custom_data({}, source='test'))
    w.open()
    for k in range(3):
        for i in range(k * 100, (k + 1) * 100):
            w.write(TOPIC_STATE, i * 1000, [i * 1e-3, 1.0, 2.0])
        w.flush()
    snapshot = (tmp_path / 'bag' / 'bag.mcap').read_bytes()
    w.close()
    (tmp_path / 'killed').mkdir()
    (tmp_path / 'killed' / 'bag.mcap').write_bytes(snapshot)
    check = check_file(tmp_path / 'killed' / 'bag.mcap')
    assert [c.crc for c in check.chunks] == [CRC_OK] * 3 and check.data_crc == 'missing'
    assert sum(check.read.values()) == 300
    assert any('no footer' in p for p in check.problems)


def _lib_file(file: Path, n: int, **options: object) -> int:
    """An MCAP file of n JSON messages written by the mcap library itself; returns the channel id."""
    with file.open('wb') as fh:
        w = McapLibWriter(fh, enable_data_crcs=True, **options)
        w.start()
        cid = w.register_channel('/t', 'json', w.register_schema('s', 'jsonschema', b'{}'))
        for i in range(n):
            w.add_message(cid, i, b'{"a": %d}' % i, i)
        w.finish()
    return cid


@pytest.mark.parametrize('compression', [CompressionType.NONE, CompressionType.ZSTD, CompressionType.LZ4])
def test_crcs_read_as_the_mcap_library_writes_them(compression: CompressionType, tmp_path: Path) -> None:
    """An independent writer's CRCs (the mcap library, compressed chunks too) check out; a flipped byte does not."""
    file = tmp_path / 'lib.mcap'
    cid = _lib_file(file, 500, compression=compression, chunk_size=4000)
    check = check_file(file)
    assert not check.problems and len(check.chunks) > 3
    assert {c.crc for c in check.chunks} == {CRC_OK} and (check.data_crc, check.summary_crc) == (CRC_OK, CRC_OK)
    assert check.read == {cid: 500}
    start, end, counts = _layout(file)[2]
    raw = bytearray(file.read_bytes())
    raw[end - 10] ^= 0x01                 # inside the chunk's (compressed) records
    file.write_bytes(bytes(raw))
    check = check_file(file)
    assert [c.intact for c in check.chunks].count(False) == 1 and not check.chunks[2].intact
    assert check.lost() == counts and check.data_crc == CRC_MISMATCH


def test_random_4k_in_the_middle(sim_bag: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The issue's case: info says DAMAGED with what is lost, analyze refuses, repair keeps every intact chunk."""
    bag, file = _copy(sim_bag, tmp_path / 'bag')
    layout = _layout(file)
    raw = bytearray(file.read_bytes())
    mid = len(raw) // 2
    raw[mid:mid + 4096] = random.Random(14).randbytes(4096)
    file.write_bytes(bytes(raw))
    lost = _lost_in(layout, mid, mid + 4096)
    assert lost and sum(lost.values()) < 25_000

    assert main(['bag', 'info', str(bag)]) == EXIT_DAMAGED
    out = capsys.readouterr().out
    assert 'status:     DAMAGED: ' in out and 'CRC mismatch' in out and 'data section CRC mismatch' in out
    assert f'{25_000 - sum(lost.values())} messages; {sum(lost.values())} messages' in out
    assert f'({lost[TOPIC_STATE]} lost)' in out
    info = bag_info(bag)
    assert not info.ok and info.lost == lost

    assert main(['analyze', str(bag), '--out', str(tmp_path / 'a'), '--no-figures']) == EXIT_DAMAGED
    line = _one_line_error(capsys.readouterr().err)
    assert 'DAMAGED' in line and f'{sum(lost.values())} messages lost' in line
    assert f'arc-servo bag repair {bag}' in line and 'nothing analysed' in line
    assert not (tmp_path / 'a' / 'metrics.json').exists()
    with pytest.raises(BagDamagedError, match='CRC mismatch'):
        read_bag(bag)

    assert main(['bag', 'repair', str(bag), '--out', str(tmp_path / 'fixed')]) == 0
    out = capsys.readouterr().out
    assert 'not damaged' not in out
    assert f'dropped {len([c for c in layout if c[0] < mid + 4096 and mid < c[1]])} damaged chunk(s); ' \
           f'lost {sum(lost.values())} messages' in out
    fixed = tmp_path / 'fixed'
    kept = {t: n - lost.get(t, 0) for t, n in read_with_mcap(sim_bag).items()}
    assert read_with_mcap(fixed) == kept
    assert bag_info(fixed).ok
    with next(fixed.glob('*.mcap')).open('rb') as fh:
        for _ in StreamReader(fh, validate_crcs=True).records:
            pass
    # the recovered states are the original's, less the dropped chunks' ones
    original, repaired = read_bag(sim_bag)[TOPIC_STATE].data, read_bag(fixed)[TOPIC_STATE].data
    assert np.isin(repaired[:, 0], original[:, 0]).all() and len(repaired) == len(original) - lost[TOPIC_STATE]
    # analyze of the repaired bag works, and says what the metrics lack
    assert main(['analyze', str(fixed), '--out', str(tmp_path / 'b'), '--no-figures']) == 0
    assert 'WARNING: a repaired bag' in capsys.readouterr().out
    m = json.loads((tmp_path / 'b' / 'metrics.json').read_text())
    assert m['bag_repair']['lost_messages'] == lost
    assert json.loads(read_bag(fixed).custom_data[REPAIR_KEY])['dropped_chunks'] >= 1


def test_one_flipped_byte(sim_bag: Path, tmp_path: Path) -> None:
    bag, file = _copy(sim_bag, tmp_path / 'bag')
    layout = _layout(file)
    start, end, counts = layout[1]
    raw = bytearray(file.read_bytes())
    raw[(start + end) // 2] ^= 0x01
    file.write_bytes(bytes(raw))
    check = check_file(file)
    assert [c.crc for c in check.chunks] == [CRC_OK, CRC_MISMATCH, CRC_OK, CRC_OK]
    assert check.data_crc == CRC_MISMATCH
    assert check.lost() == counts
    assert any(f'chunk 1 (bytes {start}..{end}) CRC mismatch' in p for p in check.problems)
    with pytest.raises(BagDamagedError, match='chunk 1'):
        verify_bag(bag)
    report = repair_bag(bag)                       # in place
    assert report.damaged and report.dropped_chunks == 1 and report.lost_messages == counts
    assert 'not damaged' not in report.lines()[0]
    assert sum(report.messages.values()) == 25_000 - sum(counts.values())
    assert bag_info(bag).ok and any(p.name.endswith('.damaged') for p in report.kept)
    assert not repair_bag(bag).damaged               # repaired once: consistent now


def _patch_statistics(file: Path, extra: int) -> None:
    """Add ``extra`` to the first channel's count (and the total) of the Statistics record, re-CRC the summary."""
    raw = bytearray(file.read_bytes())
    footer_at = len(raw) - 8 - 29
    summary_start = struct.unpack_from('<Q', raw, footer_at + 9)[0]
    pos = summary_start
    while raw[pos] != 0x0B:                                   # walk the summary records to Statistics
        pos += 9 + struct.unpack_from('<Q', raw, pos + 1)[0]
    body = pos + 9
    struct.pack_into('<Q', raw, body, struct.unpack_from('<Q', raw, body)[0] + extra)
    first = body + 46 + 2                                     # channel_message_counts: (u16 id, u64 count)...
    struct.pack_into('<Q', raw, first, struct.unpack_from('<Q', raw, first)[0] + extra)
    if struct.unpack_from('<I', raw, footer_at + 25)[0]:
        struct.pack_into('<I', raw, footer_at + 25, zlib.crc32(raw[summary_start:footer_at + 25]))
    file.write_bytes(bytes(raw))


@pytest.mark.parametrize('kind', ['crc', 'old'])
def test_statistics_mismatch_alone(kind: str, sim_bag: Path, old_bag: Path, tmp_path: Path,
                                   capsys: pytest.CaptureFixture[str]) -> None:
    """Every CRC fine (or none recorded), but the Statistics record counts 3 messages more than are read."""
    bag, file = _copy(sim_bag if kind == 'crc' else old_bag, tmp_path / 'bag')
    _patch_statistics(file, 3)
    check = check_file(file)
    assert all(c.intact for c in check.chunks) and check.data_crc in (CRC_OK, CRC_UNCHECKED)
    assert check.summary_crc == (CRC_OK if kind == 'crc' else CRC_UNCHECKED)
    assert check.problems == ('bag.mcap: the Statistics record lists 25003 messages, 25000 read',)
    topic = next(iter(check.lost()))
    assert check.lost() == {topic: 3}
    assert main(['bag', 'info', str(bag)]) == EXIT_DAMAGED
    assert '(3 lost)' in capsys.readouterr().out
    with pytest.raises(BagDamagedError, match='Statistics record lists 25003'):
        read_bag(bag)
    report = repair_bag(bag, out=tmp_path / 'fixed')
    assert sum(report.messages.values()) == 25_000 and report.lost_messages == {topic: 3}
    assert bag_info(tmp_path / 'fixed').ok


def test_old_bag_without_crcs_reads_as_unchecked(old_bag: Path, sim_bag: Path, tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    check = check_file(next(old_bag.glob('*.mcap')))
    assert [c.crc for c in check.chunks] == [CRC_UNCHECKED] * 4 and check.unchecked and not check.problems
    assert main(['bag', 'info', str(old_bag)]) == 0
    out = capsys.readouterr().out
    assert 'status:     unchecked (no CRCs recorded' in out and 'CRCs unchecked (none recorded)' in out
    np.testing.assert_array_equal(read_bag(old_bag)[TOPIC_STATE].data, read_bag(sim_bag)[TOPIC_STATE].data)
    assert main(['analyze', str(old_bag), '--out', str(tmp_path / 'a'), '--no-figures']) == 0
    # without CRCs the 4 KB still do not pass: the chunk's records no longer parse, the statistics differ
    bag, file = _copy(old_bag, tmp_path / 'bag')
    raw = bytearray(file.read_bytes())
    mid = len(raw) // 2
    raw[mid:mid + 4096] = random.Random(14).randbytes(4096)
    file.write_bytes(bytes(raw))
    assert main(['analyze', str(bag), '--out', str(tmp_path / 'b'), '--no-figures']) == EXIT_DAMAGED
    assert 'DAMAGED' in _one_line_error(capsys.readouterr().err)
    report = repair_bag(bag, out=tmp_path / 'fixed')
    assert report.dropped_chunks >= 1 and sum(report.lost_messages.values()) > 0
    assert bag_info(tmp_path / 'fixed').ok


def test_truncated_bag_one_line_error(sim_bag: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag, file = _copy(sim_bag, tmp_path / 'bag')
    raw = file.read_bytes()
    file.write_bytes(raw[:len(raw) * 6 // 10])
    assert main(['analyze', str(bag), '--no-figures']) == EXIT_DAMAGED
    line = _one_line_error(capsys.readouterr().err)
    assert line.startswith(f'arc-servo analyze: {bag} is DAMAGED: bag.mcap: the file ends inside a record')
    assert f'repair it with `arc-servo bag repair {bag}`' in line
    assert 'File end magic' not in line
    assert main(['bag', 'info', str(bag)]) == EXIT_DAMAGED
    capsys.readouterr()
    assert repair_bag(bag).damaged and bag_info(bag).ok


@pytest.mark.parametrize(('text', 'says'), [
    ('"just a string"\n', 'metadata.yaml is no rosbag2 metadata (a str, not the mapping'),
    ('rosbag2_bagfile_information: [1, 2]\n', 'metadata.yaml is no rosbag2 metadata (a mapping without it'),
    ('rosbag2_bagfile_information: {custom_data: "x"}\n', 'metadata.yaml: custom_data is a str, not a dict'),
    ('a: [1,\n', 'metadata.yaml is no valid YAML ('),
])
def test_bad_metadata_one_line_error(text: str, says: str, sim_bag: Path, tmp_path: Path,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    bag, _ = _copy(sim_bag, tmp_path / 'bag')
    (bag / 'metadata.yaml').write_text(text)
    assert main(['analyze', str(bag), '--no-figures']) == EXIT_DAMAGED
    line = _one_line_error(capsys.readouterr().err)
    assert says in line and f'arc-servo bag repair {bag}' in line and 'attribute' not in line
    assert main(['bag', 'info', str(bag)]) == EXIT_DAMAGED
    out = capsys.readouterr().out
    assert f'status:     DAMAGED: {says}' in out and 'attribute' not in out
    report = repair_bag(bag)                   # the MCAP file is intact: metadata.yaml is rebuilt from it
    assert sum(report.messages.values()) == 25_000 and not report.lost_messages
    assert main(['analyze', str(bag), '--no-figures']) == 0


def test_unchunked_files_and_private_records_are_valid(tmp_path: Path) -> None:
    """Messages outside chunks (rosbag2's fastwrite preset) and private records (opcode >= 0x80) are MCAP too."""
    file = tmp_path / 'flat.mcap'
    cid = _lib_file(file, 300, use_chunking=False)
    check = check_file(file)
    assert not check.problems and check.read == {cid: 300} and check.data_crc == CRC_OK
    # a private record spliced in before the DataEnd: skipped by its length (the data CRC then fails, nothing else)
    raw = file.read_bytes()
    at = next(i for i in range(len(raw) - 9, 0, -1) if raw[i] == 0x0F and raw[i + 1:i + 9] == struct.pack('<Q', 4))
    private = bytes([0x80]) + struct.pack('<Q', 3) + b'abc'
    file.write_bytes(raw[:at] + private + raw[at:])
    check = check_file(file)
    assert check.read == {cid: 300} and not any('invalid record' in p for p in check.problems)


def test_a_damaged_leading_magic_is_damage_not_a_foreign_file(sim_bag: Path, tmp_path: Path) -> None:
    bag, file = _copy(sim_bag, tmp_path / 'bag')
    raw = bytearray(file.read_bytes())
    raw[0] ^= 0x01
    file.write_bytes(bytes(raw))
    check = check_file(file)
    assert check.problems and 'leading magic damaged' in check.problems[0]
    assert all(c.intact for c in check.chunks)          # nothing else is lost
    assert main(['bag', 'info', str(bag)]) == EXIT_DAMAGED
    report = repair_bag(bag)
    assert report.damaged and sum(report.messages.values()) == sum(read_bag(sim_bag).message_counts.values())
    assert read_bag(bag).custom_data['arc_servo.status'] == 'repaired: complete'    # how the run ended, kept


def test_crc_writer_writes_rosbags_records_byte_for_byte(sim_bag: Path, old_bag: Path) -> None:
    """CrcMcapWriter packs each Message record itself (one struct call, for the recorder's
    rate); its chunks and message indexes hold exactly the bytes rosbags' own writer wrote
    for the same run, the CRC fields aside."""
    def chunks_and_indexes(bag: Path) -> tuple[list[Any], list[Any]]:
        with next(bag.glob('*.mcap')).open('rb') as fh:
            records = list(StreamReader(fh, emit_chunks=True).records)
        return ([(c.message_start_time, c.message_end_time, c.uncompressed_size, c.data)
                 for c in records if isinstance(c, Chunk)],
                [(r.channel_id, r.records) for r in records if isinstance(r, MessageIndex)])

    new, old = chunks_and_indexes(sim_bag), chunks_and_indexes(old_bag)
    assert len(new[0]) == 4 and sum(len(r) for _, r in new[1]) == 25_000
    assert new == old


def test_metadata_counts_other_messages_than_the_file_holds(sim_bag: Path, tmp_path: Path) -> None:
    """metadata.yaml claims 7 messages of a topic, the intact file holds 5,000: DAMAGED, in the
    one format of a damaged bag (``integrity.damage_line``), with the repair hint."""
    bag, _ = _copy(sim_bag, tmp_path / 'bag')
    meta = bag / 'metadata.yaml'
    text = meta.read_text()
    entry = f'- message_count: 5000\n    topic_metadata:\n      name: {TOPIC_STATE}\n'
    assert entry in text
    meta.write_text(text.replace(entry, entry.replace('5000', '7')))
    with pytest.raises(BagDamagedError) as err:
        read_bag(bag)
    assert str(err.value) == (f'{bag} is DAMAGED: its metadata counts other messages than were read '
                              f'({TOPIC_STATE} 7 -> 5000); repair it with `arc-servo bag repair {bag}`')
