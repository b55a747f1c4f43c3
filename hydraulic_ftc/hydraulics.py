"""Single-rod cylinders behind a four-way servo valve (eq. 6-8, with the model notes' errata).

Every function works per joint on vectors of length n. Sign convention: ``xs > 0``
opens supply to the cap-side chamber (P1, area A1) and extends the cylinder.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from hydraulic_ftc._numba import jit
from hydraulic_ftc.arm import Array


class HydraulicParams(NamedTuple):
    """Section 5 of the paper plus the choices the paper leaves out (SI units)."""

    beta_e: float = 6.013e8  # effective bulk modulus [Pa]
    Ps: float = 1.034e7  # supply pressure [Pa]
    Pr: float = 0.0  # return pressure [Pa]
    kq: float = 4.835e-4  # flow gain Cd w / sqrt(rho) [m^2 / sqrt(kg/m^3)]
    A1: float = 2.463e-3  # cap-side piston area [m^2]
    A2: float = 1.455e-3  # rod-side piston area [m^2]
    V10: float = 7.239e-4  # cap-side volume at q_ref [m^3]
    V20: float = 5.021e-4  # rod-side volume at q_ref [m^3]
    Ctm: float = 3.0e-12  # internal leakage [m^5/(N s)]
    dp0: float = 1.0e4  # regularisation pressure drop of the orifice root [Pa]


@jit
def reg_root(dp: float, dp0: float) -> float:
    """Signed square root sgn(dp) sqrt(|dp|), regularised below ``dp0`` [Pa] like Modelica's regRoot."""
    return dp / (dp * dp + dp0 * dp0) ** 0.25


@jit
def orifice_roots(positive: bool, P1: float, P2: float, hp: HydraulicParams) -> tuple[float, float]:
    """phi1, phi2 [sqrt(Pa)] of eq. (7), signed so that flow follows the pressure drop."""
    if positive:
        return reg_root(hp.Ps - P1, hp.dp0), reg_root(P2 - hp.Pr, hp.dp0)
    return reg_root(P1 - hp.Pr, hp.dp0), reg_root(hp.Ps - P2, hp.dp0)


@jit
def chamber_volumes(y: Array, hp: HydraulicParams) -> tuple[Array, Array]:
    """V1, V2 [m^3] at piston displacement ``y = yL(q) - yL(q_ref)`` [m]."""
    return hp.V10 + hp.A1 * y, hp.V20 - hp.A2 * y


@jit
def stroke_limits(hp: HydraulicParams) -> tuple[float, float]:
    """The displacements [m] at which V1 and V2 reach zero: y must stay strictly inside."""
    return -hp.V10 / hp.A1, hp.V20 / hp.A2


@jit
def pressure_rates(
    xs: Array, P1: Array, P2: Array, V1: Array, V2: Array, yd: Array, hp: HydraulicParams
) -> tuple[Array, Array]:
    """dP1/dt, dP2/dt [Pa/s] of eq. (6) for spool ``xs`` [m] and piston speed ``yd`` [m/s]."""
    n = xs.shape[0]
    dP1 = np.empty(n)
    dP2 = np.empty(n)
    for i in range(n):
        phi1, phi2 = orifice_roots(xs[i] >= 0.0, P1[i], P2[i], hp)
        leak = hp.Ctm * (P1[i] - P2[i])
        Q1 = hp.kq * xs[i] * phi1
        Q2 = hp.kq * xs[i] * phi2
        dP1[i] = hp.beta_e / V1[i] * (Q1 - hp.A1 * yd[i] - leak)
        dP2[i] = hp.beta_e / V2[i] * (hp.A2 * yd[i] + leak - Q2)
    return dP1, dP2


@jit
def force_rate_split(
    P1: Array, P2: Array, V1: Array, V2: Array, yd: Array, positive: Array, hp: HydraulicParams
) -> tuple[Array, Array]:
    """dF/dt = drift + b * xs for F = A1 P1 - A2 P2 [N].

    Returns ``drift`` [N/s] and the input gain ``b`` [N/(s m)] for the spool
    direction ``positive`` (per joint). b > 0 while the pressures lie in (Pr, Ps).
    """
    n = P1.shape[0]
    drift = np.empty(n)
    b = np.empty(n)
    for i in range(n):
        leak = hp.Ctm * (P1[i] - P2[i])
        drift[i] = -hp.beta_e * (
            (hp.A1 * hp.A1 / V1[i] + hp.A2 * hp.A2 / V2[i]) * yd[i] + (hp.A1 / V1[i] + hp.A2 / V2[i]) * leak
        )
        phi1, phi2 = orifice_roots(positive[i], P1[i], P2[i], hp)
        b[i] = hp.beta_e * hp.kq * (hp.A1 * phi1 / V1[i] + hp.A2 * phi2 / V2[i])
    return drift, b


def max_force(hp: HydraulicParams) -> tuple[float, float]:
    """The range [N] of F = A1 P1 - A2 P2 over P1, P2 in [Pr, Ps]."""
    return hp.A1 * hp.Pr - hp.A2 * hp.Ps, hp.A1 * hp.Ps - hp.A2 * hp.Pr


def split_force(F: Array, pressure_sum: float, hp: HydraulicParams) -> tuple[Array, Array]:
    """Chamber pressures [Pa] giving force ``F`` [N] with ``P1 + P2 = pressure_sum``.

    ``pressure_sum = Ps + Pr`` balances the valve's authority in both directions:
    then Ps - P1 = P2 - Pr and P1 - Pr = Ps - P2.
    """
    F = np.asarray(F, dtype=np.float64)
    P1 = (F + hp.A2 * pressure_sum) / (hp.A1 + hp.A2)
    return P1, pressure_sum - P1
