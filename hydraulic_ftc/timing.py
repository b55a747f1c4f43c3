"""Loop timing statistics: period jitter, compute time, overruns and latency (ROS-free)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Samples:
    """A bounded window of the most recent values [s], with percentiles."""

    capacity: int = 4096
    _buf: np.ndarray = field(init=False)
    _n: int = field(default=0, init=False)

    def __post_init__(self) -> None:
        self._buf = np.zeros(self.capacity)

    def add(self, value: float) -> None:
        self._buf[self._n % self.capacity] = value
        self._n += 1

    def __len__(self) -> int:
        return min(self._n, self.capacity)

    @property
    def total(self) -> int:
        return self._n

    def percentile(self, q: float) -> float:
        if not len(self):
            return float("nan")
        return float(np.percentile(self._buf[: len(self)], q))

    def values(self) -> np.ndarray:
        return self._buf[: len(self)].copy()


@dataclass
class LoopTiming:
    """What every node measures of its loop: actual period, compute time, overruns."""

    period_s: float
    period: Samples = field(default_factory=Samples)
    compute: Samples = field(default_factory=Samples)
    latency: Samples = field(default_factory=Samples)  # sensor stamp to output, where a node has it
    overruns: int = 0  # updates that took longer than a period
    skipped: int = 0  # deadlines missed entirely (deadline loops only)
    updates: int = 0
    _first_start_ns: int | None = None
    _last_start_ns: int | None = None
    _starts: int = 0

    def start(self, now_ns: int) -> None:
        if self._last_start_ns is not None:
            self.period.add((now_ns - self._last_start_ns) * 1e-9)
        else:
            self._first_start_ns = now_ns
        self._last_start_ns = now_ns
        self._starts += 1

    @property
    def achieved_rate_hz(self) -> float:
        """Updates per second over the whole run so far."""
        if self._starts < 2 or self._first_start_ns is None or self._last_start_ns is None:
            return float("nan")
        return (self._starts - 1) / ((self._last_start_ns - self._first_start_ns) * 1e-9)

    def stop(self, start_ns: int, end_ns: int) -> None:
        self.updates += 1
        compute = (end_ns - start_ns) * 1e-9
        self.compute.add(compute)
        if compute > self.period_s:
            self.overruns += 1

    def summary(self) -> dict[str, float]:
        """Figures for /diagnostics and the run summary; times in microseconds."""
        jitter = np.abs(self.period.values() - self.period_s) if len(self.period) else np.array([np.nan])
        return {
            "updates": float(self.updates),
            "overruns": float(self.overruns),
            "skipped_periods": float(self.skipped),
            "rate_hz": self.achieved_rate_hz,
            "period_jitter_us_p50": float(np.percentile(jitter, 50)) * 1e6,
            "period_jitter_us_p99": float(np.percentile(jitter, 99)) * 1e6,
            "compute_us_p50": self.compute.percentile(50) * 1e6,
            "compute_us_p99": self.compute.percentile(99) * 1e6,
            "latency_us_p50": self.latency.percentile(50) * 1e6,
            "latency_us_p99": self.latency.percentile(99) * 1e6,
        }
