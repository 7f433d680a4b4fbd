"""``deflect sweep`` as library functions: what one cell evaluates (the objective), and the
sweep over cells × recordings on the generic engine (:mod:`deflect_cli.sweep_engine`, which
keeps ``sweep.csv`` as its state, under a lock on OUT). Nothing here prints; ``sweep_cells.csv``
(one row per parameter cell, its mean over the recordings) and the plots are the report's,
written by the ``finish`` callback while the lock is still held."""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from deflect_cli.errors import UsageError
from deflect_cli.pipeline.compare import MethodResult, score
from deflect_cli.pipeline.inputs import prepare
from deflect_cli.pipeline.run import run_filter


def evaluate_cell(config_path: str, base_overrides: Sequence[str],
                  params: Sequence[tuple[str, Any]], log: str,
                  calibration: str | None = None) -> dict[str, Any]:
    """One sweep cell: the filter with ``params`` on ``log``; the objective is the mean
    position error (mm) over the truth frames when the recording has truth, else −log evidence.
    A module-level function so that worker processes and Dask can run it."""
    from deflect_cli.config import load_config

    t0 = time.perf_counter()
    cfg = load_config(config_path, base_overrides, calibration=calibration)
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
    if not math.isfinite(row["objective"]):  # the engine marks the cell failed, with this
        row["reason"] = (
            "no truth position within max_age of any tick (do the truth stamps overlap the "
            "ticks?)" if has_truth else f"log evidence is {res.log_evidence}")
    row["run_time_s"] = round(time.perf_counter() - t0, 3)
    return row


def sweep_evaluate(config_path: str, base_overrides: Sequence[str], cell: Any,
                   calibration: str | None = None) -> dict[str, Any]:
    """The sweep engine's ``evaluate(cell)``: picklable through functools.partial."""
    return evaluate_cell(config_path, base_overrides, list(cell.params), cell.log,
                         calibration)


#: sweep's own files in OUT, removed by ``--force`` (with plots/sweep_*.{png,pdf,svg})
SWEEP_FILES = ("sweep.csv", "sweep_cells.csv")


@dataclass
class SweepResult:
    """The sweep's table (every cell × recording of ``csv``, sorted by the objective), its
    per-cell table (:func:`~deflect_cli.sweep_engine.cell_table`) and its grid."""

    out: Path
    csv: Path
    table: pd.DataFrame
    keys: list[str]  # the swept keys
    objective_label: str
    plots: bool  # the config's report.plots
    cells: pd.DataFrame = field(default_factory=pd.DataFrame)
    skipped: int = 0  # cells already ok in sweep.csv, not recomputed
    computed: int = 0  # cells evaluated by this sweep
    plot_format: str = "png"

    @property
    def ok(self) -> pd.DataFrame:
        t = self.table
        return t[t["status"] == "ok"] if "status" in t.columns else t

    @property
    def failed(self) -> pd.DataFrame:
        """Rows that are not ok (status "error": it raised; "failed": no finite objective)."""
        t = self.table
        return t[t["status"] != "ok"] if "status" in t.columns else t.iloc[:0]

    @property
    def cells_ok(self) -> pd.DataFrame:
        """Parameter cells with at least one ok recording (those the plots show)."""
        c = self.cells
        return c[c["status"] != "failed"] if "status" in c.columns else c

    @property
    def best(self) -> dict[str, Any] | None:
        """The winning cell: its parameters (as the config takes them), mean objective and
        number of recordings; None when no cell is ok on every recording."""
        c = self.cells
        if not len(c) or c["status"].iloc[0] != "ok":
            return None
        row = c.iloc[0]
        return {"params": {k: _plain(row[k]) for k in self.keys},
                "objective": float(row["objective"]), "logs": int(row["logs"])}


def _plain(v: Any) -> Any:
    item = getattr(v, "item", None)
    return item() if callable(item) else v


def _clear(out_dir: Path) -> None:
    """``--force``: remove the sweep's own files (not the user's, not run/compare outputs)."""
    for name in SWEEP_FILES:
        (out_dir / name).unlink(missing_ok=True)
    plots = out_dir / "plots"
    if plots.is_dir():
        for p in plots.glob("sweep_*"):
            if p.suffix in (".png", ".pdf", ".svg") and p.is_file():
                p.unlink()


