"""Tests of the VQF attitude stages (deflect_cli.attitude.vqf).

References: the ``vqf`` package itself (``vqf.VQF.updateBatch`` and ``vqf.offlineVQF`` called
directly on the same uniformly sampled arrays), a resampling written here independently from the
module's definition (per-interval overlaps, scipy's Slerp), known static tilts, the simulator's
true link orientations, and the real recordings of ../shared/data (skipped where absent).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import vqf as vqf_package
from scipy.spatial.transform import Rotation, Slerp

from deflect_cli.attitude.madgwick import madgwick
from deflect_cli.attitude.vqf import VqfSettings, vqf, vqf_offline
from deflect_cli.kinematics import RobotModel
from deflect_cli.series import ImuSeries
from deflect_cli.simulate import SimImu, SimulateSettings, Simulation, simulate
from tests.conftest import ARM4_JOINTS, shared_data

G = 9.80665
STAGES = (vqf, vqf_offline)
ARM4_IMUS = ("link2_imu", "link3_imu")


# ------------------------------------------------------------------------------ helpers
def package_output(gyro: np.ndarray, accel: np.ndarray, ts: float, offline: bool,
                   settings: VqfSettings | None = None) -> np.ndarray:
    """The vqf package's own 6D output on uniformly sampled arrays, xyzw (T, 4)."""
    params = (settings or VqfSettings()).vqf_params()
    gyro = np.ascontiguousarray(gyro, dtype=np.float64)
    accel = np.ascontiguousarray(accel, dtype=np.float64)
    if offline:
        q = vqf_package.offlineVQF(gyro, accel, None, ts, params)["quat6D"]
    else:
        q = vqf_package.VQF(ts, **params).updateBatch(gyro, accel)["quat6D"]
    return np.asarray(q)[:, [1, 2, 3, 0]]  # wxyz -> xyzw, written out here on purpose


def max_quat_diff(a: np.ndarray, b: np.ndarray) -> float:
    """Max abs component difference after aligning signs (q and -q are the same rotation)."""
    sign = np.where(np.sum(a * b, axis=-1, keepdims=True) < 0, -1.0, 1.0)
    return float(np.max(np.abs(a - sign * b)))


def up_in_imu(q_xyzw: np.ndarray) -> np.ndarray:
    """World up in IMU axes, R(q)ᵀ e_z, (T, 3)."""
    return Rotation.from_quat(q_xyzw).inv().apply([0.0, 0.0, 1.0])


def tilt_error_deg(q_est: np.ndarray, q_true: np.ndarray) -> np.ndarray:
    """∠(R_estᵀ e_z, R_trueᵀ e_z): the tilt part of q_est ⊙ q_true⁻¹, yaw excluded (deg)."""
    cos = np.sum(up_in_imu(q_est) * up_in_imu(q_true), axis=-1)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x ** 2)))


def uniform_imu(T: int, rate_hz: float, seed: int = 0) -> ImuSeries:
    """A slowly wobbling IMU, uniform stamps, gravity plus noise."""
    rng = np.random.default_rng(seed)
    period = int(round(1e9 / rate_hz))
    stamp = 5_000_000_000 + np.arange(T, dtype=np.int64) * period
    t = np.arange(T) / rate_hz
    gyro = np.stack([0.3 * np.sin(0.9 * t), 0.2 * np.cos(0.6 * t), 0.1 * np.ones(T)], 1)
    gyro += rng.normal(0.0, 0.005, gyro.shape)
    tilt = Rotation.from_euler("xy", np.stack([0.3 * np.sin(0.4 * t), 0.2 * np.cos(0.3 * t)], 1))
    accel = tilt.inv().apply([0.0, 0.0, G]) + rng.normal(0.0, 0.05, (T, 3))
    return ImuSeries(stamp, gyro, accel)


