"""``hydraulic-ftc bag info BAG``: topics, types, counts, rates, duration, gaps and dropped samples.

Two independent ways to see lost messages:

- Header stamps, for topics stamped per sample (``sensor_msgs/JointState``:
  every topic of the graph): a difference between successive distinct stamps
  larger than 1.5 periods is a gap, and ``round(difference / period) - 1``
  samples are missing in it. The period is the bag's ``custom_data``
  ``hydraulic_ftc.period_ns`` when present (offline bags), else ``rate_hz`` of
  the parameters (run directory or ``--config``), else the topic's median stamp
  difference. A topic whose median difference exceeds 1.5 periods runs slower
  than the control rate and is judged against its own median.
  A stamp gap is a sample the publisher did not answer *or* a message lost
  on the way: in realtime the controller skips samples whose pieces did not
  all arrive in time.
- MCAP sequence numbers (the recorder writes the publisher's DDS sequence
  number, low 32 bits, in each message record): a jump in the sorted sequence
  numbers of a topic is a message the publisher sent and the bag lacks, i.e. a
  drop between publisher and recorder. Offline bags write 0 (no sequence).
  One publisher per topic is assumed; two publishers' interleaved numbers would
  not be told apart.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hydraulic_ftc import topics
from hydraulic_ftc.tools.common import (
    DIAGNOSTICS,
    NS_PER_S,
    WALL_CLOCK_NS,
    BagScan,
    TopicScan,
    add_bag_arguments,
    diagnostics_loops,
    fmt,
    resolve_bag,
    scan_bag,
)

PERIOD_KEY = "hydraulic_ftc.period_ns"
GAP_FACTOR = 1.5
"""A stamp difference above this many periods is a gap."""


@dataclass
class TopicStats:
    """What ``info`` reports for one topic; None where it does not apply."""

    name: str
    msgtype: str
    count: int
    rate_hz: float | None  # from log times
    stamp_span_s: float | None  # last - first header stamp
    per_sample: bool  # stamped per sample: gaps are looked for
    period_ns: int | None  # the period gaps are judged against
    own_period: bool  # period_ns is the topic's own median stamp difference
    gaps: int | None
    missing: int | None
    max_gap_ms: float | None
    repeated: int  # messages with a stamp seen before (lockstep republishes a held sample)
    out_of_order: int  # stamps below their predecessor's
    seq_gaps: int | None  # None: no sequence numbers
    seq_lost: int | None

    @property
    def has_gaps(self) -> bool:
        return bool(self.gaps) or bool(self.seq_lost)


def _median_diff(stamps: NDArray[np.int64]) -> int | None:
    d = np.diff(np.unique(stamps))
    return int(np.median(d)) if d.size else None


def topic_stats(ts: TopicScan, bag_period_ns: int | None) -> TopicStats:
    """Counts, rate, stamp gaps and sequence gaps of one topic; ``bag_period_ns`` None: use its own median."""
    count = ts.count
    span = int(ts.log_ns.max() - ts.log_ns.min()) if count > 1 else 0
    rate = (count - 1) * NS_PER_S / span if span > 0 else None
    stamps = ts.stamps_ns
    per_sample = ts.msgtype == topics.JOINT_STATE and stamps is not None
    stats = TopicStats(
        ts.name, ts.msgtype, count, rate, None, per_sample, None, False, None, None, None, 0, 0, None, None
    )
    if stamps is not None and count:
        stats.stamp_span_s = float(stamps.max() - stamps.min()) / NS_PER_S
        stats.out_of_order = int(np.sum(np.diff(stamps) < 0))
        unique = np.unique(stamps)
        stats.repeated = count - unique.shape[0]
        if per_sample:
            own = _median_diff(stamps)
            period = bag_period_ns
            if period is None or (own is not None and own > GAP_FACTOR * period):
                period, stats.own_period = own, True
            stats.period_ns = period
            d = np.diff(unique)
            if period:
                big = d[d > GAP_FACTOR * period]
                stats.gaps = int(big.size)
                stats.missing = int(np.sum(np.rint(big / period).astype(np.int64) - 1))
                stats.max_gap_ms = float(d.max()) / 1e6 if d.size else None
            else:
                stats.gaps, stats.missing = 0, 0
    seq = ts.sequence
    if seq is not None and count and np.any(seq != 0):
        d = np.diff(np.unique(seq))
        jumps = d[d > 1]
        stats.seq_gaps = int(jumps.size)
        stats.seq_lost = int(np.sum(jumps - 1))
    return stats


def bag_period(scan: BagScan, config_period_ns: int | None) -> tuple[int | None, str]:
    """The control period [ns] gaps are judged against, and where it came from."""
    raw = scan.custom_data.get(PERIOD_KEY)
    if raw is not None:
        try:
            value = int(raw)
            if value > 0:
                return value, f"custom_data {PERIOD_KEY}"
        except ValueError:
            pass
    if config_period_ns is not None:
        return config_period_ns, "rate_hz of the parameters"
    return None, "each topic's median stamp difference"


def _time(ns: int) -> str:
    if ns >= WALL_CLOCK_NS:
        return datetime.fromtimestamp(ns / NS_PER_S, tz=UTC).strftime("%Y-%m-%d %H:%M:%S.%f")[:-3] + " UTC"
    return f"{ns / NS_PER_S:.3f} s (simulation time)"


def _cell_gaps(s: TopicStats) -> tuple[str, str, str]:
    if not s.per_sample:
        return "-", "-", "-"
    gaps = fmt(s.gaps)
    missing = fmt(s.missing)
    if s.gaps:
        gaps, missing = f"[bold red]{gaps}[/]", f"[bold red]{missing}[/]"
    return gaps, missing, fmt(s.max_gap_ms, ".3g")


def _cell_seq(s: TopicStats) -> tuple[str, str]:
    if s.seq_gaps is None:
        return "-", "-"
    if s.seq_lost:
        return f"[bold red]{s.seq_gaps}[/]", f"[bold red]{s.seq_lost}[/]"
    return str(s.seq_gaps), str(s.seq_lost)


def print_info(scan: BagScan, stats: list[TopicStats], period: tuple[int | None, str], console: Any) -> None:
    """The header lines, the topic table, the verdict, and the graph's last loop diagnostics if any."""
    from rich import box
    from rich.markup import escape
    from rich.table import Table

    console.print(f"[bold]bag[/] {escape(str(scan.path))}")
    files = ", ".join(f.name for f in scan.files)
    console.print(
        f"storage {scan.storage} ({escape(files)}, {scan.size_bytes / 1e6:.2f} MB), compression {scan.compression}"
    )
    end = scan.start_ns + scan.duration_ns
    console.print(
        f"start {_time(scan.start_ns)}, end {_time(end)}; duration {scan.duration_ns / NS_PER_S:.3f} s; "
        f"{scan.message_count} messages on {len(scan.topics)} topics"
    )
    period_ns, source = period
    console.print(f"period for gaps: {fmt(None if period_ns is None else period_ns / 1e6)} ms ({source})")
    for k, v in sorted(scan.custom_data.items()):
        console.print(f"  custom_data {escape(k)}: {escape(v)}")

    table = Table(title="Topics", title_justify="left", box=box.SIMPLE_HEAD, pad_edge=False)
    table.add_column("topic", no_wrap=True)
    table.add_column("type", no_wrap=True)
    # Fixed widths, headers wrapped: rich would otherwise squeeze some headers to "miss…" to fit the console.
    for col, width in (
        ("count", 6),
        ("rate [Hz]", 7),
        ("stamp gaps", 5),
        ("missing", 7),
        ("max step [ms]", 6),
        ("seq gaps", 5),
        ("seq lost", 5),
    ):
        table.add_column(escape(col), justify="right", width=width)
    notes = []
    for s in stats:
        table.add_row(
            escape(s.name),
            escape(s.msgtype.replace("/msg/", "/")),
            str(s.count),
            fmt(s.rate_hz, ".5g"),
            *_cell_gaps(s),
            *_cell_seq(s),
        )
        if s.own_period and s.period_ns and period_ns is not None:  # slower than the control rate
            notes.append(f"{s.name}: gaps judged against its own median period {s.period_ns / 1e6:.4g} ms")
        if s.repeated:
            notes.append(f"{s.name}: {s.repeated} messages repeat an earlier stamp")
        if s.out_of_order:
            notes.append(f"{s.name}: {s.out_of_order} stamps below the previous message's")
    console.print(table)
    for note in notes:
        console.print(f"  note: {escape(note)}")
    console.print(
        "rate: messages per second of log time (the recorder's clock). "
        "stamp gaps: steps between successive header stamps > 1.5 periods; missing: the samples in them (never "
        "published, or lost). seq gaps: jumps in the MCAP sequence numbers (the publisher's DDS sequence; '-': the "
        "bag has none); seq lost: messages sent but not in the bag (dropped between publisher and recorder)."
    )
    bad = [s.name for s in stats if s.has_gaps]
    if bad:
        console.print(f"[bold red]gaps or drops[/] on {len(bad)} topics: {escape(', '.join(bad))}")
    else:
        console.print("[green]no gaps[/] in header stamps or sequence numbers")

    loops = diagnostics_loops(scan.topics.get(DIAGNOSTICS))
    if loops:
        diag = Table(title="Node loops (last /diagnostics)", title_justify="left", box=box.SIMPLE_HEAD)
        keys = (
            ("rate_hz", "rate [Hz]"),
            ("overruns", "overruns"),
            ("skipped_periods", "skipped"),
            ("period_jitter_us_p99", "jitter p99 [us]"),
            ("compute_us_p99", "compute p99 [us]"),
            ("latency_us_p50", "latency p50 [us]"),
            ("latency_us_p99", "latency p99 [us]"),
        )
        diag.add_column("node", no_wrap=True)
        for _, title in keys:
            diag.add_column(escape(title), justify="right")
        diag.add_column("dropped")
        for node, values in loops.items():
            dropped = {k[8:]: v for k, v in values.items() if k.startswith("dropped ") and v not in ("0", "0.0")}
            diag.add_row(
                escape(node),
                *(escape(_value(values.get(k))) for k, _ in keys),
                escape(", ".join(f"{t} {n}" for t, n in dropped.items()) or "0"),
            )
        console.print(diag)


