"""What the bag tools share: the BAG argument, its configuration, and reading a bag's messages.

BAG is a run directory (``params.yaml`` + ``bag/``, from ``simulate`` or
``launch``) or a bag directory (``metadata.yaml`` + storage files). A run
directory brings its own parameters; for a bag directory the tools that need
the model ask for ``--config FILE``.

Two ways to read messages:

- :func:`scan_bag`: every message's log time, MCAP sequence number and header
  stamp (read in place from the CDR bytes: every message type that starts with
  a ``std_msgs/Header`` has ``stamp.sec`` and ``stamp.nanosec`` at bytes 4-11),
  plus the whole payloads of a few topics asked for. This is what ``info`` and
  the timing plots need, for any topic of any type.
- :func:`read_joint_state_topics`: JointState topics decoded to arrays by the
  run reader's fast path (:mod:`hydraulic_ftc.bag.run_reader`), for ``export``
  and ``evaluate``.

Every error of a malformed bag surfaces as a :class:`~hydraulic_ftc.bag.errors.RunBagError`
subclass naming the bag, so the CLI prints ``ERROR: ...`` and no traceback.
"""

from __future__ import annotations

import argparse
import struct
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path, PurePath
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from hydraulic_ftc import topics
from hydraulic_ftc.bag.errors import CorruptBagError, MissingTopicError, NotABagError, RunBagError
from hydraulic_ftc.bag.mcap_chunks import message_heads, read_indexed_chunk
from hydraulic_ftc.bag.metadata import RECOVER_HINT, read_metadata
from hydraulic_ftc.config import Config, load_config
from hydraulic_ftc.errors import ConfigError, HydraulicFtcError

if TYPE_CHECKING:
    from hydraulic_ftc.bag.run_reader import JointStates

DIAGNOSTICS = "/diagnostics"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"
NS_PER_S = 1_000_000_000
WALL_CLOCK_NS = 10**17
"""Stamps above this (1973) are wall-clock times; below, simulation times from 0."""

class MissingConfigError(ConfigError):
    """A tool needs the model, and BAG is a bag directory given without ``--config``."""


class BagToolError(RunBagError):
    """A bag tool cannot do what was asked with this bag (wrong topic type, nothing to export, ...)."""


# -- the BAG argument ---------------------------------------------------------------


@dataclass(frozen=True)
class BagSource:
    """Where a BAG argument points: the bag directory, its run directory if any, and the parameters file."""

    arg: Path
    bag: Path
    run_dir: Path | None
    config_path: Path | None

    def config(self) -> Config:
        """The validated configuration (``--config``, else the run directory's ``params.yaml``).

        Raises
        ------
        MissingConfigError
            BAG is a bag directory and no ``--config`` was given.
        ParameterError, ConfigError
            The parameters file is bad.
        """
        if self.config_path is None:
            hint = ""
            if (self.bag.parent / "params.yaml").is_file():
                hint = f" (the run's parameters are probably {self.bag.parent / 'params.yaml'}, or give the run "
                hint += f"directory {self.bag.parent} as BAG)"
            raise MissingConfigError(
                f"'{self.arg}' is a bag directory, which does not hold the model: give the parameters file it was "
                f"recorded with, --config FILE{hint}"
            )
        return load_config(self.config_path)


def add_bag_arguments(parser: argparse.ArgumentParser, config_help: str) -> None:
    """The positional BAG and the optional ``--config FILE`` every bag tool takes."""
    parser.add_argument(
        "bag", type=Path, metavar="BAG", help="run directory (params.yaml + bag/) or rosbag2 bag directory"
    )
    parser.add_argument("--config", type=Path, default=None, metavar="FILE", help=config_help)


def resolve_bag(path: Path, config: Path | None = None) -> BagSource:
    """Find the bag directory of a BAG argument; ``config`` overrides a run directory's ``params.yaml``.

    Raises
    ------
    NotABagError
        ``path`` is neither a run directory with a bag nor a bag directory with ``metadata.yaml``.
    """
    path = Path(path)
    if not path.exists():
        raise NotABagError(path, "it does not exist")
    if path.is_file():
        if path.suffix == ".mcap":
            raise NotABagError(path, "it is an MCAP file; give the bag directory that holds it and metadata.yaml")
        raise NotABagError(path, "it is a file, not a run or bag directory")
    if (path / "metadata.yaml").is_file():
        return BagSource(path, path, None, config)
    inner = path / "bag"
    if inner.is_dir():
        if not (inner / "metadata.yaml").is_file():
            raise NotABagError(inner, f"it has no metadata.yaml ({RECOVER_HINT})")
        params = path / "params.yaml"
        return BagSource(path, inner, path, config if config is not None else params if params.is_file() else None)
    if any(path.glob("*.mcap")) or any(path.glob("*.db3")):
        raise NotABagError(path, f"it has storage files but no metadata.yaml ({RECOVER_HINT})")
    raise NotABagError(path, "it has no metadata.yaml and no bag/ directory")


