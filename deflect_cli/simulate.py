"""Synthetic recordings of a gravity-bent robot: the paper's simulation study (sec. V-B).

Role: the numerical core of ``deflect simulate``. Given a :class:`~deflect_cli.kinematics.
RobotModel`, it builds a smooth quasi-static reference trajectory θref(t) through postures with
holds, bends it with the paper's model ``θeff = θref + k·g(θref)`` (sec. V-B-1, k = 0.033,
g the generalised gravity torque from Pinocchio) and synthesises the sensors the particle filter
fuses: joint encoders (which see θref), raw IMUs and pose markers (which see the bent posture
θeff), plus the ground truth. It returns :class:`~deflect_cli.io.writer.OutStream` objects and
does not write anything; the pipeline hands them to :func:`~deflect_cli.io.writer.
write_recording`.

Conventions
-----------
* Time: integer nanoseconds in the streams; inside the simulation ``t`` is seconds since
  ``settings.start_ns``, computed from each sample's integer header stamp so that the value
  written and the value simulated are the same instant.
* Angles in radians, state order = ``robot.joints``. Trajectories are kept *unwrapped*
  (continuous through ±π); joint-state and truth positions are wrapped to [-π, π) on output.
* Quaternions xyzw; marker poses in the robot's base frame (``robot.base_frame`` or the root).
* The model's root is fixed in the world, z up; gravity ``g_world = (0, 0, -9.81)``.
* IMU gyro = body angular velocity of the IMU frame in its own axes (Pinocchio ``LOCAL``);
  accelerometer = specific force ``R_world_imuᵀ (a_world − g_world)`` (reads +9.81 up at rest).
* Derivatives of θeff are analytic: min-jerk θref has closed-form rates; the gravity Jacobian
  ∂g/∂θ comes from ``pin.computeGeneralizedGravityDerivatives``; only its time derivative along
  the motion (the curvature term of θ̈eff) uses a central difference of that Jacobian with a step
  of 1e-4 rad along θ̇ (error ~1e-8 relative, far below the sensor noise).
* Randomness: each stream draws from its own generator seeded by ``(seed, crc32(purpose +
  topic))``, so adding a marker or an IMU does not change the noise of the other streams.
"""

from __future__ import annotations

import csv
import math
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from deflect_cli.angles import wrap
from deflect_cli.errors import ConfigError
from deflect_cli.kinematics import RobotModel
from deflect_cli.quat import canonical, mul
from deflect_cli.series import ImuSeries, JointStateSeries, OutStream, PoseSeries

