"""Link IMUs: ``sensor_msgs/Imu`` through an attitude stage, a Bingham term on the link's
orientation.

Config: ``[[imu]]`` tables. The attitude stage (``orientation``) turns raw gyro + accelerometer
into the IMU's orientation in a gravity-aligned world with arbitrary yaw (``"madgwick"``, the
paper's; ``"vqf"`` and ``"vqf_offline"``, :mod:`deflect_cli.attitude.vqf`), or takes the
message's own orientation (``"message"``). Before a raw stage, the acceleration of the IMU's
frame predicted from θref is taken out of the accelerometer (``motion_compensation``,
:mod:`deflect_cli.attitude.motion`). Where a raw IMU rests, the tilt is the
accelerometer mean's (``rest_tilt``, :mod:`deflect_cli.attitude.rest`). Each stage's output is
rotated about the world z axis to agree with the model at the first complete reference
(``align_yaw``): a 6-axis IMU has no absolute heading, so what remains later is drift.

Term: Bingham(M, λ) on ``q_obs ⊙ Rot(F; x)⁻¹`` (paper, Sec. III-C), both in the gravity-aligned
world (the model root, whatever ``robot.base_frame`` is). The residual is taken in
this order (observation times the inverse prediction) so that it is a rotation expressed in the
world: with λ = (l, l, 0, 0) and M = I every rotation about the world z axis has the same
density, which absorbs a 6-axis IMU's yaw drift (paper, "Probabilistic Representation of IMU
drift").
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from deflect_cli import quat
from deflect_cli.attitude.madgwick import MadgwickSettings, madgwick
from deflect_cli.attitude.motion import compensated, frame_acceleration
from deflect_cli.attitude.rest import rest_corrected
from deflect_cli.attitude.vqf import vqf, vqf_offline
from deflect_cli.configkeys import (
    boolean,
    key,
    matrix,
    number,
    numbers,
    optional,
    string,
    unit_quaternion,
)
from deflect_cli.distributions import bingham_log_normalizer
from deflect_cli.errors import ConfigError, TopicError
from deflect_cli.io.reader import StreamRequest
from deflect_cli.kinematics import RobotModel
from deflect_cli.sensors.base import (
    FloatArray,
    KernelSpec,
    ObservationSeries,
    PrepareContext,
    SensorKind,
    StepContext,
    Term,
    drops,
    unit,
    unit_rows,
)
from deflect_cli.sensors.kernels import bingham_kernel, bingham_mount_kernel, bingham_tilt_kernel
from deflect_cli.series import ImuSeries, JointStateSeries, PoseSeries, StreamCounts, TimeSource

#: attitude stages on raw gyro + accelerometer, by ``imu.NAME.orientation``
STAGES: dict[str, Callable[[ImuSeries, Any], tuple[PoseSeries, StreamCounts]]] = {
    "madgwick": lambda s, item: madgwick(s, MadgwickSettings(gain=item.madgwick_gain)),
    "vqf": lambda s, item: vqf(s),
    "vqf_offline": lambda s, item: vqf_offline(s),
}
ORIENTATION_STAGES = (*STAGES, "message")


@dataclass(frozen=True, kw_only=True)
class ImuSettings:
    """``[[imu]]``: one link IMU."""

    name: str = key(string())
    topic: str = key(string())
    frame: str = key(string())  # URDF frame whose axes are the IMU's
    orientation: str = key(string(ORIENTATION_STAGES), "vqf_offline")
    madgwick_gain: float = key(number(0.0), MadgwickSettings().gain)
    # λ in xyzw order with M = I: the paper's axis-symmetric form, tighter than its Table I's
    # -800 (about 1.5° of tilt, 1σ: what offline VQF's tilt error measures on a moving arm)
    bingham: tuple[float, ...] = key(numbers(4, hi=0.0), (-3000.0, -3000.0, 0.0, 0.0))
    bingham_M: tuple[tuple[float, ...], ...] | None = key(optional(matrix(4, 4)), None)
    max_age: float | None = key(optional(number(0.0, lo_open=True)), None)
    # slerp between the samples around a tick (offline: the next sample is known), or latest
    interpolation: str = key(string(("slerp", "latest")), "slerp")
    time_source: TimeSource | None = key(optional(string(("header", "log"))), None)
    align_yaw: bool = key(boolean, True)
    # where the IMU rests, the tilt of the accelerometer's mean instead of the stage's (whose
    # low-pass still carries the last move's accelerations): raw stages only
    rest_tilt: bool = key(boolean, True)
    # take the frame's acceleration predicted from θref out of the accelerometer before the
    # stage (deflect_cli.attitude.motion): raw stages only
    motion_compensation: bool = key(boolean, True)
    # xyzw: the IMU's axes relative to `frame` (v in IMU axes is R(mount)·v in the frame's)
    mount: tuple[float, ...] = key(unit_quaternion, (0.0, 0.0, 0.0, 1.0))
    time_offset: float = key(number(-10.0, 10.0), 0.0)  # s, added to the IMU's stamps
    # m/s², the IMU's axes: taken out of the accelerometer before the stage (raw stages only;
    # the stage's tilt is the accelerometer's direction, and 1 mg tilts it by up to 0.06°)
    accel_bias: tuple[float, ...] = key(numbers(3, lo=-20.0, hi=20.0), (0.0, 0.0, 0.0))
    # the attitude stage's slow tilt error carried by the particles (a Gauss-Markov process
    # about the world's x and y): its standard deviation (deg; 0: none, the error is white)
    # and correlation time (s)
    tilt_bias_deg: float = key(number(0.0, 10.0), 0.0)
    tilt_bias_time: float = key(number(0.0, lo_open=True), 2.0)
    # the mount's own error carried by the particles: a rotation about the IMU's x, y, z of
    # this standard deviation each (deg; 0: none; calibration.json's mount_se_deg is the fit's
    # own), a Gauss-Markov process of this correlation time (s: a near-constant)
    mount_sd_deg: tuple[float, ...] = key(numbers(3, lo=0.0, hi=10.0), (0.0, 0.0, 0.0))
    mount_error_time: float = key(number(0.0, lo_open=True), 600.0)


def _right_product_matrix(c: FloatArray) -> FloatArray:
    """The 4×4 matrix R with s ⊙ c = R s for xyzw quaternions (right multiplication by c)."""
    return np.stack([quat.mul(e, c) for e in np.eye(4)], axis=1)


class FrameOrientation(Term):
    """Observed orientation of a frame: Bingham(M, λ) on q_obs ⊙ Rot(F; x)⁻¹ (module doc).

    ``world_from_base`` (xyzw): when the filter's FK is in a base frame tilted from the
    gravity-aligned world (``robot.base_frame``), the prediction is q_wb ⊙ Rot_b(F; x), and
    the residual r = q_obs ⊙ Rot_b⁻¹ ⊙ q_wb⁻¹ = R s with s what the kernel computes: the
    density exp(rᵀ A r) is exp(sᵀ (Rᵀ A R) s), so only A changes.
    """

    def __init__(self, name: str, frame: str, lam: ArrayLike, M: ArrayLike | None = None,
                 world_from_base: ArrayLike | None = None, tilt_bias_rad: float = 0.0,
                 tilt_bias_time_s: float = 2.0, mount_sd_rad: ArrayLike | None = None,
                 mount: ArrayLike | None = None, mount_time_s: float = 600.0) -> None:
        lam_arr = np.asarray(lam, dtype=float)
        if lam_arr.shape != (4,) or not np.all(np.isfinite(lam_arr)):
            raise ValueError("'lam' must be 4 finite values (xyzw order)")
        M_arr = np.eye(4) if M is None else np.asarray(M, dtype=float)
        if M_arr.shape != (4, 4) or not np.allclose(M_arr @ M_arr.T, np.eye(4), atol=1e-8):
            raise ValueError("'M' must be a 4x4 orthogonal matrix")
        self.name = name
        self.obs_size = 4
        self.frame = frame
        self.orientation_frames = (frame,)
        # shift invariance: λ − max λ gives the same distribution with a bounded constant
        self.lam = lam_arr - lam_arr.max()
        self.M = M_arr
        self._A = M_arr @ np.diag(self.lam) @ M_arr.T  # density ∝ exp(rᵀ A r)
        if world_from_base is not None:
            R = _right_product_matrix(quat.conj(np.asarray(world_from_base, dtype=float)))
            self._A = R.T @ self._A @ R
        self._log_norm = float(bingham_log_normalizer(self.lam))
        if not (np.isfinite(tilt_bias_rad) and tilt_bias_rad >= 0):
            raise ValueError("'tilt_bias_rad' must be a finite number >= 0")
        if not (np.isfinite(tilt_bias_time_s) and tilt_bias_time_s > 0):
            raise ValueError("'tilt_bias_time_s' must be a finite number > 0")
        self.tilt_bias_rad = float(tilt_bias_rad)
        self.tilt_bias_time_s = float(tilt_bias_time_s)
        sd = np.zeros(3) if mount_sd_rad is None else np.asarray(mount_sd_rad, dtype=float)
        if sd.shape != (3,) or not np.all(np.isfinite(sd) & (sd >= 0)):
            raise ValueError("'mount_sd' must be 3 finite numbers >= 0")
        if not (np.isfinite(mount_time_s) and mount_time_s > 0):
            raise ValueError("'mount_error_time' must be a finite number > 0")
        if sd.any() and self.tilt_bias_rad > 0:
            raise ValueError("a mount error state (mount_sd_deg) and a tilt error state "
                             "(tilt_bias_deg) cannot be combined: set one of them to 0 (deflect "
                             "calibrate writes tilt_bias_deg)")
        self.mount_sd = sd
        self.mount_time_s = float(mount_time_s)
        # the configured mount's rotation (the IMU's axes to the frame's): the error state is
        # about the IMU's axes, the kernel rotates it into the frame's
        mq = np.array([0.0, 0.0, 0.0, 1.0]) if mount is None else np.asarray(mount, float)
        self._mount_R = np.ascontiguousarray(quat.to_matrix(quat.normalize(mq)))
        self._tick_s = 0.02  # until ticks_at: 50 Hz

    def state(self) -> tuple[FloatArray, FloatArray] | None:
        """The tilt error b about the world's x and y (rad), when ``tilt_bias_rad`` > 0: a
        Gauss-Markov process of that standard deviation and correlation time, ρ = exp(−Δt/τ)
        per tick. The observation is then b ⊙ q_true ⊙ (white noise): λ describes the white
        part only. Or the mount's error ε about the IMU's x, y, z (rad), when ``mount_sd`` has
        a non-zero entry: the same process (of ``mount_time_s``); the observation is then the
        frame's orientation ⊙ exp(R ε) (R the configured mount's rotation) — the fitted mount
        is off by the fit's own error, which the particles carry instead of the joints."""
        if self.mount_sd.any():
            rho = float(np.exp(-self._tick_s / self.mount_time_s))
            return self.mount_sd.copy(), np.full(3, rho)
        if self.tilt_bias_rad <= 0:
            return None
        rho = float(np.exp(-self._tick_s / self.tilt_bias_time_s))
        return np.full(2, self.tilt_bias_rad), np.full(2, rho)

    def ticks_at(self, period_s: float) -> None:
        if np.isfinite(period_s) and period_s > 0:
            self._tick_s = float(period_s)

    def temper(self, weight: float) -> bool:
        self._A = self._A * weight  # w·(rᵀ A r − log C)
        self._log_norm *= weight
        return True

    def loglik(self, ctx: StepContext, obs: FloatArray, out: FloatArray) -> None:
        q = unit(obs)
        if self.mount_sd.any() and ctx.x is not None:
            bingham_mount_kernel(ctx.quat, self._fidx[0], q, self._A, self._log_norm, ctx.x,
                                 self._state_row, self._mount_R, out, 0, out.shape[0])
            return
        if self.tilt_bias_rad > 0 and ctx.x is not None:  # else (no particles yet): b = 0
            bingham_tilt_kernel(ctx.quat, self._fidx[0], q, self._A, self._log_norm, ctx.x,
                                self._state_row, out, 0, out.shape[0])
            return
        bingham_kernel(ctx.quat, self._fidx[0], q, self._A, self._log_norm, out, 0,
                       out.shape[0])

    def kernel(self) -> KernelSpec:
        if self.mount_sd.any():
            return KernelSpec("bingham_mount", orientation_frame=self._fidx[0], A=self._A,
                              bingham_log_norm=self._log_norm, state_row=self._state_row,
                              mount_R=self._mount_R)
        if self.tilt_bias_rad > 0:
            return KernelSpec("bingham_tilt", orientation_frame=self._fidx[0], A=self._A,
                              bingham_log_norm=self._log_norm, state_row=self._state_row)
        return KernelSpec("bingham", orientation_frame=self._fidx[0], A=self._A,
                          bingham_log_norm=self._log_norm)

    def kernel_observations(self, obs: FloatArray) -> FloatArray:
        """The unit quaternions, normalised row by row exactly as :meth:`loglik` does."""
        return unit_rows(obs)


