"""Node-graph benchmark: realtime loop against a bare rclpy echo loop, CPU per node, lockstep speed.

Run after ``source scripts/env.sh``::

    python benchmarks/bench_graph.py [--duration 10] [--repeats 3] [--rt-priority 50] [--no-driver] [--live]

Each repeat runs, one after the other (never two timing jobs at once):

1. the bare two-process echo loop (benchmarks/echo_node.py) for ``duration`` s;
2. ``arc-servo run --mode realtime`` on the paper scenario for ``duration`` s;
3. the same with ``--compose`` (plant_sim, arc_controller, trajectory in one process);
4. ``arc-servo run --mode lockstep`` for ``duration`` s of simulated time, and composed;
5. the driver path: ``arc-servo device`` on a pty and ``arc-servo run --plant driver``;
6. the transport floor (benchmarks/floor_node.py): the same processes, topics, QoS and
   loop shapes with no math, no checks, no /diagnostics and no bag, realtime and lockstep,
   separate and composed, and the driver path's (a drive with no plant on a pty, a driver
   with servo_driver's two threads): what rclpy, Fast DDS and the pty cost for this
   topology on the machine, on the CPUs and under the policy ``arc-servo run`` would give
   the same processes (``--loop-cpu auto``: lockstep pinned; ``--sched-policy auto``:
   lockstep under SCHED_BATCH; with ``--rt-priority``, SCHED_FIFO from exec by ``chrt``,
   where the graph's nodes take it at t = 0: the same from then on);
7. with ``--live``: the realtime graph of (2) again with ``--live`` (the Foxglove view,
   hosted by the recorder) and a viewer subscribed to every channel all the time (a
   WebSocket client in a thread of this process, as Foxglove would be; its own CPU is not the
   graph's), for the graph's CPU and on-time fraction beside (2)'s.

It prints the on-time fraction and the state→command latency median of (1) and (2) and
their ratios measured in the same repeat, the plant's achieved state rate, the lockstep
real-time factors, the graph's figures over the floor's of the same repeat, and the CPU
of every process in cores (user + system from /proc over the steady part of each run: 1 s
after the plant side logged its start, for ``duration`` - 2 s), then the medians over the
repeats with the machine and the date. Every process gets its own ROS_DOMAIN_ID and loopback-only discovery.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Sequence

from arc_servo_ros.launcher import resolve_loop_cpu
from arc_servo_ros.params_file import COMPOSED_PROCESS
from arc_servo_ros.supervisor import batch_scheduling, cpu_placement, fresh_domain_id, graph_env, preexec

HERE = Path(__file__).resolve().parent


def _env() -> dict[str, str]:
    """A fresh domain with the graph's environment (loopback discovery, the project's Fast DDS profile)."""
    return graph_env(fresh_domain_id())


def _chrt(prio: int) -> list[str]:
    return ['chrt', '-f', str(prio)] if prio > 0 else []


def echo(duration: float, prio: int) -> dict[str, float]:
    """Bare echo loop: on-time fraction, round-trip latency and CPU (same priority as the graph)."""
    env = _env()
    pong = subprocess.Popen([*_chrt(prio), sys.executable, str(HERE / 'echo_node.py'), 'pong', str(duration)],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        out = subprocess.run([*_chrt(prio), sys.executable, str(HERE / 'echo_node.py'), 'ping', str(duration)],
                             env=env, capture_output=True, text=True, timeout=duration + 60, check=True).stdout
    finally:
        pong.terminate()
        pong_out, _ = pong.communicate(timeout=10)
    res = json.loads(out.strip().splitlines()[-1])
    lines = pong_out.strip().splitlines()
    res['cpu_pong'] = json.loads(lines[-1])['cpu_pong'] if lines else math.nan
    return res


def driver(duration: float, work: Path, prio: int) -> dict[str, object]:
    """The driver path: ``arc-servo device`` on a pty and ``arc-servo run --plant driver``."""
    link = work / f'tty_{time.time_ns()}'
    env = _env()
    dev = subprocess.Popen([*_chrt(prio), sys.executable, '-m', 'arc_servo.cli', 'device', '--link', str(link)],
                           env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 20
        while not link.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        return graph('realtime', duration, work, prio, ['--plant', 'driver', '--port', str(link)], env=env,
                     extra_pids=[dev.pid])
    finally:
        dev.send_signal(signal.SIGINT)
        dev.wait(20)


_TICK = os.sysconf('SC_CLK_TCK')
NODES = ('plant_sim', 'arc_controller', 'trajectory', 'recorder', 'servo_driver', 'compose', 'monitor', 'device')
"""Process names in the CPU table (``compose``: the composed loop nodes, ``device``: the virtual drive)."""


def _descendants(root: int) -> list[int]:
    """Every live process under ``root`` (from /proc's parent links)."""
    children: dict[int, list[int]] = {}
    for d in Path('/proc').iterdir():
        if d.name.isdigit():
            try:
                ppid = int((d / 'stat').read_text().rsplit(')', 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(d.name))
    out, todo = [], [root]
    while todo:
        pid = todo.pop()
        out.append(pid)
        todo.extend(children.get(pid, ()))
    return out


def _name(pid: int) -> str | None:
    """Node name of a project process from its command line, or None."""
    try:
        cmd = (Path('/proc') / str(pid) / 'cmdline').read_bytes().split(b'\0')
    except OSError:
        return None
    words = [w.decode(errors='replace') for w in cmd if w]
    for w in words:
        for node in NODES:
            if w.endswith(f'/{node}') or w.endswith(f'.{node}') or w == node:
                return node
    if any(w == 'monitor' for w in words):
        return 'monitor'
    return None


def cpu_seconds(root: int, extra: Sequence[int] = ()) -> dict[str, float]:
    """User + system CPU seconds of each named process under ``root`` (and under ``extra``)."""
    out: dict[str, float] = {}
    for pid in [p for r in (root, *extra) for p in _descendants(r)]:
        name = _name(pid)
        if name is None:
            continue
        out[name] = out.get(name, 0.0) + _proc_cpu(pid)
    return out


def _loop_started(root: int) -> bool:
    """Whether the plant side has logged its start (its stdout is its log file)."""
    for pid in _descendants(root):
        if _name(pid) in ('plant_sim', 'servo_driver', 'compose'):
            try:
                log = Path(os.readlink(f'/proc/{pid}/fd/1'))
                if 'start:' in log.read_text(errors='replace'):
                    return True
            except OSError:
                continue
    return False


def graph(mode: str, duration: float, work: Path, prio: int, extra: Sequence[str] = (),
          env: dict[str, str] | None = None, extra_pids: Sequence[int] = ()) -> dict[str, object]:
    """One ``arc-servo run``; returns its metrics.json with ``cpu`` (cores per process, steady state).

    The CPU window starts 1 s after the plant side logged its start and lasts
    ``duration`` - 2 s, so discovery, start-up and the end of the run are not in it.
    """
    bag = work / f'{mode}_{time.time_ns()}'
    proc = subprocess.Popen([sys.executable, '-m', 'arc_servo.cli', 'run', '--mode', mode, '--duration',
                             str(duration), '--bag', str(bag), '--quiet', '--no-figures', '--rt-priority', str(prio),
                             *extra], env=env or _env(), stdout=subprocess.DEVNULL)
    cpu: dict[str, float] = {}
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None and not _loop_started(proc.pid):
            time.sleep(0.05)
        window = duration - 2.0
        if window > 0 and proc.poll() is None and mode == 'realtime':
            time.sleep(1.0)
            a = cpu_seconds(proc.pid, extra_pids)
            time.sleep(window)
            b = cpu_seconds(proc.pid, extra_pids)
            cpu = {k: (b[k] - a.get(k, 0.0)) / window for k in b}
            cpu['total'] = sum(cpu.values())
        proc.wait(timeout=duration * 60 + 120)
    finally:
        if proc.poll() is None:
            proc.kill()
    if proc.returncode != 0:
        raise SystemExit(f'arc-servo run {mode} {" ".join(extra)} exited {proc.returncode}')
    metrics = json.loads((bag / 'metrics.json').read_text())
    metrics['cpu'] = cpu
    return metrics


def _proc_cpu(pid: int) -> float:
    """User + system CPU seconds of one process (0 once it is gone)."""
    try:
        f = (Path('/proc') / str(pid) / 'stat').read_text().rsplit(')', 1)[1].split()
    except OSError:
        return 0.0
    return (int(f[11]) + int(f[12])) / _TICK


FLOOR_AS = {'plant': 'plant_sim', 'controller': 'arc_controller', 'composed': COMPOSED_PROCESS}
"""The graph's process whose CPU placement (``supervisor.cpu_placement``) a floor role gets, where
its name differs (``trajectory`` and ``recorder`` are the same)."""

FLOOR_ROLES = {'separate': ('recorder', 'trajectory', 'controller', 'plant'), 'composed': ('recorder', 'composed'),
               'driver': ('recorder', 'trajectory', 'controller', 'device', 'driver')}
"""The floor's processes per layout, started in this order (the plant side last: it waits for its readers)."""


def floor(mode: str, duration: float, prio: int, layout: str, work: Path | None = None) -> dict[str, Any]:
    """The graph's topology with nothing but its messages (floor_node.py): the plant side's figures and CPU.

    CPU per process over the same window as :func:`graph`'s (1 s after the loop began, for
    ``duration`` - 2 s), realtime only.

    Args:
        mode: realtime or lockstep (the driver path: realtime).
        duration: Seconds (simulated in lockstep).
        prio: SCHED_FIFO priority (0: normal scheduling).
        layout: A key of :data:`FLOOR_ROLES`.
        work: Directory for the driver path's pty link (needed for ``driver``).

    Returns:
        The plant side's JSON line (cycles, state rate, on-time fraction, latency median;
        lockstep: steps per second) with ``cpu``: cores per process and ``total``.

    Raises:
        SystemExit: The plant side did not start or failed (its output is in the message).
    """
    if layout == 'driver' and work is None:
        raise ValueError('the driver layout needs a work directory for its pty link')
    env = _env()
    procs: dict[str, subprocess.Popen[str]] = {}
    link = [str(work / f'floor_tty_{time.time_ns()}')] if layout == 'driver' and work is not None else []
    # the CPUs and the policy `arc-servo run` gives the same processes by default (like with like)
    placement = cpu_placement(resolve_loop_cpu('auto', mode), os.sched_getaffinity(0))
    batch = prio <= 0 and batch_scheduling('auto', mode)
    try:
        for role in FLOOR_ROLES[layout]:
            procs[role] = subprocess.Popen([*_chrt(prio), sys.executable, str(HERE / 'floor_node.py'), role, mode,
                                            str(duration), *link], env=env, stdout=subprocess.PIPE,
                                           stderr=subprocess.DEVNULL, text=True,
                                           preexec_fn=preexec(None, placement.get(FLOOR_AS.get(role, role)), batch))
        side = procs[FLOOR_ROLES[layout][-1]]
        assert side.stdout is not None
        if side.stdout.readline().strip() != 'start':
            raise SystemExit(f'floor {mode}: the plant side did not start: {side.stdout.read()}')
        cpu: dict[str, float] = {}
        window = duration - 2.0
        if mode == 'realtime' and window > 0:
            time.sleep(1.0)
            a = {r: _proc_cpu(p.pid) for r, p in procs.items()}
            time.sleep(window)
            cpu = {r: (_proc_cpu(p.pid) - a[r]) / window for r, p in procs.items()}
            cpu['total'] = sum(cpu.values())
        out = side.stdout.readline()
        if side.wait(duration * 30 + 60) != 0 or not out:
            raise SystemExit(f'floor {mode}: the plant side exited {side.returncode}: {out}')
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.terminate()
        for p in procs.values():
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
    res = json.loads(out)
    res['cpu'] = cpu
    return res


def viewer(port: int, stop: threading.Event, seen: dict[str, Any]) -> None:
    """A Foxglove client: connect (retrying while the server comes up), subscribe to every channel, count."""
    from websockets.exceptions import ConnectionClosed, InvalidHandshake  # noqa: PLC0415 - only with --live
    from websockets.sync.client import connect  # noqa: PLC0415 - only with --live

    while not stop.is_set():
        try:
            ws = connect(f'ws://127.0.0.1:{port}', subprotocols=['foxglove.sdk.v1'], open_timeout=1.0)
            break
        except (OSError, InvalidHandshake, TimeoutError):
            time.sleep(0.1)
    else:
        return
    with ws:
        while not stop.is_set():
            try:
                frame = ws.recv(timeout=0.5)
            except TimeoutError:
                continue
            except ConnectionClosed:
                break
            if isinstance(frame, str):
                op = json.loads(frame)
                if op.get('op') == 'advertise':
                    subs = [{'id': i + 1 + seen['channels'], 'channelId': ch['id']}
                            for i, ch in enumerate(op['channels'])]
                    seen['channels'] += len(subs)
                    ws.send(json.dumps({'op': 'subscribe', 'subscriptions': subs}))
            else:
                seen['messages'] += 1


def live_graph(duration: float, work: Path, prio: int) -> dict[str, object]:
    """The realtime graph with ``--live`` and a viewer subscribed to every channel."""
    with socket.socket() as s:        # a free loopback port for the view
        s.bind(('127.0.0.1', 0))
        port = s.getsockname()[1]
    stop, seen = threading.Event(), {'channels': 0, 'messages': 0}
    client = threading.Thread(target=viewer, args=(port, stop, seen), daemon=True)
    client.start()
    try:
        metrics = graph('realtime', duration, work, prio, ['--live', f'127.0.0.1:{port}'])
    finally:
        stop.set()
        client.join(5)
    if not seen['channels'] or not seen['messages']:
        raise SystemExit(f'the viewer got nothing from the live view: {seen}')
    metrics['viewer'] = seen
    return metrics


def _cpu_line(cpu: dict[str, float]) -> str:
    parts = ', '.join(f'{k} {v:.3f}' for k, v in cpu.items() if k != 'total')
    return f'{parts}; total {cpu.get("total", math.nan):.3f}'


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--duration', type=float, default=10.0)
    ap.add_argument('--repeats', type=int, default=3)
    ap.add_argument('--rt-priority', type=int, default=0,
                    help='SCHED_FIFO priority for the echo processes and the loop nodes (0: normal)')
    ap.add_argument('--no-driver', action='store_true', help='skip the driver path (virtual drive on a pty)')
    ap.add_argument('--live', action='store_true',
                    help='also run the realtime graph with --live (Foxglove view) in each repeat: its CPU, on time')
    args = ap.parse_args()
    prio = args.rt_priority
    rows = []
    cpus: dict[str, list[dict[str, float]]] = {}
    with tempfile.TemporaryDirectory(prefix='bench_graph_') as tmp:
        for r in range(args.repeats):
            e = echo(args.duration, prio)
            runs = {'realtime': graph('realtime', args.duration, Path(tmp), prio),
                    'composed': graph('realtime', args.duration, Path(tmp), prio, ['--compose']),
                    'lockstep': graph('lockstep', args.duration, Path(tmp), prio),
                    'lockstep_composed': graph('lockstep', args.duration, Path(tmp), prio, ['--compose'])}
            fl = {(mode, comp): floor(mode, args.duration, prio, 'composed' if comp else 'separate')
                  for mode in ('realtime', 'lockstep') for comp in (False, True)}
            if not args.no_driver:
                runs['driver'] = driver(args.duration, Path(tmp), prio)
                fl['driver'] = floor('realtime', args.duration, prio, 'driver', Path(tmp))
            if args.live:
                runs['live'] = live_graph(args.duration, Path(tmp), prio)
            g, ls = runs['realtime'], runs['lockstep']
            loop = g['loop']
            row = {
                'echo_on_time': e['on_time_fraction'], 'echo_latency_ms': e['latency_median'] * 1e3,
                'echo_cpu': e['cpu_ping'] + e['cpu_pong'],
                'graph_on_time': loop['on_time_fraction'], 'graph_latency_ms': loop['latency']['median'] * 1e3,
                'graph_latency_p99_ms': loop['latency']['p99'] * 1e3, 'graph_missed': loop['missed_cycles'],
                'graph_stalls': loop['stalls']['count'], 'graph_e_max': g['e_max_abs'],
                'state_rate': loop['rates']['/servo/state'], 'graph_cpu': g['cpu'].get('total', math.nan),
                'lockstep_rtf': ls['real_time_factor'], 'lockstep_e_max': ls['e_max_abs'],
                'composed_on_time': runs['composed']['loop']['on_time_fraction'],
                'composed_state_rate': runs['composed']['loop']['rates']['/servo/state'],
                'composed_latency_ms': runs['composed']['loop']['latency']['median'] * 1e3,
                'composed_cpu': runs['composed']['cpu'].get('total', math.nan),
                'lockstep_composed_rtf': runs['lockstep_composed']['real_time_factor'],
                'floor_on_time': fl['realtime', False]['on_time_fraction'],
                'floor_state_rate': fl['realtime', False]['state_rate'],
                'floor_stalls': fl['realtime', False]['stalls'],
                'floor_latency_ms': fl['realtime', False]['latency_median'] * 1e3,
                'floor_cpu': fl['realtime', False]['cpu'].get('total', math.nan),
                'floor_composed_on_time': fl['realtime', True]['on_time_fraction'],
                'floor_composed_cpu': fl['realtime', True]['cpu'].get('total', math.nan),
                'floor_lockstep_rtf': fl['lockstep', False]['real_time_factor'],
                'floor_lockstep_composed_rtf': fl['lockstep', True]['real_time_factor'],
            }
            if 'driver' in runs:
                dl = runs['driver']['loop']
                row.update(driver_on_time=dl['on_time_fraction'],
                           driver_cpu=runs['driver']['cpu'].get('total', math.nan),
                           driver_state_rate=dl['rates']['/servo/state'],
                           floor_driver_on_time=fl['driver']['on_time_fraction'],
                           floor_driver_state_rate=fl['driver']['state_rate'],
                           floor_driver_cpu=fl['driver']['cpu'].get('total', math.nan))
                row['driver_on_time_over_floor'] = row['driver_on_time'] / row['floor_driver_on_time']
            if 'live' in runs:
                lc = runs['live']['cpu']
                row.update(live_on_time=runs['live']['loop']['on_time_fraction'],
                           live_recorder_cpu=lc.get('recorder', math.nan) - g['cpu'].get('recorder', math.nan),
                           live_extra_cpu=lc.get('total', math.nan) - row['graph_cpu'],
                           live_messages=runs['live']['viewer']['messages'] / args.duration)
            row['on_time_ratio'] = row['graph_on_time'] / row['echo_on_time']
            row['latency_ratio'] = row['graph_latency_ms'] / row['echo_latency_ms']
            row['composed_on_time_ratio'] = row['composed_on_time'] / row['echo_on_time']
            row['floor_on_time_ratio'] = row['floor_on_time'] / row['echo_on_time']
            row['cpu_over_floor'] = row['graph_cpu'] / row['floor_cpu']
            row['on_time_over_floor'] = row['graph_on_time'] / row['floor_on_time']
            row['lockstep_over_floor'] = row['lockstep_rtf'] / row['floor_lockstep_rtf']
            row['composed_cpu_over_floor'] = row['composed_cpu'] / row['floor_composed_cpu']
            row['lockstep_composed_over_floor'] = row['lockstep_composed_rtf'] / row['floor_lockstep_composed_rtf']
            rows.append(row)
            cpus.setdefault('echo', []).append({'ping': e['cpu_ping'], 'pong': e['cpu_pong'],
                                                'total': e['cpu_ping'] + e['cpu_pong']})
            for name in ('realtime', 'composed', 'driver', 'live'):
                if name in runs:
                    cpus.setdefault(name, []).append(runs[name]['cpu'])
            cpus.setdefault('floor', []).append(fl['realtime', False]['cpu'])
            cpus.setdefault('floor composed', []).append(fl['realtime', True]['cpu'])
            if 'driver' in fl:
                cpus.setdefault('floor driver', []).append(fl['driver']['cpu'])
            print(f'repeat {r + 1}: ' + ', '.join(f'{k}={v:.4g}' for k, v in row.items()), flush=True)
    med = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
    print(f'\n{os.uname().nodename}, {os.cpu_count()} cores, {time.strftime("%Y-%m-%d")}: medians over', len(rows),
          'repeats of', args.duration, 's, SCHED_FIFO priority', prio if prio else 'off (normal scheduling)', ':')
    print(f'  bare echo      : on time {med["echo_on_time"]:.4f}, '
          f'round-trip latency median {med["echo_latency_ms"]:.3f} ms')
    print(f'  realtime graph : on time {med["graph_on_time"]:.4f}, state->command latency median '
          f'{med["graph_latency_ms"]:.3f} ms (p99 {med["graph_latency_p99_ms"]:.3f} ms), '
          f'missed cycles {med["graph_missed"]:.0f}, stalls {med["graph_stalls"]:.0f}, '
          f'max|e| {med["graph_e_max"]:.3g}, '
          f'state rate {med["state_rate"]:.1f} Hz (target >= 995)')
    print(f'  ratios (same repeat): on time {med["on_time_ratio"]:.3f} (target >= 0.99), '
          f'latency {med["latency_ratio"]:.3f} (target <= 1.3)')
    if 'driver_on_time' in med:
        print(f'  driver path    : on time {med["driver_on_time"]:.4f} (target >= 0.95), '
              f'state rate {med["driver_state_rate"]:.1f} Hz, {med["driver_cpu"]:.3f} cores; its floor: on time '
              f'{med["floor_driver_on_time"]:.4f}, state rate {med["floor_driver_state_rate"]:.1f} Hz, '
              f'{med["floor_driver_cpu"]:.3f} cores; driver / floor on time {med["driver_on_time_over_floor"]:.3f}')
    print(f'  composed graph : on time {med["composed_on_time"]:.4f} (ratio {med["composed_on_time_ratio"]:.3f}), '
          f'latency median {med["composed_latency_ms"]:.3f} ms, state rate {med["composed_state_rate"]:.1f} Hz')
    print(f'  transport floor: on time {med["floor_on_time"]:.4f} (ratio {med["floor_on_time_ratio"]:.3f}), '
          f'latency median {med["floor_latency_ms"]:.3f} ms, '
          f'state rate {med["floor_state_rate"]:.1f} Hz, stalls {med["floor_stalls"]:.0f}, '
          f'{med["floor_cpu"]:.3f} cores; '
          f'composed on time '
          f'{med["floor_composed_on_time"]:.4f}, {med["floor_composed_cpu"]:.3f} cores; lockstep '
          f'{med["floor_lockstep_rtf"]:.2f}x, composed {med["floor_lockstep_composed_rtf"]:.2f}x')
    print(f'  graph / floor (same repeat): CPU {med["cpu_over_floor"]:.2f}, on time {med["on_time_over_floor"]:.3f}, '
          f'lockstep {med["lockstep_over_floor"]:.2f}; composed: CPU {med["composed_cpu_over_floor"]:.2f}, '
          f'lockstep {med["lockstep_composed_over_floor"]:.2f}')
    if 'live_on_time' in med:
        print(f'  with --live    : on time {med["live_on_time"]:.4f} (without: {med["graph_on_time"]:.4f}), '
              f'recorder {med["live_recorder_cpu"]:+.3f} cores, whole graph {med["live_extra_cpu"]:+.3f} cores '
              f'(target <= 0.1 extra), a viewer on every channel got {med["live_messages"]:.0f} messages/s')
    print(f'  lockstep graph : {med["lockstep_rtf"]:.2f}x real time (target >= 4), max|e| {med["lockstep_e_max"]:.3g}; '
          f'composed {med["lockstep_composed_rtf"]:.2f}x (target >= 10)')
    print('  CPU (cores, steady state, median per process over the repeats):')
    for name, per in cpus.items():
        keys = list(dict.fromkeys(k for c in per for k in c))
        mc = {k: statistics.median(c.get(k, 0.0) for c in per) for k in keys}
        target = ' (target <= 0.6)' if name in ('realtime', 'composed') else ''
        print(f'    {name:12s}: {_cpu_line(mc)}{target}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
