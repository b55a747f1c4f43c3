"""MCAP chunks read in place: decompression, CRC check and the per-channel message indexes.

The fast readers (the run reader, the bag tools' scanner) take a finalised
file's summary and read only the chunks that hold the channels they want,
through each chunk's message index, with numpy views instead of one Python
object per message. ``bag recover`` walks a damaged file record by record and
shares only :func:`decompress`.

Record layouts are those of the MCAP specification (version 0): every record is
``opcode u8, length u64, body``.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Container
from dataclasses import dataclass
from typing import BinaryIO

import numpy as np
from mcap.records import ChunkIndex
from numpy.typing import NDArray

from hydraulic_ftc.bag.errors import CorruptBagError

OP_MESSAGE, OP_CHUNK, OP_MESSAGE_INDEX = 0x05, 0x06, 0x07
MESSAGE_HEAD = 1 + 8 + 2 + 4 + 8 + 8
"""Bytes before a Message record's payload: opcode, record length, channel id, sequence, log time, publish time."""
CHUNK_HEAD = struct.Struct("<BQQQQI")
"""Chunk record up to its compression string: opcode, record length, start, end, uncompressed size, CRC-32."""
_INDEX_HEAD = struct.Struct("<BQHI")  # MessageIndex record: opcode, record length, channel id, byte length of the pairs


class ChunkDecodeError(ValueError):
    """A chunk's records do not decompress: unknown compression, or damaged compressed data."""


def decompress(compression: str, data: bytes | memoryview, size: int) -> bytes | memoryview:
    """A chunk's records from its compressed bytes (``""``: the bytes themselves, not copied).

    Raises
    ------
    ChunkDecodeError
        ``compression`` is not one of "", "zstd", "lz4", or the data are damaged.
    """
    try:
        if compression == "":
            return data
        if compression == "zstd":
            import zstandard

            return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
        if compression == "lz4":
            import lz4.frame

            return lz4.frame.decompress(data)
    except Exception as exc:  # zstandard.ZstdError, lz4's RuntimeError: any failure means damaged data
        raise ChunkDecodeError(f"chunk does not decompress ({compression}): {exc}") from exc
    raise ChunkDecodeError(f"chunk compression {compression!r} is not one of none, zstd, lz4")


@dataclass(frozen=True)
class IndexedChunk:
    """One chunk's decompressed records and the message indexes of the wanted channels."""

    data: bytes | memoryview
    """The decompressed records."""
    index: dict[int, NDArray[np.int64]]
    """Channel id -> (n, 2) rows of [log time ns, offset of the Message record in ``data``]."""

    @property
    def records(self) -> NDArray[np.uint8]:
        return np.frombuffer(self.data, np.uint8)


def read_indexed_chunk(f: BinaryIO, ci: ChunkIndex, wanted: Container[int]) -> IndexedChunk | None:
    """Read the chunk that ``ci`` (from the file's summary) points at, with the wanted channels' indexes.

    None when it cannot be read this way: not a chunk record where the index
    says, an unknown compression, data that do not decompress, or a message
    index that does not parse (the caller then reads the file with a general
    reader, which reports the damage or reads what this one cannot).

    Raises
    ------
    CorruptBagError
        The file ends inside the chunk, or the chunk's CRC-32 does not match.
    """
    f.seek(ci.chunk_start_offset)
    block = f.read(ci.chunk_length + ci.message_index_length)
    if len(block) != ci.chunk_length + ci.message_index_length:
        raise CorruptBagError(f"MCAP chunk at offset {ci.chunk_start_offset} is cut short: the file is truncated")
    op, _, _, _, usize, crc = CHUNK_HEAD.unpack_from(block, 0)
    if op != OP_CHUNK:
        return None
    (clen,) = struct.unpack_from("<I", block, CHUNK_HEAD.size)
    at = CHUNK_HEAD.size + 4 + clen
    try:
        compression = block[CHUNK_HEAD.size + 4 : at].decode()
        (rlen,) = struct.unpack_from("<Q", block, at)
        data = decompress(compression, memoryview(block)[at + 8 : at + 8 + rlen], usize)
    except (UnicodeDecodeError, struct.error, ChunkDecodeError):
        return None
    if len(data) != usize:
        return None
    if crc and zlib.crc32(data) != crc:
        raise CorruptBagError(f"MCAP chunk at offset {ci.chunk_start_offset}: CRC mismatch, the bag is corrupt")
    index: dict[int, NDArray[np.int64]] = {}
    for cid, offset in ci.message_index_offsets.items():
        if cid not in wanted:
            continue
        mo = offset - ci.chunk_start_offset
        if not ci.chunk_length <= mo <= len(block) - _INDEX_HEAD.size:
            return None
        op, _, index_cid, n = _INDEX_HEAD.unpack_from(block, mo)
        if op != OP_MESSAGE_INDEX or index_cid != cid or n % 16 or mo + _INDEX_HEAD.size + n > len(block):
            return None
        pairs = np.frombuffer(block, "<u8", count=n // 8, offset=mo + _INDEX_HEAD.size).reshape(-1, 2)
        index[cid] = pairs.astype(np.int64)
    return IndexedChunk(data, index)


@dataclass(frozen=True)
class MessageHeads:
    """Fields of the Message records at given offsets of a chunk, as arrays."""

    sequence: NDArray[np.int64]
    log_ns: NDArray[np.int64]
    start: NDArray[np.int64]
    """Offset of each payload in the chunk's records."""
    size: NDArray[np.int64]
    """Payload bytes."""


def message_heads(records: NDArray[np.uint8], offsets: NDArray[np.int64], channel: int) -> MessageHeads | None:
    """The Message records of ``channel`` at ``offsets``; None if an offset does not point at one that fits."""
    if offsets.size and (offsets.min() < 0 or offsets.max() + MESSAGE_HEAD > records.size):
        return None
    head = np.lib.stride_tricks.sliding_window_view(records, MESSAGE_HEAD)[offsets]
    lengths = np.ascontiguousarray(head[:, 1:9]).view("<u8")[:, 0].astype(np.int64)
    ids = np.ascontiguousarray(head[:, 9:11]).view("<u2")[:, 0]
    if np.any(head[:, 0] != OP_MESSAGE) or np.any(ids != channel) or np.any(lengths < MESSAGE_HEAD - 9):
        return None
    if np.any(offsets + 9 + lengths > records.size):
        return None
    return MessageHeads(
        sequence=np.ascontiguousarray(head[:, 11:15]).view("<u4")[:, 0].astype(np.int64),
        log_ns=np.ascontiguousarray(head[:, 15:23]).view("<u8")[:, 0].astype(np.int64),
        start=offsets + MESSAGE_HEAD,
        size=lengths - (MESSAGE_HEAD - 9),
    )
