"""The reference dynamics (mcan/authors.py) against the authors' formulas, written out here as
plain loops over whole arrays the way their Scripts/CAN.py computes them (small grids)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from mcan.authors import (
    AuthorsTracker,
    ReferenceChanges,
    _decode_line,
    _wrap_count,
    check_dynamics,
    make_tracker,
    ring_kernel,
    sheet_kernel,
)
from mcan.errors import ConfigError
from mcan.params import NetworkParams
from mcan.tracker import Tracker, TrackerConfig

SHEET = NetworkParams(activation_radius=10, excitation_radius=2, gamma=0.110262708, phi=6.51431074e-4, iterations=3)
RING = NetworkParams(activation_radius=13, excitation_radius=4, gamma=2.70983783, phi=4.84668851e-2, iterations=2)
DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


# ------------------------------------------------------------------------------------------
# their code, as loops over whole arrays
# ------------------------------------------------------------------------------------------
def their_1d_weights(r: int) -> np.ndarray:
    """attractorNetwork.full_weights: normal density, std of the integers -r..r."""
    x = np.arange(-r, r + 1)
    sd = math.sqrt(sum(float(i) ** 2 for i in x) / x.size)
    return np.array([math.exp(-(float(i) ** 2) / (2 * sd**2)) / (sd * math.sqrt(2 * math.pi)) for i in x])


def their_2d_weights(r: int) -> np.ndarray:
    """attractorNetwork2D.full_weights: exp(-(x^2 + y^2) / 2) on a linspace(-1, 1) grid."""
    u = [-1.0 + 2.0 * i / (2 * r) for i in range(2 * r + 1)]
    return np.array([[math.exp(-(a * a + b * b) / 2.0) for b in u] for a in u])


def their_ring_update(prev: np.ndarray, delta: float, p: NetworkParams) -> np.ndarray:
    n = prev.size
    e = p.excitation_radius
    t = math.floor(delta) if delta > 0 else math.ceil(delta)
    full = np.zeros(n)
    for i in range(n):
        if prev[i] > 0:
            full[(i + t) % n] = prev[i] * p.gamma
    frac = delta - int(delta)
    sgn = 1 if frac > 0 else -1
    shifted = np.zeros(n)
    for i in range(n):
        if full[i] != 0:
            shifted[(i + sgn) % n] = full[i]
    copy = full * (1 - abs(frac)) + shifted * abs(frac) + prev
    excite = np.zeros(n)
    w = their_1d_weights(e)
    for i in range(n):
        if copy[i] != 0:
            for k, d in enumerate(range(-e, e + 1)):
                excite[(i + d) % n] += w[k] * prev[i]
    inhibit = sum(excite[i] * p.phi for i in range(n) if excite[i] != 0)
    out = prev + copy + excite - inhibit
    out = out / math.sqrt(sum(v * v for v in out))
    out[out < 0] = 0
    return out


def their_decoding(line: np.ndarray, radius: int = 5, angle: bool = False) -> float:
    """activityDecoding (neurons, (N-1, N) reads 0) or activityDecodingAngle (degrees)."""
    n = line.size
    peak = int(np.argmax(line))
    local = np.zeros(n)
    for i in range(-radius, radius + 1):
        local[(peak + i) % n] = line[(peak + i) % n]
    sx = sum(local[j] * math.cos(math.radians(j * 360 / n)) for j in range(n))
    sy = sum(local[j] * math.sin(math.radians(j * 360 / n)) for j in range(n))
    deg = math.degrees(math.atan2(sy, sx)) % 360
    if angle:
        return deg
    pos = n * (deg / 360)
    return 0.0 if pos > n - 1 else pos


def their_fractional_shift(m: np.ndarray, d_row: float, d_col: float) -> np.ndarray:
    out = np.zeros_like(m)
    for axis, delta in ((1, d_col), (0, d_row)):
        frac = delta % 1
        if frac == 0.0:
            out = m.copy()
            continue
        s = 1 if delta > 0 else -1
        frac = frac if delta > 0 else 1 - frac
        out = out + (1 - frac) * m + frac * np.roll(m, s, axis=axis)
    return out / np.linalg.norm(out)


def their_sheet_update(prev: np.ndarray, d_row: float, d_col: float, p: NetworkParams) -> np.ndarray:
    n = prev.shape[0]
    e = p.excitation_radius

    def trunc(x: float) -> int:
        return math.ceil(x) if x < 0 else math.floor(x)

    full = np.zeros_like(prev)
    for r, c in zip(*np.nonzero(prev), strict=True):
        full[(r + trunc(d_row)) % n, (c + trunc(d_col)) % n] = prev[r, c]
    copy = their_fractional_shift(full, d_row, d_col) * p.gamma
    excited = np.zeros_like(prev)
    g = their_2d_weights(e)
    for r, c in zip(*np.nonzero(copy), strict=True):
        for i in range(2 * e + 1):
            for j in range(2 * e + 1):
                excited[(r + i - e) % n, (c + j - e) % n] += g[i, j] * copy[r, c]
    total = copy + prev + excited
    inhibit = sum(v * p.phi for v in total.ravel() if v != 0)
    out = prev + copy + excited - inhibit
    out[out < 0] = 0
    return out / np.linalg.norm(out)


def their_decode_sheet(x: np.ndarray) -> tuple[float, float]:
    row = int(np.argmax(np.max(x, axis=1)))
    col = int(np.argmax(np.max(x, axis=0)))
    return their_decoding(x[row, :]), their_decoding(x[:, col])


def their_track(v: np.ndarray, w: np.ndarray, scales: list[float], n: int) -> tuple[np.ndarray, np.ndarray]:
    """headDirectionAndPlaceNoWrapNet over every step (start at the origin, heading 0)."""
    ring = np.zeros(360)
    a = RING.activation_radius
    ring[np.arange(-a, a + 1) % 360] = their_1d_weights(a)
    start = np.zeros((n, n))
    g = their_2d_weights(SHEET.excitation_radius)
    e = SHEET.excitation_radius
    for i in range(2 * e + 1):
        for j in range(2 * e + 1):
            start[(i - e) % n, (j - e) % n] = g[i, j]
    sheets = [their_sheet_update(start, 0.0, 0.0, SHEET) for _ in scales]
    expect = [0.0, 0.0]
    xs, ys = [], []
    for t in range(v.size):
        for _ in range(RING.iterations):
            ring = their_ring_update(ring, math.degrees(w[t]), RING)
        direction = their_decoding(ring, angle=True)
        k = next((j for j, s in enumerate(scales) if v[t] <= s), len(scales) - 1)
        speed = v[t] / scales[k]
        for _ in range(SHEET.iterations):
            pc, pr = (round(q, 0) for q in their_decode_sheet(sheets[k]))
            d_row = np.round(speed * np.sin(np.deg2rad(direction)), 6)
            d_col = np.round(speed * np.cos(np.deg2rad(direction)), 6)
            sheets[k] = their_sheet_update(sheets[k], d_row, d_col, SHEET)
            nc, nr = (round(q, 0) for q in their_decode_sheet(sheets[k]))
            wc = 1 if pc > nc and (direction <= 90 or direction >= 270) else (
                -1 if pc < nc and 90 <= direction <= 270 else 0)
            wr = 1 if pr > nr and 0 <= direction <= 180 else (-1 if pr < nr and 180 <= direction <= 360 else 0)
            expect[0] += wc * n * scales[k]
            expect[1] += wr * n * scales[k]
        dec = [their_decode_sheet(s) for s in sheets]
        xs.append(sum(d[0] * s for d, s in zip(dec, scales, strict=True)) + expect[0])
        ys.append(sum(d[1] * s for d, s in zip(dec, scales, strict=True)) + expect[1])
    return np.array(xs), np.array(ys)


# ------------------------------------------------------------------------------------------
def test_kernels_are_their_weights() -> None:
    for r in (2, 4, 13):
        np.testing.assert_allclose(ring_kernel(r), their_1d_weights(r), rtol=1e-13)
    # 4: sigma = sqrt(20/3), peak 1 / (sigma sqrt(2 pi))
    assert ring_kernel(4)[4] == pytest.approx(1 / (math.sqrt(20 / 3) * math.sqrt(2 * math.pi)), rel=1e-13)
    for r in (1, 2, 5):
        np.testing.assert_allclose(np.outer(sheet_kernel(r), sheet_kernel(r)), their_2d_weights(r), rtol=1e-13)
    assert sheet_kernel(2).tolist() == pytest.approx([math.exp(-0.5), math.exp(-0.125), 1.0, math.exp(-0.125),
                                                       math.exp(-0.5)])


@pytest.mark.parametrize("size", [16, 40])
def test_whole_drive_matches_their_loop(size: int) -> None:
    rng = np.random.default_rng(3)
    steps = 40
    v = rng.uniform(0.0, 9.0, steps)
    w = rng.normal(0.0, 0.3, steps)
    w[:3] = 0.0  # heading exactly 0: the column fraction is dropped
    w[10] = 2.5  # a turn of more than one iteration's worth
    scales = [1.0, 4.0]
    ex, ey = their_track(v, w, scales, size)
    cfg = TrackerConfig(scales=tuple(scales), size=size, sheet=SHEET, ring=RING, compensate_gain=False)
    res = AuthorsTracker(cfg).run(v, w)
    np.testing.assert_allclose(res.x[1:], ex, atol=1e-9)
    np.testing.assert_allclose(res.y[1:], ey, atol=1e-9)
    assert np.abs(ex).max() > 5.0  # the drive moved


def test_ring_update_matches_their_loop() -> None:
    tr = AuthorsTracker(TrackerConfig(scales=(1.0,), size=16, sheet=SHEET, ring=RING, compensate_gain=False))
    ring = tr.ring_activity
    for deg in (3.7, -12.25, 0.0, 200.0, -0.4):
        tr.step(0.0, math.radians(deg))
        for _ in range(RING.iterations):
            ring = their_ring_update(ring, deg, RING)
        np.testing.assert_allclose(tr.ring_activity, ring, atol=1e-13)


def test_column_fraction_dropped_at_heading_zero() -> None:
    """At exactly 0 degrees their fractional_shift keeps only the integer shift: 0.6 neurons per
    update leaves the bump where it is; the bilinear shift moves it."""
    cfg = TrackerConfig(scales=(1.0,), size=30, sheet=SHEET, ring=RING, compensate_gain=False)
    res = AuthorsTracker(cfg).run(np.full(10, 0.6), np.zeros(10))
    assert np.all(res.x == 0.0) and np.all(res.y == 0.0)
    moved = AuthorsTracker(cfg, changes=ReferenceChanges(bilinear_shift=True)).run(np.full(10, 0.6), np.zeros(10))
    assert moved.x[-1] > 1.0


def test_whole_shift_overshoots_split_shift_does_not() -> None:
    """Each of the 3 updates moves the copy by the whole v / s: a 1 m/neuron sheet at 5 m/step
    goes much further than 5 m per step; with the shift split it stays below."""
    cfg = TrackerConfig(scales=(1.0,), size=200, sheet=SHEET, ring=RING, compensate_gain=False)
    v, w = np.full(60, 5.0), np.concatenate(([math.radians(30.0)], np.zeros(59)))
    whole = AuthorsTracker(cfg).run(v, w)
    split = AuthorsTracker(cfg, changes=ReferenceChanges(split_shift=True)).run(v, w)
    dist = lambda r: float(np.hypot(r.x[-1] - r.x[20], r.y[-1] - r.y[20]))  # noqa: E731
    assert dist(whole) > 1.5 * 40 * 5.0
    assert dist(split) < 40 * 5.0


def test_decoding_window_and_last_cell() -> None:
    x = np.zeros((1, 20))
    x[0, [3, 4, 5]] = [1.0, 2.0, 1.0]
    x[0, 15] = 1.5  # outside the 11 cells around the peak: ignored
    assert _decode_line(x, 0, 1, 4) == pytest.approx(their_decoding(x[0]), abs=1e-12)
    assert _decode_line(x, 0, 1, 4) == pytest.approx(4.0, abs=1e-12)
    y = np.zeros((1, 20))
    y[0, [19, 0]] = [2.0, 1.0]  # circular mean between 19 and 20: above N - 1 reads 0
    assert their_decoding(y[0]) == 0.0
    assert _decode_line(y, 0, 1, 19) == 0.0


@pytest.mark.parametrize(("prev", "new", "heading", "axis", "wraps"), [
    (99.0, 0.0, 10.0, 0, 1),     # a true wrap to the right
    (50.2, 49.4, 45.0, 0, 1),    # backward jitter while heading right counts as a wrap
    (49.0, 50.0, 180.0, 0, -1),  # forward jitter while heading left
    (50.0, 50.4, 300.0, 0, 0),   # same cell after rounding
    (30.0, 29.0, 90.0, 0, 1),    # at exactly 90 degrees both sides apply
    (30.0, 31.0, 90.0, 0, -1),
    (10.0, 9.0, 170.0, 1, 1),    # rows: up is 0..180
    (10.0, 11.0, 200.0, 1, -1),
    (10.0, 11.0, 100.0, 1, 0),
])
def test_their_wrap_rule(prev: float, new: float, heading: float, axis: int, wraps: int) -> None:
    assert _wrap_count(prev, new, 100, heading, axis, False) == wraps


def test_unwrap_counts_only_jumps() -> None:
    assert _wrap_count(50.2, 49.4, 100, 45.0, 0, True) == 0
    assert _wrap_count(99.0, 0.5, 100, 45.0, 0, True) == 1
    assert _wrap_count(0.5, 99.0, 100, 180.0, 0, True) == -1


def test_start_pose_frame() -> None:
    """The networks run in the start pose's frame: a drive from (5, -2) heading 0.3 is the drive
    from the origin, rotated and moved."""
    cfg = TrackerConfig(scales=(0.25, 1.0, 4.0), size=40, sheet=SHEET, ring=RING, compensate_gain=False)
    rng = np.random.default_rng(0)
    v, w = rng.uniform(0, 8, 50), rng.normal(0, 0.2, 50)
    a = AuthorsTracker(cfg).run(v, w)
    b = AuthorsTracker(cfg, x0=5.0, y0=-2.0, heading0=0.3).run(v, w)
    c, s = math.cos(0.3), math.sin(0.3)
    np.testing.assert_allclose(b.x, 5.0 + c * a.x - s * a.y, atol=1e-9)
    np.testing.assert_allclose(b.y, -2.0 + s * a.x + c * a.y, atol=1e-9)
    np.testing.assert_allclose(b.heading, a.heading + 0.3, atol=1e-12)


def test_streaming_equals_batch_and_reset() -> None:
    cfg = TrackerConfig(scales=(1.0, 4.0), size=32, sheet=SHEET, ring=RING, compensate_gain=False)
    rng = np.random.default_rng(1)
    v, w = rng.uniform(0, 6, 30), rng.normal(0, 0.2, 30)
    tr = AuthorsTracker(cfg)
    batch = tr.run(v, w)
    tr.reset()
    poses = [tr.step(a, b) for a, b in zip(v, w, strict=True)]
    np.testing.assert_allclose([p.x for p in poses], batch.x[1:], atol=1e-12)
    seen: list[int] = []
    tr.reset()
    snap = tr.run(v, w, snapshot_every=7, on_snapshot=lambda t, _: seen.append(t))
    assert seen == [0, 7, 14, 21, 28]
    np.testing.assert_allclose(snap.xy, batch.xy, atol=1e-12)


def test_factory_and_errors(monkeypatch: pytest.MonkeyPatch) -> None:
    import mcan.authors

    cfg = TrackerConfig(scales=(1.0,), size=16, sheet=SHEET, ring=RING, compensate_gain=False)
    assert isinstance(make_tracker(cfg, "reference"), AuthorsTracker)
    assert mcan.authors.Tracker is Tracker
    built: list[TrackerConfig] = []
    monkeypatch.setattr(mcan.authors, "Tracker", built.append)  # "mcan" builds mcan.tracker.Tracker(config)
    make_tracker(cfg)
    assert built == [cfg]
    monkeypatch.undo()
    with pytest.raises(ConfigError, match="dynamics"):
        make_tracker(cfg, "authors")
    with pytest.raises(ConfigError, match="only apply"):
        make_tracker(cfg, "mcan", ReferenceChanges(unwrap=True))
    with pytest.raises(ConfigError, match="decoding window"):
        AuthorsTracker(TrackerConfig(scales=(1.0,), size=10, sheet=SHEET, ring=RING))
    with pytest.raises(ConfigError, match="collapses"):
        AuthorsTracker(TrackerConfig(scales=(1.0,), size=16, ring=RING,
                                     sheet=NetworkParams(excitation_radius=2, gamma=0.1, phi=0.2)))


def test_check_dynamics() -> None:
    from pipeline.config.schema import Config, TrackerSpec

    cfg = Config()
    check_dynamics(cfg)
    cfg.model.dynamics = "authors"
    with pytest.raises(ConfigError, match=r"model\.dynamics='authors'"):
        check_dynamics(cfg)
    cfg.model.dynamics = "reference"
    with pytest.raises(ConfigError, match=r"model\.compensate_gain=true"):
        check_dynamics(cfg)
    cfg.model.compensate_gain = False
    check_dynamics(cfg)
    cfg.report.speed_ranges = [1.0, 20.0]
    with pytest.raises(ConfigError, match=r"report\.speed_ranges"):
        check_dynamics(cfg)
    cfg.report.speed_ranges = []
    cfg.report.noise_study.speed_white = [0.02]
    with pytest.raises(ConfigError, match=r"report\.noise_study\.speed_white"):
        check_dynamics(cfg)
    cfg.report.noise_study.speed_white = []
    cfg.model.trackers = {"tiny": TrackerSpec(scales=[1.0], size=10)}
    with pytest.raises(ConfigError, match=r"model\.trackers\.tiny\.size=10"):
        check_dynamics(cfg)
    cfg.model.dynamics = "mcan"
    cfg.model.reference.split_shift = True
    with pytest.raises(ConfigError, match=r"model\.reference\.split_shift=true"):
        check_dynamics(cfg)


# ------------------------------------------------------------------------------------------
# Table I with the reference dynamics on the data held here
# ------------------------------------------------------------------------------------------
def _means(drives: list, cfg: TrackerConfig) -> float:
    from mcan.metrics import paper_ate_per_m

    tr = AuthorsTracker(cfg)
    out = []
    for d in drives:
        tr.reset(x0=d.x[0], y0=d.y[0], heading0=d.heading[0])
        out.append(paper_ate_per_m(d.xy, tr.run(d.v, d.w).xy, d.distance))
    return float(np.mean(out))


@pytest.mark.skipif(not (DATA / "csn-paper" / "Berlin").is_dir() or not (DATA / "kitti" / "poses").is_dir(),
                    reason="reference data ../shared/data (csn-paper/Berlin, Tokyo and kitti/poses) not present")
def test_table1_rows_within_the_papers_spread() -> None:
    from mcan.io import load_kitti_drive, load_paper_drive, paper_city_files

    multi = TrackerConfig.multiscale(sheet=SHEET, ring=RING, compensate_gain=False)
    single = TrackerConfig.single_scale(sheet=SHEET, ring=RING, compensate_gain=False)
    paper = {"Berlin": ((0.896, 0.166), (0.046, 0.021)), "Tokyo": ((1.093, 0.110), (0.068, 0.010))}
    for city, n in (("Berlin", 18), ("Tokyo", 4)):
        drives = [load_paper_drive(f) for f in paper_city_files(DATA / "csn-paper", city)[:n]]
        for cfg, (mean, std) in zip((single, multi), paper[city], strict=True):
            assert abs(_means(drives, cfg) - mean) <= std, (city, cfg.scales)
    kitti = [load_kitti_drive(p) for p in sorted((DATA / "kitti" / "poses").glob("0[0-4].txt"))]
    # the authors' own saved results on KITTI 00-04: 0.209 single, 0.0496 multi
    assert _means(kitti, single) == pytest.approx(0.209, rel=0.1)
    assert _means(kitti, multi) == pytest.approx(0.0496, rel=0.1)
