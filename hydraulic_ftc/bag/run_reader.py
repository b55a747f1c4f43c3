"""Reading a run bag back into a :class:`~hydraulic_ftc.simulation.Trace`, so figures and summary come from any bag.

Bags come from two sources: the offline simulator (:func:`hydraulic_ftc.bag.run_bag.write_run_bag`,
every topic stamped ``k * period_ns``, one message per sample) and the live node
graph. In lockstep the graph stamps like the simulator; in realtime each node
stamps with its own clock: the plant's ``/joint_states``, ``/chamber_pressures``,
``/plant/ground_truth`` and ``/plant/spool_position`` share one stamp per sample,
``/observer/joint_states``, ``/valve_command`` and ``/ftc_controller/state`` carry
the stamp of the sensor sample they answer, and ``/reference`` is stamped by the
trajectory node's clock.

So the trace is built on the timeline of the ``/joint_states`` header stamps
(``stamps_ns`` relative to the first of them, ``t = stamps_ns / 1e9``). Topics
stamped with the sample stamp are matched to it exactly; a sample without a
message gets a NaN row. ``/reference`` is joined as of the sample time: the
latest reference stamped at or before it (NaN before the first reference). When
a topic holds several messages with one stamp (a lockstep plant that holds a
faulted state republishes its sample), the last one logged is used.

Values are found by their labels in ``name`` (``topics.py``: joint names, or
``<joint>/<quantity>`` channels), never by position, so a bag whose channels are
listed in another order reads the same.

Speed. A 20 s, 1 kHz run bag (160 000 messages, 29 MB) reads in about 0.11 s.
rosbags' generic way takes 2.6 s: ``deserialize_cdr`` costs about 11 us per
JointState and its message iterator about 2.4 us more. Two faster paths, each
falling back to the generic one:

- MCAP storage with chunk and message indexes (what rosbags and rosbag2 write):
  the message index gives each message's offset in its chunk, and numpy gathers
  the records of a topic at once. The message count per channel must equal the
  file's statistics, or the bag is read with rosbags' iterator.
- Decoding: the messages of a topic share one byte layout when their names and
  array lengths are the same. The first message is deserialized by rosbags, the
  layout of such messages is located by :class:`~hydraulic_ftc.bag.cdr.JointStateLayout`
  (again by rosbags' serializer), and stamps and values are read in place. The
  values are then serialized back with that layout and compared with the bag's
  bytes: only when every byte of every message is reproduced is the fast result
  used, else each message is deserialized by rosbags.

Status codes: ``ctrl_status`` is the law's status from ``/ftc_controller/state``
for a sample with a valve command (0 in a bag recorded before the state carried
it) and :data:`NO_COMMAND` for one without. The bag holds no plant status:
``plant_status`` is 0. ``n_ok`` is the number of samples before the
first one whose ground truth (angles, velocities, torques) is missing or not finite.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path, PurePath
from typing import BinaryIO

import numpy as np
import yaml
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import ChunkIndex
from numpy.typing import NDArray
from rosbags.rosbag2 import Reader, ReaderError

from hydraulic_ftc import topics
from hydraulic_ftc.arm import Array
from hydraulic_ftc.bag.cdr import ARRAYS, JointStateLayout
from hydraulic_ftc.bag.errors import ChannelError, MissingTopicError, NotABagError, RunBagError
from hydraulic_ftc.bag.mcap_chunks import IndexedChunk, message_heads, read_indexed_chunk
from hydraulic_ftc.bag.run_bag import typestore
from hydraulic_ftc.config import Config, load_config
from hydraulic_ftc.simulation import Trace

NO_COMMAND = -1
"""``ctrl_status`` of a sample for which the bag holds no ``/valve_command``."""

_NS_PER_S = 1_000_000_000


@dataclass
class JointStates:
    """The messages of one JointState topic, decoded, in the order they were read.

    ``stamps_ns`` are the header stamps, ``log_ns`` the bag's log times; the
    arrays have one row per message and one column per entry of ``names``
    (``velocity`` and ``effort`` may have none).
    """

    stamps_ns: NDArray[np.int64]
    log_ns: NDArray[np.int64]
    names: list[str]
    position: Array
    velocity: Array
    effort: Array

    def __len__(self) -> int:
        return self.stamps_ns.shape[0]

    def columns(self, topic: str, fieldname: str, labels: Sequence[str]) -> Array:
        """(m, len(labels)) values of ``fieldname`` for ``labels``, found by name.

        Raises ChannelError when a label is not in ``names`` (or is there twice),
        RunBagError when the field is shorter than ``names``.
        """
        values = getattr(self, fieldname)
        if not len(self):
            return np.empty((0, len(labels)))
        index = {}
        for i, name in enumerate(self.names):
            index.setdefault(name, []).append(i)
        missing = [label for label in labels if label not in index]
        repeated = [label for label in labels if len(index.get(label, ())) > 1]
        if missing or repeated:
            raise ChannelError(topic, missing, self.names, repeated)
        cols = [index[label][0] for label in labels]
        if values.shape[1] != len(self.names):
            raise RunBagError(
                f"{topic}: {fieldname} has {values.shape[1]} values for {len(self.names)} names {self.names}"
            )
        return values[:, cols]


# -- decoding -----------------------------------------------------------------


@lru_cache(maxsize=64)
def _layout(names: tuple[str, ...], lengths: tuple[int, int, int]) -> JointStateLayout:
    return JointStateLayout(typestore(), names, lengths)


def _read_in_place(rows: NDArray[np.uint8], offset: int, dtype: str, count: int) -> NDArray:
    itemsize = np.dtype(dtype).itemsize
    block = np.ascontiguousarray(rows[:, offset : offset + itemsize * count])
    return block.view(dtype).reshape(rows.shape[0], count)


def _decode_fast(rows: NDArray[np.uint8]) -> tuple | None:
    """Stamps, names and arrays of same-sized messages read in place, or None when they do not fit one layout."""
    ts = typestore()
    try:
        first = ts.deserialize_cdr(rows[0].tobytes(), topics.JOINT_STATE)
    except Exception:  # rosbags raises what its parser hits; _decode_each reports it
        return None
    if first.header.frame_id != "":
        return None  # JointStateLayout templates frame_id ""; leave such bags to rosbags
    names = tuple(first.name)
    lengths = tuple(len(getattr(first, f)) for f in ARRAYS)
    layout = _layout(names, lengths)
    if layout.size != rows.shape[1]:
        return None
    sec = _read_in_place(rows, layout.sec_offset, "<i4", 1)[:, 0].astype(np.int64)
    nanosec = _read_in_place(rows, layout.nanosec_offset, "<u4", 1)[:, 0].astype(np.int64)
    stamps = sec * _NS_PER_S + nanosec
    arrays = [
        _read_in_place(rows, layout.offsets[f], "<f8", m).astype(np.float64, copy=False)
        for f, m in zip(ARRAYS, lengths, strict=True)
    ]
    # The proof: every byte of every message is the serialization of what was read.
    again = layout.serialize(stamps, *(a if a.shape[1] else None for a in arrays))
    if not np.array_equal(again, rows):
        return None
    return stamps, list(names), *arrays


def _decode_each(topic: str, payloads: Sequence[bytes | NDArray[np.uint8]]) -> tuple:
    """The slow, authoritative way: rosbags deserializes every message."""
    ts = typestore()
    msgs = []
    for i, p in enumerate(payloads):
        try:
            msgs.append(ts.deserialize_cdr(bytes(p), topics.JOINT_STATE))
        except Exception as exc:  # rosbags raises what its parser hits (struct.error, IndexError, ...)
            raise RunBagError(f"{topic}: message {i} is not a {topics.JOINT_STATE} in CDR: {exc!r}") from exc
    names = list(msgs[0].name)
    lengths = [len(getattr(msgs[0], f)) for f in ARRAYS]
    for i, msg in enumerate(msgs):
        got = [len(getattr(msg, f)) for f in ARRAYS]
        if list(msg.name) != names or got != lengths:
            raise RunBagError(
                f"{topic}: message {i} has names {list(msg.name)} and (position, velocity, effort) lengths {got}, "
                f"message 0 {names} and {lengths}; a topic's channel layout must not change within a run"
            )
    stamps = np.array([m.header.stamp.sec * _NS_PER_S + m.header.stamp.nanosec for m in msgs], dtype=np.int64)
    arrays = [
        np.array([getattr(m, f) for m in msgs], dtype=np.float64).reshape(len(msgs), n)
        for f, n in zip(ARRAYS, lengths, strict=True)
    ]
    return stamps, names, *arrays


def decode_joint_states(
    topic: str, payloads: NDArray[np.uint8] | Sequence[bytes], log_ns: NDArray[np.int64] | None = None
) -> JointStates:
    """Decode serialized ``sensor_msgs/msg/JointState`` messages (CDR, with encapsulation header).

    Parameters
    ----------
    topic
        For error messages.
    payloads
        (m, size) uint8, one message per row, or a sequence of m messages.
    log_ns
        (m,) log times; zeros when None.

    Returns
    -------
    The same values rosbags' ``deserialize_cdr`` gives, as arrays; see the module docstring.

    Raises
    ------
    RunBagError
        The messages' names or array lengths differ from message to message.
    """
    m = len(payloads)
    log = np.zeros(m, np.int64) if log_ns is None else np.asarray(log_ns, dtype=np.int64)
    if m == 0:
        empty = np.empty((0, 0))
        return JointStates(np.empty(0, np.int64), log, [], empty, empty, empty)
    rows = payloads if isinstance(payloads, np.ndarray) else _stacked(payloads)
    decoded = None if rows is None else _decode_fast(rows)
    if decoded is None:
        decoded = _decode_each(topic, payloads if rows is None else list(rows))
    return JointStates(decoded[0], log, *decoded[1:])


def _stacked(payloads: Sequence[bytes]) -> NDArray[np.uint8] | None:
    """The messages as (m, size) rows when they are all ``size`` bytes long."""
    sizes = {len(p) for p in payloads}
    if len(sizes) != 1:
        return None
    return np.frombuffer(b"".join(payloads), np.uint8).reshape(len(payloads), sizes.pop())


# -- reading the messages -------------------------------------------------------


@dataclass
class _Raw:
    """One topic's serialized messages, in blocks as read."""

    log_ns: list[NDArray[np.int64]] = field(default_factory=list)
    blocks: list[NDArray[np.uint8] | list[bytes]] = field(default_factory=list)

    def decoded(self, topic: str) -> JointStates:
        log = np.concatenate(self.log_ns) if self.log_ns else np.empty(0, np.int64)
        arrays = [b for b in self.blocks if isinstance(b, np.ndarray)]
        if len(arrays) == len(self.blocks) and len({b.shape[1] for b in arrays}) <= 1:
            rows = np.concatenate(arrays) if arrays else np.empty((0, 0), np.uint8)
            return decode_joint_states(topic, rows, log)
        payloads: list[bytes] = []
        for b in self.blocks:
            payloads.extend([r.tobytes() for r in b] if isinstance(b, np.ndarray) else b)
        return decode_joint_states(topic, payloads, log)


