"""Recording I/O: ROS1 bags, ROS2 bags (sqlite3, mcap) and bare MCAP files to numeric series
(:mod:`.reader`), series back to recordings (:mod:`.writer`), tick alignment (:mod:`.align`) and
inspection helpers (:mod:`.inspect`)."""

from .align import AlignedTable, align, relative_pose, tick_stamps
from .inspect import config_skeleton, format_topics
from .reader import (
    ReadResult,
    RecordingInfo,
    StreamRequest,
    TopicInfo,
    detect_format,
    list_topics,
    read_streams,
)
from .writer import write_recording

__all__ = [
    "AlignedTable",
    "ReadResult",
    "RecordingInfo",
    "StreamRequest",
    "TopicInfo",
    "align",
    "config_skeleton",
    "detect_format",
    "format_topics",
    "list_topics",
    "read_streams",
    "relative_pose",
    "tick_stamps",
    "write_recording",
]
