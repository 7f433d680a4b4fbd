"""deflect_cli.report.files: files whole or absent with the umask's mode, what --force removes,
and no empty OUT after a failure; figures written whole."""

from __future__ import annotations

import os
import stat
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from deflect_cli.errors import UsageError
from deflect_cli.report import files, plots
from deflect_cli.report.files import (
    atomic_open,
    clear_outputs,
    output_dir,
    prepare_out,
    write_atomic,
)


@pytest.fixture
def umask() -> Iterator[None]:
    old = os.umask(0o022)
    try:
        yield
    finally:
        os.umask(old)


def mode(p: Path) -> int:
    return stat.S_IMODE(p.stat().st_mode)


@pytest.mark.parametrize("mask,want", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664),
                                       (0o027, 0o640)])
def test_files_get_the_umasks_mode(tmp_path: Path, umask: None, mask: int, want: int) -> None:
    os.umask(mask)
    assert files.umask() == mask
    write_atomic(tmp_path / "a.json", "{}")
    write_atomic(tmp_path / "b.bin", b"\x00\x01")
    assert mode(tmp_path / "a.json") == want and mode(tmp_path / "b.bin") == want
    assert (tmp_path / "b.bin").read_bytes() == b"\x00\x01"
    # the same mode as a plain open() would give
    (tmp_path / "plain").write_text("x")
    assert mode(tmp_path / "plain") == want
    # figures too
    fig = plots._new_figure(2.0)
    fig.subplots().plot([0, 1], [0, 1])
    png = plots._save(fig, tmp_path / "f.png")
    assert mode(png) == want
    # and the sweep engine's CSV (rewritten whole, then appended to)
    from deflect_cli.sweep_engine import _atomic_write

    _atomic_write(tmp_path / "sweep.csv", ["a"], [{"a": "1"}])
    assert mode(tmp_path / "sweep.csv") == want


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path: Path) -> None:
    path = tmp_path / "x.csv"
    write_atomic(path, "old\n")
    with pytest.raises(KeyboardInterrupt), atomic_open(path, "w") as fh:
        fh.write("new, half")
        raise KeyboardInterrupt
    assert path.read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.csv"]


def test_an_interrupted_figure_leaves_no_cut_off_file(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    from matplotlib.figure import Figure

    real = Figure.savefig

    def savefig_then_ctrl_c(self: Figure, fname: object, **kwargs: object) -> None:
        real(self, fname, **kwargs)  # the bytes are written, then Ctrl-C before the rename
        raise KeyboardInterrupt

    fig = plots._new_figure(2.0)
    fig.subplots().plot([0, 1], [0, 1])
    monkeypatch.setattr(Figure, "savefig", savefig_then_ctrl_c)
    with pytest.raises(KeyboardInterrupt):
        plots._save(fig, tmp_path / "joints.png")
    assert list(tmp_path.iterdir()) == []  # neither joints.png nor a temporary


def _previous_report(out: Path) -> None:
    for name in ("estimate.csv", "summary.json", "config.toml", "estimate.mcap", "metrics.csv",
                 "errors.csv", "plots/joints.png", "plots/ess.svg", "plots/position_error.pdf",
                 "estimates/filter.csv", "tum/grasp_point.tum", "plots/.joints.png.abc123"):
        (out / name).parent.mkdir(parents=True, exist_ok=True)
        (out / name).write_text("old")


def test_force_removes_what_deflect_wrote_and_nothing_else(tmp_path: Path) -> None:
    out = tmp_path / "out"
    _previous_report(out)
    (out / "notes.txt").write_text("mine")
    (out / "plots" / "my_figure.png").write_text("mine")
    (out / "tum" / "truth.txt").write_text("mine")
    with pytest.raises(UsageError, match="--force"):
        prepare_out(out, False)
    prepare_out(out, True)
    left = sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file())
    assert left == ["notes.txt", "plots/my_figure.png", "tum/truth.txt"]
    assert not (out / "estimates").exists()  # deflect's own folder, emptied: removed
    # clear_outputs says what it removed
    _previous_report(out)
    assert len(clear_outputs(out)) == 12


