"""The link's own acceleration, predicted from the encoders, taken out of an IMU's accelerometer.

An attitude stage reads the world's vertical from the accelerometer, which also sees the link
accelerating: during a move the specific force is ``R_wiᵀ (a_w − g_w)`` and the stage's tilt
leans towards ``a_w``. Its low-pass (VQF's ``tau_acc`` 3 s, forwards and backwards offline)
averages most of that away, not all; where the lever arm is long (a wrist IMU) the rest is the
largest part of its tilt error. The encoders know the motion: the acceleration of the IMU
frame's origin follows from θref, θ̇ref and θ̈ref through the model, and what is left after
subtracting it, ``R_wiᵀ (a_w − a_model) − R_wiᵀ g_w``, is gravity plus the accelerometer's noise
and bias plus the small part of the motion the rigid model at θref gets wrong (the bend's own
motion; the deflection rotates ``a_model`` by a few degrees).

θref is noisy (encoder quantisation, 0.03° in the simulator), and differentiated twice that noise
would swamp the signal: each stretch of the reference without gaps is resampled onto a uniform
grid and smoothed with a Savitzky–Golay filter (cubic over ``window_s``; equal to
``scipy.signal.savgol_filter(mode="interp")``, tested), which gives the angles and their first
two derivatives in one fit. Samples of
the IMU outside every stretch (before the first reference, in a gap longer than ``max_gap_s``)
keep their accelerometer as read, and are counted.

Measured (``benchmarks/attitude_accuracy.py --section motion``: arm4, UR5, Panda, 40 s, the
simulator's BMI088 noise, encoder noise 0.0005 rad; offline VQF with the rest-tilt stage, tilt
error RMS in degrees, seeds 1 and 2): Panda link6 0.256 → 0.164 and 0.210 → 0.068, link4 0.143
→ 0.128 and 0.114 → 0.073; UR5 wrist_2 0.100 → 0.083 and 0.050 → 0.029; IMUs close to their
joint's axis (arm4 link2, UR5 upper arm, Panda link2) unchanged (±0.003). A window of 0.3 s
and 0.6 s measured the same; 0.1 s let the encoder noise through (UR5 wrist_2 0.050 → 0.126).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from deflect_cli import quat
from deflect_cli.kinematics import RobotModel
from deflect_cli.series import ImuSeries, JointStateSeries
from deflect_cli.smoothing import savgol

__all__ = ["MotionSettings", "ReferenceMotion", "compensated", "frame_acceleration",
           "reference_motion", "savgol"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class MotionSettings:
    """How θref is smoothed and differentiated (module docstring).

    window_s : the Savitzky–Golay window (s); a stretch shorter than it uses its own length
    polyorder : the Savitzky–Golay polynomial's degree (3: the acceleration is linear within the
        window, which a minimum-jerk move's is to first order)
    max_gap_s : a longer interval between complete references ends a stretch
    eval_period_s : the model is evaluated this often at most (s), the acceleration interpolated
        linearly in between: it is smooth over ``window_s``, and a 500 Hz reference would
        otherwise cost one Pinocchio pass per message and IMU
    """

    window_s: float = 0.3
    polyorder: int = 3
    max_gap_s: float = 0.2
    eval_period_s: float = 0.01


@dataclass(frozen=True)
class ReferenceMotion:
    """θref smoothed, with its rates and accelerations, on one uniform grid per stretch:
    ``(stamp_ns (K,), theta (K, m), dtheta (K, m), ddtheta (K, m))`` each."""

    segments: tuple[tuple[IntArray, FloatArray, FloatArray, FloatArray], ...]


def _stretches(stamp_ns: IntArray, valid: BoolArray, max_gap_ns: int) -> list[NDArray[np.int64]]:
    """Index arrays of the complete rows, split where the stamps jump by more than max_gap or
    do not increase."""
    idx = np.flatnonzero(valid)
    if idx.size == 0:
        return []
    d = np.diff(stamp_ns[idx])
    cuts = np.flatnonzero((d > max_gap_ns) | (d <= 0)) + 1
    return [s for s in np.split(idx, cuts) if s.size > 0]


def reference_motion(ref: JointStateSeries, joints: Sequence[str],
                     settings: MotionSettings = MotionSettings()) -> ReferenceMotion:
    """Smoothed θref and its first two derivatives for ``joints`` (module docstring)."""
    col = [ref.names.index(j) for j in joints]
    theta = ref.position[:, col]
    valid = np.all(np.isfinite(theta), axis=1)
    segments = []
    for rows in _stretches(ref.stamp_ns, valid, int(round(settings.max_gap_s * 1e9))):
        if rows.size < settings.polyorder + 2:
            continue  # too short to fit: its IMU samples stay as read
        t = (ref.stamp_ns[rows] - ref.stamp_ns[rows[0]]).astype(np.float64) * 1e-9
        dt = float(np.median(np.diff(t)))
        n_grid = int(np.floor(t[-1] / dt + 1e-9)) + 1
        grid = np.arange(n_grid) * dt
        th = np.unwrap(theta[rows], axis=0)  # wrapped continuous joints: one smooth curve
        th_grid = np.stack([np.interp(grid, t, th[:, c]) for c in range(th.shape[1])], axis=1)
        n = int(round(settings.window_s / dt)) | 1
        n = min(n, n_grid if n_grid % 2 else n_grid - 1)
        if n < settings.polyorder + 2:
            continue
        fits = savgol(th_grid, n, settings.polyorder, dt)
        step = max(1, int(np.floor(settings.eval_period_s / dt + 1e-9)))
        keep = np.arange(0, n_grid, step)
        if keep[-1] != n_grid - 1:
            keep = np.append(keep, n_grid - 1)
        stamps = ref.stamp_ns[rows[0]] + np.round(grid[keep] * 1e9).astype(np.int64)
        value, rate, accel = fits
        segments.append((stamps, value[keep], rate[keep], accel[keep]))
    return ReferenceMotion(tuple(segments))


def frame_acceleration(robot: RobotModel, motion: ReferenceMotion, frame: str,
                       stamp_ns: IntArray) -> tuple[FloatArray, BoolArray]:
    """The acceleration of ``frame``'s origin in its own axes at ``stamp_ns`` (T, 3), m/s², and
    which stamps a stretch of the reference covers (the others get 0)."""
    out = np.zeros((stamp_ns.shape[0], 3))
    covered = np.zeros(stamp_ns.shape[0], dtype=np.bool_)
    for stamps, th, dth, ddth in motion.segments:
        inside = (stamp_ns >= stamps[0]) & (stamp_ns <= stamps[-1])
        if not inside.any():
            continue
        acc = robot.frame_acceleration(th, dth, ddth, frame)
        t = (stamp_ns[inside] - stamps[0]).astype(np.float64)
        ts = (stamps - stamps[0]).astype(np.float64)
        out[inside] = np.stack([np.interp(t, ts, acc[:, c]) for c in range(3)], axis=1)
        covered |= inside
    return out, covered


def compensated(imu: ImuSeries, accel_frame: FloatArray,
                mount_xyzw: Sequence[float] = (0.0, 0.0, 0.0, 1.0)) -> ImuSeries:
    """``imu`` with the frame's acceleration (in the frame's axes, one row per sample) taken
    out of its accelerometer: rotated into the IMU's axes by the mount first (a vector v in IMU
    axes is R(mount)·v in the frame's)."""
    a_imu = quat.rotate(quat.conj(np.asarray(mount_xyzw, dtype=float)), accel_frame)
    return ImuSeries(imu.stamp_ns, imu.gyro, imu.accel - a_imu, imu.quat_xyzw)
