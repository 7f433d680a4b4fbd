"""Config keys: the checks a value must pass, and config tables declared as dataclasses.

A config table is a frozen, keyword-only dataclass whose fields are declared with :func:`key`:
the check, the default (written once, there) and whether it is a path. :func:`schema_of` reads
the schema back from the dataclass, so the config loader, ``--set``, the sweep and the
skeleton generator all see the same keys and defaults. Checks raise
:class:`~deflect_cli.errors.ConfigError` naming the key and what would be valid.
"""

from __future__ import annotations

import copy
import difflib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import MISSING, Field, dataclass, field, fields
from typing import Any

from deflect_cli.errors import ConfigError

__all__ = ["Check", "Key", "any_table", "boolean", "covariance", "default_of", "did_you_mean",
           "key", "matrix", "number", "number_or_numbers", "numbers", "optional", "pairs_table",
           "schema_of", "string", "strings", "table_of_numbers", "unit_quaternion"]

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


#: the variances (m²) a marker covariance may hold: 1 µm² to 100 m². Outside, the Gaussian's
#: log normaliser reaches hundreds of digits (a determinant of 1e-300) and says nothing useful.
VARIANCE_RANGE = (1e-12, 1e2)


def covariance(key: str, v: Any) -> Any:
    """Σ of a position measurement (m²): three variances (its diagonal) or a 3×3 matrix, which
    must be symmetric (to a relative 1e-9) and positive definite; every variance (the matrix's
    eigenvalues) in :data:`VARIANCE_RANGE`."""
    import numpy as np

    lo, hi = VARIANCE_RANGE
    valid = f"variances in [{lo:g}, {hi:g}] m²"
    if not (isinstance(v, list) and v and isinstance(v[0], list)):
        out = numbers(3)(key, v)
        bad = [x for x in out if not lo <= x <= hi]
        if bad:
            raise ConfigError(f"{key}: {bad[0]!r} is not a usable variance; give {valid}")
        return out
    rows = matrix(3, 3)(key, v)
    a = np.asarray(rows, dtype=float)
    if not np.isfinite(a).all():
        raise ConfigError(f"{key}: must be finite, got {v!r}")
    scale = float(np.abs(a).max())
    asym = np.abs(a - a.T)
    if asym.max() > 1e-9 * scale:
        i, j = np.unravel_index(int(np.argmax(asym)), a.shape)
        raise ConfigError(
            f"{key}: must be symmetric, but [{i}][{j}] = {a[i, j]!r} and [{j}][{i}] = "
            f"{a[j, i]!r}"
        )
    eig = np.linalg.eigvalsh(a)
    if eig.min() <= 0.0:
        raise ConfigError(f"{key}: must be positive definite (eigenvalues "
                          f"{', '.join(f'{x:.3g}' for x in eig)}); give {valid}")
    if eig.min() < lo or eig.max() > hi:
        raise ConfigError(f"{key}: eigenvalues {', '.join(f'{x:.3g}' for x in eig)} m²; give "
                          f"{valid} along every axis")
    return rows


def unit_quaternion(key: str, v: Any) -> Any:
    """An xyzw quaternion of non-zero norm, returned normalised."""
    q = numbers(4)(key, v)
    norm = sum(x * x for x in q) ** 0.5
    if not norm > 1e-9:
        raise ConfigError(f"{key}: a quaternion [x, y, z, w] of non-zero norm, got {v!r}")
    return tuple(x / norm for x in q)


def did_you_mean(word: str, options: Sequence[str] | Mapping[str, Any]) -> str:
    """`` (did you mean 'x'?)`` for the closest option, or an empty string."""
    hint = difflib.get_close_matches(word, list(options), n=1)
    return f" (did you mean '{hint[0]}'?)" if hint else ""


@dataclass(frozen=True)
class Key:
    """One key of a table: its check, its default, whether it is required or a file path
    (relative to the config file)."""

    check: Check
    default: Any = None
    required: bool = False
    path: bool = False


_REQUIRED = object()


def key(check: Check, default: Any = _REQUIRED, *, path: bool = False) -> Any:
    """A dataclass field that is also a config key (see the module docstring); no default
    makes the key required."""
    meta = {"check": check, "path": path}
    if default is _REQUIRED:
        return field(metadata=meta)
    if isinstance(default, dict | list):
        return field(default_factory=lambda: copy.deepcopy(default), metadata=meta)
    return field(default=default, metadata=meta)


def _default(f: Field[Any]) -> Any:
    if f.default is not MISSING:
        return f.default
    if f.default_factory is not MISSING:
        return f.default_factory()
    return None


def schema_of(cls: type) -> dict[str, Key]:
    """The keys of a table dataclass declared with :func:`key`, in field order."""
    out: dict[str, Key] = {}
    for f in fields(cls):
        if "check" not in f.metadata:
            continue
        required = f.default is MISSING and f.default_factory is MISSING
        out[f.name] = Key(f.metadata["check"], _default(f), required, f.metadata["path"])
    return out


def default_of(cls: type, name: str) -> Any:
    """The default of one key of a table dataclass."""
    return _default(next(f for f in fields(cls) if f.name == name))
