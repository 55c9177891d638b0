"""Crash safety: kill -9 mid-run then `python -m pipeline.logs repair`; SIGTERM and Ctrl-C mid-write."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import numpy as np
import psutil
import pytest
from conftest import release
from test_logs_mcap import read_mcap, steps_of

from mcan.drive import Drive
from mcan.tracker import Tracker, TrackerConfig
from pipeline.logs import LogSettings, signals_deferred, track_with_logs
from pipeline.logs.mcap_sink import McapSink
from pipeline.logs.repair import rerun_cli

pytest.importorskip("rerun")
from rerun.chunk import RrdReader

ROOT = Path(__file__).resolve().parents[1]

CHILD = textwrap.dedent("""
    import signal, sys, time
    import numpy as np
    from mcan.drive import Drive
    from mcan.tracker import Tracker, TrackerConfig
    from pipeline.logs import LogSettings, track_with_logs

    class Terminated(KeyboardInterrupt):
        pass

    def on_term(signum, frame):
        raise Terminated("SIGTERM")

    signal.signal(signal.SIGTERM, on_term)   # what the entry point does

    class Reporter:                          # after the real sinks: says what they have written
        def on_start(self, meta, drive): pass
        def on_snapshot(self, snap, tracker): pass
        def on_steps(self, block):  # listed last: the real sinks have written the block
            print("written", int(block.steps[-1]), flush=True)
            time.sleep(0.25)  # longer than the Rerun sink's flush interval
        def on_finish(self, result, error=None): pass

    rng = np.random.default_rng(0)
    n = 40_000
    d = Drive.from_velocities(np.abs(rng.normal(1.0, 0.5, n)), rng.normal(0, 0.03, n), dt=0.1, name="long/0")
    tr = Tracker(TrackerConfig.multiscale(size=32), x0=d.x[0], y0=d.y[0], heading0=d.heading[0])
    from pipeline.logs.driver import _make_sinks
    out = sys.argv[1]
    from pathlib import Path
    sinks = [*_make_sinks(Path(out), LogSettings()), Reporter()]
    track_with_logs(tr, d, out, LogSettings(), run_meta={"model": "multi"}, sinks=sinks)
    print("finished", flush=True)
