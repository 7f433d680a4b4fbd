"""Messages to numbers: one decoder per kind of stream, and the cleaning every stream gets.

A decoder is chosen by the name a :class:`~deflect_cli.io.reader.StreamRequest` gives
(``joint_states``, ``imu``, ``pose``; :data:`DECODERS`, extensible with
:func:`register_decoder`). It accepts the message types it lists and collects, per message, the
header and log times, a drop reason ('' = usable) and its numbers, in one of two ways that give
the same arrays: :meth:`Decoder.add` takes one deserialised message (rosbags' objects), and
:meth:`Decoder.add_bulk` a table of many (:func:`~deflect_cli.io.bulk.decode_bulk`, the fast
path) for the types in its ``bulk_types``. A subclass that overrides ``add`` but not
``add_bulk`` is read message by message (:meth:`Decoder.takes_bulk`). Blocks may arrive out of
the recording's order: the reader then sets :attr:`Decoder.arrival` (each row's rank in
rosbags' order) and the rows are put in that order before cleaning. At the end
:meth:`Decoder.finish` returns a series of :mod:`deflect_cli.series` cleaned by :func:`clean`.

Drop reasons (:class:`~deflect_cli.series.StreamCounts`), never silently used:

* per message: ``nan`` (a non-finite value), ``zero_quaternion`` (a pose's), ``zero_accel``,
  ``implausible`` (an IMU reading beyond |ω| = 100 rad/s or |a| = 490 m/s² = 50 g: no
  MEMS IMU measures that, a corrupted sample does), ``bad_length``, ``duplicate_joint`` (a
  JointState naming a joint twice with different values; equal copies are used once),
  ``other_frame``; ``undecodable`` (counted by the reader);
* by time (:func:`clean`): ``zero_stamp``; ``outlier_stamp``, a stamp far from its neighbours
  (see :func:`outlier_stamps`), so that one bad stamp costs one sample, not the rest of the
  stream; ``backward_jump``, earlier than a sample that arrived before it; ``duplicate``, the
  same stamp and the same values as another sample; ``conflicting_stamp``, the same stamp and
  different values (every such sample: which one is right cannot be told).

An IMU orientation that is all zeros or the same in every message (a raw IMU's placeholder, as
imu_tools' drivers publish with covariance 0) is read as no orientation (NaN rows, or
``quat_xyzw`` None), never as a measurement, and never drops the sample; likewise a non-finite
one. A stream whose chosen times are (nearly) all equal is refused (TopicError) with the other
time source suggested. Quaternions are xyzw, renormalised when their norm is off by more than
1e-9.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from array import array
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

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

__all__ = ["DECODERS", "REASONS", "Column", "Decoder", "clean", "degenerate_times",
           "outlier_stamps", "pose_reason", "pose_reasons", "reason_code", "register_decoder",
           "strip_frame", "unit_quat"]

#: an IMU reading beyond these is ``implausible``: rad/s, m/s² (50 g)
MAX_GYRO = 100.0
MAX_ACCEL = 490.0
#: outlier stamps: half-window (samples) and thresholds (in median periods, with a floor in ns)
OUTLIER_WINDOW = 10
OUTLIER_PERIODS = 100
OUTLIER_MIN_NS = 1_000_000_000
LATENCY_PERIODS = 1000
LATENCY_MIN_NS = 60_000_000_000

#: drop reasons by code (0: usable); rows keep a one-byte code, :func:`reason_code` adds one
REASONS: list[str] = ["", "nan", "zero_quaternion", "zero_accel", "implausible", "bad_length",
                      "duplicate_joint", "other_frame", "zero_stamp", "outlier_stamp",
                      "backward_jump", "duplicate", "conflicting_stamp"]
_CODES = {r: i for i, r in enumerate(REASONS)}


def reason_code(reason: str) -> int:
    """The code of a drop reason ('' is 0), a new one registered on first use."""
    code = _CODES.get(reason)
    if code is None:
        if len(REASONS) >= 255:
            raise ValueError(f"too many drop reasons (adding {reason!r})")
        code = _CODES[reason] = len(REASONS)
        REASONS.append(reason)
    return code


def _codes(reason: Sequence[str] | np.ndarray) -> np.ndarray:
    """Codes (uint8) of reasons given as codes or as strings."""
    arr = np.asarray(reason)
    if arr.dtype.kind in "iu":
        return arr.astype(np.uint8)
    return np.array([reason_code(str(r)) for r in arr.reshape(-1)], dtype=np.uint8)


NAN, ZERO_Q, ZERO_ACCEL, IMPLAUSIBLE, BAD_LENGTH, DUP_JOINT, OTHER_FRAME = range(1, 8)
ZERO_STAMP, OUTLIER, BACKWARD, DUPLICATE, CONFLICT = range(8, 13)


class Column:
    """One per-row column of a decoder: values appended one by one (an ``array.array``, for
    the message-by-message path) or in numpy blocks (the bulk path), read back as one array
    (``width`` values per row)."""

    def __init__(self, typecode: str, width: int = 1) -> None:
        self.typecode = typecode
        self.width = width
        self.dtype = np.dtype({"q": np.int64, "d": np.float64, "B": np.uint8}[typecode])
        self._items: array[Any] = array(typecode)
        self._blocks: list[np.ndarray] = []
        self._n = 0  # elements in blocks
        #: the array one-by-one values go to (its ``append``/``extend``; hot paths bind them)
        self.items: array[Any] = self._items

    def append(self, x: Any) -> None:
        self._items.append(x)

    def extend(self, xs: Any) -> None:
        self._items.extend(xs)

    def block(self, a: np.ndarray) -> None:
        """Append a block of rows (any shape with ``width`` values per row)."""
        if len(self._items):  # keep the order of what came one by one
            self._blocks.append(np.frombuffer(self._items, dtype=self.dtype).copy())
            self._n += len(self._items)
            self._items = self.items = array(self.typecode)
        a = np.ascontiguousarray(a, dtype=self.dtype).reshape(-1)
        self._blocks.append(a)
        self._n += a.shape[0]

    def __len__(self) -> int:
        return (self._n + len(self._items)) // self.width

    def array(self) -> np.ndarray:
        """Every value, in order: (rows,) or (rows, width). The column keeps this array (do
        not write into it): asking again costs nothing."""
        parts = self._blocks + ([np.frombuffer(self._items, dtype=self.dtype).copy()]
                                if len(self._items) else [])
        out = (np.concatenate(parts) if len(parts) > 1 else parts[0] if parts
               else np.zeros(0, dtype=self.dtype))
        self._blocks, self._n = [out], out.shape[0]
        self._items = self.items = array(self.typecode)
        return out.reshape(-1, self.width) if self.width > 1 else out

    def clear(self) -> None:
        """Drop every value (the memory goes once the series is made)."""
        self._items = self.items = array(self.typecode)
        self._blocks, self._n = [], 0


class Decoder(ABC):
    """Collects one stream's messages: header and log times, a per-message drop reason
    ('' = usable) and numbers; :meth:`finish` returns the cleaned series."""

    #: the message types this decoder accepts
    msgtypes: ClassVar[tuple[str, ...]] = ()
    #: the message types :meth:`add_bulk` takes (as :func:`~.bulk.decode_bulk` tables)
    bulk_types: ClassVar[tuple[str, ...]] = ()

    def __init__(self, req: StreamRequest) -> None:
        self.req = req
        self.t_header = Column("q")
        self.t_log = Column("q")
        self.reason = Column("B")  # per row: a code of REASONS (0: usable)
        #: messages that did not deserialise (counted by the reader as ``undecodable``)
        self.undecodable = 0
        #: per row, its rank in the recording's order; None when rows arrived in that order
        self.arrival: np.ndarray | None = None

    def _stamp(self, header: Any, log_ns: int, reason: str) -> None:
        st = header.stamp
        self.t_header.items.append(int(st.sec) * 1_000_000_000 + int(st.nanosec))
        self.t_log.items.append(log_ns)
        self.reason.items.append(_CODES[reason] if reason in _CODES else reason_code(reason))

    def _stamps(self, stamp_ns: np.ndarray, log_ns: np.ndarray, reason: np.ndarray) -> None:
        """Many rows' times and reason codes at once (the bulk path)."""
        self.t_header.block(stamp_ns)
        self.t_log.block(log_ns)
        self.reason.block(reason)

    def usable(self) -> np.ndarray:
        """(rows,) bool: no drop reason so far."""
        return self.reason.array() == 0

    @classmethod
    def takes_bulk(cls, msgtype: str) -> bool:
        """Whether :meth:`add_bulk` reads ``msgtype`` for this class: it is in ``bulk_types``
        and ``add_bulk`` is defined no higher in the class tree than ``add`` (a subclass that
        changes ``add`` alone is read message by message)."""
        if msgtype not in cls.bulk_types:
            return False

        def owner(name: str) -> type:
            return next(k for k in cls.__mro__ if name in vars(k))

        return issubclass(owner("add_bulk"), owner("add"))

    def times(self) -> np.ndarray:
        src = self.t_header if self.req.time_source == "header" else self.t_log
        return src.array().copy()

    def release(self) -> None:
        """Drop the collected rows (after :meth:`finish`: the series has what it needs)."""
        for v in vars(self).values():
            if isinstance(v, Column):
                v.clear()

    @abstractmethod
    def add(self, msgtype: str, log_ns: int, m: Any) -> None:
        """Take one deserialised message of one of :attr:`msgtypes`."""

    def add_bulk(self, table: Any, log_ns: np.ndarray) -> None:
        """Take a :func:`~.bulk.decode_bulk` table of one of :attr:`bulk_types` and its
        messages' log times; rows not ``ok`` are counted in :attr:`undecodable`."""
        raise NotImplementedError(f"{type(self).__name__} reads messages one by one")

    @abstractmethod
    def finish(self, counts: StreamCounts, warnings: list[str]) -> Series:
        """The stream's series, cleaned; drops counted in ``counts``."""

    # ------------------------------------------------------------------ shared by finish

    def _order(self) -> np.ndarray | None:
        """The permutation that puts rows in the recording's order, or None (already are)."""
        if self.arrival is None:
            return None
        rank = np.asarray(self.arrival)
        if rank.shape[0] < 2 or bool((np.diff(rank) > 0).all()):
            return None
        return np.argsort(rank, kind="stable")

    def _clean(self, values: np.ndarray, counts: StreamCounts, partial: bool = False
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(chosen times, values, kept indices): the rows in the recording's order, the time
        refusal of degenerate times (:func:`degenerate_times`), then :func:`clean`."""
        th, tl, why = self.t_header.array(), self.t_log.array(), self.reason.array()
        perm = self._order()
        if perm is not None:
            th, tl, why, values = th[perm], tl[perm], why[perm], values[perm]
        header = self.req.time_source == "header"
        t = (th if header else tl).copy()
        # the latency test judges header stamps against log times: only when headers are used
        idx = clean(t, values, why, counts, t_header=th if header else None,
                    t_log=tl if header else None, partial=partial,
                    degenerate=lambda n, k: degenerate_times(n, k, self.req))
        return t, values, idx


def degenerate_times(n: int, distinct: int, req: StreamRequest) -> None:
    """Refuse a stream whose chosen times are (nearly) all equal: at most one distinct time per
    100 usable samples (a recorder that wrote one log time for everything, a driver that never
    set its stamps); :func:`clean` calls it with the counts."""
    which = "header stamps" if req.time_source == "header" else "log (record) times"
    other = "log" if req.time_source == "header" else "header"
    raise TopicError(
        f"topic {req.topic}: its {n} messages have {distinct} distinct {which}; the filter needs "
        f"one time per sample: read it with time.source = \"{other}\" (or the stream's "
        f"time_source = \"{other}\")"
    )


# --------------------------------------------------------------------------------------------
# joint states


@dataclass(frozen=True)
class _Layout:
    """One distinct name list: ``cols`` (k,) the columns of its distinct names, ``take`` (k,)
    the position of each one's first copy in the message, ``dups`` (d, 2) positions (later
    copy, first copy) of repeated names, ``size`` the list's length."""

    cols: np.ndarray
    take: np.ndarray
    dups: np.ndarray
    size: int


