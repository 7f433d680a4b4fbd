"""Figures for runs, method comparisons and parameter sweeps (PNG files, headless).

Role: turn the numeric outputs of ``deflect`` (the per-tick estimate table, per-method errors and
joint estimates, sweep result tables) into readable PNG figures. Everything is drawn on
:class:`matplotlib.figure.Figure` objects with an Agg canvas, so nothing touches pyplot's global
state or needs a display, and every figure is released after saving.

Angles are stored in radians wrapped to [-π, π); for display they are unwrapped
(:func:`unwrap_for_display`) and shown in degrees so that a joint crossing ±180° draws a
continuous curve instead of vertical jumps. NaN values are masked (they leave gaps), never raise.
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

from deflect_cli.angles import wrap

__all__ = [
    "DPI",
    "OBJECTIVE_COLUMN",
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


def _save(fig: Figure, path: Path) -> Path:
    """Save ``fig`` to ``path`` at :data:`DPI` and release its artists."""
    try:
        fig.savefig(path, dpi=DPI)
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
        width and ``lo <= mean <= hi`` is preserved); ``ref_u = mean_u + wrap(ref - mean)``
        (the reference drawn within ±π of the estimate). Where ``mean`` is NaN but ``ref`` is
        finite, ``ref_u`` falls back to the reference's own unwrapping, shifted by the whole
        number of turns that best matches the rest of ``ref_u``. NaN inputs give NaN outputs.
    """
    mean = _as_float(mean)
    lo, hi, ref = (np.broadcast_to(_as_float(a), mean.shape) for a in (lo, hi, ref))
    mean_u = _unwrap_finite(mean)
    lo_u = mean_u + (lo - mean)
    hi_u = mean_u + (hi - mean)
    with np.errstate(invalid="ignore"):
        ref_u = mean_u + wrap(ref - mean)
    missing = ~np.isfinite(ref_u) & np.isfinite(ref)
    if missing.any():
        own = _align_turns(_unwrap_finite(ref), ref_u)
        ref_u = np.where(missing, own, ref_u)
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


def _plot_joints(estimate: pd.DataFrame, t: _FloatArray, joints: Sequence[str]) -> Figure:
    fig = _new_figure(_stack_height(len(joints)))
    axes = fig.subplots(max(len(joints), 1), 1, sharex=True, squeeze=False)[:, 0]
    nan = np.full(len(estimate), np.nan)
    for ax, joint in zip(axes, joints, strict=False):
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
        ax.set_title(joint, loc="left", fontsize="medium")
        ax.set_ylabel("angle (deg)")
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle("Effective joint angles θeff (95% interval) and encoder angles θref")
    _figure_legend(fig, list(axes))
    return fig


