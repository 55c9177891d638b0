"""Parallel benchmark: the generate and track stages on every core and on Ray, and the per-drive costs.

Measures, on a city drive set (:data:`GENERATE`: 96 drives of 10 km on the embedded Helsinki map):

* ``generate_parallel_speedup``: wall time of the generate stage with ``compute.n_jobs=1`` over
  the wall time with ``compute=local`` on every core (target >= 1.6 on 2 cores), the same drive
  set, best of ``--repeat`` each, taken in turns after a warm-up run of each; the drive files of
  the two must be the same bytes (``generate_same_bytes``). The stage's time includes what stays
  in the run's process: loading the street network, and writing the summary and the index.

and on the reproduce drive set (``experiment=reproduce``: the paper's drives and KITTI):

* ``track_parallel_speedup``: wall time of the track stage with ``compute.n_jobs=1`` over the
  wall time with ``compute=local`` on every core (target >= 1.7 on 2 cores), best of
  ``--repeat`` each, the two taken in turns after a warm-up run of each;
* ``ray_overhead_per_task_ms``: round trip of an empty task through a one-node Ray cluster
  started here (2 CPUs, 127.0.0.1), and ``ray_track_overhead_per_task_ms``: what the same track
  stage on that cluster costs per (model, drive) task beyond the local run on every core;
* the per-drive costs ``docs/scale.md`` builds on: tracking seconds per 1,000 steps, drive,
  estimate and run-log bytes per 1,000 steps, city-drive generation seconds per km.

The machine's load average is recorded beside the figures: on a shared machine the other
processes take cores from the workers. Writes ``outputs/bench/parallel.json`` and merges its
figures into ``outputs/bench/bench.json`` (other keys are kept).

Usage::

    python bench/bench_parallel.py [--repeat 3] [--no-ray] [--generate-only]

``--generate-only`` measures the generate stage alone and merges its figures into the JSON files.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import pandas as pd
from hydra import compose, initialize_config_dir

from pipeline.compute import local_ray_cluster, map_tasks, n_workers, ray_disconnect
from pipeline.config.schema import ComputeConf, register
from pipeline.run import CONF_DIR, run

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "outputs" / "bench"
REPRODUCE = ["experiment=reproduce", "progress=false", "report.speed_ranges=[]", "report.figures=false"]
#: The city drive set of the generate measurement: 96 drives of 10 km (the scale study's length),
#: about 7 CPU s of drives against the 1 CPU s of the map's load that stays in the run's process.
GEN_DRIVES, GEN_KM = 96, 10
GENERATE = ["stages=[generate]", f"data.n_drives={GEN_DRIVES}", f"data.length_km={GEN_KM}", "data.plot_map=false",
            "progress=false"]
GENERATE_KEYS = ["generate_serial_s", "generate_parallel_s", "generate_parallel_workers", "generate_parallel_speedup",
                 "generate_same_bytes", "generate_serial_cpu_s", "generate_parallel_cpu_s",
                 "generate_serial_cores_busy", "generate_parallel_cores_busy", "generate_parallel_load_avg",
                 "generate_ray_s", "generate_ray_same_bytes"]


def cfg_of(*overrides: str) -> Any:
    register()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


def _noop(ctx: None, x: int) -> int:
    return x


def _tree_bytes(folder: Path, pattern: str) -> int:
    return sum(p.stat().st_size for p in folder.rglob(pattern) if p.is_file())


def track_once(data_run: Path, out: Path, *compute: str) -> tuple[float, pd.DataFrame]:
    """Wall time of the track stage on the drives of ``data_run``, and its index."""
    if out.exists():
        shutil.rmtree(out)
    res = run(cfg_of(*REPRODUCE, "stages=[track]", f"input={data_run}", *compute), out)
    return float(res["timings"]["track"]), pd.read_csv(out / "estimates" / "index.csv")


def best_tracks(data_run: Path, work: Path, repeat: int) -> dict[str, tuple[float, pd.DataFrame]]:
    """Best of ``repeat`` track runs in one process and on every core, taken in turns so that a
    change in the machine's load falls on both; one run of each first warms the workers up."""
    settings = {"serial": "compute.n_jobs=1", "parallel": "compute=local"}
    for name, compute in settings.items():
        track_once(data_run, work / f"warm_{name}", compute)
    runs: dict[str, list[tuple[float, pd.DataFrame]]] = {name: [] for name in settings}
    for _ in range(repeat):
        for name, compute in settings.items():
            runs[name].append(track_once(data_run, work / name, compute))
    return {name: min(r, key=lambda x: x[0]) for name, r in runs.items()}


