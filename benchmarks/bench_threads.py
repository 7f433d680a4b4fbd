"""Where two threads lose: the filter's heaviest phase (predict, θeff, FK and every term, the
weights' scan: ``filterloop._predict_phase``) over N particles, timed in four forms, in turn,
round after round:

* one thread over every block (the compiled kernel called from Python, no parallel region);
* numba's ``prange`` over the blocks on two threads (as ``filter.threads = 2`` runs it);
* two Python threads, each calling the compiled one-thread kernel on half the blocks of the
  *same* arrays (what ``prange`` does, without numba's scheduling);
* the same on *separate copies* of every array (no array, and no reference count, shared).

If the parallel body's shared arrays cost something (reference counts on cache lines both
cores write, false sharing), the copies are faster than the other two; if the machine is
what limits, all three two-thread forms move together. Prints each round and the medians.

    .venv/bin/python benchmarks/bench_threads.py [--particles 16384] [--rounds 10]
"""

from __future__ import annotations

import argparse
import inspect
import os
import statistics
import threading
import time
from typing import Any

os.environ.setdefault("NUMBA_NUM_THREADS", "2")

import numba  # noqa: E402
import numpy as np  # noqa: E402
from bench_filter import JOINTS, _recording, _terms  # noqa: E402

from deflect_cli import filterloop as fl  # noqa: E402
from deflect_cli.filter import FilterSettings, ParticleFilter  # noqa: E402
from deflect_cli.kinematics import RobotModel  # noqa: E402


def phase_arguments(N: int) -> tuple[int, tuple[Any, ...]]:
    """The blocks and ``_predict_phase``'s arguments after ``b``, taken by name from a filter
    that has run (its state, packed as ``run_chunk`` takes it)."""
    robot = RobotModel("arm4", JOINTS)
    reference, rows = _recording(robot, 30)
    pf = ParticleFilter(robot, _terms(), FilterSettings(particles=N, seed=0))
    pf.run(reference, rows)
    packed = pf._chunk_args(pf.kernel_specs(), reference, rows, None)
    names = list(inspect.signature(fl.run_chunk.py_func).parameters)
    names = names[names.index("T1") + 1: names.index("out_mean")]
    assert len(names) == len(packed), (len(names), len(packed))
    a = dict(zip(names, packed, strict=True))
    m, E = a["m"], a["e_step"].shape[0]
    a.update(N=N, words2=a["words"][: m * N].reshape((m, N)),
             e_words2=a["e_words"][: E * N].reshape((E, N)), act=a["active"][5],
             obs=a["obs"][5], check=np.ones(len(a["kid"]), dtype=np.bool_))
    phase = list(inspect.signature(fl._predict_phase.py_func).parameters)[1:]
    return fl.blocks(N), tuple(a[k] for k in phase)


def _copy(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.copy()
    if isinstance(v, tuple):
        return tuple(_copy(u) for u in v)
    return v


def _blocks(b0: int, b1: int, args: tuple[Any, ...], reps: int) -> None:
    for _ in range(reps):
        for b in range(b0, b1):
            fl._predict_phase(b, *args)


_serial = numba.njit(nogil=True)(_blocks)


def _parallel_kernel() -> Any:
    """``prange`` over the blocks, with the phase's arguments spelled out (numba's parallel
    region does not take them packed in one tuple)."""
    params = ", ".join(list(inspect.signature(fl._predict_phase.py_func).parameters)[1:])
    src = (f"def parallel(nb, {params}):\n    for b in numba.prange(nb):\n"
           f"        fl._predict_phase(b, {params})\n")
    space: dict[str, Any] = {"numba": numba, "fl": fl}
    exec(src, space)  # noqa: S102 - the source above, built from the kernel's own signature
    return numba.njit(parallel=True)(space["parallel"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--particles", type=int, default=16384)
    ap.add_argument("--rounds", type=int, default=10)
    args = ap.parse_args()
    N = args.particles
    nb, same = phase_arguments(N)
    copies = _copy(same)
    reps = max(1, 200_000 // N)
    numba.set_num_threads(2)

    def halves(first: tuple[Any, ...], second: tuple[Any, ...]) -> None:
        h = nb // 2
        ts = [threading.Thread(target=_serial, args=(0, h, first, reps)),
              threading.Thread(target=_serial, args=(h, nb, second, reps))]
        for t in ts:
            t.start()
        for t in ts:
            t.join()

    parallel = _parallel_kernel()

    def prange() -> None:
        for _ in range(reps):
            parallel(nb, *same)

    forms = {"one thread": lambda: _serial(0, nb, same, reps), "prange, 2 threads": prange,
             "2 threads, same arrays": lambda: halves(same, same),
             "2 threads, copies": lambda: halves(same, copies)}
    for f in forms.values():  # compile, warm
        f()
    print(f"N = {N}, {nb} blocks, the predict phase; µs a call (best of 3 runs of {reps}), "
          f"{os.cpu_count()} cores, numba's threading layer {numba.threading_layer()!r}")
    times: dict[str, list[float]] = {k: [] for k in forms}
    for r in range(args.rounds):
        row = {}
        for k, f in forms.items():
            best = []
            for _ in range(3):
                t0 = time.perf_counter()
                f()
                best.append((time.perf_counter() - t0) / reps * 1e6)
            row[k] = min(best)
            times[k].append(row[k])
        one = row["one thread"]
        print(f"  round {r + 1:2d}: " + ", ".join(
            f"{k} {v:6.0f}" + ("" if k == "one thread" else f" ({one / v:.2f}x)")
            for k, v in row.items()), flush=True)
    print("medians: " + ", ".join(f"{k} {statistics.median(v):.0f} µs"
                                  for k, v in times.items()))


if __name__ == "__main__":
    main()
