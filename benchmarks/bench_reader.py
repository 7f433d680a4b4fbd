"""Benchmark read_streams against rosbags' own raw iteration, per recording format.

Generates (in a temp dir) a recording with joint states at 100 Hz (7 joints), two IMUs at
200 Hz and a marker at 30 Hz, writes it as a ROS1 bag, a ROS2 mcap bag, a ROS2 sqlite3 bag and a
bare MCAP, then prints messages/s of ``read_streams`` and of ``AnyReader.messages`` +
``deserialize`` on the same file, and the peak resident memory (``ru_maxrss``) of each, every
measurement in a fresh child process so the figures do not mix.

Usage: python benchmarks/bench_reader.py [--minutes 10]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from deflect_cli.io.reader import StreamRequest, read_streams
from deflect_cli.io.writer import write_recording
from deflect_cli.series import ImuSeries, JointStateSeries, OutStream, PoseSeries

T0 = 1_700_000_000_000_000_000


def make_streams(minutes: float) -> list[OutStream]:
    rng = np.random.default_rng(0)
    dur = minutes * 60.0

    def stamps(rate: float, off: int) -> np.ndarray:
        return T0 + off + np.round(np.arange(int(dur * rate)) * 1e9 / rate).astype(np.int64)

    t_js = stamps(100, 0)
    js = JointStateSeries(t_js, tuple(f"joint{k}" for k in range(1, 8)),
                          rng.uniform(-2, 2, size=(len(t_js), 7)))
    out = [OutStream("/joint_states", js)]
    for k in (1, 2):
        t = stamps(200, k * 1_000_000)
        out.append(OutStream(f"/imu{k}", ImuSeries(t, rng.normal(size=(len(t), 3)),
                                                   rng.normal(size=(len(t), 3)) + [0, 0, 9.8])))
    t_m = stamps(30, 3_000_000)
    q = rng.normal(size=(len(t_m), 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    out.append(OutStream("/marker", PoseSeries(t_m, rng.normal(size=(len(t_m), 3)), q),
                         frame_id="camera"))
    return out


REQUESTS = [
    StreamRequest("reference", "/joint_states", "joint_states"),
    StreamRequest("imu:1", "/imu1", "imu"),
    StreamRequest("imu:2", "/imu2", "imu"),
    StreamRequest("marker", "/marker", "pose"),
]


def raw_iteration(path: Path) -> int:
    from rosbags.highlevel import AnyReader

    n = 0
    with AnyReader([path]) as r:
        for c, _t, raw in r.messages():
            r.deserialize(raw, c.msgtype)
            n += 1
    return n


def child(mode: str, path: Path) -> None:
    """Run one measurement and print ``{"s": seconds, "n": messages, "rss_mb": peak}``."""
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    fn: Callable[[], int]
    if mode == "read":
        def fn() -> int:
            res = read_streams(path, REQUESTS)
            return sum(c.kept for c in res.counts.values())
    else:
        def fn() -> int:
            return raw_iteration(path)
    t0 = time.perf_counter()
    n = fn()
    dt = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    growth = (peak - base) / 1024
    print(json.dumps({"s": dt, "n": n, "rss_mb": peak / 1024, "rss_growth_mb": growth}))


def measure(mode: str, path: Path) -> dict[str, float]:
    out = subprocess.run([sys.executable, __file__, "--child", mode, str(path)],
                         capture_output=True, text=True, check=True)
    return dict(json.loads(out.stdout.strip().splitlines()[-1]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--child", nargs=2, metavar=("MODE", "PATH"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.child[0], Path(args.child[1]))
        return
    streams = make_streams(args.minutes)
    n_msgs = sum(len(s.series) for s in streams)
    print(f"recording: {args.minutes:g} min, {n_msgs} messages "
          "(joint states 100 Hz x7 joints, 2 IMUs 200 Hz, marker 30 Hz)")
    print(f"{'format':<13}{'size MB':>9}{'write s':>9}{'read_streams msg/s':>20}"
          f"{'rss MB':>9}{'raw AnyReader msg/s':>21}{'rss MB':>9}   (rss = peak of the process)")
    with tempfile.TemporaryDirectory() as tmp:
        for fmt, name, storage in [("ros1", "r.bag", None), ("ros2-mcap", "r_mcap", "mcap"),
                                   ("ros2-sqlite3", "r_sql", "sqlite3"), ("mcap", "r.mcap", None)]:
            t0 = time.perf_counter()
            p = write_recording(Path(tmp) / name, streams, storage=storage)
            wt = time.perf_counter() - t0
            size = sum(f.stat().st_size for f in ([p] if p.is_file() else p.rglob("*")))
            a = measure("read", p)
            b = measure("raw", p)
            assert a["n"] == b["n"] == n_msgs, (a, b, n_msgs)
            print(f"{fmt:<13}{size / 2**20:>9.1f}{wt:>9.1f}{n_msgs / a['s']:>20,.0f}"
                  f"{a['rss_mb']:>9.0f}{n_msgs / b['s']:>21,.0f}{b['rss_mb']:>9.0f}")


if __name__ == "__main__":
    main()
