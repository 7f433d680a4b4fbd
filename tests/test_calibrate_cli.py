"""`deflect calibrate` end to end, against the simulator's known truth (LOG.truth.json): a robot
whose IMUs sit 5° off their frames and whose IMU clock lags 20 ms is calibrated from one
recording; the run that overlays the calibration then does as well as on the same recording
simulated without those errors, and the run without it warns that the mounts look off."""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import tomli_w
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from deflect_cli.cli import main

from .conftest import robot_spec

MOUNT_DEG, OFFSET_S = 5.0, 0.02


def deflect(*args: str) -> tuple[int, str, str]:
    res = CliRunner().invoke(main, list(args), catch_exceptions=False)
    return res.exit_code, res.stdout, res.stderr


def _config(folder: Path, name: str, **simulate: float) -> Path:
    r = robot_spec(name)
    robot: dict[str, Any] = {"urdf": r["urdf"], "joints": r["joints"]}
    if "hold" in r:
        robot["hold"] = r["hold"]
    tree = {
        "robot": robot,
        "reference": {"topic": "/joint_states"},
        "imu": [{"name": f"imu{i}", "topic": f"/imu/imu{i}", "frame": f}
                for i, f in enumerate(r["imus"])],
        "marker": [{"name": "ee", "topic": "/marker/ee", "frame": r["ee"], "role": "truth"}],
        "report": {"plots": False, "mcap": False},
        "simulate": {"duration_s": 40.0, **simulate},
    }
    path = folder / f"{name}_{len(simulate)}.toml"
    path.write_text(tomli_w.dumps(tree))
    return path


def _joint_rms(out: Path, log: Path, joints: list[str]) -> dict[str, float]:
    """Each joint's RMS error (deg) of a run's estimate against the recording's truth joints."""
    import pandas as pd

    from deflect_cli.io.reader import StreamRequest, read_streams

    est = pd.read_csv(out / "estimate.csv")
    truth = read_streams(log, [StreamRequest("t", "/ground_truth/joint_states",
                                             "joint_states")]).series["t"]
    out_rms = {}
    for k, j in enumerate(joints):
        true = np.interp(est["stamp_ns"], truth.stamp_ns, np.unwrap(truth.position[:, k]))
        d = (est[j] - true + np.pi) % (2 * np.pi) - np.pi
        out_rms[j] = float(np.degrees(np.sqrt(np.mean(d ** 2))))
    return out_rms


