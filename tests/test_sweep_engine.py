"""Tests of deflect_cli.sweep_engine: grid parsing, cell generation, and run_sweep end to end.

No mocks: the evaluate functions are real module-level functions of this module, run in this
process (``workers=1``), in spawned worker processes (``workers=2``) and on a real local Dask
cluster on loopback (``processes=True``: real worker processes, about 2 s to start). They are
pickled by reference and imported by the workers as ``tests.test_sweep_engine`` (``tests/`` is
a package; pytest puts the rootdir on ``sys.path``) or, without ``tests/__init__.py``, as
``test_sweep_engine`` (pytest puts ``tests/`` there); spawned children, Dask's nanny-spawned
workers included, inherit the parent's ``sys.path`` either way. Calls are recorded by marker
files in a directory passed through :func:`functools.partial`, so the tests see what the
workers computed.
"""

from __future__ import annotations

import csv
import functools
import hashlib
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from deflect_cli.errors import UsageError
from deflect_cli.sweep_engine import (
    LOCK_NAME,
    Cell,
    _toml_repr,
    cell_table,
    completed_keys,
    grid_cells,
    lock_dir,
    parse_grid,
    random_cells,
    run_sweep,
)

ROOT = Path(__file__).resolve().parents[1]

LOGS = ["logs/a.mcap", "logs/b.bag"]
GRID: list[tuple[str, list[object]]] = [
    ("filter.particles", [32, 64, 128]),
    ("filter.kappa_system", [2.0, 5.0, 8.0]),
]


# --------------------------------------------------------------------------------------------
# Evaluate functions (module level: picklable by reference)
# --------------------------------------------------------------------------------------------


def quadratic(cell: Cell) -> dict[str, object]:
    """Deterministic metrics of the params: a bowl with its minimum at (64, 5.0) on log a."""
    p = dict(cell.params)
    particles = int(p["filter.particles"])  # type: ignore[call-overload]
    kappa = float(p["filter.kappa_system"])  # type: ignore[arg-type]
    offset = 0.0 if cell.log.endswith("a.mcap") else 0.5
    objective = (math.log2(particles) - 6.0) ** 2 + (kappa - 5.0) ** 2 / 9.0 + offset
    time.sleep(0.02)
    return {"objective": objective, "log_evidence": -objective, "error_p50_mm": 10 * objective}


def _marker(marker_dir: Path, cell: Cell) -> None:
    name = hashlib.sha1(cell.key.encode()).hexdigest()
    (marker_dir / f"{name}-{time.monotonic_ns()}").write_text(cell.key)


def marked(marker_dir: str, cell: Cell) -> dict[str, object]:
    """``quadratic`` that leaves a marker file holding the cell key for each call."""
    _marker(Path(marker_dir), cell)
    return quadratic(cell)


def flaky(marker_dir: str, fail_particles: int | None, cell: Cell) -> dict[str, object]:
    """``marked`` that raises a two-line error for one value of filter.particles."""
    _marker(Path(marker_dir), cell)
    if dict(cell.params)["filter.particles"] == fail_particles:
        raise ValueError(f"diverged at {fail_particles} particles\nsecond line")
    return quadratic(cell)


def interrupting(marker_dir: str, after: int, cell: Cell) -> dict[str, object]:
    """``marked`` that raises KeyboardInterrupt on the call after ``after`` markers exist."""
    if len(list(Path(marker_dir).iterdir())) >= after:
        raise KeyboardInterrupt
    return marked(marker_dir, cell)


def no_truth(marker_dir: str, fail_particles: int, cell: Cell) -> dict[str, object]:
    """``marked`` whose objective is NaN for one value of filter.particles, with a reason."""
    _marker(Path(marker_dir), cell)
    out = quadratic(cell)
    if dict(cell.params)["filter.particles"] == fail_particles:
        out.update(objective=math.nan, reason="no truth within max_age of any tick")
    return out


def constant(cell: Cell) -> dict[str, object]:
    return {"objective": 1.0}


def blocking(marker_dir: str, release: str, cell: Cell) -> dict[str, object]:
    """``marked`` that waits (at most 2 minutes) until the file ``release`` exists."""
    _marker(Path(marker_dir), cell)
    deadline = time.monotonic() + 120
    while not Path(release).exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    return quadratic(cell)


