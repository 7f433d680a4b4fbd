"""Hyperparameter-sweep engine: evaluate a function over cells × recordings, in parallel, resumably.

Role
----
The engine knows nothing about particle filters. A *cell* is one point of the search space (a
tuple of ``(dotted config key, value)`` pairs) on one recording; the pipeline supplies a
picklable, module-level ``evaluate(cell) -> dict`` (possibly a :func:`functools.partial`) that
returns metrics, at least ``"objective"`` (lower is better). :func:`run_sweep` evaluates the
cells that are not finished yet, locally in a process pool or on a Dask cluster, and keeps the
results in one CSV file.

Conventions
-----------
* The CSV is the only state. Each finished cell is appended to it as one line as soon as it
  finishes (open, append, flush, fsync, close), so a kill loses at most the cell being written.
  Columns: ``log``, one column per parameter key, the metrics, then ``cell_key``, ``status``
  (``"ok"``; ``"error"``: evaluate raised; ``"failed"``: the objective is NaN or infinite,
  e.g. truth that never overlaps the ticks) and ``error`` (a one-line message or reason,
  empty when ``status`` is ok; evaluate may explain a non-finite objective in a ``"reason"``
  metric, which goes here instead of a column).
* Resuming is by :attr:`Cell.key`: a cell whose key is in the CSV with status ``"ok"`` is
  skipped; error and failed rows are retried. Deleting a row recomputes exactly that cell.
  Keys hold the values as the config sees them: numbers canonical (``100``, ``100.0`` and
  ``1e2`` are one cell), so the same grid typed differently resumes instead of duplicating.
  A CSV over other parameter keys than the grid's is refused (``force`` starts it anew).
* One sweep at a time per directory: :func:`lock_dir` takes an exclusive lock
  (:func:`fcntl.flock` on ``.sweep.lock``, holding the owner's pid, host and start time) for
  the whole sweep; a second sweep on the same directory is refused at once, naming the lock
  and its owner, so no two processes ever rewrite the same CSV.
* Local workers exit with their parent: each watches its parent's pid and ends itself when
  the parent is gone (a killed sweep leaves no orphaned worker computing on).
* At the end the file is rewritten sorted by the objective (ascending, errors and NaN last,
  ties broken by ``cell_key``), atomically (temporary file in the same directory, then
  :func:`os.replace`), with one row per cell key.
* Parameter values are written in a TOML-ish form (``true``, ``5.0``, ``[-800, -800, 0, 0]``,
  bare strings) so they can be pasted back into ``--set KEY=VALUE``.
* Errors the user can fix are :class:`~deflect_cli.errors.UsageError` with a one-line message
  naming the option. The engine never prints; progress goes through ``on_row``.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import csv
import datetime
import itertools
import json
import math
import multiprocessing
import os
import socket
import tempfile
import threading
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from deflect_cli.config import parse_value
from deflect_cli.errors import UsageError

__all__ = [
    "CONNECT_TIMEOUT_S",
    "LOCK_NAME",
    "Cell",
    "canonical",
    "cell_table",
    "completed_keys",
    "grid_cells",
    "lock_dir",
    "parse_grid",
    "random_cells",
    "run_sweep",
    "split_key",
]

#: Seconds to wait for a Dask scheduler before ``--scheduler`` is reported as unreachable.
CONNECT_TIMEOUT_S = 5.0

#: Columns the engine owns; they follow the metrics in the CSV.
_TAIL = ("cell_key", "status", "error")

#: Ratio HI/LO above which a two-number range is drawn log-uniformly by :func:`random_cells`.
_LOG_UNIFORM_RATIO = 100.0

#: The lock file :func:`lock_dir` keeps in a sweep's directory while it runs.
LOCK_NAME = ".sweep.lock"

#: Seconds between a worker's checks that its parent is alive.
PARENT_POLL_S = 0.5

#: Status values of a row.
OK, ERROR, FAILED = "ok", "error", "failed"


# --------------------------------------------------------------------------------------------
# Cells
# --------------------------------------------------------------------------------------------


def _toml_repr(value: object, *, quote: bool) -> str:
    """TOML-ish text of a parameter value (``true``, ``5.0``, ``[1, 2]``; strings bare unless
    ``quote``)."""
    if isinstance(value, bool | np.bool_):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value) if quote else value
    if isinstance(value, int | np.integer):
        return str(int(value))
    if isinstance(value, float | np.floating):
        return repr(float(value))
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_repr(v, quote=True) for v in value) + "]"
    if isinstance(value, dict):
        items = (f"{k} = {_toml_repr(v, quote=True)}" for k, v in value.items())
        return "{" + ", ".join(items) + "}"
    return str(value)


def canonical(value: object) -> str:
    """A parameter value as the config sees it, as text: numbers as the float they equal
    (``100``, ``100.0``, ``1e2`` → ``100.0``; integers beyond 2**53 exactly), booleans
    ``true``/``false``, strings JSON-quoted, arrays and tables element by element. Equal text
    means the config gets equal values."""
    if isinstance(value, bool | np.bool_):
        return "true" if value else "false"
    if isinstance(value, int | np.integer):
        v = int(value)
        return repr(float(v)) if abs(v) <= 2**53 else str(v)
    if isinstance(value, float | np.floating):
        return repr(float(value) + 0.0)  # -0.0 is 0.0 to the config
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(canonical(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k} = {canonical(v)}" for k, v in sorted(value.items())) + "}"
    return str(value)


def _params_key(params: Iterable[tuple[str, object]]) -> str:
    return json.dumps({k: canonical(v) for k, v in sorted(params)}, separators=(",", ":"))


def split_key(key: str) -> tuple[dict[str, str], str]:
    """A cell key's parameters (key → its value's text) and recording path."""
    params, end = json.JSONDecoder().raw_decode(key)
    if not isinstance(params, dict) or key[end:end + 1] != "|":
        raise ValueError(f"not a cell key: {key!r}")
    return params, key[end + 1:]


def _recanonical(key: str) -> str:
    """A key read from a CSV in today's canonical form (older files wrote ``5`` and ``5.0``
    as different cells)."""
    from deflect_cli.config import parse_value

    try:
        params, log = split_key(key)
    except ValueError:
        return key
    return _params_key((k, parse_value(str(v))) for k, v in params.items()) + "|" + log


@dataclass(frozen=True)
class Cell:
    """One point of the search space evaluated on one recording.

    Attributes
    ----------
    params : tuple of (str, object)
        ``(dotted config key, value)`` pairs, e.g.
        ``(("filter.particles", 64), ("filter.kappa_system", 5.0))``. Values are what
        :func:`deflect_cli.config.parse_value` returns (arrays are lists, so a cell holding
        an array is not hashable; use :attr:`key` as its identity).
    log : str
        The recording's path.
    """

    params: tuple[tuple[str, object], ...]
    log: str

    @property
    def key(self) -> str:
        """Stable identity of ``(params, log)`` used for resuming.

        JSON of the parameters sorted by key with their :func:`canonical` values (so ``100``,
        ``100.0`` and ``1e2`` are the same cell), then ``"|"`` and the recording path.
        """
        return self.params_key + "|" + self.log

    @property
    def params_key(self) -> str:
        """The parameters' part of :attr:`key`: the same on every recording."""
        return _params_key(self.params)

    def as_dict(self) -> dict[str, object]:
        """The parameters as a ``{key: value}`` dict (for ``--set``-style overrides)."""
        return dict(self.params)