""")


def _env(tmp: Path) -> dict[str, str]:
    return {**os.environ, "HOME": str(tmp / "home")}  # rerun's CLI keeps its settings under $HOME


def _start(tmp: Path, out: Path) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-c", CHILD, str(out)], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=_env(tmp))


def _wait_blocks(proc: subprocess.Popen[str], n: int) -> int:
    assert proc.stdout is not None
    last = -1
    for _ in range(n):
        line = proc.stdout.readline()
        assert line.startswith("written"), (line, proc.stderr.read() if proc.stderr else "")
        last = int(line.split()[1])
    return last


def _rrd_steps(path: Path) -> tuple[list[int], str]:
    reader = RrdReader(str(path))
    store = reader.stream().collect()
    steps = store.reader(index="step", contents="/series").to_arrow_table().column("step").to_pylist()
    run = store.reader(index=None, contents="/run").to_arrow_table().column("/run:TextDocument:text").to_pylist()
    return steps, run[0][0]


def _verify(path: Path, tmp: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([rerun_cli(), "rrd", "verify", str(path)], capture_output=True, text=True, env=_env(tmp),
                          check=False)


@pytest.mark.parametrize("delay", [0.0, 0.03])
def test_kill_9_then_repair(tmp_path: Path, delay: float) -> None:
    out = tmp_path / "run" / "logs" / "multi" / "long_0"
    proc = _start(tmp_path, out)
    try:
        written = _wait_blocks(proc, 3)
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
    finally:
        if proc.poll() is None and proc.returncode is None:
            proc.send_signal(signal.SIGKILL)
        proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    assert _verify(out / "run.rrd", tmp_path).returncode != 0  # no footer yet
    # the run's record, and files a worker killed before its first record left behind
    run_dir = tmp_path / "run"
    dead = {"status": "running", "pid": proc.pid, "host": os.uname().nodename, "pid_started": 1.0}
    (run_dir / "status.json").write_text(json.dumps(dead))
    (run_dir / "logs" / "multi" / "empty_0").mkdir()
    (run_dir / "logs" / "multi" / "empty_0" / "run.mcap").write_bytes(b"")
    (run_dir / "logs" / "multi" / "empty_0" / "run.rrd").write_bytes(b"")
    (run_dir / "logs" / "multi" / "garbage_0").mkdir()
    (run_dir / "logs" / "multi" / "garbage_0" / "run.mcap").write_bytes(b"not an mcap file at all")
    live = {**dead, "pid": os.getpid(), "pid_started": psutil.Process().create_time()}
    (run_dir / "status.json").write_text(json.dumps(live))
    busy = subprocess.run([sys.executable, "-m", "pipeline.logs", "repair", str(run_dir)], cwd=ROOT,
                          capture_output=True, text=True, env=_env(tmp_path), check=False)
    assert busy.returncode == 2 and "its run runs (pid" in busy.stderr, busy.stderr  # a live run is left alone
    assert _verify(out / "run.rrd", tmp_path).returncode != 0
    (run_dir / "status.json").write_text(json.dumps(dead))
    rep = subprocess.run([sys.executable, "-m", "pipeline.logs", "repair", str(run_dir)], cwd=ROOT,
                         capture_output=True, text=True, env=_env(tmp_path), check=False)
    assert rep.returncode == 0, rep.stderr
    actions = [ln.split()[0] for ln in rep.stdout.splitlines()]
    assert actions.count("repaired") == 2 and actions.count("empty") == 3 and actions[-1] == "killed", rep.stdout
    assert sorted(p.name for p in run_dir.rglob("*.empty")) == ["run.mcap.empty", "run.mcap.empty", "run.rrd.empty"]
    status = json.loads((run_dir / "status.json").read_text())
    assert status["status"] == "killed" and status["repaired"] and status["error"]["type"] == "Killed"

    counts, msgs, meta, summary = read_mcap(out / "run.mcap")  # make_reader with a summary
    assert {t: len(m) for t, m in msgs.items()} == counts
    st = steps_of(msgs)["step"]
    np.testing.assert_array_equal(st, np.arange(st.size))
    assert st[-1] >= written and meta["status"]["status"] == "cut short"
    assert int(meta["status"]["steps_in_file"]) == st[-1]
    assert summary.statistics.message_count == sum(counts.values())

    assert _verify(out / "run.rrd", tmp_path).returncode == 0
    steps, run = _rrd_steps(out / "run.rrd")
    assert steps[: written + 1] == list(range(written + 1)) and "cut short" in run
    (rec,) = RrdReader(str(out / "run.rrd")).recordings()
    assert rec.recording_id.startswith("multi:long/0:")
    assert len(RrdReader(str(out / "run.rrd")).blueprints()) == 1  # the layout survives

    again = subprocess.run([sys.executable, "-m", "pipeline.logs", "repair", str(tmp_path / "run")], cwd=ROOT,
                           capture_output=True, text=True, env=_env(tmp_path), check=False)
    assert again.returncode == 0 and [ln.split()[0] for ln in again.stdout.splitlines()] == ["complete"] * 2, \
        again.stdout


def test_sigterm_finishes_the_files(tmp_path: Path) -> None:
    out = tmp_path / "logs"
    proc = _start(tmp_path, out)
    try:
        written = _wait_blocks(proc, 2)
        proc.send_signal(signal.SIGTERM)
    finally:
        _, err = proc.communicate(timeout=60)
    assert proc.returncode != 0 and "Terminated" in err
    counts, msgs, meta, _ = read_mcap(out / "run.mcap")  # complete without a repair
    assert {t: len(m) for t, m in msgs.items()} == counts
    assert meta["status"]["status"] == "interrupted" and meta["status"]["error_type"] == "Terminated"
    assert steps_of(msgs)["step"][-1] >= written
    assert _verify(out / "run.rrd", tmp_path).returncode == 0
    steps, run = _rrd_steps(out / "run.rrd")
    assert steps[-1] >= written and "interrupted" in run


def test_signals_are_held_while_a_block_is_written() -> None:
    with pytest.raises(KeyboardInterrupt), signals_deferred():
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.01)
        reached = True  # still running: the interrupt waits for the block to end
    assert reached


class _CtrlC:
    """A sink listed before the MCAP sink that presses Ctrl-C while the block is written."""

    def on_start(self, meta: Any, drive: Any) -> None:
        pass

    def on_snapshot(self, snap: Any, tracker: Any) -> None:
        pass

    def on_steps(self, block: Any) -> None:
        if block.steps[-1] > 300:
            os.kill(os.getpid(), signal.SIGINT)

    def on_finish(self, result: Any, error: Any = None) -> None:
        pass


def test_ctrl_c_during_a_write_keeps_the_summary_true(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    d = Drive.from_velocities(np.abs(rng.normal(1.0, 0.5, 2000)), rng.normal(0, 0.03, 2000), dt=0.1, name="c/0")
    tr = Tracker(TrackerConfig.multiscale(size=32), x0=d.x[0], y0=d.y[0], heading0=d.heading[0])
    with pytest.raises(KeyboardInterrupt):
        track_with_logs(tr, d, tmp_path, LogSettings(), sinks=[_CtrlC(), McapSink(tmp_path / "run.mcap")])
    counts, msgs, meta, _ = read_mcap(tmp_path / "run.mcap")
    assert {t: len(m) for t, m in msgs.items()} == counts
    st = steps_of(msgs)["step"]
    np.testing.assert_array_equal(st, np.arange(st.size))  # the interrupted block was written whole
    assert st[-1] > 300 and meta["status"]["status"] == "interrupted"


def _stop_a_run_with_two_workers(tmp: Path, sig: signal.Signals, to_group: bool) -> tuple[subprocess.Popen[str], str,
                                                                                           Path]:
    """Start a run with two worker processes, wait until both write run logs, then send ``sig``
    (to the whole process group, as a terminal's Ctrl-C does, or to the main process only)."""
    run_dir = tmp / "run"
    # 80 km at 10 steps/s: tens of thousands of steps a drive, so the workers are mid-drive when the signal comes
    proc = subprocess.Popen([sys.executable, "-m", "pipeline", "data.n_drives=2", "data.length_km=80", "data.dt=0.1",
                             "progress=false", "tracking=off", "data.plot_map=false", "compute.n_jobs=2",
                             f"hydra.run.dir={run_dir}"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(tmp),
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and proc.poll() is None:
            if len(list(run_dir.glob("logs/*/*/run.mcap"))) >= 2:
                break
            time.sleep(0.1)
        time.sleep(0.5)
        assert proc.poll() is None, "the run ended before it could be stopped"
        os.killpg(proc.pid, sig) if to_group else proc.send_signal(sig)
        _, err = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
        release(proc)
    return proc, err, run_dir


@pytest.mark.parametrize(("sig", "to_group", "code"), [
    pytest.param(signal.SIGINT, True, 130, marks=pytest.mark.slow),  # about 40 s each; SIGTERM in the fast set
    (signal.SIGTERM, False, 143)])
def test_a_stopped_run_with_several_workers_finishes_every_file(tmp_path: Path, sig: signal.Signals, to_group: bool,
                                                               code: int) -> None:
    proc, err, run_dir = _stop_a_run_with_two_workers(tmp_path, sig, to_group)
    assert proc.returncode == code and "Traceback" not in err, err[-3000:]
    assert json.loads((run_dir / "status.json").read_text())["status"] == "interrupted"
    mcaps, rrds = sorted(run_dir.glob("logs/*/*/run.mcap")), sorted(run_dir.glob("logs/*/*/run.rrd"))
    assert len(mcaps) >= 2 and len(rrds) == len(mcaps)
    stops = []
    for path in mcaps:  # every file finished by its own writer: summary, counts and a final status
        counts, msgs, meta, _ = read_mcap(path)
        assert {t: len(m) for t, m in msgs.items()} == counts, path
        assert meta["status"]["status"] in ("ok", "interrupted"), (path, meta["status"])
        stops.append(meta["status"]["status"])
    assert "interrupted" in stops, stops  # a worker was stopped mid-drive
    for path in rrds:
        assert _verify(path, tmp_path).returncode == 0, path
        _, run = _rrd_steps(path)
        assert "interrupted" in run or "ok" in run
    assert not [p for p in psutil.process_iter(["ppid"]) if p.info["ppid"] == proc.pid]  # no worker left behind


def _killed_pair(tmp: Path, blocks: int = 6) -> Path:
    """A drive's .mcap and .rrd as a kill -9 leaves them (no summary, no footer)."""
    out = tmp / "killed" / "logs" / "multi" / "long_0"
    proc = _start(tmp, out)
    try:
        _wait_blocks(proc, blocks)
        time.sleep(1.0)  # the Rerun sink's flush: the .rrd holds several blocks
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.communicate(timeout=60)
    return out


@pytest.mark.parametrize("shorter", ["run.mcap", "run.rrd"])
def test_repair_cuts_both_files_of_a_drive_at_the_same_step(tmp_path: Path, shorter: str) -> None:
    out = _killed_pair(tmp_path)
    short = out / shorter
    short.write_bytes(short.read_bytes()[: int(short.stat().st_size * 0.6)])  # this one was cut earlier
    rep = subprocess.run([sys.executable, "-m", "pipeline.logs", "repair", str(out)], cwd=ROOT,
                         capture_output=True, text=True, env=_env(tmp_path), check=False)
    assert rep.returncode == 0, rep.stderr
    counts, msgs, meta, _ = read_mcap(out / "run.mcap")
    assert {t: len(m) for t, m in msgs.items()} == counts
    mcap_steps = steps_of(msgs)["step"]
    np.testing.assert_array_equal(mcap_steps, np.arange(mcap_steps.size))
    assert _verify(out / "run.rrd", tmp_path).returncode == 0
    rrd_steps, run = _rrd_steps(out / "run.rrd")
    assert mcap_steps[-1] > 0 and max(rrd_steps) == mcap_steps[-1], (mcap_steps[-1], max(rrd_steps), rep.stdout)
    assert int(meta["status"]["steps_in_file"]) == mcap_steps[-1] and f"steps_in_file**: {mcap_steps[-1]}" in run
    last_tick = max(t for t, _ in msgs["/path/estimate"])
    assert all(t <= last_tick for m in msgs.values() for t, _ in m)  # nothing after the cut on any topic
    assert "cut from step" in rep.stdout  # the longer file was cut, and said so
    assert len(RrdReader(str(out / "run.rrd")).blueprints()) == 1  # the layout survives the cut
