"""MSFDE: multi-strategy fusion DE with adaptive F and CR (Experiment 4's peer, Table 8).

The paper names MSFDE ("multi-strategy fusion DEA", mutation rate P_c = 0.8, crossover rate
S_c = 0.25, its reference [2]) but gives no details, and its reference could not be found here.
This is the published idea as closely as it can be known: a SaDE-style method (Qin, Huang and
Suganthan, "Differential evolution algorithm with strategy adaptation for global numerical
optimization", IEEE TEVC 13(2), 2009). Every assumption is listed here and in
configs/README.md ("Compared algorithms"):

- **Strategy pool** (SaDE's four): rand/1/bin ``x_r1 + F (x_r2 - x_r3)``;
  rand-to-best/2/bin ``x_i + F (x_best - x_i) + F (x_r1 - x_r2) + F (x_r3 - x_r4)``;
  rand/2/bin ``x_r1 + F (x_r2 - x_r3) + F (x_r4 - x_r5)``; current-to-rand/1
  ``x_i + K (x_r1 - x_i) + F (x_r2 - x_r3)`` with ``K ~ U[0, 1)`` and no crossover (as in
  SaDE). ``r1..r5`` are mutually distinct and differ from ``i``; ``x_best`` is the
  population's best.
- **Strategy choice**: each individual draws its strategy by roulette with probabilities
  ``p_k``. During the first ``learning_period`` (LP, 50 as in SaDE) generations ``p_k = 1/4``;
  afterwards ``p_k ∝ S_k = ns_k / (ns_k + nf_k) + ε`` (ε = 0.01), where ``ns_k`` / ``nf_k``
  count the trials of strategy ``k`` that did / did not strictly improve on their parent over
  the last LP generations (a strategy without trials there gets ``S_k = ε``).
- **F ~ N(F_mean, F_sd)** per individual with ``F_mean = 0.8`` (Table 8's P_c; SaDE uses 0.5)
  and ``F_sd = 0.3``, not truncated (as in SaDE; a negative F only flips the difference).
- **CR ~ N(CRm_k, CR_sd)** per individual with ``CR_sd = 0.1``, clipped to ``[0, 1]``;
  ``CRm_k`` starts at ``CR_init = 0.25`` (Table 8's S_c; SaDE uses 0.5) and, once LP
  generations have run, is the **mean** of the CRs of strategy ``k``'s successful trials over
  the last LP generations (SaDE takes their median; the mean keeps the memory ``O(LP · 4)``
  instead of ``O(LP · NP)``); with no success recorded it keeps its last value.
- Crossover (binomial, Eq. 6), bound handling (reflection) and greedy selection (Eq. 7) are
  those of :mod:`fdsjax._de.base`; one evaluation per individual per generation, like DE.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float, Int, PRNGKeyArray

from .._xla import clip, where
from .base import (
    AbstractSolver,
    Info,
    Problem,
    State,
    as_float_array,
    binomial_crossover,
    check_int,
    check_rates,
    draw_distinct,
    greedy_select,
    random_words,
    reflect,
    words_to_normal,
    words_to_uniform,
)

__all__ = ["MSFDE", "MSFDEMemory", "RAND_1", "RAND_TO_BEST_2", "RAND_2", "CURRENT_TO_RAND_1"]

#: MSFDE's strategy codes (slots of ``Info.strategy_counts``).
RAND_1, RAND_TO_BEST_2, RAND_2, CURRENT_TO_RAND_1 = 0, 1, 2, 3
_K = 4


class MSFDEMemory(eqx.Module):
    """MSFDE's learning memory (``State.extra``), ring buffers over the learning period.

    success, failure: ``[LP, 4]`` trials of each strategy that did / did not strictly improve,
    per generation slot ``g % LP``; cr_sum, cr_count: ``[LP, 4]`` sum and number of the CRs of
    successful trials; crm: ``[4]`` the current CR means.
    """

    success: Int[Array, "LP 4"]
    failure: Int[Array, "LP 4"]
    cr_sum: Float[Array, "LP 4"]
    cr_count: Int[Array, "LP 4"]
    crm: Float[Array, " 4"]


def msfde_mutants(x, best_x, idx, strategy, F, K):
    """Mutants of the four strategies, one code per individual (before crossover)."""
    f = F[:, None]
    k = K[:, None]
    r = [x[idx[:, j]] for j in range(5)]
    rand1 = r[0] + f * (r[1] - r[2])
    to_best2 = x + f * (best_x - x) + f * (r[0] - r[1]) + f * (r[2] - r[3])
    rand2 = r[0] + f * (r[1] - r[2]) + f * (r[3] - r[4])
    cur_rand1 = x + k * (r[0] - x) + f * (r[1] - r[2])
    s = strategy[:, None]
    return where(
        s == RAND_1, rand1, where(s == RAND_TO_BEST_2, to_best2, where(s == RAND_2, rand2, cur_rand1))
    )


class MSFDE(AbstractSolver):
    """SaDE-style multi-strategy DE with learnt strategy probabilities and adaptive F, CR.

    Attributes:
        population: ``NP >= 6`` (rand/2 needs five others; static).
        learning_period: LP generations of success memory (static).
        F_mean, F_sd: the normal distribution of F (Table 8's P_c = 0.8 is ``F_mean``).
        CR_init: the initial CR mean of every strategy (Table 8's S_c = 0.25).
        CR_sd: the spread of CR around its mean.
        epsilon: SaDE's ε, keeping every strategy's probability above zero.
    All float fields are scalar array leaves (vmap over them).
    """

    population: int = eqx.field(static=True, default=50)
    learning_period: int = eqx.field(static=True, default=50)
    F_mean: Float[Array, "*batch"] = eqx.field(converter=as_float_array, default=0.8)
    F_sd: Float[Array, "*batch"] = eqx.field(converter=as_float_array, default=0.3)
    CR_init: Float[Array, "*batch"] = eqx.field(converter=as_float_array, default=0.25)
    CR_sd: Float[Array, "*batch"] = eqx.field(converter=as_float_array, default=0.1)
    epsilon: Float[Array, "*batch"] = eqx.field(converter=as_float_array, default=0.01)

    def __check_init__(self):
        check_int("population", self.population, 6)
        check_int("learning_period", self.learning_period, 1)
        check_rates("F_mean", self.F_mean, lo=0.0, hi=None)
        check_rates("F_sd", self.F_sd, lo=0.0, hi=None)
        check_rates("CR_init", self.CR_init, lo=0.0, hi=1.0)
        check_rates("CR_sd", self.CR_sd, lo=0.0, hi=None)
        check_rates("epsilon", self.epsilon, lo=1e-12, hi=None)

    def start(self, x, f, e) -> State:
        s = super().start(x, f, e)
        lp = self.learning_period
        dt = s.fitness.dtype
        mem = MSFDEMemory(
            success=jnp.zeros((lp, _K), jnp.int32),
            failure=jnp.zeros((lp, _K), jnp.int32),
            cr_sum=jnp.zeros((lp, _K), dt),
            cr_count=jnp.zeros((lp, _K), jnp.int32),
            crm=jnp.full((_K,), self.CR_init, dt),
        )
        return State(s.population, s.fitness, s.best_x, s.best_f, s.generation, mem)

    def probabilities(self, state: State) -> Float[Array, " 4"]:
        """The roulette probabilities of the four strategies for the next generation."""
        mem: MSFDEMemory = state.extra
        ns = jnp.sum(mem.success, axis=0).astype(state.fitness.dtype)
        nf = jnp.sum(mem.failure, axis=0).astype(state.fitness.dtype)
        tot = ns + nf
        s = where(tot > 0, ns / where(tot > 0, tot, 1.0), 0.0) + self.epsilon
        learnt = s / jnp.sum(s)
        return where(state.generation >= self.learning_period, learnt, jnp.full((_K,), 1.0 / _K))

    def propose(self, key: PRNGKeyArray, state: State, problem: Problem):
        for name in ("F_mean", "F_sd", "CR_init", "CR_sd", "epsilon"):
            if getattr(self, name).shape != ():
                raise ValueError(f"MSFDE.{name} must be a scalar inside solve; to run several "
                                 "settings, jax.vmap over solve")
        x = state.population
        n, d = x.shape
        mem: MSFDEMemory = state.extra
        # One flat draw per generation (the normals of F and CR too: 2 words per individual).
        # JAX's own hash (own_hash=False): the same words, but with `_threefry_words`' program
        # XLA fuses the normals' erf_inv differently and MSFDE's results change by rounding.
        words = random_words(key, (n, 2 + 5 + d + 1 + 2), own_hash=False)
        u = words_to_uniform(words[:, 0], x.dtype)
        cum = jnp.cumsum(self.probabilities(state))
        strategy = jnp.minimum(jnp.sum(u[:, None] >= cum[None, :-1], axis=1), _K - 1).astype(jnp.int32)
        K = words_to_uniform(words[:, 1], x.dtype)
        idx = draw_distinct(words[:, 2:7])
        z = words_to_normal(words[:, 8 + d :].T, x.dtype)
        F = self.F_mean + self.F_sd * z[0]
        CR = clip(mem.crm[strategy] + self.CR_sd * z[1], 0.0, 1.0)
        v = msfde_mutants(x, state.best_x, idx, strategy, F, K)
        crossed = binomial_crossover(words[:, 7 : 8 + d], x, v, CR)
        trial = where((strategy == CURRENT_TO_RAND_1)[:, None], v, crossed)
        return reflect(trial, problem.lower, problem.upper, unit=problem.unit_box), (strategy, CR)

    def accept(self, state: State, trial, tf, e, aux, problem: Problem) -> tuple[State, Info]:
        strategy, CR = aux
        x = state.population
        mem: MSFDEMemory = state.extra
        improved = tf < state.fitness
        pop, fit = greedy_select(x, state.fitness, trial, tf)
        onehot = strategy[:, None] == jnp.arange(_K)
        slot = state.generation % self.learning_period
        succ = jnp.sum(onehot & improved[:, None], axis=0, dtype=jnp.int32)
        fail = jnp.sum(onehot & ~improved[:, None], axis=0, dtype=jnp.int32)
        cr_sum = jnp.sum(where(onehot & improved[:, None], CR[:, None], 0.0), axis=0)
        mem = MSFDEMemory(
            success=mem.success.at[slot].set(succ),
            failure=mem.failure.at[slot].set(fail),
            cr_sum=mem.cr_sum.at[slot].set(cr_sum.astype(mem.cr_sum.dtype)),
            cr_count=mem.cr_count.at[slot].set(succ),
            crm=mem.crm,
        )
        # CRm from the successful CRs of the last LP generations, once LP have run.
        cnt = jnp.sum(mem.cr_count, axis=0)
        mean_cr = jnp.sum(mem.cr_sum, axis=0) / jnp.maximum(cnt, 1).astype(mem.cr_sum.dtype)
        ready = (state.generation + 1 >= self.learning_period) & (cnt > 0)
        mem = eqx.tree_at(lambda m: m.crm, mem, where(ready, mean_cr, mem.crm))
        i = jnp.argmin(fit)
        new = State(pop, fit, pop[i], fit[i], state.generation + 1, mem)
        counts = jnp.sum(onehot, axis=0, dtype=jnp.int32)
        return new, Info(best_f=new.best_f, mean_f=jnp.mean(fit), strategy_counts=counts)