def _split_top_level(text: str) -> list[str] | None:
    """Split on commas outside brackets, braces and quotes; None if brackets are unbalanced."""
    items: list[str] = []
    depth = 0
    quote = ""
    start = 0
    for i, ch in enumerate(text):
        if quote:
            if ch == quote:
                quote = ""
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
            if depth < 0:
                return None
        elif ch == "," and depth == 0:
            items.append(text[start:i])
            start = i + 1
    if depth != 0 or quote:
        return None
    items.append(text[start:])
    return items


def parse_grid(specs: Sequence[str]) -> list[tuple[str, list[object]]]:
    """Parse ``--grid KEY=V1,V2,...`` options.

    Parameters
    ----------
    specs : sequence of str
        One string per ``--grid`` option. Values are split on commas at bracket depth 0 (so
        ``k=[1,2],[3,4]`` gives two arrays; commas inside quotes are kept too) and parsed with
        :func:`deflect_cli.config.parse_value`: TOML (``64`` int, ``5.0`` float, ``true``,
        arrays, quoted strings), else the bare string.

    Returns
    -------
    list of (str, list of object)
        ``(key, values)`` in the order given.

    Raises
    ------
    UsageError
        ``"--grid SPEC: ..."`` for a malformed option, an empty value, unbalanced brackets or
        a key given twice.
    """
    grid: list[tuple[str, list[object]]] = []
    seen: set[str] = set()
    for spec in specs:
        key, sep, rest = spec.partition("=")
        key = key.strip()
        if not sep:
            raise UsageError(f"--grid {spec}: expected KEY=V1,V2,... (e.g. filter.particles=64,96)")
        parts = key.split(".")
        if len(parts) < 2 or not all(p and not any(c.isspace() for c in p) for p in parts):
            raise UsageError(
                f"--grid {spec}: KEY must be a dotted config key such as filter.particles; "
                "expected KEY=V1,V2,..."
            )
        if key in seen:
            raise UsageError(f"--grid {spec}: {key} given twice; list all its values in one --grid")
        items = _split_top_level(rest)
        if items is None:
            raise UsageError(
                f"--grid {spec}: unbalanced brackets or quotes; expected KEY=V1,V2,... "
                "with arrays like [1,2]"
            )
        stripped = [item.strip() for item in items]
        if not all(stripped):
            raise UsageError(f"--grid {spec}: empty value; expected KEY=V1,V2,...")
        seen.add(key)
        grid.append((key, [parse_value(item) for item in stripped]))
    return grid


