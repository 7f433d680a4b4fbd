"""The von Mises system-noise sampler (deflect_cli.noise) against the uniform-probability table
that deflect_cli/filter.py used before it (copied here as ``LegacyNoise``, so that the baseline
survives the switch) and against numpy's ``Generator.vonmises``: speed and accuracy.

Speed: ns per draw of ``add_to`` (random numbers included) on (m, N) = (4, 2048) and (7, 16384),
and of its two parts, the generator call and the compiled kernel; the median of ``--repeats``
interleaved repeats of ``--calls`` calls each (this VM's timing is noisy: the median, not the
best, is the figure to quote). numpy's sampler is timed at (4, 2048) only.

Accuracy (``--accuracy``): per κ, the circular variance 1 − E[cos X], the plain variance E[X²]
and the 4σ and 5σ two-sided tail probabilities (σ the circular standard deviation
√(−2 ln(I1/I0))) of both samplers, computed exactly from their tables rather than drawn: the
legacy sampler's 2^24 float32 uniforms are enumerated; the new sampler's tail cells (2^23 words)
are enumerated and its body cells summed in closed form (each is an arithmetic progression of
2^19 values). References: i1e/i0e and scipy.integrate.quad of the density.

Run by hand (never a test): ``.venv/bin/python benchmarks/bench_noise.py [--accuracy]``.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402

import numba  # noqa: E402
import numpy as np  # noqa: E402
from scipy import integrate, special  # noqa: E402

from deflect_cli.fastmath import wrap as fm_wrap  # noqa: E402
from deflect_cli.noise import (  # noqa: E402
    CELLS,
    FRAC_BITS,
    TAIL_CELLS,
    VonMisesNoise,
    _add_noise_kernel,
    _random_words,
)

SHAPES = [(4, 2048), (7, 16384)]
KAPPAS = [0.0, 0.1, 1.0, 10.0, 100.0, 1e3, 1e4, 1e5, 1e6]


class LegacyNoise:
    """filter.VonMisesNoise as it was: 4097 quantiles at equally spaced probabilities from a
    cumulative trapezoid on ±min(π, 14/√κ), one float32 uniform and a linear interpolation."""

    K = 4096

    def __init__(self, kappa: float) -> None:
        self.kappa = float(kappa)
        half = np.pi if kappa < 1.0 else min(np.pi, 14.0 / np.sqrt(kappa))
        x = np.linspace(-half, half, 200_001)
        dens = np.exp(self.kappa * (np.cos(x) - 1.0))
        cdf = np.concatenate([[0.0], np.cumsum(0.5 * (dens[1:] + dens[:-1]) * np.diff(x))])
        cdf /= cdf[-1]
        u = np.linspace(0.0, 1.0, self.K + 1)
        self.table = np.interp(u, cdf, x)

    def add_to(self, x: np.ndarray, rng: np.random.Generator) -> None:
        u = rng.random(x.shape, dtype=np.float32)
        _legacy_kernel(x, u, self.table)


@numba.njit(cache=True, fastmath=True)
def _legacy_kernel(x, u, table):  # type: ignore[no-untyped-def]
    m, N = x.shape
    K = table.shape[0] - 1
    for j in range(m):
        for n in range(N):
            s = u[j, n] * K
            i = min(int(s), K - 1)
            f = s - i
            x[j, n] = fm_wrap(x[j, n] + table[i] + f * (table[i + 1] - table[i]))


# ---------------------------------------------------------------- speed


def _time(fns: dict[str, Callable[[], object]], n: int, calls: int, repeats: int) -> dict:
    """Median ns per draw of each function, repeats interleaved so that load changes on the
    shared machine hit all of them alike."""
    for f in fns.values():
        f()  # compile / warm up
    res: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for k, f in fns.items():
            t0 = time.perf_counter()
            for _ in range(calls):
                f()
            res[k].append((time.perf_counter() - t0) / calls / n * 1e9)
    return {k: float(np.median(v)) for k, v in res.items()}


def _bench_shape(shape: tuple[int, int], kappa: float, calls: int, repeats: int) -> None:
    n = shape[0] * shape[1]
    rng = np.random.default_rng(0)
    x = np.zeros(shape)
    old, new = LegacyNoise(kappa), VonMisesNoise(kappa)
    u32 = rng.random(shape, dtype=np.float32)
    words = _random_words(rng, n).reshape(shape)
    fns: dict[str, Callable[[], object]] = {
        "legacy add_to": lambda: old.add_to(x, rng),
        "new add_to": lambda: new.add_to(x, rng),
        "legacy: float32 uniforms": lambda: rng.random(shape, dtype=np.float32),
        "new: 32-bit words": lambda: _random_words(rng, n),
        "legacy: kernel": lambda: _legacy_kernel(x, u32, old.table),
        "new: kernel": lambda: _add_noise_kernel(x, words, new._body, new._tail),
    }
    if shape == SHAPES[0]:
        fns["numpy Generator.vonmises"] = lambda: rng.vonmises(0.0, kappa, size=shape)
    t = _time(fns, n, calls, repeats)
    print(f"  (m, N) = {shape}")
    for k, v in t.items():
        print(f"    {k:26s} {v:7.2f}")


def bench_speed(calls: int, repeats: int, kappa: float) -> None:
    print(f"ns per draw, median of {repeats} repeats x {calls} calls, κ = {kappa:g}")
    for shape in SHAPES:
        _bench_shape(shape, kappa, calls, repeats)


# ---------------------------------------------------------------- accuracy


def _sigma(kappa: float) -> float:
    R = special.i1e(kappa) / special.i0e(kappa) if kappa > 0 else 0.0
    return float(np.sqrt(-2.0 * np.log(R))) if R > 0 else np.inf


def _quad(g: Callable[[float], float], kappa: float, a: float) -> float:
    """∫_a^π g(y) e^{κ(cos y − 1)} dy / (π i0e(κ)), relative accuracy."""
    if a >= np.pi:
        return 0.0
    hi = np.pi if kappa <= 1.0 else min(np.pi, a + 60.0 / np.sqrt(kappa))
    val, _ = integrate.quad(lambda y: g(y) * np.exp(kappa * (np.cos(y) - 1.0)), a, hi,
                            epsabs=0.0, epsrel=1e-11, limit=500)
    return val / (np.pi * special.i0e(kappa))


def exact_stats(kappa: float) -> tuple[float, float, float, float]:
    """(1 − E cos X, E X², P(|X| > 4σ), P(|X| > 5σ)) for VM(κ, 0)."""
    s = _sigma(kappa)
    R = special.i1e(kappa) / special.i0e(kappa)
    return (1.0 - R, _quad(lambda y: y * y, kappa, 0.0), _quad(lambda y: 1.0, kappa, 4 * s),
            _quad(lambda y: 1.0, kappa, 5 * s))


def legacy_stats(kappa: float) -> tuple[float, float, float, float]:
    """The same for LegacyNoise, over all 2^24 float32 uniforms k 2^-24 it can draw."""
    old = LegacyNoise(kappa)
    u = (np.arange(1 << 24, dtype=np.float64) * 2.0**-24).astype(np.float32)[None, :]
    v = np.zeros(u.shape)
    _legacy_kernel(v, u, old.table)
    v = v[0]
    s = _sigma(kappa)
    return (1.0 - float(np.mean(np.cos(v))), float(np.mean(v * v)),
            float(np.mean(np.abs(v) > 4 * s)), float(np.mean(np.abs(v) > 5 * s)))


def new_stats(kappa: float) -> tuple[float, float, float, float]:
    """The same for VonMisesNoise over all 2^31 magnitude words (the sign is symmetric)."""
    new = VonMisesNoise(kappa)
    M = 1 << FRAC_BITS
    s = _sigma(kappa)
    # tail cells: enumerate
    v = new.from_words(np.arange(TAIL_CELLS * M, dtype=np.uint32)[None, :])[0]
    sum_cos, sum_x2 = float(np.sum(np.cos(v))), float(np.dot(v, v))
    n4, n5 = int(np.sum(v > 4 * s)), int(np.sum(v > 5 * s))
    # body cells: v_k = T_c + (k + 1/2) D_c / M, k = 0..M-1
    T = np.asarray(new._body[TAIL_CELLS:CELLS], dtype=float)
    D = np.asarray(new._body[TAIL_CELLS + 1:], dtype=float) - T
    sum_x2 += float(np.sum(M * T * T + M * T * D + D * D * (M / 3.0 - 1.0 / (12.0 * M))))
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(D != 0.0, np.sin(0.5 * D) / np.sin(0.5 * D / M), float(M))
    sum_cos += float(np.sum(np.cos(T + 0.5 * D) * ratio))
    # body cells beyond 4σ or 5σ: count their words (none for κ where those lie in the tail)
    for z in (4, 5):
        a = z * s
        beyond = 0
        for c in np.flatnonzero(np.maximum(T, T + D) > a):
            w = ((TAIL_CELLS + c) * M + np.arange(M)).astype(np.uint32)
            beyond += int(np.sum(new.from_words(w[None, :])[0] > a))
        if z == 4:
            n4 += beyond
        else:
            n5 += beyond
    total = float(1 << 31)
    return 1.0 - sum_cos / total, sum_x2 / total, n4 / total, n5 / total


def bench_accuracy() -> None:
    print("relative error vs exact (exact value in brackets); '0 ok' = both zero (zσ ≥ π)")
    print(f"{'κ':>7s} {'sampler':>7s} {'1-E cos':>20s} {'E X²':>20s} {'P(>4σ)':>20s} "
          f"{'P(>5σ)':>20s}")
    for kappa in KAPPAS:
        ex = exact_stats(kappa)
        for name, st in (("legacy", legacy_stats(kappa)), ("new", new_stats(kappa))):
            cells = []
            for e, g in zip(ex, st, strict=True):
                if e == 0.0:
                    cells.append("0 ok" if g == 0.0 else f"{g:.2e} (0)")
                else:
                    cells.append(f"{g / e - 1.0:+.2e} ({e:.3e})")
            print(f"{kappa:7g} {name:>7s} " + " ".join(f"{c:>20s}" for c in cells))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=50)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--kappa", type=float, default=1000.0, help="κ for the speed figures")
    ap.add_argument("--accuracy", action="store_true", help="the accuracy table instead")
    args = ap.parse_args()
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"Python {platform.python_version()}, numpy {np.__version__}, numba {numba.__version__}")
    if args.accuracy:
        bench_accuracy()
    else:
        bench_speed(args.calls, args.repeats, args.kappa)


if __name__ == "__main__":
    main()
