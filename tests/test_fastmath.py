"""The compiled kernels' own exp and sin/cos (deflect_cli.fastmath) against numpy's libm."""

from __future__ import annotations

import numba
import numpy as np

from deflect_cli.fastmath import EXP_FLAGS, FLAGS, sincos
from deflect_cli.fastmath import exp as fm_exp


@numba.njit(fastmath=EXP_FLAGS)
def _exp_all(x, out):  # type: ignore[no-untyped-def]
    for i in range(x.shape[0]):  # a loop as the kernels write it (vectorised)
        out[i] = fm_exp(x[i])


@numba.njit(fastmath=FLAGS)
def _sincos_all(x, s, c):  # type: ignore[no-untyped-def]
    for i in range(x.shape[0]):
        s[i], c[i] = sincos(x[i])


def _ulps(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # distance in units of b's last place (the smallest subnormal below the normal range)
    return np.abs(a - b) / np.maximum(np.spacing(np.abs(b)), np.spacing(0.0))


def test_exp_is_within_one_ulp_of_libm_down_to_subnormal_results():
    rng = np.random.default_rng(4)
    x = np.concatenate([rng.uniform(-745.0, 709.0, 200_000), -rng.exponential(20.0, 50_000),
                        rng.uniform(-1e-8, 1e-8, 1000), np.arange(-745, 710, dtype=float),
                        [0.0, -0.0, -708.39, -708.4, -744.44, -745.13]])
    out = np.empty_like(x)
    _exp_all(x, out)
    ref = np.exp(x)
    normal = ref >= np.finfo(float).tiny
    # within 0.9 ulp of e^x, libm within 0.5: never more than one ulp apart
    assert _ulps(out, ref)[normal].max() <= 1.0
    # below the normal range the result is rounded to the subnormal grid: within one step
    assert np.abs(out - ref)[~normal].max() <= np.spacing(0.0)
    assert (out[x == 0.0] == 1.0).all()


def test_exp_at_the_edges():
    x = np.array([-746.0, -800.0, -np.inf, np.nan, 709.0])
    out = np.empty_like(x)
    _exp_all(x, out)
    assert out[0] == 0.0 and out[1] == 0.0 and out[2] == 0.0
    assert np.isnan(out[3])
    assert _ulps(out[4:], np.exp(x[4:])).max() <= 1.0


def test_sincos_against_libm_over_several_turns():
    x = np.concatenate([np.random.default_rng(5).uniform(-4 * np.pi, 4 * np.pi, 100_000),
                        np.linspace(-np.pi, np.pi, 10_001)])
    s, c = np.empty_like(x), np.empty_like(x)
    _sincos_all(x, s, c)
    assert np.abs(s - np.sin(x)).max() < 1e-14
    # largest near ±π (the half angle near ±π/2, where the cosine's Taylor polynomial is
    # furthest from its centre): 8.7e-14
    assert np.abs(c - np.cos(x)).max() < 1e-13
