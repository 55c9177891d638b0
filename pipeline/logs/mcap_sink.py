"""MCAP sink: one ``run.mcap`` per tracked drive and model, for Foxglove, Rerun and the mcap library.

Times are Unix times (``log_time = publish_time = time_origin + step * dt``, ns). Positions
are in the local frame ``map`` (origin and CRS in the ``run`` metadata). "Tick" below = every
``logs.viewer_every``-th step and the last step; metrics, images and the ring drawing are
written at ticks (images: at the snapshots nearest to them, and a sheet's image only where
the sheet changed since its image before: a viewer shows the last image of a topic, which is
then the sheet at every tick). The vehicle's motion (``/tf``,
``/location/*``) has a record at every step (at :data:`MOTION_HZ` of data time when steps are
shorter: ``motion_every`` in the ``run`` metadata), so a viewer animates it smoothly, and the
estimated path is written at every snapshot step (``logs.snapshot_every``, also at level
``light``) and at the end of each block, ending at the pose of that step. ``/steps`` and
``/activity/values`` hold every step and every snapshot.

======================  ==============================  ================================================
topic                   schema                          content, rate
======================  ==============================  ================================================
``/steps``              protobuf ``mcan.StepBlock``     every per-step record, as arrays, one message
                                                        per block of <= 2048 steps (the full data)
``/tf``                 ``foxglove.FrameTransforms``    ``map -> base_link`` (estimate) and
                                                        ``map -> truth``, every step
``/path/truth``         ``foxglove.PosesInFrame``       ground-truth path (every tick), at step 0
``/path/estimate``      ``foxglove.PosesInFrame``       estimated path so far (every tick, then the
                                                        pose of the step), every snapshot step
``/location/estimate``  ``foxglove.LocationFix``        latitude/longitude, every step (CRS known only)
``/location/truth``     ``foxglove.LocationFix``        same for the ground truth
``/metrics``            JSON ``mcan.Metrics``           error, headings, heading error, scale, v, w,
                                                        at ticks
``/events``             JSON ``mcan.Event``             each scale switch and wraparound
``/activity/scale<k>``  ``foxglove.RawImage`` mono8     sheet ``k``, ``255 * a / peak`` (the bump is
                                                        white), row 0 = north edge, at the first tick
                                                        and each tick where the sheet changed (the
                                                        image before a tick is the sheet then)
``/activity/peak``      JSON ``mcan.ActivityPeak``      the peaks that scale the images, at ticks
``/activity/values``    protobuf ``mcan.ActivityBlock``  exact float32 activity (bump windows, ring)
                                                        of every snapshot, one message per block
``/hd_ring``            ``foxglove.SceneUpdate``        the ring as a polar line around the estimate
                                                        (bulge = decoded heading; where the ring is
                                                        active) and its reference circle, at ticks
======================  ==============================  ================================================

Metadata records: ``run``, ``config``, ``versions`` at the start, ``status`` when finished
(``ok``/``failed``/``interrupted``; ``cut short`` after ``python -m pipeline.logs repair``).
Every block is written as its own chunk and flushed, so a killed run loses at most the block
in progress.
"""

from __future__ import annotations

import functools
import itertools
import json
import math
from pathlib import Path
from typing import Any

import foxglove
import numpy as np
from foxglove.mcap import MCAPCompression, MCAPWriteOptions, MCAPWriter
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf.message import Message
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap_protobuf.schema import build_file_descriptor_set

from mcan.drive import Drive
from mcan.tracker import TrackResult
from pipeline.logs import pb
from pipeline.logs.activity import SnapshotBatch
from pipeline.logs.records import (
    RunMeta,
    StepBlock,
    error_status,
    heading_deg,
    lonlat_transformer,
)

__all__ = ["FRAMES", "JSON_SCHEMAS", "MOTION_HZ", "TOPICS", "McapSink", "decode_activity_block", "decode_step_block",
           "motion_every", "protobuf_schema"]

