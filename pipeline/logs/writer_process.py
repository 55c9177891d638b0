"""The file sinks of a run, each in a process of its own.

The tracker's compiled loop releases the GIL, so a writer *thread* could write one block while
the next is tracked; but on a machine whose two cores are not two whole cores, a thread of the
tracker's own process doing the writing slows the tracker down by 1.3 to 1.8 times, while the
same writing in another process leaves it at full speed (``bench/bench_logging.py`` measures
both sides; ``docs/performance.md``). So the MCAP and Rerun sinks of a run live in writer
processes, one per file, which write a block side by side: :class:`ProcessSinks` is the one
sink the driver sees, and hands each call (``on_start``, ``on_steps``, ``on_finish``) to every
process at once and waits for all their answers, in the driver's writer thread, which waits
without holding the GIL.

A writer process runs :data:`WRITER_NICE` steps below its parent's priority: the tracker comes
first, and a block waits for the writer rather than the tracker for the block (while the
writers of a run and its tracker want more cores than there are, that takes 5-10 % off the
median wall time of a logged run in ``bench/bench_logging.py`` on a 2-core machine).

A writer process (``python -m pipeline.logs.writer_process``) serves one run at a time and is
kept for the next run of the same process (starting one costs its imports, about a second), so
a worker that tracks many drives starts one per file. It ends when its parent does: it exits at the end
of its pipe. It ignores SIGINT and SIGTERM (Ctrl-C in a terminal reaches the whole process
group): the run's own process decides, and finishes the files through it (status
``interrupted``). When the run's process dies without a word (``kill -9``), the writer sees the
end of its pipe and exits without finishing the files, which then hold every block written
before, as a killed run leaves them (``python -m pipeline.logs repair`` completes them).

What the libraries of a writer process say on its standard error (Rerun's and the Foxglove SDK's
own messages, Python's warnings) goes, run by run, to a file beside the run's file
(``run.mcap.log``, ``run.rrd.log``; removed when empty), not to the terminal: a failing disk
makes them write a line per message, and the run's own error already names the problem. What
they say between two runs goes to the last run's file.
"""

from __future__ import annotations

import atexit
import os
import pickle
import signal
import socket
import subprocess
import sys
import threading
from collections.abc import Sequence
from multiprocessing.connection import Connection
from multiprocessing.reduction import ForkingPickler
from pathlib import Path
from typing import Any

from mcan.drive import Drive
from mcan.tracker import TrackResult
from pipeline.logs.records import RunMeta, Sink, StepBlock

__all__ = ["ProcessSinks", "SinkSpec", "idle_pids", "serve"]

#: One sink of the writer process: its kind (``"mcap"`` or ``"rrd"``), its file and its options
#: (``McapSink(path, **options)``, ``RerunSink(path, **options)``).
SinkSpec = tuple[str, str, dict[str, Any]]
#: How long a writer process that is let go may take to exit before it is killed (s).
EXIT_TIMEOUT_S = 10.0
#: How far below its parent's priority (``os.nice``) a writer process runs.
WRITER_NICE = 10


def _pickled(op: str, arg: Any) -> memoryview:
    """The call ``(op, arg)`` as :meth:`Connection.send` pickles it, at protocol 5 (a numpy
    array's data goes into the pickle in one copy instead of two)."""
    return ForkingPickler.dumps((op, arg), protocol=pickle.HIGHEST_PROTOCOL)


