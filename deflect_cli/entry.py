"""The ``deflect`` console script: the CLI imported under a Ctrl-C guard, so that an interrupt
while Python loads the commands ends with one line and exit status 130, not a traceback; and
after a Ctrl-C, the errors Python can only print from finalizers ("Exception ignored in ...": a
half-built llvmlite object when the interrupt landed inside numba's code generation) stay
quiet, since the command has already said what it did."""

from __future__ import annotations

import signal
import sys
from types import FrameType
from typing import Any

_interrupted = False


def _on_sigint(signum: int, frame: FrameType | None) -> None:
    global _interrupted
    _interrupted = True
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
