"""The snapshots of one block, packed: every bump window in one float32 array.

A block of a run holds tens of snapshots of four sheets each. The sinks write them as packed
arrays (MCAP ``/activity/values``), images (MCAP ``/activity/scale<k>``) and image buffers
(Rerun ``/activity/scale<k>/view/bump/<p>``); built from a list of :class:`Snapshot` s that
costs a Python call per window, more than the tracking of the block. :class:`SnapshotBatch`
holds them as numpy arrays (built straight from the tracker's in-loop record,
:meth:`SnapshotBatch.from_record`), and every sink works on whole arrays.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray

from mcan.tracker import ActivityRecord, TrackResult
from pipeline.logs.records import Snapshot

__all__ = ["SnapshotBatch"]

Ints = NDArray[np.int64]


@dataclass(frozen=True)
class SnapshotBatch:
    """``S`` snapshots of ``K`` sheets, packed (the layout of the MCAP's ``mcan.ActivityBlock``).

    Attributes
    ----------
    steps:
        Steps completed at each snapshot, ``(S,)``.
    row0, col0, rows, cols:
        Per snapshot and sheet, the window ``(row0, col0, values)`` of :class:`Snapshot`
        (``values`` of ``rows x cols`` cells; cell ``(i, j)`` is sheet cell
        ``((row0 + i) % size, (col0 + j) % size)``), ``(S, K)``.
    data:
        Every window's values, float32, snapshot by snapshot, sheet by sheet, row by row.
    ring:
        Ring activity per neuron, float32, ``(S, ring_neurons)``.
    est_x, est_y, est_heading:
        Estimated pose at each snapshot (local frame, m; rad), ``(S,)``.
    size:
        Neurons per sheet axis.
    """

    steps: Ints
    row0: Ints
    col0: Ints
    rows: Ints
    cols: Ints
    data: NDArray[np.float32]
    ring: NDArray[np.float32]
    est_x: NDArray[np.float64]
    est_y: NDArray[np.float64]
    est_heading: NDArray[np.float64]
    size: int

    def __len__(self) -> int:
        return int(self.steps.size)

    @property
    def n_sheets(self) -> int:
        return int(self.row0.shape[1])

    @property
    def offsets(self) -> Ints:
        """Start of each window in :attr:`data` (snapshot-major), and the end: ``(S * K + 1,)``."""
        out = np.zeros(self.rows.size + 1, np.int64)
        np.cumsum((self.rows * self.cols).ravel(), out=out[1:])
        return out

    # ----------------------------------------------------------------------------------------
    @classmethod
    def from_snapshots(cls, snaps: Sequence[Snapshot]) -> SnapshotBatch:
        """Pack ``snaps`` (at least one)."""
        crops = [c for s in snaps for c in s.crops]
        shape = (len(snaps), len(snaps[0].crops))
        box = np.array([(r0, c0, *a.shape) for r0, c0, a in crops], np.int64).reshape(*shape, 4)
        data = np.concatenate([a.astype(np.float32, copy=False).ravel() for _, _, a in crops])
        return cls(np.array([s.step for s in snaps], np.int64), box[..., 0], box[..., 1], box[..., 2], box[..., 3],
                   data, np.stack([s.ring for s in snaps]).astype(np.float32, copy=False),
                   np.array([s.est_x for s in snaps]), np.array([s.est_y for s in snaps]),
                   np.array([s.est_heading for s in snaps]), int(snaps[0].size))

    @classmethod
    def from_record(cls, rec: ActivityRecord, poses: TrackResult, first_step: int, origin: tuple[float, float],
                    size: int) -> SnapshotBatch | None:
        """The snapshots of a tracker's in-loop record, each sheet cut to its bump's support box
        (as :func:`pipeline.logs.driver.recorded_snapshots` cuts them); ``None`` when a bump
        outgrew the window (the caller cuts those from the whole sheets).

        ``poses`` holds the estimates from step ``first_step`` on (index 0 = that step).
        """
        if rec.whole or len(rec) == 0:
            return None
        win = rec.windows.shape[2]
        box, corner = rec.boxes, rec.corners
        dr, dc = (box[..., 0] - corner[..., 0]) % size, (box[..., 2] - corner[..., 1]) % size
        nr, nc = box[..., 1], box[..., 3]
        if np.any(dr + nr > win) or np.any(dc + nc > win):
            return None
        sizes = (nr * nc).ravel()
        offsets = np.zeros(sizes.size + 1, np.int64)
        np.cumsum(sizes, out=offsets[1:])
        data = np.empty(int(offsets[-1]), np.float32)
        _cut_boxes(rec.windows, dr.astype(np.int64), dc.astype(np.int64), nr.astype(np.int64), nc.astype(np.int64),
                   offsets, data)
        j = rec.steps - first_step
        ox, oy = origin
        return cls(rec.steps.astype(np.int64), box[..., 0] % size, box[..., 2] % size, nr.astype(np.int64),
                   nc.astype(np.int64), data, rec.ring, poses.x[j] - ox, poses.y[j] - oy,
                   np.asarray(poses.heading[j], np.float64), size)

    @classmethod
    def concat(cls, batches: Sequence[SnapshotBatch]) -> SnapshotBatch:
        """One batch of every snapshot of ``batches`` (in order; at least one)."""
        if len(batches) == 1:
            return batches[0]
        cat = {name: np.concatenate([getattr(b, name) for b in batches])
               for name in ("steps", "row0", "col0", "rows", "cols", "data", "ring", "est_x", "est_y", "est_heading")}
        return cls(**cat, size=batches[0].size)

    def select(self, keep: NDArray[np.bool_]) -> SnapshotBatch | None:
        """The snapshots where ``keep`` (``(S,)``) is true, or ``None`` if none is."""
        if not keep.any():
            return None
        if keep.all():
            return self
        off = self.offsets.reshape(-1)
        own = np.repeat(np.repeat(keep, self.n_sheets), np.diff(off))
        return SnapshotBatch(self.steps[keep], self.row0[keep], self.col0[keep], self.rows[keep], self.cols[keep],
                             self.data[own], self.ring[keep], self.est_x[keep], self.est_y[keep],
                             self.est_heading[keep], self.size)

    # ----------------------------------------------------------------------------------------
    def snapshots(self) -> list[Snapshot]:
        """The batch as :class:`Snapshot` s (windows are views of :attr:`data`)."""
        off, k = self.offsets, self.n_sheets
        out = []
        for i, step in enumerate(self.steps.tolist()):
            crops = tuple((int(self.row0[i, s]), int(self.col0[i, s]),
                           self.data[off[i * k + s] : off[i * k + s + 1]].reshape(int(self.rows[i, s]),
                                                                                  int(self.cols[i, s])))
                          for s in range(k))
            out.append(Snapshot(step, crops, self.ring[i], self.size, float(self.est_x[i]), float(self.est_y[i]),
                                float(self.est_heading[i])))
        return out

    def peaks(self) -> NDArray[np.float32]:
        """Largest value of each window (0 for an empty one), ``(S, K)``."""
        sizes = (self.rows * self.cols).ravel()
        out = np.zeros(sizes.size, np.float32)
        full = sizes > 0
        if full.any():
            out[full] = np.maximum.reduceat(self.data, self.offsets[:-1][full])
        return out.reshape(self.rows.shape)

    def images(self, peaks: NDArray[np.float32], which: NDArray[np.bool_] | None = None) -> NDArray[np.uint8]:
        """Every window (or those where ``which``, ``(S, K)``, is true) placed on its sheet as a
        mono8 image, ``round(255 * a / peak)`` with ``peaks`` = :meth:`peaks` (0 where a sheet is
        silent), north up: image row ``size - 1 - r`` shows sheet row ``r``. ``(S * K, size, size)``
        (or one per chosen window), snapshot by snapshot, sheet by sheet."""
        n = self.size
        scale = (255.0 / np.where(peaks > 0, peaks, 1.0).astype(np.float64)).astype(np.float32).ravel()
        at = np.arange(self.rows.size) if which is None else np.flatnonzero(which.ravel())
        out = np.zeros((at.size, n, n), np.uint8)
        _paint(self.data, self.row0.ravel()[at], self.col0.ravel()[at], self.rows.ravel()[at], self.cols.ravel()[at],
               self.offsets[at], scale[at], out)
        return out

    def last(self) -> SnapshotBatch:
        """The last snapshot, as a batch of one with data of its own (what :meth:`changed`
        compares the next batch's first with)."""
        start = self.offsets[-self.n_sheets - 1]
        return SnapshotBatch(self.steps[-1:], self.row0[-1:], self.col0[-1:], self.rows[-1:], self.cols[-1:],
                             self.data[start:].copy(), self.ring[-1:].copy(), self.est_x[-1:], self.est_y[-1:],
                             self.est_heading[-1:], self.size)

    def changed(self, before: SnapshotBatch | None) -> NDArray[np.bool_]:
        """Per snapshot and sheet, ``(S, K)``: whether the sheet's window differs (in its box or a
        value) from its window at the snapshot before, for the first snapshot the last one of
        ``before`` (``None``: none before, every window of the first is new). Only the moving
        sheet changes at a step, so most windows of the others are the one before."""
        out = np.ones(self.rows.shape, np.bool_)
        if len(self) == 0:
            return out
        first_new = before is None or len(before) == 0
        prev = self if first_new else before
        assert prev is not None
        last = 0 if first_new else len(prev) - 1  # with nothing before, the first is compared with itself ...
        boxes = np.stack((self.row0, self.col0, self.rows, self.cols), axis=-1).astype(np.int64)
        pbox = np.stack((prev.row0[last], prev.col0[last], prev.rows[last], prev.cols[last]), axis=-1).astype(np.int64)
        k = self.n_sheets
        poff = prev.offsets[last * k : (last + 1) * k + 1]
        _changed(boxes, self.data, self.offsets, pbox, prev.data, poff, out)
        if first_new:
            out[0] = True  # ... and is new all the same
        return out

    def sheet_windows(self, k: int, keep: NDArray[np.bool_]) -> tuple[Ints, NDArray[np.float32]]:
        """Sheet ``k``'s windows at the snapshots where ``keep`` (``(S,)``) is true: their boxes
        ``(n, 4)`` (row0, col0, rows, cols) and their values one after the other, row by row."""
        at = np.flatnonzero(keep)
        box = np.column_stack((self.row0[at, k], self.col0[at, k], self.rows[at, k], self.cols[at, k])).astype(np.int64)
        windows = at * self.n_sheets + k
        starts = self.offsets[windows]
        sizes = box[:, 2] * box[:, 3]
        out = np.empty(int(sizes.sum()), self.data.dtype)
        _gather(self.data, starts, sizes, out)
        return box, out


@numba.njit(cache=True, nogil=True)
def _changed(boxes: Ints, data: NDArray[np.float32], offsets: Ints, prev_boxes: Ints, prev_data: NDArray[np.float32],
             prev_offsets: Ints, out: NDArray[np.bool_]) -> None:
    """``out[i, k]``: window ``(i, k)`` (``boxes[i, k]`` = row0, col0, rows, cols; values at
    ``offsets[i * K + k]``) differs from window ``(i - 1, k)``; for ``i = 0`` from
    ``prev_boxes[k]`` (values at ``prev_offsets[k]`` in ``prev_data``)."""
    n_snaps, n_sheets = boxes.shape[0], boxes.shape[1]
    for i in range(n_snaps):
        for k in range(n_sheets):
            if i == 0:
                pb, pd, po = prev_boxes[k], prev_data, prev_offsets[k]
            else:
                pb, pd, po = boxes[i - 1, k], data, offsets[(i - 1) * n_sheets + k]
            b = boxes[i, k]
            same = pb[0] == b[0] and pb[1] == b[1] and pb[2] == b[2] and pb[3] == b[3]
            if same:
                o = offsets[i * n_sheets + k]
                for j in range(b[2] * b[3]):
                    if data[o + j] != pd[po + j]:
                        same = False
                        break
            out[i, k] = not same


@numba.njit(cache=True, nogil=True)
def _gather(data: NDArray[np.float32], starts: Ints, sizes: Ints, out: NDArray[np.float32]) -> None:
    """Copy ``data[starts[i]:starts[i] + sizes[i]]`` for each ``i``, one after the other, into ``out``."""
    o = 0
    for i in range(starts.size):
        s = starts[i]
        for j in range(sizes[i]):
            out[o + j] = data[s + j]
        o += sizes[i]


@numba.njit(cache=True, nogil=True)
def _cut_boxes(windows: NDArray[np.float32], dr: Ints, dc: Ints, nr: Ints, nc: Ints, offsets: Ints,
               out: NDArray[np.float32]) -> None:
    """Copy box ``(dr, dc, nr, nc)[i, k]`` of each window ``windows[i, k]`` (row by row) to
    ``out[offsets[i * K + k]:]``."""
    n_snaps, n_sheets = dr.shape
    for i in range(n_snaps):
        for k in range(n_sheets):
            o, r, c, h, w = offsets[i * n_sheets + k], dr[i, k], dc[i, k], nr[i, k], nc[i, k]
            for a in range(h):
                for b in range(w):
                    out[o + a * w + b] = windows[i, k, r + a, c + b]


@numba.njit(cache=True, nogil=True)
def _paint(data: NDArray[np.float32], row0: Ints, col0: Ints, rows: Ints, cols: Ints, offsets: Ints,
           scale: NDArray[np.float32], out: NDArray[np.uint8]) -> None:
    """Window ``w`` (``data[offsets[w]:]``, ``rows[w] x cols[w]`` at ``(row0[w], col0[w])`` on the
    torus) times ``scale[w]``, rounded, into image ``out[w]`` (image row ``n - 1 - r`` = sheet row ``r``)."""
    n = out.shape[1]
    for w in range(rows.size):
        o, h, wd, s = offsets[w], rows[w], cols[w], scale[w]
        for a in range(h):
            r = n - 1 - (row0[w] + a) % n
            for b in range(wd):
                out[w, r, (col0[w] + b) % n] = np.uint8(np.rint(data[o + a * wd + b] * s))
