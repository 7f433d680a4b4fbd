"""The likelihood terms' compiled kernels: von Mises on joint angles, a 3-D Gaussian on frame
positions, a Bingham density on frame orientations.

They are the filter's per-step hot path (one call per term and step over all particles), so
they are compiled loops over the ``(…, N)`` particle layout. Each one equals its reference
density in :mod:`deflect_cli.distributions` (``vonmises_logpdf``, ``gaussian_logpdf``,
``bingham_logpdf``); the tests check them against those on random inputs.

Each kernel fills ``out[n0:n1]`` for the particles ``n0 .. n1 − 1``: the terms call them on all
particles (``0, N``), the filter's compiled loop (:mod:`deflect_cli.filterloop`) block by block.
The loops run over views indexed from 0 (a loop index that may be negative makes numba wrap it
at every access, and LLVM then cannot vectorise the loop); a particle's value does not depend
on the range it is computed in, as long as ranges start at multiples of the vector width (the
filter's blocks do: :data:`~deflect_cli.filterloop.BLOCK`).

The terms' packed form for the compiled loop (:class:`~deflect_cli.sensors.base.KernelSpec`)
names one of :data:`KERNELS`; :func:`term_kernel` is that dispatch.
"""

from __future__ import annotations

import numba
import numpy as np

from deflect_cli.fastmath import FLAGS, sincos_half

#: the compiled loop's likelihood kernels, by id (``KernelSpec.kernel``)
VON_MISES, GAUSSIAN3, BINGHAM, POSE, BINGHAM_TILT, BINGHAM_MOUNT = 0, 1, 2, 3, 4, 5
KERNELS = {"von_mises": VON_MISES, "gaussian3": GAUSSIAN3, "bingham": BINGHAM, "pose": POSE,
           "bingham_tilt": BINGHAM_TILT, "bingham_mount": BINGHAM_MOUNT}


@numba.njit(cache=True, fastmath=FLAGS)
def vm_kernel(theta, u, kappa, log_norm, out, n0, n1):  # type: ignore[no-untyped-def]
    """Σ_j VM(κ_j)(u_j − θ_j) over the joints with a value (NaN: absent at this tick):
    κ (cos d − 1) − log(2π i0e(κ)) as −2κ sin²(d/2) − log(2π i0e(κ)), d = u − θ, which needs
    only the sine half of :func:`~deflect_cli.fastmath.sincos_half` (its cosine polynomial is
    dropped: half the work of cos d = cos²(d/2) − sin²(d/2))."""
    m = theta.shape[0]
    o = out[n0:n1]
    for i in range(o.shape[0]):
        o[i] = 0.0
    for j in range(m):
        uj = u[j]
        if uj != uj:  # NaN: joint absent at this tick
            continue
        k2 = -2.0 * kappa[j]
        c = -log_norm[j]
        th = theta[j, n0:n1]
        for i in range(o.shape[0]):
            s = sincos_half(uj - th[i])[0]
            o[i] += k2 * (s * s) + c


@numba.njit(cache=True, fastmath=FLAGS)
def gauss3_kernel(pos, f, p_obs, Linv, log_norm, out, n0, n1):  # type: ignore[no-untyped-def]
    """N(0, Σ) on p_obs − pos[f], Σ⁻¹ = Linvᵀ Linv (Linv lower triangular)."""
    px = pos[f, 0, n0:n1]
    py = pos[f, 1, n0:n1]
    pz = pos[f, 2, n0:n1]
    o = out[n0:n1]
    for i in range(o.shape[0]):
        d0 = p_obs[0] - px[i]
        d1 = p_obs[1] - py[i]
        d2 = p_obs[2] - pz[i]
        z0 = Linv[0, 0] * d0
        z1 = Linv[1, 0] * d0 + Linv[1, 1] * d1
        z2 = Linv[2, 0] * d0 + Linv[2, 1] * d1 + Linv[2, 2] * d2
        o[i] = -0.5 * (z0 * z0 + z1 * z1 + z2 * z2) - log_norm


