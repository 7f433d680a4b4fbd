"""Decoded sensor streams as plain numeric arrays (no I/O): what readers produce, what the
simulator writes, what the Madgwick stage and the alignment consume.

Conventions: time is integer nanoseconds (``stamp_ns``, int64, sorted ascending); quaternions
are xyzw; positions in metres; angular rates in rad/s; accelerations in m/s².
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

IntArray = NDArray[np.int64]
FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class JointStateSeries:
    """``sensor_msgs/JointState`` positions (and efforts, where written or decoded).

    stamp_ns : (T,) int64
    names : joint names, the columns of ``position``
    position : (T, J) float64, NaN where a message lacked that joint
    effort : (T, J) float64 or None (N·m for revolute joints)
    """

    stamp_ns: IntArray
    names: tuple[str, ...]
    position: FloatArray
    effort: FloatArray | None = None

    def __len__(self) -> int:
        return int(self.stamp_ns.shape[0])


@dataclass(frozen=True)
class ImuSeries:
    """``sensor_msgs/Imu`` samples in the IMU's own axes.

    stamp_ns : (T,) int64
    gyro : (T, 3) rad/s
    accel : (T, 3) m/s² (specific force: reads +g upwards at rest)
    quat_xyzw : (T, 4) or None, the message's orientation where it carries one
    """

    stamp_ns: IntArray
    gyro: FloatArray
    accel: FloatArray
    quat_xyzw: FloatArray | None = None

    def __len__(self) -> int:
        return int(self.stamp_ns.shape[0])


@dataclass(frozen=True)
class PoseSeries:
    """Poses of a frame (a marker), or orientations only (``position`` NaN) from an IMU stage.

    stamp_ns : (T,) int64
    position : (T, 3) m
    quat_xyzw : (T, 4) unit, w >= 0 not required
    """

    stamp_ns: IntArray
    position: FloatArray
    quat_xyzw: FloatArray

    def __len__(self) -> int:
        return int(self.stamp_ns.shape[0])


Series = JointStateSeries | ImuSeries | PoseSeries

Interpolation = Literal["latest", "linear", "slerp", "pose", "per_column"]
#: which clock a stream is read on: its messages' header stamps or the record (log) time
TimeSource = Literal["header", "log"]


@dataclass
class ObservationSeries:
    """One sensor's observation vectors at its own stamps, before alignment on the ticks.

    stamp_ns : (n,) int64 sorted
    values : (n, k) float64, what the sensor's likelihood term reads; a row with NaN is missing
    max_age_ns : a sample older than this at a tick is missing there
    interpolation : ``"latest"`` (the latest sample at or before the tick); interpolated
        between the samples around the tick when both are within ``max_age_ns`` (else missing,
        but for a sample stamped at the tick: :mod:`deflect_cli.io.align`): ``"linear"``
        (vectors), ``"slerp"`` (xyzw quaternions), ``"pose"`` (position xyz linear, then an xyzw
        quaternion slerped); ``"per_column"`` (each column's latest non-NaN value: joint angles
        from messages that may lack some joints)
    """

    stamp_ns: IntArray
    values: FloatArray
    max_age_ns: int
    interpolation: Interpolation = "latest"

    def __len__(self) -> int:
        return int(self.stamp_ns.shape[0])


@dataclass(frozen=True)
class OutStream:
    """One topic to write.

    topic : topic name
    series : the samples; header stamps are ``series.stamp_ns``
    frame_id : header frame (parent frame for transforms / odometry / tf)
    record_ns : (T,) int64 record/log time, default the header stamps
    child_frame_id : child frame for TransformStamped / Odometry / TFMessage
    msgtype : message type override (one of the pose types for a PoseSeries)
    """

    topic: str
    series: Series
    frame_id: str = ""
    record_ns: np.ndarray | None = None
    child_frame_id: str = ""
    msgtype: str | None = None


@dataclass
class StreamCounts:
    """What happened to one stream's messages: read, kept, and dropped with reasons."""

    read: int = 0
    kept: int = 0
    dropped: dict[str, int] = field(default_factory=dict)

    def drop(self, reason: str, n: int = 1) -> None:
        if n:
            self.dropped[reason] = self.dropped.get(reason, 0) + int(n)

    def as_dict(self) -> dict[str, object]:
        return {"read": self.read, "kept": self.kept, "dropped": dict(self.dropped)}
