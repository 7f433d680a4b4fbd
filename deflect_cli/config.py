"""The TOML config: validation before any work starts, dotted-key overrides, presets.

A config is parsed into frozen dataclasses. Every table is a dataclass whose keys are declared
once with :func:`deflect_cli.configkeys.key` (type check, default, path): the core sections
below (``[robot]``, ``[time]``, ``[filter]``, ``[direct_fusion]``, ``[report]``,
``[simulate]``, ``[[variant]]``) and one section per registered sensor kind
(:data:`deflect_cli.sensors.KINDS`: ``[reference]``, ``[[imu]]``, ``[[marker]]``, ...). Unknown
keys are an error with a "did you mean". Relative paths are relative to the config file.
Overrides use dotted keys, the same that ``deflect sweep --grid`` takes:
``filter.particles=512``; arrays of tables are addressed by their ``name``:
``imu.link2.bingham=[-800,-800,-800,0]``, ``marker.ee.role=truth``.

Presets: ``filter.preset = "deflect"`` (default) or ``"paper"`` (the paper's Table I: absolute
state, κ0 = 0.1, κv = 5, resampling every step, κw = 15, IMU λ = (-800, -800, 0, 0), marker
Σ = 0.01 m² per axis). A preset fills the keys that the config does not set itself.
"""

from __future__ import annotations

import copy
import dataclasses
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import tomli_w

from deflect_cli import sensors
from deflect_cli.configkeys import (
    Key,
    any_table,
    boolean,
    did_you_mean,
    key,
    number,
    numbers,
    optional,
    pairs_table,
    schema_of,
    string,
    strings,
    table_of_numbers,
)
from deflect_cli.errors import ConfigError
from deflect_cli.filter import STATES, FilterSettings
from deflect_cli.resampling import SCHEMES
from deflect_cli.sensors.base import SensorKind
from deflect_cli.series import TimeSource
from deflect_cli.simulate import SimulateSettings

# --------------------------------------------------------------------------- core sections

_FILTER = FilterSettings()  # the one place the filter's defaults are written

@dataclass(frozen=True, kw_only=True)
class RobotConfig:
    urdf: str = key(string(), path=True)
    joints: tuple[str, ...] = key(strings(nonempty=True))
    base_frame: str | None = key(optional(string()), None)
    hold: Mapping[str, float] = key(table_of_numbers, {})
    # rad per N·m: θeff ≈ θref + c·g(θref) per state joint (deflect calibrate fits it)
    compliance: Mapping[str, float] = key(table_of_numbers, {})
    # rad: each joint's play, θeff += b·s with s its side (deflect_cli.play; calibrate fits it)
    backlash: Mapping[str, float] = key(table_of_numbers, {})


@dataclass(frozen=True, kw_only=True)
class TimeConfig:
    source: TimeSource = key(string(("header", "log")), "header")
    tick: str | None = key(optional(string()), None)
    rate_hz: float | None = key(optional(number(0.0, lo_open=True)), None)
    max_age: float = key(number(0.0, lo_open=True), 0.1)
    # the time window filtered: s from the first reference message, or an absolute stamp (s
    # since the epoch: any value >= WINDOW_ABSOLUTE_S); None: the whole recording
    start: float | None = key(optional(number()), None)
    end: float | None = key(optional(number()), None)


#: time.start/time.end at or above this (s) are absolute stamps (2001-09-09 and later)
WINDOW_ABSOLUTE_S = 1e9


