"""JointState to and from CDR bytes for the 1 kHz hot path.

rclpy converts a Python message to C and back field by field; for a JointState
that costs about as much as the DDS write itself. Our streams have fixed names
and array lengths, so their bytes have one layout (``bag.cdr.JointStateLayout``,
located by rosbags' serializer): encoding writes the stamp and values into a
template; decoding checks every constant byte (names, lengths, frame id) against
the template and reads the values in place. A message that does not fit the
layout is deserialized the slow way, only to say what is wrong with it.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from functools import cache

import numpy as np
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState

from hydraulic_ftc.arm import Array
from hydraulic_ftc.bag.cdr import ARRAYS, JointStateLayout
from hydraulic_ftc.bag.run_bag import typestore
from hydraulic_ftc.nodes.messages import MalformedMessageError, read_joint_state, stamp_ns

_STAMP = struct.Struct("<iI")


def _meaningful_constant_runs(names: tuple[str, ...], lengths: tuple[int, int, int]) -> list[tuple[int, int]]:
    """Byte ranges of a JointState's CDR that are fixed for these names and lengths, without padding.

    XCDR1: a 4-byte encapsulation header, then the payload, aligned relative to
    its start. Stamp and float64 values vary and alignment gaps are unspecified;
    what is left is the representation id, the empty frame_id, the names and the
    sequence lengths.
    """
    runs: list[tuple[int, int]] = [(0, 2)]  # representation identifier; the options bytes may vary
    pos = 4 + 8  # after header.stamp

    def aligned(at: int, a: int) -> int:
        return at + (-(at - 4) % a)

    def add(width: int) -> None:
        nonlocal pos
        runs.append((pos, pos + width))
        pos += width

    add(4 + 1)  # frame_id: length 1 and the NUL of ""
    pos = aligned(pos, 4)
    add(4)  # number of names
    for name in names:
        pos = aligned(pos, 4)
        add(4 + len(name.encode()) + 1)
    for length in lengths:
        pos = aligned(pos, 4)
        add(4)
        if length:
            pos = aligned(pos, 8) + 8 * length
    return runs


@cache
def _layout(names: tuple[str, ...], lengths: tuple[int, int, int]) -> JointStateLayout:
    return JointStateLayout(typestore(), names, lengths)


class JointStateCodec:
    """Bytes of JointState messages with ``names`` and the given fields filled, each ``len(names)`` long."""

    def __init__(self, names: Sequence[str], fields: Sequence[str] = ("position",)) -> None:
        self.names = tuple(names)
        self.fields = tuple(fields)
        lengths = tuple(len(names) if f in fields else 0 for f in ARRAYS)
        layout = _layout(self.names, lengths)  # type: ignore[arg-type]
        self.size = layout.size
        self.template = bytes(layout.template)
        self.sec_offset = layout.sec_offset
        self.offsets = [layout.offsets[f] for f in self.fields]
        n = len(names)
        self.constant = _meaningful_constant_runs(self.names, lengths)  # type: ignore[arg-type]
        self._constant_bytes = [self.template[a:b] for a, b in self.constant]
        self.n = n
        self._values = struct.Struct(f"<{n}d")

    def encode(self, ns: int, *values: Array) -> bytes:
        """CDR bytes (with encapsulation header) of a message stamped ``ns`` [ns]."""
        buf = bytearray(self.template)
        _STAMP.pack_into(buf, self.sec_offset, *divmod(ns, 1_000_000_000))
        for offset, v in zip(self.offsets, values, strict=True):
            buf[offset : offset + 8 * self.n] = np.ascontiguousarray(v, dtype="<f8").tobytes()
        return bytes(buf)

    def decode(self, data: bytes) -> tuple[int, tuple[Array, ...]]:
        """``(stamp [ns], arrays)`` of a serialized message; MalformedMessageError if it is not ours."""
        # Fast CDR adds up to 8 bytes at the end and leaves alignment bytes unset, so only
        # the meaningful constant bytes are compared and a short tail is allowed.
        if not self.size <= len(data) <= self.size + 8 or any(
            data[a:b] != c for (a, b), c in zip(self.constant, self._constant_bytes, strict=True)
        ):
            self._explain(data)
        sec, nanosec = _STAMP.unpack_from(data, self.sec_offset)
        arrays = []
        for field, offset in zip(self.fields, self.offsets, strict=True):
            values = self._values.unpack_from(data, offset)
            if not all(map(math.isfinite, values)):
                raise MalformedMessageError(f"{field} holds non-finite values {list(values)}")
            arrays.append(np.array(values))
        return sec * 1_000_000_000 + nanosec, tuple(arrays)

    def _explain(self, data: bytes) -> None:
        try:
            msg = deserialize_message(data, JointState)
        except Exception as exc:
            raise MalformedMessageError(f"not a serialized JointState: {exc}") from None
        read_joint_state(msg, self.names, *self.fields)  # raises the precise complaint
        extra = [f for f in ARRAYS if f not in self.fields and len(getattr(msg, f))]
        t = stamp_ns(msg.header.stamp)
        frame = msg.header.frame_id
        raise MalformedMessageError(f"unexpected layout (extra fields {extra}, frame_id {frame!r}) at {t} ns")
