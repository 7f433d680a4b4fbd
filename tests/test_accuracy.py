"""The filter at its defaults on realistic simulated recordings (the simulator's defaults: bends
of 5°, per-joint compliance, joint play, a BMI088-like IMU, marker dropouts), against the known
truth: honest intervals from the first tick on, joints no sensor sees left at the reference,
a marker that makes no joint worse over recordings, full-pose markers, the paper preset's
degeneracy flagged.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from deflect_cli import pipeline
from deflect_cli.angles import wrap
from deflect_cli.config import build_config

from .conftest import robot_spec


def _tree(marker_mm: float = 3.0, role: str = "observe", pose: bool = False,
          duration: float = 30.0, robot: str = "arm4", **simulate: float) -> dict[str, Any]:
    var = (marker_mm * 1e-3) ** 2
    spec = robot_spec(robot)
    marker: dict[str, Any] = {"name": "ee", "topic": "/marker/ee", "frame": spec["ee"],
                              "covariance": [var, var, var], "role": role}
    if pose:  # the simulator's marker orientation noise: 0.005 rad per axis
        lam = -2.0 / 0.005 ** 2
        marker["orientation_bingham"] = [lam, lam, lam, 0.0]
    # arm4's IMUs are named after their links (the recordings' noise is seeded by topic);
    # the others' as benchmarks/accuracy.py names them
    names = (["link2", "link3"] if robot == "arm4"
             else [f"imu{i}" for i in range(len(spec["imus"]))])
    model: dict[str, Any] = {"urdf": spec["urdf"], "joints": list(spec["joints"])}
    if "hold" in spec:
        model["hold"] = spec["hold"]
    return {
        "robot": model,
        "reference": {"topic": "/joint_states"},
        "imu": [{"name": n, "topic": f"/imu/{n}", "frame": f}
                for n, f in zip(names, spec["imus"], strict=True)],
        "marker": [marker],
        "report": {"frames": [spec["ee"]], "plots": False, "mcap": False},
        "simulate": {"duration_s": duration, "marker_position_noise": marker_mm * 1e-3,
                     **simulate},
    }


def _recording(folder: Path, seed: int, **kw: Any) -> Path:
    from deflect_cli.pipeline.simulate import simulate, write_simulation

    tree = _tree(**kw)
    log = folder / f"rec_{seed}_{abs(hash(str(sorted(kw.items()))))}.mcap"
    if not log.exists():
        write_simulation(simulate(build_config(tree), seed=seed), log)
    return log


def _run(log: Path, **kw: Any) -> tuple[Any, np.ndarray]:
    overrides = kw.pop("overrides", [])
    cfg = build_config(_tree(**kw), overrides=overrides)
    inputs = pipeline.prepare(cfg, log, truth=True)
    res = pipeline.run_filter(cfg, inputs)
    assert inputs.truth_joints is not None
    return res, inputs.truth_joints


def _rms(res: Any, truth: np.ndarray) -> np.ndarray:
    return np.degrees(np.sqrt(np.nanmean(wrap(res.mean - truth) ** 2, axis=0)))


def _coverage(res: Any, truth: np.ndarray, first_s: float | None = None) -> np.ndarray:
    inside = np.mod(truth - res.lo, 2 * np.pi) <= (res.hi - res.lo) + 1e-12
    if first_s is not None:
        inside = inside[: int(first_s * 50)]  # 50 Hz ticks
    return np.asarray(inside.mean(axis=0))


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("accuracy")


@pytest.mark.slow
def test_intervals_cover_the_truth_from_the_first_tick(folder):
    # 5 seeds: the 95 % interval of every fused-observed joint covers the truth on at least 90 %
    # of the ticks, and in the first 2 s too (the tempered first weighting)
    worst, worst_first = 1.0, 1.0
    for seed in range(1, 6):
        log = _recording(folder, seed, duration=20.0)
        res, truth = _run(log, duration=20.0)
        observed = np.asarray(res.resolved)
        cov = _coverage(res, truth)[observed]
        first = _coverage(res, truth, first_s=2.0)[observed]
        worst, worst_first = min(worst, cov.min()), min(worst_first, first.min())
    assert worst >= 0.90 and worst_first >= 0.90, (worst, worst_first)


@pytest.mark.slow
def test_paper_preset_with_a_1cm_marker_is_in_band_or_flagged(folder):
    from deflect_cli.pipeline.run import degeneracy_warning

    log = _recording(folder, 1, duration=20.0)
    cfg_over = [("filter.preset", "paper")]
    res, truth = _run(log, duration=20.0, marker_mm=10.0, overrides=cfg_over)
    cov = _coverage(res, truth)
    cfg = build_config(_tree(duration=20.0, marker_mm=10.0), overrides=cfg_over)
    assert cov.min() >= 0.90 or degeneracy_warning(cfg, res) is not None, cov


@pytest.mark.slow
def test_an_unseen_joint_that_does_not_bend_stays_at_the_reference(folder):
    # the base yaw joint carries no gravity torque and the axis-symmetric IMUs cannot see it:
    # held at θref (+ c·g = 0), not sampled: within 0.1° RMS of the truth (the encoders' noise)
    log = _recording(folder, 3, duration=20.0, backlash_deg=0.0)
    res, truth = _run(log, duration=20.0, role="truth", backlash_deg=0.0)
    assert not res.resolved[0]
    assert _rms(res, truth)[0] < 0.1


@pytest.mark.slow
@pytest.mark.parametrize("robot", ["arm4", "ur5", "panda"])
def test_fusing_an_end_effector_marker_makes_no_joint_worse(folder, robot):
    # per joint, the RMS error over five recordings (seeds 1–5, 30 s) with a 3 mm or a 10 mm
    # marker fused is no larger than without it (within the Monte-Carlo noise of a run: 10 %
    # or 0.03°). Over the recordings, not each one alone: with the IMUs' slow tilt errors
    # unknown, the exact posterior mean of a linear-Gaussian model that knows every noise
    # level also makes some joint worse on 20–40 % of single recordings while better over
    # them (benchmarks/marker_oracle.py; README, Limitations), so "on each recording" is
    # no estimator's property. Measured (2026-12-25, filter seeds 0–2): no joint worse over
    # the recordings; on single ones 3–5 of 170 joint cases of arm4, UR5 and Panda
    for mm in (3.0, 10.0):
        sq_with, sq_without = [], []
        for seed in range(1, 6):
            log = _recording(folder, seed, robot=robot, duration=30.0, marker_mm=mm)
            with_marker, truth = _run(log, robot=robot, marker_mm=mm)
            without, _ = _run(log, robot=robot, marker_mm=mm, role="truth")
            sq_with.append(_rms(with_marker, truth) ** 2)
            sq_without.append(_rms(without, truth) ** 2)
        a = np.sqrt(np.mean(sq_with, axis=0))
        b = np.sqrt(np.mean(sq_without, axis=0))
        assert np.all(a <= np.maximum(1.1 * b, b + 0.03)), (mm, a, b)


@pytest.mark.slow
def test_a_full_pose_marker_resolves_the_wrist(folder):
    # the end-effector marker fused as a pose (3 mm, 0.005 rad): every joint within 0.3° RMS
    # and the end effector within 0.03 of naive FK's error; the orientation does not make the
    # wrist worse than the position alone (within the Monte-Carlo noise of a run). Measured,
    # wrist RMS pose / position, seeds 1–5: 0.16/0.25, 0.11/0.14, 0.055/0.051, 0.062/0.044,
    # 0.070/0.108° (before the compliance errors' Liu–West move the position alone gave 0.083°
    # on this seed, and the test asked for 1.5× the pose's)
    log = _recording(folder, 4, duration=30.0)
    pose, truth = _run(log, pose=True)
    position, _ = _run(log)
    rms_pose, rms_pos = _rms(pose, truth), _rms(position, truth)
    assert np.all(rms_pose < 0.3), rms_pose
    assert rms_pose[3] <= max(1.1 * rms_pos[3], rms_pos[3] + 0.03), (rms_pos, rms_pose)
    cfg = build_config(_tree(pose=True))
    robot = pipeline.load_robot(cfg)
    fk = robot.batched_fk(["grasp_point"])
    ok = np.isfinite(truth).all(axis=1)
    p_true = fk(truth[ok])[0][:, 0]
    inputs = pipeline.prepare(cfg, log, truth=True)
    err = np.linalg.norm(fk(wrap(pose.mean[ok]))[0][:, 0] - p_true, axis=1).mean()
    naive = np.linalg.norm(fk(inputs.reference_held[ok])[0][:, 0] - p_true, axis=1).mean()
    assert err <= 0.03 * naive, (err, naive)


@pytest.mark.slow
def test_calibrated_intervals_hold_the_truth_on_90_to_99_percent_of_the_ticks(tmp_path):
    # deflect calibrate on each recording itself (5° IMU mounts, a 20 ms IMU clock lag, a 3 mm
    # marker fused; arm4, UR5 and Panda, seeds 1–5, 40 s), then run with the calibration: over
    # every fused-observed joint's ticks of the 15 recordings together, the 95 % interval
    # holds the truth on 90–99 % of them. Together, not per joint: a calibration's error is a
    # bias per recording, and with five recordings even a perfect 95 % interval lands within
    # 90–99 % for a joint on 23–95 % of tries and for all 15 at once on 0.07 %
    # (benchmarks/calibrated_coverage.py, which prints both). Measured (2026-12-25, filter
    # seeds 0 / 1): 0.941 / 0.925 (0.904 / 0.911 before calibrate wrote
    # filter.prior_compliance); arm4 0.95, UR5 0.97, Panda 0.91
    import tomli_w

    from deflect_cli.config import load_config
    from deflect_cli.pipeline.calibrate import calibrate_logs
    from deflect_cli.pipeline.simulate import simulate, write_simulation
    from deflect_cli.report.calibration import write_calibration

    inside, ticks = 0, 0
    for robot in ("arm4", "ur5", "panda"):
        tree = _tree(marker_mm=3.0, duration=40.0, robot=robot)
        for seed in range(1, 6):
            work = tmp_path / f"{robot}_{seed}"
            work.mkdir()
            bad = dict(tree, simulate=dict(tree["simulate"], imu_mount_error_deg=5.0,
                                           imu_time_offset_s=0.02))
            log = work / "rec.mcap"
            write_simulation(simulate(build_config(bad), seed=seed), log)
            (work / "config.toml").write_text(tomli_w.dumps(tree))
            cal = calibrate_logs(load_config(work / "config.toml"), [str(log)])
            write_calibration(cal, work / "cal", plots=False)
            cfg = load_config(work / "config.toml", calibration=work / "cal" / "calibration.toml")
            inputs = pipeline.prepare(cfg, log, truth=True)
            res = pipeline.run_filter(cfg, inputs)
            assert inputs.truth_joints is not None
            ok = np.isfinite(inputs.truth_joints).all(axis=1)
            hit = np.mod(inputs.truth_joints - res.lo, 2 * np.pi) <= (res.hi - res.lo) + 1e-12
            observed = np.asarray(res.resolved)
            inside += int(hit[ok][:, observed].sum())
            ticks += int(ok.sum()) * int(observed.sum())
    assert 0.90 <= inside / ticks <= 0.99, inside / ticks
