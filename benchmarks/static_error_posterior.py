"""Is the particles' posterior of a static error (a compliance error) the exact one?

A case with an exact answer: the sample arm (`arm4`), only link2's pitch joint bending,
θeff = θref + c·g(θref) with a compliance c that the filter's model does not have (so its
compliance error e must learn it), link2 swinging so that its gravity torque g changes, and
one IMU on link2 seeing its orientation with an isotropic Bingham (small-angle noise of
σ² = −2/λ rad² per axis). In the offset state at the defaults the per-tick deviation Δ is
white (κw = κv), so the IMU's pitch residual is y_t = e·g_t + Δ_t + ε_t, linear and Gaussian
to within the von Mises and Bingham's small-angle forms, and the filter's model of e — the
prior N(0, s²), each tick the stabilised forgetting N(ē, v)^λ · prior^(1 − λ) and the walk
of :func:`deflect_cli.filterloop.rejuvenate`, then the tick's likelihood — has an exact
posterior: a Kalman recursion on e. Prints, for several particle counts and filter seeds, the
filter's posterior mean and sd of e at the end against the exact ones, and how often the
filter's 95 % interval of the joint holds the truth.

    .venv/bin/python benchmarks/static_error_posterior.py [--ticks 2000] [--lam -2e4]
        [--particles 512,2048,16384] [--seeds 3] [--prior 0.03] [--kappa 1e5]
        [--compliance 0.03] [--swing-deg 30] [--posture-deg 60]
"""

from __future__ import annotations

import argparse

import numpy as np

from deflect_cli import filterloop, quat
from deflect_cli.distributions import bingham_sample
from deflect_cli.filter import FilterSettings, ParticleFilter
from deflect_cli.kinematics import RobotModel
from deflect_cli.sensors.imu import FrameOrientation
from deflect_cli.sensors.reference import ReferenceAngles

JOINTS = ("link1_yaw_joint", "link2_pitch_joint", "link3_pitch_joint", "link4_pitch_joint")


def exact(y: np.ndarray, g: np.ndarray, r: float, s: float) -> tuple[float, float]:
    """The exact posterior (mean, sd) of e after every tick: y_t = e·g_t + noise of variance
    r; the forgetting and the walk of filterloop.rejuvenate between ticks."""
    lam = 1.0 - filterloop.E_GROW
    m, v = 0.0, s * s
    for t in range(len(y)):
        if t:
            v1 = 1.0 / (lam / v + (1.0 - lam) / (s * s))
            m = lam * (m / v) * v1
            v = v1 + (filterloop.E_WALK * s) ** 2
        k = v * g[t] / (g[t] * g[t] * v + r)
        m, v = m + k * (y[t] - g[t] * m), v - k * g[t] * v
    return m, float(np.sqrt(v))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=2000)
    ap.add_argument("--lam", type=float, default=-2e4, help="the IMU's Bingham λ (each axis)")
    ap.add_argument("--kappa", type=float, default=1e5, help="κw = κv")
    ap.add_argument("--particles", default="512,2048,16384")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--prior", type=float, default=0.03, help="s, rad/(N·m)")
    ap.add_argument("--compliance", type=float, default=0.03, help="the true c, rad/(N·m)")
    ap.add_argument("--swing-deg", type=float, default=30.0,
                    help="link2's swing about its posture")
    ap.add_argument("--posture-deg", type=float, default=60.0,
                    help="link2's mean angle (near 0: upright, little torque, little data on e)")
    args = ap.parse_args()

    robot = RobotModel("arm4", JOINTS)
    T = args.ticks
    t = np.arange(T) * 0.02
    ref = np.tile(np.radians([30.0, args.posture_deg, 20.0, -10.0]), (T, 1))
    ref[:, 1] += np.radians(args.swing_deg) * np.sin(2 * np.pi * t / 20.0)
    g = robot.gravities(ref).reshape(T, 4)
    truth = ref.copy()
    truth[:, 1] += args.compliance * g[:, 1]
    lam = np.array([args.lam, args.lam, args.lam, 0.0])
    rng = np.random.default_rng(0)
    noise = bingham_sample(np.eye(4), lam, T, rng)
    obs = np.array([quat.mul(noise[k], robot.frame_pose(truth[k], "link2_imu")[1])
                    for k in range(T)])
    # the IMU's pitch residual about link2's axis, as the filter's likelihood sees it
    # (small angles): the observed rotation against the model's at θref
    y = np.empty(T)
    for k in range(T):
        q_ref = robot.frame_pose(ref[k], "link2_imu")[1]
        r = quat.mul(obs[k], quat.conj(q_ref))
        y[k] = 2.0 * r[:3] * np.sign(r[3]) @ _pitch_axis(robot, ref[k])
    r_var = 1.0 / args.kappa + (-2.0 / args.lam)
    m_x, sd_x = exact(y, g[:, 1], r_var, args.prior)
    print(f"exact: e = {m_x * 1e3:+.3f}e-3 ± {sd_x * 1e3:.3f}e-3 rad/(N·m) (true c "
          f"{args.compliance * 1e3:.1f}e-3; prior sd {args.prior * 1e3:.1f}e-3; {T} ticks, IMU "
          f"σ {np.degrees(np.sqrt(-2.0 / args.lam)):.2f}° per axis, Δ "
          f"{np.degrees(np.sqrt(1.0 / args.kappa)):.2f}°)")
    resolved = np.array([True, True, False, False])
    for n in (int(p) for p in args.particles.split(",")):
        for seed in range(args.seeds):
            pf = ParticleFilter(robot, [ReferenceAngles(4, args.kappa),
                                        FrameOrientation("imu2", "link2_imu", lam)],
                                FilterSettings(particles=n, seed=seed, kappa_system=args.kappa),
                                resolved=resolved,
                                compliance_sd=np.array([0.0, args.prior, 0.0, 0.0]))
            res = pf.run(ref, [ref, obs], gravity=g)
            m_f, sd_f = res.compliance_error["link2_pitch_joint"]
            inside = np.mod(truth[:, 1] - res.lo[:, 1], 2 * np.pi) <= res.hi[:, 1] - res.lo[:, 1]
            print(f"  N = {n:6d}, seed {seed}: e = {m_f * 1e3:+.3f}e-3 ± {sd_f * 1e3:.3f}e-3 "
                  f"(mean off by {(m_f - m_x) / sd_x:+.2f} exact sd, sd x{sd_f / sd_x:.2f}); "
                  f"link2 inside its 95 % interval on {inside.mean():.3f} of the ticks")


def _pitch_axis(robot: RobotModel, theta: np.ndarray) -> np.ndarray:
    """link2's joint axis in world axes at θ, by a finite difference of its IMU frame."""
    h = 1e-6
    d = theta.copy()
    d[1] += h
    q0 = robot.frame_pose(theta, "link2_imu")[1]
    q1 = robot.frame_pose(d, "link2_imu")[1]
    r = quat.mul(q1, quat.conj(q0))
    a = 2.0 * r[:3] * np.sign(r[3]) / h
    return np.asarray(a / np.linalg.norm(a))


if __name__ == "__main__":
    main()
