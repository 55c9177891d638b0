"""Every command the README shows, run as a user types it and checked for what it is for.

Each test starts the Make target (or ``python -m pipeline experiment=...``) in a subprocess on
small data and asserts its outcome: a score below the bound the README states, a tuner whose
fitness improved and whose result tracks, a sweep whose best trial beats its worst and whose
continuation draws new parameters, a table inside the stated spread, an image that is not
blank. The long ones are marked slow (``make test-all``).
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from outcomes import assert_the_ga_did_its_job, mean_ate

from mcan.tracker import Tracker, TrackerConfig
from pipeline.config.networks import load_network_yaml

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
QUIET = ["tracking=off", "progress=false", "report.figures=false"]
#: A short simulated drive set on the embedded Helsinki network.
SMALL = ["data.n_drives=1", "data.length_km=2", "data.plot_map=false", *QUIET]

#: Bounds the README states for each command (paper ATE/m, multiscale / single-scale).
RUN_BOUND = {"multi": 0.0005, "single": 0.005}
TUNE_SMALL_BOUND = 0.01
REPRODUCE_MULTI_BOUND = 0.00025


def make(target: str, *args: str, timeout: float = 900) -> subprocess.CompletedProcess[str]:
    """``make <target> ARGS='<args>'`` in the checkout, as the README shows it."""
    env = {**os.environ, "PYTHON": sys.executable}
    return subprocess.run(["make", "-s", target, f"ARGS={' '.join(args)}"], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout, check=False, env=env)


def pipeline(*args: str, timeout: float = 900) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "pipeline", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, check=False)


def ok(out: subprocess.CompletedProcess[str]) -> None:
    assert out.returncode == 0, (out.stdout[-2000:], out.stderr[-4000:])


def test_make_help_lists_every_target() -> None:
    out = make("help")
    ok(out)
    makefile = (ROOT / "Makefile").read_text()
    phony = re.search(r"^\.PHONY:(.*)$", makefile, re.M)
    assert phony is not None
    for target in phony.group(1).split():
        assert re.search(rf"make {re.escape(target)}\s+\S", out.stdout), f"make help does not list {target}"


def test_make_run_tracks_below_the_stated_bound(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    ok(make("run", *SMALL, f"hydra.run.dir={run_dir}"))
    ate = mean_ate(run_dir)
    assert ate["multi"] < RUN_BOUND["multi"] and ate["single"] < RUN_BOUND["single"], ate
    assert json.loads((run_dir / "status.json").read_text())["status"] == "ok"
    for model in ("multi", "single"):
        logs = list((run_dir / "logs" / model).glob("*/run.*"))
        assert {p.suffix for p in logs} == {".mcap", ".rrd"} and all(p.stat().st_size > 0 for p in logs)


def test_make_tune_improves_fitness_and_its_result_tracks(tmp_path: Path) -> None:
    """``make tune ARGS='ga=small'`` on the paper's architecture and the shipped base set."""
    run_dir = tmp_path / "tune"
    ok(make("tune", "ga=small", "ga.steps=100", "logs=off", *SMALL, f"hydra.run.dir={run_dir}"))
    assert_the_ga_did_its_job(run_dir)
    sheet, ring = load_network_yaml(run_dir / "tune" / "tuned_network.yaml")
    Tracker(TrackerConfig.multiscale(sheet=sheet, ring=ring))  # the result is a network the tracker accepts
    assert mean_ate(run_dir)["multi"] < TUNE_SMALL_BOUND


def test_a_tune_whose_generation_collapses_stops_with_one_line_and_no_tuned_file(tmp_path: Path) -> None:
    run_dir = tmp_path / "tune"
    genes = "[{name: gamma, kind: float, low: 0.0, high: 0.01, sigma: 0.001}]"
    out = pipeline("experiment=tune", "ga=small", "ga.steps=40", f"ga.ring_genes={genes}", *SMALL,
                   f"hydra.run.dir={run_dir}")
    assert out.returncode == 2, out.stderr[-3000:]  # (make itself exits 2 on any failure: run the pipeline)
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert lines[0].startswith("error: tune ring: every genome of generation 1 collapsed") and len(lines) == 2, lines
    assert "gamma in [0, 0.01]" in lines[0] and "Traceback" not in out.stderr
    assert not (run_dir / "tune" / "tuned_network.yaml").exists()
    assert json.loads((run_dir / "status.json").read_text())["status"] == "failed"