def _check_topics(path: Path, reader: Reader) -> None:
    present = sorted({c.topic for c in reader.connections})
    for t in topics.RUN_TOPICS:
        types = {c.msgtype for c in reader.connections if c.topic == t.name}
        if not types:
            raise MissingTopicError(path, t.name, present)
        if types != {t.msgtype}:
            raise RunBagError(f"bag '{path}': topic {t.name} has type {sorted(types)}, expected {t.msgtype}")


def _mcap_files(path: Path, reader: Reader) -> list[Path] | None:
    """The bag's storage files when they are MCAP without bag-level compression, else None."""
    if reader.compression_mode:  # "file" or "message"; rosbags gives "" or None for none
        return None
    try:
        text = (path / "metadata.yaml").read_text()
        info = yaml.load(text, Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))["rosbag2_bagfile_information"]
        if info["storage_identifier"] != "mcap":
            return None
        return [path / PurePath(p).name for p in info["relative_file_paths"]]
    except (KeyError, TypeError, yaml.YAMLError):
        return None  # rosbags opened it, so let rosbags read it


def _gather(chunk: IndexedChunk, offsets: NDArray[np.int64], channel: int) -> NDArray[np.uint8] | list[bytes] | None:
    """The payloads of the message records at ``offsets`` (all of ``channel``), as rows when of one size.

    None if the index does not point at that channel's message records.
    """
    records = chunk.records
    heads = message_heads(records, offsets, channel)
    if heads is None:
        return None
    sizes = heads.size
    if sizes.size and np.all(sizes == sizes[0]):
        size = int(sizes[0])
        if size == 0:
            return np.empty((offsets.size, 0), np.uint8)
        return np.lib.stride_tricks.sliding_window_view(records, size)[heads.start].copy()
    return [records[o : o + s].tobytes() for o, s in zip(heads.start, sizes, strict=True)]


