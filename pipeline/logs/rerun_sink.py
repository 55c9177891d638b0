"""Rerun sink: one ``run.rrd`` per tracked drive and model, streamed as the run goes.

The recording is written with rerun-sdk |RERUN_VERSION| (the ``.rrd`` format follows the SDK
version; a viewer of the same version opens it). Importing this module with another rerun-sdk
version raises :class:`ImportError`. Each run, model and drive gets its own recording id
(:attr:`RunMeta.recording_id`), so the two models of a drive open side by side.

Timelines: ``step`` (steps completed) and ``time`` (Unix time: the data's own when known,
else the run's start, plus ``step * dt``).

Rerun draws 2-D views with +y downwards and ignores a transform on a view's own origin, so
every 2-D view has its content under a child entity ``.../view`` that carries a static y-flip
(``Transform3D(scale=[1, -1, 1])``, nothing else): north is up, east right, headings
counter-clockwise from east. The logged coordinates are the true ones, in metres (local frame
``map``, origin in ``/run``): a hovered point shows its position in metres. The default layout,
stored in every file, is the same for all drives of a model (with or without a CRS) and is
built once per process (:func:`layout_file`).

* ``/world/view/truth/path`` (static); ``/world/view/estimate/path/<j>`` - the estimated path,
  one entity per block with a row at every snapshot step (every ``snapshot_every`` steps) and
  at the block's last step, each the block's path from the end of the one before up to that
  step: the path is complete at every snapshot. The last row of each block is queued last
  (the block-end mark :data:`pipeline.logs.repair.BLOCK_END` a repair cuts at).
  ``/world/view/position`` (truth and estimate, per step), ``/world/view/start``;
  ``/world/view/grid`` - a metric grid (1, 2 or 5 times a power of ten metres, :func:`grid`)
  and ``/world/view/grid/values`` its values (``E x``, ``N y``, metres from the start).
* ``/geo`` - for a drive with a CRS (city drives: the network's projected CRS, in the drive's
  metadata), the same in WGS 84 latitude/longitude for the map view (OpenStreetMap tiles):
  ``/geo/truth/path`` (static), ``/geo/position`` (per step), ``/geo/estimate/path/<j>`` (as
  above, queued before the block-end mark).
* ``/activity/scale<k>/view/bump/<p>`` - ``DepthImage`` of sheet ``k``: the bump's support box
  (zero outside it) cut on the torus into at most four pieces ``p`` that lie inside the
  ``N x N`` sheet (:func:`torus_pieces`), each placed by its ``Transform3D`` translation
  (column, row). A sheet's pieces get rows at the first snapshot and at each snapshot where
  its window differs from the one before (its box or a value: only the moving sheet changes,
  so most snapshots of the other sheets add nothing, and the viewer's latest-at query shows the
  exact window of every snapshot); a piece has a row at each of those that has it and an empty
  row (cleared) at the first of those that does not. ``.../view/sheet`` outlines the sheet;
  ``.../view/colorbar`` the colour scale with its value range. Snapshots only (``full``).
* ``/hd_ring/view/polar`` - the ring's polar curve, radius ``1 + 0.5 * a / max(a)`` at angle
  ``i * 360 / n`` degrees, where the ring is active (and one neuron either side; elsewhere it
  is the reference circle); ``/hd_ring/view/reference`` the unit circle and compass marks;
  ``/hd_ring/view/heading`` the estimated heading. ``/activity/ring`` - the exact ring
  activity where it is active (``DepthImage`` 1 x W at its first neuron, the translation's
  x; it wraps around the ring). Snapshots only.
* per step, one entity per plot (:data:`PLOTS`), each with its legend: ``/series`` position
  error (m), ``/series/heading`` estimated and true heading (deg, wrapped to [-180, 180)),
  ``/series/heading_error`` (deg), ``/series/sheet`` moving sheet, ``/series/v`` (m/step),
  ``/series/w`` (rad/step); ``/marks`` - the sheet index at scale switches and wraparounds;
  ``/events`` (text).

Colours (:data:`COLORS`) have a WCAG contrast ratio of at least 3 against the views and the
label boxes of both of the viewer's themes (:data:`THEME_BACKGROUNDS`).
Each block is sent as it arrives and the stream is flushed to the file at least every
:data:`FLUSH_EVERY_S` seconds, so a killed run loses little (``python -m pipeline.logs
repair`` completes the file).

* ``/run`` (static) - the run description and its status (``running`` until the file is
  finished; ``ok``/``failed``/``interrupted``; ``cut short`` after a repair).
"""

from __future__ import annotations

import functools
import itertools
import json
import math
import tempfile
import time
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numba
import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from rerun.chunk import Chunk

from mcan.drive import Drive
from mcan.tracker import TrackResult
from pipeline.logs import rerun_columns as rc
from pipeline.logs import rerun_live
from pipeline.logs.activity import SnapshotBatch
from pipeline.logs.records import RunMeta, StepBlock, error_status, heading_deg, lonlat_transformer