def _study_trials(storage: str, name: str) -> list:  # type: ignore[type-arg]
    import optuna

    return optuna.load_study(study_name=name, storage=storage).trials


def test_make_sweep_finds_a_better_trial_and_a_continued_study_draws_new_parameters(tmp_path: Path) -> None:
    import optuna

    storage = f"sqlite:///{tmp_path / 'optuna.db'}"
    sweep = ["hydra.sweeper.n_trials=4", "hydra.sweeper.study_name=cmd_test", f"hydra.sweeper.storage={storage}",
             "data.n_drives=1", "data.length_km=1", *QUIET]
    ok(make("sweep", *sweep, f"hydra.sweep.dir={tmp_path / 's1'}"))
    summary = pd.read_csv(tmp_path / "s1" / "summary.csv")
    done = summary[summary.status == "ok"]
    assert len(done) >= 2 and done.objective.min() < done.objective.max(), summary.to_string()
    first = _study_trials(storage, "cmd_test")
    assert len(first) == 4
    for t in first:  # every trial told: complete, or failed with its error on record
        assert t.state == optuna.trial.TrialState.COMPLETE or (t.state == optuna.trial.TrialState.FAIL
                                                               and t.user_attrs["error"]), t

    # a trial left RUNNING by a sweep process that is gone (kill -9) ...
    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True,
                          check=True)
    study = optuna.load_study(study_name="cmd_test", storage=storage)
    stale = study.ask()
    for key, value in {"sweep_pid": int(gone.stdout), "sweep_host": os.uname().nodename,
                       "sweep_started": 0.0}.items():
        stale.set_user_attr(key, value)

    again_2 = [a if a != "hydra.sweeper.n_trials=4" else "hydra.sweeper.n_trials=2" for a in sweep]
    ok(make("sweep", *again_2, f"hydra.sweep.dir={tmp_path / 's2'}"))
    trials = _study_trials(storage, "cmd_test")
    assert len(trials) == 7
    # ... is marked failed, with why, when the study is opened again
    assert trials[stale.number].state == optuna.trial.TrialState.FAIL
    assert "ended before the trial was told" in trials[stale.number].user_attrs["error"]
    seen = {tuple(sorted(t.params.items())) for t in first}
    again = [tuple(sorted(t.params.items())) for t in trials[5:]]
    assert len(again) == 2 and not seen & set(again), "the continued study re-drew earlier parameters"


def test_a_failed_trial_carries_its_error_and_an_all_failed_sweep_says_so_in_one_line(tmp_path: Path) -> None:
    import optuna

    storage = f"sqlite:///{tmp_path / 'optuna.db'}"
    out = pipeline("--multirun", "experiment=optuna_sweep", "hydra.sweeper.n_trials=2", "hydra.sweeper.study_name=e",
                   f"hydra.sweeper.storage={storage}", "network.sheet.excitation_radius=60", "data.n_drives=1",
                   "data.length_km=1", *QUIET, f"hydra.sweep.dir={tmp_path / 's'}")
    assert out.returncode == 1 and "Traceback" not in out.stderr, out.stderr[-3000:]
    assert "no trial of study e completed" in out.stdout + out.stderr
    trials = _study_trials(storage, "e")
    assert [t.state for t in trials] == [optuna.trial.TrialState.FAIL] * 2
    assert all("excitation_radius=60" in t.user_attrs["error"] for t in trials), [t.user_attrs for t in trials]
    summary = pd.read_csv(tmp_path / "s" / "summary.csv")
    assert len(summary) == 2 and (summary.status == "failed").all()


@pytest.mark.slow  # make test runs the grid sweep in tests/test_runs.py
def test_make_sweep_grid_ends_with_a_best_job_better_than_its_worst(tmp_path: Path) -> None:
    ok(make("sweep-grid", "data.n_drives=1", "data.length_km=1", *QUIET, f"hydra.sweep.dir={tmp_path / 'g'}"))
    summary = pd.read_csv(tmp_path / "g" / "summary.csv")
    assert len(summary) == 6 and (summary.status == "ok").all(), summary.to_string()
    assert summary.objective.iloc[0] < summary.objective.iloc[-1]  # best first


