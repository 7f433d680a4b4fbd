"""Batched forward kinematics and gravity against Pinocchio itself (reference: Pinocchio's
framesForwardKinematics / computeGeneralizedGravity on the same URDF, to 1e-10)."""

from __future__ import annotations

from importlib import metadata
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from deflect_cli.errors import ModelError
from deflect_cli.kinematics import RobotModel, shipped_robots

from .conftest import ARM4_JOINTS, shared_data


def _erd_urdf(rel: str) -> Path:
    """A URDF of the example-robot-data package (a data-only wheel: found through its files)."""
    try:
        files = metadata.files("example-robot-data") or []
    except metadata.PackageNotFoundError:
        pytest.skip("example-robot-data is not installed (pip install '.[test]')")
    for f in files:
        if str(f).endswith(rel):
            return Path(str(f.locate()))
    pytest.skip(f"example-robot-data has no {rel}")


def _pin_reference(robot: RobotModel, theta: np.ndarray, frames: list[str]):
    """Positions and w>=0 quaternions straight from pinocchio.framesForwardKinematics."""
    data = robot.model.createData()
    pin.framesForwardKinematics(robot.model, data, robot.q_full(theta))
    pos, quat = [], []
    for f in frames:
        M = data.oMf[robot.model.getFrameId(f)]
        q = pin.Quaternion(M.rotation).coeffs().copy()
        pos.append(M.translation.copy())
        quat.append(q if q[3] >= 0 else -q)
    return np.array(pos), np.array(quat)


def _check_against_pinocchio(robot: RobotModel, frames: list[str], seed: int) -> None:
    rng = np.random.default_rng(seed)
    # beyond ±π on purpose: the kernel wraps, Pinocchio takes the raw angle
    x = rng.uniform(-2 * np.pi, 2 * np.pi, size=(64, robot.m))
    pos, quat = robot.batched_fk(frames)(x)
    assert pos.shape == (64, len(frames), 3) and quat.shape == (64, len(frames), 4)
    for i in range(x.shape[0]):
        p_ref, q_ref = _pin_reference(robot, x[i], frames)
        np.testing.assert_allclose(pos[i], p_ref, rtol=0, atol=1e-10)
        # w >= 0 fixes the sign except at w == 0 exactly; compare up to sign to be safe there
        for k in range(len(frames)):
            d = min(np.abs(quat[i, k] - q_ref[k]).max(), np.abs(quat[i, k] + q_ref[k]).max())
            assert d < 1e-10
    assert np.all(quat[..., 3] >= 0)


def test_arm4_fk_matches_pinocchio(arm4):
    _check_against_pinocchio(arm4, ["link2_imu", "link3_imu", "grasp_point", "link1"], 0)


def test_ur5_fk_matches_pinocchio():
    path = _erd_urdf("ur_description/urdf/ur5_robot.urdf")
    joints = ["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint",
              "wrist_2_joint", "wrist_3_joint"]
    robot = RobotModel(path, joints)
    _check_against_pinocchio(robot, ["tool0", "forearm_link", "ee_link"], 1)


def test_panda_fk_matches_pinocchio_with_held_fingers():
    path = _erd_urdf("panda_description/urdf/panda.urdf")
    joints = [f"panda_joint{i}" for i in range(1, 8)]
    # the prismatic fingers are not in the state: held at a given opening
    robot = RobotModel(path, joints, hold={"panda_finger_joint1": 0.02})
    _check_against_pinocchio(robot, ["panda_hand", "panda_leftfinger", "panda_link4"], 2)
    data = robot.model.createData()
    q = robot.q_full(np.zeros(7))
    assert q[robot.model.joints[robot.model.getJointId("panda_finger_joint1")].idx_q] == 0.02
    del data


def test_subset_state_holds_other_joints(arm4):
    robot = RobotModel("arm4", ["link2_pitch_joint", "link3_pitch_joint"],
                       hold={"link1_yaw_joint": 0.7, "link4_pitch_joint": -0.3})
    x = np.array([[0.4, -0.2]])
    pos, quat = robot.batched_fk(["grasp_point"])(x)
    p_ref, q_ref = _pin_reference(arm4, np.array([0.7, 0.4, -0.2, -0.3]), ["grasp_point"])
    np.testing.assert_allclose(pos[0], p_ref, atol=1e-12)
    np.testing.assert_allclose(quat[0], q_ref, atol=1e-12)


def test_kinova_continuous_joints_from_shared_data():
    path = shared_data("urdf", "kinova.urdf")
    model = pin.buildModelFromUrdf(str(path))
    joints = [n for n in list(model.names)[1:]
              if model.joints[model.getJointId(n)].nq in (1, 2)
              and model.joints[model.getJointId(n)].shortname().startswith("JointModelR")]
    robot = RobotModel(path, joints)
    assert any(model.joints[j].nq == 2 for j in robot._jid), "expected continuous joints"
    _check_against_pinocchio(robot, [model.frames[-1].name], 3)


