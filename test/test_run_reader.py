"""Reading a run bag back into a Trace: the simulator's bag round trip, live-graph alignment, errors."""

from __future__ import annotations

import dataclasses
import shutil
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest
from cdr_cases import EDGE_STAMPS, EDGE_VALUES, LAYOUTS
from numpy.testing import assert_array_equal
from rosbags.rosbag2 import CompressionFormat, CompressionMode, Reader, StoragePlugin, Writer

from hydraulic_ftc import topics
from hydraulic_ftc.bag import run_reader
from hydraulic_ftc.bag.errors import BagError, ChannelError, MissingTopicError, NotABagError, RunBagError
from hydraulic_ftc.bag.run_bag import typestore, write_run_bag
from hydraulic_ftc.bag.run_reader import NO_COMMAND, decode_joint_states, read_run_bag, read_run_dir, read_topics
from hydraulic_ftc.config import Config, load_config
from hydraulic_ftc.errors import HydraulicFtcError
from hydraulic_ftc.simulation import Trace, simulate

JS = "sensor_msgs/msg/JointState"
LOGS = ("state", "xhat", "ctrl", "refs", "tau")


@pytest.fixture(scope="module")
def run(default_config_path: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Trace, Config, Path]:
    """A 2 s default run written as a run directory: params.yaml and bag/."""
    cfg = load_config(default_config_path)
    trace = simulate(cfg, 2.0)
    run_dir = tmp_path_factory.mktemp("run")
    shutil.copyfile(default_config_path, run_dir / "params.yaml")
    write_run_bag(trace, cfg, run_dir / "bag")
    return trace, cfg, run_dir


def assert_traces_equal(got: Trace, want: Trace) -> None:
    assert_array_equal(got.stamps_ns, want.stamps_ns)
    assert got.stamps_ns.dtype == np.int64
    for name in LOGS:
        assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
    assert_array_equal(got.t, want.t)
    assert_array_equal(got.ctrl_status, want.ctrl_status)
    assert_array_equal(got.plant_status, want.plant_status)
    assert got.n_ok == want.n_ok


# -- the offline simulator's bag ------------------------------------------------


def test_round_trip_equals_the_simulation(run: tuple) -> None:
    trace, cfg, run_dir = run
    assert trace.n_ok == 2000
    got = read_run_bag(run_dir / "bag", cfg)
    assert_array_equal(got.stamps_ns, trace.stamps_ns)
    assert got.stamps_ns[0] == 0
    assert_array_equal(got.t, trace.stamps_ns / 1e9)
    for name in LOGS:
        want = getattr(trace, name)
        assert getattr(got, name).shape == want.shape, name
        assert_array_equal(getattr(got, name), want, err_msg=name)
    for i, row in enumerate(("u", "xs_req", "e1", "e2", "xi", "v")):
        assert_array_equal(got.ctrl[:, i], trace.ctrl[:, i], err_msg=row)
    assert got.n_ok == trace.n_ok
    assert_array_equal(got.ctrl_status, np.zeros(2000, np.int64))
    assert_array_equal(got.plant_status, np.zeros(2000, np.int64))
    assert got.n == trace.n


def test_the_law_status_is_recorded_and_read_back(run: tuple, tmp_path: Path) -> None:
    from hydraulic_ftc import controller as ctl

    trace, cfg, _ = run
    status = trace.ctrl_status.copy()
    status[100:110] = ctl.SINGULAR_INPUT_GAIN
    status[500] = ctl.NON_FINITE
    write_run_bag(dataclasses.replace(trace, ctrl_status=status), cfg, tmp_path / "bag")
    got = read_run_bag(tmp_path / "bag", cfg)
    assert_array_equal(got.ctrl_status, status)


def test_read_run_dir(run: tuple) -> None:
    _, cfg, run_dir = run
    got_cfg, got = read_run_dir(run_dir)
    assert got_cfg.model.arm.joint_names == cfg.model.arm.joint_names
    assert got_cfg.model.period_ns == cfg.model.period_ns
    assert_traces_equal(got, read_run_bag(run_dir / "bag", cfg))


