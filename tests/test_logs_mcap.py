"""MCAP run logs read back with the mcap reader: block topics, viewer topics, metadata, failures."""

from __future__ import annotations

import bisect
import itertools
import json
import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from capture_sink import Capture
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory

from mcan.drive import Drive
from mcan.errors import ConfigError, NetworkCollapseError
from mcan.tracker import RecordedRun, Tracker, TrackerConfig
from pipeline.logs import LogSettings, Snapshot, config_hash, take_snapshot, track_with_logs
from pipeline.logs.driver import window_size
from pipeline.logs.mcap_sink import JSON_SCHEMAS, McapSink, decode_activity_block, decode_step_block
from pipeline.logs.records import place, wraps_edge

N_STEPS = 237
K = 10
VIEW = 20


class _Json(McapDecoderFactory):
    def decoder_for(self, message_encoding: str, schema: Any) -> Any:
        return json.loads if message_encoding == "json" else None


@pytest.fixture(scope="module")
def drive() -> Drive:
    rng = np.random.default_rng(3)
    v = np.abs(rng.normal(1.5, 1.0, N_STEPS))
    v[100:140] = 8.0  # moves the coarser sheets too
    w = rng.normal(0.0, 0.05, N_STEPS)
    return Drive.from_velocities(v, w, x0=385_000.25, y0=6_672_000.75, heading0=0.3, dt=0.1, name="synthetic/0",
                                 meta={"crs": "EPSG:32635", "t0_unix_s": 1_700_000_000.5})


@pytest.fixture(scope="module")
def tracker(drive: Drive) -> Tracker:
    return Tracker(TrackerConfig.multiscale(size=32), x0=drive.x[0], y0=drive.y[0], heading0=drive.heading[0])


def _reset(tr: Tracker, d: Drive) -> None:
    tr.reset(x0=d.x[0], y0=d.y[0], heading0=d.heading[0])


def read_mcap(path: Path) -> tuple[dict[str, int], dict[str, list[tuple[int, Any]]], dict[str, dict[str, str]], Any]:
    """Counts from the summary, decoded messages per topic, metadata by name, summary."""
    with path.open("rb") as f:
        r = make_reader(f, decoder_factories=[_Json(), ProtobufDecoderFactory()])
        s = r.get_summary()
        assert s is not None and s.statistics is not None
        counts = {c.topic: s.statistics.channel_message_counts.get(i, 0) for i, c in s.channels.items()}
        msgs: dict[str, list[tuple[int, Any]]] = {t: [] for t in counts}
        for _, ch, m, obj in r.iter_decoded_messages(log_time_order=True):
            msgs[ch.topic].append((m.log_time, obj))
        meta = {m.name: dict(m.metadata) for m in r.iter_metadata()}
    return counts, msgs, meta, s


def steps_of(msgs: dict[str, list[tuple[int, Any]]], n_scales: int = 4) -> dict[str, np.ndarray]:
    """Every per-step record, concatenated from the ``/steps`` blocks."""
    blocks = [decode_step_block(b, n_scales) for _, b in msgs["/steps"]]
    return {k: np.concatenate([b[k] for b in blocks]) for k in blocks[0]}


def activity_of(msgs: dict[str, list[tuple[int, Any]]]) -> list[tuple[int, list[Any], np.ndarray]]:
    """Every activity snapshot ``(step, [(row0, col0, window), ...], ring)`` of ``/activity/values``."""
    return [snap for _, blk in msgs["/activity/values"] for snap in decode_activity_block(blk)]


def _run(tr: Tracker, d: Drive, out: Path, settings: LogSettings, capture: Capture | None = None) -> Any:
    sinks: list[Any] = [McapSink(out / "run.mcap", compression=settings.compression)]
    if capture is not None:
        sinks.append(capture)
    return track_with_logs(tr, d, out, settings, run_meta={"seed": 7, "config": {"a": 1}, "model": "multi"},
                           sinks=sinks)


