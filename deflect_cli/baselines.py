"""Baselines the particle filter is compared with: naive FK and the paper's direct fusion.

Role: the paper evaluates its estimate against (a) "Naive FK", the rigid geometric model driven
by the reference joint angles θref ("Estimating Gripper Position From Estimated Effective Joint
Angles"), and (b) "direct fusion" ("Estimating Effective Joint Angles from IMU"), where the
angles of the joints between IMU-carrying links are replaced by the relative rotation of the
links' yaw-cancelled IMU orientations. Both return joint angles; forward kinematics to the
gripper is the caller's (the comparison code's) business.

Conventions: ``theta (T, m)`` in radians, columns in ``robot.joints`` order; quaternions xyzw
(``deflect_cli.quat``); an IMU orientation is the orientation of its frame in a gravity-aligned
world with arbitrary (drifting) yaw, as an attitude stage (:mod:`deflect_cli.attitude`) produces;
Euler sequences are scipy's, lowercase = extrinsic (rotations about the fixed world axes).
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from typing import TYPE_CHECKING, Literal

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:  # imported where used: scipy.spatial (~0.1 s) is not run's to import
    from scipy.spatial.transform import Rotation

from deflect_cli.angles import wrap
from deflect_cli.kinematics import RobotModel

FloatArray = NDArray[np.float64]

BASE = "base"
"""The name that stands for the robot base (identity orientation) in ``joints``."""

_EULER = ("xyz", "yxz")


def naive_fk(theta_ref: np.ndarray) -> FloatArray:
    """The rigid-model baseline: the effective angles are taken to be the reference angles.

    This is the identity, kept explicit so that the comparison treats "Naive FK" like any
    other estimator (its positions follow from the rigid model at these angles).

    Parameters
    ----------
    theta_ref : (T, m) reference joint angles (rad)

    Returns
    -------
    theta : (T, m) float64, a copy of ``theta_ref``
    """
    theta = np.array(theta_ref, dtype=np.float64)
    if theta.ndim != 2:
        raise ValueError(f"theta_ref: must have shape (T, m), got {theta.shape}")
    return theta


def direct_fusion(
    robot: RobotModel,
    theta_ref: np.ndarray,
    orientations: Mapping[str, np.ndarray],
    imu_frames: Mapping[str, str],
    joints: Mapping[str, tuple[str, str]],
    euler: Literal["xyz", "yxz"],
) -> FloatArray:
    """The paper's direct-fusion baseline: joint angles from pairs of IMU orientations.

    Definition, per tick ``t`` and listed joint ``j`` with ``joints[j] = (P, C)``:

    0. Mounting: an IMU frame ``f`` sits on the body of its parent joint with a constant
       rotation ``M_f`` (the frame placement in the model). Each IMU orientation is turned into
       its body's orientation ``q ⊙ M_f⁻¹`` before anything else, so that the yaw cancellation
       acts on the link frame (upright-at-zero, like the paper's robot) whatever the mounting.
       For IMUs aligned with their links (``arm4``) ``M_f`` is the identity.
    1. Yaw cancellation (paper's steps 2–4), for each body: ``(a, b, c) =
       Rotation.from_quat(q).as_euler(euler)`` (extrinsic; ``c`` is the angle about the world
       z axis in both sequences), then ``q' = Rotation.from_euler(euler, (a, b, 0))``.
       ``"base"`` is the identity. With ``"xyz"``, ``q = R_z(c) R_y(b) R_x(a)`` is singular at
       ``b = ±90°`` (a horizontal link): the yaw is then (partly) reported in ``a`` and survives
       the cancellation, so the baseline fails there, as the paper shows; beyond ±90° the pitch
       is folded into ``a = π`` and fails too. With ``"yxz"``, ``q = R_z(c) R_x(b) R_y(a)`` is
       singular only at a ±90° roll, so pitch joints are fine at any angle.
    2. Relative rotation (paper's step 5): ``Δ = q'_P⁻¹ ⊙ q'_C``.
    3. Model comparison: with every state joint at 0 except ``j`` at ``φ``, the model's
       relative rotation of the same two bodies is ``D(φ) = D(0) Rot(w, φ)`` for a fixed unit
       axis ``w`` (the joint axis seen from the child body), derived as
       ``w = Log(D(0)⁻¹ D(1 rad))``. Hence ``φ̂ = Log(D(0)⁻¹ Δ) · w``: the rotation vector of
       the relative rotation, corrected by the zero-posture one and projected on the joint
       axis. For a rotation about ``w`` this is exactly the angle; off-axis residue (the
       gimbal-lock failure, sensor error) is discarded by the projection.
    4. Branch: the estimate is ``θref + wrap(φ̂ − θref)``, i.e. the angle's 2π-representative
       nearest the reference (``deflect_cli.angles.wrap``).

    Joints not in ``joints``, and ticks where an orientation of ``P`` or ``C`` is missing (a
    non-finite or zero row), take ``θref``. The model comparison assumes ``P`` and ``C`` are
    separated by ``j`` only, up to joints about the vertical that step 1 cancels (e.g. a base
    yaw between ``"base"`` and the first IMU); other state joints in between count as at 0.

    Parameters
    ----------
    robot : RobotModel
        the model; its ``joints`` order the columns
    theta_ref : (T, m) reference joint angles (rad)
    orientations : IMU name -> (T, 4) xyzw world orientation of that IMU per tick (NaN rows
        where missing)
    imu_frames : IMU name -> URDF frame the IMU is mounted as
    joints : state joint name -> (parent, child), each an IMU name or ``"base"``
    euler : ``"xyz"`` or ``"yxz"``, the extrinsic sequence used for yaw cancellation

    Returns
    -------
    theta : (T, m) float64 effective joint angles (rad)

    Raises
    ------
    ValueError
        naming the parameter, for wrong shapes, unknown names or a pair the joint cannot move.
    """
    if euler not in _EULER:
        raise ValueError(f"euler: must be one of {', '.join(_EULER)}, got {euler!r}")
    theta = naive_fk(theta_ref)
    T, m = theta.shape
    if m != robot.m:
        raise ValueError(f"theta_ref: must have {robot.m} columns (robot.joints), got {m}")

    used: set[str] = set()
    for jname, pair in joints.items():
        if jname not in robot.joints:
            raise ValueError(f"joints: '{jname}' is not a state joint ({', '.join(robot.joints)})")
        if len(pair) != 2:
            raise ValueError(f"joints['{jname}']: must be a (parent, child) pair, got {pair!r}")
        if pair[0] == pair[1]:
            raise ValueError(f"joints['{jname}']: parent and child are both '{pair[0]}'")
        for imu in pair:
            if imu == BASE:
                continue
            if imu not in orientations:
                raise ValueError(f"joints['{jname}']: IMU '{imu}' has no entry in orientations")
            if imu not in imu_frames:
                raise ValueError(f"joints['{jname}']: IMU '{imu}' has no entry in imu_frames")
            used.add(imu)
    for imu in sorted(used):
        frame = imu_frames[imu]
        if not robot.model.existFrame(frame):
            raise ValueError(f"imu_frames['{imu}']: '{frame}' is not a frame of the robot")
        if np.shape(orientations[imu]) != (T, 4):
            raise ValueError(f"orientations['{imu}']: must have shape ({T}, 4), "
                             f"got {np.shape(orientations[imu])}")

    from scipy.spatial.transform import Rotation

    # Steps 0-1: body orientations, yaw-cancelled, with identity placeholders where missing.
    level: dict[str, tuple[Rotation, NDArray[np.bool_]]] = {
        BASE: (Rotation.identity(T), np.ones(T, dtype=np.bool_))
    }
    for imu in sorted(used):
        level[imu] = _cancel_yaw(np.asarray(orientations[imu], dtype=np.float64),
                                 _mount(robot, imu_frames[imu]), euler)

    zero = np.zeros(m)
    for jname, (parent, child) in joints.items():
        col = robot.joints.index(jname)
        D0 = _model_relative(robot, zero, parent, child, imu_frames)
        one = zero.copy()
        one[col] = 1.0
        w = (D0.inv() * _model_relative(robot, one, parent, child, imu_frames)).as_rotvec()
        wn = float(np.linalg.norm(w))
        if wn < 1e-6:
            raise ValueError(f"joints['{jname}']: moving '{jname}' does not rotate "
                             f"'{child}' relative to '{parent}'")
        w = w / wn
        qp, okp = level[parent]
        qc, okc = level[child]
        ok = okp & okc
        if not ok.any():
            continue
        # Steps 2-3: Δ = q'_P⁻¹ ⊙ q'_C, mounting-corrected, projected on the joint axis.
        delta = D0.inv() * (qp[ok].inv() * qc[ok])
        phi = delta.as_rotvec() @ w
        ref = theta[ok, col]
        theta[ok, col] = ref + wrap(phi - ref)  # step 4
    return theta


def _mount(robot: RobotModel, frame: str) -> Rotation:
    """Rotation ``M_f`` of a frame relative to the body of its parent joint (step 0)."""
    from scipy.spatial.transform import Rotation

    placement = robot.model.frames[robot.model.getFrameId(frame)].placement
    return Rotation.from_matrix(np.asarray(placement.rotation, dtype=np.float64))


def _cancel_yaw(
    q: FloatArray, mount: Rotation, euler: str
) -> tuple[Rotation, NDArray[np.bool_]]:
    """Yaw-cancelled body rotations (T,) (identity where missing), and the (T,) present mask."""
    from scipy.spatial.transform import Rotation

    norm = np.linalg.norm(q, axis=1)
    ok = np.isfinite(q).all(axis=1) & (norm > 0.0)
    filled = np.where(ok[:, None], q, np.array([0.0, 0.0, 0.0, 1.0]))
    body = Rotation.from_quat(filled) * mount.inv()
    with warnings.catch_warnings():
        # At the 'xyz' singularity scipy warns "Gimbal lock detected"; that failure is the
        # documented behaviour of this baseline (the paper's direct-fusion figure), not an
        # error here.
        warnings.filterwarnings("ignore", message="Gimbal lock", category=UserWarning)
        angles = body.as_euler(euler)
    # Both sequences end with z: the last angle is the rotation about the world vertical.
    angles[:, 2] = 0.0
    return Rotation.from_euler(euler, angles), ok


def _model_relative(
    robot: RobotModel, theta: FloatArray, parent: str, child: str, imu_frames: Mapping[str, str]
) -> Rotation:
    """Rotation of ``child``'s body relative to ``parent``'s in the model at ``theta``."""
    from scipy.spatial.transform import Rotation


    def frame_rot(imu: str) -> Rotation:
        if imu == BASE:
            return Rotation.identity()
        frame = imu_frames[imu]
        return Rotation.from_quat(robot.frame_pose(theta, frame)[1]) * _mount(robot, frame).inv()

    return frame_rot(parent).inv() * frame_rot(child)