def test_output_dir_creates_nothing_until_written_and_cleans_up_on_failure(
        tmp_path: Path) -> None:
    out = tmp_path / "a" / "b" / "out"
    with pytest.raises(RuntimeError), output_dir(out, False) as p:
        assert p == out and not (tmp_path / "a").exists()
        raise RuntimeError("reading failed")
    assert not (tmp_path / "a").exists()
    # the writers created it, then failed: the empty directories go too
    with pytest.raises(SystemExit), output_dir(out, False) as p:
        files.begin(p)
        raise SystemExit(130)
    assert list(tmp_path.iterdir()) == []
    # something written: kept
    with output_dir(out, False) as p:
        files.begin(p)
        write_atomic(p / "estimate.csv", "x\n")
    assert (out / "estimate.csv").read_text() == "x\n"
    # checked before the work: non-empty without --force
    with pytest.raises(UsageError, match=r"-o .*out: directory is not empty"), \
            output_dir(out, False):
        pytest.fail("the block must not run")
    # an existing OUT is never removed, and a failing --force keeps the previous report
    with pytest.raises(RuntimeError), output_dir(out, True):
        raise RuntimeError("failed")
    assert (out / "estimate.csv").read_text() == "x\n"
    (tmp_path / "f").write_text("")
    with pytest.raises(UsageError, match="not a directory"), output_dir(tmp_path / "f", True):
        pass


def test_writers_replace_an_earlier_report(tmp_path: Path) -> None:
    # a run without plots over a run with plots: no stale plot stays (report.plots = false)
    from types import SimpleNamespace

    from deflect_cli import report

    out = tmp_path / "out"
    _previous_report(out)
    (out / "notes.txt").write_text("mine")
    columns = {"stamp_ns": np.arange(3, dtype=np.int64), "t": np.array([0.0, 1.0, 2.0])}
    cfg = SimpleNamespace(report=SimpleNamespace(frames=(), plots=False, mcap=False),
                          to_toml=lambda: "", source=None)
    result = SimpleNamespace(config=cfg, columns=columns, summary={"ticks": 3})
    written = report.write_run(result, out)  # type: ignore[arg-type]
    assert sorted(p.name for p in written) == ["config.toml", "estimate.csv", "summary.json"]
    left = sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file())
    assert left == ["config.toml", "estimate.csv", "notes.txt", "summary.json"]


def test_readme_picture_is_small_and_a_real_compare_plot() -> None:
    import matplotlib.image as mpimg

    from .conftest import ROOT

    path = ROOT / "docs" / "compare_position_error.png"
    assert path.stat().st_size < 150_000
    img = mpimg.imread(path)
    assert img.shape[:2] == (round(4.5 * plots.DPI), round(plots.FIG_WIDTH * plots.DPI))
    assert "docs/compare_position_error.png" in (ROOT / "README.md").read_text()


def test_a_failed_run_leaves_no_empty_out(tmp_path: Path) -> None:
    from click.testing import CliRunner

    from deflect_cli.cli import main

    from .conftest import ROOT

    out = tmp_path / "new" / "out"
    res = CliRunner().invoke(main, ["run", str(ROOT / "configs" / "arm4_imu_ee.toml"),
                                    str(ROOT / "sample_logs" / "arm4.mcap"), "-o", str(out),
                                    "--set", "imu.link2.topic=/nope"])
    assert res.exit_code == 2 and "/nope" in res.stderr
    assert not (tmp_path / "new").exists()


@pytest.mark.parametrize("fmt", ["%.12g", "%.6g", "%.17g"])
def test_csv_text_equals_pandas_to_csv(fmt: str) -> None:
    """The row formatter against pandas' own writer, on values whose text is easy to get wrong
    (signed zero, subnormals, huge and tiny magnitudes, integers near 2**63), and tables it
    hands to pandas (NaN, inf, a name that needs quoting, an object column)."""
    rng = np.random.default_rng(0)
    T = 500
    df = pd.DataFrame({
        "stamp_ns": rng.integers(-2**62, 2**63 - 1, size=T, dtype=np.int64),
        "t": np.arange(T) * 0.02,
        "wide": rng.normal(size=T) * 10.0 ** rng.integers(-320, 300, size=T),
        "unit": rng.normal(size=T),
    })
    df.loc[:4, "unit"] = [-0.0, 0.0, 5e-324, 1e22, 123456789012345.0]
    assert files.csv_text(df, fmt) == df.to_csv(index=False, float_format=fmt)
    assert files.csv_text(df.iloc[:0], fmt) == df.iloc[:0].to_csv(index=False, float_format=fmt)
    for odd in (df.assign(unit=np.where(np.arange(T) % 7 == 0, np.nan, df["unit"])),
                df.assign(unit=np.inf), df.rename(columns={"unit": "a,b"}),
                df.assign(name="x"), df.assign(f32=np.float32(0.1))):
        assert files.csv_text(odd, fmt) == odd.to_csv(index=False, float_format=fmt)
