"""Arrays to messages and back, with the checks that keep bad data out of the loop."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from builtin_interfaces.msg import Time
from sensor_msgs.msg import JointState

from hydraulic_ftc.arm import Array
from hydraulic_ftc.errors import HydraulicFtcError


class MalformedMessageError(HydraulicFtcError, ValueError):
    """A message with the wrong names, wrong lengths or non-finite values; it is dropped."""


def stamp_ns(stamp: Time) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def to_stamp(ns: int) -> Time:
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def joint_state(
    ns: int,
    names: Sequence[str],
    position: Array,
    velocity: Array | None = None,
    effort: Array | None = None,
) -> JointState:
    """A JointState stamped ``ns`` [ns]; ``position`` may be a channel message's values."""
    msg = JointState()
    msg.header.stamp = to_stamp(ns)
    msg.name = list(names)
    msg.position = position.tolist()
    if velocity is not None:
        msg.velocity = velocity.tolist()
    if effort is not None:
        msg.effort = effort.tolist()
    return msg


def read_joint_state(msg: JointState, names: Sequence[str], *fields: str) -> tuple[Array, ...]:
    """The requested fields of ``msg`` as float64 arrays, in ``names`` order.

    Raises MalformedMessageError when the names differ, a field has the wrong length
    or holds NaN or inf. Names must match exactly, in order: a driver that
    renames or reorders joints is a configuration error, not something to guess.
    """
    if list(msg.name) != list(names):
        raise MalformedMessageError(f"names {list(msg.name)} != expected {list(names)}")
    out = []
    for field in fields:
        values = getattr(msg, field)
        if len(values) != len(names):
            raise MalformedMessageError(f"{field} has {len(values)} values, expected {len(names)}")
        arr = np.array(values, dtype=np.float64)
        if not np.all(np.isfinite(arr)):
            raise MalformedMessageError(f"{field} holds non-finite values {list(values)}")
        out.append(arr)
    return tuple(out)
