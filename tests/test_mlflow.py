"""MLflow tracking: runs, failures, interrupts and sweeps on a real SQLite store and a real server.

Every test runs the pipeline as a user does (``python -m pipeline ...``) into a store in
``tmp_path`` and reads the record back: with MLflow's client from the SQLite file, or through a
``mlflow server`` started on 127.0.0.1 and its REST API (stopped by its process group id).
"""

from __future__ import annotations

import base64
import contextlib
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from datetime import datetime
from pathlib import Path
from typing import Any

import pytest
from conftest import release
from hydra import compose, initialize_config_dir

from mcan.errors import ConfigError
from pipeline.config.schema import register, to_object
from pipeline.records.mlflow_store import RECORD, check_tracking, flat_params, resolve_uri, store_lock
from pipeline.records.status import process_alive, this_process
from pipeline.run import CONF_DIR

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "data.n_drives=1", "data.length_km=0.6", "data.plot_map=false", "logs=off", "progress=false",
    "model.trackers.single.size=48", "model.trackers.multi.size=32", "compute.n_jobs=1",
    "network=default",  # hand-set parameters: what is recorded matters here, not how well it tracks
]
MULTI = "helsinki/multi/paper_ate_per_m_mean"


def pipeline(*args: str, check: bool = True, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run([sys.executable, "-m", "pipeline", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, check=False)
    if check and proc.returncode != 0:
        raise AssertionError(f"pipeline {args} exited {proc.returncode}:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    return proc


def store(path: Path) -> str:
    return f"sqlite:///{path}"


def client(uri: str) -> Any:
    from mlflow.tracking import MlflowClient

    with store_lock(uri):  # a run may be creating the database right now
        return MlflowClient(tracking_uri=uri)


def runs_of(uri: str, experiment: str = "mcan", query: str = "") -> list[Any]:
    c = client(uri)
    exp = c.get_experiment_by_name(experiment)
    assert exp is not None, f"no experiment {experiment!r} in {uri}"
    return list(c.search_runs([exp.experiment_id], query, max_results=100))


def finished(uri: str, n: int = 1, experiment: str = "mcan") -> list[Any]:
    """The ``n`` runs of the store once none is RUNNING (the end of a run may leave the record to complete)."""
    deadline = time.monotonic() + 120
    while True:
        try:
            runs = runs_of(uri, experiment)
        except AssertionError:  # the experiment is not there yet
            runs = []
        if len(runs) >= n and all(r.info.status != "RUNNING" for r in runs):
            return runs
        assert time.monotonic() < deadline, f"{len(runs)} runs, still running after 120 s: {runs}"
        time.sleep(0.3)


def artifacts(uri: str, run_id: str, path: str | None = None) -> set[str]:
    out: set[str] = set()
    for f in client(uri).list_artifacts(run_id, path):
        out |= artifacts(uri, run_id, f.path) if f.is_dir else {f.path}
    return out


def cfg_of(*overrides: str) -> Any:
    register()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


@pytest.fixture(scope="module")
def local_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, Path]:
    """One small run recorded in a fresh SQLite store (its tables made by MLflow's migrations)."""
    tmp = tmp_path_factory.mktemp("local")
    uri = store(tmp / "mlflow.db")
    pipeline(*TINY, "logs=light", f"tracking.uri={uri}", f"hydra.run.dir={tmp / 'run'}")
    finished(uri)
    return uri, tmp / "run"


# --- the record of one run -------------------------------------------------------------------


def test_params_are_the_resolved_config_in_dot_keys() -> None:
    cfg = cfg_of("seed=7", "network.sheet.gamma=0.3")
    params = flat_params(to_object(cfg))
    assert params["seed"] == "7" and params["network.sheet.gamma"] == "0.3"
    assert params["model.trackers.multi.scales"] == "[0.25, 1.0, 4.0, 16.0]"
    assert params["input"] == "null" and params["tracking.enabled"] == "true"
    assert params["data.kitti_root"].endswith("/shared/data/kitti") and "${" not in params["data.kitti_root"]
    assert params["ga.ring_genes.0.name"] == cfg.ga.ring_genes[0].name
    assert not any(k.startswith("hydra") for k in params)
    assert resolve_uri("sqlite:///outputs/mlflow.db", Path("/x")) == "sqlite:////x/outputs/mlflow.db"
    assert resolve_uri("sqlite:////abs/m.db") == "sqlite:////abs/m.db"


def test_a_run_is_an_mlflow_run_with_config_metrics_tags_and_files(local_run: tuple[str, Path]) -> None:
    uri, run_dir = local_run
    (run,) = runs_of(uri)
    record = json.loads((run_dir / RECORD).read_text())
    assert record["run_id"] == run.info.run_id and run.info.status == "FINISHED" == record["status"]
    status = json.loads((run_dir / "status.json").read_text())
    assert run.data.tags["status"] == "ok" and run.data.tags["experiment"] == "default"
    assert run.data.tags["seed"] == "0" and run.data.tags["git_commit"] == (status["git"]["commit"] or "unknown")
    assert run.data.tags["run_dir"] == str(run_dir.resolve())
    assert run.data.params["data.n_drives"] == "1" and run.data.params["model.trackers.multi.size"] == "32"
    metrics = json.loads((run_dir / "metrics.json").read_text())
    row = next(r for r in metrics["summary"] if r["model"] == "multi")
    assert run.data.metrics[MULTI] == pytest.approx(row["paper_ate_per_m_mean"])
    for key in ("paper_ate_per_m_std", "ate_mean", "max_error_mean", "n_failed"):
        assert run.data.metrics[f"helsinki/multi/{key}"] == pytest.approx(row[key])
        assert f"helsinki/single/{key}" in run.data.metrics
    assert run.data.metrics["objective"] == pytest.approx(metrics["objective"]["paper_ate_per_m_mean"])
    timings = json.loads((run_dir / "timings.json").read_text())
    assert run.data.metrics["time/track_s"] == pytest.approx(timings["stages"]["track"])
    files = artifacts(uri, run.info.run_id)
    assert {"report.md", "metrics.csv", "metrics.json", "config.yaml", "status.json", "params/network.yaml",
            "logs.txt"} <= files
    assert any(f.startswith("figures/") and f.endswith(".png") for f in files)
    assert not any(f.endswith((".mcap", ".rrd")) for f in files)  # only their paths without tracking.log_files
    logs = client(uri).download_artifacts(run.info.run_id, "logs.txt", str(run_dir.parent))
    listed = Path(logs).read_text().split()
    assert listed and all(Path(p).is_file() and p.startswith(str(run_dir.resolve())) for p in listed)
    assert {Path(p).suffix for p in listed} == {".mcap", ".rrd"}


def test_the_store_is_searchable_and_its_schema_current(local_run: tuple[str, Path]) -> None:
    uri, _ = local_run
    hits = runs_of(uri, query="metrics.objective < 1 and params.seed = '0' and tags.status = 'ok'")
    assert len(hits) == 1
    assert not runs_of(uri, query="params.seed = '1'")
    db = uri.removeprefix("sqlite:///")
    up = subprocess.run([sys.executable, "-m", "mlflow", "db", "upgrade", uri], capture_output=True, text=True,
                        timeout=300, check=False)
    assert up.returncode == 0, up.stderr[-2000:]
    import sqlite3

    with sqlite3.connect(db) as con:
        (version,) = con.execute("select version_num from alembic_version").fetchone()
    from alembic.script import ScriptDirectory
    from mlflow.store.db.utils import _get_alembic_config

    assert version == ScriptDirectory.from_config(_get_alembic_config(uri)).get_current_head()


def _epoch_s(iso: str) -> float:
    return datetime.fromisoformat(iso).timestamp()


def test_the_mlflow_run_starts_and_ends_when_the_run_did(local_run: tuple[str, Path]) -> None:
    uri, run_dir = local_run
    (run,) = runs_of(uri)
    status = json.loads((run_dir / "status.json").read_text())
    assert run.info.start_time / 1000 == pytest.approx(_epoch_s(status["started"]), abs=1.0)
    assert run.info.end_time / 1000 == pytest.approx(_epoch_s(status["ended"]), abs=1.0)
    assert (run.info.end_time - run.info.start_time) / 1000 == pytest.approx(status["duration_s"], abs=1.0)


def test_the_report_shows_its_figures_in_the_ui(local_run: tuple[str, Path], tmp_path: Path) -> None:
    """MLflow's UI shows report.md's relative images as links: report.html embeds the same figures."""
    uri, run_dir = local_run
    (run,) = runs_of(uri)
    files = artifacts(uri, run.info.run_id)
    links = re.findall(r"!\[[^\]]*\]\(([^)\s]+)\)", (run_dir / "report.md").read_text())
    assert links and set(links) <= files  # the markdown's links resolve in the artifact store
    assert "report.html" in files
    page = Path(client(uri).download_artifacts(run.info.run_id, "report.html", str(tmp_path))).read_text()
    sources = re.findall(r'<img src="([^"]*)"', page)
    assert len(sources) == len(links) and all(s.startswith("data:image/png;base64,") for s in sources)
    stored = [Path(client(uri).download_artifacts(run.info.run_id, f, str(tmp_path))).read_bytes() for f in links]
    assert [base64.b64decode(s.split(",", 1)[1]) for s in sources] == stored
    assert "<table>" in page and "paper ATE/m" in page


def test_the_experiment_opens_on_its_runs_table(local_run: tuple[str, Path]) -> None:
    uri, run_dir = local_run
    exp = client(uri).get_experiment_by_name("mcan")
    assert exp.tags["mlflow.experimentKind"] == "custom_model_development"
    record = json.loads((run_dir / RECORD).read_text())
    assert record["link"].endswith(f"/#/experiments/{exp.experiment_id}/runs/{record['run_id']}"
                                   "?workflowType=machine_learning")


# --- failures, interrupts, kills --------------------------------------------------------------


def test_a_failed_run_is_failed_with_its_error(tmp_path: Path) -> None:
    uri = store(tmp_path / "mlflow.db")
    proc = pipeline(*TINY, "data.n_drives=0", f"tracking.uri={uri}", f"hydra.run.dir={tmp_path / 'run'}",
                    check=False)
    assert proc.returncode == 2 and "data.n_drives=0" in proc.stderr
    (run,) = finished(uri)
    assert run.info.status == "FAILED" and run.data.tags["status"] == "failed"
    assert "ConfigError" in run.data.tags["error"] and "data.n_drives=0" in run.data.tags["error"]
    assert "error.txt" in artifacts(uri, run.info.run_id)


def _start_pipeline(tmp_path: Path, *args: str, output: int | None = subprocess.DEVNULL,
                    session: bool = False) -> subprocess.Popen[str]:
    """Start a run into ``tmp_path/run``; return once its MLflow run is open.

    ``output``: where its stdout goes (``PIPE``: with its stderr); ``session``: in a process group of its own.
    """
    proc = subprocess.Popen([sys.executable, "-m", "pipeline", *args], cwd=ROOT, text=True, stdout=output,
                            stderr=subprocess.STDOUT if output == subprocess.PIPE else subprocess.PIPE,
                            start_new_session=session)
    deadline = time.monotonic() + 120
    while "run_id" not in (_read(tmp_path / "run" / RECORD) or {}):  # the MLflow run is open
        assert proc.poll() is None and time.monotonic() < deadline, "the run ended before it was tracked"
        time.sleep(0.2)
    return proc


def _read(path: Path) -> Any:
    with contextlib.suppress(OSError, ValueError):
        return json.loads(path.read_text())
    return None


def _kill_recorder(record: dict[str, Any]) -> None:
    """SIGKILL the recording process a run folder's ``tracking.json`` names (if it still is that process)."""
    me = this_process()
    proc = {"host": me["host"], "pid": record["recorder_pid"], "pid_started": record["recorder_pid_started"]}
    if process_alive(proc):
        os.kill(int(record["recorder_pid"]), signal.SIGKILL)
    deadline = time.monotonic() + 30
    while process_alive(proc) and time.monotonic() < deadline:  # not our child: init reaps it
        time.sleep(0.1)
    assert not process_alive(proc)


def _wait_status(uri: str, want: str) -> Any:
    deadline = time.monotonic() + 120
    while True:
        (run,) = runs_of(uri)
        if run.info.status == want or time.monotonic() > deadline:
            return run
        time.sleep(0.5)


#: A run that lasts far longer than the tests wait (a 200-generation GA), stopped as soon as it is tracked.
SLOW_RUN = [*TINY, "stages=[generate,tune]", "ga.generations=200"]


def test_an_interrupted_run_is_killed_with_its_reason(tmp_path: Path) -> None:
    uri = store(tmp_path / "mlflow.db")
    proc = _start_pipeline(tmp_path, *SLOW_RUN, f"tracking.uri={uri}", f"hydra.run.dir={tmp_path / 'run'}")
    try:
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:  # it did not stop: no run left behind for the tests after this one
            proc.kill()
        release(proc)
    assert proc.returncode == 130, err[-2000:]
    run = _wait_status(uri, "KILLED")
    assert run.info.status == "KILLED" and run.data.tags["status"] == "interrupted"
    assert "interrupted" in run.data.tags["error"].lower()


def test_a_killed_process_leaves_a_killed_run(tmp_path: Path) -> None:
    uri = store(tmp_path / "mlflow.db")
    proc = _start_pipeline(tmp_path, *SLOW_RUN, f"tracking.uri={uri}", f"hydra.run.dir={tmp_path / 'run'}")
    proc.kill()  # SIGKILL: no handler runs, the pipe to the recording process closes
    proc.communicate(timeout=60)
    run = _wait_status(uri, "KILLED")
    assert run.info.status == "KILLED" and "without reporting" in run.data.tags["error"]


@pytest.mark.slow  # about 65 s; test_a_killed_process_leaves_a_killed_run covers the killed state
def test_a_run_whose_processes_are_both_gone_is_killed_by_the_next_run(tmp_path: Path) -> None:
    uri = store(tmp_path / "mlflow.db")
    proc = _start_pipeline(tmp_path, *SLOW_RUN, f"tracking.uri={uri}", f"hydra.run.dir={tmp_path / 'run'}",
                           session=True)
    record = json.loads((tmp_path / "run" / RECORD).read_text())
    _kill_recorder(record)  # its recorder (in a session of its own) first, so that nothing sees the run end ...
    os.killpg(proc.pid, signal.SIGKILL)  # ... then the run's whole process group: nothing is left to close the run
    proc.communicate(timeout=60)
    (dead,) = runs_of(uri)
    assert dead.info.status == "RUNNING"
    c = client(uri)
    me, exp_id = this_process(), dead.info.experiment_id
    gone = {"pid": dead.data.tags["pid"], "pid_started": dead.data.tags["pid_started"],
            "recorder_pid": record["recorder_pid"], "recorder_pid_started": str(record["recorder_pid_started"])}
    elsewhere = c.create_run(exp_id, run_name="elsewhere", tags={**gone, "host": "elsewhere.invalid"}).info.run_id
    alive = c.create_run(exp_id, run_name="alive", tags={**gone, "host": me["host"], "pid": str(me["pid"]),
                                                         "pid_started": str(me["pid_started"])}).info.run_id
    pipeline(*TINY, "stages=[generate]", f"tracking.uri={uri}", f"hydra.run.dir={tmp_path / 'next'}")
    deadline = time.monotonic() + 120
    while (run := c.get_run(dead.info.run_id)).info.status == "RUNNING" and time.monotonic() < deadline:
        time.sleep(0.5)  # the next run's recorder closes it, maybe after that run has ended
    assert run.info.status == "KILLED" and run.data.tags["status"] == "interrupted"
    assert "are gone from" in run.data.tags["error"] and "killed" in run.data.tags["error"]
    status = json.loads((tmp_path / "run" / "status.json").read_text())
    assert run.info.end_time >= run.info.start_time == pytest.approx(_epoch_s(status["started"]) * 1000, abs=1000)
    assert run.info.end_time <= (tmp_path / "run" / "run.log").stat().st_mtime * 1000 + 1
    assert json.loads((tmp_path / "run" / RECORD).read_text())["status"] == "KILLED"
    # another host's run, and a run one of whose processes still runs (this one), are left alone
    assert c.get_run(elsewhere).info.status == "RUNNING" and c.get_run(alive).info.status == "RUNNING"


# --- sweeps -----------------------------------------------------------------------------------


@pytest.mark.slow  # about 75 s (a sweep); a run's MLflow record is in the fast set
def test_a_sweep_is_a_parent_run_with_one_child_per_job(tmp_path: Path) -> None:
    uri = store(tmp_path / "mlflow.db")
    sweep = tmp_path / "sweep"
    pipeline("--multirun", *TINY, "seed=0,1", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2",
             f"tracking.uri={uri}", f"hydra.sweep.dir={sweep}")
    runs = finished(uri, 3)
    (parent,) = [r for r in runs if r.data.tags["kind"] == "sweep"]
    children = [r for r in runs if r.data.tags["kind"] == "job"]
    assert parent.info.status == "FINISHED" and json.loads((sweep / RECORD).read_text())["run_id"] == parent.info.run_id
    assert len(children) == 2 and {c.data.tags["mlflow.parentRunId"] for c in children} == {parent.info.run_id}
    assert sorted(c.data.params["seed"] for c in children) == ["0", "1"]
    assert all(c.info.status == "FINISHED" and MULTI in c.data.metrics for c in children)
    assert parent.data.metrics["n_jobs"] == 2 and parent.data.metrics["n_failed"] == 0
    assert parent.data.metrics["best_objective"] == pytest.approx(min(c.data.metrics["objective"] for c in children))
    assert "summary.csv" in artifacts(uri, parent.info.run_id)


# --- settings ---------------------------------------------------------------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.parametrize(("override", "message"), [
    ("tracking.uri=postgresql://db/mlflow", "tracking.uri=postgresql://db/mlflow: unsupported scheme 'postgresql'"),
    ("tracking.uri=outputs/mlflow.db", "tracking.uri=outputs/mlflow.db: unsupported scheme '(none)'"),
    ("tracking.uri=sqlite://", "tracking.uri=sqlite://: names no database file"),
    (f"tracking.uri=sqlite:///{ROOT}/README.md/mlflow.db",
     f"tracking.uri=sqlite:///{ROOT}/README.md/mlflow.db: cannot create {ROOT}/README.md/mlflow.db"),
    ("tracking.experiment=' '", "tracking.experiment is empty"),
    ("tracking.timeout_s=0", "tracking.timeout_s=0"),
    ("tracking.wait_s=-1", "tracking.wait_s=-1"),
])
def test_bad_tracking_settings_are_named(override: str, message: str) -> None:
    with pytest.raises(ConfigError, match="^" + message.replace("(", r"\(").replace(")", r"\)")):
        check_tracking(to_object(cfg_of(override)))
    check_tracking(to_object(cfg_of(override, "tracking=off")))  # off: nothing to check