@dataclass(frozen=True, kw_only=True)
class FilterConfig:
    """``[filter]``; defaults are :class:`~deflect_cli.filter.FilterSettings`'s."""

    preset: str = key(string(("deflect", "paper")), "deflect")
    particles: int = key(number(2, 10_000_000, integer=True), _FILTER.particles)
    seed: int = key(number(0, integer=True), _FILTER.seed)
    kappa_initial: float | None = key(optional(number(0.0)), _FILTER.kappa_initial)
    kappa_system: float = key(number(0.0), _FILTER.kappa_system)
    state: str = key(string(STATES), _FILTER.state)
    resampling: str = key(string(tuple(SCHEMES)), _FILTER.resampling)
    resample_below: float = key(number(0.0, 1.0), _FILTER.resample_below)
    level: float = key(number(0.0, 1.0, lo_open=True, hi_open=True), _FILTER.level)
    # threads for the particle loops (blocks of 2048 particles: helps from N = 4096 on); the
    # results do not depend on it
    threads: int = key(number(1, 256, integer=True), _FILTER.threads)
    # offset state: the prior allows the most loaded joint to deflect this much (1σ, degrees)
    prior_bend_deg: float = key(number(0.0, 90.0), 5.0)
    # offset state: the compliance errors' prior sd (rad/(N·m)) of the joints without a
    # compliance model; 0 (the default): the one prior_bend_deg gives (deflect calibrate writes
    # the largest compliance it determined)
    prior_compliance: float = key(number(0.0, 10.0), 0.0)
    # offset state: each sampled joint's play (backlash) the model does not know (1σ, degrees);
    # 0 (the default): no play errors carried (docs/measurements.md: measured on and off)
    prior_play_deg: float = key(number(0.0, 10.0), 0.0)
    # the estimate's per-tick deviation from its posture-dependent part (μ, and the learnt
    # compliance and play errors) smoothed over this window (s, centred; 0: off, as the paper)
    smooth_s: float = key(number(0.0, 60.0), 1.0)


@dataclass(frozen=True, kw_only=True)
class DirectFusionConfig:
    euler: str = key(string(("xyz", "yxz")), "yxz")
    joints: Mapping[str, tuple[str, str]] = key(pairs_table, {})


@dataclass(frozen=True, kw_only=True)
class ReportConfig:
    frames: tuple[str, ...] = key(strings(), ())
    plots: bool = key(boolean, True)
    plot_format: str = key(string(("png", "pdf", "svg")), "png")
    mcap: bool = key(boolean, True)  # OUT/estimate.mcap: θeff as JointState, frames as /tf
    tum: bool = key(boolean, False)  # OUT/tum/F.tum: each report frame for evo


@dataclass(frozen=True, kw_only=True)
class VariantConfig:
    name: str = key(string())
    set: Mapping[str, Any] = key(any_table, {})


PAPER_PRESET = {"kappa_initial": 0.1, "kappa_system": 5.0, "state": "absolute",
                "particles": 2048, "resample_below": 1.0, "smooth_s": 0.0}
#: the sensors' keys of the paper's Table I, per section (its κw, λ and Σ), which the paper
#: preset fills where a config leaves them unset
PAPER_SENSORS: dict[str, dict[str, Any]] = {
    "reference": {"kappa": 15.0},
    "imu": {"bingham": (-800.0, -800.0, 0.0, 0.0)},
    "marker": {"covariance": (0.01, 0.01, 0.01)},
}


#: simulate.* keys whose values are not numbers >= 0 (the rest are rates, noise levels, times)
_SIMULATE_SPECIAL = {
    "waypoints": optional(lambda k, v: tuple(numbers()(k, r) for r in v)
                          if isinstance(v, list) else numbers()(k, v)),
    "start_ns": number(0, integer=True),
    "gain": optional(number()),  # negative: a drooping arm; absent: from max_bend_deg
    "imu_time_offset_s": number(),  # either sign
    "gyro_bias_correlation_s": number(0.0, lo_open=True),
}


def _simulate_schema() -> dict[str, Key]:
    """simulate.* keys from :class:`~deflect_cli.simulate.SimulateSettings`'s fields."""
    out: dict[str, Key] = {}
    for f in fields(SimulateSettings):
        out[f.name] = Key(_SIMULATE_SPECIAL.get(f.name, number(0.0)), f.default)
    out["waypoints_csv"] = Key(optional(string()), None, path=True)
    return out


#: core sections: name -> (table dataclass, array of named tables)
_CORE: dict[str, tuple[type | None, bool]] = {
    "robot": (RobotConfig, False),
    "time": (TimeConfig, False),
    "filter": (FilterConfig, False),
    "direct_fusion": (DirectFusionConfig, False),
    "report": (ReportConfig, False),
    "simulate": (None, False),
    "variant": (VariantConfig, True),
}


