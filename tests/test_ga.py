"""Tests of the genetic-algorithm tuner (Algorithm 1), its fitness functions and the tune stage."""

from __future__ import annotations

import itertools
import json
import math
import re
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

from mcan.errors import ConfigError
from mcan.fitness import COLLAPSED, draw_velocities, ring_fitness, sheet_fitness
from mcan.ga import (
    PAPER_GENES,
    GASettings,
    GAState,
    GeneSpec,
    genes_from_dicts,
    init_population,
    mutate,
    next_generation,
    run_ga,
    select_parents,
)
from mcan.params import NetworkParams
from mcan.tracker import DEFAULT_RING, DEFAULT_SHEET, Tracker, TrackerConfig
from pipeline.config.schema import (
    ComputeConf,
    Config,
    GAConf,
    GeneConf,
    ModelConf,
    NetworkConf,
    ParamsConf,
    TrackerSpec,
)
from pipeline.stages.tune import GACollapseError, check_ga, load_network_yaml, run_tune

GENES = (*PAPER_GENES, GeneSpec("iterations", "int", 1, 4, 1.0))
ROOT = Path(__file__).resolve().parents[1]

SHIPPED = load_network_yaml(ROOT / "conf" / "network" / "tuned.yaml")


def tiny(*, seed: int = 0, n_jobs: int = 1, base: str = "tuned", **ga: object) -> Config:
    """A tiny tuning problem: one 32 x 32 sheet, 120 ring neurons, 40 steps, 8 genomes x 3 generations,
    on a shipped network preset as the base (``conf/network/<base>.yaml``)."""
    settings = {"population": 8, "generations": 3, "steps": 40, "sheet_v_range": [0.0, 1.0], **ga}
    return Config(ga=GAConf(**settings),  # type: ignore[arg-type]
                  model=ModelConf(trackers={"multi": TrackerSpec(scales=[1.0], size=32)}, ring_neurons=120),
                  network=NetworkConf(file=str(ROOT / "conf" / "network" / f"{base}.yaml")),
                  compute=ComputeConf(n_jobs=n_jobs), seed=seed, stages=["tune"])


def assert_a_real_tuning(res: dict) -> None:
    """The GA did its job: no generation entirely collapsed, every best finite, the last
    generation's best better than the first's, and the result builds a tracker."""
    assert res["completed"]
    for t in ("ring", "sheet"):
        hist = res["history"][t]
        assert all(h["n_collapsed"] < h["n_evaluated"] for h in hist), [h["n_collapsed"] for h in hist]
        best = [h["best"] for h in hist]
        assert all(math.isfinite(b) for b in best), best
        assert best[-1] > best[0], best
        assert all(y >= x for x, y in itertools.pairwise(best)), best  # one fitness drive: elitism keeps the best


def test_mutation_changes_every_gene_type_and_respects_ranges() -> None:
    rng = np.random.default_rng(0)
    pop = init_population(GENES, 200, rng)
    for j, g in enumerate(GENES):
        assert np.all((pop[:, j] >= g.low) & (pop[:, j] <= g.high))
    for genome in pop:
        child = mutate(genome, GENES, rng, rate=1.0)
        # with rate 1 every gene changes, integer genes included, and stays inside its range
        assert np.all(child != genome)
        for j, g in enumerate(GENES):
            assert g.contains(child[j]), (g, child[j])
    # integer genes at the edge of the range still move (inwards)
    edge = np.array([1.0, 10.0, 0.0, 1e-5, 1.0])
    for _ in range(50):
        child = mutate(edge, GENES, rng, rate=1.0)
        assert child[0] > 1 and child[1] < 10 and child[4] > 1
        assert all(g.contains(v) for g, v in zip(GENES, child, strict=True))
    # rate 0 leaves the genome alone
    assert np.array_equal(mutate(edge, GENES, rng, rate=0.0), edge)


