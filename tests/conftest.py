"""Shared test helpers: where the real data lives, and the sample arm."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"
ARM4_JOINTS = ("link1_yaw_joint", "link2_pitch_joint", "link3_pitch_joint", "link4_pitch_joint")


def robot_spec(name: str) -> dict[str, Any]:
    """The simulated robots of the accuracy tests (as benchmarks/accuracy.py has them): URDF,
    state joints, held joints, the frames carrying IMUs, the end effector."""
    if name == "arm4":
        return {"urdf": "arm4", "joints": list(ARM4_JOINTS), "imus": ["link2_imu", "link3_imu"],
                "ee": "grasp_point"}
    if name == "ur5":
        return {"urdf": str(shared_data("urdf", "ur5_robot.urdf")),
                "joints": ["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint",
                           "wrist_1_joint", "wrist_2_joint", "wrist_3_joint"],
                "imus": ["upper_arm_link", "forearm_link", "wrist_2_link"], "ee": "tool0"}
    if name == "panda":
        return {"urdf": str(shared_data("urdf", "panda.urdf")),
                "joints": [f"panda_joint{i}" for i in range(1, 8)],
                "hold": {"panda_finger_joint1": 0.02, "panda_finger_joint2": 0.02},
                "imus": ["panda_link2", "panda_link4", "panda_link6"], "ee": "panda_hand"}
    raise ValueError(f"no robot {name!r}: arm4, ur5 or panda")


def shared_data(*parts: str) -> Path:
    """A file of ../shared/data, or skip the test with a reason (a user's clone has none)."""
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"{p} is absent (../shared/data is only on the developers' machines)")
    return p


@pytest.fixture
def arm4():
    from deflect_cli.kinematics import RobotModel

    return RobotModel("arm4", ARM4_JOINTS)
