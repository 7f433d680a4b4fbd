"""The likelihood terms' compiled kernels: von Mises on joint angles, a 3-D Gaussian on frame
positions, a Bingham density on frame orientations.

They are the filter's per-step hot path (one call per term and step over all particles), so
they are compiled loops over the ``(…, N)`` particle layout. Each one equals its reference
density in :mod:`deflect_cli.distributions` (``vonmises_logpdf``, ``gaussian_logpdf``,
``bingham_logpdf``); the tests check them against those on random inputs.
"""

from __future__ import annotations

import numba

from deflect_cli.fastmath import FLAGS, sincos


@numba.njit(cache=True, fastmath=FLAGS)
def vm_kernel(theta, u, kappa, log_norm, out):  # type: ignore[no-untyped-def]
    m, N = theta.shape
    for n in range(N):
        out[n] = 0.0
    for j in range(m):
        uj = u[j]
        if uj != uj:  # NaN: joint absent at this tick
            continue
        k = kappa[j]
        c = -log_norm[j] - k
        for n in range(N):
            out[n] += k * sincos(uj - theta[j, n])[1] + c


@numba.njit(cache=True, fastmath=FLAGS)
def gauss3_kernel(pos, f, p_obs, Linv, log_norm, out):  # type: ignore[no-untyped-def]
    N = pos.shape[2]
    for n in range(N):
        d0 = p_obs[0] - pos[f, 0, n]
        d1 = p_obs[1] - pos[f, 1, n]
        d2 = p_obs[2] - pos[f, 2, n]
        z0 = Linv[0, 0] * d0
        z1 = Linv[1, 0] * d0 + Linv[1, 1] * d1
        z2 = Linv[2, 0] * d0 + Linv[2, 1] * d1 + Linv[2, 2] * d2
        out[n] = -0.5 * (z0 * z0 + z1 * z1 + z2 * z2) - log_norm


@numba.njit(cache=True, fastmath=FLAGS)
def bingham_kernel(quat, f, q, A, log_norm, out):  # type: ignore[no-untyped-def]
    N = quat.shape[2]
    qx, qy, qz, qw = q[0], q[1], q[2], q[3]
    for n in range(N):
        # r = q_obs ⊙ conj(p)
        px, py, pz, pw = -quat[f, 0, n], -quat[f, 1, n], -quat[f, 2, n], quat[f, 3, n]
        r0 = qw * px + qx * pw + qy * pz - qz * py
        r1 = qw * py - qx * pz + qy * pw + qz * px
        r2 = qw * pz + qx * py - qy * px + qz * pw
        r3 = qw * pw - qx * px - qy * py - qz * pz
        s = (A[0, 0] * r0 * r0 + A[1, 1] * r1 * r1 + A[2, 2] * r2 * r2 + A[3, 3] * r3 * r3
             + 2.0 * (A[0, 1] * r0 * r1 + A[0, 2] * r0 * r2 + A[0, 3] * r0 * r3
                      + A[1, 2] * r1 * r2 + A[1, 3] * r1 * r3 + A[2, 3] * r2 * r3))
        out[n] = s - log_norm
