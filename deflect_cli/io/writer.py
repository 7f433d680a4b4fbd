"""Write decoded series back into ROS recordings (simulator output, test fixtures, benchmarks).

The format follows the path: ``*.bag`` is a ROS1 bag (Noetic message definitions), ``*.mcap`` a
bare MCAP file (``ros2`` profile, ``cdr`` messages, ``ros2msg`` schemas), anything else a ROS2
bag directory (``mcap`` storage by default, or ``sqlite3``).

Conventions: header stamps are ``series.stamp_ns`` (int64 ns), record/log times are
``OutStream.record_ns`` (default: the header stamps); quaternions xyzw. Messages of all streams
are written interleaved in record-time order (ties: stream order, then sample order), so the same
input always gives the same bytes. A recording is written whole: under a hidden name beside the
target, renamed at the end (:mod:`.atomic`); a failure or Ctrl-C leaves nothing at the target.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import RecordingError
from ..series import ImuSeries, JointStateSeries, OutStream, PoseSeries
from .atomic import interrupt_deferred, place, staging

__all__ = ["OutStream", "write_recording", "typestore_for", "TFMESSAGE_MSG"]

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

#: ROS1 Noetic's store in rosbags lacks tf2_msgs; this is its definition.
TFMESSAGE_MSG = "geometry_msgs/TransformStamped[] transforms\n"


@cache
def typestore_for(ros1: bool) -> Any:
    """The rosbags typestore used for writing: ROS1 Noetic (plus tf2_msgs) or ROS2 Humble."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    if ros1:
        ts = get_typestore(Stores.ROS1_NOETIC)
        if TFMESSAGE not in ts.fielddefs:
            ts.register(get_types_from_msg(TFMESSAGE_MSG, TFMESSAGE))
        return ts
    return get_typestore(Stores.ROS2_HUMBLE)


def _default_msgtype(stream: OutStream) -> str:
    s = stream.series
    if isinstance(s, JointStateSeries):
        want = JOINT_STATE
    elif isinstance(s, ImuSeries):
        want = IMU
    elif isinstance(s, PoseSeries):
        want = POSE_STAMPED
    else:  # pragma: no cover - typing guards this
        raise TypeError(f"stream {stream.topic}: unsupported series type {type(s).__name__}")
    if stream.msgtype is None:
        return want
    if isinstance(s, PoseSeries) and stream.msgtype in POSE_TYPES:
        return stream.msgtype
    if stream.msgtype == want:
        return want
    valid = ", ".join(POSE_TYPES) if isinstance(s, PoseSeries) else want
    raise ValueError(f"stream {stream.topic}: msgtype {stream.msgtype!r} invalid; use {valid}")


