"""Accuracy against speed of network parameter sets (the figure of docs/tuning.md).

For every ``conf/network/<name>.yaml`` given (default: every preset but the authors', whose
dynamics need ``model.dynamics=reference``) and the paper's architecture (four 100 x 100
sheets, a 360-neuron ring, gain compensation):

* speed: CPU time of :meth:`Tracker.run` on KITTI 00 relative to ``network=default``, measured
  side by side in this process (interleaved repeats, median ratio: bench/bench_core.py);
* accuracy: the multiscale paper ATE/m of every Table I drive found in ``../shared/data``
  (the paper's protocol for the cities, KITTI odometry), its worst drive and the row means.

Writes ``outputs/bench/speed_accuracy.json`` and ``docs/figures/speed_accuracy.png``. Skips (exit 0)
without the reference data.

Usage::

    python bench/speed_accuracy.py [--sets default tuned fast] [--repeats 7]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_core import KITTI, ROOT, machine, network_tracker, side_by_side_speed

from mcan.io import load_kitti_drive, load_paper_drive, paper_city_files
from mcan.io.paper import path_index
from mcan.metrics import paper_ate_per_m

SHARED = ROOT.parent / "shared" / "data"
#: Table I: paths per city (the paper's protocol) and KITTI 00-10.
TABLE1_PATHS = {"Berlin": 18, "Tokyo": 4, "Brisbane": 7, "NewYork": 7}
OUT = ROOT / "outputs" / "bench" / "speed_accuracy.json"
FIGURE = ROOT / "docs" / "figures" / "speed_accuracy.png"


def table1_drives() -> dict[str, list]:
    """The Table I drives found under ``../shared/data``, per row."""
    rows = {c: [load_paper_drive(f) for f in paper_city_files(SHARED / "csn-paper", c) if path_index(f) < n]
            for c, n in TABLE1_PATHS.items()}
    rows["kitti"] = [load_kitti_drive(f) for f in sorted((SHARED / "kitti" / "poses").glob("*.txt"))[:11]]
    return {k: v for k, v in rows.items() if v}


def table1_errors(name: str, rows: dict[str, list]) -> dict[str, float]:
    """Multiscale paper ATE/m per drive (``<drive name>``) of parameter set ``name``."""
    errs: dict[str, float] = {}
    tr = network_tracker(name, next(iter(rows.values()))[0])  # one tracker, reset to each drive's start
    for drives in rows.values():
        for d in drives:
            tr.reset(x0=float(d.x[0]), y0=float(d.y[0]), heading0=float(d.heading[0]))
            errs[d.name] = paper_ate_per_m(d.xy, tr.run(d.v, d.w).xy, d.distance)
    return errs


def figure(results: dict[str, dict], path: Path) -> None:
    """Worst-drive and mean ATE/m against speed relative to network=default."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.0, 4.0))
    for name, r in results.items():
        ax.scatter(r["speed_vs_default"], r["worst_drive_ate_per_m"], marker="o", color="C3")
        ax.scatter(r["speed_vs_default"], r["mean_ate_per_m"], marker="s", color="C0")
        ax.annotate(name, (r["speed_vs_default"], r["worst_drive_ate_per_m"]), textcoords="offset points",
                    xytext=(5, 4), fontsize=8)
    ax.scatter([], [], marker="o", color="C3", label="worst Table I drive")
    ax.scatter([], [], marker="s", color="C0", label="mean over Table I drives")
    ax.axhline(2.5e-4, color="0.5", lw=0.8, ls="--", label="bound 0.00025 ATE/m")
    ax.axvline(0.9, color="0.5", lw=0.8, ls=":", label="speed bound 0.9x default")
    ax.set_yscale("log")
    ax.set_xlabel("tracking speed relative to network=default (KITTI 00, CPU time)")
    ax.set_ylabel("multiscale paper ATE/m")
    ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sets", nargs="+", default=None, help="conf/network/<name>.yaml presets")
    p.add_argument("--repeats", type=int, default=7)
    args = p.parse_args(argv)
    if not KITTI.is_file():
        print(f"skipped: KITTI poses not found at {KITTI} (the ../shared/data folder is absent)")
        return 0
    names = args.sets or sorted(f.stem for f in (ROOT / "conf" / "network").glob("*.yaml") if f.stem != "authors")
    d = load_kitti_drive(KITTI)
    rows = table1_drives()
    results: dict[str, dict] = {}
    for name in names:
        speed = 1.0 if name == "default" else side_by_side_speed(d, (name, "default"), args.repeats)["ratio"]
        errs = table1_errors(name, rows)
        worst = max(errs, key=errs.__getitem__)
        results[name] = {
            "speed_vs_default": speed, "worst_drive": worst, "worst_drive_ate_per_m": errs[worst],
            "mean_ate_per_m": float(np.mean(list(errs.values()))),
            "row_means": {k: float(np.mean([errs[x.name] for x in v])) for k, v in rows.items()},
            "drives": errs,
        }
        print(f"{name:<14} speed {speed:5.2f}x default   worst {worst} {errs[worst]:.6f}   "
              + "  ".join(f"{k} {m:.6f}" for k, m in results[name]["row_means"].items()), flush=True)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps({"machine": machine(), "speed_drive": "kitti/00", "results": results}, indent=2) + "\n")
    figure(results, FIGURE)
    print(f"wrote {OUT} and {FIGURE}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
