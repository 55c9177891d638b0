"""A log sink for tests: records the tracker's state at every snapshot step (the reference)."""

from __future__ import annotations

import copy
from typing import Any

import numpy as np

from mcan.tracker import Tracker


class Capture:
    """Records sheet and ring activity per snapshot step and the blocks; optionally raises at
    ``fail_at``.

    The activity is not taken from the snapshots the sinks get: a copy of ``tracker``, reset
    to the drive's start when the run starts (the sinks start in their own thread, so the
    tracker may already be moving), is run to each snapshot step with :meth:`Tracker.run`
    and its state read directly.
    """

    def __init__(self, tracker: Tracker | None = None, fail_at: int | None = None,
                 exc: type[BaseException] = RuntimeError) -> None:
        self.maps: dict[int, np.ndarray] = {}
        self.rings: dict[int, np.ndarray] = {}
        self.blocks: list[Any] = []
        self.fail_at, self.exc = fail_at, exc
        self.finished: tuple[Any, Any] | None = None
        self.meta: Any = None
        self._tracker = tracker
        self._ref: Tracker | None = None
        self._drive: Any = None

    def on_start(self, meta: Any, drive: Any) -> None:
        self.meta, self._drive = meta, drive
        self._ref = copy.deepcopy(self._tracker)
        if self._ref is not None:
            self._ref.reset(x0=drive.x[0], y0=drive.y[0], heading0=drive.heading[0])

    def on_steps(self, block: Any) -> None:
        self.blocks.append(block)

    def on_snapshot(self, snap: Any, tracker: Tracker) -> None:
        ref, d = self._ref, self._drive
        assert ref is not None, "Capture(tracker) is needed at the full level"
        done = ref.steps_done
        if snap.step > done:
            ref.run(d.v[done : snap.step], d.w[done : snap.step])
        self.maps[snap.step] = ref.sheet_activity
        self.rings[snap.step] = ref.ring_activity
        if self.fail_at is not None and snap.step >= self.fail_at:
            raise self.exc(f"stop at step {snap.step}")

    def on_finish(self, result: Any, error: Any = None) -> None:
        self.finished = (result, error)
