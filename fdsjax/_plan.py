"""`plan()`: the whole FDS-ADEA pipeline, scenario in, checked team plan out.

1. `solve_pairs`: ADEA over every UAV–mission-point pair at once (feasible domain space,
   path cost on the flown B-spline) → pair matrices d(i, j), t(i, j), feasibility; beyond 16
   mission points only each UAV's candidate pairs (``planner.pair_candidates``), the others
   infeasible.
   In band mode (a narrow AGL band, `fdsjax._follow.band_mode`) the pairs that fail their
   checks after the polish get their height profile fitted to the terrain on a finer basis
   (`fdsjax._follow.follow_pairs`) before the pairs' final verdict.
2. `solve_assignment`: permutation DE with code correction on Eq. (11) with the
   constraints of Eq. (12)–(24) and separation; the timing rule decides speeds and waits.
3. For N ≤ 8, `exact_assignment` enumerates every permutation under the same objective,
   so the DE's gap to the optimum is known.
4. With the gradient polish, the N assigned routes are refined on ``planner.refine_factor``
   times the key points (`fdsjax._refine`; kept only where every route check holds and
   shorter, and dropped where the re-scored assignment has more violations).
5. The chosen assignment is re-scored with a 2048-instant time grid (separation), and
   each assigned route is re-checked exactly as flown (straight segments between its
   reported samples) for terrain clearance, radar and no-fly intrusion and turns; the
   plan's violations list names each one with its value and limit.

`plan_document` turns a `Plan` into the ``fdsjax.plan/1`` dict written as plan.json.
"""

from __future__ import annotations

import math
import time
from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from jaxtyping import Array, Float, Int

from ._cache import compile_stage
from ._xla import ASSIGN_OPTIONS, CHECK_OPTIONS, filter_jit, host_put, where
from ._assign import (
    _DIRECT_MAX,
    EXACT_MAX_N,
    AssignProblem,
    AssignResult,
    MethodScore,
    _de_perm,
    _exact_all,
    _exact_perm,
    _local_search_perm,
    _maybe_table,
    _method_scores,
    _permutation_table,
    assignment_seed,
    evaluate_assignment,
    list_violations,
)
from ._contract import SCHEMA, length_slack
from ._de import ADEA
from ._de.select import solver_from_planner
from ._pairs import (PairsProblem, PairsSolution, check_pairs, merge_pairs, repair_pairs,
                     solve_pairs)
from ._shard import pair_mesh, split_search
from ._polish import PolishInfo, airspace_limits
from ._refine import flown_checks, refine_assigned
from ._deconflict import deconflict_check
from ._candidates import deficient
from ._follow import band_mode, flat_problem, follow_pairs
from ._polish import polish as polish_pairs
from ._tangent import route_starts
from ._routecheck import (
    plan_scale,
    route_bands,
    route_clearances,
    route_turns_deg,
    route_violations,
)
from ._waypoints import choose_waypoints, leg_report

__all__ = ["Plan", "plan", "plan_document"]

# The chosen assignment is re-scored on this many instants; between instants the
# assignment's separation check is exact for straight relative motion.
_CHECK_TIMES = 2048
# The assignment's search scores separation on this many instants, with a sound bound between
# them (`AssignProblem.sep_bound`): the linear rule on 128 instants overshot the exact closest
# approach by up to 13.6 m on swarm64's routes; the bound on 1024 finds the check's conflicts.
_SEARCH_TIMES = 1024


class Plan(eqx.Module):
    """A planned team mission (a pytree of arrays; `plan_document` makes it JSON).

    pairs: every pair's best path (`PairsSolution`, [N, M]); problem: the assignment
    problem built from them, on the fine check grid (`AssignProblem`); assignment: the
    chosen assignment, its timing and its Eq. (11) score re-checked on that grid
    (`AssignResult`; its separation is the reported one); exact: the enumerated optimum (N ≤ 8;
    its `MethodScore` on the search grid, or the chosen `AssignResult` where refinement kept
    its routes) or None; methods: ``chosen`` (the method whose assignment won), ``methods`` (each
    method's `MethodScore` on the search grid: perm, total, n_violations; those that ran:
    seed, local_search, de, exact), ``lower_bound`` and
    ``distance_lower_bound`` (floats, `assignment_seed`); assignment_history: [G] the DE's best Eq. (11) total per generation
    ([0] when the DE did not run: the exact enumeration alone, see `plan`); pairs_history: [G]
    the sum over pairs of the best path cost per generation; trajectory: [N, S, 3] each
    UAV's flown route; time_h: [N, S] the clock at each sample (wait + arc length / speed);
    control_points: [N, K+3, 3], or [N, factor·K+3, 3] when refined (``refine``: None, or
    ``factor``, ``accepted`` [N] and ``length_before`` [N] of `fdsjax._refine`; ``pairs``
    then holds the refined trajectory, length and time of each assigned pair); length: [N]; min_clearance: [N] the smallest height
    above the terrain along the route's straight segments (exact, `route_clearance`);
    max_turn_deg: [N] largest heading change of the control polygon (`route_turn_deg`); radar_distance:
    [N, R] closest approach to each radar centre; nofly_distance: [N, Z] closest
    horizontal approach to each no-fly axis while below its height (inf if never);
    max_z: [N] highest point of the route.
    """

    pairs: PairsSolution
    problem: AssignProblem
    assignment: AssignResult
    exact: MethodScore | AssignResult | None
    methods: dict
    assignment_history: Float[Array, " G"]
    pairs_history: Float[Array, " G"]
    trajectory: Float[Array, "N S 3"]
    time_h: Float[Array, "N S"]
    control_points: Float[Array, "N C 3"]
    length: Float[Array, " N"]
    min_clearance: Float[Array, " N"]
    max_turn_deg: Float[Array, " N"]
    radar_distance: Float[Array, "N R"]
    nofly_distance: Float[Array, "N Z"]
    max_z: Float[Array, " N"]
    perm: Int[Array, " N"]
    polish: PolishInfo | None = None
    refine: dict | None = None


def _with_routes(pairs: PairsSolution, perm, refined: dict, scenario) -> PairsSolution:
    """The pairs with each UAV's assigned pair flying its refined route (`fdsjax._refine`):
    trajectory, length and time (length / V_max) replaced, feasible where refined (it passed
    every route check); the control points stay the pair's own (the refined ones have
    another count: `Plan.control_points`)."""
    n = len(np.asarray(perm))
    i, j = np.arange(n), np.asarray(perm)
    traj, length, time_h, ok = (np.array(x) for x in (pairs.trajectory, pairs.length,
                                                        pairs.time_h, pairs.feasible))
    traj[i, j] = refined["trajectory"]
    length[i, j] = refined["length"]
    vmax = np.array([u.speed[1] for u in scenario.uavs], length.dtype)
    time_h[i, j] = (refined["length"] / vmax).astype(time_h.dtype)
    ok[i, j] |= refined["accepted"]  # a refined route passed every route check
    return eqx.tree_at(lambda s: (s.trajectory, s.length, s.time_h, s.feasible), pairs,
                       tuple(jax.device_put(x) for x in (traj, length, time_h, ok)))


def _arclen(traj):
    seg = jnp.sqrt(jnp.sum((traj[..., 1:, :] - traj[..., :-1, :]) ** 2, axis=-1))
    return jnp.concatenate([jnp.zeros_like(seg[..., :1]), jnp.cumsum(seg, axis=-1)], axis=-1)


def _routes(searched) -> np.ndarray | None:
    """``AssignProblem.routes`` of the pairs searched (``[N, M]`` bool, or None: every pair):
    each UAV's searched mission points, ascending; None when every pair was searched. A row
    with fewer than the most is padded with its lowest mission points not searched (their
    placeholders then count in separation, as without candidates: never fewer conflicts)."""
    if searched is None:
        return None
    s = np.asarray(searched, bool)
    if s.all():
        return None
    k = int(s.sum(axis=1).max())
    # Searched first (stable: ascending), then the rest ascending; the first k, re-sorted.
    order = np.argsort(~s, axis=1, kind="stable")[:, :k]
    return np.sort(order, axis=1).astype(np.int32)


def _put(x, dtype=None):
    """A host array on the device as ``jnp.asarray(x, dtype)`` makes it, by `host_put` of
    its numpy array (a scalar too: strongly typed, as a 0-d array): no program compiled."""
    return host_put(np.asarray(x) if dtype is None else np.asarray(x, dtype))


# On the host's arrays: one program each instead of one per operation (the same values).
_arclen_jit = jax.jit(_arclen)


