"""``hydraulic-ftc bag replay``: publish a bag's messages into a live graph with their recorded QoS and timing."""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

HELP = "publish a bag's messages again, with their recorded timing, QoS and /clock"

DESCRIPTION = """\
Publish the messages of a rosbag2 bag (a bag directory, or a run directory with bag/) into the
ROS 2 graph of ROS_DOMAIN_ID (or --domain-id), as they were recorded: the serialized bytes,
each topic with the QoS its publishers offered (offered_qos_profiles in metadata.yaml; deadline,
lifespan and liveliness are not copied), and /clock, so that nodes on sim time follow the replay.

Timed mode (the default): message i goes out at t0 + (log_i - log_0) / RATE on the monotonic
clock (absolute deadlines; the report says how late publications were). /clock: the recorded
/clock if the bag has one (a lockstep bag), else one synthesized from the log times
(--clock-hz). --loop starts over at the end until Ctrl-C (then exits 0 with the summary).

Step mode (--step-topic TOPIC), to reproduce a lockstep run exactly: messages are grouped by
their header stamp (the sample), published sample by sample, /clock first, and sample k+1 only
after a message stamped k has arrived on TOPIC. Replaying /clock, /joint_states,
/chamber_pressures and /reference of a lockstep bag into a fresh ftc_observer and
ftc_controller (mode:=lockstep, use_sim_time:=true) with --step-topic /valve_command and
--wait-for-subscribers makes them compute the recorded estimates and commands again.

Exits 1 with ERROR: when the bag cannot be read, a topic is missing, subscribers do not match
within --wait-timeout, or (step mode) a sample is not answered within --step-timeout."""

EPILOG = """\
examples:
  hydraulic-ftc bag replay runs/lockstep-1/bag --rate 2
  hydraulic-ftc bag replay runs/rt-1 --topics /joint_states /chamber_pressures --loop
  hydraulic-ftc bag replay runs/lockstep-1 --topics /joint_states /chamber_pressures /reference \\
      --step-topic /valve_command --wait-for-subscribers /joint_states=2 \\
      --wait-for-subscribers /chamber_pressures=2 --wait-for-subscribers /reference=1
"""


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"must be a positive number, not {text}")
    return value


def _wait_spec(text: str) -> tuple[str, int]:
    """``N`` (every replayed topic) or ``TOPIC=N``."""
    topic, sep, count = text.rpartition("=")
    topic = topic if sep else "*"
    try:
        n = int(count)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected N or TOPIC=N, not {text!r}") from None
    if n < 0:
        raise argparse.ArgumentTypeError(f"subscriber count must be >= 0, not {n}")
    return topic, n


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``replay`` to the ``bag`` subcommands."""
    from hydraulic_ftc.bag.replay import CLOCK_MODES, DEFAULT_CLOCK_HZ

    p = subparsers.add_parser(
        "replay",
        help=HELP,
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("bag", type=Path, help="bag directory, or run directory holding bag/")
    p.add_argument(
        "--rate", type=_positive, default=None, help="timed mode: speed factor, 2 = twice as fast (default 1)"
    )
    p.add_argument("--topics", nargs="+", metavar="TOPIC", default=None, help="replay only these topics (default: all)")
    p.add_argument("--loop", action="store_true", help="timed mode: start over at the end, until Ctrl-C")
    p.add_argument(
        "--clock",
        choices=CLOCK_MODES,
        default="auto",
        help="/clock: auto = the recorded one if the bag has it, else synthesized from log times (default auto)",
    )
    p.add_argument(
        "--clock-hz",
        type=_positive,
        default=DEFAULT_CLOCK_HZ,
        help=f"synthesized /clock: at most this many per second of bag time (default {DEFAULT_CLOCK_HZ:g})",
    )
    p.add_argument(
        "--step-topic",
        default=None,
        metavar="TOPIC",
        help="step mode: publish sample k+1 only after a message stamped k arrived on TOPIC (e.g. /valve_command)",
    )
    p.add_argument(
        "--step-timeout", type=_positive, default=10.0, help="step mode: seconds to wait for one answer (default 10)"
    )
    p.add_argument(
        "--wait-for-subscribers",
        type=_wait_spec,
        action="append",
        default=None,
        metavar="[TOPIC=]N",
        help="before publishing, wait until each replayed topic (or TOPIC) has N matched subscriptions; repeatable",
    )
    p.add_argument("--wait-timeout", type=_positive, default=30.0, help="seconds to wait for subscribers (default 30)")
    p.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID to publish in (default: environment)")
    p.set_defaults(func=cmd_replay)


def cmd_replay(args: argparse.Namespace, console) -> int:  # type: ignore[no-untyped-def]
    from rich import box
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn
    from rich.table import Table

    from hydraulic_ftc.bag.replay import BagReplay, ReplayError

    if args.step_topic is not None and args.rate is not None:
        raise ReplayError("--rate does not apply in step mode: samples go out as fast as they are answered")
    if args.domain_id is not None and not 0 <= args.domain_id <= 232:
        raise ReplayError(f"--domain-id must be 0-232, not {args.domain_id}")
    wait_for = dict(args.wait_for_subscribers or [])
    replay = BagReplay(
        args.bag,
        topics=args.topics,
        rate=args.rate or 1.0,
        loop=args.loop,
        clock=args.clock,
        clock_hz=args.clock_hz,
        step_topic=args.step_topic,
        step_timeout_s=args.step_timeout,
        wait_for=wait_for or None,
        wait_timeout_s=args.wait_timeout,
        domain_id=args.domain_id,
    )
    table = Table(title=f"Replaying {replay.bag}", title_justify="left", box=box.SIMPLE_HEAD)
    for col in ("topic", "type", "messages", "QoS offered"):
        table.add_column(col, justify="right" if col == "messages" else "left")
    for plan in replay.plan:
        count = "synthesized" if plan.source == "synthesized" else str(plan.messages)
        table.add_row(plan.topic, plan.msgtype, count, plan.qos_text)
    console.print(table)
    domain = args.domain_id if args.domain_id is not None else os.environ.get("ROS_DOMAIN_ID", "0")
    mode = f"step mode on {args.step_topic}" if args.step_topic else f"rate {replay.rate:g}"
    console.print(f"ROS_DOMAIN_ID={domain}, {mode}, clock {replay.clock_mode}" + (", looping" if args.loop else ""))
    with Progress(
        TextColumn("replaying"), BarColumn(), MofNCompleteColumn(), console=console, transient=True
    ) as progress:
        task = progress.add_task("replay", total=sum(p.messages for p in replay.plan if p.source == "bag"))
        # Looping: the bar shows the current pass.
        result = replay.run(
            lambda done, total: progress.update(task, completed=done % max(total, 1) if args.loop else done)
        )
    published = sum(result.counts.values())
    line = f"published {published} messages on {len(result.counts)} topics in {result.wall_s:.2f} s"
    if args.loop:
        line += f" ({result.passes} whole passes{', stopped by Ctrl-C' if result.interrupted else ''})"
    if args.step_topic:
        line += f"; {result.steps} samples answered on {args.step_topic}"
    elif math.isfinite(result.late_p99_s):
        line += f"; behind schedule p50 {result.late_p50_s * 1e3:.3f} ms, p99 {result.late_p99_s * 1e3:.3f} ms"
        line += f", max {result.late_max_s * 1e3:.3f} ms"
    console.print(line)
    if result.unacked:
        console.print(
            f"[yellow]warning:[/] not every reliable reader acknowledged the last messages within"
            f" {replay.ack_timeout_s:g} s on {', '.join(result.unacked)}; a slow or stopped node may have missed them"
        )
    return 0
