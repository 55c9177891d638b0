"""Beyond one process: a real Ray cluster on 127.0.0.1 and submitit's local executor.

The module starts one Ray head node (``ray start --head --block``, 2 CPUs, its own port and
temporary folder) as a child process, runs the generate and track stages and the GA on it and a grid sweep
through Hydra's Ray launcher, and stops the cluster by terminating that child. The submitit
sweep runs through ``+cluster=submitit_local``, the local sibling of ``+cluster=slurm``.

In ``make test``: the cluster, the generate and track stages on it and the Ray sweep (about a
minute and a half on two cores). Marked slow (``make test-all``): the GA on Ray and the submitit sweep.
"""

from __future__ import annotations

import contextlib
import ipaddress
import json
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pandas as pd
import psutil
import pytest
import yaml
from conftest import release
from hydra import compose, initialize_config_dir
from outcomes import TINY_BOUND, assert_the_ga_did_its_job, assert_tracked
from test_generate_parallel import GEN, generated, unroutable
from test_logs_mcap import read_mcap

from pipeline.compute import local_ray_cluster, ray_disconnect
from pipeline.config.schema import register
from pipeline.run import CONF_DIR, run

ROOT = Path(__file__).resolve().parents[1]
TINY = ["data.n_drives=2", "data.length_km=0.6", "data.plot_map=false", "logs=off", "progress=false",
        "report.figures=false", "model.trackers.single.size=48", "model.trackers.multi.size=32"]
#: A 2 x 2 grid of tiny jobs (one drive, the multiscale tracker only, one worker per job).
SWEEP = ["--multirun", "experiment=grid_sweep", "tracking=off",
         "data.n_drives=1", "data.length_km=0.6", "data.plot_map=false",
         "model.trackers.multi.size=32", "compute.n_jobs=1", "network.sheet.gamma=0.4,0.6",
         "network.sheet.excitation_radius=1,2"]


def cfg_of(*overrides: str):  # type: ignore[no-untyped-def]
    register()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


@pytest.fixture(scope="module")
def cluster() -> Iterator[str]:
    with local_ray_cluster(num_cpus=2, cwd=ROOT) as address:
        try:
            yield address
        finally:
            ray_disconnect()


def _sweep(tmp: Path, *extra: str) -> tuple[subprocess.CompletedProcess[str], Path]:
    sweep = tmp / "sweep"
    out = subprocess.run([sys.executable, "-m", "pipeline", *SWEEP, *extra, f"hydra.sweep.dir={sweep}"], cwd=ROOT,
                         capture_output=True, text=True, timeout=600, check=False)
    assert out.returncode == 0, out.stderr[-3000:]
    summary = pd.read_csv(sweep / "summary.csv")
    assert len(summary) == 4 and (summary.status == "ok").all(), summary.to_string()
    assert {(str(g), int(e)) for g, e in zip(summary["network.sheet.gamma"], summary["network.sheet.excitation_radius"],
                                             strict=True)} == {("0.4", 1), ("0.4", 2), ("0.6", 1), ("0.6", 2)}
    assert summary.objective.notna().all()
    return out, sweep


@pytest.mark.slow  # about 100 s; Ray against one process stays in the fast set (generate, below)
def test_track_on_ray_matches_one_process(tmp_path: Path, cluster: str) -> None:
    local = run(cfg_of(*TINY, "compute.n_jobs=1"), tmp_path / "local")
    on_ray = run(cfg_of(*TINY, "compute=ray", f"compute.address={cluster}", "stages=[track,score]",
                        f"input={tmp_path / 'local'}"), tmp_path / "ray")
    assert_tracked(tmp_path / "local", TINY_BOUND)  # a real result before the two are compared
    assert (tmp_path / "local" / "metrics.csv").read_bytes() == (tmp_path / "ray" / "metrics.csv").read_bytes()
    for f in sorted((tmp_path / "local" / "estimates").rglob("*.parquet")):
        assert (tmp_path / "ray" / f.relative_to(tmp_path / "local")).read_bytes() == f.read_bytes()
    assert on_ray["objective"] == local["objective"]


def test_generate_on_ray_writes_the_drives_of_one_process(tmp_path: Path, cluster: str) -> None:
    run(cfg_of(*GEN, "compute.n_jobs=1"), tmp_path / "local")
    run(cfg_of(*GEN, "compute=ray", f"compute.address={cluster}"), tmp_path / "ray")
    local = generated(tmp_path / "local", 4, 600.0)  # each result is real before the two are compared
    on_ray = generated(tmp_path / "ray", 4, 600.0)
    assert sorted(local) == sorted(on_ray) and [f for f in local if local[f] != on_ray[f]] == []


