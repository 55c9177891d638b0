"""The measured motion gain (mcan.calibration) makes the bump travel the commanded distance."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from mcan.calibration import command_grid, measure_cross, measure_transients
from mcan.tracker import Tracker, TrackerConfig
from pipeline.config.networks import load_network_yaml

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def shipped() -> Tracker:
    """The paper's architecture with the shipped parameters (conf/network/tuned.yaml)."""
    sheet, ring = load_network_yaml(ROOT / "conf" / "network" / "tuned.yaml")
    return Tracker(TrackerConfig.multiscale(sheet=sheet, ring=ring))


def test_the_table_is_fine_where_the_steps_land() -> None:
    grid = command_grid(3.75, 49, 1.25, 0.02)
    assert grid[0] == 0.0 and grid[-1] == 3.75 and np.all(np.diff(grid) > 0)
    fine = grid[grid <= 1.25]
    assert fine.size == 64 and np.diff(fine).max() <= 0.02  # every 0.02 neurons/step (or less) up to 1.25
    assert np.diff(grid[grid > 1.25]).max() == pytest.approx(3.75 / 48)  # coarse beyond


# (speed m/step, the sheet it lands on): 0.04 and 0.28 neurons/step on the 0.25 m sheet, between
# table points on the 1 m sheet, KITTI-like 1.42 m/step on the 4 m sheet, a city speed on the 16 m one
SPEEDS = (0.01, 0.07, 0.37, 0.9, 1.42, 10.3)
HEADINGS = (0.0, 0.3, math.pi / 4, 1.2, 2.5)


def test_a_constant_speed_travels_the_commanded_distance(shipped: Tracker) -> None:
    """Driven straight at a constant speed, the estimate advances by v per step along the heading:
    after the first 100 steps (the bump's start), the travelled vector is within 2e-4 of v * steps
    (above 0.05 neurons per step; 1e-3 at 0.04 neurons per step on the finest sheet). The
    previous calibration (a coarse table measured over 12 steps, one axis at a time) was off by
    up to 7e-4 at these speeds and 3.3e-3 at the smallest."""
    steps, start = 400, 100
    worst = {}
    for v in SPEEDS:
        for h in HEADINGS:
            shipped.reset(heading0=h)
            res = shipped.run(np.full(steps, v), np.zeros(steps))
            assert np.all(res.scale_index == np.searchsorted(shipped.config.scales, v))  # the intended sheet
            moved = res.xy[steps] - res.xy[start]
            want = v * (steps - start) * np.array([math.cos(h), math.sin(h)])
            assert np.linalg.norm(want) > 0
            worst[(v, h)] = float(np.linalg.norm(moved - want) / np.linalg.norm(want))
    small = {k: e for k, e in worst.items() if k[0] == SPEEDS[0]}
    rest = {k: e for k, e in worst.items() if k[0] != SPEEDS[0]}
    assert max(rest.values()) < 2e-4, max(rest.items(), key=lambda kv: kv[1])
    assert max(small.values()) < 1e-3, max(small.items(), key=lambda kv: kv[1])


def test_the_cross_axis_correction_is_measured_and_is_needed(shipped: Tracker) -> None:
    """Moving along both axes changes the motion along each (the measured ratio departs from 1 by
    more than 1e-3 somewhere), and motion along one axis alone is left as the one-axis table has it."""
    g = shipped.sheet_gain
    assert g.cross.shape == (9, 9) and g.cross_step == pytest.approx(1.25 / 8)
    assert np.all(g.cross[:, 0] == 1.0)
    assert np.abs(g.cross - 1).max() > 1e-3 and np.abs(g.cross - 1).max() < 1e-2
    cx, cy = g.inverse_xy(0.3, 0.0)
    assert cy == 0.0 and cx == pytest.approx(float(g.inverse(0.3)), rel=1e-12)
    # symmetric in the signs and the axes
    assert g.inverse_xy(-0.2, 0.5) == pytest.approx((-g.inverse_xy(0.2, 0.5)[0], g.inverse_xy(0.2, 0.5)[1]))
    assert g.inverse_xy(0.5, 0.2) == pytest.approx(g.inverse_xy(0.2, 0.5)[::-1])
    same = measure_cross(shipped.config.sheet, size=100, max_command=3.0 * shipped.config.max_sheet_shift,
                         fine_to=1.25)
    assert same is g  # one measurement per parameter set (cached)


def _along_track(tracker: Tracker, v: np.ndarray, heading: float) -> tuple[np.ndarray, np.ndarray]:
    """Errors (neurons of the sheet the first step lands on) along and across the heading of a
    straight drive from rest, at every step (index 0: the start)."""
    tracker.reset(heading0=heading)
    res = tracker.run(v, np.zeros(v.size))
    u = np.array([math.cos(heading), math.sin(heading)])
    err = res.xy - np.outer(np.concatenate(([0.0], np.cumsum(v))), u)
    assert np.all(np.isfinite(err))
    scale = tracker.config.scales[res.scale_index[0]]
    return err @ u / scale, err @ np.array([-u[1], u[0]]) / scale