def _message_factory(stream: OutStream, msgtype: str, ts: Any, ros1: bool) -> Callable[[int], Any]:
    """A function ``i -> message object`` for sample ``i`` of the stream."""
    T = ts.types
    Time = T["builtin_interfaces/msg/Time"]
    Header = T["std_msgs/msg/Header"]
    Vector3 = T["geometry_msgs/msg/Vector3"]
    Quaternion = T["geometry_msgs/msg/Quaternion"]
    Point = T["geometry_msgs/msg/Point"]
    s = stream.series
    stamps = np.asarray(s.stamp_ns, dtype=np.int64)

    def header(i: int) -> Any:
        ns = int(stamps[i])
        t = Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
        if ros1:
            return Header(seq=i, stamp=t, frame_id=stream.frame_id)
        return Header(stamp=t, frame_id=stream.frame_id)

    def quat(q: np.ndarray) -> Any:
        return Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))

    def vec(v: np.ndarray, cls: Any = Vector3) -> Any:
        return cls(x=float(v[0]), y=float(v[1]), z=float(v[2]))

    empty = np.zeros(0, dtype=np.float64)
    if isinstance(s, JointStateSeries):
        JS = T[JOINT_STATE]
        names = np.asarray(s.names, dtype=object)
        pos = np.asarray(s.position, dtype=np.float64)
        present = ~np.isnan(pos)

        eff = None if s.effort is None else np.asarray(s.effort, dtype=np.float64)

        def joint_state(i: int) -> Any:
            m = present[i]
            return JS(
                header=header(i),
                name=[str(n) for n in names[m]],
                position=np.ascontiguousarray(pos[i, m]),
                velocity=empty,
                effort=empty if eff is None else np.ascontiguousarray(eff[i, m]),
            )

        return joint_state

    if isinstance(s, ImuSeries):
        ImuT = T[IMU]
        gyro = np.asarray(s.gyro, dtype=np.float64)
        acc = np.asarray(s.accel, dtype=np.float64)
        q = None if s.quat_xyzw is None else np.asarray(s.quat_xyzw, dtype=np.float64)
        cov0 = np.zeros(9)
        cov_none = np.zeros(9)
        cov_none[0] = -1.0
        ident = np.array([0.0, 0.0, 0.0, 1.0])

        def imu(i: int) -> Any:
            return ImuT(
                header=header(i),
                orientation=quat(ident if q is None else q[i]),
                orientation_covariance=(cov_none if q is None else cov0).copy(),
                angular_velocity=vec(gyro[i]),
                angular_velocity_covariance=np.zeros(9),
                linear_acceleration=vec(acc[i]),
                linear_acceleration_covariance=np.zeros(9),
            )

        return imu

    assert isinstance(s, PoseSeries)
    P = np.asarray(s.position, dtype=np.float64)
    Q = np.asarray(s.quat_xyzw, dtype=np.float64)
    Pose = T["geometry_msgs/msg/Pose"]

    def pose(i: int) -> Any:
        return Pose(position=vec(P[i], Point), orientation=quat(Q[i]))

    def transform_stamped(i: int) -> Any:
        return T[TRANSFORM_STAMPED](
            header=header(i),
            child_frame_id=stream.child_frame_id,
            transform=T["geometry_msgs/msg/Transform"](
                translation=vec(P[i]), rotation=quat(Q[i])
            ),
        )

    if msgtype == POSE_STAMPED:
        return lambda i: T[POSE_STAMPED](header=header(i), pose=pose(i))
    if msgtype == POSE_COV_STAMPED:
        PWC = T["geometry_msgs/msg/PoseWithCovariance"]
        return lambda i: T[POSE_COV_STAMPED](
            header=header(i), pose=PWC(pose=pose(i), covariance=np.zeros(36))
        )
    if msgtype == TRANSFORM_STAMPED:
        return transform_stamped
    if msgtype == ODOMETRY:
        PWC = T["geometry_msgs/msg/PoseWithCovariance"]
        TWC = T["geometry_msgs/msg/TwistWithCovariance"]
        Twist = T["geometry_msgs/msg/Twist"]
        zero3 = np.zeros(3)
        return lambda i: T[ODOMETRY](
            header=header(i),
            child_frame_id=stream.child_frame_id,
            pose=PWC(pose=pose(i), covariance=np.zeros(36)),
            twist=TWC(twist=Twist(linear=vec(zero3), angular=vec(zero3)), covariance=np.zeros(36)),
        )
    assert msgtype == TFMESSAGE
    return lambda i: T[TFMESSAGE](transforms=[transform_stamped(i)])


