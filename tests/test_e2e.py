"""End-to-end: the commands on simulated recordings of the sample arm, scored against the
simulator's known truth (ground-truth θeff and marker poses), through the real CLI."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from deflect_cli import pipeline
from deflect_cli.angles import wrap
from deflect_cli.cli import main
from deflect_cli.config import load_config

from .conftest import ARM4_JOINTS, ROOT, shared_data

CONFIGS = ROOT / "configs"


def deflect(*args: str) -> tuple[int, str, str]:
    res = CliRunner().invoke(main, list(args), catch_exceptions=False)
    return res.exit_code, res.stdout, res.stderr


def _simulated(folder: Path, config: str, name: str, duration: float, seed: int) -> Path:
    path = folder / name
    code, _, err = deflect("simulate", str(CONFIGS / config), "-o", str(path),
                           "--duration", str(duration), "--seed", str(seed), "-q")
    assert code == 0, err
    return path


@pytest.fixture(scope="session")
def recording(tmp_path_factory) -> Path:
    """30 s of the sample arm, with truth, as a bare MCAP."""
    return _simulated(tmp_path_factory.mktemp("rec"), "arm4_imu_ee.toml", "arm4.mcap", 30, 11)


@pytest.fixture(scope="session")
def drift_recording(tmp_path_factory) -> Path:
    """40 s with a strongly drifting gyro bias, as a ROS1 bag (a seed whose bias projects on
    the vertical enough to drift the heading by more than 15°; the test checks that)."""
    return _simulated(tmp_path_factory.mktemp("drift"), "arm4_drift.toml", "drift.bag", 40, 6)


def metrics(out: Path) -> dict[str, dict[str, float]]:
    with (out / "metrics.csv").open() as fh:
        return {r["method"]: {k: float(v) for k, v in r.items() if k not in ("method", "frame")
                              and v != ""} for r in csv.DictReader(fh)}


def test_run_writes_the_contract(recording, tmp_path):
    out = tmp_path / "run"
    code, stdout, err = deflect("run", str(CONFIGS / "arm4_imu_ee.toml"), str(recording),
                                "-o", str(out))
    assert code == 0, err
    assert "report:" in stdout
    est = pd.read_csv(out / "estimate.csv")
    expected = ["stamp_ns", "t"]
    for j in ARM4_JOINTS:
        expected += [j, f"{j}_lo", f"{j}_hi", f"{j}_ref"]
    expected += ["grasp_point_x", "grasp_point_y", "grasp_point_z", "grasp_point_qx",
                 "grasp_point_qy", "grasp_point_qz", "grasp_point_qw", "ess", "log_evidence_step",
                 "loglik_reference", "loglik_link2", "loglik_link3", "loglik_ee"]
    assert list(est.columns) == expected
    q = est[["grasp_point_qx", "grasp_point_qy", "grasp_point_qz", "grasp_point_qw"]].to_numpy()
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    assert est["stamp_ns"].dtype == np.int64 and est["t"].iloc[0] == 0.0
    assert np.isfinite(est.to_numpy(dtype=float)).all()
    for j in ARM4_JOINTS:
        assert (est[f"{j}_lo"] <= est[j]).all() and (est[j] <= est[f"{j}_hi"]).all()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ticks"] == len(est)
    # the smoothing windows at 50 Hz ticks: the encoders' 0.2 s, the estimate's 1 s
    assert (summary["reference_smoothing_ticks"], summary["estimate_smoothing_ticks"]) == (11, 51)
    # each fused sensor's share: 0 exactly where it had no data (the marker's dropouts)
    for name in ("reference", "link2", "link3", "ee"):
        assert (est[f"loglik_{name}"] == 0.0).sum() == summary["streams"][name]["missing_at_tick"]
    assert summary["streams"]["ee"]["missing_at_tick"] > 0
    assert summary["loglik_total"]["ee"] == pytest.approx(est["loglik_ee"].sum(), rel=1e-9)
    assert summary["log_evidence"] == pytest.approx(est["log_evidence_step"].sum(), rel=1e-9)
    assert summary["input"]["format"] == "mcap" and len(summary["input"]["sha256"]) == 64
    assert summary["streams"]["ee"]["missing_at_tick"] > 0  # the simulator's dropout bursts
    assert set(summary["versions"]) >= {"deflect", "numpy", "pin", "rosbags", "mcap"}
    cfg = (out / "config.toml").read_text()
    assert "kappa_system" in cfg and "[[imu]]" in cfg
    for png in ("joints.png", "frames.png", "ess.png"):
        assert (out / "plots" / png).stat().st_size > 10_000
    # the estimate's end effector is FK at the estimate: check against the truth joints
    inputs = pipeline.prepare(load_config(CONFIGS / "arm4_imu_ee.toml"), recording, truth=True)
    truth = inputs.truth_position["grasp_point"]
    est_p = est[["grasp_point_x", "grasp_point_y", "grasp_point_z"]].to_numpy()
    ok = np.isfinite(truth).all(axis=1)
    err_filter = np.linalg.norm(est_p[ok] - truth[ok], axis=1).mean()
    naive_p, _ = inputs.robot.batched_fk(["grasp_point"])(inputs.reference_held)
    err_naive = np.linalg.norm(naive_p[ok, 0] - truth[ok], axis=1).mean()
    assert err_filter < 0.5 * err_naive


def test_run_refuses_non_empty_out_and_errors_are_one_line(recording, tmp_path):
    out = tmp_path / "o"
    out.mkdir()
    (out / "x").write_text("keep me")
    code, _, err = deflect("run", str(CONFIGS / "arm4_imu_ee.toml"), str(recording), "-o",
                           str(out))
    assert code == 2 and "--force" in err and err.count("\n") == 1
    assert (out / "x").read_text() == "keep me"
    code, _, err = deflect("run", str(CONFIGS / "arm4_imu_ee.toml"), str(tmp_path / "no.bag"),
                           "-o", str(tmp_path / "o2"))
    assert code == 1 and "no.bag" in err and "Traceback" not in err
    code, _, err = deflect("run", str(CONFIGS / "arm4_imu_ee.toml"), str(recording), "-o",
                           str(tmp_path / "o3"), "--set", "filter.partcles=10")
    assert code == 2 and "did you mean 'particles'" in err
    code, _, err = deflect("run", str(CONFIGS / "arm4_imu_ee.toml"), str(recording), "-o",
                           str(tmp_path / "o4"), "--set", "imu.link2.topic=/nope")
    assert code == 2 and "/nope" in err and "/imu/link3" in err  # lists the topics present
    assert not (tmp_path / "o4" / "estimate.csv").exists()


def test_compare_filter_beats_naive_and_direct_fusion_is_between(recording, tmp_path):
    # IMUs plus the fused end-effector marker; truth: the simulator's ground-truth joints
    out = tmp_path / "cmp"
    code, _, err = deflect("compare", str(CONFIGS / "arm4_imu_ee.toml"), str(recording),
                           "-o", str(out), "-q")
    assert code == 0, err
    m = metrics(out)
    naive = m["naive_fk"]["position_mean_mm"]
    filt = m["filter"]["position_mean_mm"]
    df_yxz = m["direct_fusion_yxz"]["position_mean_mm"]
    assert filt < 0.5 * naive
    assert filt < df_yxz < naive  # the right Euler order for pitch joints
    # 'xyz' meets the gimbal lock when the arm is horizontal: far worse at its peak
    assert m["direct_fusion_xyz"]["position_max_mm"] > 5 * m["direct_fusion_yxz"][
        "position_max_mm"]
    for png in ("position_error.png", "joints_compare.png"):
        assert (out / "plots" / png).stat().st_size > 10_000


def test_imus_recover_pitch_joints_while_naive_is_off_by_the_deflection(recording, tmp_path):
    out = tmp_path / "imus"
    code, _, err = deflect("compare", str(CONFIGS / "arm4_imus.toml"), str(recording),
                           "-o", str(out), "-q")
    assert code == 0, err
    m = metrics(out)
    for j in ("link2_pitch_joint", "link3_pitch_joint"):
        assert m["filter"][f"{j}_rms_deg"] < 1.0
    # the simulated deflection of link2 is several degrees when horizontal: naive FK keeps it
    assert m["naive_fk"]["link2_pitch_joint_rms_deg"] > 2.0


def _ee_error_over_time(config, inputs) -> np.ndarray:
    res = pipeline.run_filter(config, inputs)
    p, _ = inputs.robot.batched_fk(["grasp_point"])(wrap(res.mean))
    return np.linalg.norm(p[:, 0] - inputs.truth_position["grasp_point"], axis=1) * 1000


def _imu_yaw_drift_deg(cfg, inputs) -> np.ndarray:
    """Per tick, the larger of the two IMUs' heading errors (their stage's orientation against
    the true link orientation, FK of the simulator's truth joints): the drift itself."""
    from deflect_cli import quat

    frames = [i.frame for i in cfg.imu]
    ok = ~np.isnan(inputs.truth_joints).any(axis=1)
    _, q_true = inputs.robot.batched_fk(frames)(np.where(ok[:, None], inputs.truth_joints, 0))
    drift = np.zeros(len(ok))
    for k, imu in enumerate(cfg.imu):
        r = quat.mul(inputs.table.obs[imu.name], quat.conj(q_true[:, k]))
        drift = np.fmax(drift, np.degrees(quat.angle(r)))
    return np.where(ok, drift, np.nan)


