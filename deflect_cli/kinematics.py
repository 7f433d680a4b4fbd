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
joint placements and axis rotations for all particles in one compiled loop, and it is the
largest part of a filter step. Its loops are written so that LLVM vectorises them: blocks of
:data:`FK_BLOCK` particles whose poses sit at compile-time distances in a flat work area (one
overlap check per loop instead of one per pair of rows), and one branch-free loop per joint kind
and placement. On the sample arm (4 joints, 3 frames; 2-core VM under load 5) that took a call
at N = 2048 from 237 µs to 102 µs, and at N = 16384 from 2.0 ms to 0.7 ms (minimum of repeats),
with the same bits on arm4; on UR5 and Panda a few values per thousand change by one ulp (the
vectorised loop contracts a product differently). A child of the root computes its parent's
part once, not per particle (:func:`_root_joint`: 64 → 60 µs a call at N = 2048). A
non-identity joint placement, as on UR5 and Panda, still compiles to scalar code: with these
fast-math flags LLVM does not vectorise the general quaternion product.
"""

from __future__ import annotations

import os
import re
import sys
import tempfile
import threading
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from importlib import resources
from pathlib import Path
from typing import Any
from xml.etree import ElementTree

import numba
import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from deflect_cli.errors import ModelError
from deflect_cli.fastmath import FLAGS, sincos_half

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


@contextmanager
def _c_stderr() -> Iterator[list[str]]:
    """Capture what C/C++ code writes to file descriptor 2 inside the block (urdfdom prints its
    parse errors there, two lines each); the text is in the yielded list afterwards."""
    said: list[str] = []
    sys.stderr.flush()
    try:
        saved = os.dup(2)
    except OSError:  # no stderr to redirect
        yield said
        return
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            yield said
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            said.append(tmp.read().decode(errors="replace"))


def _urdfdom_messages(text: str) -> list[str]:
    """urdfdom's ``Error:   what`` lines, without their ``at line N in file.cpp`` lines."""
    out = []
    for line in text.splitlines():
        line = " ".join(line.split())
        if not line or re.fullmatch(r"at line \d+ in \S+", line):
            continue
        out.append(re.sub(r"^(Error|Warning):\s*", "", line))
    return out


def _load(urdf: str | Path) -> pin.Model:
    path = resolve_urdf(urdf)
    failure: Exception | None = None
    with _c_stderr() as said:
        try:
            model = pin.buildModelFromUrdf(str(path))
        except (RuntimeError, ValueError) as err:
            failure = err
    text = "".join(said)
    if failure is not None:
        why = "; ".join(_urdfdom_messages(text))
        raise ModelError(f"{path}: Pinocchio cannot load this URDF: "
                         + (f"{why} ({' '.join(str(failure).split())})" if why
                            else " ".join(str(failure).split()))) from failure
    if text:  # warnings of a model that loaded: pass them on unchanged
        sys.stderr.write(text)
    return model


def mimic_joints(urdf: str | Path) -> dict[str, str]:
    """``{joint: the joint it mimics}`` for the URDF's ``<mimic>`` joints (Pinocchio loads them
    as free joints; their angle follows another joint's, so they cannot be state joints)."""
    path = resolve_urdf(urdf)
    try:
        root = ElementTree.parse(path).getroot()
    except (ElementTree.ParseError, OSError):
        return {}  # _load reports an unreadable file
    out = {}
    for j in root.iter("joint"):
        m = j.find("mimic")
        if m is not None and j.get("name") and m.get("joint"):
            out[str(j.get("name"))] = str(m.get("joint"))
    return out


def revolute_joints(urdf: str | Path) -> list[str]:
    """The joints of a URDF that can be state joints (revolute and continuous, not mimic
    joints), in order."""
    model = _load(urdf)
    kinds = set(_REVOLUTE) | set(_CONTINUOUS) | _UNALIGNED
    mimic = mimic_joints(urdf)
    return [n for n in list(model.names)[1:]
            if model.joints[model.getJointId(n)].shortname() in kinds and n not in mimic]


