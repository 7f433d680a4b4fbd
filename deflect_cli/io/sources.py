"""Where messages come from: format detection, file info, and one message source per format.

Formats, detected from the path: ROS1 ``.bag`` files, ROS2 bag directories (sqlite3 or mcap
storage) and bare ``.mcap`` files. rosbags' ``AnyReader`` reads them with the message definitions
embedded in the recording (a bag without definitions falls back to a default typestore per
missing type); an MCAP file that rosbags refuses (another profile, a missing summary, a file cut
short) is streamed with the ``mcap`` library's :class:`~mcap.stream_reader.StreamReader`, its
schema texts handed to rosbags' deserialisers, up to the first damaged record; a ROS2 sqlite3 bag
without ``metadata.yaml`` (a recording that crashed) gets one written beside links to its files
in a temporary directory. (The fast path, :mod:`.rawsource`, reads most recordings without
these sources; they are the general path.)

A source yields ``(topic, msgtype, log_ns, message object)`` for the topics asked for, in the
recording's order; the object is None for a message that does not deserialise (the source keeps
the first error per topic in ``errors``), so that one bad message costs itself, not the rest of
the file. :mod:`.decode` turns those messages into numbers.
"""

from __future__ import annotations

import hashlib
import re
import tempfile
from collections.abc import Iterator
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import RecordingError

__all__ = ["FORMATS", "RecordingInfo", "Source", "detect_format", "open_source",
           "recording_info", "one_line"]

MCAP_MAGIC = b"\x89MCAP0\r\n"
BAG_MAGIC = b"#ROSBAG V2.0\n"
FORMATS = ("ros1", "ros2-sqlite3", "ros2-mcap", "mcap")


@dataclass
class RecordingInfo:
    """The file(s) read: path, format (one of :data:`FORMATS`), size, message count, and the
    sha256 of the file(s) (of every file of a bag directory, by name), computed when first
    asked for (a plain read: the summary wants it, reading does not)."""

    path: Path
    format: str
    size_bytes: int
    message_count: int
    _sha256: str | None = None

    @property
    def sha256(self) -> str:
        if self._sha256 is None:
            self._sha256 = _sha256_of(self.path)
        return self._sha256


# --------------------------------------------------------------------------------------------
# format detection and file info


def detect_format(path: str | Path) -> str:
    """The format of ``path``: ``"ros1"``, ``"ros2-sqlite3"``, ``"ros2-mcap"`` or ``"mcap"``.

    Raises
    ------
    RecordingError
        Missing path, unknown extension, or a file whose magic bytes do not match its extension.
    """
    p = Path(path)
    if not p.exists():
        raise RecordingError(f"{p}: no such file or directory")
    if p.is_dir():
        storage = _dir_storage(p)
        if storage is None:
            raise RecordingError(
                f"{p}: not a ROS2 bag directory (no metadata.yaml, nor {p.name}_0.mcap or "
                f"{p.name}_0.db3 inside); to read a .mcap or .bag file, give its path"
            )
        return f"ros2-{storage}"
    suffix = p.suffix.lower()
    with p.open("rb") as f:
        head = f.read(16)
    if suffix == ".bag":
        if not head.startswith(BAG_MAGIC):
            raise RecordingError(f"{p}: not a ROS1 bag (no '#ROSBAG V2.0' header)")
        return "ros1"
    if suffix == ".mcap":
        if not head.startswith(MCAP_MAGIC):
            raise RecordingError(f"{p}: not an MCAP file (bad magic bytes)")
        return "mcap"
    if suffix in (".db3", ".yaml") and _dir_storage(p.parent) is not None:
        raise RecordingError(f"{p}: part of a ROS2 bag; give its directory {p.parent} instead")
    raise RecordingError(
        f"{p}: unknown recording format {suffix or '(no extension)'!r}; "
        "valid: a .bag file, a .mcap file or a ROS2 bag directory"
    )


