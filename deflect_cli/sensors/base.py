"""What a kind of sensor is: a config table, the streams it reads, its per-tick observations and
its likelihood term.

A :class:`SensorKind` declares, in its own module:

* ``settings``: its config table, a frozen keyword-only dataclass whose fields are declared with
  :func:`deflect_cli.configkeys.key` (check and default written once, there);
* :meth:`SensorKind.requests`: the streams it reads (:class:`~deflect_cli.io.reader.
  StreamRequest`, with the name of the decoder that turns messages into arrays);
* :meth:`SensorKind.prepare`: how the decoded series become an observation series (an
  attitude stage, a relative pose, ...), written into the :class:`PrepareContext`; the
  pipeline aligns every observation on the filter's ticks;
* :meth:`SensorKind.terms`: its likelihood :class:`Term` (paper, Sec. III-C).

The registry (:mod:`deflect_cli.sensors`) lists the kinds; nothing else names them.

Terms: the filter keeps particles as ``theta (m, N)`` (effective angles) and frame poses as
``pos (F, 3, N)``, ``quat (F, 4, N)`` (xyzw, w >= 0) so that every loop over particles is
contiguous. A term declares the frames it needs and adds its log-likelihood for every particle
into an ``(N,)`` buffer, given the tick's observation. A missing observation (any NaN in it) is
never passed in: the filter skips the term, the paper's rule that an unobserved sensor
contributes log-likelihood 0.

Compiled terms: the filter runs its ticks in compiled chunks (:mod:`deflect_cli.filterloop`)
when every term can be evaluated there, which a Python ``loglik`` cannot. A term opts in with
:meth:`Term.kernel`, a :class:`KernelSpec` naming one of the built-in kernels of
:mod:`deflect_cli.sensors.kernels` (von Mises per joint, Gaussian position, Bingham
orientation, pose = Gaussian + Bingham) with its parameters, and
:meth:`Term.kernel_observations`, the per-tick rows that kernel reads. A term without one (the
default: a new kind's term written in numpy) keeps working: the filter then runs its Python
step loop, with the same results.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from deflect_cli.series import ObservationSeries

if TYPE_CHECKING:
    from deflect_cli.attitude.motion import ReferenceMotion
    from deflect_cli.config import Config
    from deflect_cli.io.reader import ReadResult, StreamRequest
    from deflect_cli.kinematics import RobotModel
    from deflect_cli.series import JointStateSeries, PoseSeries, Series, StreamCounts

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

__all__ = ["KernelSpec", "ObservationSeries", "PrepareContext", "SensorKind", "StepContext",
           "Term", "frames_needed"]


# --------------------------------------------------------------------------- likelihood terms


@dataclass
class StepContext:
    """What a term may read at one step: effective angles, the FK of the needed frames, and
    the particles' state rows (a term's own nuisance rows among them, :meth:`Term.state`)."""

    theta: FloatArray  # (m, N)
    pos: FloatArray  # (F, 3, N)
    quat: FloatArray  # (F, 4, N)
    x: FloatArray | None = None  # (R, N), the filter's state rows


@dataclass(frozen=True)
class KernelSpec:
    """A term as one of the compiled loop's likelihood kernels, with its parameters packed.

    ``kernel`` is a name of :data:`deflect_cli.sensors.kernels.KERNELS`; each reads its own
    fields (the others keep their defaults):

    * ``"von_mises"``: ``kappa``, ``log_norm`` (m,) per joint; reads θref (m,), NaN joints
      skipped;
    * ``"gaussian3"``: ``position_frame``, ``Linv`` (3, 3) lower triangular with Σ⁻¹ =
      Linvᵀ Linv, ``gauss_log_norm``; reads the position (3,);
    * ``"bingham"``: ``orientation_frame``, ``A`` (4, 4) with density ∝ exp(rᵀ A r),
      ``bingham_log_norm``; reads the unit quaternion (4,) xyzw;
    * ``"pose"``: both of the last two; reads the position, then the unit quaternion (7,);
    * ``"bingham_tilt"``: ``"bingham"`` with the observation's slow tilt error carried by the
      particles, rows ``state_row`` and ``state_row + 1`` (:meth:`Term.state`);
    * ``"bingham_mount"``: ``"bingham"`` with the IMU mount's error carried by the particles,
      rows ``state_row`` .. ``state_row + 2`` about the IMU's axes, ``mount_R`` (3, 3) the
      configured mount's rotation.

    Frames are indices in the filter's FK, as :meth:`Term.bind` learns them.
    """

    kernel: str
    kappa: FloatArray | None = None
    log_norm: FloatArray | None = None
    position_frame: int = 0
    Linv: FloatArray | None = None
    gauss_log_norm: float = 0.0
    orientation_frame: int = 0
    A: FloatArray | None = None
    bingham_log_norm: float = 0.0
    state_row: int = -1
    mount_R: FloatArray | None = None


class Term(ABC):
    """One factor of the likelihood, the product of the paper's likelihood equation
    (Sec. III-C, "Likelihood Functions for Directional Statistical Distributions")."""

    name: str
    obs_size: int
    position_frames: tuple[str, ...] = ()
    orientation_frames: tuple[str, ...] = ()
    #: the encoders' own term: in the filter's offset state it is the prior on the deflection
    #: (dynamics), not a weight
    encodes_reference: bool = False

    def bind(self, frame_index: Mapping[str, int]) -> None:
        """Learn where the filter's FK puts this term's frames."""
        self._fidx = [frame_index[f] for f in self.position_frames + self.orientation_frames]

    def state(self) -> tuple[FloatArray, FloatArray] | None:
        """The particle-state rows this term owns, or None: a nuisance the particles carry
        (a sensor's slow error), each row an AR(1) x ← ρ·x + √(1 − ρ²)·sd·z, z ~ N(0, 1),
        started at N(0, sd²). Returns (sd (k,), ρ (k,)) per tick; the filter then calls
        :meth:`bind_state` with the first row's index in :attr:`StepContext.x`."""
        return None

    def bind_state(self, row: int) -> None:
        """Learn where the filter keeps this term's state rows (see :meth:`state`)."""
        self._state_row = row

    def ticks_at(self, period_s: float) -> None:  # noqa: B027
        """Learn the filter's tick period (s), for per-tick dynamics; nothing by default."""

    def is_missing(self, obs: FloatArray) -> bool:
        """Whether this step's observation is missing (any NaN): the term is then skipped."""
        return bool(np.isnan(obs).any())

    def missing(self, obs: FloatArray) -> NDArray[np.bool_]:
        """:meth:`is_missing` of every row of ``obs (T, obs_size)``: (T,) bool."""
        if type(self).is_missing is Term.is_missing:
            return np.asarray(np.isnan(obs).any(axis=1))
        return np.array([self.is_missing(o) for o in obs], dtype=np.bool_)

    @abstractmethod
    def loglik(self, ctx: StepContext, obs: FloatArray, out: FloatArray) -> None:
        """Write the log-likelihood of observation ``obs (obs_size,)`` into ``out (N,)``."""

    def temper(self, weight: float) -> bool:
        """Raise the likelihood to the power ``weight`` in (0, 1] (a sensor whose samples the
        ticks see more than once: its information counted once). Returns whether the term can;
        the built-in terms scale their parameters, a term that does not override this stays
        as it is."""
        return False

    def kernel(self) -> KernelSpec | None:
        """This term as a compiled kernel (after :meth:`bind`), or None: the filter then runs
        its Python step loop. A term that returns one must compute in :meth:`loglik` exactly
        what that kernel computes on :meth:`kernel_observations`."""
        return None

    def kernel_observations(self, obs: FloatArray) -> FloatArray:
        """The rows the kernel reads, from ``obs (T, obs_size)`` (rows that are
        :meth:`missing` are never read); by default the observations themselves."""
        return obs


def unit(o: FloatArray) -> FloatArray:
    """``o`` divided by its norm along the last axis, the squares summed component by component
    in order: elementwise operations, so that a row gives the same bits alone (a term's
    ``loglik``) as among a recording's rows (:func:`unit_rows`, for its kernel), on any machine
    (``o @ o`` goes to the BLAS, whose kernel, chosen by CPU, may round otherwise)."""
    o = np.asarray(o, dtype=float)
    ss = o[..., 0] * o[..., 0]
    for i in range(1, o.shape[-1]):
        ss = ss + o[..., i] * o[..., i]
    return np.asarray(o / np.sqrt(ss)[..., None])


def unit_rows(obs: FloatArray) -> FloatArray:
    """Each row with a value divided by its norm as :func:`unit` divides it; NaN rows stay
    NaN."""
    out = np.full(obs.shape, np.nan)
    ok = ~np.isnan(obs).any(axis=1)
    out[ok] = unit(obs[ok])
    return out


def frames_needed(terms: Sequence[Term]) -> tuple[str, ...]:
    """The union of the terms' frames, in first-seen order."""
    seen: dict[str, None] = {}
    for t in terms:
        for f in t.position_frames + t.orientation_frames:
            seen.setdefault(f, None)
    return tuple(seen)


# --------------------------------------------------------------------------- observations


@dataclass
class PrepareContext:
    """What the sensor kinds read and write while a recording is prepared for the filter.

    The kinds run in registry order (the reference first, so that later kinds find θref in
    ``reference``); each writes its observation under its term's name, the streams that may
    clock the filter, truth poses, and what happened to its streams (``streams[name]``, the
    summary's per-stream entry).
    """

    config: Config
    robot: RobotModel
    read: ReadResult
    truth: bool
    streams: dict[str, dict[str, Any]] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    reference: JointStateSeries | None = None  # set by the reference kind
    observations: dict[str, ObservationSeries] = field(default_factory=dict)
    tick_streams: dict[str, IntArray] = field(default_factory=dict)  # topic -> stamps
    truth_poses: dict[str, PoseSeries] = field(default_factory=dict)  # frame -> truth poses
    _motion: ReferenceMotion | None = field(default=None, repr=False)

    def reference_motion(self) -> ReferenceMotion:
        """θref smoothed with its rates and accelerations (:mod:`deflect_cli.attitude.motion`),
        computed once for all the IMUs that use it."""
        if self._motion is None:
            from deflect_cli.attitude.motion import reference_motion

            assert self.reference is not None  # the reference kind runs first
            self._motion = reference_motion(self.reference, self.robot.joints)
        return self._motion

    def series(self, request: str) -> Series:
        return self.read.series[request]

    def counts(self, request: str) -> StreamCounts:
        return self.read.counts[request]

    def age_ns(self, seconds: float | None) -> int:
        """A stream's max_age in ns: its own, else ``time.max_age``."""
        s = self.config.time.max_age if seconds is None else seconds
        return int(round(s * 1e9))

    def stream(self, name: str) -> dict[str, Any]:
        """The summary entry of stream ``name`` (created on first use)."""
        return self.streams.setdefault(name, {})


def drops(counts: StreamCounts) -> str:
    """'N read, dropped: reason: n, ...' for an error message."""
    why = ", ".join(f"{k}: {v}" for k, v in sorted(counts.dropped.items())) or "none"
    return f"{counts.read} read, dropped: {why}"


# --------------------------------------------------------------------------- kinds


class SensorKind(ABC):
    """A kind of sensor (see the module docstring). Items are the section's settings objects:
    one per ``[[section]]`` table (``single = False``, each with a ``name``), or the one
    ``[section]`` table (``single = True``; its name is the section's)."""

    #: config section: ``[[imu]]`` tables for "imu"
    section: ClassVar[str]
    #: the table's dataclass (fields declared with configkeys.key)
    settings: ClassVar[type]
    #: one ``[section]`` table instead of an array of named tables
    single: ClassVar[bool] = False
    #: the section must be present
    required: ClassVar[bool] = False
    #: keys that change only the likelihood, not what is read: a compare variant that changes
    #: nothing else reuses the base config's aligned inputs
    likelihood_keys: ClassVar[frozenset[str]] = frozenset()

    def name_of(self, item: Any) -> str:
        return self.section if self.single else str(item.name)

    def validate(self, item: Any, sections: Mapping[str, Any]) -> None:  # noqa: B027
        """Checks across keys (raise ConfigError); ``sections`` are the other validated
        tables as dicts. Nothing to check by default."""

    def frames(self, item: Any) -> list[tuple[str, str]]:
        """URDF frames the item names, with their config key (checked against the model)."""
        frame = getattr(item, "frame", None)
        return [] if frame is None else [(frame, f"{self.section}.{self.name_of(item)}.frame")]

    @abstractmethod
    def requests(self, item: Any, config: Config, truth: bool) -> list[StreamRequest]:
        """The streams this item reads (``truth``: the run scores against truth streams)."""

    @abstractmethod
    def prepare(self, item: Any, ctx: PrepareContext) -> None:
        """Turn the item's decoded series into its observation (and summary entries)."""

    @abstractmethod
    def terms(self, item: Any, robot: RobotModel) -> list[Term]:
        """The item's likelihood terms (none for an item that is not fused)."""
