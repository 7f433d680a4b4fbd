"""Resampling schemes as plain functions ``indices = scheme(weights, rng)``, chosen by name.

``weights`` are normalised linear weights ``(N,)``; the result is ``(N,)`` int64 ancestor
indices. Stratified is the paper's choice (Li, Bolić & Djurić 2015); systematic, multinomial
and residual are the other classical schemes of that survey.

Their arithmetic is compiled (the filter's compiled loop, :mod:`deflect_cli.filterloop`, runs
the same functions with the same uniforms, drawn from the same generator): the running sums
in order, and residual's normalising sum in numpy's pairwise order, so that both give the same
ancestors to the bit.
"""

from __future__ import annotations

from collections.abc import Callable

import numba
import numpy as np
from numpy.typing import NDArray

Scheme = Callable[[NDArray[np.float64], np.random.Generator], NDArray[np.int64]]


@numba.njit(cache=True)
def _inverse_cdf(cumw, u):  # type: ignore[no-untyped-def]
    # u sorted ascending: one merge pass instead of N binary searches
    N = u.shape[0]
    out = np.empty(N, dtype=np.int64)
    j = 0
    last = cumw.shape[0] - 1
    for i in range(N):
        while j < last and cumw[j] < u[i]:
            j += 1
        out[i] = j
    return out


@numba.njit(cache=True)
def _cumsum(weights):  # type: ignore[no-untyped-def]
    # the normalised running sum, in order (as np.cumsum, then / the last value)
    N = weights.shape[0]
    c = np.empty(N)
    acc = weights[0]
    c[0] = acc
    for i in range(1, N):
        acc += weights[i]
        c[i] = acc
    last = c[N - 1]
    for i in range(N):
        c[i] /= last
    return c