def urdf_frames(urdf: str | Path) -> list[str]:
    """Every frame of a URDF but the universe."""
    return [f.name for f in _load(urdf).frames][1:]


def joint_chains(urdf: str | Path) -> dict[str, list[str]]:
    """Per frame (but the universe), the joints from the frame's own up to the root, nearest
    first (Pinocchio's joint tree; fixed joints are not joints there)."""
    model = _load(urdf)
    out: dict[str, list[str]] = {}
    for f in list(model.frames)[1:]:
        chain, j = [], int(f.parentJoint)
        while j > 0:
            chain.append(str(model.names[j]))
            j = int(model.parents[j])
        out[f.name] = chain
    return out


#: Pinocchio's joint model short names (without "JointModel") in words
_JOINT_WORDS = {"PX": "a prismatic (along x)", "PY": "a prismatic (along y)",
                "PZ": "a prismatic (along z)", "PrismaticUnaligned": "a prismatic",
                "Spherical": "a spherical", "SphericalZYX": "a spherical",
                "FreeFlyer": "a floating (free-flyer)", "Planar": "a planar",
                "Translation": "a translation", "Helical": "a helical",
                "HelicalUnaligned": "a helical", "Universal": "a universal",
                "Composite": "a composite", "Mimic": "a mimic"}


