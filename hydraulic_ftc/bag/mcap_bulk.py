"""rosbags' rosbag2 writer with a bulk message path for MCAP storage.

``rosbags.rosbag2.Writer.write`` costs about 3-5 us per message in Python (record
buffers, connection lookup, a per-message index entry that ``close_chunk`` packs
one integer at a time), which is most of the time budget of a 160 000-message run
bag. :class:`BulkWriter` keeps rosbags for everything else (connections, schemas,
QoS, summary, ``metadata.yaml``) and adds :meth:`BulkWriter.write_rows`, which
lays out the MCAP message records and message indexes of many fixed-size
messages with numpy. The records are byte-for-byte what ``McapWriter.write``
produces; chunks additionally carry their CRC-32, which rosbags leaves 0.

This subclasses rosbags' ``McapWriter`` and relies on its pending-chunk state
(``chunk``, ``chunks``, ``channel_stats``); the tests read the result back with
both rosbags and the independent ``mcap`` reader so that a rosbags change that
breaks this shows up there.
"""

from __future__ import annotations

import os
import struct
import zlib
from collections import defaultdict
from collections.abc import Mapping, Sequence
from io import BytesIO
from pathlib import Path
from typing import ClassVar, Literal

import numpy as np
from numpy.typing import NDArray
from rosbags.interfaces import Connection
from rosbags.rosbag2 import StoragePlugin, Writer, WriterError
from rosbags.rosbag2.storage_mcap import McapWriter, PendingChunk

from hydraulic_ftc.bag.errors import BagError

CHUNK_SIZE = 2**20
"""A chunk is closed once its uncompressed content exceeds this [bytes], as in rosbags' McapWriter."""

_OP_MESSAGE, _OP_CHUNK, _OP_MESSAGE_INDEX = 0x05, 0x06, 0x07
_MESSAGE_HEAD = 1 + 8 + 2 + 4 + 8 + 8  # opcode, record length, channel id, sequence, log time, publish time


def _record(op: int, *parts: bytes | memoryview) -> bytes:
    body = b"".join(parts)
    return struct.pack("<BQ", op, len(body)) + body


def _string(s: str) -> bytes:
    data = s.encode()
    return struct.pack("<I", len(data)) + data


