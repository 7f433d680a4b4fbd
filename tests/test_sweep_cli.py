"""``deflect sweep`` through the real CLI on two short simulated recordings: the winner printed,
one row per cell over the recordings, resuming a grid typed differently, another grid needing
--force, and a second sweep on a locked OUT refused."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
from click.testing import CliRunner

from deflect_cli.cli import main

from .conftest import ROOT

CONFIG = ROOT / "configs" / "arm4_imu_ee.toml"
FAST = ["--set", "filter.particles=64", "--workers", "1"]


def deflect(*args: str) -> tuple[int, str, str]:
    res = CliRunner().invoke(main, list(args), catch_exceptions=False)
    return res.exit_code, res.stdout, res.stderr


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> list[str]:
    folder = tmp_path_factory.mktemp("recs")
    out = []
    for seed in (1, 2):
        path = folder / f"arm4_{seed}.mcap"
        code, _, err = deflect("simulate", str(CONFIG), "-o", str(path), "--duration", "4",
                               "--seed", str(seed), "-q")
        assert code == 0, err
        out.append(str(path))
    return out


def test_sweep_winner_cells_resume_and_other_grids(logs: list[str], tmp_path: Path) -> None:
    out = tmp_path / "sweep"
    code, stdout, err = deflect("sweep", str(CONFIG), *logs, "-o", str(out), *FAST,
                                "--grid", "filter.kappa_system=100,1e4")
    assert code == 0, err
    rows = pd.read_csv(out / "sweep.csv")
    cells = pd.read_csv(out / "sweep_cells.csv")
    assert len(rows) == 4 and len(cells) == 2 and (cells["logs"] == 2).all()
    assert list(cells.columns[:3]) == ["filter.kappa_system", "objective", "logs"]
    means = rows.groupby("filter.kappa_system")["objective"].mean()
    for c in cells.itertuples():
        assert c.objective == pytest.approx(means[c[1]], rel=1e-12)
    assert cells["objective"].is_monotonic_increasing
    best = cells.iloc[0]
    kappa = float(best["filter.kappa_system"])
    assert (f"best: filter.kappa_system={kappa!r}: mean truth position error (mm) "
            f"{best['objective']:.4g} (mean over 2 recordings)") in stdout
    assert "4 rows in" in stdout and "2 cells × 2 recordings" in stdout
    assert (out / "plots" / "sweep_filter_kappa_system.png").stat().st_size > 10_000

    # the same grid typed otherwise: nothing recomputed, and it says so
    code, stdout, err = deflect("sweep", str(CONFIG), *logs, "-o", str(out), *FAST,
                                "--grid", "filter.kappa_system=100.0,10000.0")
    assert code == 0, err
    assert f"skipping 4 cells already in {out / 'sweep.csv'} (ok); 0 to compute" in err
    assert "[1/" not in err
    assert len(pd.read_csv(out / "sweep.csv")) == 4

    # a grid over another key: refused, then --force starts anew
    code, _, err = deflect("sweep", str(CONFIG), logs[0], "-o", str(out), *FAST,
                           "--grid", "reference.kappa=5.0,15.0")
    assert code == 2 and "--force" in err and "filter.kappa_system" in err
    assert err.count("\n") == 1
    code, _, err = deflect("sweep", str(CONFIG), logs[0], "-o", str(out), *FAST,
                           "--grid", "reference.kappa=5.0,15.0", "--force")
    assert code == 0, err
    rows = pd.read_csv(out / "sweep.csv")
    assert len(rows) == 2 and "filter.kappa_system" not in rows.columns
    assert not (out / "plots" / "sweep_filter_kappa_system.png").exists()
    assert (out / "plots" / "sweep_reference_kappa.png").exists()
    assert len(pd.read_csv(out / "sweep_cells.csv")) == 2


_HOLD_LOCK = """
import sys, time
from pathlib import Path
from deflect_cli.sweep_engine import lock_dir
out, ready, release = sys.argv[1:4]
with lock_dir(out):
    Path(ready).write_text("")
    while not Path(release).exists():
        time.sleep(0.05)
"""


def test_a_locked_out_is_refused_with_the_owner(logs: list[str], tmp_path: Path) -> None:
    out, ready, release = tmp_path / "sweep", tmp_path / "ready", tmp_path / "release"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    holder = subprocess.Popen([sys.executable, "-c", _HOLD_LOCK, str(out), str(ready),
                               str(release)], cwd=ROOT, env=env)
    try:
        deadline = time.monotonic() + 60
        while not ready.exists():
            assert time.monotonic() < deadline and holder.poll() is None
            time.sleep(0.05)
        code, _, err = deflect("sweep", str(CONFIG), logs[0], "-o", str(out), *FAST,
                               "--grid", "filter.kappa_system=100,1e4")
        assert code == 2 and err.count("\n") == 1
        assert f"{out / '.sweep.lock'} held by pid {holder.pid} on " in err
        assert not (out / "sweep.csv").exists()
    finally:
        release.write_text("")
        holder.wait(timeout=60)
    assert holder.returncode == 0
