"""``deflect inspect LOG``: a recording's topics, and a starting config for it."""

from __future__ import annotations

from pathlib import Path

import click

from deflect_cli.commands.common import common, guarded, log_path
from deflect_cli.errors import UsageError


@click.command(short_help="List a recording's topics and what they can serve as.")
@click.argument("log", type=log_path)
@click.option("--config-skeleton", is_flag=True, help="Print a starting config for this log.")
@click.option("--urdf", help="URDF path or shipped robot name (for --config-skeleton).")
@common
@guarded
def inspect(log: Path, config_skeleton: bool, urdf: str | None, quiet: bool,
            debug: bool) -> None:
    """Topics, types, counts, rates, time span, gaps; which could serve as encoder, IMU, marker."""
    from deflect_cli.io.topics import list_topics
    from deflect_cli.pipeline.inspect import config_skeleton as skeleton
    from deflect_cli.pipeline.inspect import format_topics

    info, topics = list_topics(log)
    if not config_skeleton:
        click.echo(format_topics(info, topics))
        return
    if urdf is None:
        raise UsageError("--config-skeleton needs --urdf PATH (or a shipped robot name)")
    from deflect_cli.kinematics import joint_chains, revolute_joints, urdf_frames

    click.echo(skeleton(topics, urdf, revolute_joints(urdf), urdf_frames(urdf),
                        joint_chains(urdf)))
