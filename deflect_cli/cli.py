"""The ``deflect`` command line: parse, call one pipeline function, print.

Exit status: 0 success, 2 usage or config error, 1 any other failure, 130 interrupted.
Errors print one line (no traceback unless ``--debug``).
"""

from __future__ import annotations

import functools
import os
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

import click

from deflect_cli import __version__
from deflect_cli.errors import DeflectError, UsageError

F = TypeVar("F", bound=Callable[..., Any])


def _fail(message: str, code: int) -> None:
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
            _fail(str(err), 2)
        except DeflectError as err:
            if debug:
                raise
            _fail(str(err), 1)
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
            _fail(f"internal error: {type(err).__name__}: {err} (rerun with --debug)", 1)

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


def _overrides(overrides: tuple[str, ...], seed: int | None) -> list[str]:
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


def _report_losses(summary: dict[str, Any]) -> None:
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


def _say(quiet: bool, text: str) -> None:
    if not quiet:
        click.echo(text)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="deflect")
def main() -> None:
    """Estimate a robot's effective joint angles from encoders, IMUs and markers."""
    os.environ.setdefault("MPLBACKEND", "Agg")


existing_file = click.Path(exists=True, dir_okay=False, path_type=Path)
log_path = click.Path(path_type=Path)


def config_log_out(fn: F) -> F:
    """CONFIG LOG -o OUT, --set, --seed, --force: what run and compare share."""
    fn = click.option("--force", is_flag=True, help="Overwrite a non-empty output directory.")(fn)
    fn = click.option("--seed", type=int, help="Filter seed (filter.seed).")(fn)
    fn = set_option(fn)
    fn = click.option("-o", "--out", required=True, type=click.Path(path_type=Path),
                      help="Output directory.")(fn)
    fn = click.argument("log", type=log_path)(fn)
    return click.argument("config", type=existing_file)(fn)


@main.command(short_help="Run the filter on one recording.")
@config_log_out
@common
@guarded
def run(config: Path, log: Path, out: Path, overrides: tuple[str, ...], seed: int | None,
        force: bool, quiet: bool, debug: bool) -> None:
    """The filter on one recording: estimate.csv, summary.json, config.toml, plots/."""
    from deflect_cli import pipeline
    from deflect_cli.config import load_config

    cfg = load_config(config, _overrides(overrides, seed))
    try:
        with progress_bar("filtering", quiet) as bar:
            outcome = pipeline.run(cfg, log, out, force=force, progress=bar)
    except KeyboardInterrupt:
        click.echo("deflect: interrupted before the report was written: nothing written to "
                   f"{out}", err=True)
        sys.exit(130)
    s = outcome.summary
    if outcome.interrupted:
        click.echo(f"deflect: interrupted after {s['ticks_done']} of {s['ticks']} ticks: the "
                   f"report in {outcome.out} covers those (summary.json: \"interrupted\": true)",
                   err=True)
        sys.exit(130)
    _say(quiet, f"{s['ticks']} ticks, log evidence {s['log_evidence']:.1f}, "
                f"mean ESS {s['ess_mean']:.0f}, {s['run_time_s']:.1f} s")
    for w in s["warnings"]:
        click.echo(f"deflect: warning: {w}", err=True)
    _report_losses(s)
    _say(quiet, f"report: {outcome.out}")


@main.command(short_help="Score naive FK, direct fusion and the filter against truth.")
@config_log_out
@common
@guarded
def compare(config: Path, log: Path, out: Path, overrides: tuple[str, ...], seed: int | None,
            force: bool, quiet: bool, debug: bool) -> None:
    """Naive FK, direct fusion and filter variants against the truth: metrics.csv, plots/."""
    from deflect_cli import pipeline
    from deflect_cli.config import load_config

    cfg = load_config(config, _overrides(overrides, seed))
    try:
        with progress_bar("filtering", quiet) as bar:
            outcome = pipeline.compare(cfg, log, out, force=force, progress=bar)
    except KeyboardInterrupt:
        click.echo(f"deflect: interrupted before metrics were written to {out}", err=True)
        sys.exit(130)
    if not quiet:
        m = outcome.metrics
        cols = [c for c in ("method", "frame", "position_mean_mm", "position_p95_mm",
                            "orientation_mean_deg") if c in m.columns]
        click.echo(m[cols].to_string(index=False, float_format=lambda v: f"{v:.2f}"))
        click.echo(f"report: {outcome.out}")