class _Writer:
    """A writer process and the parent's end of its pipe."""

    def __init__(self) -> None:
        ours, theirs = socket.socketpair()
        try:
            self.proc = subprocess.Popen([sys.executable, "-m", "pipeline.logs.writer_process", str(theirs.fileno())],
                                         pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL)
        finally:
            theirs.close()
        self.conn = Connection(ours.detach())

    def call(self, op: str, arg: Any) -> Any:
        """Send ``(op, arg)`` and return the answer; the process's error is raised here."""
        self.send(op, arg)
        return self.answer(op)

    def send(self, op: str, arg: Any) -> None:
        """Send ``(op, arg)``; :meth:`answer` waits for what it gives."""
        self.send_pickled(op, _pickled(op, arg))

    def send_pickled(self, op: str, message: bytes | memoryview) -> None:
        """Send a call ``op`` already pickled (:func:`_pickled`: what :meth:`Connection.recv`
        unpickles), so that one block pickled once goes to every writer."""
        try:
            self.conn.send_bytes(message)
        except OSError as exc:
            raise self._ended(op, exc) from exc

    def answer(self, op: str) -> Any:
        """The answer to the call ``op`` sent last; the process's error is raised here."""
        try:
            status, value = self.conn.recv()
        except (EOFError, OSError) as exc:
            raise self._ended(op, exc) from exc
        if status == "error":
            raise value
        return value

    def _ended(self, op: str, exc: BaseException) -> RuntimeError:
        code = self.proc.poll()
        return RuntimeError(f"logs: the writer process (pid {self.proc.pid}) ended"
                            f"{'' if code is None else f' with exit code {code}'} during {op}: {exc!r}")

    def close(self) -> None:
        """Let the process go: it exits at the end of its pipe (killed by its PID if it does not)."""
        self.conn.close()
        try:
            self.proc.wait(timeout=EXIT_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


_IDLE: list[_Writer] = []
_LOCK = threading.Lock()


def _acquire() -> _Writer:
    """An idle writer process that is still alive, or a new one."""
    with _LOCK:
        while _IDLE:
            w = _IDLE.pop()
            if w.proc.poll() is None:
                return w
            w.close()
    return _Writer()


def idle_pids() -> list[int]:
    """PIDs of the writer processes kept for the next run (alive or not yet reaped)."""
    with _LOCK:
        return [w.proc.pid for w in _IDLE]


def _release(w: _Writer) -> None:
    with _LOCK:
        _IDLE.append(w)


@atexit.register
def _close_idle() -> None:
    with _LOCK:
        idle = list(_IDLE)
        _IDLE.clear()
    for w in idle:
        w.close()


def _portable(error: BaseException | None) -> tuple[bool, str, str, int | None] | None:
    """What the sinks record of ``error`` (:func:`pipeline.logs.records.error_status`): whether it
    is an interruption, its type's name, its message and its step; sent instead of the exception,
    which need not pickle."""
    if error is None:
        return None
    step = getattr(error, "step", None)
    step = step if isinstance(step, int) and not isinstance(step, bool) else None
    return isinstance(error, KeyboardInterrupt | SystemExit), type(error).__name__, str(error), step


def _rebuilt(error: tuple[bool, str, str, int | None] | None) -> BaseException | None:
    """An exception that :func:`~pipeline.logs.records.error_status` records as it recorded the
    one :func:`_portable` describes (same kind, type name, message and step)."""
    if error is None:
        return None
    interrupt, name, message, step = error
    kind: type[BaseException] = type(name, (KeyboardInterrupt if interrupt else Exception,), {"step": step})
    return kind(message)


class ProcessSinks:
    """The sinks ``specs`` of one run, each in a writer process of its own (see the module's
    doc): one sink standing for all of them. A call goes to every process at once and waits
    for all their answers, then raises the first error."""

    def __init__(self, specs: Sequence[SinkSpec]) -> None:
        self.specs = list(specs)
        self._writers: list[_Writer] = []

    def _all(self, writers: Sequence[_Writer], op: str, args: Sequence[Any],
             ) -> tuple[list[Any], list[tuple[_Writer, BaseException]]]:
        """Send ``op`` with ``args[i]`` to writer ``i``, then collect the answers: the values
        of those that answered, and ``(writer, error)`` of those that raised."""
        sent = []
        failed: list[tuple[_Writer, BaseException]] = []
        pickled: dict[int, bytes | memoryview] = {}  # the same argument is pickled once for all writers
        for w, arg in zip(writers, args, strict=True):
            try:
                if id(arg) not in pickled:
                    pickled[id(arg)] = _pickled(op, arg)
                w.send_pickled(op, pickled[id(arg)])
                sent.append(w)
            except RuntimeError as exc:
                failed.append((w, exc))
        values = []
        for w in sent:
            try:
                values.append(w.answer(op))
            except Exception as exc:  # every answer is read, so that each pipe stays in step
                failed.append((w, exc))
        return values, failed

    def on_start(self, meta: RunMeta, drive: Drive) -> None:
        writers = [_acquire() for _ in self.specs]
        _, failed = self._all(writers, "start", [([spec], meta, drive) for spec in self.specs])
        if failed:
            bad = {id(w) for w, _ in failed}
            for w in writers:
                if id(w) in bad:
                    w.close()
                else:
                    self._abandon(w, failed[0][1])
            raise failed[0][1]
        self._writers = writers

    def _abandon(self, w: _Writer, error: BaseException) -> None:
        """Finish a writer's files as failed with ``error`` (another sink could not start)."""
        try:
            w.call("finish", (None, _portable(error)))
        except Exception:  # the start's error is the one raised
            w.close()
            return
        _release(w)

    def on_steps(self, block: StepBlock) -> None:
        if self._writers:
            _, failed = self._all(self._writers, "steps", [block] * len(self._writers))
            if failed:
                raise failed[0][1]

    def on_finish(self, result: TrackResult | None, error: BaseException | None = None) -> None:
        problems = self._end("finish", (result, _portable(error)))
        if problems:
            raise problems[0]

    def on_last(self, block: StepBlock | None, result: TrackResult | None,
                error: BaseException | None = None) -> list[BaseException]:
        """Write the run's last ``block`` (``None``: none) and finish the files, in one call to
        each writer (so that a writer that has written the block goes on to its finish without
        waiting for the others); a file whose block fails is finished with that error. Returns
        what went wrong (the writers' errors first), raising nothing."""
        return self._end("last", (block, result, _portable(error)))

    def _end(self, op: str, arg: Any) -> list[BaseException]:
        """Send the run's last call ``op`` to every writer, let each go (back to the idle ones, or
        closed when it failed), and return the errors: the writers' own, then what their sinks raised."""
        writers, self._writers = self._writers, []
        if not writers:
            return []
        problems, failed = self._all(writers, op, [arg] * len(writers))
        bad = {id(w) for w, _ in failed}
        for w in writers:
            if id(w) in bad:
                w.close()
            else:
                _release(w)
        return [exc for _, exc in failed] + [p for found in problems for p in found]


# --------------------------------------------------------------------------------------------
# the writer process
# --------------------------------------------------------------------------------------------
def _make(spec: SinkSpec) -> Sink:
    kind, path, options = spec
    if kind == "mcap":
        from pipeline.logs.mcap_sink import McapSink

        return McapSink(Path(path), **options)
    if kind == "rrd":
        from pipeline.logs.rerun_sink import RerunSink

        return RerunSink(Path(path), **options)
    raise ValueError(f"logs: unknown sink kind {kind!r}")


def _gone() -> None:
    """The parent is gone: exit at once, leaving the files as a killed run leaves them (a sink
    dropped on the way out would finish its file)."""
    _STDERR.done()
    os._exit(0)


def _sendable(error: BaseException) -> BaseException:
    """``error``, or a ``RuntimeError`` naming it when it does not pickle (and unpickle)."""
    try:
        pickle.loads(pickle.dumps(error))
    except Exception:  # any error of a third-party exception's pickling
        return RuntimeError(f"{type(error).__name__}: {error}")
    return error


def _answer(conn: Connection, value: Any = None, error: BaseException | None = None) -> None:
    """Send the answer (an error as :func:`_sendable` makes it)."""
    if error is not None:
        error = _sendable(error)
    try:
        conn.send(("ok", value) if error is None else ("error", error))
    except OSError:
        _gone()


def _last(sinks: Sequence[Sink], block: StepBlock | None, result: TrackResult | None,
          error: BaseException | None) -> list[BaseException]:
    """Write the last ``block`` (if any) with every sink and finish it with the run's ``result``
    and ``error`` (or the block's error, when writing it failed and the run had none); what
    they raised."""
    problems: list[BaseException] = []
    for sink in sinks:
        own = error
        try:
            if block is not None and len(block):
                sink.on_steps(block)
        except Exception as exc:  # the file is finished all the same; the caller gets the problem
            problems.append(exc)
            own = own if own is not None else exc
        try:
            sink.on_finish(result, own)
        except Exception as exc:  # each sink is finished; the caller gets every problem
            problems.append(exc)
    return problems


class _Stderr:
    """Standard error (file descriptor 2, where Rust code writes too) sent to a file per run.

    It stays on the last run's file after the run (Rerun's writer threads may still speak when
    they end); a file with nothing in it is removed when its run is finished."""

    def __init__(self) -> None:
        self.path: Path | None = None

    def to(self, path: Path) -> None:
        """Write standard error to ``path`` (truncated) from now on; where it cannot be opened,
        standard error stays where it was."""
        self.done()
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        except OSError:
            return
        sys.stderr.flush()
        os.dup2(fd, 2)
        os.close(fd)
        self.path = path

    def done(self) -> None:
        """The run is finished: its file is removed when nothing was written to it (what is
        said later is then lost)."""
        if self.path is None:
            return
        sys.stderr.flush()
        try:
            if self.path.stat().st_size == 0:
                self.path.unlink()
        except OSError:  # gone already, or its folder: nothing to remove
            pass
        self.path = None


_STDERR = _Stderr()  # this process's standard error, while it serves


def serve(conn: Connection) -> None:
    """Run the sinks of one run after another as the parent asks; exit at the end of the pipe."""
    sinks: list[Sink] = []
    stderr = _STDERR
    while True:
        try:
            op, arg = conn.recv()
        except (EOFError, OSError):
            _gone()
        try:
            if op == "start":
                specs, meta, drive = arg
                sinks = []
                stderr.to(Path(specs[0][1] + ".log"))
                try:
                    for spec in specs:
                        sink = _make(spec)
                        sink.on_start(meta, drive)
                        sinks.append(sink)
                except BaseException as exc:
                    _last(sinks, None, None, exc)
                    sinks = []
                    stderr.done()
                    raise
                _answer(conn)
            elif op == "steps":
                for sink in sinks:
                    sink.on_steps(arg)
                _answer(conn)
            elif op in ("finish", "last"):
                block, (result, error) = (arg[0], arg[1:]) if op == "last" else (None, arg)
                done, sinks = sinks, []
                problems = _last(done, block, result, _rebuilt(error))
                stderr.done()
                _answer(conn, [_sendable(p) for p in problems])
                del done  # the finished sinks go once the run has its answer (Rerun's stream cleans up then)
            else:
                raise ValueError(f"logs: unknown writer call {op!r}")
        except Exception as exc:  # handed to the parent, which ends the run with it
            _answer(conn, error=exc)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m pipeline.logs.writer_process FD``: serve the parent at the socket ``FD``."""
    args = list(sys.argv[1:] if argv is None else argv)
    for sig in (signal.SIGINT, signal.SIGTERM):  # the run's own process stops the run and finishes the files
        signal.signal(sig, signal.SIG_IGN)
    conn = Connection(int(args[0]))
    os.nice(WRITER_NICE)  # the tracker first: the files are written behind it
    try:
        serve(conn)
    finally:
        conn.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
