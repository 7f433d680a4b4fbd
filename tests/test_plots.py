"""deflect_cli.report.plots: PNGs written with the right pixel size, display unwrapping, NaN safety,
sweep axis scales."""

from __future__ import annotations

import gc
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pandas as pd
import pytest

from deflect_cli.angles import wrap
from deflect_cli.report import plots
from deflect_cli.report.plots import (
    DPI,
    plot_compare,
    plot_run,
    plot_sweep,
    sweep_key_filename,
    unwrap_for_display,
)

JOINTS = ["yaw", "shoulder", "elbow"]
FRAMES = ["tool0", "wrist"]
T = 200


def _yaw_crossing(n: int = T) -> np.ndarray:
    """A yaw trajectory going from 150° to 210°, wrapped: crosses ±π once, then back."""
    true = np.radians(150.0) + np.radians(60.0) * np.sin(np.linspace(0.0, np.pi, n))
    return wrap(true)


def _estimate(n: int = T, nan: bool = True) -> pd.DataFrame:
    rng = np.random.default_rng(0)
    t = np.linspace(0.0, 10.0, n)
    data: dict[str, np.ndarray] = {"stamp_ns": (1_700_000_000_000_000_000 + t * 1e9).astype(
        np.int64), "t": t}
    means = {
        "yaw": _yaw_crossing(n),
        "shoulder": -0.5 + 0.2 * np.sin(t),
        "elbow": 1.0 + 0.1 * np.cos(2 * t),
    }
    for j, mean in means.items():
        half = 0.02 + 0.01 * rng.random(n)
        data[j] = mean
        data[f"{j}_lo"] = mean - half  # mean ± quantile: may leave [-π, π)
        data[f"{j}_hi"] = mean + half
        data[f"{j}_ref"] = wrap(mean + 0.03)
    for k, f in enumerate(FRAMES):
        data[f"{f}_x"] = 0.4 + 0.001 * k + 0.002 * np.sin(t)
        data[f"{f}_y"] = -0.1 + 0.001 * np.cos(t)
        data[f"{f}_z"] = 0.8 - 0.003 * t / 10
    data["ess"] = 500 + 400 * np.cos(t)
    data["log_evidence_step"] = -3.0 + rng.normal(size=n)
    df = pd.DataFrame(data)
    if nan:
        df.loc[20:25, ["yaw", "yaw_lo", "yaw_hi"]] = np.nan
        df.loc[40:45, "tool0_x"] = np.nan
        df.loc[0, "ess"] = np.nan
        df.loc[3, "log_evidence_step"] = np.nan
        df.loc[60, "elbow_ref"] = np.nan
    return df


def _pixels(path: Path) -> tuple[int, int]:
    """(width, height) of a PNG, decoded."""
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[2] in (3, 4)
    assert np.ptp(img[..., :3]) > 0  # not a blank image
    return img.shape[1], img.shape[0]


def _expected(width_in: float, height_in: float) -> tuple[int, int]:
    return round(width_in * DPI), round(height_in * DPI)


def _assert_size(path: Path, width_in: float, height_in: float) -> None:
    w, h = _pixels(path)
    ew, eh = _expected(width_in, height_in)
    assert abs(w - ew) <= 1 and abs(h - eh) <= 1, (path.name, (w, h), (ew, eh))


# ------------------------------------------------------------------------------------------
# unwrap_for_display
# ------------------------------------------------------------------------------------------


def test_unwrap_continuous_across_pi_and_preserves_band_and_ref() -> None:
    mean = _yaw_crossing()
    assert np.abs(np.diff(mean)).max() > 6.0  # the raw series does jump
    half = np.linspace(0.01, 0.2, T)
    lo, hi = mean - half, mean + half
    ref = wrap(mean + np.linspace(-0.5, 0.5, T))
    mu, lou, hiu, refu = unwrap_for_display(mean, lo, hi, ref)
    for curve in (mu, lou, hiu, refu):
        assert np.abs(np.diff(curve)).max() < 1.0
    assert np.all(lou <= mu) and np.all(mu <= hiu)
    np.testing.assert_allclose(hiu - lou, hi - lo)
    # Same angles, modulo 2π.
    np.testing.assert_allclose(wrap(mu - mean), 0.0, atol=1e-12)
    np.testing.assert_allclose(wrap((refu - mu) - (ref - mean)), 0.0, atol=1e-12)
    # ref drawn within ±π of the estimate.
    assert np.all(np.abs(refu - mu) <= np.pi)
    # The unwrapped yaw goes past 180°.
    assert np.degrees(np.nanmax(mu)) > 200.0


