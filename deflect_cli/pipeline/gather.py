"""``deflect report DIR...`` as a library function: run and compare output folders gathered into
one table. Nothing here prints or writes.

A folder is a **run** when it holds ``estimate.csv`` and ``summary.json`` (one row: ticks, log
evidence, mean ESS, run time), a **compare** when it holds ``metrics.csv`` (one row per method
and scored frame: position error mean and p95, orientation error mean, per-joint RMS, log
evidence of filter methods). Every row carries what tells runs apart: the folder, the config
file, a short hash of the resolved config (``config_sha``: two runs of one file with different
``--set`` differ), the input recording and its sha256 (from ``summary.json``; a compare folder
written before compare had a ``summary.json`` has none, and says so by empty fields).

Columns (:data:`COLUMNS`, then one ``J_rms_deg`` per joint seen, in order of appearance):
absent figures are empty (NaN), never guessed.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from deflect_cli.errors import DeflectError, UsageError

__all__ = ["COLUMNS", "gather", "markdown_table"]

COLUMNS = ("dir", "command", "method", "frame", "ticks", "log_evidence", "ess_mean",
           "run_time_s", "position_mean_mm", "position_p95_mm", "orientation_mean_deg",
           "config", "config_sha", "input", "input_sha256")


def _read_json(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as err:
        raise DeflectError(f"{path}: cannot read: {err.strerror}") from err
    except json.JSONDecodeError as err:
        raise DeflectError(f"{path}: not valid JSON ({err.msg} at line {err.lineno})") from err
    if not isinstance(data, dict):
        raise DeflectError(f"{path}: not a deflect summary (expected a JSON object)")
    return data


def _number(v: Any) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return math.nan
    return f


def _config_sha(summary: dict[str, Any]) -> str | None:
    cfg = summary.get("config")
    if not isinstance(cfg, dict):
        return None
    text = json.dumps(cfg, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def _common(folder: Path, command: str, summary: dict[str, Any]) -> dict[str, Any]:
    inp = summary.get("input") if isinstance(summary.get("input"), dict) else {}
    assert isinstance(inp, dict)
    return {"dir": str(folder), "command": command, "config": summary.get("config_file"),
            "config_sha": _config_sha(summary), "input": inp.get("path"),
            "input_sha256": inp.get("sha256")}


def _run_rows(folder: Path) -> list[dict[str, Any]]:
    summary = _read_json(folder / "summary.json")
    row = _common(folder, "run", summary)
    row.update(method="filter", ticks=summary.get("ticks_done", summary.get("ticks")),
               log_evidence=_number(summary.get("log_evidence")),
               ess_mean=_number(summary.get("ess_mean")),
               run_time_s=_number(summary.get("run_time_s")))
    if summary.get("interrupted"):
        row["method"] = "filter (interrupted)"
    return [row]


def _compare_rows(folder: Path) -> list[dict[str, Any]]:
    path = folder / "metrics.csv"
    try:
        metrics = pd.read_csv(path, dtype={"method": str, "frame": str},
                              keep_default_na=False, na_values=[""])
    except (OSError, pd.errors.ParserError, pd.errors.EmptyDataError) as err:
        raise DeflectError(f"{path}: not a readable metrics table ({err})") from err
    if "method" not in metrics.columns:
        raise DeflectError(f"{path}: no 'method' column: not a deflect compare metrics.csv")
    summary = _read_json(folder / "summary.json") if (folder / "summary.json").is_file() else {}
    ticks = summary.get("ticks")
    rows = []
    for rec in metrics.to_dict("records"):
        row = _common(folder, "compare", summary)
        frame = rec.get("frame")
        row.update(method=rec["method"],
                   frame=None if frame is None or pd.isna(frame) else str(frame), ticks=ticks)
        for c in ("position_mean_mm", "position_p95_mm", "orientation_mean_deg",
                  "log_evidence"):
            row[c] = _number(rec.get(c))
        for c, v in rec.items():
            if str(c).endswith("_rms_deg"):
                row[str(c)] = _number(v)
        rows.append(row)
    return rows


def _kind(folder: Path) -> str:
    if not folder.is_dir():
        raise UsageError(f"{folder}: not a directory (give run or compare output folders)")
    if (folder / "metrics.csv").is_file():
        return "compare"
    if (folder / "estimate.csv").is_file() and (folder / "summary.json").is_file():
        return "run"
    if (folder / "sweep.csv").is_file():
        raise UsageError(f"{folder}: a sweep's output (sweep_cells.csv ranks its cells); "
                         "deflect report gathers run and compare outputs")
    raise UsageError(f"{folder}: not a deflect run or compare output (no estimate.csv with "
                     "summary.json, no metrics.csv)")


def gather(folders: Iterable[str | Path]) -> pd.DataFrame:
    """One row per run, and per compare method and scored frame, of ``folders`` (in the order
    given): the columns of :data:`COLUMNS`, then each joint's ``J_rms_deg``."""
    rows: list[dict[str, Any]] = []
    for f in folders:
        folder = Path(f)
        rows += _run_rows(folder) if _kind(folder) == "run" else _compare_rows(folder)
    extra = list(dict.fromkeys(c for r in rows for c in r if c not in COLUMNS))
    return pd.DataFrame(rows, columns=[*COLUMNS[:-4], *extra, *COLUMNS[-4:]])


def _cell(v: Any, column: str) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return ""
    if column == "input_sha256":
        return str(v)[:12]
    if column == "ticks":
        return str(int(v))
    if isinstance(v, float):
        return f"{v:.1f}" if column in ("log_evidence", "ess_mean") else f"{v:.2f}"
    return str(v).replace("|", "\\|")


def markdown_table(table: pd.DataFrame, columns: Sequence[str] | None = None) -> str:
    """A GitHub markdown table of ``table`` (columns with no value at all left out; numbers
    with 2 decimals, log evidence and ESS with 1; the input sha256 shortened to 12 digits)."""
    cols = [c for c in (columns or table.columns)
            if c in table.columns and table[c].notna().any()]
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for rec in table.to_dict("records"):
        lines.append("| " + " | ".join(_cell(rec[c], c) for c in cols) + " |")
    return "\n".join(lines) + "\n"
