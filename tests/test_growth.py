"""Pair feasibility is the final route check; domains grow where a pair is infeasible."""

from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

import fdsjax
from fdsjax import Scenario, ScenarioError
from fdsjax._de import ADEA
from fdsjax._de.base import AbstractSolver, Info
from fdsjax._pairs import GROWTH_LADDER, PairsProblem, check_pairs, solve_pairs
from fdsjax._plan import plan, plan_violations
from fdsjax._routecheck import route_checks
from fdsjax._verify import (
    TerrainGrid,
    _nofly_distance,
    _radar_distance,
    max_turn_deg,
    min_clearance,
)

ROOT = Path(__file__).resolve().parents[1]


def _rough_tif(tmp_path, seed=0):
    """A synthetic rough DEM (metres, 60 m cells, ridges every ~300 m) as a GeoTIFF."""
    import rasterio
    from rasterio.transform import Affine

    rng = np.random.default_rng(seed)
    n = 161
    xs = np.arange(n) * 60.0
    X, Y = np.meshgrid(xs, xs)
    z = 300 + 60 * np.sin(X / 47.0) * np.cos(Y / 53.0) + 25 * rng.standard_normal((n, n))
    path = tmp_path / f"rough{seed}.tif"
    with rasterio.open(path, "w", driver="GTiff", width=n, height=n, count=1, dtype="float32",
                       transform=Affine(60.0, 0.0, 0.0, 0.0, -60.0, n * 60.0)) as f:
        f.write(z[::-1].astype(np.float32), 1)
    return path


def _random_scenario(rng, terrain: dict, box, z_lo, z_hi, scale):
    x0, x1, y0, y1 = box

    def xy():
        return [float(rng.uniform(x0 + 0.1 * (x1 - x0), x1 - 0.1 * (x1 - x0))),
                float(rng.uniform(y0 + 0.1 * (y1 - y0), y1 - 0.1 * (y1 - y0)))]

    def above():  # a point 2-10 % of the scene's size above the ground
        return {"xy": xy(), "agl": float(rng.uniform(0.002, 0.01) * scale)}

    def draw():
        radars = [{"center": xy() + [float(rng.uniform(z_lo, z_hi))],
                   "radius": float(rng.uniform(0.05, 0.12) * scale)} for _ in range(2)]
        return Scenario.from_dict({
            "name": "random", "unit": "km",
            "terrain": terrain,
            "uav": [{**above(), "max_range": 1e4, "speed": [50, 100], "max_time": 1e3,
                     "payload": 1} for _ in range(2)],
            "target": [above() for _ in range(2)],
            "radar": radars,
            "nofly": [{"center": xy(), "radius": float(0.06 * scale), "height": z_hi}],
            "airspace": {"min_clearance": 0.002 * scale},
            "planner": {"population": 10, "generations": 15, "key_points": 3, "groups": 5,
                        "samples": 24,
                        "pa": [0.1 * scale, 0.2 * scale, 0.5 * (z_hi - z_lo) + 0.01 * scale],
                        "aux_offset": [0.02 * scale, 0, 0.005 * scale],
                        "ceiling": z_hi + 0.05 * scale},
        })

    # A draw with an endpoint inside a threat is refused by validation: draw again.
    for _ in range(100):
        try:
            return draw()
        except ScenarioError:
            pass
    raise AssertionError("no valid random scenario in 100 draws")


def _independent_verdict(s, sol, i, j):
    """Every route-level check of pair (i, j) by the verifier's own numpy code (float64)."""
    t = s.terrain
    grid = TerrainGrid(z=np.asarray(t.z, np.float64), x0=float(t.x0), y0=float(t.y0),
                       dx=float(t.dx), dy=float(t.dy))
    traj = np.asarray(sol.trajectory[i, j], np.float64)
    ctrl = np.asarray(sol.control_points[i, j], np.float64)
    mc = s.airspace.min_clearance
    # Endpoints exempt (configs/README.md, [airspace]): the first and last segment need
    # min(min_clearance, that endpoint's own clearance).
    c_u = traj[0, 2] - grid.height(traj[0, 0], traj[0, 1])
    c_t = traj[-1, 2] - grid.height(traj[-1, 0], traj[-1, 1])
    margins = [min_clearance(traj[1:-1], grid)[0] - mc,
               min_clearance(traj[:2], grid)[0] - min(mc, c_u),
               min_clearance(traj[-2:], grid)[0] - min(mc, c_t),
               min(s.planner.ceiling, s.airspace.ceiling) - traj[:, 2].max(),
               (s.planner.max_turn_deg - max_turn_deg(ctrl)) / 100.0]
    margins += [_radar_distance(traj, r.center)[0] - r.radius for r in s.radars]
    margins += [_nofly_distance(traj, z.center, z.height)[0] - z.radius for z in s.nofly]
    return min(margins)