def test_unwrap_with_nan_gap_stays_continuous() -> None:
    mean = _yaw_crossing()
    ref = wrap(mean - 0.05)
    lo, hi = mean - 0.1, mean + 0.1
    gap = slice(90, 110)  # around the ±π crossing
    mean = mean.copy()
    mean[gap] = np.nan
    lo[gap] = np.nan
    mu, lou, hiu, refu = unwrap_for_display(mean, lo, hi, ref)
    assert np.isnan(mu[gap]).all() and np.isnan(lou[gap]).all()
    ok = np.isfinite(mu)
    assert np.abs(np.diff(mu[ok])).max() < 1.0
    # ref falls back to its own unwrapping inside the gap, consistent with its neighbours.
    assert np.isfinite(refu).all()
    assert np.abs(np.diff(refu)).max() < 1.0
    np.testing.assert_allclose(wrap(refu - ref), 0.0, atol=1e-12)
    assert np.all(lou[ok] <= mu[ok]) and np.all(mu[ok] <= hiu[ok])


def test_unwrap_all_nan() -> None:
    nan = np.full(5, np.nan)
    out = unwrap_for_display(nan, nan, nan, nan)
    assert all(np.isnan(a).all() and a.shape == (5,) for a in out)


# ------------------------------------------------------------------------------------------
# plot_run
# ------------------------------------------------------------------------------------------


def test_plot_run_writes_sized_pngs(tmp_path: Path) -> None:
    out = tmp_path / "run" / "plots"  # created by the function
    paths = plot_run(_estimate(), JOINTS, FRAMES, out)
    assert [p.name for p in paths] == ["joints.png", "frames.png", "ess.png"]
    assert all(p.parent == out and p.is_file() for p in paths)
    w = plots.FIG_WIDTH
    _assert_size(paths[0], w, 2.2 * len(JOINTS) + plots.MARGIN_HEIGHT)
    _assert_size(paths[1], w, 2.2 * len(FRAMES) + plots.MARGIN_HEIGHT)
    _assert_size(paths[2], w, 2.2 * 2 + plots.MARGIN_HEIGHT)


def test_plot_run_joint_axes_show_unwrapped_degrees(tmp_path: Path) -> None:
    fig = plots._plot_joints(_estimate(), _estimate()["t"].to_numpy(), JOINTS)
    yaw_ax = fig.axes[0]
    assert yaw_ax.get_ylabel() == "angle (deg)"
    lines = {ln.get_label(): ln for ln in yaw_ax.get_lines()}
    mean = np.asarray(lines["θeff (estimate)"].get_ydata(), dtype=float)
    ref = np.asarray(lines["θref (encoder)"].get_ydata(), dtype=float)
    ok = np.isfinite(mean)
    assert np.abs(np.diff(mean[ok])).max() < 20.0  # degrees; no ±360° jumps
    assert np.abs(np.diff(ref)).max() < 20.0
    assert np.nanmax(mean) > 200.0
    assert len(yaw_ax.collections) == 1  # the 95% band
    assert fig.axes[-1].get_xlabel() == "time (s)"


def test_plot_run_all_nan_and_missing_columns(tmp_path: Path) -> None:
    df = _estimate(n=30, nan=False)
    for c in df.columns:
        if c not in ("stamp_ns", "t"):
            df[c] = np.nan
    df = df.drop(columns=["elbow_lo", "wrist_z", "log_evidence_step"])
    paths = plot_run(df, JOINTS, FRAMES, tmp_path)
    assert len(paths) == 3 and all(p.is_file() for p in paths)
    # No frames: no frames.png.
    paths = plot_run(_estimate(n=10), JOINTS[:1], [], tmp_path / "noframes")
    assert [p.name for p in paths] == ["joints.png", "ess.png"]
    _assert_size(paths[0], plots.FIG_WIDTH, 2.2 + plots.MARGIN_HEIGHT)