def _calibrate_and_check(tmp_path: Path, name: str, seed: int) -> None:
    r = robot_spec(name)
    cfg = _config(tmp_path, name)
    bad_cfg = _config(tmp_path, name, imu_mount_error_deg=MOUNT_DEG, imu_time_offset_s=OFFSET_S)
    clean, bad = tmp_path / "clean.mcap", tmp_path / "bad.mcap"
    for c, log in ((cfg, clean), (bad_cfg, bad)):
        code, _, err = deflect("simulate", str(c), "-o", str(log), "--seed", str(seed), "-q")
        assert code == 0, err
    truth = json.loads((tmp_path / "bad.mcap.truth.json").read_text())

    code, stdout, err = deflect("calibrate", str(cfg), str(bad), "-o", str(tmp_path / "cal"))
    assert code == 0, err
    cal = json.loads((tmp_path / "cal" / "calibration.json").read_text())
    assert (tmp_path / "cal" / "calibration.toml").is_file()
    # every mount within 0.5°, every time offset within 5 ms (the figures)
    mount_err = {}
    for imu, t in truth["imus"].items():
        fitted = Rotation.from_quat(cal["imus"][imu]["mount_xyzw"])
        err_deg = math.degrees((Rotation.from_quat(t["mount_quat_xyzw"]).inv() * fitted)
                               .magnitude())
        assert err_deg < 0.25, (imu, err_deg)  # the issue asks 0.5°; measured 0.03–0.2°
        mount_err[imu] = err_deg
        # the issue asks 5 ms; measured -1.1 to +0.04 ms
        assert abs(cal["imus"][imu]["time_offset_s"] - OFFSET_S) < 0.002, imu
        # the IMUs looked mis-mounted before (the same test run warns with)
        assert cal["imus"][imu]["before"]["mis_mounted"], imu
    # the most loaded joint's compliance within 10 %; the others that bend over 1° within
    # 20 % (the attitude stage's tilt error repeats with the posture: see the README)
    bends = truth["largest_bend_deg"]
    top = max(bends, key=bends.get)
    for j, c in cal["compliance"].items():
        if c["se"] is None or bends[j] < 1.0:
            continue
        ratio = c["value"] / truth["compliance"][j]
        assert abs(ratio - 1.0) < (0.10 if j == top else 0.20), (j, ratio)
    # the encoders' noise (the simulator's 0.0005 rad) within 10 % for every joint, written as
    # κw = 1/(2σ²) with the offset state's κv raised to the largest; a tilt error state per IMU
    # of twice its slow residual and mount standard error together
    from deflect_cli.pipeline.calibrate import DEVIATION_VARIANCE_FACTOR, TILT_STATE_FACTOR
    from deflect_cli.simulate import SimulateSettings

    true_sd = math.degrees(SimulateSettings().encoder_noise_rad)
    sd = cal["encoder_noise_sd_deg"]
    assert set(sd) == set(r["joints"])
    assert all(abs(v / true_sd - 1.0) < 0.1 for v in sd.values()), (sd, true_sd)
    frag = tomllib.loads((tmp_path / "cal" / "calibration.toml").read_text())
    kw = frag["reference"]["kappa"]
    expect = [1.0 / (DEVIATION_VARIANCE_FACTOR * math.radians(sd[j]) ** 2) for j in r["joints"]]
    assert kw == pytest.approx(expect, rel=1e-3)
    assert frag["filter"]["kappa_system"] == pytest.approx(max(kw), rel=1e-3)
    # the compliance errors' prior for the joints whose compliance the data left undetermined
    # (not the structure: a vertical axis, arm4's wrist with no sensor beyond it here): the
    # largest compliance the fit determined; UR5's wrist_1 and Panda's roll joints are such
    determined = [c["value"] for c in cal["compliance"].values() if c["se"] is not None]
    left = [u for u in cal["undetermined"] if u["parameter"].startswith("robot.compliance.")
            and u["standard_error"] is not None]
    assert bool(left) == (name != "arm4"), left
    if left:
        assert frag["filter"]["prior_compliance"] == pytest.approx(max(map(abs, determined)),
                                                                    rel=1e-3)
        assert "filter.prior_compliance = " in stdout, stdout
    else:
        assert "prior_compliance" not in frag.get("filter", {}), frag
    assert "reference.kappa = " in stdout and "the encoders' noise" in stdout, stdout
    for item in frag["imu"]:
        i = cal["imus"][item["name"]]
        combined = math.hypot(i["tilt_slow_deg"], math.sqrt(np.mean(np.square(i["mount_se_deg"]))))
        assert item["tilt_bias_deg"] == pytest.approx(TILT_STATE_FACTOR * combined, rel=1e-2)
        assert 0.0 < item["tilt_bias_deg"] < 1.0, item  # a few hundredths to tenths of a degree
        assert f"imu.{item['name']}.tilt_bias_deg = " in stdout, stdout
    # the most loaded joint's play (the simulator's ±0.05°) within 30 %: measured 3–25 % low
    # (arm4 link2 0.043°, UR5 shoulder 0.038°, Panda joint2 0.049°)
    play = cal["backlash_rad"][top]
    assert play["se"] is not None and play["se"] == play["se"], play
    assert abs(play["value"] / truth["backlash_rad"][top] - 1.0) < 0.3, (top, play)

    # run: without the calibration it warns; with it, as good as the clean recording
    code, _, err = deflect("run", str(cfg), str(bad), "-o", str(tmp_path / "r0"), "-q")
    assert code == 0 and "mount offset" in err and "deflect calibrate" in err, err
    code, _, err = deflect("run", str(cfg), str(bad), "-o", str(tmp_path / "r1"), "-q",
                           "--calibration", str(tmp_path / "cal" / "calibration.toml"))
    assert code == 0 and "mount offset" not in err, err
    code, _, err = deflect("run", str(cfg), str(clean), "-o", str(tmp_path / "r2"), "-q")
    assert code == 0 and "mount offset" not in err, err
    calibrated = _joint_rms(tmp_path / "r1", bad, r["joints"])
    reference = _joint_rms(tmp_path / "r2", clean, r["joints"])
    uncalibrated = _joint_rms(tmp_path / "r0", bad, r["joints"])
    # joint RMSE within 1.5× of the clean recording's (a floor of 0.05°: the encoders' noise),
    # or within the clean one's plus the calibration's own mount error: a mount off by δ about
    # a joint's axis moves that joint's estimate by δ, 1:1. Measured (2026-12-24, the
    # simulator's interval-mean IMU samples), calibrated against clean: arm4 and UR5 meet 1.5×
    # (UR5 elbow 0.054° against 0.074°, wrist_1 0.074° against 0.072°); on the Panda joint3
    # does not (0.133° against 0.063°, within the clean one's plus the link6 IMU's mount error
    # of 0.20°), joint4 0.172° against 0.150°, joint5 0.071° against 0.135°.
    slack = max(mount_err.values())
    for j in r["joints"]:
        assert (calibrated[j] <= 1.5 * max(reference[j], 0.05)
                or calibrated[j] <= reference[j] + slack), (j, calibrated, reference, mount_err)
    assert max(uncalibrated.values()) > 2 * max(calibrated.values())  # the mounts did matter
    # with the true mounts in the config, no warning either
    sets = []
    for imu, t in truth["imus"].items():
        sets += ["--set", f"imu.{imu}.mount={json.dumps(t['mount_quat_xyzw'])}",
                 "--set", f"imu.{imu}.time_offset={t['time_offset_s']}"]
    code, _, err = deflect("run", str(cfg), str(bad), "-o", str(tmp_path / "r3"), "-q", *sets)
    assert code == 0 and "mount offset" not in err, err


