"""The tilt at rest from the accelerometer itself, where an attitude stage's low-pass leaks.

An attitude stage's tilt comes from the accelerometer through a low-pass of seconds (VQF's
``tau_acc`` 3 s, run forwards and backwards offline): during a hold after a move its tilt
still carries the move's accelerations. Measured on simulated arm4 recordings (BMI088 noise):
offline VQF's tilt error during 3 s holds varies from 0.07° to 0.21°, while the mean of the
accelerometer over the same hold is off by 0.10–0.115° — its bias (1.9 mg), the same in every
hold, which a calibration fits as a nuisance. Where the IMU rests, this stage replaces the
stage's tilt by the accelerometer mean's and keeps the stage's heading (the rotation about the
world vertical, which the accelerometer cannot see).

Rest: the gyro's magnitude, averaged over ``window_s``, below ``gyro_deg_s`` and the
accelerometer's magnitude within ``accel_g`` of 1 g, for at least ``min_rest_s``; each rest
window is trimmed by ``trim_s`` at both ends and the accelerometer averaged over what remains.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from deflect_cli import quat
from deflect_cli.series import ImuSeries, PoseSeries

FloatArray = NDArray[np.float64]

GRAVITY = 9.80665
_UP = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class RestSettings:
    gyro_deg_s: float = 1.0
    accel_g: float = 0.02
    window_s: float = 0.2
    min_rest_s: float = 0.6
    trim_s: float = 0.1


def _moving_mean(x: FloatArray, n: int) -> FloatArray:
    """Centred moving mean over n samples (shorter at the ends)."""
    if n <= 1 or x.shape[0] == 0:
        return x
    c = np.cumsum(np.concatenate([[0.0], x]))
    lo = np.clip(np.arange(x.shape[0]) - n // 2, 0, x.shape[0])
    hi = np.clip(np.arange(x.shape[0]) + n - n // 2, 0, x.shape[0])
    return np.asarray((c[hi] - c[lo]) / np.maximum(hi - lo, 1))


def rest_windows(imu: ImuSeries, settings: RestSettings = RestSettings()
                 ) -> list[tuple[int, int]]:
    """Sample index ranges [start, stop) where the IMU rests (module docstring)."""
    n = len(imu)
    if n < 2:
        return []
    dt = float(np.median(np.diff(imu.stamp_ns))) * 1e-9
    if not dt > 0:
        return []
    w = max(1, int(round(settings.window_s / dt)))
    gyro = _moving_mean(np.linalg.norm(imu.gyro, axis=1), w)
    acc = np.abs(np.linalg.norm(imu.accel, axis=1) / GRAVITY - 1.0)
    still = (gyro < np.radians(settings.gyro_deg_s)) & (_moving_mean(acc, w) < settings.accel_g)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], still.astype(np.int8), [0]])))
    trim = int(round(settings.trim_s / dt))
    out = []
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        a2, b2 = a + trim, b - trim
        # a gap in the stamps inside the window is not rest: the IMU's motion is unknown there
        if (b2 - a2) * dt >= settings.min_rest_s - 2 * settings.trim_s and b2 > a2:
            span = (imu.stamp_ns[b2 - 1] - imu.stamp_ns[a2]) * 1e-9
            if span <= 1.5 * (b2 - a2) * dt:
                out.append((int(a2), int(b2)))
    return out


def rest_corrected(imu: ImuSeries, pose: PoseSeries,
                   settings: RestSettings = RestSettings()) -> tuple[PoseSeries, int]:
    """``pose`` (the stage's output for ``imu``) with the tilt of every rest window replaced by
    the accelerometer mean's, the stage's heading kept; and the number of windows."""
    q = pose.quat_xyzw.copy()
    windows = rest_windows(imu, settings)
    for a, b in windows:
        a_mean = imu.accel[a:b].mean(axis=0)
        a_mean = a_mean / np.linalg.norm(a_mean)  # the world's up in IMU axes, at rest
        # the smallest rotation Δ taking a_mean onto the stage's up (both in IMU axes): q ⊙ Δ
        # maps a_mean to the world's up with the stage's heading kept
        up_stage = quat.rotate(quat.conj(q[a:b]), _UP)
        axis = np.cross(a_mean, up_stage)
        s = np.linalg.norm(axis, axis=1)
        c = np.clip(up_stage @ a_mean, -1.0, 1.0)
        half = 0.5 * np.arctan2(s, c)
        unit = axis / np.where(s > 1e-15, s, 1.0)[:, None]
        delta = np.concatenate([unit * np.sin(half)[:, None], np.cos(half)[:, None]], axis=1)
        q[a:b] = quat.mul(q[a:b], delta)
    return PoseSeries(pose.stamp_ns, pose.position, quat.normalize(q)), len(windows)
