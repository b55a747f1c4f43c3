"""The two-link arm of Section 5 against the paper, the model notes, sympy and finite differences.

Independent references used here:
- sympy: the paper's printed M, the Lagrangian of the Figure 2 arm (two links and a point
  payload at the tip, angles from the horizontal) and the Christoffel matrix derived from M;
- plain numpy re-implementations of the printed potential energy and cylinder lengths;
- central finite differences of the kernels' own outputs.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import sympy as sp
from numpy.testing import assert_allclose
from scipy.optimize import brentq

from hydraulic_ftc.two_link import TwoLinkArm, TwoLinkParams

DEFAULT = TwoLinkParams()
# Every parameter distinct, so that a swapped parameter in a kernel cannot go unnoticed.
SCRAMBLED = TwoLinkParams(
    l1=2.1, lc1=0.9, l2=1.7, lc2=0.6, I1=40.0, I2=25.0, m1=80.0, m2=50.0, mp=30.0,
    a11=0.35, a12=0.45, a21=0.3, a22=0.5, h=0.2, g=9.81,
)
PARAM_SETS = pytest.mark.parametrize("p", [DEFAULT, SCRAMBLED], ids=["paper", "scrambled"])

RNG = np.random.default_rng(20240607)
# Postures away from the cylinder-length zero of the default arm (q2 = pi with a21 == a22).
RANDOM_STATES = [(RNG.uniform([-3.0, -3.0], [3.0, 3.0]), RNG.uniform(-2.0, 2.0, 2)) for _ in range(6)]
Q2_GRID = [0.0, 1e-9, 1e-4, 0.3, math.pi / 2, 2.7, math.pi - 1e-4, math.pi - 1e-9, math.pi, -2.0, 2 * math.pi]
Q1_GRID = np.linspace(-math.pi, math.pi, 7)


# --------------------------------------------------------------------------- sympy references

@pytest.fixture(scope="module")
def sym() -> dict:
    q1, q2, qd1, qd2 = sp.symbols("q1 q2 qd1 qd2", real=True)
    l1, lc1, l2, lc2, I1, I2, m1, m2, mp, g = sp.symbols("l1 lc1 l2 lc2 I1 I2 m1 m2 mp g", positive=True)
    q = sp.Matrix([q1, q2])
    qd = sp.Matrix([qd1, qd2])
    # The paper's printed M (Section 5).
    M11 = m1 * lc1**2 + I1 + m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * sp.cos(q2)) + I2 \
        + mp * (l1**2 + l2**2 + 2 * l1 * l2 * sp.cos(q2))
    M12 = m2 * (l1 * lc2 * sp.cos(q2) + lc2**2) + I2 + mp * (l2**2 + l1 * l2 * sp.cos(q2))
    M22 = m2 * lc2**2 + I2 + mp * l2**2
    M = sp.Matrix([[M11, M12], [M12, M22]])
    # The Lagrangian of the Figure 2 arm: centres of mass and the payload in the vertical plane.
    th1, th12 = q1, q1 + q2
    com1 = sp.Matrix([lc1 * sp.cos(th1), lc1 * sp.sin(th1)])
    com2 = sp.Matrix([l1 * sp.cos(th1) + lc2 * sp.cos(th12), l1 * sp.sin(th1) + lc2 * sp.sin(th12)])
    tip = sp.Matrix([l1 * sp.cos(th1) + l2 * sp.cos(th12), l1 * sp.sin(th1) + l2 * sp.sin(th12)])

    def vel(pt: sp.Matrix) -> sp.Matrix:
        return pt.jacobian(q) * qd

    T = (m1 * vel(com1).dot(vel(com1)) + I1 * qd1**2 + m2 * vel(com2).dot(vel(com2))
         + I2 * (qd1 + qd2) ** 2 + mp * vel(tip).dot(vel(tip))) / 2
    M_lagrange = sp.hessian(T, (qd1, qd2))
    U = g * (m1 * com1[1] + m2 * com2[1] + mp * tip[1])
    # Christoffel matrix of M: C[k, j] = sum_i 1/2 (dM_kj/dq_i + dM_ki/dq_j - dM_ij/dq_k) qd_i.
    C = sp.zeros(2, 2)
    for k in range(2):
        for j in range(2):
            C[k, j] = sum(
                sp.Rational(1, 2) * (sp.diff(M[k, j], q[i]) + sp.diff(M[k, i], q[j]) - sp.diff(M[i, j], q[k])) * qd[i]
                for i in range(2)
            )
    Mdot = sum((sp.diff(M, q[i]) * qd[i] for i in range(2)), sp.zeros(2, 2))
    # The model notes' closed form of C qd.
    hh = (m2 * l1 * lc2 + mp * l1 * l2) * sp.sin(q2)
    c_notes = sp.Matrix([-hh * (2 * qd1 * qd2 + qd2**2), hh * qd1**2])
    # The paper's printed C, typos included (C21 = h2 qd1 - h3 qd2, h2 with lc1).
    h1 = (m2 * l1 * lc2 + mp * l1 * l2) * sp.sin(q2)
    h2 = m2 * l1 * lc1 * sp.sin(q2)
    h3 = mp * l1 * l2 * sp.sin(q2)
    C_printed = sp.Matrix([[-h1 * qd2, -h1 * qd2 - h1 * qd1], [h2 * qd1 - h3 * qd2, 0]])
    G_printed = sp.Matrix([
        (m1 * lc1 + m2 * l1 + mp * l1) * g * sp.cos(q1) + (m2 * lc2 + mp * l2) * g * sp.cos(q1 + q2),
        (m2 * lc2 + mp * l2) * g * sp.cos(q1 + q2),
    ])
    params = (l1, lc1, l2, lc2, I1, I2, m1, m2, mp, g)
    return {
        "q": q, "qd": qd, "M": M, "M_lagrange": M_lagrange, "U": U, "C": C, "Mdot": Mdot,
        "c_notes": c_notes, "C_printed": C_printed, "G_printed": G_printed,
        "M_fn": sp.lambdify((q1, q2, *params), M, "numpy"),
        "C_fn": sp.lambdify((q1, q2, qd1, qd2, *params), C, "numpy"),
    }


def _phys(p: TwoLinkParams) -> tuple[float, ...]:
    return (p.l1, p.lc1, p.l2, p.lc2, p.I1, p.I2, p.m1, p.m2, p.mp, p.g)


def test_paper_M_is_the_lagrangian_inertia_of_the_arm(sym: dict) -> None:
    assert sp.simplify(sym["M_lagrange"] - sym["M"]) == sp.zeros(2, 2)


def test_paper_G_is_the_gradient_of_the_potential(sym: dict) -> None:
    grad = sp.Matrix([sp.diff(sym["U"], qi) for qi in sym["q"]])
    assert sp.simplify(grad - sym["G_printed"]) == sp.zeros(2, 1)


def test_christoffel_C_gives_the_model_notes_c_and_Mdot_minus_2C_is_skew(sym: dict) -> None:
    assert sp.simplify(sym["C"] * sym["qd"] - sym["c_notes"]) == sp.zeros(2, 1)
    N = sym["Mdot"] - 2 * sym["C"]
    assert sp.simplify(N + N.T) == sp.zeros(2, 2)


def test_printed_C_is_not_skew_consistent_with_M(sym: dict) -> None:
    """The erratum the model notes report: the printed C21 breaks the skew property."""
    N = sym["Mdot"] - 2 * sym["C_printed"]
    assert sp.simplify(N + N.T) != sp.zeros(2, 2)


@PARAM_SETS
@pytest.mark.parametrize("q2", Q2_GRID)
def test_M_matches_paper_and_is_symmetric_positive_definite(sym: dict, p: TwoLinkParams, q2: float) -> None:
    arm = TwoLinkArm(p)
    for q1 in Q1_GRID:
        q = np.array([q1, q2])
        M = arm.mass_matrix(q)
        assert_allclose(M, np.array(sym["M_fn"](q1, q2, *_phys(p)), dtype=float), rtol=1e-13, atol=0)
        assert_allclose(M, M.T, rtol=0, atol=0)
        eig = np.linalg.eigvalsh(M)
        assert eig.min() > 1e-6 * eig.max()
        np.linalg.cholesky(M)  # raises unless positive definite


@PARAM_SETS
@pytest.mark.parametrize("q, qd", RANDOM_STATES)
def test_c_is_christoffel_C_times_qd_and_matches_model_notes(sym: dict, p: TwoLinkParams, q, qd) -> None:
    arm = TwoLinkArm(p)
    c = arm.coriolis(q, qd)
    C = np.array(sym["C_fn"](q[0], q[1], qd[0], qd[1], *_phys(p)), dtype=float)
    scale = np.abs(C).max() * np.abs(qd).max()
    assert_allclose(c, C @ qd, rtol=0, atol=1e-13 * scale)
    hh = (p.m2 * p.l1 * p.lc2 + p.mp * p.l1 * p.l2) * math.sin(q[1])
    notes = np.array([-hh * (2 * qd[0] * qd[1] + qd[1] ** 2), hh * qd[0] ** 2])
    assert_allclose(c, notes, rtol=0, atol=1e-13 * scale)


@PARAM_SETS
@pytest.mark.parametrize("q, qd", RANDOM_STATES)
def test_Mdot_minus_2C_is_skew(sym: dict, p: TwoLinkParams, q, qd) -> None:
    """Both forms: qd^T (Mdot - 2C) qd = 0 from the kernels alone, and N + N^T = 0 with sympy's C."""
    arm = TwoLinkArm(p)
    dM = arm.derivatives(q, qd)[0]
    Mdot = sum(dM[k] * qd[k] for k in range(2))
    c = arm.coriolis(q, qd)
    quad = qd @ Mdot @ qd
    scale = np.abs(Mdot).max() * (qd @ qd)
    assert abs(quad - 2.0 * qd @ c) <= 1e-13 * scale
    for w in RNG.normal(size=(4, 2)):  # the skew form vanishes for every vector, not only qd
        C = np.array(sym["C_fn"](q[0], q[1], qd[0], qd[1], *_phys(p)), dtype=float)
        N = Mdot - 2.0 * C
        assert_allclose(N + N.T, 0.0, atol=1e-13 * np.abs(N).max())
        assert abs(w @ N @ w) <= 1e-13 * np.abs(N).max() * (w @ w)


