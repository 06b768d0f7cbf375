"""Benchmark of the core simulator (a script, not a test).

Prints, as medians of repeats:

1. one 20 s paper run (:func:`arc_servo.simulate.simulate`): wall time, real-time factor
   (simulated seconds per wall second) and its ratio to the 50× target;
2. a batch of 1,000 plants × 20 s (:func:`~arc_servo.simulate.draw_parameters` with a fixed
   seed, :func:`~arc_servo.simulate.simulate_batch`): plant-steps per second, one plant-step
   being one control period of one plant including its RK4 substeps, and the ratio to the
   10⁷ target. This is the recording batch (every (K, N) signal kept), the kernel the Monte
   Carlo ran on before issue 13: the *before* figure;
3. the same plants through the Monte Carlo shard kernel
   (:func:`arc_servo.analysis.montecarlo.run_shard`: the same loop, each sample reduced to the
   per-plant metrics as it comes, nothing of size K × N kept): the *after* figure, for shards
   of ``--plants`` and of each ``--also-shard-size``, and its speed-up over 2.

Single core: thread pools are pinned to one thread before NumPy is imported. Run with::

    PYTHONPATH=src .venv/bin/python benchmarks/bench_core.py [--repeats 3] [--batch-duration 20]

If the batch is too slow for the time budget, pass a shorter ``--batch-duration``: the
rate is per plant-step and is printed as measured; the 20 s figure is then an
extrapolation (linear in duration, which holds since every step costs the same) and is
labelled as such.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import statistics
import sys
import time

for _var in ('OMP_NUM_THREADS', 'OPENBLAS_NUM_THREADS', 'MKL_NUM_THREADS', 'NUMEXPR_NUM_THREADS'):
    os.environ.setdefault(_var, '1')

import numpy as np  # noqa: E402 - after pinning the thread pools: NumPy reads them at import

from arc_servo.analysis.montecarlo import ShardTask, run_shard  # noqa: E402 - imports NumPy
from arc_servo.scenario import load_scenario  # noqa: E402 - imports NumPy
from arc_servo.sim.simulate import draw_parameters, simulate, simulate_batch  # noqa: E402 - imports NumPy

RTF_TARGET = 50.0
PLANT_STEPS_TARGET = 1e7
SEED = 20240601


def bench_single(repeats: int, duration: float) -> None:
    """Time the single-plant paper run."""
    sc = load_scenario('paper')
    simulate(sc, duration=0.1)   # warm-up: compiles the generated functions
    walls = [simulate(sc, duration=duration).wall_time for _ in range(repeats)]
    wall = statistics.median(walls)
    rtf = duration / wall
    print(f'single paper run, {duration:g} s at T = {sc.period * 1e3:g} ms, substeps = {sc.substeps}, '
          f'{repeats} repeats')
    print(f'  wall time        median {wall:.3f} s  (all: {", ".join(f"{w:.3f}" for w in walls)})')
    print(f'  real-time factor {rtf:.1f}x   ratio to the {RTF_TARGET:g}x target: {rtf / RTF_TARGET:.2f}')


def bench_batch(repeats: int, plants: int, duration: float, full: float, substeps: int | None = None) -> float:
    """Time a batch of plants drawn from the paper's boxes (``substeps`` overrides the scenario's)."""
    sc = load_scenario('paper')
    if substeps is not None:
        sc = sc.with_overrides(plant={'substeps': substeps})
    params = draw_parameters(sc, plants, np.random.default_rng(SEED))
    simulate_batch(sc, params, duration=0.01)   # warm-up
    steps = int(round(duration / sc.period))
    walls = []
    for _ in range(repeats):
        res = simulate_batch(sc, params, duration=duration)
        walls.append(res.wall_time)
        finite = np.isfinite(res.x[-1]).all(axis=0).mean()
        diverged = np.isfinite(res.extra['diverged_at']).mean()
    wall = statistics.median(walls)
    rate = plants * steps / wall
    print(f'batch: {plants} plants x {duration:g} s ({steps} steps, seed {SEED}), {repeats} repeats, '
          f'{sc.substeps} RK4 substeps per step')
    print(f'  wall time        median {wall:.2f} s  (all: {", ".join(f"{w:.2f}" for w in walls)})')
    print(f'  plant-steps/s    {rate:.3g}   ratio to the {PLANT_STEPS_TARGET:.0e} target: '
          f'{rate / PLANT_STEPS_TARGET:.3f}')
    print(f'  plants with a finite final state: {finite:.3f}; diverged: {diverged:.3f}')
    if duration != full:
        print(f'  NOTE: measured over {duration:g} s; {plants} x {full:g} s extrapolated linearly: '
              f'{wall * full / duration:.1f} s')
    return rate


def bench_shard(repeats: int, plants: int, duration: float, before: float) -> None:
    """Time the Monte Carlo shard kernel on ``plants`` plants (seed SEED); ``before``: the recording batch's rate."""
    sc = load_scenario('paper')
    sc = sc.with_overrides(run={'transient': min(sc.run.transient, duration / 2)})
    run_shard(ShardTask(sc.to_dict(), SEED, 0, 4, 0.01 + sc.run.transient))     # warm-up
    steps = int(round(duration / sc.period))
    walls = [run_shard(ShardTask(sc.to_dict(), SEED, 0, plants, duration)).wall_time for _ in range(repeats)]
    wall = statistics.median(walls)
    rate = plants * steps / wall
    print(f'shard kernel (Monte Carlo, streamed metrics): {plants} plants x {duration:g} s, {repeats} repeats')
    print(f'  wall time        median {wall:.2f} s  (all: {", ".join(f"{w:.2f}" for w in walls)})')
    print(f'  plant-steps/s    {rate:.3g}   speed-up over the recording batch of {before:.3g}: {rate / before:.2f}x')


