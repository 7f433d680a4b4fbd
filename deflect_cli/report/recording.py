"""The estimate written back as recordings: ``estimate.mcap`` for Foxglove/RViz, TUM files for evo.

``estimate.mcap`` (``report.mcap``, default true) is a bare MCAP file (``ros2`` profile, ``cdr``
messages, ``ros2msg`` schemas from rosbags' Humble typestore, as :mod:`deflect_cli.io.writer`
writes recordings), one message per tick on each topic, header stamps and log times =
estimate.csv's ``stamp_ns``:

* :data:`JOINT_STATES` (``sensor_msgs/msg/JointState``): every movable joint of the model, in
  the model's order, so that a URDF viewer draws the whole robot: the state joints at θeff
  (estimate.csv's ``J``, rad), the others at their held value (``robot.q_hold``; a continuous
  joint's (cos, sin) pair as its angle atan2(sin, cos); a prismatic joint in m). Joints with
  more than two coordinates (floating, planar) cannot be a JointState entry and are left out.
* :data:`JOINT_STATES_LO` and :data:`JOINT_STATES_HI`: the same with the state joints at the
  95% interval's bounds ``J_lo``, ``J_hi``.
* ``/tf`` (``tf2_msgs/msg/TFMessage``): per tick one message with one transform per report
  frame ``F``: parent the base frame (``robot.base_frame``, or the model's root frame),
  child :data:`TF_PREFIX` + ``F``, translation ``F_x, F_y, F_z`` (m), rotation ``F_qx .. F_qw``.
  The child is prefixed because a robot_state_publisher (or Foxglove's URDF layer) fed with
  :data:`JOINT_STATES` publishes ``F`` itself under its URDF parent: the same name with two
  parents breaks the TF tree; ``deflect/F`` sits exactly on ``F`` when the two agree.

``tum/F.tum`` (``report.tum``, default false): each report frame as a TUM trajectory, the
format of evo and the TUM RGB-D benchmark: a ``#`` comment line, then one line per tick,
``timestamp tx ty tz qx qy qz qw`` separated by single spaces, the timestamp in seconds since
the epoch of the recording's clock, written exactly from the integer nanoseconds (``%d.%09d``),
positions in m in the base frame, the quaternion xyzw.

Both are written whole (a temporary file, then a rename).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Union

import numpy as np

from deflect_cli.kinematics import RobotModel
from deflect_cli.report.files import atomic_open

if TYPE_CHECKING:
    import pandas as pd

    from deflect_cli.io.mcaprows import RowBlock

#: estimate.csv's table: a DataFrame, or its columns (name -> (T,) array; ``RunResult.columns``)
Estimate = Union["pd.DataFrame", Mapping[str, Any]]

__all__ = ["JOINT_STATES", "JOINT_STATES_HI", "JOINT_STATES_LO", "TF_PREFIX", "TF_TOPIC",
           "base_frame", "joint_positions", "write_estimate_mcap", "write_tum"]

JOINT_STATES = "/deflect/joint_states"
JOINT_STATES_LO = "/deflect/joint_states_lo"
JOINT_STATES_HI = "/deflect/joint_states_hi"
TF_TOPIC = "/tf"
TF_PREFIX = "deflect/"

_JOINT_STATE = "sensor_msgs/msg/JointState"
_TFMESSAGE = "tf2_msgs/msg/TFMessage"
_QUAT = ("qx", "qy", "qz", "qw")


def base_frame(robot: RobotModel) -> str:
    """The frame estimate.csv's positions are in: ``robot.base_frame``, else the model's root
    (its first frame after Pinocchio's ``universe``)."""
    if robot.base_frame is not None:
        return robot.base_frame
    frames = robot.frame_names()
    return frames[1] if len(frames) > 1 else frames[0]


def _col(estimate: Estimate, name: str) -> np.ndarray:
    return np.asarray(estimate[name], dtype=np.float64)


def _stamps(estimate: Estimate) -> np.ndarray:
    return np.asarray(estimate["stamp_ns"], dtype=np.int64)


def _rows(estimate: Estimate) -> int:
    if isinstance(estimate, Mapping):
        return len(next(iter(estimate.values()), ()))
    return len(estimate)


def joint_positions(robot: RobotModel, estimate: Estimate,
                    suffix: str = "") -> tuple[list[str], np.ndarray]:
    """Every movable joint's name and its value per tick (T, n): the state joints from
    estimate.csv's column ``J + suffix`` (``""``, ``"_lo"``, ``"_hi"``), the others held."""
    model = robot.model
    names: list[str] = []
    cols: list[np.ndarray] = []
    T = _rows(estimate)
    state = set(robot.joints)
    for jid in range(1, model.njoints):
        name = str(model.names[jid])
        jm = model.joints[jid]
        if jm.nq not in (1, 2):
            continue  # a floating or planar joint has no JointState entry
        if name in state:
            cols.append(_col(estimate, f"{name}{suffix}"))
        else:
            q = robot.q_hold[jm.idx_q: jm.idx_q + jm.nq]
            value = float(q[0]) if jm.nq == 1 else float(np.arctan2(q[1], q[0]))
            cols.append(np.full(T, value))
        names.append(name)
    values = np.column_stack(cols) if cols else np.zeros((T, 0))
    return names, values


def _joint_state_rows(stamps: np.ndarray, names: Sequence[str], values: np.ndarray,
                      ticks: slice = slice(None)) -> np.ndarray:
    """``sensor_msgs/msg/JointState`` per tick (T, L) CDR bytes: header (stamp, frame ""),
    the names, the positions ``values`` (T, n), no velocity or effort; of ``ticks`` only."""
    from deflect_cli.io.mcaprows import CdrTemplate

    cdr = CdrTemplate()
    stamp = cdr.stamp()
    cdr.string("")
    cdr.uint32(len(names))
    for n in names:
        cdr.string(n)
    cdr.uint32(len(names))
    pos = cdr.float64s(len(names))
    cdr.uint32(0)  # velocity
    cdr.uint32(0)  # effort
    st = stamps[ticks]
    return cdr.fill(len(st), st, [stamp], [(pos, values[ticks])])


def _tf_rows(stamps: np.ndarray, parent: str,
             poses: Sequence[tuple[str, np.ndarray, np.ndarray]],
             ticks: slice = slice(None)) -> np.ndarray:
    """``tf2_msgs/msg/TFMessage`` per tick (T, L) CDR bytes: one transform per pose (child,
    positions (T, 3), quaternions xyzw (T, 4)), each stamped with the tick, parent ``parent``;
    of ``ticks`` only."""
    from deflect_cli.io.mcaprows import CdrTemplate

    cdr = CdrTemplate()
    cdr.uint32(len(poses))
    stamp_at: list[int] = []
    values: list[tuple[int, np.ndarray]] = []
    for child, p, q in poses:
        stamp_at.append(cdr.stamp())
        cdr.string(parent)
        cdr.string(child)
        values.append((cdr.float64s(3), p[ticks]))
        values.append((cdr.float64s(4), q[ticks]))
    st = stamps[ticks]
    return cdr.fill(len(st), st, stamp_at, values)


def _block(channel: int, sequence: np.ndarray, rows: Callable[..., np.ndarray]) -> RowBlock:
    """A bulk writer's block whose payloads ``rows(ticks=slice(a, b))`` makes a chunk at a
    time (their length from one tick's)."""
    from deflect_cli.io.mcaprows import RowBlock

    length = int(rows(ticks=slice(0, 1)).shape[1])
    return RowBlock(channel, length, lambda a, b: rows(ticks=slice(a, b)), sequence)


def write_estimate_mcap(path: Path, estimate: Estimate, robot: RobotModel,
                        frames: Sequence[str]) -> Path:
    """``estimate.mcap`` from estimate.csv's table (see the module docstring). The messages are
    serialised in bulk (:mod:`deflect_cli.io.mcaprows`): the same bytes as rosbags' serialiser
    and mcap's writer give, message by message."""
    from deflect_cli.io.mcaprows import JOINT_STATE_MSGDEF, TFMESSAGE_MSGDEF, write_rows

    stamps = _stamps(estimate)
    T = len(stamps)
    sequence = np.arange(1, T + 1, dtype=np.int64)
    joint_topics = [(JOINT_STATES, ""), (JOINT_STATES_LO, "_lo"), (JOINT_STATES_HI, "_hi")]
    qos = {"offered_qos_profiles": ""}
    schemas = [(_JOINT_STATE, "ros2msg", JOINT_STATE_MSGDEF.encode())]
    channels: list[tuple[str, str, int, dict[str, str]]] = []
    blocks = []
    for topic, sfx in joint_topics:
        names, values = joint_positions(robot, estimate, sfx)
        channels.append((topic, "cdr", 1, qos))
        blocks.append(_block(len(channels), sequence, functools.partial(
            _joint_state_rows, stamps, names, values)))
    if frames:
        poses = []
        for f in frames:
            p = np.column_stack([_col(estimate, f"{f}_{c}") for c in "xyz"])
            if all(f"{f}_{c}" in estimate for c in _QUAT):
                q = np.column_stack([_col(estimate, f"{f}_{c}") for c in _QUAT])
            else:  # an estimate table without orientations: identity, not a guess
                q = np.tile([0.0, 0.0, 0.0, 1.0], (T, 1))
            poses.append((TF_PREFIX + f, p, q))
        schemas.append((_TFMESSAGE, "ros2msg", TFMESSAGE_MSGDEF.encode()))
        channels.append((TF_TOPIC, "cdr", 2, qos))
        blocks.append(_block(len(channels), sequence, functools.partial(
            _tf_rows, stamps, base_frame(robot), poses)))
    with atomic_open(path, "wb") as fh:
        write_rows(fh, profile="ros2", library="deflect", schemas=schemas, channels=channels,
                   log_time=stamps, publish_time=stamps, blocks=blocks)
    return path


def tum_lines(estimate: Estimate, frame: str) -> str:
    """One report frame's TUM trajectory text (see the module docstring)."""
    stamps = _stamps(estimate)
    values = np.column_stack([_col(estimate, f"{frame}_{c}") for c in ("x", "y", "z", *_QUAT)])
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for ns, row in zip(stamps.tolist(), values, strict=True):
        sec, frac = divmod(int(ns), 1_000_000_000)
        lines.append(f"{sec}.{frac:09d} " + " ".join(f"{v:.9g}" for v in row))
    return "\n".join(lines) + "\n"


def write_tum(out_dir: Path, estimate: Estimate, frames: Sequence[str]) -> list[Path]:
    """``OUT_DIR/F.tum`` per report frame."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for f in frames:
        path = out_dir / f"{f}.tum"
        with atomic_open(path, "w", encoding="ascii") as fh:
            fh.write(tum_lines(estimate, f))
        paths.append(path)
    return paths
