"""The von Mises system-noise sampler against independent references.

References: E[cos X] = I1(κ)/I0(κ) (scipy.special.i1e/i0e); the plain variance and the tail
probabilities P(|X| > a) by scipy.integrate.quad of the density e^{κ(cos x − 1)}, normalised by
its exact integral 2π i0e(κ); the CDF of scipy.stats.vonmises (KS test); numpy's own
``Generator.vonmises`` (two-sample KS test); deflect_cli.angles.wrap (wrapping).

σ here is the circular standard deviation √(−2 ln(I1(κ)/I0(κ))), ≈ 1/√κ for large κ. Where
4σ ≥ π (κ ≤ 1) the exact σ-tails are 0; the tails are then also tested at the probabilities
that 4σ and 5σ have for a Gaussian, 2Φ(−4) and 2Φ(−5), for every κ.

The sampler's tail mass beyond a is computed exactly, not by Monte Carlo: each draw is a
function of one 32-bit word whose 31 magnitude bits are equiprobable, and the magnitude falls as
the word grows (checked below), so P(|V| > a) = (number of words whose draw exceeds a) / 2^31,
found by bisection. Monte-Carlo checks of ``add_to`` itself back it up.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import integrate, optimize, special, stats

from deflect_cli.angles import wrap
from deflect_cli.noise import VonMisesNoise, _TailFunction

KAPPAS = [0.0, 0.1, 1.0, 10.0, 100.0, 1e3, 1e4, 1e5, 1e6]
P_GAUSS = {4: 2.0 * stats.norm.sf(4.0), 5: 2.0 * stats.norm.sf(5.0)}  # 6.3e-5, 5.7e-7
TAIL_RTOL = 0.20  # the requirement: tail probabilities within 20 %
VAR_RTOL = 0.005  # variances within 0.5 %


def _circ_sigma(kappa: float) -> float:
    R = special.i1e(kappa) / special.i0e(kappa) if kappa > 0 else 0.0
    return float(np.sqrt(-2.0 * np.log(R))) if R > 0 else np.inf


def _upper(kappa: float, a: float) -> float:
    """Where to stop integrating from a: the density is below e^-1800 of its value at a
    beyond a + 60/√κ for κ ≥ 1, and quad needs a finite, not much too wide, interval."""
    return float(np.pi) if kappa <= 1.0 else min(np.pi, a + 60.0 / np.sqrt(kappa))


def _exact_tail(kappa: float, a: float) -> float:
    """P(|X| > a), X ~ VM(κ, 0), by quad; relative accuracy, not absolute (epsabs = 0)."""
    if a >= np.pi:
        return 0.0
    val, _ = integrate.quad(lambda y: np.exp(kappa * (np.cos(y) - 1.0)), a, _upper(kappa, a),
                            epsabs=0.0, epsrel=1e-11, limit=500)
    return val / (np.pi * special.i0e(kappa))


def _exact_var(kappa: float) -> float:
    """E[X²] (the mean is 0) by quad."""
    val, _ = integrate.quad(lambda y: y * y * np.exp(kappa * (np.cos(y) - 1.0)), 0.0,
                            _upper(kappa, 0.0), epsabs=0.0, epsrel=1e-11, limit=500)
    return val / (np.pi * special.i0e(kappa))


def _exact_quantile(kappa: float, p: float) -> float:
    """The a with P(|X| > a) = p, by brentq on the quad tail."""
    return float(optimize.brentq(lambda a: _exact_tail(kappa, a) - p, 0.0, np.pi, xtol=1e-15,
                                 rtol=1e-13))


def _sampler_tail(noise: VonMisesNoise, a: float) -> float:
    """The sampler's exact P(|V| > a): bisection for the first magnitude word whose draw is
    at most a (magnitude words 0..2^31 − 1 with the sign bit clear give v ≥ 0)."""
    lo, hi = -1, 1 << 31  # invariant: v(lo) > a >= v(hi), with virtual end points
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if noise.from_words(np.array([[mid]], dtype=np.uint32))[0, 0] > a:
            lo = mid
        else:
            hi = mid
    return hi / 2.0**31


def _draws(kappa: float, n: int, seed: int, chunk: int = 1 << 22):
    """add_to on zeros, in chunks of (4, chunk / 4): the draws themselves (|v| < π, so wrap
    leaves them unchanged)."""
    noise = VonMisesNoise(kappa)
    rng = np.random.default_rng(seed)
    done = 0
    while done < n:
        k = min(chunk, n - done)
        x = np.zeros((4, k // 4))
        noise.add_to(x, rng)
        done += x.size
        yield x.ravel()


# ---------------------------------------------------------------- the tables themselves


@pytest.mark.parametrize("kappa", KAPPAS)
def test_tail_function_matches_quadrature(kappa):
    # the table builder's q(x) = P(|X| > x) against quad at points from the body to ~9σ
    tf = _TailFunction(kappa)
    assert tf.Z == pytest.approx(np.pi * special.i0e(kappa), rel=1e-13)
    s = min(np.pi / 9.5, 1.0 / np.sqrt(kappa)) if kappa > 0 else 0.3
    for z in [0.0, 0.3, 1.0, 2.0, 4.0, 5.0, 6.3, 9.0]:
        a = z * s
        assert tf(np.array([a]))[0] == pytest.approx(_exact_tail(kappa, a), rel=1e-9)


@pytest.mark.parametrize("kappa", [0.0, 1.0, 1e3, 1e6])
def test_draw_magnitude_falls_with_the_word(kappa):
    # what _sampler_tail relies on: every word of the tail cells (q < 2^-8) and every 1024th
    # word of the body, in order, gives a non-increasing magnitude; and the sign bit negates
    noise = VonMisesNoise(kappa)
    w = np.concatenate([np.arange(16 << 19), np.arange(16 << 19, 1 << 31, 1024),
                        [(1 << 31) - 1]]).astype(np.uint32)
    v = noise.from_words(w[None, :])[0]
    assert np.all(v >= 0.0) and np.all(v < np.pi)
    assert np.all(np.diff(v) <= 0.0)
    neg = noise.from_words((w[::997] | np.uint32(1 << 31))[None, :])[0]
    np.testing.assert_array_equal(neg, -v[::997])


# ---------------------------------------------------------------- tails


@pytest.mark.parametrize("kappa", KAPPAS)
@pytest.mark.parametrize("z", [4, 5])
def test_sigma_tails_exact_mass(kappa, z):
    noise = VonMisesNoise(kappa)
    a = z * _circ_sigma(kappa)
    exact = _exact_tail(kappa, a)
    got = _sampler_tail(noise, a)
    if exact == 0.0:  # a ≥ π: nothing lies beyond
        assert got == 0.0
    else:
        assert got == pytest.approx(exact, rel=TAIL_RTOL)


@pytest.mark.parametrize("kappa", KAPPAS)
@pytest.mark.parametrize("z", [4, 5])
def test_gaussian_level_tails_exact_mass(kappa, z):
    # the point where the exact tail is 2Φ(−z): meaningful for κ ≤ 1 too, where zσ ≥ π
    p = P_GAUSS[z]
    a = _exact_quantile(kappa, p)
    assert _sampler_tail(VonMisesNoise(kappa), a) == pytest.approx(p, rel=TAIL_RTOL)


@pytest.mark.parametrize("kappa", KAPPAS)
def test_moments_monte_carlo(kappa):
    # add_to itself, 4e6 draws: relative standard errors of both variances ≤ 0.07 %, 7 SE
    # inside the 0.5 % tolerance
    n = 4_000_000
    s_cos = s_x2 = 0.0
    for v in _draws(kappa, n, seed=10 + KAPPAS.index(kappa)):
        s_cos += float(np.sum(np.cos(v)))
        s_x2 += float(np.dot(v, v))
    R = special.i1e(kappa) / special.i0e(kappa)
    assert 1.0 - s_cos / n == pytest.approx(1.0 - R, rel=VAR_RTOL)
    assert s_x2 / n == pytest.approx(_exact_var(kappa), rel=VAR_RTOL)


@pytest.mark.parametrize("kappa", [k for k in KAPPAS if 4 * _circ_sigma(k) < np.pi])
def test_4sigma_tail_monte_carlo(kappa):
    # add_to itself, 1e7 draws: 630-1700 expected beyond 4σ, Poisson SE ≤ 4 %, ≥ 5 SE inside
    # the 20 % tolerance
    n = 10_000_000
    a = 4 * _circ_sigma(kappa)
    beyond = sum(int(np.count_nonzero(np.abs(v) > a))
                 for v in _draws(kappa, n, seed=20 + KAPPAS.index(kappa)))
    assert beyond / n == pytest.approx(_exact_tail(kappa, a), rel=TAIL_RTOL)


def test_5sigma_tail_monte_carlo_at_the_filter_default():
    # 1e8 draws at κ = 1000 (FilterSettings.kappa_system): ~59 expected beyond 5σ. Poisson
    # noise is ±13 %, so this checks add_to against the exact mass (tested above to 20 %) at
    # 4.5 SE; the old uniform-probability table put ~4e-4 there, 40 000 draws.
    kappa, n = 1e3, 100_000_000
    a = 5 * _circ_sigma(kappa)
    beyond = sum(int(np.count_nonzero(np.abs(v) > a)) for v in _draws(kappa, n, seed=5))
    expected = _exact_tail(kappa, a) * n
    assert abs(beyond - expected) < 4.5 * np.sqrt(expected), (beyond, expected)


# ---------------------------------------------------------------- whole distribution


@pytest.mark.parametrize("kappa", KAPPAS)
def test_ks_against_scipy_cdf(kappa):
    n = 200_000
    x = np.zeros((2, n // 2))
    VonMisesNoise(kappa).add_to(x, np.random.default_rng(int(kappa * 10) + 1))
    cdf = stats.uniform(-np.pi, 2 * np.pi).cdf if kappa == 0 else stats.vonmises(kappa).cdf
    assert stats.kstest(x.ravel(), cdf).pvalue > 1e-3


@pytest.mark.parametrize("kappa", [0.1, 10.0, 1e4])
def test_two_sample_ks_against_numpy_vonmises(kappa):
    n = 100_000
    x = np.zeros((1, n))
    VonMisesNoise(kappa).add_to(x, np.random.default_rng(3))
    ref = np.random.default_rng(4).vonmises(0.0, kappa, n)
    assert stats.ks_2samp(x[0], ref).pvalue > 1e-3


# ---------------------------------------------------------------- interface


def test_deterministic_for_a_seed_and_advances_the_generator():
    noise = VonMisesNoise(50.0)
    a, b = np.zeros((3, 1001)), np.zeros((3, 1001))  # odd size: half a raw word is unused
    ra, rb = np.random.default_rng(7), np.random.default_rng(7)
    noise.add_to(a, ra)
    noise.add_to(b, rb)
    np.testing.assert_array_equal(a, b)
    noise.add_to(a, ra)
    noise.add_to(b, rb)
    np.testing.assert_array_equal(a, b)
    c = np.zeros((3, 1001))
    noise.add_to(c, np.random.default_rng(8))
    assert not np.array_equal(c, np.zeros((3, 1001)))
    assert np.mean(a != c) > 0.99


def test_other_bit_generators():
    # MT19937's random_raw has 32 bits, so it goes through rng.integers; still VM(κ, 0)
    for bg in (np.random.MT19937(1), np.random.Philox(1), np.random.SFC64(1)):
        x = np.zeros((2, 50_000))
        VonMisesNoise(5.0).add_to(x, np.random.Generator(bg))
        assert stats.kstest(x.ravel(), stats.vonmises(5.0).cdf).pvalue > 1e-3, bg


@pytest.mark.parametrize("kappa", [0.0, 1.0, 1e3])
def test_adds_and_wraps_to_pi(kappa):
    # particles at and near ±π plus noise: x + v wrapped, as deflect_cli.angles.wrap does
    x0 = np.tile(np.array([-np.pi, -np.pi + 1e-12, -3.0, 0.0, 3.0, np.pi - 1e-12]), (2, 500))
    x = x0.copy()
    noise = VonMisesNoise(kappa)
    noise.add_to(x, np.random.default_rng(11))
    v = np.zeros_like(x0)
    noise.add_to(v, np.random.default_rng(11))
    assert np.all((x >= -np.pi) & (x < np.pi))
    np.testing.assert_allclose(wrap(x - wrap(x0 + v)), 0.0, atol=1e-12)


@pytest.mark.parametrize("shape", [(1, 1), (3, 5), (4, 2048), (7, 16384), (2, 0)])
def test_shapes(shape):
    x = np.zeros(shape)
    VonMisesNoise(1e3).add_to(x, np.random.default_rng(0))
    assert x.shape == shape
    if x.size:
        assert np.all(x != 0.0)
    # a strided (m, N) view is updated in place
    base = np.zeros((shape[0], 2 * shape[1]))
    VonMisesNoise(1e3).add_to(base[:, ::2], np.random.default_rng(0))
    np.testing.assert_array_equal(base[:, ::2], x)
    assert np.all(base[:, 1::2] == 0.0)


def test_interface():
    noise = VonMisesNoise(3)
    assert noise.kappa == 3.0 and isinstance(noise.kappa, float)
    with pytest.raises(ValueError):
        VonMisesNoise(-1.0)
    with pytest.raises(ValueError):
        VonMisesNoise(np.inf)
