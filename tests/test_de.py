"""The DE solver family (Eq. 1-7, Algorithm 4, Table 1) against independent references."""

import itertools
import math

import equinox as eqx
import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest
from hypothesis import given, settings
from scipy import stats

from fdsjax._de import ADEA, DE, Problem, evaluate, solve
from fdsjax._de.adaptive import BETTER, INFERIOR, MODERATE, classify, draw_strategies
from fdsjax._de.base import (
    binomial_crossover,
    draw_indices,
    greedy_select,
    mutate,
    random_words,
    reflect,
    stable_ranks,
    words_to_normal,
)

D = 10
SEEDS = jr.split(jr.key(20240611), 10)


# ---------------------------------------------------------------- test functions (float32)
def sphere(x):
    return jnp.sum(x**2)


def rosenbrock(x):
    return jnp.sum(100.0 * (x[1:] - x[:-1] ** 2) ** 2 + (1.0 - x[:-1]) ** 2)


def rastrigin(x):
    return 10.0 * x.shape[0] + jnp.sum(x**2 - 10.0 * jnp.cos(2 * jnp.pi * x))


FUNCTIONS = (sphere, rosenbrock, rastrigin)
# Classic domains: Rosenbrock on De Jong's [-2.048, 2.048]^D.
BOXES = (5.12, 2.048, 5.12)


def benchmark(x, which):
    # One objective for the three functions, chosen by a traced index, so one compiled
    # solve per solver runs all of them (vmapped over functions and seeds).
    return jax.lax.switch(which, FUNCTIONS, x)


# Tests share one problem, solver configuration and generation count where they can, so the
# compiled solve is reused (filter_jit caches on the static fn, sizes and generations).
def quad(x, a):
    return jnp.sum((x - a) ** 2)


P5 = Problem(quad, -2 * jnp.ones(5), 2 * jnp.ones(5), args=jnp.full(5, 0.3))
ADEA20 = ADEA(population=20, groups=4)  # groups of 5: 2 better, 1 moderate, 2 inferior
G = 40


# ---------------------------------------------------------------- convergence
# Per (solver, function): F, CR and the generation budget G (10-D), and a tolerance on f (global
# minimum 0 for all three) that >= 9 of the 10 seeds must meet. Tolerances: sphere 1e-6;
# Rosenbrock 1e-4 (its other local minimum has f ~ 3.99); Rastrigin 1e-3 (float32 resolves it
# to ~1e-5; every other local minimum has f >= 0.99).
# ADEA runs Table 1 as is (NP = 50, 5 groups). The classic strategies use textbook settings per
# function: low CR on the separable Rastrigin, high CR on the non-separable Rosenbrock.
# DE/best/1 and DE/current-to-best/1 with F = 0.5, CR = 0.9 lose diversity and stall even on the
# sphere (at ~1e-2 / ~1e-4 in ~3 of 10 seeds; a numpy re-implementation stalls likewise), and at
# NP = 50 they fall into Rosenbrock's local minimum in 6-11% of seeds whatever F, CR in
# {0.5..0.9} x {0.1, 0.5, 0.9}; so they run with NP = 150. Measured success rates over 100 other
# seeds at these budgets: 100% everywhere except ADEA/Rosenbrock 97%, best1/Rosenbrock 98%.
TOL = (1e-6, 1e-4, 1e-3)
CASES = {
    # name: (solver, [(F, CR, G) for sphere, rosenbrock, rastrigin])
    "ADEA": (ADEA(), [(None, None, 500), (None, None, 2000), (None, None, 1000)]),
    "rand1": (DE("rand1"), [(0.5, 0.9, 500), (0.7, 0.9, 1500), (0.5, 0.1, 1000)]),
    "best1": (
        DE("best1", population=150),
        [(0.7, 0.9, 500), (0.9, 0.9, 1500), (0.9, 0.1, 1000)],
    ),
    "current_to_best1": (
        DE("current_to_best1", population=150),
        [(0.7, 0.9, 500), (0.8, 0.9, 1500), (0.5, 0.1, 1000)],
    ),
}


def _run_heavy_jit(fn):
    """``fn`` compiled at XLA level 1: for the tests whose time is running a long solve, not
    compiling it (the suite's own jits compile at 0, tests/conftest.py, where these runs took
    ~1.4x as long; level 1 costs ~1 s more compile per program). Only float rounding differs,
    and these tests check statistics over seeds, not values."""
    return jax.jit(fn, compiler_options={"xla_backend_optimization_level": 1})


@pytest.mark.parametrize("name", list(CASES))
def test_reaches_known_minimum(name):
    solver, settings_ = CASES[name]
    g_max = max(g for *_, g in settings_)
    if isinstance(solver, ADEA):
        F = jnp.broadcast_to(solver.F, (3, 3))
        CR = jnp.broadcast_to(solver.CR, (3, 3))
    else:
        F = jnp.array([f for f, _, _ in settings_])
        CR = jnp.array([c for _, c, _ in settings_])

    def run(F, CR, which, box, key):
        s = eqx.tree_at(lambda s: (s.F, s.CR), solver, (F, CR))
        p = Problem(benchmark, -box * jnp.ones(D), box * jnp.ones(D), args=which)
        return solve(s, p, key=key, generations=g_max).history

    run = _run_heavy_jit(jax.vmap(jax.vmap(run, (None, None, None, None, 0)), (0, 0, 0, 0, None)))
    history = np.asarray(run(F, CR, jnp.arange(3), jnp.array(BOXES), SEEDS))  # [3, 10, G]
    for f, ((*_, g), tol) in enumerate(zip(settings_, TOL)):
        best = history[f, :, g - 1]
        assert np.sum(best < tol) >= 9, (name, FUNCTIONS[f].__name__, g, best)


# ---------------------------------------------------------------- operators
def numpy_uniform(words):
    return (words >> 8).astype(np.float64) * 2.0**-24


