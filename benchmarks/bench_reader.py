"""Benchmark read_streams against rosbags' own raw iteration, per recording format.

Generates (in a temp dir, or ``--dir`` to keep them) a recording with joint states at 100 Hz
(7 joints), two IMUs at 200 Hz and a marker at 30 Hz, writes it as a ROS1 bag, a ROS2 mcap bag,
a ROS2 sqlite3 bag and a bare MCAP, then prints messages/s and the peak resident memory
(``ru_maxrss``) of each mode on the same file, every measurement in a fresh child process so
the figures do not mix; each figure is the median of ``--repeat`` children, and the load
average is printed with each row (the machines are shared: a loaded one gives less).

Modes: ``read`` is ``read_streams`` (its fast path) with numba's runtime initialised before the
clock starts (a ``deflect run`` pays that once for the filter's kernels anyway), ``readcold``
the same including it (about a second: numba loads its targets and scipy.linalg on the first
compiled call of a process), ``rosbags`` is ``read_streams`` forced onto rosbags (the path of
before the fast one), ``raw`` is rosbags' own ``AnyReader.messages`` + ``deserialize``; ``bulk``
and ``cold`` are ``rawsource.read_raw`` + ``bulk.decode_bulk`` alone, into numeric tables.

Usage: python benchmarks/bench_reader.py [--minutes 10] [--repeat 3] [--dir DIR] [--modes ...]
"""

from __future__ import annotations

import argparse
import json
import os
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


def bulk_tables(path: Path) -> int:
    """Raw source + bulk decode into the numeric tables the reader's accumulators hold: per
    stream header and log times, a usable flag, and the values (joints (N, J) with NaN where a
    message lacks a joint; Imu gyro, accel, quaternion and has-orientation; pose (N, 7))."""
    from deflect_cli.io.bulk import ImuTable, JointStateTable, PoseTable, decode_bulk
    from deflect_cli.io.rawsource import read_raw

    raw = read_raw(path, [r.topic for r in REQUESTS])
    n = 0
    for r in REQUESTS:
        src = raw[r.topic]
        tab = decode_bulk(src.msgtype, src.data, src.ros1)
        usable = tab.ok.copy()
        if isinstance(tab, JointStateTable):
            names: dict[str, int] = {}
            cols = [np.array([names.setdefault(j, len(names)) for j in lay]) for lay in tab.layouts]
            sizes = np.array([len(lay) for lay in tab.layouts] + [0])
            usable &= tab.position_len == sizes[tab.layout]
            vals = np.full((len(tab), len(names)), np.nan)
            start = tab.position_start
            for k, c in enumerate(cols):
                rows = np.flatnonzero(usable & (tab.layout == k))
                vals[rows[:, None], c[None, :]] = tab.position[start[rows][:, None]
                                                               + np.arange(c.shape[0])]
        elif isinstance(tab, ImuTable):
            vals = np.concatenate([tab.angular_velocity, tab.linear_acceleration,
                                   tab.orientation], axis=1)
            _has_q = tab.orientation_covariance[:, 0] != -1.0
        else:
            assert isinstance(tab, PoseTable)
            vals = np.concatenate([tab.position, tab.orientation], axis=1)
        _times = (tab.stamp_ns, src.log_ns)
        n += int(np.count_nonzero(usable))
    return n


def child(mode: str, path: Path) -> None:
    """Run one measurement and print ``{"s": seconds, "n": messages, "rss_mb": peak}``."""
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    fn: Callable[[], int]
    if mode in ("bulk", "read"):  # numba's runtime up before the clock (one tiny compiled
        from deflect_cli.io.bulk import decode_bulk  # call): a deflect run pays it anyway

        decode_bulk("sensor_msgs/msg/Imu", [], False)
    if mode in ("bulk", "cold"):
        def fn() -> int:
            return bulk_tables(path)
    elif mode in ("read", "readcold", "rosbags"):
        fast = mode != "rosbags"

        def fn() -> int:
            res = read_streams(path, REQUESTS, fast=fast)
            return sum(c.kept for c in res.counts.values())
    else:
        def fn() -> int:
            return raw_iteration(path)
    t0 = time.perf_counter()
    c0 = time.process_time()
    n = fn()
    dt = time.perf_counter() - t0
    cpu = time.process_time() - c0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    growth = (peak - base) / 1024
    print(json.dumps({"s": dt, "cpu_s": cpu, "n": n, "rss_mb": peak / 1024,
                      "rss_growth_mb": growth}))


def measure(mode: str, path: Path, repeat: int) -> dict[str, float]:
    """The median run (by time) of ``repeat`` fresh children."""
    runs = []
    for _ in range(repeat):
        out = subprocess.run([sys.executable, __file__, "--child", mode, str(path)],
                             capture_output=True, text=True, check=True)
        runs.append(dict(json.loads(out.stdout.strip().splitlines()[-1])))
    return sorted(runs, key=lambda r: r["s"])[len(runs) // 2]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--repeat", type=int, default=3, help="children per figure (median)")
    ap.add_argument("--modes", default="read,readcold,rosbags,raw",
                    help="comma-separated: read (read_streams, numba's runtime loaded before "
                         "the clock), readcold (in a fresh process), rosbags (read_streams "
                         "forced onto rosbags), raw (AnyReader + deserialise), bulk, cold "
                         "(read_raw + decode_bulk alone)")
    ap.add_argument("--dir", type=Path, help="keep the recordings here (written once, reused)")
    ap.add_argument("--child", nargs=2, metavar=("MODE", "PATH"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.child[0], Path(args.child[1]))
        return
    streams = make_streams(args.minutes)
    n_msgs = sum(len(s.series) for s in streams)
    print(f"recording: {args.minutes:g} min, {n_msgs} messages "
          "(joint states 100 Hz x7 joints, 2 IMUs 200 Hz, marker 30 Hz)")
    modes = args.modes.split(",")
    label = {"read": "read_streams", "readcold": "read cold", "rosbags": "read rosbags",
             "raw": "raw AnyReader", "bulk": "bulk", "cold": "bulk cold"}
    print(f"load average before: {', '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(f"{'format':<13}{'size MB':>9}{'write s':>9}"
          + "".join(f"{label[m] + ' msg/s':>20}{'(cpu)':>10}{'rss MB':>8}" for m in modes)
          + "   (msg/s by wall time, and by the child's CPU time; rss = peak of the process)")
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.dir or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        for fmt, name, storage in [("ros1", "r.bag", None), ("ros2-mcap", "r_mcap", "mcap"),
                                   ("ros2-sqlite3", "r_sql", "sqlite3"), ("mcap", "r.mcap", None)]:
            t0 = time.perf_counter()
            p = folder / f"{args.minutes:g}min_{name}"
            if not p.exists():
                write_recording(p, streams, storage=storage)
            wt = time.perf_counter() - t0
            size = sum(f.stat().st_size for f in ([p] if p.is_file() else p.rglob("*")))
            res = {m: measure(m, p, args.repeat) for m in modes}
            assert all(r["n"] == n_msgs for r in res.values()), (res, n_msgs)
            print(f"{fmt:<13}{size / 2**20:>9.1f}{wt:>9.1f}"
                  + "".join(f"{n_msgs / res[m]['s']:>20,.0f}{n_msgs / res[m]['cpu_s']:>10,.0f}"
                            f"{res[m]['rss_mb']:>8.0f}" for m in modes)
                  + f"   (load {os.getloadavg()[0]:.2f})", flush=True)


if __name__ == "__main__":
    main()
