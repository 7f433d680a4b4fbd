"""Calibration of a robot's sensors from its recordings: IMU mounts and clock offsets, joint
compliances, sensor noise — the numerical core of ``deflect calibrate`` (no I/O, no printing).

Role. deflect trusts that an IMU's axes are the URDF frame its config names and that its stamps
are on the encoders' clock. On a real arm the IMU sits a few degrees off, its clock lags, and
the links bend with the gravity torque. A recording separates these: the bend follows the
gravity torque, which changes with the posture; a mounting error is a constant rotation of the
link's IMU; a clock offset shows where the arm moves. :func:`calibrate` fits the three (then the
noise) by least squares; :func:`imu_residual_statistics` evaluates a given parameter set and
tells which IMUs look mis-mounted (the warning of ``deflect run``).

Conventions
-----------
* Quaternions xyzw. Time int64 ns until the last moment: stamps minus the recording's first
  tick (int64), then float64 seconds (exact to the ns over 100 days).
* θ in radians, state order ``robot.joints``; g(θ) = ``robot.gravity(θ)`` (N·m), computed once
  per tick (it depends on θref only).
* World: the model's root frame, gravity-aligned, z up (the simulator's world); IMU
  orientations are compared there. Marker positions and orientations are in
  ``robot.base_frame`` (FK with the base frame), as the filter takes them.
* Mount ``q_m``: the IMU's axes relative to its frame F (a vector v in IMU axes is R(q_m)·v in
  F's axes), so the IMU's world orientation is ``q_WF(θeff) ⊙ q_m``. Fitted as
  ``q_m = q_prior ⊙ Exp(δ)``, δ a rotation vector in IMU axes; standard errors are δ's (deg,
  about the IMU's x, y, z).
* Time offset τ (s), added to the IMU's stamps to put them on the reference clock: the IMU's
  orientation at tick t is its series slerped at IMU stamp ``t − τ``.

The model
---------
Per tick t (the reference stamps; θref(t) the encoders)::

    θeff(t) = θref(t) + c ⊙ g(θref(t)) + b ⊙ s(t)         c: compliance, rad/(N·m)
                                                          b: play, rad; s: its side
    IMU i on frame F:  u = R(q_m)ᵀ R_WF(θeff)ᵀ e_z         the world's up in IMU axes
                       ũ = (u + β_i)/|u + β_i|              β_i = b_i/g: accelerometer bias
                       v = R_obs,i(t − τ_i) · ũ              = R(r) e_z, r = q_obs ⊙ q_pred⁻¹
                       residual = (v_x, v_y)                 tilt only: |·| = sin(tilt)
    marker k on F:     residual = p_obs − Pos(F; θeff)       base frame, m
                       [Log(q_obs ⊙ Rot(F; θeff)⁻¹) as well when orientations are given]

The play (backlash, lost motion) b_j: the joint's output sits ±b_j off its encoder on the side
it last moved towards, s ∈ [−1, 1] from the encoder by the play operator of
:mod:`deflect_cli.play`; before a joint's first move its side is unknown, and that stretch's
offset is a nuisance with the prior N(0, σ²), σ = ``backlash_scale_deg``, marginalised like
the accelerometer biases. Without the play the fit explains it by the parameters it has: on
UR5 (the simulator's play ±0.05°, 5° mounts, 40 s, seed 1) all three mounts came out
0.21–0.24° off about the parallel pitch axes, together, and the shoulder's compliance +5 %, a
weak direction of the data (the shoulder's torque never changes sign) that the play pushed
several standard errors along (0.24° with noise-free IMUs too, 0.02–0.06° without the play);
with b_j fitted, 0.03–0.08° and −1 %. Fitted plays come out 10–25 % low (the joints with the
most reversals; the rest undetermined).

Tilt only: the attitude stage's yaw is arbitrary and drifts; a yaw multiplies r from the left
and only turns (v_x, v_y) about z, so the norm the fit minimises does not see it, exactly as
the axis-symmetric Bingham λ = (l, l, 0, 0) does not. The accelerometer biases β_i (3 per IMU,
IMU axes) are a *nuisance* with a prior N(0, σ_b²) (``accel_bias_sigma_g``, 2 mg): an
attitude stage's tilt is the accelerometer's direction, and a bias tilts it by up to |b|/g —
for a link pitching by φ, partly as a constant (like a mount) and partly ∝ sin φ, like the bend
of the joint below (g ∝ sin φ). Without the term the fit puts 1.5 mg (0.09°) into the mounts
and the compliances, leaving them up to 14 standard errors off the truth (measured on 6 simulated
arm4 recordings); with it, what the data cannot separate shows up in the standard errors.
The Jacobian is analytic: with a_j joint j's axis and p_j its origin, for F downstream of j,
∂u/∂θ_j = −R_mᵀ R_WFᵀ (a_j × e_z), ∂Pos/∂θ_j = a_j × (Pos − p_j), ∂Log/∂θ_j ≈ −a_j and
∂θeff_j/∂c_j = g_j, ∂θeff_j/∂b_j = s_j; ∂u/∂δ = [u]_× J_r(δ); ∂ũ/∂β = (I − ũũᵀ)/|u + β|;
∂v/∂τ = −ω × v, ω the observed world rate over 0.1 s (the rate between two samples is mostly
their noise).

Fit
---
``scipy.optimize.least_squares`` (trust-region reflective, analytic Jacobian) on the
parameters in *scale units* (below), with a robust loss (soft-L1) whose knee sits at
``robust_scale`` (3) noise standard deviations of each sensor. Residuals are whitened by their
sensor's noise — an IMU's tilt std σ, a marker's Cholesky factor of Σ — and divided by √κ, κ
the integrated autocorrelation time of the sensor's residuals (ticks, Sokal's window): an
attitude stage's tilt error is slow (VQF low-passes the accelerometer over seconds; κ ≈ 40–120
ticks measured), so 2000 ticks of one IMU hold only ~2000/κ independent errors, and without κ
the IMUs would outweigh a white-noise marker by as much. Steps:

1. The full model (only structurally undetermined parameters fixed): a fit weighted by the
   priors (λ, Σ; κ = 1), then ``noise_iterations`` (2) times: the noise from its residuals,
   a refit. This noise weights the data and scales the standard errors; it is taken from the
   full model so that fixing a parameter later does not feed its misfit back into the noise.
2. The undetermined rule (below), then a fit of the rest from the full model's solution.
3. The noise to configure, from the residuals at the final parameters: per IMU the Bingham
   λ = (l, l, 0, 0) whose tilt moment E[r_x² + r_y²]
   (:func:`~deflect_cli.distributions.bingham_moments`; r_x² + r_y² = sin²(tilt/2)) is the mean
   sin²(tilt/2) of the residuals (:func:`bingham_from_tilt`); per marker Σ = mean(e eᵀ) of its
   position residuals, full 3×3, about zero (the filter's Gaussian is centred there).

Standard errors: the Gauss–Newton covariance ``(JᵀJ)⁻¹`` of the whitened, κ-scaled residuals at
the solution, each parameter's standard error raised to the delete-one-block jackknife's where
that is larger (``jackknife_block_s`` = 8 s blocks; one linearised step per deleted block).
They cover the noise the residuals show and what the biases' prior allows; an error of the
attitude stage that repeats with the posture and looks exactly like a parameter leaves no
residual and is not in them (measured: mounts off by 1–5 standard errors, 0.04–0.2°).

Undetermined parameters
-----------------------
Each parameter has a physical scale: 1° for a mount (per axis), 10 ms for a time offset, and
for compliances one robot-wide scale, the compliance that bends the most loaded joint by 1° at
its largest torque over the data (``bend_scale_deg / max_j,t |g_j|``; a joint-wise scale would
call a wrist's compliance "determined" at ±300 % merely because its bend is tiny either way).
A parameter the data do not determine to better than its scale is undetermined:

1. structurally — a joint no IMU or marker is downstream of, a joint whose gravity torque is
   zero over the data (|g| ≤ 1e-9 N·m: a vertical axis);
2. then, greedily: the direction of largest variance of the free parameters (the covariance
   above, in scale units, the accelerometer biases marginalised: they are never fixed, their
   prior bounds them) while its standard error exceeds one scale unit. Its part in the
   parameter block that carries most of it — a compliance, a time offset, or one rotation axis
   of a mount (e.g. the axis that stays vertical: tilt cannot see a rotation about it) — is
   fixed, and the covariance, with its jackknife, recomputed without it.

Fixed directions stay at the prior (c = 0, τ = prior, no rotation about that mount axis) and are
reported (:class:`Undetermined`) with the reason, the standard error they would have had, and
the parameters sharing their weak direction (``confounded_with``): those determine only a
combination and take the fixed one's part (leaving a bending joint at 0 puts its bend into its
neighbour: arm4's link4, 0.13°, moves link3's compliance by +9 % with a marker).

Mis-mount statistic (:func:`imu_residual_statistics`)
-----------------------------------------------------
From the given parameters, a fit of all IMU mounts jointly with the compliances and the
accelerometer biases (nuisances: an unmodelled bend must not pass for a mount — the tilt
residuals of correctly mounted IMUs are degrees when the deflection is left out), time offsets
as given, with the fit's noise estimate and undetermined rule, gives each IMU's mount correction
δ̂ and its covariance C (as above, with the jackknife). T² = δ̂ᵀ C⁻¹ δ̂ over the IMU's
determined axes (k of them) is χ²(k) if the mount is right; the IMU is flagged when T² exceeds
the χ²(k) quantile at ``1 − alpha`` (alpha = 1e-3) *and* |δ̂| > ``min_angle_deg`` (1°):
significant and large enough to matter. Measured (arm4, UR5, Panda; 40 s): 5° mounts give
T² = 370–7900 against a threshold of 16.3 and |δ̂| = 4.9–5.1°; the true mounts T² ≤ 13 and
|δ̂| ≤ 0.26°, whether the compliances and time offsets are given or left at 0. It costs a
calibration without the time offsets (1–5 s on these recordings).

Limits (simulated arm4, UR5, Panda; 40–60 s; vqf_offline)
----------------------------------------------------------
* The attitude stage's own tilt error (0.05–0.1° RMS, 0.09° at rest even on noise-free IMU
  data: its accelerometer low-pass leaks the arm's accelerations) bounds what tilt residuals
  can give: mounts 0.04–0.2°; the compliance of the most loaded joint 1–5 %; joints bending
  1.3–1.75° (UR5 elbow, Panda joint4) come out 11–16 % low.
* The fitted time offset exceeds the clock offset by 1–3 ms: the stage's tilt error during
  motion grows with the rate, and the offset takes it (the value that aligns the stage's output
  with the ticks, which is what the filter needs).
* The model's root must be level (z up): the IMUs' world is gravity's.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import brentq, least_squares
from scipy.special import chdtrc, chdtri  # χ² quantile and tail (scipy.stats costs 4 s)

from deflect_cli import play, quat
from deflect_cli.distributions import bingham_moments
from deflect_cli.kinematics import RobotModel

__all__ = [
    "CalibrationResult",
    "CalibrationSettings",
    "ImuRecording",
    "ImuResidualStatistics",
    "MarkerRecording",
    "Parameters",
    "Recording",
    "SensorStatistics",
    "TiltSeries",
    "Undetermined",
    "bingham_from_tilt",
    "calibrate",
    "encoder_noise_sd",
    "imu_residual_statistics",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

_NS = 1_000_000_000
_DEG = math.pi / 180.0
IDENTITY_XYZW = (0.0, 0.0, 0.0, 1.0)
DEFAULT_BINGHAM = (-800.0, -800.0, 0.0, 0.0)
DEFAULT_MARKER_COVARIANCE = ((0.01, 0.0, 0.0), (0.0, 0.01, 0.0), (0.0, 0.0, 0.01))
DEFAULT_ROTATION_COVARIANCE = ((1e-4, 0.0, 0.0), (0.0, 1e-4, 0.0), (0.0, 0.0, 1e-4))
# A joint's gravity torque below this (N·m) over the whole data set is "zero" (rounding of a
# vertical axis' RNEA is ~1e-15 N·m).
_ZERO_TORQUE = 1e-9
# Sokal's window: the autocorrelation sum stops at the first lag M >= _SOKAL_C · τ(M).
_SOKAL_C = 5.0
# Window of the observed rate in the time offset's Jacobian (s).
_RATE_WINDOW_S = 0.1


# An encoder's white noise from its own series: the fourth difference of white noise of
# variance σ² has variance 70σ² (1 + 16 + 36 + 16 + 1), while a smooth move's is its fourth
# derivative times the tick period⁴ (50 rad/s⁴ at 50 Hz: 8e-6 rad, against √70·σ = 8.4σ; a
# third difference would leave a 5 rad/s³ jerk at 4e-5 rad, a 0.001° encoder's whole noise).
# The largest 1 % of the squared differences (a step, a wrap, a new segment) are left out, and
# the mean of the rest is divided by what that trimming keeps of a Gaussian's variance
# (0.9247).
_D4_VARIANCE = 70.0
_TRIM = 0.99
_TRIM_KEEPS = 0.9247
MIN_ENCODER_DIFFERENCES = 50


def encoder_noise_sd(series: Sequence[ArrayLike]) -> FloatArray:
    """Per joint, the encoders' white-noise standard deviation (rad), from θref itself.

    ``series``: one (T, m) array of θref per recording (rad, the ticks in order; NaN where a
    joint was missing, which breaks that joint's series there). Returns (m,); NaN for a joint
    with fewer than :data:`MIN_ENCODER_DIFFERENCES` fourth differences. An encoder slower than
    the ticks (its value held over several) shows its steps as noise: the estimate is then too
    large (a wider κw), not too small; a quantised one reads about its step/√12."""
    arrays = [np.atleast_2d(np.asarray(a, dtype=float)) for a in series]
    if not arrays:
        raise ValueError("encoder_noise_sd: no series")
    m = arrays[0].shape[1]
    out = np.full(m, np.nan)
    for j in range(m):
        d4 = []
        for a in arrays:
            if a.shape[1] != m:
                raise ValueError(f"encoder_noise_sd: series of {a.shape[1]} joints, expected {m}")
            d1 = np.angle(np.exp(1j * np.diff(a[:, j])))  # a step across ±π is a small one
            d = np.diff(d1, 3)
            d4.append(d[np.isfinite(d)])
        sq = np.concatenate(d4) ** 2
        if sq.size < MIN_ENCODER_DIFFERENCES:
            continue
        kept = sq[sq <= np.quantile(sq, _TRIM)]
        out[j] = math.sqrt(float(np.mean(kept)) / (_D4_VARIANCE * _TRIM_KEEPS))
    return out


# ================================================================================== data in
@dataclass(frozen=True)
class ImuRecording:
    """One IMU in one recording: its attitude stage's output on its own clock, and its priors.

    Attributes
    ----------
    name : the IMU's name (``imu.NAME``); the same name in several recordings is the same IMU
    frame : the URDF frame the IMU is configured on
    stamp_ns : (n,) int64, ascending, the IMU's stamps (its own clock)
    quat_xyzw : (n, 4) orientations, IMU axes → gravity-aligned world (arbitrary, possibly
        drifting yaw): the attitude stage's output (``vqf_offline``, Madgwick, the message's)
    mount : (4,) xyzw, prior mount (default identity: the IMU's axes are the frame's)
    time_offset_s : prior time offset (s): t_reference = stamp + offset
    bingham : (4,) prior λ (xyzw, M = I), default (−800, −800, 0, 0): weights the first fit
    """

    name: str
    frame: str
    stamp_ns: IntArray
    quat_xyzw: FloatArray
    mount: ArrayLike = IDENTITY_XYZW
    time_offset_s: float = 0.0
    bingham: ArrayLike = DEFAULT_BINGHAM


@dataclass(frozen=True)
class MarkerRecording:
    """One observed marker in one recording, at the recording's ticks.

    Attributes
    ----------
    name : the marker's name (``marker.NAME``); shared across recordings like an IMU's
    frame : the URDF frame whose pose the marker observes
    position : (T, 3) m, in the robot's base frame at the recording's ticks; a NaN row is missing
    quat_xyzw : (T, 4) orientations in the base frame, or None (position only); NaN = missing
    covariance : (3, 3) m², prior position covariance (weights the first fit)
    rotation_covariance : (3, 3) rad², prior covariance of the orientation residual
        (a rotation vector in the base frame), used when ``quat_xyzw`` is given
    """

    name: str
    frame: str
    position: FloatArray
    quat_xyzw: FloatArray | None = None
    covariance: ArrayLike = DEFAULT_MARKER_COVARIANCE
    rotation_covariance: ArrayLike = DEFAULT_ROTATION_COVARIANCE


@dataclass(frozen=True)
class Recording:
    """One recording of the robot: the reference ticks and the sensors seen during it.

    Attributes
    ----------
    stamp_ns : (T,) int64 ascending, the ticks on the reference (encoder) clock
    theta_ref : (T, m) θref at the ticks (rad, ``robot.joints`` order), finite
    imus : the IMUs of this recording
    markers : the observed markers, sampled at the ticks
    name : for messages (default: the recording's index)
    """

    stamp_ns: IntArray
    theta_ref: FloatArray
    imus: Sequence[ImuRecording] = ()
    markers: Sequence[MarkerRecording] = ()
    name: str = ""


@dataclass(frozen=True)
class Parameters:
    """A parameter set to evaluate (:func:`imu_residual_statistics`); missing entries take the
    data's priors (an IMU's ``mount`` and ``time_offset_s``; compliance 0).

    mounts : IMU name → (4,) xyzw
    time_offsets_s : IMU name → s
    compliance : joint → rad/(N·m)
    backlash : joint → rad (the play b of :mod:`deflect_cli.play`)
    """

    mounts: Mapping[str, ArrayLike] = field(default_factory=dict)
    time_offsets_s: Mapping[str, float] = field(default_factory=dict)
    compliance: Mapping[str, float] = field(default_factory=dict)
    backlash: Mapping[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class CalibrationSettings:
    """What :func:`calibrate` fits and how (units in the names).

    fit_mounts, fit_compliance, fit_time_offsets, fit_backlash : which parameter groups are
        free
    loss : ``least_squares`` robust loss (``"soft_l1"``, ``"huber"``, ``"cauchy"``,
        ``"arctan"``) or ``"linear"``
    robust_scale : the loss' knee in noise standard deviations of each sensor
    noise_iterations : refits after re-estimating the noise from the residuals (0: one fit
        weighted by the priors)
    mount_scale_deg, bend_scale_deg, time_offset_scale_s, backlash_scale_deg : the physical
        scales of the
        undetermined rule (module docstring): a direction whose standard error exceeds its
        scale is undetermined
    max_gap_s : a tick whose IMU samples around it are further apart than this is missing
    edge_margin_s : ticks within this of an IMU series' first or last sample are missing, so
        that a time offset can move by this much during a fit without leaving the series
    jackknife_block_s : block length (s) of the delete-one-block jackknife that raises the
        standard errors to what the data's own scatter shows (None: noise-model errors only;
        fewer than 3 blocks in all: skipped)
    accel_bias_sigma_g : prior std (in g, per axis) of each IMU's accelerometer bias, fitted
        as a nuisance (module doc); None: no such term
    max_nfev : evaluations per least-squares fit
    """

    fit_mounts: bool = True
    fit_compliance: bool = True
    fit_time_offsets: bool = True
    fit_backlash: bool = True
    loss: str = "soft_l1"
    robust_scale: float = 3.0
    noise_iterations: int = 2
    mount_scale_deg: float = 1.0
    bend_scale_deg: float = 1.0
    time_offset_scale_s: float = 0.01
    backlash_scale_deg: float = 0.25
    max_gap_s: float = 0.1
    edge_margin_s: float = 0.1
    jackknife_block_s: float | None = 8.0
    accel_bias_sigma_g: float | None = 2e-3
    max_nfev: int = 200

    def __post_init__(self) -> None:
        if self.loss not in ("linear", "soft_l1", "huber", "cauchy", "arctan"):
            raise ValueError(f"loss: unknown robust loss {self.loss!r} (soft_l1, huber, cauchy, "
                             "arctan, linear)")
        for name in ("robust_scale", "mount_scale_deg", "bend_scale_deg", "time_offset_scale_s",
                     "backlash_scale_deg", "max_gap_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: must be a finite number > 0, got {v!r}")
        if not (math.isfinite(self.edge_margin_s) and self.edge_margin_s >= 0):
            raise ValueError(f"edge_margin_s: must be a finite number >= 0, "
                             f"got {self.edge_margin_s!r}")
        if self.noise_iterations < 0:
            raise ValueError(f"noise_iterations: must be >= 0, got {self.noise_iterations!r}")
        if self.jackknife_block_s is not None and not (
                math.isfinite(self.jackknife_block_s) and self.jackknife_block_s > 0):
            raise ValueError(f"jackknife_block_s: must be a finite number > 0 or None, "
                             f"got {self.jackknife_block_s!r}")
        if self.accel_bias_sigma_g is not None and not (
                math.isfinite(self.accel_bias_sigma_g) and self.accel_bias_sigma_g > 0):
            raise ValueError(f"accel_bias_sigma_g: must be a finite number > 0 or None, "
                             f"got {self.accel_bias_sigma_g!r}")
        if self.max_nfev < 1:
            raise ValueError(f"max_nfev: must be >= 1, got {self.max_nfev!r}")


# ================================================================================ results
@dataclass(frozen=True)
class Undetermined:
    """A parameter (or one axis of a mount) the data cannot determine, left at its prior.

    parameter : config key, ``imu.NAME.mount``, ``imu.NAME.time_offset``,
        ``robot.compliance.JOINT``, ``robot.backlash.JOINT``
    reason : why, in words, with the numbers
    direction : for a mount, the unit rotation axis (IMU axes) that is undetermined; else None
    standard_error : the standard error it would have had (mount: deg, time offset: s,
        compliance: rad/(N·m), backlash: rad); inf when no residual depends on it at all
    confounded_with : the other parameters in the data's weak direction (a share of at least
        10 % of its variance): the data determine a combination, and with this one at its
        prior, those take its part (their values are conditional on it)
    """

    parameter: str
    reason: str
    direction: tuple[float, float, float] | None = None
    standard_error: float = math.inf
    confounded_with: tuple[str, ...] = ()


@dataclass(frozen=True)
class SensorStatistics:
    """Residuals of one sensor at the prior (before) and the fit (after), pooled over recordings.

    kind : ``"imu"`` (tilt, degrees) or ``"marker"`` (position error norm, mm)
    count : ticks with a residual
    before_rms, before_p95, after_rms, after_p95 : RMS and 95th percentile
    """

    kind: str
    count: int
    before_rms: float
    before_p95: float
    after_rms: float
    after_p95: float


@dataclass(frozen=True)
class TiltSeries:
    """One IMU's tilt residual over one recording (for a plot).

    recording : index of the recording
    stamp_ns : (T,) int64 the recording's ticks
    before_deg, after_deg : (T,) tilt residual (deg) at the prior and at the fit; NaN = missing
    """

    recording: int
    stamp_ns: IntArray
    before_deg: FloatArray
    after_deg: FloatArray


@dataclass(frozen=True)
class CalibrationResult:
    """What :func:`calibrate` found. Undetermined parameters hold their prior (and a NaN
    standard error for a whole scalar); see ``undetermined``.

    Attributes
    ----------
    joints : the state joints
    mount : IMU → (4,) xyzw fitted mount (w >= 0)
    mount_se_deg : IMU → (3,) standard errors of the mount about the IMU's x, y, z (deg)
    time_offset_s, time_offset_se_s : IMU → fitted offset and its standard error (s)
    compliance, compliance_se : joint → c_j and its standard error (rad/(N·m))
    backlash, backlash_se : joint → the play b_j and its standard error (rad)
    bingham : IMU → (4,) λ = (l, l, 0, 0) from the tilt residuals after the fit
    tilt_sigma_deg : IMU → per-component std of the tilt residual (deg)
    tilt_slow_deg : IMU → per-component RMS of the tilt residual's 1 s running mean (deg): its
        slow part (what ``imu.NAME.tilt_bias_deg`` carries in the filter)
    marker_covariance : marker → (3, 3) position covariance from the residuals (m²)
    marker_rotation_covariance : marker → (3, 3) rad², where orientations were given
    autocorrelation_ticks : sensor (``imu.NAME``/``marker.NAME``) → κ, integrated
        autocorrelation time of its residuals (ticks)
    accel_bias_g, accel_bias_se_g : IMU → (3,) the accelerometer-bias nuisance (IMU axes, g)
        and its standard errors; absent when ``accel_bias_sigma_g`` is None
    undetermined : the undetermined parameters and mount axes, with reasons
    statistics : sensor key → residual statistics before/after
    tilt_series : IMU → its tilt residual series, one per recording it appears in
    parameter_names : names of the columns of ``covariance`` (``imu.NAME.mount.x`` …)
    covariance : (P, P) covariance of all parameters (mount axes in rad), zero rows and columns
        for undetermined directions
    iterations, evaluations : least-squares iterations (Jacobian evaluations) and residual
        evaluations over all fits
    cost : final cost ½ Σ ρ(z²) of the whitened residuals
    success : every fit converged (``least_squares`` status > 0)
    message : the last fit's message
    """

    joints: tuple[str, ...]
    mount: dict[str, FloatArray]
    mount_se_deg: dict[str, FloatArray]
    time_offset_s: dict[str, float]
    time_offset_se_s: dict[str, float]
    compliance: dict[str, float]
    compliance_se: dict[str, float]
    backlash: dict[str, float]
    backlash_se: dict[str, float]
    bingham: dict[str, FloatArray]
    tilt_sigma_deg: dict[str, float]
    tilt_slow_deg: dict[str, float]
    marker_covariance: dict[str, FloatArray]
    marker_rotation_covariance: dict[str, FloatArray]
    autocorrelation_ticks: dict[str, float]
    accel_bias_g: dict[str, FloatArray]
    accel_bias_se_g: dict[str, FloatArray]
    undetermined: tuple[Undetermined, ...]
    statistics: dict[str, SensorStatistics]
    tilt_series: dict[str, tuple[TiltSeries, ...]]
    parameter_names: tuple[str, ...]
    covariance: FloatArray
    iterations: int
    evaluations: int
    cost: float
    success: bool
    message: str

    def is_determined(self, parameter: str) -> bool:
        """False if ``parameter`` (a config key) is wholly undetermined."""
        return not any(u.parameter == parameter and u.direction is None
                       for u in self.undetermined)

    def parameters(self) -> Parameters:
        """The fitted values as a :class:`Parameters` (for :func:`imu_residual_statistics`)."""
        return Parameters(mounts=dict(self.mount), time_offsets_s=dict(self.time_offset_s),
                          compliance=dict(self.compliance), backlash=dict(self.backlash))

    def config_fragment(self, include_undetermined: bool = True) -> dict[str, Any]:
        """Dotted config keys → values (plain floats and lists, TOML/JSON-ready).

        ``imu.NAME.mount`` [x, y, z, w], ``imu.NAME.time_offset`` s, ``imu.NAME.bingham``
        [l, l, 0, 0], ``marker.NAME.covariance`` 3×3 m², ``robot.compliance.JOINT``
        rad/(N·m), ``robot.backlash.JOINT`` rad. ``include_undetermined=False`` leaves out
        wholly undetermined parameters (they hold their priors).
        """
        out: dict[str, Any] = {}

        def keep(k: str) -> bool:
            return include_undetermined or self.is_determined(k)

        for name, q in self.mount.items():
            out[f"imu.{name}.mount"] = [float(v) for v in q]
            if keep(f"imu.{name}.time_offset"):
                out[f"imu.{name}.time_offset"] = float(self.time_offset_s[name])
            out[f"imu.{name}.bingham"] = [float(v) for v in self.bingham[name]]
        for name, cov in self.marker_covariance.items():
            out[f"marker.{name}.covariance"] = [[float(v) for v in row] for row in cov]
        for joint, c in self.compliance.items():
            if keep(f"robot.compliance.{joint}"):
                out[f"robot.compliance.{joint}"] = float(c)
        for joint, b in self.backlash.items():
            if keep(f"robot.backlash.{joint}"):
                out[f"robot.backlash.{joint}"] = float(b)
        return out


@dataclass(frozen=True)
class ImuResidualStatistics:
    """One IMU's residuals at a given parameter set, and the mis-mount test (module doc).

    count : ticks with a residual
    tilt_rms_deg, tilt_p95_deg : tilt residual RMS and 95th percentile (deg)
    tilt_sigma_deg : per-component std of the residual after the test's correction (deg)
    autocorrelation_ticks : κ of the residuals (ticks)
    correction_deg : (3,) the mount correction δ̂ (rotation vector, IMU axes, deg) that one
        Gauss–Newton step with free mounts and compliances finds
    correction_angle_deg : |δ̂|
    correction_se_deg : (3,) its standard errors (deg); NaN on undetermined axes
    statistic : T² = δ̂ᵀ C⁻¹ δ̂ over the determined axes; dof : their number (k)
    threshold : the χ²(k) quantile at 1 − alpha
    p_value : P(χ²(k) > T²)
    mis_mounted : T² > threshold and |δ̂| > min_angle_deg
    """

    count: int
    tilt_rms_deg: float
    tilt_p95_deg: float
    tilt_sigma_deg: float
    autocorrelation_ticks: float
    correction_deg: FloatArray
    correction_angle_deg: float
    correction_se_deg: FloatArray
    statistic: float
    dof: int
    threshold: float
    p_value: float
    mis_mounted: bool


# ============================================================================ rotations
def _skew(v: FloatArray) -> FloatArray:
    """[v]_× of vectors (..., 3): (..., 3, 3)."""
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -v[..., 2], v[..., 1]
    S[..., 1, 0], S[..., 1, 2] = v[..., 2], -v[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -v[..., 1], v[..., 0]
    return S


def _exp_quat(r: FloatArray) -> FloatArray:
    """Unit quaternions (..., 4) xyzw of rotation vectors (..., 3)."""
    ang = np.linalg.norm(r, axis=-1, keepdims=True)
    half = 0.5 * ang
    # sin(h)/ang → 1/2 for small angles (its series to 4th order is exact to rounding there)
    k = np.where(ang > 1e-8, np.sin(half) / np.where(ang > 0, ang, 1.0), 0.5 - ang**2 / 48.0)
    return np.concatenate([k * r, np.cos(half)], axis=-1)


def _log_quat(q: FloatArray) -> FloatArray:
    """Rotation vectors (..., 3) of unit quaternions (..., 4), angle in [0, π]."""
    q = quat.canonical(q)
    s = np.linalg.norm(q[..., :3], axis=-1, keepdims=True)
    ang = 2.0 * np.arctan2(s, q[..., 3:4])
    k = np.where(s > 1e-12, ang / np.where(s > 0, s, 1.0), 2.0)
    return np.asarray(k * q[..., :3])


def _smoothed_rate(t: FloatArray, q: FloatArray, window_s: float) -> FloatArray:
    """World angular rate (n-1, 3) on each sample interval, over ~``window_s`` around it.

    The rate from the interval's own two samples is as noisy as their difference (0.01° of
    noise at 100 Hz is 2.5e-3 rad/s); it enters only the time offset's Jacobian, where such
    noise would pass for motion. Over the window (the quasi-static arm turns smoothly there)
    it is the motion's rate.
    """
    n = len(t)
    dt = float(np.median(np.diff(t)))
    h = max(0, round(0.5 * window_s / dt) - 1) if dt > 0 else 0
    k = np.arange(n - 1)
    a = np.clip(k - h, 0, n - 1)
    b = np.clip(k + 1 + h, 0, n - 1)
    rv = _log_quat(quat.mul(q[b], quat.conj(q[a])))
    return np.asarray(rv / (t[b] - t[a])[:, None])


def _exp_matrix(r: FloatArray) -> FloatArray:
    return quat.to_matrix(_exp_quat(r))


def _right_jacobian(r: FloatArray) -> FloatArray:
    """SO(3) right Jacobian J_r(r) (3, 3): Exp(r + ε) ≈ Exp(r)·Exp(J_r ε)."""
    a = float(np.linalg.norm(r))
    K = _skew(r)
    if a < 1e-6:
        return np.eye(3) - 0.5 * K + K @ K / 6.0
    return (np.eye(3) - (1.0 - math.cos(a)) / a**2 * K
            + (a - math.sin(a)) / a**3 * (K @ K))


# ======================================================================= noise estimates
def bingham_from_tilt(mean_sin2_half: float) -> FloatArray:
    """The axis-symmetric λ = (l, l, 0, 0) whose tilt moment E[r_x² + r_y²] is given.

    For a residual rotation r (xyzw), r_x² + r_y² = sin²(tilt/2) whatever its rotation about
    the world z axis, so the argument is the mean of sin²(tilt/2) over the residuals. l solves
    ``bingham_moments((l, l, 0, 0))[0] + [1] = mean_sin2_half`` (≈ −1/mean for small tilts).

    Parameters
    ----------
    mean_sin2_half : in (0, 0.5]; 0.5 (or more) is no information (l = 0)

    Returns
    -------
    (4,) λ, xyzw order
    """
    m = float(mean_sin2_half)
    if not (math.isfinite(m) and m > 0.0):
        raise ValueError(f"mean_sin2_half: must be a finite number > 0, got {mean_sin2_half!r}")
    if m >= 0.5:
        return np.zeros(4)

    def f(log_l: float) -> float:
        mom = bingham_moments([-math.exp(log_l), -math.exp(log_l), 0.0, 0.0])
        return math.log(float(mom[0] + mom[1])) - math.log(m)

    # E ≈ 1/|l| for |l| ≫ 1 and → 1/2 as l → 0: the root lies between these brackets.
    lo, hi = math.log(1e-6), math.log(max(10.0 / m, 10.0))
    log_l = brentq(f, lo, hi, xtol=1e-12, rtol=1e-12)
    lv = -math.exp(log_l)
    return np.array([lv, lv, 0.0, 0.0])


#: the window (s) over which a residual's mean is its slow part (:func:`_slow_part`)
SLOW_WINDOW_S = 1.0


def _slow_part(series: Sequence[FloatArray], times: Sequence[FloatArray],
               window_s: float = SLOW_WINDOW_S) -> float:
    """Per-component RMS (rad) of a residual's running mean over ``window_s``, pooled over
    recordings (each (T, 2) with NaN gaps; ``times`` (T,) s): the slow part of an attitude
    stage's tilt error, which a white-noise term cannot average away (its white part adds
    σ/√(window's ticks) to it)."""
    num = 0.0
    count = 0
    for v, t in zip(series, times, strict=True):
        if len(t) < 2:
            continue
        w = max(1, int(round(window_s / float(np.median(np.diff(t))))))
        ok = np.isfinite(v).all(axis=1)
        kernel = np.ones(w)
        n = np.convolve(ok.astype(float), kernel, mode="same")
        for c in range(v.shape[1]):
            total = np.convolve(np.where(ok, v[:, c], 0.0), kernel, mode="same")
            full = ok & (n >= 0.5 * w)
            mean = total[full] / n[full]
            num += float(np.sum(mean ** 2))
            count += int(mean.size)
    return math.sqrt(num / count) if count else math.nan


def _autocorrelation_time(series: Sequence[FloatArray]) -> float:
    """Integrated autocorrelation time κ (samples) pooled over series with NaN gaps.

    Each series is (T, k): k components on a common tick grid, NaN rows missing. The
    autocovariance at lag L pools every pair of valid samples L ticks apart (all series and
    components, about the pooled mean); κ = 1 + 2 Σ_{L=1..M} ρ(L) with Sokal's window (the first
    M >= 5 κ(M)), at least 1.
    """
    valid = [s for s in series if s.size]
    if not valid:
        return 1.0
    allv = np.concatenate([s.reshape(len(s), -1) for s in valid])
    mean = np.nanmean(allv, axis=0) if np.isfinite(allv).any() else np.zeros(allv.shape[1])
    Tmax = max(len(s) for s in valid)
    nlag = max(1, Tmax // 2)
    num = np.zeros(nlag)
    cnt = np.zeros(nlag)
    for s in valid:
        x = s.reshape(len(s), -1) - mean
        ok = np.asarray(np.isfinite(x).all(axis=1), dtype=bool)
        x = np.where(ok[:, None], x, 0.0)
        T = len(x)
        n = 1 << int(math.ceil(math.log2(2 * T)))
        okf = np.fft.rfft(ok.astype(float), n)
        cnt_full = np.fft.irfft(okf * np.conj(okf), n)[:T]
        cnt[: min(T, nlag)] += np.round(cnt_full[:nlag])
        for c in range(x.shape[1]):
            xf = np.fft.rfft(x[:, c], n)
            ac = np.fft.irfft(xf * np.conj(xf), n)[:T]
            num[: min(T, nlag)] += ac[:nlag] / x.shape[1]
    if cnt[0] <= 0 or num[0] <= 0:
        return 1.0
    with np.errstate(invalid="ignore", divide="ignore"):
        rho = np.where(cnt > 0, num / np.where(cnt > 0, cnt, 1.0), 0.0) / (num[0] / cnt[0])
    tau = 1.0
    for M in range(1, nlag):
        tau += 2.0 * float(rho[M])
        if M >= _SOKAL_C * tau:
            break
    return max(1.0, tau)


# ============================================================================ the problem
@dataclass
class _Noise:
    """Per-sensor whitening: IMU tilt std σ (rad) or a marker's Cholesky factor, and κ."""

    sigma: float = 1.0
    chol: FloatArray = field(default_factory=lambda: np.eye(3))
    chol_rot: FloatArray = field(default_factory=lambda: np.eye(3))
    kappa: float = 1.0


@dataclass
class _ImuObs:
    """One IMU in one recording: its series relative to the recording's first tick (s)."""

    index: int  # IMU index in the problem
    t: FloatArray  # (n,) s, IMU clock
    R: FloatArray  # (n, 3, 3) orientations
    rate: FloatArray  # (n-1, 3) world angular rate over each interval (rad/s)
    q: FloatArray  # (n, 4) sign-continuous quaternions
    rv: FloatArray  # (n-1, 3) interval rotation vectors (world)
    valid: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, dtype=bool))


