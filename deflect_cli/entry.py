"""The ``deflect`` console script: the CLI imported under a Ctrl-C guard, so that an interrupt
while Python loads the commands ends with one line and exit status 130, not a traceback.

A Ctrl-C that arrives while the main thread is inside numba's dispatcher (compiling a kernel, or
loading it from the on-disk cache) is raised when numba returns, not inside it: raised there it
could leave numba's compiler lock held (a later call, or `compare`'s second filter thread, then
waits forever) or half-built llvmlite objects that abort the process at exit ("free(): double
free detected"); both seen in CI runs of tests/test_interrupts.py. A second Ctrl-C does not
wait (a kernel compiled from scratch can take a minute). One that arrives while the main thread
is in importlib's own code (waiting for a module another thread is importing) is sent again
20 ms later: raised there it can leave a module lock held (the likely cause of a CI run's hang:
the mount check's and the import thread's imports both waiting on module locks, the main thread
waiting for them; their stacks from SIGUSR1). After a Ctrl-C, once the command has said what it
did and closed its files, the process ends without the interpreter's finalizers, and the errors
finalizers print before then ("Exception ignored in ...") stay quiet. One that arrives after the
command has finished, while the process leaves, ends it at once (one line, status 130): raised
there, outside every handler, it printed a traceback. Every other ending skips only the module
teardown (:func:`_leave`)."""

from __future__ import annotations

import atexit
import faulthandler
import gc
import importlib.abc
import importlib.util
import os
import signal
import sys
import threading
from types import FrameType
from typing import Any

_interrupted = False
_in_numba = 0  # the main thread's depth inside numba's dispatcher (_guard_numba)
_pending = False  # a Ctrl-C waiting for numba to return


#: where a KeyboardInterrupt must not be raised: importlib's own code, whose module locks it
#: can leave held (the threads that import beside the command then wait for them forever)
_IMPORT_MACHINERY = ("<frozen importlib._bootstrap>", "<frozen importlib._bootstrap_external>")
_RETRY_S = 0.02


def _on_sigint(signum: int, frame: FrameType | None) -> None:
    global _interrupted, _pending
    _interrupted = True
    if _in_numba and not _pending:
        _pending = True  # raised by _guard_numba's wrapper when numba returns
        sys.stderr.write("deflect: stopping once numba has finished the kernel it is "
                         "compiling or loading (Ctrl-C again to stop at once)\n")
        return
    if frame is not None and frame.f_code.co_filename in _IMPORT_MACHINERY:
        # inside importlib's locking (a module's own code is not: an exception there unwinds
        # through importlib's cleanup): the same signal again in a moment, once it has left
        timer = threading.Timer(_RETRY_S, os.kill, (os.getpid(), signal.SIGINT))
        timer.daemon = True
        timer.start()
        return
    raise KeyboardInterrupt


def _guard_numba(dispatcher: Any) -> None:
    """Wrap numba's ``Dispatcher._compile_for_args`` (where a jitted function's first call
    compiles or loads from the cache) so that a Ctrl-C in the main thread waits for it."""
    original = dispatcher.Dispatcher._compile_for_args
    main_thread = threading.main_thread()

    def compile_for_args(self: Any, *args: Any, **kws: Any) -> Any:
        global _in_numba, _pending
        if threading.current_thread() is not main_thread:
            return original(self, *args, **kws)
        _in_numba += 1
        try:
            return original(self, *args, **kws)
        finally:
            _in_numba -= 1
            if not _in_numba and _pending:
                _pending = False
                raise KeyboardInterrupt

    dispatcher.Dispatcher._compile_for_args = compile_for_args


class _NumbaHook(importlib.abc.MetaPathFinder):
    """Applies :func:`_guard_numba` when ``numba.core.dispatcher`` is imported (numba itself
    is imported only by the commands that need it: ``--help`` stays quick)."""

    def find_spec(self, name: str, path: Any, target: Any = None) -> Any:
        if name != "numba.core.dispatcher":
            return None
        sys.meta_path.remove(self)
        spec = importlib.util.find_spec(name)
        if spec is None or spec.loader is None:
            return spec
        loader = spec.loader
        exec_module = loader.exec_module

        def exec_and_guard(module: Any) -> None:
            exec_module(module)
            _guard_numba(module)

        loader.exec_module = exec_and_guard  # type: ignore[method-assign]
        return spec


def interrupted() -> bool:
    """Whether the console script has seen a Ctrl-C (False when not run through :func:`main`,
    as under click's test runner)."""
    return _interrupted


def _unraisable(unraisable: Any) -> None:
    if _interrupted or isinstance(unraisable.exc_value, KeyboardInterrupt):
        return
    sys.__unraisablehook__(unraisable)


def main() -> None:
    # Collect cyclic garbage less often: importing numba, scipy and pinocchio creates a few
    # hundred thousand objects that the default thresholds traverse again and again (the
    # sample log's run 0.1-0.2 s quicker; its peak memory unchanged).
    gc.set_threshold(20_000, 20, 20)
    from deflect_cli.resources import map_large_blocks

    map_large_blocks()  # a freed large array leaves the resident set (resources.py: why)
    if hasattr(signal, "SIGUSR1"):  # `kill -USR1 PID`: every thread's stack on stderr (a hang)
        faulthandler.register(signal.SIGUSR1, all_threads=True, chain=False)
    signal.signal(signal.SIGINT, _on_sigint)
    sys.unraisablehook = _unraisable
    sys.meta_path.insert(0, _NumbaHook())
    try:
        from deflect_cli.cli import main as cli
    except KeyboardInterrupt:
        sys.stderr.write("deflect: interrupted before the command started: nothing written\n")
        _end(130)
    code: object = 130
    finished = False
    try:
        try:
            cli()
        except SystemExit as done:
            if _interrupted or done.code == 130:
                _end(130)
            code = done.code
        else:
            code = 0
        finished = True
        # the command is done and its files closed: a Ctrl-C while the process leaves (the
        # threads joined, the atexit handlers run) ends it at once, not raised in there
        signal.signal(signal.SIGINT, _after_command)
    except KeyboardInterrupt:  # one that left the command unhandled, or came just after it
        if not finished:
            sys.stderr.write("deflect: interrupted\n")
            _end(130)
        _after_command(signal.SIGINT, None)
    _leave(code)


def _after_command(signum: int, frame: FrameType | None) -> None:
    sys.stderr.write("deflect: interrupted while exiting: the command had already finished\n")
    _end(130)


def _leave(code: object) -> None:
    """Leave as the interpreter would (the non-daemon threads joined, the atexit handlers run,
    the streams flushed) but without its module teardown: a command's files are all closed by
    then, and the teardown's garbage collection of numba's and scipy's objects took 0.3 s of
    the sample log's 1.9 s run."""
    if code is None:
        code = 0
    elif not isinstance(code, int):  # sys.exit("message"): printed, status 1
        sys.stderr.write(f"{code}\n")
        code = 1
    shutdown = getattr(threading, "_shutdown", None)  # what Py_Finalize calls first
    if shutdown is not None:
        shutdown()
    atexit._run_exitfuncs()
    _end(code)


def _end(code: int) -> None:
    """Leave now (after a Ctrl-C), the streams flushed, skipping the finalizers (module
    docstring). Everything the command writes is closed by then (the atomic writers move or
    remove their staged files before the exception leaves them)."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(code)
