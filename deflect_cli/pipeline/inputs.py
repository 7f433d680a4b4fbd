"""A recording prepared for the filter: read, each sensor's observations, ticks, alignment, truth.

:func:`prepare` runs these named steps:

1. :func:`read_recording` — every sensor kind's streams (and the truth streams) in one pass;
2. :func:`observe` — each configured sensor, in registry order, turns its series into an
   observation series (the reference first; IMUs through their attitude stage; markers,
   relative to a base marker where configured);
3. :func:`tick_clock` — the ticks: a stream's stamps or a fixed rate, from the first complete
   reference on;
4. :func:`~deflect_cli.io.align.align` — every observation on the ticks;
5. :func:`attach_truth` — ground truth on the same ticks, when scoring.

Nothing here prints or writes.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from deflect_cli.config import Config
from deflect_cli.errors import ConfigError, ModelError, TopicError
from deflect_cli.io.align import AlignedTable, align, tick_stamps
from deflect_cli.io.reader import ReadResult, StreamRequest, read_streams
from deflect_cli.io.sources import RecordingInfo
from deflect_cli.kinematics import RobotModel
from deflect_cli.sensors.base import PrepareContext
from deflect_cli.series import JointStateSeries, ObservationSeries, PoseSeries

GROUND_TRUTH_JOINTS = "/ground_truth/joint_states"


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
    # each sensor's observation series before alignment (its own stamps)
    observations: dict[str, ObservationSeries] = field(default_factory=dict)

    @functools.cached_property
    def gravity(self) -> np.ndarray:
        """g(θref) per tick (T, m), Pinocchio's generalised gravity at the held reference:
        computed once, for every filter run on these inputs (compare's several)."""
        return self.robot.gravities(self.reference_held)


def load_robot(config: Config) -> RobotModel:
    """The config's robot, with every frame a sensor or the report names checked."""
    robot = RobotModel(config.robot.urdf, config.robot.joints, config.robot.hold,
                       config.robot.base_frame)
    for kind, item in config.sensor_items():
        for frame, where in kind.frames(item):
            robot._check_frame(frame, where)
    for f in config.report.frames:
        robot._check_frame(f, "report.frames")
    return robot


#: a left-out joint whose recorded value spans more than this (rad) moved: said so
MOVED_RAD = math.radians(1.0)


def hold_recorded(config: Config, robot: RobotModel, read: ReadResult) -> RobotModel:
    """The model's movable joints that are not state joints and have no ``robot.hold`` value
    but that the reference JointState carries are held at their recorded median (instead of
    the URDF's neutral value, which would put the robot where it never was), with a warning
    that names them (and those that moved during the recording)."""
    ref = read.series.get("reference")
    if not isinstance(ref, JointStateSeries):
        return robot
    names = set(robot.model.names[1:])
    skip = set(robot.joints) | set(config.robot.hold)
    recorded: dict[str, float] = {}
    moved: list[str] = []
    for k, n in enumerate(ref.names):
        if n in skip or n not in names or robot.model.joints[robot.model.getJointId(n)].nq != 1:
            continue
        v = ref.position[:, k]
        v = v[np.isfinite(v)]
        if v.size == 0:
            continue
        recorded[n] = float(np.median(v))
        if float(np.ptp(v)) > MOVED_RAD:
            moved.append(f"{n} ({math.degrees(float(np.ptp(v))):.1f}°)")
    if not recorded:
        return robot
    try:
        held = RobotModel(config.robot.urdf, config.robot.joints,
                          {**config.robot.hold, **recorded}, config.robot.base_frame)
    except ModelError:  # e.g. a mimic joint, which follows its master: keep the neutral
        return robot
    text = ", ".join(f"{n} = {v:.4g}" for n, v in recorded.items())
    line = (f"robot.joints leaves out {', '.join(recorded)}, which {config.reference.topic} "
            f"carries: held at their recorded median ({text}); set robot.hold to choose")
    if moved:
        line += f"; these moved during the recording (add them to robot.joints): " \
                f"{', '.join(moved)}"
    read.warnings.append(line)
    return held


def _summary_name(request: str) -> str:
    """A stream's name in the summary: the sensor's name for ``section:NAME`` requests."""
    section, _, name = request.partition(":")
    from deflect_cli import sensors

    return name if name and section in sensors.KINDS else request


def read_recording(config: Config, log: str | Path, truth: bool,
                   truth_optional: bool = False) -> ReadResult:
    """Step 1: every configured sensor's streams (and, for scoring, the truth streams: the
    configured truth markers, required unless ``truth_optional``, and the simulator's truth
    joints where the recording has them)."""
    requests: list[StreamRequest] = []
    for kind, item in config.sensor_items():
        requests += kind.requests(item, config, truth)
    if truth_optional:
        requests = [replace(r, optional=True) if r.truth else r for r in requests]
    if truth:  # the simulator's truth, when the recording has it
        requests.append(StreamRequest("truth:joints", GROUND_TRUTH_JOINTS, "joint_states",
                                      config.time.source, optional=True))
    return read_streams(log, requests)


def observe(config: Config, robot: RobotModel, read: ReadResult, truth: bool) -> PrepareContext:
    """Step 2: each sensor's observation series, in registry order (the reference first)."""
    ctx = PrepareContext(config, robot, read, truth, warnings=list(read.warnings))
    for name, c in read.counts.items():
        ctx.streams[_summary_name(name)] = c.as_dict()
    for kind, item in config.sensor_items():
        kind.prepare(item, ctx)
    return ctx


def tick_clock(config: Config, ctx: PrepareContext, info: RecordingInfo) -> tuple[np.ndarray, int]:
    """Step 3: the ticks, from the first complete reference on; and how many came before."""
    ref = ctx.reference
    assert ref is not None
    if config.time.rate_hz is not None:
        ticks = tick_stamps(int(ref.stamp_ns[0]), int(ref.stamp_ns[-1]),
                            rate_hz=config.time.rate_hz)
    else:
        if config.time.tick not in ctx.tick_streams:
            raise ConfigError(
                f"time.tick: '{config.time.tick}' is not a configured stream "
                f"(use one of {', '.join(ctx.tick_streams)}, or time.rate_hz)"
            )
        ticks = np.asarray(ctx.tick_streams[config.time.tick], dtype=np.int64)
    # start once every state joint has a reference value, so θref is defined at every tick
    col = {n: i for i, n in enumerate(ref.names)}
    first_seen = []
    for j in ctx.robot.joints:
        valid = np.flatnonzero(~np.isnan(ref.position[:, col[j]]))
        first_seen.append(int(ref.stamp_ns[valid[0]]) if valid.size else None)
    if any(f is None for f in first_seen):
        missing = [j for j, f in zip(ctx.robot.joints, first_seen, strict=True) if f is None]
        raise TopicError(f"reference.topic {config.reference.topic}: no value for {missing}")
    start = max(f for f in first_seen if f is not None)
    before = int(np.count_nonzero(ticks < start))
    ticks = ticks[ticks >= start]
    if ticks.size == 0:
        raise TopicError(f"{info.path}: no tick after the first complete reference message")
    return window(config, ticks, int(ref.stamp_ns[0]), info), before


def window(config: Config, ticks: np.ndarray, origin_ns: int, info: RecordingInfo) -> np.ndarray:
    """The ticks inside ``time.start``/``time.end`` (relative to ``origin_ns``, the first
    reference message, or absolute stamps; see :data:`~deflect_cli.config.WINDOW_ABSOLUTE_S`).
    The attitude stages still see the whole recording (their start-up stays outside)."""
    from deflect_cli.config import WINDOW_ABSOLUTE_S

    t = config.time
    if t.start is None and t.end is None:
        return ticks

    def stamp(v: float) -> int:
        return int(round(v * 1e9)) if v >= WINDOW_ABSOLUTE_S else origin_ns + int(round(v * 1e9))

    lo = stamp(t.start) if t.start is not None else np.iinfo(np.int64).min
    hi = stamp(t.end) if t.end is not None else np.iinfo(np.int64).max
    if lo >= hi:
        raise ConfigError(f"time.start = {t.start} is not before time.end = {t.end}")
    out = ticks[(ticks >= lo) & (ticks <= hi)]
    if out.size < 2:
        span = (int(ticks[-1]) - origin_ns) * 1e-9
        raise ConfigError(
            f"time.start/time.end: [{t.start}, {t.end}] holds {out.size} tick(s) of {info.path} "
            f"(its ticks run from {(int(ticks[0]) - origin_ns) * 1e-9:.2f} to {span:.2f} s after "
            f"the first reference message, {origin_ns * 1e-9:.3f} s since the epoch)")
    return out


def _held(reference: np.ndarray) -> np.ndarray:
    """Forward-fill each joint's reference over NaN gaps (leading NaN stay NaN): each entry
    takes the row of the latest finite value of its column at or before it."""
    a = np.asarray(reference, dtype=float)
    if a.ndim != 2 or a.size == 0:
        return a.copy()
    rows = np.where(np.isnan(a), 0, np.arange(a.shape[0])[:, None])
    np.maximum.accumulate(rows, axis=0, out=rows)
    return np.asarray(np.take_along_axis(a, rows, axis=0))


def prepare(config: Config, log: str | Path, truth: bool = False,
            truth_optional: bool = False) -> Inputs:
    """Read ``log`` for ``config`` and align every sensor on the filter's ticks (the steps in
    the module docstring). ``truth``: also read and align the truth streams, for scoring
    (``truth_optional``: where the recording has them)."""
    robot = load_robot(config)
    read = read_recording(config, log, truth, truth_optional)
    robot = hold_recorded(config, robot, read)
    ctx = observe(config, robot, read, truth)
    ticks, before = tick_clock(config, ctx, read.info)
    table = align(ticks, robot.joints, ctx.observations)
    for name, n in table.missing.items():
        ctx.stream(name)["missing_at_tick"] = int(n)
    inputs = Inputs(robot, table, _held(table.reference), read.info, ctx.streams, ctx.warnings,
                    ticks_before_reference=before, observations=dict(ctx.observations))
    if truth:
        attach_truth(config, inputs, read, ctx)
    return inputs


def attach_truth(config: Config, inputs: Inputs, read: ReadResult, ctx: PrepareContext) -> None:
    """Step 5: truth joints (the simulator's) and truth poses (``role = "truth"`` markers, and
    every sensor and report frame by FK of the truth joints) on the ticks."""
    ticks = inputs.table.stamp_ns
    joints = inputs.robot.joints
    # the most lenient of the sensors' ages: truth is looked up as generously as any sensor
    age = max(ctx.age_ns(getattr(item, "max_age", None)) for _, item in config.sensor_items())
    if "truth:joints" in read.series:
        js = read.series["truth:joints"]
        col = {n: i for i, n in enumerate(js.names)}  # type: ignore[union-attr]
        values = np.full((len(js), len(joints)), np.nan)
        for k, j in enumerate(joints):
            if j in col:
                values[:, k] = js.position[:, col[j]]  # type: ignore[union-attr]
        t = align(ticks, joints, {"j": ObservationSeries(js.stamp_ns, values, age,
                                                         "per_column")})
        inputs.truth_joints = t.obs["j"]
    for frame, pose in ctx.truth_poses.items():
        t = align(ticks, joints, {"p": _pose_obs(pose, age)})
        inputs.truth_position[frame] = t.obs["p"][:, :3]
        inputs.truth_orientation[frame] = t.obs["p"][:, 3:]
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


def _pose_obs(pose: PoseSeries, age: int) -> ObservationSeries:
    return ObservationSeries(pose.stamp_ns, np.concatenate([pose.position, pose.quat_xyzw], 1),
                             age)
