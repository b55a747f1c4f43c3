"""Can the arm follow this reference? Forces, pressures, valve opening, stroke, singularities.

Inverse dynamics along the reference gives the joint torques, hence the cylinder
forces F = J^-T tau. A force is producible when some P1, P2 in [Pr, Ps] give
A1 P1 - A2 P2 = F; the pressures reported are the balanced split
P1 + P2 = Ps + Pr, which leaves the valve equal authority both ways. The valve
opening is what the flow A1 yL' (or A2 yL') needs through that pressure drop.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hydraulic_ftc._numba import jit
from hydraulic_ftc.arm import Array, arm_dynamics
from hydraulic_ftc.config import Config
from hydraulic_ftc.hydraulics import max_force, split_force, stroke_limits
from hydraulic_ftc.linalg import matvec, solve_transposed


@dataclass(frozen=True)
class Check:
    """One requirement of one joint: what the reference needs against what is allowed."""

    joint: str
    quantity: str
    unit: str
    needed_min: float
    needed_max: float
    allowed_min: float
    allowed_max: float
    worst_time: float  # [s] where the margin is smallest

    @property
    def headroom(self) -> float:
        """Smallest distance [unit] from what is needed to a limit; negative when violated."""
        return min(self.needed_min - self.allowed_min, self.allowed_max - self.needed_max)

    @property
    def ok(self) -> bool:
        return self.headroom >= 0.0


@dataclass(frozen=True)
class FeasibilityReport:
    duration: float
    checks: list[Check] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.checks)

    def failures(self) -> list[str]:
        """One readable sentence per violated requirement."""
        out = []
        for c in self.checks:
            if c.ok:
                continue
            out.append(
                f"{c.joint}: {c.quantity} needs [{c.needed_min:.4g}, {c.needed_max:.4g}] {c.unit} "
                f"(worst at t = {c.worst_time:.3f} s) but only [{c.allowed_min:.4g}, {c.allowed_max:.4g}] "
                f"{c.unit} is possible"
            )
        return out


def _check(joint: str, quantity: str, unit: str, needed: Array, lo: float, hi: float, t: Array) -> Check:
    worst = int(np.argmin(np.minimum(needed - lo, hi - needed)))
    return Check(joint, quantity, unit, float(needed.min()), float(needed.max()), lo, hi, float(t[worst]))


@jit
def inverse_dynamics(refs: Array, ap: Any, yL_ref: Array) -> tuple[Array, Array, Array, Array]:
    """Per sample of ``refs`` (N, 4, n): cylinder force F [N], J_ii [m/rad], stroke y [m] and yL' [m/s]."""
    N, _, n = refs.shape
    F = np.empty((N, n))
    Jd = np.empty((N, n))
    y = np.empty((N, n))
    yd = np.empty((N, n))
    for k in range(N):
        q, qd, qdd = refs[k, 0], refs[k, 1], refs[k, 2]
        M, c, G, yL, J = arm_dynamics(ap, q, qd)
        F[k] = solve_transposed(J, matvec(M, qdd) + c + G)
        for i in range(n):
            Jd[k, i] = J[i, i]
        y[k] = yL - yL_ref
        yd[k] = matvec(J, qd)
    return F, Jd, y, yd


def check_feasibility(cfg: Config, duration: float, min_jacobian: float | None = None) -> FeasibilityReport:
    """Evaluate the reference over ``[0, duration]`` at the control rate."""
    m = cfg.model
    arm, hp = m.arm, m.hp
    j_min = cfg.controller.gains.j_min if min_jacobian is None else min_jacobian
    N = max(round(duration / m.dt), 1)
    t = np.arange(N) * m.dt
    refs = cfg.trajectory.samples(t)
    F, Jd, y, yd = inverse_dynamics(refs, arm.params, m.yL_ref)
    angle = arm.singularity_distance(refs[:, 0])
    P1, P2 = split_force(F, hp.Ps + hp.Pr, hp)
    # Flow through the metering edge that feeds the moving piston: Q = kq |xs| sqrt(drop).
    extend = yd >= 0.0
    drop = np.where(extend, hp.Ps - P1, hp.Ps - P2)
    area = np.where(extend, hp.A1, hp.A2)
    with np.errstate(invalid="ignore", divide="ignore"):
        xs_needed = area * np.abs(yd) / (hp.kq * np.sqrt(np.maximum(drop, 0.0)))
    xs_needed = np.where(np.abs(yd) > 0.0, xs_needed, 0.0)
    F_lo, F_hi = max_force(hp)
    y_lo, y_hi = stroke_limits(hp)
    report = FeasibilityReport(duration)
    for i, name in enumerate(arm.joint_names):
        report.checks.extend(
            [
                _check(name, "force", "N", F[:, i], F_lo, F_hi, t),
                _check(name, "P1 balanced", "Pa", P1[:, i], hp.Pr, hp.Ps, t),
                _check(name, "P2 balanced", "Pa", P2[:, i], hp.Pr, hp.Ps, t),
                _check(name, "spool for flow", "m", xs_needed[:, i], -np.inf, m.vp.xs_max, t),
                _check(name, "stroke", "m", y[:, i], y_lo, y_hi, t),
                _check(name, "|J_ii|", "m/rad", np.abs(Jd[:, i]), j_min, np.inf, t),
                _check(name, "to singularity", "rad", angle[:, i], 0.0, np.inf, t),
            ]
        )
    return report