def test_figures_are_released(tmp_path: Path) -> None:
    import matplotlib.pyplot as plt

    before = len(plt.get_fignums())
    df = _estimate(n=20)
    plot_run(df, JOINTS, FRAMES, tmp_path)
    gc.collect()
    from matplotlib.figure import Figure

    live_before = sum(isinstance(o, Figure) for o in gc.get_objects())
    plot_run(df, JOINTS, FRAMES, tmp_path)
    gc.collect()
    live_after = sum(isinstance(o, Figure) for o in gc.get_objects())
    assert live_after <= live_before
    assert len(plt.get_fignums()) == before  # pyplot's registry untouched


# ------------------------------------------------------------------------------------------
# plot_compare
# ------------------------------------------------------------------------------------------


def _compare_inputs() -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, np.ndarray],
                               np.ndarray]:
    rng = np.random.default_rng(1)
    t = np.linspace(0.0, 10.0, T)
    truth = np.column_stack([_yaw_crossing(), -0.5 + 0.2 * np.sin(t), 1.0 + 0.1 * np.cos(t)])
    errors, estimates = {}, {}
    for k, name in enumerate(["pf", "encoders", "imu-only"]):
        est = wrap(truth + 0.02 * (k + 1) * rng.normal(size=truth.shape))
        e = 2.0 * (k + 1) + rng.random(T)
        e[:10] = np.nan  # no truth yet
        estimates[name] = est
        errors[name] = e
    estimates["pf"][50:55, 0] = np.nan
    truth[70:72, 1] = np.nan
    return t, errors, estimates, truth


def test_plot_compare(tmp_path: Path) -> None:
    t, errors, estimates, truth = _compare_inputs()
    paths = plot_compare(t, errors, estimates, JOINTS, truth, tmp_path / "cmp")
    assert [p.name for p in paths] == ["position_error.png", "joints_compare.png"]
    _assert_size(paths[0], plots.FIG_WIDTH, 4.5)
    _assert_size(paths[1], plots.FIG_WIDTH, 2.2 * len(JOINTS) + plots.MARGIN_HEIGHT)
    # Without truth, and with an all-NaN error series.
    errors["encoders"] = np.full(T, np.nan)
    paths = plot_compare(t, errors, estimates, JOINTS, None, tmp_path / "cmp2", frame="tool0")
    assert all(p.is_file() for p in paths)


def test_plot_compare_curves_are_unwrapped(tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                           ) -> None:
    t, errors, estimates, truth = _compare_inputs()
    saved = []
    real_save = plots._save

    def spy(fig, path):  # type: ignore[no-untyped-def]
        saved.append([[np.asarray(ln.get_ydata(), dtype=float) for ln in ax.get_lines()]
                      for ax in fig.axes])
        saved.append([ax.get_ylim() for ax in fig.axes])
        return real_save(fig, path)

    monkeypatch.setattr(plots, "_save", spy)
    plot_compare(t, errors, estimates, JOINTS, truth, tmp_path)
    err_lines, err_ylim, joint_lines, _ = saved
    assert len(err_lines[0]) == 3 and err_ylim[0][0] > 0.0  # a log axis
    yaw_lines = joint_lines[0]
    assert len(yaw_lines) == 4  # truth + 3 methods
    for y in yaw_lines:
        ok = np.isfinite(y)
        assert np.abs(np.diff(y[ok])).max() < 20.0
    # Methods are on the same turn as the truth (errors are a few degrees, not 360).
    for y in yaw_lines[1:]:
        assert np.nanmax(np.abs(y - yaw_lines[0])) < 20.0


# ------------------------------------------------------------------------------------------
# plot_sweep
# ------------------------------------------------------------------------------------------


def _sweep_table() -> pd.DataFrame:
    rows = []
    for n in [64, 256, 1024, 4096, 16384]:
        for kernel in ["gaussian", "von_mises"]:
            for sigma in [0.01, 0.02, 0.05]:
                for rec in range(2):
                    rows.append({"n_particles": n, "model.kernel": kernel, "noise.sigma": sigma,
                                 "recording": f"r{rec}",
                                 "objective": 10.0 / np.log2(n) + sigma * 100 + rec,
                                 "ess_min": 1.0})
    df = pd.DataFrame(rows)
    df.loc[3, "objective"] = np.nan
    df.loc[5, "noise.sigma"] = np.nan
    return df


