"""The launcher's ROS side, in a short-lived process of its own, and ``arc-servo start``.

The monitor waits until the graph is matched, publishes the start stamp (t = 0), shows
progress and waits for the end of the run. It runs as ``python -m arc_servo_ros.monitor
'<the arguments of monitor() as JSON>'`` (:func:`start_monitor`), so that the launcher
itself is no DDS participant, maps no shared-memory segment, and can therefore remove
those a killed node leaves behind.
"""

from __future__ import annotations

import inspect
import json
import os
import subprocess
import sys
import time
from typing import TYPE_CHECKING, Any, Sequence

import rclpy
from rclpy.executors import SingleThreadedExecutor
from std_msgs.msg import Float64, Int64

from arc_servo import contract

from .common import (
    QOS_CONTROL,
    QOS_LATCHED,
    TOPIC_DONE,
    TOPIC_PROGRESS,
    TOPIC_RECORDER_PROGRESS,
    TOPIC_START,
    ros_env_defaults,
)
from .hotpath import Waiter, take_message
from .managed import bring_up
from .supervisor import preexec, say

if TYPE_CHECKING:
    from .ros2_control_io import Ros2ControlSetup


LOOP_ENDPOINTS = {contract.TOPIC_STATE: (1, 2), contract.TOPIC_COMMAND: (1, 2), contract.TOPIC_DESIRED: (1, 2)}
"""The loop's own topics, writer and readers (the loop partner and the recorder), each node's view.

``arc-servo params`` gives the loop nodes of a graph started by hand this ``wait_matched``
(the launcher gives the whole graph, :func:`expected_endpoints`): without it a node listened
for the stamp at once, so the loop could start before the controller was matched with the
plant (discovery takes 2-3 s here at times), and nothing recorded why a CI run of the
README's procedure answered 20 % of a 3 s run's states (2026-12-16). The readers count the
recorder: a writer matched with the recorder alone does not yet send to its loop partner.
Only these topics, so that a plant node written from the contract alone (no truth, no
timing topic) starts as well.
"""


def expected_endpoints(mode: str, plant: str = 'sim',
                       ros2_control: Ros2ControlSetup | None = None) -> dict[str, tuple[int, int]]:
    """What the run's graph must show before t = 0.

    Args:
        mode: ``realtime`` or ``lockstep`` (adds /clock).
        plant: ``sim``, ``driver`` (a drive publishes no truth) or ``ros2_control``.
        ros2_control: Its topics (``plant='ros2_control'``). Simulated, plant_sim's JointState
            publisher, command subscriber and truth are waited for too; a real robot's are not
            (it may come up after t = 0: the bridge waits for its states).

    Returns:
        topic -> (publishers, subscribers); /servo/start's subscribers are the nodes that
        listen once their own endpoints are matched (the loop nodes and the recorder,
        :class:`arc_servo_ros.common.StartGate`).
    """
    sim = plant == 'sim' or (plant == 'ros2_control' and ros2_control is not None and ros2_control.simulated)
    exp = {**LOOP_ENDPOINTS, contract.TOPIC_DIAGNOSTICS: (1, 1), contract.TOPIC_TRUTH: (1, 1) if sim else (0, 1),
           contract.TOPIC_PLANT_TIMING: (1, 1), TOPIC_START: (1, 4)}
    if plant == 'ros2_control' and ros2_control is not None:
        exp[ros2_control.state_topic] = (int(sim), 1)
        exp[ros2_control.command_topic] = (1, int(sim))
        exp[TOPIC_START] = (1, 4 + sim)            # the bridge in plant_sim's place, plant_sim if it plays the robot
    if mode == 'lockstep':
        exp[contract.TOPIC_CLOCK] = (1, 1)
    return exp