def joint_type_words(shortname: str) -> str:
    """'JointModelPY' → 'a prismatic (along y)' (an unknown kind: its Pinocchio name)."""
    k = shortname.removeprefix("JointModel")
    return _JOINT_WORDS.get(k, f"a {k}")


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
        self.model = _load(self.urdf_path)
        self._local = threading.local()
        self.joints = tuple(joints)
        if not self.joints:
            raise ModelError("robot.joints: the state needs at least one joint")
        if len(set(self.joints)) != len(self.joints):
            raise ModelError("robot.joints: a joint is listed twice")
        names = list(self.model.names)
        movable = [n for n in names[1:] if self.model.joints[self.model.getJointId(n)].nq > 0]
        mimic = mimic_joints(self.urdf_path)
        self._jid: list[int] = []
        self._axis: list[tuple[float, float, float]] = []
        self._continuous: list[bool] = []
        for name in self.joints:
            if name not in names:
                raise ModelError(
                    f"robot.joints: '{name}' is not a joint of {self.urdf_path.name} "
                    f"(movable joints: {', '.join(movable)})"
                )
            if name in mimic:
                raise ModelError(
                    f"robot.joints: '{name}' is a mimic joint of {self.urdf_path.name} (it "
                    f"follows '{mimic[name]}'); it cannot be a state joint: list '{mimic[name]}' "
                    "instead"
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
                    f"robot.joints: '{name}' is {joint_type_words(kind)} joint; deflect's state "
                    "holds revolute and continuous joints only (hold it with robot.hold instead)"
                )
            self._jid.append(jid)
            self._axis.append(axis)
            self._continuous.append(cont)
        # each state joint's configuration and velocity index, looked up once: through the
        # bindings (model.joints[j] copies a joint model) it cost 2/3 of a gravity call
        self._iq = [int(self.model.joints[j].idx_q) for j in self._jid]
        self._iv = [int(self.model.joints[j].idx_v) for j in self._jid]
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
        return self.configurations(np.asarray(theta, dtype=float).reshape(1, -1))[0]

    def velocity_full(self, dtheta: Sequence[float] | FloatArray) -> FloatArray:
        """Pinocchio velocity (nv,) for state joint rates ``dtheta (m,)``; held joints at rest."""
        return self.velocities(np.asarray(dtheta, dtype=float).reshape(1, -1))[0]

    def configurations(self, theta: FloatArray) -> FloatArray:
        """Pinocchio configurations (T, nq) for the rows of state angles ``theta (T, m)``."""
        if theta.shape[1] != self.m:
            raise ValueError(f"expected {self.m} joint angles per row, got {theta.shape[1]}")
        q = np.tile(self.q_hold, (theta.shape[0], 1))
        for c, (i, cont) in enumerate(zip(self._iq, self._continuous, strict=True)):
            if cont:
                q[:, i], q[:, i + 1] = np.cos(theta[:, c]), np.sin(theta[:, c])
            else:
                q[:, i] = theta[:, c]
        return q

    def velocities(self, dtheta: FloatArray) -> FloatArray:
        """Pinocchio velocities (T, nv) for the rows of state joint rates ``dtheta (T, m)``;
        held joints at rest."""
        v = np.zeros((dtheta.shape[0], self.model.nv))
        v[:, self._iv] = dtheta
        return v

    def state_velocity_indices(self) -> list[int]:
        return list(self._iv)

    @property
    def data(self) -> pin.Data:
        """Pinocchio's workspace for this model, one per thread: `run`'s mount check fits
        beside the filter, and a Data shared by two threads would mix their results."""
        d = getattr(self._local, "data", None)
        if d is None:
            d = self._local.data = self.model.createData()
        return d

    def gravity(self, theta: Sequence[float] | FloatArray) -> FloatArray:
        """Generalised gravity torque g(θ) of the state joints (N·m), Pinocchio's RNEA at rest."""
        return self.gravities(np.asarray(theta, dtype=float).reshape(1, -1))[0]

    def gravities(self, theta: FloatArray) -> FloatArray:
        """:meth:`gravity` for each row of ``theta (T, m)``: (T, m)."""
        theta = np.asarray(theta, dtype=float).reshape(-1, self.m)
        out = np.empty(theta.shape)
        model, data = self.model, self.data
        for k, q in enumerate(self.configurations(theta)):
            out[k] = pin.computeGeneralizedGravity(model, data, q)[self._iv]
        return out

    def frame_acceleration(self, theta: FloatArray, dtheta: FloatArray, ddtheta: FloatArray,
                           frame: str) -> FloatArray:
        """The classical linear acceleration (T, 3) of ``frame``'s origin, in the frame's own
        axes (m/s²; Pinocchio's ``getFrameClassicalAcceleration``, LOCAL), for state angles,
        rates and accelerations (T, m) each; held joints at rest. The model root is inertial:
        the base frame does not change it."""
        fid = self._check_frame(frame, "frame")
        q, v, a = self.configurations(theta), self.velocities(dtheta), self.velocities(ddtheta)
        out = np.empty((theta.shape[0], 3))
        model, data = self.model, self.data
        for k in range(out.shape[0]):
            pin.forwardKinematics(model, data, q[k], v[k], a[k])
            out[k] = pin.getFrameClassicalAcceleration(model, data, fid, pin.LOCAL).linear
        return out

    def _T_base(self, q: FloatArray) -> pin.SE3:
        if self.base_frame is None:
            return pin.SE3.Identity()
        return self.data.oMf[self.model.getFrameId(self.base_frame)]

    def base_rotation(self) -> FloatArray:
        """The base frame's orientation in the model root (xyzw, w >= 0; identity without a
        ``base_frame``). The root is the gravity-aligned world: IMU orientations live there,
        while positions and marker poses are reported in the base frame."""
        if self.base_frame is None:
            return np.array([0.0, 0.0, 0.0, 1.0])
        data = self.model.createData()
        pin.framesForwardKinematics(self.model, data, self.q_hold)
        q = pin.Quaternion(data.oMf[self.model.getFrameId(self.base_frame)].rotation).coeffs()
        q = np.asarray(q, dtype=float).copy()
        return -q if q[3] < 0 else q

    def frame_pose(
        self, theta: Sequence[float] | FloatArray, frame: str
    ) -> tuple[FloatArray, FloatArray]:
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
    the robot's base frame, F = ``len(frames)`` in the order given. The filter uses
    :meth:`evaluate_soa` on its (m, N) particle layout, which writes (F, 3, N) and (F, 4, N)
    arrays so that every loop over particles is contiguous and vectorises.
    """

    def __init__(self, robot: RobotModel, frames: Sequence[str]) -> None:
        model = robot.model
        self.frames = tuple(frames)
        fids = [robot._check_frame(f, "frame") for f in self.frames]
        data = model.createData()
        pin.framesForwardKinematics(model, data, robot.q_hold)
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
        self._parent = np.full(J, J, dtype=np.int64)  # row J of the work arrays is the root
        self._col = np.full(J, -1, dtype=np.int64)
        self._kind = np.zeros(J, dtype=np.int64)  # 0 held, 1/2/3 axis x/y/z, 4 general
        self._axis = np.zeros((J, 3))
        self._q = np.zeros((J, 4))
        self._t = np.zeros((J, 3))
        for k, j in enumerate(chain):
            self._parent[k] = pos_in_chain.get(model.parents[j], J)
            if j in col_of:
                c = col_of[j]
                self._col[k] = c
                self._axis[k] = robot._axis[c]
                aligned = [i for i in range(3) if self._axis[k, i] == 1.0]
                others_zero = np.count_nonzero(self._axis[k]) == 1
                self._kind[k] = 1 + aligned[0] if (aligned and others_zero) else 4
                M = model.jointPlacements[j]
            else:  # held joint: its whole motion is a constant placement
                M = data.liMi[j]
            self._q[k] = pin.Quaternion(M.rotation).coeffs()
            self._t[k] = M.translation
        self._ident = np.array([np.array_equal(q, [0.0, 0.0, 0.0, 1.0]) for q in self._q],
                               dtype=np.bool_)
        F = len(fids)
        self._fparent = np.full(F, J, dtype=np.int64)
        self._fq = np.zeros((F, 4))
        self._ft = np.zeros((F, 3))
        for i, fid in enumerate(fids):
            fr = model.frames[fid]
            self._fparent[i] = pos_in_chain.get(fr.parentJoint, J)
            self._fq[i] = pin.Quaternion(fr.placement.rotation).coeffs()
            self._ft[i] = fr.placement.translation
        self._fident = np.array([np.array_equal(q, [0.0, 0.0, 0.0, 1.0]) for q in self._fq],
                                dtype=np.bool_)
        self.need_position = np.ones(F, dtype=np.bool_)
        self.need_orientation = np.ones(F, dtype=np.bool_)
        # Root transform: inverse pose of the base frame, which must not move with the state.
        self._q0 = np.array([0.0, 0.0, 0.0, 1.0])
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
            Tinv = data.oMf[bid].inverse()
            self._q0 = pin.Quaternion(Tinv.rotation).coeffs().copy()
            self._t0 = Tinv.translation.copy()
        self.m = robot.m
        self._work = np.empty((0, 0))

    def __call__(self, x: FloatArray) -> tuple[FloatArray, FloatArray]:
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.m:
            raise ValueError(f"'x' must have shape (N, {self.m}), got {x.shape}")
        N = x.shape[0]
        F = len(self.frames)
        pos = np.empty((F, 3, N))
        quat = np.empty((F, 4, N))
        self.evaluate_soa(np.ascontiguousarray(x.T), pos, quat)
        return pos.transpose(2, 0, 1), quat.transpose(2, 0, 1)

    def only(self, positions: Sequence[str], orientations: Sequence[str]) -> None:
        """Compute only these frames' positions and orientations (the rest is left as is)."""
        self.need_position = np.array([f in positions for f in self.frames], dtype=np.bool_)
        self.need_orientation = np.array([f in orientations for f in self.frames],
                                         dtype=np.bool_)

    def evaluate_soa(self, xT: FloatArray, pos: FloatArray, quat: FloatArray) -> None:
        """FK for particles ``xT (m, N)`` into ``pos (F, 3, N)`` and ``quat (F, 4, N)``."""
        if self._work.size == 0:
            self._work = self.work(1)
        _fk_kernel(*(xT, 0, xT.shape[1], *self.kernel_args(), self._work[0], pos, quat))

    def kernel_args(self) -> tuple[NDArray[Any], ...]:
        """The model's arrays as :func:`fk_kernel` takes them (between ``n1`` and ``work``)."""
        return (self._parent, self._col, self._kind, self._axis, self._q, self._t, self._ident,
                self._fparent, self._fq, self._ft, self._fident, self.need_position,
                self.need_orientation)

    def work(self, count: int) -> FloatArray:
        """``count`` work areas for :func:`fk_kernel` (one per concurrent call), ``(count,
        (J + 2) · 7 · FK_BLOCK)``: a pose per chain joint, the root's, a frame's scratch."""
        J = self._parent.shape[0]
        w = np.zeros((count, (J + 2) * _POSE))
        for c in range(4):  # row J: the root transform, the same for every particle
            w[:, J * _POSE + c * FK_BLOCK:J * _POSE + (c + 1) * FK_BLOCK] = self._q0[c]
        for c in range(3):
            w[:, J * _POSE + (4 + c) * FK_BLOCK:J * _POSE + (5 + c) * FK_BLOCK] = self._t0[c]
        return w


