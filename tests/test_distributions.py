"""Tests of deflect_cli.distributions against independent references.

Every test names its reference and tolerance in a comment. References: scipy.stats, scipy
quadrature, closed forms derived by hand (derivations in the comments), the hypergeometric
series of the Bingham constant, a tensor-product quadrature over S³ in hyperspherical
coordinates, and Monte Carlo with fixed seeds.
"""

from __future__ import annotations

import functools
import itertools

import numpy as np
import pytest
from scipy import integrate, stats
from scipy.special import gammaln, i0e, i1e, iv, logsumexp

from deflect_cli.angles import wrap
from deflect_cli.distributions import (
    bingham_log_normalizer,
    bingham_logpdf,
    bingham_moments,
    bingham_sample,
    circular_interval,
    gaussian_logpdf,
    vonmises_logpdf,
)

LOG_2PI2 = np.log(2.0 * np.pi**2)


def random_orthogonal(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.standard_normal((4, 4)))
    return q * np.sign(np.diag(r))


# ---------------------------------------------------------------------------------------------
# von Mises
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kappa", [0.01, 0.5, 1.0, 10.0, 100.0, 500.0])
def test_vonmises_logpdf_matches_scipy(kappa: float) -> None:
    # Reference: scipy.stats.vonmises.logpdf; tolerance 1e-10 absolute (both are double
    # precision evaluations of the same closed form).
    x = np.linspace(-np.pi, np.pi, 101)
    loc = 0.7
    ref = stats.vonmises.logpdf(x, kappa, loc=loc)
    np.testing.assert_allclose(vonmises_logpdf(x, kappa, loc), ref, rtol=1e-12, atol=1e-10)


@pytest.mark.parametrize("kappa", [0.0, 1e-3, 1.0, 100.0, 1e4, 1e6])
def test_vonmises_integrates_to_one(kappa: float) -> None:
    # Reference: the total probability 1, by scipy.integrate.quad; tolerance 1e-9. For large
    # kappa integrate over mode ± 40/sqrt(kappa) (the mass outside is < exp(-800)).
    loc = -2.9  # near -π so the window may cross the cut; integrate in d = x - loc instead
    half = min(np.pi, 40.0 / np.sqrt(kappa)) if kappa > 0 else np.pi
    total, _ = integrate.quad(
        lambda d: np.exp(vonmises_logpdf(loc + d, kappa, loc)),
        -half,
        half,
        points=[0.0],
        epsabs=0.0,
        epsrel=1e-12,
        limit=200,
    )
    assert abs(total - 1.0) < 1e-9


def test_vonmises_finite_at_extremes_and_periodic() -> None:
    # Reference: exact properties (finite log density; 2π periodicity); periodicity to
    # 1e-9 * max(1, kappa) absolute (rounding of x + 2π scaled by kappa).
    x = np.linspace(-np.pi, np.pi, 1001, endpoint=False)
    for kappa in [0.0, 1e6]:
        v = vonmises_logpdf(x, kappa, 1.0)
        assert np.all(np.isfinite(v))
    np.testing.assert_allclose(vonmises_logpdf(x, 0.0), -np.log(2 * np.pi), rtol=1e-15)
    for kappa in [0.0, 3.0, 100.0, 1e6]:
        np.testing.assert_allclose(
            vonmises_logpdf(x + 2 * np.pi, kappa, 0.3),
            vonmises_logpdf(x, kappa, 0.3),
            rtol=0,
            atol=1e-9 * max(1.0, kappa),
        )


def test_vonmises_batched_equals_looped() -> None:
    # Reference: element-by-element scalar calls; exact up to 1e-14.
    rng = np.random.default_rng(3)
    x = rng.uniform(-np.pi, np.pi, (6, 3))
    kappa = np.array([0.0, 2.0, 300.0])
    loc = np.array([0.1, -3.0, 2.0])
    batched = vonmises_logpdf(x, kappa, loc)
    looped = np.array(
        [[vonmises_logpdf(x[i, j], kappa[j], loc[j]) for j in range(3)] for i in range(6)]
    )
    np.testing.assert_allclose(batched, looped, rtol=1e-14)