def grid_cells(grid: list[tuple[str, list[object]]], logs: Sequence[str]) -> list[Cell]:
    """Cartesian product of the grid's values, each on every recording.

    Parameters
    ----------
    grid : list of (str, list of object)
        As returned by :func:`parse_grid`; an empty grid gives one cell per recording.
    logs : sequence of str
        Recording paths.

    Returns
    -------
    list of Cell
        ``prod(len(values)) * len(logs)`` cells, in :func:`itertools.product` order of the
        grid (first key varies slowest), recordings innermost.
    """
    keys = [key for key, _ in grid]
    cells: list[Cell] = []
    for combo in itertools.product(*(values for _, values in grid)):
        params = tuple(zip(keys, combo, strict=True))
        cells.extend(Cell(params, str(log)) for log in logs)
    return cells


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _draw(key: str, values: list[object], rng: np.random.Generator) -> object:
    """One random value for ``key`` (see :func:`random_cells` for the rules)."""
    if len(values) == 2 and all(_is_number(v) for v in values):
        lo_v, hi_v = values
        assert isinstance(lo_v, int | float) and isinstance(hi_v, int | float)
        lo, hi = float(lo_v), float(hi_v)
        integer = isinstance(lo_v, int) and isinstance(hi_v, int)
        log_scale = lo > 0 and hi > 0 and hi / lo > _LOG_UNIFORM_RATIO
        if integer:
            if log_scale:
                # floor of a log-uniform draw on [lo, hi + 1) gives every integer a chance.
                x = math.floor(math.exp(rng.uniform(math.log(lo), math.log(hi + 1.0))))
                return int(min(max(x, int(lo)), int(hi)))
            return int(rng.integers(int(lo), int(hi) + 1))
        if log_scale:
            return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))
        return float(rng.uniform(lo, hi))
    return values[int(rng.integers(len(values)))]