def test_plot_sweep(tmp_path: Path) -> None:
    keys = ["n_particles", "model.kernel", "noise.sigma"]
    label = "end-effector error p50 (mm)"
    paths = plot_sweep(_sweep_table(), keys, label, tmp_path / "sw")
    assert [p.name for p in paths] == [
        "sweep_n_particles.png", "sweep_model_kernel.png", "sweep_noise_sigma.png"]
    for p in paths:
        _assert_size(p, plots.FIG_WIDTH, 4.5)


def test_sweep_axes_scales_and_labels() -> None:
    df = _sweep_table()
    label = "−log evidence"
    fig = plots._sweep_figure(df, "n_particles", label)
    ax = fig.axes[0]
    assert ax.get_xscale() == "log"
    assert ax.get_ylabel() == label and ax.get_xlabel() == "n_particles"
    # Mean line: one point per value, NaN objective skipped.
    mean_line = ax.get_lines()[0]
    np.testing.assert_array_equal(mean_line.get_xdata(), [64, 256, 1024, 4096, 16384])
    expected = df.groupby("n_particles")["objective"].mean().to_numpy()
    np.testing.assert_allclose(mean_line.get_ydata(), expected)
    # Scatter: every row with a finite objective.
    assert len(ax.collections[0].get_offsets()) == df["objective"].notna().sum()

    # Less than two decades: linear.
    assert plots._sweep_figure(df, "noise.sigma", label).axes[0].get_xscale() == "linear"
    # Strings: categorical ticks.
    ax = plots._sweep_figure(df, "model.kernel", label).axes[0]
    assert ax.get_xscale() == "linear"
    assert [tk.get_text() for tk in ax.get_xticklabels()] == ["gaussian", "von_mises"]
    # Negative numbers spanning decades: linear.
    neg = pd.DataFrame({"k": [-1000.0, -1.0, 5.0], "objective": [1.0, 2.0, 3.0]})
    assert plots._sweep_figure(neg, "k", label).axes[0].get_xscale() == "linear"


def test_sweep_nan_and_mixed_values(tmp_path: Path) -> None:
    df = pd.DataFrame({
        "a": [1.0, np.nan, 3.0, 4.0],
        "b": ["x", None, "y", "x"],
        "c": [np.nan] * 4,
        "d": [True, False, True, False],
        "objective": [np.nan, 1.0, 2.0, np.nan],
    })
    paths = plot_sweep(df, ["a", "b", "c", "d"], "objective (a.u.)", tmp_path)
    assert all(p.is_file() for p in paths)
    with pytest.raises(ValueError, match="objective"):
        plot_sweep(df.drop(columns="objective"), ["a"], "x", tmp_path)


def test_sweep_key_filename() -> None:
    assert sweep_key_filename("filter.n_particles") == "sweep_filter_n_particles.png"
    assert sweep_key_filename("a/b c") == "sweep_a_b_c.png"


# ------------------------------------------------------------------------------------------
# Truth, missing data, θref's own wrap, comparisons people read, formats
# ------------------------------------------------------------------------------------------


def _lines(ax) -> dict[str, np.ndarray]:  # type: ignore[no-untyped-def]
    return {ln.get_label(): np.asarray(ln.get_ydata(), dtype=float) for ln in ax.get_lines()}


def test_run_plots_draw_the_truth_when_given(tmp_path: Path) -> None:
    est = _estimate(nan=False)
    truth = np.column_stack([wrap(est[j].to_numpy() + 0.05) for j in JOINTS])
    fig = plots._plot_joints(est, est["t"].to_numpy(), JOINTS, truth)
    for ax in fig.axes[: len(JOINTS)]:
        lines = _lines(ax)
        # on the estimate's turn: 0.05 rad (2.9°) above it, the yaw past 180° included
        np.testing.assert_allclose(lines["ground truth"] - lines["θeff (estimate)"],
                                   np.degrees(0.05), atol=1e-9)
    assert "ground truth" not in _lines(plots._plot_joints(est, est["t"].to_numpy(),
                                                           JOINTS).axes[0])
    tp = {"tool0": np.column_stack([est[f"tool0_{c}"] + 0.001 for c in "xyz"])}
    fig = plots._plot_frames(est, est["t"].to_numpy(), FRAMES, tp)
    x = _lines(fig.axes[0])
    np.testing.assert_allclose(x["ground truth"] - x["estimate (FK at θeff)"], 1.0, atol=1e-9)
    assert "ground truth" not in _lines(fig.axes[3])  # wrist has no truth
    paths = plot_run(est, JOINTS, FRAMES, tmp_path, truth_joints=truth, truth_position=tp)
    assert [p.name for p in paths] == ["joints.png", "frames.png", "ess.png"]


