"""The run bag: rosbag2 v9 + MCAP, read back with rosbags and with the independent mcap reader."""

from __future__ import annotations

import dataclasses
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
import yaml
from cdr_cases import EDGE_STAMPS, EDGE_VALUES, LAYOUTS
from mcap.reader import make_reader
from mcap.records import Chunk, MessageIndex
from mcap.stream_reader import StreamReader
from mcap_ros2.decoder import DecoderFactory
from numpy.testing import assert_array_equal
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer, WriterError

from hydraulic_ftc import topics
from hydraulic_ftc.bag.cdr import JointStateLayout
from hydraulic_ftc.bag.errors import BagError, BagExistsError
from hydraulic_ftc.bag.mcap_bulk import BulkWriter
from hydraulic_ftc.bag.run_bag import typestore, write_run_bag
from hydraulic_ftc.config import Config, load_config
from hydraulic_ftc.errors import HydraulicFtcError
from hydraulic_ftc.simulation import Trace, simulate

JS = "sensor_msgs/msg/JointState"
Fields = tuple[list[str], np.ndarray, np.ndarray, np.ndarray]  # name, position, velocity, effort (rows per sample)


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Trace, Config, Path, dict[str, int]]:
    params = tmp_path_factory.mktemp("cfg") / "params.yaml"
    params.write_text("/**:\n  ros__parameters:\n    rate_hz: 1000.0\n")
    cfg = load_config(params)
    trace = simulate(cfg, 1.0)
    assert trace.n_ok == 1000  # the default run has no fault; the truncation test makes one
    bag = tmp_path_factory.mktemp("bags") / "run"
    return trace, cfg, bag, write_run_bag(trace, cfg, bag)


def expected(trace: Trace, joints: tuple[str, ...]) -> dict[str, Fields]:
    """The topic contract of topics.py, spelled out per field from the trace's row layouts."""
    k, n = trace.n_ok, len(joints)
    x = trace.state[:k]
    q, qd, P1, P2, xs = (x[:, i * n : (i + 1) * n] for i in range(5))
    u, xs_req, e1, e2, xi, v = (trace.ctrl[:k, i] for i in range(6))
    r = trace.refs[:k]
    none = np.empty((k, 0))

    def labels(*quantities: str) -> list[str]:
        return [f"{j}/{qty}" for qty in quantities for j in joints]

    return {
        "/joint_states": (list(joints), q, none, none),
        "/chamber_pressures": (labels("P1", "P2"), np.hstack([P1, P2]), none, none),
        "/plant/ground_truth": (list(joints), q, qd, trace.tau[:k]),
        "/plant/spool_position": (labels("xs"), xs, none, none),
        "/reference": (labels("q", "dq", "ddq", "dddq"), np.hstack([r[:, 0], r[:, 1], r[:, 2], r[:, 3]]), none, none),
        "/observer/joint_states": (list(joints), trace.xhat[:k, :n], trace.xhat[:k, n:], none),
        "/valve_command": (labels("u"), u, none, none),
        "/ftc_controller/state": (
            labels("e1", "e2", "xi", "v", "xs", "status"),
            np.hstack([e1, e2, xi, v, xs_req, np.repeat(trace.ctrl_status[:k, None].astype(float), n, axis=1)]),
            none,
            none,
        ),
    }


def assert_topic(
    topic: str, want: Fields, names: list, stamps: list[int], logs: list[int], fields: list, period_ns: int
) -> None:
    k = want[1].shape[0]
    assert len(stamps) == k, topic
    assert_array_equal(stamps, np.arange(k, dtype=np.int64) * period_ns, err_msg=topic)
    assert logs == stamps, topic
    assert all(list(nm) == want[0] for nm in names), topic
    for i, field in enumerate(("position", "velocity", "effort")):
        got = np.array([f[i] for f in fields], dtype=np.float64).reshape(k, -1)
        assert_array_equal(got, want[i + 1], err_msg=f"{topic}.{field}")


