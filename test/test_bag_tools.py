"""The bag tools: ``hydraulic-ftc bag info | plot | export | evaluate``.

One 3 s offline run (``simulate``) is made once per session; the other bags are
written here with rosbags' Writer: one with a missing sample and a jump in the
MCAP sequence numbers, one re-timed onto a wall clock with ``/diagnostics`` (a
stand-in for a realtime recording), one without ``/reference``. Commands run
as subprocesses of ``.venv/bin/hydraulic-ftc`` where the exit code, the
``ERROR:`` line and the absence of a traceback are the point, in process
otherwise.
"""

from __future__ import annotations

import csv
import shutil
import struct
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.rosbag2.storage_mcap import McapWriter
from rosbags.typesys import Stores, get_typestore

from hydraulic_ftc import topics
from hydraulic_ftc.bag.run_reader import read_topics, trace_from_topics
from hydraulic_ftc.config import load_config
from hydraulic_ftc.figures import FIGURE_FILES
from hydraulic_ftc.metrics import summarize
from hydraulic_ftc.tools import BAG_COMMANDS, bag_evaluate, bag_info, bag_plot
from hydraulic_ftc.tools.common import read_metadata, scan_bag

CLI = Path(sys.executable).with_name("hydraulic-ftc")
DURATION_S = 3.0
SAMPLES = 3000
TS = get_typestore(Stores.ROS2_JAZZY)


def run_cli(*args: str | Path, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(CLI), *map(str, args)], capture_output=True, text=True, timeout=timeout, check=False)


@pytest.fixture(scope="session")
def run_dir(tmp_path_factory: pytest.TempPathFactory, default_config_path: Path) -> Path:
    """A 3 s offline run directory (params.yaml, bag/, figures/, summary.json)."""
    out = tmp_path_factory.mktemp("bag_tools") / "run"
    done = run_cli("simulate", "--config", default_config_path, "--duration", DURATION_S, "--output", out, timeout=120)
    assert done.returncode == 0, done.stderr
    return out


# -- writing test bags -----------------------------------------------------------


class _SequencedMcap(McapWriter):
    """rosbags' MCAP writer that puts ``next_sequence`` into each message record's sequence field."""

    next_sequence: ClassVar[list[int]] = []

    def write(self, connection, timestamp, data):  # type: ignore[no-untyped-def]
        super().write(connection, timestamp, data)
        if self.next_sequence:
            _, offset = self.chunk.msgs[connection.id][-1]
            # Record: opcode (1), length (8), channel id (2), then the uint32 sequence.
            self.chunk.bio.getbuffer()[offset + 11 : offset + 15] = struct.pack("<I", self.next_sequence.pop(0))


class _SequencedWriter(Writer):
    STORAGE_PLUGINS: ClassVar = {**Writer.STORAGE_PLUGINS, StoragePlugin.MCAP: _SequencedMcap}


