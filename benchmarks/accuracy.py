"""How accurate is deflect at its defaults on realistic simulated recordings of three robots?

The README's accuracy table comes from this script, and deflect's defaults were chosen with it
(DESIGN.md: the defaults are the settings that measure best on simulations). For each robot —
the sample arm, UR5 and Panda (the URDFs of ../shared/data, or of the example-robot-data
package) — it simulates recordings with `deflect simulate`'s defaults (bends of ``max_bend_deg``
= 5°, a BMI088-like IMU, markers with dropouts) with IMUs on two or three links and an
end-effector marker of 1, 3 or 10 mm precision, and runs the filter:

* ``imus``: the IMUs only (the marker scored as truth, never fused);
* ``imus+marker``: the IMUs and the marker, fused with its true precision.

It prints, per robot, scenario and marker precision (mean over seeds): each joint's RMS error
against the simulator's true θeff (deg), the end-effector error (mm) and its ratio to naive
FK's, and the 95% intervals' coverage of the IMU-resolved joints. ``--set KEY=VALUE`` tries
other settings (the same keys as `deflect run --set`).

    .venv/bin/python benchmarks/accuracy.py [--seeds 2] [--duration 40] [--set KEY=VALUE ...]
"""

from __future__ import annotations

import argparse
import concurrent.futures
import multiprocessing
import tempfile
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHARED_URDF = ROOT.parent / "shared" / "data" / "urdf"

ROBOTS: dict[str, dict[str, Any]] = {
    "arm4": {"urdf": "arm4",
             "joints": ["link1_yaw_joint", "link2_pitch_joint", "link3_pitch_joint",
                        "link4_pitch_joint"],
             "imus": ["link2_imu", "link3_imu"], "ee": "grasp_point"},
    "ur5": {"urdf": ("ur5_robot.urdf", "ur_description/urdf/ur5_robot.urdf"),
            "joints": ["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint",
                       "wrist_1_joint", "wrist_2_joint", "wrist_3_joint"],
            "imus": ["upper_arm_link", "forearm_link", "wrist_2_link"], "ee": "tool0"},
    "panda": {"urdf": ("panda.urdf", "panda_description/urdf/panda.urdf"),
              "joints": [f"panda_joint{i}" for i in range(1, 8)],
              "hold": {"panda_finger_joint1": 0.02, "panda_finger_joint2": 0.02},
              "imus": ["panda_link2", "panda_link4", "panda_link6"], "ee": "panda_hand"},
}


def urdf_path(spec: Any) -> str:
    if isinstance(spec, str):
        return spec
    shared, erd = spec
    if (SHARED_URDF / shared).is_file():
        return str(SHARED_URDF / shared)
    for f in metadata.files("example-robot-data") or []:
        if str(f).endswith(erd):
            return str(f.locate())
    raise SystemExit(f"no URDF for {shared}: ../shared/data or example-robot-data needed")


def config_tree(name: str, marker_mm: float, duration: float) -> dict[str, Any]:
    r = ROBOTS[name]
    robot: dict[str, Any] = {"urdf": urdf_path(r["urdf"]), "joints": r["joints"]}
    if "hold" in r:
        robot["hold"] = r["hold"]
    var = (marker_mm * 1e-3) ** 2
    return {
        "robot": robot,
        "reference": {"topic": "/joint_states"},
        "imu": [{"name": f"imu{i}", "topic": f"/imu/imu{i}", "frame": f}
                for i, f in enumerate(r["imus"])],
        "marker": [{"name": "ee", "topic": "/marker/ee", "frame": r["ee"],
                    "covariance": [var, var, var]}],
        "report": {"frames": [r["ee"]], "plots": False},
        "simulate": {"duration_s": duration, "marker_position_noise": marker_mm * 1e-3},
    }


