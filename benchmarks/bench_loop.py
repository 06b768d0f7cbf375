"""The loop nodes' own cost per lockstep step: plant_sim, arc_controller and trajectory alone.

Run after ``source scripts/env.sh``::

    python benchmarks/bench_loop.py [--duration 60] [--repeats 5] [--profile]

Each repeat runs, in a child process of its own (the graph's environment: its own
ROS_DOMAIN_ID, loopback discovery, the project's Fast DDS profile), the three loop nodes of
the paper scenario in lockstep in one process and one loop, exactly as ``arc-servo run
--compose`` does (``arc_servo_ros.compose.spin_composed``), but with no recorder, monitor
or launcher: the nodes start at once (``start_immediately``), the plant waits for no
reader but the controller and for no recorder progress, and no checkpoint is written. What
a step costs here is the nodes' own work, the math included, and rcl's publish and take
inside one process, without any delivery to another process; ``bench_graph.py`` measures
the whole graph and its transport floor.

It prints, per repeat and as medians with the machine and the date: steps per second of
wall time and CPU time per step (user + system of the process from step 1 to the end);
with ``--profile`` one more run under cProfile (CPU clock) and its 25 most expensive
functions (cProfile's own overhead inflates every figure of that run, so it is for the
shares, not the speed).
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import rclpy
from rclpy.parameter import Parameter

from arc_servo.scenario import load_scenario
from arc_servo_ros.arc_controller import ArcControllerNode
from arc_servo_ros.compose import spin_composed
from arc_servo_ros.params_file import node_parameters
from arc_servo_ros.plant_sim import PlantSim
from arc_servo_ros.supervisor import fresh_domain_id, graph_env
from arc_servo_ros.trajectory import TrajectoryNode


def child(duration: float, profile: bool) -> dict[str, float]:
    """Run the composed lockstep loop for ``duration`` s of simulated time; its figures."""
    rclpy.init()
    params = node_parameters(load_scenario('paper'), 'lockstep', duration, Path(tempfile.gettempdir()) / 'unused',
                             'bench_loop')
    nodes = []
    for cls, name in ((PlantSim, 'plant_sim'), (ArcControllerNode, 'arc_controller'), (TrajectoryNode, 'trajectory')):
        p = dict(params[name], start_immediately=True)
        for key in ('wait_matched', 'resume_file'):      # no monitor to match, no checkpoint
            p.pop(key, None)
        if name == 'plant_sim':
            p.update(state_subscribers=1, recorder_lag=0.0)     # the controller only; no recorder to pace it
        nodes.append(cls(parameter_overrides=[Parameter(k, value=v) for k, v in p.items()]))
    plant = nodes[0]
    first: list[tuple[float, float, int]] = []

    def stop() -> bool:
        if not first and plant.k > 0:                  # from step 1: start-up is not counted
            first.append((time.perf_counter(), time.process_time(), plant.k))
        return plant.finished_run or plant.exit_code != 0

    prof = cProfile.Profile(time.process_time) if profile else None
    if prof is not None:
        prof.enable()
    spin_composed(nodes, stop)
    if prof is not None:
        prof.disable()
    wall, cpu = time.perf_counter(), time.process_time()
    w0, c0, k0 = first[0]
    steps = plant.k - k0
    if plant.exit_code != 0 or steps <= 0:
        raise SystemExit(f'bench_loop: the loop stopped early (exit code {plant.exit_code}, {steps} steps)')
    if prof is not None:
        pstats.Stats(prof, stream=sys.stderr).sort_stats('tottime').print_stats(25)
    for node in nodes:
        node.destroy_node()
    rclpy.shutdown()
    return {'steps': steps, 'steps_per_s': steps / (wall - w0), 'cpu_us_per_step': (cpu - c0) / steps * 1e6,
            'real_time_factor': steps * plant.period / (wall - w0)}


def run(duration: float, profile: bool = False) -> dict[str, float]:
    """One repeat in a child process with the graph's environment."""
    proc = subprocess.run([sys.executable, __file__, '--child', '--duration', str(duration),
                           *(['--profile'] if profile else [])],
                          env=graph_env(fresh_domain_id()), capture_output=True, text=True, timeout=duration * 20 + 120)
    if proc.returncode != 0:
        raise SystemExit(f'bench_loop: the child exited {proc.returncode}: {proc.stderr.strip().splitlines()[-1:]}')
    if profile:
        print(proc.stderr[proc.stderr.find('   Ordered by'):] if '   Ordered by' in proc.stderr else proc.stderr)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--duration', type=float, default=60.0, help='simulated seconds per repeat')
    ap.add_argument('--repeats', type=int, default=5)
    ap.add_argument('--profile', action='store_true', help='one more run under cProfile: its top 25 functions')
    ap.add_argument('--child', action='store_true', help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.duration <= 0 or args.repeats < 1:
        ap.error('--duration must be > 0 and --repeats >= 1')
    if args.child:
        print(json.dumps(child(args.duration, args.profile)), flush=True)
        return 0
    rows = []
    for r in range(args.repeats):
        rows.append(run(args.duration))
        row = rows[-1]
        print(f'repeat {r + 1}: {row["steps_per_s"]:.0f} steps/s, {row["cpu_us_per_step"]:.1f} us CPU per step',
              flush=True)
    print(f'\n{os.uname().nodename}, {os.cpu_count()} cores, {time.strftime("%Y-%m-%d %H:%M")}: medians over '
          f'{len(rows)} repeats of {args.duration:g} s simulated, the three loop nodes in one process, no recorder:')
    print(f'  {statistics.median(r["steps_per_s"] for r in rows):.0f} steps/s '
          f'({statistics.median(r["real_time_factor"] for r in rows):.2f}x real time), '
          f'{statistics.median(r["cpu_us_per_step"] for r in rows):.1f} us CPU per step')
    if args.profile:
        print('\ncProfile of one more run (CPU clock; the profiler inflates every figure):')
        run(args.duration, profile=True)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