@pytest.mark.parametrize("cr", [0.0, 0.3, 1.0])
def test_binomial_crossover_numpy_reading(cr):
    rng = np.random.default_rng(1)
    n, d = 40, 7
    x = rng.normal(size=(n, d)).astype(np.float32)
    v = (x + 1 + rng.random((n, d))).astype(np.float32)  # every mutant gene differs
    words = rng.integers(0, 2**32, (n, d + 1), dtype=np.uint32)
    crs = np.full(n, cr, np.float32)
    u = np.asarray(binomial_crossover(jnp.asarray(words), x, v, jnp.asarray(crs)))
    # Eq. (6): from the mutant where rand < CR or j == j_rand.
    j_rand = words[:, d] % d
    take = (numpy_uniform(words[:, :d]) < cr) | (np.arange(d)[None, :] == j_rand[:, None])
    np.testing.assert_array_equal(u, np.where(take, v, x))
    changed = (u != x).sum(axis=1)
    if cr == 0.0:
        np.testing.assert_array_equal(changed, 1)  # exactly the forced j_rand gene
        np.testing.assert_array_equal(u[np.arange(n), j_rand], v[np.arange(n), j_rand])
    if cr == 1.0:
        np.testing.assert_array_equal(changed, d)


def test_crossover_rate_frequency():
    # Frequency of mutant genes outside j_rand is CR (binomial 5-sigma band).
    n, d, cr = 2000, 9, 0.3
    words = jr.bits(jr.key(5), (n, d + 1), dtype=jnp.uint32)
    x = jnp.zeros((n, d))
    u = np.asarray(binomial_crossover(words, x, x + 1, jnp.full(n, cr)))
    j_rand = np.asarray(words[:, d]) % d
    not_forced = np.arange(d)[None, :] != j_rand[:, None]
    k, trials = u[not_forced].sum(), not_forced.sum()
    assert abs(k - cr * trials) < 5 * math.sqrt(trials * cr * (1 - cr))


def reflect_reference(x, lo, hi):
    """Periodic reflection in float64: unfold ``x`` into copies of the box of alternating
    orientation (the triangle wave through the box)."""
    if lo == hi:
        return lo
    t = (x - lo) / (hi - lo)
    k = math.floor(t)
    frac = t - k
    return lo + frac * (hi - lo) if k % 2 == 0 else hi - frac * (hi - lo)


@settings(max_examples=200, deadline=None)
@given(  # no subnormals: XLA on CPU flushes them to zero
    st.floats(-10, 10, width=32, allow_subnormal=False),
    st.floats(0, 5, width=32, allow_subnormal=False),
    st.lists(st.floats(-60, 60, width=32, allow_subnormal=False), min_size=8, max_size=8),
)
def test_reflect_in_bounds_and_matches_reference(lo, width, xs):
    hi = lo + width
    xs32 = np.asarray(xs, np.float32)
    lo32, hi32 = np.float32(lo), np.float32(hi)
    got = np.asarray(reflect(jnp.asarray(xs32), jnp.full(1, lo32), jnp.full(1, hi32)))
    assert np.all((got >= lo32) & (got <= hi32))
    inside = (xs32 >= lo32) & (xs32 <= hi32)
    np.testing.assert_array_equal(got[inside], xs32[inside])  # in-box genes untouched
    ref = [reflect_reference(float(x), float(lo32), float(hi32)) for x in xs32]
    np.testing.assert_allclose(got, ref, atol=1e-5 * (1 + abs(lo) + 60))


def test_reflect_non_finite_and_far():
    lo, hi = jnp.array([0.0, -1.0, 2.0]), jnp.array([1.0, 1.0, 2.0])
    x = jnp.array([[jnp.inf, -jnp.inf, 5.0], [jnp.nan, 1e30, -1e30], [1.25, -1.5, 2.0]])
    got = np.asarray(reflect(x, lo, hi))
    assert np.all(np.isfinite(got)) and np.all((got >= lo) & (got <= hi))
    np.testing.assert_array_equal(got[0], [1.0, -1.0, 2.0])
    np.testing.assert_array_equal(got[1, 0], 0.5)  # NaN → the box centre
    np.testing.assert_allclose(got[2], [0.75, -0.5, 2.0])


def _floats_between(a, b):
    """Every float32 in [a, b) (a, b of the same sign), ascending by magnitude."""
    ua, ub = (int(np.float32(v).view(np.uint32)) for v in (a, b))
    lo, hi = min(ua, ub), max(ua, ub)
    return np.arange(lo, hi, dtype=np.uint32).view(np.float32)


_USERS_SEARCH = {**__import__("fdsjax._xla", fromlist=["x"]).CPU_OPTIONS,
                 **__import__("fdsjax._xla", fromlist=["x"]).SEARCH_OPTIONS,
                 "xla_cpu_use_fusion_emitters": True}


@pytest.mark.parametrize("opts", [None, _USERS_SEARCH], ids=["test_flags", "users_search"])
def test_unit_box_fold_is_jnp_mod_bit_for_bit(opts):
    # reflect(unit=True) folds with a floor (`_mod2`) instead of jnp.mod's fmodf: the same
    # floats on every float32 of these ranges (the DE's mutants lie in about (-3, 4)), and
    # the value of the float64 reference (np.mod, exact there, rounded once to float32).
    # Subnormals (XLA's CPU code flushes them, differently per program) only through reflect,
    # which returns every in-box gene unchanged.
    from fdsjax._de.base import _mod2

    x = np.concatenate([_floats_between(1.875, 2.125), _floats_between(-1.875, -2.125),
                        _floats_between(-0.25, -0.28125), _floats_between(3.875, 4.125),
                        _floats_between(-2.0**-20, -1.125 * 2.0**-20),
                        _floats_between(2.0**-126, 1.125 * 2.0**-126),
                        np.float32([0.0, -0.0, -2.0, -4.0, -6.0, 2.0, 4.0, 1.0, -1.0,
                                    np.inf, -np.inf, np.nan, 1e30, -1e30, 3e38, -3e38])])
    sub = np.concatenate([_floats_between(0.0, 2.0**-146), _floats_between(-0.0, -(2.0**-146)),
                          _floats_between(0.5 * 2.0**-126, 0.5625 * 2.0**-126)])
    kw = {} if opts is None else {"compiler_options": opts}
    lo, hi = jnp.zeros(1), jnp.ones(1)
    fold = np.asarray(jax.jit(_mod2, **kw)(x))
    ref_mod = np.asarray(jax.jit(lambda a: jnp.mod(a, 2.0), **kw)(x))
    finite = np.isfinite(x)
    np.testing.assert_array_equal(fold[finite].view(np.uint32), ref_mod[finite].view(np.uint32))
    assert np.isnan(fold[~finite]).all() and np.isnan(ref_mod[~finite]).all()
    ref64 = np.mod(x[finite].astype(np.float64), 2.0).astype(np.float32)
    np.testing.assert_array_equal(fold[finite], ref64)  # by value: +-0 alike
    x = np.concatenate([x, sub])
    got = np.asarray(jax.jit(lambda a: reflect(a[:, None], lo, hi, unit=True), **kw)(x))
    want = np.asarray(jax.jit(lambda a: reflect(a[:, None], lo, hi), **kw)(x))
    np.testing.assert_array_equal(got.view(np.uint32), want.view(np.uint32))