def test_a_server_that_does_not_answer_fails_before_any_stage(tmp_path: Path) -> None:
    uri = f"http://127.0.0.1:{_free_port()}"
    proc = pipeline(*TINY, f"tracking.uri={uri}", f"hydra.run.dir={tmp_path / 'run'}", check=False)
    assert proc.returncode == 2 and f"tracking.uri={uri}: no MLflow server answers" in proc.stderr
    assert not (tmp_path / "run" / "data").exists() and not (tmp_path / "run" / RECORD).exists()


def test_a_store_that_fails_leaves_the_run_alone_and_says_so(tmp_path: Path) -> None:
    db = tmp_path / "mlflow.db"
    db.write_text("not a database\n")
    proc = pipeline(*TINY, "stages=[generate]", "tracking.wait_s=60", f"tracking.uri={store(db)}",
                    f"hydra.run.dir={tmp_path / 'run'}")
    assert proc.returncode == 0 and json.loads((tmp_path / "run" / "status.json").read_text())["status"] == "ok"
    assert f"the run was not recorded in {store(db)}: DatabaseError" in (tmp_path / "run" / "run.log").read_text()
    record = json.loads((tmp_path / "run" / RECORD).read_text())
    assert record["status"] == "NOT RECORDED" and "DatabaseError" in record["error"]


