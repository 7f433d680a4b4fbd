"""The bulk writer of fixed-layout messages (deflect_cli.io.mcaprows) against the libraries it
stands in for: each payload equals rosbags' ``serialize_cdr`` of the same message, field for
field, and a whole estimate.mcap equals, byte for byte, what mcap's ``Writer`` writes when fed
those messages one by one (the writer estimate.mcap used before); the schema texts are rosbags'
own."""

from __future__ import annotations

import io
from collections.abc import Sequence

import numpy as np
import pandas as pd
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from deflect_cli.io.mcaprows import JOINT_STATE_MSGDEF, TFMESSAGE_MSGDEF, RowBlock, write_rows
from deflect_cli.io.writer import typestore_for
from deflect_cli.kinematics import RobotModel
from deflect_cli.report import recording
from deflect_cli.report.recording import (
    JOINT_STATES,
    JOINT_STATES_HI,
    JOINT_STATES_LO,
    TF_PREFIX,
    TF_TOPIC,
    base_frame,
    joint_positions,
    write_estimate_mcap,
)

from .conftest import ARM4_JOINTS

JS, TFM = "sensor_msgs/msg/JointState", "tf2_msgs/msg/TFMessage"


def _estimate(T: int, joints: Sequence[str], frames: Sequence[str], seed: int = 0,
              t0: int = 1_700_000_000_123_456_789) -> pd.DataFrame:
    """An estimate.csv-shaped table with random values (stamps with sub-second parts, a few
    NaN and signed zeros so that the bytes, not just the values, are compared)."""
    rng = np.random.default_rng(seed)
    stamps = t0 + np.cumsum(rng.integers(1, 40_000_000, size=T))
    cols: dict[str, np.ndarray] = {"stamp_ns": stamps.astype(np.int64)}
    for j in joints:
        for sfx in ("", "_lo", "_hi"):
            cols[j + sfx] = rng.normal(size=T)
    for f in frames:
        for c in ("x", "y", "z", "qx", "qy", "qz", "qw"):
            cols[f"{f}_{c}"] = rng.normal(size=T)
    df = pd.DataFrame(cols)
    if T > 3:
        df.loc[1, joints[0]] = np.nan
        df.loc[2, joints[-1] + "_hi"] = -0.0
    return df


def _rosbags_messages(estimate: pd.DataFrame, robot: RobotModel,
                      frames: Sequence[str]) -> list[tuple[str, int, bytes]]:
    """(topic, stamp, payload) in the writer's order, each serialised by rosbags as
    estimate.mcap's writer did before the bulk one."""
    ts = typestore_for(False)
    T_ = ts.types
    Header, Time = T_["std_msgs/msg/Header"], T_["builtin_interfaces/msg/Time"]
    TS, Transform = T_["geometry_msgs/msg/TransformStamped"], T_["geometry_msgs/msg/Transform"]
    V3, Q = T_["geometry_msgs/msg/Vector3"], T_["geometry_msgs/msg/Quaternion"]
    empty = np.zeros(0)
    joints = [(topic, *joint_positions(robot, estimate, sfx)) for topic, sfx in
              ((JOINT_STATES, ""), (JOINT_STATES_LO, "_lo"), (JOINT_STATES_HI, "_hi"))]
    poses = [(TF_PREFIX + f, estimate[[f"{f}_{c}" for c in "xyz"]].to_numpy(),
              estimate[[f"{f}_{c}" for c in ("qx", "qy", "qz", "qw")]].to_numpy())
             for f in frames]
    out = []
    for i, ns in enumerate(estimate["stamp_ns"].tolist()):
        t = Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
        for topic, names, values in joints:
            msg = T_[JS](header=Header(stamp=t, frame_id=""), name=names,
                         position=np.ascontiguousarray(values[i]), velocity=empty, effort=empty)
            out.append((topic, ns, bytes(ts.serialize_cdr(msg, JS))))
        if frames:
            tf = T_[TFM](transforms=[
                TS(header=Header(stamp=t, frame_id=base_frame(robot)), child_frame_id=child,
                   transform=Transform(translation=V3(x=p[i, 0], y=p[i, 1], z=p[i, 2]),
                                       rotation=Q(x=q[i, 0], y=q[i, 1], z=q[i, 2], w=q[i, 3])))
                for child, p, q in poses])
            out.append((TF_TOPIC, ns, bytes(ts.serialize_cdr(tf, TFM))))
    return out


def _library_file(messages: list[tuple[str, int, bytes]], frames: bool,
                  chunk_size: int = 1024 * 1024) -> bytes:
    """The messages through mcap's Writer, one add_message each (the old estimate.mcap)."""
    ts = typestore_for(False)
    buf = io.BytesIO()
    w = Writer(buf, compression=CompressionType.ZSTD, chunk_size=chunk_size)
    w.start(profile="ros2", library="deflect")
    schema = {mt: w.register_schema(mt, "ros2msg", ts.generate_msgdef(mt, ros_version=2)[0]
                                    .encode()) for mt in (JS, *([TFM] if frames else []))}
    qos = {"offered_qos_profiles": ""}
    chan = {t: w.register_channel(t, "cdr", schema[JS], metadata=qos)
            for t in (JOINT_STATES, JOINT_STATES_LO, JOINT_STATES_HI)}
    if frames:
        chan[TF_TOPIC] = w.register_channel(TF_TOPIC, "cdr", schema[TFM], metadata=qos)
    seq: dict[str, int] = {}
    for topic, ns, data in messages:
        seq[topic] = seq.get(topic, 0) + 1
        w.add_message(chan[topic], log_time=ns, publish_time=ns, sequence=seq[topic], data=data)
    w.finish()
    return buf.getvalue()