def _cpu_model() -> str:
    try:
        with open('/proc/cpuinfo') as fh:
            return next((ln.split(':', 1)[1].strip() for ln in fh if ln.startswith('model name')), platform.processor())
    except OSError:
        return platform.processor() or '?'


def main() -> int:
    """Run both benchmarks and print the figures."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--repeats', type=int, default=3)
    ap.add_argument('--duration', type=float, default=20.0, help='single-run duration (s)')
    ap.add_argument('--plants', type=int, default=1000)
    ap.add_argument('--batch-duration', type=float, default=20.0)
    ap.add_argument('--batch-repeats', type=int, default=None, help='default: --repeats')
    ap.add_argument('--also-shard-size', type=int, nargs='*', default=[4000],
                    help='also time the shard kernel with shards of this many plants')
    ap.add_argument('--also-substeps', type=int, nargs='*', default=[1],
                    help='also time the batch with these RK4 substep counts (scenario default '
                         'unchanged; docs/integration.md: 1 substep is within 4.5e-12 of 256)')
    args = ap.parse_args()
    print(f'{datetime.datetime.now().astimezone():%Y-%m-%d %H:%M %Z}, {platform.node()}, {_cpu_model()}, '
          f'load average {" ".join(f"{v:.2f}" for v in os.getloadavg())}')
    print(f'python {platform.python_version()}, numpy {np.__version__}, {platform.machine()}, '
          f'affinity {len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else "?"} cpus, '
          f'OMP_NUM_THREADS={os.environ["OMP_NUM_THREADS"]}')
    t0 = time.perf_counter()
    bench_single(args.repeats, args.duration)
    reps = args.batch_repeats or args.repeats
    before = bench_batch(reps, args.plants, args.batch_duration, 20.0)
    for size in (args.plants, *args.also_shard_size):
        bench_shard(reps, size, args.batch_duration, before)
    for n_sub in args.also_substeps:
        bench_batch(args.batch_repeats or args.repeats, args.plants, args.batch_duration, 20.0, n_sub)
    print(f'total benchmark time {time.perf_counter() - t0:.0f} s')
    return 0


if __name__ == '__main__':
    sys.exit(main())
