"""ftc_controller: the finite-time output-feedback law (Theorem 6, eq. 20/21) as a node.

A sample is complete when the angles, pressures and estimate with one stamp
have arrived (and, in lockstep, the reference with that stamp; in realtime the
latest reference). The command carries the sample's stamp, so the plant knows
which sample it answers and the latency is measured from stamps.
"""

from __future__ import annotations

import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from sensor_msgs.msg import JointState

from hydraulic_ftc import controller as ctl
from hydraulic_ftc.config import build_controller
from hydraulic_ftc.nodes.base import COMMAND_QOS, GraphNode, latest_sample_qos, run
from hydraulic_ftc.nodes.codec import JointStateCodec
from hydraulic_ftc.nodes.messages import MalformedMessageError
from hydraulic_ftc.params import CONTROLLER
from hydraulic_ftc.topics import (
    CHAMBER_PRESSURES,
    CONTROLLER_STATE,
    JOINT_STATES,
    OBSERVER_STATES,
    REFERENCE,
    VALVE_COMMAND,
)
from hydraulic_ftc.warmup import warm_up


class FtcController(GraphNode):
    SPECS = CONTROLLER
    SAMPLE_DRIVEN = True

    def __init__(self) -> None:
        super().__init__("ftc_controller")
        self.gains = build_controller(self.values).gains
        names = self.joint_names
        self.codecs = {
            JOINT_STATES.name: JointStateCodec(names),
            CHAMBER_PRESSURES.name: JointStateCodec(CHAMBER_PRESSURES.channels(names)),
            OBSERVER_STATES.name: JointStateCodec(names, ("position", "velocity")),
            REFERENCE.name: JointStateCodec(REFERENCE.channels(names)),
            VALVE_COMMAND.name: JointStateCodec(VALVE_COMMAND.channels(names)),
            CONTROLLER_STATE.name: JointStateCodec(CONTROLLER_STATE.channels(names)),
        }
        self.watchdog_ns = self.values["watchdog_periods"] * self.model.period_ns

    def configure(self) -> None:
        warm_up(self.model, self._x0())  # compile or load the kernels now, not at the first sample
        qos = latest_sample_qos(self.lockstep)
        self.pub_u = self.publisher(JointState, VALVE_COMMAND.name, COMMAND_QOS)
        self.pub_state = self.publisher(JointState, CONTROLLER_STATE.name)
        self.subscription(JointState, JOINT_STATES.name, self.on_joint_states, qos)
        self.subscription(JointState, CHAMBER_PRESSURES.name, self.on_pressures, qos)
        self.subscription(JointState, OBSERVER_STATES.name, self.on_estimate, qos)
        self.subscription(JointState, REFERENCE.name, self.on_reference, qos)

    def reset(self) -> None:
        # Recent inputs by stamp: the pieces of one sample arrive on four topics in any order,
        # and a new sample's angles may arrive before the previous sample's estimate.
        self.q: dict[int, np.ndarray] = {}
        self.p: dict[int, np.ndarray] = {}
        self.est: dict[int, np.ndarray] = {}
        self.ref: dict[int, np.ndarray] = {}
        self.last_ns: int | None = None
        self.last_sensor_arrival_ns: int | None = None
        self.status = ctl.OK
        self.status_count = 0
        self.watchdog_tripped = False
        self.watchdog_trips = 0

    # -- inputs, each checked before it can reach the law ------------------
    def _read(self, topic: str, data: bytes) -> tuple[int, tuple[np.ndarray, ...]] | None:
        try:
            return self.codecs[topic].decode(data)
        except MalformedMessageError as exc:
            self.drop(topic, str(exc))
            return None

    def on_joint_states(self, data: bytes) -> None:
        got = self._read(JOINT_STATES.name, data)
        if got:
            _keep(self.q, got[0], got[1][0])
            self.last_sensor_arrival_ns = time.monotonic_ns()
            self.update(got[0])

    def on_pressures(self, data: bytes) -> None:
        got = self._read(CHAMBER_PRESSURES.name, data)
        if got:
            _keep(self.p, got[0], got[1][0])
            self.update(got[0])

    def on_estimate(self, data: bytes) -> None:
        got = self._read(OBSERVER_STATES.name, data)
        if got:
            _keep(self.est, got[0], got[1][1])
            self.update(got[0])

    def on_reference(self, data: bytes) -> None:
        got = self._read(REFERENCE.name, data)
        if got:
            _keep(self.ref, got[0], got[1][0].reshape(4, self.model.n))
            if self.lockstep:
                self.update(got[0])

    # -- the law -----------------------------------------------------------
    def update(self, ns: int) -> None:
        """Run the law for sample ``ns`` once all its pieces are in (and it is newer than the last one)."""
        if not self.active or (self.last_ns is not None and ns <= self.last_ns):
            return
        if ns not in self.q or ns not in self.p or ns not in self.est:
            return
        if self.lockstep:
            if ns not in self.ref:
                return
            ref = self.ref[ns]
        elif self.ref:
            ref = self.ref[next(reversed(self.ref))]  # realtime: the latest reference
        else:
            return
        start = time.monotonic_ns()
        self.timing.start(start)
        m, n = self.model, self.model.n
        u, xs, e1, e2, xi, v, status = ctl.ftc_law(
            self.q[ns],
            self.est[ns],
            self.p[ns][:n],
            self.p[ns][n:],
            ref,
            m.arm.params,
            m.hp,
            m.vp,
            self.gains,
            m.yL_ref,
        )
        if status != ctl.OK:
            self.status_count += 1
            if status != self.status:
                self.get_logger().error(f"safe output (valve closed): {ctl.STATUS_TEXT[status]}")
        self.status = status
        self.last_ns = ns
        self.send(self.pub_u, self.codecs[VALVE_COMMAND.name].encode(ns, u))
        internals = np.concatenate([e1, e2, xi, v, xs, np.full(n, float(status))])
        self.send(self.pub_state, self.codecs[CONTROLLER_STATE.name].encode(ns, internals))
        end = time.monotonic_ns()
        self.timing.stop(start, end)
        if not self.lockstep:
            self.timing.latency.add((self.ros_now_ns() - ns) * 1e-9)
        if self.watchdog_tripped:
            self.get_logger().info("sensor data back: watchdog cleared")
            self.watchdog_tripped = False

    def tick(self, now_ns: int) -> None:
        """Watchdog: stale sensor data give the safe output, valve closed."""
        if self.last_sensor_arrival_ns is None:
            return
        age = time.monotonic_ns() - self.last_sensor_arrival_ns
        if age <= self.watchdog_ns:
            return
        if not self.watchdog_tripped:
            self.watchdog_trips += 1
            self.get_logger().error(f"sensor data {age * 1e-6:.1f} ms old: safe output, valve closed")
            self.publish_diagnostics()
        self.watchdog_tripped = True
        self.send(self.pub_u, self.codecs[VALVE_COMMAND.name].encode(self.ros_now_ns(), np.zeros(self.model.n)))

    def statuses(self) -> list[DiagnosticStatus]:
        values = [
            KeyValue(key="safe_output_samples", value=str(self.status_count)),
            KeyValue(key="watchdog_trips", value=str(self.watchdog_trips)),
        ]
        if self.watchdog_tripped:
            return [
                DiagnosticStatus(
                    level=DiagnosticStatus.STALE,
                    name="ftc_controller: law",
                    message="sensor data stale: safe output, valve closed",
                    values=values,
                )
            ]
        if self.status != ctl.OK:
            return [
                DiagnosticStatus(
                    level=DiagnosticStatus.ERROR,
                    name="ftc_controller: law",
                    message=f"safe output: {ctl.STATUS_TEXT[self.status]}",
                    values=values,
                )
            ]
        return [
            DiagnosticStatus(level=DiagnosticStatus.OK, name="ftc_controller: law", message="tracking", values=values)
        ]


_KEEP = 16


def _keep(buffer: dict[int, np.ndarray], ns: int, value: np.ndarray) -> None:
    """Insert ``value`` at stamp ``ns`` and keep only the newest few samples."""
    buffer[ns] = value
    while len(buffer) > _KEEP:
        del buffer[next(iter(buffer))]


def main(args: list[str] | None = None) -> int:
    return run(FtcController, args)
