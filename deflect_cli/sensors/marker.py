"""Markers (camera, motion capture, AR tags): a tracked frame's pose, fused or scored as truth.

Config: ``[[marker]]`` tables. A marker reads PoseStamped, PoseWithCovarianceStamped,
TransformStamped, Odometry or a ``/tf`` chain; with ``relative_to`` the observation is the pose
relative to a base marker, ``inv(T_cam_base)·T_cam_marker`` (the paper's AR markers on the hand
and the base). ``role = "truth"`` markers are never fused: ``compare`` scores against them.

Term (``role = "observe"``): a Gaussian N(0, Σ) on ``p_obs − Pos(F; x)`` (paper, Sec. III-C),
and, when ``orientation_bingham`` is given, a Bingham term on the marker's orientation
``q_obs ⊙ Rot(F; x)⁻¹`` in the base frame beside it (a full-pose marker). A camera or
motion-capture system has no yaw drift, so the orientation term is unimodal by default
(λ = (l1, l2, l3, 0)). The observation is the pose (7,): position xyz, quaternion xyzw.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from deflect_cli.configkeys import covariance, key, number, numbers, optional, string
from deflect_cli.distributions import bingham_log_normalizer
from deflect_cli.errors import ConfigError, TopicError
from deflect_cli.io.align import relative_pose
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
from deflect_cli.sensors.kernels import bingham_kernel, gauss3_kernel
from deflect_cli.series import PoseSeries, TimeSource


@dataclass(frozen=True, kw_only=True)
class MarkerSettings:
    """``[[marker]]``: one tracked frame."""

    name: str = key(string())
    topic: str = key(string())
    frame: str = key(string())  # URDF frame the marker pose belongs to
    # m²: diag(Σ) or 3×3; the default 5 mm per axis (1σ), a camera's — give a tracker's own
    covariance: tuple[Any, ...] = key(covariance, (2.5e-5, 2.5e-5, 2.5e-5))
    role: str = key(string(("observe", "truth")), "observe")
    relative_to: str | None = key(optional(string()), None)
    parent_frame: str | None = key(optional(string()), None)
    child_frame: str | None = key(optional(string()), None)
    max_age: float | None = key(optional(number(0.0, lo_open=True)), None)
    time_source: TimeSource | None = key(optional(string(("header", "log"))), None)
    # the pose between the samples around a tick (position linear, orientation slerp), or latest
    interpolation: str = key(string(("linear", "latest")), "linear")
    # λ (xyzw, M = I) of a Bingham term on the orientation: the marker is fused as a full pose
    orientation_bingham: tuple[float, ...] | None = key(optional(numbers(4, hi=0.0)), None)


class FramePose(Term):
    """Observed pose of a frame: N(0, Σ) on the position residual, and optionally
    Bingham(I, λ) on the orientation residual q_obs ⊙ Rot(F; x)⁻¹ (module doc)."""

    def __init__(self, name: str, frame: str, cov: ArrayLike,
                 orientation_lam: ArrayLike | None = None) -> None:
        cov_arr = np.asarray(cov, dtype=float)
        if cov_arr.shape == (3,):
            cov_arr = np.diag(cov_arr)
        if cov_arr.shape != (3, 3):
            raise ValueError("'cov' must be 3 variances or a 3x3 matrix")
        try:
            L = np.linalg.cholesky(cov_arr)
        except np.linalg.LinAlgError as err:
            raise ValueError("'cov' must be symmetric positive definite") from err
        self.name = name
        self.obs_size = 7
        self.frame = frame
        self.position_frames = (frame,)
        self.cov = cov_arr
        self._Linv = np.linalg.inv(L)
        # −½ log det(2πΣ) = −(3/2) log 2π − Σ log L_ii
        self._log_norm = 1.5 * np.log(2.0 * np.pi) + float(np.sum(np.log(np.diag(L))))
        self.lam: FloatArray | None = None
        if orientation_lam is not None:
            lam = np.asarray(orientation_lam, dtype=float)
            if lam.shape != (4,) or not np.all(np.isfinite(lam)):
                raise ValueError("'orientation_lam' must be 4 finite values (xyzw order)")
            self.lam = lam - lam.max()
            self._A = np.diag(self.lam)
            self._q_log_norm = float(bingham_log_normalizer(self.lam))
            self.orientation_frames = (frame,)
            self._tmp = np.empty(0)

    def temper(self, weight: float) -> bool:
        # w·(−½|L⁻¹d|² − log_norm): L⁻¹ scaled by √w; the Bingham part as FrameOrientation's
        self._Linv = self._Linv * np.sqrt(weight)
        self._log_norm *= weight
        if self.lam is not None:
            self._A = self._A * weight
            self._q_log_norm *= weight
        return True

    def loglik(self, ctx: StepContext, obs: FloatArray, out: FloatArray) -> None:
        N = out.shape[0]
        gauss3_kernel(ctx.pos, self._fidx[0], obs[:3], self._Linv, self._log_norm, out, 0, N)
        if self.lam is not None:
            if self._tmp.shape != out.shape:
                self._tmp = np.empty_like(out)
            q = unit(obs[3:])
            bingham_kernel(ctx.quat, self._fidx[1], q, self._A, self._q_log_norm, self._tmp,
                           0, N)
            out += self._tmp

    def kernel(self) -> KernelSpec:
        if self.lam is None:
            return KernelSpec("gaussian3", position_frame=self._fidx[0], Linv=self._Linv,
                              gauss_log_norm=self._log_norm)
        return KernelSpec("pose", position_frame=self._fidx[0], Linv=self._Linv,
                          gauss_log_norm=self._log_norm, orientation_frame=self._fidx[1],
                          A=self._A, bingham_log_norm=self._q_log_norm)

    def kernel_observations(self, obs: FloatArray) -> FloatArray:
        """The position, and the unit quaternion normalised as :meth:`loglik` does."""
        if self.lam is None:
            return obs[:, :3]
        return np.concatenate([obs[:, :3], unit_rows(obs[:, 3:])], axis=1)


class MarkerKind(SensorKind):
    section = "marker"
    settings = MarkerSettings
    likelihood_keys = frozenset({"covariance", "orientation_bingham"})

    def validate(self, item: MarkerSettings, sections: Mapping[str, Any]) -> None:
        if item.relative_to == item.topic:
            raise ConfigError(f"marker.{item.name}.relative_to: cannot be its own topic")

    def requests(self, item: MarkerSettings, config: Any, truth: bool) -> list[StreamRequest]:
        if item.role == "truth" and not truth:
            return []
        src = item.time_source or config.time.source
        is_truth = item.role == "truth"
        reqs = [StreamRequest(f"marker:{item.name}", item.topic, "pose", src,
                              item.parent_frame, item.child_frame, truth=is_truth)]
        if item.relative_to is not None:
            reqs.append(StreamRequest(f"base:{item.name}", item.relative_to, "pose", src,
                                      truth=is_truth))
        return reqs

    def prepare(self, item: MarkerSettings, ctx: PrepareContext) -> None:
        request = f"marker:{item.name}"
        if request not in ctx.read.series:  # a truth marker in a run without truth
            return
        pose = ctx.series(request)
        assert isinstance(pose, PoseSeries)
        if len(pose) == 0:
            raise TopicError(f"marker.{item.name}.topic {item.topic}: no usable samples "
                             f"({drops(ctx.counts(request))})")
        if item.relative_to is not None:
            if f"base:{item.name}" not in ctx.read.series:  # an absent truth marker's base
                return
            base = ctx.series(f"base:{item.name}")
            assert isinstance(base, PoseSeries)
            pose, lost = relative_pose(pose, base, ctx.age_ns(item.max_age))
            ctx.stream(item.name)["dropped_no_base_pose"] = int(lost)
        if item.role == "truth":
            ctx.truth_poses[item.frame] = pose
            return
        ctx.observations[item.name] = ObservationSeries(
            pose.stamp_ns, np.concatenate([pose.position, pose.quat_xyzw], axis=1),
            ctx.age_ns(item.max_age), "pose" if item.interpolation == "linear" else "latest")
        ctx.tick_streams.setdefault(item.topic, pose.stamp_ns)

    def terms(self, item: MarkerSettings, robot: RobotModel) -> list[Term]:
        if item.role != "observe":
            return []
        try:
            return [FramePose(item.name, item.frame, item.covariance, item.orientation_bingham)]
        except ValueError as err:
            which = "orientation_bingham" if "orientation" in str(err) else "covariance"
            raise ConfigError(f"marker.{item.name}.{which}: {err}") from err
