"""Bulk decoding and fast raw sources against rosbags, the independent reference: every message's
bytes and log time (``AnyReader.messages()``) and every field (``deserialize_cdr`` /
``deserialize_ros1``), bit for bit, on synthetic recordings in all four formats and on the real
recordings of ../shared/data; damaged messages are reported as not ok exactly where rosbags
refuses them."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from deflect_cli.io import bulk
from deflect_cli.io.bulk import (
    BULK_TYPES,
    ImuTable,
    JointStateTable,
    OdometryTable,
    PoseCovTable,
    PoseTable,
    TFTable,
    TransformTable,
    decode_bulk,
    pack,
)
from deflect_cli.io.rawsource import RawSourceError, read_raw
from deflect_cli.io.writer import typestore_for, write_recording
from deflect_cli.series import OutStream, PoseSeries

from .conftest import shared_data
from .io_fixtures import FORMATS, T0, synthetic_series, synthetic_streams

REAL_BAGS = [("robot_localization", "test1.bag"), ("robot_localization", "test2.bag"),
             ("robot_calibration", "ubr1_calibration_poses.bag"),
             ("imu_tools", "phidgets_imu_upside_down.bag")]


def _streams() -> list[OutStream]:
    s = synthetic_series()
    marker = s["marker"]
    assert isinstance(marker, PoseSeries)
    extra = [
        OutStream("/odom", marker, frame_id="odom", child_frame_id="base_link",
                  msgtype="nav_msgs/msg/Odometry"),
        OutStream("/tf_pose", marker, frame_id="world", child_frame_id="ee",
                  msgtype="geometry_msgs/msg/TransformStamped"),
        OutStream("/pose_cov", marker, frame_id="map",
                  msgtype="geometry_msgs/msg/PoseWithCovarianceStamped"),
    ]
    return synthetic_streams() + extra


@pytest.fixture(scope="module")
def recordings(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("bulk")
    streams = _streams()
    return {fmt: write_recording(tmp / name, streams, storage=storage)
            for fmt, (name, storage) in FORMATS.items()}


def _anyreader(path: Path) -> dict[str, tuple[str, bool, list[int], list[bytes], list[Any]]]:
    """topic -> (msgtype, ros1, log times, raw bytes, deserialised messages), from rosbags."""
    from rosbags.highlevel import AnyReader

    out: dict[str, tuple[str, bool, list[int], list[bytes], list[Any]]] = {}
    ros1 = path.suffix == ".bag"
    with AnyReader([path], default_typestore=typestore_for(ros1)) as r:
        for c, t, raw in r.messages():
            e = out.setdefault(c.topic, (c.msgtype, ros1, [], [], []))
            e[2].append(int(t))
            e[3].append(bytes(raw))
            ts = r.typestore
            e[4].append(ts.deserialize_ros1(raw, c.msgtype) if ros1
                        else ts.deserialize_cdr(raw, c.msgtype))
    return out


# --------------------------------------------------------------------------------------------
# the reference: rosbags' message objects, field for field


def _bits(a: Any) -> bytes:
    return np.ascontiguousarray(np.asarray(a, dtype=np.float64)).tobytes()


def _stamp(h: Any) -> int:
    return int(h.stamp.sec) * 1_000_000_000 + int(h.stamp.nanosec)


def _v(v: Any) -> list[float]:
    return [v.x, v.y, v.z]


def _q(q: Any) -> list[float]:
    return [q.x, q.y, q.z, q.w]


def assert_table_equals(tab: Any, msgs: list[Any], msgtype: str) -> None:
    """Every message of ``msgs`` (rosbags objects) equals its row of ``tab``, bit for bit."""
    assert len(tab) == len(msgs)
    assert tab.ok.all()
    if isinstance(tab, TFTable):
        rows = [(i, tr) for i, m in enumerate(msgs) for tr in m.transforms]
        assert tab.count.tolist() == [len(m.transforms) for m in msgs]
        assert tab.msg.tolist() == [i for i, _ in rows]
        assert tab.stamp_ns.tolist() == [_stamp(tr.header) for _, tr in rows]
        assert [tab.frames[k] for k in tab.frame_id] == [tr.header.frame_id for _, tr in rows]
        assert [tab.frames[k] for k in tab.child_frame_id] == [tr.child_frame_id for _, tr in rows]
        assert _bits(tab.translation) == _bits([_v(tr.transform.translation) for _, tr in rows])
        assert _bits(tab.rotation) == _bits([_q(tr.transform.rotation) for _, tr in rows])
        return
    assert tab.stamp_ns.tolist() == [_stamp(m.header) for m in msgs]
    assert [tab.frames[k] for k in tab.frame_id] == [m.header.frame_id for m in msgs]
    assert len(set(tab.frames)) == len(tab.frames)
    if isinstance(tab, ImuTable):
        assert _bits(tab.orientation) == _bits([_q(m.orientation) for m in msgs])
        assert _bits(tab.angular_velocity) == _bits([_v(m.angular_velocity) for m in msgs])
        assert _bits(tab.linear_acceleration) == _bits([_v(m.linear_acceleration) for m in msgs])
        for name in ("orientation_covariance", "angular_velocity_covariance",
                     "linear_acceleration_covariance"):
            assert _bits(getattr(tab, name)) == _bits([getattr(m, name) for m in msgs]), name
    elif isinstance(tab, JointStateTable):
        assert [tab.layouts[k] for k in tab.layout] == [tuple(m.name) for m in msgs]
        assert len(set(tab.layouts)) == len(tab.layouts)
        for name in ("position", "velocity", "effort"):
            want = [np.asarray(getattr(m, name), dtype=np.float64) for m in msgs]
            assert getattr(tab, f"{name}_len").tolist() == [len(w) for w in want], name
            assert _bits(getattr(tab, name)) == _bits(np.concatenate(want) if want else []), name
            st = getattr(tab, f"{name}_start")
            for i in (0, len(msgs) - 1) if msgs else ():
                got = getattr(tab, name)[st[i]:st[i] + len(want[i])]
                assert _bits(got) == _bits(want[i])
    elif isinstance(tab, TransformTable):
        assert [tab.frames[k] for k in tab.child_frame_id] == [m.child_frame_id for m in msgs]
        assert _bits(tab.translation) == _bits([_v(m.transform.translation) for m in msgs])
        assert _bits(tab.rotation) == _bits([_q(m.transform.rotation) for m in msgs])
    elif isinstance(tab, OdometryTable):
        assert [tab.frames[k] for k in tab.child_frame_id] == [m.child_frame_id for m in msgs]
        assert _bits(tab.position) == _bits([_v(m.pose.pose.position) for m in msgs])
        assert _bits(tab.orientation) == _bits([_q(m.pose.pose.orientation) for m in msgs])
        assert _bits(tab.pose_covariance) == _bits([m.pose.covariance for m in msgs])
        assert _bits(tab.twist_linear) == _bits([_v(m.twist.twist.linear) for m in msgs])
        assert _bits(tab.twist_angular) == _bits([_v(m.twist.twist.angular) for m in msgs])
        assert _bits(tab.twist_covariance) == _bits([m.twist.covariance for m in msgs])
    elif isinstance(tab, PoseTable):
        poses = [m.pose.pose if isinstance(tab, PoseCovTable) else m.pose for m in msgs]
        assert _bits(tab.position) == _bits([_v(p.position) for p in poses])
        assert _bits(tab.orientation) == _bits([_q(p.orientation) for p in poses])
        if isinstance(tab, PoseCovTable):
            assert _bits(tab.covariance) == _bits([m.pose.covariance for m in msgs])
    else:  # pragma: no cover
        raise AssertionError(f"no check for {msgtype}")


def _check_recording(path: Path) -> set[str]:
    """read_raw equals AnyReader's messages; decode_bulk equals rosbags' deserialisers.
    Returns the message types decoded."""
    ref = _anyreader(path)
    raw = read_raw(path)
    assert set(raw) >= set(ref)
    decoded = set()
    for topic, (msgtype, ros1, logs, raws, msgs) in ref.items():
        r = raw[topic]
        assert (r.msgtype, r.ros1) == (msgtype, ros1), topic
        assert r.log_ns.tolist() == logs, topic
        assert [r.data.message(i) for i in range(len(r))] == raws, topic
        tab = decode_bulk(msgtype, r.data, ros1)
        if msgtype not in BULK_TYPES:
            assert tab is None
            continue
        assert_table_equals(tab, msgs, msgtype)
        # the list-of-bytes input gives the same table
        tab2 = decode_bulk(msgtype, raws, ros1)
        assert tab2 is not None and _bits(tab2.stamp_ns) == _bits(tab.stamp_ns)
        decoded.add(msgtype)
    return decoded


@pytest.mark.parametrize("fmt", list(FORMATS))
def test_synthetic_recordings_equal_rosbags(recordings: dict[str, Path], fmt: str) -> None:
    decoded = _check_recording(recordings[fmt])
    assert decoded == set(BULK_TYPES)


@pytest.mark.parametrize("folder,name", REAL_BAGS)
def test_real_recordings_equal_rosbags(folder: str, name: str) -> None:
    path = shared_data(folder, name)
    decoded = _check_recording(path)
    assert decoded  # each real bag has Imu, Odometry or JointState topics


def test_sqlite_pages_and_query_agree(tmp_path: Path) -> None:
    """The direct page reader (with overflow pages: 3000-joint messages) and rosbags' query."""
    from deflect_cli.io import rawsource
    from deflect_cli.series import JointStateSeries

    rng = np.random.default_rng(5)
    names = tuple(f"joint{k}" for k in range(3000))
    t = T0 + np.arange(12, dtype=np.int64) * 10_000_000
    t[5] = t[4]  # a tie in log time: the order must still be rosbags'
    big = JointStateSeries(t, names, rng.normal(size=(12, 3000)))
    imu = synthetic_series()["imu:link2"]
    path = write_recording(tmp_path / "big", [
        OutStream("/big", big, record_ns=t), OutStream("/imu", imu)],  # type: ignore[arg-type]
        storage="sqlite3")
    ref = _anyreader(path)
    files = sorted(path.glob("*.db3"))
    import apsw

    db = apsw.Connection(str(files[0]))
    try:  # the page reader accepts this file (no silent fall-back to the query)
        rawsource._db3_direct(files[0], db, {1: 0, 2: 1})
    finally:
        db.close()
    for direct in (True, False):
        raw = rawsource._read_db3(files, None, direct=direct)
        for topic, (_mt, _r1, logs, raws, _m) in ref.items():
            assert raw[topic].log_ns.tolist() == logs
            assert [raw[topic].data.message(i) for i in range(len(logs))] == raws
    assert len(ref["/big"][3][0]) > 3000 * 8