@jax.jit
def _history_sum(history):
    return jnp.sum(history.reshape(-1, history.shape[-1]), axis=0)


def _threefry2x32(k1: int, k2: int, x1, x2):
    """Threefry-2x32 (20 rounds, JAX's `threefry_2x32`) of the uint32 words ``x1``, ``x2``
    under the key ``(k1, k2)``, in numpy: the same words, no program to compile."""
    x = [np.asarray(x1, np.uint32).copy(), np.asarray(x2, np.uint32).copy()]
    ks = [np.uint32(k1), np.uint32(k2), np.uint32(k1 ^ k2 ^ 0x1BD11BDA)]
    rot = ((13, 15, 26, 6), (17, 29, 16, 24))
    with np.errstate(over="ignore"):
        x[0] = x[0] + ks[0]
        x[1] = x[1] + ks[1]
        for i in range(5):
            for r in rot[i % 2]:
                x[0] = x[0] + x[1]
                x[1] = (x[1] << np.uint32(r)) | (x[1] >> np.uint32(32 - r))
                x[1] = x[1] ^ x[0]
            x[0] = x[0] + ks[(i + 1) % 3]
            x[1] = x[1] + ks[(i + 2) % 3] + np.uint32(i + 1)
    return x[0], x[1]


def _plan_keys(seed: int, key=None):
    """``jr.split(key)``'s two keys (``key`` default ``jr.key(seed)``). For the default key of
    a seed in ``[0, 2**31)`` under JAX's default PRNG (threefry, partitionable split), the
    split is computed in numpy (`_threefry2x32`: the same key data, checked against
    ``jr.split`` in tests/test_plan.py): no program for the seed, the split and the unstack
    (~0.2 CPU-s of every cold run); any other key is split by ``jr.split``."""
    if (key is None and 0 <= int(seed) < 2**31 and jax.config.jax_threefry_partitionable
            and jax.config.jax_default_prng_impl == "threefry2x32"):
        b1, b2 = _threefry2x32(0, int(seed), np.zeros(2, np.uint32), np.arange(2, dtype=np.uint32))
        return tuple(jr.wrap_key_data(np.array([b1[i], b2[i]], np.uint32), impl="threefry2x32")
                     for i in range(2))
    return tuple(jr.split(jr.key(seed) if key is None else key))


def assign_problem(scenario, pairs: PairsSolution, *,
                   n_time: int = _SEARCH_TIMES) -> AssignProblem:
    """The `AssignProblem` of a scenario's pair solutions (with candidate pairs, each UAV's
    ``routes`` are the pairs it searched: a placeholder takes no part in separation). The
    search's (fewer instants than the check's) bounds separation soundly between its instants
    (``sep_bound``): a pair it finds clear is clear on the routes it scored."""
    w = scenario.unit_weights()  # per km, converted to the unit
    order = np.array(scenario.order, dtype=np.int32).reshape(-1, 2)
    return AssignProblem(
        length=pairs.length,
        path_ok=pairs.feasible,
        traj=pairs.trajectory,
        arclen=_arclen_jit(pairs.trajectory),
        vmin=[u.speed[0] for u in scenario.uavs],
        vmax=[u.speed[1] for u in scenario.uavs],
        wmin=[u.wait[0] for u in scenario.uavs],
        wmax=[u.wait[1] for u in scenario.uavs],
        max_range=[u.max_range for u in scenario.uavs],
        max_time=[u.max_time for u in scenario.uavs],
        capacity=[u.payload for u in scenario.uavs],
        need=[t.payload for t in scenario.targets],
        order=order,
        min_sep=scenario.min_separation,
        mu=w.mu,
        lam=w.lam,
        tau=w.tau,
        violation=w.violation,
        routes=_routes(pairs.searched),
        n_time=n_time,
        sep_bound=n_time < _CHECK_TIMES,
    )


#: The assignment methods `plan()` runs, in the order that wins ties.
METHODS = ("exact", "de_local_search", "local_search", "de", "seed")


def _exact_alone(exact: bool, polish: int, all_methods: bool) -> bool:
    """Whether the assignment stage runs the exact enumeration alone beside the LSA seed:
    ``exact`` and ``polish > 0`` and not ``all_methods`` (see `_assign_stage`). One rule for
    what runs and for what `plan` says runs."""
    return bool(exact and polish > 0 and not all_methods)


def _chained(order) -> bool:
    """Whether some mission point is the later one of an order pair and the earlier one of
    another (``order`` [O, 2]): then a UAV can be delayed through a chain, a motion the timed
    table does not list, so `plan` runs the strict assignment stage straight away instead of
    the lookup-only one first (which would miss and cost both compiles)."""
    order = np.asarray(order).reshape(-1, 2)
    return bool(np.isin(order[:, 0], order[:, 1]).any())


@filter_jit(options=ASSIGN_OPTIONS)  # the classic emitters: a cheaper compile (fdsjax._xla)
def _assign_stage(aprob, solver, key, generations: int, polish: int, seed, exact: bool,
                  all_methods: bool = False, strict: bool = True):
    """The assignment methods in one compiled stage; the best total wins.

    With ``polish > 0``: seed (the LSA seed as is), de (the permutation DE seeded with it),
    local_search and de_local_search (local search from the seed and from the DE's best; one
    vmapped search, so it is compiled once). With ``polish == 0``, the paper's search alone:
    de unseeded, nothing else. exact: branch-and-bound enumeration (N <= 8), either way. With
    ``exact`` and ``polish > 0`` only exact and seed run unless ``all_methods``: exact is the
    optimum of the same Eq. (11), so the DE and the local search could only tie it (and ties go
    to exact). The methods return permutations; all are scored in one batch (`MethodScore`:
    Eq. (11)'s total and violation count, separation looked up in the searches' table where
    there is one, `_method_scores`; where the exact enumeration runs, by its branch and
    bound's own scoring in a pass of their own, `_exact_perm`'s ``extra``: one compiled Eq.
    (11) fewer; no full `AssignResult`, whose separation distances and times only the chosen
    assignment needs, re-scored by `_check`). The history is the DE's, empty when the DE does
    not run.

    Returns ``(perm, index of the chosen method, results (method -> `MethodScore`), history,
    found)``. ``strict=False``:
    where a separation table is used, its lookups (in the DE, the local search and the branch
    and bound) have no fallback to the full evaluation (a fifth of the stage's compile, and a
    branch that no run of Experiment 2, swarm24 or row64 took); ``found`` says whether every
    lookup was found. When it was, the searches scored every individual as the strict stage
    does (the same lookups, the fallback not taken): on the users' options every output was
    the strict stage's bit for bit there (XLA may still round the final evaluation's reported
    fields an ulp apart in the other program: seen at level 0). When not, the outputs are
    meaningless and `plan` runs the strict stage (whose ``found`` is always True).
    """
    n = aprob.n
    local = polish > 0
    heuristics = not _exact_alone(exact, polish, all_methods)
    if not heuristics and math.factorial(n) <= _DIRECT_MAX:
        # Small N: every permutation scored in one batch, exact and the seed read from it.
        full = jnp.asarray(_permutation_table(n))
        allres, i_exact = _exact_all(aprob, full)
        i_seed = jnp.argmax(jnp.all(full == seed[None, :], axis=1))
        pick = jnp.stack([i_exact, i_seed])
        batch = MethodScore(allres.perm[pick], allres.total[pick], allres.n_violations[pick])
        res = {"exact": jax.tree_util.tree_map(lambda x: x[0], batch),
               "seed": jax.tree_util.tree_map(lambda x: x[1], batch)}
        best = jnp.argmin(batch.total)  # exact: the first minimum (the seed can only tie it)
        return batch.perm[best], best, res, jnp.zeros(0, batch.total.dtype), jnp.array(True)
    # Separation of every UAV pair on every route pair, once, where it pays: the searches
    # below then look it up (the same totals).
    table = _maybe_table(aprob)
    strict = strict or table is None
    found = [jnp.array(True)]
    hist = None
    perms = {}
    if n < 2:
        perms["de"] = jnp.zeros(1, jnp.int32)
    elif heuristics:
        de, hist, got = _de_perm(aprob, solver, key, generations, seed if local else None,
                                 table=table, strict=strict)
        perms["de"] = de
        found.append(got)
    if local:
        perms["seed"] = seed
        if n >= 2 and heuristics:
            search = lambda q: _local_search_perm(aprob, q, polish, table=table, strict=strict)
            # One compiled search for both starts; a map, not a vmap, with the table (its
            # fallback branch must stay a branch, which a batched predicate would not).
            starts = jnp.stack([seed, de])
            ls, _, *got = (jax.vmap(search)(starts) if table is None
                           else jax.lax.map(search, starts))
            perms["local_search"], perms["de_local_search"] = ls[0], ls[1]
            found += [jnp.all(g) for g in got]
    names = [m for m in METHODS if m in perms or (m == "exact" and exact)]
    others = [m for m in names if m != "exact"]
    if exact and others:
        # The other methods scored by the branch and bound's own scoring, in a pass of their
        # own before its search (no second compiled Eq. (11) for them: ~0.8 of Experiment 2's
        # ~7 CPU-s of compile); their totals and counts are `_method_scores`' numbers.
        ex, rest, got = _exact_perm(aprob, jnp.asarray(_permutation_table(n)), 256, table,
                                    strict, extra=jnp.stack([perms[m] for m in others]))
        found.append(got)
        scored = {"exact": ex, **{m: jax.tree_util.tree_map(lambda x, i=i: x[i], rest)
                                  for i, m in enumerate(others)}}
        batch = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[scored[m] for m in names])
    else:
        if exact:
            ex = _exact_perm(aprob, jnp.asarray(_permutation_table(n)), 256, table, strict)
            if not strict:
                ex, got = ex
                found.append(got)
            perms["exact"] = ex
        # Each method's total and violation count, separation counted as the searches count
        # it (its table's lookup); the plan re-scores the chosen one in full (`_check`).
        batch, got = _method_scores(aprob, table, jnp.stack([perms[m] for m in names]), strict)
        found.append(got)
    res = {m: jax.tree_util.tree_map(lambda x, i=i: x[i], batch) for i, m in enumerate(names)}
    if hist is None:
        hist = (jnp.full(generations, res["de"].total) if "de" in res
                else jnp.zeros(0, batch.total.dtype))
    best = jnp.argmin(batch.total)  # first minimum: the earlier method in METHODS wins ties
    return batch.perm[best], best, res, hist, jnp.all(jnp.stack(found))


