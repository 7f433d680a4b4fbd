"""Read ROS recordings into numeric series: one streaming pass, numbers only.

Formats, detected from the path: ROS1 ``.bag`` files, ROS2 bag directories (sqlite3 or mcap
storage) and bare ``.mcap`` files. rosbags' ``AnyReader`` reads them with the message definitions
embedded in the recording (a bag without definitions falls back to a default typestore per
missing type); an MCAP file that rosbags refuses (another profile, a missing summary, a file cut
short) is streamed with the ``mcap`` library's :class:`~mcap.stream_reader.StreamReader`, its
schema texts handed to rosbags' deserialisers, up to the first damaged record.

Conventions: time is int64 ns; each stream uses its header stamps (default) or the record/log
time. Samples with zero stamps, backward jumps of the stream's time against arrival order, exact
duplicates, non-finite values, zero-norm quaternions and zero accelerations are dropped and
counted in :class:`~deflect_cli.series.StreamCounts` (reasons ``zero_stamp``, ``backward_jump``,
``duplicate``, ``nan``, ``zero_quaternion``, ``zero_accel``, ``bad_length``, ``other_frame``,
``no_transform``); never silently used. Quaternions are xyzw, renormalised when their norm is
off by more than 1e-9.
"""

from __future__ import annotations

import hashlib
import math
import re
from array import array
from collections import deque
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from .. import quat
from ..errors import RecordingError, TopicError
from ..series import ImuSeries, JointStateSeries, PoseSeries, StreamCounts

__all__ = [
    "StreamRequest",
    "RecordingInfo",
    "ReadResult",
    "TopicInfo",
    "detect_format",
    "read_streams",
    "list_topics",
    "recording_info",
    "KIND_TYPES",
]

from .msgtypes import (
    IMU,
    JOINT_STATE,
    ODOMETRY,
    POSE_COV_STAMPED,
    POSE_STAMPED,
    POSE_TYPES,
    TFMESSAGE,
    TRANSFORM_STAMPED,
)

#: message types each request kind accepts
KIND_TYPES: dict[str, tuple[str, ...]] = {
    "joint_states": (JOINT_STATE,),
    "imu": (IMU,),
    "pose": POSE_TYPES,
}

MCAP_MAGIC = b"\x89MCAP0\r\n"
BAG_MAGIC = b"#ROSBAG V2.0\n"
FORMATS = ("ros1", "ros2-sqlite3", "ros2-mcap", "mcap")


@dataclass(frozen=True)
class StreamRequest:
    """One stream to read.

    name : key in the result (e.g. ``"reference"``, ``"imu:link2"``, ``"marker:ee"``)
    topic : topic name
    kind : ``"joint_states"``, ``"imu"`` or ``"pose"``
    time_source : ``"header"`` stamps (default) or ``"log"`` (record) time
    parent_frame, child_frame : frame selection for transforms, odometry and /tf chains
    optional : an absent topic is skipped (no series) instead of an error
    """

    name: str
    topic: str
    kind: Literal["joint_states", "imu", "pose"]
    time_source: Literal["header", "log"] = "header"
    parent_frame: str | None = None
    child_frame: str | None = None
    optional: bool = False


@dataclass
class RecordingInfo:
    """The file(s) read: path, format (one of :data:`FORMATS`), size, sha256, message count."""

    path: Path
    format: str
    size_bytes: int
    sha256: str
    message_count: int


@dataclass
class ReadResult:
    """Series keyed by request name, their counts, warnings (one line each), file info."""

    series: dict[str, JointStateSeries | ImuSeries | PoseSeries]
    counts: dict[str, StreamCounts]
    warnings: list[str]
    info: RecordingInfo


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


# --------------------------------------------------------------------------------------------
# format detection and file info