@pytest.mark.slow
def test_pair_and_final_verdicts_agree_on_random_scenarios(tmp_path):
    """Built-in DEM and a rough DEM with cells far finer than the search samples: the pair
    stage's verdict is the final route check's for 100 % of pairs (and the independent
    verifier's, wherever a pair is not within rounding of a limit)."""
    rng = np.random.default_rng(7)
    rough = _rough_tif(tmp_path)
    cases = [({"source": "builtin"}, (0, 29.9, 0, 31.8), 0.3, 1.2, 30.0)] * 3
    cases += [({"source": str(rough)}, (0, 9.6, 0, 9.6), 0.2, 0.45, 9.6)] * 3
    solver = ADEA(population=10, groups=5)
    pairs_seen = infeasible = 0
    for terrain, box, zlo, zhi, scale in cases:
        s = _random_scenario(rng, terrain, box, zlo, zhi, scale)
        prob = PairsProblem.from_scenario(s)
        sol = check_pairs(s, solve_pairs(prob, solver, key=jr.key(int(rng.integers(1 << 30))), generations=15))
        ok = np.asarray(sol.feasible)
        for i in range(2):
            for j in range(2):
                m = _independent_verdict(s, sol, i, j)
                if abs(m) > 1e-3:
                    assert ok[i, j] == (m >= 0), (terrain, i, j, m)
                pairs_seen += 1
                infeasible += not ok[i, j]
    assert pairs_seen == 24 and 0 < infeasible < 24  # both verdicts occur


@pytest.mark.slow
def test_plan_rejects_no_pair_the_pair_stage_accepted():
    s = fdsjax.load_scenario(ROOT / "configs" / "demo.toml")
    p = plan(s, generations=20, assignment_generations=20)
    viol = plan_violations(p, s)
    route = {"terrain_clearance", "radar", "nofly", "turn", "ceiling"}
    perm = np.asarray(p.perm)
    for i in range(s.n_uavs):
        rejected = any(v["uav"] == i and v["constraint"] in route for v in viol)
        assert bool(p.pairs.feasible[i, perm[i]]) == (not rejected)


@pytest.mark.slow
def test_experiment1_plans_feasibly_with_growth_and_grazes_radar_2_without():
    s = fdsjax.load_scenario(ROOT / "configs" / "experiment1.toml")
    assert tuple(s.planner.pa) == (10, 10, 5)
    solver = ADEA(population=s.planner.population, groups=s.planner.groups)
    out = {}
    for growth in (False, True):
        prob = PairsProblem.from_scenario(s, samples=48, domain_growth=growth)
        out[growth] = check_pairs(s, solve_pairs(prob, solver, key=jr.key(0), generations=s.planner.generations))
    off, on = out[False], out[True]
    # Growth off: the paper's reading, the domain centred on U→T cannot get round radar 2.
    assert not bool(off.feasible[0, 0]) and int(off.rung[0, 0]) == 0
    rd, _, _ = route_checks(off.trajectory[0, 0], s.threats())
    assert float(rd[1]) < s.radars[1].radius
    # Growth on: a wider rung gets round it; close to the shortest path round its ball (230.76 km).
    assert bool(on.feasible[0, 0]) and 1 <= int(on.rung[0, 0]) <= len(GROWTH_LADDER)
    assert 230.7 <= float(on.length[0, 0]) <= 236.0
    rd, _, _ = route_checks(on.trajectory[0, 0], s.threats())
    assert np.all(np.asarray(rd) >= np.asarray([r.radius for r in s.radars]))


def test_growth_leaves_feasible_pairs_alone_and_keeps_shapes():
    d = {
        "name": "easy", "unit": "km", "terrain": {"source": "flat", "fit_box": [0, 100, 0, 100]},
        "uav": [{"start": [10, 10, 5], "max_range": 500, "speed": [20, 30], "max_time": 10, "payload": 1}],
        "target": [{"position": [90, 80, 6]}],
        "planner": {"population": 10, "generations": 6, "key_points": 3, "groups": 5, "samples": 16},
    }
    s = Scenario.from_dict(d)
    solver = ADEA(population=10, groups=5)
    on = solve_pairs(PairsProblem.from_scenario(s), solver, key=jr.key(0), generations=6)
    off = solve_pairs(PairsProblem.from_scenario(s, domain_growth=False), solver, key=jr.key(0), generations=6)
    # Nothing in the way: stage 0 is today's search, bit for bit, and no rung is used.
    assert bool(on.feasible[0, 0]) and int(on.rung[0, 0]) == 0
    np.testing.assert_array_equal(np.asarray(on.genes), np.asarray(off.genes))
    assert on.trajectory.shape == off.trajectory.shape == (1, 1, 200, 3)
    assert jnp.asarray(GROWTH_LADDER).shape[1] == 3