def test_schema_texts_are_rosbags_humble_definitions() -> None:
    ts = typestore_for(False)
    assert JOINT_STATE_MSGDEF == ts.generate_msgdef(JS, ros_version=2)[0]
    assert TFMESSAGE_MSGDEF == ts.generate_msgdef(TFM, ros_version=2)[0]


@pytest.mark.parametrize("names", [["a"], ["ab", "c"], ["abc", "defgh", "ij", "k"], []])
def test_joint_state_payloads_equal_rosbags_serialiser(names: list[str]) -> None:
    """Names of every length modulo 4 (each string's padding differs), and none."""
    rng = np.random.default_rng(1)
    T = 5
    stamps = np.array([0, 999_999_999, 1_000_000_000, 1_700_000_000_123_456_789,
                       2**31 * 10**9 - 1], dtype=np.int64)
    values = rng.normal(size=(T, len(names)))
    rows = recording._joint_state_rows(stamps, names, values)
    ts = typestore_for(False)
    T_ = ts.types
    for i, ns in enumerate(stamps.tolist()):
        msg = T_[JS](header=T_["std_msgs/msg/Header"](
            stamp=T_["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9),
            frame_id=""), name=names, position=values[i].copy(), velocity=np.zeros(0),
            effort=np.zeros(0))
        assert rows[i].tobytes() == bytes(ts.serialize_cdr(msg, JS))
        back = ts.deserialize_cdr(rows[i].tobytes(), JS)
        assert back.name == names
        np.testing.assert_array_equal(back.position, values[i])
        assert (back.header.stamp.sec, back.header.stamp.nanosec) == divmod(ns, 10**9)


@pytest.mark.parametrize("frames", [["ee"], ["grasp_point", "link2", "l3"]])
def test_tf_payloads_equal_rosbags_serialiser(frames: list[str]) -> None:
    rng = np.random.default_rng(2)
    T = 4
    stamps = 1_700_000_000_000_000_000 + np.arange(T, dtype=np.int64) * 333_333_333
    poses = [(TF_PREFIX + f, rng.normal(size=(T, 3)), rng.normal(size=(T, 4))) for f in frames]
    rows = recording._tf_rows(stamps, "base", poses)
    ts = typestore_for(False)
    for i in range(T):
        back = ts.deserialize_cdr(rows[i].tobytes(), TFM)
        assert bytes(ts.serialize_cdr(back, TFM)) == rows[i].tobytes()
        assert len(back.transforms) == len(frames)
        for tr, (child, p, q) in zip(back.transforms, poses, strict=True):
            assert (tr.header.frame_id, tr.child_frame_id) == ("base", child)
            t = tr.transform
            assert [t.translation.x, t.translation.y, t.translation.z] == p[i].tolist()
            assert [t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w] == q[i].tolist()
            assert tr.header.stamp.sec * 10**9 + tr.header.stamp.nanosec == stamps[i]


@pytest.mark.parametrize(("T", "frames"), [(1, ["grasp_point"]), (37, []),
                                           (3000, ["grasp_point", "link3"])])
def test_estimate_mcap_equals_the_library_writers_bytes(tmp_path, T: int,
                                                        frames: list[str]) -> None:
    """3000 ticks span several 1 MiB chunks (chunk boundaries, message indexes, the summary)."""
    robot = RobotModel("arm4", ARM4_JOINTS[:3], {"link4_pitch_joint": 0.25})
    est = _estimate(T, robot.joints, frames)
    path = write_estimate_mcap(tmp_path / "estimate.mcap", est, robot, frames)
    want = _library_file(_rosbags_messages(est, robot, frames), bool(frames))
    got = path.read_bytes()
    assert got == want
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == T * (3 + bool(frames))
    if T == 3000:
        assert len(summary.chunk_indexes) > 2


@pytest.mark.parametrize("chunk_size", [1, 100, 1000, 10**9])
def test_write_rows_chunking_equals_the_library_writer(chunk_size: int) -> None:
    """Chunk boundaries at every message, at a few, and one chunk; two blocks on one channel."""
    rng = np.random.default_rng(3)
    T = 23
    stamps = np.sort(rng.integers(0, 10**12, size=T)).astype(np.int64)
    a = rng.integers(0, 256, size=(T, 13), dtype=np.uint8)
    b = rng.integers(0, 256, size=(T, 40), dtype=np.uint8)
    seq = np.arange(1, T + 1, dtype=np.int64)
    schemas = [("s/A", "ros2msg", b"int8 x\n"), ("s/B", "ros2msg", b"")]
    channels = [("/a", "cdr", 1, {"k": "v"}), ("/b", "cdr", 2, {})]
    buf = io.BytesIO()
    write_rows(buf, profile="ros2", library="x", schemas=schemas, channels=channels,
               log_time=stamps, publish_time=stamps + 1,
               blocks=[RowBlock.of(2, b, seq), RowBlock.of(1, a, seq * 2),
                       RowBlock.of(2, a, seq)],
               chunk_size=chunk_size)
    ref = io.BytesIO()
    w = Writer(ref, compression=CompressionType.ZSTD, chunk_size=chunk_size)
    w.start(profile="ros2", library="x")
    for name, enc, data in schemas:
        w.register_schema(name, enc, data)
    for topic, enc, sid, meta in channels:
        w.register_channel(topic, enc, sid, metadata=meta)
    for i, ns in enumerate(stamps.tolist()):
        for ch, data, s in ((2, b, seq), (1, a, seq * 2), (2, a, seq)):
            w.add_message(ch, log_time=ns, publish_time=ns + 1, sequence=int(s[i]),
                          data=data[i].tobytes())
    w.finish()
    assert buf.getvalue() == ref.getvalue()