# ----------------------------------------------------------------------- simulated arm
@pytest.fixture(scope="module")
def arm4_sim() -> tuple[RobotModel, Simulation, SimulateSettings]:
    """arm4, 30 s, IMUs at 100 Hz on link2 and link3, the paper's gain and default noise."""
    robot = RobotModel("arm4", ARM4_JOINTS)
    settings = SimulateSettings(duration_s=30.0, imu_rate_hz=100.0)
    sims = [SimImu(f, f"/imu/{f}", f) for f in ARM4_IMUS]
    return robot, simulate(robot, "/joint_states", sims, [], settings, seed=1), settings


def sim_imu(sim: Simulation, frame: str) -> ImuSeries:
    (stream,) = [s for s in sim.streams if s.frame_id == frame]
    assert isinstance(stream.series, ImuSeries)
    return stream.series


def true_orientations(robot: RobotModel, sim: Simulation, settings: SimulateSettings,
                      imu: ImuSeries, frame: str) -> np.ndarray:
    """FK of the true θeff = θref + k·g(θref) at the IMU frame at each IMU stamp (xyzw).

    θref comes from the simulation's own trajectory; the formula is the simulator's truth.
    """
    assert sim.trajectory is not None
    t = (imu.stamp_ns - settings.start_ns).astype(np.float64) / 1e9
    theta = _theta_eff(robot, sim, t)
    return np.array([robot.frame_pose(th, frame)[1] for th in theta])


def _theta_eff(robot: RobotModel, sim: Simulation, t: np.ndarray) -> np.ndarray:
    """The simulator's truth model: θref + c ⊙ g(θref) + play·side (its truth parameters)."""
    from deflect_cli.simulate import backlash

    assert sim.trajectory is not None
    theta, _, _ = sim.trajectory.evaluate(t)
    c = np.array([sim.truth_parameters["compliance"][j] for j in robot.joints])
    play = np.array([sim.truth_parameters["backlash_rad"][j] for j in robot.joints])
    return np.array([th + c * robot.gravity(th) for th in theta]) + backlash(
        sim.trajectory, t, play)[0]


def test_truth_helper_agrees_with_the_ground_truth_stream(arm4_sim) -> None:
    # The truth used below (θeff at the IMU stamps) must be the simulator's published truth.
    robot, sim, settings = arm4_sim
    js = sim.truth_theta
    t = (js.stamp_ns - settings.start_ns).astype(np.float64) / 1e9
    theta_eff = _theta_eff(robot, sim, t)
    d = (theta_eff - js.position + np.pi) % (2 * np.pi) - np.pi
    assert np.max(np.abs(d)) < 1e-9


@pytest.mark.parametrize("stage", STAGES, ids=lambda s: s.__name__)
def test_equals_vqf_package_on_simulated_imu(arm4_sim, stage) -> None:
    _, sim, _ = arm4_sim
    imu = sim_imu(sim, "link3_imu")
    assert np.unique(np.diff(imu.stamp_ns)).tolist() == [10_000_000]  # uniform 100 Hz
    poses, counts = stage(imu)
    ref = package_output(imu.gyro, imu.accel, 0.01, offline=stage is vqf_offline)
    assert max_quat_diff(poses.quat_xyzw, ref) < 1e-9
    assert counts.read == counts.kept == len(imu) and counts.dropped == {}
    np.testing.assert_array_equal(poses.stamp_ns, imu.stamp_ns)
    assert np.isnan(poses.position).all() and poses.position.shape == (len(imu), 3)
    np.testing.assert_allclose(np.linalg.norm(poses.quat_xyzw, axis=1), 1.0, atol=1e-12)


# Field -> VQFParams key, written out from the package's documentation (VQFParams).
PARAM_NAMES = {
    "tau_acc_s": "tauAcc", "motion_bias_est": "motionBiasEstEnabled",
    "rest_bias_est": "restBiasEstEnabled", "bias_sigma_init_deg_s": "biasSigmaInit",
    "bias_forgetting_time_s": "biasForgettingTime", "bias_clip_deg_s": "biasClip",
    "bias_sigma_motion_deg_s": "biasSigmaMotion",
    "bias_vertical_forgetting_factor": "biasVerticalForgettingFactor",
    "bias_sigma_rest_deg_s": "biasSigmaRest", "rest_min_t_s": "restMinT",
    "rest_filter_tau_s": "restFilterTau", "rest_th_gyr_deg_s": "restThGyr",
    "rest_th_acc": "restThAcc",
}


