"""Von Mises system noise: draws from VM(κ, 0) added to every particle, in place.

Role: the particle filter's predict step ``x ← wrap(x + v)``, v ~ VM(κ, 0) elementwise (and its
initial particles, drawn the same way on zeros). This module only samples; the density and the
general-purpose sampler are in :mod:`deflect_cli.distributions`.

Why hand-written: ``numpy.random.Generator.vonmises`` (a rejection sampler) costs ~75 ns a draw
(filter.py's figure; 180 ns on the shared 2-core VM of ``benchmarks/bench_noise.py``), more
than the whole rest of a filter step at N = 2048. This sampler costs 8-10 ns a draw on that VM,
random numbers included, against 12-14 ns for the uniform-probability table it replaces
(quietest of several runs, medians of 25 repeats, (m, N) = (4, 2048) and (7, 16384)).

Sampler: the inverse CDF of the magnitude |X| with a random sign (VM(κ, 0) is symmetric), from
one 32-bit random word per draw:

- bit 31 is the sign; bits 0-30 give the tail probability ``q = P(|X| > |v|)`` on a midpoint
  grid, ``q = (w + 1/2) 2^-31`` for the 31-bit integer w, so |v| = G(q) with G the magnitude's
  quantile function (decreasing, G(1) = 0).
- Body, ``q ≥ 2^-8`` (99.6 % of the draws): the top 12 bits of w pick one of 4096 cells of
  equal probability, the rest the position in it; G is interpolated linearly in q between its
  exact values at ``q = c / 4096``.
- Tail, ``q < 2^-8``: G is interpolated linearly in ``s = log2(2^-8 / q)`` between its exact
  values at ``s = j / 16``. In q the quantile function is singular at 0 (for large κ it is
  ≈ σ √(2 ln(1/q))), so any table uniform in q misplaces the tail (the previous sampler filled
  its outermost cell uniformly out to 14σ: at κ ≥ 100 the 5σ tail probability was 4e-4 instead
  of 6e-7); in log q it is smooth. The branch costs one log2 per 256 draws.

Resolution: the smallest q is 2^-32, so draws stop at G(2^-32) (≈ 6.3σ for large κ); the mass
beyond, 2.3e-10, is what the sampler leaves out. A float32 uniform (24 bits) would give only
~10 levels of probability beyond 5σ; the 31 magnitude bits give ~1200.

Tables: exact quantiles of ``q(x) = ∫_x^π e^{κ(cos y − 1)} dy / (π i0e(κ))``, by 16-point
Gauss-Legendre on panels no wider than σ/32 (σ = 1/√κ), summed from π inwards so that small
tail probabilities keep their relative precision, and a safeguarded Newton iteration on log q.
The draws' distribution is then exact up to the linear interpolation and the 2^-31 grid:
variances within 2e-6, 4σ and 5σ tail probabilities within 4e-4 (relative) for κ in
[0, 1e6] (``bench_noise.py --accuracy``; the previous table was 3.5 % and up to 730x off).

Conventions: particles are ``(m, N)`` float64 (joint-major, as in :mod:`deflect_cli.filter`),
updated in place and wrapped to [-π, π) with :func:`deflect_cli.fastmath.wrap`. κ = 0 is the
uniform distribution on the circle. All randomness comes from the ``rng`` passed in: m·N
32-bit words per call, the two halves of ``random_raw`` outputs for numpy's 64-bit bit
generators (as numpy's own 32-bit draws do, at half the generator calls of one float a draw)
and ``rng.integers(..., dtype=uint32)`` for any other; so a seed fixes the draws (on a given
byte order: the halves are taken in memory order).
"""

from __future__ import annotations

import functools

import numba
import numpy as np
from numpy.typing import NDArray

from deflect_cli.fastmath import FLAGS
from deflect_cli.fastmath import wrap as fm_wrap

FloatArray = NDArray[np.float64]

# word layout (see the module docstring); the kernel repeats these as literals
CELL_BITS = 12  # body cells: 4096 of equal probability
FRAC_BITS = 19  # position within a cell
CELLS = 1 << CELL_BITS
TAIL_CELLS = 16  # cells 0..15, q < 2^-8, go to the tail table
TAIL_PER_OCTAVE = 16  # tail nodes per halving of q
TAIL_OCTAVES = 24  # s = log2(2^-8 / q) reaches 24 at the smallest q, 2^-32

# bit generators whose random_raw gives 64 random bits (MT19937's gives 32)
_RAW64 = (np.random.PCG64, np.random.PCG64DXSM, np.random.SFC64, np.random.Philox)

_GL_NODES, _GL_WEIGHTS = np.polynomial.legendre.leggauss(16)


def _density(x: FloatArray, kappa: float) -> FloatArray:
    """e^{κ(cos x − 1)}, written as e^{−2κ sin²(x/2)}: no cancellation in cos x − 1 at small x."""
    s = np.sin(0.5 * x)
    return np.exp(-2.0 * kappa * s * s)


