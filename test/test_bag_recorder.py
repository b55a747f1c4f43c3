"""The bag_recorder node as a process, and ``hydraulic-ftc bag recover``.

A publisher process sends deterministic JointStates at 1 kHz (message k: position
[k, k], velocity [-k], stamp k ms) on two topics; the recorder node records them in
its own process. Every bag, the recorder's and the recovered ones, is opened by
rosbags' reader, mcap's reader with CRC validation and mcap_ros2's decoder, and
the decoded values are compared with what was published.

Each test that runs DDS has its own ROS_DOMAIN_ID (130-139) and localhost-only
discovery. Nothing sleeps a fixed time: every wait polls with a deadline.
"""

from __future__ import annotations

import os
import queue
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import yaml
from dds_helpers import DEADLINE_S, isolated_env, wait_for

rclpy = pytest.importorskip("rclpy")

from mcap.reader import make_reader  # noqa: E402
from mcap_ros2.decoder import DecoderFactory  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rosbags.highlevel import AnyReader  # noqa: E402
from rosbags.rosbag2 import CompressionFormat, CompressionMode  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from hydraulic_ftc.bag.errors import NoMcapFileError, NotMcapError, RecoverError, UnrecoverableError  # noqa: E402
from hydraulic_ftc.bag.mcap_bulk import BulkWriter  # noqa: E402
from hydraulic_ftc.bag.recover import recover  # noqa: E402

BIN = Path(sys.executable).parent
JS = "sensor_msgs/msg/JointState"
TOPICS = ("/det/a", "/det/b")

PUBLISHER = r"""
import sys, time
import rclpy
from rclpy.duration import Duration
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState

n, topics = int(sys.argv[1]), sys.argv[2:]
rclpy.init()
node = rclpy.create_node("det_publisher")
qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                 durability=DurabilityPolicy.VOLATILE)
pubs = [node.create_publisher(JointState, t, qos) for t in topics]
deadline = time.monotonic() + 30.0
while any(p.get_subscription_count() < 1 for p in pubs):
    if time.monotonic() > deadline:
        sys.exit("publisher: no subscriber matched within 30 s")
    time.sleep(0.005)
print("matched", flush=True)
t0 = time.perf_counter()
for k in range(n):
    while time.perf_counter() < t0 + k * 1e-3:
        time.sleep(1e-4)
    m = JointState()
    m.header.stamp.sec, ms = divmod(k, 1000)
    m.header.stamp.nanosec = ms * 1_000_000
    m.header.frame_id = "det"
    m.name = ["j1", "j2"]
    m.position = [float(k), float(k)]
    m.velocity = [-float(k)]
    for p in pubs:
        p.publish(m)
    if k % 10 == 9 or k == n - 1:
        print(f"sent {k + 1} {time.time_ns()}", flush=True)  # k + 1 messages published per topic by then
for p in pubs:
    p.wait_for_all_acked(Duration(seconds=10))
print("done", flush=True)
sys.stdin.read()  # keep the writers (and their history) until the test is finished with them
"""


