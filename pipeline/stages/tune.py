"""Stage ``tune``: genetic-algorithm tuning of the ring and sheet parameters (paper III-D).

Reads the config only (the fitness inputs are velocities drawn from the ``ga`` settings and ``seed``);
writes the files below into ``tune/``; the later stages of the run use ``tune/tuned_network.yaml``.

:func:`run_tune` runs Algorithm 1 (:mod:`mcan.ga`) first on the head-direction ring and then on
the multiscale sheets (whose fitness uses the ring just tuned). Every setting comes from the
run's config: the ``ga`` group (:class:`pipeline.config.schema.GAConf`, whose algorithm settings are
:class:`mcan.ga.GASettings`), ``seed``, the ``multi`` tracker of the ``model`` group (the
architecture the sheets are tuned in), ``network`` (the base parameters: genes not tuned keep
them) and ``compute`` (where the fitnesses run). It writes into ``out_dir``:

``tuned_network.yaml``
    The best genome as the ``network`` config group (keys ``sheet`` and ``ring``), with a
    header comment naming the command, seed, settings and best fitness.
``ga_history.csv``
    Per target and generation: best, mean, std, n_collapsed, wall time, best genome.
``ga_fitness.png``
    The paper's Fig. 8: fitness (-SAD) per generation, ring [left] and sheets [right], best and
    mean +- std.
``ga_settings.json``
    Settings, seeds, target, compute backend, command, results.
``ga_checkpoint.json``
    Written atomically after every generation (population, fitnesses, generator state,
    history). With ``ga.resume=true`` a run in a folder holding a checkpoint made with the same
    settings and target continues from its last finished generation; with other settings it
    starts afresh (and says so in the log).

Seeds
-----
Everything derives from ``seed`` through :class:`numpy.random.SeedSequence`:
``SeedSequence(seed).spawn(4)`` gives the streams ``[ring GA, ring draws, sheet GA, sheet
draws]``. The fitness drive of a network is drawn once, from ``default_rng(draws.spawn(1)[0])``,
and every genome of every generation is scored on it, so fitnesses are comparable across
generations and, with elitism, the best fitness never gets worse. With ``ga.redraw=true``
generation ``g`` draws fresh velocities from ``default_rng(draws.spawn(g + 1)[g])`` instead.
A resumed run sees exactly the draws of an uninterrupted one.

Refusals
--------
Before the first generation, :func:`check_ga` builds the parts of the fitness trackers that no
gene changes (the ring fitness's small sheet, the sheets' architecture, and the fixed ring when
only the sheets are tuned) and refuses a setting that cannot work. During the run, a
generation in which every genome collapses or is refused stops the stage with a
:class:`GACollapseError` naming the most common refusal and the genes tuned; no tuned file is
written.

Parallelism
-----------
The fitnesses of a generation (Algorithm 1, line 3) are independent tasks handed to
:func:`pipeline.compute.map_tasks`: local worker processes (``compute=local``,
``compute.n_jobs``) or a Ray cluster (``compute=ray``). Each fitness depends on its genome and
the generation's draws only and the results come back in population order, so the tuned
parameters do not depend on the backend or the number of workers.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import re
import shlex
import sys
import time
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from mcan.errors import ConfigError
from mcan.fitness import RING_FITNESS_SHEET, Evaluation, draw_velocities, evaluate_genome, params_from_genome
from mcan.ga import BatchFitness, GAState, GeneSpec, Genome, genes_from_dicts, run_ga
from mcan.params import NetworkParams
from mcan.tracker import DEFAULT_RING, DEFAULT_SHEET, Tracker, TrackerConfig
from pipeline.compute import map_tasks
from pipeline.config.networks import (
    load_network_yaml,
    network_conf,
    network_params,
    network_yaml_text,
    write_network_yaml,
)
from pipeline.config.schema import Config, TrackerSpec
from pipeline.records.files import write_text_atomic

__all__ = [
    "TARGETS",
    "GACollapseError",
    "check_ga",
    "json_safe",
    "load_network_yaml",
    "network_yaml_text",
    "plot_fitness",
    "run_tune",
    "write_network_yaml",
]

log = logging.getLogger(__name__)

Net = Literal["ring", "sheet"]
#: The networks each ``ga.target`` tunes, in order (the sheets' fitness uses the tuned ring).
TARGETS: dict[str, tuple[Net, ...]] = {"ring": ("ring",), "sheet": ("sheet",), "both": ("ring", "sheet")}
_STREAMS = {"ring": (0, 1), "sheet": (2, 3)}  # SeedSequence(seed).spawn(4) indices: (GA, draws)
CHECKPOINT_VERSION = 3


class GACollapseError(ConfigError):
    """Every genome of a generation collapsed or was refused: the GA cannot select parents."""


# --------------------------------------------------------------------------------------------
# what is tuned, read from the config
# --------------------------------------------------------------------------------------------
def _architecture(cfg: Config) -> TrackerSpec:
    """The tracker the sheets are tuned in: ``model.trackers.multi``, else the first tracker."""
    trackers = cfg.model.trackers
    if not trackers:
        raise ConfigError("model.trackers is empty: the tune stage tunes the sheets of a model's tracker")
    return trackers.get("multi", next(iter(trackers.values())))


def _base(cfg: Config) -> tuple[NetworkParams, NetworkParams]:
    """``(sheet, ring)`` base parameters: ``network.file`` if given, else ``network.sheet``/``ring``."""
    return network_params(network_conf(Path(cfg.network.file)) if cfg.network.file else cfg.network)


def _genes(cfg: Config, net: Net) -> tuple[GeneSpec, ...]:
    key = f"ga.{net}_genes"
    items = [asdict(g) for g in (cfg.ga.ring_genes if net == "ring" else cfg.ga.sheet_genes)]
    try:
        genes = genes_from_dicts(items)
    except ConfigError as exc:
        raise ConfigError(f"{key}: {exc}") from exc
    valid = set(NetworkParams.__dataclass_fields__)
    for g in genes:
        if g.name not in valid:
            raise ConfigError(f"{key}: gene name={g.name!r} is not a network parameter; choose from {sorted(valid)}")
    return genes


def _fitness_config(cfg: Config, net: Net, sheet: NetworkParams, ring: NetworkParams) -> TrackerConfig:
    """Tracker of a fitness: the ring with one cheap sheet of fixed parameters, or the sheets' architecture.

    Both ask the ring to follow ``model.max_turn``, as the trackers of the track stage do, so a
    tuned ring is never refused there. A sheet genome is tracked with its steady gain
    compensation only: measuring the start lag and drift of every genome would triple the
    tuning time for a correction of offsets that do not grow with distance (the tuned set is
    tracked with it).
    """
    if net == "ring":
        return TrackerConfig(scales=(1.0,), size=cfg.ga.ring_sheet_size, ring_neurons=cfg.model.ring_neurons,
                             sheet=RING_FITNESS_SHEET, ring=ring, max_turn=cfg.model.max_turn)
    spec = _architecture(cfg)
    return TrackerConfig(scales=tuple(spec.scales), size=spec.size, ring_neurons=cfg.model.ring_neurons,
                         sheet=sheet, ring=ring, max_speed=max(cfg.ga.sheet_v_range[1], 1e-6),
                         max_turn=cfg.model.max_turn, compensate_transients=False)


def _settings_record(cfg: Config) -> dict[str, Any]:
    """Everything a tuning result depends on (a checkpoint resumes only when this matches)."""
    ga = {k: v for k, v in asdict(cfg.ga).items() if k not in ("target", "resume")}
    spec = _architecture(cfg)
    sheet, ring = _base(cfg)
    rec = {"ga": ga, "seed": cfg.seed, "scales": list(spec.scales), "size": spec.size,
           "ring_neurons": cfg.model.ring_neurons, "sheet": sheet.to_dict(), "ring": ring.to_dict()}
    return dict(json.loads(json.dumps(rec)))


def check_ga(cfg: Config) -> None:
    """Check the ``ga`` group (and what the tune stage reads besides) before any stage runs.

    Raises
    ------
    ConfigError
        Naming the key and its value.
    """
    ga = cfg.ga
    ga.validate()
    if ga.target not in TARGETS:
        raise ConfigError(f"ga.target={ga.target!r}: choose one of {list(TARGETS)}")
    if isinstance(ga.steps, bool) or not isinstance(ga.steps, int) or ga.steps < 1:
        raise ConfigError(f"ga.steps={ga.steps!r}: must be an integer >= 1")
    for key in ("ring_w_max", "sheet_w_max"):
        val = getattr(ga, key)
        if not (math.isfinite(val) and val >= 0):
            raise ConfigError(f"ga.{key}={val!r}: must be a finite number >= 0 (rad/step)")
    vr = list(ga.sheet_v_range)
    if len(vr) != 2 or not all(math.isfinite(x) for x in vr) or not 0 <= vr[0] <= vr[1]:
        raise ConfigError(f"ga.sheet_v_range={vr}: give [low, high] m/step with 0 <= low <= high")
    for key, val in (("ga.ring_w_max", ga.ring_w_max), ("ga.sheet_w_max", ga.sheet_w_max)):
        if val > cfg.model.max_turn:
            raise ConfigError(f"{key}={val!r}: larger than model.max_turn={cfg.model.max_turn!r} rad/step, so "
                              "every fitness drive would be refused by the tracker's envelope")
    for net in TARGETS[ga.target]:
        _genes(cfg, net)
    if "tune" not in cfg.stages:
        return
    _check_fitness_trackers(cfg)


def _check_fitness_trackers(cfg: Config) -> None:
    """Build what no gene changes in the fitness trackers; refuse a GA that cannot work.

    * the ring fitness: its one small sheet (:data:`mcan.fitness.RING_FITNESS_SHEET` at
      ``ga.ring_sheet_size``), beside a known-good ring;
    * the sheet fitness: the sheets' architecture (``model.trackers.multi``, speeds up to
      ``ga.sheet_v_range``) with known-good sheets, and the fixed ring of the base network
      when only the sheets are tuned (``ga.target=sheet``).
    """
    nets = TARGETS[cfg.ga.target]
    _, ring = _base(cfg)
    probes: list[tuple[str, Net, NetworkParams, NetworkParams]] = []
    if "ring" in nets:  # (the ring fitness's sheet is RING_FITNESS_SHEET, whatever sheet is passed)
        probes.append((f"ga.ring_sheet_size={cfg.ga.ring_sheet_size}", "ring", DEFAULT_SHEET, DEFAULT_RING))
    if "sheet" in nets:
        probes.append(("model.trackers.multi / ga.sheet_v_range", "sheet", DEFAULT_SHEET,
                       ring if "ring" not in nets else DEFAULT_RING))
    for key, net, sh, rg in probes:
        try:
            Tracker(_fitness_config(cfg, net, sh, rg))
        except ConfigError as exc:
            if net == "sheet" and "ring" not in nets and str(exc).startswith("ring network"):
                key = "network.ring (held fixed with ga.target=sheet; tune it too with ga.target=both)"
            raise ConfigError(f"{key}: the {net} fitness tracker cannot be built: {exc}") from exc


# --------------------------------------------------------------------------------------------
# Algorithm 1, line 3: the fitness of every genome, as tasks on the compute backend
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FitnessContext:
    """What every fitness task of one generation shares (see :func:`mcan.fitness.evaluate_genome`)."""

    target: Net
    base: NetworkParams
    ring: NetworkParams
    v: np.ndarray
    w: np.ndarray
    config: TrackerConfig


def fitness_task(ctx: FitnessContext, genome: Genome) -> Evaluation:
    """One task: the fitness of one genome on the generation's draws, and why it collapsed."""
    return evaluate_genome(ctx.target, genome, ctx.base, ctx.ring, ctx.v, ctx.w, ctx.config)


