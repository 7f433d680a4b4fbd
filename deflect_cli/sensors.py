"""Likelihood terms of the particle filter, one small object per sensor (paper, Sec. III-C).

Each term declares which frames it needs (positions and/or orientations), and adds its
log-likelihood for every particle into an ``(N,)`` buffer given the step's observation.
A missing observation (any NaN in it) is never passed in: the filter skips the term, which is
the paper's rule that an unobserved sensor contributes log-likelihood 0. A new kind of sensor
is a new subclass of :class:`SensorTerm`; the filter does not change.

Layout: the filter keeps particles as ``theta (m, N)`` (effective angles) and frame poses as
``pos (F, 3, N)``, ``quat (F, 4, N)`` (xyzw, w >= 0) so that every loop over particles is
contiguous; the kernels are compiled because this is the filter's per-step hot path.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import i0e

from deflect_cli.distributions import bingham_log_normalizer
from deflect_cli.fastmath import sincos

FloatArray = NDArray[np.float64]


@dataclass
class StepContext:
    """What a term may read at one step: effective angles and the FK of the needed frames."""

    theta: FloatArray  # (m, N)
    pos: FloatArray  # (F, 3, N)
    quat: FloatArray  # (F, 4, N)


class SensorTerm(ABC):
    """One factor of the likelihood, eq. (likhood) of the paper."""

    name: str
    obs_size: int
    position_frames: tuple[str, ...] = ()
    orientation_frames: tuple[str, ...] = ()

    def bind(self, frame_index: Mapping[str, int]) -> None:
        """Learn where the filter's FK puts this term's frames."""
        self._fidx = [frame_index[f] for f in self.position_frames + self.orientation_frames]

    def is_missing(self, obs: FloatArray) -> bool:
        """Whether this step's observation is missing (any NaN): the term is then skipped."""
        return bool(np.isnan(obs).any())

    @abstractmethod
    def loglik(self, ctx: StepContext, obs: FloatArray, out: FloatArray) -> None:
        """Write the log-likelihood of observation ``obs (obs_size,)`` into ``out (N,)``."""


class ReferenceAngles(SensorTerm):
    """θref given θeff: independent von Mises VM(κw, 0) on u − x per joint (paper, eq. kappaw).

    ``obs`` is θref (m,); joints whose value is NaN (absent from the message) are skipped, so
    unlike other terms a partly missing observation is used for the joints it has.
    """

    def __init__(self, m: int, kappa: float | ArrayLike, name: str = "reference") -> None:
        kappa_arr = np.broadcast_to(np.asarray(kappa, dtype=float), (m,)).copy()
        if np.any(kappa_arr < 0) or not np.all(np.isfinite(kappa_arr)):
            raise ValueError("'kappa' must be finite and >= 0")
        self.name = name
        self.obs_size = m
        self.kappa = kappa_arr
        # log(2π I0(κ)) with I0(κ) = i0e(κ) e^κ; the kernel uses κ(cos d − 1) − log(2π i0e(κ))
        self._log_norm = np.log(2.0 * np.pi * i0e(kappa_arr))

    def is_missing(self, obs: FloatArray) -> bool:
        return bool(np.isnan(obs).all())

    def loglik(self, ctx: StepContext, obs: FloatArray, out: FloatArray) -> None:
        _vm_kernel(ctx.theta, obs, self.kappa, self._log_norm, out)


class FramePosition(SensorTerm):
    """Observed position of a frame: N(0, Σ) on p_obs − Pos(F; x) (paper, Sec. III-C)."""

    def __init__(self, name: str, frame: str, cov: ArrayLike) -> None:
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
        self.obs_size = 3
        self.frame = frame
        self.position_frames = (frame,)
        self.cov = cov_arr
        self._Linv = np.linalg.inv(L)
        # −½ log det(2πΣ) = −(3/2) log 2π − Σ log L_ii
        self._log_norm = 1.5 * np.log(2.0 * np.pi) + float(np.sum(np.log(np.diag(L))))

    def loglik(self, ctx: StepContext, obs: FloatArray, out: FloatArray) -> None:
        _gauss3_kernel(ctx.pos, self._fidx[0], obs, self._Linv, self._log_norm, out)


