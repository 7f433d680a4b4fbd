"""Fast raw message sources: the serialised bytes and log times of chosen topics, per topic.

Role: feed :func:`deflect_cli.io.bulk.decode_bulk` without a Python object per message. Each
format is read with its own direct path, giving exactly the messages and log times that rosbags'
``AnyReader.messages()`` gives, in the same order per topic:

* ROS1 ``.bag``: the index records (per chunk and connection: time, offset) are read with numpy,
  the chunks (none, lz4, bz2) decompressed once each and the message records located by a
  compiled loop. Order: rosbags' — per connection stable-sorted by time over the index order,
  connections merged by time (ties: connection order).
* MCAP (bare ``.mcap`` or a ROS2 bag's storage): the summary's chunk indexes (or, without them,
  a linear scan as rosbags does), each chunk decompressed (zstd, lz4) and CRC-checked, its records
  scanned by a compiled loop. Order: by log time, ties in file order.
* ROS2 sqlite3: the ``messages`` table's b-tree pages read straight from the file (overflow
  pages followed) when it has rosbag2's layout and no WAL or journal file; rows ordered as
  rosbags' query returns them (``ORDER BY timestamp`` scans ``timestamp_idx``: by timestamp,
  then rowid). Otherwise rosbags' own query through the same SQLite engine (``apsw``, which
  rosbags uses; ``sqlite3`` when it is absent).

Hand-written because rosbags' raw iteration (``AnyReader.messages()`` without deserialising) runs
at 50k (ROS1), 80–100k (MCAP) and 150k (sqlite3) messages/s here, below the reader's target:
it handles each record in Python; and even a bare ``SELECT`` of the rows costs ~1.5 s of CPU per
318k messages, only for the Python objects of the rows.

API: :func:`read_raw` ``(path, topics) -> dict[topic, RawTopic]``. A recording this module
cannot read (a compressed ROS2 bag, an unindexed ROS1 bag, a damaged file) raises
:class:`RawSourceError`; the caller then falls back to rosbags.

Conventions: log times int64 ns; message bytes in one uint8 buffer per call, shared by the topics
(:class:`deflect_cli.io.bulk.Packed`, spans in the topic's message order).
"""

from __future__ import annotations

import bz2
import mmap
import re
import struct
import zlib
from collections.abc import Callable, Collection, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numba
import numpy as np
from numpy.typing import NDArray

from .bulk import Packed

__all__ = ["RawRecording", "RawSourceError", "RawTopic", "Sink", "open_raw", "read_raw"]

I64 = NDArray[np.int64]
U8 = NDArray[np.uint8]

BAG_MAGIC = b"#ROSBAG V2.0\n"
MCAP_MAGIC = b"\x89MCAP0\r\n"


class RawSourceError(Exception):
    """The recording cannot be read by the fast path (use rosbags instead)."""


@dataclass(frozen=True)
class RawTopic:
    """The raw messages of one topic.

    topic : topic name (as rosbags gives it)
    msgtype : ``pkg/msg/Type``
    ros1 : ROS1 serialisation (else CDR)
    log_ns : (N,) int64 log (record) times
    data : the N messages' bytes
    """

    topic: str
    msgtype: str
    ros1: bool
    log_ns: I64
    data: Packed

    def __len__(self) -> int:
        return int(self.log_ns.shape[0])


def _unpack(fmt: str, buf: U8, p: int) -> tuple[Any, ...]:
    return struct.unpack_from(fmt, buf.data, p)


def _norm_type(name: str) -> str:
    parts = name.split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return name


def _map(path: Path) -> U8:
    """The file as a read-only uint8 array, memory-mapped (unmapped when the last view goes)."""
    with path.open("rb") as f:
        if path.stat().st_size == 0:
            return np.zeros(0, np.uint8)
        mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    return np.frombuffer(mm, dtype=np.uint8)


def _is_view_of(a: U8, buf: U8) -> bool:
    base: Any = a
    while isinstance(base, np.ndarray):
        if base is buf:
            return True
        base = base.base
    return False


def _root(a: U8) -> tuple[U8, int]:
    """(the array ``a`` is a view of, offset of ``a`` in it): a mapped file, an arena of
    chunks; or (a, 0)."""
    base: Any = a
    while isinstance(base.base, np.ndarray):
        base = base.base
    if base is not a:
        return base, int(a.ctypes.data - base.ctypes.data)
    return a, 0


def _release_view(a: U8) -> None:
    """:func:`_release` for a view into a mapped file (anything else: nothing to do)."""
    base: Any = a
    while isinstance(base.base, np.ndarray):
        base = base.base
    if _mapping(base) is not None:
        _release(base, int(a.ctypes.data - base.ctypes.data), int(a.nbytes))


def _mapping(buf: U8) -> mmap.mmap | None:
    """The mmap under an array made by :func:`_map` (numpy holds it through a memoryview)."""
    mm = buf.base
    if isinstance(mm, memoryview):
        mm = mm.obj
    return mm if isinstance(mm, mmap.mmap) else None


