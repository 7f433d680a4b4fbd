"""The ``deflect`` console script: the CLI imported under a Ctrl-C guard, so that an interrupt
while Python loads the commands ends with one line and exit status 130, not a traceback."""

from __future__ import annotations

import sys


def main() -> None:
    try:
        from deflect_cli.cli import main as cli
    except KeyboardInterrupt:
        sys.stderr.write("deflect: interrupted before the command started: nothing written\n")
        raise SystemExit(130) from None
    cli()