def _plot_frames(estimate: pd.DataFrame, t: _FloatArray, frames: Sequence[str]) -> Figure:
    fig = _new_figure(_stack_height(len(frames)))
    grid = fig.subplots(max(len(frames), 1), 3, sharex=True, squeeze=False)
    for row, frame in zip(grid, frames, strict=False):
        for ax, axis, color in zip(row, "xyz", ("C0", "C1", "C2"), strict=True):
            col = _column(estimate, f"{frame}_{axis}")
            if col is not None:
                ax.plot(t, col * 1e3, color=color, linewidth=1.2)
            ax.set_title(f"{frame}: {axis}", loc="left", fontsize="medium")
            ax.grid(True, alpha=0.3)
            ax.ticklabel_format(axis="y", useOffset=False, style="plain")
        row[0].set_ylabel("position (mm)")
    for ax in grid[-1]:
        ax.set_xlabel("time (s)")
    fig.suptitle("Report frame positions from θeff (mm)")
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
    estimate: pd.DataFrame, joints: Sequence[str], frames: Sequence[str], out_dir: Path
) -> list[Path]:
    """Plot one estimation run: joint angles, report-frame positions and filter health.

    Parameters
    ----------
    estimate : pandas.DataFrame
        The per-tick estimate table: ``stamp_ns`` (int64), ``t`` (s since the first tick), per
        joint ``J``: ``J`` (θeff circular mean, rad), ``J_lo``, ``J_hi`` (95% interval, rad),
        ``J_ref`` (θref, rad); per frame ``F``: ``F_x``, ``F_y``, ``F_z`` (m); then ``ess`` and
        ``log_evidence_step``. Missing columns are skipped, NaN values leave gaps.
    joints : sequence of str
        Joint names, one subplot each in ``joints.png``.
    frames : sequence of str
        Report frame names, one row (x, y, z) each in ``frames.png``.
    out_dir : Path
        Output directory (created if needed).

    Returns
    -------
    list of Path
        ``joints.png`` (θeff with its 95% band and θref dashed, degrees, unwrapped for display),
        ``frames.png`` (x, y, z in mm over time per frame; only when ``frames`` is non-empty)
        and ``ess.png`` (ESS and cumulative log evidence over time), in that order.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t = _time_axis(estimate)
    paths = [_save(_plot_joints(estimate, t, joints), out_dir / "joints.png")]
    if frames:
        paths.append(_save(_plot_frames(estimate, t, frames), out_dir / "frames.png"))
    paths.append(_save(_plot_ess(estimate, t), out_dir / "ess.png"))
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


def plot_compare(
    t: np.ndarray,
    position_error_mm: Mapping[str, np.ndarray],
    joint_estimates: Mapping[str, np.ndarray],
    joints: Sequence[str],
    truth_joints: np.ndarray | None,
    out_dir: Path,
    frame: str = "end effector",
) -> list[Path]:
    """Compare estimation methods on one recording (position error and joint angles).

    Parameters
    ----------
    t : ndarray, shape (T,)
        Tick times (s).
    position_error_mm : mapping of str to ndarray, shape (T,)
        Per method name, the position error of ``frame`` (mm) at each tick; NaN where there is
        no ground truth.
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

    Returns
    -------
    list of Path
        ``position_error.png`` (one line per method, linear y from 0, median in the legend) and
        ``joints_compare.png`` (degrees, unwrapped for display; each method is shifted by whole
        turns to match the ground truth, or the first method, so curves are comparable).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t = _as_float(t)
    paths: list[Path] = []

    fig = _new_figure(4.5)
    ax = fig.subplots()
    for i, (name, err) in enumerate(position_error_mm.items()):
        e = _as_float(err)
        finite = e[np.isfinite(e)]
        label = f"{name} (median {np.median(finite):.2f} mm)" if finite.size else f"{name}"
        ax.plot(t, e, color=f"C{i % 10}", linewidth=1.2, label=label)
    ax.set_ylim(bottom=0)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("position error (mm)")
    ax.set_title(f"{frame} position error per method")
    ax.grid(True, alpha=0.3)
    _figure_legend(fig, [ax], right=True)
    paths.append(_save(fig, out_dir / "position_error.png"))

    m = len(joints)
    fig = _new_figure(_stack_height(m))
    axes = fig.subplots(max(m, 1), 1, sharex=True, squeeze=False)[:, 0]
    truth = None if truth_joints is None else _as_2d(truth_joints, m)
    estimates = {name: _as_2d(x, m) for name, x in joint_estimates.items()}
    for j, (ax, joint) in enumerate(zip(axes, joints, strict=False)):
        target = None if truth is None else _unwrap_series(truth[:, j])
        if truth is not None and target is not None:
            ax.plot(t, np.degrees(target), color="black", linestyle="--", linewidth=1.3,
                    label="ground truth", zorder=3)
        for i, (name, est) in enumerate(estimates.items()):
            u = _unwrap_series(est[:, j], target)
            if target is None:
                target = u
            ax.plot(t, np.degrees(u), color=f"C{i % 10}", linewidth=1.1, label=name)
        ax.set_title(joint, loc="left", fontsize="medium")
        ax.set_ylabel("angle (deg)")
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle("Joint angle estimates per method")
    _figure_legend(fig, list(axes))
    paths.append(_save(fig, out_dir / "joints_compare.png"))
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
    """Log x-axis when all finite values are positive and span more than two decades."""
    finite = x[np.isfinite(x)]
    if finite.size < 2 or (finite <= 0).any():
        return False
    return bool(finite.max() / finite.min() > 100.0)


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
    x = _numeric_values(values)
    if x is not None:
        ok = np.isfinite(x) & np.isfinite(y)
        if _wants_log(x):
            ax.set_xscale("log")
        ax.scatter(x[ok], y[ok], s=18, color="C0", alpha=0.5, label="cell × recording")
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
        ax.scatter(pos[ok], y[ok], s=18, color="C0", alpha=0.5, label="cell × recording")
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
    table: pd.DataFrame, keys: Sequence[str], objective: str, out_dir: Path
) -> list[Path]:
    """Plot a parameter sweep: the objective against each swept key.

    Parameters
    ----------
    table : pandas.DataFrame
        One row per (cell, recording): a column per swept key (numbers or strings), the column
        ``objective`` (lower is better) and possibly other metrics (ignored).
    keys : sequence of str
        Swept keys, one figure each.
    objective : str
        Description of the objective, used as the y label (e.g. ``"end-effector error p50
        (mm)"`` or ``"−log evidence"``).
    out_dir : Path
        Output directory (created if needed).

    Returns
    -------
    list of Path
        ``sweep_<key>.png`` per key (see :func:`sweep_key_filename`): a scatter of all rows
        plus the mean per value (line); log x-axis when the values are positive numbers spanning
        more than two decades, categorical x for non-numeric values. Rows with NaN objective
        or key are skipped.

    Raises
    ------
    ValueError
        If the table lacks the ``objective`` column or a key's column.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    used: set[str] = set()
    for key in keys:
        name = sweep_key_filename(key)
        stem, n = name[:-4], 2
        while name in used:
            name, n = f"{stem}_{n}.png", n + 1
        used.add(name)
        paths.append(_save(_sweep_figure(table, key, objective), out_dir / name))
    return paths