def schema() -> dict[str, dict[str, Key]]:
    """Every section's keys: the core sections and one per registered sensor kind."""
    out: dict[str, dict[str, Key]] = {}
    for name, (cls, _) in _CORE.items():
        out[name] = _simulate_schema() if cls is None else schema_of(cls)
    for k in sensors.KINDS.values():
        out[k.section] = schema_of(k.settings)
    return out


def arrays() -> tuple[str, ...]:
    """Sections that are arrays of named tables (``[[imu]]``), addressed by name in keys."""
    out = [k.section for k in sensors.KINDS.values() if not k.single]
    return (*out, *(n for n, (_, arr) in _CORE.items() if arr))


def _required_sections() -> tuple[str, ...]:
    return ("robot", *(k.section for k in sensors.KINDS.values() if k.required))


# --------------------------------------------------------------------------- the config


@dataclass(frozen=True)
class Config:
    robot: RobotConfig
    time: TimeConfig
    filter: FilterConfig
    direct_fusion: DirectFusionConfig
    report: ReportConfig
    simulate: SimulateSettings
    simulate_waypoints_csv: str | None
    variant: tuple[VariantConfig, ...]
    #: per sensor kind: its settings (a single table) or a tuple of them (named tables)
    sensors: Mapping[str, Any] = field(default_factory=dict)
    source: Path | None = None  # the config file, for relative paths and messages
    calibrations: tuple[str, ...] = ()  # calibration fragments overlaid (in order)
    #: the dotted keys a calibration set and no override did (``imu.NAME.bingham``, ...): the
    #: paper preset fills its own Table I keys among them as if unset
    calibrated_keys: frozenset[str] = frozenset()
    raw: Mapping[str, Any] = field(default_factory=dict)  # resolved: every key, defaults filled
    tree: Mapping[str, Any] = field(default_factory=dict)  # as written, overrides applied

    def with_overrides(self, overrides: Sequence[tuple[str, Any]]) -> Config:
        """This config with more dotted-key overrides, validated again."""
        return dataclasses.replace(build_config(self.tree, self.source, overrides,
                                                calibrated_keys=self.calibrated_keys),
                                   calibrations=self.calibrations)

    def to_toml(self) -> str:
        return tomli_w.dumps(_plain(self.raw))

    def sensor_items(self) -> list[tuple[SensorKind, Any]]:
        """Every configured sensor as (kind, settings), in registry order."""
        out: list[tuple[SensorKind, Any]] = []
        for section, k in sensors.KINDS.items():
            v = self.sensors.get(section)
            if v is None:
                continue
            out += [(k, v)] if k.single else [(k, item) for item in v]
        return out

    # the shipped kinds, by name (for the baselines and the simulator, which know them)
    @property
    def reference(self) -> Any:
        return self.sensors["reference"]

    @property
    def imu(self) -> tuple[Any, ...]:
        return tuple(self.sensors.get("imu", ()))

    @property
    def marker(self) -> tuple[Any, ...]:
        return tuple(self.sensors.get("marker", ()))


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
    known = schema()
    if section not in known:
        raise ConfigError(f"--set {dotted}: unknown section '{section}'"
                          f"{did_you_mean(section, known)}")
    if section in arrays():
        if len(parts) < 3:
            raise ConfigError(f"--set {dotted}: address a {section} by name: {section}.NAME.KEY")
        name, k = parts[1], ".".join(parts[2:])
        items = tree.setdefault(section, [])
        match = [t for t in items if isinstance(t, dict) and t.get("name") == name]
        if not match:
            names = [str(t.get("name")) for t in items if isinstance(t, dict)]
            raise ConfigError(
                f"--set {dotted}: no {section} named '{name}' (have: {', '.join(names) or 'none'})"
            )
        target = match[0]
    else:
        k = ".".join(parts[1:])
        target = tree.setdefault(section, {})
        if not isinstance(target, dict):
            raise ConfigError(f"--set {dotted}: '{section}' is not a table")
    if section == "variant" and k.startswith("set."):
        target.setdefault("set", {})[k[4:]] = value
        return
    table, _, sub = k.partition(".")
    if sub:
        if (section, table) not in _TABLE_KEYS:
            raise ConfigError(f"--set {dotted}: '{k}' is not a key of [{section}]")
        inner = target.setdefault(table, {})
        if not isinstance(inner, dict):
            raise ConfigError(f"--set {dotted}: {section}.{table} is not a table")
        inner[sub] = value
        return
    target[k] = value


