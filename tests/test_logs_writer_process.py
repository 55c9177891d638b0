"""The file sinks in writer processes (one per file): files read back whole, the processes are
kept and replaced, errors and the run's status cross the process boundary."""

from __future__ import annotations

import os
import signal
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from capture_sink import Capture
from conftest import ROOT
from test_logs_mcap import read_mcap, steps_of

from mcan.drive import Drive
from mcan.errors import NetworkCollapseError
from mcan.tracker import RecordedRun, Tracker, TrackerConfig
from pipeline.logs import LogSettings, track_with_logs
from pipeline.logs import writer_process as wp
from pipeline.logs.repair import rrd_complete

N_STEPS = 300


@pytest.fixture(scope="module")
def drive() -> Drive:
    rng = np.random.default_rng(5)
    return Drive.from_velocities(np.abs(rng.normal(1.5, 1.0, N_STEPS)), rng.normal(0.0, 0.05, N_STEPS), dt=0.1,
                                 name="synthetic/0")


@pytest.fixture(scope="module")
def tracker(drive: Drive) -> Tracker:
    return Tracker(TrackerConfig.multiscale(size=32), x0=drive.x[0], y0=drive.y[0], heading0=drive.heading[0])


def _run(tr: Tracker, d: Drive, out: Path, **kw: Any) -> Any:
    tr.reset(x0=d.x[0], y0=d.y[0], heading0=d.heading[0])
    return track_with_logs(tr, d, out, LogSettings(snapshot_every=10), run_meta={"seed": 1, "model": "multi"}, **kw)


def _idle_pids() -> list[int]:
    return [w.proc.pid for w in wp._IDLE if w.proc.poll() is None]


def _whole(out: Path) -> np.ndarray:
    """The steps of ``out/run.mcap`` (read back with its summary) after checking both files are finished."""
    counts, msgs, meta, _ = read_mcap(out / "run.mcap")
    assert {t: len(m) for t, m in msgs.items()} == counts and meta["status"]["status"] == "ok"
    assert rrd_complete(out / "run.rrd")
    return steps_of(msgs)["step"]


def test_runs_are_written_by_a_kept_process(tracker: Tracker, drive: Drive, tmp_path: Path) -> None:
    _run(tracker, drive, tmp_path / "a")
    np.testing.assert_array_equal(_whole(tmp_path / "a"), np.arange(N_STEPS + 1))
    pids = sorted(_idle_pids())
    # each file was written by a process of its own, now idle
    assert len(set(pids)) == 2 and os.getpid() not in pids
    _run(tracker, drive, tmp_path / "b")
    np.testing.assert_array_equal(_whole(tmp_path / "b"), np.arange(N_STEPS + 1))
    assert sorted(_idle_pids()) == pids  # the same processes wrote the next run
    dead = next(w for w in wp._IDLE if w.proc.pid == pids[0])
    os.kill(pids[0], signal.SIGKILL)  # a writer that died while idle is replaced
    dead.proc.wait()
    _run(tracker, drive, tmp_path / "c")
    np.testing.assert_array_equal(_whole(tmp_path / "c"), np.arange(N_STEPS + 1))
    assert len(_idle_pids()) == 2 and pids[0] not in _idle_pids() and pids[1] in _idle_pids()


def test_the_writers_run_below_the_tracker(tracker: Tracker, drive: Drive, tmp_path: Path) -> None:
    """The tracker comes first where the run's processes want more cores than there are."""
    import psutil

    _run(tracker, drive, tmp_path / "a")
    np.testing.assert_array_equal(_whole(tmp_path / "a"), np.arange(N_STEPS + 1))
    pids = _idle_pids()
    assert len(pids) == 2
    want = min(19, os.nice(0) + wp.WRITER_NICE)  # 19: the lowest priority there is
    assert [psutil.Process(p).nice() for p in pids] == [want, want] and want > os.nice(0)


def test_the_writer_ignores_ctrl_c(tracker: Tracker, drive: Drive, tmp_path: Path) -> None:
    """Ctrl-C reaches the whole process group; the run's own process decides (here: the run goes on)."""
    _run(tracker, drive, tmp_path / "a")
    pids = sorted(_idle_pids())
    for pid in pids:
        os.kill(pid, signal.SIGINT)
        os.kill(pid, signal.SIGTERM)
    _run(tracker, drive, tmp_path / "b")
    np.testing.assert_array_equal(_whole(tmp_path / "b"), np.arange(N_STEPS + 1))
    assert len(pids) == 2 and sorted(_idle_pids()) == pids