def evaluate(name: str, marker_mm: float, seed: int, duration: float,
             overrides: list[tuple[str, Any]], folder: str) -> list[dict[str, Any]]:
    """One recording: simulate, then score each scenario. A module-level function for the
    process pool."""
    from deflect_cli.angles import wrap
    from deflect_cli.config import build_config
    from deflect_cli.filter import resolved_joints
    from deflect_cli.pipeline import prepare, run_filter
    from deflect_cli.pipeline.compare import MethodResult, score
    from deflect_cli.pipeline.run import build_terms
    from deflect_cli.pipeline.simulate import simulate, write_simulation

    tree = config_tree(name, marker_mm, duration)
    names = {f"imu.imu{i}." for i in range(len(ROBOTS[name]["imus"]))}
    overrides = [(k, v) for k, v in overrides
                 if not k.startswith("imu.") or any(k.startswith(n) for n in names)]
    base = build_config(tree, overrides=overrides)
    log = Path(folder) / f"{name}_{marker_mm:g}mm_{seed}.mcap"
    write_simulation(simulate(base, seed=seed), log)
    rows = []
    for scenario, role in (("imus", "truth"), ("imus+marker", "observe")):
        cfg = base.with_overrides([("marker.ee.role", role)])
        inputs = prepare(cfg, log, truth=True)
        res = run_filter(cfg, inputs)
        truth = inputs.truth_joints
        assert truth is not None
        err = np.degrees(np.abs(wrap(res.mean - truth)))
        mine = score(inputs, [MethodResult("filter", res.mean, None, res.lo, res.hi,
                                           cfg.filter.level)])
        # the joints the IMUs alone resolve: the "IMU-observed" ones
        imu_cfg = base.with_overrides([("marker.ee.role", "truth")])
        terms = build_terms(imu_cfg, inputs.robot)
        first = [inputs.table.obs[t.name][np.flatnonzero(
            ~np.isnan(inputs.table.obs[t.name]).any(axis=1))[0]] for t in terms]
        by_imu = resolved_joints(inputs.robot, terms, inputs.reference_held[0], first,
                                 np.random.default_rng(0))
        row: dict[str, Any] = {"robot": name, "marker_mm": marker_mm, "seed": seed,
                               "scenario": scenario}
        for k, j in enumerate(inputs.robot.joints):
            row[f"{j}_rms"] = float(np.sqrt(np.nanmean(err[:, k] ** 2)))
            row[f"{j}_cov"] = float(mine[f"{j}_coverage_95"].iloc[0])
            row[f"{j}_imu"] = bool(by_imu[k])
        # the end effector against FK of the true joints (not the marker, which is noisy)
        fk = inputs.robot.batched_fk([ROBOTS[name]["ee"]])
        ok = np.isfinite(truth).all(axis=1)
        p_true = fk(truth[ok])[0][:, 0]
        row["ee_mm"] = float(np.mean(np.linalg.norm(fk(wrap(res.mean[ok]))[0][:, 0] - p_true,
                                                    axis=1)) * 1e3)
        row["naive_mm"] = float(np.mean(np.linalg.norm(
            fk(inputs.reference_held[ok])[0][:, 0] - p_true, axis=1)) * 1e3)
        row["low_ess"] = res.low_ess_steps / max(res.steps, 1)
        first2s = (inputs.table.stamp_ns - inputs.table.stamp_ns[0]) < 2e9
        inside = np.mod(truth - res.lo, 2 * np.pi) <= (res.hi - res.lo) + 1e-12
        row["cov_first2s"] = float(np.mean(inside[first2s][:, by_imu]))
        rows.append(row)
    return rows


def main() -> None:
    from deflect_cli.config import parse_value

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--duration", type=float, default=40.0)
    ap.add_argument("--markers", default="1,3,10", help="marker precisions (mm)")
    ap.add_argument("--robots", default="arm4,ur5,panda")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--imu-set", dest="imu_overrides", action="append", default=[],
                    metavar="KEY=VALUE", help="set an [[imu]] key for every IMU, e.g. bingham=...")
    args = ap.parse_args()
    overrides = [(s.split("=", 1)[0], parse_value(s.split("=", 1)[1])) for s in args.overrides]
    for s in args.imu_overrides:
        k, v = s.split("=", 1)
        overrides += [(f"imu.imu{i}.{k}", parse_value(v)) for i in range(3)]
    jobs = [(r, float(mm), s) for r in args.robots.split(",")
            for mm in args.markers.split(",") for s in range(1, args.seeds + 1)]
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        ctx = multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(args.workers, mp_context=ctx) as pool:
            futures = [pool.submit(evaluate, r, mm, s, args.duration, overrides, tmp)
                       for r, mm, s in jobs]
            for f in concurrent.futures.as_completed(futures):
                rows += f.result()
    import pandas as pd

    t = pd.DataFrame(rows)
    print(f"settings: {args.overrides or 'defaults'}; {args.seeds} seeds x {args.duration:g} s")
    for robot in args.robots.split(","):
        joints = ROBOTS[robot]["joints"]
        sub = t[t["robot"] == robot]
        print(f"\n{robot}: joint RMS (deg; * = IMU-resolved), end effector (mm, ratio to "
              "naive FK), coverage of the IMU-resolved joints (all ticks / first 2 s)")
        for (scenario, mm), g in sub.groupby(["scenario", "marker_mm"], sort=False):
            imu = [bool(g[f"{j}_imu"].iloc[0]) for j in joints]
            rms = " ".join(f"{g[f'{j}_rms'].mean():5.2f}{'*' if i else ' '}"
                           for j, i in zip(joints, imu, strict=True))
            cov = np.mean([g[f"{j}_cov"].mean() for j, i in zip(joints, imu, strict=True)
                           if i]) if any(imu) else float("nan")
            print(f"  {scenario:12s} {mm:4g} mm  {rms}  ee {g['ee_mm'].mean():5.2f} "
                  f"({g['ee_mm'].mean() / g['naive_mm'].mean():.3f})  cov {cov:.2f} / "
                  f"{g['cov_first2s'].mean():.2f}  lowESS {g['low_ess'].mean():.2f}")


if __name__ == "__main__":
    main()
