"""Where a Rerun recording goes: its ``run.rrd`` file and, with ``logs.live=true``, a viewer.

With ``logs.live=true`` each recording streams, as it is written, to the Rerun viewer at
``logs.live_url`` (``rerun+http://127.0.0.1:9876/proxy`` by default: the viewer ``rerun``
starts) through a second sink of the same :class:`rerun.RecordingStream`, so the file and the
viewer get the same messages. Every drive a worker tracks is its own recording (its own
recording id), so with several workers the viewer shows several recordings filling at once.

A viewer that goes away during the run does not stop it: the file sink is flushed all the same
(Rerun flushes each sink in turn), the lost viewer is reported once per recording, and the run
goes on writing its file. That the viewer answers at all is checked before any stage runs
(:func:`pipeline.logs.settings.check_live_viewer`).
"""

from __future__ import annotations

import logging
from pathlib import Path

import rerun as rr

from pipeline.logs.settings import LogSettings

__all__ = ["flush", "open_sinks"]

log = logging.getLogger(__name__)
_LOST: set[str] = set()  # recording ids whose live viewer was reported lost


def open_sinks(rec: rr.RecordingStream, path: Path, settings: LogSettings) -> None:
    """Send ``rec`` to the file ``path`` (overwritten) and, with ``settings.live``, to the viewer
    at ``settings.live_url``. Call before anything is logged."""
    if settings.live:
        rec.set_sinks(rr.FileSink(path), rr.GrpcSink(settings.live_url))
    else:
        rec.save(path)


def flush(rec: rr.RecordingStream, timeout_sec: float, settings: LogSettings) -> None:
    """Flush ``rec``'s sinks (at most ``timeout_sec`` seconds); a lost live viewer is reported
    once and otherwise ignored (the file sink has been flushed by then), any other failure raised."""
    try:
        rec.flush(timeout_sec=timeout_sec)
    except RuntimeError as exc:
        if not settings.live or "gRPC" not in str(exc):
            raise
        rid = rec.get_recording_id() or ""
        if rid not in _LOST:
            _LOST.add(rid)
            log.warning("logs.live_url=%s: the live viewer was lost (%s); recording %s goes on to its file only",
                        settings.live_url, str(exc).splitlines()[0], rid)
