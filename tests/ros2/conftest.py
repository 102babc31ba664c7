"""The ROS 2 tests need the optional extras ``ros2`` (cyclonedds, rosbags, mcap-ros2-support) and ``foxglove``:
each module skips without what it needs (``pytest.importorskip`` at its top)."""

from __future__ import annotations

import os
import random

import pytest


@pytest.fixture
def domain_id(monkeypatch) -> int:
    """A DDS domain of its own for each test (and its subprocesses, through ROS_DOMAIN_ID), so that
    concurrent test runs on one machine never see each other's topics."""
    d = random.Random(os.getpid() * 7919 + random.randrange(1 << 30)).randrange(100, 230)
    monkeypatch.setenv("ROS_DOMAIN_ID", str(d))
    return d
