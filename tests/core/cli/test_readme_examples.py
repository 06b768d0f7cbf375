"""The README's own examples do what they say (issue 14, item 8), and its example plant's divergence (item 3)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import yaml

from arc_servo.cli import main
from arc_servo.cli.common import EXIT_DIVERGED, EXIT_ENVELOPE_VIOLATED
from arc_servo.errors import ScenarioError
from arc_servo.scenario import load_scenario
from arc_servo.sim.simulate import simulate

README = Path(__file__).resolve().parents[3] / 'README.md'


def _paper_copy(path: Path, capsys: pytest.CaptureFixture[str]) -> dict:
    """``arc-servo scenario show paper > path``, as the README does it."""
    assert main(['scenario', 'show', 'paper']) == 0
    path.write_text(capsys.readouterr().out)
    return yaml.safe_load(path.read_text())


def _edit(doc: dict, edit: dict) -> dict:
    """Replace the keys the README names; every other key stays."""
    for key, value in edit.items():
        if isinstance(value, dict) and isinstance(doc.get(key), dict):
            doc[key].update(value)
        else:
            doc[key] = value
    return doc


@pytest.fixture
def my_plant(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> Path:
    text = README.read_text()
    block = re.search(r'```yaml\n(name: my_plant\n.*?)```', text, re.S)
    assert block is not None
    path = tmp_path / 'my_plant.yaml'
    path.write_text(yaml.safe_dump(_edit(_paper_copy(path, capsys), yaml.safe_load(block.group(1))), sort_keys=False))
    return path


def test_my_plant_is_run_only_after_the_step_that_makes_it() -> None:
    text = README.read_text()
    made = text.index('arc-servo scenario show paper > my_plant.yaml')
    assert all(m.start() > made for m in re.finditer(r'--scenario my_plant\.yaml', text))
    assert 'controller.k_s1=12' not in text                      # a gain the cap absorbs (docs/robust_term.md)


def test_the_example_plant_validates_and_exits_4(my_plant: Path, tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    sc = load_scenario(my_plant)
    assert (sc.name, sc.spec.order, sc.spec.p) == ('my_plant', 3, 1)
    out = tmp_path / 'run'
    assert main(['simulate', '--scenario', str(my_plant), '--duration', '2.5', '--out', str(out),
                 '--no-figures']) == EXIT_ENVELOPE_VIOLATED
    assert capsys.readouterr().out.startswith(f'my_plant: 2.5 s, robust=sampled -> {out}')
    m = json.loads((out / 'metrics.json').read_text())
    assert (m['diverged'], m['envelope_violated']) == (False, True)


def test_lambda_40_on_the_example_plant_diverges(my_plant: Path, tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / 'l40'
    assert main(['simulate', '--scenario', str(my_plant), '--set', 'controller.lambda=40', '--duration', '2.5',
                 '--out', str(out), '--no-figures']) == EXIT_DIVERGED
    cap = capsys.readouterr()
    assert 'DIVERGED at t = 0.357 s' in cap.err and 'Traceback' not in cap.err
    m = json.loads((out / 'metrics.json').read_text())
    # at the limit from t = 0.107 s on: 251 samples later it has been there longer than 0.25 s
    assert (m['diverged'], m['diverged_at']) == (True, 0.357)
    assert m['diverged_reason'] == ('u beyond safety.u_limit = 1000 for more than run.diverged_saturation_time '
                                    '= 0.25 s')


def test_the_paper_run_does_not_diverge() -> None:
    res = simulate(load_scenario('paper'))
    assert res.extra['diverged_at'] is None and len(res.t) == 20000


def test_the_printed_plant_without_the_fixes_names_the_failing_bound(capsys: pytest.CaptureFixture[str],
                                                                    tmp_path: Path) -> None:
    doc = _paper_copy(tmp_path / 'x.yaml', capsys)
    doc['plant']['backlash'] = {'m': 1.1, 'B_r': 0.2, 'B_l': -0.3}       # m·B_l = -0.33 > mBl_max = -0.5
    with pytest.raises(ScenarioError) as exc:
        load_scenario(doc)
    assert str(exc.value) == ('plant.backlash: mB_l = -0.33 > bounds.mBl_max = -0.5 (Assumption 4; m = 1.1, '
                              'B_r = 0.2, B_l = -0.3)')
    doc['plant']['backlash'] = {'m': 2.0, 'B_r': 0.01, 'B_l': -0.5}
    with pytest.raises(ScenarioError) as exc:
        load_scenario(doc)
    assert str(exc.value) == ('plant.backlash: m = 2 > bounds.m_max = 1.8; mB_r = 0.02 < bounds.mBr_min = 0.1 '
                              '(Assumption 4; m = 2, B_r = 0.01, B_l = -0.5)')


def test_an_edited_copy_of_paper_is_named_after_its_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    same = tmp_path / 'same.yaml'
    _paper_copy(same, capsys)
    assert load_scenario(same).name == 'paper'                  # an unchanged copy is the paper scenario
    edited = tmp_path / 'stiff.yaml'
    doc = _paper_copy(edited, capsys)
    doc['controller']['lambda'] = 30.0
    edited.write_text(yaml.safe_dump(doc))
    sc = load_scenario(edited)
    assert sc.name == 'stiff' and sc.to_dict()['name'] == 'stiff'   # runs: bags/stiff_<mode>_<time>
    doc['name'] = 'own'
    edited.write_text(yaml.safe_dump(doc))
    assert load_scenario(edited).name == 'own'                  # a name of its own is kept


def test_an_override_the_gain_cap_absorbs_is_warned(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(['simulate', '--scenario', 'paper', '--set', 'controller.k_s1=12', '--duration', '0.05',
                 '--out', str(tmp_path / 'k'), '--no-figures']) == 0
    err = capsys.readouterr().err
    assert err.startswith('arc-servo: warning: --set controller.k_s1=12 does not change the command u: the gain cap '
                          'k_cap = 185.2 binds at every sample')
    assert main(['simulate', '--scenario', 'paper', '--set', 'controller.gain_margin=0.25', '--duration', '0.05',
                 '--out', str(tmp_path / 'g'), '--no-figures']) == 0
    assert 'warning' not in capsys.readouterr().err
    # with a large epsilon the cap binds only where h is large: k_s1 then matters, no warning
    assert main(['simulate', '--scenario', 'paper', '--set', 'controller.epsilon=10', '--set', 'controller.k_s1=12',
                 '--duration', '0.05', '--out', str(tmp_path / 'e'), '--no-figures']) == 0
    assert 'warning' not in capsys.readouterr().err
    assert load_scenario('paper').inert_under_gain_cap == ('controller.k_s1', 'controller.epsilon')