def test_tracking_off_records_nothing(tmp_path: Path) -> None:
    pipeline(*TINY, "stages=[generate]", "tracking=off", f"tracking.uri={store(tmp_path / 'mlflow.db')}",
             f"hydra.run.dir={tmp_path / 'run'}")
    assert not (tmp_path / "mlflow.db").exists() and not (tmp_path / "run" / RECORD).exists()


# --- a real MLflow server -----------------------------------------------------------------------


@pytest.fixture(scope="module")
def server(local_run: tuple[str, Path], tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, Path]]:
    """``mlflow server`` on 127.0.0.1 over a copy of the local run's store, and its own artifacts folder."""
    import shutil

    tmp = tmp_path_factory.mktemp("server")
    db = tmp / "served.db"
    shutil.copy(local_run[0].removeprefix("sqlite:///"), db)
    with serve(db, tmp) as (url, _):
        yield url, tmp / "served"


@contextlib.contextmanager
def serve(db: Path, tmp_path: Path) -> Iterator[tuple[str, subprocess.Popen[Any]]]:
    """``mlflow server`` on 127.0.0.1 over the store ``db``, artifacts in ``tmp_path/served``; stopped at the end."""
    port = _free_port()
    mlflow_cli = Path(sys.executable).with_name("mlflow")
    with (tmp_path / "server.log").open("w") as err:
        proc = subprocess.Popen(
            [str(mlflow_cli), "server", "--host", "127.0.0.1", "--port", str(port), "--backend-store-uri",
             store(db), "--artifacts-destination", str(tmp_path / "served"), "--workers", "1"],
            stdout=subprocess.DEVNULL, stderr=err, start_new_session=True,
            env={**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false", "MLFLOW_DISABLE_TELEMETRY": "true"})
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 180
        while True:
            assert proc.poll() is None, (tmp_path / "server.log").read_text()[-3000:]
            try:
                with urllib.request.urlopen(url + "/health", timeout=2) as r:
                    if r.status == 200:
                        break
            except OSError:
                pass
            assert time.monotonic() < deadline, "the MLflow server did not answer within 180 s"
            time.sleep(0.5)
        yield url, proc
    finally:
        stop(proc)


def stop(proc: subprocess.Popen[Any]) -> None:
    """Stop a server started in its own session: its process group (the server and its workers)."""
    with contextlib.suppress(ProcessLookupError):  # already gone (it failed to start)
        os.killpg(proc.pid, signal.SIGTERM)
    try:
        proc.wait(timeout=60)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
    release(proc)


def rest(url: str, path: str, body: dict[str, Any] | None = None) -> Any:
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url + path, data=data, headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=30) as r:
        return json.loads(r.read()) if "json" in r.headers.get("Content-Type", "") else r.read()


def test_a_server_finds_the_runs_through_its_rest_api(server: tuple[str, Path], local_run: tuple[str, Path],
                                                      tmp_path: Path) -> None:
    url, artifacts = server
    # a new experiment, made by the server: its artifacts go through the server into its own folder
    pipeline(*TINY, "logs=light", "tracking.log_files=true", "seed=3", "tracking.experiment=served",
             f"tracking.uri={url}", f"hydra.run.dir={tmp_path / 'run'}")
    exps = {e["name"]: e["experiment_id"]
            for e in rest(url, "/api/2.0/mlflow/experiments/search", {"max_results": 100})["experiments"]}
    deadline = time.monotonic() + 120
    while True:  # the end of the run may have left the record to complete in the background
        found = rest(url, "/api/2.0/mlflow/runs/search", {"experiment_ids": [exps["mcan"], exps["served"]],
                                                         "filter": "tags.status = 'ok'", "max_results": 10})["runs"]
        if (len(found) == 2 and all(r["info"]["status"] == "FINISHED" for r in found)) or time.monotonic() > deadline:
            break
        time.sleep(0.3)
    by_seed = {next(p["value"] for p in r["data"]["params"] if p["key"] == "seed"): r for r in found}
    assert set(by_seed) == {"0", "3"}  # the run logged offline into the file and the one logged through the server
    served = by_seed["3"]
    assert served["info"]["status"] == "FINISHED"
    assert any(m["key"] == MULTI for m in served["data"]["metrics"])
    listing = rest(url, f"/api/2.0/mlflow/artifacts/list?run_id={served['info']['run_id']}")
    names = {f["path"] for f in listing["files"]}
    assert {"report.md", "metrics.csv", "logs", "logs.txt"} <= names  # the run logs themselves with log_files
    assert any(p.name.endswith(".mcap") for p in artifacts.rglob("*"))  # uploaded through the server
    offline = by_seed["0"]["info"]["run_id"]
    report = rest(url, f"/get-artifact?path=report.md&run_uuid={offline}")
    assert report == (local_run[1] / "report.md").read_bytes()


def test_a_run_log_still_written_while_it_is_uploaded_spoils_no_upload(server: tuple[str, Path],
                                                                        tmp_path: Path) -> None:
    """The pipeline writes its last lines to run.log while the record closes; a file sent as it grows
    carries more bytes than its Content-Length, which spoils the connection's next request."""
    import threading

    from pipeline.records.mlflow_store import _Recording

    url, _ = server
    run = tmp_path / "run"
    (run / ".hydra").mkdir(parents=True)
    (run / "config.yaml").write_text("seed: 0\n")
    (run / ".hydra" / "overrides.yaml").write_text("- seed=0\n")
    log = run / "run.log"
    log.write_text("a line of the run's log\n" * 200_000)  # 4.8 MB: sent over many writes
    rec = _Recording({"kind": "run", "uri": url, "experiment": "growing", "artifact_root": None, "dir": str(run),
                      "log_files": False, "run_name": "growing", "parent_run_id": None, "tags": {}, "params": {}})
    writing = threading.Event()
    stop = threading.Event()

    def append() -> None:
        with log.open("a") as f:
            for i in range(100_000):  # at most 10 MB, then it stops by itself
                f.write(f"a later line {i:06d} {'.' * 80}\n")
                f.flush()
                writing.set()
                if stop.wait(0.0002):
                    return

    writer = threading.Thread(target=append)
    writer.start()
    try:
        assert writing.wait(10)
        rec.close({"status": "ok"})  # raised HTTPError 400 "Invalid HTTP request received" on hydra/overrides.yaml
    finally:
        stop.set()
        writer.join()
    listing = rest(url, f"/api/2.0/mlflow/artifacts/list?run_id={rec.run_id}")
    assert {"config.yaml", "run.log", "hydra", "logs.txt"} <= {f["path"] for f in listing["files"]}
    sent = rest(url, f"/get-artifact?path=run.log&run_uuid={rec.run_id}")
    assert isinstance(sent, bytes) and len(sent) >= 4_800_000 and log.read_bytes().startswith(sent)  # as it was then
    assert rest(url, f"/get-artifact?path=hydra/overrides.yaml&run_uuid={rec.run_id}") == b"- seed=0\n"
    info = rest(url, f"/api/2.0/mlflow/runs/get?run_id={rec.run_id}")["run"]["info"]
    assert info["status"] == "FINISHED"


@pytest.mark.slow  # a second server start (about a minute here)
def test_a_server_that_goes_away_leaves_a_record_said_to_be_incomplete(tmp_path: Path) -> None:
    with serve(tmp_path / "served.db", tmp_path) as (url, srv):
        proc = _start_pipeline(tmp_path, *TINY, "stages=[generate,tune]", "ga.generations=3", f"tracking.uri={url}",
                               f"hydra.run.dir={tmp_path / 'run'}", output=subprocess.PIPE)
        stop(srv)  # the server goes away while the run computes
        assert proc.poll() is None, "the run ended before the server was stopped"
    out, _ = proc.communicate(timeout=600)
    record = json.loads((tmp_path / "run" / RECORD).read_text())
    if "recorder_pid" in record:
        _kill_recorder(record)  # it would retry for minutes
    assert proc.returncode == 0, out[-3000:]
    said = " ".join(out.split())  # the console wraps long lines
    assert "the MLflow record of this run is incomplete" in said and "(FINISHED)" not in said, out[-3000:]
    (line,) = [x for x in (tmp_path / "run" / "run.log").read_text().splitlines() if "pipeline.tracking" in x]
    assert line.endswith(f"tracking: the MLflow record of this run is incomplete: the server {url} does not answer "
                         f"([Errno 111] Connection refused); everything is in the run folder {tmp_path / 'run'} "
                         "(details: tracking.log there)")


def _planted_stale_run(uri: str) -> str:
    """A RUNNING run in the store whose two processes (a Python that has ended) are gone from this host."""
    import psutil

    done = subprocess.Popen([sys.executable, "-c", "import sys; sys.stdin.read()"], stdin=subprocess.PIPE)
    started = str(psutil.Process(done.pid).create_time())
    done.communicate(b"")
    gone = {"pid": str(done.pid), "pid_started": started}
    c = client(uri)
    exp = c.get_experiment_by_name("mcan")
    tags = {**gone, "recorder_pid": gone["pid"], "recorder_pid_started": started, "host": this_process()["host"],
            "status": "running"}
    return str(c.create_run(exp.experiment_id, run_name="planted", tags=tags).info.run_id)


@contextlib.contextmanager
def make_ui(db: Path, tmp_path: Path) -> Iterator[tuple[str, subprocess.Popen[str]]]:
    """``make ui`` on the store ``db`` on a free port: its base URL and process (its first line unread)."""
    port = _free_port()
    with (tmp_path / "ui.log").open("w") as err:
        proc = subprocess.Popen([sys.executable, "-m", "pipeline.records.mlflow_store", "ui", "--port", str(port),
                                 f"tracking.uri={store(db)}"], cwd=ROOT, stdout=subprocess.PIPE, stderr=err,
                                text=True, start_new_session=True)
    try:
        yield f"http://127.0.0.1:{port}", proc
    finally:
        stop(proc)


def _answers(url: str, proc: subprocess.Popen[str], log: Path) -> None:
    deadline = time.monotonic() + 180
    while True:
        assert proc.poll() is None, log.read_text()[-3000:]
        try:
            rest(url, "/health")
            return
        except OSError:
            assert time.monotonic() < deadline, "the UI did not answer within 180 s"
            time.sleep(0.5)


@pytest.mark.slow  # a second server start; the REST test above covers the server on a local store
def test_make_ui_serves_the_configured_store(local_run: tuple[str, Path], tmp_path: Path) -> None:
    import shutil

    db = tmp_path / "ui.db"
    shutil.copy(local_run[0].removeprefix("sqlite:///"), db)
    planted = _planted_stale_run(store(db))
    with make_ui(db, tmp_path) as (url, proc):
        assert proc.stdout is not None
        assert f"{url}/#/experiments/1/runs?workflowType=machine_learning (Ctrl-C" in proc.stdout.readline()
        assert proc.stdout.readline() == "closed as KILLED, their processes gone from this host: planted\n"
        _answers(url, proc, tmp_path / "ui.log")
        found = rest(url, "/api/2.0/mlflow/runs/search", {"experiment_ids": ["1"]})
        offline = json.loads((local_run[1] / RECORD).read_text())["run_id"]
        assert any(r["info"]["run_id"] == offline and r["info"]["status"] == "FINISHED" for r in found["runs"])
        assert any(r["info"]["run_id"] == planted and r["info"]["status"] == "KILLED" for r in found["runs"])
        assert b"<html" in rest(url, "/")


@pytest.mark.slow  # a server start and a browser
def test_the_ui_opens_on_the_runs_table_and_shows_the_report_figures(local_run: tuple[str, Path],
                                                                     tmp_path: Path) -> None:
    """In headless Chromium with a fresh profile (the UI's own default, its GenAI view)."""
    import shutil

    sync_api = pytest.importorskip("playwright.sync_api")
    browser = next(filter(None, map(shutil.which, ("chromium", "chromium-headless-shell", "google-chrome"))), None)
    if browser is None:
        pytest.skip("no Chromium")
    db = tmp_path / "ui.db"
    shutil.copy(local_run[0].removeprefix("sqlite:///"), db)
    record = json.loads((local_run[1] / RECORD).read_text())
    n_figures = (local_run[1] / "report.md").read_text().count("![")
    with make_ui(db, tmp_path) as (url, proc), sync_api.sync_playwright() as pw:
        assert proc.stdout is not None
        printed = proc.stdout.readline().split(": ", 1)[1].split(" (Ctrl-C")[0]
        _answers(url, proc, tmp_path / "ui.log")
        chrome = pw.chromium.launch(executable_path=browser, headless=True)
        try:
            page = chrome.new_context().new_page()
            page.goto(printed)
            page.get_by_role("columnheader", name="Run Name").first.wait_for(timeout=120_000)  # the runs table
            page.get_by_role("link", name=local_run[1].name, exact=True).wait_for(timeout=60_000)  # with the run
            assert "/#/experiments/1/runs?" in page.url and "workflowType=machine_learning" in page.url
            page.goto(f"{url}/#/experiments/1/runs/{record['run_id']}/artifacts/report.html?workflowType=machine_learning")
            figures = page.frame_locator("iframe").locator("img")  # the report has a frame of its own
            figures.first.wait_for(timeout=120_000)
            deadline = time.monotonic() + 60
            while True:  # drawn from their data: URIs
                widths = figures.evaluate_all("els => els.map(e => e.complete ? e.naturalWidth : 0)")
                if (len(widths) == n_figures and all(widths)) or time.monotonic() > deadline:
                    break
                time.sleep(0.5)
            page.screenshot(path=str(tmp_path / "report.png"))
            assert len(widths) == n_figures > 0 and all(widths), f"{widths}; see {tmp_path / 'report.png'}"
        finally:
            chrome.close()