def sleeper(pid_dir: str, cell: Cell) -> dict[str, object]:
    """Records its worker's pid, then computes for five minutes."""
    (Path(pid_dir) / str(os.getpid())).write_text(cell.key)
    time.sleep(300)
    return quadratic(cell)


def calls(marker_dir: Path) -> list[str]:
    return sorted(p.read_text() for p in marker_dir.iterdir())


def csv_rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


@pytest.fixture
def markers(tmp_path: Path) -> Path:
    d = tmp_path / "markers"
    d.mkdir()
    return d


@pytest.fixture(scope="module")
def cells() -> list[Cell]:
    return grid_cells(GRID, LOGS)


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory, cells: list[Cell]) -> pd.DataFrame:
    """The sorted table computed in-process; every other way of running must match it."""
    out = tmp_path_factory.mktemp("ref") / "sweep.csv"
    return run_sweep(cells, quadratic, out, workers=1)


# --------------------------------------------------------------------------------------------
# parse_grid
# --------------------------------------------------------------------------------------------


def test_parse_grid_types() -> None:
    grid = parse_grid(
        [
            "filter.particles=64,128",
            "filter.kappa_system=5.0, 1e-3",
            "filter.resampling=systematic,multinomial",
            "filter.adaptive=true,false",
            'output.label="a,b",c',
        ]
    )
    assert grid == [
        ("filter.particles", [64, 128]),
        ("filter.kappa_system", [5.0, 0.001]),
        ("filter.resampling", ["systematic", "multinomial"]),
        ("filter.adaptive", [True, False]),
        ("output.label", ["a,b", "c"]),
    ]
    assert [type(v) for v in grid[0][1]] == [int, int]
    assert [type(v) for v in grid[1][1]] == [float, float]


def test_parse_grid_arrays_keep_inner_commas() -> None:
    grid = parse_grid(["imu.wrist.bias=[-800,-800,0,0],[0, 0, 0, 0],[[1,2],[3]]"])
    assert grid == [("imu.wrist.bias", [[-800, -800, 0, 0], [0, 0, 0, 0], [[1, 2], [3]]])]


@pytest.mark.parametrize(
    ("spec", "fragment"),
    [
        ("filter.particles", "expected KEY=V1,V2,..."),
        ("particles=64", "dotted config key"),
        ("=64", "dotted config key"),
        ("filter.=64", "dotted config key"),
        ("filter.particles=", "empty value"),
        ("filter.particles=64,,128", "empty value"),
        ("filter.bias=[1,2", "unbalanced"),
        ("filter.bias=1,2]", "unbalanced"),
    ],
)
def test_parse_grid_errors(spec: str, fragment: str) -> None:
    with pytest.raises(UsageError) as info:
        parse_grid([spec])
    message = str(info.value)
    assert message.startswith(f"--grid {spec}: ")
    assert fragment in message
    assert "\n" not in message


def test_parse_grid_duplicate_key() -> None:
    with pytest.raises(UsageError, match="given twice"):
        parse_grid(["filter.particles=64", "filter.particles=128"])


# --------------------------------------------------------------------------------------------
# grid_cells, random_cells, Cell.key
# --------------------------------------------------------------------------------------------


def test_grid_cells_product_and_order(cells: list[Cell]) -> None:
    assert len(cells) == 3 * 3 * 2
    assert cells[0] == Cell((("filter.particles", 32), ("filter.kappa_system", 2.0)), LOGS[0])
    assert cells[1] == Cell((("filter.particles", 32), ("filter.kappa_system", 2.0)), LOGS[1])
    assert cells[2].params == (("filter.particles", 32), ("filter.kappa_system", 5.0))
    assert cells[6].params == (("filter.particles", 64), ("filter.kappa_system", 2.0))
    assert len({c.key for c in cells}) == len(cells)
    assert grid_cells(GRID, LOGS) == cells
    assert grid_cells([], LOGS) == [Cell((), LOGS[0]), Cell((), LOGS[1])]


def test_cell_key_is_stable_and_canonical() -> None:
    a = Cell((("b.x", 5.0), ("a.y", [1, 2]), ("c.z", "s")), "r.mcap")
    b = Cell((("a.y", [1, 2]), ("c.z", "s"), ("b.x", 5.0)), "r.mcap")
    assert a.key == b.key == '{"a.y":"[1.0, 2.0]","b.x":"5.0","c.z":"\\"s\\""}|r.mcap'
    # the value as the config sees it: 5 and 5.0 are one cell; the string "5" is not
    assert Cell((("b.x", 5),), "r").key == Cell((("b.x", 5.0),), "r").key
    assert Cell((("b.x", 5),), "r").key != Cell((("b.x", "5"),), "r").key
    assert Cell((("b.x", True),), "r").key != Cell((("b.x", 1),), "r").key
    assert Cell((("b.x", 5),), "r").key != Cell((("b.x", 5),), "s").key