def detect_format(path: str | Path) -> str:
    """The format of ``path``: ``"ros1"``, ``"ros2-sqlite3"``, ``"ros2-mcap"`` or ``"mcap"``.

    Raises
    ------
    RecordingError
        Missing path, unknown extension, or a file whose magic bytes do not match its extension.
    """
    p = Path(path)
    if not p.exists():
        raise RecordingError(f"{p}: no such file or directory")
    if p.is_dir():
        storage = _dir_storage(p)
        if storage is None:
            raise RecordingError(
                f"{p}: not a ROS2 bag directory (no metadata.yaml, nor {p.name}_0.mcap or "
                f"{p.name}_0.db3 inside); to read a .mcap or .bag file, give its path"
            )
        return f"ros2-{storage}"
    suffix = p.suffix.lower()
    with p.open("rb") as f:
        head = f.read(16)
    if suffix == ".bag":
        if not head.startswith(BAG_MAGIC):
            raise RecordingError(f"{p}: not a ROS1 bag (no '#ROSBAG V2.0' header)")
        return "ros1"
    if suffix == ".mcap":
        if not head.startswith(MCAP_MAGIC):
            raise RecordingError(f"{p}: not an MCAP file (bad magic bytes)")
        return "mcap"
    if suffix in (".db3", ".yaml") and _dir_storage(p.parent) is not None:
        raise RecordingError(f"{p}: part of a ROS2 bag; give its directory {p.parent} instead")
    raise RecordingError(
        f"{p}: unknown recording format {suffix or '(no extension)'!r}; "
        "valid: a .bag file, a .mcap file or a ROS2 bag directory"
    )


def _dir_storage(p: Path) -> str | None:
    meta = p / "metadata.yaml"
    if meta.is_file():
        text = meta.read_text(errors="replace")
        if "storage_identifier: mcap" in text:
            return "mcap"
        if "storage_identifier: sqlite3" in text:
            return "sqlite3"
    # no metadata.yaml: rosbag2 writes it on close, so a crashed recording lacks it. Accept
    # the directory only if its files follow rosbag2's naming, <dir>_<n>.mcap / .db3, so that
    # a folder that merely holds some .mcap files is not read as one bag (rosbags writes
    # <dir>.mcap, ros2 bag record <dir>_0.mcap).
    for ext, storage in (("mcap", "mcap"), ("db3", "sqlite3")):
        if any(re.fullmatch(rf"{re.escape(p.name)}(_\d+)?\.{ext}", f.name)
               for f in p.glob(f"*.{ext}")):
            return storage
    return None


def _files_of(p: Path) -> list[Path]:
    if p.is_dir():
        return sorted(x for x in p.rglob("*") if x.is_file())
    return [p]


def recording_info(path: str | Path, message_count: int = 0) -> RecordingInfo:
    """Format, size and sha256 of a recording (of all files of a bag directory, by name)."""
    p = Path(path)
    fmt = detect_format(p)
    h = hashlib.sha256()
    size = 0
    for f in _files_of(p):
        if p.is_dir():
            h.update(f.relative_to(p).as_posix().encode() + b"\0")
        with f.open("rb") as fh:
            while block := fh.read(1 << 20):
                h.update(block)
                size += len(block)
    return RecordingInfo(p, fmt, size, h.hexdigest(), message_count)


# --------------------------------------------------------------------------------------------
# message sources: (topic, msgtype, log_ns, message object)

Source = Iterator[tuple[str, str, int, Any]]


def _norm_type(name: str) -> str:
    """``pkg/Type`` (ROS1 style) to ``pkg/msg/Type``."""
    parts = name.split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return name


def _default_typestore(ros1: bool) -> Any:
    from .writer import typestore_for

    return typestore_for(ros1)


