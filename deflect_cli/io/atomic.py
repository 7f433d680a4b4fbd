"""Paths written whole: a recording (a file or a ROS2 bag directory) and what goes beside it are
written in a hidden staging directory next to the target and renamed into place at the end, with
Ctrl-C held during the renames; a failure or an interrupt removes the staging directory, so
nothing half-written is ever left under the target's name.

Conventions: the staging directory is ``.NAME.partial-XXXXXXXX`` in the target's directory (the
same filesystem, so the renames are atomic); :func:`place` replaces an existing target only
when asked (``--force``), the old one removed after the new one is in place.
"""

from __future__ import annotations

import os
import shutil
import signal
import tempfile
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = ["interrupt_deferred", "place", "staging"]


@contextmanager
def staging(target: Path) -> Iterator[Path]:
    """A new hidden directory beside ``target``; removed when the block ends (whatever was not
    moved out of it is discarded, on success or failure alike)."""
    target = Path(target)
    parent = target.parent
    parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(dir=parent, prefix=f".{target.name}.partial-"))
    try:
        yield stage
    finally:
        shutil.rmtree(stage, ignore_errors=True)


@contextmanager
def interrupt_deferred() -> Iterator[None]:
    """Ctrl-C (SIGINT) inside the block is held until its end, then raised as
    KeyboardInterrupt; only in the main thread (elsewhere the block runs as is)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    got: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda sig, frame: got.append(sig))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if got:
        raise KeyboardInterrupt


def place(src: Path, dst: Path, replace: bool = False) -> None:
    """Rename ``src`` (a file or a directory) to ``dst``. An existing ``dst`` is an error
    (FileExistsError) unless ``replace``: then it is swapped out and removed once ``src`` is in
    its place. Call it inside :func:`interrupt_deferred` for an all-or-nothing group."""
    src, dst = Path(src), Path(dst)
    if not (dst.exists() or dst.is_symlink()):
        os.rename(src, dst)
        return
    if not replace:
        raise FileExistsError(17, "exists already", str(dst))
    if src.is_dir() or dst.is_dir():
        old = Path(tempfile.mkdtemp(dir=src.parent, prefix=".old-")) / dst.name
        os.rename(dst, old)
        os.rename(src, dst)
        shutil.rmtree(old.parent, ignore_errors=True)
    else:
        os.replace(src, dst)