def test_axis_symmetric_bingham_absorbs_yaw_drift(drift_recording):
    # the paper's drift figure (Sec. IV-E): a unimodal Bingham trusts the drifting 6-axis yaw,
    # the axis-symmetric one does not care. The drift follows the gyro bias's projection on
    # the vertical, which changes as the links pitch, so it is measured, not assumed
    cfg = load_config(CONFIGS / "arm4_drift.toml")
    inputs = pipeline.prepare(cfg, drift_recording, truth=True)
    symmetric = _ee_error_over_time(cfg, inputs)
    unimodal_cfg = cfg.with_overrides(list(cfg.variant[0].set.items()))
    unimodal = _ee_error_over_time(unimodal_cfg, inputs)
    drift = _imu_yaw_drift_deg(cfg, inputs)
    small, large = drift < 3.0, drift > 15.0
    assert large.sum() > 100 and small[50:].sum() > 100  # the recording drifts, after a start
    small[:50] = False  # after the initial convergence
    assert np.nanmean(unimodal[large]) > 3 * np.nanmean(unimodal[small])  # it follows the drift
    assert np.nanmean(unimodal[large]) > 5 * np.nanmean(symmetric[large])
    assert np.nanmean(symmetric[large]) < 2 * np.nanmean(symmetric[small]) + 5.0  # it does not


