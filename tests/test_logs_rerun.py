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

rr = pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402

from pipeline.logs.rerun_sink import (  # noqa: E402
    COLORS,
    MAP_VIEW_PIXELS,
    MERCATOR_M_PER_PIXEL,
    PIECES,
    PLOTS,
    RERUN_VERSION,
    SERIES,
    THEME_BACKGROUNDS,
    RerunSink,
    check_rerun_version,
    contrast_ratio,
    grid,
    torus_pieces,
)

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


def layout_views(reader: Any) -> list[tuple[str, str, str, bool | None]]:
    """(class, origin, name, legend shown) of each view of the recording's default layout, read back."""
    props: dict[str, dict[str, Any]] = {}
    for chunk in reader.stream(store=reader.blueprints()[0]):
        view = str(chunk.entity_path).removesuffix("/PlotLegend")
        for k, v in chunk.to_record_batch().to_pydict().items():
            if k.endswith(("ViewBlueprint:class_identifier", "ViewBlueprint:space_origin",
                           "ViewBlueprint:display_name", "PlotLegend:visible")) and v[-1]:
                props.setdefault(view, {})[k.rsplit(":", 1)[1]] = v[-1][0]
    return [(p["class_identifier"], p["space_origin"], p.get("display_name", ""), p.get("visible"))
            for p in props.values() if "class_identifier" in p]


def at_steps(store: Any, contents: str, steps: list[int]) -> Any:
    """What the viewer shows of ``contents`` at each of ``steps`` (Rerun's latest-at query)."""
    return store.reader(index="step", contents=contents, fill_latest_at=True,
                        using_index_values=np.array(steps, np.int64)).to_arrow_table()


def sheets_shown(store: Any, k: int, steps: list[int], n: int, dtype: Any) -> list[np.ndarray]:
    """The N x N sheet ``k`` as the viewer draws it at each of ``steps``: the bump's pieces
    (``.../view/bump/<p>``, each image at its translation), each checked to lie inside the sheet."""
    ent = f"/activity/scale{k}/view/bump"
    t = at_steps(store, f"{ent}/**", steps)
    out = []
    for row in range(len(steps)):
        sheet = np.zeros((n, n), np.float64)
        for p in range(PIECES):
            name = f"{ent}/{p}:DepthImage:buffer"
            buf = t.column(name)[row].as_py() if name in t.schema.names else None  # absent: never a piece there
            if not buf:  # cleared at this step (an empty row), or never logged yet
                continue
            fmt = t.column(f"{ent}/{p}:DepthImage:format")[row].as_py()[0]
            tx, ty, _ = t.column(f"{ent}/{p}:Transform3D:translation")[row].as_py()[0]
            h, w, r, c = fmt["height"], fmt["width"], int(ty), int(tx)
            assert r >= 0 and r + h <= n and c >= 0 and c + w <= n, (k, steps[row], p, r, c, h, w)  # inside
            assert not sheet[r : r + h, c : c + w].any()  # the pieces do not overlap
            sheet[r : r + h, c : c + w] = np.frombuffer(bytes(buf[0]), dtype).reshape(h, w)
        out.append(sheet)
    return out


def estimated_path_shown(store: Any, steps: list[int]) -> list[np.ndarray]:
    """The estimated path as the viewer draws it at each of ``steps`` (its block segments,
    ``/world/view/estimate/path/<j>``, latest-at, joined; local frame, m)."""
    t = at_steps(store, "/world/view/estimate/path/**", steps)
    names = sorted((n for n in t.schema.names if n.endswith(":LineStrips2D:strips")),
                   key=lambda n: int(n.split(":")[0].rsplit("/", 1)[1]))
    out = []
    for row in range(len(steps)):
        segs = [np.array(t.column(n)[row].as_py()[0]) for n in names if t.column(n)[row].as_py()]
        for a, b in itertools.pairwise(segs):
            np.testing.assert_array_equal(b[0], a[-1])  # each from the end of the one before
        out.append(np.vstack([segs[0], *(s[1:] for s in segs[1:])]))
    return out


