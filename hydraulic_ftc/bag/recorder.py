"""Live recording of a running graph's topics as a rosbag2 bag (version 9, MCAP storage).

:class:`BagRecorder` is a plain class handed a node, as ros2's topic_monitor is:
the node (and whoever spins it) decides the executor and the lifetime, the
recorder adds subscriptions and two steady-clock timers to it. The bag has the
layout of :mod:`hydraulic_ftc.bag.run_bag` (rosbag2 v9 directory with
``metadata.yaml`` and one ``<name>_0.mcap`` file, profile ``ros2``, chunked, chunk CRCs),
so the tools that read an offline run bag read a recording too.

What each message gets, as rosbag2 (Jazzy) records it:

* the serialized bytes as received (``raw=True`` subscriptions): nothing is
  deserialized or re-serialized;
* log time = the node's clock when the callback runs [ns] (sim time if the node
  uses sim time, else system time); this is the time rosbags and ``ros2 bag play``
  order and replay by;
* publish time = the DDS source timestamp of the sample [ns, publisher's system
  clock], falling back to the log time when the middleware gives none;
* MCAP sequence = the publisher's DDS sequence number, low 32 bits (0 if none),
  so gaps per publisher can be spotted afterwards.

QoS is adapted to the publishers' offers as rosbag2 does, and the offers are
stored as the connection's ``offered_qos_profiles``.

Limits worth knowing:

* Reliable delivery is bounded by the *publisher's* history (the graph offers
  keep-last 100): a recorder stalled for longer than 100 samples of a topic loses
  the oldest ones without any error; the recorder's own depth of 1000 only helps
  once samples reached it. Gaps show in the MCAP sequence numbers.
* Cost: about 5 us per message in this module (clock read, lock, record
  append); the rclpy executor dominates. Measured (2-core machine, Fast DDS,
  publisher in another process), process CPU per message: 8 topics x 1 kHz,
  ~39 us with rclpy's ``EventsExecutor``, ~80 us with the
  ``SingleThreadedExecutor``; 24-32 kmsg/s without loss with either, at 20-40 us,
  because each callback drains every subscription's queue; ~54 kmsg/s offered
  lost 0.3-1.6 %.
* Until :meth:`BagRecorder.close` the bag has no summary and no ``metadata.yaml``;
  after a crash the chunks flushed so far (<= ~1 s old) are readable with a
  streaming MCAP reader.
"""

from __future__ import annotations

import inspect
import os
import re
import struct
import threading
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from types import TracebackType
from typing import Any, ClassVar, Literal

import rclpy.node
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.exceptions import InvalidHandle
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.subscription import Subscription
from rclpy.timer import Timer
from rclpy.topic_endpoint_info import TopicEndpointInfo
from rclpy.topic_or_service_is_hidden import topic_or_service_is_hidden
from rosbags.interfaces import Connection, Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import StoragePlugin, WriterError
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

from hydraulic_ftc.bag.errors import BagError, BagExistsError, MessageTypeError, RecorderError
from hydraulic_ftc.bag.mcap_bulk import CHUNK_SIZE, BulkMcapStorage, BulkWriter, name_as_rosbag2
from hydraulic_ftc.bag.msgtypes import message_class
from hydraulic_ftc.bag.qos import common_policies

BAG_VERSION = 9
"""rosbag2 format version written, as by :mod:`hydraulic_ftc.bag.run_bag`."""

DEPTH = 1000
"""Subscription history depth [messages]: about 1 s of one 1 kHz topic, so that an executor stall is absorbed."""

DRAIN_MAX = 200
"""Messages one callback takes from each subscription's queue at most [messages], so that other callbacks get a turn."""

SCAN_PERIOD_S = 0.2
"""Period of the discovery scan for topics that appeared since the last one [s, steady clock]."""

FLUSH_PERIOD_S = 1.0
"""Period at which a pending chunk is written to the file and the file flushed [s, steady clock]."""

DEFAULT_EXCLUDE = ("/rosout", "/parameter_events")

_MESSAGE = struct.Struct("<BQHIQQ")  # MCAP Message record: opcode, length, channel id, sequence, log, publish time
_MESSAGE_FIELDS = _MESSAGE.size - 9  # record length without opcode and length, before the payload
_OP_MESSAGE = 0x05
_NO_TIME = 2**63 - 1  # rosbags' "no message yet" start time
_TWO_ARGUMENTS = inspect.Signature(
    [inspect.Parameter(n, inspect.Parameter.POSITIONAL_ONLY) for n in ("serialized_message", "message_info")]
)