def _dir_storage(p: Path) -> str | None:
    meta = p / "metadata.yaml"
    if meta.is_file():
        text = meta.read_text(errors="replace")
        if "storage_identifier: mcap" in text:
            return "mcap"
        if "storage_identifier: sqlite3" in text:
            return "sqlite3"
    # no metadata.yaml: rosbag2 writes it on close, so a crashed recording lacks it. Accept
    # the directory only if its files follow rosbag2's naming, <dir>_<n>.mcap / .db3, so that
    # a folder that merely holds some .mcap files is not read as one bag (rosbags writes
    # <dir>.mcap, ros2 bag record <dir>_0.mcap).
    for ext, storage in (("mcap", "mcap"), ("db3", "sqlite3")):
        if any(re.fullmatch(rf"{re.escape(p.name)}(_\d+)?\.{ext}", f.name)
               for f in p.glob(f"*.{ext}")):
            return storage
    return None


def _files_of(p: Path) -> list[Path]:
    if p.is_dir():
        return sorted(x for x in p.rglob("*") if x.is_file())
    return [p]


def _sha256_of(p: Path) -> str:
    h = hashlib.sha256()
    for f in _files_of(p):
        if p.is_dir():
            h.update(f.relative_to(p).as_posix().encode() + b"\0")
        with f.open("rb") as fh:
            while block := fh.read(1 << 20):
                h.update(block)
    return h.hexdigest()


def recording_info(path: str | Path, message_count: int = 0) -> RecordingInfo:
    """Format, size (and, when asked, sha256) of a recording (all files of a bag directory)."""
    p = Path(path)
    fmt = detect_format(p)
    size = sum(f.stat().st_size for f in _files_of(p))
    return RecordingInfo(p, fmt, size, message_count)


# --------------------------------------------------------------------------------------------
# message sources: (topic, msgtype, log_ns, message object)

Source = Iterator[tuple[str, str, int, Any]]


def _norm_type(name: str) -> str:
    """``pkg/Type`` (ROS1 style) to ``pkg/msg/Type``."""
    parts = name.split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return name


def _default_typestore(ros1: bool) -> Any:
    from .writer import typestore_for

    return typestore_for(ros1)