def random_cells(
    ranges: list[tuple[str, list[object]]], n: int, seed: int, logs: Sequence[str]
) -> list[Cell]:
    """``n`` random points of the search space (``--random N --seed S``), each on every log.

    Parameters
    ----------
    ranges : list of (str, list of object)
        As returned by :func:`parse_grid`. Per key:

        * two numbers ``LO,HI``: a uniform draw in ``[LO, HI]``; log-uniform when both are
          positive and ``HI/LO > 100``; an integer draw (``HI`` included) when both are ints;
        * one value: that value;
        * anything else (three or more values, or strings): a uniform choice among them.
    n : int
        Number of draws (positive).
    seed : int
        Seed of :func:`numpy.random.default_rng`; the same seed gives the same cells.
    logs : sequence of str
        Recording paths.

    Returns
    -------
    list of Cell
        ``n * len(logs)`` cells, draw by draw, recordings innermost. Equal draws give equal
        cell keys, which :func:`run_sweep` evaluates once.

    Raises
    ------
    UsageError
        For ``n < 1`` or a range with ``LO > HI``.
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise UsageError(f"--random {n}: expected a positive number of draws")
    for key, values in ranges:
        if not values:
            raise UsageError(f"--grid {key}: no values; expected KEY=LO,HI or KEY=V1,V2,V3,...")
        if len(values) == 2 and all(_is_number(v) for v in values):
            lo, hi = values
            assert isinstance(lo, int | float) and isinstance(hi, int | float)
            if lo > hi:
                raise UsageError(f"--grid {key}={lo},{hi}: with --random, expected LO,HI, LO <= HI")
    rng = np.random.default_rng(seed)
    cells: list[Cell] = []
    for _ in range(n):
        params = tuple((key, _draw(key, values, rng)) for key, values in ranges)
        cells.extend(Cell(params, str(log)) for log in logs)
    return cells


# --------------------------------------------------------------------------------------------
# The CSV
# --------------------------------------------------------------------------------------------


def _one_line(exc: BaseException) -> str:
    """``Type: message`` on one line."""
    text = " ".join(str(exc).split())
    name = type(exc).__name__
    return f"{name}: {text}" if text else name


def _cell_text(value: object) -> str:
    """Text of a CSV field (metrics and engine columns)."""
    if value is None:
        return ""
    if isinstance(value, float | np.floating):
        return repr(float(value))
    return str(value)


def _atomic_write(path: Path, header: Sequence[str], rows: Iterable[dict[str, str]]) -> None:
    """Write a CSV through a temporary file in the same directory and :func:`os.replace`."""
    from deflect_cli.report.files import file_mode

    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, file_mode())  # the umask's mode, as open() would give, not mkstemp's 0600
        with os.fdopen(fd, "w", newline="", encoding="utf-8") as f:
            writer = csv.DictWriter(f, fieldnames=list(header), restval="", extrasaction="ignore")
            writer.writeheader()
            writer.writerows(rows)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def _read_csv(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    """Header and rows (all text) of an existing sweep CSV; a torn last line is dropped."""
    if not path.exists():
        return [], []
    text = path.read_text(encoding="utf-8")
    if text and not text.endswith("\n"):
        # Killed while appending: the last line is incomplete. Drop it (it is recomputed).
        text = text[: text.rfind("\n") + 1]
    lines = list(csv.reader(text.splitlines()))
    if not lines:
        return [], []
    header = lines[0]
    rows = [dict(zip(header, line, strict=False)) for line in lines[1:] if line]
    rows = [r for r in rows if len(r) == len(header)]
    for r in rows:
        if "cell_key" in r:
            r["cell_key"] = _recanonical(r["cell_key"])
    return header, rows


class _CsvLog:
    """Append-only view of the sweep CSV that widens its header when new columns appear."""

    def __init__(self, path: Path, header: list[str], rows: list[dict[str, str]], want: list[str]):
        self.path = path
        self.header = _merge_header(header, want)
        torn = path.exists() and not path.read_bytes().endswith(b"\n")
        if self.header != header or not path.exists() or torn:
            _atomic_write(path, self.header, rows)  # new file, wider header, or a torn last line

    def append(self, row: dict[str, str]) -> None:
        """Append one row (open, write, flush, fsync, close); rewrite first if it is wider."""
        if any(k not in self.header for k in row):
            _, rows = _read_csv(self.path)
            self.header = _merge_header(self.header, list(row))
            _atomic_write(self.path, self.header, rows)
        with open(self.path, "a", newline="", encoding="utf-8") as f:
            writer = csv.DictWriter(f, fieldnames=self.header, restval="")
            writer.writerow(row)
            f.flush()
            os.fsync(f.fileno())


def _merge_header(header: list[str], new: Iterable[str]) -> list[str]:
    """Union of columns, engine columns last (``log``, params, metrics, cell_key, status, error)."""
    body = [c for c in header if c not in _TAIL]
    for c in new:
        if c not in body and c not in _TAIL:
            body.append(c)
    if "log" in body:
        body.remove("log")
    return ["log", *body, *_TAIL]


def completed_keys(out_csv: Path) -> set[str]:
    """Cell keys recorded in ``out_csv`` with status ``"ok"`` (those :func:`run_sweep` skips)."""
    _, rows = _read_csv(Path(out_csv))
    return {r["cell_key"] for r in rows if r.get("status") == OK}


def _param_names(rows: Iterable[dict[str, str]]) -> set[str] | None:
    """The parameter keys of a CSV's rows (from their cell keys), or None without rows."""
    for r in rows:
        with contextlib.suppress(ValueError):
            return set(split_key(r.get("cell_key", ""))[0])
    return None