def monitor(mode: str, duration: float, timeout: float, progress: bool,
            endpoints: dict[str, tuple[int, int]] | None = None, *, stall: float,
            t_end: float | None = None, wall_limit: float | None = None, label: str = 'run',
            managed: Sequence[str] = ()) -> int:
    """The launcher's ROS side, in a process of its own (:func:`start_monitor`).

    Waits until every publisher/subscriber pair of the graph is matched, publishes the
    latched start stamp, shows progress, and returns when plant_sim reports the end of the
    run. Prints ``{"wall_time": …}`` on stdout, or an error message.

    Args:
        mode: ``realtime`` or ``lockstep``.
        duration: Experiment seconds the run covers.
        timeout: Seconds allowed for discovery.
        progress: Print progress to stderr.
        endpoints: Topic -> (publishers, subscribers) to wait for (default: the run's graph).
        stall: Lockstep: wall seconds without progress before the run is ended as stalled
            (the caller's: :data:`arc_servo_ros.launcher.LOCKSTEP_STALL` by default).
        t_end: The experiment t at which the run ends, shown with the progress t (default
            ``duration``; a replay from ``--start`` ends later).
        wall_limit: Wall seconds allowed for the run (default: ``duration`` + 15 s in
            realtime, 30 s + 50 per experiment second in lockstep).
        label: Prefix of the progress lines (``run``, ``replay``).
        managed: Managed nodes to configure and activate once the graph is matched, before
            the start stamp (:func:`arc_servo_ros.managed.bring_up`).

    Returns:
        0 on success, 4 if discovery timed out, 5 if the run did not finish in time, 6 if a
        managed node could not be brought up.
    """
    rclpy.init(args=['--ros-args', '--disable-rosout-logs'])
    node = rclpy.create_node('arc_servo_launcher')
    # one executor for the whole run: rclpy.spin_once(node) adds and removes the node on the
    # global executor at every call
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        start_pub = node.create_publisher(Int64, TOPIC_START, QOS_LATCHED)
        t_end = duration if t_end is None else t_end
        state = {'done': False, 't': t_end - duration, 'rec': -1.0}    # t: the newest progress

        def note(key: str, msg: Any) -> None:
            state[key] = True if key == 'done' else msg.data

        subs = {key: node.create_subscription(cls, topic, lambda m, key=key: note(key, m), qos)
                for key, cls, topic, qos in (('done', Int64, TOPIC_DONE, QOS_LATCHED),
                                             ('t', Float64, TOPIC_PROGRESS, QOS_CONTROL),
                                             ('rec', Float64, TOPIC_RECORDER_PROGRESS, QOS_CONTROL))}
        # After t = 0 the monitor takes these three itself, woken by one wait set: an executor
        # pass over the node cost 0.36 ms here, and ~90 of them a second (the progress
        # topics) made the monitor 0.031 core of the graph's (perf, 2026-12-15).
        waiter = Waiter(node, list(subs.values()))

        def wait(timeout: float) -> None:
            waiter.wait(timeout)
            for key, sub in subs.items():
                while (msg := take_message(sub)) is not None:
                    note(key, msg)

        # Wait for every publisher/subscriber pair, and for every node of the run to listen for
        # the start stamp, which it does only once its own endpoints are matched (StartGate);
        # the stamp is latched, but the writer's own match makes it arrive now, not late.
        deadline = time.monotonic() + timeout
        exp = expected_endpoints(mode) if endpoints is None else endpoints
        listeners = exp.get(TOPIC_START, (0, 0))[1]
        while True:
            missing = [f'{t} (pub {node.count_publishers(t)}/{np_}, sub {node.count_subscribers(t)}/{ns})'
                       for t, (np_, ns) in exp.items()
                       if node.count_publishers(t) < np_ or node.count_subscribers(t) < ns]
            if start_pub.get_subscription_count() < listeners and not missing:
                missing = [f'{TOPIC_START} (matched {start_pub.get_subscription_count()}/{listeners})']
            if not missing:
                break
            if time.monotonic() > deadline:
                print('graph not matched after {:.0f} s: {} (a node listens for {} only once its own endpoints '
                      'are matched: its log names those that are not)'.format(timeout, '; '.join(missing), TOPIC_START),
                      flush=True)
                return 4
            executor.spin_once(timeout_sec=0.05)
        # the managed nodes wait unconfigured: configure and activate them before t = 0
        failed = bring_up(node, executor, managed, timeout=timeout)
        if failed is not None:
            print(f'lifecycle: {failed}', flush=True)
            return 6
        t0 = node.get_clock().now().nanoseconds + (int(0.3e9) if mode == 'realtime' else 0)
        start_pub.publish(Int64(data=t0))
        domain = os.environ.get('ROS_DOMAIN_ID')
        say(progress, f'[{label}] graph matched on ROS_DOMAIN_ID={domain}; t = {t_end - duration:g} '
                      f'({mode}, {duration:g} s)')
        t_start = time.monotonic()
        limit = wall_limit if wall_limit is not None else (
            duration + 15.0 if mode == 'realtime' else 30.0 + 50.0 * duration)
        last_print = 0.0
        tty = sys.stderr.isatty()
        moved_t, moved_at = state['t'], t_start
        while not state['done']:
            wait(0.1)
            now = time.monotonic()
            if now - t_start > limit:
                print(f'run did not finish within {limit:.0f} s (the plant-side node never reported done)', flush=True)
                return 5
            if state['t'] != moved_t:
                moved_t, moved_at = state['t'], now
            elif mode == 'lockstep' and now - moved_at > stall:
                # simulated time waits for every command: one that never comes stops the run
                print(f'lockstep run stalled at t = {moved_t:.3f} s: no progress for {stall:g} s '
                      '(a step whose command never came; see the nodes\' logs)', flush=True)
                return 5
            if progress and now - last_print >= 1.0:
                last_print = now
                # one line rewritten in a terminal; a line per second in a log or a pipe
                say(progress, f'[{label}] t = {state["t"]:6.2f} / {t_end:.2f} s   '
                              f'(wall {now - t_start:5.1f} s)', end='\r' if tty else '\n')
        wall = time.monotonic() - t_start
        if tty:
            say(progress, '')
        # The writers must outlive the delivery of their last samples: a stopped process
        # takes its unsent history with it. So wait until the recorder holds every loop
        # topic up to the plant's last step (the final progress precedes done).
        if node.count_publishers(TOPIC_RECORDER_PROGRESS):
            settle = time.monotonic() + 0.2
            while time.monotonic() < settle:
                wait(0.02)
            deadline = time.monotonic() + 20.0
            moved_rec, moved_at = state['rec'], time.monotonic()
            while state['rec'] < state['t'] - 1e-9 and time.monotonic() < deadline:
                wait(0.05)
                if state['rec'] != moved_rec:
                    moved_rec, moved_at = state['rec'], time.monotonic()
                elif mode == 'realtime' and time.monotonic() - moved_at > 1.0:
                    # Realtime loop readers are best effort: the controller may never answer
                    # the last state (lost, or skipped), so its topics need not reach the
                    # plant's last t; a recorder at normal pace has all the rest within 1 s.
                    break
            if state['rec'] < state['t'] - (0.05 if mode == 'realtime' else 1e-9):
                print(f'warning: the recorder holds data up to t = {state["rec"]:.3f} s only '
                      f'(plant reached {state["t"]:.3f} s)', file=sys.stderr, flush=True)
        print(json.dumps({'wall_time': wall}), flush=True)
        return 0
    finally:
        node.destroy_node()
        rclpy.shutdown()


