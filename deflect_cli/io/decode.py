"""Messages to numbers: one decoder per kind of stream, and the cleaning every stream gets.

A decoder is chosen by the name a :class:`~deflect_cli.io.reader.StreamRequest` gives
(``joint_states``, ``imu``, ``pose``; :data:`DECODERS`, extensible with
:func:`register_decoder`). It accepts the message types it lists, collects each message's header
and log time, a drop reason ('' = usable) and its numbers, and at the end returns a series of
:mod:`deflect_cli.series` cleaned by :func:`clean`.

Cleaning: samples with zero stamps, backward jumps of the stream's time against arrival order,
exact duplicates, non-finite values, zero-norm quaternions and zero accelerations are dropped and
counted in :class:`~deflect_cli.series.StreamCounts` (reasons ``zero_stamp``, ``backward_jump``,
``duplicate``, ``nan``, ``zero_quaternion``, ``zero_accel``, ``bad_length``, ``other_frame``);
never silently used. Quaternions are xyzw, renormalised when their norm is off by more than 1e-9.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from array import array
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from ..errors import TopicError
from ..series import ImuSeries, JointStateSeries, PoseSeries, Series, StreamCounts
from .msgtypes import (
    IMU,
    JOINT_STATE,
    ODOMETRY,
    POSE_COV_STAMPED,
    POSE_STAMPED,
    POSE_TYPES,
    TRANSFORM_STAMPED,
)

if TYPE_CHECKING:
    from .reader import StreamRequest

__all__ = ["DECODERS", "Decoder", "clean", "pose_reason", "register_decoder", "strip_frame",
           "unit_quat"]


class Decoder(ABC):
    """Collects one stream's messages: header and log times, a per-message drop reason
    ('' = usable) and numbers; :meth:`finish` returns the cleaned series."""

    #: the message types this decoder accepts
    msgtypes: ClassVar[tuple[str, ...]] = ()

    def __init__(self, req: StreamRequest) -> None:
        self.req = req
        self.t_header = array("q")
        self.t_log = array("q")
        self.reason: list[str] = []

    def _stamp(self, header: Any, log_ns: int, reason: str) -> None:
        st = header.stamp
        self.t_header.append(int(st.sec) * 1_000_000_000 + int(st.nanosec))
        self.t_log.append(log_ns)
        self.reason.append(reason)

    def times(self) -> np.ndarray:
        src = self.t_header if self.req.time_source == "header" else self.t_log
        return np.frombuffer(src, dtype=np.int64).copy()

    @abstractmethod
    def add(self, msgtype: str, log_ns: int, m: Any) -> None:
        """Take one deserialised message of one of :attr:`msgtypes`."""

    @abstractmethod
    def finish(self, counts: StreamCounts, warnings: list[str]) -> Series:
        """The stream's series, cleaned; drops counted in ``counts``."""


