"""The offline closed loop of the default configuration: finite-time law against its alpha = 1 baseline.

Measured with config/default.yaml (1 kHz, sine reference, 20 s): steady-state (t >= 10 s)
max|e1| = [3.1e-6, 9.7e-6] rad with the finite-time law and [6.3e-4, 1.1e-3] rad with
alpha = 1, a ratio of ~200 and ~114. Why the baseline keeps an error at all: with the
spool held for one period (zero-order hold) the realised xi' differs from the commanded v
by a trajectory-dependent O(dt) term (~5e-3 rad/s^3 at 1 kHz; it halves at 2 kHz). The
linear law turns a disturbance d into e1 ~ d / k1 ~ 1e-3 rad, while the fractional
powers of the finite-time law (high gain near zero) cancel it with errors ~ (d/k1)^(1/a1)-ish.
The asserted factor 20 keeps a 5x margin below the smaller measured ratio.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hydraulic_ftc import controller as ctl
from hydraulic_ftc import plant
from hydraulic_ftc.config import Config, load_config
from hydraulic_ftc.simulation import Trace, simulate

DURATION = 20.0  # [s]
SETTLED = 10.0  # [s]
RATIO = 20.0


@pytest.fixture(scope="module")
def runs(default_config_path: Path, derived_config_path) -> dict[str, tuple[Config, Trace]]:  # type: ignore[no-untyped-def]
    baseline_path = derived_config_path({"ftc_controller": {"alpha": 1.0}})
    out = {}
    for name, path in (("finite_time", default_config_path), ("alpha1", baseline_path)):
        cfg = load_config(path)
        out[name] = (cfg, simulate(cfg, DURATION))
    return out


def _steady_max_e1(trace: Trace) -> np.ndarray:
    return np.abs(trace.ctrl[trace.t >= SETTLED, 2]).max(axis=0)


def test_baseline_really_is_the_linear_law(runs) -> None:  # type: ignore[no-untyped-def]
    g = runs["alpha1"][0].controller.gains
    assert (g.a1, g.a2, g.a3) == (1.0, 1.0, 1.0)
    g = runs["finite_time"][0].controller.gains
    assert g.a3 < 1.0


@pytest.mark.parametrize("name", ["finite_time", "alpha1"])
def test_runs_complete_without_faults(runs, name: str) -> None:  # type: ignore[no-untyped-def]
    _, tr = runs[name]
    assert tr.n_ok == len(tr.t) == round(DURATION * 1e9 / runs[name][0].model.period_ns)
    assert np.all(tr.ctrl_status == ctl.OK), np.unique(tr.ctrl_status)
    assert np.all(tr.plant_status == plant.OK), np.unique(tr.plant_status)
    assert np.all(np.isfinite(tr.state)) and np.all(np.isfinite(tr.ctrl))


def test_finite_time_law_tracks_after_settling(runs) -> None:  # type: ignore[no-untyped-def]
    cfg, tr = runs["finite_time"]
    e1 = _steady_max_e1(tr)
    print(f"finite-time steady-state max|e1| = {e1} rad")
    assert np.all(e1 < 1e-4)
    # velocities are the observer's; the estimate stays on the truth
    assert np.abs(tr.xhat[tr.t >= SETTLED, 2:] - tr.state[tr.t >= SETTLED, 2:4]).max() < 1e-6
    # the spool never reaches its limit in the default run (so the law is never clipped)
    assert np.abs(tr.state[:, 8:]).max() < cfg.model.vp.xs_max


def test_alpha_one_baseline_is_measurably_worse(runs) -> None:  # type: ignore[no-untyped-def]
    ft = _steady_max_e1(runs["finite_time"][1])
    lin = _steady_max_e1(runs["alpha1"][1])
    ratio = lin / ft
    print(f"steady-state max|e1|: finite time {ft}, alpha = 1 {lin}, ratio {ratio}")
    assert np.all(ratio >= RATIO)


def test_the_initial_error_is_removed(runs) -> None:  # type: ignore[no-untyped-def]
    _, tr = runs["finite_time"]
    e1 = np.abs(tr.ctrl[:, 2])
    assert e1[0].max() > 1e-2  # the run starts off the reference (initial_positions != center)
    assert e1[tr.t >= SETTLED].max() < 1e-3 * e1[0].max()
