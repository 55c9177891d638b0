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
from conftest import release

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
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    try:
        _wait_listening(port, proc)
        _SERVERS[url] = proc.pid
        yield url, received
    finally:
        _SERVERS.pop(url, None)
        _stop(proc)


_SERVERS: dict[str, int] = {}  # URL -> PID of the Rerun server the fixture started there


def _server_pid(url: str) -> int:
    return _SERVERS[url]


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


def _received_rows(path: Path, key: tuple[str, str]) -> list[int]:
    """The ``/p`` steps the server has saved so far for recording ``key`` (none while unreadable)."""
    if not path.is_file():
        return []
    try:
        return _received(path).get(key, {}).get("/p", [])
    except (OSError, ValueError, RuntimeError):  # a file still being written
        return []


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
    n_steps = N_ROWS - 1

    def whole(got: dict[tuple[str, str], dict[str, list[int]]]) -> bool:
        return len(got) == 2 and all(len(e.get("/world/view/position", [])) == n_steps + 1 for e in got.values())

    end = time.monotonic() + 30.0  # the server writes what it received as it goes: wait for the last of it
    got = _received(received)
    while not whole(got) and time.monotonic() < end:
        time.sleep(0.2)
        got = _received(received)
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
    assert len(lines) <= 2 and lines[1:] in ([], [f"run folder: {run_dir} (status.json: failed)"]), out.stderr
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


def test_a_viewer_lost_mid_run_leaves_the_file_whole(tmp_path: Path, rerun_server: tuple[str, Path],
                                                     caplog: pytest.LogCaptureFixture) -> None:
    """The viewer goes away after the first block: the flushes go on (reported once), and the
    .rrd holds every row; the viewer holds the rows sent before it went."""
    import rerun as rr
    from rerun.chunk import RrdReader

    from pipeline.logs import LogSettings
    from pipeline.logs.rerun_live import flush, open_sinks

    url, received = rerun_server
    settings = LogSettings(live=True, live_url=url)
    rec = rr.RecordingStream("mcan_test", recording_id="lost-viewer")
    open_sinks(rec, tmp_path / "run.rrd", settings)

    def block(first: int) -> None:
        for step in range(first, first + 10):
            rec.set_time("step", sequence=step)
            rec.log("/p", rr.Points2D([[step, 0.0]]))
        flush(rec, 10.0, settings)

    block(0)
    end = time.monotonic() + 20.0  # the server has the first block on disk before it goes
    while time.monotonic() < end and len(_received_rows(received, ("mcan_test", "lost-viewer"))) < 10:
        time.sleep(0.1)
    server_pid = _server_pid(url)
    os.kill(server_pid, signal.SIGKILL)  # the viewer is gone
    for _ in range(60):
        try:
            os.kill(server_pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.05)
    with caplog.at_level("WARNING", logger="pipeline.logs.rerun_live"):
        for first in (10, 20, 30):
            block(first)
    rec.disconnect()
    lost = [r for r in caplog.records if "live viewer was lost" in r.getMessage()]
    assert len(lost) == 1 and url in lost[0].getMessage()
    reader = RrdReader(str(tmp_path / "run.rrd"))
    (entry,) = reader.recordings()
    assert sorted(_steps(reader.stream(store=entry))["/p"]) == list(range(40))
    got = _received(received)
    assert sorted(got[("mcan_test", "lost-viewer")]["/p"]) == list(range(10))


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


# ------------------------------------------------------------------------------------------
# python -m pipeline.live: a replay served to a Foxglove WebSocket client
# ------------------------------------------------------------------------------------------
LIVE_STEPS = 240
LIVE_DT = 0.1
T0_S = 1_700_000_000.0
LIVE_OVERRIDES = ["model=multiscale", "model.trackers.multi.size=32"]
#: The WebSocket subprotocol of foxglove-sdk 0.30's server: Foxglove's WebSocket protocol
#: (foxglove.websocket.v1) under its current name; the server refuses a client without it.
SUBPROTOCOL = "foxglove.sdk.v1"


def _live_drive(path: Path) -> tuple[Path, Any]:
    from mcan.drive import Drive
    from mcan.io.table import write_drive

    k = np.arange(LIVE_STEPS)
    drive = Drive.from_velocities(0.5 + 0.1 * np.sin(k / 20.0), 0.02 * np.sin(k / 30.0), x0=385_000.0,
                                  y0=6_672_000.0, heading0=0.3, dt=LIVE_DT, name="live/1",
                                  meta={"crs": "EPSG:3067", "t0_unix_s": T0_S})
    return write_drive(drive, path), drive


def _message_class(channel: dict[str, Any]) -> Any:
    """The protobuf class of a channel, built from the schema the server advertised."""
    import base64

    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    assert channel["encoding"] == "protobuf" and channel["schemaEncoding"] == "protobuf"
    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))


