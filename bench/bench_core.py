"""Core benchmark: tracker steps/s on KITTI 00, sheet update cost vs N, peak memory, and the
shipped network parameters against ``network=default`` (``shipped_over_default_speed``, side by
side in this process) with a breakdown of a step's time per phase for both sets
(``phases_us_per_step``; docs/performance.md).

Run with ``make bench`` (or ``.venv/bin/python bench/bench_core.py``). Every compiled figure is
printed beside the plain-numpy reference measured in the same run. Results go to
``outputs/bench/bench.json``. One core: numba runs single-threaded here.
"""

from __future__ import annotations

import json
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numba
import numpy as np
from llvmlite import ir
from numba.core import cgutils
from numba.extending import intrinsic

from mcan.calibration import compensate_xy, transient_xy
from mcan.errors import ConfigError, NetworkCollapseError
from mcan.io import load_kitti_drive
from mcan.metrics import paper_ate_per_m
from mcan.network import _decode_axis_window, bbox_of, excitation_kernel, sheet_iterate_full, sheet_iterate_local
from mcan.reference import run_reference
from mcan.tracker import Tracker, TrackerConfig, _compensate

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
            tr = Tracker(TrackerConfig.multiscale(sheet=params, ring=DEFAULT_RING, compensate_transients=False))
            res = run_reference(tr, v, w) if numpy_reference else tr.run(v, w)  # as the tuner tracks a genome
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


# ------------------------------------------------------------------------------------------------
# shipped parameter set against network=default, and where a step's time goes
# ------------------------------------------------------------------------------------------------
def shipped_network() -> str:
    """Name of the network preset conf/config.yaml selects (the shipped set)."""
    import yaml

    for entry in yaml.safe_load((ROOT / "conf" / "config.yaml").read_text())["defaults"]:
        if isinstance(entry, dict) and "network" in entry:
            return str(entry["network"])
    raise SystemExit("conf/config.yaml: no network entry in its defaults")


def network_tracker(name: str, d) -> Tracker:
    """Multiscale tracker (paper architecture) with the parameters of conf/network/<name>.yaml."""
    from pipeline.config.networks import load_network_yaml

    sheet, ring = load_network_yaml(ROOT / "conf" / "network" / f"{name}.yaml")
    return Tracker(TrackerConfig.multiscale(sheet=sheet, ring=ring), x0=d.x[0], y0=d.y[0], heading0=d.heading[0])


def cpu_s(fn) -> float:
    """CPU time of this process spent in ``fn()`` (s): other processes on the machine do not count."""
    t = time.process_time()
    fn()
    return time.process_time() - t


def side_by_side_speed(d, names: tuple[str, str], repeats: int = 7) -> dict[str, float]:
    """Track ``d`` with both parameter sets in this process, interleaved, ``repeats`` times each.

    Returns per set the steps/s of its fastest run, and ``ratio``: the median over the repeats
    of ``time(names[1]) / time(names[0])``, i.e. the speed of ``names[0]`` relative to ``names[1]``.
    """
    trackers = {n: network_tracker(n, d) for n in names}
    runs: dict[str, list[float]] = {n: [] for n in names}
    for tr in trackers.values():
        tr.run(d.v[:10], d.w[:10])  # compile
    for _ in range(repeats):
        for n, tr in trackers.items():
            tr.reset(x0=d.x[0], y0=d.y[0], heading0=d.heading[0])
            runs[n].append(cpu_s(lambda tr=tr: tr.run(d.v, d.w)))
    a, b = (np.asarray(runs[n]) for n in names)
    out = {f"{n}_steps_per_s": d.n_steps / min(runs[n]) for n in names}
    out["ratio"] = float(np.median(b / a))
    return out


@intrinsic
def _cycles(typingctx):  # type: ignore[no-untyped-def]  # pragma: no cover
    """The CPU's cycle counter (``llvm.readcyclecounter``: the time-stamp counter on x86)."""
    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.IntType(64), []),
                                            "llvm.readcyclecounter")
        return builder.call(fn, [])
    return numba.types.uint64(), codegen


#: Phases of a tracker step, in the order of :func:`_timed_steps`' cycle columns.
PHASES = ("ring", "ring_decoding", "sheet_update", "sheet_decoding", "bookkeeping")


