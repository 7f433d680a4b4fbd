"""The smoothing over time (deflect_cli.smoothing): smooth_angles against
scipy.signal.savgol_filter (its Savitzky–Golay core with derivatives: test_attitude_motion), its
handling of gaps and of a continuous joint crossing ±π, and what it does to a simulated
recording: the offset state's centre closer to the truth, the filter's joints too; and the
estimate's deviation from its posture-dependent part smoothed (smooth_deviation,
``filter.smooth_s``): the posture's part kept to the bit, white noise cut, the interval moved
with the estimate, the joints closer to a simulated truth."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.signal import savgol_filter

from deflect_cli.angles import wrap
from deflect_cli.smoothing import ORDER, half_window, smooth_angles, smooth_deviation


@pytest.mark.parametrize("half", [2, 5, 9])
def test_equals_scipy_savgol_filter(half: int) -> None:
    x = np.random.default_rng(half).normal(size=80).cumsum()
    ref = savgol_filter(x, 2 * half + 1, ORDER, mode="interp")
    assert np.allclose(smooth_angles(x[:, None], half)[:, 0], ref, atol=1e-12, rtol=0)


def test_a_cubic_passes_unchanged_and_white_noise_shrinks_by_the_centre_coefficient() -> None:
    t = np.linspace(-1, 1, 200)
    cubic = 0.3 + t - 2 * t**2 + 0.5 * t**3
    assert np.allclose(smooth_angles(cubic[:, None], 5)[:, 0], cubic, atol=1e-12)
    noise = np.random.default_rng(1).normal(0.0, 0.01, 200_000)  # rad
    # an 11-tick cubic's centre coefficient is 89/429: the part of white noise's variance left
    left = np.var(smooth_angles(noise[:, None], 5)[5:-5, 0]) / np.var(noise)
    assert left == pytest.approx(89 / 429, rel=0.02)


def test_gaps_split_the_runs_and_short_runs_are_left_as_they_are() -> None:
    rng = np.random.default_rng(2)
    x = np.cumsum(rng.normal(0, 0.01, (60, 2)), axis=0)
    x[20:23, 0] = np.nan  # a gap in joint 0: runs 0..19 and 23..59
    x[50:, 1] = np.nan
    x[:46, 1] = np.nan  # joint 1: one run of 4 ticks, shorter than the window
    out = smooth_angles(x, 3)
    assert np.array_equal(np.isnan(out), np.isnan(x))
    assert np.allclose(out[:20, 0], savgol_filter(x[:20, 0], 7, ORDER, mode="interp"))
    assert np.allclose(out[23:, 0], savgol_filter(x[23:, 0], 7, ORDER, mode="interp"))
    assert np.array_equal(out[46:50, 1], x[46:50, 1])


def test_a_jump_in_the_stamps_splits_a_run() -> None:
    # ticks 20 ms apart with a 2 s pause after tick 29: each side smoothed on its own
    stamps = np.concatenate([np.arange(30), 130 + np.arange(30)]).astype(np.int64) * 20_000_000
    x = np.cumsum(np.random.default_rng(4).normal(0, 0.01, (60, 1)), axis=0)
    out = smooth_angles(x, 3, stamp_ns=stamps)
    for part in (slice(0, 30), slice(30, 60)):
        assert np.allclose(out[part, 0], savgol_filter(x[part, 0], 7, ORDER, mode="interp"))
    assert not np.allclose(out[:, 0], smooth_angles(x, 3)[:, 0])


def test_a_continuous_joint_crossing_pi_is_smoothed_on_its_own_branch() -> None:
    t = np.linspace(0, 1, 100)
    truth = np.pi - 0.2 + 0.4 * t  # crosses +π at t = 0.5
    noisy = truth + np.random.default_rng(3).normal(0, 1e-3, t.shape)
    out = smooth_angles(wrap(noisy)[:, None], 5)[:, 0]
    # on the input's branch (wrapped as it was), and closer to the truth than the samples
    assert np.all(np.abs(out - wrap(noisy)) < 0.01)
    err_in = np.sqrt(np.mean(wrap(noisy - truth) ** 2))
    err_out = np.sqrt(np.mean(wrap(out - truth) ** 2))
    assert err_out < 0.6 * err_in


def test_the_run_reports_its_window() -> None:
    # the sample log's ticks are 50 Hz: 0.2 s is 11 ticks; 0.05 s too few (no smoothing)
    from deflect_cli import pipeline
    from deflect_cli.config import load_config
    from deflect_cli.pipeline.run import model_mean, reference_smoothing

    from .conftest import ROOT

    cfg = load_config(ROOT / "configs" / "arm4_imu_ee.toml")
    inputs = pipeline.prepare(cfg, ROOT / "sample_logs" / "arm4.mcap")
    assert reference_smoothing(cfg, inputs) == 5
    short = load_config(ROOT / "configs" / "arm4_imu_ee.toml", ["reference.smooth_s=0.05"])
    assert reference_smoothing(short, inputs) == 0
    np.testing.assert_array_equal(model_mean(short, inputs), inputs.table.reference)


def test_the_window_in_ticks() -> None:
    assert half_window(0.2, 0.02) == 5  # 11 ticks at 50 Hz
    assert half_window(0.2, 0.005) == 20
    assert half_window(0.05, 0.02) == 0  # 3 ticks: too few for a cubic to smooth
    assert half_window(0.0, 0.02) == 0


def _arm4(marker: dict, **simulate: float) -> dict:
    """The sample arm's config tree: IMUs on link2 and link3, an end-effector marker (``marker``
    its role or covariance), no plots; ``simulate`` its simulation keys."""
    from .conftest import ARM4_JOINTS

    return {"robot": {"urdf": "arm4", "joints": list(ARM4_JOINTS)},
            "reference": {"topic": "/joint_states"},
            "imu": [{"name": n, "topic": f"/imu/{n}", "frame": f"{n}_imu"}
                    for n in ("link2", "link3")],
            "marker": [{"name": "ee", "topic": "/marker/ee", "frame": "grasp_point", **marker}],
            "report": {"plots": False, "mcap": False}, "simulate": simulate}


def _runs(folder: Path, tree: dict, seed: int, key: str,
          values: tuple[float, ...]) -> Iterator[tuple[float, Any, Any, Any]]:
    """One simulated recording of ``tree``, filtered with ``key`` at each of ``values``: yields
    (value, config, inputs with the truth, the filter's result)."""
    from deflect_cli import pipeline
    from deflect_cli.config import build_config
    from deflect_cli.pipeline.simulate import simulate, write_simulation

    log = folder / "rec.mcap"
    write_simulation(simulate(build_config(tree), seed=seed), log)
    for v in values:
        cfg = build_config(tree, overrides=[(key, v)])
        inputs = pipeline.prepare(cfg, log, truth=True)
        assert inputs.truth_joints is not None
        yield v, cfg, inputs, pipeline.run_filter(cfg, inputs)


@pytest.mark.slow
def test_the_offset_centre_and_the_joints_come_closer_to_the_truth(tmp_path) -> None:
    # arm4 at the simulator's defaults (encoders with 0.029° white noise): the model's centre μ
    # with the smoothing against the truth, and the filter's joints, against smooth_s = 0
    from deflect_cli.pipeline.run import model_mean

    tree = _arm4({"role": "truth"}, duration_s=20.0, max_bend_deg=0.0, backlash_deg=0.0)
    rms = {}
    for s, cfg, inputs, res in _runs(tmp_path, tree, 4, "reference.smooth_s", (0.0, 0.2)):
        mu = model_mean(cfg, inputs)
        d_mu = wrap(mu - inputs.truth_joints)
        d = wrap(res.mean - inputs.truth_joints)
        rms[s] = (np.degrees(np.sqrt(np.nanmean(d_mu**2, axis=0))),
                  np.degrees(np.sqrt(np.nanmean(d**2, axis=0))))
        assert not res.resolved[0] and not res.resolved[3]  # the base yaw and link4: held
    # no bend and no play: θeff is θref's truth, so μ's error is the encoders' noise (0.029°),
    # which 11 ticks cut to ~0.46 of it (measured: 0.029 -> 0.013-0.014°)
    assert np.all(rms[0.0][0] > 0.025) and np.all(rms[0.2][0] < 0.6 * rms[0.0][0]), rms
    # the filter's joints follow: those no sensor resolves (held at μ) as μ does; the
    # IMU-observed ones, whose error is their attitude stage's (0.05–0.09° against the
    # encoders' 0.03°), within the Monte-Carlo noise of a run (measured 0.049 -> 0.046° and
    # 0.088 -> 0.092°; before the simulator's IMU samples became interval means, 0.076 -> 0.071°
    # and 0.087 -> 0.080°)
    held = [0, 3]
    assert np.all(rms[0.2][1][held] < 0.6 * rms[0.0][1][held]), rms
    assert np.all(rms[0.2][1] <= 1.1 * rms[0.0][1]), rms


def test_the_deviation_is_smoothed_and_the_posture_part_kept() -> None:
    # centre: a move with a step (a play changing side) and a joint crossing ±π; the estimate
    # = centre + white noise (0.1°) + a slow deviation (a sine over 4 s)
    rng = np.random.default_rng(5)
    T, half = 2000, 25
    t = np.arange(T) * 0.02
    centre = np.stack([0.5 * np.sin(0.7 * t) + 0.01 * (t > 20.0),
                       np.pi - 0.3 + 0.1 * t], axis=1)  # the second runs across +π
    slow = np.radians(0.05) * np.sin(2 * np.pi * t / 4.0)[:, None]
    noise = np.radians(0.1) * rng.standard_normal((T, 2))
    mean = wrap(centre + slow + noise)
    lo, hi = mean - 0.01, mean + 0.02
    centre[700, 0] = np.nan  # a tick without a centre keeps its estimate
    m2, lo2, hi2 = smooth_deviation(mean, lo, hi, centre, half)
    err0 = np.degrees(np.sqrt(np.mean(wrap(mean - centre - slow)[800:] ** 2, axis=0)))
    err1 = np.degrees(np.sqrt(np.mean(wrap(m2 - centre - slow)[800:] ** 2, axis=0)))
    # a cubic over 51 ticks: white noise to √c₀ ≈ 0.21 of it; the slow deviation kept
    assert np.all(err1 < 0.3 * err0) and np.all(err0 > 0.09), (err0, err1)
    assert m2[700, 0] == mean[700, 0]
    # the interval moves with the estimate, on the estimate's branch (within [-π, π))
    np.testing.assert_allclose(m2 - lo2, mean - lo, atol=1e-12)
    np.testing.assert_allclose(hi2 - m2, hi - mean, atol=1e-12)
    assert np.all((m2 >= -np.pi) & (m2 < np.pi))
    # off: the same arrays
    same = smooth_deviation(mean, lo, hi, centre, 0)
    for a, b in zip(same, (mean, lo, hi), strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.slow
def test_a_fused_markers_noise_is_smoothed_out_of_the_joints(tmp_path) -> None:
    # arm4 with a 3 mm end-effector marker fused, the simulator's defaults (bends, play,
    # BMI088-like IMUs): filter.smooth_s = 1 s against 0, against the true joints and the
    # true end effector; the intervals still cover the truth
    from deflect_cli.pipeline.run import estimate_smoothing

    var = 0.003 ** 2
    tree = _arm4({"covariance": [var, var, var]}, duration_s=30.0, marker_position_noise=0.003)
    got = {}
    for s, cfg, inputs, res in _runs(tmp_path, tree, 3, "filter.smooth_s", (0.0, 1.0)):
        assert estimate_smoothing(cfg, inputs) == (25 if s else 0)  # 51 ticks at 50 Hz
        truth = inputs.truth_joints
        fk = inputs.robot.batched_fk(["grasp_point"])
        ok = np.isfinite(truth).all(axis=1)
        ee = np.linalg.norm(fk(wrap(res.mean[ok]))[0][:, 0] - fk(truth[ok])[0][:, 0], axis=1)
        inside = np.mod(truth - res.lo, 2 * np.pi) <= (res.hi - res.lo) + 1e-12
        got[s] = (np.degrees(np.sqrt(np.nanmean(wrap(res.mean - truth) ** 2, axis=0))),
                  float(ee.mean()), inside.mean(axis=0))
    # measured: joints 0.062 0.084 0.091 0.059 -> 0.042 0.064 0.087 0.058°, end effector
    # 1.24 -> 0.78 mm (the marker's noise in each tick's deviation, averaged over 51 ticks)
    assert np.all(got[1.0][0] <= got[0.0][0] + 0.005), got
    assert got[1.0][1] < 0.8 * got[0.0][1], got
    assert np.all(got[1.0][2] >= 0.9), got
