"""The daily workflow's options on a simulated recording of the sample arm: which sensor helped
(`compare --ablate`), a time window (`--start`/`--end`, time.start/time.end), and compare saying
why a baseline is missing."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from deflect_cli import pipeline
from deflect_cli.cli import main
from deflect_cli.config import load_config

from .conftest import ROOT

IMUS = ROOT / "configs" / "arm4_imus.toml"


def deflect(*args: str) -> tuple[int, str, str]:
    res = CliRunner().invoke(main, list(args), catch_exceptions=False)
    return res.exit_code, res.stdout, res.stderr


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """20 s of the sample arm (the simulator's realistic defaults), IMUs and a marker."""
    from deflect_cli.pipeline.simulate import simulate, write_simulation

    cfg = load_config(IMUS)
    sim = simulate(cfg, duration=20.0, seed=2)
    return write_simulation(sim, tmp_path_factory.mktemp("workflow") / "sim.mcap")


@pytest.mark.slow
def test_ablation_shows_what_each_imu_is_worth(recording, tmp_path):
    out = tmp_path / "cmp"
    code, stdout, err = deflect("compare", str(IMUS), str(recording), "-o", str(out),
                                "--ablate", "--set", "filter.particles=512")
    assert code == 0, err
    m = pd.read_csv(out / "metrics.csv")
    pos = m.set_index("method")["position_mean_mm"]
    assert {"without_link2", "without_link3"} <= set(pos.index)
    # the encoders are not ablated: they define the model's expectation
    assert "without_reference" not in pos.index
    # each IMU's removal costs end-effector accuracy (a few mm: link2 carries the 5° bend)
    assert pos["without_link2"] > 1.5 * pos["filter"], pos.to_dict()
    assert pos["without_link3"] > 1.05 * pos["filter"], pos.to_dict()
    # the same figures in summary.json, with the run time
    summary = json.loads((out / "summary.json").read_text())
    assert "without_link2" in json.dumps(summary["methods"])
    assert summary["run_time_s"] > 0
    assert "methods," in stdout and " s" in stdout


def test_compare_says_why_direct_fusion_is_missing(recording, tmp_path):
    code, _, err = deflect("compare", str(IMUS), str(recording), "-o", str(tmp_path / "c"),
                           "--set", "filter.particles=64", "--set", "direct_fusion.joints={}")
    assert code == 0, err
    assert "direct fusion skipped: direct_fusion.joints is empty" in err
    summary = json.loads((tmp_path / "c" / "summary.json").read_text())
    assert any("direct fusion skipped" in n for n in summary["notes"])
    m = pd.read_csv(tmp_path / "c" / "metrics.csv")
    assert not m["method"].str.startswith("direct_fusion").any()


def test_a_time_window_cuts_the_ticks(recording, tmp_path):
    cfg = load_config(IMUS, ["filter.particles=64"])
    whole = pipeline.prepare(cfg, recording)
    t0 = int(whole.table.stamp_ns[0])
    part = pipeline.prepare(cfg.with_overrides([("time.start", 5.0), ("time.end", 12.5)]),
                            recording)
    st = part.table.stamp_ns
    # s from the first reference message (the first tick here: the encoders clock the filter)
    assert st[0] >= t0 + 5_000_000_000 and st[-1] <= t0 + 12_500_000_000
    assert st[0] - (t0 + 5_000_000_000) < 25_000_000  # the next tick at 50 Hz
    ws = whole.table.stamp_ns
    inside = ws[(ws >= st[0]) & (ws <= st[-1])]
    np.testing.assert_array_equal(st, inside)
    # the same window by absolute stamps (s since the epoch)
    absolute = pipeline.prepare(cfg.with_overrides([("time.start", (t0 + 5e9) * 1e-9),
                                                    ("time.end", (t0 + 12.5e9) * 1e-9)]),
                                recording)
    assert abs(len(absolute.table.stamp_ns) - len(st)) <= 1
    # the attitude stage saw the whole recording: the observations inside equal the whole run's
    i = np.searchsorted(whole.table.stamp_ns, st)
    np.testing.assert_allclose(part.table.obs["link2"], whole.table.obs["link2"][i], atol=1e-12)

    # on the command line: --start/--end, and estimate.csv covers only the window
    out = tmp_path / "r"
    code, _, err = deflect("run", str(IMUS), str(recording), "-o", str(out), "-q",
                           "--set", "filter.particles=64", "--start", "5", "--end", "12.5")
    assert code == 0, err
    est = pd.read_csv(out / "estimate.csv")
    assert len(est) == len(st) and est["stamp_ns"].iloc[0] == st[0]


def test_an_empty_or_reversed_window_is_a_config_error(recording, tmp_path):
    for args, words in ((["--start", "10", "--end", "5"], "is not before time.end"),
                        (["--start", "500"], "holds 0 tick(s)")):
        code, _, err = deflect("run", str(IMUS), str(recording), "-o", str(tmp_path / "x"),
                               "--set", "filter.particles=64", *args)
        assert code == 2, err
        assert words in err and "time.start" in err and "Traceback" not in err
        assert not (tmp_path / "x").exists()  # no empty output folder


def test_a_left_out_joint_the_encoders_carry_is_held_at_its_recorded_value(recording):
    from deflect_cli.io.reader import StreamRequest, read_streams

    cfg = load_config(IMUS, ["filter.particles=64", "direct_fusion.joints={}",
                             "robot.joints=[\"link1_yaw_joint\", \"link2_pitch_joint\"]"])
    inputs = pipeline.prepare(cfg, recording)
    js = read_streams(recording, [StreamRequest("r", "/joint_states", "joint_states")]).series["r"]
    robot = inputs.robot
    for j in ("link3_pitch_joint", "link4_pitch_joint"):
        q_id = robot.model.joints[robot.model.getJointId(j)].idx_q
        median = float(np.median(js.position[:, js.names.index(j)]))
        assert robot.q_hold[q_id] == pytest.approx(median, abs=1e-12), j
    line = next(w for w in inputs.warnings if "leaves out link3_pitch_joint" in w)
    assert "held at their recorded median" in line and "link4_pitch_joint = " in line
    # link3 moves between the waypoints (link4 does not): said so
    assert "moved during the recording (add them to robot.joints): link3_pitch_joint (" in line
    assert "link4_pitch_joint (" not in line
    # robot.hold still wins for the joints it names
    held = pipeline.prepare(cfg.with_overrides([("robot.hold", {"link3_pitch_joint": 0.1,
                                                                 "link4_pitch_joint": 0.0})]),
                            recording)
    q3 = robot.model.joints[robot.model.getJointId("link3_pitch_joint")].idx_q
    assert held.robot.q_hold[q3] == 0.1
    assert not any("leaves out" in w for w in held.warnings)


def test_a_first_run_says_the_kernels_are_compiling(recording, tmp_path, monkeypatch):
    from deflect_cli.commands.common import COMPILING, kernels_cached

    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "empty_cache"))
    assert not kernels_cached()
    # (the kernels this process already compiled stay in memory: the run is fast anyway)
    code, _, err = deflect("run", str(IMUS), str(recording), "-o", str(tmp_path / "r"),
                           "--set", "filter.particles=64", "--end", "2")
    assert code == 0, err
    assert COMPILING in err
    code, _, err = deflect("run", str(IMUS), str(recording), "-o", str(tmp_path / "q"), "-q",
                           "--set", "filter.particles=64", "--end", "2")
    assert code == 0 and COMPILING not in err  # --quiet says nothing


