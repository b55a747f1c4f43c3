"""PNG figures of one run, laid out like Figures 3-7 of the paper (one column per link).

Errors are taken on the TRUE plant state; Figure 4 shows how far the
observer's estimate is from it. Every sample is plotted: Agg's path
simplification keeps each pixel column's extremes, so chattering at the
control rate stays visible. Samples with a controller fault are shaded red;
a plant fault (the end of the valid data) is a red vertical line.

Speed (the ``simulate`` command has a budget of 2 s, figures included):
matplotlib's automatic layout (tight bounding boxes for titles and axis
labels, mathtext tick labels on log axes, many ticks) and building axes cost
more than drawing 20 000-sample lines. So titles, labels and tick counts are
fixed here, one Figure is reused for all five (see ``_Sheet``), and with two
or more cores a forked helper draws part of them.
"""

from __future__ import annotations

import multiprocessing
import os
import threading
import time
import warnings
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from hydraulic_ftc.metrics import (
    DEFAULT_BAND_RAD,
    duration_s,
    observer_errors,
    settling_times,
    times_s,
    tracking_errors,
)

if TYPE_CHECKING:
    from matplotlib.axes import Axes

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
REF_STYLE: dict[str, Any] = {"color": "0.3", "linestyle": "--", "linewidth": 1.0}
FAULT_COLOR = "#d62728"
_SUPERSCRIPT = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")
# |e1| is plotted on a log axis; exact zeros would otherwise be dropped from the line.
_LOG_FLOOR = 1e-15
# Fixed label offsets from the axes edge [in]: room for tick labels of up to five characters at 8.5 pt.
_YLABEL_OFFSET_IN = 0.56
_XLABEL_OFFSET_IN = 0.27


def _color(j: int) -> str:
    return LINK_COLORS[j % len(LINK_COLORS)]


def _pow10(e: int) -> str:
    """10ⁿ in Unicode superscripts (mathtext would triple the cost of a log panel)."""
    return f"10{str(e).translate(_SUPERSCRIPT)}"


def _decade_label(x: float, _pos: int | None = None) -> str:
    if not x > 0.0:
        return ""
    e = round(float(np.log10(x)))
    return _pow10(e) if np.isclose(x, 10.0**e) else ""


def _scale(y: Array) -> tuple[float, str]:
    """A factor 10^-e bringing max |y| into [1, 10), and the matching unit prefix "10ᵉ " for the axis label.

    Values as small as observer errors (1e-9 rad) would otherwise get an offset text
    ("1e-9") that sits on the panel title.
    """
    finite = np.abs(y[np.isfinite(y)])
    peak = float(finite.max()) if finite.size else 0.0
    if peak == 0.0 or 1e-2 <= peak < 1e4:
        return 1.0, ""
    e = int(np.floor(np.log10(peak)))
    return 10.0**-e, f"{_pow10(e)} "


def _has_faults(trace: Trace) -> bool:
    return trace.n_ok < trace.t.shape[0] or bool(np.any(trace.ctrl_status[: trace.n_ok] != 0))


