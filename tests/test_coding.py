"""Code correction (Rules 1-2, Fig. 8) against a pure-Python reading of the same rule."""

import math

import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings

from fdsjax._coding import codes_from_permutation, correct_permutation

# Hypothesis draws a few dozen (n, n_values) shapes; each compiles once.
_correct = jax.jit(correct_permutation, static_argnums=1)


def reference(codes, n_values=None):
    """Pure-Python Rule 1: walk the positions, keep first-come values, give the rest the free
    values in ascending order. Codes are read as float32 (the device dtype), NaN is invalid."""
    n = len(codes)
    m = n if n_values is None else n_values
    out, taken = [None] * n, set()
    for i, c in enumerate(codes):
        c = float(np.float32(c))
        if math.isnan(c):
            continue
        v = round(min(max(c, 0.0), m - 1.0))  # Python's round is half to even, like jnp.round
        if v not in taken:
            taken.add(v)
            out[i] = v
    free = iter(sorted(set(range(m)) - taken))
    return [next(free) if v is None else v for v in out]


codes_lists = st.integers(1, 8).flatmap(
    lambda n: st.lists(
        st.one_of(
            st.floats(-3, n + 3, width=32),  # mostly in or near the range
            st.sampled_from([math.nan, math.inf, -math.inf, 1e30, -1e30, 0.5, 1.5, 2.5]),
            st.integers(-2, n + 2).map(float),
        ),
        min_size=n,
        max_size=n,
    )
)


@settings(max_examples=100, deadline=None)
@given(codes_lists, st.sampled_from([0, 3]))
def test_matches_reference_and_is_valid(codes, extra):
    n = len(codes)
    m = n + extra
    got = np.asarray(_correct(jnp.asarray(codes, jnp.float32), m))
    assert got.dtype == np.int32
    assert got.tolist() == reference(codes, m)
    # Rule 1: distinct values, all admissible.
    assert len(set(got.tolist())) == n
    assert np.all((got >= 0) & (got < m))
    if extra == 0:
        assert sorted(got.tolist()) == list(range(n))


@settings(max_examples=50, deadline=None)
@given(st.integers(1, 8).flatmap(lambda n: st.permutations(list(range(n)))))
def test_valid_permutations_are_fixed_points(perm):
    perm = np.asarray(perm)
    # Rule 2: the written-back genes decode to the same permutation ...
    np.testing.assert_array_equal(_correct(codes_from_permutation(perm), None), perm)
    # ... and so do small perturbations that round to it.
    jitter = np.random.default_rng(perm.size).uniform(-0.45, 0.45, perm.size)
    np.testing.assert_array_equal(_correct(jnp.asarray(perm + jitter, jnp.float32), None), perm)


def test_figure8_style_example():
    codes = jnp.array([3.2, 0.4, 9.0, 5.0, 5.4, 1.0, 6.6, 2.0])
    np.testing.assert_array_equal(correct_permutation(codes), [3, 0, 7, 5, 4, 1, 6, 2])


def test_more_values_than_positions():
    # 3 UAVs, 6 mission points: duplicates and NaN get the smallest free values.
    got = correct_permutation(jnp.array([4.0, 4.0, jnp.nan]), n_values=6)
    np.testing.assert_array_equal(got, [4, 0, 1])


def test_integer_codes_and_vmap():
    pop = jnp.array([[2, 2, 0], [5, -1, 1], [0, 1, 2]])
    got = jax.vmap(correct_permutation)(pop)
    expected = [reference([float(c) for c in row]) for row in np.asarray(pop)]
    np.testing.assert_array_equal(got, expected)


def test_codes_from_permutation_dtype():
    genes = codes_from_permutation(jnp.array([2, 0, 1]))
    assert genes.dtype == jnp.float32
    np.testing.assert_array_equal(genes, [2.0, 0.0, 1.0])


@pytest.mark.parametrize(
    "codes, n_values, match",
    [
        (jnp.zeros((2, 2)), None, "codes must have shape"),
        (jnp.zeros(3), 2, "n_values must be >= len"),
        (jnp.zeros(3), 3.0, "n_values must be an int"),
    ],
)
def test_bad_input(codes, n_values, match):
    with pytest.raises(ValueError, match=match):
        correct_permutation(codes, n_values)


def test_jit_matches_eager():
    codes = jnp.array([1.6, jnp.nan, 2.2, 9.0, 1.9])
    np.testing.assert_array_equal(
        jax.jit(correct_permutation, static_argnums=1)(codes, 7), reference(codes.tolist(), 7)
    )


@pytest.mark.parametrize("n, n_values", [(8, 8), (5, 9), (16, 16)])
def test_batched_random_codes_match_reference(n, n_values):
    # Volume on top of hypothesis: many random codes per shape, one compiled vmap.
    rng = np.random.default_rng(n * 100 + n_values)
    codes = rng.uniform(-2, n_values + 2, (500, n)).astype(np.float32)
    codes[rng.random(codes.shape) < 0.05] = np.nan
    got = np.asarray(jax.jit(jax.vmap(lambda c: correct_permutation(c, n_values)))(codes))
    for row_codes, row in zip(codes, got):
        assert row.tolist() == reference(row_codes.tolist(), n_values)


def reference_prefer(codes, prefer, n_values=None):
    """Pure-Python Rule 1 with preferred positions: they pick first (left to right), then
    the others (left to right); the rest take the free values in ascending order."""
    n = len(codes)
    m = n if n_values is None else n_values
    out, taken = [None] * n, set()
    for i in [i for i in range(n) if prefer[i]] + [i for i in range(n) if not prefer[i]]:
        c = float(np.float32(codes[i]))
        if math.isnan(c):
            continue
        v = round(min(max(c, 0.0), m - 1.0))
        if v not in taken:
            taken.add(v)
            out[i] = v
    free = iter(sorted(set(range(m)) - taken))
    return [next(free) if v is None else v for v in out]


def test_prefer_mutated_gene_keeps_its_value():
    # Parent (2, 0, 1, 3); the mutation changed gene 3 to 0.4 (rounds to 0): under Figure 8's
    # reading gene 3 keeps 0 and gene 1, which held 0, gives it up for the free value 3.
    codes = jnp.array([2.0, 0.0, 1.0, 0.4])
    assert correct_permutation(codes).tolist() == [2, 0, 1, 3]  # leftmost wins: change undone
    prefer = codes != jnp.round(codes)
    assert correct_permutation(codes, prefer=prefer).tolist() == [2, 3, 1, 0]


@settings(max_examples=60, deadline=None)
@given(codes_lists, st.data())
def test_prefer_matches_reference(codes, data):
    n = len(codes)
    prefer = data.draw(st.lists(st.booleans(), min_size=n, max_size=n))
    got = correct_permutation(jnp.asarray(codes, jnp.float32), prefer=jnp.asarray(prefer))
    assert got.tolist() == reference_prefer(codes, prefer)
    with pytest.raises(ValueError, match="prefer must have shape"):
        correct_permutation(jnp.asarray(codes, jnp.float32), prefer=jnp.ones(n + 1, bool))
