"""``arc-servo replay``: a bag's state and reference played to a fresh arc_controller.

The bag_player node (:mod:`arc_servo_ros.bag_player`) plays them to the controller (or your
own), optionally checking the new commands against the recorded ones; this module starts
both, as the launcher starts a run. A lockstep replay is the run's chain, state -> command
-> next state, between the player and the controller: it gets ``arc-servo run``'s defaults
for lockstep (``--loop-cpu auto``, ``--sched-policy auto``: both on one CPU, the monitor on
the others, all under SCHED_BATCH; a 60 s bag in 15.5-19.2 s instead of 28.1-34.1 s,
2026-12-16, 3 pairs, docs/benchmarks.md).
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import Any

from arc_servo.bag import read_bag
from arc_servo.contract import TOPIC_COMMAND, TOPIC_DESIRED, TOPIC_STATE
from arc_servo.scenario import load_scenario

from .common import TOPIC_START, format_matched
from .launcher import LOCKSTEP_STALL, LaunchError, UsageError, live_view, resolve_loop_cpu
from .live import watched
from .monitor import start_monitor
from .params_file import LIVE_VIEW, node_parameters, write_params_file
from .supervisor import (
    MONITOR,
    Proc,
    batch_scheduling,
    cpu_placement,
    fresh_domain_id,
    graph_env,
    say,
    shut_down,
    start_node,
    watch,
    work_dir,
)


def replay(bag: Path, *, mode: str, rate: float = 1.0, loop: bool = False, start_offset: float = 0.0,
           clock: bool = False, check: bool = False, remaps: list[str] | None = None,
           controller: bool = True, progress: bool = True, timeout: float = 30.0,
           domain: int | None = None, live: str | None = None, live_rate: float | None = None) -> dict[str, Any]:
    """Re-run a fresh arc_controller against a bag's recorded state and reference.

    Args:
        bag: The bag (its custom_data configures the controller).
        mode: ``realtime`` (original timing) or ``lockstep``.
        rate: Realtime playback speed factor.
        loop: Play again at the end (realtime, not with ``check``).
        start_offset: Seconds of the recording to skip.
        clock: Publish /clock.
        check: Compare the new commands with the recorded ones.
        remaps: ROS remapping rules for the player (``/servo/state:=/other``).
        controller: Start arc_controller (False: bring your own, on ``domain``; the player
            waits for a subscriber of its (remapped) state topic).
        progress: Print progress.
        timeout: Seconds allowed for discovery.
        domain: ROS_DOMAIN_ID to play on (default: a fresh one).
        live: ``[HOST:]PORT`` of a Foxglove live view of the replay (``''``: its default), or
            None (:func:`arc_servo_ros.launcher.launch`'s ``live``).
        live_rate: Its messages per second and channel (0: every sample).

    Returns:
        The player's report (states sent, commands, ``max_abs_u_diff`` …).

    Raises:
        UsageError: The bag cannot be replayed, or ``start_offset`` lies past its end.
        LaunchError: A node died, discovery or the run timed out.
    """
    data = read_bag(bag)
    if data.config is None:
        raise UsageError(f'{bag}: no configuration in custom_data, cannot configure the controller')
    sc = load_scenario(data.config)
    if TOPIC_STATE not in data.topics or not len(data.topics[TOPIC_STATE]):
        raise UsageError(f'{bag}: no /servo/state in the bag, nothing to replay')
    st = data[TOPIC_STATE]['t']
    if start_offset >= st.max():
        raise UsageError(f'--start {start_offset:g} s: the recording ends at t = {st.max():.3f} s')
    duration = float(st.max() - max(st.min(), start_offset))
    view = live_view(live, live_rate)
    if view is not None and mode != 'realtime':
        # a lockstep player starts on its first matched state reader, which could be the view's
        raise UsageError('--live watches a realtime replay (the bag at its own timing), not --mode lockstep')
    domain = fresh_domain_id() if domain is None else domain
    env = graph_env(domain)
    work = work_dir()
    report = work / 'report.json'
    params = node_parameters(sc, mode, duration, work / 'unused_bag', 'replay', live=view)
    params = {'arc_controller': params['arc_controller'],
              'bag_player': {'bag': str(bag), 'mode': mode, 'rate': rate, 'loop': loop,
                             'start_offset': start_offset, 'clock': clock, 'check': check,
                             'report': str(report)},
              **({LIVE_VIEW: params[LIVE_VIEW]} if view is not None else {})}
    names = ['bag_player'] + (['arc_controller'] if controller else [])
    started = names + ([LIVE_VIEW] if view is not None else [])     # the view needs no start stamp
    endpoints = {TOPIC_START: (1, len(names))}
    if controller and not remaps:
        endpoints.update({TOPIC_STATE: (1, 1), TOPIC_DESIRED: (1, 1), TOPIC_COMMAND: (1, 1)})
    if not controller:
        state_topic = next((r.split(':=', 1)[1] for r in remaps or [] if r.startswith(TOPIC_STATE + ':=')),
                           TOPIC_STATE)
        endpoints[state_topic] = (1, 1)          # somebody must listen before t = 0
    if view is not None:
        endpoints = watched(endpoints)
    for name in names:      # each listens for the start stamp once its own endpoints are matched (StartGate)
        params[name]['wait_matched'] = format_matched(endpoints)
    params_file = work / 'params.yaml'
    write_params_file(params, params_file)
    procs: dict[str, Proc] = {}
    mon = None
    # the player stands in the plant's place of the chain (the view only watches realtime)
    cpus = cpu_placement(resolve_loop_cpu('auto', mode), os.sched_getaffinity(0), 'bag_player')
    batch = batch_scheduling('auto', mode)
    try:
        for name in started:
            extra = [a for r in (remaps or []) for a in ('-r', r)] if name == 'bag_player' else []
            procs[name] = start_node(name, f'arc_servo_ros.{name}', params_file=params_file, env=env, work=work,
                                     cpus=cpus.get(name), batch=batch, ros_args=extra)
        if not controller:
            say(progress, f'[replay] ROS_DOMAIN_ID={domain}: waiting up to {timeout:g} s for your '
                          f'controller to subscribe to {state_topic}')
        # progress in the bag's own t (from --start to the recording's end); the time
        # limit in wall seconds of playback
        mon = start_monitor(env, cpus=cpus.get(MONITOR), batch=batch, mode=mode, duration=duration,
                            timeout=timeout, progress=progress, endpoints=endpoints, stall=LOCKSTEP_STALL,
                            t_end=float(st.max()), label='replay',
                            wall_limit=(math.inf if loop else (float(st.max() - st.min()) / rate + 15.0)
                                        if mode == 'realtime' else None))

        def exited(p: Proc, rc: int) -> None:
            raise LaunchError(f'node {p.name} died (exit code {rc}) during the replay:\n{p.tail()}')

        watch(mon, procs, exited)
        if mon.returncode != 0:
            out = mon.stdout.read().decode() if mon.stdout else ''
            raise LaunchError(out.strip() or f'monitor exited with code {mon.returncode}')
        deadline = time.monotonic() + 5.0
        while not report.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        if not report.exists():
            raise LaunchError(f'bag_player wrote no report:\n{procs["bag_player"].tail()}')
        return json.loads(report.read_text())
    finally:
        shut_down(procs, started, monitor=mon, remove=(work,))
