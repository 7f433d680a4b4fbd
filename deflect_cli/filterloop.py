"""The particle filter's compiled pieces, and its tick loop compiled as a whole.

Role: :class:`~deflect_cli.filter.ParticleFilter` keeps the state and runs a recording; this
module holds what a tick computes. :func:`run_chunk` runs a chunk of ticks in one compiled call
(predict, θeff, FK, every term, weigh with the collapse rule, the terms' posterior means,
summarise, resample) and writes the chunk's rows; Python only runs between chunks (progress,
Ctrl-C). The Python step (``ParticleFilter.step``, the reference, and the path for terms that
have no compiled kernel) calls the same pieces one by one, so both give the same bits.

Why hand-written and compiled as a whole: the per-particle loop is the hot path. The kernels
of a step at N = 2048 took ~200 µs, and a Python step around them ~300-450 µs (the Python
between the kernels: a dozen dispatches, numpy temporaries, the random draws); a chunk pays
that once per chunk of ticks instead of once per tick.

Terms (pluggable): a term that can run here describes itself as a
:class:`~deflect_cli.sensors.base.KernelSpec`, one of the built-in kernels of
:mod:`deflect_cli.sensors.kernels` (von Mises per joint, Gaussian position, Bingham
orientation, pose = Gaussian + Bingham) with its parameters; the filter packs the specs into
arrays per parameter (one row per term) and the loop dispatches on the kernel id
(:func:`deflect_cli.sensors.kernels.term_kernel`). The observations are packed once per run:
each term's :meth:`~deflect_cli.sensors.base.Term.kernel_observations` (e.g. quaternions
normalised as its ``loglik`` does) side by side in one (T, W) array, and a (T, K) table of
which terms have data at each tick. A term with no spec (a new kind's numpy term) makes the
filter run its Python step loop instead; numba's first-class functions would let kinds bring
their own compiled kernels, but a chunk calling them could not be cached.

Blocks: particle loops run over blocks of :data:`BLOCK` particles, and every sum over particles
(the weights' normaliser and ESS, the terms' posterior means, the circular means, the interval's
histogram) is a sum per block (in the order its compiled loop fixes, vectorised or not), then
over the blocks in order, in both paths: what makes the result independent of how blocks are
spread over threads. Elementwise kernels give the same
value for a particle whatever range they are called on, since the ranges start at multiples of
BLOCK (a multiple of every vector width).

Random numbers: the filter's numpy Generator (PCG64) is stepped inside the compiled loop from
its state, which is written back after each chunk: the same stream, in the same order as the
Python step draws it with numpy (the system noise's 32-bit words, the compliance errors' words,
then the resampling uniforms), each on one thread, so the draws do not depend on the thread
count. On threads, the next tick's words are drawn beside the stratified (or systematic)
ancestors, from the state past the ancestors' uniforms (:func:`advance`): the same words.

Threads (``filter.threads``): with ``parallel`` the block loops are numba ``prange`` loops
(blocks in any order on any thread; each block's FK has its own work area), the interval's
quantiles run a joint per thread and the static errors' move a row per thread, and the next
tick's words are drawn on one thread while another finds the ancestors; the serial parts are the
resampling's ancestors and the blocks' sums in order. Results are the same bits for any thread
count.

Conventions: particles (R, N) with R = m + the compliance errors (rows m..) + the terms' own
state rows (``Term.state``, after those; a Bingham term with a tilt error reads its two rows),
joint-major as in filter.py; weights normalised, log-weights with the maximum subtracted; a
tick's rows: mean, lo, hi (m,), ESS, log-evidence increment, per-term posterior-weighted mean
log-likelihood (K,).
"""

from __future__ import annotations

import sys

import numba
import numpy as np
from llvmlite import ir
from numba.core import types
from numba.core.extending import intrinsic

from deflect_cli.fastmath import EXP_FLAGS, FLAGS, sincos
from deflect_cli.fastmath import exp as fm_exp
from deflect_cli.fastmath import wrap as fm_wrap
from deflect_cli.kinematics import fk_kernel
from deflect_cli.noise import add_noise_range
from deflect_cli.resampling import (
    _cumsum,
    _inverse_cdf,
    _residual_finish,
    _residual_split,
    _strata_into,
)
from deflect_cli.sensors.kernels import term_kernel

#: particles per block (a compile-time constant; see the module docstring)
BLOCK = 2048
#: bins of the interval's histogram (filter._weighted_quantiles)
HIST_BINS = 256
#: the ESS fraction below which a tick counts as degenerate (filter.LOW_ESS)
LOW_ESS = 0.01
#: the static errors' move per tick (compliance and play errors, :func:`rejuvenate`; measured on
#: the compliance errors): the Liu–West kernel's h (each particle moves by h of the cloud's
#: spread, shrunk towards the mean so that the spread stays), the forgetting towards the prior
#: (λ = 1 − E_GROW: ~1/E_GROW ticks of memory; 0.005 measured worse), and a random walk of
#: E_WALK of the prior's sd per tick (keeps a cloud that collapsed onto one value moving, and
#: follows an error that drifts with the posture). Measured against the previous move (a walk
#: of 0.02 of the prior alone) on arm4, UR5 and Panda: docs/measurements.md, accuracy;
#: E_WALK = 0.001 left a calibrated Panda's joint4 at 0.55° RMS (0.11° before), 0.01 without the
#: growth gave back the marker's harm (arm4 link2 0.05° → 0.10° with a 3 mm marker)
E_H = 0.1
E_GROW = 0.002
E_WALK = 0.005

_LITTLE = sys.byteorder == "little"


def blocks(N: int) -> int:
    """The number of blocks of N particles."""
    return (N + BLOCK - 1) // BLOCK


# --------------------------------------------------------------------------- random numbers
#
# numpy's PCG64 (the filter's default_rng), stepped here: the 128-bit LCG state s ← s·M + inc,
# the output XSL-RR(s) (O'Neill's pcg64; numpy's random_raw and the source of its doubles,
# (x >> 11)·2⁻⁵³). The state is read from and written back to the Generator around each chunk
# (PCG64.state), so the stream is the one numpy continues, and numpy's per-call overhead
# (~8 ns a draw through the bit generator's function pointer, twice the step itself) is gone.
# The draws step two interleaved chains (states k and k + 1, each two steps at a time):
# 4.6 → 2.6 ns a 64-bit draw (draw_words at N = 2048: 19 → 11 µs).

_M_HI = np.uint64(2549297995355413924)
_M_LO = np.uint64(4865540595714422341)
_U32 = np.uint64(0xFFFFFFFF)
_S11 = np.uint64(11)
_S32 = np.uint64(32)
_S58 = np.uint64(58)
_S63 = np.uint64(63)
_S64 = np.uint64(64)
_ONE = np.uint64(1)
_ZERO = np.uint64(0)


