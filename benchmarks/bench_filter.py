"""Filter steps per second on the sample arm: 2 orientation sensors, 1 position sensor, the
reference term; N = 256, 2048, 16384. Two ways: ``ParticleFilter.run`` over a recording (the
compiled tick loop, what ``deflect run`` uses; one thread, and two at N = 16384; the steps
after the first, whose tempered weighting is timed apart; two threads also in rounds beside one
thread and beside two one-thread processes at once, what the machine's two cores give at that
moment) and
``ParticleFilter.step`` tick by tick (the Python step loop a term without a compiled kernel
gets). In the same run, the same work done the straightforward way (a per-particle loop over
pinocchio.framesForwardKinematics, numpy for the rest) at N = 2048.

Run by hand (never a test): ``make bench`` or ``.venv/bin/python benchmarks/bench_filter.py``.
Prints figures; single-threaded BLAS so that the numbers are one core's.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", str(min(2, os.cpu_count() or 1)))

import argparse  # noqa: E402
import multiprocessing  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402
from multiprocessing.connection import Connection  # noqa: E402

import numpy as np  # noqa: E402
import pinocchio as pin  # noqa: E402

from deflect_cli import quat  # noqa: E402
from deflect_cli.angles import wrap  # noqa: E402
from deflect_cli.distributions import (  # noqa: E402
    bingham_log_normalizer,
    circular_interval,
    vonmises_logpdf,
)
from deflect_cli.filter import FilterSettings, ParticleFilter, threading_layer  # noqa: E402
from deflect_cli.kinematics import RobotModel  # noqa: E402
from deflect_cli.sensors.imu import FrameOrientation  # noqa: E402
from deflect_cli.sensors.marker import FramePose  # noqa: E402
from deflect_cli.sensors.reference import ReferenceAngles  # noqa: E402

JOINTS = ["link1_yaw_joint", "link2_pitch_joint", "link3_pitch_joint", "link4_pitch_joint"]
FRAMES = ["link2_imu", "link3_imu", "grasp_point"]
LAM = np.array([-800.0, -800.0, 0.0, 0.0])
TRUTH = np.radians([30.0, 60.0, 20.0, -10.0])


def observations(robot: RobotModel) -> list[np.ndarray]:
    ref = TRUTH + np.radians([3.0, -4.0, 3.0, 2.0])
    return [ref, robot.frame_pose(TRUTH, FRAMES[0])[1], robot.frame_pose(TRUTH, FRAMES[1])[1],
            robot.frame_pose(TRUTH, FRAMES[2])[0]]


def bench_deflect(robot: RobotModel, N: int, seconds: float) -> tuple[float, float, float]:
    pf = ParticleFilter(robot, _terms(), FilterSettings(particles=N, seed=0))
    obs = observations(robot)
    for _ in range(20):  # warm-up (JIT from the on-disk cache, buffers)
        pf.step(obs[0], obs)
    # chunks of 20 steps; this VM's timing is noisy, so report the best and the median chunk
    chunk_rates = []
    t_end = time.perf_counter() + seconds
    while time.perf_counter() < t_end:
        t0 = time.perf_counter()
        for _ in range(20):
            pf.step(obs[0], obs)
        chunk_rates.append(20 / (time.perf_counter() - t0))
    tracemalloc.start()
    for _ in range(50):
        pf.step(obs[0], obs)
    a = tracemalloc.get_traced_memory()[0]
    for _ in range(500):
        pf.step(obs[0], obs)
    b = tracemalloc.get_traced_memory()[0]
    tracemalloc.stop()
    return float(np.max(chunk_rates)), float(np.median(chunk_rates)), (b - a) / 500


def _terms() -> list:
    return [ReferenceAngles(4, 15.0), FrameOrientation("imu2", FRAMES[0], LAM),
            FrameOrientation("imu3", FRAMES[1], LAM), FramePose("ee", FRAMES[2], [1e-4] * 3)]


def _recording(robot: RobotModel, ticks: int) -> tuple[np.ndarray, list[np.ndarray]]:
    # a static recording of ticks + 1 ticks: the reference angles and each term's rows
    obs = observations(robot)
    return np.tile(obs[0], (ticks + 1, 1)), [np.tile(o, (ticks + 1, 1)) for o in obs]


def _timed_run(robot: RobotModel, settings: FilterSettings, reference: np.ndarray,
               rows: list[np.ndarray]) -> tuple[float, float]:
    """One fresh filter over the recording: steps/s over the ticks after the first, and the
    first (tempered) tick's time (s)."""
    pf = ParticleFilter(robot, _terms(), settings)
    t0 = time.perf_counter()
    pf.run(reference[:1], [r[:1] for r in rows])
    t1 = time.perf_counter()
    pf.run(reference[1:], [r[1:] for r in rows])
    return (reference.shape[0] - 1) / (time.perf_counter() - t1), t1 - t0


