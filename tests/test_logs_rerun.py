"""Rerun run logs read back with rerun's own reader (rerun.chunk.RrdReader)."""

from __future__ import annotations

import itertools
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from capture_sink import Capture

from mcan.drive import Drive
from mcan.tracker import Tracker, TrackerConfig
from pipeline.logs import LogSettings, track_with_logs
from pipeline.logs.records import place

rr = pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402

from pipeline.logs.rerun_sink import COLORS, RERUN_VERSION, SERIES, RerunSink, check_rerun_version  # noqa: E402

N_STEPS = 153
K = 10


@pytest.fixture(scope="module")
def drive() -> Drive:
    rng = np.random.default_rng(5)
    v = np.abs(rng.normal(2.0, 1.0, N_STEPS))
    w = rng.normal(0.0, 0.08, N_STEPS)
    return Drive.from_velocities(v, w, x0=385_123.4, y0=6_672_345.6, heading0=-0.4, dt=0.05, name="synthetic/1")


@pytest.fixture(scope="module")
def tracker(drive: Drive) -> Tracker:
    return Tracker(TrackerConfig.multiscale(size=32), x0=drive.x[0], y0=drive.y[0], heading0=drive.heading[0])


def _run(tr: Tracker, d: Drive, out: Path, cap: Capture, *, float16: bool = False, level: str = "full",
         model: str = "multi") -> Any:
    tr.reset(x0=d.x[0], y0=d.y[0], heading0=d.heading[0])
    sinks = [RerunSink(out / "run.rrd", float16=float16), cap]
    return track_with_logs(tr, d, out, LogSettings(level=level, snapshot_every=K),
                           run_meta={"seed": 3, "model": model}, sinks=sinks)


def store_of(path: Path) -> tuple[Any, Any]:
    reader = RrdReader(str(path))
    return reader, reader.stream().collect()


def table(store: Any, contents: str) -> Any:
    return store.reader(index="step", contents=contents).to_arrow_table()


def static_text(store: Any, entity: str) -> str:
    """The text in effect of a static ``TextDocument`` (the last one logged)."""
    t = store.reader(index=None, contents=entity).to_arrow_table()
    return str(t.column(f"{entity}:TextDocument:text").to_pylist()[0][0])


def static_value(reader: Any, entity: str, column: str) -> Any:
    """The value of a static component column (e.g. ``Transform3D:scale``) of ``entity``."""
    for chunk in reader.stream():
        if str(chunk.entity_path) == entity:
            batch = chunk.to_record_batch()
            name = next((n for n in batch.schema.names if n.endswith(column)), None)
            if name is not None:
                return batch.column(name).to_pylist()[-1]
    raise AssertionError(f"{entity} has no {column}")


def _full_map(t: Any, ent: str, row: int, n: int, dtype: Any) -> np.ndarray:
    """Rebuild the N x N sheet from the logged window and its translation (the window's
    corner; a window across the sheet's edge wraps around the torus)."""
    buf = t.column(f"{ent}:DepthImage:buffer")[row].as_py()[0]
    fmt = t.column(f"{ent}:DepthImage:format")[row].as_py()[0]
    tx, ty, _ = t.column(f"{ent}:Transform3D:translation")[row].as_py()[0]
    crop = np.frombuffer(bytes(buf), dtype).reshape(fmt["height"], fmt["width"])
    return place((int(ty), int(tx), crop.astype(np.float32)), n).astype(np.float64)


