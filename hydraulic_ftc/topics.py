"""The graph's topics: names, message types and channel layouts, declared once.

Quantities that are not joint states travel as ``sensor_msgs/JointState``
"channel" messages: ``name`` lists ``<joint>/<quantity>`` labels, quantity-major,
and ``position`` holds the values. JointState is the one stamped float64-array
type in common_interfaces, and the labels make each value self-describing for
bag tools. Every message is stamped with its sample time ``k * period``.
"""

from __future__ import annotations

from dataclasses import dataclass

JOINT_STATE = "sensor_msgs/msg/JointState"


@dataclass(frozen=True)
class Topic:
    name: str
    msgtype: str
    publisher: str
    description: str
    quantities: tuple[tuple[str, str], ...] = ()  # channel (label, unit), for channel messages

    def channels(self, joint_names: tuple[str, ...]) -> list[str]:
        """Channel labels, quantity-major: ``[j1/a, j2/a, j1/b, j2/b, ...]``."""
        return [f"{j}/{q}" for q, _ in self.quantities for j in joint_names]


JOINT_STATES = Topic("/joint_states", JOINT_STATE, "plant_simulator", "measured joint angles [rad]; no velocity")
CHAMBER_PRESSURES = Topic(
    "/chamber_pressures",
    JOINT_STATE,
    "plant_simulator",
    "measured chamber pressures",
    (("P1", "Pa"), ("P2", "Pa")),
)
GROUND_TRUTH = Topic(
    "/plant/ground_truth",
    JOINT_STATE,
    "plant_simulator",
    "true angles [rad], velocities [rad/s], joint torques J^T F [N m] (simulation only)",
)
SPOOL_POSITION = Topic(
    "/plant/spool_position",
    JOINT_STATE,
    "plant_simulator",
    "true spool displacement (simulation only)",
    (("xs", "m"),),
)
REFERENCE = Topic(
    "/reference",
    JOINT_STATE,
    "trajectory_generator",
    "reference and its derivatives",
    (("q", "rad"), ("dq", "rad/s"), ("ddq", "rad/s^2"), ("dddq", "rad/s^3")),
)
OBSERVER_STATES = Topic(
    "/observer/joint_states", JOINT_STATE, "ftc_observer", "estimated angles [rad] and velocities [rad/s]"
)
VALVE_COMMAND = Topic(
    "/valve_command",
    JOINT_STATE,
    "ftc_controller",
    "valve command u (spool target ks u)",
    (("u", "command unit"),),
)
CONTROLLER_STATE = Topic(
    "/ftc_controller/state",
    JOINT_STATE,
    "ftc_controller",
    "controller internals and the law's status code (0 ok; any other: the safe output was commanded)",
    (("e1", "rad"), ("e2", "rad/s"), ("xi", "rad/s^2"), ("v", "rad/s^3"), ("xs", "m"), ("status", "code")),
)

RUN_TOPICS: tuple[Topic, ...] = (
    JOINT_STATES,
    CHAMBER_PRESSURES,
    GROUND_TRUTH,
    SPOOL_POSITION,
    REFERENCE,
    OBSERVER_STATES,
    VALVE_COMMAND,
    CONTROLLER_STATE,
)
