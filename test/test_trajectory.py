"""Reference trajectories: three consistent analytic derivatives (Assumption 5)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from hydraulic_ftc.trajectory import SineParams, SineTrajectory, WaypointParams, WaypointTrajectory

SINE = SineTrajectory(SineParams(
    center=np.array([1.25, 2.75]), amplitude=np.array([0.1, 0.05]),
    angular_frequency=np.array([0.5, 1.7]), phase=np.array([0.3, -1.0]),
))
WAYPOINTS = np.array([[1.2, 2.8], [1.4, 2.6], [1.3, 2.75], [1.3, 2.7]])  # the last move only moves joint 2
DURATIONS = np.array([2.0, 1.5, 3.0])
WAYPOINT = WaypointTrajectory(WaypointParams(WAYPOINTS, DURATIONS))
BOUNDARIES = np.concatenate([[0.0], np.cumsum(DURATIONS)])


def _interior_times(traj, rng: np.random.Generator) -> np.ndarray:  # type: ignore[no-untyped-def]
    if traj is SINE:
        return rng.uniform(-5.0, 20.0, 40)
    # inside segments, away from the boundaries where the 4th derivative jumps
    t = rng.uniform(0.0, BOUNDARIES[-1], 200)
    gap = np.min(np.abs(t[:, None] - BOUNDARIES[None, :]), axis=1)
    return t[gap > 1e-3][:40]


@pytest.mark.parametrize("traj", [SINE, WAYPOINT], ids=["sine", "waypoints"])
@pytest.mark.parametrize("order", [1, 2, 3])
def test_each_derivative_is_the_derivative_of_the_previous_one(traj, order: int) -> None:  # type: ignore[no-untyped-def]
    t = _interior_times(traj, np.random.default_rng(order))
    h = 1e-5
    near = traj.samples(t + h) - traj.samples(t - h)
    far = traj.samples(t + 2 * h) - traj.samples(t - 2 * h)
    fd = (8 * near - far) / (12 * h)
    analytic = traj.samples(t)
    scale = np.abs(analytic[:, order]).max()
    assert scale > 0.0
    assert_allclose(analytic[:, order], fd[:, order - 1], rtol=0, atol=1e-7 * max(scale, 1.0))


def test_sine_values() -> None:
    p = SINE.p
    t = 0.7
    ph = p.angular_frequency * t + p.phase
    w, a = p.angular_frequency, p.amplitude
    expected = np.array([p.center + a * np.sin(ph), a * w * np.cos(ph), -a * w**2 * np.sin(ph), -a * w**3 * np.cos(ph)])
    assert_allclose(SINE.sample(t), expected, rtol=1e-14)
    assert SINE.sample(t).shape == (4, 2)
    assert math.isinf(SINE.duration)


@pytest.mark.parametrize("i", range(len(WAYPOINTS)))
def test_waypoint_trajectory_rests_at_each_waypoint(i: int) -> None:
    t = BOUNDARIES[i]
    for tt in (t, np.nextafter(t, -np.inf), np.nextafter(t, np.inf)):
        if tt < 0.0:
            continue
        s = WAYPOINT.sample(tt)
        assert_allclose(s[0], WAYPOINTS[i], rtol=0, atol=1e-12)
        assert_allclose(s[1:], 0.0, rtol=0, atol=1e-9)  # velocity, acceleration and jerk vanish


def test_waypoint_trajectory_derivatives_are_continuous_across_boundaries() -> None:
    for t in BOUNDARIES[1:-1]:
        before, after = WAYPOINT.sample(t - 1e-9), WAYPOINT.sample(t + 1e-9)
        assert_allclose(before, after, rtol=0, atol=1e-6)


def test_waypoint_trajectory_holds_the_last_waypoint_after_the_end_and_the_first_before_the_start() -> None:
    after = WAYPOINT.samples(np.array([BOUNDARIES[-1], BOUNDARIES[-1] + 0.1, 1e3]))
    assert_allclose(after[:, 0], np.broadcast_to(WAYPOINTS[-1], (3, 2)), rtol=0, atol=0)
    assert_allclose(after[:, 1:], 0.0, rtol=0, atol=0)
    before = WAYPOINT.sample(-1.0)
    assert_allclose(before[0], WAYPOINTS[0], rtol=0, atol=0)
    assert_allclose(before[1:], 0.0, rtol=0, atol=0)
    assert WAYPOINT.duration == pytest.approx(DURATIONS.sum())


def test_waypoint_trajectory_is_monotone_within_each_move() -> None:
    """The rest-to-rest polynomial does not overshoot: q stays between the two waypoints."""
    for i, T in enumerate(DURATIONS):
        t = BOUNDARIES[i] + np.linspace(0.0, T, 201)[:-1]
        q = WAYPOINT.samples(t)[:, 0]
        lo = np.minimum(WAYPOINTS[i], WAYPOINTS[i + 1])
        hi = np.maximum(WAYPOINTS[i], WAYPOINTS[i + 1])
        assert np.all(q >= lo - 1e-12) and np.all(q <= hi + 1e-12)
        dq = np.diff(q, axis=0) * np.sign(WAYPOINTS[i + 1] - WAYPOINTS[i])
        assert np.all(dq >= -1e-12)


def test_waypoint_midpoint_is_halfway() -> None:
    for i, T in enumerate(DURATIONS):
        mid = WAYPOINT.sample(BOUNDARIES[i] + T / 2)
        assert_allclose(mid[0], (WAYPOINTS[i] + WAYPOINTS[i + 1]) / 2, rtol=1e-13)
