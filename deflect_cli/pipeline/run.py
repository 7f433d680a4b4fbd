"""``deflect run`` as a library function: the filter over a prepared recording, and the tables
its report is written from (estimate, summary). Nothing here prints or writes files.

The estimate is kept as its columns (name -> (T,) array, in estimate.csv's order): the report's
writers read those; :attr:`RunResult.estimate` is the same table as a pandas DataFrame, made when
first asked for (pandas costs ~0.3 s and ~30 MB to import, which a run without plots does not
need)."""

from __future__ import annotations

import math
import platform
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from deflect_cli import __version__, play
from deflect_cli.angles import wrap
from deflect_cli.config import Config
from deflect_cli.errors import ConfigError, DeflectError
from deflect_cli.filter import FilterResult, FilterSettings, ParticleFilter
from deflect_cli.filterloop import BLOCK, blocks
from deflect_cli.kinematics import RobotModel
from deflect_cli.pipeline.inputs import Inputs, prepare
from deflect_cli.pipeline.threads import Beside
from deflect_cli.resources import release_freed_memory
from deflect_cli.sensors.base import Term
from deflect_cli.smoothing import half_window, smooth_angles, smooth_deviation

if TYPE_CHECKING:
    import pandas as pd

Progress = Callable[[int, int], None]


def build_terms(config: Config, robot: RobotModel) -> list[Term]:
    """Every fused sensor's likelihood terms, in registry order."""
    terms: list[Term] = []
    for kind, item in config.sensor_items():
        terms += kind.terms(item, robot)
    return terms


def filter_settings(config: Config) -> FilterSettings:
    f = config.filter
    try:
        return FilterSettings(particles=f.particles, kappa_initial=f.kappa_initial,
                              kappa_system=f.kappa_system, state=f.state,
                              resampling=f.resampling, resample_below=f.resample_below,
                              seed=f.seed, level=f.level, threads=f.threads)
    except ValueError as err:  # the schema should have caught it; still a config error
        raise ConfigError(f"filter: {err}") from err


def reference_smoothing(config: Config, inputs: Inputs) -> int:
    """h of the encoders' smoothing window (2h + 1 ticks) on these ticks: ``reference.smooth_s``
    at their median step; 0 when off or too few ticks to a window."""
    return _half(config.reference.smooth_s, inputs)


def estimate_smoothing(config: Config, inputs: Inputs) -> int:
    """h of the estimate's smoothing window (2h + 1 ticks): ``filter.smooth_s`` on these
    ticks (:func:`deflect_cli.smoothing.smooth_deviation`); 0 when off."""
    return _half(config.filter.smooth_s, inputs)


def _half(window_s: float, inputs: Inputs) -> int:
    stamps = inputs.table.stamp_ns
    if window_s <= 0 or stamps.shape[0] < 2:
        return 0
    return half_window(window_s, float(np.median(np.diff(stamps))) * 1e-9)


def model_mean(config: Config, inputs: Inputs, g: np.ndarray | None = None,
               side: np.ndarray | None = None) -> np.ndarray:
    """μ per tick (T, m): θref, smoothed over ``reference.smooth_s`` (a centred local cubic,
    :mod:`deflect_cli.smoothing`: the encoders' white noise out of the prior), plus c·g(θref)
    where ``robot.compliance`` gives a joint's compliance c (rad/N·m; g the gravity torque at
    the held reference), plus b·s where ``robot.backlash`` gives its play b (rad; s the side,
    :func:`deflect_cli.play.side` of θref, computed here unless given). NaN where θref is."""
    ref = inputs.table.reference
    mu = ref
    half = reference_smoothing(config, inputs)
    if half:
        mu = smooth_angles(ref, half, stamp_ns=inputs.table.stamp_ns)
    joints = inputs.robot.joints
    c = np.array([config.robot.compliance.get(j, 0.0) for j in joints])
    b = np.array([config.robot.backlash.get(j, 0.0) for j in joints])
    if c.any():
        g = inputs.gravity if g is None else g
        mu = mu + c * g
    if b.any():  # the side from the encoders as read (its dead band is far above their noise)
        mu = mu + b * (play.side(ref)[0] if side is None else side)
    return np.asarray(mu)