def _draws(cfg: Config, net: Net, generation: int) -> tuple[np.ndarray, np.ndarray]:
    """The velocities of one generation (the same for every genome; see the module notes)."""
    g = generation if cfg.ga.redraw else 0
    ss = np.random.SeedSequence(cfg.seed).spawn(4)[_STREAMS[net][1]].spawn(g + 1)[g]
    rng = np.random.default_rng(ss)
    if net == "ring":
        return draw_velocities(rng, cfg.ga.steps, v_range=(0.0, 0.0), w_max=cfg.ga.ring_w_max)
    lo, hi = cfg.ga.sheet_v_range
    return draw_velocities(rng, cfg.ga.steps, v_range=(lo, hi), w_max=cfg.ga.sheet_w_max)


def _population_fitness(cfg: Config, net: Net, sheet: NetworkParams, ring: NetworkParams) -> BatchFitness:
    """``f(P, generation)``: every genome's fitness, fanned out over ``compute``, in population order."""
    base = ring if net == "ring" else sheet
    config = _fitness_config(cfg, net, sheet, ring)

    def batch(genomes: list[Genome], generation: int) -> list[float]:
        v, w = _draws(cfg, net, generation)
        ctx = FitnessContext(target=net, base=base, ring=ring, v=v, w=w, config=config)
        evals = map_tasks(cfg.compute, fitness_task, ctx, genomes)
        if all(e.refusal is not None for e in evals):
            raise GACollapseError(_collapse_message(cfg, net, generation, base, evals))
        return [e.fitness for e in evals]

    return batch