@numba.njit(inline="always", fastmath=FLAGS)
def _translate(px, py, pz, pw, ox, oy, oz, tx, ty, tz):  # type: ignore[no-untyped-def]
    # parent origin o + parent rotation p applied to the offset t (t + 2w(u×t) + 2u×(u×t))
    ux = 2.0 * (py * tz - pz * ty)
    uy = 2.0 * (pz * tx - px * tz)
    uz = 2.0 * (px * ty - py * tx)
    return (ox + tx + pw * ux + (py * uz - pz * uy), oy + ty + pw * uy + (pz * ux - px * uz),
            oz + tz + pw * uz + (px * uy - py * ux))


@numba.njit(inline="always", fastmath=FLAGS)
def _joint_rot(kind, a0, a1, a2, aw, ax, ay, az, s, cw):  # type: ignore[no-untyped-def]
    # a ⊙ (axis·sin(θ/2), cos(θ/2)); axis-aligned joints (the common URDF case) need half the
    # multiplications of the general product
    if kind == 1:
        return aw * s + a0 * cw, a1 * cw + a2 * s, a2 * cw - a1 * s, aw * cw - a0 * s
    if kind == 2:
        return a0 * cw - a2 * s, aw * s + a1 * cw, a0 * s + a2 * cw, aw * cw - a1 * s
    if kind == 3:
        return a0 * cw + a1 * s, a1 * cw - a0 * s, aw * s + a2 * cw, aw * cw - a2 * s
    cx, cy, cz = ax * s, ay * s, az * s
    return (aw * cx + a0 * cw + a1 * cz - a2 * cy, aw * cy - a0 * cz + a1 * cw + a2 * cx,
            aw * cz + a0 * cy - a1 * cx + a2 * cw, aw * cw - a0 * cx - a1 * cy - a2 * cz)


