"""Work beside the filter: the filter's compiled loop releases the GIL, so a second thread
gets a core of its own while it runs (`run`'s mount check, `compare`'s filters two at a time).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

T = TypeVar("T")


class Beside:
    """``fn(*args)`` on a daemon thread, started now; :meth:`result` waits for it and returns
    its value or raises its exception. A daemon: an interrupted command does not wait for it."""

    def __init__(self, fn: Callable[..., Any], *args: Any) -> None:
        self._value: Any = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._work, args=(fn, args), daemon=True,
                                        name=f"deflect-{getattr(fn, '__name__', 'work')}")
        self._thread.start()

    def _work(self, fn: Callable[..., Any], args: tuple[Any, ...]) -> None:
        try:
            self._value = fn(*args)
        except BaseException as err:  # noqa: BLE001 - handed to the caller in result()
            self._error = err

    def result(self) -> Any:
        self._thread.join()
        if self._error is not None:
            raise self._error
        return self._value


def side_by_side(jobs: Sequence[Callable[[], T]], workers: int,
                 stop: threading.Event) -> list[T]:
    """Each job's value, in order, ``workers`` at a time: this thread takes jobs too (so that
    Ctrl-C still reaches a filter running here, which sets ``stop``), helpers the others.
    Whatever ends this early (Ctrl-C, a job's error) sets ``stop`` for the jobs still
    running — each passes it to its filter — and is raised here."""
    out: list[Any] = [None] * len(jobs)
    lock = threading.Lock()
    queue = iter(range(len(jobs)))

    def take() -> int | None:
        with lock:
            return next(queue, None)

    def work() -> None:
        while not stop.is_set() and (i := take()) is not None:
            out[i] = jobs[i]()

    helpers = [Beside(work) for _ in range(max(0, min(workers, len(jobs)) - 1))]
    try:
        work()
        for h in helpers:
            h.result()
    except BaseException:
        stop.set()
        raise
    if stop.is_set():  # stopped from outside while no filter ran here
        raise KeyboardInterrupt
    return out
