"""The compiled tick loop (filterloop.run_chunk) against its reference, the Python step loop
(ParticleFilter.step, ``FilterSettings.compiled = False``), on a simulated recording of the
sample arm: the same bits for both states, every resampling scheme, each built-in kind of term,
unresolved joints, an odd particle count and several blocks; any thread count gives the same
bits; a term without a compiled kernel runs the Python steps; Ctrl-C is honoured between
chunks, never inside one."""

from __future__ import annotations

import dataclasses
import importlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from deflect_cli import filterloop, pipeline
from deflect_cli.config import load_config
from deflect_cli.filter import (
    SLOW_THREADING_LAYERS,
    FilterResult,
    FilterSettings,
    ParticleFilter,
    chunk_ticks,
    threading_layer,
)
from deflect_cli.kinematics import RobotModel
from deflect_cli.sensors.base import StepContext, Term
from deflect_cli.sensors.imu import FrameOrientation
from deflect_cli.sensors.marker import FramePose
from deflect_cli.sensors.reference import ReferenceAngles

from .conftest import ROOT

prun = importlib.import_module("deflect_cli.pipeline.run")

CONFIG = ROOT / "configs" / "arm4_imu_ee.toml"
SAMPLE = ROOT / "sample_logs" / "arm4.mcap"


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """8 s (400 ticks) of the sample arm: encoders, two IMUs, the end-effector marker."""
    from deflect_cli.pipeline.simulate import simulate, write_simulation

    cfg = load_config(CONFIG)
    sim = simulate(cfg, duration=8.0, seed=4)
    return write_simulation(sim, tmp_path_factory.mktemp("compiled") / "sim.mcap")


def _run(recording, monkeypatch, sets, **settings) -> FilterResult:
    """pipeline.run_filter on the recording with the config's overrides ``sets`` and these
    FilterSettings fields (which have no config keys) replaced."""
    cfg = load_config(CONFIG, ["report.plots=false", *sets])
    inputs = pipeline.prepare(cfg, recording)
    base = prun.filter_settings
    monkeypatch.setattr(prun, "filter_settings",
                        lambda c: dataclasses.replace(base(c), **settings))
    try:
        return prun.run_filter(cfg, inputs)
    finally:
        monkeypatch.setattr(prun, "filter_settings", base)