class JointStateDecoder(Decoder):
    """Joint positions packed flat: a layout id per message (one layout per distinct name list)
    and the values of usable messages in one ``array('d')``, so memory grows like the final
    (T, J) table, not with a Python object per message. ``field`` names the array read
    (``position``; a subclass may read ``effort`` or ``velocity``)."""

    msgtypes = (JOINT_STATE,)
    bulk_types = (JOINT_STATE,)
    field: ClassVar[str] = "position"

    def __init__(self, req: StreamRequest) -> None:
        super().__init__(req)
        self.names: dict[str, int] = {}
        self.layouts: list[_Layout] = []
        self.layout_names: list[tuple[str, ...]] = []
        self._layout_of: dict[tuple[str, ...], int] = {}
        self.layout = Column("q")  # per message: its layout (usable or not)
        self.flat = Column("d")  # usable messages' values, distinct names only
        self.agreeing_copies = 0  # messages naming a joint twice with equal values

    def _layout_id(self, names: tuple[str, ...]) -> int:
        lay = self._layout_of.get(names)
        if lay is not None:
            return lay
        if not names:
            raise TopicError(
                f"topic {self.req.topic}: a sensor_msgs/JointState message with an empty name "
                "list; the reference needs named joints"
            )
        first: dict[str, int] = {}
        dups = []
        for i, n in enumerate(names):
            if n in first:
                dups.append((i, first[n]))
            else:
                first[n] = i
            self.names.setdefault(n, len(self.names))
        lay = self._layout_of[names] = len(self.layouts)
        self.layouts.append(_Layout(
            np.array([self.names[n] for n in first], dtype=np.int64),
            np.array(list(first.values()), dtype=np.int64),
            np.array(dups, dtype=np.int64).reshape(-1, 2), len(names)))
        self.layout_names.append(names)
        return lay

    def _reasons(self, lay: _Layout, vals: np.ndarray) -> np.ndarray:
        """Reason codes of rows ``vals`` (r, size) of one layout: nan, duplicate_joint or 0."""
        why = np.zeros(vals.shape[0], dtype=np.uint8)
        nan = ~np.isfinite(vals).all(axis=1)
        why[nan] = NAN
        if lay.dups.shape[0]:
            differ = (vals[:, lay.dups[:, 0]] != vals[:, lay.dups[:, 1]]).any(axis=1)
            why[differ & ~nan] = DUP_JOINT
            self.agreeing_copies += int(np.count_nonzero(~differ & ~nan))
        return why

    def add(self, msgtype: str, log_ns: int, m: Any) -> None:
        names = tuple(m.name)
        k = self._layout_of.get(names)
        if k is None:
            k = self._layout_id(names)
        lay = self.layouts[k]
        vals = np.asarray(getattr(m, self.field), dtype=np.float64)
        if vals.shape[0] != lay.size:
            reason = "bad_length"
        elif lay.dups.shape[0]:
            reason = REASONS[int(self._reasons(lay, vals[None, :])[0])]
        else:
            reason = "" if np.isfinite(vals).all() else "nan"
        self._stamp(m.header, log_ns, reason)
        self.layout.items.append(k)
        if not reason:
            self.flat.items.frombytes((vals[lay.take] if lay.dups.shape[0] else vals).tobytes())

    def add_bulk(self, table: Any, log_ns: np.ndarray) -> None:
        ok = np.asarray(table.ok, dtype=bool)
        self.undecodable += int(np.count_nonzero(~ok))
        rows = np.flatnonzero(ok)
        if rows.size == 0:
            return
        lut = np.array([self._layout_id(tuple(n)) for n in table.layouts], dtype=np.int64)
        ids = lut[np.asarray(table.layout)[rows]]
        lens_all = np.asarray(getattr(table, f"{self.field}_len"), dtype=np.int64)
        flat = np.asarray(getattr(table, self.field), dtype=np.float64)
        starts = _starts(lens_all)[rows]
        lens = lens_all[rows]
        sizes = np.array([x.size for x in self.layouts], dtype=np.int64)[ids]
        kdist = np.array([x.cols.shape[0] for x in self.layouts], dtype=np.int64)
        why = np.zeros(rows.size, dtype=np.uint8)
        why[lens != sizes] = BAD_LENGTH
        good = lens == sizes
        parts: list[tuple[np.ndarray, np.ndarray]] = []  # (row positions, values (r, k))
        for k in np.unique(ids[good]).tolist():
            lay = self.layouts[k]
            rr = np.flatnonzero(good & (ids == k))
            vals = flat[starts[rr][:, None] + np.arange(lay.size)]
            why[rr] = self._reasons(lay, vals)
            keep = why[rr] == 0
            parts.append((rr[keep], vals[keep][:, lay.take]))
        usable = why == 0
        out = np.empty(int(kdist[ids][usable].sum()))
        off = np.cumsum(np.where(usable, kdist[ids], 0)) - np.where(usable, kdist[ids], 0)
        for rr, vals in parts:
            out[off[rr][:, None] + np.arange(vals.shape[1])] = vals
        self._stamps(np.asarray(table.stamp_ns)[rows], np.asarray(log_ns)[rows], why)
        self.layout.block(ids)
        self.flat.block(out)

    def values(self) -> np.ndarray:
        lay = self.layout.array()
        flat = self.flat.array()
        usable = self.usable()
        kdist = np.array([x.cols.shape[0] for x in self.layouts] + [0], dtype=np.int64)
        lengths = np.where(usable, kdist[lay], 0)
        offsets = np.cumsum(lengths) - lengths
        out = np.full((lay.shape[0], len(self.names)), np.nan)
        for k, layout in enumerate(self.layouts):
            rows = np.flatnonzero((lay == k) & usable)
            if rows.size:
                out[rows[:, None], layout.cols[None, :]] = flat[offsets[rows][:, None]
                                                                + np.arange(layout.cols.shape[0])]
        return out

    def _names_order(self, perm: np.ndarray | None) -> np.ndarray:
        """Columns in order of first appearance in the recording's order."""
        if perm is None or not len(self.layout):
            return np.arange(len(self.names))
        lay = self.layout.array()[perm]
        _, first = np.unique(lay, return_index=True)
        seen: dict[str, None] = {}
        for k in lay[np.sort(first)].tolist():
            for n in self.layout_names[k]:
                seen.setdefault(n, None)
        return np.array([self.names[n] for n in seen], dtype=np.int64)

    def finish(self, counts: StreamCounts, warnings: list[str]) -> JointStateSeries:
        cols = self._names_order(self._order())
        v = self.values()[:, cols]
        names = tuple(list(self.names)[c] for c in cols.tolist())
        t, v, idx = self._clean(v, counts, partial=True)
        if self.agreeing_copies:
            warnings.append(f"topic {self.req.topic}: {self.agreeing_copies} JointState messages "
                            "name a joint twice with equal values (each used once)")
        return JointStateSeries(t[idx], names, v[idx])


