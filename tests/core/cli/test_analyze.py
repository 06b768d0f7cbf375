"""``arc-servo analyze``: metrics from the bag alone, equal to what the run reported."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from arc_servo.analysis.figures import FIGURE_NAMES
from arc_servo.bag import WALL_TIME_KEY, BagWriter, read_bag, read_with_mcap
from arc_servo.cli import main
from arc_servo.contract import TOPIC_TRUTH


@pytest.fixture(scope='module')
def sim_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp('sim') / 'run'
    assert main(['simulate', '--scenario', 'paper', '--duration', '3', '--out', str(out), '--no-figures']) == 0
    return out


def _copy_bag(src: Path, dst: Path, *, drop_topic: str = '', drop_key: str = '') -> None:
    """A copy of a bag without one topic and one custom_data entry."""
    data = read_bag(src)
    topics = {name: ts.fields for name, ts in data.topics.items() if name != drop_topic}
    custom = {k: v for k, v in data.custom_data.items() if k != drop_key}
    with BagWriter(dst, topics, custom_data=custom) as w:
        for name in topics:
            ts = data.topics[name]
            for stamp, row in zip(ts.log_time_ns, ts.data, strict=True):
                w.write(name, int(stamp), row)


def _without_truth(src: Path, dst: Path) -> None:
    """A copy of a bag as a hardware run would record it: no /servo/plant/truth."""
    _copy_bag(src, dst, drop_topic=TOPIC_TRUTH)


def test_analyze_recomputes_reported_metrics(sim_dir: Path, tmp_path: Path) -> None:
    reported = json.loads((sim_dir / 'metrics.json').read_text())
    out = tmp_path / 'a'
    assert main(['analyze', str(sim_dir / 'bag'), '--out', str(out)]) == 0
    again = json.loads((out / 'metrics.json').read_text())
    # same function, same numbers, from the bag alone; and what the record claims of itself
    assert {k: v for k, v in again.items() if k not in ('status', 'degraded', 'degraded_reasons')} == reported
    assert (again['status'], again['degraded'], again['degraded_reasons']) == ('complete', False, [])
    for name in FIGURE_NAMES:
        assert (out / name).is_file(), name


def test_analyze_bag_without_truth_and_comparison(sim_dir: Path, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    hw = tmp_path / 'hw'
    _without_truth(sim_dir / 'bag', hw)
    assert TOPIC_TRUTH not in read_with_mcap(hw)
    out = tmp_path / 'cmp'
    assert main(['analyze', str(sim_dir / 'bag'), str(hw), '--labels', 'sim', 'hardware',
                 '--out', str(out)]) == 0
    m_hw = json.loads((out / 'hardware' / 'metrics.json').read_text())
    m_sim = json.loads((out / 'sim' / 'metrics.json').read_text())
    assert m_hw['gap_fraction'] is None and m_sim['gap_fraction'] is not None
    assert m_hw['e_max_abs'] == m_sim['e_max_abs']           # the tracking needs no truth
    assert not (out / 'hardware' / 'backlash_loop.png').exists()
    table = (out / 'comparison.md').read_text()
    assert '| sim |' in table and '| hardware |' in table and (out / 'comparison.png').is_file()
    assert 'comparison of 2 runs' in capsys.readouterr().out


def test_analyze_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(['analyze', str(tmp_path / 'missing')]) == 2
    assert 'missing' in capsys.readouterr().err


def test_analyze_keeps_the_runs_own_fields(sim_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """analyze merges into the run's metrics.json: the fields only the run knows survive."""
    bag = tmp_path / 'graph_like'
    _copy_bag(sim_dir / 'bag', bag, drop_key=WALL_TIME_KEY)     # as a graph bag: the launcher timed the run
    reported = json.loads((sim_dir / 'metrics.json').read_text())
    own = {'wall_time': 12.5, 'real_time_factor': 0.24, 'mode': 'realtime', 'recorder_lost': 0,
           'restarts': {'plant_sim': 1}, 'status': 'complete'}
    (bag / 'metrics.json').write_text(json.dumps({**reported, 'e_max_abs': 99.0, **own}))
    for _ in range(2):                                          # and again: nothing changes the second time
        assert main(['analyze', str(bag), '--no-figures']) == 0
        out = capsys.readouterr().out
        assert ("-> merged into (kept the run's own mode, recorder_lost, restarts, wall_time, "
                f"real_time_factor) {bag / 'metrics.json'}") in out     # (status: the bag's own, read again)
        m = json.loads((bag / 'metrics.json').read_text())
        assert {k: m[k] for k in own} == own
        assert m['e_max_abs'] == reported['e_max_abs']          # recomputed from the bag
        assert {k: m[k] for k in reported if k not in own} == {k: v for k, v in reported.items() if k not in own}
    # a bag that records its wall time (offline) replaces the old value; a fresh folder gets a new file
    (tmp_path / 'sim').mkdir()
    (tmp_path / 'sim' / 'metrics.json').write_text(json.dumps({'wall_time': 12.5, 'mode': 'offline'}))
    assert main(['analyze', str(sim_dir / 'bag'), '--out', str(tmp_path / 'sim'), '--no-figures']) == 0
    assert "-> merged into (kept the run's own mode)" in capsys.readouterr().out
    m = json.loads((tmp_path / 'sim' / 'metrics.json').read_text())
    assert m['wall_time'] == reported['wall_time'] and m['mode'] == 'offline'


def test_analyze_leaves_a_foreign_metrics_file_alone(sim_dir: Path, tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / 'x').mkdir()
    (tmp_path / 'x' / 'metrics.json').write_text('[1, 2]\n')
    assert main(['analyze', str(sim_dir / 'bag'), '--out', str(tmp_path / 'x'), '--no-figures']) == 2
    err = capsys.readouterr().err
    assert 'Traceback' not in err and len(err.strip().splitlines()) == 1
    assert 'is a JSON list, not an object; not overwriting it' in err
    assert (tmp_path / 'x' / 'metrics.json').read_text() == '[1, 2]\n'
