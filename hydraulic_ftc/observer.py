"""The finite-time velocity observer of Theorem 7, eq. (17), and its discretisation.

Discretisation: at sample k the observer integrates (17) over the last period
``[t_{k-1}, t_k]`` with ``substeps`` classical RK4 steps, the measured angles and
pressures interpolated linearly between samples k-1 and k (both are known at
t_k, so this is causal). The continuous observer is non-Lipschitz at zero error;
its discretisation error is measured against a 64x finer one in the tests.
"""

from __future__ import annotations

from typing import Any, NamedTuple

from hydraulic_ftc._numba import jit
from hydraulic_ftc.arm import Array, arm_dynamics
from hydraulic_ftc.controller import sig
from hydraulic_ftc.hydraulics import HydraulicParams
from hydraulic_ftc.linalg import rmatvec, solve


class ObserverGains(NamedTuple):
    """l1, l2 > 0 and sigma1 = sigma, sigma2 = 2 sigma - 1 with sigma in (1/2, 1]."""

    l1: float = 2.0
    l2: float = 5.0
    sigma1: float = 8.0 / 9.0
    sigma2: float = 7.0 / 9.0


@jit
def observer_derivative(
    x1h: Array, x2h: Array, x1: Array, P1: Array, P2: Array, ap: Any, hp: HydraulicParams, og: ObserverGains
) -> tuple[Array, Array]:
    """Right-hand side of (17): d/dt of the estimates (x1h [rad], x2h [rad/s])."""
    M, c, G, _, J = arm_dynamics(ap, x1, x2h)
    tau = rmatvec(J, hp.A1 * P1 - hp.A2 * P2)
    w1 = x1h - x1
    d1 = x2h - og.l1 * sig(w1, og.sigma1)
    d2 = solve(M, tau - c - G) - og.l2 * sig(w1, og.sigma2)
    return d1, d2


@jit
def observer_update(
    x1h: Array,
    x2h: Array,
    y_prev: Array,
    y: Array,
    dt: float,
    substeps: int,
    ap: Any,
    hp: HydraulicParams,
    og: ObserverGains,
) -> tuple[Array, Array]:
    """Advance the estimates over one period ``dt`` [s] to the newest sample.

    ``y_prev`` and ``y`` are (3, n) measurements ``[q, P1, P2]`` at the start and
    end of the period, interpolated linearly inside it.
    """
    h = dt / substeps
    for s in range(substeps):
        f0 = s / substeps
        fm = (s + 0.5) / substeps
        f1 = (s + 1.0) / substeps
        m0 = y_prev + f0 * (y - y_prev)
        mm = y_prev + fm * (y - y_prev)
        m1 = y_prev + f1 * (y - y_prev)
        a1, a2 = observer_derivative(x1h, x2h, m0[0], m0[1], m0[2], ap, hp, og)
        b1, b2 = observer_derivative(x1h + 0.5 * h * a1, x2h + 0.5 * h * a2, mm[0], mm[1], mm[2], ap, hp, og)
        c1, c2 = observer_derivative(x1h + 0.5 * h * b1, x2h + 0.5 * h * b2, mm[0], mm[1], mm[2], ap, hp, og)
        d1, d2 = observer_derivative(x1h + h * c1, x2h + h * c2, m1[0], m1[1], m1[2], ap, hp, og)
        x1h = x1h + (h / 6.0) * (a1 + 2.0 * b1 + 2.0 * c1 + d1)
        x2h = x2h + (h / 6.0) * (a2 + 2.0 * b2 + 2.0 * c2 + d2)
    return x1h, x2h