def _tree_cpu_s() -> float:
    """CPU seconds of this process and of its live child processes (the reused local workers)."""
    import psutil

    total = 0.0
    for proc in [psutil.Process(), *psutil.Process().children(recursive=True)]:
        try:
            t = proc.cpu_times()
        except psutil.NoSuchProcess:
            continue
        total += t.user + t.system
    return total


def _data_bytes(run_dir: Path) -> dict[str, bytes]:
    return {p.relative_to(run_dir).as_posix(): p.read_bytes() for p in sorted((run_dir / "data").rglob("*"))
            if p.is_file()}


def generate_once(out: Path, *compute: str) -> tuple[float, float, dict[str, bytes]]:
    """Wall time of the generate stage on :data:`GENERATE`, the CPU seconds of the run (this
    process and its workers), and the bytes of the files it wrote."""
    if out.exists():
        shutil.rmtree(out)
    c = _tree_cpu_s()
    res = run(cfg_of(*GENERATE, *compute), out)
    cpu = _tree_cpu_s() - c
    drives = res["generate"]["drives"]
    assert len(drives) == GEN_DRIVES and (drives.distance_m >= GEN_KM * 1000).all(), drives  # real drives
    return float(res["timings"]["generate"]), cpu, _data_bytes(out)


def generate_speedup(work: Path, repeat: int) -> dict[str, Any]:
    """The generate stage in one process and on every core: best of ``repeat`` each, in turns,
    after a warm-up run of each (the workers started, the simulator's compiled code loaded)."""
    settings = {"serial": "compute.n_jobs=1", "parallel": "compute=local"}
    load = os.getloadavg()
    for name, compute in settings.items():
        generate_once(work / f"gen_warm_{name}", compute)
    runs: dict[str, list[tuple[float, float, dict[str, bytes]]]] = {name: [] for name in settings}
    for _ in range(repeat):
        for name, compute in settings.items():
            runs[name].append(generate_once(work / f"gen_{name}", compute))
    (s_wall, s_cpu, s_bytes), (p_wall, p_cpu, p_bytes) = (min(runs[n], key=lambda r: r[0]) for n in settings)
    return {
        "generate_serial_s": s_wall, "generate_parallel_s": p_wall,
        "generate_parallel_workers": n_workers(ComputeConf(), GEN_DRIVES), "generate_parallel_speedup": s_wall / p_wall,
        "generate_parallel_target": ">= 1.6 on 2 cores", "generate_drive_set": " ".join(GENERATE[1:3]),
        "generate_same_bytes": bool(s_bytes == p_bytes and len(s_bytes) == GEN_DRIVES + 3),  # + the 3 tables
        "generate_serial_cpu_s": s_cpu, "generate_parallel_cpu_s": p_cpu,
        # CPU over wall time of each run: the cores it had on average (1.0 / 2.0: one / both, all the
        # time); below that, the machine's other processes had them
        "generate_serial_cores_busy": s_cpu / s_wall, "generate_parallel_cores_busy": p_cpu / p_wall,
        "generate_parallel_load_avg": [*load, *os.getloadavg()],
        "_generate_bytes": s_bytes,
    }


