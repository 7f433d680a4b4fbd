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
from collections.abc import Collection, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numba
import numpy as np
from numpy.typing import NDArray

from .bulk import Packed

__all__ = ["RawSourceError", "RawTopic", "read_raw"]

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


class _Collector:
    """Message spans gathered, chunk by chunk, into one compact buffer, with sort keys."""

    def __init__(self) -> None:
        self.parts: list[U8] = []
        self.total = 0
        self.cols: list[tuple[I64, ...]] = []  # per block: topic, group, time, rank, start, size

    def add(self, src: U8, starts: I64, sizes: I64, key: I64, time: I64, group: int = 0,
            rank: I64 | int = 0, chunk: bool = False) -> None:
        """Copy the spans of ``src`` (one block of messages) into the buffer; a decompressed
        ``chunk`` of which most is wanted is kept whole instead."""
        if starts.shape[0] == 0:
            return
        total = int(sizes.sum())
        if chunk and 2 * total >= src.shape[0]:  # keep it whole rather than copy it
            self.append(src, starts, sizes, key, time, group, rank)
            return
        dst = np.empty(total, dtype=np.uint8)
        new = _gather(src, starts.astype(np.int64), sizes.astype(np.int64), dst, 0)
        self.append(dst, new, sizes, key, time, group, rank)

    def append(self, buf: U8, starts: I64, sizes: I64, key: I64, time: I64, group: int = 0,
               rank: I64 | int = 0) -> None:
        """Take ``buf`` as it is, with message spans ``starts``/``sizes`` into it."""
        n = starts.shape[0]
        self.parts.append(buf)
        self.cols.append((key.astype(np.int64), np.full(n, group, dtype=np.int64),
                          time.astype(np.int64), np.broadcast_to(np.int64(rank), (n,)).copy()
                          if np.ndim(rank) == 0 else np.asarray(rank, dtype=np.int64),
                          starts.astype(np.int64) + self.total, sizes.astype(np.int64)))
        self.total += buf.shape[0]

    def finish(self, topics: list[tuple[str, str, bool]], by_time: bool) -> dict[str, RawTopic]:
        """Per topic, ordered by (group, time, rank, arrival) or, without ``by_time``, by
        (group, rank, arrival)."""
        buf = np.concatenate(self.parts) if self.parts else np.zeros(0, np.uint8)
        if self.cols:
            key, group, time, rank, start, size = (np.concatenate(c) for c in zip(*self.cols,
                                                                               strict=True))
        else:
            key = group = time = rank = start = size = np.zeros(0, np.int64)
        order = np.argsort(key, kind="stable")
        cols = (group, time, rank) if by_time else (group, rank)
        if not _in_order(key[order], *(c[order] for c in cols)):
            seq = np.arange(key.shape[0])
            order = np.lexsort((seq, *cols[::-1], key))
        key, time, start, size = key[order], time[order], start[order], size[order]
        bounds = np.searchsorted(key, np.arange(len(topics) + 1))
        out: dict[str, RawTopic] = {}
        for k, (topic, msgtype, ros1) in enumerate(topics):
            a, b = bounds[k], bounds[k + 1]
            out[topic] = RawTopic(topic, msgtype, ros1, time[a:b].copy(),
                                  Packed(buf, start[a:b].copy(), size[a:b].copy()))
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


def _decompress_bag(kind: bytes, data: bytes) -> bytes:
    if kind == b"none":
        return data
    if kind == b"lz4":
        import lz4.frame

        return bytes(lz4.frame.decompress(data))
    if kind == b"bz2":
        return bz2.decompress(data)
    raise RawSourceError(f"chunk compression {kind.decode(errors='replace')!r} unsupported")


def _normalize_topic(name: str) -> str:
    """rosbags' normalisation of ROS1 topic names."""
    return f'{"/" * (name[:1] == "/")}{"/".join(x for x in name.split("/") if x)}'


def _read_bag(path: Path, topics: Collection[str] | None) -> dict[str, RawTopic]:
    return _read_bag_buf(_map(path), topics)


