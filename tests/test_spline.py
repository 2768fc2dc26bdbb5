"""Clamped cubic B-spline basis (Section 4.3, Eq. 25-26) against scipy and Eq. (26) itself."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.interpolate import BSpline

from fdsjax._spline import bspline_eval, bspline_matrix, uniform_segment_matrix

SIZES = [(4, 2), (4, 17), (5, 9), (7, 33), (10, 50), (10, 101)]


def knots(n_control):
    # Written out from the spec, independently of the library.
    m = n_control - 3
    return np.array([0.0] * 3 + [j / m for j in range(m + 1)] + [1.0] * 3)


def scipy_basis(n_control, n_samples, derivative=0):
    t = np.linspace(0.0, 1.0, n_samples)
    out = np.empty((n_samples, n_control))
    for i in range(n_control):
        coef = np.zeros(n_control)
        coef[i] = 1.0
        # extrapolate=False still covers the closed base interval [t_3, t_C], so t = 1 is defined.
        spl = BSpline(knots(n_control), coef, 3, extrapolate=False)
        if derivative:
            spl = spl.derivative(derivative)
        out[:, i] = spl(t)
    assert np.all(np.isfinite(out))
    return out


@pytest.mark.parametrize("n_control,n_samples", SIZES)
@pytest.mark.parametrize("derivative", [0, 1, 2])
def test_matches_scipy(n_control, n_samples, derivative):
    got = bspline_matrix(n_control, n_samples, derivative=derivative)
    ref = scipy_basis(n_control, n_samples, derivative)
    assert got.shape == (n_samples, n_control)
    assert got.dtype == np.float64
    # Derivative rows scale like (C-3)^derivative; compare relative to that scale.
    scale = max(1.0, np.abs(ref).max())
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-10 * scale)


@pytest.mark.parametrize("n_control", [4, 5, 7, 10])
def test_matches_basis_element(n_control):
    # A second scipy route: each basis function from its own local knots.
    t = np.linspace(0.0, 1.0, 41)
    kn = knots(n_control)
    got = bspline_matrix(n_control, 41)
    for i in range(n_control):
        elem = BSpline.basis_element(kn[i : i + 5], extrapolate=False)
        ref = np.nan_to_num(elem(t))  # NaN outside its support
        if kn[i + 4] == 1.0:
            # basis_element treats its right end as open; the clamped curve's last sample is
            # defined by continuity from the left.
            ref[-1] = 1.0 if i == n_control - 1 else 0.0
        np.testing.assert_allclose(got[:, i], ref, rtol=0, atol=1e-12)


@pytest.mark.parametrize("n_control,n_samples", SIZES)
def test_partition_of_unity_nonnegative_exact_ends(n_control, n_samples):
    b = bspline_matrix(n_control, n_samples)
    assert np.all(b >= 0.0)
    np.testing.assert_allclose(b.sum(axis=1), 1.0, rtol=0, atol=1e-14)
    first = np.zeros(n_control)
    first[0] = 1.0
    last = np.zeros(n_control)
    last[-1] = 1.0
    assert np.array_equal(b[0], first)
    assert np.array_equal(b[-1], last)
    # Derivative rows of a partition of unity sum to 0.
    for d in (1, 2):
        db = bspline_matrix(n_control, n_samples, derivative=d)
        np.testing.assert_allclose(db.sum(axis=1), 0.0, atol=1e-10 * max(1, np.abs(db).max()))


def test_end_tangents():
    # Clamped cubic: x'(0) = 3 (P1 - P0) / (t_4 - t_1), the classic end-tangent identity.
    for c in (4, 6, 10):
        db = bspline_matrix(c, 11, derivative=1)
        h = knots(c)[4]
        expect0 = np.zeros(c)
        expect0[[0, 1]] = [-3.0 / h, 3.0 / h]
        np.testing.assert_allclose(db[0], expect0, atol=1e-12 * c)
        np.testing.assert_allclose(db[-1], -expect0[::-1], atol=1e-12 * c)


def test_uniform_segment_matrix_is_eq26():
    m = uniform_segment_matrix()
    ref = np.array([[1, 4, 1, 0], [-3, 0, 3, 0], [3, -6, 3, 0], [-1, 3, -3, 1]]) / 6.0
    np.testing.assert_array_equal(m, ref)
    # Rows of [1,u,u^2,u^3] @ M are Eq. (25)'s F_(0,3)..F_(3,3).
    u = np.linspace(0, 1, 7)
    f = np.stack(
        [
            (-(u**3) + 3 * u**2 - 3 * u + 1) / 6,
            (3 * u**3 - 6 * u**2 + 4) / 6,
            (-3 * u**3 + 3 * u**2 + 3 * u + 1) / 6,
            u**3 / 6,
        ],
        axis=1,
    )
    np.testing.assert_allclose(np.stack([u**0, u, u**2, u**3], axis=1) @ m, f, atol=1e-15)


@pytest.mark.parametrize("n_control,expected_segments", [(7, 0), (8, 1), (10, 3), (13, 6)])
def test_interior_segments_are_eq26(n_control, expected_segments):
    kn = knots(n_control)
    m = uniform_segment_matrix()
    rng = np.random.default_rng(n_control)
    cps = rng.normal(size=(n_control, 3))
    # Dense sampling so every segment holds samples.
    n_samples = 40 * (n_control - 3) + 1
    t = np.linspace(0, 1, n_samples)
    b = bspline_matrix(n_control, n_samples)
    db = bspline_matrix(n_control, n_samples, derivative=1)
    checked = 0
    for i in range(3, n_control):  # span [kn[i], kn[i+1])
        local = kn[i - 2 : i + 4]
        steps = np.diff(local)
        if not (np.all(steps > 0) and np.allclose(steps, steps[0], rtol=1e-12)):
            continue
        checked += 1
        h = kn[i + 1] - kn[i]
        sel = (t >= kn[i]) & (t <= kn[i + 1])
        u = (t[sel] - kn[i]) / h
        powers = np.stack([u**0, u, u**2, u**3], axis=1)
        np.testing.assert_allclose(b[sel] @ cps, powers @ m @ cps[i - 3 : i + 1], atol=1e-12)
        dpowers = np.stack([0 * u, u**0, 2 * u, 3 * u**2], axis=1) / h
        np.testing.assert_allclose(
            db[sel] @ cps, dpowers @ m @ cps[i - 3 : i + 1], atol=1e-10 * n_control
        )
        # Only the four control points of Eq. (26) act on the segment.
        others = np.ones(n_control, bool)
        others[i - 3 : i + 1] = False
        assert np.all(b[sel][:, others] == 0.0)
    assert checked == expected_segments


@settings(max_examples=30, deadline=None)
@given(n_control=st.integers(4, 16), n_samples=st.integers(2, 60))
def test_property_convex_hull(n_control, n_samples):
    b = bspline_matrix(n_control, n_samples)
    assert np.all(b >= 0.0)
    assert np.all(np.abs(b.sum(axis=1) - 1.0) < 1e-13)
    # Local support: at most 4 nonzero basis functions per sample.
    assert np.all((b > 0).sum(axis=1) <= 4)


def test_cached_and_read_only():
    a = bspline_matrix(6, 20)
    assert bspline_matrix(6, 20) is a
    assert bspline_matrix(np.int64(6), np.int32(20)) is a
    with pytest.raises(ValueError):
        a[0, 0] = 2.0


@pytest.mark.parametrize(
    "args,kwargs,name",
    [
        ((3, 10), {}, "n_control"),
        ((4.0, 10), {}, "n_control"),
        ((True, 10), {}, "n_control"),
        ((5, 1), {}, "n_samples"),
        ((5, 10.5), {}, "n_samples"),
        ((5, 10), {"derivative": -1}, "derivative"),
        ((5, 10), {"derivative": 4}, "derivative"),
        ((5, 10), {"derivative": 1.0}, "derivative"),
    ],
)
def test_bad_arguments(args, kwargs, name):
    with pytest.raises(ValueError, match=name):
        bspline_matrix(*args, **kwargs)


_eval_jit = jax.jit(bspline_eval, static_argnums=1, static_argnames="derivative")


def test_bspline_eval_float32_jit_vmap():
    rng = np.random.default_rng(0)
    cps = rng.uniform(-100, 100, size=(5, 7, 3)).astype(np.float32)
    ref = np.einsum("sc,bcd->bsd", scipy_basis(7, 30), cps.astype(np.float64))
    out = jax.vmap(lambda p: _eval_jit(p, 30))(jnp.asarray(cps))
    assert out.shape == (5, 30, 3) and out.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(out), ref, rtol=0, atol=1e-4)
    # Exact endpoints even in float32.
    np.testing.assert_array_equal(np.asarray(out[:, 0]), cps[:, 0])
    np.testing.assert_array_equal(np.asarray(out[:, -1]), cps[:, -1])
    dout = _eval_jit(jnp.asarray(cps[0]), 30, derivative=2)
    dref = scipy_basis(7, 30, 2) @ cps[0].astype(np.float64)
    np.testing.assert_allclose(np.asarray(dout), dref, rtol=1e-5, atol=1e-5 * np.abs(dref).max())


def test_bspline_eval_float64_and_grad():
    rng = np.random.default_rng(1)
    cps = rng.normal(size=(10, 2))
    ref = scipy_basis(10, 25) @ cps
    with jax.enable_x64(True):
        out = bspline_eval(jnp.asarray(cps, dtype=jnp.float64), 25)
        assert out.dtype == jnp.float64
        np.testing.assert_allclose(np.asarray(out), ref, rtol=0, atol=1e-12)
        # The map is linear: d(sum of sample coordinates)/d(P_c) = sum over samples of B[:, c].
        g = jax.grad(lambda p: bspline_eval(p, 25).sum())(jnp.asarray(cps))
        expect = np.repeat(scipy_basis(10, 25).sum(axis=0)[:, None], 2, axis=1)
        np.testing.assert_allclose(np.asarray(g), expect, atol=1e-12)


def test_bspline_eval_rejects_batch():
    with pytest.raises(ValueError, match="control_points"):
        bspline_eval(jnp.zeros((2, 5, 3)), 10)
