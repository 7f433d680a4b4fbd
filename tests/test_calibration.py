"""deflect_cli.calibration: IMU mounts, time offsets and joint compliances from recordings.

References. Recovery is scored against the simulator's truth (``Simulation.truth_parameters``:
each IMU's ``mount_quat_xyzw`` and ``time_offset_s``, the compliance c_j = k of every joint, the
largest bend per joint); rotation differences are taken with scipy's ``Rotation``, not the module
under test; the Bingham λ against ``distributions.bingham_moments`` and a Monte Carlo of
``distributions.bingham_sample``. The simulated recordings go through the same steps a pipeline
would take: the encoder JointState stream gives θref at the ticks, the raw IMU streams go through
``vqf_offline``, the noisy marker stream gives positions at the ticks.

Fast tests use exact synthetic orientations (FK of the bent arm, a drifting yaw, white noise):
they check the undetermined rule and the bookkeeping without the attitude stage's errors.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.ndimage import uniform_filter1d
from scipy.spatial.transform import Rotation

from deflect_cli import quat
from deflect_cli.attitude.rest import rest_corrected
from deflect_cli.attitude.vqf import vqf_offline
from deflect_cli.calibration import (
    CalibrationResult,
    CalibrationSettings,
    ImuRecording,
    MarkerRecording,
    Parameters,
    Recording,
    bingham_from_tilt,
    calibrate,
    encoder_noise_sd,
    imu_residual_statistics,
)
from deflect_cli.distributions import bingham_moments, bingham_sample
from deflect_cli.kinematics import RobotModel
from deflect_cli.series import ImuSeries, JointStateSeries, PoseSeries
from deflect_cli.simulate import (
    SimImu,
    SimMarker,
    SimulateSettings,
    Simulation,
    reference_trajectory,
    simulate,
)

from .conftest import ARM4_JOINTS, shared_data

NS = 1_000_000_000
JS_TOPIC = "/joint_states"
UR5_JOINTS = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint",
              "wrist_2_joint", "wrist_3_joint")
PANDA_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
MOUNT_DEG = 5.0  # the calibration issue's mounting error
OFFSET_S = 0.02  # and clock offset


# ------------------------------------------------------------------------ simulated data
def _simulate(robot: RobotModel, imu_frames: Sequence[str], marker_frames: Sequence[str] = (),
              *, seed: int, duration_s: float = 40.0, **settings: float) -> Simulation:
    """The simulator's defaults (waypoints, BMI088 noise, 5° max bend) with mounting errors
    and a clock offset."""
    imus = [SimImu(f"imu_{f}", f"/imu/{f}", f) for f in imu_frames]
    markers = [SimMarker(f"mk_{f}", f"/marker/{f}", f) for f in marker_frames]
    s = SimulateSettings(duration_s=duration_s, imu_mount_error_deg=MOUNT_DEG,
                         imu_time_offset_s=OFFSET_S)
    return simulate(robot, JS_TOPIC, imus, markers, replace(s, **settings), seed)


def _recording(sim: Simulation, robot: RobotModel, ticks: str = "joints",
               with_imus: bool = True) -> Recording:
    """What a pipeline would hand over: θref at the ticks, VQF orientations, marker positions.

    ``ticks="joints"``: the encoder stamps. ``ticks="marker"``: the (first) marker's stamps,
    with θref linearly interpolated from the 50 Hz encoders (error ~1e-5 rad, far below their
    0.0005 rad noise), so that each marker sample sits exactly on a tick: putting it on the
    nearest encoder tick instead would add up to 10 ms × 0.4 m/s = 4 mm of timing error to
    a 3 mm noise.
    """
    by = {s.topic: s for s in sim.streams}
    js = by[JS_TOPIC].series
    assert isinstance(js, JointStateSeries)
    theta = np.unwrap(js.position, axis=0)  # the streams are wrapped; interpolation is not
    stamps = js.stamp_ns
    mk_streams = [s for s in sim.streams if s.topic.startswith("/marker/")]
    if ticks == "marker":
        gt = by[f"/ground_truth/mk_{mk_streams[0].topic.removeprefix('/marker/')}"].series
        st = gt.stamp_ns[(gt.stamp_ns >= stamps[0]) & (gt.stamp_ns <= stamps[-1])]
        theta = np.stack([np.interp(st.astype(float), stamps.astype(float), theta[:, j])
                          for j in range(robot.m)], axis=1)
        stamps = st
    imus = []
    for s in sim.streams:
        if with_imus and isinstance(s.series, ImuSeries):
            pose, _ = rest_corrected(s.series, vqf_offline(s.series)[0])  # as imu.rest_tilt
            name = f"imu_{s.topic.removeprefix('/imu/')}"
            imus.append(ImuRecording(name, s.frame_id, pose.stamp_ns, pose.quat_xyzw))
    markers = []
    for s in mk_streams:
        assert isinstance(s.series, PoseSeries)
        pos = np.full((len(stamps), 3), np.nan)  # missing: dropouts, other stamps
        idx = np.searchsorted(stamps, s.series.stamp_ns)
        ok = idx < len(stamps)
        ok[ok] &= stamps[idx[ok]] == s.series.stamp_ns[ok]
        pos[idx[ok]] = s.series.position[ok]
        frame = s.topic.removeprefix("/marker/")
        markers.append(MarkerRecording(f"mk_{frame}", frame, pos))
    return Recording(stamps, theta, imus, markers)


def _mount_error_deg(result: CalibrationResult, sim: Simulation, name: str) -> float:
    """Angle (deg) between the fitted mount and the simulator's true mount (scipy)."""
    true = Rotation.from_quat(sim.truth_parameters["imus"][name]["mount_quat_xyzw"])
    return float(np.degrees((true.inv() * Rotation.from_quat(result.mount[name])).magnitude()))