@filter_jit(options=CHECK_OPTIONS)  # the classic emitters: the same floats, a cheaper compile
def _check(check_problem: AssignProblem, pairs: PairsSolution, perm, speed=None, wait=None):
    """Re-score the chosen assignment on the fine grid and gather its routes (under the timing
    rule, or the timing ``speed``, ``wait`` of `fdsjax._deconflict`): ``(result, traj, time_h,
    ctrl, length)``, the clock and length from the check problem's ``arclen``. The routes'
    threat checks are `_refine.flown_checks`' (no copy of `route_checks` here: ~0.55 of this
    stage's 1.7 CPU-s of compile on Experiment 2)."""
    result = evaluate_assignment(check_problem, perm, speed=speed, wait=wait)
    n = pairs.length.shape[0]
    idx = jnp.arange(n)
    perm = result.perm
    traj = pairs.trajectory[idx, perm]
    ctrl = pairs.control_points[idx, perm]
    # The arc lengths the separation check flew the routes by (`assign_problem`'s, one small
    # program): not a second cumulative sum here, whose float32 rounding XLA may change
    # with the program around it.
    arc = check_problem.arclen[idx, perm]
    t = result.wait[:, None] + arc / result.speed[:, None]
    return result, traj, t, ctrl, arc[:, -1]


def _keep_where(keep, new, old):
    """Per pair [N, M]: the polished route where kept, else the DE's. A selection on host
    copies (exact: the values of ``jnp.where``), put back on the device: no program to
    compile (a jitted ``where`` over every leaf cost a compile on each cold run)."""
    keep = np.asarray(keep, bool)

    def pick(a, b):
        a, b = np.asarray(a), np.asarray(b)
        out = np.where(keep.reshape(keep.shape + (1,) * (b.ndim - 2)), a, b)
        return jax.device_put(out.astype(np.result_type(a, b), copy=False))

    return jax.tree_util.tree_map(pick, new, old)


def _polish_kwargs(scenario, steps):
    return {"steps": steps, **airspace_limits(scenario)}


#: The polish runs on every pair searched while there are at most this many (the demo,
#: Experiment 2: one call, as before round 10); above, on the pairs `_polish_rounds` picks.
POLISH_ALL_MAX = 64
#: Above `POLISH_ALL_MAX`: at most this many pairs per UAV are polished (rounds of
#: ``ceil(N / 2)`` pairs, one compiled program), and `fdsjax.polish` runs them this many at
#: a time (its ``chunk``).
POLISH_PER_UAV = 4
POLISH_CHUNK = 8
#: Where at most this many pairs were searched (single routes, two-UAV teams), the polish
#: also starts from the ``2**POLISH_SIDES`` left/right combinations around the obstacles
#: nearest each line (`fdsjax.polish`'s ``sides``): the DE may settle on the longer side of
#: a no-fly disc the line crosses near its centre, and a descent keeps the side it starts
#: on (single route of bench_stress seed 6, "single8": 94.53 -> 94.07 km, OMPL 94.07). Above
#: it the extra starts cost more than they gave (the demo, 9 pairs: the same objective,
#: +25 % polish run).
POLISH_SIDES_MAX_PAIRS = 4
POLISH_SIDES = 2
#: Where at most `POLISH_SIDES_MAX_PAIRS` pairs were searched, the route refinement also
#: starts from the shortest 2-D routes of this many homotopy classes around the obstacles
#: at flight height (`_refine_starts`, `fdsjax._tangent`): the polish picks a side at K key
#: points, where two classes can be within 0.1 % and the wrong one wins (bench_stress
#: single11: 1.0036 -> 1.0004x the floor, single9 1.0037 -> 1.0018, the rest of single0-11
#: x planner seeds 0-4 at most 1.0010; +0.25 CPU-s a warm single-route plan).
REFINE_CLASSES = 2


def _lsa_pairs(length, ok, searched) -> np.ndarray:
    """The flat pair ids ``i * M + j`` of the assignment minimising the summed length, a
    pair that fails its checks costing more than any that passes, one not searched more
    still (scipy's LSA; one pair per UAV where N <= M)."""
    from ._assign import linear_sum_assignment

    d = np.where(searched, np.asarray(length, np.float64), 0.0)
    d = np.where(np.isfinite(d), d, 0.0)
    big = float(np.abs(d).sum()) + 1.0
    cost = d + big * ~np.asarray(ok, bool) + big * ~searched
    rows, cols = linear_sum_assignment()(cost)
    ids = rows * length.shape[1] + cols
    return ids[searched.reshape(-1)[ids]]


