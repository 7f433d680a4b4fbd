"""Read the requested streams of a recording into numeric series, in one streaming pass.

The pieces: :mod:`.sources` finds the format and yields messages, :mod:`.decode` turns each
stream's messages into numbers (one decoder per request, chosen by name), :mod:`.tf` composes
``/tf`` chains. Several requests may share a topic. Conventions: time is int64 ns; each stream
uses its header stamps (default) or the record/log time; quaternions xyzw.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from ..errors import RecordingError, TopicError
from ..series import Series, StreamCounts
from .decode import DECODERS, Decoder
from .msgtypes import TFMESSAGE
from .sources import RecordingInfo, detect_format, one_line, open_source, recording_info
from .tf import TfStore, tf_chain

__all__ = ["ReadResult", "StreamRequest", "read_streams"]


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


def read_streams(path: str | Path, requests: Sequence[StreamRequest]) -> ReadResult:
    """Read the requested streams of a recording in one pass.

    Parameters
    ----------
    path : a ``.bag`` file, a ``.mcap`` file or a ROS2 bag directory
    requests : the streams to read; several may share a topic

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
        Missing, unknown or damaged recording (with nothing readable).
    TopicError
        A requested topic absent (the message lists the topics present) or of the wrong type.
    """
    p = Path(path)
    fmt = detect_format(p)
    src = open_source(p, fmt)
    try:
        warnings = list(src.warnings)
        requests = [r for r in requests if not (r.optional and r.topic not in src.topics)]
        _check_requests(p, src.topics, requests)
        tf_reqs = [r for r in requests if src.topics[r.topic] == TFMESSAGE]
        tf_topics = {r.topic for r in tf_reqs}
        if tf_reqs:  # a chain may need edges from the other tf topic too
            tf_topics |= {
                t
                for t, mt in src.topics.items()
                if mt == TFMESSAGE and t.rstrip("/").split("/")[-1] in ("tf", "tf_static")
            }
        store = TfStore()
        decoders: dict[str, list[Decoder]] = {}
        by_name: dict[str, Decoder] = {}
        for r in requests:
            if r in tf_reqs:
                continue
            dec = DECODERS[r.decoder](r)
            decoders.setdefault(r.topic, []).append(dec)
            by_name[r.name] = dec
        try:
            for topic, msgtype, log_ns, m in src.messages(set(decoders) | tf_topics):
                if topic in tf_topics:
                    store.add(topic, log_ns, m)
                for d in decoders.get(topic, ()):
                    d.add(msgtype, log_ns, m)
        except (RecordingError, TopicError):
            raise
        except Exception as err:
            raise RecordingError(f"{p}: damaged recording: {one_line(err)}") from err
        series: dict[str, Series] = {}
        counts: dict[str, StreamCounts] = {}
        for r in requests:
            c = counts[r.name] = StreamCounts()
            if r in tf_reqs:
                series[r.name] = tf_chain(store, r, c)
            else:
                series[r.name] = by_name[r.name].finish(c, warnings)
        return ReadResult(series, counts, warnings, recording_info(p, src.message_count))
    finally:
        src.close()
