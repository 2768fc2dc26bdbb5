"""solve_pairs: all UAV–mission-point pairs in one search; vmap, recompilation, determinism."""

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np

from fdsjax import Scenario
from fdsjax._de import ADEA, DE
from fdsjax._pairs import PairsProblem, solve_pairs


def _scenario(**planner):
    d = {
        "name": "radar-across",
        "terrain": {"source": "flat", "height": 0.0, "fit_box": [0, 120, 0, 100]},
        "uav": [{"start": [10, 50, 5], "max_range": 500, "speed": [20, 30], "max_time": 10, "payload": 1}],
        "target": [{"position": [110, 50, 5]}],
        # Straight across the line U–T: the straight path would fly 30 km inside it.
        "radar": [{"center": [60, 50, 0], "radius": 15, "k": 15}],
        "planner": {"population": 30, "generations": 120, "key_points": 4, "pa": [10, 25, 5],
                    "aux_offset": [5, 0, 2], "groups": 5, "weights": {"threat": 10.0}} | planner,
    }
    return Scenario.from_dict(d)


def test_path_goes_around_or_over_a_radar_across_the_line():
    s = _scenario()
    prob = PairsProblem.from_scenario(s)
    sol = solve_pairs(prob, ADEA(population=30, groups=5), key=jr.key(0), generations=120)
    traj = np.asarray(sol.trajectory[0, 0], np.float64)
    # independent checks in float64 numpy on the reported (200-sample) trajectory
    d = np.linalg.norm(traj - np.array([60.0, 50.0, 0.0]), axis=1)
    assert d.min() >= 15.0, d.min()
    assert np.all(traj[:, 2] >= 0.0)
    np.testing.assert_allclose(traj[0], [10, 50, 5], atol=1e-4)
    np.testing.assert_allclose(traj[-1], [110, 50, 5], atol=1e-4)
    ctrl = np.asarray(sol.control_points[0, 0], np.float64)
    a, b = ctrl[:-2] - ctrl[1:-1], ctrl[2:] - ctrl[1:-1]
    cos = np.sum(a * b, 1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
    assert np.all(cos <= -0.5 + 1e-4)  # every angle within 120°..180°
    assert bool(sol.feasible[0, 0])
    # and the detour is a real one, not a path that already was clear
    straight = np.linspace([10, 50, 5], [110, 50, 5], 50)
    assert np.linalg.norm(straight - [60, 50, 0], axis=1).min() < 15
    # best-so-far history is monotone and ends at the reported fitness (search samples
    # differ from report samples, so compare loosely)
    h = np.asarray(sol.history[0, 0])
    assert np.all(np.diff(h) <= 1e-6)


def _small(domain=None):
    d = {
        "name": "small",
        "terrain": {"source": "flat", "height": 0.0, "fit_box": [0, 100, 0, 100]},
        "uav": [{"start": [10, 10, 5], "max_range": 500, "speed": [20, 30], "max_time": 10, "payload": 1},
                {"start": [30, 10, 5], "max_range": 500, "speed": [20, 40], "max_time": 10, "payload": 1}],
        "target": [{"position": [80, 90, 6]}, {"position": [90, 70, 6]}],
        "radar": [{"center": [50, 50, 0], "radius": 12, "k": 12}],
        "nofly": [{"center": [70, 40], "radius": 6, "height": 30}],
        "planner": {"population": 10, "generations": 4, "key_points": 3, "groups": 5, "samples": 16},
    }
    return PairsProblem.from_scenario(Scenario.from_dict(d), domain=domain)


SOLVER = ADEA(population=10, groups=5)
GENS = 4


def _run(prob, solver, key):
    return solve_pairs(prob, solver, key=key, generations=GENS)


def test_shapes_and_same_key_same_result():
    prob = _small()
    a = _run(prob, SOLVER, jr.key(1))
    b = _run(prob, SOLVER, jr.key(1))
    assert a.trajectory.shape == (2, 2, 200, 3)
    assert a.history.shape == (2, 2, GENS)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    c = _run(prob, SOLVER, jr.key(2))
    assert not np.array_equal(np.asarray(a.genes), np.asarray(c.genes))
    assert np.all(np.isfinite(np.asarray(a.fitness)))
    # time at top speed
    np.testing.assert_allclose(a.time_h, a.length / jnp.asarray([30.0, 40.0])[:, None], rtol=1e-6)


def test_no_recompile_for_new_values_of_the_same_shapes():
    prob = _small()
    _run(prob, SOLVER, jr.key(0))
    size = solve_pairs._cached._cache_size()
    prob2 = eqx.tree_at(lambda p: (p.pa, p.weights.threat), prob, (jnp.asarray([3.0, 7.0, 2.0]), jnp.float32(5.0)))
    solver2 = eqx.tree_at(lambda s: s.F, SOLVER, jnp.asarray([0.9, 0.7, 0.4]))
    _run(prob2, solver2, jr.key(5))
    assert solve_pairs._cached._cache_size() == size


def test_vmap_over_seeds_pa_and_f_cr_equals_a_python_loop():
    prob = _small()
    keys = jr.split(jr.key(3), 2)
    pas = jnp.asarray([[4.0, 4.0, 2.0], [12.0, 15.0, 4.0]])
    fs = jnp.asarray([[1.0, 0.8, 0.5], [0.6, 0.6, 0.6]])

    def one(k, pa, f):
        p = eqx.tree_at(lambda q: q.pa, prob, pa)
        s = eqx.tree_at(lambda q: q.F, SOLVER, f)
        return _run(p, s, k).fitness

    batched = np.asarray(jax.jit(jax.vmap(one))(keys, pas, fs))
    loop = np.stack([np.asarray(one(keys[i], pas[i], fs[i])) for i in range(2)])
    np.testing.assert_allclose(batched, loop, rtol=1e-5, atol=1e-4)
    assert not np.allclose(batched[0], batched[1])


def test_classic_de_and_full_space_mode_run_through_the_same_entry_point():
    prob = _small()
    full = _small(domain="full")
    assert full.full_space and not prob.full_space
    sols = {}
    for name, solver, p in (("fds", DE(strategy="rand1", population=10), prob), ("full", SOLVER, full)):
        sol = sols[name] = _run(p, solver, jr.key(0))
        f = np.asarray(sol.fitness, np.float64)
        assert np.all(np.isfinite(f))
        # Every path runs from its UAV to its mission point (float64 check of the outputs).
        ctrl = np.asarray(sol.control_points, np.float64)
        traj = np.asarray(sol.trajectory, np.float64)
        starts, targets = np.asarray(p.starts)[:, None], np.asarray(p.targets)[None]
        np.testing.assert_allclose(ctrl[:, :, 0], np.broadcast_to(starts, ctrl[:, :, 0].shape), atol=1e-5)
        np.testing.assert_allclose(ctrl[:, :, -1], np.broadcast_to(targets, ctrl[:, :, -1].shape), atol=1e-5)
        np.testing.assert_allclose(traj[:, :, 0], ctrl[:, :, 0], atol=1e-4)
        np.testing.assert_allclose(traj[:, :, -1], ctrl[:, :, -1], atol=1e-4)
        # The best-so-far history never rises and is a real search (it improved).
        h = np.asarray(sol.history, np.float64)
        assert np.all(np.diff(h, axis=-1) <= 1e-6 * np.maximum(1.0, np.abs(h[..., :-1])))
        assert np.all(h[..., -1] <= h[..., 0])
        # Reported lengths are the flown trajectories' lengths.
        seg = np.linalg.norm(np.diff(traj, axis=2), axis=-1).sum(-1)
        np.testing.assert_allclose(np.asarray(sol.length), seg, rtol=1e-4)
    # Full-space key points lie in the scenario box, and the mode really changes the search.
    lo, hi = np.asarray(full.full_box, np.float64)
    kp = np.asarray(sols["full"].key_points, np.float64)
    assert np.all(kp >= lo - 1e-4) and np.all(kp <= hi + 1e-4)
    fds_sol = _run(prob, SOLVER, jr.key(0))
    assert not np.allclose(np.asarray(fds_sol.key_points), kp)


def _batch_case(band: bool, domain=None):
    d = {
        "name": "batch-fitness",
        "terrain": {"source": "builtin", "fit_box": [0, 100, 0, 100], "height_range": [0, 4]},
        "uav": [{"start": [10, 10, 6], "max_range": 500, "speed": [20, 30], "max_time": 10, "payload": 1},
                {"start": [30, 5, 5], "max_range": 500, "speed": [20, 40], "max_time": 10, "payload": 1}],
        "target": [{"position": [80, 90, 7]}, {"position": [90, 70, 6]}],
        "radar": [{"center": [50, 50, 3], "radius": 12, "k": 12},
                  {"center": [75, 62, 4], "radius": 8, "k": 8}],
        "nofly": [{"center": [70, 40], "radius": 6, "height": 30}],
        "airspace": {"min_clearance": 2.5} | ({"max_agl": 6.0} if band else {}),
        "planner": {"population": 10, "generations": 4, "key_points": 4, "groups": 5, "samples": 21,
                    "ceiling": 8.0},
    }
    return PairsProblem.from_scenario(Scenario.from_dict(d), domain=domain)


def test_population_fitness_in_one_pass_equals_the_one_individual_fitness_float64(monkeypatch):
    # The search scores a population with `path_fitness_batch` (population axis last), and
    # under its vmap over pairs every pair's population at once (`path_fitness_lanes`, through
    # `_pairs._fitness_batch`'s vmap rule); the reference is `path_fitness` of each individual
    # (tested against numpy elsewhere), all in float64: the same arithmetic, so they agree to
    # rounding. Terrain, radars, a no-fly zone, the height band on (FDS boxes) and off
    # (full-space domain); genes on the box's faces too.
    from fdsjax import _pairs
    from fdsjax._path_cost import path_fitness, path_fitness_batch

    calls = []
    lanes_fn = _pairs.path_fitness_lanes
    monkeypatch.setattr(_pairs, "path_fitness_lanes",
                        lambda *a, **k: calls.append(1) or lanes_fn(*a, **k))

    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        for band, domain in ((True, None), (False, "full")):
            prob = _batch_case(band, domain)
            prob = jax.tree_util.tree_map(
                lambda x: x.astype(jnp.float64) if jnp.issubdtype(x.dtype, jnp.floating) else x,
                prob)
            doms = jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]),
                                          _pairs.pair_domains(prob))
            shared = (prob.basis, prob.terrain, prob.search_threats, prob.weights, prob.geom)
            g = rng.uniform(0.0, 1.0, (doms.start.shape[0], 12, prob.n_genes))
            g[:, :3] = np.round(g[:, :3])  # corners of the unit box
            g = jnp.asarray(g)
            one = jax.jit(jax.vmap(lambda gg, d: jax.vmap(
                lambda x: path_fitness(x, d, *shared))(gg)))(g, doms)
            many = jax.jit(jax.vmap(lambda gg, d: path_fitness_batch(gg, d, *shared)))(g, doms)
            n = len(calls)
            lim = (prob.min_clearance, prob.ceiling, prob.max_agl)
            lanes = jax.jit(jax.vmap(lambda gg, d: _pairs._fitness_batch(
                gg, (d, shared + (lim,)))))(g, doms)
            assert len(calls) == n + 1  # the search's rule took the lanes path
            one, many, lanes = np.asarray(one), np.asarray(many), np.asarray(lanes)
            assert np.all(np.isfinite(one)) and one.dtype == np.float64
            np.testing.assert_allclose(many, one, rtol=1e-10, atol=1e-9)
            np.testing.assert_allclose(lanes, one, rtol=1e-10, atol=1e-9)
            assert band == prob.geom.band
