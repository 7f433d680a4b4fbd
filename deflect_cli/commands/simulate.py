"""``deflect simulate CONFIG -o LOG``: a recording of a deflected robot with known truth.

The recording and its ``LOG.truth.json`` are written all or nothing
(:func:`~deflect_cli.pipeline.simulate.write_simulation`).
"""

from __future__ import annotations

import sys
from pathlib import Path

import click

from deflect_cli.commands.common import common, existing_file, guarded, say, set_option
from deflect_cli.errors import UsageError


@click.command(short_help="Write a recording of a deflected robot with known truth.")
@click.argument("config", type=existing_file)
@click.option("-o", "--out", required=True, type=click.Path(path_type=Path),
              help="Recording to write: .bag (ROS1), .mcap (MCAP), a directory (ROS2 bag).")
@click.option("--duration", type=click.FloatRange(min=0.1), help="Seconds (simulate.duration_s).")
@click.option("--seed", type=int, help="Noise seed (default: filter.seed).")
@click.option("--gain", type=float, help="k in θeff = θref + k·g(θref) (simulate.gain; default: "
              "chosen so that the largest bend is simulate.max_bend_deg).")
@click.option("--storage", type=click.Choice(["mcap", "sqlite3"]),
              help="ROS2 bag storage when OUT is a directory (default mcap).")
@set_option
@click.option("--force", is_flag=True, help="Overwrite an existing OUT.")
@common
@guarded
def simulate(config: Path, out: Path, duration: float | None, seed: int | None,
             gain: float | None, storage: str | None, overrides: tuple[str, ...], force: bool,
             quiet: bool, debug: bool) -> None:
    """A recording of the config's robot, deflected under gravity, with ground truth."""
    from deflect_cli.config import load_config
    from deflect_cli.pipeline.simulate import simulate as run_simulation
    from deflect_cli.pipeline.simulate import truth_path, write_simulation
    from deflect_cli.simulate import BEND_WARN_DEG

    if storage is not None and out.suffix in (".bag", ".mcap"):
        raise UsageError(f"--storage {storage}: only for a ROS2 bag directory, not {out.name}")
    cfg = load_config(config, list(overrides))
    try:
        sim = run_simulation(cfg, duration=duration, seed=seed, gain=gain)
        path = write_simulation(sim, out, storage, force)
    except KeyboardInterrupt:
        click.echo(f"deflect: interrupted: nothing written to {out}"
                   + (" (the existing recording is unchanged)" if out.exists() else ""),
                   err=True)
        sys.exit(130)
    source = ("given" if sim.truth_parameters.get("gain_from") == "gain"
              else f"from simulate.max_bend_deg = {cfg.simulate.max_bend_deg:g}°")
    bends = {j: b for j, b in sim.largest_bend_deg.items() if b >= 0.01}
    say(quiet, f"gain k = {sim.gain:.4g} rad/(N·m) ({source}); largest bends: "
               + (", ".join(f"{j} {b:.2f}°" for j, b in bends.items()) or "none"))
    for j, b in sim.largest_bend_deg.items():
        if b > BEND_WARN_DEG:
            click.echo(f"deflect: warning: simulated bend of {b:.1f}° at {j} exceeds "
                       f"{BEND_WARN_DEG:g}° (not a small deflection); lower simulate.gain or "
                       "use simulate.max_bend_deg", err=True)
    say(quiet, f"wrote {path} (true parameters: {truth_path(path).name})")
