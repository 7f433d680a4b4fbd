"""``deflect inspect`` as library functions: a topic table and a starting TOML config.

Both take what :func:`deflect_cli.io.topics.list_topics` returns; neither reads files. The
config's defaults are the sensor kinds' own.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from pathlib import Path

from deflect_cli.configkeys import default_of
from deflect_cli.io.msgtypes import TFMESSAGE
from deflect_cli.io.sources import RecordingInfo
from deflect_cli.io.topics import TopicInfo
from deflect_cli.sensors.imu import ImuSettings
from deflect_cli.sensors.marker import MarkerSettings
from deflect_cli.sensors.reference import ReferenceSettings

__all__ = ["format_topics", "config_skeleton"]

_TODO_FRAME = "TODO: URDF frame of this IMU"


def _notes(t: TopicInfo) -> str:
    """What a topic's messages hold that its roles do not say."""
    notes = []
    if t.undecodable:
        notes.append(f"{t.undecodable} undecodable")
    if t.orientation in ("zeros", "constant"):
        notes.append(f"orientation {'all zeros' if t.orientation == 'zeros' else 'constant'} "
                     "(read as none)")
    elif t.orientation == "real" and t.with_orientation < t.count - t.undecodable:
        notes.append(f"orientation in {t.with_orientation} of {t.count - t.undecodable}")
    return "; ".join(notes)


def format_topics(info: RecordingInfo, topics: Sequence[TopicInfo]) -> str:
    """A plain-text table: topic, type, count, rate Hz, span s, largest gap s, frame (an IMU's
    header frame, a transform's child frame), roles, notes (undecodable messages, an IMU
    orientation that is a placeholder); then each JointState topic's joint names and each
    /tf topic's parent -> child pairs."""
    head = ("topic", "type", "count", "rate Hz", "span s", "largest gap s", "frame", "roles",
            "notes")
    rows = [
        (
            t.topic,
            t.msgtype,
            str(t.count),
            f"{t.rate_hz:.1f}",
            f"{(t.end_ns - t.start_ns) / 1e9:.2f}",
            f"{t.max_gap_s:.3f}",
            t.frame_id or "-",
            ", ".join(t.roles) or "-",
            _notes(t),
        )
        for t in topics
    ]
    widths = [max(len(r[k]) for r in [head, *rows]) for k in range(len(head))]
    right = {2, 3, 4, 5}

    def line(r: Sequence[str]) -> str:
        cells = [c.rjust(w) if k in right else c.ljust(w) for k, (c, w) in
                 enumerate(zip(r, widths, strict=True))]
        return "  ".join(cells).rstrip()

    title = (
        f"{info.path} ({info.format}, {info.size_bytes} bytes, {info.message_count} messages, "
        f"sha256 {info.sha256[:12]})"
    )
    sep = "  ".join("-" * w for w in widths)
    extra: list[str] = []
    for t in topics:
        if t.joint_names:
            extra.append(f"{t.topic}: {len(t.joint_names)} joints: {', '.join(t.joint_names)}")
    for t in topics:
        if t.tf_pairs:
            extra.append(f"{t.topic}: {len(t.tf_pairs)} transforms (parent -> child):")
            extra += [f"  {a} -> {b}" for a, b in t.tf_pairs]
    return "\n".join([title, line(head), sep, *(line(r) for r in rows),
                      *([""] + extra if extra else [])]) + "\n"


def _q(s: str) -> str:
    """A TOML basic string."""
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _floats(values: Sequence[float]) -> str:
    return "[" + ", ".join(repr(float(v)) for v in values) + "]"


def _qlist(items: Sequence[str]) -> str:
    return "[" + ", ".join(_q(x) for x in items) + "]"


def _name_of(topic: str) -> str:
    parts = [p for p in re.split(r"[^A-Za-z0-9]+", topic) if p]
    parts = [p for p in parts if p not in ("data", "raw")] or parts
    return "_".join(parts) or "stream"


def _match_frame(topic: str, frames: Sequence[str]) -> str | None:
    """A frame whose name appears in the topic (longest first)."""
    low = topic.lower()
    for f in sorted(frames, key=len, reverse=True):
        if f and f.lower() in low:
            return f
    return None


#: topic name parts that say "ground truth" (deflect simulate's /ground_truth/..., evo's and the
#: TUM/EuRoC datasets' groundtruth, gt): scored by compare, never fused
_TRUTH_WORDS = ("ground_truth", "groundtruth", "gt")


def _is_truth_topic(topic: str) -> bool:
    parts = [p.lower() for p in re.split(r"[/_\-.]+", topic.strip("/")) if p]
    joined = topic.lower()
    return ("ground_truth" in joined or "groundtruth" in joined
            or any(p in _TRUTH_WORDS for p in parts))


def _urdf_path(urdf: str) -> str:
    """A URDF file's absolute path (the skeleton is printed, so the config's folder is
    unknown, and a config resolves relative paths against its own folder); a shipped robot's
    name as it is."""
    p = Path(urdf)
    return str(p.resolve()) if p.is_file() else urdf