@pytest.mark.parametrize("float16", [False, True])
def test_recording_reads_back(tracker: Tracker, drive: Drive, tmp_path: Path, float16: bool) -> None:
    cap = Capture(tracker)
    res = _run(tracker, drive, tmp_path, cap, float16=float16)
    reader, store = store_of(tmp_path / "run.rrd")
    assert len(reader.blueprints()) == 1  # the default layout is inside the file
    ents = {str(c.entity_path) for c in reader.stream()}
    for e in ("/world/view/truth/path", "/world/view/estimate/path/0", "/world/view/position", "/series", "/marks",
              "/events", "/activity/ring", "/hd_ring/view/polar", "/hd_ring/view/reference", "/run",
              "/world/view/grid", *[f"/activity/scale{k}/view/bump/{p}" for k in range(4) for p in range(PIECES)]):
        assert e in ents, e
    assert not any(e.startswith("/geo") for e in ents)  # no CRS: no map
    views = layout_views(reader)
    assert not any(c == "Map" for c, *_ in views) and ("2D", "/world") in [(c, o) for c, o, *_ in views]
    plots = [v for v in views if v[0] == "TimeSeries"]
    assert len(plots) == 6 and all(legend is True for *_, legend in plots)  # legends on
    assert all(0 < len(name) <= 24 for _, _, name, _ in views), views  # short enough to fit the title bars

    # every sheet at every snapshot, as drawn: the bump's pieces, each inside the sheet, are the whole sheet
    steps = sorted(cap.maps)
    dtype = np.float16 if float16 else np.float32
    wrapped = cleared = 0
    for k in range(4):
        for step, got in zip(steps, sheets_shown(store, k, steps, 32, dtype), strict=True):
            want = cap.maps[step][k].astype(dtype).astype(np.float64)
            assert want.any()
            np.testing.assert_array_equal(got, want)
        t = at_steps(store, f"/activity/scale{k}/view/bump/**", steps)
        shown = {p: t.column(n).to_pylist() for p in range(PIECES)
                 if (n := f"/activity/scale{k}/view/bump/{p}:DepthImage:buffer") in t.schema.names}
        wrapped += sum(1 for p, bufs in shown.items() if p > 0 for b in bufs if b)
        cleared += sum(1 for bufs in shown.values() for b in bufs if b is not None and not b)
    assert cleared > 0  # ... and a piece no longer there is cleared (not drawn from an older snapshot)
    logged = [len(set(itertools.chain.from_iterable(
        table(store, f"/activity/scale{k}/view/bump/{p}").column("step").to_pylist() for p in range(PIECES)
        if f"/activity/scale{k}/view/bump/{p}" in ents))) for k in range(4)]
    assert all(0 < n <= len(steps) for n in logged) and min(logged) < len(steps)  # a sheet that did not move: no row
    assert wrapped > 0  # some bump crossed its sheet's edge: drawn in pieces, inside the sheet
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

    col = {}
    for entity, _, series, names, _ in PLOTS:  # one entity per plot, its series in order
        t = table(store, entity)
        assert t.column("step").to_pylist() == list(range(N_STEPS + 1))
        vals = np.array(t.column(f"{entity}:Scalars:scalars").to_pylist())
        col |= {name: vals[:, i] for i, name in enumerate(series)}
        assert static_value(reader, entity, "SeriesLines:names") == list(names)  # what its legend says
    assert sorted(col) == sorted(SERIES)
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

    # the estimated path as drawn at every snapshot: from the start to the estimate of that step,
    # through the estimate every K steps
    shown = estimated_path_shown(store, steps)
    local = res.xy - origin
    for step, path in zip(steps, shown, strict=True):
        np.testing.assert_allclose(path[0], [0.0, 0.0], atol=1e-6)  # the start, in the local frame
        np.testing.assert_allclose(path[-1], local[step], rtol=0, atol=1e-3)
        every_k = local[: step + 1 : K]
        assert len(path) >= len(every_k)
        assert np.abs(path[:, None] - every_k[None]).max(axis=2).min(axis=0).max() < 1e-3
    assert len(shown[-1]) > len(shown[0]) and len({len(p) for p in shown}) == len(steps)  # it grows at each
    names = sorted((e for e in ents if e.startswith("/world/view/estimate/path/")),
                   key=lambda e: int(e.rsplit("/", 1)[1]))
    last = table(store, names[-1])  # the block-end mark a repair cuts at: the run's last step
    assert last.column("step").to_pylist()[-1] == N_STEPS
    np.testing.assert_allclose(last.column(f"{names[-1]}:LineStrips2D:strips").to_pylist()[-1][0][-1],
                               local[-1], atol=1e-3)
    colors = last.column(f"{names[-1]}:LineStrips2D:colors").to_pylist()
    assert colors == [[int.from_bytes(bytes([*COLORS["estimate"], 255]), "big")]] * last.num_rows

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
    steps = list(range(0, 61, 10))
    assert table(store, "/activity/ring").column("step").to_pylist() == steps  # every snapshot up to the stop
    for k in range(4):  # ... and every sheet as it was at each of them
        for step, got in zip(steps, sheets_shown(store, k, steps, 32, np.float32), strict=True):
            np.testing.assert_array_equal(got, cap.maps[step][k].astype(np.float32))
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


