"""The driver: runs the tracker in blocks and streams the records to the sinks as it goes.

A :class:`~mcan.tracker.Tracker` records the ``full`` level's snapshots inside its compiled
loop (:meth:`~mcan.tracker.Tracker.run_recorded`) and is called :data:`HANDOVER_STEPS` steps
at a time; any other tracker is run one snapshot interval at a time and its snapshots cut from
its state. The blocks fit the writer: the poses tracked so far are handed over as soon as the
writer is idle and :data:`GATHER_STEPS` of them wait (:data:`HANDOVER_STEPS` in the run's last
:data:`GATHER_STEPS` steps), and at the latest when :data:`BLOCK_STEPS` poses or
:data:`FLUSH_SECONDS` of wall time wait. A writer that keeps up gets blocks of about
:data:`GATHER_STEPS`, and short ones at the end (little is left to write when tracking ends);
a slower one gets longer blocks, each written while the next is tracked, so that its cost per
block is paid less often.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mcan.drive import Drive, wrap_angle
from mcan.tracker import ActivityRecord, Tracker, TrackResult
from pipeline.errors import STOP_SIGNALS
from pipeline.logs.activity import SnapshotBatch
from pipeline.logs.records import Event, RunMeta, Sink, Snapshot, StepBlock, build_meta
from pipeline.logs.settings import BLOCK_STEPS, FLUSH_SECONDS, LogSettings
from pipeline.logs.writer import SinkThread, switch_interval

__all__ = ["MCAP_NAME", "RRD_NAME", "signals_deferred", "take_snapshot", "track_with_logs", "window_size"]

#: Most steps per tracker call while a run is logged: after each call a block is handed over if
#: the writer is idle (see :meth:`_LoggedRun.track`), so the writer waits at most this long.
HANDOVER_STEPS = 256
#: Steps a block gathers before an idle writer gets it, except in the run's last this many
#: steps, where :data:`HANDOVER_STEPS` do. A block costs the sinks a fixed amount besides its
#: rows (a Rerun chunk per entity, ten to thirty of them, about 0.4 ms each, whether it holds 64
#: rows or 1024), so long blocks cost less; short ones at the end leave little to write once
#: the tracking ends.
GATHER_STEPS = 1024


MCAP_NAME = "run.mcap"
RRD_NAME = "run.rrd"


@contextlib.contextmanager
def signals_deferred() -> Iterator[None]:
    """Hold SIGINT and SIGTERM until the block is done, then deliver them as before.

    A writer interrupted half-way through a record leaves a file (or a summary) that does not
    match what it holds; the sinks write inside this block so that Ctrl-C or SIGTERM lands
    between two records. Outside the main thread signals cannot be caught: no-op there.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[tuple[int, FrameType | None]] = []

    def hold(signum: int, frame: FrameType | None) -> None:
        caught.append((signum, frame))

    previous = {s: signal.signal(s, hold) for s in STOP_SIGNALS}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        for signum, frame in caught[:1]:
            handler = previous[signal.Signals(signum)]
            if callable(handler):
                handler(signum, frame)
            elif handler == signal.SIG_DFL:
                if signum == signal.SIGINT:
                    raise KeyboardInterrupt
                os.kill(os.getpid(), signum)


def window_size(tracker: Tracker) -> int:
    """Side of the square window the snapshots cut around each bump: twice the start bump's
    extent (at least 16 neurons, at most the sheet)."""
    boxes = getattr(tracker, "_bbs", None)
    sheets = tracker.sheet_activity if boxes is None else None
    ext = max(max(_box(a)[1::2]) for a in sheets) if sheets is not None else int(np.max(np.asarray(boxes)[:, 1::2]))
    return int(min(tracker.config.size, max(16, 2 * ext)))


def _support(window: NDArray[np.float32], r: int, c: int, box: Sequence[int], n: int,
             ) -> tuple[int, int, NDArray[np.float32]]:
    """The part of a ``window`` cut at ``(r, c)`` that covers the support ``box`` = ``(row0,
    n_rows, col0, n_cols)`` (cells on the torus; every active cell is in it)."""
    r0, nr, c0, nc = box
    dr, dc = (r0 - r) % n, (c0 - c) % n
    return r0 % n, c0 % n, window[dr : dr + nr, dc : dc + nc]


