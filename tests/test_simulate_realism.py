"""The simulator in physical terms: bends from max_bend_deg on three robots, the BMI088 IMU error
model against its datasheet figures, IMU mounting errors and IMU clock offsets.

References are independent of the module: the datasheet figures are written out here from the
data sheet (Bosch BST-BMI088-DS000-19: gyro 0.014 °/s/√Hz, bias stability 2 °/h; accel
175 µg/√Hz), gravity comes from a separately built Pinocchio model, mount rotations from scipy's
``Rotation``, frame orientations from Pinocchio's ``oMf``, and the Gauss–Markov Allan-deviation
peak from a numerical maximum of its closed-form Allan variance. The noise of a stream is
isolated by simulating the same seed twice, with and without the error term (stamps and truth
draw from other generators, so they coincide).
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from scipy.spatial.transform import Rotation

from deflect_cli.angles import wrap
from deflect_cli.kinematics import RobotModel
from deflect_cli.series import ImuSeries
from deflect_cli.simulate import (
    BEND_WARN_DEG,
    SimImu,
    SimMarker,
    SimulateSettings,
    Simulation,
    simulate,
)

from .conftest import ARM4_JOINTS, shared_data

NS = 1_000_000_000
G0 = 9.80665  # standard gravity, the g of µg
IMUS = (SimImu("imu2", "/imu/link2", "link2_imu"), SimImu("imu3", "/imu/link3", "link3_imu"))
NO_IMU_ERRORS = {
    "gyro_noise_density_dps_rthz": 0.0,
    "gyro_bias_instability_dph": 0.0,
    "gyro_bias_initial_dps": 0.0,
    "accel_noise_density_ug_rthz": 0.0,
    "accel_bias_initial_mg": 0.0,
}
UR5_JOINTS = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint",
              "wrist_2_joint", "wrist_3_joint")
PANDA_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))


@pytest.fixture(scope="module")
def arm4() -> RobotModel:
    return RobotModel("arm4", ARM4_JOINTS)


def _robot(name: str) -> tuple[Path | str, tuple[str, ...]]:
    if name == "arm4":
        return "arm4", ARM4_JOINTS
    if name == "ur5":
        return shared_data("urdf", "ur5_robot.urdf"), UR5_JOINTS
    return shared_data("urdf", "panda.urdf"), PANDA_JOINTS


def _independent_gravity(urdf: Path | str, joints: tuple[str, ...], theta: np.ndarray
                         ) -> np.ndarray:
    """g(θ) (T, m) of a separately built model; other joints (Panda's fingers) at neutral."""
    from deflect_cli.kinematics import resolve_urdf

    model = pin.buildModelFromUrdf(str(resolve_urdf(urdf)))
    data = model.createData()
    jms = [model.joints[model.getJointId(n)] for n in joints]
    out = np.empty_like(theta)
    for i, th in enumerate(theta):
        q = pin.neutral(model)
        for jm, a in zip(jms, th, strict=True):
            if jm.nq == 2:  # continuous joint (arm4's yaw): (cos, sin)
                q[jm.idx_q : jm.idx_q + 2] = (np.cos(a), np.sin(a))
            else:
                q[jm.idx_q] = a
        g = pin.computeGeneralizedGravity(model, data, q)
        out[i] = [g[jm.idx_v] for jm in jms]
    return out


def _imu(sim: Simulation, topic: str) -> ImuSeries:
    (st,) = [s for s in sim.streams if s.topic == topic]
    assert isinstance(st.series, ImuSeries)
    return st.series


# ------------------------------------------------------------------------------- bends
@pytest.mark.parametrize("name", ["arm4", "ur5", "panda"])
def test_default_gain_bends_by_max_bend_deg(name: str) -> None:
    urdf, joints = _robot(name)
    robot = RobotModel(urdf, joints)
    # the gravity part only (no play): c_j = k·f_j, each joint its own compliance
    sim = simulate(robot, "/joint_states", [], [], SimulateSettings(backlash_deg=0.0), seed=0)
    c = np.array([sim.truth_parameters["compliance"][j] for j in joints])
    bends = sim.largest_bend_deg
    assert list(bends) == list(joints)
    assert max(bends.values()) == pytest.approx(5.0, rel=1e-12)  # the default max_bend_deg
    assert all(0.0 <= b <= BEND_WARN_DEG for b in bends.values())
    # The recorded truth: bent by k·g of an independent model, at most 5°, and 5° where the
    # largest torque is held (the holds are sampled by the 50 Hz stream).
    ref, truth = sim.reference.position, sim.truth_theta.position
    g = _independent_gravity(urdf, joints, ref)
    np.testing.assert_allclose(wrap(truth - ref), c * g, atol=1e-12, rtol=0)
    bend = np.degrees(np.abs(wrap(truth - ref)))
    assert bend.max() == pytest.approx(5.0, rel=1e-3)
    assert bend.max() <= 5.0 + 1e-9
    np.testing.assert_allclose(bend.max(axis=0), list(bends.values()), rtol=1e-2, atol=1e-3)
    assert np.abs(c * g).max() == pytest.approx(math.radians(5.0), rel=1e-3)
    # The true parameters, as the CLI will write them beside the recording.
    tp = json.loads(json.dumps(sim.truth_parameters))
    assert tp["gain"] == sim.gain and tp["gain_from"] == "max_bend_deg"
    assert tp["compliance"] == {j: float(cj) for j, cj in zip(joints, c, strict=True)}
    assert tp["largest_bend_deg"] == bends
    # measured: arm4 k = 0.0303 (link2 5.0°, link3 1.6°), UR5 k = 0.00147 (shoulder_lift 5.0°,
    # elbow 1.3°), Panda k = 0.00170 (joint2 5.0°, joint4 1.75°)


def test_explicit_gain_wins_and_bends_scale_with_max_bend(arm4: RobotModel) -> None:
    base = SimulateSettings(duration_s=12.0, hold_s=1.0)
    auto = simulate(arm4, "/js", [], [], base, seed=0)
    double = simulate(arm4, "/js", [], [], replace(base, max_bend_deg=10.0), seed=0)
    assert double.gain == pytest.approx(2 * auto.gain, rel=1e-12)
    assert max(double.largest_bend_deg.values()) == pytest.approx(10.0, rel=1e-12)
    paper = simulate(arm4, "/js", [], [], replace(base, gain=0.033, max_bend_deg=1.0,
                                                  compliance_spread=0.0), seed=0)
    assert paper.gain == 0.033 and paper.truth_parameters["gain_from"] == "gain"
    # the paper's k bends arm4's link2 by 5.45° at 85°
    assert paper.largest_bend_deg["link2_pitch_joint"] == pytest.approx(5.45, abs=0.01)
    none = simulate(RobotModel("arm4", ARM4_JOINTS[:1]), "/js", [], [], base, seed=0)
    assert none.gain == 0.0 and none.largest_bend_deg == {ARM4_JOINTS[0]: 0.0}  # yaw only


# -------------------------------------------------------------------------- IMU noise
@pytest.fixture(scope="module")
def imu_runs(arm4: RobotModel) -> dict[str, ImuSeries]:
    """20 s of one IMU, same seed: default errors, none, and only the bias wander."""
    out = {}
    for rate in (100.0, 200.0):
        base = SimulateSettings(duration_s=20.0, imu_rate_hz=rate)
        variants = {"noisy": base, "clean": replace(base, **NO_IMU_ERRORS)}
        if rate == 200.0:
            # the datasheet's 2 °/h bias stability and the default 500 s correlation time
            variants["wander"] = replace(
                base, **{**NO_IMU_ERRORS, "gyro_bias_instability_dph": 2.0})
        for kind, settings in variants.items():
            sim = simulate(arm4, "/js", IMUS[:1], [], settings, seed=11)
            out[f"{kind}{rate:.0f}"] = _imu(sim, IMUS[0].topic)
    return out


def test_one_error_term_changes_only_its_own_part(arm4: RobotModel) -> None:
    # every draw is made whatever its standard deviation: no gyro noise, same accelerometer
    base = SimulateSettings(duration_s=2.0, hold_s=1.0)
    a = _imu(simulate(arm4, "/js", IMUS[:1], [], base, seed=1), IMUS[0].topic)
    b = _imu(simulate(arm4, "/js", IMUS[:1], [], replace(base, gyro_noise_density_dps_rthz=0.0),
                      seed=1), IMUS[0].topic)
    np.testing.assert_array_equal(a.stamp_ns, b.stamp_ns)
    np.testing.assert_array_equal(a.accel, b.accel)
    assert not np.array_equal(a.gyro, b.gyro)


@pytest.mark.parametrize("rate", [100.0, 200.0])
def test_white_noise_matches_the_datasheet(imu_runs: dict[str, ImuSeries], rate: float) -> None:
    noisy, clean = imu_runs[f"noisy{rate:.0f}"], imu_runs[f"clean{rate:.0f}"]
    np.testing.assert_array_equal(noisy.stamp_ns, clean.stamp_ns)
    # Reading − truth = bias + white noise; over 20 s the default bias wanders by ~2e-6 rad/s,
    # so removing its mean leaves the white noise. N·√f per sample: 0.014 °/s/√Hz and
    # 175 µg/√Hz (BMI088). 3 × 2000–4000 samples: the std is known to < 1 %.
    dg = noisy.gyro - clean.gyro
    da = noisy.accel - clean.accel
    gyro_sigma = math.radians(0.014) * math.sqrt(rate)  # 100 Hz: 2.44e-3 rad/s
    accel_sigma = 175e-6 * G0 * math.sqrt(rate)  # 100 Hz: 0.0172 m/s²
    assert np.std(dg - dg.mean(axis=0)) == pytest.approx(gyro_sigma, rel=0.03)
    assert np.std(da - da.mean(axis=0)) == pytest.approx(accel_sigma, rel=0.03)
    for d in (dg, da):  # white: no correlation between successive samples
        c = d - d.mean(axis=0)
        lag1 = np.sum(c[1:] * c[:-1]) / np.sum(c * c)
        assert abs(lag1) < 0.05


def _gm_allan_peak() -> float:
    """max_τ σ_A(τ)/σ of a first-order Gauss–Markov process (closed form, dense grid)."""
    x = np.linspace(0.05, 20.0, 400_001)  # τ / T
    avar = (2.0 / x) * (1.0 - (3.0 - 4.0 * np.exp(-x) + np.exp(-2.0 * x)) / (2.0 * x))
    return float(np.sqrt(avar.max()))


def test_gyro_bias_wander_grows_as_the_datasheet_instability_implies(
    imu_runs: dict[str, ImuSeries],
) -> None:
    # Only the wander: no white noise, no turn-on offset. Reading − truth is the wander x(t).
    wander, clean = imu_runs["wander200"], imu_runs["clean200"]
    dt, tau = 1.0 / 200.0, 500.0
    x = wander.gyro - clean.gyro
    sigma = math.radians(2.0) / 3600.0 / _gm_allan_peak()  # Allan peak = 2 °/h: 1.57e-5 rad/s
    # Increments over a lag L: var = 2σ²(1 − e^(−L/T)) ≈ 2σ²L/T for L ≪ T: a random walk of
    # σ·√(2/T) = 9.9e-7 rad/s/√s. Overlapping increments pooled over the three axes; the
    # tolerances are three to four standard errors of each variance estimate.
    for lag, tol in ((1, 0.05), (10, 0.12), (100, 0.35)):
        inc = x[lag:] - x[:-lag]
        expected = 2 * sigma**2 * -math.expm1(-lag * dt / tau)
        assert np.mean(inc**2) == pytest.approx(expected, rel=tol), lag
    # The growth is √L-like: a hundredfold lag, a tenfold spread.
    spread = [np.sqrt(np.mean((x[lag:] - x[:-lag]) ** 2)) for lag in (1, 100)]
    assert spread[1] / spread[0] == pytest.approx(10.0, rel=0.2)


def test_gauss_markov_is_stationary_with_the_given_std_and_correlation_time() -> None:
    # The recursion itself over many series (the stream above shows only t ≪ T_c).
    from deflect_cli.simulate import _gauss_markov  # private: the exact discretisation

    rng = np.random.default_rng(0)
    n_series, n, dt, tau, sigma = 4000, 200, 0.05, 1.0, 2.0
    x = _gauss_markov(rng.normal(0.0, sigma, n_series), rng.normal(0.0, 1.0, (n, n_series)),
                      np.full(n, dt), sigma, tau)  # (time, series)
    assert np.std(x[0]) == pytest.approx(sigma, rel=0.05)  # started in the steady state
    assert np.std(x[-1]) == pytest.approx(sigma, rel=0.05)  # and stays there
    lag = round(tau / dt)
    rho = np.mean(x[100] * x[100 + lag]) / sigma**2
    assert rho == pytest.approx(math.exp(-1.0), abs=0.05)
    assert _gm_allan_peak() == pytest.approx(0.6174, abs=1e-4)  # the module's constant


def test_turn_on_biases_have_the_configured_spread(arm4: RobotModel) -> None:
    # 40 IMUs at rest (the first hold): each has its own constant turn-on biases; their spread
    # over 40 × 3 draws is the setting's (standard error ≈ 6.5 %).
    settings = SimulateSettings(duration_s=0.5, hold_s=1.0, imu_rate_hz=100.0,
                                gyro_noise_density_dps_rthz=0.0,
                                accel_noise_density_ug_rthz=0.0)
    imus = [SimImu(f"i{k}", f"/imu/{k}", ("link2_imu", "link3_imu")[k % 2]) for k in range(40)]
    sim = simulate(arm4, "/js", imus, [], settings, seed=9)
    clean = simulate(arm4, "/js", imus, [], replace(settings, **NO_IMU_ERRORS), seed=9)
    gyro_bias, accel_bias = [], []
    for imu in imus:
        s, c = _imu(sim, imu.topic), _imu(clean, imu.topic)
        tp = sim.truth_parameters["imus"][imu.name]
        dg, da = s.gyro - c.gyro, s.accel - c.accel
        np.testing.assert_allclose(dg[0], tp["gyro_bias_initial_rad_s"], atol=1e-15, rtol=0)
        np.testing.assert_allclose(da, np.tile(tp["accel_bias_m_s2"], (len(da), 1)),
                                   atol=1e-13, rtol=0)  # constant
        assert np.abs(dg - dg[0]).max() < 5e-6  # the wander over 0.5 s: ~7e-7 rad/s
        gyro_bias.append(dg[0])
        accel_bias.append(da[0])
    assert np.std(gyro_bias) == pytest.approx(math.radians(0.1), rel=0.25)  # 0.1 °/s
    assert np.std(accel_bias) == pytest.approx(1.5e-3 * G0, rel=0.25)  # 1.5 mg


# ---------------------------------------------------------------- mounting and clocks
def test_mount_error_rotates_the_readings(arm4: RobotModel) -> None:
    base = SimulateSettings(duration_s=12.0, hold_s=1.0, imu_rate_hz=100.0, **NO_IMU_ERRORS,
                            compliance_spread=0.0, backlash_deg=0.0)
    plain = simulate(arm4, "/js", IMUS, [], base, seed=5)
    mounted = simulate(arm4, "/js", IMUS, [], replace(base, imu_mount_error_deg=3.0), seed=5)
    model = pin.buildModelFromUrdf(str(arm4.urdf_path))
    data = model.createData()
    assert mounted.trajectory is not None
    axes = []
    for imu in IMUS:
        tp = mounted.truth_parameters["imus"][imu.name]
        assert tp["mount_error_deg"] == 3.0
        mount = Rotation.from_quat(tp["mount_quat_xyzw"])  # scipy: xyzw
        assert np.degrees(mount.magnitude()) == pytest.approx(3.0, abs=1e-9)
        axes.append(mount.as_rotvec() / mount.magnitude())
        R_m = mount.as_matrix()
        a, b = _imu(plain, imu.topic), _imu(mounted, imu.topic)
        np.testing.assert_array_equal(a.stamp_ns, b.stamp_ns)
        # Every reading is the frame's, expressed in the rotated axes: v_imu = R_mᵀ v_frame.
        np.testing.assert_allclose(b.gyro, a.gyro @ R_m, atol=1e-12, rtol=0)
        np.testing.assert_allclose(b.accel, a.accel @ R_m, atol=1e-12, rtol=0)
        # At rest against an independent model: the specific force of the frame is
        # R_world_frameᵀ·(0, 0, 9.81) at θeff; the IMU (orientation q_frame ⊙ q_m) reads R_mᵀ
        # of it.
        t = (b.stamp_ns - np.int64(base.start_ns)).astype(float) / NS
        th, dth, _ = mounted.trajectory.evaluate(t)
        dth_0 = mounted.trajectory.evaluate(t - 1.0 / base.imu_rate_hz)[1]  # a sample's interval
        rest = np.flatnonzero(np.all(dth == 0.0, axis=1) & np.all(dth_0 == 0.0, axis=1))[::5]
        assert len(rest) > 50
        fid = model.getFrameId(imu.frame)
        tilt = []
        for i in rest:
            pin.framesForwardKinematics(model, data, arm4.q_full(th[i] + mounted.gain *
                                                                 arm4.gravity(th[i])))
            f_frame = data.oMf[fid].rotation.T @ np.array([0.0, 0.0, 9.81])
            np.testing.assert_allclose(b.accel[i], R_m.T @ f_frame, atol=1e-9)
            cos = f_frame @ b.accel[i] / (np.linalg.norm(f_frame) * np.linalg.norm(b.accel[i]))
            tilt.append(np.degrees(np.arccos(min(1.0, cos))))
        assert max(tilt) <= 3.0 + 1e-6 and max(tilt) > 0.5  # gravity turned by up to 3°
    assert abs(float(np.dot(axes[0], axes[1]))) < 0.999  # each IMU its own axis
    again = simulate(arm4, "/js", IMUS[:1], [],
                     replace(base, duration_s=0.5, imu_mount_error_deg=3.0), seed=6)
    assert again.truth_parameters["imus"]["imu2"]["mount_quat_xyzw"] != mounted.truth_parameters[
        "imus"]["imu2"]["mount_quat_xyzw"]  # seeded


@pytest.mark.parametrize("offset_s", [0.0125, -0.0071])
def test_time_offset_shifts_the_imu_stamps_and_nothing_else(arm4: RobotModel,
                                                            offset_s: float) -> None:
    base = SimulateSettings(duration_s=3.0, hold_s=1.0)  # default noise
    markers = (SimMarker("ee", "/marker/ee", "grasp_point"),)
    ref = simulate(arm4, "/joint_states", IMUS, markers, base, seed=3)
    off = simulate(arm4, "/joint_states", IMUS, markers,
                   replace(base, imu_time_offset_s=offset_s), seed=3)
    shift = round(offset_s * NS)
    assert [s.topic for s in ref.streams] == [s.topic for s in off.streams]
    for a, b in zip(ref.streams, off.streams, strict=True):
        np.testing.assert_array_equal(np.asarray(a.record_ns), np.asarray(b.record_ns))
        assert a.frame_id == b.frame_id
        if isinstance(a.series, ImuSeries):
            assert isinstance(b.series, ImuSeries)
            # t_reference = stamp + offset: the offset a user configures to undo it
            np.testing.assert_array_equal(b.series.stamp_ns + shift, a.series.stamp_ns)
            np.testing.assert_array_equal(b.series.gyro, a.series.gyro)
            np.testing.assert_array_equal(b.series.accel, a.series.accel)
        else:
            np.testing.assert_array_equal(a.series.stamp_ns, b.series.stamp_ns)
    for imu in IMUS:
        tp = off.truth_parameters["imus"][imu.name]
        assert tp["time_offset_s"] == pytest.approx(offset_s, abs=1e-9)
        assert tp["gyro_bias_initial_rad_s"] == ref.truth_parameters["imus"][imu.name][
            "gyro_bias_initial_rad_s"]


# ---------------------------------------------------------------- what the gravity model misses
def test_joints_have_their_own_compliance_and_play(arm4: RobotModel) -> None:
    # truth = θref + c ⊙ g(θref) + play·side: c per joint (log-normal spread around k), the play
    # ±b following each joint's last direction of motion; checked against an independent
    # Pinocchio model and the trajectory's own moves
    settings = SimulateSettings(duration_s=30.0, compliance_spread=0.3, backlash_deg=0.2)
    sim = simulate(arm4, "/js", [], [], settings, seed=3)
    c = np.array([sim.truth_parameters["compliance"][j] for j in arm4.joints])
    assert np.std(np.log(c / sim.gain)) > 0.05  # the joints differ
    model = pin.buildModelFromUrdf(str(arm4.urdf_path))
    data = model.createData()
    js, traj = sim.truth_theta, sim.trajectory
    assert traj is not None
    t = (js.stamp_ns - settings.start_ns) / 1e9
    th = traj.evaluate(t)[0]
    # the side of each joint: the sign of its last non-zero move, + before any
    seg = np.clip(np.searchsorted(traj.start_s, t, side="right") - 1, 0, len(traj.start_s) - 1)
    side = np.ones((len(t), arm4.m))
    for i, k in enumerate(seg):
        past = traj.delta[: k + 1]
        for j in range(arm4.m):
            moved = np.flatnonzero(past[:, j] != 0)
            if moved.size:
                last = moved[-1]
                done = (t[i] - traj.start_s[last]) >= 0.2 * traj.duration_s[last]
                if last < k or done:
                    side[i, j] = np.sign(past[last, j])
                else:
                    side[i, j] = np.nan  # inside the blend: skip
    ok = ~np.isnan(side).any(axis=1)
    g = np.array([arm4.gravity(x) for x in th])  # independent check of g below
    q = pin.neutral(model)
    for i in range(0, len(th), 97):
        q[:] = arm4.q_full(th[i])
        gi = pin.computeGeneralizedGravity(model, data, q)[arm4.state_velocity_indices()]
        np.testing.assert_allclose(g[i], gi, atol=1e-12)
    want = th + c * g + math.radians(0.2) * side
    d = (js.position - want + np.pi) % (2 * np.pi) - np.pi
    assert np.abs(d[ok]).max() < 1e-9
    assert (side[ok] < 0).any()  # the play changed sides during the recording
