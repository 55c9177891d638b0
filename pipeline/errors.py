"""The pipeline's own errors: a stage that cannot run, a run that cannot count, a stop."""

from __future__ import annotations

import os
import signal
import threading
from types import FrameType

#: The signals that stop a run: Ctrl-C and SIGTERM, handled alike (files finished, status
#: ``interrupted``).
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
#: Seconds after which a stop signal that landed in a compiler callback is delivered again.
REDELIVER_S = 0.05


class StageError(RuntimeError):
    """A stage cannot run: missing inputs, bad data location; the message names what and where."""


class RunFailed(StageError):
    """The stages ran but the run cannot count as a success (e.g. its objective is not finite)."""


class Interrupted(KeyboardInterrupt):
    """The run was stopped by the user (Ctrl-C)."""


class Terminated(Interrupted):
    """The run was stopped by SIGTERM; handled like Ctrl-C (files finished, status ``interrupted``)."""


def in_compiler_callback(frame: FrameType | None) -> bool:
    """Whether ``frame`` runs inside a C callback of numba's compiler (llvmlite's object cache).

    An exception raised there cannot leave the callback: ctypes prints it ("Exception ignored
    ...", with a traceback) and the compilation goes on as if no signal had come.
    """
    while frame is not None:
        if f"{os.sep}llvmlite{os.sep}" in frame.f_code.co_filename:
            return True
        frame = frame.f_back
    return False


def stop_exception(signum: int) -> KeyboardInterrupt:
    """The exception a stop signal ends a run with: :class:`Terminated` or :class:`Interrupted`."""
    if signum == signal.SIGTERM:
        return Terminated("terminated (SIGTERM)")
    return Interrupted("interrupted by the user (Ctrl-C)")


def deferred_in_callback(signum: int, frame: FrameType | None) -> bool:
    """If the signal landed in a compiler callback, send it again shortly (once the callback
    has returned) and return ``True``: the handler must then return without raising."""
    if not in_compiler_callback(frame):
        return False
    threading.Timer(REDELIVER_S, os.kill, (os.getpid(), signum)).start()
    return True


def raise_stop(signum: int, frame: FrameType | None) -> None:
    """Signal handler: end the run with :func:`stop_exception` (later, outside a compiler callback)."""
    if not deferred_in_callback(signum, frame):
        raise stop_exception(signum)


def install_stop_handlers() -> None:
    """Make SIGTERM end the run like Ctrl-C (:func:`raise_stop`), and Ctrl-C itself never raise
    inside a compiler callback. A Ctrl-C the parent set to be ignored stays ignored."""
    signal.signal(signal.SIGTERM, raise_stop)
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        signal.signal(signal.SIGINT, raise_stop)
