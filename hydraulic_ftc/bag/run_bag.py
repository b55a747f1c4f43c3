"""The run bag: a simulated run recorded as rosbag2 (version 9, MCAP storage) on the graph's topics.

The bag holds exactly :data:`hydraulic_ftc.topics.RUN_TOPICS`, one message per
sample k < ``trace.n_ok`` on every topic, stamped and logged at the sample's sim
time ``trace.stamps_ns[k]`` (from 0), so it replays like a recording of the node
graph. Samples after a plant fault are NaN and are left out.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import WriterError
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

from hydraulic_ftc import topics
from hydraulic_ftc.arm import Array
from hydraulic_ftc.bag.cdr import JointStateLayout
from hydraulic_ftc.bag.errors import BagError, BagExistsError
from hydraulic_ftc.bag.mcap_bulk import BulkWriter, name_as_rosbag2
from hydraulic_ftc.config import Config
from hydraulic_ftc.simulation import Trace

BAG_VERSION = 9
_NO_DURATION = QosTime(0, 0)  # RMW default, i.e. no deadline, lifespan or lease
QOS = Qos(
    history=QosHistory.KEEP_LAST,
    depth=10,
    reliability=QosReliability.RELIABLE,
    durability=QosDurability.VOLATILE,
    deadline=_NO_DURATION,
    lifespan=_NO_DURATION,
    liveliness=QosLiveliness.AUTOMATIC,
    liveliness_lease_duration=_NO_DURATION,
    avoid_ros_namespace_conventions=False,
)
"""Offered QoS recorded for every topic: reliable, keep last 10, volatile (the rclpy default profile)."""

ROWS_PER_BLOCK = 1024
"""Samples serialized per step: bounds the byte buffers to about 1.5 MB for two joints."""


@lru_cache(maxsize=1)
def typestore() -> Typestore:
    """The ROS 2 Jazzy message types (built once; building takes tens of milliseconds)."""
    return get_typestore(Stores.ROS2_JAZZY)


@dataclass(frozen=True)
class _Content:
    """One topic's JointState fields for samples 0..n_ok-1; None is an empty field."""

    names: list[str]
    position: Array
    velocity: Array | None = None
    effort: Array | None = None

    @property
    def lengths(self) -> tuple[int, int, int]:
        return tuple(0 if a is None else a.shape[1] for a in (self.position, self.velocity, self.effort))

    def rows(self, a: int, b: int) -> tuple[Array | None, ...]:
        return tuple(None if x is None else x[a:b] for x in (self.position, self.velocity, self.effort))


def _contents(trace: Trace, cfg: Config) -> dict[str, _Content]:
    joints = list(cfg.model.arm.joint_names)
    n, k = len(joints), trace.n_ok
    if trace.n != n:
        raise BagError(f"trace has {trace.n} joints but the configuration names {n}: {joints}")
    x, xhat, ctrl = trace.state[:k], trace.xhat[:k], trace.ctrl[:k]
    q, qd, P, xs = x[:, 0:n], x[:, n : 2 * n], x[:, 2 * n : 4 * n], x[:, 4 * n : 5 * n]

    def channels(topic: topics.Topic, values: Array) -> _Content:
        return _Content(topic.channels(cfg.model.arm.joint_names), values)

    contents = {
        topics.JOINT_STATES.name: _Content(joints, q),
        topics.CHAMBER_PRESSURES.name: channels(topics.CHAMBER_PRESSURES, P),
        topics.GROUND_TRUTH.name: _Content(joints, q, qd, trace.tau[:k]),
        topics.SPOOL_POSITION.name: channels(topics.SPOOL_POSITION, xs),
        topics.REFERENCE.name: channels(topics.REFERENCE, trace.refs[:k].reshape(k, trace.refs.shape[1] * n)),
        topics.OBSERVER_STATES.name: _Content(joints, xhat[:, 0:n], xhat[:, n : 2 * n]),
        topics.VALVE_COMMAND.name: channels(topics.VALVE_COMMAND, ctrl[:, 0]),
        # ctrl rows are [u, xs_req, e1, e2, xi, v]; the topic's channels are e1, e2, xi, v, xs, status.
        topics.CONTROLLER_STATE.name: channels(
            topics.CONTROLLER_STATE,
            np.hstack(
                [
                    ctrl[:, [2, 3, 4, 5, 1]].reshape(k, 5 * n),
                    np.repeat(trace.ctrl_status[:k, None].astype(float), n, axis=1),
                ]
            ),
        ),
    }
    if set(contents) != {t.name for t in topics.RUN_TOPICS}:
        raise BagError(f"run bag content is defined for {sorted(contents)}, not RUN_TOPICS")
    for name, c in contents.items():
        if c.position.shape[1] != len(c.names):
            raise BagError(f"{name}: {c.position.shape[1]} values for {len(c.names)} names")
    return contents