def test_read_raw_selects_topics(recordings: dict[str, Path]) -> None:
    for path in recordings.values():
        raw = read_raw(path, ["/imu/link2", "/nope"])
        assert list(raw) == ["/imu/link2"]
        assert len(raw["/imu/link2"]) == len(synthetic_series()["imu:link2"])  # type: ignore


def test_read_raw_refuses_what_it_cannot_read(tmp_path: Path) -> None:
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n" + b"\0" * 10)
    with pytest.raises(RawSourceError):
        read_raw(bad)
    with pytest.raises(RawSourceError):
        read_raw(tmp_path / "none.txt")


# --------------------------------------------------------------------------------------------
# hand-made messages: big-endian CDR, varying JointState lengths, several transforms


def _messages(ts: Any, ros1: bool) -> dict[str, list[Any]]:
    T = ts.types
    rng = np.random.default_rng(3)

    def header(i: int, frame: str) -> Any:
        t = T["builtin_interfaces/msg/Time"](sec=1_700_000_000 + i, nanosec=i * 1013)
        if ros1:
            return T["std_msgs/msg/Header"](seq=i, stamp=t, frame_id=frame)
        return T["std_msgs/msg/Header"](stamp=t, frame_id=frame)

    V = T["geometry_msgs/msg/Vector3"]
    Q = T["geometry_msgs/msg/Quaternion"]
    P = T["geometry_msgs/msg/Point"]

    def vec(cls: Any = V) -> Any:
        x, y, z = rng.normal(size=3)
        return cls(x=x, y=y, z=z)

    def quat() -> Any:
        x, y, z, w = rng.normal(size=4)
        return Q(x=x, y=y, z=z, w=w)

    def pose() -> Any:
        return T["geometry_msgs/msg/Pose"](position=vec(P), orientation=quat())

    def ts_msg(i: int) -> Any:
        return T["geometry_msgs/msg/TransformStamped"](
            header=header(i, ["a", "bé", ""][i % 3]), child_frame_id=f"c{i % 4}",
            transform=T["geometry_msgs/msg/Transform"](translation=vec(), rotation=quat()))

    names = [["j1"], ["j1", "j22"], [], ["j22", "j1", "j333"]]
    out: dict[str, list[Any]] = {
        "sensor_msgs/msg/JointState": [
            T["sensor_msgs/msg/JointState"](
                header=header(i, "base" if i % 2 else "x"), name=names[i % 4],
                position=rng.normal(size=(i * 7) % 5), velocity=rng.normal(size=i % 3),
                effort=rng.normal(size=(i * 3) % 4))
            for i in range(40)],
        "sensor_msgs/msg/Imu": [
            T["sensor_msgs/msg/Imu"](
                header=header(i, f"imu{i % 3}"), orientation=quat(),
                orientation_covariance=rng.normal(size=9), angular_velocity=vec(),
                angular_velocity_covariance=rng.normal(size=9), linear_acceleration=vec(),
                linear_acceleration_covariance=rng.normal(size=9))
            for i in range(30)],
        "geometry_msgs/msg/PoseStamped": [
            T["geometry_msgs/msg/PoseStamped"](header=header(i, "cam" * (i % 3)), pose=pose())
            for i in range(20)],
        "geometry_msgs/msg/PoseWithCovarianceStamped": [
            T["geometry_msgs/msg/PoseWithCovarianceStamped"](
                header=header(i, "map"), pose=T["geometry_msgs/msg/PoseWithCovariance"](
                    pose=pose(), covariance=rng.normal(size=36)))
            for i in range(20)],
        "geometry_msgs/msg/TransformStamped": [ts_msg(i) for i in range(20)],
        "nav_msgs/msg/Odometry": [
            T["nav_msgs/msg/Odometry"](
                header=header(i, "odom"), child_frame_id="base" + "_" * (i % 5),
                pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose(),
                                                               covariance=rng.normal(size=36)),
                twist=T["geometry_msgs/msg/TwistWithCovariance"](
                    twist=T["geometry_msgs/msg/Twist"](linear=vec(), angular=vec()),
                    covariance=rng.normal(size=36)))
            for i in range(20)],
        "tf2_msgs/msg/TFMessage": [
            T["tf2_msgs/msg/TFMessage"](transforms=[ts_msg(i * 3 + k) for k in range(i % 4)])
            for i in range(20)],
    }
    return out