def _starts(lengths: np.ndarray) -> np.ndarray:
    out = np.zeros(lengths.shape[0], dtype=np.int64)
    if lengths.shape[0] > 1:
        np.cumsum(lengths[:-1], out=out[1:])
    return out


# --------------------------------------------------------------------------------------------
# IMUs


def _ok_rows(dec: Decoder, table: Any) -> slice | np.ndarray | None:
    """The rows of a bulk table that decoded (a slice when all did), the others counted as
    undecodable; None when none did."""
    ok = np.asarray(table.ok, dtype=bool)
    bad = int(ok.shape[0] - np.count_nonzero(ok))
    dec.undecodable += bad
    if bad == 0:
        return slice(None) if ok.shape[0] else None
    rows = np.flatnonzero(ok)
    return rows if rows.size else None


class ImuDecoder(Decoder):
    """Gyro, accelerometer and the orientation where the messages carry a real one (see the
    module docstring); rows of 11 numbers: gyro 3, accel 3, quaternion 4 (NaN where none),
    1.0 where it has one."""

    msgtypes = (IMU,)
    bulk_types = (IMU,)

    def __init__(self, req: StreamRequest) -> None:
        super().__init__(req)
        self.vals = Column("d", 11)

    def add(self, msgtype: str, log_ns: int, m: Any) -> None:
        g, a, q = m.angular_velocity, m.linear_acceleration, m.orientation
        gx, gy, gz, ax, ay, az = g.x, g.y, g.z, a.x, a.y, a.z
        qx, qy, qz, qw = q.x, q.y, q.z, q.w
        fin = math.isfinite
        reason = ""  # as bulk.imu_rows, for one message
        if not (fin(gx) and fin(gy) and fin(gz) and fin(ax) and fin(ay) and fin(az)):
            reason = "nan"
        elif (gx * gx + gy * gy + gz * gz > MAX_GYRO * MAX_GYRO
              or ax * ax + ay * ay + az * az > MAX_ACCEL * MAX_ACCEL):
            reason = "implausible"
        elif ax == 0.0 and ay == 0.0 and az == 0.0:
            reason = "zero_accel"
        if (m.orientation_covariance[0] != -1.0 and fin(qx) and fin(qy) and fin(qz) and fin(qw)
                and (qx != 0.0 or qy != 0.0 or qz != 0.0 or qw != 0.0)):
            row = (gx, gy, gz, ax, ay, az, qx, qy, qz, qw, 1.0)
        else:
            row = (gx, gy, gz, ax, ay, az, math.nan, math.nan, math.nan, math.nan, 0.0)
        self._stamp(m.header, log_ns, reason)
        self.vals.items.extend(row)

    def add_bulk(self, table: Any, log_ns: np.ndarray) -> None:
        from .bulk import imu_rows

        rows = _ok_rows(self, table)
        if rows is None:
            return
        # one compiled pass: the rows and reasons (the rules of add, above)
        idx = np.arange(len(table.ok)) if isinstance(rows, slice) else rows
        v, why = imu_rows(table, idx, MAX_GYRO, MAX_ACCEL, (NAN, IMPLAUSIBLE, ZERO_ACCEL))
        self._stamps(np.asarray(table.stamp_ns)[rows], np.asarray(log_ns)[rows], why)
        self.vals.block(v)

    def values(self) -> np.ndarray:
        return self.vals.array()  # read-only use: _clean copies what it keeps

    def finish(self, counts: StreamCounts, warnings: list[str]) -> ImuSeries:
        t, v, idx = self._clean(self.values(), counts)
        v = v[idx]
        has_q = v[:, 10] > 0.0
        q: np.ndarray | None = None
        topic = self.req.topic
        if has_q.sum() >= 2 and (v[has_q, 6:10] == v[has_q, 6:10][0]).all():
            c = ", ".join(f"{x:g}" for x in v[has_q, 6:10][0])
            warnings.append(f"topic {topic}: the orientation is ({c}) in all {int(has_q.sum())} "
                            "Imu messages that give one: a placeholder, read as no orientation")
            has_q[:] = False
        if has_q.any():
            q = unit_quat(v[:, 6:10])
            if not has_q.all():
                q[~has_q] = np.nan
                warnings.append(
                    f"topic {topic}: {int((~has_q).sum())} of {has_q.shape[0]} Imu messages "
                    "carry no orientation (NaN rows in quat_xyzw)"
                )
        return ImuSeries(t[idx], v[:, 0:3].copy(), v[:, 3:6].copy(), q)