class JointStateDecoder(Decoder):
    """Joint positions packed flat: a layout id per message (one layout per distinct name list)
    and the values in one ``array('d')``, so memory grows like the final (T, J) table, not
    with a Python object per message. ``field`` names the array read (``position``; a
    subclass may read ``effort`` or ``velocity``)."""

    msgtypes = (JOINT_STATE,)
    field: ClassVar[str] = "position"

    def __init__(self, req: StreamRequest) -> None:
        super().__init__(req)
        self.names: dict[str, int] = {}
        self.layouts: list[np.ndarray] = []  # column indices of each distinct name list
        self._layout_of: dict[tuple[str, ...], int] = {}
        self.layout = array("q")  # per message: its layout, or -1 when unusable
        self.flat = array("d")

    def add(self, msgtype: str, log_ns: int, m: Any) -> None:
        names = tuple(m.name)
        if not names:
            raise TopicError(
                f"topic {self.req.topic}: a sensor_msgs/JointState message with an empty name "
                "list; the reference needs named joints"
            )
        pos = getattr(m, self.field)
        lay = self._layout_of.get(names)
        if lay is None:
            for n in names:
                self.names.setdefault(n, len(self.names))
            lay = self._layout_of[names] = len(self.layouts)
            self.layouts.append(np.array([self.names[n] for n in names], dtype=np.int64))
        reason = ""
        if len(pos) != len(names):
            reason = "bad_length"
        elif not np.isfinite(pos).all():
            reason = "nan"
        self._stamp(m.header, log_ns, reason)
        if reason:
            self.layout.append(-1)
        else:
            self.layout.append(lay)
            self.flat.frombytes(np.asarray(pos, dtype=np.float64).tobytes())

    def values(self) -> np.ndarray:
        lay = np.frombuffer(self.layout, dtype=np.int64) if len(self.layout) else np.zeros(
            0, np.int64)
        flat = np.frombuffer(self.flat, dtype=np.float64) if len(self.flat) else np.zeros(0)
        sizes = np.array([c.shape[0] for c in self.layouts] + [0], dtype=np.int64)
        lengths = sizes[lay]  # layout -1 picks the trailing 0
        offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]]) if lay.size else lengths
        out = np.full((lay.shape[0], len(self.names)), np.nan)
        for k, cols in enumerate(self.layouts):
            rows = np.flatnonzero(lay == k)
            if rows.size:
                out[rows[:, None], cols[None, :]] = flat[offsets[rows][:, None]
                                                         + np.arange(cols.shape[0])]
        return out

    def finish(self, counts: StreamCounts, warnings: list[str]) -> JointStateSeries:
        t = self.times()
        v = self.values()
        idx = clean(t, v, self.reason, counts)
        return JointStateSeries(t[idx], tuple(self.names), v[idx])


class ImuDecoder(Decoder):
    msgtypes = (IMU,)

    def __init__(self, req: StreamRequest) -> None:
        super().__init__(req)
        self.vals = array("d")
        self.has_q: list[bool] = []

    def add(self, msgtype: str, log_ns: int, m: Any) -> None:
        g, a, q = m.angular_velocity, m.linear_acceleration, m.orientation
        has_q = bool(m.orientation_covariance[0] != -1.0)
        v = (g.x, g.y, g.z, a.x, a.y, a.z, q.x, q.y, q.z, q.w)
        reason = ""
        if not all(math.isfinite(x) for x in (v if has_q else v[:6])):
            reason = "nan"
        elif a.x == 0.0 and a.y == 0.0 and a.z == 0.0:
            reason = "zero_accel"
        elif has_q and q.x == 0.0 and q.y == 0.0 and q.z == 0.0 and q.w == 0.0:
            reason = "zero_quaternion"
        self._stamp(m.header, log_ns, reason)
        self.vals.extend(v)
        self.has_q.append(has_q)

    def values(self) -> np.ndarray:
        return np.frombuffer(self.vals, dtype=np.float64).reshape(-1, 10).copy()

    def finish(self, counts: StreamCounts, warnings: list[str]) -> ImuSeries:
        t = self.times()
        v = self.values()
        idx = clean(t, v, self.reason, counts)
        has_q = np.asarray(self.has_q, dtype=bool)[idx]
        q: np.ndarray | None = None
        if has_q.any():
            q = unit_quat(v[idx, 6:10])
            if not has_q.all():
                q[~has_q] = np.nan
                warnings.append(
                    f"topic {self.req.topic}: {int((~has_q).sum())} of {has_q.shape[0]} Imu "
                    "messages carry no orientation (NaN rows in quat_xyzw)"
                )
        return ImuSeries(t[idx], v[idx, 0:3], v[idx, 3:6], q)


def _pose_of(msgtype: str, m: Any) -> tuple[Any, str, Any, Any]:
    """header, child frame, position-like, quaternion of a single-pose message."""
    if msgtype == POSE_STAMPED:
        return m.header, "", m.pose.position, m.pose.orientation
    if msgtype == POSE_COV_STAMPED:
        return m.header, "", m.pose.pose.position, m.pose.pose.orientation
    if msgtype == ODOMETRY:
        return m.header, m.child_frame_id, m.pose.pose.position, m.pose.pose.orientation
    tr = m.transform
    return m.header, m.child_frame_id, tr.translation, tr.rotation