def publish_start(delay: float, linger: float, expect: int = 0, timeout: float = 30.0) -> tuple[bool, int]:
    """Publish the latched start stamp from a short-lived node (``arc-servo start``).

    Args:
        delay: t = 0 lies this many seconds after now (counted from the publish).
        linger: Seconds to keep the node alive so late joiners get the latched stamp.
        expect: Publish only once this many nodes subscribe to /servo/start (discovery
            here can take 2–3 s); 0: after 1 s of discovery, whoever is there.
        timeout: Seconds to wait for ``expect`` subscribers.

    Returns:
        (published, subscribers): whether the stamp went out (not when fewer than
        ``expect`` nodes listened within ``timeout``), and how many listened then.
    """
    ros_env_defaults(os.environ)
    rclpy.init(args=['--ros-args', '--disable-rosout-logs'])
    try:
        node = rclpy.create_node('arc_servo_start')
        pub = node.create_publisher(Int64, TOPIC_START, QOS_LATCHED)
        end = time.monotonic() + (timeout if expect > 0 else 1.0)
        while time.monotonic() < end and not 0 < expect <= pub.get_subscription_count():
            rclpy.spin_once(node, timeout_sec=0.05)     # let discovery find the nodes first
        count = pub.get_subscription_count()
        published = count >= expect
        if published:
            pub.publish(Int64(data=node.get_clock().now().nanoseconds + int(delay * 1e9)))
            end = time.monotonic() + linger
            while time.monotonic() < end:
                rclpy.spin_once(node, timeout_sec=0.05)
            count = max(count, pub.get_subscription_count())    # late joiners got it too
        node.destroy_node()
    finally:
        rclpy.shutdown()
    return published, count


def start_monitor(env: dict[str, str], cpus: set[int] | None = None, batch: bool = False,
                  **kwargs: Any) -> subprocess.Popen[bytes]:
    """:func:`monitor` in a process of its own.

    Args:
        env: The graph's environment.
        cpus: Its CPU set (``supervisor.cpu_placement``), or None: the launcher's.
        batch: Under SCHED_BATCH (``supervisor.batch_scheduling``).
        **kwargs: Arguments of :func:`monitor` (JSON-serialisable).

    Returns:
        The process; its stdout is piped.

    Raises:
        TypeError: ``kwargs`` do not fit :func:`monitor` (checked here: in the child the
            error would only show as an exit code).
    """
    inspect.signature(monitor).bind(**kwargs)
    args = [sys.executable, '-m', 'arc_servo_ros.monitor', json.dumps(kwargs)]
    return subprocess.Popen(args, env=env, stdout=subprocess.PIPE, start_new_session=True,
                            preexec_fn=preexec(None, cpus, batch))


def main(argv: list[str]) -> int:
    """``python -m arc_servo_ros.monitor '{"mode": …}'``: :func:`monitor` with JSON arguments.

    Args:
        argv: The arguments after the program name: one JSON object.

    Returns:
        The exit code of :func:`monitor`.

    Raises:
        SystemExit: Not one argument (a usage message).
    """
    if len(argv) != 1:
        raise SystemExit('usage: python -m arc_servo_ros.monitor \'{"mode": …, "duration": …, '
                         '"timeout": …, "progress": …, "stall": …}\' (the arguments of monitor() as JSON)')
    kw = json.loads(argv[0])
    if kw.get('endpoints') is not None:
        kw['endpoints'] = {k: tuple(v) for k, v in kw['endpoints'].items()}
    return monitor(**kw)


if __name__ == '__main__':
    raise SystemExit(main(sys.argv[1:]))
