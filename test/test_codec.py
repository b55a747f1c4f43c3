"""The nodes' JointState codec against rclpy's own serialization (Fast CDR), both ways."""

from __future__ import annotations

import math

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState

from hydraulic_ftc.nodes.codec import JointStateCodec
from hydraulic_ftc.nodes.messages import MalformedMessageError, joint_state

LAYOUTS = [
    (["joint1", "joint2"], ("position",)),
    (["joint1", "joint2"], ("position", "velocity")),
    (["joint1", "joint2"], ("position", "velocity", "effort")),
    (["joint1/P1", "joint2/P1", "joint1/P2", "joint2/P2"], ("position",)),
    ([f"joint{j}/{q}" for q in ("q", "dq", "ddq", "dddq") for j in (1, 2)], ("position",)),
    (["a", "bb", "ccc"], ("position",)),
    (["j\u00e9"], ("position", "effort")),
]


@pytest.mark.parametrize(("names", "fields"), LAYOUTS)
@pytest.mark.parametrize("ns", [0, 123, 1_797_208_705_667_317_764, 2**31 * 1_000_000_000 - 1])
def test_encode_is_read_by_rclpy_and_rclpy_bytes_are_decoded(
    names: list[str], fields: tuple[str, ...], ns: int
) -> None:
    codec = JointStateCodec(names, fields)
    rng = np.random.default_rng(len(names) + ns % 97)
    values = [rng.normal(size=len(names)) * 10.0 ** rng.integers(-8, 8) for _ in fields]
    msg = deserialize_message(codec.encode(ns, *values), JointState)
    assert msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec == ns
    assert list(msg.name) == names and msg.header.frame_id == ""
    for field, v in zip(fields, values, strict=True):
        np.testing.assert_array_equal(np.asarray(getattr(msg, field)), v)
    # and the other way: bytes from rclpy (Fast CDR pads differently) decode to the same values
    kwargs = dict(zip(fields, values, strict=True))
    ref = serialize_message(joint_state(ns, names, kwargs["position"], kwargs.get("velocity"), kwargs.get("effort")))
    got_ns, got = codec.decode(ref)
    assert got_ns == ns
    for a, b in zip(got, values, strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize(
    ("msg", "match"),
    [
        (joint_state(5, ["joint1", "jointX"], np.zeros(2), np.zeros(2)), "names"),
        (joint_state(5, ["joint2", "joint1"], np.zeros(2), np.zeros(2)), "names"),
        (joint_state(5, ["joint1", "joint2"], np.zeros(2)), "velocity has 0 values"),
        (joint_state(5, ["joint1", "joint2"], np.zeros(3), np.zeros(2)), "names|position has 3"),
        (joint_state(5, ["joint1", "joint2"], np.array([math.nan, 0.0]), np.zeros(2)), "non-finite"),
        (joint_state(5, ["joint1", "joint2"], np.zeros(2), np.array([0.0, math.inf])), "non-finite"),
        (joint_state(5, ["joint1", "joint2"], np.zeros(2), np.zeros(2), np.zeros(2)), "extra fields"),
    ],
)
def test_malformed_messages_are_refused_with_the_reason(msg: JointState, match: str) -> None:
    codec = JointStateCodec(["joint1", "joint2"], ("position", "velocity"))
    with pytest.raises(MalformedMessageError, match=match):
        codec.decode(serialize_message(msg))


def test_frame_id_and_garbage_are_refused() -> None:
    codec = JointStateCodec(["joint1", "joint2"])
    msg = joint_state(5, ["joint1", "joint2"], np.zeros(2))
    msg.header.frame_id = "base"
    with pytest.raises(MalformedMessageError, match="frame_id"):
        codec.decode(serialize_message(msg))
    with pytest.raises(MalformedMessageError, match="not a serialized JointState"):
        codec.decode(b"\x00\x01\x00\x00garbage")