def _potential(p: TwoLinkParams, q: np.ndarray) -> float:
    """g times the heights of the two centres of mass and the payload, angles from the horizontal."""
    y1 = p.lc1 * math.sin(q[0])
    y2 = p.l1 * math.sin(q[0]) + p.lc2 * math.sin(q[0] + q[1])
    yp = p.l1 * math.sin(q[0]) + p.l2 * math.sin(q[0] + q[1])
    return p.g * (p.m1 * y1 + p.m2 * y2 + p.mp * yp)


def _central(f, x: np.ndarray, k: int, h: float):  # type: ignore[no-untyped-def]
    """Fourth-order central difference of f along coordinate k."""
    e = np.zeros_like(x)
    e[k] = h
    return (8.0 * (f(x + e) - f(x - e)) - (f(x + 2 * e) - f(x - 2 * e))) / (12.0 * h)


@PARAM_SETS
@pytest.mark.parametrize("q, qd", RANDOM_STATES)
def test_G_is_the_gradient_of_the_potential_energy(p: TwoLinkParams, q, qd) -> None:
    arm = TwoLinkArm(p)
    G = arm.gravity(q)
    fd = np.array([_central(lambda x: _potential(p, x), q, k, 1e-3) for k in range(2)])
    assert_allclose(G, fd, rtol=0, atol=1e-9 * np.abs(G).max())


