"""What the DDS tests share: an isolated environment for a graph's processes, and polling with a deadline."""

from __future__ import annotations

import os
import time
from collections.abc import Callable

import pytest

DEADLINE_S = 30.0
"""Default time to wait for DDS matching or messages [s]: discovery alone takes 0.1-3 s here."""


def isolated_env(domain: int) -> dict[str, str]:
    """This environment on its own ``ROS_DOMAIN_ID``, discovery on localhost only, Python output unbuffered."""
    return dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", PYTHONUNBUFFERED="1")


def wait_for(what: str, done: Callable[[], bool], timeout: float = DEADLINE_S, alive: Callable[[], str] = str) -> None:
    """Poll ``done`` until it holds; fail after ``timeout`` [s] (or when ``alive()`` names a dead process)."""
    deadline = time.monotonic() + timeout
    while not done():
        if dead := alive():
            pytest.fail(f"{dead} while waiting for {what}")
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.01)
