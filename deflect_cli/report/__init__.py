"""Reports: what a command computed, written to its output directory.

Each command's result (:mod:`deflect_cli.pipeline`) is written by the writers listed for it
below, in order, each enabled by the config's ``[report]`` table (``report.plots``, ...);
a new output (a recording of the estimate, a trajectory file) is one writer function and one
line. Every file is written whole (:func:`~.files.write_atomic`).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

from deflect_cli.config import ReportConfig
from deflect_cli.pipeline.compare import CompareResult
from deflect_cli.pipeline.run import RunResult
from deflect_cli.pipeline.sweep import SweepResult
from deflect_cli.report.files import prepare_out, write_atomic

__all__ = ["COMPARE_WRITERS", "RUN_WRITERS", "prepare_out", "write_atomic", "write_compare",
           "write_run", "write_sweep"]

Enabled = Callable[[ReportConfig], bool]


def _always(report: ReportConfig) -> bool:
    return True


def _plots(report: ReportConfig) -> bool:
    return report.plots


# --------------------------------------------------------------------------- run


def run_estimate(result: RunResult, out: Path) -> list[Path]:
    path = out / "estimate.csv"
    write_atomic(path, result.estimate.to_csv(index=False, float_format="%.9g"))
    return [path]


def run_summary(result: RunResult, out: Path) -> list[Path]:
    path = out / "summary.json"
    write_atomic(path, json.dumps(result.summary, indent=2))
    return [path]


def run_config(result: RunResult, out: Path) -> list[Path]:
    path = out / "config.toml"
    write_atomic(path, result.config.to_toml())
    return [path]


def run_plots(result: RunResult, out: Path) -> list[Path]:
    from deflect_cli.report.plots import plot_run

    return plot_run(result.estimate, result.inputs.robot.joints, result.config.report.frames,
                    out / "plots")


RUN_WRITERS: list[tuple[Enabled, Callable[[RunResult, Path], list[Path]]]] = [
    (_always, run_estimate),
    (_always, run_summary),
    (_always, run_config),
    (_plots, run_plots),
]


def write_run(result: RunResult, out: Path) -> list[Path]:
    """``deflect run``'s report in ``out``: estimate.csv, summary.json, config.toml, plots/."""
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


def compare_plots(result: CompareResult, out: Path) -> list[Path]:
    from deflect_cli.angles import wrap
    from deflect_cli.report.plots import plot_compare

    inputs = result.inputs
    stamps = inputs.table.stamp_ns
    t = (stamps - stamps[0]) * 1e-9
    frame, errors = result.position_errors()
    return plot_compare(t, errors, {mr.name: wrap(mr.theta) for mr in result.methods},
                        inputs.robot.joints, inputs.truth_joints, out / "plots",
                        frame=frame or "end effector")


COMPARE_WRITERS: list[tuple[Enabled, Callable[[CompareResult, Path], list[Path]]]] = [
    (_always, compare_metrics),
    (_plots, compare_plots),
]


def write_compare(result: CompareResult, out: Path) -> list[Path]:
    """``deflect compare``'s report in ``out``: metrics.csv, plots/."""
    files: list[Path] = []
    for enabled, writer in COMPARE_WRITERS:
        if enabled(result.config.report):
            files += writer(result, out)
    return files


# --------------------------------------------------------------------------- sweep


def write_sweep(result: SweepResult) -> list[Path]:
    """``deflect sweep``'s plots (sweep.csv is the engine's own, written as cells finish)."""
    files = [result.csv]
    if result.plots and len(result.table):
        from deflect_cli.report.plots import plot_sweep

        files += plot_sweep(result.ok, result.keys, result.objective_label,
                            result.out / "plots")
    return files


