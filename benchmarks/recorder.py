"""Benchmark: how many JointState messages per second the live recorder takes with zero loss.

Synthetic traffic: PROCESSES publisher processes, each with TOPICS_PER_PROCESS
topics, publish pre-serialized ``sensor_msgs/JointState`` messages (two joints,
position, velocity and effort: the size of the graph's ground truth) with the
graph's sensor QoS (reliable, volatile, keep last 1000), paced by absolute
monotonic deadlines every millisecond. The recorder runs in its own process:
the ``bag_recorder`` node (``hydraulic_ftc.nodes.bag_recorder``, what the
launcher uses: its entry point ``.venv/bin/bag_recorder``, or ``python -m`` of
the module while the entry point is not installed), else (``--recorder class``,
or no such module) :class:`hydraulic_ftc.bag.recorder.BagRecorder` on a node
spun by rclpy's ``EventsExecutor``; the results say which.

For each total rate (increasing) it runs DURATION seconds and reports:

- messages sent and recorded per topic (read back from the bag's metadata), and
  so the loss; every sample carries a unique stamp;
- the rate the publishers achieved (a step counts only if they offered >= 98 %
  of the rate asked: an overloaded machine would otherwise "hold" a lower rate);
- the recorder's CPU: % of one core over the steady part of the run (sampled
  from /proc every 0.5 s) and us per message; the publishers' and the machine's CPU;
- MB/s: message payload recorded, and the .mcap file's growth;
- the load of other processes: the machine may be shared, so before each rate
  the benchmark waits (up to 15 s) for other processes to use < 0.3 cores, and
  reports what else ran during the rate; a rate that lost messages while other
  processes used more than that is run once more (``--retries``), and counts as
  held if an attempt held.

It stops at the first rate with a loss. The highest total rate held with zero loss
is the result, against the goal of 5 000 messages/s. Results go to
``benchmarks/results/recorder.json``.

Run: .venv/bin/python benchmarks/recorder.py [--duration 30] [--rates 2000 5000 ...] [--domain-id 100]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
RESULTS = ROOT / "benchmarks" / "results" / "recorder.json"
TICKS = os.sysconf("SC_CLK_TCK")
GOAL = 5000
DEFAULT_RATES = (2000, 5000, 8000, 12000, 16000, 24000, 32000, 40000)
TICK_S = 1e-3  # publisher pacing period [s]
STEADY_MARGIN_S = 2.0  # CPU rates leave out this much at both ends of the run [s]


# -- the publisher process ----------------------------------------------------------------------


def publisher_main(topics: list[str], rate_per_topic: float, duration: float) -> int:
    """Publish ``rate_per_topic`` messages/s on each topic for ``duration`` s after "go" on stdin.

    Prints ``ready`` once every publisher has matched a subscription, then a JSON
    report after the run (and after its reliable samples were acknowledged), then
    waits for stdin to close, so that unacknowledged samples stay available.
    """
    import rclpy
    from rclpy.duration import Duration
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState

    rclpy.init()
    node = rclpy.create_node(f"bench_publisher_{os.getpid()}")
    qos = QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=1000,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.VOLATILE,
    )
    pubs = [node.create_publisher(JointState, t, qos) for t in topics]
    template = JointState()
    template.name = ["joint1", "joint2"]
    template.position = [1.25, 2.75]
    template.velocity = [0.01, -0.02]
    template.effort = [1234.5, -678.9]
    raw = bytearray(serialize_message(template))
    stamp = struct.Struct("<iI")  # header.stamp right after the 4-byte CDR encapsulation header
    deadline = time.monotonic() + 60.0
    while any(p.get_subscription_count() < 1 for p in pubs):
        if time.monotonic() > deadline:
            print(json.dumps({"error": "no subscription matched within 60 s"}), flush=True)
            return 1
        time.sleep(0.01)
    print("ready", flush=True)
    if sys.stdin.readline().strip() != "go":
        return 1
    total = round(rate_per_topic * duration)
    publish = [p.publish for p in pubs]
    sent = 0
    monotonic = time.monotonic
    cpu0 = time.process_time()
    t0 = monotonic()
    tick = 0
    worst_backlog = 0
    while sent < total:
        tick += 1
        wake = t0 + tick * TICK_S
        now = monotonic()
        if wake > now:
            time.sleep(wake - now)
            now = monotonic()
        due = min(total, int((now - t0) * rate_per_topic))
        worst_backlog = max(worst_backlog, due - sent)
        while sent < due:
            # Stamp i [ns]: unique per topic, so that a recorded sample identifies its send.
            stamp.pack_into(raw, 4, sent // 1_000_000_000, sent % 1_000_000_000)
            data = bytes(raw)
            for p in publish:
                p(data)
            sent += 1
    elapsed = monotonic() - t0
    cpu = time.process_time() - cpu0
    acked = all(p.wait_for_all_acked(Duration(seconds=15)) for p in pubs)
    report = {
        "sent": dict.fromkeys(topics, sent),
        "elapsed_s": elapsed,
        "cpu_s": cpu,
        "acked": acked,
        "worst_backlog": worst_backlog,
        "payload_bytes": len(raw),
    }
    print(json.dumps(report), flush=True)
    sys.stdin.read()
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


# -- the recorder process (when the bag_recorder node is not installed) --------------------------


def recorder_main(output: Path, topics: list[str]) -> int:
    """BagRecorder on a node spun by the EventsExecutor, as the bag_recorder node runs it, until SIGINT."""
    import rclpy
    from rclpy.experimental import EventsExecutor
    from rclpy.signals import SignalHandlerOptions

    from hydraulic_ftc.bag.recorder import BagRecorder

    stop = threading.Event()
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    node = rclpy.create_node("bench_recorder")
    executor = EventsExecutor()
    executor.add_node(node)
    recorder = BagRecorder(node, output, topics=topics)
    recorder.start()
    print("recording", flush=True)
    while not stop.is_set():
        executor.spin_once(timeout_sec=0.05)
    counts = recorder.close()
    print(json.dumps({"counts": counts}), flush=True)
    executor.shutdown()
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


# -- measuring ------------------------------------------------------------------------------------


def _cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICKS


def _machine_busy() -> tuple[float, float]:
    """(busy, total) CPU seconds of the whole machine since boot, from /proc/stat."""
    values = [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    idle = values[3] + values[4]
    return (sum(values) - idle) / TICKS, sum(values) / TICKS


class CpuSampler(threading.Thread):
    """Samples (monotonic time, CPU seconds) of some processes and of the machine every 0.5 s."""

    def __init__(self, pids: dict[str, int]) -> None:
        super().__init__(daemon=True)
        self.pids = pids
        self.samples: list[tuple[float, dict[str, float], tuple[float, float]]] = []
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            cpu = {}
            for name, pid in self.pids.items():
                try:
                    cpu[name] = _cpu_seconds(pid)
                except OSError:
                    pass
            self.samples.append((time.monotonic(), cpu, _machine_busy()))
            self.stop.wait(0.5)

    def rate(self, name: str, start: float, end: float) -> float | None:
        """CPU seconds per second of ``name`` (or ``"machine"``: busy cores) between ``start`` and ``end``."""
        window = [s for s in self.samples if start <= s[0] <= end and (name == "machine" or name in s[1])]
        if len(window) < 2:
            return None
        (t0, c0, m0), (t1, c1, m1) = window[0], window[-1]
        used = m1[0] - m0[0] if name == "machine" else c1[name] - c0[name]
        return used / (t1 - t0)


def _lines(proc: subprocess.Popen[str]) -> list[str]:
    """Collect a process's stdout lines in a background thread (the list grows as they come)."""
    lines: list[str] = []

    def read() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line.strip())

    threading.Thread(target=read, daemon=True).start()
    return lines