@main.command(short_help="Sweep hyperparameters over recordings, in parallel.")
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
    from deflect_cli import pipeline

    if not grids:
        raise UsageError("sweep: give at least one --grid KEY=V1,V2,...")
    try:
        outcome = pipeline.sweep(config, [str(p) for p in logs], out, grids, list(overrides),
                                 random_n=random_n, seed=seed, workers=workers,
                                 scheduler=scheduler, on_row=None if quiet else _sweep_row)
    except KeyboardInterrupt as err:
        done = "; ".join(getattr(err, "__notes__", [])) or "finished cells are kept"
        click.echo(f"deflect: interrupted ({done}); the rows are in {out / 'sweep.csv'}: "
                   "rerun the same command to continue", err=True)
        sys.exit(130)
    t = outcome.table
    failed = t[t["status"] == "error"] if "status" in t.columns else t.iloc[:0]
    if len(t) and len(failed) == len(t):
        raise DeflectError(f"sweep: every cell failed, e.g. {failed['error'].iloc[0]} "
                           f"(rows in {outcome.csv})")
    if not quiet:
        click.echo(f"{len(t)} rows in {outcome.csv}; best objective "
                   f"{t['objective'].iloc[0]:.4g}" if len(t) else f"no rows in {outcome.csv}")
        if len(failed):
            click.echo(f"deflect: note: {len(failed)} cells failed (status 'error' in "
                       f"{outcome.csv.name}; rerun to retry them)", err=True)


def _sweep_row(row: dict[str, Any], done: int, total: int) -> None:
    status = row.get("status", "ok")
    obj = row.get("objective")
    text = f"{obj:.4g}" if isinstance(obj, float) else str(row.get("error", ""))
    click.echo(f"[{done}/{total}] {status} {row.get('cell_key', '')}: {text}", err=True)


@main.command(short_help="Write a recording of a deflected robot with known truth.")
@click.argument("config", type=existing_file)
@click.option("-o", "--out", required=True, type=click.Path(path_type=Path),
              help="Recording to write: .bag (ROS1), .mcap (MCAP), a directory (ROS2 bag).")
@click.option("--duration", type=click.FloatRange(min=0.1), help="Seconds (simulate.duration_s).")
@click.option("--seed", type=int, help="Noise seed (default: filter.seed).")
@click.option("--gain", type=float, help="k in θeff = θref + k·g(θref) (simulate.gain).")
@click.option("--storage", type=click.Choice(["mcap", "sqlite3"]),
              help="ROS2 bag storage when OUT is a directory (default mcap).")
@set_option
@click.option("--force", is_flag=True, help="Overwrite an existing OUT.")
@common
@guarded
def simulate(config: Path, out: Path, duration: float | None, seed: int | None,
             gain: float | None, storage: str | None, overrides: tuple[str, ...], force: bool,
             quiet: bool, debug: bool) -> None:
    """A recording of the config's robot, deflected under gravity, with ground truth."""
    from deflect_cli import pipeline
    from deflect_cli.config import load_config

    if storage is not None and out.suffix in (".bag", ".mcap"):
        raise UsageError(f"--storage {storage}: only for a ROS2 bag directory, not {out.name}")
    cfg = load_config(config, list(overrides))
    path = pipeline.simulate(cfg, out, duration=duration, seed=seed, gain=gain,
                             storage=storage, force=force)
    _say(quiet, f"wrote {path}")


@main.command(short_help="List a recording's topics and what they can serve as.")
@click.argument("log", type=log_path)
@click.option("--config-skeleton", is_flag=True, help="Print a starting config for this log.")
@click.option("--urdf", help="URDF path or shipped robot name (for --config-skeleton).")
@common
@guarded
def inspect(log: Path, config_skeleton: bool, urdf: str | None, quiet: bool,
            debug: bool) -> None:
    """Topics, types, counts, rates, time span, gaps; which could serve as encoder, IMU, marker."""
    from deflect_cli.io.inspect import config_skeleton as skeleton
    from deflect_cli.io.inspect import format_topics
    from deflect_cli.io.topics import list_topics

    info, topics = list_topics(log)
    if not config_skeleton:
        click.echo(format_topics(info, topics))
        return
    if urdf is None:
        raise UsageError("--config-skeleton needs --urdf PATH (or a shipped robot name)")
    from deflect_cli.kinematics import revolute_joints, urdf_frames

    click.echo(skeleton(topics, urdf, revolute_joints(urdf), urdf_frames(urdf)))


if __name__ == "__main__":  # pragma: no cover
    main()
