"""Ctrl-C at random moments: `deflect run` and `deflect compare` as real processes, each sent
SIGINT at 20 moments drawn over its own uninterrupted duration. Every interrupted command
leaves either nothing in OUT or complete files (summary.json says ``interrupted`` with the
ticks done, estimate.csv holds exactly those ticks), exits 130 (0 if it had finished), and
never reports an internal error or a traceback."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

from .conftest import ROOT

CONFIG = ROOT / "configs" / "arm4_imu_ee.toml"
DEFLECT = str(Path(sys.executable).parent / "deflect")
MOMENTS = 20


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("sigint") / "arm4.mcap"
    subprocess.run([DEFLECT, "simulate", str(CONFIG), "-o", str(path), "--duration", "20",
                    "--seed", "5", "-q"], check=True, capture_output=True)
    return path


@pytest.fixture(scope="module")
def kernel_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A copy of numba's kernel cache that only this module's commands use. In the shared one,
    a process of the other test worker saving its own overloads of a kernel can replace the
    index that holds ours (numba writes a function's whole index: the last writer's wins);
    every cut would then compile afresh, be interrupted in the compiler and save nothing."""
    shared = Path(os.environ["NUMBA_CACHE_DIR"])  # deflect-DIGEST, set by deflect's import
    private = tmp_path_factory.mktemp("numba") / shared.name
    if shared.is_dir():
        shutil.copytree(shared, private)
    return private


