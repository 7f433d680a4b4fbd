"""Tests of the Madgwick stage (deflect_cli.attitude.madgwick) against ahrs and known motions."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from deflect_cli import quat
from deflect_cli.attitude.madgwick import MadgwickSettings, madgwick
from deflect_cli.series import ImuSeries

G = 9.80665
DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
FUSION_CSV = DATA / "fusion" / "sensor_data.csv"


def ahrs_reference(imu: ImuSeries, gain: float, q0_xyzw: np.ndarray) -> np.ndarray:
    """ahrs' Madgwick.updateIMU run sample by sample with each sample's Δt; (T, 4) xyzw."""
    ahrs_filters = pytest.importorskip("ahrs.filters")
    f = ahrs_filters.Madgwick(gain=gain)
    dt = np.diff(imu.stamp_ns).astype(np.float64) * 1e-9
    Q = np.empty((len(imu), 4))
    Q[0] = quat.xyzw_to_wxyz(q0_xyzw)
    for t in range(1, len(imu)):
        Q[t] = f.updateIMU(Q[t - 1], imu.gyro[t], imu.accel[t], dt=dt[t - 1])
    return quat.wxyz_to_xyzw(Q)


def max_quat_diff(a: np.ndarray, b: np.ndarray) -> float:
    """Max abs component difference after aligning signs (q and -q are the same rotation)."""
    sign = np.where(np.sum(a * b, axis=-1, keepdims=True) < 0, -1.0, 1.0)
    return float(np.max(np.abs(a - sign * b)))


def gravity_in_imu(q_xyzw: np.ndarray) -> np.ndarray:
    """World up expressed in IMU axes, R(q)ᵀ e_z, for (T, 4) orientations."""
    return quat.rotate(quat.conj(q_xyzw), np.array([0.0, 0.0, 1.0]))


def synthetic_motion(T: int = 3000, seed: int = 0) -> ImuSeries:
    """A wobbling IMU: smooth non-zero rates, gravity plus noise, irregular 5–15 ms steps."""
    rng = np.random.default_rng(seed)
    dt_ns = rng.integers(5_000_000, 15_000_000, size=T - 1)
    stamp = np.concatenate([[1_000_000_000], 1_000_000_000 + np.cumsum(dt_ns)]).astype(np.int64)
    t = (stamp - stamp[0]) * 1e-9
    gyro = np.stack([0.8 * np.sin(1.3 * t), 0.5 * np.cos(0.7 * t), 0.3 * np.sin(0.4 * t + 1)], 1)
    gyro += rng.normal(0.0, 0.01, gyro.shape)
    tilt = Rotation.from_euler("xy", np.stack([0.4 * np.sin(0.5 * t), 0.3 * np.cos(0.3 * t)], 1))
    accel = tilt.inv().apply([0.0, 0.0, G]) + rng.normal(0.0, 0.2, (T, 3))
    return ImuSeries(stamp, gyro, accel)


def test_matches_ahrs_sample_by_sample_synthetic() -> None:
    imu = synthetic_motion()
    for gain in (0.033, 0.2):
        poses, counts = madgwick(imu, MadgwickSettings(gain=gain))
        ref = ahrs_reference(imu, gain, poses.quat_xyzw[0])
        assert max_quat_diff(poses.quat_xyzw, ref) < 1e-9
        assert counts.read == counts.kept == len(imu) and counts.dropped == {}


def load_fusion_csv() -> ImuSeries:
    if not FUSION_CSV.is_file():
        pytest.skip(f"real IMU data not available at {FUSION_CSV} (no ../shared/data checkout)")
    with FUSION_CSV.open() as fh:
        header = fh.readline().strip().split(",")
    data = np.loadtxt(FUSION_CSV, delimiter=",", skiprows=1)
    col = {name: i for i, name in enumerate(header)}
    gyro = np.radians(data[:, [col[f"Gyroscope {a} (deg/s)"] for a in "XYZ"]])
    accel = data[:, [col[f"Accelerometer {a} (g)"] for a in "XYZ"]] * G
    stamp = np.round(data[:, col["Time (s)"]] * 1e9).astype(np.int64)
    return ImuSeries(stamp, gyro, accel)


def test_matches_ahrs_on_real_recording() -> None:
    imu = load_fusion_csv()
    assert len(imu) > 13000
    poses, counts = madgwick(imu)
    assert counts.dropped == {}  # irregular dt (7.6–30 ms) but no gaps
    ref = ahrs_reference(imu, 0.033, poses.quat_xyzw[0])
    assert max_quat_diff(poses.quat_xyzw, ref) < 1e-9
    assert np.isnan(poses.position).all()
    np.testing.assert_array_equal(poses.stamp_ns, imu.stamp_ns)


def test_initial_orientation_is_ahrs_acc2q_of_the_mean() -> None:
    orientation = pytest.importorskip("ahrs.common.orientation")
    rng = np.random.default_rng(3)
    T = 30
    accel = np.array([1.5, -2.0, 9.0]) + rng.normal(0.0, 0.3, (T, 3))
    imu = ImuSeries(np.arange(T, dtype=np.int64) * 10_000_000, np.full((T, 3), 0.01), accel)
    poses, _ = madgwick(imu, MadgwickSettings(init_samples=7))
    expected = quat.wxyz_to_xyzw(orientation.acc2q(accel[:7].mean(axis=0)))
    assert max_quat_diff(poses.quat_xyzw[0], expected) < 1e-12


def test_static_tilt_converges_to_gravity_direction() -> None:
    # The first samples read level (the filter starts upright), then the IMU reads a known tilt
    # without any rotation rate: only the gradient step can bring the estimate there.
    tilt = Rotation.from_euler("xy", [np.radians(25.0), np.radians(-40.0)])
    T = 6000  # 60 s at 100 Hz
    accel = np.tile(tilt.inv().apply([0.0, 0.0, G]), (T, 1))
    accel[:10] = [0.0, 0.0, G]
    imu = ImuSeries(np.arange(T, dtype=np.int64) * 10_000_000, np.zeros((T, 3)), accel)
    poses, _ = madgwick(imu, MadgwickSettings(gain=0.1))
    up = gravity_in_imu(poses.quat_xyzw)
    truth = accel[-1] / np.linalg.norm(accel[-1])
    assert np.degrees(np.arccos(np.clip(up[11] @ truth, -1, 1))) > 30.0
    err = np.degrees(np.arccos(np.clip(up[-1] @ truth, -1.0, 1.0)))
    assert err < 0.5


def test_static_tilt_from_initialisation() -> None:
    tilt = Rotation.from_euler("xy", [np.radians(-60.0), np.radians(15.0)])
    T = 500
    accel = np.tile(tilt.inv().apply([0.0, 0.0, G]), (T, 1))
    imu = ImuSeries(np.arange(T, dtype=np.int64) * 5_000_000, np.zeros((T, 3)), accel)
    poses, _ = madgwick(imu)
    up = gravity_in_imu(poses.quat_xyzw)
    truth = accel[0] / G
    assert np.degrees(np.arccos(np.clip(up @ truth, -1.0, 1.0))).max() < 0.5


def test_pure_yaw_rate_is_tracked() -> None:
    rate = 0.5  # rad/s about the vertical, IMU level
    T = 1001
    stamp = np.arange(T, dtype=np.int64) * 10_000_000
    gyro = np.tile([0.0, 0.0, rate], (T, 1))
    accel = np.tile([0.0, 0.0, G], (T, 1))
    poses, _ = madgwick(ImuSeries(stamp, gyro, accel))
    yaw = Rotation.from_quat(poses.quat_xyzw).as_euler("xyz")[:, 2]
    t = stamp * 1e-9
    expected = (rate * t + np.pi) % (2 * np.pi) - np.pi
    # Euler integration with renormalisation: ~(ωΔt)³/12 per step, 1e-5 rad over 10 s.
    assert np.max(np.abs(yaw - expected)) < 1e-4
    assert np.max(np.abs(gravity_in_imu(poses.quat_xyzw) - [0.0, 0.0, 1.0])) < 1e-12


def test_gap_reinitialises_and_is_counted() -> None:
    T = 400
    stamp = np.arange(T, dtype=np.int64) * 10_000_000
    stamp[200:] += 2_000_000_000  # a 2 s hole in the stream
    stamp[300:] -= 10_000_000  # a duplicated stamp (Δt = 0) at sample 300
    gyro = np.tile([0.0, 0.0, 1.0], (T, 1))  # yaw turns: 2 rad before the gap
    tilt_after = Rotation.from_euler("x", np.radians(30.0))
    accel = np.tile([0.0, 0.0, G], (T, 1))
    accel[200:] = tilt_after.inv().apply([0.0, 0.0, G])
    poses, counts = madgwick(ImuSeries(stamp, gyro, accel), MadgwickSettings(max_gap_s=0.5))
    assert counts.dropped == {"reinit_after_gap": 1, "reinit_after_nonpositive_dt": 1}
    assert counts.read == counts.kept == T
    eul = Rotation.from_quat(poses.quat_xyzw).as_euler("xyz")
    assert abs(eul[199, 2]) > 1.0  # yaw had turned before the gap
    # At the gap the filter restarts from the accelerometer: tilt of the new samples, yaw 0.
    assert max_quat_diff(poses.quat_xyzw[200], tilt_after.as_quat()) < 1e-12
    assert max_quat_diff(poses.quat_xyzw[300], tilt_after.as_quat()) < 1e-12
    assert abs(eul[299, 2]) > 0.5


def test_gain_is_honoured() -> None:
    imu = synthetic_motion(T=1000, seed=5)
    a, _ = madgwick(imu, MadgwickSettings(gain=0.01))
    b, _ = madgwick(imu, MadgwickSettings(gain=0.3))
    assert max_quat_diff(a.quat_xyzw, b.quat_xyzw) > 1e-3
    c, _ = madgwick(imu, MadgwickSettings(gain=0.0))  # gyro integration only
    assert max_quat_diff(c.quat_xyzw, a.quat_xyzw) > 1e-4


def test_zero_acceleration_samples_do_not_produce_nan() -> None:
    imu = synthetic_motion(T=800, seed=7)
    accel = imu.accel.copy()
    accel[[0, 3, 100, 101, 102, 500]] = 0.0
    imu = ImuSeries(imu.stamp_ns, imu.gyro, accel)
    poses, _ = madgwick(imu)
    assert np.isfinite(poses.quat_xyzw).all()
    np.testing.assert_allclose(np.linalg.norm(poses.quat_xyzw, axis=1), 1.0, atol=1e-12)
    # ahrs also skips the correction step for a zero acceleration: still the same filter.
    ref = ahrs_reference(imu, 0.033, poses.quat_xyzw[0])
    assert max_quat_diff(poses.quat_xyzw, ref) < 1e-9


def test_all_zero_initial_window_starts_at_identity() -> None:
    T = 20
    imu = ImuSeries(np.arange(T, dtype=np.int64) * 10_000_000, np.zeros((T, 3)),
                    np.zeros((T, 3)))
    poses, _ = madgwick(imu, MadgwickSettings(init_samples=5))
    np.testing.assert_allclose(poses.quat_xyzw, np.tile([0.0, 0.0, 0.0, 1.0], (T, 1)))


def test_empty_series() -> None:
    empty = ImuSeries(np.empty(0, dtype=np.int64), np.empty((0, 3)), np.empty((0, 3)))
    poses, counts = madgwick(empty)
    assert len(poses) == 0 and poses.quat_xyzw.shape == (0, 4)
    assert counts.read == 0


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [({"gain": -0.1}, "gain"), ({"gain": float("nan")}, "gain"), ({"init_samples": 0},
     "init_samples"), ({"init_samples": 2.5}, "init_samples"), ({"max_gap_s": 0.0}, "max_gap_s")],
)
def test_bad_settings_name_the_parameter(kwargs: dict[str, float], name: str) -> None:
    with pytest.raises(ValueError, match=name):
        MadgwickSettings(**kwargs)  # type: ignore[arg-type]


def test_bad_input_names_the_array() -> None:
    stamp = np.arange(5, dtype=np.int64)
    with pytest.raises(ValueError, match="imu.gyro"):
        madgwick(ImuSeries(stamp, np.zeros((4, 3)), np.zeros((5, 3))))
    with pytest.raises(ValueError, match="imu.accel"):
        madgwick(ImuSeries(stamp, np.zeros((5, 3)), np.zeros((5, 2))))
    acc = np.zeros((5, 3))
    acc[2, 1] = np.nan
    with pytest.raises(ValueError, match="imu.accel: non-finite values at sample 2"):
        madgwick(ImuSeries(stamp, np.zeros((5, 3)), acc))
    with pytest.raises(ValueError, match="imu.stamp_ns"):
        madgwick(ImuSeries(stamp.astype(float), np.zeros((5, 3)), np.zeros((5, 3))))  # type: ignore[arg-type]