class _AnySource:
    """rosbags' AnyReader over one recording; missing definitions filled from a default store."""

    def __init__(self, path: Path, fmt: str) -> None:
        from rosbags.highlevel import AnyReader

        self.path = path
        self.ros1 = fmt == "ros1"
        self.warnings: list[str] = []
        self.errors: dict[str, str] = {}  # per topic, the first message that did not decode
        self._tmp: tempfile.TemporaryDirectory[str] | None = None
        target = path
        if fmt == "ros2-sqlite3" and not (path / "metadata.yaml").is_file():
            target = self._with_metadata(path)
            self.warnings.append(f"{path}: no metadata.yaml (a recording that did not finish?); "
                                 "read its .db3 files directly")
        try:
            self.reader = AnyReader([target], default_typestore=_default_typestore(self.ros1))
            self.reader.open()
        except Exception as err:  # rosbags raises several unrelated classes
            self._cleanup()
            raise RecordingError(f"{path}: cannot open {fmt} recording: {one_line(err)}") from err
        ts = self.reader.typestore
        # connections recorded without a definition (old ROS2 bags): rosbags takes the default
        # store's; missing entirely: register them. Either way, say so.
        missing = sorted(
            {c.msgtype for c in self.reader.connections
             if c.msgtype not in ts.fielddefs or not c.msgdef.data}
        )
        if missing:
            default = _default_typestore(self.ros1)
            absent = {k: v for k, v in default.fielddefs.items() if k not in ts.fielddefs}
            if absent:
                ts.register(absent)
            self.warnings.append(
                f"{path}: no message definitions for {', '.join(missing)}; used the default "
                f"{'ROS1 Noetic' if self.ros1 else 'ROS2 Humble'} definitions"
            )
        self.topics: dict[str, str] = {}
        for c in self.reader.connections:
            self.topics.setdefault(c.topic, c.msgtype)

    def _with_metadata(self, path: Path) -> Path:
        """A temporary bag directory of links to ``path``'s .db3 files and a metadata.yaml
        written from their tables (what rosbag2 writes when a recording closes)."""
        import json
        import sqlite3

        from .rawsource import _bag_files

        files = _bag_files(path, "db3")
        if not files:
            raise RecordingError(f"{path}: no metadata.yaml and no {path.name}_<n>.db3 files")
        self._tmp = tempfile.TemporaryDirectory(prefix="deflect-bag-")
        bag = Path(self._tmp.name) / path.name
        bag.mkdir()
        topics: dict[str, dict[str, object]] = {}
        first, last, total = None, None, 0
        try:
            for f in files:
                (bag / f.name).symlink_to(f.resolve())
                with closing(sqlite3.connect(f"file:{f}?mode=ro", uri=True)) as db:
                    names = {r[0]: r[1:] for r in db.execute(
                        "SELECT id, name, type, serialization_format FROM topics")}
                    for tid, n, lo, hi in db.execute(
                            "SELECT topic_id, count(*), min(timestamp), max(timestamp) "
                            "FROM messages GROUP BY topic_id"):
                        name, typ, ser = names[tid]
                        e = topics.setdefault(name, {"topic_metadata": {
                            "name": name, "type": typ, "serialization_format": ser,
                            "offered_qos_profiles": ""}, "message_count": 0})
                        e["message_count"] = int(e["message_count"]) + int(n)  # type: ignore
                        total += int(n)
                        first = lo if first is None else min(first, lo)
                        last = hi if last is None else max(last, hi)
                    for _tid, (name, typ, ser) in names.items():
                        topics.setdefault(name, {"topic_metadata": {
                            "name": name, "type": typ, "serialization_format": ser,
                            "offered_qos_profiles": ""}, "message_count": 0})
        except (sqlite3.Error, OSError, KeyError) as err:
            self._cleanup()
            raise RecordingError(f"{path}: no metadata.yaml, and its .db3 files cannot be read "
                                 f"({one_line(err)})") from err
        meta = {"rosbag2_bagfile_information": {
            "version": 5, "storage_identifier": "sqlite3",
            "relative_file_paths": [f.name for f in files],
            "duration": {"nanoseconds": int((last or 0) - (first or 0))},
            "starting_time": {"nanoseconds_since_epoch": int(first or 0)},
            "message_count": total, "topics_with_message_count": list(topics.values()),
            "compression_format": "", "compression_mode": ""}}
        (bag / "metadata.yaml").write_text(json.dumps(meta))  # JSON is YAML
        return bag

    def _cleanup(self) -> None:
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    @property
    def message_count(self) -> int:
        return int(self.reader.message_count)

    def messages(self, topics: set[str]) -> Source:
        conns = [c for c in self.reader.connections if c.topic in topics]
        if not conns:
            return
        ts = self.reader.typestore
        deser = ts.deserialize_ros1 if self.ros1 else ts.deserialize_cdr
        for c, t, raw in self.reader.messages(connections=conns):
            try:
                m = deser(raw, c.msgtype)
            except Exception as err:  # rosbags raises several classes for a bad message
                self.errors.setdefault(c.topic, one_line(err))
                m = None
            yield c.topic, c.msgtype, int(t), m

    def log_times(self) -> Iterator[tuple[str, int]]:
        for c, t, _raw in self.reader.messages():
            yield c.topic, int(t)

    def close(self) -> None:
        try:
            self.reader.close()
        finally:
            self._cleanup()


