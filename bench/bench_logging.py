"""Cost of the run logs on KITTI 00 (multiscale tracker): time against logging off, file sizes.

Usage: ``python bench/bench_logging.py [--repeats 11] [--snapshot-every 10]``.

The tracker is the one the pipeline ships: the ``multi`` model of the default configuration
(``conf/config.yaml``: ``model=both``, ``network=tuned``), built as the track stage builds it
(:func:`pipeline.config.networks.tracker_configs`). The measure is the tracker loop with logs over the
tracker alone (``tracker.run`` on the whole drive), snapshot every 10 steps: ``full`` (MCAP +
``.rrd``, activity snapshots) and
``light`` (MCAP + ``.rrd``, no activity), and the driver with a sink that writes nothing
(``no sink``: what is left at the level without any file). Each case is timed ``--repeats`` times, the cases
interleaved, and the best time is kept (a shared 2-core machine; the median is printed too);
``paired`` is the median over the repeats of each one's time over the tracker alone's in the same
round (``logging_overhead_*_paired``), which the machine's changes of speed move less.
The sinks write in processes of their own (one per file) while the tracker tracks, so the wall time counts
what the second core hides; the CPU time of both processes (all threads: the writer, Rerun's
encoder) is reported beside it as ``cpu ratio``. ``logging_busy_core_slowdown`` says how far the second core
is a core of its own: the tracker's time while another process keeps a core busy, over its time
alone (where it is well above 1 the sinks' work adds to the wall time nearly in full).
Writes ``outputs/bench/logging.json`` and merges ``logging_overhead_full``,
``logging_overhead_light`` and the file sizes into ``outputs/bench/bench.json`` (other keys
are kept).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from mcan.io import load_kitti_drive
from mcan.tracker import Tracker, TrackerConfig
from pipeline.config.networks import tracker_configs
from pipeline.config.schema import register, to_object
from pipeline.logs import LogSettings, track_with_logs
from pipeline.run import CONF_DIR

ROOT = Path(__file__).resolve().parents[1]
KITTI = ROOT.parent / "shared" / "data" / "kitti" / "poses" / "00.txt"
OUT = ROOT / "outputs" / "bench"
TARGETS = {"full": 1.5, "light": 1.2}


def _cases(k: int) -> dict[str, LogSettings | None]:
    return {
        "off": None,
        "light": LogSettings(level="light", snapshot_every=k),
        "full": LogSettings(level="full", snapshot_every=k),
        "light, mcap only": LogSettings(level="light", snapshot_every=k, rerun=False),
        "light, rrd only": LogSettings(level="light", snapshot_every=k, mcap=False),
        "full, mcap only": LogSettings(level="full", snapshot_every=k, rerun=False),
        "full, mcap only, lz4": LogSettings(level="full", snapshot_every=k, rerun=False, compression="lz4"),
        "full, rrd only": LogSettings(level="full", snapshot_every=k, mcap=False),
        "light, no sink": LogSettings(level="light", snapshot_every=k),
        "full, no sink": LogSettings(level="full", snapshot_every=k),
    }


class NoSink:
    """A sink that writes nothing: the ``no sink`` cases time the driver alone (the tracker
    called block by block, the blocks and snapshots it records), without any file."""

    def on_start(self, meta: Any, drive: Any) -> None:
        pass

    def on_steps(self, block: Any) -> None:
        pass

    def on_finish(self, result: Any, error: Any = None) -> None:
        pass


def shipped_tracker() -> tuple[TrackerConfig, str]:
    """The ``multi`` tracker of the default configuration, and the network file it comes from."""
    from hydra import compose, initialize_config_dir

    register()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        choice = compose(config_name="config", return_hydra_config=True).hydra.runtime.choices.network
        cfg = to_object(compose(config_name="config"))
    return tracker_configs(cfg, cfg.network)["multi"], cfg.network.file or f"conf/network/{choice}.yaml"


def _size_mb(path: Path) -> float:
    return path.stat().st_size / 1e6 if path.is_file() else 0.0


def mcap_topics(path: Path) -> dict[str, dict[str, float]]:
    """Messages and their bytes before compression (MB) per topic of an MCAP file, read back."""
    from mcap.reader import make_reader

    out: dict[str, dict[str, float]] = {}
    with path.open("rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            row = out.setdefault(channel.topic, {"messages": 0, "mb": 0.0})
            row["messages"] += 1
            row["mb"] += len(message.data) / 1e6
    return dict(sorted(out.items(), key=lambda kv: -kv[1]["mb"]))


def writer_cpu() -> float:
    """CPU time (s, all threads) of the writer processes this process keeps
    (:mod:`pipeline.logs.writer_process`), so far."""
    import psutil

    from pipeline.logs import writer_process

    total = 0.0
    for pid in writer_process.idle_pids():
        try:
            t = psutil.Process(pid).cpu_times()
        except psutil.NoSuchProcess:
            continue
        total += t.user + t.system
    return total


def measure(repeats: int, k: int, config: TrackerConfig) -> dict[str, dict[str, float]]:
    """Best/median time and file sizes per case."""
    drive = load_kitti_drive(KITTI)
    tracker = Tracker(config, x0=drive.x[0], y0=drive.y[0], heading0=drive.heading[0])
    cases = _cases(k)
    work = OUT / "logging_files"

    def once(name: str, settings: LogSettings | None) -> tuple[float, float]:
        tracker.reset(x0=drive.x[0], y0=drive.y[0], heading0=drive.heading[0])
        t0, c0, w0 = time.perf_counter(), time.process_time(), writer_cpu()
        if settings is None:
            tracker.run(drive.v, drive.w)
        else:
            track_with_logs(tracker, drive, work / name.replace(", ", "_").replace(" ", "_"), settings,
                            run_meta={"seed": 0, "model": "multi"},
                            sinks=[NoSink()] if name.endswith("no sink") else None)
        return time.perf_counter() - t0, time.process_time() - c0 + writer_cpu() - w0

    for name, settings in cases.items():  # warm-up: imports, compiled code, first files
        once(name, settings)
    times: dict[str, list[float]] = {name: [] for name in cases}
    cpu: dict[str, list[float]] = {name: [] for name in cases}
    for _ in range(max(1, repeats)):
        for name, settings in cases.items():
            wall, proc = once(name, settings)
            times[name].append(wall)
            cpu[name].append(proc)
    rows: dict[str, dict[str, float]] = {}
    for name in cases:
        folder = work / name.replace(", ", "_").replace(" ", "_")
        rows[name] = {"best_s": min(times[name]), "median_s": float(np.median(times[name])),
                      "cpu_best_s": min(cpu[name]),
                      "mcap_mb": _size_mb(folder / "run.mcap"), "rrd_mb": _size_mb(folder / "run.rrd")}
    base = rows["off"]["best_s"]
    cpu_base = rows["off"]["cpu_best_s"]
    for name, r in rows.items():
        r["ratio"] = r["best_s"] / base
        r["cpu_ratio"] = r["cpu_best_s"] / cpu_base
        r["overhead_ms"] = (r["best_s"] - base) * 1e3
        # each repeat over the tracker alone of the same round (a second or so before): the machine's
        # speed, which changes for seconds at a time, is then about the same in both
        r["paired_median"] = float(np.median(np.array(times[name]) / np.array(times["off"])))
    rows["off"]["n_steps"] = float(drive.n_steps)
    return rows


def busy_core_slowdown(config: TrackerConfig, repeats: int) -> float:
    """The tracker's best time while another process keeps a core busy (a pure-Python loop),
    over its best time alone: how much the machine's second core is a core of its own. The
    sinks write beside the tracker, so on a machine where this is well above 1 their work adds
    to the wall time nearly in full."""
    import subprocess

    drive = load_kitti_drive(KITTI)
    tracker = Tracker(config, x0=drive.x[0], y0=drive.y[0], heading0=drive.heading[0])

    def best() -> float:
        times = []
        for _ in range(max(1, repeats)):
            tracker.reset(x0=drive.x[0], y0=drive.y[0], heading0=drive.heading[0])
            t0 = time.perf_counter()
            tracker.run(drive.v, drive.w)
            times.append(time.perf_counter() - t0)
        return min(times)

    alone = best()
    spinner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.3)
        busy = best()
    finally:
        spinner.kill()  # by its PID
        spinner.wait()
    return busy / alone


def merge_bench(keys: dict[str, Any]) -> None:
    """Merge ``keys`` into ``outputs/bench/bench.json``, keeping every other key."""
    path = OUT / "bench.json"
    bench = json.loads(path.read_text()) if path.is_file() else {}
    bench.update(keys)
    path.write_text(json.dumps(bench, indent=2))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=11)
    ap.add_argument("--snapshot-every", type=int, default=10)
    args = ap.parse_args()
    if not KITTI.is_file():
        print(f"bench_logging: SKIPPED - KITTI 00 poses not found at {KITTI}")
        return 0
    config, network = shipped_tracker()
    load_before = os.getloadavg()
    rows = measure(args.repeats, args.snapshot_every, config)
    load = [round(x, 2) for x in (*load_before, *os.getloadavg())]
    slowdown = busy_core_slowdown(config, args.repeats)
    n = int(rows["off"]["n_steps"])
    print(f"KITTI 00: {n} steps, shipped multiscale tracker ({network}), snapshot every {args.snapshot_every} steps, "
          f"best of {args.repeats}; "
          f"load average (1, 5, 15 min) before {load[:3]}, after {load[3:]} on {os.cpu_count()} cores")
    print(f"{'case':24s} {'best ms':>8s} {'median':>8s} {'ratio':>6s} {'paired':>6s} {'+ms':>7s} {'cpu ratio':>9s} "
          f"{'mcap MB':>8s} {'rrd MB':>7s}")
    for name, r in rows.items():
        print(f"{name:24s} {r['best_s'] * 1e3:8.1f} {r['median_s'] * 1e3:8.1f} {r['ratio']:6.2f} "
              f"{r['paired_median']:6.2f} {r['overhead_ms']:7.1f} {r['cpu_ratio']:9.2f} {r['mcap_mb']:8.2f} "
              f"{r['rrd_mb']:7.2f}")
    keys = {
        "logging_overhead_full": rows["full"]["ratio"],
        "logging_overhead_light": rows["light"]["ratio"],
        "logging_overhead_full_paired": rows["full"]["paired_median"],
        "logging_overhead_light_paired": rows["light"]["paired_median"],
        "logging_overhead_full_cpu": rows["full"]["cpu_ratio"],
        "logging_overhead_light_cpu": rows["light"]["cpu_ratio"],
        "logging_full_mcap_mb": rows["full"]["mcap_mb"],
        "logging_full_rrd_mb": rows["full"]["rrd_mb"],
        "logging_light_mcap_mb": rows["light"]["mcap_mb"],
        "logging_light_rrd_mb": rows["light"]["rrd_mb"],
        "logging_tracker_alone_ms": rows["off"]["best_s"] * 1e3,
        "logging_driver_only_full": rows["full, no sink"]["ratio"],
        "logging_driver_only_light": rows["light, no sink"]["ratio"],
        "logging_snapshot_every": args.snapshot_every,
        "logging_busy_core_slowdown": slowdown,
    }
    print(f"tracker with the other core busy: {slowdown:.2f} x its time alone (1.00 = a second core of its own)")
    for level, target in TARGETS.items():
        got = rows[level]["ratio"]
        print(f"logging_overhead_{level} = {got:.2f} (target <= {target}: {'met' if got <= target else 'NOT met'})")
    OUT.mkdir(parents=True, exist_ok=True)
    topics = mcap_topics(OUT / "logging_files" / "full" / "run.mcap")
    print("full run.mcap, per topic (messages, MB before compression): "
          + ", ".join(f"{t} {int(r['messages'])} {r['mb']:.2f}" for t, r in topics.items()))
    report = {"drive": "kitti/00", "n_steps": n, "network": network, "snapshot_every": args.snapshot_every,
              "repeats": args.repeats, "full_mcap_topics": topics,
              "load_average_before": load[:3], "load_average_after": load[3:], "cpu_count": os.cpu_count(),
              "cases": rows, "total_full_mb": rows["full"]["mcap_mb"] + rows["full"]["rrd_mb"], **keys}
    (OUT / "logging.json").write_text(json.dumps(report, indent=2))
    merge_bench(keys)
    print(f"wrote {OUT / 'logging.json'} and merged {len(keys)} keys into {OUT / 'bench.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
