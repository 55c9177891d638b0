"""The blocks fit the writer: a writer that keeps up gets blocks of about GATHER_STEPS and short
ones at the end, a slow one long ones."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from mcan.drive import Drive
from mcan.tracker import Tracker, TrackerConfig
from pipeline.logs import BLOCK_STEPS, LogSettings, track_with_logs
from pipeline.logs.driver import GATHER_STEPS, HANDOVER_STEPS

N_STEPS = 12_000


class Lengths:
    """A sink that records each block's steps, taking ``delay`` seconds per block."""

    def __init__(self, delay: float) -> None:
        self.delay = delay
        self.steps: list[np.ndarray] = []

    def on_start(self, meta: Any, drive: Drive) -> None:
        pass

    def on_steps(self, block: Any) -> None:
        self.steps.append(np.asarray(block.steps))
        time.sleep(self.delay)

    def on_finish(self, result: Any, error: BaseException | None = None) -> None:
        pass


@pytest.fixture(scope="module")
def drive() -> Drive:
    rng = np.random.default_rng(11)
    return Drive.from_velocities(np.abs(rng.normal(1.0, 0.5, N_STEPS)), rng.normal(0.0, 0.03, N_STEPS), dt=0.1,
                                 name="blocks/0")


def _blocks(drive: Drive, tmp: Path, delay: float) -> list[int]:
    tr = Tracker(TrackerConfig.multiscale(size=32), x0=drive.x[0], y0=drive.y[0], heading0=drive.heading[0])
    sink = Lengths(delay)
    track_with_logs(tr, drive, tmp, LogSettings(level="light"), run_meta={"model": "multi"}, sinks=[sink])
    np.testing.assert_array_equal(np.concatenate(sink.steps), np.arange(N_STEPS + 1))  # every step once, in order
    return [s.size for s in sink.steps]


def test_a_writer_that_keeps_up_gets_gathered_blocks_and_short_ones_at_the_end(drive: Drive, tmp_path: Path) -> None:
    sizes = _blocks(drive, tmp_path, 0.0)
    starts = np.cumsum([0, *sizes[:-1]])
    middle = [n for n, s in zip(sizes, starts, strict=True) if s + n < N_STEPS - GATHER_STEPS]
    end = [n for n, s in zip(sizes, starts, strict=True) if s >= N_STEPS - GATHER_STEPS]
    assert len(middle) >= N_STEPS // (2 * GATHER_STEPS)
    # each handed over once GATHER_STEPS wait (the first also holds the start pose)
    assert all(GATHER_STEPS <= n <= GATHER_STEPS + HANDOVER_STEPS + 1 for n in middle), middle
    assert len(end) >= GATHER_STEPS // (2 * HANDOVER_STEPS) and max(end) <= 2 * HANDOVER_STEPS + 1, end


def test_a_slow_writer_gets_long_blocks(drive: Drive, tmp_path: Path) -> None:
    sizes = _blocks(drive, tmp_path, 0.2)  # far slower than tracking 2048 steps of 32 x 32 sheets
    assert max(sizes) <= BLOCK_STEPS + 1 and sorted(sizes)[len(sizes) // 2] == BLOCK_STEPS
    assert len(sizes) <= N_STEPS // BLOCK_STEPS + 3