def test_unit_box_must_be_the_unit_box():
    with pytest.raises(ValueError, match="unit_box"):
        Problem(sphere, jnp.zeros(3), 2 * jnp.ones(3), unit_box=True)
    Problem(sphere, jnp.zeros(3), jnp.ones(3), unit_box=True)


_draw_indices = jax.jit(draw_indices)


@settings(max_examples=50, deadline=None)
@given(st.sampled_from([4, 5, 17, 50]), st.integers(0, 2**31))
def test_draw_indices_distinct_and_not_i(n, seed):
    words = np.random.default_rng(seed).integers(0, 2**32, (n, 3), dtype=np.uint32)
    r = np.asarray(_draw_indices(jnp.asarray(words)))
    assert r.min() >= 0 and r.max() < n
    i = np.arange(n)
    assert np.all((r[:, 0] != i) & (r[:, 1] != i) & (r[:, 2] != i))
    assert np.all((r[:, 0] != r[:, 1]) & (r[:, 0] != r[:, 2]) & (r[:, 1] != r[:, 2]))


def test_draw_indices_uniform_over_triples():
    n, reps = 5, 4800  # 4 * 3 * 2 = 24 ordered triples per individual
    words = jr.bits(jr.key(9), (reps, n, 3), dtype=jnp.uint32)
    r = np.asarray(jax.vmap(draw_indices)(words))
    for i in range(n):
        triples = [t for t in itertools.permutations(range(n), 3) if i not in t]
        counts = np.array([np.all(r[:, i] == t, axis=1).sum() for t in triples])
        assert counts.sum() == reps
        assert stats.chisquare(counts).pvalue > 1e-4


def test_mutate_matches_equations():
    rng = np.random.default_rng(3)
    n, d = 6, 4
    x = rng.normal(size=(n, d)).astype(np.float32)
    best = x[2]
    r = np.array([[1, 2, 3], [0, 2, 4], [0, 1, 5], [4, 5, 0], [5, 3, 1], [3, 4, 2]])
    s = np.array([0, 1, 2, 0, 1, 2])
    F = np.array([0.5, 0.8, 1.0, 0.3, 0.9, 0.1], np.float32)
    v = np.asarray(mutate(x, best, r, s, F))
    for i in range(n):
        f, (r1, r2, r3) = F[i], r[i]
        expected = {
            0: x[r1] + f * (x[r2] - x[r3]),  # I, Eq. (3)
            1: x[i] + f * (best - x[i]) + f * (x[r2] - x[r3]),  # II, Algorithm 4
            2: best + f * (x[r2] - x[r3]),  # III, Eq. (4) / Algorithm 4
        }[s[i]]
        np.testing.assert_allclose(v[i], expected, rtol=1e-6, atol=1e-6)


def test_greedy_select_minimises():
    fx = jnp.array([1.0, 2.0, 3.0, jnp.inf])
    fu = jnp.array([0.5, 2.0, 4.0, 7.0])
    x, u = jnp.zeros((4, 2)), jnp.ones((4, 2))
    pop, fit = greedy_select(x, fx, u, fu)
    np.testing.assert_array_equal(fit, [0.5, 2.0, 3.0, 7.0])
    np.testing.assert_array_equal(pop[:, 0], [1, 1, 0, 1])  # ties go to the trial


def test_stable_ranks_matches_numpy():
    rng = np.random.default_rng(0)
    for n in (7, 128, 129, 300):  # both the pairwise and the argsort path
        x = rng.integers(0, 5, (3, n)).astype(np.float32)  # many ties
        ref = np.argsort(np.argsort(x, axis=-1, kind="stable"), axis=-1, kind="stable")
        np.testing.assert_array_equal(stable_ranks(jnp.asarray(x)), ref)


# ---------------------------------------------------------------- Algorithm 4 classes
def test_classes_are_tertiles_of_random_equal_groups():
    n, groups = 50, 5
    size = n // groups
    edge = round(size / 3)  # 3 better, 4 moderate, 3 inferior
    reps = 400
    keys = jr.split(jr.key(11), reps)
    fitness = jr.normal(jr.key(12), (reps, n))  # continuous: no ties
    solver = ADEA(population=n, groups=groups)
    group, klass, strategy = (np.asarray(a) for a in
                             jax.jit(jax.vmap(solver.strategies))(keys, fitness))
    fitness = np.asarray(fitness)
    together = np.zeros((n, n))
    for rep in range(reps):
        for g in range(groups):
            members = np.flatnonzero(group[rep] == g)
            assert members.size == size
            order = members[np.argsort(fitness[rep, members])]
            expected = np.full(size, MODERATE)
            expected[:edge], expected[size - edge :] = BETTER, INFERIOR
            np.testing.assert_array_equal(klass[rep, order], expected)
            together[np.ix_(members, members)] += 1
    # The division is uniformly random: two given individuals share a group w.p. (S-1)/(n-1).
    off = together[~np.eye(n, dtype=bool)] / reps
    assert abs(off.mean() - (size - 1) / (n - 1)) < 0.01
    p = (size - 1) / (n - 1)
    assert np.all(np.abs(off - p) < 5 * math.sqrt(p * (1 - p) / reps))
    # Strategy masks: better → III only; moderate → II or III; inferior → any, uniformly.
    assert np.all(strategy[klass == BETTER] == 2)
    mod, inf = strategy[klass == MODERATE], strategy[klass == INFERIOR]
    assert set(np.unique(mod)) == {1, 2}
    assert abs(np.mean(mod == 2) - 0.5) < 5 * math.sqrt(0.25 / mod.size)
    counts = np.bincount(inf, minlength=3)
    assert stats.chisquare(counts).pvalue > 1e-4