def take_snapshot(tracker: Tracker, step: int, origin: tuple[float, float], window: int) -> Snapshot:
    """The exact activity of every network: per sheet the bump's support box, cut on the torus
    (the whole sheet when the bump is wider than ``window``), as :func:`recorded_snapshots`
    gives it from the tracker's in-loop record."""
    sheets: NDArray[np.float64] | None = getattr(tracker, "_sheets", None)
    boxes: NDArray[np.int64] | None = getattr(tracker, "_bbs", None)
    if sheets is None or boxes is None:  # no support boxes kept: find them
        sheets = tracker.sheet_activity
        boxes = np.array([_box(a) for a in sheets])
    n = sheets.shape[1]
    crops = []
    for k, (r0, nr, c0, nc) in enumerate(np.asarray(boxes).tolist()):  # plain ints: numpy is slow on 4 numbers
        if nr > window or nc > window:
            crops.append((0, 0, sheets[k].astype(np.float32)))
        else:  # the support box, on the torus
            rows, cols = (r0 + np.arange(nr)) % n, (c0 + np.arange(nc)) % n
            crops.append((r0 % n, c0 % n, sheets[k][np.ix_(rows, cols)].astype(np.float32)))
    ring = tracker.ring_activity.astype(np.float32)
    pose = tracker.pose
    return Snapshot(step, tuple(crops), ring, n, pose.x - origin[0], pose.y - origin[1], pose.heading)


def recorded_snapshots(rec: ActivityRecord, poses: TrackResult, first_step: int, origin: tuple[float, float],
                       size: int) -> list[Snapshot]:
    """The :class:`Snapshot` s of ``rec``, the same as :func:`take_snapshot` gives from the state.

    ``poses`` holds the estimates from step ``first_step`` on (index 0 = that step). Each sheet
    gets the support box of its bump, cut from its window (on the torus: it may run across the
    sheet's edges); a sheet whose bump outgrew the window is given whole.
    """
    out = []
    window = rec.windows.shape[2]
    for i, (step, boxes, corners) in enumerate(zip(rec.steps.tolist(), rec.boxes.tolist(), rec.corners.tolist(),
                                                   strict=True)):
        whole = rec.whole.get(i)
        crops = []
        for k, (box, (r, c)) in enumerate(zip(boxes, corners, strict=True)):
            if (box[1] <= window and box[3] <= window) or whole is None:
                crops.append(_support(rec.windows[i, k], r, c, box, size))
            else:
                crops.append((0, 0, whole[k]))
        j = step - first_step
        out.append(Snapshot(step, tuple(crops), rec.ring[i], size, float(poses.x[j]) - origin[0],
                            float(poses.y[j]) - origin[1], float(poses.heading[j])))
    return out


def _head(r: TrackResult, steps: int) -> TrackResult:
    """The first ``steps`` steps of ``r``."""
    return TrackResult(x=r.x[: steps + 1], y=r.y[: steps + 1], heading=r.heading[: steps + 1],
                       scale_index=r.scale_index[:steps], wraps=r.wraps[:steps])


def _box(a: NDArray[np.float64]) -> tuple[int, int, int, int]:
    """``[row0, n_rows, col0, n_cols]`` of the non-zero cells (the whole array if none)."""
    rows, cols = np.flatnonzero(a.any(axis=1)), np.flatnonzero(a.any(axis=0))
    if rows.size == 0:
        return 0, a.shape[0], 0, a.shape[1]
    return int(rows[0]), int(rows[-1] - rows[0] + 1), int(cols[0]), int(cols[-1] - cols[0] + 1)


@dataclass(frozen=True)
class _Recorded:
    """The snapshots a compiled tracker call recorded, turned into :class:`Snapshot` s when
    needed (in the writer thread when no sink looks at them as they come)."""

    activity: ActivityRecord
    result: TrackResult
    first_step: int
    origin: tuple[float, float]
    size: int

    def snapshots(self) -> list[Snapshot]:
        return recorded_snapshots(self.activity, self.result, self.first_step, self.origin, self.size)

    def batch(self) -> SnapshotBatch | None:
        """The snapshots packed (``None``: there are none)."""
        packed = SnapshotBatch.from_record(self.activity, self.result, self.first_step, self.origin, self.size)
        if packed is not None or len(self.activity) == 0:
            return packed
        return SnapshotBatch.from_snapshots(self.snapshots())  # a bump outgrew the window: cut one by one