# --------------------------------------------------------------------------------------------
# poses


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


def pose_reasons(v: np.ndarray) -> np.ndarray:
    """:func:`pose_reason` of rows (n, 7), as codes."""
    why = np.zeros(v.shape[0], dtype=np.uint8)
    finite = np.isfinite(v).all(axis=1)
    why[~finite] = NAN
    why[finite & (v[:, 3:7] == 0.0).all(axis=1)] = ZERO_Q
    return why


class PoseDecoder(Decoder):
    msgtypes = POSE_TYPES
    bulk_types = (POSE_STAMPED, POSE_COV_STAMPED, TRANSFORM_STAMPED, ODOMETRY)

    def __init__(self, req: StreamRequest) -> None:
        super().__init__(req)
        self.vals = Column("d", 7)

    def _frames_ok(self, msgtype: str, frame: str, child: str) -> bool:
        r = self.req
        return not ((r.parent_frame is not None
                     and strip_frame(frame) != strip_frame(r.parent_frame))
                    or (r.child_frame is not None
                        and msgtype in (ODOMETRY, TRANSFORM_STAMPED)
                        and strip_frame(child) != strip_frame(r.child_frame)))

    def add(self, msgtype: str, log_ns: int, m: Any) -> None:
        header, child, p, q = _pose_of(msgtype, m)
        v = (p.x, p.y, p.z, q.x, q.y, q.z, q.w)
        reason = pose_reason(v)
        if not self._frames_ok(msgtype, header.frame_id, child):
            reason = "other_frame"
        self._stamp(header, log_ns, reason)
        self.vals.items.extend(v)

    def add_bulk(self, table: Any, log_ns: np.ndarray) -> None:
        rows = _ok_rows(self, table)
        if rows is None:
            return
        if hasattr(table, "translation"):  # TransformStamped
            msgtype, p, q = TRANSFORM_STAMPED, table.translation, table.rotation
        else:
            msgtype = ODOMETRY if hasattr(table, "twist_linear") else POSE_STAMPED
            p, q = table.position, table.orientation
        v = np.concatenate([np.asarray(p)[rows], np.asarray(q)[rows]], axis=1)
        why = pose_reasons(v)
        frames = table.frames
        fid = np.asarray(table.frame_id)[rows]
        cid = (np.asarray(table.child_frame_id)[rows] if hasattr(table, "child_frame_id")
               else np.full(fid.shape[0], -1))
        if fid.shape[0] and bool((fid == fid[0]).all() and (cid == cid[0]).all()):
            pairs, inv = np.array([[fid[0], cid[0]]]), np.zeros(fid.shape[0], dtype=np.int64)
        else:
            pairs, inv = np.unique(np.stack([fid, cid], axis=1), axis=0, return_inverse=True)
        fits = np.array([self._frames_ok(msgtype, frames[f], frames[c] if c >= 0 else "")
                         for f, c in pairs.tolist()], dtype=bool)
        why[~fits[inv.reshape(-1)]] = OTHER_FRAME
        self._stamps(np.asarray(table.stamp_ns)[rows], np.asarray(log_ns)[rows], why)
        self.vals.block(v)

    def values(self) -> np.ndarray:
        return self.vals.array()

    def finish(self, counts: StreamCounts, warnings: list[str]) -> PoseSeries:
        t, v, idx = self._clean(self.values(), counts)
        return PoseSeries(t[idx], v[idx, 0:3], unit_quat(v[idx, 3:7]))