def _read_bag_buf(buf: U8, want: Collection[str] | None) -> dict[str, RawTopic]:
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
    conns: list[tuple[int, str, str]] = []  # id, topic, type
    for _ in range(conn_count):
        f, ds, dl, p = _bag_record(buf, p, end)
        if f.get(b"op") != b"\x07":
            raise RawSourceError("expected a connection record")
        inner, _ = _bag_fields_block(buf, ds, ds + dl)
        conns.append((_u32(f[b"conn"]), _normalize_topic(f[b"topic"].decode()),
                      _norm_type(inner[b"type"].decode())))
    chunk_pos: list[int] = []
    chunk_conns: list[int] = []
    for _ in range(chunk_count):
        f, ds, dl, p = _bag_record(buf, p, end)
        if f.get(b"op") != b"\x06" or _u32(f[b"ver"]) != 1:
            raise RawSourceError("expected a chunk info record (version 1)")
        chunk_pos.append(_u64(f[b"chunk_pos"]))
        chunk_conns.append(_u32(f[b"count"]))
    # topics wanted, in the bag's connection order (rosbags' tie-break between connections)
    topic_list: list[tuple[str, str, bool]] = []
    topic_of: dict[str, int] = {}
    conn_key: dict[int, tuple[int, int]] = {}  # conn id -> (topic index, rank)
    for rank, (cid, topic, msgtype) in enumerate(conns):
        if want is not None and topic not in want:
            continue
        if topic not in topic_of:
            topic_of[topic] = len(topic_list)
            topic_list.append((topic, msgtype, True))
        elif topic_list[topic_of[topic]][1] != msgtype:
            raise RawSourceError(f"topic {topic} has connections of different types")
        conn_key[cid] = (topic_of[topic], rank)
    col = _Collector()
    for pos, ncon in zip(chunk_pos, chunk_conns, strict=True):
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
        chunk = np.frombuffer(_decompress_bag(f[b"compression"], buf[ds:ds + dl].tobytes()),
                              dtype=np.uint8)
        offs = np.concatenate([idx["off"] for _, idx in entries]).astype(np.int64)
        t = np.concatenate([idx["sec"].astype(np.int64) * 1_000_000_000
                            + idx["nsec"].astype(np.int64) for _, idx in entries])
        recs = _bag_msgs(chunk, offs)
        if (recs[:, 0] < 0).any():
            raise RawSourceError("index points at no message record")
        if ((recs[:, 3] * 1_000_000_000 + recs[:, 4]) != t).any():
            raise RawSourceError("index time differs from the message record's")
        key = np.concatenate([np.full(idx.shape[0], conn_key[cid][0]) for cid, idx in entries])
        ranks = np.concatenate([np.full(idx.shape[0], conn_key[cid][1]) for cid, idx in entries])
        col.add(chunk, recs[:, 0], recs[:, 1], key, t, 0, ranks, chunk=True)
    return col.finish(topic_list, by_time=True)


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


def _mcap_decompress(kind: str, data: bytes, size: int, crc: int) -> bytes:
    if kind == "":
        raw = data
    elif kind == "zstd":
        import zstandard

        raw = zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    elif kind == "lz4":
        import lz4.frame

        raw = bytes(lz4.frame.decompress(data))
    else:
        raise RawSourceError(f"chunk compression {kind!r} unsupported")
    if len(raw) != size:
        raise RawSourceError("chunk size mismatch")
    if crc and zlib.crc32(raw) != crc:
        raise RawSourceError("chunk checksum mismatch")
    return raw


@dataclass
class _McapMeta:
    schemas: dict[int, tuple[str, str]]  # id -> name, encoding
    channels: dict[int, tuple[str, int, str]]  # id -> topic, schema id, message encoding


def _mcap_meta(b: U8, recs: NDArray[np.int64], meta: _McapMeta) -> None:
    for op, s, _ln in recs.tolist():
        if op == 0x03:
            (sid,) = _unpack("<H", b, s)
            name, q = _mcap_str(b, s + 2)
            enc, _ = _mcap_str(b, q)
            meta.schemas.setdefault(sid, (name, enc))
        elif op == 0x04:
            cid, sid = _unpack("<HH", b, s)
            topic, q = _mcap_str(b, s + 4)
            enc, _ = _mcap_str(b, q)
            meta.channels.setdefault(cid, (topic, sid, enc))


def _read_mcap_files(files: list[Path], want: Collection[str] | None) -> dict[str, RawTopic]:
    col = _Collector()
    topic_list: list[tuple[str, str, bool]] = []
    topic_of: dict[str, int] = {}
    for group, path in enumerate(files):
        _read_mcap_buf(_map(path), want, col, topic_list, topic_of, group)
    # files are concatenated (as rosbags' directory reader does); within a file, log time order
    return col.finish(topic_list, by_time=True)


