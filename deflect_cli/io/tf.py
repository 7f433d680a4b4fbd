"""Transforms on ``tf2_msgs/TFMessage`` topics (``/tf``, ``/tf_static``): every edge stored, and
a chain of edges composed into one pose stream from a parent frame to a child frame.

Each edge is cleaned on its own (:func:`~.decode.clean`); static edges take their last valid
value; the chain's stamps are those of its busiest dynamic edge, where every other dynamic edge
contributes its latest value at or before that stamp (no interpolation).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from .. import quat
from ..errors import TopicError
from ..series import PoseSeries, StreamCounts
from .decode import clean, pose_reason, strip_frame, unit_quat

if TYPE_CHECKING:
    from .reader import StreamRequest

__all__ = ["TfStore", "tf_chain"]


@dataclass
class _Edge:
    t_header: list[int] = field(default_factory=list)
    t_log: list[int] = field(default_factory=list)
    vals: list[tuple[float, ...]] = field(default_factory=list)
    static: bool = False


class TfStore:
    """Every transform seen on TFMessage topics, per (parent, child) edge."""

    def __init__(self) -> None:
        self.edges: dict[tuple[str, str], _Edge] = {}

    def add(self, topic: str, log_ns: int, m: Any) -> None:
        static = topic.rstrip("/").endswith("tf_static")
        for tr in m.transforms:
            key = (strip_frame(tr.header.frame_id), strip_frame(tr.child_frame_id))
            e = self.edges.get(key)
            if e is None:
                e = self.edges[key] = _Edge(static=static)
            st = tr.header.stamp
            e.t_header.append(int(st.sec) * 1_000_000_000 + int(st.nanosec))
            e.t_log.append(log_ns)
            p, q = tr.transform.translation, tr.transform.rotation
            e.vals.append((p.x, p.y, p.z, q.x, q.y, q.z, q.w))




def tf_chain(store: TfStore, req: StreamRequest, counts: StreamCounts) -> PoseSeries:
    """The pose of ``req.child_frame`` in ``req.parent_frame`` (or the child's first parent)
    from the stored edges; drops counted in ``counts``."""
    child = strip_frame(req.child_frame or "")
    if not child:
        raise TopicError(f"topic {req.topic}: a tf stream needs child_frame (and parent_frame)")
    frames = sorted({f for e in store.edges for f in e})
    if req.parent_frame is None:
        parents = [p for (p, c) in store.edges if c == child]
        if not parents:
            raise TopicError(
                f"topic {req.topic}: no transform to frame {child!r}; frames: {', '.join(frames)}"
            )
        parent = parents[0]
    else:
        parent = strip_frame(req.parent_frame)
    path = _frame_path(store, parent, child)
    if path is None:
        raise TopicError(
            f"topic {req.topic}: no chain of transforms from {parent!r} to {child!r}; "
            f"frames: {', '.join(frames) or '(none)'}"
        )
    # each edge cleaned on its own; dynamic edges give the output stamps
    segs: list[tuple[bool, np.ndarray, np.ndarray, bool]] = []  # static, t, vals(7), inverse
    for key, inverse in path:
        e = store.edges[key]
        t_src = e.t_header if req.time_source == "header" else e.t_log
        t = np.asarray(t_src, dtype=np.int64)
        vals = np.asarray(e.vals, dtype=np.float64).reshape(-1, 7)
        reasons = [pose_reason(tuple(v)) for v in vals]
        if e.static:
            good = [i for i, r in enumerate(reasons) if not r]
            if not good:
                raise TopicError(f"topic {req.topic}: static transform {key} has no valid value")
            segs.append((True, t[good[-1:]], vals[good[-1:]], inverse))
            continue
        c = StreamCounts()
        idx = clean(t, vals, reasons, c)
        for r, k in c.dropped.items():
            counts.drop(r, k)
        segs.append((False, t[idx], vals[idx], inverse))
    dyn = [s for s in segs if not s[0]]
    if not dyn:
        stamps = np.asarray([max(int(s[1][0]) for s in segs)], dtype=np.int64)
    else:
        stamps = max(dyn, key=lambda s: s[1].shape[0])[1]
    n = stamps.shape[0]
    # read = the chain's stamps plus every edge's dropped samples, so kept + dropped == read
    counts.read += n + sum(counts.dropped.values())
    P = np.zeros((n, 3))
    Q = np.tile(np.array([0.0, 0.0, 0.0, 1.0]), (n, 1))
    valid = np.ones(n, dtype=bool)
    for static, t, vals, inverse in segs:
        if static:
            j = np.zeros(n, dtype=np.int64)
        else:
            j = np.searchsorted(t, stamps, side="right") - 1
            valid &= j >= 0
            j = np.maximum(j, 0)
        p, q = vals[j, :3], unit_quat(vals[j, 3:])
        if inverse:
            q = quat.conj(q)
            p = -quat.rotate(q, p)
        P = P + quat.rotate(Q, p)
        Q = quat.mul(Q, q)
    counts.drop("no_transform", int(np.count_nonzero(~valid)))
    counts.kept += int(np.count_nonzero(valid))
    return PoseSeries(stamps[valid], P[valid], Q[valid])


def _frame_path(
    store: TfStore, parent: str, child: str
) -> list[tuple[tuple[str, str], bool]] | None:
    """Edges (key, inverse) from ``parent`` to ``child``, breadth first."""
    adj: dict[str, list[tuple[str, tuple[str, str], bool]]] = {}
    for p, c in store.edges:
        adj.setdefault(p, []).append((c, (p, c), False))
        adj.setdefault(c, []).append((p, (p, c), True))
    if parent not in adj or child not in adj:
        return None
    prev: dict[str, tuple[str, tuple[str, str], bool] | None] = {parent: None}
    todo = deque([parent])
    while todo:
        f = todo.popleft()
        if f == child:
            break
        for nxt, key, inv in sorted(adj[f]):
            if nxt not in prev:
                prev[nxt] = (f, key, inv)
                todo.append(nxt)
    if child not in prev:
        return None
    out: list[tuple[tuple[str, str], bool]] = []
    f = child
    while (step := prev[f]) is not None:
        out.append((step[1], step[2]))
        f = step[0]
    return out[::-1]