@dataclass
class _MarkerObs:
    index: int  # marker index in the problem
    position: FloatArray  # (T, 3)
    quat: FloatArray | None  # (T, 4)
    valid: NDArray[np.bool_]  # (T,)
    valid_rot: NDArray[np.bool_]  # (T,)


@dataclass
class _RecData:
    t0_ns: int
    stamp_ns: IntArray
    t: FloatArray  # (T,) s since t0
    theta_ref: FloatArray
    g: FloatArray  # (T, m)
    s: FloatArray  # (T, m) the side of each joint's play (deflect_cli.play.side)
    u: FloatArray  # (T, m) 1 where that side is not known yet (before the joint's first move)
    imus: list[_ImuObs]
    markers: list[_MarkerObs]


@dataclass
class _Eval:
    """Residual blocks (raw, physical units) and their Jacobians w.r.t. the full parameters."""

    x: FloatArray  # the parameters evaluated
    imu: list[list[tuple[FloatArray, FloatArray, FloatArray]]]  # per rec, per IMU: (v, J, cos)
    marker: list[list[tuple[FloatArray, FloatArray | None, FloatArray | None,
                            FloatArray | None]]]


class _Problem:
    """Data, layout and model of one calibration; parameters x in physical units."""

    def __init__(self, robot: RobotModel, recordings: Sequence[Recording],
                 settings: CalibrationSettings,
                 overrides: Parameters | None = None) -> None:
        if not isinstance(robot, RobotModel):
            raise ValueError("robot: must be a deflect_cli.kinematics.RobotModel")
        if isinstance(recordings, Recording):
            recordings = [recordings]
        if len(recordings) == 0:
            raise ValueError("recordings: at least one recording is needed")
        self.robot = robot
        self.settings = settings
        m = robot.m
        self.m = m
        self.joints = robot.joints
        imu_names: list[str] = []
        imu_info: dict[str, ImuRecording] = {}
        mk_names: list[str] = []
        mk_info: dict[str, MarkerRecording] = {}
        for r, rec in enumerate(recordings):
            rname = rec.name or f"recordings[{r}]"
            for imu in rec.imus:
                if imu.name in imu_info:
                    prev = imu_info[imu.name]
                    if prev.frame != imu.frame:
                        raise ValueError(f"{rname}.imus[{imu.name!r}].frame: {imu.frame!r} "
                                         f"differs from {prev.frame!r} in another recording")
                else:
                    imu_names.append(imu.name)
                    imu_info[imu.name] = imu
            for mk in rec.markers:
                if mk.name in mk_info:
                    if mk_info[mk.name].frame != mk.frame:
                        raise ValueError(f"{rname}.markers[{mk.name!r}].frame: {mk.frame!r} "
                                         f"differs from {mk_info[mk.name].frame!r}")
                else:
                    mk_names.append(mk.name)
                    mk_info[mk.name] = mk
            given = [i.name for i in rec.imus]
            if len(set(given)) != len(given):
                raise ValueError(f"{rname}.imus: an IMU name is given twice")
            given = [k.name for k in rec.markers]
            if len(set(given)) != len(given):
                raise ValueError(f"{rname}.markers: a marker name is given twice")
        if not imu_names and not mk_names:
            raise ValueError("recordings: no IMU and no marker: nothing to calibrate against")
        self.imu_names = imu_names
        self.marker_names = mk_names
        self.imu_frames = [imu_info[n].frame for n in imu_names]
        self.marker_frames = [mk_info[n].frame for n in mk_names]
        ov = overrides or Parameters()
        # Priors (or the parameters to evaluate, with overrides)
        self.mount0 = np.empty((len(imu_names), 4))
        self.tau0 = np.empty(len(imu_names))
        self.lam0 = np.empty((len(imu_names), 4))
        for i, n in enumerate(imu_names):
            info = imu_info[n]
            q = ov.mounts.get(n, info.mount)
            self.mount0[i] = _unit_quat(q, f"imus[{n!r}].mount")
            tau = float(ov.time_offsets_s.get(n, info.time_offset_s))
            if not math.isfinite(tau):
                raise ValueError(f"imus[{n!r}].time_offset_s: must be finite, got {tau!r}")
            self.tau0[i] = tau
            lam = np.asarray(info.bingham, dtype=float)
            if lam.shape != (4,) or not np.all(np.isfinite(lam)) or np.any(lam > 0):
                raise ValueError(f"imus[{n!r}].bingham: must be 4 finite values <= 0, "
                                 f"got {info.bingham!r}")
            self.lam0[i] = lam
        self.c0 = _per_joint(ov.compliance, self.joints, "compliance")
        self.b0 = _per_joint(ov.backlash, self.joints, "backlash")
        self.cov0 = [_checked_covariance(mk_info[n].covariance, f"markers[{n!r}].covariance")
                     for n in mk_names]
        self.covr0 = [_checked_covariance(mk_info[n].rotation_covariance,
                                  f"markers[{n!r}].rotation_covariance") for n in mk_names]

        # Frames, FK, joint axes, downstream masks
        model = robot.model
        for f, key in [*((f, "imus.frame") for f in self.imu_frames),
                       *((f, "markers.frame") for f in self.marker_frames)]:
            if not model.existFrame(f):
                raise ValueError(f"{key}: {f!r} is not a frame of {robot.urdf_path.name}")
        sensor_frames = list(dict.fromkeys(self.imu_frames + self.marker_frames))
        self.fk_frames = sensor_frames + list(self.joints)  # Pinocchio names a joint's frame so
        self.fk = robot.batched_fk(self.fk_frames)
        self.imu_fk = [self.fk_frames.index(f) for f in self.imu_frames]
        self.mk_fk = [self.fk_frames.index(f) for f in self.marker_frames]
        self.joint_fk = [len(sensor_frames) + j for j in range(m)]
        data = model.createData()
        q_hold = robot.q_full(np.zeros(m))
        pin.computeJointJacobians(model, data, q_hold)
        pin.updateFramePlacements(model, data)
        J = np.asarray(data.J)
        iv = robot.state_velocity_indices()
        self.axis_local = np.empty((m, 3))
        for j, name in enumerate(self.joints):
            R_j = np.asarray(data.oMi[model.getJointId(name)].rotation)
            a = J[3:, iv[j]]
            self.axis_local[j] = R_j.T @ a / np.linalg.norm(a)
        # The world's up in the base frame (the base frame does not move with the state).
        if robot.base_frame is not None:
            R_rb = np.asarray(data.oMf[model.getFrameId(robot.base_frame)].rotation)
        else:
            R_rb = np.eye(3)
        self.up_base = R_rb.T @ np.array([0.0, 0.0, 1.0])
        jids = [model.getJointId(n) for n in self.joints]

        def downstream(frame: str) -> NDArray[np.bool_]:
            chain = set()
            j = model.frames[model.getFrameId(frame)].parentJoint
            while j > 0:
                chain.add(j)
                j = model.parents[j]
            return np.array([jid in chain for jid in jids])

        self.imu_down = np.array([downstream(f) for f in self.imu_frames]).reshape(-1, m)
        self.mk_down = np.array([downstream(f) for f in self.marker_frames]).reshape(-1, m)

        # Layout of the full parameter vector: mounts (3 per IMU), compliances, time offsets
        ni = len(imu_names)
        # accelerometer-bias nuisance (3 per IMU, in g) when its prior is given
        self.bias_sigma = settings.accel_bias_sigma_g
        nb = 3 * ni if self.bias_sigma is not None else 0
        self.n_par = 3 * ni + m + ni + nb + 2 * m
        self.ix_bias = 3 * ni + m + ni + np.arange(nb)
        self.ix_b = 3 * ni + m + ni + nb + np.arange(m)  # the joints' play
        # nuisance: each joint's offset before its side is known (±b, or 0: which side it was
        # left on before the recording), with the prior N(0, σ_o²), σ_o the play's scale
        self.ix_o = 3 * ni + m + ni + nb + m + np.arange(m)
        self.o_sigma = settings.backlash_scale_deg * _DEG
        self.sl_mount = [slice(3 * i, 3 * i + 3) for i in range(ni)]
        self.ix_c = 3 * ni + np.arange(m)
        self.ix_tau = 3 * ni + m + np.arange(ni)
        names: list[str] = []
        for n in imu_names:
            names += [f"imu.{n}.mount.{a}" for a in "xyz"]
        names += [f"robot.compliance.{j}" for j in self.joints]
        names += [f"imu.{n}.time_offset" for n in imu_names]
        if nb:
            for n in imu_names:
                names += [f"imu.{n}.accel_bias.{a}" for a in "xyz"]
        names += [f"robot.backlash.{j}" for j in self.joints]
        names += [f"robot.backlash.{j}.initial_offset" for j in self.joints]
        self.par_names = tuple(names)
        # blocks for the undetermined rule: (key, indices)
        self.blocks: list[tuple[str, NDArray[np.int64]]] = []
        for i, n in enumerate(imu_names):
            self.blocks.append((f"imu.{n}.mount", np.arange(3 * i, 3 * i + 3)))
        for j, name in enumerate(self.joints):
            self.blocks.append((f"robot.compliance.{name}", np.array([self.ix_c[j]])))
        for i, n in enumerate(imu_names):
            self.blocks.append((f"imu.{n}.time_offset", np.array([self.ix_tau[i]])))
        for j, name in enumerate(self.joints):
            self.blocks.append((f"robot.backlash.{name}", np.array([self.ix_b[j]])))

        # Recordings: θref, g once per tick, IMU series, markers
        self.recs: list[_RecData] = []
        for r, rec in enumerate(recordings):
            self.recs.append(self._prepare(r, rec))
        gmax = np.zeros(m)
        for rd in self.recs:
            if len(rd.g):
                gmax = np.maximum(gmax, np.max(np.abs(rd.g), axis=0))
        self.gmax = gmax
        # Scales: the undetermined rule's units (and the optimiser's variables)
        # One compliance scale for the robot: the compliance that bends its most loaded joint
        # by bend_scale_deg. A joint-wise scale (1°/max|g_j|) would call a wrist compliance
        # "determined" at ±300 % because its bend is tiny either way; that is a wild value.
        g_all = float(gmax.max()) if gmax.size else 0.0
        self.c_scale = settings.bend_scale_deg * _DEG / g_all if g_all > _ZERO_TORQUE else 1.0
        self.scale = np.concatenate([np.full(3 * ni, settings.mount_scale_deg * _DEG),
                                     np.full(m, self.c_scale),
                                     np.full(ni, settings.time_offset_scale_s),
                                     np.full(len(self.ix_bias), self.bias_sigma or 1.0),
                                     np.full(2 * m, settings.backlash_scale_deg * _DEG)])
        self.x0 = np.concatenate([np.zeros(3 * ni), self.c0, self.tau0,
                                  np.zeros(len(self.ix_bias)), self.b0, np.zeros(m)])
        self.set_valid(self.x0)

    # ----------------------------------------------------------------------- preparation
    def _prepare(self, r: int, rec: Recording) -> _RecData:
        rname = rec.name or f"recordings[{r}]"
        st = np.asarray(rec.stamp_ns)
        if st.ndim != 1 or not np.issubdtype(st.dtype, np.integer):
            raise ValueError(f"{rname}.stamp_ns: must be a (T,) integer array (ns), got "
                             f"{st.dtype} {st.shape}")
        st = st.astype(np.int64)
        T = st.shape[0]
        if T < 2:
            raise ValueError(f"{rname}.stamp_ns: needs at least 2 ticks, got {T}")
        if np.any(np.diff(st) <= 0):
            raise ValueError(f"{rname}.stamp_ns: must be strictly increasing")
        th = np.asarray(rec.theta_ref, dtype=float)
        if th.shape != (T, self.m):
            raise ValueError(f"{rname}.theta_ref: must have shape ({T}, {self.m}) "
                             f"({', '.join(self.joints)}), got {th.shape}")
        if not np.all(np.isfinite(th)):
            raise ValueError(f"{rname}.theta_ref: must be finite (encoder angles)")
        t0 = int(st[0])
        t = (st - np.int64(t0)).astype(np.float64) / _NS
        g = self.robot.gravities(th).reshape(T, self.m)
        side, known = play.side(th)
        imus: list[_ImuObs] = []
        for imu in rec.imus:
            key = f"{rname}.imus[{imu.name!r}]"
            ist = np.asarray(imu.stamp_ns)
            if ist.ndim != 1 or not np.issubdtype(ist.dtype, np.integer):
                raise ValueError(f"{key}.stamp_ns: must be a (n,) integer array (ns)")
            ist = ist.astype(np.int64)
            n = ist.shape[0]
            if n < 2:
                raise ValueError(f"{key}.stamp_ns: needs at least 2 samples, got {n}")
            if np.any(np.diff(ist) <= 0):
                raise ValueError(f"{key}.stamp_ns: must be strictly increasing")
            qo = np.asarray(imu.quat_xyzw, dtype=float)
            if qo.shape != (n, 4):
                raise ValueError(f"{key}.quat_xyzw: must have shape ({n}, 4), got {qo.shape}")
            nrm = np.linalg.norm(qo, axis=1)
            if not np.all(np.isfinite(nrm)) or np.any(nrm < 1e-6):
                raise ValueError(f"{key}.quat_xyzw: must be finite and non-zero")
            qo = qo / nrm[:, None]
            # sign-continuous, so that consecutive samples take the short way round
            dots = np.sum(qo[1:] * qo[:-1], axis=1)
            flips = np.concatenate([[1.0], np.cumprod(np.where(dots < 0, -1.0, 1.0))])
            qo = qo * flips[:, None]
            ti = (ist - np.int64(t0)).astype(np.float64) / _NS
            rv = _log_quat(quat.mul(qo[1:], quat.conj(qo[:-1])))
            rate = _smoothed_rate(ti, qo, _RATE_WINDOW_S)
            imus.append(_ImuObs(self.imu_names.index(imu.name), ti, quat.to_matrix(qo), rate,
                                qo, rv))
        markers: list[_MarkerObs] = []
        for mk in rec.markers:
            key = f"{rname}.markers[{mk.name!r}]"
            p = np.asarray(mk.position, dtype=float)
            if p.shape != (T, 3):
                raise ValueError(f"{key}.position: must have shape ({T}, 3), got {p.shape}")
            valid = np.isfinite(p).all(axis=1)
            qm: FloatArray | None = None
            vr = np.zeros(T, dtype=bool)
            if mk.quat_xyzw is not None:
                qm = np.asarray(mk.quat_xyzw, dtype=float)
                if qm.shape != (T, 4):
                    raise ValueError(f"{key}.quat_xyzw: must have shape ({T}, 4), "
                                     f"got {qm.shape}")
                nq = np.linalg.norm(qm, axis=1)
                vr = np.isfinite(nq) & (nq > 1e-6)
                qm = np.where(vr[:, None], qm / np.where(vr, nq, 1.0)[:, None], 0.0)
            markers.append(_MarkerObs(self.marker_names.index(mk.name), p, qm, valid, vr))
        return _RecData(t0, st, t, th, g, side, (~known).astype(float), imus, markers)

    def set_valid(self, x: FloatArray) -> None:
        """Ticks where each IMU has data, for the time offsets in x (fixed during one fit)."""
        s = self.settings
        for rd in self.recs:
            for io in rd.imus:
                sq = rd.t - x[self.ix_tau[io.index]]
                k = np.searchsorted(io.t, sq, side="right") - 1
                inside = (sq >= io.t[0] + s.edge_margin_s) & (sq <= io.t[-1] - s.edge_margin_s)
                kc = np.clip(k, 0, len(io.t) - 2)
                gap = (io.t[kc + 1] - io.t[kc]) > s.max_gap_s
                io.valid = inside & ~gap

    # ------------------------------------------------------------------------ evaluation
    def evaluate(self, x: FloatArray, jacobian: bool = True) -> _Eval:
        """Raw residual blocks at x, and (if asked) their Jacobians (rows, n_par)."""
        P = self.n_par
        c = x[self.ix_c]
        b = x[self.ix_b]
        o = x[self.ix_o]
        deltas = [x[sl] for sl in self.sl_mount]
        R_m = [quat.to_matrix(quat.mul(self.mount0[i], _exp_quat(d)))
               for i, d in enumerate(deltas)]
        Jr = [_right_jacobian(d) for d in deltas] if jacobian else []
        out_imu: list[list[tuple[FloatArray, FloatArray, FloatArray]]] = []
        out_mk: list[list[tuple[FloatArray, FloatArray | None, FloatArray | None,
                                FloatArray | None]]] = []
        up = self.up_base
        for rd in self.recs:
            theta = rd.theta_ref + c * rd.g + b * rd.s + o * rd.u
            pos, qf = self.fk(theta)
            R = quat.to_matrix(qf)  # (T, F, 3, 3)
            if jacobian:
                a = (R[:, self.joint_fk] @ self.axis_local[:, :, None])[..., 0]  # (T, m, 3)
                pj = pos[:, self.joint_fk]  # (T, m, 3)
            rec_imu = []
            for io in rd.imus:
                i = io.index
                ok = io.valid
                RF = R[ok, self.imu_fk[i]]  # (n, 3, 3) base ← frame
                w = up @ RF  # R_Fᵀ up (row form)
                gp = w @ R_m[i]  # R_mᵀ w (row form)
                if len(self.ix_bias):
                    # the stage's up is the accelerometer's direction: biased by β = b/g
                    raw = gp + x[self.ix_bias[3 * i : 3 * i + 3]]
                    nrm = np.linalg.norm(raw, axis=1, keepdims=True)
                    gpb = raw / nrm
                    # ∂gpb/∂gp = (I − gpb gpbᵀ)/|gp + β|
                    Pj = (np.eye(3) - gpb[:, :, None] * gpb[:, None, :]) / nrm[:, :, None]
                else:
                    gpb = gp
                sq = rd.t[ok] - x[self.ix_tau[i]]
                kk = np.clip(np.searchsorted(io.t, sq, side="right") - 1, 0, len(io.t) - 2)
                frac = ((sq - io.t[kk]) / (io.t[kk + 1] - io.t[kk]))[:, None]
                Robs = _exp_matrix(io.rv[kk] * frac) @ io.R[kk]
                v = (Robs @ gpb[:, :, None])[..., 0]
                RP = Robs[:, :2] @ Pj if len(self.ix_bias) else Robs[:, :2]
                Jb = np.zeros((len(v), 2, P))
                if jacobian:
                    # mount: P_xy R_obs [gp]_× J_r
                    Jb[:, :, self.sl_mount[i]] = (RP @ _skew(gp)) @ Jr[i]
                    # compliance: −P_xy R_obs R_mᵀ R_Fᵀ (a_j × up) g_j
                    axu = np.cross(a[ok], up)  # (n, m, 3)
                    dgp = -(axu @ RF) @ R_m[i]  # (n, m, 3): rows R_mᵀ R_Fᵀ (a_j × up)
                    dv = RP @ dgp.transpose(0, 2, 1)  # (n, 2, m): ∂v/∂θeff
                    dv *= self.imu_down[i][None, None, :]
                    Jb[:, :, self.ix_c] = dv * rd.g[ok][:, None, :]
                    # backlash: the same with the side s_j for g_j
                    Jb[:, :, self.ix_b] = dv * rd.s[ok][:, None, :]
                    Jb[:, :, self.ix_o] = dv * rd.u[ok][:, None, :]
                    # time offset: ∂v/∂τ = −ω × v
                    Jb[:, :, self.ix_tau[i]] = -np.cross(io.rate[kk], v)[:, :2]
                    if len(self.ix_bias):
                        Jb[:, :, self.ix_bias[3 * i : 3 * i + 3]] = RP
                rec_imu.append((v, Jb, v[:, 2]))
            out_imu.append(rec_imu)
            rec_mk = []
            for mo in rd.markers:
                k = mo.index
                f = self.mk_fk[k]
                ok = mo.valid
                e = mo.position[ok] - pos[ok, f]
                Je = None
                if jacobian:
                    Je = np.zeros((len(e), 3, P))
                    lever = pos[ok, f][:, None, :] - pj[ok]  # (n, m, 3)
                    dp = np.cross(a[ok], lever)  # (n, m, 3) ∂Pos/∂θ_j
                    dp *= self.mk_down[k][None, :, None]
                    Je[:, :, self.ix_c] = -np.transpose(dp * rd.g[ok][:, :, None], (0, 2, 1))
                    Je[:, :, self.ix_b] = -np.transpose(dp * rd.s[ok][:, :, None], (0, 2, 1))
                    Je[:, :, self.ix_o] = -np.transpose(dp * rd.u[ok][:, :, None], (0, 2, 1))
                er = Jer = None
                if mo.quat is not None:
                    okr = mo.valid_rot
                    er = _log_quat(quat.mul(mo.quat[okr], quat.conj(qf[okr, f])))
                    if jacobian:
                        Jer = np.zeros((len(er), 3, P))
                        da = -a[okr] * self.mk_down[k][None, :, None]
                        Jer[:, :, self.ix_c] = np.transpose(da * rd.g[okr][:, :, None],
                                                            (0, 2, 1))
                        Jer[:, :, self.ix_b] = np.transpose(da * rd.s[okr][:, :, None],
                                                            (0, 2, 1))
                        Jer[:, :, self.ix_o] = np.transpose(da * rd.u[okr][:, :, None],
                                                            (0, 2, 1))
                rec_mk.append((e, Je, er, Jer))
            out_mk.append(rec_mk)
        return _Eval(x.copy(), out_imu, out_mk)

    # ------------------------------------------------------------------- whitened system
    def stack(self, ev: _Eval, noise: _NoiseSet, jacobian: bool = True
              ) -> tuple[FloatArray, FloatArray | None, FloatArray]:
        """Whitened, κ-scaled residuals (n,), Jacobian (n, n_par) w.r.t. x, and each row's
        robust-loss knee C (n,) in those units."""
        rs: list[NDArray[Any]] = []
        Js: list[NDArray[Any]] = []
        Cs: list[NDArray[Any]] = []
        knee = self.settings.robust_scale ** 2
        for rd, blocks in zip(self.recs, ev.imu, strict=True):
            for io, (v, Jb, _) in zip(rd.imus, blocks, strict=True):
                nz = noise.imu[io.index]
                w = 1.0 / (nz.sigma * math.sqrt(nz.kappa))
                rs.append(w * v[:, :2].reshape(-1))
                if jacobian:
                    Js.append(w * Jb.reshape(-1, self.n_par))
                Cs.append(np.full(2 * len(v), knee / nz.kappa))
        for rd, mblocks in zip(self.recs, ev.marker, strict=True):
            for mo, (e, Je, er, Jer) in zip(rd.markers, mblocks, strict=True):
                nz = noise.marker[mo.index]
                s = 1.0 / math.sqrt(nz.kappa)
                rs.append(s * np.linalg.solve(nz.chol, e.T).T.reshape(-1))
                if jacobian and Je is not None:
                    Jw = np.linalg.solve(nz.chol, Je.transpose(1, 0, 2).reshape(3, -1))
                    Js.append(s * Jw.reshape(3, len(e), self.n_par).transpose(1, 0, 2)
                              .reshape(-1, self.n_par))
                Cs.append(np.full(3 * len(e), knee / nz.kappa))
                if er is not None:
                    rs.append(s * np.linalg.solve(nz.chol_rot, er.T).T.reshape(-1))
                    if jacobian and Jer is not None:
                        Jw = np.linalg.solve(nz.chol_rot,
                                             Jer.transpose(1, 0, 2).reshape(3, -1))
                        Js.append(s * Jw.reshape(3, len(er), self.n_par).transpose(1, 0, 2)
                                  .reshape(-1, self.n_par))
                    Cs.append(np.full(3 * len(er), knee / nz.kappa))
        # the nuisances' priors: the accelerometer biases N(0, σ_b²), the initial-side
        # offsets N(0, σ_o²); pseudo-residuals x/σ, never robust
        priors = [(self.ix_o, self.o_sigma)]
        if len(self.ix_bias):
            assert self.bias_sigma is not None
            priors.insert(0, (self.ix_bias, self.bias_sigma))
        for ix, sigma in priors:
            rs.append(ev.x[ix] / sigma)
            if jacobian:
                Jp = np.zeros((len(ix), self.n_par))
                Jp[np.arange(len(ix)), ix] = 1.0 / sigma
                Js.append(Jp)
            Cs.append(np.full(len(ix), 1e12))
        r = np.concatenate(rs) if rs else np.zeros(0)
        J = (np.concatenate(Js) if Js else np.zeros((0, self.n_par))) if jacobian else None
        return r, J, np.concatenate(Cs) if Cs else np.zeros(0)

    def row_blocks(self, block_s: float) -> tuple[NDArray[np.int64], int]:
        """Time block of every row of :meth:`stack` (same order): each recording is cut into
        ``round(duration / block_s)`` (at least 1) blocks of equal duration."""
        ids: list[NDArray[np.int64]] = []
        offsets = []
        total = 0
        for rd in self.recs:
            dur = float(rd.t[-1] - rd.t[0]) if len(rd.t) > 1 else 0.0
            nb = max(1, round(dur / block_s))
            offsets.append((total, nb, dur))
            total += nb

        def blk(r: int, t: FloatArray, per_tick: int) -> NDArray[np.int64]:
            off, nb, dur = offsets[r]
            b = np.minimum(np.floor(t / max(dur, 1e-9) * nb).astype(np.int64), nb - 1) + off
            return np.repeat(b, per_tick)

        for r, rd in enumerate(self.recs):
            for io in rd.imus:
                ids.append(blk(r, rd.t[io.valid], 2))
        for r, rd in enumerate(self.recs):
            for mo in rd.markers:
                ids.append(blk(r, rd.t[mo.valid], 3))
                if mo.quat is not None:
                    ids.append(blk(r, rd.t[mo.valid_rot], 3))
        # the bias prior's rows belong to no block (never deleted)
        ids.append(np.full(len(self.ix_bias), -1, dtype=np.int64))
        ids.append(np.full(len(self.ix_o), -1, dtype=np.int64))
        return (np.concatenate(ids) if ids else np.zeros(0, dtype=np.int64)), total

    # ------------------------------------------------------------------------ noise
    def prior_noise(self) -> _NoiseSet:
        imu = []
        for i in range(len(self.imu_names)):
            mom = bingham_moments(self.lam0[i])
            # per component of (v_x, v_y): E[sin² tilt]/2 ≈ 2·E[sin²(tilt/2)]
            imu.append(_Noise(sigma=math.sqrt(max(2.0 * float(mom[0] + mom[1]), 1e-30))))
        mk = [_Noise(chol=_chol(c), chol_rot=_chol(cr))
              for c, cr in zip(self.cov0, self.covr0, strict=True)]
        return _NoiseSet(imu, mk)

    def estimate_noise(self, ev: _Eval) -> tuple[_NoiseSet, dict[str, Any]]:
        """Noise from the residuals at ev: σ, λ and κ per IMU, Σ and κ per marker."""
        ni, nm = len(self.imu_names), len(self.marker_names)
        imu_v: list[list[FloatArray]] = [[] for _ in range(ni)]
        imu_series: list[list[FloatArray]] = [[] for _ in range(ni)]
        imu_times: list[list[FloatArray]] = [[] for _ in range(ni)]
        mk_e: list[list[FloatArray]] = [[] for _ in range(nm)]
        mk_r: list[list[FloatArray]] = [[] for _ in range(nm)]
        mk_series: list[list[FloatArray]] = [[] for _ in range(nm)]
        for rd, blocks in zip(self.recs, ev.imu, strict=True):
            for io, (v, _, _) in zip(rd.imus, blocks, strict=True):
                imu_v[io.index].append(v)
                full = np.full((len(rd.t), 2), np.nan)
                full[io.valid] = v[:, :2]
                imu_series[io.index].append(full)
                imu_times[io.index].append(rd.t)
        for rd, mblocks in zip(self.recs, ev.marker, strict=True):
            for mo, (e, _, er, _) in zip(rd.markers, mblocks, strict=True):
                mk_e[mo.index].append(e)
                if er is not None:
                    mk_r[mo.index].append(er)
                full = np.full((len(rd.t), 3), np.nan)
                full[mo.valid] = e
                mk_series[mo.index].append(full)
        prior = self.prior_noise()
        imu_noise: list[_Noise] = []
        info: dict[str, Any] = {"bingham": {}, "sigma": {}, "slow": {}, "cov": {},
                                "cov_rot": {}, "kappa": {}}
        for i, n in enumerate(self.imu_names):
            if not imu_v[i] or sum(len(v) for v in imu_v[i]) < 2:
                imu_noise.append(prior.imu[i])
                info["bingham"][n] = self.lam0[i].copy()
                continue
            v = np.concatenate(imu_v[i])
            sigma = math.sqrt(max(float(np.mean(v[:, :2] ** 2)), 1e-24))
            kappa = _autocorrelation_time(imu_series[i])
            cosphi = np.clip(v[:, 2] / np.linalg.norm(v, axis=1), -1.0, 1.0)
            s2 = max(float(np.mean(0.5 * (1.0 - cosphi))), 1e-18)
            info["bingham"][n] = bingham_from_tilt(s2)
            info["sigma"][n] = sigma
            info["slow"][n] = _slow_part(imu_series[i], imu_times[i])
            info["kappa"][f"imu.{n}"] = kappa
            imu_noise.append(_Noise(sigma=sigma, kappa=kappa))
        mk_noise: list[_Noise] = []
        for k, n in enumerate(self.marker_names):
            e = np.concatenate(mk_e[k]) if mk_e[k] else np.zeros((0, 3))
            if len(e) < 4:
                mk_noise.append(prior.marker[k])
                info["cov"][n] = self.cov0[k].copy()
                continue
            cov = e.T @ e / len(e)
            cov = 0.5 * (cov + cov.T) + 1e-18 * np.eye(3)
            info["cov"][n] = cov
            chol_rot = prior.marker[k].chol_rot
            if mk_r[k] and sum(len(x) for x in mk_r[k]) >= 4:
                er = np.concatenate(mk_r[k])
                cr = er.T @ er / len(er)
                cr = 0.5 * (cr + cr.T) + 1e-18 * np.eye(3)
                info["cov_rot"][n] = cr
                chol_rot = _chol(cr)
            chol = _chol(cov)
            white = [np.asarray(np.linalg.solve(chol, s.T).T, dtype=np.float64)
                     for s in mk_series[k]]
            kappa = _autocorrelation_time(white)
            info["kappa"][f"marker.{n}"] = kappa
            mk_noise.append(_Noise(chol=chol, chol_rot=chol_rot, kappa=kappa))
        return _NoiseSet(imu_noise, mk_noise), info

    # ----------------------------------------------------------------- undetermined rule
    def structural(self) -> list[_Fixed]:
        """Compliances and plays no residual can depend on: a joint no sensor is downstream
        of; a joint whose gravity torque is zero over the data (its compliance); a joint that
        never moves through its play, whose side stays constant (its play: a constant offset,
        which the mounts take)."""
        out = []
        seen_by = np.asarray(self.imu_down.any(axis=0) | self.mk_down.any(axis=0))
        ni = len(self.imu_names)
        s_all = np.concatenate([rd.s for rd in self.recs]) if self.recs else np.zeros((0, self.m))
        for j, name in enumerate(self.joints):
            b = 2 * ni + self.m + j
            d = np.zeros(self.n_par)
            d[self.ix_b[j]] = 1.0
            if not seen_by[j]:
                out.append(_Fixed(b, d, reason=f"no IMU or marker is downstream of {name}: no "
                                               "sensor sees its play"))
            elif s_all.size == 0 or not (s_all[:, j].min() < -0.99
                                         and s_all[:, j].max() > 0.99):
                out.append(_Fixed(b, d, reason=(
                    f"{name} never reverses its direction of motion over the data (by "
                    f"{2 * math.degrees(play.TRAVEL_RAD):g}° at least), so its play is a "
                    "constant offset that the mounts take")))
        for j, name in enumerate(self.joints):
            b = len(self.imu_names) + j
            d = np.zeros(self.n_par)
            d[self.ix_c[j]] = 1.0
            if not seen_by[j]:
                out.append(_Fixed(b, d, reason=f"no IMU or marker is downstream of {name}: no "
                                               "sensor sees its bend"))
            elif self.gmax[j] <= _ZERO_TORQUE:
                out.append(_Fixed(b, d, reason=(
                    f"the gravity torque of {name} is zero over the data (max |g| = "
                    f"{self.gmax[j]:.1e} N·m: a vertical axis), so it never bends")))
        return out