def compliance_prior(config: Config, g: np.ndarray, joints: tuple[str, ...]) -> np.ndarray:
    """Per joint, the prior spread (rad per N·m) of its compliance error e (offset state): the
    most loaded joint of the recording may bend by ``filter.prior_bend_deg`` at its largest
    torque (1σ), whatever the joint, or ``filter.prior_compliance`` when set (a calibration's
    largest determined compliance); a joint with a compliance model keeps a quarter of its
    compliance as the model's error; a joint that carries no torque has none."""
    top = float(np.max(np.abs(g))) if g.size else 0.0
    gmax = np.max(np.abs(g), axis=0) if g.size else np.zeros(len(joints))
    scale = (config.filter.prior_compliance if config.filter.prior_compliance > 0 else
             np.radians(config.filter.prior_bend_deg) / top if top > 0 else 0.0)
    sd = np.where(gmax > 1e-9 * max(top, 1e-300), scale, 0.0)
    for k, j in enumerate(joints):
        c = config.robot.compliance.get(j)
        if c is not None and gmax[k] > 0:
            sd[k] = 0.25 * abs(c)
    return np.asarray(sd)


def play_prior(config: Config, known: np.ndarray, joints: tuple[str, ...]) -> np.ndarray:
    """Per joint, the prior spread (rad) of its play error p (offset state, with
    ``filter.prior_play_deg`` > 0): a play of that size (1σ) where the model has none, a quarter
    of the play where ``robot.backlash`` gives one; none for a joint whose side is never known
    (it never moves through its play: ``known`` (T, m), :func:`deflect_cli.play.side`)."""
    sd = np.full(len(joints), np.radians(config.filter.prior_play_deg))
    for k, j in enumerate(joints):
        b = config.robot.backlash.get(j)
        if b is not None:
            sd[k] = 0.25 * abs(b)
    return np.where(known.any(axis=0), sd, 0.0)


def temper_reused(terms: list[Term], inputs: Inputs) -> dict[str, float]:
    """A sensor slower than the ticks is seen again on the ticks between its samples (the
    latest sample, or the interpolation of two): its likelihood is raised to the power
    samples / ticks over the ticks' span, so that each sample counts once. Returns the powers
    applied (the summary reports them)."""
    ticks = inputs.table.stamp_ns
    out: dict[str, float] = {}
    if len(ticks) < 2:
        return out
    for t in terms:
        obs = inputs.observations.get(t.name)
        if obs is None or t.encodes_reference:
            continue
        inside = int(np.count_nonzero((obs.stamp_ns >= ticks[0]) & (obs.stamp_ns <= ticks[-1])))
        seen = len(ticks) - inputs.table.missing.get(t.name, 0)
        if seen <= 0 or inside >= seen:
            continue
        w = max(inside, 1) / seen
        if t.temper(w):
            out[t.name] = round(w, 4)
    return out


def _first_rows(arrays: list[np.ndarray]) -> list[np.ndarray | None]:
    out: list[np.ndarray | None] = []
    for a in arrays:
        ok = np.flatnonzero(~np.isnan(a).any(axis=1))
        out.append(a[ok[0]] if ok.size else None)
    return out


def run_filter(config: Config, inputs: Inputs, progress: Progress | None = None,
               keep_on_interrupt: bool = False, without: Sequence[str] = (),
               stop: threading.Event | None = None) -> FilterResult:
    """The particle filter over an aligned recording (see ParticleFilter.run): each term reads
    the observation aligned under its name; the offset state's centre is μ (:func:`model_mean`)
    and joints no term resolves are held there. ``without``: sensors (term names) left out, as
    if the config did not fuse them (``compare --ablate``); ``stop``: ParticleFilter.run's."""
    from deflect_cli.filter import resolved_joints

    robot = inputs.robot
    terms = [t for t in build_terms(config, robot) if t.name not in without]
    table = inputs.table
    temper_reused(terms, inputs)
    if len(table.stamp_ns) > 1:  # the tick period, for the terms' per-tick dynamics
        period = float(np.median(np.diff(table.stamp_ns))) * 1e-9
        for t in terms:
            t.ticks_at(period)
    settings = filter_settings(config)
    offset = settings.state == "offset"
    g = inputs.gravity if offset or config.robot.compliance else None
    # the plays' sides (a pass over the ticks), for the play errors and a backlash model alike
    side = known = None
    if (offset and config.filter.prior_play_deg > 0) or config.robot.backlash:
        side, known = play.side(table.reference)
    mu = model_mean(config, inputs, g, side)
    observations = [table.obs[t.name] for t in terms]
    resolved = e_sd = p_sd = None
    if offset:
        assert g is not None
        mu0 = np.where(np.isnan(mu[0]), inputs.reference_held[0], mu[0])
        resolved = resolved_joints(robot, terms, mu0, _first_rows(observations),
                                   np.random.default_rng(settings.seed))
        e_sd = compliance_prior(config, g, robot.joints)
        if config.filter.prior_play_deg > 0:
            assert known is not None
            p_sd = play_prior(config, known, robot.joints)
    pf = ParticleFilter(robot, terms, settings, resolved=resolved, compliance_sd=e_sd,
                        play_sd=p_sd)
    T = table.stamp_ns.shape[0]
    cb = None if progress is None else (lambda k: progress(k, T))
    res = pf.run(mu, observations, progress=cb, keep_on_interrupt=keep_on_interrupt,
                 gravity=g, stop=stop, side=side)
    half = estimate_smoothing(config, inputs)
    if half:
        k = res.steps  # the ticks done (all, or those before an interrupt)
        res.mean, res.lo, res.hi = smooth_deviation(
            res.mean, res.lo, res.hi, _posture_part(inputs, res, mu, g, side)[:k], half,
            stamp_ns=table.stamp_ns[:k])
    return res


