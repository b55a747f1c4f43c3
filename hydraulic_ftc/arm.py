"""The arm-model interface that the hydraulics, controller and observer are written against.

An arm is a NamedTuple of its parameters plus two kernels registered for that
NamedTuple type with :func:`numba.extending.overload`:

``arm_dynamics(p, q, qd) -> (M, c, G, yL, J)``
    ``M`` (n, n) inertia [kg m^2], ``c = C(q, qd) qd`` (n,) [N m],
    ``G`` (n,) gravity torque [N m], ``yL`` (n,) cylinder lengths [m] and
    ``J = d yL / d q`` (n, n) [m/rad], so that ``tau = J^T F``.
``arm_derivatives(p, q, qd) -> (dM, dc_dq, dc_dqd, dG, dJ)``
    ``dM[k] = dM/dq_k`` (n, n, n), ``dc_dq`` and ``dc_dqd`` (n, n),
    ``dG = dG/dq`` (n, n), ``dJ[k] = dJ/dq_k`` (n, n, n): what the exact
    time derivative of the joint acceleration needs (eq. 14).

Dispatch by parameter type keeps every kernel cacheable by numba, so adding an
arm is adding one module with a NamedTuple, two kernels and an :class:`ArmModel`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from hydraulic_ftc import _numba  # noqa: F401  (cache directory before any kernel)

Array = NDArray[np.float64]


def arm_dynamics(p: Any, q: Array, qd: Array) -> tuple[Array, Array, Array, Array, Array]:
    """Stub resolved inside numba kernels by the arm's ``overload``."""
    raise NotImplementedError("arm_dynamics is only callable from numba kernels")


def arm_derivatives(p: Any, q: Array, qd: Array) -> tuple[Array, Array, Array, Array, Array]:
    """Stub resolved inside numba kernels by the arm's ``overload``."""
    raise NotImplementedError("arm_derivatives is only callable from numba kernels")


class ArmModel(ABC):
    """A rigid arm with one hydraulic cylinder per joint.

    Subclasses give ``params`` (the NamedTuple the kernels dispatch on) and the
    two numba kernels; the methods here are the Python-side view for tests,
    tools and the feasibility check.
    """

    joint_names: tuple[str, ...]

    @property
    @abstractmethod
    def params(self) -> NamedTuple:
        """Kernel parameters; their type selects the kernels."""

    @staticmethod
    @abstractmethod
    def dynamics_kernel(p: Any, q: Array, qd: Array) -> tuple[Array, ...]:
        """The numba kernel behind ``arm_dynamics`` for this arm."""

    @staticmethod
    @abstractmethod
    def derivatives_kernel(p: Any, q: Array, qd: Array) -> tuple[Array, ...]:
        """The numba kernel behind ``arm_derivatives`` for this arm."""

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    def dynamics(self, q: Array, qd: Array | None = None) -> tuple[Array, ...]:
        """``(M, c, G, yL, J)`` at ``q`` [rad] and ``qd`` [rad/s]."""
        q = np.ascontiguousarray(q, dtype=np.float64)
        qd = np.zeros_like(q) if qd is None else np.ascontiguousarray(qd, dtype=np.float64)
        return self.dynamics_kernel(self.params, q, qd)

    def derivatives(self, q: Array, qd: Array) -> tuple[Array, ...]:
        """``(dM, dc_dq, dc_dqd, dG, dJ)`` at ``q`` [rad] and ``qd`` [rad/s]."""
        q = np.ascontiguousarray(q, dtype=np.float64)
        qd = np.ascontiguousarray(qd, dtype=np.float64)
        return self.derivatives_kernel(self.params, q, qd)

    def mass_matrix(self, q: Array) -> Array:
        """M(q) [kg m^2]."""
        return self.dynamics(q)[0]

    def coriolis(self, q: Array, qd: Array) -> Array:
        """C(q, qd) qd [N m]."""
        return self.dynamics(q, qd)[1]

    def gravity(self, q: Array) -> Array:
        """G(q) [N m]."""
        return self.dynamics(q)[2]

    def cylinder_lengths(self, q: Array) -> Array:
        """yL(q) [m]."""
        return self.dynamics(q)[3]

    def jacobian(self, q: Array) -> Array:
        """J(q) = d yL / d q [m/rad]."""
        return self.dynamics(q)[4]

    @abstractmethod
    def singularity_distance(self, q: Array) -> Array:
        """Per joint, the angle [rad] from ``q`` to the nearest posture with J_ii = 0."""