def test_counts_and_metadata(run: tuple) -> None:
    trace, _, bag, counts = run
    assert counts == {t.name: trace.n_ok for t in topics.RUN_TOPICS}
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["version"] == 9
    assert info["storage_identifier"] == "mcap"
    assert info["message_count"] == 8 * trace.n_ok
    assert info["starting_time"]["nanoseconds_since_epoch"] == 0
    assert info["duration"]["nanoseconds"] == int(trace.stamps_ns[trace.n_ok - 1])
    by_topic = {t["topic_metadata"]["name"]: t for t in info["topics_with_message_count"]}
    assert list(by_topic) == [t.name for t in topics.RUN_TOPICS]
    for t in topics.RUN_TOPICS:
        meta = by_topic[t.name]
        assert meta["message_count"] == trace.n_ok
        assert meta["topic_metadata"]["type"] == t.msgtype
        assert meta["topic_metadata"]["serialization_format"] == "cdr"
        assert meta["topic_metadata"]["type_description_hash"].startswith("RIHS01_")
        (qos,) = meta["topic_metadata"]["offered_qos_profiles"]
        assert (qos["reliability"], qos["history"], qos["depth"]) == ("reliable", "keep_last", 10)


def test_anyreader_round_trip(run: tuple) -> None:
    trace, cfg, bag, _ = run
    got: dict[str, tuple[list, list, list, list]] = {t.name: ([], [], [], []) for t in topics.RUN_TOPICS}
    with AnyReader([bag], default_typestore=typestore()) as reader:
        assert {c.topic: c.msgtype for c in reader.connections} == {t.name: t.msgtype for t in topics.RUN_TOPICS}
        for conn, log_time, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            names, stamps, logs, fields = got[conn.topic]
            assert msg.header.frame_id == ""
            names.append(msg.name)
            stamps.append(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)
            logs.append(log_time)
            fields.append((msg.position, msg.velocity, msg.effort))
    for topic, want in expected(trace, cfg.model.arm.joint_names).items():
        assert_topic(topic, want, *got[topic], cfg.model.period_ns)


def test_mcap_reader_round_trip(run: tuple) -> None:
    trace, cfg, bag, _ = run
    got: dict[str, tuple[list, list, list, list]] = {t.name: ([], [], [], []) for t in topics.RUN_TOPICS}
    with (bag / "run_0.mcap").open("rb") as f:
        reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        assert {c.topic: summary.statistics.channel_message_counts[c.id] for c in summary.channels.values()} == {
            t.name: trace.n_ok for t in topics.RUN_TOPICS
        }
        assert {s.name for s in summary.schemas.values()} == {JS}
        assert all(s.encoding == "ros2msg" for s in summary.schemas.values())
        assert all(c.message_encoding == "cdr" for c in summary.channels.values())
        assert all("reliable" in c.metadata["offered_qos_profiles"] for c in summary.channels.values())
        for _, channel, message, msg in reader.iter_decoded_messages(log_time_order=False):
            names, stamps, logs, fields = got[channel.topic]
            assert message.publish_time == message.log_time
            assert msg.header.frame_id == ""
            names.append(msg.name)
            stamps.append(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)
            logs.append(message.log_time)
            fields.append((msg.position, msg.velocity, msg.effort))
    for topic, want in expected(trace, cfg.model.arm.joint_names).items():
        assert_topic(topic, want, *got[topic], cfg.model.period_ns)


def chunks_and_indexes(mcap_file: Path) -> list[tuple[Chunk, list[MessageIndex]]]:
    out: list[tuple[Chunk, list[MessageIndex]]] = []
    with mcap_file.open("rb") as f:
        for record in StreamReader(f, emit_chunks=True, validate_crcs=True).records:
            if isinstance(record, Chunk):
                out.append((record, []))
            elif isinstance(record, MessageIndex):
                out[-1][1].append(record)
    return out


def test_chunks_carry_crc_and_message_indexes_point_at_messages(run: tuple) -> None:
    trace, _, bag, _ = run
    chunks = chunks_and_indexes(bag / "run_0.mcap")
    assert len(chunks) > 1  # 1000 samples are about 1.4 MB: the bulk path must split chunks
    indexed = 0
    for chunk, indexes in chunks:
        assert chunk.compression == ""
        assert chunk.uncompressed_crc == zlib.crc32(chunk.data) != 0
        for index in indexes:
            times = [t for t, _ in index.records]
            assert times == sorted(times)
            for log_time, offset in index.records:
                # Message record: opcode, u64 length, u16 channel, u32 sequence, u64 log time, u64 publish time.
                op, _, channel, _, log, publish = struct.unpack_from("<BQHIQQ", chunk.data, offset)
                assert (op, channel, log, publish) == (0x05, index.channel_id, log_time, log_time)
            indexed += len(index.records)
    assert indexed == 8 * trace.n_ok