# ---------------------------------------------------------------------------------------------
# circular interval
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("level", [0.5, 0.9, 0.95])
def test_circular_interval_equal_weights_vs_numpy(level: float) -> None:
    # Reference: numpy.quantile of d = wrap(x - mean): exactly (1e-12) with
    # method="averaged_inverted_cdf" (our definition), and with numpy's default linear method
    # within the interpolation difference (the bracketing order statistics).
    rng = np.random.default_rng(8)
    x = wrap(rng.normal(0.4, 0.5, 401))
    mean, lo, hi = circular_interval(x, level=level)
    d = wrap(x - mean)
    ds = np.sort(d)
    for p, end in [((1 - level) / 2, lo), ((1 + level) / 2, hi)]:
        ref = np.quantile(d, p, method="averaged_inverted_cdf")
        assert abs((end - mean) - ref) < 1e-12
        k = int(np.floor(p * (len(d) - 1)))
        lin = np.quantile(d, p)
        assert abs((end - mean) - lin) <= ds[min(k + 2, len(d) - 1)] - ds[max(k - 1, 0)]
    assert lo <= mean <= hi


def test_circular_interval_integer_weights_equal_repeated_sample() -> None:
    # Reference: unweighted circular mean and numpy.quantile (averaged_inverted_cdf) of the
    # sample with each angle repeated w_i times; tolerance 1e-12. Includes zero weights and
    # totals where p·W is an integer (the midpoint rule).
    rng = np.random.default_rng(9)
    for trial in range(20):
        n = int(rng.integers(5, 60))
        x = wrap(rng.normal(-2.0, 0.8, n))
        w = rng.integers(0, 5, n)
        w[0] += 1
        if trial % 4 == 0:  # force W to a multiple of 40 so that 0.025·W is an integer
            w[0] += (-w.sum()) % 40
        rep = np.repeat(x, w)
        mean, lo, hi = circular_interval(x, w, level=0.95)
        ref_mean = stats.circmean(rep, high=np.pi, low=-np.pi)
        assert abs(wrap(mean - ref_mean)) < 1e-12
        d = wrap(rep - mean)
        q_lo = np.quantile(d, 0.025, method="averaged_inverted_cdf")
        q_hi = np.quantile(d, 0.975, method="averaged_inverted_cdf")
        assert abs(lo - (mean + min(q_lo, 0.0))) < 1e-12
        assert abs(hi - (mean + max(q_hi, 0.0))) < 1e-12
        # scaling the weights changes nothing
        m2, lo2, hi2 = circular_interval(x, w * 0.37, level=0.95)
        np.testing.assert_allclose([m2, lo2, hi2], [mean, lo, hi], atol=1e-12)


def test_circular_interval_batched_and_wraparound() -> None:
    # Reference: per-column calls (exact), and for angles around ±π the same sample shifted
    # away from the cut: the interval offsets (lo - mean, hi - mean) must agree to 1e-9.
    rng = np.random.default_rng(10)
    N, m = 500, 3
    e = rng.normal(0.0, 0.3, (N, m))
    w = rng.uniform(0.0, 1.0, N)
    X = wrap(np.pi + e)  # straddles the cut at ±π
    mean, lo, hi = circular_interval(X, w, level=0.9)
    assert mean.shape == lo.shape == hi.shape == (m,)
    for j in range(m):
        mj, loj, hij = circular_interval(X[:, j], w, level=0.9)
        np.testing.assert_allclose([mean[j], lo[j], hi[j]], [mj, loj, hij], rtol=0, atol=1e-15)
    me, loe, hie = circular_interval(e, w, level=0.9)
    np.testing.assert_allclose(np.abs(wrap(mean - (me + np.pi))), 0.0, atol=1e-12)
    np.testing.assert_allclose(lo - mean, loe - me, atol=1e-9)
    np.testing.assert_allclose(hi - mean, hie - me, atol=1e-9)
    assert np.all(lo <= mean) and np.all(mean <= hi)
    assert np.all(hi - lo < 1.5)  # one tight interval, not one that goes the long way round
    # the invariant lo <= mean <= hi on arbitrary (also uniform) samples
    for _ in range(20):
        x = rng.uniform(-np.pi, np.pi, (30, 2))
        mu, a, b = circular_interval(x, rng.uniform(0, 1, 30), level=0.8)
        assert np.all(a <= mu) and np.all(mu <= b)


