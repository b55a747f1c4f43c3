"""``hydraulic-ftc bag plot BAG [-o DIR]``: the paper's Figures 3-7, plus timing plots where the bag has timing.

Figures 3-7 (tracking errors, observer errors, chamber pressures, joint
torques, spool displacements) come from :func:`hydraulic_ftc.figures.write_figures`
on the trace the run reader builds from the bag, as ``simulate`` draws them.

Timing plots, for a realtime bag (header stamps and log times on one wall clock):

- ``timing_loop_period.png``: histogram of the differences of successive
  ``/joint_states`` header stamps [ms], i.e. the plant's achieved loop period,
  against the nominal ``1 / rate_hz``;
- ``timing_latency.png``: histograms of log time minus header stamp [us] of
  ``/valve_command`` (a command carries the stamp of the sensor sample it
  answers and is logged when the recorder received it, so this is the
  sensor-to-command latency plus the controller-to-recorder hop) and of
  ``/observer/joint_states`` (sensor to estimate), with the controller's own
  stamp-to-output latency percentiles from ``/diagnostics`` for comparison;

and, whenever the bag has ``/diagnostics`` loop reports (realtime or lockstep):

- ``timing_nodes.png``: per node, the compute time, period jitter and latency
  percentiles of its last loop report.

An offline bag (log time = stamp) and a lockstep bag (stamps in simulation
time, log times on the wall clock) hold no loop timing: those plots are
skipped, and the command says why.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hydraulic_ftc import topics
from hydraulic_ftc.arm import Array
from hydraulic_ftc.config import Config
from hydraulic_ftc.tools.common import (
    DIAGNOSTICS,
    NS_PER_S,
    WALL_CLOCK_NS,
    BagToolError,
    add_bag_arguments,
    check_opens,
    diagnostics_loops,
    reading,
    resolve_bag,
    scan_bag,
)

TIMING_FILES = ("timing_loop_period.png", "timing_latency.png")
NODES_FILE = "timing_nodes.png"
DPI = 100
_COLORS = ("#1f5fa8", "#c8501e", "#2a8a3e", "#7b3fa0")
_SAME_CLOCK_NS = NS_PER_S
"""Log time minus stamp within [-this, +this]: stamps and log times are on one clock."""


@dataclass
class Timing:
    """Loop periods and latencies of a realtime bag, or why there are none."""

    periods_ms: Array | None = None  # successive /joint_states stamp differences
    command_us: Array | None = None  # /valve_command log time - stamp
    estimate_us: Array | None = None  # /observer/joint_states log time - stamp
    skipped: str | None = None  # why there is no stamp timing


def stamp_timing(decoded: dict) -> Timing:
    """Periods and latencies from the decoded run topics, when stamps and log times share a wall clock."""
    js = decoded[topics.JOINT_STATES.name]
    if len(js) < 2:
        return Timing(skipped="fewer than two /joint_states messages")
    offset = js.log_ns - js.stamps_ns
    if np.all(offset == 0):
        return Timing(skipped="offline bag: every log time is its sample stamp, so no loop timing was recorded")
    if np.median(js.stamps_ns) < WALL_CLOCK_NS:
        return Timing(
            skipped="stamps are simulation time (lockstep): every period is exactly 1/rate_hz and log times are on "
            "another clock, so periods and latencies cannot be measured from them"
        )
    if not abs(float(np.median(offset))) <= _SAME_CLOCK_NS:
        return Timing(skipped="header stamps and log times are on different clocks")
    stamps = np.unique(js.stamps_ns)
    vc = decoded[topics.VALVE_COMMAND.name]
    ob = decoded[topics.OBSERVER_STATES.name]
    return Timing(
        periods_ms=np.diff(stamps) / 1e6,
        command_us=(vc.log_ns - vc.stamps_ns) / 1e3 if len(vc) else None,
        estimate_us=(ob.log_ns - ob.stamps_ns) / 1e3 if len(ob) else None,
    )


def _figure(width: float, height: float) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _log_hist(ax: Any, values: Array, bins: Array, color: str, label: str) -> None:
    """A step histogram on a log count axis, and a log time axis when the bins span more than a decade.

    Timing distributions of a realtime run span decades and their tails matter most.
    """
    from matplotlib.ticker import FuncFormatter, NullFormatter

    ax.hist(values, bins=bins, histtype="stepfilled", color=color, alpha=0.35, edgecolor=color, label=label)
    if bins[-1] > 10.0 * bins[0]:
        ax.set_xscale("log")
        # 0.1, 1, 10 read faster than 10^-1, 10^0, 10^1 on a time axis; minor ticks stay unlabelled.
        ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _pos: f"{x:g}"))
        ax.xaxis.set_minor_formatter(NullFormatter())
    ax.set_yscale("log")
    ax.set_ylabel("samples per bin (log scale)")
    ax.grid(True, which="major", linewidth=0.5, alpha=0.45)


def _log_bins(values: Array, per_decade: int = 40, linear: int = 80) -> Array:
    """Bin edges for ``values`` > 0: log-spaced over more than a decade, else ``linear`` equal bins."""
    lo, hi = float(values.min()), float(values.max())
    if hi <= lo:
        lo, hi = lo / 1.1, hi * 1.1
    if hi <= 10.0 * lo:
        return np.linspace(lo, hi, linear + 1)
    n = max(10, int(np.ceil(np.log10(hi / lo) * per_decade)))
    return np.geomspace(lo / 1.0001, hi * 1.0001, n + 1)


def _vline(ax: Any, x: float, text: str, color: str, style: str = "--", y: float = 0.97) -> None:
    ax.axvline(x, color=color, linestyle=style, linewidth=1.1)
    ax.text(x, y, f" {text}", transform=ax.get_xaxis_transform(), color=color, fontsize=8, va="top", ha="left")


def _positive(values: Array) -> tuple[Array, int]:
    """The values > 0 (a log axis cannot show the others) and how many were left out."""
    ok = values > 0
    return values[ok], int(values.size - ok.sum())


def plot_periods(timing: Timing, cfg: Config, path: Path) -> Path:
    """Histogram of the plant's loop periods [ms] with the nominal period and percentiles."""
    assert timing.periods_ms is not None
    p, dropped = _positive(timing.periods_ms)
    nominal = cfg.model.period_ns / 1e6
    fig = _figure(8.0, 4.4)
    ax = fig.add_subplot()
    if p.size:
        _log_hist(ax, p, _log_bins(p), _COLORS[0], "/joint_states")
        p50, p99 = np.percentile(p, [50, 99])
        _vline(ax, nominal, f"nominal {nominal:g} ms", "0.15", ":", 0.90)
        _vline(ax, float(p99), f"p99 {p99:.3g} ms", _COLORS[1])
        over = int(np.sum(p > 1.5 * nominal))
        ax.set_title(
            f"Plant loop period: {p.size} periods; p50 {p50:.4g} ms, p99 {p99:.4g} ms, max {p.max():.4g} ms\n"
            f"{over} periods longer than 1.5 x nominal (a skipped deadline or a late sample)",
            fontsize=10,
            loc="left",
        )
    note = f"; {dropped} zero periods (repeated stamps) not shown" if dropped else ""
    ax.set_xlabel(f"period between successive /joint_states header stamps [ms] {note}")
    fig.savefig(path, dpi=DPI)
    return path