# -- errors while reading -----------------------------------------------------------


@contextmanager
def reading(bag: Path) -> Iterator[None]:
    """Turn whatever a parser raises on a malformed bag into CorruptBagError naming ``bag``.

    rosbags and mcap raise what their parsers hit (ReaderError, McapError,
    struct.error, EOFError, KeyError, ...), so every exception but our own is
    taken as a malformed bag: a user error, reported without a traceback.
    """
    try:
        yield
    except HydraulicFtcError:
        raise
    except (MemoryError, KeyboardInterrupt):
        raise
    except Exception as exc:
        raise CorruptBagError(
            f"cannot read bag '{bag}': it is truncated or corrupt ({type(exc).__name__}: {exc}); {RECOVER_HINT}"
        ) from exc


# -- scanning every message ---------------------------------------------------------


@dataclass
class TopicScan:
    """Per message of one topic, in the order read: times [ns], MCAP sequence and header stamp."""

    name: str
    msgtype: str
    log_ns: NDArray[np.int64]
    sequence: NDArray[np.int64] | None  # None: the storage has none (not MCAP), 0s: the writer set none
    stamps_ns: NDArray[np.int64] | None  # None: the type has no leading Header
    payloads: list[bytes] | None = None  # only for the topics asked for

    @property
    def count(self) -> int:
        return int(self.log_ns.shape[0])


@dataclass
class BagScan:
    """A bag's metadata and the per-message times of every topic (:func:`scan_bag`)."""

    path: Path
    storage: str
    compression: str
    files: list[Path]
    size_bytes: int
    start_ns: int
    duration_ns: int
    message_count: int
    custom_data: dict[str, str]
    topics: dict[str, TopicScan] = field(default_factory=dict)


def _header_types(msgtypes: set[str]) -> set[str]:
    """The message types whose first field is a ``std_msgs/msg/Header``."""
    from hydraulic_ftc.bag.run_bag import typestore

    ts = typestore()
    out = set()
    for t in msgtypes:
        try:
            _, fields = ts.fielddefs[t]
            first = fields[0][1]
            if first[0] == 2 and first[1] == "std_msgs/msg/Header":  # Nodetype.NAME with the type's name
                out.add(t)
        except (KeyError, IndexError, TypeError):
            pass  # a type this typestore does not know: treat as unstamped
    return out


def _stamp(payload: bytes | memoryview) -> int:
    """The header stamp [ns] of a CDR message whose type starts with ``std_msgs/Header``."""
    if len(payload) < 12:
        raise CorruptBagError(f"a message of {len(payload)} bytes is too short for its header")
    # Encapsulation byte 1: 0x01 little-endian CDR, 0x00 big-endian.
    sec, nsec = struct.unpack_from("<iI" if payload[1] else ">iI", payload, 4)
    return sec * NS_PER_S + nsec


def _stamps_in_place(records: NDArray[np.uint8], starts: NDArray[np.int64], sizes: NDArray[np.int64]) -> list[int]:
    """Header stamps [ns] of the messages at ``starts`` in ``records``, read with numpy where little-endian."""
    if np.any(sizes < 12):
        raise CorruptBagError("a message is too short for its header")
    h = np.lib.stride_tricks.sliding_window_view(records, 12)[starts]
    sec = np.ascontiguousarray(h[:, 4:8]).view("<i4")[:, 0].astype(np.int64)
    nsec = np.ascontiguousarray(h[:, 8:12]).view("<u4")[:, 0].astype(np.int64)
    stamps = sec * NS_PER_S + nsec
    for i in np.flatnonzero(h[:, 1] == 0):  # big-endian CDR, rare
        stamps[i] = _stamp(h[i].tobytes())
    return stamps.tolist()