def test_trajectory_is_in_metres_with_a_grid(tracker: Tracker, drive: Drive, tmp_path: Path) -> None:
    """The trajectory view shows the local frame's metres: ``/world/view`` only flips y (no
    scale, no shift), the truth path is the drive minus the origin, and a grid of round
    spacing with its values (labels) covers the drive."""
    _run(tracker, drive, tmp_path, Capture(), level="light")
    reader, _ = store_of(tmp_path / "run.rrd")
    assert static_value(reader, "/world/view", "Transform3D:scale")[0] == [1.0, -1.0, 1.0]
    with pytest.raises(AssertionError, match="no Transform3D:translation"):
        static_value(reader, "/world/view", "Transform3D:translation")
    truth = np.array(static_value(reader, "/world/view/truth/path", "LineStrips2D:strips")[0])
    local = np.column_stack((drive.x - drive.x[0], drive.y - drive.y[0]))
    np.testing.assert_allclose(truth, local, atol=1e-3)
    lines = np.array(static_value(reader, "/world/view/grid", "LineStrips2D:strips"))  # (L, 2, 2)
    xs, ys = np.unique(lines[:, :, 0]), np.unique(lines[:, :, 1])
    spacing = np.diff(xs)
    assert np.allclose(spacing, spacing[0]) and np.allclose(np.diff(ys), spacing[0])
    mantissa = spacing[0] / 10 ** math.floor(math.log10(spacing[0]))
    assert min(abs(mantissa - m) for m in (1, 2, 5)) < 1e-6  # 1, 2 or 5 m times a power of ten
    assert xs[0] <= local[:, 0].min() and xs[-1] >= local[:, 0].max()
    assert ys[0] <= local[:, 1].min() and ys[-1] >= local[:, 1].max()
    assert min(len(xs), len(ys)) >= 2 and max(len(xs), len(ys)) <= 12  # about six cells along the longer side
    labels = static_value(reader, "/world/view/grid/values", "Points2D:labels")
    at = np.array(static_value(reader, "/world/view/grid/values", "Points2D:positions"))
    assert len(labels) == np.count_nonzero(xs) + np.count_nonzero(ys[1:])  # not the lines through the start
    for text, (x, y) in zip(labels, at, strict=True):  # each value beside its line, outside the grid
        axis, value = text.split(" ")
        if axis == "E":
            assert float(value) == pytest.approx(x) and y < ys[0]
        else:
            assert axis == "N" and float(value) == pytest.approx(y) and x < xs[0]