class Lines:
    """A process and the lines of its stdout, read by a thread."""

    def __init__(self, cmd: list[str], env: dict[str, str], stdin: bool = False) -> None:
        self.proc = subprocess.Popen(
            cmd,
            env=env,
            stdin=subprocess.PIPE if stdin else subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.lines: queue.Queue[str] = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))
        self.lines.put("<eof>")

    def until(self, prefix: str, timeout: float = DEADLINE_S) -> str:
        """The next line starting with ``prefix`` (earlier ones are kept in :attr:`seen`)."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                line = self.lines.get(timeout=max(deadline - time.monotonic(), 0.01))
            except queue.Empty:
                pytest.fail(f"no line {prefix!r} within {timeout} s; output so far: {self.seen[-20:]}")
            self.seen.append(line)
            if line.startswith(prefix):
                return line
            if line == "<eof>":
                pytest.fail(f"process ended without {prefix!r}; output: {self.seen[-20:]}")

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()

    def stop(self) -> None:
        if self.proc.poll() is None:
            if self.proc.stdin is not None:
                self.proc.stdin.close()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def publisher(domain: int, n: int) -> Lines:
    return Lines([sys.executable, "-c", PUBLISHER, str(n), *TOPICS], isolated_env(domain), stdin=True)


def recorder(domain: int, bag: Path, *params: str) -> Lines:
    """The recorder node on TOPICS (unless ``params`` choose with ``regex:=``)."""
    cmd = [str(BIN / "bag_recorder"), "--ros-args", "-p", f"output:={bag}"]
    if not any(p.startswith("regex:=") for p in params):
        cmd += ["-p", f"topics:=[{', '.join(TOPICS)}]"]
    for p in params:
        cmd += ["-p", p]
    return Lines(cmd, isolated_env(domain))


class StatusListener:
    """The recorder's ``bag_recorder: counts`` status, as the launcher sees it (its own context and thread)."""

    def __init__(self, domain: int) -> None:
        from diagnostic_msgs.msg import DiagnosticArray

        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node("status_listener", context=self.context)
        self.latest: dict[str, str] = {}
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on, 10)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _on(self, msg) -> None:  # type: ignore[no-untyped-def]
        for s in msg.status:
            if s.name == "bag_recorder: counts":
                self.latest = {kv.key: kv.value for kv in s.values}

    def _spin(self) -> None:
        while not self._stop.is_set():
            self.executor.spin_once(timeout_sec=0.05)

    def received(self, topic: str) -> int:
        return int(self.latest.get(f"received {topic}", "0"))

    def close(self) -> None:
        self._stop.set()
        self.thread.join(timeout=5)
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


# -- reading a bag three ways -----------------------------------------------------------------


def read_three_ways(bag: Path) -> dict[str, list[int]]:
    """Topic -> k of every JointState, in file order; the three readers must agree, values must be message k's."""
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["version"] == 9 and info["storage_identifier"] == "mcap"
    (name,) = info["relative_file_paths"]
    counts = {t["topic_metadata"]["name"]: t["message_count"] for t in info["topics_with_message_count"]}
    assert info["message_count"] == sum(counts.values())
    jazzy = get_typestore(Stores.ROS2_JAZZY)
    for t in info["topics_with_message_count"]:
        meta = t["topic_metadata"]
        assert meta["type_description_hash"] == jazzy.hash_rihs01(meta["type"]), meta
        assert isinstance(meta["offered_qos_profiles"], list) and meta["offered_qos_profiles"], meta
        assert meta["offered_qos_profiles"][0]["reliability"] == "reliable"

    def check(k: int, stamp_ns: int, frame: str, names: list[str], position: list[float], velocity: list[float]):  # type: ignore[no-untyped-def]
        assert stamp_ns == k * 1_000_000 and frame == "det" and list(names) == ["j1", "j2"]
        assert list(position) == [float(k), float(k)] and list(velocity) == [-float(k)]

    by_rosbags: dict[str, list[int]] = defaultdict(list)
    with AnyReader([bag]) as reader:
        assert {c.topic: c.msgcount for c in reader.connections} == counts
        for conn, _t, raw in reader.messages():
            if conn.msgtype != JS:
                continue
            m = reader.deserialize(raw, conn.msgtype)
            k = int(m.position[0])
            check(
                k,
                m.header.stamp.sec * 10**9 + m.header.stamp.nanosec,
                m.header.frame_id,
                m.name,
                m.position,
                m.velocity,
            )
            by_rosbags[conn.topic].append(k)

    by_mcap: dict[str, list[int]] = defaultdict(list)
    with (bag / name).open("rb") as f:
        reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == sum(counts.values())
        assert summary.chunk_indexes, "chunked"
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            assert schema.encoding == "ros2msg" and "MSG: std_msgs/Header" in schema.data.decode()  # with dependencies
            assert "offered_qos_profiles" in channel.metadata
            assert 0 < message.publish_time <= message.log_time
            if schema.name != JS:
                continue
            k = int(decoded.position[0])
            stamp = decoded.header.stamp.sec * 10**9 + decoded.header.stamp.nanosec
            check(k, stamp, decoded.header.frame_id, decoded.name, decoded.position, decoded.velocity)
            by_mcap[channel.topic].append(k)
    # rosbags orders by log time, the mcap iteration is file order: the same on each topic (one publisher).
    assert {t: sorted(v) for t, v in by_rosbags.items()} == {t: sorted(v) for t, v in by_mcap.items()}
    return dict(by_mcap)