def test_base_frame(arm4):
    robot = RobotModel("arm4", ARM4_JOINTS, base_frame="base_link")
    x = np.random.default_rng(4).uniform(-3, 3, (8, 4))
    np.testing.assert_allclose(robot.batched_fk(["grasp_point"])(x)[0],
                               arm4.batched_fk(["grasp_point"])(x)[0], atol=1e-12)
    with pytest.raises(ModelError, match="moves with state joint"):
        RobotModel("arm4", ARM4_JOINTS, base_frame="link2").batched_fk(["grasp_point"])


def test_gravity_matches_pinocchio_and_bends_horizontal_arm(arm4):
    theta = np.array([0.3, np.pi / 2, 0.0, 0.0])
    data = arm4.model.createData()
    g_ref = pin.computeGeneralizedGravity(arm4.model, data, arm4.q_full(theta))
    idx = [arm4.model.joints[j].idx_v for j in arm4._jid]
    np.testing.assert_allclose(arm4.gravity(theta), g_ref[idx], atol=1e-12)
    # the sample arm is designed so that 0.033·g bends it by a few degrees when horizontal
    bend = np.degrees(np.abs(0.033 * arm4.gravity(theta)))
    assert 2.0 < bend[1] < 10.0
    assert np.degrees(np.abs(0.033 * arm4.gravity(np.zeros(4)))).max() < 0.01


def test_threads_get_their_own_pinocchio_workspace(arm4):
    # `run` fits its mount check on a thread beside the filter: poses and gravity torques
    # computed on two threads at once are each thread's own
    import threading

    rng = np.random.default_rng(3)
    postures = [rng.uniform(-2, 2, (200, 4)) for _ in range(2)]
    expected = [[(arm4.gravity(t), arm4.frame_pose(t, "grasp_point")[0]) for t in p]
                for p in postures]
    got: list[list] = [[], []]
    datas = [None, None]
    start = threading.Barrier(2)

    def work(i):
        start.wait()
        datas[i] = arm4.data
        got[i] = [(arm4.gravity(t), arm4.frame_pose(t, "grasp_point")[0]) for t in postures[i]]

    threads = [threading.Thread(target=work, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert datas[0] is not datas[1] and datas[0] is not arm4.data
    for i in range(2):
        for (g, p), (g_ref, p_ref) in zip(got[i], expected[i], strict=True):
            np.testing.assert_array_equal(g, g_ref)
            np.testing.assert_array_equal(p, p_ref)


def test_errors_name_the_joint():
    assert "arm4" in shipped_robots()
    with pytest.raises(ModelError, match="'nope' is not a joint"):
        RobotModel("arm4", ["nope"])
    with pytest.raises(ModelError, match="neither a URDF file nor a shipped robot"):
        RobotModel("no_such_robot", ["a"])
    path = _erd_urdf("panda_description/urdf/panda.urdf")
    with pytest.raises(ModelError, match="revolute and continuous joints only"):
        RobotModel(path, ["panda_joint1", "panda_finger_joint1"])
    # the joint's type in words, not Pinocchio's short name ("a PY joint")
    with pytest.raises(ModelError, match=r"'panda_finger_joint1' is a prismatic \(along y\) "
                                         r"joint.*robot\.hold"):
        RobotModel(path, ["panda_finger_joint1"])


def test_configurations_velocities_and_gravities_row_by_row(arm4):
    rng = np.random.default_rng(8)
    theta = rng.uniform(-np.pi, np.pi, size=(20, arm4.m))
    rates = rng.normal(size=(20, arm4.m))
    q, v = arm4.configurations(theta), arm4.velocities(rates)
    assert q.shape == (20, arm4.model.nq) and v.shape == (20, arm4.model.nv)
    # q_full is row 0 of configurations: checked through Pinocchio's own FK at each row against
    # the compiled FK kernel (tested against Pinocchio elsewhere); the gravity rows against
    # Pinocchio's inverse dynamics at rest (RNEA with zero rates and accelerations, another of
    # its algorithms than computeGeneralizedGravity), read at each joint's own velocity index
    fk = arm4.batched_fk(["grasp_point"])
    p_kernel = fk(theta)[0][:, 0]
    data = arm4.model.createData()
    fid = arm4.model.getFrameId("grasp_point")
    for k in range(20):
        pin.framesForwardKinematics(arm4.model, data, q[k])
        np.testing.assert_allclose(data.oMf[fid].translation, p_kernel[k], atol=1e-12)
    iv = [arm4.model.joints[arm4.model.getJointId(j)].idx_v for j in arm4.joints]
    zero = np.zeros(arm4.model.nv)
    rnea = [pin.rnea(arm4.model, data, q[k], zero, zero)[iv] for k in range(20)]
    np.testing.assert_allclose(arm4.gravities(theta), rnea, rtol=1e-12, atol=1e-12)
    assert np.abs(rnea).max() > 1.0  # loaded postures: a test of something
    np.testing.assert_array_equal(arm4.gravity(theta[3]), arm4.gravities(theta)[3])
    # the velocity index of each state joint, through the bindings (not the cached lists)
    for c, j in enumerate(arm4.joints):
        jm = arm4.model.joints[arm4.model.getJointId(j)]
        assert v[0, jm.idx_v] == rates[0, c]
