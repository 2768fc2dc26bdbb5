"""The same scenario plans the same in km and in m (`Scenario.unit_weights`).

The weights are given per km; a scenario in metres gets them converted so that every term
of the pair fitness and of Eq. (11) is 1000 times its km value. Checked on the terms
themselves (the same individuals, the same assignments), not through a stochastic search.
"""

from __future__ import annotations

import copy
import dataclasses
import itertools

import jax
import jax.numpy as jnp
import numpy as np

from fdsjax import Scenario
from fdsjax._assign import AssignProblem, _evaluate
from fdsjax._pairs import PairsProblem, pair_domains
from fdsjax._path_cost import path_fitness
from fdsjax._scenario import Weights

KM = {
    "name": "units",
    "unit": "km",
    "min_separation": 2.0,
    "terrain": {"source": "flat", "fit_box": [0, 40, 0, 40]},
    "airspace": {"min_clearance": 0.5},
    "planner": {"population": 10, "generations": 1, "key_points": 2, "samples": 24},
    "uav": [
        {"start": [4, 4, 1], "max_range": 60, "speed": [20, 40], "max_time": 2, "payload": 1},
        {"start": [8, 3, 1], "max_range": 60, "speed": [20, 40], "max_time": 2, "payload": 1},
    ],
    "target": [{"position": [34, 36, 1]}, {"position": [30, 30, 1]}],
    "radar": [{"center": [20, 18, 0], "radius": 5}],
    "nofly": [{"center": [14, 26], "radius": 4, "height": 6}],
}
_LENGTHS = ("start", "position", "center", "radius", "height", "max_range", "speed",
            "min_separation", "min_clearance", "fit_box")


def _in_metres(d):
    """The km scenario ``d`` written in metres (every length x 1000; times unchanged)."""
    out = copy.deepcopy(d)

    def scale(x):
        if isinstance(x, dict):
            return {k: (_x1000(v) if k in _LENGTHS else scale(v)) for k, v in x.items()}
        if isinstance(x, list):
            return [scale(v) for v in x]
        return x

    out = scale(out)
    out["unit"] = "m"
    return out


def _x1000(v):
    return [1000.0 * x for x in v] if isinstance(v, list) else 1000.0 * v


def test_unit_weights_convert_each_weight_by_its_dimension():
    km = Scenario.from_dict(KM)
    assert km.unit_weights() is km.planner.weights  # km: the weights as given
    w = Weights(mu=2.0, lam=3.0, tau=5.0, threat=7.0, terrain=100.0, turn=50.0, violation=1000.0)
    m = dataclasses.replace(km, unit="m", planner=dataclasses.replace(km.planner, weights=w))
    assert m.unit_weights() == Weights(mu=2.0, lam=3000.0, tau=5.0, threat=7.0, terrain=0.1,
                                       turn=50000.0, violation=1e6)


def test_pair_fitness_in_metres_is_1000_times_the_km_fitness():
    km, m = Scenario.from_dict(KM), Scenario.from_dict(_in_metres(KM))
    pk, pm = PairsProblem.from_scenario(km), PairsProblem.from_scenario(m)
    genes = jax.random.uniform(jax.random.key(3), (256, pk.n_genes))

    @jax.jit
    def fit(problem, genes):
        dom = jax.tree_util.tree_map(lambda x: x[0, 0], pair_domains(problem))
        return jax.vmap(lambda g: path_fitness(g, dom, problem.basis, problem.terrain,
                                               problem.search_threats, problem.weights,
                                               problem.geom))(genes)

    fk, fm = np.asarray(fit(pk, genes), np.float64), np.asarray(fit(pm, genes), np.float64)
    # The sample must hold individuals whose terrain, threat and turn penalties matter
    # (fitness well above Algorithm 1's range cost), or the check says nothing.
    assert np.all(np.isfinite(fk)) and np.ptp(fk) > 10 * np.min(fk)
    np.testing.assert_allclose(fm / 1000.0, fk, rtol=2e-4)
    # The ranking the DE selects by is the same.
    assert np.array_equal(np.argsort(fk)[:32], np.argsort(fm)[:32])


def _assign_problem(scenario, traj):
    """Eq. (11)'s problem of straight-line routes ``traj`` [N, M, S, 3] under the weights the
    planner uses for ``scenario`` (the fields plan's `assign_problem` fills)."""
    w = scenario.unit_weights()
    seg = np.linalg.norm(np.diff(traj, axis=2), axis=-1)
    arclen = np.concatenate([np.zeros(seg.shape[:2] + (1,)), np.cumsum(seg, axis=2)], axis=2)
    n = traj.shape[0]
    return AssignProblem(
        length=arclen[..., -1], path_ok=np.ones((n, n), bool), traj=traj, arclen=arclen,
        vmin=[u.speed[0] for u in scenario.uavs], vmax=[u.speed[1] for u in scenario.uavs],
        wmin=np.zeros(n), wmax=np.full(n, 0.5), max_range=[u.max_range for u in scenario.uavs],
        max_time=[u.max_time for u in scenario.uavs], capacity=np.ones(n), need=np.ones(n),
        order=np.array([[1, 0]]), min_sep=scenario.min_separation, mu=w.mu, lam=w.lam,
        tau=w.tau, violation=w.violation, order_margin=1e-3, n_time=64)


def test_eq11_totals_in_metres_are_1000_times_the_km_totals():
    # Four UAVs on crossing straight routes: separation, order, range and time all bind
    # for some of the 24 assignments.
    rng = np.random.default_rng(0)
    d = copy.deepcopy(KM)
    d["uav"] = [dict(d["uav"][0], start=[float(x), float(y), 1.0], max_range=float(r))
                for x, y, r in zip(rng.uniform(0, 40, 4), rng.uniform(0, 8, 4),
                                   rng.uniform(35, 60, 4))]
    d["target"] = [{"position": [float(x), float(y), 1.0]}
                   for x, y in zip(rng.uniform(0, 40, 4), rng.uniform(30, 40, 4))]
    km, m = Scenario.from_dict(d), Scenario.from_dict(_in_metres(d))
    u = np.linspace(0.0, 1.0, 17)[:, None]
    traj = (km.starts()[:, None, None] * (1 - u) + km.target_positions()[None, :, None] * u)
    perms = jnp.asarray(list(itertools.permutations(range(4))))
    ev = jax.jit(jax.vmap(_evaluate, in_axes=(None, 0)))
    rk = ev(_assign_problem(km, traj), perms)
    rm = ev(_assign_problem(m, traj * 1000.0), perms)
    tk, tm = np.asarray(rk.total, np.float64), np.asarray(rm.total, np.float64)
    count = np.asarray(rk.n_violations)
    assert count.min() < count.max()  # violations differ between assignments
    np.testing.assert_array_equal(np.asarray(rm.n_violations), count)
    np.testing.assert_allclose(np.asarray(rm.penalty), 1e6 * count)
    np.testing.assert_allclose(tm / 1000.0, tk, rtol=1e-5)
    assert int(np.argmin(tk)) == int(np.argmin(tm))
