"""What every node of the graph shares: parameters, lifecycle, clock modes, timing, diagnostics.

Lifecycle as in ros2_controllers: parameters are declared and validated on
construction, publishers and subscriptions are made on configure, state is reset
on activate. A node computes and publishes only while active.

Clock modes:

* ``realtime``: nodes with a fixed-rate loop (plant, trajectory) run it against
  ``time.monotonic_ns()`` absolute deadlines, spinning the executor until each
  deadline; the observer and controller update as each sample arrives, as
  ros2_control's read-update-write does, and their deadline loop runs the
  watchdog. Free-running loops there would add up to a period of latency per hop.
* ``lockstep``: everything is event-driven on the plant's ``/clock``; the plant
  advances only when the command for the current sample has arrived.
"""

from __future__ import annotations

import sys
import time
from collections import Counter
from collections.abc import Callable

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.clock import Clock, ClockType
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.experimental import EventsExecutor
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from hydraulic_ftc.config import ModelConfig, build_model
from hydraulic_ftc.errors import HydraulicFtcError
from hydraulic_ftc.nodes.parameters import declare
from hydraulic_ftc.nodes.stop import StopRequest
from hydraulic_ftc.params import COMMON, ParamSpec
from hydraulic_ftc.timing import LoopTiming

# Publishers offer a deep reliable history (1 s at 1 kHz), so that a recorder that falls
# behind for a moment misses nothing; the control nodes subscribe to the newest samples.
SENSOR_OFFER = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1000,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
COMMAND_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)


def latest_sample_qos(lockstep: bool) -> QoSProfile:
    """Subscriptions to sensor streams: keep the newest samples, best effort in realtime.

    Best effort never waits for a retransmission of an old sample; a short queue
    keeps a momentary delay from losing one. Lockstep needs every sample: reliable.
    """
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=10,
        reliability=ReliabilityPolicy.RELIABLE if lockstep else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.VOLATILE,
    )


GLOBAL_TOPICS = ("/clock", "/diagnostics")


def _relative(topic: str) -> str:
    """Graph topics are relative, so ``__ns`` moves a whole arm's graph; /clock and /diagnostics stay global."""
    return topic if topic in GLOBAL_TOPICS else topic.lstrip("/")