def cell_table(out_csv: Path, param_keys: Sequence[str],
               objective: str = "objective") -> pd.DataFrame:
    """One row per parameter cell of ``out_csv`` (``sweep_cells.csv``), over its recordings.

    Columns: each parameter key (its value, parsed as the config does), ``objective`` (the
    mean over the recordings where the cell is ok), ``logs`` (how many those are),
    ``logs_failed`` (recordings where it errored or failed), the mean of every other numeric
    metric over the same recordings, ``status`` (``"ok"`` when the cell is ok on every
    recording of the sweep, ``"incomplete"`` when on some, ``"failed"`` on none) and
    ``cell_key`` (:attr:`Cell.params_key`). Sorted: complete cells by the mean objective, then
    incomplete ones (their mean is over fewer recordings, not comparable), then failed ones.
    """
    from deflect_cli.config import parse_value

    header, rows = _read_csv(Path(out_csv))
    logs = {r["log"] for r in rows}
    skip = {"log", *param_keys, *_TAIL}
    metrics = [c for c in header if c not in skip]
    groups: dict[str, list[dict[str, str]]] = {}
    for r in rows:
        ck = r["cell_key"]
        try:
            _, log = split_key(ck)
        except ValueError:
            continue  # not a cell key: not a row this engine wrote
        groups.setdefault(ck[: len(ck) - len(log) - 1], []).append(r)
    out: list[dict[str, object]] = []
    for key, group in groups.items():
        ok = [r for r in group if r.get("status") == OK]
        first = (ok or group)[0]
        row: dict[str, object] = {k: parse_value(first[k]) if first.get(k, "") != "" else None
                                  for k in param_keys}
        for m in metrics:
            values = []
            for r in ok:
                with contextlib.suppress(ValueError):
                    values.append(float(r.get(m, "") or "nan"))
            finite = [v for v in values if not math.isnan(v)]
            if finite or m == objective:
                row[m] = float(np.mean(finite)) if finite else math.nan
        ok_logs = {r["log"] for r in ok}
        row["logs"] = len(ok_logs)
        row["logs_failed"] = len({r["log"] for r in group} - ok_logs)
        row["status"] = (OK if ok_logs == logs else "incomplete" if ok_logs else FAILED)
        row["cell_key"] = key
        out.append(row)
    rank = {OK: 0, "incomplete": 1, FAILED: 2}
    out.sort(key=lambda r: (rank[str(r["status"])], _sort_value(r.get(objective)),
                            str(r["cell_key"])))
    kept = [m for m in metrics if m != objective and any(m in r for r in out)]
    columns = [*param_keys, objective, "logs", "logs_failed", *kept, "status", "cell_key"]
    return pd.DataFrame(out, columns=list(dict.fromkeys(columns)))


def _sort_value(v: object) -> tuple[bool, float]:
    try:
        f = float(v)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return (True, 0.0)
    return (math.isnan(f), 0.0 if math.isnan(f) else f)


# --------------------------------------------------------------------------------------------
# The lock
# --------------------------------------------------------------------------------------------

_held: dict[str, tuple[int, int]] = {}  # resolved directory -> (fd, depth): re-entrant
_held_guard = threading.Lock()


def _owner(lock: Path) -> str:
    try:
        text = lock.read_text(encoding="utf-8").split()
    except OSError:
        return "another process"
    if len(text) >= 3:
        return f"pid {text[0]} on {text[1]} since {text[2]}"
    return "another process"


@contextlib.contextmanager
def lock_dir(directory: str | Path) -> Iterator[Path]:
    """Hold the sweep lock of ``directory`` (created if missing) for the block.

    The lock is :data:`LOCK_NAME` in the directory, locked with ``flock(LOCK_EX | LOCK_NB)``
    and holding ``PID HOST START``; it is removed when released. Re-entrant within a process.
    The kernel drops the lock when its holder dies, so a killed sweep never leaves a stale
    lock (the file it leaves is taken over by the next sweep).

    Raises
    ------
    UsageError
        Another process holds it: ``-o DIR: another sweep is running on it (DIR/.sweep.lock
        held by pid N on HOST since T); ...``.
    """
    import fcntl

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    path = d / LOCK_NAME
    name = str(d.resolve())
    with _held_guard:
        if name in _held:
            fd, depth = _held[name]
            _held[name] = (fd, depth + 1)
            acquired = False
        else:
            acquired = True
    if acquired:
        while True:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise UsageError(
                    f"-o {d}: another sweep is running on it ({path} held by {_owner(path)}); "
                    "wait for it to finish, or use another -o"
                ) from None
            # the holder before us may have removed the file between our open and flock:
            # then we hold a lock on a file nobody else sees; take the one at the path
            try:
                same = os.stat(path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        started = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()} {socket.gethostname()} {started}\n".encode())
        with _held_guard:
            _held[name] = (fd, 1)
    try:
        yield path
    finally:
        with _held_guard:
            fd, depth = _held[name]
            if depth > 1:
                _held[name] = (fd, depth - 1)
            else:
                del _held[name]
                with contextlib.suppress(OSError):
                    path.unlink()
                os.close(fd)  # releases the flock


