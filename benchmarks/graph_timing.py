"""Benchmark: the real-time node graph at 250, 500 and 1000 Hz, both executors, and lockstep speed.

For each rate and executor it launches the graph (``hydraulic-ftc launch --mode
realtime``) for DURATION seconds on a private domain and reports, from the
nodes' own final diagnostics and the recorded bag:

- achieved rate, overruns and skipped periods per node;
- period jitter p50/p99 (deviation of the loop period from 1/rate);
- per-hop latency p50/p99: plant -> observer (stamp to estimate) and
  observer -> controller (the controller's sensor-to-command latency minus the
  observer's), and sensor-to-command latency p50/p99;
- CPU per process (user + system time over the run, from /proc);

then the lockstep graph's speed as a multiple of real time. Results go to
benchmarks/results/graph_timing.json and are quoted in the README.

Run: .venv/bin/python benchmarks/graph_timing.py [--duration 60] [--rates 250 500 1000]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config" / "default.yaml"
BIN = Path(sys.executable).parent
NODES = ("plant_simulator", "ftc_observer", "ftc_controller", "trajectory_generator", "bag_recorder")
TICKS = os.sysconf("SC_CLK_TCK")


def _config(tmp: Path, rate: float, executor: str) -> Path:
    doc = yaml.safe_load(CONFIG.read_text())
    doc["/**"]["ros__parameters"]["rate_hz"] = float(rate)
    doc["/**"]["ros__parameters"]["executor"] = executor
    path = tmp / f"rate{int(rate)}_{executor}.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def _cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICKS


class CpuSampler(threading.Thread):
    """Samples every node process's CPU time until stopped (the processes' children of the launcher)."""

    def __init__(self, launcher_pid: int) -> None:
        super().__init__(daemon=True)
        self.launcher_pid = launcher_pid
        self.first: dict[str, tuple[float, float]] = {}
        self.last: dict[str, tuple[float, float]] = {}
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            now = time.monotonic()
            for name, pid in self._processes().items():
                try:
                    cpu = _cpu_seconds(pid)
                except OSError:
                    continue
                self.first.setdefault(name, (now, cpu))
                self.last[name] = (now, cpu)
            time.sleep(0.5)

    def _processes(self) -> dict[str, int]:
        out = {"launcher": self.launcher_pid}
        for name in NODES:
            found = subprocess.run(
                ["pgrep", "-P", str(self.launcher_pid), "-f", f"{BIN / name} "], capture_output=True, text=True
            ).stdout.split()
            if found:
                out[name] = int(found[0])
        return out

    def percent(self) -> dict[str, float]:
        return {
            name: 100.0 * (self.last[name][1] - c0) / max(self.last[name][0] - t0, 1e-9)
            for name, (t0, c0) in self.first.items()
            if name in self.last and self.last[name][0] > t0
        }


def run_graph(config: Path, mode: str, duration: float, out: Path, domain: int) -> tuple[dict, dict, float]:
    cmd = [
        str(BIN / "hydraulic-ftc"),
        "launch",
        "--config",
        str(config),
        "--mode",
        mode,
        "--duration",
        str(duration),
        "--output",
        str(out),
        "--domain-id",
        str(domain),
    ]
    start = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    sampler = CpuSampler(proc.pid)
    sampler.start()
    _, err = proc.communicate()
    sampler.stop.set()
    wall = time.monotonic() - start
    if proc.returncode != 0:
        raise RuntimeError(f"launch failed ({proc.returncode}): {err[-2000:]}")
    summary = json.loads((out / "summary.json").read_text())
    return summary, sampler.percent(), wall


def node_figures(summary: dict) -> dict:
    nodes = summary["graph"]["nodes"]
    keys = (
        "rate_hz",
        "updates",
        "overruns",
        "skipped_periods",
        "period_jitter_us_p50",
        "period_jitter_us_p99",
        "compute_us_p50",
        "compute_us_p99",
        "latency_us_p50",
        "latency_us_p99",
    )
    return {name: {k: nodes[name].get(k) for k in keys} for name in NODES if name in nodes}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--duration", type=float, default=60.0, help="seconds per realtime run (default 60)")
    parser.add_argument("--rates", type=float, nargs="+", default=[250.0, 500.0, 1000.0])
    parser.add_argument("--executors", nargs="+", default=["events", "single_threaded"])
    parser.add_argument("--lockstep-duration", type=float, default=20.0, help="simulated seconds of the lockstep run")
    parser.add_argument("--output", type=Path, default=ROOT / "benchmarks" / "results" / "graph_timing.json")
    args = parser.parse_args()

    results: dict = {
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
        "duration_s": args.duration,
        "realtime": [],
    }
    domain = 180
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        for executor in args.executors:
            for rate in args.rates:
                domain += 1
                out = tmp / f"rt_{executor}_{int(rate)}"
                print(f"realtime {rate:g} Hz, {executor} executor, {args.duration:g} s ...", flush=True)
                summary, cpu, wall = run_graph(_config(tmp, rate, executor), "realtime", args.duration, out, domain)
                nodes = node_figures(summary)
                obs, ctl = nodes.get("ftc_observer", {}), nodes.get("ftc_controller", {})
                entry = {
                    "rate_hz": rate,
                    "executor": executor,
                    "nodes": nodes,
                    "hop_plant_to_observer_us": {"p50": obs.get("latency_us_p50"), "p99": obs.get("latency_us_p99")},
                    "sensor_to_command_us": {"p50": ctl.get("latency_us_p50"), "p99": ctl.get("latency_us_p99")},
                    "hop_observer_to_controller_us_p50": (ctl.get("latency_us_p50") or 0)
                    - (obs.get("latency_us_p50") or 0),
                    "cpu_percent": cpu,
                    "messages_lost_to_recorder": {t: m["lost"] for t, m in summary["graph"]["messages"].items()},
                    "steady_max_abs_e1_rad": [j["steady_window"]["e1_max_abs_rad"] for j in summary["joints"].values()],
                }
                results["realtime"].append(entry)
                plant = nodes.get("plant_simulator", {})
                print(
                    f"  plant {plant.get('rate_hz'):.1f} Hz, overruns {plant.get('overruns'):.0f}, "
                    f"skipped {plant.get('skipped_periods'):.0f}, "
                    f"jitter p99 {plant.get('period_jitter_us_p99'):.0f} us; "
                    f"sensor->command p50 {ctl.get('latency_us_p50'):.0f} us p99 {ctl.get('latency_us_p99'):.0f} us; "
                    f"cpu {', '.join(f'{k} {v:.0f}%' for k, v in cpu.items())}",
                    flush=True,
                )
        domain += 1
        print(f"lockstep, {args.lockstep_duration:g} s simulated ...", flush=True)
        summary, cpu, wall = run_graph(CONFIG, "lockstep", args.lockstep_duration, tmp / "lockstep", domain)
        results["lockstep"] = {
            "simulated_s": args.lockstep_duration,
            "run_wall_s": summary["run_s"],
            "x_real_time": args.lockstep_duration / summary["run_s"],
            "command_wall_s": wall,
            "cpu_percent": cpu,
            "nodes": node_figures(summary),
        }
        print(
            f"  lockstep: {args.lockstep_duration:g} s in {summary['run_s']:.1f} s = "
            f"{args.lockstep_duration / summary['run_s']:.2f}x real time (whole command {wall:.1f} s)"
        )
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