def _reason(message: str) -> str:
    """A refusal without the network's parameter list that opens it (``ring network (A=9, ...): ...``)."""
    return message.split("): ", 1)[-1] if message.startswith(("ring network (", "sheet network (")) else message


def _refusal_kind(message: str) -> str:
    """A refusal without its numbers and parameter list, so that refusals of one kind count together."""
    return re.sub(r"[-+]?(\d+\.?\d*|\.\d+)(e[-+]?\d+)?", "#", _reason(message))


def _collapse_message(cfg: Config, net: Net, generation: int, base: NetworkParams,
                      evals: Sequence[Evaluation]) -> str:
    """One line: the generation, the most common refusal (with an example), the genes and what to change."""
    kinds = Counter(_refusal_kind(e.refusal or "") for e in evals)
    kind, count = kinds.most_common(1)[0]
    example = _reason(next(e.refusal for e in evals if _refusal_kind(e.refusal or "") == kind) or "")
    genes = _genes(cfg, net)
    tuned = ", ".join(f"{g.name} in [{g.low:g}, {g.high:g}]" for g in genes)
    fixed = ", ".join(f"{k}={v:g}" for k, v in base.to_dict().items() if k not in {g.name for g in genes})
    return (f"tune {net}: every genome of generation {generation + 1} collapsed or was refused "
            f"({len(evals)} of {len(evals)}); most common ({count}): {example}; genes {tuned}"
            f"{f' (base network.{net}: {fixed})' if fixed else ''}: widen ga.{net}_genes (ga=wide) or choose "
            "another network= base")


