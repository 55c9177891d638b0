"""Tracker physics: rest, constant motion (gain per scale), edge crossings, ring, streaming."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from mcan.drive import integrate, wrap_angle
from mcan.errors import ConfigError, TrajectoryError
from mcan.network import decode_axis
from mcan.params import NetworkParams
from mcan.tracker import InputRangeError, Tracker, TrackerConfig


@pytest.fixture(scope="module")
def multi() -> Tracker:
    return Tracker(TrackerConfig.multiscale())


def test_bump_at_rest_stays_and_keeps_shape(multi: Tracker) -> None:
    multi.reset()
    before = multi.sheet_activity
    ring_before = multi.ring_activity
    res = multi.run(np.zeros(200), np.zeros(200))
    after = multi.sheet_activity
    np.testing.assert_allclose(after, before, atol=1e-9)
    np.testing.assert_allclose(multi.ring_activity, ring_before, atol=1e-9)
    assert np.abs(res.x).max() < 1e-9 and np.abs(res.y).max() < 1e-9 and np.abs(res.heading).max() < 1e-9


@pytest.mark.parametrize("compensate", [False, True])
def test_constant_velocity_gain_per_scale(compensate: bool, capsys: pytest.CaptureFixture[str]) -> None:
    """Decoded displacement / commanded displacement, for speeds that select each scale."""
    tr = Tracker(TrackerConfig.multiscale(compensate_gain=compensate))
    gains = {}
    for scale, v in zip(tr.config.scales, (0.2, 0.8, 3.0, 12.0), strict=True):
        tr.reset()
        n = 60
        res = tr.run(np.full(n, v), np.zeros(n))
        assert set(res.scale_index.tolist()) == {tr.config.scales.index(scale)}
        gains[scale] = (res.x[-1] - res.x[10]) / (v * (n - 10))
        assert abs(res.y[-1]) < 1e-6 * v * n
    with capsys.disabled():
        print(f"\n  measured bump gain per scale (compensate_gain={compensate}): "
              + ", ".join(f"{s:g} m: {g:.4f}" for s, g in gains.items()))
    for g in gains.values():
        if compensate:
            assert g == pytest.approx(1.0, abs=0.01)
        else:
            assert 0.3 < g < 1.0  # the raw network lags the command


def test_edges_and_corner_give_continuous_position() -> None:
    """Drive a bump across every edge and diagonally through a corner: no reset."""
    tr = Tracker(TrackerConfig(scales=(1.0,), size=30))
    for heading in (0.0, math.pi / 2, math.pi, -math.pi / 2, math.pi / 4, -3 * math.pi / 4):
        tr.reset(heading0=heading)
        v = np.full(120, 0.9)  # 108 m = 3.6 sheet widths
        res = tr.run(v, np.zeros(v.size))
        step = np.hypot(np.diff(res.x), np.diff(res.y))
        assert step.max() < 1.5, f"jump of {step.max():.2f} m at heading {heading:.2f}"
        assert np.abs(res.wraps).max() >= 3
        gx, gy, _ = integrate(v, np.zeros(v.size), heading0=heading)
        assert np.hypot(res.x[-1] - gx[-1], res.y[-1] - gy[-1]) < 0.02 * v.sum()


def test_ring_tracks_cumulative_heading(multi: Tracker) -> None:
    rng = np.random.default_rng(3)
    w = rng.uniform(-0.3, 0.3, 1500)
    multi.reset(heading0=1.0)
    res = multi.run(np.zeros_like(w), w)
    truth = 1.0 + np.concatenate(([0.0], np.cumsum(w)))
    err = wrap_angle(res.heading - truth)
    assert np.abs(err).max() < 0.05
    # decoded ring neuron mod 2 pi agrees with the estimate
    ring_angle = decode_axis(multi.ring_activity[None, :], 1) * 2 * math.pi / 360
    assert abs(wrap_angle(ring_angle - truth[-1])) < 0.06


def test_streaming_equals_batch() -> None:
    tr = Tracker(TrackerConfig.multiscale())
    rng = np.random.default_rng(4)
    v, w = rng.uniform(0, 20, 150), rng.uniform(-0.1, 0.1, 150)
    batch = tr.run(v, w)
    tr.reset()
    poses = [tr.step(a, b) for a, b in zip(v, w, strict=True)]
    np.testing.assert_array_equal([p.x for p in poses], batch.x[1:])
    np.testing.assert_array_equal([p.heading for p in poses], batch.heading[1:])
    assert [p.scale_index for p in poses] == batch.scale_index.tolist()


def test_snapshot_callback_steps() -> None:
    tr = Tracker(TrackerConfig(scales=(1.0, 4.0), size=32))
    seen: list[int] = []
    poses: list[float] = []
    res = tr.run(np.ones(25), np.zeros(25), snapshot_every=10,
                 on_snapshot=lambda t, trk: seen.append(t) or poses.append(trk.pose.x))
    assert seen == [0, 10, 20]
    np.testing.assert_array_equal(poses, res.x[[1, 11, 21]])
    full = Tracker(TrackerConfig(scales=(1.0, 4.0), size=32)).run(np.ones(25), np.zeros(25))
    np.testing.assert_array_equal(res.x, full.x)


def test_scale_selection_rule() -> None:
    tr = Tracker(TrackerConfig.multiscale())
    v = np.array([0.0, 0.25, 0.26, 1.0, 1.5, 4.0, 4.1, 16.0, 19.9])
    res = tr.run(v, np.zeros(v.size))
    assert res.scale_index.tolist() == [0, 0, 1, 1, 2, 2, 3, 3, 3]


def test_reversing_moves_the_bump_backwards_along_the_body_heading(multi: Tracker) -> None:
    # forwards 60 m with a gentle left turn, back 30 m, forwards 40 m; encoder jitter at rest
    v = np.concatenate((np.full(60, 1.0), np.full(40, -0.75), np.zeros(20), np.full(40, 1.0)))
    v[100:120:3] = -0.00015
    w = np.concatenate((np.full(60, 0.01), np.full(40, -0.005), np.zeros(20), np.zeros(40)))
    multi.reset(x0=3.0, y0=-1.0, heading0=0.4)
    res = multi.run(v, w)
    x, y, h = integrate(v, w, x0=3.0, y0=-1.0, heading0=0.4)
    err = np.hypot(res.x - x, res.y - y)
    # as close as the same drive all forwards, and within 0.2 % of the 130 m driven
    multi.reset(x0=3.0, y0=-1.0, heading0=0.4)
    fwd = multi.run(np.abs(v), w)
    xf, yf, _ = integrate(np.abs(v), w, x0=3.0, y0=-1.0, heading0=0.4)
    assert err.max() <= 1.2 * np.hypot(fwd.x - xf, fwd.y - yf).max()
    assert err.max() < 0.002 * np.abs(v).sum()
    # the estimate's heading is the body's: continuous, never half a turn off while reversing
    np.testing.assert_allclose(res.heading, h, atol=np.radians(0.5))
    assert np.abs(np.diff(res.heading)).max() < 0.02
    # it really went back: 30 m backwards along the heading
    back = (res.x[100] - res.x[60]) * np.cos(h[80]) + (res.y[100] - res.y[60]) * np.sin(h[80])
    assert back == pytest.approx(-30.0, abs=0.1)


def test_speed_limits_are_symmetric() -> None:
    tr = Tracker(TrackerConfig(scales=(1.0,), size=32))
    limit = tr.speed_limit
    tr.check_input([-0.99 * limit, 0.99 * limit], [0.0, 0.0])
    with pytest.raises(InputRangeError, match=r"step 1: v = -.*outside the tracker's speed range \[-"):
        tr.check_input([0.5, -1.01 * limit], [0.0, 0.0])


@pytest.mark.parametrize(
    ("v", "w", "match"),
    [
        ([1.0, float("nan")], [0.0, 0.0], r"v\[1\].*not finite"),
        ([1.0, 1.0], [0.0, float("inf")], r"w\[1\].*not finite"),
        ([1.0, 1.0, 1.0], [0.0, 0.0], "3 steps but w has 2"),
        ([], [], "empty"),
    ],
)
def test_bad_input_is_named(v: list[float], w: list[float], match: str) -> None:
    tr = Tracker(TrackerConfig(scales=(1.0,), size=32))
    with pytest.raises(TrajectoryError, match=match):
        tr.run(v, w)


def test_collapsing_network_is_refused_when_built() -> None:
    # strong inhibition and little excitation: the initial bump dies while settling
    p = NetworkParams(activation_radius=2, excitation_radius=1, gamma=0.05, phi=0.2, iterations=1)
    cfg = TrackerConfig(scales=(1.0,), size=32, sheet=p, compensate_gain=False, settle_iterations=0)
    with pytest.raises(ConfigError, match=r"^sheet network \(.*phi=0\.2.*\): the initial bump collapses while"):
        Tracker(cfg)


def test_config_errors_are_named() -> None:
    with pytest.raises(ConfigError, match="increasing"):
        TrackerConfig(scales=(1.0, 0.5))
    with pytest.raises(ConfigError, match="size"):
        TrackerConfig(size=3)
    with pytest.raises(ConfigError, match="positive"):
        TrackerConfig(scales=(0.0, 1.0))


@pytest.mark.parametrize("config", [TrackerConfig.multiscale(size=40), TrackerConfig.single_scale(size=60)])
def test_compiled_tracker_equals_numpy_reference(config: TrackerConfig) -> None:
    from mcan.reference import run_reference

    rng = np.random.default_rng(6)
    v, w = rng.uniform(0, 20, 120), rng.uniform(-0.4, 0.4, 120)
    v[40:60] *= -1  # reversing
    tr = Tracker(config, x0=5.0, y0=-2.0, heading0=0.3)
    ref = run_reference(tr, v, w)
    fast = tr.run(v, w)
    np.testing.assert_allclose(fast.x, ref.x, rtol=0, atol=1e-8)
    np.testing.assert_allclose(fast.y, ref.y, rtol=0, atol=1e-8)
    np.testing.assert_allclose(fast.heading, ref.heading, rtol=0, atol=1e-10)
    np.testing.assert_array_equal(fast.scale_index, ref.scale_index)
    np.testing.assert_array_equal(fast.wraps, ref.wraps)


SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
TABLE1_PATHS = {"Berlin": 18, "Tokyo": 4, "Brisbane": 7, "NewYork": 7}


@pytest.mark.slow
@pytest.mark.skipif(not (SHARED / "csn-paper").is_dir() or not (SHARED / "kitti" / "poses").is_dir(),
                    reason="needs the reference data in ../shared/data (csn-paper, kitti/poses)")
def test_shipped_parameters_reach_the_error_floor_on_every_table1_row() -> None:
    """Multiscale paper ATE/m <= 0.00025 on every available Table I drive (and so on every row mean),
    shipped conf/network/tuned.yaml."""
    from mcan.io import load_kitti_drive, load_paper_drive, paper_city_files
    from mcan.io.paper import path_index
    from mcan.metrics import paper_ate_per_m
    from pipeline.config.networks import load_network_yaml

    sheet, ring = load_network_yaml(Path(__file__).resolve().parents[1] / "conf" / "network" / "tuned.yaml")
    tracker = Tracker(TrackerConfig.multiscale(sheet=sheet, ring=ring))
    rows = {city: [load_paper_drive(f) for f in paper_city_files(SHARED / "csn-paper", city) if path_index(f) < n]
            for city, n in TABLE1_PATHS.items()}
    rows["kitti"] = [load_kitti_drive(f) for f in sorted((SHARED / "kitti" / "poses").glob("*.txt"))[:11]]
    means, per_drive = {}, {}
    for name, drives in rows.items():
        errs = []
        for d in drives:
            tracker.reset(x0=float(d.x[0]), y0=float(d.y[0]), heading0=float(d.heading[0]))
            est = tracker.run(d.v, d.w)
            assert est.x.size == d.n_steps + 1 and np.isfinite(est.xy).all()
            errs.append(paper_ate_per_m(d.xy, est.xy, d.distance))
            per_drive[d.name] = errs[-1]
        if errs:
            means[name] = float(np.mean(errs))
    assert {"Berlin", "Tokyo", "kitti"} <= set(means)
    assert len(per_drive) == sum(len(v) for v in rows.values()) and min(per_drive.values()) > 0
    assert all(m <= 2.5e-4 for m in means.values()), means
    over = {k: round(v, 6) for k, v in per_drive.items() if v > 2.5e-4}
    assert not over, f"drives above 0.00025 ATE/m: {over}"


def _cut(a: np.ndarray, row: int, col: int, win: int) -> np.ndarray:
    """``win x win`` cells of ``a`` from ``(row, col)``, wrapping around the edges."""
    n = a.shape[0]
    return a[np.ix_((row + np.arange(win)) % n, (col + np.arange(win)) % n)]


@pytest.mark.parametrize("window", [12, 3])
def test_recorded_snapshots_equal_the_state(window: int) -> None:
    """The in-loop snapshots equal the arrays cut from the tracker's state after each step
    (run in segments the old way); the estimates equal one ``run``. Window 3 is smaller than
    the bumps: every snapshot keeps its sheets whole."""
    cfg = TrackerConfig.multiscale(size=32)
    rng = np.random.default_rng(11)
    v = np.abs(rng.normal(1.2, 0.8, 160))
    v[60:90] = 7.0  # the coarser sheets move too
    w = rng.normal(0.0, 0.08, 160)
    every = 7
    tr = Tracker(cfg)
    ref = tr.run(v, w)
    tr.reset()
    head = tr.run_recorded(v[:50], w[:50], every=every, window=window)  # two calls: slots continue
    tail = tr.run_recorded(v[50:], w[50:], every=every, window=window)
    assert head.error is None and tail.error is None
    for key in ("x", "y", "heading"):
        np.testing.assert_array_equal(np.concatenate((getattr(head.result, key), getattr(tail.result, key)[1:])),
                                      getattr(ref, key))
    np.testing.assert_array_equal(np.concatenate((head.result.wraps, tail.result.wraps)), ref.wraps)
    assert head.activity.steps.tolist() == list(range(7, 50, 7))
    assert tail.activity.steps.tolist() == list(range(56, 161, 7))
    old = Tracker(cfg)
    done, straddled, whole = 0, 0, 0
    for rec in (head.activity, tail.activity):
        for i, step in enumerate(rec.steps.tolist()):
            old.run(v[done:step], w[done:step])
            done = step
            sheets, boxes = old.sheet_activity, old._bbs
            np.testing.assert_array_equal(rec.ring[i], old.ring_activity.astype(np.float32))
            np.testing.assert_array_equal(rec.boxes[i], boxes)
            whole += i in rec.whole
            for k in range(4):
                r0, nr, c0, nc = boxes[k].tolist()
                row, col = rec.corners[i, k].tolist()
                np.testing.assert_array_equal(rec.windows[i, k], _cut(sheets[k], row, col, window).astype(np.float32))
                if i in rec.whole:
                    np.testing.assert_array_equal(rec.whole[i][k], sheets[k].astype(np.float32))
                if nr > window or nc > window:
                    assert i in rec.whole
                    continue
                full = np.zeros((32, 32), np.float32)  # the window holds every active cell
                full[np.ix_((row + np.arange(window)) % 32, (col + np.arange(window)) % 32)] = rec.windows[i, k]
                np.testing.assert_array_equal(full, sheets[k].astype(np.float32))
                if r0 + nr <= 32 and c0 + nc <= 32:  # inside the sheet: centred, clamped (no wraparound)
                    assert row == min(max(r0 - (window - nr) // 2, 0), 32 - window)
                    assert col == min(max(c0 - (window - nc) // 2, 0), 32 - window)
                else:
                    straddled += 1
    assert (whole == len(head.activity) + len(tail.activity)) if window == 3 else (straddled > 0 and whole == 0)
    now = tr.record_activity(window)
    assert now.steps.tolist() == [160]
    np.testing.assert_array_equal(now.ring[0], tr.ring_activity.astype(np.float32))