def _posture_part(inputs: Inputs, result: FilterResult, mu: np.ndarray, g: np.ndarray | None,
                  side: np.ndarray | None) -> np.ndarray:
    """What the estimate owes to the posture at each tick: μ plus the learnt compliance and
    play errors (their posterior means at the last tick: static parameters) times their
    regressors; the rest is the per-tick deviation that ``filter.smooth_s`` smooths."""
    part = np.array(mu, dtype=float)
    for k, j in enumerate(inputs.robot.joints):
        if g is not None and j in result.compliance_error:
            part[:, k] += result.compliance_error[j][0] * g[:, k]
        if side is not None and j in result.play_error:
            part[:, k] += result.play_error[j][0] * side[:, k]
    return part


def estimate_columns(config: Config, inputs: Inputs, result: FilterResult
                     ) -> dict[str, np.ndarray]:
    """``estimate.csv``'s columns in DESIGN.md's order: name -> (T,) array (``stamp_ns``
    int64, the others float64)."""
    robot = inputs.robot
    n = result.steps  # all ticks, or those done before an interrupt
    stamps = inputs.table.stamp_ns[:n]
    cols: dict[str, Any] = {"stamp_ns": stamps.astype(np.int64),
                            "t": (stamps - stamps[0]) * 1e-9}
    mean = wrap(result.mean)
    for k, j in enumerate(robot.joints):
        cols[j] = mean[:, k]
        cols[f"{j}_lo"] = mean[:, k] + (result.lo[:, k] - result.mean[:, k])
        cols[f"{j}_hi"] = mean[:, k] + (result.hi[:, k] - result.mean[:, k])
        cols[f"{j}_ref"] = wrap(inputs.reference_held[:n, k])
    if config.report.frames:
        pos, quat = robot.batched_fk(config.report.frames)(mean)
        for i, f in enumerate(config.report.frames):
            for a, c in enumerate("xyz"):
                cols[f"{f}_{c}"] = pos[:, i, a]
            for a, c in enumerate(("qx", "qy", "qz", "qw")):
                cols[f"{f}_{c}"] = quat[:, i, a]
    cols["ess"] = result.ess
    cols["log_evidence_step"] = result.log_evidence_step
    for k, name in enumerate(result.terms):
        cols[f"loglik_{name}"] = result.loglik[:, k]
    return {k: np.asarray(v, dtype=np.int64 if k == "stamp_ns" else np.float64)
            for k, v in cols.items()}


def estimate_frame(config: Config, inputs: Inputs, result: FilterResult) -> pd.DataFrame:
    """``estimate.csv``'s table as a DataFrame, columns in DESIGN.md's order."""
    import pandas as pd

    return pd.DataFrame(estimate_columns(config, inputs, result))


