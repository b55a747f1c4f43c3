"""The ``hydraulic-ftc`` command line: check, simulate (and, later, launch and bag tools)."""

from __future__ import annotations

import argparse
import os
import signal
import sys
import time
from collections.abc import Sequence
from datetime import datetime
from pathlib import Path

from hydraulic_ftc.errors import ConfigError, HydraulicFtcError, InfeasibleError, ParameterError
from hydraulic_ftc.rundir import copy_params, fresh_dir, write_products

DEFAULT_DURATION = 20.0

DESCRIPTION = """\
Finite-time output-feedback position control of a two-link hydraulic manipulator
(Theorem 6 with the finite-time velocity observer of Theorem 7).

Every command reads one ROS 2 parameters file (node_name: ros__parameters: ...),
the same file the nodes read with --ros-args --params-file. config/default.yaml
is the paper's Section 5 set-up."""

EPILOG = """\
examples:
  hydraulic-ftc check --config config/default.yaml
  hydraulic-ftc simulate --config config/default.yaml --duration 20 --output runs/demo
"""


def _default_output(kind: str) -> Path:
    return Path("runs") / f"{kind}-{datetime.now():%Y%m%d-%H%M%S}"


_DISPLAY_UNITS = {"N": (1e-3, "kN"), "Pa": (1e-6, "MPa"), "m": (1e3, "mm")}


def _print_feasibility(report, console) -> None:  # type: ignore[no-untyped-def]
    from rich import box
    from rich.markup import escape
    from rich.table import Table

    def fmt(value: float, scale: float) -> str:
        return "-inf" if value == -float("inf") else "inf" if value == float("inf") else f"{value * scale:.3g}"

    table = Table(
        title=f"Feasibility of the reference over {report.duration:g} s", title_justify="left", box=box.SIMPLE_HEAD
    )
    for col in ("joint", "requirement", "min", "max", "limits", "headroom", "worst t"):
        table.add_column(escape(col), justify="left" if col in ("joint", "requirement", "limits") else "right")
    for c in report.checks:
        scale, unit = _DISPLAY_UNITS.get(c.unit, (1.0, c.unit))
        room = fmt(c.headroom, scale)
        table.add_row(
            c.joint,
            escape(f"{c.quantity} [{unit}]"),
            fmt(c.needed_min, scale),
            fmt(c.needed_max, scale),
            f"{fmt(c.allowed_min, scale)}..{fmt(c.allowed_max, scale)}",
            f"[green]{room}[/green]" if c.ok else f"[bold red]{room} !![/bold red]",
            f"{c.worst_time:.2f}",
        )
    console.print(table)


def _run_check(cfg, duration: float, console, quiet_ok: bool = False):  # type: ignore[no-untyped-def]
    from hydraulic_ftc.feasibility import check_feasibility

    report = check_feasibility(cfg, duration)
    if not (quiet_ok and report.ok):
        _print_feasibility(report, console)
    if not report.ok:
        raise InfeasibleError(
            "the reference is not feasible for this arm:\n  "
            + "\n  ".join(report.failures())
            + "\nMove the reference into the feasible band (see 'Feasibility' in the README) or change the arm."
        )
    return report


def cmd_check(args: argparse.Namespace, console) -> int:  # type: ignore[no-untyped-def]
    from hydraulic_ftc.config import load_config

    cfg = load_config(args.config)
    _run_check(cfg, args.duration, console)
    console.print("[green]feasible[/green]: every requirement is inside its limits")
    return 0