@numba.njit(inline="always", fastmath=FLAGS)
def _placed(px, py, pz, pw, bx, by, bz, bw):  # type: ignore[no-untyped-def]
    # parent ⊙ placement, as (x, y, z, w)
    return (pw * bx + px * bw + py * bz - pz * by, pw * by - px * bz + py * bw + pz * bx,
            pw * bz + px * by - py * bx + pz * bw, pw * bw - px * bx - py * by - pz * bz)


@numba.njit(inline="always", fastmath=FLAGS)
def _store_pose(KD, j, Pk, xs, a0, a1, a2, aw, t0, t1, t2, ax, ay, az):  # type: ignore[no-untyped-def]
    # particle j's pose: (parent ⊙ placement) a turned by its joint (kind KD, 0: held), at t
    if KD == 0:
        r0, r1, r2, r3 = a0, a1, a2, aw
    else:
        s, cw = sincos_half(xs[j])
        r0, r1, r2, r3 = _joint_rot(KD, a0, a1, a2, aw, ax, ay, az, s, cw)
    Pk[j] = r0
    Pk[FK_BLOCK + j] = r1
    Pk[2 * FK_BLOCK + j] = r2
    Pk[3 * FK_BLOCK + j] = r3
    Pk[4 * FK_BLOCK + j] = t0
    Pk[5 * FK_BLOCK + j] = t1
    Pk[6 * FK_BLOCK + j] = t2