def test_grid_spacing() -> None:
    """The spacing is the smallest of 1, 2, 5 m times a power of ten giving at most six cells
    along the drive's longer side."""
    lines, at, labels = grid((-3.0, 1234.0, -40.0, 10.0))  # 1237 m / 6 = 206 m: 500 m cells
    assert np.unique(lines[:, :, 0]).tolist() == [-500.0, 0.0, 500.0, 1000.0, 1500.0]
    assert np.unique(lines[:, :, 1]).tolist() == [-500.0, 0.0, 500.0]
    assert labels == ["E -500", "E 500", "E 1000", "E 1500", "N 500"] and len(at) == len(labels)
    lines, _, _ = grid((0.0, 1150.0, 0.0, 10.0))  # 192 m: 200 m cells
    assert np.unique(lines[:, :, 0]).tolist() == [0.0, 200.0, 400.0, 600.0, 800.0, 1000.0, 1200.0]
    lines, _, _ = grid((0.0, 0.0, 0.0, 0.0))  # a drive that does not move: 1 m cells
    assert np.unique(lines[:, :, 0]).tolist() == [0.0]


def test_map_view_for_a_drive_with_a_crs(tracker: Tracker, drive: Drive, tmp_path: Path) -> None:
    """A drive with a CRS (here UTM 35N, as a city drive's) gets ``/geo``: the truth, the
    positions every step and the estimated path at every snapshot in WGS 84, for the layout's
    map view."""
    from pyproj import Transformer

    tracker.reset(x0=drive.x[0], y0=drive.y[0], heading0=drive.heading[0])
    res = track_with_logs(tracker, drive, tmp_path, LogSettings(snapshot_every=K, mcap=False),
                          run_meta={"model": "multi", "crs": "EPSG:32635"})
    reader, store = store_of(tmp_path / "run.rrd")
    to_ll = Transformer.from_crs("EPSG:32635", "EPSG:4326", always_xy=True)
    lon, lat = to_ll.transform(drive.x, drive.y)
    elon, elat = to_ll.transform(res.x, res.y)
    assert 59.0 < lat[0] < 61.0 and 24.0 < lon[0] < 26.0  # southern Finland
    truth = np.array(static_value(reader, "/geo/truth/path", "GeoLineStrings:line_strings")[0])
    np.testing.assert_allclose(truth, np.column_stack((lat, lon)), rtol=0, atol=1e-7)
    pos = np.array(table(store, "/geo/position").column("/geo/position:GeoPoints:positions").to_pylist())
    np.testing.assert_allclose(pos[:, 0], np.column_stack((lat, lon)), rtol=0, atol=1e-7)
    np.testing.assert_allclose(pos[:, 1], np.column_stack((elat, elon)), rtol=0, atol=1e-7)
    steps = list(range(0, N_STEPS + 1, K))
    t = at_steps(store, "/geo/estimate/path/**", steps)
    names = sorted((n for n in t.schema.names if n.endswith(":GeoLineStrings:line_strings")),
                   key=lambda n: int(n.split(":")[0].rsplit("/", 1)[1]))
    for row, step in enumerate(steps):  # at each snapshot: the path so far, ending at the estimate
        segs = [t.column(n)[row].as_py() for n in names]
        shown = [np.array(s[0]) for s in segs if s]
        np.testing.assert_allclose(shown[-1][-1], [elat[step], elon[step]], rtol=0, atol=1e-7)
        np.testing.assert_allclose(shown[0][0], [elat[0], elon[0]], rtol=0, atol=1e-7)
    views = layout_views(reader)
    assert {("Map", "/geo"), ("2D", "/world")} <= {(c, o) for c, o, *_ in views}  # the map beside the metric view
    zooms = [v[-1][0] for chunk in reader.stream(store=reader.blueprints()[0])
             for k, v in chunk.to_record_batch().to_pydict().items() if k.endswith("MapZoom:zoom") and v[-1]]
    assert len(zooms) == 1
    span_px = np.ptp(np.concatenate((drive.x, drive.y)).reshape(2, -1), axis=1).max() / (
        MERCATOR_M_PER_PIXEL * np.cos(np.radians(lat[0])) / 2.0 ** zooms[0])
    assert 0.5 * MAP_VIEW_PIXELS < span_px < MAP_VIEW_PIXELS  # the whole drive fills most of the map view


