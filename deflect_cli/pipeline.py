"""The commands as plain functions: prepare a recording, run the filter, compare methods,
evaluate a sweep cell, simulate. Nothing here prints; the CLI reports.

Stream names used throughout: ``reference``; an IMU's ``name``; a marker's ``name``. Request
names given to the reader: ``reference``, ``imu:NAME``, ``marker:NAME``, ``base:NAME`` (a
``relative_to`` stream), ``truth:joints``.
"""

from __future__ import annotations

import json
import math
import os
import platform
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from deflect_cli import __version__
from deflect_cli.angles import wrap
from deflect_cli.baselines import direct_fusion
from deflect_cli.config import Config
from deflect_cli.errors import ConfigError, DeflectError, TopicError, UsageError
from deflect_cli.filter import FilterResult, FilterSettings, ParticleFilter
from deflect_cli.imu import MadgwickSettings, madgwick
from deflect_cli.io.align import AlignedTable, align, relative_pose, tick_stamps
from deflect_cli.io.reader import StreamRequest, read_streams
from deflect_cli.io.sources import RecordingInfo
from deflect_cli.kinematics import RobotModel
from deflect_cli.sensors import FrameOrientation, FramePosition, ReferenceAngles, SensorTerm
from deflect_cli.series import JointStateSeries, PoseSeries

GROUND_TRUTH_JOINTS = "/ground_truth/joint_states"
Progress = Callable[[int, int], None]


# --------------------------------------------------------------------------- inputs


@dataclass
class Inputs:
    """A recording read, converted and aligned on the filter's ticks."""

    robot: RobotModel
    table: AlignedTable
    reference_held: np.ndarray  # (T, m) θref held over gaps (never NaN)
    info: RecordingInfo
    streams: dict[str, dict[str, Any]]
    warnings: list[str]
    truth_joints: np.ndarray | None = None  # (T, m) ground-truth θeff, NaN where missing
    truth_position: dict[str, np.ndarray] = field(default_factory=dict)  # frame -> (T, 3)
    truth_orientation: dict[str, np.ndarray] = field(default_factory=dict)  # frame -> (T, 4)
    ticks_before_reference: int = 0


def load_robot(config: Config) -> RobotModel:
    robot = RobotModel(config.robot.urdf, config.robot.joints, config.robot.hold,
                       config.robot.base_frame)
    for imu in config.imu:
        robot._check_frame(imu.frame, f"imu.{imu.name}.frame")
    for m in config.marker:
        robot._check_frame(m.frame, f"marker.{m.name}.frame")
    for f in config.report.frames:
        robot._check_frame(f, "report.frames")
    return robot


def _age_ns(seconds: float | None, default: float) -> int:
    return int(round((default if seconds is None else seconds) * 1e9))


def _requests(config: Config, truth: bool) -> list[StreamRequest]:
    src = config.time.source
    reqs = [StreamRequest("reference", config.reference.topic, "joint_states", src)]
    for imu in config.imu:
        reqs.append(StreamRequest(f"imu:{imu.name}", imu.topic, "imu",
                                  imu.time_source or src))
    for m in config.marker:
        if m.role == "truth" and not truth:
            continue
        reqs.append(StreamRequest(f"marker:{m.name}", m.topic, "pose",
                                  m.time_source or src, m.parent_frame,
                                  m.child_frame))
        if m.relative_to is not None:
            reqs.append(StreamRequest(f"base:{m.name}", m.relative_to, "pose",
                                      m.time_source or src))
    if truth:  # the simulator's truth, when the recording has it
        reqs.append(StreamRequest("truth:joints", GROUND_TRUTH_JOINTS, "joint_states", src,
                                  optional=True))
    return reqs


def _drops(c: Any) -> str:
    """'N read, dropped: reason: n, ...' for an error message."""
    why = ", ".join(f"{k}: {v}" for k, v in sorted(c.dropped.items())) or "none"
    return f"{c.read} read, dropped: {why}"


def _held(reference: np.ndarray) -> np.ndarray:
    """Forward-fill each joint's reference over NaN gaps."""
    out = np.asarray(pd.DataFrame(reference).ffill().to_numpy(), dtype=float)
    return out


