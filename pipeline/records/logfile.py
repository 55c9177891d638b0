"""Lines for the run's log file only (``run.log``), not the console."""

from __future__ import annotations

import logging
from typing import Any

__all__ = ["to_log_file"]


def to_log_file(logger: str, level: int, msg: str, *args: Any, exc: BaseException | None = None) -> None:
    """Hand one record (``msg % args``, with the traceback of ``exc``) to the root logger's file handlers."""
    record = logging.LogRecord(logger, level, __file__, 0, msg, args or None,
                               (type(exc), exc, exc.__traceback__) if exc is not None else None)
    for handler in logging.getLogger().handlers:
        if isinstance(handler, logging.FileHandler):
            handler.handle(record)
