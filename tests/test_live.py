"""Live viewing: ``logs.live=true`` streams the Rerun recordings to a real Rerun gRPC server, and
``python -m pipeline.live`` serves a replay over Foxglove's WebSocket protocol to a real client.

Every server and tool runs as a process of its own on 127.0.0.1 and is stopped by its PID.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

ROOT = Path(__file__).resolve().parents[1]
N_ROWS = 181  # odometry samples: 180 steps


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait_listening(port: int, proc: subprocess.Popen[Any], timeout_s: float = 30.0) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise AssertionError(f"the server exited with {proc.returncode}")
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            return
        except OSError:
            time.sleep(0.1)
    raise AssertionError(f"nothing listens on 127.0.0.1:{port} after {timeout_s} s")


def _stop(proc: subprocess.Popen[Any], sig: int = signal.SIGTERM, timeout_s: float = 20.0) -> int:
    """Send ``sig`` to ``proc`` (by its PID) and wait for it; kill it if it does not end."""
    if proc.poll() is None:
        os.kill(proc.pid, sig)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(5)
    return int(proc.returncode)


def _odometry_csv(path: Path) -> Path:
    """A small odometry table (t, v, w): 18 s at 10 Hz, a gentle S-curve at 4-6 m/s."""
    t = np.arange(N_ROWS) * 0.1
    pd.DataFrame({"t": t, "v": 5.0 + np.sin(t / 3.0), "w": 0.15 * np.sin(t / 4.0)}).to_csv(path, index=False)
    return path


# ------------------------------------------------------------------------------------------
# logs.live: a pipeline run streams its recordings to a Rerun viewer
# ------------------------------------------------------------------------------------------
@pytest.fixture
def rerun_server(tmp_path: Path) -> Iterator[tuple[str, Path]]:
    """Rerun's own gRPC server (the ``rerun`` binary, no window), saving what it receives."""
    import rerun_cli

    binary = Path(rerun_cli.__file__).with_name("rerun")  # the binary itself: its PID is the server's
    port = _free_port()
    received = tmp_path / "received.rrd"
    with (tmp_path / "rerun_server.log").open("w") as log:
        proc = subprocess.Popen([str(binary), "--bind", "127.0.0.1", "--port", str(port), "--save", str(received)],
                                stdout=log, stderr=subprocess.STDOUT)
    try:
        _wait_listening(port, proc)
        yield f"rerun+http://127.0.0.1:{port}/proxy", received
    finally:
        _stop(proc)


def _pipeline(*args: str, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "pipeline", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, check=False)


def _steps(chunks: Any) -> dict[str, list[int]]:
    """The ``step`` values of each entity in a stream of chunks."""
    out: dict[str, list[int]] = {}
    for chunk in chunks:
        batch = chunk.to_record_batch()
        steps = out.setdefault(str(chunk.entity_path), [])
        if "step" in batch.schema.names:
            steps += [int(s) for s in batch.column("step").to_pylist()]
    return out


def _received(path: Path) -> dict[tuple[str, str], dict[str, list[int]]]:
    """Per recording received (application id, recording id), the ``step`` values of each entity."""
    from rerun.chunk import RrdReader

    with warnings.catch_warnings():  # a stream saved by the server has no footer (read as a stream)
        warnings.filterwarnings("ignore", message="RRD file has no footer")
        reader = RrdReader(str(path))
        return {(e.application_id, e.recording_id): _steps(reader.stream(store=e)) for e in reader.recordings()}


