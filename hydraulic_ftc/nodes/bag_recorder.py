"""The ``bag_recorder`` node: records a live graph to a rosbag2 bag (version 9, MCAP), losing nothing.

::

    bag_recorder --ros-args -p output:=runs/x/bag [-p topics:="[/joint_states, /diagnostics]"]
                 [-p regex:="/plant/.*"] [-p exclude:="[/rosout]"] [-p compression:=zstd]

The recording is :class:`hydraulic_ftc.bag.recorder.BagRecorder`'s: raw
subscriptions (no deserialization), QoS adapted to the publishers' offers,
publishers that appear later picked up by a discovery scan (every 0.2 s), log
time = receive time, publish time = DDS source timestamp. This node adds:

* **zstd chunk compression** (``compression:=zstd``): each MCAP chunk is
  compressed (level 1, rosbag2's ``zstd_fast`` preset), the storage-level
  compression of rosbag2's MCAP plugin, so metadata.yaml's ``compression_mode``
  stays empty and every MCAP reader reads the file as it is. (rosbags'
  ``CompressionMode.FILE``/``MESSAGE`` are bag-level and would make a file that
  MCAP readers cannot index or decode; they are not used.)
* **crash safety**: SIGINT and SIGTERM set a stop flag; the spin loop ends,
  the recorder writes what is queued, the MCAP summary and index, and
  ``metadata.yaml``. For SIGKILL and power loss, the pending chunk is closed and
  written to the file every :data:`FLUSH_PERIOD_S` (0.5 s) and a thread
  fsyncs the file every :data:`FSYNC_PERIOD_S` (0.5 s), so a kill loses the
  messages of the last flush period (measured: 0.1-0.36 s at 2 x 1 kHz; more only if
  the executor fell behind), a power loss about 1 s; ``hydraulic-ftc bag recover
  DIR`` then rebuilds the index and metadata.yaml.
* **counts for the launcher**: a ``diagnostic_msgs/DiagnosticStatus`` named
  ``bag_recorder: counts`` on ``/diagnostics`` every ``status_period`` s, and at
  once whenever a subscription matched a new publisher, with ``received
  <topic>`` (messages written), ``matched <topic>`` (publishers the subscription
  has matched), ``unmatched <topic>`` / ``skipped <topic>`` (why some are not
  recorded), ``bag`` and ``recording``. A last one goes out after the bag is
  finalised (``recording`` = False). The *final* counts are best read from the
  finalised ``metadata.yaml``: the last status may not reach anyone before the
  process exits.

Exit codes: 0 after a clean finalisation, 1 if the bag cannot be created or
writing failed (disk full: the chunks written before are recoverable), 2 for a
bad parameter. Messages start with ``ERROR:``.
"""

from __future__ import annotations

import fcntl
import os
import sys
import threading
from pathlib import Path
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor, ParameterType
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.exceptions import InvalidParameterTypeException, ParameterUninitializedException
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from hydraulic_ftc.bag.errors import BagError, RecorderError
from hydraulic_ftc.bag.recorder import DEFAULT_EXCLUDE, BagRecorder
from hydraulic_ftc.errors import HydraulicFtcError, ParameterError
from hydraulic_ftc.nodes.stop import StopRequest

NODE_NAME = "bag_recorder"
STATUS_NAME = f"{NODE_NAME}: counts"
"""Name of the DiagnosticStatus with the per-topic counts."""

COMPRESSIONS = ("none", "zstd")
ZSTD_LEVEL = 1
"""zstd level of the chunks: rosbag2's ``zstd_fast`` preset; about 3x smaller JointState chunks at ~2 ms per MiB."""

FLUSH_PERIOD_S = 0.5
"""Period of closing the pending chunk and writing it to the file [s, steady clock]: what a SIGKILL loses at most."""

FSYNC_PERIOD_S = 0.5
"""Period of ``fsync`` of the bag file [s]: with the flush, what a power loss loses at most (~1 s)."""

MATCH_CHECK_PERIOD_S = 0.1
"""Period of checking the subscriptions' matched publishers, to report a change at once [s, steady clock]."""

DIAGNOSTICS_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
"""As every node of the graph publishes /diagnostics (nodes/base.py)."""


def _descriptor(name: str, ptype: int, description: str, **extra: Any) -> ParameterDescriptor:
    return ParameterDescriptor(name=name, type=ptype, description=description, read_only=True, **extra)


