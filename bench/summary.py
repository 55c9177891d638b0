"""Merge the benchmark outputs into ``outputs/bench/bench.json`` and print one summary table.

``make bench`` runs ``bench_core.py`` (tracker), ``bench_csn.py`` (simulator),
``bench_logging.py`` (MCAP/Rerun), ``bench_pb.py`` (the MCAP encoders against protobuf),
``bench_ga.py`` (genetic algorithm) and ``bench_parallel.py`` (generate and track stages on every
core and on Ray), then this script.
"""

from __future__ import annotations

import json
from pathlib import Path

OUT = Path(__file__).resolve().parents[1] / "outputs" / "bench"


def _load(name: str) -> dict:
    path = OUT / name
    return json.loads(path.read_text()) if path.is_file() else {}


def _load_avg(bench: dict, key: str = "track_parallel_load_avg") -> str:
    load = bench.get(key)
    return "?" if not load else f"{load[0]:.1f}"


def main() -> int:
    bench = _load("bench.json")
    ga, csn, logs, par = _load("ga.json"), _load("csn.json"), _load("logging.json"), _load("parallel.json")
    if ga:
        bench["ga_generation_s"] = ga.get("ga_generation_s")
        bench["ga_ring_generation_s"] = ga.get("ring_generation_s")
        bench["ga_paper_settings_total_s"] = ga.get("total_s")
        bench["ga_held_out_ate_per_m"] = ga.get("held_out_ate_per_m")
    if csn:
        bench["csn_generate_10km_first_s"] = csn.get("generate_10km_first_s")
        bench["csn_load_network_s"] = csn.get("load_network_s")
    if logs:
        cases = logs.get("cases", {})
        bench["logging_cases"] = cases
        bench["logging_total_full_mb"] = logs.get("total_full_mb")
    for key in ("track_serial_s", "track_parallel_s", "track_parallel_workers", "track_parallel_speedup",
                "ray_overhead_per_task_ms", "local_overhead_per_task_ms", "track_ray_s",
                "ray_track_overhead_per_task_ms", "generate_serial_s", "generate_parallel_s",
                "generate_parallel_workers", "generate_parallel_speedup", "generate_same_bytes",
                "generate_parallel_load_avg", "generate_ray_s", "generate_ray_same_bytes"):
        if key in par:
            bench[key] = par[key]
    if par:
        bench["track_parallel_load_avg"] = par.get("load_avg_1_5_15_before")
    (OUT / "bench.json").write_text(json.dumps(bench, indent=2))
    print(f"machine: {bench.get('machine', '?')}")
    rows = [
        ("multiscale steps/s, KITTI 00", bench.get("multiscale_steps_per_s"), "target >= 10,000"),
        ("single-scale steps/s, KITTI 00", bench.get("singlescale_steps_per_s"), "target >= 5,000"),
        ("sheet update N=100 (us)", bench.get("sheet_update_us_n100"), ""),
        ("time per step N=400 / N=100", bench.get("n400_over_n100"), "target <= 1.5"),
        ("peak RSS KITTI 00 run (MB)", bench.get("peak_rss_mb"), "target < 300"),
        ("GA sheet generation (s, 24 genomes)", bench.get("ga_generation_s"), ""),
        ("GA paper settings, ring + sheets (s)", bench.get("ga_paper_settings_total_s"), "target < 120"),
        ("CSN 10 km drive incl. map load (s)", (bench.get("csn_generate_10km_first_s") or 0)
         + (bench.get("csn_load_network_s") or 0) if csn else None, "target < 5"),
        ("run logs, KITTI 00 full, MB", bench.get("logging_total_full_mb"), "target < 100"),
        ("track stage speedup, every core / 1 process", bench.get("track_parallel_speedup"),
         f"target >= 1.7 on 2 cores (load {_load_avg(bench)})"),
        ("generate stage speedup, every core / 1 process", bench.get("generate_parallel_speedup"),
         f"target >= 1.6 on 2 cores (load {_load_avg(bench, 'generate_parallel_load_avg')})"),
        ("Ray overhead per empty task (ms)", bench.get("ray_overhead_per_task_ms"), ""),
    ]
    for label, val, note in rows:
        shown = "n/a" if val is None else (f"{val:,.2f}" if isinstance(val, float) else str(val))
        print(f"  {label:<42}{shown:>14}   {note}")
    print(f"wrote {OUT / 'bench.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
