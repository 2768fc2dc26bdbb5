"""Radar and no-fly threats (Section 3.1, Eq. 8-10) against a float64 numpy reference."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fdsjax._threats import RADAR_EPS_FRACTION, Threats, nofly_threat, radar_threat

EPS = 1e-3  # documented pole guard: eps = 1e-3 * radius


# ---------------------------------------------------------------- numpy float64 reference
def ref_radar(p, c, r, k, guard=True):
    """Eq. (8)-(9) for one point and one radar, loops and floats only."""
    d2 = sum((p[i] - c[i]) ** 2 for i in range(3))
    if d2 >= r * r:
        return 0.0
    if guard:
        return (k / np.sqrt(d2 + (EPS * r) ** 2)) ** 4
    return (k / np.sqrt(d2)) ** 4


def ref_nofly(p, c, r, h):
    """Eq. (10) for one point and one cylinder; zone is d < R and z <= height."""
    d = np.hypot(p[0] - c[0], p[1] - c[1])
    if d >= r or p[2] > h:
        return 0.0
    return r**4 / (r**4 + d**4)


def ref_cost(p, radars, nofly):
    return sum(ref_radar(p, c, r, k) for c, r, k in radars) + sum(
        ref_nofly(p, c, r, h) for c, r, h in nofly
    )


def ref_grad(p, radars, nofly):
    """Analytic gradient of the guarded Eq. (8) and Eq. (10), derived by hand."""
    g = np.zeros(3)
    for c, r, k in radars:
        v = np.asarray(p) - np.asarray(c)
        d2 = v @ v
        if d2 < r * r:
            g += -4.0 * k**4 * (d2 + (EPS * r) ** 2) ** -3 * v
    for c, r, h in nofly:
        v = np.asarray(p[:2]) - np.asarray(c)
        q = v @ v  # d^2
        if q < r * r and p[2] <= h:
            g[:2] += -(r**4) * 4.0 * q * v / (r**4 + q * q) ** 2
    return g


# ---------------------------------------------------------------- scenarios
def f32(x):
    # Threat parameters as the float32 library will hold them, so the reference sees the same
    # numbers (the comparison then measures arithmetic, not input rounding).
    return np.asarray(x, dtype=np.float32).astype(np.float64)


def random_threats(rng, n_radar, n_nofly):
    radars = [
        (
            tuple(f32(rng.uniform([0, 0, 0], [200, 200, 10]))),
            float(f32(rng.uniform(5, 40))),
            float(f32(rng.uniform(1, 40))),
        )
        for _ in range(n_radar)
    ]
    nofly = [
        (
            tuple(f32(rng.uniform(0, 200, size=2))),
            float(f32(rng.uniform(5, 40))),
            float(f32(rng.uniform(10, 80))),
        )
        for _ in range(n_nofly)
    ]
    return radars, nofly


def probe_points(rng, radars, nofly, n_random=60):
    """Points inside and outside every threat, on both sides of each radius (kept 1e-3 away
    from the boundary so float32 and float64 classify alike) and above/below each top."""
    pts = [rng.uniform([-20, -20, -10], [220, 220, 100], size=(n_random, 3))]
    for c, r, _ in radars:
        dirs = rng.normal(size=(12, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        frac = np.array([0.05, 0.2, 0.5, 0.9, 0.99, 0.998, 1.002, 1.01, 1.1, 1.5, 0.7, 0.3])
        pts.append(np.asarray(c) + dirs * (frac * r)[:, None])
    for c, r, h in nofly:
        ang = rng.uniform(0, 2 * np.pi, size=12)
        frac = np.array([0.0, 0.1, 0.5, 0.9, 0.998, 1.002, 1.1, 0.3, 0.6, 0.95, 1.3, 0.8])
        z = np.array(
            [0.0, 5.0, h - 1.0, h * 0.5, h * 0.99, h * 0.2, 1.0, h + 1.0, h + 5.0, -5, h * 1.01, 2]
        )
        xy = np.asarray(c) + (frac * r)[:, None] * np.stack([np.cos(ang), np.sin(ang)], axis=1)
        pts.append(np.concatenate([xy, z[:, None]], axis=1))
    return f32(np.concatenate(pts))


THREAT_SETS = [(0, 0), (1, 0), (0, 1), (3, 2), (5, 4)]


@jax.jit
def _costs(threats, points):
    return threats.costs(points)


@jax.jit
def _grads(threats, points):
    return jax.vmap(jax.grad(threats.cost))(points)


@jax.jit
def _inside(threats, points):
    return jax.vmap(threats.inside_radar)(points), jax.vmap(threats.inside_nofly)(points)


@pytest.mark.parametrize("n_radar,n_nofly", THREAT_SETS)
@pytest.mark.parametrize("seed", [0, 1])
def test_cost_matches_reference(n_radar, n_nofly, seed):
    rng = np.random.default_rng(1000 * seed + 10 * n_radar + n_nofly)
    radars, nofly = random_threats(rng, n_radar, n_nofly)
    th = Threats.create(radars, nofly)
    pts = probe_points(rng, radars, nofly)
    got = np.asarray(_costs(th, jnp.asarray(pts, dtype=jnp.float32)))
    ref = np.array([ref_cost(p, radars, nofly) for p in pts])
    assert got.shape == (len(pts),)
    assert np.all(np.isfinite(got))
    # float32 arithmetic against float64: relative accuracy, plus a floor for near-zero sums.
    np.testing.assert_allclose(got, ref, rtol=2e-5, atol=1e-6)
    if n_radar + n_nofly:
        # The probes do hit threats (the test is not comparing zeros with zeros).
        assert np.count_nonzero(ref) >= 5 and np.count_nonzero(ref == 0) >= 5


@pytest.mark.parametrize("n_radar,n_nofly", THREAT_SETS)
def test_inside_matches_reference(n_radar, n_nofly):
    rng = np.random.default_rng(7 + n_radar + 10 * n_nofly)
    radars, nofly = random_threats(rng, n_radar, n_nofly)
    th = Threats.create(radars, nofly)
    pts = probe_points(rng, radars, nofly)
    in_r, in_z = _inside(th, jnp.asarray(pts, dtype=jnp.float32))
    assert in_r.shape == (len(pts), n_radar) and in_r.dtype == jnp.bool_
    assert in_z.shape == (len(pts), n_nofly) and in_z.dtype == jnp.bool_
    ref_r = np.array([[np.linalg.norm(p - np.asarray(c)) < r for c, r, _ in radars] for p in pts])
    ref_z = np.array(
        [[np.hypot(*(p[:2] - np.asarray(c))) < r and p[2] <= h for c, r, h in nofly] for p in pts]
    )
    np.testing.assert_array_equal(np.asarray(in_r), ref_r.reshape(len(pts), n_radar))
    np.testing.assert_array_equal(np.asarray(in_z), ref_z.reshape(len(pts), n_nofly))


def test_single_threat_functions_vs_paper_formula():
    # Away from the pole the guard changes Eq. (8) by a relative (1 + eps^2/d^2)^-2 only.
    rng = np.random.default_rng(3)
    c, r, k = np.array([10.0, -4.0, 2.0]), 30.0, 12.0
    for frac in [0.1, 0.3, 0.6, 0.95, 0.999]:
        v = rng.normal(size=3)
        p = c + frac * r * v / np.linalg.norm(v)
        got = float(radar_threat(jnp.asarray(p), jnp.asarray(c), r, k))
        paper = ref_radar(p, c, r, k, guard=False)
        d = np.linalg.norm(p - c)
        assert abs(got / paper - 1) <= 2 * (EPS * r / d) ** 2 + 2e-6
    assert RADAR_EPS_FRACTION == EPS
    # Eq. (10) at the axis is 1 and just inside the rim tends to 1/2.
    assert float(nofly_threat(jnp.array([3.0, 4.0, 1.0]), jnp.array([3.0, 4.0]), 5.0, 10.0)) == 1.0
    rim = float(nofly_threat(jnp.array([3.0 + 4.999, 4.0, 1.0]), jnp.array([3.0, 4.0]), 5.0, 10.0))
    assert abs(rim - 5.0**4 / (5.0**4 + 4.999**4)) < 1e-6


def test_boundaries_and_pole():
    th = Threats.create([((0.0, 0.0, 0.0), 2.0, 3.0)], [((10.0, 0.0), 4.0, 20.0)])
    cost = jax.jit(lambda p: th.cost(p))
    # On the radius: Eq. (8) says d >= R is safe.
    assert float(cost(jnp.array([2.0, 0.0, 0.0]))) == 0.0
    assert float(cost(jnp.array([0.0, -2.0, 0.0]))) == 0.0
    # At the centre: the guarded peak (k / eps)^4, finite.
    peak = float(cost(jnp.zeros(3)))
    np.testing.assert_allclose(peak, (3.0 / (EPS * 2.0)) ** 4, rtol=1e-6)
    # On the cylinder's wall (d = R): outside; on the top face (z = height): inside.
    assert float(cost(jnp.array([14.0, 0.0, 5.0]))) == 0.0
    assert float(cost(jnp.array([10.0, 0.0, 20.0]))) == 1.0
    assert float(cost(jnp.array([10.0, 0.0, 20.001]))) == 0.0
    # No bottom face: the zone reaches down to the terrain, whatever its altitude.
    assert float(cost(jnp.array([10.0, 0.0, -50.0]))) == 1.0
    # Radar volume is the whole ball (no hemisphere cut below the centre).
    np.testing.assert_allclose(
        float(cost(jnp.array([0.0, 0.0, -1.0]))),
        ref_radar((0, 0, -1), (0, 0, 0), 2.0, 3.0),
        rtol=1e-6,
    )


def test_gradients_finite_at_special_points():
    th = Threats.create(
        [((0.0, 0.0, 0.0), 2.0, 3.0), ((50.0, 50.0, 5.0), 20.0, 20e3)],
        [((10.0, 0.0), 4.0, 20.0), ((-30.0, 8.0), 0.5, 1.0)],
    )
    special = np.array(
        [
            [0.0, 0.0, 0.0],  # radar centre
            [50.0, 50.0, 5.0],  # centre of the radar with the largest allowed k/R
            [50.0, 50.0, 5.0 + 20.0 * EPS],  # where the guarded gradient peaks
            [2.0, 0.0, 0.0],  # exactly on the radius
            [0.0, 0.0, -2.0],
            [10.0, 0.0, 5.0],  # on the axis
            [10.0, 0.0, 20.0],  # axis at the top face
            [12.0, 0.0, 20.0],  # top face
            [14.0, 0.0, 20.0],  # rim of the top face
            [14.0, 0.0, 3.0],  # on the wall
            [-30.0, 8.0, 1.0],
            [1e6, -1e6, 1e5],  # far away
        ]
    )
    g = np.asarray(_grads(th, jnp.asarray(special, dtype=jnp.float32)))
    assert np.all(np.isfinite(g)), g
    c = np.asarray(_costs(th, jnp.asarray(special, dtype=jnp.float32)))
    assert np.all(np.isfinite(c))
    # At the centres and on the axis the gradient vanishes by symmetry.
    np.testing.assert_array_equal(g[[0, 1]], 0.0)
    np.testing.assert_array_equal(g[[5, 6], :2], 0.0)
    # On and outside the boundary it is 0 (the threat is 0 there).
    np.testing.assert_array_equal(g[[3, 4, 9, 11]], 0.0)
    # Zero threats: zero cost, zero gradient.
    empty = Threats.create()
    assert empty.radar_center.shape == (0, 3) and empty.nofly_center.shape == (0, 2)
    assert float(empty.cost(jnp.ones(3))) == 0.0
    np.testing.assert_array_equal(np.asarray(_grads(empty, jnp.asarray(special[:3]))), 0.0)
    np.testing.assert_array_equal(np.asarray(_costs(empty, jnp.ones((2, 3)))), 0.0)


@pytest.mark.parametrize("n_radar,n_nofly", [(3, 2), (5, 4)])
def test_gradients_match_analytic_float64(n_radar, n_nofly):
    rng = np.random.default_rng(42 + n_radar)
    radars, nofly = random_threats(rng, n_radar, n_nofly)
    pts = probe_points(rng, radars, nofly, n_random=20)
    ref = np.array([ref_grad(p, radars, nofly) for p in pts])
    with jax.enable_x64(True):
        th = Threats.create(radars, nofly)
        assert th.radar_k.dtype == jnp.float64
        # Fresh jits: the module-level ones were traced for float32.
        g = np.asarray(jax.jit(lambda t, p: jax.vmap(jax.grad(t.cost))(p))(th, jnp.asarray(pts)))
        c = np.asarray(jax.jit(lambda t, p: t.costs(p))(th, jnp.asarray(pts)))
    np.testing.assert_allclose(g, ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(c, [ref_cost(p, radars, nofly) for p in pts], rtol=1e-12)
    assert np.count_nonzero(np.abs(ref).sum(axis=1)) > 10


def test_costs_batched_equals_loop_and_vmap_over_threats():
    rng = np.random.default_rng(5)
    radars, nofly = random_threats(rng, 2, 2)
    th = Threats.create(radars, nofly)
    pts = jnp.asarray(probe_points(rng, radars, nofly, n_random=6)[:24].reshape(2, 3, 4, 3))
    batched = np.asarray(th.costs(pts))
    assert batched.shape == (2, 3, 4)
    one = jax.jit(lambda t, p: t.cost(p))
    loop = np.array([float(one(th, p)) for p in np.asarray(pts).reshape(-1, 3)]).reshape(2, 3, 4)
    # Same arithmetic; XLA may fuse the batch differently, so allow an ulp.
    np.testing.assert_allclose(batched, loop, rtol=1e-6, atol=0)
    # Threats is a pytree of arrays: vmap over a stack of threat sets (e.g. scenario sweeps).
    other = Threats.create(*random_threats(rng, 2, 2))
    stacked = jax.tree.map(lambda a, b: jnp.stack([a, b]), th, other)
    p0 = pts[0, 0, 0]
    both = np.asarray(jax.vmap(lambda t: t.cost(p0))(stacked))
    np.testing.assert_allclose(both, [float(one(th, p0)), float(one(other, p0))], rtol=1e-6)


BAD = [
    ({"radars": [((0, 0), 1.0, 1.0)]}, r"radars\[0\]\.center"),
    ({"radars": [((0, 0, np.nan), 1.0, 1.0)]}, r"radars\[0\]\.center"),
    ({"radars": [((0, 0, 0), 1.0, 1.0), ((0, 0, 0), 0.0, 1.0)]}, r"radars\[1\]\.radius"),
    ({"radars": [((0, 0, 0), np.inf, 1.0)]}, r"radars\[0\]\.radius"),
    ({"radars": [((0, 0, 0), 1.0, -1.0)]}, r"radars\[0\]\.k"),
    ({"radars": [((0, 0, 0), 1.0, 2e3)]}, r"radars\[0\]\.k"),
    ({"radars": [((0, 0, 0), 1.0)]}, r"radars\[0\]"),
    ({"radars": [((0, 0, 0), "a", 1.0)]}, r"radars\[0\]\.radius"),
    ({"nofly": [((0, 0, 0), 1.0, 1.0)]}, r"nofly\[0\]\.center"),
    ({"nofly": [((0, 0), -1.0, 1.0)]}, r"nofly\[0\]\.radius"),
    ({"nofly": [((0, 0), 1.0, np.nan)]}, r"nofly\[0\]\.height"),
    ({"nofly": [((0, 0), 1.0, [1.0, 2.0])]}, r"nofly\[0\]\.height"),
    ({"nofly": [((0, 0), True, 1.0)]}, r"nofly\[0\]\.radius"),
    ({"nofly": [5]}, r"nofly\[0\]"),
]


@pytest.mark.parametrize("kwargs,match", BAD)
def test_create_rejects_bad_values(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Threats.create(**kwargs)


def test_create_shapes():
    th = Threats.create([((1, 2, 3), 4, 5)], [((6, 7), 8, 9), ((1, 1), 1, 1)])
    assert th.radar_center.shape == (1, 3) and th.radar_radius.shape == (1,)
    assert th.nofly_center.shape == (2, 2) and th.nofly_height.shape == (2,)
    assert th.radar_center.dtype == jnp.float32
    assert (th.n_radars, th.n_nofly) == (1, 2)
    np.testing.assert_array_equal(np.asarray(th.nofly_center), [[6, 7], [1, 1]])
    for a, b in itertools.product([0, 1], repeat=2):
        assert (
            Threats.create([((0, 0, 0), 1, 1)] * a, [((0, 0), 1, 1)] * b).cost(jnp.zeros(3)).shape
            == ()
        )