def _expand(items: Sequence[Snapshot | _Recorded]) -> list[Snapshot]:
    """The snapshots of ``items``, in order (recorded ones turned into :class:`Snapshot` s)."""
    return [s for item in items for s in (item.snapshots() if isinstance(item, _Recorded) else (item,))]


def _pack(items: Sequence[Snapshot | _Recorded]) -> SnapshotBatch | None:
    """The snapshots of ``items``, in order, as one batch (``None``: there are none)."""
    parts: list[SnapshotBatch] = []
    loose: list[Snapshot] = []  # consecutive snapshots taken one by one, packed together
    for item in items:
        if isinstance(item, Snapshot):
            loose.append(item)
            continue
        if loose:
            parts.append(SnapshotBatch.from_snapshots(loose))
            loose = []
        packed = item.batch()
        if packed is not None:
            parts.append(packed)
    if loose:
        parts.append(SnapshotBatch.from_snapshots(loose))
    return SnapshotBatch.concat(parts) if parts else None


class _Stream:
    """Poses of the run so far, and which of them the sinks have received.

    :attr:`stop_at` (a step) cuts the run short there: a sink failed at that step's snapshot,
    so the result and the blocks end with it although the tracker went further.
    """

    def __init__(self, tracker: Tracker, drive: Drive, meta: RunMeta) -> None:
        p = tracker.pose
        n_scales = len(tracker.config.scales)
        self.drive, self.meta = drive, meta
        self.x, self.y, self.h = [np.array([p.x])], [np.array([p.y])], [np.array([p.heading])]
        self.scale: list[NDArray[Any]] = [np.zeros(0, np.int8)]
        self.wraps: list[NDArray[Any]] = [np.zeros((0, n_scales, 2), np.int32)]
        self.snaps: list[Snapshot | _Recorded] = []
        self.sent_pieces, self.sent_poses = 0, 0
        self.prev_scale, self.prev_wraps = -1, np.zeros((n_scales, 2), np.int32)
        self.n_scales = n_scales
        self.stop_at: int | None = None
        self.last_send = time.perf_counter()

    @property
    def n_poses(self) -> int:
        return self.sent_poses + sum(a.size for a in self.x[self.sent_pieces :])

    def add(self, r: TrackResult) -> None:
        self.x.append(r.x[1:])
        self.y.append(r.y[1:])
        self.h.append(r.heading[1:])
        self.scale.append(r.scale_index)
        self.wraps.append(r.wraps)

    def result(self) -> TrackResult:
        r = TrackResult(x=np.concatenate(self.x), y=np.concatenate(self.y), heading=np.concatenate(self.h),
                        scale_index=np.concatenate(self.scale), wraps=np.concatenate(self.wraps))
        return r if self.stop_at is None else _head(r, self.stop_at)

    def due(self, seconds: float = FLUSH_SECONDS, limit: int = BLOCK_STEPS) -> bool:
        """Whether ``limit`` poses wait, or ``seconds`` of wall time passed since the last block."""
        return self.n_poses - self.sent_poses >= limit or time.perf_counter() - self.last_send >= seconds

    def next_block(self) -> Callable[[], StepBlock] | None:
        """The poses (and snapshots) not yet handed over, as a function that builds their
        block (called in the writer thread, in order: it keeps the event state)."""
        p, lo = self.sent_pieces, self.sent_poses
        if p == len(self.x) and not self.snaps:
            return None
        pieces = [a[p:] for a in (self.x, self.y, self.h, self.scale, self.wraps)]
        snaps, self.snaps = self.snaps, []
        n = sum(a.size for a in pieces[0])
        keep = n if self.stop_at is None else max(0, min(n, self.stop_at + 1 - lo))  # nothing after a cut
        self.sent_pieces = len(self.x)
        if keep == 0 and not snaps:
            return None
        self.sent_poses = lo + keep
        self.last_send = time.perf_counter()
        return lambda: self._block(pieces, snaps, lo, keep)

    def _block(self, pieces: list[list[NDArray[Any]]], snaps: list[Snapshot | _Recorded], lo: int,
               keep: int) -> StepBlock:
        d, (ox, oy) = self.drive, self.meta.origin
        hi, first = lo + keep, 1 if lo == 0 else 0
        x, y, h = (np.concatenate(a)[:keep] for a in pieces[:3])
        scale = np.concatenate(pieces[3])[: keep - first] if pieces[3] else np.zeros(0, np.int8)
        wraps = np.concatenate(pieces[4])[: keep - first]
        steps = np.arange(lo, hi, dtype=np.int64)
        v, w = np.full(steps.size, np.nan), np.full(steps.size, np.nan)
        sc = np.full(steps.size, -1, dtype=np.int8)
        wr = np.zeros((steps.size, self.n_scales, 2), np.int32)
        v[first:], w[first:] = d.v[lo + first - 1 : hi - 1], d.w[lo + first - 1 : hi - 1]
        sc[first:], wr[first:] = scale, wraps
        tx, ty, th = d.x[lo:hi], d.y[lo:hi], d.heading[lo:hi]
        events = self._events(steps[first:], scale, wraps)
        shots = _pack(snaps)
        return StepBlock(steps, v, w, x - ox, y - oy, h, tx - ox, ty - oy, th, sc, np.hypot(x - tx, y - ty),
                         wrap_angle(h - th), wr, shots.select(shots.steps < hi) if shots is not None else None, events)

    def _events(self, steps: NDArray[Any], scale: NDArray[Any], wraps: NDArray[Any]) -> tuple[Event, ...]:
        out: list[Event] = []
        if steps.size == 0:
            return ()
        prev_s = np.concatenate(([self.prev_scale], scale[:-1]))
        for i in np.flatnonzero(scale != prev_s):
            k = int(scale[i])
            out.append(Event(int(steps[i]), "scale", k, f"sheet {k} ({self.meta.scales[k]:g} m/neuron) moves"))
        prev_w = np.concatenate((self.prev_wraps[None], wraps[:-1]))
        for i, k, a in zip(*np.nonzero(wraps != prev_w), strict=True):
            delta = int(wraps[i, k, a] - prev_w[i, k, a])
            out.append(Event(int(steps[i]), "wrap", int(k),
                             f"sheet {k} wraps around along {'xy'[a]} ({delta:+d}, count {int(wraps[i, k, a])})"))
        out.sort(key=lambda e: e.step)
        self.prev_scale, self.prev_wraps = int(scale[-1]), wraps[-1].copy()
        return tuple(out)


