"""``hydraulic-ftc bag export BAG [--topics ...] -o FILE.csv``: the JointState topics as one time-aligned table.

Layout of the CSV:

- Comment lines first (``#``; ``pandas.read_csv(..., comment="#")`` skips
  them): what was exported, then ``# label,...`` and ``# unit,...``, CSV rows
  aligned with the columns, giving each column's name from the message's
  ``name`` list (a joint name or a ``<joint>/<quantity>`` channel label) and
  its unit from the topic table.
- The header row: ``stamp_ns,t_s``, then ``<topic>/<field>[i]`` for each
  topic, field (``position``, ``velocity``, ``effort``; empty fields have no
  columns) and index i, e.g. ``/joint_states/position[0]``.
- One row per distinct header stamp of any exported topic, sorted (an outer
  join on the stamp). ``t_s`` is the stamp minus the first one [s]. A topic
  with no message at a row's stamp has empty cells there. When a topic holds
  several messages with one stamp, the last one logged is used (as the run
  reader does); the number left out is reported.

Values are written with Python's shortest round-trip repr, so reading the CSV
back gives the bag's float64 values exactly.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from hydraulic_ftc import topics
from hydraulic_ftc.tools.common import (
    BagToolError,
    bag_topics,
    read_joint_state_topics,
    resolve_bag,
)

if TYPE_CHECKING:
    from hydraulic_ftc.bag.run_reader import JointStates

ARRAYS = ("position", "velocity", "effort")  # the JointState arrays, as in hydraulic_ftc.bag.cdr

# Units of the fields of the graph's non-channel JointState topics.
_FIELD_UNITS = {
    topics.JOINT_STATES.name: {"position": "rad"},
    topics.GROUND_TRUTH.name: {"position": "rad", "velocity": "rad/s", "effort": "N m"},
    topics.OBSERVER_STATES.name: {"position": "rad", "velocity": "rad/s"},
}
_CHANNEL_UNITS = {t.name: dict(t.quantities) for t in topics.RUN_TOPICS if t.quantities}


def _unit(topic: str, fieldname: str, label: str) -> str:
    if topic in _CHANNEL_UNITS and fieldname == "position":
        return _CHANNEL_UNITS[topic].get(label.rsplit("/", 1)[-1], "")
    return _FIELD_UNITS.get(topic, {}).get(fieldname, "")


def default_topics(types: dict[str, set[str]]) -> list[str]:
    """Every JointState topic of the bag: the graph's in topic-table order, then the others by name."""
    known = [t.name for t in topics.RUN_TOPICS if types.get(t.name) == {topics.JOINT_STATE}]
    others = sorted(t for t, m in types.items() if m == {topics.JOINT_STATE} and t not in known)
    return known + others


def aligned_table(decoded: dict[str, JointStates]) -> tuple[NDArray[np.int64], list[str], list[str], list[str], Any]:
    """The outer join on header stamps.

    Returns
    -------
    stamps_ns : (R,) sorted distinct stamps
    columns, labels, units : one entry per value column
    values : (R, C) float64, NaN where a topic has no message at the stamp
    dropped : per topic, messages left out because a later one had the same stamp
    """
    from hydraulic_ftc.bag.run_reader import latest_per_stamp

    per_topic = {name: latest_per_stamp(js) for name, js in decoded.items()}
    stamps = np.unique(np.concatenate([s for s, _ in per_topic.values()])) if per_topic else np.empty(0, np.int64)
    columns: list[str] = []
    labels: list[str] = []
    units: list[str] = []
    blocks = []
    dropped = {}
    for name, js in decoded.items():
        topic_stamps, rows = per_topic[name]
        dropped[name] = len(js) - rows.shape[0]
        where = np.searchsorted(stamps, topic_stamps)
        for f in ARRAYS:
            values = getattr(js, f)
            width = values.shape[1] if values.ndim == 2 else 0
            if not width:
                continue
            if width != len(js.names):
                raise BagToolError(f"{name}: {f} has {width} values for {len(js.names)} names {js.names}")
            block = np.full((stamps.shape[0], width), np.nan)
            block[where] = values[rows]
            blocks.append(block)
            for i, label in enumerate(js.names):
                columns.append(f"{name}/{f}[{i}]")
                labels.append(label)
                units.append(_unit(name, f, label))
    values = np.hstack(blocks) if blocks else np.empty((stamps.shape[0], 0))
    return stamps, columns, labels, units, (values, dropped)


