"""trajectory_generator: publishes the reference and its first three derivatives at the fixed rate.

Realtime: its own deadline loop; trajectory time starts at activation and the
message is stamped with ROS time. Lockstep: one reference per ``/clock`` tick,
stamped with that sim time, so the reference is the offline simulator's.
"""

from __future__ import annotations

import time

from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState

from hydraulic_ftc.config import build_trajectory
from hydraulic_ftc.nodes.base import COMMAND_QOS, GraphNode, run
from hydraulic_ftc.nodes.codec import JointStateCodec
from hydraulic_ftc.nodes.messages import stamp_ns
from hydraulic_ftc.params import TRAJECTORY
from hydraulic_ftc.topics import REFERENCE


class TrajectoryGenerator(GraphNode):
    SPECS = TRAJECTORY

    def __init__(self) -> None:
        super().__init__("trajectory_generator")
        self.trajectory = build_trajectory(self.values, self.model.n)
        self.codec = JointStateCodec(REFERENCE.channels(self.joint_names))

    def configure(self) -> None:
        self.trajectory.sample(0.0)  # compile or load the kernels now, not at the first sample
        self.pub = self.publisher(JointState, REFERENCE.name)
        if self.lockstep:
            self.subscription(Clock, "/clock", self.on_clock, COMMAND_QOS, raw=False)

    def reset(self) -> None:
        self.t0_ns: int | None = None

    def publish(self, stamp: int, t_ns: int) -> None:
        ref = self.trajectory.sample(t_ns * 1e-9)
        self.send(self.pub, self.codec.encode(stamp, ref.ravel()))

    def on_clock(self, msg: Clock) -> None:
        if self.active:
            start = time.monotonic_ns()
            self.timing.start(start)
            ns = stamp_ns(msg.clock)
            self.publish(ns, ns)
            self.timing.stop(start, time.monotonic_ns())

    def tick(self, deadline_ns: int) -> None:
        # Trajectory time and stamp both come from the deadline, like the plant's samples.
        if self.t0_ns is None:
            self.t0_ns = deadline_ns
        self.publish(self.wall_ns(deadline_ns), deadline_ns - self.t0_ns)


def main(args: list[str] | None = None) -> int:
    return run(TrajectoryGenerator, args)