def align_yaw(robot: RobotModel, pose: PoseSeries, frame: str, ref: JointStateSeries,
              col: Mapping[str, int]) -> tuple[PoseSeries, float]:
    """Rotate an IMU's orientations about the world z axis so that, at its first sample with a
    complete reference, it matches the model's frame at θref.

    A 6-axis IMU has no absolute yaw: its world frame's heading is wherever its filter started.
    After this alignment, any yaw left between the IMU and the model is drift. The rotation
    qz(δ) minimising the angle to the model is δ = 2·atan2(r_z, r_w), r = q_model ⊙ q_imu⁻¹.
    """
    from deflect_cli import quat

    valid = ~np.isnan(ref.position[:, [col[j] for j in robot.joints]]).any(axis=1)
    if not valid.any() or len(pose) == 0:
        return pose, 0.0
    i_ref = int(np.flatnonzero(valid)[0])
    t0 = ref.stamp_ns[i_ref]
    i = int(min(np.searchsorted(pose.stamp_ns, t0), len(pose) - 1))
    q_model = robot.frame_pose(ref.position[i_ref, [col[j] for j in robot.joints]], frame)[1]
    r = quat.mul(q_model, quat.conj(pose.quat_xyzw[i]))
    delta = 2.0 * np.arctan2(r[2], r[3])
    qz = np.array([0.0, 0.0, np.sin(delta / 2), np.cos(delta / 2)])
    return PoseSeries(pose.stamp_ns, pose.position, quat.mul(qz, pose.quat_xyzw)), float(delta)


