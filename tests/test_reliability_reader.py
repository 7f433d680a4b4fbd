"""Broken recordings read without silent losses (the reliability issue): one bad stamp, an
undecodable message, duplicate joints, conflicting stamps, absurd IMU values, placeholder
orientations, degenerate times, a bag without metadata.yaml.

Every recording is made here with the project's writer, or written message by message with
rosbags / mcap from messages built with rosbags' types. Each case is read by both paths of
``read_streams`` (the fast bulk path and rosbags, ``fast=False``), which must agree."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from deflect_cli.errors import RecordingError, TopicError
from deflect_cli.io.reader import StreamRequest, read_streams
from deflect_cli.io.topics import list_topics
from deflect_cli.io.writer import typestore_for, write_recording
from deflect_cli.series import ImuSeries, JointStateSeries, OutStream, PoseSeries

from .io_fixtures import FORMATS, T0

JS = StreamRequest("reference", "/joint_states", "joint_states")
IMU = StreamRequest("imu", "/imu", "imu")
HOUR = 3600 * 10**9
PATHS = [True, False]  # fast, rosbags


def _write(tmp: Path, fmt: str, streams: list[OutStream]) -> Path:
    name, storage = FORMATS[fmt]
    return write_recording(tmp / name, streams, storage=storage)


def _joint_series(n: int = 500, rate: float = 100.0, seed: int = 1) -> JointStateSeries:
    t = T0 + np.round(np.arange(n) * 1e9 / rate).astype(np.int64)
    pos = np.random.default_rng(seed).uniform(-1, 1, size=(n, 3))
    return JointStateSeries(t, ("a", "b", "c"), pos)


def _imu_series(n: int = 1000, rate: float = 200.0, seed: int = 2) -> ImuSeries:
    rng = np.random.default_rng(seed)
    t = T0 + np.round(np.arange(n) * 1e9 / rate).astype(np.int64)
    return ImuSeries(t, rng.normal(scale=0.3, size=(n, 3)),
                     rng.normal(scale=0.2, size=(n, 3)) + [0.0, 0.0, 9.81])


def _same_result(a: Any, b: Any) -> None:
    """Two ReadResults with equal series (bit for bit) and counts."""
    assert set(a.series) == set(b.series)
    for k in a.series:
        x, y = a.series[k], b.series[k]
        assert type(x) is type(y), k
        for f in x.__dataclass_fields__:
            u, v = getattr(x, f), getattr(y, f)
            if isinstance(u, np.ndarray) or isinstance(v, np.ndarray):
                assert u is not None and v is not None, (k, f)
                np.testing.assert_array_equal(u, v, err_msg=f"{k}.{f}")
            else:
                assert u == v, (k, f)
    assert {k: c.as_dict() for k, c in a.counts.items()} == {
        k: c.as_dict() for k, c in b.counts.items()}


def _read(path: Path, reqs: list[StreamRequest], fast: bool) -> Any:
    try:
        return read_streams(path, reqs, fast=fast)
    except TypeError as err:  # a reader of before the fast path (to show the tests fail there)
        if "fast" not in str(err):
            raise
        return read_streams(path, reqs)


def _topics(path: Path, fast: bool) -> Any:
    try:
        return list_topics(path, fast=fast)
    except TypeError as err:
        if "fast" not in str(err):
            raise
        return list_topics(path)


def _both(path: Path, reqs: list[StreamRequest]) -> Any:
    """read_streams by both paths, checked equal; the fast one's result."""
    fast = _read(path, reqs, True)
    _same_result(fast, _read(path, reqs, False))
    return fast


# ---------------------------------------------------------------- 3: one future stamp


@pytest.mark.parametrize("fmt", list(FORMATS))
def test_one_future_joint_state_stamp_costs_one_sample(tmp_path: Path, fmt: str) -> None:
    js = _joint_series()
    bad = js.stamp_ns.copy()
    bad[100] += 2 * HOUR  # the header says +2 h; it was recorded on time
    path = _write(tmp_path, fmt, [OutStream("/joint_states", JointStateSeries(
        bad, js.names, js.position), record_ns=js.stamp_ns)])
    r = _both(path, [JS])
    c = r.counts["reference"]
    assert (c.read, c.kept, c.dropped) == (500, 499, {"outlier_stamp": 1})
    keep = np.arange(500) != 100
    np.testing.assert_array_equal(r.series["reference"].stamp_ns, js.stamp_ns[keep])
    np.testing.assert_array_equal(r.series["reference"].position, js.position[keep])


