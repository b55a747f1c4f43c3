"""The in-place chunk reader against files written and read by the mcap library."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from hydraulic_ftc.bag.errors import CorruptBagError
from hydraulic_ftc.bag.mcap_chunks import ChunkDecodeError, decompress, message_heads, read_indexed_chunk


def _write(path: Path, compression: CompressionType) -> None:
    with path.open("wb") as f:
        writer = Writer(f, chunk_size=4096, compression=compression)
        writer.start(profile="ros2")
        schema = writer.register_schema("s", "ros2msg", b"")
        a = writer.register_channel("/a", "cdr", schema)
        b = writer.register_channel("/b", "cdr", schema)
        for i in range(500):
            writer.add_message(a, log_time=1000 + i, publish_time=i, data=bytes([i % 251]) * (8 + i % 5), sequence=i)
            if i % 3 == 0:
                writer.add_message(b, log_time=2000 + i, publish_time=i, data=b"b" * 20, sequence=7 * i)
        writer.finish()


def _by_mcap(path: Path) -> dict[str, list[tuple[int, int, bytes]]]:
    out: dict[str, list[tuple[int, int, bytes]]] = {}
    with path.open("rb") as f:
        for _, channel, msg in make_reader(f, validate_crcs=True).iter_messages(log_time_order=False):
            out.setdefault(channel.topic, []).append((msg.log_time, msg.sequence, msg.data))
    return out


@pytest.mark.parametrize("compression", [CompressionType.NONE, CompressionType.ZSTD, CompressionType.LZ4])
def test_indexed_chunks_give_what_the_mcap_reader_gives(tmp_path: Path, compression: CompressionType) -> None:
    path = tmp_path / "x.mcap"
    _write(path, compression)
    got: dict[str, list[tuple[int, int, bytes]]] = {}
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
        assert summary is not None and len(summary.chunk_indexes) > 1
        topics = {cid: c.topic for cid, c in summary.channels.items()}
        for ci in summary.chunk_indexes:
            chunk = read_indexed_chunk(f, ci, topics)
            assert chunk is not None
            for cid, index in chunk.index.items():
                heads = message_heads(chunk.records, index[:, 1], cid)
                assert heads is not None
                np.testing.assert_array_equal(heads.log_ns, index[:, 0])
                data = bytes(chunk.data)
                got.setdefault(topics[cid], []).extend(
                    (int(t), int(s), data[a : a + n])
                    for t, s, a, n in zip(heads.log_ns, heads.sequence, heads.start, heads.size, strict=True)
                )
    want = _by_mcap(path)
    assert {t: sorted(v) for t, v in got.items()} == {t: sorted(v) for t, v in want.items()}


def test_a_flipped_byte_is_a_crc_mismatch_and_a_wrong_channel_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    _write(path, CompressionType.NONE)
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    ci = summary.chunk_indexes[0]
    raw = bytearray(path.read_bytes())
    raw[ci.chunk_start_offset + ci.chunk_length - 5] ^= 0xFF  # inside the chunk's records
    path.write_bytes(bytes(raw))
    with path.open("rb") as f, pytest.raises(CorruptBagError, match="CRC mismatch"):
        read_indexed_chunk(f, ci, set(ci.message_index_offsets))
    _write(path, CompressionType.NONE)
    with path.open("rb") as f:
        chunk = read_indexed_chunk(f, ci, set(ci.message_index_offsets))
    assert chunk is not None
    cid, index = next(iter(chunk.index.items()))
    assert message_heads(chunk.records, index[:, 1], cid + 100) is None, "records of another channel"
    assert message_heads(chunk.records, index[:, 1] + 1, cid) is None, "offsets that miss the records"


def test_a_truncated_file_is_corrupt(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    _write(path, CompressionType.ZSTD)
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    last = summary.chunk_indexes[-1]
    path.write_bytes(path.read_bytes()[: last.chunk_start_offset + 10])
    with path.open("rb") as f, pytest.raises(CorruptBagError, match="cut short"):
        read_indexed_chunk(f, last, set(last.message_index_offsets))


def test_decompress_refuses_unknown_and_damaged_data() -> None:
    with pytest.raises(ChunkDecodeError, match="not one of"):
        decompress("bz2", b"abc", 3)
    with pytest.raises(ChunkDecodeError, match="zstd"):
        decompress("zstd", b"not a frame", 10)
    assert bytes(decompress("", memoryview(b"abc"), 3)) == b"abc"