@PARAM_SETS
@pytest.mark.parametrize("q, qd", RANDOM_STATES)
def test_cylinder_lengths_are_the_printed_ones_and_J_is_their_derivative(p: TwoLinkParams, q, qd) -> None:
    arm = TwoLinkArm(p)
    yL = arm.cylinder_lengths(q)
    printed = np.array([
        math.sqrt(p.a11**2 + p.a12**2 - 2 * p.a11 * p.a12 * math.cos(q[0]) + p.h**2 + 2 * p.h * p.a12 * math.sin(q[0])),
        math.sqrt(p.a21**2 + p.a22**2 + 2 * p.a21 * p.a22 * math.cos(q[1])),
    ])
    assert_allclose(yL, printed, rtol=1e-14)
    J = arm.jacobian(q)
    h = 1e-5
    fd = np.empty((2, 2))
    for k in range(2):
        e = np.zeros(2)
        e[k] = h
        fd[:, k] = (arm.cylinder_lengths(q + e) - arm.cylinder_lengths(q - e)) / (2 * h)
    assert_allclose(J, fd, rtol=0, atol=1e-9)
    assert J[0, 1] == 0.0 and J[1, 0] == 0.0
    # and the printed J1, J2
    J1 = (p.a11 * p.a12 * math.sin(q[0]) + p.h * p.a12 * math.cos(q[0])) / printed[0]
    J2 = -p.a21 * p.a22 * math.sin(q[1]) / printed[1]
    assert_allclose(np.diag(J), [J1, J2], rtol=1e-13)


