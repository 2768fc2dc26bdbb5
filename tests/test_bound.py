"""The search's view between samples: terrain range tables, exact polyline clearance, and
the per-segment bounds of the path cost, against float64 numpy brute force."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from fdsjax._bound import TerrainBound, polyline_clearance
from fdsjax._domain import make_domain
from fdsjax._path_cost import search_geometry, segment_terms
from fdsjax._routecheck import route_clearances
from fdsjax._spline import bspline_matrix
from fdsjax._terrain import Terrain
from fdsjax._threats import Threats
from fdsjax._verify import TerrainGrid


def rough(seed=0, n=(57, 83), d=(0.25, 0.35)):
    """A synthetic rough DEM: cells much finer than the search's sample spacing."""
    rng = np.random.default_rng(seed)
    z = 0.3 * rng.standard_normal(n).cumsum(0) / np.sqrt(n[0]) + 0.2 * rng.standard_normal(n)
    return Terrain.from_array(z.astype(np.float32), x0=-1.0, y0=2.0, dx=d[0], dy=d[1])


def _grid(t):
    return TerrainGrid(z=np.asarray(t.z, np.float64), x0=float(t.x0), y0=float(t.y0),
                       dx=float(t.dx), dy=float(t.dy))


def _brute_box(g, xlo, xhi, ylo, yhi, n=41):
    """Dense float64 bilinear heights over the box (the verifier's own interpolation)."""
    X, Y = np.meshgrid(np.linspace(xlo, xhi, n), np.linspace(ylo, yhi, n))
    h = g.height(X.ravel(), Y.ravel())
    return h.min(), h.max()


def test_range_table_bounds_hold_and_are_tight_on_node_blocks():
    t = rough()
    g = _grid(t)
    z = np.asarray(t.z, np.float64)
    rng = np.random.default_rng(1)
    # Every level over the nodes; over 2 x 2 and 4 x 4 node blocks (the pooled tables of a
    # grid too fine for every level; before, 2 levels and 1, and wider boxes read the whole
    # grid's extremes); 3 levels over 16 x 16 blocks.
    for max_el, pool in ((1 << 23, 1), (2 * z.size, 2), (z.size, 4), (100, 16)):
        b = TerrainBound.from_terrain(t, max_elements=max_el)
        assert b.pool == pool
        c = rng.uniform([-3, 0], [22, 33], size=(300, 2))
        w = rng.exponential(1.0, size=(300, 2)) * rng.integers(0, 2, size=(300, 1))
        lo, hi = jax.jit(lambda b, *a: (b.min_over(*a), b.max_over(*a)))(
            b, c[:, 0] - w[:, 0], c[:, 0] + w[:, 0], c[:, 1] - w[:, 1], c[:, 1] + w[:, 1])
        lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
        for k in range(len(c)):
            bl, bh = _brute_box(g, c[k, 0] - w[k, 0], c[k, 0] + w[k, 0], c[k, 1] - w[k, 1], c[k, 1] + w[k, 1])
            assert bh <= hi[k] + 1e-5 and bl >= lo[k] - 1e-5, (k, bl, bh, lo[k], hi[k])
        # Not the grid's extremes: boxes up to 6 x 4 cells (a few dozen nodes) read blocks
        # of a few pooled cells, below the grid's maximum for most of them.
        wide = (w > 0).all(axis=1)
        below = hi[wide] < float(np.asarray(b.zmax)) - 1e-6
        assert below.mean() > (0.9 if pool <= 4 else 0.3), (pool, below.mean())
    # A box exactly one grid cell wide reads that cell's 4 corners: the bound is attained.
    b = TerrainBound.from_terrain(t)
    x0, y0 = float(t.x0) + 10 * 0.25, float(t.y0) + 20 * 0.35
    h = float(b.max_over(jnp.float32(x0), jnp.float32(x0 + 0.25), jnp.float32(y0), jnp.float32(y0 + 0.35)))
    assert h == np.float32(z[20:22, 10:12].max())


