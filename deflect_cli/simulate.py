"""Synthetic recordings of a gravity-bent robot: the paper's simulation study (Sec. IV-B).

Role: the numerical core of ``deflect simulate``. Given a :class:`~deflect_cli.kinematics.
RobotModel`, it builds a smooth quasi-static reference trajectory θref(t) through postures with
holds, bends it with the paper's model (Sec. IV-B) and synthesises the sensors the particle
filter fuses: joint encoders (which see θref), raw IMUs and pose markers (which see the bent
posture θeff), plus the ground truth and the true values of every hidden parameter
(:attr:`Simulation.truth_parameters`). It returns :class:`~deflect_cli.series.OutStream`
objects and does not write anything; the pipeline hands them to
:func:`~deflect_cli.io.writer.write_recording`.

The model
---------
Bending (paper Sec. IV-B), g the generalised gravity torque of the URDF (Pinocchio's RNEA at
rest, N·m) and c_j = k the compliance of every state joint (rad/(N·m))::

    θeff = θref + c ⊙ g(θref)

k is ``gain`` when given; otherwise it is chosen so that the largest bend over the trajectory,
max_{t,j} |k·g_j(θref(t))|, equals ``max_bend_deg`` (5° by default): the paper's k = 0.033 suits
its small sample arm (5.45° at arm4's shoulder) but bends a UR5's shoulder by over 100°.
Sign: the paper's formula taken literally with Pinocchio's g (the torque that *holds* the arm),
so a positive k puts θeff on the side of θref opposite to where gravity pulls; a physically
drooping arm is k < 0. The chosen k is positive, as in the paper.

IMU (raw gyro ω̃ and accelerometer ã, in the IMU's own axes), for an IMU configured on URDF
frame F but mounted rotated by R_m (its orientation is q_F ⊙ q_m)::

    ω̃_k = R_mᵀ ω̄_F,k + b_ω + x_k + n_ω          n_ω ~ N(0, (N_ω √f)²)
    ã_k = R_mᵀ f̄_F,k + b_a + n_a                n_a ~ N(0, (N_a √f)²)
    x_k = φ_k x_{k-1} + σ_x √(1 − φ_k²) w_k,      φ_k = exp(−Δt_k / T_c)

with ω̄_F,k the body rate of F and f̄_F,k its specific force averaged over the interval since
the previous sample (a sensor integrates between samples; the instantaneous rate would lead
the attitude by half a sample), f the IMU rate, N_ω, N_a the noise
densities, b_ω, b_a the turn-on biases (constant per run) and x a first-order Gauss–Markov
bias wander (steady-state σ_x, correlation time T_c) that reproduces the datasheet's bias
instability. Defaults: a Bosch BMI088 (figures and conversions at ``SimulateSettings``).
Header stamps are on the IMU's clock: ``stamp = t − Δ`` for a sample taken at reference time t,
so that ``t = stamp + Δ`` and Δ (``imu_time_offset_s``) is the value to configure as the IMU's
time offset to undo it.

Conventions
-----------
* Time: integer nanoseconds in the streams; inside the simulation ``t`` is seconds since
  ``settings.start_ns`` on the reference (encoder) clock, computed from each sample's integer
  stamp so that the value written and the value simulated are the same instant.
* Angles in radians, state order = ``robot.joints``. Trajectories are kept *unwrapped*
  (continuous through ±π); joint-state and truth positions are wrapped to [-π, π) on output.
* Quaternions xyzw; marker poses in the robot's base frame (``robot.base_frame`` or the root).
* The model's root is fixed in the world, z up; gravity ``g_world = (0, 0, -9.81)``. Datasheet
  µg and mg are of standard gravity, 9.80665 m/s².
* IMU gyro = body angular velocity of the IMU frame in its own axes, averaged over each
  sample interval: the rotation vector of the interval's rotation over its length; accelerometer =
  specific force ``R_world_imuᵀ (a_world − g_world)`` (reads +9.81 up at rest), the mean of
  its values at the interval's ends.
* Derivatives of θeff are analytic: min-jerk θref has closed-form rates; the gravity Jacobian
  ∂g/∂θ comes from ``pin.computeGeneralizedGravityDerivatives``; only its time derivative along
  the motion (the curvature term of θ̈eff) uses a central difference of that Jacobian with a step
  of 1e-4 rad along θ̇ (error ~1e-8 relative, far below the sensor noise).
* Randomness: each stream draws from its own generators seeded by ``(seed, crc32(purpose +
  topic))``, so adding a marker or an IMU does not change the noise of the other streams; an
  IMU's clock (stamps, record times), its noise and its mounting draw from separate
  generators, and every draw is made whatever its standard deviation, so changing one noise
  level or the mounting leaves the other draws as they were.
"""

from __future__ import annotations

import csv
import math
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from deflect_cli.angles import wrap
from deflect_cli.errors import ConfigError
from deflect_cli.kinematics import RobotModel
from deflect_cli.quat import canonical, mul
from deflect_cli.series import ImuSeries, JointStateSeries, OutStream, PoseSeries

