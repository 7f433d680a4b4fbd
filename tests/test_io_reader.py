"""read_streams / list_topics on synthetic recordings in every format, and on real data."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from deflect_cli import quat
from deflect_cli.io.align import align, tick_stamps
from deflect_cli.io.reader import StreamRequest, read_streams
from deflect_cli.io.sources import detect_format
from deflect_cli.io.topics import list_topics
from deflect_cli.io.writer import typestore_for, write_recording
from deflect_cli.series import ImuSeries, JointStateSeries, ObservationSeries, OutStream, PoseSeries

from .io_fixtures import JOINTS, T0, synthetic_series, synthetic_streams, write_all_formats

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"

REQUESTS = [
    StreamRequest("reference", "/joint_states", "joint_states"),
    StreamRequest("imu:link2", "/imu/link2", "imu"),
    StreamRequest("imu:link3", "/imu/link3", "imu"),
    StreamRequest("marker:ee", "/marker/ee", "pose"),
    StreamRequest("tf:base", "/tf", "pose", parent_frame="odom", child_frame="base"),
    StreamRequest("reference:log", "/joint_states", "joint_states", time_source="log"),
]


@pytest.fixture(scope="module")
def recordings(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return write_all_formats(tmp_path_factory.mktemp("rec"), synthetic_streams())


@pytest.fixture(scope="module")
def results(recordings: dict[str, Path]) -> dict[str, object]:
    return {fmt: read_streams(p, REQUESTS) for fmt, p in recordings.items()}


def _eq(a: object, b: object) -> None:
    assert type(a) is type(b)
    for f in a.__dataclass_fields__:  # type: ignore[attr-defined]
        x, y = getattr(a, f), getattr(b, f)
        if isinstance(x, np.ndarray):
            np.testing.assert_array_equal(x, y)
        else:
            assert x == y


def test_detect_format(recordings: dict[str, Path]) -> None:
    assert {f: detect_format(p) for f, p in recordings.items()} == {f: f for f in recordings}


def test_series_equal_input_in_every_format(results: dict[str, object]) -> None:
    ref = synthetic_series()
    for fmt, r in results.items():
        s = r.series  # type: ignore[attr-defined]
        assert r.info.format == fmt  # type: ignore[attr-defined]
        _eq(s["reference"], ref["joints"])
        assert s["reference"].names == JOINTS
        _eq(s["imu:link2"], ref["imu:link2"])
        _eq(s["imu:link3"], ref["imu:link3"])
        _eq(s["marker:ee"], ref["marker"])
        _eq(s["tf:base"], ref["tf"])
        js = ref["joints"]
        np.testing.assert_array_equal(s["reference:log"].stamp_ns,
                                      js.stamp_ns + 2_000_000)  # type: ignore[attr-defined]
        assert s["imu:link2"].quat_xyzw is None
        assert all(c.dropped == {} for c in r.counts.values())  # type: ignore[attr-defined]
        assert r.info.message_count == sum(len(x) for x in ref.values())  # type: ignore


def test_aligned_tables_identical_across_formats(results: dict[str, object]) -> None:
    tables = []
    for r in results.values():
        s = r.series  # type: ignore[attr-defined]
        ticks = tick_stamps(T0, T0 + 2_000_000_000, stream=s["reference"].stamp_ns)
        ref, mk, tf = s["reference"], s["marker:ee"], s["tf:base"]
        tables.append(align(ticks, JOINTS, {
            "reference": ObservationSeries(ref.stamp_ns, ref.position, 30_000_000,
                                           "per_column"),
            "marker:ee": ObservationSeries(mk.stamp_ns, mk.position, 40_000_000),
            "marker:ee:q": ObservationSeries(mk.stamp_ns, mk.quat_xyzw, 40_000_000, "slerp"),
            "tf:base": ObservationSeries(tf.stamp_ns, tf.quat_xyzw, 60_000_000, "slerp")}))
    f0 = tables[0].to_frame()
    assert tables[0].missing["marker:ee"] > 0  # the dropout shows
    for t in tables[1:]:
        np.testing.assert_array_equal(t.to_frame().to_numpy(), f0.to_numpy())
        np.testing.assert_array_equal(t.stamp_ns, tables[0].stamp_ns)
        assert t.missing == tables[0].missing


def test_counts_match_raw_iteration(recordings: dict[str, Path]) -> None:
    info, topics = list_topics(recordings["ros2-sqlite3"])
    with AnyReader([recordings["ros2-sqlite3"]]) as r:
        raw = {t: i.msgcount for t, i in r.topics.items()}
    assert {t.topic: t.count for t in topics} == raw
    roles = {t.topic: t.roles for t in topics}
    assert roles["/joint_states"] == ("reference",)
    assert roles["/imu/link2"] == ("imu-raw",)
    assert roles["/marker/ee"] == ("marker",)
    by = {t.topic: t for t in topics}
    assert by["/imu/link2"].rate_hz == pytest.approx(200.0)
    assert by["/marker/ee"].max_gap_s == pytest.approx(13 / 30, abs=1e-6)
    assert len(info.sha256) == 64 and info.size_bytes > 0


def _rand_pose(n: int, seed: int, t: np.ndarray) -> PoseSeries:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    return PoseSeries(t, rng.normal(size=(n, 3)), q / np.linalg.norm(q, axis=1, keepdims=True))


def _T(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    M = np.zeros(q.shape[:-1] + (4, 4))
    M[..., :3, :3] = quat.to_matrix(q)
    M[..., :3, 3] = p
    M[..., 3, 3] = 1
    return M


@pytest.mark.parametrize("name", ["tf.bag", "tf.mcap"])
def test_tf_chain_with_static(tmp_path: Path, name: str) -> None:
    t = T0 + np.arange(10, dtype=np.int64) * 100_000_000
    odom_base = _rand_pose(10, 1, t)
    base_tool = _rand_pose(1, 2, np.array([0], dtype=np.int64))  # static, zero stamp
    path = write_recording(tmp_path / name, [
        OutStream("/tf", odom_base, frame_id="odom", child_frame_id="base",
                  msgtype="tf2_msgs/msg/TFMessage"),
        OutStream("/tf_static", base_tool, frame_id="base", child_frame_id="tool",
                  record_ns=np.array([T0], dtype=np.int64), msgtype="tf2_msgs/msg/TFMessage"),
    ])
    r = read_streams(path, [
        StreamRequest("a", "/tf", "pose", parent_frame="odom", child_frame="tool"),
        StreamRequest("b", "/tf", "pose", parent_frame="tool", child_frame="odom"),
    ])
    want = _T(odom_base.position, odom_base.quat_xyzw) @ _T(base_tool.position,
                                                            base_tool.quat_xyzw)
    a = r.series["a"]
    assert isinstance(a, PoseSeries)
    np.testing.assert_array_equal(a.stamp_ns, t)
    np.testing.assert_allclose(_T(a.position, a.quat_xyzw), want, atol=1e-12)
    b = r.series["b"]
    assert isinstance(b, PoseSeries)
    np.testing.assert_allclose(_T(b.position, b.quat_xyzw), np.linalg.inv(want), atol=1e-12)
    assert r.counts["a"].kept == 10
    for c in r.counts.values():  # the counts add up
        assert c.kept + sum(c.dropped.values()) == c.read


def test_pose_message_types_and_frame_selection(tmp_path: Path) -> None:
    t = T0 + np.arange(6, dtype=np.int64) * 10_000_000
    ps = _rand_pose(6, 3, t)
    path = write_recording(tmp_path / "p.bag", [
        OutStream("/odom", ps, frame_id="odom", child_frame_id="base_link",
                  msgtype="nav_msgs/msg/Odometry"),
        OutStream("/ts", ps, frame_id="world", child_frame_id="ee",
                  msgtype="geometry_msgs/msg/TransformStamped"),
        OutStream("/pwc", ps, frame_id="map",
                  msgtype="geometry_msgs/msg/PoseWithCovarianceStamped"),
    ])
    r = read_streams(path, [
        StreamRequest("odom", "/odom", "pose", child_frame="base_link"),
        StreamRequest("ts", "/ts", "pose", parent_frame="world", child_frame="ee"),
        StreamRequest("pwc", "/pwc", "pose"),
        StreamRequest("other", "/ts", "pose", child_frame="nothing"),
    ])
    for k in ("odom", "ts", "pwc"):
        _eq(r.series[k], ps)
    assert len(r.series["other"]) == 0
    assert r.counts["other"].dropped == {"other_frame": 6}


def test_ros1_profile_mcap_via_mcap_library(tmp_path: Path) -> None:
    """An MCAP with the ros1 profile (rosbags refuses it) is decoded from its schema text."""
    from mcap.writer import Writer

    ts = typestore_for(True)
    s = synthetic_series(0.5)
    imu = s["imu:link2"]
    assert isinstance(imu, ImuSeries)
    msgs = []
    T = ts.types
    for i in range(len(imu)):
        ns = int(imu.stamp_ns[i])
        hdr = T["std_msgs/msg/Header"](seq=i, stamp=T["builtin_interfaces/msg/Time"](
            sec=ns // 10**9, nanosec=ns % 10**9), frame_id="imu")
        v3 = T["geometry_msgs/msg/Vector3"]
        msgs.append((ns, T["sensor_msgs/msg/Imu"](
            header=hdr, orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
            orientation_covariance=np.array([-1.0] + [0.0] * 8),
            angular_velocity=v3(x=imu.gyro[i, 0], y=imu.gyro[i, 1], z=imu.gyro[i, 2]),
            angular_velocity_covariance=np.zeros(9),
            linear_acceleration=v3(x=imu.accel[i, 0], y=imu.accel[i, 1], z=imu.accel[i, 2]),
            linear_acceleration_covariance=np.zeros(9))))
    path = tmp_path / "ros1.mcap"
    with path.open("wb") as f:
        w = Writer(f)
        w.start(profile="ros1", library="test")
        text = ts.generate_msgdef("sensor_msgs/msg/Imu")[0]
        sid = w.register_schema("sensor_msgs/Imu", "ros1msg", text.encode())
        cid = w.register_channel("/imu", "ros1", sid)
        for ns, m in msgs:
            w.add_message(cid, log_time=ns, publish_time=ns,
                          data=bytes(ts.serialize_ros1(m, "sensor_msgs/msg/Imu")))
        w.finish()
    r = read_streams(path, [StreamRequest("imu", "/imu", "imu")], fast=False)
    _eq(r.series["imu"], imu)
    assert any("mcap library" in w for w in r.warnings)
    # the fast path reads the ros1 encoding itself
    r = read_streams(path, [StreamRequest("imu", "/imu", "imu")])
    _eq(r.series["imu"], imu)


def test_fusion_csv_round_trip(tmp_path: Path) -> None:
    csv = DATA / "fusion" / "sensor_data.csv"
    if not csv.exists():
        pytest.skip(f"real data absent: {csv}")
    raw = np.loadtxt(csv, delimiter=",", skiprows=1)
    t = T0 + np.round(raw[:, 0] * 1e9).astype(np.int64)
    imu = ImuSeries(t, np.deg2rad(raw[:, 1:4]), raw[:, 4:7] * 9.80665)
    for name in ("fusion.bag", "fusion.mcap"):
        path = write_recording(tmp_path / name, [OutStream("/imu", imu, frame_id="xio")])
        r = read_streams(path, [StreamRequest("imu", "/imu", "imu")])
        _eq(r.series["imu"], imu)
        assert r.counts["imu"].kept == raw.shape[0]


def _raw_counts(path: Path) -> dict[str, int]:
    with AnyReader([path]) as r:
        return {t: i.msgcount for t, i in r.topics.items()}


REAL = {
    "robot_localization/test1.bag": [
        StreamRequest("imu", "/imu/data", "imu"),
        StreamRequest("odom", "/husky_velocity_controller/odom", "pose"),
    ],
    "robot_localization/test2.bag": [
        StreamRequest("imu", "/imu/data", "imu"),
        StreamRequest("odom", "/jackal_velocity_controller/odom", "pose"),
    ],
    "robot_calibration/ubr1_calibration_poses.bag": [
        StreamRequest("reference", "calibration_joint_states", "joint_states"),
    ],
}


@pytest.mark.parametrize("rel", sorted(REAL))
def test_real_recordings(rel: str) -> None:
    path = DATA / rel
    if not path.exists():
        pytest.skip(f"real data absent: {path}")
    reqs = REAL[rel]
    r = read_streams(path, reqs)
    raw = _raw_counts(path)
    for q in reqs:
        c = r.counts[q.name]
        assert c.read == raw[q.topic]
        assert c.kept + sum(c.dropped.values()) == c.read
        assert len(r.series[q.name]) == c.kept > 0
        s = r.series[q.name]
        assert np.all(np.diff(s.stamp_ns) >= 0)
        qq = s.quat_xyzw if isinstance(s, ImuSeries | PoseSeries) else None
        if q.decoder == "imu":
            assert qq is not None  # /imu/data carries orientation
        if qq is not None:
            np.testing.assert_allclose(np.linalg.norm(qq, axis=1), 1.0, atol=1e-9)
    if "ubr1" in rel:
        js = r.series["reference"]
        assert isinstance(js, JointStateSeries)
        assert len(js.names) == 15 and len(js) == 61
        assert not np.isnan(js.position).any()
    info, topics = list_topics(path)
    assert info.format == "ros1"
    assert {t.topic: t.count for t in topics} == raw
    roles = {t.topic: t.roles for t in topics}
    for q in reqs:
        want = {"imu": "imu-orientation", "pose": "marker", "joint_states": "reference"}[q.decoder]
        assert want in roles[q.topic]


def test_old_sqlite_bag_without_definitions_uses_the_default_typestore(tmp_path):
    # a Foxy-era bag (format 5): no message_definitions table, no type hashes; the reader
    # falls back to rosbags' default ROS2 types for its connections
    import shutil
    import sqlite3

    import yaml

    from deflect_cli.io.reader import StreamRequest, read_streams
    from deflect_cli.io.writer import write_recording
    from deflect_cli.series import JointStateSeries, OutStream

    bag = tmp_path / "old"
    js = JointStateSeries(np.arange(1, 21, dtype=np.int64) * 10_000_000, ("a", "b"),
                          np.random.default_rng(0).random((20, 2)))
    write_recording(bag, [OutStream("/joint_states", js)], storage="sqlite3")
    db = next(bag.glob("*.db3"))
    old = tmp_path / "old_v5"
    old.mkdir()
    with sqlite3.connect(db) as con:
        con.execute("DROP TABLE message_definitions")
        con.execute("DROP TABLE schema")
        con.execute("DROP TABLE metadata")
        con.execute("CREATE TABLE t2 AS SELECT id, name, type, serialization_format, "
                    "offered_qos_profiles FROM topics")
        con.execute("DROP TABLE topics")
        con.execute("ALTER TABLE t2 RENAME TO topics")
    shutil.copy(db, old / "old_v5_0.db3")
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())
    info = meta["rosbag2_bagfile_information"]
    info["version"] = 5
    info["relative_file_paths"] = ["old_v5_0.db3"]
    info["files"][0]["path"] = "old_v5_0.db3"
    for t in info["topics_with_message_count"]:
        t["topic_metadata"].pop("type_description_hash", None)
        t["topic_metadata"]["offered_qos_profiles"] = ""
    info.pop("custom_data", None)
    info.pop("ros_distro", None)
    (old / "metadata.yaml").write_text(yaml.safe_dump(meta))
    res = read_streams(old, [StreamRequest("reference", "/joint_states", "joint_states")])
    got = res.series["reference"]
    np.testing.assert_array_equal(got.stamp_ns, js.stamp_ns)
    np.testing.assert_array_equal(got.position, js.position)
    assert any("no message definitions for sensor_msgs/msg/JointState" in w
               for w in res.warnings)


def test_optional_request_for_an_absent_topic_is_skipped(tmp_path):
    from deflect_cli.errors import TopicError
    from deflect_cli.io.reader import StreamRequest, read_streams
    from deflect_cli.io.writer import write_recording
    from deflect_cli.series import JointStateSeries, OutStream

    js = JointStateSeries(np.arange(1, 6, dtype=np.int64) * 10**7, ("a",), np.zeros((5, 1)))
    log = write_recording(tmp_path / "x.mcap", [OutStream("/joint_states", js)])
    res = read_streams(log, [StreamRequest("r", "/joint_states", "joint_states"),
                             StreamRequest("t", "/truth", "joint_states", optional=True)])
    assert set(res.series) == {"r"} and len(res.series["r"]) == 5
    with pytest.raises(TopicError, match="/truth not in"):
        read_streams(log, [StreamRequest("t", "/truth", "joint_states")])
