"""Cost of the run logs on KITTI 00 (multiscale tracker): time against logging off, file sizes.

Usage: ``python bench/bench_logging.py [--repeats 3] [--snapshot-every 10]``. Prints a table and
writes ``outputs/bench/logging.json``. Times are the best of ``--repeats`` runs (this is a
shared 2-core machine; the spread is printed too).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from mcan.io import load_kitti_drive
from mcan.tracker import Tracker, TrackerConfig
from pipeline.logs import LogSettings, track_with_logs
from pipeline.logs.mcap_sink import McapSink
from pipeline.logs.rerun_sink import RerunSink

ROOT = Path(__file__).resolve().parents[1]
KITTI = ROOT.parent / "shared" / "data" / "kitti" / "poses" / "00.txt"
OUT = ROOT / "outputs" / "bench"
TARGET_RATIO = 1.5
TARGET_MB = 100.0


def pipeline_run_s(level: str, repeats: int = 2) -> float:
    """Wall time of a whole pipeline run on KITTI 00 (multiscale) with ``logs=<level>``."""
    import subprocess
    import tempfile

    best = float("inf")
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as tmp:
            cmd = [sys.executable, "-m", "pipeline", "data=kitti", "data.kitti_sequences=[0]", "model=multiscale",
                   f"logs={level}", "report.figures=false", "progress=false", f"hydra.run.dir={tmp}"]
            t = time.perf_counter()
            subprocess.run(cmd, cwd=Path(__file__).resolve().parents[1], check=True, capture_output=True)
            best = min(best, time.perf_counter() - t)
    return best


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--snapshot-every", type=int, default=10)
    args = ap.parse_args()
    if not KITTI.is_file():
        print(f"bench_logging: SKIPPED - KITTI 00 poses not found at {KITTI}")
        return 0
    drive = load_kitti_drive(KITTI)
    tracker = Tracker(TrackerConfig.multiscale(), x0=drive.x[0], y0=drive.y[0], heading0=drive.heading[0])
    k = args.snapshot_every
    work = OUT / "logging_files"
    cases = {
        "off": dict(settings=LogSettings(level="off")),
        "light (mcap + rrd)": dict(settings=LogSettings(level="light", snapshot_every=k)),
        "full (mcap + rrd)": dict(settings=LogSettings(level="full", snapshot_every=k)),
        "full, mcap only (zstd)": dict(settings=LogSettings(level="full", snapshot_every=k, rerun=False)),
        "full, mcap only (lz4)": dict(
            settings=LogSettings(level="full", snapshot_every=k, rerun=False, compression="lz4")
        ),
        "full, rrd only": dict(settings=LogSettings(level="full", snapshot_every=k, mcap=False)),
    }
    # warm-up (imports, numba cache, first file creation)
    tracker.reset(x0=drive.x[0], y0=drive.y[0], heading0=drive.heading[0])
    track_with_logs(tracker, drive, work / "warmup", LogSettings(snapshot_every=k), run_meta={"seed": 0})
    rows: dict[str, dict[str, float]] = {}
    for name, kw in cases.items():
        out = work / name.split(" ")[0].replace(",", "") / str(len(rows))
        times = []
        for _ in range(max(1, args.repeats)):
            tracker.reset(x0=drive.x[0], y0=drive.y[0], heading0=drive.heading[0])
            t0 = time.perf_counter()
            track_with_logs(tracker, drive, out, kw["settings"], run_meta={"seed": 0})
            times.append(time.perf_counter() - t0)
        mcap = out / "run.mcap"
        rrd = out / "run.rrd"
        rows[name] = {
            "best_s": min(times),
            "median_s": float(np.median(times)),
            "worst_s": max(times),
            "mcap_mb": mcap.stat().st_size / 1e6 if mcap.exists() else 0.0,
            "rrd_mb": rrd.stat().st_size / 1e6 if rrd.exists() else 0.0,
        }
    base = rows["off"]["best_s"]
    for r in rows.values():
        r["ratio"] = r["best_s"] / base
        r["overhead_s"] = r["best_s"] - base
    n_steps = drive.n_steps
    n_snap = n_steps // k + 1 + (n_steps % k != 0)
    n_maps = n_snap * len(tracker.config.scales)
    per_step_msgs = 4 * n_steps + 3
    light = rows["light (mcap + rrd)"]
    full = rows["full (mcap + rrd)"]
    mcap_full = rows["full, mcap only (zstd)"]
    costs = {
        "per_step_messages_mcap": per_step_msgs,
        "activity_maps": n_maps,
        "ring_snapshots": n_snap,
        "light_overhead_us_per_step": light["overhead_s"] / n_steps * 1e6,
        "full_minus_light_us_per_snapshot": (full["best_s"] - light["best_s"]) / n_snap * 1e6,
        "mcap_full_overhead_us_per_message": mcap_full["overhead_s"] / (per_step_msgs + n_maps + n_snap) * 1e6,
    }
    print(f"KITTI 00: {n_steps} steps, snapshot every {k} steps ({n_snap} snapshots, {n_maps} maps)")
    print(f"{'case':28s} {'best s':>8s} {'median':>8s} {'ratio':>6s} {'+s':>7s} {'mcap MB':>8s} {'rrd MB':>7s}")
    for name, r in rows.items():
        print(
            f"{name:28s} {r['best_s']:8.3f} {r['median_s']:8.3f} {r['ratio']:6.2f} {r['overhead_s']:7.3f} "
            f"{r['mcap_mb']:8.2f} {r['rrd_mb']:7.2f}"
        )
    for key, val in costs.items():
        print(f"  {key}: {val:.1f}")
    run_off, run_full = pipeline_run_s("off"), pipeline_run_s("full")
    run_ratio = run_full / run_off
    print(f"whole KITTI 00 pipeline run (python -m pipeline data=kitti, multiscale, best of 2): "
          f"logs=off {run_off:.2f} s, logs=full {run_full:.2f} s, ratio {run_ratio:.2f}")
    total_mb = full["mcap_mb"] + full["rrd_mb"]
    ok_ratio = full["ratio"] <= TARGET_RATIO
    ok_size = total_mb < TARGET_MB
    print(
        f"target ratio <= {TARGET_RATIO}: tracker loop {'met' if ok_ratio else 'NOT met'} ({full['ratio']:.2f}), "
        f"whole run {'met' if run_ratio <= TARGET_RATIO else 'NOT met'} ({run_ratio:.2f}); "
        f"size < {TARGET_MB:.0f} MB: {'met' if ok_size else 'NOT met'} ({total_mb:.1f} MB)"
    )
    OUT.mkdir(parents=True, exist_ok=True)
    report = {
        "drive": "kitti/00",
        "n_steps": n_steps,
        "snapshot_every": k,
        "repeats": args.repeats,
        "cases": rows,
        "costs": costs,
        "total_full_mb": total_mb,
        "pipeline_run_s": {"off": run_off, "full": run_full, "ratio": run_ratio},
        "targets": {"ratio": TARGET_RATIO, "ratio_met": ok_ratio, "size_mb": TARGET_MB, "size_met": ok_size},
        "sinks": [McapSink.__name__, RerunSink.__name__],
    }
    (OUT / "logging.json").write_text(json.dumps(report, indent=2))
    print(f"wrote {OUT / 'logging.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
