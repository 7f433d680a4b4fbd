"""Synthetic recordings for the io tests: a deterministic set of streams and writers for each
format (ROS1 bag, ROS2 mcap bag, ROS2 sqlite3 bag, bare MCAP)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from deflect_cli.io.writer import write_recording
from deflect_cli.series import ImuSeries, JointStateSeries, OutStream, PoseSeries

T0 = 1_700_000_000_000_000_000  # ns
JOINTS = ("joint_a", "joint_b", "joint_c")
FORMATS = {"ros1": ("rec.bag", None), "ros2-mcap": ("rec_mcap", "mcap"),
           "ros2-sqlite3": ("rec_sqlite", "sqlite3"), "mcap": ("rec.mcap", None)}


def _stamps(rate_hz: float, duration_s: float, offset_ns: int = 0) -> np.ndarray:
    n = int(duration_s * rate_hz)
    return T0 + offset_ns + np.round(np.arange(n) * 1e9 / rate_hz).astype(np.int64)


def _unit_quats(n: int, rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q


def synthetic_series(duration_s: float = 2.0, seed: int = 7) -> dict[str, object]:
    """The synthetic recording's series, keyed by a short name."""
    rng = np.random.default_rng(seed)
    t_js = _stamps(50, duration_s)
    pos = rng.uniform(-1, 1, size=(len(t_js), 3))
    for i, j in ((5, 1), (17, 2), (30, 0)):  # messages lacking one joint
        if i < len(t_js):
            pos[i, j] = np.nan
    js = JointStateSeries(t_js, JOINTS, pos)
    imus = {}
    for k, name in enumerate(("link2", "link3")):
        t = _stamps(200, duration_s, offset_ns=1_000_000 * (k + 1))
        g = rng.normal(scale=0.3, size=(len(t), 3))
        a = rng.normal(scale=0.2, size=(len(t), 3)) + np.array([0.0, 0.0, 9.80665])
        imus[name] = ImuSeries(t, g, a)
    t_m = _stamps(30, duration_s, offset_ns=3_000_000)
    keep = np.ones(len(t_m), dtype=bool)
    keep[20:32] = False  # a dropout of 0.4 s (for a 2 s recording)
    t_m = t_m[keep]
    marker = PoseSeries(t_m, rng.uniform(-1, 1, size=(len(t_m), 3)), _unit_quats(len(t_m), rng))
    t_tf = _stamps(20, duration_s, offset_ns=5_000_000)
    tf = PoseSeries(t_tf, rng.uniform(-1, 1, size=(len(t_tf), 3)), _unit_quats(len(t_tf), rng))
    return {"joints": js, "imu:link2": imus["link2"], "imu:link3": imus["link3"],
            "marker": marker, "tf": tf}


def synthetic_streams(duration_s: float = 2.0) -> list[OutStream]:
    s = synthetic_series(duration_s)
    js = s["joints"]
    assert isinstance(js, JointStateSeries)
    return [
        OutStream("/joint_states", js, record_ns=js.stamp_ns + 2_000_000),
        OutStream("/imu/link2", s["imu:link2"], frame_id="link2_imu"),  # type: ignore[arg-type]
        OutStream("/imu/link3", s["imu:link3"], frame_id="link3_imu"),  # type: ignore[arg-type]
        OutStream("/marker/ee", s["marker"], frame_id="camera"),  # type: ignore[arg-type]
        OutStream("/tf", s["tf"], frame_id="odom", child_frame_id="base",  # type: ignore[arg-type]
                  msgtype="tf2_msgs/msg/TFMessage"),
    ]


def write_all_formats(tmp: Path, streams: list[OutStream]) -> dict[str, Path]:
    """Write ``streams`` once per format; return format -> path."""
    out = {}
    for fmt, (name, storage) in FORMATS.items():
        out[fmt] = write_recording(tmp / name, streams, storage=storage)
    return out