def read_mcap_indexed(files: list[Path], wanted: set[str]) -> dict[str, _Raw] | None:
    """The wanted topics' messages by the MCAP indexes, or None when a file cannot be read this way."""
    raw = {name: _Raw() for name in wanted}
    for file in files:
        with file.open("rb") as f:
            try:
                summary = make_reader(f).get_summary()
            except (McapError, struct.error, ValueError, EOFError):
                return None
            if summary is None or summary.statistics is None:
                return None
            schemas = {sid: s.name for sid, s in summary.schemas.items()}
            channels = {
                cid: c.topic
                for cid, c in summary.channels.items()
                if c.topic in wanted and c.message_encoding == "cdr" and schemas.get(c.schema_id) == topics.JOINT_STATE
            }
            if not channels:
                continue
            counts = dict.fromkeys(channels, 0)
            for ci in summary.chunk_indexes:
                if any(cid in channels for cid in ci.message_index_offsets) and not _read_chunk(
                    f, ci, channels, counts, raw
                ):
                    return None
            stats = summary.statistics.channel_message_counts
            if any(counts[cid] != stats.get(cid, 0) for cid in channels):
                return None  # messages outside chunks, or chunks without message indexes
    return raw


def _read_chunk(f: BinaryIO, ci: ChunkIndex, channels: dict[int, str], counts: dict[int, int], raw: dict) -> bool:
    """Gather the wanted channels' messages of one chunk by its message indexes; False when it does not parse."""
    chunk = read_indexed_chunk(f, ci, channels)
    if chunk is None:
        return False
    for cid, index in chunk.index.items():
        if not index.shape[0]:
            continue
        payloads = _gather(chunk, index[:, 1], cid)
        if payloads is None:
            return False
        raw[channels[cid]].log_ns.append(index[:, 0])
        raw[channels[cid]].blocks.append(payloads)
        counts[cid] += index.shape[0]
    return True


