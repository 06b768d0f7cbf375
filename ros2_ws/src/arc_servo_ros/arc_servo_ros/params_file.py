"""The nodes' ``--params-file``: every node's ROS parameters for a scenario, in rcl's format.

One source for the launcher (:func:`~arc_servo_ros.launcher.launch`), the replay
(:func:`~arc_servo_ros.replay.replay`) and ``arc-servo params`` (nodes started by hand).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml

from arc_servo.contract import TOPIC_COMMAND, TOPIC_DIAGNOSTICS, TOPIC_STATE
from arc_servo.scenario import Scenario

from .common import flatten

if TYPE_CHECKING:
    from .ros2_control_io import Ros2ControlSetup

PLANTS = {'sim': 'arc_servo_ros.plant_sim', 'driver': 'arc_servo_ros.servo_driver',
          'ros2_control': 'arc_servo_ros.ros2_control_bridge'}
"""``--plant`` choice -> module of the plant-side node (its node name is the module's)."""
COMPOSED_PROCESS = 'graph'
"""``--compose``: the name of the one process of plant_sim, arc_controller and trajectory
(:mod:`arc_servo_ros.compose`) in the launcher's messages and logs (``graph.log``)."""
LIVE_VIEW = 'live'
"""Node name of the live view (:mod:`arc_servo_ros.live`), the key of its parameters."""


def plant_node(plant: str) -> str:
    """Node name of a ``--plant`` choice (``plant_sim``, ``servo_driver``).

    Raises:
        KeyError: ``plant`` is not a key of :data:`PLANTS`.
    """
    return PLANTS[plant].rsplit('.', 1)[1]


def node_parameters(sc: Scenario, mode: str, duration: float, bag: Path, source: str,
                    extra: dict[str, Any] | None = None, plant: str = 'sim',
                    port: str | None = None, live: dict[str, Any] | None = None,
                    ros2_control: Ros2ControlSetup | None = None) -> dict[str, dict[str, Any]]:
    """ROS parameters of each node for a scenario (the content of the params file).

    Args:
        sc: Scenario.
        mode: ``realtime`` or ``lockstep``.
        duration: Seconds.
        bag: Bag folder for the recorder.
        source: Stored in the bag's custom_data.
        extra: Additional run information stored with the configuration.
        plant: ``sim`` (plant_sim), ``driver`` (servo_driver on ``port``) or ``ros2_control``
            (ros2_control_bridge; with plant_sim as the hardware if ``ros2_control.simulated``).
        port: Serial device of the drive (``driver``).
        ros2_control: Joint and topics (``ros2_control``; default: the defaults, no joint).
        live: Parameters of the live view (host, port, rate: :mod:`arc_servo_ros.live`), or None
            for a run without one; its loop period and number of estimates come from ``sc``.

    Returns:
        node name -> parameters.
    """
    d = sc.to_dict()
    d['run']['duration'] = duration
    common = {'mode': mode, 'period': sc.period, 'duration': duration,
              'use_sim_time': False}
    traj = {f'trajectory.{k}': v for k, v in d['trajectory'].items()}
    out = {
        'plant_sim': {**common, **flatten(d['plant'], 'plant'), **flatten(d['sensor'], 'sensor'),
                      **flatten(d['safety'], 'safety'),
                      # lockstep step 0 waits for the controller's reader too, not only for
                      # the recorder's (which hosts a live view of a run)
                      'state_subscribers': 2,
                      'recorder_lag': 0.5 if mode == 'lockstep' else 0.0},
        'arc_controller': {**common, 'plant.order': d['plant']['order'],
                           'plant.regressors': d['plant']['regressors'],
                           **flatten(d['bounds'], 'bounds'), **flatten(d['controller'], 'controller'),
                           **{k: v for sec in ('pid', 'inverse') if sec in d
                              for k, v in flatten(d[sec], sec).items()}},
        'trajectory': {**common, 'order': d['plant']['order'], **traj},
        'recorder': {'bag': str(bag), 'config_json': json.dumps(d, sort_keys=True),
                     'graph_json': json.dumps({'mode': mode, **(extra or {})}, sort_keys=True),
                     'source': source, 'use_sim_time': False,
                     # lockstep: the recorder's progress paces the plant (recorder_lag), so a
                     # 50 ms poll would cap the loop near recorder_lag / 50 ms; realtime keeps
                     # the default (<= 20 Hz of progress)
                     **({'poll_period': 0.01} if mode == 'lockstep' else {})},
    }
    if plant == 'driver':
        from .servo_driver import LINK_DEFAULTS  # noqa: PLC0415 - only for a drive

        # A drive has no ground truth: no truth topic, and the recorder's progress
        # (flow control, end of run) does not wait for one.
        del out['plant_sim']
        out = {'servo_driver': {**common, 'plant.order': d['plant']['order'], **flatten(d['safety'], 'safety'),
                                'port': str(port or ''), **LINK_DEFAULTS}, **out}
        out['recorder']['progress_topics'] = [TOPIC_STATE, TOPIC_COMMAND, TOPIC_DIAGNOSTICS]
    if plant == 'ros2_control':
        from .ros2_control_io import Ros2ControlSetup  # noqa: PLC0415 - sensor_msgs only for ros2_control

        setup = ros2_control or Ros2ControlSetup()
        hw = setup.parameters()
        bridge = {**common, 'plant.order': d['plant']['order'], **flatten(d['safety'], 'safety'), **hw}
        if setup.simulated:      # plant_sim plays the robot: JointState and command array, truth
            out['plant_sim'].update({'interface': 'ros2_control', **hw})
        else:                    # a real robot: no truth (as a drive)
            del out['plant_sim']
            out['recorder']['progress_topics'] = [TOPIC_STATE, TOPIC_COMMAND, TOPIC_DIAGNOSTICS]
        out = {'ros2_control_bridge': bridge, **out}
    if live is not None:
        out[LIVE_VIEW] = {'period': sc.period, 'estimates': len(d['plant']['regressors']) + 2, **live}
    return out


def write_params_file(params: dict[str, dict[str, Any]], path: Path) -> None:
    """Write a ROS 2 params file (``node: {ros__parameters: …}``).

    Args:
        params: node name -> parameters (:func:`node_parameters`).
        path: File to write (replaced if it exists).
    """
    doc = {name: {'ros__parameters': p} for name, p in params.items()}
    path.write_text(yaml.dump(doc, Dumper=_NoAliasDumper, sort_keys=False))


class _NoAliasDumper(yaml.SafeDumper):
    """rcl's params parser rejects YAML anchors/aliases, which shared lists would produce."""

    def ignore_aliases(self, data: Any) -> bool:
        return True