def _check_evidence_objective(cfg: Any, grid: Sequence[tuple[str, list[Any]]],
                              logs: Sequence[str]) -> None:
    """Ranking by log evidence (recordings without truth) cannot compare values of the
    encoders' κw in the absolute state, where the encoders' term is an observation: its own
    normaliser rewards a narrow κw for its own sake. (In the offset state κw is the deflection
    prior and the evidence is the sensors' alone: fine.)"""
    keys = {k for k, _ in grid}
    if "reference.kappa" not in keys:
        return
    states = {cfg.with_overrides([(k, v)]).filter.state for k, vals in grid if k == "filter.state"
              for v in vals} or {cfg.filter.state}
    if "absolute" not in states:
        return
    from deflect_cli.pipeline.inputs import GROUND_TRUTH_JOINTS

    has_truth = any(m.role == "truth" for m in cfg.marker)
    if not has_truth:
        from deflect_cli.io.topics import list_topics

        has_truth = all(any(t.topic == GROUND_TRUTH_JOINTS for t in list_topics(log)[1])
                        for log in logs)
    if not has_truth:
        raise UsageError(
            "--grid reference.kappa: in the absolute state the log evidence includes the "
            "encoders' own term and rewards a narrower κw whatever the error; rank κw on a "
            "recording with truth, or sweep the offset state (filter.state=offset)")


def sweep(config_path: str | Path, logs: Sequence[str], out: str | Path, grids: Sequence[str],
          base_overrides: Sequence[str], *, random_n: int | None = None, seed: int = 0,
          workers: int | None = None, scheduler: str | None = None,
          on_row: Callable[[dict[str, Any], int, int], None] | None = None,
          on_start: Callable[[int, int], None] | None = None, force: bool = False,
          finish: Callable[[SweepResult], Any] | None = None,
          calibration: str | Path | None = None) -> SweepResult:
    """Every cell validated first, then evaluated in parallel, resumably, into OUT/sweep.csv,
    under OUT's sweep lock (a second sweep on OUT is refused). ``on_start(skipped, todo)``
    before the work; ``on_row(row, done, todo)`` per finished cell; ``finish(result)`` (the
    report's writer) still under the lock. ``force``: OUT's earlier sweep is discarded
    (sweep.csv, sweep_cells.csv, plots/sweep_*), else a sweep over other keys is refused."""
    from deflect_cli.config import load_config
    from deflect_cli.io.sources import detect_format
    from deflect_cli.sweep_engine import (
        cell_table,
        grid_cells,
        lock_dir,
        parse_grid,
        random_cells,
        run_sweep,
    )

    cal = None if calibration is None else str(Path(calibration).resolve())
    cfg = load_config(config_path, base_overrides, calibration=cal)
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
    csv = out_dir / "sweep.csv"
    keys = [k for k, _ in grid]
    counter = {"done": 0, "todo": len(cells), "skipped": 0}

    def start_cb(skipped: int, todo: int) -> None:
        counter.update(skipped=skipped, todo=todo)
        if on_start is not None:
            on_start(skipped, todo)

    def row_cb(row: dict[str, Any]) -> None:
        counter["done"] += 1
        if on_row is not None:
            on_row(row, counter["done"], counter["todo"])

    _check_evidence_objective(cfg, grid, logs)
    evaluate = functools.partial(sweep_evaluate, str(Path(config_path).resolve()),
                                 list(base_overrides), calibration=cal)
    with lock_dir(out_dir):
        if force:
            _clear(out_dir)
        table = run_sweep(cells, evaluate, csv, workers=workers, scheduler=scheduler,
                          on_row=row_cb, on_start=start_cb)
        kinds = table.get("objective_kind")
        label = str(kinds.dropna().iloc[0]) if kinds is not None and kinds.notna().any() \
            else "objective"
        label = {"position_mean_mm": "mean truth position error (mm)",
                 "-log_evidence": "−log evidence"}.get(label, label)
        result = SweepResult(out_dir, csv, table, keys, label, cfg.report.plots,
                             cells=cell_table(csv, keys), skipped=counter["skipped"],
                             computed=counter["done"],
                             plot_format=str(getattr(cfg.report, "plot_format", "png")))
        if finish is not None:
            finish(result)
    return result