@dataclass
class _NoiseSet:
    imu: list[_Noise]
    marker: list[_Noise]


def _per_joint(values: Mapping[str, float], joints: Sequence[str], key: str) -> FloatArray:
    """(m,) from joint → value (0 where not given), each joint a state joint, each finite."""
    out = np.zeros(len(joints))
    for jname, v in values.items():
        if jname not in joints:
            raise ValueError(f"{key}: {jname!r} is not a state joint ({', '.join(joints)})")
        if not math.isfinite(float(v)):
            raise ValueError(f"{key}[{jname!r}]: must be finite, got {v!r}")
        out[list(joints).index(jname)] = float(v)
    return out


def _chol(c: FloatArray) -> FloatArray:
    return np.asarray(np.linalg.cholesky(c), dtype=np.float64)


def _unit_quat(q: ArrayLike, key: str) -> FloatArray:
    a = np.asarray(q, dtype=float)
    if a.shape != (4,) or not np.all(np.isfinite(a)) or np.linalg.norm(a) < 1e-6:
        raise ValueError(f"{key}: must be a finite non-zero xyzw quaternion, got {q!r}")
    return np.asarray(quat.canonical(a / np.linalg.norm(a)))


def _checked_covariance(c: ArrayLike, key: str) -> FloatArray:
    a = np.asarray(c, dtype=float)
    if a.shape == (3,):
        a = np.diag(a)
    if a.shape != (3, 3) or not np.all(np.isfinite(a)):
        raise ValueError(f"{key}: must be a 3×3 matrix (or its diagonal), got shape {a.shape}")
    a = 0.5 * (a + a.T)
    if np.linalg.eigvalsh(a).min() <= 0:
        raise ValueError(f"{key}: must be positive definite")
    return a


