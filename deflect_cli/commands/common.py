"""What the commands share: error mapping to exit codes, common options, progress, notes, and
reports written all or nothing.

Exit status: 0 success, 2 usage or config error, 1 any other failure, 130 interrupted.
Errors print one line (no traceback unless ``--debug``): the environment's too (an unwritable or
full output directory, a path under a regular file: the path and the cause; out of memory: what
to lower).
"""

from __future__ import annotations

import functools
import os
import shutil
import sys
import tempfile
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

import click

from deflect_cli.errors import DeflectError, UsageError
from deflect_cli.io.atomic import interrupt_deferred

F = TypeVar("F", bound=Callable[..., Any])

OUT_OF_MEMORY = ("out of memory: lower filter.particles (--set filter.particles=N) or read a "
                 "shorter recording")


def fail(message: str, code: int) -> None:
    click.echo(f"deflect: error: {message}", err=True)
    sys.exit(code)


def os_message(err: OSError, where: Any = None) -> str:
    """``PATH: cause`` for an OSError (the path it names, else ``where``), on one line."""
    path = err.filename if err.filename is not None else where
    why = err.strerror or " ".join(str(err).split()) or type(err).__name__
    if err.filename2 is not None:
        path = f"{path} -> {err.filename2}"
    return f"{path}: {why}" if path is not None else why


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
        except MemoryError:
            if debug:
                raise
            fail(OUT_OF_MEMORY, 1)
        except OSError as err:  # the environment: permissions, a full disk, a bad -o path
            if debug:
                raise
            fail(os_message(err, kwargs.get("out") or kwargs.get("log")), 1)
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
            from deflect_cli.entry import interrupted

            if interrupted():  # a Ctrl-C turned into another error: numba's C extensions
                # replace a KeyboardInterrupt raised in their import with an ImportError
                click.echo("deflect: interrupted", err=True)
                sys.exit(130)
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


def window_option(fn: F) -> F:
    """--start/--end S: the time window, passed on as time.start/time.end overrides (after
    the --set ones, so they win)."""
    @functools.wraps(fn)
    def with_window(*args: Any, start: float | None = None, end: float | None = None,
                    **kwargs: Any) -> Any:
        extra = [f"time.{k}={v!r}" for k, v in (("start", start), ("end", end))
                 if v is not None]
        kwargs["overrides"] = tuple(kwargs.get("overrides", ())) + tuple(extra)
        return fn(*args, **kwargs)

    out: Any = click.option(
        "--end", type=float, metavar="S",
        help="End of the time window: s from the first reference message, or an absolute "
             "stamp in s (time.end).")(with_window)
    return click.option(  # type: ignore[no-any-return]
        "--start", type=float, metavar="S",
        help="Start of the time window: s from the first reference message, or an absolute "
             "stamp in s (time.start).")(out)


existing_file = click.Path(exists=True, dir_okay=False, path_type=Path)
log_path = click.Path(path_type=Path)


def calibration_option(fn: F) -> F:
    return click.option(
        "--calibration", type=existing_file, metavar="FILE",
        help="Overlay a calibration fragment (deflect calibrate's calibration.toml) on the "
             "config; --set still wins.",
    )(fn)


def config_log_out(fn: F, many: bool = False) -> F:
    """CONFIG LOG -o OUT, --set, --seed, --force, --calibration: what run and compare share
    (``many``: LOG... , one or more recordings, as ``logs``)."""
    fn = click.option("--force", is_flag=True, help="Overwrite a non-empty output directory.")(fn)
    fn = click.option("--seed", type=int, help="Filter seed (filter.seed).")(fn)
    fn = calibration_option(fn)
    fn = set_option(fn)
    fn = window_option(fn)
    fn = click.option("-o", "--out", required=True, type=click.Path(path_type=Path),
                      help="Output directory.")(fn)
    if many:
        fn = click.argument("logs", nargs=-1, required=True, type=log_path)(fn)
    else:
        fn = click.argument("log", type=log_path)(fn)
    return click.argument("config", type=existing_file)(fn)


def config_logs_out(fn: F) -> F:
    """:func:`config_log_out` with one or more recordings."""
    return config_log_out(fn, many=True)


def out_folders(out: Path, logs: Sequence[Path]) -> list[Path]:
    """OUT for one recording; OUT/NAME for each of several (NAME the recording's file name
    without its extension, made unique with _2, _3, ...)."""
    if len(logs) == 1:
        return [out]
    seen: set[str] = set()
    folders = []
    for log in logs:
        name = Path(log).stem if Path(log).suffix in (".bag", ".mcap", ".db3") else Path(log).name
        base, k = name, 2
        while name in seen:
            name, k = f"{base}_{k}", k + 1
        seen.add(name)
        folders.append(out / name)
    return folders


def with_seed(overrides: tuple[str, ...], seed: int | None) -> list[str]:
    """The --set overrides plus --seed as filter.seed."""
    out = list(overrides)
    if seed is not None:
        out.append(f"filter.seed={seed}")
    return out