def plot_latency(timing: Timing, loops: dict[str, dict[str, str]], path: Path) -> Path:
    """Histograms of sensor-to-command and sensor-to-estimate latency [us] (log time - stamp)."""
    fig = _figure(8.0, 4.4)
    ax = fig.add_subplot()
    series = [
        (timing.command_us, "/valve_command: sensor to command + recorder hop", _COLORS[1]),
        (timing.estimate_us, "/observer/joint_states: sensor to estimate + hop", _COLORS[0]),
    ]
    present = [(_positive(v), label, c) for v, label, c in series if v is not None and v.size]
    present = [(v, n, label, c) for (v, n), label, c in present if v.size]
    dropped = sum(n for _, n, _, _ in present)
    if not present:
        ax.text(0.5, 0.5, "no /valve_command or /observer/joint_states messages", ha="center", transform=ax.transAxes)
    else:
        bins = _log_bins(np.concatenate([v for v, _, _, _ in present]))
        for values, _, label, color in present:
            p50, p99 = np.percentile(values, [50, 99])
            _log_hist(ax, values, bins, color, f"{label}: p50 {p50:.0f} us, p99 {p99:.0f} us")
        command = present[0][0] if present[0][2].startswith("/valve_command") else None
        if command is not None:
            _vline(ax, float(np.percentile(command, 99)), "command p99", _COLORS[1])
        try:
            reported = float(loops.get("ftc_controller", {})["latency_us_p99"])
            if reported > 0:
                _vline(ax, reported, "controller-reported p99", "0.15", ":", 0.86)
        except (KeyError, ValueError):
            pass
        ax.legend(fontsize=8, loc="lower left")
    note = f"; {dropped} values <= 0 not shown" if dropped else ""
    ax.set_xlabel(f"latency = recorder log time - header (sensor sample) stamp [us] {note}")
    ax.set_title("Sensor-to-command latency (each message against the sample it answers)", fontsize=10, loc="left")
    fig.savefig(path, dpi=DPI)
    return path