__all__ = ["COLORS", "FLIP", "PLOTS", "RERUN_VERSION", "SERIES", "THEME_BACKGROUNDS", "Piece", "RerunSink",
           "blueprint", "check_rerun_version", "contrast_ratio", "grid", "map_zoom", "run_document", "torus_pieces"]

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

#: Application id of the recordings (and of their default layout).
APPLICATION_ID = "mcan"


def application_id(model: str) -> str:
    """Rerun application id of ``model``'s recordings (``mcan_multi``, ``mcan_single``): Rerun keeps
    one layout per application, so each model's recordings open with their own layout side by side."""
    safe = "".join(c if c.isalnum() or c in "_-" else "_" for c in model)
    return f"{APPLICATION_ID}_{safe}" if safe else APPLICATION_ID
#: Colours of the recording, legible in both of the viewer's themes: each has a WCAG contrast
#: ratio of at least 3 against the panel and label backgrounds of the dark and the light theme
#: (:data:`THEME_BACKGROUNDS`; relative luminance between about 0.12 and 0.3). Labels are drawn
#: in their entity's colour on a box of the theme's colour, so the labels use them too.
COLORS = {"truth": [30, 120, 230], "estimate": [220, 100, 0], "outline": [128, 128, 128],
          "label": [120, 120, 120], "grid": [128, 128, 128], "switch": [170, 120, 0], "wrap": [210, 60, 180],
          "heading_error": [220, 50, 50], "error": [0, 145, 125], "sheet": [128, 128, 128], "v": [40, 150, 40],
          "w": [150, 90, 230]}
#: Backgrounds of Rerun's two themes (0.41, web viewer, measured on its pictures): the views'
#: panel and the boxes labels are drawn on.
THEME_BACKGROUNDS = {"dark": {"panel": [13, 13, 13], "label": [29, 29, 29]},
                     "light": {"panel": [255, 255, 255], "label": [239, 239, 239]}}


def relative_luminance(rgb: Any) -> float:
    """WCAG 2.1 relative luminance of an sRGB colour (0-255 channels)."""
    c = np.asarray(rgb, np.float64)[:3] / 255.0
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    return float(lin @ np.array([0.2126, 0.7152, 0.0722]))


def contrast_ratio(a: Any, b: Any) -> float:
    """WCAG 2.1 contrast ratio of two sRGB colours (1 to 21)."""
    la, lb = sorted((relative_luminance(a), relative_luminance(b)), reverse=True)
    return (la + 0.05) / (lb + 0.05)


#: Colour, width (px) and draw order of the estimated path (descriptor, one value each).
_PATH_STYLE = tuple((c.component_descriptor(), c.component_batch.as_arrow_array()) for c in
                    rr.LineStrips2D.columns(colors=[COLORS["estimate"]], radii=[-1.5], draw_order=[20.0]))
_GEO_PATH_STYLE = tuple((c.component_descriptor(), c.component_batch.as_arrow_array()) for c in
                        rr.GeoLineStrings.columns(colors=[COLORS["estimate"]], radii=[-4.5]))
# The map view has no draw order and draws /geo/truth after /geo/estimate: the truth is the
# thinner line there, so the estimate shows around it.


def _style(style: tuple[tuple[rr.ComponentDescriptor, Any], ...], rows: int) -> list[rr.ComponentColumn]:
    """Columns of ``rows`` rows repeating each of ``style``'s one-value components."""
    pick = np.zeros(rows, np.int64)
    return [rc.column(d, a.take(pick)) for d, a in style]
#: The y-flip on every ``.../view`` entity (north up in Rerun's +y-down 2-D views).
FLIP = [1.0, -1.0, 1.0]
_COLORMAP: Literal["viridis"] = "viridis"
#: A block is flushed to the file when this much wall time has passed since the last flush.
FLUSH_EVERY_S = 0.2
#: A flush that takes longer than this (s) raises instead of waiting: Rerun's file writer waits
#: forever once its thread has died (a full disk), which would hang the worker.
FLUSH_TIMEOUT_S = 30.0
_STUCK: list[rr.RecordingStream] = []  # streams whose file could not be flushed, kept undropped
#: The plotted series, one scalar each per step (NaN where undefined, e.g. v at step 0), and
#: where they are: entity, title of its view, its series and their names in the legend, colours.
#: One entity per view, so that each legend names what its view shows. ``/series`` itself is
#: the position error (``/series/**`` all of them).
PLOTS = (("/series", "position error (m)", ("error_m",), ("position error",), ("error",)),
         ("/series/heading", "heading (deg)", ("heading_deg", "true_heading_deg"), ("estimate", "truth"),
          ("estimate", "truth")),
         ("/series/heading_error", "heading error (deg)", ("heading_error_deg",), ("heading error",),
          ("heading_error",)),
         ("/series/sheet", "moving sheet", ("scale_index",), ("moving sheet",), ("sheet",)),
         ("/series/v", "v (m/step)", ("v",), ("v",), ("v",)),
         ("/series/w", "w (rad/step)", ("w",), ("w",), ("w",)))
SERIES = tuple(name for *_, series, _, _ in PLOTS for name in series)
#: Pieces of a bump's window on the sheet (the torus cut into at most four rectangles).
PIECES = 4


