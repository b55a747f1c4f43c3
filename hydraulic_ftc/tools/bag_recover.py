"""``hydraulic-ftc bag recover BAG_DIR``: make a bag whose recorder was killed complete and readable again."""

from __future__ import annotations

import argparse
from datetime import UTC, datetime
from pathlib import Path

HELP = "rebuild a complete, indexed bag (MCAP + metadata.yaml) from a recording that did not finish"

DESCRIPTION = """\
Rebuild a rosbag2 MCAP bag whose recorder did not finish (SIGKILL, power loss, a full
disk): its .mcap has no summary and no footer, its last chunk may be cut short or
damaged, and metadata.yaml is missing.

The file is read from the start and every intact record is kept: complete chunks
whose size and CRC-32 check out, with their schemas, channels and messages. The first
record that is cut short or damaged, and everything after it, is dropped (the bag
recorder flushes a chunk at least once a second, so that is at most the last second).
A new, complete MCAP (chunk and message indexes, statistics, CRCs) replaces the
.mcap file, the original is kept as <file>.orig (e.g. bag_0.mcap.orig), and metadata.yaml (version 9:
per-topic counts, offered QoS, type hashes, time range) is written from what was
recovered. A bag that is complete already is left as it is (only a missing
metadata.yaml is written).

Exits 0 when the bag is complete and readable afterwards, 1 with ERROR: when it
cannot be recovered (not a bag directory, no .mcap file, not MCAP, nothing intact)."""


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add the ``recover`` command to the ``bag`` subcommands."""
    p = subparsers.add_parser(
        "recover", help=HELP, description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("bag_dir", metavar="BAG_DIR", type=Path, help="the bag directory (holds the .mcap file)")
    p.set_defaults(func=cmd_recover)


def _time(ns: int) -> str:
    return datetime.fromtimestamp(ns / 1e9, tz=UTC).isoformat(timespec="milliseconds")


def cmd_recover(args: argparse.Namespace, console) -> int:  # type: ignore[no-untyped-def]
    """Recover ``args.bag_dir`` and print what was recovered; 0 on success (errors raise RecoverError)."""
    from rich import box
    from rich.markup import escape
    from rich.table import Table

    from hydraulic_ftc.bag.recover import recover

    report = recover(args.bag_dir)
    if report.complete:
        what = "wrote its missing metadata.yaml" if report.metadata_written else "nothing to do"
        console.print(f"{escape(str(report.mcap_path))} is complete already (it has its summary): {what}")
    else:
        console.print(f"recovered {escape(str(report.mcap_path))} from {report.chunks} intact chunk(s)")
    table = Table(box=box.SIMPLE_HEAD)
    for col in ("topic", "type", "messages"):
        table.add_column(col, justify="right" if col == "messages" else "left")
    for t in report.topics:
        table.add_row(escape(t.topic), escape(t.msgtype), str(t.count))
    table.add_row("[bold]all[/bold]", "", f"[bold]{report.message_count}[/bold]")
    console.print(table)
    if report.message_count:
        span = (report.end_ns - report.start_ns) * 1e-9
        console.print(f"log time {_time(report.start_ns)} .. {_time(report.end_ns)} UTC ({span:.3f} s)")
    else:
        console.print("no message was recovered")
    if report.bytes_dropped:
        console.print(
            f"[yellow]dropped {report.bytes_dropped} of {report.file_bytes} bytes from offset {report.dropped_at}: "
            f"{escape(report.dropped_reason or '')}[/yellow]"
        )
    elif not report.complete:
        console.print(f"dropped nothing: all {report.file_bytes} bytes were intact records")
    for path in report.kept:
        console.print(f"original kept as {escape(str(path))}")
    for note in report.notes:
        console.print(f"[yellow]note[/yellow]: {escape(note)}")
    return 0
