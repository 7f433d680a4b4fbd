"""robot.base_frame tilted from the model root: positions and marker poses are reported in the
base frame, while IMU orientations stay in the gravity-aligned world (the root). Before, the IMU
terms compared world orientations with base-frame FK: a 0.3 rad tilt took the end-effector error
from 6.7 mm to 711 mm."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import tomli_w

from deflect_cli import pipeline, quat
from deflect_cli.angles import wrap
from deflect_cli.config import load_config
from deflect_cli.kinematics import resolve_urdf

from .conftest import ARM4_JOINTS


def _tilted_urdf(folder: Path) -> Path:
    """arm4 with one more frame, ``camera_base``, fixed to base_link and tilted by 0.3 rad."""
    text = resolve_urdf("arm4").read_text()
    extra = ('  <link name="camera_base"/>\n'
             '  <joint name="camera_base_joint" type="fixed">\n'
             '    <parent link="base_link"/><child link="camera_base"/>\n'
             '    <origin xyz="0.2 -0.1 0.05" rpy="0.3 -0.1 0.2"/>\n'
             '  </joint>\n</robot>')
    path = folder / "arm4_tilted.urdf"
    path.write_text(text.replace("</robot>", extra))
    return path


def _run(folder: Path, base_frame: str | None, log: Path | None = None) -> tuple[Path, float]:
    robot = {"urdf": str(_tilted_urdf(folder)), "joints": list(ARM4_JOINTS)}
    if base_frame is not None:
        robot["base_frame"] = base_frame
    tree = {
        "robot": robot,
        "reference": {"topic": "/joint_states"},
        "imu": [{"name": n, "topic": f"/imu/{n}", "frame": f"{n}_imu"}
                for n in ("link2", "link3")],
        # the IMUs only: the marker is scored, never fused, so the IMU terms carry the run
        "marker": [{"name": "ee", "topic": "/marker/ee", "frame": "grasp_point",
                    "role": "truth"}],
        "report": {"frames": ["grasp_point"], "plots": False},
        "simulate": {"duration_s": 20.0, "marker_position_noise": 0.003},
    }
    cfg_path = folder / f"cfg_{base_frame}.toml"
    cfg_path.write_text(tomli_w.dumps(tree))
    cfg = load_config(cfg_path)
    if log is None:  # the simulator writes marker poses in the config's base frame
        from deflect_cli.pipeline.simulate import simulate, write_simulation

        log = write_simulation(simulate(cfg, seed=4), folder / f"rec_{base_frame}.mcap")
    res = pipeline.run(cfg, log)
    truth = res.inputs.truth_joints
    assert truth is not None
    ok = np.isfinite(truth).all(axis=1)
    fk = res.inputs.robot.batched_fk(["grasp_point"])
    est = fk(wrap(res.filter.mean[ok]))[0][:, 0]
    return log, float(np.mean(np.linalg.norm(est - fk(truth[ok])[0][:, 0], axis=1)) * 1e3)


def test_a_tilted_base_frame_gives_the_same_accuracy(tmp_path):
    _, untilted = _run(tmp_path, None)
    _, tilted = _run(tmp_path, "camera_base")
    assert untilted < 5.0  # mm: a working filter
    assert abs(tilted - untilted) <= 0.1 * untilted + 0.2, (tilted, untilted)


def test_imu_term_is_in_the_world_and_the_fk_in_the_base(tmp_path):
    # the term's world-frame correction: the same observation and particles give the same
    # likelihood whether the FK is in the root or in a tilted base frame
    from deflect_cli.kinematics import RobotModel
    from deflect_cli.sensors.base import StepContext
    from deflect_cli.sensors.imu import FrameOrientation

    urdf = _tilted_urdf(tmp_path)
    root = RobotModel(urdf, ARM4_JOINTS)
    base = RobotModel(urdf, ARM4_JOINTS, base_frame="camera_base")
    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, size=(64, 4))
    q_obs = quat.normalize(rng.normal(size=4))
    lam = np.array([-500.0, -300.0, -100.0, 0.0])
    out = []
    for robot in (root, base):
        fk = robot.batched_fk(["link3_imu"])
        pos, q = fk(x)
        term = FrameOrientation("i", "link3_imu", lam, world_from_base=robot.base_rotation())
        term.bind({"link3_imu": 0})
        ctx = StepContext(np.ascontiguousarray(x.T), np.ascontiguousarray(pos.transpose(1, 2, 0)),
                          np.ascontiguousarray(q.transpose(1, 2, 0)))
        ll = np.empty(64)
        term.loglik(ctx, q_obs, ll)
        out.append(ll)
    assert not np.allclose(base.base_rotation(), [0, 0, 0, 1])
    np.testing.assert_allclose(out[1], out[0], rtol=1e-10, atol=1e-10)
