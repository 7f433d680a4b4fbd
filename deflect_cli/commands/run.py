"""``deflect run CONFIG LOG -o OUT``: the filter on one recording, and its report."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from deflect_cli.commands.common import (
    common,
    config_log_out,
    guarded,
    progress_bar,
    report_losses,
    say,
    with_seed,
)


@click.command(short_help="Run the filter on one recording.")
@config_log_out
@common
@guarded
def run(config: Path, log: Path, out: Path, overrides: tuple[str, ...],
        calibration: Path | None, seed: int | None,
        force: bool, quiet: bool, debug: bool) -> None:
    """The filter on one recording: estimate.csv, summary.json, config.toml, plots/."""
    from deflect_cli import pipeline, report
    from deflect_cli.config import load_config

    cfg = load_config(config, with_seed(overrides, seed), calibration=calibration)
    with report.output_dir(out, force) as out_dir:
        try:
            with progress_bar("filtering", quiet) as bar:
                result = pipeline.run(cfg, log, progress=bar)
                report.write_run(result, out_dir)
        except KeyboardInterrupt:
            click.echo("deflect: interrupted before the report was written: nothing written "
                       f"to {out}", err=True)
            sys.exit(130)
    s = result.summary
    if result.interrupted:
        click.echo(f"deflect: interrupted after {s['ticks_done']} of {s['ticks']} ticks: the "
                   f"report in {out_dir} covers those (summary.json: \"interrupted\": true)",
                   err=True)
        sys.exit(130)
    say(quiet, f"{s['ticks']} ticks, log evidence {s['log_evidence']:.1f}, "
               f"mean ESS {s['ess_mean']:.0f}, {s['run_time_s']:.1f} s")
    for w in s["warnings"]:
        click.echo(f"deflect: warning: {w}", err=True)
    report_losses(s)
    say(quiet, f"report: {out_dir}")
