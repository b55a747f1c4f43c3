"""Compile (or load from the on-disk cache) every kernel the nodes call, before the loop starts.

A kernel compiles on its first call; in a node that first call would be the
first sample, stalling the loop for seconds. Nodes call this on configure, and
the launcher once before starting them, so that four processes do not compile
the same kernels at the same time.
"""

from __future__ import annotations

import numpy as np

from hydraulic_ftc.config import ModelConfig
from hydraulic_ftc.controller import FtcGains, ftc_law
from hydraulic_ftc.observer import ObserverGains, observer_update
from hydraulic_ftc.plant import joint_torque, plant_step
from hydraulic_ftc.trajectory import Trajectory


def warm_up(model: ModelConfig, x0: np.ndarray, trajectory: Trajectory | None = None) -> None:
    """Call each kernel once with the types the nodes use; results are discarded."""
    m, n = model, model.n
    ap = m.arm.params
    x = np.ascontiguousarray(x0, dtype=np.float64)
    plant_step(x.copy(), np.zeros(n), m.dt, 1, ap, m.hp, m.vp, m.yL_ref)
    joint_torque(x, ap, m.hp)
    y = np.stack([x[0:n], x[2 * n : 3 * n], x[3 * n : 4 * n]])
    observer_update(x[0:n].copy(), np.zeros(n), y, y, m.dt, 1, ap, m.hp, ObserverGains())
    ref = np.zeros((4, n))
    ref[0] = x[0:n]
    ftc_law(x[0:n].copy(), np.zeros(n), y[1].copy(), y[2].copy(), ref, ap, m.hp, m.vp, FtcGains(), m.yL_ref)
    if trajectory is not None:
        trajectory.sample(0.0)
