"""Tables a compare report is written from: per-tick errors, each method's estimate, the summary.

Conventions: one row per tick (``stamp_ns`` int64, ``t`` s since the first tick); angles in rad
wrapped to [-π, π) in the estimates, errors in degrees (``J_error_deg`` = wrap(θ − θtruth),
signed); positions in m (estimates) and errors in mm; NaN where the truth is missing at a tick
(an empty field in the CSV). The scored frames are the truth's (``inputs.truth_position``).
Nothing here writes files.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from typing import Any

import numpy as np
import pandas as pd

from deflect_cli.angles import wrap
from deflect_cli.pipeline.compare import CompareResult, position_errors_mm, rotation_errors_deg

__all__ = ["compare_summary", "errors_table", "method_estimates", "method_filename"]

_QUAT = ("qx", "qy", "qz", "qw")


def method_filename(name: str) -> str:
    """A method's file name in ``estimates/``: ``NAME.csv``, characters unsafe in file names
    replaced by ``_``."""
    return re.sub(r"[^A-Za-z0-9_.\-]", "_", name).lstrip(".") + ".csv"


def _ticks(result: CompareResult) -> dict[str, Any]:
    stamps = np.asarray(result.inputs.table.stamp_ns, dtype=np.int64)
    t = (stamps - stamps[0]) * 1e-9 if stamps.size else np.zeros(0)
    return {"stamp_ns": stamps, "t": t}


def _poses(result: CompareResult) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per method, FK of its angles at the scored frames: pos (T, F, 3), quat (T, F, 4)."""
    frames = list(result.inputs.truth_position)
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    if not frames:
        return out
    fk = result.inputs.robot.batched_fk(frames)
    for mr in result.methods:
        out[mr.name] = fk(wrap(np.asarray(mr.theta, dtype=np.float64)))
    return out


def method_estimates(result: CompareResult) -> dict[str, pd.DataFrame]:
    """Per method, ``estimates/METHOD.csv``: ``stamp_ns``, ``t``, per joint ``J`` (rad), per
    scored frame ``F_x F_y F_z`` (m, base frame) and ``F_qx .. F_qw``."""
    frames = list(result.inputs.truth_position)
    poses = _poses(result)
    out: dict[str, pd.DataFrame] = {}
    for mr in result.methods:
        cols: dict[str, Any] = _ticks(result)
        theta = wrap(np.asarray(mr.theta, dtype=np.float64))
        for k, j in enumerate(result.inputs.robot.joints):
            cols[j] = theta[:, k]
        if frames:
            pos, quat = poses[mr.name]
            for i, f in enumerate(frames):
                for a, c in enumerate("xyz"):
                    cols[f"{f}_{c}"] = pos[:, i, a]
                for a, c in enumerate(_QUAT):
                    cols[f"{f}_{c}"] = quat[:, i, a]
        out[mr.name] = pd.DataFrame(cols)
    return out


def errors_table(result: CompareResult) -> pd.DataFrame:
    """``errors.csv``: one row per tick and method (methods in compare's order, ticks inner):
    ``stamp_ns``, ``t``, ``method``, per scored frame ``F_position_error_mm`` and, where the
    truth has orientation, ``F_orientation_error_deg``; per joint ``J_error_deg`` against the
    ground-truth angles when the recording has them."""
    inputs = result.inputs
    frames = list(inputs.truth_position)
    poses = _poses(result)
    parts = []
    for mr in result.methods:
        cols: dict[str, Any] = _ticks(result)
        cols["method"] = mr.name
        if frames:
            pos, quat = poses[mr.name]
            for i, f in enumerate(frames):
                cols[f"{f}_position_error_mm"] = position_errors_mm(pos[:, i],
                                                                    inputs.truth_position[f])
                tq = inputs.truth_orientation.get(f)
                if tq is not None and np.isfinite(tq).any():
                    cols[f"{f}_orientation_error_deg"] = rotation_errors_deg(quat[:, i], tq)
        if inputs.truth_joints is not None:
            d = np.degrees(wrap(np.asarray(mr.theta, dtype=np.float64) - inputs.truth_joints))
            for k, j in enumerate(inputs.robot.joints):
                cols[f"{j}_error_deg"] = d[:, k]
        parts.append(pd.DataFrame(cols))
    return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()


def _plain(v: Any) -> Any:
    """A JSON value: numpy scalars as Python numbers, NaN and inf as null."""
    if isinstance(v, Mapping):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, float | np.floating):
        f = float(v)
        return f if math.isfinite(f) else None
    return v


def method_figures(metrics: pd.DataFrame) -> dict[str, dict[str, Any]]:
    """Per method, its figures from metrics.csv: ``frames`` {F: {position_mean_mm, ...}},
    ``joint_rms_deg`` {J: deg}, ``log_evidence`` (filter runs)."""
    out: dict[str, dict[str, Any]] = {}
    for rec in metrics.to_dict("records"):
        name = str(rec["method"])
        m = out.setdefault(name, {"frames": {}, "joint_rms_deg": {}})
        frame = rec.get("frame")
        figures = {k: v for k, v in rec.items()
                   if k.startswith(("position_", "orientation_"))}
        if frame and figures:
            m["frames"][str(frame)] = figures
        for k, v in rec.items():
            if k.endswith("_rms_deg"):
                m["joint_rms_deg"][k[: -len("_rms_deg")]] = v
        if "log_evidence" in rec and not pd.isna(rec["log_evidence"]):
            m["log_evidence"] = rec["log_evidence"]
    return out


def compare_summary(result: CompareResult) -> dict[str, Any]:
    """``summary.json`` of a compare: what was compared, on what, with which config, and each
    method's figures (those of metrics.csv)."""
    from deflect_cli import __version__
    from deflect_cli.pipeline.run import versions

    inputs = result.inputs
    info = inputs.info
    cfg = result.config
    return _plain({
        "command": "compare",
        "deflect": __version__,
        "versions": versions(),
        "input": {"path": str(info.path), "format": info.format, "size_bytes": info.size_bytes,
                  "sha256": info.sha256, "messages": info.message_count},
        "ticks": int(len(inputs.table.stamp_ns)),
        "methods": method_figures(result.metrics),
        "scored_frames": list(inputs.truth_position),
        "truth_joints": inputs.truth_joints is not None,
        "streams": inputs.streams,
        "warnings": inputs.warnings,
        "notes": result.notes,
        "run_time_s": round(result.run_time_s, 3),
        "config_file": None if cfg.source is None else str(cfg.source),
        "config": cfg.raw,
    })
