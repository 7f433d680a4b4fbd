"""Tests of deflect_cli.simulate against independent references.

References are recomputed here without the module's helpers where it matters: gravity through a
separately built Pinocchio model (``pin.computeGeneralizedGravity`` on a hand-made
configuration), orientations and positions from that model's ``oMf``, accelerations by finite
differences of positions, orientation by integrating the gyro, and the round trip through
rosbags' ``AnyReader`` and the ``mcap`` library's reader. The trajectory θref(t) itself is taken
from ``Simulation.trajectory`` (it is checked against the reference stream).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from deflect_cli.angles import wrap
from deflect_cli.errors import ConfigError
from deflect_cli.kinematics import RobotModel, resolve_urdf
from deflect_cli.series import ImuSeries, JointStateSeries, PoseSeries
from deflect_cli.simulate import (
    GROUND_TRUTH_JOINTS_TOPIC,
    SimImu,
    SimMarker,
    SimulateSettings,
    Simulation,
    default_waypoints,
    effective_motion,
    simulate,
    waypoints_from_csv,
)

JOINTS = ("link1_yaw_joint", "link2_pitch_joint", "link3_pitch_joint", "link4_pitch_joint")
IMUS = (SimImu("imu2", "/imu/link2", "link2_imu"), SimImu("imu3", "/imu/link3", "link3_imu"))
MARKERS = (SimMarker("ee", "/marker/ee", "grasp_point"),)
K = 0.033
NS = 1_000_000_000

# Noise-free: the streams must equal the physics exactly. The paper's gain, given explicitly
# (an explicit gain wins over max_bend_deg).
CLEAN = SimulateSettings(
    duration_s=12.0,
    hold_s=1.0,
    gain=K,
    compliance_spread=0.0,
    backlash_deg=0.0,
    encoder_noise_rad=0.0,
    gyro_noise_density_dps_rthz=0.0,
    gyro_bias_instability_dph=0.0,
    gyro_bias_initial_dps=0.0,
    accel_noise_density_ug_rthz=0.0,
    accel_bias_initial_mg=0.0,
    marker_position_noise=0.0,
    marker_rotation_noise=0.0,
    marker_dropout_rate_hz=0.0,
)
# Default noise and gain (from max_bend_deg), more dropout bursts so that a short run surely
# has some.
NOISY = SimulateSettings(duration_s=12.0, hold_s=1.0, marker_dropout_rate_hz=0.5,
                         compliance_spread=0.0, backlash_deg=0.0)


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel("arm4", JOINTS)


@pytest.fixture(scope="module")
def clean(robot: RobotModel) -> Simulation:
    return simulate(robot, "/joint_states", IMUS, MARKERS, CLEAN, seed=1)


@pytest.fixture(scope="module")
def noisy(robot: RobotModel) -> Simulation:
    return simulate(robot, "/joint_states", IMUS, MARKERS, NOISY, seed=7)


class Independent:
    """A separately loaded Pinocchio model of arm4 with a hand-made θ → q mapping."""

    def __init__(self) -> None:
        self.model = pin.buildModelFromUrdf(str(resolve_urdf("arm4")))
        self.data = self.model.createData()
        self.jid = [self.model.getJointId(n) for n in JOINTS]

    def q(self, theta: np.ndarray) -> np.ndarray:
        q = pin.neutral(self.model)
        for jid, th in zip(self.jid, theta, strict=True):
            jm = self.model.joints[jid]
            if jm.nq == 2:
                q[jm.idx_q : jm.idx_q + 2] = (np.cos(th), np.sin(th))
            else:
                q[jm.idx_q] = th
        return q

    def gravity(self, theta: np.ndarray) -> np.ndarray:
        g = pin.computeGeneralizedGravity(self.model, self.data, self.q(theta))
        return np.array([g[self.model.joints[j].idx_v] for j in self.jid])

    def theta_eff(self, theta_ref: np.ndarray, k: float = K) -> np.ndarray:
        return theta_ref + k * self.gravity(theta_ref)

    def frame(self, theta: np.ndarray, name: str) -> pin.SE3:
        pin.framesForwardKinematics(self.model, self.data, self.q(theta))
        return pin.SE3(self.data.oMf[self.model.getFrameId(name)])


@pytest.fixture(scope="module")
def ind() -> Independent:
    return Independent()


def _stream(sim: Simulation, topic: str):  # type: ignore[no-untyped-def]
    (st,) = [s for s in sim.streams if s.topic == topic]
    return st


def _t(stamps: np.ndarray) -> np.ndarray:
    return (stamps - np.int64(CLEAN.start_ns)).astype(float) / NS


# --------------------------------------------------------------------------- deflection
def test_deflection_is_gain_times_independent_gravity(clean: Simulation, ind: Independent) -> None:
    ref, truth = clean.reference, clean.truth_theta
    assert truth.names == JOINTS and ref.names == JOINTS
    np.testing.assert_array_equal(truth.stamp_ns, ref.stamp_ns)
    expected = np.stack([K * ind.gravity(th) for th in ref.position])
    err = np.abs(wrap(truth.position - ref.position) - expected)
    assert err.max() < 1e-12, err.max()
    bend = np.degrees(np.abs(wrap(truth.position - ref.position)))
    link2 = np.degrees(np.abs(ref.position[:, 1]))
    horizontal = link2 > 80.0
    upright = np.all(np.abs(ref.position[:, 1:]) < 1e-9, axis=1)
    assert horizontal.sum() > 20 and upright.sum() > 20
    assert bend[horizontal, 1].min() > 2.0  # measured ≈ 5.45°
    assert bend[upright].max() < 0.5  # measured 0


def test_reference_stream_follows_trajectory(clean: Simulation) -> None:
    assert clean.trajectory is not None
    th, dth, _ = clean.trajectory.evaluate(_t(clean.reference.stamp_ns))
    np.testing.assert_allclose(wrap(th), clean.reference.position, atol=1e-12)
    enc = _stream(clean, "/joint_states").series
    assert isinstance(enc, JointStateSeries)
    np.testing.assert_allclose(enc.position, clean.reference.position, atol=1e-12)  # noise 0
    # Quasi-static: bounded joint rates.
    assert np.abs(dth).max() <= CLEAN.move_rate_rad_s + 1e-9


def test_yaw_crosses_pi(clean: Simulation) -> None:
    for series in (clean.reference, clean.truth_theta):
        yaw = series.position[:, 0]
        assert np.all(yaw >= -np.pi) and np.all(yaw < np.pi)
        jumps = np.abs(np.diff(yaw))
        assert np.any(jumps > 1.9 * np.pi)  # wrapped: jumps by ~2π
        unwrapped = np.unwrap(yaw)
        assert np.abs(np.diff(unwrapped)).max() < 0.05  # continuous (≤ 0.8 rad/s · 20 ms)
        # The unwrapped yaw passes through +180° (150° → 210° for the default waypoints).
        assert unwrapped.min() < np.pi < unwrapped.max()


def test_min_jerk_moves_and_effective_derivatives(clean: Simulation, robot: RobotModel) -> None:
    traj = clean.trajectory
    assert traj is not None
    # Zero rate and acceleration at every segment boundary.
    _, dth, ddth = traj.evaluate(traj.start_s)
    assert np.abs(dth).max() < 1e-12 and np.abs(ddth).max() < 1e-12
    # θ̇eff, θ̈eff against central differences of θeff (h = 1e-4 s).
    t = np.linspace(1.1, 10.0, 23)
    h = 1e-4
    e = [effective_motion(robot, K, *traj.evaluate(t + d))[0] for d in (-h, 0.0, h)]
    _, de, dde = effective_motion(robot, K, *traj.evaluate(t))
    np.testing.assert_allclose(de, (e[2] - e[0]) / (2 * h), atol=1e-7)
    np.testing.assert_allclose(dde, (e[2] - 2 * e[1] + e[0]) / h**2, atol=1e-4)


# ---------------------------------------------------------------------------------- IMU
def test_gyro_integrates_to_model_orientation(clean: Simulation, ind: Independent) -> None:
    truth = clean.truth_theta
    t_truth = _t(truth.stamp_ns)
    for imu in IMUS:
        s = _stream(clean, imu.topic).series
        assert isinstance(s, ImuSeries) and s.quat_xyzw is None
        t = _t(s.stamp_ns)
        # Start at rest in the first hold, end at rest in the hold after the yaw crossing
        # (t ∈ [9.45, 10.45] s), after three moves.
        R = ind.frame(truth.position[0], imu.frame).rotation.copy()
        assert t[0] < 1.0 and t_truth[0] < 1.0
        end = np.searchsorted(t, 10.0)
        for i in range(end):
            w = 0.5 * (s.gyro[i] + s.gyro[i + 1])  # trapezoid on the body rate
            R = R @ pin.exp3(w * (t[i + 1] - t[i]))
        j = np.searchsorted(t_truth, 10.0)
        R_true = ind.frame(truth.position[j], imu.frame).rotation
        err = np.degrees(np.linalg.norm(pin.log3(R_true.T @ R)))
        assert err < 0.5, (imu.name, err)  # measured ≈ 1e-4°
        # Something did rotate: the check is not vacuous.
        R0 = ind.frame(truth.position[0], imu.frame).rotation
        assert np.degrees(np.linalg.norm(pin.log3(R0.T @ R_true))) > 60.0


def test_accelerometer_at_rest_and_in_motion(clean: Simulation, ind: Independent) -> None:
    traj = clean.trajectory
    assert traj is not None
    h = 1e-3
    for imu in IMUS:
        s = _stream(clean, imu.topic).series
        assert isinstance(s, ImuSeries)
        # each sample is the mean over the interval since the previous one (a sensor that
        # integrates): the gyro the rotation from the interval's start to its end over its
        # length, the accelerometer the mean of the specific force at the interval's ends
        t = _t(s.stamp_ns)
        dt = np.diff(t, prepend=t[0] - 1.0 / CLEAN.imu_rate_hz)
        th, dth, _ = traj.evaluate(t)
        dth_0 = traj.evaluate(t - dt)[1]
        rest = np.flatnonzero(np.all(dth == 0.0, axis=1) & np.all(dth_0 == 0.0, axis=1))
        moving = np.flatnonzero(np.linalg.norm(dth, axis=1) > 0.1)
        assert len(rest) > 100 and len(moving) > 100
        worst_rest = 0.0
        for i in rest[::5]:
            R = ind.frame(ind.theta_eff(th[i]), imu.frame).rotation
            worst_rest = max(worst_rest, np.abs(s.accel[i] - R.T @ [0, 0, 9.81]).max())
            assert np.abs(s.gyro[i]).max() < 1e-12
        assert worst_rest < 1e-6, worst_rest  # measured ~1e-15

        def specific_force(x: float, frame: str = imu.frame) -> np.ndarray:
            th3 = traj.evaluate(x + np.array([-h, 0.0, h]))[0]
            frames = [ind.frame(ind.theta_eff(y), frame) for y in th3]
            p = [f.translation for f in frames]
            a_world = (p[2] - 2 * p[1] + p[0]) / h**2
            return frames[1].rotation.T @ (a_world - np.array([0.0, 0.0, -9.81]))

        worst_move = worst_gyro = 0.0
        for i in moving[::7]:
            f = 0.5 * (specific_force(t[i] - dt[i]) + specific_force(t[i]))
            worst_move = max(worst_move, np.abs(s.accel[i] - f).max())
            ends = [ind.frame(ind.theta_eff(traj.evaluate(x)[0][0]), imu.frame).rotation
                    for x in (t[i] - dt[i], t[i])]
            w = pin.log3(ends[0].T @ ends[1]) / dt[i]
            worst_gyro = max(worst_gyro, np.abs(s.gyro[i] - w).max())
        assert worst_move < 1e-3, worst_move  # measured ~1e-6
        assert worst_gyro < 1e-6, worst_gyro


def test_strapdown_on_the_gyro_gives_the_true_attitude_at_every_stamp(
        clean: Simulation, ind: Independent) -> None:
    # the step an attitude filter takes, q_k = q_{k-1} ⊗ exp(ω_k·Δt_k), from the true first
    # attitude: it lands on the true attitude at each sample's own instant, through the moves
    # (the instantaneous rates it had put it half a sample ahead: up to 0.11° here)
    from scipy.spatial.transform import Rotation

    traj = clean.trajectory
    assert traj is not None
    for imu in IMUS:
        s = _stream(clean, imu.topic).series
        assert isinstance(s, ImuSeries)
        t = _t(s.stamp_ns)
        th = traj.evaluate(t)[0]
        true = Rotation.from_matrix(
            np.stack([ind.frame(ind.theta_eff(x), imu.frame).rotation for x in th]))
        steps = Rotation.from_rotvec(s.gyro[1:] * np.diff(t)[:, None])
        q = [true[0]]
        for step in steps:
            q.append(q[-1] * step)
        err = np.degrees((Rotation.concatenate(q).inv() * true).magnitude())
        assert np.linalg.norm(s.gyro, axis=1).max() > 0.5  # it moved
        assert err.max() < 1e-6, err.max()


def test_imu_noise_and_bias(noisy: Simulation) -> None:
    # Through the first hold the truth is constant, so the sample spread is the sensor noise
    # (the datasheet figures are checked precisely in test_simulate_realism.py).
    s = _stream(noisy, IMUS[0].topic).series
    assert isinstance(s, ImuSeries)
    t = _t(s.stamp_ns)
    hold = (t > 0.05) & (t < 0.95)
    g = s.gyro[hold]
    # BMI088: 0.014 °/s/√Hz at 200 Hz; over 0.9 s the bias wander is ~1e-6 rad/s.
    white = np.radians(0.014) * np.sqrt(NOISY.imu_rate_hz)
    assert np.std(g, axis=0) == pytest.approx([white] * 3, rel=0.2)
    turn_on = np.radians(NOISY.gyro_bias_initial_dps)
    assert np.abs(np.mean(g, axis=0)).max() < 5 * turn_on
    a = s.accel[hold]
    assert np.std(a, axis=0) == pytest.approx([175e-6 * 9.80665 * np.sqrt(200.0)] * 3, rel=0.2)
    assert noisy.truth_parameters["imus"]["imu2"]["gyro_bias_initial_rad_s"] == pytest.approx(
        list(np.mean(g, axis=0)), abs=4 * white / np.sqrt(hold.sum()))


# ------------------------------------------------------------------------------ markers
def test_marker_noise_dropouts_and_truth(
    noisy: Simulation, robot: RobotModel, ind: Independent
) -> None:
    meas = _stream(noisy, "/marker/ee")
    gt = _stream(noisy, "/ground_truth/ee")
    m, g = meas.series, gt.series
    assert isinstance(m, PoseSeries) and isinstance(g, PoseSeries)
    assert meas.frame_id == "base_link" and gt.frame_id == "base_link"
    # Truth: regular at marker rate, no dropouts.
    assert np.abs(np.diff(g.stamp_ns) / NS - 1 / 30).max() < 1e-8
    assert len(g) == pytest.approx(12.0 * 30, abs=1)
    # Truth poses equal the model at θeff (θeff from the independent gravity).
    assert noisy.trajectory is not None
    th = noisy.trajectory.evaluate(_t(g.stamp_ns))[0]
    worst = 0.0
    for i in range(0, len(g), 3):
        p, q = robot.frame_pose(ind.theta_eff(th[i], noisy.gain), "grasp_point")
        worst = max(worst, np.abs(g.position[i] - p).max(), np.abs(g.quat_xyzw[i] - q).max())
    assert worst < 1e-12, worst
    # Measurements are a subset of the truth stamps with bursts removed.
    idx = np.searchsorted(g.stamp_ns, m.stamp_ns)
    np.testing.assert_array_equal(g.stamp_ns[idx], m.stamp_ns)
    assert 0.5 * len(g) < len(m) < len(g)
    assert (np.diff(m.stamp_ns) / NS).max() > 0.3
    # Noise statistics.
    dp = m.position - g.position[idx]
    assert np.std(dp, axis=0) == pytest.approx([NOISY.marker_position_noise] * 3, rel=0.2)
    Rt = [pin.Quaternion(*np.roll(q, 1)).matrix() for q in g.quat_xyzw[idx]]  # wxyz ctor
    Rm = [pin.Quaternion(*np.roll(q, 1)).matrix() for q in m.quat_xyzw]
    rv = np.array([pin.log3(a.T @ b) for a, b in zip(Rt, Rm, strict=True)])
    assert np.std(rv, axis=0) == pytest.approx([NOISY.marker_rotation_noise] * 3, rel=0.2)
    assert np.all(m.quat_xyzw[:, 3] >= 0)
    np.testing.assert_allclose(np.linalg.norm(m.quat_xyzw, axis=1), 1.0, atol=1e-12)


def test_record_times_have_latency_and_are_monotone(noisy: Simulation) -> None:
    for st in noisy.streams:
        assert st.record_ns is not None
        lat = (st.record_ns - st.series.stamp_ns) / NS
        assert np.all(np.diff(st.record_ns) > 0), st.topic
        assert lat.min() >= NOISY.latency_s - 1e-9
        assert lat.max() < NOISY.latency_s + 6 * NOISY.latency_jitter_s
        if len(lat) > 300:  # mean of |N(0, σ)| = σ √(2/π)
            mean = NOISY.latency_s + NOISY.latency_jitter_s * np.sqrt(2 / np.pi)
            assert np.mean(lat) == pytest.approx(mean, abs=1e-4)
    topics = [st.topic for st in noisy.streams]
    assert topics == [
        "/joint_states",
        "/imu/link2",
        "/imu/link3",
        "/marker/ee",
        GROUND_TRUTH_JOINTS_TOPIC,
        "/ground_truth/ee",
    ]


# -------------------------------------------------------------------------- determinism
def _arrays(sim: Simulation) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for st in sim.streams:
        s = st.series
        out[st.topic + ":stamp"] = s.stamp_ns
        out[st.topic + ":rec"] = np.asarray(st.record_ns)
        if isinstance(s, JointStateSeries):
            out[st.topic + ":pos"] = s.position
        elif isinstance(s, ImuSeries):
            out[st.topic + ":gyro"] = s.gyro
            out[st.topic + ":acc"] = s.accel
        else:
            out[st.topic + ":p"] = s.position
            out[st.topic + ":q"] = s.quat_xyzw
    return out


def test_determinism_and_independent_streams(robot: RobotModel, noisy: Simulation) -> None:
    again = simulate(robot, "/joint_states", IMUS, MARKERS, NOISY, seed=7)
    a, b = _arrays(noisy), _arrays(again)
    assert a.keys() == b.keys()
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    other = _arrays(simulate(robot, "/joint_states", IMUS, MARKERS, NOISY, seed=8))
    for key in ("/joint_states:pos", "/imu/link2:gyro", "/marker/ee:p"):
        assert a[key].shape != other[key].shape or not np.array_equal(a[key], other[key])
    # One more marker and one more IMU leave the other streams untouched.
    more = (*MARKERS, SimMarker("l3", "/marker/l3", "link3_imu"))
    more_imus = (*IMUS, SimImu("x", "/imu/x", "link2_imu"))
    extra = _arrays(simulate(robot, "/joint_states", more_imus, more, NOISY, seed=7))
    for key in a:
        np.testing.assert_array_equal(a[key], extra[key], err_msg=key)


# --------------------------------------------------------------------------- waypoints
def test_default_waypoints_arm4(robot: RobotModel) -> None:
    w = np.degrees(np.array(default_waypoints(robot)))
    np.testing.assert_allclose(w[0], [150, 0, 0, 0], atol=1e-9)  # upright
    assert np.any(np.isclose(w[:, 1], 85.0))  # near horizontal
    assert np.any(w[:, 0] > 90) and np.any(w[:, 0] < -90)  # yaw on both sides of ±180°
    assert np.any(np.abs(w[:, 2]) > 30)  # link3 bent


def test_default_waypoints_generic_robot() -> None:
    pitch_only = RobotModel("arm4", JOINTS[1:3])
    w = np.degrees(np.array(default_waypoints(pitch_only)))
    assert w.shape[1] == 2
    np.testing.assert_allclose(w[0], [0, 0])
    assert w[:, 0].max() == pytest.approx(85.0)
    assert len({tuple(r) for r in w}) == len(w)  # no repeated postures


def test_waypoints_from_csv(tmp_path: Path, robot: RobotModel) -> None:
    f = tmp_path / "wp.csv"
    f.write_text(
        "# postures\nlink3_pitch_joint, link1_yaw_joint,link2_pitch_joint,link4_pitch_joint\n"
        "0,150,0,0\n\n10,-150,80,5\n"
    )
    w = waypoints_from_csv(f, robot.joints, unit="deg")
    np.testing.assert_allclose(
        np.degrees(w), [[150, 0, 0, 0], [-150, 80, 10, 5]], atol=1e-12
    )
    raw = waypoints_from_csv(f)  # file order, radians
    assert raw[1] == (10.0, -150.0, 80.0, 5.0)
    sim = simulate(
        robot, "/js", [], [], replace(CLEAN, duration_s=6.0, waypoints=w), seed=0
    )
    assert np.degrees(sim.reference.position[0, 0]) == pytest.approx(150.0)
    yaw = np.degrees(sim.reference.position[:, 0])
    assert np.abs(yaw).min() > 149.9  # 150 → −150 the short way, through 180°
    with pytest.raises(ConfigError, match="missing"):
        waypoints_from_csv(f, (*robot.joints[:3], "nope"))
    with pytest.raises(ConfigError, match="unit"):
        waypoints_from_csv(f, unit="grad")
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,x\n")
    with pytest.raises(ConfigError, match="row 2"):
        waypoints_from_csv(bad)


def test_bad_inputs(robot: RobotModel) -> None:
    with pytest.raises(ConfigError, match="waypoints"):
        simulate(robot, "/js", [], [], replace(CLEAN, waypoints=((0.0, 1.0),)), seed=0)
    with pytest.raises(ConfigError, match="not a frame"):
        simulate(robot, "/js", [SimImu("x", "/x", "nope")], [], CLEAN, seed=0)
    with pytest.raises(ConfigError, match="distinct"):
        simulate(robot, "/js", [SimImu("x", "/js", "link2_imu")], [], CLEAN, seed=0)


# --------------------------------------------------------------------------- round trip
def _expected(sim: Simulation) -> dict[str, tuple[np.ndarray, np.ndarray, list[np.ndarray]]]:
    """topic → (header stamps, record times, value arrays) from the Simulation itself."""
    out = {}
    for st in sim.streams:
        s = st.series
        if isinstance(s, JointStateSeries):
            vals = [s.position]
        elif isinstance(s, ImuSeries):
            vals = [s.gyro, s.accel]
        else:
            vals = [s.position, s.quat_xyzw]
        out[st.topic] = (s.stamp_ns, np.asarray(st.record_ns), vals)
    return out


def _values(msg: object) -> list[np.ndarray]:
    def v3(v: object) -> np.ndarray:
        return np.array([v.x, v.y, v.z])  # type: ignore[attr-defined]

    if hasattr(msg, "position") and hasattr(msg, "name"):  # JointState
        assert list(msg.name) == list(JOINTS)  # type: ignore[attr-defined]
        return [np.asarray(msg.position, dtype=float)]  # type: ignore[attr-defined]
    if hasattr(msg, "angular_velocity"):  # Imu
        assert msg.orientation_covariance[0] == -1.0  # type: ignore[attr-defined]
        return [v3(msg.angular_velocity), v3(msg.linear_acceleration)]  # type: ignore[attr-defined]
    pose = msg.pose  # type: ignore[attr-defined]
    o = pose.orientation
    return [v3(pose.position), np.array([o.x, o.y, o.z, o.w])]


def _compare(got: dict[str, list[tuple[int, int, object]]], sim: Simulation) -> None:
    exp = _expected(sim)
    assert set(got) == set(exp)
    for topic, (stamps, rec, vals) in exp.items():
        msgs = got[topic]
        assert len(msgs) == len(stamps), topic
        np.testing.assert_array_equal([m[0] for m in msgs], rec, err_msg=topic)
        np.testing.assert_array_equal([m[1] for m in msgs], stamps, err_msg=topic)
        read = [_values(m[2]) for m in msgs]
        for k, arr in enumerate(vals):
            np.testing.assert_allclose(np.array([r[k] for r in read]), arr, atol=1e-12, rtol=0)


def _stamp(msg: object) -> int:
    st = msg.header.stamp  # type: ignore[attr-defined]
    return int(st.sec) * NS + int(st.nanosec)


@pytest.fixture(scope="module")
def short(robot: RobotModel) -> Simulation:
    return simulate(robot, "/joint_states", IMUS, MARKERS, replace(NOISY, duration_s=3.0), seed=3)


@pytest.mark.parametrize(
    ("name", "storage"),
    [("sim.bag", None), ("sim_ros2_mcap", "mcap"), ("sim_ros2_sqlite", "sqlite3")],
)
def test_round_trip_anyreader(
    tmp_path: Path, short: Simulation, name: str, storage: str | None
) -> None:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    from deflect_cli.io.writer import write_recording

    path = write_recording(tmp_path / name, short.streams, storage=storage)
    got: dict[str, list[tuple[int, int, object]]] = {}
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        for conn, t, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            got.setdefault(conn.topic, []).append((t, _stamp(msg), msg))
    _compare(got, short)


def test_round_trip_bare_mcap(tmp_path: Path, short: Simulation) -> None:
    from mcap.reader import make_reader
    from rosbags.typesys import Stores, get_typestore

    from deflect_cli.io.writer import write_recording

    path = write_recording(tmp_path / "sim.mcap", short.streams)
    ts = get_typestore(Stores.ROS2_HUMBLE)
    got: dict[str, list[tuple[int, int, object]]] = {}
    with path.open("rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            assert channel.message_encoding == "cdr" and schema is not None
            msg = ts.deserialize_cdr(message.data, schema.name)
            got.setdefault(channel.topic, []).append((message.log_time, _stamp(msg), msg))
    _compare(got, short)