def test_sweep_ranks_particles_and_resumes(recording, tmp_path):
    out = tmp_path / "sweep"
    args = ["sweep", str(CONFIGS / "arm4_imu_ee.toml"), str(recording), "-o", str(out),
            "--grid", "filter.particles=64,2048", "--grid", "filter.kappa_system=100.0,1000.0",
            "--workers", "2"]
    code, _, err = deflect(*args)
    assert code == 0, err
    table = pd.read_csv(out / "sweep.csv")
    assert len(table) == 4 and (table["status"] == "ok").all()
    assert list(table["objective"]) == sorted(table["objective"])
    assert set(table["filter.particles"].iloc[:2]) == {2048}  # 2048 ranked above 64
    assert {"log_evidence", "position_mean_mm", "run_time_s"} <= set(table.columns)
    assert (out / "plots" / "sweep_filter_particles.png").exists()
    # delete one row: a rerun recomputes exactly that one
    dropped = table.iloc[[2]]
    table.drop(index=2).to_csv(out / "sweep.csv", index=False)
    code, _, err = deflect(*args)
    assert code == 0, err
    assert err.count("[1/1] ok") == 1 and "[2/" not in err
    again = pd.read_csv(out / "sweep.csv")
    assert len(again) == 4
    row = again[again["cell_key"] == dropped["cell_key"].iloc[0]]
    assert row["objective"].iloc[0] == pytest.approx(dropped["objective"].iloc[0], rel=1e-12)