class FrameOrientation(SensorTerm):
    """Observed orientation of a frame: Bingham(M, λ) on q_obs ⊙ Rot(F; x)⁻¹ (paper, Sec. III-C).

    The residual is taken in this order (observation times the inverse prediction) so that it
    is a rotation expressed in the world: with λ = (l, l, 0, 0) and M = I, every rotation about
    the world z axis has the same density, which absorbs a 6-axis IMU's yaw drift.
    """

    def __init__(self, name: str, frame: str, lam: ArrayLike, M: ArrayLike | None = None) -> None:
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
        self._log_norm = float(bingham_log_normalizer(self.lam))

    def loglik(self, ctx: StepContext, obs: FloatArray, out: FloatArray) -> None:
        q = obs / np.sqrt(obs @ obs)
        _bingham_kernel(ctx.quat, self._fidx[0], q, self._A, self._log_norm, out)


def frames_needed(terms: Sequence[SensorTerm]) -> tuple[str, ...]:
    """The union of the terms' frames, in first-seen order."""
    seen: dict[str, None] = {}
    for t in terms:
        for f in t.position_frames + t.orientation_frames:
            seen.setdefault(f, None)
    return tuple(seen)


@numba.njit(cache=True, fastmath=True)
def _vm_kernel(theta, u, kappa, log_norm, out):  # type: ignore[no-untyped-def]
    m, N = theta.shape
    for n in range(N):
        out[n] = 0.0
    for j in range(m):
        uj = u[j]
        if uj != uj:  # NaN: joint absent at this tick
            continue
        k = kappa[j]
        c = -log_norm[j] - k
        for n in range(N):
            out[n] += k * sincos(uj - theta[j, n])[1] + c


@numba.njit(cache=True, fastmath=True)
def _gauss3_kernel(pos, f, p_obs, Linv, log_norm, out):  # type: ignore[no-untyped-def]
    N = pos.shape[2]
    for n in range(N):
        d0 = p_obs[0] - pos[f, 0, n]
        d1 = p_obs[1] - pos[f, 1, n]
        d2 = p_obs[2] - pos[f, 2, n]
        z0 = Linv[0, 0] * d0
        z1 = Linv[1, 0] * d0 + Linv[1, 1] * d1
        z2 = Linv[2, 0] * d0 + Linv[2, 1] * d1 + Linv[2, 2] * d2
        out[n] = -0.5 * (z0 * z0 + z1 * z1 + z2 * z2) - log_norm


@numba.njit(cache=True, fastmath=True)
def _bingham_kernel(quat, f, q, A, log_norm, out):  # type: ignore[no-untyped-def]
    N = quat.shape[2]
    qx, qy, qz, qw = q[0], q[1], q[2], q[3]
    for n in range(N):
        # r = q_obs ⊙ conj(p)
        px, py, pz, pw = -quat[f, 0, n], -quat[f, 1, n], -quat[f, 2, n], quat[f, 3, n]
        r0 = qw * px + qx * pw + qy * pz - qz * py
        r1 = qw * py - qx * pz + qy * pw + qz * px
        r2 = qw * pz + qx * py - qy * px + qz * pw
        r3 = qw * pw - qx * px - qy * py - qz * pz
        s = (A[0, 0] * r0 * r0 + A[1, 1] * r1 * r1 + A[2, 2] * r2 * r2 + A[3, 3] * r3 * r3
             + 2.0 * (A[0, 1] * r0 * r1 + A[0, 2] * r0 * r2 + A[0, 3] * r0 * r3
                      + A[1, 2] * r1 * r2 + A[1, 3] * r1 * r3 + A[2, 3] * r2 * r3))
        out[n] = s - log_norm
