"""The particle filter of the paper (Sec. III-A, III-D): predict, weigh, summarise, resample.

States. ``filter.state = "absolute"`` tracks θeff itself, as the paper does: the encoders are
an observation, VM(κw)(θref − θeff) per joint and tick, the particles a random walk. The default
``"offset"`` tracks the deflection Δ = θeff − μ around the model's expectation μ = θref + c·g(θref)
+ b·s (c the compliance, b the play, 0 unless calibrated; g the gravity torque, s the side of
the play, :mod:`deflect_cli.play`). There the encoders define μ
rather than observe anything: their term VM(κw)(−Δ) is the *prior* on the deflection, so it
enters through the dynamics, not the weights. Δ is a stationary first-order autoregression on
the circle, Δ_t = ρ·Δ_{t−1} + v_t, v ~ VM(κv), with ρ = √(1 − κw/κv) per joint, whose
stationary spread is the prior's (≈ 1/√κw): a weakly observed joint is pulled back to μ
instead of wandering, and the log evidence is that of the sensors alone.

Static errors. In the offset state each sampled joint may also carry, in its particles, a
compliance error e (θeff gains e·g: the bend follows the gravity torque through every posture)
and a play error p (θeff gains p·s, s ∈ [−1, 1] the side of the joint's play from its encoder,
:func:`deflect_cli.play.side`: a backlash the model does not know, or the part of one it does).
Both are parameters, not processes: they move by the Liu–West kernel
(:func:`~deflect_cli.filterloop.rejuvenate`), so the data of every tick add up in them, where
the per-tick deviation Δ forgets them.

Joints no term can see. In the offset state a joint whose value changes no sensor term's
likelihood (:func:`resolved_joints`: e.g. a base yaw joint under axis-symmetric IMU terms, a
wrist when the only marker is truth) is not sampled: its particles stay at Δ = 0, its estimate
is μ exactly and its interval the prior's, where sampling would only add Monte-Carlo noise of a
posterior as wide as the prior.

First tick. Particles start around μ (offset: Δ ~ VM(κ0), κ0 by default the prior's κw) and
the first weighting is tempered (an SMC sampler: the likelihood raised to β from 0 to 1 in
steps that keep the ESS at half the particles, with resampling and Metropolis moves between
steps), so that a likelihood far narrower than the initial spread does not collapse the cloud
onto one particle.

Sensor states. A term may carry a nuisance of its own in the particles (:meth:`Term.state`:
e.g. an IMU's slow tilt error, ``imu.NAME.tilt_bias_deg``): rows after the static errors,
each a Gauss–Markov AR(1) per tick started at its stationary law, weighed only through its
term.

Conventions: particles are stored as ``(m, N)`` (joint-major) so that loops over particles are
contiguous; :attr:`ParticleFilter.particles` gives the usual ``(N, m)`` view. Weights are kept
as normalised linear weights derived from log-likelihoods with the maximum subtracted.

Collapse rule: a term whose log-likelihood is NaN or −inf for every particle is dropped for that
step (counted per term in ``dropped_terms``); if the remaining total is still non-finite for
every particle, the step makes no weight update (log-evidence increment 0) and is counted in
``collapsed_steps``. NaN in a single particle's term is treated as −inf for that particle.

Running a recording (:meth:`ParticleFilter.run`): the first tick's tempered weighting runs in
Python (once), the first compiled chunk summarises and resamples that tick as a :meth:`step`
would; the others run in compiled chunks of ticks
(:mod:`deflect_cli.filterloop`: the design, how a term plugs in, the blocks, the threads), or
step by step when a term has no compiled kernel or ``FilterSettings.compiled`` is off. Both
paths compute with the same compiled pieces and draw the same random numbers in the same
order, so they give the same bits (tests/test_filter_compiled.py). Ctrl-C while ``run`` works
(in the main thread) only sets a flag: the run stops at the next chunk or step boundary,
never inside compiled code (where an interrupt used to surface as a SystemError and lose the
run), and returns the ticks done with ``interrupted`` set (``keep_on_interrupt``) or raises
KeyboardInterrupt there.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from types import FrameType
from typing import Any

import numpy as np
from numpy.typing import NDArray

from deflect_cli import filterloop
from deflect_cli.filterloop import (
    gather_block,
    hold_unresolved,
    log_block,
    predict_block,
    rejuvenate,
    scratch,
    summarise,
    term_means,
    theta_block,
    weigh,
)
from deflect_cli.kinematics import RobotModel
from deflect_cli.noise import VonMisesNoise, _random_words, central_half_width
from deflect_cli.resampling import SCHEME_IDS, SCHEMES
from deflect_cli.sensors.base import KernelSpec, StepContext, Term, frames_needed
from deflect_cli.sensors.kernels import KERNELS

FloatArray = NDArray[np.float64]

STATES = ("absolute", "offset")

#: the fraction of the particles below which a tick's ESS counts as degenerate
LOW_ESS = filterloop.LOW_ESS


@dataclass(frozen=True)
class FilterSettings:
    """Hyperparameters. The defaults are deflect's: the best mean truth error on simulated
    arm4, UR5 and Panda recordings (benchmarks/accuracy.py; figures in the README), not
    the paper's Table I (absolute state, κ0 = 0.1, κv = 5), which the ``paper`` preset selects.
    """

    particles: int = 2048
    kappa_initial: float | None = None  # None: the prior's κw (offset), 0.1 (absolute)
    kappa_system: float = 1e5
    state: str = "offset"
    resampling: str = "stratified"
    resample_below: float = 1.0
    seed: int = 0
    level: float = 0.95
    #: threads for the particle loops of the compiled chunks (numba prange over blocks of
    #: filterloop.BLOCK particles; the results do not depend on it)
    threads: int = 1
    #: run the ticks in compiled chunks (when every term has a compiled kernel); False: the
    #: Python step loop (the reference: the same results, slower)
    compiled: bool = True

    def __post_init__(self) -> None:
        if self.particles < 2:
            raise ValueError("'particles' must be >= 2")
        k0 = self.kappa_initial
        if k0 is not None and not (k0 >= 0 and np.isfinite(k0)):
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
        if not (isinstance(self.threads, int) and self.threads >= 1):
            raise ValueError("'threads' must be an integer >= 1")


def _summarise(theta: FloatArray, w: FloatArray, level: float, mean: FloatArray,
               lo: FloatArray, hi: FloatArray) -> None:
    """Weighted circular mean per joint and the weighted quantiles of the angles wrapped
    around it: the interval is [mean + q_lo, mean + q_hi] (:func:`filterloop.summarise` with
    its scratch).

    The quantiles are inverted-CDF weighted quantiles of the wrapped angles d: the smallest d
    whose cumulative weight (in ascending d) reaches p. Exact, in O(N): a histogram pass finds
    the bin that holds each quantile, and only that bin's few values are sorted.
    ``distributions.circular_interval`` (sort-based, the reference in the tests) also averages
    with the next value when the cumulative weight hits p exactly; with continuous particle
    weights the two are equal."""
    scr = scratch(theta.shape[0], 0, theta.shape[1])
    summarise(theta, w, level, mean, lo, hi, scr["d"], scr["bins"], scr["hist"], scr["dmin"],
              scr["dmax"], scr["cpart"], scr["qbuf"])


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
    resolved: tuple[bool, ...] = ()  # per joint: sampled (True) or held at μ (offset state)
    collapsed_steps: int = 0
    dropped_terms: dict[str, int] = field(default_factory=dict)
    low_ess_steps: int = 0  # ticks whose ESS fell below LOW_ESS of the particles
    tempering_stages: int = 0  # likelihood steps of the first tick's tempered weighting
    # per joint carrying one: the compliance error's posterior mean and sd at the last tick
    compliance_error: dict[str, tuple[float, float]] = field(default_factory=dict)
    # per joint carrying one: the play error's posterior mean and sd (rad) at the last tick
    play_error: dict[str, tuple[float, float]] = field(default_factory=dict)
    steps: int = 0
    interrupted: bool = False  # stopped by the user: the arrays hold the first ``steps`` ticks
    threads: int = 1  # the threads the compiled chunks' particle loops ran on
    # numba's threading layer when it kept them to one thread although more were asked for
    # (:data:`SLOW_THREADING_LAYERS`); None otherwise
    slow_threading_layer: str | None = None

    @property
    def log_evidence(self) -> float:
        return float(np.sum(self.log_evidence_step[: self.steps]))


def resolved_joints(robot: RobotModel, terms: Sequence[Term], mu: FloatArray,
                    observations: Sequence[FloatArray | None], rng: np.random.Generator,
                    samples: int = 64, step: float = 0.5) -> NDArray[np.bool_]:
    """Which joints some sensor term's likelihood depends on, tested numerically.

    For each term that is not the encoders' own (``Term.encodes_reference``) and has an
    observation, its log-likelihood is evaluated at ``samples`` configurations around ``mu``
    (m,) and again with one joint moved by ``step`` rad; a joint that changes no term's value
    (to 1e-9 relative) is unresolved. This finds the invariances of the terms themselves, e.g.
    an axis-symmetric Bingham's indifference to rotations about the world vertical, so a base
    yaw joint seen only by such IMUs is unresolved.

    Returns
    -------
    (m,) bool
    """
    m = robot.m
    data = [(t, o) for t, o in zip(terms, observations, strict=True)
            if o is not None and not t.encodes_reference and not t.is_missing(o)]
    out = np.zeros(m, dtype=np.bool_)
    if not data:
        return out
    frames = frames_needed([t for t, _ in data])
    fk = robot.batched_fk(frames) if frames else None
    index = {f: i for i, f in enumerate(frames)}
    for t, _ in data:
        t.bind(index)
    theta = np.asarray(mu, dtype=float)[:, None] + rng.normal(0.0, 0.3, size=(m, samples))
    pos = np.zeros((len(frames), 3, samples))
    quat = np.zeros((len(frames), 4, samples))

    def values(th: FloatArray) -> FloatArray:
        th = (th + np.pi) % (2 * np.pi) - np.pi
        if fk is not None:
            fk.evaluate_soa(np.ascontiguousarray(th), pos, quat)
        ctx = StepContext(np.ascontiguousarray(th), pos, quat)
        ll = np.empty((len(data), samples))
        for k, (term, obs) in enumerate(data):
            term.loglik(ctx, obs, ll[k])
        return ll

    base = values(theta)
    for j in range(m):
        moved = theta.copy()
        moved[j] += step
        d = np.abs(values(moved) - base)
        scale = 1.0 + np.abs(base)
        out[j] = bool(np.any(d > 1e-9 * scale))
    return out


class ParticleFilter:
    """Particles over θeff (absolute) or the deflection Δ (offset); the likelihood is the sum of
    the sensor terms' log-likelihoods (see the module docstring for the model).

    Parameters
    ----------
    robot : the kinematic model; ``robot.joints`` is the state
    terms : the likelihood terms (encoders, frame orientations, frame poses, ...)
    settings : hyperparameters
    prior_kappa : (m,) κw per joint, the encoders' von Mises concentration: the offset state's
        prior on the deflection (its AR(1) target spread, and κ0 by default). Default: the
        encoder term's own (``Term.kappa`` of the term with ``encodes_reference``), else 0.
    resolved : (m,) bool, the joints to sample in the offset state (default all; see
        :func:`resolved_joints`); ignored in the absolute state
    compliance_sd : (m,) the prior standard deviation (rad per N·m) of each joint's compliance
        error e (offset state): joints with a positive value carry e in their particles, and
        θeff = μ + Δ + e·g(θref), so the deflection follows the gravity torque as the posture
        changes (the gravity torques per tick are given to :meth:`run`)
    play_sd : (m,) the prior standard deviation (rad) of each joint's play error p (offset
        state): joints with a positive value carry p in their particles, and θeff gains p·s,
        s the side of the joint's play (:func:`deflect_cli.play.side`, given to :meth:`run`),
        so a backlash the model does not know is learnt over the ticks instead of being left
        to the per-tick deviation Δ
    """

    def __init__(
        self, robot: RobotModel, terms: Sequence[Term], settings: FilterSettings,
        prior_kappa: FloatArray | None = None, resolved: NDArray[np.bool_] | None = None,
        compliance_sd: FloatArray | None = None, play_sd: FloatArray | None = None,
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
        self.offset = settings.state == "offset"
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
        # in the offset state the encoders' term is the prior (dynamics), not a weight
        self._weighed = np.array([not (self.offset and t.encodes_reference) for t in self.terms],
                                 dtype=np.bool_)
        self._loglik = np.zeros(len(self.terms))
        self._w = np.full(N, 1.0 / N)
        self._logw = np.full(N, -np.log(N))
        if prior_kappa is None:
            enc = [t for t in self.terms if t.encodes_reference]
            prior_kappa = (np.broadcast_to(np.asarray(getattr(enc[0], "kappa", 0.0)), (self.m,))
                           if enc else np.zeros(self.m))
        self.prior_kappa = np.asarray(prior_kappa, dtype=float).copy()
        kv = settings.kappa_system
        # AR(1) on the circle with the prior's stationary spread: ρ² = 1 − κw/κv (offset only)
        self._rho = (np.sqrt(np.clip(1.0 - self.prior_kappa / kv, 0.0, 1.0)) if self.offset and kv
                     else np.ones(self.m))
        self.resolved = (np.ones(self.m, dtype=np.bool_) if resolved is None or not self.offset
                         else np.asarray(resolved, dtype=np.bool_).copy())
        self._noise = VonMisesNoise(kv)
        self._scheme = SCHEMES[settings.resampling]
        self.rng = np.random.default_rng(settings.seed)
        k0 = settings.kappa_initial
        self._kappa0 = (np.broadcast_to(np.asarray(k0, dtype=float), (self.m,)).copy()
                        if k0 is not None else
                        (self.prior_kappa.copy() if self.offset else np.full(self.m, 0.1)))
        # the static errors carried by the particles (offset state): rows m.. of x; the
        # terms' own state rows (Term.state) after them
        sd = np.zeros(self.m) if compliance_sd is None or not self.offset else \
            np.asarray(compliance_sd, dtype=float)
        psd = np.zeros(self.m) if play_sd is None or not self.offset else \
            np.asarray(play_sd, dtype=float)
        # the static errors: each row's joint, prior sd and regressor (e·g, then p·s)
        self._c_joint = np.flatnonzero((sd > 0) & self.resolved).astype(np.int64)
        self._p_joint = np.flatnonzero((psd > 0) & self.resolved).astype(np.int64)
        self._e_joint = np.concatenate([self._c_joint, self._p_joint])
        self._e_sd = np.concatenate([sd[self._c_joint], psd[self._p_joint]])
        # then the terms' own state rows (Term.state: a sensor's slow error), AR(1) per tick
        row = self.m + self._e_joint.shape[0]
        state_sd, state_rho = [], []
        for t in self.terms:
            st = t.state()
            if st is None:
                continue
            sd_t, rho_t = (np.atleast_1d(np.asarray(v, dtype=float)) for v in st)
            t.bind_state(row)
            row += sd_t.size
            state_sd.append(sd_t)
            state_rho.append(rho_t)
        # every row after the angles: its prior (initial) sd, ρ and step per tick
        self._x_sd = np.concatenate([self._e_sd, *state_sd])
        rho_s = np.concatenate([np.zeros(0), *state_rho])
        # the static errors' ρ: the Liu–West shrinkage a = √(1 − h²) until the first move, which
        # sets it, with c and the step, each tick (filterloop.rejuvenate)
        a = np.sqrt(1.0 - filterloop.E_H * filterloop.E_H)
        self._x_rho = np.concatenate([np.full(self._e_sd.size, a), rho_s])
        self._e_noise = VonMisesNoise(1e4)
        self._e_z = np.zeros((self._x_sd.size, N))
        # the von Mises draws of κ = 1e4 are N(0, 0.01²): steps are scaled by 100
        # the static errors' c and step are set per tick (filterloop.rejuvenate)
        self._e_step = np.concatenate([
            np.zeros(self._e_sd.size),
            100.0 * np.sqrt(np.clip(1.0 - rho_s**2, 0.0, 1.0)) * self._x_sd[self._e_sd.size:]])
        self._e_c = np.zeros(self._x_sd.size)
        self._g = np.zeros(self._e_joint.size)  # this tick's regressors: g_j, then s_j
        rows = row
        self._x = np.zeros((rows, N))
        self._x_spare = np.empty((rows, N))
        self._started = False
        self._ref = np.full(self.m, np.nan)  # latest μ per joint, NaN until first seen
        self._ref0 = np.zeros(self.m)  # the same, 0 until first seen: the offset state's shift
        self._ctx = StepContext(self._theta, self._pos, self._quat)
        self._scratch = scratch(self.m, len(self.terms), N, self._parallel)
        self._tmp = np.zeros(N)
        self.dropped_terms = {t.name: 0 for t in self.terms}
        self.collapsed_steps = 0
        self.tempering_stages = 0
        # the interval of an unsampled joint: the prior's central interval around μ
        self._prior_half = np.array([central_half_width(k, settings.level)
                                     for k in self.prior_kappa])

    @property
    def _parallel(self) -> bool:
        """Whether the compiled chunks run their block loops on threads (more than one
        thread, and more than one block of particles)."""
        return self.settings.threads > 1 and filterloop.blocks(self.N) > 1

    @property
    def particles(self) -> FloatArray:
        """The current particles (N, m): θeff, or Δ for the offset state."""
        return self._x[: self.m].T

    @property
    def compliance_error(self) -> dict[int, tuple[float, float]]:
        """Per joint carrying one: the weighted mean and standard deviation of its compliance
        error e (rad per N·m) in the current particles."""
        return self._error_moments(0, self._c_joint)

    @property
    def play_error(self) -> dict[int, tuple[float, float]]:
        """Per joint carrying one: the weighted mean and standard deviation of its play error
        p (rad) in the current particles."""
        return self._error_moments(self._c_joint.size, self._p_joint)

    def _error_moments(self, first: int, joints: NDArray[np.int64]
                       ) -> dict[int, tuple[float, float]]:
        out = {}
        for i, j in enumerate(joints):
            e = self._x[self.m + first + i]
            mean = float(np.sum(self._w * e))
            out[int(j)] = (mean, float(np.sqrt(max(np.sum(self._w * (e - mean) ** 2), 0.0))))
        return out

    def _coefficients(self, gravity: FloatArray | None, side: FloatArray | None,
                      T: int) -> FloatArray:
        """The static errors' regressors (T, E) from the gravity torques and the plays' sides
        (T, m) (either None: 0)."""
        out = np.zeros((T, self._e_joint.size))
        nc = self._c_joint.size
        if gravity is not None and nc:
            out[:, :nc] = np.asarray(gravity, dtype=float).reshape(T, self.m)[:, self._c_joint]
        if side is not None and self._p_joint.size:
            out[:, nc:] = np.asarray(side, dtype=float).reshape(T, self.m)[:, self._p_joint]
        return out

    @property
    def weights(self) -> FloatArray:
        return self._w

    def step(self, reference: FloatArray, observations: Sequence[FloatArray | None],
             gravity: FloatArray | None = None, side: FloatArray | None = None) -> StepResult:
        """One tick: predict, weigh by every observed term, summarise, resample.

        reference : (m,) μ at this tick (θref, plus c·g(θref) with a compliance model), NaN for
            joints without a fresh value
        observations : one per term (same order), None or containing NaN when missing
        gravity : (m,) g(θref) at this tick (for the compliance errors; None: unchanged)
        side : (m,) the side of each joint's play at this tick (for the play errors; None:
            unchanged)
        """
        self._take_reference(reference)
        nc = self._c_joint.size
        if gravity is not None:
            self._g[:nc] = np.asarray(gravity, dtype=float)[self._c_joint]
        if side is not None:
            self._g[nc:] = np.asarray(side, dtype=float)[self._p_joint]
        if not self._started:
            self._start()
            inc, ess, collapsed = self.weigh_tempered(observations)
        else:
            self.predict()
            inc, ess, collapsed = self.weigh(observations)
        return self._finish(inc, ess, collapsed)

    def _finish(self, inc: float, ess: float, collapsed: bool) -> StepResult:
        """A weighed tick's summary, then its resampling (:meth:`step`'s second half)."""
        mean, lo, hi = self.summarise()
        loglik = self._loglik.copy()
        self.resample(ess)
        return StepResult(mean, lo, hi, ess, inc, collapsed, loglik)

    def _take_reference(self, reference: FloatArray) -> None:
        fresh = ~np.isnan(reference)
        self._ref[fresh] = reference[fresh]
        self._ref0[fresh] = reference[fresh]

    def _start(self) -> None:
        """Initial particles ~ VM(κ0) per joint around μ (offset: Δ around 0; absolute: θeff
        around the first θref, where the paper centres them at 0 with κ0 = 0.1 — nearly
        uniform either way) (paper, Sec. III-D)."""
        for j in range(self.m):
            row = self._x[j:j + 1]
            row[...] = 0.0
            if self.resolved[j]:
                VonMisesNoise(float(self._kappa0[j])).add_to(row, self.rng)
            if not self.offset:
                row += self._ref0[j]
        self._x[: self.m] = (self._x[: self.m] + np.pi) % (2 * np.pi) - np.pi
        self._x[self.m:] = self._x_sd[:, None] * self.rng.standard_normal((self._x_sd.size,
                                                                           self.N))
        self._started = True
        self._evaluate_theta()

    def _evaluate_theta(self) -> None:
        """θeff of every particle (the offset state adds μ), and the FK its terms need."""
        theta_block(self._x, self.offset, self._e_joint, self._ref0, self._g, self._theta, 0,
                    self.N)
        if self._fk is not None:
            self._fk.evaluate_soa(self._theta, self._pos, self._quat)

    def predict(self) -> None:
        """x ← wrap(ρ·x + v), v ~ VM(κv, 0)^m (paper, Sec. IV-A, "Our Settings": ρ = 1; the
        offset state's ρ < 1 reverts to the prior); the static errors (e, p) move by the
        Liu–West kernel (:func:`~deflect_cli.filterloop.rejuvenate`) so that resampling does
        not exhaust them; then θeff and FK."""
        m, N = self.m, self.N
        if self._e_sd.size:
            rejuvenate(self._x, self._w, m, self._e_sd, self._e_step, self._e_c, self._x_rho)
        words = _random_words(self.rng, m * N).reshape(m, N)
        E = self._x_sd.size
        # N(0, 1) for the moves from the von Mises table of κ = 1e4 scaled by 100: Gaussian to
        # far beyond 5σ, and a quarter of numpy's normal sampler's cost here
        e_words = (_random_words(self.rng, E * N).reshape(E, N) if E
                   else np.zeros((0, N), dtype=np.uint32))
        predict_block(self._x, m, self.offset, self._rho, words, self._noise._body,
                      self._noise._tail, self.resolved, self._e_z, e_words, self._e_noise._body,
                      self._e_noise._tail, self._e_step, self._x_rho, self._e_c, 0, N)
        self._evaluate_theta()

    def _term_logliks(self, observations: Sequence[FloatArray | None]) -> None:
        self._ctx.x = self._x  # the rows this step's particles live in
        for k, (term, obs) in enumerate(zip(self.terms, observations, strict=True)):
            if obs is None or term.is_missing(obs):
                self._active[k] = False
                continue
            self._active[k] = True
            term.loglik(self._ctx, obs, self._ll[k])

    def weigh(self, observations: Sequence[FloatArray | None]) -> tuple[float, float, bool]:
        """Σ of the observed terms' log-likelihoods, times the predictive weights, normalised
        (paper, Sec. III-A, the weights β with the maximum subtracted); the collapse rule.
        Returns (log-evidence increment, ESS, collapsed)."""
        self._term_logliks(observations)
        sc = self._scratch
        inc, ess, dropped, collapsed = weigh(self._ll, self._active & self._weighed, self._logw,
                                             self._w, sc["finite"], sc["bmax"], sc["btot"],
                                             sc["bss"])
        term_means(self._ll, self._active & ~dropped, self._w, sc["tpart"], self._loglik)
        if dropped.any():
            for d in np.flatnonzero(dropped):
                self.dropped_terms[self.terms[int(d)].name] += 1
        if collapsed:
            self.collapsed_steps += 1
        return float(inc), float(ess), bool(collapsed)

    def _log_prior0(self, x: FloatArray) -> FloatArray:
        """log of the initial particles' density (N,), up to a constant: VM(κ0) per joint and
        N(0, sd²) per static error (the tempering's moves target prior × likelihood^β)."""
        m = self.m
        centre = np.zeros(m) if self.offset else self._ref0
        d = x[:m] - centre[:, None]
        lp = np.sum(self._kappa0[:, None] * np.cos(d), axis=0)
        if self._x_sd.size:
            live = self._x_sd > 0  # a row of sd 0 (a mount axis no fit determined) stays 0
            z = x[m:][live] / self._x_sd[live, None]
            lp = lp - 0.5 * np.sum(z * z, axis=0)
        return np.asarray(lp)

    def weigh_tempered(self, observations: Sequence[FloatArray | None],
                       moves: int = 3, max_stages: int = 60, means: bool = True
                       ) -> tuple[float, float, bool]:
        """The first weighting as a sequence of tempered steps (module docstring): each step
        raises β as far as keeps the incremental weights' ESS at N/2, then resamples and moves
        every particle by ``moves`` random-walk Metropolis steps targeting prior × L^β.
        Returns (log-evidence increment, ESS, collapsed) like :meth:`weigh`; sets
        ``tempering_stages`` (0: nothing usable to temper with, the plain rule of :meth:`weigh`
        weighed instead). ``means=False``: the terms' posterior-weighted means (the tick's
        loglik row) are left to the caller (the compiled chunk that finishes the tick)."""
        self._term_logliks(observations)
        use = self._active & self._weighed
        total = _total(self._ll, use)
        if not np.isfinite(total).any():  # nothing usable: the plain rule (drops, collapse)
            return self.weigh(observations)
        N = self.N
        beta, log_z = 0.0, 0.0
        stages = 0
        lp = self._log_prior0(self._x)
        while beta < 1.0 and stages < max_stages:
            stages += 1
            t = np.where(np.isfinite(total), total, -np.inf)
            nb = _next_beta(t, beta, 0.5 * N)
            inc = (nb - beta) * t
            mx = np.max(inc)
            w = np.exp(inc - mx)
            log_z += mx + np.log(np.mean(w))
            beta = nb
            if beta >= 1.0:
                self._w[:] = w / np.sum(w)
                break
            idx = self._scheme(w / np.sum(w), self.rng)
            self._x = self._x[:, idx].copy()
            total, lp = total[idx], lp[idx]
            spread = self._spread() + 1e-9
            fixed = np.concatenate([~self.resolved, self._x_sd <= 0])
            for _ in range(moves):
                prop = self._x + spread[:, None] * self.rng.standard_normal(self._x.shape)
                prop[fixed] = self._x[fixed]
                prop[: self.m] = (prop[: self.m] + np.pi) % (2 * np.pi) - np.pi
                keep_x = self._x
                self._x = prop
                self._evaluate_theta()
                self._term_logliks(observations)
                t_new = _total(self._ll, use)
                lp_new = self._log_prior0(prop)
                log_a = (lp_new + beta * t_new) - (lp + beta * total)
                ok = np.log(self.rng.random(N)) < np.where(np.isfinite(log_a), log_a, -np.inf)
                self._x = np.where(ok[None, :], prop, keep_x)
                total = np.where(ok, t_new, total)
                lp = np.where(ok, lp_new, lp)
        self._x = np.ascontiguousarray(self._x)
        self._x_spare = np.empty_like(self._x)
        self.tempering_stages = stages
        # the final state's likelihoods and weights, for the summary and the term shares
        self._evaluate_theta()
        self._term_logliks(observations)
        if means:
            term_means(self._ll, self._active, self._w, self._scratch["tpart"], self._loglik)
        ess = 1.0 / float(np.sum(self._w * self._w))
        return float(log_z), ess, False

    def _spread(self) -> FloatArray:
        """Per state row, a scale for the Metropolis moves: half the particles' spread (the
        circular one for angles, the standard deviation for the other rows)."""
        m = self.m
        x = self._x
        R = np.hypot(np.mean(np.cos(x[:m]), axis=1), np.mean(np.sin(x[:m]), axis=1))
        sd = np.sqrt(-2.0 * np.log(np.clip(R, 1e-12, 1.0)))
        return np.asarray(0.5 * np.concatenate([sd, np.std(x[m:], axis=1)]))

    def summarise(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Weighted circular mean of θeff per joint and the interval around it (an unsampled
        joint: μ, and the prior's interval)."""
        mean = np.empty(self.m)
        lo = np.empty(self.m)
        hi = np.empty(self.m)
        sc = self._scratch
        summarise(self._theta, self._w, self.settings.level, mean, lo, hi, sc["d"], sc["bins"],
                  sc["hist"], sc["dmin"], sc["dmax"], sc["cpart"], sc["qbuf"])
        hold_unresolved(mean, lo, hi, self._ref0, self.resolved, self._prior_half)
        return mean, lo, hi

    def resample(self, ess: float) -> None:
        """Every step by default, as in the paper; else when ESS < resample_below · N."""
        if self.settings.resample_below >= 1.0 or ess < self.settings.resample_below * self.N:
            idx = self._scheme(self._w, self.rng)
            gather_block(self._x, idx, self._x_spare, 0, self.N)
            self._x, self._x_spare = self._x_spare, self._x
            self._w.fill(1.0 / self.N)
            self._logw.fill(-np.log(self.N))
        else:  # a zero weight is log-weight −inf, by design
            log_block(self._w, self._logw, 0, self.N)

    # ----------------------------------------------------------------- whole recordings

    def kernel_specs(self) -> list[KernelSpec] | None:
        """Every term's compiled kernel, or None when one has none (the Python step loop)."""
        specs = [t.kernel() for t in self.terms]
        if any(s is None for s in specs):
            return None
        return [s for s in specs if s is not None]

    def run(
        self,
        reference: FloatArray,
        observations: Sequence[FloatArray],
        progress: Callable[[int], None] | None = None,
        keep_on_interrupt: bool = False,
        gravity: FloatArray | None = None,
        stop: threading.Event | None = None,
        side: FloatArray | None = None,
    ) -> FilterResult:
        """Filter a whole aligned recording.

        The first tick's tempered weighting runs in Python, the rest (that tick's summary and
        resampling on) in compiled chunks (:func:`filterloop.run_chunk`) when every term has a
        compiled kernel and ``settings.compiled``, else step by step, with the same results.
        Ctrl-C (SIGINT, when called from the main thread) only sets a flag while this runs:
        the run stops at the next chunk or step boundary, never inside compiled code.

        reference : (T, m) μ per tick (θref, plus c·g(θref) with a compliance model; NaN where
            missing)
        observations : one (T, k) array per term, NaN rows where missing
        gravity : (T, m) g(θref) per tick, for the compliance errors (see :meth:`step`)
        side : (T, m) the side of each joint's play per tick, for the play errors
        progress : called with the number of steps done, every 100 steps
        keep_on_interrupt : on Ctrl-C, return the steps done so far (``interrupted`` set,
            arrays cut to ``steps`` rows) instead of raising KeyboardInterrupt
        stop : an event that stops the run as Ctrl-C does, from any thread (Ctrl-C in the
            main thread sets it): how filters run side by side are stopped together
        """
        T = reference.shape[0]
        res = FilterResult(
            mean=np.empty((T, self.m)), lo=np.empty((T, self.m)), hi=np.empty((T, self.m)),
            ess=np.empty(T), log_evidence_step=np.empty(T),
            loglik=np.empty((T, len(self.terms))), terms=tuple(t.name for t in self.terms),
            resolved=tuple(bool(r) for r in self.resolved),
        )
        specs = self.kernel_specs() if self.settings.compiled else None
        coef = (self._coefficients(gravity, side, T)
                if gravity is not None or side is not None else None)
        interrupted = False
        with _sigint_flag(stop) as flag:
            try:
                if specs is None:
                    self._run_steps(reference, observations, coef, res, 0, T, progress, flag)
                else:
                    self._run_compiled(specs, reference, observations, coef, res, progress,
                                       flag)
            except KeyboardInterrupt:  # without our handler (not the main thread)
                interrupted = True
            interrupted = interrupted or flag.is_set()
        if interrupted:
            if not keep_on_interrupt:
                raise KeyboardInterrupt
            res.interrupted = True
            k = res.steps
            res.mean, res.lo, res.hi = res.mean[:k], res.lo[:k], res.hi[:k]
            res.ess = res.ess[:k]
            res.log_evidence_step = res.log_evidence_step[:k]
            res.loglik = res.loglik[:k]
        res.collapsed_steps = self.collapsed_steps
        res.dropped_terms = dict(self.dropped_terms)
        res.tempering_stages = self.tempering_stages
        res.compliance_error = {self.robot.joints[j]: v for j, v in self.compliance_error.items()}
        res.play_error = {self.robot.joints[j]: v for j, v in self.play_error.items()}
        return res

    def _run_steps(self, reference: FloatArray, observations: Sequence[FloatArray],
                   coef: FloatArray | None, res: FilterResult, t0: int, t1: int,
                   progress: Callable[[int], None] | None, flag: threading.Event) -> None:
        """Ticks t0..t1−1 by :meth:`step`, stopping early once ``flag`` is set; ``coef``:
        the static errors' regressors (T, E) (:meth:`_coefficients`), None: unchanged."""
        for t in range(t0, t1):
            if coef is not None:
                self._g[...] = coef[t]
            self._record(res, t, self.step(reference[t], [o[t] for o in observations]),
                         progress)
            if flag.is_set():
                return

    def _record(self, res: FilterResult, t: int, r: StepResult,
                progress: Callable[[int], None] | None) -> None:
        """Tick t's rows from a Python step."""
        res.mean[t], res.lo[t], res.hi[t] = r.mean, r.lo, r.hi
        res.ess[t] = r.ess
        res.log_evidence_step[t] = r.log_evidence_step
        res.loglik[t] = r.loglik
        res.low_ess_steps += r.ess < LOW_ESS * self.N
        res.steps = t + 1
        if progress is not None and (t + 1) % 100 == 0:
            progress(t + 1)

    def _run_compiled(self, specs: list[KernelSpec], reference: FloatArray,
                      observations: Sequence[FloatArray], coef: FloatArray | None,
                      res: FilterResult, progress: Callable[[int], None] | None,
                      flag: threading.Event) -> None:
        T = reference.shape[0]
        t = 0
        # The first tick's tempered weighting runs in Python (:meth:`weigh_tempered`); the
        # first chunk then finishes that tick (its summary and resampling, the same bits as
        # :meth:`step`'s) instead of the Python step's own kernels, five of which a run
        # would otherwise load from numba's cache for that one tick (the sample log, paired:
        # 0.97x wall, peak memory -2.6 MB).
        first = None  # that tick's (ESS, log-evidence increment) for the chunk
        if not self._started and T:
            if type(self.rng.bit_generator) is not np.random.PCG64:
                self._run_steps(reference, observations, coef, res, 0, 1, progress, flag)
            else:
                first = self._first_weighting(reference, observations, coef, res, progress)
            t = res.steps
        if t >= T or (first is None and flag.is_set()):
            return
        state = filterloop.pcg_state(self.rng)
        if state is None:  # not numpy's PCG64: the stream is numpy's to draw
            self._run_steps(reference, observations, coef, res, t, T, progress, flag)
            return
        args = self._chunk_args(specs, reference, observations, coef)
        parallel = self._parallel
        if parallel and (layer := threading_layer()) in SLOW_THREADING_LAYERS:
            parallel = False
            res.slow_threading_layer = layer
        threads = _threads_available(self.settings.threads) if parallel else 1
        res.threads = threads
        chunk = chunk_ticks(self.N)
        counts = np.zeros(2 + len(self.terms), dtype=np.int64)
        with _numba_threads(threads):
            while t < T and (not flag.is_set() or (first is not None and t == 0)):
                weighted = first is not None and t == 0
                # interrupted during the first tick's weighting: that tick is finished, alone
                t1 = 1 if weighted and flag.is_set() else min(T, (t // chunk + 1) * chunk)
                ess0, inc0 = first if weighted and first is not None else (0.0, 0.0)
                try:
                    swapped = filterloop.run_chunk(*(
                        parallel, state, t, t1, *args, res.mean[t:t1], res.lo[t:t1],
                        res.hi[t:t1], res.ess[t:t1], res.log_evidence_step[t:t1],
                        res.loglik[t:t1], counts, weighted, ess0, inc0))
                finally:
                    filterloop.set_pcg_state(self.rng, state)
                if swapped:
                    self._x, self._x_spare = self._x_spare, self._x
                    args[5], args[6] = self._x, self._x_spare
                t = res.steps = t1
                if progress is not None and t % 100 == 0:
                    progress(t)
        res.low_ess_steps += int(counts[0])
        self.collapsed_steps += int(counts[1])
        for k, term in enumerate(self.terms):
            self.dropped_terms[term.name] += int(counts[2 + k])

    def _first_weighting(self, reference: FloatArray, observations: Sequence[FloatArray],
                         coef: FloatArray | None, res: FilterResult,
                         progress: Callable[[int], None] | None) -> tuple[float, float] | None:
        """:meth:`step`'s first half on the first tick: the initial particles and the tempered
        weighting. Returns the tick's (ESS, log-evidence increment) for the first chunk to
        finish it; None when nothing was usable to temper with (the plain rule weighed): then
        the tick is finished here, as :meth:`step` would."""
        if coef is not None:
            self._g[...] = coef[0]
        obs = [o[0] for o in observations]
        self._take_reference(reference[0])
        self._start()
        inc, ess, collapsed = self.weigh_tempered(obs, means=False)
        if self.tempering_stages:
            return ess, inc
        self._record(res, 0, self._finish(inc, ess, collapsed), progress)
        return None

    def _chunk_args(self, specs: list[KernelSpec], reference: FloatArray,
                    observations: Sequence[FloatArray], coef: FloatArray | None) -> list[Any]:
        """:func:`filterloop.run_chunk`'s arguments after ``T1`` and before the outputs: the
        inputs packed for the run (the terms' kernel observations side by side, which terms
        have data at each tick), the state (in place), the terms' packed parameters and the
        scratch."""
        m, N, K = self.m, self.N, len(self.terms)
        T = reference.shape[0]
        cols = [np.asarray(t.kernel_observations(np.asarray(o, dtype=float)), dtype=float)
                for t, o in zip(self.terms, observations, strict=True)]
        obs_off = np.zeros(K + 1, dtype=np.int64)
        obs_off[1:] = np.cumsum([c.shape[1] for c in cols])
        obs = (np.ascontiguousarray(np.concatenate(cols, axis=1)) if K else np.zeros((T, 0)))
        active = (np.stack([t.missing(np.asarray(o, dtype=float))
                            for t, o in zip(self.terms, observations, strict=True)], axis=1)
                  if K else np.zeros((T, 0), dtype=np.bool_))
        active = np.ascontiguousarray(~active)
        kid = np.array([KERNELS[s.kernel] for s in specs], dtype=np.int64)
        frames = np.array([[s.position_frame, s.orientation_frame] for s in specs],
                          dtype=np.int64).reshape(K, 2)
        srow = np.array([s.state_row for s in specs], dtype=np.int64).reshape(K)
        kappa = np.zeros((K, m))
        vm_norm = np.zeros((K, m))
        Linv = np.zeros((K, 3, 3))
        A = np.zeros((K, 4, 4))
        g_norm = np.zeros(K)
        b_norm = np.zeros(K)
        for k, sp in enumerate(specs):
            if sp.kappa is not None and sp.log_norm is not None:
                kappa[k], vm_norm[k] = sp.kappa, sp.log_norm
            # the (K, 3, 3) slot holds a Gaussian's Linv or a mount error's rotation (a term
            # has one of them at most)
            if sp.Linv is not None:
                Linv[k] = sp.Linv
            elif sp.mount_R is not None:
                Linv[k] = sp.mount_R
            if sp.A is not None:
                A[k] = sp.A
            g_norm[k], b_norm[k] = sp.gauss_log_norm, sp.bingham_log_norm
        nb = filterloop.blocks(N)
        if self._fk is not None:
            fk_args = self._fk.kernel_args()
            work = self._fk.work(nb)
        else:
            i0, f2, b0 = np.zeros(0, dtype=np.int64), np.zeros((0, 3)), np.zeros(0, np.bool_)
            fk_args = (i0, i0, i0, f2, np.zeros((0, 4)), f2, b0, i0, np.zeros((0, 4)), f2, b0,
                       b0, b0)
            work = np.zeros((nb, 1))
        has_g = coef is not None
        grav = (np.ascontiguousarray(coef, dtype=float) if has_g
                else np.zeros((1, self._e_joint.size)))
        E = self._x_sd.size  # rows after the angles: compliance and play errors, terms' states
        sc = self._scratch
        return [np.ascontiguousarray(reference, dtype=float), grav, has_g, obs, active,
                self._x, self._x_spare, self._w, self._logw, self._theta, self._pos,
                self._quat, self._ll, self._tmp, self._ref, self._ref0, self._g,
                m, self.offset, self._rho, self.resolved, self._prior_half, self._noise._body,
                self._noise._tail, self._e_joint, self._e_noise._body, self._e_noise._tail,
                self._e_step, self._x_rho, self._e_c, self._e_sd, self._e_z,
                self._fk is not None, fk_args, work, kid, obs_off, frames, srow, kappa,
                vm_norm, Linv, g_norm, A, b_norm, self._weighed,
                float(self.settings.level), SCHEME_IDS[self.settings.resampling],
                float(self.settings.resample_below), 1.0 / N, float(-np.log(N)),
                np.zeros(m * N + 1, dtype=np.uint32), np.zeros(E * N + 1, dtype=np.uint32),
                np.zeros(N), sc["rcum"], sc["rup"], sc["ridx"], sc["d"], sc["bins"],
                sc["finite"], sc["bmax"], sc["btot"], sc["bss"], sc["tpart"], sc["cpart"],
                sc["dmin"], sc["dmax"], sc["hist"], sc["qbuf"]]


def chunk_ticks(N: int) -> int:
    """Ticks per compiled call for N particles: a divisor of 100 (progress comes every 100
    ticks) with at most ~2 M particle-steps per call, so that Ctrl-C is honoured within about
    a tenth of a second."""
    for c in (100, 50, 25, 20, 10, 5, 4, 2):
        if c * N <= 1 << 21:
            return c
    return 1


@contextmanager
def _sigint_flag(flag: threading.Event | None = None) -> Iterator[threading.Event]:
    """While the block runs (in the main thread), SIGINT only sets the flag it yields (``flag``,
    or a new one); the previous handler is restored after. Elsewhere SIGINT keeps its handler,
    which cannot be changed there: only whoever holds ``flag`` sets it."""
    flag = threading.Event() if flag is None else flag
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return

    def handler(signum: int, frame: FrameType | None) -> None:
        flag.set()

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield flag
    finally:
        signal.signal(signal.SIGINT, previous)


#: numba's threading layers on which the compiled chunks run on one thread whatever
#: ``filter.threads`` asks: "workqueue", what numba falls back to where neither an OpenMP
#: runtime (libgomp) nor TBB loads, wakes its threads for each of a tick's ~10 parallel regions,
#: and two threads ran 2.4× slower than one (the sample log at N = 16384: 10.8 s against 4.35 s
#: on one thread; OpenMP's two 3.4 s)
SLOW_THREADING_LAYERS = ("workqueue",)


def threading_layer() -> str:
    """The threading layer numba runs parallel regions on ("omp", "tbb" or "workqueue"),
    started if it has not been yet."""
    import numba

    numba.get_num_threads()  # starts numba's threading layer if nothing has yet
    return str(numba.threading_layer())


def _threads_available(n: int) -> int:
    """n threads, at most numba's NUMBA_NUM_THREADS (the threads it launched)."""
    import numba

    return max(1, min(n, numba.config.NUMBA_NUM_THREADS))  # type: ignore[attr-defined]


@contextmanager
def _numba_threads(n: int) -> Iterator[None]:
    """numba's thread count for parallel regions (at most its NUMBA_NUM_THREADS), restored
    after."""
    import numba

    before = numba.get_num_threads()
    numba.set_num_threads(_threads_available(n))
    try:
        yield
    finally:
        numba.set_num_threads(before)


def _total(terms_ll: FloatArray, use: NDArray[np.bool_]) -> FloatArray:
    """Σ of the used terms' log-likelihoods per particle (NaN as −inf)."""
    t = np.sum(terms_ll[use], axis=0) if use.any() else np.zeros(terms_ll.shape[1])
    return np.where(np.isnan(t), -np.inf, t)


def _next_beta(total: FloatArray, beta: float, target_ess: float) -> float:
    """The largest β' in (β, 1] whose incremental weights exp((β' − β)·total) keep ESS ≥ target
    (bisection; ESS falls as β' grows)."""
    def ess(b: float) -> float:
        inc = (b - beta) * total
        w = np.exp(inc - np.max(inc))
        return float(np.sum(w) ** 2 / np.sum(w * w))

    if ess(1.0) >= target_ess:
        return 1.0
    lo, hi = beta, 1.0
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        if ess(mid) >= target_ess:
            lo = mid
        else:
            hi = mid
    return max(lo, beta + 1e-12)
