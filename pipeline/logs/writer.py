"""The sinks' own thread: the tracker tracks the next block while the last one is written.

The tracker's compiled loop releases the GIL (``nogil``), so the tracker tracks while this
thread waits for the sinks; the file sinks themselves write in a process of their own
(:mod:`pipeline.logs.writer_process`), this thread only hands them the blocks. At most one
block is in flight: :meth:`SinkThread.submit` waits until the previous block is written, so
the files are never more than the block being written and the block being tracked behind. A
sink's error stops the writing (later jobs are skipped) and is raised in the caller's thread by
the next :meth:`~SinkThread.submit` or :meth:`~SinkThread.check`. Signals are only ever handled
in the main thread, so a Ctrl-C
cannot land inside a record.
"""

from __future__ import annotations

import contextlib
import queue
import sys
import threading
from collections.abc import Callable, Iterator, Sequence

from pipeline.logs.records import Sink, StepBlock

__all__ = ["SWITCH_INTERVAL_S", "SinkThread", "switch_interval"]

#: The interpreter's thread switch interval while a run is logged (s; Python's default is
#: 0.005). The tracker thread holds the GIL only between two compiled calls; a short interval
#: lets it take the GIL back from the writer at once instead of waiting up to 5 ms per block.
SWITCH_INTERVAL_S = 0.0002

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

    The start job (:meth:`start_sinks`) does not hold up the first block: a block may be
    queued behind it, and every later block waits until the one before it is written.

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
        self._jobs: queue.SimpleQueue[tuple[Job, bool] | None] = queue.SimpleQueue()
        self._cv = threading.Condition()
        self._blocks = 0  # block jobs queued or running
        self._starting = False  # the start job is queued or running
        self._thread = threading.Thread(target=self._loop, name="mcan-logs", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while True:
            item = self._jobs.get()
            if item is None:
                return
            job, is_start = item
            try:
                if self.error is None:
                    job()
            except BaseException as exc:  # handed to the caller's thread by check()
                self.error = exc
            finally:
                with self._cv:
                    if is_start:
                        self._starting = False
                    else:
                        self._blocks -= 1
                    self._cv.notify_all()

    def check(self) -> None:
        """Raise the job error, once (the caller then finishes the run)."""
        if self.error is not None and not self._raised:
            self._raised = True
            raise self.error

    @property
    def idle(self) -> bool:
        """Whether no job is queued or running."""
        return not self._starting and self._blocks == 0

    @property
    def is_started(self) -> bool:
        """Whether the start job is done (the sinks that started are in :attr:`started`)."""
        return not self._starting

    def _wait(self, done: Callable[[], bool]) -> None:
        with self._cv:
            self._cv.wait_for(done)

    def wait(self) -> None:
        """Block until every job is done."""
        self._wait(lambda: self.idle)

    def wait_started(self) -> None:
        """Block until the start job is done."""
        self._wait(lambda: self.is_started)

    def submit(self, job: Job) -> None:
        """Wait until the block before is written, raise a job's error, then queue ``job``."""
        self._wait(lambda: self._blocks == 0)
        self.check()
        with self._cv:
            self._blocks += 1
        self._jobs.put((job, False))

    def start_sinks(self, start: Callable[[Sink], None]) -> None:
        """Queue ``start(sink)`` for every sink, in order; each that returns joins :attr:`started`."""

        def job() -> None:
            for sink in self.sinks:
                start(sink)
                self.started.append(sink)

        with self._cv:
            self._starting = True
        self._jobs.put((job, True))

    def blocks(self, make: Callable[[], StepBlock]) -> None:
        """Submit a block: ``make()`` builds it in the writer thread, then every started sink's
        ``on_steps`` writes it."""

        def job() -> None:
            block = make()
            for sink in self.started:
                sink.on_steps(block)

        self.submit(job)

    def stop(self) -> None:
        """Let the queued jobs end and stop the thread (the sinks stay open)."""
        self.wait()
        self._jobs.put(None)
        self._thread.join()