def chunk_compressions(path: Path) -> set[str]:
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
        assert summary is not None
        return {c.compression for c in summary.chunk_indexes}


def cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(BIN / "hydraulic-ftc"), *args], capture_output=True, text=True, timeout=120)


# -- the recorder node ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("domain", "stop", "compression", "select"),
    [(130, signal.SIGTERM, "zstd", None), (131, signal.SIGINT, "none", "regex:=/det/.*")],
    ids=["sigterm-zstd-topics", "sigint-none-regex"],
)
def test_recorder_node_records_every_message_and_a_signal_finalises(
    tmp_path: Path, domain: int, stop: signal.Signals, compression: str, select: str | None
) -> None:
    n = 2000
    bag = tmp_path / "run"
    listener = StatusListener(domain)
    rec = recorder(domain, bag, f"compression:={compression}", "status_period:=0.2", *([select] if select else []))
    pub = publisher(domain, n)
    try:
        pub.until("matched")
        pub.until("done")
        # The launcher's view: the recorder reports what it has written, per topic, on /diagnostics.
        wait_for("the recorder's status to count every message", lambda: all(listener.received(t) == n for t in TOPICS))
        assert listener.latest["recording"] == "True"
        with pytest.raises(RecoverError, match="is being recorded"):  # the live recorder holds the file's lock
            recover(bag)
        assert int(listener.latest[f"matched {TOPICS[0]}"]) == 1
        rec.proc.send_signal(stop)
        assert rec.proc.wait(timeout=DEADLINE_S) == 0, rec.seen
        rec.until("bag_recorder: finalised")
    finally:
        pub.stop()
        if rec.proc.poll() is None:
            rec.proc.kill()
        listener.close()

    # rosbag2's layout: the directory holds metadata.yaml and <name>_0.mcap.
    assert sorted(p.name for p in bag.iterdir()) == ["metadata.yaml", "run_0.mcap"]
    got = read_three_ways(bag)
    assert got == {t: list(range(n)) for t in TOPICS}  # and nothing else: not /diagnostics, /rosout, ...
    assert yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]["message_count"] == 2 * n
    assert chunk_compressions(bag / "run_0.mcap") == {"" if compression == "none" else "zstd"}
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["compression_mode"] == "" and info["compression_format"] == ""  # chunk compression is the storage's
    with (bag / "run_0.mcap").open("rb") as f:
        sequences = defaultdict(list)
        for _s, channel, message in make_reader(f).iter_messages(log_time_order=False):
            sequences[channel.topic].append(message.sequence)
    assert all(sequences[t] == list(range(1, n + 1)) for t in TOPICS)  # the DDS writers' sequence numbers


def test_sigkill_then_recover_gives_exactly_the_messages_published_up_to_a_second_before(tmp_path: Path) -> None:
    domain, n = 132, 8000
    bag = tmp_path / "killed"
    rec = recorder(domain, bag, "compression:=zstd")
    pub = publisher(domain, n)
    progress: list[tuple[int, int]] = []  # (messages published per topic, time.time_ns() then)
    try:
        pub.until("matched")
        while not progress or progress[-1][0] < 3000:  # about 3 s into the stream
            _, count, t_ns = pub.until("sent ").split()
            progress.append((int(count), int(t_ns)))
        killed_ns = time.time_ns()
        rec.proc.send_signal(signal.SIGKILL)
        rec.proc.wait(timeout=DEADLINE_S)
    finally:
        pub.kill()
        if rec.proc.poll() is None:
            rec.proc.kill()
    mcap = bag / "killed_0.mcap"
    assert sorted(p.name for p in bag.iterdir()) == ["killed_0.mcap"], "no metadata.yaml: killed, not finalised"
    partial = mcap.read_bytes()

    done = cli("bag", "recover", str(bag))
    assert done.returncode == 0, done.stdout + done.stderr
    assert "Traceback" not in done.stderr
    assert "/det/a" in done.stdout and "original kept as" in done.stdout

    got = read_three_ways(bag)
    # Exactly the first M messages of each topic (the topics interleave, so M differs by at most one) ...
    assert set(got) == set(TOPICS)
    for t in TOPICS:
        assert got[t] == list(range(len(got[t]))), t
    assert abs(len(got[TOPICS[0]]) - len(got[TOPICS[1]])) <= 1
    # ... with every message published up to 1 s before the kill among them.
    by_then = max((c for c, t_ns in progress if t_ns <= killed_ns - 1_000_000_000), default=0)
    assert by_then > 1000, progress[-5:]
    recovered = min(len(v) for v in got.values())
    assert recovered >= by_then, (recovered, by_then, progress[-1])
    assert recovered <= progress[-1][0] + 100  # nothing invented
    at_kill = progress[-1][0]
    print(f"SIGKILL after {at_kill} messages per topic: recovered {recovered}, lost {at_kill - recovered} (~ms)")
    assert chunk_compressions(mcap) == {"zstd"}

    # The original is kept as it was; a second recovery sees a complete bag and changes nothing.
    assert (bag / "killed_0.mcap.orig").read_bytes() == partial
    before = mcap.read_bytes()
    again = cli("bag", "recover", str(bag))
    assert again.returncode == 0 and "complete already" in again.stdout, again.stdout + again.stderr
    assert mcap.read_bytes() == before