def read_generic(reader: Reader, wanted: set[str]) -> dict[str, _Raw]:
    """The wanted topics' messages through rosbags' iterator (any storage, any compression)."""
    logs: dict[str, list[int]] = {name: [] for name in wanted}
    payloads: dict[str, list[bytes]] = {name: [] for name in wanted}
    for conn, log_time, data in reader.messages(connections=[c for c in reader.connections if c.topic in wanted]):
        logs[conn.topic].append(log_time)
        payloads[conn.topic].append(data)
    raw = {}
    for name in wanted:
        rows = _stacked(payloads[name]) if payloads[name] else None
        raw[name] = _Raw([np.array(logs[name], dtype=np.int64)], [payloads[name] if rows is None else rows])
    return raw


def read_topics(path: Path) -> dict[str, JointStates]:
    """The decoded messages of the run topics (:data:`hydraulic_ftc.topics.RUN_TOPICS`) of the bag at ``path``.

    Raises
    ------
    NotABagError
        ``path`` is not a directory with a ``metadata.yaml``.
    MissingTopicError
        A run topic is not in the bag.
    RunBagError
        The bag cannot be read, or a topic has another type than in the topic table.
    """
    path = Path(path)
    if not path.is_dir():
        raise NotABagError(path, "it does not exist" if not path.exists() else "it is not a directory")
    if not (path / "metadata.yaml").is_file():
        raise NotABagError(path, "it has no metadata.yaml")
    wanted = {t.name for t in topics.RUN_TOPICS}
    try:
        with Reader(path) as reader:
            _check_topics(path, reader)
            files = _mcap_files(path, reader)
            raw = None if files is None else read_mcap_indexed(files, wanted)
            if raw is None:
                raw = read_generic(reader, wanted)
    except ReaderError as exc:
        raise RunBagError(f"cannot read bag '{path}': {exc}") from exc
    return {name: raw[name].decoded(name) for name in sorted(wanted)}