def test_range_tables_are_each_block_extreme_and_the_same_built_under_jit():
    # Every entry against a float64 brute force over its (edge-clipped) node block; the
    # traced build (JAX, under a caller's jit) equals the concrete one (numpy) bit for bit.
    t = rough(4, n=(13, 22))
    z = np.asarray(t.z, np.float64)
    # Where every level does not fit over the nodes (3 x z.size entries: 5 levels of 286
    # nodes need 1430), the table is over 2 x 2 node blocks (7 x 11 cells, 4 levels).
    for max_el, pool, levels in ((1 << 23, 1, 5), (3 * z.size, 2, 4)):
        b = TerrainBound.from_terrain(t, max_elements=max_el)
        hi, lo = np.asarray(b.hi), np.asarray(b.lo)
        assert (b.pool, hi.shape) == (pool, (levels, -(-13 // pool), -(-22 // pool)))
        for lvl in range(hi.shape[0]):
            n = pool << lvl
            for i in range(hi.shape[1]):
                for j in range(hi.shape[2]):
                    blk = z[pool * i:pool * i + n, pool * j:pool * j + n]
                    assert hi[lvl, i, j] == np.float32(blk.max()) and lo[lvl, i, j] == np.float32(blk.min())
        traced = eqx.filter_jit(lambda tt, m=max_el: TerrainBound.from_terrain(tt, max_elements=m))(t)
        for f in ("hi", "lo", "zmax", "zmin"):
            x, y = np.asarray(getattr(traced, f)), np.asarray(getattr(b, f))
            assert x.dtype == y.dtype == np.float32 and np.array_equal(x, y), f


def test_polyline_clearance_is_the_exact_route_check_or_a_lower_bound():
    t = rough(2)
    b = TerrainBound.from_terrain(t)
    rng = np.random.default_rng(3)
    f = jax.jit(lambda p: polyline_clearance(p, t, b))
    exact_cases = 0
    for step in (0.4, 0.4, 0.4, 3.0):  # short segments: exact; long ones (> 8 lines): bound
        pts = (np.cumsum(rng.normal(size=(40, 3)) * [step, step, 0.3], 0) + [10, 15, 1.0]).astype(np.float32)
        mine = np.asarray(f(jnp.asarray(pts)), np.float64)
        ref = route_clearances(pts[None], t)[0]
        assert mine.min() <= ref + 1e-4
        if step < 1:
            np.testing.assert_allclose(mine.min(), ref, atol=2e-5)
            exact_cases += 1
    assert exact_cases == 3


def _curve_case(seed, t, samples):
    rng = np.random.default_rng(seed)
    k = 4
    ctrl = np.zeros((k + 3, 3))
    ctrl[:, 0] = np.linspace(1, 19, k + 3) + rng.normal(0, 0.8, k + 3)
    ctrl[:, 1] = 18 + rng.normal(0, 4, k + 3)
    ctrl[:, 2] = 1.0 + rng.normal(0, 0.4, k + 3)
    return jnp.asarray(ctrl, jnp.float32)


def test_segment_bounds_cover_the_whole_curve_not_only_the_samples():
    """Zero search penalty ⇒ the flown curve (dense float64) clears the terrain and the threats."""
    t = rough(4)
    s = 24  # samples ~0.8 km apart over 0.25-0.35 km cells: the samples alone miss terrain
    basis = jnp.asarray(bspline_matrix(7, s), jnp.float32)
    geom = search_geometry(t, 7, s, 200)
    thr = Threats.create(radars=[((9.0, 17.0, 0.5), 2.0, 2.0)], nofly=[((14.0, 20.0), 1.5, 2.0)])
    dense = bspline_matrix(7, 4001)
    missed = 0
    @jax.jit
    def terms(ctrl):
        dom = make_domain(ctrl[0], ctrl[-1], pa=jnp.ones(3), aux_offset=jnp.zeros(3), ceiling=1.6,
                          min_clearance=0.05, n_key=4)
        x, y, z = ctrl.T @ basis.T
        err = geom.margin * jnp.max(jnp.abs(geom.curvature @ ctrl), axis=0)
        out = segment_terms(x, y, z, err, dom, t, geom.bound, thr, False)
        return out, z - t.height(jnp.stack([x, y], -1))

    end_missed = 0
    for seed in range(60):
        ctrl = _curve_case(seed, t, s)
        (deficit, over, _, radar, nofly, clear_lb), samp = terms(ctrl)
        curve = dense @ np.asarray(ctrl, np.float64)
        # the part of the curve the whole-segment bound covers: between samples 2 and S-3
        mid = curve[int(4000 * 2 / (s - 1)) + 1: int(4000 * (s - 3) / (s - 1))]
        ref = route_clearances(mid[None], t)[0]
        assert float(clear_lb) <= ref + 1e-4, (seed, float(clear_lb), ref)
        mid_def = np.asarray(deficit)[2:-2]
        if np.all(mid_def <= 0):
            assert ref >= 0.05 - 1e-4
        # sampled clearance alone would have passed some of these curves that the bound fails
        samp = np.asarray(samp)
        missed += bool(samp[2:-2].min() >= 0.05 and ref < 0.05)
        # The end segments (2 at each end), but for the quarter segment at U and at T: covered
        # by their (sub-chords') boxes against min(min_clearance, the endpoint's clearance).
        q = int(4000 / (4 * (s - 1))) + 1
        for part, c_end, d_end, smp in (
                (curve[q: int(4000 * 2 / (s - 1))], samp[0], np.asarray(deficit)[:2], samp[1:3]),
                (curve[int(4000 * (s - 3) / (s - 1)) + 1: 4000 - q], samp[-1],
                 np.asarray(deficit)[-2:], samp[-3:-1])):
            req = min(0.05, float(c_end))
            ref_end = route_clearances(part[None], t)[0]
            if np.all(d_end <= 0):
                assert ref_end >= req - 1e-4, (seed, ref_end, req)
            end_missed += bool(smp.min() >= req and ref_end < req - 1e-3)
        if not np.any(np.asarray(over) > 0):
            assert curve[:, 2].max() <= 1.6 + 1e-4
        if not np.any(np.asarray(radar) > 0):
            assert np.linalg.norm(curve - [9.0, 17.0, 0.5], axis=1).min() >= 2.0 - 1e-4
        if not np.any(np.asarray(nofly) > 0):
            below = curve[:, 2] <= 2.0
            d = np.linalg.norm(curve[below, :2] - [14.0, 20.0], axis=1)
            assert d.size == 0 or d.min() >= 1.5 - 1e-4
    assert missed > 0, "the rough DEM must hide terrain between samples (else the test proves nothing)"
    assert end_missed > 0, "no end segment whose samples pass and whose curve does not"


def _seg_dist_np(a, d, c):
    # float64 reference: distance from c to the chord a + t d, t in [0, 1] (scipy-free brute
    # minimisation would be slower; this is the textbook projection, written independently).
    dd = np.sum(d * d, axis=-1)
    t = np.where(dd > 0, np.sum((c - a) * d, axis=-1) / np.where(dd > 0, dd, 1.0), 0.0)
    t = np.clip(t, 0.0, 1.0)
    return np.linalg.norm(a + t[:, None] * d - c, axis=-1)


def test_segment_threat_and_end_terms_against_float64_reference():
    """segment_terms' radar / no-fly intrusions and end-segment deficits = a float64 numpy
    version (radar: chord-to-centre distance; no-fly: horizontal distance from the axis to the
    sub-chord below the top), on random polylines with vertical, level and zero-length chords."""
    t = rough(5)
    b = TerrainBound.from_terrain(t)
    thr = Threats.create(radars=[((9.0, 17.0, 0.5), 2.0, 2.0), ((12.0, 21.0, 0.2), 3.0, 3.0)],
                         nofly=[((14.0, 20.0), 1.5, 1.2), ((8.0, 20.0), 2.5, 0.8)])
    f = jax.jit(lambda x, y, z, err, dom: segment_terms(x, y, z, err, dom, t, b, thr, True))
    rng = np.random.default_rng(7)
    for case in range(40):
        s = 30
        p = np.cumsum(rng.normal(size=(s, 3)) * [0.8, 0.8, 0.25], 0) + [6.0, 16.0, 1.0]
        p[5, :2] = p[4, :2]          # a vertical chord
        p[9, 2] = p[8, 2]            # a level chord
        p[13] = p[12]                # a zero-length chord
        p = p.astype(np.float32)
        err = (rng.uniform(0, 0.2, 3) * (case % 2)).astype(np.float32)
        dom = make_domain(jnp.asarray(p[0]), jnp.asarray(p[-1]), pa=jnp.ones(3),
                          aux_offset=jnp.zeros(3), ceiling=5.0, min_clearance=0.3, n_key=4)
        deficit, over, agl, radar, nofly, _ = (np.asarray(v, np.float64) for v in
                                               f(*(jnp.asarray(p[:, i]) for i in range(3)),
                                                 jnp.asarray(err), dom))
        q = p.astype(np.float64)
        a, d = q[:-1], q[1:] - q[:-1]
        e3, e2 = np.linalg.norm(err), np.linalg.norm(err[:2])
        want_r = sum(np.maximum(r - (_seg_dist_np(a, d, np.asarray(c, np.float64)) - e3), 0.0)
                     for c, r in (((9.0, 17.0, 0.5), 2.0), ((12.0, 21.0, 0.2), 3.0)))
        np.testing.assert_allclose(radar, want_r, atol=2e-5)
        want_n = np.zeros(s - 1)
        for (cx, cy), r, top in (((14.0, 20.0), 1.5, 1.2), ((8.0, 20.0), 2.5, 0.8)):
            top = top + err[2]
            for k in range(s - 1):
                za, zb = q[k, 2], q[k + 1, 2]
                if za == zb:
                    lo, hi = (0.0, 1.0) if za <= top else (1.0, 0.0)
                else:
                    tz = np.clip((top - za) / (zb - za), 0.0, 1.0)
                    lo, hi = (tz, 1.0) if zb < za else (0.0, tz)
                if lo > hi or min(za, zb) > top:
                    continue
                sub_a = a[k:k + 1, :2] + lo * d[k:k + 1, :2]
                dist = _seg_dist_np(sub_a, (hi - lo) * d[k:k + 1, :2], np.array([cx, cy]))[0]
                want_n[k] += max(r - (dist - e2), 0.0)
        np.testing.assert_allclose(nofly, want_n, atol=2e-5)
        # End segments: the interior samples' clearance against min(min_clearance, endpoint's),
        # plus the deficit of the segment's box (grown by err), for the segment touching U / T
        # the mean over its 4 sub-chords' boxes but the one at the endpoint: at least that
        # from the float64 bilinear max over the box (dense brute force), at most that from
        # the grid's max.
        g = _grid(t)
        clr = q[:, 2] - g.height(q[:, 0], q[:, 1])
        req_u, req_t = min(0.3, clr[0]), min(0.3, clr[-1])
        zmax = float(np.asarray(t.z).max())
        for k, req, parts, skip in ((0, req_u, 4, 0), (1, req_u, 1, None),
                                    (s - 3, req_t, 1, None), (s - 2, req_t, 4, 3)):
            lo_def, hi_def = 0.0, 0.0
            for i in range(parts):
                if i == skip:
                    continue
                pa, pb = q[k] + i / parts * d[k], q[k] + (i + 1) / parts * d[k]
                blo, bhi = np.minimum(pa, pb) - err, np.maximum(pa, pb) + err
                _, hmax = _brute_box(g, blo[0], bhi[0], blo[1], bhi[1], n=25)
                lo_def += max(req - (blo[2] - hmax), 0.0) / parts
                hi_def += max(req - (blo[2] - zmax), 0.0) / parts
            got = deficit[k] - max(req - clr[k + 1 if k < 2 else k], 0.0)
            assert lo_def - 2e-5 <= got <= hi_def + 2e-5, (case, k, lo_def, got, hi_def)
        np.testing.assert_allclose(over, np.maximum(np.maximum(q[:-1, 2], q[1:, 2]) + err[2] - 5.0, 0),
                                   atol=2e-5)


def test_max_min_over_is_max_over_and_min_over():
    t = rough(6)
    b = TerrainBound.from_terrain(t)
    rng = np.random.default_rng(8)
    c = rng.uniform([-3, 0], [22, 33], size=(200, 2))
    w = rng.exponential(1.5, size=(200, 2))
    box = (c[:, 0] - w[:, 0], c[:, 0] + w[:, 0], c[:, 1] - w[:, 1], c[:, 1] + w[:, 1])
    hi, lo = jax.jit(lambda b, *a: b.max_min_over(*a))(b, *box)
    np.testing.assert_array_equal(hi, b.max_over(*box))
    np.testing.assert_array_equal(lo, b.min_over(*box))


def test_path_fitness_is_the_sum_of_segment_terms_with_ground_level_endpoints():
    """path_terms sums the end segments' deficits apart from the other segments and takes the
    endpoints' clearances from the pair's U and T: its fitness must equal the float64 sum of
    `segment_terms`' own per-segment values (endpoints on the ground: end deficits > 0)."""
    from fdsjax._path_cost import PathWeights, path_terms

    t = rough(4)
    s = 24
    basis = jnp.asarray(bspline_matrix(7, s), jnp.float32)
    geom = search_geometry(t, 7, s, 200)
    thr = Threats.create(radars=[((9.0, 17.0, 0.5), 2.0, 2.0)], nofly=[((14.0, 20.0), 1.5, 2.0)])
    w = PathWeights(threat=jnp.float32(0.7), terrain=jnp.float32(30.0), turn=jnp.float32(5.0),
                    max_turn_deg=jnp.float32(60.0))

    @jax.jit
    def both(ctrl):
        dom = make_domain(ctrl[0], ctrl[-1], pa=jnp.ones(3), aux_offset=jnp.zeros(3), ceiling=1.6,
                          min_clearance=0.3, n_key=4)
        dom = eqx.tree_at(lambda d: d.aux, dom, ctrl[1])
        f, traj, terms = path_terms(dom, ctrl[2:-1], basis, t, thr, w, geom)
        x, y, z = traj[:, 0], traj[:, 1], traj[:, 2]
        err = geom.margin * jnp.max(jnp.abs(geom.curvature @ ctrl), axis=0)
        return f, traj, terms, segment_terms(x, y, z, err, dom, t, geom.bound, thr, True)

    end_cases = 0
    for seed in range(12):
        ctrl = np.asarray(_curve_case(seed, t, s), np.float64)
        for i in (0, -1):  # endpoints on the terrain (below min_clearance)
            ctrl[i, 2] = float(t.height(jnp.asarray(ctrl[i, :2], jnp.float32))) + 0.01
        ctrl = jnp.asarray(ctrl, jnp.float32)
        f, traj, terms, (deficit, over, agl, radar, nofly, _) = both(ctrl)
        p = np.asarray(traj, np.float64)
        seg = np.linalg.norm(p[1:] - p[:-1], axis=1)
        ds = np.concatenate([seg[:1] * 0.5, 0.5 * (seg[1:] + seg[:-1]), seg[-1:] * 0.5])
        thr_s = np.asarray(thr.costs(traj), np.float64)
        v = sum(np.asarray(a, np.float64) for a in (deficit, over, agl, radar, nofly))
        want = (float(terms["range_cost"]) + 0.7 * np.sum(thr_s * ds) + 30.0 * np.sum(v * seg)
                + 5.0 * float(np.sum(np.asarray(terms["turn_excess"], np.float64))))
        np.testing.assert_allclose(float(f), want, rtol=2e-5, atol=1e-4)
        # (the same sums; XLA may fuse the two programs' end terms apart: an ulp or two)
        np.testing.assert_allclose(np.asarray(terms["deficit"]), np.asarray(deficit), rtol=1e-6,
                                   atol=1e-7)
        end_cases += bool(np.asarray(deficit)[[0, 1, -2, -1]].max() > 0)
    assert end_cases > 0, "no end deficit: the test would not see the end segments' sum"
