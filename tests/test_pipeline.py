"""The Hydra pipeline: configs compose, stages run at tiny size, sweeps summarise, errors are named."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from omegaconf import DictConfig
from omegaconf.errors import ValidationError

from pipeline.config.schema import register
from pipeline.run import CONF_DIR, run

ROOT = Path(__file__).resolve().parents[1]
CONF = Path(CONF_DIR)
TINY = [
    "tracking=off", "data.n_drives=1", "data.length_km=0.6", "data.plot_map=false", "logs=off", "progress=false",
    "model.trackers.single.size=48", "model.trackers.multi.size=32",
]


def cfg_of(*overrides: str, hydra: bool = False) -> DictConfig:
    register()
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides), return_hydra_config=hydra)


@pytest.mark.parametrize(
    ("group", "option"),
    [(p.parent.name, p.stem) for p in sorted(CONF.glob("*/*.yaml"))
     if p.parent.name not in ("experiment", "city", "cluster")]
    + [("city", p.stem) for p in sorted((CONF / "city").glob("*.yaml")) if p.stem != "local"],
)
def test_every_group_option_composes(group: str, option: str) -> None:
    cfg = cfg_of(f"{group}={option}")
    assert group in cfg


@pytest.mark.parametrize("experiment", sorted(p.stem for p in (CONF / "experiment").glob("*.yaml")))
def test_every_experiment_preset_composes(experiment: str) -> None:
    cfg = cfg_of(f"experiment={experiment}", hydra=True)
    assert cfg.experiment_name == experiment
    text = (CONF / "experiment" / f"{experiment}.yaml").read_text().splitlines()
    assert text[0] == "# @package _global_"
    assert any("python -m pipeline" in line or "make " in line for line in text[:6])
    if "sweep" in experiment:
        assert cfg.hydra.sweeper.params


def test_local_city_needs_a_source() -> None:
    cfg = cfg_of("city=local", "city.source=/data/map.osm.pbf")
    assert cfg.city.source == "/data/map.osm.pbf"


def test_typo_and_wrong_type_fail_at_compose_time() -> None:
    with pytest.raises(ConfigCompositionException) as info:
        cfg_of("network.sheet.gama=0.3")
    assert "Key 'gama' not in 'ParamsConf'" in str(info.value.__cause__)
    with pytest.raises(ConfigCompositionException) as info:
        cfg_of("network.sheet.excitation_radius=abc")
    assert isinstance(info.value.__cause__, ValidationError) and "excitation_radius" in str(info.value.__cause__)
    with pytest.raises(ConfigCompositionException):
        cfg_of("model=nosuchmodel")


def test_typo_in_a_yaml_file_fails_at_compose_time(tmp_path: Path) -> None:
    import shutil

    conf = tmp_path / "conf"
    shutil.copytree(CONF, conf)
    (conf / "network" / "typo.yaml").write_text(
        "sheet: {activation_radius: 4, excitation_radius: 2, gamma: 0.5, phii: 0.002, iterations: 2}\n"
        "ring: {activation_radius: 4, excitation_radius: 3, gamma: 3.0, phi: 0.005, iterations: 2}\n"
    )
    register()
    with (
        initialize_config_dir(config_dir=str(conf), version_base="1.3"),
        pytest.raises(ConfigCompositionException) as info,
    ):
        compose(config_name="config", overrides=["network=typo"])
    assert "phii" in str(info.value.__cause__) or "phii" in str(info.value)


def test_stages_run_tiny_and_write_their_files(tmp_path: Path) -> None:
    cfg = cfg_of(*TINY, "data.sources=[city]")
    res = run(cfg, tmp_path)
    for f in ("config.yaml", "data/index.csv", "params/network.yaml", "estimates/index.csv", "metrics.csv",
              "metrics.json", "report.md", "timings.json"):
        assert (tmp_path / f).is_file(), f
    metrics = pd.read_csv(tmp_path / "metrics.csv")
    assert set(metrics.model) == {"single", "multi"} and (metrics.status == "ok").all()
    assert res["objective"] == pytest.approx(metrics[metrics.model == "multi"].paper_ate_per_m.mean())
    assert list((tmp_path / "figures").glob("trajectories_*.png"))
    # a stage alone on the folder of an earlier run
    later = tmp_path / "later"
    res2 = run(cfg_of(*TINY, "stages=[score]", f"input={tmp_path}"), later)
    pd.testing.assert_frame_equal(pd.read_csv(later / "metrics.csv"), metrics)
    assert res2["objective"] == res["objective"]


def test_same_seed_same_metrics(tmp_path: Path) -> None:
    a = run(cfg_of(*TINY, "report.figures=false"), tmp_path / "a")
    run(cfg_of(*TINY, "report.figures=false"), tmp_path / "b")
    assert (tmp_path / "a" / "metrics.csv").read_bytes() == (tmp_path / "b" / "metrics.csv").read_bytes()
    assert len(a["score"]["metrics"]) == 2
    c = run(cfg_of(*TINY, "report.figures=false", "seed=1"), tmp_path / "c")
    assert not c["score"]["metrics"].paper_ate_per_m.equals(a["score"]["metrics"].paper_ate_per_m)


def test_reproduce_protocol_tiny(tmp_path: Path, paper_root: Path, kitti00: Path) -> None:
    cfg = cfg_of(*TINY, "experiment=reproduce", "logs=off", "data.paper_paths={Berlin: 2, Tokyo: 1, Brisbane: 7}",
                 "data.kitti_sequences=[4, 11]", "report.speed_ranges=[5, 20]", "network=default",
                 "data.max_steps=200")
    res = run(cfg, tmp_path)
    t1 = pd.read_csv(tmp_path / "table1.csv")
    assert list(t1.columns) == ["dataset", "model", "ate_per_m_mean", "ate_per_m_std", "n_paths", "paper_mean",
                                "paper_std"]
    assert set(t1.dataset) == {"Berlin", "Tokyo", "kitti"}
    assert t1.set_index(["dataset", "model"]).loc[("Berlin", "multi"), "n_paths"] == 2
    skipped = pd.read_csv(tmp_path / "data" / "skipped.csv")
    assert {"Brisbane", "NewYork", "kitti"} <= set(skipped.dataset)  # absent files are skipped, not errors
    assert (tmp_path / "table1.md").read_text().count("|") > 20
    assert res["speed_range"] is not None and (tmp_path / "speed_range.csv").is_file()


def test_missing_data_is_named(tmp_path: Path) -> None:
    from mcan.errors import ConfigError

    cfg = cfg_of(*TINY, "data=kitti", "data.kitti_root=/nonexistent/kitti", "data.kitti_sequences=[0]")
    with pytest.raises(ConfigError, match=r"data\.kitti_root=/nonexistent/kitti: folder not found"):
        run(cfg, tmp_path / "k")
    with pytest.raises(ConfigError, match="input="):
        run(cfg_of(*TINY, "stages=[score]"), tmp_path / "empty")
    with pytest.raises(ConfigError, match="unknown or empty"):
        run(cfg_of(*TINY, "stages=[trak]"), tmp_path / "x")
    with pytest.raises(ConfigError, match=r"input=.*folder not found"):
        run(cfg_of(*TINY, "stages=[score]", f"input={tmp_path / 'nope'}"), tmp_path / "y")
    assert not any((tmp_path / d).exists() for d in ("k", "empty", "x", "y"))


@pytest.mark.slow  # make test: tests/test_runs.py and tests/test_commands.py run both sweepers
def test_two_job_multirun_writes_summary(tmp_path: Path) -> None:
    sweep = tmp_path / "sweep"
    tiny = [o for o in TINY if not o.startswith("model.trackers.single")]
    cmd = [sys.executable, "-m", "pipeline", "--multirun", "experiment=grid_sweep", *tiny,
           "network.sheet.gamma=0.4,0.6", "network.sheet.excitation_radius=2",
           f"hydra.sweep.dir={sweep}"]
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600, check=False)
    assert out.returncode == 0, out.stderr[-3000:]
    summary = pd.read_csv(sweep / "summary.csv")
    assert len(summary) == 2 and (summary.status == "ok").all()
    assert summary.objective.is_monotonic_increasing
    assert set(summary["network.sheet.gamma"].astype(str)) == {"0.4", "0.6"}


@pytest.mark.slow  # make test: tests/test_runs.py and tests/test_commands.py run both sweepers
def test_optuna_sweep_records_a_failed_job_and_goes_on(tmp_path: Path) -> None:
    sweep = tmp_path / "optuna"
    tiny = [o for o in TINY if not o.startswith("model.trackers.single")]
    cmd = [sys.executable, "-m", "pipeline", "--multirun", "experiment=optuna_sweep", *tiny,
           "hydra.sweeper.n_trials=4", "network.sheet.excitation_radius=choice(2,60)",  # 60 is out of range
           f"hydra.sweep.dir={sweep}", f"hydra.sweeper.storage=sqlite:///{tmp_path / 'optuna.db'}"]
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600, check=False)
    assert out.returncode == 0, out.stderr[-3000:]
    summary = pd.read_csv(sweep / "summary.csv")
    assert len(summary) == 4
    bad = summary[summary["network.sheet.excitation_radius"] == 60]
    assert (bad.status == "failed").all() and bad.objective.isna().all()
    assert bad.error.str.contains("excitation_radius=60").all()
    good = summary[summary["network.sheet.excitation_radius"] == 2]
    assert (good.status == "ok").all()
    assert (sweep / "optimization_results.yaml").is_file()


@pytest.mark.parametrize("preset", ["slurm", "ray", "submitit_local"])
def test_cluster_presets_compose(preset: str) -> None:
    cfg = cfg_of("experiment=optuna_sweep", f"+cluster={preset}", hydra=True)
    assert preset.split("_")[0] in cfg.hydra.launcher._target_.lower()


def test_a_required_value_left_unset_is_named(tmp_path: Path) -> None:
    from mcan.errors import ConfigError

    with pytest.raises(ConfigError, match=r"city\.source is required"):
        run(cfg_of(*TINY, "city=local"), tmp_path)
    assert not (tmp_path / "data").exists()


def test_shipped_network_files_load_and_default_matches_the_library() -> None:
    from mcan.tracker import DEFAULT_RING, DEFAULT_SHEET
    from pipeline.config.networks import load_network_yaml

    assert load_network_yaml(CONF / "network" / "default.yaml") == (DEFAULT_SHEET, DEFAULT_RING)
    sheet, ring = load_network_yaml(CONF / "network" / "tuned.yaml")
    header = (CONF / "network" / "tuned.yaml").read_text().splitlines()[:3]
    assert any("Command:" in line for line in header)
    assert sheet != DEFAULT_SHEET and ring != DEFAULT_RING


def test_network_file_override(tmp_path: Path) -> None:
    from mcan.params import NetworkParams
    from pipeline.config.networks import load_network_yaml, write_network_yaml

    f = write_network_yaml(tmp_path / "p.yaml", NetworkParams(3, 2, 0.6, 1e-3, 2), NetworkParams(4, 3, 2.0, 5e-3, 2))
    run(cfg_of(*TINY, f"network.file={f}", "stages=[generate,track]"), tmp_path / "r")
    assert load_network_yaml(tmp_path / "r" / "params" / "network.yaml") == load_network_yaml(f)
    from mcan.errors import ConfigError

    with pytest.raises(ConfigError, match=r"network\.file=.*missing\.yaml: file not found"):
        run(cfg_of(*TINY, f"network.file={tmp_path / 'missing.yaml'}"), tmp_path / "s")
    assert not (tmp_path / "s").exists()


def test_reproduce_beats_the_paper_on_every_row(tmp_path: Path, paper_root: Path, kitti00: Path) -> None:
    """The Table I protocol with the shipped tuned parameters, all available data (about 15 s)."""
    res = run(cfg_of("experiment=reproduce", "logs=off", "report.speed_ranges=[]", "report.figures=false",
                     "progress=false"), tmp_path)
    t1 = res["score"]["table1"]
    multi = t1[t1.model == "multi"]
    assert {"Berlin", "Tokyo", "kitti"} <= set(multi.dataset)
    assert (multi.ate_per_m_mean < multi.paper_mean).all(), multi.to_string()
    assert (res["score"]["metrics"].status == "ok").all()


def test_short_drive_totals_are_in_metres() -> None:
    from pipeline.stages.generate import distance_text

    assert [distance_text(x) for x in (12.4, 999.4, 999.6, 12345.0)] == ["12 m", "999 m", "1.0 km", "12.3 km"]