def _value(text: str | None) -> str:
    """A diagnostics value for the table: ``-`` for a missing or NaN one (a node without latency)."""
    return "-" if text is None or text.lower() in ("nan", "") else text


def cmd_info(args: argparse.Namespace, console: Any) -> int:
    """Print the bag's topics and gaps; exit 0 (gaps are reported, not an error)."""
    from hydraulic_ftc.errors import HydraulicFtcError

    source = resolve_bag(args.bag, args.config)
    scan = scan_bag(source.bag, frozenset({DIAGNOSTICS}))
    config_period = None
    if PERIOD_KEY not in scan.custom_data and source.config_path is not None:
        try:
            config_period = source.config().model.period_ns
        except HydraulicFtcError as exc:
            if args.config is not None:
                raise  # asked for explicitly: its error is the answer
            console.print(f"[yellow]{source.config_path} not used for the period: {exc}[/]")
    period = bag_period(scan, config_period)
    stats = [topic_stats(ts, period[0]) for ts in scan.topics.values()]
    print_info(scan, stats, period, console)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``bag info``."""
    p = subparsers.add_parser(
        "info",
        help="topics, types, counts, rates, duration, gaps and dropped samples",
        description=__doc__.split("\n", 2)[2] if __doc__ else None,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_bag_arguments(
        p,
        "parameters file giving the control period (rate_hz) when the bag has no hydraulic_ftc.period_ns; "
        "default: a run directory's params.yaml",
    )
    p.set_defaults(func=cmd_info)