@pytest.mark.parametrize("size, better, inferior", [(1, 0, 0), (2, 1, 1), (4, 1, 1), (5, 2, 2)])
def test_class_sizes_small_groups(size, better, inferior):
    f = jnp.arange(size * 2, dtype=jnp.float32)[::-1]
    _, klass = classify(jnp.arange(size * 2, dtype=jnp.uint32), f, 2)
    counts = np.bincount(np.asarray(klass), minlength=3)
    np.testing.assert_array_equal(
        counts, [2 * better, 2 * (size - better - inferior), 2 * inferior]
    )


def test_draw_strategies_thresholds():
    words = jnp.array([0, 2**31 - 256, 2**31, 2**32 - 1] * 3, dtype=jnp.uint32)
    klass = jnp.array([BETTER] * 4 + [MODERATE] * 4 + [INFERIOR] * 4)
    got = np.asarray(draw_strategies(words, klass))
    np.testing.assert_array_equal(got, [2, 2, 2, 2, 1, 1, 2, 2, 0, 1, 1, 2])


def test_info_strategy_counts_respect_classes():
    counts = np.asarray(solve(ADEA20, P5, key=jr.key(0), generations=G).info.strategy_counts)
    np.testing.assert_array_equal(counts.sum(axis=1), 20)
    # 4 groups of 5: the 8 better individuals always use III, the 8 inferior ones alone may
    # use I (each with probability 1/3).
    assert np.all(counts[:, 2] >= 8) and np.all(counts[:, 0] <= 8)
    assert counts[:, 0].mean() == pytest.approx(8 / 3, abs=0.75)
    for strategy, slot in (("rand1", 0), ("current_to_best1", 1), ("best1", 2)):
        c = solve(DE(strategy, population=10), P5, key=jr.key(0), generations=G).info
        expected = np.zeros((G, 3), int)
        expected[:, slot] = 10
        np.testing.assert_array_equal(c.strategy_counts, expected)


# ---------------------------------------------------------------- solve: semantics
def _box_problem(fn, d=5):
    return Problem(fn, -2 * jnp.ones(d), 2 * jnp.ones(d), args=jnp.full(d, 0.3))


def test_selection_never_increases_fitness_and_history_monotone():
    p, solver = P5, ADEA20
    step = eqx.filter_jit(solver.step)
    state = eqx.filter_jit(solver.init)(jr.key(1), p)
    for g, key in enumerate(jr.split(jr.key(2), 30)):
        new, info = step(key, state, p)
        assert np.all(np.asarray(new.fitness) <= np.asarray(state.fitness))
        # The stored fitness is the objective of the stored individual (numpy float64).
        pop = np.asarray(new.population, np.float64)
        assert np.all((pop >= -2) & (pop <= 2))  # reflection keeps every individual in the box
        np.testing.assert_allclose(new.fitness, ((pop - 0.3) ** 2).sum(1), rtol=1e-5, atol=1e-6)
        assert new.best_f == np.min(new.fitness) == info.best_f
        assert int(new.generation) == g + 1
        state = new
    h = np.asarray(solve(solver, p, key=jr.key(3), generations=G).history)
    assert np.all(np.diff(h) <= 0)


def test_same_key_same_result_bitwise():
    a = solve(ADEA20, P5, key=jr.key(7), generations=G)
    b = solve(ADEA(population=20, groups=4), P5, key=jr.key(7), generations=G)
    c = solve(ADEA20, P5, key=jr.key(8), generations=G)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a.state.population, c.state.population)


def _cosh_objective(x, a):
    # cosh appears nowhere else in a solver's program: it marks the objective in the jaxpr.
    return jnp.sum(jnp.cosh(x - a))


def _cosh_objectives(x, a):
    f = _cosh_objective(x, a)
    return f, jnp.stack([f, jnp.sum(x)])


def _fused_solvers():
    from fdsjax._de import MOGA, MSFDE

    return {"ADEA": ADEA(population=12, groups=3), "DE": DE("best1", population=12),
            "MSFDE": MSFDE(population=12, learning_period=3), "MOGA": MOGA(population=12)}


def _cosh_problem():
    sample = lambda k, a: jr.uniform(k, (4,), minval=-1.0, maxval=1.0)
    return Problem(_cosh_objective, -2 * jnp.ones(4), 2 * jnp.ones(4), args=jnp.full(4, 0.3),
                   sample=sample, objectives=_cosh_objectives)


@pytest.mark.parametrize("name", ["ADEA", "DE", "MSFDE", "MOGA"])
def test_objective_traced_once_into_solve(name):
    """Generation 0 and every later generation share one evaluation: the objective appears
    once in `solve`'s program (it appeared twice before: init and step)."""
    solver = _fused_solvers()[name]
    assert solver.fusable
    p = _cosh_problem()
    jaxpr = str(jax.make_jaxpr(lambda k: solve(solver, p, key=k, generations=3))(jr.key(0)))
    assert jaxpr.count("cosh") == 1


# DE shares ADEA's parts; MSFDE's differ in start (its memory) and accept.
@pytest.mark.parametrize("name", ["ADEA", "MOGA", pytest.param("MSFDE", marks=pytest.mark.slow)])
def test_solve_equals_init_then_step_loop(name):
    """`solve` runs the parts of init/step in one scan with one evaluation (generation 0
    evaluates the initial population): the same result as a compiled `init` then `step` with
    keys[g] of jr.split(key, G + 1) (the program `solve` compiled before)."""
    solver = _fused_solvers()[name]
    p = _cosh_problem()
    gens = 7
    sol = solve(solver, p, key=jr.key(11), generations=gens)

    @eqx.filter_jit
    def loop(key):  # the public API: init, then step over the split run key
        keys = jr.split(key, gens + 1)
        step = lambda st, k: solver.step(k, st, p)
        return jax.lax.scan(step, solver.init(keys[0], p), keys[1:])

    state, info = loop(jr.key(11))
    # The same random streams and operations; two programs may still round an objective
    # value differently (summation order), so floats are compared to 1e-6.
    for x, y in zip(jax.tree.leaves((sol.state, sol.info)), jax.tree.leaves((state, info))):
        if jnp.issubdtype(x.dtype, jnp.floating):
            np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-7)
        else:
            np.testing.assert_array_equal(x, y)


