"""The ``tune`` stage: genetic-algorithm tuning of the ring and sheet parameters (paper III-D).

:func:`run_tune` runs Algorithm 1 (:mod:`mcan.ga`) first on the head-direction ring and then on
the multiscale sheets (whose fitness uses the ring just tuned), and writes into ``out_dir``:

``tuned_network.yaml``
    The best genome as the ``network`` config group (keys ``sheet`` and ``ring``), with a
    header comment naming the command, seed, settings and best fitness.
``ga_history.csv``
    Per target and generation: best, mean, std, n_collapsed, wall time, best genome.
``ga_fitness.png``
    The paper's Fig. 8: fitness (-SAD) per generation, ring [left] and sheets [right], best and
    mean +- std.
``ga_settings.json``
    Settings, seeds, target, n_jobs, command, results.
``ga_checkpoint.json``
    Written atomically after every generation (population, fitnesses, generator state,
    history). A run started with ``resume=True`` in a folder holding a checkpoint made with the
    same settings and target continues from its last finished generation; with other settings
    it starts afresh (and says so in the log).

Seeds
-----
Everything derives from ``settings.seed`` through :class:`numpy.random.SeedSequence`:
``SeedSequence(seed).spawn(4)`` gives the streams ``[ring GA, ring draws, sheet GA, sheet
draws]``; generation ``g`` of a target draws its velocities from
``default_rng(draws.spawn(g + 1)[g])``, so every genome of a generation sees the same
velocities, every generation sees fresh ones, and a resumed run sees exactly the draws of an
uninterrupted one.

Parallelism
-----------
Each generation's fitnesses are evaluated with :class:`joblib.Parallel` (``n_jobs`` workers,
default: every core; ``n_jobs=1`` runs in-process). No backend is forced, so joblib's default
(``loky`` processes on the local cores) applies unless the caller activates another one. To
spread the evaluations over a cluster, wrap the call in a joblib backend context::

    # Dask (dask.distributed installed, a scheduler running)
    from dask.distributed import Client
    import joblib
    client = Client("tcp://scheduler:8786")
    with joblib.parallel_backend("dask"):
        run_tune(settings, out_dir, n_jobs=-1)

    # Ray (ray installed, a cluster started)
    import ray, joblib
    from ray.util.joblib import register_ray
    ray.init(address="auto"); register_ray()
    with joblib.parallel_backend("ray"):
        run_tune(settings, out_dir, n_jobs=-1)

CLI::

    python -m pipeline.tune --out DIR --generations 20 --population 24 --steps 300 --seed 0
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import math
import os
import shlex
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Literal

import numpy as np

from mcan.errors import ConfigError
from mcan.fitness import draw_velocities, params_from_genome, ring_fitness, sheet_fitness
from mcan.ga import PAPER_GENES, GASettings, GAState, GeneSpec, Genome, genes_from_dicts, run_ga
from mcan.params import NetworkParams
from mcan.tracker import DEFAULT_RING, DEFAULT_SHEET, TrackerConfig
from pipeline.files import load_network_yaml, network_yaml_text, write_network_yaml, write_text_atomic

__all__ = [
    "TuneSettings",
    "load_network_yaml",
    "main",
    "network_yaml_text",
    "run_tune",
    "write_network_yaml",
]

log = logging.getLogger(__name__)

Target = Literal["ring", "sheet", "both"]
_STREAMS = {"ring": (0, 1), "sheet": (2, 3)}  # SeedSequence(seed).spawn(4) indices: (GA, draws)
CHECKPOINT_VERSION = 1


def _paper_genes() -> tuple[dict[str, Any], ...]:
    return tuple(g.to_dict() for g in PAPER_GENES)


@dataclass(frozen=True)
class TuneSettings:
    """Settings of a tuning run (plain values; the Hydra stage converts its config to this).

    Attributes
    ----------
    population, generations, parent_fraction, children_per_parent, mutation_rate, keep_parents:
        Algorithm 1 (see :class:`mcan.ga.GASettings`); paper: 24 genomes, 20 generations, top
        25 %, 3 children each.
    seed:
        Root seed of the run (GA generators and velocity draws, see the module notes).
    steps:
        Steps of every fitness drive.
    ring_w_max:
        Ring fitness: ``w ~ U(-ring_w_max, ring_w_max)`` rad/step, ``v = 0``.
    sheet_v_range, sheet_w_max:
        Sheet fitness: ``v ~ U(*sheet_v_range)`` m/step, ``w ~ U(-sheet_w_max, sheet_w_max)``.
    scales, size, ring_neurons:
        Architecture of the tracker the sheets are tuned in (paper: 4 x 100 x 100 at
        0.25/1/4/16 m, 360 ring neurons).
    ring_sheet_size:
        Size of the single cheap 1 m sheet of the tracker used for the ring fitness.
    ring_genes, sheet_genes:
        Gene specs (``{name, kind, low, high, sigma}``); default: the paper's A, E, gamma, phi
        ranges. Add ``{"name": "iterations", "kind": "int", ...}`` to tune the iterations.
    ring, sheet:
        Base parameters: genes not tuned keep these values; ``ring`` is the fixed ring when only
        the sheets are tuned, ``sheet`` the written sheet when only the ring is tuned.
    """

    population: int = 24
    generations: int = 20
    parent_fraction: float = 0.25
    children_per_parent: int = 3
    mutation_rate: float = 0.5
    keep_parents: bool = True
    seed: int = 0
    steps: int = 300
    ring_w_max: float = math.pi
    sheet_v_range: tuple[float, float] = (0.0, 20.0)
    sheet_w_max: float = 0.1
    scales: tuple[float, ...] = (0.25, 1.0, 4.0, 16.0)
    size: int = 100
    ring_neurons: int = 360
    ring_sheet_size: int = 16
    ring_genes: tuple[dict[str, Any], ...] = field(default_factory=_paper_genes)
    sheet_genes: tuple[dict[str, Any], ...] = field(default_factory=_paper_genes)
    ring: dict[str, Any] = field(default_factory=DEFAULT_RING.to_dict)
    sheet: dict[str, Any] = field(default_factory=DEFAULT_SHEET.to_dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "sheet_v_range", tuple(float(x) for x in self.sheet_v_range))
        object.__setattr__(self, "scales", tuple(float(x) for x in self.scales))
        object.__setattr__(self, "ring_genes", tuple(dict(g) for g in self.ring_genes))
        object.__setattr__(self, "sheet_genes", tuple(dict(g) for g in self.sheet_genes))
        object.__setattr__(self, "ring", dict(self.ring))
        object.__setattr__(self, "sheet", dict(self.sheet))
        if isinstance(self.steps, bool) or not isinstance(self.steps, int) or self.steps < 1:
            raise ConfigError(f"tune: steps must be a positive integer, got {self.steps!r}")
        self.ga_settings()  # validates the GA part
        genes_from_dicts(self.ring_genes)
        genes_from_dicts(self.sheet_genes)
        self.ring_params()
        self.sheet_params()

    # derived objects ---------------------------------------------------------------------
    def ga_settings(self) -> GASettings:
        """The GA part of the settings."""
        return GASettings(
            population=self.population,
            generations=self.generations,
            parent_fraction=self.parent_fraction,
            children_per_parent=self.children_per_parent,
            mutation_rate=self.mutation_rate,
            keep_parents=self.keep_parents,
            seed=self.seed,
        )

    def genes(self, target: Literal["ring", "sheet"]) -> tuple[GeneSpec, ...]:
        """Gene specs of one target."""
        return genes_from_dicts(self.ring_genes if target == "ring" else self.sheet_genes)

    def ring_params(self) -> NetworkParams:
        """Base ring parameters."""
        return NetworkParams.from_dict(self.ring)

    def sheet_params(self) -> NetworkParams:
        """Base sheet parameters."""
        return NetworkParams.from_dict(self.sheet)

    def ring_config(self) -> TrackerConfig:
        """Tracker of the ring fitness: the ring with one cheap sheet."""
        return TrackerConfig(
            scales=(1.0,),
            size=self.ring_sheet_size,
            ring_neurons=self.ring_neurons,
            sheet=self.sheet_params(),
            ring=self.ring_params(),
        )

    def sheet_config(self) -> TrackerConfig:
        """Tracker of the sheet fitness (the multiscale architecture)."""
        return TrackerConfig(
            scales=self.scales,
            size=self.size,
            ring_neurons=self.ring_neurons,
            sheet=self.sheet_params(),
            ring=self.ring_params(),
            max_speed=max(self.sheet_v_range[1], 1e-6),
        )

    # (de)serialisation -----------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """JSON-compatible dict (tuples become lists)."""
        return json.loads(json.dumps(asdict(self)))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TuneSettings:
        """Build from a mapping; unknown keys are an error naming them."""
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ConfigError(f"tune: unknown setting(s) {sorted(unknown)}; valid: {sorted(names)}")
        return cls(**dict(d))


# --------------------------------------------------------------------------------------------
# fitness of one genome (top level, picklable for the joblib workers)
# --------------------------------------------------------------------------------------------
def _eval_ring(genome: Genome, base: NetworkParams, w: np.ndarray, config: TrackerConfig) -> float:
    try:
        params = params_from_genome(genome, base)
    except ConfigError:
        return -math.inf
    return ring_fitness(params, w, config=config)


def _eval_sheet(
    genome: Genome,
    base: NetworkParams,
    ring: NetworkParams,
    v: np.ndarray,
    w: np.ndarray,
    config: TrackerConfig,
) -> float:
    try:
        params = params_from_genome(genome, base)
    except ConfigError:
        return -math.inf
    return sheet_fitness(params, ring, v, w, config=config)


def _draw_rng(seed: int, stream: int, generation: int) -> np.random.Generator:
    ss = np.random.SeedSequence(seed).spawn(4)[stream].spawn(generation + 1)[generation]
    return np.random.default_rng(ss)


def _evaluate(jobs: list[Any], n_jobs: int) -> list[float]:
    if n_jobs == 1:
        return [fn(*args) for fn, args in jobs]
    from joblib import Parallel, delayed

    return list(Parallel(n_jobs=n_jobs)(delayed(fn)(*args) for fn, args in jobs))


def _make_fitness(
    target: Literal["ring", "sheet"], settings: TuneSettings, ring: NetworkParams, n_jobs: int
) -> Callable[[list[Genome], int], list[float]]:
    draws_stream = _STREAMS[target][1]

    def batch(genomes: list[Genome], generation: int) -> list[float]:
        rng = _draw_rng(settings.seed, draws_stream, generation)
        if target == "ring":
            _, w = draw_velocities(
                rng, settings.steps, v_range=(0.0, 0.0), w_max=settings.ring_w_max
            )
            cfg = settings.ring_config()
            base = settings.ring_params()
            jobs = [(_eval_ring, (g, base, w, cfg)) for g in genomes]
        else:
            v, w = draw_velocities(
                rng, settings.steps, v_range=settings.sheet_v_range, w_max=settings.sheet_w_max
            )
            cfg = settings.sheet_config().with_params(ring=ring)
            base = settings.sheet_params()
            jobs = [(_eval_sheet, (g, base, ring, v, w, cfg)) for g in genomes]
        return _evaluate(jobs, n_jobs)

    return batch


# --------------------------------------------------------------------------------------------
# the stage
# --------------------------------------------------------------------------------------------
def _targets(target: Target) -> tuple[Literal["ring", "sheet"], ...]:
    if target == "both":
        return ("ring", "sheet")
    if target in ("ring", "sheet"):
        return (target,)
    raise ConfigError(f"tune: target must be 'ring', 'sheet' or 'both', got {target!r}")


def _load_checkpoint(path: Path, settings: TuneSettings, target: str) -> dict[str, Any] | None:
    if not path.is_file():
        return None
    try:
        ck = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        log.warning("tune: ignoring unreadable checkpoint %s (%s); starting afresh", path, exc)
        return None
    if (
        ck.get("version") != CHECKPOINT_VERSION
        or ck.get("settings") != settings.to_dict()
        or ck.get("target") != target
    ):
        log.warning(
            "tune: checkpoint %s was made with other settings or target; starting afresh", path
        )
        return None
    return dict(ck)


def run_tune(
    settings: TuneSettings | Mapping[str, Any] | None,
    out_dir: str | os.PathLike[str],
    *,
    target: Target = "both",
    n_jobs: int | None = None,
    resume: bool = True,
    command: str | None = None,
    stop_after: int | None = None,
) -> dict[str, Any]:
    """Tune the ring and/or the sheets with Algorithm 1 and write the outputs into ``out_dir``.

    Parameters
    ----------
    settings:
        :class:`TuneSettings` or a plain mapping of its fields (``None``: the defaults).
    out_dir:
        Output folder (created).
    target:
        ``"ring"``, ``"sheet"`` or ``"both"`` (ring first, then the sheets with the tuned ring).
    n_jobs:
        Parallel fitness evaluations (joblib); ``None`` = every core, ``1`` = in-process.
    resume:
        Continue from ``ga_checkpoint.json`` if it exists and matches settings and target.
    command:
        Command line recorded in the outputs (default: this process's command line).
    stop_after:
        Stop (as if interrupted) once this many generations of the current target have been
        evaluated in this call; the checkpoint then holds the run's state. For tests.

    Returns
    -------
    dict
        ``sheet`` and ``ring`` (parameter dicts written to the YAML), ``best_fitness`` and
        ``history`` per tuned target, ``wall_s``, ``resumed_from`` (generations already done
        per target when this call started), ``completed`` and ``files``.
    """
    if settings is None:
        settings = TuneSettings()
    elif not isinstance(settings, TuneSettings):
        settings = TuneSettings.from_dict(settings)
    targets = _targets(target)
    n_jobs = int(n_jobs) if n_jobs is not None else (os.cpu_count() or 1)
    if n_jobs == 0:
        raise ConfigError("tune: n_jobs must not be 0")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if command is None:
        command = shlex.join([Path(sys.executable).name, *sys.argv])
    ck_path = out / "ga_checkpoint.json"
    ga_settings = settings.ga_settings()
    ck = _load_checkpoint(ck_path, settings, target) if resume else None
    if ck is None:
        ck = {
            "version": CHECKPOINT_VERSION,
            "settings": settings.to_dict(),
            "target": target,
            "states": {},
            "wall_s": {},
        }
    resumed_from = {t: int(ck["states"].get(t, {}).get("generation", 0)) for t in targets}
    if any(resumed_from.values()):
        log.info("tune: resuming from %s (generations done: %s)", ck_path, resumed_from)

    ring = settings.ring_params()
    sheet = settings.sheet_params()
    best_fitness: dict[str, float] = {}
    histories: dict[str, list[dict[str, Any]]] = {}
    t_start = time.perf_counter()
    completed = True
    for t in targets:
        genes = settings.genes(t)
        ga_stream = _STREAMS[t][0]
        state = GAState.from_dict(ck["states"][t]) if t in ck["states"] else None
        rng = np.random.default_rng(np.random.SeedSequence(settings.seed).spawn(4)[ga_stream])
        fitness = _make_fitness(t, settings, ring, n_jobs)
        walls: list[float] = ck["wall_s"].setdefault(t, [])
        tick = [time.perf_counter()]
        done_here = [0]

        class _Stop(Exception):
            pass

        def on_generation(
            st: GAState,
            t: str = t,
            walls: list[float] = walls,
            tick: list[float] = tick,
            done_here: list[int] = done_here,
        ) -> None:
            now = time.perf_counter()
            walls.append(now - tick[0])
            tick[0] = now
            st.history[-1]["wall_s"] = walls[-1]
            ck["states"][t] = st.to_dict()
            write_text_atomic(ck_path, json.dumps(ck))
            h = st.history[-1]
            log.info(
                "tune %s: generation %d/%d best %.4g mean %.4g std %.3g collapsed %d (%.2f s) "
                "best genome %s",
                t,
                h["generation"] + 1,
                ga_settings.generations,
                h["best"],
                h["mean"],
                h["std"],
                h["n_collapsed"],
                walls[-1],
                h["best_genome"],
            )
            done_here[0] += 1
            if (
                stop_after is not None
                and done_here[0] >= stop_after
                and st.generation < ga_settings.generations
            ):
                raise _Stop

        try:
            state = run_ga(
                fitness, genes, ga_settings, state=state, rng=rng, on_generation=on_generation
            )
        except _Stop:
            completed = False
            break
        best_genome, best_fit = state.best(genes)
        best_fitness[t] = best_fit
        histories[t] = state.history
        if t == "ring":
            ring = params_from_genome(best_genome, settings.ring_params())
        else:
            sheet = params_from_genome(best_genome, settings.sheet_params())
    wall = time.perf_counter() - t_start
    result: dict[str, Any] = {
        "sheet": sheet.to_dict(),
        "ring": ring.to_dict(),
        "best_fitness": best_fitness,
        "history": histories,
        "wall_s": wall,
        "resumed_from": resumed_from,
        "completed": completed,
        "files": {"checkpoint": str(ck_path)},
    }
    if not completed:
        return result

    files = {
        "network": out / "tuned_network.yaml",
        "history": out / "ga_history.csv",
        "plot": out / "ga_fitness.png",
        "settings": out / "ga_settings.json",
        "checkpoint": ck_path,
    }
    header = [
        f"Network parameters tuned by the genetic algorithm (paper Algorithm 1), target: {target}.",
        f"Command: {command}",
        f"Seed: {settings.seed}; population {settings.population}, "
        f"generations {settings.generations}, "
        f"parents {ga_settings.n_parents} x {settings.children_per_parent} children + elitism, "
        f"mutation rate {settings.mutation_rate}, {settings.steps} steps per fitness drive.",
        f"Fitness drives: ring v=0, w~U(+-{settings.ring_w_max}) rad/step; "
        f"sheets v~U{settings.sheet_v_range} m/step, w~U(+-{settings.sheet_w_max}) rad/step "
        f"on {len(settings.scales)} x {settings.size}^2 sheets "
        f"at {list(settings.scales)} m.",
        "Best fitness (-SAD, last generation): "
        + ", ".join(f"{k} {v:.6g}" for k, v in best_fitness.items())
        + (
            f"; untuned {('ring' if target == 'sheet' else 'sheet')} = the base parameters."
            if target != "both"
            else "."
        ),
    ]
    write_network_yaml(files["network"], sheet, ring, header)
    _write_history_csv(files["history"], histories)
    plot_fitness(files["plot"], histories)
    info = {
        "command": command,
        "target": target,
        "n_jobs": n_jobs,
        "settings": settings.to_dict(),
        "ga_settings": ga_settings.to_dict(),
        "seeds": {
            "root": settings.seed,
            "streams": "SeedSequence(seed).spawn(4) = [ring GA, ring draws, sheet GA, "
            "sheet draws]; generation g draws from draws.spawn(g + 1)[g]",
        },
        "best_fitness": best_fitness,
        "best": {"sheet": sheet.to_dict(), "ring": ring.to_dict()},
        "wall_s_per_generation": ck["wall_s"],
        "wall_s_this_call": wall,
        "resumed_from": resumed_from,
        "collapsed_penalty": "-inf (ranked last, counted in n_collapsed, excluded from mean/std)",
    }
    write_text_atomic(files["settings"], json.dumps(_json_safe(info), indent=2) + "\n")
    result["files"] = {k: str(v) for k, v in files.items()}
    return result


def _json_safe(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _write_history_csv(path: Path, histories: Mapping[str, list[dict[str, Any]]]) -> None:
    cols = [
        "target",
        "generation",
        "best",
        "mean",
        "std",
        "n_collapsed",
        "n_evaluated",
        "wall_s",
        "best_genome",
    ]
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with tmp.open("w", newline="") as fh:
        wr = csv.writer(fh)
        wr.writerow(cols)
        for t, hist in histories.items():
            for h in hist:
                wr.writerow(
                    [
                        t,
                        h["generation"],
                        h["best"],
                        h["mean"],
                        h["std"],
                        h["n_collapsed"],
                        h["n_evaluated"],
                        h.get("wall_s", ""),
                        json.dumps(h["best_genome"], sort_keys=True),
                    ]
                )
    tmp.replace(path)


def plot_fitness(path: Path, histories: Mapping[str, list[dict[str, Any]]]) -> Path:
    """The paper's Fig. 8: fitness (-SAD) per generation, ring [left] and sheets [right]."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    fig = Figure(figsize=(10, 4), layout="constrained")
    FigureCanvasAgg(fig)
    titles = {"ring": "Head direction network (ring)", "sheet": "Multiscale network (sheets)"}
    for i, t in enumerate(("ring", "sheet")):
        ax = fig.add_subplot(1, 2, i + 1)
        hist = histories.get(t)
        ax.set_title(titles[t])
        ax.set_xlabel("generation")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_ylabel("fitness (-SAD)")
        if not hist:
            ax.text(
                0.5, 0.5, "not tuned in this run", ha="center", va="center", transform=ax.transAxes
            )
            continue
        g = np.array([h["generation"] + 1 for h in hist])
        best = np.array([h["best"] for h in hist], dtype=float)
        mean = np.array([h["mean"] for h in hist], dtype=float)
        std = np.array([h["std"] for h in hist], dtype=float)
        ax.fill_between(g, mean - std, mean + std, alpha=0.25, label="mean ± std")
        ax.plot(g, mean, "-", label="mean")
        ax.plot(g, best, "o-", label="best")
        ax.legend(loc="lower right")
        ax.grid(alpha=0.3)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    return path


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------
def main(argv: Sequence[str] | None = None) -> int:
    """CLI: ``python -m pipeline.tune --out DIR [--generations 20 --population 24 --steps 300]``."""
    parser = argparse.ArgumentParser(
        prog="python -m pipeline.tune", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--out", required=True, type=Path, help="output folder")
    parser.add_argument("--generations", type=int, default=20)
    parser.add_argument("--population", type=int, default=24)
    parser.add_argument("--steps", type=int, default=300, help="steps of every fitness drive")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--mutation-rate", type=float, default=TuneSettings.mutation_rate)
    parser.add_argument("--target", choices=("ring", "sheet", "both"), default="both")
    parser.add_argument(
        "--n-jobs", type=int, default=None, help="parallel evaluations (default: every core)"
    )
    parser.add_argument("--no-resume", action="store_true", help="ignore an existing checkpoint")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    settings = TuneSettings(
        generations=args.generations,
        population=args.population,
        steps=args.steps,
        seed=args.seed,
        mutation_rate=args.mutation_rate,
    )
    cmd_args = list(sys.argv[1:] if argv is None else argv)
    res = run_tune(
        settings,
        args.out,
        target=args.target,
        n_jobs=args.n_jobs,
        resume=not args.no_resume,
        command=shlex.join(["python", "-m", "pipeline.tune", *cmd_args]),
    )
    print(
        json.dumps(
            {
                "sheet": res["sheet"],
                "ring": res["ring"],
                "best_fitness": res["best_fitness"],
                "wall_s": round(res["wall_s"], 2),
                "files": res["files"],
            },
            indent=2,
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