async def _foxglove_client(port: int, topics: tuple[str, ...], n_messages: int,
                           timeout_s: float) -> tuple[dict[str, dict[str, Any]], dict[str, list[tuple[int, bytes]]]]:
    """Connect as Foxglove does (:data:`SUBPROTOCOL`), subscribe to ``topics`` and
    collect ``(log time, payload)`` per topic until the first topic has ``n_messages``."""
    import struct

    import websockets
    from websockets.typing import Subprotocol

    got: dict[str, list[tuple[int, bytes]]] = {t: [] for t in topics}
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[Subprotocol(SUBPROTOCOL)],
                                  max_size=None) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        channels: dict[str, dict[str, Any]] = {}
        while not set(topics) <= set(channels):
            msg = json.loads(await asyncio.wait_for(ws.recv(), timeout_s))
            if msg["op"] == "advertise":
                channels.update({c["topic"]: c for c in msg["channels"]})
        subs = {i: topic for i, topic in enumerate(topics, start=1)}
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": i, "channelId": channels[topic]["id"]} for i, topic in subs.items()]}))
        end = time.monotonic() + timeout_s
        while len(got[topics[0]]) < n_messages and time.monotonic() < end:
            data = await asyncio.wait_for(ws.recv(), timeout_s)
            if isinstance(data, bytes) and data[0] == 0x01:  # message data: sub id, log time, payload
                sub, log_time = struct.unpack_from("<IQ", data, 1)
                got[subs[sub]].append((log_time, data[13:]))
    return channels, got