def _wait(what: str, done: Any, timeout: float, procs: dict[str, subprocess.Popen[str]]) -> None:
    deadline = time.monotonic() + timeout
    while not done():
        for name, p in procs.items():
            if p.poll() is not None:
                raise RuntimeError(f"{name} exited with {p.returncode} while waiting for {what}")
        if time.monotonic() > deadline:
            raise RuntimeError(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(0.02)


def _bag_counts(out: Path) -> tuple[dict[str, int], int]:
    """Messages per topic in the bag under ``out`` (its metadata), and the storage files' size [bytes]."""
    from rosbags.rosbag2 import Reader

    meta = next(out.rglob("metadata.yaml"))
    with Reader(meta.parent) as reader:
        counts: dict[str, int] = {}
        for c in reader.connections:
            counts[c.topic] = counts.get(c.topic, 0) + c.msgcount
    size = sum(f.stat().st_size for f in meta.parent.iterdir() if f.suffix in (".mcap", ".db3"))
    return counts, size


def _node_command() -> list[str]:
    """The bag_recorder node: its entry point, or the same module run by this Python if not installed yet."""
    entry = BIN / "bag_recorder"
    return [str(entry)] if entry.exists() else [sys.executable, "-m", "hydraulic_ftc.nodes.bag_recorder"]


def _node_available() -> bool:
    import importlib.util

    return (BIN / "bag_recorder").exists() or importlib.util.find_spec("hydraulic_ftc.nodes.bag_recorder") is not None


def _background_load(seconds: float = 1.0) -> float:
    """Busy cores of the machine over ``seconds`` [cores]."""
    b0, _ = _machine_busy()
    time.sleep(seconds)
    b1, _ = _machine_busy()
    return (b1 - b0) / seconds


def wait_quiet(limit_cores: float, timeout_s: float) -> float:
    """Wait (up to ``timeout_s``) until other processes use less than ``limit_cores``; returns the last load."""
    deadline = time.monotonic() + timeout_s
    load = _background_load()
    while load > limit_cores and time.monotonic() < deadline:
        load = _background_load()
    return load


def run_step(total_rate: int, args: argparse.Namespace, node_recorder: bool, tmp: Path) -> dict[str, Any]:
    """One rate: start the recorder and the publishers, run, stop, count."""
    background = wait_quiet(args.quiet_cores, args.quiet_wait)
    env = dict(os.environ, ROS_DOMAIN_ID=str(args.domain_id), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    env["PYTHONUNBUFFERED"] = "1"
    topics = [[f"/bench/p{p}/t{t}" for t in range(args.topics_per_process)] for p in range(args.processes)]
    every = [t for ts in topics for t in ts]
    rate_per_topic = total_rate / len(every)
    out = tmp / f"rate{total_rate}"
    if node_recorder:
        cmd = [*_node_command(), "--ros-args", "-p", f"output:={out / 'bag'}", "-p", f"topics:=[{','.join(every)}]"]
    else:
        cmd = [sys.executable, __file__, "--role", "recorder", "--output", str(out), "--topic-list", ",".join(every)]
    procs: dict[str, subprocess.Popen[str]] = {}
    recorder_log = (tmp / f"recorder{total_rate}.log").open("w")
    procs["recorder"] = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=recorder_log, text=True, env=env, start_new_session=True
    )
    _lines(procs["recorder"])  # drained, so that its output never blocks it
    pub_lines = {}
    for i, ts in enumerate(topics):
        name = f"publisher{i}"
        procs[name] = subprocess.Popen(
            [
                *(sys.executable, __file__, "--role", "publisher", "--topic-list", ",".join(ts)),
                *("--rate-per-topic", str(rate_per_topic), "--duration", str(args.duration)),
            ],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            env=env,
            start_new_session=True,
        )
        pub_lines[name] = _lines(procs[name])
    publishers = [n for n in procs if n != "recorder"]
    sampler = CpuSampler({n: p.pid for n, p in procs.items()})
    sampler.start()
    try:
        _wait(
            "every publisher to match the recorder", lambda: all("ready" in pub_lines[n] for n in publishers), 90, procs
        )
        go = time.monotonic()
        for n in publishers:
            procs[n].stdin.write("go\n")  # type: ignore[union-attr]
            procs[n].stdin.flush()  # type: ignore[union-attr]
        _wait(
            "every publisher's report",
            lambda: all(any(line.startswith("{") for line in pub_lines[n]) for n in publishers),
            args.duration + 60,
            procs,
        )
        done = time.monotonic()
        reports = {n: json.loads(next(line for line in pub_lines[n] if line.startswith("{"))) for n in publishers}
        procs["recorder"].send_signal(signal.SIGINT)
        procs["recorder"].wait(60)
        sampler.stop.set()
        sampler.join()
    finally:
        for n in publishers:
            try:
                procs[n].stdin.close()  # type: ignore[union-attr]
            except OSError:
                pass
        for p in procs.values():
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        recorder_log.close()
    if any("error" in r for r in reports.values()):
        raise RuntimeError(f"a publisher failed: {reports}")
    recorded, bag_bytes = _bag_counts(out)
    sent = {t: n for r in reports.values() for t, n in r["sent"].items()}
    lost = {t: sent[t] - recorded.get(t, 0) for t in sent}
    offered = sum(sent.values()) / max(r["elapsed_s"] for r in reports.values())
    steady = (go + STEADY_MARGIN_S, go + args.duration - STEADY_MARGIN_S)
    recorder_cpu = sampler.rate("recorder", *steady)
    ours = [sampler.rate(n, *steady) for n in procs]
    machine = sampler.rate("machine", *steady)
    publisher_cpu = sum(r["cpu_s"] for r in reports.values()) / args.duration
    payload = next(iter(reports.values()))["payload_bytes"]
    step = {
        "rate_asked_msgs_per_s": total_rate,
        "rate_offered_msgs_per_s": offered,
        "topics": len(every),
        "processes": len(publishers),
        "duration_s": args.duration,
        "sent": sum(sent.values()),
        "recorded": sum(recorded.get(t, 0) for t in sent),
        "lost": sum(max(v, 0) for v in lost.values()),
        "lost_per_topic": {t: v for t, v in lost.items() if v},
        "publishers_acked": all(r["acked"] for r in reports.values()),
        "recorder_cpu_percent_of_core": None if recorder_cpu is None else 100 * recorder_cpu,
        "recorder_cpu_us_per_msg": None if recorder_cpu is None else 1e6 * recorder_cpu / total_rate,
        "publishers_cpu_percent_of_core": 100 * publisher_cpu,
        "machine_busy_cores": machine,
        # Whatever else ran meanwhile (the machine is shared): it takes CPU the recorder could have had.
        "other_processes_busy_cores": None
        if machine is None or None in ours
        else max(0.0, machine - sum(x for x in ours if x is not None)),
        "background_busy_cores_before": background,
        "payload_bytes_per_msg": payload,
        "payload_MB_per_s": payload * sum(recorded.get(t, 0) for t in sent) / args.duration / 1e6,
        "bag_MB_per_s": bag_bytes / args.duration / 1e6,
        "wall_s": done - go,
    }
    step["held"] = step["lost"] == 0 and offered >= 0.98 * total_rate
    shutil.rmtree(out, ignore_errors=True)  # 30 s at 30 kmsg/s is ~150 MB: keep only the figures
    return step


def _print_step(step: dict[str, Any]) -> None:
    def r(value: float | None, digits: int) -> float | None:
        return None if value is None else round(value, digits)

    print(
        f"{step['rate_asked_msgs_per_s']:6d} msg/s asked, {step['rate_offered_msgs_per_s']:8.0f} offered: "
        f"lost {step['lost']:6d}, recorder {r(step['recorder_cpu_percent_of_core'], 1)} % of a core "
        f"({r(step['recorder_cpu_us_per_msg'], 1)} us/msg), machine {r(step['machine_busy_cores'], 2)} cores busy "
        f"({r(step['other_processes_busy_cores'], 2)} others), {step['payload_MB_per_s']:.2f} MB/s payload "
        f"-> {'held' if step['held'] else 'NOT held'}",
        flush=True,
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--role", choices=("bench", "publisher", "recorder"), default="bench", help=argparse.SUPPRESS)
    parser.add_argument("--topic-list", default="", help=argparse.SUPPRESS)
    parser.add_argument("--rate-per-topic", type=float, default=0.0, help=argparse.SUPPRESS)
    parser.add_argument("--output", type=Path, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--duration", type=float, default=30.0, help="seconds per rate step (default 30)")
    parser.add_argument("--rates", type=int, nargs="+", default=list(DEFAULT_RATES), help="total messages/s steps")
    parser.add_argument("--processes", type=int, default=4, help="publisher processes (default 4)")
    parser.add_argument("--topics-per-process", type=int, default=2, help="topics per publisher process (default 2)")
    parser.add_argument("--domain-id", type=int, default=100, help="ROS_DOMAIN_ID (default 100)")
    parser.add_argument(
        "--quiet-cores",
        type=float,
        default=0.3,
        help="before each rate, wait until other processes use fewer cores than this (default 0.3)",
    )
    parser.add_argument("--quiet-wait", type=float, default=15.0, help="... for at most this many seconds (default 15)")
    parser.add_argument(
        "--retries",
        type=int,
        default=1,
        help="run a rate again (this many times) when it lost messages while other processes used > --quiet-cores",
    )
    parser.add_argument("--all-rates", action="store_true", help="go on after the first rate with a loss")
    parser.add_argument(
        "--recorder",
        choices=("auto", "node", "class"),
        default="auto",
        help="auto: the bag_recorder node if it exists, else BagRecorder in a process (class)",
    )
    parser.add_argument("--results", type=Path, default=RESULTS, help="where to write the JSON results")
    args = parser.parse_args()
    if args.role == "publisher":
        return publisher_main(args.topic_list.split(","), args.rate_per_topic, args.duration)
    if args.role == "recorder":
        return recorder_main(args.output, args.topic_list.split(","))

    node_recorder = _node_available() if args.recorder == "auto" else args.recorder == "node"
    what = (
        f"bag_recorder node process ({' '.join(_node_command())}; what the launcher runs)"
        if node_recorder
        else "hydraulic_ftc.bag.recorder.BagRecorder in its own process, rclpy EventsExecutor"
    )
    print(f"recorder: {what}; {args.processes} publisher processes x {args.topics_per_process} topics", flush=True)
    steps = []
    started = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="bench_recorder_") as tmp:
        for rate in sorted(args.rates):
            for attempt in range(1, args.retries + 2):
                step = run_step(rate, args, node_recorder, Path(tmp))
                step["attempt"] = attempt
                steps.append(step)
                _print_step(step)
                others = step["other_processes_busy_cores"] or 0.0
                if step["held"] or others <= args.quiet_cores or attempt > args.retries:
                    break
                # Lost while something else took the CPU: that measures the other load, not the recorder.
                print(f"        other processes used {others:.2f} cores meanwhile: this rate once more", flush=True)
            if not step["held"] and not args.all_rates:
                break
    held = [s["rate_asked_msgs_per_s"] for s in steps if s["held"]]
    best = max(held) if held else 0
    best_step = next((s for s in steps if s["rate_asked_msgs_per_s"] == best and s["held"]), None)
    result = {
        "what": "highest total JointState rate the recorder holds for the whole run with zero loss",
        "recorder": what,
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "processor": platform.machine()},
        "traffic": {
            "processes": args.processes,
            "topics_per_process": args.topics_per_process,
            "qos": "reliable, volatile, keep last 1000 (the graph's sensor offer)",
            "pacing": f"absolute monotonic deadlines every {TICK_S * 1e3:g} ms",
            "duration_s_per_rate": args.duration,
        },
        "max_zero_loss_msgs_per_s": best,
        "at_max": None
        if best_step is None
        else {
            k: best_step[k]
            for k in (
                "recorder_cpu_percent_of_core",
                "recorder_cpu_us_per_msg",
                "machine_busy_cores",
                "payload_MB_per_s",
                "bag_MB_per_s",
            )
        },
        "goal_msgs_per_s": GOAL,
        "goal_met": best >= GOAL,
        "stopped_at_first_loss": not args.all_rates,
        "retries_under_other_load": args.retries,
        "quiet_cores": args.quiet_cores,
        "steps": steps,
        "total_wall_s": time.monotonic() - started,
    }
    args.results.parent.mkdir(parents=True, exist_ok=True)
    args.results.write_text(json.dumps(result, indent=2) + "\n")
    print(f"max zero-loss rate: {best} msg/s (goal {GOAL}); wrote {args.results}")
    return 0 if best >= GOAL else 1


if __name__ == "__main__":
    sys.exit(main())