def test_generic_path_gives_the_same_trace(run: tuple, monkeypatch: pytest.MonkeyPatch) -> None:
    """rosbags' iterator and per-message deserializer, instead of the MCAP index and the in-place decoder."""
    _, cfg, run_dir = run
    fast = read_run_bag(run_dir / "bag", cfg)
    monkeypatch.setattr(run_reader, "_mcap_files", lambda *_: None)
    monkeypatch.setattr(run_reader, "_decode_fast", lambda _rows: None)
    slow = read_run_bag(run_dir / "bag", cfg)
    assert_traces_equal(fast, slow)


def test_fast_paths_are_taken(run: tuple, monkeypatch: pytest.MonkeyPatch) -> None:
    _, _, run_dir = run

    def refuse(*_: object) -> None:
        raise AssertionError("fell back to rosbags' generic path")

    monkeypatch.setattr(run_reader, "read_generic", refuse)
    monkeypatch.setattr(run_reader, "_decode_each", refuse)
    assert set(read_topics(run_dir / "bag")) == {t.name for t in topics.RUN_TOPICS}


def test_a_faulted_run_reads_its_valid_samples(run: tuple, tmp_path: Path) -> None:
    trace, cfg, _ = run
    cut = 377
    logs = {f: getattr(trace, f).copy() for f in ("state", "xhat", "ctrl", "tau")}
    for log in logs.values():
        log[cut:] = np.nan
    write_run_bag(dataclasses.replace(trace, n_ok=cut, **logs), cfg, tmp_path / "bag")
    got = read_run_bag(tmp_path / "bag", cfg)
    assert got.n_ok == cut == got.t.shape[0]
    for name in LOGS:
        assert_array_equal(getattr(got, name), getattr(trace, name)[:cut], err_msg=name)


def test_reading_is_fast(run: tuple) -> None:
    """2 s here (a few ms); a 20 s, 160 000-message bag reads in about 0.11 s (run_reader's docstring)."""
    _, cfg, run_dir = run
    read_run_bag(run_dir / "bag", cfg)
    started = time.perf_counter()
    read_run_bag(run_dir / "bag", cfg)
    assert time.perf_counter() - started < 0.5


# -- the in-place decoder equals rosbags' deserializer ----------------------------

STAMPS = np.concatenate([EDGE_STAMPS, -EDGE_STAMPS[1:5]])  # negative seconds are valid Time too
# A NaN with a payload: the decoder must keep every bit, not just "some NaN".
ODD_NAN = np.frombuffer(b"\x01\x00\x00\x00\x00\x00\xf8\x7f", "<f8")[0]


def rosbags_decoded(payloads: Sequence[bytes]) -> list:
    ts = typestore()
    return [ts.deserialize_cdr(p, JS) for p in payloads]


def assert_decoded_like_rosbags(got: run_reader.JointStates, msgs: list) -> None:
    assert len(got) == len(msgs)
    assert_array_equal(got.stamps_ns, [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in msgs])
    for m in msgs:
        assert list(m.name) == got.names
    for field in ("position", "velocity", "effort"):
        want = np.array([getattr(m, field) for m in msgs], dtype=np.float64).reshape(len(msgs), -1)
        have = getattr(got, field)
        assert have.dtype == np.float64 and have.shape == want.shape, field
        assert_array_equal(have.view(np.uint64), want.view(np.uint64), err_msg=field)  # bit for bit


@pytest.mark.parametrize(("names", "lengths"), LAYOUTS)
def test_in_place_decoding_equals_rosbags(names: list[str], lengths: tuple[int, int, int]) -> None:
    ts = typestore()
    Header, Time, JointState = (ts.types[t] for t in ("std_msgs/msg/Header", "builtin_interfaces/msg/Time", JS))
    rng = np.random.default_rng(11)
    m = len(STAMPS)
    arrays = []
    for length in lengths:
        values = rng.standard_normal((m, length)) * 10.0 ** rng.integers(-300, 300, (m, length))
        pick = rng.random((m, length)) < 0.5
        values[pick] = rng.choice(np.append(EDGE_VALUES, ODD_NAN), pick.sum())
        arrays.append(values)
    payloads = []
    for i, stamp in enumerate(STAMPS):
        sec, nanosec = divmod(int(stamp), 10**9)
        msg = JointState(Header(Time(sec, nanosec), ""), names, *(a[i] for a in arrays))
        payloads.append(bytes(ts.serialize_cdr(msg, JS)))
    rows = np.frombuffer(b"".join(payloads), np.uint8).reshape(m, -1)
    assert run_reader._decode_fast(rows) is not None  # the fast path, not the fallback, is what is compared
    for given in (rows, payloads):
        assert_decoded_like_rosbags(decode_joint_states("/t", given), rosbags_decoded(payloads))


