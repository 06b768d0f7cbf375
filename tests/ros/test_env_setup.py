"""The sourced environment (scripts/env.sh) is usable and network-safe; the Fast DDS profile it
exports reaches Fast DDS; a stopping node waits for its reliable readers' acknowledgements."""

import json
import os
import signal
import subprocess
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from arc_servo.shm import clean_shm
from arc_servo_ros.common import FIFO_AT_START
from arc_servo_ros.supervisor import fresh_domain_id, graph_env

from .graph_procs import NODE_SCRIPTS

ROOT = Path(__file__).resolve().parents[2]
VENV = ROOT / ".venv"
CONSOLE_SCRIPTS = ("plant_sim", "arc_controller", "trajectory", "recorder")


def _sourced_env(**overrides):
    base = dict(os.environ)
    base.pop("ROS_DOMAIN_ID", None)  # let env.sh choose one
    base.pop("FASTDDS_DEFAULT_PROFILES_FILE", None)  # (the caller's shell has sourced env.sh already)
    base.update(overrides)
    out = subprocess.run(
        ["bash", "-c", "source scripts/env.sh && env"],
        cwd=ROOT, env=base, capture_output=True, text=True, timeout=60, check=True,
    ).stdout
    return dict(line.split("=", 1) for line in out.splitlines() if "=" in line)


def _stop_probe(probe):
    """SIGTERM a probe process; SIGKILL it (and remove its Fast DDS files) if it has not gone in 10 s.

    The reader probe, stopped and continued, once sat on its SIGTERM for over 30 s in a CI run
    (2026-12-17); what is judged is the writer, not the probe's shutdown.
    """
    probe.terminate()
    try:
        probe.wait(timeout=10)
    except subprocess.TimeoutExpired:
        probe.kill()
        probe.wait()
        clean_shm()


def _probe_env():
    """The sourced environment on a domain no live participant uses (the probes count their matches)."""
    return _sourced_env(ROS_DOMAIN_ID=str(fresh_domain_id()))


@pytest.mark.ros
def test_env_sh_network_hygiene_and_prefixes():
    env = _sourced_env()
    assert env.get("ROS_AUTOMATIC_DISCOVERY_RANGE") == "LOCALHOST"
    assert env.get("RMW_IMPLEMENTATION") == "rmw_fastrtps_cpp"
    domain = int(env["ROS_DOMAIN_ID"])
    assert 0 <= domain <= 101
    prefixes = env["AMENT_PREFIX_PATH"].split(os.pathsep)
    assert str(VENV) in prefixes
    assert (VENV / "share" / "ament_index" / "resource_index").is_dir()
    assert any(p.endswith(os.path.join("install", "arc_servo_ros")) for p in prefixes)


@pytest.mark.ros
def test_env_sh_keeps_preset_domain_id():
    assert _sourced_env(ROS_DOMAIN_ID="42")["ROS_DOMAIN_ID"] == "42"


@pytest.mark.ros
@pytest.mark.parametrize("name", CONSOLE_SCRIPTS)
def test_console_script_installed(name):
    script = NODE_SCRIPTS / name
    assert script.is_file(), f"{script} missing; run scripts/setup.sh"
    assert os.access(script, os.X_OK)
    shebang = script.read_text().splitlines()[0]
    assert shebang.startswith(f"#!{VENV}/bin/python"), shebang


@pytest.mark.ros
def test_rclpy_init_in_sourced_env():
    env = dict(os.environ)
    env.pop("ROS_DOMAIN_ID", None)
    code = "import rclpy, arc_servo_ros; rclpy.init(); rclpy.shutdown(); print('rclpy-ok')"
    res = subprocess.run(
        ["bash", "-c", f'source scripts/env.sh && python -c "{code}"'],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=60,
    )
    assert res.returncode == 0, res.stderr
    assert "rclpy-ok" in res.stdout