class _Sheet:
    """One Figure and one grid of axes, redrawn for each of the five figures of a run.

    Building axes and their Tick objects is half the cost of a figure; reusing
    them halves it. Each figure uses the first ``rows`` rows of the grid; the
    others are hidden. All layout is fixed in inches, so nothing depends on
    what the previous figure drew.
    """

    def __init__(self, cols: int, max_rows: int = 3) -> None:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
        from matplotlib.ticker import MaxNLocator
        from matplotlib.transforms import ScaledTranslation

        self.fig = Figure(dpi=DPI)
        FigureCanvasAgg(self.fig)
        self.grid = self.fig.subplots(max_rows, cols, sharex=True, squeeze=False)
        self.title = self.fig.suptitle("", fontsize=12, fontweight="bold", va="top")
        self.note = self.fig.text(0.5, 0.0, "", ha="center", va="bottom", fontsize=8.5, color=FAULT_COLOR)
        # PNG compression releases the GIL: a writer thread encodes one figure while the next is drawn.
        self.writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="hydraulic_ftc-png")
        self.pending: list[Future[None]] = []
        # The axes share one x ticker, so setting it once sets it everywhere.
        self.grid[0, 0].xaxis.set_major_locator(MaxNLocator(nbins=5, steps=[1, 2, 2.5, 5, 10]))
        yshift = ScaledTranslation(-_YLABEL_OFFSET_IN, 0.0, self.fig.dpi_scale_trans)
        xshift = ScaledTranslation(0.0, -_XLABEL_OFFSET_IN, self.fig.dpi_scale_trans)
        for ax in self.grid.flat:
            ax.yaxis.set_label_coords(0.0, 0.5, transform=ax.transAxes + yshift)
            ax.xaxis.set_label_coords(0.5, 0.0, transform=ax.transAxes + xshift)
            ax.tick_params(labelsize=8.5)
            ax.grid(True, linewidth=0.5, alpha=0.45)

    def save(self, path: Path) -> None:
        """Render now; encode and write ``path`` on the writer thread (see :meth:`close`)."""
        self.fig.canvas.draw()
        # A copy, because the next figure draws into the same buffer; RGB, because the page is opaque.
        rgb = np.asarray(self.fig.canvas.buffer_rgba())[..., :3].copy()
        self.pending.append(self.writer.submit(_write_png, rgb, path, self.title.get_text()))

    def close(self) -> None:
        """Wait for every PNG to be written; re-raises the first write error."""
        try:
            for f in self.pending:
                f.result()
        finally:
            self.writer.shutdown()

    def start(self, trace: Trace, rows: int, height_per_row: float, title: str) -> Array:
        """Clear and lay out the first ``rows`` rows for a new figure; returns them, (rows, cols).

        A run with faults gets a strip at the bottom for the note that explains the red marks.
        """
        cols = self.grid.shape[1]
        note = 0.22 if _has_faults(trace) else 0.0
        W, H = 5.0 * cols + 0.5, height_per_row * rows + 0.95 + note
        left, right, top, bottom, wspace, hspace = 0.85, 0.15, 0.6, 0.5 + note, 0.21, 0.36
        w = (W - left - right) / (cols + wspace * (cols - 1))
        h = (H - top - bottom) / (rows + hspace * (rows - 1))
        self.fig.set_size_inches(W, H)
        self.title.set_text(title)
        self.title.set_position((0.5, 1.0 - 0.1 / H))
        self.note.set_text("")
        self.note.set_position((0.5, 0.06 / H))
        for (r, c), ax in np.ndenumerate(self.grid):
            ax.set_visible(r < rows)
            if r >= rows:
                continue
            for artist in (*ax.lines, *ax.texts, *ax.collections, *ax.patches):
                artist.remove()
            # With no artists left this empties the data limits; they would otherwise keep the last figure's.
            ax.relim()
            ax.set_title("", loc="right")
            if ax.get_yscale() != "linear":
                ax.set_yscale("linear")
            ax.set_autoscaley_on(True)
            x0 = left + c * w * (1.0 + wspace)
            y0 = H - top - (r + 1) * h - r * h * hspace
            ax.set_position((x0 / W, y0 / H, w / W, h / H))
            bottom_row = r == rows - 1
            ax.xaxis.set_tick_params(labelbottom=bottom_row)
            ax.set_xlabel("time t [s]" if bottom_row else "", fontsize=9)
        return self.grid[:rows]


def _panel(ax: Axes, letter: str, title: str, ylabel: str, log: bool = False) -> None:
    """Title, y label and ticks of one panel, all placed without matplotlib's bounding-box searches."""
    from matplotlib.ticker import FuncFormatter, LogLocator, MaxNLocator, NullLocator

    ax.set_title(f"({letter}) {title}", fontsize=9.5, loc="left", y=1.0, pad=4.0)
    ax.set_ylabel(ylabel, fontsize=9)
    if log:
        ax.set_yscale("log")
        ax.yaxis.set_major_locator(LogLocator(base=10.0, numticks=6))
        ax.yaxis.set_major_formatter(FuncFormatter(_decade_label))
        # Minor ticks would be 8 per decade over 6-9 decades, each a costly Tick object, for little information.
        ax.yaxis.set_minor_locator(NullLocator())
    else:
        ax.yaxis.set_major_locator(MaxNLocator(nbins=5, steps=[1, 2, 2.5, 5, 10]))
        ax.ticklabel_format(axis="y", useOffset=False, style="plain")


def _finish(sheet: _Sheet, axes: Array, trace: Trace, path: Path) -> Path:
    """Time axis, fault marks, save."""
    T = duration_s(trace)
    bad = np.asarray(trace.ctrl_status[: trace.n_ok]) != 0
    t = trace.t[: trace.n_ok]
    for ax in axes.flat:
        ax.set_xlim(0.0, T)
        if bad.any():
            ax.fill_between(
                t,
                0.0,
                1.0,
                where=bad,
                step="post",
                color=FAULT_COLOR,
                alpha=0.18,
                linewidth=0,
                transform=ax.get_xaxis_transform(),
            )
        if trace.n_ok < trace.t.shape[0]:
            ax.axvline(trace.t[trace.n_ok], color=FAULT_COLOR, linewidth=1.3)
    notes = []
    if bad.any():
        notes.append(f"shaded: controller fault ({int(bad.sum())} samples)")
    if trace.n_ok < trace.t.shape[0]:
        notes.append(f"red line: plant fault at t = {trace.t[trace.n_ok]:.3f} s, no valid data after it")
    sheet.note.set_text("; ".join(notes))
    sheet.save(path)
    return path


