"""Plan every UAV–mission-point pair at once: one ``[pairs, population, genes]`` search.

`PairsProblem` holds everything the search needs as array leaves (starts, targets, Pa,
cost weights, terrain and its range tables, threats, the B-spline bases, the growth
ladder); only sizes and modes are static. `solve_pairs` vmaps one pair's DE
(`fdsjax._de.solve`, a `lax.scan` over generations) over all N·M pairs; it is compiled
once per shape, and `jax.vmap` over seeds, Pa, F/CR or weights works on it directly.

**Domain growth** (``planner.domain_growth``, not in the paper): after the first search,
when some pair's best path is infeasible, the `growth_batch` infeasible pairs of lowest
fitness are searched again in every rung of a ladder of wider domains (Pa times each row
of `GROWTH_LADDER`: the cross-track and vertical half-widths grow), all rungs of all those
pairs in one vmapped DE; each keeps the cheapest feasible path among its rungs' (the
shortest: Eq. 11 charges a pair its length). Shapes are static (the batch and the ladder
are fixed per scenario shape); both stages run the same DE inside one `lax.while_loop` (traced
and compiled once) over chunks of the pairs (`_chunks`), stage 0 in n0 chunks and the growth in
as many chunks as its rung searches fill, so a few grown pairs cost a chunk, not a second
search of every pair; the growth is skipped at run time when every pair is feasible.

`check_pairs` gives every pair the exact verdict of the plan's route checks (host side).
"""

from __future__ import annotations

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from ._bound import TerrainBound
from ._candidates import candidate_pairs, candidates_per_uav
from ._de import Problem, solve
from ._domain import PairDomain, make_domain, sample_genes
from ._path_cost import (
    PathReport,
    PathWeights,
    SearchGeometry,
    path_fitness,
    path_fitness_batch,
    path_fitness_lanes,
    path_objectives,
    path_report,
    search_geometry,
)
from ._spline import bspline_matrix
from ._xla import SEARCH_OPTIONS, filter_jit, host_put, where

__all__ = ["PairsProblem", "PairsSolution", "solve_pairs", "pair_domains", "check_pairs",
           "merge_pairs", "GROWTH_LADDER"]

#: Domain growth: each row multiplies Pa = [along, across, up] for one wider rung.
GROWTH_LADDER = ((1.0, 1.5, 2.0), (1.0, 2.5, 3.0), (1.0, 4.0, 4.0))


