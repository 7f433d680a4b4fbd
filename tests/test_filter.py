"""The particle filter against independent references: known truth (static pose), an exact grid
Bayes filter (log evidence), scipy's von Mises CDF (system noise), distributions.py's weighted
interval (summary), and the resampling schemes' unbiasedness."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
from scipy import stats

from deflect_cli import quat
from deflect_cli.distributions import bingham_sample, circular_interval, vonmises_logpdf
from deflect_cli.filter import (
    FilterSettings,
    ParticleFilter,
    VonMisesNoise,
    _summarise,
)
from deflect_cli.kinematics import RobotModel
from deflect_cli.resampling import SCHEMES, _strata, _strata_merge
from deflect_cli.sensors.base import Term
from deflect_cli.sensors.imu import FrameOrientation
from deflect_cli.sensors.marker import FramePose
from deflect_cli.sensors.reference import ReferenceAngles

TRUTH = np.radians([30.0, 60.0, 20.0, -10.0])
REF = TRUTH + np.radians([3.0, -4.0, 3.0, 2.0])
LAM = np.array([-2e4, -2e4, -2e4, 0.0])


def _static_run(arm4, state: str, seed: int, steps: int = 200, **kw):
    rng = np.random.default_rng(1000 + seed)
    q2 = arm4.frame_pose(TRUTH, "link2_imu")[1]
    q3 = arm4.frame_pose(TRUTH, "link3_imu")[1]
    pe = arm4.frame_pose(TRUTH, "grasp_point")[0]
    n2 = bingham_sample(np.eye(4), LAM, steps, rng)
    n3 = bingham_sample(np.eye(4), LAM, steps, rng)
    sigma = 0.001
    terms = [ReferenceAngles(4, 15.0), FrameOrientation("imu2", "link2_imu", LAM),
             FrameOrientation("imu3", "link3_imu", LAM),
             FramePose("ee", "grasp_point", [sigma**2] * 3)]
    settings = FilterSettings(particles=2048, state=state, seed=seed, **kw)
    pf = ParticleFilter(arm4, terms, settings)
    for t in range(steps):
        obs = [REF, quat.mul(n2[t], q2), quat.mul(n3[t], q3), pe + rng.normal(0, sigma, 3)]
        res = pf.step(REF, obs)
    return res


def test_static_pose_recovers_truth(arm4):
    # known truth: observations made from the model at TRUTH (IMUs with 0.6° Bingham noise, a
    # 1 mm end-effector marker); the reference is off by 2-4°. The wrist is seen only through
    # the end-effector position, so it is the least determined joint.
    res = _static_run(arm4, "offset", seed=0, kappa_initial=10.0, kappa_system=1e6)
    err = np.degrees(np.abs(res.mean - TRUTH))
    assert np.all(err < 0.5), err
    assert np.all((res.lo <= TRUTH) & (TRUTH <= res.hi)), (res.lo, res.hi)
    # and the naive reference is worse than the estimate on every joint
    assert np.all(err < np.degrees(np.abs(REF - TRUTH)))


def test_deterministic_for_a_seed(arm4):
    a = _static_run(arm4, "offset", seed=3, steps=20, kappa_initial=10.0, kappa_system=1e5)
    b = _static_run(arm4, "offset", seed=3, steps=20, kappa_initial=10.0, kappa_system=1e5)
    c = _static_run(arm4, "offset", seed=4, steps=20, kappa_initial=10.0, kappa_system=1e5)
    np.testing.assert_array_equal(a.mean, b.mean)
    assert not np.array_equal(a.mean, c.mean)


@pytest.mark.parametrize("kappa", [0.1, 5.0, 15.0, 1e3, 1e5])
def test_system_noise_is_von_mises(kappa):
    # reference: scipy.stats.vonmises CDF, Kolmogorov-Smirnov on 200k draws
    x = np.zeros((1, 200_000))
    VonMisesNoise(kappa).add_to(x, np.random.default_rng(0))
    d = stats.kstest(x[0], stats.vonmises(kappa).cdf).statistic
    assert d < 0.005
    assert np.all((x >= -np.pi) & (x < np.pi))


def test_log_evidence_matches_exact_grid_filter():
    # one joint, reference term only: an exact Bayes filter on a fine circular grid gives
    # log p(u_1:T); the particle estimate with many particles must agree. The model: x_1 ~
    # VM(κ0) around the first reference (weighed at once, tempered), then predict and weigh.
    robot = RobotModel("arm4", ["link2_pitch_joint"])
    k0, kv, kw = 2.0, 30.0, 15.0
    us = np.array([0.5, 0.55, 0.4, 0.7, 0.6])
    G = 4096
    grid = np.linspace(-np.pi, np.pi, G, endpoint=False)
    h = 2 * np.pi / G
    prior = np.exp(vonmises_logpdf(grid, k0, us[0]))
    kern = np.exp(vonmises_logpdf(grid, kv))
    logz = 0.0
    p = prior
    for t, u in enumerate(us):
        if t:  # predict: circular convolution with the system noise (FFT on the periodic grid)
            p = np.real(np.fft.ifft(np.fft.fft(p) * np.fft.fft(np.fft.ifftshift(kern)))) * h
        lik = np.exp(vonmises_logpdf(u - grid, kw))
        z = np.sum(p * lik) * h
        logz += np.log(z)
        p = p * lik / z
    pf = ParticleFilter(robot, [ReferenceAngles(1, kw)],
                        FilterSettings(particles=400_000, kappa_initial=k0, kappa_system=kv,
                                       state="absolute", seed=0))
    total = sum(pf.step(np.array([u]), [np.array([u])]).log_evidence_step for u in us)
    assert total == pytest.approx(logz, abs=0.01)


def test_summary_matches_distributions_circular_interval():
    # reference: distributions.circular_interval (sort-based), continuous random weights
    rng = np.random.default_rng(5)
    theta = np.empty((3, 3000))
    theta[0] = rng.vonmises(3.0, 4.0, 3000)        # straddles ±π
    theta[1] = rng.normal(0.2, 0.05, 3000)
    theta[2] = rng.uniform(-np.pi, np.pi, 3000)
    w = rng.random(3000)
    w /= w.sum()
    mean, lo, hi = np.empty(3), np.empty(3), np.empty(3)
    _summarise(theta, w, 0.95, mean, lo, hi)
    m_ref, lo_ref, hi_ref = circular_interval(theta.T, weights=w, level=0.95)
    np.testing.assert_allclose(mean, m_ref, atol=1e-12)
    np.testing.assert_allclose(lo, lo_ref, atol=1e-12)
    np.testing.assert_allclose(hi, hi_ref, atol=1e-12)


@pytest.mark.parametrize("name", sorted(SCHEMES))
def test_resampling_is_unbiased(name):
    rng = np.random.default_rng(6)
    N = 64
    w = rng.random(N) ** 3
    w /= w.sum()
    counts = np.zeros(N)
    R = 4000
    for _ in range(R):
        idx = SCHEMES[name](w, rng)
        assert idx.shape == (N,) and idx.min() >= 0 and idx.max() < N
        counts += np.bincount(idx, minlength=N)
    # E[count_i] = N w_i; the standard error is at most sqrt(N w_i / R)
    np.testing.assert_allclose(counts / R, N * w, atol=5 * np.sqrt(N * w.max() / R) + 1e-9)


def _weights_cases(rng, N):
    yield rng.random(N)
    yield np.exp(-rng.standard_normal(N) ** 2 * rng.uniform(0.0, 200.0))  # a few dominate
    one = np.zeros(N)
    one[rng.integers(N)] = 1.0
    yield one
    yield (rng.random(N) < 0.1) * rng.random(N) + 1e-300  # runs of (nearly) zero weight
    yield np.full(N, 1.0 / N)
    yield np.round(rng.random(N) * 4) / 4 + 0.25  # exact sums: points on stratum edges
    yield rng.random(N) ** 20


@pytest.mark.parametrize("N", [1, 2, 3, 7, 64, 257, 2048])
def test_strata_counting_gives_the_merges_ancestors(N):
    # _strata counts where the merge (its definition, _strata_merge) walks: the same ancestors
    # to the bit, normalised or not, for stratified and systematic points and points on edges
    rng = np.random.default_rng(N)
    for w in _weights_cases(rng, N):
        for scale in (1.0, 1.0 / w.sum(), 3.0):
            for U in (rng.random(N), np.full(N, rng.random()), np.zeros(N),
                      np.full(N, np.nextafter(1.0, 0.0)), np.round(rng.random(N) * 8) / 8):
                ref = np.empty(N, dtype=np.int64)
                _strata_merge(w * scale, U, ref)
                np.testing.assert_array_equal(_strata(w * scale, U), ref)
    # inputs outside the counting's assumptions go to the merge
    for w, U in ((np.array([np.nan, 1.0]), np.array([0.1, 0.5])), (np.zeros(4), rng.random(4)),
                 (np.array([-1.0, 2.0, 0.5]), rng.random(3)),
                 (np.ones(3), np.array([0.5, 1.5, -0.2])),
                 (np.array([1e308, 1e308]), np.array([0.3, 0.7]))):
        ref = np.empty(U.shape[0], dtype=np.int64)
        _strata_merge(w, U, ref)
        np.testing.assert_array_equal(_strata(w, U), ref)


class _Broken(Term):
    """A sensor whose log-likelihood is NaN for every particle (a bad model, not bad data)."""

    name = "broken"
    obs_size = 1

    def loglik(self, ctx, obs, out):
        out[:] = np.nan


def test_collapse_rule_drops_the_term_and_counts_it(arm4):
    terms = [ReferenceAngles(4, 15.0), _Broken()]
    pf = ParticleFilter(arm4, terms, FilterSettings(particles=256, seed=0))
    ref = np.zeros((30, 4))
    res = pf.run(ref, [ref, np.zeros((30, 1))])
    assert res.dropped_terms["broken"] == 30
    assert np.all(np.isfinite(res.mean)) and np.all(np.isfinite(res.log_evidence_step))


def test_missing_observation_contributes_zero(arm4):
    # a marker with NaN at a step changes nothing: same draws, same evidence as without it
    mk = lambda extra: ParticleFilter(  # noqa: E731
        arm4, [ReferenceAngles(4, 15.0), *extra], FilterSettings(particles=512, seed=9))
    a = mk([FramePose("ee", "grasp_point", [1e-4] * 3)])
    b = mk([])
    for _ in range(5):
        ra = a.step(REF, [REF, np.full(3, np.nan)])
        rb = b.step(REF, [REF])
        assert ra.log_evidence_step == pytest.approx(rb.log_evidence_step, abs=1e-12)
        np.testing.assert_allclose(ra.mean, rb.mean, atol=1e-12)


def test_offset_state_follows_the_reference(arm4):
    # with the offset state, a jump of the reference moves every particle with it
    pf = ParticleFilter(arm4, [ReferenceAngles(4, 15.0)],
                        FilterSettings(particles=1024, kappa_initial=100.0,
                                       kappa_system=1e6, state="offset", seed=1))
    r1 = pf.step(REF, [REF])
    moved = REF + 0.5
    r2 = pf.step(moved, [moved])
    np.testing.assert_allclose(r2.mean - r1.mean, 0.5, atol=0.02)


def test_memory_does_not_grow_with_steps(arm4):
    terms = [ReferenceAngles(4, 15.0), FrameOrientation("imu2", "link2_imu", LAM),
             FramePose("ee", "grasp_point", [1e-4] * 3)]
    pf = ParticleFilter(arm4, terms, FilterSettings(particles=1024, seed=0))
    obs = [REF, arm4.frame_pose(TRUTH, "link2_imu")[1], arm4.frame_pose(TRUTH, "grasp_point")[0]]
    for _ in range(50):
        pf.step(REF, obs)
    tracemalloc.start()
    for _ in range(100):
        pf.step(REF, obs)
    after_100 = tracemalloc.get_traced_memory()[0]
    for _ in range(1000):
        pf.step(REF, obs)
    after_1100 = tracemalloc.get_traced_memory()[0]
    tracemalloc.stop()
    assert after_1100 - after_100 < 64 * 1024


def test_settings_are_validated():
    with pytest.raises(ValueError, match="'particles'"):
        FilterSettings(particles=1)
    with pytest.raises(ValueError, match="'resampling'"):
        FilterSettings(resampling="bogus")
    with pytest.raises(ValueError, match="'state'"):
        FilterSettings(state="relative")


def test_a_terms_state_rows_follow_their_gauss_markov_prior(arm4):
    # an IMU with a tilt error state and no observations: its two rows keep N(0, sd²) under
    # predict, with the lag-k autocorrelation ρ^k = exp(−k·Δt/τ) of the AR(1) (no
    # resampling: the weights stay uniform, so each particle keeps its history)
    sd = np.radians(0.1)
    term = FrameOrientation("imu2", "link2_imu", LAM, tilt_bias_rad=sd, tilt_bias_time_s=0.2)
    term.ticks_at(0.02)
    pf = ParticleFilter(arm4, [ReferenceAngles(4, 15.0), term],
                        FilterSettings(particles=4096, seed=3, resample_below=0.5))
    row = term._state_row
    assert row == 4 and pf._x.shape[0] == 6  # after the 4 angles (no compliance errors here)
    pf.step(REF, [REF, None])
    start = pf._x[row:].copy()
    sds = []
    for _ in range(10):
        pf.step(REF, [REF, None])
        sds.append(pf._x[row:].std(axis=1))
    np.testing.assert_allclose(np.mean(sds, axis=0), sd, rtol=0.05)
    corr = [np.corrcoef(start[i], pf._x[row + i])[0, 1] for i in range(2)]
    np.testing.assert_allclose(corr, np.exp(-1.0), atol=0.05)  # 10 ticks of 0.02 s, τ = 0.2 s
    assert stats.kstest(pf._x[row] / sd, "norm").pvalue > 1e-3


def test_the_compliance_errors_move_forgets_old_ticks_towards_the_prior():
    # the static errors' move (filterloop.rejuvenate, then predict_block's row update e ← ρ·e
    # + c + step·z): one tick takes a cloud's weighted mean and variance to those of the
    # stabilised forgetting's target N(ē, v)^λ · N(0, s²)^(1 − λ), λ = 1 − E_GROW, the prior
    # N(0, s²), plus the walk's E_WALK² s² — checked against the target's moments by
    # quadrature on a grid (not the closed form the code uses), for the moments the move's
    # coefficients imply and for the moved particles themselves. A cloud as wide as the prior
    # goes back towards the prior's mean; a narrow one stays where it is; a collapsed cloud
    # still moves.
    from scipy import integrate

    from deflect_cli import filterloop as fl

    rng = np.random.default_rng(4)
    N, sd_prior = 400_000, np.array([1.0, 1.0, 1.0, 0.5])
    x = np.zeros((4, N))
    x[0] = 0.3 + 0.1 * rng.standard_normal(N)  # well inside the prior: its spread grows
    x[1] = 2.0 + 1.0 * rng.standard_normal(N)  # as wide as the prior, far off its mean
    x[2] = -0.2 + 1.5 * rng.standard_normal(N)  # wider than the prior
    x[3] = 0.7  # collapsed onto one value
    w = np.full(N, 1.0 / N)
    step, c, rho = np.zeros(4), np.zeros(4), np.zeros(4)
    fl.rejuvenate(x, w, 0, sd_prior, step, c, rho)
    mean, var = x.mean(axis=1), x.var(axis=1)
    lam = 1.0 - fl.E_GROW
    walk = (fl.E_WALK * sd_prior) ** 2
    for i in range(3):
        grid = np.linspace(-12.0, 12.0, 200_001)
        logp = (lam * -0.5 * (grid - mean[i]) ** 2 / var[i]
                + (1.0 - lam) * -0.5 * grid ** 2 / sd_prior[i] ** 2)
        p = np.exp(logp - logp.max())
        p /= integrate.trapezoid(p, grid)
        m_t = integrate.trapezoid(grid * p, grid)
        v_t = integrate.trapezoid((grid - m_t) ** 2 * p, grid) + walk[i]
        implied_mean = rho[i] * mean[i] + c[i]
        implied_var = rho[i] ** 2 * var[i] + (step[i] / 100.0) ** 2
        np.testing.assert_allclose([implied_mean, implied_var], [m_t, v_t], rtol=1e-7)
    moved = rho[:, None] * x + c[:, None] + (step[:, None] / 100.0) * rng.standard_normal((4, N))
    implied = rho * mean + c
    assert np.all(np.abs(moved.mean(axis=1) - implied) < 5.0 * np.sqrt(moved.var(axis=1) / N))
    np.testing.assert_allclose(moved[:3].var(axis=1), rho[:3] ** 2 * var[:3]
                               + (step[:3] / 100.0) ** 2, rtol=0.01)
    # the wide cloud goes back towards the prior's mean by about E_GROW·ē a tick, the narrow
    # one by E_GROW·(v/s²)·ē (a hundredth of that)
    np.testing.assert_allclose(mean[1] - implied[1], fl.E_GROW * mean[1], rtol=0.05)
    assert abs(mean[0] - implied[0]) < 0.02 * fl.E_GROW * mean[0]
    # each particle moves by about h of the spread (not the prior's scale)
    assert np.std(moved[0] - x[0]) < 2.0 * fl.E_H * np.sqrt(var[0])
    assert np.std(moved[3]) > 0.0 and implied[3] == pytest.approx(0.7)


@pytest.mark.parametrize("posture_deg, swing_deg, lam, kappa", [
    (60.0, 30.0, -2e4, 1e5),   # link2 loaded and swinging: its compliance error well seen
    (0.0, 3.0, -3000.0, 1e5),  # upright, the deflect default λ: weakly seen (sd 0.18 prior's)
    (0.0, 3.0, -4e5, 2e6),     # a calibrated arm's noise levels: a tight IMU and deviation
])
def test_a_compliance_errors_posterior_is_the_exact_one(arm4, posture_deg, swing_deg, lam,
                                                        kappa):
    # known answer: only link2 bends, θeff = θref + c·g(θref) with a c the model does not
    # have; an IMU on link2 with an isotropic Bingham (small-angle noise −2/λ rad² per axis);
    # the offset state's deviation white at κw = κv. The IMU's pitch residual about link2's
    # axis is then y = e·g + Δ + ε, linear and Gaussian, and the filter's model of its
    # compliance error e (the prior N(0, s²), each tick the stabilised forgetting and the walk
    # of filterloop.rejuvenate, then the tick's likelihood) has an exact posterior: a Kalman
    # recursion, here in information form. The particles' posterior mean and sd at the end
    # match it (measured at N = 2048, filter seed 0: the mean off by −0.16, +0.31 and +0.02
    # exact sd, its Monte-Carlo scatter; the sd ×0.95, ×1.03, ×1.03; without the forgetting
    # the weakly seen case's exact sd would be ×0.70 of the filter's;
    # benchmarks/static_error_posterior.py scans N and seeds).
    from deflect_cli import filterloop as fl

    T, c, s = 2000, 0.03, 0.03
    t = np.arange(T) * 0.02
    ref = np.tile(np.radians([30.0, posture_deg, 20.0, -10.0]), (T, 1))
    ref[:, 1] += np.radians(swing_deg) * np.sin(2 * np.pi * t / 20.0)
    g = arm4.gravities(ref).reshape(T, 4)
    truth = ref.copy()
    truth[:, 1] += c * g[:, 1]
    lam4 = np.array([lam, lam, lam, 0.0])
    noise = bingham_sample(np.eye(4), lam4, T, np.random.default_rng(0))
    obs = np.array([quat.mul(noise[k], arm4.frame_pose(truth[k], "link2_imu")[1])
                    for k in range(T)])
    # the exact posterior: the residual about link2's axis (world axes, by a finite
    # difference of the IMU frame), then the recursion
    y = np.empty(T)
    for k in range(T):
        q0 = arm4.frame_pose(ref[k], "link2_imu")[1]
        q1 = arm4.frame_pose(ref[k] + np.array([0.0, 1e-6, 0.0, 0.0]), "link2_imu")[1]
        axis = quat.mul(q1, quat.conj(q0))[:3]
        r = quat.mul(obs[k], quat.conj(q0))
        y[k] = 2.0 * np.sign(r[3]) * r[:3] @ (axis / np.linalg.norm(axis))
    var = 1.0 / kappa - 2.0 / lam
    forget, walk = 1.0 - fl.E_GROW, (fl.E_WALK * s) ** 2
    P, h = 1.0 / s**2, 0.0  # precision, information mean
    for k in range(T):
        if k:
            P, h = forget * P + (1.0 - forget) / s**2, forget * h
            P2 = 1.0 / (1.0 / P + walk)
            P, h = P2, h * P2 / P
        P, h = P + g[k, 1] ** 2 / var, h + g[k, 1] * y[k] / var
    mean_x, sd_x = h / P, 1.0 / np.sqrt(P)
    assert sd_x < 0.5 * s  # the data do say something about e
    pf = ParticleFilter(arm4, [ReferenceAngles(4, kappa), FrameOrientation("imu2", "link2_imu",
                                                                           lam4)],
                        FilterSettings(particles=2048, seed=0, kappa_system=kappa),
                        resolved=np.array([True, True, False, False]),
                        compliance_sd=np.array([0.0, s, 0.0, 0.0]))
    mean_f, sd_f = pf.run(ref, [ref, obs], gravity=g).compliance_error["link2_pitch_joint"]
    assert abs(mean_f - mean_x) < 0.5 * sd_x, (mean_f, mean_x, sd_x)
    assert 0.85 < sd_f / sd_x < 1.15, (sd_f, sd_x)


def test_the_play_errors_learn_a_backlash_the_model_does_not_know(arm4):
    # known truth: link2's pitch joint swings ±10° and lags its encoder by a play of b = 0.3°
    # on the side it last moved towards (θeff = θref + b·s, s from deflect_cli.play); an IMU on
    # link2 sees the truth with ~0.6° of noise per tick. The filter's play error for that
    # joint converges to b, and the joint's estimate is far better than with the per-tick
    # deviation Δ alone, which the 0.18° prior shrinks towards θref.
    from deflect_cli import play

    T, b = 600, np.radians(0.3)
    t = np.arange(T) * 0.02
    ref = np.tile(np.radians([30.0, 60.0, 20.0, -10.0]), (T, 1))
    ref[:, 1] += np.radians(10.0) * np.sin(2 * np.pi * t / 4.0)
    side, known = play.side(ref)
    truth = ref.copy()
    truth[:, 1] += b * side[:, 1]
    rng = np.random.default_rng(5)
    noise = bingham_sample(np.eye(4), LAM, T, rng)
    obs = np.array([quat.mul(noise[k], arm4.frame_pose(truth[k], "link2_imu")[1])
                    for k in range(T)])
    resolved = np.array([True, True, False, False])

    def run(play_sd):
        pf = ParticleFilter(arm4, [ReferenceAngles(4, 1e5), FrameOrientation("imu2", "link2_imu",
                                                                             LAM)],
                            FilterSettings(particles=1024, seed=0), resolved=resolved,
                            play_sd=play_sd)
        return pf.run(ref, [ref, obs], side=side)

    with_play = run(np.array([0.0, np.radians(0.5), 0.0, 0.0]))
    without = run(None)
    mean, sd = with_play.play_error["link2_pitch_joint"]
    assert abs(mean - b) < np.radians(0.05) and sd < np.radians(0.1), np.degrees([mean, sd])
    assert list(with_play.play_error) == ["link2_pitch_joint"] and not without.play_error
    late = known[:, 1] & (t > 4.0)
    rms = [np.degrees(np.sqrt(np.mean((r.mean[late, 1] - truth[late, 1]) ** 2)))
           for r in (with_play, without)]
    assert rms[0] < 0.5 * rms[1] and rms[0] < 0.1, rms


def test_a_step_given_its_side_equals_the_run(arm4):
    # the per-tick API (step with this tick's side) and a whole run (the side per tick, the
    # compiled chunks) give the same bits with play errors in the state
    from deflect_cli import play

    T = 60
    t = np.arange(T) * 0.02
    ref = np.tile(np.radians([30.0, 60.0, 20.0, -10.0]), (T, 1))
    ref[:, 1] += np.radians(10.0) * np.sin(2 * np.pi * t / 0.8)
    side, _ = play.side(ref)
    rng = np.random.default_rng(6)
    noise = bingham_sample(np.eye(4), LAM, T, rng)
    obs = np.array([quat.mul(noise[k], arm4.frame_pose(ref[k], "link2_imu")[1])
                    for k in range(T)])

    def make():
        return ParticleFilter(arm4, [ReferenceAngles(4, 1e5), FrameOrientation("imu2",
                                                                             "link2_imu", LAM)],
                              FilterSettings(particles=256, seed=1),
                              resolved=np.array([True, True, False, False]),
                              play_sd=np.radians([0.0, 0.2, 0.0, 0.0]))

    whole = make().run(ref, [ref, obs], side=side)
    pf = make()
    for k in range(T):
        r = pf.step(ref[k], [ref[k], obs[k]], side=side[k])
        np.testing.assert_array_equal(r.mean, whole.mean[k])
        np.testing.assert_array_equal([r.lo, r.hi], [whole.lo[k], whole.hi[k]])
    assert np.any(side[:, 1] != 0) and pf.play_error.keys() == {1}
