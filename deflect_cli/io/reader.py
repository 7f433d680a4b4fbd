"""Read the requested streams of a recording into numeric series, in one streaming pass.

The pieces: :mod:`.sources` finds the format and yields messages, :mod:`.decode` turns each
stream's messages into numbers (one decoder per request, chosen by name), :mod:`.tf` composes
``/tf`` chains. Several requests may share a topic. Conventions: time is int64 ns; each stream
uses its header stamps (default) or the record/log time; quaternions xyzw.

Two paths, the same numbers. The fast path (:mod:`.rawsource` + :mod:`.bulk`) streams the
recording chunk by chunk and decodes each chunk's messages of a topic in one compiled call,
for the types :data:`~.bulk.BULK_TYPES` whose recorded definition is the standard one and whose
decoders all take bulk tables (:meth:`~.decode.Decoder.takes_bulk`); everything else (a custom
decoder, another type, a definition that differs from the standard) is read message by message
with rosbags, as is the whole recording when the fast path cannot read it (a compressed ROS2
bag, a damaged file: :class:`~.rawsource.RawSourceError`). ``DEFLECT_READER=rosbags`` (or
``read_streams(..., fast=False)``) forces the rosbags path, for comparisons.

A message that does not decode is skipped and counted (``undecodable``) in its stream; a
requested topic none of whose messages decodes is an error.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any, Literal

from ..errors import RecordingError, TopicError
from ..series import Series, StreamCounts
from .decode import DECODERS, Decoder
from .msgtypes import TFMESSAGE
from .sources import RecordingInfo, detect_format, one_line, open_source, recording_info
from .tf import TfStore, tf_chain

__all__ = ["READER_ENV", "STANDARD_FIELDS", "STANDARD_HEADER", "STANDARD_MD5", "STANDARD_TEXTS",
           "ReadResult", "StreamRequest", "fields_fingerprint", "read_streams",
           "standard_definition", "text_fingerprint"]

#: environment variable: ``rosbags`` forces the message-by-message path
READER_ENV = "DEFLECT_READER"


@dataclass(frozen=True)
class StreamRequest:
    """One stream to read.

    name : key in the result (e.g. ``"reference"``, ``"imu:link2"``, ``"marker:ee"``)
    topic : topic name
    decoder : the name of a :data:`~.decode.DECODERS` entry: ``"joint_states"``, ``"imu"``,
        ``"pose"``, or one a sensor kind registered
    time_source : ``"header"`` stamps (default) or ``"log"`` (record) time
    parent_frame, child_frame : frame selection for transforms, odometry and /tf chains
    optional : an absent topic is skipped (no series) instead of an error
    truth : the stream is a truth for scoring (never fused): the pipeline may read it as
        optional where truth is only nice to have (``deflect run``'s plots)
    """

    name: str
    topic: str
    decoder: str
    time_source: Literal["header", "log"] = "header"
    parent_frame: str | None = None
    child_frame: str | None = None
    optional: bool = False
    truth: bool = False


@dataclass
class ReadResult:
    """Series keyed by request name, their counts, warnings (one line each), file info."""

    series: dict[str, Series]
    counts: dict[str, StreamCounts]
    warnings: list[str]
    info: RecordingInfo


def _check_requests(
    path: Path, topics: dict[str, str], requests: Sequence[StreamRequest]
) -> None:
    names = [r.name for r in requests]
    if len(set(names)) != len(names):
        raise TopicError(f"{path}: duplicate stream names in {names}; give each its own name")
    for r in requests:
        if r.decoder not in DECODERS:
            raise TopicError(
                f"stream {r.name}: decoder {r.decoder!r} unknown; valid: {', '.join(DECODERS)}"
            )
        if r.topic not in topics:
            present = ", ".join(sorted(topics)) or "(none)"
            raise TopicError(f"topic {r.topic} not in {path}; topics present: {present}")
        found = topics[r.topic]
        accepted = DECODERS[r.decoder].msgtypes
        if found not in accepted:
            raise TopicError(
                f"topic {r.topic} has type {found}; a {r.decoder} stream needs "
                f"{' or '.join(accepted)}"
            )


#: fingerprints (:func:`fields_fingerprint`) of the fields of the standard types the bulk
#: decoder reads and of what they contain, ROS1 Noetic's and ROS2 Humble's (they differ in
#: Header alone); tests check them against rosbags' stores
STANDARD_FIELDS = {
    "builtin_interfaces/msg/Time": "cc10b8a8c45c918b",
    "geometry_msgs/msg/Point": "8fe7915479d7c0f7",
    "geometry_msgs/msg/Pose": "6db474808182d7f0",
    "geometry_msgs/msg/PoseStamped": "7cedaa4a0a7eb7d6",
    "geometry_msgs/msg/PoseWithCovariance": "8d4b029f789cb7bc",
    "geometry_msgs/msg/PoseWithCovarianceStamped": "6a91747ed2b3f39f",
    "geometry_msgs/msg/Quaternion": "c77ac95b43264c04",
    "geometry_msgs/msg/Transform": "2c64b8e5c7ef4bcf",
    "geometry_msgs/msg/TransformStamped": "98f41cb49fc75348",
    "geometry_msgs/msg/Twist": "bb7258a98a4cd9e0",
    "geometry_msgs/msg/TwistWithCovariance": "9f14b51e7d10ca71",
    "geometry_msgs/msg/Vector3": "8fe7915479d7c0f7",
    "nav_msgs/msg/Odometry": "d73dbafd21367c85",
    "sensor_msgs/msg/Imu": "9648f6f884538e3e",
    "sensor_msgs/msg/JointState": "0de98dfd0f820d74",
    "tf2_msgs/msg/TFMessage": "16bce664843b4f5c",
}
STANDARD_HEADER = {True: "56b8ff386c4cc30b", False: "50c87f1606f572c5"}  # ROS1: with seq
#: the md5sums ROS1 gives the standard types (a ROS1 bag's connections carry them)
STANDARD_MD5 = {
    "sensor_msgs/msg/Imu": "6a62c6daae103f4ff57a132d6f95cec2",
    "sensor_msgs/msg/JointState": "3066dcd76a6cfaef579bd0f34173e9fd",
    "geometry_msgs/msg/PoseStamped": "d3812c3cbc69362b77dc0b19b345f8f5",
    "geometry_msgs/msg/PoseWithCovarianceStamped": "953b798c0f514ff060a53a3498ce6246",
    "geometry_msgs/msg/TransformStamped": "b5764a33bfeb3588febc2682852579b0",
    "nav_msgs/msg/Odometry": "cd5e73d190d741a2f92e81eda573aca7",
    "tf2_msgs/msg/TFMessage": "94810edda583a504dfda3829e70d7eec",
}


#: hashes (:func:`text_fingerprint`) of the definitions rosbags writes for the standard types
#: (ROS1, ROS2 text): a recording whose text is one of these needs no parsing
STANDARD_TEXTS = {
    (True, "sensor_msgs/msg/Imu"): "e6d1e6d7e2e84d9a",
    (True, "sensor_msgs/msg/JointState"): "4689ed5ec887bb83",
    (True, "geometry_msgs/msg/PoseStamped"): "90c3a743e4354ff7",
    (True, "geometry_msgs/msg/PoseWithCovarianceStamped"): "4978dda4fae37851",
    (True, "geometry_msgs/msg/TransformStamped"): "963e4e693682c46f",
    (True, "nav_msgs/msg/Odometry"): "38c65c50f8bdc804",
    (True, "tf2_msgs/msg/TFMessage"): "b9a9b850ab19cc8e",
    (False, "sensor_msgs/msg/Imu"): "52decd2cbf297a7e",
    (False, "sensor_msgs/msg/JointState"): "3874088e4ed4eaa3",
    (False, "geometry_msgs/msg/PoseStamped"): "e35ad5eaada32974",
    (False, "geometry_msgs/msg/PoseWithCovarianceStamped"): "29a2ec1108d37a5c",
    (False, "geometry_msgs/msg/TransformStamped"): "e91ffa2879462ab1",
    (False, "nav_msgs/msg/Odometry"): "1a42a878b9eef14d",
    (False, "tf2_msgs/msg/TFMessage"): "945e81ce72b061d3",
}


def text_fingerprint(text: str) -> str:
    """A short hash of a message definition's text without comments, blank lines and extra
    spaces (texts equal but for those define the same fields)."""
    import hashlib

    lines = (" ".join(line.split("#", 1)[0].split()) for line in text.splitlines())
    return hashlib.sha1("\n".join(x for x in lines if x).encode()).hexdigest()[:16]


def fields_fingerprint(fields: Any) -> str:
    """A short hash of a type's fields as rosbags' parsers give them (names, kinds, types)."""
    import enum
    import hashlib

    def canon(x: Any) -> Any:
        if isinstance(x, enum.Enum):
            return x.name
        if isinstance(x, tuple | list):
            return tuple(canon(y) for y in x)
        return x

    return hashlib.sha1(repr(canon(fields)).encode()).hexdigest()[:16]


@cache
def standard_definition(msgtype: str, ros1: bool, encoding: str, text: str,
                        md5: str = "") -> bool:
    """Whether a recorded message definition has the standard layout of ``msgtype`` (the
    fields the bulk decoder reads, ROS1 Noetic's or ROS2 Humble's): a ROS1 connection's md5sum,
    else every type the text defines that the standard ones include has the same fields. An
    empty text (none recorded) counts as the standard one; one that does not parse, or
    differs, does not."""
    if ros1 and md5:
        return STANDARD_MD5.get(msgtype) == md5
    if not text.strip():
        return True
    if encoding in ("ros1msg", "ros2msg") and STANDARD_TEXTS.get(
            (ros1, msgtype)) == text_fingerprint(text):
        return True
    from rosbags.typesys import get_types_from_idl, get_types_from_msg

    try:
        types = (get_types_from_idl(text) if encoding in ("ros2idl", "omgidl")
                 else get_types_from_msg(text, msgtype))
    except Exception:  # rosbags' parsers raise several classes
        return False
    if msgtype not in types:
        return False
    for name, (_consts, fields) in types.items():
        want = STANDARD_HEADER[ros1] if name == "std_msgs/msg/Header" else STANDARD_FIELDS.get(
            name)
        if want is not None and fields_fingerprint(fields) != want:
            return False
    return True


class _Streams:
    """The decoders of one read, by topic, and the /tf store."""

    def __init__(self, path: Path, topics: dict[str, str],
                 requests: Sequence[StreamRequest]) -> None:
        requests = [r for r in requests if not (r.optional and r.topic not in topics)]
        _check_requests(path, topics, requests)
        self.requests = requests
        self.tf_reqs = [r for r in requests if topics[r.topic] == TFMESSAGE]
        self.tf_topics = {r.topic for r in self.tf_reqs}
        if self.tf_reqs:  # a chain may need edges from the other tf topic too
            self.tf_topics |= {
                t
                for t, mt in topics.items()
                if mt == TFMESSAGE and t.rstrip("/").split("/")[-1] in ("tf", "tf_static")
            }
        self.store = TfStore()
        self.decoders: dict[str, list[Decoder]] = {}
        self.by_name: dict[str, Decoder] = {}
        for r in requests:
            if r in self.tf_reqs:
                continue
            dec = DECODERS[r.decoder](r)
            self.decoders.setdefault(r.topic, []).append(dec)
            self.by_name[r.name] = dec

    @property
    def topics(self) -> set[str]:
        return set(self.decoders) | self.tf_topics

    def take(self, topic: str, msgtype: str, log_ns: int, m: Any) -> None:
        """One message (None: it did not deserialise)."""
        if m is None:
            if topic in self.tf_topics:
                self.store.undecodable[topic] = self.store.undecodable.get(topic, 0) + 1
            for d in self.decoders.get(topic, ()):
                d.undecodable += 1
            return
        if topic in self.tf_topics:
            self.store.add(topic, log_ns, m)
        for d in self.decoders.get(topic, ()):
            d.add(msgtype, log_ns, m)

    def finish(self, path: Path, warnings: list[str], errors: dict[str, str]
               ) -> tuple[dict[str, Series], dict[str, StreamCounts]]:
        series: dict[str, Series] = {}
        counts: dict[str, StreamCounts] = {}
        for r in self.requests:
            c = counts[r.name] = StreamCounts()
            if r in self.tf_reqs:
                bad = self.store.undecodable.get(r.topic, 0)
                total = self.store.messages.get(r.topic, 0) + (
                    bad if r.topic not in self.store.messages else 0)
                if bad and bad >= total:
                    raise _nothing_decodes(path, r.topic, bad, errors)
                series[r.name] = tf_chain(self.store, r, c)
            else:
                dec = self.by_name[r.name]
                bad = dec.undecodable
                if bad and not len(dec.reason):
                    raise _nothing_decodes(path, r.topic, bad, errors)
                series[r.name] = dec.finish(c, warnings)
                dec.release()
            if bad:
                c.read += bad
                c.drop("undecodable", bad)
                why = errors.get(r.topic)
                warnings.append(f"topic {r.topic}: {bad} messages do not decode, skipped"
                                + (f" (first: {why})" if why else ""))
        return series, counts


def _nothing_decodes(path: Path, topic: str, n: int, errors: dict[str, str]) -> RecordingError:
    why = errors.get(topic, "their bytes do not fit the message type")
    return RecordingError(f"{path}: topic {topic}: none of its {n} messages decodes ({why})")


def _fast_default() -> bool:
    return os.environ.get(READER_ENV, "").strip().lower() not in ("rosbags", "slow", "0", "off")


def read_streams(path: str | Path, requests: Sequence[StreamRequest], *,
                 fast: bool | None = None) -> ReadResult:
    """Read the requested streams of a recording in one pass.

    Parameters
    ----------
    path : a ``.bag`` file, a ``.mcap`` file or a ROS2 bag directory
    requests : the streams to read; several may share a topic
    fast : use the fast path where it applies (default: unless ``DEFLECT_READER=rosbags``);
        False reads every message with rosbags (the module docstring)

    Returns
    -------
    ReadResult
        ``series[name]`` is what the request's decoder returns: a JointStateSeries (union of
        joint names, NaN where a message lacked a joint), an ImuSeries (``quat_xyzw`` where the
        messages carry an orientation) or a PoseSeries (for a ``/tf`` topic: the chain composed
        from ``parent_frame`` to ``child_frame``).

    Raises
    ------
    RecordingError
        Missing, unknown or damaged recording (with nothing readable); a requested topic none
        of whose messages decodes.
    TopicError
        A requested topic absent (the message lists the topics present) or of the wrong type;
        a stream whose times are (nearly) all equal.
    """
    p = Path(path)
    fmt = detect_format(p)
    if fast if fast is not None else _fast_default():
        from .rawsource import RawSourceError, open_raw

        try:
            rec = open_raw(p)
        except RawSourceError:
            rec = None
        if rec is not None:
            try:
                return _read_fast(p, fmt, rec, requests)
            except RawSourceError:
                pass  # read it all again, with rosbags
    return _read_rosbags(p, fmt, requests)


def _read_rosbags(p: Path, fmt: str, requests: Sequence[StreamRequest]) -> ReadResult:
    src = open_source(p, fmt)
    try:
        warnings = list(src.warnings)
        streams = _Streams(p, src.topics, requests)
        _feed(p, src, streams, streams.topics)
        series, counts = streams.finish(p, warnings, src.errors)
        return ReadResult(series, counts, warnings, recording_info(p, src.message_count))
    finally:
        src.close()


def _feed(p: Path, src: Any, streams: _Streams, topics: set[str]) -> None:
    """Every message of ``topics`` from a rosbags (or mcap library) source."""
    try:
        for topic, msgtype, log_ns, m in src.messages(topics):
            streams.take(topic, msgtype, log_ns, m)
    except (RecordingError, TopicError):
        raise
    except Exception as err:  # the reader itself failed (a damaged chunk): the file is damaged
        raise RecordingError(f"{p}: damaged recording: {one_line(err)}") from err


def _read_fast(p: Path, fmt: str, rec: Any, requests: Sequence[StreamRequest]) -> ReadResult:
    from .bulk import BULK_TYPES, decode_bulk

    ros1 = fmt == "ros1"
    streams = _Streams(p, rec.topics, requests)
    warnings: list[str] = []
    missing = sorted({mt for t, mt in rec.topics.items()
                      if not rec.definitions.get(t, ("", ""))[1].strip()})
    if missing and fmt != "ros1":  # as rosbags says it (a ROS1 bag always has them)
        warnings.append(f"{p}: no message definitions for {', '.join(missing)}; used the "
                        "default ROS2 Humble definitions")

    def standard(topic: str) -> bool:
        mt = rec.topics[topic]
        enc, text = rec.definitions.get(topic, ("", ""))
        return mt in BULK_TYPES and standard_definition(mt, ros1 or enc == "ros1msg", enc, text,
                                                        rec.md5.get(topic, ""))

    bulk = {t for t in streams.decoders
            if standard(t) and all(type(d).takes_bulk(rec.topics[t])
                                   for d in streams.decoders[t])}
    bulk |= {t for t in streams.tf_topics if standard(t)}

    def sink(topic: str, msgtype: str, raw_ros1: bool, data: Any, log_ns: Any) -> None:
        table = decode_bulk(msgtype, data, raw_ros1)
        if topic in streams.tf_topics:
            streams.store.add_bulk(topic, table, log_ns)
        for d in streams.decoders.get(topic, ()):
            d.add_bulk(table, log_ns)

    ranks = rec.stream(bulk, sink) if bulk else {}
    for topic, rank in ranks.items():
        for d in streams.decoders.get(topic, ()):
            d.arrival = rank
        if topic in streams.tf_topics:
            streams.store.ranks[topic] = rank
    errors: dict[str, str] = {}
    rest = streams.topics - bulk
    if rest:  # message by message: a second pass, over these topics only
        src = open_source(p, fmt)
        try:
            warnings += [w for w in src.warnings if w not in warnings]
            _feed(p, src, streams, rest)
            errors = dict(src.errors)
        finally:
            src.close()
    series, counts = streams.finish(p, warnings, errors)
    return ReadResult(series, counts, warnings, recording_info(p, rec.message_count))
