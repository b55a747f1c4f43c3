"""PNG figures of one run, laid out like Figures 3-7 of the paper.

Every figure has one column per link. Errors are on the TRUE plant state
(the observer's own figure shows how far its estimate is from it). Samples
are plotted as they are: Agg's path simplification keeps the line's extremes,
so chattering at the control rate stays visible. Controller faults are shaded
red and a plant fault is a red vertical line in every panel.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from hydraulic_ftc.metrics import DEFAULT_BAND_RAD, duration_s, fault_events, observer_errors, settling_times
from hydraulic_ftc.metrics import tracking_errors

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from hydraulic_ftc.arm import Array
    from hydraulic_ftc.config import Config
    from hydraulic_ftc.simulation import Trace

FIGURE_FILES = (
    "fig3_tracking_errors.png",
    "fig4_observer_errors.png",
    "fig5_chamber_pressures.png",
    "fig6_joint_torques.png",
    "fig7_spool_displacements.png",
)
DPI = 100
LINK_COLORS = ("#1f5fa8", "#c8501e", "#2a8a3e", "#7b3fa0")
REF_STYLE = {"color": "0.35", "linestyle": "--", "linewidth": 1.0}
_ORDINAL = ("first", "second", "third", "fourth", "fifth", "sixth")
# Below this, |e1| is at the floating-point noise of q - q_d, and a log axis would otherwise stretch to 0.
_LOG_FLOOR = 1e-12


def _color(j: int) -> str:
    return LINK_COLORS[j % len(LINK_COLORS)]


def _link(j: int) -> str:
    return f"the {_ORDINAL[j]} link" if j < len(_ORDINAL) else f"link {j + 1}"


def _new_figure(rows: int, cols: int, height_per_row: float, title: str) -> tuple[Figure, Array]:
    """A Figure with an Agg canvas and a (rows, cols) grid of axes sharing the time axis."""
    # Imported here so that importing hydraulic_ftc.figures (e.g. by the CLI's --help) stays cheap.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.0 * cols + 0.6, height_per_row * rows + 0.9), dpi=DPI)
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, cols, sharex=True, squeeze=False)
    top = 1.0 - 0.62 / fig.get_figheight()
    bottom = 0.55 / fig.get_figheight()
    fig.subplots_adjust(left=0.09 if cols > 1 else 0.13, right=0.985, top=top, bottom=bottom, hspace=0.42, wspace=0.2)
    fig.suptitle(title, fontsize=12, fontweight="bold")
    return fig, axes


def _finish(fig: Figure, axes: Array, trace: Trace, path: Path) -> Path:
    """Common decoration (grid, time axis, faults) and save."""
    T = duration_s(trace)
    events = fault_events(trace)
    for ax in axes.flat:
        ax.grid(True, linewidth=0.5, alpha=0.5)
        ax.set_xlim(0.0, T)
        ax.tick_params(labelsize=8.5)
        ax.yaxis.get_offset_text().set_fontsize(8)
        for e in events:
            if e["source"] == "controller":
                ax.axvspan(e["start_s"], e["end_s"], color="red", alpha=0.15, linewidth=0)
            else:
                ax.axvline(e["time_s"], color="red", linewidth=1.2)
    for ax in axes[-1]:
        ax.set_xlabel("time t [s]", fontsize=9)
        ax.xaxis.set_label_coords(0.5, -0.2 if axes.shape[0] > 1 else -0.16)
    if any(e["source"] == "plant" for e in events):
        fig.text(0.99, 0.005, f"plant fault at t = {trace.t[trace.n_ok]:.3f} s: rest of run not valid",
                 ha="right", va="bottom", fontsize=8, color="red")
    fig.savefig(path, dpi=DPI, pil_kwargs={"compress_level": 1})
    return path


_SUPERSCRIPT = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")


def _power_of_ten(x: float, _pos: int | None = None) -> str:
    """Tick label 10ⁿ in Unicode: mathtext ($10^{n}$, matplotlib's default) triples the cost of a log panel."""
    if not x > 0.0:
        return ""
    e = int(round(np.log10(x)))
    return f"10{str(e).translate(_SUPERSCRIPT)}" if np.isclose(x, 10.0**e) else ""


def _log_axis(ax: Axes) -> None:
    """Log y axis with decade ticks labelled in Unicode and unlabelled minor ticks."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    ax.set_yscale("log")
    ax.yaxis.set_major_locator(LogLocator(base=10.0, numticks=7))
    ax.yaxis.set_major_formatter(FuncFormatter(_power_of_ten))
    ax.yaxis.set_minor_formatter(NullFormatter())


def _panel(ax: Axes, letter: str, text: str, ylabel: str) -> None:
    # A fixed title height and label position skip matplotlib's tight-bbox search for them, which costs more
    # than drawing the data; panels carry no top ticks and their tick labels are short, so nothing overlaps.
    ax.set_title(f"({letter}) {text}", fontsize=9.5, loc="left", y=1.0)
    ax.set_ylabel(ylabel, fontsize=9)
    ax.yaxis.set_label_coords(-0.115, 0.5)


def _letters(rows: int, cols: int) -> Array:
    """Panel letters row by row, as the paper labels them."""
    return np.array([chr(ord("a") + i) for i in range(rows * cols)]).reshape(rows, cols)


def fig3_tracking_errors(trace: Trace, path: Path, band_rad: float = DEFAULT_BAND_RAD) -> Path:
    """e1 [rad], e2 [rad/s] and |e1| on a log axis with the settling band and time."""
    n, k = trace.n, trace.n_ok
    t = trace.t[:k]
    e1, e2 = (e[:k] for e in tracking_errors(trace))
    ts = settling_times(trace.t, tracking_errors(trace)[0], band_rad)
    fig, axes = _new_figure(3, n, 2.3, "Figure 3: tracking errors (true state)")
    letters = _letters(3, n)
    for j in range(n):
        c = _color(j)
        ax = axes[0, j]
        ax.plot(t, e1[:, j], color=c, linewidth=0.9)
        ax.axhline(0.0, color="0.6", linewidth=0.6)
        _panel(ax, letters[0, j], f"position error of {_link(j)}, e1 = q - q_d", "e1 [rad]")
        ax = axes[1, j]
        ax.plot(t, e2[:, j], color=c, linewidth=0.9)
        ax.axhline(0.0, color="0.6", linewidth=0.6)
        _panel(ax, letters[1, j], f"velocity error of {_link(j)}, e2 = q' - q_d'", "e2 [rad/s]")
        ax = axes[2, j]
        _log_axis(ax)
        ax.plot(t, np.maximum(np.abs(e1[:, j]), _LOG_FLOOR), color=c, linewidth=0.9)
        ax.axhline(band_rad, label=f"band {band_rad:g} rad", **REF_STYLE)
        if ts[j] is not None:
            ax.axvline(ts[j], color="0.2", linestyle=":", linewidth=1.2, label=f"settled t = {ts[j]:.2f} s")
        else:
            ax.plot([], [], " ", label="not settled")
        finite = np.abs(e1[:, j])[np.isfinite(e1[:, j])]
        if finite.size:
            lo = max(np.min(finite[finite > 0], initial=band_rad), _LOG_FLOOR)
            ax.set_ylim(min(lo, band_rad) / 3.0, max(np.max(finite), band_rad) * 3.0)
        ax.legend(loc="upper right", fontsize=8, framealpha=0.85)
        _panel(ax, letters[2, j], f"|e1| of {_link(j)}, log scale", "|e1| [rad]")
    return _finish(fig, axes, trace, path)


def fig4_observer_errors(trace: Trace, path: Path) -> Path:
    """x1h - q [rad] and x2h - qd [rad/s] per link."""
    n, k = trace.n, trace.n_ok
    t = trace.t[:k]
    w1, w2 = (w[:k] for w in observer_errors(trace))
    fig, axes = _new_figure(2, n, 2.5, "Figure 4: observation errors of observer (17)")
    letters = _letters(2, n)
    for j in range(n):
        c = _color(j)
        axes[0, j].plot(t, w1[:, j], color=c, linewidth=0.9)
        _panel(axes[0, j], letters[0, j], f"x1 error of {_link(j)}, x̂1 - q", "x̂1 - q [rad]")
        axes[1, j].plot(t, w2[:, j], color=c, linewidth=0.9)
        _panel(axes[1, j], letters[1, j], f"x2 error of {_link(j)}, x̂2 - q'", "x̂2 - q' [rad/s]")
        for ax in axes[:, j]:
            ax.axhline(0.0, color="0.6", linewidth=0.6)
    return _finish(fig, axes, trace, path)


def fig5_chamber_pressures(trace: Trace, cfg: Config, path: Path) -> Path:
    """P1 (forward) and P2 (return) per actuator [MPa], with Ps and Pr dashed."""
    n, k = trace.n, trace.n_ok
    t = trace.t[:k]
    hp = cfg.model.hp
    Ps, Pr = hp.Ps * 1e-6, hp.Pr * 1e-6
    fig, axes = _new_figure(2, n, 2.5, "Figure 5: pressures in the cylinders")
    letters = _letters(2, n)
    for j in range(n):
        c = _color(j)
        for row, (offset, name, what) in enumerate(((2, "P1", "forward"), (3, "P2", "return"))):
            ax = axes[row, j]
            ax.plot(t, trace.state[:k, offset * n + j] * 1e-6, color=c, linewidth=0.9, label=name)
            ax.axhline(Ps, label=f"Ps = {Ps:.2f} MPa", **REF_STYLE)
            ax.axhline(Pr, label=f"Pr = {Pr:.2f} MPa", **{**REF_STYLE, "linestyle": "-."})
            ax.set_ylim(Pr - 0.06 * (Ps - Pr), Ps + 0.1 * (Ps - Pr))
            ax.legend(loc="center right", fontsize=7.5, framealpha=0.85, ncol=3)
            _panel(ax, letters[row, j], f"{what} pressure {name} in the {_ORDINAL[j]} actuator"
                   if j < len(_ORDINAL) else f"{what} pressure {name}, actuator {j + 1}", f"{name} [MPa]")
    return _finish(fig, axes, trace, path)


def fig6_joint_torques(trace: Trace, path: Path) -> Path:
    """tau = J^T (A1 P1 - A2 P2) per link [kN m]."""
    n, k = trace.n, trace.n_ok
    t = trace.t[:k]
    fig, axes = _new_figure(1, n, 2.9, "Figure 6: joint torques τ = Jᵀ(A1 P1 - A2 P2)")
    letters = _letters(1, n)
    for j in range(n):
        axes[0, j].plot(t, trace.tau[:k, j] * 1e-3, color=_color(j), linewidth=0.9)
        _panel(axes[0, j], letters[0, j], f"joint torque of {_link(j)}", "τ [kN·m]")
    return _finish(fig, axes, trace, path)


def fig7_spool_displacements(trace: Trace, cfg: Config, path: Path) -> Path:
    """Spool displacement xs [mm] with the ±xs_max travel limits dashed."""
    n, k = trace.n, trace.n_ok
    t = trace.t[:k]
    lim = cfg.model.vp.xs_max * 1e3
    fig, axes = _new_figure(1, n, 2.9, "Figure 7: servo-valve (spool) displacements")
    letters = _letters(1, n)
    for j in range(n):
        ax = axes[0, j]
        xs = trace.state[:k, 4 * n + j] * 1e3
        ax.plot(t, xs, color=_color(j), linewidth=0.9, label="xs")
        ax.axhline(lim, label=f"±xs_max = ±{lim:g} mm", **REF_STYLE)
        ax.axhline(-lim, **REF_STYLE)
        peak = float(np.nanmax(np.abs(xs))) if np.isfinite(xs).any() else 0.0
        # A valve that uses a few percent of its travel would be a flat line at full scale: zoom on the data
        # and say where the limits are instead.
        if 0.0 < peak < 0.3 * lim:
            ax.set_ylim(-1.15 * peak, 1.15 * peak)
            ax.text(0.99, 0.03, f"limits ±{lim:g} mm off scale; peak |xs| = {peak:.3g} mm ({100 * peak / lim:.2g} %)",
                    transform=ax.transAxes, ha="right", va="bottom", fontsize=7.5, color="0.3")
        else:
            ax.set_ylim(-1.12 * lim, 1.12 * lim)
            ax.legend(loc="upper right", fontsize=7.5, framealpha=0.85)
        _panel(ax, letters[0, j], f"spool displacement of {_link(j)}", "xs [mm]")
    return _finish(fig, axes, trace, path)


def write_figures(trace: Trace, cfg: Config, outdir: Path, band_rad: float = DEFAULT_BAND_RAD) -> list[Path]:
    """Write the five PNGs (names in FIGURE_FILES) into ``outdir`` (created if missing); returns their paths.

    ``band_rad`` [rad] is the settling band drawn in Figure 3.
    """
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    p3, p4, p5, p6, p7 = (outdir / name for name in FIGURE_FILES)
    return [
        fig3_tracking_errors(trace, p3, band_rad),
        fig4_observer_errors(trace, p4),
        fig5_chamber_pressures(trace, cfg, p5),
        fig6_joint_torques(trace, p6),
        fig7_spool_displacements(trace, cfg, p7),
    ]