def _make_sinks(out_dir: Path, settings: LogSettings) -> list[Sink]:
    """The file sinks ``settings`` asks for, each in a writer process of its own
    (:class:`~pipeline.logs.writer_process.ProcessSinks`)."""
    from pipeline.logs.writer_process import ProcessSinks, SinkSpec

    specs: list[SinkSpec] = []
    if settings.mcap:
        specs.append(("mcap", str(out_dir / MCAP_NAME), {"compression": settings.compression}))
    if settings.rerun:
        specs.append(("rrd", str(out_dir / RRD_NAME), {"float16": settings.rrd_float16}))
    return [ProcessSinks(specs)] if specs else []


def _segment_length(settings: LogSettings, rate: float, recorded: bool) -> int:
    """Steps per tracker call: :data:`HANDOVER_STEPS`, fewer when that is more than half of
    :data:`FLUSH_SECONDS` of tracking at the measured rate (steps/s; one snapshot interval
    before it is known); one snapshot interval when the snapshots are cut from the tracker's
    state (``recorded`` false)."""
    k = settings.snapshot_every
    if settings.snapshots and not recorded:
        return k
    return max(1, min(HANDOVER_STEPS, int(rate * 0.5 * FLUSH_SECONDS))) if rate > 0 else min(k, HANDOVER_STEPS)


