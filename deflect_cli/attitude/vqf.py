"""VQF attitude stages: gyro + accelerometer samples to orientations with the ``vqf`` package.

Role: an alternative to the Madgwick stage (:mod:`.madgwick`) with the same
contract. VQF (D. Laidig and T. Seel, "VQF: Highly accurate IMU orientation estimation with bias
estimation and magnetic disturbance rejection", Information Fusion 91, 2023; the ``vqf``
package, MIT) low-passes the accelerometer in an almost-inertial frame, estimates the gyro bias
(during rest and during motion) and detects rest. Two stages:

* :func:`vqf` — the causal filter (``vqf.VQF.updateBatch``);
* :func:`vqf_offline` — ``vqf.offlineVQF``: forward and backward runs whose bias estimates are
  fused, then the bias-corrected gyro is integrated and the inclination corrected with a
  zero-phase (forward-backward) low-pass of the accelerometer. It uses future samples, which
  deflect can afford: it works on whole recordings.

Only the 6D output (``quat6D``) is used; there is no magnetometer.

Conventions: quaternions are xyzw at this module's boundary; ``vqf`` returns wxyz, converted in
one place (:func:`_quat6d_xyzw`). The output ``q`` is the orientation of the IMU frame in a
gravity-aligned world frame (z up): ``R(q)`` maps IMU axes to world axes, so a resting
accelerometer reads ``R(q)ᵀ (0, 0, g)`` — VQF's ``q_ES`` (sensor to earth, ENU earth), the same
convention as the Madgwick stage (tested). Yaw is arbitrary (a 6-axis IMU has no heading).
Time is int64 ns, rates rad/s, accelerations m/s² (specific force, +g upwards at rest).

Sampling. VQF assumes one fixed sample time ``Ts``; real stamps have gaps, jitter and missing
samples. This module:

1. Splits the series into *segments* at a stamp difference above ``max_gap_s`` (a lost stream)
   and at a non-positive one (a duplicated or out-of-order stamp). Each segment runs a fresh
   filter; the events are counted in ``StreamCounts.dropped`` as ``"reinit_after_gap"`` and
   ``"reinit_after_nonpositive_dt"`` (events, not removed samples: ``kept == read``), as in the
   Madgwick stage.
2. If every stamp of a segment lies within ``grid_tolerance`` periods of the straight line
   through its first and last stamps, the segment is a uniform stream (perhaps with stamp
   jitter): VQF runs on the samples as they are, with ``Ts = (t_last − t_first) / (n − 1)``, the
   mean period (a median of jittered differences estimates it less well). On exactly uniform
   stamps (the simulator's) the output is exactly the package's.
3. Otherwise ``Ts`` is the median of the segment's stamp differences (robust to missing samples
   and short intervals; a segment with fewer than ``_MIN_RATE_INTERVALS`` differences uses the
   whole series' median), and the segment is *resampled* onto the grid ``t_first + k·Ts``; VQF
   runs there and the grid orientations are interpolated (slerp) back to the input stamps.
4. The resampling preserves the gyro's integral: a sample ``ω_i`` is read as the rate over
   ``(t_{i-1}, t_i]`` (the convention of VQF's and Madgwick's integration step), and a grid
   sample gets the mean of that piecewise-constant rate over its own interval (grid sample 0
   is the first sample; past the last stamp the last rate is held). Missing samples (a 30 ms
   interval in a 10 ms stream) and irregular intervals therefore integrate the right angle;
   treating them as ``Ts`` would not (one missed sample at 1 rad/s and 100 Hz is a 0.57° step).
   The accelerometer is linearly interpolated (VQF low-passes it with ``tau_acc_s`` anyway).
   A lone sample (a one-sample segment) gets the accelerometer's tilt whatever ``Ts`` is.
5. Refuses (ValueError) a segment where more than ``max_irregular_fraction`` of the stamp
   differences are off ``Ts`` by more than half a period: such stamps have no dominant rate, and
   the median would not describe them.

Why resample rather than accept ``Ts`` = median: on the real recordings in ../shared/data the
off-grid intervals are not symmetric jitter but missing or short samples (x-io CSV: 427 of 13513
intervals are ¾·Ts and 10 are 3·Ts, so the stamps drift 0.88 s from the median grid; Phidgets:
stamp jitter plus ~100 missing samples in 56 s). Measured (``benchmarks/attitude_accuracy.py
--section sampling``: arm4's link3 IMU simulated at 1 kHz, sampled at ~250 Hz; tilt error RMS in
degrees, this module vs ``vqf`` run on the raw samples with Ts = median):

===================================  ==============  ==============
sampling                             offline VQF     causal VQF
===================================  ==============  ==============
uniform 4 ms                         0.111 / 0.111   0.327 / 0.327
1% samples missing                   0.111 / 0.202   0.326 / 0.649
10% samples missing                  0.112 / 1.415   0.324 / 3.114
x-io-like (3.2% ¾·Ts, 0.07% 3·Ts)    0.111 / 0.162   0.326 / 0.353
Phidgets-like (σ 0.15 ms, 0.7% lost) 0.111 / 0.136   0.327 / 0.426
random intervals 1–7 ms              0.114 / 0.335   0.324 / 0.640
4 ms, then 2 ms (rate change)        0.109 / 3.439   0.314 / 8.688
===================================  ==============  ==============

The resampled stages keep the uniform accuracy in every case; even intervals drawn uniformly from
1–15 ms (40% off the median by more than half) measured 0.126 (offline) and 0.339 (causal). The
refusal rule is therefore a guard against stamps that are not one sampled stream, not an
accuracy limit; ``max_irregular_fraction = 1`` disables it.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import vqf as _vqf
from numpy.typing import NDArray

from deflect_cli import quat
from deflect_cli.series import ImuSeries, PoseSeries, StreamCounts

__all__ = ["VqfSettings", "vqf", "vqf_offline"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

_NS = 1_000_000_000
# Fewer stamp differences than this do not define a segment's own rate (a median of 2 is noise).
_MIN_RATE_INTERVALS = 10
# A stamp difference off Ts by more than this fraction of Ts is "irregular" for the refusal rule.
_IRREGULAR_REL = 0.5


@dataclass(frozen=True)
class VqfSettings:
    """Parameters of :func:`vqf` and :func:`vqf_offline`.

    The filter parameters are VQF's (``VQFParams`` of the ``vqf`` package, same meaning, units
    in the names) with VQF's defaults; the last three fields are this module's sampling rules.

    Defaults: VQF's own (tuned by its authors on real IMU data). On the simulated robots
    (``benchmarks/attitude_accuracy.py --section sweep``: arm4, UR5, Panda, 8 IMUs, 40 s) a
    shorter ``bias_forgetting_time_s`` measured better — pooled RMS tilt error causal / offline:
    100 s (default) 0.364° / 0.133°, 30 s 0.286° / 0.116°, 10 s 0.245° / 0.110° — largely
    because the simulator's gyro bias random walk (0.029 °/s/√s) is ~3× what the default assumes
    (0.1 °/s in 100 s). With the walk switched off (arm4 + UR5, seed 2) the offline stage gains
    nothing (0.058° → 0.059°) while the causal one still does (0.228° → 0.168°: faster
    convergence from the initial bias in a 40 s recording). The gain follows the simulator's
    noise model, not a measurement of a real IMU, so the defaults stay VQF's. ``tau_acc_s`` 1.5
    or 6 s, ``bias_sigma_motion_deg_s`` 0.05 or 0.2 and switching motion bias estimation off
    measured the same or worse pooled over the robots; without rest bias estimation the error
    doubles (offline) or triples (causal).

    tau_acc_s : accelerometer low-pass time constant (s), ``tauAcc``; larger trusts the gyro more
    motion_bias_est : estimate the gyro bias during motion, ``motionBiasEstEnabled``
    rest_bias_est : detect rest and estimate the gyro bias during rest, ``restBiasEstEnabled``
    bias_sigma_init_deg_s : initial bias uncertainty (°/s), ``biasSigmaInit``
    bias_forgetting_time_s : time for the bias uncertainty to grow from 0 to 0.1 °/s (s),
        ``biasForgettingTime``
    bias_clip_deg_s : largest expected bias (°/s), ``biasClip``; also caps what counts as rest
    bias_sigma_motion_deg_s : converged bias uncertainty during motion (°/s), ``biasSigmaMotion``
    bias_vertical_forgetting_factor : weight of the artificial zero measurement of the
        unobservable vertical bias during motion, ``biasVerticalForgettingFactor``
    bias_sigma_rest_deg_s : converged bias uncertainty during rest (°/s), ``biasSigmaRest``
    rest_min_t_s : time the signals must stay still before rest is detected (s), ``restMinT``
    rest_filter_tau_s : low-pass time constant of the rest-detection reference (s),
        ``restFilterTau``
    rest_th_gyr_deg_s : gyro deviation threshold for rest (°/s), ``restThGyr``
    rest_th_acc : accelerometer deviation threshold for rest (m/s²), ``restThAcc``
    max_gap_s : a stamp difference above this (s) starts a new segment (a fresh filter)
    grid_tolerance : a segment whose stamps all lie within this fraction of a period of the
        line through its first and last stamps is used as it is; otherwise it is resampled
        (module doc)
    max_irregular_fraction : refuse a segment where more than this fraction of the stamp
        differences are off ``Ts`` by more than ``Ts/2`` (in [0, 1]; 1 never refuses)
    """

    tau_acc_s: float = 3.0
    motion_bias_est: bool = True
    rest_bias_est: bool = True
    bias_sigma_init_deg_s: float = 0.5
    bias_forgetting_time_s: float = 100.0
    bias_clip_deg_s: float = 2.0
    bias_sigma_motion_deg_s: float = 0.1
    bias_vertical_forgetting_factor: float = 0.0001
    bias_sigma_rest_deg_s: float = 0.03
    rest_min_t_s: float = 1.5
    rest_filter_tau_s: float = 0.5
    rest_th_gyr_deg_s: float = 2.0
    rest_th_acc: float = 0.5
    max_gap_s: float = 0.5
    grid_tolerance: float = 0.05
    max_irregular_fraction: float = 0.5

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.type in ("bool", bool):
                if not isinstance(value, bool | np.bool_):
                    raise ValueError(f"{f.name}: must be true or false, got {value!r}")
                continue
            if isinstance(value, bool) or not isinstance(value, int | float | np.number):
                raise ValueError(f"{f.name}: must be a number, got {value!r}")
            if not (np.isfinite(value) and value > 0.0):
                raise ValueError(f"{f.name}: must be a finite number > 0, got {value!r}")
        if self.grid_tolerance >= 0.5:
            # Beyond half a period a stamp could sit nearer the neighbouring grid point.
            raise ValueError(f"grid_tolerance: must be < 0.5 (a fraction of Ts), "
                             f"got {self.grid_tolerance!r}")
        if self.max_irregular_fraction > 1.0:
            raise ValueError(f"max_irregular_fraction: must be in (0, 1], "
                             f"got {self.max_irregular_fraction!r}")

    def vqf_params(self) -> dict[str, float | bool]:
        """The ``VQFParams`` entries (camelCase names, the package's units)."""
        return {
            "tauAcc": float(self.tau_acc_s),
            "motionBiasEstEnabled": bool(self.motion_bias_est),
            "restBiasEstEnabled": bool(self.rest_bias_est),
            "biasSigmaInit": float(self.bias_sigma_init_deg_s),
            "biasForgettingTime": float(self.bias_forgetting_time_s),
            "biasClip": float(self.bias_clip_deg_s),
            "biasSigmaMotion": float(self.bias_sigma_motion_deg_s),
            "biasVerticalForgettingFactor": float(self.bias_vertical_forgetting_factor),
            "biasSigmaRest": float(self.bias_sigma_rest_deg_s),
            "restMinT": float(self.rest_min_t_s),
            "restFilterTau": float(self.rest_filter_tau_s),
            "restThGyr": float(self.rest_th_gyr_deg_s),
            "restThAcc": float(self.rest_th_acc),
        }


_DEFAULT_SETTINGS = VqfSettings()  # frozen, so one shared default instance is safe


def vqf(imu: ImuSeries, settings: VqfSettings = _DEFAULT_SETTINGS
        ) -> tuple[PoseSeries, StreamCounts]:
    """Causal VQF (``vqf.VQF``): orientation of the IMU frame in a gravity-aligned world.

    Parameters
    ----------
    imu : ImuSeries
        ``stamp_ns (T,)`` int64 ascending, ``gyro (T, 3)`` rad/s, ``accel (T, 3)`` m/s², finite.
        ``quat_xyzw`` is ignored (the filter computes its own orientation).
    settings : VqfSettings

    Returns
    -------
    poses : PoseSeries
        ``stamp_ns (T,)`` the input stamps, ``quat_xyzw (T, 4)`` unit, ``position (T, 3)`` NaN.
    counts : StreamCounts
        ``read = kept = T``; ``dropped`` counts re-initialisations by reason (see module doc).

    Raises
    ------
    ValueError
        If the arrays have the wrong shapes or non-finite values, or a segment's stamps are too
        irregular to treat as one rate (``max_irregular_fraction``).
    """
    return _run(imu, settings, offline=False)


def vqf_offline(imu: ImuSeries, settings: VqfSettings = _DEFAULT_SETTINGS
                ) -> tuple[PoseSeries, StreamCounts]:
    """Offline VQF (``vqf.offlineVQF``, forward-backward): same contract as :func:`vqf`.

    Each output sample depends on the whole segment it belongs to (past and future samples).

    Parameters
    ----------
    imu : ImuSeries
        As for :func:`vqf`.
    settings : VqfSettings

    Returns
    -------
    poses : PoseSeries
        ``stamp_ns (T,)`` the input stamps, ``quat_xyzw (T, 4)`` unit, ``position (T, 3)`` NaN.
    counts : StreamCounts
        ``read = kept = T``; ``dropped`` counts re-initialisations by reason (see module doc).

    Raises
    ------
    ValueError
        As for :func:`vqf`.
    """
    return _run(imu, settings, offline=True)


# ------------------------------------------------------------------------------ internals
def _checked(imu: ImuSeries) -> tuple[IntArray, FloatArray, FloatArray]:
    """The stamps (T,) int64, gyro and accel (T, 3) float64 C-contiguous, validated."""
    stamp = np.asarray(imu.stamp_ns)
    if stamp.ndim != 1 or not np.issubdtype(stamp.dtype, np.integer):
        raise ValueError(f"imu.stamp_ns: must be a (T,) integer array, got {stamp.dtype} "
                         f"{stamp.shape}")
    T = stamp.shape[0]
    # vqf's Cython wrappers want C-contiguous float64 (T, 3) arrays.
    gyro = np.ascontiguousarray(imu.gyro, dtype=np.float64)
    accel = np.ascontiguousarray(imu.accel, dtype=np.float64)
    if gyro.shape != (T, 3):
        raise ValueError(f"imu.gyro: must have shape ({T}, 3), got {gyro.shape}")
    if accel.shape != (T, 3):
        raise ValueError(f"imu.accel: must have shape ({T}, 3), got {accel.shape}")
    for name, arr in (("imu.gyro", gyro), ("imu.accel", accel)):
        bad = ~np.isfinite(arr).all(axis=1)
        if bad.any():
            raise ValueError(f"{name}: non-finite values at sample {int(np.argmax(bad))} "
                             f"({int(bad.sum())} samples)")
    return stamp.astype(np.int64), gyro, accel


def _run(imu: ImuSeries, settings: VqfSettings, offline: bool
         ) -> tuple[PoseSeries, StreamCounts]:
    stamp, gyro, accel = _checked(imu)
    T = stamp.shape[0]
    counts = StreamCounts(read=T, kept=T)
    if T == 0:
        return PoseSeries(stamp, np.empty((0, 3)), np.empty((0, 4))), counts

    d = np.diff(stamp)  # int64 ns, exact
    gap = d > settings.max_gap_s * _NS
    nonpos = d <= 0
    counts.drop("reinit_after_gap", int(gap.sum()))
    counts.drop("reinit_after_nonpositive_dt", int(nonpos.sum()))
    cuts = np.flatnonzero(gap | nonpos) + 1
    edges = [0, *cuts.tolist(), T]
    inner = d[~(gap | nonpos)]
    # A lone sample's tilt does not depend on Ts (VQF's first step aligns it with the
    # accelerometer), so any positive value serves when no difference defines one.
    ts_series_ns = float(np.median(inner)) if inner.size else settings.max_gap_s * _NS

    q = np.empty((T, 4))
    params = settings.vqf_params()
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        q[a:b] = _segment(stamp[a:b], gyro[a:b], accel[a:b], ts_series_ns, settings, params,
                          offline, a)
    return PoseSeries(stamp, np.full((T, 3), np.nan), q), counts


def _segment(stamp: IntArray, gyro: FloatArray, accel: FloatArray, ts_series_ns: float,
             settings: VqfSettings, params: dict[str, float | bool], offline: bool,
             first_index: int) -> FloatArray:
    """xyzw orientations (n, 4) of one segment (strictly increasing stamps, no gap)."""
    n = stamp.shape[0]
    d = np.diff(stamp)
    rel = (stamp - stamp[0]).astype(np.float64)  # ns since the segment's start, exact < 104 days
    if n < 2:
        return _filter(gyro, accel, ts_series_ns / _NS, params, offline)
    ts_fit_ns = rel[-1] / (n - 1)
    resid = rel - np.arange(n) * ts_fit_ns
    if np.max(np.abs(resid)) <= settings.grid_tolerance * ts_fit_ns:
        return _filter(gyro, accel, ts_fit_ns / _NS, params, offline)

    ts_ns = float(np.median(d)) if d.size >= _MIN_RATE_INTERVALS else ts_series_ns
    irregular = float(np.mean(np.abs(d / ts_ns - 1.0) > _IRREGULAR_REL))
    if irregular > settings.max_irregular_fraction:
        raise ValueError(
            f"imu.stamp_ns: samples {first_index}..{first_index + n - 1} have no dominant "
            f"rate: {100 * irregular:.0f}% of the stamp differences are off the median "
            f"{ts_ns / 1e6:.3f} ms by more than half of it (max_irregular_fraction = "
            f"{settings.max_irregular_fraction}); VQF needs one sample time"
        )
    grid_gyro, grid_accel, K = _resample(rel, gyro, accel, ts_ns)
    qg = _filter(grid_gyro, grid_accel, ts_ns / _NS, params, offline)
    # Input sample i lies in the grid interval (k-1, k]; slerp between its ends.
    pos = rel / ts_ns
    k = np.clip(np.ceil(pos).astype(np.int64), 1, K)
    s = pos - (k - 1)
    out = quat.slerp(qg[k - 1], qg[k], s)
    out[0] = qg[0]  # the first stamp is grid point 0
    return out


def _resample(rel: FloatArray, gyro: FloatArray, accel: FloatArray, ts_ns: float
              ) -> tuple[FloatArray, FloatArray, int]:
    """Gyro and accel on the grid ``k·ts_ns``, k = 0..K, covering ``rel`` (ns since start).

    Gyro: ``ω_i`` is the rate over ``(t_{i-1}, t_i]``; its integral A(t) is piecewise linear
    with knots at the stamps, and grid sample k >= 1 is ``(A(τ_k) − A(τ_{k-1})) / Ts``, so the
    integrated angle (of each axis) is preserved. Grid sample 0 is the first sample, whose
    interval lies before the segment. Past the last stamp the last rate and the last
    acceleration are held. Accel: linear interpolation at the grid times.
    """
    K = int(np.ceil(rel[-1] / ts_ns - 1e-9))
    K = max(K, 1)
    tau = np.arange(K + 1) * ts_ns
    # Knots: the stamps, plus one past the grid's end so that np.interp never clamps A.
    t_end = max(tau[-1], rel[-1]) + ts_ns
    knots = np.append(rel, t_end)
    dt = np.diff(knots)
    rates = np.vstack([gyro[1:], gyro[-1:]])  # rate over (knot j, knot j+1]
    A = np.zeros((knots.shape[0], 3))
    A[1:] = np.cumsum(rates * dt[:, None], axis=0)
    grid_gyro = np.empty((K + 1, 3))
    grid_accel = np.empty((K + 1, 3))
    for c in range(3):
        Ag = np.interp(tau, knots, A[:, c])
        grid_gyro[1:, c] = np.diff(Ag) / ts_ns
        grid_accel[:, c] = np.interp(tau, rel, accel[:, c])
    grid_gyro[0] = gyro[0]
    return grid_gyro, grid_accel, K


def _filter(gyro: FloatArray, accel: FloatArray, ts: float, params: dict[str, float | bool],
            offline: bool) -> FloatArray:
    """Run one fresh VQF over uniformly sampled (n, 3) arrays; xyzw (n, 4)."""
    gyro = np.ascontiguousarray(gyro, dtype=np.float64)
    accel = np.ascontiguousarray(accel, dtype=np.float64)
    if offline:
        out = _vqf.offlineVQF(gyro, accel, None, ts, params)
    else:
        out = _vqf.VQF(ts, **params).updateBatch(gyro, accel)
    return _quat6d_xyzw(out["quat6D"])


def _quat6d_xyzw(q_wxyz: FloatArray) -> FloatArray:
    """The one place where VQF's wxyz ``quat6D`` becomes xyzw (normalised against rounding)."""
    return quat.normalize(quat.wxyz_to_xyzw(q_wxyz))