def test_one_future_imu_stamp_costs_one_sample(tmp_path: Path) -> None:
    imu = _imu_series(1001)
    bad = imu.stamp_ns.copy()
    bad[200] += 2 * HOUR
    path = write_recording(tmp_path / "i.mcap", [OutStream("/imu", ImuSeries(
        bad, imu.gyro, imu.accel), record_ns=imu.stamp_ns)])
    r = _both(path, [IMU])
    c = r.counts["imu"]
    assert (c.kept, c.dropped) == (1000, {"outlier_stamp": 1})
    assert r.series["imu"].stamp_ns.max() < T0 + HOUR  # the bad one is not kept


@pytest.mark.parametrize("where", [0, 499])
def test_a_future_stamp_at_either_end(tmp_path: Path, where: int) -> None:
    js = _joint_series()
    bad = js.stamp_ns.copy()
    bad[where] += 2 * HOUR
    path = write_recording(tmp_path / "e.bag", [OutStream("/joint_states", JointStateSeries(
        bad, js.names, js.position), record_ns=js.stamp_ns)])
    c = _both(path, [JS]).counts["reference"]
    assert (c.kept, c.dropped) == (499, {"outlier_stamp": 1})


def test_past_spike_and_late_samples(tmp_path: Path) -> None:
    js = _joint_series()
    bad = js.stamp_ns.copy()
    bad[300] -= 2 * HOUR  # a stamp hours in the past: an outlier too
    rec = js.stamp_ns.copy()
    rec[50], rec[51] = rec[52] + 1000, rec[52] + 2000  # 50 and 51 arrive after 52: late
    path = write_recording(tmp_path / "p.mcap", [OutStream("/joint_states", JointStateSeries(
        bad, js.names, js.position), record_ns=rec)])
    c = _both(path, [JS]).counts["reference"]
    assert c.dropped == {"outlier_stamp": 1, "backward_jump": 2}  # a genuine jump stays one
    assert c.kept == 497


def test_gaps_and_clock_steps_are_not_outliers(tmp_path: Path) -> None:
    js = _joint_series()
    t = js.stamp_ns.copy()
    t[200:] += 30 * 10**9  # a 30 s pause
    t[203] += 5 * 10**9  # and a lone sample in a second pause (in order)
    t[204:] += 10 * 10**9
    path = write_recording(tmp_path / "g.bag", [OutStream("/joint_states", JointStateSeries(
        t, js.names, js.position))])
    c = _both(path, [JS]).counts["reference"]
    assert (c.kept, c.dropped) == (500, {})


# ---------------------------------------------------------------- 4: undecodable messages

UNPARSABLE = "this is not a message definition {{{\n"


def _mcap_messages(path: Path, channels: list[tuple[str, str, str, str]],
                   msgs: list[tuple[int, int, bytes]], profile: str = "ros2") -> Path:
    """A bare MCAP: channels (topic, schema name, schema encoding, schema text) and messages
    (channel index, log time, payload), written with the mcap library."""
    from mcap.writer import CompressionType, Writer

    with path.open("wb") as f:
        w = Writer(f, compression=CompressionType.NONE, chunk_size=4096)
        w.start(profile=profile, library="test")
        ids = []
        for topic, name, enc, text in channels:
            sid = w.register_schema(name, enc, text.encode())
            ids.append(w.register_channel(topic, "cdr", sid))
        for k, (ch, t, data) in enumerate(msgs):
            w.add_message(ids[ch], log_time=t, publish_time=t, data=data, sequence=k)
        w.finish()
    return path


def _cdr(mt: str, msg: Any) -> bytes:
    return bytes(typestore_for(False).serialize_cdr(msg, mt))


