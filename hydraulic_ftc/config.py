"""From a params file to validated model, controller, observer and trajectory objects."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hydraulic_ftc.arm import ArmModel, Array
from hydraulic_ftc.controller import FtcGains, lemma2_exponents
from hydraulic_ftc.errors import ParameterError
from hydraulic_ftc.hydraulics import HydraulicParams, chamber_volumes, split_force
from hydraulic_ftc.observer import ObserverGains
from hydraulic_ftc.params import COMMON, CONTROLLER, NODE_SPECS, OBSERVER, PLANT, TRAJECTORY, resolve
from hydraulic_ftc.params_file import WILDCARD, node_values, read_params_file
from hydraulic_ftc.plant import ValveParams, pack_state
from hydraulic_ftc.trajectory import (
    SineParams,
    SineTrajectory,
    Trajectory,
    WaypointParams,
    WaypointTrajectory,
)
from hydraulic_ftc.two_link import TwoLinkArm, TwoLinkParams


@dataclass(frozen=True)
class ModelConfig:
    """What plant, observer and controller share: arm, hydraulics, valve and rate."""

    arm: ArmModel
    hp: HydraulicParams
    vp: ValveParams
    neutral_positions: Array  # q_ref [rad]
    yL_ref: Array  # cylinder lengths at q_ref [m]
    rate_hz: float
    period_ns: int  # the control period; every time stamp is k * period_ns

    @property
    def dt(self) -> float:
        """Control period [s]."""
        return self.period_ns * 1e-9

    @property
    def n(self) -> int:
        return self.arm.n_joints

    def volumes(self, q: Array) -> tuple[Array, Array]:
        """Chamber volumes V1, V2 [m^3] at angles q."""
        return chamber_volumes(self.arm.cylinder_lengths(q) - self.yL_ref, self.hp)


@dataclass(frozen=True)
class PlantConfig:
    x0: Array  # initial plant state [q, qd, P1, P2, xs]
    substeps: int


@dataclass(frozen=True)
class ControllerConfig:
    gains: FtcGains


@dataclass(frozen=True)
class ObserverConfig:
    gains: ObserverGains
    substeps: int


@dataclass(frozen=True)
class Config:
    """A whole validated configuration, as the offline simulator uses it."""

    model: ModelConfig
    plant: PlantConfig
    controller: ControllerConfig
    observer: ObserverConfig
    trajectory: Trajectory
    source: Path | None = None


def _vector(name: str, value: list[float], n: int) -> Array:
    if len(value) != n:
        raise ParameterError(name, value, f"must have {n} elements, one per joint")
    return np.asarray(value, dtype=np.float64)


def build_model(common: dict[str, Any]) -> ModelConfig:
    """The shared model from checked ``/**`` values."""
    joint_names = tuple(common["joint_names"])
    ap = TwoLinkParams(**{f: common[f"arm.{f}"] for f in TwoLinkParams._fields})
    arm = TwoLinkArm(ap)
    if len(joint_names) != arm.n_joints or len(set(joint_names)) != len(joint_names):
        raise ParameterError("joint_names", list(joint_names), f"must be {arm.n_joints} distinct names")
    arm = TwoLinkArm(ap, joint_names)
    hp = HydraulicParams(**{f: common[f"hydraulics.{f}"] for f in HydraulicParams._fields})
    if not hp.Ps > hp.Pr:
        raise ParameterError("hydraulics.Ps", hp.Ps, f"must exceed hydraulics.Pr = {hp.Pr:g}")
    vp = ValveParams(**{f: common[f"valve.{f}"] for f in ValveParams._fields})
    q_ref = _vector("hydraulics.neutral_positions", common["hydraulics.neutral_positions"], arm.n_joints)
    rate = common["rate_hz"]
    period_ns = round(1e9 / rate)
    if period_ns < 1 or abs(period_ns - 1e9 / rate) > 1e-6 * period_ns:
        raise ParameterError("rate_hz", rate, "must give a whole number of nanoseconds per period")
    return ModelConfig(arm, hp, vp, q_ref, arm.cylinder_lengths(q_ref), rate, period_ns)


def build_plant(model: ModelConfig, values: dict[str, Any]) -> PlantConfig:
    """Initial state at rest: explicit pressures, or static equilibrium with P1 + P2 fixed."""
    n, hp = model.n, model.hp
    q0 = _vector("plant_simulator.initial_positions", values["initial_positions"], n)
    V1, V2 = model.volumes(q0)
    if np.any(V1 <= 0) or np.any(V2 <= 0):
        raise ParameterError(
            "plant_simulator.initial_positions",
            values["initial_positions"],
            f"puts a cylinder outside its stroke (V1 = {V1}, V2 = {V2} m^3 with neutral_positions "
            f"{model.neutral_positions.tolist()})",
        )
    explicit = values["initial_pressures"]
    if explicit:
        if len(explicit) != 2 * n:
            raise ParameterError(
                "plant_simulator.initial_pressures", explicit, f"must have {2 * n} elements: P1 per joint, then P2"
            )
        P = np.asarray(explicit, dtype=np.float64)
        P1, P2 = P[:n], P[n:]
        name = "initial_pressures"
    else:
        J = model.arm.jacobian(q0)
        F = np.linalg.solve(J.T, model.arm.gravity(q0))
        P1, P2 = split_force(F, values["initial_pressure_sum"], hp)
        name = "initial_pressure_sum"
    if np.any(P1 < hp.Pr) or np.any(P1 > hp.Ps) or np.any(P2 < hp.Pr) or np.any(P2 > hp.Ps):
        raise ParameterError(
            f"plant_simulator.{name}",
            values[name],
            f"gives initial pressures P1 = {P1.tolist()}, P2 = {P2.tolist()} Pa outside "
            f"[Pr, Ps] = [{hp.Pr:g}, {hp.Ps:g}] Pa; holding this posture may be impossible",
        )
    zeros = np.zeros(n)
    return PlantConfig(pack_state(q0, zeros, P1, P2, zeros), values["substeps"])


def is_hurwitz(coefficients: list[float]) -> bool:
    """True when every root of the polynomial (highest power first) has negative real part."""
    return bool(np.all(np.real(np.roots(coefficients)) < 0.0))


def build_controller(values: dict[str, Any]) -> ControllerConfig:
    gains = values["gains"]
    if len(gains) != 3:
        raise ParameterError("ftc_controller.gains", gains, "must be [k1, k2, k3]")
    k1, k2, k3 = gains
    if not is_hurwitz([1.0, k3, k2, k1]):
        raise ParameterError(
            "ftc_controller.gains", gains, "must make s^3 + k3 s^2 + k2 s + k1 Hurwitz (needs k2 k3 > k1)"
        )
    a1, a2, a3 = lemma2_exponents(values["alpha"])
    return ControllerConfig(FtcGains(k1, k2, k3, a1, a2, a3, values["min_jacobian"], values["min_input_gain"]))


def build_observer(values: dict[str, Any]) -> ObserverConfig:
    gains = values["gains"]
    if len(gains) != 2:
        raise ParameterError("ftc_observer.gains", gains, "must be [l1, l2]")
    sigma = values["sigma"]
    return ObserverConfig(ObserverGains(gains[0], gains[1], sigma, 2.0 * sigma - 1.0), values["substeps"])


def build_trajectory(values: dict[str, Any], n: int) -> Trajectory:
    if values["kind"] == "sine":
        return SineTrajectory(
            SineParams(
                *(
                    _vector(f"trajectory_generator.{f}", values[f], n)
                    for f in ("center", "amplitude", "angular_frequency", "phase")
                )
            )
        )
    flat = values["waypoints"]
    if len(flat) < 2 * n or len(flat) % n:
        raise ParameterError(
            "trajectory_generator.waypoints", flat, f"must hold at least two waypoints of {n} angles each"
        )
    waypoints = np.asarray(flat, dtype=np.float64).reshape(-1, n)
    durations = values["durations"]
    if len(durations) != len(waypoints) - 1:
        raise ParameterError(
            "trajectory_generator.durations", durations, f"must have {len(waypoints) - 1} elements, one per move"
        )
    return WaypointTrajectory(WaypointParams(waypoints, np.asarray(durations, dtype=np.float64)))


def check_sections(sections: dict[str, dict[str, Any]]) -> None:
    """Refuse unknown node sections, and shared parameters set for one node only.

    A shared value (arm, hydraulics, valve, rate) set in one node's section would
    give that node a different model from the others; it belongs under ``/**``.
    """
    shared = {s.name for s in COMMON}
    for node, values in sections.items():
        if node == WILDCARD:
            continue
        if node not in NODE_SPECS:
            raise ParameterError(node, "section", f"is not a node of this package ({', '.join(NODE_SPECS)} or /**)")
        for name, value in values.items():
            if name in shared:
                raise ParameterError(
                    f"{node}.{name}", value, "is shared by every node: set it under /** so all nodes run one model"
                )


def load_config(path: str | Path) -> Config:
    """Read and validate a params file; the first bad value raises ParameterError."""
    sections = read_params_file(path)
    check_sections(sections)

    def checked(node: str, specs: tuple) -> dict[str, Any]:
        return resolve(specs, node_values(sections, node), node)

    common = resolve(COMMON, node_values(sections, "/**"), "/**")
    model = build_model(common)
    return Config(
        model=model,
        plant=build_plant(model, checked("plant_simulator", PLANT)),
        controller=build_controller(checked("ftc_controller", CONTROLLER)),
        observer=build_observer(checked("ftc_observer", OBSERVER)),
        trajectory=build_trajectory(checked("trajectory_generator", TRAJECTORY), model.n),
        source=Path(path),
    )
