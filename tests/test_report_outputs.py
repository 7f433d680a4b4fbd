"""The run and compare reports through the real CLI on a simulated recording: estimate.mcap
read back with the mcap library and with rosbags, TUM trajectories, compare's summary.json,
errors.csv and estimates/, ``deflect report`` over both, and the files' modes."""

from __future__ import annotations

import hashlib
import json
import math
import os
import stat
from dataclasses import replace
from decimal import Decimal
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pinocchio as pin
import pytest
from click.testing import CliRunner

from deflect_cli.angles import wrap
from deflect_cli.cli import main
from deflect_cli.config import load_config
from deflect_cli.kinematics import RobotModel
from deflect_cli.report.recording import (
    JOINT_STATES,
    JOINT_STATES_HI,
    JOINT_STATES_LO,
    TF_PREFIX,
    joint_positions,
    tum_lines,
    write_tum,
)

from .conftest import ARM4_JOINTS, ROOT

CONFIG = ROOT / "configs" / "arm4_imu_ee.toml"
HELD = ("link4_pitch_joint", 0.25)  # a joint out of the state: drawn at its held value
RUN_SETS = ["--set", f"robot.joints={json.dumps(list(ARM4_JOINTS[:3]))}",
            "--set", f"robot.hold={{{HELD[0]} = {HELD[1]}}}", "--set", "filter.particles=256"]


def deflect(*args: str) -> tuple[int, str, str]:
    res = CliRunner().invoke(main, list(args), catch_exceptions=False)
    return res.exit_code, res.stdout, res.stderr


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("rec") / "arm4.mcap"
    code, _, err = deflect("simulate", str(CONFIG), "-o", str(path), "--duration", "8",
                           "--seed", "1", "-q")
    assert code == 0, err
    return path


@pytest.fixture(scope="module")
def run_out(recording: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("run") / "out"
    old = os.umask(0o027)
    try:
        code, _, err = deflect("run", str(CONFIG), str(recording), "-o", str(out), "-q",
                               *RUN_SETS)
    finally:
        os.umask(old)
    assert code == 0, err
    return out


@pytest.fixture(scope="module")
def compare_out(recording: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("cmp") / "out"
    code, _, err = deflect("compare", str(CONFIG), str(recording), "-o", str(out), "-q",
                           "--set", "filter.particles=256")
    assert code == 0, err
    return out


# ------------------------------------------------------------------------------ estimate.mcap


def _mcap_messages(path: Path) -> dict[str, list[tuple[int, object]]]:
    """topic -> [(log_time, message)] through the mcap reader and rosbags' CDR decoder."""
    from mcap.reader import make_reader

    from deflect_cli.io.writer import typestore_for

    ts = typestore_for(False)
    out: dict[str, list[tuple[int, object]]] = {}
    with path.open("rb") as fh:
        reader = make_reader(fh)
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            assert channel.message_encoding == "cdr" and schema.encoding == "ros2msg"
            msg = ts.deserialize_cdr(message.data, schema.name)
            out.setdefault(channel.topic, []).append((message.log_time, msg))
    return out


def _ns(stamp: object) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)  # type: ignore[attr-defined]


def test_estimate_mcap_holds_every_tick_joint_and_frame(run_out: Path) -> None:
    est = pd.read_csv(run_out / "estimate.csv")
    msgs = _mcap_messages(run_out / "estimate.mcap")
    assert set(msgs) == {JOINT_STATES, JOINT_STATES_LO, JOINT_STATES_HI, "/tf"}
    stamps = est["stamp_ns"].to_numpy()
    state = ARM4_JOINTS[:3]
    for topic, suffix in ((JOINT_STATES, ""), (JOINT_STATES_LO, "_lo"),
                          (JOINT_STATES_HI, "_hi")):
        got = msgs[topic]
        assert len(got) == len(est)
        assert [t for t, _ in got] == stamps.tolist()
        assert [_ns(m.header.stamp) for _, m in got] == stamps.tolist()  # type: ignore[attr-defined]
        for _, m in got:
            assert list(m.name) == list(ARM4_JOINTS)  # type: ignore[attr-defined]
        pos = np.array([m.position for _, m in got])  # type: ignore[attr-defined]
        for k, j in enumerate(state):
            np.testing.assert_allclose(pos[:, k], est[f"{j}{suffix}"], rtol=0, atol=1e-9)
        np.testing.assert_array_equal(pos[:, 3], HELD[1])  # the held joint
    tf = msgs["/tf"]
    assert len(tf) == len(est) and [t for t, _ in tf] == stamps.tolist()
    for (_, m), row in zip(tf, est.itertuples(), strict=True):
        (tr,) = m.transforms  # type: ignore[attr-defined]
        assert tr.header.frame_id == "base_link" and tr.child_frame_id == TF_PREFIX + "grasp_point"
        assert _ns(tr.header.stamp) == row.stamp_ns
        got = [tr.transform.translation.x, tr.transform.translation.y,
               tr.transform.translation.z, tr.transform.rotation.x, tr.transform.rotation.y,
               tr.transform.rotation.z, tr.transform.rotation.w]
        want = [getattr(row, f"grasp_point_{c}") for c in ("x", "y", "z", "qx", "qy", "qz",
                                                            "qw")]
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)