def align_yaw(robot: RobotModel, pose: PoseSeries, frame: str, ref: JointStateSeries,
              col: Mapping[str, int]) -> tuple[PoseSeries, float]:
    """Rotate an IMU's orientations about the world z axis so that, at its first sample with a
    complete reference, it matches the model's frame at θref.

    A 6-axis IMU has no absolute yaw: its world frame's heading is wherever its filter started.
    After this alignment, any yaw left between the IMU and the model is drift. The rotation
    qz(δ) minimising the angle to the model is δ = 2·atan2(r_z, r_w), r = q_model ⊙ q_imu⁻¹.
    """
    valid = ~np.isnan(ref.position[:, [col[j] for j in robot.joints]]).any(axis=1)
    if not valid.any() or len(pose) == 0:
        return pose, 0.0
    i_ref = int(np.flatnonzero(valid)[0])
    t0 = ref.stamp_ns[i_ref]
    i = int(min(np.searchsorted(pose.stamp_ns, t0), len(pose) - 1))
    q_base = robot.frame_pose(ref.position[i_ref, [col[j] for j in robot.joints]], frame)[1]
    q_model = quat.mul(robot.base_rotation(), q_base)  # in the gravity-aligned world
    r = quat.mul(q_model, quat.conj(pose.quat_xyzw[i]))
    delta = 2.0 * np.arctan2(r[2], r[3])
    qz = np.array([0.0, 0.0, np.sin(delta / 2), np.cos(delta / 2)])
    return PoseSeries(pose.stamp_ns, pose.position, quat.mul(qz, pose.quat_xyzw)), float(delta)