class _TailFunction:
    """q(x) = P(|X| > x) for X ~ VM(κ, 0), x in [0, π], and its inverse G.

    Panels: width min(π/512, σ/32) out to min(π, 40σ) (σ = 1/√κ), 8 wide ones beyond (where
    the density is below e^-300 of its peak). The density is analytic and changes by less
    than a factor e^1.3 across a narrow panel, which 16-point Gauss-Legendre integrates to
    rounding.
    """

    def __init__(self, kappa: float) -> None:
        self.kappa = kappa
        sigma = 1.0 / np.sqrt(kappa) if kappa > 0 else np.inf
        dense_end = min(np.pi, 40.0 * sigma)
        h = min(np.pi / 512, sigma / 32)
        n_dense = int(np.ceil(dense_end / h))
        edges = np.linspace(0.0, dense_end, n_dense + 1)
        if dense_end < np.pi:
            edges = np.concatenate([edges, np.linspace(dense_end, np.pi, 9)[1:]])
        self.edges = edges
        pieces = self._integral(edges[:-1], edges[1:])
        self.Z = float(np.sum(pieces))  # = π i0e(κ); the tests check it
        # tail mass beyond each edge, summed from π inwards (small terms first)
        self.Q = np.concatenate([np.cumsum(pieces[::-1])[::-1], [0.0]]) / self.Z

    def _integral(self, a: FloatArray, b: FloatArray) -> FloatArray:
        """∫_a^b e^{κ(cos y − 1)} dy elementwise, one Gauss-Legendre rule per interval."""
        mid = 0.5 * (a + b)[:, None]
        half = 0.5 * (b - a)[:, None]
        vals = _density(mid + half * _GL_NODES, self.kappa)
        return np.asarray(half[:, 0] * (vals @ _GL_WEIGHTS))

    def __call__(self, x: FloatArray) -> FloatArray:
        """q(x): the tail beyond the next edge plus the integral up to it."""
        x = np.asarray(x, dtype=float)
        k = np.clip(np.searchsorted(self.edges, x, side="right") - 1, 0, len(self.edges) - 2)
        return np.asarray(self.Q[k + 1] + self._integral(x, self.edges[k + 1]) / self.Z)

    def quantile(self, q: FloatArray) -> FloatArray:
        """G(q), the x with q(x) = q, for q in (0, 1]: safeguarded Newton inside the panel
        that brackets the root. The step is Newton's on log q (near-exact where the tail is
        Gaussian or exponential); where it would leave the bracket (log q(x) ≈ log(π − x) for
        small κ near π), Newton's on q itself, which is exact there; else bisection."""
        q = np.asarray(q, dtype=float)
        # the panel [edges[k], edges[k+1]] with Q[k] >= q > Q[k+1] (Q decreases)
        k = np.clip(np.searchsorted(-self.Q, -q, side="right") - 1, 0, len(self.edges) - 2)
        lo, hi = self.edges[k].copy(), self.edges[k + 1].copy()
        # start: linear in q across the panel (panels are narrow, so this is close)
        x = lo + (hi - lo) * (self.Q[k] - q) / (self.Q[k] - self.Q[k + 1])
        for _ in range(40):
            qx = self(x)
            below = qx > q  # the root is to the right of x
            lo = np.where(below, x, lo)
            hi = np.where(below, hi, x)
            f = _density(x, self.kappa) / self.Z  # = −dq/dx
            with np.errstate(divide="ignore", invalid="ignore"):
                x_log = x + (np.log(qx) - np.log(q)) * qx / f
                x_lin = x + (qx - q) / f
            ok_log = (x_log >= lo) & (x_log <= hi)
            ok_lin = (x_lin >= lo) & (x_lin <= hi)
            x_new = np.where(ok_log, x_log, np.where(ok_lin, x_lin, 0.5 * (lo + hi)))
            # quadratic convergence: a step this small means the previous one was at rounding
            # (q = 1 is x = 0, set below: its bisection towards 0 never meets a relative test)
            if np.all((np.abs(x_new - x) <= 1e-13 * np.abs(x)) | (q >= 1.0)):
                x = x_new
                break
            x = x_new
        return np.asarray(np.where(q >= 1.0, 0.0, x))