_COMPRESSION = {"zstd": MCAPCompression.Zstd, "lz4": MCAPCompression.Lz4, "none": None}
#: Topics of every level, the extra ones of ``full`` (``{k}`` = sheet) and the map fixes.
TOPICS = {
    "light": ("/steps", "/tf", "/path/truth", "/path/estimate", "/metrics", "/events"),
    "full": ("/activity/scale{k}", "/activity/peak", "/activity/values", "/hd_ring"),
    "location": ("/location/estimate", "/location/truth"),
}
FRAMES = {"map": "local metric frame (x east, y north, origin in the run metadata)",
          "base_link": "the estimated vehicle pose", "truth": "the ground-truth vehicle pose"}


def _obj(title: str, description: str, props: dict[str, tuple[str, str]]) -> dict[str, Any]:
    return {"title": title, "description": description, "type": "object",
            "properties": {k: {"type": t, "description": d} for k, (t, d) in props.items()}}


JSON_SCHEMAS = {
    "/metrics": _obj("mcan.Metrics", "Tracking quality at one step (every viewer_every steps).", {
        "step": ("integer", "steps completed"),
        "error_m": ("number", "|estimate - ground truth| (m)"),
        "heading_deg": ("number", "estimated heading, counter-clockwise from east, wrapped to [-180, 180) (deg)"),
        "true_heading_deg": ("number", "ground-truth heading, wrapped to [-180, 180) (deg)"),
        "heading_error_deg": ("number", "estimate - truth, wrapped to (-180, 180] (deg)"),
        "scale_index": ("integer", "sheet that moved during the step (-1 at step 0)"),
        "scale_m": ("number", "its scale (m/neuron; 0 at step 0)"),
        "v": ("number", "odometry: distance of the step (m/step; 0 at step 0)"),
        "w": ("number", "odometry: heading change of the step (rad/step; 0 at step 0)"),
    }),
    "/events": _obj("mcan.Event", "A scale switch or a wraparound of a sheet's bump.", {
        "step": ("integer", "steps completed"),
        "kind": ("string", "scale (the moving sheet changed) or wrap (a bump crossed its sheet's edge)"),
        "sheet": ("integer", "sheet index"),
        "text": ("string", "description"),
    }),
    "/activity/peak": _obj("mcan.ActivityPeak", "Largest activity of each network at a snapshot; "
                           "image pixel = round(255 * activity / peak).", {
        "step": ("integer", "steps completed"),
        "peak": ("array", "per sheet, the value drawn white in /activity/scale<k>"),
        "ring_peak": ("number", "largest ring activity"),
    }),
}
_LINES = pb.field_number(SceneEntity, "lines")
_POINTS = pb.field_number(LinePrimitive, "points")
_ENTITIES = pb.field_number(SceneUpdate, "entities")
_FRAME_ID = pb.field_number(RawImage, "frame_id")
_DATA = pb.field_number(RawImage, "data")
_ACT = {f.name: f.number for f in pb.ActivityBlock.DESCRIPTOR.fields}
_LINE_POSE = pb.field_number(LinePrimitive, "pose")
_POSITION, _ORIENTATION = pb.field_number(Pose, "position"), pb.field_number(Pose, "orientation")
_ENTITY_STAMP, _IMAGE_STAMP = pb.field_number(SceneEntity, "timestamp"), pb.field_number(RawImage, "timestamp")
#: The ring drawing's entity fields after its timestamp (``/hd_ring``).
_RING_ENTITY = SceneEntity(frame_id="map", id="hd_ring", frame_locked=False).SerializeToString()
_TRANSFORMS = pb.field_number(FrameTransforms, "transforms")
_TF_STAMP, _TF_TRANSLATION, _TF_ROTATION = (pb.field_number(FrameTransform, f)
                                            for f in ("timestamp", "translation", "rotation"))
#: ``parent_frame_id`` and ``child_frame_id`` of the two transforms of ``/tf``.
_TF_FRAMES = tuple(pb.field_bytes(pb.field_number(FrameTransform, "parent_frame_id"), b"map")
                   + pb.field_bytes(pb.field_number(FrameTransform, "child_frame_id"), child)
                   for child in (b"base_link", b"truth"))
