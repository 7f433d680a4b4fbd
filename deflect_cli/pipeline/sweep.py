"""``deflect sweep`` as library functions: what one cell evaluates (the objective), and the
sweep over cells × recordings on the generic engine (:mod:`deflect_cli.sweep_engine`, which
keeps ``sweep.csv`` as its state). Nothing here prints; plots are the report's."""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from deflect_cli.errors import UsageError
from deflect_cli.pipeline.compare import MethodResult, score
from deflect_cli.pipeline.inputs import prepare
from deflect_cli.pipeline.run import run_filter


def evaluate_cell(config_path: str, base_overrides: Sequence[str],
                  params: Sequence[tuple[str, Any]], log: str) -> dict[str, Any]:
    """One sweep cell: the filter with ``params`` on ``log``; the objective is the mean
    position error (mm) over the truth frames when the recording has truth, else −log evidence.
    A module-level function so that worker processes and Dask can run it."""
    from deflect_cli.config import load_config

    t0 = time.perf_counter()
    cfg = load_config(config_path, base_overrides)
    cfg = cfg.with_overrides(list(params))
    inputs = prepare(cfg, log, truth=True)
    res = run_filter(cfg, inputs)
    metrics = score(inputs, [MethodResult("filter", res.mean, res.log_evidence)])
    row: dict[str, Any] = {"log_evidence": res.log_evidence}
    has_truth = "position_mean_mm" in metrics.columns
    if has_truth:
        row["position_mean_mm"] = float(metrics["position_mean_mm"].mean())
        row["position_p95_mm"] = float(metrics["position_p95_mm"].mean())
    for c in metrics.columns:
        if c.endswith("_rms_deg"):
            row[c] = float(metrics[c].iloc[0])
    row["objective"] = row["position_mean_mm"] if has_truth else -res.log_evidence
    row["objective_kind"] = "position_mean_mm" if has_truth else "-log_evidence"
    row["run_time_s"] = round(time.perf_counter() - t0, 3)
    return row


def sweep_evaluate(config_path: str, base_overrides: Sequence[str], cell: Any) -> dict[str, Any]:
    """The sweep engine's ``evaluate(cell)``: picklable through functools.partial."""
    return evaluate_cell(config_path, base_overrides, list(cell.params), cell.log)


@dataclass
class SweepResult:
    """The sweep's table (every cell of ``csv``, sorted by the objective) and its grid."""

    out: Path
    csv: Path
    table: pd.DataFrame
    keys: list[str]  # the swept keys
    objective_label: str
    plots: bool  # the config's report.plots

    @property
    def ok(self) -> pd.DataFrame:
        t = self.table
        return t[t["status"] == "ok"] if "status" in t.columns else t


def sweep(config_path: str | Path, logs: Sequence[str], out: str | Path, grids: Sequence[str],
          base_overrides: Sequence[str], *, random_n: int | None = None, seed: int = 0,
          workers: int | None = None, scheduler: str | None = None,
          on_row: Callable[[dict[str, Any], int, int], None] | None = None) -> SweepResult:
    """Every cell validated first, then evaluated in parallel, resumably, into OUT/sweep.csv."""
    from deflect_cli.config import load_config
    from deflect_cli.io.sources import detect_format
    from deflect_cli.sweep_engine import (
        completed_keys,
        grid_cells,
        parse_grid,
        random_cells,
        run_sweep,
    )

    cfg = load_config(config_path, base_overrides)
    grid = parse_grid(grids)
    for log in logs:
        detect_format(log)
    cells = (random_cells(grid, random_n, seed, logs) if random_n is not None
             else grid_cells(grid, logs))
    checked: set[str] = set()
    for c in cells:  # a bad key or value fails now, before any work, with exit status 2
        k = c.key.split("|", 1)[0]
        if k not in checked:
            cfg.with_overrides(list(c.params))
            checked.add(k)
    out_dir = Path(out)
    if out_dir.exists() and not out_dir.is_dir():
        raise UsageError(f"-o {out_dir}: exists and is not a directory")
    out_dir.mkdir(parents=True, exist_ok=True)
    csv = out_dir / "sweep.csv"
    todo = len(cells) - len(completed_keys(csv) & {c.key for c in cells}) if csv.exists() \
        else len(cells)
    counter = {"done": 0}

    def row_cb(row: dict[str, Any]) -> None:
        counter["done"] += 1
        if on_row is not None:
            on_row(row, counter["done"], todo)

    evaluate = functools.partial(sweep_evaluate, str(Path(config_path).resolve()),
                                 list(base_overrides))
    table = run_sweep(cells, evaluate, csv, workers=workers, scheduler=scheduler, on_row=row_cb)
    kinds = table.get("objective_kind")
    label = str(kinds.dropna().iloc[0]) if kinds is not None and kinds.notna().any() \
        else "objective"
    label = {"position_mean_mm": "mean truth position error (mm)",
             "-log_evidence": "−log evidence"}.get(label, label)
    return SweepResult(out_dir, csv, table, [k for k, _ in grid], label, cfg.report.plots)