PARAMETERS: dict[str, tuple[Parameter.Type, Any, ParameterDescriptor]] = {
    "output": (
        Parameter.Type.STRING,
        "",
        _descriptor("output", ParameterType.PARAMETER_STRING, "bag directory to create (must not exist); required"),
    ),
    "topics": (
        Parameter.Type.STRING_ARRAY,
        None,
        _descriptor(
            "topics",
            ParameterType.PARAMETER_STRING_ARRAY,
            "topics to record, resolved against the node's namespace; with neither topics nor regex, all topics",
        ),
    ),
    "regex": (
        Parameter.Type.STRING,
        "",
        _descriptor("regex", ParameterType.PARAMETER_STRING, "also record topics whose whole name matches this"),
    ),
    "exclude": (
        Parameter.Type.STRING_ARRAY,
        list(DEFAULT_EXCLUDE),
        _descriptor(
            "exclude", ParameterType.PARAMETER_STRING_ARRAY, "topics never recorded (replaces the default list)"
        ),
    ),
    "compression": (
        Parameter.Type.STRING,
        "none",
        _descriptor("compression", ParameterType.PARAMETER_STRING, "MCAP chunk compression: none or zstd"),
    ),
    "status_period": (
        Parameter.Type.DOUBLE,
        1.0,
        _descriptor(
            "status_period",
            ParameterType.PARAMETER_DOUBLE,
            "period of the counts status on /diagnostics [s] (0.05 to 60)",
        ),
    ),
}