def prepare(config: Config, log: str | Path, truth: bool = False) -> Inputs:
    """Read ``log`` for ``config``: decode, Madgwick stage, relative markers, align on ticks."""
    robot = load_robot(config)
    res = read_streams(log, _requests(config, truth))  # one pass over the file
    info = res.info
    series = res.series
    streams: dict[str, dict[str, Any]] = {}
    for name, c in res.counts.items():
        streams[name.split(":", 1)[-1] if name.startswith(("imu:", "marker:")) else name] = (
            c.as_dict())
    warnings = list(res.warnings)

    ref = series["reference"]
    assert isinstance(ref, JointStateSeries)
    if len(ref) == 0:
        raise TopicError(f"reference.topic {config.reference.topic}: no usable messages "
                         f"({_drops(res.counts['reference'])})")
    col = {n: i for i, n in enumerate(ref.names)}
    for j in robot.joints:
        if j not in col:
            raise TopicError(
                f"reference.topic {config.reference.topic}: joint '{j}' never appears "
                f"(joints in the messages: {', '.join(ref.names)})"
            )

    # IMU orientations: Madgwick on raw data, or the messages' own
    orientations: dict[str, PoseSeries] = {}
    interp: dict[str, str] = {}
    for imu in config.imu:
        s = series[f"imu:{imu.name}"]
        if imu.orientation == "message":
            if getattr(s, "quat_xyzw", None) is None:
                raise TopicError(
                    f"imu.{imu.name}.orientation: topic {imu.topic} carries no orientation "
                    "(orientation_covariance[0] == -1); use orientation = \"madgwick\""
                )
            orientations[imu.name] = PoseSeries(s.stamp_ns, np.full((len(s), 3), np.nan),
                                                s.quat_xyzw)  # type: ignore[union-attr,arg-type]
        else:
            if len(s) == 0:
                raise TopicError(f"imu.{imu.name}.topic {imu.topic}: no usable samples "
                                 f"({_drops(res.counts[f'imu:{imu.name}'])})")
            pose, counts = madgwick(s, MadgwickSettings(gain=imu.madgwick_gain))  # type: ignore[arg-type]
            events = {k: v for k, v in counts.dropped.items() if k.startswith("reinit")}
            if events:
                streams[imu.name]["madgwick_reinitialised"] = events
            orientations[imu.name] = pose
        interp[imu.name] = imu.interpolation
        if imu.align_yaw:
            orientations[imu.name], yaw = align_yaw(robot, orientations[imu.name], imu.frame,
                                                    ref, col)
            streams[imu.name]["yaw_alignment_deg"] = round(float(np.degrees(yaw)), 3)

    positions: dict[str, PoseSeries] = {}
    truth_poses: dict[str, PoseSeries] = {}
    for m in config.marker:
        key = f"marker:{m.name}"
        if key not in series:
            continue
        pose = series[key]  # type: ignore[assignment]
        assert isinstance(pose, PoseSeries)
        if len(pose) == 0:
            raise TopicError(f"marker.{m.name}.topic {m.topic}: no usable samples "
                             f"({_drops(res.counts[key])})")
        if m.relative_to is not None:
            base = series[f"base:{m.name}"]
            assert isinstance(base, PoseSeries)
            pose, lost = relative_pose(pose, base, _age_ns(m.max_age, config.time.max_age))
            streams[m.name]["dropped_no_base_pose"] = int(lost)
        if m.role == "truth":
            truth_poses[m.frame] = pose
        else:
            positions[m.name] = pose

    # the tick clock
    if config.time.rate_hz is not None:
        ticks = tick_stamps(int(ref.stamp_ns[0]), int(ref.stamp_ns[-1]),
                            rate_hz=config.time.rate_hz)
    else:
        tick_topic = config.time.tick
        by_topic: dict[str, np.ndarray] = {config.reference.topic: ref.stamp_ns}
        for imu in config.imu:
            by_topic.setdefault(imu.topic, orientations[imu.name].stamp_ns)
        for m in config.observed_markers:
            if m.name in positions:
                by_topic.setdefault(m.topic, positions[m.name].stamp_ns)
        if tick_topic not in by_topic:
            raise ConfigError(
                f"time.tick: '{tick_topic}' is not a configured stream "
                f"(use one of {', '.join(by_topic)}, or time.rate_hz)"
            )
        ticks = np.asarray(by_topic[tick_topic], dtype=np.int64)
    # start once every state joint has a reference value, so θref is defined at every tick
    first_seen = []
    for j in robot.joints:
        valid = np.flatnonzero(~np.isnan(ref.position[:, col[j]]))
        first_seen.append(int(ref.stamp_ns[valid[0]]) if valid.size else None)
    if any(f is None for f in first_seen):
        missing = [j for j, f in zip(robot.joints, first_seen, strict=True) if f is None]
        raise TopicError(f"reference.topic {config.reference.topic}: no value for {missing}")
    start = max(f for f in first_seen if f is not None)
    before = int(np.count_nonzero(ticks < start))
    ticks = ticks[ticks >= start]
    if ticks.size == 0:
        raise TopicError(f"{info.path}: no tick after the first complete reference message")

    max_age = {"reference": _age_ns(config.reference.max_age, config.time.max_age)}
    for imu in config.imu:
        max_age[imu.name] = _age_ns(imu.max_age, config.time.max_age)
    for m in config.marker:
        max_age[m.name] = _age_ns(m.max_age, config.time.max_age)
    groups: dict[str, dict[str, PoseSeries]] = {"latest": {}, "slerp": {}}
    for name, pose in orientations.items():
        groups[interp[name]][name] = pose
    table = align(ticks, robot.joints, ref, groups["latest"], positions, max_age, "latest")
    if groups["slerp"]:
        extra = align(ticks, robot.joints, None, groups["slerp"], {}, max_age, "slerp")
        table.orientation.update(extra.orientation)
        table.missing.update({k: v for k, v in extra.missing.items() if k != "reference"})
    for name, n in table.missing.items():
        streams.setdefault(name, {})["missing_at_tick"] = int(n)

    inputs = Inputs(robot, table, _held(table.reference), res.info, streams, warnings,
                    ticks_before_reference=before)
    if truth:
        _attach_truth(config, inputs, series, truth_poses, max_age)
    return inputs


def _attach_truth(config: Config, inputs: Inputs, series: Mapping[str, Any],
                  truth_poses: Mapping[str, PoseSeries], max_age: Mapping[str, int]) -> None:
    ticks = inputs.table.stamp_ns
    joints = inputs.robot.joints
    age = max(max_age.values())
    if "truth:joints" in series:
        t = align(ticks, joints, series["truth:joints"], {}, {}, age)
        inputs.truth_joints = t.reference
    for frame, pose in truth_poses.items():
        t = align(ticks, joints, None, {"q": pose}, {"p": pose}, age)
        inputs.truth_position[frame] = t.position["p"]
        inputs.truth_orientation[frame] = t.orientation["q"]
    if inputs.truth_joints is not None:
        # the simulator's truth joints give every frame's true pose
        frames = list(dict.fromkeys([*config.report.frames,
                                     *(m.frame for m in config.marker)]))
        frames = [f for f in frames if f not in inputs.truth_position]
        if frames:
            ok = ~np.isnan(inputs.truth_joints).any(axis=1)
            fk = inputs.robot.batched_fk(frames)
            pos = np.full((len(ticks), len(frames), 3), np.nan)
            quat = np.full((len(ticks), len(frames), 4), np.nan)
            if ok.any():
                p, q = fk(inputs.truth_joints[ok])
                pos[ok], quat[ok] = p, q
            for i, f in enumerate(frames):
                inputs.truth_position[f] = pos[:, i]
                inputs.truth_orientation[f] = quat[:, i]