def test_sweep_bad_grid_key_fails_before_work(recording, tmp_path):
    code, _, err = deflect("sweep", str(CONFIGS / "arm4_imu_ee.toml"), str(recording), "-o",
                           str(tmp_path / "s"), "--grid", "filter.kapa_system=1,2")
    assert code == 2 and "kapa_system" in err and "did you mean" in err
    assert not (tmp_path / "s" / "sweep.csv").exists()


def test_sample_logs_give_the_same_estimate_in_every_format():
    logs = [ROOT / "sample_logs" / n for n in ("arm4.bag", "arm4.mcap", "arm4_ros2")]
    cfg = load_config(CONFIGS / "arm4_imu_ee.toml", ["report.plots=false", "filter.particles=256"])
    ests = []
    for log in logs:
        ests.append(pipeline.run(cfg, log).estimate)
    for e in ests[1:]:
        pd.testing.assert_frame_equal(ests[0], e)


def test_simulate_refuses_existing_output_and_writes_each_format(tmp_path):
    cfg = str(CONFIGS / "arm4_imus.toml")
    for name, fmt in (("a.bag", "ros1"), ("b.mcap", "mcap"), ("c", "ros2-mcap")):
        code, _, err = deflect("simulate", cfg, "-o", str(tmp_path / name), "--duration", "2",
                               "-q")
        assert code == 0, err
        from deflect_cli.io.sources import detect_format

        assert detect_format(tmp_path / name) == fmt
    code, _, err = deflect("simulate", cfg, "-o", str(tmp_path / "d"), "--duration", "2",
                           "--storage", "sqlite3", "-q")
    assert code == 0 and detect_format(tmp_path / "d") == "ros2-sqlite3"
    code, _, err = deflect("simulate", cfg, "-o", str(tmp_path / "a.bag"), "--duration", "2")
    assert code == 2 and "--force" in err


@pytest.mark.parametrize("rel", ["robot_localization/test1.bag", "robot_localization/test2.bag",
                                 "robot_calibration/ubr1_calibration_poses.bag"])
def test_inspect_real_recordings(rel):
    path = shared_data(*rel.split("/"))
    code, stdout, err = deflect("inspect", str(path))
    assert code == 0, err
    if "calibration" in rel:
        assert "calibration_joint_states" in stdout and "reference" in stdout
    else:
        assert "/imu/data" in stdout and "imu-orientation" in stdout


def test_inspect_config_skeleton_is_a_valid_config(recording, tmp_path):
    code, stdout, err = deflect("inspect", str(recording), "--config-skeleton", "--urdf", "arm4")
    assert code == 0, err
    assert "TODO" in stdout  # what it cannot guess, it says so
    path = tmp_path / "skeleton.toml"
    path.write_text(stdout.replace("TODO: URDF frame of this marker", "grasp_point"))
    cfg = load_config(path)
    assert cfg.reference.topic == "/joint_states"  # not the ground truth
    assert {i.topic: i.frame for i in cfg.imu} == {"/imu/link2": "link2_imu",
                                                   "/imu/link3": "link3_imu"}  # header frames
    assert {m.topic: m.role for m in cfg.marker} == {"/marker/ee": "observe",
                                                    "/ground_truth/ee": "truth"}
    pipeline.load_robot(cfg)  # every frame it names exists in the URDF
    # direct fusion proposed where the IMUs straddle the joints: the shipped config's pairs
    def by_frame(c):
        frame = {i.name: i.frame for i in c.imu} | {"base": "base"}
        return {j: tuple(frame[n] for n in v) for j, v in c.direct_fusion.joints.items()}

    shipped = load_config(CONFIGS / "arm4_imus.toml")
    assert by_frame(cfg) == by_frame(shipped) == {
        "link2_pitch_joint": ("base", "link2_imu"), "link3_pitch_joint": ("link2_imu", "link3_imu")}


