"""Benchmark of ``arc-servo montecarlo`` across workers (a script, not a test).

Runs the same study (paper scenario, ``--n`` plants × ``--duration`` s, seed 1) with

1. one worker (this process),
2. a local process pool of 2 workers (``--workers 2``),
3. a local Dask cluster of 2 single-threaded worker processes on 127.0.0.1 (started before
   the clock starts; its start-up time is printed apart),

and prints plants/s, plant-steps/s and the scaling efficiency rate_k / (k · rate_1) of each,
with the machine, the date and the load average. Every run must give the same
``summary()`` (checked). Run on a quiet machine::

    PYTHONPATH=src .venv/bin/python benchmarks/bench_montecarlo.py [--n 2000] [--duration 20]
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import sys
import time

for _var in ('OMP_NUM_THREADS', 'OPENBLAS_NUM_THREADS', 'MKL_NUM_THREADS', 'NUMEXPR_NUM_THREADS'):
    os.environ.setdefault(_var, '1')

from arc_servo.analysis.montecarlo import run_montecarlo  # noqa: E402 - after pinning the thread pools
from arc_servo.scenario import load_scenario  # noqa: E402 - after pinning the thread pools


def main() -> int:
    """Run the three configurations and print the table."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--n', type=int, default=2000, help='plants (default 2000)')
    ap.add_argument('--duration', type=float, default=20.0, help='seconds per plant (default 20)')
    ap.add_argument('--shard-size', type=int, default=None, help='plants per shard (default: N / workers)')
    ap.add_argument('--no-dask', action='store_true', help='skip the Dask cluster')
    args = ap.parse_args()
    sc = load_scenario('paper')
    sc = sc.with_overrides(run={'transient': min(sc.run.transient, args.duration / 2)})
    print(f'{datetime.datetime.now().astimezone():%Y-%m-%d %H:%M %Z}, {platform.node()}, python '
          f'{platform.python_version()}, {os.cpu_count()} cpus, load average '
          f'{" ".join(f"{v:.2f}" for v in os.getloadavg())}')
    print(f'paper scenario, {args.n} plants x {args.duration:g} s, seed 1')
    runs: list[tuple[str, int, str | None]] = [('this process', 1, None), ('process pool', 2, None)]
    cluster = None
    if not args.no_dask:
        from distributed import LocalCluster  # noqa: PLC0415 - optional: the cluster extra

        t0 = time.perf_counter()
        cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host='127.0.0.1',
                               dashboard_address=None)
        print(f'Dask LocalCluster of 2 workers started in {time.perf_counter() - t0:.1f} s '
              f'at {cluster.scheduler_address}')
        runs.append(('Dask LocalCluster', 2, cluster.scheduler_address))
    base = None
    ref = None
    print(f'{"where":<20}{"workers":>8}{"wall s":>9}{"plants/s":>11}{"plant-steps/s":>15}{"efficiency":>12}')
    try:
        for name, workers, address in runs:
            t0 = time.perf_counter()
            res = run_montecarlo(sc, args.n, 1, args.duration, 0, workers=workers, scheduler=address,
                                 shard_size=args.shard_size)
            wall = time.perf_counter() - t0
            rate = args.n / wall
            base = base or rate
            if ref is None:
                ref = res.summary()
            assert res.summary() == ref, f'{name}: the summary differs from one worker\'s'
            print(f'{name:<20}{workers:>8}{wall:>9.2f}{rate:>11.1f}{rate * res.steps:>15.3g}'
                  f'{rate / (workers * base):>12.2f}')
    finally:
        if cluster is not None:
            cluster.close()
    return 0


if __name__ == '__main__':
    sys.exit(main())
