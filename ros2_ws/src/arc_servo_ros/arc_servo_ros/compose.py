"""graph: plant_sim, arc_controller and trajectory as nodes of one process (``arc-servo run --compose``).

As a ROS component container runs them: one process, each node with its own name,
parameters (the same params file, section by node name) and topics, so the recorder and
every tool see the same graph as with separate processes. The recorder stays a process of
its own.

The three nodes run in one loop shaped like ros2_control's controller_manager (read,
update, write in one thread, on absolute deadlines) instead of an executor that wakes for
every message: Fast DDS delivers between writers and readers of one participant inside the
``write`` call, so the state a cycle publishes is in the controller's reader before the
loop asks for it, and the command before the plant's next cycle. Each cycle (realtime):
the plant takes the newest command and ticks (integrate, latch, publish state, truth and
timing), the trajectory publishes its burst when due, the controller takes the reference
samples and the state and publishes its command. Lockstep runs the same takes until none
is left, without deadlines, and takes the progress messages that pace the trajectory and
the plant (the recorder's) itself too. The executor (start stamp, parameter and lifecycle
services, /diagnostics, the lockstep start timer) gets a pass only when an
:class:`~arc_servo_ros.hotpath.ExecutorGate` finds work for it, checked at 20 Hz and
whenever the loop has nothing to do.
With ``arc_controller.trigger=timer`` the nodes take the executor path instead.
"""

from __future__ import annotations

import time
from typing import Any, Callable

from rclpy.executors import SingleThreadedExecutor

from .arc_controller import ArcControllerNode
from .common import run_node, spin_until
from .hotpath import SERVICE_PERIOD, Deadlines, ExecutorGate, Waiter, take_message
from .plant_sim import PlantSim
from .trajectory import TrajectoryNode

COMPOSED = ('plant_sim', 'arc_controller', 'trajectory')
"""The node names this process hosts (its own name: ``params_file.COMPOSED_PROCESS``)."""


def _controller_pass(ctrl: ArcControllerNode) -> bool:
    """Take the controller's queued reference samples, then its states (each computes); any taken?"""
    busy = False
    while (got := ctrl.desired.take()) is not None:
        ctrl.on_desired_raw(got[0])
        busy = True
    while (got := ctrl.states.take()) is not None:
        ctrl.on_state_raw(got[0])
        busy = True
    return busy


def _realtime(plant: PlantSim, ctrl: ArcControllerNode, traj: TrajectoryNode, executor: Any,
              stop: Callable[[], bool]) -> None:
    plant.deadlines = Deadlines(plant.period, time.monotonic() + max(-plant.gate.now(), 0.0))
    serve = next_traj = time.monotonic()
    plant.own_commands()
    gates = [ExecutorGate(plant, [plant.commands.subscription]),
             ExecutorGate(ctrl, [ctrl.states.subscription, ctrl.desired.subscription]), ExecutorGate(traj, [])]
    while not (stop() or plant.finished_run or plant.shut_down):
        plant.deadlines.sleep()
        while (got := plant.commands.take()) is not None:
            plant.on_command_raw(*got)
        plant.on_tick()
        now = time.monotonic()
        if now >= next_traj:
            next_traj = now + traj.publish_period
            traj.on_tick()
        _controller_pass(ctrl)
        if now >= serve:
            serve = now + SERVICE_PERIOD
            if any(g.ready() for g in gates):
                executor.spin_once(timeout_sec=0.0)


def _lockstep(plant: PlantSim, ctrl: ArcControllerNode, traj: TrajectoryNode, executor: Any,
              stop: Callable[[], bool]) -> None:
    # The loop takes every subscription of the step itself, the progress messages that pace
    # the trajectory and the recorder's (flow control) too: an executor pass over the three
    # managed nodes took 1.4 ms here (2.1 ms with its 1 ms timeout), and the earlier loop ran
    # one every 64 passes and at every idle pass, 18 % of a lockstep run's wall time
    # (2026-12-15). The executor now gets a pass only when an ExecutorGate finds work for it
    # (step 0's timer, services, /diagnostics), at most every SERVICE_PERIOD while busy.
    hot: dict[Any, list[Any]] = {plant: [plant.commands.subscription],
                                 ctrl: [ctrl.states.subscription, ctrl.desired.subscription], traj: []}
    paced = []
    for node, sub, on_msg in ((traj, traj.progress, traj.on_progress),
                              (plant, plant.recorder_progress, plant.on_recorder)):
        if sub is not None:
            paced.append((sub, on_msg))
            hot[node].append(sub)
    gates = [ExecutorGate(node, subs) for node, subs in hot.items()]
    waiter = Waiter(plant, [s for subs in hot.values() for s in subs])
    serve = 0.0
    passes = 0
    busy = False
    while not (stop() or plant.finished_run or plant.exit_code or plant.shut_down):
        passes += 1
        if not busy or passes % 16 == 0:      # progress: every 100 steps; the preview: >= 250 steps
            for sub, on_msg in paced:
                while (msg := take_message(sub)) is not None:
                    on_msg(msg)
        busy = _controller_pass(ctrl)
        while (got := plant.commands.take()) is not None:
            plant.on_command_raw(*got)        # applies it and publishes the next state
            busy = True
        if not busy:                          # waiting: for step 0, the reference or the recorder
            waiter.wait(0.001)
        now = time.monotonic()
        if not busy or now >= serve:
            serve = now + SERVICE_PERIOD
            if any(g.ready() for g in gates):
                executor.spin_once(timeout_sec=0.0)


def spin_composed(nodes: list[Any], stop: Callable[[], bool]) -> None:
    """Run plant_sim, arc_controller and trajectory in one loop until ``stop()`` (module docstring).

    Args:
        nodes: The three nodes, in the order of :data:`COMPOSED`.
        stop: True once SIGINT/SIGTERM arrived.
    """
    plant, ctrl, traj = nodes
    executor = SingleThreadedExecutor()
    for node in nodes:
        executor.add_node(node)
    if ctrl.trigger == 'timer':               # the comparison trigger: its timer needs the executor
        spin_until(executor, lambda: stop() or plant.exit_code != 0)
    else:
        plant.own_loop = traj.own_loop = True
        while not (stop() or all(n.gate.started for n in nodes)):
            executor.spin_once(timeout_sec=0.05)
        if plant.mode == 'realtime':
            _realtime(plant, ctrl, traj, executor, stop)
        else:
            _lockstep(plant, ctrl, traj, executor, stop)
        # done (or diverged): stay until SIGINT, so the writers outlive the delivery of the
        # last samples to the recorder
        while not (stop() or plant.exit_code != 0 or plant.shut_down):
            executor.spin_once(timeout_sec=SERVICE_PERIOD)
    for node in nodes:
        executor.remove_node(node)


def main(args: list[str] | None = None) -> int:
    """Console script ``graph``."""
    return run_node([PlantSim, ArcControllerNode, TrajectoryNode], args, loop=spin_composed)


if __name__ == '__main__':
    raise SystemExit(main())