def test_missing_spans() -> None:
    t = np.arange(10) * 0.1
    miss = np.zeros(10, dtype=bool)
    miss[[0, 1, 5, 9]] = True
    np.testing.assert_allclose(plots.missing_spans(t, miss),
                               [(-0.05, 0.2), (0.45, 0.1), (0.85, 0.1)])
    assert plots.missing_spans(t, np.zeros(10, dtype=bool)) == []


def test_joints_png_shades_the_ticks_each_sensor_had_no_data(tmp_path: Path) -> None:
    est = _estimate(nan=False)
    t = est["t"].to_numpy()
    est["loglik_reference"] = -1.0
    est["loglik_ee"] = -2.0
    est.loc[40:59, "loglik_ee"] = 0.0  # the marker hidden for 20 ticks
    est.loc[120, "loglik_ee"] = 0.0
    fig = plots._plot_joints(est, t, JOINTS)
    panel = fig.axes[-1]
    assert [tk.get_text() for tk in panel.get_yticklabels()] == ["reference", "ee (10%)"]
    ref_bars, ee_bars = panel.collections
    assert len(ref_bars.get_paths()) == 0
    extents = sorted((round(p.get_extents().x0, 9), round(p.get_extents().x1, 9))
                     for p in ee_bars.get_paths())
    dt = t[1] - t[0]
    np.testing.assert_allclose(extents, [(t[40] - dt / 2, t[59] + dt / 2),
                                         (t[120] - dt / 2, t[120] + dt / 2)], atol=1e-9)
    # its height: one joint row each, plus the panel
    (path,) = plot_run(est, JOINTS, [], tmp_path)[:1]
    _assert_size(path, plots.FIG_WIDTH, plots._stack_height(len(JOINTS))
                 + 2 * plots.SENSOR_ROW_HEIGHT + plots.SENSOR_MARGIN_HEIGHT)


def test_reference_is_drawn_on_its_own_wrap() -> None:
    # the estimate of a joint turns twice (a weakly seen wrist) while its encoder reads 0:
    # θref is one flat line, not 0°, -360°, -720° as it follows the estimate
    n = 400
    mean = wrap(np.linspace(0.0, -4.2 * np.pi, n))
    ref = np.zeros(n)
    _, _, _, ref_u = unwrap_for_display(mean, mean - 0.1, mean + 0.1, ref)
    assert np.ptp(ref_u) == 0.0
    assert ref_u[0] % _TWO_PI_ == 0.0
    est = pd.DataFrame({"t": np.arange(n) * 0.01, "j": mean, "j_lo": mean - 0.1,
                        "j_hi": mean + 0.1, "j_ref": ref})
    line = _lines(plots._plot_joints(est, est["t"].to_numpy(), ["j"]).axes[0])
    assert np.ptp(line["θref (encoder)"]) == 0.0


_TWO_PI_ = 2 * np.pi


def _failing_method_inputs() -> tuple[np.ndarray, dict[str, np.ndarray]]:
    rng = np.random.default_rng(3)
    t = np.linspace(0.0, 40.0, 2000)
    errors = {
        "naive_fk": 60.0 + 10 * rng.random(t.size),
        "direct_fusion_xyz": np.where((t > 20) & (t < 25), 460.0, 1.5) + rng.random(t.size),
        "filter": 2.5 + rng.random(t.size),
        "paper_preset": 18.0 + 15 * rng.random(t.size),
    }
    errors["filter"][:5] = np.nan
    return t, errors


