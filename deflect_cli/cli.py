"""The ``deflect`` command line: the group; each command is a module of
:mod:`deflect_cli.commands`.

Exit status: 0 success, 2 usage or config error, 1 any other failure, 130 interrupted.
"""

from __future__ import annotations

import os

import click

from deflect_cli import __version__
from deflect_cli.commands.calibrate import calibrate
from deflect_cli.commands.compare import compare
from deflect_cli.commands.inspect import inspect
from deflect_cli.commands.report import report
from deflect_cli.commands.run import run
from deflect_cli.commands.simulate import simulate
from deflect_cli.commands.sweep import sweep


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="deflect")
def main() -> None:
    """Estimate a robot's effective joint angles from encoders, IMUs and markers."""
    os.environ.setdefault("MPLBACKEND", "Agg")


for _command in (run, compare, sweep, simulate, inspect, calibrate, report):
    main.add_command(_command)


if __name__ == "__main__":  # pragma: no cover
    main()
