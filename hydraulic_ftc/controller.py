"""The finite-time output-feedback position controller: Theorem 6 with eq. (20)/(21).

With ``xi = qdd - qdd_d`` the error system is the triple integrator
``e1' = e2, e2' = xi, xi' = phi1 + phi2 xs`` (13). The law makes
``xi' = v = -k1 sig^a1(e1) - k2 sig^a2(e2) - k3 sig^a3(xi)`` (Lemma 2), using the
exact time derivative of the model acceleration (the paper's ``phi1`` is
misprinted; see the model notes). Velocities are the observer's estimates.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from hydraulic_ftc._numba import jit
from hydraulic_ftc.arm import Array, arm_derivatives, arm_dynamics
from hydraulic_ftc.hydraulics import HydraulicParams, chamber_volumes, force_rate_split
from hydraulic_ftc.linalg import matvec, rmatvec, solve, solve_transposed
from hydraulic_ftc.plant import ValveParams

# Status codes of ftc_law; the safe output (xs = 0) goes with every non-OK code.
OK = 0
SINGULAR_JACOBIAN = 1
SINGULAR_INPUT_GAIN = 2
STROKE_EXCEEDED = 3
NON_FINITE = 4
STATUS_TEXT = {
    OK: "ok",
    SINGULAR_JACOBIAN: "cylinder Jacobian near singular: the valve cannot move the joint",
    SINGULAR_INPUT_GAIN: "valve input gain b <= b_min: a chamber pressure is outside (Pr, Ps)",
    STROKE_EXCEEDED: "a cylinder is outside its stroke",
    NON_FINITE: "non-finite input or result",
}


class FtcGains(NamedTuple):
    """Gains ``k1, k2, k3`` and exponents ``a1, a2, a3`` of Lemma 2, plus the fault thresholds."""

    k1: float = 4.0
    k2: float = 9.0
    k3: float = 4.5
    a1: float = 4.0 / 7.0
    a2: float = 2.0 / 3.0
    a3: float = 4.0 / 5.0
    j_min: float = 1.0e-3  # smallest |J_ii| [m/rad] accepted before SINGULAR_JACOBIAN
    b_min: float = 1.0  # smallest input gain b [N/(s m)] accepted before SINGULAR_INPUT_GAIN


def lemma2_exponents(alpha: float) -> tuple[float, float, float]:
    """alpha1, alpha2, alpha3 of Lemma 2 for n = 3, alpha3 = alpha and alpha4 = 1."""
    a3 = alpha
    a2 = a3 * 1.0 / (2.0 * 1.0 - a3)
    a1 = a2 * a3 / (2.0 * a3 - a2)
    return a1, a2, a3


@jit
def sig(x: Array, a: float) -> Array:
    """sig^a(x) = sign(x) |x|^a, elementwise."""
    return np.sign(x) * np.abs(x) ** a


class FtcOutput(NamedTuple):
    """What one controller update returns; per joint (n,) unless noted."""

    u: Array  # valve command [command unit]; ks u is the spool target [m]
    xs: Array  # spool displacement asked for, before saturation [m]
    e1: Array  # position error q - q_d [rad]
    e2: Array  # velocity error qd_hat - qd_d [rad/s]
    xi: Array  # acceleration error [rad/s^2]
    v: Array  # commanded xi' [rad/s^3]
    status: int


@jit
def ftc_law(
    q: Array,
    qd: Array,
    P1: Array,
    P2: Array,
    ref: Array,
    ap: Any,
    hp: HydraulicParams,
    vp: ValveParams,
    gains: FtcGains,
    yL_ref: Array,
) -> tuple[Array, Array, Array, Array, Array, Array, int]:
    """One update of eq. (20)/(21).

    Parameters
    ----------
    q, qd : measured angles [rad] and estimated velocities [rad/s], (n,)
    P1, P2 : measured chamber pressures [Pa], (n,)
    ref : (4, n) reference q_d and its first three time derivatives
    ap, hp, vp : arm, hydraulic and valve parameters
    gains : FtcGains
    yL_ref : cylinder lengths at the neutral configuration q_ref [m], (n,)

    Returns
    -------
    u, xs, e1, e2, xi, v, status
        ``u`` is the saturated valve command; ``xs`` the unsaturated spool
        displacement the law asks for. Any non-OK status comes with u = 0.
    """
    n = q.shape[0]
    zero = np.zeros(n)
    e1 = q - ref[0]
    e2 = qd - ref[1]
    inputs_finite = np.all(np.isfinite(q)) and np.all(np.isfinite(qd)) and np.all(np.isfinite(ref))
    if not (inputs_finite and np.all(np.isfinite(P1)) and np.all(np.isfinite(P2))):
        return zero, zero, e1, e2, zero, zero, NON_FINITE
    M, c, G, yL, J = arm_dynamics(ap, q, qd)
    for i in range(n):
        # "not >=" also catches a nan/inf J, e.g. a cylinder of zero length at q2 = pi when a21 = a22.
        if not abs(J[i, i]) >= gains.j_min or not np.isfinite(J[i, i]):
            return zero, zero, e1, e2, zero, zero, SINGULAR_JACOBIAN
    dM, dc_dq, dc_dqd, dG, dJ = arm_derivatives(ap, q, qd)
    F = hp.A1 * P1 - hp.A2 * P2
    qdd = solve(M, rmatvec(J, F) - c - G)
    xi = qdd - ref[2]
    v = -gains.k1 * sig(e1, gains.a1) - gains.k2 * sig(e2, gains.a2) - gains.k3 * sig(xi, gains.a3)
    if not np.all(np.isfinite(v)):
        return zero, zero, e1, e2, xi, v, NON_FINITE
    V1, V2 = chamber_volumes(yL - yL_ref, hp)
    for i in range(n):
        if V1[i] <= 0.0 or V2[i] <= 0.0:
            return zero, zero, e1, e2, xi, v, STROKE_EXCEEDED
    # M qddd = d/dt(J^T F) - d/dt(C qd + G) - Mdot qdd, with d/dt(J^T F) = Jdot^T F + J^T Fdot.
    Mdot = np.zeros((n, n))
    Jdot = np.zeros((n, n))
    for k in range(n):
        Mdot += dM[k] * qd[k]
        Jdot += dJ[k] * qd[k]
    hdot = matvec(dc_dq, qd) + matvec(dc_dqd, qdd) + matvec(dG, qd)
    rhs = matvec(M, ref[3] + v) + matvec(Mdot, qdd) + hdot - rmatvec(Jdot, F)
    Fdot = solve_transposed(J, rhs)
    yd = matvec(J, qd)
    Fdrift, _ = force_rate_split(P1, P2, V1, V2, yd, np.ones(n, dtype=np.bool_), hp)
    Z = Fdot - Fdrift
    _, b = force_rate_split(P1, P2, V1, V2, yd, Z >= 0.0, hp)
    for i in range(n):
        if not b[i] > gains.b_min:
            return zero, zero, e1, e2, xi, v, SINGULAR_INPUT_GAIN
    xs = Z / b
    u = np.minimum(np.maximum(xs, -vp.xs_max), vp.xs_max) / vp.ks
    return u, xs, e1, e2, xi, v, OK
