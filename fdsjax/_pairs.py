"""Plan every UAV–mission-point pair at once: one ``[pairs, population, genes]`` search.

`PairsProblem` holds everything the search needs as array leaves (starts, targets, Pa,
cost weights, terrain, threats, the B-spline bases); only sizes and the domain mode are
static. `solve_pairs` vmaps one pair's DE (`fdsjax._de.solve`, a `lax.scan` over
generations) over all N·M pairs; it is compiled once per shape, and `jax.vmap` over
seeds, Pa, F/CR or weights works on it directly.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from jaxtyping import Array, Bool, Float, PRNGKeyArray

from ._de import Problem, solve
from ._domain import PairDomain, make_domain, sample_genes
from ._path_cost import PathReport, PathWeights, path_fitness, path_objectives, path_report
from ._spline import bspline_matrix

__all__ = ["PairsProblem", "PairsSolution", "solve_pairs", "pair_domains"]


class PairsProblem(eqx.Module):
    """All N·M pair problems of a scenario, as one pytree.

    starts: [N, 3] UAV departure points; targets: [M, 3] mission points; vmax: [N] top
    speeds (the pair flight time is length / vmax, the fastest the UAV may fly);
    pa: [3] the feasible-domain half-widths; aux_offset: [3]; ceiling, min_clearance:
    scalars; weights: path-cost weights; terrain, threats: the environment;
    search_threats: the threats the search sees, radii grown by ``planner.threat_margin``
    (the reports and feasibility flags always use the true ``threats``);
    full_box: [2, 3] the scenario box (used in full-space mode); basis: [S, C] B-spline
    basis used during the search; report_basis: [S_r, C] the denser basis of the reported
    trajectories. Static: n_key (K), n_candidates (Alg. 3 candidates per key point),
    full_space (FS-ADEA when True).
    """

    starts: Float[Array, "N 3"]
    targets: Float[Array, "M 3"]
    vmax: Float[Array, " N"]
    pa: Float[Array, "3"]
    aux_offset: Float[Array, "3"]
    ceiling: Float[Array, ""]
    min_clearance: Float[Array, ""]
    weights: PathWeights
    terrain: eqx.Module
    threats: eqx.Module
    search_threats: eqx.Module
    full_box: Float[Array, "2 3"]
    basis: Float[Array, "S C"]
    report_basis: Float[Array, "R C"]
    n_key: int = eqx.field(static=True)
    n_candidates: int = eqx.field(static=True)
    full_space: bool = eqx.field(static=True)

    @classmethod
    def from_scenario(
        cls,
        scenario,
        *,
        domain: str | None = None,
        samples: int | None = None,
        report_samples: int | None = None,
    ) -> "PairsProblem":
        """Build the pair problems of a validated `Scenario`.

        Args:
            domain: ``"fds"`` (feasible domain space) or ``"full"`` (FS-ADEA); default the
                scenario's ``planner.domain``.
            samples: trajectory samples per path during the search (default
                ``planner.samples``).
            report_samples: samples of the reported trajectories (default: enough that
                consecutive samples are at most ~0.5 % of the path apart, at least 200).
        """
        p = scenario.planner
        domain = domain or p.domain
        if domain not in ("fds", "full"):
            raise ValueError(f"domain: must be 'fds' or 'full', got {domain!r}")
        k = p.key_points
        n_ctrl = k + 3
        s = samples or p.samples
        r = report_samples or 200
        terrain = scenario.terrain
        xmin, xmax, ymin, ymax = terrain.extent
        zmin = float(np.min(np.asarray(terrain.z)))
        f32 = jnp.float32
        w = p.weights
        return cls(
            starts=jnp.asarray(scenario.starts(), f32),
            targets=jnp.asarray(scenario.target_positions(), f32),
            vmax=jnp.asarray([u.speed[1] for u in scenario.uavs], f32),
            pa=jnp.asarray(p.pa, f32),
            aux_offset=jnp.asarray(p.aux_offset, f32),
            ceiling=jnp.asarray(p.ceiling, f32),
            min_clearance=jnp.asarray(scenario.airspace.min_clearance, f32),
            weights=PathWeights(
                threat=jnp.asarray(w.threat, f32),
                terrain=jnp.asarray(w.terrain, f32),
                turn=jnp.asarray(w.turn, f32),
                max_turn_deg=jnp.asarray(p.max_turn_deg, f32),
            ),
            terrain=terrain,
            threats=scenario.threats(),
            search_threats=scenario.threats(margin=p.threat_margin),
            full_box=jnp.asarray([[xmin, ymin, zmin], [xmax, ymax, p.ceiling]], f32),
            basis=jnp.asarray(bspline_matrix(n_ctrl, s), f32),
            report_basis=jnp.asarray(bspline_matrix(n_ctrl, r), f32),
            n_key=k,
            n_candidates=p.candidates,
            full_space=domain == "full",
        )

    @property
    def n_uavs(self) -> int:
        return self.starts.shape[0]

    @property
    def n_targets(self) -> int:
        return self.targets.shape[0]

    @property
    def n_genes(self) -> int:
        return 3 * self.n_key


class PairsSolution(eqx.Module):
    """Best path of every pair, indexed [i, j] = UAV i to mission point j.

    genes: [N, M, 3K] best genes; key_points: [N, M, K, 3]; control_points: [N, M, K+3, 3]
    (U, A, k_1..k_K, T); trajectory: [N, M, S_r, 3] the flown cubic B-spline; length,
    time_h (at the UAV's top speed), fitness: [N, M]; feasible: [N, M]; report: the full
    `PathReport` per pair; history: [N, M, G] best fitness after each generation.
    """

    genes: Float[Array, "N M G3"]
    key_points: Float[Array, "N M K 3"]
    control_points: Float[Array, "N M C 3"]
    trajectory: Float[Array, "N M S 3"]
    length: Float[Array, "N M"]
    time_h: Float[Array, "N M"]
    fitness: Float[Array, "N M"]
    feasible: Bool[Array, "N M"]
    report: PathReport
    history: Float[Array, "N M gens"]


def pair_domains(problem: PairsProblem) -> PairDomain:
    """The feasible domain of every pair, batched with leading axes [N, M]."""

    def one(u, t):
        return make_domain(
            u,
            t,
            pa=problem.pa,
            aux_offset=problem.aux_offset,
            ceiling=problem.ceiling,
            min_clearance=problem.min_clearance,
            n_key=problem.n_key,
            full_box=problem.full_box if problem.full_space else None,
        )

    return jax.vmap(lambda u: jax.vmap(lambda t: one(u, t))(problem.targets))(problem.starts)


def _fitness(genes, args):
    dom, shared = args
    basis, terrain, threats, weights = shared
    return path_fitness(genes, dom, basis, terrain, threats, weights)


def _objectives(genes, args):
    # For multi-objective solvers (MOGA): fitness and [range cost, penalties] in one pass.
    dom, shared = args
    basis, terrain, threats, weights = shared
    return path_objectives(genes, dom, basis, terrain, threats, weights)


@functools.lru_cache(maxsize=None)
def _sampler(n_candidates: int):
    # One function object per candidate count, so the DE's static `sample` field is stable
    # across calls and nothing recompiles.
    def sample(key, args):
        dom, shared = args
        _, terrain, threats, weights = shared
        return sample_genes(key, dom, terrain, threats, n_candidates=n_candidates,
                            max_turn_deg=weights.max_turn_deg)

    return sample


@eqx.filter_jit
def solve_pairs(problem: PairsProblem, solver, *, key: PRNGKeyArray, generations: int) -> PairsSolution:
    """Run the solver on every UAV–mission-point pair at once.

    Args:
        problem: the pair problems (`PairsProblem.from_scenario`).
        solver: a solver of the DE family (`ADEA`, `DE`, ...).
        key: PRNG key; pair p uses ``jr.fold_in(key, p)``.
        generations: number of generations (static).

    Returns:
        A `PairsSolution` indexed [UAV, mission point].
    """
    n, m = problem.n_uavs, problem.n_targets
    doms = pair_domains(problem)
    flat = jax.tree_util.tree_map(lambda x: x.reshape((n * m,) + x.shape[2:]), doms)
    shared = (problem.basis, problem.terrain, problem.search_threats, problem.weights)
    d = problem.n_genes
    lower = jnp.zeros((d,), problem.starts.dtype)
    upper = jnp.ones((d,), problem.starts.dtype)
    sample = _sampler(problem.n_candidates)
    keys = jax.vmap(lambda p: jr.fold_in(key, p))(jnp.arange(n * m))

    def one(dom, k):
        prob = Problem(fn=_fitness, lower=lower, upper=upper, args=(dom, shared), sample=sample,
                       objectives=_objectives)
        sol = solve(solver, prob, key=k, generations=generations)
        rep, kp, traj = path_report(sol.best_x, dom, problem.report_basis, problem.terrain,
                                    problem.threats, problem.weights)
        return sol.best_x, sol.history, rep, kp, traj

    best_x, hist, rep, kp, traj = jax.vmap(one)(flat, keys)
    unflat = lambda x: x.reshape((n, m) + x.shape[1:])
    best_x, hist, rep, kp, traj = jax.tree_util.tree_map(unflat, (best_x, hist, rep, kp, traj))
    ctrl = jnp.concatenate(
        [doms.start[:, :, None], doms.aux[:, :, None], kp, doms.target[:, :, None]], axis=2
    )
    return PairsSolution(
        genes=best_x,
        key_points=kp,
        control_points=ctrl,
        trajectory=traj,
        length=rep.length,
        time_h=rep.length / problem.vmax[:, None],
        fitness=rep.fitness,
        feasible=rep.feasible,
        report=rep,
        history=hist,
    )