__all__ = [
    "BEND_WARN_DEG",
    "GRAVITY",
    "GROUND_TRUTH_JOINTS_TOPIC",
    "SimImu",
    "SimMarker",
    "SimulateSettings",
    "Simulation",
    "Trajectory",
    "default_waypoints",
    "effective_motion",
    "gravity_envelope",
    "reference_trajectory",
    "simulate",
    "waypoints_from_csv",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

GRAVITY = 9.81
G_WORLD = np.array([0.0, 0.0, -GRAVITY])
GROUND_TRUTH_JOINTS_TOPIC = "/ground_truth/joint_states"
BEND_WARN_DEG = 15.0  # a larger simulated bend is no longer a "small deflection": warn
_NS = 1_000_000_000
_CURVATURE_STEP_RAD = 1e-4  # step along θ̇ for the d(∂g/∂θ)/dt central difference
_ENVELOPE_STEP_S = 0.01  # grid of the gravity envelope (plus every segment start)
_G0 = 9.80665  # standard gravity: the g of datasheet µg and mg
_DEG = math.pi / 180.0
# The Allan deviation of a first-order Gauss–Markov process of std σ and correlation time T,
#   σ_A²(τ) = (2σ²T/τ)·[1 − (T/2τ)(3 − 4e^(−τ/T) + e^(−2τ/T))],
# peaks at τ ≈ 1.893·T with σ_A = 0.6174·σ (numerical maximum of the formula).
_GM_ALLAN_PEAK = 0.6174


@dataclass(frozen=True)
class SimImu:
    """A simulated raw IMU: ``name`` (for reports), ``topic`` and the URDF ``frame`` it sits at."""

    name: str
    topic: str
    frame: str


@dataclass(frozen=True)
class SimMarker:
    """A simulated pose marker (motion capture / fiducial) on URDF ``frame``."""

    name: str
    topic: str
    frame: str


@dataclass(frozen=True)
class SimulateSettings:
    """Knobs of the simulation (units in the names).

    ``gain`` (k, rad/(N·m)) given explicitly wins; None chooses it so that the largest bend
    over the trajectory is ``max_bend_deg`` (see the module docstring).

    ``move_min_s`` and ``move_rate_rad_s`` shape the moves between waypoints: each move lasts
    ``max(move_min_s, 1.875·max|Δθ| / move_rate_rad_s)`` so that the min-jerk peak joint rate
    (1.875·Δθ/T) never exceeds ``move_rate_rad_s``: quasi-static, as in the paper.

    IMU error model: the defaults are a Bosch Sensortec BMI088, "BMI088: Data Sheet",
    BST-BMI088-DS000-19, rev. 1.9 (bst-bmi088-ds001.pdf), in its units, so that another part's
    datasheet figures can be typed in as they are printed:

    * ``gyro_noise_density_dps_rthz`` = 0.014 °/s/√Hz, Table 5 "output noise" (rate noise
      density, typ.) → 0.014·π/180 = 2.443e-4 rad/s/√Hz (angle random walk 0.014·60 =
      0.84 °/√h). Per sample at f Hz the white noise has σ = 2.443e-4·√f rad/s (100 Hz:
      2.44e-3, 200 Hz: 3.46e-3): the discrete equivalent of continuous white noise of that
      intensity, as in IEEE Std 952 and Kalibr. (Reading the density as one-sided and
      band-limited to f/2 would give √(f/2), 29 % less; we take the larger.)
    * ``gyro_bias_instability_dph`` = 2 °/h: not in the data sheet; Bosch's product flyer gives
      "bias stability < 2 °/h" (typ.) → 2/3600·π/180 = 9.70e-6 rad/s. Modelled as a
      first-order Gauss–Markov wander x(t) whose Allan-deviation peak (0.6174·σ_x) equals it:
      σ_x = 9.70e-6/0.6174 = 1.57e-5 rad/s. Gauss–Markov rather than a random walk because bias
      instability is a bounded wander (the flat floor of the Allan deviation); a random walk
      has no floor and grows as √t without limit (that is rate random walk, a different term
      that datasheets do not give). Over times ≪ T_c it grows like a random walk of
      σ_x·√(2/T_c) rad/s/√s.
    * ``gyro_bias_correlation_s`` = 500 s (T_c): the data sheet gives no averaging time. With
      0.014 °/s/√Hz of white noise the Allan deviation only falls below 2 °/h beyond τ = (0.014·
      3600/2)² ≈ 640 s, so a floor of about that height sits near τ ≈ 1000 s; 500 s puts the
      Gauss–Markov peak (1.89·T_c) there. An assumption, not a datasheet figure.
    * ``gyro_bias_initial_dps`` = 0.1 °/s (std per axis of the turn-on bias): Table 5 gives a
      zero-rate offset of ±1 °/s typ. (offset cancellation off), which the usual start-up
      calibration (averaging the gyro at rest) removes; what remains is the offset's
      temperature drift, ±0.015 °/s/K (Table 5), over the ~7 K a link warms by in operation:
      0.015·7 ≈ 0.1 °/s = 1.75e-3 rad/s, a 6-axis yaw drift of up to 6 °/min (its vertical
      part).
    * ``accel_noise_density_ug_rthz`` = 175 µg/√Hz: Bosch's product page (typ.); Table 4 gives
      160 µg/√Hz (x, y) and 190 µg/√Hz (z) at ±3 g in normal mode → 175e-6·9.80665 =
      1.716e-3 m/s²/√Hz; per sample σ = 1.716e-3·√f m/s² (100 Hz: 0.0172, 200 Hz: 0.0243).
    * ``accel_bias_initial_mg`` = 1.5 mg (std per axis, constant per run): Table 4 gives a
      zero-g offset of 20 mg typ., which a six-position calibration removes; the offset's
      temperature drift, < 0.2 mg/K (Table 4), over the same ~7 K leaves 1.4 mg ≈ 1.5 mg =
      0.0147 m/s² (a tilt error of 0.09°).

    ``imu_mount_error_deg``: every IMU is mounted rotated from its configured frame by this
    angle about a random axis (drawn per IMU). ``imu_time_offset_s``: the IMUs' header stamps
    are on a clock behind the reference clock by this much (t_reference = stamp + offset; may
    be negative).
    """

    duration_s: float = 40.0
    gain: float | None = None  # k in θeff = θref + k·g(θref); None: from max_bend_deg
    max_bend_deg: float = 5.0  # largest |θeff − θref| over the trajectory when gain is None
    # per-joint compliance c_j = k·f_j, f_j log-normal with this σ (0: the same k everywhere)
    compliance_spread: float = 0.3
    backlash_deg: float = 0.05  # each joint's play: ±this, following the direction of motion
    joint_rate_hz: float = 50.0
    imu_rate_hz: float = 200.0
    marker_rate_hz: float = 30.0
    encoder_noise_rad: float = 0.0005
    gyro_noise_density_dps_rthz: float = 0.014  # BMI088, see above
    gyro_bias_instability_dph: float = 2.0
    gyro_bias_correlation_s: float = 500.0
    gyro_bias_initial_dps: float = 0.1
    accel_noise_density_ug_rthz: float = 175.0
    accel_bias_initial_mg: float = 1.5
    imu_mount_error_deg: float = 0.0
    imu_time_offset_s: float = 0.0
    marker_position_noise: float = 0.002  # m
    marker_rotation_noise: float = 0.005  # rad
    marker_dropout_rate_hz: float = 0.1  # Poisson rate of dropout bursts
    marker_dropout_s: float = 0.5  # length of each burst
    latency_s: float = 0.004  # record time = true sample time + latency + |jitter|
    latency_jitter_s: float = 0.001
    hold_s: float = 3.0  # hold at each waypoint
    waypoints: tuple[tuple[float, ...], ...] | None = None  # θref postures (rad); None = default
    start_ns: int = 1_700_000_000_000_000_000
    move_min_s: float = 2.0
    move_rate_rad_s: float = 0.8


@dataclass
class Simulation:
    """What :func:`simulate` produced.

    streams : every stream to write (reference joints, IMUs, markers, ground truth)
    truth_theta : θeff (wrapped) at the joint-state stamps
    reference : θref (noiseless, wrapped) at the same stamps
    trajectory : the reference trajectory (unwrapped), to evaluate θref at any time
    gain : the k used (given, or chosen from ``max_bend_deg``)
    largest_bend_deg : per state joint, max over the trajectory of |θeff − θref| (degrees); a
        value above :data:`BEND_WARN_DEG` deserves a warning
    truth_parameters : the true values of the hidden parameters, JSON-serialisable::

            {"model": ..., "gain": k, "gain_from": "gain" | "max_bend_deg",
             "compliance": {joint: c_j}, "largest_bend_deg": {joint: deg},
             "imus": {name: {"topic", "frame", "mount_quat_xyzw": [x, y, z, w],
                             "mount_error_deg", "time_offset_s",
                             "gyro_bias_initial_rad_s": [3], "accel_bias_m_s2": [3]}}}

        ``mount_quat_xyzw`` is q_m (the IMU's orientation is q_frame ⊙ q_m);
        ``time_offset_s`` the value that puts the IMU's stamps on the reference clock
        (t = stamp + offset); the biases are in the IMU's axes, the gyro's at its first sample.
    """

    streams: list[OutStream]
    truth_theta: JointStateSeries
    reference: JointStateSeries
    trajectory: Trajectory | None = field(default=None, repr=False)
    gain: float = 0.0
    largest_bend_deg: dict[str, float] = field(default_factory=dict)
    truth_parameters: dict[str, Any] = field(default_factory=dict, repr=False)


# ----------------------------------------------------------------------------- trajectory
def _min_jerk(tau: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Min-jerk blend s(τ) and its derivatives in τ; s, s', s'' vanish/are 0 or 1 at both ends."""
    t2 = tau * tau
    t3 = t2 * tau
    s = t3 * (10.0 - 15.0 * tau + 6.0 * t2)
    ds = 30.0 * t2 * (1.0 - 2.0 * tau + t2)
    dds = 60.0 * tau * (1.0 - 3.0 * tau + 2.0 * t2)
    return s, ds, dds


@dataclass(frozen=True)
class Trajectory:
    """Piecewise min-jerk θref(t): holds and moves, repeated to cover the duration.

    start_s : (S,) segment start times (s since ``start_ns``), ascending
    duration_s : (S,) segment lengths (> 0)
    origin : (S, m) unwrapped posture at the start of each segment
    delta : (S, m) change over the segment (zero for holds)
    """

    start_s: FloatArray
    duration_s: FloatArray
    origin: FloatArray
    delta: FloatArray

    @property
    def end_s(self) -> float:
        return float(self.start_s[-1] + self.duration_s[-1])

    def evaluate(self, t: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """θref, θ̇ref, θ̈ref (each (T, m), unwrapped) at times ``t (T,)`` in seconds.

        Before the first segment the trajectory sits at its first posture, after the last at
        its final posture.
        """
        t = np.atleast_1d(np.asarray(t, dtype=float))
        k = np.clip(np.searchsorted(self.start_s, t, side="right") - 1, 0, len(self.start_s) - 1)
        T = self.duration_s[k]
        tau = np.clip((t - self.start_s[k]) / T, 0.0, 1.0)
        s, ds, dds = _min_jerk(tau)
        d = self.delta[k]
        theta = self.origin[k] + s[:, None] * d
        dtheta = (ds / T)[:, None] * d
        ddtheta = (dds / (T * T))[:, None] * d
        return theta, dtheta, ddtheta


def _continuous_mask(robot: RobotModel) -> NDArray[np.bool_]:
    """True for state joints that are continuous (Pinocchio's (cos, sin) joints, nq = 2)."""
    model = robot.model
    return np.array([model.joints[model.getJointId(n)].nq == 2 for n in robot.joints])


def reference_trajectory(robot: RobotModel, settings: SimulateSettings) -> Trajectory:
    """The reference trajectory: hold, move, hold, … cycling through the waypoints.

    Each waypoint is held ``hold_s``, then a min-jerk move (zero velocity and acceleration at
    both ends) goes to the next one; after the last waypoint the cycle closes back to the first
    and repeats until ``duration_s`` is covered. For continuous joints a move takes the shortest
    way round (so 150° → −150° crosses ±180°, +60°); revolute joints move by the plain
    difference.
    """
    wps = settings.waypoints if settings.waypoints is not None else default_waypoints(robot)
    W = np.asarray(wps, dtype=float)
    if W.ndim != 2 or W.shape[1] != robot.m or W.shape[0] == 0:
        raise ConfigError(
            f"simulate.waypoints: expected postures of {robot.m} angles "
            f"({', '.join(robot.joints)}), got shape {W.shape}"
        )
    if not np.all(np.isfinite(W)):
        raise ConfigError("simulate.waypoints: postures must be finite numbers (rad)")
    if settings.hold_s < 0 or settings.move_min_s <= 0 or settings.move_rate_rad_s <= 0:
        raise ConfigError("simulate: hold_s must be >= 0, move_min_s and move_rate_rad_s > 0")
    cont = _continuous_mask(robot)
    n = W.shape[0]
    starts: list[float] = []
    durs: list[float] = []
    origins: list[FloatArray] = []
    deltas: list[FloatArray] = []
    t = 0.0
    cur = W[0].copy()
    i = 0
    zero = np.zeros(robot.m)
    while True:
        if settings.hold_s > 0:
            starts.append(t)
            durs.append(settings.hold_s)
            origins.append(cur.copy())
            deltas.append(zero)
            t += settings.hold_s
        if t >= settings.duration_s:
            break
        nxt = W[(i + 1) % n]
        d = nxt - W[i]
        d = np.where(cont, wrap(d), d)
        big = float(np.max(np.abs(d)))
        if big > 0.0:
            T = max(settings.move_min_s, 1.875 * big / settings.move_rate_rad_s)
            starts.append(t)
            durs.append(T)
            origins.append(cur.copy())
            deltas.append(d)
            t += T
            cur = cur + d
        elif settings.hold_s == 0:  # a single posture without hold: nothing else would advance
            starts.append(t)
            durs.append(max(settings.duration_s - t, settings.move_min_s))
            origins.append(cur.copy())
            deltas.append(zero)
            break
        i = (i + 1) % n
        if t >= settings.duration_s:
            break
    return Trajectory(
        start_s=np.asarray(starts, dtype=float),
        duration_s=np.asarray(durs, dtype=float),
        origin=np.asarray(origins, dtype=float),
        delta=np.asarray(deltas, dtype=float),
    )


def default_waypoints(robot: RobotModel) -> tuple[tuple[float, ...], ...]:
    """Postures like the paper's simulated ones (Sec. IV-B): upright, tilting to horizontal, bent.

    Joints are classified at θ = 0: a joint whose axis is vertical in the world (|z| > 0.9) is a
    *yaw* joint, the others *pitch* joints (in chain order P1, P2, P3, …). With Y the first yaw
    joint (degrees)::

        Y=150             upright
        Y=150  P1=45
        Y=150  P1=85      near horizontal: the largest gravity torque
        Y=-150 P1=85      yaw crosses ±180° (continuous Y), the arm horizontal
        Y=-150 P1=60  P2=60
        Y=-150 P1=30  P2=45  P3=30
        (back to the first: Y crosses ±180° again)

    Other joints stay at 0. Revolute joints are clipped into their URDF limits. For arm4 this is
    upright → link2 at 45° → link2 at 85° → yaw through 180° → link3 bent → wrist bent.

    Returns
    -------
    tuple of postures, each (m,) radians in state order
    """
    model, data = robot.model, robot.model.createData()
    q0 = robot.q_full(np.zeros(robot.m))
    pin.computeJointJacobians(model, data, q0)
    J = np.asarray(data.J)  # world-frame Jacobian at θ = 0: its angular rows are the joint axes
    iv = robot.state_velocity_indices()
    vertical = [abs(float(J[5, v])) > 0.9 for v in iv]
    yaw = [c for c, is_v in enumerate(vertical) if is_v]
    pitch = [c for c, is_v in enumerate(vertical) if not is_v]
    rows_deg = [
        (150.0, ()),
        (150.0, (45.0,)),
        (150.0, (85.0,)),
        (-150.0, (85.0,)),
        (-150.0, (60.0, 60.0)),
        (-150.0, (30.0, 45.0, 30.0)),
    ]
    out: list[FloatArray] = []
    for y_deg, p_deg in rows_deg:
        th = np.zeros(robot.m)
        if yaw:
            th[yaw[0]] = np.radians(y_deg)
        for c, val in zip(pitch, p_deg, strict=False):
            th[c] = np.radians(val)
        out.append(th)
    W = np.asarray(out)
    cont = _continuous_mask(robot)
    for c, name in enumerate(robot.joints):
        if cont[c]:
            continue
        idx = model.joints[model.getJointId(name)].idx_q
        lo, hi = float(model.lowerPositionLimit[idx]), float(model.upperPositionLimit[idx])
        if np.isfinite(lo) and np.isfinite(hi) and hi > lo:
            W[:, c] = np.clip(W[:, c], lo, hi)
    # Drop postures made identical by a robot without yaw or with few pitch joints.
    keep = [0] + [k for k in range(1, len(W)) if not np.allclose(W[k], W[k - 1])]
    return tuple(tuple(float(v) for v in W[k]) for k in keep)


def waypoints_from_csv(
    path: str | Path, joints: Sequence[str] | None = None, unit: str = "rad"
) -> tuple[tuple[float, ...], ...]:
    """Read reference postures from a CSV file: a header row of joint names, one posture a row.

    Parameters
    ----------
    path : the CSV file. Lines starting with ``#`` and blank lines are skipped.
    joints : state order to return (``robot.joints``); the header may name the joints in any
        order and must contain each of them (extra columns are an error). None: the file's
        column order.
    unit : ``"rad"`` (default) or ``"deg"``; values are returned in radians.

    Returns
    -------
    tuple of postures, each a tuple of len(joints) radians

    Raises
    ------
    ConfigError
        Missing file, bad header, non-numeric values or a unit other than rad/deg.
    """
    path = Path(path)
    if unit not in ("rad", "deg"):
        raise ConfigError(f"{path}: waypoint unit {unit!r} unknown; use 'rad' or 'deg'")
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise ConfigError(f"{path}: cannot read waypoints: {err}") from err
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    rows = [[c.strip() for c in r] for r in csv.reader(lines)]
    if len(rows) < 2:
        raise ConfigError(f"{path}: needs a header row of joint names and at least one posture")
    header = rows[0]
    if len(set(header)) != len(header) or any(not h for h in header):
        raise ConfigError(f"{path}: header {header} has empty or repeated joint names")
    order = list(header) if joints is None else list(joints)
    missing = [j for j in order if j not in header]
    extra = [h for h in header if h not in order]
    if missing or extra:
        raise ConfigError(
            f"{path}: header must name exactly the joints {order}"
            + (f"; missing {missing}" if missing else "")
            + (f"; unknown {extra}" if extra else "")
        )
    cols = [header.index(j) for j in order]
    scale = math.pi / 180.0 if unit == "deg" else 1.0
    out: list[tuple[float, ...]] = []
    for lineno, r in enumerate(rows[1:], start=2):
        if len(r) != len(header):
            raise ConfigError(f"{path}: row {lineno} has {len(r)} values, header {len(header)}")
        try:
            vals = [float(r[c]) * scale for c in cols]
        except ValueError as err:
            raise ConfigError(f"{path}: row {lineno}: {err}") from err
        if not all(math.isfinite(v) for v in vals):
            raise ConfigError(f"{path}: row {lineno}: values must be finite")
        out.append(tuple(vals))
    return tuple(out)


# ------------------------------------------------------------------------ bent kinematics
def _gravity_and_jacobian(robot: RobotModel, theta: FloatArray) -> tuple[FloatArray, FloatArray]:
    """g(θ) (m,) and ∂g/∂θ (m, m) of the state joints (held joints fixed)."""
    model, data = robot.model, robot.data
    iv = robot.state_velocity_indices()
    q = robot.q_full(theta)
    g = np.asarray(pin.computeGeneralizedGravity(model, data, q))[iv]
    dg = np.asarray(pin.computeGeneralizedGravityDerivatives(model, data, q))[np.ix_(iv, iv)]
    return g.copy(), dg.copy()


def effective_motion(
    robot: RobotModel,
    gain: float | FloatArray,
    theta: FloatArray,
    dtheta: FloatArray,
    ddtheta: FloatArray,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """θeff = θref + k·g(θref) and its first two time derivatives (paper Sec. IV-B).

    With G = ∂g/∂θ at θref (Pinocchio's analytic gravity derivatives)::

        θ̇eff = θ̇ + k·G·θ̇
        θ̈eff = θ̈ + k·(G·θ̈ + Ġ·θ̇),   Ġ = Σ_j ∂G/∂θ_j θ̇_j

    where Ġ is a central difference of G along θ̇ with a step of 1e-4 rad.

    The formula is the paper's, taken literally with Pinocchio's g (the torque that *holds* the
    arm against gravity, e.g. negative for arm4's link2 tilted to +85°): θeff then lies on the
    side of θref opposite to where gravity pulls. A physically drooping arm would be
    ``gain < 0``; the magnitude (a few degrees, see ``max_bend_deg``) is what the paper's study
    needs, and the sign does not change what the filter has to estimate.

    Parameters
    ----------
    gain : k, or per joint (m,) the compliances c_j (then θeff = θref + c ⊙ g(θref))
    theta, dtheta, ddtheta : (T, m) θref (unwrapped), θ̇ref, θ̈ref

    Returns
    -------
    theta_eff, dtheta_eff, ddtheta_eff : (T, m), unwrapped
    """
    theta = np.atleast_2d(theta)
    dtheta = np.atleast_2d(dtheta)
    ddtheta = np.atleast_2d(ddtheta)
    te = np.empty_like(theta)
    dte = np.empty_like(theta)
    ddte = np.empty_like(theta)
    for i in range(theta.shape[0]):
        g, G = _gravity_and_jacobian(robot, theta[i])
        u = dtheta[i]
        speed = float(np.linalg.norm(u))
        if speed > 0.0:
            eps = _CURVATURE_STEP_RAD / speed
            _, Gp = _gravity_and_jacobian(robot, theta[i] + eps * u)
            _, Gm = _gravity_and_jacobian(robot, theta[i] - eps * u)
            Gdot = (Gp - Gm) / (2.0 * eps)
        else:
            Gdot = np.zeros_like(G)
        te[i] = theta[i] + gain * g
        dte[i] = u + gain * (G @ u)
        ddte[i] = ddtheta[i] + gain * (G @ ddtheta[i] + Gdot @ u)
    return te, dte, ddte


def backlash(trajectory: Trajectory, t: ArrayLike, play: FloatArray,
             blend: float = 0.2) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Each joint's play: an offset of ±``play`` (m,) rad that follows the direction of the
    joint's last move, and its first two time derivatives, each (T, m).

    A joint starts on the + side; a move of a joint to the other direction swaps the side over
    the first ``blend`` of the move (min-jerk, so the IMUs see a smooth motion); holds, and moves
    of other joints, keep it. This is deflection the gravity model cannot explain."""
    t = np.atleast_1d(np.asarray(t, dtype=float))
    S, m = trajectory.delta.shape
    side_after = np.ones((S, m))  # the side each segment ends on
    side = np.ones(m)
    for i in range(S):
        d = trajectory.delta[i]
        side = np.where(d > 0, 1.0, np.where(d < 0, -1.0, side))
        side_after[i] = side
    side_before = np.vstack([np.ones((1, m)), side_after[:-1]])
    seg = np.clip(np.searchsorted(trajectory.start_s, t, side="right") - 1, 0, S - 1)
    T = trajectory.duration_s[seg] * blend
    tau = np.clip((t - trajectory.start_s[seg]) / T, 0.0, 1.0)
    b, db, ddb = _min_jerk(tau)
    jump = side_after[seg] - side_before[seg]
    off = play * (side_before[seg] + b[:, None] * jump)
    doff = play * (db / T)[:, None] * jump
    ddoff = play * (ddb / (T * T))[:, None] * jump
    return off, doff, ddoff


def gravity_envelope(robot: RobotModel, trajectory: Trajectory, duration_s: float) -> FloatArray:
    """Largest |g_j(θref(t))| per state joint over ``t ∈ [0, duration_s]`` (N·m).

    Evaluated on a 10 ms grid plus every segment start (the holds, where the postures with the
    largest torques sit): between grid points θref moves by at most ``move_rate_rad_s``·5 ms,
    and at a smooth maximum that changes the torque only to second order.

    Returns
    -------
    (m,) ndarray, N·m
    """
    grid = np.arange(0.0, duration_s, _ENVELOPE_STEP_S)
    starts = trajectory.start_s[trajectory.start_s <= duration_s]
    t = np.unique(np.concatenate([grid, starts, [duration_s]]))
    theta, _, _ = trajectory.evaluate(t)
    return np.asarray(np.max(np.abs(robot.gravities(theta)), axis=0), dtype=float)


def _gain(settings: SimulateSettings, g_max: FloatArray) -> float:
    """k: ``settings.gain`` if given, else max_bend_deg / (largest |f_j·g_j| over the
    trajectory), ``g_max`` already scaled by the joints' compliance factors f_j."""
    if settings.gain is not None:
        if not math.isfinite(settings.gain):
            raise ConfigError(f"simulate.gain must be a finite number, got {settings.gain}")
        return float(settings.gain)
    if not (math.isfinite(settings.max_bend_deg) and settings.max_bend_deg >= 0):
        raise ConfigError(
            f"simulate.max_bend_deg must be a finite number >= 0, got {settings.max_bend_deg}"
        )
    peak = float(np.max(g_max)) if g_max.size else 0.0
    if peak <= 0.0:  # no joint carries a gravity torque: nothing bends, whatever k
        return 0.0
    # θeff − θref = k·g is linear in k: the largest bend is k·peak.
    return math.radians(settings.max_bend_deg) / peak


def _imu_readings(
    robot: RobotModel, frame: str, theta: FloatArray, dtheta: FloatArray, ddtheta: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Noiseless specific force (T, 3) and R_world_imu (T, 3, 3) of ``frame`` at each instant.

    Inputs are θeff, θ̇eff, θ̈eff (T, m). The specific force is the classical acceleration of
    the frame origin in world axes (LOCAL_WORLD_ALIGNED) minus gravity, rotated into the frame
    (the gyro comes from consecutive rotations: :func:`_imu_samples`).
    """
    model = robot.model
    data = model.createData()
    fid = model.getFrameId(frame)
    n = theta.shape[0]
    acc = np.empty((n, 3))
    rot = np.empty((n, 3, 3))
    for i in range(n):
        q = robot.q_full(theta[i])
        v = robot.velocity_full(dtheta[i])
        a = robot.velocity_full(ddtheta[i])
        pin.forwardKinematics(model, data, q, v, a)
        pin.updateFramePlacements(model, data)
        R = np.asarray(data.oMf[fid].rotation)
        a_world = pin.getFrameClassicalAcceleration(
            model, data, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        ).linear
        acc[i] = R.T @ (np.asarray(a_world) - G_WORLD)
        rot[i] = R
    return acc, rot


def _imu_samples(robot: RobotModel, frame: str,
                 bent: Callable[[FloatArray], tuple[FloatArray, FloatArray, FloatArray]],
                 t_s: FloatArray, period_s: float) -> tuple[FloatArray, FloatArray]:
    """Noiseless gyro and accelerometer samples (T, 3) of ``frame`` at the regular instants
    ``t_s``, each the mean over the interval since the previous sample (the first: over the
    ``period_s`` before it), as a sensor that integrates between samples gives them: the gyro
    the rotation vector of R(t_{k−1})ᵀ·R(t_k) over the interval (exact for the strapdown step
    q_k = q_{k−1} ⊗ exp(ω_k·Δt) that attitude filters take), the accelerometer the mean of the
    specific force at the interval's ends. The instantaneous rate at t_k would lead the attitude
    by half a sample: with it, calibrate fitted a time offset of +2.2 ms at 200 Hz and +4 ms at
    100 Hz where none was simulated."""
    from scipy.spatial.transform import Rotation

    t = np.concatenate([t_s[:1] - period_s, t_s])
    acc, rot = _imu_readings(robot, frame, *bent(t))
    step = Rotation.from_matrix(rot[:-1]).inv() * Rotation.from_matrix(rot[1:])
    return step.as_rotvec() / np.diff(t)[:, None], 0.5 * (acc[:-1] + acc[1:])


# -------------------------------------------------------------------------------- noise
def _rng(seed: int, purpose: str, topic: str) -> np.random.Generator:
    """A generator that depends only on the seed, the purpose and the topic."""
    key = zlib.crc32(f"{purpose}:{topic}".encode())
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(key,)))


def _stamps(start_ns: int, duration_s: float, rate_hz: float, rng: np.random.Generator) -> IntArray:
    """Regular header stamps at ``rate_hz`` over ``[0, duration_s)`` with a random phase.

    Each sensor runs on its own clock phase (uniform in one period) like separate devices.
    """
    if rate_hz <= 0:
        raise ConfigError(f"simulate: rates must be > 0, got {rate_hz}")
    period_ns = _NS / rate_hz
    phase = rng.uniform(0.0, period_ns)
    n = int(np.floor((duration_s * _NS - phase) / period_ns)) + 1
    rel = np.round(phase + np.arange(max(n, 0)) * period_ns).astype(np.int64)
    rel = rel[rel < round(duration_s * _NS)]
    return np.int64(start_ns) + rel


def _record_times(
    stamps: IntArray, settings: SimulateSettings, rng: np.random.Generator
) -> IntArray:
    """Record time = header stamp + latency + |jitter|, made strictly increasing per stream."""
    jitter = np.abs(rng.normal(0.0, settings.latency_jitter_s, size=stamps.shape))
    rec = stamps + np.round((settings.latency_s + jitter) * _NS).astype(np.int64)
    # Strictly increasing: a late message cannot overtake the next one on the same topic.
    idx = np.arange(rec.shape[0], dtype=np.int64)
    return np.asarray(np.maximum.accumulate(rec - idx) + idx, dtype=np.int64)


def _seconds(stamps: IntArray, start_ns: int) -> FloatArray:
    return np.asarray((stamps - np.int64(start_ns)).astype(np.float64) / _NS)


def _rotvec_quat(r: FloatArray) -> FloatArray:
    """Quaternions (T, 4) xyzw of rotation vectors (T, 3)."""
    ang = np.linalg.norm(r, axis=-1, keepdims=True)
    half = 0.5 * ang
    with np.errstate(invalid="ignore", divide="ignore"):
        k = np.where(ang > 1e-12, np.sin(half) / np.where(ang > 0, ang, 1.0), 0.5)
    return np.concatenate([k * r, np.cos(half)], axis=-1)


@dataclass(frozen=True)
class _ImuSigmas:
    """The IMU error model of the settings in SI units, per sample at the IMU rate."""

    gyro_white: float  # rad/s
    gyro_turn_on: float  # rad/s, std per axis
    gyro_wander: float  # rad/s, steady-state std σ_x of the Gauss–Markov wander
    gyro_wander_tau_s: float
    accel_white: float  # m/s²
    accel_bias: float  # m/s², std per axis

    @classmethod
    def from_settings(cls, s: SimulateSettings) -> _ImuSigmas:
        figures = {
            "gyro_noise_density_dps_rthz": s.gyro_noise_density_dps_rthz,
            "gyro_bias_instability_dph": s.gyro_bias_instability_dph,
            "gyro_bias_initial_dps": s.gyro_bias_initial_dps,
            "accel_noise_density_ug_rthz": s.accel_noise_density_ug_rthz,
            "accel_bias_initial_mg": s.accel_bias_initial_mg,
            "imu_mount_error_deg": s.imu_mount_error_deg,
        }
        for key, value in figures.items():
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"simulate.{key} must be a finite number >= 0, got {value}")
        if not s.gyro_bias_correlation_s > 0:
            raise ConfigError(
                f"simulate.gyro_bias_correlation_s must be > 0, got {s.gyro_bias_correlation_s}"
            )
        if not math.isfinite(s.imu_time_offset_s):
            raise ConfigError(
                f"simulate.imu_time_offset_s must be finite, got {s.imu_time_offset_s}"
            )
        root_rate = math.sqrt(s.imu_rate_hz) if s.imu_rate_hz > 0 else 0.0
        turn_on = s.gyro_bias_initial_dps * _DEG
        return cls(
            # white noise of density N sampled at f: σ = N·√f (see SimulateSettings)
            gyro_white=s.gyro_noise_density_dps_rthz * _DEG * root_rate,
            gyro_turn_on=turn_on,
            # bias instability B = the Allan-deviation peak of the wander, 0.6174·σ_x
            gyro_wander=s.gyro_bias_instability_dph * _DEG / 3600.0 / _GM_ALLAN_PEAK,
            gyro_wander_tau_s=s.gyro_bias_correlation_s,
            accel_white=s.accel_noise_density_ug_rthz * 1e-6 * _G0 * root_rate,
            accel_bias=s.accel_bias_initial_mg * 1e-3 * _G0,
        )


def _gauss_markov(x0: FloatArray, w: FloatArray, dt: FloatArray, sigma: float,
                  tau_s: float) -> FloatArray:
    """First-order Gauss–Markov samples ``x_k = φ_k x_{k-1} + σ √(1 − φ_k²) w_k``.

    ``φ_k = exp(−dt_k / τ)`` is the exact discretisation over each (possibly uneven) step, so
    the process stays stationary with std σ when ``x0 ~ N(0, σ²)``; ``dt[0]`` is ignored
    (``x[0] = x0``).

    Parameters
    ----------
    x0 : (d,) initial state (d independent processes, e.g. the three gyro axes)
    w : (n, d) standard normal innovations (row 0 unused)
    dt : (n,) seconds since the previous sample
    sigma : steady-state std; tau_s : correlation time (s), > 0
    """
    n = w.shape[0]
    x = np.empty_like(w)
    if n == 0:
        return x
    phi = np.exp(-dt / tau_s)
    scale = sigma * np.sqrt(-np.expm1(-2.0 * dt / tau_s))  # √(1 − φ²) without cancellation
    prev = np.asarray(x0, dtype=float)
    x[0] = prev
    for k in range(1, n):
        prev = phi[k] * prev + scale[k] * w[k]
        x[k] = prev
    return x


def _mount(rng: np.random.Generator, angle_deg: float) -> tuple[FloatArray, FloatArray]:
    """A rotation by ``angle_deg`` about a uniformly random axis: (q_m (4,) xyzw, R_m (3, 3))."""
    axis = rng.normal(0.0, 1.0, size=3)  # isotropic: its direction is uniform on the sphere
    axis /= np.linalg.norm(axis)
    rv = axis * math.radians(angle_deg)
    return _rotvec_quat(rv[None, :])[0], np.asarray(pin.exp3(rv), dtype=float)


def _dropout_mask(
    t: FloatArray, settings: SimulateSettings, rng: np.random.Generator
) -> NDArray[np.bool_]:
    """True where a marker sample survives: Poisson bursts of ``marker_dropout_s`` remove it."""
    n_bursts = rng.poisson(settings.marker_dropout_rate_hz * settings.duration_s)
    begins = rng.uniform(0.0, settings.duration_s, size=n_bursts)
    keep = np.ones(t.shape, dtype=bool)
    for b in begins:
        keep &= ~((t >= b) & (t < b + settings.marker_dropout_s))
    return keep


# ----------------------------------------------------------------------------- simulate
def simulate(
    robot: RobotModel,
    reference_topic: str,
    imus: Sequence[SimImu],
    markers: Sequence[SimMarker],
    settings: SimulateSettings,
    seed: int,
) -> Simulation:
    """Simulate a bent robot moving quasi-statically; return the streams to record.

    Parameters
    ----------
    robot : the model; its ``joints`` are the state joints (the JointState names)
    reference_topic : topic of the encoder ``sensor_msgs/JointState`` (θref + noise)
    imus : raw IMUs to synthesise (gyro and specific force with the error model of the
        module docstring, mounting error and clock offset; no orientation)
    markers : pose markers (PoseStamped in the base frame, noise and dropout bursts)
    settings : rates, noise levels, trajectory shape
    seed : seed of every random draw (deterministic)

    Returns
    -------
    Simulation
        ``streams`` in this order: the reference joints, the IMUs, the markers, the ground-truth
        joints (``/ground_truth/joint_states``, θeff), the ground-truth marker poses
        (``/ground_truth/<marker name>``, no noise, no dropouts); ``gain``,
        ``largest_bend_deg`` and ``truth_parameters`` (the true k, compliances, bends and each
        IMU's mounting, clock offset and turn-on biases).
    """
    if settings.duration_s <= 0:
        raise ConfigError("simulate.duration_s must be > 0")
    topics = [reference_topic, GROUND_TRUTH_JOINTS_TOPIC]
    topics += [s.topic for s in imus] + [s.topic for s in markers]
    topics += [f"/ground_truth/{mk.name}" for mk in markers]
    if len(set(topics)) != len(topics):
        raise ConfigError(f"simulate: topics must be distinct, got {topics}")
    sensors: list[SimImu | SimMarker] = [*imus, *markers]
    for sensor in sensors:
        if not robot.model.existFrame(sensor.frame):
            raise ConfigError(
                f"simulate: {sensor.name}: '{sensor.frame}' is not a frame of the robot"
            )

    traj = reference_trajectory(robot, settings)
    sigmas = _ImuSigmas.from_settings(settings)
    if not (math.isfinite(settings.compliance_spread) and settings.compliance_spread >= 0):
        raise ConfigError("simulate.compliance_spread must be a finite number >= 0")
    if not (math.isfinite(settings.backlash_deg) and settings.backlash_deg >= 0):
        raise ConfigError("simulate.backlash_deg must be a finite number >= 0")
    # per-joint compliance: c_j = k·f_j; k scales the largest bend to max_bend_deg
    factor = np.exp(settings.compliance_spread
                    * _rng(seed, "compliance", reference_topic).standard_normal(robot.m))
    g_max = gravity_envelope(robot, traj, settings.duration_s)
    k = _gain(settings, g_max * factor)
    c = k * factor
    play = np.full(robot.m, math.radians(settings.backlash_deg))
    names = robot.joints
    bends = {j: math.degrees(abs(cj) * float(g)) for j, cj, g in zip(names, c, g_max, strict=True)}
    base_id = robot.base_frame or str(robot.model.frames[1].name)

    def bent(t_s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """θeff, θ̇eff, θ̈eff (T, m) at times t_s: gravity through c, plus the play."""
        te, dte, ddte = effective_motion(robot, c, *traj.evaluate(t_s))
        off, doff, ddoff = backlash(traj, t_s, play)
        return te + off, dte + doff, ddte + ddoff

    # Encoders see θref (paper: the joint reference angles); truth is θeff at the same stamps.
    rng_js = _rng(seed, "joints", reference_topic)
    js_stamps = _stamps(settings.start_ns, settings.duration_s, settings.joint_rate_hz, rng_js)
    t_js = _seconds(js_stamps, settings.start_ns)
    th, _, _ = traj.evaluate(t_js)
    th_eff = (th + c * robot.gravities(th) + backlash(traj, t_js, play)[0]
              if len(th) else th)
    enc = th + rng_js.normal(0.0, settings.encoder_noise_rad, size=th.shape)
    reference = JointStateSeries(js_stamps, names, wrap(th))
    truth = JointStateSeries(js_stamps, names, wrap(th_eff))
    streams = [
        OutStream(
            reference_topic,
            JointStateSeries(js_stamps, names, wrap(enc)),
            record_ns=_record_times(js_stamps, settings, rng_js),
        )
    ]

    offset_ns = round(settings.imu_time_offset_s * _NS)
    imu_truth: dict[str, dict[str, Any]] = {}
    for imu in imus:
        rng = _rng(seed, "imu", imu.topic)  # the IMU's clock: sample instants, record times
        rng_noise = _rng(seed, "imu_noise", imu.topic)
        q_m, R_m = _mount(_rng(seed, "mount", imu.topic), settings.imu_mount_error_deg)
        st = _stamps(settings.start_ns, settings.duration_s, settings.imu_rate_hz, rng)
        t_s = _seconds(st, settings.start_ns)
        gyro, acc = _imu_samples(robot, imu.frame, bent, t_s, 1.0 / settings.imu_rate_hz)
        if settings.imu_mount_error_deg != 0.0:
            # The IMU's axes are the frame's rotated by R_m: v_imu = R_mᵀ v_frame (row form v·R_m).
            gyro, acc = gyro @ R_m, acc @ R_m
        n = st.shape[0]
        # Gyro bias: turn-on offset plus a Gauss–Markov wander started in its steady state
        # (the sensor has been running); its vertical part makes a 6-axis filter drift in yaw.
        turn_on = rng_noise.normal(0.0, sigmas.gyro_turn_on, size=3)
        x0 = rng_noise.normal(0.0, sigmas.gyro_wander, size=3)
        w = rng_noise.normal(0.0, 1.0, size=(n, 3))
        wander = _gauss_markov(x0, w, np.diff(t_s, prepend=t_s[:1]), sigmas.gyro_wander,
                               sigmas.gyro_wander_tau_s)
        bias = turn_on + wander
        gyro = gyro + bias + rng_noise.normal(0.0, sigmas.gyro_white, size=(n, 3))
        accel_bias = rng_noise.normal(0.0, sigmas.accel_bias, size=3)
        acc = acc + accel_bias + rng_noise.normal(0.0, sigmas.accel_white, size=(n, 3))
        # The IMU stamps on its own clock, Δ behind the reference clock: stamp = t − Δ. The
        # logger receives the message at reference time t + latency.
        streams.append(
            OutStream(
                imu.topic,
                ImuSeries(st - np.int64(offset_ns), gyro, acc, None),
                frame_id=imu.frame,
                record_ns=_record_times(st, settings, rng),
            )
        )
        imu_truth[imu.name] = {
            "topic": imu.topic,
            "frame": imu.frame,
            "mount_quat_xyzw": [float(v) for v in q_m],
            "mount_error_deg": float(settings.imu_mount_error_deg),
            "time_offset_s": offset_ns / _NS,
            "gyro_bias_initial_rad_s": [float(v) for v in turn_on + x0],  # = bias[0]
            "accel_bias_m_s2": [float(v) for v in accel_bias],
        }

    truth_markers: list[OutStream] = []
    for mk in markers:
        rng = _rng(seed, "marker", mk.topic)
        st = _stamps(settings.start_ns, settings.duration_s, settings.marker_rate_hz, rng)
        ts = _seconds(st, settings.start_ns)
        th_t = traj.evaluate(ts)[0]
        th_m = th_t + c * robot.gravities(th_t) + backlash(traj, ts, play)[0]
        poses = [robot.frame_pose(t_, mk.frame) for t_ in th_m]
        P = np.array([p for p, _ in poses]).reshape(-1, 3)
        Q = np.array([q for _, q in poses]).reshape(-1, 4)
        n = st.shape[0]
        # Noise: Gaussian position error, and a small body-frame rotation exp(r), r ~ N(0, σ²I).
        Pn = P + rng.normal(0.0, settings.marker_position_noise, size=(n, 3))
        dq = _rotvec_quat(rng.normal(0.0, settings.marker_rotation_noise, size=(n, 3)))
        Qn = canonical(mul(Q, dq))
        keep = _dropout_mask(ts, settings, rng)
        rec = _record_times(st, settings, rng)
        streams.append(
            OutStream(
                mk.topic,
                PoseSeries(st[keep], Pn[keep], Qn[keep]),
                frame_id=base_id,
                record_ns=rec[keep],
            )
        )
        gt_topic = f"/ground_truth/{mk.name}"
        truth_markers.append(
            OutStream(
                gt_topic,
                PoseSeries(st, P, Q),
                frame_id=base_id,
                record_ns=_record_times(st, settings, _rng(seed, "truth", gt_topic)),
            )
        )

    streams.append(
        OutStream(
            GROUND_TRUTH_JOINTS_TOPIC,
            truth,
            record_ns=_record_times(js_stamps, settings, _rng(seed, "truth", "joints")),
        )
    )
    streams.extend(truth_markers)
    truth_parameters: dict[str, Any] = {
        "model": "theta_eff = theta_ref + compliance * g(theta_ref) + play * side; g: the URDF's "
        "generalised gravity torque (Pinocchio), N·m; compliance in rad/(N·m); side ±1 follows "
        "the direction of each joint's last move",
        "gain": k,
        "gain_from": "gain" if settings.gain is not None else "max_bend_deg",
        "compliance": {j: float(cj) for j, cj in zip(names, c, strict=True)},
        "backlash_rad": {j: float(b) for j, b in zip(names, play, strict=True)},
        "largest_bend_deg": bends,
        "imus": imu_truth,
    }
    return Simulation(streams=streams, truth_theta=truth, reference=reference, trajectory=traj,
                      gain=k, largest_bend_deg=bends, truth_parameters=truth_parameters)