@numba.njit(inline="always", fastmath=FLAGS)
def _residual(qx, qy, qz, qw, ex, ey, ez, ew):  # type: ignore[no-untyped-def]
    # r = q_obs ⊙ conj(p), p = (ex, ey, ez, ew)
    px, py, pz, pw = -ex, -ey, -ez, ew
    return (qw * px + qx * pw + qy * pz - qz * py, qw * py - qx * pz + qy * pw + qz * px,
            qw * pz + qx * py - qy * px + qz * pw, qw * pw - qx * px - qy * py - qz * pz)


@numba.njit(inline="always", fastmath=FLAGS)
def _quadratic(A, r0, r1, r2, r3):  # type: ignore[no-untyped-def]
    # rᵀ A r for a symmetric A
    return (A[0, 0] * r0 * r0 + A[1, 1] * r1 * r1 + A[2, 2] * r2 * r2 + A[3, 3] * r3 * r3
            + 2.0 * (A[0, 1] * r0 * r1 + A[0, 2] * r0 * r2 + A[0, 3] * r0 * r3
                     + A[1, 2] * r1 * r2 + A[1, 3] * r1 * r3 + A[2, 3] * r2 * r3))


@numba.njit(cache=True, fastmath=FLAGS)
def bingham_kernel(quat, f, q, A, log_norm, out, n0, n1):  # type: ignore[no-untyped-def]
    """Bingham with exp(rᵀ A r) on r = q ⊙ conj(quat[f]) (xyzw)."""
    qx, qy, qz, qw = q[0], q[1], q[2], q[3]
    ex = quat[f, 0, n0:n1]
    ey = quat[f, 1, n0:n1]
    ez = quat[f, 2, n0:n1]
    ew = quat[f, 3, n0:n1]
    o = out[n0:n1]
    for i in range(o.shape[0]):
        r0, r1, r2, r3 = _residual(qx, qy, qz, qw, ex[i], ey[i], ez[i], ew[i])
        o[i] = _quadratic(A, r0, r1, r2, r3) - log_norm


@numba.njit(cache=True, fastmath=FLAGS)
def bingham_tilt_kernel(quat, f, q, A, log_norm, x, row, out, n0, n1):  # type: ignore[no-untyped-def]
    """:func:`bingham_kernel` on conj(b) ⊙ r, b the observation's tilt error carried by each
    particle: a rotation by the world-frame rotation vector (β_x, β_y, 0) (rad; rows ``row``
    and ``row + 1`` of x), b = (β_x/2, β_y/2, 0, √(1 − |β|²/4)) (first order in β, which is a
    fraction of a degree)."""
    qx, qy, qz, qw = q[0], q[1], q[2], q[3]
    ex = quat[f, 0, n0:n1]
    ey = quat[f, 1, n0:n1]
    ez = quat[f, 2, n0:n1]
    ew = quat[f, 3, n0:n1]
    bxr = x[row, n0:n1]
    byr = x[row + 1, n0:n1]
    o = out[n0:n1]
    for i in range(o.shape[0]):
        s0, s1, s2, s3 = _residual(qx, qy, qz, qw, ex[i], ey[i], ez[i], ew[i])
        # r = conj(b) ⊙ s, conj(b) = (−bx, −by, 0, bw)
        bx = 0.5 * bxr[i]
        by = 0.5 * byr[i]
        bw = np.sqrt(1.0 - bx * bx - by * by)
        r0 = bw * s0 - bx * s3 - by * s2
        r1 = bw * s1 - by * s3 + bx * s2
        r2 = bw * s2 - bx * s1 + by * s0
        r3 = bw * s3 + bx * s0 + by * s1
        o[i] = _quadratic(A, r0, r1, r2, r3) - log_norm


