"""Put observations on a common clock: at each tick, every sensor's latest usable sample.

Rule: at tick ``t`` an observation series gives its latest sample with stamp ``<= t`` and no
older than its ``max_age_ns``, else it is missing there (NaN row). ``per_column`` series (the
reference joint angles) are looked up per column (each joint's latest non-NaN value).
Interpolated series — ``linear`` (vectors), ``slerp`` (xyzw quaternions), ``pose`` (position
linear, quaternion slerp) — take the samples just before and just after the tick when both are
within ``max_age_ns`` of it, a sample stamped at the tick itself, and are missing otherwise:
deflect works offline, so the sample after a tick is available, and a marker at 30 Hz seen
30 ms late on an arm moving 0.8 rad/s is a centimetre off. Where the next sample is missing (a
dropout, the end of the stream) the latest one is not held either: the simulated arm4's base
swinging at 0.8 rad/s carried a marker held for 0.1 s into a dropout 16–55 mm from where it was,
which collapsed the particle cloud (ESS 1) and left every joint 0.4° off for the rest of the
recording. Everything is vectorised with :func:`numpy.searchsorted`.

Conventions: time int64 ns; quaternions xyzw; positions metres.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .. import quat
from ..series import ObservationSeries, PoseSeries

if TYPE_CHECKING:
    import pandas

__all__ = ["AlignedTable", "tick_stamps", "align", "relative_pose", "latest_index"]


@dataclass
class AlignedTable:
    """Observations on the tick clock, keyed by the name of the term that reads them.

    stamp_ns : (T,) int64 ticks
    joints : the state joints (the columns of the ``reference`` observation)
    obs : name -> (T, k) observation vectors, NaN where missing (``reference``: per joint)
    missing : per name, the number of ticks where it was missing (any NaN in the row: for the
        reference, ticks where at least one joint was missing)
    """

    stamp_ns: np.ndarray
    joints: tuple[str, ...]
    obs: dict[str, np.ndarray]
    missing: dict[str, int]

    @property
    def reference(self) -> np.ndarray:
        """(T, m) θref at each tick (NaN where missing)."""
        return self.obs["reference"]

    def to_frame(self) -> pandas.DataFrame:
        """One table, ticks × observation components ``<name>:<k>``; index ``stamp_ns``."""
        import pandas as pd

        cols: dict[str, np.ndarray] = {}
        for name, v in self.obs.items():
            for k in range(v.shape[1]):
                cols[f"{name}:{k}"] = v[:, k]
        return pd.DataFrame(cols, index=pd.Index(self.stamp_ns, name="stamp_ns"))


def tick_stamps(
    start_ns: int,
    end_ns: int,
    rate_hz: float | None = None,
    stream: np.ndarray | None = None,
) -> np.ndarray:
    """The tick clock on ``[start_ns, end_ns]``: a fixed rate, or a stream's own stamps.

    Give exactly one of ``rate_hz`` (ticks ``start + round(k·1e9/rate)``) and ``stream``
    ((N,) int64 stamps, those inside the interval, sorted and unique).

    Returns
    -------
    (T,) int64
    """
    if (rate_hz is None) == (stream is None):
        raise ValueError("tick_stamps: give exactly one of rate_hz and stream")
    start, end = int(start_ns), int(end_ns)
    if end < start:
        return np.zeros(0, dtype=np.int64)
    if stream is not None:
        s = np.unique(np.asarray(stream, dtype=np.int64))
        return s[(s >= start) & (s <= end)]
    assert rate_hz is not None
    if not rate_hz > 0:
        raise ValueError(f"tick_stamps: rate_hz must be > 0, got {rate_hz}")
    n = int(np.floor((end - start) * rate_hz / 1e9)) + 1
    k = np.arange(n + 1, dtype=np.int64)
    t = start + np.round(k * (1e9 / rate_hz)).astype(np.int64)
    return t[t <= end]


def latest_index(stamps: np.ndarray, ticks: np.ndarray, max_age_ns: int) -> np.ndarray:
    """Index of each tick's latest sample with stamp ``<= tick`` and age ``<= max_age_ns``,
    ``-1`` where there is none. stamps (N,) sorted int64, ticks (T,) int64 → (T,) int64."""
    stamps = np.asarray(stamps, dtype=np.int64)
    ticks = np.asarray(ticks, dtype=np.int64)
    if stamps.size == 0:  # a stream with no usable sample is missing at every tick
        return np.full(ticks.shape, -1, dtype=np.int64)
    j = np.searchsorted(stamps, ticks, side="right") - 1
    ok = j >= 0
    age = ticks - stamps[np.maximum(j, 0)]
    ok &= age <= int(max_age_ns)
    return np.where(ok, j, -1)


def _take(values: np.ndarray, j: np.ndarray) -> np.ndarray:
    if values.shape[0] == 0:
        return np.full((j.shape[0], *values.shape[1:]), np.nan)
    out = values[np.maximum(j, 0)].astype(np.float64, copy=True)
    out[j < 0] = np.nan
    return out


def _per_column(s: ObservationSeries, ticks: np.ndarray) -> np.ndarray:
    out = np.full((ticks.shape[0], s.values.shape[1]), np.nan)
    for k in range(s.values.shape[1]):
        v = s.values[:, k]
        have = ~np.isnan(v)
        out[:, k] = _take(v[have], latest_index(s.stamp_ns[have], ticks, s.max_age_ns))
    return out


def _bracket(s: ObservationSeries, ticks: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                               np.ndarray, np.ndarray]:
    """Latest index j (−1: none within max_age), next index j1, and where and how far (frac)
    to interpolate between them: only when both samples are within max_age of the tick."""
    age = s.max_age_ns
    j = latest_index(s.stamp_ns, ticks, age)
    n = len(s)
    j1 = np.searchsorted(s.stamp_ns, ticks, side="right")
    t0 = s.stamp_ns[np.maximum(j, 0)] if n else np.zeros_like(ticks)
    t1 = s.stamp_ns[np.minimum(j1, n - 1)] if n else np.zeros_like(ticks)
    use = (j >= 0) & (j1 < n) & (t1 - ticks <= age) & (t0 < ticks) if n > 1 else \
        np.zeros(ticks.shape, dtype=bool)
    frac = np.zeros(ticks.shape)
    if use.any():
        frac[use] = (ticks[use] - t0[use]) / (t1[use] - t0[use])
    return j, np.minimum(j1, max(n - 1, 0)), use, frac


def _interpolated(s: ObservationSeries, ticks: np.ndarray) -> np.ndarray:
    j, j1, use, frac = _bracket(s, ticks)
    # no bracket: only a sample at the tick itself counts (module docstring)
    at_tick = (j >= 0) & (s.stamp_ns[np.maximum(j, 0)] == ticks) if len(s) else j >= 0
    v = _take(s.values, np.where(use | at_tick, j, -1))
    if not use.any():
        return v
    a, b, f = s.values[j[use]], s.values[j1[use]], frac[use]
    if s.interpolation == "slerp":
        v[use] = quat.slerp(a, b, f)
    elif s.interpolation == "linear":
        v[use] = a + f[:, None] * (b - a)
    else:  # pose: position linear, quaternion slerp
        v[use, :3] = a[:, :3] + f[:, None] * (b[:, :3] - a[:, :3])
        v[use, 3:] = quat.slerp(a[:, 3:], b[:, 3:], f)
    return v


def align_one(s: ObservationSeries, ticks_ns: np.ndarray) -> np.ndarray:
    """One observation series at the ticks: ``(T, k)``, NaN rows where missing."""
    ticks = np.asarray(ticks_ns, dtype=np.int64)
    if s.interpolation == "per_column":
        return _per_column(s, ticks)
    if s.interpolation in ("slerp", "linear", "pose"):
        return _interpolated(s, ticks)
    if s.interpolation != "latest":
        raise ValueError(f"align: interpolation {s.interpolation!r}; use latest, linear, slerp, "
                         "pose or per_column")
    return _take(s.values, latest_index(s.stamp_ns, ticks, s.max_age_ns))


def align(ticks_ns: np.ndarray, joints: tuple[str, ...] | list[str],
          observations: Mapping[str, ObservationSeries]) -> AlignedTable:
    """Sample every observation series at the ticks (see the module docstring for the rule).

    Parameters
    ----------
    ticks_ns : (T,) int64 sorted
    joints : the state joints (recorded in the table; the ``reference`` observation's columns)
    observations : name -> series
    """
    ticks = np.asarray(ticks_ns, dtype=np.int64)
    obs = {name: align_one(s, ticks) for name, s in observations.items()}
    missing = {name: int(np.count_nonzero(np.isnan(v).any(axis=1))) if v.shape[1] else 0
               for name, v in obs.items()}
    return AlignedTable(ticks, tuple(joints), obs, missing)


def relative_pose(marker: PoseSeries, base: PoseSeries, max_age_ns: int) -> tuple[PoseSeries, int]:
    """The marker in the base's frame, ``inv(T_cam_base) · T_cam_marker``, at marker stamps.

    Each marker sample uses the latest base sample with stamp ``<=`` its own and no older than
    ``max_age_ns``; marker samples without one are dropped.

    Returns
    -------
    (PoseSeries, int)
        the relative poses and the number of marker samples dropped
    """
    j = latest_index(base.stamp_ns, marker.stamp_ns, max_age_ns)
    ok = j >= 0
    jb = j[ok]
    qb_inv = quat.conj(base.quat_xyzw[jb])
    q = quat.mul(qb_inv, marker.quat_xyzw[ok])
    p = quat.rotate(qb_inv, marker.position[ok] - base.position[jb])
    dropped = int(np.count_nonzero(~ok))
    return PoseSeries(marker.stamp_ns[ok], p, q), dropped
