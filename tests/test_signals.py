"""Stop signals: a Ctrl-C or SIGTERM that lands inside numba's compiler callback is not lost."""

from __future__ import annotations

import os
import signal
import sys
import time
from pathlib import Path
from types import FrameType

import llvmlite
import pytest

from pipeline.errors import Interrupted, Terminated, in_compiler_callback, install_stop_handlers, raise_stop

LLVMLITE_FILE = str(Path(llvmlite.__file__).parent / "binding" / "executionengine.py")


def _frame_in(filename: str) -> FrameType:
    """A real frame whose code comes from ``filename`` (as when ctypes calls back into llvmlite)."""
    scope: dict[str, object] = {"sys": sys}
    exec(compile("frame = sys._getframe()", filename, "exec"), scope)  # a frame of that file
    frame = scope["frame"]
    assert isinstance(frame, FrameType)
    return frame


def test_a_frame_of_llvmlite_is_a_compiler_callback_and_one_of_ours_is_not() -> None:
    assert in_compiler_callback(_frame_in(LLVMLITE_FILE))
    assert not in_compiler_callback(sys._getframe())
    assert not in_compiler_callback(None)


@pytest.mark.parametrize(("sig", "exc"), [(signal.SIGTERM, Terminated), (signal.SIGINT, Interrupted)])
def test_a_signal_in_a_compiler_callback_comes_again_and_then_stops_the_run(sig: signal.Signals,
                                                                           exc: type[BaseException]) -> None:
    got: list[int] = []
    before = signal.signal(sig, lambda signum, frame: got.append(signum))
    try:
        raise_stop(sig, _frame_in(LLVMLITE_FILE))  # returns: no exception can leave the callback
        deadline = time.monotonic() + 5.0
        while not got and time.monotonic() < deadline:
            time.sleep(0.01)
        assert got == [sig]  # delivered again, to whatever handles it once the callback returned
        with pytest.raises(exc):
            raise_stop(sig, sys._getframe())
    finally:
        signal.signal(sig, before)


def test_install_keeps_an_ignored_ctrl_c_ignored() -> None:
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        install_stop_handlers()
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
        assert signal.getsignal(signal.SIGTERM) is raise_stop
        os.kill(os.getpid(), signal.SIGINT)  # ignored: nothing happens
        time.sleep(0.01)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        install_stop_handlers()
        assert signal.getsignal(signal.SIGINT) is raise_stop
    finally:
        for s, h in saved.items():
            signal.signal(s, h)