def _round_size(n: int) -> int:
    """Pairs per call of `_polish_rounds`: ``ceil(N / 2)``."""
    return max(-(-n // 2), 1)


def _polish_rounds(run, pairs, searched):
    """The polish on the pairs an assignment may fly, in rounds (above `POLISH_ALL_MAX`).

    First the pairs of the assignment minimising the summed DE length (`_lsa_pairs`); then,
    while the budget lasts (`POLISH_PER_UAV` pairs per UAV), the pairs of that assignment on
    the lengths known so far, every pair not yet polished counted at its DE length times
    the lowest ratio polished / DE seen (the most any polish has shortened a route): the
    pairs that could still enter the assignment if they shortened as much. Stops when that
    assignment flies only polished pairs. Each call polishes ``B = ceil(N / 2)`` pairs (one
    program for every call): a round's new pairs, then, to fill the call, the pairs not yet
    polished whose estimate is closest above their UAV's in the assignment.

    ``run(pairs, ids)`` is the compiled polish (``ids`` [B] int32). Returns (pairs with the accepted
    routes, `PolishInfo` over every pair, number of calls).
    """
    n, m = searched.shape
    L0 = np.asarray(pairs.length, np.float64)
    ok0 = np.asarray(pairs.feasible, bool)
    B = _round_size(n)
    budget = min(POLISH_PER_UAV * n, int(searched.sum()))
    done = np.zeros(n * m, bool)
    acc = np.zeros(n * m, bool)
    L1, ok1 = L0.reshape(-1).copy(), ok0.reshape(-1).copy()
    after = L0.reshape(-1).copy()
    checks = np.zeros(n * m, bool)
    worst = np.zeros(n * m)
    queue = list(_lsa_pairs(L0, ok0, searched))
    cur, calls, rho = pairs, 0, 1.0
    flat_s = searched.reshape(-1)
    while int(done.sum()) < budget:
        # Not yet polished: the DE's length shortened by the best ratio seen, its DE verdict.
        est = np.where(done, L1, rho * L0.reshape(-1)).reshape(n, m)
        oks = np.where(done, ok1, ok0.reshape(-1)).reshape(n, m)
        chosen = _lsa_pairs(est, oks, searched)
        if not queue:
            queue = [int(i) for i in chosen if not done[i]]
            if not queue:
                break
        take = [i for i in dict.fromkeys(queue) if not done[i]][:B]
        queue = [i for i in queue if i not in take]
        if len(take) < B:  # fill: the closest above their UAV's pair in the assignment
            cols = {int(i) // m: est.reshape(-1)[i] for i in chosen}
            base = np.array([cols.get(i, np.inf) for i in range(n)])
            regret = est - base[:, None]
            free = flat_s & ~done
            free[take] = False
            regret = np.where(free.reshape(n, m), regret, np.inf).reshape(-1)
            extra = [int(i) for i in np.argsort(regret, kind="stable")[: B - len(take)]
                     if np.isfinite(regret[i])]
            take += extra
        if not take:
            break
        ids = np.asarray(take + take[-1:] * (B - len(take)), np.int32)
        cur, info = run(cur, _put(ids))
        calls += 1
        got = np.asarray(info.accepted).reshape(-1)[ids]
        new_len = np.asarray(info.length_after, np.float64).reshape(-1)[ids]
        acc[ids] |= got
        L1[ids] = np.where(got, new_len, L0.reshape(-1)[ids])
        ok1[ids] = np.where(got, True, ok0.reshape(-1)[ids])
        after[ids] = new_len
        checks[ids] = np.asarray(info.checks_ok).reshape(-1)[ids]
        worst[ids] = np.asarray(info.violation).reshape(-1)[ids]
        done[ids] = True
        shrink = L1[done & acc] / L0.reshape(-1)[done & acc]
        rho = min(float(shrink.min()), 1.0) if shrink.size else 1.0
    dt = np.asarray(pairs.length).dtype
    un = lambda x, t: _put(x.reshape(n, m).astype(t))
    info = PolishInfo(accepted=un(acc, bool), length_before=pairs.length,
                      length_after=un(after, dt), checks_ok=un(checks, bool),
                      violation=un(worst, dt), polished=un(done, bool))
    return cur, info, calls


def _polish_gate(scenario, problem, new, pairs, acc) -> np.ndarray:
    """Which accepted polished routes (``acc`` [N, M]) `plan` keeps: those whose exact lowest
    clearance between samples (`route_clearances`) is not below ``min(min_clearance, the DE
    route's)`` by more than the contract's slack, and that pass the plan's final route checks
    (`check_pairs`: the AGL band's top between samples, say) where the DE's route passes them.
    Never a pair not searched (its placeholder)."""
    acc = np.asarray(acc, bool)
    keep = acc.copy()
    if acc.any():
        terrain = scenario.terrain
        c_new = route_clearances(np.asarray(new.trajectory)[acc], terrain)
        c_old = route_clearances(np.asarray(pairs.trajectory)[acc], terrain)
        need = np.minimum(float(problem.min_clearance), c_old)
        scale = plan_scale(terrain, np.asarray(new.trajectory), np.asarray(new.control_points))
        slack = np.vectorize(lambda lim: length_slack(lim, scale))(need)
        keep[acc] = c_new >= need - slack
    if keep.any():  # the final route checks: never a pair that passed them lost
        f_new = np.asarray(check_pairs(scenario, _keep_where(keep, new, pairs)).feasible)
        f_old = np.asarray(check_pairs(scenario, pairs).feasible)
        keep &= f_new | ~f_old
    if pairs.searched is not None:  # a pair not searched keeps its placeholder (never feasible)
        keep &= np.asarray(pairs.searched, bool)
    return keep


def _polish_stage(scenario, problem, pairs, steps):
    """Gradient polish of the pairs, then the final route checks as the last gate.

    Every pair searched while there are at most `POLISH_ALL_MAX`; else the pairs
    `_polish_rounds` picks. A polished route the JAX checks accepted still goes back to
    the DE's where its exact lowest clearance between samples (`route_clearances`) is below
    ``min(min_clearance, the DE route's exact clearance)`` (never worse) by more than the
    contract's slack, or where it fails the plan's final route checks (`check_pairs`: the
    AGL band's top between samples, say) and the DE's route passes them.
    Returns (pairs, PolishInfo with ``accepted`` final, compile_s, run_s, calls).
    """
    t0 = time.perf_counter()
    new, info, calls, c_s = _run_polish(problem, pairs, _polish_kwargs(scenario, steps))
    keep = _polish_gate(scenario, problem, new, pairs, np.asarray(info.accepted))
    keep_j = _put(keep)
    merged = _keep_where(keep_j, new, pairs)
    jax.block_until_ready(merged.length)
    r_s = time.perf_counter() - t0 - c_s
    return merged, eqx.tree_at(lambda i: i.accepted, info, keep_j), c_s, r_s, calls


def _run_polish(problem, pairs, kw):
    """The polish program on ``problem``: every searched pair in one call up to
    `POLISH_ALL_MAX`, above it in `_polish_rounds`. Returns (polished pairs, PolishInfo,
    calls, compile_s)."""
    n = pairs.length.shape[0]
    searched = _searched(pairs)
    t0 = time.perf_counter()
    if int(searched.sum()) <= POLISH_SIDES_MAX_PAIRS:
        kw = {**kw, "sides": POLISH_SIDES}
    if int(searched.sum()) <= POLISH_ALL_MAX:
        run = compile_stage(polish_pairs, problem, pairs, **kw)
        c_s = time.perf_counter() - t0
        new, info = run(problem, pairs, **kw)
        return new, info, 1, c_s
    kw = {**kw, "chunk": POLISH_CHUNK}
    ids0 = _put(np.zeros(_round_size(n), np.int32))  # (jnp.zeros: a program of its own)
    run = compile_stage(polish_pairs, problem, pairs, ids=ids0, **kw)
    c_s = time.perf_counter() - t0
    new, info, calls = _polish_rounds(lambda pa, ids: run(problem, pa, ids=ids, **kw),
                                      pairs, searched)
    return new, info, calls, c_s


def _refine_starts(problem, pairs, perm, factor):
    """The route refinement's extra starts (`fdsjax._refine.refine_routes`' ``starts_xy``):
    for each UAV's assigned pair, the shortest 2-D routes of the `REFINE_CLASSES` best
    homotopy classes on the finer basis (`fdsjax._tangent.route_starts`), where at most
    `POLISH_SIDES_MAX_PAIRS` pairs were searched; else None (the demo's 9 pairs: the same
    objective to 4e-6 for 3x the refinement's run)."""
    if int(_searched(pairs).sum()) > POLISH_SIDES_MAX_PAIRS or REFINE_CLASSES == 0:
        return None
    idx = np.arange(len(perm))
    ctrl = np.asarray(pairs.control_points)[idx, np.asarray(perm)]
    return route_starts(problem.threats, ctrl, factor, REFINE_CLASSES)


def _searched(pairs) -> np.ndarray:
    """[N, M] bool: the pairs searched (all where the search had no candidates)."""
    return (np.ones(pairs.length.shape, bool) if pairs.searched is None
            else np.asarray(pairs.searched, bool))


def _horizontal_polish(scenario, problem, pairs, steps, columns: bool = False):
    """Band mode: the polish (`_polish_stage`'s program and rounds) on `_follow.flat_problem`
    (the terrain laid flat far below, no AGL top): each pair's horizontal route shortened
    around the threats, its heights left to the terrain following. Returns (the polished
    pairs, accepted [N, M] bool, compile_s, run_s); the caller keeps them where it follows.
    ``columns``: every threat a no-fly column over its reach into the band
    (`_follow.band_columns`; a program of its own), and every pair also starting on both
    sides of the obstacles nearest its line (``sides``): columns often overlap into a wall,
    and a descent keeps the side it starts on (round 13's var-band100-steep seed 4: UAV 0's
    routes all stayed in the wall without)."""
    kw = {**_polish_kwargs(scenario, steps), "max_agl": _put(np.float32(np.inf))}
    if columns:
        kw["sides"] = POLISH_SIDES
    t0 = time.perf_counter()
    new, info, _, c_s = _run_polish(flat_problem(problem, columns=columns), pairs, kw)
    acc = np.asarray(info.accepted, bool) & _searched(pairs)
    jax.block_until_ready(new.length)
    return new, acc, c_s, time.perf_counter() - t0 - c_s


def _say(progress, msg):
    if progress is not None:
        progress(msg)


def plan(
    scenario,
    *,
    key=None,
    solver=None,
    assignment_solver=None,
    generations: int | None = None,
    assignment_generations: int | None = None,
    exact: bool | None = None,
    progress: Callable[[str], None] | None = None,
    timing: dict | None = None,
    polish: bool | None = None,
    devices=None,
    all_methods: bool = False,
) -> Plan:
    """Plan a whole team mission.

    Args:
        scenario: a validated `Scenario`.
        key: PRNG key (default: ``jr.key(scenario.planner.seed)``).
        solver: the pair solver (default: ``planner.algorithm`` with the planner's settings).
        assignment_solver: the assignment DE (default the same settings).
        generations, assignment_generations: default ``planner.generations``.
        exact: enumerate the optimal assignment (default: when N ≤ 8). With
            ``planner.polish > 0`` the enumeration then runs alone beside the LSA seed:
            its branch and bound is the optimum of the same Eq. (11), so the permutation DE
            and the local search could only tie it (``all_methods=True`` runs them too).
            With ``polish = 0`` (the paper's mode, the experiments) the DE runs either way.
        progress: called with one line per stage (e.g. ``print``).
        timing: if a dict is given, ``compile_s`` and ``run_s`` are stored in it, and
            ``stages``: each stage's ``{"compile_s", "run_s"}`` (``pairs``, ``polish`` when
            it runs, ``check_pairs``, ``assignment`` (the compiled stage), ``assignment_host``
            (building the assignment problem and its seed), ``checks``).
        polish: run the gradient polish after the DE (`fdsjax.polish`), on every pair
            searched up to `POLISH_ALL_MAX`, else on the pairs an assignment may fly
            (`_polish_rounds`); a polished route replaces the DE's only where it passes the
            checks, the exact float64 terrain clearance and the final route checks included,
            and is shorter. Default ``planner.gradient_polish``.
        devices: the devices the pair search is split over (`fdsjax.split_search`: each
            device searches its share of the pairs, with no collective; the same routes as on
            one device): default every local device of the default backend, at most one per
            4 searched pairs (`fdsjax.pair_mesh`). Everything after the pair search runs on the
            first. ``fdsjax run`` makes one CPU device per core (at most 4, `cli._cpu_devices`;
            ``--cpu-devices 1`` for none); a library user gets several CPU devices with
            ``jax.config.update("jax_num_cpu_devices", 2)`` before JAX starts.
        all_methods: run every assignment method even where the exact enumeration makes
            the heuristics redundant (``polish > 0`` and ``exact``); the chosen assignment is
            the same (ties go to exact), plan.json's ``objective.methods`` lists them all
            and ``convergence.assignment`` holds the DE's history (else empty).

    Returns:
        the `Plan`.
    """
    p = scenario.planner
    solver = solver or solver_from_planner(p)
    assignment_solver = assignment_solver or ADEA(population=p.population, groups=p.groups)
    gens = generations or p.generations
    agens = assignment_generations or p.generations
    n = scenario.n_uavs
    exact = (n <= EXACT_MAX_N) if exact is None else exact
    k_pairs, k_assign = _plan_keys(p.seed, key)
    stages: dict[str, dict] = {}

    def took(name, c_s, r_s):
        st = stages.setdefault(name, {"compile_s": 0.0, "run_s": 0.0})
        st["compile_s"] += c_s
        st["run_s"] += r_s

    problem = PairsProblem.from_scenario(scenario)
    mesh = pair_mesh(problem.n_searched, devices)
    m = scenario.n_targets
    kc = None if problem.candidates is None else int(problem.candidates.shape[1])
    _say(progress, (f"[1/3] pair planning: {n} x {m} pairs" if kc is None else
                    f"[1/3] pair planning: searching {n} x {kc} of {n} x {m} pairs ({kc} nearest "
                    f"mission points per UAV)")
                   + f", population {solver.population}, {gens} generations"
                   + (f", split over {mesh.devices.size} devices" if mesh is not None else ""))
    do_polish = p.gradient_polish if polish is None else polish
    use_exact = bool(exact and n > 1)
    t0 = time.perf_counter()
    compiled = (compile_stage(solve_pairs, problem, solver, key=k_pairs, generations=gens)
                if mesh is None else  # split over the mesh with no collective; results on its first
                split_search(problem, solver, key=k_pairs, generations=gens, mesh=mesh,
                             compile=compile_stage))
    t1 = time.perf_counter()
    pairs = compiled(problem, solver, key=k_pairs, generations=gens)
    jax.block_until_ready(pairs.fitness)
    t2 = time.perf_counter()
    late = 0.0 if mesh is None else compiled.finish_compile_s  # compiled in its first call
    t1 += late
    took("pairs", t1 - t0, t2 - t1)
    grown = int(np.count_nonzero(np.asarray(pairs.rung) > 0))  # -1: not searched
    _say(progress, f"      compiled in {t1 - t0:.1f} s, ran in {t2 - t1:.2f} s"
                   + (f"; {grown} pair paths from a grown domain" if grown else ""))
    polish_info = None
    if do_polish:
        pairs, polish_info, c_s, r_s, calls = _polish_stage(scenario, problem, pairs,
                                                            p.polish_steps)
        took("polish", c_s, r_s)
        info = polish_info
        acc = np.asarray(info.accepted)
        sel = Ellipsis if kc is None else np.asarray(pairs.searched)  # the pairs searched
        before = float(np.asarray(info.length_before)[sel].sum())
        after = float(np.asarray(pairs.length)[sel].sum())
        of = acc.size if kc is None else f"{n * kc} searched"
        n_pol = int(np.asarray(info.polished).sum())
        which = ("" if calls == 1 else f"{n_pol} pairs an assignment may fly polished in "
                 f"{calls} rounds, ")
        _say(progress, f"      gradient polish ({p.polish_steps} steps): {which}"
                       f"{int(acc.sum())} of {of} pair routes replaced "
                       f"(shorter, or feasible where the DE's "
                       f"was not), total pair length {before:.6g} -> "
                       f"{after:.6g}; compiled in {c_s:.1f} s, "
                       f"ran in {r_s:.2f} s")

    # Pair feasibility is the final route check itself, run on every pair.
    t0 = time.perf_counter()
    pairs = check_pairs(scenario, pairs)
    t_check = time.perf_counter() - t0
    took("check_pairs", 0.0, t_check)
    nfeas = int(np.asarray(pairs.feasible).sum())
    _say(progress, (f"      {nfeas} of {n * m} pair paths feasible" if kc is None else
                    f"      {nfeas} of the {n * kc} pairs searched feasible (the other "
                    f"{n * (m - kc)} of {n * m}, not candidates, never are)")
                   + f" (final route checks, {t_check:.2f} s)")
    # Band mode (a narrow AGL band the coarse height cannot follow): the pairs that fail
    # their checks get their height profile fitted on a finer basis (fdsjax._follow) and are
    # judged again, so the assignment sees what the terrain following makes feasible.
    follow = None
    todo = ~np.asarray(pairs.feasible)
    if pairs.searched is not None:
        todo &= np.asarray(pairs.searched, bool)
    if todo.any() and band_mode(scenario, pairs, todo):  # (asked only where some pair fails)
        src, hacc = pairs, None
        if do_polish:  # the horizontal route first: the polish with the terrain laid flat
            hpol, hacc, c_s, r_s = _horizontal_polish(scenario, problem, pairs, p.polish_steps)
            hacc &= todo
            src = _keep_where(hacc, hpol, pairs)
            took("polish_horizontal", c_s, r_s)
            _say(progress, f"      horizontal polish (band mode, the terrain laid flat): "
                           f"{int(hacc.sum())} of {int(todo.sum())} failing pair routes "
                           f"shortened; compiled in {c_s:.1f} s, ran in {r_s:.2f} s")
        t0, t_cols = time.perf_counter(), 0.0
        fpairs, follow = follow_pairs(scenario, src, todo)
        finfo = follow
        if follow is not None:  # each pair's length before (the search's route)
            follow["length_before"] = np.asarray(pairs.length)
        if follow is not None and follow["followed"].any():

            def refollow(src, redo, fpairs):
                # The pairs ``redo`` of ``src`` followed again on the first follow's shapes
                # and checked: in ``fpairs`` where they pass.
                alt, _ = follow_pairs(scenario, src, redo, always=True,
                                      shapes=(follow["factor"], follow["n_samples"]))
                alt = check_pairs(scenario, alt)
                return _keep_where(redo & np.asarray(alt.feasible), alt, fpairs)

            fpairs = check_pairs(scenario, fpairs)
            redo = (np.zeros_like(todo) if hacc is None
                    else hacc & ~np.asarray(fpairs.feasible))
            if redo.any():  # a followed horizontal route that fails: the DE's, followed
                fpairs = refollow(pairs, redo, fpairs)
            if do_polish and deficient(np.asarray(fpairs.feasible) | ~_searched(fpairs)):
                # No complete assignment left: the horizontal polish again with every threat
                # a column over its reach into the band (the flat terrain let routes pass over
                # a radar dome the followed route then crossed: round 13's var-band100-steep
                # seed 4 and geo-band seed 10, INFEASIBLE on a radar).
                cpol, cacc, c_s, r_s = _horizontal_polish(scenario, problem, pairs,
                                                          p.polish_steps, columns=True)
                redo = cacc & todo & ~np.asarray(fpairs.feasible)
                took("polish_columns", c_s, r_s)
                t_cols = c_s + r_s
                if redo.any():
                    fpairs = refollow(_keep_where(redo, cpol, pairs), redo, fpairs)
                _say(progress, f"      no complete assignment: horizontal polish with the "
                               f"threats as columns over the band, {int(redo.sum())} pair "
                               f"routes re-polished; compiled in {c_s:.1f} s, ran in "
                               f"{r_s:.2f} s")
            pairs = fpairs
        else:
            follow = None
        t_f = time.perf_counter() - t0 - t_cols
        took("follow", 0.0, t_f)
        nf = int(np.asarray(pairs.feasible).sum())
        fails = [(k, v) for k, v in ({} if finfo is None else finfo["status"]).items()
                 if v != "ok"]
        _say(progress, f"      terrain following (band mode): {int(todo.sum())} pairs "
                       f"re-profiled" + ("" if follow is None else
                       f" on {follow['factor'] * scenario.planner.key_points + 3} control "
                       f"points, {follow['n_samples']} samples, "
                       f"{int(follow['followed'].sum())} solved")
                       + (f" (no height profile for {len(fails)}, e.g. uav {fails[0][0][0]} "
                          f"to mission point {fails[0][0][1]}: {fails[0][1]})" if fails else "")
                       + f"; {nf} pair paths feasible ({t_f:.2f} s)")
    if kc is not None:  # candidates leaving no feasible assignment: search more pairs

        def search_more(q, k):
            out = compiled(q, solver, key=k, generations=gens)
            if follow is not None:  # onto the followed pairs' shapes, followed likewise
                out = check_pairs(scenario, out)
                bad = ~np.asarray(out.feasible) & np.asarray(out.searched, bool)
                out, _ = follow_pairs(scenario, out, bad, always=True,
                                      shapes=(follow["factor"], follow["n_samples"]))
            return out

        t0 = time.perf_counter()
        pairs, rounds = repair_pairs(scenario, problem, pairs, search_more, k_pairs,
                                     progress=progress)
        if rounds:
            took("pairs_repair", 0.0, time.perf_counter() - t0)

    def assign(pairs):
        t0 = time.perf_counter()
        aprob = assign_problem(scenario, pairs)
        seeded = assignment_seed(aprob)
        took("assignment_host", 0.0, time.perf_counter() - t0)
        heuristics = not _exact_alone(use_exact, p.polish, all_methods)
        _say(progress, "[2/3] assignment: " + (
                       f"optimal pair-cost assignment (scipy LSA) as seed, local search, seeded "
                       f"permutation DE, {agens} generations, then up to {p.polish} swap/rotation "
                       f"moves" if p.polish else f"permutation DE, {agens} generations")
                       + (" + exact enumeration of "
                       f"{math.factorial(n)} assignments (branch and bound)" if use_exact else "")
                       if heuristics else
                       f"exact enumeration of {math.factorial(n)} assignments ("
                       + ("all scored at once" if math.factorial(n) <= _DIRECT_MAX else
                          "branch and bound")
                       + "), beside the optimal pair-cost assignment (scipy LSA)")
        # Compiled ahead of time, so compilation and run are timed apart.
        seed = _put(seeded["perm"])
        t0 = time.perf_counter()
        # First without the table's fallback (a cheaper compile); strictly only if some lookup
        # missed (the same outputs either way, see `_assign_stage`).
        args = (aprob, assignment_solver, k_assign, agens, p.polish, seed, use_exact,
                bool(all_methods))
        c_s = r_s = 0.0
        for strict in (True,) if _chained(aprob.order) else (False, True):
            stage = compile_stage(_assign_stage, *args, strict)
            t1 = time.perf_counter()
            perm, best_i, methods, ahist, found = stage(*args, strict)
            jax.block_until_ready(perm)
            t2 = time.perf_counter()
            c_s, r_s = c_s + t1 - t0, r_s + t2 - t1
            t0 = t2
            if bool(found):
                break
            _say(progress, "      a separation lookup missed: the assignment runs again with the "
                           "full evaluation as fallback")
        took("assignment", c_s, r_s)
        names = [m for m in METHODS if m in methods]
        chosen = names[int(best_i)]
        best = methods.get("exact")
        summary = ", ".join(f"{m} {float(methods[m].total):.6g}" for m in names)
        lb = seeded["lower_bound"]
        _say(progress, f"      {summary}; chosen: {chosen}; lower bound {lb:.6g}: "
                       f"compiled in {c_s:.1f} s, ran in {r_s:.2f} s")
        assignment_info = {
            "chosen": chosen,
            "methods": {m: methods[m] for m in names},
            "lower_bound": seeded["lower_bound"],
            "distance_lower_bound": seeded["distance_lower_bound"],
        }
        return perm, ahist, best, assignment_info

    perm, ahist, best, assignment_info = assign(pairs)
    if kc is not None:
        # Candidates whose pairs are all feasible can still leave the assignment flying
        # pairs never searched (their routes placeholders) where the searched routes
        # conflict in separation (the stress harness's swarm64, seed 1: 768 of 768 searched
        # pairs feasible, 4 UAVs on unsearched pairs). Up to REPAIR_ROUNDS rounds: every
        # UAV's unsearched pairs of those mission points first (then its nearest others),
        # searched by the same compiled program, and the assignment again.
        from ._candidates import REPAIR_ROUNDS, repair_candidates

        for r in range(REPAIR_ROUNDS):
            fly = np.asarray(perm)
            lost = ~np.asarray(pairs.searched, bool)[np.arange(n), fly]
            if not lost.any():
                break
            t0 = time.perf_counter()
            x = np.unique(fly[lost])
            cand = repair_candidates(scenario.starts(), scenario.target_positions(),
                                     np.asarray(pairs.searched), "target", x, kc)
            more = search_more(eqx.tree_at(lambda q: q.candidates, problem, _put(cand)),
                               jr.fold_in(k_pairs, (1 << 16) + r))
            pairs = merge_pairs(pairs, check_pairs(scenario, more))
            jax.block_until_ready(pairs.length)
            took("pairs_repair", 0.0, time.perf_counter() - t0)
            _say(progress, f"      the assignment flew {x.size} mission point(s) on pairs never "
                           f"searched ({', '.join(map(str, x))}): {n * kc} more pairs searched, "
                           f"{int(np.asarray(pairs.feasible).sum())} of "
                           f"{int(np.asarray(pairs.searched).sum())} searched feasible "
                           f"({time.perf_counter() - t0:.1f} s); the assignment again")
            perm, ahist, best, assignment_info = assign(pairs)

    refined = None
    factor = int(getattr(p, "refine_factor", 1))
    if follow is not None:  # the routes are followed on their own finer basis
        _say(progress, "      route refinement skipped: the routes follow the terrain "
                       "(band mode)")
    elif do_polish and factor > 1:
        refined, c_s, r_s = refine_assigned(scenario, problem, pairs, perm, factor=factor,
                                            compile_stage=compile_stage,
                                            starts_xy=_refine_starts(problem, pairs, perm, factor))
        took("refine", c_s, r_s)
        if refined is None:
            _say(progress, f"      route refinement ({factor}x key points): no route kept; "
                           f"compiled in {c_s:.1f} s, ran in {r_s:.2f} s")
        else:
            acc = refined["accepted"]
            _say(progress, f"      route refinement ({factor}x key points, "
                           f"{refined['control_points'].shape[1]} control points): "
                           f"{int(acc.sum())} of {n} routes shorter, flown length "
                           f"{float(refined['length_before'].sum()):.6g} -> "
                           f"{float(refined['length'].sum()):.6g}; compiled in {c_s:.1f} s, "
                           f"ran in {r_s:.2f} s")

    _say(progress, "[3/3] route checks")
    # The search scored separation on a coarse grid; the plan reports the fine one.
    t0 = time.perf_counter()
    flown = pairs if refined is None else _with_routes(pairs, perm, refined, scenario)
    check_problem = assign_problem(scenario, flown, n_time=_CHECK_TIMES)
    t_host = time.perf_counter() - t0
    t0 = time.perf_counter()
    check = compile_stage(_check, check_problem, flown, perm)
    t1 = time.perf_counter()

    def checked(problem, routes, q=None):
        """The check of assignment ``q`` (default the chosen one); where separation
        conflicts remain, again after de-confliction by timing (one UAV's speed or wait at a
        time, `fdsjax._deconflict`); then the routes' threat checks (`_refine.flown_checks`: the
        timing does not change them)."""
        q = perm if q is None else q

        def timed(speed, wait):
            args = (problem, routes, q, speed, wait)
            return compile_stage(_check, *args)(*args)

        out = deconflict_check(problem, check(problem, routes, q), timed, took, progress)
        checks = flown_checks(scenario, routes, out[0].perm)
        return tuple(out) + tuple(jax.device_put(a) for a in checks)

    out = checked(check_problem, flown)
    key = lambda r: (int(r.n_violations), float(r.total))
    # The check problem of the unrefined routes: the one above where nothing was refined,
    # else built once, where violations call for it.
    check_problem0 = check_problem if refined is None else None
    if refined is not None and int(out[0].n_violations) > 0:
        # Separation or timing may break on the refined routes: keep them only where the
        # unrefined ones have no fewer violations (and no lower total at as many).
        check_problem0 = assign_problem(scenario, pairs, n_time=_CHECK_TIMES)
        out0 = checked(check_problem0, pairs)
        if key(out0[0]) < key(out[0]):
            _say(progress, "      the refined routes break separation or timing: the "
                           "unrefined routes stand")
            refined, flown, check_problem, out = None, pairs, check_problem0, out0
    if int(out[0].n_violations) > 0:
        # Eq. (11) counts a separation conflict as any violation, though the de-confliction
        # may clear it: another method's assignment (the LSA seed, the DE, ...), or for small
        # N one of the enumeration's next best, its conflicts re-timed on the unrefined
        # routes, may be feasible where the chosen one is not.
        if check_problem0 is None:
            check_problem0 = assign_problem(scenario, pairs, n_time=_CHECK_TIMES)
        for q, whose in _retime_candidates(scenario, pairs, assignment_info, out[0].perm):
            out0 = checked(check_problem0, pairs, _put(q, np.int32))
            if key(out0[0]) < key(out[0]):
                _say(progress, f"      assignment {q.tolist()} ({whose}) re-timed "
                               f"has {int(out0[0].n_violations)} violation(s): it stands")
                refined, flown, check_problem, out = None, pairs, check_problem0, out0
            if int(out[0].n_violations) == 0:
                break
    result, traj, t, ctrl, length, rd, nd, zmax = out
    if refined is not None:
        ctrl = _put(refined["control_points"], ctrl.dtype)
        # Lower bounds of the pair matrices that hold the refined routes (each bound
        # holds for every assignment of them, the chosen one included).
        seeded = assignment_seed(assign_problem(scenario, flown))
        assignment_info["lower_bound"] = seeded["lower_bound"]
        assignment_info["distance_lower_bound"] = seeded["distance_lower_bound"]
        if best is not None and np.array_equal(np.asarray(best.perm), np.asarray(result.perm)):
            best = result  # refining the optimum's own routes keeps it the optimum
    clear = _put(route_clearances(np.asarray(traj), scenario.terrain))
    turn = _put(route_turns_deg(np.asarray(ctrl)))
    t2 = time.perf_counter()
    t_dc = stages.get("deconflict", {}).get("run_s", 0.0)  # a stage of its own
    took("checks", t1 - t0, t2 - t1 + t_host - t_dc)
    _say(progress, f"      compiled in {t1 - t0:.1f} s, ran in "
                   f"{t2 - t1 + t_host - t_dc:.2f} s")
    hist_pairs = _history_sum(pairs.history)
    if timing is not None:
        timing["compile_s"] = sum(st["compile_s"] for st in stages.values())
        timing["run_s"] = sum(st["run_s"] for st in stages.values())
        timing["stages"] = stages
    return Plan(
        pairs=flown,
        problem=check_problem,
        assignment=result,
        exact=best,
        methods=assignment_info,
        assignment_history=ahist,
        pairs_history=hist_pairs,
        trajectory=traj,
        time_h=t,
        control_points=ctrl,
        length=length,
        min_clearance=clear,
        max_turn_deg=turn,
        radar_distance=rd,
        nofly_distance=nd,
        max_z=zmax,
        perm=result.perm,
        polish=polish_info,
        refine=_follow_refine(follow, perm, length) if refined is None else {
            "factor": factor, "accepted": _put(refined["accepted"]),
            "length_before": _put(refined["length_before"])},
    )


#: Where the chosen assignment keeps violations after the de-confliction, `plan` re-times at
#: most this many of the enumeration's next-best assignments too (after the other methods';
#: only where every permutation is scored at once, N! <= _DIRECT_MAX). The stress harness's
#: var-speeds-order, seed 8: the optimum of Eq. (11) under the search's timing breaks the
#: mission order, which no timing mends; the runner-up keeps it and its one separation
#: conflict is for the de-confliction to clear.
RETIME_RUNNERS_UP = 5


@filter_jit(options=ASSIGN_OPTIONS)
def _ranked_perms(problem: AssignProblem, table, k: int):
    """The ``k`` permutations of ``table`` of lowest Eq. (11) total, lowest first (ties in the
    table's order; NaN last)."""
    res, _ = _exact_all(problem, table)
    total = where(jnp.isnan(res.total), jnp.inf, res.total)
    return table[jnp.argsort(total, stable=True)[:k]]


def _retime_candidates(scenario, pairs, assignment_info, perm) -> list:
    """``(assignment, whose)`` for `plan` to re-time where the chosen ``perm`` keeps
    violations: the other methods' (`_other_perms`), then up to `RETIME_RUNNERS_UP` of the
    enumeration's next best (N! <= _DIRECT_MAX), each once, none equal to ``perm``."""
    out = [(q, "another method's") for q in _other_perms(assignment_info, perm)]
    n = int(np.asarray(perm).shape[0])
    if n < 2 or math.factorial(n) > _DIRECT_MAX:
        return out
    seen = {tuple(np.asarray(perm).tolist())} | {tuple(q.tolist()) for q, _ in out}
    table = _permutation_table(n)
    k = min(len(table), RETIME_RUNNERS_UP + len(seen))
    ranked = np.asarray(_ranked_perms(assign_problem(scenario, pairs), host_put(table), k))
    extra = [q for q in ranked if tuple(q.tolist()) not in seen][:RETIME_RUNNERS_UP]
    return out + [(q, "the enumeration's next best") for q in extra]


def _other_perms(assignment_info, perm) -> list:
    """The distinct assignments of the methods `plan()` ran (``assignment_info["methods"]``,
    `MethodScore` or `AssignResult`), less ``perm``, lowest Eq. (11) total first."""
    seen, out = {tuple(np.asarray(perm).tolist())}, []
    for m in sorted(assignment_info.get("methods", {}).values(), key=lambda m: float(m.total)):
        q = tuple(np.asarray(m.perm).tolist())
        if q not in seen:
            seen.add(q)
            out.append(np.asarray(q))
    return out


def _follow_refine(follow, perm, length):
    """`Plan.refine` of terrain-followed routes (`fdsjax._follow`): every route has
    ``factor * K + 3`` control points; ``accepted`` the routes whose height was fitted,
    ``length_before`` their search's route's length (the route that failed its checks)."""
    if follow is None:
        return None
    n = len(np.asarray(perm))
    idx = (np.arange(n), np.asarray(perm))
    acc = follow["followed"][idx]
    before = np.where(acc, follow["length_before"][idx], np.asarray(length))
    return {"factor": int(follow["factor"]), "accepted": _put(acc),
            "length_before": _put(before, np.asarray(length).dtype), "follow": True}


# --------------------------------------------------------------------------- plan.json


def _f(x) -> float:
    return float(np.asarray(x))


def plan_violations(plan: Plan, scenario) -> list[dict]:
    """Every violated constraint of a plan, each with its value and limit.

    The assignment's own list (range, speed, time, payload, order, wait, separation, all
    scored on the fine check grid) with its generic
    ``"path"`` entries replaced by what is wrong with the path, from the dense route checks
    (``terrain_clearance``, ``radar``, ``nofly``, ``turn``, ``ceiling``); an ``"assignment"``
    entry for each UAV assigned a pair that was not searched (``pairs.searched``).
    """
    out = [v for v in list_violations(plan.problem, plan.assignment)
           if v["constraint"] != "path"]
    # A pair not searched (candidates) holds a straight-line placeholder, never a plan: the
    # route checks below could pass it, and its UAV takes no part in separation, so the
    # assignment itself is the violation.
    if plan.pairs.searched is not None:
        searched = np.asarray(plan.pairs.searched)
        for i, j in enumerate(np.asarray(plan.perm).tolist()):
            if not searched[i, j]:
                out.append(dict(constraint="assignment", uav=i, target=int(j), value=0.0,
                                limit=1.0, reason="pair not searched (not among the UAV's "
                                "planner.pair_candidates): its route is a placeholder"))
    # The scale of every pair's route, as `check_pairs` judged the pairs: same slack, same verdict.
    scale = plan_scale(scenario.terrain, plan.pairs.trajectory, plan.pairs.control_points)
    air = scenario.airspace
    band = route_bands(np.asarray(plan.trajectory), scenario.terrain, air.min_clearance,
                       air.max_agl)
    return out + route_violations(
        scenario,
        np.asarray(plan.perm),
        clearance=band["clearance"],
        clearance_limit=band["clearance_limit"],
        agl=band["agl"],
        agl_limit=band["agl_limit"],
        turn=np.asarray(plan.max_turn_deg),
        radar_distance=np.asarray(plan.radar_distance),
        nofly_distance=np.asarray(plan.nofly_distance),
        max_z=np.asarray(plan.max_z),
        scale=scale,
    )


def _num(x):
    """A finite float, or None (JSON null) for inf/NaN: no non-finite number reaches a file."""
    v = float(np.asarray(x))
    return v if np.isfinite(v) else None


def _lst(a) -> list:
    a = np.asarray(a, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        raise ValueError("non-finite value in a plan array")  # a bug, never silent garbage
    return a.tolist()


def plan_document(plan: Plan, scenario, *, timing: dict | None = None) -> dict:
    """The ``fdsjax.plan/1`` document of a plan (plain JSON-ready data, no NaN or inf)."""
    import dataclasses

    from . import __version__

    p = scenario.planner
    perm = np.asarray(plan.perm)
    a = plan.assignment
    violations = plan_violations(plan, scenario)
    unit = scenario.unit
    planner = dataclasses.asdict(p)
    planner["weights"]["lambda"] = planner["weights"].pop("lam")
    planner = {k: (list(v) if isinstance(v, tuple) else v) for k, v in planner.items()}
    # plan/1 readers find the clearance the route is checked against here (a copy of
    # scenario.airspace.min_clearance).
    planner["min_clearance"] = scenario.airspace.min_clearance
    routes = []
    speed = np.asarray(a.speed)
    wait = np.asarray(a.wait)
    threats = scenario.threats()
    scale = plan_scale(scenario.terrain, plan.trajectory, plan.control_points)
    # Host copies, indexed per route below (indexing a device array compiles a slice program
    # for every shape; the values are the same).
    trajs, ctrls, times = (np.asarray(x) for x in (plan.trajectory, plan.control_points,
                                                   plan.time_h))
    lengths, clears, turns = (np.asarray(x) for x in (plan.length, plan.min_clearance,
                                                      plan.max_turn_deg))
    for i in range(scenario.n_uavs):
        traj = np.asarray(trajs[i], np.float64)
        # The mission's waypoints: trajectory samples whose straight legs keep every limit.
        samples = choose_waypoints(traj, scenario, scale=scale, threats=threats)
        legs = leg_report(np.concatenate([traj[:1], traj[samples]]), scenario, threats)
        mission = dict(
            samples=[int(k) for k in samples],
            min_terrain_clearance=legs["min_terrain_clearance"],
            max_agl=legs["max_agl"],
            max_z=legs["max_z"],
            radar_distance=[_num(v) for v in legs["radar_distance"]],
            nofly_distance=[_num(v) for v in legs["nofly_distance"]],
        )
        routes.append(
            dict(
                uav=i,
                target=int(perm[i]),
                control_points=_lst(ctrls[i]),
                trajectory=_lst(trajs[i]),
                time_h=_lst(times[i]),
                length=_f(lengths[i]),
                speed=float(speed[i]),
                wait_h=float(wait[i]),
                min_terrain_clearance=_f(clears[i]),
                max_heading_change_deg=_f(turns[i]),
                mission=mission,
            )
        )
    pairs = plan.pairs
    fit = np.asarray(pairs.fitness, dtype=np.float64)
    searched = _searched(pairs)
    return {
        "schema": SCHEMA,
        "units": {"length": unit, "time": "h", "speed": f"{unit}/h"},
        "scenario": {
            "name": scenario.name,
            "terrain": "terrain.tif",
            "radars": [dict(center=list(r.center), radius=r.radius, k=r.k) for r in scenario.radars],
            "nofly": [dict(center=list(z.center), radius=z.radius, height=z.height) for z in scenario.nofly],
            "uavs": [
                dict(start=list(u.start), max_range=u.max_range, speed=list(u.speed),
                     max_time=u.max_time, payload=u.payload, wait=list(u.wait))
                for u in scenario.uavs
            ],
            "targets": [dict(position=list(t.position), payload=t.payload) for t in scenario.targets],
            "order": [list(o) for o in scenario.order],
            "min_separation": scenario.min_separation,
            "airspace": {k: _num(v) for k, v in dataclasses.asdict(scenario.airspace).items()},
            "warnings": list(scenario.warnings),
        },
        "planner": planner,
        "assignment": [int(j) for j in perm],
        "feasible": len(violations) == 0,
        "violations": violations,
        "objective": {
            "total": _f(a.total),
            "distance": _f(a.distance),
            "time": _f(a.time),
            "penalty": _f(a.penalty),
            "exact_optimum": None if plan.exact is None else _f(plan.exact.total),
            "gap_to_exact": None if plan.exact is None else _f(a.total) - _f(plan.exact.total),
            "exact_assignment": None if plan.exact is None else [int(j) for j in np.asarray(plan.exact.perm)],
            "lower_bound": float(plan.methods["lower_bound"]),
            "distance_lower_bound": float(plan.methods["distance_lower_bound"]),
            "gap_to_lower_bound": _f(a.total) - float(plan.methods["lower_bound"]),
            "chosen_method": plan.methods["chosen"],
            "methods": {
                m: {"total": _f(r.total), "assignment": [int(j) for j in np.asarray(r.perm)],
                    "n_violations": int(np.asarray(r.n_violations))}
                for m, r in plan.methods["methods"].items()
            },
        },
        "routes": routes,
        "pairs": {
            "length": _lst(pairs.length),
            "time_h": _lst(pairs.time_h),
            # null where not finite, or not searched (a placeholder, not a searched value),
            # or terrain-followed (the search scored the route before its heights were fitted)
            "fitness": [[v if np.isfinite(v) and ok else None for v, ok in zip(row, srow)]
                        for row, srow in zip(fit.tolist(), searched.tolist())],
            "feasible": np.asarray(pairs.feasible).tolist(),
            # planner.pair_candidates: the pairs searched; the others were not candidates
            # (never feasible, a straight-line placeholder).
            "searched": searched.tolist(),
            "n_searched": int(searched.sum()),
            "candidates_per_uav": None if searched.all() else int(searched.sum(axis=1).max()),
        },
        "min_separation": _num(a.min_separation),
        "convergence": {
            "pairs": _lst(plan.pairs_history),
            "assignment": _lst(plan.assignment_history),
        },
        "polish": None if plan.polish is None else {
            "pairs_replaced": int(np.asarray(plan.polish.accepted).sum()),
            "pair_length_before": _lst(plan.polish.length_before),
            "pair_length_after": _lst(pairs.length),
        },
        # fdsjax._refine: the assigned routes re-fitted on factor x the key points; every
        # route's control_points then has factor * key_points + 3 rows.
        "refinement": None if plan.refine is None else {
            "factor": int(plan.refine["factor"]),
            "control_points": int(ctrls.shape[1]),
            "routes_refined": np.asarray(plan.refine["accepted"], bool).tolist(),
            "length_before": _lst(plan.refine["length_before"]),
            "length_after": _lst(lengths),
            # fdsjax._follow (band mode): the routes' heights fitted to the terrain
            **({"terrain_following": True} if plan.refine.get("follow") else {}),
        },
        "timing": dict(timing or {"compile_s": 0.0, "run_s": 0.0}),
        "versions": {"fdsjax": __version__, "jax": jax.__version__},
    }