def track_with_logs(
    tracker: Tracker,
    drive: Drive,
    out_dir: str | Path,
    settings: LogSettings | None = None,
    *,
    run_meta: Mapping[str, Any] | None = None,
    sinks: Sequence[Sink] | None = None,
) -> TrackResult:
    """Track ``drive`` from the tracker's current state and log the run as it goes.

    The sinks are called in a thread of their own (:class:`~pipeline.logs.writer.SinkThread`)
    while the tracker tracks the next block; the file sinks ``settings`` selects write in a
    process of their own (:class:`~pipeline.logs.writer_process.ProcessSinks`). ``on_snapshot``
    is called in the caller's thread, at the latest before the block that holds the snapshot
    is handed over.

    Parameters
    ----------
    tracker:
        A tracker set to the drive's start pose (e.g. freshly built or :meth:`Tracker.reset`).
    drive:
        The drive (odometry and ground truth).
    out_dir:
        Folder of the files (``run.mcap``, ``run.rrd``); created if missing.
    settings:
        What to log (default :class:`LogSettings`).
    run_meta:
        ``config`` (the resolved configuration, hashed into the files), ``seed``, ``model``,
        optionally ``recording_id``, ``crs``, ``origin`` (x0, y0 of the local frame),
        ``time_origin_ns`` (Unix time of step 0), and any other JSON-serialisable facts.
    sinks:
        Sinks to use instead of the ones ``settings`` selects (mainly for tests).

    Returns
    -------
    TrackResult
        The same estimates as ``tracker.run(drive.v, drive.w)``.

    Raises
    ------
    BaseException
        Whatever ended the run (``NetworkCollapseError``, ``KeyboardInterrupt`` and its
        subclasses, an error of a sink, ...), after every sink has written what was tracked
        and closed its file. A sink's error at a snapshot ends the run at that step; an error
        while a block is written ends it at the next block.
    """
    settings = settings or LogSettings()
    if not settings.enabled and sinks is None:
        return tracker.run(drive.v, drive.w)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    run = _LoggedRun(tracker, drive, out, settings, run_meta or {})
    writer = SinkThread(sinks if sinks is not None else _make_sinks(out, settings))
    try:
        with switch_interval():
            return run.track(writer)
    finally:
        _close(writer, run)


class _LoggedRun:
    """One logged run: tracks in blocks, collects snapshots and hands both to the writer."""

    def __init__(self, tracker: Tracker, drive: Drive, out: Path, settings: LogSettings,
                 run_meta: Mapping[str, Any]) -> None:
        self.tracker, self.drive, self.settings = tracker, drive, settings
        self.window = window_size(tracker)
        self.meta = build_meta(tracker, drive, settings, {"snapshot_window": self.window, **run_meta}, out)
        self.stream = _Stream(tracker, drive, self.meta)
        self.recorded = settings.snapshots and isinstance(tracker, Tracker)
        self.pending: list[Snapshot | _Recorded] = []  # taken, not yet shown to a sink's on_snapshot
        self.result: TrackResult | None = None
        self.error: BaseException | None = None
        self.writer: SinkThread | None = None
        self.listeners = False  # a sink has on_snapshot

    def track(self, writer: SinkThread) -> TrackResult:
        """The whole drive; on any exception, records what was tracked and re-raises."""
        self.writer = writer
        self.listeners = any(hasattr(sink, "on_snapshot") for sink in writer.sinks)
        meta, drive, settings, stream = self.meta, self.drive, self.settings, self.stream
        try:
            writer.start_sinks(lambda sink: sink.on_start(meta, drive))  # while the first block is tracked
            if settings.snapshots:
                self.pending.append(self._now(0))
            lo, total, rate = 0, drive.n_steps, 0.0
            while lo < total:
                size = _segment_length(settings, rate, self.recorded)
                size = max(1, min(size, BLOCK_STEPS - (stream.n_poses - stream.sent_poses)))
                hi = min(lo + size, total)
                t0 = time.perf_counter()
                self._block(lo, hi)
                rate = (hi - lo) / max(time.perf_counter() - t0, 1e-9)
                lo = hi
                writer.check()
                waiting = stream.n_poses - stream.sent_poses
                least = HANDOVER_STEPS if total - lo < GATHER_STEPS else GATHER_STEPS
                if (writer.idle and waiting >= least) or stream.due(FLUSH_SECONDS, BLOCK_STEPS):
                    self.deliver()
                elif writer.is_started:
                    self.show()
            self.result = stream.result()  # the last block is written by _close, sink by sink side by side
            return self.result
        except BaseException as exc:
            self.error = exc
            self.result = stream.result()
            raise

    def _now(self, step: int) -> Snapshot:
        tracker = self.tracker
        if not isinstance(tracker, Tracker):
            return take_snapshot(tracker, step, self.meta.origin, self.window)
        p = tracker.pose
        pose = TrackResult(np.array([p.x]), np.array([p.y]), np.array([p.heading]), np.zeros(0, np.int8),
                           np.zeros((0, len(tracker.config.scales), 2), np.int32))
        return recorded_snapshots(tracker.record_activity(self.window), pose, step, self.meta.origin,
                                  tracker.config.size)[0]

    def _block(self, lo: int, hi: int) -> None:
        """Track steps ``lo`` to ``hi``; their snapshots join :attr:`pending`."""
        tracker, drive, k = self.tracker, self.drive, self.settings.snapshot_every
        if not self.recorded:
            self.stream.add(tracker.run(drive.v[lo:hi], drive.w[lo:hi]))
            if self.settings.snapshots:
                self.pending.append(self._now(hi))
            return
        assert isinstance(tracker, Tracker)
        rec = tracker.run_recorded(drive.v[lo:hi], drive.w[lo:hi], every=k, window=self.window)
        self.pending.append(_Recorded(rec.activity, rec.result, lo, self.meta.origin, tracker.config.size))
        if rec.error is None and hi == drive.n_steps and hi % k:
            self.pending.append(self._now(hi))  # the last pose, as every run's last snapshot
        self.stream.add(rec.result)
        if rec.error is not None:
            raise rec.error

    def show(self) -> None:
        """Call ``on_snapshot`` of every started sink that has one on the pending snapshots
        (after waiting for the sinks to start); a sink's error cuts the run at that
        snapshot's step. Without such a sink the snapshots just join the next block."""
        writer, stream = self.writer, self.stream
        assert writer is not None
        items, self.pending = self.pending, []
        if not self.listeners:
            stream.snaps += items
            return
        writer.wait_started()
        writer.check()
        snaps = _expand(items)
        for snap in snaps:
            if stream.stop_at is not None and snap.step > stream.stop_at:
                break
            try:
                for sink in writer.started:
                    if hasattr(sink, "on_snapshot"):
                        sink.on_snapshot(snap, self.tracker)
            except BaseException:
                stream.stop_at = snap.step
                stream.snaps.append(snap)
                raise
            stream.snaps.append(snap)

    def deliver(self) -> None:
        """Hand the poses and snapshots not yet handed over to the writer, as one block."""
        writer = self.writer
        assert writer is not None
        with signals_deferred():  # a Ctrl-C while waiting for the writer lands after the hand-over
            self.show()
            make = self.stream.next_block()
            if make is not None:
                writer.blocks(make)


