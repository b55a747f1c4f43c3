"""ftc_observer: the finite-time velocity observer (Theorem 7) on angles and pressures.

Each sample (angles and pressures with the same stamp) advances the estimate
over the time since the previous sample, exactly as the offline simulator does.
"""

from __future__ import annotations

import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticStatus
from sensor_msgs.msg import JointState

from hydraulic_ftc.config import build_observer
from hydraulic_ftc.nodes.base import GraphNode, latest_sample_qos, run
from hydraulic_ftc.nodes.codec import JointStateCodec
from hydraulic_ftc.nodes.messages import MalformedMessageError
from hydraulic_ftc.observer import observer_update
from hydraulic_ftc.params import OBSERVER
from hydraulic_ftc.topics import CHAMBER_PRESSURES, JOINT_STATES, OBSERVER_STATES
from hydraulic_ftc.warmup import warm_up


class FtcObserver(GraphNode):
    SPECS = OBSERVER
    SAMPLE_DRIVEN = True

    def __init__(self) -> None:
        super().__init__("ftc_observer")
        self.obs = build_observer(self.values)
        self.q_codec = JointStateCodec(self.joint_names)
        self.p_codec = JointStateCodec(CHAMBER_PRESSURES.channels(self.joint_names))
        self.est_codec = JointStateCodec(self.joint_names, ("position", "velocity"))
        self.stale_after_ns = 5 * self.model.period_ns

    def configure(self) -> None:
        warm_up(self.model, self._x0())  # compile or load the kernels now, not at the first sample
        qos = latest_sample_qos(self.lockstep)
        self.pub = self.publisher(JointState, OBSERVER_STATES.name)
        self.subscription(JointState, JOINT_STATES.name, self.on_joint_states, qos)
        self.subscription(JointState, CHAMBER_PRESSURES.name, self.on_pressures, qos)

    def reset(self) -> None:
        self.q: tuple[int, np.ndarray] | None = None
        self.p: tuple[int, np.ndarray] | None = None
        self.last_ns: int | None = None
        self.y_prev = np.zeros((3, self.model.n))
        self.x1h = np.zeros(self.model.n)
        self.x2h = np.zeros(self.model.n)
        self.last_arrival_ns: int | None = None

    def on_joint_states(self, data: bytes) -> None:
        try:
            ns, (q,) = self.q_codec.decode(data)
        except MalformedMessageError as exc:
            self.drop(JOINT_STATES.name, str(exc))
            return
        self.q = (ns, q)
        self.update()

    def on_pressures(self, data: bytes) -> None:
        try:
            ns, (p,) = self.p_codec.decode(data)
        except MalformedMessageError as exc:
            self.drop(CHAMBER_PRESSURES.name, str(exc))
            return
        self.p = (ns, p)
        self.update()

    def update(self) -> None:
        if not self.active or self.q is None or self.p is None or self.q[0] != self.p[0]:
            return
        ns = self.q[0]
        if self.last_ns is not None and ns <= self.last_ns:
            return
        start = time.monotonic_ns()
        self.timing.start(start)
        n = self.model.n
        y = np.empty((3, n))
        y[0] = self.q[1]
        y[1] = self.p[1][:n]
        y[2] = self.p[1][n:]
        if self.last_ns is None:
            self.x1h = y[0].copy()
            self.x2h = np.zeros(n)
        else:
            m = self.model
            self.x1h, self.x2h = observer_update(
                self.x1h,
                self.x2h,
                self.y_prev,
                y,
                (ns - self.last_ns) * 1e-9,
                self.obs.substeps,
                m.arm.params,
                m.hp,
                self.obs.gains,
            )
        self.y_prev = y
        self.last_ns = ns
        self.send(self.pub, self.est_codec.encode(ns, self.x1h, self.x2h))
        end = time.monotonic_ns()
        self.last_arrival_ns = end
        self.timing.stop(start, end)
        if not self.lockstep:
            self.timing.latency.add((self.ros_now_ns() - ns) * 1e-9)

    def statuses(self) -> list[DiagnosticStatus]:
        if self.last_arrival_ns is None:
            return [DiagnosticStatus(level=DiagnosticStatus.STALE, name="ftc_observer: input", message="no sample yet")]
        age = time.monotonic_ns() - self.last_arrival_ns
        if not self.lockstep and age > self.stale_after_ns:
            return [
                DiagnosticStatus(
                    level=DiagnosticStatus.STALE,
                    name="ftc_observer: input",
                    message=f"no sample for {age * 1e-6:.1f} ms",
                )
            ]
        return [DiagnosticStatus(level=DiagnosticStatus.OK, name="ftc_observer: input", message="sampling")]


def main(args: list[str] | None = None) -> int:
    return run(FtcObserver, args)
