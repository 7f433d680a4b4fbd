"""Smoothing angles over time: a Savitzky–Golay filter over each joint's runs of samples.

Role: deflect runs offline and can afford centred filters. The offset state's centre
μ = θref + c·g + b·s takes θref tick by tick, so an encoder's white noise would enter every
tick's prior (``reference.smooth_s``, :func:`deflect_cli.pipeline.run.model_mean`); and the
filter's estimate deviates from its posture-dependent part (μ plus the learnt compliance and
play errors) by a per-tick deviation that the filter draws afresh every tick, so a marker's
white noise lands in it tick by tick (``filter.smooth_s``, :func:`smooth_deviation`). A local
cubic over a window of 2h + 1 ticks keeps a smooth motion (a cubic exactly) and cuts white
noise to √c₀ of it (c₀ the centre coefficient, the filter being a projection: 0.46 for 11
ticks, 0.21 for 51).

Conventions: angles in rad, (T, m) tick-major as the reference table; NaN where a joint has
no sample. Each run of consecutive finite samples of a joint is smoothed on its own, unwrapped
first (a continuous joint crossing ±π) and returned on the input's branch; a run shorter than
the window is returned as it is. The ends of a run take the values of the polynomial fitted to
the run's first (last) window, as ``scipy.signal.savgol_filter(..., mode="interp")`` does.

:func:`savgol` (the value and two derivatives) serves the IMUs' motion compensation too
(:mod:`deflect_cli.attitude.motion`).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from numpy.typing import NDArray

from deflect_cli.angles import wrap

FloatArray = NDArray[np.float64]

#: the local polynomial's degree: a cubic (a smooth move's position exactly, to its jerk)
ORDER = 3


def half_window(window_s: float, period_s: float) -> int:
    """h of the 2h + 1 ticks closest to a window of ``window_s`` seconds at ticks
    ``period_s`` apart; 0 (no smoothing) when that window holds fewer ticks than a cubic
    needs to smooth anything (5)."""
    if not (window_s > 0 and period_s > 0):
        return 0
    h = int(round(window_s / period_s / 2.0))
    return h if 2 * h + 1 >= ORDER + 2 else 0


def savgol(y: FloatArray, n: int, polyorder: int, dt: float
           ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Savitzky–Golay smoothing of ``y`` (K, m) along its rows, sampled every ``dt``: the value,
    first and second derivative of the degree-``polyorder`` least-squares polynomial over the
    ``n`` (odd) samples centred on each row; the first and last n // 2 rows from the first and
    last window's polynomial (scipy's ``mode="interp"``).

    Written here, not imported: ``scipy.signal`` takes ~1 s to import, more than a whole run
    of the sample log spends filtering."""
    h = n // 2
    x = np.arange(-h, h + 1, dtype=np.float64)
    P = np.linalg.pinv(np.vander(x, polyorder + 1, increasing=True))  # window -> coefficients
    c = sliding_window_view(y, n, axis=0) @ P.T  # (K − n + 1, m, polyorder + 1), about x = 0
    edges = np.concatenate([x[:h], x[h + 1:]])  # where the first / last window's fit is used
    k = np.arange(polyorder + 1)
    out = []
    for d in range(3):
        # d-th derivative of Σ c_k x^k: Σ k!/(k−d)! c_k x^(k−d), per sample dt^d
        fac = np.array([math.perm(int(i), d) for i in k], dtype=np.float64)
        mid = c[..., d] * math.factorial(d) if d <= polyorder else np.zeros(c.shape[:2])
        pw = fac * edges[:, None] ** np.maximum(k - d, 0)  # (2h, polyorder + 1)
        head = pw[:h] @ c[0].T
        tail = pw[h:] @ c[-1].T
        out.append(np.concatenate([head, mid, tail]) / dt ** d)
    return out[0], out[1], out[2]


def smooth_angles(theta: FloatArray, half: int, order: int = ORDER,
                  stamp_ns: NDArray[np.int64] | None = None) -> FloatArray:
    """Each joint's runs of finite samples of ``theta`` (T, m) smoothed by :func:`savgol`
    over 2·half + 1 ticks (unwrapped, returned on the input's branch; a run shorter than that
    as it is); NaN stays NaN. With the ticks' ``stamp_ns`` (T,), a run also ends where the
    stamps jump by more than 1.5 times their median step (the filter assumes even ticks)."""
    th = np.asarray(theta, dtype=float)
    if th.ndim != 2:
        raise ValueError(f"'theta' must have shape (T, m), got {th.shape}")
    out = th.copy()
    if half <= 0:
        return out
    cut = np.zeros(th.shape[0], dtype=bool)  # a run may not go on from tick i − 1 to tick i
    if stamp_ns is not None and th.shape[0] > 1:
        step = np.diff(np.asarray(stamp_ns, dtype=np.int64))
        cut[1:] = step > 1.5 * np.median(step)
    for j in range(th.shape[1]):
        ok = np.isfinite(th[:, j])
        if not ok.any():
            continue
        # runs of consecutive finite samples, split at the jumps: [start, end)
        prev = np.concatenate([[False], ok[:-1]]) & ~cut
        after = np.concatenate([ok[1:] & ~cut[1:], [False]])
        starts, ends = np.flatnonzero(ok & ~prev), np.flatnonzero(ok & ~after) + 1
        for a, b in zip(starts, ends, strict=True):
            raw = th[a:b, j]
            un = np.unwrap(raw)
            if un.shape[0] >= 2 * half + 1:
                out[a:b, j] = raw + wrap(savgol(un[:, None], 2 * half + 1, order, 1.0)[0][:, 0]
                                         - un)
    return out


def smooth_deviation(mean: FloatArray, lo: FloatArray, hi: FloatArray, centre: FloatArray,
                     half: int, stamp_ns: NDArray[np.int64] | None = None
                     ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The estimate ``mean`` (T, m) with its deviation from ``centre`` (T, m: what the
    estimate owes to the posture, μ plus the learnt static errors) smoothed by
    :func:`smooth_angles` over 2·half + 1 ticks, and the interval [lo, hi] moved with it (its
    width is the tick's posterior's). Where the centre is NaN the tick keeps its estimate."""
    mean = np.asarray(mean, dtype=float)
    if half <= 0 or mean.shape[0] == 0:
        return mean.copy(), np.array(lo, dtype=float), np.array(hi, dtype=float)
    d = smooth_angles(wrap(mean - centre), half, stamp_ns=stamp_ns)
    shift = np.where(np.isfinite(d), wrap(centre + d - mean), 0.0)
    moved = wrap(mean + shift)  # on [-π, π) as the filter's means; the interval follows it
    shift = moved - mean
    return moved, np.asarray(lo + shift), np.asarray(hi + shift)