class _OwnLoop(ADEA):
    # A user's solver that overrides step: solve must run it, not the fused parts.
    def step(self, key, state, problem):
        new, info = super().step(key, state, problem)
        return eqx.tree_at(lambda s: s.best_f, new, new.best_f - 1.0), info


def test_solve_runs_a_solver_own_step():
    solver = _OwnLoop(population=12, groups=3)
    assert not solver.fusable
    sol = solve(solver, P5, key=jr.key(2), generations=3)
    ref = solve(ADEA(population=12, groups=3), P5, key=jr.key(2), generations=3)
    np.testing.assert_allclose(sol.best_f, ref.best_f - 1.0)


def _users_jit(fn):
    """``fn`` compiled at XLA's default optimisation level (3), the level of a user's own jit;
    the suite compiles at 0 (tests/conftest.py). At level 0 a vmapped and a single run of
    the DE round apart (2e-5 relative after 20 generations of selection on P5), at 3 within
    1e-6: the equality of vmap and loop is checked where users run it. The fusion emitters
    are the users' too (the suite compiles with the classic ones, tests/conftest.py)."""
    return jax.jit(fn, compiler_options={"xla_backend_optimization_level": 3,
                                         "xla_cpu_use_fusion_emitters": True})


def test_vmap_over_F_CR_equals_loop():
    p = P5
    Fs = jnp.array([[1.0, 0.8, 0.5], [0.6, 0.6, 0.6], [0.9, 0.3, 0.7]])
    CRs = jnp.array([[0.9, 0.5, 0.1], [0.2, 0.4, 0.6], [1.0, 0.0, 0.5]])
    raw = lambda F, CR: solve(
        ADEA(population=20, groups=4, F=F, CR=CR), p, key=jr.key(4), generations=G
    )
    run = _users_jit(raw)
    batched = _users_jit(jax.vmap(raw))(Fs, CRs)
    for i in range(3):
        one = run(Fs[i], CRs[i])
        np.testing.assert_allclose(batched.history[i], one.history, rtol=1e-6)
        np.testing.assert_allclose(batched.best_x[i], one.best_x, rtol=1e-5, atol=1e-6)
    de_run = lambda F: solve(DE("rand1", population=10, F=F), p, key=jr.key(4), generations=G)
    de_batched = _users_jit(jax.vmap(de_run))(jnp.array([0.4, 0.9]))
    np.testing.assert_allclose(de_batched.history[1], _users_jit(de_run)(0.9).history, rtol=1e-6)


def test_vmap_over_seeds_and_problems_equals_loop():
    d = 3
    centres = jnp.array([[0.1, 0.2, 0.3], [-1.0, 0.5, 1.5], [1.0, 1.0, -1.0]])
    problems = Problem(
        lambda x, c: jnp.sum((x - c) ** 2),
        -2 * jnp.ones((3, d)),
        2 * jnp.ones((3, d)),
        args=centres,
    )
    keys = jr.split(jr.key(5), 3)
    run = lambda p, k: solve(DE("rand1", population=20), p, key=k, generations=300)
    batched = jax.vmap(run)(problems, keys)
    for i in range(3):
        p = Problem(problems.fn, problems.lower[i], problems.upper[i], args=centres[i])
        one = run(p, keys[i])
        np.testing.assert_allclose(batched.history[i], one.history, rtol=1e-6)
        np.testing.assert_allclose(one.best_x, centres[i], atol=1e-3)  # found each centre


def test_no_recompile_on_new_hyperparameters_or_args():
    traces = []

    def fn(x, a):
        traces.append(None)  # runs at trace time only
        return jnp.sum((x - a) ** 2)

    p = _box_problem(fn)
    solve(ADEA(population=10, groups=2), p, key=jr.key(0), generations=5)
    n = len(traces)
    assert n > 0
    solve(
        ADEA(population=10, groups=2, F=(0.3, 0.4, 0.5), CR=(0.5, 0.5, 0.5)),
        p,
        key=jr.key(1),
        generations=5,
    )
    p2 = Problem(fn, -3 * jnp.ones(5), 3 * jnp.ones(5), args=jnp.full(5, -1.0))
    solve(ADEA(population=10, groups=2), p2, key=jr.key(2), generations=5)
    assert len(traces) == n
    solve(DE(F=0.7), p, key=jr.key(0), generations=5)
    m = len(traces)
    solve(DE(F=jnp.array(0.2), CR=0.3), p2, key=jr.key(3), generations=5)
    assert len(traces) == m


def test_nan_fitness_is_inf():
    # The objective fails (NaN / -inf) on half the box; failure never wins and never leaks.
    def fn(x, a):
        return jnp.where(x[0] > 0, jnp.nan, jnp.where(x[1] > 1.5, -jnp.inf, jnp.sum(x**2)))

    p = _box_problem(fn)
    f = evaluate(p, jnp.array([[1.0, 0, 0, 0, 0], [-1.0, 1.8, 0, 0, 0], [-1.0, 0, 0, 0, 0]]))
    np.testing.assert_array_equal(f, [jnp.inf, jnp.inf, 1.0])
    sol = solve(ADEA(population=20, groups=2), p, key=jr.key(0), generations=100)
    assert np.isfinite(sol.best_f) and sol.best_x[0] <= 0
    assert sol.best_f < 1e-2
    for leaf in jax.tree.leaves(sol):
        assert not np.any(np.isnan(np.asarray(leaf, np.float64)))


def test_all_nan_objective_stays_data():
    p = _box_problem(lambda x, a: jnp.nan * jnp.sum(x))
    sol = solve(DE(population=6), p, key=jr.key(0), generations=3)
    assert np.all(np.isinf(sol.history)) and np.all(np.isfinite(sol.best_x))


