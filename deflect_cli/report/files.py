"""Output files: the output directory, and files written whole (a temporary file, then a rename).

Conventions
-----------
* **Whole or absent.** Every file is written to a temporary name beside it (``.NAME.XXXX``)
  and renamed over ``NAME`` once complete (:func:`atomic_open`, :func:`write_atomic`): a full
  disk, a kill or Ctrl-C leaves the previous file or none, never a cut-off one.
* **The umask decides the mode.** Files are created ``0o666 & ~umask`` (0644 under the usual
  022), like any ``open()``; :func:`tempfile.mkstemp`'s fixed 0600 is not kept.
* **What deflect owns in OUT.** :data:`OUTPUTS` lists (as glob patterns relative to OUT) every
  file that ``deflect run`` or ``deflect compare`` writes. ``--force`` (and every report
  writer, before it writes) removes those and nothing else: a user's own files in OUT stay,
  and a report never mixes with the stale files of an earlier one (``report.plots = false``
  after a run with plots leaves no old plots behind; a run over an old compare leaves no
  ``metrics.csv`` that ``deflect report`` would take for this folder's).
* **No empty OUT after a failure.** :func:`output_dir` checks OUT before any work and creates
  nothing; the writers create it when they write. If the command fails before writing, the
  directories it would have created do not exist afterwards.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import threading
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from deflect_cli.errors import UsageError

if TYPE_CHECKING:
    import pandas as pd

__all__ = ["OUTPUTS", "atomic_open", "begin", "clear_outputs", "csv_parts", "csv_text",
           "file_mode", "output_dir", "prepare_out", "umask", "write_atomic", "write_csv"]

_PLOT_EXTS = ("png", "pdf", "svg")
_RUN_PLOTS = ("joints", "frames", "ess")
_COMPARE_PLOTS = ("position_error", "joints_compare")
_CALIBRATE_PLOTS = ("residuals",)

#: Every file ``deflect run``, ``compare`` and ``calibrate`` write, as globs relative to OUT (the
#: temporary ``.NAME.*`` files of an interrupted write are matched too).
OUTPUTS: tuple[str, ...] = (
    "estimate.csv", "summary.json", "config.toml", "estimate.mcap", "tum/*.tum",  # run
    "metrics.csv", "errors.csv", "estimates/*.csv",  # compare (and summary.json)
    "calibration.toml", "calibration.json",  # calibrate
    *(f"plots/{stem}.{ext}" for stem in (*_RUN_PLOTS, *_COMPARE_PLOTS, *_CALIBRATE_PLOTS)
      for ext in _PLOT_EXTS),
)

#: Subdirectories of OUT that only deflect writes into: removed when emptied.
_OWNED_DIRS = ("plots", "tum", "estimates")

_umask_lock = threading.Lock()


def umask() -> int:
    """The process's umask, read without changing it where the system allows (Linux's
    /proc), else by setting and restoring it under a lock."""
    with contextlib.suppress(OSError, ValueError):
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    with _umask_lock:
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


def file_mode() -> int:
    """The mode a new regular file gets from ``open()`` under the current umask."""
    return 0o666 & ~umask()


@contextlib.contextmanager
def atomic_open(path: str | Path, mode: str = "w", **kwargs: Any) -> Iterator[IO[Any]]:
    """A file handle on a temporary file beside ``path`` that becomes ``path`` (fsync, rename)
    when the block ends normally; on any exception (Ctrl-C included) it is removed and ``path``
    is left as it was. ``mode`` is ``"w"`` or ``"wb"``; ``kwargs`` go to :func:`os.fdopen`
    (``newline``, ``encoding``). The file's mode follows the umask."""
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open: mode {mode!r}; use 'w' or 'wb'")
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        os.fchmod(fd, file_mode())
        with os.fdopen(fd, mode, **kwargs) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_atomic(path: Path, data: str | bytes) -> None:
    """Write a file so that it is either complete or absent (temp file + rename)."""
    with atomic_open(path, "wb" if isinstance(data, bytes) else "w") as fh:
        fh.write(data)


def csv_text(table: pd.DataFrame | Mapping[str, Any], float_format: str) -> str:
    """``DataFrame(table).to_csv(index=False, float_format=float_format)`` (see
    :func:`csv_parts`)."""
    return "".join(csv_parts(table, float_format))


def write_csv(path: Path, table: pd.DataFrame | Mapping[str, Any], float_format: str) -> None:
    """:func:`csv_text` into ``path``, whole or absent, written a block of rows at a time."""
    with atomic_open(path, "w") as fh:
        for part in csv_parts(table, float_format):
            fh.write(part)


