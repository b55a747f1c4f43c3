"""The plant: rigid arm + cylinders + servo valve, and its fixed-step integrator.

State ``x`` (5n,) = ``[q, qd, P1, P2, xs]`` in [rad, rad/s, Pa, Pa, m]; input
``u`` (n,) valve command (spool displacement ``ks * u`` [m] at steady state).
The control period holds ``u`` (zero-order hold) and the integrator takes
``substeps`` classical Runge-Kutta steps inside it.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from hydraulic_ftc._numba import jit
from hydraulic_ftc.arm import Array, arm_dynamics
from hydraulic_ftc.hydraulics import HydraulicParams, chamber_volumes, pressure_rates
from hydraulic_ftc.linalg import matvec, rmatvec, solve

# Status codes shared by the plant kernels and their Python wrappers.
OK = 0
STROKE_EXCEEDED = 1
NON_FINITE = 2


class ValveParams(NamedTuple):
    """Servo valve (8): ``tau_s xs' = -xs + ks u`` with ``|xs| <= xs_max``."""

    tau_s: float = 0.0  # time constant [s]; 0 means xs = ks u
    ks: float = 1.0  # valve gain [m per command unit]
    xs_max: float = 1.0e-3  # spool travel limit [m]


@jit
def spool_target(u: Array, vp: ValveParams) -> Array:
    """The saturated steady-state spool position ks u [m]."""
    return np.minimum(np.maximum(vp.ks * u, -vp.xs_max), vp.xs_max)


@jit
def plant_derivative(
    x: Array, u: Array, ap: Any, hp: HydraulicParams, vp: ValveParams, yL_ref: Array
) -> tuple[Array, int]:
    """dx/dt of the plant, and a status code (OK or STROKE_EXCEEDED)."""
    n = u.shape[0]
    q = x[0:n]
    qd = x[n : 2 * n]
    P1 = x[2 * n : 3 * n]
    P2 = x[3 * n : 4 * n]
    if vp.tau_s > 0.0:
        xs = x[4 * n : 5 * n]
    else:
        xs = spool_target(u, vp)
    M, c, G, yL, J = arm_dynamics(ap, q, qd)
    V1, V2 = chamber_volumes(yL - yL_ref, hp)
    status = OK
    for i in range(n):
        if V1[i] <= 0.0 or V2[i] <= 0.0:
            status = STROKE_EXCEEDED
    F = hp.A1 * P1 - hp.A2 * P2
    qdd = solve(M, rmatvec(J, F) - c - G)
    dP1, dP2 = pressure_rates(xs, P1, P2, V1, V2, matvec(J, qd), hp)
    dx = np.empty(5 * n)
    dx[0:n] = qd
    dx[n : 2 * n] = qdd
    dx[2 * n : 3 * n] = dP1
    dx[3 * n : 4 * n] = dP2
    if vp.tau_s > 0.0:
        dx[4 * n : 5 * n] = (spool_target(u, vp) - xs) / vp.tau_s
    else:
        dx[4 * n : 5 * n] = 0.0
    return dx, status


@jit
def _axpy(x: Array, a: float, k: Array) -> Array:
    """x + a k in one allocation."""
    out = np.empty_like(x)
    for i in range(x.shape[0]):
        out[i] = x[i] + a * k[i]
    return out


@jit
def plant_step(
    x: Array,
    u: Array,
    dt: float,
    substeps: int,
    ap: Any,
    hp: HydraulicParams,
    vp: ValveParams,
    yL_ref: Array,
) -> tuple[Array, int]:
    """Advance the plant by one control period ``dt`` [s] with ``u`` held.

    Classical RK4, ``substeps`` per period. Returns the new state and the
    first non-OK status met (the state is still advanced, so a caller can
    record the fault and decide).
    """
    n = u.shape[0]
    h = dt / substeps
    status = OK
    for _ in range(substeps):
        k1, s1 = plant_derivative(x, u, ap, hp, vp, yL_ref)
        k2, s2 = plant_derivative(_axpy(x, 0.5 * h, k1), u, ap, hp, vp, yL_ref)
        k3, s3 = plant_derivative(_axpy(x, 0.5 * h, k2), u, ap, hp, vp, yL_ref)
        k4, s4 = plant_derivative(_axpy(x, h, k3), u, ap, hp, vp, yL_ref)
        x_new = np.empty_like(x)
        for i in range(x.shape[0]):
            x_new[i] = x[i] + (h / 6.0) * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
        x = x_new
        if status == OK:
            status = max(s1, s2, s3, s4)
    if vp.tau_s <= 0.0:
        x[4 * n : 5 * n] = spool_target(u, vp)
    if status == OK and not np.all(np.isfinite(x)):
        status = NON_FINITE
    return x, status


@jit
def joint_torque(x: Array, ap: Any, hp: HydraulicParams) -> Array:
    """tau = J^T (A1 P1 - A2 P2) [N m] at plant state ``x``."""
    n = x.shape[0] // 5
    _, _, _, _, J = arm_dynamics(ap, x[0:n], x[n : 2 * n])
    return rmatvec(J, hp.A1 * x[2 * n : 3 * n] - hp.A2 * x[3 * n : 4 * n])


def pack_state(q: Array, qd: Array, P1: Array, P2: Array, xs: Array) -> Array:
    """Concatenate the plant state (5n,)."""
    return np.concatenate([q, qd, P1, P2, xs]).astype(np.float64)


def unpack_state(x: Array) -> tuple[Array, Array, Array, Array, Array]:
    """Split the plant state into q, qd, P1, P2, xs (views)."""
    n = x.shape[-1] // 5
    return tuple(x[..., i * n : (i + 1) * n] for i in range(5))  # type: ignore[return-value]