def strip_frame(frame: str) -> str:
    """A frame id without its leading slash (ROS1 style ``/base`` equals ``base``)."""
    return frame.lstrip("/")


# --------------------------------------------------------------------------------------------
# cleaning


def _windows(x: np.ndarray, rows: np.ndarray, before: int, after: int, fill: float
             ) -> np.ndarray:
    """(len(rows), before + after + 1): x[i - before .. i + after] for each i in rows, padded
    with ``fill`` beyond the ends."""
    pad = np.concatenate([np.full(before, fill), x, np.full(after, fill)])
    return sliding_window_view(pad, before + after + 1)[rows]


def _near_jumps(x: np.ndarray, thr: float, w: int) -> np.ndarray:
    """Indices within ``w`` samples of a step larger than ``thr`` (the only places a spike can
    be)."""
    n = x.shape[0]
    jump = np.flatnonzero(np.abs(np.diff(x)) > thr)  # a step between j and j + 1
    if jump.size == 0:
        return jump
    mark = np.zeros(n + 1, dtype=np.int64)
    np.add.at(mark, np.maximum(jump - w, 0), 1)
    np.add.at(mark, np.minimum(jump + 1 + w, n - 1) + 1, -1)
    return np.flatnonzero(np.cumsum(mark[:n]) > 0)


