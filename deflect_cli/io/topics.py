"""What a recording holds: every topic with its type, count, span, rate, largest gap, and the
roles it could serve in a config (encoder reference, raw IMU, IMU with orientation, marker).

Every message of the types deflect reads (JointState, Imu, the pose types) is decoded, as
:func:`~.reader.read_streams` would: those that do not decode are counted (``undecodable``),
and an IMU's orientation is judged from all its messages (:attr:`TopicInfo.orientation`), not
the first: only a real, varying one makes the ``imu-orientation`` role. The fast path
(:mod:`.rawsource` + :mod:`.bulk`) reads what it can, rosbags the rest.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import RecordingError
from .msgtypes import IMU, JOINT_STATE, ODOMETRY, POSE_TYPES, TFMESSAGE, TRANSFORM_STAMPED
from .sources import RecordingInfo, detect_format, one_line, open_source, recording_info

__all__ = ["ORIENTATIONS", "TopicInfo", "list_topics"]

#: what an Imu topic's orientation fields hold, over all its messages: ``real`` (varying
#: values), ``constant`` (the same in every message: a placeholder), ``zeros`` (all zero or
#: non-finite), ``none`` (orientation_covariance[0] == -1: "not given")
ORIENTATIONS = ("real", "constant", "zeros", "none")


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
    #: Imu topics: one of :data:`ORIENTATIONS`; '' for other types
    orientation: str = ""
    #: messages that do not decode (of the types deflect reads)
    undecodable: int = 0
    #: Imu topics: messages with a real orientation, of those that decode
    with_orientation: int = 0
    #: JointState topics: every joint name its messages carry, in order of first appearance
    joint_names: tuple[str, ...] = ()
    #: TFMessage topics (/tf, /tf_static): every (parent, child) frame pair it carries
    tf_pairs: tuple[tuple[str, str], ...] = ()


def _decoded_types(msgtype: str) -> bool:
    return msgtype in (IMU, JOINT_STATE) or msgtype in POSE_TYPES


@dataclass
class _Summary:
    """What the messages of one topic say, gathered block by block."""

    times: list[np.ndarray] = field(default_factory=list)
    undecodable: int = 0
    decoded: int = 0
    claimed: int = 0  # Imu messages with orientation_covariance[0] != -1
    real: int = 0  # of which finite and not all zero
    q0: np.ndarray | None = None
    varies: bool = False
    frames: list[str] = field(default_factory=list)  # per decoded row, in delivery order
    rows: list[int] = field(default_factory=list)  # delivered row index of each frame entry
    joint_names: dict[str, None] = field(default_factory=dict)  # an ordered set
    tf_pairs: dict[tuple[str, str], None] = field(default_factory=dict)

    def orientations(self, cov0: np.ndarray, q: np.ndarray) -> None:
        claimed = cov0 != -1.0
        real = claimed & np.isfinite(q).all(axis=1) & (q != 0.0).any(axis=1)
        self.claimed += int(np.count_nonzero(claimed))
        self.real += int(np.count_nonzero(real))
        qr = q[real]
        if qr.shape[0]:
            if self.q0 is None:
                self.q0 = qr[0].copy()
            self.varies = self.varies or bool((qr != self.q0).any())

    def orientation(self) -> str:
        if self.real == 0:
            return "zeros" if self.claimed else "none"
        if not self.varies and self.real >= 2:
            return "constant"
        return "real"


def _add_pairs(s: _Summary, frames: Any, parent: Any, child: Any) -> None:
    """The distinct (parent, child) pairs of a TFTable's transforms into ``s.tf_pairs``."""
    if len(parent) == 0:
        return
    codes = np.unique(np.stack([parent, child], axis=1), axis=0)
    for a, b in codes.tolist():
        s.tf_pairs[(frames[a].lstrip("/"), frames[b].lstrip("/"))] = None


def _frame_of(msgtype: str, m: Any) -> str:
    if msgtype == IMU:
        return str(m.header.frame_id)
    if msgtype in (TRANSFORM_STAMPED, ODOMETRY):
        return str(m.child_frame_id)
    return ""


def _table_frames(msgtype: str, table: Any) -> list[str]:
    """Per ok row of a bulk table, the frame :func:`_frame_of` gives."""
    ok = np.asarray(table.ok)
    if msgtype == IMU:
        idx = np.asarray(table.frame_id)[ok]
    elif msgtype in (TRANSFORM_STAMPED, ODOMETRY):
        idx = np.asarray(table.child_frame_id)[ok]
    else:
        return [""] * int(np.count_nonzero(ok))
    return [table.frames[i] for i in idx.tolist()]


def _roles(msgtype: str, orientation: str) -> tuple[str, ...]:
    if msgtype == JOINT_STATE:
        return ("reference",)
    if msgtype == IMU:
        return ("imu-raw", "imu-orientation") if orientation == "real" else ("imu-raw",)
    if msgtype in POSE_TYPES:
        return ("marker",)
    return ()