def test_random_cells_reproducible_within_bounds() -> None:
    ranges = parse_grid(
        [
            "filter.particles=16,256",
            "filter.kappa_system=1.0,10.0",
            "filter.resampling=systematic,multinomial,residual",
            "filter.seed=7",
        ]
    )
    first = random_cells(ranges, 50, seed=3, logs=LOGS)
    assert len(first) == 100
    assert random_cells(ranges, 50, seed=3, logs=LOGS) == first
    assert random_cells(ranges, 50, seed=4, logs=LOGS) != first
    assert [c.log for c in first[:4]] == [LOGS[0], LOGS[1], LOGS[0], LOGS[1]]
    assert first[0].params == first[1].params
    draws = [dict(c.params) for c in first[::2]]
    particles = [d["filter.particles"] for d in draws]
    kappas = [d["filter.kappa_system"] for d in draws]
    assert all(type(p) is int and 16 <= p <= 256 for p in particles)
    assert all(type(k) is float and 1.0 <= k <= 10.0 for k in kappas)
    assert {d["filter.resampling"] for d in draws} == {"systematic", "multinomial", "residual"}
    assert {d["filter.seed"] for d in draws} == {7}


def test_random_cells_log_uniform() -> None:
    n = 2000
    (wide,) = parse_grid(["filter.kappa_system=0.001,1.0"])  # HI/LO = 1000 > 100: log-uniform
    (narrow,) = parse_grid(["filter.kappa_system=0.5,10.0"])  # HI/LO = 20: uniform
    (ints,) = parse_grid(["filter.particles=1,10000"])  # log-uniform integers
    log_draws = np.array([dict(c.params)["filter.kappa_system"] for c in
                          random_cells([wide], n, 1, ["r"])], dtype=float)
    lin_draws = np.array([dict(c.params)["filter.kappa_system"] for c in
                          random_cells([narrow], n, 1, ["r"])], dtype=float)
    int_draws = [dict(c.params)["filter.particles"] for c in random_cells([ints], n, 1, ["r"])]
    assert log_draws.min() >= 0.001 and log_draws.max() <= 1.0
    # log-uniform: each decade gets about a third of the draws (uniform would give 0.9 % below
    # 0.01); uniform: the median is near the middle.
    assert 0.28 < np.mean(log_draws < 0.01) < 0.39
    assert 0.28 < np.mean(log_draws > 0.1) < 0.39
    assert 4.5 < np.median(lin_draws) < 6.0
    assert all(type(v) is int and 1 <= v <= 10000 for v in int_draws)
    assert 0.2 < np.mean(np.array(int_draws) < 10) < 0.3  # one decade of four


def test_random_cells_errors() -> None:
    with pytest.raises(UsageError, match="positive"):
        random_cells(parse_grid(["a.b=1,2"]), 0, 0, LOGS)
    with pytest.raises(UsageError, match=r"--grid a\.b=5,1: .*LO <= HI"):
        random_cells(parse_grid(["a.b=5,1"]), 3, 0, LOGS)


# --------------------------------------------------------------------------------------------
# run_sweep
# --------------------------------------------------------------------------------------------


def test_run_sweep_in_process_table(reference: pd.DataFrame, cells: list[Cell]) -> None:
    assert len(reference) == len(cells)
    assert list(reference.columns) == [
        "log", "filter.particles", "filter.kappa_system", "objective", "log_evidence",
        "error_p50_mm", "cell_key", "status", "error",
    ]
    assert reference["objective"].is_monotonic_increasing
    assert (reference["status"] == "ok").all()
    best = reference.iloc[0]
    assert (best["log"], best["filter.particles"], best["filter.kappa_system"]) == (
        LOGS[0], 64, 5.0)
    assert reference["filter.particles"].dtype == np.int64
    assert set(reference["cell_key"]) == {c.key for c in cells}


