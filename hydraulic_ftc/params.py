"""Every parameter of every node, declared once: type, default, range, description.

Nodes turn these specs into ROS parameter descriptors; the offline simulator
checks a params file against the same specs. Types are as strict as rclpy's:
a double written ``1000`` is refused (write ``1000.0``), so a file that the
offline simulator accepts is one the nodes accept.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from hydraulic_ftc.errors import ParameterError
from hydraulic_ftc.hydraulics import HydraulicParams
from hydraulic_ftc.two_link import TwoLinkParams

DOUBLE = "double"
INTEGER = "integer"
STRING = "string"
DOUBLE_ARRAY = "double_array"
STRING_ARRAY = "string_array"
BOOL = "bool"


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: ``lo``/``hi`` bound every element; ``open_lo``/``open_hi`` exclude the bound."""

    name: str
    kind: str
    default: Any
    description: str
    lo: float = -math.inf
    hi: float = math.inf
    open_lo: bool = False
    open_hi: bool = False
    choices: tuple[str, ...] = ()
    read_only: bool = True

    def allowed(self) -> str:
        if self.choices:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        if self.lo == -math.inf and self.hi == math.inf:
            return "any finite value"
        left = "(" if self.open_lo else "["
        right = ")" if self.open_hi else "]"
        return f"in {left}{self.lo:g}, {self.hi:g}{right}"

    def check(self, value: Any) -> Any:
        """The value if its type and range are right, else a ParameterError."""
        kind = self.kind
        if kind in (DOUBLE_ARRAY, STRING_ARRAY):
            if not isinstance(value, (list, tuple)):
                raise ParameterError(self.name, value, f"must be a list ({kind})")
            items = list(value)
        else:
            items = [value]
        for item in items:
            if kind in (DOUBLE, DOUBLE_ARRAY):
                if isinstance(item, bool) or not isinstance(item, float):
                    hint = f" (write {item}.0)" if isinstance(item, int) and not isinstance(item, bool) else ""
                    raise ParameterError(self.name, value, f"must be a double{hint}")
                if not math.isfinite(item):
                    raise ParameterError(self.name, value, "must be finite")
            elif kind == INTEGER:
                if isinstance(item, bool) or not isinstance(item, int):
                    raise ParameterError(self.name, value, "must be an integer")
            elif kind == BOOL:
                if not isinstance(item, bool):
                    raise ParameterError(self.name, value, "must be true or false")
            elif kind in (STRING, STRING_ARRAY):
                if not isinstance(item, str):
                    raise ParameterError(self.name, value, "must be a string")
            if self.choices and item not in self.choices:
                raise ParameterError(self.name, value, f"must be {self.allowed()}")
            if kind in (DOUBLE, DOUBLE_ARRAY, INTEGER):
                below = item <= self.lo if self.open_lo else item < self.lo
                above = item >= self.hi if self.open_hi else item > self.hi
                if below or above:
                    raise ParameterError(self.name, value, f"must be {self.allowed()}")
        return list(value) if kind in (DOUBLE_ARRAY, STRING_ARRAY) else value


def _positive(name: str, default: float, description: str) -> ParamSpec:
    return ParamSpec(name, DOUBLE, default, description, lo=0.0, open_lo=True)


_ARM_UNITS = {"l": "m", "lc": "m", "I": "kg m^2", "m": "kg", "a": "m"}
_arm_defaults = TwoLinkParams()
_hyd_defaults = HydraulicParams()

COMMON: tuple[ParamSpec, ...] = (
    _positive("rate_hz", 1000.0, "control rate of every node [Hz]"),
    ParamSpec(
        "mode",
        STRING,
        "realtime",
        "clock mode of the graph: own deadlines, or lockstep on the plant's /clock",
        choices=("realtime", "lockstep"),
    ),
    ParamSpec(
        "executor",
        STRING,
        "events",
        "rclpy executor of each node (see README, executor choice)",
        choices=("events", "single_threaded"),
    ),
    ParamSpec("autostart", BOOL, True, "configure and activate on start; the launcher sets false and drives it"),
    ParamSpec("joint_names", STRING_ARRAY, ["joint1", "joint2"], "joint names, in the arm's order"),
    ParamSpec("arm.model", STRING, "two_link", "arm model", choices=("two_link",)),
    *(
        _positive(f"arm.{f}", getattr(_arm_defaults, f), f"two-link arm {f} [{_ARM_UNITS.get(f.rstrip('12'), '')}]")
        for f in TwoLinkParams._fields
        if f not in ("h", "g")
    ),
    ParamSpec("arm.h", DOUBLE, _arm_defaults.h, "offset of the lower cylinder base [m]", lo=0.0),
    ParamSpec("arm.g", DOUBLE, _arm_defaults.g, "gravity [m/s^2]; 0 for an arm in a horizontal plane", lo=0.0),
    _positive("hydraulics.beta_e", _hyd_defaults.beta_e, "effective bulk modulus [Pa]"),
    _positive("hydraulics.Ps", _hyd_defaults.Ps, "supply pressure [Pa]"),
    ParamSpec("hydraulics.Pr", DOUBLE, _hyd_defaults.Pr, "return pressure [Pa]", lo=0.0),
    _positive("hydraulics.kq", _hyd_defaults.kq, "valve flow gain Cd w / sqrt(rho) [m^2/sqrt(kg/m^3)]"),
    _positive("hydraulics.A1", _hyd_defaults.A1, "cap-side piston area [m^2]"),
    _positive("hydraulics.A2", _hyd_defaults.A2, "rod-side piston area [m^2]"),
    _positive("hydraulics.V10", _hyd_defaults.V10, "cap-side chamber volume at neutral_positions [m^3]"),
    _positive("hydraulics.V20", _hyd_defaults.V20, "rod-side chamber volume at neutral_positions [m^3]"),
    ParamSpec("hydraulics.Ctm", DOUBLE, _hyd_defaults.Ctm, "internal leakage coefficient [m^5/(N s)]", lo=0.0),
    _positive("hydraulics.dp0", _hyd_defaults.dp0, "pressure drop below which the orifice root is regularised [Pa]"),
    ParamSpec(
        "hydraulics.neutral_positions",
        DOUBLE_ARRAY,
        [1.3, 2.7],
        "joint angles q_ref where the chamber volumes are V10 and V20 [rad]",
    ),
    ParamSpec("valve.tau_s", DOUBLE, 0.0, "servo-valve time constant [s]; 0 means xs = ks u", lo=0.0),
    _positive("valve.ks", 1.0, "servo-valve gain [m per command unit]"),
    _positive("valve.xs_max", 1.0e-3, "spool travel limit [m]"),
)

