"""Resampling schemes as plain functions ``indices = scheme(weights, rng)``, chosen by name.

``weights`` are normalised linear weights ``(N,)``; the result is ``(N,)`` int64 ancestor
indices. Stratified is the paper's choice (Li, Bolić & Djurić 2015); systematic, multinomial
and residual are the other classical schemes of that survey.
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


def _cumsum(weights: NDArray[np.float64]) -> NDArray[np.float64]:
    c = np.cumsum(weights)
    c /= c[-1]
    return c


@numba.njit(cache=True)
def _strata(weights, U):  # type: ignore[no-untyped-def]
    # one point in each stratum [i/N, (i+1)/N): u_i = (i + U_i)/N, merged against the running
    # cumulative weight (weights need not sum exactly to 1)
    N = U.shape[0]
    M = weights.shape[0]
    total = 0.0
    for i in range(M):
        total += weights[i]
    out = np.empty(N, dtype=np.int64)
    j = 0
    acc = weights[0]
    for i in range(N):
        u = (i + U[i]) / N * total
        while j < M - 1 and acc < u:
            j += 1
            acc += weights[j]
        out[i] = j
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
    scaled = N * weights / weights.sum()
    counts = np.floor(scaled).astype(np.int64)
    det = np.repeat(np.arange(N), counts)
    rest = N - det.shape[0]
    if rest == 0:
        return det
    frac = scaled - counts
    u = np.sort(rng.random(rest))
    extra = _inverse_cdf(_cumsum(frac), u)
    return np.concatenate([det, extra])


SCHEMES: dict[str, Scheme] = {
    "stratified": stratified,
    "systematic": systematic,
    "multinomial": multinomial,
    "residual": residual,
}