@pytest.mark.parametrize("v", [0.07, 0.37, 1.46, 2.8, 10.3])
def test_a_start_from_rest_loses_no_distance(shipped: Tracker, v: float) -> None:
    """A bump set moving from rest trails while its moving shape builds up (about 30 steps) and
    keeps the loss. With the start lag made up for, the steady track extrapolated back to the
    start (a line through the along-track error of steps 100-300, which leaves out the table's
    own slope) passes within 1e-3 neurons of it, on each sheet and heading; without the
    correction it passed 2e-3 to 7.8e-3 neurons behind (or ahead, at 0.7 neurons per step)."""
    steps = 300
    t = np.arange(steps + 1)
    for h in (0.0, math.pi / 2, 0.3, math.pi / 4, 2.5):
        along, _ = _along_track(shipped, np.full(steps, v), h)
        slope, offset = np.polyfit(t[100:], along[100:], 1)
        assert abs(offset) < 1e-3, (v, h, offset)
        assert abs(slope) < 1e-4  # the steady motion itself is the gain table's


def test_a_restart_after_a_stop_loses_no_distance(shipped: Tracker) -> None:
    """The finest sheet, updated at rest while the vehicle stands, relaxes to the shape at rest,
    so a restart trails again: 150 steps at 0.1 m/step, 100 standing, 150 more end within 3e-3
    neurons of the true position (without the correction 9.2e-3 behind: two start lags)."""
    v = np.concatenate([np.full(150, 0.1), np.zeros(100), np.full(150, 0.1)])
    along, across = _along_track(shipped, v, 0.0)
    assert np.abs(along[-20:]).mean() < 3e-3, along[-20:].mean()
    assert np.abs(across).max() < 1e-9  # along an axis: nothing sideways


def test_a_nearly_axis_aligned_drive_does_not_drift_sideways(shipped: Tracker) -> None:
    """A bump moving along one axis creeps along the other toward the half-neuron phase, so the
    tiny sideways part of a nearly axis-aligned drive grew by 10-20 %: KITTI-like 1.46 m/step at
    2-4 mrad off the axis ended 0.017 neurons (6.6 cm) off sideways after 300 steps. With the
    drift made up for, within 5e-3 neurons; the along-track end error within 3e-3."""
    for base in (0.0, math.pi / 2, math.pi):
        for off in (0.002, -0.004):
            along, across = _along_track(shipped, np.full(300, 1.46), base + off)
            assert abs(across[-20:].mean()) < 5e-3, (base, off, across[-20:].mean())
            assert abs(along[-20:].mean()) < 3e-3, (base, off, along[-20:].mean())


def test_the_transients_are_measured_on_the_network(shipped: Tracker) -> None:
    """The start lag, its build-up and relaxation rates and the drift come from the shipped
    sheet itself, are large enough to matter, have the sheet's symmetries, and are measured
    once per parameter set; a tracker without gain compensation has none."""
    t = shipped.sheet_transients
    assert t.valid and t.lag.shape == (9, 9) and t.lag_step == pytest.approx(1.25 / 8)
    assert np.all(t.lag[0, :] == 0.0)  # an axis that does not move does not lag
    assert np.abs(t.lag[:, 0]).max() > 5e-3  # several mm on the 1 m sheet, cm on the coarser ones
    assert 1 / 100 < t.build < 1 / 10 and 1 / 100 < t.relax < 1 / 10  # tens of steps
    assert np.all(t.drift[0] == 0.0) and np.all(t.drift[-1] == 0.0)  # phases 0 and 1/2: symmetric
    assert np.all(t.drift[1:-1, 1:] > 0.0)  # toward the half-neuron phase
    assert np.abs(t.drift).max() < 2e-4
    same = measure_transients(shipped.config.sheet, size=100, max_command=3.0 * shipped.config.max_sheet_shift,
                              fine_to=1.25)
    assert same is t
    plain = Tracker(TrackerConfig.multiscale(sheet=shipped.config.sheet, ring=shipped.config.ring,
                                             compensate_gain=False))
    assert not plain.sheet_transients.valid
    steady = Tracker(TrackerConfig.multiscale(sheet=shipped.config.sheet, ring=shipped.config.ring,
                                              compensate_transients=False))  # as the tuner's genomes
    assert not steady.sheet_transients.valid and steady.sheet_gain.valid


def test_a_build_up_too_slow_to_measure_is_not_corrected() -> None:
    """The hand-set default sheet's moving shape builds up with a time constant of more than a
    quarter of the 200 measured steps, where a start lag cannot be told from a gain error: no
    lag is made up for (its drift still is)."""
    from mcan.tracker import DEFAULT_SHEET

    t = measure_transients(DEFAULT_SHEET, size=40, max_command=3.75, fine_to=1.25)
    assert t.valid and t.build == 0.0 and np.all(t.lag == 0.0)
    assert np.abs(t.drift).max() > 1e-5