def _letters(rows: int, cols: int) -> Array:
    """Panel letters row by row, as the paper labels them."""
    return np.array([chr(ord("a") + i) for i in range(rows * cols)]).reshape(rows, cols)


def _ref_line(ax: Axes, y: float, text: str, above: bool = True, right: bool = False) -> None:
    """A dashed horizontal reference line with a small label at one end (cheaper than a legend)."""
    ax.axhline(y, **REF_STYLE)
    ax.text(
        0.992 if right else 0.008,
        y,
        text,
        transform=ax.get_yaxis_transform(),
        fontsize=7.5,
        color="0.25",
        va="bottom" if above else "top",
        ha="right" if right else "left",
    )


def _fig3_tracking_errors(
    sheet: _Sheet, trace: Trace, cfg: Config, path: Path, band_rad: float = DEFAULT_BAND_RAD
) -> Path:
    """e1 = q - q_d [rad], e2 = qd - dq_d [rad/s], and |e1| on a log axis with the settling band and time."""
    n, k = trace.n, trace.n_ok
    t = trace.t[:k]
    e1_all, e2_all = tracking_errors(trace)
    e1, e2 = e1_all[:k], e2_all[:k]
    ts = settling_times(times_s(trace), e1_all, band_rad)
    axes = sheet.start(trace, 3, 2.2, "Figure 3: tracking errors (true state)")
    letters = _letters(3, n)
    for j in range(n):
        c = _color(j)
        for row, (y, name, what, unit) in enumerate(
            ((e1[:, j], "e1 = q − q_d", "position", "rad"), (e2[:, j], "e2 = q' − q_d'", "velocity", "rad/s"))
        ):
            ax = axes[row, j]
            s, prefix = _scale(y)
            ax.plot(t, y * s, color=c, linewidth=0.9)
            ax.axhline(0.0, color="0.55", linewidth=0.6)
            _panel(ax, letters[row, j], f"{what} tracking error of link {j + 1}", f"{name} [{prefix}{unit}]")
        ax = axes[2, j]
        _panel(ax, letters[2, j], f"|e1| of link {j + 1}, log scale", "|e1| [rad]", log=True)
        a = np.abs(e1[:, j])
        ax.plot(t, np.maximum(a, _LOG_FLOOR), color=c, linewidth=0.9)
        # Labelled at the right, where a settled error lies below the band and leaves room above it.
        _ref_line(ax, band_rad, f"band {band_rad:g} rad", right=True)
        if ts[j] is not None:
            ax.axvline(ts[j], color="0.15", linestyle=":", linewidth=1.2)
            late = ts[j] > 0.6 * duration_s(trace)  # the label goes left of the line, inside the panel
            ax.text(
                ts[j],
                0.96,
                f"settled t = {ts[j]:.2f} s " if late else f" settled t = {ts[j]:.2f} s",
                transform=ax.get_xaxis_transform(),
                fontsize=8,
                va="top",
                ha="right" if late else "left",
                color="0.15",
            )
        else:
            ax.text(
                0.99,
                0.96,
                f"not settled within {band_rad:g} rad",
                transform=ax.transAxes,
                fontsize=8,
                va="top",
                ha="right",
                color=FAULT_COLOR,
            )
        a = a[np.isfinite(a) & (a > 0.0)]
        if a.size:
            # Zero crossings dip to 1e-12 and below; six decades under the band is as deep as is informative.
            ax.set_ylim(max(float(a.min()) / 3.0, band_rad * 1e-6), max(float(a.max()), band_rad) * 4.0)
    return _finish(sheet, axes, trace, path)


def _fig4_observer_errors(sheet: _Sheet, trace: Trace, cfg: Config, path: Path) -> Path:
    """Observation errors x1h - q [rad] and x2h - qd [rad/s] per link."""
    n, k = trace.n, trace.n_ok
    t = trace.t[:k]
    w1, w2 = (w[:k] for w in observer_errors(trace))
    axes = sheet.start(trace, 2, 2.5, "Figure 4: observation errors of observer (17)")
    letters = _letters(2, n)
    for j in range(n):
        for row, (y, name, unit, what) in enumerate(
            ((w1[:, j], "x̂1 − q", "rad", "angle"), (w2[:, j], "x̂2 − q'", "rad/s", "velocity"))
        ):
            ax = axes[row, j]
            s, prefix = _scale(y)
            ax.plot(t, y * s, color=_color(j), linewidth=0.9)
            ax.axhline(0.0, color="0.55", linewidth=0.6)
            _panel(ax, letters[row, j], f"{what} observation error of link {j + 1}", f"{name} [{prefix}{unit}]")
    return _finish(sheet, axes, trace, path)