# ============================================================================ the solver
class _ScaledLoss:
    """A robust loss with a per-residual knee C_i (z = f², in whitened, κ-scaled units):
    ρ_i(z) = C_i·ρ(z / C_i) — so each sensor's knee sits at ``robust_scale`` of its own σ."""

    def __init__(self, kind: str, C: FloatArray) -> None:
        self.kind = kind
        self.C = C

    def __call__(self, z: FloatArray) -> FloatArray:
        C = self.C
        u = z / C
        out = np.empty((3, len(z)))
        if self.kind == "soft_l1":
            s = np.sqrt(1.0 + u)
            out[0] = 2.0 * (s - 1.0)
            out[1] = 1.0 / s
            out[2] = -0.5 / (s**3)
        elif self.kind == "huber":
            small = u <= 1.0
            su = np.sqrt(np.where(small, 1.0, u))
            out[0] = np.where(small, u, 2.0 * su - 1.0)
            out[1] = np.where(small, 1.0, 1.0 / su)
            out[2] = np.where(small, 0.0, -0.5 / su**3)
        elif self.kind == "cauchy":
            out[0] = np.log1p(u)
            out[1] = 1.0 / (1.0 + u)
            out[2] = -1.0 / (1.0 + u) ** 2
        elif self.kind == "arctan":
            out[0] = np.arctan(u)
            out[1] = 1.0 / (1.0 + u**2)
            out[2] = -2.0 * u / (1.0 + u**2) ** 2
        else:  # linear
            out[0] = u
            out[1] = 1.0
            out[2] = 0.0
        out[0] *= C
        out[2] /= C
        return out