# ---------------------------------------------------------------------------------------------
# Gaussian
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dim", [1, 3, 6])
def test_gaussian_logpdf_matches_scipy(dim: int) -> None:
    # Reference: scipy.stats.multivariate_normal.logpdf; tolerance 1e-10 relative.
    rng = np.random.default_rng(dim)
    A = rng.standard_normal((dim, dim))
    cov = A @ A.T + 0.1 * np.eye(dim)
    mean = rng.standard_normal(dim)
    x = rng.standard_normal((7, 5, dim)) * 2
    ref = stats.multivariate_normal(mean, cov).logpdf(x.reshape(-1, dim)).reshape(7, 5)
    np.testing.assert_allclose(gaussian_logpdf(x, mean, cov), ref, rtol=1e-10)


# ---------------------------------------------------------------------------------------------
# Bingham normaliser
# ---------------------------------------------------------------------------------------------


def log_c_series(lam: np.ndarray, K: int = 170) -> float:
    # C(lam) = 2π² E_uniform[exp(Σ lam_i y_i²)] and E[Π y_i^{2α_i}] = Π (1/2)_{α_i} / (2)_{|α|}
    # on S³, so C = 2π² Σ_α Π_i lam_i^{α_i} (1/2)_{α_i}/α_i! / (2)_{|α|} (the confluent
    # hypergeometric 1F1(1/2; 2; Λ)). Shifting lam by -min makes every term >= 0 (no
    # cancellation); the zero exponent drops out, leaving a 3-index sum taken in log space.
    mn = float(np.min(lam))
    lp = np.sort(lam - mn)[1:]
    k = np.arange(K)

    def log_c1(a: float) -> np.ndarray:
        with np.errstate(divide="ignore"):
            base = np.where(k == 0, 0.0, k * np.log(a)) if a > 0 else np.where(k == 0, 0, -np.inf)
        return base + gammaln(k + 0.5) - gammaln(0.5) - gammaln(k + 1)

    a, b, c = (log_c1(v) for v in lp)
    n = k[:, None, None] + k[None, :, None] + k[None, None, :]
    t = a[:, None, None] + b[None, :, None] + c[None, None, :] - gammaln(n + 2.0)
    return LOG_2PI2 + mn + float(logsumexp(t))


@functools.cache
def sphere_quadrature(n: int = 96) -> tuple[np.ndarray, np.ndarray]:
    # Tensor-product rule on S³ in hyperspherical coordinates
    # y = (cos ψ, sin ψ cos θ, sin ψ sin θ cos φ, sin ψ sin θ sin φ), dy = sin²ψ sin θ dψ dθ dφ:
    # Gauss-Legendre in ψ, θ ∈ [0, π], trapezoid (spectral for periodic) in φ ∈ [0, 2π).
    g, gw = np.polynomial.legendre.leggauss(n)
    t = 0.5 * np.pi * (g + 1)
    tw = 0.5 * np.pi * gw
    ph = np.arange(2 * n) * (np.pi / n)
    psi, th, phi = np.meshgrid(t, t, ph, indexing="ij")
    w = (tw[:, None, None] * tw[None, :, None] * (np.pi / n)) * np.sin(psi) ** 2 * np.sin(th)
    y = np.stack(
        [
            np.cos(psi),
            np.sin(psi) * np.cos(th),
            np.sin(psi) * np.sin(th) * np.cos(phi),
            np.sin(psi) * np.sin(th) * np.sin(phi),
        ],
        axis=-1,
    )
    return y.reshape(-1, 4), w.ravel()


def test_log_c_at_zero() -> None:
    # Reference: C(0) = area of S³ = 2π²; tolerance 1e-12 absolute.
    assert abs(bingham_log_normalizer(np.zeros(4)) - LOG_2PI2) < 1e-12
    assert abs(bingham_log_normalizer(np.full(4, 3.5)) - (LOG_2PI2 + 3.5)) < 1e-12


