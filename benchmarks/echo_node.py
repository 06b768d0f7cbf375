"""Bare two-process rclpy echo loop: the baseline of benchmarks/bench_graph.py.

``ping``: a 1 kHz wall-clock timer publishes (t_send) on /bench/ping and counts whether the
echo of the previous ping came back before this tick; ``pong`` echoes every message.
Both use the same executor and QoS as the arc_servo nodes (EventsExecutor with spin_once;
reliable writers, best-effort keep-last-1 readers as the realtime loop's).
The round trip ping → pong → ping is what plant_sim measures as state → command latency
(state out, command back), so the two are compared directly.
"""

from __future__ import annotations

import json
import signal
import sys
import time

import rclpy
from std_msgs.msg import Float64MultiArray

from arc_servo_ros.common import QOS_CONTROL, QOS_LATEST, make_executor


def main() -> int:
    role, duration = sys.argv[1], float(sys.argv[2])
    stop: list[int] = []
    rclpy.init(signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))    # the pong prints its CPU on the way out
    node = rclpy.create_node(f'echo_{role}')
    ex = make_executor()
    ex.add_node(node)
    if role == 'pong':
        pub = node.create_publisher(Float64MultiArray, '/bench/pong', QOS_CONTROL)
        node.create_subscription(Float64MultiArray, '/bench/ping', pub.publish, QOS_LATEST)
        end = time.monotonic() + duration + 15
        c0 = w0 = None
        while time.monotonic() < end and not stop:
            ex.spin_once(timeout_sec=0.05)
            if c0 is None and node.count_publishers('/bench/ping'):
                c0, w0 = time.process_time(), time.monotonic()
        # the pong's CPU per second of its loop, for the benchmark's CPU table
        print(json.dumps({'cpu_pong': (time.process_time() - c0) / max(time.monotonic() - w0, 1e-9)
                          if c0 is not None else None}), flush=True)
        return 0
    pub = node.create_publisher(Float64MultiArray, '/bench/ping', QOS_CONTROL)
    st = {'k': 0, 'last_sent': -1.0, 'back': -2.0, 'on_time': 0, 'lat': [], 'ticks': 0}
    msg = Float64MultiArray()

    def on_pong(m: Float64MultiArray) -> None:
        st['back'] = m.data[0]
        st['lat'].append(time.monotonic() - m.data[0])

    node.create_subscription(Float64MultiArray, '/bench/pong', on_pong, QOS_LATEST)
    deadline = time.monotonic() + 15
    while pub.get_subscription_count() < 1 or node.count_publishers('/bench/pong') < 1:
        ex.spin_once(timeout_sec=0.05)
        if time.monotonic() > deadline:
            return 1
    for _ in range(20):
        ex.spin_once(timeout_sec=0.05)

    def tick() -> None:
        if st['ticks'] > 0 and st['back'] == st['last_sent']:
            st['on_time'] += 1
        st['ticks'] += 1
        now = time.monotonic()
        msg.data = [now, 0.0, 0.0]
        pub.publish(msg)
        st['last_sent'] = now

    node.create_timer(0.001, tick)
    c0, w0 = time.process_time(), time.monotonic()
    while time.monotonic() - w0 < duration:
        ex.spin_once(timeout_sec=0.05)
    lat = sorted(st['lat'])
    print(json.dumps({'ticks': st['ticks'], 'on_time_fraction': st['on_time'] / max(st['ticks'] - 1, 1),
                      'latency_median': lat[len(lat) // 2] if lat else None,
                      'latency_p99': lat[int(0.99 * len(lat))] if lat else None,
                      'cpu_ping': (time.process_time() - c0) / (time.monotonic() - w0),
                      'wall': time.monotonic() - w0}))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
