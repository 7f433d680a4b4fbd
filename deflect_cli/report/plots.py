"""Figures for runs, method comparisons and parameter sweeps (PNG, PDF or SVG files, headless).

Role: turn the numeric outputs of ``deflect`` (the per-tick estimate table, per-method errors and
joint estimates, sweep result tables) into readable figures. Everything is drawn on
:class:`matplotlib.figure.Figure` objects with an Agg canvas, so nothing touches pyplot's global
state or needs a display, and every figure is released after saving. Every file is written to a
temporary name and renamed when complete (:func:`deflect_cli.report.files.atomic_open`), so a
full disk or Ctrl-C leaves no empty or cut-off image; the format follows the file name's suffix
(``report.plot_format``: png, pdf, svg).

Angles are stored in radians wrapped to [-π, π); for display they are unwrapped
(:func:`unwrap_for_display`) and shown in degrees so that a joint crossing ±180° draws a
continuous curve instead of vertical jumps. Each angle series is unwrapped on its own and then
shifted by whole turns to sit on the estimate's (a constant θref stays one flat line, whatever
the estimate does). NaN values are masked (they leave gaps), never raise. Legends sit outside
the axes; in comparisons the filter is drawn on top and the legend gives the statistics the
console prints (mean and p95).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from numpy.typing import ArrayLike, NDArray

from deflect_cli.report.files import atomic_open

__all__ = [
    "DPI",
    "FORMATS",
    "OBJECTIVE_COLUMN",
    "missing_spans",
    "plot_compare",
    "plot_run",
    "plot_sweep",
    "sweep_key_filename",
    "unwrap_for_display",
]

#: Resolution of every saved figure (dots per inch); pixel size = figure size (in) × DPI.
DPI = 110
#: Figure width (in) of all figures.
FIG_WIDTH = 10.0
#: Height (in) per stacked subplot row, plus a fixed margin for titles and the time axis label.
ROW_HEIGHT = 2.2
MARGIN_HEIGHT = 0.8
#: Name of the objective column of a sweep table (lower is better).
OBJECTIVE_COLUMN = "objective"
#: Figure file formats (``report.plot_format``).
FORMATS = ("png", "pdf", "svg")
#: Height (in) per sensor row of the missing-data panel of ``joints.png``, plus its margin.
SENSOR_ROW_HEIGHT = 0.28
SENSOR_MARGIN_HEIGHT = 0.45
#: Prefix of estimate.csv's per-term log-likelihood columns (0 where the sensor had no data).
LOGLIK_PREFIX = "loglik_"
#: The method drawn on top, thicker, in comparison figures.
HIGHLIGHT = "filter"

_TWO_PI = 2.0 * np.pi
_FloatArray = NDArray[np.float64]


# --------------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------------


def _stack_height(rows: int) -> float:
    """Figure height (in) for ``rows`` stacked subplots."""
    return ROW_HEIGHT * max(rows, 1) + MARGIN_HEIGHT


def _new_figure(height: float, width: float = FIG_WIDTH) -> Figure:
    """A figure with an Agg canvas attached and constrained layout (no pyplot involved)."""
    fig = Figure(figsize=(width, height), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _check_format(fmt: str) -> str:
    if fmt not in FORMATS:
        raise ValueError(f"report.plot_format: {fmt!r} is not one of {', '.join(FORMATS)}")
    return fmt


def _save(fig: Figure, path: Path) -> Path:
    """Save ``fig`` to ``path`` (format from the suffix) at :data:`DPI`, whole or not at all
    (temporary file, then rename), and release its artists."""
    fmt = _check_format(path.suffix.lstrip(".").lower())
    try:
        # fixed metadata: the same figure gives the same bytes (no creation date or version)
        meta: dict[str, Any] = {"png": {"Software": None}, "svg": {"Date": None},
                                "pdf": {"CreationDate": None}}[fmt]
        with atomic_open(path, "wb") as fh:
            fig.savefig(fh, format=fmt, dpi=DPI, metadata=meta)
    finally:
        fig.clear()
    return path


def _as_float(x: ArrayLike) -> _FloatArray:
    return np.asarray(x, dtype=float)


def _unwrap_finite(x: ArrayLike) -> _FloatArray:
    """``np.unwrap`` over the finite entries only; non-finite entries stay NaN.

    Gaps are bridged: the first finite value after a gap is unwrapped relative to the last one
    before it (a NaN would otherwise poison every later value).
    """
    x = _as_float(x)
    out = np.full(x.shape, np.nan)
    ok = np.isfinite(x)
    if ok.any():
        out[ok] = np.unwrap(x[ok])
    return out


def _align_turns(x: _FloatArray, target: _FloatArray) -> _FloatArray:
    """Shift ``x`` by the whole number of turns (2π) that best matches ``target`` where both
    are finite (median of the differences); unchanged when they never overlap."""
    both = np.isfinite(x) & np.isfinite(target)
    if not both.any():
        return x
    k = np.round(np.median(target[both] - x[both]) / _TWO_PI)
    return x + k * _TWO_PI


def unwrap_for_display(
    mean: ArrayLike, lo: ArrayLike, hi: ArrayLike, ref: ArrayLike
) -> tuple[_FloatArray, _FloatArray, _FloatArray, _FloatArray]:
    """Unwrap an angle estimate, its interval and a reference angle consistently for plotting.

    Parameters
    ----------
    mean : array_like, shape (T,)
        Circular mean (rad), typically wrapped to [-π, π).
    lo, hi : array_like, shape (T,)
        Lower and upper interval bounds (rad), given as ``mean ± half-width`` (they may lie
        slightly outside [-π, π)).
    ref : array_like, shape (T,)
        A reference angle (rad), e.g. θref, in any wrapping.

    Returns
    -------
    mean_u, lo_u, hi_u, ref_u : ndarray of float, shape (T,)
        ``mean_u = unwrap(mean)`` over its finite entries (NaN gaps bridged);
        ``lo_u = mean_u + (lo - mean)``, ``hi_u = mean_u + (hi - mean)`` (so the band keeps its
        width and ``lo <= mean <= hi`` is preserved); ``ref_u``
        the reference's own unwrapping (NaN gaps bridged), shifted by the whole number of
        turns that best matches ``mean_u`` (the median of their differences): the reference
        keeps its own continuity, so a constant θref is one flat line even where the estimate
        wanders by turns. NaN inputs give NaN outputs.
    """
    mean = _as_float(mean)
    lo, hi, ref = (np.broadcast_to(_as_float(a), mean.shape) for a in (lo, hi, ref))
    mean_u = _unwrap_finite(mean)
    lo_u = mean_u + (lo - mean)
    hi_u = mean_u + (hi - mean)
    ref_u = _align_turns(_unwrap_finite(ref), mean_u)
    return mean_u, lo_u, hi_u, ref_u


def _unwrap_series(x: ArrayLike, target: _FloatArray | None = None) -> _FloatArray:
    """Unwrap one angle series (NaN-tolerant), optionally turn-aligned to ``target``."""
    u = _unwrap_finite(x)
    return u if target is None else _align_turns(u, target)


def _column(df: pd.DataFrame, name: str) -> _FloatArray | None:
    """Column ``name`` as floats (non-numeric entries → NaN), or None when absent."""
    if name not in df.columns:
        return None
    return _as_float(pd.to_numeric(df[name], errors="coerce"))


def _time_axis(estimate: pd.DataFrame) -> _FloatArray:
    """Seconds since the first tick: column ``t``, else derived from ``stamp_ns``, else index."""
    t = _column(estimate, "t")
    if t is not None:
        return t
    ns = _column(estimate, "stamp_ns")
    if ns is not None and np.isfinite(ns).any():
        return (ns - np.nanmin(ns)) * 1e-9
    return np.arange(len(estimate), dtype=float)


def _finish_legend(ax: Axes, **kwargs: Any) -> None:
    """Add a legend only when something is labelled (avoids matplotlib's warning)."""
    handles, labels = ax.get_legend_handles_labels()
    if handles:
        ax.legend(handles, labels, **kwargs)


def _figure_legend(fig: Figure, axes: Sequence[Axes], right: bool = False) -> None:
    """One legend for the whole figure, outside the axes so it never hides data, from the
    labelled artists of all ``axes`` (first occurrence of each label): in one row above the top
    axes (next to its left-aligned title), or with ``right`` in a column right of the axes."""
    entries: dict[str, Any] = {}
    for ax in axes:
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            entries.setdefault(label, handle)
    if not entries:
        return
    handles, labels = list(entries.values()), list(entries)
    if right:
        fig.legend(handles, labels, loc="outside right upper", fontsize="small", frameon=False)
    else:
        axes[0].legend(handles, labels, loc="lower right", bbox_to_anchor=(1.0, 1.0),
                       ncols=len(labels), fontsize="small", frameon=False, borderaxespad=0.1)


# --------------------------------------------------------------------------------------------
# Run figures
# --------------------------------------------------------------------------------------------


def missing_spans(t: ArrayLike, missing: ArrayLike) -> list[tuple[float, float]]:
    """The time spans ``(start, width)`` (s) of the runs of ticks where ``missing`` is true,
    each tick covering the half-intervals to its neighbours (a single tick of a 100 Hz clock
    is 10 ms wide); for :meth:`matplotlib.axes.Axes.broken_barh`."""
    t = _as_float(t)
    m = np.asarray(missing, dtype=bool)
    if t.size == 0 or not m.any():
        return []
    if t.size == 1:
        return [(float(t[0]) - 0.5, 1.0)]
    mid = (t[1:] + t[:-1]) / 2.0
    edges = np.concatenate([[t[0] - (mid[0] - t[0])], mid, [t[-1] + (t[-1] - mid[-1])]])
    d = np.diff(np.concatenate([[0], m.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    return [(float(edges[a]), float(edges[b] - edges[a])) for a, b in zip(starts, ends,
                                                                            strict=True)]


def _sensor_columns(estimate: pd.DataFrame) -> list[str]:
    return [c for c in estimate.columns if str(c).startswith(LOGLIK_PREFIX)]


def _plot_missing(ax: Axes, estimate: pd.DataFrame, t: _FloatArray, cols: Sequence[str]) -> None:
    """One row per fused term: shaded where it had no data (``loglik_NAME == 0``)."""
    names = [c[len(LOGLIK_PREFIX):] for c in cols]
    for k, c in enumerate(cols):
        v = _column(estimate, c)
        assert v is not None
        spans = missing_spans(t, v == 0.0)
        frac = float(np.mean(v == 0.0)) if v.size else 0.0
        names[k] = f"{names[k]} ({100 * frac:.0f}%)" if spans else names[k]
        ax.broken_barh(spans, (k - 0.4, 0.8), facecolors="C7", alpha=0.8, linewidth=0,
                       label="no data at the tick" if spans else None)
    ax.set_yticks(range(len(cols)), names, fontsize="small")
    ax.set_ylim(len(cols) - 0.5, -0.5)
    ax.set_title("Sensor data missing (shaded; % of ticks)", loc="left", fontsize="medium")
    ax.grid(True, axis="x", alpha=0.3)


def _plot_joints(estimate: pd.DataFrame, t: _FloatArray, joints: Sequence[str],
                 truth_joints: _FloatArray | None = None) -> Figure:
    sensors = _sensor_columns(estimate)
    rows = max(len(joints), 1)
    height = _stack_height(rows)
    ratios = [ROW_HEIGHT] * rows
    if sensors:
        panel = SENSOR_ROW_HEIGHT * len(sensors) + SENSOR_MARGIN_HEIGHT
        height += panel
        ratios.append(panel)
    fig = _new_figure(height)
    grid = fig.subplots(len(ratios), 1, sharex=True, squeeze=False,
                        gridspec_kw={"height_ratios": ratios})[:, 0]
    axes = grid[:rows]
    nan = np.full(len(estimate), np.nan)
    truth = None if truth_joints is None else _as_2d(truth_joints, len(joints))
    for k, (ax, joint) in enumerate(zip(axes, joints, strict=False)):
        mean = _column(estimate, joint)
        lo, hi, ref = (_column(estimate, f"{joint}{s}") for s in ("_lo", "_hi", "_ref"))
        if mean is None:
            # No estimate column: show the reference alone, if any.
            ref_u = nan if ref is None else _unwrap_finite(ref)
            mean_u, lo_u, hi_u = nan, nan, nan
        else:
            mean_u, lo_u, hi_u, ref_u = unwrap_for_display(
                mean,
                nan if lo is None else lo,
                nan if hi is None else hi,
                nan if ref is None else ref,
            )
        if lo is not None and hi is not None and mean is not None:
            ax.fill_between(
                t, np.degrees(lo_u), np.degrees(hi_u), color="C0", alpha=0.25, linewidth=0,
                label="θeff 95% interval",
            )
        if mean is not None:
            ax.plot(t, np.degrees(mean_u), color="C0", linewidth=1.4, label="θeff (estimate)")
        if ref is not None:
            ax.plot(t, np.degrees(ref_u), color="C3", linestyle="--", linewidth=1.2,
                    label="θref (encoder)")
        if truth is not None:
            target = mean_u if mean is not None else ref_u
            tu = _unwrap_series(truth[:, k], target)
            ax.plot(t, np.degrees(tu), color="black", linestyle=":", linewidth=1.3,
                    label="ground truth", zorder=4)
        ax.set_title(joint, loc="left", fontsize="medium")
        ax.set_ylabel("angle (deg)")
        ax.grid(True, alpha=0.3)
    if sensors:
        _plot_missing(grid[-1], estimate, t, sensors)
    grid[-1].set_xlabel("time (s)")
    fig.suptitle("Effective joint angles θeff (95% interval) and encoder angles θref")
    _figure_legend(fig, list(grid), right=True)
    return fig


def _plot_frames(estimate: pd.DataFrame, t: _FloatArray, frames: Sequence[str],
                 truth_position: Mapping[str, ArrayLike] | None = None) -> Figure:
    fig = _new_figure(_stack_height(len(frames)))
    grid = fig.subplots(max(len(frames), 1), 3, sharex=True, squeeze=False)
    truth_position = truth_position or {}
    for row, frame in zip(grid, frames, strict=False):
        truth = truth_position.get(frame)
        tp = None if truth is None else _as_2d(truth, 3)
        for a, (ax, axis, color) in enumerate(zip(row, "xyz", ("C0", "C1", "C2"), strict=True)):
            col = _column(estimate, f"{frame}_{axis}")
            if col is not None:
                ax.plot(t, col * 1e3, color=color, linewidth=1.2, label="estimate (FK at θeff)")
            if tp is not None:
                ax.plot(t, tp[:, a] * 1e3, color="black", linestyle=":", linewidth=1.2,
                        label="ground truth", zorder=4)
            ax.set_title(f"{frame}: {axis}", loc="left", fontsize="medium")
            ax.grid(True, alpha=0.3)
            ax.ticklabel_format(axis="y", useOffset=False, style="plain")
        row[0].set_ylabel("position (mm)")
    for ax in grid[-1]:
        ax.set_xlabel("time (s)")
    fig.suptitle("Report frame positions from θeff (mm)")
    if truth_position:
        _figure_legend(fig, list(grid.ravel()), right=True)
    return fig


def _plot_ess(estimate: pd.DataFrame, t: _FloatArray) -> Figure:
    fig = _new_figure(_stack_height(2))
    ax_ess, ax_ev = fig.subplots(2, 1, sharex=True)
    ess = _column(estimate, "ess")
    if ess is not None:
        ax_ess.plot(t, ess, color="C0", linewidth=1.2, label="ESS")
    ax_ess.set_ylim(bottom=0)
    ax_ess.set_ylabel("ESS (particles)")
    ax_ess.set_title("Effective sample size", loc="left", fontsize="medium")
    ax_ess.grid(True, alpha=0.3)
    step = _column(estimate, "log_evidence_step")
    if step is not None:
        cum = np.where(np.isfinite(step), np.nancumsum(np.where(np.isfinite(step), step, 0.0)),
                       np.nan)
        ax_ev.plot(t, cum, color="C1", linewidth=1.2, label="cumulative log evidence")
    ax_ev.set_ylabel("log evidence (nats)")
    ax_ev.set_xlabel("time (s)")
    ax_ev.set_title("Cumulative log evidence (sum of per-tick steps)", loc="left",
                    fontsize="medium")
    ax_ev.grid(True, alpha=0.3)
    fig.suptitle("Particle filter health")
    return fig


def plot_run(
    estimate: pd.DataFrame,
    joints: Sequence[str],
    frames: Sequence[str],
    out_dir: Path,
    *,
    truth_joints: ArrayLike | None = None,
    truth_position: Mapping[str, ArrayLike] | None = None,
    fmt: str = "png",
) -> list[Path]:
    """Plot one estimation run: joint angles, report-frame positions and filter health.

    Parameters
    ----------
    estimate : pandas.DataFrame
        The per-tick estimate table: ``stamp_ns`` (int64), ``t`` (s since the first tick), per
        joint ``J``: ``J`` (θeff circular mean, rad), ``J_lo``, ``J_hi`` (95% interval, rad),
        ``J_ref`` (θref, rad); per frame ``F``: ``F_x``, ``F_y``, ``F_z`` (m); then ``ess``,
        ``log_evidence_step`` and per fused term ``loglik_NAME`` (0 where that sensor had no
        data). Missing columns are skipped, NaN values leave gaps.
    joints : sequence of str
        Joint names, one subplot each in ``joints.png``.
    frames : sequence of str
        Report frame names, one row (x, y, z) each in ``frames.png``.
    out_dir : Path
        Output directory (created if needed).
    truth_joints : array_like, shape (T, m), optional
        Ground-truth θeff (rad) on the same ticks, columns in ``joints`` order, NaN where
        missing: drawn black dotted in ``joints.png``.
    truth_position : mapping of str to array_like, shape (T, 3), optional
        Per frame, its true position (m, base frame) on the ticks: drawn in ``frames.png``.
    fmt : {"png", "pdf", "svg"}
        File format (``report.plot_format``).

    Returns
    -------
    list of Path
        ``joints.FMT`` (θeff with its 95% band, θref dashed on its own unwrapping, the truth
        when given; degrees; below, when the table has ``loglik_*`` columns, one row per
        sensor shaded where it had no data), ``frames.FMT`` (x, y, z in mm over time per
        frame; only when ``frames`` is non-empty) and ``ess.FMT`` (ESS and cumulative log
        evidence over time), in that order.
    """
    fmt = _check_format(fmt)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t = _time_axis(estimate)
    tj = None if truth_joints is None else _as_float(truth_joints)
    paths = [_save(_plot_joints(estimate, t, joints, tj), out_dir / f"joints.{fmt}")]
    if frames:
        paths.append(_save(_plot_frames(estimate, t, frames, truth_position),
                           out_dir / f"frames.{fmt}"))
    paths.append(_save(_plot_ess(estimate, t), out_dir / f"ess.{fmt}"))
    return paths


# --------------------------------------------------------------------------------------------
# Comparison figures
# --------------------------------------------------------------------------------------------


def _as_2d(x: ArrayLike, n_joints: int) -> _FloatArray:
    """(T, m) float array; a (T,) array is accepted for a single joint."""
    a = _as_float(x)
    if a.ndim == 1:
        a = a[:, None]
    if a.ndim != 2 or a.shape[1] < n_joints:
        raise ValueError(f"expected joint array of shape (T, {n_joints}), got {a.shape}")
    return a


def _error_stats(e: _FloatArray) -> tuple[float, float] | None:
    """Mean and 95th percentile of the finite values (those ``deflect compare`` prints)."""
    finite = e[np.isfinite(e)]
    if not finite.size:
        return None
    return float(np.mean(finite)), float(np.percentile(finite, 95))


def _draw_order(names: Sequence[str], highlight: str | None) -> list[tuple[int, str]]:
    """(colour index, name) with the highlighted method last, so it is drawn on top."""
    order = list(enumerate(names))
    return [x for x in order if x[1] != highlight] + [x for x in order if x[1] == highlight]


def _style(name: str, highlight: str | None) -> dict[str, Any]:
    if name == highlight:
        return {"linewidth": 1.9, "zorder": 5, "alpha": 1.0}
    return {"linewidth": 0.9, "zorder": 2, "alpha": 0.75}


def _position_error_figure(t: _FloatArray, position_error_mm: Mapping[str, np.ndarray],
                           frame: str, highlight: str | None) -> Figure:
    fig = _new_figure(4.5)
    ax = fig.subplots()
    names = list(position_error_mm)
    positive: list[float] = []
    for i, name in _draw_order(names, highlight):
        e = _as_float(position_error_mm[name])
        stats = _error_stats(e)
        label = (f"{name}: mean {stats[0]:.2f}, p95 {stats[1]:.2f} mm" if stats
                 else f"{name}: no truth")
        # a log axis: a 2 mm error and a 400 mm failure are both readable, and one method's
        # blow-up does not flatten the others onto zero
        with np.errstate(invalid="ignore"):
            shown = np.where(e > 0, e, np.nan)
        if np.isfinite(shown).any():
            positive.append(float(np.nanpercentile(shown, 5)))
        ax.plot(t, shown, color=f"C{i % 10}", label=label, **_style(name, highlight))
    ax.set_yscale("log")
    if positive:
        # from the decade below the lowest 5th percentile: the brief dips towards zero of
        # an error crossing zero do not stretch the axis over empty decades
        ax.set_ylim(bottom=10.0 ** np.floor(np.log10(max(min(positive), 1e-6))))
    ax.set_xlabel("time (s)")
    ax.set_ylabel("position error (mm, log scale)")
    ax.set_title(f"{frame} position error per method", loc="left", fontsize="medium")
    ax.grid(True, which="major", alpha=0.3)
    ax.grid(True, which="minor", alpha=0.1)
    _figure_legend(fig, [ax], right=True)
    return fig


def _joints_compare_figure(t: _FloatArray, joint_estimates: Mapping[str, np.ndarray],
                           joints: Sequence[str], truth_joints: np.ndarray | None,
                           highlight: str | None) -> Figure:
    m = len(joints)
    fig = _new_figure(_stack_height(m))
    axes = fig.subplots(max(m, 1), 1, sharex=True, squeeze=False)[:, 0]
    truth = None if truth_joints is None else _as_2d(truth_joints, m)
    estimates = {name: _as_2d(x, m) for name, x in joint_estimates.items()}
    first = next(iter(estimates), None)
    for j, (ax, joint) in enumerate(zip(axes, joints, strict=False)):
        target = None if truth is None else _unwrap_series(truth[:, j])
        if target is None and first is not None:
            target = _unwrap_series(estimates[first][:, j])
        if truth is not None and target is not None:
            ax.plot(t, np.degrees(target), color="black", linestyle="--", linewidth=1.1,
                    label="ground truth", zorder=6)  # dashed over the filter: both visible
        for i, name in _draw_order(list(estimates), highlight):
            u = _unwrap_series(estimates[name][:, j], target)
            ax.plot(t, np.degrees(u), color=f"C{i % 10}", label=name, **_style(name, highlight))
        ax.set_title(joint, loc="left", fontsize="medium")
        ax.set_ylabel("angle (deg)")
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle("Joint angle estimates per method")
    _figure_legend(fig, list(axes), right=True)
    return fig


def plot_compare(
    t: np.ndarray,
    position_error_mm: Mapping[str, np.ndarray],
    joint_estimates: Mapping[str, np.ndarray],
    joints: Sequence[str],
    truth_joints: np.ndarray | None,
    out_dir: Path,
    frame: str = "end effector",
    *,
    highlight: str | None = HIGHLIGHT,
    fmt: str = "png",
) -> list[Path]:
    """Compare estimation methods on one recording (position error and joint angles).

    Parameters
    ----------
    t : ndarray, shape (T,)
        Tick times (s).
    position_error_mm : mapping of str to ndarray, shape (T,)
        Per method name, the position error of ``frame`` (mm) at each tick; NaN where there is
        no ground truth. Empty: no ``position_error`` figure.
    joint_estimates : mapping of str to ndarray, shape (T, m)
        Per method name, its joint angle estimates (rad), columns in ``joints`` order.
    joints : sequence of str
        Joint names (m of them), one subplot each in ``joints_compare.png``.
    truth_joints : ndarray, shape (T, m), optional
        Ground-truth joint angles (rad), drawn black dashed when given.
    out_dir : Path
        Output directory (created if needed).
    frame : str, default "end effector"
        Name of the frame whose error is plotted (titles only).
    highlight : str, optional
        The method drawn last (on top) and thicker: the filter.
    fmt : {"png", "pdf", "svg"}
        File format (``report.plot_format``).

    Returns
    -------
    list of Path
        ``position_error.FMT`` (one line per method on a log axis, so that a failing method
        does not flatten the others; mean and p95 over the ticks with truth in the legend, as
        ``deflect compare`` prints them) and ``joints_compare.FMT`` (degrees, unwrapped for
        display; each method is shifted by whole turns to match the ground truth, or the
        first method, so curves are comparable). Legends are right of the axes.
    """
    fmt = _check_format(fmt)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t = _as_float(t)
    paths: list[Path] = []
    if position_error_mm:
        paths.append(_save(_position_error_figure(t, position_error_mm, frame, highlight),
                           out_dir / f"position_error.{fmt}"))
    paths.append(_save(_joints_compare_figure(t, joint_estimates, joints, truth_joints,
                                              highlight), out_dir / f"joints_compare.{fmt}"))
    return paths


# --------------------------------------------------------------------------------------------
# Sweep figures
# --------------------------------------------------------------------------------------------


def sweep_key_filename(key: str) -> str:
    """File name for a sweep key's figure: ``sweep_<key>.png`` with dots (and any other
    character unsafe in file names) replaced by underscores."""
    return "sweep_" + re.sub(r"[^A-Za-z0-9_\-]", "_", key) + ".png"


def _numeric_values(values: pd.Series) -> _FloatArray | None:
    """The key's values as floats when every non-missing value is a number, else None."""
    if pd.api.types.is_bool_dtype(values):
        return None
    present = values.dropna()
    if present.empty:
        return np.full(len(values), np.nan)
    if any(isinstance(v, (str, bytes, bool, np.bool_)) for v in present):
        return None
    num = pd.to_numeric(values, errors="coerce")
    if num[values.notna()].isna().any():
        return None
    return _as_float(num)


def _wants_log(x: _FloatArray) -> bool:
    """Log x-axis for positive values that span two decades or more, or at least one decade
    when they are spaced more evenly in log than in linear terms (100, 1000, 1e4; 64, 2048)."""
    finite = np.unique(x[np.isfinite(x)])
    if finite.size < 2 or (finite <= 0).any():
        return False
    ratio = finite.max() / finite.min()
    if ratio >= 100.0:
        return True
    if ratio < 10.0:
        return False
    if finite.size == 2:
        return True

    def spread(v: _FloatArray) -> float:
        d = np.diff(v)
        return float(np.std(d) / np.mean(d))

    return spread(np.log(finite)) < spread(finite)


def _sweep_figure(table: pd.DataFrame, key: str, objective: str) -> Figure:
    """The figure of one sweep key (objective against the key's values); not saved."""
    if OBJECTIVE_COLUMN not in table.columns:
        raise ValueError(f"sweep table has no {OBJECTIVE_COLUMN!r} column")
    if key not in table.columns:
        raise ValueError(f"sweep table has no column for key {key!r}")
    y = _as_float(pd.to_numeric(table[OBJECTIVE_COLUMN], errors="coerce"))
    fig = _new_figure(4.5)
    ax = fig.subplots()
    values = table[key]
    point = "cell (mean over its recordings)" if "logs" in table.columns else "cell × recording"
    x = _numeric_values(values)
    if x is not None:
        ok = np.isfinite(x) & np.isfinite(y)
        if _wants_log(x):
            ax.set_xscale("log")
        ax.scatter(x[ok], y[ok], s=18, color="C0", alpha=0.5, label=point)
        if ok.any():
            means = pd.Series(y[ok]).groupby(x[ok]).mean()
            ax.plot(means.index.to_numpy(dtype=float), means.to_numpy(dtype=float), color="C1",
                    marker="o", linewidth=1.6, label="mean per value")
    else:
        labels = values.map(lambda v: "(none)" if v is None or v is pd.NA
                            or (isinstance(v, float) and math.isnan(v)) else str(v))
        categories = list(dict.fromkeys(labels))
        pos = labels.map({c: i for i, c in enumerate(categories)}).to_numpy(dtype=float)
        ok = np.isfinite(y)
        ax.scatter(pos[ok], y[ok], s=18, color="C0", alpha=0.5, label=point)
        if ok.any():
            means = pd.Series(y[ok]).groupby(pos[ok]).mean()
            ax.plot(means.index.to_numpy(dtype=float), means.to_numpy(dtype=float), color="C1",
                    marker="o", linewidth=1.6, label="mean per value")
        ax.set_xticks(range(len(categories)), categories)
        ax.set_xlim(-0.5, len(categories) - 0.5)
    ax.set_xlabel(key)
    ax.set_ylabel(objective)
    ax.set_title(f"{objective} against {key} (lower is better)")
    ax.grid(True, alpha=0.3)
    _finish_legend(ax, loc="best", fontsize="small")
    return fig


def plot_sweep(
    table: pd.DataFrame, keys: Sequence[str], objective: str, out_dir: Path, *,
    fmt: str = "png",
) -> list[Path]:
    """Plot a parameter sweep: the objective against each swept key.

    Parameters
    ----------
    table : pandas.DataFrame
        One row per parameter cell (``sweep_cells.csv``: the objective is its mean over the
        recordings, column ``logs`` their count) or per (cell, recording): a column per swept
        key (numbers or strings), the column ``objective`` (lower is better) and possibly
        other metrics (ignored).
    keys : sequence of str
        Swept keys, one figure each.
    objective : str
        Description of the objective, used as the y label (e.g. ``"end-effector error p50
        (mm)"`` or ``"−log evidence"``).
    out_dir : Path
        Output directory (created if needed).
    fmt : {"png", "pdf", "svg"}
        File format (``report.plot_format``).

    Returns
    -------
    list of Path
        ``sweep_<key>.FMT`` per key (see :func:`sweep_key_filename`): a scatter of all rows
        plus the mean per value (line); log x-axis for log-spaced positive numbers (see
        :func:`_wants_log`), categorical x for non-numeric values. Rows with NaN objective
        or key are skipped.

    Raises
    ------
    ValueError
        If the table lacks the ``objective`` column or a key's column.
    """
    fmt = _check_format(fmt)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    used: set[str] = set()
    for key in keys:
        stem = sweep_key_filename(key)[:-4]
        name, n = f"{stem}.{fmt}", 2
        while name in used:
            name, n = f"{stem}_{n}.{fmt}", n + 1
        used.add(name)
        paths.append(_save(_sweep_figure(table, key, objective), out_dir / name))
    return paths


def plot_tilt_residuals(panels: Mapping[str, Sequence[tuple[ArrayLike, ArrayLike, ArrayLike]]],
                        rms: Mapping[str, tuple[float, float]], path: Path) -> Path:
    """``deflect calibrate``'s residuals figure: per IMU (a panel each) its tilt residual over
    time before (red) and after (blue) the calibration; ``panels[name]`` lists (t s, before
    deg, after deg) per recording, ``rms[name]`` the (before, after) RMS for the title."""
    names = list(panels)
    fig = _new_figure(_stack_height(len(names)))
    axes = fig.subplots(len(names), 1, sharex=True, squeeze=False)[:, 0]
    for ax, name in zip(axes, names, strict=True):
        runs = panels[name]
        for k, (t, before, after) in enumerate(runs):
            tag = f" (recording {k + 1})" if len(runs) > 1 else ""
            ax.plot(_as_float(t), _as_float(before), color="tab:red", lw=0.8,
                    label=f"before{tag}")
            ax.plot(_as_float(t), _as_float(after), color="tab:blue", lw=0.8,
                    label=f"after{tag}")
        title = f"imu.{name}: tilt residual"
        if name in rms:
            title += f" (RMS {rms[name][0]:.2f}° before, {rms[name][1]:.2f}° after)"
        ax.set_title(title, loc="left", fontsize=9)
        ax.set_ylabel("deg")
        ax.grid(alpha=0.3)
        _finish_legend(ax, loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time (s)")
    path.parent.mkdir(parents=True, exist_ok=True)
    return _save(fig, path)