@dataclass
class _Fit:
    x: FloatArray
    nfev: int
    njev: int
    cost: float
    status: int
    message: str


def _solve(prob: _Problem, noise: _NoiseSet, B: FloatArray, x_start: FloatArray) -> _Fit:
    """least_squares over β, x = x0 + scale ⊙ (B β); start from x_start projected on B."""
    scale = prob.scale
    if B.shape[1] == 0:
        return _Fit(prob.x0.copy(), 0, 0, 0.0, 1, "no free parameter")
    beta0 = B.T @ ((x_start - prob.x0) / scale)
    _, _, C = prob.stack(prob.evaluate(prob.x0, jacobian=False), noise, jacobian=False)
    loss = _ScaledLoss(prob.settings.loss, C)
    def x_of(beta: FloatArray) -> FloatArray:
        return np.asarray(prob.x0 + scale * (B @ beta))

    def fun(beta: FloatArray) -> FloatArray:
        # residuals only: trial points the trust region rejects need no Jacobian
        return prob.stack(prob.evaluate(x_of(beta), jacobian=False), noise, jacobian=False)[0]

    def jac(beta: FloatArray) -> FloatArray:
        _, J, _ = prob.stack(prob.evaluate(x_of(beta)), noise)
        assert J is not None
        return np.asarray((J * scale) @ B)

    res = least_squares(fun, beta0, jac=jac, loss=loss, f_scale=1.0, method="trf",
                        x_scale=1.0, max_nfev=prob.settings.max_nfev, xtol=1e-8, ftol=1e-8,
                        gtol=1e-8)
    return _Fit(x_of(res.x), int(res.nfev), int(res.njev or 0), float(res.cost),
                int(res.status), str(res.message))