def _assert_same(a: FilterResult, b: FilterResult) -> None:
    for f in ("mean", "lo", "hi", "ess", "log_evidence_step", "loglik"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    assert (a.steps, a.collapsed_steps, a.low_ess_steps, a.tempering_stages) == \
        (b.steps, b.collapsed_steps, b.low_ess_steps, b.tempering_stages)
    assert a.dropped_terms == b.dropped_terms
    assert a.compliance_error == b.compliance_error
    assert a.play_error == b.play_error


CASES = {
    "offset": ["filter.particles=300"],
    "absolute (paper)": ["filter.preset=paper", "filter.particles=300"],
    "unresolved yaw": ["filter.particles=256", "marker.ee.role=truth"],
    "resample below": ["filter.particles=300", "filter.resample_below=0.5"],
    "systematic": ["filter.particles=300", "filter.resampling=systematic"],
    "multinomial": ["filter.particles=300", "filter.resampling=multinomial"],
    "residual": ["filter.particles=300", "filter.resampling=residual"],
    "pose marker": ["filter.particles=300",
                    "marker.ee.orientation_bingham=[-400.0, -400.0, -400.0, 0.0]"],
    "odd N": ["filter.particles=301", "filter.seed=7"],
    "play errors": ["filter.particles=300", "filter.prior_play_deg=0.1"],
    "imu tilt error states": ["filter.particles=300", "imu.link2.tilt_bias_deg=0.1",
                              "imu.link3.tilt_bias_deg=0.2", "imu.link3.tilt_bias_time=0.5"],
    "imu mount error states": ["filter.particles=300", "imu.link2.mount_sd_deg=[0.1,0.2,0.3]",
                               "imu.link2.mount=[0.0,0.0,0.0998,0.995]",
                               "imu.link3.mount_sd_deg=[0.3,0.0,0.1]",
                               "imu.link3.mount_error_time=5"],
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_compiled_loop_equals_the_python_steps(recording, monkeypatch, case):
    compiled = _run(recording, monkeypatch, CASES[case], compiled=True)
    steps = _run(recording, monkeypatch, CASES[case], compiled=False)
    assert compiled.steps == 400
    _assert_same(compiled, steps)
    if case == "unresolved yaw":
        assert compiled.resolved[0] is False
    if case == "play errors":  # both kinds of static error rows are exercised
        assert compiled.compliance_error and compiled.play_error


@pytest.mark.parametrize("more", [[], ["filter.resample_below=0.5", "filter.prior_play_deg=0.1"],
                                  ["filter.resampling=systematic"]])
def test_threads_change_nothing(recording, monkeypatch, more):
    # three blocks of particles (the last one partial), in parallel or not; the static errors'
    # rows (compliance, and play) moved a row per thread; ticks without resampling; the next
    # tick's words drawn beside the ancestors (stratified, systematic), its static errors' too
    sets = [f"filter.particles={2 * filterloop.BLOCK + 123}", *more]
    one = _run(recording, monkeypatch, sets, threads=1)
    two = _run(recording, monkeypatch, sets, threads=2)
    ref = _run(recording, monkeypatch, sets, compiled=False)
    _assert_same(one, two)
    _assert_same(one, ref)
    # and the two-thread run took the parallel path where this machine can run it
    import numba

    if (threading_layer() not in SLOW_THREADING_LAYERS
            and numba.config.NUMBA_NUM_THREADS >= 2):
        assert (one.threads, two.threads) == (1, 2)


def test_a_slow_threading_layer_runs_one_thread_and_says_so(tmp_path):
    # numba without an OpenMP runtime or TBB has only its workqueue layer, on which two threads
    # ran slower than one: `run` then uses one thread (the same estimate, to the bit) and warns
    deflect = str(Path(sys.executable).parent / "deflect")
    sets = ["--set", "report.plots=false", "--set", "report.mcap=false", "--set",
            f"filter.particles={2 * filterloop.BLOCK}", "--set", "filter.threads=2", "--set",
            "time.end=8"]
    log = SAMPLE
    out = {}
    for layer in ("workqueue", "default"):
        env = dict(os.environ, NUMBA_THREADING_LAYER=layer)
        done = subprocess.run([deflect, "run", str(CONFIG), str(log), "-o",
                               str(tmp_path / layer), *sets], capture_output=True, text=True,
                              env=env, timeout=300)
        assert done.returncode == 0, done.stderr
        summary = json.loads((tmp_path / layer / "summary.json").read_text())
        out[layer] = (summary, done.stderr, (tmp_path / layer / "estimate.csv").read_bytes())
    slow, stderr, estimate = out["workqueue"]
    assert slow["threads"] == 1
    assert any("filter.threads = 2" in w and "workqueue" in w and "libgomp1" in w
               for w in slow["warnings"]), slow["warnings"]
    assert "warning: filter.threads = 2" in stderr
    fast = out["default"][0]
    if fast["threads"] == 2:  # this machine has OpenMP or TBB: no warning there
        assert not any("filter.threads" in w for w in fast["warnings"])
    assert estimate == out["default"][2]
    # compare's filters alike: the warning on stderr
    env = dict(os.environ, NUMBA_THREADING_LAYER="workqueue")
    done = subprocess.run([deflect, "compare", str(CONFIG), str(log), "-o",
                           str(tmp_path / "compare"), "-q", *sets], capture_output=True,
                          text=True, env=env, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "filter.threads = 2: the filter ran on one thread" in done.stderr, done.stderr


def test_threads_on_one_block_of_particles_say_that_they_ran_one(recording):
    # the threads split blocks of particles: at one block filter.threads = 2 runs one thread,
    # and the run says so (summary.json's warnings; run and compare print them); at two
    # blocks, on a layer that runs them, no such warning
    got = {}
    for N in (filterloop.BLOCK, 2 * filterloop.BLOCK):
        cfg = load_config(CONFIG, ["report.plots=false", "filter.threads=2", "time.end=2",
                                   f"filter.particles={N}"])
        res = pipeline.run_filter(cfg, pipeline.prepare(cfg, recording))
        got[N] = res.threads, prun.threads_warning(cfg, res)
    threads, warning = got[filterloop.BLOCK]
    assert threads == 1 and warning is not None
    assert "filter.threads = 2" in warning and f"from filter.particles = {2 * filterloop.BLOCK}" \
        in warning, warning
    threads, warning = got[2 * filterloop.BLOCK]
    if threads == 2:
        assert warning is None, warning


def test_a_compiled_run_loads_none_of_the_python_steps_summary_kernels():
    # the first chunk summarises and resamples the first tick (its tempered weighting stays in
    # Python): a run in a fresh process never loads the Python step's own summary, term-means
    # and resampling kernels from numba's cache (each costs a start-up a few to 27 ms)
    code = (
        "from deflect_cli import filterloop, pipeline, resampling\n"
        "from deflect_cli.config import load_config\n"
        f"cfg = load_config({str(CONFIG)!r}, ['time.end=4'])\n"
        f"res = pipeline.run_filter(cfg, pipeline.prepare(cfg, {str(SAMPLE)!r}))\n"
        "assert res.steps > 100 and res.tempering_stages > 0\n"
        "step = [filterloop.summarise, filterloop.term_means, filterloop.hold_unresolved,\n"
        "        filterloop.gather_block, resampling._strata]\n"
        "print([f.py_func.__name__ for f in step if f.signatures])\n"
        "print(bool(filterloop.run_chunk.signatures))\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=300, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["[]", "True"], done.stdout


# ----------------------------------------------------------------------- synthetic recordings

TRUTH = np.radians([30.0, 60.0, 20.0, -10.0])
LAM = np.array([-800.0, -800.0, 0.0, 0.0])


def _static(arm4: RobotModel, T: int) -> tuple[np.ndarray, list[np.ndarray]]:
    ref = TRUTH + np.radians([3.0, -4.0, 3.0, 2.0])
    obs = [ref, arm4.frame_pose(TRUTH, "link2_imu")[1], arm4.frame_pose(TRUTH, "grasp_point")[0]]
    return np.tile(ref, (T, 1)), [np.tile(o, (T, 1)) for o in obs]


def _terms() -> list[Term]:
    return [ReferenceAngles(4, 15.0), FrameOrientation("imu2", "link2_imu", LAM),
            FramePose("ee", "grasp_point", [1e-4] * 3)]


def test_dropped_terms_are_counted_alike(arm4):
    # a zero quaternion from the IMU at some ticks: its term is NaN for every particle there
    ref, obs = _static(arm4, 250)
    obs[1][40:60] = 0.0
    with np.errstate(invalid="ignore"):
        res = [ParticleFilter(arm4, _terms(), FilterSettings(particles=512, seed=2,
                                                             compiled=c)).run(ref, obs)
               for c in (True, False)]
    _assert_same(*res)
    assert res[0].dropped_terms["imu2"] == 20


class _NumpyReference(Term):
    """The encoders' von Mises term in plain numpy: no compiled kernel."""

    name = "reference"
    obs_size = 4
    encodes_reference = True
    kappa = 15.0

    def loglik(self, ctx: StepContext, obs: np.ndarray, out: np.ndarray) -> None:
        from scipy.special import i0e

        d = obs[:, None] - ctx.theta
        out[:] = np.sum(15.0 * (np.cos(d) - 1.0) - np.log(2 * np.pi * i0e(15.0)), axis=0)


def test_a_term_without_a_kernel_runs_the_python_steps(arm4, monkeypatch):
    ref, obs = _static(arm4, 120)
    terms = [_NumpyReference(), *_terms()[1:]]
    pf = ParticleFilter(arm4, terms, FilterSettings(particles=256, seed=1))
    assert pf.kernel_specs() is None

    def no_chunks(*args, **kwargs):
        raise AssertionError("the compiled loop cannot run a numpy term")

    monkeypatch.setattr(filterloop, "run_chunk", no_chunks)
    res = pf.run(ref, obs)
    assert res.steps == 120 and np.all(np.isfinite(res.mean))
    # the built-in encoders' term instead: the compiled loop, close to the numpy one
    monkeypatch.undo()
    compiled = ParticleFilter(arm4, _terms(), FilterSettings(particles=256, seed=1)).run(ref, obs)
    np.testing.assert_allclose(compiled.loglik[:, 0], res.loglik[:, 0], rtol=1e-9)


# ----------------------------------------------------------------------- Ctrl-C


@pytest.mark.parametrize("compiled", [True, False])
def test_ctrl_c_stops_at_the_next_boundary(arm4, compiled):
    # SIGINT from the progress callback (between chunks): the run stops right there, with the
    # rows done, and the process's own handler is back afterwards
    ref, obs = _static(arm4, 1000)
    seen = []

    def progress(k: int) -> None:
        seen.append(k)
        if k == 300:
            os.kill(os.getpid(), signal.SIGINT)

    before = signal.getsignal(signal.SIGINT)
    pf = ParticleFilter(arm4, _terms(), FilterSettings(particles=256, seed=0, compiled=compiled))
    res = pf.run(ref, obs, progress=progress, keep_on_interrupt=True)
    assert signal.getsignal(signal.SIGINT) is before
    assert res.interrupted and res.steps == 300 and seen == [100, 200, 300]
    assert res.mean.shape == (300, 4) and np.all(np.isfinite(res.mean))
    full = ParticleFilter(arm4, _terms(), FilterSettings(particles=256, seed=0)).run(ref, obs)
    np.testing.assert_array_equal(res.mean, full.mean[:300])
    # without keep_on_interrupt: a KeyboardInterrupt, raised outside the compiled code
    pf = ParticleFilter(arm4, _terms(), FilterSettings(particles=256, seed=0, compiled=compiled))
    with pytest.raises(KeyboardInterrupt):
        pf.run(ref, obs, progress=progress)
    assert signal.getsignal(signal.SIGINT) is before


@pytest.mark.slow
def test_ctrl_c_at_random_moments_never_loses_the_run(arm4):
    # the reliability issue: an interrupt inside a compiled kernel surfaced as "SystemError:
    # CPUDispatcher(...) returned a result with an exception set" and lost the run. SIGINT
    # from another thread at 20 random moments of a run: always a clean result.
    ref, obs = _static(arm4, 3000)
    pf = ParticleFilter(arm4, _terms(), FilterSettings(particles=2048, seed=0))
    full = pf.run(ref, obs)
    t0 = time.perf_counter()
    ParticleFilter(arm4, _terms(), FilterSettings(particles=2048, seed=0)).run(ref, obs)
    duration = time.perf_counter() - t0
    late = []  # SIGINTs that came after a run had finished (the test's own handler)
    outer = signal.signal(signal.SIGINT, lambda s, f: late.append(s))
    try:
        rng = np.random.default_rng(12)
        chunk = chunk_ticks(2048)
        for delay in rng.uniform(0.0, 0.9 * duration, 20):
            pf = ParticleFilter(arm4, _terms(), FilterSettings(particles=2048, seed=0))
            timer = threading.Timer(delay, os.kill, (os.getpid(), signal.SIGINT))
            timer.start()
            res = pf.run(ref, obs, keep_on_interrupt=True)
            timer.join()
            k = res.steps
            assert res.interrupted or k == 3000
            assert k == 1 or k % chunk == 0 or k == 3000  # at a chunk boundary
            assert res.mean.shape == (k, 4) and res.loglik.shape == (k, 3)
            assert np.all(np.isfinite(res.mean)) and np.all(np.isfinite(res.ess))
            np.testing.assert_array_equal(res.mean, full.mean[:k])
    finally:
        signal.signal(signal.SIGINT, outer)
    assert len(late) < 20  # most interrupts landed inside a run


def test_ctrl_c_from_another_thread_is_left_alone(arm4):
    # ParticleFilter.run in a worker thread (Dask's threads) cannot install a handler: it runs
    # as before, and completes
    ref, obs = _static(arm4, 150)
    out = {}

    def work() -> None:
        out["res"] = ParticleFilter(arm4, _terms(), FilterSettings(particles=256,
                                                                   seed=0)).run(ref, obs)

    t = threading.Thread(target=work)
    t.start()
    t.join()
    assert out["res"].steps == 150


def test_settings_threads_is_validated():
    with pytest.raises(ValueError, match="'threads'"):
        FilterSettings(threads=0)
    assert FilterSettings().threads == 1 and FilterSettings().compiled


def test_chunks_divide_the_progress_interval():
    for N in (2, 256, 2048, 16384, 100_000, 10**7):
        c = chunk_ticks(N)
        assert 100 % c == 0 and (c * N <= 1 << 21 or c == 1)


@pytest.mark.parametrize("k", [0, 1, 2, 3, 2048, 16385, 2**40 + 7])
def test_advancing_the_stream_is_numpys(k):
    # the jump past k draws (the next tick's words drawn beside the ancestors) against
    # numpy's PCG64.advance, and against making the draws
    ours, numpys, drawn = (np.random.default_rng(k) for _ in range(3))
    st = filterloop.pcg_state(ours)
    filterloop.advance(st, k)
    filterloop.set_pcg_state(ours, st)
    numpys.bit_generator.advance(k)
    assert ours.bit_generator.state == numpys.bit_generator.state
    if k < 2**20:
        drawn.bit_generator.random_raw(k)
        assert ours.random() == drawn.random()


@pytest.mark.parametrize("n", [0, 1, 2, 3, 4, 5, 8191, 8192])
def test_the_loops_draws_are_numpys(n):
    # the compiled PCG64 (two interleaved chains of the stream) against numpy's own draws
    # for odd and even counts, and the state it leaves behind
    ours, numpys = np.random.default_rng(n), np.random.default_rng(n)
    st = filterloop.pcg_state(ours)
    words = np.zeros(n + 1, dtype=np.uint32)
    filterloop.draw_words(st, words, n)
    u = np.zeros(n)
    filterloop.draw_doubles(st, u, n)
    filterloop.set_pcg_state(ours, st)
    raw = np.asarray(numpys.bit_generator.random_raw((n + 1) // 2)).view(np.uint32)[:n]
    np.testing.assert_array_equal(words[:n], raw)
    np.testing.assert_array_equal(u, numpys.random(n))
    assert ours.random() == numpys.random()
