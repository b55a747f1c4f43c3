"""``hydraulic-ftc bag replay``: exact reproduction of a lockstep run, timing, topic filter, QoS, errors.

Domains 110-129 belong to this file (each DDS test takes its own, localhost-only
discovery from conftest). Nothing sleeps a fixed time: every wait polls for DDS
matching or for messages with a deadline.
"""

from __future__ import annotations

import select
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from dds_helpers import DEADLINE_S, isolated_env, wait_for

rclpy = pytest.importorskip("rclpy")

from rosbags.highlevel import AnyReader  # noqa: E402
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime  # noqa: E402
from rosbags.rosbag2 import StoragePlugin, Writer  # noqa: E402

from hydraulic_ftc.bag.errors import MissingTopicError, NotABagError  # noqa: E402
from hydraulic_ftc.bag.recorder import BagRecorder, typestore  # noqa: E402
from hydraulic_ftc.bag.replay import (  # noqa: E402
    BagReplay,
    ReplayError,
    _groups,
    _Msg,
    clock_bytes,
    replay_qos,
    stamp_of,
)

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config" / "default.yaml"
BIN = Path(sys.executable).parent
LAUNCH_DOMAIN, REPLAY_DOMAIN = 110, 111
_DOMAINS = iter(range(112, 130))

SENSORS = ("/clock", "/joint_states", "/chamber_pressures", "/reference")
OUTPUTS = ("/observer/joint_states", "/valve_command", "/ftc_controller/state")


def _replay_cli(*args: str, domain: int, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(BIN / "hydraulic-ftc"), "bag", "replay", *args],
        capture_output=True,
        text=True,
        env=isolated_env(domain),
        timeout=timeout,
    )


@contextmanager
def ros_node(domain: int, name: str) -> Iterator[rclpy.node.Node]:
    """A node in its own context on ``domain``, spun by a single-threaded executor in a thread."""
    from rclpy.executors import SingleThreadedExecutor

    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain)
    node = rclpy.create_node(name, context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    stop = threading.Event()

    def spin() -> None:
        while not stop.is_set() and context.ok():
            executor.spin_once(timeout_sec=0.02)

    thread = threading.Thread(target=spin, daemon=True)
    thread.start()
    try:
        yield node
    finally:
        stop.set()
        thread.join(5)
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)


def by_stamp(bag: Path, topic: str, field: str) -> dict[int, np.ndarray]:
    """``stamp [ns] -> field`` of every JointState on ``topic``, read with rosbags' AnyReader (not our reader)."""
    out: dict[int, np.ndarray] = {}
    with AnyReader([bag]) as reader:
        connections = [c for c in reader.connections if c.topic == topic]
        assert connections, f"{bag} has no {topic}"
        for conn, _, raw in reader.messages(connections=connections):
            msg = reader.deserialize(raw, conn.msgtype)
            stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            assert stamp not in out, f"{topic}: two messages stamped {stamp}"
            out[stamp] = np.asarray(getattr(msg, field), dtype=float)
    return out


# -- replaying a lockstep run into fresh nodes reproduces it -------------------------------------


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("replay") / "lockstep"
    run = subprocess.run(
        [
            *(str(BIN / "hydraulic-ftc"), "launch", "--config", str(CONFIG), "--mode", "lockstep", "--duration", "3"),
            *("--output", str(out), "--domain-id", str(LAUNCH_DOMAIN)),
        ],
        capture_output=True,
        text=True,
        env=isolated_env(LAUNCH_DOMAIN),
        timeout=240,
    )
    assert run.returncode == 0, run.stdout + run.stderr
    return out