def test_recorder_node_refuses_bad_parameters_and_an_existing_bag(tmp_path: Path) -> None:
    env = isolated_env(133)

    def run(*params: str) -> subprocess.CompletedProcess[str]:
        cmd = [str(BIN / "bag_recorder"), "--ros-args"]
        for p in params:
            cmd += ["-p", p]
        return subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=60)

    missing = run()
    assert missing.returncode == 2 and missing.stderr.startswith("ERROR: parameter 'bag_recorder.output'"), missing
    bad = run(f"output:={tmp_path / 'b'}", "compression:=lz77")
    assert bad.returncode == 2 and "bag_recorder.compression" in bad.stderr, bad
    regex = run(f"output:={tmp_path / 'b'}", "regex:=(")
    assert regex.returncode == 2 and "regex" in regex.stderr, regex
    period = run(f"output:={tmp_path / 'b'}", "status_period:=0.0")
    assert period.returncode == 2 and "status_period" in period.stderr, period
    (tmp_path / "exists").mkdir()
    exists = run(f"output:={tmp_path / 'exists'}")
    assert exists.returncode == 1 and "exists already" in exists.stderr, exists
    for r in (missing, bad, regex, period, exists):
        assert "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "b").exists()


# -- recover, offline: an unfinished bag written as the recorder writes it, cut anywhere ----------------------

CHUNKS, PER_CHUNK = 6, 150


