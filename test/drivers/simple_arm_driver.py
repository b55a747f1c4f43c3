"""A stand-in hardware driver that only meets docs/driver_contract.md.

It imports nothing from hydraulic_ftc: it integrates its own, simpler plant
(no Coriolis terms, no leakage, no valve lag, an unregularised orifice root,
semi-implicit Euler at the sample rate) and speaks the contract's topics, QoS,
stamps, command timeout and diagnostics. ``--pause-at T --pause-for D`` stops
the sensor stream for D seconds, T seconds after the first command arrived, to
exercise the controller's watchdog.

usage: simple_arm_driver.py --params FILE [--pause-at T --pause-for D]
"""

from __future__ import annotations

import argparse
import math
import time

import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState

SENSORS = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
COMMANDS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)


class SimpleArm:
    """Two links and two cylinders, Euler-integrated; parameters from the params file's /** section."""

    def __init__(self, common: dict, q0: list[float]) -> None:
        self.p = common["arm"]
        self.h = common["hydraulics"]
        self.q = list(q0)
        self.qd = [0.0, 0.0]
        G = self.gravity(self.q)
        J = self.jacobian(self.q)
        F = [G[i] / J[i] for i in range(2)]
        A1, A2, S = self.h["A1"], self.h["A2"], self.h["Ps"] + self.h["Pr"]
        self.P1 = [(F[i] + A2 * S) / (A1 + A2) for i in range(2)]
        self.P2 = [S - self.P1[i] for i in range(2)]
        self.y0 = self.lengths(common["hydraulics"]["neutral_positions"])

    def lengths(self, q: list[float]) -> list[float]:
        p = self.p
        y1 = math.sqrt(p["a11"] ** 2 + p["a12"] ** 2 - 2 * p["a11"] * p["a12"] * math.cos(q[0]) + p["h"] ** 2
                       + 2 * p["h"] * p["a12"] * math.sin(q[0]))
        y2 = math.sqrt(p["a21"] ** 2 + p["a22"] ** 2 + 2 * p["a21"] * p["a22"] * math.cos(q[1]))
        return [y1, y2]

    def jacobian(self, q: list[float]) -> list[float]:
        p = self.p
        y1, y2 = self.lengths(q)
        return [(p["a11"] * p["a12"] * math.sin(q[0]) + p["h"] * p["a12"] * math.cos(q[0])) / y1,
                -p["a21"] * p["a22"] * math.sin(q[1]) / y2]

    def gravity(self, q: list[float]) -> list[float]:
        p = self.p
        g1 = (p["m1"] * p["lc1"] + p["m2"] * p["l1"] + p["mp"] * p["l1"]) * p["g"]
        g2 = (p["m2"] * p["lc2"] + p["mp"] * p["l2"]) * p["g"]
        c12 = math.cos(q[0] + q[1])
        return [g1 * math.cos(q[0]) + g2 * c12, g2 * c12]

    def step(self, u: list[float], dt: float, ks: float, xs_max: float) -> None:
        p, h = self.p, self.h
        b = p["m2"] * p["l1"] * p["lc2"] + p["mp"] * p["l1"] * p["l2"]
        d = p["m2"] * p["lc2"] ** 2 + p["I2"] + p["mp"] * p["l2"] ** 2
        a = (p["m1"] * p["lc1"] ** 2 + p["I1"] + p["m2"] * (p["l1"] ** 2 + p["lc2"] ** 2) + p["I2"]
             + p["mp"] * (p["l1"] ** 2 + p["l2"] ** 2))
        c2 = math.cos(self.q[1])
        M = [[a + 2 * b * c2, d + b * c2], [d + b * c2, d]]
        J = self.jacobian(self.q)
        G = self.gravity(self.q)
        tau = [J[i] * (h["A1"] * self.P1[i] - h["A2"] * self.P2[i]) - G[i] for i in range(2)]
        det = M[0][0] * M[1][1] - M[0][1] * M[1][0]
        qdd = [(M[1][1] * tau[0] - M[0][1] * tau[1]) / det, (M[0][0] * tau[1] - M[1][0] * tau[0]) / det]
        # semi-implicit Euler: velocities first, then pressures and angles from the new velocities,
        # which keeps the undamped hydraulic oscillation from growing step by step
        for i in range(2):
            self.qd[i] += dt * qdd[i]
        y = self.lengths(self.q)
        for i in range(2):
            xs = max(-xs_max, min(xs_max, ks * u[i]))
            yd = J[i] * self.qd[i]
            V1 = h["V10"] + h["A1"] * (y[i] - self.y0[i])
            V2 = h["V20"] - h["A2"] * (y[i] - self.y0[i])

            def root(dp: float) -> float:
                return math.copysign(math.sqrt(abs(dp)), dp)

            if xs >= 0:
                Q1, Q2 = h["kq"] * xs * root(h["Ps"] - self.P1[i]), h["kq"] * xs * root(self.P2[i] - h["Pr"])
            else:
                Q1, Q2 = h["kq"] * xs * root(self.P1[i] - h["Pr"]), h["kq"] * xs * root(h["Ps"] - self.P2[i])
            self.P1[i] += dt * h["beta_e"] / V1 * (Q1 - h["A1"] * yd)
            self.P2[i] += dt * h["beta_e"] / V2 * (h["A2"] * yd - Q2)
        for i in range(2):
            self.q[i] += dt * self.qd[i]


