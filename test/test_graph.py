"""The node graph on real DDS: lockstep equals offline, realtime closes the loop, the driver swap,
bad parameters, the watchdog and a killed node. Every graph runs on its own ROS_DOMAIN_ID."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from dds_helpers import isolated_env

from hydraulic_ftc.bag.run_reader import read_run_dir
from hydraulic_ftc.config import load_config
from hydraulic_ftc.launch import GraphLauncher, Replacement
from hydraulic_ftc.topics import RUN_TOPICS, VALVE_COMMAND

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config" / "default.yaml"
BIN = Path(sys.executable).parent
DRIVER = Path(__file__).resolve().parent / "drivers" / "simple_arm_driver.py"

# Domains 200-229 belong to this file; each graph takes its own.
_DOMAINS = iter(range(200, 230))


def _cli(*args: str, domain: int, timeout: float = 180.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(BIN / "hydraulic-ftc"), *args], capture_output=True, text=True, env=isolated_env(domain), timeout=timeout
    )


@pytest.fixture(scope="module")
def lockstep_and_offline(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    base = tmp_path_factory.mktemp("lockstep")
    domain = next(_DOMAINS)
    launched = _cli(
        "launch",
        "--config",
        str(CONFIG),
        "--mode",
        "lockstep",
        "--duration",
        "5",
        "--output",
        str(base / "graph"),
        "--domain-id",
        str(domain),
        domain=domain,
    )
    assert launched.returncode == 0, launched.stdout + launched.stderr
    simulated = _cli(
        "simulate", "--config", str(CONFIG), "--duration", "5", "--output", str(base / "offline"), domain=domain
    )
    assert simulated.returncode == 0, simulated.stdout + simulated.stderr
    return base / "graph", base / "offline"


def test_lockstep_bag_equals_the_offline_simulation(lockstep_and_offline: tuple[Path, Path]) -> None:
    graph, offline = lockstep_and_offline
    _, a = read_run_dir(graph)
    _, b = read_run_dir(offline)
    assert a.stamps_ns.shape == b.stamps_ns.shape == (5000,)
    np.testing.assert_array_equal(a.stamps_ns, b.stamps_ns)
    for field in ("state", "xhat", "ctrl", "refs", "tau"):
        np.testing.assert_allclose(getattr(a, field), getattr(b, field), rtol=0, atol=1e-9, err_msg=field)
    np.testing.assert_array_equal(a.ctrl_status, b.ctrl_status)


def test_lockstep_records_every_sample_and_converges(lockstep_and_offline: tuple[Path, Path]) -> None:
    graph, _ = lockstep_and_offline
    summary = json.loads((graph / "summary.json").read_text())
    for topic in RUN_TOPICS:  # a sample re-sent by the plant's safety net would be counted twice
        assert summary["messages"][topic.name] >= 5000, topic.name
    assert all(m["lost"] == 0 for m in summary["graph"]["messages"].values()), summary["graph"]["messages"]
    _, trace = read_run_dir(graph)
    e1 = np.abs(trace.ctrl[:, 2])
    assert e1[-100:].max() < 0.1 * e1[0].max(), "the tracking error converges"
    assert e1[-100:].max() < e1[2400:2500].max(), "and keeps shrinking"
    assert (graph / "figures" / "fig3_tracking_errors.png").stat().st_size > 0


def test_realtime_graph_runs_every_topic_at_its_rate_and_closes_the_loop(tmp_path: Path) -> None:
    # 250 Hz: the rate this 2-core machine holds with the recorder running (benchmarks/graph_timing.py
    # measures 1 kHz, which it does not hold); the test asserts the rate, not a lower bar.
    rate, duration = 250.0, 4.0
    doc = yaml.safe_load(CONFIG.read_text())
    doc["/**"]["ros__parameters"]["rate_hz"] = rate
    config = tmp_path / "rt.yaml"
    config.write_text(yaml.safe_dump(doc))
    domain = next(_DOMAINS)
    run = _cli(
        "launch",
        "--config",
        str(config),
        "--mode",
        "realtime",
        "--duration",
        str(duration),
        "--output",
        str(tmp_path / "rt"),
        "--domain-id",
        str(domain),
        domain=domain,
    )
    assert run.returncode == 0, run.stdout + run.stderr
    summary = json.loads((tmp_path / "rt" / "summary.json").read_text())
    nodes = summary["graph"]["nodes"]
    for name in ("plant_simulator", "trajectory_generator", "ftc_observer", "ftc_controller"):
        assert nodes[name]["rate_hz"] > 0.9 * rate, (name, nodes[name])
    for topic in RUN_TOPICS:
        assert summary["messages"][topic.name] > 0.9 * rate * duration, topic.name
    assert all(m["lost"] == 0 for m in summary["graph"]["messages"].values()), summary["graph"]["messages"]
    # The loop is closed: commands answer sensor samples, by stamp, and the arm follows the reference.
    _, trace = read_run_dir(tmp_path / "rt")
    answered = np.isfinite(trace.ctrl[:, 0, 0])
    assert answered.mean() > 0.9, answered.mean()
    e1 = np.abs(trace.state[:, 0:2] - trace.refs[:, 0])
    assert np.nanmax(e1[-50:]) < 0.5 * np.nanmax(e1[:50]), "the tracking error shrinks"


def test_driver_swap_runs_observer_controller_and_trajectory_unchanged(tmp_path: Path) -> None:
    cfg = load_config(CONFIG)
    domain = next(_DOMAINS)
    driver = Replacement([sys.executable, str(DRIVER), "--params", str(CONFIG)], node_name="arm_driver")
    launcher = GraphLauncher(
        cfg, CONFIG, "realtime", 3.0, tmp_path, domain, replacements={"plant_simulator": driver}, log=lambda _: None
    )
    result = launcher.run()
    assert result.failed is None
    counts = result.counts
    assert counts["/joint_states"] > 1000 and counts["/observer/joint_states"] > 1000, counts
    assert counts[VALVE_COMMAND.name] > 1000, counts
    assert "arm_driver: loop" in result.diagnostics
    # The controller answers the driver's samples by their stamps, with finite commands, and the
    # driver saw them in time (its valve status is "commanded", not the command timeout).
    q = read_joint_states_by_stamp(tmp_path / "bag", "/joint_states", "position")
    qhat = read_joint_states_by_stamp(tmp_path / "bag", "/observer/joint_states", "velocity")
    u = read_joint_states_by_stamp(tmp_path / "bag", VALVE_COMMAND.name, "position")
    # An unmanaged driver publishes from its start; the others join once activated.
    running = [s for s in q if s >= min(qhat)]
    assert len(running) > 1000
    assert len(set(running) & set(qhat)) > 0.5 * len(running)
    assert len(set(running) & set(u)) > 0.5 * len(running)
    assert all(np.all(np.isfinite(v)) for v in (*u.values(), *qhat.values()))
    assert result.diagnostics["arm_driver: valve"]["message"] == "commanded"


@pytest.mark.parametrize(
    ("node", "section", "key", "value", "name"),
    [
        ("ftc_controller", "ftc_controller", "alpha", 1.5, "ftc_controller.alpha"),
        ("ftc_observer", "ftc_observer", "sigma", 0.4, "ftc_observer.sigma"),
        ("plant_simulator", "/**", "rate_hz", -5.0, "rate_hz"),
        ("ftc_controller", "ftc_controller", "gains", [4.0, 1.0, 1.0], "ftc_controller.gains"),
        ("trajectory_generator", "trajectory_generator", "kind", "circle", "trajectory_generator.kind"),
        ("plant_simulator", "plant_simulator", "initial_positions", [1.3, 2.7, 0.0], "initial_positions"),
    ],
)
def test_bad_parameter_is_refused_at_start_up_with_its_name(
    tmp_path: Path, node: str, section: str, key: str, value: object, name: str
) -> None:
    doc = yaml.safe_load(CONFIG.read_text())
    doc[section]["ros__parameters"][key] = value
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(doc))
    proc = subprocess.run(
        [str(BIN / node), "--ros-args", "--params-file", str(bad)],
        capture_output=True,
        text=True,
        env=isolated_env(next(_DOMAINS)),
        timeout=60,
    )
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert proc.stderr.startswith("ERROR: parameter") and name in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr


def test_bad_config_is_refused_by_the_launcher(tmp_path: Path) -> None:
    doc = yaml.safe_load(CONFIG.read_text())
    doc["ftc_controller"]["ros__parameters"]["alpha"] = 0.0
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(doc))
    domain = next(_DOMAINS)
    run = _cli("launch", "--config", str(bad), "--duration", "1", "--output", str(tmp_path / "o"), domain=domain)
    assert run.returncode == 2
    assert "ftc_controller.alpha" in run.stderr


def test_watchdog_gives_the_safe_output_and_recovers(tmp_path: Path) -> None:
    cfg = load_config(CONFIG)
    domain = next(_DOMAINS)
    driver = Replacement(
        [sys.executable, str(DRIVER), "--params", str(CONFIG), "--pause-at", "1.5", "--pause-for", "0.3"],
        node_name="arm_driver",
    )
    launcher = GraphLauncher(
        cfg, CONFIG, "realtime", 3.0, tmp_path, domain, replacements={"plant_simulator": driver}, log=lambda _: None
    )
    result = launcher.run()
    assert result.failed is None
    commands = read_joint_states_by_stamp(tmp_path / "bag", VALVE_COMMAND.name, "position")
    sensors = np.array(sorted(read_joint_states_by_stamp(tmp_path / "bag", "/joint_states", "position")))
    # The pause comes after the loop has closed (timed from the driver's first command), so look for
    # it there: before that, an unmanaged driver may stall while the other nodes start up.
    sensors = sensors[sensors >= min(commands)]
    gap = int(np.argmax(np.diff(sensors)))
    pause = (sensors[gap], sensors[gap + 1])
    assert 0.25 < (pause[1] - pause[0]) * 1e-9 < 0.5, "the driver paused its sensor stream for 0.3 s"
    # During the pause the controller's deadline loop sends the safe output, stamped with its own time.
    during = [s for s in commands if pause[0] < s < pause[1]]
    assert len(during) >= 100, len(during)
    assert all(np.all(commands[s] == 0.0) for s in during)
    # and it recovered: after the pause, commands answer sensor samples again
    after = set(sensors[sensors > pause[1]]) & set(commands)
    assert len(after) > 100
    law = result.diagnostics["ftc_controller: law"]
    assert law["level"] != "STALE" and "stale" not in law["message"], law
    assert int(result.diagnostics["ftc_controller: law"]["watchdog_trips"]) >= 1


def _wait_for_message(domain: int, topic: str, timeout: float) -> bool:
    """True once a message arrives on ``topic`` in ``domain``: the graph is really running."""
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain)
    try:
        node = rclpy.create_node("test_probe", context=context)
        got: list[bool] = []
        node.create_subscription(
            JointState,
            topic,
            lambda _: got.append(True),
            QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT),
        )
        executor = rclpy.executors.SingleThreadedExecutor(context=context)
        executor.add_node(node)
        deadline = time.monotonic() + timeout
        while not got and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
        node.destroy_node()
        return bool(got)
    finally:
        rclpy.try_shutdown(context=context)


@pytest.mark.parametrize("victim_name", ["ftc_observer", "bag_recorder"])
def test_a_killed_node_is_reported_and_the_launcher_exits_non_zero(tmp_path: Path, victim_name: str) -> None:
    domain = next(_DOMAINS)
    proc = subprocess.Popen(
        [
            str(BIN / "hydraulic-ftc"),
            "launch",
            "--config",
            str(CONFIG),
            "--duration",
            "60",
            "--output",
            str(tmp_path / "k"),
            "--domain-id",
            str(domain),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=isolated_env(domain),
    )
    try:
        assert _wait_for_message(domain, "/observer/joint_states", 90.0), "the graph did not come up"
        # this launcher's observer, not any other on the machine
        found = subprocess.run(["pgrep", "-P", str(proc.pid), "-f", victim_name], capture_output=True, text=True)
        victim = found.stdout.split()[0]
        # Once the recorder has a second of the run (it flushes every 0.5 s), so that its kill leaves something.
        assert _wait_for_recorded(domain, "/joint_states", 1000, 60.0), "the recorder did not record the run"
        os.kill(int(victim), signal.SIGKILL)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, stdout + stderr
    assert f"node '{victim_name}' exited" in stderr, stderr
    bag = tmp_path / "k" / "bag"
    assert (bag / "metadata.yaml").exists(), "what was recorded must be kept"
    assert (tmp_path / "k" / "logs" / "plant_simulator.log").exists()
    summary = json.loads((tmp_path / "k" / "summary.json").read_text())
    counts = _counts_read_by_mcap(bag / "bag_0.mcap")
    assert counts == {t: n for t, n in summary["messages"].items() if n}, "the summary counts what is in the bag"
    assert counts["/joint_states"] > 100, counts
    if victim_name == "bag_recorder":
        assert (bag / "bag_0.mcap.orig").exists(), "the killed recorder's bag was recovered"
        assert "recovered" in summary["bag_note"], summary["bag_note"]
        assert "recovered" in stdout, stdout
    else:
        assert summary["bag_note"] == "", "the recorder finalised the bag itself"


def test_a_killed_launcher_takes_its_nodes_down_and_the_bag_is_finalised(tmp_path: Path) -> None:
    domain = next(_DOMAINS)
    proc = subprocess.Popen(
        [
            *(str(BIN / "hydraulic-ftc"), "launch", "--config", str(CONFIG), "--duration", "60"),
            *("--output", str(tmp_path / "k"), "--domain-id", str(domain)),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=isolated_env(domain),
    )
    children: list[int] = []
    try:
        assert _wait_for_message(domain, "/observer/joint_states", 90.0), "the graph did not come up"
        found = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True)
        children = [int(p) for p in found.stdout.split()]
        assert len(children) == 5, f"four nodes and the recorder, not {found.stdout}"
        assert _wait_for_recorded(domain, "/joint_states", 1000, 60.0), "the recorder did not record the run"
        proc.kill()
        proc.wait()
        deadline = time.monotonic() + 30.0
        while alive := [p for p in children if Path(f"/proc/{p}").exists() and _state(p) != "Z"]:
            assert time.monotonic() < deadline, f"processes {alive} outlived their launcher"
            time.sleep(0.05)
    finally:
        if proc.poll() is None:
            proc.kill()
        for pid in children:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
    bag = tmp_path / "k" / "bag"
    assert (bag / "metadata.yaml").exists(), "the recorder finalised the bag on its parent's death"
    assert _counts_read_by_mcap(bag / "bag_0.mcap")["/joint_states"] > 100


def _wait_for_recorded(domain: int, topic: str, count: int, timeout: float) -> bool:
    """True once the recorder's counts status on /diagnostics says it has written ``count`` messages of ``topic``."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray

    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain)
    try:
        node = rclpy.create_node("test_recorded_probe", context=context)
        seen: list[int] = [0]

        def on_status(msg: DiagnosticArray) -> None:
            for status in msg.status:
                if status.name == "bag_recorder: counts":
                    for kv in status.values:
                        if kv.key == f"received {topic}":
                            seen[0] = max(seen[0], int(kv.value))

        node.create_subscription(DiagnosticArray, "/diagnostics", on_status, 100)
        executor = rclpy.executors.SingleThreadedExecutor(context=context)
        executor.add_node(node)
        deadline = time.monotonic() + timeout
        while seen[0] < count and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
        node.destroy_node()
        return seen[0] >= count
    finally:
        rclpy.try_shutdown(context=context)