class _McapStreamSource:
    """The mcap library's streaming reader; reads up to the first damaged record. A channel
    whose schema does not parse, or a message that does not deserialise, yields None objects
    (the first error per topic in ``errors``): never a stop."""

    def __init__(self, files: list[Path], label: Path) -> None:
        self.files = files
        self.label = label
        self.warnings: list[str] = []
        self.errors: dict[str, str] = {}
        self.read_count = 0
        # one scan for channels (topics); also validates that something is readable
        self.topics: dict[str, str] = {}
        self._scan_only = True
        for _ in self._iter(set(), decode=False):
            pass
        self._scan_only = False

    @property
    def message_count(self) -> int:
        return self.read_count

    def _iter(self, topics: set[str], decode: bool = True) -> Source:
        from mcap.records import Channel, Message, Schema
        from mcap.stream_reader import StreamReader
        from rosbags.typesys import get_types_from_idl, get_types_from_msg, get_typestore
        from rosbags.typesys.stores import Stores

        count = 0
        for f in self.files:
            total = f.stat().st_size
            ts = get_typestore(Stores.EMPTY)
            schemas: dict[int, Schema] = {}
            channels: dict[int, tuple[str, str, str]] = {}  # id -> topic, msgtype, encoding
            registered: dict[int, str] = {}  # channel -> '' or why its schema cannot be used
            good_pos = 0
            n_file = 0
            with f.open("rb") as fh:
                try:
                    for rec in StreamReader(fh, record_size_limit=1 << 31).records:
                        if isinstance(rec, Schema):
                            schemas[rec.id] = rec
                        elif isinstance(rec, Channel):
                            sc = schemas.get(rec.schema_id)
                            mt = _norm_type(sc.name) if sc is not None else ""
                            channels[rec.id] = (rec.topic, mt, rec.message_encoding)
                            self.topics.setdefault(rec.topic, mt)
                        elif isinstance(rec, Message):
                            n_file += 1
                            good_pos = fh.tell()
                            ch = channels.get(rec.channel_id)
                            if ch is None or ch[0] not in topics:
                                continue
                            topic, mt, enc = ch
                            if not decode:
                                yield topic, mt, int(rec.log_time), None
                                continue
                            if rec.channel_id not in registered:
                                registered[rec.channel_id] = self._register(
                                    ts, schemas, mt, get_types_from_idl, get_types_from_msg)
                            why = registered[rec.channel_id]
                            m = None
                            if why:
                                self.errors.setdefault(topic, why)
                            else:
                                try:
                                    m = (ts.deserialize_ros1(rec.data, mt) if enc == "ros1"
                                         else ts.deserialize_cdr(rec.data, mt))
                                except Exception as err:  # a corrupt payload: this one only
                                    self.errors.setdefault(topic, one_line(err))
                            yield topic, mt, int(rec.log_time), m
                        good_pos = fh.tell()
                    good_pos = total
                except RecordingError:
                    raise
                except Exception as err:
                    if n_file == 0:
                        raise RecordingError(
                            f"{f}: damaged MCAP, no readable message ({one_line(err)})"
                        ) from err
                    if self._scan_only:
                        self.warnings.append(
                            f"{f}: read {n_file} messages up to byte {good_pos} of {total}; "
                            f"the rest is damaged ({one_line(err)})"
                        )
            count += n_file
        self.read_count = count

    @staticmethod
    def _register(ts: Any, schemas: dict[int, Any], mt: str, from_idl: Any, from_msg: Any
                  ) -> str:
        """Register ``mt``'s schema in ``ts``; '' or why it cannot be used."""
        sc = next((s for s in schemas.values() if _norm_type(s.name) == mt), None)
        if sc is None:
            return f"no schema for {mt or 'its channel'}"
        try:
            text = sc.data.decode()
            typs = from_idl(text) if sc.encoding in ("ros2idl", "omgidl") else from_msg(text, mt)
            ts.register({k: v for k, v in typs.items() if k not in ts.fielddefs})
        except Exception as err:  # rosbags' parsers raise several classes
            return f"its schema {sc.name} does not parse ({one_line(err)})"
        return ""

    def messages(self, topics: set[str]) -> Source:
        yield from self._iter(topics)

    def log_times(self) -> Iterator[tuple[str, int]]:
        for topic, _mt, t, _m in self._iter(set(self.topics), decode=False):
            yield topic, t

    def close(self) -> None:
        pass


def one_line(err: BaseException) -> str:
    text = " ".join(str(err).split()) or type(err).__name__
    return text if len(text) < 200 else text[:197] + "..."


def open_source(path: Path, fmt: str) -> _AnySource | _McapStreamSource:
    """AnyReader where rosbags can read the file; the mcap stream reader where it cannot."""
    try:
        return _AnySource(path, fmt)
    except RecordingError as err:
        if fmt not in ("mcap", "ros2-mcap"):
            raise
        files = [path] if fmt == "mcap" else sorted(path.glob("*.mcap"))
        if not files:
            raise
        src = _McapStreamSource(files, path)
        if not src.warnings:
            src.warnings.append(f"{path}: rosbags refused it ({err}); read with the mcap library")
        return src