def write_run_bag(trace: Trace, cfg: Config, path: Path) -> dict[str, int]:
    """Write the run as a rosbag2 bag directory at ``path``.

    Parameters
    ----------
    trace
        The run, from :func:`hydraulic_ftc.simulation.simulate`.
    cfg
        Its configuration (joint names, control period).
    path
        Bag directory to create. It must not exist; its parent is created if needed.

    Returns
    -------
    Message count per topic name (``trace.n_ok`` each).

    Raises
    ------
    BagExistsError
        ``path`` exists (also a dangling symlink); nothing is written.
    BagError
        The trace does not fit the topic table or the JointState encoding.
    """
    path = Path(path)
    if os.path.lexists(path):
        raise BagExistsError(path)
    ts = typestore()
    contents = _contents(trace, cfg)
    stamps = np.ascontiguousarray(trace.stamps_ns[: trace.n_ok], dtype=np.int64)
    layouts = {name: JointStateLayout(ts, c.names, c.lengths) for name, c in contents.items()}
    _check_against_rosbags(layouts, contents, stamps)
    try:
        writer = BulkWriter(path, version=BAG_VERSION)
        writer.open()
    except WriterError as exc:  # created by someone else since the check above
        raise BagExistsError(path) from exc
    try:
        name_as_rosbag2(writer)
        connections = [
            writer.add_connection(t.name, t.msgtype, typestore=ts, offered_qos_profiles=[QOS])
            for t in topics.RUN_TOPICS
        ]
        writer.set_custom_data("hydraulic_ftc.period_ns", str(cfg.model.period_ns))
        writer.set_custom_data("hydraulic_ftc.samples", f"{trace.n_ok} of {len(trace.stamps_ns)}")
        for a in range(0, trace.n_ok, ROWS_PER_BLOCK):
            b = min(a + ROWS_PER_BLOCK, trace.n_ok)
            payloads = [layouts[t.name].serialize(stamps[a:b], *contents[t.name].rows(a, b)) for t in topics.RUN_TOPICS]
            writer.write_rows(connections, stamps[a:b], payloads)
        writer.close()
    except BaseException:
        # The directory is ours (it did not exist); a half-written bag would only block the next attempt.
        writer.abort()
        shutil.rmtree(path, ignore_errors=True)
        raise
    return {t.name: writer.counts[c.id] for t, c in zip(topics.RUN_TOPICS, connections, strict=True)}


def _check_against_rosbags(layouts: dict[str, JointStateLayout], contents: dict[str, _Content], stamps: Array) -> None:
    """Compare the first and last message of each topic with rosbags' own serialization.

    A cheap guard at every write: the template method assumes a value-independent
    layout, and this catches it failing before a wrong bag is written.
    """
    for name, layout in layouts.items():
        for k in {0, len(stamps) - 1} if len(stamps) else ():
            fields = contents[name].rows(k, k + 1)
            fast = layout.serialize(stamps[k : k + 1], *fields)[0].tobytes()
            empty = np.empty(0)
            slow = layout.reference(int(stamps[k]), *(empty if f is None else f[0] for f in fields))
            if fast != slow:
                raise BagError(f"{name}: templated CDR of sample {k} differs from rosbags' serialize_cdr")
