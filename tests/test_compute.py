"""The compute group on this machine: settings checked, task order kept, results independent of
the number of worker processes, run logs one pair of files per drive, launchers named."""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pandas as pd
import pytest
from hydra import compose, initialize_config_dir
from outcomes import TINY_BOUND, assert_tracked

from mcan.errors import ConfigError
from pipeline.compute import LAUNCHERS, check_compute, check_launcher, map_tasks
from pipeline.config.schema import ComputeConf, register, to_object
from pipeline.run import CONF_DIR, run

ROOT = Path(__file__).resolve().parents[1]
TINY = ["data.n_drives=2", "data.length_km=0.6", "data.plot_map=false", "progress=false", "report.figures=false",
        "model.trackers.single.size=48", "model.trackers.multi.size=32"]


def cfg_of(*overrides: str):  # type: ignore[no-untyped-def]
    register()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


def _slow_square(scale: float, x: int) -> tuple[int, int]:
    """Later tasks finish first: the result order must still be the task order."""
    time.sleep(scale * (5 - x))
    return x * x, os.getpid()


def _fail_or_wait(folder: str, x: int) -> int:
    """Task 0 fails at once; the others would write a file after 20 s unless they are stopped."""
    if x == 0:
        raise ValueError("task 0 is broken")
    try:
        time.sleep(20)
    except KeyboardInterrupt:
        (Path(folder) / f"stopped_{x}").write_text("")
        raise
    (Path(folder) / f"finished_{x}").write_text("")
    return x


@pytest.mark.parametrize(
    ("override", "named"),
    [("compute.backend=spark", "compute.backend='spark'"), ("compute.n_jobs=0", "compute.n_jobs=0"),
     ("compute.n_jobs=-2", "compute.n_jobs=-2"), ("compute.address=' '", "compute.address=' '"),
     ("compute.cpus_per_task=0", "compute.cpus_per_task=0")],
)
def test_compute_settings_are_checked_before_any_work(tmp_path: Path, override: str, named: str) -> None:
    cfg = to_object(cfg_of(*TINY, override))
    with pytest.raises(ConfigError) as info:
        check_compute(cfg)
    assert named in str(info.value)
    with pytest.raises(ConfigError):  # registered with the checks the entry point runs first
        run(cfg, tmp_path / "run")
    assert not (tmp_path / "run").exists()


def test_both_presets_compose() -> None:
    local, ray = to_object(cfg_of("compute=local")), to_object(cfg_of("compute=ray"))
    assert (local.compute.backend, local.compute.n_jobs) == ("local", -1)
    assert (ray.compute.backend, ray.compute.address) == ("ray", "auto")
    assert to_object(cfg_of()).compute == local.compute  # local on every core is the default


def test_map_tasks_returns_results_in_task_order_from_several_workers() -> None:
    done: list[int] = []
    out = map_tasks(ComputeConf(n_jobs=2), _slow_square, 0.05, list(range(5)), on_done=lambda: done.append(1))
    assert [r for r, _ in out] == [0, 1, 4, 9, 16]
    assert len(done) == 5
    assert os.getpid() not in {pid for _, pid in out}  # ran in worker processes
    serial = map_tasks(ComputeConf(n_jobs=1), _slow_square, 0.0, list(range(5)))
    assert {pid for _, pid in serial} == {os.getpid()}  # n_jobs=1: no workers
    assert map_tasks(ComputeConf(n_jobs=2), _slow_square, 0.0, []) == []


def test_a_failing_task_stops_the_others_and_its_error_is_raised(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="task 0 is broken"):
        map_tasks(ComputeConf(n_jobs=2), _fail_or_wait, str(tmp_path), [1, 0, 2, 3])
    names = sorted(p.name for p in tmp_path.iterdir())
    assert "stopped_1" in names and not [n for n in names if n.startswith("finished")], names  # stopped, not run out
    assert [r for r, _ in map_tasks(ComputeConf(n_jobs=2), _slow_square, 0.0, [1, 2])] == [1, 4]  # new workers


def _estimates(run_dir: Path) -> dict[str, bytes]:
    return {str(p.relative_to(run_dir)): p.read_bytes() for p in sorted((run_dir / "estimates").rglob("*.parquet"))}


def test_track_results_do_not_depend_on_the_worker_count(tmp_path: Path) -> None:
    one = run(cfg_of(*TINY, "logs=light", "compute.n_jobs=1"), tmp_path / "one")
    two = run(cfg_of(*TINY, "logs=light", "compute.n_jobs=2", "stages=[track,score]", f"input={tmp_path / 'one'}"),
              tmp_path / "two")
    a, b = tmp_path / "one", tmp_path / "two"
    assert_tracked(a, TINY_BOUND)  # a real result before the two are compared
    assert (a / "metrics.csv").read_bytes() == (b / "metrics.csv").read_bytes()
    assert _estimates(a) == _estimates(b) and len(_estimates(a)) == 4  # 2 drives x 2 models
    timing = ["seconds", "cpu_s", "steps_per_s", "drive_file"]  # drive_file: relative to each run folder
    ia, ib = (pd.read_csv(d / "estimates" / "index.csv") for d in (a, b))
    pd.testing.assert_frame_equal(ia.drop(columns=timing), ib.drop(columns=timing))
    assert list(ia.model) == ["single", "single", "multi", "multi"]  # task order, not completion order
    assert all(not Path(f).is_absolute() for f in [*ia.drive_file, *ib.drive_file, *ia.estimates])
    assert (b / ib.drive_file[0]).resolve() == (a / ia.drive_file[0]).resolve()
    assert one["objective"] == two["objective"]
    # run logs: one pair of files per model and drive, written by the workers
    for d in (a, b):
        folders = sorted(p for p in (d / "logs").glob("*/*") if p.is_dir())
        assert len(folders) == 4
        for f in folders:
            assert sorted(x.name for x in f.iterdir()) == ["run.mcap", "run.rrd"], f


