"""Directional and Gaussian densities: von Mises, Bingham on S³, normal — in closed form.

Who uses what: the likelihood terms take the Bingham normaliser (:func:`bingham_log_normalizer`)
from here; everything else is the **tests' oracle** — the reference the compiled kernels are
checked against (:func:`vonmises_logpdf`, :func:`gaussian_logpdf`, :func:`bingham_logpdf` for
the likelihood kernels in :mod:`deflect_cli.sensors.kernels`, :func:`circular_interval` for the
filter's summary), or what the tests draw observations from (:func:`bingham_sample`).
:func:`bingham_moments` relates λ to the spread of the residuals (``E[y_i²]``). These functions
are themselves checked against quadrature, series and Monte Carlo in test_distributions.py.

Numerical core: no I/O, no plotting. Conventions:

* Vector axis last, batch axes in front; parameters broadcast against the batch axes.
* Angles are radians; everything returned as an angle is wrapped to [-π, π) by
  :func:`deflect_cli.angles.wrap` (except the interval ends of :func:`circular_interval`, which
  are deliberately left unwrapped so that ``lo <= mean <= hi``).
* Quaternions are ``(..., 4)`` in xyzw order, unit, with ``q`` and ``-q`` the same rotation;
  the Bingham density is antipodally symmetric, ``p(q) == p(-q)``.
* Densities are returned as logs and computed in log space with exponentially scaled special
  functions (``i0e``, ``i1e``) and ``logsumexp``, so that they stay finite for concentrations
  from 0 up to 1e6 (von Mises) and Bingham eigenvalues down to -1e5 (and beyond).
* Randomness only through an explicit ``rng: numpy.random.Generator``.
* Public functions validate their arguments and raise ``ValueError`` naming the parameter;
  private ``_x`` functions do the maths without checks.

Bingham parametrisation: ``M`` is a 4x4 orthogonal matrix whose columns are the axes and ``lam``
the four exponents, density ``p(q) = exp(qᵀ M diag(lam) Mᵀ q) / C(lam)`` with respect to the
surface measure on S³ (area 2π²). Since ``qᵀq = 1``, adding a constant to every ``lam_i``
changes nothing but ``C`` (``C(lam + c) = e^c C(lam)``); internally only ``lam - max(lam)`` is
used.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import solve_triangular
from scipy.special import i0e, i1e, logsumexp

from deflect_cli.angles import wrap

FloatArray = NDArray[np.float64]

__all__ = [
    "bingham_log_normalizer",
    "bingham_logpdf",
    "bingham_moments",
    "bingham_sample",
    "circular_interval",
    "gaussian_logpdf",
    "vonmises_logpdf",
]

_LOG_2PI = float(np.log(2.0 * np.pi))
_LOG_2PI2 = float(np.log(2.0 * np.pi**2))  # log of the area of S³

# --------------------------------------------------------------------------------------------
# validation helpers
# --------------------------------------------------------------------------------------------


def _finite(name: str, value: ArrayLike) -> FloatArray:
    a = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name!r} must be finite")
    return a


def _check_kappa(kappa: ArrayLike) -> FloatArray:
    k = np.asarray(kappa, dtype=float)
    if np.any(np.isnan(k)) or np.any(k < 0.0):
        raise ValueError("'kappa' must be >= 0")
    if not np.all(np.isfinite(k)):
        raise ValueError("'kappa' must be finite")
    return k


def _check_rng(rng: object) -> np.random.Generator:
    if not isinstance(rng, np.random.Generator):
        raise ValueError("'rng' must be a numpy.random.Generator")
    return rng


def _check_size(size: int | tuple[int, ...]) -> tuple[int, ...]:
    shape = (size,) if isinstance(size, int | np.integer) else tuple(size)
    if not all(isinstance(s, int | np.integer) and s >= 0 for s in shape):
        raise ValueError("'size' must be a non-negative int or a tuple of them")
    return tuple(int(s) for s in shape)


def _check_lam(lam: ArrayLike, batched: bool = True) -> FloatArray:
    a = np.asarray(lam, dtype=float)
    if a.ndim == 0 or a.shape[-1] != 4 or (not batched and a.shape != (4,)):
        want = "(..., 4)" if batched else "(4,)"
        raise ValueError(f"'lam' must have shape {want}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("'lam' must be finite")
    return a


def _check_M(M: ArrayLike) -> FloatArray:
    a = np.asarray(M, dtype=float)
    if a.shape != (4, 4):
        raise ValueError(f"'M' must have shape (4, 4), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("'M' must be finite")
    if np.max(np.abs(a.T @ a - np.eye(4))) > 1e-8:
        raise ValueError("'M' must be orthogonal (|MᵀM - I| <= 1e-8)")
    return a


def _check_quat(q: ArrayLike) -> FloatArray:
    a = np.asarray(q, dtype=float)
    if a.ndim == 0 or a.shape[-1] != 4:
        raise ValueError(f"'q' must have shape (..., 4), got {a.shape}")
    n = np.linalg.norm(a, axis=-1, keepdims=True)
    if not np.all(np.isfinite(n)) or np.any(n == 0.0):
        raise ValueError("'q' must be finite and non-zero")
    return a / n


# --------------------------------------------------------------------------------------------
# von Mises
# --------------------------------------------------------------------------------------------


def _vonmises_logpdf(x: FloatArray, kappa: FloatArray, loc: FloatArray) -> FloatArray:
    # p = exp(κ cos d)/(2π I0(κ)), I0(κ) = i0e(κ) e^κ: log p = κ(cos d - 1) - log(2π i0e(κ));
    # cos d - 1 = -2 sin²(d/2) keeps the small-d difference exact for κ up to 1e6.
    s = np.sin(0.5 * (x - loc))
    return -2.0 * kappa * s * s - _LOG_2PI - np.log(i0e(kappa))


def vonmises_logpdf(x: ArrayLike, kappa: ArrayLike, loc: ArrayLike = 0.0) -> FloatArray:
    """Log density of the von Mises distribution on the circle.

    Parameters
    ----------
    x : (...) array_like
        Angles (rad), any real value (the density is 2π-periodic).
    kappa : (...) array_like
        Concentration >= 0 (0 is the uniform density 1/(2π)); broadcasts against ``x``.
    loc : (...) array_like
        Mean direction (rad); broadcasts against ``x``.

    Returns
    -------
    (...) ndarray
        ``log p(x)``, finite for every ``kappa`` in [0, 1e6] (and beyond).
    """
    k = _check_kappa(kappa)
    m = _finite("loc", loc)
    return _vonmises_logpdf(np.asarray(x, dtype=float), k, m)


def _weights_along(
    x: FloatArray, weights: ArrayLike | None, axis: int
) -> tuple[FloatArray, FloatArray]:
    """x moved so that ``axis`` is last, and non-negative weights broadcast to it."""
    if x.ndim == 0:
        raise ValueError("'x' must have at least one dimension")
    if not -x.ndim <= axis < x.ndim:
        raise ValueError(f"'axis' {axis} out of range for 'x' of shape {x.shape}")
    ax = axis % x.ndim
    xm = np.moveaxis(x, ax, -1)
    if xm.shape[-1] == 0:
        raise ValueError("'x' must not be empty along 'axis'")
    if weights is None:
        return xm, np.ones(xm.shape)
    w = np.asarray(weights, dtype=float)
    if w.ndim == 1 and x.ndim >= 1:
        if w.shape[0] != x.shape[ax]:
            raise ValueError(
                f"'weights' of shape {w.shape} must match 'x' along axis {axis} ({x.shape[ax]})"
            )
        wm = np.broadcast_to(w, xm.shape)
    else:
        if w.shape != x.shape:
            raise ValueError(f"'weights' must have shape {x.shape} or ({x.shape[ax]},)")
        wm = np.moveaxis(w, ax, -1)
    if not np.all(np.isfinite(wm)) or np.any(wm < 0.0):
        raise ValueError("'weights' must be finite and >= 0")
    if np.any(np.sum(wm, axis=-1) <= 0.0):
        raise ValueError("'weights' must have a positive sum")
    return xm, wm


def _circular_mean_last(x: FloatArray, w: FloatArray) -> FloatArray:
    return wrap(np.arctan2(np.sum(w * np.sin(x), axis=-1), np.sum(w * np.cos(x), axis=-1)))


def _weighted_quantile_last(d: FloatArray, w: FloatArray, p: float) -> FloatArray:
    # Inverted weighted CDF with midpoint at exact steps ("averaged inverted CDF", numpy's
    # method="averaged_inverted_cdf", Hyndman & Fan type 2).
    order = np.argsort(d, axis=-1, kind="stable")
    ds = np.take_along_axis(d, order, axis=-1)
    ws = np.take_along_axis(w, order, axis=-1)
    S = np.cumsum(ws, axis=-1)
    W = S[..., -1:]
    t = p * W
    tol = 1e-12 * W
    n = d.shape[-1]
    i = np.minimum(np.argmax(S >= t - tol, axis=-1), n - 1)
    above = S > t + tol
    j = np.where(np.any(above, axis=-1), np.argmax(above, axis=-1), n - 1)
    lo = np.take_along_axis(ds, i[..., None], axis=-1)[..., 0]
    hi = np.take_along_axis(ds, j[..., None], axis=-1)[..., 0]
    return 0.5 * (lo + hi)


def circular_interval(
    x: ArrayLike,
    weights: ArrayLike | None = None,
    level: float = 0.95,
    axis: int = 0,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Weighted circular mean and a central ``level`` interval around it.

    With ``mean`` the weighted circular mean and ``d = wrap(x - mean)`` the deviations in
    [-π, π), ``lo = mean + Q((1 - level)/2)`` and ``hi = mean + Q((1 + level)/2)``, where ``Q``
    is the weighted quantile of ``d`` defined as the inverse of the weighted empirical CDF
    ``F(t) = Σ_{d_i <= t} w_i / Σ w_i``: ``Q(p)`` is the smallest ``d_(k)`` with
    ``F(d_(k)) >= p``, and where ``F(d_(k)) == p`` exactly (to 1e-12 relative) the midpoint of
    ``d_(k)`` and the next deviation of positive weight. This is numpy's
    ``method="averaged_inverted_cdf"`` (Hyndman & Fan type 2) generalised to weights: it is
    invariant to scaling the weights, with equal weights it equals
    ``numpy.quantile(d, p, method="averaged_inverted_cdf")``, and with integer weights it equals
    the unweighted quantile of the sample with each angle repeated ``w_i`` times.

    ``lo`` and ``hi`` are *not* wrapped, so an interval across ±π stays one interval; they are
    clamped to the mean (``lo = mean + min(Q_lo, 0)``, ``hi = mean + max(Q_hi, 0)``), so that
    ``mean - π <= lo <= mean <= hi < mean + π`` always holds (the clamp acts only in
    pathological, very skewed samples where more than ``(1 + level)/2`` of the weight lies on
    one side of the mean).

    Parameters
    ----------
    x : (n, ...) array_like
        Angles (rad), samples along ``axis`` (default 0: particles ``(N, m)`` -> ``(m,)``).
    weights : (n,) or x.shape array_like, optional
        Non-negative weights with a positive sum; default equal.
    level : float
        Coverage in (0, 1).
    axis : int
        The sample axis (default 0: particles ``(N, m)`` give ``(m,)``).

    Returns
    -------
    mean, lo, hi : x.shape without ``axis`` ndarrays
    """
    if not 0.0 < float(level) < 1.0:
        raise ValueError("'level' must be in (0, 1)")
    xm, wm = _weights_along(np.asarray(x, dtype=float), weights, axis)
    mean = _circular_mean_last(xm, wm)
    d = wrap(xm - mean[..., None])
    q_lo = _weighted_quantile_last(d, wm, 0.5 * (1.0 - level))
    q_hi = _weighted_quantile_last(d, wm, 0.5 * (1.0 + level))
    return mean, mean + np.minimum(q_lo, 0.0), mean + np.maximum(q_hi, 0.0)