def test_rows_are_appended_as_they_finish(tmp_path: Path, cells: list[Cell]) -> None:
    out = tmp_path / "sweep.csv"
    seen: list[tuple[int, str]] = []

    def on_row(row: dict[str, object]) -> None:
        lines = out.read_text().splitlines()
        seen.append((len(lines), str(row["cell_key"])))
        assert str(row["cell_key"]) in lines[-1].replace('""', '"')

    run_sweep(cells[:5], quadratic, out, workers=1, on_row=on_row)
    assert [n for n, _ in seen] == [2, 3, 4, 5, 6]  # header + one more line per finished cell
    assert [k for _, k in seen] == [c.key for c in cells[:5]]


def test_process_pool_matches_in_process(
    tmp_path: Path, reference: pd.DataFrame, cells: list[Cell]
) -> None:
    out = tmp_path / "sweep.csv"
    counts: list[int] = []
    table = run_sweep(
        cells, quadratic, out, workers=2,
        on_row=lambda row: counts.append(len(out.read_text().splitlines())),
    )
    assert counts == list(range(2, len(cells) + 2))
    pd.testing.assert_frame_equal(table, reference)
    pd.testing.assert_frame_equal(pd.read_csv(out, dtype={"error": str}).fillna(""), reference)


def test_resume_recomputes_exactly_the_deleted_row(
    tmp_path: Path, markers: Path, cells: list[Cell]
) -> None:
    out = tmp_path / "sweep.csv"
    evaluate = functools.partial(marked, str(markers))
    first = run_sweep(cells, evaluate, out, workers=2)
    assert calls(markers) == sorted(c.key for c in cells)

    for p in markers.iterdir():
        p.unlink()
    assert run_sweep(cells, evaluate, out, workers=2).equals(first)
    assert calls(markers) == []  # nothing left to do

    rows = csv_rows(out)
    victim = rows.pop(7)
    with open(out, "w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=list(victim))
        writer.writeheader()
        writer.writerows(rows)
    assert victim["cell_key"] not in completed_keys(out)
    again = run_sweep(cells, evaluate, out, workers=2)
    assert calls(markers) == [victim["cell_key"]]
    pd.testing.assert_frame_equal(again, first)


def test_torn_last_line_is_dropped_and_recomputed(
    tmp_path: Path, markers: Path, cells: list[Cell]
) -> None:
    out = tmp_path / "sweep.csv"
    evaluate = functools.partial(marked, str(markers))
    run_sweep(cells[:3], evaluate, out, workers=1)
    text = out.read_text()
    out.write_text(text[: text.rstrip("\n").rfind("\n") + 1] + text.splitlines()[-1][:20])
    torn = csv_rows(out)  # the last line now reads as a row with a truncated cell key
    assert len(torn) == 3
    for p in markers.iterdir():
        p.unlink()
    table = run_sweep(cells[:3], evaluate, out, workers=1)
    assert len(calls(markers)) == 1
    assert len(table) == 3 and (table["status"] == "ok").all()


def test_errors_are_rows_and_retried(tmp_path: Path, markers: Path, cells: list[Cell]) -> None:
    out = tmp_path / "sweep.csv"
    failing = [c for c in cells if dict(c.params)["filter.particles"] == 128]
    table = run_sweep(cells, functools.partial(flaky, str(markers), 128), out, workers=2)
    assert len(table) == len(cells)
    errors = table[table["status"] == "error"]
    assert set(errors["cell_key"]) == {c.key for c in failing}
    assert list(table["status"])[-len(failing):] == ["error"] * len(failing)  # errors last
    assert (errors["error"] == "ValueError: diverged at 128 particles second line").all()
    assert errors["objective"].isna().all()
    assert (table.loc[table["status"] == "ok", "error"] == "").all()

    # Rerun, still failing: only the error cells are retried, and each keeps one row.
    for p in markers.iterdir():
        p.unlink()
    table = run_sweep(cells, functools.partial(flaky, str(markers), 128), out, workers=1)
    assert calls(markers) == sorted(c.key for c in failing)
    assert len(table) == len(cells) and len(csv_rows(out)) == len(cells)

    # Fixed: they now succeed and the table is complete.
    for p in markers.iterdir():
        p.unlink()
    table = run_sweep(cells, functools.partial(flaky, str(markers), None), out, workers=1)
    assert calls(markers) == sorted(c.key for c in failing)
    assert (table["status"] == "ok").all() and table["objective"].is_monotonic_increasing


def test_missing_objective_is_an_error_row(tmp_path: Path, cells: list[Cell]) -> None:
    table = run_sweep(cells[:2], quadratic, tmp_path / "s.csv", workers=1, objective="rmse")
    assert (table["status"] == "error").all()
    assert table["error"].str.contains("no metric 'rmse'").all()


def test_keyboard_interrupt_keeps_rows_and_resumes(
    tmp_path: Path, markers: Path, cells: list[Cell], reference: pd.DataFrame
) -> None:
    out = tmp_path / "sweep.csv"
    with pytest.raises(KeyboardInterrupt) as info:
        run_sweep(cells, functools.partial(interrupting, str(markers), 4), out, workers=1)
    assert f"4 of {len(cells)} cells done" in info.value.__notes__
    assert len(csv_rows(out)) == 4
    table = run_sweep(cells, functools.partial(marked, str(markers)), out, workers=1)
    assert len(calls(markers)) == len(cells)  # 4 before the interrupt, the rest now
    pd.testing.assert_frame_equal(table, reference)


def test_bad_workers(tmp_path: Path, cells: list[Cell]) -> None:
    with pytest.raises(UsageError, match=r"^--workers 0: "):
        run_sweep(cells, quadratic, tmp_path / "s.csv", workers=0)


# --------------------------------------------------------------------------------------------
# Dask
# --------------------------------------------------------------------------------------------


def test_dask_cluster_matches_in_process(
    tmp_path: Path, reference: pd.DataFrame, cells: list[Cell]
) -> None:
    distributed = pytest.importorskip("distributed")
    # the nannies set their pre-spawn variables in this process's environment and leave them
    # there (MALLOC_TRIM_THRESHOLD_, OMP_NUM_THREADS, ...; distributed.yaml says so), which every
    # later subprocess of this test worker inherited: the environment is put back after
    saved = dict(os.environ)
    try:
        with distributed.LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
            dashboard_address=None,
        ) as cluster:
            out = tmp_path / "sweep.csv"
            counts: list[int] = []
            table = run_sweep(
                cells, quadratic, out, scheduler=cluster.scheduler_address,
                on_row=lambda row: counts.append(len(out.read_text().splitlines())),
            )
    finally:
        os.environ.clear()
        os.environ.update(saved)
    assert counts == list(range(2, len(cells) + 2))
    pd.testing.assert_frame_equal(table, reference)


