"""Batch CDR serialization of ``sensor_msgs/msg/JointState`` for a fixed field layout.

For fixed ``name`` strings and fixed array lengths, the CDR bytes of a JointState
have one layout: only the stamp and the float64 values change from message to
message. So rosbags serializes one message, and every further message is that
template with its numbers written in place by numpy. The field offsets are not
computed from the CDR alignment rules but located by serializing with rosbags
and comparing bytes, so rosbags stays the one authority on the encoding.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray
from rosbags.typesys.store import Typestore

from hydraulic_ftc.arm import Array
from hydraulic_ftc.bag.errors import BagError

JOINT_STATE = "sensor_msgs/msg/JointState"
ARRAYS = ("position", "velocity", "effort")
_NS_PER_S = 1_000_000_000
_INT32 = np.iinfo(np.int32)
# A float64 whose eight bytes are all non-zero, so that it differs from 0.0 in every byte.
_MARK = float(np.frombuffer(b"\xa5" * 8, "<f8")[0])


def _located(base: bytes, other: bytes, width: int, what: str) -> int:
    """Offset of the ``width`` contiguous bytes in which ``other`` differs from ``base``."""
    if len(other) != len(base):
        raise BagError(f"JointState CDR length depends on the value of {what}; cannot template it")
    diff = np.flatnonzero(np.frombuffer(base, np.uint8) != np.frombuffer(other, np.uint8))
    if diff.size != width or (width and diff[-1] - diff[0] != width - 1):
        raise BagError(f"cannot locate {what} in JointState CDR: {diff.size} bytes differ, expected {width} contiguous")
    return int(diff[0]) if width else 0


class JointStateLayout:
    """The CDR byte layout of JointState messages with given names and array lengths.

    Parameters
    ----------
    typestore
        A rosbags typestore that knows ``sensor_msgs/msg/JointState``.
    names
        The ``name`` field, the same in every message.
    lengths
        Number of elements of ``position``, ``velocity`` and ``effort``.
    """

    def __init__(self, typestore: Typestore, names: Sequence[str], lengths: tuple[int, int, int]) -> None:
        self.typestore = typestore
        self.names = list(names)
        self.lengths = lengths
        zeros = {f: np.zeros(m) for f, m in zip(ARRAYS, lengths, strict=True)}
        base = self.reference(0, **zeros)
        self.template = np.frombuffer(base, np.uint8).copy()
        self.size = self.template.size
        self.sec_offset = _located(base, self.reference(-_NS_PER_S, **zeros), 4, "header.stamp.sec")
        self.nanosec_offset = _located(base, self.reference(_NS_PER_S - 1, **zeros), 4, "header.stamp.nanosec")
        self.offsets = {
            f: _located(base, self.reference(0, **{**zeros, f: np.full(m, _MARK)}), 8 * m, f)
            for f, m in zip(ARRAYS, lengths, strict=True)
        }

    def reference(self, stamp_ns: int, position: Array, velocity: Array, effort: Array) -> bytes:
        """One message serialized by rosbags' ``serialize_cdr``: the slow, authoritative way."""
        ts = self.typestore
        sec, nanosec = divmod(int(stamp_ns), _NS_PER_S)
        header = ts.types["std_msgs/msg/Header"](ts.types["builtin_interfaces/msg/Time"](sec, nanosec), "")
        msg = ts.types[JOINT_STATE](header, self.names, position, velocity, effort)
        return bytes(ts.serialize_cdr(msg, JOINT_STATE))

    def serialize(
        self,
        stamps_ns: NDArray[np.int64],
        position: Array | None = None,
        velocity: Array | None = None,
        effort: Array | None = None,
    ) -> NDArray[np.uint8]:
        """Serialize ``len(stamps_ns)`` messages at once.

        Parameters
        ----------
        stamps_ns
            (m,) ``header.stamp`` [ns]; seconds must fit int32.
        position, velocity, effort
            (m, length) values, one row per message; None for a field of length 0.
            ``header.frame_id`` is "".

        Returns
        -------
        (m, size) uint8, row i the CDR bytes of message i (with encapsulation header).
        """
        stamps = np.asarray(stamps_ns, dtype=np.int64)
        m = stamps.shape[0]
        sec, nanosec = np.divmod(stamps, _NS_PER_S)
        if m and (sec.min() < _INT32.min or sec.max() > _INT32.max):
            raise BagError(f"stamps [{stamps.min()}, {stamps.max()}] ns do not fit builtin_interfaces/Time (int32 s)")
        out = np.empty((m, self.size), np.uint8)
        out[:] = self.template
        out[:, self.sec_offset : self.sec_offset + 4] = sec.astype("<i4").view(np.uint8).reshape(m, 4)
        out[:, self.nanosec_offset : self.nanosec_offset + 4] = nanosec.astype("<u4").view(np.uint8).reshape(m, 4)
        for field, values, length in zip(ARRAYS, (position, velocity, effort), self.lengths, strict=True):
            if not length:
                continue
            v = np.ascontiguousarray(values, dtype="<f8")
            if v.shape != (m, length):
                raise BagError(f"JointState.{field} has shape {v.shape}, expected {(m, length)}")
            o = self.offsets[field]
            out[:, o : o + 8 * length] = v.view(np.uint8).reshape(m, 8 * length)
        return out