def test_gene_and_settings_validation() -> None:
    with pytest.raises(ConfigError):
        GeneSpec("a", "int", 1.5, 3, 1.0)
    with pytest.raises(ConfigError):
        GeneSpec("a", "float", 2, 1, 1.0)
    with pytest.raises(ConfigError):
        GeneSpec("a", "complex", 0, 1, 1.0)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"population=10"):
        GASettings(population=10)  # 3 parents x (3 + 1) != 10
    s = GASettings()
    assert s.n_parents == 6 and s.population == 6 * (3 + 1)
    # the ga config group is the library's settings plus what they run on: one definition
    assert GAConf().to_dict() == s.to_dict()
    with pytest.raises(ConfigError, match=r"mutation_rate=1.5"):
        GAConf(mutation_rate=1.5)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"target": "wings"}, r"ga.target='wings'"),
        ({"steps": 0}, r"ga.steps=0"),
        ({"sheet_v_range": [5.0, 1.0]}, r"ga.sheet_v_range=\[5.0, 1.0\]"),
        ({"ring_w_max": -1.0}, r"ga.ring_w_max=-1.0"),
        ({"ring_genes": []}, r"ga.ring_genes: at least one gene"),
        ({"sheet_genes": [GeneConf(name="wings")]}, r"ga.sheet_genes: gene name='wings'"),
        ({"ring_sheet_size": 4}, r"ga.ring_sheet_size=4: .*size must be an integer in \[8"),
    ],
)
def test_ga_settings_are_checked_naming_key_and_value(change: dict, message: str) -> None:
    cfg = tiny()
    for k, v in change.items():
        setattr(cfg.ga, k, v)
    with pytest.raises(ConfigError, match=message):
        check_ga(cfg)


def test_selection_keeps_the_best() -> None:
    rng = np.random.default_rng(1)
    settings = GASettings(population=8, generations=2, mutation_rate=1.0)
    pop = init_population(PAPER_GENES, 8, rng)
    fit = np.array([-5.0, -1.0, np.nan, -3.0, -math.inf, -0.5, -7.0, -2.0])
    assert list(select_parents(fit, 2)) == [5, 1]
    assert list(select_parents(fit, 8))[-2:] == [2, 4]  # collapsed genomes rank last
    nxt = next_generation(pop, fit, PAPER_GENES, settings, rng)
    assert nxt.shape == pop.shape
    # elitism: the parents, best first, open the next population
    assert np.array_equal(nxt[0], pop[5]) and np.array_equal(nxt[1], pop[1])


def test_run_ga_on_a_toy_problem_is_monotone_and_seeded() -> None:
    target = np.array([7, 3, 0.25, 0.002])

    def fit(genomes: list[dict[str, float]], generation: int) -> list[float]:
        scale = np.array([10, 10, 1, 5e-3])
        return [-float(np.abs((np.array(list(g.values())) - target) / scale).sum()) for g in genomes]

    settings = GASettings(generations=15)
    a = run_ga(fit, PAPER_GENES, settings, rng=3)
    b = run_ga(fit, PAPER_GENES, settings, rng=3)
    best = [h["best"] for h in a.history]
    assert all(y >= x for x, y in itertools.pairwise(best))
    assert best[-1] > best[0]
    assert a.history == b.history
    # state round trip through JSON
    st = GAState.from_dict(json.loads(json.dumps(a.to_dict())))
    assert np.array_equal(st.population, a.population) and st.rng_state == a.rng_state


def test_fitness_functions() -> None:
    rng = np.random.default_rng(0)
    v, w = draw_velocities(rng, 60, v_range=(0.0, 1.0), w_max=0.1)
    assert v.shape == w.shape == (60,) and v.min() >= 0 and v.max() <= 1 and np.abs(w).max() <= 0.1
    v0, _ = draw_velocities(rng, 10, v_range=(0.0, 0.0))
    assert not v0.any()
    ring_cfg = TrackerConfig(scales=(1.0,), size=16, ring_neurons=120)
    f = ring_fitness(DEFAULT_RING, w, config=ring_cfg)
    assert math.isfinite(f) and f <= 0
    cfg = TrackerConfig(scales=(1.0,), size=32, ring_neurons=120, max_speed=1.0)
    f = sheet_fitness(DEFAULT_SHEET, DEFAULT_RING, v, w, config=cfg)
    assert math.isfinite(f) and f <= 0
    # an excitation kernel wider than the sheet is an invalid combination -> worst score
    too_wide = NetworkParams(activation_radius=4, excitation_radius=20, gamma=0.5, phi=1e-3)
    assert sheet_fitness(too_wide, DEFAULT_RING, v, w, config=cfg) == COLLAPSED
    # heavy inhibition kills the bump while settling -> collapsed
    dead = NetworkParams(activation_radius=7, excitation_radius=9, gamma=0.9, phi=0.004)
    assert sheet_fitness(dead, DEFAULT_RING, v, w, config=cfg) == COLLAPSED


