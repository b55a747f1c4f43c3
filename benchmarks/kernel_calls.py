"""Benchmark: the cost of one call of each kernel from Python, as a node makes it, and of the CDR codec.

Median of 5 rounds of 2000 calls each. Results go to benchmarks/results/kernel_calls.json.
Run: .venv/bin/python benchmarks/kernel_calls.py
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def per_call_us(f: Callable[[], object], calls: int = 2000, rounds: int = 5) -> float:
    f()
    times = []
    for _ in range(rounds):
        start = time.perf_counter()
        for _ in range(calls):
            f()
        times.append((time.perf_counter() - start) / calls * 1e6)
    return statistics.median(times)


def main() -> int:
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import JointState

    from hydraulic_ftc import controller, observer, plant
    from hydraulic_ftc.config import load_config
    from hydraulic_ftc.nodes.codec import JointStateCodec
    from hydraulic_ftc.nodes.messages import joint_state

    cfg = load_config(ROOT / "config" / "default.yaml")
    m, ap = cfg.model, cfg.model.arm.params
    x = cfg.plant.x0.copy()
    y = np.stack([x[0:2], x[4:6], x[6:8]])
    ref = cfg.trajectory.sample(0.0)
    names = ["joint1/P1", "joint2/P1", "joint1/P2", "joint2/P2"]
    codec = JointStateCodec(names)
    msg = joint_state(123, names, x[4:8])
    data = serialize_message(msg)
    results = {
        "plant_step": per_call_us(lambda: plant.plant_step(x, np.zeros(2), m.dt, 1, ap, m.hp, m.vp, m.yL_ref)),
        "observer_update": per_call_us(
            lambda: observer.observer_update(x[:2], x[2:4], y, y, m.dt, 1, ap, m.hp, cfg.observer.gains)
        ),
        "ftc_law": per_call_us(
            lambda: controller.ftc_law(
                x[:2], x[2:4], x[4:6], x[6:8], ref, ap, m.hp, m.vp, cfg.controller.gains, m.yL_ref
            )
        ),
        "trajectory_sample": per_call_us(lambda: cfg.trajectory.sample(0.1)),
        "codec_encode": per_call_us(lambda: codec.encode(123, x[4:8])),
        "codec_decode": per_call_us(lambda: codec.decode(data)),
        "rclpy_serialize_message": per_call_us(lambda: serialize_message(joint_state(123, names, x[4:8]))),
        "rclpy_deserialize_message": per_call_us(lambda: deserialize_message(data, JointState)),
    }
    out = ROOT / "benchmarks" / "results" / "kernel_calls.json"
    out.write_text(json.dumps({"unit": "us per call, median of 5 x 2000", **results}, indent=2) + "\n")
    for name, us in results.items():
        print(f"{name:28s} {us:7.1f} us")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