def _undetermined(result: CalibrationResult) -> dict[str, list]:
    out: dict[str, list] = {}
    for u in result.undetermined:
        out.setdefault(u.parameter, []).append(u)
    return out


def _check_recovery(robot: RobotModel, sim: Simulation, result: CalibrationResult) -> None:
    """Mounts within 0.5°, time offsets within 2 ms, the compliance of every IMU-observed
    joint that bends (module doc of the test for the tolerances)."""
    tp = sim.truth_parameters
    und = _undetermined(result)
    for name in tp["imus"]:
        assert _mount_error_deg(result, sim, name) < 0.5, name
        assert f"imu.{name}.mount" not in und, name
        # t_reference = stamp + offset; the issue asks 5 ms; measured -1.3 to +0.2 ms (the fit
        # added ~2 ms while the simulator's gyro samples were instantaneous, half a sample ahead)
        assert abs(result.time_offset_s[name] - tp["imus"][name]["time_offset_s"]) < 0.002
    frames = [v["frame"] for v in tp["imus"].values()]
    observed = [j for j in robot.joints if _upstream(robot, j, frames)]
    for j in observed:
        bend = tp["largest_bend_deg"][j]
        key = f"robot.compliance.{j}"
        if bend == 0.0:  # a vertical axis: g = 0
            assert key in und and result.compliance[j] == 0.0
            continue
        if key in und:
            # the rule may give up only on joints whose whole bend is a fraction of a degree
            # (the attitude stage's tilt error is 0.05–0.1°); they stay at the prior
            assert bend < 0.5, (j, bend)
            assert result.compliance[j] == 0.0 and math.isnan(result.compliance_se[j])
            continue
        k = tp["compliance"][j]  # each joint its own (the simulator's spread)
        err = abs(result.compliance[j] / k - 1.0)
        if bend >= 3.0:
            assert err < 0.10, (j, result.compliance[j] / k)
        else:
            # Joints bending 1.3–1.75° (arm4 link3, UR5 elbow, Panda joint4): vqf_offline's
            # tilt error (0.05–0.1° on these arms, 0.09° at rest even on noise-free IMU data:
            # its accelerometer low-pass leaks the arm's accelerations) is ~10 % of such a
            # bend and does not average out (it repeats with the posture). Measured: UR5
            # elbow −12…−15 %, Panda joint4 −11…−16 % (seeds 1, 2; 40 and 60 s). The fit's
            # standard error says so (5–22 %): within 10 % or 3 standard errors.
            assert err < max(0.10, 3.0 * result.compliance_se[j] / k), (
                j, result.compliance[j] / k, result.compliance_se[j] / k)


def _upstream(robot: RobotModel, joint: str, frames: Sequence[str]) -> bool:
    model = robot.model
    jid = model.getJointId(joint)
    for f in frames:
        j = model.frames[model.getFrameId(f)].parentJoint
        while j > 0:
            if j == jid:
                return True
            j = model.parents[j]
    return False


@pytest.fixture(scope="module")
def arm4_sim() -> tuple[RobotModel, Simulation]:
    """arm4, IMUs on link2 and link3, a 3 mm marker at the grasp point: 40 s."""
    robot = RobotModel("arm4", ARM4_JOINTS)
    return robot, _simulate(robot, ["link2_imu", "link3_imu"], ["grasp_point"], seed=1,
                            marker_position_noise=0.003)