# --------------------------------------------------------------------------------------------
# checkpoint: the state after every generation
# --------------------------------------------------------------------------------------------
class _Stop(Exception):
    """``stop_after`` generations are done (an interruption, for tests)."""


def _open_checkpoint(path: Path, record: dict[str, Any], target: str, resume: bool) -> dict[str, Any]:
    """The checkpoint to continue (same settings and target), or a fresh one."""
    fresh = {"version": CHECKPOINT_VERSION, "settings": record, "target": target, "states": {}, "wall_s": {}}
    if not resume or not path.is_file():
        return fresh
    try:
        ck = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        log.warning("tune: ignoring unreadable checkpoint %s (%s); starting afresh", path, exc)
        return fresh
    if ck.get("version") != CHECKPOINT_VERSION or ck.get("settings") != record or ck.get("target") != target:
        log.warning("tune: checkpoint %s was made with other settings or target; starting afresh", path)
        return fresh
    return dict(ck)


class _Checkpointer:
    """``on_generation`` of one network: records the wall time, writes the checkpoint, logs."""

    def __init__(self, ck: dict[str, Any], path: Path, net: Net, generations: int, stop_after: int | None) -> None:
        self.ck, self.path, self.net, self.generations, self.stop_after = ck, path, net, generations, stop_after
        self.walls: list[float] = ck["wall_s"].setdefault(net, [])
        self.tick = time.perf_counter()
        self.done = 0

    def __call__(self, st: GAState) -> None:
        now = time.perf_counter()
        self.walls.append(now - self.tick)
        self.tick = now
        h = st.history[-1]
        h["wall_s"] = self.walls[-1]
        self.ck["states"][self.net] = st.to_dict()
        write_text_atomic(self.path, json.dumps(self.ck))
        log.info("tune %s: generation %d/%d best %.4g mean %.4g std %.3g collapsed %d (%.2f s) best genome %s",
                 self.net, h["generation"] + 1, self.generations, h["best"], h["mean"], h["std"], h["n_collapsed"],
                 self.walls[-1], h["best_genome"])
        self.done += 1
        if self.stop_after is not None and self.done >= self.stop_after and st.generation < self.generations:
            raise _Stop