# --------------------------------------------------------------------------- the filter


def build_terms(config: Config, robot: RobotModel) -> list[SensorTerm]:
    terms: list[SensorTerm] = [ReferenceAngles(robot.m, config.reference.kappa)]
    for imu in config.imu:
        M = None if imu.bingham_M is None else np.asarray(imu.bingham_M)
        try:
            terms.append(FrameOrientation(imu.name, imu.frame, imu.bingham, M))
        except ValueError as err:
            raise ConfigError(f"imu.{imu.name}: {err}") from err
    for m in config.observed_markers:
        try:
            terms.append(FramePosition(m.name, m.frame, m.covariance))
        except ValueError as err:
            raise ConfigError(f"marker.{m.name}.covariance: {err}") from err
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
    """The particle filter over an aligned recording (see ParticleFilter.run)."""
    terms = build_terms(config, inputs.robot)
    table = inputs.table
    obs: list[np.ndarray] = [table.reference]
    for t in terms[1:]:
        obs.append(table.orientation[t.name] if isinstance(t, FrameOrientation)
                   else table.position[t.name])
    pf = ParticleFilter(inputs.robot, terms, filter_settings(config))
    T = table.stamp_ns.shape[0]
    cb = None if progress is None else (lambda k: progress(k, T))
    return pf.run(table.reference, obs, progress=cb, keep_on_interrupt=keep_on_interrupt)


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
        pos, _ = robot.batched_fk(config.report.frames)(mean)
        for i, f in enumerate(config.report.frames):
            for a, c in enumerate("xyz"):
                cols[f"{f}_{c}"] = pos[:, i, a]
    cols["ess"] = result.ess
    cols["log_evidence_step"] = result.log_evidence_step
    return pd.DataFrame(cols)


def versions() -> dict[str, str]:
    out = {"deflect": __version__, "python": platform.python_version()}
    for pkg in ("numpy", "scipy", "pin", "rosbags", "mcap", "numba", "pandas"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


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
        "ess_mean": float(np.mean(result.ess)) if result.steps else 0.0,
        "run_time_s": round(run_time_s, 3),
        "config": _jsonable(config.raw),
    }


def _jsonable(v: Any) -> Any:
    if isinstance(v, Mapping):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    return v


# --------------------------------------------------------------------------- outputs


def prepare_out(out: str | Path, force: bool) -> Path:
    """The output directory: created, or refused when non-empty without ``force``."""
    p = Path(out)
    if p.exists() and not p.is_dir():
        raise UsageError(f"-o {p}: exists and is not a directory")
    if p.is_dir() and any(p.iterdir()) and not force:
        raise UsageError(f"-o {p}: directory is not empty (use --force to overwrite)")
    p.mkdir(parents=True, exist_ok=True)
    return p


def write_atomic(path: Path, data: str | bytes) -> None:
    """Write a file so that it is either complete or absent (temp file + rename)."""
    mode = "wb" if isinstance(data, bytes) else "w"
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, mode) as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def check_finite(df: pd.DataFrame, what: str) -> None:
    """Never silently wrong: refuse to write NaN or inf."""
    num = df.select_dtypes(include=[np.number])
    bad = ~np.isfinite(num.to_numpy(dtype=float))
    if bad.any():
        cols = [c for c, b in zip(num.columns, bad.any(axis=0), strict=True) if b]
        raise DeflectError(f"{what}: non-finite values in {', '.join(cols)} (a bug: please report)")


@dataclass
class RunOutcome:
    out: Path
    files: list[Path]
    summary: dict[str, Any]
    estimate: pd.DataFrame

    @property
    def interrupted(self) -> bool:
        return bool(self.summary["interrupted"])


