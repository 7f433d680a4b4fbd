"""The commands when the environment fails them (the reliability issue): half-written
recordings, reports interrupted while written, unwritable or full output directories, memory.

Each failure must leave nothing half-written behind and say what happened in one line: the path
and the cause, with exit status 1 (2 for a config value), 130 for Ctrl-C."""

from __future__ import annotations

import errno
import hashlib
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner

from deflect_cli.cli import main
from deflect_cli.io.reader import StreamRequest, read_streams

from .conftest import ROOT

CONFIG = ROOT / "configs" / "arm4_imu_ee.toml"
FAST = ("--set", "filter.particles=64")


def deflect(*args: str) -> tuple[int, str, str]:
    res = CliRunner().invoke(main, list(args), catch_exceptions=False)
    return res.exit_code, res.stdout, res.stderr


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "internal error" not in lines[0] and "--debug" not in lines[0], err
    return lines[0]


def _everything(folder: Path) -> list[str]:
    """Every entry under ``folder``, hidden ones included."""
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


def _sha(path: Path) -> str:
    h = hashlib.sha256()
    for f in sorted([path] if path.is_file() else path.rglob("*")):
        if f.is_file():
            h.update(f.read_bytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("rec") / "arm4.mcap"
    code, _, err = deflect("simulate", str(CONFIG), "-o", str(path), "--duration", "4",
                           "--seed", "2", "-q")
    assert code == 0, err
    return path


# ---------------------------------------------------------------- 6: half-written recordings


def _interrupt_after(monkeypatch: pytest.MonkeyPatch, n: int, exc: BaseException) -> None:
    """Make the writer fail after ``n`` messages (as Ctrl-C or a crash would)."""
    from deflect_cli.io import writer

    real = writer._iter_serialised

    def failing(*args: Any, **kwargs: Any) -> Iterator[Any]:
        for k, item in enumerate(real(*args, **kwargs)):
            if k == n:
                raise exc
            yield item

    monkeypatch.setattr(writer, "_iter_serialised", failing)


@pytest.mark.parametrize("name,storage", [("sim.bag", None), ("sim.mcap", None),
                                          ("sim_dir", "mcap"), ("sim_db", "sqlite3")])
def test_interrupted_simulate_leaves_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                             name: str, storage: str | None) -> None:
    _interrupt_after(monkeypatch, 300, KeyboardInterrupt())
    out = tmp_path / "out"
    out.mkdir()
    args = ["simulate", str(CONFIG), "-o", str(out / name), "--duration", "2", "-q"]
    if storage:
        args += ["--storage", storage]
    code, _, err = deflect(*args)
    assert code == 130
    assert "nothing written" in _one_line(err)
    assert _everything(out) == []  # no partial recording, no .truth.json, no staging dir


def test_failed_simulate_leaves_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _interrupt_after(monkeypatch, 300, ValueError("a bug in a message factory"))
    with pytest.raises(ValueError):
        deflect("simulate", str(CONFIG), "-o", str(tmp_path / "sim.bag"), "--duration", "2",
                "-q", "--debug")
    assert _everything(tmp_path) == []