def test_debug_shows_the_traceback(tmp_path):
    from deflect_cli.errors import RecordingError

    missing = str(tmp_path / "missing.bag")
    res = CliRunner().invoke(main, ["inspect", missing, "--debug"])
    assert isinstance(res.exception, RecordingError)  # raised, not turned into an exit
    # and --debug is per invocation: the next call without it exits with one line
    res = CliRunner().invoke(main, ["inspect", missing])
    assert isinstance(res.exception, SystemExit) and res.exit_code == 1
    assert "missing.bag" in res.stderr and res.stderr.count("\n") == 1


def test_marker_relative_to_a_base_marker_equals_base_frame_marker(tmp_path):
    # the paper's AR markers: the camera sees the end effector and a marker on the base; the
    # observation is inv(T_cam_base)·T_cam_marker. Recorded in a camera frame that way, the
    # aligned observations must equal the base-frame marker's (reference: the simulator's).
    from dataclasses import replace

    from scipy.spatial.transform import Rotation

    from deflect_cli import quat
    from deflect_cli.io.writer import write_recording
    from deflect_cli.series import PoseSeries
    from deflect_cli.simulate import SimImu, SimMarker, SimulateSettings, simulate

    cfg = load_config(CONFIGS / "arm4_imu_ee.toml", ["report.plots=false"])
    robot = pipeline.load_robot(cfg)
    sim = simulate(robot, "/joint_states", [SimImu("link2", "/imu/link2", "link2_imu"),
                                            SimImu("link3", "/imu/link3", "link3_imu")],
                   [SimMarker("ee", "/marker/ee", "grasp_point")],
                   SimulateSettings(duration_s=6.0), seed=2)
    R_cb = Rotation.from_euler("xyz", [0.3, -0.2, 1.1])
    t_cb = np.array([1.5, -0.4, 0.8])  # T_cam_base: the base marker seen from the camera
    streams = []
    for st in sim.streams:
        if st.topic == "/marker/ee":
            s = st.series
            cam = PoseSeries(s.stamp_ns, R_cb.apply(s.position) + t_cb,
                             quat.mul(R_cb.as_quat(), s.quat_xyzw))
            streams.append(replace(st, topic="/camera/ee", series=cam, frame_id="camera"))
            base = PoseSeries(s.stamp_ns, np.tile(t_cb, (len(s), 1)),
                              np.tile(R_cb.as_quat(), (len(s), 1)))
            streams.append(replace(st, topic="/camera/base", series=base, frame_id="camera"))
        streams.append(st)
    log = write_recording(tmp_path / "cam.mcap", streams)
    direct = pipeline.prepare(cfg, log)
    rel_cfg = cfg.with_overrides([("marker.ee.topic", "/camera/ee"),
                                  ("marker.ee.relative_to", "/camera/base")])
    relative = pipeline.prepare(rel_cfg, log)
    a, b = direct.table.obs["ee"], relative.table.obs["ee"]
    np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
    np.testing.assert_allclose(b[~np.isnan(b)], a[~np.isnan(a)], atol=1e-9)
    assert relative.streams["ee"]["dropped_no_base_pose"] == 0