def cmd_simulate(args: argparse.Namespace, console) -> int:  # type: ignore[no-untyped-def]
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    from hydraulic_ftc.config import load_config
    from hydraulic_ftc.simulation import simulate

    started = time.perf_counter()
    cfg = load_config(args.config)
    _run_check(cfg, args.duration, console, quiet_ok=True)
    out = fresh_dir(args.output or _default_output("sim"))
    with Progress(
        TextColumn("simulating"),
        BarColumn(),
        TextColumn("{task.completed:.1f}/{task.total:.1f} s sim time"),
        TimeRemainingColumn(),
        console=console,
        transient=True,
    ) as progress:
        task = progress.add_task("sim", total=args.duration)
        trace = simulate(cfg, args.duration, lambda done, total: progress.update(task, completed=done * cfg.model.dt))
    from hydraulic_ftc.bag.run_bag import write_run_bag

    copy_params(args.config, out)
    counts = write_run_bag(trace, cfg, out / "bag")
    summary = write_products(out, trace, cfg, {"messages": counts})
    console.print(f"wrote {out}/ (bag, figures, summary.json) in {time.perf_counter() - started:.2f} s")
    _print_summary(summary, console)
    return 0 if not summary.get("faults") else 1


def cmd_launch(args: argparse.Namespace, console) -> int:  # type: ignore[no-untyped-def]
    from rich.progress import BarColumn, Progress, TextColumn

    from hydraulic_ftc.bag.run_reader import read_run_dir
    from hydraulic_ftc.config import load_config
    from hydraulic_ftc.launch import GraphLauncher, LaunchError, default_domain_id
    from hydraulic_ftc.warmup import warm_up

    cfg = load_config(args.config)
    _run_check(cfg, args.duration, console, quiet_ok=True)
    out = fresh_dir(args.output or _default_output(args.mode))
    copy_params(args.config, out)
    warm_up(cfg.model, cfg.plant.x0, cfg.trajectory)  # compile or load once, not in four nodes at a time
    domain = args.domain_id if args.domain_id is not None else default_domain_id()
    console.print(f"launching the {args.mode} graph on ROS_DOMAIN_ID={domain} for {args.duration:g} s -> {out}/")
    error: LaunchError | None = None
    with Progress(
        TextColumn(f"{args.mode}"),
        BarColumn(),
        TextColumn("{task.completed:.1f}/{task.total:.1f} s"),
        console=console,
        transient=True,
    ) as progress:
        task = progress.add_task("run", total=args.duration)
        launcher = GraphLauncher(
            cfg,
            args.config,
            args.mode,
            args.duration,
            out,
            domain,
            progress=lambda done, total: progress.update(task, completed=done),
            log=console.print,
        )
        try:
            launcher.run()
        except LaunchError as exc:
            error = exc
    result = launcher.result
    extra = {
        "mode": args.mode,
        "domain_id": domain,
        "wall_s": result.wall_s,
        "run_s": result.run_s,
        "messages": result.counts,
        "graph": graph_summary(result),
        "failed_node": result.failed,
        "bag_note": result.bag_note,
    }
    try:
        run_cfg, trace = read_run_dir(out)
        summary = write_products(out, trace, run_cfg, extra)
        _print_summary(summary, console)
    except HydraulicFtcError as exc:
        console.print(f"[yellow]no figures or summary from the recorded bag: {exc}[/yellow]")
    if error is not None:
        raise error
    console.print(f"wrote {out}/ (bag, figures, summary.json, logs)")
    return 0


def graph_summary(result) -> dict:  # type: ignore[no-untyped-def]
    """Per node, its last loop report; per topic, messages sent against messages recorded."""
    from hydraulic_ftc.launch import NODES

    nodes = {}
    sent: dict[str, int] = {}
    for name, values in result.diagnostics.items():
        if not name.endswith(": loop"):
            continue
        node = name.removesuffix(": loop")
        nodes[node] = {k: _number(v) for k, v in values.items() if not k.startswith(("sent ", "dropped "))}
        nodes[node]["dropped"] = {k[8:]: int(v) for k, v in values.items() if k.startswith("dropped ")}
        for k, v in values.items():
            if k.startswith("sent "):
                sent[k[5:]] = sent.get(k[5:], 0) + int(v)
    loss = {
        t: {"sent": n, "recorded": result.counts.get(t, 0), "lost": n - result.counts.get(t, 0)}
        for t, n in sorted(sent.items())
    }
    return {"nodes": {n: nodes.get(n) for n in NODES if n in nodes} | nodes, "messages": loss}