def versions() -> dict[str, str]:
    out = {"deflect": __version__, "python": platform.python_version()}
    for pkg in ("numpy", "scipy", "pin", "rosbags", "mcap", "numba", "pandas"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def jsonable(v: Any) -> Any:
    """Plain JSON values (non-finite floats as strings)."""
    if isinstance(v, Mapping):
        return {str(k): jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [jsonable(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    return v


#: a run whose ESS was degenerate on more than this fraction of its ticks is flagged
DEGENERATE_FRACTION = 0.03


def degeneracy_warning(config: Config, result: FilterResult) -> str | None:
    """A one-line warning when the particle cloud degenerated on many ticks (its intervals
    then cover the truth less often than they say), with the likely causes."""
    from deflect_cli.filter import LOW_ESS

    if not result.steps or result.low_ess_steps <= DEGENERATE_FRACTION * result.steps:
        return None
    share = 100.0 * result.low_ess_steps / result.steps
    return (f"the particle cloud degenerated (ESS below {100 * LOW_ESS:g}% of "
            f"{config.filter.particles} particles) on {share:.0f}% of the ticks: its intervals "
            "are too narrow. Likely: the system noise is wide for the sensors' precision "
            "(raise filter.kappa_system), or a sensor's noise is set tighter than it is "
            "(imu.NAME.bingham, marker.NAME.covariance; deflect calibrate measures them); "
            "more filter.particles helps either way")


def threads_warning(config: Config, result: FilterResult) -> str | None:
    """A one-line warning when ``filter.threads`` asked for more threads than the filter ran
    on: because numba has only a threading layer on which they are slower than one, or
    because the particles are one block (the threads split blocks of particles)."""
    asked = config.filter.threads
    if result.slow_threading_layer is not None:
        return (f"filter.threads = {asked}: the filter ran on one thread, since numba found "
                f"only its {result.slow_threading_layer!r} threading layer here, on which more "
                "threads run slower than one. For parallel particle loops install an OpenMP "
                "runtime (Debian/Ubuntu: libgomp1; check with `python -c \"import "
                "numba.np.ufunc.omppool\"`) or set filter.threads = 1")
    N = config.filter.particles
    if asked > 1 and result.threads == 1 and blocks(N) == 1:
        return (f"filter.threads = {asked}: the filter ran on one thread, since its threads "
                f"split the particles into blocks of {BLOCK} and filter.particles = {N} is one "
                f"block: more threads help from filter.particles = {2 * BLOCK} on")
    return None


def kappa_warning(config: Config) -> str | None:
    """A one-line warning when, in the offset state, an encoder κw exceeds the system noise's
    κv: the deflection's per-tick spread is then κv's (ρ² = 1 − κw/κv clips at 0), so the
    tighter κw has no effect."""
    if config.filter.state != "offset" or not config.filter.kappa_system:
        return None
    kw = np.atleast_1d(np.asarray(config.reference.kappa, dtype=float))
    kv = config.filter.kappa_system
    if not np.any(kw > kv):
        return None
    return (f"reference.kappa (up to {float(kw.max()):g}) is above filter.kappa_system "
            f"({kv:g}): in the offset state the deflection's per-tick spread is κv's, so a "
            f"tighter κw has no effect; set filter.kappa_system >= {float(kw.max()):g}")


def summary_dict(config: Config, inputs: Inputs, result: FilterResult,
                 run_time_s: float) -> dict[str, Any]:
    info = inputs.info
    warnings = list(inputs.warnings)
    for extra in (kappa_warning(config), degeneracy_warning(config, result),
                  threads_warning(config, result)):
        if extra is not None:
            warnings.append(extra)
    return {
        "deflect": __version__,
        "versions": versions(),
        "input": {"path": str(info.path), "format": info.format, "size_bytes": info.size_bytes,
                  "sha256": info.sha256, "messages": info.message_count},
        "ticks": int(inputs.table.stamp_ns.shape[0]),
        "ticks_done": result.steps,
        "interrupted": result.interrupted,
        "ticks_before_reference": inputs.ticks_before_reference,
        "streams": inputs.streams,
        "warnings": warnings,
        "low_ess_steps": result.low_ess_steps,
        "collapsed_steps": result.collapsed_steps,
        "tempering_stages": result.tempering_stages,
        # the threads the filter's particle loops ran on (filter.threads, or 1: see warnings)
        "threads": result.threads,
        # the encoders' smoothing window in the offset state's centre (ticks; 0: none)
        "reference_smoothing_ticks": (2 * h + 1 if (h := reference_smoothing(config, inputs))
                                      else 0),
        # the estimate's smoothing window around its posture-dependent part (ticks; 0: none)
        "estimate_smoothing_ticks": (2 * h + 1 if (h := estimate_smoothing(config, inputs))
                                     else 0),
        # joints no fused sensor resolves: held at θref + c·g(θref), interval the prior's
        "unresolved_joints": [j for j, r in zip(inputs.robot.joints, result.resolved,
                                                strict=True) if not r],
        # the filter's own estimate of each loaded joint's compliance error (rad per N·m) at
        # the end of the recording: mean and standard deviation
        "compliance_error": {j: {"mean": m, "sd": sd}
                             for j, (m, sd) in result.compliance_error.items()},
        # and of each sampled joint's play error (rad; on top of robot.backlash)
        "play_error": {j: {"mean": m, "sd": sd} for j, (m, sd) in result.play_error.items()},
        "dropped_terms": result.dropped_terms,
        "log_evidence": result.log_evidence,
        # each fused term's share: Σ over ticks of its posterior-weighted mean log-likelihood
        "loglik_total": {name: float(np.sum(result.loglik[:, k]))
                         for k, name in enumerate(result.terms)},
        "ess_mean": float(np.mean(result.ess)) if result.steps else 0.0,
        "run_time_s": round(run_time_s, 3),
        "config": jsonable(config.raw),
    }


def check_finite(df: pd.DataFrame | Mapping[str, np.ndarray], what: str) -> None:
    """Never silently wrong: refuse to report NaN or inf (in a DataFrame's numeric columns, or
    a mapping's numeric arrays)."""
    if isinstance(df, Mapping):
        cols = [str(c) for c, v in df.items() if np.asarray(v).dtype.kind in "fc"
                and not np.isfinite(v).all()]
    else:
        num = df.select_dtypes(include=[np.number])
        bad = ~np.isfinite(num.to_numpy(dtype=float))
        cols = [str(c) for c, b in zip(num.columns, bad.any(axis=0), strict=True) if b]
    if cols:
        raise DeflectError(f"{what}: non-finite values in {', '.join(cols)} (a bug: please report)")


@dataclass
class RunResult:
    """What ``deflect run`` computed: the inputs, the filter's output, and the report's tables
    (``columns``: estimate.csv's, name -> (T,) array; :attr:`estimate` the same as a
    DataFrame)."""

    config: Config
    inputs: Inputs
    filter: FilterResult
    columns: dict[str, np.ndarray]
    summary: dict[str, Any]
    _frame: Any = field(default=None, repr=False, compare=False)

    @property
    def estimate(self) -> pd.DataFrame:
        """estimate.csv's table as a pandas DataFrame (made on first use)."""
        if self._frame is None:
            import pandas as pd

            self._frame = pd.DataFrame(self.columns)
        return self._frame

    @property
    def ticks(self) -> int:
        """The rows of the estimate: the ticks done (all, or those before an interrupt)."""
        return int(self.columns["stamp_ns"].shape[0])

    @property
    def interrupted(self) -> bool:
        return bool(self.summary["interrupted"])


def run(config: Config, log: str | Path, progress: Progress | None = None,
        warm: Sequence[str] = ()) -> RunResult:
    """The filter on one recording. An interrupt (Ctrl-C) while filtering keeps the ticks done:
    the result covers those and says ``interrupted``; one before the first tick propagates.
    ``warm``: modules the caller will need after the run (its report's), imported while the
    filter runs."""
    t0 = time.perf_counter()
    inputs = prepare(config, log, truth=True, truth_optional=True)  # truth, for the plots
    release_freed_memory()  # the reading's temporaries, before the kernels and the filter
    # The mount check (its modules, scipy.optimize's ~0.3 s of imports, and its fit) and the
    # imports in ``warm`` run on the second core while the filter's compiled loop runs (it
    # holds no GIL): started at the filter's first progress report, once the recording is
    # read, the kernels loaded and the first tick weighed (Python work they would slow down),
    # or after a run too short to report. Paired against importing the check's modules while
    # the recording was read and starting the rest before the filter (farm-bench, 2026-12-25):
    # in two steps, the sample log 0.86× wall (the fit moved) and 0.85× (the imports moved:
    # 1.50 → 1.22 s median), with plots 0.93× and 0.89×, the 5-minute recording 1.00× and
    # 0.92× (3.83 → 3.45 s).
    side: list[Beside] = []

    def begin() -> None:
        if not side:
            side.append(Beside(_mount_check, config, inputs))
            if warm:
                Beside(_import_all, warm)  # a later import of these waits for this one's

    def report(done: int, total: int) -> None:
        begin()
        if progress is not None:
            progress(done, total)

    result = run_filter(config, inputs, report, keep_on_interrupt=True)
    if result.steps == 0:
        raise KeyboardInterrupt
    if not result.interrupted:
        begin()
    release_freed_memory()  # and the filter's, before the report
    est = estimate_columns(config, inputs, result)
    check_finite(est, "estimate.csv")
    mounts = side[0].result() if not result.interrupted else []
    summary = summary_dict(config, inputs, result, time.perf_counter() - t0)
    summary["warnings"] += mounts
    summary["imus_mis_mounted"] = [w.split(":", 1)[0].removeprefix("imu.") for w in mounts]
    return RunResult(config, inputs, result, est, summary)


def _import_all(names: Sequence[str]) -> None:
    import importlib

    for name in names:
        importlib.import_module(name)


def _mount_check(config: Config, inputs: Inputs) -> list[str]:
    if not config.imu:  # nothing to check: no scipy.optimize to import
        return []
    from deflect_cli.pipeline.calibrate import mis_mount_warnings

    return mis_mount_warnings(config, inputs)