def pose_reason(v: tuple[float, ...]) -> str:
    if not all(math.isfinite(x) for x in v):
        return "nan"
    if v[3] == 0.0 and v[4] == 0.0 and v[5] == 0.0 and v[6] == 0.0:
        return "zero_quaternion"
    return ""


class PoseDecoder(Decoder):
    msgtypes = POSE_TYPES

    def __init__(self, req: StreamRequest) -> None:
        super().__init__(req)
        self.vals = array("d")

    def add(self, msgtype: str, log_ns: int, m: Any) -> None:
        header, child, p, q = _pose_of(msgtype, m)
        v = (p.x, p.y, p.z, q.x, q.y, q.z, q.w)
        reason = pose_reason(v)
        r = self.req
        if (r.parent_frame is not None
                and strip_frame(header.frame_id) != strip_frame(r.parent_frame)) or (
            r.child_frame is not None
            and msgtype in (ODOMETRY, TRANSFORM_STAMPED)
            and strip_frame(child) != strip_frame(r.child_frame)
        ):
            reason = "other_frame"
        self._stamp(header, log_ns, reason)
        self.vals.extend(v)

    def values(self) -> np.ndarray:
        return np.frombuffer(self.vals, dtype=np.float64).reshape(-1, 7).copy()

    def finish(self, counts: StreamCounts, warnings: list[str]) -> PoseSeries:
        t = self.times()
        v = self.values()
        idx = clean(t, v, self.reason, counts)
        return PoseSeries(t[idx], v[idx, 0:3], unit_quat(v[idx, 3:7]))




def strip_frame(frame: str) -> str:
    """A frame id without its leading slash (ROS1 style ``/base`` equals ``base``)."""
    return frame.lstrip("/")


def clean(
    t: np.ndarray, values: np.ndarray, reason: Sequence[str], counts: StreamCounts
) -> np.ndarray:
    """Indices of the kept samples, sorted by ``t``; drops counted in ``counts``.

    t : (N,) int64 chosen times in arrival order; values : (N, K); reason : (N,) prior reasons
    """
    n = t.shape[0]
    counts.read += n
    why = np.asarray(reason, dtype=object).reshape(n)
    ok = why == ""
    zero = ok & (t == 0)
    why[zero] = "zero_stamp"
    ok &= ~zero
    if n:
        lowest = np.iinfo(np.int64).min
        run = np.maximum.accumulate(np.where(ok, t, lowest))
        prev = np.concatenate([[lowest], run[:-1]])
        back = ok & (t < prev)
        why[back] = "backward_jump"
        ok &= ~back
    idx = np.flatnonzero(ok)
    idx = idx[np.argsort(t[idx], kind="stable")]
    if idx.shape[0] > 1:
        a, b = values[idx[1:]], values[idx[:-1]]
        same = ((a == b) | (np.isnan(a) & np.isnan(b))).all(axis=1) & (t[idx[1:]] == t[idx[:-1]])
        dup = idx[1:][same]
        why[dup] = "duplicate"
        idx = np.concatenate([idx[:1], idx[1:][~same]])
    for r in ("nan", "zero_quaternion", "zero_accel", "zero_stamp", "backward_jump", "duplicate",
              "bad_length", "other_frame"):
        counts.drop(r, int(np.count_nonzero(why == r)))
    counts.kept += int(idx.shape[0])
    return idx


def unit_quat(q: np.ndarray) -> np.ndarray:
    if q.shape[0] == 0:
        return q
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    off = np.abs(norm - 1.0) > 1e-9
    if off.any():
        q = np.where(off, q / np.where(norm == 0, 1.0, norm), q)
    return q


#: decoders by the name a StreamRequest gives
DECODERS: dict[str, type[Decoder]] = {
    "joint_states": JointStateDecoder,
    "imu": ImuDecoder,
    "pose": PoseDecoder,
}


def register_decoder(name: str, decoder: type[Decoder]) -> None:
    """Make ``decoder`` available to stream requests as ``name`` (a new kind of sensor's
    messages); an existing name is an error."""
    if name in DECODERS and DECODERS[name] is not decoder:
        raise ValueError(f"decoder {name!r} exists already")
    DECODERS[name] = decoder
