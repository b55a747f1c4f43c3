"""The finite-time law (Theorem 6, eq. 20/21 with the model notes' errata).

The key checks use the plant as the independent truth: the "true" xi' is the
derivative of the plant's own acceleration along the plant's own vector field,
``d/dt qdd(x(t)) = grad qdd . x'``, taken by a fourth-order central difference
along ``x' = plant_derivative(x, u)``; qdd does not depend on the spool, so this is
exactly the chain rule through q, qd, P1 and P2.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from hydraulic_ftc import controller as ctl
from hydraulic_ftc.config import Config
from hydraulic_ftc.controller import FtcGains, ftc_law, lemma2_exponents
from hydraulic_ftc.hydraulics import chamber_volumes, force_rate_split, split_force
from hydraulic_ftc.plant import ValveParams, pack_state, plant_derivative
from hydraulic_ftc.simulation import simulate
from hydraulic_ftc.two_link import TwoLinkArm

N = 2


# ------------------------------------------------------------------------------ Lemma 2

def test_lemma2_exponents_of_the_paper() -> None:
    assert_allclose(lemma2_exponents(0.8), (4 / 7, 2 / 3, 4 / 5), rtol=1e-15)


def test_lemma2_exponents_alpha_one_is_linear() -> None:
    assert lemma2_exponents(1.0) == (1.0, 1.0, 1.0)


@pytest.mark.parametrize("alpha", [0.55, 0.7, 0.8, 0.95, 0.999])
def test_lemma2_exponents_satisfy_the_recursion(alpha: float) -> None:
    a1, a2, a3 = lemma2_exponents(alpha)
    a = [None, a1, a2, a3, 1.0]  # alpha_4 = 1
    for i in (2, 3):
        assert a[i - 1] == pytest.approx(a[i] * a[i + 1] / (2 * a[i + 1] - a[i]), rel=1e-14)
    assert 0.0 < a1 < a2 < a3 == alpha < 1.0


# ----------------------------------------------------------------------------- helpers

def _model(cfg: Config):  # type: ignore[no-untyped-def]
    m = cfg.model
    return m.arm.params, m.hp, ValveParams(0.0, m.vp.ks, m.vp.xs_max), m.yL_ref


def _state(cfg: Config, q, qd, dP1, dP2) -> np.ndarray:  # type: ignore[no-untyped-def]
    """Plant state at q, qd with the static-equilibrium pressures (P1 + P2 = Ps + Pr) plus offsets."""
    m = cfg.model
    q = np.asarray(q, dtype=float)
    F = np.linalg.solve(m.arm.jacobian(q).T, m.arm.gravity(q))
    P1, P2 = split_force(F, m.hp.Ps + m.hp.Pr, m.hp)
    return pack_state(q, np.asarray(qd, dtype=float), P1 + np.asarray(dP1), P2 + np.asarray(dP2), np.zeros(N))


def _qdd(cfg: Config, x: np.ndarray) -> np.ndarray:
    ap, hp, vp, yL_ref = _model(cfg)
    return plant_derivative(x, np.zeros(N), ap, hp, vp, yL_ref)[0][N : 2 * N]


def _true_qddd(cfg: Config, x: np.ndarray, u: np.ndarray, eps: float = 1e-4) -> np.ndarray:
    """d/dt of the plant's acceleration along its trajectory under u (tau_s = 0)."""
    ap, hp, vp, yL_ref = _model(cfg)
    dx = plant_derivative(x, u, ap, hp, vp, yL_ref)[0]

    def at(s: float) -> np.ndarray:
        return _qdd(cfg, x + s * dx)

    return (8.0 * (at(eps) - at(-eps)) - (at(2 * eps) - at(-2 * eps))) / (12.0 * eps)


