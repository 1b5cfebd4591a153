"""Genetic algorithm minimiser, as the paper uses for F_pose (Sect. 2.3.1).

The paper gives the population (40), the number of generations (100) and the
initial population (uniform within +-10 deg, +-10 mm, +-0.1 scale of the start
pose) but not the operators. The paper's GA was most likely MATLAB's ``ga``;
this implementation uses that solver's documented defaults for everything the
paper leaves open, so "paper mode" is the published method with a standard
GA, not a tuned one:

* **Fitness scaling**: rank scaling, expectation ``1 / sqrt(rank)`` normalised.
* **Selection**: stochastic universal sampling on the scaled expectation.
* **Elitism**: the ``elite_count`` best individuals (``ceil(0.05 P)`` = 2)
  pass unchanged to the next generation.
* **Crossover**: a fraction ``crossover_fraction`` (0.8) of the other
  children are made by scattered crossover: each gene taken from one of two
  selected parents by a fair coin.
* **Mutation**: the remaining children are a selected parent plus Gaussian
  noise whose standard deviation is ``scale * (1 - shrink * g / G)`` times the
  initial range of each gene (``scale = shrink = 1``): wide at first, zero at
  the last generation ``G``.
* **Stopping**: exactly ``generations`` generations (the paper's maximum).

The whole population is evaluated in one call of the objective, so a
vectorised objective evaluates 40 poses at once. Only individuals not seen
before are passed to it: a third of the children of a typical tracking run
repeat an earlier individual exactly (scattered crossover of two equal
parents, or a coin that takes every gene from one), and their cost is taken
from the earlier evaluation. The objective must therefore give each
individual's cost from that individual alone (as every cost of this package
does, to the bit); the result is then the same as evaluating every child.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from femtrack_core._checks import as_array, positive, positive_int


@dataclass(frozen=True)
class GAConfig:
    """Settings of :func:`minimise_ga` (defaults: the paper and MATLAB ``ga``)."""

    population_size: int = 40
    generations: int = 100
    elite_count: int = 2
    crossover_fraction: float = 0.8
    mutation_scale: float = 1.0
    mutation_shrink: float = 1.0

    def __post_init__(self):
        positive_int("population_size", self.population_size)
        positive_int("generations", self.generations)
        if not 0 <= self.elite_count < self.population_size:
            raise ValueError(f"elite_count: expected 0 <= elite_count < population_size="
                             f"{self.population_size}, got {self.elite_count}")
        if not 0.0 <= self.crossover_fraction <= 1.0:
            raise ValueError(f"crossover_fraction: expected a value in [0, 1], got {self.crossover_fraction}")
        positive("mutation_scale", self.mutation_scale)
        if not 0.0 <= self.mutation_shrink <= 1.0:
            raise ValueError(f"mutation_shrink: expected a value in [0, 1], got {self.mutation_shrink}")


@dataclass(frozen=True)
class GAResult:
    """Outcome of :func:`minimise_ga`.

    Attributes
    ----------
    best : (D,) float
        Best individual found (over all generations).
    best_cost : float
    generations : int
        Generations run.
    evaluations : int
        Individuals the objective evaluated (each distinct individual once).
    repeats : int
        Children equal to an individual evaluated before, whose cost was reused.
    population : (P, D) float
        Final population (its spread is a crude uncertainty estimate).
    population_costs : (P,) float
    history : (generations + 1,) float
        Best cost after the initial population and after each generation.
    """

    best: np.ndarray
    best_cost: float
    generations: int
    evaluations: int
    repeats: int
    population: np.ndarray
    population_costs: np.ndarray
    history: np.ndarray


def minimise_ga(objective: Callable[[np.ndarray], np.ndarray], centre, half_range,
                rng: np.random.Generator, config: GAConfig = GAConfig()) -> GAResult:
    """Minimise ``objective`` with the genetic algorithm described above.

    Parameters
    ----------
    objective : callable
        ``objective(population (P, D)) -> costs (P,)``; ``inf`` marks an
        infeasible individual. Each cost must depend on its individual only
        (it is not evaluated again when the individual repeats).
    centre : (D,) float
        Start point; the initial population is uniform in ``centre +- half_range``.
    half_range : (D,) float
        Half-width of the initial range per gene (> 0).
    rng : numpy.random.Generator
        Source of randomness (seed it for reproducible runs).
    config : GAConfig

    Returns
    -------
    GAResult
    """
    centre = as_array("centre", centre, (None,))
    half_range = as_array("half_range", half_range, (len(centre),))
    if np.any(half_range <= 0):
        raise ValueError(f"half_range: expected values > 0, got {half_range.tolist()}")
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng: expected numpy.random.Generator, got {type(rng).__name__}")
    size = config.population_size
    n_crossover = int(round(config.crossover_fraction * (size - config.elite_count)))
    n_mutation = size - config.elite_count - n_crossover

    population = centre + rng.uniform(-1.0, 1.0, (size, len(centre))) * half_range
    seen: dict[bytes, float] = {}
    costs = _evaluate(objective, population, seen)
    best_index = int(np.argmin(costs))
    best, best_cost = population[best_index].copy(), float(costs[best_index])
    history = [best_cost]

    for generation in range(1, config.generations + 1):
        order = np.argsort(costs, kind="stable")
        # Rank scaling: expectation proportional to 1/sqrt(rank), ranks from 1.
        expectation = 1.0 / np.sqrt(np.arange(1, size + 1))
        expectation *= (n_crossover * 2 + n_mutation) / expectation.sum()
        parents = order[_stochastic_uniform(expectation, 2 * n_crossover + n_mutation, rng)]
        rng.shuffle(parents)

        elites = population[order[:config.elite_count]]
        first, second = population[parents[:n_crossover]], population[parents[n_crossover:2 * n_crossover]]
        coin = rng.random(first.shape) < 0.5
        crossover_children = np.where(coin, first, second)
        sigma = config.mutation_scale * (1.0 - config.mutation_shrink * generation / config.generations)
        mutants = population[parents[2 * n_crossover:]]
        mutation_children = mutants + rng.normal(0.0, 1.0, mutants.shape) * sigma * 2.0 * half_range

        children = np.vstack([crossover_children, mutation_children])
        child_costs = _evaluate(objective, children, seen)
        population = np.vstack([elites, children])
        costs = np.concatenate([costs[order[:config.elite_count]], child_costs])
        index = int(np.argmin(costs))
        if costs[index] < best_cost:
            best, best_cost = population[index].copy(), float(costs[index])
        history.append(best_cost)

    evaluated = size + config.generations * (size - config.elite_count)
    return GAResult(best, best_cost, config.generations, len(seen), evaluated - len(seen), population, costs,
                    np.array(history))


def _evaluate(objective, population: np.ndarray, seen: dict) -> np.ndarray:
    """Costs of ``population`` (P, D); the objective sees only the rows not in ``seen`` (cost by row bytes)."""
    keys = [row.tobytes() for row in population]
    new = {}
    for index, key in enumerate(keys):
        if key not in seen and key not in new:
            new[key] = index
    if new:
        rows = population[list(new.values())]
        costs = np.asarray(objective(rows), dtype=float).reshape(-1)
        if costs.shape != (len(rows),):
            raise ValueError(f"objective: expected {len(rows)} costs, got shape {costs.shape}")
        if np.any(np.isnan(costs)):
            raise ValueError("objective: returned NaN; return inf for infeasible individuals")
        seen.update(zip(new, costs.tolist()))
    return np.array([seen[key] for key in keys])


def _stochastic_uniform(expectation: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """Stochastic universal sampling: ``count`` equally spaced pointers on the wheel."""
    wheel = np.cumsum(expectation)
    step = wheel[-1] / count
    pointers = rng.uniform(0.0, step) + step * np.arange(count)
    return np.minimum(np.searchsorted(wheel, pointers, side="right"), len(expectation) - 1)
