"""``deflect run`` as a library function: the filter over a prepared recording, and the tables
its report is written from (estimate, summary). Nothing here prints or writes files."""

from __future__ import annotations

import math
import platform
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from deflect_cli import __version__
from deflect_cli.angles import wrap
from deflect_cli.config import Config
from deflect_cli.errors import ConfigError, DeflectError
from deflect_cli.filter import FilterResult, FilterSettings, ParticleFilter
from deflect_cli.kinematics import RobotModel
from deflect_cli.pipeline.inputs import Inputs, prepare
from deflect_cli.sensors.base import Term

Progress = Callable[[int, int], None]


def build_terms(config: Config, robot: RobotModel) -> list[Term]:
    """Every fused sensor's likelihood terms, in registry order."""
    terms: list[Term] = []
    for kind, item in config.sensor_items():
        terms += kind.terms(item, robot)
    return terms


def filter_settings(config: Config) -> FilterSettings:
    f = config.filter
    try:
        return FilterSettings(particles=f.particles, kappa_initial=f.kappa_initial,
                              kappa_system=f.kappa_system, state=f.state,
                              resampling=f.resampling, resample_below=f.resample_below,
                              seed=f.seed, level=f.level)
    except ValueError as err:  # the schema should have caught it; still a config error
        raise ConfigError(f"filter: {err}") from err


def run_filter(config: Config, inputs: Inputs, progress: Progress | None = None,
               keep_on_interrupt: bool = False) -> FilterResult:
    """The particle filter over an aligned recording (see ParticleFilter.run): each term reads
    the observation aligned under its name."""
    terms = build_terms(config, inputs.robot)
    table = inputs.table
    pf = ParticleFilter(inputs.robot, terms, filter_settings(config))
    T = table.stamp_ns.shape[0]
    cb = None if progress is None else (lambda k: progress(k, T))
    return pf.run(table.reference, [table.obs[t.name] for t in terms], progress=cb,
                  keep_on_interrupt=keep_on_interrupt)


def estimate_frame(config: Config, inputs: Inputs, result: FilterResult) -> pd.DataFrame:
    """``estimate.csv``'s table, columns in DESIGN.md's order."""
    robot = inputs.robot
    n = result.steps  # all ticks, or those done before an interrupt
    stamps = inputs.table.stamp_ns[:n]
    cols: dict[str, Any] = {"stamp_ns": stamps.astype(np.int64),
                            "t": (stamps - stamps[0]) * 1e-9}
    mean = wrap(result.mean)
    for k, j in enumerate(robot.joints):
        cols[j] = mean[:, k]
        cols[f"{j}_lo"] = mean[:, k] + (result.lo[:, k] - result.mean[:, k])
        cols[f"{j}_hi"] = mean[:, k] + (result.hi[:, k] - result.mean[:, k])
        cols[f"{j}_ref"] = wrap(inputs.reference_held[:n, k])
    if config.report.frames:
        pos, quat = robot.batched_fk(config.report.frames)(mean)
        for i, f in enumerate(config.report.frames):
            for a, c in enumerate("xyz"):
                cols[f"{f}_{c}"] = pos[:, i, a]
            for a, c in enumerate(("qx", "qy", "qz", "qw")):
                cols[f"{f}_{c}"] = quat[:, i, a]
    cols["ess"] = result.ess
    cols["log_evidence_step"] = result.log_evidence_step
    for k, name in enumerate(result.terms):
        cols[f"loglik_{name}"] = result.loglik[:, k]
    return pd.DataFrame(cols)


def versions() -> dict[str, str]:
    out = {"deflect": __version__, "python": platform.python_version()}
    for pkg in ("numpy", "scipy", "pin", "rosbags", "mcap", "numba", "pandas"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def jsonable(v: Any) -> Any:
    """Plain JSON values (non-finite floats as strings)."""
    if isinstance(v, Mapping):
        return {str(k): jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [jsonable(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    return v


def summary_dict(config: Config, inputs: Inputs, result: FilterResult,
                 run_time_s: float) -> dict[str, Any]:
    info = inputs.info
    return {
        "deflect": __version__,
        "versions": versions(),
        "input": {"path": str(info.path), "format": info.format, "size_bytes": info.size_bytes,
                  "sha256": info.sha256, "messages": info.message_count},
        "ticks": int(inputs.table.stamp_ns.shape[0]),
        "ticks_done": result.steps,
        "interrupted": result.interrupted,
        "ticks_before_reference": inputs.ticks_before_reference,
        "streams": inputs.streams,
        "warnings": inputs.warnings,
        "collapsed_steps": result.collapsed_steps,
        "dropped_terms": result.dropped_terms,
        "log_evidence": result.log_evidence,
        # each fused term's share: Σ over ticks of its posterior-weighted mean log-likelihood
        "loglik_total": {name: float(np.sum(result.loglik[:, k]))
                         for k, name in enumerate(result.terms)},
        "ess_mean": float(np.mean(result.ess)) if result.steps else 0.0,
        "run_time_s": round(run_time_s, 3),
        "config": jsonable(config.raw),
    }


def check_finite(df: pd.DataFrame, what: str) -> None:
    """Never silently wrong: refuse to report NaN or inf."""
    num = df.select_dtypes(include=[np.number])
    bad = ~np.isfinite(num.to_numpy(dtype=float))
    if bad.any():
        cols = [c for c, b in zip(num.columns, bad.any(axis=0), strict=True) if b]
        raise DeflectError(f"{what}: non-finite values in {', '.join(cols)} (a bug: please report)")


@dataclass
class RunResult:
    """What ``deflect run`` computed: the inputs, the filter's output, and the report's tables."""

    config: Config
    inputs: Inputs
    filter: FilterResult
    estimate: pd.DataFrame
    summary: dict[str, Any]

    @property
    def interrupted(self) -> bool:
        return bool(self.summary["interrupted"])


def run(config: Config, log: str | Path, progress: Progress | None = None) -> RunResult:
    """The filter on one recording. An interrupt (Ctrl-C) while filtering keeps the ticks done:
    the result covers those and says ``interrupted``; one before the first tick propagates."""
    t0 = time.perf_counter()
    inputs = prepare(config, log)
    result = run_filter(config, inputs, progress, keep_on_interrupt=True)
    if result.steps == 0:
        raise KeyboardInterrupt
    est = estimate_frame(config, inputs, result)
    check_finite(est, "estimate.csv")
    summary = summary_dict(config, inputs, result, time.perf_counter() - t0)
    return RunResult(config, inputs, result, est, summary)
