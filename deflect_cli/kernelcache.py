"""numba's on-disk cache of deflect's kernels: one directory per version of their sources.

numba keys a cached function to the content of its own source file only (its index's "source
stamp"), so a kernel that calls kernels of other modules — the compiled tick loop inlines every
term's kernel, the forward kinematics, the noise tables and the resampling — would load its
stale machine code after one of those modules changed, and compute with the old code: an
upgrade of deflect that changes ``sensors/kernels.py`` but not ``filterloop.py``, or a
``git pull`` on an editable install. (numba documents it: changes to functions in other files
are not detected.) So deflect points numba's cache (``NUMBA_CACHE_DIR``) at a subdirectory
named after a digest of every deflect module that uses numba: any change to one of them
gives a fresh directory and a recompile (20–60 s, once), and a version's kernels never load
another's.

Where: ``$NUMBA_CACHE_DIR/deflect-DIGEST`` when the variable is set (the Makefile sets
``.numba_cache``), else ``deflect_cli/__pycache__/numba/deflect-DIGEST`` beside the package, or
``$XDG_CACHE_HOME/deflect/numba/deflect-DIGEST`` (``~/.cache``) where the package's directory
is not writable. A process started by deflect (a sweep's workers) inherits the variable already
pointing at a ``deflect-*`` directory and takes its parent as the base. Old versions'
directories are left in place (each ~30 MB; ``make clean`` removes ``.numba_cache``).
"""

from __future__ import annotations

import hashlib
import os
import sys
from collections.abc import MutableMapping
from pathlib import Path

#: the package whose kernels are cached
PACKAGE = Path(__file__).resolve().parent
#: the prefix of a version's directory
PREFIX = "deflect-"

__all__ = ["PACKAGE", "PREFIX", "kernel_sources_digest", "use_versioned_cache"]


def kernel_sources_digest(package: Path = PACKAGE) -> str:
    """A digest (16 hex digits) of every module under ``package`` that mentions numba: their
    paths relative to it and their contents, in path order."""
    h = hashlib.sha256()
    for path in sorted(package.rglob("*.py")):
        data = path.read_bytes()
        if b"numba" in data:
            h.update(path.relative_to(package).as_posix().encode() + b"\0")
            h.update(hashlib.sha256(data).digest())
    return h.hexdigest()[:16]


def _default_base(package: Path) -> Path:
    beside = package / "__pycache__"
    try:
        beside.mkdir(exist_ok=True)
        if os.access(beside, os.W_OK):
            return beside / "numba"
    except OSError:
        pass
    home = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(home) / "deflect" / "numba"


def use_versioned_cache(package: Path = PACKAGE,
                        environ: MutableMapping[str, str] = os.environ) -> Path:
    """Set ``NUMBA_CACHE_DIR`` in ``environ`` (and numba's config, if numba is imported
    already) to this version's directory (module docstring); returns it."""
    given = environ.get("NUMBA_CACHE_DIR")
    base = Path(given) if given else _default_base(package)
    if base.name.startswith(PREFIX):  # inherited from a deflect process: its base
        base = base.parent
    target = base / f"{PREFIX}{kernel_sources_digest(package)}"
    environ["NUMBA_CACHE_DIR"] = str(target)
    config = sys.modules.get("numba.core.config")
    if config is not None and environ is os.environ:
        config.CACHE_DIR = str(target)  # type: ignore[attr-defined]
    return target
