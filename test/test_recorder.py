"""The live recorder over real DDS: a publisher process, the recorder in this process, the bag read back twice.

Each test has its own ROS domain (160-169) and localhost-only discovery, so that
it sees neither other tests nor other graphs on the machine. Nothing sleeps a
fixed time: the publisher waits for matched subscriptions and for its reliable
the test polls for matching and for the recorded counts with deadlines. (The publisher
does not wait for acknowledgements: Fast DDS acknowledges at its 3 s heartbeat.)
"""

from __future__ import annotations

import queue
import subprocess
import sys
import threading
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml
from dds_helpers import isolated_env, wait_for

rclpy = pytest.importorskip("rclpy")

from mcap.reader import make_reader  # noqa: E402
from mcap_ros2.decoder import DecoderFactory  # noqa: E402
from rclpy.context import Context  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.experimental import EventsExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from rosbags.highlevel import AnyReader  # noqa: E402

from hydraulic_ftc.bag.errors import BagError, BagExistsError, RecorderError  # noqa: E402
from hydraulic_ftc.bag.recorder import BagRecorder, adapted_qos, incompatibility, rosbags_qos, typestore  # noqa: E402

JS = "sensor_msgs/msg/JointState"
N = 500
RELIABLE, BEST_EFFORT, LATCHED, LATE = "/rec/reliable", "/rec/best_effort", "/rec/latched", "/rec/late"
EXCLUDED, OTHER = "/rec/excluded", "/other/topic"
DEADLINE_S = 15.0

# The publisher process. Sample i carries position [i, -i], velocity [0.5 i], stamp i ms,
# so that every recorded message can be checked against what was sent. It offers the
# graph's sensor QoS (reliable, keep last 100) and paces at 1 kHz, as the graph does.
PUBLISHER = r"""
import sys, time
import rclpy
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState

n = int(sys.argv[1])
rclpy.init()
node = rclpy.create_node("recorder_test_publisher")

def qos(reliability, durability=DurabilityPolicy.VOLATILE, depth=100):
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=reliability, durability=durability)

def msg(i):
    m = JointState()
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(i, 1000) if i >= 0 else (0, 0)
    m.header.stamp.nanosec *= 1_000_000
    m.header.frame_id = "sample"
    m.name = ["j1", "j2"]
    m.position = [float(i), -float(i)]
    m.velocity = [0.5 * i]
    return m

def wait_matched(pubs):
    deadline = time.monotonic() + 10.0
    while any(p.get_subscription_count() < 1 for p in pubs):
        if time.monotonic() > deadline:
            sys.exit("publisher: no subscriber matched within 10 s")
        time.sleep(0.005)

def burst(pubs):
    t0 = time.perf_counter()
    for i in range(n):
        while time.perf_counter() < t0 + i * 1e-3:
            time.sleep(1e-4)
        for p in pubs:
            p.publish(msg(i))

R, B = ReliabilityPolicy.RELIABLE, ReliabilityPolicy.BEST_EFFORT
reliable = node.create_publisher(JointState, "/rec/reliable", qos(R))
best_effort = node.create_publisher(JointState, "/rec/best_effort", qos(B))
latched = node.create_publisher(JointState, "/rec/latched", qos(R, DurabilityPolicy.TRANSIENT_LOCAL, 1))
excluded = node.create_publisher(JointState, "/rec/excluded", qos(R))
other = node.create_publisher(JointState, "/other/topic", qos(R))
latched.publish(msg(-1))  # before any subscriber: only transient-local durability gets it into the bag
print("ready", flush=True)

assert sys.stdin.readline().strip() == "go"
wait_matched([reliable, best_effort, latched])
burst([reliable, best_effort])
print("sent", flush=True)

late = node.create_publisher(JointState, "/rec/late", qos(R))
print("late", flush=True)
assert sys.stdin.readline().strip() == "go"
wait_matched([late])
burst([late])
print("late sent", flush=True)
weak = node.create_publisher(JointState, "/rec/reliable", qos(B))  # cannot match the reliable recording
weak.publish(msg(10**6))
print("weak", flush=True)
sys.stdin.read()  # keep the publishers (and their unacknowledged samples) until the test has counted
"""