#: keys whose value is a table of joint = value, addressed further: robot.compliance.JOINT
_TABLE_KEYS = {("direct_fusion", "joints"), ("robot", "hold"), ("robot", "compliance"),
               ("robot", "backlash")}


def _check_table(keys: Mapping[str, Key], table: Any, where: str, base: Path | None,
                 urdf: bool = False) -> dict[str, Any]:
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: expected a table")
    out: dict[str, Any] = {}
    for k in table:
        if k not in keys:
            raise ConfigError(f"{where}.{k}: unknown key{did_you_mean(k, keys)}")
    for k, spec in keys.items():
        if k in table:
            v = spec.check(f"{where}.{k}", table[k])
            if spec.path and isinstance(v, str) and base is not None:
                v = _resolve_path(v, base, urdf=urdf)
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


def _check_array(section: str, keys: Mapping[str, Key], items: Any, where: str,
                 base: Path | None) -> list[dict[str, Any]]:
    if not isinstance(items, list):
        raise ConfigError(f"{where}: '{section}' must be an array of tables ([[{section}]])")
    checked = []
    seen: set[str] = set()
    for i, t in enumerate(items):
        label = f"{section}.{t.get('name', i) if isinstance(t, dict) else i}"
        c = _check_table(keys, t, label, base)
        if c["name"] in seen:
            raise ConfigError(f"{label}: the name '{c['name']}' is used twice")
        seen.add(c["name"])
        checked.append(c)
    return checked


def _check_cross(sec: dict[str, Any], raw: dict[str, Any]) -> None:
    """Checks across sections: direct fusion, unique stream names, variants."""
    joints = sec["robot"]["joints"]
    for table in ("compliance", "backlash"):
        for j in sec["robot"][table]:
            if j not in joints:
                raise ConfigError(
                    f"robot.{table}.{j}: not a state joint{did_you_mean(j, joints)} "
                    f"(robot.joints: {', '.join(joints)})"
                )
    for j in sec["direct_fusion"]["joints"]:
        if j not in joints:
            raise ConfigError(
                f"direct_fusion.joints.{j}: not a state joint{did_you_mean(j, joints)} "
                f"(robot.joints: {', '.join(joints)})"
            )
    imu_names = [i["name"] for i in sec.get("imu", [])]
    for j, (a, b) in sec["direct_fusion"]["joints"].items():
        for n in (a, b):
            if n != "base" and n not in imu_names:
                raise ConfigError(
                    f"direct_fusion.joints.{j}: '{n}' is not an IMU name"
                    f"{did_you_mean(n, imu_names)} (or \"base\")"
                )
    # every sensor's name is its term's and its stream's name in the outputs
    singles = [k.section for k in sensors.KINDS.values() if k.single and k.section in sec]
    names = list(singles)
    for k in sensors.KINDS.values():
        if k.single:
            continue
        for item in sec.get(k.section, []):
            if item["name"] in names:
                raise ConfigError(
                    f"{k.section}.{item['name']}.name: already used by another stream (sensor "
                    f"names must be unique, and not {' or '.join(repr(n) for n in singles)})"
                )
            names.append(item["name"])
    for v in sec["variant"]:
        for k2 in v["set"]:
            if k2.split(".", 1)[0] in ("robot", "time"):
                raise ConfigError(
                    f"variant.{v['name']}.set.{k2}: variants cannot change robot.* or time.* "
                    "(every method of a compare is scored on the same robot and ticks)"
                )
        for k2, val in v["set"].items():
            try:
                probe = copy.deepcopy(raw)
                apply_override(probe, k2, val)
            except ConfigError as err:
                raise ConfigError(f"variant.{v['name']}.set: {err}") from err


