"""``deflect calibrate CONFIG LOG... -o OUT``: IMU mounts, joint compliance, IMU time offsets and
sensor noise fitted from the recordings, as a config fragment to overlay."""

from __future__ import annotations

import math
from pathlib import Path

import click

from deflect_cli.commands.common import (
    common,
    existing_file,
    guarded,
    log_path,
    say,
    set_option,
    window_option,
)


@click.command(short_help="Fit IMU mounts, compliance, time offsets and noise from recordings.")
@click.argument("config", type=existing_file)
@click.argument("logs", nargs=-1, required=True, type=log_path)
@click.option("-o", "--out", required=True, type=click.Path(path_type=Path),
              help="Output directory: calibration.toml, calibration.json, plots/.")
@click.option("--calibration", type=existing_file,
              help="A calibration fragment to start from (its values are the priors).")
@click.option("--force", is_flag=True, help="Overwrite a non-empty output directory.")
@set_option
@window_option
@common
@guarded
def calibrate(config: Path, logs: tuple[Path, ...], out: Path, calibration: Path | None,
              force: bool, overrides: tuple[str, ...], quiet: bool, debug: bool) -> None:
    """Fit each IMU's mount and time offset, each joint's compliance and the sensors' noise
    from recordings whose postures change the gravity torque; overlay the result with
    `--calibration OUT/calibration.toml` on run, compare and sweep."""
    from deflect_cli import report
    from deflect_cli.config import load_config
    from deflect_cli.pipeline.calibrate import calibrate_logs
    from deflect_cli.report.calibration import write_calibration

    cfg = load_config(config, list(overrides), calibration=calibration)
    with report.output_dir(out, force) as out_dir:
        res = calibrate_logs(cfg, [str(p) for p in logs])
        write_calibration(res, out_dir, plots=cfg.report.plots, fmt=cfg.report.plot_format)
    if quiet:
        return
    r = res.result
    for name, q in r.mount.items():
        se = [float(x) for x in r.mount_se_deg[name] if x == x]  # NaN: an undetermined axis
        click.echo(f"imu.{name}.mount = [{', '.join(f'{v:.5f}' for v in q)}] "
                   f"(± {max(se, default=0.0):.2f}°), time_offset = "
                   f"{r.time_offset_s[name] * 1e3:.1f} ± {r.time_offset_se_s[name] * 1e3:.1f} ms")
    for j, c in r.compliance.items():
        if r.is_determined(f"robot.compliance.{j}"):
            click.echo(f"robot.compliance.{j} = {c:.4g} ± {r.compliance_se[j]:.2g} rad/N·m")
    for j, b in r.backlash.items():
        if r.is_determined(f"robot.backlash.{j}"):
            click.echo(f"robot.backlash.{j} = {math.degrees(b):.3f} ± "
                       f"{math.degrees(r.backlash_se[j]):.3f}°")
    frag = res.fragment()
    if "reference.kappa" in frag:  # the filter's widths for what the fit leaves
        noise = [math.degrees(v) for v in res.encoder_sd.values() if v == v]
        kv = frag.get("filter.kappa_system")
        click.echo(f"reference.kappa = {min(frag['reference.kappa']):.3g}–"
                   f"{max(frag['reference.kappa']):.3g} (the encoders' noise "
                   f"{min(noise, default=0.0):.4f}–{max(noise, default=0.0):.4f}°)"
                   + ("" if kv is None else f", filter.kappa_system = {kv:.3g}"))
    if "filter.prior_compliance" in frag:
        click.echo(f"filter.prior_compliance = {frag['filter.prior_compliance']:.4g} rad/N·m "
                   "(the largest compliance determined: the prior of the undetermined ones' "
                   "errors in the filter)")
    for name in r.mount:
        if f"imu.{name}.tilt_bias_deg" in frag:
            click.echo(f"imu.{name}.tilt_bias_deg = {frag[f'imu.{name}.tilt_bias_deg']:.3g}° "
                       f"(slow residual {r.tilt_slow_deg[name]:.3f}°)")
    for u in r.undetermined:
        click.echo(f"undetermined: {u.parameter}: {u.reason}", err=True)
    for key, s in r.statistics.items():
        unit = "°" if s.kind == "imu" else " mm"
        click.echo(f"{key}: residual RMS {s.before_rms:.2f}{unit} before, "
                   f"{s.after_rms:.2f}{unit} after")
    say(quiet, f"report: {out_dir} (overlay: --calibration {out_dir / 'calibration.toml'})")
