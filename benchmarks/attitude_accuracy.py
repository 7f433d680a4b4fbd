"""How accurate are the IMU attitude stages on simulated robots, and what do irregular stamps do?

Measures the tilt error of each attitude stage — Madgwick (``attitude.madgwick``, β = 0.033
and a smaller β), causal VQF and offline VQF (``deflect_cli.attitude.vqf``) — against the true
link orientation of the simulator: FK of the true θeff = θref + k·g(θref) at the IMU frame, at
each IMU sample's instant. The tilt error is the angle between the world z axis seen in IMU
axes by the estimate and by the truth, ``∠(R_estᵀ e_z, R_trueᵀ e_z)``: the tilt part of
``q_est ⊙ q_true⁻¹``, yaw excluded (a 6-axis IMU has none).

Sections (``--section``):

* ``robots``: arm4 (shipped), UR5 and Panda (``../shared/data/urdf``, else example-robot-data),
  each with IMUs on two or three links, 200 Hz, the simulator's default noise (gyro bias
  random walk, white noise) and default waypoints; the gain k is chosen so that the largest bend
  over the waypoints is ``--bend`` degrees (arm4's default 0.033 bends it by ~5°; on UR5 it
  would bend by ~112°). Prints RMS / p95 / max tilt error (deg) and run time per stage.
* ``sampling``: arm4's link3 IMU simulated at 1 kHz, then sampled at 250 Hz on that 1 ms
  lattice in several irregular ways (missing samples, short intervals like the x-io recording,
  stamp jitter like the Phidgets recording, random intervals, a rate change). Compares the VQF
  stages (which resample off-grid stamps, area-preserving) with running ``vqf`` directly on the
  raw samples with Ts = the median stamp difference ("naive"). The truth is taken at the true
  sampling instants, so stamp jitter counts as an error of the stamps.
* ``sweep``: tilt error of VQF settings around the package's defaults over the three robots.
* ``motion``: offline VQF with and without the link's acceleration from the encoders taken out
  of the accelerometer first (``deflect_cli.attitude.motion``), per smoothing window; the
  figures are in that module's docstring.

Run by hand (about 3 minutes on 2 cores; ``--duration`` shortens it)::

    .venv/bin/python benchmarks/attitude_accuracy.py [--section robots|sampling|sweep|motion|all]

Measured (seed 1, 40 s at 200 Hz, largest bend 5°; k = 0.0303 arm4, 0.00147 UR5, 0.00170
Panda; measured again on 2026-12-24 with the simulator's interval-mean IMU samples and its
BMI088 defaults: the earlier table predated those defaults, and the interval means moved
offline VQF's RMS by at most 0.01°). Tilt error RMS / p95 (deg); run time per 8000-sample
recording on this VM (noisy, one core): Madgwick ~1 ms, VQF ~3 ms, offline VQF ~7 ms.

=====  ==============  ===========  ===========  ===========  ===========
robot  IMU frame       Madgwick     Madgwick     VQF          offline VQF
                       β = 0.033    β = 0.02
=====  ==============  ===========  ===========  ===========  ===========
arm4   link2_imu       0.47 / 1.19  0.39 / 0.90  0.13 / 0.26  0.08 / 0.13
arm4   link3_imu       0.77 / 1.90  0.54 / 1.33  0.17 / 0.28  0.10 / 0.16
UR5    upper_arm_link  0.17 / 0.40  0.17 / 0.39  0.09 / 0.14  0.08 / 0.12
UR5    forearm_link    0.44 / 1.08  0.34 / 0.89  0.11 / 0.18  0.07 / 0.11
UR5    wrist_2_link    0.57 / 1.49  0.43 / 1.07  0.17 / 0.33  0.11 / 0.19
Panda  panda_link2     0.17 / 0.22  0.17 / 0.21  0.16 / 0.21  0.16 / 0.20
Panda  panda_link4     0.50 / 1.11  0.47 / 1.07  0.19 / 0.36  0.15 / 0.23
Panda  panda_link6     1.03 / 2.44  0.93 / 2.29  0.37 / 0.76  0.27 / 0.45
=====  ==============  ===========  ===========  ===========  ===========

With the earlier table's simulator (before its BMI088 defaults), not measured again: β = 0.02
was the sweep's best Madgwick gain pooled over the robots (0.48° RMS; 0.033: 0.57°,
0.01: 1.76°, the bias then wins), and causal VQF did not beat Madgwick where a link barely tilts
(Panda link2, UR5 upper arm); on Panda link2 its error was largest in the first seconds (0.67°
RMS over 0-2.5 s), while the initial gyro bias (1.3 °/s about z there) was integrated before
rest was first detected (after 1.5 s) and only then removed, with τ_acc = 3 s.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

import numpy as np
import vqf as vqf_package

from deflect_cli import quat
from deflect_cli.attitude.madgwick import MadgwickSettings, madgwick
from deflect_cli.attitude.vqf import VqfSettings, vqf, vqf_offline
from deflect_cli.kinematics import RobotModel
from deflect_cli.series import ImuSeries, PoseSeries, StreamCounts
from deflect_cli.simulate import (
    SimImu,
    SimulateSettings,
    Simulation,
    default_waypoints,
    simulate,
)

SHARED_URDF = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "urdf"


@dataclass(frozen=True)
class Robot:
    urdf: str  # a shipped name, a file of ../shared/data/urdf, or an example-robot-data path
    joints: tuple[str, ...]
    imus: tuple[str, ...]
    hold: tuple[tuple[str, float], ...] = ()


ROBOTS = {
    "arm4": Robot("arm4", ("link1_yaw_joint", "link2_pitch_joint", "link3_pitch_joint",
                           "link4_pitch_joint"), ("link2_imu", "link3_imu")),
    "ur5": Robot("ur5_robot.urdf", ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint",
                                    "wrist_1_joint", "wrist_2_joint", "wrist_3_joint"),
                 ("upper_arm_link", "forearm_link", "wrist_2_link")),
    # The 7 arm joints are the state; the fingers are held half open.
    "panda": Robot("panda.urdf", tuple(f"panda_joint{i}" for i in range(1, 8)),
                   ("panda_link2", "panda_link4", "panda_link6"),
                   (("panda_finger_joint1", 0.02), ("panda_finger_joint2", 0.02))),
}
ERD = {"ur5_robot.urdf": "ur_description/urdf/ur5_robot.urdf",
       "panda.urdf": "panda_description/urdf/panda.urdf"}

Stage = Callable[[ImuSeries], tuple[PoseSeries, StreamCounts]]
STAGES: dict[str, Stage] = {
    "madgwick b=0.033": lambda imu: madgwick(imu),
    "madgwick b=0.02": lambda imu: madgwick(imu, MadgwickSettings(gain=0.02)),  # sweep best
    "vqf": lambda imu: vqf(imu),
    "vqf_offline": lambda imu: vqf_offline(imu),
}


def urdf_path(name: str) -> str:
    if name == "arm4":
        return name
    if (SHARED_URDF / name).is_file():
        return str(SHARED_URDF / name)
    for f in metadata.files("example-robot-data") or []:
        if str(f).endswith(ERD[name]):
            return str(f.locate())
    raise SystemExit(f"{name}: neither in {SHARED_URDF} nor in example-robot-data")


def load_robot(spec: Robot) -> RobotModel:
    return RobotModel(urdf_path(spec.urdf), spec.joints, hold=dict(spec.hold))


def gain_for_bend(robot: RobotModel, bend_deg: float) -> float:
    """k such that max |k·g(θ)| over the default waypoints is ``bend_deg``."""
    gmax = max(float(np.max(np.abs(robot.gravity(np.asarray(w)))))
               for w in default_waypoints(robot))
    return float(np.radians(bend_deg) / gmax)


def true_orientations(robot: RobotModel, sim: Simulation, gain: float, stamp_ns: np.ndarray,
                      frame: str, start_ns: int) -> np.ndarray:
    """xyzw (T, 4): FK of θeff = θref + k·g(θref) at ``frame`` at the given instants."""
    assert sim.trajectory is not None
    theta, _, _ = sim.trajectory.evaluate((stamp_ns - start_ns).astype(np.float64) / 1e9)
    out = np.empty((theta.shape[0], 4))
    for i, th in enumerate(theta):
        out[i] = robot.frame_pose(th + gain * robot.gravity(th), frame)[1]
    return out


def tilt_error_deg(q_est: np.ndarray, q_true: np.ndarray) -> np.ndarray:
    """∠(R_estᵀ e_z, R_trueᵀ e_z) in degrees, (T,) for xyzw (T, 4) inputs."""
    ez = np.array([0.0, 0.0, 1.0])
    up_est = quat.rotate(quat.conj(q_est), ez)
    up_true = quat.rotate(quat.conj(q_true), ez)
    return np.degrees(np.arccos(np.clip(np.sum(up_est * up_true, axis=-1), -1.0, 1.0)))


def stats(err: np.ndarray) -> str:
    return (f"{np.sqrt(np.mean(err ** 2)):6.3f} {np.percentile(err, 95):6.3f} "
            f"{np.max(err):6.3f}")


def timed(stage: Stage, imu: ImuSeries, repeats: int = 3) -> tuple[PoseSeries, float]:
    """The stage's output and its best wall time (s) over ``repeats`` calls (noisy VM)."""
    best = np.inf
    poses = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        poses, _ = stage(imu)
        best = min(best, time.perf_counter() - t0)
    assert poses is not None
    return poses, best