def test_replaying_sensors_into_fresh_observer_and_controller_reproduces_the_run(
    lockstep_run: Path, tmp_path: Path
) -> None:
    params = lockstep_run / "params.yaml"
    procs: dict[str, subprocess.Popen[bytes]] = {}
    logs = {name: tmp_path / f"{name}.log" for name in ("ftc_observer", "ftc_controller")}
    for name, log in logs.items():
        with log.open("wb") as out:
            # Standalone nodes configure and activate themselves (autostart defaults to true).
            procs[name] = subprocess.Popen(
                [
                    *(str(BIN / name), "--ros-args", "--params-file", str(params)),
                    *("-p", "mode:=lockstep", "-p", "use_sim_time:=true"),
                ],
                stdout=out,
                stderr=subprocess.STDOUT,
                env=isolated_env(REPLAY_DOMAIN),
            )

    def dead() -> str:
        for name, p in procs.items():
            if p.poll() is not None:
                return f"{name} exited with {p.returncode}: {logs[name].read_text()[-2000:]}"
        return ""

    replayed = tmp_path / "replayed"
    try:
        with ros_node(REPLAY_DOMAIN, "replay_test_recorder") as node:
            recorder = BagRecorder(node, replayed, topics=list(OUTPUTS))
            recorder.start()
            # The recorder must have matched the nodes' publishers before the first sample goes out.
            wait_for(
                "the recorder to match the observer's and controller's publishers",
                lambda: all(recorder.matched_publishers().get(t, 0) >= 1 for t in OUTPUTS),
                timeout=90.0,
                alive=dead,
            )
            run = _replay_cli(
                str(lockstep_run / "bag"),
                "--topics",
                *SENSORS,
                "--step-topic",
                "/valve_command",
                "--wait-for-subscribers",
                "/joint_states=2",
                "--wait-for-subscribers",
                "/chamber_pressures=2",
                "--wait-for-subscribers",
                "/reference=1",
                "--wait-timeout",
                "60",
                domain=REPLAY_DOMAIN,
            )
            assert run.returncode == 0, run.stdout + run.stderr + dead()
            assert "3000 samples answered on /valve_command" in run.stdout, run.stdout
            wait_for(
                "every output in the recording",
                lambda: all(recorder.counts().get(t, 0) >= 3000 for t in OUTPUTS),
                alive=dead,
            )
            counts = recorder.close()
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in procs.values():
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    assert all(counts[t] == 3000 for t in OUTPUTS), counts
    original = lockstep_run / "bag"
    for topic, field in (
        ("/observer/joint_states", "position"),
        ("/observer/joint_states", "velocity"),
        ("/valve_command", "position"),
        ("/ftc_controller/state", "position"),
    ):
        want, got = by_stamp(original, topic, field), by_stamp(replayed, topic, field)
        assert len(want) == 3000, (topic, len(want))
        assert sorted(got) == sorted(want), f"{topic}: the reproduced stamps differ from the recorded ones"
        for stamp, value in want.items():
            np.testing.assert_allclose(got[stamp], value, rtol=0, atol=1e-9, err_msg=f"{topic}.{field} at {stamp}")


# -- timing, filter, QoS and clock on a small synthetic bag --------------------------------------

PERIOD_NS = 10_000_000  # 100 Hz in bag time
COUNT = 50
LOG0_NS = 1_700_000_000_000_000_000  # an epoch-like log time, as a realtime recording has


def _qos(reliability: QosReliability, durability: QosDurability, depth: int) -> Qos:
    never = QosTime(9223372036, 854775807)
    return Qos(
        QosHistory.KEEP_LAST, depth, reliability, durability, never, never, QosLiveliness.AUTOMATIC, never, False
    )