def _finalise(path: Path, objective: str) -> pd.DataFrame:
    """Rewrite the CSV with one row per cell key, sorted; return it as a DataFrame."""
    header, rows = _read_csv(path)
    if not header:
        return pd.DataFrame(columns=["log", objective, *_TAIL])
    best: dict[str, tuple[bool, int, dict[str, str]]] = {}
    for i, row in enumerate(rows):
        ok = row.get("status") == "ok"
        prev = best.get(row["cell_key"])
        if prev is None or ok or not prev[0]:  # latest ok row, else the latest row
            best[row["cell_key"]] = (ok, i, row)

    def order(item: tuple[bool, int, dict[str, str]]) -> tuple[bool, bool, float, str]:
        ok, _, row = item
        try:
            value = float(row.get(objective, "") or "nan")
        except ValueError:
            value = math.nan
        return (not ok, math.isnan(value), 0.0 if math.isnan(value) else value, row["cell_key"])

    kept = [row for _, _, row in sorted(best.values(), key=order)]
    _atomic_write(path, header, kept)
    text_cols = {c: str for c in ("log", "cell_key", "status", "error") if c in header}
    frame = pd.read_csv(path, dtype=text_cols, keep_default_na=True)  # type: ignore[arg-type]
    if "error" in frame:
        frame["error"] = frame["error"].fillna("")
    return frame


# --------------------------------------------------------------------------------------------
# Running
# --------------------------------------------------------------------------------------------


def _run_cell(evaluate: Callable[[Cell], dict[str, object]], cell: Cell) -> dict[str, object]:
    """Worker side: ``{"status": "ok", "metrics": ...}`` or ``{"status": "error", ...}``.

    Catching here (not in the parent) keeps unpicklable exceptions and tracebacks out of the
    result channel; KeyboardInterrupt and SystemExit still propagate.
    """
    try:
        metrics = evaluate(cell)
    except Exception as exc:
        return {"status": "error", "error": _one_line(exc)}
    if not isinstance(metrics, dict):
        return {"status": "error", "error": f"evaluate returned {type(metrics).__name__}, not dict"}
    return {"status": "ok", "metrics": metrics}


def _make_row(
    cell: Cell, result: dict[str, object], objective: str
) -> tuple[dict[str, object], dict[str, str]]:
    """The row for ``on_row`` (Python values) and its CSV text."""
    row: dict[str, object] = {"log": cell.log, **dict(cell.params)}
    text: dict[str, str] = {"log": cell.log}
    text.update({k: _toml_repr(v, quote=False) for k, v in cell.params})
    status = str(result.get("status"))
    error = str(result.get("error", ""))
    metrics = result.get("metrics")
    if status == OK and isinstance(metrics, dict):
        metrics = dict(metrics)
        reason = " ".join(str(metrics.pop("reason", "") or "").split())
        if objective not in metrics:
            have = ", ".join(map(str, metrics)) or "nothing"
            status, error = ERROR, f"no metric '{objective}' in evaluate's result (have: {have})"
        else:
            try:
                value = float(metrics[objective])  # type: ignore[arg-type]
            except (TypeError, ValueError):
                value = math.nan
            if not math.isfinite(value):  # never ranked as a result, and retried on resume
                status = FAILED
                error = f"{objective} is {metrics[objective]}" + (f": {reason}" if reason
                                                                  else "")
        for k, v in metrics.items():
            if str(k) not in row:  # a metric never overwrites log or a parameter
                row[str(k)] = v
                text[str(k)] = _cell_text(v)
    row.update(cell_key=cell.key, status=status, error=error)
    text.update(cell_key=cell.key, status=status, error=error)
    return row, text


def _terminate_pool(pool: concurrent.futures.ProcessPoolExecutor) -> None:
    """Cancel queued work and stop running workers now (Python 3.11 has no public API)."""
    processes = list((getattr(pool, "_processes", None) or {}).values())  # shutdown clears it
    for proc in processes:
        with contextlib.suppress(Exception):
            proc.terminate()
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in processes:
        with contextlib.suppress(Exception):
            proc.join(timeout=5)