def test_init_uniform_in_box_and_sample():
    lower, upper = jnp.array([-1.0, 0.0, 10.0]), jnp.array([1.0, 0.5, 30.0])
    p = Problem(lambda x, a: jnp.sum(x), lower, upper)
    pop = np.asarray(eqx.filter_jit(ADEA(population=2000, groups=1).init)(jr.key(0), p).population)
    for j in range(3):  # Eq. (2): uniform on each gene's interval
        lo, w = float(lower[j]), float(upper[j] - lower[j])
        assert stats.kstest(pop[:, j], stats.uniform(lo, w).cdf).pvalue > 1e-3
    # A custom sampler draws each individual; out-of-box samples are reflected in.
    sampler = lambda k, a: jnp.array([0.5, 0.25, 20.0]) + 0.1 * jr.normal(k, (3,))
    ps = Problem(lambda x, a: jnp.sum(x), lower, upper, sample=sampler)
    pop = np.asarray(eqx.filter_jit(DE(population=500).init)(jr.key(1), ps).population)
    assert np.all((pop >= lower) & (pop <= upper))
    np.testing.assert_allclose(pop.mean(0), [0.5, 0.25, 20.0], atol=0.02)
    assert np.all(pop[:, 1] <= 0.5) and np.any(pop[:, 1] > 0.45)  # reflected, not clipped


# ---------------------------------------------------------------- validation
@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: ADEA(population=50, groups=7), "groups"),
        (lambda: ADEA(population=3, groups=1), "population"),
        (lambda: ADEA(F=(1.0, 0.5)), "F must have shape"),
        (lambda: ADEA(CR=(0.9, 0.5, 1.5)), "CR"),
        (lambda: DE("rand2"), "strategy"),
        (lambda: DE(F=-0.1), "F"),
        (lambda: DE(population=2.5), "population"),
        (lambda: Problem(sphere, jnp.ones(3), jnp.zeros(3)), "lower must be <= upper"),
        (lambda: Problem(sphere, jnp.ones(3), jnp.ones(2)), "same shape"),
        (lambda: Problem(sphere, jnp.array([0.0, jnp.nan]), jnp.ones(2)), "finite"),
    ],
)
def test_bad_configuration(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_bad_solve_arguments():
    p = P5
    with pytest.raises(ValueError, match="generations"):
        solve(DE(), p, key=jr.key(0), generations=0)
    with pytest.raises(ValueError, match="scalar"):
        solve(DE(), _box_problem(lambda x, a: x), key=jr.key(0), generations=1)
    batched = Problem(p.fn, jnp.zeros((2, 5)), jnp.ones((2, 5)), args=p.args)
    with pytest.raises(ValueError, match="vmap"):
        solve(DE(), batched, key=jr.key(0), generations=1)


# ---------------------------------------------------------------- MSFDE and MOGA (Experiment 4)
from fdsjax._de import MOGA, MSFDE  # noqa: E402
from fdsjax._de.base import State, draw_distinct, random_words  # noqa: E402
from fdsjax._de.ga import niche_counts, pareto_ranks, sbx  # noqa: E402
from fdsjax._de.msfde import MSFDEMemory, msfde_mutants  # noqa: E402
from fdsjax._de.select import SOLVERS, make_solver  # noqa: E402


def _rosenbrock2(x):
    # Rosenbrock on the first two coordinates, a sphere on the rest (minimum 0 at (1, 1, 0, ..)).
    return rosenbrock(x[:2]) + jnp.sum(x[2:] ** 2)


PEER_FUNCTIONS = (*FUNCTIONS, _rosenbrock2)


def _bench_small(x, which):
    return jax.lax.switch(which, PEER_FUNCTIONS, x)


# 5-D, NP = 30, 300 generations, 5 seeds: >= 4 seeds meet the tolerance (functions: sphere,
# Rosenbrock, Rastrigin, Rosenbrock on 2 of the 5 coordinates). MSFDE meets the DE tolerances
# (all 5 seeds reach f < 1e-15 / 0 / 0 when measured). The GA, which has no difference-vector
# step adaptation, gets looser ones: measured 2e-5..1e-4 on the sphere; 0.02..0.05 on
# Rastrigin, inside the global basin (every other local minimum has f >= 0.99); and it is not
# held to the 5-D Rosenbrock (its narrow valley stops it at f ~ 0.2..2.8, a known weakness of
# Gaussian-mutation GAs), only to the 2-D one (measured 3e-4..1.2e-2).
PEER_CASES = {
    # 5-D Rosenbrock: 1e-3. Its narrow valley leaves 300 generations of NP = 30 at f ~ 1e-7 to
    # 5e-4 by seed, and which seeds pass 1e-4 moves with XLA's float rounding (the CPU's vector
    # width, the compile options): 3 of 5 on an AVX-512 machine (round 10: 2.0e-4, 5.5e-4,
    # 9.5e-7, 1.4e-7, 9.4e-5), 4 of 5 elsewhere. A broken DE stays at f ~ 1-10 there.
    "MSFDE": (MSFDE(population=30), (1e-6, 1e-3, 1e-3, 1e-4)),
    "MOGA": (MOGA(population=30), (1e-3, np.inf, 0.1, 2e-2)),
}


@pytest.mark.slow
@pytest.mark.parametrize("name", list(PEER_CASES))
def test_peers_reach_known_minimum(name):
    solver, tol = PEER_CASES[name]
    d = 5
    boxes = jnp.array((*BOXES, 2.048))

    def run(which, key):
        box = boxes[which]
        p = Problem(_bench_small, -box * jnp.ones(d), box * jnp.ones(d), args=which)
        return solve(solver, p, key=key, generations=300).best_f

    # On the users' options (`_users_jit`): with the suite's classic emitters at level 0 the
    # float rounding differs and MSFDE met the 5-D Rosenbrock's 1e-4 in 3 of these 5 seeds.
    best = np.asarray(_users_jit(jax.vmap(jax.vmap(run, (None, 0)), (0, None)))(
        jnp.arange(4), jr.split(jr.key(7), 5)))
    for f in range(4):
        assert np.sum(best[f] < tol[f]) >= 4, (name, f, best[f])


@pytest.mark.parametrize("n,k", [(6, 5), (9, 3), (50, 5)])
def test_draw_distinct(n, k):
    idx = np.asarray(draw_distinct(random_words(jr.key(n + k), (n, k))))
    rows = np.concatenate([np.arange(n)[:, None], idx], axis=1)
    assert idx.min() >= 0 and idx.max() < n
    assert all(len(set(r)) == k + 1 for r in rows.tolist())


def test_draw_distinct_uniform():
    # n = 6, k = 2: every ordered pair (a, b) of {0..5} \ {i}, a != b, equally likely (20 pairs).
    n, trials = 6, 20000
    draw = jax.vmap(lambda k: draw_distinct(random_words(k, (n, 2))))
    idx = np.asarray(draw(jr.split(jr.key(3), trials)))
    counts = np.zeros((n, n, n))
    for i in range(n):
        np.add.at(counts[i], (idx[:, i, 0], idx[:, i, 1]), 1)
    obs = counts[0][counts[0] > 0]
    assert obs.size == 20
    assert stats.chisquare(obs).pvalue > 1e-3


def test_msfde_mutants_match_equations():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(8, 3)).astype(np.float32)
    best = x[2]
    idx = np.asarray(draw_distinct(random_words(jr.key(1), (8, 5))))
    F = rng.uniform(0.2, 1.0, 8).astype(np.float32)
    K = rng.uniform(size=8).astype(np.float32)
    for s in range(4):
        v = np.asarray(msfde_mutants(jnp.asarray(x), jnp.asarray(best), jnp.asarray(idx),
                                     jnp.full(8, s, jnp.int32), jnp.asarray(F), jnp.asarray(K)))
        r = [x[idx[:, j]] for j in range(5)]
        f, k = F[:, None], K[:, None]
        want = [r[0] + f * (r[1] - r[2]),
                x + f * (best - x) + f * (r[0] - r[1]) + f * (r[2] - r[3]),
                r[0] + f * (r[1] - r[2]) + f * (r[3] - r[4]),
                x + k * (r[0] - x) + f * (r[1] - r[2])][s]
        np.testing.assert_allclose(v, want, rtol=1e-5, atol=1e-6)


