"""The TOML config: a schema, validation before any work starts, dotted-key overrides.

A config is parsed into frozen dataclasses (:class:`Config` and its sections). Every key is
declared once in ``SCHEMA`` with its type, default and allowed range; unknown keys are an error
with a "did you mean". Relative paths are relative to the config file. Overrides use dotted
keys, the same that ``deflect sweep --grid`` takes: ``filter.particles=512``; arrays of tables
are addressed by their ``name``: ``imu.link2.bingham=[-800,-800,-800,0]``, ``marker.ee.role=truth``.

Presets: ``filter.preset = "deflect"`` (default) or ``"paper"`` (the paper's Table I: absolute
state, κ0 = 0.1, κv = 5, resampling every step). A preset fills the filter keys that the config
does not set itself.
"""

from __future__ import annotations

import difflib
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Literal

import tomli_w

from deflect_cli.errors import ConfigError
from deflect_cli.filter import STATES, FilterSettings
from deflect_cli.resampling import SCHEMES
from deflect_cli.simulate import SimulateSettings

# --------------------------------------------------------------------------- key checks

Check = Callable[[str, Any], Any]


def _type_name(v: Any) -> str:
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string",
            list: "an array", dict: "a table"}.get(type(v), type(v).__name__)


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def number(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
           hi_open: bool = False, integer: bool = False) -> Check:
    def check(key: str, v: Any) -> Any:
        if integer:
            if not isinstance(v, int) or isinstance(v, bool):
                raise ConfigError(f"{key}: expected an integer, got {v!r}")
        elif not _is_number(v):
            raise ConfigError(f"{key}: expected a number, got {v!r}")
        if v != v or v in (float("inf"), float("-inf")):
            raise ConfigError(f"{key}: must be finite, got {v!r}")
        if lo is not None and (v < lo or (lo_open and v == lo)):
            raise ConfigError(f"{key}: must be {'>' if lo_open else '>='} {lo}, got {v!r}")
        if hi is not None and (v > hi or (hi_open and v == hi)):
            raise ConfigError(f"{key}: must be {'<' if hi_open else '<='} {hi}, got {v!r}")
        return int(v) if integer else float(v)

    return check


def string(choices: Sequence[str] | None = None) -> Check:
    def check(key: str, v: Any) -> Any:
        if not isinstance(v, str):
            raise ConfigError(f"{key}: expected a string, got {_type_name(v)} {v!r}")
        if choices is not None and v not in choices:
            hint = difflib.get_close_matches(v, choices, n=1)
            dym = f" (did you mean '{hint[0]}'?)" if hint else ""
            raise ConfigError(f"{key}: '{v}' is not one of {', '.join(choices)}{dym}")
        return v

    return check


def optional(inner: Check) -> Check:
    def check(key: str, v: Any) -> Any:
        return None if v is None else inner(key, v)

    return check


def numbers(n: int | Sequence[int] | None = None, lo: float | None = None,
            hi: float | None = None) -> Check:
    lengths = (n,) if isinstance(n, int) else n

    def check(key: str, v: Any) -> Any:
        if not isinstance(v, list) or not all(_is_number(x) for x in v):
            raise ConfigError(f"{key}: expected an array of numbers, got {v!r}")
        if lengths is not None and len(v) not in lengths:
            raise ConfigError(
                f"{key}: expected {' or '.join(map(str, lengths))} numbers, got {len(v)}"
            )
        for x in v:
            number(lo, hi)(key, x)
        return tuple(float(x) for x in v)

    return check


def strings(nonempty: bool = False) -> Check:
    def check(key: str, v: Any) -> Any:
        if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
            raise ConfigError(f"{key}: expected an array of strings, got {v!r}")
        if nonempty and not v:
            raise ConfigError(f"{key}: must list at least one name")
        return tuple(v)

    return check


def matrix(rows: int, cols: int) -> Check:
    def check(key: str, v: Any) -> Any:
        ok = (isinstance(v, list) and len(v) == rows
              and all(isinstance(r, list) and len(r) == cols and all(map(_is_number, r))
                      for r in v))
        if not ok:
            raise ConfigError(f"{key}: expected a {rows}x{cols} array of numbers")
        return tuple(tuple(float(x) for x in r) for r in v)

    return check


def table_of_numbers(key: str, v: Any) -> Any:
    if not isinstance(v, dict) or not all(_is_number(x) for x in v.values()):
        raise ConfigError(f"{key}: expected a table of joint = value")
    return {k: float(x) for k, x in v.items()}