def _fig5_chamber_pressures(sheet: _Sheet, trace: Trace, cfg: Config, path: Path) -> Path:
    """Forward (P1) and return (P2) chamber pressures per actuator [MPa], with Ps and Pr dashed."""
    n, k = trace.n, trace.n_ok
    t = trace.t[:k]
    hp = cfg.model.hp
    Ps, Pr = hp.Ps * 1e-6, hp.Pr * 1e-6
    axes = sheet.start(trace, 2, 2.5, "Figure 5: pressures in the cylinders")
    letters = _letters(2, n)
    for j in range(n):
        for row, (block, name, what) in enumerate(((2, "P1", "forward"), (3, "P2", "return"))):
            ax = axes[row, j]
            P = trace.state[:k, block * n + j] * 1e-6
            ax.plot(t, P, color=_color(j), linewidth=0.9)
            _ref_line(ax, Ps, f"Ps = {Ps:.2f} MPa")
            _ref_line(ax, Pr, f"Pr = {Pr:.2f} MPa")
            span = Ps - Pr
            lo, hi = (float(np.nanmin(P)), float(np.nanmax(P))) if np.isfinite(P).any() else (Pr, Ps)
            # The full (Pr, Ps) range always, widened when a chamber leaves it, so excursions are never cut off.
            ax.set_ylim(min(Pr - 0.05 * span, lo - 0.03 * span), max(Ps + 0.14 * span, hi + 0.08 * span))
            out = [f"max {hi:.2f} MPa > Ps"] if hi > Ps else []
            out += [f"min {lo:.2f} MPa < Pr"] if lo < Pr else []
            if out:
                ax.set_title(", ".join(out), loc="right", y=1.0, pad=4.0, fontsize=8, color=FAULT_COLOR)
            _panel(ax, letters[row, j], f"{what} pressure {name} in actuator {j + 1}", f"{name} [MPa]")
    return _finish(sheet, axes, trace, path)


def _fig6_joint_torques(sheet: _Sheet, trace: Trace, cfg: Config, path: Path) -> Path:
    """Joint torques tau = J^T (A1 P1 - A2 P2) per link [kN m]."""
    n, k = trace.n, trace.n_ok
    t = trace.t[:k]
    axes = sheet.start(trace, 1, 2.8, "Figure 6: joint torques τ = Jᵀ (A1 P1 − A2 P2)")
    letters = _letters(1, n)
    for j in range(n):
        axes[0, j].plot(t, trace.tau[:k, j] * 1e-3, color=_color(j), linewidth=0.9)
        _panel(axes[0, j], letters[0, j], f"joint torque of link {j + 1}", "τ [kN·m]")
    return _finish(sheet, axes, trace, path)


def _fig7_spool_displacements(sheet: _Sheet, trace: Trace, cfg: Config, path: Path) -> Path:
    """Spool displacements xs [mm] with the ±xs_max travel limits dashed."""
    n, k = trace.n, trace.n_ok
    t = trace.t[:k]
    lim = cfg.model.vp.xs_max * 1e3
    axes = sheet.start(trace, 1, 2.8, "Figure 7: servo-valve spool displacements")
    letters = _letters(1, n)
    for j in range(n):
        ax = axes[0, j]
        xs = trace.state[:k, 4 * n + j] * 1e3
        ax.plot(t, xs, color=_color(j), linewidth=0.9)
        _ref_line(ax, lim, f"+xs_max = {lim:g} mm", above=False)
        _ref_line(ax, -lim, f"−xs_max = −{lim:g} mm")
        finite = np.abs(xs[np.isfinite(xs)])
        peak = float(finite.max()) if finite.size else 0.0
        if 0.0 < peak < 0.25 * lim:
            # At full scale a valve using a few percent of its travel is a flat line: zoom, and say so.
            ax.set_ylim(-1.15 * peak, 1.15 * peak)
            ax.set_title(
                f"peak {100.0 * peak / lim:.2g} % of the ±{lim:g} mm limit",
                loc="right",
                y=1.0,
                pad=4.0,
                fontsize=8,
                color="0.3",
            )
        else:
            ax.set_ylim(-1.15 * lim, 1.15 * lim)
        _panel(ax, letters[0, j], f"spool displacement of link {j + 1}", "xs [mm]")
    return _finish(sheet, axes, trace, path)