def simulate_robot(name: str, duration: float, bend: float, seed: int, rate_hz: float = 200.0,
                   imus: tuple[str, ...] | None = None
                   ) -> tuple[RobotModel, Simulation, float, SimulateSettings]:
    spec = ROBOTS[name]
    robot = load_robot(spec)
    gain = gain_for_bend(robot, bend)
    # the gravity model only (no per-joint spread, no play): the truth below is θref + k·g
    settings = SimulateSettings(duration_s=duration, gain=gain, imu_rate_hz=rate_hz,
                                compliance_spread=0.0, backlash_deg=0.0)
    sims = [SimImu(f, f"/imu/{f}", f) for f in (imus or spec.imus)]
    sim = simulate(robot, "/joint_states", sims, [], settings, seed=seed)
    return robot, sim, gain, settings


def imu_streams(sim: Simulation) -> list[tuple[str, ImuSeries]]:
    return [(s.frame_id, s.series) for s in sim.streams if isinstance(s.series, ImuSeries)]


# ------------------------------------------------------------------------------- robots
def section_robots(args: argparse.Namespace) -> None:
    print(f"\n## robots: {args.duration:.0f} s at 200 Hz, largest bend {args.bend}°, "
          f"seed {args.seed}; tilt error (deg) RMS p95 max, run time (ms)")
    print(f"{'robot':6s} {'imu':15s} {'stage':17s} {'rms':>6s} {'p95':>6s} {'max':>6s} "
          f"{'ms':>7s}")
    warm = ImuSeries(np.arange(20, dtype=np.int64) * 5_000_000, np.zeros((20, 3)),
                     np.tile([0.0, 0.0, 9.81], (20, 1)))
    madgwick(warm)  # numba compile (or cache load) outside the timings
    for name in ROBOTS:
        robot, sim, gain, settings = simulate_robot(name, args.duration, args.bend, args.seed)
        print(f"# {name}: k = {gain:.5f}")
        for frame, imu in imu_streams(sim):
            truth = true_orientations(robot, sim, gain, imu.stamp_ns, frame, settings.start_ns)
            for label, stage in STAGES.items():
                poses, secs = timed(stage, imu)
                err = tilt_error_deg(poses.quat_xyzw, truth)
                print(f"{name:6s} {frame:15s} {label:17s} {stats(err)} {1e3 * secs:7.1f}")


