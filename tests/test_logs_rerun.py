"""Rerun run logs: the .rrd reads back with rerun's own reader (rerun.chunk.RrdReader)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from capture_sink import Capture

from mcan.drive import Drive
from mcan.tracker import Tracker, TrackerConfig
from pipeline.logs import LogSettings, track_with_logs

rr = pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402

from pipeline.logs.rerun_sink import RERUN_VERSION, RerunSink, check_rerun_version  # noqa: E402

N_STEPS = 153
K = 10


@pytest.fixture(scope="module")
def drive() -> Drive:
    rng = np.random.default_rng(5)
    v = np.abs(rng.normal(2.0, 1.0, N_STEPS))
    w = rng.normal(0.0, 0.08, N_STEPS)
    return Drive.from_velocities(v, w, heading0=-0.4, dt=0.05, name="synthetic/1")


@pytest.fixture(scope="module")
def tracker(drive: Drive) -> Tracker:
    return Tracker(TrackerConfig.multiscale(size=32), x0=drive.x[0], y0=drive.y[0], heading0=drive.heading[0])


def _run(tr: Tracker, d: Drive, out: Path, cap: Capture, *, float16: bool = False, level: str = "full") -> Any:
    tr.reset(x0=d.x[0], y0=d.y[0], heading0=d.heading[0])
    sinks = [RerunSink(out / "run.rrd", float16=float16), cap]
    return track_with_logs(tr, d, out, LogSettings(level=level, snapshot_every=K), run_meta={"seed": 3}, sinks=sinks)


def _store(path: Path) -> Any:
    reader = RrdReader(str(path))
    return reader, reader.stream().collect()


def _table(store: Any, contents: str) -> Any:
    return store.reader(index="step", contents=contents).to_arrow_table()


def _full_map(table: Any, ent: str, row: int, n: int, dtype: Any) -> np.ndarray:
    """Rebuild the N x N sheet from the logged crop and its translation."""
    buf = table.column(f"{ent}:DepthImage:buffer")[row].as_py()[0]
    fmt = table.column(f"{ent}:DepthImage:format")[row].as_py()[0]
    tx, ty, _ = table.column(f"{ent}:Transform3D:translation")[row].as_py()[0]
    crop = np.frombuffer(bytes(buf), dtype).reshape(fmt["height"], fmt["width"])
    full = np.zeros((n, n), np.float64)
    full[int(ty) : int(ty) + crop.shape[0], int(tx) : int(tx) + crop.shape[1]] = crop
    return full


@pytest.mark.parametrize("float16", [False, True])
def test_recording_reads_back(tracker: Tracker, drive: Drive, tmp_path: Path, float16: bool) -> None:
    cap = Capture()
    res = _run(tracker, drive, tmp_path, cap, float16=float16)
    reader, store = _store(tmp_path / "run.rrd")
    assert len(reader.blueprints()) == 1  # the default layout is inside the file
    ents = {str(c.entity_path) for c in reader.stream()}
    for e in (
        "/world/truth/path",
        "/world/estimate/path",
        "/world/truth/position",
        "/world/estimate/position",
        "/metrics/error",
        "/metrics/scale",
        "/velocity/v",
        "/velocity/w",
        "/hd_ring/activity",
        "/hd_ring/polar",
        "/run",
        *[f"/activity/scale{k}/bump" for k in range(4)],
    ):
        assert e in ents, e

    steps = sorted(cap.maps)
    dtype = np.float16 if float16 else np.float32
    for k in range(4):
        ent = f"/activity/scale{k}/bump"
        t = _table(store, ent)
        assert t.column("step").to_pylist() == steps
        for row in (0, 7, len(steps) - 1):
            got = _full_map(t, ent, row, 32, dtype)
            want = cap.maps[steps[row]][k].astype(dtype).astype(np.float64)
            np.testing.assert_array_equal(got, want)
    ring = _table(store, "/hd_ring/activity")
    buf = ring.column("/hd_ring/activity:DepthImage:buffer")[4].as_py()[0]
    np.testing.assert_array_equal(np.frombuffer(bytes(buf), np.float32), cap.rings[steps[4]].astype(np.float32))

    m = _table(store, "/metrics/**")
    assert m.column("step").to_pylist() == list(range(N_STEPS + 1))
    err = np.array([v[0] if v else np.nan for v in m.column("/metrics/error:Scalars:scalars").to_pylist()])
    np.testing.assert_allclose(err, np.hypot(res.x - drive.x, res.y - drive.y))
    scale = [v[0] for v in m.column("/metrics/scale:Scalars:scalars").to_pylist()[1:]]
    np.testing.assert_array_equal(scale, res.scale_index)
    w = _table(store, "/world/estimate/position")
    pos = np.array([p[0] for p in w.column("/world/estimate/position:Points2D:positions").to_pylist()])
    np.testing.assert_allclose(pos, res.xy.astype(np.float32), rtol=1e-6)
    sim = _table(store, "/velocity/v").column("sim_time").to_pylist()
    assert sim[0].total_seconds() == pytest.approx(0.05)


def test_light_recording(tracker: Tracker, drive: Drive, tmp_path: Path) -> None:
    _run(tracker, drive, tmp_path, Capture(), level="light")
    reader, _ = _store(tmp_path / "run.rrd")
    ents = {str(c.entity_path) for c in reader.stream()}
    assert "/world/estimate/position" in ents and not any(e.startswith("/activity") for e in ents)


@pytest.mark.parametrize("exc", [RuntimeError, KeyboardInterrupt])
def test_interrupted_recording_is_complete(
    tracker: Tracker, drive: Drive, tmp_path: Path, exc: type[BaseException]
) -> None:
    cap = Capture(fail_at=60, exc=exc)
    with pytest.raises(exc, match="stop at step 60"):
        _run(tracker, drive, tmp_path, cap)
    _, store = _store(tmp_path / "run.rrd")
    t = _table(store, "/activity/scale0/bump")
    assert t.column("step").to_pylist() == list(range(0, 61, 10))
    np.testing.assert_array_equal(
        _full_map(t, "/activity/scale0/bump", 6, 32, np.float32), cap.maps[60][0].astype(np.float32)
    )
    m = _table(store, "/metrics/error")
    assert m.column("step").to_pylist() == list(range(61))
    status = _table(store, "/run/status").column("/run/status:TextLog:text").to_pylist()
    assert exc.__name__ in status[-1][0]


def test_version_check() -> None:
    check_rerun_version(RERUN_VERSION)
    assert rr.__version__ == RERUN_VERSION
    with pytest.raises(ImportError, match=r"rerun-sdk 0\.40\.0 is installed.*pinned to rerun-sdk 0\.41\.0"):
        check_rerun_version("0.40.0")