@numba.njit(cache=True)  # no fast-math: the same bits standalone and inlined in the loop
def bingham_mount_kernel(quat, f, q, A, log_norm, x, row, R, out, n0, n1):  # type: ignore[no-untyped-def]
    """:func:`bingham_kernel` with the IMU's mount error carried by each particle: ε, a
    rotation vector in the IMU's axes (rad; rows ``row`` .. ``row + 2`` of x), R (3, 3) the
    configured mount's rotation (IMU axes to the frame's): the observation is the frame's
    orientation times e = exp(R ε) (first order in ε), so r = (q ⊙ conj(e)) ⊙ conj(quat[f])."""
    ex = quat[f, 0, n0:n1]
    ey = quat[f, 1, n0:n1]
    ez = quat[f, 2, n0:n1]
    ew = quat[f, 3, n0:n1]
    e0r = x[row, n0:n1]
    e1r = x[row + 1, n0:n1]
    e2r = x[row + 2, n0:n1]
    o = out[n0:n1]
    qx, qy, qz, qw = q[0], q[1], q[2], q[3]
    for i in range(o.shape[0]):
        a0, a1, a2 = e0r[i], e1r[i], e2r[i]
        vx = 0.5 * (R[0, 0] * a0 + R[0, 1] * a1 + R[0, 2] * a2)
        vy = 0.5 * (R[1, 0] * a0 + R[1, 1] * a1 + R[1, 2] * a2)
        vz = 0.5 * (R[2, 0] * a0 + R[2, 1] * a1 + R[2, 2] * a2)
        vw = np.sqrt(1.0 - vx * vx - vy * vy - vz * vz)
        # t = q ⊙ conj(v)
        tx, ty, tz, tw = _residual(qx, qy, qz, qw, vx, vy, vz, vw)
        r0, r1, r2, r3 = _residual(tx, ty, tz, tw, ex[i], ey[i], ez[i], ew[i])
        o[i] = _quadratic(A, r0, r1, r2, r3) - log_norm


@numba.njit(cache=True, fastmath=FLAGS)
def _add_into(out, tmp, n0, n1):  # type: ignore[no-untyped-def]
    o = out[n0:n1]
    t = tmp[n0:n1]
    for i in range(o.shape[0]):
        o[i] += t[i]


@numba.njit(cache=True)
def term_kernel(kid, theta, pos, quat, obs, frames, kappa, vm_norm, Linv, g_norm, A, b_norm,  # type: ignore[no-untyped-def]
                x, row, out, tmp, n0, n1):
    """The log-likelihood of one packed term (``KernelSpec``) for particles ``n0 .. n1 − 1``
    into ``out``: ``obs`` its packed observation (von Mises: θref (m,); Gaussian: p (3,);
    Bingham: the unit quaternion (4,); pose: p then the unit quaternion), ``frames`` its FK
    indices (position, orientation), the rest its parameters; ``x`` the particles' state rows
    and ``row`` its own first one (Bingham with tilt error); ``tmp`` scratch (N,)."""
    if kid == VON_MISES:
        vm_kernel(theta, obs, kappa, vm_norm, out, n0, n1)
    elif kid == GAUSSIAN3:
        gauss3_kernel(pos, frames[0], obs[:3], Linv, g_norm, out, n0, n1)
    elif kid == BINGHAM:
        bingham_kernel(quat, frames[1], obs[:4], A, b_norm, out, n0, n1)
    elif kid == BINGHAM_TILT:
        bingham_tilt_kernel(quat, frames[1], obs[:4], A, b_norm, x, row, out, n0, n1)
    elif kid == BINGHAM_MOUNT:  # Linv holds the mount's rotation
        bingham_mount_kernel(quat, frames[1], obs[:4], A, b_norm, x, row, Linv, out, n0, n1)
    else:  # POSE: the Gaussian, plus the Bingham on the orientation
        gauss3_kernel(pos, frames[0], obs[:3], Linv, g_norm, out, n0, n1)
        bingham_kernel(quat, frames[1], obs[3:7], A, b_norm, tmp, n0, n1)
        _add_into(out, tmp, n0, n1)