# ----------------------------------------------------------------------------- sampling
def _pick(n_lattice: int, rng: np.random.Generator, steps: np.ndarray, p: np.ndarray
          ) -> np.ndarray:
    """Indices into the 1 ms lattice with intervals (in lattice steps) drawn from ``steps``."""
    dk = rng.choice(steps, size=n_lattice, p=p)
    idx = np.concatenate([[0], np.cumsum(dk)])
    return idx[idx < n_lattice]


def sampling_variants(n: int, rng: np.random.Generator
                      ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """name -> (lattice indices of the samples, stamp error in ns) on a 1 kHz lattice."""
    uniform = np.arange(0, n, 4)
    zero = np.zeros(uniform.shape, dtype=np.int64)
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {"uniform 4 ms": (uniform, zero)}
    for label, frac in (("1% missing", 0.01), ("10% missing", 0.10)):
        keep = rng.random(uniform.shape[0]) >= frac
        keep[0] = True
        out[label] = (uniform[keep], zero[keep])
    # x-io CSV: 3.2% of the intervals ¾·Ts, 0.07% 3·Ts (here 3 ms and 12 ms).
    i = _pick(n, rng, np.array([4, 3, 12]), np.array([0.9673, 0.032, 0.0007]))
    out["x-io-like (3/4 Ts, 3 Ts)"] = (i, np.zeros(i.shape, dtype=np.int64))
    # Phidgets: stamps jitter about the true instants (σ ≈ 0.15 ms), ~0.7% samples missing.
    keep = rng.random(uniform.shape[0]) >= 0.007
    keep[0] = True
    jit = np.round(rng.normal(0.0, 150_000.0, size=int(keep.sum()))).astype(np.int64)
    out["phidgets-like (jitter, 0.7% missing)"] = (uniform[keep], jit)
    i = _pick(n, rng, np.arange(2, 7), np.full(5, 0.2))
    out["random 2..6 ms"] = (i, np.zeros(i.shape, dtype=np.int64))
    i = _pick(n, rng, np.arange(1, 8), np.full(7, 1 / 7))
    out["random 1..7 ms"] = (i, np.zeros(i.shape, dtype=np.int64))
    half = n // 2
    i = np.concatenate([np.arange(0, half, 4), np.arange(half, n, 2)])
    out["4 ms then 2 ms"] = (i, np.zeros(i.shape, dtype=np.int64))
    return out


def _naive(imu: ImuSeries, offline: bool) -> np.ndarray:
    """vqf directly on the raw samples, Ts = median stamp difference (xyzw)."""
    ts = float(np.median(np.diff(imu.stamp_ns))) / 1e9
    if offline:
        out = vqf_package.offlineVQF(imu.gyro, imu.accel, None, ts)
    else:
        out = vqf_package.VQF(ts).updateBatch(imu.gyro, imu.accel)
    return quat.wxyz_to_xyzw(out["quat6D"])


def section_sampling(args: argparse.Namespace) -> None:
    print(f"\n## sampling: arm4 link3_imu simulated at 1 kHz for {args.duration:.0f} s, sampled "
          f"at ~250 Hz; tilt error (deg) RMS p95 max")
    robot, sim, gain, settings = simulate_robot("arm4", args.duration, args.bend, args.seed,
                                                rate_hz=1000.0, imus=("link3_imu",))
    (frame, full), = imu_streams(sim)
    truth_full = true_orientations(robot, sim, gain, full.stamp_ns, frame, settings.start_ns)
    rng = np.random.default_rng(args.seed)
    print(f"{'sampling':38s} {'irreg%':>6s} {'stage':22s} {'rms':>6s} {'p95':>6s} {'max':>6s}")
    for label, (idx, jitter) in sampling_variants(len(full), rng).items():
        stamp = full.stamp_ns[idx] + jitter
        imu = ImuSeries(stamp, full.gyro[idx], full.accel[idx])
        truth = truth_full[idx]
        d = np.diff(stamp).astype(np.float64)
        irregular = 100.0 * float(np.mean(np.abs(d / np.median(d) - 1.0) > 0.5))
        rows: list[tuple[str, np.ndarray]] = [
            ("madgwick b=0.033", madgwick(imu)[0].quat_xyzw)]
        for off in (False, True):
            name = "vqf_offline" if off else "vqf"
            try:
                rows.append((f"{name} (stage)", (vqf_offline if off else vqf)(imu)[0].quat_xyzw))
            except ValueError as err:
                print(f"{label:38s} {irregular:6.1f} {name + ' (stage)':22s} refused: {err}")
            rows.append((f"{name} (naive Ts=med)", _naive(imu, off)))
        for stage, q in rows:
            print(f"{label:38s} {irregular:6.1f} {stage:22s} {stats(tilt_error_deg(q, truth))}")


# -------------------------------------------------------------------------------- sweep
SWEEP = {
    "defaults": VqfSettings(),
    "tau_acc 1.5": VqfSettings(tau_acc_s=1.5),
    "tau_acc 6": VqfSettings(tau_acc_s=6.0),
    "bias_forgetting 10": VqfSettings(bias_forgetting_time_s=10.0),
    "bias_forgetting 30": VqfSettings(bias_forgetting_time_s=30.0),
    "bias_forgetting 300": VqfSettings(bias_forgetting_time_s=300.0),
    "bias_sigma_motion 0.05": VqfSettings(bias_sigma_motion_deg_s=0.05),
    "bias_sigma_motion 0.2": VqfSettings(bias_sigma_motion_deg_s=0.2),
    "no motion bias": VqfSettings(motion_bias_est=False),
    "no rest bias": VqfSettings(rest_bias_est=False),
}
MADGWICK_GAINS = (0.005, 0.01, 0.02, 0.033, 0.05, 0.1)


def section_sweep(args: argparse.Namespace) -> None:
    print("\n## sweep: RMS tilt error (deg) per setting; a cell pools the robot's IMUs, 'all' "
          "pools every IMU")
    sq: dict[tuple[str, str], list[float]] = {}  # (setting, column) -> mean squared errors

    def add(setting: str, stage: str, robot: str, err: np.ndarray) -> None:
        for col in (f"{stage}@{robot}", f"{stage}@all"):
            sq.setdefault((setting, col), []).append(float(np.mean(err ** 2)))

    for name in ROBOTS:
        robot, sim, gain, settings = simulate_robot(name, args.duration, args.bend, args.seed)
        for frame, imu in imu_streams(sim):
            truth = true_orientations(robot, sim, gain, imu.stamp_ns, frame, settings.start_ns)
            for label, s in SWEEP.items():
                for stage in (vqf, vqf_offline):
                    add(label, stage.__name__, name,
                        tilt_error_deg(stage(imu, s)[0].quat_xyzw, truth))
            for beta in MADGWICK_GAINS:
                q = madgwick(imu, MadgwickSettings(gain=beta))[0].quat_xyzw
                add(f"beta {beta}", "madgwick", name, tilt_error_deg(q, truth))

    robots = [*ROBOTS, "all"]
    for stages, labels in ((("vqf", "vqf_offline"), list(SWEEP)),
                           (("madgwick",), [f"beta {b}" for b in MADGWICK_GAINS])):
        cols = [f"{st}@{r}" for st in stages for r in robots]
        print(f"{'setting':24s} " + " ".join(f"{c:>17s}" for c in cols))
        for label in labels:
            vals = [np.sqrt(np.mean(sq[(label, c)])) for c in cols]
            print(f"{label:24s} " + " ".join(f"{v:17.3f}" for v in vals))


# ------------------------------------------------------------------------------- motion
def section_motion(args: argparse.Namespace) -> None:
    """Offline VQF with the rest stage, on the accelerometer as read and with the link's
    acceleration from the (noisy, 50 Hz) encoders taken out (deflect_cli.attitude.motion), per
    Savitzky–Golay window."""
    from deflect_cli.attitude.motion import (
        MotionSettings,
        compensated,
        frame_acceleration,
        reference_motion,
    )
    from deflect_cli.attitude.rest import rest_corrected
    from deflect_cli.series import JointStateSeries

    windows = (0.1, 0.3, 0.6)
    print(f"\n## motion: offline VQF + rest tilt, tilt error RMS (deg); {args.duration:.0f} s, "
          f"seeds {args.seed} and {args.seed + 1}")
    print(f"{'robot':6s} {'seed':>4s} {'imu':15s} {'as read':>8s} "
          + " ".join(f"{f'{w:g} s':>8s}" for w in windows))
    for name in ROBOTS:
        for seed in (args.seed, args.seed + 1):
            robot, sim, gain, settings = simulate_robot(name, args.duration, args.bend, seed)
            ref = next(s.series for s in sim.streams if s.topic == "/joint_states")
            assert isinstance(ref, JointStateSeries)
            motions = [reference_motion(ref, robot.joints, MotionSettings(window_s=w))
                       for w in windows]
            for frame, imu in imu_streams(sim):
                truth = true_orientations(robot, sim, gain, imu.stamp_ns, frame,
                                          settings.start_ns)
                cells = []
                for motion in (None, *motions):
                    s = imu
                    if motion is not None:
                        s = compensated(imu, frame_acceleration(robot, motion, frame,
                                                                imu.stamp_ns)[0])
                    pose, _ = rest_corrected(s, vqf_offline(s)[0])
                    err = tilt_error_deg(pose.quat_xyzw, truth)
                    cells.append(f"{np.sqrt(np.mean(err ** 2)):8.3f}")
                print(f"{name:6s} {seed:4d} {frame:15s} " + " ".join(cells))


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--section", choices=("robots", "sampling", "sweep", "motion", "all"),
                    default="all")
    ap.add_argument("--duration", type=float, default=40.0, help="simulated seconds")
    ap.add_argument("--bend", type=float, default=5.0, help="largest bend (deg) -> gain k")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    if args.section in ("robots", "all"):
        section_robots(args)
    if args.section in ("sampling", "all"):
        section_sampling(args)
    if args.section in ("sweep", "all"):
        section_sweep(args)
    if args.section in ("motion", "all"):
        section_motion(args)


if __name__ == "__main__":
    main()