def test_estimate_mcap_reads_with_rosbags_and_draws_the_estimated_robot(run_out: Path) -> None:
    # rosbags' own reader, and the joint states put through Pinocchio give the /tf frame:
    # what a URDF viewer fed with /deflect/joint_states would draw
    from rosbags.highlevel import AnyReader

    est = pd.read_csv(run_out / "estimate.csv")
    robot = RobotModel("arm4", ARM4_JOINTS)
    fid = robot.model.getFrameId("grasp_point")
    data = robot.model.createData()
    counts: dict[str, int] = {}
    joint_states, tfs = [], []
    with AnyReader([run_out / "estimate.mcap"]) as reader:
        for conn, _, raw in reader.messages():
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == JOINT_STATES:
                assert conn.msgtype == "sensor_msgs/msg/JointState"
                joint_states.append(dict(zip(msg.name, msg.position, strict=True)))
            elif conn.topic == "/tf":
                assert conn.msgtype == "tf2_msgs/msg/TFMessage"
                tfs.append(msg.transforms[0].transform.translation)
    assert counts == {JOINT_STATES: len(est), JOINT_STATES_LO: len(est),
                      JOINT_STATES_HI: len(est), "/tf": len(est)}
    for k in range(0, len(est), 97):
        q = robot.q_full([joint_states[k][j] for j in ARM4_JOINTS])  # continuous: (cos, sin)
        pin.framesForwardKinematics(robot.model, data, q)
        p = data.oMf[fid].translation
        np.testing.assert_allclose(p, [tfs[k].x, tfs[k].y, tfs[k].z], atol=1e-9)


def test_held_continuous_joint_is_its_angle(arm4: RobotModel) -> None:
    # link1 is continuous (Pinocchio's q holds cos, sin): held at 2.5 rad, written as 2.5
    robot = RobotModel("arm4", ARM4_JOINTS[1:], hold={"link1_yaw_joint": 2.5})
    est = pd.DataFrame({j: [0.1, 0.2] for j in ARM4_JOINTS[1:]})
    names, values = joint_positions(robot, est)
    assert names == list(ARM4_JOINTS)
    np.testing.assert_allclose(values[:, 0], 2.5, atol=1e-15)
    np.testing.assert_array_equal(values[:, 1:], [[0.1] * 3, [0.2] * 3])
    # a state continuous joint beyond ±π is its estimate, as estimate.csv has it
    est = pd.DataFrame({j: [-3.1] for j in ARM4_JOINTS})
    assert joint_positions(arm4, est)[1][0, 0] == -3.1


def test_report_mcap_false_writes_none(recording: Path, tmp_path: Path) -> None:
    from deflect_cli import pipeline, report

    cfg = load_config(CONFIG, ["filter.particles=64", "report.plots=false"])
    result = pipeline.run(cfg, recording)
    result.config = replace(cfg, report=SimpleNamespace(frames=cfg.report.frames, plots=False,
                                                        mcap=False, tum=True))
    names = sorted(str(p.relative_to(tmp_path)) for p in report.write_run(result, tmp_path))
    assert names == ["config.toml", "estimate.csv", "summary.json", "tum/grasp_point.tum"]


# ------------------------------------------------------------------------------ TUM


def test_tum_is_evos_layout_with_exact_stamps(tmp_path: Path) -> None:
    est = pd.DataFrame({
        "stamp_ns": np.array([1_700_000_000_019_274_986, 1_700_000_000_039_274_987,
                              5], dtype=np.int64),
        "ee_x": [0.5, -0.25, 1.0], "ee_y": [0.0, 1e-6, 2.0], "ee_z": [1.0, 1.0, 3.0],
        "ee_qx": [0.0, 0.0, 0.0], "ee_qy": [0.0, 0.0, 0.6], "ee_qz": [0.0, 0.6, 0.0],
        "ee_qw": [1.0, 0.8, 0.8]})
    (path,) = write_tum(tmp_path / "tum", est, ["ee"])
    assert path == tmp_path / "tum" / "ee.tum"
    text = path.read_text(encoding="ascii")
    assert text == tum_lines(est, "ee")
    lines = text.splitlines()
    assert lines[0].startswith("#")  # evo skips '#' lines
    assert lines[1] == "1700000000.019274986 0.5 0 1 0 0 0 1"
    assert lines[3].split()[0] == "0.000000005"
    # evo's reader: space-delimited, 8 columns: timestamp tx ty tz qx qy qz qw
    fields = [ln.split(" ") for ln in lines[1:]]
    assert all(len(f) == 8 for f in fields)
    assert [int(Decimal(f[0]) * 10**9) for f in fields] == est["stamp_ns"].tolist()
    mat = np.loadtxt(path, comments="#")
    np.testing.assert_array_equal(mat[:, 1:], est.iloc[:, 1:].to_numpy())