def scan_bag(
    bag: Path, payload_topics: set[str] | frozenset[str] = frozenset(), only: set[str] | frozenset[str] | None = None
) -> BagScan:
    """Read every message's log time, MCAP sequence and header stamp; whole payloads of ``payload_topics``.

    Parameters
    ----------
    bag
        rosbag2 bag directory.
    payload_topics
        Topics whose serialized messages are kept (e.g. ``/diagnostics``).
    only
        Scan these topics only (those in the bag); None: every topic.

    Raises
    ------
    NotABagError, CorruptBagError
        Not a bag, or a bag that cannot be parsed (truncated, corrupt).
    """
    info = read_metadata(bag)
    with reading(bag):
        from rosbags.rosbag2 import Reader

        with Reader(bag) as reader:
            storage = str(info.get("storage_identifier", ""))
            files = [bag / PurePath(p).name for p in info.get("relative_file_paths", [])]
            custom = {str(k): str(v) for k, v in (info.get("custom_data") or {}).items()}
            conns = list(reader.connections)
            stamped = _header_types({c.msgtype for c in conns})
            scan = BagScan(
                path=bag,
                storage=storage,
                compression=str(reader.compression_mode or "none"),
                files=files,
                size_bytes=sum(f.stat().st_size for f in files if f.is_file()),
                start_ns=int(reader.start_time) if reader.message_count else 0,
                duration_ns=int(reader.duration) if reader.message_count else 0,
                message_count=int(reader.message_count),
                custom_data=custom,
            )
            by_topic: dict[str, list] = {}
            for c in conns:
                if only is None or c.topic in only:
                    by_topic.setdefault(c.topic, [c.msgtype, [], [], [], []])
            if not by_topic:
                has_sequence = storage == "mcap"
            elif storage == "mcap" and not reader.compression_mode:
                _scan_mcap(files, by_topic, payload_topics, stamped, only is not None)
                has_sequence = True
            else:
                for conn, log_time, data in reader.messages([c for c in conns if c.topic in by_topic]):
                    entry = by_topic[conn.topic]
                    entry[1].append(log_time)
                    if conn.msgtype in stamped:
                        entry[3].append(_stamp(data))
                    if conn.topic in payload_topics:
                        entry[4].append(bytes(data))
                has_sequence = False
            for name, (msgtype, logs, seqs, stamps, payloads) in sorted(by_topic.items()):
                scan.topics[name] = TopicScan(
                    name=name,
                    msgtype=msgtype,
                    log_ns=np.array(logs, dtype=np.int64),
                    sequence=np.array(seqs, dtype=np.int64) if has_sequence else None,
                    stamps_ns=np.array(stamps, dtype=np.int64) if msgtype in stamped else None,
                    payloads=payloads if name in payload_topics else None,
                )
    return scan


