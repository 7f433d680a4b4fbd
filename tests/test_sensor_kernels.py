"""The likelihood terms' compiled kernels against their reference densities in
``deflect_cli.distributions`` (the tests' oracle: closed forms in log space, checked themselves
against quadrature in test_distributions.py), on random inputs, to 1e-10."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import special_ortho_group

from deflect_cli import quat
from deflect_cli.distributions import bingham_logpdf, gaussian_logpdf, vonmises_logpdf
from deflect_cli.sensors.base import StepContext
from deflect_cli.sensors.imu import FrameOrientation
from deflect_cli.sensors.marker import FramePose
from deflect_cli.sensors.reference import ReferenceAngles

N = 513  # not a multiple of any vector width


def _unit(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _ctx(rng: np.random.Generator, m: int = 4, frames: int = 2) -> StepContext:
    theta = rng.uniform(-np.pi, np.pi, size=(m, N))
    pos = rng.normal(size=(frames, 3, N))
    q = np.stack([quat.canonical(_unit(rng, N)).T for _ in range(frames)])
    return StepContext(theta, pos, q)


@pytest.mark.parametrize("seed", range(4))
def test_reference_kernel_is_the_von_mises_product(seed):
    rng = np.random.default_rng(seed)
    ctx = _ctx(rng)
    kappa = 10.0 ** rng.uniform(-1, 5, size=4)
    u = rng.uniform(-np.pi, np.pi, size=4)
    term = ReferenceAngles(4, kappa)
    out = np.empty(N)
    term.loglik(ctx, u, out)
    want = vonmises_logpdf(u[:, None] - ctx.theta, kappa[:, None]).sum(axis=0)
    np.testing.assert_allclose(out, want, rtol=1e-10, atol=1e-10 * np.abs(want).max())


def test_reference_kernel_skips_a_missing_joint_only():
    # a joint absent from the message (NaN) leaves the other joints' terms (the kernels are
    # compiled without the fast-math flags that would delete NaN tests)
    rng = np.random.default_rng(9)
    ctx = _ctx(rng, m=3)
    kappa = np.array([20.0, 50.0, 80.0])
    u = np.array([0.1, np.nan, 0.2])
    out = np.empty(N)
    ReferenceAngles(3, kappa).loglik(ctx, u, out)
    keep = [0, 2]
    want = vonmises_logpdf(u[keep, None] - ctx.theta[keep], kappa[keep, None]).sum(axis=0)
    assert np.isfinite(out).all()
    np.testing.assert_allclose(out, want, rtol=1e-10)


@pytest.mark.parametrize("seed", range(4))
def test_position_kernel_is_the_gaussian(seed):
    rng = np.random.default_rng(10 + seed)
    ctx = _ctx(rng)
    A = rng.normal(size=(3, 3))
    cov = A @ A.T * 1e-4 + np.eye(3) * 1e-6  # a full covariance
    p_obs = rng.normal(size=3)
    term = FramePose("ee", "f", cov)
    term.bind({"f": 1})
    out = np.empty(N)
    term.loglik(ctx, np.concatenate([p_obs, [0.0, 0.0, 0.0, 1.0]]), out)
    want = gaussian_logpdf(p_obs - ctx.pos[1].T, np.zeros(3), cov)
    np.testing.assert_allclose(out, want, rtol=1e-10, atol=1e-10 * np.abs(want).max())


@pytest.mark.parametrize("seed", range(4))
def test_orientation_kernel_is_the_bingham_of_the_residual(seed):
    rng = np.random.default_rng(20 + seed)
    ctx = _ctx(rng)
    M = special_ortho_group.rvs(4, random_state=seed)
    lam = np.sort(-(10.0 ** rng.uniform(0, 4, size=4)))
    q_obs = _unit(rng, 1)[0]
    term = FrameOrientation("imu", "f", lam, M)
    term.bind({"f": 0})
    out = np.empty(N)
    term.loglik(ctx, q_obs, out)
    r = quat.mul(q_obs, quat.conj(ctx.quat[0].T))  # q_obs ⊙ Rot(F; x)⁻¹
    want = bingham_logpdf(r, M, lam)
    np.testing.assert_allclose(out, want, rtol=1e-10, atol=1e-10 * np.abs(want).max())


def _plain(ctx: StepContext, q_obs: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """The IMU term without an error state, on the same particles."""
    plain = np.empty(N)
    ref = FrameOrientation("p", "f", lam)
    ref.bind({"f": 0})
    ref.loglik(ctx, q_obs, plain)
    return plain


def test_tilt_error_state_rotates_the_residual_back():
    # an IMU term with a tilt error state: the Bingham of conj(b) ⊙ r, b the rotation by the
    # world-frame vector (β_x, β_y, 0) each particle carries (first order: b = (β/2, w))
    rng = np.random.default_rng(25)
    ctx = _ctx(rng)
    lam = np.array([-3000.0, -3000.0, 0.0, 0.0])
    q_obs = _unit(rng, 1)[0]
    term = FrameOrientation("imu", "f", lam, tilt_bias_rad=np.radians(0.1),
                            tilt_bias_time_s=2.0)
    term.bind({"f": 0})
    term.ticks_at(0.02)
    sd, rho = term.state()
    np.testing.assert_allclose(sd, np.radians(0.1))
    np.testing.assert_allclose(rho, np.exp(-0.01))
    term.bind_state(3)
    x = np.zeros((5, N))
    x[3:] = rng.normal(0.0, 0.01, size=(2, N))  # β of 0.6°: far beyond a real one
    ctx.x = x
    out = np.empty(N)
    term.loglik(ctx, q_obs, out)
    b = np.stack([x[3] / 2, x[4] / 2, np.zeros(N), np.sqrt(1 - (x[3] ** 2 + x[4] ** 2) / 4)], 1)
    r = quat.mul(quat.conj(b), quat.mul(q_obs, quat.conj(ctx.quat[0].T)))
    want = bingham_logpdf(r, np.eye(4), lam)
    np.testing.assert_allclose(out, want, rtol=1e-10, atol=1e-10 * np.abs(want).max())
    # b = 0: the plain term; and without particles yet (no state rows), b = 0 too
    x[3:] = 0.0
    term.loglik(ctx, q_obs, out)
    plain = _plain(ctx, q_obs, lam)
    np.testing.assert_allclose(out, plain, rtol=1e-12)
    ctx.x = None
    term.loglik(ctx, q_obs, out)
    np.testing.assert_allclose(out, plain, rtol=1e-12)
    assert FrameOrientation("p", "f", lam).state() is None


def test_mount_error_state_turns_the_observation_back_about_the_imus_axes():
    # an IMU term with a mount error state: the Bingham of (q_obs ⊙ conj(e)) ⊙ Rot(F; x)⁻¹,
    # e the rotation by R·ε (first order: e = (Rε/2, w)), ε about the IMU's axes each particle
    # carries, R the configured mount's rotation
    rng = np.random.default_rng(26)
    ctx = _ctx(rng)
    lam = np.array([-3000.0, -3000.0, 0.0, 0.0])
    q_obs = _unit(rng, 1)[0]
    mount = _unit(rng, 1)[0]
    term = FrameOrientation("imu", "f", lam, mount_sd_rad=np.radians([0.1, 0.2, 0.3]),
                            mount=mount, mount_time_s=100.0)
    term.bind({"f": 0})
    term.ticks_at(0.02)
    sd, rho = term.state()
    np.testing.assert_allclose(sd, np.radians([0.1, 0.2, 0.3]))
    np.testing.assert_allclose(rho, np.exp(-0.0002))
    term.bind_state(4)
    x = np.zeros((7, N))
    x[4:] = rng.normal(0.0, 0.01, size=(3, N))
    ctx.x = x
    out = np.empty(N)
    term.loglik(ctx, q_obs, out)
    v = quat.rotate(mount, x[4:].T) / 2  # R ε / 2, per particle
    e = np.concatenate([v, np.sqrt(1 - np.sum(v * v, axis=1))[:, None]], axis=1)
    r = quat.mul(quat.mul(q_obs, quat.conj(e)), quat.conj(ctx.quat[0].T))
    want = bingham_logpdf(r, np.eye(4), lam)
    np.testing.assert_allclose(out, want, rtol=1e-10, atol=1e-10 * np.abs(want).max())
    # ε = 0: the plain term
    x[4:] = 0.0
    term.loglik(ctx, q_obs, out)
    np.testing.assert_allclose(out, _plain(ctx, q_obs, lam), rtol=1e-12)
    with pytest.raises(ValueError, match="cannot be combined"):
        FrameOrientation("p", "f", lam, tilt_bias_rad=0.001, mount_sd_rad=[0.0, 0.0, 0.001])
    with pytest.raises(ValueError, match="'mount_sd'"):
        FrameOrientation("p", "f", lam, mount_sd_rad=[0.0, -1.0, 0.0])


def test_full_pose_term_is_gaussian_plus_bingham():
    rng = np.random.default_rng(30)
    ctx = _ctx(rng, frames=1)
    cov = np.diag([1e-5, 2e-5, 3e-5])
    lam = np.array([-3000.0, -2000.0, -1000.0, 0.0])
    obs = np.concatenate([rng.normal(size=3), _unit(rng, 1)[0]])
    term = FramePose("ee", "f", cov, lam)
    term.bind({"f": 0})
    assert term.position_frames == ("f",) and term.orientation_frames == ("f",)
    out = np.empty(N)
    term.loglik(ctx, obs, out)
    r = quat.mul(obs[3:], quat.conj(ctx.quat[0].T))
    want = (gaussian_logpdf(obs[:3] - ctx.pos[0].T, np.zeros(3), cov)
            + bingham_logpdf(r, np.eye(4), lam))
    np.testing.assert_allclose(out, want, rtol=1e-10, atol=1e-10 * np.abs(want).max())


def test_observations_are_normalised_alike_one_row_or_a_recording():
    # a term's loglik normalises one row, its kernel reads the recording's rows normalised in
    # bulk (kernel_observations): the same bits either way, unit within 2 ulp, NaN rows kept
    from deflect_cli.sensors.base import unit, unit_rows

    rng = np.random.default_rng(5)
    obs = rng.normal(size=(2000, 4)) * 10.0 ** rng.uniform(-3, 3, size=(2000, 1))
    obs[[3, 700]] = np.nan
    rows = unit_rows(obs)
    assert np.isnan(rows[[3, 700]]).all()
    ok = ~np.isnan(obs).any(axis=1)
    assert all(np.array_equal(unit(obs[t]), rows[t]) for t in np.flatnonzero(ok))
    np.testing.assert_allclose(np.linalg.norm(rows[ok], axis=1), 1.0, rtol=0, atol=4.5e-16)
    np.testing.assert_allclose(rows[ok], obs[ok] / np.linalg.norm(obs[ok], axis=1,
                                                                   keepdims=True),
                               rtol=0, atol=4.5e-16)
