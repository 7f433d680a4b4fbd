"""Config validation: every error names the key and says what would be valid."""

from __future__ import annotations

import numpy as np
import pytest

from deflect_cli.config import build_config, load_config, parse_value
from deflect_cli.errors import ConfigError

from .conftest import ROOT

BASE = {
    "robot": {"urdf": "arm4", "joints": ["link1_yaw_joint", "link2_pitch_joint"]},
    "reference": {"topic": "/joint_states"},
    "imu": [{"name": "a", "topic": "/imu/a", "frame": "link2_imu"}],
    "marker": [{"name": "ee", "topic": "/m", "frame": "grasp_point"}],
}


def build(**over):
    tree = {k: (v.copy() if isinstance(v, dict) else [dict(x) for x in v])
            for k, v in BASE.items()}
    for k, v in over.items():
        tree[k] = v
    return build_config(tree)


@pytest.mark.parametrize("overrides,match", [
    ([("filter.particels", 10)], r"filter\.particels: unknown key \(did you mean 'particles'\?\)"),
    ([("filter.state", "abs")], r"filter\.state: 'abs' is not one of absolute, offset"),
    ([("filter.particles", 1.5)], r"filter\.particles: expected an integer, got 1\.5"),
    ([("filter.kappa_system", -1.0)], r"filter\.kappa_system: must be >= 0"),
    ([("filter.threads", 0)], r"filter\.threads: must be >= 1"),
    ([("imu.a.bingham", [1, 0, 0, 0])], r"imu\.a\.bingham: must be <= 0"),
    ([("imu.a.bingham", [0, 0, 0])], r"imu\.a\.bingham: expected 4 numbers, got 3"),
    ([("imu.zz.bingham", [0, 0, 0, 0])], r"no imu named 'zz' \(have: a\)"),
    ([("marker.ee.role", "truht")], r"'truht' is not one of observe, truth \(did you mean 'truth'"),
    ([("reference.kappa", [1.0, 2.0, 3.0])], r"reference\.kappa: 3 values for 2 joints"),
    ([("filtr.seed", 1)], r"unknown section 'filtr' \(did you mean 'filter'"),
    ([("direct_fusion.joints.nope", ["base", "a"])], r"direct_fusion\.joints\.nope: not a state"),
])
def test_errors_name_the_key(overrides, match):
    with pytest.raises(ConfigError, match=match):
        build_config(BASE, overrides=overrides)


def test_stream_names_must_be_unique():
    with pytest.raises(ConfigError, match="already used by another stream"):
        build(marker=[{"name": "a", "topic": "/m", "frame": "grasp_point"}])
    with pytest.raises(ConfigError, match="not 'reference'"):
        build(imu=[{"name": "reference", "topic": "/i", "frame": "link2_imu"}])


def test_required_and_unknown():
    with pytest.raises(ConfigError, match=r"robot\.joints: required key is missing"):
        build(robot={"urdf": "arm4"})
    with pytest.raises(ConfigError, match=r"the \[reference\] section is required"):
        build_config({"robot": BASE["robot"]})
    with pytest.raises(ConfigError, match=r"imu\.a\.fram: unknown key \(did you mean 'frame'"):
        build(imu=[{"name": "a", "topic": "/i", "frame": "x", "fram": "y"}])


def test_defaults_presets_and_values():
    cfg = build()
    assert cfg.filter.state == "offset" and cfg.filter.kappa_system == 1e5
    assert cfg.time.tick == "/joint_states"  # the reference clocks the filter by default
    paper = build_config(BASE, overrides=[("filter.preset", "paper")])
    assert (paper.filter.state, paper.filter.kappa_system, paper.filter.kappa_initial) == (
        "absolute", 5.0, 0.1)
    # a preset fills only the keys the config leaves unset
    mixed = build_config(BASE, overrides=[("filter.preset", "paper"),
                                          ("filter.kappa_system", 50.0)])
    assert mixed.filter.kappa_system == 50.0 and mixed.filter.state == "absolute"
    assert parse_value("[-800,-800,0,0]") == [-800, -800, 0, 0]
    assert parse_value("512") == 512 and parse_value("abc") == "abc"
    assert parse_value("true") is True


