"""Reference trajectories with analytic derivatives up to the third (Assumption 5).

``sample(t)`` returns a (4, n) array: q_d [rad], qd_d [rad/s], qdd_d [rad/s^2]
and qddd_d [rad/s^3]. Both kinds evaluate in numba kernels, so the trajectory
node, the offline simulator and replay compute bit-identical references.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from hydraulic_ftc._numba import jit
from hydraulic_ftc.arm import Array


class SineParams(NamedTuple):
    center: Array  # [rad]
    amplitude: Array  # [rad]
    angular_frequency: Array  # [rad/s]
    phase: Array  # [rad]


class WaypointParams(NamedTuple):
    waypoints: Array  # (m, n) [rad]
    durations: Array  # (m - 1,) [s]


@jit
def sine_samples(p: SineParams, t: Array) -> Array:
    """(len(t), 4, n) samples of q_d = center + amplitude sin(w t + phase)."""
    n = p.center.shape[0]
    out = np.empty((t.shape[0], 4, n))
    for k in range(t.shape[0]):
        for i in range(n):
            w = p.angular_frequency[i]
            a = p.amplitude[i]
            s = math.sin(w * t[k] + p.phase[i])
            c = math.cos(w * t[k] + p.phase[i])
            out[k, 0, i] = p.center[i] + a * s
            out[k, 1, i] = a * w * c
            out[k, 2, i] = -a * w * w * s
            out[k, 3, i] = -a * w * w * w * c
    return out


@jit
def _smootherstep7(s: float) -> tuple[float, float, float, float]:
    """35 s^4 - 84 s^5 + 70 s^6 - 20 s^7 and its three derivatives in s.

    The degree-7 rest-to-rest polynomial: velocity, acceleration and jerk are
    zero at both ends, so the jerk stays continuous across segments.
    """
    s2 = s * s
    s3 = s2 * s
    s4 = s3 * s
    p0 = s4 * (35.0 - 84.0 * s + 70.0 * s2 - 20.0 * s3)
    p1 = s3 * (140.0 - 420.0 * s + 420.0 * s2 - 140.0 * s3)
    p2 = s2 * (420.0 - 1680.0 * s + 2100.0 * s2 - 840.0 * s3)
    p3 = s * (840.0 - 5040.0 * s + 8400.0 * s2 - 4200.0 * s3)
    return p0, p1, p2, p3


@jit
def waypoint_samples(p: WaypointParams, t: Array) -> Array:
    """(len(t), 4, n) samples of rest-to-rest moves through the waypoints; holds the last one."""
    m, n = p.waypoints.shape
    out = np.zeros((t.shape[0], 4, n))
    for k in range(t.shape[0]):
        tk = t[k]
        seg = 0
        start = 0.0
        while seg < m - 1 and tk >= start + p.durations[seg]:
            start += p.durations[seg]
            seg += 1
        if seg == m - 1 or tk < 0.0:
            idx = m - 1 if seg == m - 1 else 0
            for i in range(n):
                out[k, 0, i] = p.waypoints[idx, i]
            continue
        T = p.durations[seg]
        s0, s1, s2, s3 = _smootherstep7((tk - start) / T)
        for i in range(n):
            dq = p.waypoints[seg + 1, i] - p.waypoints[seg, i]
            out[k, 0, i] = p.waypoints[seg, i] + dq * s0
            out[k, 1, i] = dq * s1 / T
            out[k, 2, i] = dq * s2 / (T * T)
            out[k, 3, i] = dq * s3 / (T * T * T)
    return out


class Trajectory(ABC):
    """A reference q_d(t) with three analytic derivatives."""

    @abstractmethod
    def samples(self, t: Array) -> Array:
        """(len(t), 4, n) references at times ``t`` [s]."""

    def sample(self, t: float) -> Array:
        """(4, n) reference at time ``t`` [s]."""
        return self.samples(np.array([t], dtype=np.float64))[0]

    @property
    @abstractmethod
    def duration(self) -> float:
        """Length [s] of the interesting part (inf for periodic references)."""


@dataclass(frozen=True)
class SineTrajectory(Trajectory):
    """Per joint ``center + amplitude sin(angular_frequency t + phase)``."""

    p: SineParams

    def samples(self, t: Array) -> Array:
        return sine_samples(self.p, np.ascontiguousarray(t, dtype=np.float64))

    @property
    def duration(self) -> float:
        return math.inf


@dataclass(frozen=True)
class WaypointTrajectory(Trajectory):
    """Rest-to-rest moves with continuous jerk through ``waypoints`` (m, n), ``durations`` (m-1,)."""

    p: WaypointParams

    def samples(self, t: Array) -> Array:
        return waypoint_samples(self.p, np.ascontiguousarray(t, dtype=np.float64))

    @property
    def duration(self) -> float:
        return float(np.sum(self.p.durations))