def pairs_table(key: str, v: Any) -> Any:
    if not isinstance(v, dict):
        raise ConfigError(f"{key}: expected a table of joint = [parent, child]")
    out = {}
    for j, pc in v.items():
        if not (isinstance(pc, list) and len(pc) == 2 and all(isinstance(s, str) for s in pc)):
            raise ConfigError(f"{key}.{j}: expected [parent, child] (IMU names or \"base\")")
        out[j] = (pc[0], pc[1])
    return out


def any_table(key: str, v: Any) -> Any:
    if not isinstance(v, dict):
        raise ConfigError(f"{key}: expected a table of dotted keys and values")
    return dict(v)


def number_or_numbers(key: str, v: Any) -> Any:
    """κ for every joint, or one per state joint (checked against robot.joints later)."""
    if isinstance(v, list):
        return numbers(None, lo=0.0)(key, v)
    return number(0.0)(key, v)


def boolean(key: str, v: Any) -> Any:
    if not isinstance(v, bool):
        raise ConfigError(f"{key}: expected true or false, got {v!r}")
    return v


def covariance(key: str, v: Any) -> Any:
    if isinstance(v, list) and v and isinstance(v[0], list):
        return matrix(3, 3)(key, v)
    return numbers(3, lo=0.0)(key, v)


@dataclass(frozen=True)
class Key:
    check: Check
    default: Any = None
    required: bool = False
    path: bool = False  # a file path: relative to the config file


# --------------------------------------------------------------------------- sections


@dataclass(frozen=True)
class RobotConfig:
    urdf: str
    joints: tuple[str, ...]
    base_frame: str | None = None
    hold: Mapping[str, float] = field(default_factory=dict)


TimeSource = Literal["header", "log"]


@dataclass(frozen=True)
class TimeConfig:
    source: TimeSource = "header"
    tick: str | None = None
    rate_hz: float | None = None
    max_age: float = 0.1


@dataclass(frozen=True)
class FilterConfig:
    """``[filter]``; defaults are :class:`~deflect_cli.filter.FilterSettings`'s."""

    preset: str
    particles: int
    seed: int
    kappa_initial: float
    kappa_system: float
    state: str
    resampling: str
    resample_below: float
    level: float


@dataclass(frozen=True)
class ReferenceConfig:
    topic: str
    kappa: float | tuple[float, ...] = 15.0
    max_age: float | None = None


@dataclass(frozen=True)
class ImuConfig:
    name: str
    topic: str
    frame: str
    orientation: str = "madgwick"
    madgwick_gain: float = 0.033
    bingham: tuple[float, ...] = (-800.0, -800.0, 0.0, 0.0)
    bingham_M: tuple[tuple[float, ...], ...] | None = None
    max_age: float | None = None
    interpolation: str = "latest"
    time_source: TimeSource | None = None
    align_yaw: bool = True


@dataclass(frozen=True)
class MarkerConfig:
    name: str
    topic: str
    frame: str
    covariance: tuple[Any, ...] = (0.01, 0.01, 0.01)
    role: str = "observe"
    relative_to: str | None = None
    parent_frame: str | None = None
    child_frame: str | None = None
    max_age: float | None = None
    time_source: TimeSource | None = None


@dataclass(frozen=True)
class DirectFusionConfig:
    euler: str = "yxz"
    joints: Mapping[str, tuple[str, str]] = field(default_factory=dict)


@dataclass(frozen=True)
class ReportConfig:
    frames: tuple[str, ...] = ()
    plots: bool = True


@dataclass(frozen=True)
class VariantConfig:
    name: str
    set: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Config:
    robot: RobotConfig
    time: TimeConfig
    filter: FilterConfig
    reference: ReferenceConfig
    imu: tuple[ImuConfig, ...]
    marker: tuple[MarkerConfig, ...]
    direct_fusion: DirectFusionConfig
    report: ReportConfig
    simulate: SimulateSettings
    simulate_waypoints_csv: str | None
    variant: tuple[VariantConfig, ...]
    source: Path | None = None  # the config file, for relative paths and messages
    raw: Mapping[str, Any] = field(default_factory=dict)  # resolved: every key, defaults filled
    tree: Mapping[str, Any] = field(default_factory=dict)  # as written, overrides applied

    def with_overrides(self, overrides: Sequence[tuple[str, Any]]) -> Config:
        """This config with more dotted-key overrides, validated again."""
        return build_config(self.tree, self.source, overrides)

    def to_toml(self) -> str:
        return tomli_w.dumps(_plain(self.raw))

    @property
    def observed_markers(self) -> tuple[MarkerConfig, ...]:
        return tuple(m for m in self.marker if m.role == "observe")

    @property
    def truth_markers(self) -> tuple[MarkerConfig, ...]:
        return tuple(m for m in self.marker if m.role == "truth")


