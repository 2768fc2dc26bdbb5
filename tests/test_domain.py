"""Feasible domain space (Alg. 3) and the path cost (Alg. 1 + threats + terrain + turns)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from fdsjax._de.base import random_words, words_to_uniform
from fdsjax._domain import _place, _sort_rows, control_points, genes_to_key_points, make_domain, sample_genes, turn_cosines
from fdsjax._path_cost import PathWeights, path_fitness, path_report, range_cost
from fdsjax._spline import bspline_matrix
from fdsjax._terrain import Terrain
from fdsjax._threats import Threats

K = 4
TERRAIN = Terrain.from_array(
    np.add.outer(np.linspace(0, 2, 21), np.linspace(0, 3, 31)).astype(np.float32),
    x0=0.0, y0=0.0, dx=5.0, dy=5.0,
)  # a tilted plane on [0, 150] x [0, 100], heights 0..5
WEIGHTS = PathWeights(threat=jnp.float32(10.0), terrain=jnp.float32(100.0),
                      turn=jnp.float32(100.0), max_turn_deg=jnp.float32(60.0))


# Jitted (floats static): eagerly, each of its ops would compile on its own.
_make_domain = eqx.filter_jit(make_domain)


def _dom(start=(10.0, 20.0, 10.0), target=(130.0, 80.0, 12.0), pa=(8.0, 10.0, 3.0), clearance=0.5):
    return _make_domain(jnp.asarray(start), jnp.asarray(target), pa=jnp.asarray(pa),
                       aux_offset=jnp.asarray([5.0, 0.0, 2.0]), ceiling=20.0,
                       min_clearance=clearance, n_key=K)


def _section_frame_np(u, t):
    h = np.array([t[0] - u[0], t[1] - u[1], 0.0])
    e1 = h / np.linalg.norm(h)
    e3 = np.array([0.0, 0.0, 1.0])
    return e1, np.cross(e3, e1), e3


def test_domain_geometry_against_numpy():
    u, t = np.array([10.0, 20.0, 10.0]), np.array([130.0, 80.0, 12.0])
    dom = _dom()
    e1, e2, e3 = _section_frame_np(u, t)
    np.testing.assert_allclose(dom.aux, u + 5 * e1 + 2 * e3, rtol=1e-6)
    centers = np.array([u + (i / (K + 1)) * (t - u) for i in range(1, K + 1)])
    np.testing.assert_allclose(dom.centers, centers, rtol=1e-6)
    # genes 0.5 map to the box centres (lifted/capped only when needed: not here).
    kp = genes_to_key_points(dom, jnp.full((3 * K,), 0.5), TERRAIN)
    np.testing.assert_allclose(kp, centers, rtol=1e-5)
    # a corner gene maps to centre + Pa along the frame axes
    g = np.full((K, 3), 0.5)
    g[0] = [1.0, 0.0, 1.0]
    kp = np.asarray(genes_to_key_points(dom, jnp.asarray(g.ravel()), TERRAIN))
    want = centers[0] + 8 * e1 - 10 * e2 + 3 * e3
    assert np.any(np.all(np.abs(kp - want) < 1e-4, axis=1))


def test_key_points_sorted_along_track_and_lifted_above_terrain():
    dom = _dom(start=(10, 20, 1.0), target=(130, 80, 1.0), pa=(40.0, 10.0, 5.0), clearance=0.5)
    g = jr.uniform(jr.key(3), (200, 3 * K))
    kp = np.asarray(jax.jit(jax.vmap(lambda x: genes_to_key_points(dom, x, TERRAIN)))(g))
    e1 = np.asarray(dom.along)
    s = (kp - np.asarray(dom.start)) @ e1
    assert np.all(np.diff(s, axis=1) >= -1e-4)
    ground = np.asarray(TERRAIN.height(jnp.asarray(kp[..., :2])))
    assert np.all(kp[..., 2] >= ground + 0.5 - 1e-4)
    assert np.all(kp[..., 2] <= 20.0 + 1e-5)



@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), k=st.integers(1, 7), ties=st.booleans())
def test_sort_rows_is_a_stable_argsort(seed, k, ties):
    # The sort-free row order used for key points: the same rows as numpy's stable argsort,
    # bit for bit, ties (equal along-track coordinates) kept in their original order.
    rng = np.random.default_rng(seed)
    s = rng.integers(0, 3, k).astype(np.float32) if ties else rng.normal(size=k).astype(np.float32)
    pts = rng.normal(size=(k, 3)).astype(np.float32)
    got = np.asarray(jax.jit(_sort_rows)(jnp.asarray(s), jnp.asarray(pts)))
    np.testing.assert_array_equal(got, pts[np.argsort(s, kind="stable")])

THREATS = Threats.create(radars=[((70.0, 50.0, 3.0), 12.0, 12.0)], nofly=[((40.0, 35.0), 5.0, 30.0)])


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), dy=st.floats(15.0, 30.0), dz=st.floats(1.0, 6.0))
@example(seed=6678, dy=21.0, dz=1.0)  # no candidate of the last key point meets the turn limit
def test_feasible_domain_samples_satisfy_their_constraints(seed, dy, dz):
    dom = _dom(pa=(8.0, dy, dz))
    g = np.asarray(_sample(jr.key(seed), dom))
    assert g.shape == (3 * K,) and np.all((g >= 0) & (g <= 1))
    # the points as drawn (in slot order, after the ceiling cap and terrain lift)
    pts = np.asarray(_place(dom, jnp.asarray(g.reshape(K, 3)), TERRAIN))
    e = np.stack(_section_frame_np(np.asarray(dom.start), np.asarray(dom.target)), axis=1)
    local = (pts - np.asarray(dom.centers)) @ e
    assert np.all(np.abs(local[:, :2]) <= np.array([8.0, dy]) + 1e-3)
    ground = np.asarray(TERRAIN.height(jnp.asarray(pts[:, :2])))
    assert np.all(pts[:, 2] >= ground + 0.5 - 1e-4) and np.all(pts[:, 2] <= 20.0 + 1e-5)
    # never inside a threat (the boxes leave room around both threats here)
    for p in pts:
        assert np.linalg.norm(p - np.array([70.0, 50.0, 3.0])) >= 12.0
        assert np.linalg.norm(p[:2] - np.array([40.0, 35.0])) >= 5.0 or p[2] > 30.0
    # turn limit: 120° <= alpha <= 180° along U, A, k1..kK, wherever one of the key point's
    # candidates meets it; where none does, Alg. 3 keeps the least violating (its docstring):
    # checked against the candidates themselves, scored here in float64.
    poly = np.concatenate([[np.asarray(dom.start), np.asarray(dom.aux)], pts])
    cos = _cos3(poly[:-2], poly[1:-1], poly[2:])
    cands = None
    for i in np.nonzero(cos > -0.5 + 1e-4)[0]:
        if cands is None:
            cands = np.asarray(_candidates(jr.key(seed), dom), np.float64)  # [K, 64, 3]
        assert np.min(np.linalg.norm(cands[i] - pts[i], axis=1)) < 1e-4  # it is one of them
        c = _cos3(poly[i], poly[i + 1], cands[i])
        inside = (np.linalg.norm(cands[i] - [70.0, 50.0, 3.0], axis=1) < 12.0) | (
            (np.linalg.norm(cands[i][:, :2] - [40.0, 35.0], axis=1) < 5.0) & (cands[i][:, 2] <= 30.0))
        score = inside + np.maximum(c + 0.5, 0.0)
        assert np.all(score > 1e-4), (i, score.min())  # no candidate passed
        assert score.min() >= np.maximum(cos[i] + 0.5, 0.0) - 1e-4  # the least violating kept


def _cos3(a, b, c):
    u, v = np.asarray(a, np.float64) - b, np.asarray(c, np.float64) - b
    return np.sum(u * v, -1) / np.linalg.norm(u, axis=-1) / np.linalg.norm(v, axis=-1)


@jax.jit
def _candidates(key, dom):
    # Alg. 3's candidates of every key point, placed in its box as sample_genes places them.
    k = dom.centers.shape[0]
    g = words_to_uniform(random_words(key, (k, 64, 3)), dom.start.dtype)

    def place(center, gi):
        one = eqx.tree_at(lambda d: d.centers, dom, center[None, :])
        return jax.vmap(lambda q: _place(one, q[None, :], TERRAIN)[0])(gi)

    return jax.vmap(place)(dom.centers, g)


_sample = jax.jit(lambda k, d: sample_genes(k, d, TERRAIN, THREATS, n_candidates=64, max_turn_deg=60.0))


def test_turn_cosines_against_numpy():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(7, 3))
    got = np.asarray(turn_cosines(jnp.asarray(p, jnp.float32)))
    want = [np.dot(p[i - 1] - p[i], p[i + 1] - p[i]) / np.linalg.norm(p[i - 1] - p[i])
            / np.linalg.norm(p[i + 1] - p[i]) for i in range(1, 6)]
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    # a doubled point (zero-length leg) is finite and counts as straight
    p[3] = p[2]
    assert np.all(np.isfinite(np.asarray(turn_cosines(jnp.asarray(p)))))


def _alg1_numpy(u, a, k, t):
    u, a, k, t = (np.asarray(x, np.float64) for x in (u, a, k, t))
    dist1 = np.sqrt(np.sum((u - a) ** 2))
    dist2 = sum(np.sqrt(np.sum((k[i + 1] - k[i]) ** 2)) for i in range(len(k) - 1))
    dist3 = np.sqrt(np.sum((u - t) ** 2))
    dist4 = sum(np.sqrt(np.sum((k[i] - u) ** 2)) + np.sqrt(np.sum((k[i] - t) ** 2)) for i in range(len(k)))
    return 0.15 * dist1 + 0.15 * dist2 + 0.2 * dist3 + 0.5 * dist4


def test_range_cost_is_algorithm_1():
    rng = np.random.default_rng(1)
    for _ in range(5):
        u, a, t = rng.uniform(0, 100, (3, 3))
        k = rng.uniform(0, 100, (5, 3))
        got = float(range_cost(*(jnp.asarray(x, jnp.float32) for x in (u, a, k, t))))
        np.testing.assert_allclose(got, _alg1_numpy(u, a, k, t), rtol=1e-5)


def test_path_report_flags_against_numpy():
    dom = _dom()
    basis = jnp.asarray(bspline_matrix(K + 3, 200), jnp.float32)
    g = jr.uniform(jr.key(0), (3 * K,))
    # Jitted as the pipeline runs it (eagerly, each of its ops would compile on its own).
    rep, kp, traj = jax.jit(lambda x: path_report(x, dom, basis, TERRAIN, THREATS, WEIGHTS))(g)
    ctrl = np.asarray(control_points(dom, kp), np.float64)
    tr = bspline_matrix(K + 3, 200) @ ctrl
    np.testing.assert_allclose(traj, tr, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(float(rep.length), np.sum(np.linalg.norm(np.diff(tr, axis=0), axis=1)), rtol=1e-5)
    # the plane: h = 2 * y / 100 + 3 * x / 150
    ground = 2 * tr[:, 1] / 100 + 3 * tr[:, 0] / 150
    np.testing.assert_allclose(float(rep.min_clearance), np.min(tr[:, 2] - ground), atol=1e-4)
    d = np.linalg.norm(tr - np.array([70.0, 50.0, 3.0]), axis=1)
    assert bool(rep.radar_intrusion) == bool(np.any(d < 12.0))


def test_path_cost_gradient_matches_finite_differences_float64():
    with jax.enable_x64(True):
        dom = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), _dom())
        basis = jnp.asarray(bspline_matrix(K + 3, 64), jnp.float64)
        terr = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), TERRAIN)
        thr = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), THREATS)
        w = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), WEIGHTS)
        f = jax.jit(lambda g: path_fitness(g, dom, basis, terr, thr, w))
        grad_f, f_many = jax.jit(jax.grad(f)), jax.jit(jax.vmap(f))  # one program each
        rng = np.random.default_rng(2)
        eps = 1e-6
        steps = np.concatenate([np.eye(3 * K), -np.eye(3 * K)]) * eps  # the central stencil
        for _ in range(4):
            g = rng.uniform(0.05, 0.95, 3 * K)
            grad = np.asarray(grad_f(jnp.asarray(g)))
            assert np.all(np.isfinite(grad))
            fs = np.asarray(f_many(jnp.asarray(g + steps)), np.float64)
            fd = (fs[: 3 * K] - fs[3 * K:]) / (2 * eps)
            # The threat cost jumps at each radius; a sample crossing it inside the ±1e-6
            # stencil would break the comparison (not seen with these seeds).
            np.testing.assert_allclose(grad, fd, rtol=1e-4, atol=1e-4)


def _seg_dist2d(c, a, b):
    # float64: distance from c to the segment a-b (textbook projection, written here)
    d = b - a
    t = np.clip(np.dot(c - a, d) / np.dot(d, d), 0.0, 1.0)
    return float(np.linalg.norm(a + t * d - c))


def test_approach_point_of_a_mission_point_just_behind_a_threat():
    """A mission point 2 % outside a tall no-fly zone (or a radar ball at its altitude), the
    zone between it and the start: the last key point's box moves to the threat-free side,
    ``min(r, spacing)`` from T, on the start's side of the tangent, and its straight approach
    to T clears the zone (float64). A mission point farther out, beside the line, or above
    the zone's top keeps Alg. 3's boxes (the centres on the line U -> T)."""
    k = 5
    u = np.array([0.0, 0.0, 1.0])
    kw = dict(pa=jnp.asarray([1.0, 1.5, 0.5]), aux_offset=jnp.asarray([1.0, 0.0, 0.5]), ceiling=5.0,
              min_clearance=0.0, n_key=k)

    def centres(target, thr):
        dom = jax.jit(lambda s, t: make_domain(s, t, threats=thr, **kw))(
            jnp.asarray(u, jnp.float32), jnp.asarray(target, jnp.float32))
        return np.asarray(dom.centers, np.float64)

    line = lambda t: u + np.arange(1, k + 1)[:, None] / (k + 1) * (np.asarray(t) - u)
    rng = np.random.default_rng(3)
    for case in range(6):
        ang = rng.uniform(0, 2 * np.pi)
        r = rng.uniform(0.8, 2.0)
        cz = 20.0 * np.array([np.cos(ang), np.sin(ang)])          # the zone's axis
        away = cz / np.linalg.norm(cz)
        off = rng.uniform(-0.6, 0.6)                              # T off the line's far point
        rot = np.array([[np.cos(off), -np.sin(off)], [np.sin(off), np.cos(off)]])
        t2 = cz + 1.02 * r * (rot @ away)
        target = np.array([*t2, 1.2])
        if case % 2:
            thr = Threats.create(radars=[((*cz, 1.0), r / 0.95, r / 0.95)], nofly=[])
            r_at = np.sqrt((r / 0.95) ** 2 - 0.2 ** 2)            # the ball's section at T's z
            t2 = cz + 1.02 * r_at * (rot @ away)
            target = np.array([*t2, 1.2])
            r = r_at
        else:
            thr = Threats.create(radars=[], nofly=[(tuple(cz), r, 4.0)])
        c = centres(target, thr)
        ref = line(target)
        if _seg_dist2d(cz, ref[-1, :2], t2) >= r:  # the straight approach misses: no change
            np.testing.assert_allclose(c, ref, atol=1e-4)
            continue
        np.testing.assert_allclose(c[:-1], ref[:-1], atol=1e-4)
        p = c[-1, :2]
        spacing = np.linalg.norm(t2 - u[:2]) / (k + 1)
        assert np.linalg.norm(p - t2) == pytest.approx(min(r, spacing), rel=1e-4)
        assert _seg_dist2d(cz, p, t2) >= np.linalg.norm(t2 - cz) - 1e-4  # T is the closest point
        n = (t2 - cz) / np.linalg.norm(t2 - cz)
        tang = p - t2 - np.dot(p - t2, n) * n
        assert np.dot(tang, u[:2] - t2) > 0 and np.dot(p - t2, n) > 0  # start's side, outward
        assert c[-1, 2] == pytest.approx(ref[-1, 2], abs=1e-5)
    # Farther out (30 % of r), above a no-fly zone's top, or no threats: Alg. 3's boxes.
    cz = np.array([15.0, 0.0])
    for thr, target in ((Threats.create(radars=[], nofly=[(tuple(cz), 1.0, 4.0)]), [16.3, 0.0, 1.2]),
                        (Threats.create(radars=[], nofly=[(tuple(cz), 1.0, 1.0)]), [16.02, 0.0, 1.2]),
                        (Threats.create(radars=[], nofly=[]), [16.02, 0.0, 1.2])):
        np.testing.assert_allclose(centres(target, thr), line(target), atol=1e-4)
    moved = centres([16.02, 0.0, 1.2], Threats.create(radars=[], nofly=[(tuple(cz), 1.0, 4.0)]))
    assert abs(moved[-1, 1]) > 0.9  # the control: the same point below the top does move
