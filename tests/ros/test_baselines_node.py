"""Baseline controllers in the node: ArcControllerNode runs the library's PID / inverse controller."""

from __future__ import annotations

from typing import Any

import pytest
from rclpy.parameter import Parameter

from arc_servo.control.factory import make_controller
from arc_servo.scenario import load_scenario
from arc_servo_ros.arc_controller import ArcControllerNode
from arc_servo_ros.common import ParameterError
from arc_servo_ros.params_file import node_parameters


@pytest.mark.ros
@pytest.mark.parametrize('kind', ['pid', 'inverse'])
def test_node_runs_the_library_baseline(ros: Any, tmp_path: Any, kind: str) -> None:
    """ArcControllerNode with controller.type=<kind>, parameters from the launcher, computes
    the library's u sample for sample."""
    sc = load_scenario('paper').with_overrides(controller={'type': kind},
                                               **({'pid': {'kp': 2000.0}} if kind == 'pid' else {}))
    params = node_parameters(sc, 'lockstep', 1.0, tmp_path / 'bag', 'test')['arc_controller']
    assert params['controller.type'] == kind and any(k.startswith(f'{kind}.') for k in params)
    node = ArcControllerNode(parameter_overrides=[Parameter(k, value=v) for k, v in
                                                  {**params, 'start_immediately': True}.items()])
    try:
        lib = make_controller(sc)
        assert type(node.ctrl) is type(lib)
        samples = [(0.0, 0.1, 1.0), (0.001, 0.1009, 0.98), (0.002, 0.1018, 0.95)]
        traj = sc.trajectory
        for t, x1, x2 in samples:
            xd = traj.derivatives(t, 2)
            node.refs.add(t, xd)
            node.compute((t, x1, x2))
            want = lib.step(t, (x1, x2), xd).u
            assert node.out_cmd.last[1] == want
        assert node.computed == len(samples)
    finally:
        node.destroy_node()


@pytest.mark.ros
def test_node_rejects_bad_baseline_parameter(ros: Any) -> None:
    with pytest.raises(ParameterError, match=r'controller\.type'):
        ArcControllerNode(parameter_overrides=[Parameter('controller.type', value='lqr')])
    with pytest.raises(ParameterError, match=r'pid\.antiwindup'):
        ArcControllerNode(parameter_overrides=[Parameter('controller.type', value='pid'),
                                               Parameter('pid.antiwindup', value='x')])
    with pytest.raises(ParameterError, match=r'inverse\.bm_hat0'):
        ArcControllerNode(parameter_overrides=[Parameter('controller.type', value='inverse'),
                                               Parameter('inverse.bm_hat0', value=100.0)])