def _scan_mcap(
    files: list[Path],
    by_topic: dict[str, list],
    payload_topics: set[str] | frozenset[str],
    stamped: set[str],
    filtered: bool,
) -> None:
    """Fill ``by_topic[topic] = [type, logs, sequences, stamps, payloads]`` from MCAP files, in file order.

    Each file is read by its chunk and message indexes with numpy (:func:`_scan_indexed`, about
    0.1 s for 160 000 messages); a file without them, or whose indexes do not account for every
    message of its statistics, by the ``mcap`` library's record iterator (about 6 us a message).
    """
    from mcap.reader import make_reader

    for file in files:
        with file.open("rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is None:
                raise CorruptBagError(f"MCAP file '{file}' has no summary section: it was not closed ({RECOVER_HINT})")
            channels = {cid: c.topic for cid, c in summary.channels.items()}
            for topic in channels.values():
                if topic not in by_topic and not filtered:
                    raise CorruptBagError(f"MCAP file '{file}' has topic {topic}, which metadata.yaml lacks")
            wanted = {cid: t for cid, t in channels.items() if t in by_topic}
            if not wanted:
                continue
            types = {cid: by_topic[t][0] for cid, t in wanted.items()}
            indexed = _scan_indexed(f, summary, wanted, {c for c, t in types.items() if t in stamped}, payload_topics)
            if indexed is not None:
                for topic, (logs, seqs, stamps, payloads) in indexed.items():
                    entry = by_topic[topic]
                    entry[1].extend(logs)
                    entry[2].extend(seqs)
                    entry[3].extend(stamps)
                    entry[4].extend(payloads)
                continue
            for _, channel, message in reader.iter_messages(topics=sorted(set(wanted.values())), log_time_order=False):
                entry = by_topic[channel.topic]
                entry[1].append(message.log_time)
                entry[2].append(message.sequence)
                if entry[0] in stamped:
                    entry[3].append(_stamp(message.data))
                if channel.topic in payload_topics:
                    entry[4].append(message.data)


def _scan_indexed(
    f: Any, summary: Any, wanted: dict[int, str], stamped: set[int], payload_topics: set[str] | frozenset[str]
) -> dict[str, tuple] | None:
    """Per wanted channel's topic: log times, sequences, header stamps (``stamped`` channels) and payloads.

    None when the file cannot be read this way (then the caller iterates its records).
    """
    if summary.statistics is None:
        return None
    out: dict[str, tuple[list, list, list, list]] = {t: ([], [], [], []) for t in wanted.values()}
    counts = dict.fromkeys(wanted, 0)
    for ci in summary.chunk_indexes:
        if not any(cid in wanted for cid in ci.message_index_offsets):
            continue
        chunk = read_indexed_chunk(f, ci, wanted)
        if chunk is None:
            return None
        records = chunk.records
        for cid, index in chunk.index.items():
            if not index.shape[0]:
                continue
            heads = message_heads(records, index[:, 1], cid)
            if heads is None:
                return None
            logs, seqs, stamps, payloads = out[wanted[cid]]
            logs.extend(heads.log_ns.tolist())
            seqs.extend(heads.sequence.tolist())
            if cid in stamped:
                stamps.extend(_stamps_in_place(records, heads.start, heads.size))
            if wanted[cid] in payload_topics:
                raw = chunk.data if isinstance(chunk.data, bytes) else bytes(chunk.data)
                payloads.extend(raw[s : s + z] for s, z in zip(heads.start.tolist(), heads.size.tolist(), strict=True))
            counts[cid] += index.shape[0]
    stats = summary.statistics.channel_message_counts
    if any(counts[cid] != stats.get(cid, 0) for cid in wanted):
        return None  # messages outside chunks, or chunks without message indexes
    return out


def diagnostics_loops(scan: TopicScan | None) -> dict[str, dict[str, str]]:
    """Per node, the key/values of its last ``<node>: loop`` status on ``/diagnostics`` (empty without any)."""
    if scan is None or not scan.payloads:
        return {}
    from hydraulic_ftc.bag.run_bag import typestore

    ts = typestore()
    last: dict[str, dict[str, str]] = {}
    for payload in scan.payloads:
        try:
            msg = ts.deserialize_cdr(payload, DIAGNOSTIC_ARRAY)
        except Exception:  # a malformed diagnostics message does not stop the tool; the loops come from the rest
            continue
        for status in msg.status:
            if status.name.endswith(": loop"):
                last[status.name.removesuffix(": loop")] = {kv.key: kv.value for kv in status.values}
    return last


# -- decoded JointState topics ------------------------------------------------------


def check_opens(bag: Path) -> None:
    """Open the bag with rosbags and close it: a truncated or corrupt bag is reported as such, naming it."""
    read_metadata(bag)
    with reading(bag):
        from rosbags.rosbag2 import Reader

        with Reader(bag):
            pass


def bag_topics(bag: Path) -> dict[str, set[str]]:
    """Topic -> message types of the bag, from its ``metadata.yaml`` (read with libyaml, without rosbags).

    rosbags parses ``metadata.yaml`` with ruamel, which costs about 0.1 s for a
    bag with QoS profiles; the export of a 20 s bag has a budget of about 1 s.
    """
    info = read_metadata(bag)
    types: dict[str, set[str]] = {}
    try:
        for entry in info.get("topics_with_message_count") or []:
            meta = entry["topic_metadata"]
            types.setdefault(str(meta["name"]), set()).add(str(meta["type"]))
    except (KeyError, TypeError) as exc:
        raise CorruptBagError(f"bag '{bag}': metadata.yaml lists a topic without name or type ({exc})") from exc
    return types


def read_joint_state_topics(bag: Path, wanted: list[str]) -> dict[str, JointStates]:
    """The decoded messages of the JointState topics ``wanted``, by the run reader's fast path.

    Uncompressed MCAP with indexes is read straight from the files; anything
    else (or an MCAP file that does not read that way) through rosbags' Reader.

    Raises
    ------
    MissingTopicError
        A wanted topic is not in the bag.
    BagToolError
        A wanted topic is not a ``sensor_msgs/msg/JointState``.
    CorruptBagError
        The bag cannot be parsed.
    """
    from hydraulic_ftc.bag import run_reader as rr

    info = read_metadata(bag)
    types = bag_topics(bag)
    for name in wanted:
        if name not in types:
            raise MissingTopicError(bag, name, sorted(types))
        if types[name] != {topics.JOINT_STATE}:
            raise BagToolError(f"bag '{bag}': topic {name} is {sorted(types[name])}, not {topics.JOINT_STATE}")
    raw = None
    with reading(bag):
        compressed = str(info.get("compression_mode") or "").lower() not in ("", "none")
        if info.get("storage_identifier") == "mcap" and not compressed:
            files = [bag / PurePath(p).name for p in info.get("relative_file_paths", [])]
            if files and all(f.is_file() for f in files):
                raw = rr.read_mcap_indexed(files, set(wanted))
        if raw is None:
            from rosbags.rosbag2 import Reader

            with Reader(bag) as reader:
                raw = rr.read_generic(reader, set(wanted))
        return {name: raw[name].decoded(name) for name in wanted}


def fmt(value: object, spec: str = ".4g") -> str:
    """A table cell: ``-`` for None or NaN."""
    if value is None:
        return "-"
    if isinstance(value, float | np.floating):
        return "-" if not np.isfinite(value) else format(float(value), spec)
    return str(value)
