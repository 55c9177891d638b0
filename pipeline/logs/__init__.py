"""Run logs a person can open: an MCAP file and a Rerun recording per tracked drive and model.

Logging lives at the edge of the project: :mod:`mcan` knows nothing about MCAP or Rerun. The
tracker is driven in blocks (:func:`track_with_logs`); the sinks receive the per-step
records as they go, in blocks of at most :data:`BLOCK_STEPS` steps or :data:`FLUSH_SECONDS`
of wall time (:class:`StepBlock`, with the activity :class:`Snapshot` s of the ``full``
level), and write them at once in a process of their own (:mod:`pipeline.logs.writer_process`)
while the tracker tracks the next block, so a killed run leaves files that hold every step up to
shortly before the kill (``python -m pipeline.logs repair <run folder>`` completes them). On
any exception, Ctrl-C or SIGTERM (as ``KeyboardInterrupt``) the files are finished with what
was tracked and the exception propagates.

Frames and times
----------------
Positions are logged in a local metric frame ``map`` whose origin is the drive's start
position (:attr:`RunMeta.origin`, stored with the drive's CRS in both files); headings are
counter-clockwise from east. Every record carries ``step`` = steps completed (``0`` = the
start pose; ``n`` = ``TrackResult.x[n]``) and the time ``time_origin + step * dt``, where the
time origin is the data's own Unix time when the drive has one, else the run's start.

See ``docs/logging.md`` for what each MCAP topic and Rerun entity holds.
"""

from __future__ import annotations

from pipeline.logs.driver import MCAP_NAME, RRD_NAME, signals_deferred, take_snapshot, track_with_logs
from pipeline.logs.records import (
    Event,
    RunMeta,
    Sink,
    Snapshot,
    StepBlock,
    build_meta,
    config_hash,
    error_status,
    jsonable,
    package_versions,
)
from pipeline.logs.settings import BLOCK_STEPS, COMPRESSIONS, FLUSH_SECONDS, LEVELS, LogSettings, check_logs

__all__ = [
    "BLOCK_STEPS",
    "COMPRESSIONS",
    "FLUSH_SECONDS",
    "LEVELS",
    "MCAP_NAME",
    "RRD_NAME",
    "Event",
    "LogSettings",
    "RunMeta",
    "Sink",
    "Snapshot",
    "StepBlock",
    "build_meta",
    "check_logs",
    "config_hash",
    "error_status",
    "jsonable",
    "package_versions",
    "signals_deferred",
    "take_snapshot",
    "track_with_logs",
]
