"""Config values that used to be accepted and then silently misread (the reliability issue):
a marker covariance that is not symmetric, or so small that its log normaliser is meaningless."""

from __future__ import annotations

import numpy as np
import pytest

from deflect_cli.config import build_config
from deflect_cli.errors import ConfigError

BASE = {
    "robot": {"urdf": "arm4", "joints": ["link1_yaw_joint", "link2_pitch_joint"]},
    "reference": {"topic": "/joint_states"},
    "marker": [{"name": "ee", "topic": "/m", "frame": "grasp_point"}],
}


def _cov(value: object) -> object:
    cfg = build_config(BASE, overrides=[("marker.ee.covariance", value)])
    return cfg.marker[0].covariance


def test_non_symmetric_matrix_is_refused_naming_the_key() -> None:
    # Cholesky reads the lower triangle only: this matrix was taken as if [0][1] were 0.0
    cov = [[1e-4, 5e-5, 0.0], [0.0, 1e-4, 0.0], [0.0, 0.0, 1e-4]]
    with pytest.raises(ConfigError, match=r"marker\.ee\.covariance: must be symmetric.*\[0\]\[1\]"):
        _cov(cov)


def test_symmetric_to_rounding_is_accepted() -> None:
    c = 3e-5
    cov = [[1e-4, c, 0.0], [c * (1 + 1e-12), 1e-4, 0.0], [0.0, 0.0, 1e-4]]
    got = np.asarray(_cov(cov))
    np.testing.assert_array_equal(got, cov)


@pytest.mark.parametrize("value", [
    [1e-300, 1e-4, 1e-4],  # log det(2πΣ) would print 300 digits of nonsense
    [0.0, 1e-4, 1e-4],
    [1e-4, 1e-4, 1e6],
    [[1e-300, 0.0, 0.0], [0.0, 1e-4, 0.0], [0.0, 0.0, 1e-4]],
])
def test_variances_outside_a_sensible_range_are_refused(value: object) -> None:
    with pytest.raises(ConfigError, match=r"marker\.ee\.covariance: .*\[1e-12, 100\] m²") as e:
        _cov(value)
    assert "\n" not in str(e.value)


def test_indefinite_matrix_is_refused_up_front() -> None:
    cov = [[1e-4, 2e-4, 0.0], [2e-4, 1e-4, 0.0], [0.0, 0.0, 1e-4]]  # eigenvalues 3e-4, -1e-4
    with pytest.raises(ConfigError, match=r"marker\.ee\.covariance: must be positive definite"):
        _cov(cov)


def test_usual_values_still_pass() -> None:
    assert _cov([0.01, 0.02, 0.03]) == (0.01, 0.02, 0.03)
    full = [[1e-4, 2e-5, 0.0], [2e-5, 1e-4, 1e-6], [0.0, 1e-6, 4e-4]]
    assert np.asarray(_cov(full)).tolist() == full


def test_an_encoder_kappa_above_the_system_noise_is_flagged() -> None:
    # offset state: κw > κv would be clipped to κv's spread (ρ = 0) without a word; the run's
    # summary.json says so, naming both keys, and the absolute state (where κw is the encoders'
    # own likelihood) is not flagged
    from deflect_cli import pipeline
    from deflect_cli.config import load_config
    from deflect_cli.pipeline.run import kappa_warning

    from .conftest import ROOT

    cfg = ROOT / "configs" / "arm4_imu_ee.toml"
    assert kappa_warning(load_config(cfg, [])) is None
    tight = load_config(cfg, ["reference.kappa=1e6", "report.plots=false",
                              "filter.particles=64"])
    msg = kappa_warning(tight)
    assert msg is not None and "reference.kappa" in msg and "filter.kappa_system" in msg
    assert kappa_warning(load_config(cfg, ["reference.kappa=1e6", "filter.kappa_system=1e6"])) \
        is None
    assert kappa_warning(load_config(cfg, ["reference.kappa=1e6", "filter.state=absolute"])) \
        is None
    out = pipeline.run(tight, ROOT / "sample_logs" / "arm4.mcap")
    assert msg in out.summary["warnings"]
