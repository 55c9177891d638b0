"""The measured motion gain (mcan.calibration) makes the bump travel the commanded distance."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from mcan.calibration import command_grid, measure_cross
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
