"""ARC servo bench: adaptive robust control of a plant behind an unknown input backlash.

The ROS-free library of the project (no module here imports ``rclpy``, except
:mod:`arc_servo.cli.graph`, which starts node graphs). It implements the method of
"Adaptive Robust Control of Nonlinear Systems with Unknown Input Backlash" (ASME DSCC 2009,
doi 10.1115/DSCC2009-2656) once, for the ROS nodes, the simulators and the analysis alike.

Subpackages, by job:

- :mod:`arc_servo.model`: plant (1), backlash (2)-(5), parameter bounds, sensor, safety layer, reference.
- :mod:`arc_servo.control`: the ARC law (9)-(18), projection, robust term, baselines, the factory.
- :mod:`arc_servo.sim`: single and batch simulation, a result as a bag.
- :mod:`arc_servo.bag`: rosbag2 (MCAP) codec, writer, reader, repair.
- :mod:`arc_servo.hardware`: serial protocol, virtual servo drive.
- :mod:`arc_servo.analysis`: metrics, loop statistics, figures, comparisons, the baseline study, Monte Carlo.
- :mod:`arc_servo.cli`: the ``arc-servo`` command, one module per group of subcommands.

At the top: :mod:`~arc_servo.scenario` (YAML scenarios), :mod:`~arc_servo.limits` (the range
and meaning of every scenario field), :mod:`~arc_servo.contract` (the topic interface),
:mod:`~arc_servo.health` (the OK / WARN / ERROR rules of ``/diagnostics``),
:mod:`~arc_servo.errors` (the error classes), :mod:`~arc_servo.shm` (Fast DDS shared-memory
clean-up). The Theorem-1 envelope is :mod:`arc_servo.control.envelope`.
"""

__version__ = '0.1.0'

__all__ = ['__version__']