def test_message_orientation_equals_the_madgwick_stage(tmp_path):
    # an IMU that publishes its own orientation: here deflect's Madgwick output written into
    # the messages, so `orientation = "message"` must reproduce the Madgwick path exactly
    from dataclasses import replace

    from deflect_cli.attitude.madgwick import MadgwickSettings, madgwick
    from deflect_cli.io.writer import write_recording
    from deflect_cli.series import ImuSeries
    from deflect_cli.simulate import SimImu, SimulateSettings, simulate

    # the Madgwick stage alone: the rest-tilt correction and the motion compensation work on
    # the accelerometer, which an orientation-only path does not use
    cfg = load_config(CONFIGS / "arm4_imus.toml", [
        "report.plots=false", "imu.link2.orientation=madgwick", "imu.link3.orientation=madgwick",
        "imu.link2.rest_tilt=false", "imu.link3.rest_tilt=false",
        "imu.link2.motion_compensation=false", "imu.link3.motion_compensation=false"])
    robot = pipeline.load_robot(cfg)
    sim = simulate(robot, "/joint_states", [SimImu("link2", "/imu/link2", "link2_imu"),
                                            SimImu("link3", "/imu/link3", "link3_imu")],
                   [], SimulateSettings(duration_s=6.0), seed=4)
    streams = []
    for st in sim.streams:
        if st.topic.startswith("/imu/"):
            s = st.series
            q = madgwick(s, MadgwickSettings(gain=0.033))[0].quat_xyzw
            st = replace(st, series=ImuSeries(s.stamp_ns, s.gyro, s.accel, q))
        streams.append(st)
    log = write_recording(tmp_path / "with_orientation.bag", streams)
    via_madgwick = pipeline.prepare(cfg, log)
    msg_cfg = cfg.with_overrides([("imu.link2.orientation", "message"),
                                  ("imu.link3.orientation", "message")])
    via_message = pipeline.prepare(msg_cfg, log)
    for name in ("link2", "link3"):
        np.testing.assert_allclose(via_message.table.obs[name],
                                   via_madgwick.table.obs[name], atol=1e-12)
    # a raw IMU has no orientation to use: a one-line error that says what to do
    code, _, err = deflect("run", str(CONFIGS / "arm4_imus.toml"),
                           str(ROOT / "sample_logs" / "arm4.mcap"), "-o", str(tmp_path / "o"),
                           "--set", "imu.link2.orientation=message")
    assert code == 2 and "madgwick" in err and "/imu/link2" in err


@pytest.mark.parametrize("override,check", [
    (("time.source", "log"), "log"),
    (("time.tick", "/imu/link2"), "imu_ticks"),
    (("time.rate_hz", 20.0), "rate"),  # replaces the config's tick stream
])
def test_tick_and_time_options(recording, override, check):
    base = load_config(CONFIGS / "arm4_imu_ee.toml")
    ref = pipeline.prepare(base, recording)
    cfg = base.with_overrides([override])
    got = pipeline.prepare(cfg, recording)
    dt = np.diff(got.table.stamp_ns) * 1e-9
    if check == "log":
        # record times lag the header stamps by the simulated latency (4-10 ms)
        lag = got.table.stamp_ns[:50] - ref.table.stamp_ns[:50]
        assert np.all((lag > 3e6) & (lag < 1.2e7))
    elif check == "imu_ticks":
        assert np.median(dt) == pytest.approx(0.01, rel=0.05)  # the 100 Hz IMU clocks it
    else:
        np.testing.assert_allclose(dt, 0.05, atol=1e-9)
    assert not np.isnan(got.reference_held).any()