@dataclass(frozen=True)
class _Fixed:
    """A direction the rule fixed: its block, the direction (n_par,) in scale units, the
    standard error it had (scale units; inf when structural), the structural reason (empty
    for the rule's), the data's weak direction it came from (n_par,) or None."""

    block: int
    direction: FloatArray
    se_units: float = math.inf
    reason: str = ""
    weak: FloatArray | None = None


@dataclass
class _System:
    """The whitened, κ-scaled residuals r (n,) and Jacobian Js (n, n_par) in scale units at
    some x, with each row's jackknife block (-1: the bias prior's rows, never deleted)."""

    r: FloatArray
    Js: FloatArray
    block: NDArray[np.int64]
    n_blocks: int


def _system(prob: _Problem, noise: _NoiseSet, x: FloatArray) -> _System:
    r, J, _ = prob.stack(prob.evaluate(x), noise)
    assert J is not None
    block_s = prob.settings.jackknife_block_s
    ids, nb = prob.row_blocks(block_s) if block_s is not None else (np.zeros(0, np.int64), 0)
    return _System(r, J * prob.scale, ids, nb)


def _basis(P: int, fixed: Sequence[FloatArray]) -> FloatArray:
    """Orthonormal basis (P, P') of the complement of the fixed directions (scale units)."""
    if not fixed:
        return np.eye(P)
    D = np.array(fixed).T  # (P, k)
    U, s, _ = np.linalg.svd(D, full_matrices=True)
    rank = int(np.sum(s > 1e-9))
    B = np.array(U[:, rank:])
    # a fixed single parameter stays exactly at its value: its row of the complement is zero
    # in exact arithmetic, ~1e-17 from the SVD (which LAPACK build decides)
    for d in fixed:
        nz = np.flatnonzero(d)
        if nz.size == 1:
            B[nz[0]] = 0.0
    return B