def run(config: Config, log: str | Path, out: str | Path, *, force: bool = False,
        progress: Progress | None = None) -> RunOutcome:
    """``deflect run``: the filter on one recording, and its report in ``out``."""
    out_dir = prepare_out(out, force)
    t0 = time.perf_counter()
    inputs = prepare(config, log)
    # an interrupt during filtering keeps the ticks done: complete files for those, flagged
    result = run_filter(config, inputs, progress, keep_on_interrupt=True)
    if result.steps == 0:
        raise KeyboardInterrupt
    est = estimate_frame(config, inputs, result)
    check_finite(est, "estimate.csv")
    summary = summary_dict(config, inputs, result, time.perf_counter() - t0)
    files = [out_dir / "estimate.csv", out_dir / "summary.json", out_dir / "config.toml"]
    write_atomic(files[0], est.to_csv(index=False, float_format="%.9g"))
    write_atomic(files[1], json.dumps(summary, indent=2))
    write_atomic(files[2], config.to_toml())
    if config.report.plots:
        from deflect_cli.io.plots import plot_run

        files += plot_run(est, inputs.robot.joints, config.report.frames, out_dir / "plots")
    return RunOutcome(out_dir, files, summary, est)


# --------------------------------------------------------------------------- compare


def variant_configs(config: Config) -> list[tuple[str, Config]]:
    out = [("filter", config)]
    for v in config.variant:
        out.append((v.name, config.with_overrides(list(v.set.items()))))
    return out


def _position_errors_mm(est: np.ndarray, truth: np.ndarray) -> np.ndarray:
    return np.asarray(np.linalg.norm(est - truth, axis=-1) * 1000.0)


def _rotation_errors_deg(est_q: np.ndarray, truth_q: np.ndarray) -> np.ndarray:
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


def score(config: Config, inputs: Inputs, methods: Sequence[MethodResult]) -> pd.DataFrame:
    """``metrics.csv``: one row per method and scored frame."""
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
        for i, f in enumerate(frames or [""]):
            row: dict[str, Any] = {"method": mr.name, "frame": f}
            if frames:
                assert pos is not None and quat is not None
                e = _position_errors_mm(pos[:, i], inputs.truth_position[f])
                for stat, v in _stats(e).items():
                    row[f"position_{stat}_mm"] = v
                tq = inputs.truth_orientation.get(f)
                if tq is not None and np.isfinite(tq).any():
                    r = _rotation_errors_deg(quat[:, i], tq)
                    for stat, v in _stats(r).items():
                        row[f"orientation_{stat}_deg"] = v
            row.update(joint_err)
            if mr.log_evidence is not None:
                row["log_evidence"] = mr.log_evidence
            rows.append(row)
    return pd.DataFrame(rows)


@dataclass
class CompareOutcome:
    out: Path
    files: list[Path]
    metrics: pd.DataFrame


# keys that only change a likelihood, not what is read: variants that change nothing else reuse
# the base config's aligned inputs
_LIKELIHOOD_ONLY = {"imu": {"bingham", "bingham_M"}, "marker": {"covariance"},
                    "reference": {"kappa"}}


def _reading(cfg: Config) -> Any:
    """The parts of a config that decide what is read and how it is aligned."""
    out: dict[str, Any] = {}
    for sec in ("imu", "marker", "reference"):
        v = cfg.raw.get(sec)
        drop = _LIKELIHOOD_ONLY[sec]
        if isinstance(v, list):
            out[sec] = [{k: x for k, x in t.items() if k not in drop} for t in v]
        else:
            out[sec] = {k: x for k, x in (v or {}).items() if k not in drop}
    return out


