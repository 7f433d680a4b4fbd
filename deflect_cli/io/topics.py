"""What a recording holds: every topic with its type, count, span, rate, largest gap, and the
roles it could serve in a config (encoder reference, raw IMU, IMU with orientation, marker)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import RecordingError
from .msgtypes import IMU, JOINT_STATE, POSE_TYPES, TFMESSAGE
from .sources import RecordingInfo, detect_format, one_line, open_source, recording_info

__all__ = ["TopicInfo", "list_topics"]



@dataclass(frozen=True)
class TopicInfo:
    """One topic of a recording; times are record/log times, ``roles`` what it can serve as."""

    topic: str
    msgtype: str
    count: int
    start_ns: int
    end_ns: int
    rate_hz: float
    max_gap_s: float
    roles: tuple[str, ...]
    #: the frame the data belongs to, from the first message: an IMU's header.frame_id, a
    #: TransformStamped's or Odometry's child_frame_id; empty for PoseStamped (whose header
    #: names the frame the pose is expressed in, not the tracked one)
    frame_id: str = ""


def _roles(msgtype: str, first: Any) -> tuple[str, ...]:
    if msgtype == JOINT_STATE:
        return ("reference",)
    if msgtype == IMU:
        if first is not None and first.orientation_covariance[0] != -1.0:
            return ("imu-raw", "imu-orientation")
        return ("imu-raw",)
    if msgtype in POSE_TYPES:
        return ("marker",)
    return ()


def list_topics(path: str | Path) -> tuple[RecordingInfo, list[TopicInfo]]:
    """Every topic with type, count, record-time span, mean rate, largest gap and roles."""
    p = Path(path)
    fmt = detect_format(p)
    src = open_source(p, fmt)
    try:
        times: dict[str, list[int]] = {t: [] for t in src.topics}
        try:
            for topic, t in src.log_times():
                times[topic].append(t)
        except RecordingError:
            raise
        except Exception as err:
            raise RecordingError(f"{p}: damaged recording: {one_line(err)}") from err
        out = []
        for topic in sorted(times):
            mt = src.topics[topic]
            ts = np.asarray(times[topic], dtype=np.int64)
            n = int(ts.shape[0])
            first = None
            if n and (mt == IMU or mt in POSE_TYPES) and mt != TFMESSAGE:
                try:
                    first = src.first_message(topic)
                except Exception:  # an undecodable topic simply gets no orientation role
                    first = None
            start = int(ts.min()) if n else 0
            end = int(ts.max()) if n else 0
            span = (end - start) / 1e9
            rate = (n - 1) / span if n > 1 and span > 0 else 0.0
            gap = float(np.diff(np.sort(ts)).max()) / 1e9 if n > 1 else 0.0
            frame_id = ""
            if first is not None:
                frame_id = str(first.header.frame_id if mt == IMU
                               else getattr(first, "child_frame_id", ""))
            out.append(TopicInfo(topic, mt, n, start, end, rate, gap, _roles(mt, first),
                                 frame_id.lstrip("/")))
        info = recording_info(p, src.message_count)
        return info, out
    finally:
        src.close()
