"""Robot kinematics: a URDF through Pinocchio, and batched forward kinematics for particles.

The state is an ordered list of revolute or continuous joints; every other joint of the model is
held at a fixed value (its neutral position unless given). Prismatic, planar or floating joints
cannot be state joints: deflect's state lives on the circle (von Mises), so such a joint raises
:class:`~deflect_cli.errors.ModelError`; hold it instead.

Conventions (Pinocchio's): ``q`` is a full Pinocchio configuration (nq), ``theta`` the state
angles (m,), ``x`` particles (N, m). Frame poses are in the model's root frame, or in
``base_frame`` when one is given; quaternions are xyzw with w >= 0 (the paper's Rot).

Why a hand-written kernel: Pinocchio evaluates one configuration per call, so FK for N
particles costs N Python round trips (about 10 µs each). The kernel below composes the same
joint placements and axis rotations for all particles in one compiled loop.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from importlib import resources
from pathlib import Path

import numba
import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from deflect_cli.errors import ModelError

FloatArray = NDArray[np.float64]

_REVOLUTE = {"JointModelRX": (1.0, 0.0, 0.0), "JointModelRY": (0.0, 1.0, 0.0),
             "JointModelRZ": (0.0, 0.0, 1.0)}
_CONTINUOUS = {"JointModelRUBX": (1.0, 0.0, 0.0), "JointModelRUBY": (0.0, 1.0, 0.0),
               "JointModelRUBZ": (0.0, 0.0, 1.0)}
_UNALIGNED = {"JointModelRevoluteUnaligned", "JointModelRevoluteUnboundedUnaligned"}


def shipped_robots() -> list[str]:
    """Names of the robots that ship with deflect (usable as ``robot.urdf``)."""
    folder = resources.files("deflect_cli") / "robots"
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".urdf"))


def resolve_urdf(urdf: str | Path) -> Path:
    """A URDF path, or the name of a shipped robot (``"arm4"``)."""
    path = Path(urdf)
    if path.suffix.lower() == ".urdf" or path.exists():
        if not path.is_file():
            raise ModelError(f"{path}: URDF file not found")
        return path
    shipped = shipped_robots()
    if str(urdf) in shipped:
        return Path(str(resources.files("deflect_cli") / "robots" / f"{urdf}.urdf"))
    raise ModelError(
        f"robot.urdf: '{urdf}' is neither a URDF file nor a shipped robot ({', '.join(shipped)})"
    )


class RobotModel:
    """A Pinocchio model with a chosen ordered state of revolute joints.

    Parameters
    ----------
    urdf : path or shipped robot name
    joints : names of the state joints, in state order
    hold : values (rad or m) for joints not in the state; others sit at their neutral value
    base_frame : frame that positions and orientations are expressed in (default: the root)
    """

    def __init__(
        self,
        urdf: str | Path,
        joints: Sequence[str],
        hold: Mapping[str, float] | None = None,
        base_frame: str | None = None,
    ) -> None:
        self.urdf_path = resolve_urdf(urdf)
        try:
            self.model = pin.buildModelFromUrdf(str(self.urdf_path))
        except (RuntimeError, ValueError) as err:
            raise ModelError(f"{self.urdf_path}: Pinocchio cannot load this URDF: {err}") from err
        self.data = self.model.createData()
        self.joints = tuple(joints)
        if not self.joints:
            raise ModelError("robot.joints: the state needs at least one joint")
        if len(set(self.joints)) != len(self.joints):
            raise ModelError("robot.joints: a joint is listed twice")
        names = list(self.model.names)
        movable = [n for n in names[1:] if self.model.joints[self.model.getJointId(n)].nq > 0]
        self._jid: list[int] = []
        self._axis: list[tuple[float, float, float]] = []
        self._continuous: list[bool] = []
        for name in self.joints:
            if name not in names:
                raise ModelError(
                    f"robot.joints: '{name}' is not a joint of {self.urdf_path.name} "
                    f"(movable joints: {', '.join(movable)})"
                )
            jid = self.model.getJointId(name)
            jm = self.model.joints[jid]
            kind = jm.shortname()
            if kind in _REVOLUTE:
                axis, cont = _REVOLUTE[kind], False
            elif kind in _CONTINUOUS:
                axis, cont = _CONTINUOUS[kind], True
            elif kind in _UNALIGNED:
                a = np.asarray(jm.extract().axis, dtype=float)
                axis, cont = (float(a[0]), float(a[1]), float(a[2])), "Unbounded" in kind
            else:
                raise ModelError(
                    f"robot.joints: '{name}' is a {kind.removeprefix('JointModel')} joint; "
                    "deflect's state holds revolute and continuous joints only (hold it instead)"
                )
            self._jid.append(jid)
            self._axis.append(axis)
            self._continuous.append(cont)
        self.q_hold = pin.neutral(self.model)
        for name, value in (hold or {}).items():
            if name not in names:
                raise ModelError(f"robot.hold: '{name}' is not a joint of {self.urdf_path.name}")
            jid = self.model.getJointId(name)
            jm = self.model.joints[jid]
            if jm.nq == 1:
                self.q_hold[jm.idx_q] = float(value)
            elif jm.nq == 2:
                self.q_hold[jm.idx_q : jm.idx_q + 2] = (np.cos(value), np.sin(value))
            else:
                raise ModelError(f"robot.hold: '{name}' has {jm.nq} coordinates; cannot hold it")
        self.base_frame = base_frame
        if base_frame is not None:
            self._check_frame(base_frame, "robot.base_frame")

    # ----------------------------------------------------------------- single configurations
    @property
    def m(self) -> int:
        return len(self.joints)

    def frame_names(self) -> list[str]:
        return [f.name for f in self.model.frames]

    def _check_frame(self, frame: str, key: str) -> int:
        if not self.model.existFrame(frame):
            raise ModelError(
                f"{key}: '{frame}' is not a frame of {self.urdf_path.name} "
                f"(frames: {', '.join(self.frame_names()[1:])})"
            )
        return int(self.model.getFrameId(frame))

    def q_full(self, theta: Sequence[float] | FloatArray) -> FloatArray:
        """Pinocchio configuration (nq,) for state angles ``theta (m,)``."""
        q = self.q_hold.copy()
        for jid, cont, value in zip(self._jid, self._continuous, theta, strict=True):
            i = self.model.joints[jid].idx_q
            if cont:
                q[i : i + 2] = (np.cos(value), np.sin(value))
            else:
                q[i] = value
        return q

    def velocity_full(self, dtheta: Sequence[float] | FloatArray) -> FloatArray:
        """Pinocchio velocity (nv,) for state joint rates ``dtheta (m,)``; held joints at rest."""
        v = np.zeros(self.model.nv)
        for jid, value in zip(self._jid, dtheta, strict=True):
            v[self.model.joints[jid].idx_v] = value
        return v

    def state_velocity_indices(self) -> list[int]:
        return [int(self.model.joints[j].idx_v) for j in self._jid]

    def gravity(self, theta: Sequence[float] | FloatArray) -> FloatArray:
        """Generalised gravity torque g(θ) of the state joints (N·m), Pinocchio's RNEA at rest."""
        g = pin.computeGeneralizedGravity(self.model, self.data, self.q_full(theta))
        return np.asarray(g[self.state_velocity_indices()], dtype=float)

    def _T_base(self, q: FloatArray) -> pin.SE3:
        if self.base_frame is None:
            return pin.SE3.Identity()
        return self.data.oMf[self.model.getFrameId(self.base_frame)]

    def frame_pose(self, theta: Sequence[float] | FloatArray, frame: str) -> tuple[FloatArray, FloatArray]:
        """Position (3,) and quaternion (4,) of one frame at ``theta`` through Pinocchio."""
        fid = self._check_frame(frame, "frame")
        q = self.q_full(theta)
        pin.framesForwardKinematics(self.model, self.data, q)
        T = self._T_base(q).actInv(self.data.oMf[fid])
        quat = pin.Quaternion(T.rotation).coeffs().copy()
        if quat[3] < 0:
            quat = -quat
        return T.translation.copy(), quat

    def batched_fk(self, frames: Sequence[str]) -> BatchedFK:
        """A compiled forward-kinematics evaluator for ``frames`` over (N, m) particles."""
        return BatchedFK(self, frames)