def _serialise(ts: Any, msg: Any, msgtype: str, ros1: bool, little: bool = True) -> bytes:
    if ros1:
        return bytes(ts.serialize_ros1(msg, msgtype))
    return bytes(ts.serialize_cdr(msg, msgtype, little_endian=little))


@pytest.mark.parametrize("enc", ["ros1", "cdr-le", "cdr-be"])
def test_every_type_every_encoding(enc: str) -> None:
    ros1 = enc == "ros1"
    ts = typestore_for(ros1)
    for msgtype, msgs in _messages(ts, ros1).items():
        raws = [_serialise(ts, m, msgtype, ros1, enc != "cdr-be") for m in msgs]
        back = [ts.deserialize_ros1(r, msgtype) if ros1 else ts.deserialize_cdr(r, msgtype)
                for r in raws]
        tab = decode_bulk(msgtype, raws, ros1)
        assert tab is not None, msgtype
        assert_table_equals(tab, back, msgtype)
    # interning: frame ids in order of first appearance
    tab = decode_bulk("sensor_msgs/msg/Imu",
                      [_serialise(ts, m, "sensor_msgs/msg/Imu", ros1)
                       for m in _messages(ts, ros1)["sensor_msgs/msg/Imu"]], ros1)
    assert tab is not None and tab.frames == ("imu0", "imu1", "imu2")


