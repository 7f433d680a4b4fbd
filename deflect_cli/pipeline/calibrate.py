"""``deflect calibrate`` as library functions: recordings turned into the calibration's data
(:mod:`deflect_cli.calibration`, the numerical core), the fit, and the mis-mount check that
``deflect run`` makes. Nothing here prints or writes files.

The data of one recording: the ticks and θref as the filter sees them; each IMU's attitude
stage output on its own clock (its stamps and orientations before alignment on the ticks); each
observed marker on the ticks (its orientation too where ``orientation_bingham`` fuses it). For
the fit, the IMUs are read with neither their configured mount nor their time offset applied
(those are the fit's priors); the check in ``deflect run`` takes the run's own inputs, which
have them applied.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from deflect_cli.calibration import (
    CalibrationResult,
    CalibrationSettings,
    ImuRecording,
    ImuResidualStatistics,
    MarkerRecording,
    Parameters,
    Recording,
    calibrate,
    encoder_noise_sd,
    imu_residual_statistics,
)
from deflect_cli.config import Config
from deflect_cli.errors import ConfigError, UsageError
from deflect_cli.pipeline.inputs import Inputs, prepare


def raw_imu_config(config: Config) -> Config:
    """The config with each IMU's stage output left as the stage gives it: no mount, no time
    offset (the calibration's priors), no yaw alignment (tilt residuals do not see yaw), and
    no motion compensation: it would rotate the link's acceleration into the IMU's axes by a
    mount the fit has not found yet (on Panda, 5° mounts: the link6 mount came out 0.31° off
    with it, 0.2° without)."""
    sets: list[tuple[str, Any]] = []
    for i in config.imu:
        sets += [(f"imu.{i.name}.time_offset", 0.0), (f"imu.{i.name}.mount", [0, 0, 0, 1]),
                 (f"imu.{i.name}.align_yaw", False),
                 (f"imu.{i.name}.motion_compensation", False)]
    return config.with_overrides(sets) if sets else config


def _covariance(cov: Any) -> np.ndarray:
    c = np.asarray(cov, dtype=float)
    return np.diag(c) if c.shape == (3,) else c


def recording_from(config: Config, inputs: Inputs, name: str, priors: bool = True,
                   decimate: int = 1) -> Recording:
    """The calibration's data from prepared inputs. ``priors``: the IMUs' configured mounts and
    time offsets are the fit's priors (inputs prepared with :func:`raw_imu_config`); else the
    inputs have them applied already. Every ``decimate``-th tick only."""
    table = inputs.table
    ticks = slice(None, None, max(1, decimate))
    imus = []
    for i in config.imu:
        obs = inputs.observations[i.name]
        offset = i.time_offset if priors else 0.0
        keep = (_near_ticks(obs.stamp_ns, table.stamp_ns[ticks], offset) if decimate > 1
                else slice(None))
        imus.append(ImuRecording(
            i.name, i.frame, obs.stamp_ns[keep], obs.values[keep],
            mount=i.mount if priors else (0.0, 0.0, 0.0, 1.0),
            time_offset_s=offset, bingham=i.bingham))
    markers = []
    for m in config.marker:
        if m.role != "observe" or m.name not in table.obs:
            continue
        v = table.obs[m.name][ticks]
        markers.append(MarkerRecording(
            m.name, m.frame, v[:, :3], v[:, 3:7] if m.orientation_bingham is not None else None,
            covariance=_covariance(m.covariance)))
    return Recording(table.stamp_ns[ticks], inputs.reference_held[ticks], imus, markers, name)


def _near_ticks(stamp_ns: np.ndarray, tick_ns: np.ndarray, offset_s: float,
                window_s: float | None = None) -> np.ndarray:
    """Which of an IMU's samples the residuals at the kept ticks read: those within
    ``window_s`` (default: the calibration's ``max_gap_s``, so that every tick keeps the two
    samples around it whenever they are close enough to count) of a tick on the IMU's clock
    (tick − offset), and the first and last (which set where the series begins and ends). With
    the ticks thinned (``deflect run``'s check keeps 400) the rest would only be carried: on a
    1-hour recording ~98 % of them; on the 5-minute one of bench_run.py 74 % (-6 MB at the
    run's peak)."""
    stamps = np.asarray(stamp_ns, dtype=np.int64)
    keep = np.zeros(stamps.shape[0], dtype=bool)
    if keep.size == 0 or len(tick_ns) == 0:
        return keep | True
    w = int(round((CalibrationSettings().max_gap_s if window_s is None else window_s) * 1e9))
    at = np.asarray(tick_ns, dtype=np.int64) - np.int64(round(offset_s * 1e9))  # ascending
    k = np.searchsorted(at, stamps)
    before = np.abs(stamps - at[np.clip(k - 1, 0, len(at) - 1)])
    after = np.abs(at[np.clip(k, 0, len(at) - 1)] - stamps)
    keep = np.minimum(before, after) <= w
    keep[0] = keep[-1] = True
    return keep


@dataclass
class CalibrateResult:
    """What ``deflect calibrate`` computed."""

    config: Config
    logs: list[str]
    result: CalibrationResult
    # per IMU the mis-mount test at the config's own parameters (before the calibration)
    before: dict[str, ImuResidualStatistics]
    # per marker: ticks per marker sample (a marker slower than the ticks is seen again on
    # the ticks in between: its samples are the independent ones)
    reuse: dict[str, float] = field(default_factory=dict)
    # per joint the encoders' white noise (rad; NaN: too few ticks to tell), from θref itself
    encoder_sd: dict[str, float] = field(default_factory=dict)

    def fragment(self) -> dict[str, Any]:
        """The config fragment: dotted keys → values; wholly undetermined parameters are left
        out, so an overlay keeps the config's own.

        The noise levels are scaled for the filter, which takes each tick's observation as
        independent. An attitude stage's tilt error is slow (its residuals stay correlated for
        κ ticks, κ ≈ 10–120): an IMU carries 1/κ of the information per tick that its scatter
        suggests, so its Bingham λ is divided by κ. A marker's noise is white, but a marker
        slower than the ticks is seen again on the ticks between its samples: its covariance is
        multiplied by the ticks per sample (its residuals' slow part — what the gravity model
        misses — is the filter's to estimate, not noise). Then the filter's intervals cover
        what the residuals show.

        The mounts' uncertainty is not written as an error state (``imu.NAME.mount_sd_deg``):
        half the fit's standard errors helped with a 3 mm marker and harmed with a 10 mm one
        (docs/measurements.md, Calibration).

        What the fit leaves is written as the filter's uncertainty instead: each joint's κw
        (``reference.kappa``) from its encoder's own white noise (the deviation from the
        calibrated model that the encoders cannot rule out; the config's κw ≈ 0.18° is a guess
        for an uncalibrated model), the system noise's κv raised to match in the offset state
        (a κw above κv has no effect there), and per IMU a slow tilt error state
        (``imu.NAME.tilt_bias_deg``) from its residual's slow part and its mount's standard
        error together: what the attitude stage's slow error and the mount the fit could not
        pin down leave in the IMU's tilt. Both are widened by the factors below, which the
        calibrated coverage benchmark set. And the prior of the compliance errors the filter
        carries for the joints whose compliance the fit left undetermined
        (``filter.prior_compliance``): the largest compliance it determined — the default,
        a bend of ``prior_bend_deg`` for the most loaded joint, is the scale of that one joint,
        which on the Panda is the stiffest (docs/measurements.md, Limitations in detail)."""
        frag = self.result.config_fragment(include_undetermined=False)
        frag.update(self._uncertainty())
        kappa = self.result.autocorrelation_ticks
        for key, value in list(frag.items()):
            parts = key.split(".")
            if len(parts) != 3:
                continue
            section, name, fld = parts
            if section == "imu" and fld == "bingham":
                k = max(1.0, float(kappa.get(f"imu.{name}", 1.0)))
                frag[key] = [float(v) / k for v in value]
            elif section == "marker" and fld == "covariance":
                k = max(1.0, self.reuse.get(name, 1.0))
                frag[key] = [[float(v) * k for v in row] for row in value]
        return frag

    def _uncertainty(self) -> dict[str, Any]:
        """The fragment's κw, κv and tilt error states (see :meth:`fragment`)."""
        cfg = self.config
        out: dict[str, Any] = {}
        joints = list(self.result.joints)
        sd = np.array([self.encoder_sd.get(j, np.nan) for j in joints])
        # only in the offset state, where κw is the deviation from the calibrated model; in the
        # absolute state it is θref's likelihood given θeff, which the bend itself widens
        if cfg.filter.state == "offset" and np.isfinite(sd).any():
            own = np.broadcast_to(np.asarray(cfg.reference.kappa, dtype=float),
                                  (len(joints),))
            var = DEVIATION_VARIANCE_FACTOR * np.maximum(sd, MIN_ENCODER_SD_RAD) ** 2
            kw = np.where(np.isfinite(sd), 1.0 / var, own)
            out["reference.kappa"] = [float(f"{k:.4g}") for k in kw]
            if cfg.filter.kappa_system:
                kv = max(cfg.filter.kappa_system, float(kw.max()))
                out["filter.kappa_system"] = float(f"{kv:.4g}")
        if cfg.filter.state == "offset":
            fit = self.result
            determined = [abs(c) for j, c in fit.compliance.items()
                          if fit.is_determined(f"robot.compliance.{j}")]
            # a joint left undetermined by the data, not structurally (a vertical axis, a joint
            # no sensor is downstream of: the filter carries no compliance error for those)
            left = any(u.parameter.startswith("robot.compliance.") and u.direction is None
                       and math.isfinite(u.standard_error) for u in fit.undetermined)
            if determined and left:
                out["filter.prior_compliance"] = float(f"{max(determined):.4g}")
        for imu in cfg.imu:
            n = imu.name
            slow = self.result.tilt_slow_deg.get(n, np.nan)
            se = np.asarray(self.result.mount_se_deg.get(n, np.full(3, np.nan)), dtype=float)
            if any(imu.mount_sd_deg) or not np.isfinite(slow):
                continue  # a mount error state of the user's own (the two exclude each other)
            se2 = float(np.mean(se[np.isfinite(se)] ** 2)) if np.isfinite(se).any() else 0.0
            sd_deg = min(TILT_STATE_FACTOR * math.sqrt(slow ** 2 + se2), 10.0)
            out[f"imu.{n}.tilt_bias_deg"] = float(f"{sd_deg:.3g}")
            out[f"imu.{n}.tilt_bias_time"] = TILT_BIAS_TIME_S
        return out


#: the encoders' noise written as κw is at least this (rad; 0.003°): a quantised encoder held
#: still shows none, and the filter's deviation then keeps a width it can sample
MIN_ENCODER_SD_RAD = 5e-5
#: the correlation time (s) of the tilt error states a calibration writes
TILT_BIAS_TIME_S = 20.0
#: κw = 1 / (this × the encoder's noise variance), and each tilt error state this many times
#: the IMU's slow residual and mount standard error combined: set by
#: benchmarks/calibrated_coverage.py (5 seeds of arm4, UR5 and Panda, 3 mm marker), where at
#: 1 and 1 the 95 % intervals held the truth on fewer than 90 % of the ticks for 54 of 75
#: joint-seeds, at 2 and 2 for 16 and 20 (two runs; docs/measurements.md, Limitations in detail)
DEVIATION_VARIANCE_FACTOR = 2.0
TILT_STATE_FACTOR = 2.0


def _parameters(config: Config, applied: bool) -> Parameters:
    """The config's mounts, offsets, compliances and plays (identity where ``applied``
    already)."""
    joint = {"compliance": dict(config.robot.compliance),
             "backlash": dict(config.robot.backlash)}
    if applied:
        return Parameters(**joint)
    return Parameters(mounts={i.name: i.mount for i in config.imu},
                      time_offsets_s={i.name: i.time_offset for i in config.imu}, **joint)


def calibrate_logs(config: Config, logs: Sequence[str | Path],
                   settings: CalibrationSettings | None = None) -> CalibrateResult:
    """IMU mounts, compliances, time offsets and noise levels fitted over ``logs``."""
    if not config.imu and not any(m.role == "observe" for m in config.marker):
        raise ConfigError("calibrate: the config fuses no IMU and no marker: nothing to fit "
                          "against the encoders")
    raw = raw_imu_config(config)
    prepared = [prepare(raw, log) for log in logs]
    recs = [recording_from(config, inp, str(log)) for inp, log in zip(prepared, logs,
                                                                       strict=True)]
    robot = prepared[0].robot
    try:
        result = calibrate(robot, recs, settings)
        before = imu_residual_statistics(robot, recs, _parameters(config, applied=False)) \
            if config.imu else {}
    except ValueError as err:
        raise UsageError(f"calibrate: {err}") from err
    reuse = {}
    for m in config.marker:
        if m.role == "observe" and all(m.name in p.observations for p in prepared):
            ticks = sum(len(p.table.stamp_ns) for p in prepared)
            samples = sum(len(p.observations[m.name]) for p in prepared)
            reuse[m.name] = ticks / max(samples, 1)
    sd = encoder_noise_sd([p.table.reference for p in prepared])
    encoder = {j: float(v) for j, v in zip(robot.joints, sd, strict=True)}
    return CalibrateResult(config, [str(x) for x in logs], result, before, reuse, encoder)


def mis_mount_warnings(config: Config, inputs: Inputs, max_ticks: int = 400) -> list[str]:
    """One line per IMU whose tilt residuals, at the config's mounts, time offsets and
    compliances, show a systematic offset larger than its noise explains — the calibration
    core's mis-mount test on the run's own inputs, thinned to ``max_ticks`` — naming
    ``deflect calibrate``."""
    if not config.imu:
        return []
    T = len(inputs.table.stamp_ns)
    rec = recording_from(config, inputs, "run", priors=False,
                         decimate=max(1, -(-T // max_ticks)))
    try:  # a check, not a fit: no jackknife (its power at 5° is T² ~ 10³ against 16)
        stats = imu_residual_statistics(inputs.robot, [rec], _parameters(config, applied=True),
                                        settings=CalibrationSettings(jackknife_block_s=None))
    except ValueError:  # too little data to test: nothing to say
        return []
    out = []
    for name, s in stats.items():
        if s.mis_mounted:
            out.append(
                f"imu.{name}: its tilt residuals show a systematic {s.correction_angle_deg:.1f}° "
                f"mount offset (T² = {s.statistic:.0f} > {s.threshold:.0f}), more than its noise "
                f"explains: imu.{name}.mount is likely off; `deflect calibrate` fits it from a "
                "recording whose postures change the gravity torque"
            )
    return out
