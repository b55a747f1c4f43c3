"""``hydraulic-ftc bag evaluate BAG [--set node.param=value ...]``: re-run observer and controller over a bag.

The observer (Theorem 7) and the controller (Theorem 6, eq. 20/21) of the core
are run again over the recorded measurements, ``/joint_states`` and
``/chamber_pressures`` on the ``/joint_states`` timeline, with ``/reference``
as recorded (the latest reference stamped at or before each sample), in the
order of operations of :func:`hydraulic_ftc.simulation.closed_loop` and the
nodes: at the first sample ``x1h = q, x2h = 0``; then per sample
``observer_update`` over ``dt`` = the stamp difference to the previous sample,
then ``ftc_law``. A sample whose measurement is missing or not finite is
skipped, as the nodes drop such messages.

**Open loop.** The recorded plant did not see the re-run's commands: the
tracking errors, pressures, torques and spool positions in the metrics are the
recording's whatever the parameters. What a change of parameters shows is the
estimates and commands the changed nodes would have produced at the recorded
states: the observer errors, the requested spool ``xs_req`` and its saturation,
and the controller's faults.

With no ``--set`` an offline or lockstep bag is reproduced exactly (every
estimate and command equal to the bag's). A realtime bag is not in general:
there the observer and controller skipped samples whose pieces arrived late,
and the controller used the newest reference it had.

Overrides: ``--set ftc_controller.alpha=1.0``, ``--set ftc_observer.gains=[2.0,6.0]``;
the value is YAML (``yaml.safe_load``) and is checked against the same
parameter specs as a params file, so a bad value stops with the parameter's
name and what is allowed (exit 2).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import yaml

from hydraulic_ftc import topics
from hydraulic_ftc.arm import Array
from hydraulic_ftc.config import Config, build_controller, build_observer
from hydraulic_ftc.errors import ParameterError
from hydraulic_ftc.params import CONTROLLER, OBSERVER, resolve
from hydraulic_ftc.params_file import node_values, read_params_file
from hydraulic_ftc.simulation import Trace
from hydraulic_ftc.tools.common import BagToolError, add_bag_arguments, check_opens, fmt, reading, resolve_bag

NODES = {"ftc_controller": CONTROLLER, "ftc_observer": OBSERVER}
"""The nodes a re-run covers, and their parameter specs."""


# -- overrides -------------------------------------------------------------------


def parse_overrides(items: list[str]) -> dict[str, dict[str, Any]]:
    """``["ftc_controller.alpha=1.0", ...]`` -> ``{"ftc_controller": {"alpha": 1.0}}``; values parsed as YAML.

    Raises
    ------
    ParameterError
        An item is not ``node.param=value``, names another node, or its value is not YAML.
    """
    out: dict[str, dict[str, Any]] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        node, dot, param = key.strip().lstrip("/").partition(".")
        if not sep or not dot or not param:
            raise ParameterError(key or item, raw, "write --set node.param=value, e.g. --set ftc_controller.alpha=1.0")
        if node not in NODES:
            raise ParameterError(
                f"{node}.{param}", raw, f"evaluate re-runs {' and '.join(NODES)} only: set one of their parameters"
            )
        try:
            value = yaml.safe_load(raw)
        except yaml.YAMLError as exc:
            why = getattr(exc, "problem", None) or str(exc).splitlines()[0]
            raise ParameterError(f"{node}.{param}", raw, f"is not a YAML value ({why})") from None
        out.setdefault(node, {})[param] = value
    return out


def overridden_config(cfg: Config, overrides: dict[str, dict[str, Any]]) -> Config:
    """``cfg`` with the controller and observer rebuilt from its params file plus ``overrides``.

    The values go through the same specs and builders as ``load_config``, so
    an unknown name or a bad value raises ParameterError naming it.
    """
    if not overrides:
        return cfg
    sections = read_params_file(cfg.source) if cfg.source is not None else {}
    for node, values in overrides.items():
        sections.setdefault(node, {}).update(values)
    checked = {node: resolve(specs, node_values(sections, node), node) for node, specs in NODES.items()}
    return replace(
        cfg,
        controller=build_controller(checked["ftc_controller"]),
        observer=build_observer(checked["ftc_observer"]),
    )


# -- the re-run ------------------------------------------------------------------


@dataclass
class Measurements:
    """What the nodes saw, on the ``/joint_states`` timeline (``stamps_ns`` absolute, as in the bag)."""

    stamps_ns: Array  # (N,) int64
    y: Array  # (N, 3, n) [q, P1, P2]: rad, Pa, Pa; NaN where a topic has no message
    refs: Array  # (N, 4, n) reference as of each sample (NaN before the first)


def measurements(decoded: dict, cfg: Config) -> Measurements:
    """The measurements and references of the decoded run topics (see :mod:`hydraulic_ftc.bag.run_reader`)."""
    from hydraulic_ftc.bag import run_reader as rr

    joints = tuple(cfg.model.arm.joint_names)
    n = len(joints)
    js = decoded[topics.JOINT_STATES.name]
    samples, rows = rr.latest_per_stamp(js)
    q = js.columns(topics.JOINT_STATES.name, "position", joints)[rows]
    cp = decoded[topics.CHAMBER_PRESSURES.name]
    labels = topics.CHAMBER_PRESSURES.channels(joints)
    P = rr.at_stamps(samples, cp, cp.columns(topics.CHAMBER_PRESSURES.name, "position", labels))
    ref = decoded[topics.REFERENCE.name]
    refs = rr.as_of(
        samples, ref, ref.columns(topics.REFERENCE.name, "position", topics.REFERENCE.channels(joints))
    ).reshape(samples.shape[0], len(topics.REFERENCE.quantities), n)
    y = np.ascontiguousarray(np.stack([q, P[:, :n], P[:, n:]], axis=1))
    return Measurements(samples, y, np.ascontiguousarray(refs))


@dataclass
class Rerun:
    """Estimates and commands of the re-run, laid out like :class:`~hydraulic_ftc.simulation.Trace`."""

    xhat: Array  # (N, 2n) x1h [rad], x2h [rad/s]; NaN where the sample was skipped
    ctrl: Array  # (N, 6, n) u, xs_req, e1, e2, xi, v; NaN where no command
    ctrl_status: Array  # (N,) ftc_law status; NO_COMMAND where no command
    seconds: float  # wall time of the loop [s]


def rerun(meas: Measurements, cfg: Config) -> Rerun:
    """Observer and controller over the measurements, one kernel call each per sample (see the module docstring)."""
    from hydraulic_ftc.bag.run_reader import NO_COMMAND
    from hydraulic_ftc.controller import ftc_law
    from hydraulic_ftc.observer import observer_update

    m = cfg.model
    n, N = m.n, meas.stamps_ns.shape[0]
    ap, hp, vp, yL_ref = m.arm.params, m.hp, m.vp, m.yL_ref
    og, substeps, gains = cfg.observer.gains, cfg.observer.substeps, cfg.controller.gains
    xhat = np.full((N, 2 * n), np.nan)
    ctrl = np.full((N, 6, n), np.nan)
    status = np.full(N, NO_COMMAND, np.int64)
    ok_y = np.all(np.isfinite(meas.y), axis=(1, 2))
    ok_ref = np.all(np.isfinite(meas.refs), axis=(1, 2))
    stamps = meas.stamps_ns.tolist()
    started = time.perf_counter()
    x1h = x2h = y_prev = None
    last_ns = 0
    for k in range(N):
        if not ok_y[k]:
            continue  # the observer node drops a non-finite or missing sample, so its estimate stands
        y = meas.y[k]
        if y_prev is None:
            x1h, x2h = y[0].copy(), np.zeros(n)
        else:
            x1h, x2h = observer_update(x1h, x2h, y_prev, y, (stamps[k] - last_ns) * 1e-9, substeps, ap, hp, og)
        y_prev, last_ns = y, stamps[k]
        xhat[k, :n], xhat[k, n:] = x1h, x2h
        if not ok_ref[k]:
            continue  # the controller waits for its first reference
        u, xs, e1, e2, xi, v, st = ftc_law(y[0], x2h, y[1], y[2], meas.refs[k], ap, hp, vp, gains, yL_ref)
        ctrl[k] = (u, xs, e1, e2, xi, v)
        status[k] = st
    return Rerun(xhat, ctrl, status, time.perf_counter() - started)


def rerun_trace(recorded: Trace, result: Rerun) -> Trace:
    """The recorded trace with the re-run's estimates and commands (the plant's states stay recorded)."""
    return replace(recorded, xhat=result.xhat, ctrl=result.ctrl, ctrl_status=result.ctrl_status)


@dataclass
class Deviation:
    """How far the re-run is from the recording, per joint, over the samples both have."""

    samples: int
    x1h_max: Array  # [rad]
    x2h_max: Array  # [rad/s]
    u_max: Array  # [command unit]
    u_rms: Array
    exact: bool  # every compared estimate and command bit-identical, and the same samples have them


def deviation(recorded: Trace, result: Rerun) -> Deviation:
    """Largest and RMS differences of estimates and commands, re-run minus recorded."""
    n = recorded.n
    both_x = np.all(np.isfinite(recorded.xhat), axis=1) & np.all(np.isfinite(result.xhat), axis=1)
    u_rec, u_new = recorded.ctrl[:, 0], result.ctrl[:, 0]
    both_u = np.all(np.isfinite(u_rec), axis=1) & np.all(np.isfinite(u_new), axis=1)
    dx = np.abs(result.xhat[both_x] - recorded.xhat[both_x])
    du = u_new[both_u] - u_rec[both_u]
    zeros = np.zeros(n)
    same = np.array_equal(recorded.xhat, result.xhat, equal_nan=True) and np.array_equal(
        recorded.ctrl, result.ctrl, equal_nan=True
    )
    return Deviation(
        samples=int(both_u.sum()),
        x1h_max=dx[:, :n].max(axis=0) if dx.size else zeros,
        x2h_max=dx[:, n:].max(axis=0) if dx.size else zeros,
        u_max=np.abs(du).max(axis=0) if du.size else zeros,
        u_rms=np.sqrt(np.mean(du**2, axis=0)) if du.size else zeros,
        exact=same,
    )


# -- output ----------------------------------------------------------------------


def _flatten(prefix: str, tree: Any, out: dict[str, Any]) -> None:
    """Scalars of a nested summary as ``a.b.c`` -> value (lists are left out)."""
    if isinstance(tree, dict):
        for k, v in tree.items():
            _flatten(f"{prefix}{k}.", v, out)
    elif isinstance(tree, bool | int | float) or tree is None:
        out[prefix.rstrip(".")] = tree


# Summary entries that restate the configuration rather than measure the run, and the fault list (counted).
_INPUTS = {"rate_hz", "settling_band_rad", "steady_window_start_s", "Ps_Pa", "Pr_Pa", "xs_limit_m", "faults"}


def metric_rows(before: dict[str, Any], after: dict[str, Any]) -> list[tuple[str, Any, Any]]:
    """(name, bag, re-run) for every scalar of the two summaries, in the summary's order."""
    a: dict[str, Any] = {}
    b: dict[str, Any] = {}
    _flatten("", {k: v for k, v in before.items() if k not in _INPUTS}, a)
    _flatten("", {k: v for k, v in after.items() if k not in _INPUTS}, b)
    a["faults"] = len(before.get("faults", []))
    b["faults"] = len(after.get("faults", []))
    return [(k, a[k], b.get(k)) for k in a]