def test_existing_path_is_refused(run: tuple, tmp_path: Path) -> None:
    trace, cfg, bag, _ = run
    before = sorted(p.name for p in bag.iterdir())
    with pytest.raises(BagExistsError, match="exists already") as info:
        write_run_bag(trace, cfg, bag)
    assert isinstance(info.value, BagError) and isinstance(info.value, HydraulicFtcError)
    assert sorted(p.name for p in bag.iterdir()) == before
    (tmp_path / "empty").mkdir()
    (tmp_path / "file").write_text("x")
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")
    for name in ("empty", "file", "dangling"):
        with pytest.raises(BagExistsError):
            write_run_bag(trace, cfg, tmp_path / name)
    assert list((tmp_path / "empty").iterdir()) == []


def test_samples_after_a_fault_are_not_written(run: tuple, tmp_path: Path) -> None:
    trace, cfg, _, _ = run
    cut = 377
    logs = {f: getattr(trace, f).copy() for f in ("state", "xhat", "ctrl", "tau")}
    for log in logs.values():
        log[cut:] = np.nan
    faulted = dataclasses.replace(trace, n_ok=cut, **logs)
    counts = write_run_bag(faulted, cfg, tmp_path / "bag")
    assert counts == {t.name: cut for t in topics.RUN_TOPICS}
    with AnyReader([tmp_path / "bag"], default_typestore=typestore()) as reader:
        stamps = [t for _, t, _ in reader.messages()]
        assert len(stamps) == 8 * cut and max(stamps) == trace.stamps_ns[cut - 1]
        for conn, _, raw in reader.messages():
            assert np.all(np.isfinite(reader.deserialize(raw, conn.msgtype).position))


def test_a_run_without_samples_gives_an_empty_bag(run: tuple, tmp_path: Path) -> None:
    trace, cfg, _, _ = run
    counts = write_run_bag(dataclasses.replace(trace, n_ok=0), cfg, tmp_path / "bag")
    assert counts == {t.name: 0 for t in topics.RUN_TOPICS}
    with AnyReader([tmp_path / "bag"], default_typestore=typestore()) as reader:
        assert len(reader.connections) == len(topics.RUN_TOPICS)
        assert list(reader.messages()) == []


def test_joint_count_mismatch_is_refused(run: tuple, tmp_path: Path) -> None:
    trace, cfg, _, _ = run
    one_joint = dataclasses.replace(trace, refs=trace.refs[:, :, :1])
    with pytest.raises(BagError, match="joints"):
        write_run_bag(one_joint, cfg, tmp_path / "bag")
    assert not (tmp_path / "bag").exists()


# CDR: the templated serialization must equal rosbags' serialize_cdr byte for byte.

@pytest.mark.parametrize(("names", "lengths"), LAYOUTS)
def test_templated_cdr_equals_rosbags(names: list[str], lengths: tuple[int, int, int]) -> None:
    ts = typestore()
    layout = JointStateLayout(ts, names, lengths)
    m = len(EDGE_STAMPS)
    rng = np.random.default_rng(7)
    arrays = []
    for length in lengths:
        values = rng.standard_normal((m, length)) * 10.0 ** rng.integers(-300, 300, (m, length))
        pick = rng.random((m, length)) < 0.5
        values[pick] = rng.choice(EDGE_VALUES, pick.sum())
        arrays.append(values)
    fast = layout.serialize(EDGE_STAMPS, *arrays)
    assert fast.shape == (m, layout.size)
    Header, Time, JointState = (ts.types[t] for t in ("std_msgs/msg/Header", "builtin_interfaces/msg/Time", JS))
    for i, stamp in enumerate(EDGE_STAMPS):
        sec, nanosec = divmod(int(stamp), 10**9)
        msg = JointState(Header(Time(sec, nanosec), ""), names, *(a[i] for a in arrays))
        assert fast[i].tobytes() == bytes(ts.serialize_cdr(msg, JS)), f"message {i}"


def test_templated_cdr_refuses_what_it_cannot_encode() -> None:
    layout = JointStateLayout(typestore(), ["joint1", "joint2"], (2, 0, 0))
    with pytest.raises(BagError, match="int32"):
        layout.serialize(np.array([2**31 * 10**9]), np.zeros((1, 2)))
    with pytest.raises(BagError, match="shape"):
        layout.serialize(np.array([0, 1]), np.zeros((2, 3)))


