"""Output files: the output directory, and files written whole (a temporary file, then a rename)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from deflect_cli.errors import UsageError


def prepare_out(out: str | Path, force: bool) -> Path:
    """The output directory: created, or refused when non-empty without ``force``."""
    p = Path(out)
    if p.exists() and not p.is_dir():
        raise UsageError(f"-o {p}: exists and is not a directory")
    if p.is_dir() and any(p.iterdir()) and not force:
        raise UsageError(f"-o {p}: directory is not empty (use --force to overwrite)")
    p.mkdir(parents=True, exist_ok=True)
    return p


def write_atomic(path: Path, data: str | bytes) -> None:
    """Write a file so that it is either complete or absent (temp file + rename)."""
    mode = "wb" if isinstance(data, bytes) else "w"
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, mode) as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
