"""Put decoded streams on a common clock: at each tick, every stream's latest usable sample.

Rule: at tick ``t`` a stream gives its latest sample with stamp ``<= t`` and no older than its
``max_age`` (ns, per stream name), else it is missing there (NaN). The reference is looked up per
joint (each joint's latest non-NaN value). With ``orientation_interp="slerp"`` an orientation is
slerped between the samples just before and just after the tick when both are within ``max_age``
of it, else the latest rule applies. Everything is vectorised with :func:`numpy.searchsorted`.

Conventions: time int64 ns; quaternions xyzw; positions metres.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np

from .. import quat
from ..series import JointStateSeries, PoseSeries

if TYPE_CHECKING:
    import pandas

__all__ = ["AlignedTable", "tick_stamps", "align", "relative_pose", "latest_index"]


@dataclass
class AlignedTable:
    """Observations on the tick clock.

    stamp_ns : (T,) int64 ticks
    joints : joint names, the columns of ``reference``
    reference : (T, m) reference angles at each tick, NaN where missing
    orientation : name -> (T, 4) xyzw, NaN rows where missing
    position : name -> (T, 3), NaN rows where missing
    missing : per stream, the number of ticks where it was missing (for the reference: ticks
        where at least one joint was missing)
    """

    stamp_ns: np.ndarray
    joints: tuple[str, ...]
    reference: np.ndarray
    orientation: dict[str, np.ndarray]
    position: dict[str, np.ndarray]
    missing: dict[str, int]

    def to_frame(self) -> pandas.DataFrame:
        """One table, ticks × observations: ``ref:<joint>``, ``<name>:q{x,y,z,w}``,
        ``<name>:{x,y,z}``; index ``stamp_ns``."""
        import pandas as pd

        cols: dict[str, np.ndarray] = {}
        for k, j in enumerate(self.joints):
            cols[f"ref:{j}"] = self.reference[:, k]
        for name, q in self.orientation.items():
            for k, c in enumerate("xyzw"):
                cols[f"{name}:q{c}"] = q[:, k]
        for name, p in self.position.items():
            for k, c in enumerate("xyz"):
                cols[f"{name}:{c}"] = p[:, k]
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


def _age_for(max_age_ns: Mapping[str, int] | int, name: str) -> int:
    if isinstance(max_age_ns, Mapping):
        if name not in max_age_ns:
            raise ValueError(
                f"align: no max_age for stream {name!r}; given: {', '.join(sorted(max_age_ns))}"
            )
        return int(max_age_ns[name])
    return int(max_age_ns)


def _take(values: np.ndarray, j: np.ndarray) -> np.ndarray:
    if values.shape[0] == 0:
        return np.full((j.shape[0], *values.shape[1:]), np.nan)
    out = values[np.maximum(j, 0)].astype(np.float64, copy=True)
    out[j < 0] = np.nan
    return out


def align(
    ticks_ns: np.ndarray,
    joints: Sequence[str],
    reference: JointStateSeries | None,
    orientations: Mapping[str, PoseSeries],
    positions: Mapping[str, PoseSeries],
    max_age_ns: Mapping[str, int] | int,
    orientation_interp: Literal["latest", "slerp"] = "latest",
    reference_name: str = "reference",
) -> AlignedTable:
    """Sample every stream at the ticks (see the module docstring for the rule).

    Parameters
    ----------
    ticks_ns : (T,) int64 sorted
    joints : the reference columns wanted (a joint the reference never names is all NaN)
    reference : joint states, or None (then ``reference`` is all NaN)
    orientations, positions : name -> PoseSeries; orientation uses ``quat_xyzw``, position
        uses ``position``
    max_age_ns : per stream name (``reference_name`` for the reference), or one int for all
    orientation_interp : ``"latest"`` or ``"slerp"``
    """
    if orientation_interp not in ("latest", "slerp"):
        raise ValueError(f"align: orientation_interp {orientation_interp!r}; use latest or slerp")
    ticks = np.asarray(ticks_ns, dtype=np.int64)
    T = ticks.shape[0]
    joints = tuple(joints)
    missing: dict[str, int] = {}
    ref = np.full((T, len(joints)), np.nan)
    if reference is not None:
        age = _age_for(max_age_ns, reference_name)
        col = {n: k for k, n in enumerate(reference.names)}
        for k, jname in enumerate(joints):
            if jname not in col:
                continue
            v = reference.position[:, col[jname]]
            have = ~np.isnan(v)
            j = latest_index(reference.stamp_ns[have], ticks, age)
            ref[:, k] = _take(v[have], j)
    missing[reference_name] = int(np.count_nonzero(np.isnan(ref).any(axis=1))) if joints else 0

    orient: dict[str, np.ndarray] = {}
    for name, s in orientations.items():
        age = _age_for(max_age_ns, name)
        j = latest_index(s.stamp_ns, ticks, age)
        q = _take(s.quat_xyzw, j)
        if orientation_interp == "slerp" and len(s) > 1:
            j1 = np.searchsorted(s.stamp_ns, ticks, side="right")
            t0 = s.stamp_ns[np.maximum(j, 0)]
            t1 = s.stamp_ns[np.minimum(j1, len(s) - 1)]
            use = (j >= 0) & (j1 < len(s)) & (t1 - ticks <= age) & (t0 < ticks)
            if use.any():
                frac = (ticks[use] - t0[use]) / (t1[use] - t0[use])
                q[use] = quat.slerp(s.quat_xyzw[j[use]], s.quat_xyzw[j1[use]], frac)
        orient[name] = q
        missing[name] = int(np.count_nonzero(np.isnan(q[:, 0])))

    pos: dict[str, np.ndarray] = {}
    for name, s in positions.items():
        age = _age_for(max_age_ns, name)
        j = latest_index(s.stamp_ns, ticks, age)
        pos[name] = _take(s.position, j)
        miss = int(np.count_nonzero(np.isnan(pos[name][:, 0])))
        missing[name] = max(missing.get(name, 0), miss) if name in orient else miss
    return AlignedTable(ticks, joints, ref, orient, pos, missing)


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