__all__ = [
    "GRAVITY",
    "GROUND_TRUTH_JOINTS_TOPIC",
    "SimImu",
    "SimMarker",
    "SimulateSettings",
    "Simulation",
    "Trajectory",
    "default_waypoints",
    "effective_motion",
    "reference_trajectory",
    "simulate",
    "waypoints_from_csv",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

GRAVITY = 9.81
G_WORLD = np.array([0.0, 0.0, -GRAVITY])
GROUND_TRUTH_JOINTS_TOPIC = "/ground_truth/joint_states"
_NS = 1_000_000_000
_CURVATURE_STEP_RAD = 1e-4  # step along θ̇ for the d(∂g/∂θ)/dt central difference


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
    """Knobs of the simulation (units in the names; defaults follow the paper's setup).

    ``move_min_s`` and ``move_rate_rad_s`` shape the moves between waypoints: each move lasts
    ``max(move_min_s, 1.875·max|Δθ| / move_rate_rad_s)`` so that the min-jerk peak joint rate
    (1.875·Δθ/T) never exceeds ``move_rate_rad_s``: quasi-static, as in the paper.
    """

    duration_s: float = 40.0
    gain: float = 0.033  # k in θeff = θref + k·g(θref), paper sec. V-B-1
    joint_rate_hz: float = 50.0
    imu_rate_hz: float = 200.0
    marker_rate_hz: float = 30.0
    encoder_noise_rad: float = 0.0005
    gyro_noise: float = 0.002  # rad/s, white, per axis
    gyro_bias_walk: float = 0.0005  # rad/s/√s random walk (its vertical part drifts 6-axis yaw)
    gyro_bias_initial: float = 0.01  # rad/s, initial bias std dev per axis
    accel_noise: float = 0.02  # m/s²
    marker_position_noise: float = 0.002  # m
    marker_rotation_noise: float = 0.005  # rad
    marker_dropout_rate_hz: float = 0.1  # Poisson rate of dropout bursts
    marker_dropout_s: float = 0.5  # length of each burst
    latency_s: float = 0.004  # record time = header stamp + latency + |jitter|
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
    """

    streams: list[OutStream]
    truth_theta: JointStateSeries
    reference: JointStateSeries
    trajectory: Trajectory | None = field(default=None, repr=False)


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
    """Postures like the paper's Fig. (sim_posture): upright, tilting to horizontal, bent.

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
    gain: float,
    theta: FloatArray,
    dtheta: FloatArray,
    ddtheta: FloatArray,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """θeff = θref + k·g(θref) and its first two time derivatives (paper sec. V-B-1).

    With G = ∂g/∂θ at θref (Pinocchio's analytic gravity derivatives)::

        θ̇eff = θ̇ + k·G·θ̇
        θ̈eff = θ̈ + k·(G·θ̈ + Ġ·θ̇),   Ġ = Σ_j ∂G/∂θ_j θ̇_j

    where Ġ is a central difference of G along θ̇ with a step of 1e-4 rad.

    The formula is the paper's, taken literally with Pinocchio's g (the torque that *holds* the
    arm against gravity, e.g. negative for arm4's link2 tilted to +85°): θeff then lies on the
    side of θref opposite to where gravity pulls. A physically drooping arm would be
    ``gain < 0``; the magnitude (≈ 5° at horizontal for arm4) is what the paper's study needs.

    Parameters
    ----------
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


def _imu_readings(
    robot: RobotModel, frame: str, theta: FloatArray, dtheta: FloatArray, ddtheta: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Noiseless gyro (T, 3), specific force (T, 3) and R_world_imu (T, 3, 3) of ``frame``.

    Inputs are θeff, θ̇eff, θ̈eff (T, m). The gyro is the frame's body angular velocity (LOCAL);
    the accelerometer the classical acceleration of the frame origin in world axes
    (LOCAL_WORLD_ALIGNED) minus gravity, rotated into the frame.
    """
    model = robot.model
    data = model.createData()
    fid = model.getFrameId(frame)
    n = theta.shape[0]
    gyro = np.empty((n, 3))
    acc = np.empty((n, 3))
    rot = np.empty((n, 3, 3))
    for i in range(n):
        q = robot.q_full(theta[i])
        v = robot.velocity_full(dtheta[i])
        a = robot.velocity_full(ddtheta[i])
        pin.forwardKinematics(model, data, q, v, a)
        pin.updateFramePlacements(model, data)
        R = np.asarray(data.oMf[fid].rotation)
        w = pin.getFrameVelocity(model, data, fid, pin.ReferenceFrame.LOCAL).angular
        a_world = pin.getFrameClassicalAcceleration(
            model, data, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        ).linear
        gyro[i] = w
        acc[i] = R.T @ (np.asarray(a_world) - G_WORLD)
        rot[i] = R
    return gyro, acc, rot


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
    imus : raw IMUs to synthesise (gyro + bias + noise, specific force + noise; no orientation)
    markers : pose markers (PoseStamped in the base frame, noise and dropout bursts)
    settings : rates, noise levels, trajectory shape
    seed : seed of every random draw (deterministic)

    Returns
    -------
    Simulation
        ``streams`` in this order: the reference joints, the IMUs, the markers, the ground-truth
        joints (``/ground_truth/joint_states``, θeff), the ground-truth marker poses
        (``/ground_truth/<marker name>``, no noise, no dropouts).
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
    k = settings.gain
    names = robot.joints
    base_id = robot.base_frame or str(robot.model.frames[1].name)

    # Encoders see θref (paper: the joint reference angles); truth is θeff at the same stamps.
    rng_js = _rng(seed, "joints", reference_topic)
    js_stamps = _stamps(settings.start_ns, settings.duration_s, settings.joint_rate_hz, rng_js)
    th, _, _ = traj.evaluate(_seconds(js_stamps, settings.start_ns))
    th_eff = np.stack([t_ + k * robot.gravity(t_) for t_ in th]) if len(th) else th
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

    for imu in imus:
        rng = _rng(seed, "imu", imu.topic)
        st = _stamps(settings.start_ns, settings.duration_s, settings.imu_rate_hz, rng)
        te, dte, ddte = effective_motion(robot, k, *traj.evaluate(_seconds(st, settings.start_ns)))
        gyro, acc, _ = _imu_readings(robot, imu.frame, te, dte, ddte)
        n = st.shape[0]
        # Bias: initial offset plus a random walk (b_{k+1} = b_k + σ_w √dt N(0, 1)); the
        # vertical part is what makes a 6-axis orientation filter drift in yaw.
        dt = np.diff(_seconds(st, settings.start_ns), prepend=0.0)
        steps = rng.normal(0.0, 1.0, size=(n, 3)) * (settings.gyro_bias_walk * np.sqrt(dt))[:, None]
        steps[0] = 0.0
        bias = rng.normal(0.0, settings.gyro_bias_initial, size=3) + np.cumsum(steps, axis=0)
        gyro = gyro + bias + rng.normal(0.0, settings.gyro_noise, size=(n, 3))
        acc = acc + rng.normal(0.0, settings.accel_noise, size=(n, 3))
        streams.append(
            OutStream(
                imu.topic,
                ImuSeries(st, gyro, acc, None),
                frame_id=imu.frame,
                record_ns=_record_times(st, settings, rng),
            )
        )

    truth_markers: list[OutStream] = []
    for mk in markers:
        rng = _rng(seed, "marker", mk.topic)
        st = _stamps(settings.start_ns, settings.duration_s, settings.marker_rate_hz, rng)
        ts = _seconds(st, settings.start_ns)
        th_m, _, _ = traj.evaluate(ts)
        poses = [robot.frame_pose(t_ + k * robot.gravity(t_), mk.frame) for t_ in th_m]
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
    return Simulation(streams=streams, truth_theta=truth, reference=reference, trajectory=traj)