@pytest.mark.parametrize("float16", [False, True])
def test_recording_reads_back(tracker: Tracker, drive: Drive, tmp_path: Path, float16: bool) -> None:
    cap = Capture(tracker)
    res = _run(tracker, drive, tmp_path, cap, float16=float16)
    reader, store = store_of(tmp_path / "run.rrd")
    assert len(reader.blueprints()) == 1  # the default layout is inside the file
    ents = {str(c.entity_path) for c in reader.stream()}
    for e in ("/world/view/truth/path", "/world/view/estimate/path/0", "/world/view/position", "/series", "/marks",
              "/events", "/activity/ring", "/hd_ring/view/polar", "/hd_ring/view/reference", "/run",
              *[f"/activity/scale{k}/view/bump" for k in range(4)]):
        assert e in ents, e

    steps = sorted(cap.maps)
    dtype = np.float16 if float16 else np.float32
    edge = 0
    for k in range(4):
        ent = f"/activity/scale{k}/view/bump"
        t = table(store, ent)
        assert t.column("step").to_pylist() == steps
        fmts = t.column(f"{ent}:DepthImage:format").to_pylist()
        corners = t.column(f"{ent}:Transform3D:translation").to_pylist()
        crossing = [i for i, (f, c) in enumerate(zip(fmts, corners, strict=True))
                    if c[0][0] + f[0]["width"] > 32 or c[0][1] + f[0]["height"] > 32]
        edge += len(crossing)
        for row in (0, 7, len(steps) - 1, *crossing[:3]):
            got = _full_map(t, ent, row, 32, dtype)
            np.testing.assert_array_equal(got, cap.maps[steps[row]][k].astype(dtype).astype(np.float64))
    assert edge > 0  # some bump crossed its sheet's edge: drawn as its window, across the edge
    ring = table(store, "/activity/ring")
    for row in range(len(steps)):  # the active run, at its first neuron, wrapping around the ring
        buf = ring.column("/activity/ring:DepthImage:buffer")[row].as_py()[0]
        start = int(ring.column("/activity/ring:Transform3D:translation")[row].as_py()[0][0])
        want = cap.rings[steps[row]].astype(np.float32)
        got = np.zeros_like(want)
        values = np.frombuffer(bytes(buf), np.float32)
        got[(start + np.arange(values.size)) % want.size] = values
        np.testing.assert_array_equal(got, want)
        assert values.size < want.size

    t = table(store, "/series")
    assert t.column("step").to_pylist() == list(range(N_STEPS + 1))
    vals = np.array([v for v in t.column("/series:Scalars:scalars").to_pylist()])
    col = {name: vals[:, i] for i, name in enumerate(SERIES)}
    np.testing.assert_allclose(col["error_m"], np.hypot(res.x - drive.x, res.y - drive.y), rtol=1e-12)
    np.testing.assert_array_equal(col["scale_index"][1:], res.scale_index)
    np.testing.assert_array_equal(col["v"][1:], drive.v)
    assert np.isnan(col["v"][0])
    np.testing.assert_allclose(np.cos(np.radians(col["heading_deg"])), np.cos(res.heading), atol=1e-12)

    # positions: local frame, float32 near the origin, every step, better than 1 mm
    w = table(store, "/world/view/position")
    pos = np.array(w.column("/world/view/position:Points2D:positions").to_pylist())  # (T + 1, 2 points, xy)
    origin = np.array([drive.x[0], drive.y[0]])
    np.testing.assert_allclose(pos[:, 1] + origin, res.xy, rtol=0, atol=1e-3)
    np.testing.assert_allclose(pos[:, 0] + origin, np.column_stack((drive.x, drive.y)), rtol=0, atol=1e-3)
    assert np.abs(pos[:, 1] + origin - res.xy).max() < 1e-3
    time_col = t.column("time").to_pylist()
    assert (time_col[1] - time_col[0]).total_seconds() == pytest.approx(0.05) and time_col[0].year >= 2025

    # the estimated path: one segment per block, each from the end of the one before, ending at the estimate
    names = sorted((e for e in ents if e.startswith("/world/view/estimate/path/")),
                   key=lambda e: int(e.rsplit("/", 1)[1]))
    segs = [np.array(table(store, e).column(f"{e}:LineStrips2D:strips").to_pylist()[0][0]) for e in names]
    np.testing.assert_allclose(segs[0][0], [0.0, 0.0], atol=1e-6)  # the start, in the local frame
    for a, b in itertools.pairwise(segs):
        np.testing.assert_array_equal(b[0], a[-1])
    np.testing.assert_allclose(segs[-1][-1] + origin, res.xy[-1], rtol=0, atol=1e-3)
    colors = table(store, names[0]).column(f"{names[0]}:LineStrips2D:colors").to_pylist()[0]
    assert colors == [int.from_bytes(bytes([*COLORS["estimate"], 255]), "big")]

    run = static_text(store, "/run")
    assert "**status**: ok" in run and "origin (x, y)" in run and "multi" in run
    events = table(store, "/events").column("/events:TextLog:text").to_pylist()
    assert any("moves" in e[0] for e in events) and "run ok" in events[-1][0]


def test_light_recording(tracker: Tracker, drive: Drive, tmp_path: Path) -> None:
    _run(tracker, drive, tmp_path, Capture(), level="light")
    reader, _ = store_of(tmp_path / "run.rrd")
    ents = {str(c.entity_path) for c in reader.stream()}
    assert "/world/view/position" in ents and not any(e.startswith(("/activity", "/hd_ring")) for e in ents)


def test_one_recording_per_run_model_and_drive(tracker: Tracker, drive: Drive, tmp_path: Path) -> None:
    ids = []
    for model, run in (("multi", "a"), ("single", "a"), ("multi", "b")):
        _run(tracker, drive, tmp_path / run / model, Capture(), level="light", model=model)
        reader = RrdReader(str(tmp_path / run / model / "run.rrd"))
        (rec,), (layout,) = reader.recordings(), reader.blueprints()
        assert rec.application_id == layout.application_id == f"mcan_{model}"  # a layout per model, side by side
        ids.append(rec.recording_id)
    assert len(set(ids)) == 3 and ids[0].startswith("multi:synthetic/1:")