def _state(pid: int) -> str:
    """The process state letter from /proc (Z: a zombie, exited but not reaped)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return "gone"


def _counts_read_by_mcap(path: Path) -> dict[str, int]:
    """Messages per topic, every chunk CRC-checked, read with the mcap library (not our reader)."""
    from mcap.reader import make_reader

    counts: dict[str, int] = {}
    with path.open("rb") as f:
        for _, channel, _ in make_reader(f, validate_crcs=True).iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    return counts


def read_joint_states_by_stamp(bag: Path, topic: str, field: str) -> dict[int, np.ndarray]:
    """``stamp [ns] -> field`` of every JointState on ``topic``, read with rosbags (not our reader)."""
    from rosbags.highlevel import AnyReader

    out: dict[int, np.ndarray] = {}
    with AnyReader([bag]) as reader:
        connections = [c for c in reader.connections if c.topic == topic]
        for conn, _, raw in reader.messages(connections=connections):
            msg = reader.deserialize(raw, conn.msgtype)
            out[msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec] = np.asarray(getattr(msg, field))
    return out


def test_namespace_and_remapping_apply_to_the_graph_topics() -> None:
    """``__ns`` moves a node's topics, ``-r`` renames one; /diagnostics stays global."""
    import rclpy

    domain = next(_DOMAINS)
    proc = subprocess.Popen(
        [
            str(BIN / "plant_simulator"),
            "--ros-args",
            "--params-file",
            str(CONFIG),
            "-r",
            "__ns:=/arm1",
            "-r",
            "chamber_pressures:=pressures",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=isolated_env(domain),
    )
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain)
    try:
        node = rclpy.create_node("test_probe", context=context)
        expected = {
            "/arm1/joint_states",
            "/arm1/pressures",
            "/arm1/plant/ground_truth",
            "/arm1/valve_command",
            "/diagnostics",
        }
        deadline = time.monotonic() + 60
        seen: set[str] = set()
        while not expected <= seen and time.monotonic() < deadline:
            time.sleep(0.1)
            seen = {name for name, _ in node.get_topic_names_and_types()}
        assert expected <= seen, seen
        assert "/joint_states" not in seen and "/arm1/chamber_pressures" not in seen
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=20)
    assert proc.returncode == 0
