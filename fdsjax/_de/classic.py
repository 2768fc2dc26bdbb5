"""Classic differential evolution with one fixed mutation strategy (Section 2.2, Eq. 1-7).

``DE(strategy=...)`` runs the textbook loop with one of the three strategies of Eq. (3)-(5):

- ``"rand1"``, DE/rand/1, Eq. (3): ``x_r1 + F (x_r2 - x_r3)``;
- ``"best1"``, DE/best/1, Eq. (4): ``x_best + F (x_r1 - x_r2)``;
- ``"current_to_best1"``, DE/current-to-best/1, Eq. (5): ``x_i + F (x_best - x_i + x_r1 - x_r2)``.

It shares every operator with :class:`~fdsjax._de.adaptive.ADEA` (:mod:`fdsjax._de.base`);
the difference vector is drawn as ``x_r2 - x_r3`` there, which for uniformly random distinct
indices is the same random vector as Eq. (4)-(5)'s ``x_r1 - x_r2``.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float, PRNGKeyArray

from .base import (
    BEST_1,
    RAND_1,
    TARGET_TO_BEST_2,
    AbstractSolver,
    Info,
    Problem,
    State,
    as_float_array,
    check_int,
    check_rates,
    de_accept,
    de_propose,
)

__all__ = ["DE", "STRATEGIES"]

#: Strategy name → strategy code of :func:`fdsjax._de.base.mutate` (and slot in
#: ``Info.strategy_counts``): current-to-best/1 is Algorithm 4's strategy II formula.
STRATEGIES = {"rand1": RAND_1, "best1": BEST_1, "current_to_best1": TARGET_TO_BEST_2}


class DE(AbstractSolver):
    """Classic DE: one mutation strategy (Eq. 3-5), binomial crossover (Eq. 6), greedy selection.

    Attributes:
        strategy: ``"rand1"``, ``"best1"`` or ``"current_to_best1"`` (static).
        population: population size ``NP >= 4`` (static).
        F: the scale factor, a float scalar array leaf (vmap over it).
        CR: the crossover rate in ``[0, 1]``, a float scalar array leaf.
    """

    strategy: str = eqx.field(static=True, default="rand1")
    population: int = eqx.field(static=True, default=50)
    F: Float[Array, "*batch"] = eqx.field(converter=as_float_array, default=0.5)
    CR: Float[Array, "*batch"] = eqx.field(converter=as_float_array, default=0.9)

    def __check_init__(self):
        if self.strategy not in STRATEGIES:
            raise ValueError(f"strategy must be one of {sorted(STRATEGIES)}, got {self.strategy!r}")
        check_int("population", self.population, 4)
        check_rates("F", self.F, lo=0.0, hi=None)
        check_rates("CR", self.CR, lo=0.0, hi=1.0)

    def propose(self, key: PRNGKeyArray, state: State, problem: Problem):
        if self.F.shape != () or self.CR.shape != ():
            raise ValueError(
                f"DE.F and DE.CR must be scalars inside solve, got shapes {self.F.shape} and "
                f"{self.CR.shape}; to run several settings, jax.vmap over solve"
            )
        n = self.population
        s = jnp.full((n,), STRATEGIES[self.strategy], jnp.int32)
        u = de_propose(key, state, problem, s, jnp.broadcast_to(self.F, (n,)),
                       jnp.broadcast_to(self.CR, (n,)))
        return u, s

    def accept(self, state: State, trials, f, e, aux, problem: Problem) -> tuple[State, Info]:
        return de_accept(state, trials, f, aux)