@pytest.mark.parametrize("a", [-1e-6, -0.5, -7.0, -30.0, -800.0, -1e4, -1e5])
@pytest.mark.parametrize("b", [0.0, -0.25, -3.0])
def test_log_c_two_equal_pairs_closed_form(a: float, b: float) -> None:
    # Reference (derived by hand): for lam = (a, a, b, b), Hopf coordinates
    # y = (cos φ cos s, cos φ sin s, sin φ cos t, sin φ sin t), dy = cos φ sin φ dφ ds dt, give
    # C = 4π² ∫ exp(a cos²φ + b sin²φ) cos φ sin φ dφ = 2π² ∫₀¹ e^{a(1-u) + b u} du
    #   = 2π² (e^b - e^a)/(b - a) = 2π² e^b (-expm1(a - b))/(b - a) for a < b.
    # Includes the paper's [-800, -800, 0, 0] and [-1e5, -1e5, 0, 0]; 1e-10 relative in log C.
    a = a + b  # a < b
    ref = LOG_2PI2 + b + np.log(-np.expm1(a - b)) - np.log(b - a)
    for lam in ([a, a, b, b], [a, b, a, b], [b, a, b, a]):
        got = bingham_log_normalizer(np.array(lam))
        assert abs(got - ref) <= 1e-10 * abs(ref) + 1e-13


@pytest.mark.parametrize("a", [-1e-4, -1.0, -20.0, -800.0, -1e5])
def test_log_c_one_distinct_value_closed_form(a: float) -> None:
    # Reference (derived by hand): the marginal of one coordinate t of the uniform point on S³
    # has dy = 4π sqrt(1 - t²) dt, and ∫_{-1}^{1} e^{ct²} sqrt(1 - t²) dt = (π/2) e^{c/2}
    # (I0(c/2) - I1(c/2)) (t = cos θ, then ∫₀^π e^{z cos ψ} (1, cos ψ) dψ = π (I0, I1)(z)). So
    # lam = (a, a, a, 0): C = 2π² (i0e - i1e)(|a|/2);
    # lam = (a, 0, 0, 0): C = 2π² (i0e + i1e)(|a|/2).
    # Covers the ties [-800]*3+[0] and [-1e5]*3+[0]; tolerance 1e-10 relative in log C.
    z = -a / 2
    ref3 = LOG_2PI2 + np.log(i0e(z) - i1e(z))
    ref1 = LOG_2PI2 + np.log(i0e(z) + i1e(z))
    got3 = bingham_log_normalizer(np.array([a, a, a, 0.0]))
    got1 = bingham_log_normalizer(np.array([0.0, a, 0.0, 0.0]))
    assert abs(got3 - ref3) <= 1e-10 * abs(ref3) + 1e-13
    assert abs(got1 - ref1) <= 1e-10 * abs(ref1) + 1e-13


def test_log_c_closed_form_identity_by_quad() -> None:
    # Reference: scipy.integrate.quad of the 1-D integral behind the previous test's closed
    # form, to make sure that identity (and so that test) is right; tolerance 1e-11 relative.
    for c in [-3.0, 0.7, 4.0]:
        val, _ = integrate.quad(
            lambda t, c=c: np.exp(c * t * t) * np.sqrt(1 - t * t), -1, 1, epsabs=0, epsrel=1e-13
        )
        ref = 0.5 * np.pi * np.exp(c / 2) * (iv(0, c / 2) - iv(1, c / 2))
        assert abs(val - ref) < 1e-11 * ref


GENERIC_LAM = [
    [-1.0, -2.0, -3.0, 0.0],
    [-50.0, -20.0, -5.0, 0.0],
    [-45.0, -10.0, -30.0, -2.0],
    [1.0, 3.0, -20.0, 7.0],
    [-0.3, -12.5, -12.5, -40.0],
]


@pytest.mark.parametrize("lam", GENERIC_LAM)
def test_log_c_vs_hypergeometric_series(lam: list[float]) -> None:
    # Reference: the 1F1 series of log_c_series (independent of the implementation's Hopf
    # reduction and quadrature); tolerance 1e-10 relative in log C (the series converges to
    # ~1e-14 here).
    ref = log_c_series(np.array(lam))
    got = bingham_log_normalizer(np.array(lam))
    assert abs(got - ref) <= 1e-10 * abs(ref) + 1e-12


