"""The run summary on synthetic traces with known answers, and the figures on a short real run."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose

from hydraulic_ftc import controller as ctl
from hydraulic_ftc import plant as plt_
from hydraulic_ftc.config import load_config
from hydraulic_ftc.metrics import fault_events, settling_times, summarize
from hydraulic_ftc.simulation import Trace

N_JOINTS = 2
PERIOD_NS = 1_000_000  # 1 kHz


@pytest.fixture(scope="module")
def cfg(tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    path = tmp_path_factory.mktemp("cfg") / "defaults.yaml"
    path.write_text("/**:\n  ros__parameters:\n    rate_hz: 1000.0\n")
    return load_config(path)


def make_trace(N: int, e1: np.ndarray | None = None, n_ok: int | None = None) -> Trace:
    """A trace at rest on a constant reference, with position error ``e1`` (N, 2) [rad] added to q."""
    n = N_JOINTS
    stamps = np.arange(N, dtype=np.int64) * PERIOD_NS
    t = stamps * 1e-9
    refs = np.zeros((N, 4, n))
    refs[:, 0] = [1.25, 2.75]
    state = np.zeros((N, 5 * n))
    state[:, 0:n] = refs[:, 0] + (0.0 if e1 is None else e1)
    state[:, 2 * n : 3 * n] = 5.0e6
    state[:, 3 * n : 4 * n] = 4.0e6
    xhat = state[:, 0 : 2 * n].copy()
    ctrl = np.zeros((N, 6, n))
    tau = np.zeros((N, n))
    k = N if n_ok is None else n_ok
    for a in (state, xhat, ctrl, tau):
        a[k:] = np.nan
    return Trace(t, stamps, state, xhat, ctrl, refs, np.zeros(N, dtype=np.int64), np.zeros(N, dtype=np.int64), tau, k)


def test_settling_time_is_first_sample_of_the_final_stay_in_the_band(cfg) -> None:  # type: ignore[no-untyped-def]
    N = 2000
    e1 = np.zeros((N, 2))
    e1[:, 0] = 1e-2 * np.exp(-np.arange(N) * 1e-2)  # |e1| <= 1e-4 from k = ceil(100 ln 100) = 461 on
    e1[:, 1] = 1e-5
    e1[1500, 1] = -2e-4  # a single excursion: joint 2 settles only after it, at k = 1501
    s = summarize(make_trace(N, e1), cfg, band_rad=1e-4)
    assert s["joints"]["joint1"]["settling_time_s"] == pytest.approx(0.461, abs=1e-12)
    assert s["joints"]["joint2"]["settling_time_s"] == pytest.approx(1.501, abs=1e-12)
    assert s["settled"] is True
    # A wider band takes joint 2's excursion in, and it is settled from the start.
    assert summarize(make_trace(N, e1), cfg, band_rad=1e-3)["joints"]["joint2"]["settling_time_s"] == 0.0


def test_never_settled_and_cut_short_runs_have_no_settling_time() -> None:
    t = np.arange(10) * 1e-3
    e1 = np.full((10, 2), 1e-6)
    e1[-1, 0] = 1.0  # outside at the last sample
    e1[7:, 1] = np.nan  # a plant fault: staying in the band cannot be shown
    assert settling_times(t, e1, 1e-4) == [None, None]


def test_steady_window_max_and_rms(cfg) -> None:  # type: ignore[no-untyped-def]
    N = 4000  # 4 s: the default window is t >= 2 s, samples 2000..3999
    rtol = 1e-9  # e1 comes back from q = 1.25 + e1, so its rounding is 1e-16 rad absolute
    e1 = np.zeros((N, 2))
    e1[:2000, 0] = 0.5  # large but outside the window
    e1[2000:, 0] = np.where(np.arange(2000) % 2 == 0, 3e-6, -3e-6)  # RMS 3e-6
    e1[2000:, 1] = np.linspace(-1e-6, 4e-6, 2000)
    s = summarize(make_trace(N, e1), cfg)
    assert s["duration_s"] == 4.0
    assert s["steady_window_start_s"] == 2.0
    w1 = s["joints"]["joint1"]["steady_window"]
    assert w1["samples"] == 2000
    assert_allclose([w1["e1_max_abs_rad"], w1["e1_rms_rad"]], [3e-6, 3e-6], rtol=rtol)
    w2 = s["joints"]["joint2"]["steady_window"]
    assert_allclose(w2["e1_max_abs_rad"], 4e-6, rtol=rtol)
    assert_allclose(w2["e1_rms_rad"], np.sqrt(np.mean(np.linspace(-1e-6, 4e-6, 2000) ** 2)), rtol=rtol)
    # After settling (joint 1 at t = 2 s, joint 2 at t = 0) the windows hold the same or more samples.
    assert s["joints"]["joint1"]["after_settling"]["samples"] == 2000
    assert s["joints"]["joint2"]["after_settling"]["samples"] == N
    # At rest on a constant reference and with an exact estimate, the velocity errors are zero.
    assert w1["e2_max_abs_rad_s"] == 0.0
    assert w1["observer_x2_error_max_abs_rad_s"] == 0.0


def test_observer_velocity_error_in_window(cfg) -> None:  # type: ignore[no-untyped-def]
    tr = make_trace(1000)
    tr.xhat[:, 3] = np.where(tr.t >= 0.5, 2e-3, 1.0)  # x2h of joint 2, big before the window
    s = summarize(tr, cfg)
    assert s["joints"]["joint2"]["steady_window"]["observer_x2_error_max_abs_rad_s"] == pytest.approx(2e-3)
    assert s["joints"]["joint1"]["steady_window"]["observer_x2_error_max_abs_rad_s"] == 0.0


def test_spool_saturation_fraction_and_pressure_flags(cfg) -> None:  # type: ignore[no-untyped-def]
    xs_max = cfg.model.vp.xs_max
    tr = make_trace(1000)
    tr.ctrl[:, 1, 0] = 0.5 * xs_max
    tr.ctrl[:100, 1, 0] = 2.0 * xs_max  # 10 % of the samples ask for more than the valve has
    tr.ctrl[100:150, 1, 0] = -xs_max  # exactly at the limit is not saturated
    tr.ctrl[:, 1, 1] = -1.5 * xs_max  # always saturated
    tr.state[:, 8] = np.clip(tr.ctrl[:, 1, 0], -xs_max, xs_max)
    tr.state[500, 4] = cfg.model.hp.Ps + 1.0  # P1 of joint 1 above supply once
    tr.state[600, 7] = cfg.model.hp.Pr - 1.0  # P2 of joint 2 below return once
    s = summarize(tr, cfg)
    j1, j2 = s["joints"]["joint1"], s["joints"]["joint2"]
    assert j1["spool"]["saturated_fraction"] == pytest.approx(0.1)
    assert j2["spool"]["saturated_fraction"] == 1.0
    assert s["spool_saturated_fraction_any_joint"] == 1.0
    assert j1["spool"]["xs_max_abs_m"] == pytest.approx(xs_max)
    assert j1["spool"]["xs_req_max_abs_m"] == pytest.approx(2.0 * xs_max)
    assert (j1["pressures"]["above_Ps"], j1["pressures"]["below_Pr"]) == (True, False)
    assert (j2["pressures"]["above_Ps"], j2["pressures"]["below_Pr"]) == (False, True)
    assert j1["pressures"]["P1_max_Pa"] == cfg.model.hp.Ps + 1.0
    assert j1["pressures"]["P2_max_Pa"] == 4.0e6


def test_fault_events_from_controller_runs_and_plant_fault(cfg) -> None:  # type: ignore[no-untyped-def]
    tr = make_trace(1000, n_ok=900)
    tr.ctrl_status[100:110] = ctl.SINGULAR_INPUT_GAIN
    tr.ctrl_status[110:115] = ctl.STROKE_EXCEEDED  # a different code right after: a separate event
    tr.ctrl_status[400] = ctl.NON_FINITE
    tr.ctrl_status[895:900] = ctl.SINGULAR_JACOBIAN  # runs into the plant fault
    tr.plant_status[900] = plt_.STROKE_EXCEEDED
    events = fault_events(tr)
    controller = [(e["status"], e["start_s"], e["end_s"], e["samples"]) for e in events if e["source"] == "controller"]
    expected = [
        (ctl.SINGULAR_INPUT_GAIN, 0.100, 0.110, 10),
        (ctl.STROKE_EXCEEDED, 0.110, 0.115, 5),
        (ctl.NON_FINITE, 0.400, 0.401, 1),
        (ctl.SINGULAR_JACOBIAN, 0.895, 0.900, 5),
    ]
    assert [c[0] for c in controller] == [e[0] for e in expected]
    assert [c[3] for c in controller] == [e[3] for e in expected]
    assert_allclose([c[1:3] for c in controller], [e[1:3] for e in expected], atol=1e-12)
    assert events[0]["text"] == ctl.STATUS_TEXT[ctl.SINGULAR_INPUT_GAIN]
    (plant,) = [e for e in events if e["source"] == "plant"]
    assert plant["status"] == plt_.STROKE_EXCEEDED and plant["time_s"] == pytest.approx(0.9)
    assert "stroke" in plant["text"]
    s = summarize(tr, cfg)
    assert s["faulted"] is True and s["valid_samples"] == 900
    assert s["joints"]["joint1"]["settling_time_s"] is None  # ended early: cannot show it stays in the band
    assert s["joints"]["joint1"]["steady_window"]["samples"] == 400  # t in [0.5, 0.9)
    json.dumps(s, allow_nan=False)


def test_fault_free_summary_is_strict_json(cfg) -> None:  # type: ignore[no-untyped-def]
    s = summarize(make_trace(100), cfg)
    assert s["faults"] == [] and s["faulted"] is False
    assert json.loads(json.dumps(s, allow_nan=False)) == s


def test_bad_arguments_are_refused(cfg) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match="band_rad"):
        summarize(make_trace(10), cfg, band_rad=0.0)
    with pytest.raises(ValueError, match="window_fraction"):
        summarize(make_trace(10), cfg, window_fraction=1.0)


@pytest.mark.parametrize("parallel", [False, True])
def test_write_figures_writes_five_pngs_for_a_real_run(cfg, tmp_path: Path, parallel: bool) -> None:  # type: ignore[no-untyped-def]
    from hydraulic_ftc.figures import FIGURE_FILES, write_figures
    from hydraulic_ftc.simulation import simulate

    trace = simulate(cfg, 1.0)
    paths = write_figures(trace, cfg, tmp_path / "figures", parallel=parallel)
    assert [p.name for p in paths] == list(FIGURE_FILES)
    for p in paths:
        data = p.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000, p


def test_write_figures_marks_faults(cfg, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    from hydraulic_ftc.figures import write_figures

    tr = make_trace(1000, n_ok=900)
    tr.ctrl_status[100:200] = ctl.SINGULAR_INPUT_GAIN
    tr.plant_status[900] = plt_.NON_FINITE
    paths = write_figures(tr, cfg, tmp_path, parallel=False)
    assert all(p.stat().st_size > 10_000 for p in paths)


def _fault_trace() -> Trace:
    N = 1500
    e1 = np.zeros((N, 2))
    e1[:, 0] = 0.02 * np.exp(-np.arange(N) / 300.0) * np.cos(np.arange(N) / 50.0)
    e1[:, 1] = 1e-3 * np.sin(np.arange(N) / 20.0)
    tr = make_trace(N, e1, n_ok=1200)
    tr.ctrl_status[300:400] = ctl.SINGULAR_INPUT_GAIN
    tr.plant_status[1200] = plt_.NON_FINITE
    tr.state[:1200, 2 * N_JOINTS] = 11.0e6  # above Ps: the pressure panel widens its range
    return tr


def test_reused_figure_draws_the_same_pixels_as_a_fresh_one(cfg, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    from PIL import Image

    from hydraulic_ftc import figures

    tr = _fault_trace()
    reused = figures.write_figures(tr, cfg, tmp_path / "reused", parallel=False)
    fresh = [tmp_path / "fresh" / name for name in figures.FIGURE_FILES]
    fresh[0].parent.mkdir()
    for i in reversed(range(len(fresh))):  # each on its own new Figure
        figures._draw(tr, cfg, fresh, 1e-4, (i,))
    for a, b in zip(reused, fresh, strict=True):
        assert np.array_equal(np.asarray(Image.open(a)), np.asarray(Image.open(b))), a.name


def test_parallel_drawing_falls_back_when_the_helper_fails(cfg, tmp_path: Path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    import os

    from hydraulic_ftc import figures

    parent, real = os.getpid(), figures._FIGURES

    def fails_in_helper(*args):  # type: ignore[no-untyped-def]
        if os.getpid() != parent:
            raise RuntimeError("helper broke")
        return real[1](*args)

    monkeypatch.setattr(figures, "_FIGURES", (real[0], fails_in_helper, *real[2:]))
    paths = figures.write_figures(_fault_trace(), cfg, tmp_path, parallel=True)
    assert all(p.stat().st_size > 10_000 for p in paths)