# --------------------------------------------------------------------------------------------
# Gaussian
# --------------------------------------------------------------------------------------------


def gaussian_logpdf(x: ArrayLike, mean: ArrayLike, cov: ArrayLike) -> FloatArray:
    """Multivariate normal log density via the Cholesky factor of ``cov``.

    Parameters
    ----------
    x : (..., d) array_like
    mean : (d,) or (..., d) array_like
        Broadcasts against ``x``.
    cov : (d, d) array_like
        Symmetric positive definite.

    Returns
    -------
    (...) ndarray
    """
    xa = np.asarray(x, dtype=float)
    if xa.ndim == 0:
        raise ValueError(f"'x' must have shape (..., d), got {xa.shape}")
    dim = xa.shape[-1]
    mu = _finite("mean", mean)
    if mu.ndim == 0 or mu.shape[-1] != dim:
        raise ValueError(f"'mean' must have shape (..., {dim}), got {mu.shape}")
    S = _finite("cov", cov)
    if S.shape != (dim, dim):
        raise ValueError(f"'cov' must have shape ({dim}, {dim}), got {S.shape}")
    if not np.allclose(S, S.T, rtol=1e-10, atol=1e-14 * np.max(np.abs(S), initial=0.0)):
        raise ValueError("'cov' must be symmetric")
    try:
        L = np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        raise ValueError("'cov' must be positive definite") from None
    r = xa - mu
    shape = r.shape[:-1]
    # log N = -(d log 2π + log det Σ + |L⁻¹ r|²)/2 with Σ = L Lᵀ, log det Σ = 2 Σ log L_ii.
    z = solve_triangular(L, r.reshape(-1, dim).T, lower=True, check_finite=False)
    maha = np.sum(z * z, axis=0).reshape(shape)
    return -0.5 * (dim * _LOG_2PI + 2.0 * np.sum(np.log(np.diag(L))) + maha)