def _spikes(x: np.ndarray, thr: float, ordered: bool) -> np.ndarray:
    """Where ``x`` (in arrival order) is more than ``thr`` from the median of its window of
    ±OUTLIER_WINDOW samples; ``ordered``: and out of order with a neighbour by more than
    ``thr`` (so that a genuine gap, where the stream stays in order, is never one)."""
    w = OUTLIER_WINDOW
    out = np.zeros(x.shape[0], dtype=bool)
    c = _near_jumps(x, thr, w)
    if c.size == 0:
        return out
    med = np.nanmedian(_windows(x, c, w, w, np.nan), axis=1)
    bad = np.abs(x[c] - med) > thr
    if ordered:
        later = _windows(x, c, 0, w, np.inf)[:, 1:].min(axis=1)
        earlier = _windows(x, c, w, 0, -np.inf)[:, :-1].max(axis=1)
        bad &= (x[c] - later > thr) | (earlier - x[c] > thr)
    out[c[bad]] = True
    return out


def outlier_stamps(t: np.ndarray, ok: np.ndarray, t_header: np.ndarray | None = None,
                   t_log: np.ndarray | None = None) -> np.ndarray:
    """Samples (among ``ok``) whose stamp is an outlier, in arrival order:

    * the chosen time more than max(100 median periods, 1 s) from the median of its ±10
      neighbours and out of order with them by as much (a spike: one stamp hours ahead);
    * given the header and log times (the stream reads its header stamps) and where every
      message has its own log time, the latency (header − log) more than max(1000 periods,
      60 s) from its neighbours' (a spike at the end of a stream, which no order can show).

    A gap, a step of the clock or a few samples out of order are none of these.
    """
    n = t.shape[0]
    out = np.zeros(n, dtype=bool)
    idx = np.flatnonzero(ok)
    if idx.size < 3:
        return out
    tt = t[idx]
    d = np.diff(tt)
    pos = d[d > 0]
    period = float(np.median(pos)) if pos.size else 0.0
    x = (tt - tt[0]).astype(np.float64)
    flag = _spikes(x, max(OUTLIER_PERIODS * period, OUTLIER_MIN_NS), ordered=True)
    if t_header is not None and t_log is not None:
        lg = t_log[idx]
        if np.count_nonzero(np.diff(lg) > 0) >= 0.9 * (idx.size - 1):
            lat = t_header[idx] - lg
            flag |= _spikes((lat - lat[0]).astype(np.float64),
                            max(LATENCY_PERIODS * period, LATENCY_MIN_NS), ordered=False)
    out[idx[flag]] = True
    return out


