"""Recovering a rosbag2 MCAP bag whose recording did not finish (``hydraulic-ftc bag recover DIR``).

A recorder that is SIGKILLed, or loses power, leaves an MCAP file with no
summary and no footer, perhaps a last chunk cut short or damaged, and no
``metadata.yaml``. The recorder (:mod:`hydraulic_ftc.nodes.bag_recorder`) closes
and flushes a chunk at least once a second, so everything but the last second
is in complete chunks on disk. :func:`recover` turns that into a complete bag:

1. It reads the file record by record from the start and keeps the *longest
   intact prefix*: every record that is complete, and for a chunk, whose
   compressed bytes decompress to the declared size, whose CRC-32 matches (when
   the writer set one) and whose inner records (schemas, channels, messages) all
   parse and refer to known schemas and channels. A chunk is taken whole or not
   at all. The first record that is cut short or damaged ends the prefix: what
   follows cannot be framed with confidence, and is reported as dropped bytes.
2. It writes a new, complete MCAP with the reference writer (``mcap``'s
   ``Writer``): profile ``ros2``, the same schemas (ros2msg with dependencies)
   and channels (with their ``offered_qos_profiles`` metadata), every recovered
   message with its log time, publish time and sequence, chunked and compressed
   as the original was, with message indexes, chunk indexes, statistics,
   summary offsets, and CRCs of the chunks, the data section and the summary.
3. It writes ``metadata.yaml`` (rosbag2 version 9) from what was recovered:
   per-topic counts, type, serialization format, offered QoS (as the v9 YAML
   list), ``type_description_hash`` and the time range.

Files are never lost: the new MCAP is written next to the original under a
temporary name, the original is kept under its name plus ``.orig`` (``bag_0.mcap.orig``;
a hard link, so it costs no space and no copy), and the new file is then renamed over
the original's name atomically, so that the bag's file exists at every instant. A ``metadata.yaml``
that was there is kept as ``metadata.yaml.orig``. If an ``.orig`` exists already
the recovery refuses rather than overwrite an earlier original.

A bag that is complete already (footer and summary readable) is left alone;
if only its ``metadata.yaml`` is missing, that is written from the MCAP summary.

This module does not import rclpy: it runs wherever the bag tools run.
"""

from __future__ import annotations

import fcntl
import os
import shutil
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import yaml
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.writer import CompressionType, IndexType, Writer
from rosbags.rosbag2.errors import ReaderError
from rosbags.rosbag2.metadata import dump_qos_v9, parse_qos
from rosbags.typesys import Stores, TypesysError, get_types_from_msg, get_typestore

from hydraulic_ftc.bag.errors import NoMcapFileError, NotMcapError, RecoverError, UnrecoverableError
from hydraulic_ftc.bag.mcap_chunks import ChunkDecodeError, decompress

BAG_VERSION = 9
"""rosbag2 metadata version written."""

CHUNK_SIZE = 2**20
"""Uncompressed size at which the recovered file's writer closes a chunk [bytes], as rosbags' and rosbag2's."""

ORIG_SUFFIX = ".orig"
"""Suffix under which the original MCAP file and metadata.yaml are kept."""

