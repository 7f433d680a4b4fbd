"""Reports: what a command computed, written to its output directory.

Each command's result (:mod:`deflect_cli.pipeline`) is written by the writers listed for it
below, in order, each enabled by the config's ``[report]`` table (``report.plots``,
``report.mcap``, ``report.tum``; ``report.plot_format`` picks png, pdf or svg); a new output is
one writer function and one line. Every file is written whole (:func:`~.files.write_atomic`)
with the umask's mode. Before writing, :func:`write_run` and :func:`write_compare` create OUT and
remove what an earlier run or compare wrote there (:func:`~.files.begin`), so OUT holds one
report; :func:`~.files.output_dir` lets a command check OUT before computing and leave no empty
directory when it fails.

``report.mcap``, ``report.tum`` and ``report.plot_format`` are read with ``getattr`` and their
defaults (true, false, "png") until the config declares them.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from deflect_cli.config import ReportConfig
from deflect_cli.report.files import (
    begin,
    output_dir,
    prepare_out,
    write_atomic,
    write_csv,
)

if TYPE_CHECKING:  # the results' modules (pandas for sweep's) are imported by their commands
    from deflect_cli.pipeline.compare import CompareResult
    from deflect_cli.pipeline.run import RunResult
    from deflect_cli.pipeline.sweep import SweepResult

__all__ = ["COMPARE_WRITERS", "RUN_WRITERS", "output_dir", "plot_format", "prepare_out",
           "write_atomic", "write_compare", "write_run", "write_sweep"]

Enabled = Callable[[ReportConfig], bool]

#: estimate.csv's and the compare tables' float format: 12 significant digits (1e-12 rad at π)
FLOAT_FORMAT = "%.12g"


def _always(report: ReportConfig) -> bool:
    return True


def _plots(report: ReportConfig) -> bool:
    return bool(report.plots)


def _mcap(report: ReportConfig) -> bool:
    return bool(getattr(report, "mcap", True))


def _tum(report: ReportConfig) -> bool:
    return bool(getattr(report, "tum", False)) and bool(report.frames)


def plot_format(report: ReportConfig) -> str:
    """``report.plot_format``: png (default), pdf or svg."""
    return str(getattr(report, "plot_format", "png"))


# --------------------------------------------------------------------------- run


def run_estimate(result: RunResult, out: Path) -> list[Path]:
    path = out / "estimate.csv"
    write_csv(path, result.columns, FLOAT_FORMAT)
    return [path]


def run_summary(result: RunResult, out: Path) -> list[Path]:
    path = out / "summary.json"
    summary = dict(result.summary)
    source = result.config.source
    summary.setdefault("config_file", None if source is None else str(source))
    write_atomic(path, json.dumps(summary, indent=2))
    return [path]


def run_config(result: RunResult, out: Path) -> list[Path]:
    path = out / "config.toml"
    write_atomic(path, result.config.to_toml())
    return [path]


def run_mcap(result: RunResult, out: Path) -> list[Path]:
    from deflect_cli.report.recording import write_estimate_mcap

    return [write_estimate_mcap(out / "estimate.mcap", result.columns, result.inputs.robot,
                                result.config.report.frames)]


def run_tum(result: RunResult, out: Path) -> list[Path]:
    from deflect_cli.report.recording import write_tum

    return write_tum(out / "tum", result.columns, result.config.report.frames)


def run_plots(result: RunResult, out: Path) -> list[Path]:
    from deflect_cli.report.plots import plot_run

    inputs = result.inputs
    n = result.ticks  # the ticks done (all, or those before an interrupt)
    truth_joints = None if inputs.truth_joints is None else inputs.truth_joints[:n]
    truth_position = {f: p[:n] for f, p in inputs.truth_position.items()
                      if f in result.config.report.frames}
    return plot_run(result.estimate, inputs.robot.joints, result.config.report.frames,
                    out / "plots", truth_joints=truth_joints, truth_position=truth_position,
                    fmt=plot_format(result.config.report))


RUN_WRITERS: list[tuple[Enabled, Callable[[RunResult, Path], list[Path]]]] = [
    (_always, run_estimate),
    (_always, run_summary),
    (_always, run_config),
    (_mcap, run_mcap),
    (_tum, run_tum),
    (_plots, run_plots),
]


def run_modules(config: Any) -> tuple[str, ...]:
    """The modules :func:`write_run` will import for this config (the plots': matplotlib and
    pandas, ~1 s), for :func:`deflect_cli.pipeline.run` to import while the filter runs."""
    return ("deflect_cli.report.plots",) if _plots(config.report) else ()


def write_run(result: RunResult, out: Path) -> list[Path]:
    """``deflect run``'s report in ``out``: estimate.csv, summary.json, config.toml,
    estimate.mcap, tum/F.tum, plots/."""
    begin(out)
    files: list[Path] = []
    for enabled, writer in RUN_WRITERS:
        if enabled(result.config.report):
            files += writer(result, out)
    return files


# --------------------------------------------------------------------------- compare


def compare_metrics(result: CompareResult, out: Path) -> list[Path]:
    path = out / "metrics.csv"
    write_atomic(path, result.metrics.to_csv(index=False, float_format="%.6g"))
    return [path]


def compare_summary(result: CompareResult, out: Path) -> list[Path]:
    from deflect_cli.report.tables import compare_summary as summary

    path = out / "summary.json"
    write_atomic(path, json.dumps(summary(result), indent=2))
    return [path]


def compare_errors(result: CompareResult, out: Path) -> list[Path]:
    from deflect_cli.report.tables import errors_table

    path = out / "errors.csv"
    write_csv(path, errors_table(result), FLOAT_FORMAT)
    return [path]


def compare_estimates(result: CompareResult, out: Path) -> list[Path]:
    from deflect_cli.report.tables import method_estimates, method_filename

    folder = out / "estimates"
    folder.mkdir(exist_ok=True)
    paths = []
    for name, table in method_estimates(result).items():
        path = folder / method_filename(name)
        write_csv(path, table, FLOAT_FORMAT)
        paths.append(path)
    return paths


def compare_plots(result: CompareResult, out: Path) -> list[Path]:
    from deflect_cli.angles import wrap
    from deflect_cli.report.plots import plot_compare

    inputs = result.inputs
    stamps = inputs.table.stamp_ns
    t = (stamps - stamps[0]) * 1e-9
    frame, errors = result.position_errors()
    return plot_compare(t, errors, {mr.name: wrap(mr.theta) for mr in result.methods},
                        inputs.robot.joints, inputs.truth_joints, out / "plots",
                        frame=frame or "end effector", fmt=plot_format(result.config.report))


COMPARE_WRITERS: list[tuple[Enabled, Callable[[CompareResult, Path], list[Path]]]] = [
    (_always, compare_metrics),
    (_always, compare_summary),
    (_always, compare_errors),
    (_always, compare_estimates),
    (_plots, compare_plots),
]


def write_compare(result: CompareResult, out: Path) -> list[Path]:
    """``deflect compare``'s report in ``out``: metrics.csv, summary.json, errors.csv,
    estimates/METHOD.csv, plots/."""
    begin(out)
    files: list[Path] = []
    for enabled, writer in COMPARE_WRITERS:
        if enabled(result.config.report):
            files += writer(result, out)
    return files


# --------------------------------------------------------------------------- sweep


def write_sweep(result: SweepResult) -> list[Path]:
    """``deflect sweep``'s per-cell table ``sweep_cells.csv`` and plots (sweep.csv is the
    engine's own, written as cells finish)."""
    files = [result.csv]
    cells_csv = result.out / "sweep_cells.csv"
    write_atomic(cells_csv, result.cells.to_csv(index=False))
    files.append(cells_csv)
    ok = result.cells_ok
    if result.plots and len(ok):
        from deflect_cli.report.plots import plot_sweep

        files += plot_sweep(ok, result.keys, result.objective_label, result.out / "plots",
                            fmt=result.plot_format)
    return files
