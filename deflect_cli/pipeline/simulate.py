"""``deflect simulate`` as library functions: the config's robot simulated with known truth
(:mod:`deflect_cli.simulate`), and the recording written (:mod:`deflect_cli.io.writer`)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

from deflect_cli.config import Config
from deflect_cli.errors import ConfigError, UsageError
from deflect_cli.pipeline.inputs import load_robot
from deflect_cli.simulate import SimImu, SimMarker, Simulation, waypoints_from_csv
from deflect_cli.simulate import simulate as sim_run


def simulate(config: Config, *, duration: float | None = None, seed: int | None = None,
             gain: float | None = None) -> Simulation:
    """The config's robot, its IMUs and markers (not those relative to another marker)."""
    robot = load_robot(config)
    settings = config.simulate
    if duration is not None:
        settings = replace(settings, duration_s=float(duration))
    if gain is not None:
        settings = replace(settings, gain=float(gain))
    if config.simulate_waypoints_csv is not None:
        settings = replace(settings, waypoints=waypoints_from_csv(
            config.simulate_waypoints_csv, joints=list(robot.joints)))
    imus = [SimImu(i.name, i.topic, i.frame) for i in config.imu]
    markers = [SimMarker(m.name, m.topic, m.frame) for m in config.marker
               if m.relative_to is None]
    try:
        return sim_run(robot, config.reference.topic, imus, markers, settings,
                       config.filter.seed if seed is None else seed)
    except ValueError as err:
        raise ConfigError(f"simulate: {err}") from err


def truth_path(log: str | Path) -> Path:
    """Where ``deflect simulate`` puts a recording's true parameters: ``LOG.truth.json`` beside
    the recording (a file or a ROS2 bag directory)."""
    p = Path(log)
    return p.with_name(p.name.rstrip("/") + ".truth.json")


def read_truth(log: str | Path) -> dict[str, Any] | None:
    """The true parameters of a simulated recording (mounts, time offsets, compliance, bends),
    or None when the recording has none beside it."""
    path = truth_path(log)
    if not path.is_file():
        return None
    return dict(json.loads(path.read_text()))


def write_simulation(sim: Simulation, out: str | Path, storage: str | None = None,
                     force: bool = False) -> Path:
    """Write the simulated streams as a recording at ``out`` (``--force`` replaces one), and its
    true parameters beside it (:func:`truth_path`).

    All or nothing: both are written in a staging directory beside ``out`` and renamed into
    place together at the end (Ctrl-C held meanwhile); a failure or an interrupt leaves no
    recording and no ``.truth.json`` (a replaced recording stays as it was)."""
    from deflect_cli.io.atomic import interrupt_deferred, place, staging
    from deflect_cli.io.writer import write_recording

    out_p = Path(out)
    if out_p.exists() and not force:
        raise UsageError(f"-o {out_p}: already exists (use --force to overwrite)")
    with staging(out_p) as stage:
        rec = write_recording(stage / out_p.name, sim.streams, storage)
        truth = truth_path(rec)
        truth.write_text(json.dumps(sim.truth_parameters, indent=2))
        with interrupt_deferred():
            place(rec, out_p, replace=force)
            place(truth, truth_path(out_p), replace=True)
    return out_p
