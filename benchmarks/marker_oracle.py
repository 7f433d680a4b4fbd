"""Can fusing a marker be "never worse" on every single recording? What the best estimator does.

Issue 10 asked that fusing an end-effector marker never makes a joint worse than leaving it
out. This script asks that of the best estimator there is, on a model simple enough to have one:
a linear-Gaussian model whose exact posterior mean (the minimum mean-square-error estimate) is
known in closed form, with every noise level known to it. If even that estimate makes some
joint worse on a good share of single recordings, "on each recording" is no estimator's
property, and what can be asked is "over recordings" (tests/test_accuracy.py asks that of
deflect).

The model, per robot (the recordings' postures: a simulated recording of ``accuracy.py``'s
robots, its θref at 150 postures over 30 s):

* the joints' deviations from the model δ (m,), static over the recording, N(0, σ_δ²) each;
* each IMU sees its link's tilt (the world x and y parts of its orientation, as the
  axis-symmetric Bingham does): A_k(θ_t)·δ + [R_k(θ_t)·b_k]_xy + white noise
  (``--imu-white-deg`` per tick), b_k (3,) the attitude stage's slow error, a small rotation in
  the IMU's axes, static, N(0, σ_b²) per axis (R_k the link's orientation): what no stage tells
  from a tilt (the accelerometer's bias, the gyro's bias instability);
* the marker sees the end effector's position: J(θ_t)·δ + white noise of ``mm`` per axis and
  tick (1500 ticks at 50 Hz);
* without the marker, joints no IMU resolves are held at the model (δ = 0), as deflect holds
  them; with it, the joints the IMUs or the marker resolve are estimated.

The estimate is the exact posterior mean given all of it. Per realisation (one "recording") the
error of each joint with and without the marker is compared by the test's margin (worse: more
than 10 % and 0.03° above the error without it). Printed: each joint's RMS error over
realisations with / without the marker (the expected error: with is never larger, as the
theory says), the share of single recordings on which some joint is worse, and the share of
groups of five recordings on which some joint's RMS over the five is worse (the test's check).

    .venv/bin/python benchmarks/marker_oracle.py [--robots arm4,ur5,panda] [--n 20000]
"""

from __future__ import annotations

import argparse

import numpy as np
from accuracy import config_tree

DEG = np.pi / 180.0


def geometry(name: str, duration: float = 30.0, postures: int = 150) -> dict[str, np.ndarray]:
    """Per posture of a simulated recording: each IMU's tilt Jacobian (2, m) and the end
    effector's position Jacobian (3, m), by central differences of Pinocchio's FK."""
    from deflect_cli import pipeline
    from deflect_cli.config import build_config
    from deflect_cli.pipeline.simulate import simulate
    from deflect_cli.quat import conj, mul
    from deflect_cli.quat import to_matrix as quat_matrix

    tree = config_tree(name, 3.0, duration)
    config = build_config(tree)
    robot = pipeline.load_robot(config)
    sim = simulate(config, seed=1)
    cols = [sim.reference.names.index(j) for j in robot.joints]
    ref = sim.reference.position[:, cols]
    ref = ref[np.linspace(0, len(ref) - 1, postures).astype(int)]
    frames = [i["frame"] for i in tree["imu"]] + [tree["marker"][0]["frame"]]
    fk = robot.batched_fk(frames)
    base = robot.base_rotation()
    h = 1e-6
    m = len(robot.joints)
    A = np.zeros((postures, len(frames) - 1, 2, m))
    J = np.zeros((postures, 3, m))
    q_imu = fk(ref)[1]
    R = np.stack([quat_matrix(mul(base, q_imu[:, k])) for k in range(len(frames) - 1)], axis=1)
    for j in range(m):
        up, dn = ref.copy(), ref.copy()
        up[:, j] += h
        dn[:, j] -= h
        (p1, q1), (p0, q0) = fk(up), fk(dn)
        J[:, :, j] = (p1[:, -1] - p0[:, -1]) / (2 * h)
        for k in range(len(frames) - 1):
            # the world-frame rotation between the two: its vector part is half the angle
            r = mul(mul(base, q1[:, k]), conj(mul(base, q0[:, k])))
            A[:, k, :, j] = 2.0 * r[:, :2] * np.sign(r[:, 3:4]) / (2 * h)
    return {"A": A, "J": J, "R": R[:, :, :2, :]}