def _read_mcap_buf(buf: U8, want: Collection[str] | None, col: _Collector,
                   topic_list: list[tuple[str, str, bool]], topic_of: dict[str, int],
                   group: int) -> None:
    end = buf.shape[0]
    if end < 8 + 9 + 37 or buf[:8].tobytes() != MCAP_MAGIC or buf[-8:].tobytes() != MCAP_MAGIC:
        raise RawSourceError("not an MCAP file (magic), or cut short")
    footer = buf[end - 37:end].tobytes()
    if footer[0:9] != b"\x02\x14\x00\x00\x00\x00\x00\x00\x00":
        raise RawSourceError("invalid MCAP footer")
    (summary_start,) = struct.unpack_from("<Q", footer, 9)
    (hlen,) = _unpack("<Q", buf, 9)
    if buf[8] != 0x01 or 17 + hlen > end:
        raise RawSourceError("no MCAP header record")
    data_start = 17 + hlen
    footer_start = end - 37
    if summary_start and not data_start <= summary_start <= footer_start:
        raise RawSourceError("invalid MCAP summary offset")
    meta = _McapMeta({}, {})
    chunks: list[tuple[int, int, int, dict[int, int]]] = []  # start, t0, t1, index counts
    data_end = summary_start if summary_start else footer_start
    if summary_start:
        recs, stop = _mcap_scan(buf, summary_start, footer_start)
        _mcap_meta(buf, recs, meta)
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
                chunks.append((cstart, t0, t1, counts))
    if not chunks:
        # no chunk index: every record of the data section, in order (rosbags' scan)
        _mcap_linear(buf, data_start, data_end, want, col, topic_list, topic_of, meta, group)
        return
    wanted = _mcap_channels(meta, want, topic_list, topic_of)
    lut = _lut(wanted)
    for cstart, t0, t1, counts in sorted(chunks):
        if not any(counts.get(c, 0) for c in wanted):
            continue
        raw = _mcap_chunk(buf, cstart, end)
        c = np.frombuffer(raw, dtype=np.uint8)
        recs, stop = _mcap_scan(c, 0, c.shape[0])
        msgs = _mcap_msgs(c, recs)
        keep = (lut[msgs[:, 0]] >= 0) & (msgs[:, 1] >= t0) & (msgs[:, 1] <= t1)
        msgs = msgs[keep]
        # rosbags sorts each chunk by log time (stable) and merges chunks by (time, offset)
        col.add(c, msgs[:, 2], msgs[:, 3], lut[msgs[:, 0]], msgs[:, 1], group, cstart,
                chunk=True)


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
        name = meta.schemas.get(sid, ("__schemaless__", ""))[0]
        msgtype = _norm_type(name)
        if topic not in topic_of:
            topic_of[topic] = len(topic_list)
            topic_list.append((topic, msgtype, enc == "ros1"))
        elif topic_list[topic_of[topic]][1:] != (msgtype, enc == "ros1"):
            raise RawSourceError(f"topic {topic} has channels of different types")
        out[cid] = topic_of[topic]
    return out


def _mcap_chunk(buf: U8, p: int, end: int) -> bytes:
    """The decompressed records of the chunk record at ``p``."""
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
    return _mcap_decompress(kind, buf[q + 8:q + 8 + csize].tobytes(), usize, crc)


def _mcap_linear(buf: U8, p: int, end: int, want: Collection[str] | None, col: _Collector,
                 topic_list: list[tuple[str, str, bool]], topic_of: dict[str, int],
                 meta: _McapMeta, group: int) -> None:
    """Every message of the data section in file order (no chunk index); as rosbags, refuse
    messages out of log-time order."""
    recs, stop = _mcap_scan(buf, p, end)
    if stop != end:
        raise RawSourceError("damaged MCAP data section")
    _mcap_meta(buf, recs, meta)
    blocks: list[tuple[int, U8, NDArray[np.int64]]] = [(0, buf, _mcap_msgs(buf, recs))]
    for op, s, _ln in recs.tolist():
        if op == 0x06:
            c = np.frombuffer(_mcap_chunk(buf, s - 9, end), dtype=np.uint8)
            inner, _ = _mcap_scan(c, 0, c.shape[0])
            _mcap_meta(c, inner, meta)
            blocks.append((s, c, _mcap_msgs(c, inner)))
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
def _sqlite_rows(b, root, page_size, usable):  # type: ignore[no-untyped-def]
    """Every row of the table b-tree at page ``root`` whose columns are (NULL id, integer,
    integer, blob): rows (R, 7) of rowid, topic_id, timestamp, blob size, cell payload start,
    payload size, offset of the blob in the payload; and an error code (0 = fine)."""
    npages = b.shape[0] // page_size
    cap = 4096
    out = np.empty((cap, 7), np.int64)
    n = 0
    stack = np.empty(64, np.int64)
    stack[0] = root
    top = 1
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


