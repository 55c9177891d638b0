"""The pipeline: stages in order, one run folder, and the Hydra entry point.

``python -m pipeline [overrides]`` composes ``conf/config.yaml`` and runs ``stages`` (default
``[generate, track, score]``; ``tune`` is the genetic algorithm) into the Hydra run folder.
:func:`run` does the work and can be called from Python with a composed config; :func:`main`
only wraps it and returns the objective (the mean paper ATE/m of ``objective``'s model) for
sweepers.
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path
from typing import Any

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from pipeline.common import StageError, network_conf, write_json_atomic, write_text_atomic
from pipeline.schema import Config, register, to_object

log = logging.getLogger("pipeline")

STAGES = ("generate", "tune", "track", "score")
CONF_DIR = str(Path(__file__).resolve().parents[1] / "conf")

__all__ = ["STAGES", "main", "run"]


def _tune(cfg: Config, run_dir: Path) -> dict[str, Any]:
    from dataclasses import asdict

    from pipeline.tune import TuneSettings, run_tune

    ga = cfg.ga
    if not ga.ring_genes or not ga.sheet_genes:
        raise StageError("ga.ring_genes and ga.sheet_genes must both list genes (see conf/ga/paper.yaml)")
    multi = cfg.model.trackers.get("multi", next(iter(cfg.model.trackers.values())))
    settings = TuneSettings(
        population=ga.population, generations=ga.generations, parent_fraction=ga.parent_fraction,
        children_per_parent=ga.children_per_parent, mutation_rate=ga.mutation_rate, keep_parents=ga.keep_parents,
        seed=cfg.seed, steps=ga.steps, ring_w_max=ga.ring_w_max, sheet_v_range=tuple(ga.sheet_v_range),
        sheet_w_max=ga.sheet_w_max, scales=tuple(multi.scales), size=multi.size,
        ring_neurons=cfg.model.ring_neurons, ring_sheet_size=ga.ring_sheet_size,
        ring_genes=tuple(asdict(g) for g in ga.ring_genes), sheet_genes=tuple(asdict(g) for g in ga.sheet_genes),
        ring=asdict(cfg.network.ring), sheet=asdict(cfg.network.sheet),
    )
    return run_tune(settings, run_dir / "tune", target=ga.target, n_jobs=None if ga.n_jobs < 0 else ga.n_jobs,
                    resume=ga.resume)


def run(cfg: DictConfig | Config, run_dir: str | Path) -> dict[str, Any]:
    """Run the configured stages into ``run_dir``; returns each stage's results and ``objective``."""
    c = to_object(cfg) if isinstance(cfg, DictConfig) else cfg
    run_dir = Path(run_dir)
    unknown = [s for s in c.stages if s not in STAGES]
    if unknown:
        raise StageError(f"stages: unknown stage(s) {unknown}; choose from {list(STAGES)}")
    network = network_conf(Path(c.network.file)) if c.network.file else c.network  # fail before writing
    run_dir.mkdir(parents=True, exist_ok=True)
    write_text_atomic(run_dir / "config.yaml", OmegaConf.to_yaml(OmegaConf.structured(c), resolve=True))
    results: dict[str, Any] = {}
    timings: dict[str, float] = {}
    for stage in [s for s in STAGES if s in c.stages]:
        t0 = time.perf_counter()
        log.info("stage %s", stage)
        if stage == "generate":
            from pipeline.generate import generate

            results[stage] = generate(c, run_dir)
        elif stage == "tune":
            results[stage] = _tune(c, run_dir)
            network = network_conf(run_dir / "tune" / "tuned_network.yaml")
            network.source = "tuned in this run (tune/tuned_network.yaml)"
        elif stage == "track":
            from pipeline.track import track

            results[stage] = track(c, run_dir, network=network)
            if c.report.speed_ranges:
                from pipeline.studies import speed_range_study

                results["speed_range"] = speed_range_study(c, run_dir, network)
        elif stage == "score":
            from pipeline.score import score

            results[stage] = score(c, run_dir)
        timings[stage] = time.perf_counter() - t0
    write_json_atomic({"stages": timings, "total_s": sum(timings.values())}, run_dir / "timings.json")
    results["objective"] = results["score"]["objective"] if "score" in results else math.nan
    results["run_dir"] = run_dir
    return results


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="config")
def main(cfg: DictConfig) -> float:
    """Hydra entry point: run the stages, print the results table, return the objective."""
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    res = run(cfg, run_dir)
    if "score" in res:
        from pipeline.score import results_table, table1_markdown

        print("\n" + results_table(res["score"]["summary"]))
        if res["score"]["table1"] is not None:
            print(table1_markdown(res["score"]["table1"]))
    print(f"run folder: {run_dir}")
    return float(res["objective"])


register()