@pytest.mark.slow  # the tuner and tracker are covered by test_make_tune_improves_fitness_and_its_result_tracks
def test_the_smoke_preset_tunes_and_tracks(tmp_path: Path) -> None:
    run_dir = tmp_path / "smoke"
    ok(pipeline("experiment=smoke", *QUIET, f"hydra.run.dir={run_dir}"))
    hist = pd.read_csv(run_dir / "tune" / "ga_history.csv")
    for target, h in hist.groupby("target"):
        best = h.sort_values("generation").best.to_numpy(dtype=float)
        assert (h.n_collapsed < h.n_evaluated).all() and np.isfinite(best).all(), target
        assert best[-1] >= best[0], (target, best)
    assert mean_ate(run_dir)["multi"] < TUNE_SMALL_BOUND


def test_make_clean_removes_what_it_says_and_keeps_the_outputs_folder(tmp_path: Path) -> None:
    shutil.copy(ROOT / "Makefile", tmp_path / "Makefile")
    for d in (".venv/bin", ".pytest_cache", "outputs/runs/x", "pkg/__pycache__"):
        (tmp_path / d).mkdir(parents=True)
    (tmp_path / "outputs" / ".gitkeep").write_text("")
    (tmp_path / "keep.py").write_text("")
    out = subprocess.run(["make", "-s", "clean"], cwd=tmp_path, capture_output=True, text=True, check=False)
    ok(out)
    assert not any((tmp_path / d).exists() for d in (".venv", ".pytest_cache", "outputs/runs", "pkg/__pycache__"))
    assert (tmp_path / "outputs" / ".gitkeep").is_file() and (tmp_path / "keep.py").is_file()


# --------------------------------------------------------------------------------------------
# Table I and the studies: need the reference data beside the checkout
# --------------------------------------------------------------------------------------------
needs_data = pytest.mark.skipif(not (SHARED / "csn-paper").is_dir() or not (SHARED / "kitti" / "poses").is_dir(),
                                reason=f"the reference data is not found at {SHARED} (csn-paper, kitti/poses)")


def table1(run_dir: Path) -> pd.DataFrame:
    return pd.read_csv(run_dir / "table1.csv").set_index(["dataset", "model"])


@needs_data
def test_make_reproduce_is_below_the_stated_bound_on_every_row(tmp_path: Path) -> None:
    run_dir = tmp_path / "reproduce"
    ok(make("reproduce", "logs=off", "report.speed_ranges=[]", *QUIET, f"hydra.run.dir={run_dir}"))
    t1 = table1(run_dir)
    multi = t1.xs("multi", level="model")
    assert {"Berlin", "Tokyo", "kitti"} <= set(multi.index)
    assert (multi.ate_per_m_mean <= REPRODUCE_MULTI_BOUND).all(), multi.to_string()
    assert (t1.ate_per_m_mean < t1.paper_mean).all(), t1.to_string()


@needs_data
@pytest.mark.slow
def test_reproduce_reference_lands_inside_the_papers_spread(tmp_path: Path) -> None:
    run_dir = tmp_path / "reference"
    ok(pipeline("experiment=reproduce_reference", "logs=off", *QUIET, f"hydra.run.dir={run_dir}"))
    t1 = table1(run_dir)
    for (dataset, model), row in t1.iterrows():
        if dataset == "kitti":  # the authors' own results on the same sequences (no spread given)
            assert row.ate_per_m_mean == pytest.approx(row.paper_mean, rel=0.1), (dataset, model)
        else:
            assert abs(row.ate_per_m_mean - row.paper_mean) <= row.paper_std, (dataset, model, row.to_dict())


