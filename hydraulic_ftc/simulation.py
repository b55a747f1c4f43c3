"""The offline closed loop: plant, observer, trajectory and controller in one process.

The order of operations per sample k (t_k = k * period) is the node graph's:
the plant's measurement y_k = (q, P1, P2) goes to the observer, which advances
its estimate over [t_{k-1}, t_k]; the controller turns y_k, the estimate and the
reference r_k into u_k; the plant integrates [t_k, t_{k+1}] with u_k held.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from hydraulic_ftc import plant as plt_
from hydraulic_ftc._numba import jit
from hydraulic_ftc.arm import Array
from hydraulic_ftc.config import Config
from hydraulic_ftc.controller import FtcGains, ftc_law
from hydraulic_ftc.hydraulics import HydraulicParams
from hydraulic_ftc.observer import ObserverGains, observer_update
from hydraulic_ftc.plant import ValveParams, joint_torque, plant_step


@jit
def measurement(x: Array, n: int) -> Array:
    """(3, n) ``[q, P1, P2]``: what the sensors give (no velocity)."""
    y = np.empty((3, n))
    y[0] = x[0:n]
    y[1] = x[2 * n : 3 * n]
    y[2] = x[3 * n : 4 * n]
    return y


@jit
def closed_loop(
    x0: Array,
    refs: Array,
    dt: float,
    plant_substeps: int,
    observer_substeps: int,
    ap: Any,
    hp: HydraulicParams,
    vp: ValveParams,
    yL_ref: Array,
    gains: FtcGains,
    og: ObserverGains,
    k_start: int,
    k_stop: int,
    state: Array,
    xhat: Array,
    ctrl: Array,
    ctrl_status: Array,
    plant_status: Array,
    tau: Array,
) -> int:
    """Run samples ``k_start <= k < k_stop``, filling the preallocated logs in place.

    ``state[k]`` is the plant state at t_k, ``xhat[k]`` the estimate [x1h, x2h],
    ``ctrl[k]`` holds ``[u, xs, e1, e2, xi, v]`` (6, n), ``tau[k]`` the joint
    torque J^T F [N m]. Returns the index of the
    first sample whose plant step failed (stroke, non-finite), else ``k_stop``.
    Chunked calls let the caller show progress.
    """
    n = refs.shape[2]
    y_prev = measurement(state[max(k_start - 1, 0)], n)
    for k in range(k_start, k_stop):
        x = state[k]
        y = measurement(x, n)
        if k == 0:
            xhat[0, 0:n] = y[0]
            xhat[0, n : 2 * n] = 0.0
        else:
            x1h, x2h = observer_update(
                xhat[k - 1, 0:n], xhat[k - 1, n : 2 * n], y_prev, y, dt, observer_substeps, ap, hp, og
            )
            xhat[k, 0:n] = x1h
            xhat[k, n : 2 * n] = x2h
        u, xs, e1, e2, xi, v, status = ftc_law(y[0], xhat[k, n : 2 * n], y[1], y[2], refs[k], ap, hp, vp, gains, yL_ref)
        ctrl[k, 0] = u
        ctrl[k, 1] = xs
        ctrl[k, 2] = e1
        ctrl[k, 3] = e2
        ctrl[k, 4] = xi
        ctrl[k, 5] = v
        ctrl_status[k] = status
        tau[k] = joint_torque(x, ap, hp)
        y_prev = y
        if k + 1 < state.shape[0]:
            x_next, pstatus = plant_step(x, u, dt, plant_substeps, ap, hp, vp, yL_ref)
            state[k + 1] = x_next
            plant_status[k + 1] = pstatus
            if pstatus != plt_.OK:
                return k + 1
    return k_stop


@dataclass
class Trace:
    """The logs of one run, one row per sample; see :func:`closed_loop` for the layout."""

    t: Array  # [s]
    stamps_ns: Array  # int64, k * period_ns
    state: Array  # (N, 5n) q, qd, P1, P2, xs
    xhat: Array  # (N, 2n) x1h, x2h
    ctrl: Array  # (N, 6, n) u, xs_req, e1, e2, xi, v
    refs: Array  # (N, 4, n)
    ctrl_status: Array  # (N,) int
    plant_status: Array  # (N,) int
    tau: Array  # (N, n) joint torque J^T F [N m]
    n_ok: int  # samples before a plant fault (N when none)

    @property
    def n(self) -> int:
        return self.refs.shape[2]


def simulate(
    cfg: Config, duration: float, progress: Callable[[int, int], None] | None = None, chunk: int = 2000
) -> Trace:
    """Run the closed loop for ``duration`` [s]; ``progress(done, total)`` is called per chunk."""
    m = cfg.model
    n = m.n
    N = round(duration / m.dt)
    stamps = np.arange(N, dtype=np.int64) * m.period_ns
    t = stamps * 1e-9
    refs = cfg.trajectory.samples(t)
    state = np.full((N, 5 * n), np.nan)
    state[0] = cfg.plant.x0
    xhat = np.full((N, 2 * n), np.nan)
    ctrl = np.full((N, 6, n), np.nan)
    ctrl_status = np.zeros(N, dtype=np.int64)
    plant_status = np.zeros(N, dtype=np.int64)
    tau = np.full((N, n), np.nan)
    stop = N
    for k0 in range(0, N, chunk):
        k1 = min(k0 + chunk, N)
        stop = closed_loop(
            cfg.plant.x0,
            refs,
            m.dt,
            cfg.plant.substeps,
            cfg.observer.substeps,
            m.arm.params,
            m.hp,
            m.vp,
            m.yL_ref,
            cfg.controller.gains,
            cfg.observer.gains,
            k0,
            k1,
            state,
            xhat,
            ctrl,
            ctrl_status,
            plant_status,
            tau,
        )
        if progress is not None:
            progress(k1, N)
        if stop < k1:
            break
    return Trace(t, stamps, state, xhat, ctrl, refs, ctrl_status, plant_status, tau, stop if stop < N else N)