def test_log_c_vs_sphere_quadrature() -> None:
    # Reference: direct tensor-product quadrature over S³ (sphere_quadrature, no Bessel
    # functions, no 1-D reduction), which sums to 2π² to 1e-14; tolerance 1e-9 relative.
    y, w = sphere_quadrature(96)
    assert abs(w.sum() - 2 * np.pi**2) < 1e-12
    for lam in [[-1.0, -2.0, -3.0, 0.0], [-20.0, -8.0, -0.5, -14.0], [2.0, -1.0, 5.0, 0.0]]:
        la = np.array(lam)
        ref = float(logsumexp((y * y) @ la, b=w))
        got = bingham_log_normalizer(la)
        assert abs(got - ref) <= 1e-9 * abs(ref) + 1e-12


def test_log_c_monte_carlo_uniform() -> None:
    # Reference: C = 2π² E[exp(Σ lam y²)] over 10^6 uniform points on S³ (normalised
    # Gaussians, fixed seed); tolerance 4 standard errors.
    rng = np.random.default_rng(12)
    g = rng.standard_normal((1_000_000, 4))
    y2 = (g / np.linalg.norm(g, axis=1, keepdims=True)) ** 2
    for lam in [[-2.0, -1.0, 0.5, 0.0], [1.5, -2.0, 2.0, -0.7]]:
        f = np.exp(y2 @ np.array(lam))
        est, se = f.mean(), f.std() / np.sqrt(f.size)
        got = np.exp(bingham_log_normalizer(np.array(lam)) - LOG_2PI2)
        assert abs(got - est) < 4 * se


def test_log_c_shift_and_permutation_invariance() -> None:
    # Reference: exact identities C(lam + c) = e^c C(lam) (|q| = 1) and symmetry under
    # permutations; tolerances 1e-9 relative and 1e-13 absolute.
    lam = np.array([-37.0, -0.2, -800.0, 0.0])
    base = bingham_log_normalizer(lam)
    for c in [-1e5, -7.3, 3.0, 1e3, 1e5]:
        assert abs(bingham_log_normalizer(lam + c) - c - base) <= 1e-9 * max(1.0, abs(c))
    for perm in itertools.permutations(range(4)):
        assert abs(bingham_log_normalizer(lam[list(perm)]) - base) < 1e-13


@pytest.mark.filterwarnings("ignore::scipy.integrate.IntegrationWarning")
def test_log_c_extreme_range_vs_adaptive_quad() -> None:
    # Reference: scipy.integrate.quad (adaptive, epsrel 1e-13, split at the boundary layer) of
    # the Hopf 1-D integral C = 2π² ∫₀¹ exp(v l2) i0e(v d12) i0e((1-v) d34) dv (shared
    # derivation, independent quadrature) for random sorted shifted lam over [-1e5, 0]
    # (log-uniform), ties included; tolerance 1e-10 relative in log C.
    rng = np.random.default_rng(13)
    cases = [-(10.0 ** rng.uniform(-3, 5, 4)) for _ in range(25)]
    cases += [np.array([-1e5, -1e5, -1e5, -1e5]), np.array([-1e5, -1e5 + 1, -3e4, -3e4])]
    for lam in cases:
        l1, l2, l3, l4 = np.sort(lam) - np.max(lam)
        d12, d34 = (l1 - l2) / 2, (l3 - l4) / 2

        def f(v: float, l2: float = l2, d12: float = d12, d34: float = d34) -> float:
            return float(np.exp(v * l2) * i0e(v * d12) * i0e((1 - v) * d34))

        s = max(1.0, -l1)
        edges = sorted({0.0, 1.0, *(min(0.5, k / s) for k in (1e-2, 0.1, 1.0, 10.0, 100.0))})
        total = sum(
            integrate.quad(f, a, b, epsabs=0, epsrel=1e-13, limit=400)[0]
            for a, b in itertools.pairwise(edges)
        )
        ref = LOG_2PI2 + np.max(lam) + np.log(total)
        got = bingham_log_normalizer(lam)
        assert abs(got - ref) <= 1e-10 * abs(ref) + 1e-13, lam


