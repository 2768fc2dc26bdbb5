import os
import shutil
import sys
import tempfile

import pytest

# Tests run against the source tree when the package is not installed.
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
os.environ.setdefault("MPLBACKEND", "Agg")
# Tests never read or write the user's persistent compilation cache: the CLI's own cache is off
# (tests/test_cache.py turns it on in subprocesses, inside a temporary folder) ...
os.environ["FDSJAX_NO_CACHE"] = "1"

_CACHE_NAMES = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
                "jax_persistent_cache_min_entry_size_bytes")
_session = {}


def _reset_jax_cache():
    from jax.experimental.compilation_cache import compilation_cache

    compilation_cache.reset_cache()


def pytest_configure(config):
    """... but the test session shares one persistent cache in a fresh temporary folder, so a
    program that several tests build (the same stage traced from different function objects, or
    the same shapes in another test module) is compiled once per session. Nothing persists
    across sessions: every run starts cold, as CI does. ``FDSJAX_TEST_CACHE=0`` turns it off.
    A test that counts compilations turns it off for itself (the `no_compile_cache` fixture)."""
    if os.environ.get("FDSJAX_TEST_CACHE", "1").strip().lower() in ("0", "false", "no", "off"):
        return
    import jax

    _session["old"] = {n: getattr(jax.config, n) for n in _CACHE_NAMES}
    _session["dir"] = tempfile.mkdtemp(prefix="fdsjax-test-jaxcache-")
    jax.config.update("jax_compilation_cache_dir", _session["dir"])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    _reset_jax_cache()


def pytest_unconfigure(config):
    if "dir" not in _session:
        return
    import jax

    for n, v in _session.pop("old").items():
        jax.config.update(n, v)
    _reset_jax_cache()
    shutil.rmtree(_session.pop("dir"), ignore_errors=True)


@pytest.fixture
def no_compile_cache():
    """The persistent cache off for one test (a cache hit is no backend compilation, so a test
    that counts compilations would not see a needless retrace)."""
    import jax

    old = jax.config.jax_enable_compilation_cache
    jax.config.update("jax_enable_compilation_cache", False)
    _reset_jax_cache()
    try:
        yield
    finally:
        jax.config.update("jax_enable_compilation_cache", old)
        _reset_jax_cache()


_compile = {"n": 0, "s": 0.0, "trace_s": 0.0, "lower_s": 0.0, "hits": 0, "saved_s": 0.0}


def _on_duration(name, secs, **kw):
    if name == "/jax/core/compile/backend_compile_duration":
        _compile["n"] += 1
        _compile["s"] += secs
    elif name == "/jax/core/compile/jaxpr_trace_duration":
        _compile["trace_s"] += secs
    elif name == "/jax/core/compile/jaxpr_to_mlir_module_duration":
        _compile["lower_s"] += secs
    elif name == "/jax/compilation_cache/compile_time_saved_sec":
        _compile["hits"] += 1
        _compile["saved_s"] += secs


def pytest_sessionstart(session):
    import jax.monitoring

    jax.monitoring.register_event_duration_secs_listener(_on_duration)


def pytest_terminal_summary(terminalreporter):
    c = _compile
    terminalreporter.write_line(
        f"jax: {c['n']} backend compilations, {c['s']:.0f} s; tracing {c['trace_s']:.0f} s, "
        f"lowering {c['lower_s']:.0f} s; persistent-cache hits {c['hits']} "
        f"(compile time saved {c['saved_s']:.0f} s)")