@pytest.fixture(scope="module")
def arm4_fit(arm4_sim: tuple[RobotModel, Simulation]) -> tuple[Recording, CalibrationResult]:
    robot, sim = arm4_sim
    rec = replace(_recording(sim, robot), markers=())  # the IMUs alone
    return rec, calibrate(robot, rec)


# ------------------------------------------------------------------------------ recovery
@pytest.mark.slow
def test_arm4_recovers_mounts_offsets_and_compliance(
        arm4_sim: tuple[RobotModel, Simulation],
        arm4_fit: tuple[Recording, CalibrationResult]) -> None:
    robot, sim = arm4_sim
    _, res = arm4_fit
    _check_recovery(robot, sim, res)
    assert res.success
    und = _undetermined(res)
    # the yaw joint (g = 0) and link4 (no IMU beyond it): undetermined, left at the prior
    assert "gravity torque" in und["robot.compliance.link1_yaw_joint"][0].reason
    assert "downstream" in und["robot.compliance.link4_pitch_joint"][0].reason
    for j in ("link1_yaw_joint", "link4_pitch_joint"):
        assert res.compliance[j] == 0.0 and math.isnan(res.compliance_se[j])
    # their plays too: a yaw no tilt sees, a joint no sensor is downstream of
    assert set(und) == {"robot.compliance.link1_yaw_joint", "robot.compliance.link4_pitch_joint",
                        "robot.backlash.link1_yaw_joint", "robot.backlash.link4_pitch_joint"}
    # the tilt residual drops from the mounting error to the attitude stage's noise
    for name in ("imu_link2_imu", "imu_link3_imu"):
        st = res.statistics[f"imu.{name}"]
        assert st.before_rms > 3.0 and st.after_rms < 0.15, st
        (series,) = res.tilt_series[name]
        assert series.after_deg.shape == series.stamp_ns.shape == series.before_deg.shape


@pytest.mark.slow
@pytest.mark.parametrize("name", ["ur5", "panda"])
def test_real_arms_recover_mounts_offsets_and_compliance(name: str) -> None:
    if name == "ur5":
        robot = RobotModel(shared_data("urdf", "ur5_robot.urdf"), UR5_JOINTS)
        frames = ["upper_arm_link", "forearm_link", "wrist_1_link"]  # after the pitch joints
    else:
        robot = RobotModel(shared_data("urdf", "panda.urdf"), PANDA_JOINTS)
        frames = ["panda_link2", "panda_link4", "panda_link6"]
    sim = _simulate(robot, frames, seed=1)
    res = calibrate(robot, _recording(sim, robot))
    _check_recovery(robot, sim, res)
    # no IMU beyond the wrist's last joints: undetermined with that reason
    last = "wrist_3_joint" if name == "ur5" else "panda_joint7"
    assert "downstream" in _undetermined(res)[f"robot.compliance.{last}"][0].reason


# --------------------------------------------------------------------------------- markers
@pytest.mark.slow
def test_marker_covariance_and_the_compliances_upstream_of_it(
        arm4_sim: tuple[RobotModel, Simulation]) -> None:
    robot, sim = arm4_sim
    res = calibrate(robot, _recording(sim, robot, ticks="marker"))
    cov = res.marker_covariance["mk_grasp_point"]
    # the simulator's 3 mm per axis, independent axes
    np.testing.assert_allclose(np.diag(cov), 0.003**2, rtol=0.2)
    corr = cov / np.sqrt(np.outer(np.diag(cov), np.diag(cov)))
    assert np.max(np.abs(corr - np.eye(3))) < 0.2
    st = res.statistics["marker.mk_grasp_point"]
    assert st.before_rms > 30.0 and st.after_rms < 6.0  # mm: the bend, then √3·3 mm of noise
    true_c = sim.truth_parameters["compliance"]
    # upstream of the grasp point: link2 (5° bend) and link3 (1.6°) within 10 %; link4 bends
    # 0.13° at most: the marker sees it (~0.2 mm) but cannot tell it from link3's bend, so it
    # is undetermined and stays 0, and link3 takes that bend (+9 %, measured).
    for j in ("link2_pitch_joint", "link3_pitch_joint"):
        assert res.compliance[j] / true_c[j] == pytest.approx(1.0, abs=0.10), j
    und = _undetermined(res)
    assert res.compliance["link4_pitch_joint"] == 0.0
    assert "standard error" in und["robot.compliance.link4_pitch_joint"][0].reason
    for name in ("imu_link2_imu", "imu_link3_imu"):
        assert _mount_error_deg(res, sim, name) < 0.5
    frag = res.config_fragment()
    assert np.allclose(frag["marker.mk_grasp_point.covariance"], cov)