def _inverse(H: FloatArray) -> FloatArray:
    """Inverse of a symmetric positive semi-definite matrix whose null directions come out
    with a huge (not zero, as with a pseudo-inverse) variance."""
    w, V = np.linalg.eigh(H)
    w = np.maximum(w, 1e-12 * max(float(w.max()), 1e-300))
    return np.asarray((V / w) @ V.T)


def _covariance(sys_: _System, B: FloatArray) -> FloatArray:
    """Covariance (n_par, n_par) in scale units of the parameters free in B.

    ``B (BᵀHB)⁻¹ Bᵀ`` (H = JᵀJ), each parameter's standard error then raised to the
    delete-one-block jackknife's where that is larger (module doc, "Standard errors").
    """
    P = sys_.Js.shape[1]
    if B.shape[1] == 0:
        return np.zeros((P, P))
    Jb = sys_.Js @ B
    Hb = Jb.T @ Jb
    cov = B @ _inverse(Hb) @ B.T
    nb = sys_.n_blocks
    if nb < 3:
        return cov
    g_tot = Jb.T @ sys_.r
    reps = np.empty((nb, B.shape[1]))
    for b in range(nb):
        sel = sys_.block == b
        Jk = Jb[sel]
        # One Gauss–Newton step of the fit without block b. A direction only that block
        # determines has a (near-)zero eigenvalue left: its step, and so its SE, is huge.
        reps[b] = -(_inverse(Hb - Jk.T @ Jk) @ (g_tot - Jk.T @ sys_.r[sel]))
    dev = reps - reps.mean(axis=0)
    cov_jack = B @ ((nb - 1) / nb * dev.T @ dev) @ B.T
    se_m = np.sqrt(np.maximum(np.diag(cov), 0.0))
    se_j = np.sqrt(np.maximum(np.diag(cov_jack), 0.0))
    f = np.where(se_m > 0, np.maximum(1.0, se_j / np.where(se_m > 0, se_m, 1.0)), 1.0)
    return np.asarray(cov * np.outer(f, f))


def _determine(prob: _Problem, sys_: _System, off: Sequence[FloatArray],
               fixed: Sequence[_Fixed]) -> list[_Fixed]:
    """The undetermined rule (module doc).

    ``off`` are directions fixed by the caller (switched-off groups), never reported;
    ``fixed`` those already undetermined (the structural ones, with their reason). Then,
    greedily: the direction of largest variance among the free parameters (the accelerometer
    biases, a nuisance bounded by their prior, marginalised) while its standard error exceeds
    one scale unit; its part in the parameter block that carries most of it is fixed, and the
    covariance (with its jackknife) recomputed without it.
    """
    out = list(fixed)
    nuis = [np.eye(prob.n_par)[k] for k in (*prob.ix_bias, *prob.ix_o)]
    while True:
        B = _basis(prob.n_par, [*off, *(e.direction for e in out)])
        BE = _basis(prob.n_par, [*off, *nuis, *(e.direction for e in out)])
        if B.shape[1] == 0 or BE.shape[1] == 0:
            return out
        cov = _covariance(sys_, B)
        w, V = np.linalg.eigh(BE.T @ cov @ BE)
        if w[-1] <= 1.0:
            return out
        v = BE @ V[:, -1]
        loads = [float(np.linalg.norm(v[idx])) for _, idx in prob.blocks]
        b = int(np.argmax(loads))
        d = np.zeros(prob.n_par)
        d[prob.blocks[b][1]] = v[prob.blocks[b][1]]
        d /= np.linalg.norm(d)
        out.append(_Fixed(b, d, math.sqrt(float(w[-1])), "", v))


def _reason(prob: _Problem, fx: _Fixed) -> Undetermined:
    """The report of a direction the rule fixed: words, mount axis, physical SE."""
    b, d, se_units = fx.block, fx.direction, fx.se_units
    key, idx = prob.blocks[b]
    others: tuple[str, ...] = ()
    if fx.weak is not None:
        others = tuple(k for bb, (k, ix) in enumerate(prob.blocks)
                       if bb != b and float(np.sum(fx.weak[ix] ** 2)) >= 0.1)
    also = (f"; the data determine it only together with {', '.join(others)}, which take "
            "its part" if others else "")
    ni = len(prob.imu_names)
    if b < ni:  # a mount axis
        axis = d[idx] / np.linalg.norm(d[idx])
        se = se_units * prob.settings.mount_scale_deg
        txt = (f"the rotation of the mount about the IMU axis ({axis[0]:+.2f}, {axis[1]:+.2f}, "
               f"{axis[2]:+.2f}) would have a standard error of {se:.2g}° > "
               f"{prob.settings.mount_scale_deg:g}°: that axis hardly changes its angle to the "
               "vertical over the data, and a tilt sensor cannot see a rotation about the "
               "vertical" + also)
        return Undetermined(key, txt, (float(axis[0]), float(axis[1]), float(axis[2])), se,
                            others)
    if b < ni + prob.m:
        j = b - ni
        se = se_units * prob.c_scale
        txt = (f"its compliance would have a standard error of {se:.3g} rad/(N·m), more than "
               f"{prob.c_scale:.3g} (the compliance that bends the most loaded joint by "
               f"{prob.settings.bend_scale_deg:g}°): at its own largest torque "
               f"({prob.gmax[j]:.3g} N·m) its bend would be known to ±"
               f"{se * prob.gmax[j] / _DEG:.2g}° only; its torque is too small or varies too "
               "little over the data to tell its bend from a mount or another joint's" + also)
        return Undetermined(key, txt, None, se, others)
    if b >= 2 * ni + prob.m:
        se = se_units * prob.settings.backlash_scale_deg * _DEG
        txt = (f"its play would have a standard error of {math.degrees(se):.2g}° > "
               f"{prob.settings.backlash_scale_deg:g}°: the sensors downstream of it see too "
               "little of its reversals to tell its play from their noise" + also)
        return Undetermined(key, txt, None, se, others)
    i = b - ni - prob.m
    se = se_units * prob.settings.time_offset_scale_s
    rates = [np.linalg.norm(io.rate, axis=1) for rd in prob.recs for io in rd.imus
             if io.index == i]
    rms = math.degrees(float(np.sqrt(np.mean(np.concatenate(rates) ** 2)))) if rates else 0.0
    txt = (f"the time offset would have a standard error of {se * 1e3:.3g} ms > "
           f"{prob.settings.time_offset_scale_s * 1e3:g} ms: the IMU hardly moves "
           f"(RMS rate {rms:.2g}°/s)" + also)
    return Undetermined(key, txt, None, se, others)


# ====================================================================== public functions
def calibrate(robot: RobotModel, recordings: Sequence[Recording] | Recording,
              settings: CalibrationSettings | None = None) -> CalibrationResult:
    """Fit IMU mounts, joint compliances and IMU time offsets, then the sensors' noise.

    Parameters
    ----------
    robot : the model (``robot.joints`` the state; ``robot.base_frame`` the markers' frame)
    recordings : one or more :class:`Recording` of the same robot; they share the parameters
        (an IMU or marker is identified by its name)
    settings : what to fit and the rules (:class:`CalibrationSettings`)

    Returns
    -------
    CalibrationResult

    Raises
    ------
    ValueError
        Bad shapes, non-finite encoder angles, unknown frames, inconsistent recordings (the
        message names the parameter).
    """
    settings = settings or CalibrationSettings()
    recs = [recordings] if isinstance(recordings, Recording) else list(recordings)
    prob = _Problem(robot, recs, settings)
    P = prob.n_par
    # Groups switched off are fixed like structurally undetermined ones (not reported).
    off: list[FloatArray] = []
    for flag, idx in ((settings.fit_mounts, np.arange(3 * len(prob.imu_names))),
                      (settings.fit_compliance, prob.ix_c),
                      (settings.fit_time_offsets, prob.ix_tau),
                      (settings.fit_backlash, prob.ix_b)):
        if not flag:
            for k in idx:
                e = np.zeros(P)
                e[k] = 1.0
                off.append(e)
    off_set = {int(np.argmax(e)) for e in off}
    structural = [s for s in prob.structural() if int(np.argmax(s.direction)) not in off_set]

    noise = prob.prior_noise()
    ev0 = prob.evaluate(prob.x0, jacobian=False)
    before = _tilt_and_marker(prob, ev0)

    nfev = njev = 0
    success = True
    messages: list[str] = []

    def run_fit(B: FloatArray, start: FloatArray) -> FloatArray:
        nonlocal nfev, njev, success
        fit = _solve(prob, noise, B, start)
        nfev, njev = nfev + fit.nfev, njev + fit.njev
        success = success and fit.status > 0
        messages.append(fit.message)
        prob.set_valid(fit.x)
        return fit.x

    # 1. The full model (only the structural rule): a fit weighted by the priors' noise, then
    #    noise_iterations times the noise from its residuals and a refit. Its residuals give
    #    the noise that weights the data and scales the standard errors; fixing a parameter
    #    later does not feed its misfit back into the noise (which would fix more, and more).
    B_full = _basis(P, off + [e.direction for e in structural])
    x_full = run_fit(B_full, prob.x0)
    for _ in range(settings.noise_iterations):
        noise, _ = prob.estimate_noise(prob.evaluate(x_full, jacobian=False))
        x_full = run_fit(B_full, x_full)
    noise, _ = prob.estimate_noise(prob.evaluate(x_full, jacobian=False))
    # 2. The undetermined rule on the full model's information (jackknife-inflated), and the
    #    fit of what remains, from the full model's solution with the fixed directions at
    #    their priors.
    fixed = _determine(prob, _system(prob, noise, x_full), off, structural)
    B = _basis(P, off + [e.direction for e in fixed])
    x = run_fit(B, x_full) if len(fixed) > len(structural) else x_full
    cov = _covariance(_system(prob, noise, x), B) * np.outer(prob.scale, prob.scale)
    # 3. The noise to configure: from the residuals at the final parameters.
    ev = prob.evaluate(x, jacobian=False)
    _, info = prob.estimate_noise(ev)
    after = _tilt_and_marker(prob, ev)
    r, _, C = prob.stack(ev, noise, jacobian=False)
    cost = float(0.5 * np.sum(_ScaledLoss(settings.loss, C)(r * r)[0]))
    return _result(prob, x, cov, fixed, noise, info, before, after, njev, nfev, cost, success,
                   messages[-1])