_MAGIC = b"\x89MCAP0\r\n"
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
_OP_MESSAGE_INDEX, _OP_CHUNK_INDEX, _OP_ATTACHMENT, _OP_ATTACHMENT_INDEX = 0x07, 0x08, 0x09, 0x0A
_OP_STATISTICS, _OP_METADATA, _OP_METADATA_INDEX, _OP_SUMMARY_OFFSET, _OP_DATA_END = 0x0B, 0x0C, 0x0D, 0x0E, 0x0F
# Records that may stand in the data section outside chunks and that carry nothing to recover.
_SKIPPED = {
    _OP_MESSAGE_INDEX,
    _OP_CHUNK_INDEX,
    _OP_ATTACHMENT_INDEX,
    _OP_METADATA_INDEX,
    _OP_STATISTICS,
    _OP_SUMMARY_OFFSET,
}
_RECORD_HEAD = struct.Struct("<BQ")
_CHUNK_FIELDS = struct.Struct("<QQQI")  # message start, message end, uncompressed size, uncompressed CRC-32
_MESSAGE_FIELDS = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")
_COMPRESSION = {"": CompressionType.NONE, "zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4}


# -- the report ------------------------------------------------------------------


@dataclass(frozen=True)
class TopicReport:
    """One recovered topic."""

    topic: str
    msgtype: str
    count: int
    """Messages recovered."""
    type_description_hash: str
    """RIHS01 hash written to metadata.yaml ('' if it could not be found or computed)."""


@dataclass(frozen=True)
class RecoverReport:
    """What :func:`recover` found and did."""

    bag_dir: Path
    mcap_path: Path
    """The bag's MCAP file (rewritten unless :attr:`complete`)."""
    complete: bool
    """The MCAP was finalised already; it was not rewritten."""
    metadata_written: bool
    """A new ``metadata.yaml`` was written."""
    kept: tuple[Path, ...]
    """Originals kept next to the bag's files (``<name>_0.mcap.orig``, ``metadata.yaml.orig``)."""
    topics: tuple[TopicReport, ...]
    start_ns: int
    """Earliest log time recovered [ns since the epoch]; 0 without messages."""
    end_ns: int
    """Latest log time recovered [ns since the epoch]; 0 without messages."""
    chunks: int
    """Intact chunks read (complete bag: chunks in its index)."""
    file_bytes: int
    """Size of the original MCAP file [bytes]."""
    bytes_dropped: int
    """Bytes at the end of the original that did not form intact records [bytes] (0 if complete)."""
    dropped_at: int | None
    """File offset of the first dropped byte [bytes], None if nothing was dropped."""
    dropped_reason: str | None
    """Why the bytes from :attr:`dropped_at` on were dropped."""
    notes: tuple[str, ...] = ()
    """Anything else worth knowing (a type hash that could not be computed, metadata records kept, ...)."""

    @property
    def counts(self) -> dict[str, int]:
        """Messages recovered per topic."""
        return {t.topic: t.count for t in self.topics}

    @property
    def message_count(self) -> int:
        """Messages recovered in all."""
        return sum(t.count for t in self.topics)


# -- reading what is on disk ---------------------------------------------------------


class _DamageError(Exception):
    """A record that is cut short or damaged; the message says how (internal: ends the intact prefix)."""


@dataclass
class _Schema:
    name: str
    encoding: str
    data: bytes


@dataclass
class _Channel:
    schema_id: int
    topic: str
    message_encoding: str
    metadata: dict[str, str]


class _Body:
    """A cursor over one record's body that raises :class:`_DamageError` instead of reading past its end."""

    def __init__(self, data: bytes | memoryview, what: str) -> None:
        self.data = memoryview(data)
        self.pos = 0
        self.what = what

    def take(self, n: int) -> memoryview:
        if n < 0 or self.pos + n > len(self.data):
            raise _DamageError(f"{self.what}: a field runs past the end of the record")
        out = self.data[self.pos : self.pos + n]
        self.pos += n
        return out

    def unpack(self, st: struct.Struct) -> tuple[Any, ...]:
        return st.unpack(self.take(st.size))

    def u16(self) -> int:
        return int(self.unpack(_U16)[0])

    def u32(self) -> int:
        return int(self.unpack(_U32)[0])

    def u64(self) -> int:
        return int(self.unpack(_U64)[0])

    def bytes32(self) -> bytes:
        return bytes(self.take(self.u32()))

    def string(self) -> str:
        raw = self.bytes32()
        try:
            return raw.decode()
        except UnicodeDecodeError as exc:
            raise _DamageError(f"{self.what}: a string is not UTF-8") from exc

    def string_map(self) -> dict[str, str]:
        inner = _Body(self.take(self.u32()), self.what)
        out = {}
        while inner.pos < len(inner.data):
            key = inner.string()
            out[key] = inner.string()
        return out


def _parse_schema(body: _Body) -> tuple[int, _Schema]:
    sid = body.u16()
    if sid == 0:
        raise _DamageError("schema record with the reserved id 0")
    return sid, _Schema(body.string(), body.string(), body.bytes32())


def _parse_channel(body: _Body) -> tuple[int, _Channel]:
    cid = body.u16()
    schema_id = body.u16()
    return cid, _Channel(schema_id, body.string(), body.string(), body.string_map())


@dataclass
class _Scan:
    """What the intact prefix of a file holds, as it is read (the schemas and channels so far, the counts)."""

    schemas: dict[int, _Schema] = field(default_factory=dict)
    channels: dict[int, _Channel] = field(default_factory=dict)
    counts: dict[int, int] = field(default_factory=dict)
    start_ns: int = 0
    end_ns: int = 0
    chunks: int = 0
    records: int = 0  # intact records after the header that held something (chunks, schemas, messages, ...)
    compression: str = ""
    rosbag2_metadata: dict[str, Any] | None = None
    notes: list[str] = field(default_factory=list)


def _is_new_schema(schemas: dict[int, _Schema], sid: int, schema: _Schema) -> bool:
    """True if ``schema`` is new; a repeated identical schema is fine, a different one under its id is not."""
    known = schemas.get(sid)
    if known is None:
        return True
    if known != schema:
        raise _DamageError(f"schema id {sid} is redefined differently")
    return False


def _is_new_channel(schemas: dict[int, _Schema], channels: dict[int, _Channel], cid: int, channel: _Channel) -> bool:
    """True if ``channel`` is new; its schema must be known, a different channel under its id is damage."""
    if channel.schema_id != 0 and channel.schema_id not in schemas:
        raise _DamageError(f"channel {cid} ({channel.topic}) refers to unknown schema {channel.schema_id}")
    known = channels.get(cid)
    if known is None:
        return True
    if known != channel:
        raise _DamageError(f"channel id {cid} is redefined differently")
    return False


class _Output:
    """The recovered file, written with ``mcap``'s reference writer as the intact records are found."""

    def __init__(self, stream: BinaryIO, library: str) -> None:
        self.stream = stream
        self.library = library
        self.writer: Writer | None = None
        self.schema_ids: dict[int, int] = {}
        self.channel_ids: dict[int, int] = {}

    def open(self, compression: str) -> Writer:
        # Deferred to the first chunk, so that the recovered file is compressed as the original's chunks were.
        if self.writer is None:
            self.writer = Writer(
                self.stream,
                chunk_size=CHUNK_SIZE,
                compression=_COMPRESSION[compression],
                index_types=IndexType.ALL,
                repeat_channels=True,
                repeat_schemas=True,
                use_chunking=True,
                use_statistics=True,
                use_summary_offsets=True,
                enable_crcs=True,
                enable_data_crcs=True,
            )
            self.writer.start(profile="ros2", library=self.library)
        return self.writer

    def schema(self, sid: int, schema: _Schema, compression: str) -> None:
        self.schema_ids[sid] = self.open(compression).register_schema(schema.name, schema.encoding, schema.data)

    def channel(self, cid: int, channel: _Channel, compression: str) -> None:
        self.channel_ids[cid] = self.open(compression).register_channel(
            channel.topic,
            channel.message_encoding,
            self.schema_ids.get(channel.schema_id, 0),
            channel.metadata,
        )


def _read_records(f: BinaryIO, start: int, size: int) -> Iterator[tuple[int, int, int, bytes | None]]:
    """Yield (offset, opcode, length, body or None for skipped records) of the complete records from ``start``.

    Raises :class:`_DamageError` at a record that does not fit in the file.
    """
    pos = start
    while pos < size:
        if pos + _RECORD_HEAD.size > size:
            raise _DamageError(f"record header cut short ({size - pos} of {_RECORD_HEAD.size} bytes)")
        f.seek(pos)
        op, length = _RECORD_HEAD.unpack(f.read(_RECORD_HEAD.size))
        end = pos + _RECORD_HEAD.size + length
        if end > size:
            present = size - pos - _RECORD_HEAD.size
            raise _DamageError(f"record 0x{op:02x} of {length} bytes cut short ({present} present)")
        if op in _SKIPPED or op >= 0x80:  # indexes are rebuilt; 0x80-0xff are private records (MCAP spec)
            yield pos, op, length, None
        else:
            body = f.read(length)
            if len(body) != length:
                raise _DamageError(f"record 0x{op:02x} could not be read in full")
            yield pos, op, length, body
        pos = end


def _chunk_records(body: bytes, scan: _Scan) -> tuple[str, list[tuple[int, Any]]]:
    """Parse and check one chunk record's body; return its compression and inner (opcode, parsed) records.

    Nothing is applied to ``scan``: a chunk is taken whole or not at all.
    """
    b = _Body(body, "chunk")
    _start, _end, size, crc = b.unpack(_CHUNK_FIELDS)
    compression = b.string()
    data = b.take(b.u64())
    try:
        raw = decompress(compression, data, size)
    except ChunkDecodeError as exc:
        raise _DamageError(str(exc)) from exc
    if len(raw) != size:
        raise _DamageError(f"chunk decompresses to {len(raw)} bytes, not the {size} it declares")
    if crc and zlib.crc32(raw) != crc:
        raise _DamageError(f"chunk CRC-32 mismatch (stored {crc:08x}, computed {zlib.crc32(raw):08x})")
    schemas = dict(scan.schemas)
    channels = dict(scan.channels)
    inner: list[tuple[int, Any]] = []
    pos, view = 0, memoryview(raw)
    while pos < size:
        if pos + _RECORD_HEAD.size > size:
            raise _DamageError("chunk: an inner record header runs past the chunk's end")
        op, length = _RECORD_HEAD.unpack_from(view, pos)
        end = pos + _RECORD_HEAD.size + length
        if end > size:
            raise _DamageError(f"chunk: inner record 0x{op:02x} runs past the chunk's end")
        rec = _Body(view[pos + _RECORD_HEAD.size : end], f"record 0x{op:02x} in a chunk")
        if op == _OP_SCHEMA:
            sid, schema = _parse_schema(rec)
            if _is_new_schema(schemas, sid, schema):
                schemas[sid] = schema
                inner.append((op, (sid, schema)))
        elif op == _OP_CHANNEL:
            cid, channel = _parse_channel(rec)
            if _is_new_channel(schemas, channels, cid, channel):
                channels[cid] = channel
                inner.append((op, (cid, channel)))
        elif op == _OP_MESSAGE:
            cid, sequence, log_time, publish_time = rec.unpack(_MESSAGE_FIELDS)
            if cid not in channels:
                raise _DamageError(f"chunk: a message on unknown channel {cid}")
            inner.append((op, (cid, sequence, log_time, publish_time, bytes(rec.take(len(rec.data) - rec.pos)))))
        elif op < 0x80:  # 0x80-0xff: private records, skipped; anything else has no place in a chunk
            raise _DamageError(f"chunk: record 0x{op:02x} cannot stand in a chunk")
        pos = end
    return compression, inner


def _scan_and_write(path: Path, out: _Output, scan: _Scan) -> tuple[int, int | None, str | None]:
    """Read ``path``'s intact prefix into ``out``; return (file size, first dropped offset, why)."""
    size = path.stat().st_size
    with path.open("rb") as f:
        head = f.read(len(_MAGIC))
        if len(head) < len(_MAGIC) or head != _MAGIC:
            if _MAGIC.startswith(head):
                raise UnrecoverableError(
                    f"'{path}' holds {size} bytes, not even the MCAP magic: nothing was flushed to it "
                    "(a recorder killed within its first second?)"
                )
            raise NotMcapError(path, f"it starts with {head[:8]!r}, not the MCAP magic")
        try:
            records = _read_records(f, len(_MAGIC), size)
            first = next(records, None)
            if first is None or first[1] != _OP_HEADER or first[3] is None:
                raise _DamageError("no header record after the magic")
            header = _Body(first[3], "header")
            profile, library = header.string(), header.string()
        except _DamageError as exc:
            raise UnrecoverableError(f"'{path}': its MCAP header is cut short or damaged ({exc})") from None
        if profile != "ros2":
            raise NotMcapError(path, f"its profile is {profile!r}, not ros2 (not a rosbag2 bag)")
        out.library = f"{library}; recovered by hydraulic_ftc" if library else "hydraulic_ftc recover"
        pos = first[0] + _RECORD_HEAD.size + first[2]
        try:
            for offset, op, length, body in records:
                if op == _OP_DATA_END or op == _OP_FOOTER:
                    # The data section ended; what follows is a summary, rebuilt here anyway.
                    pos = size
                    break
                if body is not None:
                    _apply(op, body, scan, out, offset)
                    scan.records += 1
                pos = offset + _RECORD_HEAD.size + length
        except _DamageError as exc:
            return size, pos, f"{exc} (at offset {pos})"
        return size, None, None


def _apply(op: int, body: bytes, scan: _Scan, out: _Output, offset: int) -> None:
    """Check one complete top-level record and write what it holds to ``out``."""
    if op == _OP_CHUNK:
        compression, inner = _chunk_records(body, scan)
        if scan.chunks and compression != scan.compression:
            scan.notes.append(f"chunk at offset {offset} is compressed {compression or 'none'!r}, others differently")
        if not scan.chunks:
            scan.compression = compression
        scan.chunks += 1
        for iop, item in inner:
            _apply_inner(iop, item, scan, out)
    elif op == _OP_SCHEMA:
        sid, schema = _parse_schema(_Body(body, "schema"))
        if _is_new_schema(scan.schemas, sid, schema):
            _apply_inner(op, (sid, schema), scan, out)
    elif op == _OP_CHANNEL:
        cid, channel = _parse_channel(_Body(body, "channel"))
        if _is_new_channel(scan.schemas, scan.channels, cid, channel):
            _apply_inner(op, (cid, channel), scan, out)
    elif op == _OP_MESSAGE:
        rec = _Body(body, "message")
        cid, sequence, log_time, publish_time = rec.unpack(_MESSAGE_FIELDS)
        if cid not in scan.channels:
            raise _DamageError(f"a message on unknown channel {cid}")
        _apply_inner(op, (cid, sequence, log_time, publish_time, bytes(rec.take(len(rec.data) - rec.pos))), scan, out)
    elif op == _OP_METADATA:
        rec = _Body(body, "metadata")
        name, data = rec.string(), rec.string_map()
        if name == "rosbag2":  # the writer's own copy of metadata.yaml: regenerated, but its custom data is kept
            try:
                scan.rosbag2_metadata = yaml.safe_load(data.get("serialized_metadata", "")) or {}
            except yaml.YAMLError:
                scan.notes.append("the file's rosbag2 metadata record is not YAML; ignored")
        else:
            out.open(scan.compression).add_metadata(name, data)
    elif op == _OP_ATTACHMENT:
        rec = _Body(body, "attachment")
        log_time, create_time = rec.u64(), rec.u64()
        name, media_type = rec.string(), rec.string()
        data = bytes(rec.take(rec.u64()))
        out.open(scan.compression).add_attachment(create_time, log_time, name, media_type, data)
    elif op == _OP_HEADER:
        raise _DamageError("a second header record")
    else:
        raise _DamageError(f"unknown record opcode 0x{op:02x}")


def _apply_inner(op: int, item: Any, scan: _Scan, out: _Output) -> None:
    if op == _OP_SCHEMA:
        sid, schema = item
        scan.schemas[sid] = schema
        out.schema(sid, schema, scan.compression)
    elif op == _OP_CHANNEL:
        cid, channel = item
        scan.channels[cid] = channel
        scan.counts.setdefault(cid, 0)
        out.channel(cid, channel, scan.compression)
    else:
        cid, sequence, log_time, publish_time, data = item
        writer = out.open(scan.compression)
        writer.add_message(out.channel_ids[cid], log_time, data, publish_time, sequence)
        if not any(scan.counts.values()):
            scan.start_ns = scan.end_ns = log_time
        scan.start_ns = min(scan.start_ns, log_time)
        scan.end_ns = max(scan.end_ns, log_time)
        scan.counts[cid] = scan.counts.get(cid, 0) + 1


# -- metadata.yaml -------------------------------------------------------------------------


def type_hash(msgtype: str, schema: _Schema | None) -> str:
    """RIHS01 hash of ``msgtype`` from its MCAP schema (ros2msg with dependencies), '' if it cannot be computed."""
    if schema is None or schema.encoding != "ros2msg":
        return ""
    try:
        store = get_typestore(Stores.EMPTY)
        store.register(get_types_from_msg(schema.data.decode(), msgtype))
        return store.hash_rihs01(msgtype)
    except (TypesysError, KeyError, UnicodeDecodeError):
        return ""


def _offered_qos(channel: _Channel) -> list[dict[str, Any]]:
    """The channel's offered QoS as the v9 YAML list (rosbag2 v8's integer enums are normalised too)."""
    text = channel.metadata.get("offered_qos_profiles", "")
    try:
        return dump_qos_v9(parse_qos(text))  # type: ignore[return-value]
    except (ReaderError, KeyError, TypeError, AttributeError):
        return []


def _metadata(
    file_name: str,
    scan: _Scan,
    old: dict[str, Any] | None,
    extra_custom: dict[str, str],
) -> tuple[dict[str, Any], list[TopicReport]]:
    """The rosbag2 v9 ``rosbag2_bagfile_information`` of a recovered file, and the per-topic report."""
    old = old or scan.rosbag2_metadata or {}
    old_hashes = {
        t.get("topic_metadata", {}).get("name"): t.get("topic_metadata", {}).get("type_description_hash", "")
        for t in old.get("topics_with_message_count") or []
        if isinstance(t, dict)
    }
    topics_meta = []
    reports = []
    for cid, channel in scan.channels.items():
        schema = scan.schemas.get(channel.schema_id)
        msgtype = schema.name if schema is not None else ""
        # The channel's own hash (rosbag2 writes topic_type_hash), else the old metadata's, else computed.
        digest = channel.metadata.get("topic_type_hash") or old_hashes.get(channel.topic) or type_hash(msgtype, schema)
        if not digest:
            scan.notes.append(f"{channel.topic}: no type_description_hash (schema {schema and schema.encoding!r})")
        count = scan.counts.get(cid, 0)
        topics_meta.append(
            {
                "topic_metadata": {
                    "name": channel.topic,
                    "type": msgtype,
                    "serialization_format": channel.message_encoding,
                    "offered_qos_profiles": _offered_qos(channel),
                    "type_description_hash": digest,
                },
                "message_count": count,
            }
        )
        reports.append(TopicReport(channel.topic, msgtype, count, digest))
    total = sum(scan.counts.values())
    start = scan.start_ns if total else 0
    duration = scan.end_ns - scan.start_ns if total else 0
    custom = dict(old.get("custom_data") or {})
    custom.update(extra_custom)
    info = {
        "version": BAG_VERSION,
        "storage_identifier": "mcap",
        "relative_file_paths": [file_name],
        "duration": {"nanoseconds": duration},
        "starting_time": {"nanoseconds_since_epoch": start},
        "message_count": total,
        "topics_with_message_count": topics_meta,
        # Chunk compression is the storage's business; rosbag2 leaves these empty for it.
        "compression_format": "",
        "compression_mode": "",
        "files": [
            {
                "path": file_name,
                "starting_time": {"nanoseconds_since_epoch": start},
                "duration": {"nanoseconds": duration},
                "message_count": total,
            }
        ],
        "custom_data": custom or None,
        "ros_distro": old.get("ros_distro") or "rosbags",
    }
    return info, reports


def _dump_metadata(info: dict[str, Any]) -> str:
    return yaml.safe_dump({"rosbag2_bagfile_information": info}, sort_keys=False, default_flow_style=False)


def _write_atomically(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    tmp.replace(path)


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


# -- finding the file --------------------------------------------------------------------------


def _old_metadata(bag_dir: Path) -> dict[str, Any] | None:
    meta = bag_dir / "metadata.yaml"
    if not meta.is_file():
        return None
    try:
        doc = yaml.safe_load(meta.read_text(encoding="utf-8"))
    except (yaml.YAMLError, UnicodeDecodeError, OSError):
        return None
    info = doc.get("rosbag2_bagfile_information") if isinstance(doc, dict) else None
    return info if isinstance(info, dict) else None


def find_mcap(bag_dir: Path) -> Path:
    """The one MCAP file of ``bag_dir``: the one its metadata.yaml names, else the one ``*.mcap`` in it.

    Raises
    ------
    NoMcapFileError
        ``bag_dir`` is not a directory, or holds no MCAP file, or several.
    """
    if not bag_dir.exists():
        raise NoMcapFileError(bag_dir, "no such directory")
    if not bag_dir.is_dir():
        raise NoMcapFileError(bag_dir, "not a directory (give the bag directory, which holds the .mcap file)")
    old = _old_metadata(bag_dir)
    if old and isinstance(old.get("relative_file_paths"), list) and len(old["relative_file_paths"]) == 1:
        named = bag_dir / Path(str(old["relative_file_paths"][0])).name
        if named.is_file():
            return named
    found = sorted(p for p in bag_dir.iterdir() if p.suffix == ".mcap" and p.is_file())
    if not found:
        present = ", ".join(sorted(p.name for p in bag_dir.iterdir())[:10]) or "nothing"
        raise NoMcapFileError(bag_dir, f"it holds no .mcap file (it holds {present})")
    if len(found) > 1:
        raise NoMcapFileError(
            bag_dir, f"it holds several .mcap files ({', '.join(p.name for p in found)}); recover handles one"
        )
    return found[0]


def _complete_summary(path: Path) -> Any | None:
    """The MCAP summary if ``path`` is a finalised MCAP file (footer, summary and its CRC intact), else None."""
    try:
        with path.open("rb") as f:
            f.seek(-len(_MAGIC), os.SEEK_END)
            if f.read() != _MAGIC:
                return None
            f.seek(0)
            return make_reader(f, validate_crcs=True).get_summary()
    except (McapError, OSError, ValueError, struct.error, EOFError):
        return None


# -- the public function ---------------------------------------------------------------------


def recover(bag_dir: Path) -> RecoverReport:
    """Make the bag in ``bag_dir`` complete and readable from what is on disk; see the module docstring.

    Parameters
    ----------
    bag_dir
        The rosbag2 bag directory holding one MCAP file (``<name>_0.mcap`` or ``<name>.mcap``).

    Returns
    -------
    What was recovered: per-topic counts, time range [ns], bytes dropped and why, the originals kept.

    Raises
    ------
    NoMcapFileError
        ``bag_dir`` is not a directory, or holds no MCAP file, or several.
    NotMcapError
        The file does not start as an MCAP file of profile ros2.
    UnrecoverableError
        The file holds not even an intact MCAP header (nothing was flushed), or no intact record after it
        although bytes follow (damaged). A file of the header alone gives an empty bag.
    RecoverError
        A running recorder still writes the file (it holds the file's lock), an original would be
        overwritten (``.orig`` exists), or reading or writing failed (``__cause__``).
    """
    bag_dir = Path(bag_dir)
    mcap_path = find_mcap(bag_dir)
    meta_path = bag_dir / "metadata.yaml"
    try:
        return _recover(bag_dir, mcap_path, meta_path)
    except OSError as exc:
        raise RecoverError(f"recovering '{bag_dir}' failed: {exc}") from exc


def _refuse_if_recording(mcap_path: Path) -> None:
    """Raise RecoverError if a live recorder holds the file's lock (the bag_recorder node takes one while writing)."""
    with mcap_path.open("rb") as f:
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RecoverError(
                f"'{mcap_path}' is being recorded (a running recorder holds its lock); stop the recorder first"
            ) from None
        fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def _recover(bag_dir: Path, mcap_path: Path, meta_path: Path) -> RecoverReport:
    _refuse_if_recording(mcap_path)
    old = _old_metadata(bag_dir)
    file_bytes = mcap_path.stat().st_size
    summary = _complete_summary(mcap_path)
    if summary is not None:
        return _complete(bag_dir, mcap_path, meta_path, summary, old, file_bytes)

    kept_mcap = mcap_path.with_name(mcap_path.name + ORIG_SUFFIX)
    kept_meta = meta_path.with_name(meta_path.name + ORIG_SUFFIX)
    for kept in (kept_mcap, kept_meta) if meta_path.exists() else (kept_mcap,):
        if os.path.lexists(kept):
            raise RecoverError(
                f"'{kept}' exists already (the original of an earlier recovery?); move it away to recover again"
            )
    tmp = mcap_path.with_name(mcap_path.name + ".recovering")
    scan = _Scan()
    try:
        with tmp.open("wb") as stream:
            out = _Output(stream, "hydraulic_ftc recover")
            size, dropped_at, reason = _scan_and_write(mcap_path, out, scan)
            if dropped_at is not None and not scan.records:
                # Not one intact record: an empty "recovered" bag would only hide that the file is damaged.
                raise UnrecoverableError(f"'{mcap_path}': no record after its header is intact: {reason}")
            info, topics = _metadata(
                mcap_path.name,
                scan,
                old,
                {
                    "hydraulic_ftc.recovered": f"{scan.chunks} intact chunk(s), {size - (dropped_at or size)} bytes "
                    f"dropped of {size}, original kept as {kept_mcap.name}"
                },
            )
            writer = out.open(scan.compression)
            writer.add_metadata("rosbag2", {"serialized_metadata": yaml.safe_dump(info, sort_keys=False)})
            writer.finish()
            stream.flush()
            os.fsync(stream.fileno())
        kept = [kept_mcap]
        try:
            os.link(mcap_path, kept_mcap)  # the original under its new name, no copy; atomic replace below
        except OSError:
            shutil.copy2(mcap_path, kept_mcap)  # a file system without hard links
        tmp.replace(mcap_path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    if meta_path.exists():
        os.replace(meta_path, kept_meta)
        kept.append(kept_meta)
    _write_atomically(meta_path, _dump_metadata(info))
    _fsync_dir(bag_dir)
    return RecoverReport(
        bag_dir=bag_dir,
        mcap_path=mcap_path,
        complete=False,
        metadata_written=True,
        kept=tuple(kept),
        topics=tuple(topics),
        start_ns=scan.start_ns,
        end_ns=scan.end_ns,
        chunks=scan.chunks,
        file_bytes=size,
        bytes_dropped=0 if dropped_at is None else size - dropped_at,
        dropped_at=dropped_at,
        dropped_reason=reason,
        notes=tuple(scan.notes),
    )


def _complete(
    bag_dir: Path, mcap_path: Path, meta_path: Path, summary: Any, old: dict[str, Any] | None, file_bytes: int
) -> RecoverReport:
    """A finalised MCAP: leave it; write metadata.yaml from its summary if there is none."""
    scan = _Scan()
    for sid, s in summary.schemas.items():
        scan.schemas[sid] = _Schema(s.name, s.encoding, bytes(s.data))
    for cid, c in summary.channels.items():
        scan.channels[cid] = _Channel(c.schema_id, c.topic, c.message_encoding, dict(c.metadata))
    stats = summary.statistics
    if stats is not None:
        scan.counts = {cid: int(stats.channel_message_counts.get(cid, 0)) for cid in scan.channels}
        scan.start_ns, scan.end_ns = int(stats.message_start_time), int(stats.message_end_time)
    scan.chunks = len(summary.chunk_indexes)
    with mcap_path.open("rb") as f:
        for record in make_reader(f).iter_metadata():
            if record.name == "rosbag2":
                try:
                    scan.rosbag2_metadata = yaml.safe_load(record.metadata.get("serialized_metadata", "")) or {}
                except yaml.YAMLError:
                    pass
    info, topics = _metadata(mcap_path.name, scan, old, {})
    written = False
    if not meta_path.exists():
        if stats is None:
            raise RecoverError(f"'{mcap_path}' is complete but has no statistics to write metadata.yaml from")
        _write_atomically(meta_path, _dump_metadata(info))
        _fsync_dir(bag_dir)
        written = True
    return RecoverReport(
        bag_dir=bag_dir,
        mcap_path=mcap_path,
        complete=True,
        metadata_written=written,
        kept=(),
        topics=tuple(topics),
        start_ns=scan.start_ns,
        end_ns=scan.end_ns,
        chunks=scan.chunks,
        file_bytes=file_bytes,
        bytes_dropped=0,
        dropped_at=None,
        dropped_reason=None,
        notes=tuple(scan.notes),
    )