@numba.njit(cache=True)
def _timed_steps(v, w, ring_x, ring_bb, ring_kr, ring_kc, ring_gamma, ring_phi, ring_iters, ring_work,
                 ring_tab_d, ring_tab_c, sheets, bbs, kern, gamma, phi, iters, work, tab_d, tab_c, cross, cross_step,
                 lag, lag_step, build, relax, drift, drift_step, built,
                 scales, dec, dec0, wraps, origin, out_x, out_y, cyc):  # pragma: no cover
    """The step of :func:`mcan.tracker._run_steps` (no snapshots, no collapse checks) with the
    cycle counter read between its phases: ``cyc[t]`` = cycles of each of :data:`PHASES`."""
    n_ring = ring_x.shape[1]
    n = sheets.shape[1]
    m = scales.size
    for t in range(v.size):
        c0 = _cycles()
        cmd = _compensate(w[t] * n_ring / (2.0 * math.pi), ring_tab_d, ring_tab_c) / ring_iters
        for _ in range(ring_iters):
            sheet_iterate_local(ring_x, ring_bb, cmd, 0.0, ring_gamma, ring_phi, ring_kr, ring_kc, ring_work)
        c1 = _cycles()
        ring_pos = _decode_axis_window(ring_x, ring_bb, 1)
        c2 = _cycles()
        dh = (ring_pos - origin[3] + n_ring / 2.0) % n_ring - n_ring / 2.0
        heading = origin[2] + origin[4] + dh * 2.0 * math.pi / n_ring
        origin[4] += dh * 2.0 * math.pi / n_ring
        origin[3] = ring_pos
        c3 = _cycles()
        k = m - 1
        for j in range(m):
            if abs(v[t]) <= scales[j]:
                k = j
                break
        d = v[t] / scales[k]
        dx, dy = transient_xy(d * math.cos(heading), d * math.sin(heading), dec[k, 0], dec[k, 1], built, k,
                              lag, lag_step, build, relax, drift, drift_step)
        cx, cy = compensate_xy(dx, dy, tab_d, tab_c, cross, cross_step)
        cx /= iters
        cy /= iters
        for _ in range(iters):
            sheet_iterate_local(sheets[k], bbs[k], cx, cy, gamma, phi, kern, kern, work)
        c4 = _cycles()
        new_x = _decode_axis_window(sheets[k], bbs[k], 1)
        new_y = _decode_axis_window(sheets[k], bbs[k], 0)
        c5 = _cycles()
        for axis in range(2):
            new = new_x if axis == 0 else new_y
            delta = new - dec[k, axis]
            if delta > n / 2.0:
                wraps[k, axis] -= 1
            elif delta < -n / 2.0:
                wraps[k, axis] += 1
            dec[k, axis] = new
        px = origin[0]
        py = origin[1]
        for j in range(m):
            px += scales[j] * (dec[j, 0] + n * wraps[j, 0] - dec0[j, 0])
            py += scales[j] * (dec[j, 1] + n * wraps[j, 1] - dec0[j, 1])
        out_x[t] = px
        out_y[t] = py
        c6 = _cycles()
        cyc[t, 0] = c1 - c0
        cyc[t, 1] = c2 - c1
        cyc[t, 2] = c4 - c3
        cyc[t, 3] = c5 - c4
        cyc[t, 4] = (c3 - c2) + (c6 - c5)


def _transients(tr):
    """The sheet-transient arguments of the compiled step (:func:`mcan.calibration.transient_xy`)."""
    t = tr.sheet_transients
    return t.lag, t.lag_step, t.build, t.relax, t.drift, t.drift_step, tr._built