def build_config(
    tree: Mapping[str, Any],
    source: Path | None = None,
    overrides: Sequence[tuple[str, Any]] = (),
    calibrated_keys: frozenset[str] = frozenset(),
) -> Config:
    """Validate a raw TOML tree (after overrides) into a :class:`Config`.
    ``calibrated_keys``: the dotted keys of the tree that a calibration set (an override of the
    same key makes it the user's own again). The paper preset is the paper's Table I: its κv,
    κw, λ and Σ replace a calibration's, which are set for deflect's offset state and noise
    model (in the paper's absolute state κw is θref's likelihood given θeff and κv a random
    walk's; a calibrated λ of −1e5 against κv = 5 degenerates the cloud); the calibration's
    mounts, offsets, compliances and plays hold."""
    raw: dict[str, Any] = copy.deepcopy(dict(tree))
    for k, value in overrides:
        apply_override(raw, k, value)
    calibrated_keys = calibrated_keys - {k for k, _ in overrides}
    base = source.parent if source is not None else Path.cwd()
    where = source.name if source is not None else "config"
    keys = schema()
    array_sections = arrays()
    for s in raw:
        if s not in keys:
            raise ConfigError(f"{where}: unknown section [{s}]{did_you_mean(s, keys)}")
    for s in _required_sections():
        if s not in raw:
            raise ConfigError(f"{where}: the [{s}] section is required")
    sec: dict[str, Any] = {}
    for s, ks in keys.items():
        if s in array_sections:
            sec[s] = _check_array(s, ks, raw.get(s, []), where, base)
        elif s in raw or s in _CORE:
            sec[s] = _check_table(ks, raw.get(s, {}), s, base, urdf=(s == "robot"))
    # presets fill the filter keys the config leaves unset
    given = raw.get("filter", {}) if isinstance(raw.get("filter"), dict) else {}
    if sec["filter"]["preset"] == "paper":
        for k, v in PAPER_PRESET.items():
            if k not in given or f"filter.{k}" in calibrated_keys:
                sec["filter"][k] = v
        for section, values in PAPER_SENSORS.items():
            if section not in sec:
                continue
            got = raw.get(section, {})
            if section in array_sections:
                pairs = [(t, g if isinstance(g, dict) else {})
                         for t, g in zip(sec[section], got if isinstance(got, list) else [],
                                         strict=False)]
            else:
                pairs = [(sec[section], got if isinstance(got, dict) else {})]
            for table, given_keys in pairs:
                for k, v in values.items():
                    dotted = (f"{section}.{table.get('name')}.{k}"
                              if section in array_sections else f"{section}.{k}")
                    if k not in given_keys or dotted in calibrated_keys:
                        table[k] = v
    t = sec["time"]
    if t["rate_hz"] is not None:  # a fixed rate replaces the tick stream (even via --set)
        t["tick"] = None
    elif t["tick"] is None:
        t["tick"] = sec["reference"]["topic"]
    # the sensors' settings objects, and their own cross-key checks
    sensor_items: dict[str, Any] = {}
    for kind in sensors.KINDS.values():
        if kind.section not in sec:
            continue
        if kind.single:
            sensor_items[kind.section] = item = kind.settings(**sec[kind.section])
            kind.validate(item, sec)
        else:
            sensor_items[kind.section] = tuple(kind.settings(**i) for i in sec[kind.section])
            for item in sensor_items[kind.section]:
                kind.validate(item, sec)
    _check_cross(sec, raw)
    sim = dict(sec["simulate"])
    csv = sim.pop("waypoints_csv")
    resolved = {k: v for k, v in sec.items() if k not in array_sections}
    for k in array_sections:
        resolved[k] = sec[k]
    return Config(
        robot=RobotConfig(**sec["robot"]),
        time=TimeConfig(**sec["time"]),
        filter=FilterConfig(**sec["filter"]),
        direct_fusion=DirectFusionConfig(**sec["direct_fusion"]),
        report=ReportConfig(**sec["report"]),
        simulate=SimulateSettings(**sim),
        simulate_waypoints_csv=csv,
        variant=tuple(VariantConfig(**v) for v in sec["variant"]),
        sensors=sensor_items,
        source=source,
        raw=_plain(resolved),
        tree=copy.deepcopy(raw),
        calibrated_keys=calibrated_keys,
    )