class _Rosbag2Recorder(BagRecorder):
    """A :class:`BagRecorder` whose chunks are optionally zstd-compressed, and whose file is fsynced periodically.

    rosbags' MCAP storage fixes the chunk compressor when it is created, and
    ``BagRecorder.start`` creates it; it is changed right after, while the
    recorder's lock is held and before the executor spins, so that no chunk, only
    the header, has reached the file yet.
    """

    def __init__(self, node: Node, path: Path, *, compression: str, **kwargs: Any) -> None:
        super().__init__(node, path, **kwargs)
        self._compression = compression
        self._fsync_fd: int | None = None
        self._fsync_stop = threading.Event()
        self._fsync_thread: threading.Thread | None = None

    def start(self) -> None:
        super().start()
        with self._lock:
            writer = self._writer
            storage = writer.storage if writer is not None else None
            if storage is None:
                return
            if storage.chunks:  # pragma: no cover - rosbags changed: a chunk was written during start
                raise RecorderError("rosbags wrote a chunk before the recorder could configure the file")
            if self._compression == "zstd":
                import zstandard

                compressor = zstandard.ZstdCompressor(level=ZSTD_LEVEL)
                storage.compression = "zstd"
                storage.compressor = compressor.compress
            storage.bio.flush()  # the header, so that even a bag killed in its first flush period has a readable start
            # fsync on a duplicate descriptor: it stays valid whoever closes the writer's, so the thread never
            # touches a closed (or reused) descriptor number.
            self._fsync_fd = os.dup(storage.bio.fileno())
            # An advisory lock for as long as the file is written (the kernel drops it when the process dies,
            # SIGKILL included): `bag recover` refuses a file that is still being recorded.
            fcntl.flock(self._fsync_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        _fsync_dir(self.path)
        _fsync_dir(self.path.parent)
        self._fsync_thread = threading.Thread(target=self._fsync_loop, name="bag fsync", daemon=True)
        self._fsync_thread.start()

    def _fsync_loop(self) -> None:
        fd = self._fsync_fd
        while fd is not None and not self._fsync_stop.wait(FSYNC_PERIOD_S):
            try:
                os.fsync(fd)
            except OSError as exc:  # the disk is failing: the writer will see it too
                self._node.get_logger().error(f"fsync of {self.file} failed: {exc}")
                return

    def close(self) -> dict[str, int]:
        try:
            return super().close()
        finally:
            self._fsync_stop.set()
            if self._fsync_thread is not None:
                self._fsync_thread.join()
                self._fsync_thread = None
            if self._fsync_fd is not None:
                try:
                    os.fsync(self._fsync_fd)  # the finalised file, then the directory with metadata.yaml
                    _fsync_dir(self.path)
                except OSError:
                    pass
                os.close(self._fsync_fd)
                self._fsync_fd = None


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


class BagRecorderNode(Node):
    """The ``bag_recorder`` node: parameters, the recorder, the counts status. See the module docstring.

    Raises
    ------
    ParameterError
        A parameter has the wrong type or a value that is not allowed.
    RecorderError
        ``regex`` does not compile, or a name in ``topics`` or ``exclude`` is not a valid topic name.
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        values = self._declare()
        output = values["output"]
        if not output:
            raise ParameterError(f"{self.get_name()}.output", output, "the bag directory to create is required")
        if values["compression"] not in COMPRESSIONS:
            raise ParameterError(f"{self.get_name()}.compression", values["compression"], f"one of {COMPRESSIONS}")
        # Raises RecorderError for a regex that does not compile or an invalid topic name.
        self.recorder = _Rosbag2Recorder(
            self,
            Path(output),
            compression=values["compression"],
            topics=values["topics"] or None,
            regex=values["regex"] or None,
            exclude=values["exclude"],
        )
        self.values = values
        self._status_pub = self.create_publisher(DiagnosticArray, "/diagnostics", DIAGNOSTICS_QOS)
        self._reported_matches: dict[str, int] = {}
        self._own_timers: list[Any] = []

    def _declare(self) -> dict[str, Any]:
        values: dict[str, Any] = {}
        for name, (ptype, default, desc) in PARAMETERS.items():
            try:
                # An array without a default is declared by type: rclpy would take [] for a byte array.
                self.declare_parameter(name, ptype if default is None else default, desc)
                value = self.get_parameter(name).value
            except ParameterUninitializedException:
                value = []
            except InvalidParameterTypeException as exc:
                raise ParameterError(f"{self.get_name()}.{name}", str(exc), f"must be a {ptype.name.lower()}") from None
            if ptype == Parameter.Type.STRING_ARRAY:
                value = [str(v) for v in value]
            values[name] = value
        period = values["status_period"]
        if not 0.05 <= period <= 60.0:  # checked here: rclpy would drop an override outside a descriptor's range
            raise ParameterError(f"{self.get_name()}.status_period", period, "0.05 <= status_period <= 60 [s]")
        return values

    def start(self) -> None:
        """Create the bag and start recording; raises BagError (e.g. BagExistsError) if the bag cannot be created."""
        self.recorder.start()
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._own_timers = [
            # Closes chunks more often than the recorder's own 1 s timer: a SIGKILL loses at most this much.
            self.create_timer(FLUSH_PERIOD_S, self.recorder.flush, clock=steady),
            self.create_timer(self.values["status_period"], self.publish_status, clock=steady),
            self.create_timer(MATCH_CHECK_PERIOD_S, self._check_matches, clock=steady),
        ]
        self.get_logger().info(f"recording to {self.recorder.file}")
        self.publish_status()

    def status(self, recording: bool = True) -> DiagnosticStatus:
        """The counts status (see the module docstring)."""
        counts = self.recorder.counts()
        matched = self.recorder.matched_publishers() if recording else {}
        unmatched = self.recorder.unmatched()
        skipped = self.recorder.skipped()
        values = [KeyValue(key="bag", value=str(self.recorder.path)), KeyValue(key="recording", value=str(recording))]
        values += [KeyValue(key=f"received {t}", value=str(n)) for t, n in sorted(counts.items())]
        values += [KeyValue(key=f"matched {t}", value=str(n)) for t, n in sorted(matched.items())]
        values += [KeyValue(key=f"unmatched {t}", value="; ".join(p)) for t, p in sorted(unmatched.items())]
        values += [KeyValue(key=f"skipped {t}", value=why) for t, why in sorted(skipped.items())]
        level, message = DiagnosticStatus.OK, f"{sum(counts.values())} messages on {len(counts)} topics"
        if unmatched or skipped:
            level = DiagnosticStatus.WARN
            message += f"; not recorded: {sorted({*unmatched, *skipped})}"
        if not recording:
            message = "finalised: " + message
        return DiagnosticStatus(level=level, name=STATUS_NAME, message=message, hardware_id=NODE_NAME, values=values)

    def publish_status(self, recording: bool = True) -> None:
        msg = DiagnosticArray()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.status = [self.status(recording)]
        self._status_pub.publish(msg)

    def _check_matches(self) -> None:
        # The launcher waits for every publisher to be matched before it starts the graph: tell it at once.
        matched = self.recorder.matched_publishers()
        if matched != self._reported_matches:
            self._reported_matches = matched
            self.publish_status()

    def finish(self) -> dict[str, int]:
        """Stop recording and finalise the bag (summary, index, metadata.yaml); return the final counts.

        Raises RecorderError if writing failed (the bag is then incomplete, and recoverable).
        """
        for timer in self._own_timers:
            self.destroy_timer(timer)
        self._own_timers = []
        try:
            counts = self.recorder.close()
        finally:
            self.publish_status(recording=False)
            # Best effort only: readers of the final counts should prefer metadata.yaml.
            self._status_pub.wait_for_all_acked(Duration(seconds=1.0))
        return counts


_STOP = StopRequest()


def main(args: list[str] | None = None) -> int:
    """Entry point: record until SIGINT or SIGTERM, then finalise the bag (exit codes in the module docstring)."""
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    _STOP.install()
    try:
        try:
            node = BagRecorderNode()
        except (ParameterError, RecorderError) as exc:
            print(f"ERROR: {exc}", file=sys.stderr)
            return 2
        try:
            try:
                node.start()
            except BagError as exc:
                print(f"ERROR: {exc}", file=sys.stderr)
                return 1
            # EventsExecutor: half the recorder's CPU of the SingleThreadedExecutor (hydraulic_ftc/bag/recorder.py).
            executor = EventsExecutor()
            executor.add_node(node)
            try:
                while not _STOP.is_set():  # spin_once returns, so that the stop flag is seen within 0.1 s
                    executor.spin_once(timeout_sec=0.1)
            finally:
                executor.remove_node(node)
                executor.shutdown()
            try:
                counts = node.finish()
            except HydraulicFtcError as exc:
                print(f"ERROR: {exc}", file=sys.stderr)
                return 1
            total = sum(counts.values())
            print(f"bag_recorder: finalised {node.recorder.file}: {total} messages {counts}", flush=True)
            return 0
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