def _imu_msg(ns: int, g: tuple[float, float, float] = (0.0, 0.0, 0.0),
             a: tuple[float, float, float] = (0.0, 0.0, 9.81),
             q: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0), cov0: float = -1.0,
             ros1: bool = False) -> Any:
    T = typestore_for(ros1).types
    stamp = T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)
    hdr = (T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id="imu") if ros1
           else T["std_msgs/msg/Header"](stamp=stamp, frame_id="imu"))
    V = T["geometry_msgs/msg/Vector3"]
    cov = np.zeros(9)
    cov[0] = cov0
    return T["sensor_msgs/msg/Imu"](
        header=hdr, orientation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
        orientation_covariance=cov, angular_velocity=V(x=g[0], y=g[1], z=g[2]),
        angular_velocity_covariance=np.zeros(9), linear_acceleration=V(x=a[0], y=a[1], z=a[2]),
        linear_acceleration_covariance=np.zeros(9))


def _js_msg(ns: int, names: list[str], pos: list[float], ros1: bool = False) -> Any:
    T = typestore_for(ros1).types
    stamp = T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)
    hdr = (T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id="") if ros1
           else T["std_msgs/msg/Header"](stamp=stamp, frame_id=""))
    return T["sensor_msgs/msg/JointState"](header=hdr, name=names,
                                           position=np.asarray(pos, dtype=np.float64),
                                           velocity=np.zeros(0), effort=np.zeros(0))


def _schema(mt: str) -> str:
    return str(typestore_for(False).generate_msgdef(mt, ros_version=2)[0])


def test_an_unparsable_unused_schema_loses_nothing(tmp_path: Path) -> None:
    # rosbags refuses this file (a schema it cannot parse): the mcap library reads it, and
    # used to stop at the first message of the unused topic
    t = T0 + np.arange(300, dtype=np.int64) * 5_000_000
    msgs = []
    for k, ns in enumerate(t.tolist()):
        msgs.append((0, ns, _cdr("sensor_msgs/msg/Imu", _imu_msg(ns, g=(0.01 * k, 0.0, 0.0)))))
        if k % 3 == 0:
            msgs.append((1, ns + 1, b"\x00\x01\x00\x00garbage"))
    path = _mcap_messages(tmp_path / "w.mcap", [
        ("/imu", "sensor_msgs/msg/Imu", "ros2msg", _schema("sensor_msgs/msg/Imu")),
        ("/weird", "custom_msgs/msg/Thing", "ros2msg", UNPARSABLE)], msgs)
    r = _both(path, [IMU])
    assert r.counts["imu"].kept == 300
    np.testing.assert_allclose(r.series["imu"].gyro[:, 0], 0.01 * np.arange(300))
    for fast in PATHS:
        info, topics = _topics(path, fast)
        by = {x.topic: x for x in topics}
        assert by["/imu"].count == 300 and by["/weird"].count == 100
        assert info.message_count == 400


@pytest.mark.parametrize("fmt", list(FORMATS))
def test_a_corrupt_joint_state_is_skipped_and_counted(tmp_path: Path, fmt: str) -> None:
    js = _joint_series()
    path = _write(tmp_path, fmt, [OutStream("/joint_states", js)])
    good = read_streams(path, [JS])
    bad = _corrupt(path, tmp_path / ("bad_" + path.name), "/joint_states", {150})
    for fast in PATHS:
        r = _read(bad, [JS], fast)
        c = r.counts["reference"]
        assert (c.read, c.kept, c.dropped) == (500, 499, {"undecodable": 1}), fast
        keep = np.arange(500) != 150
        np.testing.assert_array_equal(r.series["reference"].position,
                                      good.series["reference"].position[keep])
        assert any("/joint_states: 1 messages do not decode" in w for w in r.warnings)
        _, topics = _topics(bad, fast)
        assert {x.topic: x.undecodable for x in topics}["/joint_states"] == 1


def test_nothing_decodable_is_an_error(tmp_path: Path) -> None:
    path = write_recording(tmp_path / "a.bag", [OutStream("/joint_states", _joint_series(20))])
    bad = _corrupt(path, tmp_path / "b.bag", "/joint_states", set(range(20)))
    for fast in PATHS:
        with pytest.raises(RecordingError, match=r"b\.bag: topic /joint_states: none of its 20 "
                                                 r"messages decodes") as e:
            _read(bad, [JS], fast)
        assert "\n" not in str(e.value)


