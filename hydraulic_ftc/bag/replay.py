"""Replaying a rosbag2 bag into a live ROS 2 graph: the recorded bytes, QoS and timing.

:class:`BagReplay` reads the bag with rosbags (raw CDR bytes, nothing is
deserialized) and publishes every selected message with rclpy's
``publisher.publish(bytes)``, from one node in its own rclpy context.

* **QoS**: each topic is offered what its recorded publishers offered
  (``offered_qos_profiles`` in ``metadata.yaml``, ``conn.ext.offered_qos_profiles``
  in rosbags): their reliability and durability; mixed offers are adapted as
  rosbag2's player does (reliable if every offer is, transient-local if every
  offer is). History and depth are not in DDS discovery data, so a live
  recording stores ``history: unknown, depth: 0``; such a topic (and one
  recorded without offers, an offline run bag) gets keep last 1000, what the
  graph offers, so a burst waits for a slow reliable reader instead of being
  overwritten. Deadline, lifespan and liveliness are not copied: at another
  ``rate`` a recorded deadline or lifespan would fire or expire where the
  recording did not.
* **Timing** (the default, *timed* mode): message i is published at the
  absolute monotonic deadline ``t0 + (log_i - log_0) / rate``, where ``log`` is
  the bag's log time [ns] (receive time at the recorder). Deadlines are
  absolute, so a late publication is not carried into the next one; how late
  each publication was is measured and reported.
* **/clock** (``rosgraph_msgs/Clock``), so that nodes on sim time follow the
  replay: ``auto`` replays the recorded ``/clock`` when the bag has one (a
  lockstep bag, where the plant owned it) and synthesizes it otherwise: before a
  message whose log time is at least ``1 / clock_hz`` after the last clock
  published, a clock equal to that log time (as ``ros2 bag play --clock``).
* **Step mode** (``step_topic``), for exact reproduction of a lockstep run:
  the selected messages are grouped by their header stamp (the sample time;
  unstamped messages join the group of the last stamped one in log order), the
  groups are published in stamp order, ``/clock`` first, and group k+1 is
  published only once a message stamped k has arrived on ``step_topic`` (for
  the graph: the controller's ``/valve_command``). If the bag holds
  ``step_topic`` itself, only the groups that were answered in the recording
  wait. This is what the lockstep plant does, so the nodes see each sample's
  inputs complete before the next sample's, whatever DDS does with the
  ordering between topics. A fixed slow rate would only make that likely, and
  the observer keeps one sample per input topic: a sample k+1 angle arriving
  before sample k's pressures loses sample k.
* ``wait_for``: before the first publication, wait until each replayed
  publisher has matched the given number of subscriptions (DDS matching, not
  just graph discovery), and in step mode until the step subscription has
  matched a publisher, so that nothing is published into the void.

Limits worth knowing:

* Timed mode streams the bag (memory stays flat); step mode holds the selected
  messages in memory (about 150 bytes per JointState: 12 MB for a 20 s,
  1 kHz run's four sensor topics).
* Sleep granularity: a publication is typically 0.05-0.2 ms behind its deadline
  on Linux; each raw publish costs about 10-20 us of CPU, so one replay process
  sustains a few 10 000 messages/s.
* Matching is seen from the publisher's side. A reliable subscription then gets
  everything; a best-effort one (the graph's nodes in realtime mode) may still
  drop the first messages, until DDS discovery has matched on its side too.
* At the end the replay waits (at most ``ack_timeout_s``) until every reliable
  reader has acknowledged every message, as ``ros2 bag play
  --wait-for-all-acked`` does: destroying a writer discards what a late or busy
  reader has not yet received. With Fast DDS this adds about 3 s (its
  heartbeat period) whenever a reliable reader is connected.
* ``loop`` jumps ``/clock`` back at each pass, as ``ros2 bag play --loop`` does;
  step mode cannot loop (the stamps repeat, and a node ignores samples older
  than its last).
* The installed message classes are trusted to match the bag's schemas (type
  hashes are not compared).
"""

from __future__ import annotations

import math
import struct
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from hydraulic_ftc.bag.errors import BagError, MessageTypeError, MissingTopicError, NotABagError
from hydraulic_ftc.bag.msgtypes import message_class
from hydraulic_ftc.bag.qos import common_policies