PAPER_PRESET = {"kappa_initial": 0.1, "kappa_system": 5.0, "state": "absolute",
                "particles": 2048, "resample_below": 1.0}

_SIM_FIELDS = {f.name: f for f in fields(SimulateSettings)}


def _simulate_schema() -> dict[str, Key]:
    out: dict[str, Key] = {}
    for f in fields(SimulateSettings):
        if f.name == "waypoints":
            out[f.name] = Key(optional(lambda k, v: tuple(numbers()(k, r) for r in v)
                                       if isinstance(v, list) else numbers()(k, v)))
        elif f.name == "start_ns":
            out[f.name] = Key(number(0, integer=True), f.default)
        else:
            out[f.name] = Key(number(0.0), f.default)
    out["waypoints_csv"] = Key(optional(string()), None, path=True)
    return out


_FILTER = FilterSettings()  # the one place the filter's defaults are written
SCHEMA: dict[str, dict[str, Key]] = {
    "robot": {
        "urdf": Key(string(), required=True, path=True),
        "joints": Key(strings(nonempty=True), required=True),
        "base_frame": Key(optional(string())),
        "hold": Key(table_of_numbers, {}),
    },
    "time": {
        "source": Key(string(("header", "log")), "header"),
        "tick": Key(optional(string())),
        "rate_hz": Key(optional(number(0.0, lo_open=True))),
        "max_age": Key(number(0.0, lo_open=True), 0.1),
    },
    "filter": {
        "preset": Key(string(("deflect", "paper")), "deflect"),
        "particles": Key(number(2, 10_000_000, integer=True), _FILTER.particles),
        "seed": Key(number(0, integer=True), _FILTER.seed),
        "kappa_initial": Key(number(0.0), _FILTER.kappa_initial),
        "kappa_system": Key(number(0.0), _FILTER.kappa_system),
        "state": Key(string(STATES), _FILTER.state),
        "resampling": Key(string(tuple(SCHEMES)), _FILTER.resampling),
        "resample_below": Key(number(0.0, 1.0), _FILTER.resample_below),
        "level": Key(number(0.0, 1.0, lo_open=True, hi_open=True), _FILTER.level),
    },
    "reference": {
        "topic": Key(string(), required=True),
        "kappa": Key(number_or_numbers, 15.0),
        "max_age": Key(optional(number(0.0, lo_open=True))),
    },
    "imu": {
        "name": Key(string(), required=True),
        "topic": Key(string(), required=True),
        "frame": Key(string(), required=True),
        "orientation": Key(string(("madgwick", "message")), "madgwick"),
        "madgwick_gain": Key(number(0.0), 0.033),
        "bingham": Key(numbers(4, hi=0.0), (-800.0, -800.0, 0.0, 0.0)),
        "bingham_M": Key(optional(matrix(4, 4))),
        "max_age": Key(optional(number(0.0, lo_open=True))),
        "interpolation": Key(string(("latest", "slerp")), "latest"),
        "time_source": Key(optional(string(("header", "log")))),
        "align_yaw": Key(boolean, True),
    },
    "marker": {
        "name": Key(string(), required=True),
        "topic": Key(string(), required=True),
        "frame": Key(string(), required=True),
        "covariance": Key(covariance, (0.01, 0.01, 0.01)),
        "role": Key(string(("observe", "truth")), "observe"),
        "relative_to": Key(optional(string())),
        "parent_frame": Key(optional(string())),
        "child_frame": Key(optional(string())),
        "max_age": Key(optional(number(0.0, lo_open=True))),
        "time_source": Key(optional(string(("header", "log")))),
    },
    "direct_fusion": {
        "euler": Key(string(("xyz", "yxz")), "yxz"),
        "joints": Key(pairs_table, {}),
    },
    "report": {
        "frames": Key(strings(), ()),
        "plots": Key(boolean, True),
    },
    "simulate": _simulate_schema(),
    "variant": {
        "name": Key(string(), required=True),
        "set": Key(any_table, {}),
    },
}
ARRAYS = ("imu", "marker", "variant")
REQUIRED_SECTIONS = ("robot", "reference")


def _dym(word: str, options: Sequence[str] | Mapping[str, Any]) -> str:
    hint = difflib.get_close_matches(word, list(options), n=1)
    return f" (did you mean '{hint[0]}'?)" if hint else ""


