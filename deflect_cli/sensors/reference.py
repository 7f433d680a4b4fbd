"""The joint encoders: θref from a ``sensor_msgs/JointState`` topic, one von Mises term per joint.

Config: the ``[reference]`` table. The observation at a tick is θref (m,), each joint's latest
value (a message that lacks a joint leaves only that joint missing). The term is the paper's
``VM(κw, 0)(u − x)`` per joint (Sec. III-C, the likelihood of the reference angles).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import i0e

from deflect_cli.configkeys import key, number, number_or_numbers, optional, string
from deflect_cli.errors import ConfigError, TopicError
from deflect_cli.io.reader import StreamRequest
from deflect_cli.sensors.base import (
    FloatArray,
    KernelSpec,
    ObservationSeries,
    PrepareContext,
    SensorKind,
    StepContext,
    Term,
    drops,
)
from deflect_cli.sensors.kernels import vm_kernel
from deflect_cli.series import JointStateSeries


@dataclass(frozen=True, kw_only=True)
class ReferenceSettings:
    """``[reference]``: the encoder topic, κw (one value, or one per state joint), and the
    window of the encoders' smoothing in the offset state's centre (s; 0: none)."""

    topic: str = key(string())
    kappa: float | tuple[float, ...] = key(number_or_numbers, 1e5)
    max_age: float | None = key(optional(number(0.0, lo_open=True)), None)
    smooth_s: float = key(number(0.0, 10.0), 0.2)


class ReferenceAngles(Term):
    """θref given θeff: independent von Mises VM(κw, 0) on u − x per joint.

    ``obs`` is θref (m,); joints whose value is NaN (absent from the message) are skipped, so
    unlike other terms a partly missing observation is used for the joints it has.
    """

    encodes_reference = True

    def __init__(self, m: int, kappa: float | ArrayLike, name: str = "reference") -> None:
        kappa_arr = np.broadcast_to(np.asarray(kappa, dtype=float), (m,)).copy()
        if np.any(kappa_arr < 0) or not np.all(np.isfinite(kappa_arr)):
            raise ValueError("'kappa' must be finite and >= 0")
        self.name = name
        self.obs_size = m
        self.kappa = kappa_arr
        # log(2π I0(κ)) with I0(κ) = i0e(κ) e^κ; the kernel uses κ(cos d − 1) − log(2π i0e(κ))
        self._log_norm = np.log(2.0 * np.pi * i0e(kappa_arr))

    def is_missing(self, obs: FloatArray) -> bool:
        return bool(np.isnan(obs).all())

    def temper(self, weight: float) -> bool:
        # w·(κ cos d − κ − log 2π i0e κ): the kernel's κ and normaliser scaled by w
        self.kappa = self.kappa * weight
        self._log_norm = self._log_norm * weight
        return True

    def missing(self, obs: FloatArray) -> NDArray[np.bool_]:
        return np.asarray(np.isnan(obs).all(axis=1))

    def loglik(self, ctx: StepContext, obs: FloatArray, out: FloatArray) -> None:
        vm_kernel(ctx.theta, obs, self.kappa, self._log_norm, out, 0, out.shape[0])

    def kernel(self) -> KernelSpec:
        return KernelSpec("von_mises", kappa=self.kappa, log_norm=self._log_norm)


class ReferenceKind(SensorKind):
    section = "reference"
    settings = ReferenceSettings
    single = True
    required = True
    likelihood_keys = frozenset({"kappa"})

    def validate(self, item: ReferenceSettings, sections: Mapping[str, Any]) -> None:
        joints = sections["robot"]["joints"]
        if isinstance(item.kappa, tuple) and len(item.kappa) != len(joints):
            raise ConfigError(
                f"reference.kappa: {len(item.kappa)} values for {len(joints)} joints (give one "
                "number, or one per robot.joints entry)"
            )

    def requests(self, item: ReferenceSettings, config: Any, truth: bool) -> list[StreamRequest]:
        return [StreamRequest("reference", item.topic, "joint_states", config.time.source)]

    def prepare(self, item: ReferenceSettings, ctx: PrepareContext) -> None:
        ref = ctx.series("reference")
        assert isinstance(ref, JointStateSeries)
        if len(ref) == 0:
            raise TopicError(f"reference.topic {item.topic}: no usable messages "
                             f"({drops(ctx.counts('reference'))})")
        col = {n: i for i, n in enumerate(ref.names)}
        for j in ctx.robot.joints:
            if j not in col:
                raise TopicError(
                    f"reference.topic {item.topic}: joint '{j}' never appears "
                    f"(joints in the messages: {', '.join(ref.names)})"
                )
        ctx.reference = ref
        ctx.observations["reference"] = ObservationSeries(
            ref.stamp_ns, ref.position[:, [col[j] for j in ctx.robot.joints]],
            ctx.age_ns(item.max_age), "per_column")
        ctx.tick_streams.setdefault(item.topic, ref.stamp_ns)

    def terms(self, item: ReferenceSettings, robot: Any) -> list[Term]:
        return [ReferenceAngles(robot.m, item.kappa)]