@lru_cache(maxsize=1)
def typestore() -> Typestore:
    """The ROS 2 Jazzy message definitions written into the bag's schemas (built once, tens of ms)."""
    return get_typestore(Stores.ROS2_JAZZY)


# -- QoS ---------------------------------------------------------------------


def adapted_qos(offers: Sequence[QoSProfile], depth: int = DEPTH) -> QoSProfile:
    """The subscription QoS that matches every offer and loses as little as it can, as rosbag2 adapts it.

    RELIABLE if every publisher offers RELIABLE, else BEST_EFFORT (a reliable
    subscription would not match a best-effort publisher at all);
    TRANSIENT_LOCAL if every publisher offers it, else VOLATILE; KEEP_LAST
    ``depth`` so that bursts wait in the queue instead of being overwritten.
    """
    reliable, transient = common_policies(offers)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if transient else DurabilityPolicy.VOLATILE,
    )


def incompatibility(offer: QoSProfile, qos: QoSProfile) -> str | None:
    """Why a publisher's ``offer`` cannot match a subscription with ``qos`` (None if it can).

    Only reliability and durability: the recorder requests no deadline, liveliness or lifespan.
    """
    if qos.reliability == ReliabilityPolicy.RELIABLE and offer.reliability != ReliabilityPolicy.RELIABLE:
        return f"offers {offer.reliability.name.lower()} to a reliable subscription"
    if qos.durability == DurabilityPolicy.TRANSIENT_LOCAL and offer.durability != DurabilityPolicy.TRANSIENT_LOCAL:
        return f"offers {offer.durability.name.lower()} to a transient-local subscription"
    return None


def _qos_time(duration: Any) -> QosTime:
    # rmw's "infinite" (2**63-1 ns) becomes sec 9223372036, nsec 854775807, as in rosbag2's own metadata.
    sec, nsec = divmod(int(duration.nanoseconds), 10**9)
    return QosTime(sec, nsec)


def rosbags_qos(profile: QoSProfile) -> Qos:
    """An rclpy QoS profile (e.g. a publisher's offer) as rosbags' ``Qos``; policies map by name."""
    return Qos(
        history=QosHistory[profile.history.name],
        depth=int(profile.depth),
        reliability=QosReliability[profile.reliability.name],
        durability=QosDurability[profile.durability.name],
        deadline=_qos_time(profile.deadline),
        lifespan=_qos_time(profile.lifespan),
        liveliness=QosLiveliness[profile.liveliness.name],
        liveliness_lease_duration=_qos_time(profile.liveliness_lease_duration),
        avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions),
    )


# -- storage -----------------------------------------------------------------


class _StampedMcapStorage(BulkMcapStorage):
    """The bulk MCAP storage plus one-message writes with their own publish time and sequence."""

    def write_stamped(self, cid: int, log_time: int, publish_time: int, sequence: int, data: bytes) -> None:
        """``McapWriter.write`` with publish time and sequence set; times [ns] >= 0."""
        chunk = self.chunk
        bio = chunk.bio
        chunk.msgs[cid].append((log_time, bio.tell()))
        bio.write(_MESSAGE.pack(_OP_MESSAGE, _MESSAGE_FIELDS + len(data), cid, sequence, log_time, publish_time))
        bio.write(data)
        if log_time < chunk.message_start_time:
            chunk.message_start_time = log_time
        if log_time > chunk.message_end_time:
            chunk.message_end_time = log_time
        if log_time < self.message_start_time:
            self.message_start_time = log_time
        if log_time > self.message_end_time:
            self.message_end_time = log_time
        self.channel_stats[cid] += 1
        if bio.tell() > CHUNK_SIZE:
            self.close_chunk()

    def close_chunk(self) -> None:
        """Close the pending chunk; one holding only schemas and channels gets times 0, not start > end."""
        if self.chunk.message_start_time == _NO_TIME:
            self.chunk.message_start_time = 0
        super().close_chunk()

    def flush(self) -> None:
        """Write the pending chunk if it holds messages, then flush the file to the OS."""
        if self.chunk.msgs:
            self.close_chunk()
        self.bio.flush()

    def close(self, version: int, metadata: str) -> None:
        if self.message_start_time == _NO_TIME:  # no message at all: the statistics say 0..0
            self.message_start_time = 0
        super().close(version, metadata)