def compare_methods(config: Config, inputs: Inputs, log: str | Path | None = None,
                    progress: Progress | None = None) -> list[MethodResult]:
    """Naive FK, direct fusion in both Euler orders, the filter and its variants.

    A variant that changes what is read (an IMU's Madgwick gain, a marker's role, ...) reads
    the recording again; one that changes only likelihoods reuses ``inputs``. Variants cannot
    change ``robot.*`` or ``time.*``: every method is scored on the same ticks.
    """
    methods = [MethodResult("naive_fk", inputs.reference_held.copy())]
    df = config.direct_fusion
    if df.joints:
        frames = {i.name: i.frame for i in config.imu}
        for order in dict.fromkeys([df.euler, "xyz", "yxz"]):
            try:
                theta = direct_fusion(inputs.robot, inputs.reference_held,
                                      inputs.table.orientation, frames, df.joints,
                                      order)  # type: ignore[arg-type]
            except ValueError as err:
                raise ConfigError(f"direct_fusion.joints: {err}") from err
            methods.append(MethodResult(f"direct_fusion_{order}", theta))
    base_reading = _reading(config)
    for name, cfg in variant_configs(config):
        own = inputs
        if _reading(cfg) != base_reading and log is not None:
            own = prepare(cfg, log)
            if not np.array_equal(own.table.stamp_ns, inputs.table.stamp_ns):
                raise ConfigError(f"variant.{name}.set: changes the ticks; variants must keep "
                                  "the base config's tick stream")
        res = run_filter(cfg, own, progress)
        methods.append(MethodResult(name, res.mean.copy(), res.log_evidence))
    return methods


def compare(config: Config, log: str | Path, out: str | Path, *, force: bool = False,
            progress: Progress | None = None) -> CompareOutcome:
    """``deflect compare``: naive FK, direct fusion and filter variants against the truth."""
    out_dir = prepare_out(out, force)
    inputs = prepare(config, log, truth=True)
    if not inputs.truth_position and inputs.truth_joints is None:
        raise UsageError(
            f"{log}: no truth to score against: add a [[marker]] with role = \"truth\" "
            f"or record {GROUND_TRUTH_JOINTS}"
        )
    methods = compare_methods(config, inputs, log, progress)
    metrics = score(config, inputs, methods)
    files = [out_dir / "metrics.csv"]
    write_atomic(files[0], metrics.to_csv(index=False, float_format="%.6g"))
    if config.report.plots:
        from deflect_cli.io.plots import plot_compare

        stamps = inputs.table.stamp_ns
        t = (stamps - stamps[0]) * 1e-9
        frame = next(iter(inputs.truth_position), None)
        errors: dict[str, np.ndarray] = {}
        if frame is not None:
            fk = inputs.robot.batched_fk([frame])
            for mr in methods:
                p, _ = fk(wrap(mr.theta))
                errors[mr.name] = _position_errors_mm(p[:, 0], inputs.truth_position[frame])
        files += plot_compare(t, errors, {mr.name: wrap(mr.theta) for mr in methods},
                              inputs.robot.joints, inputs.truth_joints, out_dir / "plots",
                              frame=frame or "end effector")
    return CompareOutcome(out_dir, files, metrics)


# --------------------------------------------------------------------------- sweep cells


def evaluate_cell(config_path: str, base_overrides: Sequence[str],
                  params: Sequence[tuple[str, Any]], log: str) -> dict[str, Any]:
    """One sweep cell: the filter with ``params`` on ``log``; the objective is the mean
    position error (mm) over the truth frames when the recording has truth, else −log evidence.
    A module-level function so that worker processes and Dask can run it."""
    from deflect_cli.config import load_config

    t0 = time.perf_counter()
    cfg = load_config(config_path, base_overrides)
    cfg = cfg.with_overrides(list(params))
    inputs = prepare(cfg, log, truth=True)
    res = run_filter(cfg, inputs)
    metrics = score(cfg, inputs, [MethodResult("filter", res.mean, res.log_evidence)])
    row: dict[str, Any] = {"log_evidence": res.log_evidence}
    has_truth = "position_mean_mm" in metrics.columns
    if has_truth:
        row["position_mean_mm"] = float(metrics["position_mean_mm"].mean())
        row["position_p95_mm"] = float(metrics["position_p95_mm"].mean())
    for c in metrics.columns:
        if c.endswith("_rms_deg"):
            row[c] = float(metrics[c].iloc[0])
    row["objective"] = row["position_mean_mm"] if has_truth else -res.log_evidence
    row["objective_kind"] = "position_mean_mm" if has_truth else "-log_evidence"
    row["run_time_s"] = round(time.perf_counter() - t0, 3)
    return row


# --------------------------------------------------------------------------- simulate


