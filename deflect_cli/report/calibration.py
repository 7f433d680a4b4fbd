"""``deflect calibrate``'s outputs: the config fragment (calibration.toml), the full result
(calibration.json) and the IMUs' tilt residuals before and after (plots/residuals.png)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from deflect_cli.pipeline.calibrate import CalibrateResult
from deflect_cli.report.files import begin, write_atomic


def fragment_tree(fragment: dict[str, Any]) -> dict[str, Any]:
    """Dotted keys (``imu.NAME.mount``, ``robot.compliance.JOINT``, ...) as a config tree whose
    arrays of tables are addressed by ``name``, as configs write them."""
    tree: dict[str, Any] = {}
    arrays: dict[str, dict[str, dict[str, Any]]] = {}
    for key, value in fragment.items():
        section, rest = key.split(".", 1)
        if section in ("imu", "marker"):
            name, k = rest.split(".", 1)
            arrays.setdefault(section, {}).setdefault(name, {"name": name})[k] = value
        else:
            target = tree.setdefault(section, {})
            *path, last = rest.split(".")
            for p in path:
                target = target.setdefault(p, {})
            target[last] = value
    for section, items in arrays.items():
        tree[section] = list(items.values())
    return tree


def _plain(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    if isinstance(v, np.ndarray):
        return _plain(v.tolist())
    if isinstance(v, np.floating | float):
        f = float(v)
        return f if math.isfinite(f) else None
    if isinstance(v, np.integer):
        return int(v)
    return v


def calibration_json(res: CalibrateResult) -> dict[str, Any]:
    r = res.result
    imus = {}
    for name in r.mount:
        imus[name] = {
            "mount_xyzw": r.mount[name], "mount_se_deg": r.mount_se_deg[name],
            "time_offset_s": r.time_offset_s[name], "time_offset_se_s": r.time_offset_se_s[name],
            "bingham": r.bingham[name], "tilt_sigma_deg": r.tilt_sigma_deg[name],
            "tilt_slow_deg": r.tilt_slow_deg.get(name),
            "accel_bias_g": r.accel_bias_g.get(name),
            "accel_bias_se_g": r.accel_bias_se_g.get(name),
        }
        b = res.before.get(name)
        if b is not None:
            imus[name]["before"] = {"mis_mounted": b.mis_mounted,
                                    "mount_correction_deg": b.correction_angle_deg,
                                    "statistic": b.statistic, "threshold": b.threshold,
                                    "tilt_rms_deg": b.tilt_rms_deg}
    return _plain({
        "logs": res.logs,
        "config": str(res.config.source) if res.config.source else None,
        "fragment": res.fragment(),
        "imus": imus,
        "compliance": {j: {"value": r.compliance[j], "se": r.compliance_se[j]}
                       for j in r.compliance},
        "backlash_rad": {j: {"value": r.backlash[j], "se": r.backlash_se[j]}
                         for j in r.backlash},
        # each encoder's white noise, from θref's fourth differences (reference.kappa: 1/(2·sd²))
        "encoder_noise_sd_deg": {j: math.degrees(v) for j, v in res.encoder_sd.items()},
        "markers": {m: {"covariance": r.marker_covariance[m],
                        "rotation_covariance": r.marker_rotation_covariance.get(m)}
                    for m in r.marker_covariance},
        "undetermined": [{"parameter": u.parameter, "reason": u.reason,
                          "direction": u.direction, "standard_error": u.standard_error,
                          "confounded_with": list(u.confounded_with)} for u in r.undetermined],
        "residuals": {k: vars(s) for k, s in r.statistics.items()},
        "autocorrelation_ticks": r.autocorrelation_ticks,
        "fit": {"iterations": r.iterations, "evaluations": r.evaluations, "cost": r.cost,
                "success": r.success, "message": r.message},
    })


def write_calibration(res: CalibrateResult, out: Path, plots: bool = True,
                      fmt: str = "png") -> list[Path]:
    """calibration.toml, calibration.json and plots/residuals.png in ``out``."""
    begin(out)
    files = [out / "calibration.toml", out / "calibration.json"]
    header = ("# deflect calibrate: fitted from " + ", ".join(res.logs) + "\n"
              "# overlay it with `--calibration` or `calibration = \"path\"` in a config\n")
    write_atomic(files[0], header + tomli_w.dumps(fragment_tree(res.fragment())))
    write_atomic(files[1], json.dumps(calibration_json(res), indent=2))
    if plots and res.result.tilt_series:
        files.append(_plot_residuals(res, out / "plots" / f"residuals.{fmt}"))
    return files


def _plot_residuals(res: CalibrateResult, path: Path) -> Path:
    from deflect_cli.report.plots import plot_tilt_residuals

    r = res.result
    rms = {name: (s.before_rms, s.after_rms) for key, s in r.statistics.items()
           if key.startswith("imu.") for name in [key[4:]]}
    panels = {name: [((ts.stamp_ns - ts.stamp_ns[0]) * 1e-9, ts.before_deg, ts.after_deg)
                     for ts in runs] for name, runs in r.tilt_series.items()}
    return plot_tilt_residuals(panels, rms, path)