class BatchedFK:
    """Positions and quaternions of chosen frames for many state vectors at once.

    Call with ``x (N, m)`` to get ``pos (N, F, 3)`` and ``quat (N, F, 4)`` (xyzw, w >= 0) in
    the robot's base frame, F = ``len(frames)`` in the order given.
    """

    def __init__(self, robot: RobotModel, frames: Sequence[str]) -> None:
        model = robot.model
        self.frames = tuple(frames)
        fids = [robot._check_frame(f, "frame") for f in self.frames]
        data = model.createData()
        pin.forwardKinematics(model, data, robot.q_hold)
        col_of = {jid: c for c, jid in enumerate(robot._jid)}
        # Joints that some requested frame hangs from, parents before children (Pinocchio's
        # joint order is already topological).
        needed: set[int] = set()
        for fid in fids:
            j = model.frames[fid].parentJoint
            while j > 0:
                needed.add(j)
                j = model.parents[j]
        chain = sorted(needed)
        pos_in_chain = {j: k for k, j in enumerate(chain)}
        J = len(chain)
        self._parent = np.full(J, -1, dtype=np.int64)
        self._col = np.full(J, -1, dtype=np.int64)
        self._axis = np.zeros((J, 3))
        self._R = np.zeros((J, 3, 3))
        self._t = np.zeros((J, 3))
        for k, j in enumerate(chain):
            p = model.parents[j]
            self._parent[k] = pos_in_chain.get(p, -1)
            if j in col_of:
                c = col_of[j]
                self._col[k] = c
                self._axis[k] = robot._axis[c]
                M = model.jointPlacements[j]
            else:  # held joint: its whole motion is a constant placement
                M = data.liMi[j]
            self._R[k] = M.rotation
            self._t[k] = M.translation
        F = len(fids)
        self._fparent = np.full(F, -1, dtype=np.int64)
        self._fR = np.zeros((F, 3, 3))
        self._ft = np.zeros((F, 3))
        for i, fid in enumerate(fids):
            fr = model.frames[fid]
            self._fparent[i] = pos_in_chain.get(fr.parentJoint, -1)
            self._fR[i] = fr.placement.rotation
            self._ft[i] = fr.placement.translation
        # Root transform: inverse pose of the base frame, which must not move with the state.
        self._R0 = np.eye(3)
        self._t0 = np.zeros(3)
        if robot.base_frame is not None:
            bid = model.getFrameId(robot.base_frame)
            j = model.frames[bid].parentJoint
            while j > 0:
                if j in col_of:
                    raise ModelError(
                        f"robot.base_frame: '{robot.base_frame}' moves with state joint "
                        f"'{model.names[j]}'; choose a frame fixed to the root"
                    )
                j = model.parents[j]
            pin.framesForwardKinematics(model, data, robot.q_hold)
            Tinv = data.oMf[bid].inverse()
            self._R0 = Tinv.rotation.copy()
            self._t0 = Tinv.translation.copy()
        self.m = robot.m

    def __call__(self, x: FloatArray) -> tuple[FloatArray, FloatArray]:
        x = np.ascontiguousarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.m:
            raise ValueError(f"'x' must have shape (N, {self.m}), got {x.shape}")
        N = x.shape[0]
        F = len(self.frames)
        pos = np.empty((N, F, 3))
        quat = np.empty((N, F, 4))
        _fk_kernel(x, self._parent, self._col, self._axis, self._R, self._t, self._fparent,
                   self._fR, self._ft, self._R0, self._t0, pos, quat)
        return pos, quat