def test_tum_loads_in_evo(tmp_path: Path) -> None:
    file_interface = pytest.importorskip("evo.tools.file_interface")
    est = pd.DataFrame({"stamp_ns": np.array([10**18, 10**18 + 20_000_000], dtype=np.int64),
                        "ee_x": [0.5, 0.6], "ee_y": [0.1, 0.2], "ee_z": [1.0, 1.1],
                        "ee_qx": [0.0, 0.0], "ee_qy": [0.0, 0.0], "ee_qz": [0.0, 0.6],
                        "ee_qw": [1.0, 0.8]})
    (path,) = write_tum(tmp_path, est, ["ee"])
    traj = file_interface.read_tum_trajectory_file(str(path))
    np.testing.assert_allclose(traj.positions_xyz, est[["ee_x", "ee_y", "ee_z"]])
    np.testing.assert_allclose(traj.orientations_quat_wxyz,
                               est[["ee_qw", "ee_qx", "ee_qy", "ee_qz"]])
    np.testing.assert_allclose(traj.timestamps, [1e9, 1e9 + 0.02])


# ------------------------------------------------------------------------------ modes


def test_every_output_file_follows_the_umask(run_out: Path) -> None:
    written = [p for p in run_out.rglob("*") if p.is_file()]
    assert {p.name for p in written} >= {"estimate.csv", "summary.json", "config.toml",
                                         "estimate.mcap", "joints.png"}
    assert {p.name: oct(stat.S_IMODE(p.stat().st_mode)) for p in written} == {
        p.name: oct(0o640) for p in written}  # the run was made under umask 027


# ------------------------------------------------------------------------------ compare


def test_compare_summary_holds_config_versions_input_and_figures(compare_out: Path,
                                                                recording: Path) -> None:
    s = json.loads((compare_out / "summary.json").read_text())
    cfg = load_config(CONFIG, ["filter.particles=256"])
    assert s["command"] == "compare"
    assert s["config"] == json.loads(json.dumps(cfg.raw))
    assert s["config_file"] == str(CONFIG.resolve())
    assert set(s["versions"]) >= {"deflect", "numpy", "pin", "rosbags", "mcap"}
    data = recording.read_bytes()
    assert s["input"]["sha256"] == hashlib.sha256(data).hexdigest()
    assert s["input"]["size_bytes"] == len(data) and s["input"]["format"] == "mcap"
    metrics = pd.read_csv(compare_out / "metrics.csv")
    assert list(s["methods"]) == list(metrics["method"])
    for row in metrics.itertuples():
        m = s["methods"][row.method]
        fig = m["frames"]["grasp_point"]
        for c in ("position_mean_mm", "position_p95_mm", "orientation_mean_deg"):
            assert fig[c] == pytest.approx(getattr(row, c), rel=1e-5)
        for j in ARM4_JOINTS:
            assert m["joint_rms_deg"][j] == pytest.approx(getattr(row, f"{j}_rms_deg"), rel=1e-5)
        if not math.isnan(row.log_evidence):
            assert m["log_evidence"] == pytest.approx(row.log_evidence, rel=1e-5)
        else:
            assert "log_evidence" not in m
    assert s["ticks"] == len(pd.read_csv(compare_out / "estimates" / "filter.csv"))


def test_compare_errors_per_tick_agree_with_the_metrics(compare_out: Path) -> None:
    errors = pd.read_csv(compare_out / "errors.csv")
    metrics = pd.read_csv(compare_out / "metrics.csv").set_index("method")
    methods = list(dict.fromkeys(errors["method"]))
    assert methods == list(metrics.index)
    ticks = len(errors) // len(methods)
    assert len(errors) == ticks * len(methods)
    assert list(errors.columns) == ["stamp_ns", "t", "method", "grasp_point_position_error_mm",
                                    "grasp_point_orientation_error_deg",
                                    *[f"{j}_error_deg" for j in ARM4_JOINTS]]
    for name, g in errors.groupby("method"):
        assert len(g) == ticks and g["stamp_ns"].is_monotonic_increasing
        e = g["grasp_point_position_error_mm"].dropna()
        assert e.mean() == pytest.approx(metrics.loc[name, "position_mean_mm"], rel=1e-5)
        assert np.percentile(e, 95) == pytest.approx(metrics.loc[name, "position_p95_mm"],
                                                     rel=1e-5)
        o = g["grasp_point_orientation_error_deg"].dropna()
        assert o.mean() == pytest.approx(metrics.loc[name, "orientation_mean_deg"], rel=1e-5)
        for j in ARM4_JOINTS:
            d = g[f"{j}_error_deg"].dropna()
            assert np.sqrt(np.mean(d ** 2)) == pytest.approx(metrics.loc[name, f"{j}_rms_deg"],
                                                             rel=1e-5)


