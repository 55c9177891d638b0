"""Rerun sink: one ``run.rrd`` per tracked drive, with a default blueprint.

The recording is written with rerun-sdk |RERUN_VERSION| (the ``.rrd`` format follows the SDK
version; a viewer of the same version opens it). Importing this module with another rerun-sdk
version raises :class:`ImportError`.

Entities (timelines ``step`` = steps completed and ``sim_time`` = ``step * dt`` seconds):

* ``/activity/scale<k>/bump`` - ``DepthImage`` (colormap Viridis) of sheet ``k``'s activity,
  cropped to the bump's bounding box (the activity is exactly zero outside it) and placed in
  sheet coordinates by the ``Transform3D`` on the same entity (translation = column, row of
  the crop's first cell); ``/activity/scale<k>/sheet`` (static) outlines the ``N x N`` sheet.
  Rows = y, columns = x (image row 0 at the top). Snapshots only (``full`` level).
* ``/hd_ring/activity`` - ``DepthImage`` ``1 x 360`` holding the exact ring activity;
  ``/hd_ring/polar`` - the ring drawn as a closed curve, radius ``1 + 0.5 * a / max(a)`` at
  angle ``i * 360 / n`` degrees, so the bulge points along the decoded heading. Snapshots only.
* ``/world/truth/path``, ``/world/estimate/path`` (static) - whole trajectories;
  ``/world/truth/position``, ``/world/estimate/position`` - the current position per step.
  ``/world`` carries a static y-flip so that +y points up in the 2-D view.
* ``/metrics/error`` - planar error (m) per step; ``/metrics/scale`` - index of the sheet that
  moved; ``/velocity/v`` (m/step), ``/velocity/w`` (rad/step).
* ``/run`` (static) - a Markdown ``TextDocument`` with drive, configuration hash, seed,
  versions and the status (``ok``/``failed``/``interrupted``) written when the file is closed.

Everything per step is sent in bulk (``send_columns``) when the run ends, or fails.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from mcan.drive import Drive
from mcan.tracker import Tracker, TrackResult
from pipeline.logs import RunMeta, StepBlock, error_status

__all__ = ["RERUN_VERSION", "RerunSink", "blueprint", "check_rerun_version"]

#: The rerun-sdk version the recordings are written with (pinned in pyproject.toml).
RERUN_VERSION = "0.41.0"


def check_rerun_version(found: str) -> None:
    """Raise :class:`ImportError` unless ``found`` is :data:`RERUN_VERSION`."""
    if found != RERUN_VERSION:
        raise ImportError(
            f"pipeline.logs.rerun_sink: rerun-sdk {found} is installed but the recordings are "
            f"pinned to rerun-sdk {RERUN_VERSION} (the .rrd format follows the SDK version)."
            f" Install it with `pip install 'rerun-sdk[catalog]=={RERUN_VERSION}'`"
            ", or set logs.rerun=false."
        )


check_rerun_version(rr.__version__)
__doc__ = (__doc__ or "").replace("|RERUN_VERSION|", RERUN_VERSION)

_COLORS = {"truth": [40, 40, 40], "estimate": [230, 60, 40]}


def blueprint(n_scales: int, *, snapshots: bool = True) -> rrb.Blueprint:
    """Default layout: activity sheets in a grid on the left; the plane, the ring and the
    error / scale / velocity plots on the right."""
    right = [
        rrb.Spatial2DView(origin="/world", name="trajectory (truth vs estimate)"),
        rrb.TimeSeriesView(origin="/metrics/error", name="error (m)"),
        rrb.TimeSeriesView(origin="/metrics/scale", name="active scale (sheet index)"),
        rrb.TimeSeriesView(origin="/velocity", name="odometry v (m/step), w (rad/step)"),
    ]
    if not snapshots:
        return rrb.Blueprint(rrb.Grid(*right), collapse_panels=True)
    sheets = [rrb.Spatial2DView(origin=f"/activity/scale{k}", name=f"sheet {k} activity") for k in range(n_scales)]
    ring = rrb.Spatial2DView(origin="/hd_ring", contents="/hd_ring/polar", name="head-direction ring")
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Grid(*sheets, ring),
            rrb.Vertical(right[0], rrb.Vertical(*right[1:])),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def _bbox(a: np.ndarray) -> tuple[int, int, int, int]:
    """``(r0, r1, c0, c1)`` of the non-zero cells (whole map if empty or wrapped)."""
    rows = np.flatnonzero(a.any(axis=1))
    cols = np.flatnonzero(a.any(axis=0))
    if rows.size == 0 or cols.size == 0:
        return 0, a.shape[0], 0, a.shape[1]
    return int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1


class RerunSink:
    """Writes ``path`` (a Rerun ``.rrd`` recording) from the records of one run.

    Parameters
    ----------
    path:
        Output file (overwritten).
    float16:
        Store the activity crops as float16 instead of float32.
    recording_id:
        Rerun recording id (default: the drive name and the configuration hash).
    """

    def __init__(self, path: str | Path, *, float16: bool = False, recording_id: str | None = None) -> None:
        self.path = Path(path)
        self.dtype = np.float16 if float16 else np.float32
        self.recording_id = recording_id
        self._rec: rr.RecordingStream | None = None
        self._meta: RunMeta | None = None
        self._blocks: list[StepBlock] = []
        self._snap_steps: list[int] = []
        self._crops: list[list[tuple[np.ndarray, int, int]]] = []
        self._rings: list[np.ndarray] = []
        self._info: dict[str, Any] = {}

    # ----------------------------------------------------------------------------------------
    def on_start(self, meta: RunMeta, drive: Drive) -> None:
        self._meta = meta
        self.path.parent.mkdir(parents=True, exist_ok=True)
        rec_id = self.recording_id or f"{meta.drive_name}-{meta.config_hash[:12]}"
        rec = rr.RecordingStream("mcan", recording_id=rec_id)
        self._rec = rec
        rec.save(
            self.path,
            default_blueprint=blueprint(len(meta.scales), snapshots=meta.settings.snapshots),
        )
        rec.set_log_time_enabled(False)
        rec.send_recording_name(f"MCAN {meta.drive_name}")
        self._crops = [[] for _ in meta.scales]
        self._info = {
            "drive": meta.drive_name,
            "steps": meta.n_steps,
            "dt (s)": meta.dt,
            "seed": meta.seed,
            "level": meta.settings.level,
            "snapshot every": meta.settings.snapshot_every,
            "scales (m/neuron)": list(meta.scales),
            "sheet size": meta.size,
            "config sha256": meta.config_hash,
        }
        # static parts
        rec.log("/world", rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
        rec.log(
            "/world/truth/path",
            rr.LineStrips2D([drive.xy], colors=[_COLORS["truth"]], radii=[-1.5], labels=["ground truth"],
                            draw_order=10.0),
            static=True,
        )
        for name in ("truth", "estimate"):
            rec.log(
                f"/world/{name}/position",
                rr.Points2D.from_fields(colors=[_COLORS[name]], radii=[-6.0]),
                static=True,
            )
        for ent, label in (
            ("/metrics/error", "error (m)"),
            ("/metrics/scale", "scale index"),
            ("/velocity/v", "v (m/step)"),
            ("/velocity/w", "w (rad/step)"),
        ):
            rec.log(ent, rr.SeriesLines(names=[label]), static=True)
        if meta.settings.snapshots:
            n = meta.size
            for k, s in enumerate(meta.scales):
                rec.log(
                    f"/activity/scale{k}/sheet",
                    rr.Boxes2D(
                        mins=[[0.0, 0.0]],
                        sizes=[[n, n]],
                        labels=[f"{s:g} m/neuron"],
                        colors=[[120, 120, 120]],
                    ),
                    static=True,
                )
        self._write_info(status={"status": "running"})

    def _write_info(self, status: dict[str, str]) -> None:
        assert self._rec is not None and self._meta is not None
        lines = ["# MCAN run", ""]
        lines += [f"- **{k}**: {v}" for k, v in {**self._info, **status}.items()]
        lines += ["", "## versions", ""] + [f"- {k}: {v}" for k, v in self._meta.versions.items()]
        lines += [
            "",
            "## configuration",
            "",
            "```json",
            json.dumps(self._meta.config, indent=1, sort_keys=True),
            "```",
        ]
        self._rec.log("/run", rr.TextDocument("\n".join(lines), media_type=rr.MediaType.MARKDOWN), static=True)

    def on_steps(self, block: StepBlock) -> None:
        if len(block):
            self._blocks.append(block)

    def on_snapshot(self, step: int, tracker: Tracker) -> None:
        meta = self._meta
        if self._rec is None or meta is None or not meta.settings.snapshots:
            return
        maps = tracker.sheet_activity
        for k in range(maps.shape[0]):
            r0, r1, c0, c1 = _bbox(maps[k])
            self._crops[k].append((maps[k, r0:r1, c0:c1].astype(self.dtype), c0, r0))
        self._rings.append(tracker.ring_activity.astype(np.float32))
        self._snap_steps.append(int(step))

    # ----------------------------------------------------------------------------------------
    def _idx(self, steps: np.ndarray) -> list[rr.TimeColumn]:
        assert self._meta is not None
        return [
            rr.TimeColumn("step", sequence=steps),
            rr.TimeColumn("sim_time", duration=steps.astype(np.float64) * self._meta.dt),
        ]

    def _send_steps(self, result: TrackResult | None) -> None:
        rec = self._rec
        assert rec is not None
        b = StepBlock.concat(self._blocks)
        if len(b) == 0:
            return
        idx = self._idx(b.steps)
        rec.send_columns("/metrics/error", indexes=idx, columns=rr.Scalars.columns(scalars=b.error))
        moved = b.scale_index >= 0
        idx_m = self._idx(b.steps[moved])
        rec.send_columns(
            "/metrics/scale",
            indexes=idx_m,
            columns=rr.Scalars.columns(scalars=b.scale_index[moved].astype(np.float64)),
        )
        rec.send_columns("/velocity/v", indexes=idx_m, columns=rr.Scalars.columns(scalars=b.v[moved]))
        rec.send_columns("/velocity/w", indexes=idx_m, columns=rr.Scalars.columns(scalars=b.w[moved]))
        for name, x, y in (("truth", b.true_x, b.true_y), ("estimate", b.est_x, b.est_y)):
            rec.send_columns(
                f"/world/{name}/position",
                indexes=idx,
                columns=rr.Points2D.columns(positions=np.column_stack((x, y))),
            )
        rec.log(
            "/world/estimate/path",
            rr.LineStrips2D(
                [np.column_stack((b.est_x, b.est_y))],
                colors=[_COLORS["estimate"]],
                radii=[-1.5],
                labels=["estimate"],
                draw_order=20.0,  # the estimate on top of the truth
            ),
            static=True,
        )

    def _send_snapshots(self) -> None:
        rec, meta = self._rec, self._meta
        assert rec is not None and meta is not None
        if not self._snap_steps:
            return
        steps = np.asarray(self._snap_steps, dtype=np.int64)
        idx = self._idx(steps)
        ch = "F16" if self.dtype == np.float16 else "F32"
        vmax = max(float(max(c[0].max() for c in crops)) for crops in self._crops) or 1.0
        for k, crops in enumerate(self._crops):
            ent = f"/activity/scale{k}/bump"
            fmts = [
                rr.components.ImageFormat(width=c[0].shape[1], height=c[0].shape[0], channel_datatype=ch) for c in crops
            ]
            bufs = [np.ascontiguousarray(c[0]).view(np.uint8).ravel() for c in crops]
            rec.log(
                ent,
                rr.DepthImage.from_fields(colormap="viridis", depth_range=[0.0, vmax], meter=1.0),
                static=True,
            )
            rec.send_columns(ent, indexes=idx, columns=rr.DepthImage.columns(buffer=bufs, format=fmts))
            trans = np.array([[c[1], c[2], 0.0] for c in crops], dtype=np.float32)
            rec.send_columns(ent, indexes=idx, columns=rr.Transform3D.columns(translation=trans))
        rings = np.stack(self._rings)
        n = rings.shape[1]
        rec.log(
            "/hd_ring/activity",
            rr.DepthImage.from_fields(
                format=rr.components.ImageFormat(width=n, height=1, channel_datatype="F32"),
                colormap="viridis",
                depth_range=[0.0, float(rings.max()) or 1.0],
                meter=1.0,
            ),
            static=True,
        )
        rec.send_columns(
            "/hd_ring/activity",
            indexes=idx,
            columns=rr.DepthImage.columns(buffer=rings.view(np.uint8)),
        )
        theta = np.arange(n + 1) * (2.0 * math.pi / n)
        amax = float(rings.max()) or 1.0
        closed = np.concatenate((rings, rings[:, :1]), axis=1)
        radius = 1.0 + 0.5 * closed / amax
        strips = np.stack((radius * np.cos(theta), radius * np.sin(theta)), axis=-1)
        rec.log("/hd_ring", rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
        rec.log(
            "/hd_ring/polar",
            rr.LineStrips2D.from_fields(colors=[[230, 60, 40]], radii=[-2.0]),
            static=True,
        )
        rec.send_columns("/hd_ring/polar", indexes=idx, columns=rr.LineStrips2D.columns(strips=list(strips)))
        rec.log(
            "/hd_ring/unit",
            rr.LineStrips2D(
                [np.column_stack((np.cos(theta), np.sin(theta)))],
                colors=[[150, 150, 150]],
                radii=[-1.0],
            ),
            static=True,
        )

    def on_finish(self, result: TrackResult | None, error: BaseException | None = None) -> None:
        rec = self._rec
        if rec is None:
            return
        self._rec = rec
        try:
            self._send_steps(result)
            self._send_snapshots()
            status = error_status(error, result)
            if error is not None:
                last = int(self._blocks[-1].steps[-1]) if self._blocks else 0
                rec.set_time("step", sequence=last)
                rec.set_time("sim_time", duration=last * (self._meta.dt if self._meta else 1.0))
                rec.log(
                    "/run/status",
                    rr.TextLog(
                        f"run {status['status']}: {status.get('error_type', '')}: {status.get('error', '')}",
                        level=rr.TextLogLevel.ERROR,
                    ),
                )
            self._write_info(status)
        finally:
            self._rec = None
            self._blocks, self._crops, self._rings, self._snap_steps = [], [], [], []
            rec.flush()
            rec.disconnect()
