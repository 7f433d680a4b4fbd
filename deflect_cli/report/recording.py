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

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from deflect_cli.kinematics import RobotModel
from deflect_cli.report.files import atomic_open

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


def joint_positions(robot: RobotModel, estimate: pd.DataFrame,
                    suffix: str = "") -> tuple[list[str], np.ndarray]:
    """Every movable joint's name and its value per tick (T, n): the state joints from
    estimate.csv's column ``J + suffix`` (``""``, ``"_lo"``, ``"_hi"``), the others held."""
    model = robot.model
    names: list[str] = []
    cols: list[np.ndarray] = []
    T = len(estimate)
    state = set(robot.joints)
    for jid in range(1, model.njoints):
        name = str(model.names[jid])
        jm = model.joints[jid]
        if jm.nq not in (1, 2):
            continue  # a floating or planar joint has no JointState entry
        if name in state:
            cols.append(estimate[f"{name}{suffix}"].to_numpy(dtype=np.float64))
        else:
            q = robot.q_hold[jm.idx_q: jm.idx_q + jm.nq]
            value = float(q[0]) if jm.nq == 1 else float(np.arctan2(q[1], q[0]))
            cols.append(np.full(T, value))
        names.append(name)
    values = np.column_stack(cols) if cols else np.zeros((T, 0))
    return names, values


def _stamp(ts: Any, ns: int) -> Any:
    return ts.types["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000,
                                                  nanosec=ns % 1_000_000_000)


def write_estimate_mcap(path: Path, estimate: pd.DataFrame, robot: RobotModel,
                        frames: Sequence[str]) -> Path:
    """``estimate.mcap`` from estimate.csv's table (see the module docstring)."""
    from mcap.writer import CompressionType, Writer

    from deflect_cli.io.writer import typestore_for

    ts = typestore_for(False)
    T_ = ts.types
    Header = T_["std_msgs/msg/Header"]
    JS = T_[_JOINT_STATE]
    TFM = T_[_TFMESSAGE]
    TS = T_["geometry_msgs/msg/TransformStamped"]
    Transform = T_["geometry_msgs/msg/Transform"]
    Vector3 = T_["geometry_msgs/msg/Vector3"]
    Quaternion = T_["geometry_msgs/msg/Quaternion"]
    stamps = estimate["stamp_ns"].to_numpy(dtype=np.int64)
    empty = np.zeros(0, dtype=np.float64)
    joint_topics = [(JOINT_STATES, ""), (JOINT_STATES_LO, "_lo"), (JOINT_STATES_HI, "_hi")]
    joints = [(topic, *joint_positions(robot, estimate, sfx)) for topic, sfx in joint_topics]
    parent = base_frame(robot)
    poses = []
    for f in frames:
        p = estimate[[f"{f}_{c}" for c in "xyz"]].to_numpy(dtype=np.float64)
        if all(f"{f}_{c}" in estimate.columns for c in _QUAT):
            q = estimate[[f"{f}_{c}" for c in _QUAT]].to_numpy(dtype=np.float64)
        else:  # an estimate table without orientations: identity, not a guess
            q = np.tile([0.0, 0.0, 0.0, 1.0], (len(estimate), 1))
        poses.append((TF_PREFIX + f, p, q))

    with atomic_open(path, "wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD, chunk_size=1024 * 1024)
        w.start(profile="ros2", library="deflect")
        schema: dict[str, int] = {}
        for mt in (_JOINT_STATE, *([_TFMESSAGE] if frames else [])):
            text = ts.generate_msgdef(mt, ros_version=2)[0]
            schema[mt] = w.register_schema(mt, "ros2msg", text.encode())
        qos = {"offered_qos_profiles": ""}
        js_chans = [w.register_channel(topic, "cdr", schema[_JOINT_STATE], metadata=qos)
                    for topic, _, _ in joints]
        tf_chan = (w.register_channel(TF_TOPIC, "cdr", schema[_TFMESSAGE], metadata=qos)
                   if frames else None)
        for i, ns in enumerate(stamps.tolist()):
            t = _stamp(ts, ns)
            for k, (_, names, values) in enumerate(joints):
                msg = JS(header=Header(stamp=t, frame_id=""), name=names,
                         position=np.ascontiguousarray(values[i]), velocity=empty,
                         effort=empty)
                w.add_message(js_chans[k], log_time=ns, publish_time=ns, sequence=i + 1,
                              data=bytes(ts.serialize_cdr(msg, _JOINT_STATE)))
            if tf_chan is not None:
                transforms = [
                    TS(header=Header(stamp=t, frame_id=parent), child_frame_id=child,
                       transform=Transform(
                           translation=Vector3(x=float(p[i, 0]), y=float(p[i, 1]),
                                               z=float(p[i, 2])),
                           rotation=Quaternion(x=float(q[i, 0]), y=float(q[i, 1]),
                                               z=float(q[i, 2]), w=float(q[i, 3]))))
                    for child, p, q in poses]
                w.add_message(tf_chan, log_time=ns, publish_time=ns, sequence=i + 1,
                              data=bytes(ts.serialize_cdr(TFM(transforms=transforms),
                                                          _TFMESSAGE)))
        w.finish()
    return path


def tum_lines(estimate: pd.DataFrame, frame: str) -> str:
    """One report frame's TUM trajectory text (see the module docstring)."""
    stamps = estimate["stamp_ns"].to_numpy(dtype=np.int64)
    cols = [f"{frame}_{c}" for c in ("x", "y", "z", *_QUAT)]
    values = estimate[cols].to_numpy(dtype=np.float64)
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for ns, row in zip(stamps.tolist(), values, strict=True):
        sec, frac = divmod(int(ns), 1_000_000_000)
        lines.append(f"{sec}.{frac:09d} " + " ".join(f"{v:.9g}" for v in row))
    return "\n".join(lines) + "\n"


def write_tum(out_dir: Path, estimate: pd.DataFrame, frames: Sequence[str]) -> list[Path]:
    """``OUT_DIR/F.tum`` per report frame."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for f in frames:
        path = out_dir / f"{f}.tum"
        with atomic_open(path, "w", encoding="ascii") as fh:
            fh.write(tum_lines(estimate, f))
        paths.append(path)
    return paths