def test_log_c_grid_never_nan_and_batched() -> None:
    # Reference: finiteness over a grid on [-1e5, 0]^3 x {0} with ties (values repeat), the
    # monotonicity of C in every lam_i (the integrand is), and batched == looped (exact).
    vals = np.array([-1e5, -3e4, -1e3, -800.0, -50.0, -1.0, -1e-3, 0.0])
    grid = np.array(list(itertools.product(vals, vals, vals, [0.0])))
    got = bingham_log_normalizer(grid)
    assert got.shape == (len(grid),)
    assert np.all(np.isfinite(got))
    looped = np.array([bingham_log_normalizer(g) for g in grid[::37]])
    np.testing.assert_array_equal(got[::37], looped)
    # C is increasing in lam_0: along the first index, the values must not decrease
    g3 = got.reshape(len(vals), len(vals), len(vals))
    assert np.all(np.diff(g3, axis=0) >= -1e-12)
    m = bingham_moments(grid)
    assert np.all(np.isfinite(m)) and np.all(m >= 0)
    np.testing.assert_allclose(m.sum(axis=-1), 1.0, rtol=1e-12)


@pytest.mark.parametrize(
    "lam",
    [
        [-1.0, -2.0, -3.0, 0.0],
        [-50.0, -20.0, -5.0, 0.0],
        [-40.0, -40.0, -3.0, 0.0],
        [-7.0, 0.0, -7.0, -7.0],
    ],
)
def test_moments_are_gradient_of_log_c(lam: list[float]) -> None:
    # Reference: central finite differences of log C, step 1e-5 (truncation ~1e-11, rounding
    # ~1e-11); tolerance 1e-8 absolute. Moments sum to 1 (exact identity) to 1e-13.
    la = np.array(lam)
    h = 1e-5
    fd = np.array(
        [
            (bingham_log_normalizer(la + h * e) - bingham_log_normalizer(la - h * e)) / (2 * h)
            for e in np.eye(4)
        ]
    )
    m = bingham_moments(la)
    np.testing.assert_allclose(m, fd, rtol=0, atol=1e-8)
    assert abs(m.sum() - 1) < 1e-13


def test_moments_extreme_asymptotics() -> None:
    # Reference: for lam = (a, a, a, 0) with |a| large, E[y_i²] = -∂/∂a of log C / 3 from the
    # closed form C = 2π² (i0e - i1e)(|a|/2) (differentiated by complex-free central
    # differences in a, step 1e-3·|a|, relative tolerance 1e-6).
    for a in [-800.0, -1e5]:

        def logc(t: float) -> float:
            z = -t / 2
            return float(np.log(i0e(z) - i1e(z)))

        h = 1e-3 * abs(a)
        d = (logc(a + h) - logc(a - h)) / (2 * h)
        m = bingham_moments(np.array([a, a, a, 0.0]))
        np.testing.assert_allclose(m[:3], d / 3, rtol=1e-6)


# ---------------------------------------------------------------------------------------------
# Bingham density and sampler
# ---------------------------------------------------------------------------------------------