def _strip(hist: list[dict]) -> list[dict]:
    return [{k: v for k, v in h.items() if k != "wall_s"} for h in hist]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> dict:
    out = tmp_path_factory.mktemp("tune_full")
    return {"out": out, "res": run_tune(tiny(), out, command="test")}


def test_tiny_tuning_run_improves_and_writes_outputs(tiny_run: dict) -> None:
    res, out = tiny_run["res"], tiny_run["out"]
    assert_a_real_tuning(res)
    sheet, ring = load_network_yaml(out / "tuned_network.yaml")
    Tracker(TrackerConfig(scales=(1.0,), size=32, ring_neurons=120, sheet=sheet, ring=ring, max_speed=1.0))
    for t in ("ring", "sheet"):
        hist = res["history"][t]
        assert len(hist) == 3
        assert all(h["n_evaluated"] == 8 for h in hist)
    for name in ("tuned_network.yaml", "ga_history.csv", "ga_fitness.png", "ga_settings.json", "ga_checkpoint.json"):
        assert (out / name).is_file(), name
    sheet, ring = load_network_yaml(out / "tuned_network.yaml")
    assert sheet.to_dict() == res["sheet"] and ring.to_dict() == res["ring"]
    text = (out / "tuned_network.yaml").read_text()
    assert text.startswith("# ") and "Command: test" in text
    assert [ln.split(":")[0] for ln in text.splitlines() if not ln.startswith("#")] == ["sheet", "ring"]
    info = json.loads((out / "ga_settings.json").read_text())
    assert info["settings"]["seed"] == 0 and info["target"] == "both" and info["compute"]["backend"] == "local"
    rows = (out / "ga_history.csv").read_text().splitlines()
    assert rows[0].startswith("target,generation,best,mean,std,n_collapsed") and len(rows) == 1 + 6


def test_elitism_on_fixed_draws_never_gets_worse_and_is_seeded(tmp_path) -> None:  # type: ignore[no-untyped-def]
    # the same drive for every generation: the kept parents score the same, so best is monotone
    rng = np.random.default_rng(5)
    v, w = draw_velocities(rng, 40, v_range=(0.0, 1.0), w_max=0.1)
    cfg = TrackerConfig(scales=(1.0,), size=32, ring_neurons=120, max_speed=1.0)
    from mcan.fitness import params_from_genome

    def fit(genomes: list[dict], generation: int) -> list[float]:
        return [sheet_fitness(params_from_genome(g, DEFAULT_SHEET), DEFAULT_RING, v, w, config=cfg) for g in genomes]

    settings = GASettings(population=8, generations=3)
    a = run_ga(fit, PAPER_GENES, settings, rng=11)
    best = [h["best"] for h in a.history]
    assert all(y >= x for x, y in itertools.pairwise(best))
    b = run_ga(fit, PAPER_GENES, settings, rng=11)
    assert a.history == b.history


@pytest.mark.parametrize("base", ["default", "authors"])
def test_every_network_preset_can_be_the_base(base: str, tmp_path: Path) -> None:
    assert_a_real_tuning(run_tune(tiny(base=base), tmp_path, command="test"))


def test_same_seed_same_result_on_two_workers(tiny_run: dict, tmp_path) -> None:  # type: ignore[no-untyped-def]
    res = run_tune(tiny(n_jobs=2), tmp_path, command="test")
    ref = tiny_run["res"]
    assert_a_real_tuning(ref)
    assert_a_real_tuning(res)
    assert res["sheet"] == ref["sheet"] and res["ring"] == ref["ring"]
    for t in ("ring", "sheet"):
        assert _strip(res["history"][t]) == _strip(ref["history"][t])


def test_resume_after_interruption_matches_uninterrupted(tiny_run: dict, tmp_path) -> None:  # type: ignore[no-untyped-def]
    part = run_tune(tiny(), tmp_path, stop_after=1, command="test")
    assert not part["completed"]
    ck = json.loads((tmp_path / "ga_checkpoint.json").read_text())
    assert ck["states"]["ring"]["generation"] == 1
    res = run_tune(tiny(), tmp_path, command="test")
    assert res["completed"] and res["resumed_from"] == {"ring": 1, "sheet": 0}
    ref = tiny_run["res"]
    assert_a_real_tuning(ref)
    assert_a_real_tuning(res)
    assert res["sheet"] == ref["sheet"] and res["ring"] == ref["ring"]
    for t in ("ring", "sheet"):
        assert _strip(res["history"][t]) == _strip(ref["history"][t])
    # a checkpoint made with other settings is not resumed
    other = run_tune(tiny(seed=1), tmp_path, command="test")
    assert other["resumed_from"] == {"ring": 0, "sheet": 0}