def _plain(v: Any) -> Any:
    if isinstance(v, Mapping):
        return {k: _plain(x) for k, x in v.items() if x is not None}
    if isinstance(v, tuple | list):
        return [_plain(x) for x in v]
    return v


# --------------------------------------------------------------------------- loading


def read_toml(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{p}: config file not found")
    try:
        with p.open("rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{p}: not valid TOML: {err}") from err
    except OSError as err:
        raise ConfigError(f"{p}: cannot read config: {err.strerror}") from err


def parse_value(text: str) -> Any:
    """A ``--set``/``--grid`` value: TOML syntax (numbers, arrays, true), else a bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_override(tree: dict[str, Any], dotted: str, value: Any) -> None:
    """Set ``dotted`` (``section.key`` or ``imu.NAME.key``) in a raw TOML tree, in place."""
    parts = dotted.split(".")
    if len(parts) < 2 or not all(parts):
        raise ConfigError(f"--set {dotted}: expected SECTION.KEY or imu/marker/variant.NAME.KEY")
    section = parts[0]
    if section not in SCHEMA:
        raise ConfigError(f"--set {dotted}: unknown section '{section}'{_dym(section, SCHEMA)}")
    if section in ARRAYS:
        if len(parts) < 3:
            raise ConfigError(f"--set {dotted}: address a {section} by name: {section}.NAME.KEY")
        name, key = parts[1], ".".join(parts[2:])
        items = tree.setdefault(section, [])
        match = [t for t in items if isinstance(t, dict) and t.get("name") == name]
        if not match:
            names = [str(t.get("name")) for t in items if isinstance(t, dict)]
            raise ConfigError(
                f"--set {dotted}: no {section} named '{name}' (have: {', '.join(names) or 'none'})"
            )
        target = match[0]
    else:
        key = ".".join(parts[1:])
        target = tree.setdefault(section, {})
        if not isinstance(target, dict):
            raise ConfigError(f"--set {dotted}: '{section}' is not a table")
    if section == "variant" and key.startswith("set."):
        target.setdefault("set", {})[key[4:]] = value
        return
    if "." in key and section != "direct_fusion":
        raise ConfigError(f"--set {dotted}: '{key}' is not a key of [{section}]")
    if section == "direct_fusion" and key.startswith("joints."):
        target.setdefault("joints", {})[key[7:]] = value
        return
    target[key] = value


def _check_table(section: str, table: Any, where: str, base: Path | None) -> dict[str, Any]:
    schema = SCHEMA[section]
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: expected a table")
    out: dict[str, Any] = {}
    for k in table:
        if k not in schema:
            raise ConfigError(f"{where}.{k}: unknown key{_dym(k, schema)}")
    for k, spec in schema.items():
        if k in table:
            v = spec.check(f"{where}.{k}", table[k])
            if spec.path and isinstance(v, str) and base is not None:
                v = _resolve_path(v, base, urdf=(section == "robot"))
            out[k] = v
        elif spec.required:
            raise ConfigError(f"{where}.{k}: required key is missing")
        else:
            out[k] = spec.default
    return out


def _resolve_path(v: str, base: Path, urdf: bool) -> str:
    looks_like_path = "/" in v or "\\" in v or "." in Path(v).name
    if urdf and not looks_like_path:
        return v  # a shipped robot's name
    p = Path(v).expanduser()
    return str(p if p.is_absolute() else (base / p).resolve())


def build_config(
    tree: Mapping[str, Any],
    source: Path | None = None,
    overrides: Sequence[tuple[str, Any]] = (),
) -> Config:
    """Validate a raw TOML tree (after overrides) into a :class:`Config`."""
    import copy

    raw: dict[str, Any] = copy.deepcopy(dict(tree))
    for key, value in overrides:
        apply_override(raw, key, value)
    base = source.parent if source is not None else Path.cwd()
    where = source.name if source is not None else "config"
    for s in raw:
        if s not in SCHEMA:
            raise ConfigError(f"{where}: unknown section [{s}]{_dym(s, SCHEMA)}")
    for s in REQUIRED_SECTIONS:
        if s not in raw:
            raise ConfigError(f"{where}: the [{s}] section is required")
    sec: dict[str, Any] = {}
    for s in SCHEMA:
        if s in ARRAYS:
            items = raw.get(s, [])
            if not isinstance(items, list):
                raise ConfigError(f"{where}: '{s}' must be an array of tables ([[{s}]])")
            checked = []
            seen: set[str] = set()
            for i, t in enumerate(items):
                label = f"{s}.{t.get('name', i) if isinstance(t, dict) else i}"
                c = _check_table(s, t, label, base)
                if c["name"] in seen:
                    raise ConfigError(f"{label}: the name '{c['name']}' is used twice")
                seen.add(c["name"])
                checked.append(c)
            sec[s] = checked
        else:
            sec[s] = _check_table(s, raw.get(s, {}), s, base)
    # presets fill the filter keys the config leaves unset
    given = raw.get("filter", {}) if isinstance(raw.get("filter"), dict) else {}
    if sec["filter"]["preset"] == "paper":
        for k, v in PAPER_PRESET.items():
            if k not in given:
                sec["filter"][k] = v
    t = sec["time"]
    if t["rate_hz"] is not None:  # a fixed rate replaces the tick stream (even via --set)
        t["tick"] = None
    elif t["tick"] is None:
        t["tick"] = sec["reference"]["topic"]
    joints = sec["robot"]["joints"]
    kw = sec["reference"]["kappa"]
    if isinstance(kw, tuple) and len(kw) != len(joints):
        raise ConfigError(
            f"reference.kappa: {len(kw)} values for {len(joints)} joints (give one number, "
            "or one per robot.joints entry)"
        )
    for j in sec["direct_fusion"]["joints"]:
        if j not in joints:
            raise ConfigError(
                f"direct_fusion.joints.{j}: not a state joint{_dym(j, joints)} "
                f"(robot.joints: {', '.join(joints)})"
            )
    imu_names = [i["name"] for i in sec["imu"]]
    for j, (a, b) in sec["direct_fusion"]["joints"].items():
        for n in (a, b):
            if n != "base" and n not in imu_names:
                raise ConfigError(
                    f"direct_fusion.joints.{j}: '{n}' is not an IMU name{_dym(n, imu_names)} "
                    "(or \"base\")"
                )
    stream_names = ["reference"]
    for kind in ("imu", "marker"):
        for item in sec[kind]:
            if item["name"] in stream_names:
                raise ConfigError(
                    f"{kind}.{item['name']}.name: already used by another stream (IMU and "
                    "marker names must be unique, and not 'reference')"
                )
            stream_names.append(item["name"])
    for m in sec["marker"]:
        if m["relative_to"] == m["topic"]:
            raise ConfigError(f"marker.{m['name']}.relative_to: cannot be its own topic")
    for v in sec["variant"]:
        for k in v["set"]:
            if k.split(".", 1)[0] in ("robot", "time"):
                raise ConfigError(
                    f"variant.{v['name']}.set.{k}: variants cannot change robot.* or time.* "
                    "(every method of a compare is scored on the same robot and ticks)"
                )
        for k, val in v["set"].items():
            try:
                probe = copy.deepcopy(raw)
                apply_override(probe, k, val)
            except ConfigError as err:
                raise ConfigError(f"variant.{v['name']}.set: {err}") from err
    sim = dict(sec["simulate"])
    csv = sim.pop("waypoints_csv")
    simulate_settings = SimulateSettings(**sim)
    resolved = {k: v for k, v in sec.items() if k not in ARRAYS}
    for k in ARRAYS:
        resolved[k] = sec[k]
    return Config(
        robot=RobotConfig(**sec["robot"]),
        time=TimeConfig(**sec["time"]),
        filter=FilterConfig(**sec["filter"]),
        reference=ReferenceConfig(**sec["reference"]),
        imu=tuple(ImuConfig(**i) for i in sec["imu"]),
        marker=tuple(MarkerConfig(**m) for m in sec["marker"]),
        direct_fusion=DirectFusionConfig(**sec["direct_fusion"]),
        report=ReportConfig(**sec["report"]),
        simulate=simulate_settings,
        simulate_waypoints_csv=csv,
        variant=tuple(VariantConfig(**v) for v in sec["variant"]),
        source=source,
        raw=_plain(resolved),
        tree=copy.deepcopy(raw),
    )


def load_config(path: str | Path, overrides: Sequence[str] = ()) -> Config:
    """Read, override (``KEY=VALUE`` strings) and validate a config file."""
    p = Path(path)
    tree = read_toml(p)
    pairs = [split_assignment(o, "--set") for o in overrides]
    return build_config(tree, source=p.resolve(), overrides=pairs)


def split_assignment(text: str, option: str) -> tuple[str, Any]:
    if "=" not in text:
        raise ConfigError(f"{option} {text}: expected KEY=VALUE, e.g. filter.particles=512")
    k, v = text.split("=", 1)
    return k.strip(), parse_value(v.strip())