@pytest.mark.parametrize("compression", ["zstd", "lz4"])
def test_full_run_reads_back(tracker: Tracker, drive: Drive, tmp_path: Path, compression: str) -> None:
    _reset(tracker, drive)
    ref = tracker.run(drive.v, drive.w)
    _reset(tracker, drive)
    cap = Capture(tracker)
    res = _run(tracker, drive, tmp_path, LogSettings(snapshot_every=K, viewer_every=VIEW, compression=compression),
               cap)
    for key in ("x", "y", "heading", "scale_index", "wraps"):  # the segmented driver = one tracker.run
        np.testing.assert_array_equal(getattr(res, key), getattr(ref, key))

    counts, msgs, meta, _ = read_mcap(tmp_path / "run.mcap")
    assert {t: len(m) for t, m in msgs.items()} == counts  # the summary counts what the file holds
    snap_steps = sorted(cap.maps)
    assert snap_steps == [*range(0, N_STEPS, K), N_STEPS]
    ticks = [*range(0, N_STEPS, VIEW), N_STEPS]
    for topic in ("/metrics", "/hd_ring", "/activity/peak"):
        assert counts[topic] == len(ticks), topic
    for k in range(4):  # a sheet's image where it changed since its image before (the first tick's: always)
        assert 1 <= counts[f"/activity/scale{k}"] <= len(ticks)
    assert min(counts[f"/activity/scale{k}"] for k in range(4)) < len(ticks)  # a sheet that did not move
    for topic in ("/tf", "/location/estimate", "/location/truth"):  # the motion: every step (dt = 0.1 s)
        assert counts[topic] == N_STEPS + 1, topic
    assert counts["/path/truth"] == 1 and counts["/path/estimate"] >= len(snap_steps)

    # times: the data's own epoch plus step * dt
    t0 = 1_700_000_000_500_000_000
    assert [t for t, _ in msgs["/tf"]] == [t0 + s * 100_000_000 for s in range(N_STEPS + 1)]
    assert [t for t, _ in msgs["/metrics"]] == [t0 + s * 100_000_000 for s in ticks]
    assert meta["run"]["time_source"] == "drive (t0_unix_s)" and meta["run"]["time_origin_ns"] == str(t0)

    # every per-step record, at full precision in the local frame
    st = steps_of(msgs)
    ox, oy = float(meta["run"]["origin_x"]), float(meta["run"]["origin_y"])
    assert (ox, oy) == (drive.x[0], drive.y[0]) and meta["run"]["crs"] == "EPSG:32635"
    np.testing.assert_array_equal(st["step"], np.arange(N_STEPS + 1))
    np.testing.assert_allclose(st["est_x"] + ox, res.x, rtol=0, atol=1e-6)
    np.testing.assert_allclose(st["true_y"] + oy, drive.y, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(st["est_heading"], res.heading)
    np.testing.assert_array_equal(st["v"][1:], drive.v)
    assert np.isnan(st["v"][0]) and st["scale_index"][0] == -1
    np.testing.assert_array_equal(st["scale_index"][1:], res.scale_index)
    np.testing.assert_array_equal(st["wraps"][1:], res.wraps)
    np.testing.assert_allclose(st["error_m"], np.hypot(res.x - drive.x, res.y - drive.y), atol=1e-9)
    dh = st["heading_error_rad"]
    np.testing.assert_allclose(np.cos(dh), np.cos(res.heading - drive.heading), atol=1e-12)
    assert np.all(np.abs(dh) <= math.pi)

    # exact activity of every snapshot, in blocks
    snaps = activity_of(msgs)
    assert [step for step, _, _ in snaps] == snap_steps
    crossing = [s for s in snaps if any(wraps_edge(c, 32) for c in s[1])]  # a bump across an edge
    win = int(meta["run"]["snapshot_window"])
    assert crossing and all(max(c[2].shape) <= win for s in crossing for c in s[1])  # small windows
    for step, crops, ring in snaps[::5] + snaps[-1:] + crossing[:5]:
        for k, crop in enumerate(crops):
            np.testing.assert_array_equal(place(crop, 32), cap.maps[step][k].astype(np.float32))
        np.testing.assert_array_equal(ring, cap.rings[step].astype(np.float32))
    assert any(np.any(a[3] != cap.maps[0][3]) for a in cap.maps.values())  # the coarse sheet moved

    # images: bright bump (peak = 255), north edge in row 0, scale logged beside
    (t_img, img), (t_peak, peak) = msgs["/activity/scale1"][0], msgs["/activity/peak"][0]
    assert t_img == t_peak and img.encoding == "mono8" and (img.width, img.height) == (32, 32)
    pix = np.frombuffer(img.data, np.uint8).reshape(32, 32)
    want = cap.maps[0][1][::-1]  # row 0 of the image = the sheet's last (northernmost) row
    np.testing.assert_array_equal(pix, np.rint(want.astype(np.float32) * np.float32(255.0 / peak["peak"][1])))
    assert pix.max() == 255 and peak["step"] == 0
    peak_at = {t: pk for t, pk in msgs["/activity/peak"]}
    for k in range(4):  # what a viewer shows at every tick (the image at or before it), bumps across an edge included
        images = msgs[f"/activity/scale{k}"]
        times = [t for t, _ in images]
        for (t_tick, _), step in zip(msgs["/activity/peak"], ticks, strict=True):
            t_img, im = images[bisect.bisect_right(times, t_tick) - 1]
            want = cap.maps[step][k][::-1].astype(np.float32) * np.float32(255.0 / peak_at[t_img]["peak"][k])
            np.testing.assert_array_equal(np.frombuffer(im.data, np.uint8).reshape(32, 32), np.rint(want))

    # Foxglove conventions: frames, paths, map fixes, JSON schemas
    _, tf = msgs["/tf"][2]
    est, tru = tf.transforms
    assert (est.parent_frame_id, est.child_frame_id, tru.child_frame_id) == ("map", "base_link", "truth")
    assert est.translation.x == pytest.approx(res.x[2] - ox, abs=1e-9)
    assert est.rotation.z == pytest.approx(math.sin(res.heading[2] / 2))
    _, path = msgs["/path/estimate"][-1]
    assert path.frame_id == "map" and path.poses[-1].position.x == pytest.approx(res.x[-1] - ox, abs=1e-9)
    _, truth_path = msgs["/path/truth"][0]
    assert len(truth_path.poses) == len(ticks)
    _, fix = msgs["/location/truth"][0]
    assert fix.latitude == pytest.approx(60.17, abs=0.05) and fix.longitude == pytest.approx(24.94, abs=0.1)
    _, ring = msgs["/hd_ring"][0]
    curve, reference = ring.entities[0].lines
    assert len(reference.points) == 361  # the closed reference circle, one point per neuron
    r0 = math.hypot(reference.points[0].x, reference.points[0].y)
    radius = np.array([math.hypot(p.x, p.y) for p in curve.points])
    angle = np.degrees(np.unwrap([math.atan2(p.y, p.x) for p in curve.points]))
    assert 3 <= radius.size < 361  # the active run and one neuron either side
    assert radius[0] == pytest.approx(r0) and radius[-1] == pytest.approx(r0) and np.all(radius[1:-1] > r0)
    np.testing.assert_allclose(np.diff(angle), 1.0, atol=1e-9)  # neuron by neuron, counter-clockwise
    peak = math.radians(angle[int(np.argmax(radius))])
    assert abs(math.remainder(peak - res.heading[0], 2 * math.pi)) < math.radians(3)  # bulge = the heading
    t_ring, ring = msgs["/hd_ring"][1]
    ent = ring.entities[0]
    curve, reference = ent.lines
    assert (ent.frame_id, ent.id, ent.timestamp.ToNanoseconds()) == ("map", "hd_ring", t_ring)
    for line in (curve, reference):  # drawn around the estimate at that tick
        assert line.pose.position.x == pytest.approx(res.x[ticks[1]] - ox, abs=1e-9)
        assert line.pose.position.y == pytest.approx(res.y[ticks[1]] - oy, abs=1e-9)
        assert line.pose.orientation.w == 1.0 and line.type == line.LINE_STRIP and line.scale_invariant
    assert (curve.thickness, reference.thickness) == (3.0, 1.0) and reference.color.a == pytest.approx(0.8)
    with (tmp_path / "run.mcap").open("rb") as f:
        s = make_reader(f).get_summary()
        assert s is not None
        by_topic = {c.topic: s.schemas[c.schema_id] for c in s.channels.values()}
    for topic, schema in JSON_SCHEMAS.items():
        assert by_topic[topic].encoding == "jsonschema" and json.loads(by_topic[topic].data) == schema
    assert by_topic["/tf"].name == "foxglove.FrameTransforms" and by_topic["/hd_ring"].name == "foxglove.SceneUpdate"
    met = [m for _, m in msgs["/metrics"]]
    assert met[1]["step"] == VIEW and met[1]["scale_m"] == tracker.config.scales[met[1]["scale_index"]]
    for m in met:  # one heading convention in both files: degrees wrapped to [-180, 180), as the .rrd series
        assert -180.0 <= m["heading_deg"] < 180.0 and -180.0 <= m["true_heading_deg"] < 180.0
    ev = [m for _, m in msgs["/events"]]
    assert {e["kind"] for e in ev} == {"scale", "wrap"}

    assert meta["status"]["status"] == "ok" and meta["status"]["steps_logged"] == str(N_STEPS)
    assert meta["run"]["seed"] == "7" and meta["run"]["drive"] == "synthetic/0" and meta["run"]["model"] == "multi"
    assert meta["config"]["sha256"] == config_hash({"a": 1}) and json.loads(meta["config"]["json"]) == {"a": 1}
    assert meta["versions"]["mcap"] == "1.6.0"


def test_light_level_has_no_activity(tracker: Tracker, drive: Drive, tmp_path: Path) -> None:
    _reset(tracker, drive)
    cap = Capture()
    _run(tracker, drive, tmp_path, LogSettings(level="light"), cap)
    counts, msgs, _, _ = read_mcap(tmp_path / "run.mcap")
    assert not any(t.startswith(("/activity", "/hd_ring")) for t in counts) and not cap.maps
    assert steps_of(msgs)["step"].size == N_STEPS + 1


def test_off_writes_nothing(tracker: Tracker, drive: Drive, tmp_path: Path) -> None:
    _reset(tracker, drive)
    res = track_with_logs(tracker, drive, tmp_path / "logs", LogSettings(level="off"))
    assert res.x.size == N_STEPS + 1 and not (tmp_path / "logs").exists()


@pytest.mark.parametrize("exc", [RuntimeError, KeyboardInterrupt])
def test_interrupted_run_leaves_readable_file(
    tracker: Tracker, drive: Drive, tmp_path: Path, exc: type[BaseException]
) -> None:
    _reset(tracker, drive)
    cap = Capture(tracker, fail_at=120, exc=exc)
    with pytest.raises(exc, match="stop at step 120"):
        _run(tracker, drive, tmp_path, LogSettings(snapshot_every=K), cap)
    result, error = cap.finished  # type: ignore[misc]
    assert isinstance(error, exc) and result.x.size == 121
    counts, msgs, meta, _ = read_mcap(tmp_path / "run.mcap")
    assert {t: len(m) for t, m in msgs.items()} == counts
    assert steps_of(msgs)["step"][-1] == 120
    assert [step for step, _, _ in activity_of(msgs)] == list(range(0, 121, 10))
    status = meta["status"]
    assert status["status"] == ("interrupted" if exc is KeyboardInterrupt else "failed")
    assert status["error_type"] == exc.__name__ and status["steps_logged"] == "120"


def test_network_collapse_mid_run(
    tracker: Tracker, drive: Drive, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A bump dying mid-drive (at step 95, inside a block): the error propagates, the file
    holds every step and snapshot before it."""
    _reset(tracker, drive)
    real = tracker.run_recorded

    def run_recorded(v: Any, w: Any, **kw: Any) -> RecordedRun:
        lo = tracker.steps_done
        if lo + len(v) <= 95:
            return real(v, w, **kw)
        part = real(v[: 95 - lo], w[: 95 - lo], **kw)  # what the loop completed before the collapse
        return replace(part, error=NetworkCollapseError("the sheet[0] activity collapsed", step=95,
                                                        network="sheet[0]"))

    monkeypatch.setattr(tracker, "run_recorded", run_recorded)
    with pytest.raises(NetworkCollapseError):
        _run(tracker, drive, tmp_path, LogSettings(snapshot_every=K))
    _, msgs, meta, _ = read_mcap(tmp_path / "run.mcap")
    assert steps_of(msgs)["step"][-1] == 95  # every step before the failed one
    assert [step for step, _, _ in activity_of(msgs)] == list(range(0, 91, K))
    assert meta["status"]["failed_step"] == "95" and meta["status"]["error_type"] == "NetworkCollapseError"


def test_foxglove_image_decodes_with_the_official_class(tracker: Tracker, drive: Drive, tmp_path: Path) -> None:
    _reset(tracker, drive)
    _run(tracker, drive, tmp_path, LogSettings(viewer_every=100))
    with (tmp_path / "run.mcap").open("rb") as f:
        raw = [m.data for _, ch, m in make_reader(f).iter_messages(topics=["/activity/scale0"])]
    img = RawImage.FromString(raw[0])
    assert img.step == img.width == 32 and len(img.data) == 32 * 32


def test_settings_validation() -> None:
    for kw, key in (({"level": "verbose"}, "logs.level"), ({"snapshot_every": 0}, "logs.snapshot_every"),
                    ({"compression": "gzip"}, "logs.compression"), ({"viewer_every": -1}, "logs.viewer_every"),
                    ({"rrd_float16": "yes"}, "logs.rrd_float16")):
        with pytest.raises(ConfigError, match=key):
            LogSettings(**kw)  # type: ignore[arg-type]
    assert LogSettings.from_mapping({"level": "light", "snapshot_every": 5}).snapshot_every == 5
    with pytest.raises(ConfigError, match="unknown"):
        LogSettings.from_mapping({"levle": "light"})


def test_snapshots_equal_the_old_cut(tracker: Tracker, drive: Drive, tmp_path: Path) -> None:
    """Every snapshot the driver builds from the tracker's in-loop record equals the one
    :func:`take_snapshot` cuts from the state (tracker run one interval at a time)."""
    got: list[Snapshot] = []

    class Keep:
        def on_start(self, meta: Any, drive: Any) -> None: ...
        def on_steps(self, block: Any) -> None: ...
        def on_snapshot(self, snap: Snapshot, tracker: Any) -> None:
            got.append(snap)
        def on_finish(self, result: Any, error: Any = None) -> None: ...

    _reset(tracker, drive)
    window = window_size(tracker)
    track_with_logs(tracker, drive, tmp_path, LogSettings(snapshot_every=7), sinks=[Keep()])
    _reset(tracker, drive)
    origin = (drive.x[0], drive.y[0])
    done, edge = 0, 0
    assert [s.step for s in got] == [*range(0, N_STEPS, 7), N_STEPS]
    for snap in got:
        if snap.step > done:
            tracker.run(drive.v[done : snap.step], drive.w[done : snap.step])
        done = snap.step
        old = take_snapshot(tracker, snap.step, origin, window)
        assert (snap.step, snap.size, snap.est_x, snap.est_y, snap.est_heading) == (
            old.step, old.size, old.est_x, old.est_y, old.est_heading)
        np.testing.assert_array_equal(snap.ring, old.ring)
        for (r, c, a), (r_old, c_old, a_old) in zip(snap.crops, old.crops, strict=True):
            assert (r, c, a.shape, a.dtype) == (r_old, c_old, a_old.shape, a_old.dtype)
            np.testing.assert_array_equal(a, a_old)
            edge += wraps_edge((r, c, a), 32)
        for k in range(4):
            np.testing.assert_array_equal(snap.full(k), tracker.sheet_activity[k].astype(np.float32))
    assert edge > 0  # some bump crossed its sheet's edge (a window cut on the torus)


def test_headings_are_wrapped_degrees_in_both_files() -> None:
    from pipeline.logs.records import heading_deg

    rad = np.array([0.0, np.pi / 2, np.pi, -np.pi, 3 * np.pi, -2.5 * np.pi, 15.8])  # 15.8 rad = 905 deg
    np.testing.assert_allclose(heading_deg(rad), [0.0, 90.0, -180.0, -180.0, -180.0, -90.0, np.degrees(15.8) - 1080.0],
                               atol=1e-9)


# ---------------------------------------------------------------------------------------------
# What a Foxglove user sees: the motion at every step, the path at every snapshot, the layout

LAYOUT = Path(__file__).resolve().parents[1] / "docs" / "foxglove_layout.json"


@pytest.fixture(scope="module")
def full_run(tracker: Tracker, drive: Drive, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Any]:
    """A full-level run of the synthetic drive (a CRS, so the map fixes are there) and its result."""
    out = tmp_path_factory.mktemp("full_run")
    _reset(tracker, drive)
    res = _run(tracker, drive, out, LogSettings(snapshot_every=K, viewer_every=VIEW))
    return out / "run.mcap", res


def _yaw(q: Any) -> float:
    """Heading (rad) of a quaternion about z, as the files write it."""
    assert q.x == 0.0 and q.y == 0.0
    return 2.0 * math.atan2(q.z, q.w)


def _same_heading(a: float, b: np.ndarray | float) -> bool:
    return bool(np.allclose(np.cos(a - np.asarray(b)), 1.0, atol=1e-12))


def test_motion_at_every_step_with_monotonic_times(full_run: tuple[Path, Any], drive: Drive) -> None:
    from pyproj import Transformer

    path, res = full_run
    _, msgs, meta, _ = read_mcap(path)
    ox, oy = drive.x[0], drive.y[0]
    t0, dt_ns = int(meta["run"]["time_origin_ns"]), 100_000_000
    assert meta["run"]["motion_every"] == "1"
    for topic in ("/tf", "/location/estimate", "/location/truth"):
        times = np.array([t for t, _ in msgs[topic]])
        np.testing.assert_array_equal(times, t0 + dt_ns * np.arange(N_STEPS + 1))  # every step, in order
        assert np.all(np.diff(times) > 0), topic
    for step, (t, tf) in enumerate(msgs["/tf"]):  # each transform is the pose of its step
        est, tru = tf.transforms
        assert est.timestamp.ToNanoseconds() == tru.timestamp.ToNanoseconds() == t
        assert (est.translation.x + ox, est.translation.y + oy) == pytest.approx((res.x[step], res.y[step]), abs=1e-6)
        assert (tru.translation.x + ox, tru.translation.y + oy) == pytest.approx((drive.x[step], drive.y[step]),
                                                                                 abs=1e-6)
        assert _same_heading(_yaw(est.rotation), res.heading[step]) and _same_heading(_yaw(tru.rotation),
                                                                                     drive.heading[step])
    to_lonlat = Transformer.from_crs("EPSG:32635", "EPSG:4326", always_xy=True)
    for topic, (x, y) in (("/location/estimate", (res.x, res.y)), ("/location/truth", (drive.x, drive.y))):
        lon, lat = to_lonlat.transform(x, y)
        fixes = [m for _, m in msgs[topic]]
        np.testing.assert_allclose([f.latitude for f in fixes], lat, rtol=0, atol=1e-9)
        np.testing.assert_allclose([f.longitude for f in fixes], lon, rtol=0, atol=1e-9)
        assert {f.frame_id for f in fixes} == {"base_link" if topic.endswith("estimate") else "truth"}
        assert [f.timestamp.ToNanoseconds() for f in fixes] == [t for t, _ in msgs[topic]]
    assert np.ptp([f.latitude for _, f in msgs["/location/estimate"]]) > 1e-4  # the drive moves on the map


def _check_paths(msgs: dict[str, list[tuple[int, Any]]], meta: dict[str, dict[str, str]], est: Any, every: int,
                 view: int) -> list[int]:
    """Every ``/path/estimate`` message: at a snapshot step or a block's end, its poses the ticks
    so far and then the estimate of its own step. Returns the steps it was written at."""
    t0, dt_ns = int(meta["run"]["time_origin_ns"]), round(float(meta["run"]["dt_s"]) * 1e9)
    ox, oy = float(meta["run"]["origin_x"]), float(meta["run"]["origin_y"])
    block_ends = {int(decode_step_block(b)["step"][-1]) for _, b in msgs["/steps"]}
    times = [t for t, _ in msgs["/path/estimate"]]
    assert all(b > a for a, b in itertools.pairwise(times))  # monotonic log times
    steps = [(t - t0) // dt_ns for t in times]
    assert [t0 + s * dt_ns for s in steps] == times
    snaps = {*range(0, N_STEPS + 1, every), N_STEPS}
    assert snaps <= set(steps) and set(steps) <= snaps | block_ends
    for step, (t, p) in zip(steps, msgs["/path/estimate"], strict=True):
        assert p.frame_id == "map" and p.timestamp.ToNanoseconds() == t
        want = [s for s in range(0, step + 1) if s % view == 0 or s == N_STEPS]
        if want[-1] != step:
            want.append(step)
        xy = np.array([(q.position.x + ox, q.position.y + oy) for q in p.poses])
        np.testing.assert_allclose(xy, np.column_stack((est.x[want], est.y[want])), rtol=0, atol=1e-6)
        last = p.poses[-1]  # the estimate at that very step
        assert (last.position.x + ox, last.position.y + oy) == pytest.approx((est.x[step], est.y[step]), abs=1e-6)
        assert _same_heading(_yaw(last.orientation), est.heading[step])
    return steps


def test_estimated_path_at_every_snapshot(full_run: tuple[Path, Any]) -> None:
    path, res = full_run
    _, msgs, meta, _ = read_mcap(path)
    steps = _check_paths(msgs, meta, res, K, VIEW)
    assert len(steps) >= N_STEPS // K + 1 and steps[-1] == N_STEPS


def test_light_level_path_at_every_snapshot_step(tracker: Tracker, drive: Drive, tmp_path: Path) -> None:
    """No snapshots are taken at level light; the path still follows ``snapshot_every``."""
    _reset(tracker, drive)
    res = _run(tracker, drive, tmp_path, LogSettings(level="light", snapshot_every=7, viewer_every=30))
    counts, msgs, meta, _ = read_mcap(tmp_path / "run.mcap")
    assert "/activity/values" not in counts
    steps = _check_paths(msgs, meta, res, 7, 30)
    assert {*range(0, N_STEPS + 1, 7)} <= set(steps)


def test_motion_rate_for_fast_steps(tmp_path: Path) -> None:
    """Steps of 20 ms: /tf and the fixes every 5th step (10 Hz of data time) and the last one."""
    from pipeline.logs.mcap_sink import MOTION_HZ, motion_every

    assert [motion_every(dt) for dt in (1.0, 0.1, 0.05, 0.02, 0.03, 0.001)] == [1, 1, 2, 5, 3, 100]
    rng = np.random.default_rng(5)
    n = 123
    d = Drive.from_velocities(np.abs(rng.normal(0.2, 0.05, n)), rng.normal(0.0, 0.01, n), x0=385_000.0,
                              y0=6_672_000.0, heading0=0.0, dt=0.02, name="fast/0",
                              meta={"crs": "EPSG:32635", "t0_unix_s": 1_700_000_000.0})
    tr = Tracker(TrackerConfig.multiscale(size=32), x0=d.x[0], y0=d.y[0], heading0=d.heading[0])
    track_with_logs(tr, d, tmp_path, LogSettings(level="light"), sinks=[McapSink(tmp_path / "run.mcap")])
    _, msgs, meta, _ = read_mcap(tmp_path / "run.mcap")
    assert meta["run"]["motion_every"] == "5"
    t0 = 1_700_000_000 * 10**9
    for topic in ("/tf", "/location/estimate", "/location/truth"):
        steps = [(t - t0) // 20_000_000 for t, _ in msgs[topic]]
        assert steps == [*range(0, n, 5), n], topic
        gaps_s = np.diff([t for t, _ in msgs[topic]]) / 1e9
        assert np.all(gaps_s > 0) and gaps_s.max() <= 1.0 / MOTION_HZ + 1e-9


def _layout_topics(layout: dict[str, Any]) -> dict[str, set[str]]:
    """The topics a Foxglove layout's panels read, by panel type (``3D``, ``map``, ``Image``, ...)."""
    out: dict[str, set[str]] = {}
    for pid, cfg in layout["configById"].items():
        kind = pid.split("!")[0]
        got = out.setdefault(kind, set())
        if kind == "3D":
            got |= {t for t, c in cfg["topics"].items() if c.get("visible")}
        elif kind == "map":
            got |= {cfg["followTopic"], *cfg["topicColors"]}
        elif kind == "Image":
            got.add(cfg["imageMode"]["imageTopic"])
        elif kind == "Plot":
            got |= {p["value"] for p in cfg["paths"]}
        elif kind == "RawMessages":
            got.add(cfg["topicPath"])
    return out


def _leaves(node: Any) -> list[str]:
    return [node] if isinstance(node, str) else _leaves(node["first"]) + _leaves(node["second"])


def test_foxglove_layout_reads_this_projects_topics(full_run: tuple[Path, Any]) -> None:
    """docs/foxglove_layout.json: every panel of the tree configured, every topic it names in the
    MCAP of a run with the schema its panel draws, every plotted field in the messages."""
    layout = json.loads(LAYOUT.read_text())
    assert sorted(_leaves(layout["layout"])) == sorted(layout["configById"])  # one panel per config
    by_kind = _layout_topics(layout)
    assert {"3D", "map", "Image", "Plot"} <= set(by_kind)
    path, _ = full_run
    counts, msgs, _, summary = read_mcap(path)
    schema_of = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    want = {"3D": {"foxglove.PosesInFrame", "foxglove.SceneUpdate"}, "map": {"foxglove.LocationFix"},
            "Image": {"foxglove.RawImage"}}
    for kind, schemas in want.items():
        for topic in by_kind[kind]:
            assert topic in schema_of and schema_of[topic] in schemas, (kind, topic)
            assert counts[topic] > 0, topic
    assert by_kind["3D"] >= {"/path/estimate", "/path/truth", "/hd_ring"}
    assert by_kind["map"] == {"/location/estimate", "/location/truth"}
    assert by_kind["Image"] == {f"/activity/scale{k}" for k in range(4)}
    for value in by_kind["Plot"]:  # /topic.field: a field of the topic's JSON schema, a number in every message
        topic, field = value.split(".", 1)
        assert schema_of[topic] == JSON_SCHEMAS[topic]["title"] and field in JSON_SCHEMAS[topic]["properties"]
        assert all(isinstance(m[field], int | float) for _, m in msgs[topic]) and counts[topic] > 1, value
    assert by_kind["RawMessages"] <= set(schema_of)
    view = layout["configById"]["3D!mcanview"]  # the 3D view follows a frame /tf draws, in the frame of the paths
    frames = {tr.child_frame_id for _, tf in msgs["/tf"][:1] for tr in tf.transforms}
    assert view["followTf"] in frames and {k.removeprefix("frame:") for k in view["transforms"]} <= frames
    assert {m.frame_id for t in ("/path/estimate", "/path/truth") for _, m in msgs[t]} == {"map"}
    assert {tr.parent_frame_id for _, tf in msgs["/tf"] for tr in tf.transforms} == {"map"}


def test_vectorised_encoders_equal_protobufs_own() -> None:
    """The /tf and map-fix encoders (pb.stamped_messages, pb.planar_poses) give the bytes
    protobuf itself writes, which the official classes decode to the same times and poses,
    before 1970 and at every varint length too."""
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms

    from pipeline.logs import pb
    from pipeline.logs.mcap_sink import tf_messages

    rng = np.random.default_rng(11)
    ns = np.concatenate(([0, 1, 999_999_999, 10**9, -1, -2_500_000_001, 2**63 - 1, -(2**63)],
                         rng.integers(0, 2**62, 500), 1_700_000_000_500_000_000 + 100_000_000 * np.arange(40)))
    x, y, h = rng.normal(0.0, 500.0, (3, 2, ns.size))
    poses = pb.split_rows(pb.planar_poses(4, 5, x[0], y[0], h[0]))
    stamped = pb.stamped_messages(1, ns, [pb.planar_poses(4, 5, x[0], y[0], h[0])])
    tf = tf_messages(ns, (x[0], y[0], h[0]), (x[1], y[1], h[1]))
    assert len(stamped) == len(tf) == ns.size
    for i, t in enumerate(ns.tolist()):
        want = FrameTransform()
        want.timestamp.FromNanoseconds(t)
        stamp = FrameTransform(timestamp=want.timestamp).SerializeToString()
        want.translation.x, want.translation.y = x[0, i], y[0, i]
        want.rotation.z, want.rotation.w = math.sin(h[0, i] / 2), math.cos(h[0, i] / 2)
        assert stamped[i] == stamp + poses[i] and FrameTransform.FromString(stamped[i]) == want, t
        msg = FrameTransforms()
        for k, child in enumerate(("base_link", "truth")):
            f = msg.transforms.add(parent_frame_id="map", child_frame_id=child)
            f.timestamp.FromNanoseconds(t)
            f.translation.x, f.translation.y = x[k, i], y[k, i]
            f.rotation.z, f.rotation.w = math.sin(h[k, i] / 2), math.cos(h[k, i] / 2)
        assert tf[i] == msg.SerializeToString(), t
    none = np.zeros(0)
    assert tf_messages(np.zeros(0, np.int64), (none, none, none), (none, none, none)) == []  # no step due