def _equal_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return ((a == b) | (np.isnan(a) & np.isnan(b))).all(axis=1)


def _clash(a: np.ndarray, b: np.ndarray, partial: bool) -> np.ndarray:
    """Rows that cannot both be right: any difference, or with ``partial`` (NaN = absent, as
    a JointState lacking a joint) a difference where both have a value."""
    if partial:
        return ((a != b) & ~np.isnan(a) & ~np.isnan(b)).any(axis=1)
    return ~_equal_rows(a, b)


def _same_stamp(t: np.ndarray, values: np.ndarray, idx: np.ndarray, partial: bool
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Among ``idx`` (sorted by t): (kept, duplicates, conflicting). Samples on one stamp that
    clash are all conflicting; else a sample equal to an earlier one is a duplicate."""
    empty = np.zeros(0, dtype=np.int64)
    if idx.shape[0] < 2:
        return idx, empty, empty
    ts = t[idx]
    eq = ts[1:] == ts[:-1]
    if not eq.any():
        return idx, empty, empty
    start = np.concatenate([[True], ~eq])
    first = np.flatnonzero(start)
    sizes = np.diff(np.concatenate([first, [idx.shape[0]]]))
    dup = np.zeros(idx.shape[0], dtype=bool)
    conflict = np.zeros(idx.shape[0], dtype=bool)
    pair = first[sizes == 2]
    if pair.size:
        a, b = values[idx[pair]], values[idx[pair + 1]]
        clash = _clash(a, b, partial)
        conflict[pair[clash]] = conflict[pair[clash] + 1] = True
        dup[pair[~clash & _equal_rows(a, b)] + 1] = True
    for s, k in zip(first[sizes > 2].tolist(), sizes[sizes > 2].tolist(), strict=True):
        rows = values[idx[s:s + k]]
        ii, jj = np.triu_indices(k, 1)
        if _clash(rows[ii], rows[jj], partial).any():
            conflict[s:s + k] = True
            continue
        same = _equal_rows(rows[ii], rows[jj])
        dup[s + np.unique(jj[same])] = True
    drop = dup | conflict
    return idx[~drop], idx[dup], idx[conflict]


def clean(
    t: np.ndarray, values: np.ndarray, reason: Sequence[str] | np.ndarray, counts: StreamCounts,
    *, t_header: np.ndarray | None = None, t_log: np.ndarray | None = None,
    partial: bool = False, degenerate: Callable[[int, int], None] | None = None,
) -> np.ndarray:
    """Indices of the kept samples, sorted by ``t``; drops counted in ``counts``.

    t : (N,) int64 chosen times in arrival order; values : (N, K); reason : (N,) prior reasons
        (strings, '' = usable, or their codes)
    t_header, t_log : (N,) both times, for the latency test of :func:`outlier_stamps`
    partial : NaN values mean "absent" (JointState): samples on one stamp clash only where both
        have a value
    degenerate : called with (usable samples, distinct times) when at least 10 usable samples
        have at most one distinct time per 100 (it may raise)
    """
    t = np.asarray(t, dtype=np.int64)
    n = t.shape[0]
    counts.read += n
    why = _codes(reason).reshape(n).copy()
    ok = why == 0
    zero = ok & (t == 0)
    why[zero] = ZERO_STAMP
    ok &= ~zero
    out = outlier_stamps(t, ok, t_header, t_log)
    why[out] = OUTLIER
    ok &= ~out
    if n:
        lowest = np.iinfo(np.int64).min
        run = np.maximum.accumulate(np.where(ok, t, lowest))
        prev = np.concatenate([[lowest], run[:-1]])
        back = ok & (t < prev)
        why[back] = BACKWARD
        ok &= ~back
    idx = np.flatnonzero(ok)
    ts = t[idx]
    if not (ts.shape[0] < 2 or bool((ts[1:] >= ts[:-1]).all())):
        idx = idx[np.argsort(ts, kind="stable")]
    if degenerate is not None and idx.shape[0] >= 10:
        distinct = 1 + int(np.count_nonzero(np.diff(t[idx])))
        if distinct <= max(1, idx.shape[0] // 100):
            degenerate(int(idx.shape[0]), distinct)
    idx, dup, conflict = _same_stamp(t, values, idx, partial)
    why[dup] = DUPLICATE
    why[conflict] = CONFLICT
    k = np.bincount(why, minlength=len(REASONS))
    for code in np.flatnonzero(k[1:]).tolist():
        counts.drop(REASONS[code + 1], int(k[code + 1]))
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
