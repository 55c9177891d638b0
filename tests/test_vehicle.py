"""Kinematic bicycle vehicle, speed profile and chord odometry (mcan.vehicle), on synthetic routes."""

from __future__ import annotations

import numpy as np
import pytest

from mcan.drive import integrate
from mcan.errors import ConfigError, TrajectoryError
from mcan.vehicle import BicycleParams, chord_odometry, drive_route, resample_polyline

SQUARE = np.array([[0, 0], [300, 0], [300, 300], [0, 300], [0, 600]], dtype=float)


def _reintegrate(positions: np.ndarray) -> float:
    v, w, heading = chord_odometry(positions)
    x, y, _ = integrate(v, w, x0=positions[0, 0], y0=positions[0, 1], heading0=heading[0])
    return float(np.abs(np.column_stack((x, y)) - positions).max())


def test_straight_road_reaches_limit_and_stops():
    line = np.array([[0.0, 0.0], [1000.0, 0.0]])
    tr = drive_route(line, np.full(2, 12.0), BicycleParams(), dt=1.0)
    assert tr.speed.max() == pytest.approx(12.0, abs=0.05)
    assert tr.max_excess.max() < 1e-6
    assert tr.speed[-1] == 0.0 and tr.speed[0] == 0.0
    assert np.linalg.norm(tr.positions[-1] - line[-1]) < 3.0
    assert tr.cross_track.max() < 1e-6
    assert tr.positions.shape == (tr.n_steps + 1, 2)
    assert _reintegrate(tr.positions) <= 1e-9


def test_corners_are_taken_slowly_and_close_to_the_road():
    params = BicycleParams()
    tr = drive_route(SQUARE, np.full(len(SQUARE), 16.0), params, dt=1.0)
    print(f"square route: max cross-track {tr.cross_track.max():.3f} m")
    assert tr.cross_track.max() < 1.5
    for corner in (300.0, 600.0, 900.0):
        near = np.abs(tr.arc - corner) < 3.0
        assert near.any()
        # lateral acceleration limit at a ~6 m radius corner -> a few m/s
        assert tr.speed[near].max() < 6.0
    assert tr.max_speed.max() <= params.max_speed
    assert tr.max_excess.max() < 0.5


def test_speed_cap_and_braking_before_a_slow_road():
    line = np.array([[0.0, 0.0], [800.0, 0.0], [1600.0, 0.0]])
    limits = np.array([30.0, 5.0, 5.0])  # 30 m/s is above the 20 m/s cap
    tr = drive_route(line, limits, BicycleParams(), dt=0.5)
    assert tr.max_speed.max() <= 20.0
    assert tr.speed.max() == pytest.approx(20.0, abs=0.05)
    slow = tr.arc >= 800.0
    assert tr.speed[slow].max() < 5.0 + 0.5  # braked before the slow section
    assert tr.max_excess.max() < 0.5


@pytest.mark.parametrize("dt", [0.1, 1.0, 2.0, 0.07])
def test_chord_odometry_reproduces_the_track(dt):
    tr = drive_route(SQUARE, np.full(len(SQUARE), 14.0), BicycleParams(), dt=dt)
    assert _reintegrate(tr.positions) <= 1e-6
    v, _, _ = chord_odometry(tr.positions)
    assert v.max() <= 20.0 * dt + 1e-9


def test_chord_odometry_holds_heading_while_standing():
    pos = np.array([[0, 0], [0, 0], [1, 0], [1, 0], [1, 1], [1, 1]], dtype=float)
    v, w, heading = chord_odometry(pos)
    assert v.tolist() == [0, 1, 0, 1, 0]
    assert heading[0] == 0.0 and w[0] == 0.0
    assert heading[-1] == pytest.approx(np.pi / 2)
    assert _reintegrate(pos) <= 1e-12
    with pytest.raises(TrajectoryError, match="never moves"):
        chord_odometry(np.zeros((4, 2)))


def test_deterministic_and_jitter_uses_rng():
    a = drive_route(SQUARE, np.full(5, 14.0), BicycleParams(), 1.0)
    b = drive_route(SQUARE, np.full(5, 14.0), BicycleParams(), 1.0)
    np.testing.assert_array_equal(a.positions, b.positions)
    params = BicycleParams(speed_jitter=0.3)
    c = drive_route(SQUARE, np.full(5, 14.0), params, 1.0, np.random.default_rng(1))
    d = drive_route(SQUARE, np.full(5, 14.0), params, 1.0, np.random.default_rng(1))
    e = drive_route(SQUARE, np.full(5, 14.0), params, 1.0, np.random.default_rng(2))
    np.testing.assert_array_equal(c.positions, d.positions)
    assert c.n_steps != e.n_steps or not np.array_equal(c.positions, e.positions)
    with pytest.raises(ConfigError, match="rng"):
        drive_route(SQUARE, np.full(5, 14.0), params, 1.0)


@pytest.mark.parametrize(
    "kwargs",
    [{"wheelbase": 0.0}, {"max_steer": 2.0}, {"substep": -1.0}, {"max_speed": float("nan")},
     {"speed_jitter": 1.0}, {"lookahead_time": -0.1}],
)
def test_bad_params(kwargs):
    with pytest.raises(ConfigError):
        BicycleParams(**kwargs)


def test_bad_routes_and_dt():
    with pytest.raises(TrajectoryError):
        drive_route(np.zeros((1, 2)), np.ones(1))
    with pytest.raises(TrajectoryError, match="distinct"):
        drive_route(np.zeros((3, 2)), np.ones(3))
    with pytest.raises(TrajectoryError, match="one entry per route point"):
        drive_route(SQUARE, np.ones(2))
    with pytest.raises(TrajectoryError, match="NaN"):
        drive_route(np.array([[0, 0], [np.nan, 1.0]]), np.ones(2))
    with pytest.raises(ConfigError, match="dt"):
        drive_route(SQUARE, np.ones(5), dt=0.0)


def test_resample_polyline_is_uniform():
    pts, arc, vals = resample_polyline(SQUARE, np.arange(5.0), 0.5)
    assert arc[-1] == pytest.approx(1200.0)
    assert np.allclose(np.diff(arc), 0.5)
    assert np.allclose(np.hypot(*np.diff(pts, axis=0).T), 0.5)
    assert vals[0] == 0 and vals[-1] == 3  # piecewise constant per segment