def test_torus_pieces_lie_inside_the_sheet() -> None:
    """A window across the sheet's edges is cut into up to four pieces inside the sheet that
    together hold it where the torus puts it (records.place)."""
    from pipeline.logs.records import place

    rng = np.random.default_rng(1)
    n = 10
    for r0, c0, h, w in ((0, 0, 3, 4), (8, 2, 4, 3), (3, 9, 2, 5), (7, 8, 5, 6), (0, 5, 10, 5), (9, 9, 10, 10)):
        a = rng.random((h, w)).astype(np.float32) + 0.1
        one = [np.array([x]) for x in (r0, c0, h, w)]
        cut = torus_pieces(*one, a.ravel(), n)
        assert len(cut) == PIECES
        pieces = [(int(q.row[0]), int(q.col[0]), q.values.reshape(int(q.height[0]), int(q.width[0])))
                  if q.here[0] else None for q in cut]
        assert all(q.values.size == 0 for q in cut if not q.here[0])
        sheet = np.zeros((n, n), np.float32)
        for piece in pieces:
            if piece is None:
                continue
            r, c, v = piece
            assert r >= 0 and r + v.shape[0] <= n and c >= 0 and c + v.shape[1] <= n
            assert not sheet[r : r + v.shape[0], c : c + v.shape[1]].any()
            sheet[r : r + v.shape[0], c : c + v.shape[1]] = v
        np.testing.assert_array_equal(sheet, place((r0, c0, a), n))
        assert sum(p is not None for p in pieces) == (1 + (r0 + h > n)) * (1 + (c0 + w > n))


def test_colours_are_legible_in_both_themes(tracker: Tracker, drive: Drive, tmp_path: Path) -> None:
    """Every label (drawn in its entity's colour on a box of the theme's colour) and every
    plotted series, as stored in the recording, has a WCAG contrast ratio of at least 3 against
    the panel and the label box of Rerun's dark and light themes (their colours are checked on
    the viewer's pictures by tests/test_logs_view.py)."""
    tracker.reset(x0=drive.x[0], y0=drive.y[0], heading0=drive.heading[0])
    track_with_logs(tracker, drive, tmp_path, LogSettings(snapshot_every=K, mcap=False), run_meta={"model": "multi"})
    reader, _ = store_of(tmp_path / "run.rrd")

    def rgb(packed: int) -> list[int]:
        return list(int(packed).to_bytes(4, "big")[:3])

    labelled = ["/world/view/start", "/world/view/grid/values", "/hd_ring/view/compass",
                "/activity/scale0/view/labels"]
    colours = {e: static_value(reader, e, "Points2D:colors") for e in labelled}
    assert all(static_value(reader, e, "Points2D:labels") for e in labelled)
    colours["/world/view/position"] = static_value(reader, "/world/view/position", "Points2D:colors")
    colours |= {e: static_value(reader, e, "SeriesLines:colors") for e, *_ in PLOTS}
    colours["/marks"] = static_value(reader, "/marks", "SeriesPoints:colors")
    assert sum(len(colours[e]) for e, *_ in PLOTS) == len(SERIES)
    for entity, packed in colours.items():
        for c in packed:
            for theme, backgrounds in THEME_BACKGROUNDS.items():
                for where, bg in backgrounds.items():
                    ratio = contrast_ratio(rgb(c), bg)
                    assert ratio >= 3.0, (entity, rgb(c), theme, where, round(ratio, 2))
    assert contrast_ratio([200, 200, 200], THEME_BACKGROUNDS["light"]["label"]) < 1.5  # the old grey labels
    assert contrast_ratio([0, 0, 0], [255, 255, 255]) == pytest.approx(21.0)