def _release(buf: U8, start: int, size: int) -> None:
    """Drop the mapped pages of ``buf[start:start + size]`` from this process's memory (the file
    stays in the page cache; a later access reads it again), so that a streamed read does not
    keep the whole file resident."""
    mm = _mapping(buf)
    if mm is None or not hasattr(mm, "madvise"):
        return
    page = mmap.PAGESIZE
    lo = (start // page) * page
    hi = ((start + size) // page) * page  # whole pages only: the next block may share one
    if hi > lo:
        try:
            mm.madvise(mmap.MADV_DONTNEED, lo, hi - lo)
        except (OSError, ValueError, AttributeError):
            pass


@numba.njit(cache=True)
def _gather(src, starts, sizes, dst, at):  # type: ignore[no-untyped-def]
    """Copy spans src[starts[i]:+sizes[i]] to dst from ``at`` on; their new starts."""
    out = np.empty(starts.shape[0], np.int64)
    for i in range(starts.shape[0]):
        s = starts[i]
        n = sizes[i]
        out[i] = at
        dst[at:at + n] = src[s:s + n]
        at += n
    return out


#: messages handed to a sink at once (at least; a block is never split)
BATCH = 32768

#: where streamed messages go: (topic, msgtype, ros1, its messages of one block, their log times)
Sink = Callable[[str, str, bool, Packed, I64], None]


class _Collector:
    """Message spans gathered, chunk by chunk, into one compact buffer, with sort keys; or,
    with a ``sink``, handed on block by block (nothing kept but the sort keys)."""

    def __init__(self, sink: Sink | None = None) -> None:
        self.parts: list[U8] = []
        self.total = 0
        self.cols: list[tuple[I64, ...]] = []  # per block: topic, group, time, rank, start, size
        self.sink = sink
        #: (topic, msgtype, ros1) by topic index; the format's fill sets it before any block
        self.topics: list[tuple[str, str, bool]] = []
        self._pending: list[tuple[U8, I64, I64, I64, I64]] = []
        self._pending_n = 0
        self._dense = False

    def add(self, src: U8, starts: I64, sizes: I64, key: I64, time: I64, group: int = 0,
            rank: I64 | int = 0, chunk: bool = False) -> None:
        """Copy the spans of ``src`` (one block of messages) into the buffer; a decompressed
        ``chunk`` of which most is wanted is kept whole instead."""
        if starts.shape[0] == 0:
            return
        total = int(sizes.sum())
        if self.sink is not None:
            self._dense = chunk and 2 * total >= src.shape[0]
            self.append(src, starts, sizes, key, time, group, rank)
            return
        if chunk and 2 * total >= src.shape[0]:
            self.append(src, starts, sizes, key, time, group, rank)  # no copy
            return
        dst = np.empty(total, dtype=np.uint8)
        new = _gather(src, starts.astype(np.int64), sizes.astype(np.int64), dst, 0)
        self.append(dst, new, sizes, key, time, group, rank)

    def append(self, buf: U8, starts: I64, sizes: I64, key: I64, time: I64, group: int = 0,
               rank: I64 | int = 0) -> None:
        """Take ``buf`` as it is, with message spans ``starts``/``sizes`` into it."""
        n = starts.shape[0]
        key = key.astype(np.int64)
        time = time.astype(np.int64)
        ranks = (np.broadcast_to(np.int64(rank), (n,)).copy() if np.ndim(rank) == 0
                 else np.asarray(rank, dtype=np.int64))
        if self.sink is not None:
            if n == 0:
                return
            self.cols.append((key, np.full(n, group, dtype=np.int64), time, ranks))
            self._pend(buf, starts.astype(np.int64), sizes.astype(np.int64), key, time)
            return
        self.parts.append(buf)
        self.cols.append((key, np.full(n, group, dtype=np.int64), time, ranks,
                          starts.astype(np.int64) + self.total, sizes.astype(np.int64)))
        self.total += buf.shape[0]

    def _pend(self, buf: U8, starts: I64, sizes: I64, key: I64, time: I64) -> None:
        """Queue a block; hand the queue on once it holds :data:`BATCH` messages (small chunks
        would cost a decoding call each). A block that is mostly wanted messages (a decompressed
        chunk) is kept whole, any other has its messages copied out."""
        dense, self._dense = self._dense, False
        if not dense:
            if not self._pending and starts.shape[0] >= BATCH:  # a batch by itself: no copy
                self._pending.append((buf, starts, sizes, key, time))
                self.flush()
                return
            dst = np.empty(int(sizes.sum()), dtype=np.uint8)
            starts = _gather(buf, starts, sizes, dst, 0)
            buf = dst
        self._pending.append((buf, starts, sizes, key, time))
        self._pending_n += starts.shape[0]
        if self._pending_n >= BATCH:
            self.flush()

    def flush(self) -> None:
        """Hand on every queued message (sink mode: a full batch, the end of the read)."""
        q, self._pending, self._pending_n = self._pending, [], 0
        if not q:
            return
        assert self.sink is not None
        if len(q) == 1:
            buf, starts, sizes, key, time = q[0]
        else:  # one buffer for the batch
            roots = [_root(x[0]) for x in q]
            if all(r[0] is roots[0][0] for r in roots):  # views of one buffer: no copy
                buf = roots[0][0]
                offs = [r[1] for r in roots]
            else:
                offs = np.cumsum([0] + [x[0].shape[0] for x in q[:-1]]).tolist()
                buf = np.concatenate([x[0] for x in q])
            starts = np.concatenate([x[1] + o for x, o in zip(q, offs, strict=True)])
            sizes = np.concatenate([x[2] for x in q])
            key = np.concatenate([x[3] for x in q])
            time = np.concatenate([x[4] for x in q])
        counts = np.bincount(key)
        one = int(np.count_nonzero(counts)) == 1
        for k in np.flatnonzero(counts).tolist():
            sel = slice(None) if one else key == k
            self.sink(*self.topics[k], Packed(buf, starts[sel], sizes[sel]), time[sel])
        for x in q:  # pages of the file these blocks were views of: read, let them go
            _release_view(x[0])

    def _order(self, by_time: bool) -> tuple[I64, I64, list[I64]]:
        """(topic key, the final order of all rows, the columns) over every block so far."""
        if self.cols:
            cols = [np.concatenate(c) for c in zip(*self.cols, strict=True)]
        else:
            cols = [np.zeros(0, np.int64) for _ in range(4 if self.sink else 6)]
        key, group, time, rank = cols[:4]
        order = np.argsort(key, kind="stable")
        by = (group, time, rank) if by_time else (group, rank)
        if not _in_order(key[order], *(c[order] for c in by)):
            seq = np.arange(key.shape[0])
            order = np.lexsort((seq, *by[::-1], key))
        return key, order, cols

    def finish(self, topics: list[tuple[str, str, bool]], by_time: bool) -> dict[str, RawTopic]:
        """Per topic, ordered by (group, time, rank, arrival) or, without ``by_time``, by
        (group, rank, arrival)."""
        buf = np.concatenate(self.parts) if self.parts else np.zeros(0, np.uint8)
        self.parts = []
        key, order, cols = self._order(by_time)
        time, start, size = cols[2], cols[4], cols[5]
        key, time, start, size = key[order], time[order], start[order], size[order]
        bounds = np.searchsorted(key, np.arange(len(topics) + 1))
        out: dict[str, RawTopic] = {}
        for k, (topic, msgtype, ros1) in enumerate(topics):
            a, b = bounds[k], bounds[k + 1]
            out[topic] = RawTopic(topic, msgtype, ros1, time[a:b].copy(),
                                  Packed(buf, start[a:b].copy(), size[a:b].copy()))
        return out

    def ranks(self, topics: list[tuple[str, str, bool]], by_time: bool) -> dict[str, I64]:
        """Sink mode: per topic, the rank of each delivered message (in delivery order) in the
        order :meth:`finish` would give (rosbags' order)."""
        if self.cols:
            key, group, time, rank = (np.concatenate(c) for c in zip(*self.cols, strict=True))
        else:
            key = group = time = rank = np.zeros(0, np.int64)
        out: dict[str, I64] = {}
        for k, (topic, _mt, _r1) in enumerate(topics):
            rows = np.flatnonzero(key == k)  # in delivery order
            by = (group[rows], time[rows], rank[rows]) if by_time else (group[rows], rank[rows])
            n = rows.shape[0]
            if _in_order(np.zeros(n, np.int64), *by):
                out[topic] = np.arange(n, dtype=np.int64)
                continue
            order = np.lexsort((np.arange(n), *by[::-1]))
            r = np.empty(n, dtype=np.int64)
            r[order] = np.arange(n)
            out[topic] = r
        return out


def _in_order(key: I64, *cols: I64) -> bool:
    """Whether rows are sorted by ``cols`` (lexicographically) within each run of equal key."""
    if key.shape[0] < 2:
        return True
    same = key[1:] == key[:-1]
    undecided = same.copy()
    for c in cols:
        d = c[1:] - c[:-1]
        if (undecided & (d < 0)).any():
            return False
        undecided &= d == 0
    return True


# --------------------------------------------------------------------------------------------
# ROS1 bags


def _bag_fields(buf: U8, p: int, end: int) -> tuple[dict[bytes, bytes], int]:
    """The header record at ``p`` (``uint32 len`` then ``uint32 len, name=value`` fields) and
    the position after it."""
    if p + 4 > end:
        raise RawSourceError("truncated record header")
    (hlen,) = _unpack("<I", buf, p)
    q, stop = p + 4, p + 4 + hlen
    if stop > end:
        raise RawSourceError("truncated record header")
    fields: dict[bytes, bytes] = {}
    while q < stop:
        (flen,) = _unpack("<I", buf, q)
        item = buf[q + 4:q + 4 + flen].tobytes()
        if q + 4 + flen > stop or b"=" not in item:
            raise RawSourceError("bad record header field")
        name, _, value = item.partition(b"=")
        fields[name] = value
        q += 4 + flen
    return fields, stop


def _bag_record(buf: U8, p: int, end: int) -> tuple[dict[bytes, bytes], int, int, int]:
    """(header fields, data start, data size, next position) of the record at ``p``."""
    fields, q = _bag_fields(buf, p, end)
    if q + 4 > end:
        raise RawSourceError("truncated record")
    (dlen,) = _unpack("<I", buf, q)
    if q + 4 + dlen > end:
        raise RawSourceError("truncated record data")
    return fields, q + 4, dlen, q + 4 + dlen


def _u32(v: bytes) -> int:
    return int(struct.unpack("<I", v)[0])


def _u64(v: bytes) -> int:
    return int(struct.unpack("<Q", v)[0])


@numba.njit(cache=True)
def _bag_msgs(c, offs):  # type: ignore[no-untyped-def]
    """For each index offset into the decompressed chunk ``c``: (data start, size, conn, sec,
    nsec) of the message record there, skipping connection records as rosbags does; start -1
    where the record is not a message."""
    n = offs.shape[0]
    out = np.full((n, 5), -1, np.int64)
    end = c.shape[0]
    for i in range(n):
        p = offs[i]
        while True:
            if p < 0 or p + 4 > end:
                break
            hlen = (np.int64(c[p]) | (np.int64(c[p + 1]) << 8) | (np.int64(c[p + 2]) << 16)
                    | (np.int64(c[p + 3]) << 24))
            q = p + 4
            stop = q + hlen
            if stop + 4 > end:
                break
            op = -1
            conn = -1
            sec = -1
            nsec = -1
            while q + 4 <= stop:
                flen = (np.int64(c[q]) | (np.int64(c[q + 1]) << 8) | (np.int64(c[q + 2]) << 16)
                        | (np.int64(c[q + 3]) << 24))
                f = q + 4
                if f + flen > stop:
                    break
                if flen == 4 and c[f] == 111 and c[f + 1] == 112 and c[f + 2] == 61:  # op=
                    op = c[f + 3]
                elif flen == 9 and c[f] == 99 and c[f + 1] == 111 and c[f + 2] == 110 \
                        and c[f + 3] == 110 and c[f + 4] == 61:  # conn=
                    conn = (np.int64(c[f + 5]) | (np.int64(c[f + 6]) << 8)
                            | (np.int64(c[f + 7]) << 16) | (np.int64(c[f + 8]) << 24))
                elif flen == 13 and c[f] == 116 and c[f + 1] == 105 and c[f + 2] == 109 \
                        and c[f + 3] == 101 and c[f + 4] == 61:  # time=
                    sec = (np.int64(c[f + 5]) | (np.int64(c[f + 6]) << 8)
                           | (np.int64(c[f + 7]) << 16) | (np.int64(c[f + 8]) << 24))
                    nsec = (np.int64(c[f + 9]) | (np.int64(c[f + 10]) << 8)
                            | (np.int64(c[f + 11]) << 16) | (np.int64(c[f + 12]) << 24))
                q = f + flen
            dlen = (np.int64(c[stop]) | (np.int64(c[stop + 1]) << 8)
                    | (np.int64(c[stop + 2]) << 16) | (np.int64(c[stop + 3]) << 24))
            if stop + 4 + dlen > end:
                break
            if op == 7:  # a connection record before the message: skip it
                p = stop + 4 + dlen
                continue
            if op == 2:
                out[i, 0] = stop + 4
                out[i, 1] = dlen
                out[i, 2] = conn
                out[i, 3] = sec
                out[i, 4] = nsec
            break
    return out


_IDX_DTYPE = np.dtype([("sec", "<u4"), ("nsec", "<u4"), ("off", "<u4")])


def _decompress_bag(kind: bytes, data: U8) -> U8:
    """A chunk's records (a view of ``data`` when it is not compressed)."""
    if kind == b"none":
        return data
    try:
        if kind == b"lz4":
            import lz4.frame

            return np.frombuffer(lz4.frame.decompress(data.data), dtype=np.uint8)
        if kind == b"bz2":
            return np.frombuffer(bz2.decompress(data.data), dtype=np.uint8)
    except Exception as err:  # the decompressors' own error classes: a damaged chunk
        raise RawSourceError(f"chunk does not decompress ({type(err).__name__}: {err})") from err
    raise RawSourceError(f"chunk compression {kind.decode(errors='replace')!r} unsupported")


def _normalize_topic(name: str) -> str:
    """rosbags' normalisation of ROS1 topic names."""
    return f'{"/" * (name[:1] == "/")}{"/".join(x for x in name.split("/") if x)}'


class _BagPlan:
    """A ROS1 bag's index (connections, chunk infos), read once; :meth:`fill` reads chunks."""

    def __init__(self, buf: U8) -> None:
        end = buf.shape[0]
        if buf[:13].tobytes() != BAG_MAGIC:
            raise RawSourceError("not a ROS1 bag v2.0")
        fields, _, _, _ = _bag_record(buf, 13, end)
        if fields.get(b"op") != b"\x03":
            raise RawSourceError("no bag header record")
        index_pos = _u64(fields[b"index_pos"])
        conn_count = _u32(fields[b"conn_count"])
        chunk_count = _u32(fields[b"chunk_count"])
        if b"encryptor" in fields and fields[b"encryptor"]:
            raise RawSourceError("encrypted bag")
        if index_pos == 0:
            raise RawSourceError("bag is not indexed")
        # connections then chunk infos, at index_pos
        p = index_pos
        self.conns: list[tuple[int, str, str]] = []  # id, topic, type
        self.definitions: dict[str, tuple[str, str]] = {}
        self.md5: dict[str, str] = {}
        for _ in range(conn_count):
            f, ds, dl, p = _bag_record(buf, p, end)
            if f.get(b"op") != b"\x07":
                raise RawSourceError("expected a connection record")
            inner, _ = _bag_fields_block(buf, ds, ds + dl)
            topic = _normalize_topic(f[b"topic"].decode())
            self.conns.append((_u32(f[b"conn"]), topic, _norm_type(inner[b"type"].decode())))
            self.definitions.setdefault(topic, (
                "ros1msg", inner.get(b"message_definition", b"").decode(errors="replace")))
            self.md5.setdefault(topic, inner.get(b"md5sum", b"").decode(errors="replace"))
        self.chunk_pos: list[int] = []
        self.chunk_conns: list[int] = []
        self.message_count = 0
        for _ in range(chunk_count):
            f, ds, dl, p = _bag_record(buf, p, end)
            if f.get(b"op") != b"\x06" or _u32(f[b"ver"]) != 1:
                raise RawSourceError("expected a chunk info record (version 1)")
            self.chunk_pos.append(_u64(f[b"chunk_pos"]))
            self.chunk_conns.append(_u32(f[b"count"]))
            if dl != 8 * self.chunk_conns[-1]:
                raise RawSourceError("chunk info size mismatch")
            self.message_count += int(np.frombuffer(buf, "<u4", 2 * self.chunk_conns[-1],
                                                    ds)[1::2].astype(np.int64).sum())
        self.buf = buf
        self.topics: dict[str, str] = {}
        for _cid, topic, msgtype in self.conns:
            self.topics.setdefault(topic, msgtype)

    def fill(self, want: Collection[str] | None, col: _Collector
             ) -> tuple[list[tuple[str, str, bool]], bool]:
        buf, end = self.buf, self.buf.shape[0]
        # topics wanted, in the bag's connection order (rosbags' tie-break between connections)
        topic_list: list[tuple[str, str, bool]] = []
        col.topics = topic_list
        topic_of: dict[str, int] = {}
        conn_key: dict[int, tuple[int, int]] = {}  # conn id -> (topic index, rank)
        for rank, (cid, topic, msgtype) in enumerate(self.conns):
            if want is not None and topic not in want:
                continue
            if topic not in topic_of:
                topic_of[topic] = len(topic_list)
                topic_list.append((topic, msgtype, True))
            elif topic_list[topic_of[topic]][1] != msgtype:
                raise RawSourceError(f"topic {topic} has connections of different types")
            conn_key[cid] = (topic_of[topic], rank)
        for pos, ncon in zip(self.chunk_pos, self.chunk_conns, strict=True):
            f, ds, dl, q = _bag_record(buf, pos, end)
            if f.get(b"op") != b"\x05":
                raise RawSourceError("expected a chunk record")
            entries: list[tuple[int, NDArray[Any]]] = []
            for _ in range(ncon):
                fi, ids, idl, q = _bag_record(buf, q, end)
                if fi.get(b"op") != b"\x04" or _u32(fi[b"ver"]) != 1:
                    raise RawSourceError("expected an index data record (version 1)")
                cid, count = _u32(fi[b"conn"]), _u32(fi[b"count"])
                if idl != 12 * count:
                    raise RawSourceError("index data size mismatch")
                if cid in conn_key:
                    entries.append((cid, np.frombuffer(buf, _IDX_DTYPE, count, ids)))
            if not entries:
                continue
            chunk = _decompress_bag(f[b"compression"], buf[ds:ds + dl])
            offs = np.concatenate([idx["off"] for _, idx in entries]).astype(np.int64)
            t = np.concatenate([idx["sec"].astype(np.int64) * 1_000_000_000
                                + idx["nsec"].astype(np.int64) for _, idx in entries])
            recs = _bag_msgs(chunk, offs)
            if (recs[:, 0] < 0).any():
                raise RawSourceError("index points at no message record")
            if ((recs[:, 3] * 1_000_000_000 + recs[:, 4]) != t).any():
                raise RawSourceError("index time differs from the message record's")
            key = np.concatenate([np.full(idx.shape[0], conn_key[cid][0])
                                  for cid, idx in entries])
            ranks = np.concatenate([np.full(idx.shape[0], conn_key[cid][1])
                                    for cid, idx in entries])
            col.add(chunk, recs[:, 0], recs[:, 1], key, t, 0, ranks, chunk=True)
            if col.sink is not None and not _is_view_of(chunk, buf):
                _release(buf, ds, dl)  # compressed: the record itself is done with
        return topic_list, True


def _bag_fields_block(buf: U8, p: int, stop: int) -> tuple[dict[bytes, bytes], int]:
    """Fields (``uint32 len, name=value``) filling ``buf[p:stop]``."""
    fields: dict[bytes, bytes] = {}
    while p + 4 <= stop:
        (flen,) = _unpack("<I", buf, p)
        item = buf[p + 4:p + 4 + flen].tobytes()
        name, _, value = item.partition(b"=")
        fields[name] = value
        p += 4 + flen
    return fields, p


# --------------------------------------------------------------------------------------------
# MCAP


@numba.njit(cache=True)
def _mcap_scan(c, p, end):  # type: ignore[no-untyped-def]
    """Records in c[p:end]: (op, body start, body length) rows, and the position where the scan
    stopped (== end unless a record runs past it)."""
    cap = 1024
    out = np.empty((cap, 3), np.int64)
    n = 0
    while p + 9 <= end:
        op = c[p]
        ln = np.int64(0)
        for k in range(8):
            ln |= np.int64(c[p + 1 + k]) << (8 * k)
        if ln < 0 or p + 9 + ln > end:
            break
        if n == cap:
            cap *= 2
            new = np.empty((cap, 3), np.int64)
            new[:n] = out[:n]
            out = new
        out[n, 0] = op
        out[n, 1] = p + 9
        out[n, 2] = ln
        n += 1
        p += 9 + ln
    return out[:n], p


@numba.njit(cache=True)
def _mcap_msgs(c, recs):  # type: ignore[no-untyped-def]
    """For message records (op 5) among ``recs``: (channel, log time, data start, data size)."""
    m = 0
    for i in range(recs.shape[0]):
        if recs[i, 0] == 5 and recs[i, 2] >= 22:
            m += 1
    out = np.empty((m, 4), np.int64)
    j = 0
    for i in range(recs.shape[0]):
        if recs[i, 0] != 5 or recs[i, 2] < 22:
            continue
        s = recs[i, 1]
        out[j, 0] = np.int64(c[s]) | (np.int64(c[s + 1]) << 8)
        t = np.int64(0)
        for k in range(8):
            t |= np.int64(c[s + 6 + k]) << (8 * k)
        out[j, 1] = t
        out[j, 2] = s + 22
        out[j, 3] = recs[i, 2] - 22
        j += 1
    return out


def _mcap_str(b: U8, p: int) -> tuple[str, int]:
    (n,) = _unpack("<I", b, p)
    return b[p + 4:p + 4 + n].tobytes().decode(), p + 4 + n


class _Arena:
    """Decompressed chunks laid one after the other in shared buffers, so that a batch of them
    is spans of one buffer (no copy to join them); a full buffer is left to its views.

    ``on_full`` (a streamed read: the collector's flush) is called before a new buffer is
    taken: the queued messages in the full one are handed on first, so that a batch never
    spans two buffers (no copy to join it) and the full buffer is freed before the next one is
    written (one arena resident, not two: -16 MB at the peak of a read)."""

    def __init__(self, size: int = 1 << 24, on_full: Callable[[], None] | None = None) -> None:
        self.size = size
        self.buf: U8 | None = None
        self.at = 0
        self.on_full = on_full

    def take(self, n: int) -> U8:
        if self.buf is None or self.at + n > self.buf.shape[0]:
            if self.buf is not None and self.on_full is not None:
                self.on_full()
            self.buf = None  # the full one goes (once its views do) before the next is taken
            self.buf = np.empty(max(self.size, n), dtype=np.uint8)
            self.at = 0
        view = self.buf[self.at:self.at + n]
        self.at += n
        return view


def _zstd_into(data: U8, out: U8) -> int:
    """Decompress a zstd frame into ``out``; the bytes written."""
    import io

    import zstandard

    reader = zstandard.ZstdDecompressor().stream_reader(io.BytesIO(data.data))
    view, done = out.data, 0
    while done < out.shape[0]:
        k = reader.readinto(view[done:])
        if not k:
            break
        done += k
    if reader.read(1):
        return out.shape[0] + 1  # more than announced
    return done


def _mcap_decompress(kind: str, data: U8, size: int, crc: int, arena: _Arena | None = None
                     ) -> U8:
    """A chunk's records (a view of ``data`` when it is not compressed; with an ``arena``, a
    zstd chunk is decompressed into it), checked against its size and CRC."""
    try:
        if kind == "":
            raw = data
        elif kind == "zstd" and arena is not None:
            raw = arena.take(size)
            if _zstd_into(data, raw) != size:
                raise RawSourceError("chunk size mismatch")
        elif kind == "zstd":
            import zstandard

            raw = np.frombuffer(zstandard.ZstdDecompressor().decompress(
                data.data, max_output_size=size), dtype=np.uint8)
        elif kind == "lz4":
            import lz4.frame

            raw = np.frombuffer(lz4.frame.decompress(data.data), dtype=np.uint8)
        else:
            raise RawSourceError(f"chunk compression {kind!r} unsupported")
    except RawSourceError:
        raise
    except Exception as err:  # the decompressors' own error classes: a damaged chunk
        raise RawSourceError(f"chunk does not decompress ({type(err).__name__}: {err})") from err
    if raw.shape[0] != size:
        raise RawSourceError("chunk size mismatch")
    if crc and zlib.crc32(raw.data) != crc:
        raise RawSourceError("chunk checksum mismatch")
    return raw


@dataclass
class _McapMeta:
    schemas: dict[int, tuple[str, str, str]]  # id -> name, encoding, definition text
    channels: dict[int, tuple[str, int, str]]  # id -> topic, schema id, message encoding


def _mcap_meta(b: U8, recs: NDArray[np.int64], meta: _McapMeta) -> None:
    for op, s, _ln in recs.tolist():
        if op == 0x03:
            (sid,) = _unpack("<H", b, s)
            name, q = _mcap_str(b, s + 2)
            enc, q = _mcap_str(b, q)
            (dlen,) = _unpack("<I", b, q)
            text = b[q + 4:q + 4 + dlen].tobytes().decode(errors="replace")
            meta.schemas.setdefault(sid, (name, enc, text))
        elif op == 0x04:
            cid, sid = _unpack("<HH", b, s)
            topic, q = _mcap_str(b, s + 4)
            enc, _ = _mcap_str(b, q)
            meta.channels.setdefault(cid, (topic, sid, enc))


class _McapFile:
    """One MCAP file's summary (schemas, channels, chunk index, message count), read once;
    :meth:`fill` reads its chunks. Without a chunk index, a linear scan (as rosbags does)."""

    def __init__(self, path: Path) -> None:
        buf = _map(path)
        self.buf = buf
        end = buf.shape[0]
        if (end < 8 + 9 + 37 or buf[:8].tobytes() != MCAP_MAGIC
                or buf[-8:].tobytes() != MCAP_MAGIC):
            raise RawSourceError("not an MCAP file (magic), or cut short")
        footer = buf[end - 37:end].tobytes()
        if footer[0:9] != b"\x02\x14\x00\x00\x00\x00\x00\x00\x00":
            raise RawSourceError("invalid MCAP footer")
        (summary_start,) = struct.unpack_from("<Q", footer, 9)
        (hlen,) = _unpack("<Q", buf, 9)
        if buf[8] != 0x01 or 17 + hlen > end:
            raise RawSourceError("no MCAP header record")
        self.data_start = 17 + hlen
        footer_start = end - 37
        if summary_start and not self.data_start <= summary_start <= footer_start:
            raise RawSourceError("invalid MCAP summary offset")
        self.meta = _McapMeta({}, {})
        self.chunks: list[tuple[int, int, int, dict[int, int]]] = []  # start, t0, t1, counts
        self.data_end = summary_start if summary_start else footer_start
        statistics: int | None = None
        if summary_start:
            recs, _stop = _mcap_scan(buf, summary_start, footer_start)
            _mcap_meta(buf, recs, self.meta)
            for op, s, _ln in recs.tolist():
                if op == 0x08:
                    t0, t1, cstart, clen = _unpack("<QQQQ", buf, s)
                    (mlen,) = _unpack("<I", buf, s + 32)
                    ents = buf[s + 36:s + 36 + mlen].tobytes()
                    offsets = {k: v for k, v in struct.iter_unpack("<HQ", ents)}
                    (milen,) = _unpack("<Q", buf, s + 36 + mlen)
                    # rosbags counts a channel's messages in a chunk from its message index size
                    order = sorted((v, k) for k, v in offsets.items())
                    bounds = [v for v, _ in order] + [cstart + clen + milen]
                    counts = {k: (bounds[j + 1] - v - 15) // 16 for j, (v, k) in enumerate(order)
                              if bounds[j + 1] - v - 15}
                    self.chunks.append((cstart, t0, t1, counts))
                elif op == 0x0B:
                    (statistics,) = _unpack("<Q", buf, s)
        self.linear = not self.chunks
        if self.linear:  # the channels may be inside chunks: scan for them (and the count)
            self._linear(set(), _Collector(), [], {}, 0, scan_only=True)
            statistics = self._linear_count
        self.message_count = (statistics if statistics is not None
                              else sum(sum(c.values()) for *_x, c in self.chunks))

    def fill(self, want: Collection[str] | None, col: _Collector,
             topic_list: list[tuple[str, str, bool]], topic_of: dict[str, int],
             group: int) -> None:
        if self.linear:
            self._linear(want, col, topic_list, topic_of, group)
            return
        buf, end = self.buf, self.buf.shape[0]
        wanted = _mcap_channels(self.meta, want, topic_list, topic_of)
        lut = _lut(wanted)
        arena = _Arena(on_full=col.flush if col.sink is not None else None)
        for cstart, t0, t1, counts in sorted(self.chunks):
            if not any(counts.get(c, 0) for c in wanted):
                continue
            c, span = _mcap_chunk(buf, cstart, end, arena)
            recs, _stop = _mcap_scan(c, 0, c.shape[0])
            msgs = _mcap_msgs(c, recs)
            keep = (lut[msgs[:, 0]] >= 0) & (msgs[:, 1] >= t0) & (msgs[:, 1] <= t1)
            msgs = msgs[keep]
            # rosbags sorts each chunk by log time (stable) and merges chunks by (time, offset)
            col.add(c, msgs[:, 2], msgs[:, 3], lut[msgs[:, 0]], msgs[:, 1], group, cstart,
                    chunk=True)
            if col.sink is not None and c.base is not buf and not _is_view_of(c, buf):
                _release(buf, cstart, span)  # compressed: the record itself is done with

    def _linear(self, want: Collection[str] | None, col: _Collector,
                topic_list: list[tuple[str, str, bool]], topic_of: dict[str, int],
                group: int, scan_only: bool = False) -> None:
        """Every message of the data section in file order (no chunk index); as rosbags,
        refuse messages out of log-time order."""
        buf, p, end = self.buf, self.data_start, self.data_end
        recs, stop = _mcap_scan(buf, p, end)
        if stop != end:
            raise RawSourceError("damaged MCAP data section")
        meta = self.meta
        _mcap_meta(buf, recs, meta)
        blocks: list[tuple[int, U8, NDArray[np.int64]]] = [(0, buf, _mcap_msgs(buf, recs))]
        for op, s, _ln in recs.tolist():
            if op == 0x06:
                c, _span = _mcap_chunk(buf, s - 9, buf.shape[0])
                inner, _ = _mcap_scan(c, 0, c.shape[0])
                _mcap_meta(c, inner, meta)
                blocks.append((s, c, _mcap_msgs(c, inner)))
        if scan_only:
            self._linear_count = sum(int(m.shape[0]) for _, _, m in blocks)
            return
        wanted = _mcap_channels(meta, want, topic_list, topic_of)
        lut = _lut(wanted)
        ids = np.array(sorted(wanted), dtype=np.int64)
        # file position of each message: its record's for top-level ones, its chunk's otherwise
        ranks, times = [], []
        for pos, src, m in blocks:
            sel = m[np.isin(m[:, 0], ids)]
            rank = sel[:, 2] if pos == 0 else np.full(sel.shape[0], pos)
            col.add(src, sel[:, 2], sel[:, 3], lut[sel[:, 0]], sel[:, 1], group, rank)
            ranks.append(rank)
            times.append(sel[:, 1])
        r, t = np.concatenate(ranks), np.concatenate(times)
        t = t[np.argsort(r, kind="stable")]
        if (np.diff(t) < 0).any():
            raise RawSourceError("unindexed MCAP messages are not in log-time order")


def _lut(wanted: dict[int, int]) -> I64:
    lut = np.full(65536, -1, dtype=np.int64)
    for cid, k in wanted.items():
        lut[cid] = k
    return lut


def _mcap_channels(meta: _McapMeta, want: Collection[str] | None,
                   topic_list: list[tuple[str, str, bool]], topic_of: dict[str, int]
                   ) -> dict[int, int]:
    """Channel id -> topic index, for the wanted topics."""
    out: dict[int, int] = {}
    for cid, (topic, sid, enc) in sorted(meta.channels.items()):
        if want is not None and topic not in want:
            continue
        if enc not in ("cdr", "ros1"):
            raise RawSourceError(f"topic {topic}: message encoding {enc!r} unsupported")
        name = meta.schemas.get(sid, ("__schemaless__", "", ""))[0]
        msgtype = _norm_type(name)
        if topic not in topic_of:
            topic_of[topic] = len(topic_list)
            topic_list.append((topic, msgtype, enc == "ros1"))
        elif topic_list[topic_of[topic]][1:] != (msgtype, enc == "ros1"):
            raise RawSourceError(f"topic {topic} has channels of different types")
        out[cid] = topic_of[topic]
    return out


def _mcap_chunk(buf: U8, p: int, end: int, arena: _Arena | None = None) -> tuple[U8, int]:
    """The decompressed records of the chunk record at ``p``, and the record's size."""
    if p + 9 + 40 > end or buf[p] != 0x06:
        raise RawSourceError("chunk index points at no chunk")
    (ln,) = _unpack("<Q", buf, p + 1)
    s = p + 9
    if s + ln > end:
        raise RawSourceError("chunk runs past the end of the file")
    _t0, _t1, usize, crc = _unpack("<QQQI", buf, s)
    kind, q = _mcap_str(buf, s + 28)
    (csize,) = _unpack("<Q", buf, q)
    if q + 8 + csize > s + ln:
        raise RawSourceError("compressed data exceeds its chunk record")
    return _mcap_decompress(kind, buf[q + 8:q + 8 + csize], usize, crc, arena), 9 + ln


class _McapPlan:
    """The MCAP files of a recording (a bare file, or a ROS2 bag's storage), concatenated as
    rosbags' directory reader does; within a file, log-time order."""

    def __init__(self, files: list[Path]) -> None:
        self.files = [_McapFile(f) for f in files]
        self.topics: dict[str, str] = {}
        self.definitions: dict[str, tuple[str, str]] = {}
        for f in self.files:
            for _cid, (topic, sid, _enc) in sorted(f.meta.channels.items()):
                name, enc, text = f.meta.schemas.get(sid, ("__schemaless__", "", ""))
                self.topics.setdefault(topic, _norm_type(name))
                self.definitions.setdefault(topic, (enc, text))
        self.message_count = sum(f.message_count for f in self.files)

    def fill(self, want: Collection[str] | None, col: _Collector
             ) -> tuple[list[tuple[str, str, bool]], bool]:
        topic_list: list[tuple[str, str, bool]] = []
        col.topics = topic_list
        topic_of: dict[str, int] = {}
        for group, f in enumerate(self.files):
            f.fill(want, col, topic_list, topic_of, group)
        return topic_list, True


# --------------------------------------------------------------------------------------------
# ROS2 sqlite3


@numba.njit(cache=True, inline="always")
def _be(b, p, n):  # type: ignore[no-untyped-def]
    v = np.int64(0)
    for k in range(n):
        v = (v << 8) | np.int64(b[p + k])
    return v


@numba.njit(cache=True, inline="always")
def _varint(b, p):  # type: ignore[no-untyped-def]
    """(value, next position) of the SQLite varint at ``p``."""
    v = np.int64(0)
    for k in range(8):
        c = np.int64(b[p + k])
        v = (v << 7) | (c & 0x7F)
        if c < 0x80:
            return v, p + k + 1
    return (v << 8) | np.int64(b[p + 8]), p + 9


@numba.njit(cache=True)
def _sqlite_int(b, p, st):  # type: ignore[no-untyped-def]
    """(value, size) of an integer column of serial type ``st`` at ``p``; size -1 if not one."""
    if st == 8:
        return np.int64(0), 0
    if st == 9:
        return np.int64(1), 0
    if st < 1 or st > 6:
        return np.int64(0), -1
    n = (0, 1, 2, 3, 4, 6, 8)[st]
    v = _be(b, p, n)
    if n < 8 and v >= (np.int64(1) << (8 * n - 1)):  # sign
        v -= np.int64(1) << (8 * n)
    return v, n


@numba.njit(cache=True)
def _sqlite_rows(b, pages, page_size, usable, leaves_only):  # type: ignore[no-untyped-def]
    """Every row under the table b-tree pages ``pages`` (the root, or leaf pages) whose
    columns are (NULL id, integer, integer, blob): rows (R, 7) of rowid, topic_id, timestamp,
    blob size, cell payload start, payload size, offset of the blob in the payload; with
    ``leaves_only``, the leaf pages reached instead (R, 7) with the page in column 0; and an
    error code (0 = fine)."""
    npages = b.shape[0] // page_size
    cap = 4096
    out = np.empty((cap, 7), np.int64)
    n = 0
    stack = np.empty(max(64, 2 * pages.shape[0]), np.int64)
    for i in range(pages.shape[0]):
        stack[i] = pages[pages.shape[0] - 1 - i]
    top = pages.shape[0]
    visits = 0
    x = usable - 35
    m = ((usable - 12) * 32) // 255 - 23
    while top:
        top -= 1
        pg = stack[top]
        visits += 1
        if pg < 1 or pg > npages or visits > npages:
            return out[:n], 1
        base = (pg - 1) * page_size
        h = base + 100 if pg == 1 else base
        kind = b[h]
        ncell = _be(b, h + 3, 2)
        if h + 12 + 2 * ncell > base + page_size:
            return out[:n], 3
        if kind == 5:  # interior table page: children, then the right-most one
            if top + ncell + 1 > stack.shape[0]:
                new = np.empty(2 * (top + ncell + 1), np.int64)
                new[:top] = stack[:top]
                stack = new
            for c in range(ncell):
                cp = base + _be(b, h + 12 + 2 * c, 2)
                stack[top] = _be(b, cp, 4)
                top += 1
            stack[top] = _be(b, h + 8, 4)
            top += 1
            continue
        if kind != 13:
            return out[:n], 2
        if leaves_only:
            if n == cap:
                cap *= 2
                new3 = np.empty((cap, 7), np.int64)
                new3[:n] = out[:n]
                out = new3
            out[n, 0] = pg
            n += 1
            continue
        for c in range(ncell):
            cp = base + _be(b, h + 8 + 2 * c, 2)
            if cp + 18 > base + page_size:
                return out[:n], 3
            psize, q = _varint(b, cp)
            rowid, q = _varint(b, q)
            local = psize
            if psize > x:
                k = m + ((psize - m) % (usable - 4))
                local = k if k <= x else m
            if q + local + (4 if local < psize else 0) > base + usable:
                return out[:n], 7
            # the record header and the two integers must be in the local part
            hsize, r = _varint(b, q)
            if hsize > local or hsize < 5:
                return out[:n], 4
            st0, r = _varint(b, r)
            st1, r = _varint(b, r)
            st2, r = _varint(b, r)
            st3, r = _varint(b, r)
            if r != q + hsize or st0 != 0 or st3 < 12 or st3 % 2:
                return out[:n], 5
            v = q + hsize
            tid, s1 = _sqlite_int(b, v, st1)
            ts, s2 = _sqlite_int(b, v + max(s1, 0), st2)
            if s1 < 0 or s2 < 0 or hsize + s1 + s2 > local:
                return out[:n], 6
            if n == cap:
                cap *= 2
                new2 = np.empty((cap, 7), np.int64)
                new2[:n] = out[:n]
                out = new2
            out[n, 0] = rowid
            out[n, 1] = tid
            out[n, 2] = ts
            out[n, 3] = (st3 - 12) // 2
            out[n, 4] = q
            out[n, 5] = psize
            out[n, 6] = hsize + s1 + s2
            n += 1
    return out[:n], 0


@numba.njit(cache=True)
def _sqlite_blobs(b, rows, page_size, usable, dst):  # type: ignore[no-untyped-def]
    """Copy each row's blob (following overflow pages) into ``dst``, one after the other;
    False if an overflow chain is broken."""
    x = usable - 35
    m = ((usable - 12) * 32) // 255 - 23
    npages = b.shape[0] // page_size
    at = 0
    for i in range(rows.shape[0]):
        q, psize, off, size = rows[i, 4], rows[i, 5], rows[i, 6], rows[i, 3]
        local = psize
        if psize > x:
            k = m + ((psize - m) % (usable - 4))
            local = k if k <= x else m
        if off + size > psize:
            return False
        # payload bytes [off, off + size): first from the local part, then the overflow pages
        take = min(size, max(local - off, 0))
        dst[at:at + take] = b[q + off:q + off + take]
        done = take
        if done < size:
            pg = _be(b, q + local, 4)
            pos = local  # payload offset at the start of this overflow page's content
            while done < size:
                if pg < 1 or pg > npages:
                    return False
                base = (pg - 1) * page_size
                span = usable - 4
                lo = max(off + done - pos, 0)
                n = min(span - lo, size - done)
                if n > 0:
                    dst[at + done:at + done + n] = b[base + 4 + lo:base + 4 + lo + n]
                    done += n
                pos += span
                pg = _be(b, base, 4)
        at += size
    return True


def _db3_rows(path: Path, db: Any, tkey: dict[int, int]
              ) -> tuple[U8, NDArray[np.int64], int, int, I64]:
    """(file, rows, page size, usable size, topic lut) of the wanted rows, in the order of
    rosbags' query, from the file's pages; RawSourceError where that is not safe."""
    for side in ("-wal", "-journal"):
        extra = path.with_name(path.name + side)
        if extra.exists() and extra.stat().st_size > 0:
            raise RawSourceError(f"{path}: has a {side} file")
    sql = dict(db.execute("SELECT name, sql FROM sqlite_master WHERE tbl_name='messages'"))
    table = re.sub(r"\s+", "", str(sql.get("messages", ""))).lower().rstrip(";")
    index = re.sub(r"\s+", "", str(sql.get("timestamp_idx", ""))).lower().rstrip(";")
    if table != ("createtablemessages(idintegerprimarykey,topic_idintegernotnull,"
                 "timestampintegernotnull,datablobnotnull)") \
            or index != "createindextimestamp_idxonmessages(timestampasc)":
        raise RawSourceError(f"{path}: messages table not in rosbag2's layout")
    ((root,),) = list(db.execute(
        "SELECT rootpage FROM sqlite_master WHERE type='table' AND name='messages'"))
    buf = _map(path)
    if buf.shape[0] < 100 or buf[:16].tobytes() != b"SQLite format 3\x00":
        raise RawSourceError(f"{path}: not an SQLite file")
    page_size = int(_be(buf, 16, 2))
    page_size = 65536 if page_size == 1 else page_size
    usable = page_size - int(buf[20])
    if int(_be(buf, 56, 4)) not in (0, 1) or buf[18] == 2 or buf[19] == 2:
        raise RawSourceError(f"{path}: not a UTF-8 rollback-journal database")
    leaves, err = _sqlite_rows(buf, np.array([int(root)], np.int64), page_size, usable, True)
    if err:
        raise RawSourceError(f"{path}: unexpected page layout (code {err})")
    parts = []
    for a in range(0, leaves.shape[0], 4096):  # leaf pages by 16 MiB or so, then let them go
        part, err = _sqlite_rows(buf, leaves[a:a + 4096, 0].copy(), page_size, usable, False)
        _release(buf, 0, buf.shape[0])
        if err:
            raise RawSourceError(f"{path}: unexpected page layout (code {err})")
        parts.append(part)
    rows = np.concatenate(parts) if parts else np.zeros((0, 7), np.int64)
    lut = np.full(max(max(tkey, default=0), int(rows[:, 1].max(initial=0))) + 1, -1,
                  dtype=np.int64)
    for tid, k in tkey.items():
        lut[tid] = k
    rows = rows[(rows[:, 1] >= 0) & (lut[np.maximum(rows[:, 1], 0)] >= 0)]
    # the query scans timestamp_idx, whose entries are ordered by (timestamp, rowid); the
    # leaves give rowid order, which a bag written in time order already is (no sort then)
    if not _in_order(np.zeros(rows.shape[0], np.int64), rows[:, 2], rows[:, 0]):
        rows = rows[np.lexsort((rows[:, 0], rows[:, 2]))]
    return buf, rows, page_size, usable, lut


def _db3_blobs(path: Path, buf: U8, rows: NDArray[np.int64], page_size: int, usable: int,
               lut: I64) -> tuple[U8, I64, I64, I64, I64]:
    """(buffer, start, size, topic index, timestamp) of ``rows``, their blobs copied out."""
    size = rows[:, 3].copy()
    start = np.zeros(rows.shape[0], dtype=np.int64)
    if rows.shape[0] > 1:
        np.cumsum(size[:-1], out=start[1:])
    dst = np.empty(int(size.sum()), dtype=np.uint8)
    if not _sqlite_blobs(buf, rows, page_size, usable, dst):
        raise RawSourceError(f"{path}: broken overflow page chain")
    return dst, start, size, lut[rows[:, 1]], rows[:, 2].copy()


def _db3_direct(path: Path, db: Any, tkey: dict[int, int]) -> tuple[U8, I64, I64, I64, I64]:
    """(buffer, start, size, topic index, timestamp) of the wanted rows in the order of rosbags'
    query, read from the file's pages; RawSourceError where that is not safe."""
    buf, rows, page_size, usable, lut = _db3_rows(path, db, tkey)
    return _db3_blobs(path, buf, rows, page_size, usable, lut)




def _db3_query(db: Any, tkey: dict[int, int]) -> tuple[U8, I64, I64, I64, I64]:
    """The same, through rosbags' query (the slower, general path)."""
    ids = tuple(tkey)
    q = ("SELECT topics.id,messages.timestamp,messages.data FROM messages JOIN topics "
         "ON messages.topic_id=topics.id WHERE topics.id IN "
         f"({','.join('?' for _ in ids)}) ORDER BY timestamp")
    res = list(db.execute(q, ids))
    e = np.zeros(0, np.int64)
    if not res:
        return np.zeros(0, np.uint8), e, e, e, e
    tid_col, ts_col, data_col = zip(*res, strict=True)
    lut = np.full(max(tkey) + 1, -1, dtype=np.int64)
    for tid, k in tkey.items():
        lut[tid] = k
    size = np.fromiter(map(len, data_col), dtype=np.int64, count=len(data_col))
    start = np.zeros(len(data_col), dtype=np.int64)
    np.cumsum(size[:-1], out=start[1:])
    return (np.frombuffer(b"".join(data_col), dtype=np.uint8), start, size,
            lut[np.asarray(tid_col, dtype=np.int64)], np.asarray(ts_col, dtype=np.int64))


def _connect(p: Path) -> Any:
    try:
        import apsw

        return apsw.Connection(str(p), flags=apsw.SQLITE_OPEN_READONLY)
    except ImportError:  # rosbags uses apsw; sqlite3 runs the same query
        import sqlite3

        return sqlite3.connect(f"file:{p}?mode=ro", uri=True)


#: rows per block when a sqlite3 file is streamed
_DB3_BLOCK = 1 << 16


class _Db3Plan:
    """The sqlite3 files of a ROS2 bag: topics (and definitions) read once; :meth:`fill` reads
    the rows, file after file, each in the query's order."""

    def __init__(self, files: list[Path], message_count: int | None,
                 direct: bool = True) -> None:
        self.files = files
        self.direct = direct
        self.tables: list[list[tuple[int, str, str, str]]] = []  # per file: id, name, type, fmt
        self.topics: dict[str, str] = {}
        self.definitions: dict[str, tuple[str, str]] = {}
        counted = 0
        for path in files:
            db = _connect(path)
            try:
                rows = [(int(a), str(b), str(c), str(d)) for a, b, c, d in db.execute(
                    "SELECT id,name,type,serialization_format FROM topics")]
                names = {str(n) for (n,) in db.execute(
                    "SELECT name FROM sqlite_master WHERE type='table'")}
                defs: dict[str, tuple[str, str]] = {}
                if "message_definitions" in names:
                    for typ, enc, text in db.execute(
                            "SELECT topic_type,encoding,encoded_message_definition "
                            "FROM message_definitions"):
                        defs[_norm_type(str(typ))] = (str(enc), str(text))
                if message_count is None:
                    ((n,),) = list(db.execute("SELECT count(*) FROM messages"))
                    counted += int(n)
            finally:
                db.close()
            self.tables.append(rows)
            for _tid, name, typ, _fmt in rows:
                self.topics.setdefault(name, _norm_type(typ))
                if _norm_type(typ) in defs:
                    self.definitions.setdefault(name, defs[_norm_type(typ)])
        self.message_count = counted if message_count is None else message_count

    def fill(self, want: Collection[str] | None, col: _Collector
             ) -> tuple[list[tuple[str, str, bool]], bool]:
        topic_list: list[tuple[str, str, bool]] = []
        col.topics = topic_list
        topic_of: dict[str, int] = {}
        for group, (path, table) in enumerate(zip(self.files, self.tables, strict=True)):
            tkey: dict[int, int] = {}
            for tid, name, typ, fmt in table:
                if want is not None and name not in want:
                    continue
                if fmt != "cdr":
                    raise RawSourceError(f"topic {name}: serialization {fmt!r} unsupported")
                mt = _norm_type(typ)
                if name not in topic_of:
                    topic_of[name] = len(topic_list)
                    topic_list.append((name, mt, False))
                elif topic_list[topic_of[name]][1] != mt:
                    raise RawSourceError(f"topic {name} has several types")
                tkey[tid] = topic_of[name]
            if not tkey:
                continue
            db = _connect(path)
            try:
                plan = None
                if self.direct:
                    try:
                        plan = _db3_rows(path, db, tkey)
                    except RawSourceError:
                        plan = None
                if plan is None:
                    buf, start, size, key, ts = _db3_query(db, tkey)
                    col.append(buf, start, size, key, ts, group, np.arange(key.shape[0]))
                    continue
            finally:
                db.close()
            fbuf, rows, page_size, usable, lut = plan
            step = _DB3_BLOCK if col.sink is not None else max(rows.shape[0], 1)
            for a in range(0, rows.shape[0], step):
                if col.sink is not None:  # pages scanned or copied out: let them go
                    _release(fbuf, 0, fbuf.shape[0])
                buf, start, size, key, ts = _db3_blobs(path, fbuf, rows[a:a + step], page_size,
                                                       usable, lut)
                col.append(buf, start, size, key, ts, group,
                           np.arange(a, a + key.shape[0], dtype=np.int64))
            if col.sink is not None:
                _release(fbuf, 0, fbuf.shape[0])
        # files concatenated, each in the query's order
        return topic_list, False


def _read_db3(files: list[Path], want: Collection[str] | None, direct: bool = True
              ) -> dict[str, RawTopic]:
    col = _Collector()
    topic_list, by_time = _Db3Plan(files, 0, direct).fill(want, col)
    return col.finish(topic_list, by_time)


# --------------------------------------------------------------------------------------------
# read_raw


def _bag_files(path: Path, ext: str) -> list[Path]:
    """rosbag2's own files of a directory without metadata.yaml (a recording that crashed):
    ``<dir>.ext`` or ``<dir>_<n>.ext``, by n."""
    found = []
    for f in path.glob(f"*.{ext}"):
        m = re.fullmatch(rf"{re.escape(path.name)}(?:_(\d+))?\.{ext}", f.name)
        if m:
            found.append((int(m.group(1) or -1), f))
    return [f for _, f in sorted(found)]


def _bag_dir(path: Path) -> tuple[str, list[Path], int | None]:
    """(storage, files, message count from the metadata) of a ROS2 bag directory; without
    metadata.yaml, its rosbag2-named files and no count."""
    meta = path / "metadata.yaml"
    if not meta.is_file():
        for ext, storage in (("mcap", "mcap"), ("db3", "sqlite3")):
            files = _bag_files(path, ext)
            if files:
                return storage, files, None
        raise RawSourceError(f"{path}: no metadata.yaml and no rosbag2 storage files")
    from ruamel.yaml import YAML

    try:
        info = YAML(typ="safe").load(meta.read_text())["rosbag2_bagfile_information"]
        storage = str(info["storage_identifier"])
        files = [path / Path(x).name for x in info["relative_file_paths"]]
        mode = str(info.get("compression_mode", "") or "").lower()
        count = int(info["message_count"])
    except Exception as err:  # any malformed metadata: let rosbags report it
        raise RawSourceError(f"{path}: unreadable metadata.yaml ({err})") from err
    if mode and mode != "none":
        raise RawSourceError(f"{path}: compressed bag ({mode}) not handled by the fast path")
    if storage not in ("mcap", "sqlite3") or not all(f.is_file() for f in files):
        raise RawSourceError(f"{path}: storage {storage!r} or its files missing")
    return storage, files, count


_PlanT = _BagPlan | _McapPlan | _Db3Plan


def _wrapped(p: Path, what: Callable[[], Any]) -> Any:
    try:
        return what()
    except RawSourceError:
        raise
    except (KeyError, ValueError, IndexError, struct.error, OSError, RuntimeError) as err:
        raise RawSourceError(f"{p}: {type(err).__name__}: {err}") from err


class RawRecording:
    """A recording opened by the fast path: its catalogue, then its messages.

    topics : every topic and its type (the first connection's, as rosbags)
    definitions : per topic, the message definition recorded with it, ``(encoding, text)``
        (``ros1msg``, ``ros2msg``, ``ros2idl``; empty where the recording has none)
    message_count : messages of all topics, as rosbags counts them
    """

    def __init__(self, path: Path, plan: _PlanT) -> None:
        self.path = path
        self._plan = plan
        self.topics: dict[str, str] = dict(plan.topics)
        self.definitions: dict[str, tuple[str, str]] = dict(plan.definitions)
        #: ROS1 bags: per topic, the md5sum of its connection's definition
        self.md5: dict[str, str] = dict(getattr(plan, "md5", {}))
        self.message_count = int(plan.message_count)

    def read(self, topics: Collection[str] | None = None) -> dict[str, RawTopic]:
        """The raw messages of ``topics`` (all when None), per topic, in rosbags' order."""
        want = None if topics is None else set(topics)
        col = _Collector()
        topic_list, by_time = _wrapped(self.path, lambda: self._plan.fill(want, col))
        return col.finish(topic_list, by_time)

    def stream(self, topics: Collection[str], sink: Sink) -> dict[str, I64]:
        """Hand the messages of ``topics`` to ``sink`` block by block (a chunk, or a slice of a
        sqlite3 file), in file order, keeping no message; returns per topic the rank of each
        delivered message in rosbags' order (``ranks[i]`` for the i-th one delivered)."""
        col = _Collector(sink=sink)
        topic_list, by_time = _wrapped(self.path, lambda: self._plan.fill(set(topics), col))
        col.flush()
        return col.ranks(topic_list, by_time)


def open_raw(path: str | Path) -> RawRecording:
    """Open a recording for the fast path (see the module docstring).

    Raises
    ------
    RawSourceError
        A recording the fast path does not read; use rosbags.
    """
    p = Path(path)

    def plan() -> _PlanT:
        if p.is_dir():
            storage, files, count = _bag_dir(p)
            if storage == "mcap":
                mc = _McapPlan(files)
                if count is not None:
                    mc.message_count = count
                return mc
            return _Db3Plan(files, count)
        suffix = p.suffix.lower()
        if suffix == ".bag":
            return _BagPlan(_map(p))
        if suffix == ".mcap":
            return _McapPlan([p])
        raise RawSourceError(f"{p}: not a .bag, .mcap or ROS2 bag directory")

    return RawRecording(p, _wrapped(p, plan))


def read_raw(path: str | Path, topics: Collection[str] | None = None) -> dict[str, RawTopic]:
    """The raw messages of ``topics`` (all when None) of a recording, per topic.

    Parameters
    ----------
    path : a ``.bag`` file, a ``.mcap`` file or a ROS2 bag directory (mcap or sqlite3 storage)
    topics : topic names to read; absent ones are left out of the result

    Returns
    -------
    dict topic -> :class:`RawTopic`, every topic of ``topics`` present in the recording (topics
    with no message included, with N = 0)

    Raises
    ------
    RawSourceError
        A recording the fast path does not read (see the module docstring); use rosbags.
    """
    return open_raw(path).read(topics)


def iter_messages(raw: RawTopic) -> Iterator[tuple[int, bytes]]:
    """(log time, bytes) of each message of ``raw`` (for tests and debugging)."""
    for i in range(len(raw)):
        yield int(raw.log_ns[i]), raw.data.message(i)