class ImuKind(SensorKind):
    section = "imu"
    settings = ImuSettings
    likelihood_keys = frozenset({"bingham", "bingham_M"})

    def validate(self, item: ImuSettings, sections: Mapping[str, Any]) -> None:
        if item.orientation == "message" and any(item.accel_bias):
            raise ConfigError(
                f"imu.{item.name}.accel_bias: corrects the accelerometer before an attitude "
                f"stage, and orientation = \"message\" runs none: use one of "
                f"{', '.join(STAGES)}, or leave accel_bias out")

    def requests(self, item: ImuSettings, config: Any, truth: bool) -> list[StreamRequest]:
        src = item.time_source or config.time.source
        return [StreamRequest(f"imu:{item.name}", item.topic, "imu", src)]

    def _orientation(self, item: ImuSettings, ctx: PrepareContext) -> PoseSeries:
        """The attitude stage: the IMU's orientations in a gravity-aligned world."""
        s = ctx.series(f"imu:{item.name}")
        assert isinstance(s, ImuSeries)
        if item.orientation == "message":
            if s.quat_xyzw is None:
                raise TopicError(
                    f"imu.{item.name}.orientation: topic {item.topic} carries no orientation "
                    "(orientation_covariance[0] == -1); use orientation = \"madgwick\""
                )
            return PoseSeries(s.stamp_ns, np.full((len(s), 3), np.nan), s.quat_xyzw)
        if len(s) == 0:
            raise TopicError(f"imu.{item.name}.topic {item.topic}: no usable samples "
                             f"({drops(ctx.counts(f'imu:{item.name}'))})")
        if any(item.accel_bias):
            s = replace(s, accel=s.accel - np.asarray(item.accel_bias, dtype=float))
        if item.motion_compensation:
            s = self._motion_compensated(item, ctx, s)
        try:
            pose, counts = STAGES[item.orientation](s, item)
        except ValueError as err:  # stamps the stage cannot use
            raise TopicError(f"imu.{item.name}.topic {item.topic}: {item.orientation}: "
                             f"{err}") from err
        events = {k: v for k, v in counts.dropped.items() if k.startswith("reinit")}
        if events:
            ctx.stream(item.name)["attitude_reinitialised"] = events
        if item.rest_tilt:
            pose, windows = rest_corrected(s, pose)
            ctx.stream(item.name)["rest_windows"] = windows
        return pose

    @staticmethod
    def _motion_compensated(item: ImuSettings, ctx: PrepareContext, s: ImuSeries) -> ImuSeries:
        """``s`` (not empty) with the frame's acceleration predicted from θref taken out of
        its accelerometer; the samples no stretch of the reference covers are counted."""
        t = s.stamp_ns + int(round(item.time_offset * 1e9))  # on the reference clock
        acc, covered = frame_acceleration(ctx.robot, ctx.reference_motion(), item.frame, t)
        ctx.stream(item.name)["motion_compensation"] = {
            "samples": int(covered.sum()), "not_covered": int((~covered).sum()),
            "rms_m_s2": round(float(np.sqrt(np.mean(np.sum(acc ** 2, axis=1)))), 4)}
        return compensated(s, acc, item.mount)

    def prepare(self, item: ImuSettings, ctx: PrepareContext) -> None:
        pose = self._orientation(item, ctx)
        if item.time_offset != 0.0:  # onto the reference clock
            pose = PoseSeries(pose.stamp_ns + int(round(item.time_offset * 1e9)), pose.position,
                              pose.quat_xyzw)
        if item.mount != (0.0, 0.0, 0.0, 1.0):  # the frame's orientation: q_imu ⊙ q_mount⁻¹
            pose = PoseSeries(pose.stamp_ns, pose.position,
                              quat.mul(pose.quat_xyzw, quat.conj(np.asarray(item.mount))))
        if item.align_yaw:
            ref = ctx.reference
            assert ref is not None  # the reference kind runs first
            col = {n: i for i, n in enumerate(ref.names)}
            pose, yaw = align_yaw(ctx.robot, pose, item.frame, ref, col)
            ctx.stream(item.name)["yaw_alignment_deg"] = round(float(np.degrees(yaw)), 3)
        ctx.observations[item.name] = ObservationSeries(
            pose.stamp_ns, pose.quat_xyzw, ctx.age_ns(item.max_age),
            "slerp" if item.interpolation == "slerp" else "latest")
        ctx.tick_streams.setdefault(item.topic, pose.stamp_ns)

    def terms(self, item: ImuSettings, robot: RobotModel) -> list[Term]:
        M = None if item.bingham_M is None else np.asarray(item.bingham_M)
        try:
            return [FrameOrientation(item.name, item.frame, item.bingham, M,
                                     world_from_base=robot.base_rotation(),
                                     tilt_bias_rad=float(np.radians(item.tilt_bias_deg)),
                                     tilt_bias_time_s=item.tilt_bias_time,
                                     mount_sd_rad=np.radians(item.mount_sd_deg),
                                     mount=item.mount, mount_time_s=item.mount_error_time)]
        except ValueError as err:
            raise ConfigError(f"imu.{item.name}: {err}") from err
