"""The one place that decides whether the ROS tests (everything under tests/ros) run.

They need rclpy and the colcon overlay (arc_servo_ros), i.e. a shell that sourced
scripts/env.sh. Without them each module here is reported as skipped, with the reason,
and is never imported (its module-level ROS imports would fail). Under
ARC_SERVO_REQUIRE_ROS=1 (scripts/test.sh sets it) a missing import is a usage error
instead: there a broken environment must not pass as a run with the ROS tests skipped.
It also holds the fixture the ROS modules share: ``ros``, a fresh rclpy context on a domain
of its own, and two checks around every ROS test: no Fast DDS files of dead processes before
it, no process of the project left running after it.
"""

from __future__ import annotations

import gc
import importlib
import os
import signal
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from arc_servo.shm import clean_shm

from .graph_procs import parent_pid

REQUIRED_MODULES = ('rclpy', 'arc_servo_ros')
REQUIRE_ENV = 'ARC_SERVO_REQUIRE_ROS'
HERE = Path(__file__).resolve().parent


def _missing_ros() -> str | None:
    """Why the ROS tests cannot run, or None if they can."""
    for name in REQUIRED_MODULES:
        try:
            importlib.import_module(name)
        except ImportError as exc:
            return f'{name} cannot be imported ({exc}); source scripts/env.sh'
    return None


MISSING = _missing_ros()


def _check_required() -> None:
    if MISSING is not None and os.environ.get(REQUIRE_ENV) == '1':
        raise pytest.UsageError(f'{REQUIRE_ENV}=1 but {MISSING}')


def pytest_configure(config: pytest.Config) -> None:
    """Fail before any test runs when ROS is required but missing."""
    _check_required()


class SkippedModule(pytest.Module):
    """A test module of tests/ros collected without ROS: reported as skipped, not imported."""

    def collect(self) -> list[pytest.Item]:
        pytest.skip(f'ROS test: {MISSING}')


def pytest_pycollect_makemodule(module_path: Path, parent: pytest.Collector) -> pytest.Module | None:
    if MISSING is None:
        return None
    _check_required()   # also when this conftest was loaded late (e.g. `pytest tests`)
    return SkippedModule.from_parent(parent, path=module_path)


@pytest.fixture
def ros(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """A fresh rclpy context on a private, loopback-only domain (the environment restored after).

    The domain is one no live participant uses, not the suite's: in a CI run (2026-12-16) a
    publisher left on the suite's domain (never identified) fed extra states and references
    into the in-process graphs of the tests after it, eight of which failed.
    """
    import rclpy  # noqa: PLC0415 - only here: without ROS this conftest still loads and skips the modules

    from arc_servo_ros.supervisor import fresh_domain_id  # noqa: PLC0415 - the same reason

    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    monkeypatch.setenv('ROS_DOMAIN_ID', str(fresh_domain_id()))
    rclpy.init()
    yield
    # A LifecycleNode (the loop nodes) keeps its DDS participant alive through a reference
    # cycle until the garbage collector runs: without this, its shared-memory segments stay
    # in /dev/shm for the rest of the test session (and the later tests' checks find them).
    gc.collect()
    rclpy.shutdown()


@pytest.fixture(autouse=True)
def _no_stale_shm() -> Iterator[None]:
    """Each ROS test starts without Fast DDS files of dead processes, so its own closing
    ``clean_shm().removed == 0`` judges what its processes left, not what an earlier test's
    killed or timed-out process did (CI, 2026-12-16: one such file failed a test that
    kills nothing)."""
    clean_shm()
    yield


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Everything under tests/ros carries the `ros` marker (so `-m 'not ros'` deselects it)."""
    for item in items:
        if item.path.is_relative_to(HERE):
            item.add_marker(pytest.mark.ros)


PROJECT_PROCESSES = (b'arc_servo_ros.', b'/lib/arc_servo_ros/', b'arc_servo.cli')
"""Command-line parts of the project's processes: node modules, installed node scripts, the CLI."""
SESSION_MARK = 'ARC_SERVO_TEST_SESSION'
"""Environment variable that every process of this test session inherits (this process's pid):
the leak check judges those only, not a run someone started beside the tests."""
os.environ[SESSION_MARK] = str(os.getpid())
LEAK_GRACE = 20.0
"""Seconds a process of a finished test may take to exit (a killed launcher's nodes get
SIGTERM and shut down; 1-3 s on a loaded 2-core VM)."""


def _session_processes() -> dict[int, tuple[int, str]]:
    """pid -> (parent pid, command line) of the project's processes this session started."""
    mark = f'{SESSION_MARK}={os.getpid()}'.encode()
    out = {}
    for pid in filter(str.isdigit, os.listdir('/proc')):
        try:
            cmd = Path(f'/proc/{pid}/cmdline').read_bytes()
            if not any(part in cmd for part in PROJECT_PROCESSES) \
                    or mark not in Path(f'/proc/{pid}/environ').read_bytes().split(b'\0'):
                continue
            ppid = parent_pid(pid)
        except (OSError, IndexError, ValueError):
            continue
        out[int(pid)] = (ppid, cmd.replace(b'\0', b' ').decode(errors='replace').strip())
    return out


def _new_processes(before: set[int]) -> dict[int, str]:
    """The session's project processes that neither ran before nor descend from one that did
    (a module-scoped graph respawning a node is not a leak of the test that saw it)."""
    procs = _session_processes()
    out = {}
    for pid, (ppid, cmd) in procs.items():
        if pid in before:
            continue
        seen = set()
        while ppid in procs and ppid not in before and ppid not in seen:
            seen.add(ppid)
            ppid = procs[ppid][0]
        if ppid not in before:
            out[pid] = cmd
    return out


def _check_leaks(before: set[int], what: str) -> None:
    """Fail (after killing them) if processes started since ``before`` still run ``LEAK_GRACE`` s on."""
    deadline = time.monotonic() + LEAK_GRACE
    while (left := _new_processes(before)) and time.monotonic() < deadline:
        time.sleep(0.2)
    if left:
        for pid in left:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        time.sleep(0.5)
        clean_shm()
        pytest.fail(f'still running {LEAK_GRACE:g} s after {what} (killed now): '
                    + '; '.join(f'{pid}: {cmd}' for pid, cmd in sorted(left.items())), pytrace=False)


@pytest.fixture(autouse=True)
def _no_leaked_processes() -> Iterator[None]:
    """A ROS test that leaves a process of the project running fails, naming it: a node that
    outlives its test keeps publishing on its domain into later tests. The leftovers are
    killed (and their Fast DDS files removed) so that the tests after it stand on their own.
    The launcher's own checks (``graph_processes() <= before`` in the tests) are stricter:
    nothing left when it returns; this one is the net under every test."""
    before = set(_session_processes())
    yield
    _check_leaks(before, 'the test')


@pytest.fixture(scope='module', autouse=True)
def _no_leaked_processes_of_the_module() -> Iterator[None]:
    """The same for a module's own fixtures (a graph shared by its tests), after their teardown."""
    before = set(_session_processes())
    yield
    _check_leaks(before, 'the module')
