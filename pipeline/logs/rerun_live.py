"""Where a Rerun recording goes: its ``run.rrd`` file and, with ``logs.live=true``, a viewer.

With ``logs.live=true`` each recording streams, as it is written, to the Rerun viewer at
``logs.live_url`` (``rerun+http://127.0.0.1:9876/proxy`` by default: the viewer ``rerun``
starts) through a second sink of the same :class:`rerun.RecordingStream`, so the file and the
viewer get the same messages. Every drive a worker tracks is its own recording (its own
recording id), so with several workers the viewer shows several recordings filling at once.

A full disk does not hang the run: Rerun's file writer can stop on it without a word, and a
flush would then wait for it until its timeout; the flush is waited for in slices, and a slice
that does not finish while the file's disk has no room left raises ``ENOSPC`` naming the file.

A viewer that goes away during the run does not stop it: the file sink is flushed all the same
(Rerun flushes each sink in turn), the lost viewer is reported once per recording (a warning
of the writer process: in ``run.rrd.log`` beside the file), and the run goes on writing its
file. That the viewer answers at all is checked before any stage runs
(:func:`pipeline.logs.settings.check_live_viewer`).
"""

from __future__ import annotations

import errno
import logging
import os
import shutil
import time
from pathlib import Path

import rerun as rr

from pipeline.logs.settings import LogSettings

__all__ = ["flush", "open_sinks"]

log = logging.getLogger(__name__)
_LOST: set[str] = set()  # recording ids whose live viewer was reported lost
#: A flush is waited for in slices of this many seconds; after each that does not finish, the
#: file's disk is looked at (:func:`flush`).
FLUSH_SLICE_S = 0.25
#: Less free space than this on the file's disk (bytes), with a flush that does not finish
#: within a slice, is a full disk (Rerun's writer writes a chunk at a time: one does not fit).
FULL_DISK_BYTES = 4 << 20


def open_sinks(rec: rr.RecordingStream, path: Path, settings: LogSettings) -> None:
    """Send ``rec`` to the file ``path`` (overwritten) and, with ``settings.live``, to the viewer
    at ``settings.live_url``. Call before anything is logged."""
    if settings.live:
        rec.set_sinks(rr.FileSink(path), rr.GrpcSink(settings.live_url))
    else:
        rec.save(path)


def flush(rec: rr.RecordingStream, timeout_sec: float, settings: LogSettings, path: Path | None = None) -> None:
    """Flush ``rec``'s sinks (at most ``timeout_sec`` seconds); a lost live viewer is reported
    once and otherwise ignored (the file sink has been flushed by then), any other failure raised.

    The wait goes in slices of :data:`FLUSH_SLICE_S`: when one does not finish and the disk of
    ``path`` (the recording's file) has less than :data:`FULL_DISK_BYTES` free, ``OSError``
    ``ENOSPC`` naming ``path`` is raised at once instead of waiting out the timeout."""
    deadline = time.monotonic() + timeout_sec
    while True:
        left = deadline - time.monotonic()
        try:
            rec.flush(timeout_sec=max(0.0, min(FLUSH_SLICE_S, left)))
            return
        except RuntimeError as exc:
            if left > FLUSH_SLICE_S and "timed out" in str(exc).lower():  # a slice: a slow sink waits on
                if path is not None and shutil.disk_usage(path.parent).free < FULL_DISK_BYTES:
                    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path)) from exc
                continue
            if settings.live and "gRPC" in str(exc):
                _report_lost(rec, settings, exc)
                return
            raise


def _report_lost(rec: rr.RecordingStream, settings: LogSettings, exc: RuntimeError) -> None:
    rid = rec.get_recording_id() or ""
    if rid not in _LOST:
        _LOST.add(rid)
        log.warning("logs.live_url=%s: the live viewer was lost (%s); recording %s goes on to its file only",
                    settings.live_url, str(exc).splitlines()[0], rid)
