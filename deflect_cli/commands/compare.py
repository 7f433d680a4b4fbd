"""``deflect compare CONFIG LOG -o OUT``: naive FK, direct fusion and filter variants against
the recording's truth."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from deflect_cli.commands.common import common, config_log_out, guarded, progress_bar, with_seed


@click.command(short_help="Score naive FK, direct fusion and the filter against truth.")
@config_log_out
@common
@guarded
def compare(config: Path, log: Path, out: Path, overrides: tuple[str, ...],
        calibration: Path | None, seed: int | None,
            force: bool, quiet: bool, debug: bool) -> None:
    """Naive FK, direct fusion and filter variants against the truth: metrics.csv, plots/."""
    from deflect_cli import pipeline, report
    from deflect_cli.config import load_config

    cfg = load_config(config, with_seed(overrides, seed), calibration=calibration)
    with report.output_dir(out, force) as out_dir:
        try:
            with progress_bar("filtering", quiet) as bar:
                result = pipeline.compare(cfg, log, progress=bar)
                report.write_compare(result, out_dir)
        except KeyboardInterrupt:
            click.echo(f"deflect: interrupted before metrics were written to {out}", err=True)
            sys.exit(130)
    if not quiet:
        m = result.metrics
        cols = [c for c in ("method", "frame", "position_mean_mm", "position_p95_mm",
                            "orientation_mean_deg") if c in m.columns]
        click.echo(m[cols].to_string(index=False, float_format=lambda v: f"{v:.2f}"))
        click.echo(f"report: {out_dir}")