@pytest.mark.parametrize("exc", [RuntimeError, KeyboardInterrupt])
def test_the_status_of_a_stopped_run_crosses_over(tracker: Tracker, drive: Drive, tmp_path: Path,
                                                  exc: type[BaseException]) -> None:
    cap = Capture(tracker, fail_at=120, exc=exc)
    specs: list[wp.SinkSpec] = [("mcap", str(tmp_path / "run.mcap"), {}), ("rrd", str(tmp_path / "run.rrd"), {})]
    with pytest.raises(exc, match="stop at step 120"):
        _run(tracker, drive, tmp_path, sinks=[wp.ProcessSinks(specs), cap])
    counts, msgs, meta, _ = read_mcap(tmp_path / "run.mcap")
    assert {t: len(m) for t, m in msgs.items()} == counts and steps_of(msgs)["step"][-1] == 120
    status = meta["status"]
    assert status["status"] == ("interrupted" if exc is KeyboardInterrupt else "failed")
    assert status["error_type"] == exc.__name__ and "stop at step 120" in status["error"]
    assert rrd_complete(tmp_path / "run.rrd")


def test_a_failed_step_is_recorded(tracker: Tracker, drive: Drive, tmp_path: Path,
                                   monkeypatch: pytest.MonkeyPatch) -> None:
    real = tracker.run_recorded

    def run_recorded(v: Any, w: Any, **kw: Any) -> RecordedRun:
        lo = tracker.steps_done
        if lo + len(v) <= 95:
            return real(v, w, **kw)
        part = real(v[: 95 - lo], w[: 95 - lo], **kw)
        return replace(part, error=NetworkCollapseError("the sheet[0] activity collapsed", step=95,
                                                        network="sheet[0]"))

    monkeypatch.setattr(tracker, "run_recorded", run_recorded)
    with pytest.raises(NetworkCollapseError):
        _run(tracker, drive, tmp_path)
    _, msgs, meta, _ = read_mcap(tmp_path / "run.mcap")
    assert steps_of(msgs)["step"][-1] == 95
    assert meta["status"]["failed_step"] == "95" and meta["status"]["error_type"] == "NetworkCollapseError"


def test_a_sink_that_cannot_open_its_file_fails_the_run(tracker: Tracker, drive: Drive, tmp_path: Path) -> None:
    (tmp_path / "run.mcap").mkdir()  # the MCAP cannot be written there
    with pytest.raises(Exception, match=r"run\.mcap|[Ii]s a directory") as info:
        _run(tracker, drive, tmp_path)
    assert not isinstance(info.value, AssertionError)
    assert not (tmp_path / "run.rrd").exists() or rrd_complete(tmp_path / "run.rrd")
    _run(tracker, drive, tmp_path / "next")  # the next run is written all the same
    np.testing.assert_array_equal(_whole(tmp_path / "next"), np.arange(N_STEPS + 1))


def test_what_a_writer_process_says_goes_to_a_file_beside_the_run(tmp_path: Path) -> None:
    """Standard error of a writer process (file descriptor 2, where Rerun's and the Foxglove
    SDK's Rust code write) goes to ``<file>.log`` for the run, and stays there until the next run;
    a run that said nothing leaves no file (run in a process of its own: it moves descriptor 2)."""
    import subprocess
    import sys

    code = f"""
import os, sys, warnings
from pathlib import Path
from pipeline.logs.writer_process import _Stderr
err = _Stderr()
err.to(Path({str(tmp_path / "a.rrd.log")!r}))
os.write(2, b"from rust\\n")
warnings.warn("from python")
err.done()
os.write(2, b"late\\n")
err.to(Path({str(tmp_path / "b.rrd.log")!r}))
err.done()
os.write(2, b"lost\\n")
"""
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    said = (tmp_path / "a.rrd.log").read_text()
    assert "from rust" in said and "from python" in said and "late" in said and "lost" not in said
    assert not (tmp_path / "b.rrd.log").exists()  # nothing said: no file
    assert res.stderr == ""  # nothing reached the terminal


def test_the_last_block_and_the_finish_go_in_one_call() -> None:
    """A writer writes the run's last block and finishes its file in one call (``on_last``); a
    file whose last block fails is finished with that error, and both problems are returned."""

    class Sink:
        def __init__(self, fail: bool) -> None:
            self.fail, self.calls = fail, []

        def on_steps(self, block: Any) -> None:
            self.calls.append(("steps", len(block)))
            if self.fail:
                raise OSError("disk full")

        def on_finish(self, result: Any, error: BaseException | None = None) -> None:
            self.calls.append(("finish", error))

    block = type("Block", (), {"__len__": lambda self: 3})()  # three steps
    good, bad = Sink(False), Sink(True)
    problems = wp._last([good, bad], block, None, None)
    assert good.calls == [("steps", 3), ("finish", None)]
    assert bad.calls[0] == ("steps", 3) and isinstance(bad.calls[1][1], OSError)  # finished with the block's error
    assert [type(p) for p in problems] == [OSError]
    run_error = KeyboardInterrupt("stop")
    assert wp._last([bad], block, None, run_error) and bad.calls[-1] == ("finish", run_error)  # the run's error first
    assert wp._last([good], None, None, None) == [] and good.calls[-1] == ("finish", None)  # no last block