CLOCK_TOPIC = "/clock"
CLOCK_TYPE = "rosgraph_msgs/msg/Clock"
ClockMode = Literal["auto", "recorded", "synthesized", "none"]
CLOCK_MODES: tuple[str, ...] = ("auto", "recorded", "synthesized", "none")

DEFAULT_DEPTH = 1000
"""Publisher history [messages] for a topic recorded without offers: 1 s of a 1 kHz topic, as the graph offers."""

DEFAULT_CLOCK_HZ = 1000.0
"""Synthesized /clock: at most this many clock messages per second of bag time [Hz]."""

_CDR_LE = b"\x00\x01\x00\x00"  # encapsulation header: plain CDR, little endian, no options
_STAMP_LE = struct.Struct("<iI")
_STAMP_BE = struct.Struct(">iI")
_STAMPED_FIRST_FIELDS = ("std_msgs/msg/Header", "builtin_interfaces/msg/Time")
_NS = 1_000_000_000
_POLL_S = 0.01  # sleep between DDS matching checks [s]


class ReplayError(BagError):
    """A bag cannot be replayed as asked: bad options, a missing type, nobody subscribed, no answer in step mode."""


# -- reading -------------------------------------------------------------------


def resolve_bag(path: Path) -> Path:
    """The bag directory for ``path``: a bag directory itself, or a run directory holding ``bag/``.

    Raises
    ------
    NotABagError
        Neither ``path`` nor ``path/bag`` has a ``metadata.yaml``.
    """
    path = Path(path)
    if not path.exists():
        raise NotABagError(path, "it does not exist")
    if not path.is_dir():
        raise NotABagError(path, "it is not a directory")
    if (path / "metadata.yaml").is_file():
        return path
    if (path / "bag" / "metadata.yaml").is_file():
        return path / "bag"
    raise NotABagError(path, "it has no metadata.yaml (nor has bag/ in it)")


def stamp_of(data: bytes) -> int | None:
    """The leading ``builtin_interfaces/Time`` of a CDR message [ns]: a Header's stamp, or a Clock's time.

    Only meaningful for types whose first field is a Header or a Time (see :func:`is_stamped_type`);
    None when the bytes are too short or not plain CDR.
    """
    if len(data) < 12 or data[0] != 0 or data[1] not in (0, 1):
        return None
    sec, nsec = (_STAMP_LE if data[1] == 1 else _STAMP_BE).unpack_from(data, 4)
    return sec * _NS + nsec


def is_stamped_type(msgtype: str) -> bool:
    """Whether ``msgtype``'s first field is a ``std_msgs/Header`` or a ``builtin_interfaces/Time``.

    Judged by rosbags' ROS 2 Jazzy type store; a type it does not know counts as unstamped.
    """
    from hydraulic_ftc.bag.recorder import typestore

    defs = typestore().fielddefs.get(msgtype)
    if not defs or not defs[1]:
        return False
    _, (_, typename) = defs[1][0]
    return typename in _STAMPED_FIRST_FIELDS


def clock_bytes(ns: int) -> bytes:
    """A ``rosgraph_msgs/Clock`` at ``ns`` [ns] as CDR (little endian): header, then sec and nanosec."""
    sec, nsec = divmod(int(ns), _NS)
    return _CDR_LE + _STAMP_LE.pack(sec, nsec)


def _message_class(msgtype: str) -> type:
    try:
        return message_class(msgtype)
    except MessageTypeError as exc:
        raise ReplayError(str(exc)) from exc


# -- QoS -----------------------------------------------------------------------


def replay_qos(offers: Sequence[Any]) -> Any:
    """The rclpy QoS to publish a topic with, from its recorded offers (rosbags ``Qos`` tuples).

    Reliability and durability: those of the offer, or with several offers,
    reliable if all are, transient-local if all are (as rosbag2's player adapts).
    History and depth: DDS discovery does not carry them, so a live recording
    (ours or rosbag2's) stores ``history: unknown, depth: 0``; then, and for a
    topic recorded without offers, keep-last :data:`DEFAULT_DEPTH`. A known
    keep-last depth is used (the deepest of several), keep-all if any offer was.
    No offers at all: reliable, volatile, keep last :data:`DEFAULT_DEPTH`.
    """
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    reliable, transient = common_policies(offers)
    reliable = reliable or not offers
    known = [
        o
        for o in offers
        if o.history.name in ("KEEP_LAST", "KEEP_ALL") and (o.history.name == "KEEP_ALL" or o.depth > 0)
    ]
    if any(o.history.name == "KEEP_ALL" for o in known):
        history, depth = HistoryPolicy.KEEP_ALL, DEFAULT_DEPTH
    elif known:
        history, depth = HistoryPolicy.KEEP_LAST, max(int(o.depth) for o in known)
    else:
        history, depth = HistoryPolicy.KEEP_LAST, DEFAULT_DEPTH
    return QoSProfile(
        history=history,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if transient else DurabilityPolicy.VOLATILE,
    )