@needs_data
@pytest.mark.slow
def test_reproduce_raw_gives_the_readme_figures(tmp_path: Path) -> None:
    """README: without gain compensation multiscale 0.027 / 0.032 / 0.021, single 0.0099 / 0.013 / 0.020."""
    run_dir = tmp_path / "raw"
    ok(pipeline("experiment=reproduce_raw", "logs=off", "report.speed_ranges=[]", *QUIET, f"hydra.run.dir={run_dir}"))
    t1 = table1(run_dir).ate_per_m_mean
    stated = {("Berlin", "multi"): 0.027, ("Tokyo", "multi"): 0.032, ("kitti", "multi"): 0.021,
              ("Berlin", "single"): 0.0099, ("Tokyo", "single"): 0.013, ("kitti", "single"): 0.020}
    for key, value in stated.items():
        assert t1[key] == pytest.approx(value, abs=0.0015), key


@needs_data
def test_odometry_noise_writes_its_ratios(tmp_path: Path) -> None:
    run_dir = tmp_path / "noise"
    levels = ["report.noise_study.speed_scale=[0.02]", "report.noise_study.speed_white=[0.02]",
              "report.noise_study.heading_bias=[1.0e-4]", "report.noise_study.heading_white=[1.0e-3]",
              "report.noise_study.repeats=1"]
    ok(pipeline("experiment=odometry_noise", "data.paper_paths={Berlin: 2}", "data.kitti_sequences=[4]",
                "data.paper_max_steps=300", *levels, *QUIET, f"hydra.run.dir={run_dir}"))
    summary = pd.read_csv(run_dir / "noise_study_summary.csv")
    noisy = summary[summary.kind != "clean"]
    assert set(noisy.kind) == {"speed_scale", "speed_white", "heading_bias", "heading_white"}
    ratios = noisy[noisy.model == "multi"].ratio_to_dead_reckoning
    assert len(ratios) and ratios.map(math.isfinite).all() and (ratios > 0).all()
    assert "dead reckoning" in (run_dir / "noise_study.md").read_text()


# --------------------------------------------------------------------------------------------
# the slow targets
# --------------------------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("base", ["tuned", "default", "authors"])
def test_make_tune_small_on_every_network_preset(base: str, tmp_path: Path) -> None:
    run_dir = tmp_path / base
    ok(make("tune", "ga=small", f"network={base}", "logs=off", *SMALL, f"hydra.run.dir={run_dir}"))
    assert_the_ga_did_its_job(run_dir)
    assert mean_ate(run_dir)["multi"] < TUNE_SMALL_BOUND


@pytest.mark.slow
def test_screenshots_writes_a_picture_that_is_not_blank(tmp_path: Path) -> None:
    from PIL import Image

    from pipeline.logs.screenshots import BROWSERS

    if not any(shutil.which(b) for b in BROWSERS):
        pytest.skip("no Chromium: install it with `apt-get install -y chromium` to render the recording")
    out = subprocess.run([sys.executable, "-m", "pipeline.logs.screenshots", "--out", str(tmp_path)], cwd=ROOT,
                         capture_output=True, text=True, timeout=600, check=False)
    ok(out)
    img = np.asarray(Image.open(tmp_path / "rerun_layout.png").convert("L"), dtype=float)
    assert img.shape[0] > 500 and img.shape[1] > 800
    assert img.std() > 20 and len(np.unique(img)) > 50  # panels, plots and text, not one colour


@pytest.mark.slow
def test_make_lint_is_clean() -> None:
    ok(make("lint", timeout=900))


@pytest.mark.slow
def test_make_bench_writes_every_figure_it_reports() -> None:
    """``make bench`` (about 15 min on 2 cores) ends with ``outputs/bench/bench.json`` holding each
    figure the README quotes, every one a finite, positive number."""
    ok(make("bench", timeout=3600))
    bench = json.loads((ROOT / "outputs" / "bench" / "bench.json").read_text())
    for key in ("multiscale_steps_per_s", "singlescale_steps_per_s", "n400_over_n100", "peak_rss_mb",
                "ga_generation_s", "ga_paper_settings_total_s", "logging_overhead_full", "logging_overhead_light",
                "track_parallel_speedup", "ray_overhead_per_task_ms"):
        assert isinstance(bench.get(key), int | float) and math.isfinite(bench[key]) and bench[key] > 0, key
    assert bench["multiscale_steps_per_s"] > 1000  # the compiled tracker, not a fallback
