"""The velocity observer of Theorem 7, eq. (17), and its discretisation.

The observer is replayed on the measurements (q, P1, P2 at every sample) of a
closed-loop run of the default configuration; the run's true velocities are the
reference. Replaying decouples the observer from the loop, so a wrong initial
estimate does not change the trajectory it observes.
"""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from hydraulic_ftc.config import Config
from hydraulic_ftc.observer import observer_derivative, observer_update
from hydraulic_ftc.params import OBSERVER
from hydraulic_ftc.plant import plant_derivative
from hydraulic_ftc.simulation import simulate

N = 2
DEFAULT_OBSERVER_SUBSTEPS = next(s.default for s in OBSERVER if s.name == "substeps")
DURATION = 8.0  # [s]


@pytest.fixture(scope="module")
def trace(default_config: Config):  # type: ignore[no-untyped-def]
    return simulate(default_config, DURATION)


def _measurements(tr) -> np.ndarray:  # type: ignore[no-untyped-def]
    x = tr.state
    return np.stack([x[:, 0:N], x[:, 2 * N : 3 * N], x[:, 3 * N : 4 * N]], axis=1)  # (K, 3, n)


def _replay(cfg: Config, tr, substeps: int, x2h0: np.ndarray, duration: float | None = None) -> np.ndarray:  # type: ignore[no-untyped-def]
    m, og = cfg.model, cfg.observer.gains
    Y = _measurements(tr)
    K = len(Y) if duration is None else round(duration / m.dt)
    x1h, x2h = Y[0, 0].copy(), np.asarray(x2h0, dtype=float).copy()
    out = np.empty((K, 2 * N))
    out[0, :N], out[0, N:] = x1h, x2h
    for k in range(1, K):
        x1h, x2h = observer_update(x1h, x2h, Y[k - 1], Y[k], m.dt, substeps, m.arm.params, m.hp, og)
        out[k, :N], out[k, N:] = x1h, x2h
    return out


def test_true_state_is_an_equilibrium_of_the_observer_error(default_config: Config) -> None:
    m, og = default_config.model, default_config.observer.gains
    x = default_config.plant.x0.copy()
    x[N : 2 * N] = [0.1, -0.2]
    x[2 * N : 4 * N] += [3e4, -2e4, 1e4, 5e4]
    q, qd, P1, P2 = x[:N], x[N : 2 * N], x[2 * N : 3 * N], x[3 * N : 4 * N]
    d1, d2 = observer_derivative(q, qd, q, P1, P2, m.arm.params, m.hp, og)
    dx, _ = plant_derivative(x, np.zeros(N), m.arm.params, m.hp, m.vp, m.yL_ref)
    assert_allclose(d1, qd, rtol=0, atol=0)
    assert_allclose(d2, dx[N : 2 * N], rtol=1e-12, atol=1e-12)
    # output injection: sig^sigma1 and sig^sigma2 of the position error, with the paper's gains
    w1 = np.array([0.01, -0.001])
    e1, e2 = observer_derivative(q + w1, qd, q, P1, P2, m.arm.params, m.hp, og)
    assert_allclose(e1 - d1, -og.l1 * np.sign(w1) * np.abs(w1) ** og.sigma1, rtol=1e-9)
    assert_allclose(e2 - d2, -og.l2 * np.sign(w1) * np.abs(w1) ** og.sigma2, rtol=1e-10)
    assert (og.l1, og.l2) == (2.0, 5.0) and og.sigma1 == pytest.approx(8 / 9) and og.sigma2 == pytest.approx(7 / 9)


def test_velocity_error_converges_from_a_wrong_start(default_config: Config, trace) -> None:  # type: ignore[no-untyped-def]
    qd = trace.state[:, N : 2 * N]
    est = _replay(default_config, trace, DEFAULT_OBSERVER_SUBSTEPS, qd[0] + 0.2)
    err = np.abs(est[:, N:] - qd).max(axis=1)
    t = trace.t
    for level in (1e-2, 1e-4, 1e-6):
        print(f"velocity error last above {level:g} rad/s at t = {t[np.nonzero(err >= level)[0][-1]]:.3f} s")
    assert err[0] == pytest.approx(0.2)
    assert err[t >= 3.0].max() < 1e-3
    assert err[t >= 6.0].max() < 1e-6
    assert np.abs(est[t >= 6.0, :N] - trace.state[t >= 6.0, :N]).max() < 1e-8


def test_closed_loop_velocity_estimate_stays_accurate(trace) -> None:  # type: ignore[no-untyped-def]
    """In the loop the estimate starts at the true (rest) velocity and must stay on it: measured
    max 4.9e-7 rad/s during the initial transient (t ~ 0.26 s), below 6e-8 rad/s after 1 s."""
    err = np.abs(trace.xhat[:, N:] - trace.state[:, N : 2 * N]).max(axis=1)
    late = err[trace.t >= 1.0].max()
    print(f"closed-loop velocity estimation error: max {err.max():.2e} rad/s, after 1 s {late:.2e}")
    assert err.max() < 2e-6
    assert err[trace.t >= 1.0].max() < 3e-7


def test_discretisation_agrees_with_a_64x_finer_one(default_config: Config, trace) -> None:  # type: ignore[no-untyped-def]
    """Tolerances (measured ~6e-8 and ~5e-9 rad/s with 1 substep): |x2h - x2h_fine| < 3e-7 rad/s over
    the run from a 0.2 rad/s initial error, < 3e-8 rad/s after the 3 s transient, |x1h diff| < 5e-8 rad."""
    qd0 = trace.state[0, N : 2 * N] + 0.2
    s = DEFAULT_OBSERVER_SUBSTEPS
    coarse = _replay(default_config, trace, s, qd0, duration=6.0)
    fine = _replay(default_config, trace, 64 * s, qd0, duration=6.0)
    d = np.abs(coarse - fine)
    late = trace.t[: len(d)] >= 3.0
    print(f"observer substeps {s} vs {64 * s}: max |x1h diff| {d[:, :N].max():.2e} rad, "
          f"|x2h diff| {d[:, N:].max():.2e} rad/s (after 3 s {d[late, N:].max():.2e})")
    assert d[:, :N].max() < 5e-8
    assert d[:, N:].max() < 3e-7
    assert d[late, N:].max() < 3e-8