def _synthesized_clock_qos() -> Any:
    """What the lockstep plant offers on /clock: reliable, volatile, keep last 10."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=10,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.VOLATILE,
    )


def _qos_text(qos: Any) -> str:
    history = "keep all" if qos.history.name == "KEEP_ALL" else f"keep last {qos.depth}"
    reliability, durability = (p.name.lower().replace("_", "-") for p in (qos.reliability, qos.durability))
    return f"{reliability}, {durability}, {history}"


# -- the plan ------------------------------------------------------------------


@dataclass(frozen=True)
class TopicPlan:
    """One topic to publish: its type, QoS and how many messages one pass publishes."""

    topic: str
    msgtype: str
    qos: Any  # rclpy QoSProfile
    messages: int
    source: str  # "bag" or "synthesized"

    @property
    def qos_text(self) -> str:
        return _qos_text(self.qos)


@dataclass
class ReplayResult:
    """What a replay did. Times are wall-clock seconds; lateness is against the timed-mode deadlines."""

    counts: dict[str, int] = field(default_factory=dict)  # messages published per topic, all passes
    passes: int = 0
    wall_s: float = 0.0  # from the first to the last publication [s]
    wait_s: float = 0.0  # waiting for subscribers before the first publication [s]
    steps: int = 0  # step mode: samples answered on the step topic
    late_p50_s: float = math.nan  # timed mode: publication time behind its deadline, median [s]
    late_p99_s: float = math.nan
    late_max_s: float = math.nan
    clock: str = "none"  # "recorded", "synthesized" or "none"
    interrupted: bool = False  # a loop ended by Ctrl-C (KeyboardInterrupt)
    unacked: list[str] = field(default_factory=list)  # reliable topics not acknowledged by every reader in time


@dataclass(frozen=True)
class _Msg:
    topic: str
    log_ns: int
    data: bytes
    stamp_ns: int | None


def _parse_wait_for(spec: int | Mapping[str, int] | None, topics: Sequence[str]) -> dict[str, int]:
    """``wait_for`` as topic -> subscriptions: an int applies to every topic; a mapping may hold ``"*"``."""
    if spec is None:
        return {}
    if isinstance(spec, int):
        return {t: spec for t in topics} if spec > 0 else {}
    default = int(spec.get("*", 0))
    out = {t: default for t in topics if default > 0}
    for topic, n in spec.items():
        if topic == "*":
            continue
        if topic not in topics:
            raise ReplayError(
                f"cannot wait for subscribers on {topic}: it is not replayed (replayed: {', '.join(topics)})"
            )
        if n < 0:
            raise ReplayError(f"subscriber count for {topic} must be >= 0, not {n}")
        out[topic] = int(n)
    return {t: n for t, n in out.items() if n > 0}


class BagReplay:
    """Publishes a bag's messages into the ROS 2 graph with the recorded QoS and timing.

    Parameters
    ----------
    bag
        Bag directory (or a run directory with ``bag/``).
    topics
        Topics to replay (absolute names; a missing leading ``/`` is added). None: every topic.
        ``/clock`` is governed by ``clock``, not by this list.
    rate
        Timed mode: playback speed factor (2.0 = twice as fast), > 0.
    loop
        Timed mode: start over at the end, until interrupted.
    clock
        ``auto``: the recorded /clock if the bag has one, else synthesized from log times;
        ``recorded`` (an error if the bag has none), ``synthesized`` (the bag's /clock is
        dropped), ``none``.
    clock_hz
        Synthesized clock in timed mode: at most this many clock messages per second of bag time.
    step_topic
        Step mode: wait for a message stamped with each sample's stamp on this topic before
        publishing the next sample. None: timed mode.
    step_timeout_s
        Step mode: how long to wait for one answer [s] before giving up.
    wait_for
        Subscriptions each replayed publisher must have matched before the first
        publication: an int for every topic, or ``{topic: n, "*": n}``.
    wait_timeout_s
        How long to wait for those subscriptions [s].
    ack_timeout_s
        At the end, how long to wait for reliable readers to acknowledge every message [s].
    domain_id
        ROS domain to publish in; None: ``ROS_DOMAIN_ID`` of the environment.
    node_name
        Name of the replay's node.

    Raises
    ------
    NotABagError
        ``bag`` is not a bag directory.
    MissingTopicError
        A topic asked for is not in the bag.
    ReplayError
        Bad options or a bag rosbags cannot read.
    """

    def __init__(
        self,
        bag: Path,
        topics: Sequence[str] | None = None,
        rate: float = 1.0,
        loop: bool = False,
        clock: ClockMode = "auto",
        clock_hz: float = DEFAULT_CLOCK_HZ,
        step_topic: str | None = None,
        step_timeout_s: float = 10.0,
        wait_for: int | Mapping[str, int] | None = None,
        wait_timeout_s: float = 30.0,
        ack_timeout_s: float = 5.0,
        domain_id: int | None = None,
        node_name: str = "bag_replay",
    ) -> None:
        if not (rate > 0 and math.isfinite(rate)):
            raise ReplayError(f"rate must be a positive number, not {rate}")
        if not (clock_hz > 0 and math.isfinite(clock_hz)):
            raise ReplayError(f"clock rate must be a positive number [Hz], not {clock_hz}")
        if clock not in CLOCK_MODES:
            raise ReplayError(f"clock must be one of {', '.join(CLOCK_MODES)}, not {clock!r}")
        if step_topic is not None and loop:
            raise ReplayError(
                "step mode cannot loop: the stamps would repeat, and nodes ignore samples older than their last"
            )
        if step_timeout_s <= 0 or wait_timeout_s < 0 or ack_timeout_s < 0:
            raise ReplayError("timeouts must be positive")
        self.bag = resolve_bag(bag)
        self.rate = float(rate)
        self.loop = loop
        self.clock_hz = float(clock_hz)
        self.step_topic = None if step_topic is None else _absolute(step_topic)
        self.step_timeout_s = float(step_timeout_s)
        self.wait_timeout_s = float(wait_timeout_s)
        self.ack_timeout_s = float(ack_timeout_s)
        self.domain_id = domain_id
        self.node_name = node_name
        self._read_metadata(None if topics is None else [_absolute(t) for t in topics], clock)
        self.wait_for = _parse_wait_for(wait_for, [p.topic for p in self.plan])

    # -- set-up ---------------------------------------------------------------
    def _reader(self) -> Any:
        from rosbags.rosbag2 import Reader

        return Reader(self.bag)

    def _read_metadata(self, wanted: list[str] | None, clock: ClockMode) -> None:
        from rosbags.rosbag2 import ReaderError

        try:
            with self._reader() as reader:
                connections = list(reader.connections)
        except ReaderError as exc:
            raise ReplayError(f"cannot read bag '{self.bag}': {exc}") from exc
        except (OSError, ValueError, KeyError) as exc:  # a metadata.yaml that is not rosbag2's
            raise ReplayError(f"cannot read bag '{self.bag}': {exc}") from exc
        present = sorted({c.topic for c in connections})
        has_clock = CLOCK_TOPIC in present
        if clock == "auto":
            clock = "recorded" if has_clock else "synthesized"
        if clock == "recorded" and not has_clock:
            raise ReplayError(f"bag '{self.bag}' has no {CLOCK_TOPIC} to replay; use --clock synthesized")
        self.clock_mode: str = clock
        if wanted is not None:
            for topic in wanted:
                if topic not in present and topic != CLOCK_TOPIC:
                    raise MissingTopicError(self.bag, topic, present)
        selected = set(present if wanted is None else wanted)
        selected.discard(CLOCK_TOPIC)
        if clock == "recorded":
            selected.add(CLOCK_TOPIC)
        if self.step_topic is not None and self.step_topic in selected:
            raise ReplayError(
                f"the step topic {self.step_topic} is also replayed: the replay would answer itself; leave it out of"
                " --topics"
            )
        by_topic: dict[str, list[Any]] = {}
        for conn in connections:
            if conn.topic in selected:
                by_topic.setdefault(conn.topic, []).append(conn)
        plan = []
        for topic in sorted(by_topic):
            conns = by_topic[topic]
            types = {c.msgtype for c in conns}
            if len(types) != 1:
                raise ReplayError(f"{topic} has several types in the bag ({', '.join(sorted(types))}); leave it out")
            offers = [q for c in conns for q in (getattr(c.ext, "offered_qos_profiles", None) or [])]
            msgtype = types.pop()
            plan.append(TopicPlan(topic, msgtype, replay_qos(offers), sum(c.msgcount for c in conns), "bag"))
        if clock == "synthesized":
            plan.insert(0, TopicPlan(CLOCK_TOPIC, CLOCK_TYPE, _synthesized_clock_qos(), 0, "synthesized"))
        if not plan:
            raise ReplayError(f"nothing to replay: bag '{self.bag}' has no messages on the topics asked for")
        self.plan: list[TopicPlan] = plan
        self._connections = [c for t in by_topic.values() for c in t]
        self.step_recorded: set[int] | None = None
        self._step_type: str | None = None
        if self.step_topic is not None:
            step_conns = [c for c in connections if c.topic == self.step_topic]
            if step_conns:
                self._step_type = step_conns[0].msgtype
                self._check_step_type(self._step_type)

    def _check_step_type(self, msgtype: str) -> None:
        if not is_stamped_type(msgtype):
            raise ReplayError(
                f"step topic {self.step_topic} has type {msgtype}, which has no header stamp to identify the sample"
            )

    def _messages(self) -> Iterator[_Msg]:
        """The selected messages in log-time order, as rosbags yields them."""
        from rosbags.rosbag2 import ReaderError

        stamped = {p.topic for p in self.plan if is_stamped_type(p.msgtype)}
        try:
            with self._reader() as reader:
                for conn, log_ns, data in reader.messages(connections=self._connections):
                    raw = data if type(data) is bytes else bytes(data)  # publish() takes bytes only
                    yield _Msg(conn.topic, log_ns, raw, stamp_of(raw) if conn.topic in stamped else None)
        except ReaderError as exc:  # a chunk that does not decompress or parse, found only when reached
            raise ReplayError(f"cannot read bag '{self.bag}' any further: {exc}") from exc

    def _recorded_step_stamps(self) -> set[int] | None:
        """Stamps answered on the step topic in the recording, or None if the bag does not hold it."""
        if self._step_type is None:
            return None
        with self._reader() as reader:
            conns = [c for c in reader.connections if c.topic == self.step_topic]
            return {s for _, _, d in reader.messages(connections=conns) if (s := stamp_of(bytes(d))) is not None}

    # -- running --------------------------------------------------------------
    def run(self, progress: Callable[[int, int], None] | None = None) -> ReplayResult:
        """Publish the bag; returns what was published. Blocks until done (``loop``: until Ctrl-C, which returns).

        ``progress(done, total)`` is called now and then with messages published so far and per pass.

        Raises
        ------
        ReplayError
            Subscribers did not match in time, or (step mode) a sample was not answered in time.
        """
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        context = rclpy.Context()
        kwargs = {} if self.domain_id is None else {"domain_id": self.domain_id}
        # Our own SIGINT handling: rclpy's would shut the context down under a publishing loop.
        rclpy.init(args=[], context=context, signal_handler_options=SignalHandlerOptions.NO, **kwargs)
        result = ReplayResult(counts={p.topic: 0 for p in self.plan}, clock=self.clock_mode)
        try:
            node = rclpy.create_node(self.node_name, context=context, start_parameter_services=False)
            executor = SingleThreadedExecutor(context=context)
            executor.add_node(node)
            pubs = {p.topic: node.create_publisher(_message_class(p.msgtype), p.topic, p.qos) for p in self.plan}
            self._answered = -1
            step_sub = self._subscribe_step(node, executor) if self.step_topic is not None else None
            started = time.monotonic()
            self._wait_matched(pubs, step_sub, executor)
            result.wait_s = time.monotonic() - started
            if self.step_topic is None:
                self._run_timed(pubs, result, progress)
            else:
                self._run_stepped(pubs, executor, result, progress)
            result.unacked = self._wait_acked(pubs)
            node.destroy_node()
        finally:
            rclpy.try_shutdown(context=context)
        return result

    def _subscribe_step(self, node: Any, executor: Any) -> Any:
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

        msgtype = self._step_type or self._discover_type(node, executor, self.step_topic)
        self._check_step_type(msgtype)

        def on_answer(data: bytes) -> None:
            stamp = stamp_of(data)
            if stamp is not None and stamp > self._answered:
                self._answered = stamp

        # Reliable and deep: an answer must never be lost, or the replay would wait for nothing.
        qos = QoSProfile(
            history=HistoryPolicy.KEEP_LAST,
            depth=DEFAULT_DEPTH,
            reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.VOLATILE,
        )
        return node.create_subscription(_message_class(msgtype), self.step_topic, on_answer, qos, raw=True)

    def _discover_type(self, node: Any, executor: Any, topic: str) -> str:
        """The type of ``topic`` as the graph shows it (the bag does not hold it)."""
        deadline = time.monotonic() + self.wait_timeout_s
        while True:
            types = dict(node.get_topic_names_and_types()).get(topic)
            if types:
                if len(types) != 1:
                    raise ReplayError(f"step topic {topic} has several types on the graph: {types}")
                return types[0]
            if time.monotonic() > deadline:
                raise ReplayError(f"step topic {topic} did not appear on the graph within {self.wait_timeout_s:g} s")
            executor.spin_once(timeout_sec=_POLL_S)

    def _wait_matched(self, pubs: dict[str, Any], step_sub: Any, executor: Any) -> None:
        """Wait until every publisher has matched its subscriptions, and the step subscription a publisher."""
        deadline = time.monotonic() + self.wait_timeout_s

        def missing() -> list[str]:
            out = [
                f"{topic}: {pubs[topic].get_subscription_count()} of {n} subscriptions"
                for topic, n in self.wait_for.items()
                if pubs[topic].get_subscription_count() < n
            ]
            if step_sub is not None and step_sub.get_publisher_count() < 1:
                out.append(f"{self.step_topic}: no publisher")
            return out

        while todo := missing():
            if time.monotonic() > deadline:
                raise ReplayError(
                    f"not matched within {self.wait_timeout_s:g} s: {'; '.join(todo)}. Are the nodes running on this"
                    " ROS_DOMAIN_ID, and are their QoS compatible with the recorded offers?"
                )
            executor.spin_once(timeout_sec=_POLL_S)

    def _wait_acked(self, pubs: dict[str, Any]) -> list[str]:
        """Reliable topics whose readers have not acknowledged everything within ``ack_timeout_s``.

        Destroying a reliable writer discards what its readers have not acknowledged yet: a reader that
        matched late, or a busy one, would lose the tail of the replay (``ros2 bag play --wait-for-all-acked``).
        """
        from rclpy.duration import Duration

        deadline = time.monotonic() + self.ack_timeout_s
        unacked = []
        for topic, pub in pubs.items():
            remaining = Duration(nanoseconds=max(0, round((deadline - time.monotonic()) * _NS)))
            try:
                acked = pub.wait_for_all_acked(remaining)
            except Exception:  # an RMW without the call (RCLError "unsupported"): the replay itself is done
                acked = False
            if not acked:
                unacked.append(topic)
        return unacked

    def _run_timed(
        self, pubs: dict[str, Any], result: ReplayResult, progress: Callable[[int, int], None] | None
    ) -> None:
        publish = {t: p.publish for t, p in pubs.items()}
        counts = result.counts
        synth = publish.get(CLOCK_TOPIC) if self.clock_mode == "synthesized" else None
        clock_step = round(_NS / self.clock_hz)
        total = sum(p.messages for p in self.plan)
        late = _Lateness()
        scale = 1.0 / (self.rate * _NS)
        sleep, monotonic = time.sleep, time.monotonic
        origin: float | None = None  # monotonic time [s] at which this pass's first message is due
        first_publication = 0.0
        done = 0
        try:
            while True:
                pass_base: int | None = None  # log time [ns] of this pass's first message
                last_clock: int | None = None
                offset = 0.0
                for msg in self._messages():
                    if pass_base is None:
                        pass_base = msg.log_ns
                        if origin is None:
                            origin = first_publication = monotonic()
                    offset = (msg.log_ns - pass_base) * scale
                    deadline = origin + offset  # type: ignore[operator]
                    now = monotonic()
                    if deadline > now:
                        sleep(deadline - now)
                        now = monotonic()
                    late.add(now - deadline)
                    if synth is not None and (last_clock is None or msg.log_ns >= last_clock + clock_step):
                        synth(clock_bytes(msg.log_ns))
                        counts[CLOCK_TOPIC] += 1
                        last_clock = msg.log_ns
                    publish[msg.topic](msg.data)
                    counts[msg.topic] += 1
                    done += 1
                    if progress is not None and not done % 256:
                        progress(done, total)
                result.passes += 1
                if progress is not None:
                    progress(done, total)
                if not self.loop or pass_base is None:
                    break
                # The next pass starts at this one's last deadline: the schedule stays absolute across passes.
                origin += offset  # type: ignore[operator]
        except KeyboardInterrupt:
            if not self.loop:
                raise
            result.interrupted = True  # Ctrl-C is how a loop ends: report what was published
        finally:
            if origin is not None:
                result.wall_s = monotonic() - first_publication
            late.report(result)

    def _run_stepped(
        self, pubs: dict[str, Any], executor: Any, result: ReplayResult, progress: Callable[[int, int], None] | None
    ) -> None:
        groups = _groups(self._messages())
        recorded = self._recorded_step_stamps()
        synth = pubs.get(CLOCK_TOPIC) if self.clock_mode == "synthesized" else None
        counts = result.counts
        total = sum(len(g) for _, g in groups)
        done = 0
        t0 = time.monotonic()
        for i, (stamp, msgs) in enumerate(groups):
            if synth is not None and stamp is not None:
                synth.publish(clock_bytes(stamp))
                counts[CLOCK_TOPIC] += 1
            for msg in msgs:
                pubs[msg.topic].publish(msg.data)
                counts[msg.topic] += 1
            done += len(msgs)
            if stamp is not None and (recorded is None or stamp in recorded):
                self._await_answer(stamp, executor, i, len(groups))
                result.steps += 1
            if progress is not None and not i % 64:
                progress(done, total)
        result.passes = 1
        result.wall_s = time.monotonic() - t0
        if progress is not None:
            progress(done, total)

    def _await_answer(self, stamp: int, executor: Any, index: int, count: int) -> None:
        deadline = time.monotonic() + self.step_timeout_s
        while self._answered < stamp:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                last = "nothing yet" if self._answered < 0 else f"the last answer was stamped {self._answered} ns"
                raise ReplayError(
                    f"no {self.step_topic} stamped {stamp} ns within {self.step_timeout_s:g} s (sample {index + 1} of"
                    f" {count}; {last}). Is the node active, and does it get every input topic?"
                )
            executor.spin_once(timeout_sec=min(remaining, 0.1))


def _absolute(topic: str) -> str:
    return topic if topic.startswith("/") else "/" + topic


def _groups(messages: Iterator[_Msg]) -> list[tuple[int | None, list[_Msg]]]:
    """Messages grouped by sample stamp, in stamp order; /clock first in each group, then log order.

    An unstamped message joins the group of the last stamped message before it in log
    order (before any: a group of its own, published first, stamp None).
    """
    by_stamp: dict[int | None, list[_Msg]] = {}
    current: int | None = None
    for msg in messages:
        if msg.stamp_ns is not None:
            current = msg.stamp_ns
        by_stamp.setdefault(current if msg.stamp_ns is None else msg.stamp_ns, []).append(msg)
    ordered = sorted(by_stamp.items(), key=lambda kv: -1 if kv[0] is None else kv[0])
    # sorted() is stable: within a group, log order is kept after the clock.
    return [(stamp, sorted(msgs, key=lambda m: m.topic != CLOCK_TOPIC)) for stamp, msgs in ordered]


class _Lateness:
    """How late publications were behind their deadlines: a histogram of 10 us bins up to 1 s, and the maximum.

    Bounded memory, so that a ``loop`` replay can run for days.
    """

    BIN_S = 1e-5
    BINS = 100_000

    def __init__(self) -> None:
        self.counts = [0] * self.BINS
        self.n = 0
        self.max = -math.inf

    def add(self, late_s: float) -> None:
        self.counts[min(max(int(late_s / self.BIN_S), 0), self.BINS - 1)] += 1
        self.n += 1
        if late_s > self.max:
            self.max = late_s

    def quantile(self, q: float) -> float:
        """Upper edge of the bin holding quantile ``q`` [s] (the last bin: up to the maximum)."""
        rank, seen = q * self.n, 0
        for i, c in enumerate(self.counts):
            seen += c
            if seen >= rank and c:
                return min((i + 1) * self.BIN_S, self.max)
        return self.max

    def report(self, result: ReplayResult) -> None:
        if self.n:
            result.late_p50_s = self.quantile(0.5)
            result.late_p99_s = self.quantile(0.99)
            result.late_max_s = self.max
