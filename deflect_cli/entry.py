"""The ``deflect`` console script: the CLI imported under a Ctrl-C guard, so that an interrupt
while Python loads the commands ends with one line and exit status 130, not a traceback; a
Ctrl-C that lands inside numba (compiling, or loading a kernel from its cache) waits until numba
returns; and after a Ctrl-C, the errors Python can only print from finalizers ("Exception
ignored in ...") stay quiet, since the command has already said what it did."""

from __future__ import annotations

import signal
import sys
from types import FrameType
from typing import Any

_interrupted = False
_deferred = False  # a Ctrl-C waiting for numba to return


#: seconds between checks whether a deferred Ctrl-C can be raised yet
RETRY_S = 0.02


def _in_numba(frame: FrameType | None) -> bool:
    """Whether Python is inside numba or llvmlite (compiling, or loading a kernel from the
    on-disk cache): some frame of the stack belongs to one of them."""
    while frame is not None:
        if str(frame.f_globals.get("__name__", "")).startswith(("numba", "llvmlite")):
            return True
        frame = frame.f_back
    return False


def _retry(signum: int, frame: FrameType | None) -> None:
    # SIGALRM: a deferred Ctrl-C, delivered again as SIGINT to whatever handler is current
    # (this module's, or the filter's flag while it runs) once numba's code is left
    global _deferred
    if not _deferred:
        return
    if _in_numba(frame):
        signal.setitimer(signal.ITIMER_REAL, RETRY_S)
        return
    _deferred = False
    signal.raise_signal(signal.SIGINT)


def _on_sigint(signum: int, frame: FrameType | None) -> None:
    global _interrupted, _deferred
    _interrupted = True
    if not _deferred and _in_numba(frame):
        # an exception raised inside numba's compiler or cache loader can abort the process at
        # exit ("double free detected": half-built llvmlite objects), so the interrupt waits
        # until numba returns, re-checked every RETRY_S; a second Ctrl-C does not wait (a
        # kernel compiled from scratch can take a minute)
        _deferred = True
        signal.signal(signal.SIGALRM, _retry)
        signal.setitimer(signal.ITIMER_REAL, RETRY_S)
        return
    _deferred = False
    raise KeyboardInterrupt


def _unraisable(unraisable: Any) -> None:
    if _interrupted or isinstance(unraisable.exc_value, KeyboardInterrupt):
        return
    sys.__unraisablehook__(unraisable)


def main() -> None:
    signal.signal(signal.SIGINT, _on_sigint)
    sys.unraisablehook = _unraisable
    try:
        from deflect_cli.cli import main as cli
    except KeyboardInterrupt:
        sys.stderr.write("deflect: interrupted before the command started: nothing written\n")
        raise SystemExit(130) from None
    cli()