def _csv_cell(text: str) -> str:
    """Quote a header cell that holds a comma or quote (labels are free text in a foreign bag)."""
    return '"' + text.replace('"', '""') + '"' if ("," in text or '"' in text) else text


def write_csv(
    path: Path,
    stamps: NDArray[np.int64],
    columns: list[str],
    labels: list[str],
    units: list[str],
    values: NDArray[np.float64],
    comment: str,
) -> None:
    """Write the table atomically (a temporary file renamed over ``path``)."""
    t0 = int(stamps[0]) if stamps.size else 0
    text_cols = [list(map(str, stamps.tolist())), list(map(repr, ((stamps - t0) / 1e9).tolist()))]
    holes = np.isnan(values).any(axis=0)
    for j, column in enumerate(values.T.tolist()):
        # x == x is False for NaN only: an empty cell is a sample without a message.
        text_cols.append([repr(x) if x == x else "" for x in column] if holes[j] else list(map(repr, column)))
    lines = [
        f"# {comment}",
        "# label,," + ",".join(_csv_cell(x) for x in labels),
        "# unit,ns,s," + ",".join(_csv_cell(x) for x in units),
        ",".join(["stamp_ns", "t_s", *(_csv_cell(c) for c in columns)]),
    ]
    body = "\n".join(map(",".join, zip(*text_cols, strict=True))) if stamps.size else ""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    umask = os.umask(0)
    os.umask(umask)
    try:
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes it 0600; an export is an ordinary file
        with os.fdopen(fd, "w", newline="") as f:
            f.write("\n".join(lines) + "\n")
            if body:
                f.write(body + "\n")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def cmd_export(args: argparse.Namespace, console: Any) -> int:
    """Export the chosen JointState topics of BAG to one CSV; exit 0."""
    started = time.perf_counter()
    source = resolve_bag(args.bag, None)
    out: Path = args.output
    if out.is_dir():
        raise BagToolError(f"-o {out} is a directory; give the CSV file to write")
    types = bag_topics(source.bag)
    chosen = [t.strip() for item in args.topics or [] for t in item.split(",") if t.strip()]
    wanted = list(dict.fromkeys(chosen)) if chosen else default_topics(types)
    if not wanted:
        raise BagToolError(f"bag '{source.bag}' has no {topics.JOINT_STATE} topic to export")
    decoded = read_joint_state_topics(source.bag, wanted)
    stamps, columns, labels, units, (values, dropped) = aligned_table(decoded)
    comment = (
        f"hydraulic-ftc bag export of {source.bag}: {', '.join(wanted)}; one row per header stamp (outer join), "
        "empty cell = no message with that stamp"
    )
    write_csv(out, stamps, columns, labels, units, values, comment)
    skipped = sorted(t for t, m in types.items() if m != {topics.JOINT_STATE} and not args.topics)
    console.print(
        f"wrote {out}: {stamps.shape[0]} rows x {2 + len(columns)} columns from {len(wanted)} topics "
        f"in {time.perf_counter() - started:.2f} s"
    )
    if skipped:
        console.print(f"not exported (not {topics.JOINT_STATE}): {', '.join(skipped)}")
    for name, n in dropped.items():
        if n:
            console.print(f"{name}: {n} messages repeat an earlier stamp; the last one logged of each stamp is used")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``bag export``."""
    p = subparsers.add_parser(
        "export",
        help="JointState topics as one CSV table aligned on header stamps",
        description=__doc__.split("\n", 2)[2] if __doc__ else None,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("bag", type=Path, metavar="BAG", help="run directory (params.yaml + bag/) or rosbag2 bag directory")
    p.add_argument(
        "--topics",
        nargs="+",
        metavar="TOPIC",
        default=None,
        help="JointState topics to export, space- or comma-separated (default: every one in the bag); "
        "give BAG before --topics, or it is taken for a topic",
    )
    p.add_argument("-o", "--output", type=Path, required=True, metavar="FILE.csv", help="CSV file to write")
    p.set_defaults(func=cmd_export)