def overlay(tree: dict[str, Any], fragment: Mapping[str, Any], where: str) -> None:
    """Merge a config fragment (``deflect calibrate``'s calibration.toml) into a raw tree, in
    place: tables key by key (``robot.compliance`` too), arrays of tables by ``name`` (the
    fragment's ``[[imu]] name = "link2"`` sets keys of the config's IMU link2)."""
    known = schema()
    for section, value in fragment.items():
        if section not in known:
            raise ConfigError(f"{where}: unknown section [{section}]"
                              f"{did_you_mean(section, known)}")
        if section in arrays():
            if not isinstance(value, list):
                raise ConfigError(f"{where}: '{section}' must be an array of tables")
            items = tree.setdefault(section, [])
            for t in value:
                name = t.get("name") if isinstance(t, dict) else None
                match = [x for x in items if isinstance(x, dict) and x.get("name") == name]
                if not match:
                    have = ", ".join(str(x.get("name")) for x in items if isinstance(x, dict))
                    raise ConfigError(f"{where}: {section}.{name} is not in the config (have: "
                                      f"{have or 'none'})")
                match[0].update({k: copy.deepcopy(v) for k, v in t.items() if k != "name"})
        elif isinstance(value, dict):
            target = tree.setdefault(section, {})
            for k, v in value.items():
                if isinstance(v, dict) and isinstance(target.get(k), dict):
                    target[k].update(copy.deepcopy(v))
                else:
                    target[k] = copy.deepcopy(v)
        else:
            raise ConfigError(f"{where}: '{section}' must be a table")


def dotted_keys(fragment: Mapping[str, Any]) -> list[str]:
    """A config fragment's keys as ``--set`` spells them: ``section.key`` for a table (one
    level of subtables too: ``robot.compliance.JOINT``), ``section.NAME.key`` for an item of an
    array of tables."""
    out: list[str] = []
    for section, value in fragment.items():
        if isinstance(value, list):
            out += [f"{section}.{t.get('name')}.{k}" for t in value if isinstance(t, dict)
                    for k in t if k != "name"]
        elif isinstance(value, dict):
            for k, v in value.items():
                out += ([f"{section}.{k}.{j}" for j in v] if isinstance(v, dict)
                        else [f"{section}.{k}"])
    return out


def _calibration_tree(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise ConfigError(f"calibration {path}: file not found (a calibration.toml written by "
                          "deflect calibrate)")
    return read_toml(path)


def load_config(path: str | Path, overrides: Sequence[str] = (),
                calibration: str | Path | None = None) -> Config:
    """Read a config file, overlay its calibration (the top-level ``calibration = "path"``
    key, relative to the config file, then ``calibration`` — ``--calibration FILE`` — on top),
    apply the overrides (``KEY=VALUE`` strings; they win) and validate."""
    p = Path(path)
    tree = read_toml(p)
    sources = []
    own = tree.pop("calibration", None)
    if own is not None:
        if not isinstance(own, str):
            raise ConfigError(f"{p.name}: calibration: expected a path to a calibration.toml")
        own_path = Path(own).expanduser()
        sources.append(own_path if own_path.is_absolute() else p.resolve().parent / own_path)
    if calibration is not None:
        sources.append(Path(calibration))
    calibrated: set[str] = set()
    for cal in sources:
        fragment = _calibration_tree(cal)
        overlay(tree, fragment, f"calibration {cal}")
        calibrated |= set(dotted_keys(fragment))
    pairs = [split_assignment(o, "--set") for o in overrides]
    cfg = build_config(tree, source=p.resolve(), overrides=pairs,
                       calibrated_keys=frozenset(calibrated))
    return dataclasses.replace(cfg, calibrations=tuple(str(s) for s in sources))


def split_assignment(text: str, option: str) -> tuple[str, Any]:
    if "=" not in text:
        raise ConfigError(f"{option} {text}: expected KEY=VALUE, e.g. filter.particles=512")
    k, v = text.split("=", 1)
    return k.strip(), parse_value(v.strip())
