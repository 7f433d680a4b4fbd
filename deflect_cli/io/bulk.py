"""Bulk decoding of serialised ROS messages into numeric tables, many messages of one type at once.

Role: the fast path of the reader. Instead of one Python object per message (rosbags'
deserialisers), the raw bytes of all messages of a topic are parsed by compiled loops straight
into numpy arrays. Hand-written because no library decodes ROS messages in bulk: rosbags and the
``mcap`` support packages build a Python object per message (50–150k messages/s here), which is
the whole cost of reading a recording.

API::

    decode_bulk(msgtype, raws, ros1) -> ImuTable | JointStateTable | PoseTable
        | PoseCovTable | TransformTable | OdometryTable | TFTable | None
    pack(raws) -> Packed            # list of bytes-like -> one buffer + start/size

``raws`` is a :class:`Packed` (one uint8 buffer plus per-message ``start``/``size``) or a sequence
of bytes-like objects; ``ros1`` selects ROS1 serialisation (no alignment, strings without NUL,
``Header.seq``) instead of ROS2 CDR. ``None`` is returned for a message type without a decoder.

Wire formats. CDR (ROS2): a 4-byte encapsulation header ``00 00`` (big-endian) or ``00 01``
(little-endian) plus two option bytes; every primitive aligned to its size relative to the
first byte after that header (XCDR1); strings are a uint32 length that counts the NUL, then the
bytes and the NUL; sequences a uint32 count (a float64 sequence is aligned to 8 only when it is
not empty). ROS1: little-endian, no alignment, strings a uint32 length without NUL,
``Header`` is ``uint32 seq, uint32 sec, uint32 nsec, string frame_id``.

Validation follows rosbags' deserialisers, so that a message decodes here iff it decodes there:
every length is checked against the message's size, a CDR string must end in NUL, strings must be
UTF-8, a CDR message may have at most 3 trailing bytes (padding) and a ROS1 message none. A
message that fails is reported per message (``ok`` False) and its row holds NaN, stamp 0 and
string index -1; no message is ever read out of its bounds.

Conventions: ``stamp_ns`` is int64 ``sec * 1e9 + nanosec`` with ``sec`` read as int32 (as
rosbags does, for ROS1 too); quaternions xyzw as in the messages; strings interned: each table
holds a tuple of the distinct strings (``frames``; ``layouts`` for joint-name lists) and int32
indices into it, in order of first appearance. The numeric fields of a fixed-size type are
column views of one (N, W) block (strided, not copied).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numba
import numpy as np
from llvmlite import ir
from numba.core import types
from numba.extending import intrinsic
from numpy.typing import NDArray

from .msgtypes import (
    IMU,
    JOINT_STATE,
    ODOMETRY,
    POSE_COV_STAMPED,
    POSE_STAMPED,
    TFMESSAGE,
    TRANSFORM_STAMPED,
)

__all__ = [
    "BULK_TYPES",
    "ImuTable",
    "imu_rows",
    "JointStateTable",
    "OdometryTable",
    "Packed",
    "PoseCovTable",
    "PoseTable",
    "TFTable",
    "TransformTable",
    "decode_bulk",
    "pack",
]

_NATIVE_LE = sys.byteorder == "little"

Bool = NDArray[np.bool_]
I32 = NDArray[np.int32]
I64 = NDArray[np.int64]
F64 = NDArray[np.float64]
U8 = NDArray[np.uint8]

# --------------------------------------------------------------------------------------------
# input


@dataclass(frozen=True)
class Packed:
    """Raw messages in one buffer: message ``i`` is ``buf[start[i]:start[i] + size[i]]``.

    buf : (B,) uint8
    start, size : (N,) int64
    """

    buf: U8
    start: I64
    size: I64

    def __len__(self) -> int:
        return int(self.start.shape[0])

    def message(self, i: int) -> bytes:
        """The raw bytes of message ``i``."""
        s = int(self.start[i])
        return self.buf[s:s + int(self.size[i])].tobytes()


def pack(raws: Sequence[bytes | bytearray | memoryview]) -> Packed:
    """Concatenate raw messages into a :class:`Packed` buffer."""
    size = np.fromiter((len(r) if not isinstance(r, memoryview) else r.nbytes for r in raws),
                       dtype=np.int64, count=len(raws))
    start = np.zeros(len(raws), dtype=np.int64)
    if len(raws) > 1:
        np.cumsum(size[:-1], out=start[1:])
    buf = np.frombuffer(b"".join(raws), dtype=np.uint8)
    return Packed(buf, start, size)


def _as_packed(raws: Packed | Sequence[bytes | bytearray | memoryview]) -> Packed:
    if isinstance(raws, Packed):
        return raws
    return pack(raws)


# --------------------------------------------------------------------------------------------
# tables


@dataclass(frozen=True)
class _Stamped:
    """Per message: ``ok`` (N,) bool, ``stamp_ns`` (N,) int64, ``frame_id`` (N,) int32 index
    into ``frames`` (-1 where not ok)."""

    ok: Bool
    stamp_ns: I64
    frame_id: I32
    frames: tuple[str, ...]

    def __len__(self) -> int:
        return int(self.ok.shape[0])


@dataclass(frozen=True)
class ImuTable(_Stamped):
    """``sensor_msgs/msg/Imu``: orientation (N, 4) xyzw, angular_velocity and
    linear_acceleration (N, 3), each covariance (N, 9) row-major."""

    orientation: F64
    orientation_covariance: F64
    angular_velocity: F64
    angular_velocity_covariance: F64
    linear_acceleration: F64
    linear_acceleration_covariance: F64


@dataclass(frozen=True)
class JointStateTable(_Stamped):
    """``sensor_msgs/msg/JointState``.

    layout : (N,) int32 index into ``layouts`` (the distinct name tuples), -1 where not ok
    position, velocity, effort : (sum of lengths,) float64, the messages' arrays concatenated
    position_len, velocity_len, effort_len : (N,) int64 per message (0 where not ok); message
    ``i``'s positions are ``position[position_start[i]:][:position_len[i]]``
    """

    layout: I32
    layouts: tuple[tuple[str, ...], ...]
    position: F64
    position_len: I64
    velocity: F64
    velocity_len: I64
    effort: F64
    effort_len: I64

    @property
    def position_start(self) -> I64:
        """(N,) offset of each message's positions in ``position``."""
        return _starts(self.position_len)

    @property
    def velocity_start(self) -> I64:
        """(N,) offset of each message's velocities in ``velocity``."""
        return _starts(self.velocity_len)

    @property
    def effort_start(self) -> I64:
        """(N,) offset of each message's efforts in ``effort``."""
        return _starts(self.effort_len)