def _connect(address: str) -> Any:
    """A ``dask.distributed.Client`` on ``address`` or UsageError."""
    try:
        from distributed import Client
        from distributed.comm import parse_address
        from distributed.comm.registry import get_backend
    except ImportError as exc:  # pragma: no cover - dask[distributed] is a dependency
        raise UsageError(f"--scheduler {address}: dask.distributed is not installed") from exc
    # Check the address first: a Client that fails on a bad scheme leaves noise at exit.
    try:
        if not address.strip():
            raise ValueError("empty address")
        get_backend(parse_address(address)[0])
    except ValueError as exc:
        raise UsageError(
            f"--scheduler {address}: expected a scheduler address such as tcp://HOST:8786 "
            f"({_one_line(exc)})"
        ) from exc
    try:
        return Client(address, timeout=f"{CONNECT_TIMEOUT_S}s", set_as_default=False)
    except Exception as exc:
        raise UsageError(f"--scheduler {address}: cannot connect: {_one_line(exc)}") from exc


def run_sweep(
    cells: Sequence[Cell],
    evaluate: Callable[[Cell], dict[str, object]],
    out_csv: Path,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    objective: str = "objective",
    on_row: Callable[[dict[str, Any]], None] | None = None,
    on_start: Callable[[int, int], None] | None = None,
    force: bool = False,
) -> pd.DataFrame:
    """Evaluate the unfinished cells, appending each result to ``out_csv`` as it completes.

    Parameters
    ----------
    cells : sequence of Cell
        The sweep. Cells already in ``out_csv`` with status ``"ok"`` are skipped, as are
        repeated cell keys.
    evaluate : callable
        ``evaluate(cell) -> dict`` of metrics containing ``objective``. Must be picklable
        (a module-level function or a :func:`functools.partial` of one) when run in worker
        processes or on a cluster. An exception it raises becomes an error row.
    out_csv : Path
        The results file (created with its parent directory if missing).
    workers : int, optional
        Local worker processes (default :func:`os.cpu_count`); ``1`` runs in this process,
        sequentially. Ignored when ``scheduler`` is given.
    scheduler : str, optional
        Address of a Dask scheduler (``tcp://host:port``) to submit the cells to.
    objective : str
        Metric to sort by, ascending.
    on_row : callable, optional
        Called in this process with each finished row (a dict with ``log``, the parameters,
        the metrics, ``cell_key``, ``status``, ``error``) after it is on disk.
    on_start : callable, optional
        ``on_start(skipped, pending)`` before any work: cells already ok in ``out_csv`` (not
        recomputed) and cells to evaluate.
    force : bool
        Start anew: an existing ``out_csv`` is removed first (under the lock). Without it, a
        CSV whose parameter keys differ from the cells' is refused.

    Returns
    -------
    pandas.DataFrame
        The whole file (earlier rows included), one row per cell key, sorted by ``objective``
        with errors last.

    Raises
    ------
    UsageError
        ``--workers`` not positive, ``--scheduler`` unreachable, another sweep holding the
        directory's lock (:func:`lock_dir`), or ``out_csv`` over other parameter keys.
    KeyboardInterrupt
        Re-raised after cancelling pending work; the finished rows are on disk and a rerun of
        the same command continues. A note "N of M cells done" is attached to it.
    """
    out = Path(out_csv)
    if scheduler is None and workers is not None and (isinstance(workers, bool) or workers < 1):
        raise UsageError(f"--workers {workers}: expected a positive integer")
    with lock_dir(out.parent):
        return _run_locked(cells, evaluate, out, workers, scheduler, objective, on_row,
                           on_start, force)


def _run_locked(
    cells: Sequence[Cell],
    evaluate: Callable[[Cell], dict[str, object]],
    out: Path,
    workers: int | None,
    scheduler: str | None,
    objective: str,
    on_row: Callable[[dict[str, Any]], None] | None,
    on_start: Callable[[int, int], None] | None,
    force: bool,
) -> pd.DataFrame:
    if force:
        out.unlink(missing_ok=True)
    header, rows = _read_csv(out)
    have = _param_names(rows)
    want = {k for cell in cells for k, _ in cell.params}
    if cells and have is not None and have != want:
        def names(keys: set[str]) -> str:
            return ", ".join(sorted(keys)) or "no parameters"

        raise UsageError(
            f"-o {out.parent}: {out.name} holds a sweep over {names(have)}, not over "
            f"{names(want)}: use --force to replace it, or another -o"
        )
    done = {r["cell_key"] for r in rows if r.get("status") == OK}
    pending: list[Cell] = []
    queued: set[str] = set()
    all_keys: set[str] = set()
    for cell in cells:
        key = cell.key
        all_keys.add(key)
        if key not in done and key not in queued:
            queued.add(key)
            pending.append(cell)
    param_keys = list(dict.fromkeys(k for cell in cells for k, _ in cell.params))
    log = _CsvLog(out, header, rows, ["log", *param_keys, objective])
    finished = len(all_keys) - len(pending)
    if on_start is not None:
        on_start(finished, len(pending))

    def record(cell: Cell, result: dict[str, object]) -> None:
        nonlocal finished
        row, text = _make_row(cell, result, objective)
        log.append(text)
        finished += 1
        if on_row is not None:
            on_row(row)

    try:
        if not pending:
            pass
        elif scheduler is not None:
            _run_dask(pending, evaluate, scheduler, record)
        elif (workers or os.cpu_count() or 1) == 1:
            for cell in pending:
                record(cell, _run_cell(evaluate, cell))
        else:
            _run_pool(pending, evaluate, min(workers or os.cpu_count() or 1, len(pending)), record)
    except KeyboardInterrupt as exc:
        exc.add_note(f"{finished} of {len(all_keys)} cells done")
        raise
    return _finalise(out, objective)


