"""``arc-servo analyze``: metrics from the bag alone, equal to what the run reported."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from arc_servo.analysis.figures import FIGURE_NAMES
from arc_servo.bag import BagWriter, read_bag, read_with_mcap
from arc_servo.cli import main
from arc_servo.contract import TOPIC_TRUTH


@pytest.fixture(scope='module')
def sim_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp('sim') / 'run'
    assert main(['simulate', '--scenario', 'paper', '--duration', '3', '--out', str(out), '--no-figures']) == 0
    return out


def _without_truth(src: Path, dst: Path) -> None:
    """A copy of a bag as a hardware run would record it: no /servo/plant/truth."""
    data = read_bag(src)
    topics = {name: ts.fields for name, ts in data.topics.items() if name != TOPIC_TRUTH}
    with BagWriter(dst, topics, custom_data=data.custom_data) as w:
        for name, ts in data.topics.items():
            if name == TOPIC_TRUTH:
                continue
            for stamp, row in zip(ts.log_time_ns, ts.data, strict=True):
                w.write(name, int(stamp), row)


def test_analyze_recomputes_reported_metrics(sim_dir: Path, tmp_path: Path) -> None:
    reported = json.loads((sim_dir / 'metrics.json').read_text())
    out = tmp_path / 'a'
    assert main(['analyze', str(sim_dir / 'bag'), '--out', str(out)]) == 0
    again = json.loads((out / 'metrics.json').read_text())
    assert again == reported             # same function, same numbers, from the bag alone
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
