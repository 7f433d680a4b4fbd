"""``deflect sweep CONFIG LOG... -o OUT --grid KEY=V1,V2``: a hyperparameter grid (or random
draws) over recordings, in parallel, resumable."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import click

from deflect_cli.commands.common import common, existing_file, guarded, log_path, set_option
from deflect_cli.errors import DeflectError, UsageError


def _sweep_row(row: dict[str, Any], done: int, total: int) -> None:
    status = row.get("status", "ok")
    obj = row.get("objective")
    text = f"{obj:.4g}" if isinstance(obj, float) else str(row.get("error", ""))
    click.echo(f"[{done}/{total}] {status} {row.get('cell_key', '')}: {text}", err=True)


@click.command(short_help="Sweep hyperparameters over recordings, in parallel.")
@click.argument("config", type=existing_file)
@click.argument("logs", nargs=-1, required=True, type=log_path)
@click.option("-o", "--out", required=True, type=click.Path(path_type=Path),
              help="Output directory (reused to resume).")
@click.option("--grid", "grids", multiple=True, metavar="KEY=V1,V2,...",
              help="A swept key and its values; the grid is the product of all --grid.")
@click.option("--random", "random_n", type=click.IntRange(min=1), metavar="N",
              help="N random draws instead of the product: --grid KEY=LO,HI gives a range.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of --random draws.")
@click.option("--workers", type=click.IntRange(min=1), help="Local worker processes "
              "(default: the core count).")
@click.option("--scheduler", metavar="ADDRESS", help="Run on a Dask cluster (tcp://host:port).")
@set_option
@common
@guarded
def sweep(config: Path, logs: tuple[Path, ...], out: Path, grids: tuple[str, ...],
          random_n: int | None, seed: int, workers: int | None, scheduler: str | None,
          overrides: tuple[str, ...], quiet: bool, debug: bool) -> None:
    """A hyperparameter grid (or --random N) over recordings: sweep.csv, plots/.

    Rerunning the same command on the same OUT skips the cells already in sweep.csv.
    """
    from deflect_cli import pipeline, report  # noqa: F401 - pipeline.sweep is a submodule
    from deflect_cli.pipeline.sweep import sweep as run_sweep

    if not grids:
        raise UsageError("sweep: give at least one --grid KEY=V1,V2,...")
    try:
        result = run_sweep(config, [str(p) for p in logs], out, grids, list(overrides),
                           random_n=random_n, seed=seed, workers=workers, scheduler=scheduler,
                           on_row=None if quiet else _sweep_row)
    except KeyboardInterrupt as err:
        done = "; ".join(getattr(err, "__notes__", [])) or "finished cells are kept"
        click.echo(f"deflect: interrupted ({done}); the rows are in {out / 'sweep.csv'}: "
                   "rerun the same command to continue", err=True)
        sys.exit(130)
    report.write_sweep(result)
    t = result.table
    failed = t[t["status"] == "error"] if "status" in t.columns else t.iloc[:0]
    if len(t) and len(failed) == len(t):
        raise DeflectError(f"sweep: every cell failed, e.g. {failed['error'].iloc[0]} "
                           f"(rows in {result.csv})")
    if not quiet:
        click.echo(f"{len(t)} rows in {result.csv}; best objective "
                   f"{t['objective'].iloc[0]:.4g}" if len(t) else f"no rows in {result.csv}")
        if len(failed):
            click.echo(f"deflect: note: {len(failed)} cells failed (status 'error' in "
                       f"{result.csv.name}; rerun to retry them)", err=True)