class BulkMcapStorage(McapWriter):
    """rosbags' MCAP storage writer plus :meth:`write_rows`; chunks get a CRC-32."""

    def write_rows(
        self, ids: Sequence[int], timestamps: NDArray[np.int64], payloads: Sequence[NDArray[np.uint8]]
    ) -> None:
        """Write message i of every channel for each i, channel by channel in ``ids`` order.

        Parameters
        ----------
        ids
            Channel (connection) ids.
        timestamps
            (m,) log time = publish time of row i [ns], >= 0.
        payloads
            One (m, size) uint8 array per channel: row i is the serialized message of row i.
        """
        m = len(timestamps)
        if m == 0:
            return
        stamps = np.ascontiguousarray(timestamps, dtype="<u8")
        starts = np.cumsum([0] + [_MESSAGE_HEAD + p.shape[1] for p in payloads])
        width = int(starts[-1])
        rows = np.empty((m, width), np.uint8)
        stamp_bytes = stamps.view(np.uint8).reshape(m, 8)
        for cid, payload, c in zip(ids, payloads, starts[:-1], strict=True):
            head = struct.pack("<BQHI", _OP_MESSAGE, _MESSAGE_HEAD - 9 + payload.shape[1], cid, 0)
            rows[:, c : c + 15] = np.frombuffer(head, np.uint8)
            rows[:, c + 15 : c + 23] = stamp_bytes
            rows[:, c + 23 : c + 31] = stamp_bytes
            rows[:, c + 31 : c + _MESSAGE_HEAD + payload.shape[1]] = payload
        a = 0
        while a < m:
            bio = self.chunk.bio
            # Round up so that, like McapWriter.write, a chunk closes only once it exceeds CHUNK_SIZE.
            b = min(m, a + max(1, -(-(CHUNK_SIZE - bio.tell()) // width)))
            base = bio.tell()
            bio.write(rows[a:b].data)
            row_offsets = np.arange(b - a, dtype=np.uint64) * np.uint64(width) + np.uint64(base)
            for cid, c in zip(ids, starts[:-1], strict=True):
                self.chunk.msgs[cid].append(np.column_stack((stamps[a:b], row_offsets + np.uint64(c))))
            self.chunk.message_start_time = min(self.chunk.message_start_time, int(stamps[a:b].min()))
            self.chunk.message_end_time = max(self.chunk.message_end_time, int(stamps[a:b].max()))
            if bio.tell() > CHUNK_SIZE:
                self.close_chunk()
            a = b
        self.message_start_time = min(self.message_start_time, int(stamps.min()))
        self.message_end_time = max(self.message_end_time, int(stamps.max()))
        for cid in ids:
            self.channel_stats[cid] += m

    def close_chunk(self) -> None:
        """McapWriter.close_chunk with the index packed by numpy and the chunk's CRC-32 set."""
        chunk = self.chunk
        data = chunk.bio.getvalue()
        compressed = self.compressor(data)
        chunk_start = self.bio.tell()
        self.bio.write(
            _record(
                _OP_CHUNK,
                struct.pack("<QQQI", chunk.message_start_time, chunk.message_end_time, len(data), zlib.crc32(data)),
                _string(self.compression),
                struct.pack("<Q", len(compressed)),
                compressed,
            )
        )
        chunk_end = self.bio.tell()
        offsets: list[tuple[int, int]] = []
        for cid, entries in chunk.msgs.items():
            # Entries are (log time, offset) tuples from McapWriter.write or (k, 2) arrays from write_rows.
            index = np.concatenate([np.asarray(e, dtype="<u8").reshape(-1, 2) for e in entries])
            offsets.append((cid, self.bio.tell()))
            self.bio.write(_record(_OP_MESSAGE_INDEX, struct.pack("<HI", cid, index.nbytes), index.tobytes()))
        rec = BytesIO()
        rec.write(
            struct.pack(
                "<QQQQI",
                chunk.message_start_time,
                chunk.message_end_time,
                chunk_start,
                chunk_end - chunk_start,
                len(offsets) * 10,
            )
        )
        for cid, offset in offsets:
            rec.write(struct.pack("<HQ", cid, offset))
        rec.write(struct.pack("<Q", self.bio.tell() - chunk_end))
        rec.write(_string(self.compression))
        rec.write(struct.pack("<QQ", len(compressed), len(data)))
        self.chunks.append(rec)
        self.chunk = PendingChunk(2**63 - 1, 0, BytesIO(), defaultdict(list))


class BulkWriter(Writer):
    """A rosbags rosbag2 ``Writer`` on MCAP storage with a bulk :meth:`write_rows`.

    Parameters
    ----------
    path
        Bag directory to create; it must not exist.
    version
        rosbag2 bag format version.
    """

    STORAGE_PLUGINS: ClassVar[Mapping[StoragePlugin, type[McapWriter]]] = {
        **Writer.STORAGE_PLUGINS,
        StoragePlugin.MCAP: BulkMcapStorage,
    }

    def __init__(self, path: Path | str, *, version: Literal[8, 9] = 9) -> None:
        super().__init__(path, version=version, storage_plugin=StoragePlugin.MCAP)

    def write_rows(
        self, connections: Sequence[Connection], timestamps: NDArray[np.int64], payloads: Sequence[NDArray[np.uint8]]
    ) -> None:
        """Write row i of every payload, for each i, as a message on its connection at ``timestamps[i]`` [ns].

        Equivalent to ``for i: for c, p in zip(connections, payloads): self.write(c, timestamps[i], p[i])``.
        """
        if not isinstance(self.storage, BulkMcapStorage):
            raise WriterError("Bag was not opened.")
        if len(payloads) != len(connections):
            raise WriterError(f"{len(payloads)} payload arrays for {len(connections)} connections.")
        m = len(timestamps)
        for c, p in zip(connections, payloads, strict=True):
            if not any(c is x for x in self.connections):
                raise WriterError(f"Tried to write to unknown connection {c!r}.")
            if p.dtype != np.uint8 or p.ndim != 2 or p.shape[0] != m:
                raise WriterError(f"Payloads of {c.topic} must be ({m}, size) uint8, not {p.shape} {p.dtype}.")
        if m == 0:
            return
        if np.min(timestamps) < 0:
            raise WriterError(f"Negative timestamp {np.min(timestamps)} ns; MCAP log times are unsigned.")
        self.storage.write_rows([c.id for c in connections], timestamps, payloads)
        for c in connections:
            self.counts[c.id] += m
        self.min_timestamp = min(self.min_timestamp, int(np.min(timestamps)))
        self.max_timestamp = max(self.max_timestamp, int(np.max(timestamps)))


def name_as_rosbag2(writer: Writer) -> Path:
    """Rename an opened writer's MCAP file to ``<name>_0.mcap``, as ``ros2 bag record`` names it; returns the path.

    rosbags' MCAP storage names its file ``<name>.mcap`` and cannot be told otherwise.
    Call this right after ``open``, before a chunk reaches the file: a rename keeps
    the open file (POSIX), and ``Writer.close`` lists ``storage.path``'s name in
    metadata.yaml.

    Raises
    ------
    BagError
        The file cannot be renamed.
    """
    storage = writer.storage
    if not isinstance(storage, McapWriter):
        raise BagError(f"bag {writer.path} is not open on MCAP storage")
    target = writer.path / f"{writer.path.name}_0.mcap"
    try:
        os.rename(storage.path, target)
    except OSError as exc:
        raise BagError(f"cannot name the bag file {target}: {exc}") from exc
    storage.path = target
    return target
