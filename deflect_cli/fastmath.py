"""Vectorisable sin/cos and exp for the compiled per-particle loops.

Why hand-written: numba here has no vector math library (SVML), so ``np.sin`` or ``np.exp`` in
a particle loop is a scalar libm call (~10 ns for exp) that also stops the loop from
vectorising. These Taylor polynomials on [-π/2, π/2] (degree 17/18, truncation below 1e-14)
and :func:`exp` (within 0.9 ulp) vectorise and cost about 1 ns a value.
"""

from __future__ import annotations

import numba
import numpy as np
from llvmlite import ir
from numba.core import types
from numba.core.extending import intrinsic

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


#: fast-math flags for :func:`exp`'s callers: contraction only (FMA). Reassociation would
#: fold the two-part argument reduction, x − n·ln2_hi − n·ln2_lo, into one rounded product and
#: lose up to ~200 ulp at |x| ≈ 700.
EXP_FLAGS = {"contract"}

_LOG2E = 1.4426950408889634
_LN2_HI = 6.93147180369123816490e-01  # fdlibm's split of ln 2: n·_LN2_HI is exact for |n| < 2^11
_LN2_LO = 1.90821492927058770002e-10


@intrinsic
def _f64_from_bits(typingctx, b):  # type: ignore[no-untyped-def]
    """The float64 whose IEEE bits are the int64 b."""
    sig = types.float64(types.int64)

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        return builder.bitcast(args[0], ir.DoubleType())

    return sig, codegen


@intrinsic
def _bits_from_f64(typingctx, x):  # type: ignore[no-untyped-def]
    """The int64 whose bits are the float64 x's IEEE bits."""
    sig = types.int64(types.float64)

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        return builder.bitcast(args[0], ir.IntType(64))

    return sig, codegen


#: 2^52 + 1023: an integer n in [−1023, 2^52 − 1023) added to it lands, exactly, as n + 1023 in its
#: low mantissa bits (its bits minus _POW52_BITS)
_POW52_BIAS = 4503599627370496.0 + 1023.0
_POW52_BITS = np.int64(0x4330000000000000)


@numba.njit(inline="always")
def _pow2(n):  # type: ignore[no-untyped-def]
    # 2^n for an integer-valued float64 n in [−1022, 1023], by its exponent bits: an add, an
    # integer subtract and a shift, which vectorise on AVX2 (float64 → int64 does not before
    # AVX-512: a scalar conversion per value, ~20 % of exp's time)
    return _f64_from_bits((_bits_from_f64(n + _POW52_BIAS) - _POW52_BITS) << 52)


@numba.njit(inline="always", fastmath=EXP_FLAGS)
def exp(x):  # type: ignore[no-untyped-def]
    """e^x within 0.9 ulp (libm: 0.5), subnormal results included; 0 below −745.2, NaN for NaN;
    for x ≤ 709 (the weights' x − max ≤ 0). Call it from a kernel compiled with
    :data:`EXP_FLAGS`.

    x = n ln2 + r, |r| ≤ ln2/2 (Cody & Waite's two-part ln 2), e^r by its Taylor polynomial of
    degree 13 (truncation 4e-18), times 2^n as two powers of two (so that 2^n below the normal
    range still scales correctly)."""
    xc = x if x > -746.0 else -746.0
    xc = xc if xc < 709.0 else 709.0
    n = np.floor(xc * _LOG2E + 0.5)
    r = (xc - n * _LN2_HI) - n * _LN2_LO
    p = 1.0 + r * (1.0 + r * (1.0 / 2 + r * (1.0 / 6 + r * (1.0 / 24 + r * (1.0 / 120 + r * (
        1.0 / 720 + r * (1.0 / 5040 + r * (1.0 / 40320 + r * (1.0 / 362880 + r * (
            1.0 / 3628800 + r * (1.0 / 39916800 + r * (1.0 / 479001600 + r * (
                1.0 / 6227020800)))))))))))))
    n1 = np.floor(0.5 * n)  # n = n1 + (n − n1), each half within the normal range
    v = p * _pow2(n1) * _pow2(n - n1)
    return v if x == x else x