#: particles per FK block: a block's joint poses (7 · FK_BLOCK values each) stay in cache from
#: joint to joint. A compile-time constant, so that the components of a pose are at constant
#: distances in the work area: LLVM then checks one overlap per loop and vectorises it (with
#: the poses in (J, 7, N) arrays, whose row stride is a run-time value, it needs a check per
#: pair of rows and gives up).
FK_BLOCK = 256
_POSE = 7 * FK_BLOCK


@numba.njit(inline="always", fastmath=FLAGS)
def _joint_loop(KD, IDN, cnt, Pp, Pk, xs, bx, by, bz, bw, tx, ty, tz, ax, ay, az):  # type: ignore[no-untyped-def]
    # oMi[k] = oMi[parent] * placement * exp(axis θ) for cnt particles, poses in the work
    # layout (qx qy qz qw tx ty tz, FK_BLOCK apart). KD and IDN are literals at every call, so
    # each copy is one branch-free loop.
    for j in range(cnt):
        px, py, pz, pw = Pp[j], Pp[FK_BLOCK + j], Pp[2 * FK_BLOCK + j], Pp[3 * FK_BLOCK + j]
        t0, t1, t2 = _translate(px, py, pz, pw, Pp[4 * FK_BLOCK + j], Pp[5 * FK_BLOCK + j],
                                Pp[6 * FK_BLOCK + j], tx, ty, tz)
        if IDN:
            a0, a1, a2, aw = px, py, pz, pw
        else:
            a0, a1, a2, aw = _placed(px, py, pz, pw, bx, by, bz, bw)
        _store_pose(KD, j, Pk, xs, a0, a1, a2, aw, t0, t1, t2, ax, ay, az)


@numba.njit(cache=True, fastmath=FLAGS)
def _joint(kd, idn, cnt, Pp, Pk, xs, bx, by, bz, bw, tx, ty, tz, ax, ay, az):  # type: ignore[no-untyped-def]
    """One joint's poses for a block: the loop specialised for its kind (0 held, 1/2/3 axis
    x/y/z, 4 general) and an identity placement."""
    if idn:
        if kd == 0:
            _joint_loop(0, True, cnt, Pp, Pk, xs, bx, by, bz, bw, tx, ty, tz, ax, ay, az)
        elif kd == 1:
            _joint_loop(1, True, cnt, Pp, Pk, xs, bx, by, bz, bw, tx, ty, tz, ax, ay, az)
        elif kd == 2:
            _joint_loop(2, True, cnt, Pp, Pk, xs, bx, by, bz, bw, tx, ty, tz, ax, ay, az)
        elif kd == 3:
            _joint_loop(3, True, cnt, Pp, Pk, xs, bx, by, bz, bw, tx, ty, tz, ax, ay, az)
        else:
            _joint_loop(4, True, cnt, Pp, Pk, xs, bx, by, bz, bw, tx, ty, tz, ax, ay, az)
    elif kd == 0:
        _joint_loop(0, False, cnt, Pp, Pk, xs, bx, by, bz, bw, tx, ty, tz, ax, ay, az)
    elif kd == 1:
        _joint_loop(1, False, cnt, Pp, Pk, xs, bx, by, bz, bw, tx, ty, tz, ax, ay, az)
    elif kd == 2:
        _joint_loop(2, False, cnt, Pp, Pk, xs, bx, by, bz, bw, tx, ty, tz, ax, ay, az)
    elif kd == 3:
        _joint_loop(3, False, cnt, Pp, Pk, xs, bx, by, bz, bw, tx, ty, tz, ax, ay, az)
    else:
        _joint_loop(4, False, cnt, Pp, Pk, xs, bx, by, bz, bw, tx, ty, tz, ax, ay, az)