def _schedule(streams: Sequence[OutStream]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Record times, stream index and sample index of every message, in write order."""
    recs, sidx, midx = [], [], []
    for k, st in enumerate(streams):
        n = len(st.series)
        rec = st.series.stamp_ns if st.record_ns is None else st.record_ns
        rec = np.asarray(rec, dtype=np.int64)
        if rec.shape != (n,):
            raise ValueError(f"stream {st.topic}: record_ns has shape {rec.shape}, expected ({n},)")
        recs.append(rec)
        sidx.append(np.full(n, k, dtype=np.int64))
        midx.append(np.arange(n, dtype=np.int64))
    if not recs:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty, empty
    rec_all = np.concatenate(recs)
    s_all = np.concatenate(sidx)
    m_all = np.concatenate(midx)
    order = np.lexsort((m_all, s_all, rec_all))
    return rec_all[order], s_all[order], m_all[order]


def _iter_serialised(
    streams: Sequence[OutStream], msgtypes: Sequence[str], ros1: bool
) -> Iterator[tuple[int, int, int, bytes]]:
    """``(stream index, record ns, header ns, raw bytes)`` in write order."""
    ts = typestore_for(ros1)
    ser = ts.serialize_ros1 if ros1 else ts.serialize_cdr
    makers = [_message_factory(st, mt, ts, ros1) for st, mt in zip(streams, msgtypes, strict=True)]
    rec, sidx, midx = _schedule(streams)
    for r, k, i in zip(rec.tolist(), sidx.tolist(), midx.tolist(), strict=True):
        msg = makers[k](i)
        yield k, r, int(streams[k].series.stamp_ns[i]), bytes(ser(msg, msgtypes[k]))


def _write_ros1(path: Path, streams: Sequence[OutStream], msgtypes: Sequence[str]) -> None:
    from rosbags.rosbag1 import Writer

    ts = typestore_for(True)
    writer = Writer(path)
    # lz4 chunks, as `rosbag record --lz4` writes them: a third of the size, read by every tool
    writer.set_compression(Writer.CompressionFormat.LZ4)
    with writer as w:
        conns = [
            w.add_connection(st.topic, mt, typestore=ts, callerid="/deflect")
            for st, mt in zip(streams, msgtypes, strict=True)
        ]
        for k, rec, _, raw in _iter_serialised(streams, msgtypes, True):
            w.write(conns[k], rec, raw)


def _write_ros2(
    path: Path, streams: Sequence[OutStream], msgtypes: Sequence[str], storage: str
) -> None:
    from rosbags.rosbag2 import StoragePlugin, Writer

    plugin = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}[storage]
    ts = typestore_for(False)
    with Writer(path, version=Writer.VERSION_LATEST, storage_plugin=plugin) as w:
        conns: list[Any] = []
        for st, mt in zip(streams, msgtypes, strict=True):
            conns.append(w.add_connection(st.topic, mt, typestore=ts))
        for k, rec, _, raw in _iter_serialised(streams, msgtypes, False):
            w.write(conns[k], rec, raw)


def _write_mcap(path: Path, streams: Sequence[OutStream], msgtypes: Sequence[str]) -> None:
    from mcap.writer import CompressionType, Writer

    ts = typestore_for(False)
    with path.open("xb") as f:
        # zstd chunks: the usual MCAP choice; rosbags and the mcap reader both decompress them
        w = Writer(f, compression=CompressionType.ZSTD, chunk_size=256 * 1024)
        w.start(profile="ros2", library="deflect")
        schema_ids: dict[str, int] = {}
        chans: list[int] = []
        for st, mt in zip(streams, msgtypes, strict=True):
            if mt not in schema_ids:
                text = ts.generate_msgdef(mt, ros_version=2)[0]
                schema_ids[mt] = w.register_schema(mt, "ros2msg", text.encode())
            chans.append(
                w.register_channel(
                    st.topic, "cdr", schema_ids[mt], metadata={"offered_qos_profiles": ""}
                )
            )
        seq = [0] * len(streams)
        for k, rec, stamp, raw in _iter_serialised(streams, msgtypes, False):
            seq[k] += 1
            w.add_message(chans[k], log_time=rec, data=raw, publish_time=stamp, sequence=seq[k])
        w.finish()


def write_recording(
    path: str | Path, streams: Sequence[OutStream], storage: str | None = None
) -> Path:
    """Write ``streams`` into a new recording at ``path`` and return the path.

    The recording is written whole: under a hidden name beside ``path`` (:mod:`.atomic`), then
    renamed, so a failure or a Ctrl-C leaves nothing at ``path``.

    Parameters
    ----------
    path : ``*.bag`` (ROS1), ``*.mcap`` (bare MCAP, ros2 profile) or a ROS2 bag directory
    streams : one :class:`OutStream` per topic (topics must be distinct)
    storage : for a ROS2 bag directory, ``"mcap"`` (default) or ``"sqlite3"``

    Raises
    ------
    RecordingError
        The target exists or cannot be written.
    ValueError
        A stream with an inconsistent shape or a message type that does not fit its series.
    """
    path = Path(path)
    if path.exists():
        raise RecordingError(f"{path}: exists already; give a new path to write the recording")
    topics = [st.topic for st in streams]
    if len(set(topics)) != len(topics):
        raise ValueError(f"{path}: duplicate topics in {topics}; give each stream its own topic")
    msgtypes = [_default_msgtype(st) for st in streams]
    suffix = path.suffix.lower()
    if storage is not None and suffix in (".bag", ".mcap"):
        raise ValueError(f"{path}: storage={storage!r} only applies to a ROS2 bag directory")
    st = storage or "mcap"
    if suffix not in (".bag", ".mcap") and st not in ("mcap", "sqlite3"):
        raise ValueError(f"{path}: storage {st!r} unknown; use 'mcap' or 'sqlite3'")
    try:
        with staging(path) as stage:
            tmp = stage / path.name  # the final name inside: a bag directory names its files
            if suffix == ".bag":
                _write_ros1(tmp, streams, msgtypes)
            elif suffix == ".mcap":
                _write_mcap(tmp, streams, msgtypes)
            else:
                _write_ros2(tmp, streams, msgtypes, st)
            with interrupt_deferred():
                place(tmp, path)
    except FileExistsError as err:
        raise RecordingError(f"{path}: exists already; give a new path to write the "
                             "recording") from err
    except (OSError, RuntimeError) as err:
        raise RecordingError(f"{path}: cannot write recording: {err}") from err
    except Exception as err:
        if type(err).__name__ == "WriterError":
            raise RecordingError(f"{path}: cannot write recording: {err}") from err
        raise
    return path
