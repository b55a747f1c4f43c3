"""The ``hydraulic-ftc`` command line: check, simulate (and, later, launch and bag tools)."""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from collections.abc import Sequence
from datetime import datetime
from pathlib import Path

from hydraulic_ftc.errors import HydraulicFtcError, InfeasibleError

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


def _fresh_dir(path: Path) -> Path:
    if path.exists() and any(path.iterdir()):
        raise HydraulicFtcError(f"output directory {path} exists and is not empty; choose another with --output")
    path.mkdir(parents=True, exist_ok=True)
    return path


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
    out = _fresh_dir(args.output or _default_output("sim"))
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
    from hydraulic_ftc.figures import write_figures
    from hydraulic_ftc.metrics import summarize

    shutil.copyfile(args.config, out / "params.yaml")
    counts = write_run_bag(trace, cfg, out / "bag")
    figures = write_figures(trace, cfg, out / "figures")
    summary = summarize(trace, cfg)
    summary["messages"] = counts
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    console.print(f"wrote {out}/ (bag, {len(figures)} figures, summary.json) in {time.perf_counter() - started:.2f} s")
    _print_summary(summary, console)
    return 0 if not summary.get("faults") else 1


def _print_summary(summary: dict, console) -> None:  # type: ignore[no-untyped-def]
    from rich.pretty import Pretty

    console.print(Pretty({k: v for k, v in summary.items() if k != "messages"}, expand_all=False))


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
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from rich.console import Console

    args = build_parser().parse_args(argv)
    # Piped output keeps whole table rows rather than wrapping them at 80 columns.
    console = Console() if sys.stdout.isatty() else Console(width=120)
    if getattr(args, "duration", 1.0) <= 0:
        print(f"ERROR: --duration must be positive, not {args.duration}", file=sys.stderr)
        return 2
    try:
        return int(args.func(args, console))
    except HydraulicFtcError as exc:
        print(f"ERROR: {exc}", file=sys.stderr)
        return 2 if not isinstance(exc, InfeasibleError) else 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