def _cell(v: Any) -> str:
    if isinstance(v, float):
        return fmt(v, ".6g")
    return fmt(v)


def print_evaluation(
    before: dict[str, Any], after: dict[str, Any], dev: Deviation, overrides: dict, result: Rerun, console: Any
) -> None:
    """The side-by-side metrics table, the deviation table and the open-loop caveat."""
    from rich import box
    from rich.markup import escape
    from rich.table import Table

    table = Table(title="Metrics (summary.json): bag vs re-run", title_justify="left", box=box.SIMPLE_HEAD)
    table.add_column("metric")
    table.add_column("bag", justify="right")
    table.add_column("re-run", justify="right")
    table.add_column("change", justify="right")
    for name, x, y in metric_rows(before, after):
        changed = x != y and not (isinstance(x, float) and isinstance(y, float) and np.isnan(x) and np.isnan(y))
        delta = ""
        if changed and isinstance(x, int | float) and isinstance(y, int | float) and not isinstance(x, bool):
            delta = f"{y - x:+.3g}"
        elif changed:
            delta = "changed"
        style = "bold yellow" if changed else ""
        table.add_row(escape(name), _cell(x), _cell(y), delta, style=style)
    console.print(table)

    dt = Table(title="Re-run minus recorded (estimates, commands)", title_justify="left", box=box.SIMPLE_HEAD)
    for col in ("joint", "max|dx1h| [rad]", "max|dx2h| [rad/s]", "max|du| [cmd]", "RMS du [cmd]"):
        dt.add_column(escape(col), justify="left" if col == "joint" else "right")
    for j, name in enumerate(before.get("joints", {})):
        dt.add_row(
            escape(name),
            fmt(float(dev.x1h_max[j]), ".3g"),
            fmt(float(dev.x2h_max[j]), ".3g"),
            fmt(float(dev.u_max[j]), ".3g"),
            fmt(float(dev.u_rms[j]), ".3g"),
        )
    console.print(dt)
    if dev.exact:
        console.print("[green]identical[/]: every re-run estimate and command equals the recorded one, bit for bit")
    else:
        console.print(f"compared on {dev.samples} samples with a command in both")
    if len(before.get("faults", [])) != len(after.get("faults", [])):
        console.print(
            "note: the recording and the re-run differ in their safe-output events: the re-run's are ftc_law's "
            "statuses on the recorded measurements (a bag recorded before /ftc_controller/state carried the status "
            "counts every command as ok)"
        )
    what = ", ".join(f"{node}.{k}={v!r}" for node, values in overrides.items() for k, v in values.items())
    console.print(f"parameters: {escape(what) if what else 'as recorded'}; re-run loop {result.seconds:.2f} s")
    console.print(
        "[bold]open loop[/]: the recorded plant did not see the re-run's commands, so tracking errors, pressures, "
        "torques and spool positions are the recording's; the re-run changes the estimates (observer errors), the "
        "requested spool xs_req and its saturation, and the controller's faults."
    )


