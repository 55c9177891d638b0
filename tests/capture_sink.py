"""A log sink for tests: records the tracker's state at every snapshot (the reference)."""

from __future__ import annotations

from typing import Any

import numpy as np

from mcan.tracker import Tracker


class Capture:
    """Records sheet and ring activity per snapshot step; optionally raises at ``fail_at``."""

    def __init__(self, fail_at: int | None = None, exc: type[BaseException] = RuntimeError) -> None:
        self.maps: dict[int, np.ndarray] = {}
        self.rings: dict[int, np.ndarray] = {}
        self.fail_at, self.exc = fail_at, exc
        self.finished: tuple[Any, Any] | None = None

    def on_start(self, meta: Any, drive: Any) -> None:
        pass

    def on_steps(self, block: Any) -> None:
        pass

    def on_snapshot(self, step: int, tracker: Tracker) -> None:
        self.maps[step] = tracker.sheet_activity
        self.rings[step] = tracker.ring_activity
        if self.fail_at is not None and step >= self.fail_at:
            raise self.exc(f"stop at step {step}")

    def on_finish(self, result: Any, error: Any = None) -> None:
        self.finished = (result, error)