def _model_qddd(cfg: Config, x: np.ndarray, xs: np.ndarray) -> np.ndarray:
    """The controller's model of qddd for spool xs, assembled from the arm's derivatives and eq. (6):
    M qddd = Jdot^T F + J^T (drift + b xs) - Mdot qdd - (dc/dq qd + dc/dqd qdd) - dG/dq qd."""
    m = cfg.model
    hp = m.hp
    q, qd, P1, P2 = x[:N], x[N : 2 * N], x[2 * N : 3 * N], x[3 * N : 4 * N]
    M, c, G, yL, J = m.arm.dynamics(q, qd)
    dM, dc_dq, dc_dqd, dG, dJ = m.arm.derivatives(q, qd)
    F = hp.A1 * P1 - hp.A2 * P2
    qdd = np.linalg.solve(M, J.T @ F - c - G)
    V1, V2 = chamber_volumes(yL - m.yL_ref, hp)
    drift, b = force_rate_split(P1, P2, V1, V2, J @ qd, xs >= 0.0, hp)
    Fdot = drift + b * xs
    Mdot = sum(dM[k] * qd[k] for k in range(N))
    Jdot = sum(dJ[k] * qd[k] for k in range(N))
    rhs = Jdot.T @ F + J.T @ Fdot - Mdot @ qdd - (dc_dq @ qd + dc_dqd @ qdd) - dG @ qd
    return np.linalg.solve(M, rhs)


def _ref(cfg: Config, x: np.ndarray, e1, e2, xi, qddd_d) -> np.ndarray:  # type: ignore[no-untyped-def]
    """A reference (4, n) that puts the state at errors e1, e2, xi."""
    q, qd = x[:N], x[N : 2 * N]
    return np.array([q - np.asarray(e1), qd - np.asarray(e2), _qdd(cfg, x) - np.asarray(xi), np.asarray(qddd_d)])


def _law(cfg: Config, x: np.ndarray, ref: np.ndarray, gains: FtcGains | None = None, vp: ValveParams | None = None):  # type: ignore[no-untyped-def]
    ap, hp, vp0, yL_ref = _model(cfg)
    return ftc_law(
        x[:N], x[N : 2 * N], x[2 * N : 3 * N], x[3 * N : 4 * N], ref, ap, hp, vp or vp0,
        gains or cfg.controller.gains, yL_ref,
    )


# States near the default posture: (q, qd, dP1, dP2) with both spool signs, mixed signs,
# and a chamber above Ps (where the signed orifice law matters).
STATES = [
    ([1.30, 2.70], [0.05, -0.03], [2e4, -1e4], [-1e4, 3e4]),
    ([1.28, 2.72], [-0.02, 0.04], [-3e4, 2e4], [1e4, -2e4]),
    ([1.32, 2.68], [0.10, 0.08], [5e4, 0.0], [0.0, 5e4]),
    ([1.26, 2.74], [0.0, 0.0], [0.0, 3.0e6], [0.0, 0.0]),
]
ERRORS = [
    ([0.002, -0.001], [0.01, 0.005], [0.003, -0.002], [0.001, -0.002]),
    ([-0.01, 0.004], [-0.02, 0.01], [0.01, 0.02], [-0.01, 0.005]),
    ([1e-5, -2e-6], [3e-5, 1e-5], [-1e-4, 2e-4], [0.0, 0.0]),
]


@pytest.mark.parametrize("state", STATES)
@pytest.mark.parametrize("xs", [[3e-5, -2e-5], [-4e-4, 5e-4], [0.0, 1e-5], [-1e-6, -7e-4]])
def test_xi_derivative_model_matches_finite_differences_of_the_plant(default_config: Config, state, xs) -> None:  # type: ignore[no-untyped-def]
    cfg = default_config
    xs = np.array(xs)
    assert np.all(np.abs(xs) <= cfg.model.vp.xs_max)
    x = _state(cfg, *state)
    u = xs / cfg.model.vp.ks
    true = _true_qddd(cfg, x, u)
    model = _model_qddd(cfg, x, xs)
    assert_allclose(model, true, rtol=1e-7, atol=1e-7 * np.abs(true).max())


