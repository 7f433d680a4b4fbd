"""Run time of a calibration (deflect_cli.calibration.calibrate) on 40 s simulated recordings:
arm4 with 2 IMUs and an end-effector marker, UR5 with 3 IMUs — and where the time goes.

Run by hand (never a test): ``.venv/bin/python benchmarks/bench_calibrate.py [--repeats 5]``.
The recordings are built once (simulator defaults, 5° IMU mounting errors, 20 ms clock
offset, vqf_offline); their preparation is timed apart. Figures are medians of the repeats;
single-threaded BLAS so that they are one core's. Target: a calibration under 10 s.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import argparse  # noqa: E402
import cProfile  # noqa: E402
import platform  # noqa: E402
import pstats  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from deflect_cli.attitude.vqf import vqf_offline  # noqa: E402
from deflect_cli.calibration import (  # noqa: E402
    ImuRecording,
    MarkerRecording,
    Recording,
    calibrate,
)
from deflect_cli.kinematics import RobotModel  # noqa: E402
from deflect_cli.series import ImuSeries, PoseSeries  # noqa: E402
from deflect_cli.simulate import SimImu, SimMarker, SimulateSettings, simulate  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
UR5 = ROOT.parent / "shared" / "data" / "urdf" / "ur5_robot.urdf"
UR5_JOINTS = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint",
              "wrist_2_joint", "wrist_3_joint")
ARM4_JOINTS = ("link1_yaw_joint", "link2_pitch_joint", "link3_pitch_joint", "link4_pitch_joint")
PHASES = (  # calibration.py functions whose cumulative time is a phase
    ("_prepare", "setup: data checks, g(θref) per tick (Pinocchio), IMU series"),
    ("_solve", "least-squares fits (residuals + Jacobians + trust-region steps)"),
    ("evaluate", "  of which: residuals and Jacobians (FK, tilt, markers)"),
    ("estimate_noise", "noise from the residuals (σ, κ, λ, Σ)"),
    ("_determine", "the undetermined rule (covariances, jackknife)"),
    ("_covariance", "  covariances with their jackknife (rule and final)"),
)


def build(robot: RobotModel, imu_frames: list[str], marker_frames: list[str]
          ) -> tuple[Recording, dict]:
    """A 40 s recording as the pipeline would hand it over (ticks: the marker's stamps when
    there is a marker, else the encoders'), and the simulator's truth."""
    imus = [SimImu(f"imu_{f}", f"/imu/{f}", f) for f in imu_frames]
    mks = [SimMarker(f"mk_{f}", f"/marker/{f}", f) for f in marker_frames]
    settings = SimulateSettings(duration_s=40.0, imu_mount_error_deg=5.0,
                                imu_time_offset_s=0.02, marker_position_noise=0.003)
    sim = simulate(robot, "/joint_states", imus, mks, settings, seed=1)
    by = {s.topic: s for s in sim.streams}
    js = by["/joint_states"].series
    theta = np.unwrap(js.position, axis=0)
    stamps = js.stamp_ns
    if mks:
        gt = by[f"/ground_truth/{mks[0].name}"].series
        st = gt.stamp_ns[(gt.stamp_ns >= stamps[0]) & (gt.stamp_ns <= stamps[-1])]
        theta = np.stack([np.interp(st.astype(float), stamps.astype(float), theta[:, j])
                          for j in range(robot.m)], axis=1)
        stamps = st
    irs = []
    for imu in imus:
        series = by[imu.topic].series
        assert isinstance(series, ImuSeries)
        pose, _ = vqf_offline(series)
        irs.append(ImuRecording(imu.name, imu.frame, pose.stamp_ns, pose.quat_xyzw))
    mrs = []
    for mk in mks:
        series = by[mk.topic].series
        assert isinstance(series, PoseSeries)
        pos = np.full((len(stamps), 3), np.nan)
        idx = np.searchsorted(stamps, series.stamp_ns)
        ok = idx < len(stamps)
        ok[ok] &= stamps[idx[ok]] == series.stamp_ns[ok]
        pos[idx[ok]] = series.position[ok]
        mrs.append(MarkerRecording(mk.name, mk.frame, pos))
    return Recording(stamps, theta, irs, mrs), sim.truth_parameters


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--profile-lines", type=int, default=12)
    args = ap.parse_args()
    print(f"python {platform.python_version()}, numpy {np.__version__}, "
          f"{platform.machine()}, {os.cpu_count()} cores (BLAS single-threaded)")
    cases = [("arm4: 2 IMUs + marker", "arm4", ARM4_JOINTS, ["link2_imu", "link3_imu"],
              ["grasp_point"])]
    if UR5.exists():
        cases.append(("UR5: 3 IMUs", str(UR5), UR5_JOINTS,
                      ["upper_arm_link", "forearm_link", "wrist_1_link"], []))
    else:
        print(f"(UR5 skipped: {UR5} is absent)")
    for label, urdf, joints, imus, mks in cases:
        robot = RobotModel(urdf, joints)
        t0 = time.perf_counter()
        rec, truth = build(robot, imus, mks)
        t_build = time.perf_counter() - t0
        calibrate(robot, rec)  # warm-up: numba's FK kernel from its cache, imports
        times = []
        res = None
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            res = calibrate(robot, rec)
            times.append(time.perf_counter() - t0)
        assert res is not None
        k = truth["gain"]
        worst_mount = max(
            np.degrees((Rotation.from_quat(truth["imus"][n]["mount_quat_xyzw"]).inv()
                        * Rotation.from_quat(q)).magnitude()) for n, q in res.mount.items())
        print(f"\n{label}: {len(rec.stamp_ns)} ticks, {sum(len(i.stamp_ns) for i in rec.imus)}"
              f" IMU samples; recording built in {t_build:.1f} s (simulate + vqf_offline)")
        print(f"  calibrate: median {statistics.median(times):.2f} s over {args.repeats} "
              f"(min {min(times):.2f}, max {max(times):.2f}); {res.iterations} iterations, "
              f"{res.evaluations} residual evaluations")
        print(f"  worst mount error {worst_mount:.3f}°; compliance/k: "
              + ", ".join(f"{j}={c / k:.3f}" for j, c in res.compliance.items()
                          if res.is_determined(f"robot.compliance.{j}")))
        prof = cProfile.Profile()
        prof.enable()
        calibrate(robot, rec)
        prof.disable()
        st = pstats.Stats(prof)
        stats = st.stats  # type: ignore[attr-defined]
        total = sum(v[2] for v in stats.values())
        print(f"  by phase (one run under cProfile, {total:.2f} s; phases nest: the rule "
              "includes its jackknife):")
        for func, what in PHASES:
            cum = sum(v[3] for (f, _, fn), v in stats.items()
                      if fn == func and f.endswith("calibration.py"))
            print(f"    {cum:6.3f} s {100 * cum / total:5.1f} %  {what}")
        print("  by function (own time):")
        rows = sorted(stats.items(), key=lambda kv: kv[1][2], reverse=True)
        for (file, line, func), (_, ncalls, tottime, _cum, _) in rows[:args.profile_lines]:
            where = f"{Path(file).name}:{line}({func})"
            print(f"    {tottime:6.3f} s {100 * tottime / total:5.1f} %  {ncalls:6d} calls  "
                  f"{where}")


if __name__ == "__main__":
    main()