def simulate(config: Config, out: str | Path, *, duration: float | None = None,
             seed: int | None = None, gain: float | None = None, storage: str | None = None,
             force: bool = False) -> Path:
    """``deflect simulate``: write a recording of the config's robot with known truth."""
    from dataclasses import replace

    from deflect_cli.io.writer import write_recording
    from deflect_cli.simulate import SimImu, SimMarker, waypoints_from_csv
    from deflect_cli.simulate import simulate as sim_run

    robot = load_robot(config)
    settings = config.simulate
    if duration is not None:
        settings = replace(settings, duration_s=float(duration))
    if gain is not None:
        settings = replace(settings, gain=float(gain))
    if config.simulate_waypoints_csv is not None:
        settings = replace(settings, waypoints=waypoints_from_csv(
            config.simulate_waypoints_csv, joints=list(robot.joints)))
    out_p = Path(out)
    if out_p.exists():
        if not force:
            raise UsageError(f"-o {out_p}: already exists (use --force to overwrite)")
        if out_p.is_dir():
            import shutil

            shutil.rmtree(out_p)
        else:
            out_p.unlink()
    imus = [SimImu(i.name, i.topic, i.frame) for i in config.imu]
    markers = [SimMarker(m.name, m.topic, m.frame) for m in config.marker
               if m.relative_to is None]
    try:
        sim = sim_run(robot, config.reference.topic, imus, markers, settings,
                      config.filter.seed if seed is None else seed)
    except ValueError as err:
        raise ConfigError(f"simulate: {err}") from err
    return write_recording(out_p, sim.streams, storage)




# --------------------------------------------------------------------------- sweep


def sweep_evaluate(config_path: str, base_overrides: Sequence[str], cell: Any) -> dict[str, Any]:
    """The sweep engine's ``evaluate(cell)``: picklable through functools.partial."""
    return evaluate_cell(config_path, base_overrides, list(cell.params), cell.log)


@dataclass
class SweepOutcome:
    out: Path
    csv: Path
    table: pd.DataFrame
    files: list[Path]


def sweep(config_path: str | Path, logs: Sequence[str], out: str | Path, grids: Sequence[str],
          base_overrides: Sequence[str], *, random_n: int | None = None, seed: int = 0,
          workers: int | None = None, scheduler: str | None = None,
          on_row: Callable[[dict[str, Any], int, int], None] | None = None) -> SweepOutcome:
    """``deflect sweep``: every cell validated first, then evaluated in parallel, resumably."""
    import functools

    from deflect_cli.config import load_config
    from deflect_cli.io.sources import detect_format
    from deflect_cli.sweep import completed_keys, grid_cells, parse_grid, random_cells, run_sweep

    cfg = load_config(config_path, base_overrides)
    grid = parse_grid(grids)
    for log in logs:
        detect_format(log)
    cells = (random_cells(grid, random_n, seed, logs) if random_n is not None
             else grid_cells(grid, logs))
    checked: set[str] = set()
    for c in cells:  # a bad key or value fails now, before any work, with exit status 2
        k = c.key.split("|", 1)[0]
        if k not in checked:
            cfg.with_overrides(list(c.params))
            checked.add(k)
    out_dir = Path(out)
    if out_dir.exists() and not out_dir.is_dir():
        raise UsageError(f"-o {out_dir}: exists and is not a directory")
    out_dir.mkdir(parents=True, exist_ok=True)
    csv = out_dir / "sweep.csv"
    todo = len(cells) - len(completed_keys(csv) & {c.key for c in cells}) if csv.exists() \
        else len(cells)
    counter = {"done": 0}

    def row_cb(row: dict[str, Any]) -> None:
        counter["done"] += 1
        if on_row is not None:
            on_row(row, counter["done"], todo)

    evaluate = functools.partial(sweep_evaluate, str(Path(config_path).resolve()),
                                 list(base_overrides))
    table = run_sweep(cells, evaluate, csv, workers=workers, scheduler=scheduler, on_row=row_cb)
    files = [csv]
    if cfg.report.plots and len(table):
        from deflect_cli.io.plots import plot_sweep

        kinds = table.get("objective_kind")
        label = str(kinds.dropna().iloc[0]) if kinds is not None and kinds.notna().any() \
            else "objective"
        label = {"position_mean_mm": "mean truth position error (mm)",
                 "-log_evidence": "−log evidence"}.get(label, label)
        ok = table[table["status"] == "ok"] if "status" in table.columns else table
        files += plot_sweep(ok, [k for k, _ in grid], label, out_dir / "plots")
    return SweepOutcome(out_dir, csv, table, files)