def bench_compiled(robot: RobotModel, N: int, threads: int, ticks: int,
                   repeats: int) -> tuple[float, float, float]:
    """Steps per second of ParticleFilter.run over ``ticks`` ticks after the first (best,
    median of ``repeats``), and the first tick's time (median, s): the first tick's tempered
    weighting is a Python step of its own (~6 likelihood stages with 3 moves each), paid once a
    recording, which would otherwise weigh on a short run as ~90 steps at N = 16384."""
    reference, rows = _recording(robot, ticks)
    settings = FilterSettings(particles=N, seed=0, threads=threads)
    ParticleFilter(robot, _terms(), settings).run(reference[:50], [r[:50] for r in rows])
    runs = [_timed_run(robot, settings, reference, rows) for _ in range(repeats)]
    rates = [r for r, _ in runs]
    return float(np.max(rates)), float(np.median(rates)), float(np.median([f for _, f in runs]))


def _worker(conn: Connection, N: int, ticks: int) -> None:
    """A process that runs a one-thread filter over ``ticks`` ticks when told to start (at
    the time.time() it is sent) and sends back its steps/s; None ends it."""
    robot = RobotModel("arm4", JOINTS)
    reference, rows = _recording(robot, ticks)
    settings = FilterSettings(particles=N, seed=0, threads=1)
    _timed_run(robot, settings, reference, rows)
    conn.send(0.0)
    while (start := conn.recv()) is not None:
        while time.time() < start:
            time.sleep(1e-4)
        conn.send(_timed_run(robot, settings, reference, rows)[0])


def bench_threads_paired(robot: RobotModel, N: int, ticks: int, rounds: int
                         ) -> tuple[list[float], list[float]]:
    """Two threads against one at N in rounds of three runs: one thread, two threads, and
    two one-thread filters in two processes at once. Returns each round's ratios to its
    one-thread run: two threads' steps/s, and the two processes' steps/s together, which is
    what the machine's two cores give at that moment (the ceiling of any two-thread figure).
    This VM's speed drifts from minute to minute, and its second vCPU is at some moments not a
    free core; runs a second apart follow that less than two medians taken a minute apart."""
    reference, rows = _recording(robot, ticks)
    ctx = multiprocessing.get_context("spawn")  # OpenMP's threads do not survive a fork
    pipes = [ctx.Pipe() for _ in range(2)]
    procs = [ctx.Process(target=_worker, args=(child, N, ticks)) for _, child in pipes]
    for p in procs:
        p.start()
    for conn, _ in pipes:
        conn.recv()
    threads, ceiling = [], []
    try:
        for _ in range(rounds):
            one, _ = _timed_run(robot, FilterSettings(particles=N, seed=0, threads=1),
                                reference, rows)
            two, _ = _timed_run(robot, FilterSettings(particles=N, seed=0, threads=2),
                                reference, rows)
            start = time.time() + 0.05
            for conn, _ in pipes:
                conn.send(start)
            both = sum(conn.recv() for conn, _ in pipes)
            threads.append(two / one)
            ceiling.append(both / one)
    finally:
        for conn, _ in pipes:
            conn.send(None)
        for p in procs:
            p.join()
    return threads, ceiling