def per_drive_costs(data_run: Path, tracked: Path, index: pd.DataFrame) -> dict[str, Any]:
    """Tracking time and file sizes per 1,000 steps."""
    ok = index[index.status == "ok"]
    k_steps = ok.steps.sum() / 1000
    drives = pd.read_csv(data_run / "data" / "index.csv")
    by_model = ok.groupby("model").agg(steps=("steps", "sum"), seconds=("seconds", "sum"), cpu_s=("cpu_s", "sum"))
    res: dict[str, Any] = {
        "n_drives": len(drives), "n_tasks": len(index), "steps_tracked": int(ok.steps.sum()),
        "track_cpu_s_per_1k_steps": {m: float(r.cpu_s / r.steps * 1000) for m, r in by_model.iterrows()},
        "track_wall_s_per_1k_steps": {m: float(r.seconds / r.steps * 1000) for m, r in by_model.iterrows()},
        "drive_bytes_per_1k_steps": _tree_bytes(data_run / "data", "*.parquet") / (drives.steps.sum() / 1000),
        "estimate_bytes_per_1k_steps": _tree_bytes(tracked / "estimates", "*.parquet") / k_steps,
    }
    logs = tracked / "logs"
    if logs.is_dir():
        logged = [p for p in logs.glob("*/*") if p.is_dir()]
        steps = {(r.model, r.drive.replace("/", "__")): r.steps for r in ok.itertuples()}
        n = sum(steps.get((p.parent.name, p.name), 0) for p in logged)
        if n:
            res["log_light_bytes_per_1k_steps"] = {
                kind: _tree_bytes(logs, f"*.{kind}") / (n / 1000) for kind in ("mcap", "rrd")}
    res["estimate_files"] = len(ok)
    return res


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def city_generation(work: Path, n: int = 4, length_km: float = 10.0) -> dict[str, Any]:
    """What a city drive costs apart from the street network, which a run loads once: ``n`` drives
    of ``length_km`` on the embedded Helsinki map made and written (route, car, file) in this
    process after a warm-up drive (compiled code loaded, the graph's tables built); and the
    network's load, timed on its own."""
    from pipeline.csn import load_street_network
    from pipeline.csn.generate import generate_drive, write_drive_file

    c = _cpu_s()
    net = load_street_network("helsinki")
    load_cpu = _cpu_s() - c
    generate_drive(net, index=n, length_m=1000.0)
    t, c = time.perf_counter(), _cpu_s()
    km, steps = 0.0, 0
    for i in range(n):
        drive, extra = generate_drive(net, index=i, length_m=length_km * 1000.0)
        write_drive_file(work / "city", i, drive, extra)
        km, steps = km + drive.distance / 1000, steps + drive.n_steps
    wall, cpu = time.perf_counter() - t, _cpu_s() - c
    return {"city_generate_s_per_km": wall / km, "city_generate_cpu_s_per_km": cpu / km, "city_km": km,
            "city_steps": steps, "city_map_load_cpu_s": load_cpu,
            "city_drive_bytes_per_1k_steps": _tree_bytes(work / "city", "*.parquet") / (steps / 1000)}


def full_logs(data_run: Path, work: Path) -> dict[str, float]:
    """Bytes per 1,000 steps of the full run logs (first drive of each data set, both models)."""
    out = work / "full_logs"
    _, index = track_once(data_run, out, "logs=full", "logs.max_drives=1")
    steps = {(r.model, r.drive.replace("/", "__")): r.steps for r in index.itertuples()}
    logged = [p for p in (out / "logs").glob("*/*") if p.is_dir()]
    n = sum(steps.get((p.parent.name, p.name), 0) for p in logged)
    return {kind: _tree_bytes(out / "logs", f"*.{kind}") / (n / 1000) for kind in ("mcap", "rrd")}