def test_defaults_are_the_package_defaults_and_fields_map_to_their_params() -> None:
    package = vqf_package.VQF(0.01).params  # the C++ VQFParams defaults
    params = VqfSettings().vqf_params()
    assert set(params) == set(PARAM_NAMES.values())
    for key, value in params.items():
        assert value == package[key], key
    for i, (field, key) in enumerate(PARAM_NAMES.items()):
        value = (not package[key]) if isinstance(package[key], bool) else 0.7 + i
        s = VqfSettings(**{field: value})
        assert vqf_package.VQF(0.01, **s.vqf_params()).params[key] == value, field


@pytest.mark.parametrize("stage", STAGES, ids=lambda s: s.__name__)
def test_settings_reach_the_package(stage) -> None:
    imu = uniform_imu(3000, 200.0)
    s = VqfSettings(tau_acc_s=1.0, rest_bias_est=False, bias_sigma_motion_deg_s=0.3,
                    bias_clip_deg_s=3.0)
    poses, _ = stage(imu, s)
    ref = package_output(imu.gyro, imu.accel, 0.005, stage is vqf_offline, s)
    assert max_quat_diff(poses.quat_xyzw, ref) < 1e-9
    default = package_output(imu.gyro, imu.accel, 0.005, stage is vqf_offline)
    assert max_quat_diff(poses.quat_xyzw, default) > 1e-4


@pytest.mark.parametrize("frame", ARM4_IMUS)
def test_tilt_accuracy_beats_madgwick_on_simulated_arm(arm4_sim, frame) -> None:
    # Measured (benchmarks/attitude_accuracy.py style, this recording, seeds 1-6, RMS / p95 deg):
    #   link2: Madgwick 0.46-0.48 / 1.14-1.22, VQF 0.21-0.36 / 0.34-0.57,
    #          offline VQF 0.07-0.14 / 0.14-0.36
    #   link3: Madgwick 0.72-0.84 / 1.68-2.04, VQF 0.21-0.44 / 0.43-0.73,
    #          offline VQF 0.11-0.18 / 0.21-0.49
    # Worst ratios over those seeds: causal/Madgwick RMS 0.76, p95 0.50; offline/Madgwick RMS
    # 0.30. The bounds below leave room above those worst cases.
    robot, sim, settings = arm4_sim
    imu = sim_imu(sim, frame)
    truth = true_orientations(robot, sim, settings, imu, frame)
    e_mad = tilt_error_deg(madgwick(imu)[0].quat_xyzw, truth)
    e_vqf = tilt_error_deg(vqf(imu)[0].quat_xyzw, truth)
    e_off = tilt_error_deg(vqf_offline(imu)[0].quat_xyzw, truth)
    assert rms(e_vqf) < 0.85 * rms(e_mad)
    assert np.percentile(e_vqf, 95) < 0.6 * np.percentile(e_mad, 95)
    assert rms(e_off) < 0.4 * rms(e_mad)
    assert rms(e_off) < 0.25
    assert rms(e_off) < rms(e_vqf)


# ------------------------------------------------------------------------- conventions
@pytest.mark.parametrize("stage", STAGES, ids=lambda s: s.__name__)
@pytest.mark.parametrize("euler_deg", [(25.0, -40.0, 70.0), (-120.0, 30.0, 0.0),
                                       (175.0, 2.0, -30.0), (0.0, 89.0, 10.0)])