class _AnySource:
    """rosbags' AnyReader over one recording; missing definitions filled from a default store."""

    def __init__(self, path: Path, fmt: str) -> None:
        from rosbags.highlevel import AnyReader

        self.path = path
        self.ros1 = fmt == "ros1"
        self.warnings: list[str] = []
        try:
            self.reader = AnyReader([path], default_typestore=_default_typestore(self.ros1))
            self.reader.open()
        except Exception as err:  # rosbags raises several unrelated classes
            raise RecordingError(f"{path}: cannot open {fmt} recording: {_one_line(err)}") from err
        ts = self.reader.typestore
        # connections recorded without a definition (old ROS2 bags): rosbags takes the default
        # store's; missing entirely: register them. Either way, say so.
        missing = sorted(
            {c.msgtype for c in self.reader.connections
             if c.msgtype not in ts.fielddefs or not c.msgdef.data}
        )
        if missing:
            default = _default_typestore(self.ros1)
            absent = {k: v for k, v in default.fielddefs.items() if k not in ts.fielddefs}
            if absent:
                ts.register(absent)
            self.warnings.append(
                f"{path}: no message definitions for {', '.join(missing)}; used the default "
                f"{'ROS1 Noetic' if self.ros1 else 'ROS2 Humble'} definitions"
            )
        self.topics: dict[str, str] = {}
        for c in self.reader.connections:
            self.topics.setdefault(c.topic, c.msgtype)

    @property
    def message_count(self) -> int:
        return int(self.reader.message_count)

    def messages(self, topics: set[str]) -> Source:
        conns = [c for c in self.reader.connections if c.topic in topics]
        if not conns:
            return
        ts = self.reader.typestore
        deser = ts.deserialize_ros1 if self.ros1 else ts.deserialize_cdr
        for c, t, raw in self.reader.messages(connections=conns):
            yield c.topic, c.msgtype, int(t), deser(raw, c.msgtype)

    def log_times(self) -> Iterator[tuple[str, int]]:
        for c, t, _raw in self.reader.messages():
            yield c.topic, int(t)

    def first_message(self, topic: str) -> Any:
        for _t, _mt, _log, m in self.messages({topic}):
            return m
        return None

    def close(self) -> None:
        self.reader.close()


class _McapStreamSource:
    """The mcap library's streaming reader; reads up to the first damaged record."""

    def __init__(self, files: list[Path], label: Path) -> None:
        self.files = files
        self.label = label
        self.warnings: list[str] = []
        self.read_count = 0
        # one scan for channels (topics); also validates that something is readable
        self.topics: dict[str, str] = {}
        self._scan_only = True
        for _ in self._iter(set()):
            pass
        self._scan_only = False

    @property
    def message_count(self) -> int:
        return self.read_count

    def _iter(self, topics: set[str]) -> Source:
        from mcap.records import Channel, Message, Schema
        from mcap.stream_reader import StreamReader
        from rosbags.typesys import get_types_from_idl, get_types_from_msg, get_typestore
        from rosbags.typesys.stores import Stores

        count = 0
        for f in self.files:
            total = f.stat().st_size
            ts = get_typestore(Stores.EMPTY)
            schemas: dict[int, Schema] = {}
            channels: dict[int, tuple[str, str, str]] = {}  # id -> topic, msgtype, encoding
            registered: set[int] = set()
            good_pos = 0
            n_file = 0
            with f.open("rb") as fh:
                try:
                    for rec in StreamReader(fh, record_size_limit=1 << 31).records:
                        if isinstance(rec, Schema):
                            schemas[rec.id] = rec
                        elif isinstance(rec, Channel):
                            sc = schemas.get(rec.schema_id)
                            mt = _norm_type(sc.name) if sc is not None else ""
                            channels[rec.id] = (rec.topic, mt, rec.message_encoding)
                            self.topics.setdefault(rec.topic, mt)
                        elif isinstance(rec, Message):
                            n_file += 1
                            ch = channels.get(rec.channel_id)
                            if ch is None or ch[0] not in topics:
                                continue
                            topic, mt, enc = ch
                            if rec.channel_id not in registered:
                                sc = next(
                                    (s for s in schemas.values() if _norm_type(s.name) == mt), None
                                )
                                if sc is None:
                                    raise RecordingError(
                                        f"{f}: channel {topic} has no schema; cannot decode it"
                                    )
                                text = sc.data.decode()
                                if sc.encoding in ("ros2idl", "omgidl"):
                                    typs = get_types_from_idl(text)
                                else:
                                    typs = get_types_from_msg(text, mt)
                                ts.register({k: v for k, v in typs.items()
                                             if k not in ts.fielddefs})
                                registered.add(rec.channel_id)
                            if enc == "ros1":
                                m = ts.deserialize_ros1(rec.data, mt)
                            else:
                                m = ts.deserialize_cdr(rec.data, mt)
                            yield topic, mt, int(rec.log_time), m
                        good_pos = fh.tell()
                    good_pos = total
                except RecordingError:
                    raise
                except Exception as err:
                    if n_file == 0:
                        raise RecordingError(
                            f"{f}: damaged MCAP, no readable message ({_one_line(err)})"
                        ) from err
                    if self._scan_only:
                        self.warnings.append(
                            f"{f}: read {n_file} messages up to byte {good_pos} of {total}; "
                            f"the rest is damaged ({_one_line(err)})"
                        )
            count += n_file
        self.read_count = count

    def messages(self, topics: set[str]) -> Source:
        yield from self._iter(topics)

    def log_times(self) -> Iterator[tuple[str, int]]:
        for topic, _mt, t, _m in self._iter(set(self.topics)):
            yield topic, t

    def first_message(self, topic: str) -> Any:
        for _t, _mt, _log, m in self._iter({topic}):
            return m
        return None

    def close(self) -> None:
        pass