@intrinsic
def _mulhi(typingctx, a, b):  # type: ignore[no-untyped-def]
    """The high 64 bits of the 128-bit product of two uint64."""
    sig = types.uint64(types.uint64, types.uint64)

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        w = ir.IntType(128)
        p = builder.mul(builder.zext(args[0], w), builder.zext(args[1], w))
        return builder.trunc(builder.lshr(p, ir.Constant(w, 64)), ir.IntType(64))

    return sig, codegen


@numba.njit(inline="always")
def _lcg(sh, sl, mh, ml, ch, cl):  # type: ignore[no-untyped-def]
    # s·m + c mod 2^128, each as (hi, lo) uint64
    lo = sl * ml
    hi = _mulhi(sl, ml) + sh * ml + sl * mh
    lo2 = lo + cl
    return hi + ch + (_ONE if lo2 < lo else _ZERO), lo2


@numba.njit(inline="always")
def _xsl_rr(h, lo):  # type: ignore[no-untyped-def]
    # pcg64's output of the state (h, lo)
    x = h ^ lo
    r = h >> _S58
    return (x >> r) | (x << ((_S64 - r) & _S63))


@numba.njit(inline="always")
def _lanes(st):  # type: ignore[no-untyped-def]
    """The next two states s₁, s₂ after st (state hi, state lo, inc hi, inc lo), and the
    two-step map s_{k+2} = a²·s_k + (a + 1)·inc: two interleaved chains of the stream.

    Why: one state's step is a chain of dependent multiplications (~9 cycles a 64-bit draw);
    two chains a step apart keep the multiplier busy, the same outputs in the same order."""
    ih, il = st[2], st[3]
    ah, al = _lcg(st[0], st[1], _M_HI, _M_LO, ih, il)
    bh, bl = _lcg(ah, al, _M_HI, _M_LO, ih, il)
    m2h, m2l = _lcg(_M_HI, _M_LO, _M_HI, _M_LO, _ZERO, _ZERO)
    c2h, c2l = _lcg(ih, il, _M_HI, _M_LO, ih, il)
    return ah, al, bh, bl, m2h, m2l, c2h, c2l


def pcg_state(rng: np.random.Generator) -> np.ndarray | None:
    """The Generator's PCG64 state as (state hi, state lo, inc hi, inc lo) uint64, or None for
    another bit generator (the filter then runs its Python steps)."""
    bg = rng.bit_generator
    if type(bg) is not np.random.PCG64:
        return None
    st = bg.state["state"]
    mask = (1 << 64) - 1
    return np.array([st["state"] >> 64, st["state"] & mask, st["inc"] >> 64, st["inc"] & mask],
                    dtype=np.uint64)


def set_pcg_state(rng: np.random.Generator, st: np.ndarray) -> None:
    """Write a state from :func:`pcg_state` back into the Generator (its buffered 32-bit half,
    which 64-bit draws never touch, is kept)."""
    full = dict(rng.bit_generator.state)
    full["state"] = {"state": (int(st[0]) << 64) | int(st[1]),
                     "inc": (int(st[2]) << 64) | int(st[3])}
    rng.bit_generator.state = full


@numba.njit(inline="always")
def _put_words(words, i, u):  # type: ignore[no-untyped-def]
    # the 64-bit draw u as 32-bit words 2i, 2i + 1, in memory order (numpy's view)
    lo = np.uint32(u & _U32)
    hi = np.uint32(u >> _S32)
    if _LITTLE:
        words[2 * i] = lo
        words[2 * i + 1] = hi
    else:
        words[2 * i] = hi
        words[2 * i + 1] = lo


