"""``deflect compare CONFIG LOG -o OUT``: naive FK, direct fusion and filter variants against
the recording's truth. The report is written all or nothing, as ``run``'s."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import click

from deflect_cli.commands.common import (
    check_memory,
    common,
    computing_into,
    config_log_out,
    filters_at_once,
    guarded,
    progress_bar,
    with_seed,
    write_report,
)


def _largest_particles(cfg: Any) -> int:
    """The largest filter.particles of the config and its variants."""
    n = int(cfg.filter.particles)
    for v in getattr(cfg, "variant", ()) or ():
        value = dict(v.set).get("filter.particles")
        if isinstance(value, int) and not isinstance(value, bool):
            n = max(n, value)
    return n


@click.command(short_help="Score naive FK, direct fusion and the filter against truth.")
@config_log_out
@click.option("--ablate", is_flag=True,
              help="Also run the filter without each fused sensor in turn (methods "
                   "without_NAME): which sensor helped.")
@common
@guarded
def compare(config: Path, log: Path, out: Path, ablate: bool, overrides: tuple[str, ...],
            calibration: Path | None, seed: int | None,
            force: bool, quiet: bool, debug: bool) -> None:
    """Naive FK, direct fusion and filter variants against the truth: metrics.csv, plots/."""
    from deflect_cli import pipeline, report
    from deflect_cli.config import load_config

    cfg = load_config(config, with_seed(overrides, seed), calibration=calibration)
    check_memory(cfg, _largest_particles(cfg))
    # OUT created only here, removed again if empty when this fails; the report staged
    with report.output_dir(out, force) as out_dir:
        with computing_into(out_dir, f"interrupted before the metrics were computed: nothing "
                            f"written to {out}", _largest_particles(cfg)) as stage, \
                progress_bar("filtering", quiet) as bar:
            result = pipeline.compare(cfg, log, progress=bar, ablate=ablate,
                                      workers=filters_at_once(cfg, _largest_particles(cfg)))
        try:
            write_report(report.write_compare, result, out_dir, stage)
        except KeyboardInterrupt:
            click.echo(f"deflect: interrupted while writing the report (the metrics were "
                       f"computed): nothing written to {out}", err=True)
            sys.exit(130)
    if not quiet:
        m = result.metrics
        cols = [c for c in ("method", "frame", "position_mean_mm", "position_p95_mm",
                            "orientation_mean_deg") if c in m.columns]
        click.echo(m[cols].to_string(index=False, float_format=lambda v: f"{v:.2f}"))
        click.echo(f"{len(result.methods)} methods, {result.run_time_s:.1f} s")
        click.echo(f"report: {out_dir}")
    for note in result.notes:
        click.echo(f"deflect: {note}", err=True)