@numba.njit(cache=True, fastmath=False)
def _fk_kernel(x, parent, col, axis, Rj, tj, fparent, fR, ft, R0, t0, pos, quat):  # type: ignore[no-untyped-def]
    N = x.shape[0]
    J = parent.shape[0]
    F = fparent.shape[0]
    Ro = np.empty((J, 3, 3))  # oMi rotation of each chain joint
    to = np.empty((J, 3))
    A = np.empty((3, 3))
    B = np.empty((3, 3))
    for n in range(N):
        for k in range(J):
            p = parent[k]
            # parent pose (universe = root transform)
            if p < 0:
                for a in range(3):
                    for b in range(3):
                        A[a, b] = R0[a, b]
                PR = A
                pt0, pt1, pt2 = t0[0], t0[1], t0[2]
            else:
                PR = Ro[p]
                pt0, pt1, pt2 = to[p, 0], to[p, 1], to[p, 2]
            # placement rotation times the joint's own rotation about its axis (Rodrigues)
            c = col[k]
            if c >= 0:
                th = x[n, c]
                s = np.sin(th)
                co = np.cos(th)
                v = 1.0 - co
                ux, uy, uz = axis[k, 0], axis[k, 1], axis[k, 2]
                r00 = co + ux * ux * v
                r01 = ux * uy * v - uz * s
                r02 = ux * uz * v + uy * s
                r10 = uy * ux * v + uz * s
                r11 = co + uy * uy * v
                r12 = uy * uz * v - ux * s
                r20 = uz * ux * v - uy * s
                r21 = uz * uy * v + ux * s
                r22 = co + uz * uz * v
                for a in range(3):
                    m0, m1, m2 = Rj[k, a, 0], Rj[k, a, 1], Rj[k, a, 2]
                    B[a, 0] = m0 * r00 + m1 * r10 + m2 * r20
                    B[a, 1] = m0 * r01 + m1 * r11 + m2 * r21
                    B[a, 2] = m0 * r02 + m1 * r12 + m2 * r22
            else:
                for a in range(3):
                    for b in range(3):
                        B[a, b] = Rj[k, a, b]
            for a in range(3):
                Ro[k, a, 0] = PR[a, 0] * B[0, 0] + PR[a, 1] * B[1, 0] + PR[a, 2] * B[2, 0]
                Ro[k, a, 1] = PR[a, 0] * B[0, 1] + PR[a, 1] * B[1, 1] + PR[a, 2] * B[2, 1]
                Ro[k, a, 2] = PR[a, 0] * B[0, 2] + PR[a, 1] * B[1, 2] + PR[a, 2] * B[2, 2]
            to[k, 0] = pt0 + PR[0, 0] * tj[k, 0] + PR[0, 1] * tj[k, 1] + PR[0, 2] * tj[k, 2]
            to[k, 1] = pt1 + PR[1, 0] * tj[k, 0] + PR[1, 1] * tj[k, 1] + PR[1, 2] * tj[k, 2]
            to[k, 2] = pt2 + PR[2, 0] * tj[k, 0] + PR[2, 1] * tj[k, 1] + PR[2, 2] * tj[k, 2]
        for f in range(F):
            p = fparent[f]
            if p < 0:
                PR = R0
                pt0, pt1, pt2 = t0[0], t0[1], t0[2]
            else:
                PR = Ro[p]
                pt0, pt1, pt2 = to[p, 0], to[p, 1], to[p, 2]
            for a in range(3):
                A[a, 0] = PR[a, 0] * fR[f, 0, 0] + PR[a, 1] * fR[f, 1, 0] + PR[a, 2] * fR[f, 2, 0]
                A[a, 1] = PR[a, 0] * fR[f, 0, 1] + PR[a, 1] * fR[f, 1, 1] + PR[a, 2] * fR[f, 2, 1]
                A[a, 2] = PR[a, 0] * fR[f, 0, 2] + PR[a, 1] * fR[f, 1, 2] + PR[a, 2] * fR[f, 2, 2]
            pos[n, f, 0] = pt0 + PR[0, 0] * ft[f, 0] + PR[0, 1] * ft[f, 1] + PR[0, 2] * ft[f, 2]
            pos[n, f, 1] = pt1 + PR[1, 0] * ft[f, 0] + PR[1, 1] * ft[f, 1] + PR[1, 2] * ft[f, 2]
            pos[n, f, 2] = pt2 + PR[2, 0] * ft[f, 0] + PR[2, 1] * ft[f, 1] + PR[2, 2] * ft[f, 2]
            _rot_to_quat(A, quat, n, f)