class _RecorderWriter(BulkWriter):
    """rosbags' rosbag2 writer on :class:`_StampedMcapStorage`."""

    STORAGE_PLUGINS: ClassVar[Mapping[StoragePlugin, type[BulkMcapStorage]]] = {
        **BulkWriter.STORAGE_PLUGINS,
        StoragePlugin.MCAP: _StampedMcapStorage,
    }

    def __init__(self, path: Path, *, version: Literal[8, 9] = BAG_VERSION) -> None:
        super().__init__(path, version=version)

    def write_stamped(
        self, connection: Connection, log_time: int, publish_time: int, sequence: int, data: bytes
    ) -> None:
        """Write one message; ``connection`` must be one of ours (not checked: this is the hot path)."""
        self.storage.write_stamped(connection.id, log_time, publish_time, sequence, data)  # type: ignore[union-attr]
        self.counts[connection.id] += 1
        if log_time < self.min_timestamp:
            self.min_timestamp = log_time
        if log_time > self.max_timestamp:
            self.max_timestamp = log_time

    def flush(self) -> None:
        self.storage.flush()  # type: ignore[union-attr]

    def close(self) -> None:
        if not any(self.counts.values()):
            self.min_timestamp = 0  # metadata starting_time 0 rather than rosbags' 2**63-1 for an empty bag
        super().close()


# -- recorder ----------------------------------------------------------------


def _write_received(
    writer: _RecorderWriter, connection: Connection, log_time: int, data: bytes, info: dict[str, Any]
) -> None:
    """Write one received message: log time = receive time, publish time and sequence from the DDS sample info."""
    writer.write_stamped(
        connection,
        log_time,
        info.get("source_timestamp") or log_time,
        (info.get("publication_sequence_number") or 0) & 0xFFFFFFFF,
        data,
    )


class _UnrecordableError(Exception):
    """A topic that cannot be recorded for good; the message says why."""


@dataclass
class _Recorded:
    """One recorded topic: its bag connection and its subscription (None until made, and after close)."""

    topic: str
    msgtype: str
    cls: type
    qos: QoSProfile
    connection: Connection
    subscription: Subscription | None = None


