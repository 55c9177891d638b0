"""MCAP run logs: channels, message counts, activity maps and poses read back with the mcap reader."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from capture_sink import Capture
from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory

from mcan.drive import Drive
from mcan.errors import NetworkCollapseError
from mcan.tracker import Tracker, TrackerConfig
from pipeline.logs import LogSettings, config_hash, track_with_logs
from pipeline.logs.mcap_sink import McapSink

N_STEPS = 237
K = 10


class _Json(McapDecoderFactory):
    def decoder_for(self, message_encoding: str, schema: Any) -> Any:
        return json.loads if message_encoding == "json" else None


@pytest.fixture(scope="module")
def drive() -> Drive:
    rng = np.random.default_rng(3)
    v = np.abs(rng.normal(1.5, 1.0, N_STEPS))
    v[100:140] = 8.0  # moves the coarser sheets too
    w = rng.normal(0.0, 0.05, N_STEPS)
    return Drive.from_velocities(v, w, x0=2.0, y0=-1.0, heading0=0.3, dt=0.1, name="synthetic/0")


@pytest.fixture(scope="module")
def tracker(drive: Drive) -> Tracker:
    return Tracker(TrackerConfig.multiscale(size=32), x0=drive.x[0], y0=drive.y[0], heading0=drive.heading[0])


def _reset(tr: Tracker, d: Drive) -> None:
    tr.reset(x0=d.x[0], y0=d.y[0], heading0=d.heading[0])


def _read(path: Path) -> tuple[dict[str, int], dict[str, list[tuple[int, Any]]], dict[str, dict[str, str]]]:
    with path.open("rb") as f:
        r = make_reader(f, decoder_factories=[_Json(), ProtobufDecoderFactory()])
        s = r.get_summary()
        assert s is not None and s.statistics is not None
        counts = {c.topic: s.statistics.channel_message_counts.get(i, 0) for i, c in s.channels.items()}
        msgs: dict[str, list[tuple[int, Any]]] = {t: [] for t in counts}
        for _, ch, m, obj in r.iter_decoded_messages(log_time_order=True):
            msgs[ch.topic].append((m.log_time, obj))
        meta = {m.name: dict(m.metadata) for m in r.iter_metadata()}
    return counts, msgs, meta


def _run(tr: Tracker, d: Drive, out: Path, settings: LogSettings, capture: Capture | None = None) -> Any:
    sinks: list[Any] = [McapSink(out / "run.mcap", compression=settings.compression)]
    if capture is not None:
        sinks.append(capture)
    return track_with_logs(tr, d, out, settings, run_meta={"seed": 7, "config": {"a": 1}}, sinks=sinks)


@pytest.mark.parametrize("compression", ["zstd", "lz4"])
def test_full_run_reads_back(tracker: Tracker, drive: Drive, tmp_path: Path, compression: str) -> None:
    _reset(tracker, drive)
    ref = tracker.run(drive.v, drive.w)
    _reset(tracker, drive)
    cap = Capture()
    res = _run(tracker, drive, tmp_path, LogSettings(snapshot_every=K, compression=compression), cap)
    # the segmented driver gives exactly the estimates of one tracker.run
    for key in ("x", "y", "heading", "scale_index", "wraps"):
        np.testing.assert_array_equal(getattr(res, key), getattr(ref, key))

    counts, msgs, meta = _read(tmp_path / "run.mcap")
    snap_steps = sorted(cap.maps)
    assert snap_steps == [*range(0, N_STEPS, K), N_STEPS]
    n_snap = len(snap_steps)
    expected = {
        "/pose/estimate": N_STEPS + 1,
        "/pose/truth": N_STEPS + 1,
        "/velocity": N_STEPS,
        "/metrics": N_STEPS + 1,
        "/hd_ring": n_snap,
        **{f"/activity/scale{k}": n_snap for k in range(4)},
    }
    assert counts == expected
    assert {t: len(m) for t, m in msgs.items()} == expected

    ns = round(0.1 * 1e9)
    # activity maps equal the tracker's state at the snapshot step
    for k in range(4):
        for t_ns, img in msgs[f"/activity/scale{k}"]:
            step = round(t_ns / ns)
            assert img.encoding == "32FC1" and (img.width, img.height, img.step) == (32, 32, 128)
            assert img.timestamp.seconds * 10**9 + img.timestamp.nanos == t_ns
            arr = np.frombuffer(img.data, dtype="<f4").reshape(img.height, img.width)
            np.testing.assert_array_equal(arr, cap.maps[step][k].astype(np.float32))
    t_ns, ring = msgs["/hd_ring"][5]
    np.testing.assert_array_equal(np.frombuffer(ring.data, "<f4"), cap.rings[round(t_ns / ns)].astype(np.float32))
    assert any(np.any(a[3] != cap.maps[0][3]) for a in cap.maps.values())  # the coarse sheet moved

    # poses equal the estimates / the ground truth, error and scale per step
    for topic, (x, y, h) in (
        ("/pose/estimate", (res.x, res.y, res.heading)),
        ("/pose/truth", (drive.x, drive.y, drive.heading)),
    ):
        got = np.array(
            [[p.pose.position.x, p.pose.position.y, p.pose.orientation.z, p.pose.orientation.w] for _, p in msgs[topic]]
        )
        np.testing.assert_array_equal(got[:, 0], x)
        np.testing.assert_array_equal(got[:, 1], y)
        np.testing.assert_allclose(got[:, 2], np.sin(h / 2), atol=1e-15)
        np.testing.assert_allclose(got[:, 3], np.cos(h / 2), atol=1e-15)
        assert [t for t, _ in msgs[topic]] == [i * ns for i in range(N_STEPS + 1)]
    vel = msgs["/velocity"]
    assert [m["step"] for _, m in vel] == list(range(1, N_STEPS + 1))
    np.testing.assert_array_equal([m["v"] for _, m in vel], drive.v)
    np.testing.assert_array_equal([m["w"] for _, m in vel], drive.w)
    met = [m for _, m in msgs["/metrics"]]
    np.testing.assert_allclose([m["error_m"] for m in met], np.hypot(res.x - drive.x, res.y - drive.y))
    assert "scale_index" not in met[0]
    np.testing.assert_array_equal([m["scale_index"] for m in met[1:]], res.scale_index)
    assert met[120]["scale_m"] == tracker.config.scales[met[120]["scale_index"]]

    assert meta["status"]["status"] == "ok" and meta["status"]["steps_logged"] == str(N_STEPS)
    assert meta["run"]["seed"] == "7" and meta["run"]["drive"] == "synthetic/0"
    assert meta["config"]["sha256"] == config_hash({"a": 1}) and json.loads(meta["config"]["json"]) == {"a": 1}
    assert meta["versions"]["mcap"] == "1.6.0"


def test_light_level_has_no_activity(tracker: Tracker, drive: Drive, tmp_path: Path) -> None:
    _reset(tracker, drive)
    cap = Capture()
    _run(tracker, drive, tmp_path, LogSettings(level="light"), cap)
    counts, _, _ = _read(tmp_path / "run.mcap")
    assert set(counts) == {"/pose/estimate", "/pose/truth", "/velocity", "/metrics"}
    assert counts["/pose/estimate"] == N_STEPS + 1 and not cap.maps


def test_off_writes_nothing(tracker: Tracker, drive: Drive, tmp_path: Path) -> None:
    _reset(tracker, drive)
    res = track_with_logs(tracker, drive, tmp_path / "logs", LogSettings(level="off"))
    assert res.x.size == N_STEPS + 1 and not (tmp_path / "logs").exists()


@pytest.mark.parametrize("exc", [RuntimeError, KeyboardInterrupt])
def test_interrupted_run_leaves_readable_file(
    tracker: Tracker, drive: Drive, tmp_path: Path, exc: type[BaseException]
) -> None:
    _reset(tracker, drive)
    cap = Capture(fail_at=120, exc=exc)
    with pytest.raises(exc, match="stop at step 120"):
        _run(tracker, drive, tmp_path, LogSettings(snapshot_every=K), cap)
    result, error = cap.finished  # type: ignore[misc]
    assert isinstance(error, exc) and result.x.size == 121
    counts, msgs, meta = _read(tmp_path / "run.mcap")
    assert counts["/pose/estimate"] == 121 and counts["/velocity"] == 120
    assert counts["/activity/scale0"] == 13  # steps 0, 10, ..., 120
    _, img = msgs["/activity/scale1"][-1]
    np.testing.assert_array_equal(np.frombuffer(img.data, "<f4").reshape(32, 32), cap.maps[120][1].astype("f4"))
    status = meta["status"]
    assert status["status"] == ("interrupted" if exc is KeyboardInterrupt else "failed")
    assert status["error_type"] == exc.__name__ and status["steps_logged"] == "120"


def test_network_collapse_mid_run(
    tracker: Tracker, drive: Drive, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A bump dying mid-drive: the error propagates, the file holds the steps before it."""
    _reset(tracker, drive)
    real_run = tracker.run
    done = {"steps": 0}

    def run(v: Any, w: Any, **kw: Any) -> Any:
        if done["steps"] + len(v) > 95:
            raise NetworkCollapseError("the sheet[0] activity collapsed", step=95, network="sheet[0]")
        done["steps"] += len(v)
        return real_run(v, w, **kw)

    monkeypatch.setattr(tracker, "run", run)
    with pytest.raises(NetworkCollapseError):
        _run(tracker, drive, tmp_path, LogSettings(snapshot_every=K))
    counts, _, meta = _read(tmp_path / "run.mcap")
    assert counts["/pose/estimate"] == 91 and counts["/activity/scale2"] == 10
    assert meta["status"]["failed_step"] == "95" and meta["status"]["error_type"] == "NetworkCollapseError"


def test_settings_validation() -> None:
    with pytest.raises(ValueError, match="level"):
        LogSettings(level="verbose")
    with pytest.raises(ValueError, match="snapshot_every"):
        LogSettings(snapshot_every=0)
    with pytest.raises(ValueError, match="compression"):
        LogSettings(compression="gzip")
    assert LogSettings.from_mapping({"level": "light", "snapshot_every": 5}).snapshot_every == 5
    with pytest.raises(ValueError, match="unknown"):
        LogSettings.from_mapping({"levle": "light"})