def _number(value: str) -> float | str:
    try:
        return float(value)
    except ValueError:
        return value


def _print_summary(summary: dict, console) -> None:  # type: ignore[no-untyped-def]
    from rich import box
    from rich.table import Table

    table = Table(title="Run summary", title_justify="left", box=box.SIMPLE_HEAD)
    for col in ("joint", "settled at [s]", "max|e1| [rad]", "RMS e1 [rad]", "P range [MPa]", "peak |xs| [mm]"):
        table.add_column(col, justify="left" if col == "joint" else "right")
    window = summary.get("steady_window_start_s")
    for joint, j in summary.get("joints", {}).items():
        steady, p, spool = j["steady_window"], j["pressures"], j["spool"]
        settled = j.get("settling_time_s")
        lo = min(p["P1_min_Pa"], p["P2_min_Pa"]) * 1e-6
        hi = max(p["P1_max_Pa"], p["P2_max_Pa"]) * 1e-6
        table.add_row(
            joint,
            "never" if settled is None else f"{settled:.2f}",
            _fmt(steady["e1_max_abs_rad"]),
            _fmt(steady["e1_rms_rad"]),
            f"{lo:.2f} .. {hi:.2f}",
            _fmt(spool["xs_max_abs_m"] * 1e3 if spool["xs_max_abs_m"] is not None else None),
        )
    console.print(table)
    console.print(f"steady window: t >= {window} s; settled: |e1| stays below {summary.get('settling_band_rad')} rad")
    graph = summary.get("graph")
    if graph:
        nodes = Table(title="Graph timing", title_justify="left", box=box.SIMPLE_HEAD)
        for col in (
            "node",
            "rate [Hz]",
            "overruns",
            "skipped",
            "jitter p99 [us]",
            "compute p99 [us]",
            "latency p99 [us]",
        ):
            nodes.add_column(col, justify="left" if col == "node" else "right")
        for name, v in graph["nodes"].items():
            nodes.add_row(
                name,
                _fmt(v.get("rate_hz")),
                _fmt(v.get("overruns")),
                _fmt(v.get("skipped_periods")),
                _fmt(v.get("period_jitter_us_p99")),
                _fmt(v.get("compute_us_p99")),
                _fmt(v.get("latency_us_p99")),
            )
        console.print(nodes)
        lost = {t: m["lost"] for t, m in graph["messages"].items() if m["lost"]}
        console.print(f"messages lost between publishers and the recorder: {lost or 'none'}")
    for fault in summary.get("faults", []):
        console.print(f"[red]fault[/red]: {fault}")