def test_in_place_decoding_of_the_simulated_bag_equals_rosbags(run: tuple) -> None:
    _, _, run_dir = run
    fast = read_topics(run_dir / "bag")
    raw: dict[str, list[bytes]] = {t.name: [] for t in topics.RUN_TOPICS}
    logs: dict[str, list[int]] = {t.name: [] for t in topics.RUN_TOPICS}
    with Reader(run_dir / "bag") as reader:
        for conn, log_time, data in reader.messages():
            raw[conn.topic].append(bytes(data))
            logs[conn.topic].append(log_time)
    for topic, payloads in raw.items():
        assert_decoded_like_rosbags(fast[topic], rosbags_decoded(payloads))
        assert_array_equal(fast[topic].log_ns, logs[topic], err_msg=topic)  # the MCAP index path reads all, in order


def test_messages_that_do_not_fit_the_layout_are_deserialized_by_rosbags() -> None:
    ts = typestore()
    Header, Time, JointState = (ts.types[t] for t in ("std_msgs/msg/Header", "builtin_interfaces/msg/Time", JS))

    def raw(frame_id: str, names: list[str], k: int) -> bytes:
        msg = JointState(Header(Time(k, 7), frame_id), names, np.array([k, -k], float), np.empty(0), np.empty(0))
        return bytes(ts.serialize_cdr(msg, JS))

    # A frame id: not the templated layout, so every message goes through rosbags.
    framed = [raw("base_link", ["joint1", "joint2"], k) for k in range(4)]
    assert run_reader._decode_fast(np.frombuffer(b"".join(framed), np.uint8).reshape(4, -1)) is None
    assert_decoded_like_rosbags(decode_joint_states("/t", framed), rosbags_decoded(framed))
    # One byte of one message's names changed: the re-serialization check catches it and the
    # per-message path reports the changed layout.
    same_size = [raw("", ["joint1", "joint2"], k) for k in range(3)] + [raw("", ["joint1", "jointX"], 3)]
    rows = np.frombuffer(b"".join(same_size), np.uint8).reshape(4, -1)
    assert run_reader._decode_fast(rows) is None
    with pytest.raises(RunBagError, match=r"/t: message 3 has names \['joint1', 'jointX'\]"):
        decode_joint_states("/t", rows)
    # Bytes that are no JointState at all.
    with pytest.raises(RunBagError, match=r"/t: message 0 is not a sensor_msgs/msg/JointState in CDR"):
        decode_joint_states("/t", [b"\x00\x01\x00\x00\xff"])
    # Messages of different sizes are never stacked into rows.
    mixed = [raw("", ["joint1", "joint2"], 0), raw("", ["j1", "j2", "j3"], 1)]
    with pytest.raises(RunBagError, match="channel layout must not change"):
        decode_joint_states("/t", mixed)


# -- live-graph bags ----------------------------------------------------------------

BASE_NS = 1_765_000_000_123_456_789  # a realtime run is stamped with the wall clock
SAMPLE_NS = BASE_NS + np.array([0, 1_000_317, 1_999_870, 3_000_002, 4_001_000, 5_000_500], dtype=np.int64)
REF_NS = BASE_NS + np.array([400_000, 1_500_000, 1_999_870, 3_900_000, 4_500_000], dtype=np.int64)


def sample_value(quantity: str, joint: int, k: int) -> float:
    """A distinct value per (quantity, joint, sample), so any mix-up shows."""
    codes = {"q": 1, "qd": 2, "tau": 3, "P1": 4, "P2": 5, "xs": 6, "x1h": 7, "x2h": 8, "u": 9}
    codes |= {"e1": 10, "e2": 11, "xi": 12, "v": 13, "xs_req": 14}
    codes |= {"ref_q": 15, "ref_dq": 16, "ref_ddq": 17, "ref_dddq": 18}
    return codes[quantity] * 1000.0 + joint * 100.0 + k + 0.25