def plot_nodes(loops: dict[str, dict[str, str]], path: Path) -> Path:
    """Grouped bars per node from its last ``/diagnostics`` loop report [us], log scale."""
    keys = (
        ("compute_us_p50", "compute p50", "#8fb3de"),
        ("compute_us_p99", "compute p99", "#1f5fa8"),
        ("period_jitter_us_p99", "period jitter p99", "#2a8a3e"),
        ("latency_us_p50", "stamp-to-output latency p50", "#f0a27a"),
        ("latency_us_p99", "stamp-to-output latency p99", "#c8501e"),
    )
    nodes = list(loops)
    fig = _figure(8.0, 4.6)
    ax = fig.add_subplot()
    width = 0.8 / len(keys)
    x = np.arange(len(nodes))
    top = 1.0
    for i, (key, _label, color) in enumerate(keys):
        for j, node in enumerate(nodes):
            try:
                v = float(loops[node].get(key, "nan"))
            except ValueError:
                v = float("nan")
            xi = x[j] + (i - (len(keys) - 1) / 2) * width
            if np.isfinite(v) and v > 0:
                ax.bar(xi, v, width, color=color)
                top = max(top, v)
            else:
                ax.text(xi, 0.02, "n/a", transform=ax.get_xaxis_transform(), rotation=90, fontsize=7, ha="center")
    ax.set_xticks(x, nodes)
    ax.set_yscale("log")
    ax.set_ylim(top=top * 40)  # room for the legend above the bars
    ax.set_ylabel("time [us] (log scale)")
    ax.set_title("Node loop timing: last /diagnostics report of each node", fontsize=10, loc="left")
    ax.grid(True, axis="y", linewidth=0.5, alpha=0.45)
    from matplotlib.patches import Patch

    handles = [Patch(color=color, label=label) for _, label, color in keys]
    ax.legend(handles=handles, fontsize=8, ncols=3, loc="upper center")
    fig.savefig(path, dpi=DPI)
    return path


def default_output(source: Any) -> Path:
    """A run directory's ``figures/``; for a bag directory ``<bag>-figures`` beside it."""
    if source.run_dir is not None:
        return source.run_dir / "figures"
    return source.bag.with_name(source.bag.name + "-figures")


def cmd_plot(args: argparse.Namespace, console: Any) -> int:
    """Write Figures 3-7 and the timing plots the bag supports; exit 0."""
    from hydraulic_ftc.bag.run_reader import read_topics, trace_from_topics
    from hydraulic_ftc.figures import write_figures

    started = time.perf_counter()
    source = resolve_bag(args.bag, args.config)
    cfg = source.config()
    out: Path = args.output or default_output(source)
    if out.exists() and not out.is_dir():
        raise BagToolError(f"-o {out} is a file; give a directory for the PNGs")
    check_opens(source.bag)  # opens the bag: a truncated or corrupt one is reported as such
    with reading(source.bag):
        decoded = read_topics(source.bag)
        trace = trace_from_topics(decoded, cfg)
    if not trace.t.size:
        raise BagToolError(f"bag '{source.bag}': topic {topics.JOINT_STATES.name} has no messages, nothing to plot")
    written = write_figures(trace, cfg, out)
    timing = stamp_timing(decoded)
    loops = diagnostics_loops(
        scan_bag(source.bag, frozenset({DIAGNOSTICS}), only={DIAGNOSTICS}).topics.get(DIAGNOSTICS)
    )
    if timing.skipped is None:
        written.append(plot_periods(timing, cfg, out / TIMING_FILES[0]))
        written.append(plot_latency(timing, loops, out / TIMING_FILES[1]))
    else:
        console.print(f"timing plots skipped: {timing.skipped}")
    if loops:
        written.append(plot_nodes(loops, out / NODES_FILE))
    else:
        console.print("node timing plot skipped: the bag has no /diagnostics loop reports")
    for name in (*TIMING_FILES, NODES_FILE):
        if out / name not in written:
            (out / name).unlink(missing_ok=True)  # left by an earlier plot of another bag, it would mislead
    console.print(f"wrote {len(written)} figures to {out}/ in {time.perf_counter() - started:.2f} s:")
    for p in written:
        console.print(f"  {p.name}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``bag plot``."""
    p = subparsers.add_parser(
        "plot",
        help="the paper's Figures 3-7 as PNG, plus loop-period and latency histograms of realtime bags",
        description=__doc__.split("\n", 2)[2] if __doc__ else None,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_bag_arguments(p, "parameters file of the model (required when BAG is a bag directory)")
    p.add_argument(
        "-o",
        "--output",
        type=Path,
        default=None,
        metavar="DIR",
        help="directory for the PNGs (default: RUN/figures, or <bag>-figures for a bag directory)",
    )
    p.set_defaults(func=cmd_plot)