@numba.njit(inline="always", fastmath=FLAGS)
def _root_joint_loop(KD, cnt, Pk, xs, a0, a1, a2, aw, t0, t1, t2, ax, ay, az):  # type: ignore[no-untyped-def]
    # _joint_loop for a joint whose parent is the root: its parent pose, and so the
    # translation and parent ⊙ placement, are the same for every particle (computed once)
    for j in range(cnt):
        _store_pose(KD, j, Pk, xs, a0, a1, a2, aw, t0, t1, t2, ax, ay, az)


@numba.njit(cache=True, fastmath=FLAGS)
def _root_joint(kd, idn, cnt, Pr, Pk, xs, bx, by, bz, bw, tx, ty, tz, ax, ay, az):  # type: ignore[no-untyped-def]
    """:func:`_joint` for a child of the root (``Pr``: the root's pose, the same in every
    particle's slot): the parent's part once, not per particle (the same arithmetic, so the
    same bits; a third off the first joint's cost)."""
    px, py, pz, pw = Pr[0], Pr[FK_BLOCK], Pr[2 * FK_BLOCK], Pr[3 * FK_BLOCK]
    t0, t1, t2 = _translate(px, py, pz, pw, Pr[4 * FK_BLOCK], Pr[5 * FK_BLOCK],
                            Pr[6 * FK_BLOCK], tx, ty, tz)
    if idn:
        a0, a1, a2, aw = px, py, pz, pw
    else:
        a0, a1, a2, aw = _placed(px, py, pz, pw, bx, by, bz, bw)
    if kd == 0:
        _root_joint_loop(0, cnt, Pk, xs, a0, a1, a2, aw, t0, t1, t2, ax, ay, az)
    elif kd == 1:
        _root_joint_loop(1, cnt, Pk, xs, a0, a1, a2, aw, t0, t1, t2, ax, ay, az)
    elif kd == 2:
        _root_joint_loop(2, cnt, Pk, xs, a0, a1, a2, aw, t0, t1, t2, ax, ay, az)
    elif kd == 3:
        _root_joint_loop(3, cnt, Pk, xs, a0, a1, a2, aw, t0, t1, t2, ax, ay, az)
    else:
        _root_joint_loop(4, cnt, Pk, xs, a0, a1, a2, aw, t0, t1, t2, ax, ay, az)


@numba.njit(cache=True, fastmath=FLAGS)
def _frame_position(cnt, Pp, tx, ty, tz, ox, oy, oz):  # type: ignore[no-untyped-def]
    for j in range(cnt):
        ox[j], oy[j], oz[j] = _translate(
            Pp[j], Pp[FK_BLOCK + j], Pp[2 * FK_BLOCK + j], Pp[3 * FK_BLOCK + j],
            Pp[4 * FK_BLOCK + j], Pp[5 * FK_BLOCK + j], Pp[6 * FK_BLOCK + j], tx, ty, tz)


