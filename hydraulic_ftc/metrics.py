"""The run summary: settling, steady-state accuracy, pressures, spool use and faults of one Trace.

Definitions (all per joint, on the TRUE plant state, not the observer's estimate):

- ``e1 = q - q_d`` [rad], ``e2 = qd - dq_d`` [rad/s].
- Settling time: the first sample time t_s after which ``|e1| <= band`` holds
  for every remaining sample of the run. A run that ends outside the band, or
  ends early with a plant fault (rows after the fault are NaN, so "stays in
  the band" cannot be shown), has no settling time (``None``).
- Steady-state window: the fixed window ``t >= window_fraction * duration``
  (default the second half of the run), the same for every joint and every
  run of the same length, so runs can be compared. The same statistics over
  ``t >= t_s`` are reported as well (``None`` when the joint did not settle).
- Spool saturation: a sample saturates a joint when the law asks for
  ``|xs_req| > xs_max``; the fraction is over the samples with a finite request.
- Faults: each run of consecutive samples with the same non-zero controller
  status is one event ``[start_s, end_s)``, ``end_s`` being the time of the
  first sample after the run; each non-zero plant status is one event at
  ``time_s``.

Every float in the summary is a Python float or ``None`` (for NaN, or a value
that does not exist), so ``json.dumps(summary, allow_nan=False)`` works.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from hydraulic_ftc import controller as ctl
from hydraulic_ftc import plant as plt_

if TYPE_CHECKING:
    from hydraulic_ftc.arm import Array
    from hydraulic_ftc.config import Config
    from hydraulic_ftc.simulation import Trace

DEFAULT_BAND_RAD = 1.0e-4
DEFAULT_WINDOW_FRACTION = 0.5

# plant.py names its status codes but has no texts for them.
PLANT_STATUS_TEXT = {
    plt_.OK: "ok",
    plt_.STROKE_EXCEEDED: "a cylinder left its stroke (a chamber volume is no longer positive)",
    plt_.NON_FINITE: "the plant state became non-finite",
}


def _float(x: Any) -> float | None:
    """A JSON-safe float: ``None`` for NaN/inf."""
    x = float(x)
    return x if np.isfinite(x) else None


def period_s(trace: Trace) -> float:
    """Sample period [s] (0 for a single-sample trace)."""
    stamps = trace.stamps_ns
    return float(stamps[1] - stamps[0]) / 1e9 if stamps.shape[0] > 1 else 0.0


def duration_s(trace: Trace) -> float:
    """Length of the run [s]: samples times period, so the last sample is at duration - period.

    Taken from the integer stamps, so a 20 s run is 20.0 s, not 20.000000000000004.
    """
    stamps = trace.stamps_ns
    if stamps.shape[0] < 2:
        return float(trace.t[0]) if trace.t.shape[0] else 0.0
    return float(stamps[-1] + (stamps[1] - stamps[0])) / 1e9


def times_s(trace: Trace) -> Array:
    """Sample times [s] from the integer stamps: k * period exactly rounded (t = k * 1e-9 * ns is not)."""
    return trace.stamps_ns / 1e9


def tracking_errors(trace: Trace) -> tuple[Array, Array]:
    """(N, n) ``e1 = q - q_d`` [rad] and ``e2 = qd - dq_d`` [rad/s] from the true state; NaN after a fault."""
    n = trace.n
    e1 = trace.state[:, 0:n] - trace.refs[:, 0]
    e2 = trace.state[:, n : 2 * n] - trace.refs[:, 1]
    e1[trace.n_ok :] = np.nan
    e2[trace.n_ok :] = np.nan
    return e1, e2


def observer_errors(trace: Trace) -> tuple[Array, Array]:
    """(N, n) observation errors ``x1h - q`` [rad] and ``x2h - qd`` [rad/s]; NaN after a fault."""
    n = trace.n
    w1 = trace.xhat[:, 0:n] - trace.state[:, 0:n]
    w2 = trace.xhat[:, n : 2 * n] - trace.state[:, n : 2 * n]
    w1[trace.n_ok :] = np.nan
    w2[trace.n_ok :] = np.nan
    return w1, w2


def settling_times(t: Array, e1: Array, band: float) -> list[float | None]:
    """Per column of ``e1`` (N, n) [rad]: first time [s] after which ``|e1| <= band`` to the end, else None.

    NaN counts as outside the band, so a run cut short by a fault never settles.
    """
    inside = np.abs(e1) <= band  # NaN compares False
    out: list[float | None] = []
    for j in range(e1.shape[1]):
        outside = np.flatnonzero(~inside[:, j])
        if outside.size == 0:
            out.append(float(t[0]) if t.size else None)
        elif outside[-1] + 1 < t.size:
            out.append(float(t[outside[-1] + 1]))
        else:
            out.append(None)
    return out


def _window_stats(mask: Array, e1: Array, e2: Array, w1: Array, w2: Array) -> dict[str, Any]:
    """Accuracy over the samples where ``mask`` (N,) holds and the state is valid, for one joint's columns."""
    ok = mask & np.isfinite(e1)
    if not ok.any():
        return {
            "samples": 0,
            "e1_max_abs_rad": None,
            "e1_rms_rad": None,
            "e2_max_abs_rad_s": None,
            "observer_x1_error_max_abs_rad": None,
            "observer_x2_error_max_abs_rad_s": None,
        }
    return {
        "samples": int(ok.sum()),
        "e1_max_abs_rad": _float(np.max(np.abs(e1[ok]))),
        "e1_rms_rad": _float(np.sqrt(np.mean(e1[ok] ** 2))),
        "e2_max_abs_rad_s": _float(np.max(np.abs(e2[ok]))),
        "observer_x1_error_max_abs_rad": _float(np.nanmax(np.abs(w1[ok]))),
        "observer_x2_error_max_abs_rad_s": _float(np.nanmax(np.abs(w2[ok]))),
    }


