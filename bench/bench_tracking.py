"""Tracking benchmark: what MLflow tracking adds to ``make run``.

Runs ``python -m pipeline`` (the ``make run`` job: three 10 km Helsinki drives, both models,
full logs) ``--repeat`` times each, alternating ``tracking=off`` and ``tracking=local`` into a
store that already exists, then ``--repeat`` times into a new store each time (MLflow creates
the database and runs its migrations, in the helper process, while the stages compute).
Records the wall time of every process, what tracking cost inside each tracked run's process
(``start_s``: handing the run to the helper; ``wait_s``: waiting for the record at the end, at
most ``tracking.wait_s``; both in ``tracking.json``), and, outside the pipeline, what the helper's
work costs by itself: importing mlflow and opening an existing store, and creating a new one.

It also measures the alternative to the helper process, MLflow's own asynchronous logging
(``mlflow.config.enable_async_logging()``, a logging thread in the pipeline's process): what it
costs inside the process (import, open the store, start the run, log the run's params and metrics
asynchronously, end the run), and what the store says of a run whose process is killed with
``kill -9`` while it runs (``async_status_after_kill9``; the helper makes it KILLED).

The machine's load average is recorded beside the figures (a shared 2-core machine: compare
the medians of the interleaved runs). Writes ``outputs/bench/tracking.json`` and merges its
figures into ``outputs/bench/bench.json`` (other keys are kept).

Usage::

    python bench/bench_tracking.py [--repeat 5]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "outputs" / "bench"
RUN = ["progress=false"]

OPEN_STORE = """
import sys, time
t0 = time.perf_counter()
from mlflow.tracking import MlflowClient
t1 = time.perf_counter()
c = MlflowClient(tracking_uri=sys.argv[1])
exp = c.get_experiment_by_name("bench") or c.get_experiment(c.create_experiment("bench"))
c.set_terminated(c.create_run(exp.experiment_id).info.run_id)
print(t1 - t0, time.perf_counter() - t1)
"""


def _timed(cmd: list[str]) -> tuple[float, float, str]:
    """Wall seconds, CPU seconds (user + system, children) and stdout of one command."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=False,
                          env={**os.environ, "PYTHONWARNINGS": "ignore"})
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} exited {proc.returncode}:\n{proc.stderr[-3000:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, proc.stdout


def pipeline_run(work: Path, name: str, *overrides: str) -> dict[str, Any]:
    run_dir = work / name
    wall, _, _ = _timed([sys.executable, "-m", "pipeline", *RUN, *overrides, f"hydra.run.dir={run_dir}"])
    out: dict[str, Any] = {"wall_s": round(wall, 3)}
    record = run_dir / "tracking.json"
    if record.is_file():
        data = json.loads(record.read_text())
        out.update(start_s=data.get("start_s"), wait_s=data.get("wait_s"),
                   complete_at_exit=data.get("status") != "RUNNING")
    return out


def _settle(work: Path, timeout: float = 120) -> None:
    """Wait until every record is complete (on a loaded machine some finish after their run ended)."""
    deadline = time.monotonic() + timeout
    while any(r.get("status") == "RUNNING" for r in _records(work)) and time.monotonic() < deadline:
        time.sleep(0.5)


def _records(work: Path) -> list[dict[str, Any]]:
    return [json.loads(p.read_text()) for p in work.glob("*/tracking.json")]


def helper_costs(work: Path) -> dict[str, float]:
    """The helper's work alone: import mlflow, open a store, create and close a run (existing / new store)."""
    existing = f"sqlite:///{work / 'existing.db'}"
    _timed([sys.executable, "-c", OPEN_STORE, existing])  # create it once
    wall, cpu, out = _timed([sys.executable, "-c", OPEN_STORE, existing])
    import_s, open_s = (float(x) for x in out.split())
    wall_new, cpu_new, out_new = _timed([sys.executable, "-c", OPEN_STORE, f"sqlite:///{work / 'new.db'}"])
    return {"helper_existing_store_wall_s": round(wall, 3), "helper_existing_store_cpu_s": round(cpu, 3),
            "helper_import_mlflow_s": round(import_s, 3), "helper_open_store_and_run_s": round(open_s, 3),
            "helper_new_store_wall_s": round(wall_new, 3), "helper_new_store_cpu_s": round(cpu_new, 3),
            "helper_new_store_open_s": round(float(out_new.split()[1]), 3)}


ASYNC_RUN = """
import json, os, sys, time
t0 = time.perf_counter()
import mlflow
mlflow.config.enable_async_logging(True)
mlflow.set_tracking_uri(sys.argv[1])
mlflow.set_experiment("bench-async")
run = mlflow.start_run()
params = json.loads(sys.argv[2])
mlflow.log_params(params, synchronous=False)
mlflow.log_metrics({f"m{i}": float(i) for i in range(40)}, synchronous=False)
t1 = time.perf_counter()
print(run.info.run_id, flush=True)
if sys.argv[3] == "wait":
    time.sleep(600)
mlflow.end_run()
print(t1 - t0, time.perf_counter() - t0, flush=True)
"""


def async_logging_alternative(work: Path, config: Path) -> dict[str, Any]:
    """MLflow's asynchronous logging in the pipeline's own process: its cost there, and kill -9.

    ``config`` is a pipeline run's ``config.yaml``: its flattened keys are the params logged."""
    from omegaconf import OmegaConf

    sys.path.insert(0, str(ROOT))
    from pipeline.records.mlflow_store import flat_params

    params = flat_params(OmegaConf.load(config))
    uri = f"sqlite:///{work / 'async.db'}"
    _timed([sys.executable, "-c", ASYNC_RUN, uri, json.dumps(params), "end"])  # create the store once
    wall, cpu, out = _timed([sys.executable, "-c", ASYNC_RUN, uri, json.dumps(params), "end"])
    logged_s, total_s = (float(x) for x in out.split()[1:3])
    proc = subprocess.Popen([sys.executable, "-c", ASYNC_RUN, uri, json.dumps(params), "wait"], cwd=ROOT,
                            stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONWARNINGS": "ignore"})
    assert proc.stdout is not None
    run_id = proc.stdout.readline().strip()
    time.sleep(2.0)  # the asynchronous queue has been flushed
    proc.kill()  # kill -9
    proc.wait()
    from mlflow.tracking import MlflowClient

    status = MlflowClient(tracking_uri=uri).get_run(run_id).info.status
    return {"async_in_process_to_logged_s": round(logged_s, 3), "async_in_process_total_s": round(total_s, 3),
            "async_process_wall_s": round(wall, 3), "async_process_cpu_s": round(cpu, 3),
            "async_n_params": len(params), "async_status_after_kill9": status}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args()
    load_before = os.getloadavg()
    res: dict[str, Any] = {"command": " ".join(["python", "bench/bench_tracking.py", *sys.argv[1:]])}
    with tempfile.TemporaryDirectory(prefix="mcan-bench-tracking-") as tmp:
        work = Path(tmp)
        res.update(helper_costs(work))
        warm = f"tracking.uri=sqlite:///{work / 'warm.db'}"
        pipeline_run(work, "warmup", warm, "data.n_drives=1", "data.length_km=1")  # creates the store
        res.update(async_logging_alternative(work, work / "warmup" / "config.yaml"))
        off, on, fresh = [], [], []
        for i in range(args.repeat):
            off.append(pipeline_run(work, f"off{i}", "tracking=off"))
            on.append(pipeline_run(work, f"on{i}", warm))
        for i in range(args.repeat):
            fresh.append(pipeline_run(work, f"fresh{i}", f"tracking.uri=sqlite:///{work / f'fresh{i}.db'}"))
        _settle(work)
    med = {k: statistics.median(r["wall_s"] for r in runs) for k, runs in (("off", off), ("on", on), ("fresh", fresh))}
    res.update({
        "runs_off": off, "runs_on": on, "runs_new_store": fresh,
        "make_run_off_median_s": round(med["off"], 3), "make_run_tracked_median_s": round(med["on"], 3),
        "make_run_new_store_median_s": round(med["fresh"], 3),
        "tracking_added_median_s": round(med["on"] - med["off"], 3),
        "tracking_added_new_store_median_s": round(med["fresh"] - med["off"], 3),
        "tracking_wait_at_end_median_s": round(statistics.median(r["wait_s"] for r in on), 3),
        "tracking_start_median_s": round(statistics.median(r["start_s"] for r in on), 3),
        "records_completed_after_the_run": sum(not r["complete_at_exit"] for r in on + fresh),
        "tracking_in_process_max_s": round(max(r["start_s"] + r["wait_s"] for r in on + fresh), 3),
        "tracking_wait_at_end_new_store_median_s": round(statistics.median(r["wait_s"] for r in fresh), 3),
        "load_avg_1_5_15_before": list(load_before), "load_avg_1_5_15_after": list(os.getloadavg()),
        "cpu_count": os.cpu_count(),
    })
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "tracking.json").write_text(json.dumps(res, indent=2) + "\n")
    bench_path = args.out / "bench.json"
    bench = json.loads(bench_path.read_text()) if bench_path.is_file() else {}
    keys = ["make_run_off_median_s", "make_run_tracked_median_s", "tracking_added_median_s",
            "tracking_added_new_store_median_s", "tracking_wait_at_end_median_s", "tracking_start_median_s",
            "tracking_in_process_max_s", "helper_existing_store_cpu_s", "helper_new_store_open_s",
            "async_in_process_total_s", "async_status_after_kill9"]
    bench.update({f"tracking_{k}" if not k.startswith("tracking") else k: res[k] for k in keys})
    bench["tracking_load_avg"] = res["load_avg_1_5_15_before"]
    bench_path.write_text(json.dumps(bench, indent=2))
    print(f"make run, median of {args.repeat} interleaved: tracking=off {med['off']:.2f} s, tracking=local "
          f"{med['on']:.2f} s (+{med['on'] - med['off']:.2f} s; the end waited "
          f"{res['tracking_wait_at_end_median_s']:.2f} s, the start {res['tracking_start_median_s']:.2f} s), "
          f"new store {med['fresh']:.2f} s "
          f"(+{med['fresh'] - med['off']:.2f} s)")
    print(f"helper alone: import mlflow {res['helper_import_mlflow_s']:.2f} s + open store and log a run "
          f"{res['helper_open_store_and_run_s']:.2f} s ({res['helper_existing_store_cpu_s']:.2f} s CPU); "
          f"new store: create + migrate {res['helper_new_store_open_s']:.2f} s")
    print(f"MLflow's asynchronous logging in the process instead: {res['async_in_process_total_s']:.2f} s in the "
          f"process ({res['async_n_params']} params), and a run killed with kill -9 stays "
          f"{res['async_status_after_kill9']}")
    print(f"load average before: {', '.join(f'{x:.1f}' for x in load_before)} on {os.cpu_count()} cores")
    print(f"wrote {args.out / 'tracking.json'} and merged into {bench_path}")


if __name__ == "__main__":
    main()