def _file_steps(path: Path) -> tuple[str, dict[str, list[int]]]:
    """A run's own ``.rrd``: its recording id and the ``step`` values of each entity."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    (entry,) = reader.recordings()
    return entry.recording_id, _steps(reader.stream(store=entry))


TINY_RUN = ["tracking=off", "progress=false", "stages=[generate,track]", "data=csv", "logs=light"]


@pytest.mark.slow
def test_live_run_reaches_the_viewer(tmp_path: Path, rerun_server: tuple[str, Path]) -> None:
    """Two models on two workers: the viewer receives both recordings whole, and the .rrd files
    are written as without live."""
    url, received = rerun_server
    csv = _odometry_csv(tmp_path / "odom.csv")
    run_dir = tmp_path / "run"
    out = _pipeline(*TINY_RUN, f"data.file={csv}", "model=both", "model.trackers.multi.size=32",
                    "model.trackers.single.size=48", "compute.n_jobs=2", "logs.live=true",
                    f"logs.live_url={url}", f"hydra.run.dir={run_dir}")
    assert out.returncode == 0, out.stderr[-3000:]
    assert "live viewer was lost" not in out.stderr
    got = _received(received)
    n_steps = N_ROWS - 1
    apps = sorted(app for app, _ in got)
    assert apps == ["mcan_multi", "mcan_single"], got.keys()  # one recording per model and drive
    for (app, rid), ents in got.items():
        model = app.removeprefix("mcan_")
        files = list((run_dir / "logs" / model).glob("*/run.rrd"))
        assert len(files) == 1
        file_rid, in_file = _file_steps(files[0])
        assert file_rid == rid  # the same recording as the file's
        for ent in ("/world/view/position", "/series", "/run", "/world/view/truth/path", "/events"):
            assert ent in ents, (app, ent, sorted(ents))
        assert sorted(ents["/world/view/position"]) == list(range(n_steps + 1)), app  # every step, once
        assert sorted(ents["/series"]) == list(range(n_steps + 1))
        for ent, steps in in_file.items():  # the viewer got what the file holds
            assert sorted(ents.get(ent, [])) == sorted(steps), (app, ent)
    assert len({rid for _, rid in got}) == 2


def test_unanswered_live_url_is_one_line_before_any_stage(tmp_path: Path) -> None:
    port = _free_port()  # nothing listens there
    run_dir = tmp_path / "run"
    out = _pipeline(*TINY_RUN, f"data.file={_odometry_csv(tmp_path / 'odom.csv')}", "model=multiscale",
                    "model.trackers.multi.size=32", "logs.live=true", f"logs.live_url=rerun+http://127.0.0.1:{port}/proxy",
                    f"hydra.run.dir={run_dir}", timeout=120)
    assert out.returncode == 2, out.stderr[-2000:]
    lines = [ln for ln in out.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, out.stderr
    assert lines[0].startswith(f"error: logs.live_url=rerun+http://127.0.0.1:{port}/proxy: no Rerun viewer answers")
    assert "Traceback" not in out.stderr
    assert not (run_dir / "data").exists()  # no stage ran


def test_live_settings_are_checked() -> None:
    from mcan.errors import ConfigError
    from pipeline.logs import LogSettings

    assert LogSettings().live_url == "rerun+http://127.0.0.1:9876/proxy"
    assert LogSettings(live=True, live_url="rerun+https://viewer.example:443/proxy").live
    for bad in ("http://127.0.0.1:9876/proxy", "rerun+http://127.0.0.1:9876", "rerun+http://127.0.0.1:x/proxy"):
        with pytest.raises(ConfigError, match=r"logs\.live_url=.*: must be a Rerun viewer URL"):
            LogSettings(live=True, live_url=bad)
    with pytest.raises(ConfigError, match=r"logs\.live=True: must be false when no Rerun recording"):
        LogSettings(live=True, rerun=False)
    with pytest.raises(ConfigError, match=r"logs\.live='yes': must be true or false"):
        LogSettings(live="yes")  # type: ignore[arg-type]


def test_a_service_that_is_not_rerun_is_named() -> None:
    """Something listens at the URL but does not take Rerun's gRPC call (here: a plain TCP
    server that closes every connection): one line naming the URL."""
    from types import SimpleNamespace

    from mcan.errors import ConfigError
    from pipeline.logs.settings import check_live_viewer

    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(8)
    srv.settimeout(0.1)
    port = srv.getsockname()[1]
    import threading

    stop = threading.Event()

    def serve() -> None:
        while not stop.is_set():
            try:
                conn, _ = srv.accept()
            except TimeoutError:
                continue
            conn.close()

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    try:
        cfg = SimpleNamespace(stages=["track"], logs=SimpleNamespace(
            live=True, live_url=f"rerun+http://127.0.0.1:{port}/proxy"))
        with pytest.raises(ConfigError, match=r"something answers there, but not as a Rerun viewer does"):
            check_live_viewer(cfg)
    finally:
        stop.set()
        th.join(2)
        srv.close()
