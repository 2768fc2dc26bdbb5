"""fdsjax's per-stage XLA compile options (fdsjax/_xla.py)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fdsjax import _xla


@pytest.fixture(autouse=True)
def _users_level(monkeypatch):
    # These tests check the options users get: without the test suite's level override
    # (tests/conftest.py sets FDSJAX_XLA_OPT_LEVEL).
    monkeypatch.delenv("FDSJAX_XLA_OPT_LEVEL", raising=False)


def test_cpu_options_accepted_by_this_jaxlib():
    # The speed-up of solve_pairs rests on these options; a jaxlib that stopped accepting
    # them would silently fall back to the defaults, so say so here.
    _xla.compiler_options.cache_clear()
    if jax.default_backend() != "cpu":
        pytest.skip("CPU-only options")
    assert _xla.compiler_options() == _xla.CPU_OPTIONS


def test_env_turns_options_off_and_results_agree(monkeypatch):
    monkeypatch.setenv("FDSJAX_XLA_DEFAULTS", "1")
    _xla.compiler_options.cache_clear()
    try:
        assert _xla.compiler_options() == {}
    finally:
        monkeypatch.delenv("FDSJAX_XLA_DEFAULTS")
        _xla.compiler_options.cache_clear()

    def f(x):
        return jnp.sum(x * x, axis=-1)

    x = jnp.linspace(0.0, 1.0, 3 * 47).reshape(3, 47)
    plain = jax.jit(f)(x)
    tuned = _xla.filter_jit(f)(x)
    assert _xla.filter_jit(f).__name__ == "f"
    # Only the summation order may differ.
    assert jnp.allclose(plain, tuned, rtol=1e-6)


def test_nested_calls_use_the_callers_compile():
    # compiler_options are refused on a nested jit: inside jit/vmap the plain jit is used.
    g = _xla.filter_jit(lambda x: jnp.sum(x * x))
    x = jnp.arange(6.0).reshape(2, 3)
    np_ref = jnp.sum(x * x, axis=1)
    assert jnp.allclose(jax.vmap(g)(x), np_ref)
    assert jnp.allclose(jax.jit(jax.vmap(g))(x), np_ref)
    assert jnp.allclose(g(x[0]), np_ref[0])


def test_search_options_accepted_and_same_values_without_nan():
    # solve_pairs compiles with SEARCH_OPTIONS (fast min/max) on CPU: the same values as
    # NaN-propagating min/max whenever no operand is NaN.
    _xla.compiler_options.cache_clear()
    if jax.default_backend() != "cpu":
        pytest.skip("CPU-only options")
    from fdsjax import solve_pairs

    assert solve_pairs.xla_options == {**_xla.CPU_OPTIONS, **_xla.SEARCH_OPTIONS}

    def f(x, y):
        a = jnp.maximum(x - y, 0.0) + jnp.clip(x * y, -0.3, 0.4) - jnp.minimum(x, 2 * y)
        return a, jnp.min(a, axis=-1), jnp.max(x * y, axis=-1)

    k1, k2 = jax.random.split(jax.random.key(0))
    x = jax.random.normal(k1, (37, 53))
    y = jax.random.normal(k2, (37, 53))
    fast = _xla.filter_jit(f, options=_xla.SEARCH_OPTIONS)
    assert fast.xla_options == solve_pairs.xla_options
    for got, want in zip(fast(x, y), jax.jit(f)(x, y)):
        assert jnp.array_equal(got, want)


def test_a_non_finite_route_is_infeasible_under_the_search_options():
    # Under SEARCH_OPTIONS a min reduction drops NaN operands (path_report's lowest clearance
    # of a NaN route came out +inf): the report must still call the route infeasible.
    from pathlib import Path

    import equinox as eqx

    from fdsjax import PairsProblem, load_scenario
    from fdsjax._pairs import pair_domains
    from fdsjax._path_cost import path_report

    root = Path(__file__).resolve().parents[1]
    prob = PairsProblem.from_scenario(load_scenario(root / "configs" / "demo.toml"))
    dom = jax.tree_util.tree_map(lambda x: x[0, 0], pair_domains(prob))
    g = jnp.full((prob.n_genes,), 0.5)

    def feasible(g, dom):
        return path_report(g, dom, prob.report_basis, prob.terrain, prob.threats,
                           prob.weights)[0].feasible

    bad = eqx.tree_at(lambda d: d.aux, dom, dom.aux.at[2].set(jnp.nan))
    for f in (jax.jit(feasible), _xla.filter_jit(feasible, options=_xla.SEARCH_OPTIONS)):
        assert bool(f(g, dom))  # the same route with finite inputs is feasible
        assert not bool(f(g, bad))
        assert not bool(f(g.at[3].set(jnp.nan), dom))


def _recorded_overrides(monkeypatch):
    # What each XLA compilation of this process is handed: the compile options' overrides
    # (the "env option overrides" that jax.jit(compiler_options=...) becomes).
    from jax._src import compiler

    seen = []
    real = compiler.compile_or_get_cached

    def spy(backend, computation, devices, compile_options, *a, **k):
        seen.append(dict(compile_options.env_option_overrides))
        return real(backend, computation, devices, compile_options, *a, **k)

    monkeypatch.setattr(compiler, "compile_or_get_cached", spy)
    return seen


def test_optimization_level_reaches_the_compiler_and_env_restores_defaults(monkeypatch):
    """A stage compiled through `_xla.filter_jit` is compiled with CPU_OPTIONS (the
    optimisation level included); a stage's own `options=` update them; with
    FDSJAX_XLA_DEFAULTS=1 nothing is passed, so XLA compiles with its defaults."""
    if jax.default_backend() != "cpu":
        pytest.skip("CPU-only options")
    from fdsjax._pairs import solve_pairs
    from fdsjax._plan import _assign_stage

    assert _xla.CPU_OPTIONS["xla_backend_optimization_level"] == 2
    _xla.compiler_options.cache_clear()
    assert _assign_stage.xla_options["xla_backend_optimization_level"] == 2
    assert solve_pairs.xla_options["xla_backend_optimization_level"] == 3
    x = jnp.arange(5.0)
    seen = _recorded_overrides(monkeypatch)
    _xla.compiler_options.cache_clear()
    _xla.filter_jit(lambda v: jnp.sin(v) * 3.0)(x)
    assert seen[-1].get("xla_backend_optimization_level") == 2
    assert seen[-1].get("xla_cpu_experimental_ynn_fusion_type") == ""
    _xla.filter_jit(lambda v: jnp.cos(v) * 3.0, options={"xla_backend_optimization_level": 3})(x)
    assert seen[-1].get("xla_backend_optimization_level") == 3
    monkeypatch.setenv("FDSJAX_XLA_DEFAULTS", "1")
    _xla.compiler_options.cache_clear()
    try:
        _xla.filter_jit(lambda v: jnp.tan(v) * 3.0)(x)
        assert "xla_backend_optimization_level" not in seen[-1]
        assert "xla_cpu_experimental_ynn_fusion_type" not in seen[-1]
    finally:
        monkeypatch.delenv("FDSJAX_XLA_DEFAULTS")
        _xla.compiler_options.cache_clear()


def test_opt_level_env_overrides_every_stage_level_and_rejects_bad_values(monkeypatch):
    """FDSJAX_XLA_OPT_LEVEL (the test suite's hook) replaces each stage's own level, the pair
    search's 3 included, and keeps the other options; unset, the stages' own levels."""
    if jax.default_backend() != "cpu":
        pytest.skip("CPU-only options")
    from fdsjax._pairs import solve_pairs
    from fdsjax._plan import _assign_stage

    monkeypatch.setenv("FDSJAX_XLA_OPT_LEVEL", "0")
    assert _xla.compiler_options() == {**_xla.CPU_OPTIONS, "xla_backend_optimization_level": 0}
    assert _assign_stage.xla_options["xla_backend_optimization_level"] == 0
    search = solve_pairs.xla_options
    assert search["xla_backend_optimization_level"] == 0
    assert search["xla_cpu_enable_fast_min_max"] is True
    seen = _recorded_overrides(monkeypatch)
    _xla.filter_jit(lambda v: jnp.sinh(v) * 3.0)(jnp.arange(5.0))
    assert seen[-1].get("xla_backend_optimization_level") == 0
    for bad in ("4", "-1", "fast", "2.0"):
        monkeypatch.setenv("FDSJAX_XLA_OPT_LEVEL", bad)
        with pytest.raises(ValueError, match="FDSJAX_XLA_OPT_LEVEL"):
            _xla.compiler_options()
    monkeypatch.setenv("FDSJAX_XLA_OPT_LEVEL", "")
    assert _xla.compiler_options() == _xla.CPU_OPTIONS
    assert solve_pairs.xla_options["xla_backend_optimization_level"] == 3


def test_check_options_give_the_check_stage_the_same_floats():
    # The check stage compiles with CHECK_OPTIONS (XLA's classic CPU emitters: a cheaper
    # compile) on the claim that its outputs are the same bit for bit as with the stage
    # defaults. Checked here on random routes of the demo's scenario and random assignments;
    # a jaxlib whose emitters came to differ would fail this test.
    from collections import namedtuple
    from pathlib import Path

    import numpy as np

    from fdsjax import _plan, load_scenario

    _xla.compiler_options.cache_clear()
    if jax.default_backend() != "cpu":
        pytest.skip("CPU-only options")
    tuned = _plan._check
    assert tuned.xla_options == {**_xla.CPU_OPTIONS, **_xla.CHECK_OPTIONS}
    # The same stage with the stage defaults, the fusion emitters named explicitly: the suite
    # turns them off for every program through XLA_FLAGS (tests/conftest.py), which would
    # otherwise make this comparison one of two equal programs.
    plain = _xla.filter_jit(tuned._fn, options={"xla_cpu_use_fusion_emitters": True})
    assert plain.xla_options == {**_xla.CPU_OPTIONS, "xla_cpu_use_fusion_emitters": True}
    s = load_scenario(Path(__file__).resolve().parents[1] / "configs" / "demo.toml")
    n, m, n_s, n_c = s.n_uavs, s.n_targets, 40, 7
    Pairs = namedtuple("Pairs", "length feasible trajectory control_points searched")
    rng = np.random.default_rng(0)
    start = np.array([u.start for u in s.uavs], np.float32)[:, None, None]
    goal = np.array([t.position for t in s.targets], np.float32)[None, :, None]
    for trial in range(3):
        f = np.linspace(0.0, 1.0, n_s, dtype=np.float32)[None, None, :, None]
        traj = start + f * (goal - start) + rng.normal(0, 2, (n, m, n_s, 3)).astype(np.float32)
        traj[..., 0, :], traj[..., -1, :] = start[:, :, 0], goal[:, :, 0]
        ctrl = traj[:, :, :: (n_s - 1) // (n_c - 1)][:, :, :n_c]
        length = np.sqrt((np.diff(traj, axis=2) ** 2).sum(-1)).sum(-1).astype(np.float32)
        pairs = Pairs(length, np.ones((n, m), bool), traj, ctrl, None)
        prob = _plan.assign_problem(s, pairs, n_time=_plan._CHECK_TIMES)
        perm = rng.permutation(n).astype(np.int32)
        a, b = (jax.tree_util.tree_leaves(g(prob, pairs, perm)) for g in (tuned, plain))
        assert len(a) == len(b) > 8
        for x, y in zip(a, b):
            assert np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True), trial


def test_polish_and_assignment_stages_take_the_classic_emitters():
    # plan()'s polish and assignment stages compile with XLA's classic CPU emitters (a cheaper
    # compile; floats changed by rounding, approved); the pair search keeps the fusion ones.
    if jax.default_backend() != "cpu":
        pytest.skip("CPU-only options")
    from fdsjax._pairs import solve_pairs
    from fdsjax._plan import _assign_stage
    from fdsjax._polish import polish

    _xla.compiler_options.cache_clear()
    assert polish.xla_options == {**_xla.CPU_OPTIONS, **_xla.POLISH_OPTIONS}
    assert _assign_stage.xla_options == {**_xla.CPU_OPTIONS, **_xla.ASSIGN_OPTIONS}
    for opts in (_xla.POLISH_OPTIONS, _xla.ASSIGN_OPTIONS):
        assert opts == {"xla_cpu_use_fusion_emitters": False}
    assert "xla_cpu_use_fusion_emitters" not in solve_pairs.xla_options


def test_host_put_is_jnp_asarray_without_a_compile():
    # host_put replaces jnp.asarray on host values (fdsjax._terrain, _threats, _pairs, _assign,
    # ...): the same dtype, weak type, shape and bits, and no XLA compilation, where
    # jnp.asarray compiles a conversion program per new shape and dtype. Reference: jnp.asarray.
    import numpy as np

    rng = np.random.default_rng(3)
    f32, i32 = jnp.float32, jnp.int32
    cases = [
        (rng.standard_normal((5, 7)) * 1e3, f32), (rng.standard_normal((2, 3, 4)), None),
        (np.float64(0.1), f32), (0.3, f32), (7, f32), ([1.5, 2.25, 1e-3], f32),
        ([[0, 1], [2, 3]], i32), (np.arange(6, dtype=np.int64), None), ((), i32),
        (rng.random((4, 4)) > 0.5, None), ([True, False], bool), (0.7, None), (3, None),
        (np.float32(2.5), None), (rng.standard_normal(9).astype(np.float32), f32),
    ]
    compiles = []

    def count(name, *a, **k):
        if name.endswith("backend_compile_duration"):
            compiles.append(name)

    jax.monitoring.register_event_duration_secs_listener(count)
    try:
        got = [_xla.host_put(x, d) for x, d in cases]
        n_put = len(compiles)
        want = [jnp.asarray(x, d) for x, d in cases]
    finally:
        jax.monitoring.unregister_event_duration_listener(count)
    assert n_put == 0
    for (x, _), g, w in zip(cases, got, want):
        assert isinstance(g, jax.Array)
        assert (g.dtype, g.shape, g.weak_type) == (w.dtype, w.shape, w.weak_type), x
        assert np.array_equal(np.asarray(g), np.asarray(w)), x
    # A JAX array passes through as jnp.asarray passes it.
    a = jnp.ones(3)
    assert _xla.host_put(a) is jnp.asarray(a)


def _where_cases(s, n, f32, i32, b, f16, u8):
    # (condition, x, y): bool/int/float conditions, scalar and broadcast shapes, Python
    # scalars and weakly typed tracers (s: float, n: int), mixed dtypes, NaNs.
    return [(b, f32, 0.0), (b, 1, 0.5), (np.bool_(True), f32, i32), (True, 2, i32),
            (i32, i32, 2), (f32, f32[:1], i32), (b[:, :1], i32, 7), (b, s, n), (b, n, 3),
            (b, s, f32), (b, n, f16), (b, u8, 300), (b, f16, 0.5), (i32 > 0, s, 2.0)]


def _clip_cases(s, n, f32, i32, f16, u8):
    # (x, lo, hi): NaNs, int x with float bounds, one bound None, array bounds, lo > hi.
    return [(f32, 0.0, 1.0), (i32, 0, 2.5), (i32, None, 1), (f32, f32[1], None),
            (s, 0, 1), (n, 0, 2), (f32, 1.0, 0.0), (f16, 0.0, 1.0), (u8, 3, 200),
            (f32, i32, s), (n, s, None)]


def test_where_and_clip_helpers_are_jnps_inline():
    # _xla.where/clip against jnp.where/jnp.clip themselves, in one jit: the same values
    # (NaNs included), dtypes, weak types and shapes, and no nested jit in their jaxpr.
    import numpy as np

    r = np.random.default_rng(0)
    f32 = r.standard_normal((2, 3)).astype(np.float32)
    f32[0, 1] = np.nan
    i32 = r.integers(-3, 4, 3).astype(np.int32)
    b = r.random((2, 3)) > 0.5
    f16 = r.standard_normal(3).astype(np.float16)
    u8 = r.integers(0, 255, (2, 3)).astype(np.uint8)

    def both(s, n, f32, i32, b, f16, u8):
        w = [(jnp.where(*c), _xla.where(*c)) for c in _where_cases(s, n, f32, i32, b, f16, u8)]
        c = [(jnp.clip(*c), _xla.clip(*c)) for c in _clip_cases(s, n, f32, i32, f16, u8)]
        return w + c

    args = (0.75, 2, f32, i32, b, f16, u8)  # s, n: weakly typed tracers inside the jit
    closed = jax.make_jaxpr(both)(*args)
    outs = closed.out_avals
    for ref, got in zip(outs[0::2], outs[1::2]):
        assert (ref.shape, ref.dtype, ref.weak_type) == (got.shape, got.dtype, got.weak_type)
    weak = [a.weak_type for a in outs[0::2]]
    assert any(weak) and not all(weak)  # the cases hold weak and strong results

    def ours(s, n, f32, i32, b, f16, u8):
        return ([_xla.where(*c) for c in _where_cases(s, n, f32, i32, b, f16, u8)]
                + [_xla.clip(*c) for c in _clip_cases(s, n, f32, i32, f16, u8)])

    inner = jax.make_jaxpr(ours)(*args).jaxpr
    assert not [e for e in inner.eqns if e.primitive.name in ("pjit", "jit")]
    vals = jax.jit(both)(*args)
    for ref, got in vals:
        np.testing.assert_array_equal(np.asarray(got), np.asarray(ref))  # NaN == NaN here
    # Eager (outside a trace) they are jnp's own.
    e = _xla.where(b, f32, 0.0)
    assert e.dtype == jnp.float32 and not e.weak_type
    np.testing.assert_array_equal(np.asarray(e), np.asarray(jnp.where(b, f32, 0.0)))
    np.testing.assert_array_equal(np.asarray(_xla.clip(f32, 0.0, 1.0)),
                                  np.asarray(jnp.clip(f32, 0.0, 1.0)))


def test_where_and_clip_helpers_have_jnps_gradients():
    x = jnp.asarray([-1.0, 0.0, 0.25, 1.0, 2.0], jnp.float32)  # ties with the bounds at 0, 1

    def f(where, clip):
        def g(x, lo, hi):
            c = clip(x, lo, hi)
            return jnp.sum(where(x > 0.1, c * c * x, jnp.sin(x) * lo) + where(x < 1.5, hi, x))
        return jax.jit(jax.grad(g, argnums=(0, 1, 2)))(x, 0.0, 1.0)

    for ref, got in zip(f(jnp.where, jnp.clip), f(_xla.where, _xla.clip)):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(ref))