#: Descriptors of the components written per block.
_D = {"positions": rr.Points2D.descriptor_positions(), "scalars": rr.Scalars.descriptor_scalars(),
      "text": rr.TextLog.descriptor_text(), "level": rr.TextLog.descriptor_level(),
      "buffer": rr.DepthImage.descriptor_buffer(), "format": rr.DepthImage.descriptor_format(),
      "translation": rr.Transform3D.descriptor_translation(), "vectors": rr.Arrows2D.descriptor_vectors(),
      "strips": rr.LineStrips2D.descriptor_strips(), "geo_positions": rr.GeoPoints.descriptor_positions(),
      "geo_strips": rr.GeoLineStrings.descriptor_line_strings()}


class Piece(NamedTuple):
    """One of the four pieces of a sheet's windows over ``S`` snapshots (:func:`torus_pieces`)."""

    here: np.ndarray  # (S,) bool: the snapshot's window has this piece
    row: np.ndarray  # (S,) its top-left cell on the sheet
    col: np.ndarray
    height: np.ndarray  # (S,) its size (0 where it is not here)
    width: np.ndarray
    values: np.ndarray  # the values of the pieces that are here, snapshot by snapshot, row by row


def torus_pieces(row0: np.ndarray, col0: np.ndarray, rows: np.ndarray, cols: np.ndarray, values: np.ndarray,
                 size: int) -> list[Piece]:
    """Windows ``(row0, col0, values)`` of one sheet (see :class:`~pipeline.logs.records.Snapshot`;
    ``(S,)`` arrays, ``values`` the windows one after the other, row by row) on the ``size x size``
    torus, cut into the pieces that lie inside the sheet: piece ``2 * wr + wc`` holds the rows
    that ran past the last row (``wr = 1``: placed from row 0) or not, and the columns likewise
    (``wc``); each lies inside the sheet."""
    heights = (np.minimum(rows, size - row0), np.maximum(0, row0 + rows - size))  # wr = 0, 1
    widths = (np.minimum(cols, size - col0), np.maximum(0, col0 + cols - size))
    sizes = [int(np.dot(heights[p // 2], widths[p % 2])) for p in range(PIECES)]
    if sizes[0] == values.size:  # no window runs across an edge: every value in piece 0
        split, starts = values, [0, values.size, values.size, values.size, values.size]
    else:
        starts = [0, *itertools.accumulate(sizes)]
        split = np.empty_like(values)
        bits = f"u{values.itemsize}"  # the values' bits, moved as they are (the compiled loop has no float16)
        _split_pieces(values.view(bits), np.asarray(rows, np.int64), np.asarray(cols, np.int64),
                      heights[0].astype(np.int64), widths[0].astype(np.int64), np.array(starts[:PIECES], np.int64),
                      split.view(bits))
    out = []
    for p in range(PIECES):
        wr, wc = divmod(p, 2)
        h, w = heights[wr], widths[wc]
        out.append(Piece((h > 0) & (w > 0), np.zeros_like(row0) if wr else row0, np.zeros_like(col0) if wc else col0,
                         h, w, split[starts[p] : starts[p + 1]]))
    return out


@numba.njit(cache=True, nogil=True)
def _split_pieces(values: np.ndarray, rows: np.ndarray, cols: np.ndarray, h0: np.ndarray, w0: np.ndarray,
                  starts: np.ndarray, out: np.ndarray) -> None:
    """The values of consecutive row-major windows (``rows x cols``), piece by piece into ``out``
    (piece ``p`` from ``starts[p]``, window by window, row by row): piece ``2 * wr + wc`` holds
    the window rows from ``h0`` on (``wr = 1``) or before it, and the columns likewise (``w0``)."""
    pos = starts.copy()
    o = 0
    for w in range(rows.size):
        nc = cols[w]
        for p in range(4):
            a0, a1 = (h0[w], rows[w]) if p >= 2 else (0, h0[w])
            b0, b1 = (w0[w], nc) if p % 2 else (0, w0[w])
            for a in range(a0, a1):
                for b in range(b0, b1):
                    out[pos[p]] = values[o + a * nc + b]
                    pos[p] += 1
        o += rows[w] * nc


def _ring_windows(rings: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per snapshot (row of ``rings``, shape ``(m, n)``), the first neuron of the ring's active
    run and the run's values as ``(m, 1, W)`` windows (``W`` = the longest run; a window wraps
    around the ring: value ``j`` is neuron ``(start + j) mod n``). A ring that is not one run
    of active neurons is given whole."""
    m, n = rings.shape
    active = rings > 0
    starts = active & ~np.roll(active, 1, axis=1)
    one_run = starts.sum(axis=1) == 1
    start = np.where(one_run, np.argmax(starts, axis=1), 0)
    width = int(np.where(one_run, active.sum(axis=1), n).max()) if m else 0
    cells = (start[:, None] + np.arange(width)) % n
    return start, rings[np.arange(m)[:, None], cells].reshape(m, 1, width)


def grid(extent: tuple[float, float, float, float]) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """The metric grid of the trajectory view, covering ``extent`` = (xmin, xmax, ymin, ymax)
    of the drive (local frame, m), its spacing 1, 2 or 5 times a power of ten metres (about six
    cells across the drive): its lines (``(L, 2, 2)``, m), and where its values are written
    (``(M, 2)``: the east value of each north-south line below its bottom end, the north value
    of each east-west line but the bottom one left of its left end, outside the grid; not the
    lines through the start, which its own label marks) with those labels (``E x``, ``N y``:
    metres from the start)."""
    x0, x1, y0, y1 = extent
    raw = max(x1 - x0, y1 - y0, 6.0) / 6.0
    mag = 10.0 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1.0, 2.0, 5.0, 10.0) if m * mag >= raw * (1 - 1e-9))
    gx = np.arange(math.floor(x0 / step), math.ceil(x1 / step) + 1) * step
    gy = np.arange(math.floor(y0 / step), math.ceil(y1 / step) + 1) * step
    lines = [[[x, gy[0]], [x, gy[-1]]] for x in gx] + [[[gx[0], y], [gx[-1], y]] for y in gy]
    xs = [x for x in gx if x != 0.0]  # the lines through the start (0, 0) are marked by it
    ys = [y for y in gy[1:] if y != 0.0]  # the bottom line's value follows from the spacing
    at = [[x, gy[0] - 0.3 * step] for x in xs] + [[gx[0] - 0.5 * step, y] for y in ys]
    labels = [f"E {x:g}" for x in xs] + [f"N {y:g}" for y in ys]
    return np.array(lines, np.float64), np.array(at, np.float64), labels


@functools.lru_cache(maxsize=16)
def _lonlat(crs: str | None) -> Any:
    """:func:`pipeline.logs.records.lonlat_transformer` for the ``.rrd``."""
    return lonlat_transformer(crs, without="the .rrd has no map view")


def _layout_key(meta: RunMeta, zoom: float | None) -> tuple[Any, ...]:
    """What the default layout depends on (the same for every drive of a model and map zoom)."""
    return (meta.model, meta.settings.snapshots, meta.size, tuple(meta.scales), round(_range(meta), 12),
            _lonlat(meta.crs) is not None, zoom)


#: Metres per pixel of a Web Mercator map at zoom 0 on the equator (256-pixel tiles).
MERCATOR_M_PER_PIXEL = 156543.03392
#: Pixels the map view's shorter side is taken to have in the default layout (a quarter of a
#: 1600 x 1000 window, less its title).
MAP_VIEW_PIXELS = 330.0


def map_zoom(span_m: float, lat_deg: float, pixels: float = MAP_VIEW_PIXELS) -> float:
    """Web Mercator zoom level at which a drive whose larger side is ``span_m`` metres, at
    latitude ``lat_deg``, fits ``pixels`` pixels with a margin (one decimal, 1 to 19)."""
    needed = 1.3 * max(span_m, 50.0) / pixels  # metres per pixel
    z = math.log2(MERCATOR_M_PER_PIXEL * math.cos(math.radians(lat_deg)) / needed)
    return round(min(max(z, 1.0), 19.0), 1)


_LAYOUTS: dict[tuple[Any, ...], bytes] = {}


def layout_file(meta: RunMeta, zoom: float | None = None) -> bytes:
    """The default layout of ``meta``'s model as the bytes of a ``.rbl`` blueprint file, built
    once per process, model and map ``zoom`` (:func:`_layout_key`)."""
    key = _layout_key(meta, zoom)
    if key not in _LAYOUTS:
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "layout.rbl"
            blueprint(meta, zoom).save(application_id(meta.model), path)
            _LAYOUTS[key] = path.read_bytes()
    return _LAYOUTS[key]


def _plots() -> list[rrb.TimeSeriesView]:
    """The time-series views (:data:`PLOTS`), each with its legend; the moving sheet's with the
    scale switches and wraparounds (``/marks``)."""
    legend = rrb.PlotLegend(visible=True, corner=rrb.Corner2D.LeftTop)
    return [rrb.TimeSeriesView(origin=entity, contents=[entity, "/marks"] if entity == "/series/sheet" else [entity],
                               name=title, plot_legend=legend) for entity, title, *_ in PLOTS]


def blueprint(meta: RunMeta, zoom: float | None = None) -> rrb.Blueprint:
    """Default layout: the trajectory in metres (and, for a drive with a CRS, on a map at
    ``zoom``: :func:`map_zoom`), the time series, the run and its events; at the ``full``
    level the sheets and the ring too."""
    traj: rrb.Container | rrb.View = rrb.Spatial2DView(origin="/world", name="trajectory (m), north up")
    if _lonlat(meta.crs) is not None:
        traj = rrb.Horizontal(traj, rrb.MapView(origin="/geo", name="map (OpenStreetMap)", zoom=zoom,
                                                background=rrb.MapProvider.OpenStreetMap))
    text = rrb.Horizontal(rrb.TextDocumentView(origin="/run", name="run"),
                          rrb.TextLogView(origin="/events", name="events"))
    right = rrb.Vertical(traj, rrb.Grid(*_plots(), grid_columns=2), text, row_shares=[5, 4, 2])
    time_panel = rrb.TimePanel(timeline="step", play_state="following", state="collapsed")
    if not meta.settings.snapshots:
        return rrb.Blueprint(right, time_panel, collapse_panels=True)
    n = meta.size
    sheet_bounds = rrb.VisualBounds2D(x_range=[-2.0, n + 24.0], y_range=[-n - 2.0, 2.0])
    sheets = [rrb.Spatial2DView(origin=f"/activity/scale{k}", visual_bounds=sheet_bounds, name=f"sheet {k}: {s:g} m")
              for k, s in enumerate(meta.scales)]
    ring = rrb.Spatial2DView(origin="/hd_ring", name="heading ring",
                             visual_bounds=rrb.VisualBounds2D(x_range=[-1.9, 1.9], y_range=[-1.9, 1.9]))
    left = rrb.Grid(*sheets, ring, grid_columns=2 if len(sheets) < 4 else 3)
    return rrb.Blueprint(rrb.Horizontal(left, right, column_shares=[1, 1]), time_panel, collapse_panels=True)


def _range(meta: RunMeta) -> float:
    """Top of the activity colour range: the start bump's peak, with room for growth."""
    return float(meta.extra.get("activity_peak") or 0.0) * 1.25 or 1.0


def _static_chunk(entity: str, *archetypes: Any) -> Chunk:
    """``archetypes`` as one static chunk of ``entity`` (what ``log(entity, *archetypes, static=True)`` logs)."""
    columns = []
    for archetype in archetypes:
        for batch in archetype.as_component_batches():
            array = batch.as_arrow_array()
            columns.append(rc.column(batch.component_descriptor(), array, [len(array)]))
    return Chunk.from_columns(entity, [], columns)


@functools.lru_cache(maxsize=16)
def _static_chunks(snapshots: bool, n: int, hi: float, n_sheets: int, ring_peak: float) -> tuple[Chunk, ...]:
    """What every recording of a model holds statically besides its drive: the plots' styles and,
    with snapshots, the sheets' frames, colour bars and styles and the ring's drawing. Built once
    per process (the archetypes' converters cost more than the sending)."""
    out = [_static_chunk(entity, rr.SeriesLines(names=list(names), colors=[COLORS[c] for c in colors]))
           for entity, _, _, names, colors in PLOTS]
    out.append(_static_chunk("/marks", rr.SeriesPoints(
        names=["scale switch", "wraparound (sheet)"], colors=[COLORS["switch"], COLORS["wrap"]],
        markers=["up", "cross"], marker_sizes=[5.0, 6.0])))
    if not snapshots:
        return tuple(out)
    bar = np.linspace(0.0, hi, 64, dtype=np.float32).reshape(64, 1)
    shade: dict[str, Any] = {"colormap": _COLORMAP, "depth_range": [0.0, hi], "meter": 1.0}
    parts: dict[str, list[Any]] = {  # the same for every sheet
        "": [rr.Transform3D(scale=FLIP)],
        "/sheet": [rr.Boxes2D(mins=[[0.0, 0.0]], sizes=[[n, n]], colors=[COLORS["outline"]], radii=[-1.0])],
        **{f"/bump/{p}": [rr.DepthImage.from_fields(**shade, draw_order=-5.0)] for p in range(PIECES)},
        "/colorbar": [rr.DepthImage(bar, **shade),
                      rr.Transform3D(translation=[n + 3.0, 0.0, 0.0], scale=[4.0, n / 64.0, 1.0])],
        "/labels": [rr.Points2D([[n + 13.0, 1.0], [n + 13.0, n - 1.0]], radii=[0.0], labels=["0", f"{hi:.3g}"],
                                colors=[COLORS["label"]])],
        # the sheet's zero colour: one zero pixel, stretched over the sheet
        "/background": [rr.DepthImage(np.zeros((1, 1), np.float32), **shade, draw_order=-30.0),
                        rr.Transform3D(scale=[n, n, 1.0])],
    }
    out += [_static_chunk(f"/activity/scale{k}/view{path}", *archetypes)
            for k in range(n_sheets) for path, archetypes in parts.items()]
    theta = np.linspace(0.0, 2.0 * math.pi, 361)
    out += [
        _static_chunk("/hd_ring/view", rr.Transform3D(scale=FLIP)),
        _static_chunk("/hd_ring/view/reference", rr.LineStrips2D(
            [np.column_stack((np.cos(theta), np.sin(theta)))], colors=[COLORS["outline"]], radii=[-1.5],
            draw_order=40.0)),  # above the curve
        _static_chunk("/hd_ring/view/compass", rr.Points2D(
            [[1.7, 0.0], [0.0, 1.7], [-1.7, 0.0], [0.0, -1.7]], radii=[0.0],
            labels=["E 0°", "N 90°", "W 180°", "S 270°"], colors=[COLORS["label"]])),
        _static_chunk("/hd_ring/view/polar", rr.Points2D.from_fields(colors=[COLORS["estimate"]], radii=[-2.0])),
        _static_chunk("/hd_ring/view/heading", rr.Arrows2D.from_fields(colors=[COLORS["estimate"]], radii=[-1.5])),
        _static_chunk("/activity/ring", rr.DepthImage.from_fields(
            colormap=_COLORMAP, depth_range=[0.0, ring_peak * 1.25], meter=1.0)),
    ]
    return tuple(out)


def run_document(meta: RunMeta, status: dict[str, str]) -> str:
    """Markdown description of the run (``/run``)."""
    info = {
        "drive": meta.drive_name, "model": meta.model, "recording id": meta.recording_id,
        "steps": meta.n_steps, "dt (s)": meta.dt, "seed": meta.seed, "level": meta.settings.level,
        "snapshot every (steps)": meta.settings.snapshot_every, "scales (m/neuron)": list(meta.scales),
        "sheet size (neurons)": meta.size, "frame": "map: x east, y north (m)",
        "origin (x, y)": list(meta.origin), "CRS": meta.crs or "unknown",
        "time origin": f"{meta.time_origin_ns} ns ({meta.time_source})", "config sha256": meta.config_hash,
    }
    lines = ["# MCAN run", ""] + [f"- **{k}**: {v}" for k, v in {**info, **status}.items()]
    lines += ["", "## versions", ""] + [f"- {k}: {v}" for k, v in meta.versions.items()]
    lines += ["", "## configuration", "", "```json", json.dumps(meta.config, indent=1, sort_keys=True), "```"]
    return "\n".join(lines)


class RerunSink:
    """Writes ``path`` (a Rerun ``.rrd`` recording) from the records of one run, block by block.

    Parameters
    ----------
    path:
        Output file (overwritten).
    float16:
        Store the activity crops as float16 instead of float32.
    """

    def __init__(self, path: str | Path, *, float16: bool = False) -> None:
        self.path = Path(path)
        self.dtype = np.float16 if float16 else np.float32
        self._rec: rr.RecordingStream | None = None
        self._meta: RunMeta | None = None
        self._path: list[np.ndarray] = []
        self._geo_path: list[np.ndarray] = []
        self._pieces_shown: dict[tuple[int, int], bool] = {}  # (sheet, piece): drawn at the last row
        self._last_snapshot: SnapshotBatch | None = None  # the last snapshot written (its windows are shown)
        self._closed: rr.RecordingStream | None = None
        self._to_lonlat: Any = None
        self._segments = 0
        self._chunks: list[Chunk] = []
        self._last_step = 0
        self._flushed = time.perf_counter()

    # ----------------------------------------------------------------------------------------
    def on_start(self, meta: RunMeta, drive: Drive) -> None:
        self._meta = meta
        self.path.parent.mkdir(parents=True, exist_ok=True)
        ox, oy = meta.origin
        tx, ty = drive.x - ox, drive.y - oy
        rec = rr.RecordingStream(application_id(meta.model), recording_id=meta.recording_id)
        self._rec = rec
        rerun_live.open_sinks(rec, self.path, meta.settings)  # the file; the viewer with logs.live
        self._to_lonlat = _lonlat(meta.crs)
        zoom = None
        if self._to_lonlat is not None and drive.n_steps:
            lat = float(self._to_lonlat.transform(drive.x[0], drive.y[0])[1])
            zoom = map_zoom(max(float(np.ptp(drive.x)), float(np.ptp(drive.y))), lat)
        rec.log_file_from_contents(file_path="layout.rbl", file_contents=layout_file(meta, zoom))  # the default layout
        rec.set_log_time_enabled(False)
        rec.send_recording_name(f"MCAN {meta.model} {meta.drive_name}")
        rec.send_recording_start_time_nanos(int(meta.time_origin_ns))
        rec.log("/run", rr.TextDocument(run_document(meta, {"status": "running"}), media_type=rr.MediaType.MARKDOWN),
                static=True)
        self._static_world(rec, (float(tx.min()), float(tx.max()), float(ty.min()), float(ty.max())))
        rec.log("/world/view/truth/path", rr.LineStrips2D([np.column_stack((tx, ty)).astype(np.float32)],
                                                         colors=[COLORS["truth"]], radii=[-3.0], draw_order=10.0),
                static=True)
        if self._to_lonlat is not None:
            lon, lat = self._to_lonlat.transform(drive.x, drive.y)
            rec.log("/geo/truth/path", rr.GeoLineStrings(lat_lon=[np.column_stack((lat, lon))],
                                                         colors=[COLORS["truth"]], radii=[-2.0]), static=True)
            rec.log("/geo/position", rr.GeoPoints.from_fields(colors=[COLORS["truth"], COLORS["estimate"]],
                                                              radii=[-6.0, -6.0]), static=True)
        ring_peak = float(meta.extra.get("ring_peak") or 1.0)
        rec.send_chunks(_static_chunks(meta.settings.snapshots, meta.size, _range(meta), len(meta.scales), ring_peak))

    @staticmethod
    def _static_world(rec: rr.RecordingStream, extent: tuple[float, float, float, float]) -> None:
        """The trajectory view's frame: the y-flip only (the coordinates are the local frame's
        metres), the metric grid with its values, the start and the position styles."""
        rec.log("/world/view", rr.Transform3D(scale=FLIP), static=True)
        lines, at, labels = grid(extent)
        rec.log("/world/view/grid", rr.LineStrips2D(lines.astype(np.float32), colors=[[*COLORS["grid"], 90]],
                                                    radii=[-0.5], draw_order=0.0), static=True)
        rec.log("/world/view/grid/values", rr.Points2D(at.astype(np.float32), radii=[0.0], colors=[COLORS["label"]],
                                                       labels=labels), static=True)
        rec.log("/world/view/start", rr.Points2D([[0.0, 0.0]], colors=[COLORS["label"]], radii=[-5.0],
                                                 labels=["start"]), static=True)
        rec.log("/world/view/position", rr.Points2D.from_fields(
            colors=[COLORS["truth"], COLORS["estimate"]], radii=[-7.0, -7.0], draw_order=30.0,
            labels=["truth", "estimate"], show_labels=False), static=True)

    # ----------------------------------------------------------------------------------------
    def _idx(self, steps: np.ndarray) -> list[rc.TimeColumn]:
        assert self._meta is not None
        return rc.time_columns(steps, self._meta.step_ns(steps))

    def _put(self, entity: str, indexes: list[rc.TimeColumn], *columns: rr.ComponentColumn) -> None:
        """Queue the columns of one entity as a chunk; :meth:`on_steps` sends the block's chunks."""
        self._chunks.append(Chunk.from_columns(entity, indexes, columns))

    def on_steps(self, block: StepBlock) -> None:
        rec, meta = self._rec, self._meta
        if rec is None or meta is None or len(block) == 0:
            return
        b = block
        idx = self._idx(b.steps)
        deg = 180.0 / math.pi
        pos = np.column_stack((b.true_x, b.true_y, b.est_x, b.est_y)).reshape(-1, 2)  # truth, estimate per step
        self._put("/world/view/position", idx, rc.column(_D["positions"], rc.vectors(pos), 2))
        moved = b.scale_index >= 0
        heading = heading_deg(np.column_stack((b.est_heading, b.true_heading)))
        values = np.column_stack((b.error, heading, b.heading_error * deg,
                                  np.where(moved, b.scale_index, np.nan), b.v, b.w))  # the order of SERIES
        first = 0
        for entity, _, series, _, _ in PLOTS:
            cols = values[:, first : first + len(series)]
            first += len(series)
            self._put(entity, idx, rc.column(_D["scalars"], rc.scalars(cols), len(series)))
        self._events(b)
        if b.activity is not None:
            self._snapshots(b.activity)
        self._path_rows(b)
        rec.send_chunks(self._chunks)  # one call per block: cheaper than one per entity
        self._chunks = []
        self._last_step = int(b.steps[-1])
        now = time.perf_counter()
        if now - self._flushed >= FLUSH_EVERY_S:  # on disk at most about this far behind
            rerun_live.flush(rec, FLUSH_TIMEOUT_S, meta.settings, self.path)
            self._flushed = now

    def _path_rows(self, b: StepBlock) -> None:
        """The estimated path: one entity per block, ``/world/view/estimate/path/<j>``, with a
        row at each snapshot step of the block (every ``snapshot_every`` steps) and at its last
        step, each the block's path from the end of the one before up to that step, through
        the estimate every ``snapshot_every`` steps. Queued last, so a file that holds it holds
        the whole block (the step a repair cuts at). The map gets the same rows (``/geo``)."""
        meta = self._meta
        assert meta is not None
        k = meta.settings.snapshot_every
        at = np.flatnonzero((b.steps % k == 0) | (b.steps == b.steps[-1]))
        xy = np.column_stack((b.est_x[at], b.est_y[at]))
        pts = np.vstack((*self._path[-1:], xy))
        first = len(pts) - len(xy)  # 1 after the first block: the end of the block before
        self._path = [pts[-1:]]
        prefixes = [pts[: first + i + 1] for i in range(len(at))]
        idx = self._idx(b.steps[at])
        if self._to_lonlat is not None:
            lon, lat = self._to_lonlat.transform(b.true_x + meta.origin[0], b.true_y + meta.origin[1])
            elon, elat = self._to_lonlat.transform(b.est_x + meta.origin[0], b.est_y + meta.origin[1])
            fixes = np.column_stack((lat, lon, elat, elon)).reshape(-1, 2)
            self._put("/geo/position", self._idx(b.steps),
                      rc.column(_D["geo_positions"], rc.latlon(fixes), 2))
            gpts = np.vstack((*self._geo_path[-1:], np.column_stack((elat[at], elon[at]))))
            self._geo_path = [gpts[-1:]]
            self._put(f"/geo/estimate/path/{self._segments}", idx,
                      rc.column(_D["geo_strips"], rc.geo_strips([gpts[: first + i + 1] for i in range(len(at))])),
                      *_style(_GEO_PATH_STYLE, len(at)))
        self._put(f"/world/view/estimate/path/{self._segments}", idx,
                  rc.column(_D["strips"], rc.strips([p.astype(np.float32) for p in prefixes])),
                  *_style(_PATH_STYLE, len(at)))
        self._segments += 1

    def _events(self, b: StepBlock) -> None:
        if not b.events:
            return
        idx = self._idx(np.array([e.step for e in b.events], np.int64))
        self._put("/events", idx, rc.column(_D["text"], rc.strings([e.text for e in b.events])),
                  rc.column(_D["level"], rc.strings(["INFO" if e.kind == "scale" else "WARN" for e in b.events])))
        marks = np.full((len(b.events), 2), np.nan)
        for i, e in enumerate(b.events):
            marks[i, 0 if e.kind == "scale" else 1] = e.sheet
        self._put("/marks", idx, rc.column(_D["scalars"], rc.scalars(marks), 2))

    def _snapshots(self, t: SnapshotBatch) -> None:
        """The bump windows (cut into the pieces that lie inside the sheet: the sheet is a
        torus, :func:`torus_pieces`), the ring's activity, its polar curve and the heading arrow."""
        steps = t.steps
        idx = self._idx(steps)
        changed = t.changed(self._last_snapshot)  # a sheet that did not move is drawn as before
        self._last_snapshot = t.last()
        for k in range(t.n_sheets):
            new = changed[:, k]
            if not new.any():
                continue
            box, values = t.sheet_windows(k, new)  # sheet k's new windows, snapshot by snapshot
            pieces = torus_pieces(*box.T, values.astype(self.dtype, copy=False), t.size)
            at = steps[new]
            for p, piece in enumerate(pieces):
                here = piece.here
                # a row where the piece is, and where it was at the row before (an empty row: cleared)
                rows = here | np.concatenate(([self._pieces_shown.get((k, p), False)], here[:-1]))
                self._pieces_shown[(k, p)] = bool(here[-1])
                if not rows.any():
                    continue
                lengths = here[rows].astype(np.int64)  # 0: no piece here (cleared)
                hw = np.column_stack((piece.height[here], piece.width[here]))
                corners = np.column_stack((piece.col[here], piece.row[here], np.zeros(len(hw))))
                every = rows.size == steps.size and rows.all()  # a row at every snapshot of the block
                self._put(f"/activity/scale{k}/view/bump/{p}", idx if every else self._idx(at[rows]),
                          rc.column(_D["buffer"], rc.packed_blobs(piece.values, hw[:, 0] * hw[:, 1]), lengths),
                          rc.column(_D["format"], rc.image_formats(hw, self.dtype), lengths),
                          rc.column(_D["translation"], rc.vectors(corners), lengths))
        rings = t.ring
        m, n = rings.shape
        start, window = _ring_windows(rings)
        width = window.shape[2]
        self._put("/activity/ring", idx,
                  rc.column(_D["buffer"], rc.packed_blobs(window.astype(np.float32, copy=False).reshape(-1),
                                                          np.full(m, width, np.int64))),
                  rc.column(_D["format"], rc.image_formats(np.broadcast_to([1, width], (m, 2)), np.float32)),
                  rc.column(_D["translation"], rc.vectors(np.column_stack((start, np.zeros((m, 2)))))))
        drawn = rings > 0  # and one neuron either side: elsewhere the curve is the reference circle
        drawn |= np.roll(drawn, 1, axis=1) | np.roll(drawn, -1, axis=1)
        snap, neuron = np.nonzero(drawn)  # snapshot by snapshot, in neuron order
        peak = rings.max(axis=1)
        radius = 1.0 + 0.5 * rings[snap, neuron] / np.where(peak > 0, peak, 1.0)[snap]
        theta = neuron * (2.0 * math.pi / n)
        pts = np.column_stack((radius * np.cos(theta), radius * np.sin(theta)))
        self._put("/hd_ring/view/polar", idx, rc.column(_D["positions"], rc.vectors(pts), drawn.sum(axis=1)))
        h = t.est_heading
        self._put("/hd_ring/view/heading", idx,
                  rc.column(_D["vectors"], rc.vectors(1.45 * np.column_stack((np.cos(h), np.sin(h))))))

    # ----------------------------------------------------------------------------------------
    def on_finish(self, result: TrackResult | None, error: BaseException | None = None) -> None:
        rec, meta = self._rec, self._meta
        if rec is None or meta is None:
            return
        self._rec = None
        try:
            status = error_status(error, result)
            status["steps_in_file"] = str(self._last_step)
            rec.set_time("step", sequence=self._last_step)
            rec.set_time("time", timestamp=np.datetime64(int(meta.step_ns(self._last_step)), "ns"))
            text = f"run {status['status']} after {self._last_step} steps"
            if error is not None:
                text += f": {status.get('error_type', '')}: {status.get('error', '')}"
            rec.log("/events", rr.TextLog(text, level="ERROR" if error is not None else "INFO"))
            rec.log("/run", rr.TextDocument(run_document(meta, status), media_type=rr.MediaType.MARKDOWN),
                    static=True)
        finally:
            try:
                rerun_live.flush(rec, FLUSH_TIMEOUT_S, meta.settings, self.path)
            except BaseException:
                _STUCK.append(rec)  # a writer that cannot write: disconnect() would wait for it forever
                raise
            rec.disconnect()
            self._closed = rec  # dropped with the sink (its clean-up then runs after the file is finished)