def cmd_evaluate(args: argparse.Namespace, console: Any) -> int:
    """Re-run, print both summaries side by side; exit 0."""
    from hydraulic_ftc.bag.run_reader import read_topics, trace_from_topics
    from hydraulic_ftc.metrics import summarize

    overrides = parse_overrides(args.set or [])
    source = resolve_bag(args.bag, args.config)
    cfg = source.config()
    new_cfg = overridden_config(cfg, overrides)
    check_opens(source.bag)  # opens the bag: a truncated or corrupt one is reported as such
    with reading(source.bag):
        decoded = read_topics(source.bag)
        recorded = trace_from_topics(decoded, cfg)
        meas = measurements(decoded, cfg)
    for t in (topics.JOINT_STATES, topics.CHAMBER_PRESSURES, topics.REFERENCE):
        if not len(decoded[t.name]):
            raise BagToolError(f"bag '{source.bag}': topic {t.name} has no messages, and the re-run needs its values")
    from hydraulic_ftc.warmup import warm_up

    warm_up(cfg.model, cfg.plant.x0)  # load the kernels from numba's cache (or compile) before timing the loop
    console.print(
        f"re-running ftc_observer and ftc_controller over the {meas.stamps_ns.size} recorded samples of "
        f"{source.bag} with the parameters of {source.config_path}" + (" and the overrides below" if overrides else "")
    )
    result = rerun(meas, new_cfg)
    dev = deviation(recorded, result)
    before = summarize(recorded, cfg)
    after = summarize(rerun_trace(recorded, result), new_cfg)
    print_evaluation(before, after, dev, overrides, result, console)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``bag evaluate``."""
    p = subparsers.add_parser(
        "evaluate",
        help="re-run observer and controller over a bag's measurements (optionally with other parameters)",
        description=__doc__.split("\n", 2)[2] if __doc__ else None,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_bag_arguments(p, "parameters file the bag was recorded with (default: a run directory's params.yaml)")
    p.add_argument(
        "--set",
        action="append",
        metavar="NODE.PARAM=VALUE",
        help="override a parameter of ftc_controller or ftc_observer for the re-run (repeatable)",
    )
    p.set_defaults(func=cmd_evaluate)
