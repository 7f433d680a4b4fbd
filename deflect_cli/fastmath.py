"""Vectorisable sin/cos for the compiled per-particle loops.

Why hand-written: numba here has no vector math library (SVML), so ``np.sin`` in a particle
loop is a scalar libm call that also stops the loop from vectorising. These Taylor polynomials
on [-π/2, π/2] (degree 17/18, truncation below 1e-14) vectorise and cost about 1 ns a value.
"""

from __future__ import annotations

import numba
import numpy as np

#: LLVM fast-math flags for the compiled kernels: reassociation (vectorised sums), contraction
#: (FMA), reciprocal and approximate functions, no signed zeros — but not ``nnan``/``ninf``
#: (which ``fastmath=FLAGS`` also sets): with those LLVM may assume no NaN or inf exists and
#: delete the kernels' ``x != x`` tests, so a missing joint would poison every joint.
FLAGS = {"reassoc", "contract", "arcp", "afn", "nsz"}


@numba.njit(inline="always", fastmath=FLAGS)
def sincos_half(th):  # type: ignore[no-untyped-def]
    """sin(θ/2), cos(θ/2) for θ wrapped to [-π, π) first (so the half angle is in [-π/2, π/2))."""
    k = np.floor((th + np.pi) * (0.5 / np.pi))
    h = 0.5 * (th - 2.0 * np.pi * k)
    h2 = h * h
    s = h * (1.0 + h2 * (-1.0 / 6 + h2 * (1.0 / 120 + h2 * (-1.0 / 5040 + h2 * (
        1.0 / 362880 + h2 * (-1.0 / 39916800 + h2 * (1.0 / 6227020800 + h2 * (
            -1.0 / 1307674368000 + h2 * (1.0 / 355687428096000)))))))))
    c = 1.0 + h2 * (-0.5 + h2 * (1.0 / 24 + h2 * (-1.0 / 720 + h2 * (1.0 / 40320 + h2 * (
        -1.0 / 3628800 + h2 * (1.0 / 479001600 + h2 * (-1.0 / 87178291200 + h2 * (
            1.0 / 20922789888000 + h2 * (-1.0 / 6402373705728000)))))))))
    return s, c


@numba.njit(inline="always", fastmath=FLAGS)
def sincos(th):  # type: ignore[no-untyped-def]
    """sin θ, cos θ by the double-angle formulas on :func:`sincos_half`."""
    s, c = sincos_half(th)
    return 2.0 * s * c, c * c - s * s


@numba.njit(inline="always", fastmath=FLAGS)
def wrap(v):  # type: ignore[no-untyped-def]
    """v wrapped to [-π, π) (the scalar twin of :func:`deflect_cli.angles.wrap`)."""
    return v - 2.0 * np.pi * np.floor((v + np.pi) * (0.5 / np.pi))