def _msfde_state(generation, success, failure, cr_sum, cr_count):
    lp = success.shape[0]
    mem = MSFDEMemory(jnp.asarray(success, jnp.int32), jnp.asarray(failure, jnp.int32),
                      jnp.asarray(cr_sum, jnp.float32), jnp.asarray(cr_count, jnp.int32),
                      jnp.full(4, 0.25))
    z = jnp.zeros((6, 2))
    return State(z, jnp.zeros(6), z[0], jnp.zeros(()), jnp.array(generation, jnp.int32), mem), lp


def test_msfde_probabilities_learnt_from_success_rates():
    rng = np.random.default_rng(1)
    ns, nf = rng.integers(0, 10, (3, 4)), rng.integers(0, 10, (3, 4))
    ns[:, 3] = 0
    nf[:, 3] = 0  # strategy 4 never tried: S = epsilon
    sv = MSFDE(population=6, learning_period=3)
    st_, _ = _msfde_state(3, ns, nf, np.zeros((3, 4)), np.zeros((3, 4)))
    s = ns.sum(0) / np.maximum(ns.sum(0) + nf.sum(0), 1) + 0.01
    s[3] = 0.01
    np.testing.assert_allclose(np.asarray(sv.probabilities(st_)), s / s.sum(), rtol=1e-5)
    early, _ = _msfde_state(2, ns, nf, np.zeros((3, 4)), np.zeros((3, 4)))
    np.testing.assert_allclose(np.asarray(sv.probabilities(early)), 0.25)


def test_msfde_learns_cr_and_counts():
    p = P5
    sv = MSFDE(population=20, learning_period=5)
    sol = solve(sv, p, key=jr.key(2), generations=G)
    mem = sol.state.extra
    assert np.all(np.asarray(sol.info.strategy_counts).sum(axis=1) == 20)
    # CRm is the mean of the successful CRs recorded in the memory (where any were recorded).
    cnt = np.asarray(mem.cr_count).sum(0)
    want = np.asarray(mem.cr_sum).sum(0) / np.maximum(cnt, 1)
    crm = np.asarray(mem.crm)
    np.testing.assert_allclose(crm[cnt > 0], want[cnt > 0], rtol=1e-5)
    assert np.all((crm >= 0) & (crm <= 1))
    assert np.all(np.diff(np.asarray(sol.history)) <= 0)


def test_pareto_ranks_and_niches_match_enumeration():
    rng = np.random.default_rng(3)
    o = rng.integers(0, 4, (12, 2)).astype(np.float32)  # many ties and dominations
    o[5] = np.inf
    r = np.asarray(pareto_ranks(jnp.asarray(o)))
    want = [1 + sum(np.all(o[j] <= o[i]) and np.any(o[j] < o[i]) for j in range(12))
            for i in range(12)]
    np.testing.assert_array_equal(r, want)
    assert r[5] == r.max()
    fin = o[np.isfinite(o).all(1)]
    lo, hi = fin.min(0), fin.max(0)
    z = np.where(np.isfinite(o), (o - lo) / (hi - lo), 10.0)
    nc = np.asarray(niche_counts(jnp.asarray(o), jnp.asarray(r), 0.5))
    for i in range(12):
        d = np.linalg.norm(z - z[i], axis=1)
        want_i = np.sum(np.where(r == r[i], np.maximum(0, 1 - d / 0.5), 0))
        np.testing.assert_allclose(nc[i], want_i, rtol=1e-4, atol=1e-5)


