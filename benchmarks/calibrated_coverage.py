"""Do the 95 % intervals of a calibrated run mean 95 %? (issue 10: between 90 % and 99 % of the
ticks for each fused-observed joint, 5 simulated seeds.)

For each robot of ``accuracy.py`` and each seed: simulate a recording whose IMUs sit
``--mount-deg`` off their frames about random axes and whose IMU clock lags ``--offset-s``
(the config not knowing either), with an end-effector marker of ``--marker-mm`` fused; fit
`deflect calibrate`'s fragment from that recording (mounts, time offsets, compliances, plays,
and the noise levels: each IMU's Bingham λ and the marker's covariance, each encoder's κw and
each IMU's slow tilt error state); run the filter with the
fragment overlaid; score each joint the filter samples against the simulator's true θeff:
RMS error, the interval's mean half-width, and how often the interval holds the truth.

    .venv/bin/python benchmarks/calibrated_coverage.py [--seeds 5] [--robots arm4,ur5,panda]
        [--marker-mm 3] [--set KEY=VALUE ...] [--imu-set KEY=VALUE ...] [--true-accel-bias]
        [--mount-widening]

``--set`` overrides are applied to the calibrated run (the same keys as `deflect run --set`);
``--imu-set KEY=VALUE`` sets an ``[[imu]]`` key for every IMU of the robot;
``--true-accel-bias`` (a diagnostic) gives calibrate and the run each IMU's true
accelerometer bias; ``--mount-widening`` (a diagnostic) widens each tick's interval by the
spread the fitted mounts' standard errors give the estimate, carried through the filter
(central differences; 6 more filter runs per IMU). Prints a table per robot, each joint's
coverage over the seeds together, and the worst and best coverage over every seed and joint.

Beside each joint's coverage over the seeds it prints how often a *perfect* 95 % interval
would land within 90–99 % over as many recordings (:func:`perfect_interval_in_band`): the
joint's errors measured here are split into a bias per recording and a slow part within one
(its sd and correlation time), and an interval that holds exactly 95 % of such errors over
all recordings is scored on five of them, many times. A joint whose error is mostly a bias
per recording is within the band by chance: that is the criterion's own resolution.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import multiprocessing
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from accuracy import config_tree


def evaluate(name: str, seed: int, marker_mm: float, mount_deg: float, offset_s: float,
             duration: float, overrides: list[str], folder: str,
             true_accel_bias: bool = False, mount_widening: bool = False) -> dict[str, Any]:
    """One seed of one robot: simulate, calibrate, run, score (a process-pool job)."""
    import tomli_w

    from deflect_cli import pipeline
    from deflect_cli.angles import wrap
    from deflect_cli.calibration import _autocorrelation_time
    from deflect_cli.config import build_config, load_config
    from deflect_cli.pipeline.calibrate import calibrate_logs
    from deflect_cli.pipeline.simulate import read_truth, simulate, write_simulation
    from deflect_cli.report.calibration import write_calibration

    tree = config_tree(name, marker_mm, duration)
    tree["marker"][0]["role"] = "observe"
    tree["report"] = {"plots": False, "mcap": False}
    work = Path(folder) / f"{name}_{seed}"
    work.mkdir()
    bad = dict(tree, simulate=dict(tree["simulate"], imu_mount_error_deg=mount_deg,
                                   imu_time_offset_s=offset_s))
    log = work / "rec.mcap"
    write_simulation(simulate(build_config(bad), seed=seed), log)
    if true_accel_bias:  # a diagnostic: what knowing the accelerometers' biases would give
        biases = read_truth(log)["imus"]  # type: ignore[index]
        tree["imu"] = [dict(i, accel_bias=biases[i["name"]]["accel_bias_m_s2"])
                       for i in tree["imu"]]
    (work / "config.toml").write_text(tomli_w.dumps(tree))
    calibrated = calibrate_logs(load_config(work / "config.toml"), [str(log)])
    write_calibration(calibrated, work / "cal", plots=False, fmt="png")
    expanded = []  # "imu.*.KEY=V": the key for every IMU of this robot
    for o in overrides:
        if o.startswith("imu.*."):
            expanded += [o.replace("imu.*.", f"imu.{i['name']}.", 1) for i in tree["imu"]]
        else:
            expanded.append(o)
    overrides = expanded
    cfg = load_config(work / "config.toml", overrides=overrides,
                      calibration=work / "cal" / "calibration.toml")
    inputs = pipeline.prepare(cfg, log, truth=True)
    res = pipeline.run_filter(cfg, inputs)
    truth = inputs.truth_joints
    assert truth is not None
    sampled = np.asarray(res.resolved)
    # the calibration's own errors: each mount against the true one (deg), each fitted
    # compliance against the truth (ratio)
    from scipy.spatial.transform import Rotation

    true = read_truth(log)
    assert true is not None
    fit = calibrated.result
    mount_err = {n: float(np.degrees((Rotation.from_quat(t["mount_quat_xyzw"]).inv()
                                      * Rotation.from_quat(fit.mount[n])).magnitude()))
                 for n, t in true["imus"].items()}
    compliance = {j: fit.compliance[j] / true["compliance"][j] for j in fit.compliance
                  if fit.is_determined(f"robot.compliance.{j}") and true["compliance"].get(j)}
    lo, hi = res.lo, res.hi
    if mount_widening:
        sd = _mount_spread(cfg, work, log, fit, overrides)
        z = 1.959963984540054  # the 95 % interval's half-width in standard deviations
        lo = res.mean - np.sqrt((res.mean - lo) ** 2 + (z * sd) ** 2)
        hi = res.mean + np.sqrt((hi - res.mean) ** 2 + (z * sd) ** 2)
    ok = np.isfinite(truth).all(axis=1)  # ticks with a true value to score
    inside = (np.mod(truth - lo, 2 * np.pi) <= (hi - lo) + 1e-12)[ok]
    # the factor by which each interval would have to be scaled about the mean to hold the
    # truth at 95 % of the ticks (1: as wide as needed; below 1: wider than needed)
    err = wrap(truth - res.mean)[ok]
    side = np.where(err > 0, (hi - res.mean)[ok], (res.mean - lo)[ok])
    need = np.abs(err) / np.maximum(side, 1e-12)
    return {"robot": name, "seed": seed, "joints": list(inputs.robot.joints),
            "sampled": sampled, "bias_deg": np.degrees(err.mean(axis=0)),
            "within_sd_deg": np.degrees(err.std(axis=0)),
            # the integrated autocorrelation time calibrate weighs its residuals by (ticks)
            "tau_ticks": np.array([_autocorrelation_time([err[:, k:k + 1]])
                                   for k in range(err.shape[1])]),
            "ticks": int(err.shape[0]),
            "rms_deg": np.degrees(np.sqrt(np.nanmean(wrap(res.mean - truth) ** 2, axis=0))),
            "half_width_deg": np.degrees(np.mean(hi - lo, axis=0)) / 2,
            "coverage": inside.mean(axis=0), "mount_err_deg": mount_err,
            "scale_needed": np.quantile(need, 0.95, axis=0),
            "compliance_ratio": compliance}


def perfect_interval_in_band(bias_sd: float, within_sd: float, tau: float, ticks: int,
                             recordings: int, rng: np.random.Generator,
                             trials: int = 2000) -> float:
    """How often a perfect 95 % interval would hold the truth on 90–99 % of the ticks of
    ``recordings`` recordings together: the error a bias per recording, N(0, bias_sd²), plus
    a Gauss–Markov part of sd ``within_sd`` and correlation time ``tau`` ticks (the structure
    the calibrated runs' errors show), the interval ±1.96·√(bias_sd² + within_sd²) about the
    truth — exactly 95 % over recordings. A joint whose error is mostly a per-recording bias
    is in the band by luck, with five recordings, even for that interval."""
    rho = float(np.exp(-1.0 / max(tau, 1e-9)))
    hw = 1.959963984540054 * np.hypot(bias_sd, within_sd)
    n = trials * recordings
    w = rng.standard_normal(n) * within_sd
    b = rng.standard_normal(n) * bias_sd
    inside = np.zeros(n)
    step = within_sd * np.sqrt(1.0 - rho * rho)
    for _ in range(ticks):
        inside += np.abs(b + w) < hw
        w = rho * w + step * rng.standard_normal(n)
    cov = (inside / ticks).reshape(trials, recordings).mean(axis=1)
    return float(np.mean((cov >= 0.90) & (cov <= 0.99)))


def _mount_spread(cfg: Any, work: Path, log: Path, fit: Any, overrides: list[str]) -> np.ndarray:
    """Each tick's and joint's standard deviation (rad) of the calibrated run's estimate due to
    the fitted mounts' standard errors, carried through the filter itself: central differences
    at ±3 standard errors about each IMU axis, the axes taken as independent."""
    import json

    from scipy.spatial.transform import Rotation

    from deflect_cli import pipeline
    from deflect_cli.angles import wrap
    from deflect_cli.config import load_config

    var: np.ndarray | None = None
    for imu in cfg.imu:
        se = np.radians(np.asarray(fit.mount_se_deg.get(imu.name, np.full(3, np.nan))))
        mount = Rotation.from_quat(imu.mount)
        for axis in np.flatnonzero(np.isfinite(se)):
            means = []
            for sign in (3.0, -3.0):
                q = (mount * Rotation.from_rotvec(sign * se[axis] * np.eye(3)[axis])).as_quat()
                moved = load_config(work / "config.toml", calibration=work / "cal" /
                                    "calibration.toml", overrides=[
                                        *overrides,
                                        f"imu.{imu.name}.mount={json.dumps(q.tolist())}"])
                means.append(pipeline.run_filter(moved, pipeline.prepare(moved, log)).mean)
            d2 = (wrap(means[0] - means[1]) / 6.0) ** 2
            var = d2 if var is None else var + d2
    assert var is not None
    return np.sqrt(var)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--robots", default="arm4,ur5,panda")
    ap.add_argument("--marker-mm", type=float, default=3.0)
    ap.add_argument("--mount-deg", type=float, default=5.0)
    ap.add_argument("--offset-s", type=float, default=0.02)
    ap.add_argument("--duration", type=float, default=40.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--imu-set", dest="imu_overrides", action="append", default=[],
                    metavar="KEY=VALUE", help="set an [[imu]] key for every IMU, e.g. "
                    "tilt_bias_deg=0.1")
    ap.add_argument("--true-accel-bias", action="store_true",
                    help="a diagnostic: calibrate and run with each IMU's true accelerometer "
                    "bias set (imu.NAME.accel_bias)")
    ap.add_argument("--mount-widening", action="store_true",
                    help="a diagnostic: widen each interval by the spread the fitted mounts' "
                    "standard errors give the estimate (6 more filter runs per IMU)")
    args = ap.parse_args()
    robots = args.robots.split(",")
    jobs = [(r, s) for r in robots for s in range(1, args.seeds + 1)]
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        ctx = multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(args.workers, mp_context=ctx) as pool:
            futures = [pool.submit(evaluate, r, s, args.marker_mm, args.mount_deg,
                                   args.offset_s, args.duration,
                                   args.overrides + [f"imu.*.{o}" for o in args.imu_overrides],
                                   tmp, args.true_accel_bias, args.mount_widening)
                       for r, s in jobs]
            for f in concurrent.futures.as_completed(futures):
                rows.append(f.result())
    print(f"{args.mount_deg:g}° mounts, {args.offset_s * 1e3:g} ms IMU offset, "
          f"{args.marker_mm:g} mm marker fused, calibrated from the recording itself; "
          f"{args.seeds} seeds x {args.duration:g} s; settings: "
          f"{args.overrides + args.imu_overrides or 'defaults'}"
          + (" (true accelerometer biases)" if args.true_accel_bias else "")
          + (" (intervals widened by the mounts' standard errors)" if args.mount_widening
             else ""))
    every = []
    rms_all = []
    pooled_all: list[float] = []
    chance_all: list[float] = []
    for robot in robots:
        mine = sorted((r for r in rows if r["robot"] == robot), key=lambda r: r["seed"])
        joints = mine[0]["joints"]
        print(f"\n{robot}: per sampled joint, coverage of the 95 % interval (RMS error, "
              "interval half-width, deg; the scale the interval would need for 95 %)")
        for r in mine:
            cells = [f"{j}: {r['coverage'][k]:.3f} ({r['rms_deg'][k]:.2f}, "
                     f"{r['half_width_deg'][k]:.2f}, x{r['scale_needed'][k]:.2f})"
                     for k, j in enumerate(joints) if r["sampled"][k]]
            every += [float(r["coverage"][k]) for k in range(len(joints)) if r["sampled"][k]]
            rms_all += [float(r["rms_deg"][k]) for k in range(len(joints)) if r["sampled"][k]]
            print(f"  seed {r['seed']}  " + "; ".join(cells))
            print("          calibration: mounts off by "
                  + ", ".join(f"{n} {e:.2f}°" for n, e in r["mount_err_deg"].items())
                  + "; fitted/true compliance "
                  + ", ".join(f"{j} {c:.2f}" for j, c in r["compliance_ratio"].items()))
        # over the seeds together (the recordings are of equal length): a calibration's error
        # is a bias per recording, which an honest interval covers on most recordings and
        # misses on a few, so per joint this is where 95 % shows
        pooled = [f"{j} {np.mean([r['coverage'][k] for r in mine]):.3f}"
                  for k, j in enumerate(joints) if all(r["sampled"][k] for r in mine)]
        pooled_all += [float(np.mean([r["coverage"][k] for r in mine]))
                       for k in range(len(joints)) if all(r["sampled"][k] for r in mine)]
        print("  over the seeds: " + ", ".join(pooled))
        # what a perfect interval would give: each joint's error structure over the seeds
        rng = np.random.default_rng(0)
        chance = []
        for k, j in enumerate(joints):
            if not all(r["sampled"][k] for r in mine):
                continue
            b = float(np.sqrt(np.mean([r["bias_deg"][k] ** 2 for r in mine])))
            w = float(np.sqrt(np.mean([r["within_sd_deg"][k] ** 2 for r in mine])))
            tau = float(np.median([r["tau_ticks"][k] for r in mine]))
            p = perfect_interval_in_band(b, w, tau, mine[0]["ticks"], len(mine), rng)
            chance_all.append(p)
            chance.append(f"{j} {p:.2f} (bias {b:.3f}°, within {w:.3f}°, τ {tau:.0f})")
        print("  a perfect 95 % interval within 90–99 % over these seeds, how often: "
              + ", ".join(chance))
    inband = sum(0.90 <= c <= 0.99 for c in every)
    below = sum(c < 0.90 for c in every)
    print(f"\ncoverage over every seed and sampled joint: worst {min(every):.3f}, best "
          f"{max(every):.3f}; {inband} of {len(every)} within 90–99 %, {below} below, "
          f"{len(every) - inband - below} above")
    print(f"over the seeds, per robot and joint: {sum(0.90 <= c <= 0.99 for c in pooled_all)} "
          f"of {len(pooled_all)} within 90–99 %, {sum(c < 0.90 for c in pooled_all)} below "
          f"(worst {min(pooled_all):.3f}); a perfect interval would put all "
          f"{len(chance_all)} in the band with a chance of {np.prod(chance_all):.2g} (each "
          f"{min(chance_all):.2f}–{max(chance_all):.2f})")
    print(f"over every seed and sampled joint's ticks together: {np.mean(every):.3f}")
    rms = np.asarray(rms_all)
    print(f"RMS error over every seed and sampled joint {np.sqrt(np.mean(rms ** 2)):.3f}°, "
          f"largest {rms.max():.2f}°")


if __name__ == "__main__":
    main()