def test_simulate_failing_on_the_truth_file_leaves_no_recording(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from deflect_cli.pipeline import simulate as sim

    def full(*args: Any, **kwargs: Any) -> str:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(sim.json, "dumps", full)
    out = tmp_path / "sim.mcap"
    code, _, err = deflect("simulate", str(CONFIG), "-o", str(out), "--duration", "2", "-q")
    assert code == 1
    line = _one_line(err)
    assert str(out) in line and "No space left on device" in line
    assert _everything(tmp_path) == []  # the recording without its truth is not left either


def test_interrupted_simulate_with_force_keeps_the_old_recording(
        tmp_path: Path, recording: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "sim_dir"
    code, _, err = deflect("simulate", str(CONFIG), "-o", str(out), "--duration", "2", "-q")
    assert code == 0, err
    before = _sha(out), (tmp_path / "sim_dir.truth.json").read_text()
    _interrupt_after(monkeypatch, 300, KeyboardInterrupt())
    code, _, err = deflect("simulate", str(CONFIG), "-o", str(out), "--duration", "3", "-q",
                           "--force", "--seed", "9")
    assert code == 130 and "unchanged" in _one_line(err)
    assert (_sha(out), (tmp_path / "sim_dir.truth.json").read_text()) == before
    assert _everything(tmp_path) == sorted(["sim_dir", "sim_dir.truth.json"]
                                           + [f"sim_dir/{p.name}" for p in out.iterdir()])
    res = read_streams(out, [StreamRequest("r", "/joint_states", "joint_states")])
    assert not res.warnings and res.counts["r"].dropped == {}


# ---------------------------------------------------------------- 11: interrupted reports


def test_run_interrupted_while_plotting_writes_nothing_and_says_so(
        tmp_path: Path, recording: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from deflect_cli.report import plots

    def interrupted(*args: Any, **kwargs: Any) -> list[Path]:
        raise KeyboardInterrupt

    monkeypatch.setattr(plots, "plot_run", interrupted)
    out = tmp_path / "run"
    code, _, err = deflect("run", str(CONFIG), str(recording), "-o", str(out), *FAST)
    assert code == 130
    line = _one_line(err)
    assert "while writing the report" in line and "nothing written" in line
    # the message is true: no estimate.csv next to a summary.json saying "interrupted": false
    assert _everything(out) == []


def test_compare_interrupted_while_plotting_writes_nothing_and_says_so(
        tmp_path: Path, recording: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from deflect_cli.report import plots

    def interrupted(*args: Any, **kwargs: Any) -> list[Path]:
        raise KeyboardInterrupt

    monkeypatch.setattr(plots, "plot_compare", interrupted)
    out = tmp_path / "cmp"
    code, _, err = deflect("compare", str(CONFIG), str(recording), "-o", str(out), *FAST)
    assert code == 130
    assert "nothing written" in _one_line(err)
    assert _everything(out) == []


def test_run_report_is_complete_when_not_interrupted(tmp_path: Path, recording: Path) -> None:
    out = tmp_path / "run"
    code, _, err = deflect("run", str(CONFIG), str(recording), "-o", str(out), *FAST)
    assert code == 0, err
    assert _everything(out) == ["config.toml", "estimate.csv", "estimate.mcap", "plots",
                                "plots/ess.png", "plots/frames.png", "plots/joints.png",
                                "summary.json"]


# ---------------------------------------------------------------- 12: the environment


def test_out_under_a_regular_file(tmp_path: Path, recording: Path) -> None:
    f = tmp_path / "file.txt"
    f.write_text("x")
    code, _, err = deflect("run", str(CONFIG), str(recording), "-o", str(f / "out"), *FAST)
    assert code == 1
    line = _one_line(err)
    assert str(f / "out") in line and "Not a directory" in line


def test_out_on_a_read_only_filesystem(recording: Path) -> None:
    target = Path("/sys/deflect_test_out")
    try:
        target.mkdir()
    except OSError:
        pass
    else:  # pragma: no cover - a writable /sys: nothing to test here
        target.rmdir()
        pytest.skip("/sys is writable here")
    code, _, err = deflect("run", str(CONFIG), str(recording), "-o", str(target / "run"), *FAST)
    assert code == 1
    assert str(target) in _one_line(err)


def test_unwritable_existing_out_fails_before_filtering(
        tmp_path: Path, recording: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # a directory the user cannot write to (root may write anywhere: refuse its temp files)
    from deflect_cli import pipeline

    out = tmp_path / "ro"
    out.mkdir()
    real_open = os.open

    def no_write(path: Any, flags: int, *args: Any, **kwargs: Any) -> int:
        if Path(os.fsdecode(path)).parent == out and flags & (os.O_CREAT | os.O_WRONLY):
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), os.fsdecode(path))
        return real_open(path, flags, *args, **kwargs)

    real_mkdir = os.mkdir

    def no_mkdir(path: Any, *args: Any, **kwargs: Any) -> None:
        if Path(os.fsdecode(path)).parent == out:
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), os.fsdecode(path))
        real_mkdir(path, *args, **kwargs)

    ran: list[bool] = []
    real_run = pipeline.run
    monkeypatch.setattr(pipeline, "run", lambda *a, **k: ran.append(True) or real_run(*a, **k))
    monkeypatch.setattr(os, "open", no_write)
    monkeypatch.setattr(os, "mkdir", no_mkdir)
    code, _, err = deflect("run", str(CONFIG), str(recording), "-o", str(out), *FAST)
    assert code == 1
    line = _one_line(err)
    assert str(out) in line and "Permission denied" in line
    assert not ran  # refused before minutes of filtering


def test_full_disk_while_writing_the_report(tmp_path: Path, recording: Path,
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    def full(fd: int) -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", full)
    out = tmp_path / "run"
    code, _, err = deflect("run", str(CONFIG), str(recording), "-o", str(out), *FAST)
    assert code == 1
    line = _one_line(err)
    assert str(out) in line and "No space left on device" in line
    assert _everything(out) == []


def test_memory_error_names_filter_particles(tmp_path: Path, recording: Path,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    from deflect_cli import pipeline

    def oom(*args: Any, **kwargs: Any) -> None:
        raise MemoryError

    monkeypatch.setattr(pipeline, "run", oom)
    code, _, err = deflect("run", str(CONFIG), str(recording), "-o", str(tmp_path / "r"), *FAST)
    assert code == 1
    assert "filter.particles = 64" in _one_line(err)


def test_particles_that_cannot_fit_are_refused_up_front(
        tmp_path: Path, recording: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from deflect_cli import pipeline, resources

    monkeypatch.setattr(resources, "available_bytes", lambda: 200 * 2**20)
    monkeypatch.setattr(pipeline, "run", lambda *a, **k: pytest.fail("ran the filter"))
    code, _, err = deflect("run", str(CONFIG), str(recording), "-o", str(tmp_path / "r"),
                           "--set", "filter.particles=1000000")
    assert code == 2
    line = _one_line(err)
    assert "filter.particles: 1000000 particles need about" in line and "200 MiB" in line
    assert not (tmp_path / "r").exists()


def _particle_arrays_bytes(obj: object, n: int, depth: int = 0) -> dict[int, int]:
    # every array of at least n/2 float64 reachable from obj (attributes, dicts, sequences)
    if isinstance(obj, np.ndarray):
        return {id(obj): obj.nbytes} if obj.nbytes >= 4 * n else {}
    if depth > 3:
        return {}
    items = (obj.values() if isinstance(obj, dict) else obj if isinstance(obj, list | tuple)
             else vars(obj).values() if hasattr(obj, "__dict__") else ())
    out: dict[int, int] = {}
    for v in items:
        out.update(_particle_arrays_bytes(v, n, depth + 1))
    return out


def test_particle_estimate_against_the_filter() -> None:
    import dataclasses

    from deflect_cli.config import load_config
    from deflect_cli.filter import ParticleFilter
    from deflect_cli.kinematics import RobotModel
    from deflect_cli.pipeline.run import build_terms, filter_settings
    from deflect_cli.resources import SAFETY, check_particles_fit, filter_bytes

    # the arrays a real filter holds (the sample config: 4 joints, 3 frames, 4 terms, with
    # compliance and play errors, at N = 8192: several blocks) fit in the estimate before its
    # safety factor, with the threads' scratch too; one thread holds one quantile buffer, not m
    cfg = load_config(CONFIG)
    robot = RobotModel(cfg.robot.urdf, cfg.robot.joints)
    built = build_terms(cfg, robot)
    n, m, frames, terms = 8192, len(cfg.robot.joints), 3, len(built)
    held = {}
    for threads in (1, 2):
        pf = ParticleFilter(robot, built, dataclasses.replace(filter_settings(cfg), particles=n,
                                                              threads=threads),
                            compliance_sd=np.full(m, 0.01), play_sd=np.full(m, 0.001))
        held[threads] = sum(_particle_arrays_bytes(pf, n).values())
        assert held[threads] > 8 * n * (3 * m + 7 * frames)  # the walk found state, FK, …
        assert held[threads] <= filter_bytes(n, m, frames, terms) / SAFETY
    assert held[2] - held[1] == 8 * n * 4 * (m - 1)
    assert check_particles_fit(n, m, frames, terms, available=2**30) == filter_bytes(
        n, m, frames, terms)
    from deflect_cli.errors import ConfigError

    with pytest.raises(ConfigError, match=r"at most about \d+ fit"):
        check_particles_fit(10**7, m, frames, terms, available=2**30)


def test_force_without_plots_removes_the_earlier_plots(tmp_path: Path, recording: Path) -> None:
    # the new report replaces the old one whole: no plot of the earlier run is left behind
    out = tmp_path / "run"
    code, _, err = deflect("run", str(CONFIG), str(recording), "-o", str(out), *FAST)
    assert code == 0 and (out / "plots" / "joints.png").is_file(), err
    (out / "notes.txt").write_text("mine")  # a user's file stays
    code, _, err = deflect("run", str(CONFIG), str(recording), "-o", str(out), "--force",
                           *FAST, "--set", "report.plots=false")
    assert code == 0, err
    assert not (out / "plots").exists()
    assert (out / "notes.txt").read_text() == "mine"
    assert (out / "estimate.csv").is_file() and (out / "summary.json").is_file()