@pytest.mark.parametrize("state", STATES)
@pytest.mark.parametrize("errors", ERRORS)
def test_the_law_makes_the_true_xi_derivative_equal_v(default_config: Config, state, errors) -> None:  # type: ignore[no-untyped-def]
    """Exact state (observer velocity = true velocity), tau_s = 0, no saturation: xi' = v."""
    cfg = default_config
    x = _state(cfg, *state)
    ref = _ref(cfg, x, *errors)
    u, xs, e1, e2, xi, v, status = _law(cfg, x, ref)
    assert status == ctl.OK
    assert np.all(np.abs(xs) < cfg.model.vp.xs_max), "case must not saturate"
    assert_allclose(e1, errors[0], rtol=1e-9, atol=1e-15)
    assert_allclose(xi, errors[2], rtol=1e-6, atol=1e-12)
    g = cfg.controller.gains
    v_expected = -g.k1 * ctl.sig(e1, g.a1) - g.k2 * ctl.sig(e2, g.a2) - g.k3 * ctl.sig(xi, g.a3)
    assert_allclose(v, v_expected, rtol=1e-14)
    xi_dot = _true_qddd(cfg, x, u) - ref[3]
    assert_allclose(xi_dot, v, rtol=1e-6, atol=1e-9 * np.abs(v).max())
    # and the controller's own model, evaluated at its spool, gives v as well
    assert_allclose(_model_qddd(cfg, x, xs) - ref[3], v, rtol=1e-9, atol=1e-12 * np.abs(v).max())


@pytest.fixture(scope="module")
def closed_loop_trace(default_config: Config):  # type: ignore[no-untyped-def]
    return simulate(default_config, 8.0)


@pytest.mark.parametrize("k", [50, 1500, 4000, 7990])
def test_the_law_cancels_along_the_closed_loop(default_config: Config, closed_loop_trace, k: int) -> None:  # type: ignore[no-untyped-def]
    cfg, tr = default_config, closed_loop_trace
    x = tr.state[k].copy()
    ref = tr.refs[k]
    u, xs, _, _, _, v, status = _law(cfg, x, ref)
    assert status == ctl.OK
    assert np.all(np.abs(xs) < cfg.model.vp.xs_max)
    xi_dot = _true_qddd(cfg, x, u) - ref[3]
    assert_allclose(xi_dot, v, rtol=1e-6, atol=1e-7 * max(np.abs(v).max(), 1e-3))


# ---------------------------------------------------------------------- refused states

def _assert_safe(out, status: int) -> None:  # type: ignore[no-untyped-def]
    u, xs = out[0], out[1]
    assert out[-1] == status, f"status {out[-1]} ({ctl.STATUS_TEXT.get(out[-1])}), expected {status}"
    assert np.all(np.isfinite(u)) and np.all(u == 0.0)
    assert np.all(np.isfinite(xs)) and np.all(xs == 0.0)


@pytest.mark.parametrize(
    "q, a22",
    [
        ([1.3, 0.0], None),
        ([1.3, 2 * math.pi], None),
        ([1.3, math.pi], 0.3),
        ([math.atan2(-0.3, 0.4) + math.pi, 2.7], None),
    ],
    ids=["q2=0", "q2=2pi", "q2=pi, a21!=a22", "J1=0"],
)
def test_singular_jacobian_is_refused(default_config: Config, q, a22) -> None:  # type: ignore[no-untyped-def]
    cfg = default_config
    m = cfg.model
    ap = m.arm.params if a22 is None else m.arm.params._replace(a22=a22)
    assert min(abs(np.diag(TwoLinkArm(ap).jacobian(np.array(q))))) < 1e-12
    x0 = cfg.plant.x0
    ref = np.array([x0[:N], np.zeros(N), np.zeros(N), np.zeros(N)])
    out = ftc_law(np.array(q), np.zeros(N), x0[4:6], x0[6:8], ref, ap, m.hp, m.vp, cfg.controller.gains, m.yL_ref)
    _assert_safe(out, ctl.SINGULAR_JACOBIAN)


def test_singular_jacobian_at_q2_pi_with_the_paper_geometry(default_config: Config) -> None:
    """q2 = pi is listed by the model notes as a J2 = 0 posture. With the paper's a21 == a22 the
    cylinder length yL2 is zero there, J2 = -a21 a22 sin(q2) / yL2 is 0/0 (-inf in the kernel), and
    the law must still refuse the posture as SINGULAR_JACOBIAN, not as a generic NON_FINITE."""
    cfg = default_config
    m = cfg.model
    x0 = cfg.plant.x0
    q = np.array([1.3, math.pi])
    ref = np.array([x0[:N], np.zeros(N), np.zeros(N), np.zeros(N)])
    out = ftc_law(q, np.zeros(N), x0[4:6], x0[6:8], ref, m.arm.params, m.hp, m.vp, cfg.controller.gains, m.yL_ref)
    assert np.all(out[0] == 0.0)  # safe either way
    _assert_safe(out, ctl.SINGULAR_JACOBIAN)


