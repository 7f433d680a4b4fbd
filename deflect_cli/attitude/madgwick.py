"""The IMU stage: a 6-axis Madgwick filter turning gyro + accelerometer samples into orientations.

Role: the paper ("Estimating Effective Joint Angles from IMU") filters each IMU "by applying
Madgwick filter without magnetic option"; the resulting link orientations are what the particle
filter's IMU likelihood and the direct-fusion baseline consume. Without a magnetometer the yaw
about gravity is unobserved: it starts at 0 and drifts with the gyro's bias (the paper's
"Probabilistic Representation of IMU drift").

Algorithm: Madgwick, "An efficient orientation filter for inertial and inertial/magnetic sensor
arrays" (2010 report), IMU-only branch, the same equations as ``ahrs.filters.Madgwick.updateIMU``
(ahrs 0.4.0), which the tests reproduce sample by sample to 1e-9:

* rate of change from the gyro, ``q̇_ω = ½ q ⊗ (0, ω)`` (report eq. 12);
* objective ``f = R(q)ᵀ e_z − â`` with ``â = a/‖a‖`` (eq. 25), Jacobian ``J`` (eq. 26);
* normalised gradient step ``q̇ = q̇_ω − β ∇f/‖∇f‖`` with ``∇f = Jᵀ f`` (eqs. 33–34);
* Euler integration ``q ← (q + q̇ Δt)/‖·‖`` (eq. 13), Δt from the sample stamps.

Conventions: quaternions are xyzw at this module's boundary (``deflect_cli.quat``); the kernel
works in wxyz internally (the report's and ahrs' order). The output ``q`` is the orientation of
the IMU frame in a gravity-aligned world frame (z up): ``R(q)`` maps IMU axes to world axes, so a
resting accelerometer reads ``R(q)ᵀ (0, 0, g)``. Yaw is arbitrary (0 at each initialisation).

Special cases, where this module differs from or adds to ``ahrs``:

* Initialisation (ahrs' ``acc2q`` formula, applied to a mean): from ``ā``, the mean of the first
  ``init_samples`` accelerometer samples of a segment that have a non-zero norm,
  ``roll = atan2(ā_y, ā_z)``, ``pitch = atan2(−ā_x, √(ā_y² + ā_z²))``, ``yaw = 0`` and
  ``q = R_z(0) R_y(pitch) R_x(roll)``, i.e. wxyz
  ``(c_r c_p, s_r c_p, c_r s_p, −s_r s_p)`` with ``c_r = cos(roll/2)`` etc. The segment's first
  output sample is this quaternion; later samples are updates. If all samples of the window are
  zero the identity is used.
* Gap rule: a Δt larger than ``max_gap_s`` (a lost stream) or a non-positive Δt (a duplicated or
  out-of-order stamp) cannot be integrated; the filter re-initialises from the accelerometer at
  that sample (a new segment) and counts it in ``StreamCounts.dropped`` under
  ``"reinit_after_gap"`` or ``"reinit_after_nonpositive_dt"``. These reasons count events, not
  removed samples: every input sample has an output (``kept == read``).
* A zero accelerometer vector (free fall, or a reader's placeholder) skips the correction step
  for that sample (as ahrs does), so it cannot produce NaN; a zero gradient (the objective is
  already at a stationary point) skips it too.
* A zero gyro vector: ahrs returns ``q`` unchanged (no correction either); this module still
  applies the accelerometer correction, as the report's equations do, so a perfectly still
  simulated IMU converges to its tilt. On real data (never exactly zero) the two agree.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray

from deflect_cli import quat
from deflect_cli.series import ImuSeries, PoseSeries, StreamCounts

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class MadgwickSettings:
    """Parameters of :func:`madgwick`.

    gain : β of the report (rad/s), the gradient-step size; 0.033 is the report's and ahrs'
        IMU default. 0 integrates the gyro only.
    init_samples : number of accelerometer samples averaged for the initial tilt (>= 1)
    max_gap_s : a stamp difference above this (s) re-initialises the filter
    """

    gain: float = 0.033
    init_samples: int = 10
    max_gap_s: float = 0.5

    def __post_init__(self) -> None:
        if not (np.isfinite(self.gain) and self.gain >= 0.0):
            raise ValueError(f"gain: must be a finite number >= 0, got {self.gain!r}")
        n = self.init_samples
        if isinstance(n, bool) or not isinstance(n, int | np.integer):
            raise ValueError(f"init_samples: must be an integer, got {self.init_samples!r}")
        if self.init_samples < 1:
            raise ValueError(f"init_samples: must be >= 1, got {self.init_samples}")
        if not (np.isfinite(self.max_gap_s) and self.max_gap_s > 0.0):
            raise ValueError(f"max_gap_s: must be a finite number > 0, got {self.max_gap_s!r}")


_DEFAULT_SETTINGS = MadgwickSettings()  # frozen, so one shared default instance is safe


def madgwick(
    imu: ImuSeries, settings: MadgwickSettings = _DEFAULT_SETTINGS
) -> tuple[PoseSeries, StreamCounts]:
    """Orientation of the IMU frame in a gravity-aligned world, one per sample.

    Parameters
    ----------
    imu : ImuSeries
        ``stamp_ns (T,)`` int64 ascending, ``gyro (T, 3)`` rad/s, ``accel (T, 3)`` m/s², finite.
        ``quat_xyzw`` is ignored (the filter computes its own orientation).
    settings : MadgwickSettings

    Returns
    -------
    poses : PoseSeries
        ``stamp_ns (T,)`` the input stamps, ``quat_xyzw (T, 4)`` unit, ``position (T, 3)`` NaN.
    counts : StreamCounts
        ``read = kept = T``; ``dropped`` counts re-initialisations by reason (see module doc).

    Raises
    ------
    ValueError
        If the arrays have the wrong shapes or contain non-finite values.
    """
    stamp = np.asarray(imu.stamp_ns)
    gyro = np.ascontiguousarray(imu.gyro, dtype=np.float64)
    accel = np.ascontiguousarray(imu.accel, dtype=np.float64)
    if stamp.ndim != 1 or not np.issubdtype(stamp.dtype, np.integer):
        raise ValueError(f"imu.stamp_ns: must be a (T,) integer array, got {stamp.dtype} "
                         f"{stamp.shape}")
    T = stamp.shape[0]
    if gyro.shape != (T, 3):
        raise ValueError(f"imu.gyro: must have shape ({T}, 3), got {gyro.shape}")
    if accel.shape != (T, 3):
        raise ValueError(f"imu.accel: must have shape ({T}, 3), got {accel.shape}")
    for name, arr in (("imu.gyro", gyro), ("imu.accel", accel)):
        bad = ~np.isfinite(arr).all(axis=1)
        if bad.any():
            raise ValueError(f"{name}: non-finite values at sample {int(np.argmax(bad))} "
                             f"({int(bad.sum())} samples)")

    counts = StreamCounts(read=T, kept=T)
    if T == 0:
        empty = np.empty((0, 3))
        return PoseSeries(stamp.astype(np.int64), empty, np.empty((0, 4))), counts

    # Δt per sample from the stamp differences (dt[0] is unused: sample 0 starts a segment).
    # Differences are taken in int64 ns before converting, so they are exact.
    dt = np.zeros(T)
    dt[1:] = np.diff(stamp.astype(np.int64)).astype(np.float64) * 1e-9
    gap = np.zeros(T, dtype=np.bool_)
    gap[1:] = dt[1:] > settings.max_gap_s
    nonpos = np.zeros(T, dtype=np.bool_)
    nonpos[1:] = dt[1:] <= 0.0
    start = gap | nonpos
    start[0] = True
    counts.drop("reinit_after_gap", int(gap.sum()))
    counts.drop("reinit_after_nonpositive_dt", int(nonpos.sum()))

    q_wxyz = np.empty((T, 4))
    _madgwick_kernel(gyro, accel, dt, start, float(settings.gain), int(settings.init_samples),
                     q_wxyz)
    position = np.full((T, 3), np.nan)
    return PoseSeries(stamp.astype(np.int64), position, quat.wxyz_to_xyzw(q_wxyz)), counts


@numba.njit(cache=True)
def _acc2q(ax, ay, az):  # type: ignore[no-untyped-def]
    """wxyz quaternion with yaw 0 whose gravity direction is (ax, ay, az) (ahrs' acc2q)."""
    n = np.sqrt(ax * ax + ay * ay + az * az)
    if n == 0.0:
        return 1.0, 0.0, 0.0, 0.0
    ax /= n
    ay /= n
    az /= n
    ex = np.arctan2(ay, az)  # roll
    ey = np.arctan2(-ax, np.sqrt(ay * ay + az * az))  # pitch
    cx2 = np.cos(ex / 2.0)
    sx2 = np.sin(ex / 2.0)
    cy2 = np.cos(ey / 2.0)
    sy2 = np.sin(ey / 2.0)
    w, x, y, z = cx2 * cy2, sx2 * cy2, cx2 * sy2, -sx2 * sy2  # R_y(pitch) R_x(roll)
    m = np.sqrt(w * w + x * x + y * y + z * z)
    return w / m, x / m, y / m, z / m


# Why numba: a 200 Hz IMU over a long recording is 100k+ samples and the update is inherently
# sequential; ahrs' per-sample Python loop is ~100x slower than this compiled loop.
@numba.njit(cache=True)
def _madgwick_kernel(gyro, accel, dt, start, beta, init_samples, out):  # type: ignore[no-untyped-def]
    T = gyro.shape[0]
    qw, qx, qy, qz = 1.0, 0.0, 0.0, 0.0
    for t in range(T):
        if start[t]:
            # Mean of the segment's first init_samples non-zero accelerometer samples.
            sx, sy, sz = 0.0, 0.0, 0.0
            k = t
            used = 0
            while k < T and used < init_samples and (k == t or not start[k]):
                a0, a1, a2 = accel[k, 0], accel[k, 1], accel[k, 2]
                if a0 != 0.0 or a1 != 0.0 or a2 != 0.0:
                    sx += a0
                    sy += a1
                    sz += a2
                    used += 1
                k += 1
            if used > 0:
                qw, qx, qy, qz = _acc2q(sx / used, sy / used, sz / used)
            else:
                qw, qx, qy, qz = 1.0, 0.0, 0.0, 0.0
        else:
            # ahrs normalises the a-priori quaternion before using it (Quaternion(q)).
            n = np.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
            qw, qx, qy, qz = qw / n, qx / n, qy / n, qz / n
            gx, gy, gz = gyro[t, 0], gyro[t, 1], gyro[t, 2]
            # q̇_ω = ½ q ⊗ (0, ω)  (report eq. 12)
            dw = 0.5 * (-qx * gx - qy * gy - qz * gz)
            dx = 0.5 * (qw * gx + qy * gz - qz * gy)
            dy = 0.5 * (qw * gy - qx * gz + qz * gx)
            dz = 0.5 * (qw * gz + qx * gy - qy * gx)
            a0, a1, a2 = accel[t, 0], accel[t, 1], accel[t, 2]
            an = np.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
            if an > 0.0:  # zero acceleration: no gravity direction, gyro only (as ahrs)
                a0, a1, a2 = a0 / an, a1 / an, a2 / an
                # objective f = R(q)ᵀ e_z − â  (eq. 25)
                f0 = 2.0 * (qx * qz - qw * qy) - a0
                f1 = 2.0 * (qw * qx + qy * qz) - a1
                f2 = 2.0 * (0.5 - qx * qx - qy * qy) - a2
                if f0 != 0.0 or f1 != 0.0 or f2 != 0.0:
                    # ∇f = Jᵀ f with J of eq. 26 (rows: f0, f1, f2; columns: w, x, y, z)
                    g0 = -2.0 * qy * f0 + 2.0 * qx * f1
                    g1 = 2.0 * qz * f0 + 2.0 * qw * f1 - 4.0 * qx * f2
                    g2 = -2.0 * qw * f0 + 2.0 * qz * f1 - 4.0 * qy * f2
                    g3 = 2.0 * qx * f0 + 2.0 * qy * f1
                    gn = np.sqrt(g0 * g0 + g1 * g1 + g2 * g2 + g3 * g3)
                    if gn > 0.0:  # a stationary point of f: no descent direction
                        dw -= beta * g0 / gn  # eq. 33
                        dx -= beta * g1 / gn
                        dy -= beta * g2 / gn
                        dz -= beta * g3 / gn
            h = dt[t]
            qw, qx, qy, qz = qw + dw * h, qx + dx * h, qy + dy * h, qz + dz * h  # eq. 13
            n = np.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
            qw, qx, qy, qz = qw / n, qx / n, qy / n, qz / n
        out[t, 0] = qw
        out[t, 1] = qx
        out[t, 2] = qy
        out[t, 3] = qz
