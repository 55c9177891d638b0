"""Genetic algorithm that tunes the attractor-network parameters (paper section III-D, Algorithm 1).

The algorithm, as the paper states it (Algorithm 1)::

    generate the initial population P (N genomes)
    while generation < max generation:
        fitnesses <- f(P_i) for every i in P
        parents   <- top 25 % of P ordered by fitness
        clone each parent into three children
        for each child g: mutate with probability r_m by N(0, mu), redrawn until inside rho

Readings made here (documented choices):

* **Elitism.** With N = 24 the top 25 % are 6 parents, and 6 x 3 = 18 children; the parents
  themselves are kept as well, so the population stays at 6 + 18 = 24 and the best genome is
  never lost (with a deterministic fitness on fixed inputs the best fitness never gets worse).
  ``keep_parents=False`` gives the literal reading, where the population is the children
  alone; then ``population`` must equal ``n_parents * children_per_parent``.
* **Per-gene mutation.** Each gene of each child mutates independently with probability
  ``mutation_rate`` (r_m), by Gaussian noise of its own size ``sigma`` (mu); a mutated value
  outside the gene's range is *redrawn* (not clipped) until it falls inside.
* **Integer genes** (A, E and the iterations if tuned) mutate by a rounded Gaussian step
  ``round(N(0, sigma))`` that is forced to at least +-1 (random sign) when it rounds to 0, so a
  mutated integer gene always changes.
* **Collapsed genomes.** A fitness that is not finite (``-inf`` for a network whose bump dies)
  ranks last; such genomes are counted per generation (``n_collapsed``) and left out of the
  mean and standard deviation.
* The result is the fittest genome of the last evaluated generation.

The module is pure numpy: the fitness is a caller-supplied *batch* function that evaluates a
list of genomes, so the caller decides how to parallelise (see :mod:`pipeline.stages.tune`). The whole
run state (:class:`GAState`) is JSON-serialisable, including the generator state
(``bit_generator.state``), so an interrupted run resumes exactly.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from mcan.errors import ConfigError

FloatArray = NDArray[np.float64]
Genome = dict[str, int | float]
#: ``fitness_fn_batch(genomes, generation) -> fitnesses`` (higher is better; -inf = collapsed).
BatchFitness = Callable[[list[Genome], int], Sequence[float]]

__all__ = [
    "PAPER_GENES",
    "BatchFitness",
    "GASettings",
    "GAState",
    "GeneSpec",
    "Genome",
    "generation_stats",
    "genes_from_dicts",
    "init_population",
    "mutate",
    "next_generation",
    "population_to_genomes",
    "run_ga",
    "select_parents",
]


@dataclass(frozen=True)
class GeneSpec:
    """One gene of the genome: its name, type, search range (rho) and mutation size (mu).

    Attributes
    ----------
    name:
        Field of :class:`mcan.params.NetworkParams` the gene sets.
    kind:
        ``"int"`` or ``"float"``.
    low, high:
        Inclusive search range.
    sigma:
        Standard deviation of the Gaussian mutation (for integer genes, in integer units).
    """

    name: str
    kind: Literal["int", "float"]
    low: float
    high: float
    sigma: float

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ConfigError(f"gene name must be a non-empty string, got {self.name!r}")
        if self.kind not in ("int", "float"):
            raise ConfigError(f"gene {self.name}: kind must be 'int' or 'float', got {self.kind!r}")
        for attr in ("low", "high", "sigma"):
            val = getattr(self, attr)
            if isinstance(val, bool) or not isinstance(val, int | float) or not math.isfinite(val):
                raise ConfigError(f"gene {self.name}: {attr} must be a finite number, got {val!r}")
            object.__setattr__(self, attr, float(val))
        if self.high < self.low:
            raise ConfigError(f"gene {self.name}: range [{self.low}, {self.high}] is empty")
        if self.sigma <= 0:
            raise ConfigError(f"gene {self.name}: sigma must be > 0, got {self.sigma}")
        if self.kind == "int" and (self.low != int(self.low) or self.high != int(self.high)):
            raise ConfigError(
                f"gene {self.name}: integer gene needs integer bounds: [{self.low}, {self.high}]"
            )

    def contains(self, value: float) -> bool:
        """Whether ``value`` lies inside the gene's range (and is integral for an integer gene)."""
        if self.kind == "int" and value != round(value):
            return False
        return self.low <= value <= self.high

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (for configs and logs)."""
        return asdict(self)


#: The paper's genes and ranges (section IV-A): A, E in [1, 10], gamma in [0, 1],
#: phi in [1e-5, 5e-3]. The mutation sizes are this project's choice (about a tenth of each range).
PAPER_GENES: tuple[GeneSpec, ...] = (
    GeneSpec("activation_radius", "int", 1, 10, 1.0),
    GeneSpec("excitation_radius", "int", 1, 10, 1.0),
    GeneSpec("gamma", "float", 0.0, 1.0, 0.1),
    GeneSpec("phi", "float", 1e-5, 5e-3, 5e-4),
)


def genes_from_dicts(items: Sequence[GeneSpec | dict[str, Any]]) -> tuple[GeneSpec, ...]:
    """Build gene specs from config mappings (``{name, kind, low, high, sigma}``).

    Raises
    ------
    ConfigError
        On a missing or unknown key, a bad value, or a duplicated gene name.
    """
    out: list[GeneSpec] = []
    for item in items:
        if isinstance(item, GeneSpec):
            out.append(item)
            continue
        try:
            out.append(GeneSpec(**dict(item)))
        except TypeError as exc:
            raise ConfigError(f"bad gene spec {item!r}: {exc}") from exc
    names = [g.name for g in out]
    if len(set(names)) != len(names):
        raise ConfigError(f"duplicated gene names in {names}")
    if not out:
        raise ConfigError("at least one gene is needed")
    return tuple(out)


@dataclass
class GASettings:
    """Settings of Algorithm 1: the one definition of them (the pipeline's ``ga`` config group
    extends this class with what the algorithm is run on).

    Attributes
    ----------
    population:
        Genomes per generation (N; paper: 24).
    generations:
        Generations evaluated (paper: 20).
    parent_fraction:
        Fraction of the population kept as parents (paper: top 25 %).
    children_per_parent:
        Children cloned from each parent (paper: 3).
    mutation_rate:
        Probability r_m that a gene of a child mutates.
    keep_parents:
        Keep the parents in the next generation (elitism; see the module notes).
    max_redraws:
        Redraws of an out-of-range mutation before giving up and keeping the old value.
    """

    population: int = 24
    generations: int = 20
    parent_fraction: float = 0.25
    children_per_parent: int = 3
    mutation_rate: float = 0.5
    keep_parents: bool = True
    max_redraws: int = 1000

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Check every setting and their consistency.

        Raises
        ------
        ConfigError
            Naming the setting and its value.
        """
        for name, lo in (
            ("population", 2),
            ("generations", 1),
            ("children_per_parent", 1),
            ("max_redraws", 1),
        ):
            val = getattr(self, name)
            if isinstance(val, bool) or not isinstance(val, int) or val < lo:
                raise ConfigError(f"GA setting {name}={val!r}: must be an integer >= {lo}")
        for name in ("parent_fraction", "mutation_rate"):
            val = getattr(self, name)
            if isinstance(val, bool) or not isinstance(val, int | float) or not 0.0 <= val <= 1.0:
                raise ConfigError(f"GA setting {name}={val!r}: must be in [0, 1]")
        if not self.parent_fraction > 0.0:
            raise ConfigError(f"GA setting parent_fraction={self.parent_fraction!r}: must be > 0")
        expected = self.n_parents * (self.children_per_parent + int(self.keep_parents))
        if expected != self.population:
            raise ConfigError(
                f"GA setting population={self.population!r} inconsistent: {self.n_parents} parents x "
                f"({self.children_per_parent} children"
                f"{' + the parent itself' if self.keep_parents else ''}) = {expected} genomes, "
                "but population is "
                f"{self.population}; with keep_parents the population must be "
                f"n_parents * (children_per_parent + 1) (paper: 6 * (3 + 1) = 24)"
            )

    @property
    def n_parents(self) -> int:
        """Number of parents: ``round(population * parent_fraction)``, at least 1."""
        return max(1, round(self.population * self.parent_fraction))

    def to_dict(self) -> dict[str, Any]:
        """The settings of Algorithm 1 as a plain dict (a subclass's extra fields left out)."""
        return {f.name: getattr(self, f.name) for f in fields(GASettings)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GASettings:
        """Build from a mapping; unknown keys are an error."""
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ConfigError(f"unknown GA setting(s) {sorted(unknown)}")
        return cls(**d)


# --------------------------------------------------------------------------------------------
# operators
# --------------------------------------------------------------------------------------------
def init_population(genes: Sequence[GeneSpec], n: int, rng: np.random.Generator) -> FloatArray:
    """Initial population (Algorithm 1, line 1): each gene uniform over its range.

    Returns
    -------
    numpy.ndarray
        Shape ``(n, len(genes))``; integer genes hold integral values.
    """
    pop = np.empty((n, len(genes)))
    for j, g in enumerate(genes):
        if g.kind == "int":
            pop[:, j] = rng.integers(int(g.low), int(g.high) + 1, size=n)
        else:
            pop[:, j] = rng.uniform(g.low, g.high, size=n)
    return pop


def _mutate_gene(value: float, gene: GeneSpec, rng: np.random.Generator, max_redraws: int) -> float:
    if gene.low == gene.high:
        return value
    for _ in range(max_redraws):
        if gene.kind == "int":
            step = round(float(rng.normal(0.0, gene.sigma)))
            if step == 0:
                step = 1 if rng.random() < 0.5 else -1
            new = value + step
        else:
            new = value + float(rng.normal(0.0, gene.sigma))
        if gene.low <= new <= gene.high:
            return float(new)
    return value


def mutate(
    genome: FloatArray,
    genes: Sequence[GeneSpec],
    rng: np.random.Generator,
    *,
    rate: float,
    max_redraws: int = 1000,
) -> FloatArray:
    """Mutate a copy of one genome (Algorithm 1, the inner ``for`` loop).

    Each gene mutates with probability ``rate`` (r_m) by Gaussian noise of its ``sigma`` (mu),
    redrawn until the value lies inside the gene's range. An integer gene moves by
    ``round(N(0, sigma))``, forced to +-1 when that rounds to 0, so it always changes (unless
    its range holds a single value).

    Parameters
    ----------
    genome:
        Gene values, shape ``(len(genes),)``.
    genes:
        Gene specs (ranges rho and mutation sizes mu).
    rng:
        Random generator.
    rate:
        Mutation probability per gene.
    max_redraws:
        Redraws before giving up on an out-of-range mutation (the gene then keeps its value).
    """
    out = np.array(genome, dtype=np.float64, copy=True)
    for j, g in enumerate(genes):
        if rng.random() < rate:
            out[j] = _mutate_gene(float(out[j]), g, rng, max_redraws)
    return out


def _sanitize(fitness: Sequence[float] | FloatArray) -> FloatArray:
    f = np.asarray(fitness, dtype=np.float64).copy()
    f[~np.isfinite(f)] = -np.inf
    return f


def select_parents(fitness: Sequence[float] | FloatArray, n_parents: int) -> NDArray[np.int64]:
    """Indices of the ``n_parents`` fittest genomes, best first (Algorithm 1, line 4).

    Non-finite fitnesses (collapsed genomes) rank last; ties keep the population order.
    """
    f = _sanitize(fitness)
    order = np.argsort(-f, kind="stable")
    return np.asarray(order[:n_parents], dtype=np.int64)


def next_generation(
    population: FloatArray,
    fitness: Sequence[float] | FloatArray,
    genes: Sequence[GeneSpec],
    settings: GASettings,
    rng: np.random.Generator,
) -> FloatArray:
    """Build the next population from an evaluated one (Algorithm 1, lines 4-9).

    The top ``n_parents`` genomes are selected; each is cloned into ``children_per_parent``
    children that are mutated. The next population is the parents (best first, if
    ``keep_parents``) followed by the children of parent 1, parent 2, ...
    """
    parents = population[select_parents(fitness, settings.n_parents)]
    rows: list[FloatArray] = [p.copy() for p in parents] if settings.keep_parents else []
    for p in parents:
        for _ in range(settings.children_per_parent):
            rows.append(
                mutate(p, genes, rng, rate=settings.mutation_rate, max_redraws=settings.max_redraws)
            )
    return np.vstack(rows)


def population_to_genomes(population: FloatArray, genes: Sequence[GeneSpec]) -> list[Genome]:
    """The population as a list of ``{gene name: value}`` (integer genes as ``int``)."""
    out: list[Genome] = []
    for row in population:
        out.append(
            {
                g.name: (round(float(v)) if g.kind == "int" else float(v))
                for g, v in zip(genes, row, strict=True)
            }
        )
    return out


def generation_stats(fitness: Sequence[float] | FloatArray) -> dict[str, float | int]:
    """Best, mean and std of the finite fitnesses, and the number of collapsed (non-finite) ones."""
    f = np.asarray(fitness, dtype=np.float64)
    ok = f[np.isfinite(f)]
    return {
        "best": float(ok.max()) if ok.size else -math.inf,
        "mean": float(ok.mean()) if ok.size else math.nan,
        "std": float(ok.std()) if ok.size else math.nan,
        "n_collapsed": int(f.size - ok.size),
        "n_evaluated": int(f.size),
    }


# --------------------------------------------------------------------------------------------
# run
# --------------------------------------------------------------------------------------------
@dataclass
class GAState:
    """Everything needed to continue a run; JSON-serialisable via :meth:`to_dict`.

    Attributes
    ----------
    generation:
        Number of generations evaluated so far.
    population:
        The population to evaluate next, shape ``(N, n_genes)``.
    rng_state:
        ``bit_generator.state`` of the algorithm's generator after building ``population``.
    bit_generator:
        Name of the bit generator class (``"PCG64"``).
    history:
        One record per evaluated generation: ``generation``, ``best``, ``mean``, ``std``,
        ``n_collapsed``, ``n_evaluated`` and ``best_genome``.
    last_population, last_fitness:
        The last evaluated population and its fitnesses (empty before the first generation).
    """

    generation: int
    population: FloatArray
    rng_state: dict[str, Any]
    bit_generator: str = "PCG64"
    history: list[dict[str, Any]] = field(default_factory=list)
    last_population: FloatArray = field(default_factory=lambda: np.empty((0, 0)))
    last_fitness: FloatArray = field(default_factory=lambda: np.empty(0))

    def best(self, genes: Sequence[GeneSpec]) -> tuple[Genome, float]:
        """Fittest genome of the last evaluated generation and its fitness."""
        if self.last_fitness.size == 0:
            raise ValueError("no generation has been evaluated yet")
        i = int(select_parents(self.last_fitness, 1)[0])
        return population_to_genomes(self.last_population[i : i + 1], genes)[0], float(
            self.last_fitness[i]
        )

    def rng(self) -> np.random.Generator:
        """A generator restored from :attr:`rng_state`."""
        bg = getattr(np.random, self.bit_generator)()
        bg.state = self.rng_state
        return np.random.Generator(bg)

    def to_dict(self) -> dict[str, Any]:
        """Plain, JSON-serialisable dict (non-finite fitnesses become ``None``)."""

        def _f(x: float) -> float | None:
            return float(x) if math.isfinite(x) else None

        return {
            "generation": self.generation,
            "population": self.population.tolist(),
            "rng_state": _jsonable(self.rng_state),
            "bit_generator": self.bit_generator,
            "history": [_jsonable(h) for h in self.history],
            "last_population": self.last_population.tolist(),
            "last_fitness": [_f(x) for x in self.last_fitness.tolist()],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GAState:
        """Inverse of :meth:`to_dict`."""
        lf = np.array(
            [-math.inf if x is None else float(x) for x in d.get("last_fitness", [])],
            dtype=np.float64,
        )
        lp = np.array(d.get("last_population", []), dtype=np.float64)
        history = [
            {
                k: (
                    math.nan
                    if v is None and k in ("mean", "std")
                    else -math.inf
                    if v is None and k == "best"
                    else v
                )
                for k, v in h.items()
            }
            for h in d.get("history", [])
        ]
        return cls(
            generation=int(d["generation"]),
            population=np.array(d["population"], dtype=np.float64),
            rng_state=d["rng_state"],
            bit_generator=d.get("bit_generator", "PCG64"),
            history=history,
            last_population=lp.reshape(len(lf), -1) if lf.size else np.empty((0, 0)),
            last_fitness=lf,
        )


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating | float):
        x = float(obj)
        return x if math.isfinite(x) else None
    return obj


def run_ga(
    fitness_fn_batch: BatchFitness,
    genes: Sequence[GeneSpec],
    settings: GASettings,
    *,
    state: GAState | None = None,
    rng: np.random.Generator | int = 0,
    on_generation: Callable[[GAState], None] | None = None,
) -> GAState:
    """Run Algorithm 1 until ``settings.generations`` generations have been evaluated.

    Parameters
    ----------
    fitness_fn_batch:
        ``f(genomes, generation) -> fitnesses``: evaluates the whole population of one
        generation (a list of ``{gene: value}``); higher is better, ``-inf`` marks a collapsed
        network. The caller chooses how to parallelise it.
    genes:
        Gene specs (names, types, ranges rho, mutation sizes mu).
    settings:
        Algorithm settings.
    state:
        A state from an earlier (interrupted) run to continue; the generator state inside it
        is restored, so the continued run is identical to an uninterrupted one.
    rng:
        Generator of a fresh run, or its seed (``numpy.random.default_rng(rng)``); ignored
        when ``state`` is given.
    on_generation:
        Called with the state after every evaluated generation (e.g. to write a checkpoint or
        log); an exception raised here stops the run, and the state passed in can resume it.

    Returns
    -------
    GAState
        The final state; :meth:`GAState.best` gives the fittest genome of the last generation.
    """
    genes = tuple(genes)
    if state is None:
        gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        pop = init_population(genes, settings.population, gen)
        state = GAState(
            generation=0,
            population=pop,
            rng_state=dict(gen.bit_generator.state),
            bit_generator=type(gen.bit_generator).__name__,
        )
    else:
        if state.population.shape != (settings.population, len(genes)):
            raise ConfigError(
                f"GA state holds a population of shape {state.population.shape}, expected "
                f"({settings.population}, {len(genes)}) for these settings and genes"
            )
        gen = state.rng()
    while state.generation < settings.generations:
        g = state.generation
        genomes = population_to_genomes(state.population, genes)
        fit = _sanitize(fitness_fn_batch(genomes, g))
        if fit.shape != (len(genomes),):
            raise ValueError(
                f"fitness function returned {fit.shape[0] if fit.ndim else 0} values "
                f"for {len(genomes)} genomes"
            )
        stats = generation_stats(fit)
        best_i = int(select_parents(fit, 1)[0])
        record: dict[str, Any] = {"generation": g, **stats, "best_genome": genomes[best_i]}
        new_pop = next_generation(state.population, fit, genes, settings, gen)
        state = GAState(
            generation=g + 1,
            population=new_pop,
            rng_state=dict(gen.bit_generator.state),
            bit_generator=state.bit_generator,
            history=[*state.history, record],
            last_population=state.population.copy(),
            last_fitness=fit,
        )
        if on_generation is not None:
            on_generation(state)
    return state