@numba.njit(cache=True)
def _rot_to_quat(R, out, n, f):  # type: ignore[no-untyped-def]
    # Shepperd's method: branch on the largest of trace and diagonal for stability.
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > R[0, 0] and tr > R[1, 1] and tr > R[2, 2]:
        s = np.sqrt(tr + 1.0) * 2.0
        w = 0.25 * s
        x = (R[2, 1] - R[1, 2]) / s
        y = (R[0, 2] - R[2, 0]) / s
        z = (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2.0
        w = (R[2, 1] - R[1, 2]) / s
        x = 0.25 * s
        y = (R[0, 1] + R[1, 0]) / s
        z = (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2.0
        w = (R[0, 2] - R[2, 0]) / s
        x = (R[0, 1] + R[1, 0]) / s
        y = 0.25 * s
        z = (R[1, 2] + R[2, 1]) / s
    else:
        s = np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2.0
        w = (R[1, 0] - R[0, 1]) / s
        x = (R[0, 2] + R[2, 0]) / s
        y = (R[1, 2] + R[2, 1]) / s
        z = 0.25 * s
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    nrm = np.sqrt(w * w + x * x + y * y + z * z)
    out[n, f, 0] = x / nrm
    out[n, f, 1] = y / nrm
    out[n, f, 2] = z / nrm
    out[n, f, 3] = w / nrm
