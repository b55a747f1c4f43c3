"""The paper's two-link arm (Section 5) with its two cylinders."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
from numba import types
from numba.extending import overload

from hydraulic_ftc._numba import jit
from hydraulic_ftc.arm import ArmModel, Array, arm_derivatives, arm_dynamics


class TwoLinkParams(NamedTuple):
    """Section 5 of the paper; lengths [m], masses [kg], inertias [kg m^2], g [m/s^2]."""

    l1: float = 3.2
    lc1: float = 1.6
    l2: float = 2.6
    lc2: float = 1.3
    I1: float = 516.3
    I2: float = 323.2
    m1: float = 300.0
    m2: float = 220.0
    mp: float = 200.0
    a11: float = 0.4
    a12: float = 0.4
    a21: float = 0.4
    a22: float = 0.4
    h: float = 0.3
    g: float = 9.8


@jit
def _constants(p: Any) -> tuple[float, float, float, float, float]:
    # M11 = a + 2 b cos q2, M12 = d + b cos q2, M22 = d
    b = p.m2 * p.l1 * p.lc2 + p.mp * p.l1 * p.l2
    d = p.m2 * p.lc2**2 + p.I2 + p.mp * p.l2**2
    a = p.m1 * p.lc1**2 + p.I1 + p.m2 * (p.l1**2 + p.lc2**2) + p.I2 + p.mp * (p.l1**2 + p.l2**2)
    g1 = (p.m1 * p.lc1 + p.m2 * p.l1 + p.mp * p.l1) * p.g
    g2 = (p.m2 * p.lc2 + p.mp * p.l2) * p.g
    return a, b, d, g1, g2


@jit
def _cylinders(p: Any, q: Array) -> tuple[float, float, float, float, float, float]:
    """yL1, yL2, J1, J2 and dJ1/dq1, dJ2/dq2."""
    s1, c1 = math.sin(q[0]), math.cos(q[0])
    s2, c2 = math.sin(q[1]), math.cos(q[1])
    y1 = math.sqrt(p.a11**2 + p.a12**2 - 2.0 * p.a11 * p.a12 * c1 + p.h**2 + 2.0 * p.h * p.a12 * s1)
    y2 = math.sqrt(p.a21**2 + p.a22**2 + 2.0 * p.a21 * p.a22 * c2)
    j1 = (p.a11 * p.a12 * s1 + p.h * p.a12 * c1) / y1
    j2 = -p.a21 * p.a22 * s2 / y2
    dj1 = (p.a11 * p.a12 * c1 - p.h * p.a12 * s1 - j1 * j1) / y1
    dj2 = (-p.a21 * p.a22 * c2 - j2 * j2) / y2
    return y1, y2, j1, j2, dj1, dj2


@jit
def two_link_dynamics(p: Any, q: Array, qd: Array) -> tuple[Array, Array, Array, Array, Array]:
    """``(M, c, G, yL, J)``; C comes from the Christoffel symbols of M (model notes)."""
    a, b, d, g1, g2 = _constants(p)
    c2, s2 = math.cos(q[1]), math.sin(q[1])
    hh = b * s2
    M = np.empty((2, 2))
    M[0, 0] = a + 2.0 * b * c2
    M[0, 1] = d + b * c2
    M[1, 0] = M[0, 1]
    M[1, 1] = d
    c = np.empty(2)
    c[0] = -hh * (2.0 * qd[0] * qd[1] + qd[1] ** 2)
    c[1] = hh * qd[0] ** 2
    c12 = math.cos(q[0] + q[1])
    G = np.empty(2)
    G[0] = g1 * math.cos(q[0]) + g2 * c12
    G[1] = g2 * c12
    y1, y2, j1, j2, _, _ = _cylinders(p, q)
    yL = np.empty(2)
    yL[0] = y1
    yL[1] = y2
    J = np.zeros((2, 2))
    J[0, 0] = j1
    J[1, 1] = j2
    return M, c, G, yL, J


@jit
def two_link_derivatives(p: Any, q: Array, qd: Array) -> tuple[Array, Array, Array, Array, Array]:
    """``(dM, dc_dq, dc_dqd, dG, dJ)``, derived by hand and checked against sympy in tests."""
    _, b, _, g1, g2 = _constants(p)
    c2, s2 = math.cos(q[1]), math.sin(q[1])
    hh = b * s2
    dM = np.zeros((2, 2, 2))
    dM[1, 0, 0] = -2.0 * b * s2
    dM[1, 0, 1] = -b * s2
    dM[1, 1, 0] = -b * s2
    dc_dq = np.zeros((2, 2))
    dc_dq[0, 1] = -b * c2 * (2.0 * qd[0] * qd[1] + qd[1] ** 2)
    dc_dq[1, 1] = b * c2 * qd[0] ** 2
    dc_dqd = np.empty((2, 2))
    dc_dqd[0, 0] = -2.0 * hh * qd[1]
    dc_dqd[0, 1] = -2.0 * hh * (qd[0] + qd[1])
    dc_dqd[1, 0] = 2.0 * hh * qd[0]
    dc_dqd[1, 1] = 0.0
    s12 = math.sin(q[0] + q[1])
    dG = np.empty((2, 2))
    dG[0, 0] = -g1 * math.sin(q[0]) - g2 * s12
    dG[0, 1] = -g2 * s12
    dG[1, 0] = -g2 * s12
    dG[1, 1] = -g2 * s12
    _, _, _, _, dj1, dj2 = _cylinders(p, q)
    dJ = np.zeros((2, 2, 2))
    dJ[0, 0, 0] = dj1
    dJ[1, 1, 1] = dj2
    return dM, dc_dq, dc_dqd, dG, dJ


def _is_two_link(p: Any) -> bool:
    return isinstance(p, types.BaseNamedTuple) and p.instance_class is TwoLinkParams


@overload(arm_dynamics, jit_options={"cache": True})
def _arm_dynamics_two_link(p, q, qd):  # type: ignore[no-untyped-def]
    if _is_two_link(p):
        return lambda p, q, qd: two_link_dynamics(p, q, qd)
    return None


@overload(arm_derivatives, jit_options={"cache": True})
def _arm_derivatives_two_link(p, q, qd):  # type: ignore[no-untyped-def]
    if _is_two_link(p):
        return lambda p, q, qd: two_link_derivatives(p, q, qd)
    return None


@dataclass(frozen=True)
class TwoLinkArm(ArmModel):
    """The paper's two-link arm; joint angles from the horizontal [rad]."""

    p: TwoLinkParams = field(default_factory=TwoLinkParams)
    joint_names: tuple[str, ...] = ("joint1", "joint2")

    @property
    def params(self) -> TwoLinkParams:
        return self.p

    dynamics_kernel = staticmethod(two_link_dynamics)
    derivatives_kernel = staticmethod(two_link_derivatives)

    def singularity_distance(self, q: Array) -> Array:
        """Angle [rad] to the nearest zero of J1 (a11 sin q1 + h cos q1 = 0) and J2 (q2 = 0, pi)."""
        p = self.p
        q = np.asarray(q, dtype=np.float64)
        q1_sing = math.atan2(-p.h, p.a11)  # one zero of J1; the others are pi apart
        d1 = np.abs(np.mod(q[..., 0] - q1_sing + np.pi / 2, np.pi) - np.pi / 2)
        d2 = np.abs(np.mod(q[..., 1] + np.pi / 2, np.pi) - np.pi / 2)
        return np.stack([d1, d2], axis=-1)