def test_a_second_process_loads_every_kernel_and_compiles_none(recording, tmp_path):
    # the kernels a run calls come from numba's on-disk cache in a later process: a run in a
    # fresh process (the cache warm from the one before it) compiles nothing, while a function
    # outside the cache still counts, so the count is live
    import subprocess
    import sys

    code = ("import sys\n"
            "import numba\n"
            "from numba.core import compiler\n"
            "compiled = []\n"
            "original = compiler.compile_extra\n"
            "def counting(*args, **kw):\n"
            "    compiled.append(args[2].__qualname__)\n"
            "    return original(*args, **kw)\n"
            "compiler.compile_extra = counting\n"
            "from deflect_cli.cli import main\n"
            "try:\n    main(sys.argv[1:])\n"
            "except SystemExit as e:\n    assert not e.code, e.code\n"
            "print(compiled)\n"
            "numba.njit(lambda x: x + 1)(1)\n"
            "print(len(compiled))\n")
    args = ["run", str(IMUS), str(recording), "-q", "--set", "filter.particles=64", "--end",
            "2", "--force", "-o"]
    outs = []
    for k in range(2):
        res = subprocess.run([sys.executable, "-c", code, *args, str(tmp_path / f"r{k}")],
                             capture_output=True, text=True, check=False)
        assert res.returncode == 0, res.stderr
        outs.append(res.stdout.split("\n"))
    assert outs[1][0] == "[]" and outs[1][1] == "1", outs[1]