def fault_events(trace: Trace) -> list[dict[str, Any]]:
    """Controller fault runs and plant faults, in time order; see the module docstring for the fields."""
    t = times_s(trace)
    N = t.shape[0]
    dt = period_s(trace)
    events: list[dict[str, Any]] = []
    # Samples at and after n_ok were never handed to the controller.
    status = np.asarray(trace.ctrl_status[: trace.n_ok])
    if status.size:
        change = np.flatnonzero(np.diff(status)) + 1
        starts = np.concatenate(([0], change))
        ends = np.concatenate((change, [status.size]))
        for a, b in zip(starts, ends, strict=True):
            code = int(status[a])
            # Negative codes are not faults: a graph bag has no command for that sample (see run_reader).
            if code > ctl.OK:
                events.append(
                    {
                        "source": "controller",
                        "status": code,
                        "text": ctl.STATUS_TEXT.get(code, f"unknown controller status {code}"),
                        "start_s": float(t[a]),
                        "end_s": float(t[b]) if b < N else float(t[b - 1] + dt),
                        "samples": int(b - a),
                    }
                )
    for k in np.flatnonzero(np.asarray(trace.plant_status) != plt_.OK):
        code = int(trace.plant_status[k])
        events.append(
            {
                "source": "plant",
                "status": code,
                "text": PLANT_STATUS_TEXT.get(code, f"unknown plant status {code}"),
                "time_s": float(t[k]),
            }
        )
    events.sort(key=lambda e: e.get("start_s", e.get("time_s", 0.0)))
    return events