def _joint_state(stamp_ns: int, names: list[str], position: list[float]) -> bytes:
    msg = TS.types[topics.JOINT_STATE](
        header=TS.types["std_msgs/msg/Header"](
            stamp=TS.types["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9),
            frame_id="",
        ),
        name=names,
        position=np.array(position, dtype=np.float64),
        velocity=np.empty(0),
        effort=np.empty(0),
    )
    return bytes(TS.serialize_cdr(msg, topics.JOINT_STATE))


def _diagnostics(stamp_ns: int, loops: dict[str, dict[str, str]]) -> bytes:
    t = TS.types
    msg = t["diagnostic_msgs/msg/DiagnosticArray"](
        header=t["std_msgs/msg/Header"](
            stamp=t["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9), frame_id=""
        ),
        status=[
            t["diagnostic_msgs/msg/DiagnosticStatus"](
                level=0,
                name=f"{node}: loop",
                message="ok",
                hardware_id=node,
                values=[t["diagnostic_msgs/msg/KeyValue"](key=k, value=v) for k, v in values.items()],
            )
            for node, values in loops.items()
        ],
    )
    return bytes(TS.serialize_cdr(msg, "diagnostic_msgs/msg/DiagnosticArray"))


@pytest.fixture(scope="session")
def gap_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """/joint_states at 1 kHz for 100 samples without samples 40 and 70-72; sequence numbers skip 2 after 20."""
    path = tmp_path_factory.mktemp("gap") / "bag"
    kept = [k for k in range(100) if k != 40 and not 70 <= k <= 72]
    # One publisher that sent every sample: the sequence jumps where samples are missing, plus two lost at 20.
    _SequencedMcap.next_sequence = [k + 1 + (2 if k > 20 else 0) for k in kept]
    writer = _SequencedWriter(path, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    conn = writer.add_connection(topics.JOINT_STATES.name, topics.JOINT_STATE, typestore=TS)
    writer.set_custom_data("hydraulic_ftc.period_ns", "1000000")
    for k in kept:
        writer.write(conn, k * 1_000_000, _joint_state(k * 1_000_000, ["joint1", "joint2"], [0.1 * k, 0.2]))
    writer.close()
    _SequencedMcap.next_sequence = []
    return path


def rewrite_bag(
    src: Path,
    dst: Path,
    retime: Callable[[str, int, int], tuple[int, int]] = lambda topic, stamp, log: (stamp, log),
    drop: tuple[str, ...] = (),
    extra: tuple[tuple[str, str, int, bytes], ...] = (),
    custom: bool = True,
) -> Path:
    """Copy a bag without the topics ``drop``, each message's (stamp, log time) changed by ``retime``.

    The header stamp is rewritten in place in the CDR bytes (bytes 4-11 of a
    little-endian message). ``extra`` adds messages (topic, type, log time, payload).
    ``custom``: keep the bag's custom_data (hydraulic_ftc.period_ns).
    """
    writer = Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    out = []
    with Reader(src) as reader:
        conns = {
            c.id: writer.add_connection(c.topic, c.msgtype, typestore=TS)
            for c in reader.connections
            if c.topic not in drop
        }
        for topic, msgtype, log, payload in extra:
            out.append((log, writer.add_connection(topic, msgtype, typestore=TS), payload))
        if custom:
            for k, v in (read_metadata(src).get("custom_data") or {}).items():
                writer.set_custom_data(k, v)
        for c, log, data in reader.messages():
            if c.id not in conns:
                continue
            sec, nsec = struct.unpack_from("<iI", data, 4)
            stamp, new_log = retime(c.topic, sec * 10**9 + nsec, log)
            data = bytearray(data)
            struct.pack_into("<iI", data, 4, stamp // 10**9, stamp % 10**9)
            out.append((new_log, conns[c.id], bytes(data)))
    for log, conn, data in sorted(out, key=lambda m: m[0]):
        writer.write(conn, log, data)
    writer.close()
    return dst


WALL_NS = 1_800_000_000 * 10**9


@pytest.fixture(scope="session")
def realtime_bag(run_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The offline run on a wall clock: jittered periods, commands logged 300-800 us after their sample."""
    rng = np.random.default_rng(7)
    jitter = rng.integers(-50_000, 50_000, SAMPLES + 10)
    delay = rng.integers(300_000, 800_000, SAMPLES + 10)

    def retime(topic: str, stamp: int, log: int) -> tuple[int, int] | None:
        k = stamp // 1_000_000
        new = WALL_NS + stamp + int(jitter[k])
        late = int(delay[k]) if topic in (topics.VALVE_COMMAND.name, topics.OBSERVER_STATES.name) else 20_000
        return new, new + late

    loops = {
        "plant_simulator": {"rate_hz": "999.8", "compute_us_p50": "40", "compute_us_p99": "90"},
        "ftc_controller": {
            "rate_hz": "999.7",
            "compute_us_p99": "120",
            "latency_us_p50": "500",
            "latency_us_p99": "790",
        },
    }
    diag = ("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray", WALL_NS + 2 * 10**9, _diagnostics(WALL_NS, loops))
    return rewrite_bag(run_dir / "bag", tmp_path_factory.mktemp("rt") / "bag", retime, extra=(diag,), custom=False)


# -- registration ------------------------------------------------------------------


def test_commands_are_registered() -> None:
    for name in ("bag_info", "bag_plot", "bag_export", "bag_evaluate"):
        assert name in BAG_COMMANDS


# -- info ----------------------------------------------------------------------------


def test_info_lists_every_topic_with_its_count_and_no_gaps(run_dir: Path) -> None:
    done = run_cli("bag", "info", run_dir)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    for t in topics.RUN_TOPICS:
        row = [line for line in lines if line.split() and line.split()[0] == t.name]
        assert len(row) == 1, f"{t.name} not in\n{done.stdout}"
        cells = row[0].split()
        assert cells[1] == "sensor_msgs/JointState"
        assert cells[2] == str(SAMPLES)
        assert cells[4:6] == ["0", "0"], row  # stamp gaps, missing samples
    assert "no gaps" in done.stdout
    assert "custom_data hydraulic_ftc.period_ns" in done.stdout

    scan = scan_bag(run_dir / "bag")
    stats = [bag_info.topic_stats(ts, 1_000_000) for ts in scan.topics.values()]
    assert {s.name for s in stats} == {t.name for t in topics.RUN_TOPICS}
    assert all(s.count == SAMPLES and s.gaps == 0 and s.missing == 0 and s.seq_gaps is None for s in stats)
    assert all(abs(s.rate_hz - 1000.0) < 1e-6 for s in stats)


def test_info_reports_stamp_gaps_and_sequence_drops(gap_bag: Path) -> None:
    scan = scan_bag(gap_bag)
    (s,) = [bag_info.topic_stats(ts, 1_000_000) for ts in scan.topics.values()]
    assert (s.count, s.gaps, s.missing) == (96, 2, 4)
    assert s.max_gap_ms == pytest.approx(4.0)
    assert (s.seq_gaps, s.seq_lost) == (3, 6)  # the 4 missing samples and 2 lost after sample 20

    done = run_cli("bag", "info", gap_bag)
    assert done.returncode == 0, done.stderr
    (row,) = [line.split() for line in done.stdout.splitlines() if line.split()[:1] == ["/joint_states"]]
    assert row[2] == "96" and row[4:6] == ["2", "4"] and row[7:9] == ["3", "6"], row
    assert "gaps or drops on 1 topics: /joint_states" in done.stdout


def test_info_without_period_in_the_bag_uses_the_median_stamp_step(gap_bag: Path, tmp_path: Path) -> None:
    bag = rewrite_bag(gap_bag, tmp_path / "bag", custom=False)
    scan = scan_bag(bag)
    period = bag_info.bag_period(scan, None)
    assert period[0] is None
    (s,) = [bag_info.topic_stats(ts, period[0]) for ts in scan.topics.values()]
    assert (s.period_ns, s.own_period, s.gaps, s.missing) == (1_000_000, True, 2, 4)


def test_scan_by_the_mcap_indexes_equals_the_mcap_record_iterator(
    run_dir: Path, gap_bag: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from hydraulic_ftc.tools import common

    indexed = common._scan_indexed
    taken: list[bool] = []

    def spy(*args: object) -> dict | None:
        out = indexed(*args)
        taken.append(out is not None)
        return out

    for bag in (run_dir / "bag", gap_bag):
        with monkeypatch.context() as m:
            m.setattr(common, "_scan_indexed", spy)
            fast = scan_bag(bag)
        assert taken and all(taken), f"{bag}: the scan fell back from the MCAP indexes"
        taken.clear()
        with monkeypatch.context() as m:
            m.setattr(common, "_scan_indexed", lambda *args: None)
            slow = scan_bag(bag)
        assert fast.topics.keys() == slow.topics.keys()
        for name, a in fast.topics.items():
            b = slow.topics[name]
            for field in ("log_ns", "sequence", "stamps_ns"):
                np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=f"{bag} {name} {field}")


# -- export ----------------------------------------------------------------------------


def _read_csv(path: Path) -> tuple[list[str], list[str], list[list[str]]]:
    with path.open() as f:
        rows = list(csv.reader(f))
    comments = [r for r in rows if r and r[0].startswith("#")]
    body = [r for r in rows if r and not r[0].startswith("#")]
    labels = next(r for r in comments if r[0] == "# label")
    return body[0], labels, body[1:]


def test_export_matches_an_independent_decode(run_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "run.csv"
    done = run_cli("bag", "export", run_dir, "-o", out)
    assert done.returncode == 0, done.stderr
    header, labels, rows = _read_csv(out)
    assert header[:2] == ["stamp_ns", "t_s"]
    assert len(rows) == SAMPLES
    column = {name: i for i, name in enumerate(header)}
    stamps = [int(r[0]) for r in rows]
    assert stamps == sorted(stamps) and stamps[0] == 0 and stamps[-1] == (SAMPLES - 1) * 1_000_000
    assert float(rows[1][1]) == 0.001

    expected_columns = 0
    with AnyReader([run_dir / "bag"], default_typestore=TS) as reader:
        for conn in reader.connections:
            got = {}
            for c, _, raw in reader.messages(connections=[conn]):
                msg = reader.deserialize(raw, c.msgtype)
                got[msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec] = msg
            assert len(got) == SAMPLES
            first = next(iter(got.values()))
            for fieldname in ("position", "velocity", "effort"):
                for i in range(len(getattr(first, fieldname))):
                    name = f"{conn.topic}/{fieldname}[{i}]"
                    assert name in column, name
                    j = column[name]
                    assert labels[j] == first.name[i]
                    values = np.array([float(r[j]) for r in rows])
                    want = np.array([getattr(got[s], fieldname)[i] for s in stamps])
                    np.testing.assert_array_equal(values, want, err_msg=name)  # exact: repr round-trips
                    expected_columns += 1
    assert len(header) == 2 + expected_columns == 42


def test_export_of_chosen_topics_is_an_outer_join(gap_bag: Path, run_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "gap.csv"
    done = run_cli("bag", "export", gap_bag, "--topics", "/joint_states", "-o", out)
    assert done.returncode == 0, done.stderr
    header, _, rows = _read_csv(out)
    assert header == ["stamp_ns", "t_s", "/joint_states/position[0]", "/joint_states/position[1]"]
    assert len(rows) == 96 and "40000000" not in [r[0] for r in rows]

    # Two topics with different stamps: every stamp of either gets a row, with empty cells where one has none.
    both = rewrite_bag(
        run_dir / "bag",
        tmp_path / "shifted",
        lambda topic, stamp, log: (stamp + 500_000, log) if topic == topics.VALVE_COMMAND.name else (stamp, log),
    )
    done = run_cli("bag", "export", both, "--topics", "/joint_states", "/valve_command", "-o", out)
    assert done.returncode == 0, done.stderr
    header, _, rows = _read_csv(out)
    assert len(rows) == 2 * SAMPLES
    assert rows[0][2] != "" and rows[0][4] == "" and rows[1][2] == "" and rows[1][4] != ""


# -- plot ------------------------------------------------------------------------------


def _is_png(path: Path) -> bool:
    return path.is_file() and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 10_000


def test_plot_writes_the_five_figures_and_skips_timing_for_an_offline_bag(run_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "figs"
    done = run_cli("bag", "plot", run_dir, "-o", out)
    assert done.returncode == 0, done.stderr
    assert all(_is_png(out / name) for name in FIGURE_FILES)
    assert "timing plots skipped: offline bag" in done.stdout
    assert not any((out / name).exists() for name in (*bag_plot.TIMING_FILES, bag_plot.NODES_FILE))


def test_plot_of_a_realtime_bag_adds_timing_histograms(realtime_bag: Path, default_config_path: Path) -> None:
    decoded = read_topics(realtime_bag)
    timing = bag_plot.stamp_timing(decoded)
    assert timing.skipped is None
    assert timing.periods_ms.size == SAMPLES - 1
    assert 0.9 < timing.periods_ms.min() and timing.periods_ms.max() < 1.1
    assert 300.0 <= timing.command_us.min() and timing.command_us.max() < 800.0

    out = realtime_bag.parent / "figs"
    done = run_cli("bag", "plot", realtime_bag, "--config", default_config_path, "-o", out)
    assert done.returncode == 0, done.stderr
    names = (*FIGURE_FILES, *bag_plot.TIMING_FILES, bag_plot.NODES_FILE)
    assert all(_is_png(out / name) for name in names), done.stdout
    assert "skipped" not in done.stdout


# -- evaluate --------------------------------------------------------------------------


def test_evaluate_reproduces_the_recorded_estimates_and_commands_exactly(run_dir: Path) -> None:
    cfg = load_config(run_dir / "params.yaml")
    decoded = read_topics(run_dir / "bag")
    recorded = trace_from_topics(decoded, cfg)
    result = bag_evaluate.rerun(bag_evaluate.measurements(decoded, cfg), cfg)
    assert np.array_equal(result.xhat, recorded.xhat)
    assert np.array_equal(result.ctrl, recorded.ctrl)
    assert np.array_equal(result.ctrl_status, recorded.ctrl_status)
    assert bag_evaluate.deviation(recorded, result).exact

    done = run_cli("bag", "evaluate", run_dir)
    assert done.returncode == 0, done.stderr
    assert "identical" in done.stdout and "open loop" in done.stdout


def test_evaluate_with_another_alpha_changes_the_metrics(run_dir: Path) -> None:
    cfg = load_config(run_dir / "params.yaml")
    new = bag_evaluate.overridden_config(cfg, bag_evaluate.parse_overrides(["ftc_controller.alpha=1.0"]))
    assert new.controller.gains.a3 == 1.0 and new.observer == cfg.observer
    decoded = read_topics(run_dir / "bag")
    recorded = trace_from_topics(decoded, cfg)
    result = bag_evaluate.rerun(bag_evaluate.measurements(decoded, cfg), new)
    before = summarize(recorded, cfg)
    after = summarize(bag_evaluate.rerun_trace(recorded, result), new)
    changed = [name for name, a, b in bag_evaluate.metric_rows(before, after) if a != b]
    assert "joints.joint1.spool.xs_req_max_abs_m" in changed
    # Open loop: the plant's own quantities stay the recording's.
    assert "joints.joint1.steady_window.e1_rms_rad" not in changed

    done = run_cli(
        "bag", "evaluate", run_dir, "--set", "ftc_controller.alpha=1.0", "--set", "ftc_observer.gains=[2.0,6.0]"
    )
    assert done.returncode == 0, done.stderr
    assert "identical" not in done.stdout and "ftc_controller.alpha=1.0" in done.stdout
    row = next(line for line in done.stdout.splitlines() if "joint1.spool.xs_req_max_abs_m" in line).split()
    assert row[1] != row[2]


@pytest.mark.parametrize(
    ("setting", "named"),
    [
        ("ftc_controller.alpha=1", "ftc_controller.alpha"),  # an integer for a double, as rclpy refuses it
        ("ftc_controller.alpha=1.5", "ftc_controller.alpha"),
        ("ftc_observer.gains=[2.0]", "ftc_observer.gains"),
        ("ftc_controller.no_such=1.0", "ftc_controller.no_such"),
        ("plant_simulator.substeps=2", "plant_simulator.substeps"),
    ],
)
def test_evaluate_refuses_bad_overrides_naming_the_parameter(run_dir: Path, setting: str, named: str) -> None:
    cfg = load_config(run_dir / "params.yaml")
    with pytest.raises(Exception) as info:
        bag_evaluate.overridden_config(cfg, bag_evaluate.parse_overrides([setting]))
    assert type(info.value).__name__ == "ParameterError"
    assert named in str(info.value)


# -- errors ------------------------------------------------------------------------------


@pytest.fixture(scope="session")
def broken(run_dir: Path, realtime_bag: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Bags that are not bags, or not whole ones."""
    base = tmp_path_factory.mktemp("broken")
    no_meta = base / "no_metadata"
    shutil.copytree(run_dir / "bag", no_meta)
    (no_meta / "metadata.yaml").unlink()
    truncated = base / "truncated"
    shutil.copytree(run_dir / "bag", truncated)
    mcap = next(truncated.glob("*.mcap"))
    with mcap.open("r+b") as f:
        f.truncate(mcap.stat().st_size // 2)
    corrupt = base / "corrupt"
    shutil.copytree(run_dir / "bag", corrupt)
    mcap = next(corrupt.glob("*.mcap"))
    data = bytearray(mcap.read_bytes())
    data[len(data) // 3 : len(data) // 3 + 64] = b"\xff" * 64
    mcap.write_bytes(bytes(data))
    no_reference = rewrite_bag(run_dir / "bag", base / "no_reference", drop=(topics.REFERENCE.name,))
    (base / "empty").mkdir()
    return {
        "not a bag": base / "empty",
        "no metadata.yaml": no_meta,
        "truncated": truncated,
        "corrupt": corrupt,
        "missing topic": no_reference,
        "bag dir without --config": run_dir / "bag",
    }


# Every case through at least two commands, every command through several cases; a truncated bag through all.
CASES = [
    ("not a bag", ("info", "export"), "is not a rosbag2 bag directory"),
    ("no metadata.yaml", ("plot", "evaluate"), "no metadata.yaml"),
    ("truncated", ("info", "plot", "export", "evaluate"), "truncated or corrupt"),
    ("corrupt", ("info", "export"), "corrupt"),
    ("missing topic", ("plot", "evaluate"), "has no topic /reference"),
    ("bag dir without --config", ("plot", "evaluate"), "--config FILE"),
]


def test_every_error_exits_nonzero_with_a_message_and_no_traceback(
    broken: dict[str, Path], default_config_path: Path, tmp_path: Path
) -> None:
    jobs = []
    for case, commands, expected in CASES:
        for command in commands:
            args = ["bag", command, str(broken[case])]
            if command == "export":
                args += ["-o", str(tmp_path / f"{case}.csv")]
            if command in ("plot", "evaluate") and case != "bag dir without --config":
                args += ["--config", str(default_config_path)]
            jobs.append((case, command, expected, args))
    failures = []
    # Two at a time: the start-up of the CLI (numba, rosbags) is most of each run's cost, on two cores.
    for i in range(0, len(jobs), 2):
        running = [
            (job, subprocess.Popen([str(CLI), *job[3]], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
            for job in jobs[i : i + 2]
        ]
        for (case, command, expected, _), proc in running:
            out, err = proc.communicate(timeout=60)
            if proc.returncode == 0 or "ERROR:" not in err or expected not in err or "Traceback" in out + err:
                failures.append(f"{command} on {case}: exit {proc.returncode}\n{err}")
    assert not failures, "\n".join(failures)
    assert not list(tmp_path.glob("*.csv"))


def test_missing_topic_in_export(run_dir: Path, tmp_path: Path) -> None:
    done = run_cli("bag", "export", run_dir, "--topics", "/nope", "-o", tmp_path / "x.csv")
    assert done.returncode == 1 and "ERROR:" in done.stderr and "has no topic /nope" in done.stderr
    assert "Traceback" not in done.stderr