def test_static_tilt_matches_known_rotation(stage, euler_deg) -> None:
    # An IMU at rest with orientation R reads accel R^T (0, 0, g). The stage's R(q) must map
    # IMU axes to world z-up: R(q) = R_z(ψ) R for some ψ, i.e. the same up vector in IMU axes
    # and R(q) R^T a pure rotation about z.
    R = Rotation.from_euler("xyz", euler_deg, degrees=True)
    T = 1500
    rng = np.random.default_rng(4)
    accel = np.tile(R.inv().apply([0.0, 0.0, G]), (T, 1)) + rng.normal(0.0, 0.01, (T, 3))
    gyro = rng.normal(0.0, 0.001, (T, 3))
    imu = ImuSeries(np.arange(T, dtype=np.int64) * 5_000_000, gyro, accel)
    poses, _ = stage(imu)
    err = tilt_error_deg(poses.quat_xyzw[-500:], np.tile(R.as_quat(), (500, 1)))
    assert err.max() < 0.05
    D = (Rotation.from_quat(poses.quat_xyzw[-1]) * R.inv()).as_matrix()
    np.testing.assert_allclose(D[2], [0.0, 0.0, 1.0], atol=1e-3)  # rotation about z only
    # The same convention as the Madgwick stage: equal tilt.
    mad = madgwick(imu)[0].quat_xyzw
    assert tilt_error_deg(poses.quat_xyzw[-1:], mad[-1:])[0] < 0.1


@pytest.mark.parametrize("stage", STAGES, ids=lambda s: s.__name__)
def test_zero_orientation_fields_are_ignored(stage) -> None:
    # A raw IMU's messages carry orientation (0, 0, 0, 0): the stage never reads it.
    imu = uniform_imu(800, 100.0)
    with_zeros = ImuSeries(imu.stamp_ns, imu.gyro, imu.accel, np.zeros((len(imu), 4)))
    a, ca = stage(imu)
    b, cb = stage(with_zeros)
    np.testing.assert_array_equal(a.quat_xyzw, b.quat_xyzw)
    assert ca == cb and np.isfinite(b.quat_xyzw).all()


# --------------------------------------------------------------------- gaps, segments
@pytest.mark.parametrize("stage", STAGES, ids=lambda s: s.__name__)
def test_gap_and_nonpositive_dt_start_fresh_counted_segments(stage) -> None:
    imu = uniform_imu(900, 100.0, seed=2)
    stamp = imu.stamp_ns.copy()
    stamp[300:] += 2_000_000_000  # a 2 s hole in the stream
    stamp[600:] -= 10_000_000  # a duplicated stamp (Δt = 0) at sample 600
    tilt_after = Rotation.from_euler("x", 50.0, degrees=True)  # the IMU was moved in the hole
    accel = imu.accel.copy()
    accel[300:] = tilt_after.inv().apply(accel[300:])
    poses, counts = stage(ImuSeries(stamp, imu.gyro, accel))
    assert counts.read == counts.kept == 900
    assert counts.dropped == {"reinit_after_gap": 1, "reinit_after_nonpositive_dt": 1}
    # Each segment is a fresh filter: the package run on that segment alone.
    for a, b in ((0, 300), (300, 600), (600, 900)):
        ref = package_output(imu.gyro[a:b], accel[a:b], 0.01, stage is vqf_offline)
        assert max_quat_diff(poses.quat_xyzw[a:b], ref) < 1e-12
    np.testing.assert_array_equal(poses.stamp_ns, stamp)


@pytest.mark.parametrize("stage", STAGES, ids=lambda s: s.__name__)
def test_gap_threshold_is_max_gap_s(stage) -> None:
    imu = uniform_imu(400, 100.0)
    stamp = imu.stamp_ns.copy()
    stamp[200:] += 300_000_000  # 0.31 s: a gap only under max_gap_s = 0.2
    moved = ImuSeries(stamp, imu.gyro, imu.accel)
    assert stage(moved)[1].dropped == {}
    assert stage(moved, VqfSettings(max_gap_s=0.2))[1].dropped == {"reinit_after_gap": 1}


@pytest.mark.parametrize("stage", STAGES, ids=lambda s: s.__name__)
def test_lone_samples_get_the_accelerometer_tilt(stage) -> None:
    # Every stamp difference is a gap: each sample is its own segment.
    rng = np.random.default_rng(5)
    R = Rotation.from_quat(rng.normal(size=(6, 4)))
    accel = R.inv().apply([0.0, 0.0, G])
    imu = ImuSeries(np.arange(6, dtype=np.int64) * 2_000_000_000, rng.normal(0, 0.1, (6, 3)),
                    accel)
    poses, counts = stage(imu)
    assert counts.dropped == {"reinit_after_gap": 5}
    assert tilt_error_deg(poses.quat_xyzw, R.as_quat()).max() < 1e-6


