"""The generate stage beyond one process: city drives made by local worker processes are the same
bytes as in one process, a worker's error is the same one line, and a stop leaves no partly
written drive file.

(The same drives on a real Ray cluster: ``tests/test_cluster.py``.)
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import networkx as nx
import numpy as np
import pandas as pd
import psutil
import pytest
from conftest import release
from hydra import compose, initialize_config_dir

from mcan.io import read_drive
from pipeline.config.schema import register
from pipeline.csn.errors import RouteError
from pipeline.csn.network import StreetNetwork, save_graphml
from pipeline.run import CONF_DIR, run

ROOT = Path(__file__).resolve().parents[1]
#: Four short noisy city drives on the embedded Helsinki map (both random streams of a drive used).
GEN = ["stages=[generate]", "data.n_drives=4", "data.length_km=0.6", "data.plot_map=false", "progress=false",
       "data.noise.sigma_v=0.05", "seed=3"]


def cfg_of(*overrides: str):  # type: ignore[no-untyped-def]
    register()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


def generated(run_dir: Path, n: int, length_m: float) -> dict[str, bytes]:
    """Assert that ``run_dir`` holds ``n`` real, different city drives of at least ``length_m``;
    return the bytes of every file the stage wrote under ``data/``."""
    index = pd.read_csv(run_dir / "data" / "index.csv")
    assert len(index) == n and (index.source == "city").all(), index.to_string()
    tracks = []
    for rec in index.itertuples():
        path = run_dir / rec.file
        assert path.stat().st_size > 0, path
        drive = read_drive(path)
        assert drive.n_steps == rec.steps > 10 and drive.distance == pytest.approx(rec.distance_m)
        assert rec.distance_m >= length_m, rec
        assert np.isfinite(drive.v).all() and np.isfinite(drive.x).all() and (drive.v > 0).any()
        tracks.append((round(float(drive.x[0]), 3), round(float(drive.y[0]), 3), drive.n_steps))
    assert len(set(tracks)) == n, tracks  # n different drives, not one drive n times
    summary = pd.read_csv(run_dir / "data" / "helsinki" / "summary.csv")
    assert list(summary.file) == [f"drives/{i:03d}.parquet" for i in range(n)]
    files = sorted(p for p in (run_dir / "data").rglob("*") if p.is_file())
    assert not [p for p in files if ".tmp" in p.name], files
    return {p.relative_to(run_dir).as_posix(): p.read_bytes() for p in files}


def _loky_workers(root: psutil.Process | None = None) -> list[psutil.Process]:
    """The loky worker processes under ``root`` (this process by default)."""
    found = []
    for child in (root or psutil.Process()).children(recursive=True):
        try:
            cmd = " ".join(child.cmdline())
        except psutil.NoSuchProcess:  # ended (or a zombie) since it was listed
            continue
        if "loky" in cmd and "resource_tracker" not in cmd:
            found.append(child)
    return found


def _cpu_s(proc: psutil.Process) -> float:
    try:
        return float(sum(proc.cpu_times()[:2]))
    except psutil.NoSuchProcess:
        return 0.0


def test_city_drives_are_the_same_bytes_on_one_and_two_workers(tmp_path: Path) -> None:
    run(cfg_of(*GEN, "compute.n_jobs=1"), tmp_path / "one")
    run(cfg_of(*GEN, "compute.n_jobs=2"), tmp_path / "two")
    assert len(_loky_workers()) >= 2  # the second run did fan out to worker processes
    one = generated(tmp_path / "one", 4, 600.0)  # each result is real before the two are compared
    two = generated(tmp_path / "two", 4, 600.0)
    assert sorted(one) == sorted(two) and len(one) == 7  # 4 drives, summary.csv, index.csv, skipped.csv
    different = [name for name in one if one[name] != two[name]]
    assert not different, f"not the same bytes with 2 workers: {different}"


def unroutable(tmp: Path) -> Path:
    """A GraphML city of two nodes and one street: it loads, but no second leg can be planned."""
    g = nx.MultiDiGraph(crs="EPSG:32635")
    g.add_node(0, x=0.0, y=0.0)
    g.add_node(1, x=100.0, y=0.0)
    for u, v in ((0, 1), (1, 0)):
        g.add_edge(u, v, length=100.0, highway="residential")
    return save_graphml(StreetNetwork(graph=g, name="line", crs="EPSG:32635"), tmp / "line.graphml")


def test_a_city_that_cannot_be_routed_is_the_same_one_line_error_from_a_worker(tmp_path: Path) -> None:
    city = ["city=local", f"city.source={unroutable(tmp_path)}", "data.n_drives=3", "data.length_km=1",
            "progress=false", "stages=[generate]"]
    errors = []
    for n in (1, 2):
        with pytest.raises(RouteError) as caught:
            run(cfg_of(*city, f"compute.n_jobs={n}"), tmp_path / f"run{n}")
        errors.append(str(caught.value))
        assert not list((tmp_path / f"run{n}").glob("data/*/drives/*")), "a drive file written"
    assert errors[0] == errors[1] and errors[0].startswith("line: ") and "\n" not in errors[0], errors


@pytest.mark.slow
def test_a_worker_error_on_the_command_line_is_one_line_and_exit_2(tmp_path: Path) -> None:
    city = ["city=local", f"city.source={unroutable(tmp_path)}", "data.n_drives=3", "data.length_km=1",
            "progress=false", "stages=[generate]"]
    with pytest.raises(RouteError) as caught:  # the error in one process
        run(cfg_of(*city, "compute.n_jobs=1"), tmp_path / "run1")
    res = subprocess.run([sys.executable, "-m", "pipeline", *city, "compute.n_jobs=2", "tracking=off",
                          f"hydra.run.dir={tmp_path / 'cli'}"], cwd=ROOT, capture_output=True, text=True,
                         timeout=300, check=False)
    assert res.returncode == 2, res.stderr[-3000:]
    lines = res.stderr.strip().splitlines()
    assert lines[0] == f"error: {caught.value}" and "Traceback" not in res.stderr, res.stderr
    assert len(lines) == 2 and lines[1].startswith("run folder: "), lines


#: Length of the drives the Ctrl-C test stops half-way (km): a worker takes about 2.5 CPU s to start
#: and 3.5 ms per km to simulate (600 km drives ended before the test saw them busy).
LONG_KM = 2000


@pytest.mark.slow
def test_ctrl_c_while_workers_make_the_drives_leaves_no_drive_file(tmp_path: Path) -> None:
    """SIGINT while two workers are in the middle of two long drives: exit 130, on record, no
    partly written drive file (a drive finished before the signal is whole), no summary or index,
    and no temporary copy of the network left."""
    run_dir, tmp = tmp_path / "run", tmp_path / "tmp"
    tmp.mkdir()
    proc = subprocess.Popen([sys.executable, "-m", "pipeline", "stages=[generate]", "compute.n_jobs=2",
                             "data.n_drives=2", f"data.length_km={LONG_KM}", "data.plot_map=false", "progress=false",
                             "tracking=off", f"hydra.run.dir={run_dir}"], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "TMPDIR": str(tmp)})
    try:
        me = psutil.Process(proc.pid)
        deadline = time.monotonic() + 300
        busy: list[psutil.Process] = []
        while time.monotonic() < deadline and proc.poll() is None and len(busy) < 2:
            # past its start-up (imports, about 2.5 CPU s) and short of its drive's end (LONG_KM, about
            # 9 CPU s): the worker is simulating a drive
            busy = [w for w in _loky_workers(me) if _cpu_s(w) > 5.0]
            time.sleep(0.2)
        assert len(busy) == 2 and proc.poll() is None, "the workers did not start on the drives"
        assert list(tmp.glob("mcan-shared-*")), "the workers' copy of the street network is missing"
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
        release(proc)
    assert proc.returncode == 130 and "Traceback" not in err, err[-3000:]
    assert json.loads((run_dir / "status.json").read_text())["status"] == "interrupted"
    written = sorted(p for p in (run_dir / "data").rglob("*") if p.is_file()) if (run_dir / "data").exists() else []
    drives = [p for p in written if p.parent.name == "drives" and p.suffix == ".parquet"]
    assert written == drives, f"files other than whole drives after the stop: {written}"
    for path in drives:  # a drive finished before the stop: whole
        assert read_drive(path).distance >= LONG_KM * 1000, path
    assert not list(tmp.glob("mcan-shared-*")), "the network's temporary copy is left behind"
    _, alive = psutil.wait_procs(busy, timeout=30)
    assert not alive, "workers still running after the run stopped"
