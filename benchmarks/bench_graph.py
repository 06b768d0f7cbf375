"""Node-graph benchmark: realtime loop against a bare rclpy echo loop, and lockstep speed.

Run after ``source scripts/env.sh``::

    python benchmarks/bench_graph.py [--duration 10] [--repeats 3] [--rt-priority 50]

Each repeat runs, one after the other (never two timing jobs at once):

1. the bare two-process echo loop (benchmarks/echo_node.py) for ``duration`` s;
2. ``arc-servo run --mode realtime`` on the paper scenario for ``duration`` s;
3. ``arc-servo run --mode lockstep`` for ``duration`` s of simulated time.

It prints the on-time fraction and the state→command latency median of (1) and (2) and
their ratios measured in the same repeat, and the lockstep real-time factor, then the
medians over the repeats. Every process gets its own ROS_DOMAIN_ID and loopback-only
discovery.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['ROS_DOMAIN_ID'] = str(random.randint(1, 101))
    return env


def _chrt(prio: int) -> list[str]:
    return ['chrt', '-f', str(prio)] if prio > 0 else []


def echo(duration: float, prio: int) -> dict[str, float]:
    """Bare echo loop: on-time fraction and round-trip latency (same priority as the graph)."""
    env = _env()
    pong = subprocess.Popen([*_chrt(prio), sys.executable, str(HERE / 'echo_node.py'), 'pong', str(duration)],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        out = subprocess.run([*_chrt(prio), sys.executable, str(HERE / 'echo_node.py'), 'ping', str(duration)],
                             env=env, capture_output=True, text=True, timeout=duration + 60, check=True).stdout
    finally:
        pong.terminate()
        pong.wait(10)
    return json.loads(out.strip().splitlines()[-1])


def graph(mode: str, duration: float, work: Path, prio: int) -> dict[str, object]:
    """One ``arc-servo run``; returns its metrics.json."""
    bag = work / f'{mode}_{time.time_ns()}'
    subprocess.run([sys.executable, '-m', 'arc_servo.cli', 'run', '--mode', mode, '--duration', str(duration),
                    '--bag', str(bag), '--quiet', '--no-figures', '--rt-priority', str(prio)], env=_env(), check=True,
                   stdout=subprocess.DEVNULL, timeout=duration * 60 + 120)
    return json.loads((bag / 'metrics.json').read_text())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--duration', type=float, default=10.0)
    ap.add_argument('--repeats', type=int, default=3)
    ap.add_argument('--rt-priority', type=int, default=0,
                    help='SCHED_FIFO priority for the echo processes and the loop nodes (0: normal)')
    args = ap.parse_args()
    prio = args.rt_priority
    rows = []
    with tempfile.TemporaryDirectory(prefix='bench_graph_') as tmp:
        for r in range(args.repeats):
            e = echo(args.duration, prio)
            g = graph('realtime', args.duration, Path(tmp), prio)
            ls = graph('lockstep', args.duration, Path(tmp), prio)
            loop = g['loop']
            row = {
                'echo_on_time': e['on_time_fraction'], 'echo_latency_ms': e['latency_median'] * 1e3,
                'graph_on_time': loop['on_time_fraction'], 'graph_latency_ms': loop['latency']['median'] * 1e3,
                'graph_latency_p99_ms': loop['latency']['p99'] * 1e3, 'graph_missed': loop['missed_cycles'],
                'graph_stalls': loop['stalls']['count'], 'graph_e_max': g['e_max_abs'],
                'lockstep_rtf': ls['real_time_factor'], 'lockstep_e_max': ls['e_max_abs'],
            }
            row['on_time_ratio'] = row['graph_on_time'] / row['echo_on_time']
            row['latency_ratio'] = row['graph_latency_ms'] / row['echo_latency_ms']
            rows.append(row)
            print(f'repeat {r + 1}: ' + ', '.join(f'{k}={v:.4g}' for k, v in row.items()), flush=True)
    med = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
    print('\nmedians over', len(rows), 'repeats of', args.duration, 's, SCHED_FIFO priority',
          prio if prio else 'off (normal scheduling)', ':')
    print(f'  bare echo      : on time {med["echo_on_time"]:.4f}, round-trip latency median {med["echo_latency_ms"]:.3f} ms')
    print(f'  realtime graph : on time {med["graph_on_time"]:.4f}, state->command latency median '
          f'{med["graph_latency_ms"]:.3f} ms (p99 {med["graph_latency_p99_ms"]:.3f} ms), '
          f'missed cycles {med["graph_missed"]:.0f}, stalls {med["graph_stalls"]:.0f}, max|e| {med["graph_e_max"]:.3g}')
    print(f'  ratios (same repeat): on time {med["on_time_ratio"]:.3f} (target >= 0.99), '
          f'latency {med["latency_ratio"]:.3f} (target <= 1.3)')
    print(f'  lockstep graph : {med["lockstep_rtf"]:.2f}x real time (target >= 2), max|e| {med["lockstep_e_max"]:.3g}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