def study(geo: dict[str, np.ndarray], sd_delta: float, sd_bias: float, marker_mm: float,
          imu_white: float, ticks: int, n: int, rng: np.random.Generator) -> dict[str, float]:
    """The exact posterior means with and without the marker over ``n`` realisations."""
    A, J, R = geo["A"], geo["J"], geo["R"]
    P, K, _, m = A.shape
    per = ticks / P  # ticks per posture: the noise variances divided by it
    # the state: δ (m), then each IMU's slow error (3 each, in its axes)
    H_imu = np.zeros((P * K * 2, m + 3 * K))
    for t in range(P):
        for k in range(K):
            rows = slice((t * K + k) * 2, (t * K + k) * 2 + 2)
            H_imu[rows, :m] = A[t, k]
            H_imu[rows, m + 3 * k: m + 3 * k + 3] = R[t, k]
    H_m = np.zeros((P * 3, m + 3 * K))
    H_m[:, :m] = J.reshape(P * 3, m)
    F_imu = H_imu.T @ H_imu / (imu_white ** 2 / per)
    F_m = H_m.T @ H_m / ((marker_mm * 1e-3) ** 2 / per)
    prior = np.r_[np.full(m, sd_delta ** 2), np.full(3 * K, sd_bias ** 2)]

    def resolved(F: np.ndarray) -> np.ndarray:
        d = np.diag(F)[:m]
        return np.r_[d > 1e-9 * d.max(), np.ones(3 * K, dtype=bool)]

    use_wo, use_w = resolved(F_imu), resolved(F_imu + F_m)
    z = rng.standard_normal((n, m + 3 * K)) * np.sqrt(prior)
    # the sufficient statistics Hᵀ R⁻¹ y = F z + u, u ~ N(0, F): the same IMU noise in both runs
    u_imu = rng.standard_normal((n, m + 3 * K)) @ _sqrt(F_imu).T
    u_m = rng.standard_normal((n, m + 3 * K)) @ _sqrt(F_m).T

    def posterior_mean(F: np.ndarray, s: np.ndarray, use: np.ndarray) -> np.ndarray:
        est = np.zeros_like(s)
        Fu = F[np.ix_(use, use)] + np.diag(1.0 / prior[use])
        est[:, use] = np.linalg.solve(Fu, s[:, use].T).T
        return est

    wo = posterior_mean(F_imu, z @ F_imu.T + u_imu, use_wo)
    w = posterior_mean(F_imu + F_m, z @ (F_imu + F_m).T + u_imu + u_m, use_w)
    e_wo = np.abs(wo - z)[:, :m] / DEG
    e_w = np.abs(w - z)[:, :m] / DEG
    worse = e_w > np.maximum(1.1 * e_wo, e_wo + 0.03)
    g = n // 5
    rms_wo = np.sqrt((e_wo[: 5 * g] ** 2).reshape(g, 5, m).mean(axis=1))
    rms_w = np.sqrt((e_w[: 5 * g] ** 2).reshape(g, 5, m).mean(axis=1))
    pooled_worse = rms_w > np.maximum(1.1 * rms_wo, rms_wo + 0.03)
    return {"rms_without": np.sqrt((e_wo ** 2).mean(axis=0)),
            "rms_with": np.sqrt((e_w ** 2).mean(axis=0)),
            "single": float(worse.any(axis=1).mean()),
            "five": float(pooled_worse.any(axis=1).mean())}


def _sqrt(F: np.ndarray) -> np.ndarray:
    vals, vecs = np.linalg.eigh(F)
    return np.asarray(vecs * np.sqrt(np.clip(vals, 0.0, None)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--robots", default="arm4,ur5,panda")
    ap.add_argument("--n", type=int, default=20000, help="realisations (recordings) per case")
    ap.add_argument("--delta-deg", type=float, default=0.15, help="σ_δ")
    ap.add_argument("--bias-deg", default="0.03,0.08,0.15", help="σ_b values")
    ap.add_argument("--imu-white-deg", type=float, default=0.05)
    ap.add_argument("--marker-mm", default="3,10")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    print(f"σ_δ {args.delta_deg}°, IMU white {args.imu_white_deg}° a tick, 1500 ticks; "
          f"{args.n} recordings per case")
    for name in args.robots.split(","):
        geo = geometry(name)
        for sb in map(float, args.bias_deg.split(",")):
            for mm in map(float, args.marker_mm.split(",")):
                r = study(geo, args.delta_deg * DEG, sb * DEG, mm, args.imu_white_deg * DEG,
                          1500, args.n, rng)
                print(f"{name:5s} σ_b {sb:.2f}° {mm:4.1f} mm: RMS without "
                      f"{np.round(r['rms_without'], 3)} with {np.round(r['rms_with'], 3)}; "
                      f"a joint worse on {100 * r['single']:.0f} % of single recordings, "
                      f"over five on {100 * r['five']:.1f} %")


if __name__ == "__main__":
    main()
