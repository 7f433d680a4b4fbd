"""The registry of sensor kinds: each kind of sensor is one module of this package.

A kind (:class:`~deflect_cli.sensors.base.SensorKind`) declares its config table, the streams it
reads, how they become per-tick observations and its likelihood term. The config, the reader
requests, the alignment and the filter take every kind from :data:`KINDS`, in this order (the
reference first: later kinds use θref). A new kind is a module and one :func:`register` call
(or one line below).
"""

from __future__ import annotations

from deflect_cli.sensors.base import SensorKind, Term
from deflect_cli.sensors.imu import ImuKind
from deflect_cli.sensors.marker import MarkerKind
from deflect_cli.sensors.reference import ReferenceKind

__all__ = ["KINDS", "SensorKind", "Term", "kind", "register", "unregister"]

#: section name -> kind, in the order the kinds prepare their observations
KINDS: dict[str, SensorKind] = {}


def register(k: SensorKind) -> SensorKind:
    """Add a kind of sensor (its ``section`` must be new); returns it."""
    if k.section in KINDS:
        raise ValueError(f"a sensor kind for [{k.section}] exists already")
    KINDS[k.section] = k
    return k


def unregister(section: str) -> None:
    """Remove a kind (tests that add a toy kind clean up with this)."""
    KINDS.pop(section, None)


def kind(section: str) -> SensorKind:
    return KINDS[section]


register(ReferenceKind())
register(ImuKind())
register(MarkerKind())