def _payloads(ks: np.ndarray) -> np.ndarray:
    """Serialized JointStates of messages ``ks`` (all the same size), as an (m, size) uint8 array."""
    ts = get_typestore(Stores.ROS2_JAZZY)
    cls, Header, Time = ts.types[JS], ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    rows = []
    for k in ks:
        k = int(k)
        msg = cls(
            header=Header(stamp=Time(sec=k // 1000, nanosec=(k % 1000) * 1_000_000), frame_id="det"),
            name=["j1", "j2"],
            position=np.array([k, k], float),
            velocity=np.array([-k], float),
            effort=np.array([], float),
        )
        rows.append(np.frombuffer(ts.serialize_cdr(msg, JS), np.uint8))
    return np.stack(rows)


def unfinished_bag(path: Path, compression: bool = True) -> tuple[Path, list[int]]:
    """A bag whose writer closed CHUNKS chunks and was then killed: no summary, no footer, no metadata.yaml.

    Returns the MCAP file and the file offset at which each chunk's records (chunk + message indexes) end.
    """
    from hydraulic_ftc.bag.run_bag import QOS

    writer = BulkWriter(path)
    if compression:
        writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    writer.open()
    ts = get_typestore(Stores.ROS2_JAZZY)
    conns = [writer.add_connection(t, JS, typestore=ts, offered_qos_profiles=[QOS]) for t in TOPICS]
    storage = writer.storage
    ends = []
    for c in range(CHUNKS):
        ks = np.arange(c * PER_CHUNK, (c + 1) * PER_CHUNK)
        payload = _payloads(ks)
        writer.write_rows(conns, 1_700_000_000_000_000_000 + ks * 1_000_000, [payload, payload])
        storage.close_chunk()  # what the recorder's flush does
        ends.append(storage.bio.tell())
    storage.bio.flush()
    writer.abort()  # closes the file as a SIGKILL would leave it
    (mcap,) = path.glob("*.mcap")
    return mcap, ends


def _check_prefix(bag: Path, expected: int | None = None) -> int:
    got = read_three_ways(bag)
    m = len(got.get(TOPICS[0], []))
    for t in TOPICS:
        assert got.get(t, []) == list(range(m)), t  # write_rows writes row k of both topics together
    if expected is not None:
        assert m == expected
    return m


@pytest.mark.parametrize("compression", [True, False], ids=["zstd", "none"])
def test_recover_keeps_exactly_the_intact_chunks_wherever_the_file_was_cut(tmp_path: Path, compression: bool) -> None:
    mcap, ends = unfinished_bag(tmp_path / "source", compression)
    data = mcap.read_bytes()
    assert len(data) == ends[-1]
    # Cut exactly at each chunk's end, just before and after it, and at many points in between.
    cuts = sorted(
        {
            *ends,
            *(e - 1 for e in ends),
            *(e + 5 for e in ends[:-1]),
            *np.linspace(60, len(data) - 1, 40).astype(int).tolist(),
        }
    )
    last = 0
    for cut in cuts:
        bag = tmp_path / f"cut{cut}"
        bag.mkdir()
        (bag / mcap.name).write_bytes(data[:cut])
        whole = sum(e <= cut for e in ends)  # chunks whose records are all on disk
        try:
            report = recover(bag)
        except UnrecoverableError:  # cut inside the first chunk: not one intact record
            assert whole == 0, cut
            continue
        m = _check_prefix(bag)
        # A chunk counts once it is complete, even if its message indexes were cut short.
        assert whole * PER_CHUNK <= m <= (whole + 1) * PER_CHUNK, (cut, m, whole)
        assert m % PER_CHUNK == 0
        assert m >= last, "a longer file never recovers fewer messages"
        last = m
        assert report.counts == {t: m for t in TOPICS}
        if cut in ends:
            assert report.bytes_dropped == 0 and report.dropped_at is None, (cut, report)
        else:
            assert report.bytes_dropped > 0 and report.dropped_at + report.bytes_dropped == cut, (cut, report)
        assert (bag / (mcap.name + ".orig")).read_bytes() == data[:cut]
    assert last == CHUNKS * PER_CHUNK


def test_recover_drops_a_damaged_chunk_and_everything_after_it(tmp_path: Path) -> None:
    mcap, ends = unfinished_bag(tmp_path / "source")
    data = bytearray(mcap.read_bytes())
    data[ends[2] + 100] ^= 0xFF  # inside chunk 3's compressed records: its CRC (or zstd) no longer checks out
    bag = tmp_path / "damaged"
    bag.mkdir()
    (bag / mcap.name).write_bytes(bytes(data))
    report = recover(bag)
    _check_prefix(bag, expected=3 * PER_CHUNK)
    assert report.dropped_at == ends[2] and report.bytes_dropped == len(data) - ends[2]
    assert "chunk" in (report.dropped_reason or "")
    # A zero-filled tail, as a power loss can leave it, is dropped the same way.
    zeros = tmp_path / "zeros"
    zeros.mkdir()
    (zeros / mcap.name).write_bytes(mcap.read_bytes()[: ends[1]] + bytes(4096))
    report = recover(zeros)
    _check_prefix(zeros, expected=2 * PER_CHUNK)
    assert report.bytes_dropped == 4096 and "opcode 0x00" in (report.dropped_reason or "")


def test_recover_writes_only_a_missing_metadata_yaml_of_a_complete_bag(tmp_path: Path) -> None:
    mcap, _ = unfinished_bag(tmp_path / "first")
    recover(tmp_path / "first")
    reference = yaml.safe_load((tmp_path / "first" / "metadata.yaml").read_text())
    (tmp_path / "first" / "metadata.yaml").unlink()
    before = mcap.read_bytes()
    report = recover(tmp_path / "first")
    assert report.complete and report.metadata_written and mcap.read_bytes() == before
    again = yaml.safe_load((tmp_path / "first" / "metadata.yaml").read_text())
    info, ref = again["rosbag2_bagfile_information"], reference["rosbag2_bagfile_information"]
    for key in ("message_count", "starting_time", "duration", "topics_with_message_count", "relative_file_paths"):
        assert info[key] == ref[key], key
    report = recover(tmp_path / "first")
    assert report.complete and not report.metadata_written


def test_recover_refuses_to_overwrite_a_kept_original(tmp_path: Path) -> None:
    mcap, _ = unfinished_bag(tmp_path / "bag")
    orig = mcap.with_name(mcap.name + ".orig")
    orig.write_bytes(b"an earlier original")
    with pytest.raises(RecoverError, match="exists already"):
        recover(tmp_path / "bag")
    assert orig.read_bytes() == b"an earlier original"
    assert not (tmp_path / "bag" / "metadata.yaml").exists()


def test_recover_refuses_a_bag_that_is_still_being_recorded(tmp_path: Path) -> None:
    import fcntl

    mcap, _ = unfinished_bag(tmp_path / "live")
    with mcap.open("rb") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)  # as the bag_recorder node holds it while it writes
        with pytest.raises(RecoverError, match="is being recorded"):
            recover(tmp_path / "live")
    assert sorted(p.name for p in (tmp_path / "live").iterdir()) == [mcap.name]
    assert recover(tmp_path / "live").message_count == 2 * CHUNKS * PER_CHUNK


def test_recover_errors_are_clear_and_exit_non_zero(tmp_path: Path) -> None:
    cases: dict[str, tuple[Path, str]] = {}
    cases["missing"] = (tmp_path / "nowhere", "no such directory")
    (tmp_path / "a_file").write_text("x")
    cases["file"] = (tmp_path / "a_file", "not a directory")
    (tmp_path / "no_mcap").mkdir()
    (tmp_path / "no_mcap" / "notes.txt").write_text("x")
    cases["no mcap"] = (tmp_path / "no_mcap", "holds no .mcap file")
    (tmp_path / "garbage").mkdir()
    (tmp_path / "garbage" / "garbage.mcap").write_bytes(os.urandom(5000))
    cases["not mcap"] = (tmp_path / "garbage", "is not an MCAP file")
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "empty_0.mcap").write_bytes(b"")
    cases["empty"] = (tmp_path / "empty", "nothing was flushed")
    mcap, _ = unfinished_bag(tmp_path / "src")
    data = mcap.read_bytes()
    header_end = 8 + 9 + int.from_bytes(data[9:17], "little")  # magic, then the header record
    assert data[header_end] == 0x06, "a chunk follows the header"
    (tmp_path / "corrupt").mkdir()
    (tmp_path / "corrupt" / "corrupt_0.mcap").write_bytes(data[:header_end] + os.urandom(3000))
    cases["corrupt"] = (tmp_path / "corrupt", "no record after its header is intact")
    (tmp_path / "two").mkdir()
    shutil.copy(mcap, tmp_path / "two" / "a.mcap")
    shutil.copy(mcap, tmp_path / "two" / "b.mcap")
    cases["two files"] = (tmp_path / "two", "several .mcap files")
    for what, (path, message) in cases.items():
        done = cli("bag", "recover", str(path))
        assert done.returncode == 1, (what, done.stdout, done.stderr)
        assert done.stderr.startswith("ERROR: ") and message in done.stderr, (what, done.stderr)
        assert "Traceback" not in done.stderr, (what, done.stderr)
    assert not any((tmp_path / "corrupt").glob("*.recovering")), "no temporary file is left behind"
    with pytest.raises(NoMcapFileError):
        recover(tmp_path / "no_mcap")
    with pytest.raises(NotMcapError):
        recover(tmp_path / "garbage")


def test_recover_help_explains_what_it_does() -> None:
    done = cli("bag", "recover", "--help")
    assert done.returncode == 0
    for words in ("BAG_DIR", ".orig", "CRC", "metadata.yaml", "at most the last second"):
        assert words in " ".join(done.stdout.split()), words