_POSE_LEN = len(pb.planar_pose(_TF_TRANSLATION, _TF_ROTATION, 0.0, 0.0, 0.0))
assert _TRANSFORMS < 16 and max(len(f) for f in _TF_FRAMES) + _POSE_LEN + 14 < 128  # one-byte tags and lengths
_FIX_STAMP = pb.field_number(LocationFix, "timestamp")
_FIX_FRAMES = tuple(pb.field_bytes(pb.field_number(LocationFix, "frame_id"), f) for f in (b"base_link", b"truth"))
_LATLON = np.dtype({"names": ["lat_tag", "lat", "lon_tag", "lon"], "formats": ["u1", "<f8", "u1", "<f8"]})
_LAT_TAG, _LON_TAG = (pb.field_number(LocationFix, f) << 3 | 1 for f in ("latitude", "longitude"))
_POSES_STAMP, _POSES = pb.field_number(PosesInFrame, "timestamp"), pb.field_number(PosesInFrame, "poses")
_MAP_FRAME = pb.field_bytes(pb.field_number(PosesInFrame, "frame_id"), b"map")
#: ``/tf`` and the map fixes have a record at every step, or at this rate of the data's time
#: when its steps come faster (Hz).
MOTION_HZ = 10.0


def motion_every(dt: float) -> int:
    """Steps between two records of ``/tf`` and ``/location/*``: 1, or the most steps that keep
    :data:`MOTION_HZ` records per second of data time when a step is shorter than ``1 / MOTION_HZ`` s."""
    return max(1, math.floor(1.0 / (MOTION_HZ * dt) + 1e-9)) if dt > 0 else 1
#: (colour RGBA, thickness px) of the ring's curve and of its reference circle.
_RING_STYLE = (((1.0, 0.45, 0.1, 1.0), 3.0), ((0.7, 0.7, 0.7, 0.8), 1.0))


def _line(color: tuple[float, float, float, float], width: float) -> bytes:
    """The fixed fields of a ring line (``LINE_STRIP``, thickness, colour): its pose and points follow."""
    line = LinePrimitive(type=LinePrimitive.LINE_STRIP, thickness=width, scale_invariant=True)
    line.color.r, line.color.g, line.color.b, line.color.a = color
    return bytes(line.SerializeToString())


