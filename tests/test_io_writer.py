"""write_recording read back with independent readers (rosbags' AnyReader, the mcap library)."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from deflect_cli.errors import RecordingError
from deflect_cli.io.writer import write_recording
from deflect_cli.series import ImuSeries, OutStream, PoseSeries

from .io_fixtures import JOINTS, synthetic_series, synthetic_streams, write_all_formats


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return write_all_formats(tmp_path_factory.mktemp("w"), synthetic_streams())


def _raw(path: Path) -> dict[str, list[tuple[int, object]]]:
    out: dict[str, list[tuple[int, object]]] = {}
    with AnyReader([path]) as r:
        for c, t, raw in r.messages():
            out.setdefault(c.topic, []).append((t, r.deserialize(raw, c.msgtype)))
    return out


def _ns(stamp: object) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)  # type: ignore[attr-defined]


@pytest.mark.parametrize("fmt", ["ros1", "ros2-mcap", "ros2-sqlite3", "mcap"])
def test_anyreader_reads_back_values(written: dict[str, Path], fmt: str) -> None:
    s = synthetic_series()
    raw = _raw(written[fmt])
    js = s["joints"]
    msgs = raw["/joint_states"]
    assert len(msgs) == len(js)  # type: ignore[arg-type]
    for i, (t, m) in enumerate(msgs):
        assert t == js.stamp_ns[i] + 2_000_000  # type: ignore[attr-defined]
        assert _ns(m.header.stamp) == js.stamp_ns[i]  # type: ignore[attr-defined]
        row = js.position[i]  # type: ignore[attr-defined]
        present = ~np.isnan(row)
        assert list(m.name) == [n for n, p in zip(JOINTS, present, strict=True) if p]
        np.testing.assert_array_equal(m.position, row[present])
    imu = s["imu:link2"]
    assert isinstance(imu, ImuSeries)
    got = raw["/imu/link2"]
    assert [t for t, _ in got] == imu.stamp_ns.tolist()
    g = np.array([[m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z]
                  for _, m in got])
    a = np.array([[m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z]
                  for _, m in got])
    np.testing.assert_array_equal(g, imu.gyro)
    np.testing.assert_array_equal(a, imu.accel)
    assert all(m.orientation_covariance[0] == -1.0 for _, m in got)
    assert all(m.header.frame_id == "link2_imu" for _, m in got)
    tf = s["tf"]
    assert isinstance(tf, PoseSeries)
    got_tf = raw["/tf"]
    q = np.array([[tr.transform.rotation.x, tr.transform.rotation.y, tr.transform.rotation.z,
                   tr.transform.rotation.w] for _, m in got_tf for tr in m.transforms])
    np.testing.assert_array_equal(q, tf.quat_xyzw)
    assert {(tr.header.frame_id, tr.child_frame_id) for _, m in got_tf
            for tr in m.transforms} == {("odom", "base")}


def test_record_time_order_interleaved(written: dict[str, Path]) -> None:
    for p in written.values():
        with AnyReader([p]) as r:
            ts = [t for _, t, _ in r.messages()]
        assert ts == sorted(ts)


def test_mcap_library_reads_bare_mcap(written: dict[str, Path]) -> None:
    from mcap.reader import make_reader

    s = synthetic_series()
    marker = s["marker"]
    assert isinstance(marker, PoseSeries)
    with written["mcap"].open("rb") as f:
        rd = make_reader(f)
        assert rd.get_header().profile == "ros2"
        summary = rd.get_summary()
        assert summary is not None
        schemas = {sc.name: sc.encoding for sc in summary.schemas.values()}
        assert schemas["geometry_msgs/msg/PoseStamped"] == "ros2msg"
        assert {ch.message_encoding for ch in summary.channels.values()} == {"cdr"}
        from rosbags.typesys import Stores, get_typestore

        ts = get_typestore(Stores.ROS2_HUMBLE)
        pos = []
        for _sc, _ch, msg in rd.iter_messages(topics=["/marker/ee"]):
            m = ts.deserialize_cdr(msg.data, "geometry_msgs/msg/PoseStamped")
            pos.append([m.pose.position.x, m.pose.position.y, m.pose.position.z])
            assert msg.publish_time == _ns(m.header.stamp)
    np.testing.assert_array_equal(np.array(pos), marker.position)


def test_deterministic(tmp_path: Path) -> None:
    streams = synthetic_streams(0.5)
    for name in ("a.bag", "b.mcap"):
        p1 = write_recording(tmp_path / ("1" + name), streams)
        p2 = write_recording(tmp_path / ("2" + name), streams)
        assert hashlib.sha256(p1.read_bytes()).digest() == hashlib.sha256(p2.read_bytes()).digest()


def test_imu_orientation_and_pose_types(tmp_path: Path) -> None:
    t = np.array([1, 2, 3], dtype=np.int64) * 1_000_000_000
    q = np.array([[0, 0, 0, 1.0], [0, 0, 0.6, 0.8], [0.6, 0, 0, 0.8]])
    imu = ImuSeries(t, np.ones((3, 3)), np.ones((3, 3)), q)
    ps = PoseSeries(t, np.arange(9.0).reshape(3, 3), q)
    streams = [OutStream("/imu", imu)] + [
        OutStream(f"/p{k}", ps, frame_id="odom", child_frame_id="base", msgtype=mt)
        for k, mt in enumerate(["geometry_msgs/msg/TransformStamped", "nav_msgs/msg/Odometry",
                                "geometry_msgs/msg/PoseWithCovarianceStamped"])
    ]
    for name in ("o.bag", "o.mcap"):
        raw = _raw(write_recording(tmp_path / name, streams))
        got = np.array([[m.orientation.x, m.orientation.y, m.orientation.z, m.orientation.w]
                        for _, m in raw["/imu"]])
        np.testing.assert_array_equal(got, q)
        assert all(m.orientation_covariance[0] == 0.0 for _, m in raw["/imu"])
        assert raw["/p1"][2][1].child_frame_id == "base"
        assert raw["/p1"][2][1].pose.pose.position.z == 8.0
        assert raw["/p0"][1][1].transform.rotation.z == 0.6
        assert raw["/p2"][0][1].pose.pose.orientation.w == 1.0


def test_existing_path_refused(tmp_path: Path) -> None:
    p = tmp_path / "x.bag"
    p.write_bytes(b"")
    with pytest.raises(RecordingError, match="exists"):
        write_recording(p, synthetic_streams(0.2))


def test_bad_msgtype(tmp_path: Path) -> None:
    s = synthetic_series(0.2)
    with pytest.raises(ValueError, match="msgtype"):
        write_recording(tmp_path / "x.bag", [OutStream("/i", s["imu:link2"],  # type: ignore
                                                       msgtype="nav_msgs/msg/Odometry")])