@functools.lru_cache(maxsize=64)
def _tables(kappa: float) -> tuple[FloatArray, FloatArray]:
    """The body table G(c / 4096), c = 0..4096, and the tail table G(2^-8 · 2^(−j/16)),
    j = 0..384, for VM(κ, 0); cached because sweeps build many filters with the same κ.
    Read-only, so the cached arrays cannot be changed through an instance."""
    tf = _TailFunction(kappa)
    q_body = np.arange(CELLS + 1) / CELLS
    body = np.empty(CELLS + 1)
    body[0] = np.pi  # G(0); cells below TAIL_CELLS never read the body table
    body[1:] = tf.quantile(q_body[1:])
    s = np.arange(TAIL_OCTAVES * TAIL_PER_OCTAVE + 1) / TAIL_PER_OCTAVE
    tail = tf.quantile(TAIL_CELLS / CELLS * 2.0**-s)
    body.flags.writeable = False
    tail.flags.writeable = False
    return body, tail


def _random_words(rng: np.random.Generator, n: int) -> NDArray[np.uint32]:
    """n random 32-bit words from ``rng`` (see the module docstring)."""
    bg = rng.bit_generator
    if isinstance(bg, _RAW64):
        return np.asarray(bg.random_raw((n + 1) // 2)).view(np.uint32)[:n]
    return rng.integers(0, 1 << 32, size=n, dtype=np.uint32)


class VonMisesNoise:
    """Draws from VM(κ, 0) by an inverse-CDF table with a log-spaced tail (module docstring).

    Parameters
    ----------
    kappa : concentration κ ≥ 0; 0 is the uniform distribution on the circle.
    """

    def __init__(self, kappa: float) -> None:
        self.kappa = float(kappa)
        if not (self.kappa >= 0.0 and np.isfinite(self.kappa)):
            raise ValueError("kappa must be finite and >= 0")
        self._body, self._tail = _tables(self.kappa)

    def add_to(self, x: FloatArray, rng: np.random.Generator) -> None:
        """``x ← wrap(x + v)``, v ~ VM(κ, 0) elementwise, in place; x is (m, N) float64."""
        if x.size == 0:
            return
        words = _random_words(rng, x.size).reshape(x.shape)
        _add_noise_kernel(x, words, self._body, self._tail)

    def from_words(self, words: NDArray[np.uint32]) -> FloatArray:
        """The draws (m, N) that the random words ``words`` (m, N) give: the deterministic map
        that :meth:`add_to` applies to its words (bit 31 the sign, bits 0-30 the tail
        probability). For the tests and for computing the sampler's exact distribution."""
        w = np.ascontiguousarray(words, dtype=np.uint32)
        x = np.zeros(w.shape)
        _add_noise_kernel(x, w, self._body, self._tail)
        return x


@numba.njit(inline="always", fastmath=FLAGS)
def _draw(w, body, tail):  # type: ignore[no-untyped-def]
    """The draw G(q) with its sign that the 32-bit word w gives (module docstring)."""
    J = tail.shape[0] - 1
    b = np.int64(w)
    c = (b >> 19) & 4095  # cell: the top 12 of the 31 magnitude bits
    # position in the cell, at the midpoints of 2^19 equal parts: never 0, so the
    # tail's log2 is finite and the largest draw is G(2^-32), not G(0) = π
    f = ((b & 0x7FFFF) + 0.5) * (1.0 / 524288.0)
    if c >= 16:
        lo = body[c]
        v = lo + f * (body[c + 1] - lo)
    else:
        # q = (c + f) / 4096 < 2^-8, s = 16 log2(2^-8 / q) in (0, 384]
        s = np.log2(16.0 / (c + f)) * 16.0
        i = min(int(s), J - 1)
        v = tail[i] + (s - i) * (tail[i + 1] - tail[i])
    return v * (1.0 - 2.0 * (b >> 31))


@numba.njit(cache=True, fastmath=FLAGS)
def _add_noise_kernel(x, words, body, tail):  # type: ignore[no-untyped-def]
    """x[j, n] ← wrap(x[j, n] ± G(q)) with sign and q from words[j, n] (module docstring).
    Scalar code either way (numba does not vectorise the table gathers here), so the rare
    tail branch costs only its own work. No NaN tests (none needed: the words are integers)."""
    add_noise_range(x, words, body, tail, 0, x.shape[1])


@numba.njit(cache=True, fastmath=FLAGS)
def add_noise_range(x, words, body, tail, n0, n1):  # type: ignore[no-untyped-def]
    """:func:`_add_noise_kernel` for the particles ``n0 .. n1 − 1`` of the first
    ``words.shape[0]`` rows of x (the filter's compiled loop, block by block)."""
    for j in range(words.shape[0]):
        xr = x[j, n0:n1]
        wr = words[j, n0:n1]
        for i in range(xr.shape[0]):
            xr[i] = fm_wrap(xr[i] + _draw(wr[i], body, tail))


def central_half_width(kappa: float, level: float) -> float:
    """The half-width h of VM(κ, 0)'s central interval of probability ``level``:
    P(|X| <= h) = level (π for κ = 0)."""
    if kappa <= 0:
        return float(np.pi * level)
    return float(_TailFunction(float(kappa)).quantile(np.array([1.0 - level]))[0])
