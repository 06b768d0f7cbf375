"""The comparison study on the node graph (lockstep) against the offline engine."""

from __future__ import annotations

from pathlib import Path

import pytest

from arc_servo.analysis import study as st
from arc_servo.analysis import study_report as rep
from arc_servo.cli.graph import lockstep_runner

from ..core.analysis.test_study import _base


@pytest.mark.ros
@pytest.mark.slow
def test_lockstep_equals_offline(tmp_path: Path) -> None:
    """A short study on both engines: the node graph reproduces the offline runs within 1e-9."""
    study = st.run_study(_base(), 0.8, tmp_path, controllers=['arc', 'pid'], noises=['on'],
                         lockstep=lockstep_runner())
    assert len(study.results) == 4 and len(study.agreement) == 2
    notes = {f'{r.case.controller}/{r.case.engine}': r.note for r in study.results if r.note}
    for a in study.agreement:
        assert a['same_times'] and a['samples'] == [800, 800], (a, notes)
        assert a['max_abs_du'] <= 1e-9 and a['max_abs_dy'] <= 1e-9, a
        assert a['max_abs_metric_diff'] <= 1e-9, a
    assert st.agreement_ok(study)
    for r in study.results:
        assert not r.diverged, r.note
    assert '| on | pid | lockstep |' in rep.results_table(study)