# ---------------------------------------------------------------------------------- noise
@pytest.mark.parametrize("target", [1e-7, 3e-6, 1e-4, 0.01, 0.2])
def test_bingham_from_tilt_matches_the_moments_and_a_monte_carlo(target: float) -> None:
    lam = bingham_from_tilt(target)
    assert lam[0] == lam[1] < 0.0 and lam[2] == lam[3] == 0.0
    m = bingham_moments(lam)
    assert m[0] + m[1] == pytest.approx(target, rel=1e-9)  # the tilt moment E[r_x² + r_y²]
    # Monte Carlo: r_x² + r_y² = sin²(tilt/2) of the sampled rotations
    q = bingham_sample(np.eye(4), lam, 20000, np.random.default_rng(0))
    tilt = np.arccos(np.clip(quat.rotate(q, [0.0, 0.0, 1.0])[:, 2], -1.0, 1.0))
    mc = np.mean(np.sin(tilt / 2) ** 2)
    assert mc == pytest.approx(target, rel=0.05)  # 20000 draws: ~1 % standard error
    assert np.all(bingham_from_tilt(0.5) == 0.0)  # no information: uniform


@pytest.mark.slow
def test_fitted_bingham_reproduces_the_residual_scatter(
        arm4_fit: tuple[Recording, CalibrationResult]) -> None:
    _, res = arm4_fit
    for name, lam in res.bingham.items():
        (series,) = res.tilt_series[name]
        tilt = np.radians(series.after_deg[np.isfinite(series.after_deg)])
        scatter = np.mean(np.sin(tilt / 2) ** 2)
        m = bingham_moments(lam)
        assert m[0] + m[1] == pytest.approx(scatter, rel=1e-6)
        # a tilt of ~0.05° RMS: l ≈ −1/E[sin²(tilt/2)], far beyond the prior's −800
        assert lam[0] == pytest.approx(-1.0 / scatter, rel=1e-3) and lam[0] < -1e5
        # Monte Carlo of that Bingham: its tilts have the residuals' RMS
        q = bingham_sample(np.eye(4), lam, 20000, np.random.default_rng(1))
        mc_tilt = np.arccos(np.clip(quat.rotate(q, [0.0, 0.0, 1.0])[:, 2], -1.0, 1.0))
        assert np.sqrt(np.mean(mc_tilt**2)) == pytest.approx(np.sqrt(np.mean(tilt**2)),
                                                             rel=0.03)
        assert res.config_fragment()[f"imu.{name}.bingham"] == [float(v) for v in lam]


@pytest.mark.parametrize("sd_deg", [0.001, 0.029, 0.3])
def test_encoder_noise_from_the_encoders_own_series(sd_deg: float) -> None:
    # smooth moves (one joint across ±π) plus white noise of a known σ, in two recordings with
    # gaps: the fourth differences give σ within 5 % (4,000 ticks: ~1.5 % standard error),
    # whatever the motion; a joint with too few ticks is NaN
    rng = np.random.default_rng(int(sd_deg * 1e4))
    sd = math.radians(sd_deg)
    series = []
    for duration in (40.0, 40.0):
        t = np.arange(0.0, duration, 0.02)
        true = np.stack([1.5 * np.sin(0.7 * t), 2.0 * np.cos(0.3 * t) + 0.5 * np.sin(2.1 * t),
                         np.pi + 0.4 * np.sin(0.5 * t)], axis=1)
        noisy = true + rng.normal(0.0, sd, true.shape)
        noisy = (noisy + np.pi) % (2 * np.pi) - np.pi  # joint 3 wraps at ±π all the time
        noisy[500:520, 1] = np.nan
        series.append(noisy)
    got = encoder_noise_sd(series)
    assert got == pytest.approx(np.full(3, sd), rel=0.05)
    short = np.zeros((40, 2))
    assert np.isnan(encoder_noise_sd([short])).all()
    with pytest.raises(ValueError, match="joints"):
        encoder_noise_sd([np.zeros((100, 2)), np.zeros((100, 3))])


def test_slow_part_of_a_residual() -> None:
    # white noise σ plus a constant offset b per component: the 1 s running mean keeps b and
    # σ/√50 of the noise (50 Hz), not σ
    from deflect_cli.calibration import _slow_part

    rng = np.random.default_rng(3)
    t = np.arange(0.0, 60.0, 0.02)
    sigma, b = 1e-3, 2e-4
    v = b + rng.normal(0.0, sigma, (t.size, 2))
    v[100:140] = np.nan
    expect = math.sqrt(b ** 2 + sigma ** 2 / 50)
    assert _slow_part([v], [t]) == pytest.approx(expect, rel=0.1)
    white = rng.normal(0.0, sigma, v.shape)
    assert _slow_part([white], [t]) == pytest.approx(sigma / math.sqrt(50), rel=0.1)