def _fmt(value: object) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.3g}"
    return str(value)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hydraulic-ftc",
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    check = sub.add_parser(
        "check",
        help="is the reference feasible for the arm? (forces, pressures, valve, stroke, singularities)",
        description="Evaluate the reference over [0, DURATION] by inverse dynamics: the cylinder forces and "
        "chamber pressures it needs, the spool opening for its flow, the piston stroke it uses and its distance "
        "to the Jacobian singularities. Exits 1 with an explanation when any is out of range.",
    )
    check.add_argument("--config", required=True, type=Path, help="ROS 2 parameters file")
    check.add_argument("--duration", type=float, default=DEFAULT_DURATION, help="seconds of reference to check")
    check.set_defaults(func=cmd_check)

    sim = sub.add_parser(
        "simulate",
        help="offline closed-loop simulation: bag, figures and summary in a run directory",
        description="Run plant, observer, trajectory and controller in one process, in the node graph's order of "
        "operations, after the feasibility check. Writes DIR/bag (rosbag2, MCAP), DIR/figures (the paper's "
        "Figures 3-7), DIR/summary.json and a copy of the parameters. Exits 1 if a fault occurred.",
    )
    sim.add_argument("--config", required=True, type=Path, help="ROS 2 parameters file")
    sim.add_argument("--duration", type=float, default=DEFAULT_DURATION, help="simulated seconds (default 20)")
    sim.add_argument("--output", type=Path, default=None, help="run directory (default runs/sim-<time>)")
    sim.set_defaults(func=cmd_simulate)

    launch = sub.add_parser(
        "launch",
        help="run the ROS 2 node graph (one process per node), record it, write a run directory",
        description="Check feasibility, start the bag_recorder node, then plant_simulator, ftc_observer, "
        "ftc_controller and trajectory_generator, each as its own process on a private DDS domain; wait until every "
        "publisher and subscriber of the loop has been discovered and the recorder has matched every publisher, "
        "activate the nodes (the plant last), run for DURATION, then stop them cleanly with SIGINT, the recorder "
        "last, so that it finalises the bag. Writes the same run directory as simulate (bag/, figures/, "
        "summary.json with messages sent against recorded), plus logs/. realtime: every node on its own 1/rate_hz "
        "deadlines against the monotonic clock. lockstep: the plant owns /clock and advances only when the command "
        "for the current sample has arrived, so the bag equals simulate's. Exits 1 if a node died or the recording "
        "failed (the bag is then recovered).",
    )
    launch.add_argument("--config", required=True, type=Path, help="ROS 2 parameters file")
    launch.add_argument(
        "--mode", choices=("realtime", "lockstep"), default="realtime", help="clock mode (default realtime)"
    )
    launch.add_argument(
        "--duration",
        type=float,
        default=DEFAULT_DURATION,
        help="seconds to run: wall time in realtime, simulated time in lockstep (default 20)",
    )
    launch.add_argument("--output", type=Path, default=None, help="run directory (default runs/<mode>-<time>)")
    launch.add_argument(
        "--domain-id", type=int, default=None, help="ROS_DOMAIN_ID of the graph (default: 100 + pid %% 100)"
    )
    launch.set_defaults(func=cmd_launch)

    from hydraulic_ftc.tools import BAG_COMMANDS

    if BAG_COMMANDS:
        import importlib

        bag = sub.add_parser(
            "bag",
            help="inspect, plot, export, replay, evaluate and recover bags",
            description="Tools for rosbag2 bags (MCAP) written by simulate, launch or bag_recorder.",
        )
        bag_sub = bag.add_subparsers(dest="bag_command", required=True, metavar="BAG_COMMAND")
        for name in BAG_COMMANDS:
            importlib.import_module(f"hydraulic_ftc.tools.{name}").register(bag_sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from rich.console import Console

    args = build_parser().parse_args(argv)
    # Ctrl-C (SIGINT) always stops a command cleanly, as it does a ROS tool, even when the process was started with
    # SIGINT ignored (a shell's background job): the launcher and the tests stop replays and launches with it.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    # Piped output keeps whole table rows rather than wrapping them at 80 columns.
    console = Console() if sys.stdout.isatty() else Console(width=120)
    if getattr(args, "duration", 1.0) <= 0:
        print(f"ERROR: --duration must be positive, not {args.duration}", file=sys.stderr)
        return 2
    try:
        return int(args.func(args, console))
    except (ParameterError, ConfigError) as exc:
        print(f"ERROR: {exc}", file=sys.stderr)
        return 2
    except HydraulicFtcError as exc:  # infeasible reference, a node that died, a fault
        print(f"ERROR: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


def entry() -> None:
    """Console-script entry: ``main``, then exit without the interpreter's teardown.

    Every file is closed and every child process reaped by then; what is left is
    LLVM's and numba's finalisation of the compiled kernels, a third of a second.
    """
    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


if __name__ == "__main__":
    entry()