@dataclass
class Ros:
    context: Context
    node: Node
    executor: object


@pytest.fixture
def ros(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> Iterator[Ros]:
    """A context in the test's own domain, a node in it and an executor spinning it in a thread.

    Parametrize indirectly with ``(domain_id, "single" | "events")``.
    """
    domain, kind = request.param
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    context = Context()
    rclpy.init(context=context, domain_id=domain)
    node = rclpy.create_node("recorder_under_test", context=context)
    executor = (EventsExecutor if kind == "events" else SingleThreadedExecutor)(context=context)
    executor.add_node(node)
    stop = threading.Event()

    def spin() -> None:
        while not stop.is_set():
            executor.spin_once(timeout_sec=0.05)

    thread = threading.Thread(target=spin, name="spin", daemon=True)
    thread.start()
    try:
        yield Ros(context, node, executor)
    finally:
        stop.set()
        thread.join(timeout=5)
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)


class Publisher:
    """The publisher subprocess and its stdout lines."""

    def __init__(self, domain: int) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-c", PUBLISHER, str(N)],
            env=isolated_env(domain),
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line.strip())
        self.lines.put("<eof>")

    def expect(self, line: str) -> None:
        try:
            got = self.lines.get(timeout=DEADLINE_S)
        except queue.Empty:
            got = "<nothing>"
        if got != line:
            self.proc.kill()
            pytest.fail(f"publisher said {got!r}, expected {line!r}; stderr: {self.proc.stderr.read()[-2000:]}")

    def send(self, line: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def finish(self) -> None:
        if self.proc.poll() is None:
            self.proc.stdin.close()  # type: ignore[union-attr]
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def check_sample(i: int, stamp_ns: int, frame_id: str, name: list[str], position: list[float], velocity) -> None:  # type: ignore[no-untyped-def]
    assert stamp_ns == (max(i, 0) * 1_000_000)
    assert frame_id == "sample"
    assert list(name) == ["j1", "j2"]
    assert list(position) == [float(i), -float(i)]
    assert list(velocity) == [0.5 * i]


# -- the recording over DDS -----------------------------------------------------


@pytest.mark.parametrize("ros", [(160, "single"), (161, "events")], indirect=True, ids=["single", "events"])
def test_records_everything_published_and_reads_back(ros: Ros, tmp_path: Path) -> None:
    domain = ros.context.get_domain_id()
    publisher = Publisher(domain)
    bag = tmp_path / "recording"
    recorder = BagRecorder(ros.node, bag, regex=r"/rec/.*", exclude=("/rosout", "/parameter_events", EXCLUDED))
    try:
        publisher.expect("ready")
        recorder.start()
        present = {RELIABLE, BEST_EFFORT, LATCHED}
        wait_for(
            "subscriptions to the publisher's topics", lambda: present <= set(recorder.subscribed()), timeout=DEADLINE_S
        )
        # Subscriber-side matching too: a reliable writer only keeps 100 samples for a reader it cannot reach yet.
        wait_for(
            "recorder-side matching",
            lambda: all(recorder.matched_publishers()[t] >= 1 for t in present),
            timeout=DEADLINE_S,
        )
        publisher.send("go")
        publisher.expect("sent")
        publisher.expect("late")
        wait_for(
            "the late topic to be discovered",
            lambda: recorder.matched_publishers().get(LATE, 0) >= 1,
            timeout=DEADLINE_S,
        )
        publisher.send("go")
        publisher.expect("late sent")
        wanted = {RELIABLE: N, LATE: N, LATCHED: 1}
        wait_for(
            "all reliable samples",
            lambda: all(recorder.counts().get(t) == n for t, n in wanted.items()),
            timeout=DEADLINE_S,
        )
        publisher.expect("weak")
        wait_for("the weak publisher to be reported", lambda: RELIABLE in recorder.unmatched(), timeout=DEADLINE_S)
        assert "recorder_test_publisher" in recorder.unmatched()[RELIABLE][0]
        assert "best_effort to a reliable subscription" in recorder.unmatched()[RELIABLE][0]
        counts = recorder.close()
    finally:
        recorder.close()
        publisher.finish()

    assert recorder.close() == counts == recorder.counts()  # idempotent
    assert recorder.subscribed() == {t: JS for t in (RELIABLE, BEST_EFFORT, LATCHED, LATE)}  # not EXCLUDED, OTHER
    assert {t: counts[t] for t in wanted} == wanted
    assert 0 < counts[BEST_EFFORT] <= N  # best effort may drop over DDS; on localhost it rarely does

    files = sorted(p.name for p in bag.iterdir())
    assert files == ["metadata.yaml", "recording_0.mcap"]
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["version"] == 9
    assert info["storage_identifier"] == "mcap"
    assert info["message_count"] == sum(counts.values())
    meta = {t["topic_metadata"]["name"]: t for t in info["topics_with_message_count"]}
    assert {t: m["message_count"] for t, m in meta.items()} == counts
    for t, m in meta.items():
        assert m["topic_metadata"]["type"] == JS
        assert m["topic_metadata"]["type_description_hash"] == typestore().hash_rihs01(JS)
        (offer,) = m["topic_metadata"]["offered_qos_profiles"]  # one publisher each
        assert offer["reliability"] == ("best_effort" if t == BEST_EFFORT else "reliable")
        assert offer["durability"] == ("transient_local" if t == LATCHED else "volatile")
        assert offer["deadline"] == {"sec": 9223372036, "nsec": 854775807}  # rmw's "infinite"

    # rosbags reads it and deserializes every message to what was sent.
    got: dict[str, list[int]] = defaultdict(list)
    log_times: dict[str, list[int]] = defaultdict(list)
    with AnyReader([bag], default_typestore=typestore()) as reader:
        assert {c.topic: c.msgcount for c in reader.connections} == counts
        for conn, timestamp, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            i = int(msg.position[0])
            stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            check_sample(i, stamp, msg.header.frame_id, msg.name, msg.position, msg.velocity)
            got[conn.topic].append(i)
            log_times[conn.topic].append(timestamp)
    assert got[RELIABLE] == list(range(N))
    assert got[LATE] == list(range(N))
    assert got[LATCHED] == [-1]
    assert got[BEST_EFFORT] == sorted(set(got[BEST_EFFORT]))  # a subset, in order, no duplicates
    for t, times in log_times.items():
        assert times == sorted(times), f"{t}: log times go backwards"

    # The independent mcap reader, chunk CRCs checked, decodes the same; publish time is the DDS source time.
    mcap_got: dict[str, list[int]] = defaultdict(list)
    sequences: dict[str, list[int]] = defaultdict(list)
    with (bag / "recording_0.mcap").open("rb") as f:
        reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == sum(counts.values())
        for _schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            i = int(decoded.position[0])
            stamp = decoded.header.stamp.sec * 1_000_000_000 + decoded.header.stamp.nanosec
            check_sample(i, stamp, decoded.header.frame_id, decoded.name, decoded.position, decoded.velocity)
            mcap_got[channel.topic].append(i)
            sequences[channel.topic].append(message.sequence)
            # Same host, same system clock: sent before received, and not long before.
            assert 0 < message.publish_time <= message.log_time < message.publish_time + 5_000_000_000
    assert dict(mcap_got) == dict(got)
    assert sequences[RELIABLE] == list(range(1, N + 1))  # the DDS writer's sequence numbers, no gap
    assert sequences[LATE] == list(range(1, N + 1))


# -- without publishers -------------------------------------------------------------


@pytest.mark.parametrize("ros", [(162, "single")], indirect=True)
def test_refuses_to_overwrite(ros: Ros, tmp_path: Path) -> None:
    existing = tmp_path / "existing"
    existing.mkdir()
    (existing / "keep").write_text("mine")
    with pytest.raises(BagExistsError) as exc:
        BagRecorder(ros.node, existing).start()
    assert isinstance(exc.value, FileExistsError) and isinstance(exc.value, BagError)
    assert sorted(p.name for p in existing.iterdir()) == ["keep"]

    dangling = tmp_path / "dangling"
    dangling.symlink_to(tmp_path / "nowhere")
    with pytest.raises(BagExistsError):
        BagRecorder(ros.node, dangling).start()
    assert not (tmp_path / "nowhere").exists()


@pytest.mark.parametrize("ros", [(163, "single")], indirect=True)
def test_lifecycle_errors_and_empty_bag(ros: Ros, tmp_path: Path) -> None:
    with pytest.raises(RecorderError, match="regex"):
        BagRecorder(ros.node, tmp_path / "x", regex="(")
    assert BagRecorder(ros.node, tmp_path / "never").close() == {}  # close before start: nothing to do
    assert not (tmp_path / "never").exists()

    bag = tmp_path / "empty"
    recorder = BagRecorder(ros.node, bag, topics=["/nothing_publishes_this"])
    recorder.start()
    with pytest.raises(RecorderError, match="started already"):
        recorder.start()
    assert recorder.close() == {}
    assert recorder.close() == {}
    with pytest.raises(RecorderError):
        recorder.start()

    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["message_count"] == 0 and info["starting_time"]["nanoseconds_since_epoch"] == 0
    with AnyReader([bag], default_typestore=typestore()) as reader:
        assert list(reader.messages()) == []
    with (bag / "empty_0.mcap").open("rb") as f:
        assert list(make_reader(f, validate_crcs=True).iter_messages()) == []


def test_qos_adapts_to_the_offers_as_rosbag2_does() -> None:
    def offer(reliability: ReliabilityPolicy, durability: DurabilityPolicy = DurabilityPolicy.VOLATILE) -> QoSProfile:
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=reliability, durability=durability)

    reliable, best = offer(ReliabilityPolicy.RELIABLE), offer(ReliabilityPolicy.BEST_EFFORT)
    latched = offer(ReliabilityPolicy.RELIABLE, DurabilityPolicy.TRANSIENT_LOCAL)
    q = adapted_qos([reliable, latched])
    assert (q.reliability, q.durability, q.history, q.depth) == (
        ReliabilityPolicy.RELIABLE,
        DurabilityPolicy.VOLATILE,  # not every publisher keeps samples for late joiners
        HistoryPolicy.KEEP_LAST,
        1000,
    )
    assert adapted_qos([reliable, best]).reliability == ReliabilityPolicy.BEST_EFFORT  # else best one never matches
    assert adapted_qos([latched]).durability == DurabilityPolicy.TRANSIENT_LOCAL
    assert adapted_qos([latched], depth=7).depth == 7
    # A publisher that appears later with a weaker offer does not match (and is reported by the scan).
    assert incompatibility(best, adapted_qos([reliable])) == "offers best_effort to a reliable subscription"
    assert incompatibility(reliable, adapted_qos([latched])) == "offers volatile to a transient-local subscription"
    assert incompatibility(latched, adapted_qos([reliable])) is None
    assert incompatibility(reliable, adapted_qos([best])) is None

    stored = rosbags_qos(latched)
    assert (stored.reliability.name, stored.durability.name, stored.history.name, stored.depth) == (
        "RELIABLE",
        "TRANSIENT_LOCAL",
        "KEEP_LAST",
        10,
    )
