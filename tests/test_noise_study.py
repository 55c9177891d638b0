"""Robustness to odometry noise: the study puts trackers and dead reckoning on the same noisy
input, scores them per true metre, and the score stage divides by the true distance too."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hydra import compose, initialize_config_dir
from omegaconf import DictConfig

from mcan.drive import Drive, integrate
from mcan.errors import ConfigError
from mcan.io import read_drive
from mcan.metrics import paper_ate_per_m, path_length
from pipeline.config.schema import register
from pipeline.config.validate import check_config
from pipeline.csn.noise import OdometryNoise, apply_noise
from pipeline.run import CONF_DIR, run
from pipeline.stages.studies import true_distance

ROOT = Path(__file__).resolve().parents[1]
TINY = ["data.n_drives=1", "data.length_km=0.6", "data.plot_map=false", "logs=off", "progress=false",
        "model.trackers.single.size=48", "model.trackers.multi.size=32"]


def cfg_of(*overrides: str) -> DictConfig:
    register()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


def test_relative_white_speed_noise_scales_with_the_speed() -> None:
    v = np.array([0.0, 1.0, 10.0, 20.0] * 500)
    noisy, _ = apply_noise(v, np.zeros_like(v), OdometryNoise(sigma_v_rel=0.02), np.random.default_rng(1))
    assert np.all(noisy[v == 0.0] == 0.0)
    for speed in (1.0, 10.0, 20.0):
        rel = noisy[v == speed] / speed - 1.0
        assert abs(rel.std() - 0.02) < 0.004 and abs(rel.mean()) < 0.004
    with pytest.raises(ConfigError, match="sigma_v_rel must be >= 0"):
        OdometryNoise(sigma_v_rel=-0.01)


def test_true_distance_of_a_noisy_drive_is_the_length_of_the_true_path() -> None:
    rng = np.random.default_rng(0)
    clean = Drive.from_velocities(rng.uniform(0, 10, 400), rng.normal(0, 0.05, 400))
    v, w = apply_noise(clean.v, clean.w, OdometryNoise(scale_v=0.03), np.random.default_rng(2))
    noisy = Drive(v, w, clean.x, clean.y, clean.heading, meta={"noise": OdometryNoise(scale_v=0.03).to_dict()})
    assert true_distance(clean) == clean.distance
    assert true_distance(noisy) == pytest.approx(clean.distance, rel=1e-12)
    assert noisy.distance == pytest.approx(1.03 * clean.distance, rel=1e-9)  # what used to be divided by


@pytest.fixture(scope="module")
def noisy_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny run with noisy simulated odometry and the noise study at a few levels."""
    out = tmp_path_factory.mktemp("noise") / "run"
    cfg = cfg_of(*TINY, "data.noise.scale_v=0.05", "report.noise_study.speed_scale=[0.02,0.05]",
                 "report.noise_study.speed_white=[0.02]", "report.noise_study.heading_white=[0.002]")
    run(cfg, out)
    return out


def test_score_divides_by_the_true_distance(noisy_run: Path) -> None:
    metrics = pd.read_csv(noisy_run / "metrics.csv")
    index = pd.read_csv(noisy_run / "data" / "index.csv")
    drive = read_drive(noisy_run / index.file.iloc[0])
    assert drive.meta["noise"]["scale_v"] == 0.05
    assert np.allclose(metrics.distance, path_length(drive.xy), rtol=1e-12)
    assert path_length(drive.xy) == pytest.approx(drive.distance / 1.05, rel=2e-3)