def ray_overheads(data_run: Path, work: Path, local_s: float, n_tasks: int,
                  generated: dict[str, bytes] | None = None) -> dict[str, Any]:
    with local_ray_cluster(num_cpus=2, cwd=ROOT) as address:
        try:
            ray = ComputeConf(backend="ray", address=address)
            map_tasks(ray, _noop, None, list(range(20)))  # workers up
            n = 400
            t = time.perf_counter()
            map_tasks(ray, _noop, None, list(range(n)))
            per_task = (time.perf_counter() - t) / n
            loky = ComputeConf(n_jobs=2)
            map_tasks(loky, _noop, None, list(range(20)))
            t = time.perf_counter()
            map_tasks(loky, _noop, None, list(range(n)))
            per_task_local = (time.perf_counter() - t) / n
            track_once(data_run, work / "ray_warm", "compute=ray", f"compute.address={address}")
            ray_s, _ = track_once(data_run, work / "ray", "compute=ray", f"compute.address={address}")
            gen: dict[str, Any] = {}
            if generated is not None:  # the generate drive set on the cluster: its time, and the same bytes
                gen_s, _, gen_bytes = generate_once(work / "gen_ray", "compute=ray", f"compute.address={address}")
                gen = {"generate_ray_s": gen_s, "generate_ray_same_bytes": gen_bytes == generated}
        finally:
            ray_disconnect()
    return {"ray_overhead_per_task_ms": per_task * 1000, "local_overhead_per_task_ms": per_task_local * 1000,
            "track_ray_s": ray_s, "ray_track_overhead_per_task_ms": (ray_s - local_s) / n_tasks * 1000, **gen}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="track runs per setting (best is kept)")
    ap.add_argument("--no-ray", action="store_true", help="skip the Ray cluster measurements")
    ap.add_argument("--generate-only", action="store_true", help="measure the generate stage only")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    if args.generate_only:
        return generate_only(args)
    work = Path(tempfile.mkdtemp(prefix="bench_parallel_"))
    load_before = os.getloadavg()
    try:
        gen = generate_speedup(work, args.repeat)
        gen_bytes = gen.pop("_generate_bytes")
        data_run = work / "data_run"
        run(cfg_of(*REPRODUCE, "stages=[generate]"), data_run)
        n_cores = n_workers(ComputeConf(), 1 << 30)
        best = best_tracks(data_run, work, args.repeat)
        (serial_s, serial_index), (par_s, index) = best["serial"], best["parallel"]
        res: dict[str, Any] = {
            "track_serial_s": serial_s, "track_parallel_s": par_s, "track_parallel_workers": n_cores,
            "track_parallel_speedup": serial_s / par_s, "track_parallel_target": ">= 1.7 on 2 cores",
            # wall over CPU time of the tasks: 1.0 when every task had its core to itself; above 1
            # the machine's other processes took the cores (then the speedup says more about them)
            "task_wall_over_cpu_serial": float(serial_index.seconds.sum() / serial_index.cpu_s.sum()),
            "task_wall_over_cpu_parallel": float(index.seconds.sum() / index.cpu_s.sum()),
        }
        # the speedup had each run had the cores to itself: wall times divided by their contention
        res["track_parallel_speedup_contention_adjusted"] = (
            (serial_s / res["task_wall_over_cpu_serial"]) / (par_s / res["task_wall_over_cpu_parallel"]))
        res["per_drive"] = per_drive_costs(data_run, work / "parallel", index)
        res["per_drive"].update(city_generation(work))
        res["per_drive"]["log_full_bytes_per_1k_steps"] = full_logs(data_run, work)
        res.update(gen)
        if not args.no_ray:
            res.update(ray_overheads(data_run, work, par_s, len(index), gen_bytes))
        res["load_avg_1_5_15_before"] = list(load_before)
        res["load_avg_1_5_15_after"] = list(os.getloadavg())
        res["cpu_count"] = os.cpu_count()
        res["command"] = " ".join(["python", "bench/bench_parallel.py", *sys.argv[1:]])
    finally:
        shutil.rmtree(work, ignore_errors=True)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "parallel.json").write_text(json.dumps(res, indent=2) + "\n")
    bench_path = args.out / "bench.json"
    bench = json.loads(bench_path.read_text()) if bench_path.is_file() else {}
    keys = ["track_serial_s", "track_parallel_s", "track_parallel_workers", "track_parallel_speedup",
            "task_wall_over_cpu_serial", "task_wall_over_cpu_parallel", "track_parallel_speedup_contention_adjusted",
            "ray_overhead_per_task_ms", "local_overhead_per_task_ms", "track_ray_s", "ray_track_overhead_per_task_ms"]
    bench.update({k: res[k] for k in keys + GENERATE_KEYS if k in res})
    bench["track_parallel_load_avg"] = res["load_avg_1_5_15_before"]
    bench_path.write_text(json.dumps(bench, indent=2))
    print(_generate_line(res))
    print(f"track stage, reproduce set ({res['per_drive']['n_tasks']} tasks): 1 process {serial_s:.1f} s, "
          f"{n_cores} workers {par_s:.1f} s -> speedup {res['track_parallel_speedup']:.2f} (target >= 1.7 on 2 cores)")
    print(f"load average before: {', '.join(f'{x:.1f}' for x in load_before)} on {os.cpu_count()} cores; "
          f"task wall/CPU time: 1 process {res['task_wall_over_cpu_serial']:.2f}, "
          f"{n_cores} workers {res['task_wall_over_cpu_parallel']:.2f} (1.0 = a core to itself); "
          f"speedup adjusted for it {res['track_parallel_speedup_contention_adjusted']:.2f}")
    if "ray_overhead_per_task_ms" in res:
        print(f"Ray: {res['ray_overhead_per_task_ms']:.2f} ms per empty task (local workers "
              f"{res['local_overhead_per_task_ms']:.2f} ms); track stage on Ray {res['track_ray_s']:.1f} s, "
              f"{res['ray_track_overhead_per_task_ms']:.0f} ms per task beyond the local run")
    print(json.dumps(res["per_drive"], indent=2))
    print(f"wrote {args.out / 'parallel.json'} and merged into {bench_path}")
    return 0