class Driver(Node):
    def __init__(self, params: dict, pause_at: float, pause_for: float) -> None:
        super().__init__("arm_driver")
        common = params["/**"]["ros__parameters"]
        plant = params["plant_simulator"]["ros__parameters"]
        self.names = list(common.get("joint_names", ["joint1", "joint2"]))
        self.channels = [f"{j}/{q}" for q in ("P1", "P2") for j in self.names]
        self.command_names = [f"{j}/u" for j in self.names]
        self.dt = 1.0 / common["rate_hz"]
        self.valve = common["valve"]
        self.timeout = plant.get("command_timeout", 0.02)
        self.arm = SimpleArm(common, plant["initial_positions"])
        self.u = [0.0, 0.0]
        self.last_command: float | None = None
        self.sent = {"/joint_states": 0, "/chamber_pressures": 0}
        self.pause = (pause_at, pause_at + pause_for)
        self.pub_q = self.create_publisher(JointState, "/joint_states", SENSORS)
        self.pub_p = self.create_publisher(JointState, "/chamber_pressures", SENSORS)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_subscription(JointState, "/valve_command", self.on_command, COMMANDS)
        self.first_command: float | None = None

    def on_command(self, msg: JointState) -> None:
        if list(msg.name) == self.command_names and len(msg.position) == 2 and all(map(math.isfinite, msg.position)):
            self.u = list(msg.position)
            self.last_command = time.monotonic()
            self.first_command = self.first_command or self.last_command

    def tick(self) -> None:
        now = time.monotonic()
        stale = self.last_command is None or now - self.last_command > self.timeout
        t = now - (self.first_command or now)  # the pause is timed from the loop's closing
        if not (self.first_command and self.pause[0] <= t < self.pause[1]):
            stamp = self.get_clock().now().to_msg()
            q = JointState(name=self.names, position=list(self.arm.q))
            q.header.stamp = stamp
            p = JointState(name=self.channels, position=self.arm.P1 + self.arm.P2)
            p.header.stamp = stamp
            self.pub_q.publish(q)
            self.pub_p.publish(p)
            self.sent["/joint_states"] += 1
            self.sent["/chamber_pressures"] += 1
        self.arm.step([0.0, 0.0] if stale else self.u, self.dt, self.valve["ks"], self.valve["xs_max"])
        self.stale = stale

    def diagnostics(self) -> None:
        values = [KeyValue(key=f"sent {k}", value=str(v)) for k, v in self.sent.items()]
        loop = DiagnosticStatus(level=DiagnosticStatus.OK, name="arm_driver: loop", message="running", values=values)
        valve = DiagnosticStatus(
            level=DiagnosticStatus.ERROR if self.stale else DiagnosticStatus.OK, name="arm_driver: valve",
            message="command timeout: valve closed" if self.stale else "commanded",
        )
        self.pub_diag.publish(DiagnosticArray(status=[loop, valve]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--params", required=True)
    parser.add_argument("--pause-at", type=float, default=math.inf)
    parser.add_argument("--pause-for", type=float, default=0.0)
    args, ros_args = parser.parse_known_args()
    with open(args.params) as f:
        params = yaml.safe_load(f)
    rclpy.init(args=ros_args)
    node = Driver(params, args.pause_at, args.pause_for)
    node.stale = True
    period = round(node.dt * 1e9)
    deadline = time.monotonic_ns() + period
    next_diag = time.monotonic() + 1.0
    try:
        while rclpy.ok():
            while (left := deadline - time.monotonic_ns()) > 0:
                rclpy.spin_once(node, timeout_sec=left * 1e-9)
            node.tick()
            deadline += period
            if time.monotonic() > next_diag:
                node.diagnostics()
                next_diag += 1.0
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
