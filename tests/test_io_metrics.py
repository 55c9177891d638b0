"""Drive readers, the canonical integrator, the drive table and the metrics."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from mcan.drive import Drive, integrate
from mcan.errors import DataFormatError, TrajectoryError
from mcan.io import load_kitti_drive, load_paper_drive, read_drive, read_kitti_poses, write_drive
from mcan.metrics import Alignment, ate, evaluate, paper_ate_per_m, segment_errors, umeyama_se2


def test_kitti_velocities_reproduce_ground_truth(kitti00: Path) -> None:
    d = load_kitti_drive(kitti00)
    assert d.n_steps == 4540 and d.dt == pytest.approx(0.1)
    poses = read_kitti_poses(kitti00)
    x, y, _ = integrate(d.v, d.w, x0=d.x[0], y0=d.y[0], heading0=d.heading[0])
    assert np.abs(x - poses[:, 0, 3]).max() <= 1e-6
    assert np.abs(y - poses[:, 2, 3]).max() <= 1e-6
    assert np.all(np.abs(d.w) <= math.pi)


def test_kitti_line_with_11_numbers(tmp_path: Path) -> None:
    f = tmp_path / "07.txt"
    f.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(DataFormatError, match=r"07.txt, line 2: expected 12 numbers.*found 11"):
        read_kitti_poses(f)
    with pytest.raises(DataFormatError, match="does not exist"):
        read_kitti_poses(tmp_path / "missing.txt")


def test_paper_protocol(paper_root: Path) -> None:
    f = paper_root / "Tokyo" / "Japan3.npz"
    d = load_paper_drive(f)
    raw = np.load(f)
    n = min(raw["speeds"].size, 1000)
    np.random.seed(3 * 2)  # noqa: NPY002 - the paper's own legacy seeding, for comparison
    expected = np.random.uniform(0, 20, n)  # noqa: NPY002
    np.testing.assert_array_equal(d.v, expected)
    np.testing.assert_array_equal(d.w, raw["angVel"][:n])
    x, _, _ = integrate(d.v, d.w)
    np.testing.assert_allclose(d.x, x)
    assert d.meta["seed"] == 6 and d.name == "Tokyo/3"


def test_paper_native_drive_matches_true_pos(paper_root: Path) -> None:
    f = paper_root / "Berlin" / "BerlineEnvPath0.npz"
    d = load_paper_drive(f, protocol=False)
    raw = np.load(f)
    sp = raw["startPose"]
    x, y, _ = integrate(d.v, d.w, x0=sp[0], y0=sp[1], heading0=sp[2])
    np.testing.assert_allclose(np.column_stack((x, y)), raw["truePos"], atol=1e-9)


def test_paper_drive_bad_file(tmp_path: Path) -> None:
    bad = tmp_path / "Berlin" / "BerlineEnvPath1.npz"
    bad.parent.mkdir()
    np.savez(bad, speeds=np.ones(5))
    with pytest.raises(DataFormatError, match="missing key"):
        load_paper_drive(bad)


def test_drive_table_roundtrip(tmp_path: Path) -> None:
    d = Drive.from_velocities([1.0, 2.0, 0.5], [0.0, 0.1, -0.2], x0=3.0, heading0=0.5, dt=0.5, name="t",
                              meta={"city": "x", "seed": 7})
    path = write_drive(d, tmp_path / "d.parquet", extra={"v_true": d.v})
    back = read_drive(path)
    np.testing.assert_array_equal(back.v, d.v)
    np.testing.assert_array_equal(back.heading, d.heading)
    assert back.dt == 0.5 and back.meta == {"city": "x", "seed": 7} and back.name == "t"
    import pandas as pd

    frame = pd.read_parquet(path)
    assert list(frame.columns[:6]) == ["t", "v", "w", "x", "y", "heading"]
    assert frame["v"].iloc[0] == 0.0 and frame["x"].iloc[0] == 3.0


def test_drive_rejects_inconsistent_arrays() -> None:
    with pytest.raises(TrajectoryError, match="T \\+ 1"):
        Drive(np.ones(3), np.zeros(3), np.zeros(3), np.zeros(4), np.zeros(4))


def test_se2_alignment_recovers_transform() -> None:
    rng = np.random.default_rng(0)
    gt = np.cumsum(rng.normal(size=(300, 2)), axis=0)
    th = 0.7
    rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    est = gt @ rot.T + np.array([12.0, -4.0])
    r, _ = umeyama_se2(est, gt)
    np.testing.assert_allclose(r, rot.T, atol=1e-12)
    assert ate(gt, est, Alignment.SE2) == pytest.approx(0.0, abs=1e-9)
    assert ate(gt, est, Alignment.NONE) > 1.0


def test_paper_metric_hand_computed() -> None:
    gt = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 4.0]])  # distance 7 m
    est = np.array([[0.0, 0.0], [4.0, 0.0], [3.0, 6.0]])
    # RMSE_x = sqrt((0 + 1 + 0) / 3), RMSE_y = sqrt((0 + 0 + 4) / 3)
    expected = (math.sqrt(1 / 3) + math.sqrt(4 / 3)) / 7
    assert paper_ate_per_m(gt, est) == pytest.approx(expected, rel=1e-12)
    e = evaluate(gt, est)
    assert e.ate == pytest.approx(math.sqrt((0 + 1 + 4) / 3))
    assert e.max_error == pytest.approx(2.0) and e.distance == pytest.approx(7.0)


def test_segment_errors_do_not_accumulate() -> None:
    gt = np.column_stack((np.arange(100.0), np.zeros(100)))
    th = 0.1  # a constant heading error: the estimate is the truth rotated about the start
    est = gt @ np.array([[math.cos(th), math.sin(th)], [-math.sin(th), math.cos(th)]])
    seg = segment_errors(gt, est, 20.0)
    assert seg.size == 5 and seg.max() < 1e-9  # each segment is a rigid motion, realigned
    assert ate(gt, est) > 1.0


def test_metrics_reject_nan() -> None:
    with pytest.raises(TrajectoryError, match="NaN"):
        ate(np.zeros((3, 2)), np.array([[0, 0], [np.nan, 0], [0, 0]]))


def test_against_evo_if_installed() -> None:
    evo_metrics = pytest.importorskip("evo.core.metrics", reason="evo (optional test oracle) is not installed")
    from evo.core.trajectory import PosePath3D

    rng = np.random.default_rng(5)
    gt = np.cumsum(rng.normal(size=(200, 2)), axis=0)
    est = gt + rng.normal(scale=0.3, size=gt.shape) + 2.0
    q = np.tile([1.0, 0, 0, 0], (200, 1))
    ref = PosePath3D(np.column_stack((gt, np.zeros(200))), q)
    es = PosePath3D(np.column_stack((est, np.zeros(200))), q)
    es.align(ref)
    m = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    m.process_data((ref, es))
    assert ate(gt, est, Alignment.SE2) == pytest.approx(m.get_statistic(evo_metrics.StatisticsType.rmse), rel=1e-9)