def test_empty_series() -> None:
    empty = ImuSeries(np.empty(0, dtype=np.int64), np.empty((0, 3)), np.empty((0, 3)))
    for stage in STAGES:
        poses, counts = stage(empty)
        assert poses.quat_xyzw.shape == (0, 4) and counts.read == counts.kept == 0


# -------------------------------------------------------------------- irregular stamps
def reference_resampled(t: np.ndarray, gyro: np.ndarray, accel: np.ndarray, ts: float
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The module's documented resampling, written independently: grid times (K+1,) s since
    the first stamp, gyro (K+1, 3) and accel (K+1, 3).

    Gyro sample i is the rate over (t[i-1], t[i]], held after the last stamp; grid sample k >= 1
    is the mean rate over (τ[k-1], τ[k]], found by summing each input interval's overlap with
    that grid interval; grid sample 0 is input sample 0. Accel: linear interpolation, held.
    """
    t = t - t[0]
    K = max(1, int(np.ceil(t[-1] / ts - 1e-9)))
    tau = np.arange(K + 1) * ts
    area = np.zeros((K + 1, 3))
    ends = np.append(t, max(t[-1], tau[-1]) + ts)
    rates = np.vstack([gyro[1:], gyro[-1:]])
    for j in range(len(ends) - 1):
        lo, hi = ends[j], ends[j + 1]
        k = max(1, int(lo // ts))
        while k <= K and tau[k - 1] < hi:
            overlap = min(hi, tau[k]) - max(lo, tau[k - 1])
            if overlap > 0.0:
                area[k] += rates[j] * overlap
            k += 1
    grid_gyro = area / ts
    grid_gyro[0] = gyro[0]
    grid_accel = np.stack([np.interp(tau, t, accel[:, c]) for c in range(3)], axis=1)
    return tau, grid_gyro, grid_accel


def reference_irregular(imu: ImuSeries, offline: bool) -> np.ndarray:
    """Package output on the reference grid, slerped (scipy) back to the stamps (xyzw)."""
    t = (imu.stamp_ns - imu.stamp_ns[0]).astype(np.float64) / 1e9
    ts = float(np.median(np.diff(imu.stamp_ns))) / 1e9
    tau, g, a = reference_resampled(t, imu.gyro, imu.accel, ts)
    q = package_output(g, a, ts, offline)
    return Slerp(tau, Rotation.from_quat(q))(t).as_quat()


def load_fusion_csv() -> ImuSeries:
    """The x-io recording in SI units (deg/s -> rad/s, g -> m/s²), stamps from its time column."""
    path = shared_data("fusion", "sensor_data.csv")
    with path.open() as fh:
        header = fh.readline().strip().split(",")
    data = np.loadtxt(path, delimiter=",", skiprows=1)
    col = {name: i for i, name in enumerate(header)}
    gyro = np.radians(data[:, [col[f"Gyroscope {a} (deg/s)"] for a in "XYZ"]])
    accel = data[:, [col[f"Accelerometer {a} (g)"] for a in "XYZ"]] * G
    stamp = np.round(data[:, col["Time (s)"]] * 1e9).astype(np.int64)
    return ImuSeries(stamp, gyro, accel)


@pytest.mark.parametrize("stage", STAGES, ids=lambda s: s.__name__)
def test_equals_vqf_package_on_real_recording_with_uniform_time_base(stage) -> None:
    # The x-io samples on an exactly uniform time base (its median period, 10.07938 ms):
    # no resampling, so the stage must be the package's output on the same arrays.
    imu = load_fusion_csv()
    period_ns = 10_079_380
    uniform = ImuSeries(np.arange(len(imu), dtype=np.int64) * period_ns, imu.gyro, imu.accel)
    poses, counts = stage(uniform)
    ref = package_output(imu.gyro, imu.accel, period_ns / 1e9, stage is vqf_offline)
    assert max_quat_diff(poses.quat_xyzw, ref) < 1e-9
    assert counts.dropped == {}


@pytest.mark.parametrize("stage", STAGES, ids=lambda s: s.__name__)
def test_real_recording_irregular_stamps_are_resampled(stage) -> None:
    # The real stamps: 427 intervals of ¾·Ts and 10 of 3·Ts (7.6 / 30.2 ms) among 10.08 ms
    # ones, no gap. The stage must equal the package run on the independently resampled grid.
    imu = load_fusion_csv()
    d = np.diff(imu.stamp_ns)
    assert d.min() < 7_700_000 and d.max() > 30_000_000  # the premise: irregular stamps
    poses, counts = stage(imu)
    assert counts.dropped == {} and counts.kept == len(imu)
    ref = reference_irregular(imu, offline=stage is vqf_offline)
    assert max_quat_diff(poses.quat_xyzw, ref) < 1e-9
    # Starts at rest: the tilt there is the accelerometer's (within the sensor's noise).
    up = up_in_imu(poses.quat_xyzw[:100])
    acc = imu.accel[:100].mean(axis=0)
    assert np.degrees(np.arccos(np.clip(up @ (acc / np.linalg.norm(acc)), -1, 1))).max() < 1.0


@pytest.mark.parametrize("stage", STAGES, ids=lambda s: s.__name__)
def test_missing_samples_integrate_the_right_angle(arm4_sim, stage) -> None:
    # Dropping 10% of the samples of a simulated recording (the stamps say so) must hardly
    # change the estimate at the kept samples; running the package on the kept samples as if
    # they were uniform (Ts = median) loses 10% of every rotation. Measured on this recording:
    # the stage 0.02° RMS from the full-rate estimate, the naive run 1.2° (offline) to 2.4°.
    _, sim, _ = arm4_sim
    imu = sim_imu(sim, "link3_imu")
    keep = np.random.default_rng(8).random(len(imu)) >= 0.1
    keep[0] = True
    thin = ImuSeries(imu.stamp_ns[keep], imu.gyro[keep], imu.accel[keep])
    full = stage(imu)[0].quat_xyzw[keep]
    e_stage = tilt_error_deg(stage(thin)[0].quat_xyzw, full)
    e_naive = tilt_error_deg(package_output(thin.gyro, thin.accel, 0.01,
                                            stage is vqf_offline), full)
    assert rms(e_stage) < 0.1
    assert rms(e_naive) > 5 * rms(e_stage)


@pytest.mark.parametrize("stage", STAGES, ids=lambda s: s.__name__)
def test_small_jitter_stays_on_the_grid(stage) -> None:
    # Stamps within ±2% of a period of a uniform grid are used as they are (grid_tolerance =
    # 0.05), with the mean period as Ts.
    imu = uniform_imu(2000, 100.0, seed=3)
    jitter = np.random.default_rng(1).integers(-200_000, 200_001, len(imu))
    jittered = ImuSeries(imu.stamp_ns + jitter, imu.gyro, imu.accel)
    poses, _ = stage(jittered)
    st = jittered.stamp_ns
    ts = float(st[-1] - st[0]) / (len(st) - 1) / 1e9
    ref = package_output(imu.gyro, imu.accel, ts, stage is vqf_offline)
    assert max_quat_diff(poses.quat_xyzw, ref) < 1e-9


@pytest.mark.parametrize("stage", STAGES, ids=lambda s: s.__name__)
def test_stamps_without_a_dominant_rate_are_refused(stage) -> None:
    # Half the intervals 2 ms, half 8 ms: every difference is off the median (5 ms) by 60%.
    # (With one 2 ms interval more, the median would be 2 ms and only half the differences
    # would be off it: accepted, and resampled.)
    imu = uniform_imu(1001, 100.0)
    d = np.where(np.arange(1000) % 2 == 0, 2_000_000, 8_000_000)
    stamp = np.concatenate([[0], np.cumsum(d)]).astype(np.int64)
    odd = ImuSeries(stamp, imu.gyro, imu.accel)
    with pytest.raises(ValueError, match=r"imu\.stamp_ns: samples 0\.\.1000 have no dominant"):
        stage(odd)
    poses, _ = stage(odd, VqfSettings(max_irregular_fraction=1.0))  # the user may insist
    assert np.isfinite(poses.quat_xyzw).all()


# ------------------------------------------------------------------- real Phidgets IMU
def load_phidgets() -> ImuSeries:
    """/imu/data_raw of the upside-down Phidgets bag, decoded here with rosbags (the reader
    of deflect_cli.io drops these samples for their zero orientation)."""
    from rosbags.highlevel import AnyReader

    path = shared_data("imu_tools", "phidgets_imu_upside_down.bag")
    stamp, gyro, accel, orientation = [], [], [], []
    with AnyReader([path]) as reader:
        conns = [c for c in reader.connections if c.topic == "/imu/data_raw"]
        for conn, _, raw in reader.messages(connections=conns):
            m: Any = reader.deserialize(raw, conn.msgtype)
            stamp.append(m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec)
            w, a, o = m.angular_velocity, m.linear_acceleration, m.orientation
            gyro.append((w.x, w.y, w.z))
            accel.append((a.x, a.y, a.z))
            orientation.append((o.x, o.y, o.z, o.w))
    return ImuSeries(np.asarray(stamp, dtype=np.int64), np.asarray(gyro), np.asarray(accel),
                     np.asarray(orientation))


@pytest.mark.parametrize("stage", STAGES, ids=lambda s: s.__name__)
def test_phidgets_upside_down(stage) -> None:
    imu = load_phidgets()
    assert len(imu) > 13000 and not np.any(imu.quat_xyzw)  # raw: orientation all zeros
    poses, counts = stage(imu)
    assert counts.kept == len(imu) and counts.dropped == {}
    # Tilt = angle between the IMU's z axis and world up: upside down is ~180°. The
    # accelerometer's mean, (−0.17, −0.09, −9.88) m/s², says 178.9°.
    acc = imu.accel.mean(axis=0)
    tilt_acc = np.degrees(np.arccos(acc[2] / np.linalg.norm(acc)))
    tilt = np.degrees(np.arccos(np.clip(up_in_imu(poses.quat_xyzw)[:, 2], -1.0, 1.0)))
    assert 178.5 < tilt_acc < 179.5
    assert tilt.min() > 177.0
    assert abs(np.median(tilt) - tilt_acc) < 0.5


# -------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(("field", "value"), [
    ("tau_acc_s", 0.0), ("tau_acc_s", float("nan")), ("bias_clip_deg_s", -1.0),
    ("rest_min_t_s", "1.5"), ("motion_bias_est", 1), ("rest_bias_est", "yes"),
    ("max_gap_s", float("inf")), ("grid_tolerance", 0.5), ("max_irregular_fraction", 1.5),
    ("bias_vertical_forgetting_factor", True),
])
def test_settings_are_validated(field, value) -> None:
    with pytest.raises(ValueError, match=f"^{field}: "):
        VqfSettings(**{field: value})


def test_bad_arrays_are_refused() -> None:
    imu = uniform_imu(10, 100.0)
    gyro = imu.gyro.copy()
    gyro[4, 1] = np.nan
    cases = [
        (ImuSeries(imu.stamp_ns.astype(float), imu.gyro, imu.accel), r"imu\.stamp_ns"),
        (ImuSeries(imu.stamp_ns, imu.gyro[:, :2], imu.accel), r"imu\.gyro: must have shape"),
        (ImuSeries(imu.stamp_ns, imu.gyro, imu.accel[:9]), r"imu\.accel: must have shape"),
        (ImuSeries(imu.stamp_ns, gyro, imu.accel), r"imu\.gyro: non-finite values at sample 4"),
    ]
    for stage in STAGES:
        for bad, msg in cases:
            with pytest.raises(ValueError, match=msg):
                stage(bad)