def _tilt_and_marker(prob: _Problem, ev: _Eval) -> dict[str, Any]:
    """Per-sensor residual magnitudes: IMU tilt (deg) per recording on the ticks (NaN where
    missing), marker position error norm (mm), pooled."""
    tilt: dict[str, list[tuple[int, FloatArray]]] = {n: [] for n in prob.imu_names}
    mk: dict[str, list[FloatArray]] = {n: [] for n in prob.marker_names}
    for r, (rd, blocks) in enumerate(zip(prob.recs, ev.imu, strict=True)):
        for io, (v, _, _) in zip(rd.imus, blocks, strict=True):
            full = np.full(len(rd.t), np.nan)
            full[io.valid] = np.degrees(np.arctan2(np.linalg.norm(v[:, :2], axis=1), v[:, 2]))
            tilt[prob.imu_names[io.index]].append((r, full))
    for rd, mblocks in zip(prob.recs, ev.marker, strict=True):
        for mo, (e, _, _, _) in zip(rd.markers, mblocks, strict=True):
            mk[prob.marker_names[mo.index]].append(1e3 * np.linalg.norm(e, axis=1))
    return {"tilt": tilt, "marker": mk}


def _rms_p95(x: FloatArray) -> tuple[float, float]:
    x = x[np.isfinite(x)]
    if x.size == 0:
        return math.nan, math.nan
    return float(np.sqrt(np.mean(x * x))), float(np.percentile(x, 95))


def _result(prob: _Problem, x: FloatArray, cov: FloatArray,
            fixed: list[_Fixed], noise: _NoiseSet,
            info: dict[str, Any], before: dict[str, Any], after: dict[str, Any], njev: int,
            nfev: int, cost: float, success: bool, message: str) -> CalibrationResult:
    und: list[Undetermined] = []
    whole: set[str] = set()
    for fx in fixed:
        u = Undetermined(prob.blocks[fx.block][0], fx.reason) if fx.reason else \
            _reason(prob, fx)
        und.append(u)
        if u.direction is None:
            whole.add(u.parameter)
    se_all = np.sqrt(np.maximum(np.diag(cov), 0.0))
    mount: dict[str, FloatArray] = {}
    mount_se: dict[str, FloatArray] = {}
    tau: dict[str, float] = {}
    tau_se: dict[str, float] = {}
    for i, n in enumerate(prob.imu_names):
        q = quat.mul(prob.mount0[i], _exp_quat(x[prob.sl_mount[i]]))
        mount[n] = np.asarray(quat.canonical(q / np.linalg.norm(q)))
        mount_se[n] = np.degrees(se_all[prob.sl_mount[i]])
        tau[n] = float(x[prob.ix_tau[i]])
        k = f"imu.{n}.time_offset"
        tau_se[n] = math.nan if k in whole else float(se_all[prob.ix_tau[i]])

    def per_joint(key: str, ix: NDArray[np.int64]) -> tuple[dict[str, float], dict[str, float]]:
        # each joint's value and standard error (NaN where wholly undetermined)
        vals = {name: float(x[ix[j]]) for j, name in enumerate(prob.joints)}
        ses = {name: math.nan if f"{key}.{name}" in whole else float(se_all[ix[j]])
               for j, name in enumerate(prob.joints)}
        return vals, ses

    comp, comp_se = per_joint("robot.compliance", prob.ix_c)
    back, back_se = per_joint("robot.backlash", prob.ix_b)
    stats: dict[str, SensorStatistics] = {}
    series: dict[str, tuple[TiltSeries, ...]] = {}
    for n in prob.imu_names:
        b_all = np.concatenate([s for _, s in before["tilt"][n]]) if before["tilt"][n] else \
            np.zeros(0)
        a_all = np.concatenate([s for _, s in after["tilt"][n]]) if after["tilt"][n] else \
            np.zeros(0)
        br, bp = _rms_p95(b_all)
        ar, ap = _rms_p95(a_all)
        stats[f"imu.{n}"] = SensorStatistics("imu", int(np.isfinite(a_all).sum()), br, bp, ar,
                                             ap)
        series[n] = tuple(
            TiltSeries(r, prob.recs[r].stamp_ns, sb, sa)
            for (r, sb), (_, sa) in zip(before["tilt"][n], after["tilt"][n], strict=True))
    for n in prob.marker_names:
        b_all = np.concatenate(before["marker"][n]) if before["marker"][n] else np.zeros(0)
        a_all = np.concatenate(after["marker"][n]) if after["marker"][n] else np.zeros(0)
        br, bp = _rms_p95(b_all)
        ar, ap = _rms_p95(a_all)
        stats[f"marker.{n}"] = SensorStatistics("marker", int(a_all.size), br, bp, ar, ap)
    bingham = {n: np.asarray(info["bingham"].get(n, prob.lam0[i]), dtype=float)
               for i, n in enumerate(prob.imu_names)}
    sig = {n: math.degrees(float(info["sigma"].get(n, noise.imu[i].sigma)))
           for i, n in enumerate(prob.imu_names)}
    slow = {n: math.degrees(float(info["slow"].get(n, math.nan))) for n in prob.imu_names}
    mcov = {n: np.asarray(info["cov"].get(n, prob.cov0[k])) for k, n in
            enumerate(prob.marker_names)}
    mrot = {n: np.asarray(c) for n, c in info["cov_rot"].items()}
    bias: dict[str, FloatArray] = {}
    bias_se: dict[str, FloatArray] = {}
    if len(prob.ix_bias):
        for i, n in enumerate(prob.imu_names):
            ix = prob.ix_bias[3 * i : 3 * i + 3]
            bias[n] = np.asarray(x[ix], dtype=float)
            bias_se[n] = np.asarray(se_all[ix], dtype=float)
    return CalibrationResult(
        joints=prob.joints, mount=mount, mount_se_deg=mount_se, time_offset_s=tau,
        time_offset_se_s=tau_se, compliance=comp, compliance_se=comp_se, backlash=back,
        backlash_se=back_se, bingham=bingham,
        tilt_sigma_deg=sig, tilt_slow_deg=slow, marker_covariance=mcov,
        marker_rotation_covariance=mrot,
        autocorrelation_ticks=dict(info["kappa"]), accel_bias_g=bias, accel_bias_se_g=bias_se,
        undetermined=tuple(und), statistics=stats,
        tilt_series=series, parameter_names=prob.par_names, covariance=cov, iterations=njev,
        evaluations=nfev, cost=cost, success=success, message=message)


def imu_residual_statistics(robot: RobotModel, recordings: Sequence[Recording] | Recording,
                            parameters: Parameters | None = None, *, alpha: float = 1e-3,
                            min_angle_deg: float = 1.0,
                            settings: CalibrationSettings | None = None
                            ) -> dict[str, ImuResidualStatistics]:
    """Per-IMU tilt residuals at a parameter set, and the mis-mount test (module doc).

    Parameters
    ----------
    robot, recordings : as for :func:`calibrate`
    parameters : mounts, time offsets and compliances to evaluate (missing: the data's priors,
        compliance 0)
    alpha : false-alarm probability of the χ² test per IMU (if the noise model holds)
    min_angle_deg : a correction smaller than this never flags an IMU
    settings : the undetermined rule's scales, gaps and margins (fit options are ignored)

    Returns
    -------
    IMU name → :class:`ImuResidualStatistics`
    """
    if not (0.0 < alpha < 1.0):
        raise ValueError(f"alpha: must be in (0, 1), got {alpha!r}")
    if not (math.isfinite(min_angle_deg) and min_angle_deg >= 0):
        raise ValueError(f"min_angle_deg: must be a finite number >= 0, got {min_angle_deg!r}")
    settings = settings or CalibrationSettings()
    recs = [recordings] if isinstance(recordings, Recording) else list(recordings)
    prob = _Problem(robot, recs, settings, overrides=parameters)
    P = prob.n_par
    x0 = prob.x0
    # Free: every IMU's mount and the compliances (nuisance); the time offsets stay as given.
    off = []
    for k in prob.ix_tau:
        e = np.zeros(P)
        e[k] = 1.0
        off.append(e)
    ev = prob.evaluate(x0, jacobian=False)
    fixed = prob.structural()
    # The fit of the mounts with the nuisances, from the given parameters: weighted by the
    # priors' noise, then by the noise of its residuals; the undetermined rule; a last fit.
    # (A single linearised step from a set without the deflection, 5° bends away, leaves
    # half-degree corrections on correctly mounted IMUs: measured on the Panda.)
    x = _solve(prob, prob.prior_noise(), _basis(P, off + [e.direction for e in fixed]), x0).x
    prob.set_valid(x)
    noise, _ = prob.estimate_noise(prob.evaluate(x, jacobian=False))
    x = _solve(prob, noise, _basis(P, off + [e.direction for e in fixed]), x).x
    prob.set_valid(x)
    noise, _ = prob.estimate_noise(prob.evaluate(x, jacobian=False))
    n_struct = len(fixed)
    fixed = _determine(prob, _system(prob, noise, x), off, fixed)
    B = _basis(P, off + [e.direction for e in fixed])
    if len(fixed) > n_struct:
        x = _solve(prob, noise, B, x).x
        prob.set_valid(x)
    cov_units = _covariance(_system(prob, noise, x), B)
    dx = x - x0
    prob.set_valid(x0)
    stats_ev = _tilt_and_marker(prob, ev)
    cov = cov_units * np.outer(prob.scale, prob.scale)
    out: dict[str, ImuResidualStatistics] = {}
    for i, n in enumerate(prob.imu_names):
        sl = prob.sl_mount[i]
        d = dx[sl]
        C = cov[sl, sl]
        w, V = np.linalg.eigh(C)
        keep = w > 1e-12 * max(float(w.max()), 1e-300)
        # the determined axes: the covariance's non-zero eigen-directions
        dof = int(keep.sum())
        if dof:
            proj = V[:, keep].T @ d
            T2 = float(np.sum(proj**2 / w[keep]))
            thr = float(chdtri(dof, alpha))
            pv = float(chdtrc(dof, T2))
        else:
            T2, thr, pv = 0.0, math.inf, 1.0
        se = np.sqrt(np.maximum(np.diag(C), 0.0))
        se = np.where(se > 0, np.degrees(se), math.nan)
        tilt = np.concatenate([s for _, s in stats_ev["tilt"][n]]) if stats_ev["tilt"][n] \
            else np.zeros(0)
        rms, p95 = _rms_p95(tilt)
        angle = math.degrees(float(np.linalg.norm(d)))
        out[n] = ImuResidualStatistics(
            count=int(np.isfinite(tilt).sum()), tilt_rms_deg=rms, tilt_p95_deg=p95,
            tilt_sigma_deg=math.degrees(noise.imu[i].sigma),
            autocorrelation_ticks=noise.imu[i].kappa, correction_deg=np.degrees(d),
            correction_angle_deg=angle, correction_se_deg=se, statistic=T2, dof=dof,
            threshold=thr, p_value=pv, mis_mounted=bool(T2 > thr and angle > min_angle_deg))
    return out