def _exit_with_parent(parent: int) -> None:
    """Worker initialiser: end this process as soon as ``parent`` (the sweep) is gone.

    A daemon thread polls the parent pid every :data:`PARENT_POLL_S` s: when the sweep is
    killed (SIGKILL leaves it no chance to stop its pool) the worker is re-parented and
    exits with ``os._exit`` instead of computing its cell on for nobody. On Linux the kernel
    is asked too (``prctl(PR_SET_PDEATHSIG, SIGKILL)``); the poll covers the rest, and a
    parent that died before this ran."""
    import signal
    import sys

    if sys.platform.startswith("linux"):
        with contextlib.suppress(Exception):
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            PR_SET_PDEATHSIG = 1
            libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)

    def watch() -> None:
        while True:
            if os.getppid() != parent:
                os._exit(1)
            threading.Event().wait(PARENT_POLL_S)

    if os.getppid() != parent:
        os._exit(1)
    threading.Thread(target=watch, name="deflect-parent-watch", daemon=True).start()


def _run_pool(
    pending: list[Cell],
    evaluate: Callable[[Cell], dict[str, object]],
    workers: int,
    record: Callable[[Cell, dict[str, object]], None],
) -> None:
    """Evaluate in local worker processes, recording results as they complete."""
    # "spawn", not fork: fork copies this process with the locks of its other threads (numba's
    # threading layer, dask's, the pool's own) possibly held, which can deadlock the child;
    # spawn starts a clean interpreter on every platform, and its ~1 s start-up per worker is
    # small next to a filter run. (forkserver would avoid that cost but is POSIX-only.)
    context = multiprocessing.get_context("spawn")
    pool = concurrent.futures.ProcessPoolExecutor(max_workers=workers, mp_context=context,
                                                  initializer=_exit_with_parent,
                                                  initargs=(os.getpid(),))
    try:
        futures = {pool.submit(_run_cell, evaluate, cell): cell for cell in pending}
        for future in concurrent.futures.as_completed(futures):
            try:
                result = future.result()
            except Exception as exc:  # a worker died, or evaluate/cell did not pickle
                result = {"status": ERROR, "error": _one_line(exc)}
            record(futures[future], result)
    except BaseException:
        _terminate_pool(pool)
        raise
    pool.shutdown(wait=True)


def _run_dask(
    pending: list[Cell],
    evaluate: Callable[[Cell], dict[str, object]],
    scheduler: str,
    record: Callable[[Cell, dict[str, object]], None],
) -> None:
    """Evaluate on a Dask cluster, recording results as they complete."""
    from distributed import as_completed

    client = _connect(scheduler)
    futures: list[Any] = []
    try:
        # _run_cell(evaluate, cell) is client.submit(evaluate, cell) with the error capture
        # done on the worker; pure=False because evaluate may be timed or non-deterministic.
        futures = [client.submit(_run_cell, evaluate, cell, pure=False) for cell in pending]
        owner = {future.key: cell for future, cell in zip(futures, pending, strict=True)}
        for future in as_completed(futures, loop=client.loop):
            try:
                result = future.result()
            except Exception as exc:  # KilledWorker, a failed (de)serialisation, ...
                result = {"status": "error", "error": _one_line(exc)}
            record(owner[future.key], result)
    except BaseException:
        with contextlib.suppress(Exception):
            client.cancel(futures)
        raise
    finally:
        with contextlib.suppress(Exception):
            client.close()