# --------------------------------------------------------------------------------------------
# Bingham on S³
# --------------------------------------------------------------------------------------------
#
# Normaliser by a 1-D integral. Sort l1 <= l2 <= l3 <= l4 = 0 (shifted) and use Hopf-type
# coordinates y = (cos φ cos a, cos φ sin a, sin φ cos b, sin φ sin b), dy = cos φ sin φ dφ da db.
# ∫₀^{2π} exp(α cos²a + β sin²a) da = 2π e^{(α+β)/2} I0((α-β)/2), and with u = sin²φ, v = 1 - u,
#     C = 2π² ∫₀¹ exp(v l2 + u l4) i0e(v d12) i0e(u d34) du,   d12 = (l1-l2)/2, d34 = (l3-l4)/2,
# because e^{(s+|d|)} = e^{max} absorbs the scaling of i0e. All factors are <= 1, the integrand is
# smooth but has boundary layers of width ~1/|l| at u = 1 (and at u = 0, where it is then tiny).
# Composite Gauss-Legendre on panels graded geometrically (ratio 2) towards both ends, down to
# 2^-41, resolves layers for |l| up to ~1e10; weights and nodes are fixed, so a call is one
# vectorised evaluation (1312 nodes) followed by a logsumexp.

_GL_N = 16
_GRADING_LEVELS = 40


