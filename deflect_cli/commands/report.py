"""``deflect report DIR... [-o FILE]``: run and compare outputs gathered into one table."""

from __future__ import annotations

from pathlib import Path

import click

from deflect_cli.commands.common import common, guarded


@click.command(short_help="Gather run and compare outputs into one table.")
@click.argument("dirs", nargs=-1, required=True,
                type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("-o", "--out", type=click.Path(dir_okay=False, path_type=Path),
              help="Also write the table as CSV to this file.")
@common
@guarded
def report(dirs: tuple[Path, ...], out: Path | None, quiet: bool, debug: bool) -> None:
    """One row per run, and per compare method: its key figures, config and input sha256.

    Prints a markdown table; with -o, writes the full table (every column, full sha256) as CSV.
    """
    from deflect_cli.pipeline.gather import gather, markdown_table
    from deflect_cli.report.files import write_atomic

    table = gather(dirs)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(out, table.to_csv(index=False, float_format="%.6g"))
    if not quiet:
        click.echo(markdown_table(table), nl=False)
        if out is not None:
            click.echo(f"table: {out}", err=True)