def test_noise_study_reports_trackers_and_dead_reckoning_side_by_side(noisy_run: Path) -> None:
    frame = pd.read_csv(noisy_run / "noise_study.csv")
    assert set(frame.model) == {"multi", "single", "dead_reckoning"}
    assert set(zip(frame.kind, frame.level, strict=True)) == {
        ("clean", 0.0), ("speed_scale", 0.02), ("speed_scale", 0.05), ("speed_white", 0.02), ("heading_white", 0.002)}
    # dead reckoning of the same input, recomputed here: a scale error is deterministic
    index = pd.read_csv(noisy_run / "data" / "index.csv")
    drive = read_drive(noisy_run / index.file.iloc[0])
    for level in (0.02, 0.05):
        # the study starts from the drive's own (noisy) odometry: its true path is the truth
        x, y, _ = integrate((1 + level) * drive.v, drive.w, x0=drive.x[0], y0=drive.y[0], heading0=drive.heading[0])
        want = paper_ate_per_m(drive.xy, np.column_stack((x, y)), path_length(drive.xy))
        got = frame[(frame.kind == "speed_scale") & (frame.level == level) & (frame.model == "dead_reckoning")]
        assert float(got.paper_ate_per_m.iloc[0]) == pytest.approx(want, rel=1e-9)
    assert np.allclose(frame.distance_m, path_length(drive.xy), rtol=1e-12)
    summary = pd.read_csv(noisy_run / "noise_study_summary.csv")
    row = summary[(summary.kind == "speed_scale") & (summary.level == 0.05) & (summary.model == "multi")].iloc[0]
    dr = summary[(summary.kind == "speed_scale") & (summary.level == 0.05) & (summary.model == "dead_reckoning")]
    assert row.ratio_to_dead_reckoning == pytest.approx(row["mean"] / float(dr["mean"].iloc[0]))
    text = (noisy_run / "noise_study.md").read_text()
    assert "| speed_white | 0.02 |" in text and "multi / DR" in text
    assert (noisy_run / "figures" / "noise_study.png").stat().st_size > 10_000
    assert "figures/noise_study.png" in (noisy_run / "report.md").read_text()


def test_study_levels_are_checked_before_any_stage() -> None:
    from pipeline.config.schema import to_object

    with pytest.raises(ConfigError, match=r"report\.noise_study\.speed_white: level -0\.1 must be a finite number >="):
        check_config(to_object(cfg_of(*TINY, "report.noise_study.speed_white=[-0.1]")))
    with pytest.raises(ConfigError, match=r"report\.noise_study\.speed_scale: level -1\.0 must be"):
        check_config(to_object(cfg_of(*TINY, "report.noise_study.speed_scale=[-1.0]")))


def test_a_network_that_cannot_track_fails_before_any_stage(tmp_path: Path) -> None:
    from pipeline.config.schema import to_object

    with pytest.raises(ConfigError, match=r"^network\.sheet, model\.trackers\.\w+: sheet network \(.*gamma=0,.*\): "
                                          r"the bump does not move"):
        check_config(to_object(cfg_of(*TINY, "network=default", "network.sheet.gamma=0")))
    with pytest.raises(ConfigError, match=r"^network\.ring, model\.trackers\.\w+: ring network .*collapses"):
        check_config(to_object(cfg_of(*TINY, "network=default", "network.ring.phi=0.3")))


SHARED = ROOT.parent / "shared" / "data"


@pytest.mark.slow
@pytest.mark.skipif(not (SHARED / "kitti" / "poses" / "00.txt").is_file()
                    or not (SHARED / "csn-paper" / "Berlin").is_dir(),
                    reason="needs ../shared/data/kitti/poses/00.txt and ../shared/data/csn-paper/Berlin")
def test_multiscale_within_10_percent_of_dead_reckoning_under_noise(tmp_path: Path) -> None:
    """experiment=odometry_noise at the issue's levels: multiscale ATE <= 1.1 x dead reckoning of
    the same noisy input on KITTI 00 and the Berlin drives (2 % white speed noise, 2 % scale,
    white heading noise 0.002 rad/step, heading bias 1e-4 rad/step)."""
    cfg = cfg_of("experiment=odometry_noise", "progress=false", "report.figures=false",
                 "report.noise_study.speed_scale=[0.02]", "report.noise_study.speed_white=[0.02]",
                 "report.noise_study.heading_bias=[1e-4]", "report.noise_study.heading_white=[0.002]")
    run(cfg, tmp_path / "run")
    summary = pd.read_csv(tmp_path / "run" / "noise_study_summary.csv")
    multi = summary[(summary.model == "multi") & (summary.kind != "clean")]
    assert set(multi.dataset) == {"Berlin", "kitti"} and len(multi) == 8
    assert (multi.ratio_to_dead_reckoning <= 1.1).all(), multi.to_string()