def _starts(lengths: I64) -> I64:
    out = np.zeros(lengths.shape[0], dtype=np.int64)
    if lengths.shape[0] > 1:
        np.cumsum(lengths[:-1], out=out[1:])
    return out


@dataclass(frozen=True)
class PoseTable(_Stamped):
    """``geometry_msgs/msg/PoseStamped``: position (N, 3), orientation (N, 4) xyzw."""

    position: F64
    orientation: F64


@dataclass(frozen=True)
class PoseCovTable(PoseTable):
    """``geometry_msgs/msg/PoseWithCovarianceStamped``: + covariance (N, 36) row-major."""

    covariance: F64


@dataclass(frozen=True)
class TransformTable(_Stamped):
    """``geometry_msgs/msg/TransformStamped``: child_frame_id (N,) int32 into ``frames``,
    translation (N, 3), rotation (N, 4) xyzw."""

    child_frame_id: I32
    translation: F64
    rotation: F64


@dataclass(frozen=True)
class OdometryTable(_Stamped):
    """``nav_msgs/msg/Odometry``: child_frame_id (N,) int32 into ``frames``; pose position
    (N, 3), orientation (N, 4) xyzw, pose_covariance (N, 36); twist_linear, twist_angular (N, 3),
    twist_covariance (N, 36)."""

    child_frame_id: I32
    position: F64
    orientation: F64
    pose_covariance: F64
    twist_linear: F64
    twist_angular: F64
    twist_covariance: F64


@dataclass(frozen=True)
class TFTable:
    """``tf2_msgs/msg/TFMessage``: per message ``ok`` (N,) bool and ``count`` (N,) int64
    transforms (0 where not ok); per transform (M = ``count.sum()``): ``msg`` (M,) int64 the
    message index, ``stamp_ns`` (M,) int64, ``frame_id`` and ``child_frame_id`` (M,) int32 into
    ``frames``, ``translation`` (M, 3), ``rotation`` (M, 4) xyzw."""

    ok: Bool
    count: I64
    msg: I64
    stamp_ns: I64
    frame_id: I32
    child_frame_id: I32
    frames: tuple[str, ...]
    translation: F64
    rotation: F64

    def __len__(self) -> int:
        return int(self.ok.shape[0])


Table = (ImuTable | JointStateTable | PoseTable | PoseCovTable | TransformTable | OdometryTable
         | TFTable)

# --------------------------------------------------------------------------------------------
# compiled primitives. Positions are absolute indices into the buffer; ``org`` is where CDR
# alignment counts from (the byte after the encapsulation header), ``end`` one past the message.


@numba.njit(cache=True, inline="always")
def _u32(b, p, le):  # type: ignore[no-untyped-def]
    if le:
        return (np.int64(b[p]) | (np.int64(b[p + 1]) << 8) | (np.int64(b[p + 2]) << 16)
                | (np.int64(b[p + 3]) << 24))
    return (np.int64(b[p + 3]) | (np.int64(b[p + 2]) << 8) | (np.int64(b[p + 1]) << 16)
            | (np.int64(b[p]) << 24))


@numba.njit(cache=True, inline="always")
def _i32(b, p, le):  # type: ignore[no-untyped-def]
    u = _u32(b, p, le)
    return u - 4294967296 if u >= 2147483648 else u


@intrinsic
def _load_u64(typingctx, arr, idx):  # type: ignore[no-untyped-def]
    """The 8 bytes at ``arr[idx]`` as one unaligned native uint64 load (no bounds check)."""
    sig = types.uint64(arr, idx)

    def codegen(context, builder, sig, args):  # type: ignore[no-untyped-def]
        ary = context.make_array(sig.args[0])(context, builder, args[0])
        ptr = builder.gep(ary.data, [args[1]])
        return builder.load(builder.bitcast(ptr, ir.IntType(64).as_pointer()), align=1)

    return sig, codegen


