"""Transforms on ``tf2_msgs/TFMessage`` topics (``/tf``, ``/tf_static``): every edge stored, and
a chain of edges composed into one pose stream from a parent frame to a child frame.

Each edge is cleaned on its own (:func:`~.decode.clean`), in the recording's order (bulk blocks
carry each message's rank); static edges take their last valid value; the chain's stamps are
those of its busiest dynamic edge, where every other dynamic edge contributes its latest value
at or before that stamp (no interpolation).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from .. import quat
from ..errors import TopicError
from ..series import PoseSeries, StreamCounts
from .decode import clean, pose_reasons, strip_frame, unit_quat

if TYPE_CHECKING:
    from .reader import StreamRequest

__all__ = ["TfStore", "tf_chain"]


@dataclass
class _Edge:
    """One (parent, child) edge's transforms: header and log times, values (x, y, z, qx, qy,
    qz, qw), and where each came from (topic, message index in that topic, transform index in
    the message) to restore the recording's order; per message in lists, per bulk block in
    array parts."""

    rows: list[tuple[int, int, tuple[float, ...], str, int, int]] = field(default_factory=list)
    parts: list[tuple[np.ndarray, ...]] = field(default_factory=list)
    static: bool = False

    def arrays(self, ranks: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(header times, log times, values (n, 7)), in the recording's order."""
        parts = list(self.parts)
        if self.rows:
            th, tl, v, tp, mg, sb = zip(*self.rows, strict=True)
            parts.insert(0, (np.asarray(th, np.int64), np.asarray(tl, np.int64),
                             np.asarray(v, np.float64).reshape(-1, 7), np.asarray(tp, object),
                             np.asarray(mg, np.int64), np.asarray(sb, np.int64)))
        if not parts:
            e = np.zeros(0, np.int64)
            return e, e, np.zeros((0, 7))
        th_a, tl_a, vals, topic, msg, sub = (np.concatenate(c) for c in zip(*parts, strict=True))
        topics = [str(x) for x in dict.fromkeys(topic.tolist())]
        if any(x in ranks for x in topics):
            rank = msg.copy()
            for x in topics:
                if x in ranks:
                    sel = topic == x
                    rank[sel] = ranks[x][msg[sel]]
            order = np.lexsort((sub, rank))
            th_a, tl_a, vals = th_a[order], tl_a[order], vals[order]
        return th_a, tl_a, vals


class TfStore:
    """Every transform seen on TFMessage topics, per (parent, child) edge."""

    def __init__(self) -> None:
        self.edges: dict[tuple[str, str], _Edge] = {}
        self.messages: dict[str, int] = {}  # per topic, messages taken so far
        self.undecodable: dict[str, int] = {}
        #: per topic, the rank of each message in the recording's order (bulk blocks may come
        #: out of it); absent: messages came in that order
        self.ranks: dict[str, np.ndarray] = {}

    def _edge(self, topic: str, parent: str, child: str) -> _Edge:
        key = (strip_frame(parent), strip_frame(child))
        e = self.edges.get(key)
        if e is None:
            e = self.edges[key] = _Edge(static=topic.rstrip("/").endswith("tf_static"))
        return e

    def add(self, topic: str, log_ns: int, m: Any) -> None:
        k = self.messages.get(topic, 0)
        self.messages[topic] = k + 1
        for j, tr in enumerate(m.transforms):
            e = self._edge(topic, tr.header.frame_id, tr.child_frame_id)
            st = tr.header.stamp
            p, q = tr.transform.translation, tr.transform.rotation
            e.rows.append((int(st.sec) * 1_000_000_000 + int(st.nanosec), log_ns,
                           (p.x, p.y, p.z, q.x, q.y, q.z, q.w), topic, k, j))

    def add_bulk(self, topic: str, table: Any, log_ns: np.ndarray) -> None:
        """A :class:`~.bulk.TFTable` of a block of ``topic``'s messages, with their log times;
        messages not ``ok`` are counted as undecodable."""
        base = self.messages.get(topic, 0)
        n = len(table)
        self.messages[topic] = base + n
        self.undecodable[topic] = (self.undecodable.get(topic, 0)
                                   + int(np.count_nonzero(~np.asarray(table.ok))))
        if table.msg.shape[0] == 0:
            return
        msg = np.asarray(table.msg, dtype=np.int64)
        first = np.concatenate([[0], np.cumsum(table.count)[:-1]]) if n else np.zeros(0, int)
        sub = np.arange(msg.shape[0]) - first[msg]
        vals = np.concatenate([table.translation, table.rotation], axis=1)
        pairs, inv = np.unique(np.stack([table.frame_id, table.child_frame_id], axis=1),
                               axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        for g, (f, c) in enumerate(pairs.tolist()):
            sel = np.flatnonzero(inv == g)
            e = self._edge(topic, table.frames[f], table.frames[c])
            e.parts.append((np.asarray(table.stamp_ns)[sel], np.asarray(log_ns)[msg[sel]],
                            vals[sel], np.full(sel.shape[0], topic, dtype=object),
                            base + msg[sel], sub[sel]))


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
        th, tl, vals = e.arrays(store.ranks)
        t = th if req.time_source == "header" else tl
        reasons = pose_reasons(vals)
        if e.static:
            good = np.flatnonzero(reasons == 0)
            if not good.size:
                raise TopicError(f"topic {req.topic}: static transform {key} has no valid value")
            segs.append((True, t[good[-1:]], vals[good[-1:]], inverse))
            continue
        c = StreamCounts()
        header = req.time_source == "header"
        idx = clean(t, vals, reasons, c, t_header=th if header else None,
                    t_log=tl if header else None)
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


