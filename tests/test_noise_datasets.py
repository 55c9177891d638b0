"""report.noise_study.datasets: data set names, drive names, or `all` (every drive of the run)."""

from __future__ import annotations

import pytest
from hydra import compose, initialize_config_dir

from mcan.errors import ConfigError
from pipeline.config.schema import register, to_object
from pipeline.config.validate import check_config
from pipeline.run import CONF_DIR
from pipeline.stages.studies import _study_names


def _cfg(*overrides: str):  # type: ignore[no-untyped-def]
    register()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return to_object(compose(config_name="config", overrides=["experiment=odometry_noise", *overrides]))


def test_the_default_study_takes_berlin_and_kitti_00_and_the_run_all_of_table1() -> None:
    cfg = _cfg()
    assert _study_names(cfg) == ["Berlin", "kitti/00"]
    assert list(cfg.data.kitti_sequences) == list(range(11))  # the run itself tracks every KITTI sequence


def test_all_takes_every_drive_and_a_bad_value_is_one_line() -> None:
    assert _study_names(_cfg("report.noise_study.datasets=all")) == []
    assert _study_names(_cfg("report.noise_study.datasets=[Tokyo,kitti/04]")) == ["Tokyo", "kitti/04"]
    with pytest.raises(ConfigError, match=r"^report\.noise_study\.datasets='some': give `all` or a list"):
        check_config(_cfg("report.noise_study.datasets=some"))