def test_compare_refuses_a_truth_that_overlaps_no_tick(recording, tmp_path):
    # a truth marker looked up within 0.1 µs of the ticks finds nothing: blank metrics would be
    # a silent success, so it is an error that names the marker (and nothing is written)
    code, _, err = deflect("compare", str(IMUS), str(recording), "-o", str(tmp_path / "c"),
                           "--set", "filter.particles=64", "--set", "time.max_age=1e-7")
    assert code == 2, err
    assert "marker.ee (role truth, topic /marker/ee): no sample within max_age of any tick" in err
    assert "Traceback" not in err and not (tmp_path / "c").exists()


def test_run_takes_several_recordings_one_folder_each(recording, tmp_path):
    short = tmp_path / "short.mcap"
    code, _, err = deflect("simulate", str(IMUS), "-o", str(short), "--duration", "3",
                           "--seed", "4", "-q")
    assert code == 0, err
    out = tmp_path / "runs"
    code, stdout, err = deflect("run", str(IMUS), str(recording), str(short), str(recording),
                                "-o", str(out), "--set", "filter.particles=64",
                                "--set", "report.plots=false")
    assert code == 0, err
    assert sorted(p.name for p in out.iterdir()) == ["short", "sim", "sim_2"]
    assert "[1/3]" in stdout and "[3/3]" in stdout
    a = pd.read_csv(out / "sim" / "estimate.csv")
    b = pd.read_csv(out / "sim_2" / "estimate.csv")
    pd.testing.assert_frame_equal(a, b)  # the same recording, config and seed
    assert len(pd.read_csv(out / "short" / "estimate.csv")) < len(a)
    # one recording: OUT itself, as before
    code, _, err = deflect("run", str(IMUS), str(short), "-o", str(tmp_path / "one"), "-q",
                           "--set", "filter.particles=64", "--set", "report.plots=false")
    assert code == 0 and (tmp_path / "one" / "estimate.csv").is_file(), err


def test_a_run_without_plots_imports_no_plotting_or_table_library(recording, tmp_path):
    """What `deflect run` pays at start-up: pandas, matplotlib, dask and rosbags' type stores
    are imported only by the commands and outputs that use them (plots, compare's tables,
    sweep's scheduler, the rosbags fallback reader), not by a run with the fast reader and no
    plots; the report is complete all the same."""
    import subprocess
    import sys

    out = tmp_path / "r"
    code = ("import sys\nfrom deflect_cli.cli import main\n"
            "try:\n    main(sys.argv[1:])\nexcept SystemExit as e:\n    assert not e.code, e.code\n"
            "heavy = ('pandas', 'matplotlib', 'dask', 'distributed', 'rosbags.typesys.stores')\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in heavy[:4]"
            " or m.startswith(heavy[4])))\n")
    res = subprocess.run([sys.executable, "-c", code, "run", str(IMUS), str(recording), "-o",
                          str(out), "-q", "--set", "filter.particles=64", "--set",
                          "report.plots=false"], capture_output=True, text=True, check=False)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "[]"
    assert sorted(p.name for p in out.iterdir()) == ["config.toml", "estimate.csv",
                                                     "estimate.mcap", "summary.json"]


def test_what_runs_beside_the_filter_hands_back_its_result_or_its_error(recording):
    # run's mount check and the report's imports run on a second thread while the filter
    # runs: the same warnings as in line, the value or the error comes back to the caller,
    # and the modules asked for are imported
    import sys

    from deflect_cli.pipeline.calibrate import mis_mount_warnings
    from deflect_cli.pipeline.threads import Beside

    cfg = load_config(IMUS, overrides=["filter.particles=64",
                                       "imu.link2.mount=[0.0, 0.05, 0.0, 0.99875]"])
    res = pipeline.run(cfg, recording, warm=("deflect_cli.report.plots",))
    inline = mis_mount_warnings(cfg, pipeline.prepare(cfg, recording, truth=True,
                                                      truth_optional=True))
    assert inline and res.summary["warnings"][-len(inline):] == inline
    assert res.summary["imus_mis_mounted"] == ["link2"]
    assert "deflect_cli.report.plots" in sys.modules
    assert Beside(lambda a, b: a + b, 2, 3).result() == 5
    with pytest.raises(ZeroDivisionError):
        Beside(lambda: 1 / 0).result()