PLANT: tuple[ParamSpec, ...] = (
    ParamSpec("initial_positions", DOUBLE_ARRAY, [1.3, 2.7], "joint angles at t = 0, arm at rest [rad]"),
    ParamSpec(
        "initial_pressure_sum",
        DOUBLE,
        1.034e7,
        "P1 + P2 [Pa] of the static-equilibrium initial pressures; Ps + Pr balances the valve",
        lo=0.0,
        open_lo=True,
    ),
    ParamSpec(
        "initial_pressures",
        DOUBLE_ARRAY,
        [],
        "explicit initial [P1 per joint..., P2 per joint...] [Pa]; empty: static equilibrium",
    ),
    ParamSpec("substeps", INTEGER, 1, "RK4 steps of the plant per control period", lo=1, hi=1000),
    _positive("command_timeout", 0.02, "realtime: close the valve when no command came for this long [s]"),
    ParamSpec("max_samples", INTEGER, 0, "lockstep: stop after this many samples; 0 runs until stopped", lo=0),
)

CONTROLLER: tuple[ParamSpec, ...] = (
    ParamSpec(
        "gains",
        DOUBLE_ARRAY,
        [4.0, 9.0, 4.5],
        "k1, k2, k3 of eq. (14); s^3 + k3 s^2 + k2 s + k1 Hurwitz",
        lo=0.0,
        open_lo=True,
    ),
    ParamSpec(
        "alpha",
        DOUBLE,
        0.8,
        "alpha3 of Lemma 2; alpha1, alpha2 follow; 1 is the asymptotic baseline",
        lo=0.0,
        hi=1.0,
        open_lo=True,
    ),
    _positive("min_jacobian", 1.0e-3, "smallest |J_ii| [m/rad] before the controller refuses the posture"),
    _positive("min_input_gain", 1.0, "smallest valve input gain b [N/(s m)] before the controller refuses the state"),
    ParamSpec(
        "watchdog_periods",
        INTEGER,
        5,
        "realtime: sensor data older than this many periods give the safe output",
        lo=1,
        hi=1000,
    ),
)

OBSERVER: tuple[ParamSpec, ...] = (
    ParamSpec("gains", DOUBLE_ARRAY, [2.0, 5.0], "l1, l2 of eq. (17)", lo=0.0, open_lo=True),
    ParamSpec("sigma", DOUBLE, 8.0 / 9.0, "sigma1 of eq. (17); sigma2 = 2 sigma - 1", lo=0.5, hi=1.0, open_lo=True),
    ParamSpec("substeps", INTEGER, 1, "RK4 steps of the observer per control period", lo=1, hi=1000),
)

TRAJECTORY: tuple[ParamSpec, ...] = (
    ParamSpec("kind", STRING, "sine", "reference kind", choices=("sine", "waypoints")),
    ParamSpec("center", DOUBLE_ARRAY, [1.25, 2.75], "sine: center per joint [rad]"),
    ParamSpec("amplitude", DOUBLE_ARRAY, [0.1, 0.05], "sine: amplitude per joint [rad]"),
    ParamSpec("angular_frequency", DOUBLE_ARRAY, [0.5, 0.5], "sine: angular frequency per joint [rad/s]", lo=0.0),
    ParamSpec("phase", DOUBLE_ARRAY, [0.0, 0.0], "sine: phase per joint [rad]"),
    ParamSpec("waypoints", DOUBLE_ARRAY, [], "waypoints: joint angles, one waypoint after the other [rad]"),
    ParamSpec("durations", DOUBLE_ARRAY, [], "waypoints: duration of each move [s]", lo=0.0, open_lo=True),
)

NODE_SPECS: dict[str, tuple[ParamSpec, ...]] = {
    "plant_simulator": PLANT,
    "ftc_controller": CONTROLLER,
    "ftc_observer": OBSERVER,
    "trajectory_generator": TRAJECTORY,
}


def resolve(specs: tuple[ParamSpec, ...], values: dict[str, Any], node: str) -> dict[str, Any]:
    """Checked values for ``specs``; unknown names and bad values raise ParameterError."""
    shared = {s.name for s in COMMON}
    own = {s.name for s in specs}
    for name in values:
        if node != "/**" and name in shared and name not in own:
            continue  # came from /** (node_values merges it in); checked once there
        if name not in own | {"use_sim_time"}:
            raise ParameterError(f"{node}.{name}", values[name], "is not a parameter of this node")
    checked = {}
    for spec in specs:
        try:
            checked[spec.name] = spec.check(values.get(spec.name, spec.default))
        except ParameterError as exc:
            qualified = spec.name if node == "/**" else f"{node}.{spec.name}"
            raise ParameterError(qualified, exc.value, exc.allowed) from None
    return checked