def test_ros1_style_names_and_unsupported_types() -> None:
    ts = typestore_for(True)
    msgs = _messages(ts, True)["sensor_msgs/msg/Imu"]
    raws = [_serialise(ts, m, "sensor_msgs/msg/Imu", True) for m in msgs]
    tab = decode_bulk("sensor_msgs/Imu", raws, True)
    assert isinstance(tab, ImuTable)
    assert decode_bulk("sensor_msgs/msg/NavSatFix", raws, True) is None


def test_empty_input() -> None:
    for msgtype in BULK_TYPES:
        for ros1 in (True, False):
            tab = decode_bulk(msgtype, [], ros1)
            assert tab is not None and len(tab) == 0


def test_hash_collisions_fall_back_to_exact_interning(monkeypatch: pytest.MonkeyPatch) -> None:
    ts = typestore_for(False)
    msgtype = "sensor_msgs/msg/JointState"
    msgs = _messages(ts, False)[msgtype]
    raws = [_serialise(ts, m, msgtype, False) for m in msgs]
    want = decode_bulk(msgtype, raws, False)
    monkeypatch.setattr(bulk, "_hash_spans", lambda b, s, n: np.zeros(s.shape[0], np.uint64))
    monkeypatch.setattr(bulk, "_hash_seqs", lambda i, o, n: np.zeros(o.shape[0], np.uint64))
    got = decode_bulk(msgtype, raws, False)
    assert isinstance(got, JointStateTable) and isinstance(want, JointStateTable)
    assert got.frames == want.frames and got.layouts == want.layouts
    assert got.layout.tolist() == want.layout.tolist()
    assert_table_equals(got, [ts.deserialize_cdr(r, msgtype) for r in raws], msgtype)