class BagBuilder:
    """A small bag written message by message with rosbags' Writer, as a recorder of the live graph would."""

    def __init__(self, path: Path, storage: StoragePlugin = StoragePlugin.MCAP, compression: bool = False) -> None:
        self.ts = typestore()
        self.writer = Writer(path, version=9, storage_plugin=storage)
        if compression:
            self.writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        self.writer.open()
        self.conns: dict[str, object] = {}
        self.log = BASE_NS

    def add(self, topic: str, msgtype: str = JS) -> None:
        self.conns[topic] = self.writer.add_connection(topic, msgtype, typestore=self.ts)

    def js(
        self, topic: str, stamp: int, names: list[str], position: Sequence[float], velocity=(), effort=(), log=None
    ) -> None:
        T = self.ts.types
        sec, nanosec = divmod(int(stamp), 10**9)
        msg = T[JS](
            T["std_msgs/msg/Header"](T["builtin_interfaces/msg/Time"](sec, nanosec), ""),
            names,
            np.asarray(position, float),
            np.asarray(velocity, float),
            np.asarray(effort, float),
        )
        self.log = max(self.log, int(stamp)) + 1000 if log is None else int(log)
        self.writer.write(self.conns[topic], self.log, self.ts.serialize_cdr(msg, JS))

    def close(self) -> None:
        self.writer.close()


def live_bag(
    path: Path, storage: StoragePlugin = StoragePlugin.MCAP, compression: bool = False, skip=(), status: bool = True
) -> None:
    """Six realtime samples: channels reordered, the reference on its own clock, messages missing.

    Sample 3 has no observer estimate, sample 4 no valve command and controller state and
    sample 5 no ground truth; sample 2 is published twice (the second copy is the one kept).
    """
    b = BagBuilder(path, storage, compression)
    for t in topics.RUN_TOPICS:
        if t.name not in skip:
            b.add(t.name)
    b.add("/diagnostics_like", "std_msgs/msg/String")  # other topics are ignored
    other = b.ts.serialize_cdr(b.ts.types["std_msgs/msg/String"]("not a JointState"), "std_msgs/msg/String")
    b.writer.write(b.conns["/diagnostics_like"], BASE_NS + 1, other)
    rev = ["joint2", "joint1"]  # joint-named topics list the joints in reverse

    def v(quantity: str, k: int) -> list[float]:
        return [sample_value(quantity, j, k) for j in (1, 0)]  # values in `rev` order

    refs = list(enumerate(REF_NS))
    for k, stamp in enumerate(SAMPLE_NS):
        while refs and refs[0][1] <= stamp + 300_000 and "/reference" not in skip:  # the reference node runs freely
            r, rstamp = refs.pop(0)
            labels = [f"{j}/{qty}" for j in rev for qty in ("dddq", "q", "ddq", "dq")]  # joint-major, shuffled
            values = [sample_value(f"ref_{qty}", j, r) for j in (1, 0) for qty in ("dddq", "q", "ddq", "dq")]
            b.js("/reference", int(rstamp), labels, values)
        copies = 2 if k == 2 else 1
        for c in range(copies):
            bump = 0.5 * c  # the republished copy differs, to see which is kept
            b.js("/joint_states", stamp, rev, [x + bump for x in v("q", k)])
            b.js("/chamber_pressures", stamp, ["joint2/P2", "joint1/P1", "joint2/P1", "joint1/P2"], [
                sample_value("P2", 1, k) + bump, sample_value("P1", 0, k) + bump,
                sample_value("P1", 1, k) + bump, sample_value("P2", 0, k) + bump,
            ])  # fmt: skip
            if k != 5:
                b.js("/plant/ground_truth", stamp, rev, *([x + bump for x in v(f, k)] for f in ("q", "qd", "tau")))
            b.js("/plant/spool_position", stamp, ["joint2/xs", "joint1/xs"], [x + bump for x in v("xs", k)])
        if k != 3:
            b.js("/observer/joint_states", stamp, rev, v("x1h", k), v("x2h", k))
        if k != 4:
            if "/valve_command" not in skip:
                b.js("/valve_command", stamp, ["joint2/u", "joint1/u"], v("u", k))
            labels = [f"{j}/{qty}" for j in rev for qty in ("xs", "v", "xi", "e2", "e1")]
            qtys = ("xs_req", "v", "xi", "e2", "e1")
            values = [sample_value(qty, j, k) for j in (1, 0) for qty in qtys]
            code = 2.0 if k == 1 else 0.0  # sample 1: the law gave the safe output
            if status:
                labels, values = [*labels, "joint2/status", "joint1/status"], [*values, code, code]
            b.js("/ftc_controller/state", stamp, labels, values)
    b.close()