def test_a_ray_task_error_in_generate_is_the_one_line_of_one_process(tmp_path: Path, cluster: str) -> None:
    from pipeline.csn.errors import RouteError

    city = ["city=local", f"city.source={unroutable(tmp_path)}", "data.n_drives=3", "data.length_km=1",
            "progress=false", "stages=[generate]"]
    errors = []
    for compute in (["compute.n_jobs=1"], ["compute=ray", f"compute.address={cluster}"]):
        with pytest.raises(RouteError) as caught:
            run(cfg_of(*city, *compute), tmp_path / compute[-1].replace("=", "_").replace(":", "_"))
        errors.append(str(caught.value))
    assert errors[0] == errors[1] and errors[0].startswith("line: ") and "\n" not in errors[0], errors


def _on_loopback(ip: str) -> bool:
    addr = ipaddress.ip_address(ip)
    return bool((getattr(addr, "ipv4_mapped", None) or addr).is_loopback)  # ::ffff:127.0.0.1 as 127.0.0.1


def test_every_listener_of_the_cluster_and_its_driver_is_on_loopback(tmp_path: Path, cluster: str) -> None:
    run(cfg_of(*TINY, "data.n_drives=1", "compute=ray", f"compute.address={cluster}"), tmp_path / "run")
    assert_tracked(tmp_path / "run", TINY_BOUND)  # the cluster did the work
    me = psutil.Process()
    listening = []
    for proc in [me, *me.children(recursive=True)]:  # this driver, `ray start` and every Ray process under it
        with contextlib.suppress(psutil.NoSuchProcess):
            listening += [(proc.name(), c.laddr) for c in proc.net_connections(kind="tcp")
                          if c.status == psutil.CONN_LISTEN]
    names = {name for name, _ in listening}
    assert {"gcs_server", "raylet"} <= names and int(cluster.rpartition(":")[2]) in {a.port for _, a in listening}
    outside = [(name, a) for name, a in listening if not _on_loopback(a.ip)]
    assert not outside, f"listening beyond 127.0.0.1: {outside}"


def test_sigterm_on_ray_finishes_the_files_exits_143_and_is_on_record(tmp_path: Path, cluster: str) -> None:
    run_dir = tmp_path / "run"
    # 80 km at 10 steps/s: tens of thousands of steps a drive, so the runs are mid-drive when SIGTERM comes
    proc = subprocess.Popen([sys.executable, "-m", "pipeline", "data.n_drives=2", "data.length_km=80", "data.dt=0.1",
                             "progress=false", "tracking=off", "data.plot_map=false", "compute=ray",
                             f"compute.address={cluster}", f"hydra.run.dir={run_dir}"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and proc.poll() is None and len(list(run_dir.glob("logs/*/*/run.mcap"))) < 2:
            time.sleep(0.1)
        time.sleep(0.5)
        assert proc.poll() is None, "the run ended before it could be stopped"
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
        release(proc)
    assert proc.returncode == 143 and "Traceback" not in err, err[-3000:]
    assert json.loads((run_dir / "status.json").read_text())["status"] == "interrupted"
    stops = []
    for path in sorted(run_dir.glob("logs/*/*/run.mcap")):  # finished by the Ray tasks that wrote them
        counts, msgs, meta, _ = read_mcap(path)
        assert {t: len(m) for t, m in msgs.items()} == counts, path
        stops.append(meta["status"]["status"])
    assert "interrupted" in stops and set(stops) <= {"ok", "interrupted"}, stops


@pytest.mark.slow
def test_tune_on_ray_gives_the_local_tuned_network(tmp_path: Path, cluster: str) -> None:
    tune = [*TINY, "experiment=tune", "ga=small", "ga.steps=40", "data.n_drives=1"]
    run(cfg_of(*tune, "compute=local", "stages=[generate,tune]"), tmp_path / "local")
    run(cfg_of(*tune, "compute=ray", f"compute.address={cluster}", "stages=[tune]", f"input={tmp_path / 'local'}"),
        tmp_path / "ray")
    assert_the_ga_did_its_job(tmp_path / "local")  # a real result before the two are compared
    a, b = (tmp_path / d / "tune" / "tuned_network.yaml" for d in ("local", "ray"))
    assert a.read_text() == b.read_text()
    info = json.loads((tmp_path / "ray" / "tune" / "ga_settings.json").read_text())
    assert info["compute"]["backend"] == "ray" and info["compute"]["address"] == cluster


def test_grid_sweep_through_the_ray_launcher(tmp_path: Path, cluster: str) -> None:
    _, sweep = _sweep(tmp_path, "+cluster=ray", f"hydra.launcher.ray.init.address={cluster}",
                      "hydra.launcher.ray.remote.num_cpus=1")
    for job in sorted(p for p in sweep.iterdir() if p.is_dir() and p.name.isdigit()):
        hydra_cfg = yaml.safe_load((job / ".hydra" / "hydra.yaml").read_text())["hydra"]
        assert hydra_cfg["job"]["id"].startswith("job_id_for_")  # set by the Ray launcher's remote job
        assert "RayLauncher" in hydra_cfg["launcher"]["_target_"]


@pytest.mark.slow
def test_grid_sweep_through_submitit_local(tmp_path: Path) -> None:
    _, sweep = _sweep(tmp_path, "+cluster=submitit_local")
    assert list((sweep / ".submitit").glob("*/*_submitted.pkl"))  # the jobs went through submitit