@intrinsic
def _bits_f64(typingctx, u):  # type: ignore[no-untyped-def]
    """uint64 bits reinterpreted as float64."""
    sig = types.float64(u)

    def codegen(context, builder, sig, args):  # type: ignore[no-untyped-def]
        return builder.bitcast(args[0], ir.DoubleType())

    return sig, codegen


@intrinsic
def _bswap64(typingctx, u):  # type: ignore[no-untyped-def]
    """uint64 with its bytes reversed."""
    sig = types.uint64(u)

    def codegen(context, builder, sig, args):  # type: ignore[no-untyped-def]
        return builder.bswap(args[0])

    return sig, codegen


@numba.njit(cache=True, inline="always")
def _f64(b, p, le):  # type: ignore[no-untyped-def]
    """The float64 at ``b[p:p + 8]`` (the caller checked the bounds); ``le`` little-endian."""
    u = _load_u64(b, p)
    if le != _NATIVE_LE:
        u = _bswap64(u)
    return _bits_f64(u)


@numba.njit(cache=True, inline="always")
def _align(p, org, n, cdr):  # type: ignore[no-untyped-def]
    if not cdr:
        return p
    return org + ((p - org + n - 1) & -n)


@numba.njit(cache=True)
def _string(b, p, end, org, cdr, le):  # type: ignore[no-untyped-def]
    """(next position or -1, start, length) of the string at ``p`` (length without NUL)."""
    p = _align(p, org, 4, cdr)
    if p < 0 or p + 4 > end:
        return -1, 0, 0
    n = _u32(b, p, le)
    if cdr:
        if n < 1 or p + 4 + n > end or b[p + 4 + n - 1] != 0:
            return -1, 0, 0
        return p + 4 + n, p + 4, n - 1
    if p + 4 + n > end:
        return -1, 0, 0
    return p + 4 + n, p + 4, n


@numba.njit(cache=True)
def _floats(b, p, end, org, cdr, le, k, out, row, col):  # type: ignore[no-untyped-def]
    """Read ``k`` float64 at ``p`` (aligned) into ``out[row, col:col + k]``; next position or
    -1."""
    if p < 0:
        return -1
    p = _align(p, org, 8, cdr)
    if p + 8 * k > end:
        return -1
    for j in range(k):
        out[row, col + j] = _f64(b, p + 8 * j, le)
    return p + 8 * k


@numba.njit(cache=True)
def _header(b, p, end, org, cdr, le):  # type: ignore[no-untyped-def]
    """(next position or -1, stamp_ns, frame start, frame length) of a std_msgs/Header."""
    if not cdr:
        p += 4  # seq
    p = _align(p, org, 4, cdr)
    if p + 8 > end:
        return -1, 0, 0, 0
    sec = _i32(b, p, le)
    nsec = _u32(b, p + 4, le)
    q, s, n = _string(b, p + 8, end, org, cdr, le)
    return q, sec * 1_000_000_000 + nsec, s, n


@numba.njit(cache=True)
def _begin(b, s, size, ros1):  # type: ignore[no-untyped-def]
    """(position, origin, little-endian) for the message at ``s``; position -1 if bad."""
    if ros1:
        return s, s, True
    if size < 4 or b[s] != 0 or b[s + 1] > 1:
        return -1, s, True
    return s + 4, s + 4, b[s + 1] == 1


@numba.njit(cache=True)
def _finish(p, s, org, size, ros1):  # type: ignore[no-untyped-def]
    """Whether a message parsed to ``p`` ends where rosbags accepts it."""
    if p < 0:
        return False
    if ros1:
        return p - s == size
    return not (p - org + 4 + 3 < size)


# --------------------------------------------------------------------------------------------
# compiled per-type kernels: one loop over the messages each


@numba.njit(cache=True)
def _k_imu(b, starts, sizes, ros1, ok, stamp, fs, fl, vals):  # type: ignore[no-untyped-def]
    """vals (N, 37): orientation 4, cov 9, angular velocity 3, cov 9, linear acc 3, cov 9."""
    cdr = not ros1
    for i in range(starts.shape[0]):
        s = starts[i]
        size = sizes[i]
        end = s + size
        p, org, le = _begin(b, s, size, ros1)
        if p >= 0:
            p, t, a, k = _header(b, p, end, org, cdr, le)
            stamp[i], fs[i], fl[i] = t, a, k
        p = _floats(b, p, end, org, cdr, le, 13, vals, i, 0)
        p = _floats(b, p, end, org, cdr, le, 12, vals, i, 13)
        p = _floats(b, p, end, org, cdr, le, 12, vals, i, 25)
        ok[i] = _finish(p, s, org, size, ros1)
        if not ok[i]:
            stamp[i] = 0
            vals[i, :] = np.nan


@numba.njit(cache=True)
def _k_pose(b, starts, sizes, ros1, ncov, ok, stamp, fs, fl, vals):  # type: ignore[no-untyped-def]
    """PoseStamped (ncov 0) or PoseWithCovarianceStamped (ncov 36): vals (N, 7 + ncov)."""
    cdr = not ros1
    for i in range(starts.shape[0]):
        s = starts[i]
        size = sizes[i]
        end = s + size
        p, org, le = _begin(b, s, size, ros1)
        if p >= 0:
            p, t, a, k = _header(b, p, end, org, cdr, le)
            stamp[i], fs[i], fl[i] = t, a, k
        p = _floats(b, p, end, org, cdr, le, 7 + ncov, vals, i, 0)
        ok[i] = _finish(p, s, org, size, ros1)
        if not ok[i]:
            stamp[i] = 0
            vals[i, :] = np.nan


