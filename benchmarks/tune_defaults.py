"""Which filter settings measure best on simulated recordings of several robots?

deflect's defaults come from this script (DESIGN.md: defaults are the settings that measure best
on simulations). For each robot (the sample arm, and UR5 and Panda from the example-robot-data
package), it writes a config with two link IMUs and an end-effector marker, simulates a
recording with `deflect simulate`, sweeps the filter keys with `deflect sweep`'s engine, and
prints the truth error per setting averaged over the robots. Run by hand:

    .venv/bin/python benchmarks/tune_defaults.py [--duration 30] [--workers 2]
"""

from __future__ import annotations

import argparse
import tempfile
from importlib import metadata
from pathlib import Path

import pandas as pd

from deflect_cli.config import load_config
from deflect_cli.pipeline.simulate import simulate, write_simulation
from deflect_cli.pipeline.sweep import sweep


def erd_urdf(rel: str) -> str:
    for f in metadata.files("example-robot-data") or []:
        if str(f).endswith(rel):
            return str(f.locate())
    raise SystemExit(f"example-robot-data has no {rel} (pip install '.[test]')")


ROBOTS = {
    "arm4": ("arm4",
             ["link1_yaw_joint", "link2_pitch_joint", "link3_pitch_joint", "link4_pitch_joint"],
             ("link2_imu", "link3_imu"), "grasp_point"),
    "ur5": (None, ["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint",
                   "wrist_2_joint", "wrist_3_joint"], ("upper_arm_link", "forearm_link"),
            "tool0"),
    "panda": (None, [f"panda_joint{i}" for i in range(1, 8)], ("panda_link3", "panda_link5"),
              "panda_hand"),
}
URDFS = {"ur5": "ur_description/urdf/ur5_robot.urdf", "panda": "panda_description/urdf/panda.urdf"}


def write_config(folder: Path, name: str, duration: float) -> Path:
    urdf, joints, imus, ee = ROBOTS[name]
    urdf = urdf or erd_urdf(URDFS[name])
    hold = '\nhold = { panda_finger_joint1 = 0.02, panda_finger_joint2 = 0.02 }' \
        if name == "panda" else ""
    imu_tables = "".join(
        f'\n[[imu]]\nname = "imu{i}"\ntopic = "/imu/imu{i}"\nframe = "{f}"\n'
        for i, f in enumerate(imus)
    )
    text = f'''[robot]
urdf = "{urdf}"
joints = {joints!r}{hold}

[reference]
topic = "/joint_states"
{imu_tables}
[[marker]]
name = "ee"
topic = "/marker/ee"
frame = "{ee}"
covariance = [0.0001, 0.0001, 0.0001]

[report]
frames = ["{ee}"]
plots = false

[simulate]
duration_s = {duration}
imu_rate_hz = 100.0
'''.replace("'", '"')
    path = folder / f"{name}.toml"
    path.write_text(text)
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    grids = ["filter.state=absolute,offset", "filter.kappa_system=5.0,100.0,1000.0,1e4",
             "filter.kappa_initial=0.1,1.0"]
    keys = ["filter.state", "filter.kappa_system", "filter.kappa_initial"]
    tables = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        for name in ROBOTS:
            cfg_path = write_config(folder, name, args.duration)
            cfg = load_config(cfg_path)
            log = folder / f"{name}.mcap"
            write_simulation(simulate(cfg, seed=1), log)
            out = sweep(cfg_path, [str(log)], folder / f"sweep_{name}", grids, [],
                        workers=args.workers)
            t = out.table.assign(robot=name)
            tables.append(t)
            print(f"{name}: {len(t)} cells, best "
                  f"{t.iloc[0][keys].tolist()}"
                  f" at {t['objective'].iloc[0]:.2f} mm")
    allt = pd.concat(tables)
    piv = allt.pivot_table(index=keys, columns="robot", values="position_mean_mm")
    piv["mean"] = piv.mean(axis=1)
    print("\nmean end-effector position error (mm) per setting, truth from the simulator:")
    print(piv.sort_values("mean").to_string(float_format=lambda v: f"{v:8.2f}"))


if __name__ == "__main__":
    main()