class LoopFilter:
    """The same filter written the straightforward way: one Pinocchio call per particle."""

    def __init__(self, robot: RobotModel, N: int, seed: int = 0) -> None:
        self.robot = robot
        self.model = robot.model
        self.data = robot.model.createData()
        self.fids = [robot.model.getFrameId(f) for f in FRAMES]
        self.rng = np.random.default_rng(seed)
        self.N = N
        self.x = wrap(self.rng.vonmises(0.0, 0.1, size=(N, 4)))
        self.logc = float(bingham_log_normalizer(LAM))

    def step(self, obs: list[np.ndarray]) -> None:
        N = self.N
        self.x = wrap(self.x + self.rng.vonmises(0.0, 5.0, size=self.x.shape))
        pos = np.empty((N, 3))
        q2 = np.empty((N, 4))
        q3 = np.empty((N, 4))
        for i in range(N):
            pin.framesForwardKinematics(self.model, self.data, self.robot.q_full(self.x[i]))
            q2[i] = pin.Quaternion(self.data.oMf[self.fids[0]].rotation).coeffs()
            q3[i] = pin.Quaternion(self.data.oMf[self.fids[1]].rotation).coeffs()
            pos[i] = self.data.oMf[self.fids[2]].translation
        ll = vonmises_logpdf(obs[0] - self.x, 15.0).sum(axis=1)
        for q_obs, q in ((obs[1], q2), (obs[2], q3)):
            r = quat.mul(q_obs, quat.conj(q))
            ll += (r**2 @ LAM) - self.logc
        d = obs[3] - pos
        ll += -0.5 * np.sum(d**2, axis=1) / 1e-4
        w = np.exp(ll - ll.max())
        w /= w.sum()
        circular_interval(self.x, weights=w, level=0.95)
        u = (np.arange(N) + self.rng.random(N)) / N
        idx = np.minimum(np.searchsorted(np.cumsum(w), u), N - 1)
        self.x = self.x[idx]


def bench_loop(robot: RobotModel, N: int, steps: int) -> float:
    lf = LoopFilter(robot, N)
    obs = observations(robot)
    lf.step(obs)
    t0 = time.perf_counter()
    for _ in range(steps):
        lf.step(obs)
    return steps / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3.0, help="time per N")
    ap.add_argument("--loop-steps", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=5, help="runs per compiled figure")
    args = ap.parse_args()
    robot = RobotModel("arm4", JOINTS)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"Python {platform.python_version()}, numpy {np.__version__}, numba's threading "
          f"layer {threading_layer()!r} (on 'workqueue' filter.threads > 1 runs one thread)")
    print("deflect ParticleFilter.run (compiled tick loop), arm4, 2 Bingham + 1 Gaussian + "
          "reference terms")
    compiled = {}
    for N, threads, ticks in ((256, 1, 4000), (2048, 1, 2000), (16384, 1, 1000),
                              (16384, 2, 1000)):
        if threads > (os.cpu_count() or 1):
            continue
        best, median, first = bench_compiled(robot, N, threads, ticks, args.repeats)
        compiled[N, threads] = median
        print(f"  N = {N:6d}, {threads} thread{'s' if threads > 1 else ' '}: {median:9.0f} "
              f"steps/s median, {best:9.0f} best ({1e6 / median:8.1f} µs/step; the first, "
              f"tempered tick {1e3 * first:.1f} ms)")
    if (16384, 2) in compiled:
        print(f"  two threads at N = 16384: {compiled[16384, 2] / compiled[16384, 1]:.2f}x one "
              f"(the two medians above, taken a minute apart; the rounds below pair them)")
        rounds = 2 * args.repeats + 1
        two, ceiling = bench_threads_paired(robot, 16384, 500, rounds)
        print(f"  two threads at N = 16384, {rounds} rounds (one thread, two threads, two "
              f"one-thread processes at once): two threads {np.median(two):.2f}x one "
              f"(median; {min(two):.2f}-{max(two):.2f})")
        print(f"    the two processes together {np.median(ceiling):.2f}x one "
              f"({min(ceiling):.2f}-{max(ceiling):.2f}): what the two cores gave; two threads "
              f"reached {np.median(np.divide(two, ceiling)):.0%} of it (median of the rounds)")
    print("deflect ParticleFilter.step (Python step loop), same terms")
    rates = {}
    for N in (256, 2048, 16384):
        best, median, growth = bench_deflect(robot, N, args.seconds)
        rates[N] = median
        print(f"  N = {N:6d}: {median:9.0f} steps/s median, {best:9.0f} best "
              f"({1e6 / median:8.1f} µs/step; memory growth {growth:+.1f} B/step)")
    loop = bench_loop(robot, 2048, args.loop_steps)
    print("per-particle loop over pinocchio.framesForwardKinematics (same work, numpy rest)")
    print(f"  N =   2048: {loop:9.1f} steps/s  ({1e6 / loop:8.1f} µs/step)")
    print(f"speed-up at N = 2048 (median): compiled loop {compiled[2048, 1] / loop:.0f}x, "
          f"step loop {rates[2048] / loop:.0f}x")


if __name__ == "__main__":
    main()
