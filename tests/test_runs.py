"""Runs you can trust: one folder per run, settings checked before work, plain errors, records.

Most tests start ``python -m pipeline`` as a user would (a subprocess, real exit codes and
signals); the bad-value list runs in-process to stay quick.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pandas as pd
import pytest
import yaml
from conftest import release
from hydra import compose, initialize_config_dir
from outcomes import assert_the_ga_did_its_job

from mcan.errors import ConfigError
from pipeline.config.schema import register
from pipeline.run import CONF_DIR, run

ROOT = Path(__file__).resolve().parents[1]
TINY = ["data.n_drives=1", "data.length_km=0.6", "data.plot_map=false", "logs=off", "progress=false", "tracking=off",
        "model.trackers.single.size=48", "model.trackers.multi.size=32", "report.figures=false"]
PIPELINE = [sys.executable, "-m", "pipeline"]


def cfg_of(*overrides: str):  # type: ignore[no-untyped-def]
    register()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


def pipeline(*args: str, cwd: Path = ROOT, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*PIPELINE, *args], cwd=cwd, capture_output=True, text=True, timeout=timeout, check=False)


def status_of(run_dir: Path) -> dict:  # type: ignore[type-arg]
    return json.loads((run_dir / "status.json").read_text())


BAD_VALUES = [
    ("network.sheet.gamma=-1", "network.sheet.gamma=-1.0"),
    ("network.sheet.iterations=0", "network.sheet.iterations=0"),
    ("model.trackers.multi.scales=[4,1]", "model.trackers.multi.scales=[4.0, 1.0]"),
    ("model.trackers.multi.size=4", "model.trackers.multi.size=4"),
    ("model.ring_neurons=10", "model.ring_neurons=10"),
    ("logs.level=verbose", "logs.level='verbose'"),
    ("logs.compression=lz99", "logs.compression='lz99'"),
    ("logs.snapshot_every=0", "logs.snapshot_every=0"),
    ("report.segment_length_m=-5", "report.segment_length_m=-5.0"),
    ("objective=foo", "objective=foo"),
    ("data.n_drives=0", "data.n_drives=0"),
    ("city.source=/no/such/map.osm.pbf", "city.source=/no/such/map.osm.pbf"),
    ("network.file=/no/such/params.yaml", "network.file=/no/such/params.yaml"),
]


@pytest.mark.parametrize(("override", "named"), BAD_VALUES)
def test_every_bad_value_fails_before_generate_writes_a_drive(tmp_path: Path, override: str, named: str) -> None:
    overrides = [o for o in TINY if not o.startswith("logs=")] if override.startswith("logs.") else TINY
    with pytest.raises(ConfigError) as info:
        run(cfg_of(*overrides, override), tmp_path / "run")
    assert named in str(info.value)
    assert not (tmp_path / "run").exists()


def test_the_objective_must_name_a_model_that_runs(tmp_path: Path) -> None:
    single = [o for o in TINY if not o.startswith("model.trackers.multi")]
    with pytest.raises(ConfigError, match=r"objective=multi: no such model.*\['single'\]"):
        run(cfg_of(*single, "model=singlescale", "objective=multi"), tmp_path / "a")
    res = run(cfg_of(*single, "model=singlescale"), tmp_path / "b")
    assert res["score"]["objective_model"] == "single" and 0 < res["objective"] < 1


def test_a_user_error_is_two_plain_lines_exit_2_and_on_record(tmp_path: Path) -> None:
    run_dir = tmp_path / "bad"
    out = pipeline(*TINY, "network.sheet.gamma=-1", f"hydra.run.dir={run_dir}")
    assert out.returncode == 2, out.stderr
    assert "Traceback" not in out.stderr + out.stdout
    lines = out.stderr.strip().splitlines()
    assert len(lines) <= 2 and lines[0].startswith("error: network.sheet.gamma=-1.0")
    st = status_of(run_dir)
    assert st["status"] == "failed" and st["error"]["type"] == "ConfigError"
    assert "network.sheet.gamma=-1" in st["overrides"] and st["command"].startswith("python -m pipeline")
    assert st["git"]["commit"] is None or len(st["git"]["commit"]) == 40
    assert st["versions"]["numpy"] and st["started"] and st["ended"]
    assert (run_dir / "run.log").read_text().strip().splitlines()[-1].endswith(
        f"failed: ConfigError: {st['error']['message']}")
    assert not (run_dir / "data").exists()
    # with MLflow tracking on, its record is completed first: the error lines end the terminal and run.log
    tracked = tmp_path / "tracked"
    out = pipeline(*[o for o in TINY if o != "tracking=off"], f"tracking.uri=sqlite:///{tmp_path / 'mlflow.db'}",
                   "network.sheet.gamma=-1", f"hydra.run.dir={tracked}")
    assert out.returncode == 2 and "tracking:" not in out.stdout + out.stderr, (out.stdout, out.stderr)
    assert len(out.stderr.strip().splitlines()) == 2
    log_lines = (tracked / "run.log").read_text().strip().splitlines()
    assert log_lines[-1].endswith("failed: ConfigError: " + status_of(tracked)["error"]["message"])
    assert any("tracking: MLflow run" in ln for ln in log_lines[:-1])
    # Hydra's own config errors (a typo in a key) are user errors too: exit 2, no traceback
    typo = pipeline("network.sheet.gama=1", f"hydra.run.dir={tmp_path / 'typo'}")
    assert typo.returncode == 2 and "Traceback" not in typo.stderr
    # HYDRA_FULL_ERROR=1 brings the traceback back
    full = subprocess.run([*PIPELINE, *TINY, "network.sheet.gamma=-1", f"hydra.run.dir={tmp_path / 'full'}"],
                          cwd=ROOT, capture_output=True, text=True, timeout=600, check=False,
                          env={**os.environ, "HYDRA_FULL_ERROR": "1"})
    assert full.returncode != 0 and "Traceback" in full.stderr


@pytest.mark.slow  # about 75 s (two whole runs at once)
def test_two_runs_started_together_get_two_folders(tmp_path: Path) -> None:
    """Both ask for the same folder name (as two runs in the same second do); each gets its own."""
    base = tmp_path / "runs" / "same"
    procs = [subprocess.Popen([*PIPELINE, *TINY, f"seed={seed}", f"hydra.run.dir=${{unique_dir:{base}}}"],
                              cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for seed in (1, 2)]
    outs = [p.communicate(timeout=600) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1][-2000:] for o in outs]
    folders = [next(line.split(": ", 1)[1] for line in o[0].splitlines() if line.startswith("run folder: "))
               for o in outs]
    assert sorted(Path(f).name for f in folders) == ["same", "same_1"]
    seeds = {yaml.safe_load((Path(f) / "config.yaml").read_text())["seed"] for f in folders}
    assert seeds == {1, 2}
    metrics = [pd.read_csv(Path(f) / "metrics.csv") for f in folders]
    assert not metrics[0].paper_ate_per_m.equals(metrics[1].paper_ate_per_m)
    assert all(status_of(Path(f))["status"] == "ok" for f in folders)


@pytest.mark.parametrize(("sig", "code"), [pytest.param(signal.SIGINT, 130, marks=pytest.mark.slow),  # as SIGTERM
                                         (signal.SIGTERM, 143)])
def test_a_signal_during_track_is_on_record(tmp_path: Path, sig: signal.Signals, code: int) -> None:
    run_dir = tmp_path / "run"
    proc = subprocess.Popen([*PIPELINE, "data.n_drives=2", "data.length_km=4", "progress=false", "tracking=off",
                             "data.plot_map=false", f"hydra.run.dir={run_dir}"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    log = run_dir / "run.log"
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and proc.poll() is None:
        if log.is_file() and "stage track" in log.read_text():
            break
        time.sleep(0.2)
    time.sleep(1.0)
    assert proc.poll() is None, "the run ended before it could be interrupted"
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == code, err[-2000:]
    assert "Traceback" not in err
    st = status_of(run_dir)
    assert st["status"] == "interrupted" and st["ended"]
    assert log.read_text().strip().splitlines()[-1].split(" - ", 1)[1].startswith("interrupted: ")
    assert not (run_dir / "metrics.csv").exists()


@pytest.mark.slow  # about 65 s; a failing trial is in the fast set (test_commands)
def test_a_grid_sweep_with_a_failing_job_goes_on_and_records_it(tmp_path: Path) -> None:
    sweep = tmp_path / "sweep"
    tiny = [o for o in TINY if not o.startswith("model.trackers.single")]
    out = pipeline("--multirun", "experiment=grid_sweep", *tiny, "network.sheet.gamma=0.5,-1,0.75",
                   "network.sheet.excitation_radius=2", f"hydra.sweep.dir={sweep}")
    assert out.returncode == 0, out.stderr[-3000:]
    assert "Traceback" not in out.stderr
    summary = pd.read_csv(sweep / "summary.csv")
    assert len(summary) == 3 and {"status", "error", "objective"} <= set(summary.columns)
    by_gamma = summary.set_index(summary["network.sheet.gamma"].astype(float))
    assert by_gamma.loc[-1.0, "status"] == "failed" and "gamma=-1.0" in by_gamma.loc[-1.0, "error"]
    assert (by_gamma.loc[[0.5, 0.75], "status"] == "ok").all()
    assert summary.objective.iloc[0] < summary.objective.iloc[1]  # best first, and the best beats the other
    assert status_of(sweep / str(by_gamma.loc[-1.0, "job"]))["status"] == "failed"
    # every job failing is the one case that exits non-zero; the summary is still written
    allbad = pipeline("--multirun", "experiment=grid_sweep", *tiny, "network.sheet.gamma=-1,-2",
                      "network.sheet.excitation_radius=2", f"hydra.sweep.dir={tmp_path / 'allbad'}")
    assert allbad.returncode == 1
    assert (pd.read_csv(tmp_path / "allbad" / "summary.csv").status == "failed").all()


@pytest.mark.slow  # make test: tests/test_commands.py continues a study and checks what it draws
def test_an_optuna_study_persists_and_resumes(tmp_path: Path) -> None:
    import optuna

    storage = f"sqlite:///{tmp_path / 'optuna.db'}"
    tiny = [o for o in TINY if not o.startswith("model.trackers.single")]
    sheet = yaml.safe_load((ROOT / "conf" / "network" / "tuned.yaml").read_text())["sheet"]
    fixed = [f"network.sheet.{k}={sheet[k]}" for k in ("gamma", "phi", "excitation_radius")]  # the preset's params
    for n in (1, 2):
        out = pipeline("--multirun", "experiment=optuna_sweep", *tiny, "hydra.sweeper.n_trials=2",
                       "hydra.sweeper.n_jobs=2", "hydra.sweeper.study_name=resume_test",
                       *fixed, "report.segment_length_m=interval(100, 500)",
                       f"hydra.sweeper.storage={storage}", f"hydra.sweep.dir={tmp_path / f'sweep{n}'}")
        assert out.returncode == 0, out.stderr[-3000:]
        study = optuna.load_study(study_name="resume_test", storage=storage)
        assert len(study.trials) == 2 * n
        summary = pd.read_csv(tmp_path / f"sweep{n}" / "summary.csv")
        states = [t.state for t in study.trials[-2:]]  # this sweep's trials, in job order
        ok = summary.sort_values("job").status.eq("ok").tolist()
        assert states == [optuna.trial.TrialState.COMPLETE if k else optuna.trial.TrialState.FAIL for k in ok]


def test_the_default_optuna_storage_is_a_database_under_outputs() -> None:
    register()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose(config_name="config", overrides=["experiment=optuna_sweep"], return_hydra_config=True)
    assert cfg.hydra.sweeper.storage == f"sqlite:///{ROOT / 'outputs' / 'sweeps' / 'optuna.db'}"


def test_a_moved_run_folder_can_be_rescored(tmp_path: Path) -> None:
    first = tmp_path / "first"
    run(cfg_of(*TINY), first)
    moved = tmp_path / "elsewhere" / "moved"
    moved.parent.mkdir()
    shutil.move(str(first), moved)
    index = pd.read_csv(moved / "estimates" / "index.csv")
    assert not any(str(v).startswith("/") for col in index.columns if index[col].dtype == object
                   for v in index[col].dropna())
    run(cfg_of(*TINY, "stages=[score]", f"input={moved}"), tmp_path / "rescored")
    assert (tmp_path / "rescored" / "metrics.csv").read_bytes() == (moved / "metrics.csv").read_bytes()


def test_an_interrupted_tune_resumes_to_the_same_result(tmp_path: Path) -> None:
    """``resume=<run folder>`` continues the GA from its checkpoint and ends where an
    uninterrupted run ends (same tuned_network.yaml)."""
    tune = ["experiment=tune", "ga=small", "ga.population=4", "ga.generations=4", "ga.steps=60",
            "stages=[generate,tune]", *TINY]
    whole = tmp_path / "whole"
    out = pipeline(*tune, f"hydra.run.dir={whole}")
    assert out.returncode == 0, out.stderr[-3000:]
    assert_the_ga_did_its_job(whole)  # a real result before the resumed one is compared with it

    cut = tmp_path / "cut"
    proc = subprocess.Popen([*PIPELINE, *tune, f"hydra.run.dir={cut}"], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    checkpoint = cut / "tune" / "ga_checkpoint.json"
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and proc.poll() is None and not checkpoint.is_file():
        time.sleep(0.05)
    assert proc.poll() is None, "the tuning ended before it could be interrupted"
    proc.send_signal(signal.SIGINT)
    proc.communicate(timeout=120)
    assert proc.returncode == 130
    assert status_of(cut)["status"] == "interrupted"
    assert not (cut / "tune" / "tuned_network.yaml").exists()

    again = pipeline(f"resume={cut}")
    assert again.returncode == 0, again.stderr[-3000:]
    assert "resum" in (cut / "run.log").read_text().lower()
    st = status_of(cut)
    assert st["status"] == "ok" and st["attempts"][0]["status"] == "interrupted"
    def params(run_dir: Path) -> list[str]:  # the parameters, without the header (it names the run folder)
        text = (run_dir / "tune" / "tuned_network.yaml").read_text()
        return [line for line in text.splitlines() if not line.startswith("#")]

    assert_the_ga_did_its_job(cut)
    assert params(cut) == params(whole)
    bad = pipeline(f"resume={tmp_path / 'nowhere'}")
    assert bad.returncode == 2 and "not a run folder" in bad.stderr


@pytest.mark.slow  # about 40 s; resuming itself stays in the fast set (the interrupted tune)
def test_resume_refuses_a_run_that_is_running_or_finished(tmp_path: Path) -> None:
    import psutil

    done = tmp_path / "done"
    out = pipeline(*TINY, "stages=[generate]", f"hydra.run.dir={done}")
    assert out.returncode == 0, out.stderr[-3000:]
    assert status_of(done)["status"] == "ok"
    again = pipeline(f"resume={done}")
    assert again.returncode == 2 and f"resume={done}: that run finished ok" in again.stderr, again.stderr
    record = status_of(done)
    # a live process on this host (this test's own) still running it: two writers are refused
    live = {**record, "status": "running", "pid": os.getpid(), "pid_started": psutil.Process().create_time()}
    (done / "status.json").write_text(json.dumps(live))
    busy = pipeline(f"resume={done}")
    assert busy.returncode == 2 and f"that run is still running (pid {os.getpid()} on" in busy.stderr, busy.stderr
    assert len(busy.stderr.strip().splitlines()) == 1 and "Traceback" not in busy.stderr
    elsewhere = {**live, "host": "another-host"}
    (done / "status.json").write_text(json.dumps(elsewhere))
    far = pipeline(f"resume={done}")
    assert far.returncode == 2 and "running on host another-host" in far.stderr, far.stderr
    # a record whose process is gone (killed) resumes
    (done / "status.json").write_text(json.dumps({**live, "pid_started": 1.0}))
    ok = pipeline(f"resume={done}")
    assert ok.returncode == 0, ok.stderr[-3000:]
    st = status_of(done)
    assert st["status"] == "ok" and st["attempts"][-1]["status"] == "running"


def test_a_binary_file_as_kitti_poses_is_one_line_naming_the_file(tmp_path: Path) -> None:
    root = tmp_path / "kitti"
    (root / "poses").mkdir(parents=True)
    (root / "poses" / "00.txt").write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00\xff\xfe" * 10)
    out = pipeline(*TINY, "data=kitti", f"data.kitti_root={root}", "data.kitti_sequences=[0]",
                   f"hydra.run.dir={tmp_path / 'run'}")
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr[-3000:]
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 2 and str(root / "poses" / "00.txt") in lines[0] and "not a text file" in lines[0], lines
    assert status_of(tmp_path / "run")["status"] == "failed"


@pytest.mark.parametrize(("args", "line"), [
    (["+netwrk.sheet.gamma=1"], "error: netwrk: no such key; did you mean network?"),  # found by the schema
    (["network.sheet.gama=1"], "error: network.sheet.gama=1: no such key; did you mean network.sheet.gamma?"),
    (["model.trackers.multi.sise=3"], "error: model.trackers.multi.sise=3: no such key; did you mean "
                                      "model.trackers.multi.size?"),
    (["--multirun", "network.sheet.gama=1,2"], "error: network.sheet.gama=1,2: no such key; did you mean "
                                               "network.sheet.gamma?"),
    (["city=atlantis"], "error: city=atlantis: no such option in the 'city' group; choose from berlin, brisbane, "
                        "helsinki, local, newyork, tokyo"),
    (["network.sheet.gamma=abc"], "error: network.sheet.gamma=abc: Value 'abc' of type 'str' could not be "
                                  "converted to Float"),
])
def test_a_bad_override_is_one_line_naming_the_nearest_valid_key(args: list[str], line: str, tmp_path: Path) -> None:
    out = pipeline(*args, f"hydra.run.dir={tmp_path / 'r'}", f"hydra.sweep.dir={tmp_path / 's'}")
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 2 and lines[0] == line and "Traceback" not in out.stderr, out.stderr
    if args[0].startswith("+"):  # composed, then refused by the schema: a run folder that says so
        assert len(lines) == 2 and status_of(tmp_path / "r")["status"] == "failed"
    else:  # refused while composing: no job started (a given sweep folder holds only Hydra's multirun.yaml)
        assert len(lines) == 1 and not (tmp_path / "r").exists() and not list(tmp_path.rglob("status.json"))


@contextlib.contextmanager
def _tmpfs(where: Path, *options: str) -> Iterator[Path]:
    """A small tmpfs mounted at ``where`` (root only; the test skips where mounting is refused)."""
    where.mkdir(parents=True)
    mount = subprocess.run(["mount", "-t", "tmpfs", "-o", ",".join(options), "tmpfs", str(where)],
                           capture_output=True, text=True, check=False)
    if mount.returncode != 0:
        pytest.skip(f"needs a tmpfs mount (root): {mount.stderr.strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", str(where)], check=False)


def test_a_full_disk_is_one_line_exit_2_and_the_record_says_failed(tmp_path: Path) -> None:
    with _tmpfs(tmp_path / "small", "size=2M") as disk:
        run_dir = disk / "run"
        res = pipeline("data.n_drives=3", "data.length_km=10", "progress=false", "tracking=off", "data.plot_map=false",
                       f"hydra.run.dir={run_dir}")
        assert res.returncode == 2, res.stderr[-3000:]
        lines = res.stderr.strip().splitlines()  # the two lines only: not the libraries' own messages of each write
        assert len(lines) == 2, res.stderr[-3000:]
        assert lines[0].startswith(f"error: cannot write {run_dir}") and "No space left on device" in lines[0]
        assert lines[1] == f"run folder: {run_dir} (status.json: failed)"
        assert "Traceback" not in res.stderr
        st = status_of(run_dir)  # rewritten in the room the old record had
        assert st["status"] == "failed" and st["ended"] and "No space left" in st["error"]["message"]


def test_a_read_only_output_folder_is_one_line_exit_2(tmp_path: Path) -> None:
    with _tmpfs(tmp_path / "ro", "ro", "size=1M") as ro:
        for args in (["tracking=off", f"hydra.run.dir={ro / 'run'}"],
                     ["--multirun", "tracking=off", "seed=0,1", f"hydra.sweep.dir={ro / 'sweep'}"]):
            res = pipeline(*args)
            assert res.returncode == 2, res.stderr[-3000:]
            (line,) = res.stderr.strip().splitlines()
            assert line.startswith(f"error: cannot write {ro}/") and "Read-only file system" in line, line


def _ctrl_c_once_a_job_is_done(args: list[str], sweep: Path) -> tuple[int, str]:
    """Start a sweep, press Ctrl-C (SIGINT to its process group) once one job has finished ok
    while another runs; returns the exit code and stderr."""
    proc = subprocess.Popen([*PIPELINE, "--multirun", *args, f"hydra.sweep.dir={sweep}"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 400
        while time.monotonic() < deadline and proc.poll() is None:
            states = [json.loads(p.read_text()).get("status") for p in sweep.glob("*/status.json")]
            if "ok" in states and "running" in states:
                break
            time.sleep(0.1)
        assert proc.poll() is None, "the sweep ended before it could be interrupted"
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        release(proc)
    return proc.returncode, err


@pytest.mark.slow  # the moment of the Ctrl-C races the jobs: once in 6 runs it failed (cause not found)
def test_ctrl_c_of_a_grid_sweep_writes_the_summary_of_every_job(tmp_path: Path) -> None:
    sweep = tmp_path / "sweep"
    code, err = _ctrl_c_once_a_job_is_done([*TINY, "data.length_km=6", "seed=0,1,2"], sweep)
    assert code == 130, err[-3000:]
    summary = pd.read_csv(sweep / "summary.csv").sort_values("job")
    assert "ok" in summary.status.tolist() and "interrupted" in summary.status.tolist(), summary.to_string()
    for row in summary.itertuples():  # the summary says what each job's own record says
        assert row.status == status_of(sweep / str(row.job))["status"]


@pytest.mark.slow  # the moment of the Ctrl-C races the jobs: once in 6 runs it failed (cause not found)
def test_ctrl_c_of_an_optuna_sweep_settles_every_trial_from_its_job(tmp_path: Path) -> None:
    import optuna

    storage = f"sqlite:///{tmp_path / 'optuna.db'}"
    tiny = [o for o in TINY if not o.startswith("model.trackers.single")]
    sweep = tmp_path / "sweep"
    code, _ = _ctrl_c_once_a_job_is_done(["experiment=optuna_sweep", *tiny, "hydra.sweeper.n_trials=4",
                                          "hydra.sweeper.n_jobs=2", "hydra.sweeper.study_name=ctrl_c",
                                          "data.length_km=interval(0.6, 8)", f"hydra.sweeper.storage={storage}"],
                                         sweep)
    assert code == 130
    study = optuna.load_study(study_name="ctrl_c", storage=storage)
    summary = pd.read_csv(sweep / "summary.csv")
    assert "ok" in summary.status.tolist()
    by_job = dict(zip(summary.job, summary.status, strict=True))
    assert not [t for t in study.trials if t.state == optuna.trial.TrialState.RUNNING]  # none left running
    for t in study.trials:  # trial k ran as job k: Optuna and the summary agree
        if t.number not in by_job:  # asked for, but stopped before its job started
            assert t.state == optuna.trial.TrialState.FAIL, (t.number, t.state)
            continue
        ok = by_job[t.number] == "ok"
        assert (t.state == optuna.trial.TrialState.COMPLETE) == ok, (t.number, t.state, by_job)
        if ok:
            assert t.value == pytest.approx(status_of(sweep / str(t.number))["objective"])