# --------------------------------------------------------------------------------------------
# damaged messages: not ok exactly where rosbags refuses them, values equal where it accepts


def _rosbags_ok(ts: Any, raw: bytes, msgtype: str, ros1: bool) -> Any:
    try:
        return ts.deserialize_ros1(raw, msgtype) if ros1 else ts.deserialize_cdr(raw, msgtype)
    except Exception:
        return None


def _damaged(raw: bytes, rng: np.random.Generator) -> list[bytes]:
    """Every truncation, a few appended bytes, and random byte changes (in length fields too)."""
    out = [raw[:k] for k in range(len(raw))] + [raw + b"\0" * k for k in (1, 3, 4, 9)]
    for _ in range(60):
        b = bytearray(raw)
        for _ in range(int(rng.integers(1, 4))):
            b[int(rng.integers(0, len(b)))] = int(rng.integers(0, 256))
        out.append(bytes(b))
    for pos in range(0, min(len(raw), 64), 4):  # large counts and lengths at 4-byte positions
        b = bytearray(raw)
        b[pos:pos + 4] = (0xFFFFFFF0).to_bytes(4, "little")
        out.append(bytes(b))
    b = bytearray(raw)
    out.append(bytes(b[:-1]) + b"\xff")  # a NUL terminator or last byte changed
    return out


