"""What the commands share: error mapping to exit codes, common options, progress, notes.

Exit status: 0 success, 2 usage or config error, 1 any other failure, 130 interrupted.
Errors print one line (no traceback unless ``--debug``).
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

import click

from deflect_cli.errors import DeflectError, UsageError

F = TypeVar("F", bound=Callable[..., Any])


def fail(message: str, code: int) -> None:
    click.echo(f"deflect: error: {message}", err=True)
    sys.exit(code)


def guarded(fn: F) -> F:
    """Map the package's errors to one line and an exit status."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        debug = bool(kwargs.get("debug"))  # per invocation: no state kept between calls
        try:
            return fn(*args, **kwargs)
        except UsageError as err:
            if debug:
                raise
            fail(str(err), 2)
        except DeflectError as err:
            if debug:
                raise
            fail(str(err), 1)
        except KeyboardInterrupt:
            if debug:
                raise
            click.echo("deflect: interrupted", err=True)
            sys.exit(130)
        except click.exceptions.Exit:
            raise
        except click.ClickException:
            raise
        except Exception as err:  # noqa: BLE001 - the last line of defence, one line
            if debug:
                raise
            fail(f"internal error: {type(err).__name__}: {err} (rerun with --debug)", 1)

    return wrapper  # type: ignore[return-value]


def common(fn: F) -> F:
    fn = click.option("--debug", is_flag=True, help="Show tracebacks.")(fn)
    fn = click.option("--quiet", "-q", is_flag=True, help="No progress or summary output.")(fn)
    return fn


def set_option(fn: F) -> F:
    return click.option(
        "--set", "overrides", multiple=True, metavar="KEY=VALUE",
        help="Override a config key (dotted, e.g. filter.particles=512 or "
             "imu.link2.bingham=[-800,-800,-800,0]); repeatable.",
    )(fn)


existing_file = click.Path(exists=True, dir_okay=False, path_type=Path)
log_path = click.Path(path_type=Path)


def calibration_option(fn: F) -> F:
    return click.option(
        "--calibration", type=existing_file, metavar="FILE",
        help="Overlay a calibration fragment (deflect calibrate's calibration.toml) on the "
             "config; --set still wins.",
    )(fn)


def config_log_out(fn: F) -> F:
    """CONFIG LOG -o OUT, --set, --seed, --force, --calibration: what run and compare share."""
    fn = click.option("--force", is_flag=True, help="Overwrite a non-empty output directory.")(fn)
    fn = click.option("--seed", type=int, help="Filter seed (filter.seed).")(fn)
    fn = calibration_option(fn)
    fn = set_option(fn)
    fn = click.option("-o", "--out", required=True, type=click.Path(path_type=Path),
                      help="Output directory.")(fn)
    fn = click.argument("log", type=log_path)(fn)
    return click.argument("config", type=existing_file)(fn)


def with_seed(overrides: tuple[str, ...], seed: int | None) -> list[str]:
    """The --set overrides plus --seed as filter.seed."""
    out = list(overrides)
    if seed is not None:
        out.append(f"filter.seed={seed}")
    return out


@contextmanager
def progress_bar(label: str, quiet: bool) -> Iterator[Callable[[int, int], None] | None]:
    """A progress bar on stderr when it is a terminal; silent otherwise or with --quiet."""
    if quiet or not sys.stderr.isatty():
        yield None
        return
    state: dict[str, Any] = {}

    def update(done: int, total: int) -> None:
        bar = state.get("bar")
        # a new bar for each filter run (compare runs several): the count starts again
        if bar is None or state.get("total") != total or done < state.get("done", 0):
            if bar is not None:
                bar.render_finish()
            bar = click.progressbar(length=total, label=label, file=sys.stderr)
            bar.__enter__()
            state.update(bar=bar, total=total, done=0)
        bar.update(done - state["done"])
        state["done"] = done

    try:
        yield update
    finally:
        if state.get("bar") is not None:
            state["bar"].render_finish()


def report_losses(summary: dict[str, Any]) -> None:
    """Never silently wrong: dropped samples and collapsed steps are said, not only logged."""
    for name, c in summary["streams"].items():
        dropped = c.get("dropped") or {}
        if dropped:
            why = ", ".join(f"{k}: {v}" for k, v in sorted(dropped.items()))
            click.echo(f"deflect: note: {name}: {sum(dropped.values())} of {c.get('read', '?')} "
                       f"samples dropped ({why})", err=True)
    if summary["collapsed_steps"]:
        click.echo(f"deflect: note: {summary['collapsed_steps']} steps with no usable "
                   "likelihood (weights kept)", err=True)
    terms = {k: v for k, v in summary["dropped_terms"].items() if v}
    if terms:
        click.echo(f"deflect: note: likelihood terms dropped at some steps: {terms}", err=True)


def say(quiet: bool, text: str) -> None:
    if not quiet:
        click.echo(text)
