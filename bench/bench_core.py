"""Core benchmark: tracker steps/s on KITTI 00, sheet update cost vs N, peak memory.

Run with ``make bench`` (or ``.venv/bin/python bench/bench_core.py``). Every compiled figure is
printed beside the plain-numpy reference measured in the same run. Results go to
``outputs/bench/bench.json``. One core: numba runs single-threaded here.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np

from mcan.errors import ConfigError, NetworkCollapseError
from mcan.io import load_kitti_drive
from mcan.metrics import paper_ate_per_m
from mcan.network import bbox_of, excitation_kernel, sheet_iterate_full, sheet_iterate_local
from mcan.reference import run_reference
from mcan.tracker import Tracker, TrackerConfig

ROOT = Path(__file__).resolve().parents[1]
KITTI = ROOT.parent / "shared" / "data" / "kitti" / "poses" / "00.txt"
OUT = ROOT / "outputs" / "bench" / "bench.json"


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with Path("/proc/cpuinfo").open() as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, {platform.system()}"


def best_of(fn, repeat: int = 5) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def sheet_update_us(n: int, *, full: bool, repeat: int = 2000) -> float:
    cfg = TrackerConfig(scales=(1.0,), size=n)
    p = cfg.sheet
    tr = Tracker(cfg)
    x = tr.sheet_activity[0]
    bb = bbox_of(x)
    k = excitation_kernel(p.excitation_radius)
    work = np.zeros((4, n, n))
    if full:
        reps = max(20, repeat // 50)
        t = time.perf_counter()
        for _ in range(reps):
            x = sheet_iterate_full(x, 0.3, 0.2, p)
        return (time.perf_counter() - t) / reps * 1e6
    sheet_iterate_local(x, bb, 0.3, 0.2, p.gamma, p.phi, k, k, work)

    def block() -> None:
        for _ in range(repeat):
            sheet_iterate_local(x, bb, 0.3, 0.2, p.gamma, p.phi, k, k, work)

    return best_of(block) / repeat * 1e6


def ga_generation_s(*, numpy_reference: bool, population: int = 24, steps: int = 300) -> float:
    """Wall time of one GA generation's fitness evaluations (sheets, multiscale), one process.

    ``numpy_reference`` runs the same fitness with the plain-numpy tracker
    (:func:`mcan.reference.run_reference`); both build their trackers (gain calibration) alike.
    """
    from mcan.drive import integrate
    from mcan.fitness import draw_velocities, params_from_genome
    from mcan.ga import PAPER_GENES, init_population
    from mcan.tracker import DEFAULT_RING, DEFAULT_SHEET

    rng = np.random.default_rng(0)
    v, w = draw_velocities(rng, steps)
    gx, gy, _ = integrate(v, w)
    names = [g.name for g in PAPER_GENES]
    pop = init_population(PAPER_GENES, population, rng)
    t = time.perf_counter()
    for genome in pop:
        params = params_from_genome(dict(zip(names, genome, strict=True)), DEFAULT_SHEET)
        try:
            tr = Tracker(TrackerConfig.multiscale(sheet=params, ring=DEFAULT_RING))
            res = run_reference(tr, v, w) if numpy_reference else tr.run(v, w)
            float(np.sum(np.abs(res.x - gx) + np.abs(res.y - gy)))
        except (NetworkCollapseError, ConfigError):  # a collapsing genome scores worst, as in the GA
            pass
    return time.perf_counter() - t


def peak_rss_mb() -> float:
    """Peak RSS of a fresh process that tracks KITTI 00 with the multiscale tracker, logging off."""
    code = (
        "import resource, numpy as np\n"
        "from mcan.io import load_kitti_drive\n"
        "from mcan.tracker import Tracker, TrackerConfig\n"
        f"d = load_kitti_drive({str(KITTI)!r})\n"
        "t = Tracker(TrackerConfig.multiscale(), x0=d.x[0], y0=d.y[0], heading0=d.heading[0])\n"
        "t.run(d.v, d.w)\n"
        "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def main() -> int:
    if not KITTI.is_file():
        print(f"skipped: KITTI poses not found at {KITTI} (the ../shared/data folder is absent)")
        return 0
    d = load_kitti_drive(KITTI)
    res: dict[str, object] = {"machine": machine(), "drive": "kitti/00", "steps": d.n_steps}
    for name, cfg in (("multiscale", TrackerConfig.multiscale()), ("singlescale", TrackerConfig.single_scale())):
        tr = Tracker(cfg, x0=d.x[0], y0=d.y[0], heading0=d.heading[0])
        tr.run(d.v[:10], d.w[:10])  # compile

        def once(tr: Tracker = tr) -> None:
            tr.reset(x0=d.x[0], y0=d.y[0], heading0=d.heading[0])
            tr.run(d.v, d.w)

        sec = best_of(once)
        tr.reset(x0=d.x[0], y0=d.y[0], heading0=d.heading[0])
        est = tr.run(d.v, d.w)
        res[f"{name}_steps_per_s"] = d.n_steps / sec
        res[f"{name}_ate_per_m"] = paper_ate_per_m(d.xy, est.xy, d.distance)
        # plain-numpy reference, same algorithm, on the first 300 steps
        tr.reset(x0=d.x[0], y0=d.y[0], heading0=d.heading[0])
        n_ref = 300
        t = time.perf_counter()
        run_reference(tr, d.v[:n_ref], d.w[:n_ref])
        res[f"{name}_numpy_steps_per_s"] = n_ref / (time.perf_counter() - t)
    res["sheet_update_us"] = sheet_update_us(100, full=False)
    res["sheet_update_numpy_us"] = sheet_update_us(100, full=True)
    for n in (100, 200, 400):
        res[f"sheet_update_us_n{n}"] = sheet_update_us(n, full=False)
        res[f"sheet_update_numpy_us_n{n}"] = sheet_update_us(n, full=True)
    res["n400_over_n100"] = res["sheet_update_us_n400"] / res["sheet_update_us_n100"]
    res["n400_over_n100_numpy"] = res["sheet_update_numpy_us_n400"] / res["sheet_update_numpy_us_n100"]
    res["ga_generation_1proc_s"] = ga_generation_s(numpy_reference=False)
    res["ga_generation_1proc_numpy_s"] = ga_generation_s(numpy_reference=True)
    res["peak_rss_mb"] = peak_rss_mb()
    OUT.parent.mkdir(parents=True, exist_ok=True)
    old = json.loads(OUT.read_text()) if OUT.is_file() else {}
    old.update(res)
    OUT.write_text(json.dumps(old, indent=2))

    print(f"machine: {res['machine']}  (one core for the tracker)")
    print(f"KITTI 00, {d.n_steps} steps, {d.distance:.0f} m")
    print(f"{'figure':<44}{'compiled':>14}{'plain numpy':>14}{'ratio':>9}")
    rows = [
        ("multiscale steps/s (4x100x100 + ring)", "multiscale_steps_per_s", "multiscale_numpy_steps_per_s", True),
        ("single-scale steps/s (200x200 + ring)", "singlescale_steps_per_s", "singlescale_numpy_steps_per_s", True),
        ("sheet update, N=100 (us)", "sheet_update_us_n100", "sheet_update_numpy_us_n100", False),
        ("sheet update, N=200 (us)", "sheet_update_us_n200", "sheet_update_numpy_us_n200", False),
        ("sheet update, N=400 (us)", "sheet_update_us_n400", "sheet_update_numpy_us_n400", False),
        ("time N=400 / time N=100", "n400_over_n100", "n400_over_n100_numpy", None),
        ("GA generation, 24 genomes x 300 steps, 1 process (s)", "ga_generation_1proc_s",
         "ga_generation_1proc_numpy_s", False),
    ]
    for label, a, b, higher in rows:
        va, vb = float(res[a]), float(res[b])
        ratio = "" if higher is None else f"{(va / vb if higher else vb / va):8.0f}x"
        print(f"{label:<44}{va:>14.2f}{vb:>14.2f}{ratio:>9}")
    print(f"{'peak RSS of a KITTI 00 run (MB)':<44}{res['peak_rss_mb']:>14.1f}")
    print(f"ATE/m (paper metric) KITTI 00: multiscale {res['multiscale_ate_per_m']:.5f}, "
          f"single-scale {res['singlescale_ate_per_m']:.5f}")
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
