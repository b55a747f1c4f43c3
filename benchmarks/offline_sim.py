"""Benchmark: the default 20 s run at 1 kHz, offline.

Two figures, each the median of several runs, measured in one session:
1. the closed-loop computation alone (plant, observer, trajectory, controller),
   numba kernels already compiled and cached;
2. the whole ``hydraulic-ftc simulate`` command in a fresh process: start-up,
   feasibility check, simulation, bag, figures and summary.

Results go to benchmarks/results/offline_sim.json and are quoted in the README.
Run: .venv/bin/python benchmarks/offline_sim.py [--repeats 7]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config" / "default.yaml"
DURATION = 20.0


def closed_loop_seconds(repeats: int) -> list[float]:
    from hydraulic_ftc.config import load_config
    from hydraulic_ftc.simulation import simulate

    cfg = load_config(CONFIG)
    simulate(cfg, 0.1)  # compile or load the cached kernels outside the timing
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        simulate(cfg, DURATION)
        times.append(time.perf_counter() - start)
    return times


def command_seconds(repeats: int) -> tuple[float, list[float]]:
    exe = Path(sys.executable).parent / "hydraulic-ftc"
    times = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(repeats + 1):
            out = Path(tmp) / f"run{i}"
            start = time.perf_counter()
            subprocess.run(
                [str(exe), "simulate", "--config", str(CONFIG), "--duration", str(DURATION), "--output", str(out)],
                check=True,
                stdout=subprocess.DEVNULL,
            )
            times.append(time.perf_counter() - start)
    return times[0], times[1:]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--output", type=Path, default=ROOT / "benchmarks" / "results" / "offline_sim.json")
    args = parser.parse_args()

    loop = closed_loop_seconds(args.repeats)
    first, command = command_seconds(args.repeats)
    loop_med, cmd_med = statistics.median(loop), statistics.median(command)
    result = {
        "what": "default config, 20 s simulated at 1 kHz (20 000 control periods)",
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "processor": platform.machine()},
        "closed_loop_s": {"median": loop_med, "all": loop, "x_real_time": DURATION / loop_med, "goal_x": 50},
        "simulate_command_s": {
            "median": cmd_med,
            "all": command,
            "x_real_time": DURATION / cmd_med,
            "goal_x": 10,
            "first_run_s": first,
        },
        "per_period_us": loop_med / (DURATION * 1000) * 1e6,
    }
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(result, indent=2) + "\n")
    print(f"closed loop:      median {loop_med * 1e3:7.1f} ms = {DURATION / loop_med:6.1f}x real time (goal 50x)")
    print(f"simulate command: median {cmd_med * 1e3:7.1f} ms = {DURATION / cmd_med:6.1f}x real time (goal 10x)")
    print(f"  (first command run {first:.2f} s, includes any numba compilation not yet cached)")
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