# -- the trace ------------------------------------------------------------------


def latest_per_stamp(js: JointStates) -> tuple[NDArray[np.int64], NDArray[np.intp]]:
    """Sorted unique stamps and, for each, the row of the last message logged with it."""
    order = np.lexsort((np.arange(len(js)), js.log_ns, js.stamps_ns))
    stamps = js.stamps_ns[order]
    last = np.ones(stamps.shape[0], bool)
    last[:-1] = stamps[1:] != stamps[:-1]
    return stamps[last], order[last]


def at_stamps(samples: NDArray[np.int64], js: JointStates, values: Array) -> Array:
    """Rows of ``values`` whose stamp equals each sample stamp; NaN where there is none."""
    out = np.full((samples.shape[0], values.shape[1]), np.nan)
    if not len(js):
        return out
    stamps, rows = latest_per_stamp(js)
    i = np.minimum(np.searchsorted(stamps, samples), stamps.shape[0] - 1)
    hit = stamps[i] == samples
    out[hit] = values[rows[i[hit]]]
    return out


def as_of(samples: NDArray[np.int64], js: JointStates, values: Array) -> Array:
    """For each sample stamp, the row of the latest message stamped at or before it; NaN before the first."""
    out = np.full((samples.shape[0], values.shape[1]), np.nan)
    if not len(js):
        return out
    stamps, rows = latest_per_stamp(js)
    i = np.searchsorted(stamps, samples, side="right") - 1
    ok = i >= 0
    out[ok] = values[rows[i[ok]]]
    return out


def _labels(topic: topics.Topic, joints: tuple[str, ...]) -> list[str]:
    return topic.channels(joints)