@pytest.mark.ros
def test_fastdds_profile_installed_and_exported():
    """The Fast DDS profile (50 ms heartbeats instead of 3 s: a lost sample held a lockstep
    run still for 2 s) is installed, parsed as Fast DDS XML, and exported by env.sh and the
    launcher, unless the user set one."""

    xml = ROOT / "ros2_ws" / "install" / "arc_servo_ros" / "share" / "arc_servo_ros" / "config" / "fastdds.xml"
    ns = {"d": "http://www.eprosima.com"}
    writer = ET.parse(xml).getroot().find("d:profiles/d:data_writer", ns)
    assert writer is not None and writer.get("is_default_profile") == "true"
    hb = writer.find("d:times/d:heartbeat_period", ns)
    assert (int(hb.find("d:sec", ns).text), int(hb.find("d:nanosec", ns).text)) == (0, 50_000_000)
    assert Path(_sourced_env()["FASTDDS_DEFAULT_PROFILES_FILE"]).resolve() == xml.resolve()
    assert _sourced_env(FASTDDS_DEFAULT_PROFILES_FILE="/mine.xml")["FASTDDS_DEFAULT_PROFILES_FILE"] == "/mine.xml"
    env = _sourced_env()
    out = subprocess.run(
        [str(VENV / "bin" / "python"), "-c",
         "from arc_servo_ros.supervisor import graph_env; print(graph_env(7)['FASTDDS_DEFAULT_PROFILES_FILE'])"],
        env={k: v for k, v in env.items() if k != "FASTDDS_DEFAULT_PROFILES_FILE"},
        capture_output=True, text=True, timeout=60, check=True).stdout.strip()
    assert Path(out).resolve() == xml.resolve()


# A reliable writer with one reliable reader in another process; prints how often the
# writer's Fast DDS event thread (dds.ev.*) woke per sample while it published 500.
_WAKES_PER_SAMPLE = r"""
import json, sys, time
from pathlib import Path
import rclpy
from std_msgs.msg import Float64MultiArray
from arc_servo_ros.common import QOS_PUBLISH, QOS_RECORD
rclpy.init()
node = rclpy.create_node('profile_probe_' + sys.argv[1])
if sys.argv[1] == 'reader':
    sub = node.create_subscription(Float64MultiArray, '/probe', lambda _: None, QOS_RECORD, raw=True)
    while rclpy.ok():  # until SIGTERM (rclpy's handler shuts the context down)
        time.sleep(0.02)
        while rclpy.ok() and sub.handle.take_message(sub.msg_type, True) is not None:
            pass
    sys.exit(0)
def wakes():
    n = 0
    for task in Path('/proc/self/task').iterdir():
        if (task / 'comm').read_text().startswith('dds.ev'):
            n += sum(int(line.split()[1]) for line in (task / 'status').read_text().splitlines()
                     if 'ctxt_switches:' in line)
    return n
pub = node.create_publisher(Float64MultiArray, '/probe', QOS_PUBLISH)
end = time.monotonic() + 30
while pub.get_subscription_count() < 1 and time.monotonic() < end:
    time.sleep(0.05)
time.sleep(0.5)
msg = Float64MultiArray(data=[0.0, 1.0, 2.0])
before, start = wakes(), time.monotonic()
for k in range(500):  # at 1 kHz on absolute deadlines, as the graph's writers
    pub.publish(msg)
    time.sleep(max(0.0, start + (k + 1) * 1e-3 - time.monotonic()))
print(json.dumps({'matched': pub.get_subscription_count(), 'wakes_per_sample': (wakes() - before) / 500,
                  'seconds': time.monotonic() - start}))
"""


