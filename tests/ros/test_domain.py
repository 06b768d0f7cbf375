"""A run's ROS_DOMAIN_ID: never one that a live participant in the namespace already uses."""

from __future__ import annotations

import os
import socket
from collections.abc import Iterator

import pytest
import rclpy

from arc_servo_ros.supervisor import DDS_DOMAIN_GAIN, DDS_PORT_BASE, DOMAIN_IDS, domains_in_use, fresh_domain_id


def _occupy(domains: list[int]) -> list[socket.socket]:
    """A UDP socket on a port of each domain's range (one that is busy already counts too)."""
    held = []
    for d in domains:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind(('127.0.0.1', DDS_PORT_BASE + DDS_DOMAIN_GAIN * d + 17))
        except OSError:
            s.close()
            continue
        held.append(s)
    return held


@pytest.fixture
def occupied() -> Iterator[list[socket.socket]]:
    held: list[socket.socket] = []
    yield held
    for s in held:
        s.close()


def test_a_live_participant_marks_its_domain(ros: None) -> None:
    node = rclpy.create_node('domain_probe')       # the ros fixture's domain, as Fast DDS binds it
    try:
        assert int(os.environ['ROS_DOMAIN_ID']) in domains_in_use()
    finally:
        node.destroy_node()


def test_fresh_domain_skips_the_used_ones(monkeypatch: pytest.MonkeyPatch, occupied: list[socket.socket]) -> None:
    monkeypatch.setenv('ROS_DOMAIN_ID', '5')
    free = 77
    occupied += _occupy([d for d in DOMAIN_IDS if d != free])
    assert free not in domains_in_use() and {d for d in DOMAIN_IDS if d != free} <= domains_in_use()
    assert {fresh_domain_id() for _ in range(20)} == {free}


def test_every_domain_used_gives_any_but_the_callers(monkeypatch: pytest.MonkeyPatch,
                                                     occupied: list[socket.socket]) -> None:
    monkeypatch.setenv('ROS_DOMAIN_ID', '5')
    occupied += _occupy(list(DOMAIN_IDS))
    assert set(DOMAIN_IDS) <= domains_in_use()
    picked = {fresh_domain_id() for _ in range(200)}
    assert 5 not in picked and picked <= set(DOMAIN_IDS) and len(picked) > 1