@pytest.mark.parametrize("enc", ["ros1", "cdr-le", "cdr-be"])
def test_damaged_messages_are_reported_not_ok(enc: str) -> None:
    ros1 = enc == "ros1"
    ts = typestore_for(ros1)
    rng = np.random.default_rng(11)
    for msgtype, msgs in _messages(ts, ros1).items():
        raws: list[bytes] = []
        for m in msgs[1:4]:
            raws += _damaged(_serialise(ts, m, msgtype, ros1, enc != "cdr-be"), rng)
        raws += [b"", b"\x00", b"\x01\x00\x00\x00", b"\x00\x02\x00\x00" + b"\0" * 64]
        tab = decode_bulk(msgtype, raws, ros1)
        assert tab is not None
        ref = [_rosbags_ok(ts, r, msgtype, ros1) for r in raws]
        want_ok = [m is not None for m in ref]
        assert tab.ok.tolist() == want_ok, msgtype
        assert 0 < sum(want_ok) < len(raws)
        good = [r for r, m in zip(raws, ref, strict=True) if m is not None]
        assert_table_equals(decode_bulk(msgtype, good, ros1), [m for m in ref if m is not None],
                            msgtype)
        # rows of messages not ok are blank
        bad = ~tab.ok
        if isinstance(tab, TFTable):
            assert (tab.count[bad] == 0).all()
            assert not np.isin(tab.msg, np.flatnonzero(bad)).any()
        else:
            assert (tab.stamp_ns[bad] == 0).all() and (tab.frame_id[bad] == -1).all()


def test_non_utf8_strings_are_not_ok() -> None:
    ts = typestore_for(False)
    msgtype = "sensor_msgs/msg/JointState"
    m = _messages(ts, False)[msgtype][3]  # names j22, j1, j333
    raw = _serialise(ts, m, msgtype, False)
    bad = raw.replace(b"j333", b"j\xff33")
    tab = decode_bulk(msgtype, [raw, bad, raw], False)
    assert isinstance(tab, JointStateTable)
    assert _rosbags_ok(ts, bad, msgtype, False) is None
    assert tab.ok.tolist() == [True, False, True]
    assert tab.position_len.tolist() == [len(m.position), 0, len(m.position)]
    assert _bits(tab.position) == _bits(np.concatenate([m.position, m.position]))
    assert tab.layouts == (("j22", "j1", "j333"),)


def test_packed_input_with_spans_in_any_order() -> None:
    ts = typestore_for(False)
    msgtype = "geometry_msgs/msg/PoseStamped"
    msgs = _messages(ts, False)[msgtype]
    raws = [_serialise(ts, m, msgtype, False) for m in msgs]
    p = pack(raws[::-1])
    rev = bulk.Packed(p.buf, p.start[::-1].copy(), p.size[::-1].copy())
    tab = decode_bulk(msgtype, rev, False)
    assert_table_equals(tab, [ts.deserialize_cdr(r, msgtype) for r in raws], msgtype)
    with pytest.raises(ValueError):
        decode_bulk(msgtype, bulk.Packed(p.buf, p.start + 1, p.size), False)


def test_stamps_are_the_series_stamps(recordings: dict[str, Path]) -> None:
    """Independent of rosbags: the writer's input stamps come back from every format."""
    imu = synthetic_series()["imu:link2"]
    for path in recordings.values():
        r = read_raw(path, ["/imu/link2"])["/imu/link2"]
        tab = decode_bulk(r.msgtype, r.data, r.ros1)
        assert isinstance(tab, ImuTable)
        assert tab.stamp_ns.tolist() == imu.stamp_ns.tolist()  # type: ignore[attr-defined]
        assert tab.frames == ("link2_imu",)
        assert int(tab.stamp_ns[0]) >= T0