@numba.njit(cache=True)
def _pairwise_leaf(a, i0, n):  # type: ignore[no-untyped-def]
    # numpy's pairwise_sum for n <= 128: 8 accumulators, then the rest in order
    if n < 8:
        res = 0.0
        for i in range(i0, i0 + n):
            res += a[i]
        return res
    r0, r1, r2, r3 = a[i0], a[i0 + 1], a[i0 + 2], a[i0 + 3]
    r4, r5, r6, r7 = a[i0 + 4], a[i0 + 5], a[i0 + 6], a[i0 + 7]
    i = 8
    while i < n - (n % 8):
        r0 += a[i0 + i]
        r1 += a[i0 + i + 1]
        r2 += a[i0 + i + 2]
        r3 += a[i0 + i + 3]
        r4 += a[i0 + i + 4]
        r5 += a[i0 + i + 5]
        r6 += a[i0 + i + 6]
        r7 += a[i0 + i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[i0 + i]
        i += 1
    return res


@numba.njit(cache=True)
def _pairwise_sum(a, i0, n):  # type: ignore[no-untyped-def]
    """numpy's float64 sum of ``a[i0 : i0 + n]`` in its order: halves (rounded to multiples of
    8) summed recursively down to blocks of at most 128 (numpy's pairwise_sum), so that
    residual's scaling is numpy's to the bit in compiled code too. The recursion runs on an
    explicit stack: numba's on-disk cache cannot hold a self-recursive function."""
    if n <= 128:
        return _pairwise_leaf(a, i0, n)
    depth = 64
    s_i = np.empty(depth, dtype=np.int64)
    s_n = np.empty(depth, dtype=np.int64)
    s_stage = np.empty(depth, dtype=np.int64)
    s_left = np.empty(depth)
    top = 0
    s_i[0], s_n[0], s_stage[0] = i0, n, 0
    value = 0.0  # the value the last finished frame returned
    while top >= 0:
        ii, nn = s_i[top], s_n[top]
        if nn <= 128:
            value = _pairwise_leaf(a, ii, nn)
            top -= 1
            continue
        n2 = nn // 2
        n2 -= n2 % 8
        st = s_stage[top]
        if st == 0:  # the left half first
            s_stage[top] = 1
            top += 1
            s_i[top], s_n[top], s_stage[top] = ii, n2, 0
        elif st == 1:  # then the right half
            s_left[top] = value
            s_stage[top] = 2
            top += 1
            s_i[top], s_n[top], s_stage[top] = ii + n2, nn - n2, 0
        else:
            value = s_left[top] + value
            top -= 1
    return value


@numba.njit(cache=True)
def _residual_split(weights):  # type: ignore[no-untyped-def]
    """Residual resampling's deterministic part: the ancestors ⌊N w_i⌋ times each (in order)
    and the fractional remainders N w_i − ⌊N w_i⌋ (numpy's arithmetic, to the bit)."""
    N = weights.shape[0]
    total = _pairwise_sum(weights, 0, N)
    frac = np.empty(N)
    counts = np.empty(N, dtype=np.int64)
    det = 0
    for i in range(N):
        scaled = N * weights[i] / total
        c = np.int64(np.floor(scaled))
        counts[i] = c
        frac[i] = scaled - c
        det += c
    idx = np.empty(det, dtype=np.int64)
    k = 0
    for i in range(N):
        for _ in range(counts[i]):
            idx[k] = i
            k += 1
    return idx, frac


@numba.njit(cache=True)
def _residual_finish(det, frac, u):  # type: ignore[no-untyped-def]
    # the deterministic ancestors, then the rest drawn from the remainders (u sorted)
    extra = _inverse_cdf(_cumsum(frac), u)
    out = np.empty(det.shape[0] + extra.shape[0], dtype=np.int64)
    out[: det.shape[0]] = det
    out[det.shape[0]:] = extra
    return out


@numba.njit(cache=True)
def _strata_merge(weights, U, out):  # type: ignore[no-untyped-def]
    # one point in each stratum [i/N, (i+1)/N): u_i = (i + U_i)/N, merged against the running
    # cumulative weight (weights need not sum exactly to 1); the definition of the ancestors,
    # and :func:`_strata`'s path for inputs its counting does not cover
    N = U.shape[0]
    M = weights.shape[0]
    total = 0.0
    for i in range(M):
        total += weights[i]
    j = 0
    acc = weights[0]
    for i in range(N):
        u = (i + U[i]) / N * total
        while j < M - 1 and acc < u:
            j += 1
            acc += weights[j]
        out[i] = j


@numba.njit(cache=True)
def _strata_into(weights, U, cum, up, out):  # type: ignore[no-untyped-def]
    """:func:`_strata_merge`'s ancestors into ``out`` (N,) without its data-dependent branches;
    scratch ``cum`` (M,), ``up`` (N + 3,).

    Why hand-written: the merge's inner loop exits after a data-dependent number of steps, a
    mispredicted branch per particle or so (~20 ns each; the resampling's whole cost at
    N = 2048, 40 → 20 µs). The merge gives ancestor j to the points with c[j−1] < u_i ≤ c[j]
    (c the running sums in order, as its accumulator takes them), and both c and u ascend:
    with n_j = #{i : u_i ≤ c[j]}, ancestor i is #{j ≤ M − 2 : n_j ≤ i}, a count per value of
    n_j and then its running sum. n_j is the stratum of c[j], g = ⌊c[j] N / total⌋, plus one
    if that stratum's point is ≤ c[j]; that is right unless rounding at a stratum's edge moved
    a neighbouring point (checked, u_{g−1} ≤ c[j] < u_{g+1}; else counted out). The same
    ancestors to the bit; inputs outside what this relies on (a negative or NaN weight, a
    zero or non-finite total, points that do not ascend) take the merge."""
    N = U.shape[0]
    M = weights.shape[0]
    # c: the merge's accumulator, 0 + w_0 + … + w_j; total its last value
    acc = 0.0
    ok = True
    for j in range(M):
        wj = weights[j]
        ok = ok & (wj >= 0.0)
        acc += wj
        cum[j] = acc
    total = acc
    scale = N / total if total > 0.0 else np.inf
    if not (ok and total < np.inf and scale < np.inf):
        _strata_merge(weights, U, out)
        return
    # up[i + 1] = u_i, between −inf and two +inf
    up[0] = -np.inf
    for i in range(N):
        up[i + 1] = (i + U[i]) / N * total
    up[N + 1] = np.inf
    up[N + 2] = np.inf
    asc = True
    for i in range(N):
        asc = asc & (up[i] <= up[i + 1])
    if not asc:
        _strata_merge(weights, U, out)
        return
    for i in range(N):
        out[i] = 0
    one = np.uint64(1)
    prev = np.uint64(N)
    run = 0
    for j in range(M - 1):
        cj = cum[j]
        # 0 ≤ g ≤ N: c[j] ≤ total; converted through int64 (one instruction, where uint64's
        # is several), then unsigned: no index wrapping
        g = np.uint64(np.int64(cj * scale))
        n = g + np.uint64(up[g + one] <= cj)
        if not ((up[g] <= cj) & (cj < up[g + 2 * one])):
            while up[n] > cj:
                n -= one
            while up[n + one] <= cj:
                n += one
        if n >= N:  # so are the rest: n_j ascends
            break
        # the count of n: the j's of one n are consecutive (n_j ascends), so the count runs in
        # a register and is stored, never loaded back (out[n] += 1 waited on its last store)
        run = run * (n == prev) + 1
        out[n] = run
        prev = n
    run = 0
    for i in range(N):
        run += out[i]
        out[i] = run


@numba.njit(cache=True)
def _strata(weights, U):  # type: ignore[no-untyped-def]
    # stratified (and systematic) resampling's ancestors for the uniforms U (N,)
    N = U.shape[0]
    out = np.empty(N, dtype=np.int64)
    _strata_into(weights, U, np.empty(weights.shape[0]), np.empty(N + 3), out)
    return out


def stratified(weights: NDArray[np.float64], rng: np.random.Generator) -> NDArray[np.int64]:
    return _strata(weights, rng.random(weights.shape[0]))  # type: ignore[no-any-return]


def systematic(weights: NDArray[np.float64], rng: np.random.Generator) -> NDArray[np.int64]:
    return _strata(weights, np.full(weights.shape[0], rng.random()))  # type: ignore[no-any-return]


def multinomial(weights: NDArray[np.float64], rng: np.random.Generator) -> NDArray[np.int64]:
    N = weights.shape[0]
    u = np.sort(rng.random(N))
    return _inverse_cdf(_cumsum(weights), u)  # type: ignore[no-any-return]


def residual(weights: NDArray[np.float64], rng: np.random.Generator) -> NDArray[np.int64]:
    N = weights.shape[0]
    det, frac = _residual_split(weights)
    rest = N - det.shape[0]
    if rest == 0:
        return det  # type: ignore[no-any-return]
    return _residual_finish(det, frac, np.sort(rng.random(rest)))  # type: ignore[no-any-return]


#: scheme ids of the filter's compiled loop (:mod:`deflect_cli.filterloop`), by name
SCHEME_IDS = {"stratified": 0, "systematic": 1, "multinomial": 2, "residual": 3}


SCHEMES: dict[str, Scheme] = {
    "stratified": stratified,
    "systematic": systematic,
    "multinomial": multinomial,
    "residual": residual,
}
