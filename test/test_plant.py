"""The plant (arm + cylinders + servo valve) and its fixed-step RK4 integrator.

Energy formulation used by the conservation test
-------------------------------------------------
With the valve closed (u = 0, tau_s = 0, so xs = 0 and Q1 = Q2 = 0 exactly) and no
leakage (Ctm = 0), eq. (6) reduces per chamber to ``P' = -beta_e V'/V``. Then

    d/dt [(P + beta_e) V] = P' V + (P + beta_e) V' = P V',

the power the fluid of that chamber delivers to the piston. Since ``V1' = A1 y'``,
``V2' = -A2 y'`` and ``y' = J qd``, the sum over chambers is ``F^T J qd = qd^T tau``,
the power entering the arm, so

    H = 1/2 qd^T M qd + U_g(q) - sum_chambers (P + beta_e) V

is an exact invariant of the plant's equations (gravity included), expressed in the
state alone (it is the negative of the fluid's stored energy up to a constant). The
test checks that RK4 conserves it to O(h^4): halving the step divides the drift ~16x.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.integrate import solve_ivp

from hydraulic_ftc.config import Config
from hydraulic_ftc.hydraulics import (
    chamber_volumes,
    force_rate_split,
    pressure_rates,
    reg_root,
    stroke_limits,
)
from hydraulic_ftc.params import PLANT
from hydraulic_ftc.plant import (
    NON_FINITE,
    OK,
    STROKE_EXCEEDED,
    ValveParams,
    pack_state,
    plant_derivative,
    plant_step,
    spool_target,
    unpack_state,
)

N = 2
DEFAULT_PLANT_SUBSTEPS = next(s.default for s in PLANT if s.name == "substeps")


def _potential(p, q: np.ndarray) -> float:  # type: ignore[no-untyped-def]
    return p.g * (
        (p.m1 * p.lc1 + p.m2 * p.l1 + p.mp * p.l1) * math.sin(q[0])
        + (p.m2 * p.lc2 + p.mp * p.l2) * math.sin(q[0] + q[1])
    )


def _invariant(cfg: Config, hp, x: np.ndarray) -> tuple[float, float]:  # type: ignore[no-untyped-def]
    """(H, kinetic energy) of the closed-valve, leak-free plant; see the module docstring."""
    m = cfg.model
    q, qd, P1, P2, _ = unpack_state(x)
    M = m.arm.mass_matrix(q)
    V1, V2 = m.volumes(q)
    kinetic = 0.5 * qd @ M @ qd
    fluid = np.sum((P1 + hp.beta_e) * V1 + (P2 + hp.beta_e) * V2)
    return kinetic + _potential(m.arm.params, q) - fluid, kinetic


def _closed_valve_run(cfg: Config, dt: float, substeps: int, duration: float = 0.5):  # type: ignore[no-untyped-def]
    m = cfg.model
    hp = m.hp._replace(Ctm=0.0)
    vp = ValveParams(tau_s=0.0, ks=1.0, xs_max=m.vp.xs_max)
    x = cfg.plant.x0.copy()
    x[N : 2 * N] = [0.2, -0.3]  # set the arm swinging against the trapped oil
    H0, _ = _invariant(cfg, hp, x)
    drift, kinetic_max = 0.0, 0.0
    u = np.zeros(N)
    states = [x]
    for _ in range(round(duration / dt)):
        x, status = plant_step(x, u, dt, substeps, m.arm.params, hp, vp, m.yL_ref)
        assert status == OK
        H, kinetic = _invariant(cfg, hp, x)
        drift = max(drift, abs(H - H0))
        kinetic_max = max(kinetic_max, kinetic)
        states.append(x)
    return drift, kinetic_max, np.array(states), hp


def test_closed_valve_energy_drift_is_fourth_order(default_config: Config) -> None:
    drifts = [_closed_valve_run(default_config, 2e-3, s)[0] for s in (1, 2, 4)]  # h = 2, 1, 0.5 ms
    ratios = [drifts[0] / drifts[1], drifts[1] / drifts[2]]
    print(f"closed-valve energy drift [J] for h = 2, 1, 0.5 ms: {drifts}, ratios {ratios}")
    for r in ratios:
        assert 12.0 < r < 24.0  # 2^4 = 16 for a fourth-order method


def test_closed_valve_energy_drift_is_small_at_the_default_step(default_config: Config) -> None:
    drift, kinetic_max, states, hp = _closed_valve_run(default_config, default_config.model.dt, DEFAULT_PLANT_SUBSTEPS)
    print(f"energy drift {drift:.3e} J over 0.5 s, max kinetic energy {kinetic_max:.1f} J")
    assert kinetic_max > 10.0  # the run exchanges real energy between arm and oil
    assert drift < 1e-7 * kinetic_max
    # Chamber by chamber, the closed-valve law P' = -beta_e V'/V keeps P + beta_e ln V fixed.
    inv = []
    for x in states:
        q, _, P1, P2, _ = unpack_state(x)
        V1, V2 = default_config.model.volumes(q)
        inv.append(np.concatenate([P1 + hp.beta_e * np.log(V1), P2 + hp.beta_e * np.log(V2)]))
    inv = np.array(inv)
    assert np.ptp(states[:, 2 * N : 4 * N], axis=0).min() > 1e4  # the pressures do swing
    assert_allclose(inv, np.broadcast_to(inv[0], inv.shape), rtol=0, atol=1e-2)  # [Pa]


# ------------------------------------------------------------------------ RK4 against Radau

def _zoh_inputs(cfg: Config, duration: float, hold: float) -> np.ndarray:
    """Piecewise-constant commands (spool ~ +-2e-5 m, as in the closed loop), one value per control period."""
    m = cfg.model
    steps = round(duration / m.dt)
    per_block = round(hold / m.dt)
    rng = np.random.default_rng(7)
    blocks = rng.uniform(-2e-5, 2e-5, size=(steps // per_block, N)) / m.vp.ks
    return np.repeat(blocks, per_block, axis=0)


def _reference_solution(cfg: Config, U: np.ndarray, method: str, rtol: float) -> np.ndarray:
    m = cfg.model
    args = (m.arm.params, m.hp, m.vp, m.yL_ref)
    atol = np.r_[np.full(2 * N, 1e-13), np.full(2 * N, 1e-5), np.full(N, 1e-15)]
    x = cfg.plant.x0.copy()
    out = [x]
    k = 0
    while k < len(U):  # one solve per constant piece, sampled at every control period
        j = k
        while j < len(U) and np.array_equal(U[j], U[k]):
            j += 1
        t_eval = np.arange(j - k + 1) * m.dt
        sol = solve_ivp(
            lambda t, y, u: plant_derivative(y, u, *args)[0], (0.0, t_eval[-1]), x,
            method=method, t_eval=t_eval, rtol=rtol, atol=atol, args=(U[k],),
        )
        assert sol.success
        out.extend(sol.y.T[1:])
        x = sol.y[:, -1]
        k = j
    return np.array(out)


@pytest.fixture(scope="module")
def radau_case(default_config: Config):  # type: ignore[no-untyped-def]
    U = _zoh_inputs(default_config, 0.5, 0.1)
    ref = _reference_solution(default_config, U, "Radau", 1e-10)
    return U, ref


def _rk4_run(cfg: Config, U: np.ndarray, substeps: int) -> np.ndarray:
    m = cfg.model
    x = cfg.plant.x0.copy()
    out = [x]
    for u in U:
        x, status = plant_step(x, u, m.dt, substeps, m.arm.params, m.hp, m.vp, m.yL_ref)
        assert status == OK
        out.append(x)
    return np.array(out)


def test_radau_reference_is_itself_converged(default_config: Config, radau_case) -> None:  # type: ignore[no-untyped-def]
    U, ref = radau_case
    other = _reference_solution(default_config, U, "DOP853", 1e-12)
    assert_allclose(other[:, : 2 * N], ref[:, : 2 * N], rtol=0, atol=1e-11)
    assert_allclose(other[:, 2 * N : 4 * N], ref[:, 2 * N : 4 * N], rtol=0, atol=1e-2)  # [Pa]


def test_rk4_matches_radau(default_config: Config, radau_case) -> None:  # type: ignore[no-untyped-def]
    """Max error over 0.5 s of ZOH inputs; the default substeps must be accurate to
    1e-10 rad, 1e-9 rad/s and 1e-8 Ps (0.1 Pa): far below sensor-level resolution."""
    U, ref = radau_case
    hp = default_config.model.hp
    assert np.ptp(ref[:, 2 * N : 4 * N], axis=0).min() > 5e5  # the pressures move by MPa
    errors = {}
    for s in sorted({1, 2, 4, DEFAULT_PLANT_SUBSTEPS}):
        err = np.abs(_rk4_run(default_config, U, s) - ref)
        errors[s] = (err[:, :N].max(), err[:, N : 2 * N].max(), err[:, 2 * N : 4 * N].max())
        print(f"substeps {s}: max |q err| {errors[s][0]:.2e} rad, |qd err| {errors[s][1]:.2e} rad/s, "
              f"|P err| {errors[s][2]:.2e} Pa = {errors[s][2] / hp.Ps:.2e} Ps")
    q_err, qd_err, p_err = errors[DEFAULT_PLANT_SUBSTEPS]
    assert q_err < 1e-10
    assert qd_err < 1e-9
    assert p_err < 1e-8 * hp.Ps
    assert errors[1][2] / errors[2][2] > 8.0  # fourth order until Radau's own error floor


# ------------------------------------------------------------------------------ the valve

@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_spool_saturates_at_xs_max(default_config: Config, sign: float) -> None:
    m = default_config.model
    vp = ValveParams(tau_s=0.0, ks=2.0, xs_max=1e-4)
    x0 = default_config.plant.x0
    u_big = np.array([sign * 1.0, sign * 0.3])  # ks u = 2 m and 0.6 m, far beyond the limit
    u_lim = np.full(N, sign * vp.xs_max / vp.ks)
    assert_allclose(spool_target(u_big, vp), sign * vp.xs_max, rtol=0, atol=0)
    d_big, _ = plant_derivative(x0, u_big, m.arm.params, m.hp, vp, m.yL_ref)
    d_lim, _ = plant_derivative(x0, u_lim, m.arm.params, m.hp, vp, m.yL_ref)
    assert_allclose(d_big, d_lim, rtol=0, atol=0)
    x1, status = plant_step(x0, u_big, m.dt, 2, m.arm.params, m.hp, vp, m.yL_ref)
    assert status == OK
    assert_allclose(unpack_state(x1)[4], sign * vp.xs_max, rtol=0, atol=0)
    # inside the limit the spool follows ks u
    x1, _ = plant_step(x0, np.array([1e-5, -2e-5]), m.dt, 2, m.arm.params, m.hp, vp, m.yL_ref)
    assert_allclose(unpack_state(x1)[4], [2e-5, -4e-5], rtol=1e-15)


@pytest.mark.parametrize("u", [np.array([2e-6, -3e-6]), np.array([1.0, -1.0])], ids=["linear", "saturated"])
def test_spool_follows_a_first_order_lag(default_config: Config, u: np.ndarray) -> None:
    m = default_config.model
    vp = ValveParams(tau_s=0.02, ks=0.5, xs_max=1e-6)
    target = np.clip(vp.ks * u, -vp.xs_max, vp.xs_max)
    x = default_config.plant.x0.copy()
    xs0 = np.array([-0.5e-6, 0.25e-6])
    x[4 * N :] = xs0
    # the flow uses the lagging spool in the state, not the command
    d, _ = plant_derivative(x, u, m.arm.params, m.hp, vp, m.yL_ref)
    d_ref, _ = plant_derivative(x, xs0 / vp.ks, m.arm.params, m.hp, ValveParams(0.0, vp.ks, vp.xs_max), m.yL_ref)
    assert_allclose(d[: 4 * N], d_ref[: 4 * N], rtol=1e-14, atol=0)
    assert_allclose(d[4 * N :], (target - xs0) / vp.tau_s, rtol=1e-14)
    xs_log = []
    for _ in range(100):
        x, status = plant_step(x, u, m.dt, 2, m.arm.params, m.hp, vp, m.yL_ref)
        assert status == OK
        xs_log.append(unpack_state(x)[4].copy())
    t = m.dt * np.arange(1, 101)[:, None]
    exact = target + (xs0 - target) * np.exp(-t / vp.tau_s)
    assert_allclose(np.array(xs_log), exact, rtol=0, atol=1e-8 * np.abs(exact).max())
    assert np.all(np.abs(np.array(xs_log)) <= vp.xs_max)


# ------------------------------------------------------------------------------ faults

@pytest.mark.parametrize("q, chamber", [([0.0, 2.7], "V1 of joint 1"), ([1.3, 1.5], "V2 of joint 2")])
def test_leaving_the_stroke_is_reported(default_config: Config, q: list[float], chamber: str) -> None:
    m = default_config.model
    q = np.array(q)
    V1, V2 = m.volumes(q)
    assert min(V1.min(), V2.min()) <= 0.0, chamber
    x0 = default_config.plant.x0
    x = pack_state(q, np.zeros(N), unpack_state(x0)[2], unpack_state(x0)[3], np.zeros(N))
    _, status = plant_derivative(x, np.zeros(N), m.arm.params, m.hp, m.vp, m.yL_ref)
    assert status == STROKE_EXCEEDED
    _, status = plant_step(x, np.zeros(N), m.dt, 2, m.arm.params, m.hp, m.vp, m.yL_ref)
    assert status == STROKE_EXCEEDED


def test_stroke_limits_are_where_a_volume_reaches_zero(default_config: Config) -> None:
    hp = default_config.model.hp
    lo, hi = stroke_limits(hp)
    V1, V2 = chamber_volumes(np.array([lo, hi]), hp)
    assert_allclose([V1[0], V2[1]], 0.0, atol=1e-18)
    assert V1[1] > 0 and V2[0] > 0


def test_non_finite_state_is_reported(default_config: Config) -> None:
    m = default_config.model
    x = default_config.plant.x0.copy()
    x[2 * N] = np.nan
    _, status = plant_step(x, np.zeros(N), m.dt, 2, m.arm.params, m.hp, m.vp, m.yL_ref)
    assert status == NON_FINITE


def test_default_initial_state_is_a_static_equilibrium(default_config: Config) -> None:
    m = default_config.model
    d, status = plant_derivative(default_config.plant.x0, np.zeros(N), m.arm.params, m.hp, m.vp, m.yL_ref)
    assert status == OK
    assert_allclose(d[: 2 * N], 0.0, atol=1e-12)


# ---------------------------------------------------------------------- flow law (eq. 6-7)

def test_reg_root_is_the_signed_root_away_from_zero_and_linear_near_it() -> None:
    dp0 = 1e4
    for dp in (1e6, 5e6, -3e6):
        assert reg_root(dp, dp0) == pytest.approx(math.copysign(math.sqrt(abs(dp)), dp), rel=1e-4)
        assert reg_root(-dp, dp0) == -reg_root(dp, dp0)
    assert reg_root(0.0, dp0) == 0.0
    assert reg_root(1e-3, dp0) == pytest.approx(1e-3 / math.sqrt(dp0), rel=1e-12)


@pytest.mark.parametrize("xs", [np.array([3e-5, -2e-5]), np.array([-1e-5, 4e-5])])
def test_pressure_rates_follow_eq_6_with_signed_roots(default_config: Config, xs: np.ndarray) -> None:
    hp = default_config.model.hp
    P1 = np.array([3.0e6, 10.6e6])  # joint 2: P1 above Ps, as the model notes observed
    P2 = np.array([6.0e6, 2.0e6])
    V1 = np.array([6e-4, 8e-4])
    V2 = np.array([5e-4, 3e-4])
    yd = np.array([0.01, -0.02])
    dP1, dP2 = pressure_rates(xs, P1, P2, V1, V2, yd, hp)

    def sroot(d: np.ndarray) -> np.ndarray:
        return np.sign(d) * np.sqrt(np.abs(d))

    pos = xs >= 0
    phi1 = np.where(pos, sroot(hp.Ps - P1), sroot(P1 - hp.Pr))
    phi2 = np.where(pos, sroot(P2 - hp.Pr), sroot(hp.Ps - P2))
    leak = hp.Ctm * (P1 - P2)
    ref1 = hp.beta_e / V1 * (hp.kq * xs * phi1 - hp.A1 * yd - leak)
    ref2 = hp.beta_e / V2 * (hp.A2 * yd + leak - hp.kq * xs * phi2)
    assert_allclose(dP1, ref1, rtol=1e-3)  # regRoot differs from sqrt by (dp0/dp)^2 / 4 relative
    assert_allclose(dP2, ref2, rtol=1e-3)
    # and F' = drift + b xs exactly, for the spool direction of xs
    drift, b = force_rate_split(P1, P2, V1, V2, yd, pos, hp)
    assert_allclose(drift + b * xs, hp.A1 * dP1 - hp.A2 * dP2, rtol=1e-12)


def test_plant_acceleration_is_the_arm_dynamics_under_the_cylinder_torque(default_config: Config) -> None:
    m = default_config.model
    x = pack_state(
        np.array([1.28, 2.71]), np.array([0.1, -0.2]), np.array([4e6, 8e6]), np.array([6e6, 3e6]), np.zeros(N)
    )
    d, _ = plant_derivative(x, np.zeros(N), m.arm.params, m.hp, m.vp, m.yL_ref)
    q, qd, P1, P2, _ = unpack_state(x)
    M, c, G, _, J = m.arm.dynamics(q, qd)
    tau = J.T @ (m.hp.A1 * P1 - m.hp.A2 * P2)
    assert_allclose(d[:N], qd, rtol=0, atol=0)
    assert_allclose(M @ d[N : 2 * N] + c + G, tau, rtol=1e-12, atol=1e-9)
