"""The test suite's per-test XLA optimisation level (the ``xla_level`` marker of
tests/conftest.py) reaches fdsjax's stages, those already built in this process included."""

import os

import conftest
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_xla import _recorded_overrides

from fdsjax import _xla

LEVEL = "FDSJAX_XLA_OPT_LEVEL"
given = pytest.mark.skipif(conftest._LEVEL_GIVEN, reason=f"{LEVEL} given: markers ignored")
cpu = pytest.mark.skipif(jax.default_backend() != "cpu", reason="CPU-only options")


@given
@pytest.mark.xla_level(2)
def test_a_marked_test_runs_at_its_level():
    assert os.environ[LEVEL] == "2"


@given
@cpu
@pytest.mark.xla_level(None)
def test_none_is_the_users_levels():
    from fdsjax._pairs import solve_pairs
    from fdsjax._plan import _assign_stage

    assert os.environ[LEVEL] == ""
    assert solve_pairs.xla_options["xla_backend_optimization_level"] == 3
    assert _assign_stage.xla_options["xla_backend_optimization_level"] == 2


@given
def test_an_unmarked_test_keeps_the_session_level():
    assert os.environ[LEVEL] == "0"


@pytest.mark.parametrize("args", [(), (4,), (1, 2), ("2",)])
def test_a_bad_marker_is_a_usage_error(args):
    class Item:
        nodeid = "t"

        def get_closest_marker(self, name):
            return pytest.mark.xla_level(*args).mark

    if conftest._LEVEL_GIVEN:
        assert conftest._marked_level(Item()) is None
    else:
        with pytest.raises(pytest.UsageError, match="xla_level takes one level"):
            conftest._marked_level(Item())


@cpu
def test_a_built_stage_compiles_again_when_the_level_changes(monkeypatch):
    seen = _recorded_overrides(monkeypatch)
    f = _xla.filter_jit(lambda v: jnp.cosh(v) * 5.0 - 1.0)
    x = jnp.arange(4.0)
    monkeypatch.setenv(LEVEL, "0")
    a = f(x)
    assert seen[-1]["xla_backend_optimization_level"] == 0
    monkeypatch.setenv(LEVEL, "1")
    b = f(x)
    assert seen[-1]["xla_backend_optimization_level"] == 1
    n = len(seen)
    monkeypatch.setenv(LEVEL, "0")
    f(x)  # level 0's program is kept: no new compilation
    assert len(seen) == n
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6)
