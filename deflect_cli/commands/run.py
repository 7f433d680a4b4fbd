"""``deflect run CONFIG LOG -o OUT``: the filter on one recording, and its report.

The report is written all or nothing (:func:`~deflect_cli.commands.common.write_report`): a
Ctrl-C while it is written leaves none of it, and the message says so.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import click

from deflect_cli.commands.common import (
    check_memory,
    common,
    computing_into,
    config_logs_out,
    guarded,
    out_folders,
    progress_bar,
    report_losses,
    say,
    with_seed,
    write_report,
)


@click.command(short_help="Run the filter on one or more recordings.")
@config_logs_out
@common
@guarded
def run(config: Path, logs: tuple[Path, ...], out: Path, overrides: tuple[str, ...],
        calibration: Path | None, seed: int | None,
        force: bool, quiet: bool, debug: bool) -> None:
    """The filter on each recording: estimate.csv, summary.json, config.toml, plots/ (in OUT,
    or OUT/NAME for each of several recordings)."""
    from deflect_cli.config import load_config

    cfg = load_config(config, with_seed(overrides, seed), calibration=calibration)
    check_memory(cfg)
    folders = out_folders(out, logs)
    for k, (log, folder) in enumerate(zip(logs, folders, strict=True)):
        if len(logs) > 1:
            say(quiet, f"[{k + 1}/{len(logs)}] {log}")
        _run_one(cfg, log, folder, force, quiet, done=folders[:k])


def _run_one(cfg: Any, log: Path, out: Path, force: bool, quiet: bool,
             done: list[Path]) -> None:
    """One recording into ``out``; ``done``: the folders of the recordings finished before
    (said when this one is interrupted)."""
    from deflect_cli import pipeline, report

    before = f"; complete before it: {', '.join(map(str, done))}" if done else ""
    # OUT is checked now and created only here; if anything below fails, the directories made
    # for it are removed again (report.output_dir), and the report is staged (all or nothing)
    with report.output_dir(out, force) as out_dir:
        with computing_into(out_dir, f"interrupted before the first tick: nothing written to "
                            f"{out}{before}", cfg.filter.particles) as stage, \
                progress_bar("filtering", quiet) as bar:
            result = pipeline.run(cfg, log, progress=bar, warm=report.run_modules(cfg))
        s = result.summary
        try:
            files = write_report(report.write_run, result, out_dir, stage)
        except KeyboardInterrupt:
            ticks = (f"{s['ticks_done']} of {s['ticks']} ticks" if result.interrupted
                     else f"all {s['ticks']} ticks")
            click.echo(f"deflect: interrupted while writing the report (the filter had "
                       f"finished {ticks}): nothing written to {out}{before}", err=True)
            sys.exit(130)
    if result.interrupted:
        click.echo(f"deflect: interrupted after {s['ticks_done']} of {s['ticks']} ticks: the "
                   f"report in {out_dir} covers those (summary.json: \"interrupted\": true; "
                   f"{len(files)} files){before}", err=True)
        sys.exit(130)
    say(quiet, f"{s['ticks']} ticks, log evidence {s['log_evidence']:.1f}, "
               f"mean ESS {s['ess_mean']:.0f}, {s['run_time_s']:.1f} s")
    for w in s["warnings"]:
        click.echo(f"deflect: warning: {w}", err=True)
    report_losses(s)
    say(quiet, f"report: {out_dir}")