@pytest.mark.parametrize(
    "P1, P2, xi, positive",
    [
        (1.034e7 + 1e6, -1e6, [-10.0, 0.0], True),  # the law wants F' > 0, but the valve can only lower F
        (-1e6, 1.034e7 + 1e6, [10.0, 0.0], False),  # the law wants F' < 0, but the valve can only raise F
        (1.034e7, 0.0, [-10.0, 0.0], True),  # both orifice drops zero: b = 0
    ],
    ids=["P1>Ps,P2<Pr", "P1<Pr,P2>Ps", "P1=Ps,P2=Pr"],
)
def test_input_gain_at_or_below_b_min_is_refused(  # type: ignore[no-untyped-def]
    default_config: Config, P1: float, P2: float, xi, positive: bool
) -> None:
    cfg = default_config
    m = cfg.model
    x = cfg.plant.x0.copy()
    x[2 * N] = P1
    x[3 * N] = P2
    V1, V2 = m.volumes(x[:N])
    _, b = force_rate_split(x[4:6], x[6:8], V1, V2, np.zeros(N), np.array([positive, True]), m.hp)
    assert b[0] <= cfg.controller.gains.b_min  # why the state must be refused
    ref = _ref(cfg, x, [0.0, 0.0], [0.0, 0.0], xi, [0.0, 0.0])
    _assert_safe(_law(cfg, x, ref), ctl.SINGULAR_INPUT_GAIN)


@pytest.mark.parametrize("field", ["q", "qd", "P1", "P2"])
@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_non_finite_input_is_refused_with_zero_output(default_config: Config, field: str, bad: float) -> None:
    cfg = default_config
    x = _state(cfg, [1.3, 2.7], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0])
    ref = _ref(cfg, x, [0.001, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0])
    offset = {"q": 0, "qd": N, "P1": 2 * N, "P2": 3 * N}[field]
    x[offset + 1] = bad
    _assert_safe(_law(cfg, x, ref), ctl.NON_FINITE)


def test_out_of_stroke_state_is_refused(default_config: Config) -> None:
    cfg = default_config
    x = _state(cfg, [1.3, 2.7], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0])
    x[1] = 1.5  # joint 2 far from neutral: V2 < 0
    assert cfg.model.volumes(x[:N])[1][1] <= 0.0
    ref = _ref(cfg, x, [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0])
    _assert_safe(_law(cfg, x, ref), ctl.STROKE_EXCEEDED)


@pytest.mark.parametrize("ks", [0.5, 1.0, 2.0])
def test_command_never_exceeds_xs_max_over_ks(default_config: Config, ks: float) -> None:
    cfg = default_config
    vp = ValveParams(0.0, ks, 5e-5)
    rng = np.random.default_rng(int(ks * 10))
    saturated = 0
    for _ in range(200):
        x = _state(cfg, np.array([1.3, 2.7]) + rng.uniform(-0.05, 0.05, N), rng.uniform(-0.3, 0.3, N),
                   rng.uniform(-2e6, 2e6, N), rng.uniform(-2e6, 2e6, N))
        e1, e2 = rng.uniform(-0.2, 0.2, N), rng.uniform(-0.5, 0.5, N)
        ref = _ref(cfg, x, e1, e2, rng.uniform(-5, 5, N), rng.uniform(-1, 1, N))
        u, xs, *_, status = _law(cfg, x, ref, vp=vp)
        assert np.all(np.isfinite(u))
        assert np.all(np.abs(u) <= vp.xs_max / ks * (1 + 1e-15))
        if status == ctl.OK:
            clipped = np.abs(xs) > vp.xs_max
            saturated += int(clipped.any())
            assert_allclose(u[clipped], np.sign(xs[clipped]) * vp.xs_max / ks, rtol=1e-15)
            assert_allclose(u[~clipped], xs[~clipped] / ks, rtol=1e-15)
        else:
            assert np.all(u == 0.0)
    assert saturated > 20  # the sample does exercise the limit