def test_a_cluster_preset_without_its_launcher_names_the_install_step() -> None:
    for preset in LAUNCHERS:  # every preset's launcher is an ordinary dependency
        check_launcher([f"+cluster={preset}"])
    check_launcher(["compute=ray", "cluster=unknown"])  # not a preset this project ships: Hydra's to report
    with pytest.raises(ConfigError, match=r"\+cluster=ray needs the Python module hydra_plugins\.absent_launcher.*"
                                          r"`make install`"):
        check_launcher(["--multirun", "+cluster=ray"], {"ray": ("hydra_plugins.absent_launcher",)})


def test_an_unreachable_ray_address_is_named_at_once(tmp_path: Path) -> None:
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cfg = to_object(cfg_of(*TINY, "compute=ray", f"compute.address=127.0.0.1:{port}"))
    t = time.perf_counter()
    with pytest.raises(ConfigError, match=rf"compute\.address='127\.0\.0\.1:{port}': nothing answers there"):
        map_tasks(cfg.compute, _slow_square, 0.0, [1])
    assert time.perf_counter() - t < 30


@pytest.fixture
def not_ray() -> Iterator[int]:
    """A port where an HTTP server, not Ray, answers (stopped by its PID)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = int(s.getsockname()[1])
    server = subprocess.Popen([sys.executable, "-m", "http.server", str(port), "--bind", "127.0.0.1"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), timeout=1):
                break
            time.sleep(0.1)
        yield port
    finally:
        server.terminate()
        server.wait(timeout=30)


@pytest.mark.parametrize(("args", "key", "said"), [
    (["compute=ray", "compute.address=127.0.0.1:1"], "compute.address='127.0.0.1:1'", "nothing answers there"),
    (["compute=ray", "compute.address=127.0.0.1:{port}"], "compute.address='127.0.0.1:{port}'", "not as Ray does"),
    (["--multirun", "experiment=grid_sweep", "+cluster=ray", "hydra.launcher.ray.init.address=127.0.0.1:{port}"],
     "hydra.launcher.ray.init.address='127.0.0.1:{port}'", "not as Ray does"),
    (["--multirun", "experiment=grid_sweep", "+cluster=ray", "hydra.launcher.ray.init.address=127.0.0.1:1"],
     "hydra.launcher.ray.init.address='127.0.0.1:1'", "nothing answers there"),
])
def test_a_ray_address_that_does_not_answer_as_ray_is_one_line_before_any_work(
        tmp_path: Path, not_ray: int, args: list[str], key: str, said: str) -> None:
    out_dir = tmp_path / "out"
    argv = [a.format(port=not_ray) for a in args]
    where = f"hydra.sweep.dir={out_dir}" if "--multirun" in argv else f"hydra.run.dir={out_dir}"
    res = subprocess.run([sys.executable, "-m", "pipeline", *argv, "tracking=off", where], cwd=ROOT,
                         capture_output=True, text=True, timeout=120, check=False)
    assert res.returncode == 2, res.stderr[-2000:]
    first, *rest = res.stderr.strip().splitlines()
    assert first.startswith(f"error: {key.format(port=not_ray)}: ") and said in first, res.stderr
    assert len(rest) <= 1 and "Traceback" not in res.stderr
    assert not (out_dir / "data").exists() and not list(out_dir.glob("*/data"))  # nothing generated


def test_kill_9_of_the_main_process_ends_its_workers(tmp_path: Path) -> None:
    """The worker processes of ``compute=local`` end within seconds of their parent's kill -9."""
    import signal

    import psutil

    run_dir = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "pipeline", "compute.n_jobs=2", "data.n_drives=2",
                             "data.length_km=20", "logs=light", "tracking=off", "progress=false",
                             "report.figures=false", f"hydra.run.dir={run_dir}"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 240
        workers: list[psutil.Process] = []
        while time.monotonic() < deadline and proc.poll() is None and len(workers) < 2:
            workers = [c for c in psutil.Process(proc.pid).children(recursive=True)
                       if "loky" in " ".join(c.cmdline()) and "resource_tracker" not in " ".join(c.cmdline())]
            time.sleep(0.2)
        assert len(workers) >= 2 and proc.poll() is None, "the track stage's workers did not start"
        while time.monotonic() < deadline and not list((run_dir / "estimates").rglob("*.parquet")):
            time.sleep(0.2)  # workers are tracking (the first drive of one model is done)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        _, alive = psutil.wait_procs(workers, timeout=10)
        assert not alive, f"workers still running 10 s after their parent's kill -9: {[p.pid for p in alive]}"
    finally:
        if proc.poll() is None:
            proc.kill()