def test_dask_bad_address_is_a_usage_error(tmp_path: Path, cells: list[Cell]) -> None:
    start = time.monotonic()
    with pytest.raises(UsageError, match=r"^--scheduler tcp://127\.0\.0\.1:9: cannot connect: "):
        run_sweep(cells, quadratic, tmp_path / "s.csv", scheduler="tcp://127.0.0.1:9")
    assert time.monotonic() - start < 15


@pytest.mark.parametrize("address", ["nonsense://host:1", ""])
def test_dask_malformed_address_is_a_usage_error(
    tmp_path: Path, cells: list[Cell], address: str
) -> None:
    with pytest.raises(UsageError, match=r"expected a scheduler address such as tcp://"):
        run_sweep(cells, quadratic, tmp_path / "s.csv", scheduler=address)


# --------------------------------------------------------------------------------------------
# Keys as the config sees them, other grids, failed cells, the per-cell table
# --------------------------------------------------------------------------------------------


def test_a_grid_typed_differently_resumes_without_duplicates(tmp_path: Path,
                                                              markers: Path) -> None:
    out = tmp_path / "sweep.csv"
    evaluate = functools.partial(marked, str(markers))
    first = grid_cells(parse_grid(["filter.particles=64",
                                   "filter.kappa_system=100.0,1000.0,1e4"]), LOGS)
    run_sweep(first, evaluate, out, workers=1)
    assert len(calls(markers)) == 6
    starts: list[tuple[int, int]] = []
    again = grid_cells(parse_grid(["filter.particles=64.0",
                                   "filter.kappa_system=100,1000,10000"]), LOGS)
    table = run_sweep(again, evaluate, out, workers=1, on_start=lambda *a: starts.append(a))
    assert len(calls(markers)) == 6 and starts == [(6, 0)]  # nothing recomputed
    assert len(table) == 6 and len(csv_rows(out)) == 6


