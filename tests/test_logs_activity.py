"""Packed snapshots (pipeline.logs.activity.SnapshotBatch): the same windows as the snapshots
cut one by one, on a run whose bumps cross the sheets' edges."""

from __future__ import annotations

import numpy as np
import pytest

from mcan.tracker import Tracker, TrackerConfig
from pipeline.logs.activity import SnapshotBatch
from pipeline.logs.driver import recorded_snapshots
from pipeline.logs.records import place


@pytest.fixture(scope="module")
def recorded() -> tuple:
    """A 32 x 32 multiscale run whose finest bump wraps around its sheet many times."""
    cfg = TrackerConfig.multiscale(size=32)
    rng = np.random.default_rng(5)
    v = np.abs(rng.normal(1.5, 0.6, 300))
    w = rng.normal(0.0, 0.1, 300)
    tr = Tracker(cfg)
    rec = tr.run_recorded(v, w, every=3, window=16)
    assert rec.error is None and not rec.activity.whole
    return rec, cfg.size


def test_packed_windows_are_the_snapshots(recorded: tuple) -> None:
    rec, size = recorded
    origin = (0.25, -1.0)
    one_by_one = recorded_snapshots(rec.activity, rec.result, 0, origin, size)
    packed = SnapshotBatch.from_record(rec.activity, rec.result, 0, origin, size)
    assert packed is not None and len(packed) == len(one_by_one) == 100
    wrapped = 0
    for a, b in zip(packed.snapshots(), one_by_one, strict=True):
        assert (a.step, a.est_x, a.est_y, a.est_heading) == (b.step, b.est_x, b.est_y, b.est_heading)
        np.testing.assert_array_equal(a.ring, b.ring)
        for k, ((r0, c0, x), (s0, d0, y)) in enumerate(zip(a.crops, b.crops, strict=True)):
            assert (r0, c0) == (s0, d0) and x.shape == y.shape and x.size > 0
            np.testing.assert_array_equal(x, y)
            wrapped += r0 + x.shape[0] > size or c0 + x.shape[1] > size
            np.testing.assert_array_equal(place(a.crops[k], size), b.full(k))
    assert wrapped > 10  # the test covers windows across the edges
    np.testing.assert_array_equal(packed.peaks(), np.array([s.peaks for s in one_by_one], np.float32))
    again = SnapshotBatch.from_snapshots(one_by_one)
    for name in ("steps", "row0", "col0", "rows", "cols", "data", "ring", "est_x", "est_y", "est_heading"):
        np.testing.assert_array_equal(getattr(again, name), getattr(packed, name))


def test_select_concat_and_sheet_order(recorded: tuple) -> None:
    rec, size = recorded
    packed = SnapshotBatch.from_record(rec.activity, rec.result, 0, (0.0, 0.0), size)
    assert packed is not None
    keep = packed.steps % 2 == 0
    part = packed.select(keep)
    assert part is not None and part.steps.tolist() == packed.steps[keep].tolist()
    chosen = [s for s, k in zip(packed.snapshots(), keep, strict=True) if k]
    for a, b in zip(part.snapshots(), chosen, strict=True):
        for (_, _, x), (_, _, y) in zip(a.crops, b.crops, strict=True):
            np.testing.assert_array_equal(x, y)
    assert packed.select(np.zeros(len(packed), bool)) is None
    both = SnapshotBatch.concat([part, packed.select(~keep)])  # type: ignore[list-item]
    assert sorted(both.steps.tolist()) == packed.steps.tolist() and both.data.size == packed.data.size
    snaps = packed.snapshots()
    for k in range(packed.n_sheets):
        box, values = packed.sheet_windows(k, keep)
        chosen_k = [s.crops[k] for s, kept in zip(snaps, keep, strict=True) if kept]
        assert box.tolist() == [[r0, c0, *a.shape] for r0, c0, a in chosen_k]
        np.testing.assert_array_equal(values, np.concatenate([a.ravel() for _, _, a in chosen_k]))


def test_changed_windows_are_those_that_differ_from_the_snapshot_before(recorded: tuple) -> None:
    rec, size = recorded
    packed = SnapshotBatch.from_record(rec.activity, rec.result, 0, (0.0, 0.0), size)
    assert packed is not None
    snaps = packed.snapshots()
    want = np.ones((len(snaps), packed.n_sheets), bool)
    for i in range(1, len(snaps)):
        for k in range(packed.n_sheets):
            (r0, c0, a), (r1, c1, b) = snaps[i - 1].crops[k], snaps[i].crops[k]
            want[i, k] = not ((r0, c0) == (r1, c1) and a.shape == b.shape and np.array_equal(a, b))
    got = packed.changed(None)
    np.testing.assert_array_equal(got, want)
    assert got.sum() < got.size / 2 and got[:, 1:].any()  # most windows are the one before; some sheets move
    head, tail = packed.select(packed.steps < 150), packed.select(packed.steps >= 150)  # a run in two blocks
    assert head is not None and tail is not None
    np.testing.assert_array_equal(np.vstack((head.changed(None), tail.changed(head.last()))), want)
    assert tail.changed(None)[0].all()  # nothing before: every window is new


def test_bump_larger_than_window_is_left_to_the_cut_one_by_one() -> None:
    tr = Tracker(TrackerConfig.multiscale(size=32))
    rec = tr.run_recorded(np.full(20, 1.0), np.zeros(20), every=5, window=3)
    assert rec.activity.whole
    assert SnapshotBatch.from_record(rec.activity, rec.result, 0, (0.0, 0.0), 32) is None


@pytest.mark.parametrize("window", [None, 3])
def test_blocks_carry_the_snapshots_the_listeners_get(window: int | None, tmp_path, monkeypatch) -> None:
    """The packed snapshots of the blocks a sink writes are the snapshots ``on_snapshot`` gets
    (cut one by one), also when the bumps outgrow the window (``window=3``: every sheet whole)."""
    import pipeline.logs.driver as driver
    from mcan.drive import Drive
    from pipeline.logs import LogSettings, track_with_logs

    if window is not None:
        monkeypatch.setattr(driver, "window_size", lambda tracker: window)
    rng = np.random.default_rng(2)
    n = 400
    drive = Drive.from_velocities(np.abs(rng.normal(1.5, 0.5, n)), rng.normal(0.0, 0.08, n), dt=0.1, name="d/0")
    tracker = Tracker(TrackerConfig.multiscale(size=32), x0=drive.x[0], y0=drive.y[0], heading0=drive.heading[0])
    heard, blocks = [], []

    class Keep:
        def on_start(self, meta, drive) -> None: ...
        def on_steps(self, block) -> None:
            blocks.append(block)
        def on_snapshot(self, snap, tracker) -> None:
            heard.append(snap)
        def on_finish(self, result, error=None) -> None: ...

    track_with_logs(tracker, drive, tmp_path, LogSettings(snapshot_every=5), sinks=[Keep()])
    written = [s for b in blocks for s in b.snapshots]
    assert [s.step for s in written] == [s.step for s in heard] == [*range(0, n, 5), n]
    whole = 0
    for a, b in zip(written, heard, strict=True):
        assert (a.est_x, a.est_y, a.est_heading) == (b.est_x, b.est_y, b.est_heading)
        np.testing.assert_array_equal(a.ring, b.ring)
        for x, y in zip(a.crops, b.crops, strict=True):
            assert x[:2] == y[:2]
            np.testing.assert_array_equal(x[2], y[2])
            whole += x[2].shape == (32, 32)
    assert (whole > 0) == (window is not None)
