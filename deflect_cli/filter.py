"""The particle filter of the paper (Sec. III-A, III-D): predict, weigh, summarise, resample.

State: ``filter.state = "absolute"`` tracks θeff itself (the paper); ``"offset"`` tracks
Δθ = θeff − θref, so particles move with the reference and the system noise only covers how
the deflection changes. Both use the same likelihood terms on θeff and give the same outputs.

Conventions: particles are stored as ``(m, N)`` (joint-major) so that loops over particles are
contiguous; :attr:`ParticleFilter.particles` gives the usual ``(N, m)`` view. Weights are kept
as normalised linear weights derived from log-likelihoods with the maximum subtracted.

Collapse rule: a term whose log-likelihood is NaN or −inf for every particle is dropped for that
step (counted per term in ``dropped_terms``); if the remaining total is still non-finite for
every particle, the step makes no weight update (log-evidence increment 0) and is counted in
``collapsed_steps``. NaN in a single particle's term is treated as −inf for that particle.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numba
import numpy as np
from numpy.typing import NDArray

from deflect_cli.fastmath import FLAGS, sincos
from deflect_cli.fastmath import wrap as fm_wrap
from deflect_cli.kinematics import RobotModel
from deflect_cli.resampling import SCHEMES
from deflect_cli.sensors.base import StepContext, Term, frames_needed

FloatArray = NDArray[np.float64]

STATES = ("absolute", "offset")


@dataclass(frozen=True)
class FilterSettings:
    """Hyperparameters. The defaults are deflect's: the best mean truth error on simulated
    arm4, UR5 and Panda recordings (benchmarks/tune_defaults.py; figures in the README), not
    the paper's Table I (absolute state, κ0 = 0.1, κv = 5), which the ``paper`` preset selects.
    """

    particles: int = 2048
    kappa_initial: float = 1.0
    kappa_system: float = 1000.0
    state: str = "offset"
    resampling: str = "stratified"
    resample_below: float = 1.0
    seed: int = 0
    level: float = 0.95

    def __post_init__(self) -> None:
        if self.particles < 2:
            raise ValueError("'particles' must be >= 2")
        if not (self.kappa_initial >= 0 and np.isfinite(self.kappa_initial)):
            raise ValueError("'kappa_initial' must be finite and >= 0")
        if not (self.kappa_system >= 0 and np.isfinite(self.kappa_system)):
            raise ValueError("'kappa_system' must be finite and >= 0")
        if self.state not in STATES:
            raise ValueError(f"'state' must be one of {', '.join(STATES)}")
        if self.resampling not in SCHEMES:
            raise ValueError(f"'resampling' must be one of {', '.join(SCHEMES)}")
        if not 0.0 <= self.resample_below <= 1.0:
            raise ValueError("'resample_below' must be in [0, 1]")
        if not 0.0 < self.level < 1.0:
            raise ValueError("'level' must be in (0, 1)")


class VonMisesNoise:
    """Draws from VM(κ, 0) by an inverse-CDF table.

    Why not ``Generator.vonmises``: its rejection sampler costs ~75 ns a draw here, more than
    the whole rest of a filter step at N = 2048. The table holds the quantile function at
    4097 equally spaced probabilities, computed once from the exact density by cumulative
    quadrature on a fine grid; a draw is one uniform and a linear interpolation (error in the
    quantile below 1e-4 of the distribution's width except in the outer 1/4096 tails).
    """

    K = 4096

    def __init__(self, kappa: float) -> None:
        self.kappa = float(kappa)
        half = np.pi if kappa < 1.0 else min(np.pi, 14.0 / np.sqrt(kappa))
        x = np.linspace(-half, half, 200_001)
        # density ∝ exp(κ(cos x − 1)): scaled so that large κ does not overflow
        dens = np.exp(self.kappa * (np.cos(x) - 1.0))
        cdf = np.concatenate([[0.0], np.cumsum(0.5 * (dens[1:] + dens[:-1]) * np.diff(x))])
        cdf /= cdf[-1]
        u = np.linspace(0.0, 1.0, self.K + 1)
        self.table = np.interp(u, cdf, x)

    def add_to(self, x: FloatArray, rng: np.random.Generator) -> None:
        """``x ← wrap(x + v)``, v ~ VM(κ, 0) elementwise, in place; x is (m, N)."""
        # float32 uniforms: 2^-24 resolution is far finer than the 4096-step table
        u = rng.random(x.shape, dtype=np.float32)
        _add_noise_kernel(x, u, self.table)


@numba.njit(cache=True, fastmath=FLAGS)
def _add_noise_kernel(x, u, table):  # type: ignore[no-untyped-def]
    m, N = x.shape
    K = table.shape[0] - 1
    for j in range(m):
        for n in range(N):
            s = u[j, n] * K
            i = min(int(s), K - 1)
            f = s - i
            x[j, n] = fm_wrap(x[j, n] + table[i] + f * (table[i + 1] - table[i]))


@numba.njit(cache=True, fastmath=FLAGS)
def _shift_wrap(x, ref, out):  # type: ignore[no-untyped-def]
    m, N = x.shape
    for j in range(m):
        r = ref[j]
        for n in range(N):
            out[j, n] = fm_wrap(x[j, n] + r)


@numba.njit(cache=True, fastmath=FLAGS)
def _sum_active(terms_ll, use, logw_prev, total):  # type: ignore[no-untyped-def]
    K, N = terms_ll.shape
    for n in range(N):
        total[n] = logw_prev[n]
    for k in range(K):
        if use[k]:
            for n in range(N):
                total[n] += terms_ll[k, n]


@numba.njit(cache=True)
def _weigh(terms_ll, active, logw_prev, w):  # type: ignore[no-untyped-def]
    """Combine term log-likelihoods, apply the collapse rule, normalise in place into ``w``.

    Returns (log-evidence increment, ESS, dropped-term flags, collapsed).
    """
    K, N = terms_ll.shape
    dropped = np.zeros(K, dtype=np.bool_)
    use = active.copy()
    for k in range(K):
        if not active[k]:
            continue
        anyfinite = False
        for n in range(N):
            v = terms_ll[k, n]
            if v != v:
                terms_ll[k, n] = -np.inf
            elif v > -np.inf:
                anyfinite = True
        if not anyfinite:
            dropped[k] = True
            use[k] = False
    # total = Σ used terms + log w_prev (the predictive weights)
    _sum_active(terms_ll, use, logw_prev, w)
    mx = -np.inf
    for n in range(N):
        if w[n] > mx:
            mx = w[n]
    collapsed = not (mx > -np.inf)
    if collapsed:  # keep the predictive weights
        for n in range(N):
            w[n] = logw_prev[n]
        mx = np.max(w)
    tot = 0.0
    for n in range(N):
        w[n] = np.exp(w[n] - mx)
        tot += w[n]
    ss = 0.0
    inv = 1.0 / tot
    for n in range(N):
        w[n] *= inv
        ss += w[n] * w[n]
    if collapsed:
        return 0.0, 1.0 / ss, dropped, True
    # log Σ_i w_prev,i ℓ_i with Σ w_prev = 1 (logw_prev normalised)
    return mx + np.log(tot), 1.0 / ss, dropped, False


@numba.njit(cache=True, fastmath=FLAGS)
def _term_means(terms_ll, use, w, out):  # type: ignore[no-untyped-def]
    """Posterior-weighted mean of each used term's log-likelihood, Σ_n w_n ℓ_k,n (0 for a term
    not used at this step); particles of zero weight do not count (their ℓ may be −inf)."""
    K, N = terms_ll.shape
    for k in range(K):
        acc = 0.0
        if use[k]:
            for n in range(N):
                if w[n] > 0.0:
                    acc += w[n] * terms_ll[k, n]
        out[k] = acc


@numba.njit(cache=True)
def _weighted_quantiles(d, w, p_lo, p_hi, bins):  # type: ignore[no-untyped-def]
    """Inverted-CDF weighted quantiles of ``d (N,)``: the smallest d whose cumulative weight
    (in ascending d) reaches p. Exact, in O(N): a histogram pass finds the bin that holds each
    quantile, and only that bin's few values are sorted. ``distributions.circular_interval``
    (sort-based, the reference in the tests) also averages with the next value when the
    cumulative weight hits p exactly; with continuous particle weights the two are equal."""
    N = d.shape[0]
    lo_v = np.inf
    hi_v = -np.inf
    for n in range(N):
        lo_v = min(lo_v, d[n])
        hi_v = max(hi_v, d[n])
    if hi_v <= lo_v:
        return lo_v, lo_v
    B = 256
    scale = B / (hi_v - lo_v)
    hist = np.zeros(B + 1)
    for n in range(N):
        b = int((d[n] - lo_v) * scale)
        bins[n] = b
        hist[b] += w[n]
    res = np.empty(2)
    for t in range(2):
        p = p_lo if t == 0 else p_hi
        acc = 0.0
        b = 0
        while b < B and acc + hist[b] < p:
            acc += hist[b]
            b += 1
        cnt = 0
        for n in range(N):
            if bins[n] == b:
                cnt += 1
        vals = np.empty(cnt)
        ws = np.empty(cnt)
        c = 0
        for n in range(N):
            if bins[n] == b:
                vals[c] = d[n]
                ws[c] = w[n]
                c += 1
        order = np.argsort(vals)
        out = vals[order[cnt - 1]] if cnt > 0 else hi_v
        for i in range(cnt):
            acc += ws[order[i]]
            if acc >= p:
                out = vals[order[i]]
                break
        res[t] = out
    return res[0], res[1]


@numba.njit(cache=True, fastmath=FLAGS)
def _circular_means(theta, w, mean):  # type: ignore[no-untyped-def]
    m, N = theta.shape
    for j in range(m):
        S = 0.0
        C = 0.0
        for n in range(N):
            sn, cs = sincos(theta[j, n])
            S += w[n] * sn
            C += w[n] * cs
        mean[j] = np.arctan2(S, C)


@numba.njit(cache=True)
def _summarise(theta, w, level, mean, lo, hi):  # type: ignore[no-untyped-def]
    """Weighted circular mean per joint and the weighted quantiles of the angles wrapped
    around it: the interval is [mean + q_lo, mean + q_hi]."""
    m, N = theta.shape
    _circular_means(theta, w, mean)
    d = np.empty(N)
    bins = np.empty(N, dtype=np.int64)
    for j in range(m):
        mu = mean[j]
        for n in range(N):
            d[n] = fm_wrap(theta[j, n] - mu)
        ql, qh = _weighted_quantiles(d, w, 0.5 * (1.0 - level), 0.5 * (1.0 + level), bins)
        # clamp as distributions.circular_interval does: lo <= mean <= hi even when more than
        # the tail mass sits on one side of the mean
        lo[j] = mu + min(ql, 0.0)
        hi[j] = mu + max(qh, 0.0)


@numba.njit(cache=True)
def _gather(x, idx, out):  # type: ignore[no-untyped-def]
    m, N = x.shape
    for j in range(m):
        for n in range(N):
            out[j, n] = x[j, idx[n]]


@dataclass
class StepResult:
    mean: FloatArray  # (m,) circular mean of θeff
    lo: FloatArray  # (m,) lower end of the interval (mean + wrapped quantile; may leave [-π, π))
    hi: FloatArray
    ess: float
    log_evidence_step: float
    collapsed: bool
    loglik: FloatArray  # (K,) posterior-weighted mean log-likelihood per term, 0 where unused


@dataclass
class FilterResult:
    """Per-tick outputs of a run; T rows."""

    mean: FloatArray  # (T, m)
    lo: FloatArray
    hi: FloatArray
    ess: FloatArray  # (T,)
    log_evidence_step: FloatArray  # (T,)
    loglik: FloatArray  # (T, K) per term: posterior-weighted mean log-likelihood, 0 without data
    terms: tuple[str, ...] = ()  # the terms' names, the columns of ``loglik``
    collapsed_steps: int = 0
    dropped_terms: dict[str, int] = field(default_factory=dict)
    steps: int = 0
    interrupted: bool = False  # stopped by the user: the arrays hold the first ``steps`` ticks

    @property
    def log_evidence(self) -> float:
        return float(np.sum(self.log_evidence_step[: self.steps]))


class ParticleFilter:
    """Particles over θeff (or Δθ), likelihood = Σ of the sensor terms' log-likelihoods.

    Parameters
    ----------
    robot : the kinematic model; ``robot.joints`` is the state
    terms : the likelihood terms (reference angles, frame positions, frame orientations, ...)
    settings : hyperparameters
    """

    def __init__(
        self, robot: RobotModel, terms: Sequence[Term], settings: FilterSettings
    ) -> None:
        names = [t.name for t in terms]
        if len(set(names)) != len(names):
            raise ValueError("sensor term names must be unique")
        self.robot = robot
        self.terms = list(terms)
        self.settings = settings
        self.m = robot.m
        N = settings.particles
        self.N = N
        frames = frames_needed(self.terms)
        self._fk = robot.batched_fk(frames) if frames else None
        if self._fk is not None:
            self._fk.only([f for t in self.terms for f in t.position_frames],
                          [f for t in self.terms for f in t.orientation_frames])
        index = {f: i for i, f in enumerate(frames)}
        for t in self.terms:
            t.bind(index)
        F = len(frames)
        self._pos = np.zeros((F, 3, N))
        self._quat = np.zeros((F, 4, N))
        self._theta = np.zeros((self.m, N))
        self._ll = np.zeros((len(self.terms), N))
        self._active = np.zeros(len(self.terms), dtype=np.bool_)
        self._loglik = np.zeros(len(self.terms))
        self._w = np.full(N, 1.0 / N)
        self._logw = np.full(N, -np.log(N))
        self._noise = VonMisesNoise(settings.kappa_system)
        self._scheme = SCHEMES[settings.resampling]
        self.rng = np.random.default_rng(settings.seed)
        # initial particles ~ VM(κ0, 0)^m (paper, Sec. III-D)
        self._x = np.zeros((self.m, N))
        self._x_spare = np.empty((self.m, N))
        VonMisesNoise(settings.kappa_initial).add_to(self._x, self.rng)
        self._ref = np.full(self.m, np.nan)  # latest θref per joint, NaN until first seen
        self._ref0 = np.zeros(self.m)  # the same, 0 until first seen: the offset state's shift
        self._ctx = StepContext(self._theta, self._pos, self._quat)
        self.dropped_terms = {t.name: 0 for t in self.terms}
        self.collapsed_steps = 0

    @property
    def particles(self) -> FloatArray:
        """The current particles (N, m): θeff, or Δθ for the offset state."""
        return self._x.T

    @property
    def weights(self) -> FloatArray:
        return self._w

    def step(self, reference: FloatArray, observations: Sequence[FloatArray | None]) -> StepResult:
        """One tick: predict, weigh by every observed term, summarise, resample.

        reference : (m,) θref at this tick, NaN for joints without a fresh value
        observations : one per term (same order), None or containing NaN when missing
        """
        self._take_reference(reference)
        self.predict()
        inc, ess, collapsed = self.weigh(observations)
        mean, lo, hi = self.summarise()
        loglik = self._loglik.copy()
        self.resample(ess)
        return StepResult(mean, lo, hi, ess, inc, collapsed, loglik)

    def _take_reference(self, reference: FloatArray) -> None:
        fresh = ~np.isnan(reference)
        self._ref[fresh] = reference[fresh]
        self._ref0[fresh] = reference[fresh]

    def predict(self) -> None:
        """x ← wrap(x + v), v ~ VM(κv, 0)^m (paper, Sec. IV-A, "Our Settings"); θeff of every
        particle (the offset state adds θref); FK of every frame a term needs."""
        self._noise.add_to(self._x, self.rng)
        if self.settings.state == "offset":
            _shift_wrap(self._x, self._ref0, self._theta)
        else:
            self._theta[...] = self._x
        if self._fk is not None:
            self._fk.evaluate_soa(self._theta, self._pos, self._quat)

    def weigh(self, observations: Sequence[FloatArray | None]) -> tuple[float, float, bool]:
        """Σ of the observed terms' log-likelihoods, times the predictive weights, normalised
        (paper, Sec. III-A, the weights β with the maximum subtracted); the collapse rule.
        Returns (log-evidence increment, ESS, collapsed)."""
        for k, (term, obs) in enumerate(zip(self.terms, observations, strict=True)):
            if obs is None or term.is_missing(obs):
                self._active[k] = False
                continue
            self._active[k] = True
            term.loglik(self._ctx, obs, self._ll[k])
        inc, ess, dropped, collapsed = _weigh(self._ll, self._active, self._logw, self._w)
        _term_means(self._ll, self._active & ~dropped, self._w, self._loglik)
        if dropped.any():
            for d in np.flatnonzero(dropped):
                self.dropped_terms[self.terms[int(d)].name] += 1
        if collapsed:
            self.collapsed_steps += 1
        return float(inc), float(ess), bool(collapsed)

    def summarise(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Weighted circular mean of θeff per joint and the interval around it."""
        mean = np.empty(self.m)
        lo = np.empty(self.m)
        hi = np.empty(self.m)
        _summarise(self._theta, self._w, self.settings.level, mean, lo, hi)
        return mean, lo, hi

    def resample(self, ess: float) -> None:
        """Every step by default, as in the paper; else when ESS < resample_below · N."""
        if self.settings.resample_below >= 1.0 or ess < self.settings.resample_below * self.N:
            idx = self._scheme(self._w, self.rng)
            _gather(self._x, idx, self._x_spare)
            self._x, self._x_spare = self._x_spare, self._x
            self._w.fill(1.0 / self.N)
            self._logw.fill(-np.log(self.N))
        else:
            with np.errstate(divide="ignore"):  # a zero weight is log-weight −inf, by design
                np.log(self._w, out=self._logw)

    def run(
        self,
        reference: FloatArray,
        observations: Sequence[FloatArray],
        progress: Callable[[int], None] | None = None,
        keep_on_interrupt: bool = False,
    ) -> FilterResult:
        """Filter a whole aligned recording.

        reference : (T, m) θref per tick (NaN where missing)
        observations : one (T, k) array per term, NaN rows where missing
        progress : called with the number of steps done, every 100 steps
        keep_on_interrupt : on KeyboardInterrupt, return the steps done so far (``interrupted``
            set, arrays cut to ``steps`` rows) instead of raising
        """
        T = reference.shape[0]
        res = FilterResult(
            mean=np.empty((T, self.m)), lo=np.empty((T, self.m)), hi=np.empty((T, self.m)),
            ess=np.empty(T), log_evidence_step=np.empty(T),
            loglik=np.empty((T, len(self.terms))), terms=tuple(t.name for t in self.terms),
        )
        try:
            for t in range(T):
                r = self.step(reference[t], [o[t] for o in observations])
                res.mean[t], res.lo[t], res.hi[t] = r.mean, r.lo, r.hi
                res.ess[t] = r.ess
                res.log_evidence_step[t] = r.log_evidence_step
                res.loglik[t] = r.loglik
                res.steps = t + 1
                if progress is not None and (t + 1) % 100 == 0:
                    progress(t + 1)
        except KeyboardInterrupt:
            if not keep_on_interrupt:
                raise
            res.interrupted = True
            k = res.steps
            res.mean, res.lo, res.hi = res.mean[:k], res.lo[:k], res.hi[:k]
            res.ess = res.ess[:k]
            res.log_evidence_step = res.log_evidence_step[:k]
            res.loglik = res.loglik[:k]
        res.collapsed_steps = self.collapsed_steps
        res.dropped_terms = dict(self.dropped_terms)
        return res
