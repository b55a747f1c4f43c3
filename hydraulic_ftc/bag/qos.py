"""rosbag2's rule for the QoS that serves every recorded offer of a topic, for rclpy and rosbags profiles alike."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any


def common_policies(offers: Sequence[Any]) -> tuple[bool, bool]:
    """(reliable, transient_local) that every offer accepts: each only if all offers have it, as rosbag2 adapts.

    A reliable subscription does not match a best-effort publisher, nor a
    transient-local one a volatile publisher. ``offers`` are rclpy
    ``QoSProfile`` or rosbags ``Qos`` objects (their policies compare by name).
    No offers: neither; the replay, which must publish something, makes that
    reliable (``bag.replay.replay_qos``).
    """
    reliable = bool(offers) and all(o.reliability.name == "RELIABLE" for o in offers)
    transient = bool(offers) and all(o.durability.name == "TRANSIENT_LOCAL" for o in offers)
    return reliable, transient