def kernels_cached() -> bool:
    """Whether numba's on-disk cache holds the filter's compiled kernels (a heuristic: their
    index files exist; numba itself recompiles what is stale)."""
    import deflect_cli

    env = os.environ.get("NUMBA_CACHE_DIR")
    roots = [Path(env)] if env else [Path(deflect_cli.__file__).parent / "__pycache__",
                                     Path.home() / ".cache" / "numba"]
    for root in roots:
        try:
            if any(root.rglob("filterloop.*.nbi")) or any(root.rglob("filter.*.nbi")):
                return True
        except OSError:
            continue
    return False


#: said once, before a first run compiles the kernels
COMPILING = ("compiling the filter's kernels (the first run only: about 20-60 s; numba "
             "caches them on disk)")


@contextmanager
def progress_bar(label: str, quiet: bool) -> Iterator[Callable[[int, int], None] | None]:
    """A progress bar on stderr when it is a terminal; silent otherwise or with --quiet. A line
    first when the kernels are not compiled yet (that silence would look like a hang)."""
    if not quiet and not kernels_cached():
        click.echo(f"deflect: {COMPILING}", err=True)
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


# --------------------------------------------------------------------------------------------
# memory, checked before the filter allocates


def _filter_shape(config: Any, particles: int | None) -> tuple[int, int, int, int]:
    # (N, joints, frames, terms) of the config's filter, for resources' estimates
    items = config.sensor_items()
    frames = len({f for kind, item in items for f, _ in kind.frames(item)})
    n = config.filter.particles if particles is None else particles
    return n, len(config.robot.joints), frames, len(items)


def check_memory(config: Any, particles: int | None = None) -> None:
    """Refuse (ConfigError) a particle count whose filter cannot fit in memory, up front."""
    from deflect_cli.resources import check_particles_fit

    check_particles_fit(*_filter_shape(config, particles))


def filters_at_once(config: Any, particles: int | None = None) -> int:
    """How many filters `compare` runs side by side: two where there are cores for two (each
    using ``filter.threads``) and memory for two of its largest, else one."""
    from deflect_cli.resources import available_bytes, filter_bytes

    cores = os.cpu_count() or 1
    if cores < 2 * max(1, int(config.filter.threads)):
        return 1
    have = available_bytes()
    return 2 if have is None or 2 * filter_bytes(*_filter_shape(config, particles)) <= have \
        else 1


# --------------------------------------------------------------------------------------------
# reports written all or nothing


def stage_dir(out_dir: Path) -> Path:
    """A hidden directory in ``out_dir`` where a report is written before it is moved in place
    (:func:`publish`). Made before the work starts, so an unwritable ``-o`` fails at once."""
    try:
        return Path(tempfile.mkdtemp(dir=out_dir, prefix=".partial-"))
    except OSError as err:
        raise DeflectError(f"-o {out_dir}: cannot write there: {os_message(err)}") from err


def discard(stage: Path) -> None:
    shutil.rmtree(stage, ignore_errors=True)


@contextmanager
def computing_into(out_dir: Path, interrupted: str, particles: int) -> Iterator[Path]:
    """OUT made and a stage in it (:func:`stage_dir`) for the block that computes a report;
    if the block fails the stage goes: Ctrl-C prints ``interrupted`` and exits 130, a
    MemoryError becomes one line naming ``filter.particles``, anything else propagates."""
    out_dir.mkdir(parents=True, exist_ok=True)
    stage = stage_dir(out_dir)
    try:
        yield stage
    except KeyboardInterrupt:
        discard(stage)
        click.echo(f"deflect: {interrupted}", err=True)
        sys.exit(130)
    except MemoryError as err:
        discard(stage)
        raise DeflectError(f"{OUT_OF_MEMORY} (filter.particles = {particles})") from err
    except BaseException:
        discard(stage)
        raise


def publish(stage: Path, out_dir: Path, files: list[Path]) -> list[Path]:
    """Move ``files`` (written under ``stage``) to the same places under ``out_dir``, with
    Ctrl-C held until the last one is in place, so the report is either all there or none of
    it; what an earlier run or compare wrote in ``out_dir`` is removed first (a ``--force``
    run that fails keeps it); the stage is removed. Returns the final paths."""
    from deflect_cli.report.files import clear_outputs

    out: list[Path] = []
    try:
        with interrupt_deferred():
            clear_outputs(out_dir)  # an earlier report's (OUT was refused unless --force)
            for f in files:
                rel = Path(f).relative_to(stage)
                dst = out_dir / rel
                dst.parent.mkdir(parents=True, exist_ok=True)
                os.replace(f, dst)
                out.append(dst)
    finally:
        discard(stage)
    return out


def write_report(write: Callable[[Any, Path], list[Path]], result: Any, out_dir: Path,
                 stage: Path) -> list[Path]:
    """``write(result, stage)`` (a ``report.write_*``), then :func:`publish`. An OSError (a
    full disk, ...) becomes one line naming ``-o``; nothing of the report is left behind."""
    try:
        files = write(result, stage)
    except OSError as err:
        discard(stage)
        raise DeflectError(f"-o {out_dir}: cannot write the report: "
                           f"{err.strerror or os_message(err)}") from err
    except BaseException:
        discard(stage)
        raise
    return publish(stage, out_dir, files)