def expected_live() -> dict[str, np.ndarray]:
    N, n = len(SAMPLE_NS), 2

    def block(quantity: str) -> np.ndarray:
        out = np.array([[sample_value(quantity, j, k) for j in range(n)] for k in range(N)])
        out[2] += 0.5 if quantity in ("q", "qd", "tau", "P1", "P2", "xs") else 0.0
        return out

    state = np.hstack([block(q) for q in ("q", "qd", "P1", "P2", "xs")])
    state[5, : 2 * n] = np.nan
    tau = block("tau")
    tau[5] = np.nan
    xhat = np.hstack([block("x1h"), block("x2h")])
    xhat[3] = np.nan
    ctrl = np.stack([block(q) for q in ("u", "xs_req", "e1", "e2", "xi", "v")], axis=1)
    ctrl[4] = np.nan
    # The latest reference stamped at or before each sample: none, 0, 2 (same stamp), 2, 3, 4.
    which = [None, 0, 2, 2, 3, 4]
    refs = np.full((N, 4, n), np.nan)
    for k, r in enumerate(which):
        if r is not None:
            refs[k] = [[sample_value(f"ref_{q}", j, r) for j in range(n)] for q in ("q", "dq", "ddq", "dddq")]
    return {"state": state, "tau": tau, "xhat": xhat, "ctrl": ctrl, "refs": refs}


