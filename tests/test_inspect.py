"""format_topics / config_skeleton on a synthetic recording's list_topics."""

from __future__ import annotations

import tomllib
from pathlib import Path

from deflect_cli.io.topics import list_topics
from deflect_cli.io.writer import write_recording
from deflect_cli.pipeline.inspect import config_skeleton, format_topics

from .io_fixtures import synthetic_streams


def test_table_and_skeleton(tmp_path: Path) -> None:
    info, topics = list_topics(write_recording(tmp_path / "r.mcap", synthetic_streams(1.0)))
    table = format_topics(info, topics)
    lines = table.splitlines()
    assert "r.mcap" in lines[0] and "mcap" in lines[0]
    assert lines[1].split()[:3] == ["topic", "type", "count"]
    row = next(x for x in lines if x.startswith("/imu/link2"))
    assert "sensor_msgs/msg/Imu" in row and "200.0" in row and "imu-raw" in row
    # the IMU's header frame id, in its own column
    assert "frame" in lines[1].split()
    imu = next(t for t in topics if t.topic == "/imu/link2")
    assert imu.frame_id and f" {imu.frame_id} " in row
    cfg = tomllib.loads(config_skeleton(topics, "robot.urdf", ["joint_a"], ["link2_imu", "ee"]))
    assert cfg["robot"] == {"urdf": "robot.urdf", "joints": ["joint_a"]}
    assert cfg["time"] == {"source": "header", "tick": "/joint_states", "max_age": 0.1}
    assert cfg["filter"]["particles"] == 2048
    assert cfg["reference"] == {"topic": "/joint_states", "kappa": 1e5}
    imus = {i["topic"]: i for i in cfg["imu"]}
    assert set(imus) == {"/imu/link2", "/imu/link3"}
    assert imus["/imu/link2"]["orientation"] == "vqf_offline"  # raw: no orientation given
    assert imus["/imu/link3"]["frame"].startswith("TODO")
    assert imus["/imu/link2"]["bingham"] == [-3000.0, -3000.0, 0.0, 0.0]
    assert len({i["name"] for i in cfg["imu"]}) == 2
    markers = {m["topic"]: m for m in cfg["marker"]}
    assert set(markers) == {"/marker/ee", "/tf"}
    assert markers["/marker/ee"]["frame"] == "ee" and markers["/marker/ee"]["role"] == "observe"
    assert cfg["report"]["frames"] == ["ee"]  # the tracked frames, not every frame


def test_the_skeleton_gives_a_urdf_file_by_its_absolute_path(tmp_path, monkeypatch):
    # typed relative to the shell's folder, the path would be resolved against the config's
    # own folder (a different one) when the config is read
    urdf = tmp_path / "robots" / "my.urdf"
    urdf.parent.mkdir()
    urdf.write_text("<robot name='r'/>")
    monkeypatch.chdir(tmp_path)
    text = config_skeleton([], "robots/my.urdf", ["j"], [])
    assert tomllib.loads(text)["robot"]["urdf"] == str(urdf.resolve())
    # a shipped robot's name stays a name
    assert tomllib.loads(config_skeleton([], "arm4", ["j"], []))["robot"]["urdf"] == "arm4"


def test_truth_topics_are_guessed_by_name():
    from deflect_cli.pipeline.inspect import _is_truth_topic

    for t in ("/ground_truth/ee", "/groundtruth", "/mocap/groundtruth_pose", "/gt/pose",
              "/vicon/ee_gt"):
        assert _is_truth_topic(t), t
    for t in ("/marker/ee", "/vicon/gripper", "/tf", "/aruco/pose", "/gtx"):
        assert not _is_truth_topic(t), t


def test_inspect_lists_joint_names_and_tf_pairs_on_both_paths(tmp_path: Path) -> None:
    from dataclasses import replace

    log = write_recording(tmp_path / "r.bag", synthetic_streams(1.0))
    for fast in (True, False):  # the bulk fast path and rosbags'
        info, topics = list_topics(log, fast=fast)
        by = {t.topic: t for t in topics}
        assert by["/joint_states"].joint_names == ("joint_a", "joint_b", "joint_c")
        assert by["/tf"].tf_pairs == (("odom", "base"),)
        text = format_topics(info, topics)
        assert "/joint_states: 3 joints: joint_a, joint_b, joint_c" in text
        assert "/tf: 1 transforms (parent -> child):\n  odom -> base" in text
    # the skeleton: a /tf transform whose child is a URDF frame is a marker with both frames
    tf = replace(by["/tf"], tf_pairs=(("odom", "base"), ("camera", "ee")))
    static = replace(by["/tf"], topic="/tf_static", tf_pairs=(("base", "camera"),))
    cfg = tomllib.loads(config_skeleton([tf, static], "robot.urdf", ["joint_a"], ["ee"]))
    (m,) = cfg["marker"]
    assert (m["topic"], m["frame"], m["parent_frame"], m["child_frame"]) == (
        "/tf", "ee", "camera", "ee")
    assert "static transforms, not markers" in config_skeleton([static], "r.urdf", ["j"], [])
