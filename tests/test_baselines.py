"""Tests of the baselines (deflect_cli.baselines): naive FK and the paper's direct fusion."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from deflect_cli.baselines import direct_fusion, naive_fk
from deflect_cli.kinematics import RobotModel, resolve_urdf

JOINTS = ("link1_yaw_joint", "link2_pitch_joint", "link3_pitch_joint", "link4_pitch_joint")
IMU_FRAMES = {"imu2": "link2_imu", "imu3": "link3_imu"}
PAIRS = {"link2_pitch_joint": ("base", "imu2"), "link3_pitch_joint": ("imu2", "imu3")}
PITCH = [1, 2]  # columns the IMUs estimate
ARM4_URDF = resolve_urdf("arm4")


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel("arm4", JOINTS)


def drifting_orientations(
    robot: RobotModel, theta: np.ndarray, seed: int = 0, drift: np.ndarray | None = None
) -> dict[str, np.ndarray]:
    """What two 6-axis IMUs would report at ``theta (T, m)``: the model's frame orientations
    turned by a world yaw, ``drift (T,)`` or random, each IMU its own."""
    rng = np.random.default_rng(seed)
    out = {}
    for name, frame in IMU_FRAMES.items():
        q = np.array([robot.frame_pose(th, frame)[1] for th in theta])
        angle = rng.uniform(-np.pi, np.pi, len(theta)) if drift is None else drift
        yaw = Rotation.from_euler("z", np.asarray(angle)[:, None])
        out[name] = (yaw * Rotation.from_quat(q)).as_quat()
    return out


def test_naive_fk_returns_theta_ref() -> None:
    theta_ref = np.arange(12.0).reshape(3, 4)
    out = naive_fk(theta_ref)
    np.testing.assert_array_equal(out, theta_ref)
    assert out is not theta_ref
    with pytest.raises(ValueError, match="theta_ref"):
        naive_fk(np.zeros(4))


def test_yxz_recovers_pitch_joints_with_base_yaw(robot: RobotModel) -> None:
    rng = np.random.default_rng(1)
    T = 200
    theta = np.column_stack([
        rng.uniform(-np.pi, np.pi, T),  # base yaw: cancelled with the IMU drift
        rng.uniform(-2.5, 2.5, T),  # includes horizontal (±π/2) and beyond
        rng.uniform(-2.5, 2.5, T),
        rng.uniform(-1.0, 1.0, T),
    ])
    theta[:5, 1] = [np.pi / 2, -np.pi / 2, 0.0, 1.0, -2.0]
    theta_ref = theta + rng.normal(0.0, 0.1, theta.shape)  # encoders disagree (deflection)
    out = direct_fusion(robot, theta_ref, drifting_orientations(robot, theta), IMU_FRAMES,
                        PAIRS, "yxz")
    np.testing.assert_allclose(out[:, PITCH], theta[:, PITCH], atol=1e-9, rtol=0)
    # joints without IMUs keep the reference
    np.testing.assert_array_equal(out[:, [0, 3]], theta_ref[:, [0, 3]])


def test_xyz_works_for_small_pitch(robot: RobotModel) -> None:
    rng = np.random.default_rng(2)
    T = 100
    theta = np.column_stack([
        rng.uniform(-np.pi, np.pi, T),
        rng.uniform(-0.6, 0.6, T),
        rng.uniform(-0.6, 0.6, T),
        np.zeros(T),
    ])
    out = direct_fusion(robot, theta + 0.05, drifting_orientations(robot, theta, seed=3),
                        IMU_FRAMES, PAIRS, "xyz")
    np.testing.assert_allclose(out[:, PITCH], theta[:, PITCH], atol=1e-9, rtol=0)


def test_xyz_fails_at_horizontal_link2(robot: RobotModel) -> None:
    # link2 horizontal: pitch 90° is the 'xyz' gimbal lock; the yaw (base joint + drift) leaks
    # into the x angle and survives the cancellation (the paper's direct-fusion figure).
    theta = np.array([[0.3, np.pi / 2, 0.4, 0.0], [-0.8, np.pi / 2, -0.3, 0.0],
                      [1.1, -np.pi / 2, 0.5, 0.0]])
    # total yaw (base joint + drift) of 1.2, -1.4 and 2.0 rad
    ori = drifting_orientations(robot, theta, drift=np.array([0.9, -0.6, 0.9]))
    xyz = direct_fusion(robot, theta, ori, IMU_FRAMES, PAIRS, "xyz")
    assert np.all(np.degrees(np.abs(xyz[:, 1] - theta[:, 1])) > 5.0)
    yxz = direct_fusion(robot, theta, ori, IMU_FRAMES, PAIRS, "yxz")
    np.testing.assert_allclose(yxz[:, PITCH], theta[:, PITCH], atol=1e-9, rtol=0)


def test_missing_orientations_fall_back_to_theta_ref(robot: RobotModel) -> None:
    theta = np.array([[0.2, 0.3, -0.4, 0.1]] * 4)
    theta_ref = theta + 0.07
    ori = drifting_orientations(robot, theta)
    ori["imu2"][1] = np.nan
    ori["imu3"][2] = 0.0  # a zero quaternion is missing too
    out = direct_fusion(robot, theta_ref, ori, IMU_FRAMES, PAIRS, "yxz")
    # tick 1: imu2 missing -> both joints that use it fall back
    np.testing.assert_array_equal(out[1], theta_ref[1])
    # tick 2: imu3 missing -> link2 (base, imu2) still estimated, link3 falls back
    assert abs(out[2, 1] - theta[2, 1]) < 1e-9
    assert out[2, 2] == theta_ref[2, 2]
    np.testing.assert_allclose(out[[0, 3]][:, PITCH], theta[[0, 3]][:, PITCH], atol=1e-9)
    # all missing
    nan = {n: np.full((4, 4), np.nan) for n in IMU_FRAMES}
    np.testing.assert_array_equal(
        direct_fusion(robot, theta_ref, nan, IMU_FRAMES, PAIRS, "yxz"), theta_ref)


def test_rotated_imu_mounting_is_accounted_for(tmp_path: Path) -> None:
    # The same arm with both IMUs mounted rotated on their links: the mounting comes from the
    # model (frame placements), the yaw cancellation acts on the links.
    urdf = (tmp_path / "arm4_tilted_imus.urdf")
    text = ARM4_URDF.read_text()
    text = text.replace('<origin xyz="0.03 0 0.25" rpy="0 0 0"/>',
                        '<origin xyz="0.03 0 0.25" rpy="0.4 -0.3 1.1"/>')
    text = text.replace('<origin xyz="0.03 0 0.2" rpy="0 0 0"/>',
                        '<origin xyz="0.03 0 0.2" rpy="-0.2 0.5 -0.7"/>')
    assert text.count('rpy="0.4 -0.3 1.1"') == 1 and text.count('rpy="-0.2 0.5 -0.7"') == 1
    urdf.write_text(text)
    tilted = RobotModel(urdf, JOINTS)
    rng = np.random.default_rng(6)
    T = 50
    theta = np.column_stack([rng.uniform(-3, 3, T), rng.uniform(-2.5, 2.5, T),
                             rng.uniform(-2.5, 2.5, T), np.zeros(T)])
    out = direct_fusion(tilted, np.zeros_like(theta), drifting_orientations(tilted, theta),
                        IMU_FRAMES, PAIRS, "yxz")
    np.testing.assert_allclose(out[:, PITCH], theta[:, PITCH], atol=1e-9, rtol=0)


def test_estimate_takes_the_branch_nearest_theta_ref(robot: RobotModel) -> None:
    theta = np.array([[4.0, 0.5, 0.2, 0.0]])  # base yaw beyond π: irrelevant, cancelled
    theta_ref = theta.copy()
    theta_ref[0, 1] += 2 * np.pi  # an unwrapped encoder reading
    out = direct_fusion(robot, theta_ref, drifting_orientations(robot, theta), IMU_FRAMES,
                        PAIRS, "yxz")
    assert abs(out[0, 1] - theta_ref[0, 1]) < 1e-9


def test_bad_input_names_the_parameter(robot: RobotModel) -> None:
    theta = np.zeros((3, 4))
    ori = drifting_orientations(robot, theta)
    with pytest.raises(ValueError, match="euler"):
        direct_fusion(robot, theta, ori, IMU_FRAMES, PAIRS, "zyx")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="theta_ref"):
        direct_fusion(robot, np.zeros((3, 3)), ori, IMU_FRAMES, PAIRS, "yxz")
    with pytest.raises(ValueError, match="joints: 'nope'"):
        direct_fusion(robot, theta, ori, IMU_FRAMES, {"nope": ("base", "imu2")}, "yxz")
    with pytest.raises(ValueError, match="orientations"):
        direct_fusion(robot, theta, {"imu2": ori["imu2"]}, IMU_FRAMES, PAIRS, "yxz")
    with pytest.raises(ValueError, match="imu_frames"):
        direct_fusion(robot, theta, ori, {"imu2": "link2_imu"}, PAIRS, "yxz")
    with pytest.raises(ValueError, match="imu_frames\\['imu2'\\]"):
        direct_fusion(robot, theta, ori, {"imu2": "nowhere", "imu3": "link3_imu"}, PAIRS, "yxz")
    with pytest.raises(ValueError, match="orientations\\['imu2'\\]"):
        direct_fusion(robot, theta, {"imu2": np.zeros((2, 4)), "imu3": ori["imu3"]},
                      IMU_FRAMES, PAIRS, "yxz")
    with pytest.raises(ValueError, match="does not rotate"):
        direct_fusion(robot, theta, ori, IMU_FRAMES, {"link4_pitch_joint": ("imu2", "imu3")},
                      "yxz")
