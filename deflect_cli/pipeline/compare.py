"""``deflect compare`` as a library function: naive FK, the paper's direct fusion and filter
variants on one recording, scored against its truth. Nothing here prints or writes files."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from deflect_cli import sensors
from deflect_cli.angles import wrap
from deflect_cli.baselines import direct_fusion
from deflect_cli.config import Config
from deflect_cli.errors import ConfigError, TopicError, UsageError
from deflect_cli.kinematics import RobotModel
from deflect_cli.pipeline.inputs import GROUND_TRUTH_JOINTS, Inputs, prepare
from deflect_cli.pipeline.run import Progress, build_terms, run_filter, threads_warning
from deflect_cli.pipeline.threads import side_by_side

if TYPE_CHECKING:
    import pandas as pd


def variant_configs(config: Config) -> list[tuple[str, Config]]:
    """The filter (the config itself) and each ``[[variant]]``: (method name, config)."""
    out = [("filter", config)]
    for v in config.variant:
        out.append((v.name, config.with_overrides(list(v.set.items()))))
    return out


def position_errors_mm(est: np.ndarray, truth: np.ndarray) -> np.ndarray:
    return np.asarray(np.linalg.norm(est - truth, axis=-1) * 1000.0)


def rotation_errors_deg(est_q: np.ndarray, truth_q: np.ndarray) -> np.ndarray:
    d = np.abs(np.sum(est_q * truth_q, axis=-1))
    return np.asarray(np.degrees(2.0 * np.arccos(np.clip(d, 0.0, 1.0))))


def _stats(x: np.ndarray) -> dict[str, float]:
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"mean": math.nan, "median": math.nan, "p95": math.nan, "max": math.nan}
    return {"mean": float(np.mean(x)), "median": float(np.median(x)),
            "p95": float(np.percentile(x, 95)), "max": float(np.max(x))}


@dataclass
class MethodResult:
    name: str
    theta: np.ndarray  # (T, m)
    log_evidence: float | None = None
    lo: np.ndarray | None = None  # (T, m) the filter's interval, where a method has one
    hi: np.ndarray | None = None
    level: float = 0.95
    note: str | None = None  # what the user should know about this run (threads_warning)


def score(inputs: Inputs, methods: Sequence[MethodResult]) -> pd.DataFrame:
    """``metrics.csv``: one row per method and scored frame."""
    import pandas as pd

    robot = inputs.robot
    frames = list(inputs.truth_position)
    rows = []
    for mr in methods:
        pos, quat = robot.batched_fk(frames)(wrap(mr.theta)) if frames else (None, None)
        joint_err: dict[str, float] = {}
        if inputs.truth_joints is not None:
            d = np.degrees(np.abs(wrap(mr.theta - inputs.truth_joints)))
            for k, j in enumerate(robot.joints):
                col = d[:, k][np.isfinite(d[:, k])]
                joint_err[f"{j}_rms_deg"] = (float(np.sqrt(np.mean(col ** 2))) if col.size
                                             else math.nan)
            if mr.lo is not None and mr.hi is not None:
                # interval coverage: the ticks whose truth lies in [lo, hi] (on the circle)
                truth = inputs.truth_joints
                ok = np.isfinite(truth)
                inside = np.mod(truth - mr.lo, 2 * np.pi) <= (mr.hi - mr.lo) + 1e-12
                pct = round(100 * mr.level)
                for k, j in enumerate(robot.joints):
                    n = int(ok[:, k].sum())
                    joint_err[f"{j}_coverage_{pct}"] = (
                        float(np.mean(inside[ok[:, k], k])) if n else math.nan)
        for i, f in enumerate(frames or [""]):
            row: dict[str, Any] = {"method": mr.name, "frame": f}
            if frames:
                assert pos is not None and quat is not None
                e = position_errors_mm(pos[:, i], inputs.truth_position[f])
                for stat, v in _stats(e).items():
                    row[f"position_{stat}_mm"] = v
                tq = inputs.truth_orientation.get(f)
                if tq is not None and np.isfinite(tq).any():
                    r = rotation_errors_deg(quat[:, i], tq)
                    for stat, v in _stats(r).items():
                        row[f"orientation_{stat}_deg"] = v
            row.update(joint_err)
            if mr.log_evidence is not None:
                row["log_evidence"] = mr.log_evidence
            rows.append(row)
    return pd.DataFrame(rows)


def _reading(cfg: Config) -> Any:
    """The parts of a config that decide what is read and how it is aligned: every sensor
    section without the keys its kind marks as changing only the likelihood."""
    out: dict[str, Any] = {}
    for section, k in sensors.KINDS.items():
        v = cfg.raw.get(section)
        drop = k.likelihood_keys
        if isinstance(v, list):
            out[section] = [{key: x for key, x in t.items() if key not in drop} for t in v]
        else:
            out[section] = {key: x for key, x in (v or {}).items() if key not in drop}
    return out


def fused_sensors(config: Config, robot: RobotModel) -> list[str]:
    """The sensors an ablation leaves out one at a time: every fused IMU and observed marker
    (not the encoders, which define the model's expectation)."""
    return list(dict.fromkeys(t.name for t in build_terms(config, robot)
                              if not t.encodes_reference))


def direct_fusion_note(config: Config) -> str | None:
    """Why direct fusion is not among the methods, or None when it is."""
    if config.direct_fusion.joints:
        return None
    if len(config.imu) < 1:
        return "direct fusion skipped: it needs IMUs (the config fuses none)"
    return ("direct fusion skipped: direct_fusion.joints is empty (give joint = [parent IMU or "
            "\"base\", child IMU] for the joints an IMU pair straddles; `deflect inspect "
            "--config-skeleton` proposes them)")


def compare_methods(config: Config, inputs: Inputs, log: str | Path | None = None,
                    progress: Progress | None = None, ablate: bool = False,
                    workers: int = 1) -> list[MethodResult]:
    """Naive FK, direct fusion in both Euler orders, the filter and its variants; with
    ``ablate``, the filter once more without each fused sensor (methods ``without_NAME``).

    A variant that changes what is read (an IMU's Madgwick gain, a marker's role, ...) reads
    the recording again; one that changes only likelihoods reuses ``inputs``. Variants cannot
    change ``robot.*`` or ``time.*``: every method is scored on the same ticks. ``workers``:
    filters run at a time (threads; each filter's own seed, so the same results for any
    number); ``progress`` then counts the ticks of all of them.
    """
    methods = [MethodResult("naive_fk", inputs.reference_held.copy())]
    df = config.direct_fusion
    if df.joints:
        frames = {i.name: i.frame for i in config.imu}
        orientations = {i.name: inputs.table.obs[i.name] for i in config.imu}
        for order in dict.fromkeys([df.euler, "xyz", "yxz"]):
            try:
                theta = direct_fusion(inputs.robot, inputs.reference_held, orientations,
                                      frames, df.joints, order)  # type: ignore[arg-type]
            except ValueError as err:
                raise ConfigError(f"direct_fusion.joints: {err}") from err
            methods.append(MethodResult(f"direct_fusion_{order}", theta))
    base_reading = _reading(config)
    runs: list[tuple[str, Config, tuple[str, ...]]] = [
        (name, cfg, ()) for name, cfg in variant_configs(config)]
    if ablate:
        runs += [(f"without_{sensor}", config, (sensor,))
                 for sensor in fused_sensors(config, inputs.robot)]
    stop = threading.Event()
    count = _Ticks(progress, len(inputs.table.stamp_ns), len(runs))

    def job(k: int) -> Callable[[], MethodResult]:
        name, cfg, without = runs[k]

        def one() -> MethodResult:
            own = inputs
            if _reading(cfg) != base_reading and log is not None:
                own = prepare(cfg, log)
                if not np.array_equal(own.table.stamp_ns, inputs.table.stamp_ns):
                    raise ConfigError(f"variant.{name}.set: changes the ticks; variants must "
                                      "keep the base config's tick stream")
            res = run_filter(cfg, own, count.of(k), without=without, stop=stop)
            return MethodResult(name, res.mean.copy(), res.log_evidence, res.lo.copy(),
                                res.hi.copy(), cfg.filter.level, threads_warning(cfg, res))

        return one

    return methods + side_by_side([job(k) for k in range(len(runs))], workers, stop)


class _Ticks:
    """The ticks done by several filter runs as one progress count (of ``runs`` × T)."""

    def __init__(self, progress: Progress | None, T: int, runs: int) -> None:
        self.progress = progress
        self.total = T * runs
        self.done = [0] * runs
        self.lock = threading.Lock()

    def of(self, k: int) -> Progress | None:
        if self.progress is None:
            return None

        def update(done: int, total: int) -> None:
            with self.lock:
                self.done[k] = done
                assert self.progress is not None
                self.progress(sum(self.done), self.total)

        return update


@dataclass
class CompareResult:
    """What ``deflect compare`` computed: the inputs, each method's angles, the metrics."""

    config: Config
    inputs: Inputs
    methods: list[MethodResult]
    metrics: pd.DataFrame
    # what the user should know about the methods (a baseline skipped, and why)
    notes: list[str] = field(default_factory=list)
    run_time_s: float = 0.0

    def position_errors(self) -> tuple[str | None, dict[str, np.ndarray]]:
        """The first truth frame and each method's position error there (mm) per tick."""
        frame = next(iter(self.inputs.truth_position), None)
        errors: dict[str, np.ndarray] = {}
        if frame is not None:
            fk = self.inputs.robot.batched_fk([frame])
            for mr in self.methods:
                p, _ = fk(wrap(mr.theta))
                errors[mr.name] = position_errors_mm(p[:, 0],
                                                     self.inputs.truth_position[frame])
        return frame, errors


def _check_truth_overlaps(config: Config, inputs: Inputs, log: str | Path) -> None:
    """A truth with no sample near any tick would score nothing (blank metrics): an error that
    names it, instead of a silent success."""
    frames = {m.frame: m for m in config.marker if m.role == "truth"}
    for frame, pos in inputs.truth_position.items():
        if not np.isfinite(pos).all(axis=1).any():
            m = frames.get(frame)
            what = (f"marker.{m.name} (role truth, topic {m.topic})" if m is not None
                    else f"the truth of frame {frame}")
            raise TopicError(
                f"{log}: {what}: no sample within max_age of any tick (do its stamps overlap "
                f"the ticks'? time.max_age = {config.time.max_age} s; per marker: max_age)")
    if inputs.truth_joints is not None and not np.isfinite(inputs.truth_joints).any():
        raise TopicError(f"{log}: {GROUND_TRUTH_JOINTS}: no sample within max_age of any tick")


def compare(config: Config, log: str | Path, progress: Progress | None = None,
            ablate: bool = False, workers: int = 1) -> CompareResult:
    """Naive FK, direct fusion and the filter variants on ``log``, scored against its truth
    (``ablate``, ``workers``: see :func:`compare_methods`)."""
    t0 = time.perf_counter()
    inputs = prepare(config, log, truth=True)
    if not inputs.truth_position and inputs.truth_joints is None:
        raise UsageError(
            f"{log}: no truth to score against: add a [[marker]] with role = \"truth\" "
            f"or record {GROUND_TRUTH_JOINTS}"
        )
    _check_truth_overlaps(config, inputs, log)
    methods = compare_methods(config, inputs, log, progress, ablate, workers)
    notes = [n for n in (direct_fusion_note(config),
                         *dict.fromkeys(m.note for m in methods if m.note)) if n]
    return CompareResult(config, inputs, methods, score(inputs, methods), notes,
                         time.perf_counter() - t0)
