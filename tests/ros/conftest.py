"""The one place that decides whether the ROS tests (everything under tests/ros) run.

They need rclpy and the colcon overlay (arc_servo_ros), i.e. a shell that sourced
scripts/env.sh. Without them each module here is reported as skipped, with the reason,
and is never imported (its module-level ROS imports would fail). Under
ARC_SERVO_REQUIRE_ROS=1 (scripts/test.sh sets it) a missing import is a usage error
instead: there a broken environment must not pass as a run with the ROS tests skipped.
It also holds the fixture the ROS modules share: ``ros``, a fresh rclpy context.
"""

from __future__ import annotations

import gc
import importlib
import os
from collections.abc import Iterator
from pathlib import Path

import pytest

from arc_servo.shm import clean_shm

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
    """A fresh rclpy context on a private, loopback-only domain (the environment restored after)."""
    import rclpy  # noqa: PLC0415 - only here: without ROS this conftest still loads and skips the modules

    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    monkeypatch.setenv('ROS_DOMAIN_ID', os.environ.get('ROS_DOMAIN_ID', str(10 + os.getpid() % 90)))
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