@pytest.fixture
def live_tool(tmp_path: Path) -> Iterator[tuple[subprocess.Popen[str], int, Any, Path]]:
    path, drive = _live_drive(tmp_path / "drive.parquet")
    err = tmp_path / "live.stderr"
    with err.open("w") as err_file:  # a file, not a pipe: nothing the tool writes can block it
        proc = subprocess.Popen([sys.executable, "-m", "pipeline.live", str(path), *LIVE_OVERRIDES, "--speed", "20",
                                 "--port", "0", "--wait"], cwd=ROOT, stdout=subprocess.PIPE, stderr=err_file,
                                text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()  # serving ... on ws://127.0.0.1:<port>
        assert "on ws://127.0.0.1:" in line, (line, err.read_text())
        yield proc, int(line.rsplit(":", 1)[1]), drive, err
    finally:
        _stop(proc, signal.SIGINT)
        release(proc)


@pytest.mark.slow
def test_live_replay_reaches_a_foxglove_client(live_tool: tuple[subprocess.Popen[str], int, Any, Path]) -> None:
    from mcan.tracker import Tracker
    from pipeline.config.networks import tracker_configs

    proc, port, drive, err_path = live_tool
    topics = ("/pose/estimate", "/tf", "/location/estimate", "/path/truth", "/metrics")
    channels, got = asyncio.run(_foxglove_client(port, topics, LIVE_STEPS + 1, timeout_s=120.0))
    # the same tracker, batch, on the same input
    from test_pipeline import cfg_of

    from pipeline.config.schema import to_object

    cfg = to_object(cfg_of(*LIVE_OVERRIDES))
    tracker = Tracker(tracker_configs(cfg, cfg.network)["multi"])
    tracker.reset(x0=drive.x[0], y0=drive.y[0], heading0=drive.heading[0])
    res = tracker.run(drive.v, drive.w)
    assert np.ptp(res.x) > 10.0 and np.all(np.isfinite(res.x))  # a real track, not a standstill

    pose_cls = _message_class(channels["/pose/estimate"])
    assert channels["/pose/estimate"]["schemaName"] == "foxglove.PoseInFrame"
    steps, xy, heading = [], [], []
    for log_time, payload in got["/pose/estimate"]:
        msg = pose_cls.FromString(payload)
        assert msg.frame_id == "map"
        ts = msg.timestamp.seconds * 1_000_000_000 + msg.timestamp.nanos
        assert ts == log_time
        steps.append(round((ts - T0_S * 1e9) / (LIVE_DT * 1e9)))
        xy.append((msg.pose.position.x, msg.pose.position.y))
        q = msg.pose.orientation
        heading.append(2.0 * math.atan2(q.z, q.w))
    assert steps == list(range(LIVE_STEPS + 1))  # the start pose and every step, in order (--wait)
    xy_a = np.array(xy)
    np.testing.assert_allclose(xy_a[:, 0], res.x - drive.x[0], atol=1e-6)
    np.testing.assert_allclose(xy_a[:, 1], res.y - drive.y[0], atol=1e-6)
    dh = (np.array(heading) - res.heading + math.pi) % (2 * math.pi) - math.pi
    assert np.abs(dh).max() < 1e-9

    tf_cls = _message_class(channels["/tf"])
    assert len(got["/tf"]) > LIVE_STEPS // 2
    for log_time, payload in got["/tf"][-3:]:
        k = round((log_time - T0_S * 1e9) / (LIVE_DT * 1e9))
        frames = {t.child_frame_id: t for t in tf_cls.FromString(payload).transforms}
        assert set(frames) == {"base_link", "truth"}
        assert frames["base_link"].translation.x == pytest.approx(res.x[k] - drive.x[0], abs=1e-6)
        assert frames["truth"].translation.y == pytest.approx(drive.y[k] - drive.y[0], abs=1e-6)

    fix_cls = _message_class(channels["/location/estimate"])
    fix = fix_cls.FromString(got["/location/estimate"][-1][1])
    assert 60.0 < fix.latitude < 60.3 and 24.5 < fix.longitude < 25.2  # EPSG:3067 near Helsinki

    truth_path = _message_class(channels["/path/truth"]).FromString(got["/path/truth"][0][1])
    assert len(truth_path.poses) == LIVE_STEPS + 1
    assert truth_path.poses[-1].position.x == pytest.approx(drive.x[-1] - drive.x[0], abs=1e-6)

    metrics = [json.loads(p) for _, p in got["/metrics"]]
    assert len(metrics) > LIVE_STEPS // 2 and [m["step"] for m in metrics] == list(range(1, len(metrics) + 1))
    err = np.hypot(res.x[1:] - drive.x[1:], res.y[1:] - drive.y[1:])[: len(metrics)]
    np.testing.assert_allclose([m["error_m"] for m in metrics], err, atol=1e-6)

    assert _stop(proc, signal.SIGINT) == 130, err_path.read_text()[-3000:]  # Ctrl-C: a clean stop
    err_text = err_path.read_text()
    assert "Traceback" not in err_text and "interrupted" in err_text


def _live_main(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    """``python -m pipeline.live <args>`` in this process: its exit code and its stderr."""
    from pipeline.live import main

    keep = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}  # main() installs its own
    try:
        with pytest.raises(SystemExit) as info:
            main(args)
    finally:
        for s, h in keep.items():
            signal.signal(s, h)
    return int(info.value.code or 0), capsys.readouterr().err


def test_live_tool_bad_input_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path, _ = _live_drive(tmp_path / "drive.parquet")
    for args, want in (([str(tmp_path / "missing.parquet")], "does not exist"),
                       ([str(path), "model.trackers.multi.sise=32"], "no such key"),
                       ([str(path), "model=singlescale", "--model", "multi"], "--model multi: no such model")):
        code, err = _live_main([*args, "--port", "0"], capsys)
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1 and lines[0].startswith("error: ") and want in lines[0], (args, err)
    with socket.socket() as taken:  # the port is taken
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        port = taken.getsockname()[1]
        code, err = _live_main([str(path), "--port", str(port), *LIVE_OVERRIDES], capsys)
    assert code == 2 and err.startswith(f"error: --port {port}: cannot serve on 127.0.0.1:{port}")
    assert len(err.strip().splitlines()) == 1


def test_live_source_is_read_as_the_pipeline_reads_it(tmp_path: Path) -> None:
    """A bag is read as ``data=rosbag`` (with the given data.* keys), a CSV table as ``data=csv``,
    a drive file as it is: the same drive the pipeline's readers give."""
    from test_rosbag import ODOM, T0_NS, odometry_messages, write_bag

    from mcan.drive import Drive
    from pipeline.live import load_source
    from pipeline.sources.csv_table import read_csv_drive
    from pipeline.sources.rosbag import read_rosbag_drive

    k = np.arange(60)
    drive = Drive.from_velocities(1.0 + 0.2 * np.sin(k / 9.0), 0.03 * np.cos(k / 7.0), heading0=0.2, dt=0.1)
    stamps = T0_NS + np.arange(drive.n_steps + 1) * 10**8
    bag = write_bag(tmp_path / "bag", {"/robot/odom": (ODOM, odometry_messages(drive, stamps), stamps)})
    cfg, got = load_source(str(bag), ["data.odom_topic=/robot/odom", "data.max_steps=50"])
    assert cfg.data.sources == ["rosbag"] and cfg.data.bag == str(bag)
    want = read_rosbag_drive(cfg.data).drive.head(50)
    assert got.n_steps == 50
    np.testing.assert_array_equal(got.v, want.v)
    np.testing.assert_array_equal(got.w, want.w)
    assert abs(got.v.sum() - drive.v[:50].sum()) < 0.03 * drive.v[:50].sum()  # the bag's odometry (twist integrated)

    csv = _odometry_csv(tmp_path / "odom.csv")
    cfg, got = load_source(str(csv))
    np.testing.assert_array_equal(got.v, read_csv_drive(cfg.data).drive.v)
    assert got.n_steps == N_ROWS - 1

    from mcan.errors import ConfigError

    with pytest.raises(ConfigError, match=r"data\.odom_topic.*/nope"):
        load_source(str(bag), ["data.odom_topic=/nope"])