def phase_breakdown(name: str, d, repeats: int = 5) -> dict[str, float]:
    """Where a step's time goes, parameter set ``name`` on drive ``d`` (us/step per phase).

    The step is replayed by :func:`_timed_steps`, which reads the cycle counter between the
    phases: ``ring`` (gain compensation and the ring's iterations), ``ring_decoding`` (its
    circular mean), ``sheet_update`` (scale selection, gain compensation and the selected
    sheet's window iterations), ``sheet_decoding`` (the circular means of the moved sheet's two
    axes) and ``bookkeeping`` (heading unwrapping, wraparound buffers, the position sum).
    Steps another process interrupted (more than 5x the median step's cycles) are left out; the
    shares of the remaining cycles are scaled to ``step_us``, the CPU time per step of
    :meth:`Tracker.run` (fastest of ``repeats``; it also writes the outputs). The replay's
    positions must equal :meth:`Tracker.run`'s (else this raises).
    """
    tr = network_tracker(name, d)
    cfg = tr.config
    start = dict(x0=d.x[0], y0=d.y[0], heading0=d.heading[0])
    tr.run(d.v[:10], d.w[:10])  # compile
    step_s = math.inf
    for _ in range(repeats):
        tr.reset(**start)
        step_s = min(step_s, cpu_s(lambda: tr.run(d.v, d.w)))
    tr.reset(**start)
    ref = tr.run(d.v, d.w)
    (ring_d, ring_c), (sheet_d, sheet_c, cross, cross_step) = tr._ring_table, tr._sheet_table
    cyc = np.zeros((d.n_steps, len(PHASES)), np.uint64)
    total = np.zeros(len(PHASES))
    for _ in range(repeats):
        tr.reset(**start)
        x, y = np.empty(d.n_steps), np.empty(d.n_steps)
        _timed_steps(d.v, d.w, tr._ring, tr._ring_bb, tr._ring_kr, tr._ring_kc, cfg.ring.gamma, cfg.ring.phi,
                     cfg.ring.iterations, tr._ring_work, ring_d, ring_c, tr._sheets, tr._bbs, tr._kern,
                     cfg.sheet.gamma, cfg.sheet.phi, cfg.sheet.iterations, tr._work, sheet_d, sheet_c, cross,
                     cross_step, *_transients(tr), tr._scales, tr._dec, tr._dec0, tr._wraps, tr._origin, x, y, cyc)
        if not (np.array_equal(x, ref.x[1:]) and np.array_equal(y, ref.y[1:])):
            raise RuntimeError(f"phase replay of {name} differs from Tracker.run")
        per_step = cyc.sum(axis=1).astype(np.float64)
        keep = per_step <= 5.0 * np.median(per_step)
        total += cyc[keep].sum(axis=0)
    share = total / total.sum()
    out = {"step_us": step_s / d.n_steps * 1e6}
    out.update({f"{p}_us": float(out["step_us"] * f) for p, f in zip(PHASES, share, strict=True)})
    return out


def speed_of_parameter_sets(d) -> dict[str, object]:
    """``shipped_over_default_speed`` (side by side, one process) and a phase breakdown of the
    shipped set, ``network=default`` and the other presets."""
    shipped = shipped_network()
    res: dict[str, object] = {"shipped_network": shipped}
    side = side_by_side_speed(d, (shipped, "default"))
    res["shipped_over_default_speed"] = side["ratio"]
    res["shipped_steps_per_s_cpu"] = side[f"{shipped}_steps_per_s"]
    res["default_steps_per_s_cpu"] = side["default_steps_per_s"]
    # every preset of the paper's dynamics (the authors' set needs model.dynamics=reference)
    others = sorted(f.stem for f in (ROOT / "conf" / "network").glob("*.yaml") if f.stem != "authors")
    names = dict.fromkeys((shipped, "default", *others))
    res["phases_us_per_step"] = {name: phase_breakdown(name, d) for name in names}
    return res


def main() -> int:
    if not KITTI.is_file():
        print(f"skipped: KITTI poses not found at {KITTI} (the ../shared/data folder is absent)")
        return 0
    d = load_kitti_drive(KITTI)
    # the steps/s figures below use the library defaults (= conf/network/default.yaml); the shipped
    # set is compared with them in shipped_over_default_speed
    res: dict[str, object] = {"machine": machine(), "drive": "kitti/00", "steps": d.n_steps,
                              "steps_per_s_network": "default"}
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
    res.update(speed_of_parameter_sets(d))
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
        ("multiscale steps/s, network=default", "multiscale_steps_per_s", "multiscale_numpy_steps_per_s", True),
        ("single-scale steps/s, network=default", "singlescale_steps_per_s", "singlescale_numpy_steps_per_s", True),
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
    shipped = res["shipped_network"]
    print(f"shipped set network={shipped} tracks at {res['shipped_over_default_speed']:.2f}x the speed of "
          f"network=default (KITTI 00, side by side, CPU time)")
    print(f"{'us per step (CPU time)':<24}" + "".join(f"{p:>16}" for p in ("step", *PHASES)))
    for name, ph in res["phases_us_per_step"].items():
        print(f"{'network=' + name:<24}" + "".join(f"{ph[k + '_us']:>16.2f}" for k in ("step", *PHASES)))
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