def test_position_error_scale_legend_and_draw_order() -> None:
    t, errors = _failing_method_inputs()
    fig = plots._position_error_figure(t, errors, "grasp_point", "filter")
    ax = fig.axes[0]
    assert ax.get_yscale() == "log"
    lines = ax.get_lines()
    # the filter is drawn last and on top, thicker
    assert lines[-1].get_label().startswith("filter:")
    assert lines[-1].get_zorder() > max(ln.get_zorder() for ln in lines[:-1])
    assert lines[-1].get_linewidth() > max(ln.get_linewidth() for ln in lines[:-1])
    # the legend: the statistics the console prints (metrics' mean and p95), same rounding
    legend = fig.legends[0]
    labels = [tx.get_text() for tx in legend.get_texts()]
    for name, e in errors.items():
        f = e[np.isfinite(e)]
        assert f"{name}: mean {f.mean():.2f}, p95 {np.percentile(f, 95):.2f} mm" in labels
    # the 2.5 mm filter is readable next to the 460 mm failure: well above the bottom
    lo, hi = (np.log10(v) for v in ax.get_ylim())
    frac = (np.log10(np.nanmedian(errors["filter"])) - lo) / (hi - lo)
    assert frac > 0.1  # on the linear axis from 0 it was 0.6%
    # legend outside the axes
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()  # type: ignore[attr-defined]
    box = legend.get_window_extent(renderer)
    assert box.x0 >= ax.get_window_extent(renderer).x1


def test_joints_compare_legend_hides_no_title_and_filter_on_top() -> None:
    t, errors = _failing_method_inputs()
    truth = np.column_stack([np.sin(t / 5), np.cos(t / 5), 0.1 * t / 40])
    estimates = {name: truth + 0.01 * k for k, name in enumerate(errors)}
    fig = plots._joints_compare_figure(t, estimates, JOINTS, truth, "filter")
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()  # type: ignore[attr-defined]
    (legend,) = fig.legends
    box = legend.get_window_extent(renderer)
    for ax in fig.axes:
        assert not box.overlaps(ax.get_window_extent(renderer))
        assert not box.overlaps(ax.title.get_window_extent(renderer))
        labels = [ln.get_label() for ln in ax.get_lines()]
        assert labels[-1] == "filter" and labels[0] == "ground truth"
        z = {ln.get_label(): ln.get_zorder() for ln in ax.get_lines()}
        assert z["filter"] > max(v for k, v in z.items() if k not in ("filter", "ground truth"))


@pytest.mark.parametrize("fmt,magic", [("png", b"\x89PNG"), ("pdf", b"%PDF"),
                                       ("svg", b"<?xml")])
def test_plot_format(tmp_path: Path, fmt: str, magic: bytes) -> None:
    paths = plot_run(_estimate(n=20), JOINTS, FRAMES, tmp_path / "run", fmt=fmt)
    t, errors, estimates, truth = _compare_inputs()
    paths += plot_compare(t, errors, estimates, JOINTS, truth, tmp_path / "cmp", fmt=fmt)
    paths += plot_sweep(_sweep_table(), ["n_particles"], "x", tmp_path / "sw", fmt=fmt)
    assert [p.suffix for p in paths] == [f".{fmt}"] * 6
    for p in paths:
        assert p.read_bytes().startswith(magic)
    if fmt != "svg":  # the same figure gives the same bytes (no dates; SVG ids are random)
        again = plot_run(_estimate(n=20), JOINTS, FRAMES, tmp_path / "again", fmt=fmt)
        assert [p.read_bytes() for p in again] == [p.read_bytes() for p in paths[:3]]
    with pytest.raises(ValueError, match="report.plot_format: 'jpg'"):
        plot_run(_estimate(n=20), JOINTS, FRAMES, tmp_path, fmt="jpg")


def test_sweep_axis_is_log_for_log_spaced_values() -> None:
    label = "objective"
    for values, scale in (([100.0, 1000.0, 1e4], "log"), ([64, 2048], "log"),
                          ([10.0, 20.0, 30.0, 40.0], "linear"), ([1.0, 5.0], "linear"),
                          ([5.0, 15.0, 50.0], "log"), ([10.0, 55.0, 100.0], "linear")):
        df = pd.DataFrame({"k": values, "objective": np.arange(len(values), dtype=float)})
        assert plots._sweep_figure(df, "k", label).axes[0].get_xscale() == scale, values