def test_bag_bytes_equal_rosbags_serialization_of_the_trace(run: tuple) -> None:
    trace, cfg, bag, _ = run
    ts = typestore()
    Header, Time, JointState = (ts.types[t] for t in ("std_msgs/msg/Header", "builtin_interfaces/msg/Time", JS))
    want = expected(trace, cfg.model.arm.joint_names)
    picks = {0, 1, 499, 999, trace.n_ok - 1}
    with AnyReader([bag], default_typestore=ts) as reader:
        raw_of = {}
        for conn, log_time, raw in reader.messages():
            k = int(log_time // cfg.model.period_ns)
            if k in picks:
                raw_of[conn.topic, k] = raw
    for (topic, k), raw in raw_of.items():
        names, *fields = want[topic]
        sec, nanosec = divmod(int(trace.stamps_ns[k]), 10**9)
        msg = JointState(Header(Time(sec, nanosec), ""), names, *(np.ascontiguousarray(f[k]) for f in fields))
        assert raw == bytes(ts.serialize_cdr(msg, JS)), (topic, k)
    assert len(raw_of) == 8 * len(picks)


# The bulk MCAP path must produce what rosbags' per-message Writer.write produces.


def test_bulk_rows_equal_per_message_writes(tmp_path: Path) -> None:
    ts = typestore()
    rng = np.random.default_rng(3)
    m = 40
    stamps = np.arange(m, dtype=np.int64) * 2_500_000 + 7
    layouts = [JointStateLayout(ts, ["a", "b"], (2, 2, 0)), JointStateLayout(ts, ["x/y", "z/w", "u/v"], (3, 0, 0))]
    payloads = [lay.serialize(stamps, *(rng.standard_normal((m, n)) for n in lay.lengths)) for lay in layouts]

    def write(writer: Writer, bulk: bool) -> Path:
        with writer:
            conns = [writer.add_connection(f"/t{i}", JS, typestore=ts) for i in range(len(layouts))]
            if bulk:
                writer.write_rows(conns, stamps[:15], [p[:15] for p in payloads])
                writer.write_rows(conns, stamps[15:], [p[15:] for p in payloads])
            else:
                for i, stamp in enumerate(stamps):
                    for c, p in zip(conns, payloads, strict=True):
                        writer.write(c, int(stamp), p[i].tobytes())
        return writer.path

    # Same bag name: it appears in the metadata that both write.
    plain = write(Writer(tmp_path / "plain" / "bag", version=9, storage_plugin=StoragePlugin.MCAP), bulk=False)
    bulk = write(BulkWriter(tmp_path / "bulk" / "bag", version=9), bulk=True)
    assert (plain / "metadata.yaml").read_text() == (bulk / "metadata.yaml").read_text()
    records: list[list] = []
    for bag in (plain, bulk):
        with (bag / f"{bag.name}.mcap").open("rb") as f:
            records.append(list(StreamReader(f, emit_chunks=True, validate_crcs=True).records))
    (plain_chunk,) = [r for r in records[0] if isinstance(r, Chunk)]
    (bulk_chunk,) = [r for r in records[1] if isinstance(r, Chunk)]
    # rosbags leaves the chunk CRC 0 ("not computed"); the bulk writer fills it in.
    assert plain_chunk.uncompressed_crc == 0 and bulk_chunk.uncompressed_crc == zlib.crc32(bulk_chunk.data)
    bulk_chunk.uncompressed_crc = 0
    assert records[1] == records[0]


def test_bulk_writer_refuses_bad_rows(tmp_path: Path) -> None:
    ts = typestore()
    with BulkWriter(tmp_path / "bag") as writer:
        conn = writer.add_connection("/t", JS, typestore=ts)
        with pytest.raises(WriterError, match="uint8"):
            writer.write_rows([conn], np.zeros(2, np.int64), [np.zeros((3, 4), np.uint8)])
        with pytest.raises(WriterError, match="payload arrays"):
            writer.write_rows([conn], np.zeros(2, np.int64), [])
        with pytest.raises(WriterError, match="Negative"):
            writer.write_rows([conn], np.array([-1, 0]), [np.zeros((2, 4), np.uint8)])