def _db3_direct(path: Path, db: Any, tkey: dict[int, int]) -> tuple[U8, I64, I64, I64, I64]:
    """(buffer, start, size, topic index, timestamp) of the wanted rows in the order of rosbags'
    query, read from the file's pages; RawSourceError where that is not safe."""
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
    rows, err = _sqlite_rows(buf, int(root), page_size, usable)
    if err:
        raise RawSourceError(f"{path}: unexpected page layout (code {err})")
    lut = np.full(max(max(tkey, default=0), int(rows[:, 1].max(initial=0))) + 1, -1,
                  dtype=np.int64)
    for tid, k in tkey.items():
        lut[tid] = k
    rows = rows[(rows[:, 1] >= 0) & (lut[np.maximum(rows[:, 1], 0)] >= 0)]
    # the query scans timestamp_idx, whose entries are ordered by (timestamp, rowid)
    rows = rows[np.lexsort((rows[:, 0], rows[:, 2]))]
    size = rows[:, 3].copy()
    start = np.zeros(rows.shape[0], dtype=np.int64)
    if rows.shape[0] > 1:
        np.cumsum(size[:-1], out=start[1:])
    dst = np.empty(int(size.sum()), dtype=np.uint8)
    if not _sqlite_blobs(buf, rows, page_size, usable, dst):
        raise RawSourceError(f"{path}: broken overflow page chain")
    return dst, start, size, lut[rows[:, 1]], rows[:, 2].copy()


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


def _read_db3(files: list[Path], want: Collection[str] | None, direct: bool = True
              ) -> dict[str, RawTopic]:
    try:
        import apsw

        def connect(p: Path) -> Any:
            return apsw.Connection(str(p), flags=apsw.SQLITE_OPEN_READONLY)
    except ImportError:  # rosbags uses apsw; sqlite3 runs the same query
        import sqlite3

        def connect(p: Path) -> Any:
            return sqlite3.connect(f"file:{p}?mode=ro", uri=True)

    topic_list: list[tuple[str, str, bool]] = []
    topic_of: dict[str, int] = {}
    col = _Collector()
    for group, path in enumerate(files):
        db = connect(path)
        try:
            tkey: dict[int, int] = {}
            for tid, name, typ, fmt in list(db.execute(
                    "SELECT id,name,type,serialization_format FROM topics")):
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
                tkey[int(tid)] = topic_of[name]
            if not tkey:
                continue
            got = None
            if direct:
                try:
                    got = _db3_direct(path, db, tkey)
                except RawSourceError:
                    got = None
            if got is None:
                got = _db3_query(db, tkey)
        finally:
            db.close()
        buf, start, size, key, ts = got
        col.append(buf, start, size, key, ts, group, np.arange(key.shape[0]))
    # files concatenated, each in the query's order
    return col.finish(topic_list, by_time=False)


# --------------------------------------------------------------------------------------------
# read_raw


def _bag_dir(path: Path) -> tuple[str, list[Path]]:
    meta = path / "metadata.yaml"
    if not meta.is_file():
        raise RawSourceError(f"{path}: no metadata.yaml")
    from ruamel.yaml import YAML

    try:
        info = YAML(typ="safe").load(meta.read_text())["rosbag2_bagfile_information"]
        storage = str(info["storage_identifier"])
        files = [path / Path(x).name for x in info["relative_file_paths"]]
        mode = str(info.get("compression_mode", "") or "").lower()
    except Exception as err:  # any malformed metadata: let rosbags report it
        raise RawSourceError(f"{path}: unreadable metadata.yaml ({err})") from err
    if mode and mode != "none":
        raise RawSourceError(f"{path}: compressed bag ({mode}) not handled by the fast path")
    if storage not in ("mcap", "sqlite3") or not all(f.is_file() for f in files):
        raise RawSourceError(f"{path}: storage {storage!r} or its files missing")
    return storage, files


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
    p = Path(path)
    want = None if topics is None else set(topics)
    try:
        if p.is_dir():
            storage, files = _bag_dir(p)
            if storage == "mcap":
                return _read_mcap_files(files, want)
            return _read_db3(files, want)
        suffix = p.suffix.lower()
        if suffix == ".bag":
            return _read_bag(p, want)
        if suffix == ".mcap":
            return _read_mcap_files([p], want)
    except RawSourceError:
        raise
    except (KeyError, ValueError, IndexError, struct.error, OSError, RuntimeError) as err:
        raise RawSourceError(f"{p}: {type(err).__name__}: {err}") from err
    raise RawSourceError(f"{p}: not a .bag, .mcap or ROS2 bag directory")


def iter_messages(raw: RawTopic) -> Iterator[tuple[int, bytes]]:
    """(log time, bytes) of each message of ``raw`` (for tests and debugging)."""
    for i in range(len(raw)):
        yield int(raw.log_ns[i]), raw.data.message(i)