def test_rows_of_an_older_sweep_csv_are_matched_by_value(tmp_path: Path, markers: Path) -> None:
    # sweep.csv written when keys were the typed text ("100" and "100.0" differed)
    out = tmp_path / "sweep.csv"
    cells = grid_cells(parse_grid(["filter.particles=64", "filter.kappa_system=100,1000"]),
                       LOGS[:1])
    run_sweep(cells, quadratic, out, workers=1)
    rows = csv_rows(out)
    for r, c in zip(sorted(rows, key=lambda r: r["filter.kappa_system"]),
                    sorted(cells, key=lambda c: str(c.params[1][1])), strict=True):
        old = {k: _toml_repr(v, quote=True) for k, v in sorted(c.params)}
        r["cell_key"] = json.dumps(old, separators=(",", ":")) + "|" + c.log
    with open(out, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    assert '"filter.kappa_system":"100"' in out.read_text().replace('""', '"')
    typed = grid_cells(parse_grid(["filter.particles=64", "filter.kappa_system=1e2,1e3"]),
                       LOGS[:1])
    table = run_sweep(typed, functools.partial(marked, str(markers)), out, workers=1)
    assert calls(markers) == [] and len(table) == 2
    assert set(table["cell_key"]) == {c.key for c in typed}  # rewritten canonical


def test_a_grid_over_other_keys_is_refused_unless_forced(tmp_path: Path,
                                                         cells: list[Cell]) -> None:
    out = tmp_path / "sweep.csv"
    run_sweep(cells[:4], quadratic, out, workers=1)
    other = grid_cells(parse_grid(["reference.kappa=5.0,15.0"]), LOGS[:1])
    with pytest.raises(UsageError, match=r"sweep.csv holds a sweep over filter.kappa_system, "
                                         r"filter.particles, not over reference.kappa: use "
                                         r"--force"):
        run_sweep(other, constant, out, workers=1)
    assert len(csv_rows(out)) == 4  # untouched
    table = run_sweep(other, constant, out, workers=1, force=True)
    assert list(table.columns[:2]) == ["log", "reference.kappa"] and len(table) == 2
    assert "filter.particles" not in table.columns


def test_a_nan_objective_is_a_failed_row_and_retried(tmp_path: Path, markers: Path,
                                                     cells: list[Cell]) -> None:
    out = tmp_path / "sweep.csv"
    evaluate = functools.partial(no_truth, str(markers), 64)
    table = run_sweep(cells, evaluate, out, workers=1)
    failing = {c.key for c in cells if dict(c.params)["filter.particles"] == 64}
    failed = table[table["status"] == "failed"]
    assert set(failed["cell_key"]) == failing
    assert (failed["error"] == "objective is nan: no truth within max_age of any tick").all()
    assert list(table["status"])[-len(failing):] == ["failed"] * len(failing)  # ranked last
    assert "reason" not in table.columns and failed["log_evidence"].notna().all()
    assert "ok" not in set(failed["status"])
    for p in markers.iterdir():
        p.unlink()
    run_sweep(cells, evaluate, out, workers=1)
    assert calls(markers) == sorted(failing)  # retried, never taken as done


def test_cell_table_means_each_cell_over_its_recordings(tmp_path: Path, reference: pd.DataFrame,
                                                       cells: list[Cell]) -> None:
    out = tmp_path / "sweep.csv"
    run_sweep(cells, quadratic, out, workers=1)
    keys = [k for k, _ in GRID]
    table = cell_table(out, keys)
    assert len(table) == 9 and list(table.columns[:5]) == [*keys, "objective", "logs",
                                                           "logs_failed"]
    assert (table["logs"] == 2).all() and (table["status"] == "ok").all()
    assert table["objective"].is_monotonic_increasing
    best = table.iloc[0]
    assert (best["filter.particles"], best["filter.kappa_system"]) == (64, 5.0)
    by_cell = reference.groupby(keys)["objective"].mean()
    for row in table.itertuples(index=False):
        assert row.objective == pytest.approx(by_cell[(row[0], row[1])], rel=1e-12)
    np.testing.assert_allclose(table["log_evidence"], -table["objective"], rtol=1e-12)
    # a cell that failed on one recording ranks after every complete cell
    rows = csv_rows(out)
    for r in rows:
        if r["log"] == LOGS[1] and r["filter.particles"] == "64" and r["filter.kappa_system"] \
                == "5.0":
            r["status"], r["objective"] = "failed", "nan"
    with open(out, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    table = cell_table(out, keys)
    last = table.iloc[-1]
    assert (last["filter.particles"], last["status"], last["logs"], last["logs_failed"]) == (
        64, "incomplete", 1, 1)
    assert (table["status"].iloc[:-1] == "ok").all()


def test_on_start_says_what_is_skipped(tmp_path: Path, cells: list[Cell]) -> None:
    out = tmp_path / "sweep.csv"
    starts: list[tuple[int, int]] = []
    run_sweep(cells[:4], quadratic, out, workers=1, on_start=lambda *a: starts.append(a))
    run_sweep(cells, quadratic, out, workers=1, on_start=lambda *a: starts.append(a))
    assert starts == [(0, 4), (4, len(cells) - 4)]


# --------------------------------------------------------------------------------------------
# Two processes: the lock, and workers that outlive their parent
# --------------------------------------------------------------------------------------------


def _python(script: str, *args: str) -> subprocess.Popen[bytes]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen([sys.executable, "-c", script, *args], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def _wait_for(predicate, what: str, timeout: float = 120.0) -> None:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.05)


_BLOCKING_SWEEP = """
import functools, sys
from pathlib import Path
from tests.test_sweep_engine import GRID, LOGS, blocking
from deflect_cli.sweep_engine import grid_cells, run_sweep
out, markers, release = sys.argv[1:4]
run_sweep(grid_cells(GRID, LOGS)[:4], functools.partial(blocking, markers, release), Path(out),
          workers=1)
"""


def test_a_second_sweep_on_the_same_out_is_refused_and_no_row_is_lost(
        tmp_path: Path, markers: Path, cells: list[Cell]) -> None:
    out = tmp_path / "out" / "sweep.csv"
    release = tmp_path / "release"
    first = _python(_BLOCKING_SWEEP, str(out), str(markers), str(release))
    try:
        _wait_for(lambda: len(list(markers.iterdir())) >= 1, "the first sweep to start")
        lock = out.parent / LOCK_NAME
        assert lock.read_text().split()[0] == str(first.pid)
        with pytest.raises(UsageError) as info:
            run_sweep(cells[4:], quadratic, out, workers=1)
        msg = str(info.value)
        assert str(lock) in msg and f"pid {first.pid} on " in msg and "\n" not in msg
        assert msg.startswith(f"-o {out.parent}: another sweep is running on it")
    finally:
        release.write_text("")
        _, err = first.communicate(timeout=120)
    assert first.returncode == 0, err.decode()
    rows = csv_rows(out)
    assert len(rows) == 4 and all(r["status"] == "ok" for r in rows)
    assert not (out.parent / LOCK_NAME).exists()  # released
    table = run_sweep(cells, quadratic, out, workers=1)  # now it may: every row kept
    assert len(table) == len(cells) and set(table["cell_key"]) == {c.key for c in cells}


def test_lock_is_reentrant_and_released(tmp_path: Path) -> None:
    with lock_dir(tmp_path) as lock, lock_dir(tmp_path):
        assert lock.exists()
        assert lock.read_text().split()[0] == str(os.getpid())
    assert not lock.exists()
    with lock_dir(tmp_path):  # again
        pass


_SLEEPING_SWEEP = """
import functools, sys
from pathlib import Path
from tests.test_sweep_engine import GRID, LOGS, sleeper
from deflect_cli.sweep_engine import grid_cells, run_sweep
out, pids = sys.argv[1:3]
run_sweep(grid_cells(GRID, LOGS)[:2], functools.partial(sleeper, pids), Path(out), workers=2)
"""


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] not in ("Z", "X")
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_workers_exit_when_their_parent_is_killed(tmp_path: Path) -> None:
    pid_dir = tmp_path / "pids"
    pid_dir.mkdir()
    parent = _python(_SLEEPING_SWEEP, str(tmp_path / "sweep.csv"), str(pid_dir))
    workers: list[int] = []
    try:
        _wait_for(lambda: len(list(pid_dir.iterdir())) == 2, "two workers computing")
        workers = [int(p.name) for p in pid_dir.iterdir()]
        assert all(_alive(w) for w in workers)
        parent.send_signal(signal.SIGKILL)  # no chance to stop its pool
        parent.wait(timeout=30)
        _wait_for(lambda: not any(_alive(w) for w in workers), "the orphaned workers to exit",
                  timeout=30)
    finally:
        for w in workers:  # first: an orphan holds the parent's stdout open
            if _alive(w):
                os.kill(w, signal.SIGKILL)
        parent.kill()
        parent.communicate(timeout=30)
