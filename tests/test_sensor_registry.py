"""A new kind of sensor from this file alone, through the registry: a joint torque reading
(``sensor_msgs/JointState`` efforts) with a Gaussian on a fixed function of θeff, fused with the
encoders by the filter.

The toy model: the recorded effort of one joint is τ = a·sin(θeff_j) + noise. With a precise
torque sensor the filter must recover that joint's deflection, which the encoders alone cannot
see (naive FK keeps θref)."""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest

from deflect_cli import pipeline, sensors
from deflect_cli.angles import wrap
from deflect_cli.config import build_config
from deflect_cli.configkeys import key, number, string
from deflect_cli.errors import ConfigError
from deflect_cli.io.decode import DECODERS, JointStateDecoder, register_decoder
from deflect_cli.io.reader import StreamRequest
from deflect_cli.io.writer import write_recording
from deflect_cli.kinematics import RobotModel
from deflect_cli.sensors.base import PrepareContext, SensorKind, StepContext, Term
from deflect_cli.series import JointStateSeries, ObservationSeries, OutStream
from deflect_cli.simulate import SimulateSettings, simulate

from .conftest import ARM4_JOINTS

# ---------------------------------------------------------------- the kind, from scratch


class EffortDecoder(JointStateDecoder):
    """JointState efforts instead of positions."""

    field = "effort"


@dataclass(frozen=True, kw_only=True)
class TorqueSettings:
    name: str = key(string())
    topic: str = key(string())
    joint: str = key(string())
    gain: float = key(number(), 1.0)  # a in τ = a·sin(θeff_j)
    sigma: float = key(number(0.0, lo_open=True), 0.01)  # N·m


class TorqueTerm(Term):
    """Gaussian N(0, σ²) on τ_obs − a·sin(θeff_j)."""

    def __init__(self, name: str, col: int, gain: float, sigma: float) -> None:
        self.name, self.obs_size = name, 1
        self.col, self.gain, self.sigma = col, gain, sigma

    def loglik(self, ctx: StepContext, obs: np.ndarray, out: np.ndarray) -> None:
        z = (obs[0] - self.gain * np.sin(ctx.theta[self.col])) / self.sigma
        out[:] = -0.5 * z * z - np.log(self.sigma * np.sqrt(2.0 * np.pi))


class TorqueKind(SensorKind):
    section = "torque"
    settings = TorqueSettings

    def validate(self, item: TorqueSettings, sections: Mapping[str, Any]) -> None:
        if item.joint not in sections["robot"]["joints"]:
            raise ConfigError(f"torque.{item.name}.joint: '{item.joint}' is not a state joint")

    def frames(self, item: TorqueSettings) -> list[tuple[str, str]]:
        return []

    def requests(self, item: TorqueSettings, config: Any, truth: bool) -> list[StreamRequest]:
        return [StreamRequest(f"torque:{item.name}", item.topic, "effort")]

    def prepare(self, item: TorqueSettings, ctx: PrepareContext) -> None:
        s = ctx.series(f"torque:{item.name}")
        assert isinstance(s, JointStateSeries)
        col = s.names.index(item.joint)
        ctx.observations[item.name] = ObservationSeries(s.stamp_ns, s.position[:, [col]],
                                                        ctx.age_ns(None))

    def terms(self, item: TorqueSettings, robot: RobotModel) -> list[Term]:
        return [TorqueTerm(item.name, robot.joints.index(item.joint), item.gain, item.sigma)]


@pytest.fixture
def torque_kind() -> Iterator[None]:
    register_decoder("effort", EffortDecoder)
    sensors.register(TorqueKind())  # the one registry line
    try:
        yield
    finally:
        sensors.unregister("torque")
        DECODERS.pop("effort", None)


# ---------------------------------------------------------------- the test

GAIN, SIGMA = 2.0, 0.002


@pytest.fixture
def torque_recording(tmp_path):
    robot = RobotModel("arm4", ARM4_JOINTS)
    sim = simulate(robot, "/joint_states", [], [], SimulateSettings(duration_s=12.0), seed=5)
    truth = sim.truth_theta
    rng = np.random.default_rng(1)
    effort = np.zeros_like(truth.position)
    effort[:, 1] = GAIN * np.sin(truth.position[:, 1]) + rng.normal(0, SIGMA, len(truth))
    torque = JointStateSeries(truth.stamp_ns, truth.names, truth.position, effort)
    streams = [*sim.streams, OutStream("/torque", torque)]
    return write_recording(tmp_path / "torque.mcap", streams), truth


def _config(with_torque: bool) -> Any:
    tree: dict[str, Any] = {
        "robot": {"urdf": "arm4", "joints": list(ARM4_JOINTS)},
        "reference": {"topic": "/joint_states"},
        "filter": {"particles": 1024, "kappa_system": 1e4},
        "report": {"plots": False},
    }
    if with_torque:
        tree["torque"] = [{"name": "tau2", "topic": "/torque", "joint": "link2_pitch_joint",
                           "gain": GAIN, "sigma": SIGMA}]
    return build_config(tree)


def test_a_toy_kind_is_configured_read_aligned_and_fused(torque_kind, torque_recording):
    log, truth = torque_recording
    cfg = _config(with_torque=True)
    assert cfg.sensors["torque"][0].gain == GAIN  # its table, validated with its own keys
    with pytest.raises(ConfigError, match=r"torque\.tau2\.sigma: must be > 0"):
        cfg.with_overrides([("torque.tau2.sigma", 0.0)])
    inputs = pipeline.prepare(cfg, log)
    assert inputs.table.obs["tau2"].shape == (len(inputs.table.stamp_ns), 1)
    assert inputs.streams["tau2"]["kept"] == len(truth)
    res = pipeline.run(cfg, log)
    est = res.estimate["link2_pitch_joint"].to_numpy()
    true = np.interp(res.estimate["stamp_ns"], truth.stamp_ns, truth.position[:, 1])
    ref = res.estimate["link2_pitch_joint_ref"].to_numpy()
    err_fused = np.degrees(np.sqrt(np.mean(wrap(est - true) ** 2)))
    err_naive = np.degrees(np.sqrt(np.mean(wrap(ref - true) ** 2)))
    assert err_naive > 1.0  # the deflection the encoders cannot see
    assert err_fused < 0.3 * err_naive
    # the same config without the torque sensor: the filter has nothing but the encoders
    without = pipeline.run(_config(with_torque=False), log)
    est0 = without.estimate["link2_pitch_joint"].to_numpy()
    assert np.degrees(np.sqrt(np.mean(wrap(est0 - true) ** 2))) > 0.8 * err_naive


def test_unregistered_kinds_are_unknown_sections():
    with pytest.raises(ConfigError, match=r"unknown section \[torque\]"):
        build_config({"robot": {"urdf": "arm4", "joints": list(ARM4_JOINTS)},
                      "reference": {"topic": "/j"}, "torque": []})