@numba.njit(cache=True)
def draw_words(st, words, n):  # type: ignore[no-untyped-def]
    """n 32-bit words into ``words`` (≥ n rounded up to even), as numpy's
    ``random_raw((n + 1) // 2).view(np.uint32)`` gives them (noise._random_words)."""
    cnt = (n + 1) // 2
    if cnt == 0:
        return
    ah, al, bh, bl, m2h, m2l, c2h, c2l = _lanes(st)
    fh, fl = ah, al
    for p in range(cnt // 2):
        _put_words(words, 2 * p, _xsl_rr(ah, al))
        _put_words(words, 2 * p + 1, _xsl_rr(bh, bl))
        fh, fl = bh, bl
        ah, al = _lcg(ah, al, m2h, m2l, c2h, c2l)
        bh, bl = _lcg(bh, bl, m2h, m2l, c2h, c2l)
    if cnt % 2:
        _put_words(words, cnt - 1, _xsl_rr(ah, al))
        fh, fl = ah, al
    st[0] = fh
    st[1] = fl


@numba.njit(cache=True)
def draw_doubles(st, out, n):  # type: ignore[no-untyped-def]
    """numpy's Generator.random(n) into out[:n]."""
    if n == 0:
        return
    ah, al, bh, bl, m2h, m2l, c2h, c2l = _lanes(st)
    fh, fl = ah, al
    for p in range(n // 2):
        out[2 * p] = np.float64(_xsl_rr(ah, al) >> _S11) * (1.0 / 9007199254740992.0)
        out[2 * p + 1] = np.float64(_xsl_rr(bh, bl) >> _S11) * (1.0 / 9007199254740992.0)
        fh, fl = bh, bl
        ah, al = _lcg(ah, al, m2h, m2l, c2h, c2l)
        bh, bl = _lcg(bh, bl, m2h, m2l, c2h, c2l)
    if n % 2:
        out[n - 1] = np.float64(_xsl_rr(ah, al) >> _S11) * (1.0 / 9007199254740992.0)
        fh, fl = ah, al
    st[0] = fh
    st[1] = fl


@numba.njit(cache=True)
def advance(st, k):  # type: ignore[no-untyped-def]
    """Step the PCG64 state ``st`` past k 64-bit draws without making them: s_k = a·s_0 + c,
    the map of k steps found by squaring in O(log k) (Brown, "Random number generation with
    arbitrary strides", 1994; pcg's and numpy's PCG64.advance)."""
    ah, al = _ZERO, _ONE
    ch, cl = _ZERO, _ZERO
    mh, ml = _M_HI, _M_LO
    ph, pl = st[2], st[3]
    while k > 0:
        if k & 1:
            ah, al = _lcg(ah, al, mh, ml, _ZERO, _ZERO)
            ch, cl = _lcg(ch, cl, mh, ml, ph, pl)
        ph, pl = _lcg(ph, pl, mh, ml, ph, pl)  # (m + 1)·p, then m²
        mh, ml = _lcg(mh, ml, mh, ml, _ZERO, _ZERO)
        k >>= 1
    st[0], st[1] = _lcg(st[0], st[1], ah, al, ch, cl)


# --------------------------------------------------------------------------- predict


@numba.njit(cache=True)
def predict_block(x, m, offset, rho, words, body, tail, resolved, e_z, e_words, e_body, e_tail,  # type: ignore[no-untyped-def]
                  e_step, e_rho, e_c, n0, n1):
    """Particles n0..n1−1: x ← wrap(ρ·x + v) on the m angle rows (offset: ρ per joint, else
    1), unresolved joints back to 0; the rows after them (the static errors, then the
    terms' own state rows) x ← ρ_i·x + c_i + step_i·z (the static errors' c_i and step_i
    from :func:`rejuvenate`, their ρ_i its constant a; c_i = 0 for the terms' rows)."""
    if offset:
        for j in range(m):
            r = rho[j]
            xr = x[j, n0:n1]
            for i in range(xr.shape[0]):
                xr[i] *= r
    add_noise_range(x, words, body, tail, n0, n1)
    for j in range(m):
        if not resolved[j]:
            xr = x[j, n0:n1]
            for i in range(xr.shape[0]):
                xr[i] = 0.0
    E = e_step.shape[0]
    if E:
        # N(0, 1) from the von Mises table of κ = 1e4 scaled by 100 (filter.predict)
        for i in range(E):
            zr = e_z[i, n0:n1]
            for k in range(zr.shape[0]):
                zr[k] = 0.0
        add_noise_range(e_z, e_words, e_body, e_tail, n0, n1)
        for i in range(E):
            s = e_step[i]
            r = e_rho[i]
            c = e_c[i]
            xr = x[m + i, n0:n1]
            zr = e_z[i, n0:n1]
            for k in range(xr.shape[0]):
                xr[k] = (r * xr[k] + c) + s * zr[k]


@numba.njit(cache=True)
def rejuvenate(x, w, m, e_sd, e_step, e_c, e_rho):  # type: ignore[no-untyped-def]
    """This tick's move of the static errors (the compliance errors, then the play errors: rows
    m..m + len(e_sd) − 1 of x, weights w), into their ρ, c and step of :func:`predict_block`
    (e ← ρ·e + c + step·z): the Liu–West kernel (Liu & West 2001) after a stabilised forgetting
    (Kulhavý & Zarrop 1993).

    Liu–West: e ← a·e + (1 − a)·ē + h·√v·z with a = √(1 − h²), ē and v the cloud's weighted
    mean and variance, so the particles of a static parameter keep distinct values under
    resampling while the cloud keeps its mean and spread. Forgetting: the cloud's Gaussian
    approximation N(ē, v) is replaced by N(ē, v)^λ · prior^(1 − λ), λ = 1 − E_GROW, the prior
    N(0, s²): precision λ/v + (1 − λ)/s², mean λ·(ē/v)/precision. Its variance grows by about
    v·E_GROW·(1 − v/s²) a tick (old ticks forgotten over ~1/E_GROW ticks, fading as v nears
    the prior's), and its mean goes back towards the prior's by about E_GROW·v/s² a tick: a
    well-determined error (v ≪ s²) stays where the data put it, one the data hardly see (v near
    s²) keeps the prior instead of drifting with whatever the last ticks said (forgetting the
    old ticks and not the prior: with the variance growth alone, a 10 mm marker's noise walked
    arm4's compliance error of the wrist, which it barely sees, to 1.5 prior sd's, the wrong
    sign). Then a random walk of E_WALK of the prior's sd keeps a collapsed cloud moving.

    Why not a jitter of a fixed fraction of the prior: the prior is wide (a bend of
    ``prior_bend_deg`` at the largest torque) and the data pin a compliance error far below it,
    so such a jitter was a random walk of the error at the prior's scale, which a precise
    marker then pushed about tick by tick (arm4, 3 mm marker: link2 0.06° → 0.11° RMS)."""
    for i in range(e_sd.shape[0]):
        rejuvenate_row(x, w, m, i, e_sd, e_step, e_c, e_rho)


@numba.njit(cache=True)
def rejuvenate_row(x, w, m, i, e_sd, e_step, e_c, e_rho):  # type: ignore[no-untyped-def]
    """:func:`rejuvenate` of static error i alone (rows are independent: the compiled loop
    runs them on its threads; each row's sums in order, so the same bits)."""
    a = np.sqrt(1.0 - E_H * E_H)
    N = w.shape[0]
    xr = x[m + i]
    mu = 0.0
    for n in range(N):
        mu += w[n] * xr[n]
    v = 0.0
    for n in range(N):
        d = xr[n] - mu
        v += w[n] * d * d
    s2 = e_sd[i] * e_sd[i]
    k = 1.0  # the forgetting's scale of the cloud about its mean
    centre = mu
    if v > 0.0:
        lam = 1.0 - E_GROW
        v1 = 1.0 / (lam / v + (1.0 - lam) / s2)
        centre = lam * (mu / v) * v1
        k = np.sqrt(v1 / v)
    # e ← k·(a·e + (1 − a)·ē − ē + h√v z) + centre, plus the walk
    e_rho[i] = k * a
    e_c[i] = centre - k * a * mu
    # the draws are N(0, 0.01²) (filter.predict): steps scaled by 100
    e_step[i] = 100.0 * np.sqrt(k * k * E_H * E_H * v + E_WALK * E_WALK * s2)


@numba.njit(cache=True, fastmath=FLAGS)
def _shift_wrap(x, ref, out, n0, n1):  # type: ignore[no-untyped-def]
    m = out.shape[0]
    for j in range(m):
        r = ref[j]
        xr = x[j, n0:n1]
        o = out[j, n0:n1]
        for i in range(o.shape[0]):
            o[i] = fm_wrap(xr[i] + r)


@numba.njit(cache=True, fastmath=FLAGS)
def _shift_wrap_e(x, e_joint, ref, g, out, n0, n1):  # type: ignore[no-untyped-def]
    """θ = wrap(Δ + μ + Σ e·g): rows 0..m−1 of x are Δ, row m + i a static error e of joint
    e_joint[i] (a compliance error, then the play errors) and g[i] its regressor at this tick
    (the joint's gravity torque, or the side of its play)."""
    m = out.shape[0]
    for j in range(m):
        r = ref[j]
        xr = x[j, n0:n1]
        o = out[j, n0:n1]
        for i in range(o.shape[0]):
            o[i] = xr[i] + r
    for k in range(e_joint.shape[0]):
        j = e_joint[k]
        gj = g[k]
        er = x[m + k, n0:n1]
        o = out[j, n0:n1]
        for i in range(o.shape[0]):
            o[i] += gj * er[i]
    for j in range(m):
        o = out[j, n0:n1]
        for i in range(o.shape[0]):
            o[i] = fm_wrap(o[i])


@numba.njit(cache=True)
def theta_block(x, offset, e_joint, ref, g, theta, n0, n1):  # type: ignore[no-untyped-def]
    """θeff of particles n0..n1−1: the offset state adds μ (and the static errors' e·g), the
    absolute copies."""
    if e_joint.shape[0]:
        _shift_wrap_e(x, e_joint, ref, g, theta, n0, n1)
    elif offset:
        _shift_wrap(x, ref, theta, n0, n1)
    else:
        for j in range(theta.shape[0]):
            xr = x[j, n0:n1]
            o = theta[j, n0:n1]
            for i in range(o.shape[0]):
                o[i] = xr[i]


# --------------------------------------------------------------------------- weigh


@numba.njit(cache=True, fastmath=FLAGS)
def _scan_add(row, t):  # type: ignore[no-untyped-def]
    # NaN → −inf in row, t += row; whether row has a finite value (branch-free: vectorises)
    nfin = 0
    for i in range(row.shape[0]):
        v = row[i]
        v = v if v == v else -np.inf
        row[i] = v
        t[i] += v
        nfin += v > -np.inf
    return nfin > 0


@numba.njit(cache=True)
def scan_total_block(ll, check, logw, w, finite, bmax, b, n0, n1):  # type: ignore[no-untyped-def]
    """The collapse rule's scan of block b (a NaN log-likelihood is −inf; finite[b, k] says
    whether checked term k has any finite value in the block) and, in the same passes,
    :func:`total_block` over the checked terms: its result unless the rule drops one."""
    t = w[n0:n1]
    lw = logw[n0:n1]
    for i in range(t.shape[0]):
        t[i] = lw[i]
    for k in range(ll.shape[0]):
        if check[k]:
            finite[b, k] = _scan_add(ll[k, n0:n1], t)
    bmax[b] = _block_max(w, n0, n1)


@numba.njit(cache=True, fastmath=FLAGS)
def _sum_active(terms_ll, use, logw_prev, total, n0, n1):  # type: ignore[no-untyped-def]
    t = total[n0:n1]
    lw = logw_prev[n0:n1]
    for i in range(t.shape[0]):
        t[i] = lw[i]
    for k in range(terms_ll.shape[0]):
        if use[k]:
            r = terms_ll[k, n0:n1]
            for i in range(t.shape[0]):
                t[i] += r[i]


@numba.njit(cache=True)
def _block_max(w, n0, n1):  # type: ignore[no-untyped-def]
    mx = -np.inf
    v = w[n0:n1]
    for i in range(v.shape[0]):
        if v[i] > mx:
            mx = v[i]
    return mx


@numba.njit(cache=True)
def total_block(ll, use, logw, w, bmax, b, n0, n1):  # type: ignore[no-untyped-def]
    """w = log w_prev + Σ used terms (block b), and the block's maximum."""
    _sum_active(ll, use, logw, w, n0, n1)
    bmax[b] = _block_max(w, n0, n1)


@numba.njit(cache=True)
def keep_block(logw, w, bmax, b, n0, n1):  # type: ignore[no-untyped-def]
    """A collapsed step keeps the predictive weights (block b)."""
    src = logw[n0:n1]
    v = w[n0:n1]
    for i in range(v.shape[0]):
        v[i] = src[i]
    bmax[b] = _block_max(w, n0, n1)


@numba.njit(cache=True, fastmath=FLAGS)
def _sum(v):  # type: ignore[no-untyped-def]
    # Σ v (reassociated: vectorised, in the order this compiled loop fixes)
    tot = 0.0
    for i in range(v.shape[0]):
        tot += v[i]
    return tot


@numba.njit(cache=True, fastmath=EXP_FLAGS)
def exp_block(w, mx, btot, b, n0, n1):  # type: ignore[no-untyped-def]
    """w ← exp(w − max) in block b (fastmath.exp: vectorised, where np.exp is libm's scalar
    call); btot[b] its sum."""
    v = w[n0:n1]
    for i in range(v.shape[0]):
        v[i] = fm_exp(v[i] - mx)
    btot[b] = _sum(v)


@numba.njit(cache=True)
def normalise_block(w, inv, bss, b, n0, n1):  # type: ignore[no-untyped-def]
    """w ← w / Σw in block b; bss[b] its Σw² (in order)."""
    v = w[n0:n1]
    ss = 0.0
    for i in range(v.shape[0]):
        v[i] *= inv
        ss += v[i] * v[i]
    bss[b] = ss


@numba.njit(cache=True, fastmath=FLAGS)
def term_means_block(terms_ll, use, w, part, b, n0, n1):  # type: ignore[no-untyped-def]
    """part[b, k] = Σ_n w_n ℓ_k,n over block b for the used terms (particles of zero weight do
    not count: their ℓ may be −inf)."""
    wv = w[n0:n1]
    for k in range(terms_ll.shape[0]):
        acc = 0.0
        if use[k]:
            r = terms_ll[k, n0:n1]
            for i in range(wv.shape[0]):
                if wv[i] > 0.0:
                    acc += wv[i] * r[i]
        part[b, k] = acc


@numba.njit(cache=True, fastmath=FLAGS)
def circular_block(theta, w, part, b, n0, n1):  # type: ignore[no-untyped-def]
    """part[b, j] = (Σ w sin θ_j, Σ w cos θ_j) over block b."""
    wv = w[n0:n1]
    for j in range(theta.shape[0]):
        S = 0.0
        C = 0.0
        th = theta[j, n0:n1]
        for i in range(wv.shape[0]):
            sn, cs = sincos(th[i])
            S += wv[i] * sn
            C += wv[i] * cs
        part[b, j, 0] = S
        part[b, j, 1] = C


@numba.njit(cache=True, fastmath=FLAGS)
def circular_means(cpart, nb, mean):  # type: ignore[no-untyped-def]
    """The weighted circular mean per joint from the blocks' sums (in block order)."""
    for j in range(mean.shape[0]):
        S = cpart[0, j, 0]
        C = cpart[0, j, 1]
        for b in range(1, nb):
            S += cpart[b, j, 0]
            C += cpart[b, j, 1]
        mean[j] = np.arctan2(S, C)


@numba.njit(cache=True)
def combine(part, nb):  # type: ignore[no-untyped-def]
    """Σ over the first nb blocks of part (nb, …), in block order: part[0] itself for one."""
    out = part[0].copy()
    for b in range(1, nb):
        out += part[b]
    return out


@numba.njit(cache=True)
def _sum_blocks(v, nb):  # type: ignore[no-untyped-def]
    s = v[0]
    for b in range(1, nb):
        s += v[b]
    return s


# --------------------------------------------------------------------------- summarise


@numba.njit(cache=True)
def wrap_block(theta, mean, d, dmin, dmax, b, n0, n1):  # type: ignore[no-untyped-def]
    """d = wrap(θ − mean) per joint in block b, and its extremes (two loops: the first
    vectorises; strict IEEE arithmetic either way)."""
    for j in range(theta.shape[0]):
        mu = mean[j]
        th = theta[j, n0:n1]
        dv = d[j, n0:n1]
        for i in range(dv.shape[0]):
            dv[i] = fm_wrap(th[i] - mu)
        lo_v = np.inf
        hi_v = -np.inf
        for i in range(dv.shape[0]):
            lo_v = min(lo_v, dv[i])
            hi_v = max(hi_v, dv[i])
        dmin[b, j] = lo_v
        dmax[b, j] = hi_v


@numba.njit(cache=True)
def hist_block(d, w, lo_v, hi_v, bins, hist, b, n0, n1):  # type: ignore[no-untyped-def]
    """Histogram of d per joint in block b: each particle's bin (of HIST_BINS over [lo, hi])
    and the bins' weights."""
    wv = w[n0:n1]
    for j in range(d.shape[0]):
        h = hist[b, j]
        for i in range(h.shape[0]):
            h[i] = 0.0
        if hi_v[j] <= lo_v[j]:
            continue
        lo = lo_v[j]
        scale = HIST_BINS / (hi_v[j] - lo)
        dv = d[j, n0:n1]
        bv = bins[j, n0:n1]
        for i in range(dv.shape[0]):
            # in [0, HIST_BINS]: through int32, whose conversion vectorises (int64's does
            # not before AVX-512); the same truncation
            bv[i] = np.int32((dv[i] - lo) * scale)
        for i in range(dv.shape[0]):
            h[bv[i]] += wv[i]


@numba.njit(cache=True)
def _bin_of(cum, p):  # type: ignore[no-untyped-def]
    # the bin that holds the weighted quantile p, and the weight below it, from the bins'
    # running sums cum[c] = h[0] + … + h[c] (in order): the first bin whose running sum reaches
    # p, a count of those below (the walk up the histogram without its data-dependent exit)
    c = 0
    for i in range(HIST_BINS):
        c += cum[i] < p
    return c, (cum[c - 1] if c > 0 else 0.0)


@numba.njit(cache=True)
def _quantile_in(vals, ws, cnt, acc, p, hi_v):  # type: ignore[no-untyped-def]
    # the smallest of the bin's values whose cumulative weight (from acc, ascending) reaches p
    v = vals[:cnt]
    order = np.argsort(v)
    out = v[order[cnt - 1]] if cnt > 0 else hi_v
    for i in range(cnt):
        acc += ws[order[i]]
        if acc >= p:
            out = v[order[i]]
            break
    return out


@numba.njit(cache=True)
def _quantiles(d, w, bins, hist, p_lo, p_hi, hi_v, buf):  # type: ignore[no-untyped-def]
    """The weighted quantiles p_lo and p_hi of d (N,) (inverted CDF: the smallest d whose
    cumulative weight in ascending d reaches p): the bins that hold them from the histogram
    (``hist``: its running sums, :func:`_bin_of`), then those bins' few values, gathered in one
    pass (``buf`` (4, N) scratch) and sorted."""
    c_lo, a_lo = _bin_of(hist, p_lo)
    c_hi, a_hi = _bin_of(hist, p_hi)
    n_lo = 0
    n_hi = 0
    for n in range(d.shape[0]):
        c = bins[n]
        if c == c_lo:
            buf[0, n_lo] = d[n]
            buf[1, n_lo] = w[n]
            n_lo += 1
        if c == c_hi:
            buf[2, n_hi] = d[n]
            buf[3, n_hi] = w[n]
            n_hi += 1
    return (_quantile_in(buf[0], buf[1], n_lo, a_lo, p_lo, hi_v),
            _quantile_in(buf[2], buf[3], n_hi, a_hi, p_hi, hi_v))


@numba.njit(cache=True)
def interval_joint(j, d, w, bins, hist, nb, dmin, dmax, level, mean, lo, hi, buf):  # type: ignore[no-untyped-def]
    """Joint j of :func:`interval`, with its own scratch ``buf`` (4, N) (joints can run on
    different threads)."""
    p_lo = 0.5 * (1.0 - level)
    p_hi = 0.5 * (1.0 + level)
    lo_v = dmin[0, j]
    hi_v = dmax[0, j]
    for b in range(1, nb):
        lo_v = min(lo_v, dmin[b, j])
        hi_v = max(hi_v, dmax[b, j])
    if hi_v <= lo_v:
        ql = lo_v
        qh = lo_v
    else:
        h = hist[0, j].copy()
        for b in range(1, nb):
            h += hist[b, j]
        for c in range(1, HIST_BINS):  # running sums, in order
            h[c] += h[c - 1]
        ql, qh = _quantiles(d[j], w, bins[j], h, p_lo, p_hi, hi_v, buf)
    # clamp as distributions.circular_interval does: lo <= mean <= hi even when more than
    # the tail mass sits on one side of the mean
    mu = mean[j]
    lo[j] = mu + min(ql, 0.0)
    hi[j] = mu + max(qh, 0.0)


@numba.njit(cache=True)
def interval(d, w, bins, hist, nb, dmin, dmax, level, mean, lo, hi, buf):  # type: ignore[no-untyped-def]
    """The interval around each joint's mean from the blocks' histograms (inverted-CDF
    weighted quantiles of d; see filter._weighted_quantiles), clamped to hold the mean, a
    joint after another: ``buf`` (≥ 1, 4, N) scratch, its first row used."""
    for j in range(d.shape[0]):
        interval_joint(j, d, w, bins, hist, nb, dmin, dmax, level, mean, lo, hi, buf[0])


@numba.njit(cache=True)
def extremes(dmin, dmax, nb, lo_v, hi_v):  # type: ignore[no-untyped-def]
    for j in range(lo_v.shape[0]):
        lo_v[j] = dmin[0, j]
        hi_v[j] = dmax[0, j]
        for b in range(1, nb):
            lo_v[j] = min(lo_v[j], dmin[b, j])
            hi_v[j] = max(hi_v[j], dmax[b, j])


@numba.njit(cache=True)
def hold_unresolved(mean, lo, hi, ref0, resolved, prior_half):  # type: ignore[no-untyped-def]
    """An unsampled joint: μ wrapped to [−π, π), and the prior's interval around it."""
    for j in range(mean.shape[0]):
        if not resolved[j]:
            mu = (ref0[j] + np.pi) % (2 * np.pi) - np.pi
            mean[j] = mu
            lo[j] = mu - prior_half[j]
            hi[j] = mu + prior_half[j]


# --------------------------------------------------------------------------- resample


@numba.njit(cache=True)
def gather_block(x, idx, out, n0, n1):  # type: ignore[no-untyped-def]
    for j in range(x.shape[0]):
        xr = x[j]
        o = out[j, n0:n1]
        ir = idx[n0:n1]
        for i in range(o.shape[0]):
            o[i] = xr[ir[i]]


@numba.njit(cache=True)
def uniform_block(w, logw, w_uniform, logw_uniform, n0, n1):  # type: ignore[no-untyped-def]
    """The weights after resampling, 1/N (and log 1/N), in block n0..n1−1."""
    for i in range(n0, n1):
        w[i] = w_uniform
        logw[i] = logw_uniform


@numba.njit(cache=True)
def log_block(w, logw, n0, n1):  # type: ignore[no-untyped-def]
    """log w in block n0..n1−1 (a zero weight is −inf, by design)."""
    v = w[n0:n1]
    o = logw[n0:n1]
    for i in range(v.shape[0]):
        o[i] = np.log(v[i])


@numba.njit(cache=True)
def _ancestors(scheme, bitgen, w, U, cum, up, idx):  # type: ignore[no-untyped-def]
    # resampling.SCHEMES with the uniforms drawn from the PCG64 state ``bitgen`` as numpy
    # draws them there; the stratified ones into ``idx`` with the scratch ``cum``, ``up``
    N = w.shape[0]
    if scheme == 0:  # stratified
        draw_doubles(bitgen, U, N)
        _strata_into(w, U, cum, up, idx)
        return idx
    if scheme == 1:  # systematic
        draw_doubles(bitgen, U, 1)
        for i in range(1, N):
            U[i] = U[0]
        _strata_into(w, U, cum, up, idx)
        return idx
    if scheme == 2:  # multinomial
        draw_doubles(bitgen, U, N)
        return _inverse_cdf(_cumsum(w), np.sort(U))
    det, frac = _residual_split(w)  # residual
    rest = N - det.shape[0]
    if rest == 0:
        return det
    draw_doubles(bitgen, U, rest)
    return _residual_finish(det, frac, np.sort(U[:rest]))


# --------------------------------------------------------------------------- the tick loop


@numba.njit(cache=True)
def collapse_rule(ll, check, use, dropped, logw, w, finite, bmax, N):  # type: ignore[no-untyped-def]
    """After the blocks' scan (:func:`scan_total_block`): a checked term with no finite value
    on any particle is dropped (``dropped[k]``; ``use`` the checked terms kept), the total
    computed again without it; when no particle has a finite weight at all the predictive
    weights are kept. Returns (the largest log-weight, collapsed)."""
    K = check.shape[0]
    nb = (N + BLOCK - 1) // BLOCK
    any_dropped = False
    for k in range(K):
        use[k] = check[k]
        dropped[k] = False
        if check[k]:
            anyf = False
            for b in range(nb):
                anyf = anyf or finite[b, k]
            if not anyf:
                use[k] = False
                dropped[k] = True
                any_dropped = True
    if any_dropped:  # the total without it (the scan summed every checked term)
        for b in range(nb):
            n0 = b * BLOCK
            total_block(ll, use, logw, w, bmax, b, n0, min(N, n0 + BLOCK))
    mx = bmax[0]
    for b in range(1, nb):
        mx = max(mx, bmax[b])
    collapsed = not (mx > -np.inf)
    if collapsed:  # keep the predictive weights
        for b in range(nb):
            n0 = b * BLOCK
            keep_block(logw, w, bmax, b, n0, min(N, n0 + BLOCK))
        mx = bmax[0]
        for b in range(1, nb):
            mx = max(mx, bmax[b])
    return mx, collapsed


@numba.njit(cache=True)
def _predict_phase(b, N, x, m, offset, rho, words2, body, tail, resolved, e_z, e_words2,  # type: ignore[no-untyped-def]
                   e_body, e_tail, e_step, e_rho, e_c, e_joint, ref0, g, theta, has_fk, fk_args,
                   work, pos, quat, kid, act, obs, obs_off, frames, srow, kappa, vm_norm, Linv,
                   g_norm, A, b_norm, ll, tmp, check, finite, logw, w, bmax):
    # predict, θeff, FK and every active term for block b, the collapse rule's scan and the
    # total over the checked terms
    n0 = b * BLOCK
    n1 = min(N, n0 + BLOCK)
    predict_block(x, m, offset, rho, words2, body, tail, resolved, e_z, e_words2, e_body,
                  e_tail, e_step, e_rho, e_c, n0, n1)
    theta_block(x, offset, e_joint, ref0, g, theta, n0, n1)
    if has_fk:
        (parent, col, kind, axis, qj, tj, ident, fparent, fq, ft, fident, need_pos,
         need_quat) = fk_args
        fk_kernel(theta, n0, n1, parent, col, kind, axis, qj, tj, ident, fparent, fq, ft,
                  fident, need_pos, need_quat, work[b], pos, quat)
    for k in range(kid.shape[0]):
        if act[k]:
            term_kernel(kid[k], theta, pos, quat, obs[obs_off[k]:obs_off[k + 1]], frames[k],
                        kappa[k], vm_norm[k], Linv[k], g_norm[k], A[k], b_norm[k], x, srow[k],
                        ll[k], tmp, n0, n1)
    scan_total_block(ll, check, logw, w, finite, bmax, b, n0, n1)


@numba.njit(cache=True)
def _means_phase(b, N, w, inv, bss, ll, use2, tpart, theta, cpart):  # type: ignore[no-untyped-def]
    n0 = b * BLOCK
    n1 = min(N, n0 + BLOCK)
    normalise_block(w, inv, bss, b, n0, n1)
    term_means_block(ll, use2, w, tpart, b, n0, n1)
    circular_block(theta, w, cpart, b, n0, n1)


@numba.njit(cache=True, parallel=True, nogil=True)
def run_chunk(parallel, bitgen, T0, T1, reference, coef, has_coef, obs, active,  # type: ignore[no-untyped-def]
              x, x_spare, w, logw, theta, pos, quat, ll, tmp, ref, ref0, g,
              m, offset, rho, resolved, prior_half, body, tail, e_joint, e_body, e_tail,
              e_step, e_rho, e_c, e_sd, e_z, has_fk, fk_args, work, kid, obs_off, frames, srow,
              kappa, vm_norm, Linv, g_norm, A, b_norm, weighed, level, scheme, resample_below,
              w_uniform, logw_uniform, words, e_words, U, rcum, rup, ridx, d, bins, finite,
              bmax, btot, bss, tpart, cpart, dmin, dmax, hist, qbuf, out_mean, out_lo, out_hi,
              out_ess, out_inc, out_loglik, counts, weighted, ess0, inc0):
    """Ticks T0..T1−1 (rows of ``reference``, ``coef`` (the static errors' regressors), ``obs``,
    ``active``) in one call, drawing from ``bitgen`` (:func:`pcg_state`, advanced in place);
    the rows go to ``out_*[t − T0]``. ``counts``: low-ESS ticks, collapsed ticks, then each
    term's dropped ticks, added to. ``weighted``: tick T0 is weighed already (the first tick's
    tempered weighting, in Python: normalised ``w``, its terms' ``ll``, its ESS ``ess0`` and
    log-evidence increment ``inc0``): only its summary and resampling run here. Returns
    whether the particles now live in ``x_spare`` (the caller swaps its two buffers then).
    Everything else: ParticleFilter's state, packed by ``ParticleFilter._chunk_args``; scratch
    sized by it."""
    N = w.shape[0]
    K = kid.shape[0]
    nb = (N + BLOCK - 1) // BLOCK
    E = e_step.shape[0]
    swapped = False
    check = np.zeros(K, dtype=np.bool_)
    use = np.zeros(K, dtype=np.bool_)
    use2 = np.zeros(K, dtype=np.bool_)
    dropped = np.zeros(K, dtype=np.bool_)
    lo_v = np.empty(m)
    hi_v = np.empty(m)
    mean = np.empty(m)
    lo = np.empty(m)
    hi = np.empty(m)
    words2 = words[: m * N].reshape((m, N))
    nxt = np.empty(4, dtype=np.uint64)
    drawn = False
    e_words2 = e_words[: E * N].reshape((E, N))
    for t in range(T0, T1):
        r = t - T0
        for j in range(m):
            v = reference[t, j]
            if v == v:
                ref[j] = v
                ref0[j] = v
        if has_coef:
            for k in range(g.shape[0]):
                g[k] = coef[t, k]
        for k in range(K):
            check[k] = active[t, k] and weighed[k]
        act = active[t]
        given = weighted and t == T0
        if given:  # weighed already: every observed term counts, the weights as they are
            for k in range(K):
                use2[k] = act[k]
            mx = 0.0
            collapsed = False
            tot = 1.0
            inv = 1.0
        else:
            if e_sd.shape[0] and parallel:
                for i in numba.prange(e_sd.shape[0]):
                    rejuvenate_row(x, w, m, i, e_sd, e_step, e_c, e_rho)
            elif e_sd.shape[0]:
                rejuvenate(x, w, m, e_sd, e_step, e_c, e_rho)
            if drawn:  # by the last tick's resampling, beside its ancestors
                drawn = False
            else:
                draw_words(bitgen, words, m * N)
                if E:
                    draw_words(bitgen, e_words, E * N)
            ob = obs[t]
            if parallel:
                for b in numba.prange(nb):
                    _predict_phase(b, N, x, m, offset, rho, words2, body, tail, resolved, e_z,
                                   e_words2, e_body, e_tail, e_step, e_rho, e_c, e_joint, ref0,
                                   g, theta, has_fk, fk_args, work, pos, quat, kid, act, ob,
                                   obs_off, frames, srow, kappa, vm_norm, Linv, g_norm, A,
                                   b_norm, ll, tmp, check, finite, logw, w, bmax)
            else:
                for b in range(nb):
                    _predict_phase(b, N, x, m, offset, rho, words2, body, tail, resolved, e_z,
                                   e_words2, e_body, e_tail, e_step, e_rho, e_c, e_joint, ref0,
                                   g, theta, has_fk, fk_args, work, pos, quat, kid, act, ob,
                                   obs_off, frames, srow, kappa, vm_norm, Linv, g_norm, A,
                                   b_norm, ll, tmp, check, finite, logw, w, bmax)
            mx, collapsed = collapse_rule(ll, check, use, dropped, logw, w, finite, bmax, N)
            for k in range(K):
                if dropped[k]:
                    counts[2 + k] += 1
                use2[k] = act[k] and (use[k] or not check[k])
            if collapsed:
                counts[1] += 1
            if parallel:
                for b in numba.prange(nb):
                    n0 = b * BLOCK
                    exp_block(w, mx, btot, b, n0, min(N, n0 + BLOCK))
            else:
                for b in range(nb):
                    n0 = b * BLOCK
                    exp_block(w, mx, btot, b, n0, min(N, n0 + BLOCK))
            tot = _sum_blocks(btot, nb)
            inv = 1.0 / tot
        if parallel:
            for b in numba.prange(nb):
                _means_phase(b, N, w, inv, bss, ll, use2, tpart, theta, cpart)
        else:
            for b in range(nb):
                _means_phase(b, N, w, inv, bss, ll, use2, tpart, theta, cpart)
        ess = 1.0 / _sum_blocks(bss, nb)
        inc = 0.0 if collapsed else mx + np.log(tot)
        if given:
            ess = ess0
            inc = inc0
        tm = combine(tpart, nb)
        circular_means(cpart, nb, mean)
        if parallel:
            for b in numba.prange(nb):
                n0 = b * BLOCK
                wrap_block(theta, mean, d, dmin, dmax, b, n0, min(N, n0 + BLOCK))
        else:
            for b in range(nb):
                n0 = b * BLOCK
                wrap_block(theta, mean, d, dmin, dmax, b, n0, min(N, n0 + BLOCK))
        extremes(dmin, dmax, nb, lo_v, hi_v)
        if parallel:
            for b in numba.prange(nb):
                n0 = b * BLOCK
                hist_block(d, w, lo_v, hi_v, bins, hist, b, n0, min(N, n0 + BLOCK))
        else:
            for b in range(nb):
                n0 = b * BLOCK
                hist_block(d, w, lo_v, hi_v, bins, hist, b, n0, min(N, n0 + BLOCK))
        if parallel:
            for j in numba.prange(m):
                interval_joint(j, d, w, bins, hist, nb, dmin, dmax, level, mean, lo, hi,
                               qbuf[j])
        else:
            interval(d, w, bins, hist, nb, dmin, dmax, level, mean, lo, hi, qbuf)
        hold_unresolved(mean, lo, hi, ref0, resolved, prior_half)
        for j in range(m):
            out_mean[r, j] = mean[j]
            out_lo[r, j] = lo[j]
            out_hi[r, j] = hi[j]
        out_ess[r] = ess
        out_inc[r] = inc
        for k in range(K):
            out_loglik[r, k] = tm[k] if use2[k] else 0.0
        if ess < LOW_ESS * N:
            counts[0] += 1
        # resample: every step by default, else when ESS < resample_below · N
        if resample_below >= 1.0 or ess < resample_below * N:
            if parallel and scheme <= 1 and t + 1 < T1:
                # the ancestors on one thread and the next tick's words on another, from the
                # stream after the ancestors' uniforms (stratified N, systematic 1): the same
                # draws as one after the other
                nxt[:] = bitgen
                advance(nxt, N if scheme == 0 else 1)
                for task in numba.prange(2):
                    if task == 0:
                        _ancestors(scheme, bitgen, w, U, rcum, rup, ridx)
                    else:
                        draw_words(nxt, words, m * N)
                        if E:
                            draw_words(nxt, e_words, E * N)
                bitgen[:] = nxt
                drawn = True
                idx = ridx
            else:
                idx = _ancestors(scheme, bitgen, w, U, rcum, rup, ridx)
            if parallel:
                for b in numba.prange(nb):
                    n0 = b * BLOCK
                    gather_block(x, idx, x_spare, n0, min(N, n0 + BLOCK))
                    uniform_block(w, logw, w_uniform, logw_uniform, n0, min(N, n0 + BLOCK))
            else:
                for b in range(nb):
                    n0 = b * BLOCK
                    gather_block(x, idx, x_spare, n0, min(N, n0 + BLOCK))
                    uniform_block(w, logw, w_uniform, logw_uniform, n0, min(N, n0 + BLOCK))
            x, x_spare = x_spare, x
            swapped = not swapped
        elif parallel:
            for b in numba.prange(nb):
                n0 = b * BLOCK
                log_block(w, logw, n0, min(N, n0 + BLOCK))
        else:
            for b in range(nb):
                n0 = b * BLOCK
                log_block(w, logw, n0, min(N, n0 + BLOCK))
    return swapped


# --------------------------------------------------------------------------- the Python step's


@numba.njit(cache=True)
def weigh(ll, check, logw, w, finite, bmax, btot, bss):  # type: ignore[no-untyped-def]
    """Combine the checked terms' log-likelihoods with the predictive log-weights, apply the
    collapse rule, normalise into ``w`` (the blocks of :func:`run_chunk`, one after another).

    Returns (log-evidence increment, ESS, dropped-term flags, collapsed)."""
    K, N = ll.shape
    nb = (N + BLOCK - 1) // BLOCK
    for b in range(nb):
        n0 = b * BLOCK
        scan_total_block(ll, check, logw, w, finite, bmax, b, n0, min(N, n0 + BLOCK))
    dropped = np.zeros(K, dtype=np.bool_)
    use = np.zeros(K, dtype=np.bool_)
    mx, collapsed = collapse_rule(ll, check, use, dropped, logw, w, finite, bmax, N)
    for b in range(nb):
        n0 = b * BLOCK
        exp_block(w, mx, btot, b, n0, min(N, n0 + BLOCK))
    tot = _sum_blocks(btot, nb)
    inv = 1.0 / tot
    for b in range(nb):
        n0 = b * BLOCK
        normalise_block(w, inv, bss, b, n0, min(N, n0 + BLOCK))
    ess = 1.0 / _sum_blocks(bss, nb)
    if collapsed:
        return 0.0, ess, dropped, True
    # log Σ_i w_prev,i ℓ_i with Σ w_prev = 1 (logw_prev normalised)
    return mx + np.log(tot), ess, dropped, False


@numba.njit(cache=True)
def term_means(ll, use, w, part, out):  # type: ignore[no-untyped-def]
    """Posterior-weighted mean of each used term's log-likelihood, Σ_n w_n ℓ_k,n (0 for a term
    not used at this step), block by block."""
    N = w.shape[0]
    nb = (N + BLOCK - 1) // BLOCK
    for b in range(nb):
        n0 = b * BLOCK
        term_means_block(ll, use, w, part, b, n0, min(N, n0 + BLOCK))
    tm = combine(part, nb)
    for k in range(out.shape[0]):
        out[k] = tm[k]


@numba.njit(cache=True)
def summarise(theta, w, level, mean, lo, hi, d, bins, hist, dmin, dmax, cpart, qbuf):  # type: ignore[no-untyped-def]
    """Weighted circular mean per joint and the weighted quantiles of the angles wrapped
    around it, block by block: the interval is [mean + q_lo, mean + q_hi]. Scratch: ``d``
    (m, N), ``bins`` (m, N) int64, ``hist`` (blocks, m, HIST_BINS + 1), ``dmin``, ``dmax``
    (blocks, m), ``cpart`` (blocks, m, 2), ``qbuf`` (1, 4, N)."""
    N = w.shape[0]
    nb = (N + BLOCK - 1) // BLOCK
    for b in range(nb):
        n0 = b * BLOCK
        circular_block(theta, w, cpart, b, n0, min(N, n0 + BLOCK))
    circular_means(cpart, nb, mean)
    for b in range(nb):
        n0 = b * BLOCK
        wrap_block(theta, mean, d, dmin, dmax, b, n0, min(N, n0 + BLOCK))
    lo_v = np.empty(mean.shape[0])
    hi_v = np.empty(mean.shape[0])
    extremes(dmin, dmax, nb, lo_v, hi_v)
    for b in range(nb):
        n0 = b * BLOCK
        hist_block(d, w, lo_v, hi_v, bins, hist, b, n0, min(N, n0 + BLOCK))
    interval(d, w, bins, hist, nb, dmin, dmax, level, mean, lo, hi, qbuf)


def scratch(m: int, K: int, N: int, parallel: bool = False) -> dict[str, np.ndarray]:
    """The per-block scratch of the weigh and summary pieces, and the resampling's, for m
    joints, K terms, N particles; ``parallel``: for :func:`run_chunk`'s threads (the
    interval's quantiles a joint per thread, each with its own (4, N) buffer; one otherwise,
    4m words a particle fewer)."""
    nb = blocks(N)
    return {"finite": np.zeros((nb, K), dtype=np.bool_), "bmax": np.zeros(nb),
            "btot": np.zeros(nb), "bss": np.zeros(nb), "tpart": np.zeros((nb, K)),
            "cpart": np.zeros((nb, m, 2)), "dmin": np.zeros((nb, m)), "dmax": np.zeros((nb, m)),
            "hist": np.zeros((nb, m, HIST_BINS + 1)), "d": np.zeros((m, N)),
            "bins": np.zeros((m, N), dtype=np.int64),
            "qbuf": np.zeros((m if parallel else 1, 4, N)),
            "rcum": np.zeros(N), "rup": np.zeros(N + 3), "ridx": np.zeros(N, dtype=np.int64)}
