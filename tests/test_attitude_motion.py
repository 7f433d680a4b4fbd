"""Tests of the motion compensation before the attitude stage (deflect_cli.attitude.motion).

References: ``scipy.signal.savgol_filter`` for the smoothing; second central differences of
Pinocchio's frame positions for the frame acceleration; the simulator's accelerometer, whose
link motion comes from the closed-form minimum-jerk derivatives (not from differentiated
encoders), for the compensation; the simulator's true link orientations for the tilt error.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pinocchio as pin
import pytest
from scipy.signal import savgol_filter
from scipy.spatial.transform import Rotation

from deflect_cli.attitude.motion import (
    compensated,
    frame_acceleration,
    reference_motion,
    savgol,
)
from deflect_cli.attitude.rest import rest_corrected
from deflect_cli.attitude.vqf import vqf_offline
from deflect_cli.kinematics import RobotModel
from deflect_cli.series import ImuSeries, JointStateSeries
from deflect_cli.simulate import SimImu, SimulateSettings, simulate

from .conftest import ARM4_JOINTS, shared_data

G_WORLD = np.array([0.0, 0.0, -9.80665])
NO_IMU_ERRORS = {"gyro_noise_density_dps_rthz": 0.0, "gyro_bias_instability_dph": 0.0,
                 "gyro_bias_initial_dps": 0.0, "accel_noise_density_ug_rthz": 0.0,
                 "accel_bias_initial_mg": 0.0}
PANDA_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
PANDA_HOLD = {"panda_finger_joint1": 0.02, "panda_finger_joint2": 0.02}


@pytest.mark.parametrize(("n", "order"), [(15, 3), (5, 3), (7, 2), (31, 4)])
def test_savgol_equals_scipy(n, order):
    y = np.cumsum(np.random.default_rng(n).normal(size=(300, 3)), axis=0)
    got = savgol(y, n, order, 0.02)
    for d in range(3):
        want = savgol_filter(y, n, order, deriv=d, delta=0.02, axis=0, mode="interp")
        assert np.allclose(got[d], want, rtol=0, atol=1e-9 * np.abs(want).max())


def test_frame_acceleration_equals_second_differences_of_positions():
    # θ(t) smooth; the classical acceleration of a frame's origin in its own axes is
    # R_wfᵀ d²p/dt², p the origin in the (inertial) model root: central differences, h = 1e-3
    robot = RobotModel("arm4", ARM4_JOINTS)
    t = np.linspace(0.0, 2.0, 9)
    w = np.array([0.7, 1.3, 0.9, 1.7])

    def theta(s):
        return np.array([0.3, -0.4, 0.8, 0.2]) + 0.6 * np.sin(np.outer(s, w))

    th = theta(t)
    dth = 0.6 * w * np.cos(np.outer(t, w))
    ddth = -0.6 * w ** 2 * np.sin(np.outer(t, w))
    got = robot.frame_acceleration(th, dth, ddth, "link3_imu")
    model, data = robot.model, robot.model.createData()
    fid = model.getFrameId("link3_imu")

    def origin(s):
        pin.framesForwardKinematics(model, data, robot.q_full(theta(np.array([s]))[0]))
        return data.oMf[fid].translation.copy(), data.oMf[fid].rotation.copy()

    h = 1e-3
    for k, s in enumerate(t):
        p0, R = origin(s)
        a_world = (origin(s + h)[0] - 2 * p0 + origin(s - h)[0]) / h ** 2
        assert np.allclose(got[k], R.T @ a_world, atol=2e-5)


def _simulated(urdf, joints, hold, frame, **settings):
    robot = RobotModel(urdf, joints, hold=hold)
    s = replace(SimulateSettings(), duration_s=30.0, **settings)
    sim = simulate(robot, "/joint_states", [SimImu("imu", "/imu", frame)], [], s, seed=3)
    ref = next(x.series for x in sim.streams if x.topic == "/joint_states")
    imu = next(x.series for x in sim.streams if x.topic == "/imu")
    truth = next(x.series for x in sim.streams if x.topic == "/ground_truth/joint_states")
    return robot, sim, ref, imu, truth


def _true_orientations(robot, truth: JointStateSeries, stamps, frame):
    """FK of θeff at the IMU stamps (θeff linearly interpolated from the truth stream)."""
    col = [truth.names.index(j) for j in robot.joints]
    th = np.unwrap(truth.position[:, col], axis=0)
    out = np.empty((len(stamps), 4))
    for i, s in enumerate(stamps.astype(float)):
        x = [np.interp(s, truth.stamp_ns.astype(float), th[:, c]) for c in range(th.shape[1])]
        out[i] = robot.frame_pose(np.asarray(x), frame)[1]
    return out


def test_compensation_leaves_gravity_in_a_noiseless_accelerometer():
    # no IMU noise, no bend, the default encoder noise (0.0005 rad) and rates: what is left of
    # the accelerometer after the compensation is gravity in IMU axes, to a small fraction of
    # the link's acceleration (which comes from the closed-form trajectory, not the encoders)
    robot, sim, ref, imu, truth = _simulated("arm4", ARM4_JOINTS, None, "link3_imu", gain=0.0,
                                             backlash_deg=0.0, **NO_IMU_ERRORS)
    motion = reference_motion(ref, robot.joints)
    acc, covered = frame_acceleration(robot, motion, "link3_imu", imu.stamp_ns)
    assert covered[len(covered) // 10:-len(covered) // 10].all()
    q = _true_orientations(robot, truth, imu.stamp_ns, "link3_imu")
    gravity_only = -Rotation.from_quat(q).inv().apply(G_WORLD)  # reads +g up at rest
    link = imu.accel - gravity_only  # the link's own acceleration, as the IMU reads it
    left = compensated(imu, acc).accel - gravity_only
    moving = np.linalg.norm(link, axis=1) > 0.05
    assert moving.mean() > 0.2  # the recording moves
    rms = lambda v: float(np.sqrt(np.mean(np.sum(v[moving] ** 2, axis=1))))  # noqa: E731
    assert rms(left) < 0.1 * rms(link), (rms(left), rms(link))


@pytest.mark.slow
def test_compensation_lowers_the_wrist_imus_tilt_error():
    # Panda's link6 IMU, the simulator's BMI088 noise and biases: offline VQF with the rest
    # stage, tilt error RMS against the truth, with and without the compensation
    urdf = str(shared_data("urdf", "panda.urdf"))
    robot, sim, ref, imu, truth = _simulated(urdf, PANDA_JOINTS, PANDA_HOLD, "panda_link6")
    q_true = _true_orientations(robot, truth, imu.stamp_ns, "panda_link6")

    def tilt_rms(series: ImuSeries) -> float:
        pose, _ = rest_corrected(series, vqf_offline(series)[0])
        up_est = Rotation.from_quat(pose.quat_xyzw).inv().apply([0.0, 0.0, 1.0])
        up_true = Rotation.from_quat(q_true).inv().apply([0.0, 0.0, 1.0])
        err = np.degrees(np.arccos(np.clip(np.sum(up_est * up_true, axis=1), -1, 1)))
        return float(np.sqrt(np.mean(err ** 2)))

    acc, _ = frame_acceleration(robot, reference_motion(ref, robot.joints), "panda_link6",
                                imu.stamp_ns)
    before, after = tilt_rms(imu), tilt_rms(compensated(imu, acc))
    assert after < 0.6 * before, (before, after)


def test_gaps_in_the_reference_leave_samples_as_read_and_counted():
    robot = RobotModel("arm4", ARM4_JOINTS)
    stamps = np.arange(0, 4_000_000_000, 20_000_000, dtype=np.int64)  # 4 s at 50 Hz
    pos = np.tile([0.1, 0.2, 0.3, 0.4], (len(stamps), 1)) + 0.2 * np.sin(stamps[:, None] / 1e9)
    keep = (stamps < 1_000_000_000) | (stamps >= 2_000_000_000)  # a 1 s gap
    ref = JointStateSeries(stamps[keep], ARM4_JOINTS, pos[keep])
    motion = reference_motion(ref, robot.joints)
    assert len(motion.segments) == 2
    imu_t = np.arange(-500_000_000, 4_500_000_000, 5_000_000, dtype=np.int64)
    acc, covered = frame_acceleration(robot, motion, "link3_imu", imu_t)
    inside = ((imu_t >= 0) & (imu_t <= stamps[keep][stamps[keep] < 1e9][-1])) | (
        (imu_t >= 2_000_000_000) & (imu_t <= stamps[-1]))
    assert np.array_equal(covered, inside)
    assert np.all(acc[~covered] == 0.0) and np.all(np.isfinite(acc))
    assert np.abs(acc[covered]).max() > 0.01  # the covered part does move


def test_the_imu_kind_compensates_and_reports_it():
    # the sample log through the pipeline: the summary entry counts the compensated samples;
    # switched off, the stage sees the accelerometer as read (the observations differ only
    # then)
    from deflect_cli import pipeline
    from deflect_cli.config import load_config

    from .conftest import ROOT

    log = ROOT / "sample_logs" / "arm4.mcap"
    base = ["report.plots=false"]
    cfg = load_config(ROOT / "configs" / "arm4_imus.toml", base)
    on = pipeline.prepare(cfg, log)
    entry = on.streams["link3"]["motion_compensation"]
    assert entry["samples"] > 0.95 * (entry["samples"] + entry["not_covered"])
    assert 0.01 < entry["rms_m_s2"] < 2.0  # the sample arm moves, at quasi-static rates
    off = pipeline.prepare(cfg.with_overrides([("imu.link3.motion_compensation", False)]), log)
    assert "motion_compensation" not in off.streams["link3"]
    np.testing.assert_array_equal(on.table.obs["link2"], off.table.obs["link2"])
    diff = np.nanmax(np.abs(on.table.obs["link3"] - off.table.obs["link3"]))
    assert diff > 1e-5


def test_the_mount_rotates_the_frames_acceleration_into_the_imus_axes():
    rng = np.random.default_rng(5)
    n = 50
    imu = ImuSeries(np.arange(n, dtype=np.int64), rng.normal(size=(n, 3)),
                    rng.normal(size=(n, 3)))
    acc_frame = rng.normal(size=(n, 3))
    mount = Rotation.from_rotvec([0.05, -0.08, 0.03])  # v_frame = R(mount) v_imu
    got = compensated(imu, acc_frame, mount.as_quat())
    np.testing.assert_allclose(got.accel, imu.accel - mount.inv().apply(acc_frame), atol=1e-12)
    np.testing.assert_array_equal(got.gyro, imu.gyro)


def test_the_imu_kind_compensates_on_the_reference_clock_in_the_imus_axes(tmp_path):
    # a noiseless IMU mounted 10° off its frame, its clock 50 ms off the encoders', no bend:
    # with the true mount and time offset in the config, what the IMU kind leaves of its
    # accelerometer is gravity in the IMU's axes (from the closed-form trajectory at the true
    # instants); with either left at its default the link's acceleration is taken out in the
    # wrong axes or at the wrong time
    from deflect_cli import sensors
    from deflect_cli.config import build_config
    from deflect_cli.pipeline.inputs import load_robot, observe, read_recording
    from deflect_cli.pipeline.simulate import simulate as simulate_config
    from deflect_cli.pipeline.simulate import write_simulation

    tree = {"robot": {"urdf": "arm4", "joints": list(ARM4_JOINTS)},
            "reference": {"topic": "/joint_states"},
            "imu": [{"name": "imu", "topic": "/imu", "frame": "link3_imu"}],
            "report": {"plots": False},
            "simulate": {"duration_s": 20.0, "gain": 0.0, "backlash_deg": 0.0,
                         "imu_mount_error_deg": 10.0, "imu_time_offset_s": 0.05,
                         **NO_IMU_ERRORS}}
    cfg = build_config(tree)
    sim = simulate_config(cfg, seed=2)
    log = write_simulation(sim, tmp_path / "rec.mcap")
    true = sim.truth_parameters["imus"]["imu"]
    robot = load_robot(cfg)
    kind = sensors.KINDS["imu"]
    raw = read_recording(cfg, log, False).series["imu:imu"]
    t_true = raw.stamp_ns + int(round(true["time_offset_s"] * 1e9))
    theta, _, _ = sim.trajectory.evaluate((t_true - cfg.simulate.start_ns) / 1e9)
    mount = Rotation.from_quat(true["mount_quat_xyzw"])
    up = np.array([(Rotation.from_quat(robot.frame_pose(th, "link3_imu")[1]) * mount).inv()
                   .apply([0.0, 0.0, 9.80665]) for th in theta])  # what a still IMU reads
    moving = np.linalg.norm(raw.accel - up, axis=1) > 0.05
    assert moving.mean() > 0.2

    def residual(mount_xyzw, offset) -> float:
        c = cfg.with_overrides([("imu.imu.mount", list(mount_xyzw)),
                                ("imu.imu.time_offset", offset)])
        ctx = observe(c, robot, read_recording(c, log, False), False)
        left = kind._motion_compensated(c.imu[0], ctx, raw).accel - up
        return float(np.sqrt(np.mean(np.sum(left[moving] ** 2, axis=1))))

    right = residual(true["mount_quat_xyzw"], true["time_offset_s"])
    link = float(np.sqrt(np.mean(np.sum((raw.accel - up)[moving] ** 2, axis=1))))
    assert right < 0.12 * link, (right, link)
    assert residual((0.0, 0.0, 0.0, 1.0), true["time_offset_s"]) > 1.5 * right
    assert residual(true["mount_quat_xyzw"], 0.0) > 1.5 * right


def test_the_configured_accelerometer_bias_is_taken_out_before_the_stage(tmp_path):
    # the simulator's accelerometer bias (here 5 mg per axis, a part calibrated on a bench
    # long ago) tilts the stage's output by up to |b|/g; with the true bias in the config
    # (imu.NAME.accel_bias, m/s², IMU axes) the tilt error against the true link
    # orientations falls to what the stage itself leaves (measured: 0.33° → 0.022° RMS)
    from deflect_cli import pipeline
    from deflect_cli.config import build_config
    from deflect_cli.errors import ConfigError
    from deflect_cli.pipeline.simulate import simulate as simulate_config
    from deflect_cli.pipeline.simulate import write_simulation

    tree = {"robot": {"urdf": "arm4", "joints": list(ARM4_JOINTS)},
            "reference": {"topic": "/joint_states"},
            "imu": [{"name": "imu", "topic": "/imu", "frame": "link3_imu"}],
            "report": {"plots": False},
            "simulate": {"duration_s": 20.0, "accel_bias_initial_mg": 5.0}}
    cfg = build_config(tree)
    sim = simulate_config(cfg, seed=4)
    log = write_simulation(sim, tmp_path / "rec.mcap")
    bias = [float(v) for v in sim.truth_parameters["imus"]["imu"]["accel_bias_m_s2"]]
    assert np.linalg.norm(bias) > 0.03  # several mg

    def tilt_rms(config) -> float:
        inputs = pipeline.prepare(config, log, truth=True)
        q, truth = inputs.table.obs["imu"][::10], inputs.truth_joints[::10]
        ok = np.isfinite(q).all(axis=1) & np.isfinite(truth).all(axis=1)
        q_true = np.array([inputs.robot.frame_pose(th, "link3_imu")[1] for th in truth[ok]])
        up_est = Rotation.from_quat(q[ok]).inv().apply([0.0, 0.0, 1.0])
        up_true = Rotation.from_quat(q_true).inv().apply([0.0, 0.0, 1.0])
        err = np.degrees(np.arccos(np.clip(np.sum(up_est * up_true, axis=1), -1, 1)))
        return float(np.sqrt(np.mean(err ** 2)))

    without = tilt_rms(cfg)
    with_bias = tilt_rms(cfg.with_overrides([("imu.imu.accel_bias", bias)]))
    assert without > 0.15 and with_bias < 0.3 * without, (without, with_bias)
    # an IMU whose orientation is the message's runs no stage: the key would do nothing
    with pytest.raises(ConfigError, match=r"imu\.imu\.accel_bias: .*orientation = \"message\""):
        cfg.with_overrides([("imu.imu.orientation", "message"), ("imu.imu.accel_bias", bias)])