# ---------------------------------------------------------------------- mis-mount warning
@pytest.mark.slow
def test_mis_mount_statistic_fires_at_5_degrees_and_not_at_the_true_mount(
        arm4_sim: tuple[RobotModel, Simulation],
        arm4_fit: tuple[Recording, CalibrationResult]) -> None:
    _, sim = arm4_sim
    rec, res = arm4_fit
    robot = RobotModel("arm4", ARM4_JOINTS)
    tp = sim.truth_parameters
    wrong = imu_residual_statistics(robot, rec)  # the configs' identity mounts: 5° off
    for name, st in wrong.items():
        assert st.mis_mounted, name
        assert st.correction_angle_deg == pytest.approx(MOUNT_DEG, abs=0.5)
        assert st.statistic > 10 * st.threshold and st.dof == 3
    true_mounts = {n: v["mount_quat_xyzw"] for n, v in tp["imus"].items()}
    # The true mounts, with the deflection left out of the parameters (compliance 0) and no
    # time offset: the tilt residuals are degrees (the 2–5° bend), yet the test does not fire
    # — the compliances are a nuisance of the test, a bend is not a mount.
    for par in (Parameters(mounts=true_mounts),
                Parameters(mounts=true_mounts, compliance=tp["compliance"],
                           time_offsets_s={n: OFFSET_S for n in true_mounts})):
        right = imu_residual_statistics(robot, rec, par)
        for name, st in right.items():
            assert not st.mis_mounted, (name, st)
            assert st.correction_angle_deg < 0.5 and st.statistic < st.threshold
    # the calibration's own result is not flagged either
    assert not any(s.mis_mounted for s in
                   imu_residual_statistics(robot, rec, res.parameters()).values())
    assert wrong["imu_link2_imu"].tilt_rms_deg > 3.0