@pytest.mark.ros
def test_fastdds_profile_takes_effect_in_a_reliable_writer():
    """The profile reaches Fast DDS: with its 10 ms nack suppression a reliable writer's
    event thread no longer wakes for every sample sent to a reliable reader in another
    process (Fast DDS's default 0 ms: 2.55-2.61 wake-ups per sample on the project's VM, 2026-12-16)."""

    env = _probe_env()
    python = str(VENV / "bin" / "python")
    reader = subprocess.Popen([python, "-c", _WAKES_PER_SAMPLE, "reader"], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        out = subprocess.run([python, "-c", _WAKES_PER_SAMPLE, "writer"], env=env,
                             capture_output=True, text=True, timeout=90, check=True).stdout
    finally:
        _stop_probe(reader)
    res = json.loads(out.splitlines()[-1])
    assert res["matched"] == 1
    # With the profile ~0.3 here: its timers fire at most ~100 times a second (the 10 ms
    # suppression) plus the 50 ms heartbeats, so only a loop 3x slower than 1 kHz would
    # reach 1; without it 2.55-2.61, at any rate (one timer per sample).
    assert res["wakes_per_sample"] < 1.0, res


# A node publishes to a reliable reader in another process, stops that process (SIGSTOP),
# publishes more, and asks common.wait_acked; then lets the reader go on (SIGCONT) and asks again.
_ACK_PROBE = r"""
import json, os, signal, sys, time
import rclpy
from std_msgs.msg import Float64MultiArray
from arc_servo_ros.common import QOS_PUBLISH, wait_acked
reader = int(sys.argv[1])
rclpy.init()
node = rclpy.create_node('ack_probe')
pub = node.create_publisher(Float64MultiArray, '/probe', QOS_PUBLISH)
end = time.monotonic() + 30
while pub.get_subscription_count() < 1 and time.monotonic() < end:
    time.sleep(0.05)
msg = Float64MultiArray(data=[0.0, 1.0, 2.0])
for _ in range(50):
    pub.publish(msg)
    time.sleep(0.001)
os.kill(reader, signal.SIGSTOP)
for _ in range(50):
    pub.publish(msg)
t0 = time.monotonic()
stopped = wait_acked(node, 0.5)
waited = time.monotonic() - t0
os.kill(reader, signal.SIGCONT)
t0 = time.monotonic()
going = wait_acked(node, 5.0)
print(json.dumps({'stopped': stopped, 'waited': waited, 'going': going, 'took': time.monotonic() - t0}))
"""


@pytest.mark.ros
def test_stopping_node_waits_until_its_reliable_readers_acknowledged():
    """``common.wait_acked`` (run by every node before it is destroyed): a reader that does
    not acknowledge holds it for its whole budget and it says so; a reader that goes on is
    waited for until the last sample is acknowledged (its repair, if one was lost)."""

    env = _probe_env()
    python = str(VENV / "bin" / "python")
    reader = subprocess.Popen([python, "-c", _WAKES_PER_SAMPLE, "reader"], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        out = subprocess.run([python, "-c", _ACK_PROBE, str(reader.pid)], env=env,
                             capture_output=True, text=True, timeout=90, check=True).stdout
    finally:
        reader.send_signal(signal.SIGCONT)
        _stop_probe(reader)
    res = json.loads(out.splitlines()[-1])
    assert res["stopped"] is False and res["waited"] >= 0.45, res
    assert res["going"] is True and res["took"] < 5.0, res


# A node run by common.run_node that publishes at 100 Hz until SIGINT.
_RUN_NODE_WRITER = r"""
import sys, time
import rclpy
from std_msgs.msg import Float64MultiArray
from arc_servo_ros.common import QOS_PUBLISH, run_node
def make():
    node = rclpy.create_node('ack_writer')
    pub = node.create_publisher(Float64MultiArray, '/probe', QOS_PUBLISH)
    end = time.monotonic() + 30
    while pub.get_subscription_count() < 1 and time.monotonic() < end:
        time.sleep(0.05)
    node.create_timer(0.01, lambda: pub.publish(Float64MultiArray(data=[1.0])))
    print('ready', flush=True)
    return node
sys.exit(run_node(make))
"""


@pytest.mark.ros
def test_run_node_waits_for_acknowledgements_before_it_destroys_a_node():
    """A node stopped by SIGINT while its reliable reader cannot acknowledge waits
    ``ACK_WAIT`` for it, says so in its log, and still exits 0."""

    env = _probe_env()
    python = str(VENV / "bin" / "python")
    reader = subprocess.Popen([python, "-c", _WAKES_PER_SAMPLE, "reader"], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    writer = subprocess.Popen([python, "-c", _RUN_NODE_WRITER], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
    try:
        assert writer.stdout.readline().strip() == "ready"
        reader.send_signal(signal.SIGSTOP)
        time.sleep(0.2)                       # samples the stopped reader cannot acknowledge
        t0 = time.monotonic()
        writer.send_signal(signal.SIGINT)
        _, err = writer.communicate(timeout=30)
        took = time.monotonic() - t0
    finally:
        writer.kill()
        reader.send_signal(signal.SIGCONT)
        _stop_probe(reader)
    assert writer.returncode == 0, err
    assert "readers did not acknowledge every sample within 1 s" in err, err
    assert took >= 0.95, took


@pytest.mark.ros
def test_graph_env_passes_no_fifo_level_on(monkeypatch):
    """A launcher whose own environment carries a FIFO level (started from a node's shell)
    does not hand it to every process: only ``start_node`` gives one, to the nodes with a level."""
    monkeypatch.setenv(FIFO_AT_START, "50")
    env = graph_env(7)
    assert FIFO_AT_START not in env and env["ROS_DOMAIN_ID"] == "7" and env["PYTHONFAULTHANDLER"] == "1"
