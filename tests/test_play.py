"""The side of a joint's play (deflect_cli.play.side): the play operator on the encoder angle,
against the sequences worked by hand, and the joint model that adds it (pipeline.run.model_mean).
"""

from __future__ import annotations

import numpy as np
import pytest

from deflect_cli.play import TRAVEL_RAD, side


def test_the_side_follows_the_last_direction_of_motion():
    r = TRAVEL_RAD
    # rest, a move up by 3r, rest, back by 0.5r (inside the play), down by 3r more
    x = np.array([0.0, 0.0, 0.5 * r, 1.0 * r, 3.0 * r, 3.0 * r, 2.5 * r, 0.0, -0.5 * r])
    s, known = side(x[:, None])
    # unknown until the first move of r; then +1 on the way up; in the play on the way back
    # (y stayed at 2r: s = (x − y)/r); −1 once the joint has travelled 2r down
    np.testing.assert_allclose(s[:, 0], [0, 0, 0, 1, 1, 1, 0.5, -1, -1])
    np.testing.assert_array_equal(known[:, 0], [0, 0, 0, 1, 1, 1, 1, 1, 1])


def test_encoder_noise_at_rest_keeps_the_side():
    rng = np.random.default_rng(0)
    up = np.linspace(0.0, 0.2, 100)
    rest = 0.2 + rng.normal(0.0, 0.0005, 500)  # the simulator's encoder noise, 0.03°
    s, _ = side(np.concatenate([up, rest])[:, None])
    assert s[100:, 0].min() > 0.5  # within the play, never across to the other side


def test_missing_angles_and_continuous_joints():
    r = TRAVEL_RAD
    x = np.array([[0.0, np.pi - 0.001], [2 * r, np.nan], [np.nan, -np.pi + 0.5 * r],
                  [2 * r, -np.pi + 3 * r]])
    s, known = side(x)
    np.testing.assert_allclose(s[:, 0], [0, 1, 1, 1])  # a NaN keeps the last side
    # the second joint crosses ±π upwards: its travel is 3r + 0.001, not −2π
    assert s[3, 1] == pytest.approx(1.0) and known[3, 1]
    assert not known[2, 1]


def test_bad_input():
    with pytest.raises(ValueError, match="shape"):
        side(np.zeros(3))
    with pytest.raises(ValueError, match="travel"):
        side(np.zeros((3, 1)), travel=0.0)


def test_the_joint_model_adds_the_play():
    from deflect_cli import pipeline
    from deflect_cli.config import load_config
    from deflect_cli.errors import ConfigError
    from deflect_cli.pipeline.run import model_mean

    from .conftest import ROOT as repo_root

    cfg = load_config(repo_root / "configs" / "arm4_imu_ee.toml",
                      overrides=["robot.backlash.link2_pitch_joint=0.001"])
    inputs = pipeline.prepare(cfg, repo_root / "sample_logs" / "arm4.mcap")
    mu = model_mean(cfg, inputs)
    plain = model_mean(load_config(repo_root / "configs" / "arm4_imu_ee.toml"), inputs)
    ref = inputs.table.reference
    s, known = side(ref)  # the side from the encoders as read (the centre: smoothed θref)
    np.testing.assert_array_equal(mu[:, 0], plain[:, 0])
    np.testing.assert_allclose(mu[:, 1], plain[:, 1] + 0.001 * s[:, 1])
    assert 0 < np.nanmax(np.abs(plain - ref)) < np.radians(0.2)  # smoothed, by the noise only
    assert known[:, 1].mean() > 0.5 and (s[:, 1] < -0.99).any() and (s[:, 1] > 0.99).any()
    with pytest.raises(ConfigError, match=r"robot\.backlash\.nope: not a state joint"):
        load_config(repo_root / "configs" / "arm4_imu_ee.toml",
                    overrides=["robot.backlash.nope=0.001"])