def _generate_line(res: dict[str, Any]) -> str:
    load = res["generate_parallel_load_avg"]
    return (f"generate stage, {res['generate_drive_set']}: 1 process {res['generate_serial_s']:.1f} s, "
            f"{res['generate_parallel_workers']} workers {res['generate_parallel_s']:.1f} s -> speedup "
            f"{res['generate_parallel_speedup']:.2f} (target >= 1.6 on 2 cores), same bytes: "
            f"{res['generate_same_bytes']}; cores busy on average: {res['generate_serial_cores_busy']:.2f} and "
            f"{res['generate_parallel_cores_busy']:.2f}; "
            f"load average {load[0]:.1f} before, {load[3]:.1f} after, on {os.cpu_count()} cores")


def generate_only(args: argparse.Namespace) -> int:
    """The generate measurement alone, merged into ``parallel.json`` and ``bench.json``."""
    work = Path(tempfile.mkdtemp(prefix="bench_parallel_"))
    try:
        res = generate_speedup(work, args.repeat)
        res.pop("_generate_bytes")
        city = city_generation(work)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    args.out.mkdir(parents=True, exist_ok=True)
    for name, keys in (("parallel.json", list(res)), ("bench.json", GENERATE_KEYS)):
        path = args.out / name
        merged = json.loads(path.read_text()) if path.is_file() else {}
        merged.update({k: res[k] for k in keys if k in res})
        if name == "parallel.json":
            merged.setdefault("per_drive", {}).update(city)
        merged["generate_command"] = " ".join(["python", "bench/bench_parallel.py", *sys.argv[1:]])
        path.write_text(json.dumps(merged, indent=2) + "\n")
    print(_generate_line(res))
    print(json.dumps(city, indent=2))
    print(f"merged into {args.out / 'parallel.json'} and {args.out / 'bench.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