def test_collapsing_genomes_are_counted(tmp_path) -> None:  # type: ignore[no-untyped-def]
    # phi up to the paper's 5e-3 with wide kernels collapses some random genomes (3 of 8 here)
    genes = [
        GeneConf(name="activation_radius", kind="int", low=1, high=10, sigma=1.0),
        GeneConf(name="excitation_radius", kind="int", low=1, high=10, sigma=1.0),
        GeneConf(name="phi", kind="float", low=1e-3, high=5e-3, sigma=5e-4),
    ]
    res = run_tune(tiny(generations=1, sheet_genes=genes, target="sheet", base="default"), tmp_path, command="test")
    h = res["history"]["sheet"][0]
    assert 0 < h["n_collapsed"] < h["n_evaluated"] == 8
    assert math.isfinite(h["best"]) and math.isfinite(h["mean"])  # the collapsed ones are left out of the mean
    rows = (tmp_path / "ga_history.csv").read_text().splitlines()
    assert rows[1].split(",")[5] == str(h["n_collapsed"])


def test_a_generation_that_entirely_collapses_stops_the_run_saying_why(tmp_path: Path) -> None:
    # every ring genome has gamma <= 0.01: the bump barely moves, so every ring is refused
    genes = [GeneConf(name="gamma", kind="float", low=0.0, high=0.01, sigma=0.001)]
    with pytest.raises(GACollapseError) as info:
        run_tune(tiny(ring_genes=genes), tmp_path, command="test")
    msg = str(info.value)
    assert "\n" not in msg
    assert "every genome of generation 1 collapsed or was refused (8 of 8)" in msg
    assert re.search(r"most common \(\d\): the bump (barely moves|does not move)", msg) and "gamma in [0, 0.01]" in msg
    assert "ga.ring_genes" in msg and "(base network.ring: activation_radius=9" in msg
    assert not (tmp_path / "tuned_network.yaml").exists()


def test_what_no_gene_changes_is_built_before_the_first_generation(tmp_path: Path) -> None:
    # the ring fitness's small sheet must hold a bump: at 8 x 8 the fixed sheet covers it all
    with pytest.raises(ConfigError, match=r"ga\.ring_sheet_size=8: the ring fitness tracker cannot be built: .*bump"):
        check_ga(tiny(ring_sheet_size=8))
    # tuning only the sheets keeps the base ring, which must follow model.max_turn
    slow_ring = tiny(target="sheet")
    slow_ring.network = NetworkConf(ring=ParamsConf(activation_radius=9, excitation_radius=1, gamma=0.2, phi=3e-3,
                                                    iterations=1))
    with pytest.raises(ConfigError, match=r"network\.ring \(held fixed with ga\.target=sheet.*max_turn"):
        check_ga(slow_ring)
    with pytest.raises(ConfigError, match=r"ga\.ring_w_max=3\.0: larger than model\.max_turn=1\.0"):
        cfg = tiny(ring_w_max=3.0)
        cfg.model.max_turn = 1.0
        check_ga(cfg)
    assert not list(tmp_path.iterdir())


def test_bad_target_is_an_error(tmp_path) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ConfigError, match=r"ga\.target='wings'"):
        run_tune(tiny(target="wings"), tmp_path)
    assert not list(tmp_path.iterdir())  # nothing written


def test_the_wide_preset_holds_the_shipped_set_and_the_paper_preset_keeps_the_papers_ranges() -> None:
    from hydra import compose, initialize_config_dir

    from pipeline.config.schema import register, to_object
    from pipeline.run import CONF_DIR

    register()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        wide, paper = (to_object(compose(config_name="config", overrides=[f"ga={g}"])).ga for g in ("wide", "paper"))
    for net, shipped in zip(("sheet", "ring"), SHIPPED, strict=True):
        genes = genes_from_dicts([asdict(g) for g in getattr(wide, f"{net}_genes")])
        assert {g.name for g in genes} == {g.name for g in PAPER_GENES}
        for g in genes:
            assert g.contains(getattr(shipped, g.name)), (net, g, getattr(shipped, g.name))
        assert genes_from_dicts([asdict(g) for g in getattr(paper, f"{net}_genes")]) == PAPER_GENES
    assert wide.population == paper.population == 24 and wide.generations == paper.generations == 20
