"""The sinks' own thread: the tracker tracks the next block while the last one is written.

The tracker's compiled loop releases the GIL (``nogil``), so on a machine with a core to
spare the writing costs little wall time. At most one job is in flight: :meth:`SinkThread.submit`
waits until the previous block is written, so the files are never more than the block being
written and the block being tracked behind. A sink's error stops the writing (later jobs are
skipped) and is raised in the caller's thread by the next :meth:`~SinkThread.submit` or
:meth:`~SinkThread.check`. Signals are only ever handled in the main thread, so a Ctrl-C
cannot land inside a record.
"""

from __future__ import annotations

import contextlib
import queue
import sys
import threading
from collections.abc import Callable, Iterator, Sequence

from pipeline.logs.records import Sink

__all__ = ["SWITCH_INTERVAL_S", "SinkThread", "switch_interval"]

#: The interpreter's thread switch interval while a run is logged (s; Python's default is
#: 0.005). The tracker thread holds the GIL only between two compiled calls; a short interval
#: lets it take the GIL back from the writer at once instead of waiting up to 5 ms per block.
SWITCH_INTERVAL_S = 0.0005

Job = Callable[[], None]


@contextlib.contextmanager
def switch_interval(seconds: float = SWITCH_INTERVAL_S) -> Iterator[None]:
    """Set :func:`sys.setswitchinterval` for the block (restored afterwards; never raised)."""
    before = sys.getswitchinterval()
    sys.setswitchinterval(min(before, seconds))
    try:
        yield
    finally:
        sys.setswitchinterval(before)


class SinkThread:
    """Runs jobs for ``sinks`` in a daemon thread, one at a time and in order.

    Attributes
    ----------
    started:
        The sinks whose ``on_start`` has returned (only these are finished).
    error:
        The first exception a job raised, if any.
    """

    def __init__(self, sinks: Sequence[Sink]) -> None:
        self.sinks = list(sinks)
        self.started: list[Sink] = []
        self.error: BaseException | None = None
        self._raised = False
        self._jobs: queue.SimpleQueue[Job | None] = queue.SimpleQueue()
        self._idle = threading.Event()
        self._idle.set()
        self._thread = threading.Thread(target=self._loop, name="mcan-logs", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            try:
                if self.error is None:
                    job()
            except BaseException as exc:  # handed to the caller's thread by check()
                self.error = exc
            finally:
                self._idle.set()

    def check(self) -> None:
        """Raise the job error, once (the caller then finishes the run)."""
        if self.error is not None and not self._raised:
            self._raised = True
            raise self.error

    @property
    def idle(self) -> bool:
        """Whether no job is in flight."""
        return self._idle.is_set()

    def wait(self) -> None:
        """Block until the job in flight is done."""
        self._idle.wait()

    def submit(self, job: Job) -> None:
        """Wait for the job in flight, raise its error if it failed, then start ``job``."""
        self.wait()
        self.check()
        self._idle.clear()
        self._jobs.put(job)

    def start_sinks(self, start: Callable[[Sink], None]) -> None:
        """Submit ``start(sink)`` for every sink, in order; each that returns joins :attr:`started`."""

        def job() -> None:
            for sink in self.sinks:
                start(sink)
                self.started.append(sink)

        self.submit(job)

    def each(self, call: Callable[[Sink], None]) -> None:
        """Submit ``call(sink)`` for every started sink, in order."""

        def job() -> None:
            for sink in self.started:
                call(sink)

        self.submit(job)

    def stop(self) -> None:
        """Let the job in flight end and stop the thread (the sinks stay open)."""
        self.wait()
        self._jobs.put(None)
        self._thread.join()