def test_compare_estimates_per_method(compare_out: Path, recording: Path) -> None:
    from deflect_cli import pipeline

    names = sorted(p.stem for p in (compare_out / "estimates").iterdir())
    metrics = pd.read_csv(compare_out / "metrics.csv")
    assert names == sorted(metrics["method"])
    cfg = load_config(CONFIG, ["filter.particles=256"])
    inputs = pipeline.prepare(cfg, recording)
    naive = pd.read_csv(compare_out / "estimates" / "naive_fk.csv")
    np.testing.assert_array_equal(naive["stamp_ns"], inputs.table.stamp_ns)
    np.testing.assert_allclose(naive[list(ARM4_JOINTS)], wrap(inputs.reference_held),
                               atol=1e-11)
    filt = pd.read_csv(compare_out / "estimates" / "filter.csv")
    pos, _ = inputs.robot.batched_fk(["grasp_point"])(filt[list(ARM4_JOINTS)].to_numpy())
    np.testing.assert_allclose(filt[["grasp_point_x", "grasp_point_y", "grasp_point_z"]],
                               pos[:, 0], atol=1e-10)


# ------------------------------------------------------------------------------ deflect report


def test_report_gathers_runs_and_compares(run_out: Path, compare_out: Path, recording: Path,
                                          tmp_path: Path) -> None:
    csv = tmp_path / "t" / "all.csv"
    code, stdout, err = deflect("report", str(run_out), str(compare_out), "-o", str(csv))
    assert code == 0, err
    table = pd.read_csv(csv)
    metrics = pd.read_csv(compare_out / "metrics.csv")
    assert list(table["command"]) == ["run"] + ["compare"] * len(metrics)
    assert list(table["method"]) == ["filter", *metrics["method"]]
    sha = hashlib.sha256(recording.read_bytes()).hexdigest()
    assert set(table["input_sha256"]) == {sha}
    assert set(table["config"]) == {str(CONFIG.resolve())}
    # the run held a joint and the compare did not: different configs, told apart
    assert table["config_sha"].iloc[0] != table["config_sha"].iloc[1]
    assert table["config_sha"].iloc[1:].nunique() == 1
    run = json.loads((run_out / "summary.json").read_text())
    r = table.iloc[0]
    assert r["ticks"] == run["ticks"]
    assert r["log_evidence"] == pytest.approx(run["log_evidence"], rel=1e-5)
    assert r["ess_mean"] == pytest.approx(run["ess_mean"], rel=1e-5)
    assert r["run_time_s"] == pytest.approx(run["run_time_s"], rel=1e-5)
    cmp = table.iloc[1:].reset_index(drop=True)
    for c in ("position_mean_mm", "position_p95_mm",
              *[f"{j}_rms_deg" for j in ARM4_JOINTS]):
        np.testing.assert_allclose(cmp[c], metrics[c], rtol=1e-5)
    # markdown on stdout: a header, a rule, one line per row, the figures to 2 decimals
    lines = stdout.splitlines()
    assert len(lines) == 2 + len(table) and lines[1].startswith("|---")
    assert lines[0].split(" | ")[0] == "| dir"
    filt = metrics[metrics["method"] == "filter"].iloc[0]
    assert f"| {filt['position_mean_mm']:.2f} |" in lines[2 + 1 + 3]  # compare's filter row
    assert sha[:12] in lines[2] and sha not in stdout


def test_report_errors_are_one_line(tmp_path: Path, run_out: Path) -> None:
    code, _, err = deflect("report", str(tmp_path))
    assert code == 2 and "not a deflect run or compare output" in err and err.count("\n") == 1
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "estimate.csv").write_text("stamp_ns\n1\n")
    (bad / "summary.json").write_text("{not json")
    code, _, err = deflect("report", str(run_out), str(bad))
    assert code == 1 and "summary.json: not valid JSON" in err and err.count("\n") == 1
    code, _, err = deflect("report", str(tmp_path / "missing"))
    assert code == 2 and "missing" in err
