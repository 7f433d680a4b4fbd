"""``deflect sweep CONFIG LOG... -o OUT --grid KEY=V1,V2``: a hyperparameter grid (or random
draws) over recordings, in parallel, resumable; one sweep at a time per OUT (a lock)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import click

from deflect_cli.commands.common import (
    calibration_option,
    common,
    existing_file,
    guarded,
    log_path,
    set_option,
    window_option,
)
from deflect_cli.errors import DeflectError, UsageError


def _param_text(params: dict[str, Any]) -> str:
    from deflect_cli.sweep_engine import _toml_repr

    return " ".join(f"{k}={_toml_repr(v, quote=True)}" for k, v in params.items()) or "(none)"


def _sweep_start(csv: Path) -> Any:
    def start(skipped: int, todo: int) -> None:
        if skipped:
            click.echo(f"deflect: skipping {skipped} cell{'s' if skipped != 1 else ''} already "
                       f"in {csv} (ok); {todo} to compute", err=True)

    return start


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
@click.option("--force", is_flag=True, help="Discard OUT's earlier sweep (sweep.csv, "
              "sweep_cells.csv, its plots) and start anew, even over other keys.")
@calibration_option
@set_option
@window_option
@common
@guarded
def sweep(config: Path, logs: tuple[Path, ...], out: Path, grids: tuple[str, ...],
          random_n: int | None, seed: int, workers: int | None, scheduler: str | None,
          force: bool, calibration: Path | None, overrides: tuple[str, ...], quiet: bool,
          debug: bool) -> None:
    """A hyperparameter grid (or --random N) over recordings: sweep.csv (a row per cell and
    recording), sweep_cells.csv (a row per cell: its mean over the recordings), plots/.

    Rerunning the same command on the same OUT skips the cells already in sweep.csv; a grid
    over other keys than OUT's sweep needs --force. One sweep at a time on an OUT.
    """
    from deflect_cli import pipeline, report  # noqa: F401 - pipeline.sweep is a submodule
    from deflect_cli.pipeline.sweep import sweep as run_sweep

    if not grids:
        raise UsageError("sweep: give at least one --grid KEY=V1,V2,...")
    try:
        result = run_sweep(config, [str(p) for p in logs], out, grids, list(overrides),
                           random_n=random_n, seed=seed, workers=workers, scheduler=scheduler,
                           on_row=None if quiet else _sweep_row,
                           on_start=None if quiet else _sweep_start(out / "sweep.csv"),
                           force=force, finish=report.write_sweep, calibration=calibration)
    except KeyboardInterrupt as err:
        done = "; ".join(getattr(err, "__notes__", [])) or "finished cells are kept"
        click.echo(f"deflect: interrupted ({done}); the rows are in {out / 'sweep.csv'}: "
                   "rerun the same command to continue", err=True)
        sys.exit(130)
    t = result.table
    failed = result.failed
    if len(t) and len(failed) == len(t):
        raise DeflectError(f"sweep: every cell failed, e.g. {failed['error'].iloc[0]} "
                           f"(rows in {result.csv})")
    if not quiet:
        best = result.best
        n_logs = len(set(t["log"])) if len(t) else 0
        click.echo(f"{len(t)} rows in {result.csv} ({len(result.cells)} cells × {n_logs} "
                   f"recording{'s' if n_logs != 1 else ''}; per cell: sweep_cells.csv)")
        if best is not None:
            click.echo(f"best: {_param_text(best['params'])}: {result.objective_label} "
                       f"{best['objective']:.4g} (mean over {best['logs']} recording"
                       f"{'s' if best['logs'] != 1 else ''})")
        else:
            click.echo("best: no cell is ok on every recording (see sweep_cells.csv)")
        if len(failed):
            kinds = ", ".join(f"{n} {s}" for s, n in failed["status"].value_counts().items())
            click.echo(f"deflect: note: {len(failed)} cells not ok ({kinds}; the reason is in "
                       f"the 'error' column of {result.csv.name}; rerun to retry them)",
                       err=True)