def _one_line(err: BaseException) -> str:
    text = " ".join(str(err).split()) or type(err).__name__
    return text if len(text) < 200 else text[:197] + "..."


def _open_source(path: Path, fmt: str) -> _AnySource | _McapStreamSource:
    """AnyReader where rosbags can read the file; the mcap stream reader where it cannot."""
    try:
        return _AnySource(path, fmt)
    except RecordingError as err:
        if fmt not in ("mcap", "ros2-mcap"):
            raise
        files = [path] if fmt == "mcap" else sorted(path.glob("*.mcap"))
        if not files:
            raise
        src = _McapStreamSource(files, path)
        if not src.warnings:
            src.warnings.append(f"{path}: rosbags refused it ({err}); read with the mcap library")
        return src


# --------------------------------------------------------------------------------------------
# per-stream accumulators (numbers only)


class _Acc:
    """Header and log times plus a per-message reason ('' = usable) and numeric values."""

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


class _JointAcc(_Acc):
    """Joint positions packed flat: a layout id per message (one layout per distinct name list)
    and the values in one ``array('d')``, so memory grows like the final (T, J) table, not
    with a Python object per message."""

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
        pos = m.position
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


class _ImuAcc(_Acc):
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


def _pose_reason(v: tuple[float, ...]) -> str:
    if not all(math.isfinite(x) for x in v):
        return "nan"
    if v[3] == 0.0 and v[4] == 0.0 and v[5] == 0.0 and v[6] == 0.0:
        return "zero_quaternion"
    return ""


class _PoseAcc(_Acc):
    def __init__(self, req: StreamRequest) -> None:
        super().__init__(req)
        self.vals = array("d")

    def add(self, msgtype: str, log_ns: int, m: Any) -> None:
        header, child, p, q = _pose_of(msgtype, m)
        v = (p.x, p.y, p.z, q.x, q.y, q.z, q.w)
        reason = _pose_reason(v)
        r = self.req
        if (r.parent_frame is not None and _strip(header.frame_id) != _strip(r.parent_frame)) or (
            r.child_frame is not None
            and msgtype in (ODOMETRY, TRANSFORM_STAMPED)
            and _strip(child) != _strip(r.child_frame)
        ):
            reason = "other_frame"
        self._stamp(header, log_ns, reason)
        self.vals.extend(v)

    def values(self) -> np.ndarray:
        return np.frombuffer(self.vals, dtype=np.float64).reshape(-1, 7).copy()