def _close(writer: SinkThread, run: _LoggedRun) -> None:
    """Let the writer finish, then write what is left and finish every started sink, each in a
    thread of its own (side by side); a sink's late error fails the run, other problems while
    closing are reported."""
    error, problems = run.error, []
    raised_here = False
    block: StepBlock | None = None
    with signals_deferred():
        writer.stop()  # the block in flight is written (its builder keeps the event state: build the last after it)
        try:
            run.show()  # a sink's error at a snapshot ends the run there, also in the last block
        except BaseException as exc:
            if error is None:
                error, raised_here = exc, True
                run.error, run.result = exc, run.stream.result()
            else:
                problems.append(exc)
        try:
            make = run.stream.next_block()
            block = make() if make is not None else None
        except BaseException as exc:
            problems.append(exc)
        late = writer.error if writer.error is not None and writer.error is not error else None
        last = block if writer.error is None else None  # after a sink's error, nothing more is written
        problems += _finish_side_by_side(writer.started, last, run.result, error if error is not None else late)
    if late is not None and late not in problems:
        problems.insert(0, late)
    if problems and error is None:
        raise problems[0]
    if problems:  # the run's own error propagates; say what else went wrong
        print(f"logs: {len(problems)} problem(s) while closing after {error!r}: {problems[0]!r}", file=sys.stderr)
    if raised_here:  # the run itself returned: its error is raised here
        assert error is not None
        raise error


def _finish_side_by_side(sinks: Sequence[Sink], block: StepBlock | None, result: TrackResult | None,
                         error: BaseException | None) -> list[BaseException]:
    """Each sink writes ``block`` (if any) and finishes its file, in a thread per sink; returns
    what they raised. A sink whose last block fails is finished with that error."""
    problems: list[BaseException] = []

    def finish(sink: Sink) -> None:
        last = getattr(sink, "on_last", None)
        if last is not None:  # the block and the finish in one call (ProcessSinks: one message per writer)
            problems.extend(last(block, result, error))
            return
        own = error
        try:
            if block is not None and len(block):
                sink.on_steps(block)
        except BaseException as exc:  # keep finishing the file; reported by the caller
            problems.append(exc)
            own = own if own is not None else exc
        try:
            sink.on_finish(result, own)
        except BaseException as exc:  # reported by the caller
            problems.append(exc)

    threads = [threading.Thread(target=finish, args=(sink,), name="mcan-logs-finish") for sink in sinks]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return problems
