"""align / tick_stamps / relative_pose on hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest

from deflect_cli import quat
from deflect_cli.io.align import align, relative_pose, tick_stamps
from deflect_cli.series import ObservationSeries, PoseSeries

NAN = np.nan


def _pose(t: list[int], q: list[list[float]] | None = None) -> PoseSeries:
    n = len(t)
    qq = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)) if q is None else np.array(q, dtype=float)
    return PoseSeries(np.array(t, dtype=np.int64), np.arange(3.0 * n).reshape(n, 3), qq)


def test_tick_stamps() -> None:
    np.testing.assert_array_equal(tick_stamps(0, 1_000_000_000, rate_hz=4),
                                  [0, 250_000_000, 500_000_000, 750_000_000, 1_000_000_000])
    np.testing.assert_array_equal(tick_stamps(0, 10, rate_hz=3e8), [0, 3, 7, 10])
    np.testing.assert_array_equal(tick_stamps(5, 20, stream=np.array([1, 5, 5, 9, 30])), [5, 9])
    with pytest.raises(ValueError):
        tick_stamps(0, 1)


def _obs(p: PoseSeries, age: int, interp: str = "latest", q: bool = False) -> ObservationSeries:
    return ObservationSeries(p.stamp_ns, p.quat_xyzw if q else p.position, age,
                             interp)  # type: ignore[arg-type]


def test_latest_within_max_age_else_missing() -> None:
    m = _pose([10, 20, 40])
    t = align(np.array([5, 10, 15, 25, 31, 40, 55], dtype=np.int64), (), {"m": _obs(m, 10)})
    p = t.obs["m"][:, 0]
    # tick 5: before any sample; 10: sample 0; 15: sample 0 (age 5); 25: sample 1 (age 5);
    # 31: sample 1 too old (11); 40: sample 2; 55: too old (15)
    np.testing.assert_array_equal(p, [NAN, 0, 0, 3, NAN, 6, NAN])
    assert t.missing == {"m": 3}


def test_reference_per_joint_and_per_stream_max_age() -> None:
    # columns b, a (and a joint never seen, all NaN) of messages that may lack a joint
    ref = ObservationSeries(np.array([0, 10, 20], dtype=np.int64),
                            np.array([[2.0, 1.0, NAN], [3.0, NAN, NAN], [NAN, 4.0, NAN]]), 12,
                            "per_column")
    t = align(np.array([10, 20, 25], dtype=np.int64), ("b", "a", "zz"), {"reference": ref})
    # b: 3 at 10, 3 at 20 (age 10), at 25 age 15 > 12 → NaN; a: 1 at 10, 4 at 20 and 25
    np.testing.assert_array_equal(t.reference, [[3, 1, NAN], [3, 4, NAN], [NAN, 4, NAN]])
    assert t.missing["reference"] == 3
    bad = ObservationSeries(ref.stamp_ns, ref.values, 1, "nearest")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="interpolation"):
        align(np.array([1]), ("a",), {"x": bad})


def test_slerp_halfway_equals_quat_slerp() -> None:
    q0 = [0.0, 0.0, 0.0, 1.0]
    q1 = [0.0, 0.0, np.sin(0.5), np.cos(0.5)]
    o = _pose([0, 100], [q0, q1])
    ticks = np.array([0, 50, 100, 150], dtype=np.int64)
    t = align(ticks, (), {"o": _obs(o, 60, "slerp", q=True)})
    q = t.obs["o"]
    np.testing.assert_array_equal(q[0], q0)
    np.testing.assert_allclose(q[1], quat.slerp(q0, q1, 0.5), atol=0, rtol=0)
    np.testing.assert_array_equal(q[2], q1)
    # no later sample: missing, not the latest held (age 50 < max_age 60): a held sample of a
    # moving marker is where it was, not where it is
    assert np.isnan(q[3]).all()
    # too far from the later sample (max_age 40): missing
    t2 = align(ticks, (), {"o": _obs(o, 40, "slerp", q=True)})
    assert np.isnan(t2.obs["o"][1]).all()
    np.testing.assert_array_equal(t2.obs["o"][[0, 2]], [q0, q1])  # samples at the ticks
    t3 = align(np.array([30], dtype=np.int64), (), {"o": _obs(o, 40, "slerp", q=True)})
    assert np.isnan(t3.obs["o"][0]).all()  # later sample 70 away: in a gap, missing
    assert t3.missing == {"o": 1}
    lat = align(ticks, (), {"o": _obs(o, 60, q=True)})
    np.testing.assert_array_equal(lat.obs["o"][1], q0)


def test_to_frame_columns() -> None:
    ref = ObservationSeries(np.array([0], dtype=np.int64), np.array([[1.0]]), 0, "per_column")
    t = align(np.array([0, 1], dtype=np.int64), ("a",), {"reference": ref,
                                                          "m": _obs(_pose([0]), 0, q=True)})
    f = t.to_frame()
    assert list(f.columns) == ["reference:0", "m:0", "m:1", "m:2", "m:3"]
    assert f.index.name == "stamp_ns" and f.shape == (2, 5)
    assert np.isnan(f.iloc[1]).all()


def test_relative_pose_against_matrices() -> None:
    rng = np.random.default_rng(3)

    def rq(n: int) -> np.ndarray:
        q = rng.normal(size=(n, 4))
        return q / np.linalg.norm(q, axis=1, keepdims=True)

    base = PoseSeries(np.array([0, 100, 200], dtype=np.int64), rng.normal(size=(3, 3)), rq(3))
    marker = PoseSeries(np.array([-5, 50, 150, 199, 400], dtype=np.int64),
                        rng.normal(size=(5, 3)), rq(5))
    rel, dropped = relative_pose(marker, base, max_age_ns=60)
    # -5: no base yet; 50 → base 0; 150 → base 1; 199 → base 1 (age 99 > 60) dropped; 400 dropped
    assert dropped == 3
    np.testing.assert_array_equal(rel.stamp_ns, [50, 150])

    def T(p: np.ndarray, q: np.ndarray) -> np.ndarray:
        M = np.eye(4)
        M[:3, :3] = quat.to_matrix(q)
        M[:3, 3] = p
        return M

    for k, (mi, bi) in enumerate([(1, 0), (2, 1)]):
        want = np.linalg.inv(T(base.position[bi], base.quat_xyzw[bi])) @ T(
            marker.position[mi], marker.quat_xyzw[mi])
        np.testing.assert_allclose(T(rel.position[k], rel.quat_xyzw[k]), want, atol=1e-12)


def test_an_empty_stream_is_missing_at_every_tick() -> None:
    from deflect_cli.io.align import latest_index, relative_pose
    from deflect_cli.series import PoseSeries

    ticks = np.array([10, 20, 30], dtype=np.int64)
    np.testing.assert_array_equal(latest_index(np.zeros(0, np.int64), ticks, 100), [-1, -1, -1])
    empty = PoseSeries(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 4)))
    t = align(ticks, ("a",), {"q": _obs(empty, 100, "slerp", q=True), "p": _obs(empty, 100)})
    assert np.isnan(t.obs["q"]).all() and np.isnan(t.obs["p"]).all()
    assert t.obs["q"].shape == (3, 4) and t.obs["p"].shape == (3, 3)
    marker = PoseSeries(ticks, np.zeros((3, 3)), np.tile([0.0, 0.0, 0.0, 1.0], (3, 1)))
    rel, dropped = relative_pose(marker, empty, 100)
    assert len(rel) == 0 and dropped == 3


def test_held_reference_is_pandas_forward_fill() -> None:
    """θref held over gaps (pipeline.inputs._held) against pandas' ffill: leading NaN stay NaN,
    a gap takes the last value before it, per column."""
    import pandas as pd

    from deflect_cli.pipeline.inputs import _held

    rng = np.random.default_rng(0)
    a = rng.normal(size=(200, 4))
    a[rng.random(a.shape) < 0.3] = np.nan
    a[:5, 2] = np.nan
    a[:, 3] = np.nan
    a[7, 0] = -0.0
    want = pd.DataFrame(a).ffill().to_numpy()
    np.testing.assert_array_equal(_held(a), want)
    assert np.signbit(_held(a)[7, 0]) == np.signbit(want[7, 0])
    assert _held(np.zeros((0, 3))).shape == (0, 3)
