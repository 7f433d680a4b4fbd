"""Fixed-layout messages written in bulk: CDR payloads built with numpy, an MCAP file laid out
record for record as ``mcap.writer.Writer`` lays it out.

Role: ``estimate.mcap`` holds a few messages per tick whose layout never changes within a
file (the same joint names, the same frames; only stamps and float64 values differ). Building
each as a rosbags message object and serialising it, then adding it to mcap's writer one by one,
costs ~30 µs a message; here a message is a template's bytes with its variable fields
overwritten column-wise (:class:`CdrTemplate`), and the MCAP records of all messages are one
``(T, width)`` byte array (:func:`write_rows`).

Conventions
-----------
* CDR is ROS 2's plain little-endian encoding (XCDR1, as rosbags' ``serialize_cdr`` writes it):
  a 4-byte encapsulation header ``00 01 00 00``, then every primitive aligned to its size
  counted from the end of that header; a string is a uint32 length (including the NUL) and its
  bytes with the NUL; a sequence is a uint32 count and its elements (an empty one is the count
  alone: no alignment of its element type).
* :func:`write_rows` gives the bytes mcap's ``Writer(fh, compression=ZSTD, chunk_size=...)`` gives
  for ``start(profile, library)``, the schemas and channels registered in order, then per tick
  one message per row block in block order, then ``finish()``: same chunk boundaries, message
  indexes, summary and CRCs (tests/test_io_mcaprows.py compares them byte for byte).
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import IO

import numpy as np
from numpy.typing import NDArray

__all__ = ["CdrTemplate", "JOINT_STATE_MSGDEF", "RowBlock", "TFMESSAGE_MSGDEF", "write_rows"]

_RULE = "=" * 80 + "\n"
_TIME = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
_HEADER = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"

#: ``sensor_msgs/msg/JointState``'s ``ros2msg`` schema text (rosbags' Humble store, as
#: ``generate_msgdef(..., ros_version=2)`` gives it)
JOINT_STATE_MSGDEF = ("std_msgs/Header header\nstring[] name\nfloat64[] position\n"
                      "float64[] velocity\nfloat64[] effort\n"
                      + _RULE + _HEADER + _RULE + _TIME)
#: ``tf2_msgs/msg/TFMessage``'s ``ros2msg`` schema text (the same source)
TFMESSAGE_MSGDEF = ("geometry_msgs/TransformStamped[] transforms\n"
                    + _RULE + "MSG: geometry_msgs/TransformStamped\nstd_msgs/Header header\n"
                    "string child_frame_id\ngeometry_msgs/Transform transform\n"
                    + _RULE + _HEADER + _RULE + _TIME
                    + _RULE + "MSG: geometry_msgs/Transform\ngeometry_msgs/Vector3 translation\n"
                    "geometry_msgs/Quaternion rotation\n"
                    + _RULE + "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n"
                    + _RULE + "MSG: geometry_msgs/Quaternion\nfloat64 x\nfloat64 y\nfloat64 z\n"
                    "float64 w\n")

_ENCAPSULATION = b"\x00\x01\x00\x00"


class CdrTemplate:
    """One message's CDR bytes, written field by field, with the offsets of the fields that
    vary per message recorded: :meth:`fill` then writes T messages at once.

    Methods append in declaration order; ``stamp()``, ``float64s()`` return the byte offset of
    what they wrote (in the whole payload, encapsulation header included)."""

    def __init__(self) -> None:
        self._buf = bytearray(_ENCAPSULATION)

    def _align(self, n: int) -> None:
        self._buf += bytes(-(len(self._buf) - 4) % n)

    def uint32(self, value: int) -> None:
        self._align(4)
        self._buf += struct.pack("<I", value)

    def string(self, value: str) -> None:
        data = value.encode() + b"\x00"
        self.uint32(len(data))
        self._buf += data

    def stamp(self) -> int:
        """A ``builtin_interfaces/Time`` (int32 sec, uint32 nanosec), zero in the template."""
        self._align(4)
        at = len(self._buf)
        self._buf += bytes(8)
        return at

    def float64s(self, n: int) -> int:
        """``n`` float64 values (a fixed-size run: a Vector3, a sequence's elements)."""
        if n:
            self._align(8)
        at = len(self._buf)
        self._buf += bytes(8 * n)
        return at

    @property
    def data(self) -> bytes:
        return bytes(self._buf)

    def fill(self, T: int, stamps_ns: NDArray[np.int64], stamp_at: Sequence[int],
             values: Sequence[tuple[int, NDArray[np.float64]]]) -> NDArray[np.uint8]:
        """T messages ``(T, len)`` uint8: the template with, at each offset of ``stamp_at``,
        the stamp split into sec and nanosec (floor division, as ``ns // 1e9, ns % 1e9``), and
        at each ``(offset, v)`` of ``values`` the rows of ``v`` (T, n) as float64."""
        out = np.empty((T, len(self._buf)), dtype=np.uint8)
        out[:] = np.frombuffer(self._buf, dtype=np.uint8)
        ns = np.asarray(stamps_ns, dtype=np.int64)
        st = np.empty((T, 2), dtype="<u4")
        st[:, 0] = (ns // 1_000_000_000).astype("<i4").view("<u4")
        st[:, 1] = (ns % 1_000_000_000).astype("<u4")
        st_bytes = st.view(np.uint8).reshape(T, 8)
        for at in stamp_at:
            out[:, at:at + 8] = st_bytes
        for at, v in values:
            v = np.ascontiguousarray(v, dtype="<f8").reshape(T, -1)
            out[:, at:at + 8 * v.shape[1]] = v.view(np.uint8).reshape(T, -1)
        return out


# --------------------------------------------------------------------------- MCAP records

_MAGIC = bytes([137, 77, 67, 65, 80, 48, 13, 10])
# opcodes (the MCAP specification)
_HEADER_OP, _FOOTER, _SCHEMA, _CHANNEL, _MESSAGE, _CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
_MESSAGE_INDEX, _CHUNK_INDEX, _STATISTICS = 0x07, 0x08, 0x0B
_ATTACHMENT_INDEX, _METADATA_INDEX, _SUMMARY_OFFSET, _DATA_END = 0x0A, 0x0D, 0x0E, 0x0F
_MESSAGE_HEAD = 31  # opcode, length, channel id, sequence, log time, publish time


def _record(op: int, body: bytes) -> bytes:
    return struct.pack("<BQ", op, len(body)) + body


def _str(s: str) -> bytes:
    b = s.encode()
    return struct.pack("<I", len(b)) + b


def _map(m: Mapping[str, str]) -> bytes:
    body = b"".join(_str(k) + _str(v) for k, v in m.items())
    return struct.pack("<I", len(body)) + body


@dataclass
class RowBlock:
    """One message per tick on ``channel`` (1-based, in registration order), each ``length``
    bytes: ``make(a, b)`` the payloads of ticks a..b-1 (b - a, length) uint8 (made a chunk at a
    time, so that the file's messages are never all in memory), sequence numbers ``sequence``
    (T,)."""

    channel: int
    length: int
    make: Callable[[int, int], NDArray[np.uint8]] = field(repr=False)
    sequence: NDArray[np.int64] = field(repr=False)

    @classmethod
    def of(cls, channel: int, data: NDArray[np.uint8], sequence: NDArray[np.int64]
           ) -> RowBlock:
        """A block whose payloads are the rows of ``data`` (T, L)."""
        return cls(channel, int(data.shape[1]), lambda a, b: data[a:b], sequence)


def write_rows(fh: IO[bytes], *, profile: str, library: str,
               schemas: Sequence[tuple[str, str, bytes]],
               channels: Sequence[tuple[str, str, int, Mapping[str, str]]],
               log_time: NDArray[np.int64], publish_time: NDArray[np.int64],
               blocks: Sequence[RowBlock], chunk_size: int = 1024 * 1024) -> None:
    """An MCAP file of fixed-layout messages, zstd-compressed chunks (module docstring).

    Parameters
    ----------
    schemas : (name, encoding, data) each; ids 1, 2, ... in this order
    channels : (topic, message_encoding, schema_id, metadata) each; ids 1, 2, ...
    log_time, publish_time : (T,) int64 ns, per tick (every block's message of tick t has them)
    blocks : per tick, one message of each block, in this order
    """
    import zstandard

    log_time = np.asarray(log_time, dtype=np.int64)
    publish_time = np.asarray(publish_time, dtype=np.int64)
    T = int(log_time.shape[0])
    B = len(blocks)
    for b in blocks:
        if b.sequence.shape[0] != T:
            raise ValueError(f"channel {b.channel}: {b.sequence.shape[0]} sequence numbers "
                             f"for {T} ticks")
    lengths = [_MESSAGE_HEAD + b.length for b in blocks]
    W = sum(lengths)  # the records of one tick
    head = np.dtype([("op", "u1"), ("len", "<u8"), ("ch", "<u2"), ("seq", "<u4"),
                     ("log", "<u8"), ("pub", "<u8")])  # packed: 31 bytes
    starts = np.cumsum([0, *lengths[:-1]]).astype(np.int64)

    def rows(a: int, b: int) -> NDArray[np.uint8]:
        """The message records of ticks a..b-1, (b - a) * W bytes."""
        out = np.empty((b - a, W), dtype=np.uint8)
        for blk, at, n in zip(blocks, starts.tolist(), lengths, strict=True):
            h = np.empty(b - a, dtype=head)
            h["op"] = _MESSAGE
            h["len"] = n - 9
            h["ch"] = blk.channel
            h["seq"] = blk.sequence[a:b]
            h["log"] = log_time[a:b]
            h["pub"] = publish_time[a:b]
            out[:, at:at + _MESSAGE_HEAD] = h.view(np.uint8).reshape(b - a, _MESSAGE_HEAD)
            out[:, at + _MESSAGE_HEAD:at + n] = blk.make(a, b)
        return out.reshape(-1)

    n_msg = T * B
    # message k = (tick k // B, block k % B): its start in the stream of all records (W bytes
    # a tick), its channel and log time
    msg_start = (np.arange(T, dtype=np.int64)[:, None] * W + starts[None, :]).reshape(-1)
    msg_end = msg_start + np.tile(np.asarray(lengths, dtype=np.int64), T)
    msg_channel = np.tile(np.asarray([b.channel for b in blocks], dtype=np.int64), T)
    msg_time = np.repeat(log_time, B)

    start = _MAGIC + _record(_HEADER_OP, _str(profile) + _str(library))
    fh.write(start)
    offset = len(start)  # written so far; chunks are written as they are made
    schema_records = b"".join(
        _record(_SCHEMA, struct.pack("<H", k + 1) + _str(name) + _str(enc)
                + struct.pack("<I", len(data)) + data)
        for k, (name, enc, data) in enumerate(schemas))
    channel_records = b"".join(
        _record(_CHANNEL, struct.pack("<HH", k + 1, sid) + _str(topic) + _str(enc) + _map(meta))
        for k, (topic, enc, sid, meta) in enumerate(channels))
    # registered before the first message: the first chunk opens with them
    prefix = schema_records + channel_records
    chunk_indexes: list[bytes] = []
    i0 = 0
    while i0 < n_msg:
        # the writer closes a chunk after the first message that takes it past chunk_size
        s = int(msg_start[i0])
        p = len(prefix) if i0 == 0 else 0
        i1 = int(np.searchsorted(msg_end, s - p + chunk_size, side="right"))
        i1 = min(i1, n_msg - 1)
        e = int(msg_end[i1])
        ta, tb = s // W, -(-e // W)
        data = (prefix if i0 == 0 else b"") + rows(ta, tb)[s - ta * W:e - ta * W].tobytes()
        sl = slice(i0, i1 + 1)
        t0, t1 = int(msg_time[sl].min()), int(msg_time[sl].max())
        t1 = max(t1, 0)
        compressed = zstandard.compress(data)
        chunk = _record(_CHUNK, struct.pack("<QQQI", t0, t1, len(data), zlib.crc32(data))
                        + _str("zstd") + struct.pack("<Q", len(compressed)) + compressed)
        chunk_start = offset
        fh.write(chunk)
        offset += len(chunk)
        index_start = offset
        ch = msg_channel[sl]
        first = np.unique(ch, return_index=True)[1]
        index_offsets = []
        index_bytes = []
        pos = 0
        for c in ch[np.sort(first)].tolist():
            sel = ch == c
            rec = np.empty((int(sel.sum()), 2), dtype="<u8")
            rec[:, 0] = msg_time[sl][sel]
            rec[:, 1] = msg_start[sl][sel] - s + p
            r = _record(_MESSAGE_INDEX, struct.pack("<HI", c, rec.nbytes) + rec.tobytes())
            index_offsets.append((c, index_start + pos))
            index_bytes.append(r)
            pos += len(r)
        fh.write(b"".join(index_bytes))
        offset += pos
        offsets = b"".join(struct.pack("<HQ", c, o) for c, o in index_offsets)
        chunk_indexes.append(_record(_CHUNK_INDEX, struct.pack("<QQQQ", t0, t1, chunk_start,
                                                               len(chunk))
                                     + struct.pack("<I", len(offsets)) + offsets
                                     + struct.pack("<Q", pos) + _str("zstd")
                                     + struct.pack("<QQ", len(compressed), len(data))))
        i0 = i1 + 1
    data_end = _record(_DATA_END, struct.pack("<I", 0))
    fh.write(data_end)
    offset += len(data_end)

    summary_start = offset
    # per channel in the order of its first message
    counts = b"".join(struct.pack("<HQ", c, T * sum(b.channel == c for b in blocks))
                      for c in dict.fromkeys(b.channel for b in blocks)) if T else b""
    start_t = int(np.min(log_time)) if T else 0
    end_t = max(int(np.max(log_time)), 0) if T else 0
    stats = _record(_STATISTICS, struct.pack("<QHIIII", n_msg, len(schemas), len(channels), 0,
                                             0, len(chunk_indexes))
                    + struct.pack("<QQ", start_t, end_t) + struct.pack("<I", len(counts))
                    + counts)
    groups = [(_SCHEMA, schema_records), (_CHANNEL, channel_records), (_STATISTICS, stats),
              (_CHUNK_INDEX, b"".join(chunk_indexes)), (_ATTACHMENT_INDEX, b""),
              (_METADATA_INDEX, b"")]
    summary = b""
    offsets_rec = b""
    for op, body in groups:
        offsets_rec += _record(_SUMMARY_OFFSET, struct.pack("<BQQ", op,
                                                            summary_start + len(summary),
                                                            len(body)))
        summary += body
    summary_offset_start = summary_start + len(summary)
    summary += offsets_rec
    crc = zlib.crc32(summary)
    crc = zlib.crc32(struct.pack("<BQQQ", _FOOTER, 20, summary_start if summary else 0,
                                 summary_offset_start), crc)
    fh.write(summary)
    fh.write(_record(_FOOTER, struct.pack("<QQI", summary_start if summary else 0,
                                          summary_offset_start, crc)))
    fh.write(_MAGIC)