def trace_from_topics(decoded: dict[str, JointStates], cfg: Config) -> Trace:
    """Assemble the Trace from decoded run topics; see the module docstring for the alignment."""
    joints = tuple(cfg.model.arm.joint_names)
    n = len(joints)
    js = decoded[topics.JOINT_STATES.name]
    js.columns(topics.JOINT_STATES.name, "position", joints)  # the joint names must match
    samples, _ = latest_per_stamp(js)
    N = samples.shape[0]

    def exact(topic: topics.Topic, fieldname: str, labels: Sequence[str]) -> Array:
        d = decoded[topic.name]
        return at_stamps(samples, d, d.columns(topic.name, fieldname, labels))

    q = exact(topics.GROUND_TRUTH, "position", joints)
    qd = exact(topics.GROUND_TRUTH, "velocity", joints)
    tau = exact(topics.GROUND_TRUTH, "effort", joints)
    pressures = exact(topics.CHAMBER_PRESSURES, "position", _labels(topics.CHAMBER_PRESSURES, joints))
    xs = exact(topics.SPOOL_POSITION, "position", _labels(topics.SPOOL_POSITION, joints))
    state = np.hstack([q, qd, pressures, xs])
    xhat = np.hstack(
        [exact(topics.OBSERVER_STATES, "position", joints), exact(topics.OBSERVER_STATES, "velocity", joints)]
    )
    u = exact(topics.VALVE_COMMAND, "position", _labels(topics.VALVE_COMMAND, joints))
    state_labels = _labels(topics.CONTROLLER_STATE, joints)
    status_labels = state_labels[-n:] if n else []
    cs = decoded[topics.CONTROLLER_STATE.name]
    if len(cs) and not set(status_labels) <= set(cs.names):
        state_labels = state_labels[:-n]  # recorded before the state carried the law's status: counted as ok
    internals = exact(topics.CONTROLLER_STATE, "position", state_labels)
    e1, e2, xi, v, xs_req = (internals[:, i * n : (i + 1) * n] for i in range(5))
    law_status = internals[:, 5 * n : 6 * n] if internals.shape[1] == 6 * n else np.zeros((N, n))
    ctrl = np.stack([u, xs_req, e1, e2, xi, v], axis=1)
    ref = decoded[topics.REFERENCE.name]
    refs = as_of(
        samples, ref, ref.columns(topics.REFERENCE.name, "position", _labels(topics.REFERENCE, joints))
    ).reshape(N, len(topics.REFERENCE.quantities), n)

    # A command message is a command even if it holds NaN: look at the stamps, not at the values.
    commanded = np.isin(samples, decoded[topics.VALVE_COMMAND.name].stamps_ns)
    # The law's status is the same on every joint's channel; a sample without a controller state counts as ok.
    status = np.nan_to_num(law_status[:, 0], nan=0.0).astype(np.int64) if n else np.zeros(N, np.int64)
    ctrl_status = np.where(commanded, status, NO_COMMAND).astype(np.int64)
    truth_ok = np.all(np.isfinite(np.hstack([q, qd, tau])), axis=1)
    n_ok = int(np.argmin(truth_ok)) if not truth_ok.all() else N
    stamps_ns = samples - samples[0] if N else samples.copy()
    return Trace(
        t=stamps_ns / 1e9,
        stamps_ns=stamps_ns,
        state=state,
        xhat=xhat,
        ctrl=ctrl,
        refs=refs,
        ctrl_status=ctrl_status,
        plant_status=np.zeros(N, np.int64),
        tau=tau,
        n_ok=n_ok,
    )


def read_run_bag(path: Path, cfg: Config) -> Trace:
    """Read the run bag at ``path`` (offline or live) into a Trace on the ``/joint_states`` timeline.

    Parameters
    ----------
    path
        rosbag2 bag directory (any storage rosbags reads; MCAP is read fastest).
    cfg
        The run's configuration: joint names give the labels to look for.

    Raises
    ------
    NotABagError
        ``path`` is not a bag directory (no ``metadata.yaml``).
    MissingTopicError
        A topic of :data:`hydraulic_ftc.topics.RUN_TOPICS` is missing; ``.topic`` names it.
    ChannelError
        A topic lacks a joint name or channel label of the configuration.
    RunBagError
        Anything else that keeps the bag from reading as a run.
    """
    return trace_from_topics(read_topics(path), cfg)


def read_run_dir(run_dir: Path) -> tuple[Config, Trace]:
    """The configuration (``params.yaml``) and trace (``bag/``) of a run directory."""
    run_dir = Path(run_dir)
    cfg = load_config(run_dir / "params.yaml")
    return cfg, read_run_bag(run_dir / "bag", cfg)
