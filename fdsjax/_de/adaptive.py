"""ADEA: the adaptive DE of Section 4.2.2 (Algorithm 4, Table 1).

Each generation the population is shuffled into ``groups`` groups of equal size. Inside each
group the individuals are ranked by fitness and split into better / moderate / inferior
individuals, and each draws its mutation strategy from those its class may use:

============  ===============================  =======================
class         strategies (equal probability)   Table 1 (F, CR)
============  ===============================  =======================
better        III (DE/best/1)                  III: 0.5, 0.1
moderate      II or III                        II: 0.8, 0.5
inferior      I, II or III                     I: 1.0, 0.9
============  ===============================  =======================

Readings of the paper fixed here:

- class sizes: in a group of ``S`` individuals, the ``round(S / 3)`` fittest are better, the
  ``round(S / 3)`` least fit are inferior, the rest moderate (``S = 10``: 3 / 4 / 3; ``S = 2``:
  1 / 0 / 1; ``S = 1``: moderate). Fitness ties are broken by the random group order;
- ``x_best`` in strategies II and III is the whole population's best, not the group's
  (the groups only decide who uses which strategy);
- strategy II is "DE/target-to-best/2" exactly as printed in Algorithm 4,
  ``x_i + F (x_best - x_i) + F (x_r2 - x_r3)`` (one difference vector despite the "/2");
- Table 1 prints the DE/best/1 row twice (with ``CR = 0.5`` and ``CR = 0.1``); we read the
  duplicate as a typesetting artefact and give III ``CR = 0.1``;
- crossover, bound handling and selection are those of :mod:`fdsjax._de.base`.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float, Int, PRNGKeyArray, UInt32

from .._xla import where
from .base import (
    BEST_1,
    N_STRATEGIES,
    TARGET_TO_BEST_2,
    AbstractSolver,
    Info,
    Problem,
    State,
    as_float_array,
    check_int,
    check_rates,
    de_accept,
    de_trials,
    random_words,
    stable_ranks,
    words_to_uniform,
)

__all__ = ["ADEA", "BETTER", "INFERIOR", "MODERATE", "classify", "draw_strategies"]

#: Fitness classes of Algorithm 4.
BETTER, MODERATE, INFERIOR = 0, 1, 2


def classify(
    words: UInt32[Array, " NP"], fitness: Float[Array, " NP"], groups: int
) -> tuple[Int[Array, " NP"], Int[Array, " NP"]]:
    """Algorithm 4, lines 1-2: random equal groups, then better / moderate / inferior by rank.

    The division into groups is the permutation that sorts ``words``: individual ``i`` goes to
    group ``rank(words_i) // S`` (``S = NP / groups``), a uniformly random equal division.

    Args:
        words: ``[NP]`` uniform random 32-bit words (the random division into groups).
        fitness: ``[NP]`` fitness values (lower is better, no NaN).
        groups: number of groups; ``NP % groups == 0``.

    Returns:
        ``(group, klass)``, each ``[NP]`` int32: the group of each individual and its class
        (:data:`BETTER`, :data:`MODERATE`, :data:`INFERIOR`). In a group of size ``S`` the
        ``round(S / 3)`` lowest fitness values are better, the ``round(S / 3)`` highest
        inferior.
    """
    n = fitness.shape[0]
    groups = check_int("groups", groups, 1)
    if n % groups:
        raise ValueError(f"groups={groups} must divide the population size {n}")
    size = n // groups
    edge = (2 * size + 3) // 6  # round(size / 3); size / 3 is never exactly x.5
    # Individual i sits at slot pos[i] of a uniformly random permutation; slots [g S, (g+1) S)
    # form group g.
    pos = stable_ranks(words)
    slot_holds = jnp.zeros(n, jnp.int32).at[pos].set(jnp.arange(n, dtype=jnp.int32))
    rank = stable_ranks(fitness[slot_holds].reshape(groups, size)).reshape(n)
    klass_slots = where(rank < edge, BETTER, where(rank >= size - edge, INFERIOR, MODERATE))
    klass = klass_slots[pos].astype(jnp.int32)
    group = pos // size
    return group, klass


def draw_strategies(words: UInt32[Array, " NP"], klass: Int[Array, " NP"]) -> Int[Array, " NP"]:
    """Algorithm 4, lines 3-11: each individual's strategy code from its class.

    Better → III; moderate → II or III (1/2 each); inferior → I, II or III (1/3 each).

    Args:
        words: ``[NP]`` uniform random 32-bit words (one draw per individual).
        klass: ``[NP]`` classes from :func:`classify`.

    Returns:
        ``[NP]`` int32 strategy codes (``0`` = I, ``1`` = II, ``2`` = III).
    """
    u = words_to_uniform(words)
    moderate = TARGET_TO_BEST_2 + (u >= 0.5)
    inferior = jnp.minimum(jnp.floor(3 * u), N_STRATEGIES - 1)
    s = where(klass == BETTER, BEST_1, where(klass == MODERATE, moderate, inferior))
    return s.astype(jnp.int32)


class ADEA(AbstractSolver):
    """Adaptive differential evolution (Section 4.2.2, Algorithm 4, Table 1).

    Attributes:
        population: population size ``NP >= 4`` (static).
        groups: number of equal random groups per generation; must divide ``NP`` (static).
        F: scale factors of strategies I, II, III, shape ``[3]`` (an array leaf: vmap over it).
        CR: crossover rates of strategies I, II, III in ``[0, 1]``, shape ``[3]``.
    """

    population: int = eqx.field(static=True, default=50)
    groups: int = eqx.field(static=True, default=5)
    F: Float[Array, "*batch 3"] = eqx.field(converter=as_float_array, default=(1.0, 0.8, 0.5))
    CR: Float[Array, "*batch 3"] = eqx.field(converter=as_float_array, default=(0.9, 0.5, 0.1))

    def __check_init__(self):
        check_int("population", self.population, 4)
        check_int("groups", self.groups, 1)
        if self.population % self.groups:
            raise ValueError(
                f"groups={self.groups} must divide population={self.population} "
                "(Algorithm 4 splits the population into groups of equal size)"
            )
        for name, value in (("F", self.F), ("CR", self.CR)):
            if value.shape[-1:] != (N_STRATEGIES,):
                raise ValueError(
                    f"{name} must have shape [3] (strategies I, II, III), got {value.shape}"
                )
        check_rates("F", self.F, lo=0.0, hi=None)
        check_rates("CR", self.CR, lo=0.0, hi=1.0)

    def strategies(
        self, key: PRNGKeyArray, fitness: Float[Array, " NP"]
    ) -> tuple[Int[Array, " NP"], Int[Array, " NP"], Int[Array, " NP"]]:
        """The per-individual ``(group, klass, strategy)`` of one generation (Algorithm 4)."""
        return self._strategies(random_words(key, (fitness.shape[0], 2)), fitness)

    def _strategies(self, words, fitness):
        group, klass = classify(words[:, 0], fitness, self.groups)
        return group, klass, draw_strategies(words[:, 1], klass)

    def propose(self, key: PRNGKeyArray, state: State, problem: Problem):
        if self.F.shape != (N_STRATEGIES,) or self.CR.shape != (N_STRATEGIES,):
            raise ValueError(
                f"ADEA.F and ADEA.CR must have shape [3] inside solve, got {self.F.shape} and "
                f"{self.CR.shape}; to run several settings, jax.vmap over solve"
            )
        # One flat draw per generation: the groups and strategies (2 words per individual),
        # then mutation and crossover (D + 4); one random-number program instead of three.
        n, d = state.population.shape
        words = random_words(key, (n, 2 + 3 + d + 1))
        _, _, s = self._strategies(words[:, :2], state.fitness)
        return de_trials(words[:, 2:], state, problem, s, self.F[s], self.CR[s]), s

    def accept(self, state: State, trials, f, e, aux, problem: Problem) -> tuple[State, Info]:
        return de_accept(state, trials, f, aux)