@pytest.mark.slow
def test_calibrate_arm4(tmp_path):
    _calibrate_and_check(tmp_path, "arm4", seed=2)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["ur5", "panda"])
def test_calibrate_real_arms(tmp_path, name):
    _calibrate_and_check(tmp_path, name, seed=1)


@pytest.mark.slow
def test_the_readmes_calibration_example_holds(tmp_path):
    """The README's worked example, command for command (the sample arm's config, seed 7, 5°
    mounts, a 20 ms lag): the uncalibrated run warns for both IMUs, calibrate leaves the base
    yaw's and the wrist's compliances undetermined, and the calibrated filter is what the
    README's table says it is against the simulator's truth (with room for a run's noise)."""
    import pandas as pd

    from .conftest import ROOT

    cfg = str(ROOT / "configs" / "arm4_imu_ee.toml")
    bad = tmp_path / "bad.mcap"
    code, _, err = deflect("simulate", cfg, "-o", str(bad), "--seed", "7", "-q",
                           "--set", "simulate.imu_mount_error_deg=5",
                           "--set", "simulate.imu_time_offset_s=0.02")
    assert code == 0, err
    off = ["--set", "report.plots=false", "--set", "report.mcap=false"]
    code, _, err = deflect("run", cfg, str(bad), "-o", str(tmp_path / "raw"), *off)
    assert code == 0, err
    assert "imu.link2: its tilt residuals show a systematic" in err
    assert "imu.link3: its tilt residuals show a systematic" in err
    code, stdout, err = deflect("calibrate", cfg, str(bad), "-o", str(tmp_path / "cal"))
    assert code == 0, err
    said = stdout + err  # the values on stdout, what is undetermined on stderr
    assert "undetermined: robot.compliance.link1_yaw_joint" in said
    assert "undetermined: robot.compliance.link4_pitch_joint" in said
    assert "robot.compliance.link2_pitch_joint = " in said
    frag = str(tmp_path / "cal" / "calibration.toml")
    metrics = {}
    for name, extra in (("cmp_raw", []), ("cmp_cal", ["--calibration", frag])):
        code, _, err = deflect("compare", cfg, str(bad), "-o", str(tmp_path / name), "-q",
                               *off, *extra)
        assert code == 0, err
        m = pd.read_csv(tmp_path / name / "metrics.csv").set_index("method")
        metrics[name] = m
    raw, cal = metrics["cmp_raw"].loc["filter"], metrics["cmp_cal"].loc["filter"]
    imus = metrics["cmp_cal"].loc["imus_only"]
    # the README: uncalibrated 1.60° / 2.99°, 21 % / 20 %, 2.54 mm; calibrated 0.028° / 0.042°,
    # 100 % / 99.7 %, 0.50 mm; IMUs only 0.047° / 0.051°, 0.82 mm
    for j in ("link2_pitch_joint", "link3_pitch_joint"):
        assert raw[f"{j}_rms_deg"] > 1.0 and raw[f"{j}_coverage_95"] < 0.5
        assert cal[f"{j}_rms_deg"] < 0.08 and cal[f"{j}_coverage_95"] >= 0.95
        assert imus[f"{j}_rms_deg"] < 0.1
    assert raw["position_mean_mm"] > 2.0
    assert cal["position_mean_mm"] < 0.75 and imus["position_mean_mm"] < 1.2