class GraphNode(LifecycleNode):
    """Base of the four nodes. Subclasses set ``SPECS`` and fill the hooks."""

    SPECS: tuple[ParamSpec, ...] = ()
    # Sample-driven nodes update per arriving sample and time themselves; their
    # deadline loop only runs watchdogs.
    SAMPLE_DRIVEN = False

    def __init__(self, name: str, **kwargs: object) -> None:
        super().__init__(name, **kwargs)
        self.values = declare(self, self.SPECS)
        self.model: ModelConfig = build_model({s.name: self.values[s.name] for s in COMMON})
        self.lockstep = self.values["mode"] == "lockstep"
        self.joint_names = tuple(self.model.arm.joint_names)
        self.timing = LoopTiming(self.model.dt)
        self.dropped: Counter[str] = Counter()
        self.sent: Counter[str] = Counter()
        self.active = False
        self.steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        # Diagnostics run on the steady clock: sim time in lockstep races ahead of 1 Hz.
        self._diag_timer = self.create_timer(1.0, self.publish_diagnostics, clock=self.steady)
        self._resources: list[object] = []
        self._sim_time = bool(self.get_parameter("use_sim_time").value)
        self._wall_offset_ns = time.time_ns() - time.monotonic_ns()

    # -- lifecycle ---------------------------------------------------------
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self.configure()
        except HydraulicFtcError as exc:
            self.get_logger().error(f"configure failed: {exc}")
            return TransitionCallbackReturn.FAILURE
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.timing = LoopTiming(self.model.dt)
        self.reset()
        self.active = True
        self.activated()
        return super().on_activate(state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.active = False
        self.publish_diagnostics()
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        for res in self._resources:
            if hasattr(res, "topic_name") and hasattr(res, "publish"):
                self.destroy_publisher(res)  # type: ignore[arg-type]
            else:
                self.destroy_subscription(res)  # type: ignore[arg-type]
        self._resources.clear()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.active = False
        return TransitionCallbackReturn.SUCCESS

    # -- hooks -------------------------------------------------------------
    def configure(self) -> None:
        """Create publishers and subscriptions (use :meth:`publisher`, :meth:`subscription`)."""

    def reset(self) -> None:
        """Reset the state before activation."""

    def activated(self) -> None:
        """Called once active (the plant publishes its first sample here in lockstep)."""

    def tick(self, deadline_ns: int) -> None:
        """Realtime only: one period of the deadline loop."""

    def statuses(self) -> list[DiagnosticStatus]:
        """Node-specific diagnostic statuses besides the loop's."""
        return []

    # -- helpers -----------------------------------------------------------
    def _x0(self) -> np.ndarray:
        """A plausible plant state for warming up kernels: at rest at the neutral posture."""
        n = self.model.n
        P = np.full(n, 0.5 * (self.model.hp.Ps + self.model.hp.Pr))
        return np.concatenate([self.model.neutral_positions, np.zeros(n), P, P, np.zeros(n)])

    def publisher(self, msg_type: type, topic: str, qos: QoSProfile = SENSOR_OFFER):  # type: ignore[no-untyped-def]
        pub = self.create_publisher(msg_type, _relative(topic), qos)
        self._resources.append(pub)
        return pub

    def subscription(self, msg_type: type, topic: str, callback: Callable, qos: QoSProfile, raw: bool = True):  # type: ignore[no-untyped-def]
        """A subscription; ``raw``: the callback gets CDR bytes, for a :class:`JointStateCodec`."""
        sub = self.create_subscription(msg_type, _relative(topic), callback, qos, raw=raw)
        self._resources.append(sub)
        return sub

    def send(self, pub, msg) -> None:  # type: ignore[no-untyped-def]
        pub.publish(msg)
        self.sent[pub.topic_name] += 1

    def drop(self, topic: str, reason: str) -> None:
        self.dropped[topic] += 1
        if self.dropped[topic] in (1, 10, 100, 1000):
            self.get_logger().warning(f"dropped message on {topic} ({self.dropped[topic]} so far): {reason}")

    def wall_ns(self, monotonic_ns: int) -> int:
        """ROS time [ns] of a ``time.monotonic_ns()`` instant, e.g. a loop deadline (realtime only)."""
        return monotonic_ns + self._wall_offset_ns

    def ros_now_ns(self) -> int:
        """ROS time [ns]; without sim time that is the system clock, read without rclpy's overhead."""
        if self._sim_time:
            return self.get_clock().now().nanoseconds
        return time.time_ns()

    def loop_status(self) -> DiagnosticStatus:
        summary = self.timing.summary()
        values = [KeyValue(key=k, value=f"{v:.6g}") for k, v in summary.items()]
        values += [KeyValue(key=f"sent {t}", value=str(n)) for t, n in sorted(self.sent.items())]
        values += [KeyValue(key=f"dropped {t}", value=str(n)) for t, n in sorted(self.dropped.items())]
        values.append(KeyValue(key="mode", value=self.values["mode"]))
        values.append(KeyValue(key="active", value=str(self.active)))
        level = DiagnosticStatus.OK
        message = "running" if self.active else "inactive"
        if self.timing.overruns or self.timing.skipped:
            level = DiagnosticStatus.WARN
            message = f"{self.timing.overruns} overruns, {self.timing.skipped} periods skipped"
        return DiagnosticStatus(level=level, name=f"{self.get_name()}: loop", message=message, values=values)

    def publish_diagnostics(self) -> None:
        msg = DiagnosticArray()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.status = [self.loop_status(), *self.statuses()]
        self._diag_pub.publish(msg)


def make_executor(kind: str):  # type: ignore[no-untyped-def]
    return EventsExecutor() if kind == "events" else SingleThreadedExecutor()


def spin_deadline_loop(executor, node: GraphNode) -> None:  # type: ignore[no-untyped-def]
    """Run ``node.tick`` at absolute ``time.monotonic_ns()`` deadlines, spinning in between.

    The executor handles callbacks until each deadline. A tick longer than a
    period is an overrun; deadlines passed meanwhile are skipped and counted,
    never bunched up.
    """
    period = node.model.period_ns
    deadline = time.monotonic_ns() + period
    while not _STOP.is_set():
        now = time.monotonic_ns()
        while now < deadline:
            executor.spin_once(timeout_sec=(deadline - now) * 1e-9)
            now = time.monotonic_ns()
        if node.SAMPLE_DRIVEN:
            deadline += period
            if node.active:
                node.tick(now)
            continue
        if node.active:
            node.timing.start(now)
            node.tick(deadline)
            end = time.monotonic_ns()
            node.timing.stop(now, end)
        else:
            end = time.monotonic_ns()
        deadline += period
        if end > deadline:
            missed = (end - deadline) // period + 1
            node.timing.skipped += int(missed)
            deadline += missed * period


_STOP = StopRequest()


def run(node_class: type[GraphNode], args: list[str] | None = None) -> int:
    """Entry point body shared by the nodes: init, construct, spin, shut down cleanly.

    SIGINT and SIGTERM end the spin in this thread (not rclpy's signal handler,
    which would invalidate the context under a publishing loop), then the node
    is deactivated, so its final diagnostics go out, and destroyed.
    """
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    _STOP.install()
    try:
        try:
            node = node_class()
        except HydraulicFtcError as exc:
            print(f"ERROR: {exc}", file=sys.stderr)
            return 2
        node.reset()  # diagnostics may report before the first activation
        executor = make_executor(node.values["executor"])
        executor.add_node(node)
        if node.values["autostart"]:
            node.trigger_configure()
            node.trigger_activate()
        try:
            if node.lockstep:
                while not _STOP.is_set():  # spin_once returns, so that a stop request is seen
                    executor.spin_once(timeout_sec=0.05)
            else:
                spin_deadline_loop(executor, node)
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        finally:
            if node.active:
                node.publish_diagnostics()  # the final figures of the run
                node.active = False
            node.destroy_node()
        return 0
    finally:
        rclpy.try_shutdown()