def _start(command: str, log: Path, out: Path, cache: Path) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [DEFLECT, command, str(CONFIG), str(log), "-o", str(out), "--set",
         "filter.particles=1024", "--set", "report.plots=false"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONFAULTHANDLER": "0", "NUMBA_CACHE_DIR": str(cache)})


def _check_run(out: Path, code: int, err: str) -> str:
    if not out.exists() or not any(out.iterdir()):
        assert code == 130, err
        return "nothing"
    names = sorted(p.name for p in out.iterdir())
    assert not [n for n in names if n.startswith(".")], names  # no staged leftovers
    assert {"summary.json", "estimate.csv", "config.toml"} <= set(names), names
    summary = json.loads((out / "summary.json").read_text())
    est = pd.read_csv(out / "estimate.csv")
    assert len(est) == summary["ticks_done"]
    assert np.isfinite(est.select_dtypes("number").to_numpy()).all()
    if summary["interrupted"]:
        # (a Ctrl-C just after the last tick still counts: all ticks done, said so)
        assert code == 130 and 0 < summary["ticks_done"] <= summary["ticks"], err
        assert f"interrupted after {summary['ticks_done']} of {summary['ticks']} ticks" in err
        return "partial"
    assert summary["ticks_done"] == summary["ticks"]
    return "complete"


def _check_compare(out: Path, code: int, err: str) -> str:
    if not out.exists() or not any(out.iterdir()):
        assert code == 130, err
        return "nothing"
    names = sorted(p.name for p in out.iterdir())
    assert not [n for n in names if n.startswith(".")], names
    assert {"metrics.csv", "summary.json", "errors.csv"} <= set(names), names
    m = pd.read_csv(out / "metrics.csv")
    assert "filter" in set(m["method"])
    json.loads((out / "summary.json").read_text())
    return "complete"


@pytest.mark.slow
@pytest.mark.parametrize("command", ["run", "compare"])
def test_interrupted_at_random_moments(command: str, recording: Path, tmp_path: Path,
                                      kernel_cache: Path) -> None:
    check = _check_run if command == "run" else _check_compare
    # once to compile what the copied cache lacks (a clean clone's first run), then timed
    p = _start(command, recording, tmp_path / "warm", kernel_cache)
    _, err = p.communicate(timeout=600)
    assert p.returncode == 0, err
    t0 = time.perf_counter()
    p = _start(command, recording, tmp_path / "whole", kernel_cache)
    _, err = p.communicate(timeout=300)
    whole = time.perf_counter() - t0
    assert p.returncode == 0, err
    assert check(tmp_path / "whole", 0, err) == "complete"

    rng = np.random.default_rng(11)
    moments = list(rng.uniform(0.1, 1.05 * whole, MOMENTS))
    if command == "run":
        # and more within the filtering (the command's last run_time_s, ~1 s of a ~3 s
        # process: 20 moments over the whole missed it about one run in four), used only
        # until one of them gives a partial result
        run_time = json.loads((tmp_path / "whole" / "summary.json").read_text())["run_time_s"]
        moments += list(rng.uniform(whole - 0.8 * run_time, whole - 0.1 * run_time, 10))
    seen: list[str] = []
    for k, at in enumerate(moments):
        if k >= MOMENTS and "partial" in seen:
            break
        out = tmp_path / f"cut{k}"
        p = _start(command, recording, out, kernel_cache)
        time.sleep(at)
        p.send_signal(signal.SIGINT)
        try:
            _, err = p.communicate(timeout=300)
        except subprocess.TimeoutExpired:  # hung: its threads' stacks (SIGUSR1), then kill it
            p.send_signal(signal.SIGUSR1)
            time.sleep(2)
            p.kill()
            _, err = p.communicate()
            pytest.fail(f"hung after a Ctrl-C at {at:.3f} s; stderr and stacks:\n{err}")
        assert "internal error" not in err and "Traceback" not in err, (at, err)
        # -SIGINT: the signal came while Python was shutting down after the command (which
        # restores the default handler); a shell shows that as 130 too, and the files are done
        assert p.returncode in (0, 130, -signal.SIGINT), (at, p.returncode, err)
        seen.append(check(out, 130 if p.returncode < 0 else p.returncode, err))
    # the moments fell before, during and after the filtering
    assert "nothing" in seen, seen
    if command == "run":
        assert "partial" in seen, seen


def test_finalizer_errors_after_a_ctrl_c_stay_quiet(monkeypatch: pytest.MonkeyPatch) -> None:
    # Ctrl-C inside numba's code generation leaves a half-built llvmlite object whose __del__
    # fails later ("Exception ignored in ..." with a traceback on stderr): after an interrupt
    # the console script keeps that quiet; before one, such errors are printed as Python does
    import types

    from deflect_cli import entry

    printed: list[object] = []
    monkeypatch.setattr(sys, "__unraisablehook__", printed.append)
    monkeypatch.setattr(entry, "_interrupted", False)
    failure = types.SimpleNamespace(exc_value=AttributeError("_as_parameter_"))
    entry._unraisable(failure)
    assert printed == [failure]
    with pytest.raises(KeyboardInterrupt):
        entry._on_sigint(signal.SIGINT, None)
    entry._unraisable(failure)
    assert printed == [failure]  # quiet now


def test_a_ctrl_c_inside_importlib_is_sent_again_after_it(monkeypatch: pytest.MonkeyPatch) -> None:
    # raised inside importlib's module locks, a KeyboardInterrupt can leave one held (threads
    # importing beside the command then wait for it forever); there the handler asks for the
    # same signal again shortly instead, and raises it anywhere else
    from deflect_cli import entry

    sent: list[tuple[int, int]] = []
    monkeypatch.setattr(entry, "_interrupted", False)
    monkeypatch.setattr(entry, "_RETRY_S", 0.0)
    monkeypatch.setattr(entry.os, "kill", lambda pid, sig: sent.append((pid, sig)))
    in_importlib = eval(compile("sys._getframe()", "<frozen importlib._bootstrap>", "eval"),
                        {"sys": sys})
    entry._on_sigint(signal.SIGINT, in_importlib)  # no raise
    for _ in range(200):
        if sent:
            break
        time.sleep(0.01)
    assert sent == [(os.getpid(), signal.SIGINT)] and entry._interrupted
    with pytest.raises(KeyboardInterrupt):
        entry._on_sigint(signal.SIGINT, sys._getframe())


def _fake_dispatcher(body: Any) -> Any:
    import types

    class Dispatcher:
        def _compile_for_args(self, *args: Any) -> Any:
            return body(*args)

    return types.SimpleNamespace(Dispatcher=Dispatcher)


def test_a_ctrl_c_inside_numbas_dispatcher_waits_until_it_returns(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # the console script's guard (entry._guard_numba, applied to numba's dispatcher when numba
    # is imported): a SIGINT while the main thread compiles or loads a kernel lets the work
    # finish (numba's locks released) and is raised right after; a second one does not wait
    from deflect_cli import entry

    done: list[str] = []

    def compile_once(x: int) -> int:
        signal.raise_signal(signal.SIGINT)
        done.append("compiled")
        return x + 1

    fake = _fake_dispatcher(compile_once)
    entry._guard_numba(fake)
    monkeypatch.setattr(entry, "_pending", False)
    previous = signal.signal(signal.SIGINT, entry._on_sigint)
    try:
        with pytest.raises(KeyboardInterrupt):
            fake.Dispatcher()._compile_for_args(1)
        assert done == ["compiled"] and not entry._pending and not entry._in_numba

        def impatient(x: int) -> int:
            signal.raise_signal(signal.SIGINT)
            signal.raise_signal(signal.SIGINT)
            done.append("not reached")
            return x

        fake2 = _fake_dispatcher(impatient)
        entry._guard_numba(fake2)
        with pytest.raises(KeyboardInterrupt):
            fake2.Dispatcher()._compile_for_args(1)
        assert done == ["compiled"] and not entry._in_numba
        entry._pending = False
        # outside the dispatcher a Ctrl-C is raised where it lands
        with pytest.raises(KeyboardInterrupt):
            signal.raise_signal(signal.SIGINT)
    finally:
        signal.signal(signal.SIGINT, previous)


def test_the_import_hook_guards_numbas_dispatcher() -> None:
    # the hook the console script installs: numba's dispatcher is guarded once imported
    code = ("import sys; from deflect_cli import entry; sys.meta_path.insert(0, "
            "entry._NumbaHook()); from numba.core import dispatcher; "
            "print(dispatcher.Dispatcher._compile_for_args.__qualname__)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert "_guard_numba" in out


def test_an_error_raised_by_a_ctrl_c_is_an_interrupt(monkeypatch: pytest.MonkeyPatch,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    # numba's C extensions turn a KeyboardInterrupt raised while they import into an
    # ImportError ("numba._devicearray failed to import", seen in this file's random moments):
    # after a Ctrl-C that is an interrupt (130, one line), before one an internal error (1)
    from deflect_cli import entry
    from deflect_cli.commands.common import guarded

    @guarded
    def command(debug: bool = False) -> None:
        raise ImportError("numba._devicearray failed to import")

    monkeypatch.setattr(entry, "_interrupted", False)
    with pytest.raises(SystemExit) as done:
        command()
    assert done.value.code == 1 and "internal error: ImportError" in capsys.readouterr().err
    monkeypatch.setattr(entry, "_interrupted", True)
    with pytest.raises(SystemExit) as done:
        command()
    assert done.value.code == 130 and capsys.readouterr().err == "deflect: interrupted\n"


@pytest.mark.parametrize(("code", "status", "err"), [(None, 0, ""), (0, 0, ""), (2, 2, ""),
                                                     ("bad things", 1, "bad things\n")])
def test_an_ordinary_ending_still_joins_threads_and_runs_atexit(code: object, status: int,
                                                                 err: str) -> None:
    # the console script ends without the module teardown (entry._leave), but as the
    # interpreter would otherwise: a non-daemon thread finishes, atexit handlers run after it,
    # the buffered output is flushed, sys.exit's code (or message) becomes the status
    script = ("import atexit, sys, threading, time\n"
              "from deflect_cli import entry\n"
              "atexit.register(lambda: print('atexit', end=''))\n"
              "t = threading.Thread(target=lambda: (time.sleep(0.3), print('thread', end=' ')))\n"
              "t.start()\n"
              "sys.stdout.write('buffered ')\n"
              f"entry._leave({code!r})\n"
              "print('not reached')\n")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=60)
    assert (done.returncode, done.stdout, done.stderr) == (status, "buffered thread atexit", err)


def test_a_ctrl_c_after_the_command_has_finished_ends_without_a_traceback() -> None:
    # a Ctrl-C while the process leaves (the command done, its files closed: the threads being
    # joined, the atexit handlers running) ends it at once with one line and status 130; it had
    # raised there, outside every handler, and printed a traceback (a clean clone's CI run of
    # test_interrupted_at_random_moments, a cut at 1.96 s of a ~2 s run)
    script = ("import os, signal, sys, threading, time\n"
              "from deflect_cli import entry\n"
              "def work():\n"
              "    while signal.getsignal(signal.SIGINT) is not entry._after_command:\n"
              "        time.sleep(0.01)  # until the command has finished\n"
              "    time.sleep(0.2)  # the main thread joining this one by then\n"
              "    os.kill(os.getpid(), signal.SIGINT)\n"
              "    time.sleep(3)\n"
              "    print('the thread went on')\n"
              "threading.Thread(target=work).start()  # not a daemon: the exit waits for it\n"
              "sys.argv = ['deflect', '--version']\n"
              "entry.main()\n")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=60)
    assert "Traceback" not in done.stderr, done.stderr
    assert done.returncode == 130 and "went on" not in done.stdout, (done.stdout, done.stderr)
    assert done.stderr.count("\n") == 1 and "finished" in done.stderr, done.stderr


def test_sigusr1_prints_every_threads_stack_and_the_run_goes_on(recording: Path,
                                                                 tmp_path: Path,
                                                                 kernel_cache: Path) -> None:
    # `kill -USR1 PID` on a run that seems to hang: where each thread is, on stderr; the run
    # itself is not disturbed
    p = _start("run", recording, tmp_path / "out", kernel_cache)
    # once the console script has installed its handler (the caught-signals mask of
    # /proc/PID/status), while the run is still reading or filtering
    bit = 1 << (signal.SIGUSR1 - 1)
    for _ in range(3000):
        with open(f"/proc/{p.pid}/status") as f:
            caught = next(int(line.split()[1], 16) for line in f if line.startswith("SigCgt:"))
        if caught & bit:
            break
        time.sleep(0.001)
    p.send_signal(signal.SIGUSR1)
    _, err = p.communicate(timeout=300)
    assert p.returncode == 0, err
    assert "most recent call first" in err and 'File "' in err, err
    assert _check_run(tmp_path / "out", 0, err) == "complete"