_FIGURES: tuple[Callable[..., Path], ...] = (
    _fig3_tracking_errors,
    _fig4_observer_errors,
    _fig5_chamber_pressures,
    _fig6_joint_torques,
    _fig7_spool_displacements,
)
# Which figures the forked helper draws: about half the drawing time (fig3 costs as much as two others).
_CHILD_SHARE = (1, 2, 3)
# How long to wait for the helper beyond the parent's own drawing time, at least: a helper that hangs
# (a lock copied held by the fork) must not hang the caller; its figures are then drawn here.
_HELPER_GRACE_S = 10.0


def _write_png(rgb: Array, path: Path, title: str) -> None:
    """Encode an (H, W, 3) uint8 image as PNG; fast compression, since the figures are rewritten every run."""
    import matplotlib
    from PIL import Image, PngImagePlugin

    info = PngImagePlugin.PngInfo()
    info.add_text("Title", title)
    info.add_text("Software", f"hydraulic_ftc, matplotlib {matplotlib.__version__}")
    Image.fromarray(rgb).save(path, format="png", compress_level=1, pnginfo=info, dpi=(DPI, DPI))


def _draw(trace: Trace, cfg: Config, paths: list[Path], band_rad: float, which: tuple[int, ...]) -> None:
    sheet = _Sheet(trace.n)
    try:
        for i in which:
            if i == 0:
                _fig3_tracking_errors(sheet, trace, cfg, paths[0], band_rad)
            else:
                _FIGURES[i](sheet, trace, cfg, paths[i])
    finally:
        sheet.close()


def _child(trace: Trace, cfg: Config, paths: list[Path], band_rad: float, which: tuple[int, ...]) -> None:
    try:
        _draw(trace, cfg, paths, band_rad, which)
    except BaseException:
        # The parent redraws these figures itself and so raises the real error; no traceback twice.
        os._exit(1)


def _can_fork() -> bool:
    """Forking is safe only with no other threads (their locks would be copied held) and pays off with 2+ cores."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:
        cores = os.cpu_count() or 1
    return cores >= 2 and threading.active_count() == 1 and "fork" in multiprocessing.get_all_start_methods()


def write_figures(
    trace: Trace, cfg: Config, outdir: Path, band_rad: float = DEFAULT_BAND_RAD, parallel: bool | None = None
) -> list[Path]:
    """Write the five PNGs named in FIGURE_FILES into ``outdir`` (created if missing); return their paths.

    Parameters
    ----------
    trace, cfg : the run and its configuration
    outdir : directory for the PNGs; existing files of the same names are replaced
    band_rad : settling band drawn in Figure 3 [rad]
    parallel : draw in two processes (fork); ``None`` does so when it is safe and there are two or more cores

    Notes
    -----
    In parallel mode a forked helper draws Figures 4-6 while this process draws 3 and 7. If the
    helper fails or hangs (it is killed after a grace period), its figures are drawn here, so an
    error is raised here with its own traceback and the files are always complete.
    """
    # Imported before any fork so that the helper process inherits it instead of paying for it again.
    import matplotlib.backends.backend_agg
    import matplotlib.figure  # noqa: F401

    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    paths = [outdir / name for name in FIGURE_FILES]
    if parallel is None:
        parallel = _can_fork()
    if not parallel:
        _draw(trace, cfg, paths, band_rad, tuple(range(len(paths))))
        return paths
    own = tuple(i for i in range(len(paths)) if i not in _CHILD_SHARE)
    helper = multiprocessing.get_context("fork").Process(
        target=_child, args=(trace, cfg, paths, band_rad, _CHILD_SHARE), daemon=True
    )
    with warnings.catch_warnings():
        # Python 3.12+ warns on any fork of a process with native threads; here those are BLAS workers,
        # which are fork-safe, and _can_fork has checked that there are no other Python threads.
        warnings.filterwarnings("ignore", message=r".*multi-threaded, use of fork\(\)", category=DeprecationWarning)
        helper.start()
    started = time.perf_counter()
    try:
        _draw(trace, cfg, paths, band_rad, own)
    finally:
        helper.join(max(_HELPER_GRACE_S, 10.0 * (time.perf_counter() - started)))
        if helper.is_alive():
            helper.kill()
            helper.join()
    if helper.exitcode != 0:
        _draw(trace, cfg, paths, band_rad, _CHILD_SHARE)
    return paths