# --------------------------------------------------------------------------------------------
# the stage
# --------------------------------------------------------------------------------------------
def _tune_network(cfg: Config, net: Net, sheet: NetworkParams, ring: NetworkParams, ck: dict[str, Any],
                  ck_path: Path, stop_after: int | None) -> GAState | None:
    """Algorithm 1 on one network; ``None`` when stopped by ``stop_after`` (the checkpoint holds the state).

    Line 1, the initial population, is drawn from the network's GA stream (or taken from the
    checkpoint); then, per generation, line 3 evaluates :func:`_population_fitness` and lines
    4-9 (select the top ``parent_fraction``, clone, mutate) are :func:`mcan.ga.next_generation`.
    """
    state = GAState.from_dict(ck["states"][net]) if net in ck["states"] else None
    rng = np.random.default_rng(np.random.SeedSequence(cfg.seed).spawn(4)[_STREAMS[net][0]])
    on_generation = _Checkpointer(ck, ck_path, net, cfg.ga.generations, stop_after)
    try:
        return run_ga(_population_fitness(cfg, net, sheet, ring), _genes(cfg, net), cfg.ga, state=state, rng=rng,
                      on_generation=on_generation)
    except _Stop:
        return None


def run_tune(cfg: Config, out_dir: str | os.PathLike[str], *, command: str | None = None,
             stop_after: int | None = None) -> dict[str, Any]:
    """Tune the networks of ``ga.target`` with Algorithm 1 and write the outputs into ``out_dir``.

    Parameters
    ----------
    cfg:
        The run's config (see the module notes for what is read).
    out_dir:
        Output folder (created).
    command:
        Command line recorded in the outputs (default: this process's command line).
    stop_after:
        Stop (as if interrupted) once this many generations of the current network have been
        evaluated in this call; the checkpoint then holds the run's state. For tests.

    Returns
    -------
    dict
        ``sheet`` and ``ring`` (parameter dicts written to the YAML), ``best_fitness`` and
        ``history`` per tuned network, ``wall_s``, ``resumed_from`` (generations already done
        per network when this call started), ``completed`` and ``files``.
    """
    check_ga(cfg)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    command = command or shlex.join([Path(sys.executable).name, *sys.argv])
    ck_path = out / "ga_checkpoint.json"
    ck = _open_checkpoint(ck_path, _settings_record(cfg), cfg.ga.target, cfg.ga.resume)
    nets = TARGETS[cfg.ga.target]
    resumed_from = {t: int(ck["states"].get(t, {}).get("generation", 0)) for t in nets}
    if any(resumed_from.values()):
        log.info("tune: resuming from %s (generations done: %s)", ck_path, resumed_from)
    sheet, ring = _base(cfg)
    best_fitness: dict[str, float] = {}
    histories: dict[str, list[dict[str, Any]]] = {}
    t_start = time.perf_counter()
    for net in nets:
        state = _tune_network(cfg, net, sheet, ring, ck, ck_path, stop_after)
        if state is None:
            return {"sheet": sheet.to_dict(), "ring": ring.to_dict(), "best_fitness": best_fitness,
                    "history": histories, "wall_s": time.perf_counter() - t_start, "resumed_from": resumed_from,
                    "completed": False, "files": {"checkpoint": str(ck_path)}}
        best_genome, best_fitness[net] = state.best(_genes(cfg, net))
        histories[net] = state.history
        if net == "ring":
            ring = params_from_genome(best_genome, ring)
        else:
            sheet = params_from_genome(best_genome, sheet)
    wall = time.perf_counter() - t_start
    files = _write_outputs(cfg, out, ck, command, sheet, ring, best_fitness, histories, wall, resumed_from)
    return {"sheet": sheet.to_dict(), "ring": ring.to_dict(), "best_fitness": best_fitness, "history": histories,
            "wall_s": wall, "resumed_from": resumed_from, "completed": True, "files": files}