def _bingham_nodes() -> tuple[FloatArray, FloatArray, FloatArray]:
    x, w = np.polynomial.legendre.leggauss(_GL_N)
    br = np.concatenate([[0.0], 0.5 * 2.0 ** -np.arange(_GRADING_LEVELS, -1, -1.0)])
    a, b = br[:-1], br[1:]
    s = (0.5 * (a + b))[:, None] + (0.5 * (b - a))[:, None] * x
    ws = ((0.5 * (b - a))[:, None] * w).ravel()
    s = s.ravel()
    # Lower half: u = s (v = 1 - s exact enough); upper half: v = s, so v stays exact near u = 1.
    u = np.concatenate([s, 1.0 - s])
    v = np.concatenate([1.0 - s, s])
    return u, v, np.log(np.concatenate([ws, ws]))


_BU, _BV, _BLOGW = _bingham_nodes()
_CHUNK = 512


def _bingham_terms(ls: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Log integrand plus log weight at the nodes, ``(B, Q)``, for sorted shifted ``ls (B, 4)``."""
    d12 = (0.5 * (ls[:, 0] - ls[:, 1]))[:, None]
    d34 = (0.5 * (ls[:, 2] - ls[:, 3]))[:, None]
    z12 = _BV * d12
    z34 = _BU * d34
    logf = _BLOGW + _BV * ls[:, 1:2] + _BU * ls[:, 3:4] + np.log(i0e(z12)) + np.log(i0e(z34))
    return logf, z12, z34


def _sorted_shifted(lam: FloatArray) -> tuple[FloatArray, FloatArray, NDArray[np.intp]]:
    order = np.argsort(lam, axis=-1, kind="stable")
    ls = np.take_along_axis(lam, order, axis=-1)
    mx = ls[..., 3:4]
    return ls - mx, mx[..., 0], order


def _bingham_log_normalizer(lam: FloatArray) -> FloatArray:
    flat = lam.reshape(-1, 4)
    ls, mx, _ = _sorted_shifted(flat)
    out = np.empty(flat.shape[0])
    for k in range(0, flat.shape[0], _CHUNK):
        logf, _, _ = _bingham_terms(ls[k : k + _CHUNK])
        out[k : k + _CHUNK] = logsumexp(logf, axis=-1)
    return (_LOG_2PI2 + mx + out).reshape(lam.shape[:-1])


def bingham_log_normalizer(lam: ArrayLike) -> FloatArray:
    """Log normalising constant ``log C(lam)`` of the Bingham density on S³.

    ``C(lam) = ∫_{S³} exp(Σ lam_i y_i²) dy`` over the surface measure (``C(0) = 2π²``),
    computed by a 1-D integral (Hopf coordinates, modified Bessel functions) with graded
    Gauss-Legendre quadrature in log space. Accurate to ~1e-13 (relative) for any
    ``lam - max(lam)`` in [-1e5, 0]⁴, ties included; symmetric in the ``lam_i``.

    Parameters
    ----------
    lam : (..., 4) array_like
        Finite exponents.

    Returns
    -------
    (...) ndarray
    """
    return _bingham_log_normalizer(_check_lam(lam))


def _bingham_moments(lam: FloatArray) -> FloatArray:
    # E[y_i²] = ∂ log C/∂ lam_i. Differentiating the a-integral: ∂/∂α of e^{(α+β)/2} I0((α-β)/2)
    # = e^{(α+β)/2} (I0 + I1)/2, so E[cos²a | φ] = (1 + I1/I0)(z)/2 (z = (α-β)/2, I1 odd).
    flat = lam.reshape(-1, 4)
    ls, _, order = _sorted_shifted(flat)
    out = np.empty(flat.shape)
    for k in range(0, flat.shape[0], _CHUNK):
        logf, z12, z34 = _bingham_terms(ls[k : k + _CHUNK])
        p = np.exp(logf - logsumexp(logf, axis=-1, keepdims=True))
        r12 = i1e(z12) / i0e(z12)
        r34 = i1e(z34) / i0e(z34)
        pv = p * _BV
        pu = p * _BU
        m = np.stack(
            [
                np.sum(pv * (1.0 + r12), axis=-1),
                np.sum(pv * (1.0 - r12), axis=-1),
                np.sum(pu * (1.0 + r34), axis=-1),
                np.sum(pu * (1.0 - r34), axis=-1),
            ],
            axis=-1,
        )
        m = 0.5 * m
        m /= np.sum(m, axis=-1, keepdims=True)
        # back from sorted to the caller's order
        np.put_along_axis(out[k : k + _CHUNK], order[k : k + _CHUNK], m, axis=-1)
    return out.reshape(lam.shape)


def bingham_moments(lam: ArrayLike) -> FloatArray:
    """Second moments ``E[y_i²]`` in the ``M`` frame (``y = Mᵀ q``), equal to ``∂ log C/∂ lam_i``.

    Parameters
    ----------
    lam : (..., 4) array_like

    Returns
    -------
    (..., 4) ndarray
        Non-negative, summing to 1 over the last axis. ``E[q qᵀ] = M diag(moments) Mᵀ``.
    """
    return _bingham_moments(_check_lam(lam))


def _bingham_logpdf(q: FloatArray, M: FloatArray, lam: FloatArray, log_c: float) -> FloatArray:
    # exp(qᵀ M diag(lam) Mᵀ q) / C(lam); with |q| = 1, Σ lam_i y_i² = max + Σ (lam_i - max) y_i²,
    # and the shifted form has no cancellation for large |lam|.
    mx = float(np.max(lam))
    y = q @ M
    return np.sum((lam - mx) * y * y, axis=-1) + mx - log_c


def bingham_logpdf(q: ArrayLike, M: ArrayLike, lam: ArrayLike) -> FloatArray:
    """Log Bingham density (w.r.t. the surface measure on S³) of unit quaternions.

    Parameters
    ----------
    q : (..., 4) array_like
        Quaternions, xyzw; normalised first (``q`` and ``-q`` give the same value).
    M : (4, 4) array_like
        Orthogonal; columns are the axes.
    lam : (4,) array_like
        Exponents.

    Returns
    -------
    (...) ndarray
    """
    Ma = _check_M(M)
    la = _check_lam(lam, batched=False)
    qa = _check_quat(q)
    return _bingham_logpdf(qa, Ma, la, float(_bingham_log_normalizer(la)))


def _acg_b(a: FloatArray) -> float:
    # Kent, Ganeiber & Mardia (2013): b solves Σ 1/(b + 2 a_i) = 1 on [1, q] (a_i >= 0, min 0).
    def g(b: float) -> float:
        return float(np.sum(1.0 / (b + 2.0 * a))) - 1.0

    if g(4.0) >= 0.0:  # all a_i = 0: uniform, Ω = I
        return 4.0
    from scipy.optimize import brentq  # here: scipy.optimize costs a run ~0.4 s to import

    return float(brentq(g, 1.0, 4.0, xtol=1e-14, rtol=4 * np.finfo(float).eps))


def _bingham_sample(M: FloatArray, lam: FloatArray, n: int, rng: np.random.Generator) -> FloatArray:
    # Rejection from the angular central Gaussian ACG(Ω), Ω = I + 2A/b, in the M frame, where
    # the Bingham density is ∝ exp(-yᵀ A y) with A = diag(a), a = max(lam) - lam >= 0.
    a = np.max(lam) - lam
    b = _acg_b(a)
    omega = 1.0 + 2.0 * a / b
    sd = 1.0 / np.sqrt(omega)
    # f*/g* = exp(-yᵀAy) (yᵀΩy)^{q/2} <= M* = exp(-(q - b)/2) (q/b)^{q/2}, q = 4.
    log_mstar = -0.5 * (4.0 - b) + 2.0 * np.log(4.0 / b)
    out = np.empty((n, 4))
    filled = 0
    rate = 0.5
    while filled < n:
        m = max(64, int(1.2 * (n - filled) / rate))
        z = rng.standard_normal((m, 4)) * sd
        y = z / np.linalg.norm(z, axis=-1, keepdims=True)
        y2 = y * y
        log_ratio = -(y2 @ a) + 2.0 * np.log(y2 @ omega) - log_mstar
        keep = np.log(rng.random(m)) < log_ratio
        acc = y[keep]
        rate = max(0.05, acc.shape[0] / m)
        take = min(acc.shape[0], n - filled)
        out[filled : filled + take] = acc[:take]
        filled += take
    return out @ M.T


def bingham_sample(
    M: ArrayLike, lam: ArrayLike, size: int | tuple[int, ...], rng: np.random.Generator
) -> FloatArray:
    """Draw unit quaternions from the Bingham distribution.

    Kent, Ganeiber & Mardia (2013) rejection sampling with an angular central Gaussian envelope
    (acceptance measured >= 0.44 for every concentration, ties included; 1 for lam = 0). The sign
    of each sample is arbitrary (``q`` and ``-q`` are equally likely).

    Parameters
    ----------
    M : (4, 4) array_like
        Orthogonal; columns are the axes.
    lam : (4,) array_like
        Exponents.
    size : int or tuple of int
        Batch shape.
    rng : numpy.random.Generator

    Returns
    -------
    (*size, 4) ndarray
        Unit quaternions, xyzw.
    """
    Ma = _check_M(M)
    la = _check_lam(lam, batched=False)
    shape = _check_size(size)
    g = _check_rng(rng)
    n = int(np.prod(shape, dtype=np.int64))
    return _bingham_sample(Ma, la, n, g).reshape(shape + (4,))
