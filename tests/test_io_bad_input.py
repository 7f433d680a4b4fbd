"""Broken files and bad samples: errors are one line naming the file/topic; drops are counted."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from deflect_cli.errors import RecordingError, TopicError
from deflect_cli.io.reader import StreamRequest, read_streams
from deflect_cli.io.sources import detect_format
from deflect_cli.io.topics import list_topics
from deflect_cli.io.writer import typestore_for, write_recording
from deflect_cli.series import ImuSeries, JointStateSeries, OutStream, PoseSeries

from .io_fixtures import T0, synthetic_streams

JS = StreamRequest("reference", "/joint_states", "joint_states")


def _one_line(err: pytest.ExceptionInfo[BaseException]) -> str:
    msg = str(err.value)
    assert "\n" not in msg
    return msg


def test_missing_path(tmp_path: Path) -> None:
    with pytest.raises(RecordingError) as e:
        read_streams(tmp_path / "nope.bag", [JS])
    assert "nope.bag" in _one_line(e) and "no such file" in str(e.value)


def test_unknown_extension(tmp_path: Path) -> None:
    p = tmp_path / "rec.txt"
    p.write_text("hello")
    with pytest.raises(RecordingError, match=r"unknown recording format.*\.bag") as e:
        detect_format(p)
    _one_line(e)
    with pytest.raises(RecordingError, match="not a ROS2 bag directory"):
        detect_format(tmp_path)


@pytest.mark.parametrize("name", ["junk.bag", "junk.mcap"])
def test_random_bytes(tmp_path: Path, name: str) -> None:
    p = tmp_path / name
    p.write_bytes(np.random.default_rng(0).bytes(5000))
    with pytest.raises(RecordingError) as e:
        read_streams(p, [JS])
    assert name in _one_line(e)
    with pytest.raises(RecordingError):
        list_topics(p)


@pytest.mark.parametrize("name", ["junk.bag", "junk.mcap"])
def test_random_bytes_after_valid_magic(tmp_path: Path, name: str) -> None:
    magic = b"#ROSBAG V2.0\n" if name.endswith(".bag") else b"\x89MCAP0\r\n"
    p = tmp_path / name
    p.write_bytes(magic + np.random.default_rng(1).bytes(5000))
    with pytest.raises(RecordingError) as e:
        read_streams(p, [JS])
    assert name in _one_line(e)


def test_truncated_bag(tmp_path: Path) -> None:
    p = write_recording(tmp_path / "t.bag", synthetic_streams(4.0))
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(RecordingError) as e:
        read_streams(p, [JS])
    assert "t.bag" in _one_line(e)


def test_truncated_mcap_recovers_with_warning(tmp_path: Path) -> None:
    full = write_recording(tmp_path / "full.mcap", synthetic_streams(6.0))
    data = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.7)])
    whole = read_streams(full, [JS]).series["reference"]
    r = read_streams(cut, [JS])
    part = r.series["reference"]
    assert 0 < len(part) < len(whole)
    np.testing.assert_array_equal(part.stamp_ns, whole.stamp_ns[: len(part)])
    np.testing.assert_array_equal(part.position, whole.position[: len(part)])
    msg = [w for w in r.warnings if "damaged" in w]
    assert len(msg) == 1 and "cut.mcap" in msg[0] and f"of {len(data) * 7 // 10}" in msg[0]
    assert r.info.message_count < read_streams(full, [JS]).info.message_count
    # nothing readable: an error, not an empty result
    cut.write_bytes(data[:60])
    with pytest.raises(RecordingError, match="no readable message") as e:
        read_streams(cut, [JS])
    _one_line(e)


def test_truncated_ros2_mcap_bag_dir_recovers(tmp_path: Path) -> None:
    d = write_recording(tmp_path / "bagdir", synthetic_streams(12.0))  # > 1 MiB: 2 chunks
    f = next(d.glob("*.mcap"))
    data = f.read_bytes()
    f.write_bytes(data[: int(len(data) * 0.8)])
    r = read_streams(d, [JS])
    assert len(r.series["reference"]) > 0
    assert any("damaged" in w for w in r.warnings)


def test_absent_topic_lists_present(tmp_path: Path) -> None:
    p = write_recording(tmp_path / "a.mcap", synthetic_streams(0.2))
    with pytest.raises(TopicError) as e:
        read_streams(p, [StreamRequest("x", "/nope", "imu")])
    msg = _one_line(e)
    assert "/nope" in msg and "/imu/link2" in msg and "/joint_states" in msg


def test_wrong_type(tmp_path: Path) -> None:
    p = write_recording(tmp_path / "a.bag", synthetic_streams(0.2))
    with pytest.raises(TopicError) as e:
        read_streams(p, [StreamRequest("x", "/imu/link2", "joint_states")])
    msg = _one_line(e)
    assert "/imu/link2" in msg and "sensor_msgs/msg/Imu" in msg
    assert "sensor_msgs/msg/JointState" in msg


def test_joint_state_empty_names(tmp_path: Path) -> None:
    t = T0 + np.arange(3, dtype=np.int64)
    pos = np.ones((3, 2))
    pos[1] = np.nan  # written as a message with no names at all
    p = write_recording(tmp_path / "e.bag", [OutStream("/js", JointStateSeries(t, ("a", "b"),
                                                                               pos))])
    with pytest.raises(TopicError, match="/js.*empty name") as e:
        read_streams(p, [StreamRequest("r", "/js", "joint_states")])
    _one_line(e)


def _imu_case() -> tuple[ImuSeries, np.ndarray]:
    ms = 1_000_000
    stamps = np.array([10, 20, 20, 30, 40, 0, 15, 50, 60, 70], dtype=np.int64) * ms
    stamps = np.where(stamps == 0, 0, stamps + T0)
    rng = np.random.default_rng(4)
    g = rng.normal(size=(10, 3))
    a = rng.normal(size=(10, 3)) + [0, 0, 9.8]
    g[2], a[2] = g[1], a[1]  # exact duplicate of 1
    g[3, 1] = np.nan
    a[4] = 0.0
    a[8, 2] = np.inf
    rec = T0 + np.arange(10, dtype=np.int64) * 100 * ms  # arrival order
    return ImuSeries(stamps, g, a), rec


@pytest.mark.parametrize("name", ["c.bag", "c.mcap", "c_sqlite"])
def test_bad_samples_counted(tmp_path: Path, name: str) -> None:
    imu, rec = _imu_case()
    ps = PoseSeries(T0 + np.arange(4, dtype=np.int64) * 10,
                    np.array([[0, 0, 0], [np.nan, 0, 0], [1, 2, 3], [0, 0, 1.0]]),
                    np.array([[0, 0, 0, 1], [0, 0, 0, 1], [0, 0, 0, 0], [0, 0, 0, 2.0]]))
    js = JointStateSeries(T0 + np.arange(3, dtype=np.int64), ("a",), np.ones((3, 1)))
    p = write_recording(tmp_path / name, [OutStream("/imu", imu, record_ns=rec),
                                          OutStream("/pose", ps), OutStream("/js", js)],
                        storage="sqlite3" if "sqlite" in name else None)
    r = read_streams(p, [StreamRequest("imu", "/imu", "imu"),
                         StreamRequest("imu_log", "/imu", "imu", time_source="log"),
                         StreamRequest("pose", "/pose", "pose"),
                         StreamRequest("js", "/js", "joint_states")])
    c = r.counts["imu"]
    assert c.read == 10 and c.kept == 4
    assert c.dropped == {"duplicate": 1, "nan": 2, "zero_accel": 1, "zero_stamp": 1,
                         "backward_jump": 1}
    s = r.series["imu"]
    assert isinstance(s, ImuSeries)
    np.testing.assert_array_equal(s.stamp_ns, imu.stamp_ns[[0, 1, 7, 9]])
    np.testing.assert_array_equal(s.gyro, imu.gyro[[0, 1, 7, 9]])
    # by record time: no zero stamp, no backward jump, no duplicate (distinct record times)
    assert r.counts["imu_log"].dropped == {"nan": 2, "zero_accel": 1}
    cp = r.counts["pose"]
    assert cp.dropped == {"nan": 1, "zero_quaternion": 1} and cp.kept == 2
    sp = r.series["pose"]
    assert isinstance(sp, PoseSeries)
    np.testing.assert_array_equal(sp.quat_xyzw[1], [0, 0, 0, 1.0])  # renormalised
    assert r.counts["js"].kept == 3 and r.counts["js"].dropped == {}


def test_joint_state_nan_value_dropped(tmp_path: Path) -> None:
    from rosbags.rosbag1 import Writer

    ts = typestore_for(True)
    T = ts.types
    p = tmp_path / "n.bag"
    with Writer(p) as w:
        c = w.add_connection("/js", "sensor_msgs/msg/JointState", typestore=ts)
        for i, v in enumerate([[1.0, 2.0], [np.nan, 2.0], [1.0, np.inf], [3.0, 4.0]]):
            hdr = T["std_msgs/msg/Header"](seq=i, stamp=T["builtin_interfaces/msg/Time"](
                sec=100 + i, nanosec=0), frame_id="")
            m = T["sensor_msgs/msg/JointState"](header=hdr, name=["a", "b"],
                                                position=np.array(v), velocity=np.zeros(0),
                                                effort=np.zeros(0))
            w.write(c, (100 + i) * 10**9, bytes(ts.serialize_ros1(m, "sensor_msgs/msg/JointState")))
    r = read_streams(p, [StreamRequest("r", "/js", "joint_states")])
    assert r.counts["r"].dropped == {"nan": 2} and r.counts["r"].kept == 2
    js = r.series["r"]
    assert isinstance(js, JointStateSeries)
    np.testing.assert_array_equal(js.position, [[1.0, 2.0], [3.0, 4.0]])


def test_a_folder_of_mcap_files_is_not_a_bag(tmp_path: Path) -> None:
    # /tmp-like folders hold unrelated recordings: without metadata.yaml, only rosbag2's own
    # file naming (<dir>_<n>.mcap, as a crashed recording leaves it) makes a directory a bag
    write_recording(tmp_path / "one.mcap", synthetic_streams(0.2))
    with pytest.raises(RecordingError, match="not a ROS2 bag directory.*give its path"):
        detect_format(tmp_path)
    d = write_recording(tmp_path / "crashed", synthetic_streams(0.2))
    (d / "metadata.yaml").unlink()
    assert detect_format(d) == "ros2-mcap"