def _header(cfg: Config, command: str, best_fitness: Mapping[str, float]) -> list[str]:
    ga, spec = cfg.ga, _architecture(cfg)
    untuned = "" if ga.target == "both" else f"; untuned {'ring' if ga.target == 'sheet' else 'sheet'} = the base"
    return [
        f"Network parameters tuned by the genetic algorithm (paper Algorithm 1), target: {ga.target}.",
        f"Command: {command}",
        f"Seed: {cfg.seed}; population {ga.population}, generations {ga.generations}, "
        f"parents {ga.n_parents} x {ga.children_per_parent} children{' + elitism' if ga.keep_parents else ''}, "
        f"mutation rate {ga.mutation_rate}, {ga.steps} steps per fitness drive.",
        f"Fitness drives: ring v=0, w~U(+-{ga.ring_w_max}) rad/step; "
        f"sheets v~U{tuple(float(x) for x in ga.sheet_v_range)} m/step, w~U(+-{ga.sheet_w_max}) rad/step "
        f"on {len(spec.scales)} x {spec.size}^2 sheets at {[float(s) for s in spec.scales]} m.",
        "Best fitness (-SAD, last generation): " + ", ".join(f"{k} {v:.6g}" for k, v in best_fitness.items())
        + (f"{untuned} parameters." if untuned else "."),
    ]


def _write_outputs(cfg: Config, out: Path, ck: dict[str, Any], command: str, sheet: NetworkParams,
                   ring: NetworkParams, best_fitness: dict[str, float], histories: dict[str, list[dict[str, Any]]],
                   wall: float, resumed_from: dict[str, int]) -> dict[str, str]:
    """``tuned_network.yaml``, ``ga_history.csv``, ``ga_fitness.png`` and ``ga_settings.json``."""
    files = {"network": out / "tuned_network.yaml", "history": out / "ga_history.csv", "plot": out / "ga_fitness.png",
             "settings": out / "ga_settings.json", "checkpoint": out / "ga_checkpoint.json"}
    write_network_yaml(files["network"], sheet, ring, _header(cfg, command, best_fitness))
    _write_history_csv(files["history"], histories)
    plot_fitness(files["plot"], histories)
    info = {
        "command": command,
        "target": cfg.ga.target,
        "compute": asdict(cfg.compute),
        "settings": ck["settings"],
        "seeds": {"root": cfg.seed, "streams": "SeedSequence(seed).spawn(4) = [ring GA, ring draws, sheet GA, "
                  "sheet draws]; generation g draws from draws.spawn(g + 1)[g]"},
        "best_fitness": best_fitness,
        "best": {"sheet": sheet.to_dict(), "ring": ring.to_dict()},
        "wall_s_per_generation": ck["wall_s"],
        "wall_s_this_call": wall,
        "resumed_from": resumed_from,
        "collapsed_penalty": "-inf (ranked last, counted in n_collapsed, excluded from mean/std)",
    }
    write_text_atomic(files["settings"], json.dumps(json_safe(info), indent=2) + "\n")
    return {k: str(v) for k, v in files.items()}


def json_safe(obj: Any) -> Any:
    """``obj`` with string keys, lists for tuples and ``None`` for a NaN or infinite float
    (strict JSON), for the tune stage's files and the GA benchmark's report."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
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

