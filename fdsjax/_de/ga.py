"""MOGA: a real-coded multi-objective genetic algorithm (Experiment 4's peer, Table 8).

The paper's MOGA "adopts the real-valued cross-variation method, mutation rate P_c = 0.3
and crossover rate S_c = 0.7" (reference [1], not available here). Table 8 prints MOGA's
P_c = 0.3 and S_c = 0.7 under the columns it uses for DE's mutation factor and crossover
rate; we read them as the GA's **mutation rate 0.3** and **crossover rate 0.7** (as the text
says). The rest is a textbook real-coded MOGA in the style of Fonseca and Fleming (ICGA 1993),
every choice listed here and in configs/README.md ("Compared algorithms"):

- **Objectives**: ``Problem.objectives`` (for the path cost: Algorithm 1's range cost, and
  the threat + terrain + turn penalties, whose sum is the scalar path cost); without it the
  scalar ``Problem.fn`` alone.
- **Ranking** (Fonseca–Fleming): ``rank_i = 1 + #{j dominating i}``; ties are broken by the
  niche count of fitness sharing among individuals of the same rank, in objective space
  normalised to the population's range, with ``sh(d) = max(0, 1 - d / share)``
  (``share = 0.1``). Non-finite objectives rank last.
- **Selection**: binary tournament on (rank, niche count).
- **Crossover**: simulated binary crossover (SBX, distribution index ``eta = 15``) of
  consecutive parents, each pair crossed with probability ``crossover`` (0.7), every gene.
- **Mutation**: each gene with probability ``mutation`` (0.3) gets Gaussian noise of
  standard deviation ``sigma`` (0.1) times the box width; genes are then reflected into the
  box.
- **Elitism**: the ``elite`` (2) parents of lowest scalar fitness replace the offspring of
  highest scalar fitness, so the best scalar fitness never increases.
- **Reported result**: the individual of lowest scalar fitness (the path cost), like DE.
  One evaluation per offspring per generation, like DE.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int, PRNGKeyArray

from .._xla import where
from .base import (
    AbstractSolver,
    Info,
    Problem,
    State,
    as_float_array,
    check_int,
    check_rates,
    random_words,
    reflect,
    stable_ranks,
    words_to_int,
    words_to_normal,
    words_to_uniform,
)

__all__ = ["MOGA", "evaluate_objectives", "pareto_ranks", "niche_counts", "sbx"]


def evaluate_objectives(problem: Problem, population) -> tuple[Float[Array, " NP"], Float[Array, "NP M"]]:
    """Scalar fitness ``[NP]`` and objective vectors ``[NP, M]`` (non-finite → +inf)."""
    if problem.objectives is None:
        f = jax.vmap(problem.fn, in_axes=(0, None))(population, problem.args)
        o = jnp.asarray(f)[:, None]
    else:
        f, o = jax.vmap(problem.objectives, in_axes=(0, None))(population, problem.args)
        o = jnp.asarray(o)
        if o.ndim != 2:
            raise ValueError(f"problem.objectives must return (scalar, [M]), got o of shape {o.shape[1:]}")
    f = jnp.asarray(f).astype(population.dtype)
    o = o.astype(population.dtype)
    ok = jnp.isfinite(f) & jnp.all(jnp.isfinite(o), axis=1)
    return where(ok, f, jnp.inf), where(ok[:, None], o, jnp.inf)


def pareto_ranks(o: Float[Array, "NP M"]) -> Int[Array, " NP"]:
    """Fonseca–Fleming rank: ``1 + `` the number of individuals that dominate each one."""
    a, b = o[None, :, :], o[:, None, :]  # a: candidate dominator j, b: individual i
    dom = jnp.all(a <= b, axis=-1) & jnp.any(a < b, axis=-1)  # [i, j]: j dominates i
    return 1 + jnp.sum(dom, axis=1, dtype=jnp.int32)


def niche_counts(o: Float[Array, "NP M"], rank: Int[Array, " NP"], share) -> Float[Array, " NP"]:
    """Fitness-sharing niche count among individuals of equal rank (normalised objectives)."""
    fin = jnp.isfinite(o)
    lo = jnp.min(where(fin, o, jnp.inf), axis=0)
    hi = jnp.max(where(fin, o, -jnp.inf), axis=0)
    lo = where(jnp.isfinite(lo), lo, 0.0)
    hi = where(jnp.isfinite(hi), hi, 1.0)
    z = where(fin, (o - lo) / jnp.maximum(hi - lo, 1e-12), 10.0)
    d = jnp.sqrt(jnp.sum((z[:, None, :] - z[None, :, :]) ** 2, axis=-1) + 1e-30)
    sh = jnp.maximum(0.0, 1.0 - d / share)
    return jnp.sum(where(rank[:, None] == rank[None, :], sh, 0.0), axis=1)


def sbx(p1, p2, u, eta):
    """Simulated binary crossover of parents ``p1, p2`` with uniforms ``u`` (same shape)."""
    e = 1.0 / (eta + 1.0)
    beta = where(u <= 0.5, (2.0 * u) ** e, (1.0 / (2.0 * (1.0 - u))) ** e)
    c1 = 0.5 * ((1.0 + beta) * p1 + (1.0 - beta) * p2)
    c2 = 0.5 * ((1.0 - beta) * p1 + (1.0 + beta) * p2)
    return c1, c2


class MOGA(AbstractSolver):
    """Real-coded Fonseca–Fleming MOGA: tournament, SBX, Gaussian mutation, elitism.

    Attributes:
        population: even ``NP >= 4`` (static).
        elite: parents kept each generation, ``1 <= elite < NP`` (static).
        crossover: probability that a pair of parents is crossed (0.7).
        mutation: probability that a gene is mutated (0.3).
        eta: SBX distribution index (15).
        sigma: mutation standard deviation as a fraction of the box width (0.1).
        share: niche radius in normalised objective space (0.1).
    Float fields are scalar array leaves (vmap over them). ``State.extra`` holds the
    population's objective vectors ``[NP, M]``.
    """

    population: int = eqx.field(static=True, default=50)
    elite: int = eqx.field(static=True, default=2)
    crossover: Float[Array, "*batch"] = eqx.field(converter=as_float_array, default=0.7)
    mutation: Float[Array, "*batch"] = eqx.field(converter=as_float_array, default=0.3)
    eta: Float[Array, "*batch"] = eqx.field(converter=as_float_array, default=15.0)
    sigma: Float[Array, "*batch"] = eqx.field(converter=as_float_array, default=0.1)
    share: Float[Array, "*batch"] = eqx.field(converter=as_float_array, default=0.1)

    def __check_init__(self):
        check_int("population", self.population, 4)
        if self.population % 2:
            raise ValueError(f"population must be even (parents are paired), got {self.population}")
        check_int("elite", self.elite, 1)
        if self.elite >= self.population:
            raise ValueError(f"elite must be < population={self.population}, got {self.elite}")
        check_rates("crossover", self.crossover, lo=0.0, hi=1.0)
        check_rates("mutation", self.mutation, lo=0.0, hi=1.0)
        check_rates("eta", self.eta, lo=0.0, hi=None)
        check_rates("sigma", self.sigma, lo=0.0, hi=None)
        check_rates("share", self.share, lo=1e-12, hi=None)

    def evaluate(self, problem: Problem, x):
        return evaluate_objectives(problem, x)

    def start(self, x, f, o) -> State:
        i = jnp.argmin(f)
        return State(x, f, x[i], f[i], jnp.array(0, jnp.int32), o)

    def propose(self, key: PRNGKeyArray, state: State, problem: Problem):
        for name in ("crossover", "mutation", "eta", "sigma", "share"):
            if getattr(self, name).shape != ():
                raise ValueError(f"MOGA.{name} must be a scalar inside solve; to run several "
                                 "settings, jax.vmap over solve")
        x, o = state.population, state.extra
        n, d = x.shape
        # One flat draw per generation, the mutation noise's normals included (D words each).
        w = random_words(key, (n, 2 + 1 + 3 * d))
        rank = pareto_ranks(o)
        score = rank.astype(x.dtype) + niche_counts(o, rank, self.share) / (n + 1)
        # Binary tournaments.
        a, b = words_to_int(w[:, 0], n), words_to_int(w[:, 1], n)
        parents = x[where(score[a] <= score[b], a, b)]
        p1, p2 = parents[0::2], parents[1::2]
        cross = words_to_uniform(w[0::2, 2], x.dtype) < self.crossover  # [n/2]
        c1, c2 = sbx(p1, p2, words_to_uniform(w[0::2, 3 : 3 + d], x.dtype), self.eta)
        c1 = where(cross[:, None], c1, p1)
        c2 = where(cross[:, None], c2, p2)
        kids = jnp.stack([c1, c2], axis=1).reshape(n, d)
        mut = words_to_uniform(w[:, 3 + d : 3 + 2 * d], x.dtype) < self.mutation
        noise = self.sigma * (problem.upper - problem.lower) * words_to_normal(w[:, 3 + 2 * d :], x.dtype)
        kids = reflect(where(mut, kids + noise, kids), problem.lower, problem.upper,
                       unit=problem.unit_box)
        counts = jnp.stack(
            [2 * jnp.sum(cross, dtype=jnp.int32), jnp.sum(jnp.any(mut, axis=1), dtype=jnp.int32)]
        )
        return kids, counts

    def accept(self, state: State, kids, kf, ko, counts, problem: Problem) -> tuple[State, Info]:
        x, f, o = state.population, state.fitness, state.extra
        # Elitism: the parents' `elite` best replace the offspring's `elite` worst (scalar f).
        e = self.elite
        best_parents = jnp.argsort(stable_ranks(f))[:e]
        worst_kids = jnp.argsort(stable_ranks(-kf))[:e]
        kids = kids.at[worst_kids].set(x[best_parents])
        kf = kf.at[worst_kids].set(f[best_parents])
        ko = ko.at[worst_kids].set(o[best_parents])
        i = jnp.argmin(kf)
        new = State(kids, kf, kids[i], kf[i], state.generation + 1, ko)
        return new, Info(best_f=new.best_f, mean_f=jnp.mean(kf), strategy_counts=counts)