def _joint_state(stamp_ns: int, value: float) -> bytes:
    ts = typestore()
    cls = ts.types["sensor_msgs/msg/JointState"]
    header = ts.types["std_msgs/msg/Header"](
        stamp=ts.types["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9), frame_id=""
    )
    msg = cls(
        header=header,
        name=["j"],
        position=np.array([value]),
        velocity=np.array([], float),
        effort=np.array([], float),
    )
    return bytes(ts.serialize_cdr(msg, "sensor_msgs/msg/JointState"))


@pytest.fixture(scope="module")
def synthetic_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """/a (reliable, volatile, depth 20) and /b (best effort, transient local, depth 5) at 100 Hz for 0.49 s."""
    path = tmp_path_factory.mktemp("synthetic") / "bag"
    ts = typestore()
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        a = writer.add_connection(
            "/a",
            "sensor_msgs/msg/JointState",
            typestore=ts,
            offered_qos_profiles=[_qos(QosReliability.RELIABLE, QosDurability.VOLATILE, 20)],
        )
        b = writer.add_connection(
            "/b",
            "sensor_msgs/msg/JointState",
            typestore=ts,
            offered_qos_profiles=[_qos(QosReliability.BEST_EFFORT, QosDurability.TRANSIENT_LOCAL, 5)],
        )
        for i in range(COUNT):
            writer.write(a, LOG0_NS + i * PERIOD_NS, _joint_state(i * PERIOD_NS, float(i)))
            writer.write(b, LOG0_NS + i * PERIOD_NS + 1000, _joint_state(i * PERIOD_NS, -float(i)))
    return path


class Probe:
    """Subscribes to /a, /b and /clock; keeps (arrival monotonic time [s], stamp [ns]) per topic."""

    def __init__(self, node: rclpy.node.Node) -> None:
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import JointState

        self.node = node
        self.got: dict[str, list[tuple[float, int]]] = {"/a": [], "/b": [], "/clock": []}
        # Reliable where the replay offers it: a best-effort reader drops what arrives before it has matched the
        # writer on its side (DDS discovery is not symmetric in time); /b is offered best effort.
        reliable = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        best_effort = QoSProfile(depth=1000, reliability=ReliabilityPolicy.BEST_EFFORT)
        for topic, cls, qos in (
            ("/a", JointState, reliable),
            ("/b", JointState, best_effort),
            ("/clock", Clock, reliable),
        ):
            node.create_subscription(cls, topic, self._callback(topic), qos, raw=True)

    def _callback(self, topic: str) -> Callable[[bytes], None]:
        def on_message(data: bytes) -> None:
            self.got[topic].append((time.monotonic(), stamp_of(data)))

        return on_message


def test_rate_scales_the_recorded_timing_and_topics_filter(synthetic_bag: Path) -> None:
    domain = next(_DOMAINS)
    with ros_node(domain, "replay_probe") as node:
        probe = Probe(node)
        run = _replay_cli(
            str(synthetic_bag), "--rate", "2", "--topics", "/a", "--wait-for-subscribers", "1", domain=domain
        )
        assert run.returncode == 0, run.stdout + run.stderr
        # A reliable reader gets every message published after the writer has matched it; the first few
        # may go out before that (discovery is not symmetric in time), so check the run that arrived.
        last = (COUNT - 1) * PERIOD_NS
        wait_for(
            "the last replayed message", lambda: bool(probe.got["/a"]) and probe.got["/a"][-1][1] == last, timeout=10.0
        )
        # /clock's own reader may match a moment after the replay starts: check what arrived, not how much.
        wait_for("the synthesized clock", lambda: len(probe.got["/clock"]) >= 1, timeout=10.0)
    assert probe.got["/b"] == [], "/b was not asked for"
    arrivals = np.array([t for t, _ in probe.got["/a"]])
    stamps = [s for _, s in probe.got["/a"]]
    assert len(stamps) >= COUNT // 2
    assert stamps == [i * PERIOD_NS for i in range(COUNT - len(stamps), COUNT)], "in order, none missing, as recorded"
    # periods of 10 ms at rate 2: 5 ms each. Absolute deadlines: no drift, only scheduling noise.
    span = arrivals[-1] - arrivals[0]
    assert abs(span - 0.005 * (len(stamps) - 1)) < 0.04, span
    gaps = np.diff(arrivals)
    assert np.median(gaps) == pytest.approx(0.005, abs=0.0015), np.median(gaps)
    # The synthesized clock is the log time of the message it precedes.
    clock = [s for _, s in probe.got["/clock"]]
    expected = [LOG0_NS + i * PERIOD_NS for i in range(COUNT)]
    assert clock == expected[len(expected) - len(clock) :] or clock == expected[: len(clock)], clock
    assert "published" in run.stdout and "behind schedule" in run.stdout


def test_recorded_qos_is_offered(synthetic_bag: Path) -> None:
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    domain = next(_DOMAINS)
    with ros_node(domain, "replay_qos_probe") as node:
        probe = Probe(node)
        proc = subprocess.Popen(
            [
                *(str(BIN / "hydraulic-ftc"), "bag", "replay", str(synthetic_bag)),
                *("--rate", "0.1", "--wait-for-subscribers", "1"),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=isolated_env(domain),
        )
        try:
            wait_for("the replay's publishers", lambda: all(node.count_publishers(t) for t in ("/a", "/b", "/clock")))
            offers = {t: node.get_publishers_info_by_topic(t)[0].qos_profile for t in ("/a", "/b", "/clock")}
            wait_for("a first message", lambda: len(probe.got["/a"]) > 0, timeout=10.0)
        finally:
            proc.send_signal(signal.SIGINT)
            out, err = proc.communicate(timeout=20)
    assert offers["/a"].reliability == ReliabilityPolicy.RELIABLE
    assert offers["/a"].durability == DurabilityPolicy.VOLATILE
    assert offers["/b"].reliability == ReliabilityPolicy.BEST_EFFORT
    assert offers["/b"].durability == DurabilityPolicy.TRANSIENT_LOCAL
    assert offers["/clock"].reliability == ReliabilityPolicy.RELIABLE
    assert proc.returncode == 130 and "Traceback" not in err, (out, err)  # Ctrl-C: "interrupted", no traceback


def test_loop_repeats_until_ctrl_c(synthetic_bag: Path) -> None:
    domain = next(_DOMAINS)
    with ros_node(domain, "replay_loop_probe") as node:
        probe = Probe(node)
        proc = subprocess.Popen(
            [
                *(str(BIN / "hydraulic-ftc"), "bag", "replay", str(synthetic_bag), "--topics", "/a"),
                *("--rate", "4", "--loop", "--wait-for-subscribers", "1"),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=isolated_env(domain),
        )
        try:
            wait_for("three passes", lambda: len(probe.got["/a"]) >= 3 * COUNT, timeout=20.0)
        finally:
            proc.send_signal(signal.SIGINT)  # how a loop ends
            out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, (out, err)
    assert "whole passes, stopped by Ctrl-C" in out, out
    stamps = [s for _, s in probe.got["/a"]]
    # The reader may match a moment after the first pass began (discovery is not symmetric in time): skip to the
    # first whole pass; what follows must be whole passes, in order.
    first = stamps.index(0)
    assert first == 0 or stamps[:first] == [i * PERIOD_NS for i in range(COUNT - first, COUNT)], stamps[:first]
    assert stamps[first : first + 2 * COUNT] == [i * PERIOD_NS for i in range(COUNT)] * 2


_STOPPABLE_READER = """
import sys, rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
rclpy.init()
node = rclpy.create_node("stoppable_reader")
qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
node.create_subscription(JointState, "/a", lambda _: print("got", flush=True), qos, raw=True)
rclpy.spin(node)
"""


def test_a_reader_that_stops_acknowledging_is_reported(synthetic_bag: Path) -> None:
    """The replay waits for reliable readers' acknowledgements before it exits, and names what was not acked."""
    domain = next(_DOMAINS)
    reader = subprocess.Popen(
        [sys.executable, "-c", _STOPPABLE_READER], stdout=subprocess.PIPE, text=True, env=isolated_env(domain)
    )
    replay = None
    try:
        # Slow enough (2.5 s) that the reader is stopped while the replay still publishes.
        replay = subprocess.Popen(
            [
                *(str(BIN / "hydraulic-ftc"), "bag", "replay", str(synthetic_bag), "--topics", "/a"),
                *("--rate", "0.2", "--wait-for-subscribers", "1", "--clock", "none"),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=isolated_env(domain),
        )
        assert reader.stdout is not None
        ready, _, _ = select.select([reader.stdout], [], [], DEADLINE_S)
        assert ready and reader.stdout.readline().strip() == "got", "the reader got no message"
        # Its DDS threads stop too: nothing more is acknowledged, and the writer keeps it matched for the
        # liveliness lease (Fast DDS: 20 s), longer than the replay's 2.5 s and its 5 s wait.
        reader.send_signal(signal.SIGSTOP)
        started = time.monotonic()
        out, err = replay.communicate(timeout=60)
        waited = time.monotonic() - started
    finally:
        reader.send_signal(signal.SIGCONT)
        reader.kill()
        reader.wait()
        if replay is not None and replay.poll() is None:
            replay.kill()
            replay.communicate()
    assert replay.returncode == 0, out + err
    assert "not every reliable reader acknowledged" in out and "/a" in out.split("acknowledged")[-1], out
    assert waited >= 5.0, f"the replay gave up on the acknowledgements after {waited:.1f} s, not 5 s"


# -- pieces that need no DDS ----------------------------------------------------------------------


def test_replay_qos_from_offers() -> None:
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, ReliabilityPolicy

    one = replay_qos([_qos(QosReliability.BEST_EFFORT, QosDurability.TRANSIENT_LOCAL, 7)] * 2)
    assert (one.reliability, one.durability, one.history, one.depth) == (
        ReliabilityPolicy.BEST_EFFORT,
        DurabilityPolicy.TRANSIENT_LOCAL,
        HistoryPolicy.KEEP_LAST,
        7,
    )
    mixed = replay_qos(
        [
            _qos(QosReliability.RELIABLE, QosDurability.TRANSIENT_LOCAL, 10),
            _qos(QosReliability.BEST_EFFORT, QosDurability.TRANSIENT_LOCAL, 100),
        ]
    )
    assert (mixed.reliability, mixed.durability, mixed.depth) == (
        ReliabilityPolicy.BEST_EFFORT,
        DurabilityPolicy.TRANSIENT_LOCAL,
        100,
    )
    # A live recording cannot know the publishers' history (not in DDS discovery data): keep last 1000.
    live = replay_qos([_qos(QosReliability.RELIABLE, QosDurability.VOLATILE, 0)._replace(history=QosHistory.UNKNOWN)])
    assert (live.reliability, live.history, live.depth) == (ReliabilityPolicy.RELIABLE, HistoryPolicy.KEEP_LAST, 1000)
    none = replay_qos([])
    assert (none.reliability, none.durability, none.depth) == (
        ReliabilityPolicy.RELIABLE,
        DurabilityPolicy.VOLATILE,
        1000,
    )


def test_steps_group_by_stamp_clock_first() -> None:
    msgs = [
        _Msg("/joint_states", 5, b"", 1000),
        _Msg("/clock", 6, clock_bytes(1000), 1000),
        _Msg("/diagnostics_raw", 7, b"", None),  # unstamped: joins the group logged before it
        _Msg("/reference", 8, b"", 2000),  # logged before sample 1000's pressures: still sample 2000
        _Msg("/chamber_pressures", 9, b"", 1000),
        _Msg("/clock", 10, clock_bytes(0), 0),
    ]
    groups = _groups(iter(msgs))
    assert [s for s, _ in groups] == [0, 1000, 2000]
    assert [m.topic for m in groups[1][1]] == ["/clock", "/joint_states", "/diagnostics_raw", "/chamber_pressures"]
    assert stamp_of(clock_bytes(3 * 10**9 + 7)) == 3 * 10**9 + 7
    assert stamp_of(b"\x00") is None


# -- errors: ERROR: and a non-zero exit, no traceback ---------------------------------------------


def test_not_a_bag_is_an_error(tmp_path: Path) -> None:
    domain = next(_DOMAINS)
    for path in (tmp_path / "missing", tmp_path):
        run = _replay_cli(str(path), domain=domain)
        assert run.returncode == 1, run.stderr
        assert run.stderr.startswith("ERROR:") and "not a rosbag2 bag" in run.stderr, run.stderr
        assert "Traceback" not in run.stderr
    with pytest.raises(NotABagError):
        BagReplay(tmp_path)


def test_bad_options_are_errors(synthetic_bag: Path) -> None:
    domain = next(_DOMAINS)
    run = _replay_cli(str(synthetic_bag), "--topics", "/nope", domain=domain)
    assert run.returncode == 1 and run.stderr.startswith("ERROR:") and "/nope" in run.stderr, run.stderr
    assert "/a" in run.stderr  # says what the bag has
    run = _replay_cli(str(synthetic_bag), "--step-topic", "/a", "--topics", "/a", domain=domain)
    assert run.returncode == 1 and "would answer itself" in run.stderr, run.stderr
    run = _replay_cli(str(synthetic_bag), "--step-topic", "/x", "--loop", domain=domain)
    assert run.returncode == 1 and "cannot loop" in run.stderr, run.stderr
    run = _replay_cli(str(synthetic_bag), "--rate", "0", domain=domain)
    assert run.returncode == 2 and "--rate" in run.stderr, run.stderr
    run = _replay_cli(str(synthetic_bag), "--clock", "recorded", domain=domain)
    assert run.returncode == 1 and "no /clock" in run.stderr, run.stderr
    for r in (run,):
        assert "Traceback" not in r.stderr
    with pytest.raises(MissingTopicError):
        BagReplay(synthetic_bag, topics=["/nope"])
    with pytest.raises(ReplayError):
        BagReplay(synthetic_bag, rate=-1.0)


def test_nobody_subscribed_times_out_with_an_error(synthetic_bag: Path) -> None:
    run = _replay_cli(str(synthetic_bag), "--wait-for-subscribers", "1", "--wait-timeout", "0.5", domain=next(_DOMAINS))
    assert run.returncode == 1 and run.stderr.startswith("ERROR: not matched within 0.5 s"), run.stderr
    assert "Traceback" not in run.stderr


def test_unanswered_step_times_out_with_an_error(synthetic_bag: Path) -> None:
    """A publisher on the step topic that never answers: the replay stops with the sample it waited for."""
    domain = next(_DOMAINS)
    with ros_node(domain, "silent_node") as node:
        from sensor_msgs.msg import JointState

        node.create_publisher(JointState, "/answer", 10)
        run = _replay_cli(
            str(synthetic_bag), "--topics", "/a", "--step-topic", "/answer", "--step-timeout", "0.5", domain=domain
        )
    assert run.returncode == 1, run.stdout + run.stderr
    assert run.stderr.startswith("ERROR: no /answer stamped 0 ns within 0.5 s (sample 1 of 50"), run.stderr
    assert "Traceback" not in run.stderr