def _fast(p: Path, fmt: str, sums: dict[str, _Summary]) -> tuple[Any, set[str]] | None:
    """Log times of every topic and the bulk-decodable topics' messages; None when the fast
    path cannot read the file. Returns (the raw recording, topics still to decode)."""
    from .bulk import BULK_TYPES, decode_bulk
    from .rawsource import RawSourceError, open_raw
    from .reader import standard_definition

    try:
        rec = open_raw(p)
    except RawSourceError:
        return None
    ros1 = fmt == "ros1"

    def bulk_ok(t: str) -> bool:
        mt = rec.topics[t]
        enc, text = rec.definitions.get(t, ("", ""))
        return mt in BULK_TYPES and standard_definition(mt, ros1 or enc == "ros1msg", enc, text,
                                                        rec.md5.get(t, ""))

    decode = {t for t, mt in rec.topics.items() if _decoded_types(mt) and bulk_ok(t)}
    delivered: dict[str, int] = {}

    def sink(topic: str, msgtype: str, raw_ros1: bool, data: Any, log_ns: Any) -> None:
        s = sums.setdefault(topic, _Summary())
        s.times.append(np.asarray(log_ns, dtype=np.int64))
        base = delivered.get(topic, 0)
        delivered[topic] = base + len(data)
        if topic not in decode:
            return
        table: Any = decode_bulk(msgtype, data, raw_ros1)
        ok = np.asarray(table.ok)
        s.undecodable += int(np.count_nonzero(~ok))
        s.decoded += int(np.count_nonzero(ok))
        if msgtype == IMU:
            s.orientations(np.asarray(table.orientation_covariance)[ok, 0],
                           np.asarray(table.orientation)[ok])
        elif msgtype == JOINT_STATE:
            for lay in np.unique(np.asarray(table.layout)[ok]).tolist():
                s.joint_names.update(dict.fromkeys(table.layouts[lay]))
        elif msgtype == TFMESSAGE:
            _add_pairs(s, table.frames, np.asarray(table.frame_id),
                       np.asarray(table.child_frame_id))
            return  # a TFMessage has no one frame of its own
        rows = (base + np.flatnonzero(ok)).tolist()
        s.frames += _table_frames(msgtype, table)
        s.rows += rows

    try:
        ranks = rec.stream(set(rec.topics), sink)
    except RawSourceError:
        sums.clear()
        return None
    for topic, rank in ranks.items():
        s = sums.get(topic)
        if s is None or not s.rows:
            continue
        order = np.argsort(rank[np.asarray(s.rows)], kind="stable")
        s.frames = [s.frames[int(order[0])]]
        s.rows = []
    return rec, {t for t, mt in rec.topics.items() if _decoded_types(mt)} - decode


def list_topics(path: str | Path, *, fast: bool | None = None) -> tuple[RecordingInfo,
                                                                        list[TopicInfo]]:
    """Every topic with type, count, record-time span, mean rate, largest gap, roles, and what
    its messages hold (undecodable ones; an IMU's orientation, judged from all of them).

    ``fast``: as :func:`~.reader.read_streams` (default: the fast path where it applies)."""
    from .reader import _fast_default

    p = Path(path)
    fmt = detect_format(p)
    sums: dict[str, _Summary] = {}
    got = _fast(p, fmt, sums) if (fast if fast is not None else _fast_default()) else None
    if got is not None:
        rec, rest = got
        topics = dict(rec.topics)
        count = rec.message_count
        if rest:
            src = open_source(p, fmt)
            try:
                _decode_slow(p, src, rest, sums)
            finally:
                src.close()
    else:
        src = open_source(p, fmt)
        try:
            topics = dict(src.topics)
            try:
                logged: dict[str, list[int]] = {t: [] for t in src.topics}
                for topic, t in src.log_times():
                    logged[topic].append(t)
            except RecordingError:
                raise
            except Exception as err:
                raise RecordingError(f"{p}: damaged recording: {one_line(err)}") from err
            for topic, tl in logged.items():
                sums.setdefault(topic, _Summary()).times.append(np.asarray(tl, dtype=np.int64))
            _decode_slow(p, src, {t for t, mt in topics.items() if _decoded_types(mt)}, sums)
            count = src.message_count
        finally:
            src.close()
    out = []
    for topic in sorted(topics):
        mt = topics[topic]
        s = sums.get(topic, _Summary())
        ts = np.concatenate(s.times) if s.times else np.zeros(0, np.int64)
        n = int(ts.shape[0])
        start = int(ts.min()) if n else 0
        end = int(ts.max()) if n else 0
        span = (end - start) / 1e9
        rate = (n - 1) / span if n > 1 and span > 0 else 0.0
        gap = float(np.diff(np.sort(ts)).max()) / 1e9 if n > 1 else 0.0
        orient = s.orientation() if mt == IMU else ""
        frame = s.frames[0] if s.frames else ""
        out.append(TopicInfo(topic, mt, n, start, end, rate, gap, _roles(mt, orient),
                             frame.lstrip("/"), orient, s.undecodable,
                             s.real if mt == IMU else 0, tuple(s.joint_names),
                             tuple(s.tf_pairs)))
    return recording_info(p, count), out


def _decode_slow(p: Path, src: Any, topics: set[str], sums: dict[str, _Summary]) -> None:
    """Decode ``topics`` message by message (rosbags), into their summaries."""
    if not topics:
        return
    try:
        for topic, mt, _log, m in src.messages(topics):
            s = sums.setdefault(topic, _Summary())
            if m is None:
                s.undecodable += 1
                continue
            s.decoded += 1
            if mt == IMU:
                q = m.orientation
                s.orientations(np.array([float(m.orientation_covariance[0])]),
                               np.array([[q.x, q.y, q.z, q.w]], dtype=np.float64))
            elif mt == JOINT_STATE:
                s.joint_names.update(dict.fromkeys(str(n) for n in m.name))
            elif mt == TFMESSAGE:
                for tr in m.transforms:
                    s.tf_pairs[(str(tr.header.frame_id).lstrip("/"),
                                str(tr.child_frame_id).lstrip("/"))] = None
                continue
            if not s.frames:
                s.frames.append(_frame_of(mt, m))
    except RecordingError:
        raise
    except Exception as err:
        raise RecordingError(f"{p}: damaged recording: {one_line(err)}") from err