class _BestOfSample(AbstractSolver):
    """A solver with no DE: the best of its ``population`` initial individuals (Algorithm 3's
    sampler), kept for every generation. Its result is a function of the key and the domain
    that two differently fused programs reproduce up to rounding of the path reports, with
    no selection to amplify it, so the growth test can demand the same rung and the same
    genes from a separate `_search`."""

    population: int = eqx.field(static=True, default=6)

    def propose(self, key, state, problem):
        return state.population, None

    def accept(self, state, trials, f, e, aux, problem):
        return state, Info(state.best_f, jnp.mean(state.fitness), jnp.zeros((3,), jnp.int32))


def test_growth_batch_beyond_one_stage_re_searches_every_pair_in_every_rung():
    """growth_batch = all 4 pairs: 4 x 3 rung searches in 3 stages of 4 slots. Each pair's
    result is the shortest feasible of its own rung searches (its own when none is), recomputed
    here with a separate `_search` on the same domains and keys: the j-th infeasible pair by
    stage-0 fitness searches rung r with key fold_in(fold_in(key, pairs), j * G + r).

    The solver is `_BestOfSample` (a DE's selection would amplify the rounding differences of
    the two programs into different searches, so that the shortest rung is another one): the
    check is the growth's bookkeeping (stages, owners, keys, domains, the pick), exact."""
    import dataclasses

    import jax

    from fdsjax._pairs import _domain, _growth_slots, _search

    s = fdsjax.load_scenario(ROOT / "configs" / "experiment1.toml")
    s = dataclasses.replace(s, planner=dataclasses.replace(
        s.planner, population=6, generations=1, key_points=2, candidates=2, samples=8))
    base = PairsProblem.from_scenario(s, domain_growth=True)
    re, g = 4, len(GROWTH_LADDER)
    prob = eqx.tree_at(lambda p: (p.starts, p.vmax), base,
                       (jnp.repeat(base.starts, re, 0), jnp.repeat(base.vmax, re)))
    assert _growth_slots(prob)[1] == 1  # the default: one stage of rungs
    prob = dataclasses.replace(prob, growth_batch=re)
    assert _growth_slots(prob) == (re, re)
    solver = _BestOfSample()
    key = jr.key(3)
    on = solve_pairs(prob, solver, key=key, generations=1)
    # Reference, `_search` compiled once for 12 domains. Stage 0: each pair in its own domain
    # (key fold_in(key, pair); padded to 12). Then the growth's order of the infeasible pairs,
    # lowest fitness first, and the rung searches of the j-th of them with keys
    # fold_in(fold_in(key, 4), j * G + rung).
    search = jax.jit(lambda f, k: _search(prob, solver, f, k, 1))
    stack = lambda doms: jax.tree_util.tree_map(lambda *x: jnp.stack(x), *doms)
    own = [_domain(prob, prob.starts[i % re], prob.targets[0], prob.pa) for i in range(re * g)]
    genes0, _, ref0, _, _ = search(stack(own), jax.vmap(lambda i: jr.fold_in(key, i))(jnp.arange(re * g) % re))
    feas0 = np.asarray(ref0.feasible[:re])
    order = np.argsort(np.where(feas0, np.inf, np.asarray(ref0.fitness[:re])), kind="stable")
    rungs = [_domain(prob, prob.starts[i], prob.targets[0], prob.pa * jnp.asarray(m))
             for i in order for m in GROWTH_LADDER]
    gkey = jr.fold_in(key, re)
    genes1, _, ref1, _, _ = search(stack(rungs), jax.vmap(lambda i: jr.fold_in(gkey, i))(jnp.arange(re * g)))
    # indexed by pair, then rung
    inv = np.argsort(order)
    genes1 = np.asarray(genes1).reshape(re, g, -1)[inv]
    feas = np.asarray(ref1.feasible).reshape(re, g)[inv]
    length = np.asarray(ref1.length).reshape(re, g)[inv]
    genes0 = np.asarray(genes0)
    # Every pair infeasible at stage 0, so the 12 rung searches fill all 3 growth stages; some
    # pairs have a feasible rung (searched in the last stage too) and some have none (they
    # keep their own result, and must not take another pair's from the same stage).
    assert not feas0.any()
    assert feas.any(axis=1).sum() >= 1 and (~feas.any(axis=1)).sum() >= 1
    assert feas[order[2:]].any()  # a pair whose rungs are searched in stage 2 or 3
    for i in range(re):
        lens = np.where(feas[i], length[i], np.inf)
        if np.isfinite(lens).any():
            r = int(np.argmin(lens))
            assert int(on.rung[i, 0]) == 1 + r, i
            assert bool(on.feasible[i, 0])
            np.testing.assert_allclose(np.asarray(on.genes[i, 0]), genes1[i, r],
                                       rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(float(on.length[i, 0]), lens.min(), rtol=1e-5)
        else:
            assert int(on.rung[i, 0]) == 0 and not bool(on.feasible[i, 0])
            np.testing.assert_allclose(np.asarray(on.genes[i, 0]), genes0[i], rtol=1e-5, atol=1e-6)


def test_growth_in_chunks_equals_one_chunk_bit_for_bit():
    """Stage 0 in n0 chunks of the pairs (chunk t: pairs t, t + n0, ...), growth in as many
    chunk iterations as its rung searches need: every pair's result (every field) is the
    one-chunk search's, with a DE, where every pair is re-searched in every rung (24 rung
    searches: 12 iterations of 2 slots against 3 stages of 8)."""
    import dataclasses

    from fdsjax._pairs import _chunks, _growth_slots

    s = fdsjax.load_scenario(ROOT / "configs" / "experiment1.toml")
    s = dataclasses.replace(s, planner=dataclasses.replace(
        s.planner, population=6, generations=2, key_points=2, candidates=2, samples=8))
    base = PairsProblem.from_scenario(s, domain_growth=True)
    # 2 UAVs x 4 mission points (copies of Experiment 1's pair): 4 pairs per UAV.
    prob = eqx.tree_at(lambda p: (p.starts, p.vmax, p.targets), base,
                       (jnp.repeat(base.starts, 2, 0), jnp.repeat(base.vmax, 2),
                        jnp.repeat(base.targets, 4, 0)))
    prob = dataclasses.replace(prob, growth_batch=8)
    assert _chunks(prob) == (1, 8)  # the default at 8 pairs: one chunk
    solver = ADEA(population=6, groups=3)
    key = jr.key(5)
    # The users' fusion emitters (the suite compiles with the classic ones, tests/conftest.py,
    # under which the two programs round apart): the bit-for-bit claim is the users' program's.
    from fdsjax import _xla

    search = _xla.filter_jit(solve_pairs._fn, options={**_xla.SEARCH_OPTIONS,
                                                        "xla_cpu_use_fusion_emitters": True})
    ref = search(prob, solver, key=key, generations=2)
    assert (np.asarray(ref.rung) > 0).any() and (np.asarray(ref.rung) == 0).any()
    chunked = dataclasses.replace(prob, growth_chunks=4)
    assert _growth_slots(chunked) == (2, 8)
    got = search(chunked, solver, key=key, generations=2)
    paths = jax.tree_util.tree_flatten_with_path(ref)[0]
    for (path, a), b in zip(paths, jax.tree_util.tree_leaves(got)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b),
                                      err_msg=jax.tree_util.keystr(path))
    with pytest.raises(ValueError, match="growth_chunks: must be a positive divisor of the 4"):
        _chunks(dataclasses.replace(prob, growth_chunks=3))


