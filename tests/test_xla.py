"""fdsjax's per-stage XLA compile options (fdsjax/_xla.py)."""

import jax
import jax.numpy as jnp
import pytest

from fdsjax import _xla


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
