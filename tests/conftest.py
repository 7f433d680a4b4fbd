"""Shared test helpers: where the real data lives, and the sample arm."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"
ARM4_JOINTS = ("link1_yaw_joint", "link2_pitch_joint", "link3_pitch_joint", "link4_pitch_joint")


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
