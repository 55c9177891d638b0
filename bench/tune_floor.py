"""Tune the network parameters on the tracker's own track error (the lower error floor).

Optuna's TPE sampler searches the ring's and the sheets' parameters (A, E, gamma, phi,
iterations) of the paper's architecture (four 100 x 100 sheets at 0.25/1/4/16 m per neuron, a
360-neuron ring; network equations unchanged, gain compensation on) and minimises the
multiscale tracker's paper ATE/m, ``(RMSE_x + RMSE_y) / distance``, against exact integration
of the same input. The drives are simulated and share nothing with Table I:

* ``city``: City Scale Navigation drives on the embedded Helsinki network (1 s steps, the
  car's own speeds, 0-11 m/step);
* ``protocol``: the same headings with speeds drawn from ``U(0, 20)`` m/step, as in the
  paper's Table I protocol;
* ``slow``: Helsinki drives at 10 Hz (0-1.1 m/step, small heading changes, like KITTI);
* ``noisy``: the slow drives' odometry with 2 % white speed noise (the truth is the exact
  integration of that noisy input: what is scored is the tracker's own error on it);
* ``spikes``: the slow drives with the heading spikes of pose-derived odometry: at 12 places
  the car stands nearly still (0.01 m/step) while the heading jumps by ``U(0.3, 3.0)`` rad
  and back 1-5 steps later;
* ``random``: random velocities, ``v ~ U(0, 20)`` m/step, ``w ~ N(0, 0.05)`` rad/step.

The objective is the largest of the six sets' mean ATE/m, so no kind of drive is traded for
another. A parameter set the tracker refuses (``ConfigError``: the bump does not move, does not
settle, or cannot follow the speed range) or that collapses scores infinity, and so does one
whose update costs more than ``--max-cost`` times that of the previously shipped GA set
(:func:`update_cost`: wide bumps lower the error a little further but slow every step down).

Writes ``outputs/bench/tune_floor.json`` (every trial, the best parameters, the per-set
errors) and merges ``tune_floor_s`` / ``tune_floor_best`` into ``outputs/bench/bench.json``.
With ``--write-conf`` the best set is written to ``conf/network/tuned.yaml`` (``--conf-name``) with this command
in its header.

Usage::

    python bench/tune_floor.py [--trials 120] [--seed 0] [--timeout 600] [--write-conf]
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

from mcan.drive import Drive
from mcan.errors import ConfigError, NetworkCollapseError
from mcan.metrics import paper_ate_per_m
from mcan.params import NetworkParams
from mcan.tracker import Tracker, TrackerConfig

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "outputs" / "bench"

#: Search space: (low, high, log scale) per parameter; integers for A, E and iterations.
SPACE: dict[str, dict[str, tuple[float, float, bool]]] = {
    "ring": {"activation_radius": (1, 10, False), "excitation_radius": (1, 12, False),
             "gamma": (0.5, 20.0, True), "phi": (1e-4, 5e-2, True), "iterations": (1, 4, False)},
    "sheet": {"activation_radius": (1, 10, False), "excitation_radius": (1, 6, False),
              "gamma": (0.1, 10.0, True), "phi": (1e-4, 5e-3, True), "iterations": (1, 3, False)},
}
_INTS = ("activation_radius", "excitation_radius", "iterations")


def tuning_drives(seed: int, *, n_city: int = 3, n_slow: int = 2, n_random: int = 3) -> dict[str, list[Drive]]:
    """The simulated tuning drives (see the module docstring), deterministic in ``seed``."""
    from pipeline.csn import generate_drives, load_street_network

    net = load_street_network("helsinki")
    city = [d for d, _ in generate_drives(net, n=n_city, length_m=8000.0, dt=1.0, seed=seed)]
    slow = [d for d, _ in generate_drives(net, n=n_slow, length_m=2500.0, dt=0.1, seed=seed + 1)]
    protocol = [
        Drive.from_velocities(np.random.RandomState(seed * 100 + i).uniform(0.0, 20.0, d.n_steps), d.w,
                              name=f"protocol/{i}")
        for i, d in enumerate(city)
    ]
    rng = np.random.default_rng(seed)
    random = [Drive.from_velocities(rng.uniform(0.0, 20.0, 1000), rng.normal(0.0, 0.05, 1000), name=f"random/{i}")
              for i in range(n_random)]
    spikes = []
    for i, d in enumerate(slow):
        v, w = d.v.copy(), d.w.copy()
        for t in rng.choice(np.arange(10, d.n_steps - 10), 12, replace=False):
            k = int(rng.integers(1, 6))
            jump = float(rng.choice([-1.0, 1.0]) * rng.uniform(0.3, 3.0))
            v[t:t + k + 1] = 0.01
            w[t] += jump
            w[t + k] -= jump
        spikes.append(Drive.from_velocities(v, w, name=f"spikes/{i}"))
    noisy = [Drive.from_velocities(d.v * (1.0 + 0.02 * rng.standard_normal(d.n_steps)).clip(0.0), d.w,
                                   name=f"noisy/{i}") for i, d in enumerate(slow)]
    return {"city": city, "protocol": protocol, "slow": slow, "noisy": noisy, "spikes": spikes, "random": random}


#: The GA-tuned set shipped before this search (bench/bench_ga.py): the cost reference.
GA_SHEET = NetworkParams(activation_radius=9, excitation_radius=3, gamma=0.7040216906349729,
                         phi=0.0014895151483439845, iterations=2)
GA_RING = NetworkParams(activation_radius=7, excitation_radius=10, gamma=0.9964664871808561,
                        phi=0.00496902611539773, iterations=2)


def update_cost(sheet: NetworkParams, ring: NetworkParams) -> float:
    """Multiply-adds of one tracker step, estimated from the settled bumps' support.

    A sheet iteration touches the window of the support grown by the excitation radius and the
    shift, ``(S + 2E + 2)^2`` cells, each convolved along two axes (``2 (2E + 1)``); a ring
    iteration ``(S + 2E + 2) (2E + 1)``. Deterministic (no timing), so the search is repeatable.
    """
    from mcan.calibration import settled_bump
    from mcan.network import bbox_of

    s = int(bbox_of(settled_bump(sheet, (100, 100)))[1])
    r = int(bbox_of(settled_bump(ring, (1, 360), ring=True))[3])
    e_s, e_r = sheet.excitation_radius, ring.excitation_radius
    return float(sheet.iterations * (s + 2 * e_s + 2) ** 2 * 2 * (2 * e_s + 1)
                 + ring.iterations * (r + 2 * e_r + 2) * (2 * e_r + 1))


#: The hand-set defaults (``network=default``): the reference of the step-cost bound.
DEFAULT_SHEET = NetworkParams(activation_radius=4, excitation_radius=2, gamma=0.5, phi=0.002, iterations=2)
DEFAULT_RING = NetworkParams(activation_radius=4, excitation_radius=3, gamma=3.0, phi=0.005, iterations=2)


def step_cost(sheet: NetworkParams, ring: NetworkParams) -> float:
    """Cell operations of one tracker step of the compiled update, from the settled bumps' support.

    Closer to the measured time per step than :func:`update_cost` (docs/performance.md): a sheet
    iteration makes about ``12 + 2 (2E + 1)`` passes over its window of ``(S + 2E + 2)^2`` cells
    (clearing, gathering, four shift terms, two convolutions, the sum, rectification,
    scattering), a ring iteration ``13 + (2E + 1)`` over ``S + 2E + 2`` cells; decoding reads the
    support twice per axis and takes a sine and cosine (counted as 20) per row and column.
    Deterministic (no timing), so the search is repeatable.
    """
    from mcan.calibration import settled_bump
    from mcan.network import bbox_of

    s = int(bbox_of(settled_bump(sheet, (100, 100)))[1])
    r = int(bbox_of(settled_bump(ring, (1, 360), ring=True))[3])
    e_s, e_r = sheet.excitation_radius, ring.excitation_radius
    sheet_it = (s + 2 * e_s + 2) ** 2 * (12 + 2 * (2 * e_s + 1))
    ring_it = (r + 2 * e_r + 2) * (13 + 2 * e_r + 1)
    return float(sheet.iterations * sheet_it + ring.iterations * ring_it + 4 * s * s + 40 * s + 22 * r)


def evaluate(sheet: NetworkParams, ring: NetworkParams, drives: dict[str, list[Drive]],
             *, worst_drive: bool = False) -> dict[str, float]:
    """Mean (``worst_drive``: largest) multiscale paper ATE/m per drive set (infinity if the tracker
    refuses or collapses)."""
    try:
        tracker = Tracker(TrackerConfig.multiscale(sheet=sheet, ring=ring))
    except ConfigError:
        return {k: math.inf for k in drives}
    out = {}
    for key, group in drives.items():
        errs = []
        for d in group:
            tracker.reset(x0=float(d.x[0]), y0=float(d.y[0]), heading0=float(d.heading[0]))
            try:
                res = tracker.run(d.v, d.w)
            except NetworkCollapseError:
                errs.append(math.inf)
                continue
            errs.append(paper_ate_per_m(d.xy, res.xy, d.distance))
        out[key] = float(np.max(errs) if worst_drive else np.mean(errs))
    return out


def _suggest(trial: Any, net: str, fixed: dict[str, float] | None = None) -> NetworkParams:
    vals: dict[str, Any] = {}
    for name, (lo, hi, log) in SPACE[net].items():
        if fixed and f"{net}.{name}" in fixed:
            vals[name] = int(fixed[f"{net}.{name}"]) if name in _INTS else fixed[f"{net}.{name}"]
        elif name in _INTS:
            vals[name] = trial.suggest_int(f"{net}.{name}", int(lo), int(hi))
        else:
            vals[name] = trial.suggest_float(f"{net}.{name}", lo, hi, log=log)
    return NetworkParams(**vals)


def _write_conf(best: dict[str, Any], command: str, args: argparse.Namespace, runtime: float) -> None:
    from pipeline.config.networks import network_yaml_text

    errs = ", ".join(f"{k} {v:.2e}" for k, v in best["errors"].items())
    header = [
        "Network parameters tuned on the multiscale tracker's own track error (Optuna TPE).",
        f"Command: {command}",
        f"Seed {args.seed}, {args.trials} trials ({runtime:.0f} s); objective: the largest "
        f"{'worst-drive' if args.worst_drive else 'mean'} paper ATE/m over",
        "simulated drive sets on the embedded Helsinki network and random velocities (bench/tune_floor.py),",
        "none of them Table I data; four 100x100 sheets at 0.25/1/4/16 m, 360-neuron ring, gain compensation;",
        f"update cost at most {args.max_cost:g}x the previous GA-tuned set (this one: {best['relative_cost']:.2f}x)"
        + (f"; step cost at most {args.max_step_cost:g}x network=default (this one: "
           f"{best['step_cost_vs_default']:.2f}x, bench/tune_floor.py step_cost)" if math.isfinite(args.max_step_cost)
           else "") + ".",
        f"Best objective {best['objective']:.3e} ({errs}).",
    ]
    if args.start or args.fix:
        header.append("First trial: " + (f"conf/network/{args.start}.yaml" if args.start else "sampled")
                      + (f"; not searched: {', '.join(args.fix)}" if args.fix else "") + ".")
    text = network_yaml_text(NetworkParams(**best["sheet"]), NetworkParams(**best["ring"]), header)
    (ROOT / "conf" / "network" / f"{args.conf_name}.yaml").write_text(text)


def main(argv: list[str] | None = None) -> int:
    """Run the search; returns the process exit code."""
    import optuna

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--trials", type=int, default=120)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--timeout", type=float, default=900.0, help="stop after this many seconds")
    p.add_argument("--max-cost", type=float, default=1.5,
                   help="largest update cost relative to the previously shipped GA set (update_cost)")
    p.add_argument("--max-step-cost", type=float, default=math.inf,
                   help="largest step cost relative to network=default (step_cost); default: no bound")
    p.add_argument("--worst-drive", action="store_true",
                   help="score each set by its worst drive instead of its mean")
    p.add_argument("--fix", nargs="*", default=[], metavar="NET.PARAM=VALUE",
                   help="parameters not searched, e.g. sheet.iterations=1")
    p.add_argument("--start", default=None, metavar="NAME",
                   help="first trial: conf/network/<NAME>.yaml (with --fix applied)")
    p.add_argument("--write-conf", action="store_true", help="write the best set to conf/network/tuned.yaml")
    p.add_argument("--conf-name", default="tuned", help="with --write-conf: conf/network/<name>.yaml")
    args = p.parse_args(argv)
    command = "python bench/tune_floor.py " + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:]))
    t0 = time.perf_counter()
    drives = tuning_drives(1000 + args.seed)
    records: list[dict[str, Any]] = []

    ref_cost = update_cost(GA_SHEET, GA_RING)
    ref_step = step_cost(DEFAULT_SHEET, DEFAULT_RING)

    fixed = {k: float(v) for k, v in (a.split("=", 1) for a in args.fix)}

    def objective(trial: Any) -> float:
        ring, sheet = _suggest(trial, "ring", fixed), _suggest(trial, "sheet", fixed)
        try:
            cost = update_cost(sheet, ring) / ref_cost
            speed_cost = step_cost(sheet, ring) / ref_step
        except NetworkCollapseError:  # the bump dies while settling: the tracker refuses it anyway
            cost = speed_cost = math.inf
        cheap = cost <= args.max_cost and speed_cost <= args.max_step_cost
        errs = (evaluate(sheet, ring, drives, worst_drive=args.worst_drive) if cheap
                else {k: math.inf for k in drives})
        worst = max(errs.values())
        records.append({"trial": trial.number, "objective": worst, "errors": errs, "relative_cost": cost,
                        "step_cost_vs_default": speed_cost,
                        "ring": ring.to_dict(), "sheet": sheet.to_dict()})
        print(f"trial {trial.number:4d}  worst {worst:.3e}  cost {cost:.2f}  step cost {speed_cost:.2f}  "
              + "  ".join(f"{k} {v:.2e}" for k, v in errs.items())
              + f"  ring {ring.to_dict()}  sheet {sheet.to_dict()}", flush=True)
        return math.log10(worst) if math.isfinite(worst) else 10.0

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(sampler=optuna.samplers.TPESampler(seed=args.seed, n_startup_trials=20))
    if args.start:
        from pipeline.config.networks import load_network_yaml

        start_sheet, start_ring = load_network_yaml(ROOT / "conf" / "network" / f"{args.start}.yaml")
        study.enqueue_trial({f"{net}.{k}": v for net, par in (("ring", start_ring), ("sheet", start_sheet))
                             for k, v in par.to_dict().items() if f"{net}.{k}" not in fixed})
    study.optimize(objective, n_trials=args.trials, timeout=args.timeout)
    runtime = time.perf_counter() - t0
    best = min(records, key=lambda r: r["objective"])
    OUT.mkdir(parents=True, exist_ok=True)
    record = OUT / f"tune_floor{'' if args.conf_name == 'tuned' else '_' + args.conf_name}.json"
    record.write_text(json.dumps({"command": command, "runtime_s": runtime, "best": best,
                                                      "trials": records}, indent=2, default=float) + "\n")
    bench = OUT / "bench.json"
    merged = json.loads(bench.read_text()) if bench.is_file() else {}
    merged.update({"tune_floor_s": runtime, "tune_floor_best": best["objective"]})
    bench.write_text(json.dumps(merged, indent=2) + "\n")
    print(f"best objective {best['objective']:.3e} after {len(records)} trials, {runtime:.0f} s")
    print(f"ring {best['ring']}\nsheet {best['sheet']}")
    if args.write_conf:
        _write_conf(best, command, args, runtime)
        print(f"wrote conf/network/{args.conf_name}.yaml")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