def test_sweep_without_truth_ranks_by_log_evidence(tmp_path):
    # no truth streams: the objective is −log evidence, which still prefers the model that
    # matches the data (the simulated encoders are far better than κw = 0.5 claims)
    from deflect_cli.io.writer import write_recording
    from deflect_cli.simulate import SimImu, SimulateSettings, simulate

    cfg = load_config(CONFIGS / "arm4_imus.toml")
    robot = pipeline.load_robot(cfg)
    sim = simulate(robot, "/joint_states", [SimImu("link2", "/imu/link2", "link2_imu"),
                                            SimImu("link3", "/imu/link3", "link3_imu")],
                   [], SimulateSettings(duration_s=5.0), seed=8)
    log = write_recording(tmp_path / "no_truth.bag",
                          [s for s in sim.streams if not s.topic.startswith("/ground_truth")])
    out = tmp_path / "sweep"
    args = ["--grid", "reference.kappa=0.5,15.0", "--workers", "1", "-q",
            "--set", "filter.particles=512"]
    # the config's truth marker is not in this recording: every cell fails, and it says so
    code, _, err = deflect("sweep", str(CONFIGS / "arm4_imus.toml"), str(log), "-o",
                           str(tmp_path / "failing"), *args)
    assert code == 1 and "every cell failed" in err and "/marker/ee" in err
    import tomli_w

    tree = {k: v for k, v in cfg.tree.items() if k != "marker"}
    tree["robot"] = {**tree["robot"], "urdf": "arm4"}
    no_marker = tmp_path / "imus_no_marker.toml"
    no_marker.write_text(tomli_w.dumps(tree))
    code, _, err = deflect("sweep", str(no_marker), str(log), "-o", str(out), *args)
    assert code == 0, err
    t = pd.read_csv(out / "sweep.csv")
    assert set(t["objective_kind"]) == {"-log_evidence"}
    np.testing.assert_allclose(t["objective"], -t["log_evidence"])
    assert t["reference.kappa"].iloc[0] == 15.0


def test_interrupted_run_keeps_the_ticks_it_finished(recording, tmp_path):
    # Ctrl-C while filtering: complete files for the ticks done, flagged as interrupted
    cfg = load_config(CONFIGS / "arm4_imu_ee.toml", ["report.plots=false"])

    def interrupt_at_300(done: int, total: int) -> None:
        if done >= 300:
            raise KeyboardInterrupt

    from deflect_cli import report

    out = pipeline.run(cfg, recording, progress=interrupt_at_300)
    assert out.interrupted
    report.write_run(out, report.prepare_out(tmp_path / "o", False))
    est = pd.read_csv(tmp_path / "o" / "estimate.csv")
    assert len(est) == 300 and np.isfinite(est.to_numpy(dtype=float)).all()
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["interrupted"] and summary["ticks_done"] == 300 and summary["ticks"] > 300
    # the ticks it did are the same as in a full run; the estimate's smoothing (its centred
    # window, filter.smooth_s: 51 ticks) ends with the ticks it has, so only the last window
    # moves (0.06° at most, measured), the rows before it by the learnt errors' final values
    # only (< 0.001°); without the smoothing, bit for bit
    report.write_run(pipeline.run(cfg, recording), report.prepare_out(tmp_path / "full", False))
    full = pd.read_csv(tmp_path / "full" / "estimate.csv")
    joints = [c for c in est.columns if c.endswith("_joint")]
    diff = np.degrees(np.abs(est[joints] - full[joints].iloc[:300]).to_numpy())
    assert diff[:300 - 51].max() < 0.005 and diff.max() < 0.2, diff.max(axis=0)
    raw = cfg.with_overrides([("filter.smooth_s", 0.0)])
    cut = pipeline.run(raw, recording, progress=interrupt_at_300)
    report.write_run(cut, report.prepare_out(tmp_path / "o0", False))
    report.write_run(pipeline.run(raw, recording), report.prepare_out(tmp_path / "f0", False))
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "o0" / "estimate.csv"),
                                  pd.read_csv(tmp_path / "f0" / "estimate.csv").iloc[:300])