@PARAM_SETS
@pytest.mark.parametrize("q, qd", RANDOM_STATES)
def test_every_derivative_matches_finite_differences_of_dynamics(p: TwoLinkParams, q, qd) -> None:
    arm = TwoLinkArm(p)
    dM, dc_dq, dc_dqd, dG, dJ = arm.derivatives(q, qd)
    M, _, G, _, _ = arm.dynamics(q, qd)
    h = 1e-3
    for k in range(2):
        fd_M = _central(lambda x: arm.dynamics(x, qd)[0], q, k, h)
        fd_c = _central(lambda x: arm.dynamics(x, qd)[1], q, k, h)
        fd_cd = _central(lambda x: arm.dynamics(q, x)[1], qd, k, h)
        fd_G = _central(lambda x: arm.dynamics(x, qd)[2], q, k, h)
        fd_J = _central(lambda x: arm.dynamics(x, qd)[4], q, k, h)
        assert_allclose(dM[k], fd_M, rtol=0, atol=1e-9 * np.abs(M).max(), err_msg=f"dM[{k}]")
        c_scale = max(np.abs(dc_dq).max(), np.abs(dc_dqd).max(), 1.0)
        assert_allclose(dc_dq[:, k], fd_c, rtol=0, atol=1e-9 * c_scale, err_msg=f"dc_dq[:, {k}]")
        assert_allclose(dc_dqd[:, k], fd_cd, rtol=0, atol=1e-9 * c_scale, err_msg=f"dc_dqd[:, {k}]")
        assert_allclose(dG[:, k], fd_G, rtol=0, atol=1e-9 * np.abs(G).max(), err_msg=f"dG[:, {k}]")
        assert_allclose(dJ[k], fd_J, rtol=0, atol=1e-8, err_msg=f"dJ[{k}]")


def _j1_zeros(p: TwoLinkParams) -> list[float]:
    return [math.atan2(-p.h, p.a11) + k * math.pi for k in range(-3, 4)]


@PARAM_SETS
def test_singularity_distance_is_zero_where_J1_vanishes(p: TwoLinkParams) -> None:
    arm = TwoLinkArm(p)
    for q1 in _j1_zeros(p):
        q = np.array([q1, 1.0])
        assert abs(arm.jacobian(q)[0, 0]) < 1e-14
        assert arm.singularity_distance(q)[0] < 1e-12


@PARAM_SETS
@pytest.mark.parametrize("q2", [0.0, 2 * math.pi, -2 * math.pi])
def test_singularity_distance_is_zero_at_q2_zero(p: TwoLinkParams, q2: float) -> None:
    arm = TwoLinkArm(p)
    q = np.array([1.0, q2])
    assert abs(arm.jacobian(q)[1, 1]) < 1e-14
    assert arm.singularity_distance(q)[1] < 1e-12


@pytest.mark.parametrize("q2", [math.pi, -math.pi])
def test_singularity_distance_is_zero_at_q2_pi_when_J2_vanishes_there(q2: float) -> None:
    """With a21 != a22 the cylinder keeps a length |a21 - a22| at q2 = pi and J2 is truly zero there."""
    arm = TwoLinkArm(SCRAMBLED)
    q = np.array([1.0, q2])
    assert arm.cylinder_lengths(q)[1] == pytest.approx(abs(SCRAMBLED.a21 - SCRAMBLED.a22))
    assert abs(arm.jacobian(q)[1, 1]) < 1e-14
    assert arm.singularity_distance(q)[1] < 1e-12


def _numeric_zeros(f, lo: float, hi: float) -> list[float]:  # type: ignore[no-untyped-def]
    """Zeros of a continuous f by sign changes on a fine grid, refined by brentq."""
    grid = np.linspace(lo, hi, 4001)
    vals = np.array([f(x) for x in grid])
    roots = []
    for a, b, fa, fb in zip(grid[:-1], grid[1:], vals[:-1], vals[1:], strict=True):
        if fa == 0.0:
            roots.append(a)
        elif fa * fb < 0.0:
            r = brentq(f, a, b, xtol=1e-15)
            if abs(f(r)) < 1e-10:  # a zero, not a jump
                roots.append(r)
    return roots


def test_singularity_distance_is_the_distance_to_the_nearest_numerical_zero_of_J() -> None:
    arm = TwoLinkArm(SCRAMBLED)
    z1 = _numeric_zeros(lambda x: arm.jacobian(np.array([x, 1.0]))[0, 0], -8.0, 8.0)
    z2 = _numeric_zeros(lambda x: arm.jacobian(np.array([1.0, x]))[1, 1], -8.0, 8.0)
    assert len(z1) == 5 and len(z2) == 5  # pi-periodic zeros in [-8, 8]
    qs = RNG.uniform(-4.0, 4.0, size=(50, 2))
    d = arm.singularity_distance(qs)
    assert d.shape == (50, 2)
    expected = np.array([[min(abs(q[0] - r) for r in z1), min(abs(q[1] - r) for r in z2)] for q in qs])
    assert_allclose(d, expected, rtol=0, atol=1e-9)
