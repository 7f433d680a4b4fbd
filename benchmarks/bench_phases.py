"""Where a tick of the compiled loop spends its time, phase by phase, on one thread and on two.

A diagnostic for `filter.threads` (issue 13): `filterloop.run_chunk`'s source with a read of the
CPU's cycle counter (LLVM's ``readcyclecounter``: the TSC on x86) between its phases, compiled
apart (never cached, never used by deflect), run over the same static recording as
`bench_filter.py` in rounds of one thread then two; it prints each phase's median µs a tick
and the ratio. The phases are cut at lines of the loop's source (``ANCHORS``): if the loop
changes, the script stops with the line it no longer finds.

    .venv/bin/python benchmarks/bench_phases.py [--particles 16384] [--rounds 6]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", str(min(2, os.cpu_count() or 1)))

import argparse  # noqa: E402
import inspect  # noqa: E402
import time  # noqa: E402
from typing import Any  # noqa: E402

import numba  # noqa: E402
import numpy as np  # noqa: E402
from bench_filter import JOINTS, _recording, _timed_run  # noqa: E402
from llvmlite import ir  # noqa: E402
from numba.core import cgutils, types  # noqa: E402
from numba.core.extending import intrinsic  # noqa: E402

from deflect_cli import filterloop  # noqa: E402
from deflect_cli.filter import FilterSettings, threading_layer  # noqa: E402
from deflect_cli.kinematics import RobotModel  # noqa: E402


@intrinsic
def _cycles(typingctx):  # type: ignore[no-untyped-def]
    sig = types.uint64()

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        fnty = ir.FunctionType(ir.IntType(64), [])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "llvm.readcyclecounter")
        return builder.call(fn, [])

    return sig, codegen


@numba.njit
def _now():  # type: ignore[no-untyped-def]
    return _cycles()


#: (a line of run_chunk's source, the phase that ends there)
ANCHORS = [
    ("            if e_sd.shape[0] and parallel:", "the tick's set-up"),
    ("            mx, collapsed = collapse_rule(", "predict, θeff, FK, terms (1 thread: + words)"),
    ("            if parallel:\n                for b in numba.prange(nb):\n"
     "                    n0 = b * BLOCK\n                    exp_block", "collapse rule"),
    ("            tot = _sum_blocks(btot, nb)", "weights' exp"),
    ("        ess = 1.0 / _sum_blocks(bss, nb)", "normalise, means"),
    ("        if parallel:\n            for b in numba.prange(nb):\n"
     "                n0 = b * BLOCK\n                wrap_block", "combine the blocks"),
    ("        extremes(dmin, dmax, nb, lo_v, hi_v)", "wrap about the mean"),
    ("        if parallel:\n            for j in numba.prange(m):", "extremes, histogram"),
    ("        hold_unresolved(mean, lo, hi, ref0, resolved, prior_half)", "quantiles"),
    ("        if resample_below >= 1.0 or ess < resample_below * N:", "rows out"),
    ("            if parallel:\n                for b in numba.prange(nb):\n"
     "                    n0 = b * BLOCK\n                    gather_block",
     "ancestors (2 threads: + next words)"),
    ("            x, x_spare = x_spare, x\n", "gather"),
]


def instrumented() -> tuple[Any, list[str]]:
    """run_chunk with the cycle counter read at each anchor, adding to an extra last argument
    (uint64, one slot per phase); and the phases' names."""
    src = inspect.getsource(filterloop.run_chunk.py_func)
    src = src.replace("@numba.njit(cache=True, parallel=True, nogil=True)\n", "")
    src = src.replace("def run_chunk(", "def run_chunk_timed(")
    head = "out_loglik, counts, weighted, ess0, inc0):"
    if src.count(head) != 1:
        raise SystemExit(f"run_chunk's signature changed: no {head!r}")
    src = src.replace(head, head[:-2] + ", CC):")
    for i, (line, _) in enumerate(ANCHORS):
        if src.count(line) != 1:
            raise SystemExit(f"run_chunk changed: update ANCHORS ({line.strip()!r})")
        indent = line[:len(line) - len(line.lstrip())]
        src = src.replace(line, f"{indent}_t1 = _cycles(); CC[{i}] += _t1 - _t0; _t0 = _t1\n"
                          + line)
    start = "        r = t - T0\n"
    src = src.replace(start, start + "        _t0 = _cycles()\n")
    ns = dict(vars(filterloop))
    ns["_cycles"] = _cycles
    exec(src, ns)  # noqa: S102 - deflect's own source, with the counters added
    return numba.njit(parallel=True, nogil=True)(ns["run_chunk_timed"]), [n for _, n in ANCHORS]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--particles", type=int, default=16384)
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--ticks", type=int, default=500)
    args = ap.parse_args()
    _now()  # compiled before the clock starts
    c0, t0 = _now(), time.perf_counter()
    time.sleep(0.2)
    per_us = (_now() - c0) / (time.perf_counter() - t0) / 1e6
    if per_us <= 0:
        raise SystemExit("no cycle counter on this CPU (llvm.readcyclecounter reads 0)")
    timed, names = instrumented()
    cc = np.zeros(len(names), dtype=np.uint64)
    filterloop.run_chunk = lambda *a: timed(*a, cc)  # ParticleFilter calls it through the module
    robot = RobotModel("arm4", JOINTS)
    reference, rows = _recording(robot, args.ticks)
    threads = (1, 2) if (os.cpu_count() or 1) >= 2 else (1,)
    for th in threads:  # compile, warm
        _timed_run(robot, FilterSettings(particles=args.particles, seed=0, threads=th),
                   reference, rows)
    got: dict[int, list[np.ndarray]] = {th: [] for th in threads}
    for _ in range(args.rounds):
        for th in threads:
            cc[:] = 0
            _timed_run(robot, FilterSettings(particles=args.particles, seed=0, threads=th),
                       reference, rows)
            got[th].append(cc / (args.ticks + 1) / per_us)
    med = {th: np.median(np.array(v), axis=0) for th, v in got.items()}
    print(f"N = {args.particles}, {args.rounds} rounds of {args.ticks} ticks, µs a tick (median "
          f"of the rounds), cycle counter {per_us:.0f} per µs, numba's threading layer "
          f"{threading_layer()!r}")
    for i, n in enumerate(names):
        line = f"  {n:46s} 1 thread {med[1][i]:7.1f}"
        if 2 in med:
            ratio = med[1][i] / med[2][i] if med[2][i] > 0 else float("nan")
            line += f"   2 threads {med[2][i]:7.1f}   {ratio:5.2f}x"
        print(line)
    line = f"  {'the tick':46s} 1 thread {med[1].sum():7.1f}"
    if 2 in med:
        ratio = np.median(np.array(got[1]).sum(1) / np.array(got[2]).sum(1))
        line += f"   2 threads {med[2].sum():7.1f}   {ratio:5.2f}x (median of the rounds' ratios)"
    print(line)


if __name__ == "__main__":
    main()