class PairsProblem(eqx.Module):
    """All N·M pair problems of a scenario, as one pytree.

    starts: [N, 3] UAV departure points; targets: [M, 3] mission points; vmax: [N] top
    speeds (the pair flight time is length / vmax, the fastest the UAV may fly);
    pa: [3] the feasible-domain half-widths; aux_offset: [3]; ceiling (the lower of
    planner.ceiling and the airspace ceiling), min_clearance,
    max_agl: scalars (key-point cap; the height band above the terrain, max_agl inf when
    unbounded); weights: path-cost weights; terrain, threats: the environment;
    geom: the terrain's range tables and the curve-vs-chord margin of the search samples
    (`SearchGeometry`: the search penalises conservative bounds between samples);
    growth: [G, 3] Pa multipliers of the growth ladder;
    search_threats: the threats the search sees, radii grown by ``planner.threat_margin``
    (the reports and feasibility flags always use the true ``threats``);
    full_box: [2, 3] the scenario box (used in full-space mode); basis: [S, C] B-spline
    basis used during the search; report_basis: [S_r, C] the denser basis of the reported
    trajectories. Static: n_key (K), n_candidates (Alg. 3 candidates per key point),
    full_space (FS-ADEA when True), domain_growth, growth_batch (pairs re-searched).
    candidates: [N, K] the mission points each UAV's search considers
    (``planner.pair_candidates``, `fdsjax._candidates`; ascending, distinct per row), or None
    for all N·M pairs; the others are not searched (`PairsSolution.searched`).
    growth_chunks (static; with domain growth): the chunks stage 0 runs in, a divisor of the
    pairs per UAV, or None to choose from the shape (`_chunks`); the results do not depend on it.
    """

    starts: Float[Array, "N 3"]
    targets: Float[Array, "M 3"]
    vmax: Float[Array, " N"]
    pa: Float[Array, "3"]
    aux_offset: Float[Array, "3"]
    ceiling: Float[Array, ""]
    min_clearance: Float[Array, ""]
    max_agl: Float[Array, ""]
    weights: PathWeights
    terrain: eqx.Module
    threats: eqx.Module
    search_threats: eqx.Module
    full_box: Float[Array, "2 3"]
    basis: Float[Array, "S C"]
    report_basis: Float[Array, "R C"]
    geom: SearchGeometry
    growth: Float[Array, "G 3"]
    n_key: int = eqx.field(static=True)
    n_candidates: int = eqx.field(static=True)
    full_space: bool = eqx.field(static=True)
    domain_growth: bool = eqx.field(static=True, default=False)
    growth_batch: int = eqx.field(static=True, default=0)
    candidates: Int[Array, "N K"] | None = None
    growth_chunks: int | None = eqx.field(static=True, default=None)

    @classmethod
    def from_scenario(
        cls,
        scenario,
        *,
        domain: str | None = None,
        samples: int | None = None,
        report_samples: int | None = None,
        domain_growth: bool | None = None,
        pair_candidates=None,
    ) -> "PairsProblem":
        """Build the pair problems of a validated `Scenario`.

        Args:
            domain: ``"fds"`` (feasible domain space) or ``"full"`` (FS-ADEA); default the
                scenario's ``planner.domain``.
            samples: trajectory samples per path during the search (default
                ``planner.samples``).
            report_samples: samples of the reported trajectories (default 200).
            domain_growth: default ``planner.domain_growth``.
            pair_candidates: ``"auto"``, ``"all"`` or K (`fdsjax._candidates`); default
                ``planner.pair_candidates``.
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
        w = scenario.unit_weights()  # per km, converted to the unit
        max_agl = float(scenario.airspace.max_agl)
        min_clear = float(scenario.airspace.min_clearance)
        growth = p.domain_growth if domain_growth is None else domain_growth
        pc = getattr(p, "pair_candidates", "all") if pair_candidates is None else pair_candidates
        kc = candidates_per_uav(pc, scenario.n_targets)
        cand = None if kc is None else host_put(
            candidate_pairs(scenario.starts(), scenario.target_positions(), kc))
        n_pairs = scenario.n_uavs * (scenario.n_targets if kc is None else kc)  # searched
        return cls(
            starts=host_put(scenario.starts(), f32),
            targets=host_put(scenario.target_positions(), f32),
            vmax=host_put([u.speed[1] for u in scenario.uavs], f32),
            pa=host_put(p.pa, f32),
            aux_offset=host_put(p.aux_offset, f32),
            ceiling=host_put(min(p.ceiling, scenario.airspace.ceiling), f32),
            min_clearance=host_put(min_clear, f32),
            max_agl=host_put(max_agl, f32),
            weights=PathWeights(
                threat=host_put(w.threat, f32),
                terrain=host_put(w.terrain, f32),
                turn=host_put(w.turn, f32),
                max_turn_deg=host_put(p.max_turn_deg, f32),
            ),
            terrain=terrain,
            threats=scenario.threats(),
            search_threats=scenario.threats(margin=p.threat_margin),
            full_box=host_put([[xmin, ymin, zmin], [xmax, ymax, p.ceiling]], f32),
            basis=host_put(bspline_matrix(n_ctrl, s), f32),
            report_basis=host_put(bspline_matrix(n_ctrl, r), f32),
            geom=search_geometry(terrain, n_ctrl, s, r, bound=TerrainBound.from_terrain(terrain),
                                 band=math.isfinite(max_agl)),
            growth=host_put(GROWTH_LADDER, f32),
            n_key=k,
            n_candidates=p.candidates,
            full_space=domain == "full",
            domain_growth=bool(growth) and domain != "full",
            # max(4, pairs / 4), but at most the pairs whose rungs fill ONE growth stage
            # of max(pairs, rungs) slots (so a plan's growth costs one extra DE at most).
            growth_batch=max(1, min(n_pairs, max(4, n_pairs // 4),
                                    max(n_pairs, len(GROWTH_LADDER)) // len(GROWTH_LADDER))),
            candidates=cand,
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

    @property
    def n_searched(self) -> int:
        """The pairs the search runs: N·K with candidates, else N·M."""
        k = self.n_targets if self.candidates is None else self.candidates.shape[1]
        return self.n_uavs * k


class PairsSolution(eqx.Module):
    """Best path of every pair, indexed [i, j] = UAV i to mission point j.

    genes: [N, M, 3K] best genes; key_points: [N, M, K, 3]; control_points: [N, M, K+3, 3]
    (U, A, k_1..k_K, T); trajectory: [N, M, S_r, 3] the flown cubic B-spline; length,
    time_h (at the UAV's top speed), fitness: [N, M]; feasible: [N, M]; report: the full
    `PathReport` per pair; history: [N, M, G] best fitness after each generation;
    rung: [N, M] the domain the path comes from (0: its own, g: growth rung g, Pa times
    ``GROWTH_LADDER[g - 1]``; -1: not searched); searched: [N, M] the pair was searched (a
    candidate, ``planner.pair_candidates``). A pair not searched is never feasible and holds a
    finite placeholder: the straight line from start to mission point (trajectory, control and
    key points on it, genes 0), length, fitness and range_cost its length (a lower bound of
    any route's), every other report value 0 or False, history 0. None (hand-built
    solutions): every pair searched.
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
    rung: Int[Array, "N M"]
    searched: Bool[Array, "N M"] | None = None


def _domain(problem: PairsProblem, u, t, pa):
    return make_domain(
        u,
        t,
        pa=pa,
        aux_offset=problem.aux_offset,
        ceiling=problem.ceiling,
        min_clearance=problem.min_clearance,
        max_agl=problem.max_agl,
        n_key=problem.n_key,
        full_box=problem.full_box if problem.full_space else None,
        threats=problem.threats,
    )


def pair_domains(problem: PairsProblem) -> PairDomain:
    """The feasible domain of every pair, batched with leading axes [N, M]."""
    one = lambda u, t: _domain(problem, u, t, problem.pa)
    return jax.vmap(lambda u: jax.vmap(lambda t: one(u, t))(problem.targets))(problem.starts)


def _fitness(genes, args):
    dom, shared = args
    basis, terrain, threats, weights, geom = shared[:5]
    return path_fitness(genes, dom, basis, terrain, threats, weights, geom)


@jax.custom_batching.custom_vmap
def _fitness_batch(genes, args):
    # The population's fitness in one pass, population axis last (`path_fitness_batch`).
    dom, shared = args
    basis, terrain, threats, weights, geom = shared[:5]
    return path_fitness_batch(genes, dom, basis, terrain, threats, weights, geom)


@_fitness_batch.def_vmap
def _fitness_batch_vmap(axis_size, in_batched, genes, args):
    # Under the search's vmap over pairs: every pair's population in one pass, pairs x
    # population as one last axis (`path_fitness_lanes`), when only the genes and the pairs'
    # domains carry the pair axis; anything else (a caller's vmap over weights, seeds of
    # one pair, ...) vmaps `path_fitness_batch`.
    g_b, (dom_b, shared_b) = in_batched
    dom, shared = args
    if _LANES and g_b and len(shared) == 6 and not any(jax.tree_util.tree_leaves(shared_b)):
        dom = jax.tree_util.tree_map(
            lambda x, b: x if b else jnp.broadcast_to(x, (axis_size,) + jnp.shape(x)), dom, dom_b)
        basis, terrain, threats, weights, geom, limits = shared
        return path_fitness_lanes(genes, dom, basis, terrain, threats, weights, geom,
                                  limits=limits), True
    axes = jax.tree_util.tree_map(lambda b: 0 if b else None, in_batched)
    return jax.vmap(_fitness_batch.fun, in_axes=axes)(genes, args), True


def _objectives(genes, args):
    # For multi-objective solvers (MOGA): fitness and [range cost, penalties] in one pass.
    dom, shared = args
    basis, terrain, threats, weights, geom = shared[:5]
    return path_objectives(genes, dom, basis, terrain, threats, weights, geom)


@functools.lru_cache(maxsize=None)
def _sampler(n_candidates: int):
    # One function object per candidate count, so the DE's static `sample` field is stable
    # across calls and nothing recompiles.
    def sample(key, args):
        dom, shared = args
        _, terrain, threats, weights = shared[:4]
        return sample_genes(key, dom, terrain, threats, n_candidates=n_candidates,
                            max_turn_deg=weights.max_turn_deg)

    return sample


def _search(problem: PairsProblem, solver, flat: PairDomain, keys, generations: int):
    """One DE per domain of `flat` (leading axis), then its report on the dense basis."""
    # The sixth entry: the height limits every pair shares (`path_fitness_lanes`).
    shared = (problem.basis, problem.terrain, problem.search_threats, problem.weights, problem.geom,
              (problem.min_clearance, problem.ceiling, problem.max_agl))
    report_geom = eqx.tree_at(lambda g: g.margin, problem.geom, jnp.zeros_like(problem.geom.margin))
    d = problem.n_genes
    lower = jnp.zeros((d,), problem.starts.dtype)
    upper = jnp.ones((d,), problem.starts.dtype)
    sample = _sampler(problem.n_candidates)

    def one(dom, k):
        prob = Problem(fn=_fitness, lower=lower, upper=upper, args=(dom, shared), sample=sample,
                       objectives=_objectives, unit_box=True,
                       batch_fn=_fitness_batch if _BATCH_FITNESS else None)
        sol = solve(solver, prob, key=k, generations=generations)
        rep, kp, traj = path_report(sol.best_x, dom, problem.report_basis, problem.terrain,
                                    problem.threats, problem.weights, report_geom)
        return sol.best_x, sol.history, rep, kp, traj

    return jax.vmap(one)(flat, keys)


#: Evaluate a population with `path_fitness_batch` (False: a vmap of `path_fitness`).
_BATCH_FITNESS = True
#: Under the vmap over pairs, every pair's population in one pass (`path_fitness_lanes`).
_LANES = True


def _take(tree, idx):
    return jax.tree_util.tree_map(lambda x: x[idx], tree)


#: Stage 0 runs in chunks of at least this many DE problems (slots), when the pairs split so:
#: a chunk is the slots of a growth iteration too, so a few grown pairs cost a chunk, not a
#: second search of every pair. (row16, 256 pairs, population 30, no pair grown, old and new
#: code alternated: 2 chunks of 128 cost the same CPU time as one batch, 4 of 64 about 5 %.
#: Round 10, the stress harness's swarms, every default, growth chunks set by hand in one
#: process, alternated, CPU-s: swarm16 (256 pairs, 1 grown) 16.6 / 12.4 in chunks of 128 /
#: 64, swarm32 (384, 1 grown) 20.1 / 16.7 / 15.3 in 128 / 64 / 32, swarm64 (768, 15 grown)
#: 40.0 / 35.3 in 128 / 64, all bit-identical; row32 (nothing grows) 2.1 / 2.2 in 128 / 32.
#: Where a pair grows, its growth iteration costs a chunk: 64 halves that for +~4 % where
#: nothing does.)
CHUNK_MIN = 64
#: At most this many stage-0 chunks (each iteration also merges its results into every pair's).
CHUNK_MAX = 16


def _per_uav(problem: PairsProblem) -> int:
    return problem.n_targets if problem.candidates is None else problem.candidates.shape[1]


def _chunks(problem: PairsProblem) -> tuple[int, int]:
    """(n0, c), static: stage 0 runs in n0 chunks of c slots, every growth iteration in one
    chunk of c slots. n0 divides the pairs per UAV (M, or K with candidates), so that chunk t,
    the pairs ≡ t (mod n0), holds the same number of every UAV's pairs: split over devices
    along the UAV axis (`fdsjax._shard`), every device runs its share of every chunk.
    ``problem.growth_chunks`` (None: chosen here) sets n0. n0 = 1 is one chunk of max(p, G)
    slots (padding where the pairs are fewer than the rungs)."""
    p, g, per = problem.n_searched, problem.growth.shape[0], _per_uav(problem)
    n0 = problem.growth_chunks
    if n0 is None:
        n0 = max(d for d in range(1, min(per, CHUNK_MAX) + 1)
                 if per % d == 0 and (d == 1 or p // d >= max(CHUNK_MIN, g)))
    elif not (isinstance(n0, int) and n0 >= 1 and per % n0 == 0):
        raise ValueError(f"growth_chunks: must be a positive divisor of the {per} pairs per UAV, "
                         f"got {n0!r}")
    return n0, (max(p, g) if n0 == 1 else p // n0)


def _growth_slots(problem: PairsProblem) -> tuple[int, int]:
    """(slots of one chunk, pairs re-searched in the growth rungs), both static. The b·G rung
    searches run in ceil(b·G / slots) growth iterations of `slots` DE problems each."""
    p = problem.n_searched
    return _chunks(problem)[1], max(1, min(p, problem.growth_batch))


def _solve_growing(problem: PairsProblem, solver, flat: PairDomain, key, generations: int,
                   ids=None, n_all: int | None = None):
    """Stage 0: every pair in its own domain; then (only if a pair is infeasible) the
    `growth_batch` infeasible pairs of lowest fitness in every rung of the ladder.

    Both run the same vmapped DE over chunks of c slots inside one `lax.while_loop`, so the
    DE is traced and compiled once (`_chunks`): stage 0 is n0 chunk iterations (chunk t: the
    pairs q·n0 + t, q < c), the growth as many as its rung searches need. The b·G rung
    searches are pair-major, c per iteration; the loop stops after stage 0 when every pair is
    feasible, and after the last iteration holding a rung of a pair still infeasible after
    stage 0. Each re-searched pair keeps the shortest feasible path among its rungs' (its own
    when none is feasible): a pair costs the plan (Eq. 11) its length and its length / speed,
    while the search's fitness (Algorithm 1 on key points) can favour a wider rung's longer
    route. A search's domain and key do not depend on the chunking (pair q: ``fold_in(key,
    q)``; rung search r: ``fold_in(gkey, r)``), nor, XLA's vmapped DE giving each slot the
    same floats at any batch size, its result (tests/test_growth.py checks chunked against one
    chunk bit for bit).

    ``ids`` ([p] int, candidates only): the pairs' indices among all ``n_all`` = N·M, so
    stage 0 gives a pair the key it has without candidates (``fold_in(key, i·M + j)``) and
    the growth stages fold from ``fold_in(key, n_all)``. Default: slot q is pair q of p.
    """
    p = flat.start.shape[0]
    g = problem.growth.shape[0]
    n0, c = _chunks(problem)
    _, b = _growth_slots(problem)
    slots = n0 * c  # >= p; more only with one chunk and fewer pairs than rungs (padding)
    if slots > p:
        flat0 = _take(flat, jnp.minimum(jnp.arange(slots), p - 1))
    else:
        flat0 = flat
    gkey = jr.fold_in(key, p if n_all is None else n_all)
    if ids is None:
        ids0 = jnp.arange(slots)
    else:  # slots past p (only when p < rungs) are padding, with keys of no pair
        ids0 = jnp.concatenate([ids, n_all + 1 + jnp.arange(slots - p)]).astype(ids.dtype)
    # Chunk t of stage 0 is column t of the [c, n0] view of the slots.
    cols = lambda x: x.reshape((c, n0) + x.shape[1:])
    col = lambda x, t: jax.lax.dynamic_index_in_dim(cols(x), t, axis=1, keepdims=False)
    q = jnp.arange(c)
    shape = jax.eval_shape(lambda: _search(  # shapes only: nothing enters the program
        problem, solver, _take(flat0, q), jax.vmap(lambda i: jr.fold_in(key, i))(q), generations))
    best = jax.tree_util.tree_map(lambda x: jnp.zeros((slots,) + x.shape[1:], x.dtype), shape)

    qs = jnp.arange(slots)

    def grown(it, sel):
        # The domains of growth iteration j = it - n0 lie among rung searches S·slots ...
        # S·slots + slots - 1 (S = j // n0) of the pair-major b·G list: built for all `slots`
        # of them at the end of the iteration before (one batch of `slots` domains, as when the
        # growth ran in stages of `slots`: XLA's rounding of a batch of domains may depend on
        # its size and fusion) and carried; iteration j reads its c of them.
        stage = jnp.maximum(it - n0, 0) // n0
        idx = jnp.minimum(stage * slots + qs, b * g - 1)
        pair = sel[idx // g]
        mult = problem.growth[idx % g]
        return jax.vmap(lambda u, v, m: _domain(problem, u, v, problem.pa * m))(
            flat.start[pair], flat.target[pair], mult)

    def body(carry):
        it, rungs, best, rung, sel, k = carry
        first = it < n0  # a stage-0 chunk, else growth iteration it - n0
        t = jnp.minimum(it, n0 - 1)
        off = (jnp.maximum(it - n0, 0) % n0) * c
        doms = jax.tree_util.tree_map(
            lambda x, z: where(first, col(x, t), jax.lax.dynamic_slice_in_dim(z, off, c)),
            flat0, rungs)
        r = jnp.maximum(it - n0, 0) * c + q
        idx = jnp.minimum(r, b * g - 1)
        pair = sel[idx // g]
        # Stage 0: slot q of chunk t has key fold_in(key, ids0[q·n0 + t]); growth: fold_in(gkey, r).
        # One fold_in call site for both (each is a threefry program of its own).
        k_data = where(first, jr.key_data(key), jr.key_data(gkey))
        keys = jax.vmap(lambda i: jr.fold_in(jr.wrap_key_data(k_data, impl=jr.key_impl(key)), i))(
            where(first, col(ids0, t), r))
        res = _search(problem, solver, doms, keys, generations)
        # Stage 0: the chunk's results are its pairs'.
        put = jax.tree_util.tree_map(
            lambda o, n: jax.lax.dynamic_update_index_in_dim(cols(o), n, t, axis=1).reshape(o.shape),
            best, res)
        # Growth: the shortest feasible rung of each pair (owners are only pairs infeasible
        # after stage 0): the pair enters Eq. (11) by its length.
        owner = where((r < b * g) & (idx // g < k), pair, -1)
        score = where(res[2].feasible, res[2].length, jnp.inf)
        mine = owner[None, :] == jnp.arange(slots)[:, None]  # [slots, c]
        # (A pair with no feasible slot this iteration must not take another pair's: its
        # `cand` is the minimum over its own slots, +inf, never the score of argmin's slot 0.)
        mine_score = where(mine, score[None, :], jnp.inf)
        pick = jnp.argmin(mine_score, axis=1)
        cand = jnp.min(mine_score, axis=1)
        cur = where(best[2].feasible, best[2].length, jnp.inf)
        better = jnp.any(mine, axis=1) & (cand < cur) & ~first
        new = _take(res, pick)
        best = jax.tree_util.tree_map(
            lambda o, n, u: where(first, u, where(
                better.reshape((slots,) + (1,) * (o.ndim - 1)), n, o)), best, new, put)
        rung = where(better, (idx % g + 1).astype(jnp.int32)[pick], rung)
        # After stage 0: the b infeasible pairs of lowest fitness; the first k of them are
        # infeasible (feasible pairs sort last).
        last0 = it == n0 - 1
        fe, fi = best[2].feasible[:p], best[2].fitness[:p]
        sel = where(last0, jnp.argsort(where(fe, jnp.inf, fi))[:b].astype(sel.dtype), sel)
        k = where(last0, jnp.sum(~fe[sel]), k)
        return it + 1, grown(it + 1, sel), best, rung, sel, k

    def cond(carry):
        # Growth iteration j = it - n0 is needed while it holds a rung of one of the k pairs.
        it, k = carry[0], carry[5]
        return (it < n0) | ((it - n0) * c < k * g)

    sel0 = jnp.zeros((b,), jnp.int32)
    init = (jnp.int32(0), grown(jnp.int32(0), sel0), best, jnp.zeros((slots,), jnp.int32), sel0,
            jnp.int32(0))
    _, _, best, rung, _, _ = jax.lax.while_loop(cond, body, init)
    best, rung = (jax.tree_util.tree_map(lambda x: x[:p], best), rung[:p]) if slots > p else (best, rung)
    return best + (rung,)


@filter_jit(options=SEARCH_OPTIONS)
def solve_pairs(problem: PairsProblem, solver, *, key: PRNGKeyArray, generations: int) -> PairsSolution:
    """Run the solver on every UAV–mission-point pair at once.

    Args:
        problem: the pair problems (`PairsProblem.from_scenario`).
        solver: a solver of the DE family (`ADEA`, `DE`, ...).
        key: PRNG key; pair p uses ``jr.fold_in(key, p)``.
        generations: number of generations (static).

    Returns:
        A `PairsSolution` indexed [UAV, mission point]. Its ``feasible`` is the device-side
        conservative verdict (`path_report`); `check_pairs` replaces it by the exact one.
    """
    doms = pair_domains(problem)
    flat = jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), doms)
    ids = _searched_ids(problem)
    if problem.domain_growth and problem.growth.shape[0] > 0:
        out = (_solve_growing(problem, solver, _take(flat, ids), key, generations, ids=ids,
                              n_all=flat.start.shape[0]) if problem.candidates is not None
               else _solve_growing(problem, solver, flat, key, generations))
    else:
        keys = jax.vmap(lambda p: jr.fold_in(key, p))(ids)
        sub = flat if problem.candidates is None else _take(flat, ids)
        out = _search(problem, solver, sub, keys, generations) + (jnp.zeros(ids.shape, jnp.int32),)
    return _finish(problem, doms, flat, out)


def _searched_ids(problem: PairsProblem, xp=jnp):
    """The searched pairs' indices among the N·M (``i·M + j``), in search order: every pair,
    or UAV i's candidates (``problem.candidates``) row by row. ``xp``: ``jnp`` (traced), or
    ``np`` for host int32 indices (`fdsjax._shard`)."""
    n, m = problem.n_uavs, problem.n_targets
    if problem.candidates is None:
        return xp.arange(n * m, dtype=None if xp is jnp else np.int32)
    cand = problem.candidates if xp is jnp else np.asarray(problem.candidates).astype(np.int32)
    return (xp.arange(n, dtype=cand.dtype)[:, None] * m + cand).reshape(-1)  # [N K]


def _finish(problem: PairsProblem, doms, flat, out) -> PairsSolution:
    """The `PairsSolution` of the searched pairs' results ``out`` (best genes, history, report,
    key points, trajectory, rung; one row per searched pair, `_searched_ids`' order)."""
    n, m = problem.n_uavs, problem.n_targets
    if problem.candidates is not None:
        return _scatter_candidates(problem, flat, out)
    unflat = lambda x: x.reshape((n, m) + x.shape[1:])
    best_x, hist, rep, kp, traj, rung = jax.tree_util.tree_map(unflat, out)
    ctrl = jnp.concatenate(
        [doms.start[:, :, None], doms.aux[:, :, None], kp, doms.target[:, :, None]], axis=2
    )
    return _solution(problem, best_x, hist, rep, kp, ctrl, traj, rung, jnp.ones((n, m), bool))


def _solution(problem, best_x, hist, rep, kp, ctrl, traj, rung, searched) -> PairsSolution:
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
        rung=rung,
        searched=searched,
    )


def _scatter_candidates(problem: PairsProblem, flat, out) -> PairsSolution:
    """The N·K candidate pairs' results ``out`` scattered into the [N, M] layout.

    Candidate (i, j) is searched exactly as without candidates (its domain, key
    ``fold_in(key, i·M + j)``, domain growth among the candidates); every other pair gets
    the placeholder `PairsSolution` describes (not searched, never feasible, finite).
    """
    n, m = problem.n_uavs, problem.n_targets
    ids = _searched_ids(problem)
    sub = _take(flat, ids)
    best_x, hist, rep, kp, traj, rung = out
    ctrl = jnp.concatenate([sub.start[:, None], sub.aux[:, None], kp, sub.target[:, None]], axis=1)
    # The placeholder of a pair not searched: the straight line start -> mission point.
    u, t = flat.start, flat.target  # [N M, 3]
    c = ctrl.shape[1]
    line = lambda k: u[:, None] + jnp.linspace(0.0, 1.0, k, dtype=u.dtype)[None, :, None] * (
        t - u)[:, None]
    ctrl0, traj0 = line(c), line(traj.shape[1])
    dist = jnp.sqrt(jnp.sum((t - u) ** 2, axis=-1))
    zero = lambda x: jnp.zeros((n * m,) + x.shape[1:], x.dtype)
    rep0 = jax.tree_util.tree_map(zero, rep)
    rep0 = eqx.tree_at(lambda r: (r.length, r.fitness, r.range_cost), rep0, (dist, dist, dist))
    base = (zero(best_x), zero(hist), rep0, ctrl0[:, 2:-1], traj0, jnp.full((n * m,), -1, jnp.int32),
            ctrl0, jnp.zeros((n * m,), bool))
    got = (best_x, hist, rep, kp, traj, rung, ctrl, jnp.ones(ids.shape, bool))
    full = jax.tree_util.tree_map(lambda b, x: b.at[ids].set(x, unique_indices=True), base, got)
    best_x, hist, rep, kp, traj, rung, ctrl, searched = jax.tree_util.tree_map(
        lambda x: x.reshape((n, m) + x.shape[1:]), full)
    rep = eqx.tree_at(lambda r: r.feasible, rep, rep.feasible & searched)
    return _solution(problem, best_x, hist, rep, kp, ctrl, traj, rung, searched)


@eqx.filter_jit
def _pair_route_checks(traj, threats):
    from ._routecheck import route_checks

    return jax.vmap(jax.vmap(lambda x: route_checks(x, threats)))(traj)


def _spread(values, mask):
    """``values`` of the pairs where ``mask`` ([N, M]) holds, in [N, M]; elsewhere the first
    pair's values (finite stand-ins for pairs judged infeasible anyway)."""
    full = np.empty(mask.shape + values.shape[1:], values.dtype)
    full[mask] = values
    full[~mask] = values[0]
    return full


def check_pairs(scenario, pairs: PairsSolution) -> PairsSolution:
    """Every pair judged by the plan's own final route checks; returns `pairs` with that verdict.

    The same functions and tolerances as `plan()`'s check of the assigned routes
    (`fdsjax._routecheck`: exact threat distances and height band (`route_band`, endpoints
    exempt) on the reported polyline, float64 turns of the control polygon,
    `route_violations` with the scale of every pair's route), so no pair is called feasible that the plan then rejects, and none rejected that
    it would accept. Host side, vectorised over all pairs' segments.
    """
    from ._routecheck import plan_scale, route_bands, route_turns_deg, route_violations

    n, m = pairs.length.shape
    traj = np.asarray(pairs.trajectory)
    ctrl = np.asarray(pairs.control_points)
    from ._cache import stage_call

    rd, nd, zmax = (np.asarray(a) for a in stage_call(_pair_route_checks, traj, scenario.threats()))
    air = scenario.airspace
    # Vectorised over every segment of every pair (the same float64 values as `route_band`
    # of each route alone); with candidates, of the pairs searched only (the others are
    # infeasible below whatever their placeholder measures: given a searched pair's values).
    searched = None if pairs.searched is None else np.asarray(pairs.searched, bool)
    if searched is None or searched.all():
        bv = route_bands(traj, scenario.terrain, air.min_clearance, air.max_agl)
        turn = route_turns_deg(ctrl)
    else:
        sub = route_bands(traj[searched], scenario.terrain, air.min_clearance, air.max_agl)
        bv = {k: _spread(np.asarray(v), searched) for k, v in sub.items()}
        turn = _spread(route_turns_deg(ctrl[searched]), searched)
    scale = plan_scale(scenario.terrain, traj, ctrl)
    ok = np.ones((n, m), bool)
    for j in range(m):
        for v in route_violations(scenario, np.full(n, j), clearance=bv["clearance"][:, j],
                                  clearance_limit=bv["clearance_limit"][:, j], agl=bv["agl"][:, j],
                                  agl_limit=bv["agl_limit"][:, j], turn=turn[:, j],
                                  radar_distance=rd[:, j], nofly_distance=nd[:, j],
                                  max_z=zmax[:, j], scale=scale):
            ok[v["uav"], j] = False
    # A non-finite route or control point is never feasible (no comparison with NaN fails).
    ok &= np.isfinite(traj).all(axis=(-2, -1)) & np.isfinite(ctrl).all(axis=(-2, -1))
    # Nor is a pair not searched (not a candidate): its route is a placeholder, not judged.
    if pairs.searched is not None:
        ok &= np.asarray(pairs.searched)
    return eqx.tree_at(lambda s: s.feasible, pairs, host_put(ok))


def merge_pairs(a: PairsSolution, b: PairsSolution) -> PairsSolution:
    """Two searches of the same [N, M] pairs as one: pair (i, j) from ``b`` where ``b``
    searched it and ``a`` did not, or ``b``'s path is feasible and ``a``'s is not or is longer
    (Eq. 11 charges a pair its length); else from ``a``. ``searched``: either's. Both must
    carry the exact verdict (`check_pairs`) for the choice to be the plan's."""
    sa = jnp.ones(a.length.shape, bool) if a.searched is None else a.searched
    sb = jnp.ones(b.length.shape, bool) if b.searched is None else b.searched
    take = sb & (~sa | (b.feasible & (~a.feasible | (b.length < a.length))))
    pick = lambda x, y: where(take.reshape(take.shape + (1,) * (x.ndim - 2)), y, x)
    out = jax.tree_util.tree_map(pick, eqx.filter(a, eqx.is_array), eqx.filter(b, eqx.is_array))
    out = eqx.combine(out, eqx.filter(a, eqx.is_array, inverse=True))
    return eqx.tree_at(lambda s: s.searched, out, sa | sb, is_leaf=lambda x: x is None)


def repair_pairs(scenario, problem: PairsProblem, pairs: PairsSolution, search, key, *,
                 rounds: int | None = None, progress=None) -> tuple[PairsSolution, list[dict]]:
    """Candidate repair (``planner.pair_candidates`` not every pair): while the feasible pairs
    (``pairs``, with `check_pairs`' verdict) admit no complete assignment, search N·K more.

    Candidates are the nearest pairs (`fdsjax._candidates`), chosen before any path is known;
    a mission point reachable from few directions (behind threats) can leave a cluster of
    outlying mission points with fewer feasible UAVs than members, and the plan infeasible
    while feasible pairs exist (the stress harness's swarm64: 10 mission points, 9 UAVs). Each
    round finds such a set (`fdsjax._candidates.deficient`), gives every UAV its nearest pairs
    of it not yet searched (`repair_candidates`), searches them with ``search(problem, key)``
    (the first search's compiled program: the same shapes) under ``fold_in(key, round + 1)``,
    judges them by `check_pairs` and merges them (`merge_pairs`). At most ``rounds``
    (`REPAIR_ROUNDS`) rounds; none when the first search's pairs already allow an assignment.
    The repaired pairs keep their DE paths (no gradient polish). Returns (pairs, one dict per
    round: side, size of the set, pairs feasible after, seconds).
    """
    import time

    from ._candidates import REPAIR_ROUNDS, deficient, repair_candidates

    rounds = REPAIR_ROUNDS if rounds is None else rounds
    if problem.candidates is None:
        return pairs, []
    k = int(problem.candidates.shape[1])
    log = []
    for r in range(rounds):
        gap = deficient(np.asarray(pairs.feasible))
        if gap is None:
            break
        t0 = time.perf_counter()
        side, x = gap
        cand = repair_candidates(scenario.starts(), scenario.target_positions(),
                                 np.asarray(pairs.searched), side, x, k)
        more = search(eqx.tree_at(lambda q: q.candidates, problem, jnp.asarray(cand)),
                      jr.fold_in(key, r + 1))
        more = check_pairs(scenario, more)
        pairs = merge_pairs(pairs, more)
        jax.block_until_ready(pairs.length)
        log.append({"side": side, "members": [int(v) for v in x],
                    "feasible": int(np.asarray(pairs.feasible).sum()),
                    "searched": int(np.asarray(pairs.searched).sum()),
                    "s": time.perf_counter() - t0})
        if progress is not None:
            who = "UAVs" if side == "uav" else "mission points"
            progress(f"      candidate repair {r + 1}: {x.size} {who} ({', '.join(map(str, x))}) "
                     f"had fewer feasible partners than members; {problem.n_uavs * k} more pairs "
                     f"searched, {log[-1]['feasible']} of {log[-1]['searched']} searched feasible "
                     f"({log[-1]['s']:.1f} s)")
    return pairs, log
