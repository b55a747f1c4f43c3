"""plant_simulator: integrates the plant; publishes angles and pressures, takes valve commands.

It is one implementation of the hardware-driver contract (docs/driver_contract.md):
the same topics, units, stamps, QoS, command timeout and diagnostics a driver
of the real arm provides. In lockstep it owns ``/clock``.
"""

from __future__ import annotations

import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState

from hydraulic_ftc import plant
from hydraulic_ftc.config import build_plant
from hydraulic_ftc.nodes.base import COMMAND_QOS, GraphNode, run
from hydraulic_ftc.nodes.codec import JointStateCodec
from hydraulic_ftc.nodes.messages import MalformedMessageError, to_stamp
from hydraulic_ftc.params import PLANT
from hydraulic_ftc.topics import CHAMBER_PRESSURES, GROUND_TRUTH, JOINT_STATES, SPOOL_POSITION, VALVE_COMMAND
from hydraulic_ftc.warmup import warm_up

PLANT_STATUS = {plant.STROKE_EXCEEDED: "a cylinder left its stroke", plant.NON_FINITE: "the state is no longer finite"}


class PlantSimulator(GraphNode):
    SPECS = PLANT

    def __init__(self) -> None:
        super().__init__("plant_simulator")
        self.plant_cfg = build_plant(self.model, self.values)
        self.command_codec = JointStateCodec(VALVE_COMMAND.channels(self.joint_names))
        self.q_codec = JointStateCodec(self.joint_names)
        self.p_codec = JointStateCodec(CHAMBER_PRESSURES.channels(self.joint_names))
        self.truth_codec = JointStateCodec(self.joint_names, ("position", "velocity", "effort"))
        self.xs_codec = JointStateCodec(SPOOL_POSITION.channels(self.joint_names))
        self.max_samples = self.values["max_samples"]
        self.command_timeout_ns = round(self.values["command_timeout"] * 1e9)

    def configure(self) -> None:
        warm_up(self.model, self.plant_cfg.x0)
        self.pub_q = self.publisher(JointState, JOINT_STATES.name)
        self.pub_p = self.publisher(JointState, CHAMBER_PRESSURES.name)
        self.pub_truth = self.publisher(JointState, GROUND_TRUTH.name)
        self.pub_xs = self.publisher(JointState, SPOOL_POSITION.name)
        self.pub_clock = self.publisher(Clock, "/clock", COMMAND_QOS) if self.lockstep else None
        self.sub_command = self.subscription(JointState, VALVE_COMMAND.name, self.on_command, COMMAND_QOS)

    def reset(self) -> None:
        self.x = self.plant_cfg.x0.copy()
        self.k = 0
        self.u = np.zeros(self.model.n)
        self.u_arrival_ns: int | None = None
        self.valve_closed_by_timeout = False
        self.fault = plant.OK
        self.fault_time = float("nan")
        self.finished = False
        self.last_deadline_ns: int | None = None
        self.resent = 0
        self._sample_sent_ns = 0

    def activated(self) -> None:
        if self.lockstep:
            # The first sample starts the graph: send it once the loop can close,
            # or it is lost to discovery and everything waits forever.
            self._start_timer = self.create_timer(0.01, self._start_when_matched, clock=self.steady)

    def _start_when_matched(self) -> None:
        subscribed = all(p.get_subscription_count() > 0 for p in (self.pub_q, self.pub_p, self.pub_clock))
        if subscribed and self.sub_command.get_publisher_count() > 0:
            self.destroy_timer(self._start_timer)
            self.publish_sample(0)
            self._sample_sent_ns = time.monotonic_ns()
            self._resend_timer = self.create_timer(0.25, self._resend_if_unanswered, clock=self.steady)

    def _resend_if_unanswered(self) -> None:
        """Lockstep safety net: re-send a sample that got no command within a second.

        Seeing one subscriber per topic does not prove that every other node has matched
        every publisher yet; a sample lost to that race would stall the graph for good.
        Receivers ignore a stamp they have already handled, so a re-sent sample is harmless.
        """
        if self.finished or self.fault != plant.OK:
            return
        if time.monotonic_ns() - self._sample_sent_ns > 1_000_000_000:
            self.resent += 1
            self.get_logger().warning(f"no command for sample {self.k} within 1 s: sending it again")
            self.publish_sample(self.k * self.model.period_ns)
            self._sample_sent_ns = time.monotonic_ns()

    # -- the plant --------------------------------------------------------
    def publish_sample(self, ns: int) -> None:
        """Measurements of the current state, all stamped ``ns``; in lockstep /clock first."""
        n = self.model.n
        x = self.x
        if self.pub_clock is not None:
            clock = Clock()
            clock.clock = to_stamp(ns)
            self.send(self.pub_clock, clock)
        tau = plant.joint_torque(x, self.model.arm.params, self.model.hp)
        self.send(self.pub_q, self.q_codec.encode(ns, x[0:n]))
        self.send(self.pub_p, self.p_codec.encode(ns, x[2 * n : 4 * n]))
        self.send(self.pub_truth, self.truth_codec.encode(ns, x[0:n], x[n : 2 * n], tau))
        self.send(self.pub_xs, self.xs_codec.encode(ns, x[4 * n : 5 * n]))

    def step(self, u: np.ndarray) -> None:
        if self.fault != plant.OK:
            return  # a faulted plant holds its last state; the diagnostics say why
        m = self.model
        x, status = plant.plant_step(self.x, u, m.dt, self.plant_cfg.substeps, m.arm.params, m.hp, m.vp, m.yL_ref)
        if status != plant.OK:
            self.fault = status
            self.fault_time = (self.k + 1) * m.dt
            self.get_logger().error(f"plant fault at t = {self.fault_time:.3f} s: {PLANT_STATUS[status]}")
            return
        self.x = x
        self.k += 1

    def on_command(self, data: bytes) -> None:
        if not self.active:
            return
        try:
            ns, (u,) = self.command_codec.decode(data)
        except MalformedMessageError as exc:
            self.drop(VALVE_COMMAND.name, str(exc))
            return
        if not self.lockstep:
            self.u = u
            self.u_arrival_ns = time.monotonic_ns()
            return
        if ns != self.k * self.model.period_ns:
            self.drop(VALVE_COMMAND.name, f"command for t = {ns} ns while at sample {self.k}")
            return
        if self.fault != plant.OK or (self.max_samples and self.k + 1 >= self.max_samples):
            self.finished = True  # a faulted plant holds still; re-sending its sample would loop forever
            return
        start = time.monotonic_ns()
        self.timing.start(start)
        self.step(u)
        self.publish_sample(self.k * self.model.period_ns)
        self._sample_sent_ns = time.monotonic_ns()
        self.timing.stop(start, self._sample_sent_ns)

    def tick(self, deadline_ns: int) -> None:
        """Catch the plant up to this deadline, then sample it.

        A simulated plant must keep pace with the wall clock as a real one does: after
        skipped deadlines it integrates every period that passed (command held), so that
        its time and its stamps (the deadline on the ROS clock) stay consistent, and the
        observer, which integrates over stamp differences, sees the plant it models.
        """
        period = self.model.period_ns
        periods = 0 if self.last_deadline_ns is None else (deadline_ns - self.last_deadline_ns) // period
        self.last_deadline_ns = deadline_ns
        age = None if self.u_arrival_ns is None else time.monotonic_ns() - self.u_arrival_ns
        stale = age is None or age > self.command_timeout_ns
        if stale and not self.valve_closed_by_timeout and self.u_arrival_ns is not None:
            self.get_logger().warning("no valve command for the command timeout: closing the valve")
        self.valve_closed_by_timeout = stale and self.u_arrival_ns is not None
        u = np.zeros(self.model.n) if stale else self.u
        for _ in range(periods):
            self.step(u)
        self.publish_sample(self.wall_ns(deadline_ns))

    def statuses(self) -> list[DiagnosticStatus]:
        values = [
            KeyValue(key="sample", value=str(self.k)),
            KeyValue(key="resent_samples", value=str(self.resent)),
            KeyValue(key="sim_time_s", value=f"{self.k * self.model.dt:.6f}"),
        ]
        if self.fault != plant.OK:
            return [
                DiagnosticStatus(
                    level=DiagnosticStatus.ERROR,
                    name="plant_simulator: plant",
                    message=f"fault at t = {self.fault_time:.3f} s: {PLANT_STATUS[self.fault]}",
                    values=values,
                )
            ]
        if self.valve_closed_by_timeout:
            return [
                DiagnosticStatus(
                    level=DiagnosticStatus.ERROR,
                    name="plant_simulator: valve",
                    message="command timeout: valve closed",
                    values=values,
                )
            ]
        if not self.lockstep and self.u_arrival_ns is None and self.active:
            return [
                DiagnosticStatus(
                    level=DiagnosticStatus.STALE,
                    name="plant_simulator: valve",
                    message="no command yet: valve closed",
                    values=values,
                )
            ]
        return [
            DiagnosticStatus(
                level=DiagnosticStatus.OK, name="plant_simulator: valve", message="commanded", values=values
            )
        ]


def main(args: list[str] | None = None) -> int:
    return run(PlantSimulator, args)