def _corrupt(src: Path, dst: Path, topic: str, which: set[int]) -> Path:
    """A copy of ``src`` (any format) in which messages ``which`` of ``topic`` are cut to
    half their bytes, rewritten message by message with rosbags' writers."""
    from rosbags.highlevel import AnyReader

    ros1 = src.suffix == ".bag"
    rows = []
    with AnyReader([src], default_typestore=typestore_for(ros1)) as r:
        conns = {c.id: (c.topic, c.msgtype) for c in r.connections}
        k = 0
        for c, t, raw in r.messages():
            data = bytes(raw)
            if c.topic == topic:
                if k in which:
                    data = data[: len(data) // 2]
                k += 1
            rows.append((c.id, int(t), data))
    ts = typestore_for(ros1)
    if ros1:
        from rosbags.rosbag1 import Writer as W1

        with W1(dst) as w:
            out = {cid: w.add_connection(tp, mt, typestore=ts) for cid, (tp, mt) in conns.items()}
            for cid, t, data in rows:
                w.write(out[cid], t, data)
    elif src.suffix == ".mcap":
        _mcap_messages(dst, [(tp, mt, "ros2msg", _schema(mt)) for tp, mt in conns.values()],
                       [(list(conns).index(cid), t, data) for cid, t, data in rows])
    else:
        from rosbags.rosbag2 import StoragePlugin
        from rosbags.rosbag2 import Writer as W2

        plugin = (StoragePlugin.SQLITE3 if any(src.glob("*.db3")) else StoragePlugin.MCAP)
        with W2(dst, version=W2.VERSION_LATEST, storage_plugin=plugin) as w:
            out = {cid: w.add_connection(tp, mt, typestore=ts) for cid, (tp, mt) in conns.items()}
            for cid, t, data in rows:
                w.write(out[cid], t, data)
    return dst


# ---------------------------------------------------------------- 7: silent wrong θref


def _bag_of(path: Path, topic: str, mt: str, msgs: list[tuple[int, Any]]) -> Path:
    """A ROS1 bag of messages ``(log time, message object)`` on one topic."""
    from rosbags.rosbag1 import Writer

    ts = typestore_for(True)
    with Writer(path) as w:
        c = w.add_connection(topic, mt, typestore=ts)
        for t, m in msgs:
            w.write(c, t, bytes(ts.serialize_ros1(m, mt)))
    return path


def test_duplicate_joint_names(tmp_path: Path) -> None:
    msgs = []
    for i in range(10):
        ns = T0 + i * 10_000_000
        if i == 3:  # "b" twice, the copies differ by 1 rad: which one is θref?
            m = _js_msg(ns, ["a", "b", "b"], [0.1, 0.2, 1.2], ros1=True)
        elif i == 6:  # "a" twice, equal copies: used once
            m = _js_msg(ns, ["a", "b", "a"], [0.5, 0.6, 0.5], ros1=True)
        else:
            m = _js_msg(ns, ["a", "b"], [0.1 * i, 0.2 * i], ros1=True)
        msgs.append((ns, m))
    path = _bag_of(tmp_path / "d.bag", "/joint_states", "sensor_msgs/msg/JointState", msgs)
    r = _both(path, [JS])
    c = r.counts["reference"]
    assert (c.kept, c.dropped) == (9, {"duplicate_joint": 1})
    js = r.series["reference"]
    assert js.names == ("a", "b")
    np.testing.assert_array_equal(js.position[5], [0.5, 0.6])  # message 6
    assert not (js.position == 1.2).any()
    assert any("name a joint twice with equal values" in w for w in r.warnings)


@pytest.mark.parametrize("fmt", list(FORMATS))
def test_conflicting_and_duplicate_stamps(tmp_path: Path, fmt: str) -> None:
    js = _joint_series(500)
    t = np.concatenate([js.stamp_ns, js.stamp_ns[:10], js.stamp_ns[20:25]])
    pos = np.concatenate([js.position, js.position[:10] + 0.5, js.position[20:25]])
    order = np.argsort(t, kind="stable")
    twice = JointStateSeries(t[order], js.names, pos[order])
    path = _write(tmp_path, fmt, [OutStream("/joint_states", twice)])
    r = _both(path, [JS])
    c = r.counts["reference"]
    assert c.read == 515
    assert c.dropped == {"conflicting_stamp": 20, "duplicate": 5}
    assert c.kept == 490  # the 10 conflicting stamps lose both samples
    s = r.series["reference"]
    assert np.unique(s.stamp_ns).shape[0] == s.stamp_ns.shape[0]  # one row per stamp
    np.testing.assert_array_equal(s.stamp_ns, js.stamp_ns[10:])


def test_disjoint_joints_on_one_stamp_are_kept(tmp_path: Path) -> None:
    # an arm and a gripper publishing on one topic at the same stamps do not conflict
    msgs = []
    for i in range(20):
        ns = T0 + i * 10_000_000
        msgs.append((ns, _js_msg(ns, ["a", "b"], [0.1 * i, 0.2 * i], ros1=True)))
        msgs.append((ns + 1, _js_msg(ns, ["g"], [0.03 * i], ros1=True)))
    path = _bag_of(tmp_path / "g.bag", "/joint_states", "sensor_msgs/msg/JointState", msgs)
    c = _both(path, [JS]).counts["reference"]
    assert (c.kept, c.dropped) == (40, {})


# ---------------------------------------------------------------- 8: absurd IMU values


def test_absurd_imu_values_are_implausible(tmp_path: Path) -> None:
    imu = _imu_series(400)
    g, a = imu.gyro.copy(), imu.accel.copy()
    g[10] = [1e300, 0.0, 0.0]  # finite
    g[20] = [0.0, 150.0, 0.0]  # 150 rad/s: no MEMS gyro reads that
    a[30] = [0.0, 0.0, 600.0]  # 61 g
    g[40] = [99.0, 0.0, 0.0]  # fast, but possible
    path = write_recording(tmp_path / "x.mcap", [OutStream("/imu", ImuSeries(imu.stamp_ns, g,
                                                                             a))])
    r = _both(path, [IMU])
    c = r.counts["imu"]
    assert (c.kept, c.dropped) == (397, {"implausible": 3})
    assert np.abs(r.series["imu"].gyro).max() == 99.0


def test_run_with_a_1e300_gyro_sample(tmp_path: Path) -> None:
    from click.testing import CliRunner

    from deflect_cli.cli import main
    from deflect_cli.config import load_config
    from deflect_cli.pipeline.simulate import simulate

    from .conftest import ROOT

    cfg_path = ROOT / "configs" / "arm4_imu_ee.toml"
    sim = simulate(load_config(cfg_path), duration=3.0, seed=4)
    streams = []
    for st in sim.streams:
        s = st.series
        if isinstance(s, ImuSeries) and st.topic == sim.streams[1].topic or (
                isinstance(s, ImuSeries) and not any(isinstance(x.series, ImuSeries)
                                                     for x in streams)):
            g = s.gyro.copy()
            g[100] = [1e300, 0.0, 0.0]
            s = ImuSeries(s.stamp_ns, g, s.accel, s.quat_xyzw)
        streams.append(OutStream(st.topic, s, st.frame_id, st.record_ns, st.child_frame_id,
                                 st.msgtype))
    log = write_recording(tmp_path / "big_gyro.mcap", streams)
    res = CliRunner().invoke(main, ["run", str(cfg_path), str(log), "-o", str(tmp_path / "o"),
                                    "--set", "filter.particles=64"], catch_exceptions=False)
    assert res.exit_code == 0, res.stderr
    assert "internal error" not in res.stderr
    assert "implausible: 1" in res.stderr


# ---------------------------------------------------------------- raw IMUs: no orientation


def test_phidgets_raw_imu_zero_orientation() -> None:
    from .conftest import shared_data

    path = shared_data("imu_tools", "phidgets_imu_upside_down.bag")
    for fast in PATHS:
        _, topics = _topics(path, fast)
        raw = {t.topic: t for t in topics}["/imu/data_raw"]
        assert raw.orientation == "zeros" and raw.roles == ("imu-raw",)
    r = _both(path, [StreamRequest("imu", "/imu/data_raw", "imu")])
    c = r.counts["imu"]
    assert c.kept == c.read > 1000 and c.dropped == {}  # no zero_quaternion drops
    assert r.series["imu"].quat_xyzw is None
    from deflect_cli.pipeline.inspect import config_skeleton

    cfg = config_skeleton(topics, "robot.urdf", ["j"], ["imu_link"])
    imu = next(b for b in cfg.split("[[imu]]")[1:] if '"/imu/data_raw"' in b)
    assert 'orientation = "vqf_offline"' in imu


@pytest.mark.parametrize("kind", ["constant", "zeros", "real", "partial"])
def test_written_orientations(tmp_path: Path, kind: str) -> None:
    imu = _imu_series(300)
    n = len(imu)
    rng = np.random.default_rng(5)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    if kind == "constant":
        q[:] = [0.0, 0.0, 0.0, 1.0]
    elif kind == "zeros":
        q[:] = 0.0
    elif kind == "partial":
        q[:10] = 0.0  # a filter that outputs zeros until it converges
    path = write_recording(tmp_path / "o.bag", [OutStream("/imu", ImuSeries(
        imu.stamp_ns, imu.gyro, imu.accel, q))])  # written with covariance 0: "given"
    r = _both(path, [IMU])
    c = r.counts["imu"]
    assert (c.kept, c.dropped) == (300, {})
    s = r.series["imu"]
    _, topics = list_topics(path)
    info = {t.topic: t for t in topics}["/imu"]
    from deflect_cli.pipeline.inspect import config_skeleton

    mode = "message" if kind in ("real", "partial") else "vqf_offline"
    assert f'orientation = "{mode}"' in config_skeleton(topics, "r.urdf", ["j"], ["imu"])
    if kind in ("constant", "zeros"):
        assert s.quat_xyzw is None
        assert info.orientation == kind and info.roles == ("imu-raw",)
    else:
        assert s.quat_xyzw is not None
        assert info.orientation == "real" and "imu-orientation" in info.roles
        missing = np.isnan(s.quat_xyzw).any(axis=1)
        assert missing.sum() == (10 if kind == "partial" else 0)
        np.testing.assert_allclose(s.quat_xyzw[~missing], q[~missing], atol=1e-12)


# ---------------------------------------------------------------- 10: degenerate times


def test_all_log_times_equal(tmp_path: Path) -> None:
    js = _joint_series()
    path = write_recording(tmp_path / "l.mcap", [OutStream(
        "/joint_states", js, record_ns=np.full(len(js), T0, dtype=np.int64))])
    req = StreamRequest("reference", "/joint_states", "joint_states", time_source="log")
    for fast in PATHS:
        with pytest.raises(TopicError, match=r'/joint_states: its 500 messages have 1 distinct '
                                             r'log \(record\) times.*time\.source = "header"'):
            _read(path, [req], fast)
    c = _both(path, [JS]).counts["reference"]  # by their header stamps: fine
    assert (c.kept, c.dropped) == (500, {})


# ---------------------------------------------------------------- 12: no metadata.yaml


def test_sqlite_bag_without_metadata(tmp_path: Path) -> None:
    js = _joint_series()
    imu = _imu_series()
    path = write_recording(tmp_path / "crashed", [OutStream("/joint_states", js),
                                                  OutStream("/imu", imu)], storage="sqlite3")
    whole = read_streams(path, [JS, IMU])
    (path / "metadata.yaml").unlink()
    r = _both(path, [JS, IMU])
    _same_result(r, whole)
    assert r.info.message_count == len(js) + len(imu)
    info, topics = list_topics(path)
    assert {t.topic: t.count for t in topics} == {"/joint_states": 500, "/imu": 1000}


# ---------------------------------------------------------------- the fast path's order


def test_out_of_order_chunks_give_rosbags_order(tmp_path: Path) -> None:
    # messages written out of log-time order in small chunks: the fast path decodes them
    # chunk by chunk and must still put them in rosbags' order (names, jumps, duplicates)
    rng = np.random.default_rng(8)
    order = rng.permutation(400)
    msgs = []
    for i in order.tolist():
        ns = T0 + i * 10_000_000
        stamp = ns if i % 37 else ns - 50_000_000  # some late stamps: backward jumps
        names = ["a", "b"] if i % 5 != 2 else ["c", "a", "b"]
        pos = [0.01 * i, 0.02 * i] if i % 5 != 2 else [0.5, 0.01 * i, 0.02 * i]
        msgs.append((0, ns, _cdr("sensor_msgs/msg/JointState", _js_msg(stamp, names, pos))))
    path = _mcap_messages(tmp_path / "o.mcap", [
        ("/joint_states", "sensor_msgs/msg/JointState", "ros2msg",
         _schema("sensor_msgs/msg/JointState"))], msgs)
    assert order[0] % 5 == 2  # the file's first message names "c" first
    r = _both(path, [JS])
    assert r.series["reference"].names == ("a", "b", "c")  # the first in log time does not
    assert r.counts["reference"].dropped.get("backward_jump", 0) > 0


def test_a_decoder_without_a_bulk_method_reads_message_by_message(tmp_path: Path) -> None:
    from deflect_cli.io.decode import DECODERS, JointStateDecoder, register_decoder

    class Doubled(JointStateDecoder):
        """Changes ``add`` alone: the bulk path would not do what it does."""

        def add(self, msgtype: str, log_ns: int, m: Any) -> None:
            m.position = np.asarray(m.position) * 2.0
            super().add(msgtype, log_ns, m)

    register_decoder("doubled_test", Doubled)
    try:
        js = _joint_series(50)
        path = write_recording(tmp_path / "d.mcap", [OutStream("/joint_states", js)])
        r = read_streams(path, [StreamRequest("d", "/joint_states", "doubled_test")])
        np.testing.assert_array_equal(r.series["d"].position, 2.0 * js.position)
    finally:
        DECODERS.pop("doubled_test")
    assert not Doubled.takes_bulk("sensor_msgs/msg/JointState")
    assert JointStateDecoder.takes_bulk("sensor_msgs/msg/JointState")


def test_pose_tf_and_odometry_agree_across_paths(tmp_path: Path) -> None:
    t = T0 + np.arange(60, dtype=np.int64) * 33_000_000
    rng = np.random.default_rng(9)
    q = rng.normal(size=(60, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    ps = PoseSeries(t, rng.normal(size=(60, 3)), q)
    streams = [
        OutStream("/odom", ps, frame_id="odom", child_frame_id="base",
                  msgtype="nav_msgs/msg/Odometry"),
        OutStream("/ts", ps, frame_id="world", child_frame_id="ee",
                  msgtype="geometry_msgs/msg/TransformStamped"),
        OutStream("/pwc", ps, frame_id="map",
                  msgtype="geometry_msgs/msg/PoseWithCovarianceStamped"),
        OutStream("/tf", ps, frame_id="odom", child_frame_id="base",
                  msgtype="tf2_msgs/msg/TFMessage"),
    ]
    reqs = [StreamRequest("odom", "/odom", "pose", child_frame="base"),
            StreamRequest("ts", "/ts", "pose", parent_frame="world", child_frame="ee"),
            StreamRequest("other", "/ts", "pose", child_frame="nope"),
            StreamRequest("pwc", "/pwc", "pose"),
            StreamRequest("tf", "/tf", "pose", parent_frame="odom", child_frame="base")]
    for fmt in FORMATS:
        (tmp_path / fmt).mkdir()
        path = _write(tmp_path / fmt, fmt, streams)
        r = _both(path, reqs)
        assert r.counts["other"].dropped == {"other_frame": 60}
        for k in ("odom", "ts", "pwc", "tf"):
            np.testing.assert_array_equal(r.series[k].position, ps.position)


# ---------------------------------------------------------------- the two paths, everywhere

SAMPLE_LOGS = ["arm4.mcap", "arm4.bag", "arm4_ros2"]
SHARED = [("robot_localization", "test1.bag"), ("robot_localization", "test2.bag"),
          ("robot_calibration", "ubr1_calibration_poses.bag"),
          ("imu_tools", "phidgets_imu_upside_down.bag")]


def _requests_for(path: Path) -> list[StreamRequest]:
    """A stream for every topic deflect can read, by header stamps and by log times."""
    _, topics = list_topics(path, fast=False)
    reqs = []
    for t in topics:
        kind = ("joint_states" if "reference" in t.roles else "imu" if "imu-raw" in t.roles
                else "pose" if "marker" in t.roles and not t.msgtype.startswith("tf2") else None)
        if kind is None:
            continue
        reqs.append(StreamRequest(f"{t.topic}:h", t.topic, kind))
        reqs.append(StreamRequest(f"{t.topic}:l", t.topic, kind, time_source="log"))
    return reqs


def _fast_only(monkeypatch: pytest.MonkeyPatch, path: Path, reqs: list[StreamRequest]) -> Any:
    """read_streams' fast path, which must not need rosbags for these standard types."""
    from deflect_cli.io import reader

    def refuse(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError("the fast path fell back to rosbags")

    with monkeypatch.context() as m:
        m.setattr(reader, "open_source", refuse)
        return read_streams(path, reqs, fast=True)


@pytest.mark.parametrize("name", SAMPLE_LOGS)
def test_fast_path_equals_rosbags_on_the_sample_logs(name: str,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    from .conftest import ROOT

    path = ROOT / "sample_logs" / name
    reqs = _requests_for(path)
    assert len(reqs) >= 6
    _same_result(_fast_only(monkeypatch, path, reqs), read_streams(path, reqs, fast=False))


@pytest.mark.parametrize("folder,name", SHARED)
def test_fast_path_equals_rosbags_on_real_recordings(folder: str, name: str,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    from .conftest import shared_data

    path = shared_data(folder, name)
    reqs = _requests_for(path)
    assert reqs
    _same_result(_fast_only(monkeypatch, path, reqs), read_streams(path, reqs, fast=False))
    assert list_topics(path, fast=True)[1] == list_topics(path, fast=False)[1]  # inspect too


@pytest.mark.parametrize("fmt", list(FORMATS))
def test_fast_path_equals_rosbags_on_the_synthetic_recordings(
        tmp_path: Path, fmt: str, monkeypatch: pytest.MonkeyPatch) -> None:
    from .io_fixtures import synthetic_streams
    from .test_io_reader import REQUESTS

    path = _write(tmp_path, fmt, synthetic_streams())
    reqs = [*REQUESTS, *_requests_for(path)]
    _same_result(_fast_only(monkeypatch, path, reqs), read_streams(path, reqs, fast=False))
    assert list_topics(path, fast=True)[1] == list_topics(path, fast=False)[1]


def test_a_damaged_compressed_chunk_is_a_one_line_error(tmp_path: Path) -> None:
    # the fast path gives up on it (RawSourceError), rosbags reports it: never an internal error
    from .io_fixtures import synthetic_streams

    path = write_recording(tmp_path / "z.mcap", synthetic_streams(6.0))  # zstd chunks
    data = bytearray(path.read_bytes())
    mid = len(data) // 3
    data[mid:mid + 64] = bytes(64)
    path.write_bytes(bytes(data))
    with pytest.raises(RecordingError) as e:
        read_streams(path, [JS])
    assert "z.mcap" in str(e.value) and "\n" not in str(e.value)


def test_standard_definitions_match_rosbags_stores() -> None:
    """The reader's fingerprints of the standard types are rosbags' (ROS1 Noetic, ROS2 Humble),
    and a changed definition is not taken for the standard one."""
    from deflect_cli.io.bulk import BULK_TYPES
    from deflect_cli.io.reader import (
        STANDARD_FIELDS,
        STANDARD_HEADER,
        STANDARD_MD5,
        STANDARD_TEXTS,
        fields_fingerprint,
        standard_definition,
        text_fingerprint,
    )

    for ros1 in (True, False):
        ts = typestore_for(ros1)
        for name, fp in STANDARD_FIELDS.items():
            assert fields_fingerprint(ts.fielddefs[name][1]) == fp, name
        assert fields_fingerprint(ts.fielddefs["std_msgs/msg/Header"][1]) == STANDARD_HEADER[ros1]
        for mt in BULK_TYPES:
            text = ts.generate_msgdef(mt, ros_version=1 if ros1 else 2)[0]
            assert text_fingerprint(text) == STANDARD_TEXTS[(ros1, mt)]
            assert standard_definition(mt, ros1, "ros1msg" if ros1 else "ros2msg", text)
            # the same, as another tool writes it (comments, spaces): parsed, and standard
            other = "# the standard type\n" + text.replace(" ", "  ")
            assert text_fingerprint(other) == text_fingerprint(text)
            # a field more (in the last type of the text): not the standard layout
            assert not standard_definition(mt, ros1, "ros1msg" if ros1 else "ros2msg",
                                           "# a comment\n" + text + "\nfloat64 extra_field\n")
            if ros1:
                assert ts.generate_msgdef(mt)[1] == STANDARD_MD5[mt]
                assert standard_definition(mt, True, "ros1msg", text, STANDARD_MD5[mt])
    imu = typestore_for(False).generate_msgdef("sensor_msgs/msg/Imu", ros_version=2)[0]
    changed = imu.replace("float64[9] orientation_covariance", "float32[9] orientation_covariance")
    assert changed != imu
    assert not standard_definition("sensor_msgs/msg/Imu", False, "ros2msg", changed)
    assert not standard_definition("sensor_msgs/msg/Imu", True, "ros1msg", "", "0" * 32)