def test_the_mount_check_reads_only_the_imu_samples_around_its_ticks(recording,
                                                                     monkeypatch):
    # run's check thins the ticks (to 400 by default; 50 here); each IMU then keeps only the
    # samples near those ticks, and its statistics are the same numbers as with every sample
    import dataclasses

    from deflect_cli.pipeline import calibrate as cal

    cfg = load_config(IMUS, overrides=["filter.particles=64",
                                       "imu.link2.mount=[0.0, 0.05, 0.0, 0.99875]"])
    inputs = pipeline.prepare(cfg, recording, truth=True, truth_optional=True)
    seen: dict[bool, list[int]] = {}
    stats = {}
    for thin in (True, False):
        if not thin:
            monkeypatch.setattr(cal, "_near_ticks", lambda *a, **k: slice(None))
        T = len(inputs.table.stamp_ns)
        rec = cal.recording_from(cfg, inputs, "run", priors=False, decimate=-(-T // 50))
        seen[thin] = [len(i.stamp_ns) for i in rec.imus]
        stats[thin] = cal.imu_residual_statistics(
            inputs.robot, [rec], cal._parameters(cfg, applied=True),
            settings=cal.CalibrationSettings(jackknife_block_s=None))
    n_all = [len(inputs.observations[i.name].stamp_ns) for i in cfg.imu]
    assert seen[False] == n_all
    assert all(0 < a < 0.7 * b for a, b in zip(seen[True], n_all, strict=True))
    assert stats[True]["link2"].mis_mounted and not stats[True]["link3"].mis_mounted
    for name in stats[False]:
        a, b = dataclasses.asdict(stats[True][name]), dataclasses.asdict(stats[False][name])
        for f in a:
            np.testing.assert_allclose(np.asarray(a[f], float), np.asarray(b[f], float),
                                       rtol=1e-9, atol=1e-12, err_msg=f"{name}.{f}")


def test_compare_runs_its_filters_side_by_side_with_the_same_results(recording):
    # two filters at a time (threads; each its own seed): the same methods in the same order,
    # bit for bit, a progress count over all of them that only rises, and a stop that ends
    # the filters running beside this thread too
    import threading

    from deflect_cli.pipeline.compare import compare_methods
    from deflect_cli.pipeline.threads import side_by_side

    cfg = load_config(IMUS, overrides=["filter.particles=256"])
    inputs = pipeline.prepare(cfg, recording, truth=True)
    seen: list[tuple[int, int]] = []
    threads: set[str] = set()

    def progress(done: int, total: int) -> None:
        seen.append((done, total))
        threads.add(threading.current_thread().name)

    one = compare_methods(cfg, inputs, recording, ablate=True, workers=1)
    two = compare_methods(cfg, inputs, recording, ablate=True, workers=2, progress=progress)
    assert len(threads) == 2  # the filters did run on two threads
    assert [m.name for m in two] == [m.name for m in one]
    assert len([m for m in one if m.lo is not None]) >= 3  # the filter and two ablations
    for a, b in zip(one, two, strict=True):
        np.testing.assert_array_equal(a.theta, b.theta)
        assert a.log_evidence == b.log_evidence
    done = [d for d, _ in seen]
    assert done == sorted(done) and seen[-1][1] == 3 * len(inputs.table.stamp_ns)

    stop = threading.Event()
    started = threading.Event()

    def long_filter():
        started.set()
        return pipeline.run_filter(cfg, inputs, stop=stop)

    def stopper():
        started.wait()
        stop.set()
        raise KeyboardInterrupt  # as Ctrl-C in this thread's filter would

    with pytest.raises(KeyboardInterrupt):
        side_by_side([stopper, long_filter], 2, stop)
    with pytest.raises(KeyboardInterrupt):
        pipeline.run_filter(cfg, inputs, stop=stop)  # set before: stops after the first tick