@pytest.mark.parametrize("exc", [RuntimeError, KeyboardInterrupt])
def test_interrupted_recording_is_complete(
    tracker: Tracker, drive: Drive, tmp_path: Path, exc: type[BaseException]
) -> None:
    cap = Capture(tracker, fail_at=60, exc=exc)
    with pytest.raises(exc, match="stop at step 60"):
        _run(tracker, drive, tmp_path, cap)
    _, store = store_of(tmp_path / "run.rrd")
    t = table(store, "/activity/scale0/view/bump")
    assert t.column("step").to_pylist() == list(range(0, 61, 10))
    np.testing.assert_array_equal(_full_map(t, "/activity/scale0/view/bump", 6, 32, np.float32),
                                  cap.maps[60][0].astype(np.float32))
    assert table(store, "/series").column("step").to_pylist() == list(range(61))
    events = table(store, "/events").column("/events:TextLog:text").to_pylist()
    assert exc.__name__ in events[-1][0]
    run = static_text(store, "/run")
    assert ("interrupted" if exc is KeyboardInterrupt else "failed") in run


def test_ring_heading_is_counter_clockwise_from_east(tracker: Tracker, tmp_path: Path) -> None:
    """A drive heading north: the ring's bulge (and the heading arrow) point to +y, i.e. up
    once the view's y-flip is applied."""
    d = Drive.from_velocities(np.full(30, 1.0), np.zeros(30), heading0=math.pi / 2, dt=0.1, name="north")
    tracker.reset(x0=0.0, y0=0.0, heading0=math.pi / 2)
    track_with_logs(tracker, d, tmp_path, LogSettings(snapshot_every=10, mcap=False), run_meta={"model": "multi"})
    reader, store = store_of(tmp_path / "run.rrd")
    pts = np.array(table(store, "/hd_ring/view/polar").column("/hd_ring/view/polar:Points2D:positions")
                   .to_pylist()[-1])
    tip = pts[np.argmax(np.hypot(pts[:, 0], pts[:, 1]))]
    assert math.degrees(math.atan2(tip[1], tip[0])) == pytest.approx(90.0, abs=3.0)
    scale = static_value(reader, "/hd_ring/view", "Transform3D:scale")[0]
    assert scale == [1.0, -1.0, 1.0]  # drawn y = -y: +y (north) is up in Rerun's y-down view
    assert (np.array(scale[:2]) * tip)[1] < 0


def test_version_check() -> None:
    check_rerun_version(RERUN_VERSION)
    assert rr.__version__ == RERUN_VERSION
    with pytest.raises(ImportError, match=r"rerun-sdk 0\.40\.0 is installed.*pinned to rerun-sdk 0\.41\.0"):
        check_rerun_version("0.40.0")


def test_mcap_opens_in_rerun_with_images(tracker: Tracker, drive: Drive, tmp_path: Path) -> None:
    """Rerun's MCAP loader turns the activity topics into images and the paths into poses."""
    import os
    import subprocess

    from pipeline.logs.mcap_sink import McapSink
    from pipeline.logs.repair import rerun_cli

    tracker.reset(x0=drive.x[0], y0=drive.y[0], heading0=drive.heading[0])
    track_with_logs(tracker, drive, tmp_path, LogSettings(viewer_every=20), sinks=[McapSink(tmp_path / "run.mcap")])
    env = {**os.environ, "HOME": str(tmp_path / "home")}
    subprocess.run([rerun_cli(), "mcap", "convert", str(tmp_path / "run.mcap"), "-o", str(tmp_path / "conv.rrd")],
                   check=True, capture_output=True, env=env)
    kinds: dict[str, set[str]] = {}
    for chunk in RrdReader(str(tmp_path / "conv.rrd")).stream():
        names = chunk.to_record_batch().schema.names
        kinds.setdefault(str(chunk.entity_path), set()).update(n.split(":")[0] for n in names if ":" in n)
    assert "Image" in kinds["/activity/scale0"] and "Transform3D" in kinds["/tf"]
    assert "InstancePoses3D" in kinds["/path/estimate"]


def test_ring_windows_wrap_around_the_ring() -> None:
    """The ring's active run is cut at its first neuron, across neuron 0 too; a ring that is not
    one run is kept whole."""
    from pipeline.logs.rerun_sink import _ring_windows

    rings = np.zeros((3, 12), np.float32)
    rings[0, [10, 11, 0, 1]] = [1, 2, 3, 4]  # across neuron 0
    rings[1, [4, 5]] = [5, 6]
    rings[2, [1, 7]] = [7, 8]  # two runs
    start, window = _ring_windows(rings)
    assert start.tolist() == [10, 4, 0] and window.shape == (3, 1, 12)
    for i in range(3):
        got = np.zeros(12, np.float32)
        got[(start[i] + np.arange(12)) % 12] = window[i, 0]
        np.testing.assert_array_equal(got, rings[i])
    start, window = _ring_windows(rings[:2])
    assert window.shape == (2, 1, 4) and window[0, 0].tolist() == [1, 2, 3, 4]