def test_the_paper_preset_takes_its_table_over_a_calibrations_noise(tmp_path):
    # a calibration's κw, κv, λ and Σ hold in deflect's offset state; a paper-preset variant
    # (absolute state) takes Table I's 15, 5, −800 and 0.01 instead, unless the user sets
    # them; the calibration's other keys (a mount, a tilt error state) hold in both
    import tomli_w

    cfg_path = tmp_path / "c.toml"
    cfg_path.write_text(tomli_w.dumps(BASE))
    cal = tmp_path / "calibration.toml"
    mount = [0.0, 0.0, 0.0436, 0.999]
    cal.write_text(tomli_w.dumps({
        "reference": {"kappa": 2e6}, "filter": {"kappa_system": 2e6},
        "imu": [{"name": "a", "bingham": [-9e4, -9e4, 0.0, 0.0], "tilt_bias_deg": 0.07,
                 "mount": mount}],
        "marker": [{"name": "ee", "covariance": [1e-5, 1e-5, 1e-5]}]}))
    cfg = load_config(cfg_path, calibration=cal)
    assert cfg.reference.kappa == 2e6 and cfg.filter.kappa_system == 2e6
    assert cfg.imu[0].bingham == (-9e4, -9e4, 0.0, 0.0)
    paper = cfg.with_overrides([("filter.preset", "paper")])
    assert (paper.filter.state, paper.filter.kappa_system, paper.reference.kappa) == (
        "absolute", 5.0, 15.0)
    assert paper.imu[0].bingham == (-800.0, -800.0, 0.0, 0.0)
    assert np.allclose(paper.marker[0].covariance, 0.01)
    assert paper.imu[0].tilt_bias_deg == 0.07
    assert np.allclose(paper.imu[0].mount, np.asarray(mount) / np.linalg.norm(mount))
    own = load_config(cfg_path, ["reference.kappa=40"], calibration=cal).with_overrides(
        [("filter.preset", "paper")])
    assert own.reference.kappa == 40.0 and own.filter.kappa_system == 5.0
    assert build_config(BASE, overrides=[("filter.preset", "paper"),
                                         ("reference.kappa", 2e6)]).reference.kappa == 2e6


def test_relative_paths_are_relative_to_the_config(tmp_path):
    (tmp_path / "sub").mkdir()
    urdf = ROOT / "deflect_cli" / "robots" / "arm4.urdf"
    (tmp_path / "sub" / "r.urdf").write_text(urdf.read_text())
    cfg_path = tmp_path / "sub" / "c.toml"
    cfg_path.write_text('[robot]\nurdf = "r.urdf"\njoints = ["link1_yaw_joint"]\n'
                        '[reference]\ntopic = "/j"\n')
    cfg = load_config(cfg_path)
    assert cfg.robot.urdf == str((tmp_path / "sub" / "r.urdf").resolve())
    assert load_config(cfg_path, ["robot.urdf=arm4"]).robot.urdf == "arm4"  # a shipped name


def test_with_overrides_keeps_the_written_tree():
    cfg = build_config(BASE, overrides=[("filter.particles", 64)])
    v = cfg.with_overrides([("imu.a.bingham", [-1.0, -1.0, -1.0, 0.0])])
    assert v.filter.particles == 64 and v.imu[0].bingham == (-1.0, -1.0, -1.0, 0.0)
    assert cfg.imu[0].bingham == (-3000.0, -3000.0, 0.0, 0.0)  # the original is unchanged
    assert "particles = 64" in cfg.to_toml()


def test_filter_threads_reach_the_filter():
    from deflect_cli.pipeline.run import filter_settings

    assert filter_settings(build_config(BASE)).threads == 1
    assert filter_settings(build_config(BASE, overrides=[("filter.threads", 2)])).threads == 2


def test_the_compliance_errors_prior_per_joint():
    # offset state: a joint without a compliance model gets the sd that bends the most loaded
    # joint by filter.prior_bend_deg at its largest torque, or filter.prior_compliance when
    # set (deflect calibrate writes it); a modelled joint a quarter of its compliance; a joint
    # that carries no torque none
    from deflect_cli.pipeline.run import compliance_prior

    joints = ("link1_yaw_joint", "link2_pitch_joint", "link3_pitch_joint", "link4_pitch_joint")
    g = np.array([[0.0, 2.0, -0.5, 0.1], [0.0, -4.0, 0.2, 0.1]])  # N·m; the yaw carries none
    tree = {**BASE, "robot": {"urdf": "arm4", "joints": list(joints),
                              "compliance": {"link4_pitch_joint": 0.02}}}
    sd = compliance_prior(build_config(tree), g, joints)
    np.testing.assert_allclose(sd, [0.0, np.radians(5.0) / 4.0, np.radians(5.0) / 4.0, 0.005])
    cfg = build_config(tree, overrides=[("filter.prior_compliance", 0.003)])
    np.testing.assert_allclose(compliance_prior(cfg, g, joints), [0.0, 0.003, 0.003, 0.005])


def test_compare_runs_two_filters_only_with_cores_and_memory_for_two(monkeypatch):
    import deflect_cli.resources as res
    from deflect_cli.commands import common

    cfg = build_config(BASE, overrides=[("filter.particles", 100_000)])
    need = res.filter_bytes(*common._filter_shape(cfg, None))
    monkeypatch.setattr(common.os, "cpu_count", lambda: 2)
    monkeypatch.setattr(res, "available_bytes", lambda: 3 * need)
    assert common.filters_at_once(cfg) == 2
    monkeypatch.setattr(res, "available_bytes", lambda: 2 * need - 1)  # one fits, two do not
    assert common.filters_at_once(cfg) == 1
    monkeypatch.setattr(res, "available_bytes", lambda: 3 * need)
    threaded = build_config(BASE, overrides=[("filter.particles", 100_000),
                                             ("filter.threads", 2)])
    assert common.filters_at_once(threaded) == 1  # two filters of two threads: 4 cores
    monkeypatch.setattr(common.os, "cpu_count", lambda: 1)
    assert common.filters_at_once(cfg) == 1