# _k_transform and _k_odometry differ only in their float count, a constant each, which the
# compiler unrolls: one kernel taking it from vals.shape decoded TransformStamped ~17% slower
# (3.1-3.3 against 3.6-4.4 M msg/s, 200,000 messages, 3 pairs of runs).
@numba.njit(cache=True)
def _k_transform(b, starts, sizes, ros1, ok, stamp, fs, fl, cs, cl, vals):  # type: ignore[no-untyped-def]
    """TransformStamped: vals (N, 7) translation, rotation."""
    cdr = not ros1
    for i in range(starts.shape[0]):
        s = starts[i]
        size = sizes[i]
        end = s + size
        p, org, le = _begin(b, s, size, ros1)
        if p >= 0:
            p, t, a, k = _header(b, p, end, org, cdr, le)
            stamp[i], fs[i], fl[i] = t, a, k
        if p >= 0:
            p, a, k = _string(b, p, end, org, cdr, le)
            cs[i], cl[i] = a, k
        p = _floats(b, p, end, org, cdr, le, 7, vals, i, 0)
        ok[i] = _finish(p, s, org, size, ros1)
        if not ok[i]:
            stamp[i] = 0
            vals[i, :] = np.nan


@numba.njit(cache=True)
def _k_odometry(b, starts, sizes, ros1, ok, stamp, fs, fl, cs, cl, vals):  # type: ignore[no-untyped-def]
    """Odometry: vals (N, 85) pose 7, pose cov 36, twist 6, twist cov 36."""
    cdr = not ros1
    for i in range(starts.shape[0]):
        s = starts[i]
        size = sizes[i]
        end = s + size
        p, org, le = _begin(b, s, size, ros1)
        if p >= 0:
            p, t, a, k = _header(b, p, end, org, cdr, le)
            stamp[i], fs[i], fl[i] = t, a, k
        if p >= 0:
            p, a, k = _string(b, p, end, org, cdr, le)
            cs[i], cl[i] = a, k
        p = _floats(b, p, end, org, cdr, le, 85, vals, i, 0)
        ok[i] = _finish(p, s, org, size, ros1)
        if not ok[i]:
            stamp[i] = 0
            vals[i, :] = np.nan


@numba.njit(cache=True)
def _seq_count(b, p, end, org, cdr, le, minimum):  # type: ignore[no-untyped-def]
    """(position after the count or -1, count) of a sequence whose elements need at least
    ``minimum`` bytes each (rosbags' check)."""
    if p < 0:
        return -1, 0
    p = _align(p, org, 4, cdr)
    if p + 4 > end:
        return -1, 0
    n = _u32(b, p, le)
    if p + 4 + n * minimum > end:
        return -1, 0
    return p + 4, n


@numba.njit(cache=True)
def _float_seq(b, p, end, org, cdr, le, fill, out, o):  # type: ignore[no-untyped-def]
    """(next position or -1, count) of a float64 sequence; with ``fill``, values to out[o:]."""
    p, n = _seq_count(b, p, end, org, cdr, le, 8)
    if p < 0:
        return -1, 0
    if n:
        p = _align(p, org, 8, cdr)
        if p + 8 * n > end:
            return -1, 0
        if fill:
            for j in range(n):
                out[o + j] = _f64(b, p + 8 * j, le)
    return p + 8 * n, n


@numba.njit(cache=True)
def _k_joint(b, starts, sizes, ros1, fill, ok, stamp, fs, fl, counts, offs,  # type: ignore[no-untyped-def]
             ns, nl, pos, vel, eff):
    """JointState. Pass 1 (``fill`` False): ok, stamp, frame, counts (N, 4) of names,
    positions, velocities, efforts. Pass 2: for ok messages, names (start ns, length nl) and
    values at the offsets offs (N, 4) into ns/nl, pos, vel, eff."""
    cdr = not ros1
    for i in range(starts.shape[0]):
        if fill and not ok[i]:
            continue
        s = starts[i]
        size = sizes[i]
        end = s + size
        p, org, le = _begin(b, s, size, ros1)
        if p >= 0:
            p, t, a, k = _header(b, p, end, org, cdr, le)
            stamp[i], fs[i], fl[i] = t, a, k
        p, n = _seq_count(b, p, end, org, cdr, le, 4 if ros1 else 5)
        for j in range(n):
            if p < 0:
                break
            p, st, ln = _string(b, p, end, org, cdr, le)
            if fill:
                ns[offs[i, 0] + j] = st
                nl[offs[i, 0] + j] = ln
        if fill:
            p, _ = _float_seq(b, p, end, org, cdr, le, True, pos, offs[i, 1])
            p, _ = _float_seq(b, p, end, org, cdr, le, True, vel, offs[i, 2])
            p, _ = _float_seq(b, p, end, org, cdr, le, True, eff, offs[i, 3])
            continue
        counts[i, 0] = n
        p, c1 = _float_seq(b, p, end, org, cdr, le, False, pos, 0)
        p, c2 = _float_seq(b, p, end, org, cdr, le, False, vel, 0)
        p, c3 = _float_seq(b, p, end, org, cdr, le, False, eff, 0)
        counts[i, 1], counts[i, 2], counts[i, 3] = c1, c2, c3
        ok[i] = _finish(p, s, org, size, ros1)


