"""MCAP sink: one ``run.mcap`` per tracked drive, readable by Foxglove, Rerun and the mcap library.

Channels (all time stamps are simulated time, ``log_time = step * dt`` in nanoseconds):

================================  =======================  ====================================
topic                             encoding / schema         content, rate
================================  =======================  ====================================
``/pose/estimate``                protobuf foxglove.        estimated pose (frame ``world``,
                                  PoseInFrame               z = 0, yaw quaternion), every pose
``/pose/truth``                   protobuf foxglove.        ground-truth pose, every pose
                                  PoseInFrame
``/velocity``                     JSON ``mcan.Velocity``    ``{step, v, w}`` odometry of the
                                                            step that led to the pose, steps 1..T
``/metrics``                      JSON ``mcan.Metrics``     ``{step, error_m, scale_index,
                                                            scale_m}``, every pose
``/activity/scale<k>``            protobuf foxglove.        sheet ``k`` activity, ``N x N``
                                  RawImage 32FC1            float32, rows = y, columns = x,
                                                            every snapshot (``full`` only)
``/hd_ring``                      protobuf foxglove.        head-direction ring, ``1 x 360``
                                  RawImage 32FC1            float32, every snapshot (``full``)
================================  =======================  ====================================

Metadata records: ``run`` (drive, settings, seed, ...), ``config`` (resolved configuration as
JSON and its SHA-256), ``versions`` (packages) and ``status`` (``ok``/``failed``/
``interrupted``, error, steps logged), written when the file is finished.

The per-message encoders are hand-rolled for speed (a few microseconds per message instead of
building protobuf objects); they produce standard protobuf wire format, which the tests decode
with the official classes.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import IO

import mcap_protobuf.schema
import numpy as np
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from mcan.drive import Drive
from mcan.tracker import Tracker, TrackResult
from pipeline.logs import RunMeta, StepBlock, error_status

__all__ = ["TOPICS", "McapSink"]

_COMPRESSION = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}

#: Topics written at every level, and the extra ones of the ``full`` level (``{k}`` = scale).
TOPICS = {
    "light": ("/pose/estimate", "/pose/truth", "/velocity", "/metrics"),
    "full": ("/activity/scale{k}", "/hd_ring"),
}

_VELOCITY_SCHEMA = {
    "title": "mcan.Velocity",
    "description": "Odometry of the step that led to the pose at this time (per step).",
    "type": "object",
    "properties": {
        "step": {"type": "integer", "description": "steps completed"},
        "v": {"type": "number", "description": "distance travelled during the step (m/step)"},
        "w": {"type": "number", "description": "heading change during the step (rad/step)"},
    },
}
_METRICS_SCHEMA = {
    "title": "mcan.Metrics",
    "description": "Planar position error and the sheet that moved during the step.",
    "type": "object",
    "properties": {
        "step": {"type": "integer", "description": "steps completed"},
        "error_m": {"type": "number", "description": "|estimate - ground truth| (m)"},
        "scale_index": {
            "type": "integer",
            "description": "index of the sheet that moved (absent at step 0)",
        },
        "scale_m": {
            "type": "number",
            "description": "its scale in metres per neuron (absent at step 0)",
        },
    },
}


class McapSink:
    """Writes ``path`` (an MCAP file) from the records of one run.

    Parameters
    ----------
    path:
        Output file (overwritten).
    compression:
        Chunk compression: ``"zstd"`` (default), ``"lz4"`` or ``"none"``.
    chunk_size:
        Uncompressed bytes per chunk.
    """

    def __init__(self, path: str | Path, *, compression: str = "zstd", chunk_size: int = 1 << 20) -> None:
        if compression not in _COMPRESSION:
            raise ValueError(f"McapSink: compression must be one of {sorted(_COMPRESSION)}, got {compression!r}")
        self.path = Path(path)
        self.compression = compression
        self.chunk_size = int(chunk_size)
        self._file: IO[bytes] | None = None
        self._writer: Writer | None = None
        self._meta: RunMeta | None = None
        self._ch: dict[str, int] = {}
        self._seq: dict[int, int] = {}

    # ----------------------------------------------------------------------------------------
    def on_start(self, meta: RunMeta, drive: Drive) -> None:
        self._meta = meta
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open("wb")
        w = Writer(self._file, chunk_size=self.chunk_size, compression=_COMPRESSION[self.compression])
        self._writer = w
        w.start(profile="", library="mcan")
        pose_sid = mcap_protobuf.schema.register_schema(w, PoseInFrame)
        for topic in TOPICS["light"][:2]:
            self._channel(topic, MessageEncoding.Protobuf, pose_sid)
        for topic, schema in (("/velocity", _VELOCITY_SCHEMA), ("/metrics", _METRICS_SCHEMA)):
            sid = w.register_schema(schema["title"], SchemaEncoding.JSONSchema, json.dumps(schema).encode())
            self._channel(topic, MessageEncoding.JSON, sid)
        if meta.settings.snapshots:
            img_sid = mcap_protobuf.schema.register_schema(w, RawImage)
            for k in range(len(meta.scales)):
                self._channel(
                    f"/activity/scale{k}",
                    MessageEncoding.Protobuf,
                    img_sid,
                    {
                        "scale_m_per_neuron": repr(meta.scales[k]),
                        "size": str(meta.size),
                        "layout": "rows = y, columns = x",
                    },
                )
            self._channel(
                "/hd_ring",
                MessageEncoding.Protobuf,
                img_sid,
                {
                    "neurons": str(meta.ring_neurons),
                    "layout": "1 x neurons, neuron i = i * 360 / n deg",
                },
            )
        run = {
            "drive": meta.drive_name,
            "n_steps": str(meta.n_steps),
            "dt_s": repr(meta.dt),
            "seed": "" if meta.seed is None else str(meta.seed),
            "level": meta.settings.level,
            "snapshot_every": str(meta.settings.snapshot_every),
            "scales_m_per_neuron": json.dumps(list(meta.scales)),
            "size": str(meta.size),
            "ring_neurons": str(meta.ring_neurons),
            "time": "log_time = step * dt (simulated time)",
        }
        run.update({k: v if isinstance(v, str) else json.dumps(v, sort_keys=True) for k, v in meta.extra.items()})
        w.add_metadata("run", run)
        w.add_metadata("config", {"json": json.dumps(meta.config, sort_keys=True), "sha256": meta.config_hash})
        w.add_metadata("versions", dict(meta.versions))

    def _channel(self, topic: str, encoding: str, sid: int, metadata: dict[str, str] | None = None) -> int:
        assert self._writer is not None
        cid = self._writer.register_channel(topic, encoding, sid, metadata or {})
        self._ch[topic] = cid
        self._seq[cid] = 0
        return cid

    def _add(self, cid: int, ns: int, data: bytes) -> None:
        assert self._writer is not None
        seq = self._seq[cid]
        self._seq[cid] = seq + 1
        self._writer.add_message(cid, ns, data, ns, seq)

    # ----------------------------------------------------------------------------------------
    def on_steps(self, block: StepBlock) -> None:
        meta = self._meta
        if self._writer is None or meta is None or len(block) == 0:
            return
        c_est, c_tru = self._ch["/pose/estimate"], self._ch["/pose/truth"]
        c_vel, c_met = self._ch["/velocity"], self._ch["/metrics"]
        # one message object per channel, refilled per step (protobuf serialises the fields)
        pose = PoseInFrame(frame_id="world")
        pos, ori = pose.pose.position, pose.pose.orientation
        dumps = json.JSONEncoder(allow_nan=False, separators=(",", ":")).encode
        half = 0.5 * np.concatenate((block.est_heading, block.true_heading))
        qz, qw = np.sin(half).tolist(), np.cos(half).tolist()
        n = len(block)
        cols = zip(meta.step_ns(block.steps).tolist(), block.steps.tolist(), block.est_x.tolist(),
                   block.est_y.tolist(), block.true_x.tolist(), block.true_y.tolist(), block.v.tolist(),
                   block.w.tolist(), block.error.tolist(), block.scale_index.tolist(), strict=True)
        for i, (t, step, ex, ey, tx, ty, v, w, err, k) in enumerate(cols):
            pose.timestamp.FromNanoseconds(t)
            pos.x, pos.y, ori.z, ori.w = ex, ey, qz[i], qw[i]
            self._add(c_est, t, pose.SerializeToString())
            pos.x, pos.y, ori.z, ori.w = tx, ty, qz[n + i], qw[n + i]
            self._add(c_tru, t, pose.SerializeToString())
            metrics: dict[str, float | int] = {"step": step, "error_m": err}
            if k >= 0:
                self._add(c_vel, t, dumps({"step": step, "v": v, "w": w}).encode())
                metrics.update(scale_index=k, scale_m=meta.scales[k])
            self._add(c_met, t, dumps(metrics).encode())

    def _image(self, topic: str, ns: int, frame_id: str, arr: np.ndarray) -> None:
        """One foxglove.RawImage 32FC1 message (``arr``: 2-D float32)."""
        h, w = arr.shape
        msg = RawImage(frame_id=frame_id, width=w, height=h, encoding="32FC1", step=4 * w,
                       data=np.ascontiguousarray(arr, dtype="<f4").tobytes())
        msg.timestamp.FromNanoseconds(ns)
        self._add(self._ch[topic], ns, msg.SerializeToString())

    def on_snapshot(self, step: int, tracker: Tracker) -> None:
        meta = self._meta
        if self._writer is None or meta is None or not meta.settings.snapshots:
            return
        ns = int(meta.step_ns(step))
        maps = tracker.sheet_activity.astype("<f4")
        for k in range(maps.shape[0]):
            self._image(f"/activity/scale{k}", ns, f"scale{k}", maps[k])
        ring = tracker.ring_activity.astype("<f4").reshape(1, -1)
        self._image("/hd_ring", ns, "hd_ring", ring)

    def on_finish(self, result: TrackResult | None, error: BaseException | None = None) -> None:
        w, f = self._writer, self._file
        self._writer = None
        self._file = None
        try:
            if w is not None:
                w.add_metadata("status", error_status(error, result))
                w.finish()
        finally:
            if f is not None:
                f.close()


def timestamp_ns(ts: Timestamp) -> int:
    """Nanoseconds of a protobuf timestamp."""
    return int(ts.seconds) * 1_000_000_000 + int(ts.nanos)