def csv_parts(table: pd.DataFrame | Mapping[str, Any], float_format: str) -> Iterator[str]:
    """``DataFrame(table).to_csv(index=False, float_format=float_format)``, the same text in
    parts, ~4x faster for the tables deflect writes: when every column is int64 or float64, every
    value finite and no name needs quoting, each row is formatted with one ``%`` format
    (pandas formats value by value through its formatter objects), a block of rows at a time
    (the rows' Python floats are the temporaries). Any other table goes to pandas. ``table``:
    a DataFrame, or columns (name -> (T,) array, in order)."""
    import numpy as np

    if isinstance(table, Mapping):
        names = [str(c) for c in table]
        cols = [np.asarray(v) for v in table.values()]
    else:
        names = [str(c) for c in table.columns]
        cols = [table[c].to_numpy() for c in table.columns]
    kinds = [c.dtype for c in cols]
    plain = all(n and n == n.strip() and not any(ch in n for ch in ',"\r\n') for n in names)
    fast = (plain and len(set(names)) == len(names) and bool(names)
            and all(k == np.int64 or k == np.float64 for k in kinds)
            and len({c.shape for c in cols}) == 1 and cols[0].ndim == 1
            and all(np.isfinite(c).all() for c, k in zip(cols, kinds, strict=True)
                    if k == np.float64))
    if not fast:  # pandas writes NaN as "", inf by its own rules, quotes names
        if isinstance(table, Mapping):
            import pandas

            table = pandas.DataFrame(dict(table))
        yield str(table.to_csv(index=False, float_format=float_format))
        return
    fmt = ",".join("%d" if k == np.int64 else float_format for k in kinds) + "\n"
    yield ",".join(names) + "\n"
    T, block = cols[0].shape[0], 2048
    for a in range(0, T, block):
        rows = zip(*[c[a:a + block].tolist() for c in cols], strict=True)
        yield "".join([fmt % r for r in rows])


def _owned_files(out: Path) -> list[Path]:
    found: dict[Path, None] = {}
    for pattern in OUTPUTS:
        folder, _, name = pattern.rpartition("/")
        base = out / folder if folder else out
        if not base.is_dir():
            continue
        for p in (*base.glob(name), *base.glob(f".{name}.*")):
            if p.is_file() or p.is_symlink():
                found[p] = None
    return list(found)


def clear_outputs(out: str | Path) -> list[Path]:
    """Remove what an earlier ``deflect run`` or ``compare`` wrote in ``out`` (:data:`OUTPUTS`),
    and deflect's own subdirectories once empty; other files stay. Returns the removed files."""
    out = Path(out)
    removed = _owned_files(out)
    for p in removed:
        p.unlink(missing_ok=True)
    for d in _OWNED_DIRS:
        with contextlib.suppress(OSError):  # not there, or holds a user's file: keep it
            (out / d).rmdir()
    return removed


def _check_out(p: Path, force: bool) -> None:
    if p.exists() and not p.is_dir():
        raise UsageError(f"-o {p}: exists and is not a directory")
    if p.is_dir() and any(p.iterdir()) and not force:
        raise UsageError(f"-o {p}: directory is not empty (use --force to overwrite)")


def prepare_out(out: str | Path, force: bool) -> Path:
    """The output directory, created now: refused when non-empty without ``force``; with
    ``force``, what an earlier run or compare wrote there is removed (:func:`clear_outputs`)."""
    p = Path(out)
    _check_out(p, force)
    p.mkdir(parents=True, exist_ok=True)
    if force:
        clear_outputs(p)
    return p


@contextlib.contextmanager
def output_dir(out: str | Path, force: bool) -> Iterator[Path]:
    """OUT checked now (as :func:`prepare_out`) but created only by the writers: the block
    computes and writes the report into the yielded path. If the block raises (an error,
    Ctrl-C, ``sys.exit``) the directories it created are removed again when they are empty,
    so a failed command leaves no empty OUT behind. Stale outputs are removed by the writers
    when they start writing (:func:`begin`), not before: a failing ``--force`` run keeps the
    previous report."""
    p = Path(out)
    _check_out(p, force)
    missing: list[Path] = []
    q = p.absolute()
    while not q.exists():
        missing.append(q)
        q = q.parent
    try:
        yield p
    except BaseException:
        for d in missing:  # innermost first
            with contextlib.suppress(OSError):
                if d.is_dir() and not any(d.iterdir()):
                    d.rmdir()
        raise


def begin(out: str | Path) -> Path:
    """Make ``out`` ready for a report: created, and what an earlier report wrote removed."""
    p = Path(out)
    p.mkdir(parents=True, exist_ok=True)
    clear_outputs(p)
    return p