def test_compare_variants_that_change_reading_are_read_again(recording, tmp_path):
    # a variant that changes how a stream is read (Madgwick gain, a marker's role) must not
    # silently reuse the base config's inputs
    sets = ["--set", "variant.imus_only.set.imu.link2.madgwick_gain=0.5",
            "--set", "variant.paper_preset.set.filter.preset=deflect"]
    code, _, err = deflect("compare", str(CONFIGS / "arm4_imu_ee.toml"), str(recording), "-o",
                           str(tmp_path / "c"), "-q", *sets)
    assert code == 0, err
    m = metrics(tmp_path / "c")
    # imus_only drops the marker: different from the fused filter; paper_preset is now the
    # base config again: identical to it
    assert m["imus_only"]["position_mean_mm"] != m["filter"]["position_mean_mm"]
    assert m["paper_preset"]["position_mean_mm"] == m["filter"]["position_mean_mm"]
    # a truth marker observed in a variant (ee_truth config): read again, no crash, and the
    # fused marker helps (scored against the base config's truth)
    code, _, err = deflect("compare", str(CONFIGS / "arm4_ee_truth.toml"), str(recording), "-o",
                           str(tmp_path / "d"), "-q",
                           "--set", "variant.paper_preset.set.marker.ee.role=observe",
                           "--set", "variant.paper_preset.set.filter.preset=deflect")
    assert code == 0, err
    m = metrics(tmp_path / "d")
    assert m["paper_preset"]["position_mean_mm"] < m["filter"]["position_mean_mm"]


@pytest.mark.parametrize("args,match", [
    (["--set", "filter.level=1.0"], "filter.level: must be < 1.0"),
    (["--set", "marker.ee.parent_frame=nosuch"], "marker.ee.topic /marker/ee: no usable samples"),
    (["--set", "variant.x.set.time.max_age=1.0"], None),  # no variant x: a config error
])
def test_bad_values_are_config_errors_not_crashes(recording, tmp_path, args, match):
    code, _, err = deflect("run", str(CONFIGS / "arm4_imu_ee.toml"), str(recording), "-o",
                           str(tmp_path / "o"), *args)
    assert code == 2 and "internal error" not in err and err.count("\n") == 1, err
    if match:
        assert match in err


def test_variants_cannot_change_the_ticks_and_bad_pairs_are_config_errors(recording, tmp_path):
    code, _, err = deflect("compare", str(CONFIGS / "arm4_imu_ee.toml"), str(recording), "-o",
                           str(tmp_path / "a"), "--set",
                           "variant.imus_only.set.time.max_age=1.0")
    assert code == 2 and "cannot change robot.* or time.*" in err
    code, _, err = deflect("compare", str(CONFIGS / "arm4_imu_ee.toml"), str(recording), "-o",
                           str(tmp_path / "b"), "--set",
                           'direct_fusion.joints.link4_pitch_joint=["base","link2"]')
    assert code == 2 and err.startswith("deflect: error: direct_fusion.joints:"), err


def test_skeleton_with_a_broken_urdf_is_a_model_error(recording, tmp_path):
    bad = tmp_path / "bad.urdf"
    bad.write_text('<robot name="x"><joint name="j" type="revolute"><parent link="a"/>'
                   '</joint></robot>')
    code, _, err = deflect("inspect", str(recording), "--config-skeleton", "--urdf", str(bad))
    assert code == 2 and "bad.urdf" in err and "internal error" not in err


def test_sweep_on_a_local_dask_cluster_matches_local_processes(recording, tmp_path):
    # a real dask.distributed cluster on loopback, started by the test: the same cells give
    # the same objectives as local processes
    distributed = pytest.importorskip("distributed")
    grid = ["--grid", "filter.particles=128,512", "--set", "report.plots=false", "-q"]
    code, _, err = deflect("sweep", str(CONFIGS / "arm4_imu_ee.toml"), str(recording), "-o",
                           str(tmp_path / "local"), "--workers", "2", *grid)
    assert code == 0, err
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  host="127.0.0.1", dashboard_address=None) as cluster:
        code, _, err = deflect("sweep", str(CONFIGS / "arm4_imu_ee.toml"), str(recording),
                               "-o", str(tmp_path / "dask"), "--scheduler",
                               cluster.scheduler_address, *grid)
    assert code == 0, err
    local = pd.read_csv(tmp_path / "local" / "sweep.csv")
    dask = pd.read_csv(tmp_path / "dask" / "sweep.csv")
    assert len(dask) == 2 and (dask["status"] == "ok").all()
    np.testing.assert_allclose(dask["objective"], local["objective"], rtol=1e-12)