def _strip(frame: str) -> str:
    return frame.lstrip("/")


@dataclass
class _Edge:
    t_header: list[int] = field(default_factory=list)
    t_log: list[int] = field(default_factory=list)
    vals: list[tuple[float, ...]] = field(default_factory=list)
    static: bool = False


class _TfStore:
    """Every transform seen on TFMessage topics, per (parent, child) edge."""

    def __init__(self) -> None:
        self.edges: dict[tuple[str, str], _Edge] = {}

    def add(self, topic: str, log_ns: int, m: Any) -> None:
        static = topic.rstrip("/").endswith("tf_static")
        for tr in m.transforms:
            key = (_strip(tr.header.frame_id), _strip(tr.child_frame_id))
            e = self.edges.get(key)
            if e is None:
                e = self.edges[key] = _Edge(static=static)
            st = tr.header.stamp
            e.t_header.append(int(st.sec) * 1_000_000_000 + int(st.nanosec))
            e.t_log.append(log_ns)
            p, q = tr.transform.translation, tr.transform.rotation
            e.vals.append((p.x, p.y, p.z, q.x, q.y, q.z, q.w))


# --------------------------------------------------------------------------------------------
# cleaning: drops with reasons, sorting, duplicates


def _clean(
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


def _unit(q: np.ndarray) -> np.ndarray:
    if q.shape[0] == 0:
        return q
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    off = np.abs(norm - 1.0) > 1e-9
    if off.any():
        q = np.where(off, q / np.where(norm == 0, 1.0, norm), q)
    return q


# --------------------------------------------------------------------------------------------
# tf chains


def _tf_chain(
    store: _TfStore, req: StreamRequest, counts: StreamCounts, warnings: list[str]
) -> PoseSeries:
    child = _strip(req.child_frame or "")
    if not child:
        raise TopicError(f"topic {req.topic}: a tf stream needs child_frame (and parent_frame)")
    frames = sorted({f for e in store.edges for f in e})
    if req.parent_frame is None:
        parents = [p for (p, c) in store.edges if c == child]
        if not parents:
            raise TopicError(
                f"topic {req.topic}: no transform to frame {child!r}; frames: {', '.join(frames)}"
            )
        parent = parents[0]
    else:
        parent = _strip(req.parent_frame)
    path = _frame_path(store, parent, child)
    if path is None:
        raise TopicError(
            f"topic {req.topic}: no chain of transforms from {parent!r} to {child!r}; "
            f"frames: {', '.join(frames) or '(none)'}"
        )
    # each edge cleaned on its own; dynamic edges give the output stamps
    segs: list[tuple[bool, np.ndarray, np.ndarray, bool]] = []  # static, t, vals(7), inverse
    for key, inverse in path:
        e = store.edges[key]
        t_src = e.t_header if req.time_source == "header" else e.t_log
        t = np.asarray(t_src, dtype=np.int64)
        vals = np.asarray(e.vals, dtype=np.float64).reshape(-1, 7)
        reasons = [_pose_reason(tuple(v)) for v in vals]
        if e.static:
            good = [i for i, r in enumerate(reasons) if not r]
            if not good:
                raise TopicError(f"topic {req.topic}: static transform {key} has no valid value")
            segs.append((True, t[good[-1:]], vals[good[-1:]], inverse))
            continue
        c = StreamCounts()
        idx = _clean(t, vals, reasons, c)
        for r, k in c.dropped.items():
            counts.drop(r, k)
        segs.append((False, t[idx], vals[idx], inverse))
    dyn = [s for s in segs if not s[0]]
    if not dyn:
        stamps = np.asarray([max(int(s[1][0]) for s in segs)], dtype=np.int64)
    else:
        stamps = max(dyn, key=lambda s: s[1].shape[0])[1]
    n = stamps.shape[0]
    # read = the chain's stamps plus every edge's dropped samples, so kept + dropped == read
    counts.read += n + sum(counts.dropped.values())
    P = np.zeros((n, 3))
    Q = np.tile(np.array([0.0, 0.0, 0.0, 1.0]), (n, 1))
    valid = np.ones(n, dtype=bool)
    for static, t, vals, inverse in segs:
        if static:
            j = np.zeros(n, dtype=np.int64)
        else:
            j = np.searchsorted(t, stamps, side="right") - 1
            valid &= j >= 0
            j = np.maximum(j, 0)
        p, q = vals[j, :3], _unit(vals[j, 3:])
        if inverse:
            q = quat.conj(q)
            p = -quat.rotate(q, p)
        P = P + quat.rotate(Q, p)
        Q = quat.mul(Q, q)
    counts.drop("no_transform", int(np.count_nonzero(~valid)))
    counts.kept += int(np.count_nonzero(valid))
    return PoseSeries(stamps[valid], P[valid], Q[valid])


def _frame_path(
    store: _TfStore, parent: str, child: str
) -> list[tuple[tuple[str, str], bool]] | None:
    """Edges (key, inverse) from ``parent`` to ``child``, breadth first."""
    adj: dict[str, list[tuple[str, tuple[str, str], bool]]] = {}
    for p, c in store.edges:
        adj.setdefault(p, []).append((c, (p, c), False))
        adj.setdefault(c, []).append((p, (p, c), True))
    if parent not in adj or child not in adj:
        return None
    prev: dict[str, tuple[str, tuple[str, str], bool] | None] = {parent: None}
    todo = deque([parent])
    while todo:
        f = todo.popleft()
        if f == child:
            break
        for nxt, key, inv in sorted(adj[f]):
            if nxt not in prev:
                prev[nxt] = (f, key, inv)
                todo.append(nxt)
    if child not in prev:
        return None
    out: list[tuple[tuple[str, str], bool]] = []
    f = child
    while (step := prev[f]) is not None:
        out.append((step[1], step[2]))
        f = step[0]
    return out[::-1]


# --------------------------------------------------------------------------------------------
# read_streams


def _check_requests(
    path: Path, topics: dict[str, str], requests: Sequence[StreamRequest]
) -> None:
    names = [r.name for r in requests]
    if len(set(names)) != len(names):
        raise TopicError(f"{path}: duplicate stream names in {names}; give each its own name")
    for r in requests:
        if r.kind not in KIND_TYPES:
            raise TopicError(
                f"stream {r.name}: kind {r.kind!r} unknown; valid: {', '.join(KIND_TYPES)}"
            )
        if r.topic not in topics:
            present = ", ".join(sorted(topics)) or "(none)"
            raise TopicError(f"topic {r.topic} not in {path}; topics present: {present}")
        found = topics[r.topic]
        if found not in KIND_TYPES[r.kind]:
            raise TopicError(
                f"topic {r.topic} has type {found}; a {r.kind} stream needs "
                f"{' or '.join(KIND_TYPES[r.kind])}"
            )


def read_streams(path: str | Path, requests: Sequence[StreamRequest]) -> ReadResult:
    """Read the requested streams of a recording in one pass.

    Parameters
    ----------
    path : a ``.bag`` file, a ``.mcap`` file or a ROS2 bag directory
    requests : the streams to read; several may share a topic

    Returns
    -------
    ReadResult
        ``series[name]`` is a JointStateSeries (union of joint names, NaN where a message lacked
        a joint), an ImuSeries (``quat_xyzw`` where the messages carry an orientation) or a
        PoseSeries (a /tf chain composed from ``parent_frame`` to ``child_frame``).

    Raises
    ------
    RecordingError
        Missing, unknown or damaged recording (with nothing readable).
    TopicError
        A requested topic absent (the message lists the topics present) or of the wrong type.
    """
    p = Path(path)
    fmt = detect_format(p)
    src = _open_source(p, fmt)
    try:
        warnings = list(src.warnings)
        requests = [r for r in requests if not (r.optional and r.topic not in src.topics)]
        _check_requests(p, src.topics, requests)
        accs: dict[str, list[Any]] = {}
        tf_reqs = [r for r in requests if src.topics[r.topic] == TFMESSAGE]
        tf_topics = {r.topic for r in tf_reqs}
        if tf_reqs:
            tf_topics |= {
                t
                for t, mt in src.topics.items()
                if mt == TFMESSAGE and t.rstrip("/").split("/")[-1] in ("tf", "tf_static")
            }
        store = _TfStore()
        by_name: dict[str, _Acc] = {}
        for r in requests:
            if r in tf_reqs:
                continue
            acc: _Acc
            if r.kind == "joint_states":
                acc = _JointAcc(r)
            elif r.kind == "imu":
                acc = _ImuAcc(r)
            else:
                acc = _PoseAcc(r)
            accs.setdefault(r.topic, []).append(acc)
            by_name[r.name] = acc
        wanted = set(accs) | tf_topics
        try:
            for topic, msgtype, log_ns, m in src.messages(wanted):
                if topic in tf_topics:
                    store.add(topic, log_ns, m)
                for a in accs.get(topic, ()):
                    a.add(msgtype, log_ns, m)
        except (RecordingError, TopicError):
            raise
        except Exception as err:
            raise RecordingError(f"{p}: damaged recording: {_one_line(err)}") from err
        series: dict[str, JointStateSeries | ImuSeries | PoseSeries] = {}
        counts: dict[str, StreamCounts] = {}
        for r in requests:
            c = counts[r.name] = StreamCounts()
            if r in tf_reqs:
                series[r.name] = _tf_chain(store, r, c, warnings)
                continue
            a = by_name[r.name]
            series[r.name] = _finish(a, c, warnings)
        info = recording_info(p, src.message_count)
        return ReadResult(series, counts, warnings, info)
    finally:
        src.close()


def _finish(
    a: _Acc, c: StreamCounts, warnings: list[str]
) -> JointStateSeries | ImuSeries | PoseSeries:
    t = a.times()
    if isinstance(a, _JointAcc):
        v = a.values()
        idx = _clean(t, v, a.reason, c)
        return JointStateSeries(t[idx], tuple(a.names), v[idx])
    if isinstance(a, _ImuAcc):
        v = a.values()
        idx = _clean(t, v, a.reason, c)
        has_q = np.asarray(a.has_q, dtype=bool)[idx]
        q: np.ndarray | None = None
        if has_q.any():
            q = _unit(v[idx, 6:10])
            if not has_q.all():
                q[~has_q] = np.nan
                warnings.append(
                    f"topic {a.req.topic}: {int((~has_q).sum())} of {has_q.shape[0]} Imu "
                    "messages carry no orientation (NaN rows in quat_xyzw)"
                )
        return ImuSeries(t[idx], v[idx, 0:3], v[idx, 3:6], q)
    assert isinstance(a, _PoseAcc)
    v = a.values()
    idx = _clean(t, v, a.reason, c)
    return PoseSeries(t[idx], v[idx, 0:3], _unit(v[idx, 3:7]))


# --------------------------------------------------------------------------------------------
# list_topics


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
    src = _open_source(p, fmt)
    try:
        times: dict[str, list[int]] = {t: [] for t in src.topics}
        try:
            for topic, t in src.log_times():
                times[topic].append(t)
        except RecordingError:
            raise
        except Exception as err:
            raise RecordingError(f"{p}: damaged recording: {_one_line(err)}") from err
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