def test_sbx_matches_deb_and_keeps_the_mean():
    rng = np.random.default_rng(4)
    p1, p2 = rng.normal(size=(2, 100)).astype(np.float32)
    u = rng.uniform(size=100).astype(np.float32)
    c1, c2 = (np.asarray(c) for c in sbx(jnp.asarray(p1), jnp.asarray(p2), jnp.asarray(u), 15.0))
    beta = np.where(u <= 0.5, (2 * u) ** (1 / 16), (1 / (2 * (1 - u))) ** (1 / 16))
    np.testing.assert_allclose(c1, 0.5 * ((1 + beta) * p1 + (1 - beta) * p2), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(c1 + c2, p1 + p2, rtol=1e-5, atol=1e-5)


def test_moga_two_objectives_elitism():
    # f = f1 + f2 with f1 = |x_a - 0.3|^2, f2 = |x_b + 0.2|^2: the Pareto set is a product and the
    # scalar minimum (0) lies on it; MOGA ranks on (f1, f2), reports the best scalar f.
    def fn(x, a):
        return jnp.sum((x[:2] - 0.3) ** 2) + jnp.sum((x[2:] + 0.2) ** 2)

    def objectives(x, a):
        o = jnp.stack([jnp.sum((x[:2] - 0.3) ** 2), jnp.sum((x[2:] + 0.2) ** 2)])
        return jnp.sum(o), o

    p = Problem(fn, -jnp.ones(4), jnp.ones(4), objectives=objectives)
    sol = solve(MOGA(population=30), p, key=jr.key(5), generations=200)
    assert sol.state.extra.shape == (30, 2)
    assert float(sol.best_f) < 1e-3
    np.testing.assert_allclose(float(sol.best_f), float(fn(sol.best_x, None)), rtol=1e-5)
    assert np.all(np.diff(np.asarray(sol.history)) <= 0)
    counts = np.asarray(sol.info.strategy_counts)
    assert counts.shape == (200, 2) and 0.5 < counts[:, 0].mean() / 30 < 0.9


def test_peers_vmap_over_hyperparameters_equals_loop():
    p = P5
    run = lambda m: solve(MSFDE(population=10, F_mean=m), p, key=jr.key(4), generations=10)
    batched = jax.vmap(run)(jnp.array([0.5, 0.8]))
    np.testing.assert_allclose(batched.history[1], run(0.8).history, rtol=1e-6)
    run = lambda c, m: solve(MOGA(population=10, crossover=c, mutation=m), p, key=jr.key(4),
                             generations=10)
    batched = jax.vmap(run)(jnp.array([0.7, 0.2]), jnp.array([0.3, 0.6]))
    np.testing.assert_allclose(batched.history[1], run(0.2, 0.6).history, rtol=1e-6)


@pytest.mark.parametrize(
    "make,match",
    [
        (lambda: MSFDE(population=5), "population"),
        (lambda: MSFDE(CR_init=1.5), "CR_init"),
        (lambda: MSFDE(learning_period=0), "learning_period"),
        (lambda: MOGA(population=7), "even"),
        (lambda: MOGA(elite=50), "elite"),
        (lambda: MOGA(mutation=-0.1), "mutation"),
        (lambda: make_solver("pso", population=10), "planner.algorithm"),
    ],
)
def test_peer_bad_configuration(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_make_solver_wires_table8():
    from fdsjax._scenario import ALGORITHMS

    assert tuple(SOLVERS) == ALGORITHMS
    m = make_solver("moga", population=50, F=0.3, CR=0.7)
    assert float(m.mutation) == pytest.approx(0.3) and float(m.crossover) == pytest.approx(0.7)
    s = make_solver("msfde", population=50, F=0.8, CR=0.25)
    assert float(s.F_mean) == pytest.approx(0.8) and float(s.CR_init) == pytest.approx(0.25)
    d = make_solver("de", population=50, F=0.4, CR=0.5)
    assert d.strategy == "rand1" and float(d.F) == pytest.approx(0.4)
    assert isinstance(make_solver("adea", population=50, groups=5), ADEA)


def test_words_to_normal_is_standard_normal():
    """MSFDE's and MOGA's normal draws come from their generation's words: standard normal
    (KS against scipy's), finite at the extreme words, and the inverse CDF at the midpoints
    of the 2^24 grid checked against scipy's float64 ppf."""
    w = np.asarray(random_words(jr.key(2), (20000,)))
    z = np.asarray(words_to_normal(jnp.asarray(w)))
    assert stats.kstest(z, stats.norm.cdf).pvalue > 1e-3
    edges = jnp.asarray([0, 255, 2**31, 2**32 - 1], jnp.uint32)
    ze = np.asarray(words_to_normal(edges))
    u = ((np.asarray(edges) >> 8).astype(np.float64) + 0.5) / 2**24
    np.testing.assert_allclose(ze, stats.norm.ppf(u), rtol=1e-4, atol=1e-5)
    assert np.all(np.isfinite(ze)) and ze[0] == ze[1] and ze[0] < -5 and ze[3] == -ze[0]


def test_random_words_are_jax_bits():
    """`random_words` (its own unrolled Threefry-2x32 on CPU) gives JAX's ``jr.bits`` words bit
    for bit, eagerly, under jit and under vmap; the hash itself matches Random123's
    known-answer vectors for Threefry-2x32-20."""
    from fdsjax._de.base import _threefry2x32

    kat = [((0, 0), (0, 0), (0x6B200159, 0x99BA4EFE)),
           ((0xFFFFFFFF,) * 2, (0xFFFFFFFF,) * 2, (0x1CB996FC, 0xBB002BE7)),
           ((0x13198A2E, 0x03707344), (0x243F6A88, 0x85A308D3), (0xC4923A9C, 0x483DF7A0))]
    for key, ctr, want in kat:
        got = _threefry2x32(*(jnp.uint32(v) for v in key + ctr))
        assert tuple(int(v) for v in got) == want
    for shape in [(1,), (7,), (50, 21), (3, 5, 3)]:
        k = jr.fold_in(jr.key(3), shape[0])
        want = np.asarray(jr.bits(k, (math.prod(shape),), jnp.uint32)).reshape(shape)
        assert np.array_equal(np.asarray(random_words(k, shape)), want)
        assert np.array_equal(np.asarray(jax.jit(lambda k: random_words(k, shape))(k)), want)
    ks = jr.split(jr.key(9), 6)
    got = jax.jit(jax.vmap(lambda k: random_words(k, (4, 9))))(ks)
    want = jax.vmap(lambda k: jr.bits(k, (36,), jnp.uint32).reshape(4, 9))(ks)
    assert np.array_equal(np.asarray(got), np.asarray(want))