@numba.njit(cache=True)
def _k_tf(b, starts, sizes, ros1, fill, ok, counts, offs, stamp, fs, fl, cs, cl,  # type: ignore[no-untyped-def]
          vals):
    """TFMessage. Pass 1: ok and counts (N,). Pass 2: per transform at offs[i] + j: stamp,
    frame (fs, fl), child (cs, cl), vals (M, 7)."""
    cdr = not ros1
    scratch = np.empty((1, 7), np.float64)
    for i in range(starts.shape[0]):
        if fill and not ok[i]:
            continue
        s = starts[i]
        size = sizes[i]
        end = s + size
        p, org, le = _begin(b, s, size, ros1)
        # each TransformStamped needs >= 1 byte for rosbags' check (ROS1: 0)
        p, n = _seq_count(b, p, end, org, cdr, le, 0 if ros1 else 1)
        for j in range(n):
            if p < 0:
                break
            k = offs[i] + j
            if fill:
                p, t, a, c = _header(b, p, end, org, cdr, le)
                stamp[k], fs[k], fl[k] = t, a, c
                if p >= 0:
                    p, a, c = _string(b, p, end, org, cdr, le)
                    cs[k], cl[k] = a, c
                p = _floats(b, p, end, org, cdr, le, 7, vals, k, 0)
            else:
                p, _, _, _ = _header(b, p, end, org, cdr, le)
                if p >= 0:
                    p, _, _ = _string(b, p, end, org, cdr, le)
                p = _floats(b, p, end, org, cdr, le, 7, scratch, 0, 0)
        if not fill:
            counts[i] = n
            ok[i] = _finish(p, s, org, size, ros1)


# --------------------------------------------------------------------------------------------
# string interning: hash in compiled code, verify every match byte for byte, decode each
# distinct string once in Python


@numba.njit(cache=True)
def _hash_spans(b, st, ln):  # type: ignore[no-untyped-def]
    """FNV-1a 64 of each span ``b[st[i]:st[i] + ln[i]]``, mixed with its length."""
    out = np.empty(st.shape[0], np.uint64)
    for i in range(st.shape[0]):
        h = np.uint64(14695981039346656037)
        for j in range(ln[i]):
            h = (h ^ np.uint64(b[st[i] + j])) * np.uint64(1099511628211)
        out[i] = (h ^ np.uint64(ln[i])) * np.uint64(1099511628211)
    return out


@numba.njit(cache=True)
def _same_spans(b, st, ln, rs, rl):  # type: ignore[no-untyped-def]
    """Whether span i equals span (rs[i], rl[i]), for every i."""
    for i in range(st.shape[0]):
        if ln[i] != rl[i]:
            return False
        for j in range(ln[i]):
            if b[st[i] + j] != b[rs[i] + j]:
                return False
    return True


@numba.njit(cache=True)
def _hash_seqs(ids, off, n):  # type: ignore[no-untyped-def]
    """FNV-1a 64 of each sequence ``ids[off[i]:off[i] + n[i]]``."""
    out = np.empty(off.shape[0], np.uint64)
    for i in range(off.shape[0]):
        h = np.uint64(14695981039346656037)
        for j in range(n[i]):
            h = (h ^ np.uint64(ids[off[i] + j] + 1)) * np.uint64(1099511628211)
        out[i] = (h ^ np.uint64(n[i])) * np.uint64(1099511628211)
    return out


@numba.njit(cache=True)
def _same_seqs(ids, off, n, ro, rn):  # type: ignore[no-untyped-def]
    for i in range(off.shape[0]):
        if n[i] != rn[i]:
            return False
        for j in range(n[i]):
            if ids[off[i] + j] != ids[ro[i] + j]:
                return False
    return True