def direct_fusion_pairs(imu_frames: Mapping[str, str], joints: Sequence[str],
                        chains: Mapping[str, Sequence[str]]) -> dict[str, list[str]]:
    """The paper's direct fusion pairs for IMUs (name → frame) on a joint tree: each IMU's
    nearest state joint upstream, with the IMU whose nearest state joint is the next one up
    as its parent, or "base" when no state joint lies further up (the Euler decomposition
    separates a base yaw). A joint two IMUs claim, or whose parent link has no IMU while a
    state joint lies above it, gets no pair."""
    state = set(joints)
    nearest: dict[str, list[str]] = {}
    for name, frame in imu_frames.items():
        up = [j for j in chains.get(frame, ()) if j in state]
        if up:
            nearest[name] = up
    by_joint: dict[str, list[str]] = {}
    for name, up in nearest.items():
        by_joint.setdefault(up[0], []).append(name)
    pairs: dict[str, list[str]] = {}
    for joint in joints:
        child = by_joint.get(joint, [])
        if len(child) != 1:
            continue
        up = nearest[child[0]]
        if len(up) == 1:
            pairs[joint] = ["base", child[0]]
            continue
        parent = by_joint.get(up[1], [])
        if len(parent) == 1:
            pairs[joint] = [parent[0], child[0]]
        elif all(j not in by_joint for j in up[1:]):
            pairs[joint] = ["base", child[0]]
    return pairs


def config_skeleton(
    topics: Sequence[TopicInfo], urdf: str, joints: list[str], frames: list[str],
    chains: Mapping[str, Sequence[str]] | None = None,
) -> str:
    """A starting TOML config for the recording's topics.

    Sections: [robot], [time] (tick = the reference topic), [filter], [reference], one [[imu]]
    per Imu topic (``orientation = "message"`` where the messages carry a real orientation,
    else ``"vqf_offline"``), one [[marker]] per pose topic, [direct_fusion] where IMUs straddle
    state joints (``chains``: each frame's joints up to the root,
    :func:`~deflect_cli.kinematics.joint_chains`), [report]. Frames that cannot be guessed
    from the topic names are left as ``TODO`` strings for the user.
    """
    def is_truth(t: TopicInfo) -> bool:
        return _is_truth_topic(t.topic)

    refs = [t for t in topics if "reference" in t.roles and not is_truth(t)]
    imus = [t for t in topics if "imu-raw" in t.roles or "imu-orientation" in t.roles]
    markers = [t for t in topics if "marker" in t.roles]
    ref = max(refs, key=lambda t: t.count) if refs else None
    ref_topic = ref.topic if ref else "TODO: a sensor_msgs/JointState topic"
    out = [
        "# deflect config generated from the recording's topics; check every TODO.",
        "[robot]",
        f"urdf = {_q(_urdf_path(urdf))}",
        f"joints = {_qlist(joints)}",
        "",
        "[time]",
        'source = "header"',
        f"tick = {_q(ref_topic)}",
        "max_age = 0.1",
        "",
        "[filter]",
        "particles = 2048",
        "",
        "[reference]",
        f"topic = {_q(ref_topic)}",
        f"kappa = {default_of(ReferenceSettings, 'kappa')!r}",
    ]
    used: set[str] = set()

    def unique(name: str) -> str:
        base, k = name, 2
        while name in used:
            name, k = f"{base}_{k}", k + 1
        used.add(name)
        return name

    imu_frames: dict[str, str] = {}
    for t in imus:
        # the IMU's own header frame when the URDF has it, else a guess from the topic name
        frame = (t.frame_id if t.frame_id in frames else None) or _match_frame(
            t.topic, frames) or _TODO_FRAME
        # the message's own orientation only where it is a real one (list_topics judged all
        # messages); a raw IMU goes through the offline VQF stage, the coming default
        mode = "message" if t.orientation == "real" else "vqf_offline"
        name = unique(_name_of(t.topic))
        if frame != _TODO_FRAME:
            imu_frames[name] = frame
        out += [
            "",
            "[[imu]]",
            f"name = {_q(name)}",
            f"topic = {_q(t.topic)}",
            f"frame = {_q(frame)}",
            f"orientation = {_q(mode)}",
            f"bingham = {_floats(default_of(ImuSettings, 'bingham'))}",
        ]
    report: list[str] = []
    cov = _floats(default_of(MarkerSettings, 'covariance'))
    for t in markers:
        truth = is_truth(t)
        role = _q('truth' if truth else 'observe')
        if t.msgtype == TFMESSAGE:
            # static transforms are the robot's own (or the camera's mount), not a marker;
            # on /tf, each transform whose child is a URDF frame is a marker candidate
            if t.topic.rstrip("/").endswith("tf_static"):
                out += ["", f"# {t.topic}: {len(t.tf_pairs)} static transforms, not markers"]
                continue
            found = [(a, b) for a, b in t.tf_pairs if b in frames]
            for a, b in found or [("TODO: parent frame on /tf", "TODO: child frame on /tf")]:
                frame = b if found else "TODO: URDF frame of this marker"
                if found and b not in report:
                    report.append(b)
                out += ["", "[[marker]]", f"name = {_q(unique(_name_of(b if found else t.topic)))}",
                        f"topic = {_q(t.topic)}", f"frame = {_q(frame)}",
                        f"parent_frame = {_q(a)}", f"child_frame = {_q(b)}",
                        f"covariance = {cov}", f"role = {role}"]
            continue
        mframe = (t.frame_id if t.frame_id in frames else None) or _match_frame(t.topic, frames)
        if mframe is not None and mframe not in report:
            report.append(mframe)
        out += [
            "",
            "[[marker]]",
            f"name = {_q(unique(_name_of(t.topic)))}",
            f"topic = {_q(t.topic)}",
            f"frame = {_q(mframe or 'TODO: URDF frame of this marker')}",
            f"covariance = {cov}",
            f"role = {role}",
        ]
    pairs = direct_fusion_pairs(imu_frames, joints, chains or {})
    if pairs:
        body = ", ".join(f"{j} = {_qlist(v)}" for j, v in pairs.items())
        out += ["", "# the paper's baseline in `deflect compare`: a joint from the IMUs around it",
                "[direct_fusion]", 'euler = "yxz"', f"joints = {{ {body} }}"]
    if not report and frames:
        report = [frames[-1]]
    out += ["", "[report]", f"frames = {_qlist(report)}", ""]
    return "\n".join(out)