def test_bingham_logpdf_antipodal_and_normalised() -> None:
    # Reference: p(q) = p(-q) (exact, 1e-12) and ∫ p = 1 by the tensor quadrature over S³
    # (sphere_quadrature, 1e-9), for a non-trivial orthogonal M and moderate lam.
    rng = np.random.default_rng(14)
    M = random_orthogonal(rng)
    lam = np.array([-9.0, -3.0, -1.0, 2.0])
    q = rng.standard_normal((100, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    np.testing.assert_allclose(bingham_logpdf(q, M, lam), bingham_logpdf(-q, M, lam), atol=1e-12)
    y, w = sphere_quadrature(96)
    total = np.sum(w * np.exp(bingham_logpdf(y, M, lam)))
    assert abs(total - 1) < 1e-9
    # the explicit form xᵀ M diag(lam) Mᵀ x - log C for unit q
    ref = np.einsum("ni,ij,nj->n", q, M @ np.diag(lam) @ M.T, q) - bingham_log_normalizer(lam)
    np.testing.assert_allclose(bingham_logpdf(q, M, lam), ref, rtol=1e-12, atol=1e-12)


SAMPLER_CASES = [
    ("unimodal", [-800.0, -800.0, -800.0, 0.0], False),
    ("axis-symmetric (paper)", [-800.0, -800.0, 0.0, 0.0], False),
    ("moderate", [-3.0, -2.0, -1.0, 0.0], True),
    ("very concentrated", [-1e5, -1e5, -1e5, 0.0], True),
]


@pytest.mark.parametrize(("name", "lam", "rotate"), SAMPLER_CASES)
def test_bingham_sampler_scatter_matrix(name: str, lam: list[float], rotate: bool) -> None:
    # Reference: E[q qᵀ] = M diag(moments) Mᵀ with the moments from bingham_moments (checked
    # above against ∂ log C); Monte Carlo, 2e5 samples, fixed seed, every entry within 5 of its
    # own standard errors (from the sample variance of q_i q_j) plus 1e-12.
    rng = np.random.default_rng(15)
    M = random_orthogonal(rng) if rotate else np.eye(4)[:, [3, 0, 1, 2]]
    la = np.array(lam)
    n = 200_000
    q = bingham_sample(M, la, n, rng)
    assert q.shape == (n, 4)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, rtol=1e-12)
    prod = q[:, :, None] * q[:, None, :]
    S = prod.mean(axis=0)
    se = prod.std(axis=0) / np.sqrt(n)
    E = M @ np.diag(bingham_moments(la)) @ M.T
    assert np.all(np.abs(S - E) <= 5 * se + 1e-12), name


def test_bingham_sampler_reproducible_and_ties() -> None:
    # Reference: determinism of numpy's Generator (exact equality); uniform case lam = 0 gives
    # E[q qᵀ] = I/4 (Monte Carlo, 5e4 samples, 5 standard errors ≈ 0.01).
    M = random_orthogonal(np.random.default_rng(16))
    lam = np.array([-5.0, -5.0, -5.0, -5.0])
    a = bingham_sample(M, lam, (10, 3), np.random.default_rng(17))
    b = bingham_sample(M, lam, (10, 3), np.random.default_rng(17))
    assert a.shape == (10, 3, 4)
    np.testing.assert_array_equal(a, b)
    q = bingham_sample(M, lam, 50_000, np.random.default_rng(18))
    np.testing.assert_allclose(q.T @ q / len(q), np.eye(4) / 4, atol=0.01)


# ---------------------------------------------------------------------------------------------
# validation
# ---------------------------------------------------------------------------------------------


def test_validation_errors_name_the_parameter() -> None:
    # Reference: the STYLE rule (ValueError naming the parameter).
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="'kappa'"):
        vonmises_logpdf(0.0, -1.0)
    with pytest.raises(ValueError, match="'rng'"):
        bingham_sample(np.eye(4), np.zeros(4), 3, 42)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="'M'"):
        bingham_logpdf(np.array([0, 0, 0, 1.0]), np.ones((4, 4)), np.zeros(4))
    with pytest.raises(ValueError, match="'M'"):
        bingham_logpdf(np.array([0, 0, 0, 1.0]), np.eye(3), np.zeros(4))
    with pytest.raises(ValueError, match="'M'"):
        bingham_logpdf(np.array([0, 0, 0, 1.0]), np.eye(4) + 1e-6, np.zeros(4))
    with pytest.raises(ValueError, match="'lam'"):
        bingham_logpdf(np.array([0, 0, 0, 1.0]), np.eye(4), np.zeros(3))
    with pytest.raises(ValueError, match="'lam'"):
        bingham_logpdf(np.array([0, 0, 0, 1.0]), np.eye(4), np.array([0, 0, np.nan, 0]))
    with pytest.raises(ValueError, match="'lam'"):
        bingham_log_normalizer(np.zeros(5))
    with pytest.raises(ValueError, match="'q'"):
        bingham_logpdf(np.zeros(3), np.eye(4), np.zeros(4))
    with pytest.raises(ValueError, match="'size'"):
        bingham_sample(np.eye(4), np.zeros(4), -1, rng)
    with pytest.raises(ValueError, match="'weights'"):
        circular_interval(np.zeros(5), np.ones(4))
    with pytest.raises(ValueError, match="'weights'"):
        circular_interval(np.zeros(5), -np.ones(5))
    with pytest.raises(ValueError, match="'level'"):
        circular_interval(np.zeros(5), level=1.0)
    with pytest.raises(ValueError, match="'cov'"):
        gaussian_logpdf(np.zeros(2), np.zeros(2), np.array([[1.0, 2.0], [2.0, 1.0]]))
    with pytest.raises(ValueError, match="'cov'"):
        gaussian_logpdf(np.zeros(2), np.zeros(2), np.eye(3))
    with pytest.raises(ValueError, match="'mean'"):
        gaussian_logpdf(np.zeros(2), np.zeros(3), np.eye(2))