def _groups(h: NDArray[np.uint64]) -> tuple[I64, I64]:
    """(first index of each group in order of appearance, group of each element)."""
    if h.shape[0] and bool((h == h[0]).all()):  # one string for all (a topic's frame id)
        return np.zeros(1, dtype=np.int64), np.zeros(h.shape[0], dtype=np.int64)
    _, first, inv = np.unique(h, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(order.shape[0])
    return first[order].astype(np.int64), rank[inv.reshape(-1)].astype(np.int64)


def _groups_exact(keys: Sequence[Any]) -> tuple[I64, I64]:
    """:func:`_groups` by exact keys in Python (the fallback after a hash collision)."""
    seen: dict[Any, int] = {}
    first: list[int] = []
    grp = np.empty(len(keys), dtype=np.int64)
    for i, key in enumerate(keys):
        g = seen.get(key)
        if g is None:
            g = seen[key] = len(first)
            first.append(i)
        grp[i] = g
    return np.asarray(first, dtype=np.int64), grp


def _intern_spans(b: U8, st: I64, ln: I64, sel: Bool) -> tuple[I32, tuple[str, ...], Bool]:
    """Intern the spans where ``sel``: (index (n,) int32 or -1, distinct strings, bad (n,) where
    the bytes are not UTF-8)."""
    n = st.shape[0]
    idx = np.full(n, -1, dtype=np.int32)
    bad = np.zeros(n, dtype=bool)
    rows = np.flatnonzero(sel)
    if rows.size == 0:
        return idx, (), bad
    s, ln_ = st[rows], ln[rows]
    first, grp = _groups(_hash_spans(b, s, ln_))
    if not _same_spans(b, s, ln_, s[first][grp], ln_[first][grp]):  # a hash collision
        first, grp = _groups_exact([b[a:a + k].tobytes()
                                    for a, k in zip(s.tolist(), ln_.tolist(), strict=True)])
    texts: list[str] = []
    remap = np.empty(first.shape[0], dtype=np.int32)
    for g, r in enumerate(first.tolist()):
        try:
            text = b[s[r]:s[r] + ln_[r]].tobytes().decode()
        except UnicodeDecodeError:
            remap[g] = -1
            continue
        remap[g] = len(texts)
        texts.append(text)
    idx[rows] = remap[grp]
    bad[rows] = idx[rows] < 0
    return idx, tuple(texts), bad


def _intern_seqs(ids: I32, off: I64, n: I64, sel: Bool, names: tuple[str, ...]
                 ) -> tuple[I32, tuple[tuple[str, ...], ...]]:
    """Intern the sequences ``ids[off[i]:off[i] + n[i]]`` where ``sel`` as tuples of names."""
    out = np.full(off.shape[0], -1, dtype=np.int32)
    rows = np.flatnonzero(sel)
    if rows.size == 0:
        return out, ()
    o, k = off[rows], n[rows]
    first, grp = _groups(_hash_seqs(ids, o, k))
    if not _same_seqs(ids, o, k, o[first][grp], k[first][grp]):  # a hash collision
        first, grp = _groups_exact([tuple(ids[a:a + c].tolist())
                                    for a, c in zip(o.tolist(), k.tolist(), strict=True)])
    layouts = tuple(tuple(names[j] for j in ids[o[r]:o[r] + k[r]].tolist())
                    for r in first.tolist())
    out[rows] = grp.astype(np.int32)
    return out, layouts


# --------------------------------------------------------------------------------------------
# decode_bulk


def _stamped(p: Packed, ros1: bool, extra: int, kernel: Any, width: int, child: bool
             ) -> tuple[Bool, I64, I32, I32, tuple[str, ...], F64]:
    """Run a fixed-size kernel; (ok, stamp, frame, child, frames, vals (N, width))."""
    n = len(p)
    ok = np.zeros(n, dtype=bool)
    stamp = np.zeros(n, dtype=np.int64)
    fs = np.zeros(n, dtype=np.int64)
    fl = np.zeros(n, dtype=np.int64)
    cs = np.zeros(n, dtype=np.int64)
    cl = np.zeros(n, dtype=np.int64)
    vals = np.empty((n, width))
    args: tuple[Any, ...] = (p.buf, p.start, p.size, ros1)
    if extra >= 0:
        args += (extra,)
    if child:
        kernel(*args, ok, stamp, fs, fl, cs, cl, vals)
    else:
        kernel(*args, ok, stamp, fs, fl, vals)
    if child:
        st = np.concatenate([fs, cs])
        ln = np.concatenate([fl, cl])
        idx, frames, bad = _intern_spans(p.buf, st, ln, np.concatenate([ok, ok]))
        ok &= ~(bad[:n] | bad[n:])
        fid, cid = idx[:n], idx[n:]
    else:
        fid, frames, bad = _intern_spans(p.buf, fs, fl, ok)
        ok &= ~bad
        cid = np.full(n, -1, dtype=np.int32)
    if bad.any():  # strings that are not UTF-8: blank those rows too
        stamp[~ok] = 0
        fid[~ok] = -1
        cid[~ok] = -1
        vals[~ok] = np.nan
    return ok, stamp, fid, cid, frames, vals


def _decode_joint(p: Packed, ros1: bool) -> JointStateTable:
    n = len(p)
    ok = np.zeros(n, dtype=bool)
    stamp = np.zeros(n, dtype=np.int64)
    fs = np.zeros(n, dtype=np.int64)
    fl = np.zeros(n, dtype=np.int64)
    counts = np.zeros((n, 4), dtype=np.int64)
    offs = np.zeros((n, 4), dtype=np.int64)
    e64, ef = np.zeros(0, np.int64), np.zeros(0)
    _k_joint(p.buf, p.start, p.size, ros1, False, ok, stamp, fs, fl, counts, offs,
             e64, e64, ef, ef, ef)
    counts[~ok] = 0
    np.cumsum(counts[:-1], axis=0, out=offs[1:])
    tot = counts.sum(axis=0)
    ns = np.zeros(tot[0], np.int64)
    nl = np.zeros(tot[0], np.int64)
    pos, vel, eff = np.empty(tot[1]), np.empty(tot[2]), np.empty(tot[3])
    _k_joint(p.buf, p.start, p.size, ros1, True, ok, stamp, fs, fl, counts, offs,
             ns, nl, pos, vel, eff)
    # frame ids and names share one interning pass; a message with a non-UTF-8 string fails
    msg_of_name = np.repeat(np.arange(n), counts[:, 0])
    idx, strings, bad = _intern_spans(p.buf, np.concatenate([fs, ns]), np.concatenate([fl, nl]),
                                      np.concatenate([ok, np.ones(tot[0], dtype=bool)]))
    bad_msg = bad[:n].copy()
    np.logical_or.at(bad_msg, msg_of_name, bad[n:])
    fid, name_idx = idx[:n], idx[n:]
    # the frames tuple holds the frame ids only; names go into the layouts
    fid, frames = _reindex(fid, ok & ~bad_msg, strings)
    layout, layouts = _intern_seqs(name_idx, offs[:, 0], counts[:, 0], ok & ~bad_msg, strings)
    if bad_msg.any():
        ok &= ~bad_msg
        pos, vel, eff, counts = _drop_values(ok, counts, offs, pos, vel, eff)
    stamp[~ok] = 0
    fid[~ok] = -1
    layout[~ok] = -1
    return JointStateTable(ok, stamp, fid, frames, layout, layouts, pos, counts[:, 1].copy(),
                           vel, counts[:, 2].copy(), eff, counts[:, 3].copy())


def _reindex(idx: I32, sel: Bool, strings: tuple[str, ...]) -> tuple[I32, tuple[str, ...]]:
    """Renumber ``idx`` (into ``strings``) where ``sel`` to a tuple of the strings used there,
    in order of first appearance; -1 elsewhere."""
    out = np.full(idx.shape[0], -1, dtype=np.int32)
    used = idx[sel]
    if used.size == 0:
        return out, ()
    uniq, first, inv = np.unique(used, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(order.shape[0])
    out[sel] = rank[inv.reshape(-1)]
    return out, tuple(strings[int(k)] for k in uniq[order])


def _drop_values(ok: Bool, counts: I64, offs: I64, *flat: F64) -> tuple[Any, ...]:
    """Remove the values of messages no longer ok from the flat arrays (rare)."""
    out: list[Any] = []
    for col, arr in enumerate(flat, start=1):
        keep = np.repeat(ok, counts[:, col])
        out.append(arr[keep])
    counts = counts.copy()
    counts[~ok] = 0
    return (*out, counts)


def _decode_tf(p: Packed, ros1: bool) -> TFTable:
    n = len(p)
    ok = np.zeros(n, dtype=bool)
    counts = np.zeros(n, dtype=np.int64)
    offs = np.zeros(n, dtype=np.int64)
    e64 = np.zeros(0, np.int64)
    _k_tf(p.buf, p.start, p.size, ros1, False, ok, counts, offs, e64, e64, e64, e64, e64,
          np.zeros((0, 7)))
    counts[~ok] = 0
    np.cumsum(counts[:-1], out=offs[1:])
    m = int(counts.sum())
    stamp = np.zeros(m, np.int64)
    fs, fl, cs, cl = (np.zeros(m, np.int64) for _ in range(4))
    vals = np.empty((m, 7))
    _k_tf(p.buf, p.start, p.size, ros1, True, ok, counts, offs, stamp, fs, fl, cs, cl, vals)
    msg = np.repeat(np.arange(n, dtype=np.int64), counts)
    idx, frames, bad = _intern_spans(p.buf, np.concatenate([fs, cs]), np.concatenate([fl, cl]),
                                     np.ones(2 * m, dtype=bool))
    bad_t = bad[:m] | bad[m:]
    if bad_t.any():
        bad_msg = np.zeros(n, dtype=bool)
        np.logical_or.at(bad_msg, msg, bad_t)
        keep = ~bad_msg[msg]
        ok &= ~bad_msg
        counts[bad_msg] = 0
        fid, cid = idx[:m][keep], idx[m:][keep]
        both, frames = _reindex(np.concatenate([fid, cid]), np.ones(2 * fid.shape[0], bool),
                                frames)
        fid, cid = both[:fid.shape[0]], both[fid.shape[0]:]
        msg, stamp, vals = msg[keep], stamp[keep], vals[keep]
    else:
        fid, cid = idx[:m], idx[m:]
    return TFTable(ok, counts, msg, stamp, fid, cid, frames, vals[:, :3].copy(),
                   vals[:, 3:].copy())


#: message types with a bulk decoder
BULK_TYPES = (IMU, JOINT_STATE, POSE_STAMPED, POSE_COV_STAMPED, TRANSFORM_STAMPED, ODOMETRY,
              TFMESSAGE)


@numba.njit(cache=True)
def _k_imu_rows(g, a, q, cov0, rows, max_g2, max_a2, nan, implausible, zero_accel, v, why):  # type: ignore[no-untyped-def]  # noqa: E501
    for k in range(rows.shape[0]):
        i = rows[k]
        g0, g1, g2 = g[i, 0], g[i, 1], g[i, 2]
        a0, a1, a2 = a[i, 0], a[i, 1], a[i, 2]
        code = np.uint8(0)
        if not (np.isfinite(g0) and np.isfinite(g1) and np.isfinite(g2) and np.isfinite(a0)
                and np.isfinite(a1) and np.isfinite(a2)):
            code = nan
        elif (g0 * g0 + g1 * g1 + g2 * g2 > max_g2) or (a0 * a0 + a1 * a1 + a2 * a2 > max_a2):
            code = implausible
        elif a0 == 0.0 and a1 == 0.0 and a2 == 0.0:
            code = zero_accel
        why[k] = code
        q0, q1, q2, q3 = q[i, 0], q[i, 1], q[i, 2], q[i, 3]
        has = (cov0[i] != -1.0 and np.isfinite(q0) and np.isfinite(q1) and np.isfinite(q2)
               and np.isfinite(q3) and (q0 != 0.0 or q1 != 0.0 or q2 != 0.0 or q3 != 0.0))
        v[k, 0], v[k, 1], v[k, 2] = g0, g1, g2
        v[k, 3], v[k, 4], v[k, 5] = a0, a1, a2
        if has:
            v[k, 6], v[k, 7], v[k, 8], v[k, 9], v[k, 10] = q0, q1, q2, q3, 1.0
        else:
            v[k, 6], v[k, 7], v[k, 8], v[k, 9], v[k, 10] = np.nan, np.nan, np.nan, np.nan, 0.0


def imu_rows(table: ImuTable, rows: NDArray[np.int64], max_gyro: float, max_accel: float,
             codes: tuple[int, int, int]) -> tuple[F64, NDArray[np.uint8]]:
    """An Imu table's ``rows`` as reader rows, in one pass: (n, 11) gyro 3, accel 3,
    orientation 4 (NaN where the message gives none: covariance[0] = -1, non-finite or all
    zeros), 1.0 where it gives one; and per row a reason code (``codes``: non-finite values,
    implausible magnitudes (|gyro|² > max_gyro², |accel|² > max_accel²), a zero accelerometer;
    else 0), the first that applies, as :mod:`deflect_cli.io.decode` defines them."""
    n = rows.shape[0]
    v = np.empty((n, 11))
    why = np.empty(n, dtype=np.uint8)
    nan, implausible, zero = (np.uint8(c) for c in codes)
    _k_imu_rows(table.angular_velocity, table.linear_acceleration, table.orientation,
                np.ascontiguousarray(table.orientation_covariance[:, 0]), rows,
                max_gyro * max_gyro, max_accel * max_accel, nan, implausible, zero, v, why)
    return v, why


def decode_bulk(
    msgtype: str, raws: Packed | Sequence[bytes | bytearray | memoryview], ros1: bool
) -> Table | None:
    """Decode many serialised messages of one type into a table.

    Parameters
    ----------
    msgtype : ROS2-style name, e.g. ``"sensor_msgs/msg/Imu"`` (``pkg/Type`` is accepted too)
    raws : the messages: a :class:`Packed` buffer or a sequence of bytes-like objects (N)
    ros1 : ROS1 serialisation (True) or ROS2 CDR (False)

    Returns
    -------
    The table of ``msgtype`` (see the ``*Table`` classes), one row per message and ``ok`` False
    where a message does not parse; ``None`` when ``msgtype`` has no bulk decoder.
    """
    parts = msgtype.split("/")
    if len(parts) == 2:
        msgtype = f"{parts[0]}/msg/{parts[1]}"
    if msgtype not in BULK_TYPES:
        return None
    p = _as_packed(raws)
    buf = np.ascontiguousarray(p.buf, dtype=np.uint8)
    p = Packed(buf, np.ascontiguousarray(p.start, dtype=np.int64),
               np.ascontiguousarray(p.size, dtype=np.int64))
    if p.start.shape != p.size.shape or (len(p) and (
            int(p.start.min()) < 0 or int(p.size.min()) < 0
            or int((p.start + p.size).max()) > buf.shape[0])):
        raise ValueError("decode_bulk: message spans outside the buffer")
    if msgtype == JOINT_STATE:
        return _decode_joint(p, ros1)
    if msgtype == TFMESSAGE:
        return _decode_tf(p, ros1)
    if msgtype == IMU:
        ok, stamp, fid, _, frames, v = _stamped(p, ros1, -1, _k_imu, 37, False)
        return ImuTable(ok, stamp, fid, frames, v[:, 0:4], v[:, 4:13],
                        v[:, 13:16], v[:, 16:25], v[:, 25:28],
                        v[:, 28:37])
    if msgtype in (POSE_STAMPED, POSE_COV_STAMPED):
        ncov = 36 if msgtype == POSE_COV_STAMPED else 0
        ok, stamp, fid, _, frames, v = _stamped(p, ros1, ncov, _k_pose, 7 + ncov, False)
        if ncov:
            return PoseCovTable(ok, stamp, fid, frames, v[:, 0:3], v[:, 3:7],
                                v[:, 7:])
        return PoseTable(ok, stamp, fid, frames, v[:, 0:3], v[:, 3:7])
    if msgtype == TRANSFORM_STAMPED:
        ok, stamp, fid, cid, frames, v = _stamped(p, ros1, -1, _k_transform, 7, True)
        return TransformTable(ok, stamp, fid, frames, cid, v[:, 0:3], v[:, 3:7])
    assert msgtype == ODOMETRY
    ok, stamp, fid, cid, frames, v = _stamped(p, ros1, -1, _k_odometry, 85, True)
    return OdometryTable(ok, stamp, fid, frames, cid, v[:, 0:3], v[:, 3:7],
                         v[:, 7:43], v[:, 43:46], v[:, 46:49],
                         v[:, 49:85])
