"""Benchmark of the genetic-algorithm tuner at the paper's settings, with a held-out check.

Runs Algorithm 1 as ``make tune`` does (``experiment=tune``: 24 genomes x 20 generations, the
head-direction ring and then the multiscale sheets, each fitness on ``--steps`` steps), with the
gene ranges of ``--ga`` (``conf/ga/<name>.yaml``: ``paper`` or ``wide``) on the base set
``--base`` (``conf/network/<name>.yaml``), prints the wall time and best fitness per
generation, and compares the tuned multiscale tracker with the untuned defaults on drives
never used for fitness: the paper's Berlin drives (Table I protocol) and KITTI 00, metric: the
paper's ATE/m = (RMSE_x + RMSE_y) / distance. The reference data is read from
``../shared/data`` beside the checkout (the held-out comparison is skipped without it).

Writes ``outputs/bench/ga.json`` (``ga_generation_s`` = mean wall time of one sheet
generation, totals, per-generation records, the held-out comparison) and the tuner's own
outputs under ``outputs/bench/ga/``. With ``--write-conf`` the tuned parameters are also
written to ``conf/network/tuned.yaml``.

Usage::

    python bench/bench_ga.py [--ga paper|wide] [--base tuned|default|authors] [--steps 300] [--seed 0]
                             [--n-jobs N] [--write-conf]

(``--n-jobs``: local worker processes, default every core, as ``compute.n_jobs``.)
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from mcan.errors import ConfigError, NetworkCollapseError
from mcan.io import load_kitti_drive, load_paper_drive, paper_city_files
from mcan.metrics import paper_ate_per_m
from mcan.params import NetworkParams
from mcan.tracker import DEFAULT_RING, DEFAULT_SHEET, Tracker, TrackerConfig
from pipeline.config.schema import Config, register, to_object
from pipeline.run import CONF_DIR
from pipeline.stages.tune import json_safe, load_network_yaml, run_tune

ROOT = Path(__file__).resolve().parents[1]
PAPER_ROOT = ROOT.parent / "shared" / "data" / "csn-paper"
KITTI_00 = ROOT.parent / "shared" / "data" / "kitti" / "poses" / "00.txt"


def tune_config(ga: str, base: str, steps: int, seed: int, n_jobs: int) -> Config:
    """The config ``make tune ARGS='ga=<ga> network=<base> ...'`` composes, for the tune stage alone."""
    from hydra import compose, initialize_config_dir

    register()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose(config_name="config", overrides=[
            "experiment=tune", f"ga={ga}", f"network={base}", f"ga.steps={steps}", f"seed={seed}",
            f"compute.n_jobs={n_jobs}", "ga.resume=false", "stages=[tune]", "tracking=off"])
    return to_object(cfg)


def held_out(sheet: NetworkParams, ring: NetworkParams) -> dict[str, Any]:
    """ATE/m of the multiscale tracker with these parameters on Berlin and KITTI 00."""
    cfg = TrackerConfig.multiscale(sheet=sheet, ring=ring)
    drives = [load_paper_drive(p) for p in paper_city_files(PAPER_ROOT, "Berlin")] if PAPER_ROOT.is_dir() else []
    out: dict[str, Any] = {"berlin": {}, "kitti": {}}
    for name, group in (("berlin", drives), ("kitti", [load_kitti_drive(KITTI_00)] if KITTI_00.is_file() else [])):
        for d in group:
            try:
                tr = Tracker(cfg, x0=float(d.x[0]), y0=float(d.y[0]), heading0=float(d.heading[0]))
                res = tr.run(d.v, d.w)
                err = paper_ate_per_m(d.xy, res.xy, d.distance)
            except (NetworkCollapseError, ConfigError) as exc:  # collapsed, or refused when built
                print(f"{name} {d.name}: {exc}")
                err = math.inf
            out[name][d.name] = err
    for name in ("berlin", "kitti"):
        vals = np.array(list(out[name].values()), dtype=float)
        out[f"{name}_mean"] = float(vals.mean()) if vals.size else None
        out[f"{name}_std"] = float(vals.std()) if vals.size else None
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ga", default="paper", help="gene ranges: conf/ga/<name>.yaml (paper or wide)")
    ap.add_argument("--base", default="tuned", help="base parameters: conf/network/<name>.yaml")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n-jobs", type=int, default=-1)
    ap.add_argument("--out", type=Path, default=ROOT / "outputs" / "bench")
    ap.add_argument("--write-conf", action="store_true", help="also write conf/network/tuned.yaml")
    args = ap.parse_args()
    command = shlex.join(["python", "bench/bench_ga.py", *sys.argv[1:]])
    cfg = tune_config(args.ga, args.base, args.steps, args.seed, args.n_jobs)
    tune_dir = args.out / "ga"
    t0 = time.perf_counter()
    res = run_tune(cfg, tune_dir, command=command)
    total = time.perf_counter() - t0
    for t in ("ring", "sheet"):
        print(f"--- {t}: {len(res['history'][t])} generations")
        for h in res["history"][t]:
            print(
                f"  gen {h['generation'] + 1:2d}  best {h['best']:12.5g}  mean {h['mean']:12.5g}  "
                f"collapsed {h['n_collapsed']:2d}  {h['wall_s']:6.2f} s"
            )
    sheet_walls = [h["wall_s"] for h in res["history"]["sheet"]]
    ring_walls = [h["wall_s"] for h in res["history"]["ring"]]
    print(f"total tuning wall time {total:.1f} s (ring {sum(ring_walls):.1f} s, sheets {sum(sheet_walls):.1f} s)")

    tuned_sheet, tuned_ring = load_network_yaml(Path(res["files"]["network"]))
    t1 = time.perf_counter()
    cmp = {"default": held_out(DEFAULT_SHEET, DEFAULT_RING), "tuned": held_out(tuned_sheet, tuned_ring)}
    held_s = time.perf_counter() - t1
    for k in ("default", "tuned"):
        if cmp[k]["berlin_mean"] is None or cmp[k]["kitti_mean"] is None:
            print(f"held-out ATE/m {k}: skipped, the reference data is not at {PAPER_ROOT.parent}")
            continue
        print(
            f"held-out ATE/m {k:8s}: Berlin {cmp[k]['berlin_mean']:.6f} +- {cmp[k]['berlin_std']:.6f} "
            f"(18 paths), KITTI 00 {cmp[k]['kitti_mean']:.6f}"
        )
    report = {
        "ga_generation_s": float(np.mean(sheet_walls)),
        "ring_generation_s": float(np.mean(ring_walls)),
        "total_s": total,
        "ring_total_s": float(sum(ring_walls)),
        "sheet_total_s": float(sum(sheet_walls)),
        "held_out_eval_s": held_s,
        "command": command,
        "settings": json.loads((tune_dir / "ga_settings.json").read_text())["settings"],
        "best_fitness": res["best_fitness"],
        "history": {t: [{k: v for k, v in h.items()} for h in res["history"][t]] for t in ("ring", "sheet")},
        "tuned": {"sheet": tuned_sheet.to_dict(), "ring": tuned_ring.to_dict()},
        "default": {"sheet": DEFAULT_SHEET.to_dict(), "ring": DEFAULT_RING.to_dict()},
        "held_out_ate_per_m": cmp,
        "tuned_beats_default": {
            k: cmp["tuned"][f"{k}_mean"] < cmp["default"][f"{k}_mean"] if cmp["tuned"][f"{k}_mean"] is not None
            else None for k in ("berlin", "kitti")
        },
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "ga.json").write_text(json.dumps(json_safe(report), indent=2) + "\n")
    print(f"wrote {args.out / 'ga.json'}")
    if args.write_conf:
        conf = ROOT / "conf" / "network" / "tuned.yaml"
        conf.parent.mkdir(parents=True, exist_ok=True)
        conf.write_text(Path(res["files"]["network"]).read_text())
        print(f"wrote {conf}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