def _imu_reason(g: np.ndarray, a: np.ndarray) -> np.ndarray:
    # the reason codes written as numpy rules: nan, implausible, zero_accel or 0 per row
    from deflect_cli.io import decode

    why = np.zeros(g.shape[0], dtype=np.uint8)
    finite = np.isfinite(g).all(axis=1) & np.isfinite(a).all(axis=1)
    why[~finite] = decode.NAN
    with np.errstate(over="ignore", invalid="ignore"):
        g2 = g[:, 0] * g[:, 0] + g[:, 1] * g[:, 1] + g[:, 2] * g[:, 2]
        a2 = a[:, 0] * a[:, 0] + a[:, 1] * a[:, 1] + a[:, 2] * a[:, 2]
        wild = finite & ((g2 > decode.MAX_GYRO**2) | (a2 > decode.MAX_ACCEL**2))
    why[wild] = decode.IMPLAUSIBLE
    why[finite & ~wild & (a == 0.0).all(axis=1)] = decode.ZERO_ACCEL
    return why


def _has_orientation(q: np.ndarray, cov0: np.ndarray) -> np.ndarray:
    # an orientation is given (covariance[0] != -1), finite and not all zeros
    return (cov0 != -1.0) & np.isfinite(q).all(axis=1) & (q != 0.0).any(axis=1)


def test_imu_rows_follow_the_numpy_rules() -> None:
    """The fused Imu pass (bulk.imu_rows) against the decoder's rules written in numpy, on rows
    with every case: non-finite, huge (overflowing) and zero values, the -1 covariance flag, an
    all-zero quaternion; on all rows and on a subset."""
    from deflect_cli.io import decode
    from deflect_cli.io.bulk import ImuTable, imu_rows

    rng = np.random.default_rng(5)
    n = 4000
    vals = rng.normal(size=(n, 3 + 9 + 3 + 9 + 3 + 9 + 4)) * 10
    g, a, q = vals[:, 0:3], vals[:, 12:15], vals[:, 24:28]
    cov = vals[:, 28:37]
    pick = rng.random(n)
    g[pick < 0.05, 1] = np.nan
    a[(pick > 0.05) & (pick < 0.1), 2] = np.inf
    g[(pick > 0.1) & (pick < 0.15), 0] = 1e200  # g² overflows to inf
    a[(pick > 0.15) & (pick < 0.2)] = 0.0
    a[(pick > 0.2) & (pick < 0.25), 0] = 600.0
    cov[pick > 0.8, 0] = -1.0
    q[(pick > 0.7) & (pick < 0.75)] = 0.0
    q[(pick > 0.6) & (pick < 0.65), 3] = np.nan
    t = ImuTable(ok=np.ones(n, bool), stamp_ns=np.arange(n, dtype=np.int64),
                 frame_id=np.zeros(n, np.int32), frames=("",), orientation=q,
                 orientation_covariance=cov, angular_velocity=g,
                 angular_velocity_covariance=vals[:, 3:12], linear_acceleration=a,
                 linear_acceleration_covariance=vals[:, 15:24])
    codes = (decode.NAN, decode.IMPLAUSIBLE, decode.ZERO_ACCEL)
    for rows in (np.arange(n), np.flatnonzero(rng.random(n) < 0.5)):
        v, why = imu_rows(t, rows, decode.MAX_GYRO, decode.MAX_ACCEL, codes)
        np.testing.assert_array_equal(why, _imu_reason(g[rows], a[rows]))
        has = _has_orientation(q[rows], cov[rows, 0])
        np.testing.assert_array_equal(v[:, 10], has.astype(float))
        np.testing.assert_array_equal(v[:, 0:3], g[rows])
        np.testing.assert_array_equal(v[:, 3:6], a[rows])
        np.testing.assert_array_equal(v[has, 6:10], q[rows][has])
        assert np.isnan(v[~has, 6:10]).all()
        assert {int(c) for c in why} == {0, *codes}