@numba.njit(cache=True, fastmath=FLAGS)
def _frame_orientation(cnt, idn, Pp, bx, by, bz, bw, Fw):  # type: ignore[no-untyped-def]
    # the paper's Rot: the representative with w >= 0 (products of unit quaternions stay unit
    # to rounding, ~1e-15: no renormalisation needed); into the scratch row, FK_BLOCK apart
    if idn:
        for j in range(cnt):
            sg = 1.0 if Pp[3 * FK_BLOCK + j] >= 0.0 else -1.0
            Fw[j] = sg * Pp[j]
            Fw[FK_BLOCK + j] = sg * Pp[FK_BLOCK + j]
            Fw[2 * FK_BLOCK + j] = sg * Pp[2 * FK_BLOCK + j]
            Fw[3 * FK_BLOCK + j] = sg * Pp[3 * FK_BLOCK + j]
    else:
        for j in range(cnt):
            a0, a1, a2, aw = _placed(Pp[j], Pp[FK_BLOCK + j], Pp[2 * FK_BLOCK + j],
                                     Pp[3 * FK_BLOCK + j], bx, by, bz, bw)
            sg = 1.0 if aw >= 0.0 else -1.0
            Fw[j] = sg * a0
            Fw[FK_BLOCK + j] = sg * a1
            Fw[2 * FK_BLOCK + j] = sg * a2
            Fw[3 * FK_BLOCK + j] = sg * aw


@numba.njit(cache=True)
def _copy(src, dst):  # type: ignore[no-untyped-def]
    for j in range(dst.shape[0]):
        dst[j] = src[j]


@numba.njit(cache=True, fastmath=FLAGS)
def _fk_kernel(xT, n0, n1, parent, col, kind, axis, qj, tj, ident, fparent, fq, ft, fident,  # type: ignore[no-untyped-def]
               need_pos, need_quat, work, pos, quat):
    """FK of particles ``n0 .. n1 − 1`` of ``xT (m, N)`` into ``pos (F, 3, N)`` and ``quat (F, 4,
    N)``; ``work`` one row of :meth:`BatchedFK.work` (a call at a time per row).

    Pose of joint k in the root: oMi[k] = oMi[parent] * placement[k] * exp(axis_k θ), as a
    quaternion and a translation in the work area (pose J is the root transform, the parent
    of top-level joints); then each frame oMf = oMi[parent] * fM. Blocks of FK_BLOCK
    particles, joint by joint."""
    J = parent.shape[0]
    Fn = fparent.shape[0]
    Fw = work[(J + 1) * _POSE:(J + 2) * _POSE]
    for b0 in range(n0, n1, FK_BLOCK):
        cnt = min(FK_BLOCK, n1 - b0)
        b1 = b0 + cnt
        for k in range(J):
            p = parent[k]
            Pp = work[p * _POSE:(p + 1) * _POSE]
            Pk = work[k * _POSE:(k + 1) * _POSE]
            xs = xT[max(col[k], 0), b0:b1]
            if p == J:
                _root_joint(kind[k], ident[k], cnt, Pp, Pk, xs, qj[k, 0], qj[k, 1], qj[k, 2],
                            qj[k, 3], tj[k, 0], tj[k, 1], tj[k, 2], axis[k, 0], axis[k, 1],
                            axis[k, 2])
            else:
                _joint(kind[k], ident[k], cnt, Pp, Pk, xs, qj[k, 0], qj[k, 1], qj[k, 2],
                       qj[k, 3], tj[k, 0], tj[k, 1], tj[k, 2], axis[k, 0], axis[k, 1],
                       axis[k, 2])
        for f in range(Fn):
            p = fparent[f]
            Pp = work[p * _POSE:(p + 1) * _POSE]
            if need_pos[f]:
                _frame_position(cnt, Pp, ft[f, 0], ft[f, 1], ft[f, 2], pos[f, 0, b0:b1],
                                pos[f, 1, b0:b1], pos[f, 2, b0:b1])
            if need_quat[f]:
                _frame_orientation(cnt, fident[f], Pp, fq[f, 0], fq[f, 1], fq[f, 2], fq[f, 3], Fw)
                for c in range(4):
                    _copy(Fw[c * FK_BLOCK:(c + 1) * FK_BLOCK], quat[f, c, b0:b1])


#: the compiled FK for callers that hold the arguments themselves (the filter's compiled loop)
fk_kernel = _fk_kernel