def summarize(
    trace: Trace,
    cfg: Config,
    band_rad: float = DEFAULT_BAND_RAD,
    window_fraction: float = DEFAULT_WINDOW_FRACTION,
) -> dict[str, Any]:
    """A JSON-serialisable summary of one run.

    Parameters
    ----------
    trace : the run, from :func:`hydraulic_ftc.simulation.simulate`
    cfg : the configuration it ran with (joint names, Ps, Pr, xs_max)
    band_rad : settling band on ``|e1|`` [rad]
    window_fraction : the steady-state window is ``t >= window_fraction * duration``

    Returns
    -------
    dict
        Run-level keys (``duration_s``, ``samples``, ``valid_samples``,
        ``settling_band_rad``, ``steady_window_start_s``, ``settled``,
        ``faulted``, ``faults``) and ``joints``: one entry per joint name with
        ``settling_time_s``, ``steady_window`` and ``after_settling`` accuracy
        blocks, ``pressures`` and ``spool``. Units are in the key names.
    """
    if not 0.0 <= window_fraction < 1.0:
        raise ValueError(f"window_fraction = {window_fraction!r}: must be in [0, 1)")
    if not band_rad > 0.0:
        raise ValueError(f"band_rad = {band_rad!r}: must be > 0")
    n = trace.n
    t = times_s(trace)
    hp, vp = cfg.model.hp, cfg.model.vp
    T = duration_s(trace)
    e1, e2 = tracking_errors(trace)
    w1, w2 = observer_errors(trace)
    ts = settling_times(t, e1, band_rad)
    window_start = window_fraction * T
    in_window = t >= window_start - 1e-12 * max(T, 1.0)
    valid = np.arange(t.shape[0]) < trace.n_ok
    P1 = trace.state[:, 2 * n : 3 * n]
    P2 = trace.state[:, 3 * n : 4 * n]
    xs = trace.state[:, 4 * n : 5 * n]
    xs_req = trace.ctrl[:, 1]
    names = list(cfg.model.arm.joint_names)

    joints: dict[str, Any] = {}
    any_saturated = np.zeros(t.shape[0], dtype=bool)
    requested = np.zeros(t.shape[0], dtype=bool)
    for j, name in enumerate(names):
        cols = (e1[:, j], e2[:, j], w1[:, j], w2[:, j])
        after = _window_stats(t >= ts[j], *cols) if ts[j] is not None else None
        p1, p2 = P1[valid, j], P2[valid, j]
        has_p = p1.size > 0
        req = xs_req[valid, j]
        finite = np.isfinite(req)
        sat = np.abs(req) > vp.xs_max  # NaN compares False
        any_saturated[: trace.n_ok] |= sat
        requested[: trace.n_ok] |= finite
        joints[name] = {
            "settling_time_s": ts[j],
            "steady_window": _window_stats(in_window, *cols),
            "after_settling": after,
            "pressures": {
                "P1_max_Pa": _float(np.nanmax(p1)) if has_p else None,
                "P1_min_Pa": _float(np.nanmin(p1)) if has_p else None,
                "P2_max_Pa": _float(np.nanmax(p2)) if has_p else None,
                "P2_min_Pa": _float(np.nanmin(p2)) if has_p else None,
                "above_Ps": bool(np.any(p1 > hp.Ps) or np.any(p2 > hp.Ps)),
                "below_Pr": bool(np.any(p1 < hp.Pr) or np.any(p2 < hp.Pr)),
            },
            "spool": {
                "xs_max_abs_m": _float(np.nanmax(np.abs(xs[valid, j]))) if has_p else None,
                "xs_req_max_abs_m": _float(np.nanmax(np.abs(req))) if finite.any() else None,
                "saturated_fraction": float(sat.sum() / finite.sum()) if finite.any() else 0.0,
            },
            "torque_max_abs_N_m": _float(np.nanmax(np.abs(trace.tau[valid, j]))) if has_p else None,
        }

    faults = fault_events(trace)
    return {
        "duration_s": T,
        "rate_hz": float(cfg.model.rate_hz),
        "samples": int(t.shape[0]),
        "valid_samples": int(trace.n_ok),
        "samples_without_command": int(np.sum(np.asarray(trace.ctrl_status[: trace.n_ok]) < 0)),
        "settling_band_rad": float(band_rad),
        "steady_window_start_s": float(window_start),
        "Ps_Pa": float(hp.Ps),
        "Pr_Pa": float(hp.Pr),
        "xs_limit_m": float(vp.xs_max),
        "settled": all(s is not None for s in ts),
        "faulted": bool(faults),
        "spool_saturated_fraction_any_joint": float(any_saturated.sum() / requested.sum()) if requested.any() else 0.0,
        "joints": joints,
        "faults": faults,
    }