class BagRecorder:
    """Records topics of a live ROS 2 graph into a new rosbag2 bag, message for message.

    Parameters
    ----------
    node
        The node to subscribe with. Whoever owns it spins it; the recorder only
        adds subscriptions and two timers (discovery scan, flush) on the steady clock.
    path
        Bag directory to create at :meth:`start`; it must not exist then.
    topics
        Topic names to record. Relative names are resolved against ``node``.
        With neither ``topics`` nor ``regex``, every topic is recorded.
    regex
        Also record every topic whose whole name matches this regular expression
        (``re.fullmatch``, as rosbag2's ``--regex``).
    exclude
        Topic names never recorded, even if listed or matched.

    Hidden topics (a name component starting with ``_``) are recorded only if listed in ``topics``.

    Raises
    ------
    RecorderError
        ``regex`` does not compile or a topic name is invalid.
    """

    def __init__(
        self,
        node: rclpy.node.Node,
        path: Path,
        topics: Sequence[str] | None = None,
        regex: str | None = None,
        exclude: Sequence[str] = DEFAULT_EXCLUDE,
    ) -> None:
        self._node = node
        self._path = Path(path)
        self._topics = None if topics is None else self._resolve(topics)
        try:
            self._regex = None if regex is None else re.compile(regex)
        except re.error as exc:
            raise RecorderError(f"topic regex {regex!r} does not compile: {exc}") from exc
        self._exclude = self._resolve(exclude)
        # One lock for the writer and the bookkeeping: callbacks may run on other
        # executor threads than the scan, and close() may come from yet another.
        self._lock = threading.Lock()
        self._state: Literal["new", "recording", "closed"] = "new"
        self._writer: _RecorderWriter | None = None
        self._failure: OSError | None = None
        self._recorded: dict[str, _Recorded] = {}
        self._sources: tuple[_Recorded, ...] = ()  # the subscribed ones, drained by every callback
        self._counts: dict[str, int] = {}
        self._final: dict[str, int] | None = None
        self._skipped: dict[str, str] = {}  # topic -> why, for topics that will not be recorded
        self._unmatched: dict[str, list[str]] = {}  # topic -> publishers on it the subscription cannot match
        self._warned: set[tuple[str, str]] = set()
        self._timers: list[Timer] = []

    # -- public ---------------------------------------------------------------
    @property
    def path(self) -> Path:
        """The bag directory."""
        return self._path

    def start(self) -> None:
        """Create the bag, subscribe to the wanted topics that have publishers, and keep discovering new ones.

        Raises
        ------
        BagExistsError
            The bag path exists (also a dangling symlink); nothing is touched.
        BagError
            The bag directory cannot be created.
        RecorderError
            Called twice, or after :meth:`close`.
        """
        if self._state != "new":
            raise RecorderError(f"recorder of {self._path} was started already (state {self._state})")
        if os.path.lexists(self._path):
            raise BagExistsError(self._path)
        try:
            writer = _RecorderWriter(self._path)
            writer.open()
        except WriterError as exc:  # created by someone else since the check above
            raise BagExistsError(self._path) from exc
        except OSError as exc:
            raise BagError(f"cannot create bag '{self._path}': {exc}") from exc
        try:
            name_as_rosbag2(writer)  # before the first chunk: only the MCAP header is in the file yet
        except BagError:
            writer.close()
            raise
        writer.set_custom_data("hydraulic_ftc.recorder.log_time", "node clock at receive [ns]")
        writer.set_custom_data("hydraulic_ftc.recorder.publish_time", "DDS source timestamp [ns, system clock]")
        writer.set_custom_data("hydraulic_ftc.recorder.node", self._node.get_fully_qualified_name())
        with self._lock:
            self._writer = writer
            self._state = "recording"
        self.scan()
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._timers = [
            self._node.create_timer(SCAN_PERIOD_S, self.scan, clock=steady),
            self._node.create_timer(FLUSH_PERIOD_S, self.flush, clock=steady),
        ]

    @property
    def file(self) -> Path:
        """The bag's MCAP file, ``<name>_0.mcap`` as ``ros2 bag record`` names it."""
        return self._path / f"{self._path.name}_0.mcap"

    def subscribed(self) -> dict[str, str]:
        """Topic -> message type of the subscriptions made so far."""
        with self._lock:
            return {t: r.msgtype for t, r in self._recorded.items()}

    def counts(self) -> dict[str, int]:
        """Messages received and written per subscribed topic."""
        with self._lock:
            return dict(self._counts if self._final is None else self._final)

    def matched_publishers(self) -> dict[str, int]:
        """Topic -> publishers the recording subscription has matched now (0 until DDS discovery completes)."""
        with self._lock:
            subs = {t: r.subscription for t, r in self._recorded.items()}
        return {t: 0 if s is None else s.get_publisher_count() for t, s in subs.items()}

    def unmatched(self) -> dict[str, list[str]]:
        """Recorded topic -> publishers on it whose QoS offer the subscription cannot match (not recorded).

        Found by the discovery scan: a best-effort publisher that appeared on a
        topic subscribed reliably, a volatile one on a transient-local topic.
        """
        with self._lock:
            return {t: list(p) for t, p in self._unmatched.items()}

    def skipped(self) -> dict[str, str]:
        """Wanted topics that are not recorded -> why (type unknown to the bag's typestore, several types...)."""
        with self._lock:
            return dict(self._skipped)

    def close(self) -> dict[str, int]:
        """Stop recording, write the bag's summary and ``metadata.yaml``; return :meth:`counts`. Idempotent.

        Messages queued in the subscriptions are written first, then the
        subscriptions and timers are destroyed. Before :meth:`start` this only returns ``{}``.

        Raises
        ------
        RecorderError
            Writing failed while recording or while closing; the bag is
            incomplete (its ``.mcap`` has the chunks written before the failure).
        """
        with self._lock:
            if self._final is not None:
                return dict(self._final)
            self._state = "closed"
        for timer in self._timers:
            self._node.destroy_timer(timer)
        with self._lock:
            # What reached the subscriptions' queues so far goes into the bag; a message an
            # executor takes concurrently finds the writer gone below and is not recorded.
            if self._writer is not None:
                try:
                    for _ in range(DEPTH // DRAIN_MAX + 1):
                        self._drain(self._writer)
                except OSError as exc:
                    self._fail(exc)
            recorded = list(self._recorded.values())
            self._sources = ()
        for rec in recorded:
            sub, rec.subscription = rec.subscription, None
            if sub is not None:
                self._node.destroy_subscription(sub)
        with self._lock:
            writer, self._writer = self._writer, None
            self._final = dict(self._counts)
            failure = self._failure
            if writer is not None:
                try:
                    writer.close()
                except OSError as exc:
                    writer.abort()
                    failure = failure or exc
        if failure is not None:
            raise RecorderError(f"writing bag '{self._path}' failed: {failure}") from failure
        return dict(self._final)

    def __enter__(self) -> BagRecorder:
        self.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    # -- timers -----------------------------------------------------------------
    def scan(self) -> None:
        """Subscribe to wanted topics that have publishers and no subscription yet (the discovery timer).

        Also warns (once per publisher) about a publisher that appeared on a recorded
        topic with an offer the subscription cannot match: its messages are not recorded.
        """
        if self._state != "recording" or self._writer is None:
            return
        for topic, types in self._node.get_topic_names_and_types():
            if topic in self._recorded:
                self._check_offers(self._recorded[topic])
                continue
            if topic in self._skipped or not self._wanted(topic):
                continue
            if len(types) != 1:
                # rosbag2 does the same; it may resolve when an endpoint leaves, so it is retried.
                self._warn_once(topic, "types", f"not recording {topic}: it has several types {types}")
                continue
            offers = self._node.get_publishers_info_by_topic(topic)
            if not offers:
                continue  # subscribers only so far: nothing to record, and no offer to adapt the QoS to
            try:
                self._subscribe(topic, types[0], offers)
            except _UnrecordableError as exc:
                with self._lock:
                    self._skipped[topic] = str(exc)
                self._node.get_logger().warning(f"not recording {topic}: {exc}")

    def flush(self) -> None:
        """Write the pending chunk to the file and flush it (the flush timer), so that a crash loses <= ~1 s."""
        with self._lock:
            if self._writer is None:
                return
            try:
                self._writer.flush()
            except OSError as exc:
                self._fail(exc)

    # -- internals ----------------------------------------------------------------
    def _resolve(self, names: Iterable[str]) -> frozenset[str]:
        out = set()
        for name in names:
            try:
                out.add(self._node.resolve_topic_name(name))
            except Exception as exc:  # rclpy raises its own invalid-name errors from the C layer
                raise RecorderError(f"topic name {name!r} is invalid: {exc}") from exc
        return frozenset(out)

    def _wanted(self, topic: str) -> bool:
        if topic in self._exclude:
            return False
        if self._topics is not None and topic in self._topics:
            return True
        if topic_or_service_is_hidden(topic):
            return False
        if self._regex is not None:
            return self._regex.fullmatch(topic) is not None
        return self._topics is None

    def _warn_once(self, topic: str, key: str, text: str) -> None:
        if (topic, key) not in self._warned:
            self._warned.add((topic, key))
            self._node.get_logger().warning(text)

    def _subscribe(self, topic: str, msgtype: str, offers: list[TopicEndpointInfo]) -> None:
        ts = typestore()
        if msgtype not in ts.fielddefs:
            raise _UnrecordableError(f"type {msgtype} is not in the ROS 2 Jazzy typestore the bag's schemas come from")
        try:
            cls = message_class(msgtype)
        except MessageTypeError as exc:
            raise _UnrecordableError(str(exc)) from exc
        rihs01 = ts.hash_rihs01(msgtype)
        hashes = {str(o.topic_type_hash) for o in offers if o.topic_type_hash.version > 0}
        if hashes - {rihs01}:
            # The schema written would not describe the bytes recorded.
            raise _UnrecordableError(f"publishers' type hash {sorted(hashes)} differs from Jazzy's {msgtype} {rihs01}")
        profiles = [o.qos_profile for o in offers]
        qos = adapted_qos(profiles)
        if len({p.reliability for p in profiles}) > 1:
            self._node.get_logger().warning(f"{topic}: publishers offer mixed reliability; recording best effort")
        if len({p.durability for p in profiles}) > 1:
            self._node.get_logger().warning(f"{topic}: publishers offer mixed durability; recording volatile")
        with self._lock:
            if self._writer is None:
                return
            connection = self._writer.add_connection(
                topic,
                msgtype,
                typestore=ts,
                offered_qos_profiles=[rosbags_qos(p) for p in profiles],
            )
            rec = _Recorded(topic, msgtype, cls, qos, connection)
            self._recorded[topic] = rec
            self._counts[topic] = 0
        # No QoS event handlers at all. Message lost: in rmw_fastrtps 8.4 (Jazzy) taking it races
        # the DDS receive thread's on_sample_lost into an AB-BA deadlock (ros2/rmw_fastrtps#890),
        # seen here at ~60 kmsg/s. Incompatible QoS (rclpy's default handler): every handler is
        # one more waitable in each executor pass, ~18 % of the recorder's CPU with the
        # SingleThreadedExecutor; scan() checks new publishers' offers instead.
        events = SubscriptionEventCallbacks(use_default_callbacks=False)
        sub = self._node.create_subscription(cls, topic, self._callback(rec), qos, raw=True, event_callbacks=events)
        with self._lock:
            closed = self._state != "recording"
            if not closed:
                rec.subscription = sub
                self._sources = (*self._sources, rec)
        if closed:  # close() ran meanwhile and did not see this subscription
            self._node.destroy_subscription(sub)
            return
        self._node.get_logger().info(
            f"recording {topic} [{msgtype}] {qos.reliability.name.lower()} {qos.durability.name.lower()}"
            f" from {len(offers)} publisher(s)"
        )

    def _callback(self, rec: _Recorded):  # type: ignore[no-untyped-def]
        """The subscription callback of ``rec``'s topic: bytes in, MCAP messages out, no deserialization.

        It writes the message the executor delivered, then drains what is queued
        on *every* recorded subscription (:meth:`_drain`): one pass of rclpy's
        Python executor costs 50-100 us, a take about 5 us (under 1 us if there is
        nothing), so the graph's topics, published together each period, get
        recorded in one executor pass instead of one pass each.
        """
        lock = self._lock
        clock = self._node.get_clock()
        connection = rec.connection
        topic = rec.topic
        counts = self._counts

        def on_message(*args: Any) -> None:
            # rclpy's Python executors call on_message(data, info); rclpy 7.1's
            # EventsExecutor calls on_message((data, info)) (it does not unpack).
            data, info = args if len(args) == 2 else args[0]
            with lock:
                writer = self._writer
                if writer is None:  # closed, or writing failed
                    return
                try:
                    _write_received(writer, connection, clock.now().nanoseconds, data, info)
                    counts[topic] += 1
                    self._drain(writer)
                except OSError as exc:  # a chunk reached the file and the disk refused it
                    self._fail(exc)

        # rclpy passes MessageInfo only to callbacks whose signature takes exactly two arguments.
        on_message.__signature__ = _TWO_ARGUMENTS  # type: ignore[attr-defined]
        return on_message

    def _drain(self, writer: _RecorderWriter) -> None:
        """Take and write what is queued on every subscription, up to :data:`DRAIN_MAX` each (lock held)."""
        now = self._node.get_clock().now
        counts = self._counts
        for rec in self._sources:
            sub = rec.subscription
            if sub is None:
                continue
            handle, cls, connection, written = sub.handle, rec.cls, rec.connection, 0
            try:
                with handle:  # raises InvalidHandle once destroyed (close(), or the node destroyed)
                    while written < DRAIN_MAX:
                        taken = handle.take_message(cls, True)
                        if taken is None:
                            break
                        data, info = taken
                        _write_received(writer, connection, now().nanoseconds, data, info)
                        written += 1
            except InvalidHandle:
                pass
            finally:
                counts[rec.topic] += written

    def _check_offers(self, rec: _Recorded) -> None:
        unmatched = []
        for offer in self._node.get_publishers_info_by_topic(rec.topic):
            why = incompatibility(offer.qos_profile, rec.qos)
            if why is not None:
                # rosbag2 does not resubscribe either: a weaker subscription would change what the others deliver.
                who = f"{offer.node_namespace.rstrip('/')}/{offer.node_name} ({bytes(offer.endpoint_gid).hex()})"
                unmatched.append(f"{who} {why}")
                self._warn_once(rec.topic, who, f"{rec.topic}: publisher {who} {why}; its messages are NOT recorded")
        with self._lock:
            if unmatched:
                self._unmatched[rec.topic] = unmatched
            else:
                self._unmatched.pop(rec.topic, None)

    def _fail(self, exc: OSError) -> None:
        """Stop writing after an I/O error (lock held); :meth:`close` raises it."""
        self._failure = exc
        writer, self._writer = self._writer, None
        if writer is not None:
            writer.abort()
        self._node.get_logger().error(f"recording to {self._path} stopped: {exc}")