class McapSink:
    """Writes ``path`` (an MCAP file) from the records of one run, block by block.

    Parameters
    ----------
    path:
        Output file (overwritten).
    compression:
        Chunk compression: ``"lz4"`` (default), ``"zstd"`` or ``"none"``.
    """

    def __init__(self, path: str | Path, *, compression: str = "lz4") -> None:
        if compression not in _COMPRESSION:
            raise ValueError(f"McapSink: compression must be one of {sorted(_COMPRESSION)}, got {compression!r}")
        self.path = Path(path)
        self.compression = compression
        self._writer: MCAPWriter | None = None
        self._context: foxglove.Context | None = None
        self._meta: RunMeta | None = None
        self._ch: dict[str, foxglove.Channel] = {}
        self._to_lonlat: Any = None
        self._path = bytearray()  # the estimated path's poses so far (at ticks), encoded
        self._motion_every = 1
        self._ring_radius = 1.0
        self._ring_trig: tuple[np.ndarray, np.ndarray] | None = None
        self._ring_lines: list[bytes] = []
        self._canvas_size = 0
        self._image_fields: list[bytes] = []
        self._last_image: SnapshotBatch | None = None  # the snapshot of the images written last
        self._steps_written = 0

    # ----------------------------------------------------------------------------------------
    def on_start(self, meta: RunMeta, drive: Drive) -> None:
        self._meta = meta
        self._motion_every = motion_every(meta.dt)
        self._path = bytearray()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._context = foxglove.Context()  # this file's own channels
        w = foxglove.open_mcap(self.path, allow_overwrite=True, context=self._context,
                               writer_options=MCAPWriteOptions(compression=_COMPRESSION[self.compression], profile="",
                                                              chunk_size=None))  # a block = a chunk
        self._writer = w
        pb_sid = {m: protobuf_schema(m) for m in (
            pb.StepBlockMsg, FrameTransforms, PosesInFrame, LocationFix, RawImage, pb.ActivityBlock, SceneUpdate)}
        self._channel("/steps", pb_sid[pb.StepBlockMsg], {"frame_id": "map", "rate": "one message per block"})
        self._channel("/tf", pb_sid[FrameTransforms])
        self._channel("/path/truth", pb_sid[PosesInFrame])
        self._channel("/path/estimate", pb_sid[PosesInFrame])
        self._to_lonlat = _lonlat_transformer(meta.crs)
        if self._to_lonlat is not None:
            for t in TOPICS["location"]:
                self._channel(t, pb_sid[LocationFix], {"crs": str(meta.crs)})
        for topic, schema in JSON_SCHEMAS.items():
            if topic.startswith("/activity") and not meta.settings.snapshots:
                continue
            sid = foxglove.Schema(name=schema["title"], encoding=SchemaEncoding.JSONSchema,
                                  data=json.dumps(schema).encode())
            self._channel(topic, sid, encoding=MessageEncoding.JSON)
        if meta.settings.snapshots:
            for k, s in enumerate(meta.scales):
                self._channel(f"/activity/scale{k}", pb_sid[RawImage], {
                    "scale_m_per_neuron": repr(s), "size": str(meta.size),
                    "layout": "columns = x (east), row 0 = the sheet's last row (north up)",
                    "values": "mono8 = round(255 * activity / peak); peaks on /activity/peak"})
            self._channel("/activity/values", pb_sid[pb.ActivityBlock], {"layout": "rows = y, columns = x"})
            self._channel("/hd_ring", pb_sid[SceneUpdate], {
                "neurons": str(meta.ring_neurons), "drawing": "radius r0 * (1 + 0.5 a / max a) at neuron angle"})
        self._write_metadata(w, meta)
        span = float(np.ptp(drive.x) + np.ptp(drive.y)) if drive.n_steps else 0.0
        self._ring_radius = max(2.0, 0.02 * span)
        step = np.arange(drive.n_steps + 1)
        tick = (step % meta.settings.viewer_every == 0) | (step == drive.n_steps)
        ox, oy = meta.origin
        self._poses("/path/truth", int(meta.step_ns(0)), drive.x[tick] - ox, drive.y[tick] - oy, drive.heading[tick])
        w.flush()

    def _write_metadata(self, w: MCAPWriter, meta: RunMeta) -> None:
        run = {
            "drive": meta.drive_name, "model": meta.model, "recording_id": meta.recording_id,
            "n_steps": str(meta.n_steps), "dt_s": repr(meta.dt),
            "seed": "" if meta.seed is None else str(meta.seed), "level": meta.settings.level,
            "snapshot_every": str(meta.settings.snapshot_every), "viewer_every": str(meta.settings.viewer_every),
            "motion_every": str(self._motion_every), "scales_m_per_neuron": json.dumps(list(meta.scales)),
            "size": str(meta.size), "ring_neurons": str(meta.ring_neurons),
            "frame": "map: x east, y north (m), origin = (origin_x, origin_y) in the drive's coordinates",
            "origin_x": repr(meta.origin[0]), "origin_y": repr(meta.origin[1]), "crs": meta.crs or "",
            "time_origin_ns": str(meta.time_origin_ns), "time_source": meta.time_source,
            "time": "log_time = time_origin_ns + step * dt",
        }
        run.update({k: v if isinstance(v, str) else json.dumps(v, sort_keys=True) for k, v in meta.extra.items()})
        w.write_metadata("run", run)
        w.write_metadata("config", {"json": json.dumps(meta.config, sort_keys=True), "sha256": meta.config_hash})
        w.write_metadata("versions", dict(meta.versions))

    def _channel(self, topic: str, schema: foxglove.Schema, metadata: dict[str, str] | None = None,
                 encoding: str = MessageEncoding.Protobuf) -> None:
        self._ch[topic] = foxglove.Channel(topic, message_encoding=encoding, schema=schema, metadata=metadata or {},
                                           context=self._context)

    def _add(self, topic: str, ns: int, data: bytes) -> None:
        """One message (``log_time = publish_time = ns``; the channel counts the sequence)."""
        self._ch[topic].base.log(data, ns, None)  # bytes: the SDK's own call, without its type checks

    def _poses(self, topic: str, ns: int, x: np.ndarray, y: np.ndarray, h: np.ndarray) -> None:
        head = PosesInFrame(frame_id="map")
        head.timestamp.FromNanoseconds(ns)
        self._add(topic, ns, head.SerializeToString() + pb.poses_blob(3, x, y, h))

    # ----------------------------------------------------------------------------------------
    def on_steps(self, block: StepBlock) -> None:
        meta, w = self._meta, self._writer
        if w is None or meta is None or len(block) == 0:
            return
        ns = meta.step_ns(block.steps)
        self._add("/steps", int(ns[0]), _step_block(block, ns, len(meta.scales)))
        last = block.steps == meta.n_steps
        self._motion(block, ns, np.flatnonzero((block.steps % self._motion_every == 0) | last))
        tick = np.flatnonzero((block.steps % meta.settings.viewer_every == 0) | last)
        self._metrics(block, ns, tick)
        self._estimate_path(block, ns, tick)
        dumps = json.JSONEncoder(allow_nan=False, separators=(",", ":")).encode
        for e in block.events:
            self._add("/events", int(meta.step_ns(e.step)), dumps(
                {"step": e.step, "kind": e.kind, "sheet": e.sheet, "text": e.text}).encode())
        act = block.activity
        if act is not None:
            self._add("/activity/values", int(meta.step_ns(int(act.steps[0]))), _activity(act))
            every = max(1, meta.settings.viewer_every // meta.settings.snapshot_every)
            shown = act.select(((act.steps // meta.settings.snapshot_every) % every == 0) | (act.steps == meta.n_steps))
            if shown is not None:
                self._images(shown)
        w.flush()
        self._steps_written = int(block.steps[-1])

    def _motion(self, b: StepBlock, ns: np.ndarray, at: np.ndarray) -> None:
        """``/tf`` and the map fixes at the steps ``at`` (indices into the block)."""
        meta = self._meta
        assert meta is not None
        n, times, stamps = at.size, ns[at].tolist(), ns[at]
        log = self._ch["/tf"].base.log
        for t, msg in zip(times, tf_messages(stamps, (b.est_x[at], b.est_y[at], b.est_heading[at]),
                                             (b.true_x[at], b.true_y[at], b.true_heading[at])), strict=True):
            log(msg, t, None)
        if self._to_lonlat is None or n == 0:
            return
        ox, oy = meta.origin
        lon, lat = self._to_lonlat.transform(np.concatenate((b.est_x[at], b.true_x[at])) + ox,
                                             np.concatenate((b.est_y[at], b.true_y[at])) + oy)
        for k, (topic, frame) in enumerate(zip(("/location/estimate", "/location/truth"), _FIX_FRAMES, strict=True)):
            rec = np.empty(n, _LATLON)
            rec["lat_tag"], rec["lon_tag"] = _LAT_TAG, _LON_TAG
            rec["lat"], rec["lon"] = lat[k * n : (k + 1) * n], lon[k * n : (k + 1) * n]
            log = self._ch[topic].base.log
            for t, msg in zip(times, pb.stamped_messages(_FIX_STAMP, stamps, (frame, rec.view(np.uint8))),
                              strict=True):
                log(msg, t, None)

    def _metrics(self, b: StepBlock, ns: np.ndarray, tick: np.ndarray) -> None:
        """``/metrics`` at the ticks."""
        meta = self._meta
        assert meta is not None
        dumps = json.JSONEncoder(allow_nan=False, separators=(",", ":")).encode
        deg = 180.0 / math.pi
        cols = (ns[tick].tolist(), b.steps[tick].tolist(), heading_deg(b.est_heading[tick]).tolist(),
                heading_deg(b.true_heading[tick]).tolist(), b.error[tick].tolist(), b.heading_error[tick].tolist(),
                b.scale_index[tick].tolist(), b.v[tick].tolist(), b.w[tick].tolist())
        for t, step, eh, th, err, herr, sc, v, w in zip(*cols, strict=True):
            moved = sc >= 0
            self._add("/metrics", t, dumps({
                "step": step, "error_m": err, "heading_deg": eh, "true_heading_deg": th,
                "heading_error_deg": herr * deg, "scale_index": sc, "scale_m": meta.scales[sc] if moved else 0.0,
                "v": v if moved else 0.0, "w": w if moved else 0.0}).encode())

    def _estimate_path(self, b: StepBlock, ns: np.ndarray, tick: np.ndarray) -> None:
        """``/path/estimate`` at every snapshot step and at the block's end: the poses of the ticks
        so far, then the pose of that step."""
        meta = self._meta
        assert meta is not None
        at = (b.steps % meta.settings.snapshot_every == 0) | (b.steps == meta.n_steps)
        at[-1] = True
        is_tick = np.zeros(len(b), bool)
        is_tick[tick] = True
        blob = pb.poses_blob(_POSES, b.est_x, b.est_y, b.est_heading)
        size = len(blob) // len(b)  # every pose record has the same length
        done = 0  # ticks already in the path
        ticks = tick.tolist()
        for i in np.flatnonzero(at).tolist():
            while done < len(ticks) and ticks[done] <= i:
                j = ticks[done]
                self._path += blob[j * size : (j + 1) * size]
                done += 1
            t = int(ns[i])
            tail = b"" if is_tick[i] else blob[i * size : (i + 1) * size]
            self._add("/path/estimate", t, pb.timestamp(_POSES_STAMP, t) + _MAP_FRAME + self._path + tail)
        for j in ticks[done:]:  # none: the block's last pose is a path step
            self._path += blob[j * size : (j + 1) * size]

    def _images(self, t: SnapshotBatch) -> None:
        """The activity images, their peaks and the ring drawing of the snapshots ``t``."""
        meta = self._meta
        assert meta is not None
        n, m = t.size, t.n_sheets
        peaks = t.peaks()
        if not self._image_fields or self._canvas_size != n:
            data_key = pb.varint(_DATA << 3 | 2) + pb.varint(n * n)  # the pixels follow
            self._image_fields = [pb.field_bytes(_FRAME_ID, f"sheet{k}".encode()) + data_key for k in range(m)]
            self._canvas_size = n
        changed = t.changed(self._last_image)  # a sheet that did not move keeps the image before
        self._last_image = t.last()
        canvas = iter(t.images(peaks, changed))
        head = RawImage(width=n, height=n, encoding="mono8", step=n).SerializeToString()  # after the timestamp
        times = meta.step_ns(t.steps).tolist()
        ring_peaks = t.ring.max(axis=1).tolist() if t.ring.shape[1] else [0.0] * len(t)
        scenes = self._ring_scenes(t.ring, t.est_x, t.est_y, times)
        for i, (step, ns) in enumerate(zip(t.steps.tolist(), times, strict=True)):
            stamp = pb.timestamp(_IMAGE_STAMP, ns) + head  # + frame_id and data, encoded directly
            for k in np.flatnonzero(changed[i]).tolist():
                self._add(f"/activity/scale{k}", ns, b"".join((stamp, self._image_fields[k], next(canvas).data)))
            self._add("/activity/peak", ns, json.dumps(
                {"step": step, "peak": peaks[i].tolist(), "ring_peak": float(ring_peaks[i])}).encode())
            self._add("/hd_ring", ns, scenes[i])

    def _ring_scenes(self, rings: np.ndarray, x: np.ndarray, y: np.ndarray, times: list[int]) -> list[bytes]:
        """SceneUpdate per snapshot (row of ``rings``, estimate ``(x, y)``, log time ``times``):
        the ring's polar curve (where it is active, :func:`_drawn`) and its reference circle
        around the estimate."""
        a = rings.astype(np.float64)
        s, n = a.shape
        r0 = self._ring_radius
        if self._ring_trig is None or self._ring_trig[0].size != n + 1:
            theta = np.arange(n + 1) * (2.0 * math.pi / n)
            self._ring_trig = (np.cos(theta), np.sin(theta))
            ref = np.column_stack((r0 * self._ring_trig[0], r0 * self._ring_trig[1], np.zeros(n + 1)))
            self._ring_lines = [_line(color, width) for color, width in _RING_STYLE]
            self._ring_lines[1] += pb.points_blob(_POINTS, ref)  # the same circle every time
        cos, sin = self._ring_trig
        at, counts = _drawn(a)
        row = np.repeat(np.arange(s), counts)
        amax = a.max(axis=1) if n else np.zeros(s)
        rad = r0 * (1.0 + 0.5 * a[row, at % n] / np.where(amax > 0, amax, 1.0)[row])
        curves = pb.points_blob(_POINTS, np.column_stack((rad * cos[at], rad * sin[at], np.zeros(at.size))))
        size = len(curves) // max(1, at.size)  # every point record has the same length
        ends = (np.cumsum(counts) * size).tolist()
        out = []
        for i, (ns, px, py) in enumerate(zip(times, x.tolist(), y.tolist(), strict=True)):
            pose = pb.field_bytes(_LINE_POSE, pb.planar_pose(_POSITION, _ORIENTATION, px, py, 0.0))
            body = b"".join((pb.timestamp(_ENTITY_STAMP, ns), _RING_ENTITY,
                             pb.field_bytes(_LINES, b"".join((self._ring_lines[0], pose,
                                                              curves[(ends[i - 1] if i else 0) : ends[i]]))),
                             pb.field_bytes(_LINES, self._ring_lines[1] + pose)))
            out.append(pb.field_bytes(_ENTITIES, body))
        return out

    # ----------------------------------------------------------------------------------------
    def on_finish(self, result: TrackResult | None, error: BaseException | None = None) -> None:
        w = self._writer
        self._writer = None
        if w is None:
            return
        try:
            status = error_status(error, result)
            status["steps_in_file"] = str(self._steps_written)
            w.write_metadata("status", status)
        finally:
            w.close()  # the summary: what the file holds
            self._ch.clear()


def _drawn(rings: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Neurons of each ring's polar curve (rows of ``rings``), in order, one ring after the other,
    and their number per ring: the ring's active run and one neuron either side (elsewhere the
    curve is the reference circle), or the whole ring (index ``n`` closes the circle) when it is
    not one run of active neurons."""
    n = rings.shape[1]
    active = rings > 0
    starts = active & ~np.roll(active, 1, axis=1)
    one_run = starts.sum(axis=1) == 1
    counts = np.where(one_run, active.sum(axis=1) + 2, n + 1)
    first = np.where(one_run, np.argmax(starts, axis=1) - 1, 0)
    offsets = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
    at = np.repeat(first, counts) + offsets
    return np.where(np.repeat(one_run, counts), at % n, at), counts


def tf_messages(ns: np.ndarray, estimate: tuple[np.ndarray, np.ndarray, np.ndarray],
                truth: tuple[np.ndarray, np.ndarray, np.ndarray]) -> list[bytes]:
    """``foxglove.FrameTransforms`` wire bytes, one message per time of ``ns`` (ns since the
    epoch): ``map`` -> ``base_link`` at the ``estimate`` and ``map`` -> ``truth`` at the ``truth``
    (each ``(x, y, heading)`` arrays: m, m, rad counter-clockwise from east)."""
    parts: list[np.ndarray | bytes] = []
    for frames, (x, y, h) in zip(_TF_FRAMES, (estimate, truth), strict=True):
        parts += [frames, pb.planar_poses(_TF_TRANSLATION, _TF_ROTATION, x, y, h)]
    return pb.stamped_messages(_TF_STAMP, ns, parts, (0, 2, 4), _TRANSFORMS)  # a transform: frames, pose


@functools.lru_cache(maxsize=32)
def protobuf_schema(message: type[Message]) -> foxglove.Schema:
    """The MCAP schema of a protobuf message class (its file descriptor set, as Foxglove and
    ``mcap_protobuf`` read it); built once per class."""
    return foxglove.Schema(name=message.DESCRIPTOR.full_name, encoding=SchemaEncoding.Protobuf,
                           data=build_file_descriptor_set(message).SerializeToString())


def _activity(b: SnapshotBatch) -> bytes:
    """``mcan.ActivityBlock`` wire bytes: every snapshot of a block, exact float32, as packed
    arrays (:func:`decode_activity_block` unpacks it)."""
    values = {"step": b.steps, "row0": b.row0.ravel(), "col0": b.col0.ravel(), "rows": b.rows.ravel(),
              "cols": b.cols.ravel()}
    head = pb.ActivityBlock(n_sheets=b.n_sheets, ring_neurons=b.ring.shape[1]).SerializeToString()
    parts = [head]
    for name, typ in pb.ACTIVITY_FIELDS:
        parts.append(pb.packed(_ACT[name], np.asarray(values[name]), pb.STEP_DTYPES[typ]))
    parts.append(pb.field_bytes(_ACT["data"], b.data.astype("<f4", copy=False).tobytes()))
    parts.append(pb.field_bytes(_ACT["ring"], b.ring.astype("<f4", copy=False).tobytes()))
    return b"".join(parts)


def _step_block(b: StepBlock, ns: np.ndarray, n_scales: int) -> bytes:
    """``mcan.StepBlock`` wire bytes of a block (packed arrays)."""
    head = pb.StepBlockMsg(frame_id="map", n_scales=n_scales).SerializeToString()
    parts = [head]
    values = {"step": b.steps, "log_time_ns": ns, "v": b.v, "w": b.w, "est_x": b.est_x, "est_y": b.est_y,
              "est_heading": b.est_heading, "true_x": b.true_x, "true_y": b.true_y, "true_heading": b.true_heading,
              "error_m": b.error,
              "heading_error_rad": b.heading_error, "scale_index": b.scale_index, "wraps": b.wraps.ravel()}
    for name, typ in pb.STEP_FIELDS:
        parts.append(pb.packed(pb.field_number(pb.StepBlockMsg, name), values[name], pb.STEP_DTYPES[typ]))
    return b"".join(parts)


def _lonlat_transformer(crs: str | None) -> Any:
    """A pyproj transformer from ``crs`` to WGS 84 longitude/latitude, or ``None``."""
    return lonlat_transformer(crs, without="no /location topics")


def decode_activity_block(msg: Message) -> list[tuple[int, list[tuple[int, int, np.ndarray]], np.ndarray]]:
    """A decoded ``mcan.ActivityBlock`` as ``(step, [(row0, col0, window), ...], ring)`` per
    snapshot (one window per sheet: float32, rows = y, columns = x, cut on the torus:
    :func:`pipeline.logs.records.place` puts it on the sheet)."""
    m = int(msg.n_sheets)
    data = np.frombuffer(msg.data, "<f4")
    rings = np.frombuffer(msg.ring, "<f4").reshape(len(msg.step), -1)
    boxes = zip(msg.row0, msg.col0, msg.rows, msg.cols, strict=True)
    out, pos = [], 0
    for i, step in enumerate(msg.step):
        crops = []
        for r0, c0, nr, nc in itertools.islice(boxes, m):
            crops.append((int(r0), int(c0), data[pos : pos + nr * nc].reshape(nr, nc)))
            pos += nr * nc
        out.append((int(step), crops, rings[i]))
    return out


def decode_step_block(msg: Message, n_scales: int | None = None) -> dict[str, np.ndarray]:
    """A decoded ``mcan.StepBlock`` as numpy arrays (``wraps`` as ``(n, n_scales, 2)``)."""
    out = {name: np.asarray(getattr(msg, name)) for name, _ in pb.STEP_FIELDS}
    k = n_scales or int(getattr(msg, "n_scales", 0)) or 1
    out["wraps"] = out["wraps"].reshape(-1, k, 2)
    return out