# ----------------------------------------------------------------- exact synthetic data
def _synthetic(robot: RobotModel, imus: dict[str, str], *, mount_deg: float = 5.0,
               offset_s: float = 0.015, gain: float = 0.03, duration_s: float = 24.0,
               seed: int = 0, waypoints: tuple[tuple[float, ...], ...] | None = None
               ) -> tuple[Recording, dict[str, np.ndarray], float]:
    """Exact orientations of the bent arm at 100 Hz IMU stamps (its clock offset_s behind),
    rotated by a drifting yaw, with 0.02° of slow noise; θref at 50 Hz ticks with 0.0005 rad.

    Returns the recording, the true mounts and the gain k (every joint's compliance).
    """
    rng = np.random.default_rng(seed)
    settings = SimulateSettings(duration_s=duration_s, waypoints=waypoints)
    traj = reference_trajectory(robot, settings)
    t0 = 1_700_000_000 * NS
    ticks = t0 + np.arange(0, round(duration_s * 50)) * (NS // 50)
    th, _, _ = traj.evaluate((ticks - t0) / NS)
    theta_ref = th + rng.normal(0.0, 0.0005, th.shape)
    off = round(offset_s * NS)
    recs, mounts = [], {}
    for name, frame in imus.items():
        axis = rng.normal(size=3)
        mounts[name] = Rotation.from_rotvec(axis / np.linalg.norm(axis)
                                            * math.radians(mount_deg)).as_quat()
        stamps = t0 + 3_000_000 + np.arange(0, round(duration_s * 100)) * (NS // 100)
        t_true = (stamps - t0) / NS  # sampled at these reference times; stamped off_s behind
        th_i, _, _ = traj.evaluate(t_true)
        q = np.array([robot.frame_pose(x + gain * robot.gravity(x), frame)[1] for x in th_i])
        q = quat.mul(q, mounts[name])
        yaw = 0.4 + 0.01 * t_true  # a 6-axis stage's heading: arbitrary, drifting
        q = quat.mul(np.stack([0 * yaw, 0 * yaw, np.sin(yaw / 2), np.cos(yaw / 2)], 1), q)
        # an attitude stage's error is slow: 0.02° per axis, correlated over ~1 s
        noise = uniform_filter1d(rng.normal(0.0, 1.0, (len(q), 3)), 100, axis=0, mode="wrap")
        noise *= math.radians(0.02) / noise.std()
        q = quat.mul(q, Rotation.from_rotvec(noise).as_quat())
        recs.append(ImuRecording(name, frame, stamps - off, q))
    return Recording(ticks, theta_ref, recs), mounts, gain


@pytest.fixture(scope="module")
def synthetic_fit() -> tuple[RobotModel, Recording, dict[str, np.ndarray], float,
                             CalibrationResult]:
    robot = RobotModel("arm4", ARM4_JOINTS)
    # link1 turns about the vertical only: a tilt sensor on it cannot see a mount rotation
    # about its vertical axis
    rec, mounts, k = _synthetic(robot, {"base": "link1", "upper": "link2_imu",
                                        "elbow": "link3_imu"})
    return robot, rec, mounts, k, calibrate(robot, rec)


def test_a_mount_axis_that_stays_vertical_is_undetermined_and_left_at_the_prior(
        synthetic_fit: tuple[RobotModel, Recording, dict[str, np.ndarray], float,
                             CalibrationResult]) -> None:
    robot, _, mounts, k, res = synthetic_fit
    und = _undetermined(res)
    (ax,) = und["imu.base.mount"]
    true = Rotation.from_quat(mounts["base"])
    up_imu = true.inv().apply([0.0, 0.0, 1.0])  # link1's z is the world's: the IMU's up
    assert ax.direction is not None
    assert abs(float(np.dot(ax.direction, up_imu))) > 0.999
    assert "vertical" in ax.reason and ax.standard_error > 1.0
    # left at the prior (identity) about that axis: the fitted rotation has no part along it
    delta = Rotation.from_quat(res.mount["base"]).as_rotvec()
    assert abs(float(np.dot(delta, ax.direction))) < 1e-9
    # the rest of the mount (the tilt of the IMU) is found: its up agrees with the truth's
    fitted_up = Rotation.from_quat(res.mount["base"]).inv().apply([0.0, 0.0, 1.0])
    assert np.degrees(np.arccos(np.clip(fitted_up @ up_imu, -1, 1))) < 0.1
    # the other IMUs (0.02° of noise): their mounts to a tenth of a degree
    for name in ("upper", "elbow"):
        err = Rotation.from_quat(mounts[name]).inv() * Rotation.from_quat(res.mount[name])
        assert np.degrees(err.magnitude()) < 0.15
    for j in ("link2_pitch_joint", "link3_pitch_joint"):  # within 3 standard errors
        assert abs(res.compliance[j] / k - 1.0) < 3 * res.compliance_se[j] / k, j
        assert res.compliance_se[j] / k < 0.1
    assert res.time_offset_s["elbow"] == pytest.approx(0.015, abs=0.002)
    assert "robot.compliance.link1_yaw_joint" in und  # g = 0
    assert "robot.compliance.link4_pitch_joint" in und  # nothing beyond link3


def test_a_time_offset_is_undetermined_when_nothing_moves() -> None:
    robot = RobotModel("arm4", ARM4_JOINTS)
    rec, _, _ = _synthetic(robot, {"elbow": "link3_imu"}, duration_s=10.0,
                           waypoints=((0.3, 0.8, 0.5, 0.2),))
    prior = replace(rec.imus[0], time_offset_s=0.004)
    res = calibrate(robot, replace(rec, imus=[prior]))
    (u,) = _undetermined(res)["imu.elbow.time_offset"]
    assert "hardly moves" in u.reason and u.standard_error > 0.01
    assert res.time_offset_s["elbow"] == 0.004  # the prior, exactly
    assert math.isnan(res.time_offset_se_s["elbow"])
    assert not res.is_determined("imu.elbow.time_offset")
    assert "imu.elbow.time_offset" not in res.config_fragment(include_undetermined=False)


def test_two_recordings_share_the_parameters(
        synthetic_fit: tuple[RobotModel, Recording, dict[str, np.ndarray], float,
                             CalibrationResult]) -> None:
    robot, rec, mounts, k, one = synthetic_fit
    half = len(rec.stamp_ns) // 2
    a = replace(rec, stamp_ns=rec.stamp_ns[:half], theta_ref=rec.theta_ref[:half])
    b = replace(rec, stamp_ns=rec.stamp_ns[half:], theta_ref=rec.theta_ref[half:])
    two = calibrate(robot, [a, b])
    for name in mounts:
        d = Rotation.from_quat(one.mount[name]).inv() * Rotation.from_quat(two.mount[name])
        # ticks at the cut (a different edge margin) move a mount by less than 0.05°, apart
        # from about an axis the data cannot see (the base IMU's vertical, left at the prior by
        # each fit, which finds that axis anew): measured, the base mounts differed by 0.018°
        # with one BLAS thread and 0.056° with two (another last bit, another path), of which
        # 0.0007° and 0.0023° are not along that axis
        e = d.as_rotvec()
        for ax in _undetermined(one).get(f"imu.{name}.mount", []):
            e = e - float(np.dot(e, ax.direction)) * np.asarray(ax.direction)
        assert np.degrees(np.linalg.norm(e)) < 0.05, (name, np.degrees(d.as_rotvec()))
    assert two.compliance["link2_pitch_joint"] == pytest.approx(
        one.compliance["link2_pitch_joint"], rel=0.05)
    assert len(two.tilt_series["elbow"]) == 2


def test_the_fragment_carries_the_fits_leftover_as_the_filters_uncertainty(
        synthetic_fit: tuple[RobotModel, Recording, dict[str, np.ndarray], float,
                             CalibrationResult]) -> None:
    # κw = 1/(2σ²) from each encoder's noise (capped where an encoder shows almost none; the
    # config's own where there were too few ticks to tell), κv raised to the largest, and a
    # tilt error state per IMU of twice its slow residual and mount standard error combined —
    # except on an IMU the config gives a mount error state (the two exclude each other)
    from deflect_cli.config import build_config
    from deflect_cli.pipeline.calibrate import (
        DEVIATION_VARIANCE_FACTOR,
        MIN_ENCODER_SD_RAD,
        TILT_BIAS_TIME_S,
        TILT_STATE_FACTOR,
        CalibrateResult,
    )

    robot, _, _, _, res = synthetic_fit
    frames = {"base": "link1", "upper": "link2_imu", "elbow": "link3_imu"}
    tree = {"robot": {"urdf": "arm4", "joints": list(ARM4_JOINTS)},
            "reference": {"topic": "/joint_states"},
            "imu": [{"name": n, "topic": f"/imu/{n}", "frame": f} for n, f in frames.items()]}
    tree["imu"][1]["mount_sd_deg"] = [0.1, 0.1, 0.1]
    cfg = build_config(tree)
    sd = {ARM4_JOINTS[0]: 1e-7, ARM4_JOINTS[1]: 2e-4, ARM4_JOINTS[2]: 5e-4,
          ARM4_JOINTS[3]: math.nan}
    frag = CalibrateResult(cfg, [], res, {}, {}, sd).fragment()
    cap = 1.0 / (DEVIATION_VARIANCE_FACTOR * MIN_ENCODER_SD_RAD ** 2)
    expect = [cap, 1.0 / (2 * 2e-4 ** 2), 1.0 / (2 * 5e-4 ** 2), cfg.reference.kappa]
    assert DEVIATION_VARIANCE_FACTOR == 2.0
    assert frag["reference.kappa"] == pytest.approx(expect, rel=1e-3)
    assert frag["filter.kappa_system"] == pytest.approx(cap, rel=1e-3)
    assert "imu.upper.tilt_bias_deg" not in frag
    for n in ("base", "elbow"):
        se = np.asarray(res.mount_se_deg[n], dtype=float)
        combined = math.sqrt(res.tilt_slow_deg[n] ** 2 + float(np.mean(se[np.isfinite(se)] ** 2)))
        assert frag[f"imu.{n}.tilt_bias_deg"] == pytest.approx(TILT_STATE_FACTOR * combined,
                                                               rel=2e-3)
        assert frag[f"imu.{n}.tilt_bias_time"] == TILT_BIAS_TIME_S
    # the paper's absolute state keeps its κw and κv: there κw is θref's likelihood given θeff,
    # which the bend widens, and κv a random walk's; the tilt states are written all the same
    absolute = CalibrateResult(cfg.with_overrides([("filter.preset", "paper")]), [], res, {},
                               {}, sd).fragment()
    assert "filter.kappa_system" not in absolute and "reference.kappa" not in absolute
    assert "imu.base.tilt_bias_deg" in absolute


def test_result_as_a_config_fragment(
        synthetic_fit: tuple[RobotModel, Recording, dict[str, np.ndarray], float,
                             CalibrationResult], tmp_path: Path) -> None:
    _, _, _, _, res = synthetic_fit
    frag = res.config_fragment()
    json.dumps(frag)  # plain values
    assert set(frag) == {
        *(f"imu.{n}.{k}" for n in ("base", "upper", "elbow")
          for k in ("mount", "time_offset", "bingham")),
        *(f"robot.compliance.{j}" for j in ARM4_JOINTS),
        *(f"robot.backlash.{j}" for j in ARM4_JOINTS)}
    assert frag["imu.elbow.mount"] == [float(v) for v in res.mount["elbow"]]
    assert frag["robot.compliance.link1_yaw_joint"] == 0.0  # undetermined: the prior
    assert "robot.compliance.link1_yaw_joint" not in res.config_fragment(
        include_undetermined=False)
    assert res.parameter_names[:3] == ("imu.base.mount.x", "imu.base.mount.y",
                                       "imu.base.mount.z")
    P = len(res.parameter_names)
    assert res.covariance.shape == (P, P)
    assert res.iterations > 0 and res.evaluations >= res.iterations and res.cost > 0


# ------------------------------------------------------------------------------ bad input
def test_bad_input_names_the_parameter(
        synthetic_fit: tuple[RobotModel, Recording, dict[str, np.ndarray], float,
                             CalibrationResult]) -> None:
    robot, rec, _, _, _ = synthetic_fit
    imu = rec.imus[0]
    cases = [
        (replace(rec, theta_ref=rec.theta_ref[:, :3]), "theta_ref"),
        (replace(rec, theta_ref=np.where(np.arange(len(rec.stamp_ns))[:, None] == 5, np.nan,
                                         rec.theta_ref)), "theta_ref"),
        (replace(rec, stamp_ns=rec.stamp_ns[::-1].copy()), "stamp_ns"),
        (replace(rec, stamp_ns=rec.stamp_ns.astype(float)), "stamp_ns"),
        (replace(rec, imus=[replace(imu, quat_xyzw=imu.quat_xyzw[:, :3])]), "quat_xyzw"),
        (replace(rec, imus=[replace(imu, frame="no_such_frame")]), "frame"),
        (replace(rec, imus=[imu, imu]), "imus"),
        (replace(rec, imus=[replace(imu, mount=(0.0, 0.0, 0.0, 0.0))]), "mount"),
        (replace(rec, imus=[replace(imu, bingham=(-1.0, -1.0, 0.0, 1.0))]), "bingham"),
        (replace(rec, imus=[], markers=[MarkerRecording("m", "grasp_point",
                                                        np.zeros((3, 3)))]), "position"),
        (replace(rec, imus=[], markers=[]), "nothing to calibrate"),
    ]
    for bad, word in cases:
        with pytest.raises(ValueError, match=word):
            calibrate(robot, bad)
    with pytest.raises(ValueError, match="frame"):  # the same IMU on another frame
        calibrate(robot, [rec, replace(rec, imus=[replace(imu, frame="link2_imu")])])
    with pytest.raises(ValueError, match="recordings"):
        calibrate(robot, [])
    for field, value in (("loss", "l2"), ("robust_scale", 0.0), ("noise_iterations", -1),
                         ("jackknife_block_s", -1.0), ("accel_bias_sigma_g", 0.0)):
        with pytest.raises(ValueError, match=field):
            CalibrationSettings(**{field: value})
    with pytest.raises(ValueError, match="compliance"):
        imu_residual_statistics(robot, rec, Parameters(compliance={"nope": 1.0}))
    with pytest.raises(ValueError, match="alpha"):
        imu_residual_statistics(robot, rec, alpha=2.0)


def test_a_pose_marker_alone_gives_the_compliances_and_both_covariances() -> None:
    # exact poses of arm4's grasp point at θeff, 2 mm and 0.005 rad (per axis) of white noise,
    # every fifth tick missing; no IMU
    robot = RobotModel("arm4", ARM4_JOINTS)
    rng = np.random.default_rng(3)
    traj = reference_trajectory(robot, SimulateSettings(duration_s=30.0))
    ticks = 1_700_000_000 * NS + np.arange(0, 1500) * (NS // 50)
    th, _, _ = traj.evaluate((ticks - ticks[0]) / NS)
    k = 0.03
    poses = [robot.frame_pose(x + k * robot.gravity(x), "grasp_point") for x in th]
    pos = np.array([p for p, _ in poses]) + rng.normal(0.0, 0.002, (len(th), 3))
    q = quat.mul(np.array([q for _, q in poses]),
                 Rotation.from_rotvec(rng.normal(0.0, 0.005, (len(th), 3))).as_quat())
    pos[::5] = np.nan
    q[::5] = np.nan
    rec = Recording(ticks, th + rng.normal(0.0, 0.0005, th.shape), (),
                    [MarkerRecording("ee", "grasp_point", pos, q)])
    res = calibrate(robot, rec)
    np.testing.assert_allclose(np.diag(res.marker_covariance["ee"]), 0.002**2, rtol=0.1)
    np.testing.assert_allclose(np.diag(res.marker_rotation_covariance["ee"]), 0.005**2,
                               rtol=0.1)
    assert res.compliance["link2_pitch_joint"] / k == pytest.approx(1.0, abs=0.03)
    assert res.statistics["marker.ee"].count == len(ticks) - len(ticks[::5])
    assert res.mount == {} and res.config_fragment()["marker.ee.covariance"][0][0] > 0