@pytest.mark.parametrize(
    ("storage", "compression"),
    [(StoragePlugin.MCAP, False), (StoragePlugin.MCAP, True), (StoragePlugin.SQLITE3, False)],
    ids=["mcap", "mcap-zstd-chunks", "sqlite3"],
)
def test_a_realtime_bag_is_aligned_on_the_sample_stamps(
    default_config: Config, tmp_path: Path, storage: StoragePlugin, compression: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    live_bag(tmp_path / "bag", storage, compression)
    if storage == StoragePlugin.MCAP:  # rosbags' own MCAP writer indexes chunks too: the fast path reads it

        def refuse(*_: object) -> None:
            raise AssertionError("fell back to rosbags' iterator")

        monkeypatch.setattr(run_reader, "read_generic", refuse)
    got = read_run_bag(tmp_path / "bag", default_config)
    assert_array_equal(got.stamps_ns, SAMPLE_NS - SAMPLE_NS[0])
    assert_array_equal(got.t, (SAMPLE_NS - SAMPLE_NS[0]) / 1e9)
    for name, want in expected_live().items():
        assert_array_equal(getattr(got, name), want, err_msg=name)
    assert_array_equal(got.ctrl_status, [0, 2, 0, 0, NO_COMMAND, 0])
    assert_array_equal(got.plant_status, np.zeros(6))
    assert got.n_ok == 5  # sample 5 has no ground truth


def test_a_bag_recorded_before_the_status_channel_reads_as_ok(default_config: Config, tmp_path: Path) -> None:
    live_bag(tmp_path / "bag", status=False)
    got = read_run_bag(tmp_path / "bag", default_config)
    assert_array_equal(got.ctrl_status, [0, 0, 0, 0, NO_COMMAND, 0])
    assert_array_equal(got.ctrl, expected_live()["ctrl"])


@pytest.mark.parametrize("with_reference", [True, False])
def test_reference_as_of_and_empty_topics(default_config: Config, tmp_path: Path, with_reference: bool) -> None:
    b = BagBuilder(tmp_path / "bag")
    for t in topics.RUN_TOPICS:
        b.add(t.name)
    labels = topics.REFERENCE.channels(("joint1", "joint2"))
    if with_reference:
        b.js("/reference", BASE_NS - 5, labels, np.arange(8.0))  # before the first sample
        b.js("/reference", BASE_NS + 10, labels, np.arange(8.0) + 10)
    for k, stamp in enumerate(BASE_NS + np.array([0, 10, 20])):
        b.js("/joint_states", int(stamp), ["joint1", "joint2"], [k, k])
    b.close()
    got = read_run_bag(tmp_path / "bag", default_config)
    if with_reference:
        assert_array_equal(got.refs[:, 0, 0], [0.0, 10.0, 10.0])
        assert_array_equal(got.refs[0], np.arange(8.0).reshape(4, 2))  # quantity-major labels
    else:
        assert np.all(np.isnan(got.refs))
    # Topics present but empty give NaN rows; no ground truth at all means no valid sample.
    assert np.all(np.isnan(got.state)) and np.all(np.isnan(got.xhat)) and np.all(np.isnan(got.ctrl))
    assert_array_equal(got.ctrl_status, [NO_COMMAND] * 3)
    assert got.n_ok == 0


def test_a_bag_without_messages_gives_an_empty_trace(run: tuple, tmp_path: Path) -> None:
    trace, cfg, _ = run
    write_run_bag(dataclasses.replace(trace, n_ok=0), cfg, tmp_path / "bag")
    got = read_run_bag(tmp_path / "bag", cfg)
    assert got.t.shape == (0,) and got.state.shape == (0, 10) and got.ctrl.shape == (0, 6, 2)
    assert got.refs.shape == (0, 4, 2) and got.n_ok == 0


# -- errors -------------------------------------------------------------------------


def test_a_missing_topic_is_named(default_config: Config, tmp_path: Path) -> None:
    live_bag(tmp_path / "bag", skip=("/valve_command",))
    with pytest.raises(MissingTopicError, match=r"has no topic /valve_command") as info:
        read_run_bag(tmp_path / "bag", default_config)
    assert info.value.topic == "/valve_command"
    assert isinstance(info.value, RunBagError) and isinstance(info.value, BagError)


def test_a_directory_that_is_not_a_bag_is_refused(default_config: Config, tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    (tmp_path / "file").write_text("x")
    cases = {"empty": "no metadata.yaml", "file": "not a directory", "nowhere": "does not exist"}
    for name, why in cases.items():
        with pytest.raises(NotABagError, match=why) as info:
            read_run_bag(tmp_path / name, default_config)
        assert isinstance(info.value, HydraulicFtcError) and isinstance(info.value, FileNotFoundError)
        assert info.value.path == tmp_path / name
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "params.yaml").write_text("/**:\n  ros__parameters:\n    rate_hz: 1000.0\n")
    with pytest.raises(NotABagError, match="bag' is not a rosbag2 bag directory: it does not exist"):
        read_run_dir(run_dir)


def test_a_broken_bag_is_a_run_bag_error(run: tuple, tmp_path: Path) -> None:
    _, cfg, run_dir = run
    shutil.copytree(run_dir / "bag", tmp_path / "bag")
    (tmp_path / "bag" / "metadata.yaml").write_text("rosbag2_bagfile_information: {version: 9}\n")
    with pytest.raises(RunBagError, match="cannot read bag"):
        read_run_bag(tmp_path / "bag", cfg)


def test_wrong_joint_names_are_refused(run: tuple, derived_config_path) -> None:
    _, _, run_dir = run
    other = load_config(derived_config_path({"/**": {"joint_names": ["shoulder", "elbow"]}}))
    with pytest.raises(ChannelError, match=r"/joint_states: names \['joint1', 'joint2'\] lack \['shoulder', 'elbow'\]"):
        read_run_bag(run_dir / "bag", other)


def test_wrong_channel_labels_are_refused(default_config: Config, tmp_path: Path) -> None:
    b = BagBuilder(tmp_path / "bag")
    for t in topics.RUN_TOPICS:
        b.add(t.name)
    b.js("/joint_states", 0, ["joint1", "joint2"], [0, 0])
    b.js("/chamber_pressures", 0, ["joint1/P1", "joint2/P1", "joint1/P1", "joint2/P2"], [1, 2, 3, 4])
    b.close()
    with pytest.raises(
        ChannelError, match=r"/chamber_pressures: .* lack \['joint1/P2'\] and repeat \['joint1/P1'\]"
    ) as info:
        read_run_bag(tmp_path / "bag", default_config)
    assert info.value.topic == "/chamber_pressures"
    assert (info.value.missing, info.value.repeated) == (["joint1/P2"], ["joint1/P1"])


def test_a_topic_of_another_type_is_refused(default_config: Config, tmp_path: Path) -> None:
    b = BagBuilder(tmp_path / "bag")
    for t in topics.RUN_TOPICS:
        b.add(t.name, "std_msgs/msg/String" if t.name == "/reference" else JS)
    b.close()
    with pytest.raises(RunBagError, match=r"/reference has type \['std_msgs/msg/String'\]"):
        read_run_bag(tmp_path / "bag", default_config)