def test_auto_chunks_divide_the_pairs_per_uav():
    """At least CHUNK_MIN slots a chunk, at most CHUNK_MAX chunks, a divisor of M (or K)."""
    import dataclasses

    from fdsjax._pairs import CHUNK_MAX, CHUNK_MIN, _chunks

    d = {"name": "n", "unit": "km", "terrain": {"source": "flat", "fit_box": [0, 100, 0, 100]},
         "uav": [{"start": [10 + i, 10, 5], "max_range": 500, "speed": [20, 30], "max_time": 10,
                  "payload": 1} for i in range(16)],
         "target": [{"position": [10 + j, 80, 6]} for j in range(16)],
         "planner": {"population": 10, "generations": 6, "key_points": 3, "groups": 5}}
    prob = PairsProblem.from_scenario(Scenario.from_dict(d))
    assert _chunks(prob) == (4, 64) and CHUNK_MIN == 64 and CHUNK_MAX == 16
    few = eqx.tree_at(lambda p: p.starts, prob, prob.starts[:3])
    few = dataclasses.replace(few, vmax=prob.vmax[:3])
    assert _chunks(few) == (1, 48)  # 48 pairs: one chunk
    # 24 x 24 pairs: 8 chunks of 72 (12 would be chunks below 64 pairs).
    wide = eqx.tree_at(lambda p: (p.starts, p.vmax, p.targets), prob,
                       (jnp.tile(prob.starts, (2, 1))[:24], jnp.tile(prob.vmax, 2)[:24],
                        jnp.tile(prob.targets, (2, 1))[:24]))
    assert _chunks(wide) == (8, 72)
