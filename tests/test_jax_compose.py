"""fdsjax inside a caller's JAX code: jit, vmap and (where smooth) grad, no host callbacks.

Terrain height, threat costs, B-spline evaluation, the path cost, `solve_pairs` and `polish`
are used the way a user's own jitted function would use them; each jaxpr is searched for
callback primitives (a host round trip would break composability and speed).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

from fdsjax import ADEA, PairsProblem, Scenario, bspline_eval, polish, solve_pairs
from fdsjax._pairs import pair_domains
from fdsjax._path_cost import path_fitness


def _no_callbacks(fn, *args):
    text = str(jax.make_jaxpr(fn)(*args))
    assert "callback" not in text, "a host callback inside the traced function"


def _jit_no_callbacks(fn, *args):
    """``jax.jit(fn)(*args)`` from one trace, whose jaxpr (nested jaxprs printed in full) is
    searched for callbacks as `_no_callbacks` searches its own (no second trace of ``fn``:
    the DE and the polish take ~4 CPU-s to trace)."""
    traced = jax.jit(fn).trace(*args)
    assert "callback" not in str(traced.jaxpr), "a host callback inside the traced function"
    return traced.lower().compile()(*args)


@pytest.fixture(scope="module")
def setup():
    s = Scenario.from_dict({
        "name": "compose",
        "terrain": {"source": "builtin", "fit_box": [0, 60, 0, 40], "height_range": [0, 4]},
        "uav": [{"start": [5, 20, 8], "max_range": 500, "speed": [20, 30], "max_time": 10,
                 "payload": 1}],
        "target": [{"position": [55, 20, 8]}],
        "radar": [{"center": [30, 20, 4], "radius": 6, "k": 6}],
        "nofly": [{"center": [40, 28], "radius": 4, "height": 30}],
        "planner": {"population": 10, "generations": 6, "key_points": 3, "groups": 5},
    })
    prob = PairsProblem.from_scenario(s)
    return s, prob


def test_terrain_threats_and_spline_under_jit_vmap_grad(setup):
    s, prob = setup
    terrain, threats = s.terrain, s.threats()
    pts = jnp.asarray([[10.123, 12.377, 9.0], [30.61, 20.29, 6.0], [41.17, 27.33, 5.0]])  # off grid lines

    def f(p):
        return terrain.height(p[:2]) + threats.cost(p)

    vals = jax.jit(jax.vmap(f))(pts)
    np.testing.assert_allclose(vals, [f(p) for p in pts], rtol=1e-5)
    g = jax.jit(jax.vmap(jax.grad(lambda p: terrain.height(p[:2]))))(pts)
    # the terrain gradient against a central finite difference
    h = 1e-3  # inside one grid cell (bilinear: exact up to float32 rounding)
    for p, gi in zip(np.asarray(pts), np.asarray(g)):
        fd = [(float(terrain.height(jnp.asarray(p + h * e)[:2]))
               - float(terrain.height(jnp.asarray(p - h * e)[:2]))) / (2 * h) for e in np.eye(3)[:2]]
        np.testing.assert_allclose(gi[:2], fd, rtol=0.02, atol=5e-3)
    assert gi[2] == 0.0
    _no_callbacks(jax.vmap(f), pts)

    ctrl = jnp.asarray(np.random.default_rng(0).normal(size=(4, 6, 3)), jnp.float32)
    traj = jax.jit(jax.vmap(lambda c: bspline_eval(c, 50)))(ctrl)
    assert traj.shape == (4, 50, 3)
    np.testing.assert_allclose(traj[:, 0], ctrl[:, 0], atol=1e-5)
    gl = jax.grad(lambda c: jnp.sum(jnp.linalg.norm(jnp.diff(bspline_eval(c, 50), axis=0), axis=1)))(ctrl[0])
    assert np.all(np.isfinite(gl)) and np.any(gl != 0)
    _no_callbacks(lambda c: bspline_eval(c, 50), ctrl[0])


def test_path_cost_grad_and_solvers_inside_a_users_jit(setup):
    s, prob = setup
    dom = jax.tree_util.tree_map(lambda x: x[0, 0], pair_domains(prob))
    shared = (prob.basis, prob.terrain, prob.threats, prob.weights)

    def cost(genes):
        return path_fitness(genes, dom, *shared)

    genes = jr.uniform(jr.key(0), (5, prob.n_genes))
    f = _jit_no_callbacks(jax.vmap(cost), genes)
    assert np.all(np.isfinite(f))
    g = jax.jit(jax.grad(cost))(genes[0])
    assert np.all(np.isfinite(g))

    # A user's own jitted function: the DE then the polish, vmapped over two seeds.
    @jax.jit
    def best_length(key):
        sol = solve_pairs(prob, ADEA(population=10, groups=5), key=key, generations=6)
        new, info = polish(prob, sol, steps=12, stages=2, starts=1)
        return sol.length[0, 0], new.length[0, 0], info.accepted[0, 0]

    keys = jr.split(jr.key(1), 2)
    before, after, acc = _jit_no_callbacks(jax.vmap(best_length), keys)
    assert np.all(np.asarray(after) <= np.asarray(before) + 1e-4 * np.asarray(before))
    assert np.all(np.isfinite(np.asarray(after)))
