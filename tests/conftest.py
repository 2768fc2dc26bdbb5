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
# Tests compile at XLA's lowest optimisation level: most of the suite's time is compiling, and
# LLVM's optimisation of the generated loops is a large part of that. fdsjax's stages read the
# level from FDSJAX_XLA_OPT_LEVEL (fdsjax/_xla.py; it replaces their own 2 or 3), the tests' own
# jits from XLA_FLAGS; subprocesses inherit both. Results may differ from the users' options by
# float rounding only; every test that compares two programs compiles both the same way.
# ``FDSJAX_XLA_OPT_LEVEL= python -m pytest`` (set, empty) runs on the users' options.
# A test or module marked ``@pytest.mark.xla_level(N)`` (N: 1-3, or None for the users' own
# levels) compiles fdsjax's stages at N instead, while it runs (its setup, module fixtures set
# up for it included): for the tests whose time is running compiled programs, not compiling
# them (level 0 runs the DE ~4x slower). The tests' own jits stay at XLA_FLAGS' level. A level
# given in the environment (``FDSJAX_XLA_OPT_LEVEL=...``) holds for every test, markers aside.
# The tests also compile with XLA's classic CPU emitters (``--xla_cpu_use_fusion_emitters=false``
# in XLA_FLAGS, so every program, fdsjax's stages and the tests' own jits alike, and markers
# aside): the fusion emitters' code generation is most of what is left of a compile at level 0
# (test_polish + test_jax_compose, one process each, load ~7: compile 76 -> 33 s, wall 146 ->
# 96 s). Float rounding only, as with the level; a test that compares the two emitters names
# them in its own compiler options (tests/test_xla.py). Off with the level (set, empty).
# Whether the level was given (markers then ignored) is decided once, in the process pytest
# started: pytest-xdist's workers inherit its environment, FDSJAX_XLA_OPT_LEVEL set below
# included, so they read the decision from _FDSJAX_TEST_LEVEL_GIVEN instead.
os.environ.setdefault("_FDSJAX_TEST_LEVEL_GIVEN", str(int("FDSJAX_XLA_OPT_LEVEL" in os.environ)))
_LEVEL_GIVEN = os.environ["_FDSJAX_TEST_LEVEL_GIVEN"] == "1"
os.environ.setdefault("FDSJAX_XLA_OPT_LEVEL", "0")
for _flag, _value in (("xla_backend_optimization_level", os.environ["FDSJAX_XLA_OPT_LEVEL"].strip()),
                      ("xla_cpu_use_fusion_emitters", "false")):
    if os.environ["FDSJAX_XLA_OPT_LEVEL"].strip() and _flag not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --{_flag}={_value}".strip()

_CACHE_NAMES = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
                "jax_persistent_cache_min_entry_size_bytes", "jax_compilation_cache_max_size")
_session = {}


def _reset_jax_cache():
    from jax.experimental.compilation_cache import compilation_cache

    compilation_cache.reset_cache()


def _xdist_controller(config) -> bool:
    """This process hands the tests to pytest-xdist workers (``-n N``) and runs none itself."""
    return not hasattr(config, "workerinput") and bool(config.getoption("numprocesses", None))


def pytest_configure(config):
    """... but the test session shares one persistent cache in a fresh temporary folder, so a
    program that several tests build (the same stage traced from different function objects, or
    the same shapes in another test module) is compiled once per session. Nothing persists
    across sessions: every run starts cold, as CI does. ``FDSJAX_TEST_CACHE=0`` turns it off.
    A test that counts compilations turns it off for itself (the `no_compile_cache` fixture).

    Under pytest-xdist the controller makes the folder and hands it to every worker
    (`pytest_configure_node`); each worker keeps its own subfolder. (A folder shared by the
    workers needs JAX's size-capped mode, for its file lock; that mode lists and stats every
    entry of the folder on each write, and with the suite's ~3000 programs the full suite at
    -n 2 took 1303 CPU-s against 887 CPU-s in one process: sensitivity_launch's 439 small
    compiles went from 24 to 159 s.)"""
    if os.environ.get("FDSJAX_TEST_CACHE", "1").strip().lower() in ("0", "false", "no", "off"):
        return
    workerinput = getattr(config, "workerinput", {})
    if _xdist_controller(config):
        _session["dir"] = tempfile.mkdtemp(prefix="fdsjax-test-jaxcache-")
        return
    import jax

    _session["old"] = {n: getattr(jax.config, n) for n in _CACHE_NAMES}
    if "fdsjax_test_cache_dir" in workerinput:
        folder = os.path.join(workerinput["fdsjax_test_cache_dir"], workerinput["workerid"])
    else:
        folder = _session["dir"] = tempfile.mkdtemp(prefix="fdsjax-test-jaxcache-")
    jax.config.update("jax_compilation_cache_dir", folder)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    _reset_jax_cache()


@pytest.hookimpl(optionalhook=True)
def pytest_configure_node(node):
    if "dir" in _session:
        node.workerinput["fdsjax_test_cache_dir"] = _session["dir"]


def pytest_unconfigure(config):
    if "old" in _session:
        import jax

        for n, v in _session.pop("old").items():
            jax.config.update(n, v)
        _reset_jax_cache()
    if "dir" in _session:  # the folder's maker removes it (the controller under xdist)
        shutil.rmtree(_session.pop("dir"), ignore_errors=True)


def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist (``--dist loadfile``: a module's tests stay in one worker, so they share
    its fixtures and compiled programs) the modules with slow-marked tests go first, so the
    longest modules start early and the workers finish together (pyproject's
    --no-loadscope-reorder keeps this order: xdist's own hands out the modules with the most
    tests first). Otherwise the order is kept."""
    if not hasattr(config, "workerinput"):
        return
    slow = {item.nodeid.split("::")[0] for item in items if item.get_closest_marker("slow")}
    items.sort(key=lambda item: item.nodeid.split("::")[0] not in slow)  # stable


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


_KEYS = ("n", "s", "trace_s", "lower_s", "hits", "saved_s")
_compile = dict.fromkeys(_KEYS, 0)
# The same tally per test module (the module of the test running when jax reported it; module
# fixtures count towards their first test's module), with the module's wall time.
_modules: dict = {}
_current = {"module": "(collection)"}


# Backend compilations by jitted function name (jax's fun_name): compiles, seconds, the test
# modules that compiled it; the costliest are printed at the end (programs that several
# modules compile with different shapes are the candidates for a shared fixture/shape).
_functions: dict = {}


def _module_tally(name):
    return _modules.setdefault(name, dict.fromkeys(_KEYS + ("wall_s", "tests"), 0))


def _on_duration(name, secs, **kw):
    key = {"/jax/core/compile/backend_compile_duration": "s",
           "/jax/core/compile/jaxpr_trace_duration": "trace_s",
           "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
           "/jax/compilation_cache/compile_time_saved_sec": "saved_s"}.get(name)
    if key is None:
        return
    for tally in (_compile, _module_tally(_current["module"])):
        tally[key] += secs
        if key == "s":
            tally["n"] += 1
        elif key == "saved_s":
            tally["hits"] += 1
    if key == "s":
        f = _functions.setdefault(str(kw.get("fun_name", "?")), [0, 0.0, []])
        f[0] += 1
        f[1] += secs
        if _current["module"] not in f[2]:
            f[2].append(_current["module"])


def pytest_sessionstart(session):
    if _xdist_controller(session.config):  # the workers count; the controller adds them up
        return
    import jax.monitoring

    jax.monitoring.register_event_duration_secs_listener(_on_duration)


def _marked_level(item):
    # The FDSJAX_XLA_OPT_LEVEL value an xla_level marker asks for ("" = the users' levels).
    mark = item.get_closest_marker("xla_level")
    if mark is None or _LEVEL_GIVEN:
        return None
    if len(mark.args) != 1 or mark.kwargs or mark.args[0] not in (None, 0, 1, 2, 3):
        raise pytest.UsageError(f"{item.nodeid}: xla_level takes one level, 0-3 or None, "
                                f"got {mark.args} {mark.kwargs}")
    return "" if mark.args[0] is None else str(mark.args[0])


@pytest.hookimpl(wrapper=True)
def pytest_runtest_protocol(item, nextitem):
    _current["module"] = item.nodeid.split("::")[0]
    level = _marked_level(item)
    old = os.environ.get("FDSJAX_XLA_OPT_LEVEL")
    if level is not None:
        os.environ["FDSJAX_XLA_OPT_LEVEL"] = level
    try:
        return (yield)
    finally:
        _current["module"] = "(between tests)"
        if level is not None:
            os.environ["FDSJAX_XLA_OPT_LEVEL"] = old


def pytest_runtest_logreport(report):
    if getattr(report, "node", None) is not None:  # pytest-xdist: the worker already counted it
        return
    tally = _module_tally(report.nodeid.split("::")[0])
    tally["wall_s"] += report.duration
    tally["tests"] += report.when == "call" or (report.when == "setup" and report.skipped)


def pytest_sessionfinish(session):
    workeroutput = getattr(session.config, "workeroutput", None)
    if workeroutput is not None:  # a pytest-xdist worker hands its tallies to the controller
        workeroutput["fdsjax_compile"] = {"total": _compile, "modules": _modules,
                                          "functions": _functions}


@pytest.hookimpl(optionalhook=True)
def pytest_testnodedown(node, error):
    got = getattr(node, "workeroutput", {}).get("fdsjax_compile")
    if not got:
        return
    for k in _KEYS:
        _compile[k] += got["total"][k]
    for name, t in got["modules"].items():
        mine = _module_tally(name)
        for k, v in t.items():
            mine[k] += v
    for name, (n, secs, mods) in got.get("functions", {}).items():
        f = _functions.setdefault(name, [0, 0.0, []])
        f[0] += n
        f[1] += secs
        f[2].extend(m for m in mods if m not in f[2])


def pytest_terminal_summary(terminalreporter):
    c = _compile
    w = terminalreporter.write_line
    if _modules:
        w("jax per test module (wall = the module's setup + call + teardown, summed over tests):")
        w(f"{'module':<42} {'tests':>5} {'wall s':>7} {'compiles':>8} {'compile s':>9} "
          f"{'trace s':>7} {'cache hits':>10}")
        for name, t in sorted(_modules.items(), key=lambda kv: -kv[1]["wall_s"]):
            w(f"{name:<42} {t['tests']:>5} {t['wall_s']:>7.1f} {t['n']:>8} {t['s']:>9.1f} "
              f"{t['trace_s']:>7.1f} {t['hits']:>10}")
    if _functions:
        w("jax backend compilations by function, the costliest 15 (modules: where compiled):")
        for name, (n, secs, mods) in sorted(_functions.items(), key=lambda kv: -kv[1][1])[:15]:
            short = ", ".join(m.removeprefix("tests/").removesuffix(".py") for m in mods)
            w(f"  {secs:7.1f} s {n:5d}x  {name[:40]:<40} {short[:120]}")
    w(f"jax: {c['n']} backend compilations, {c['s']:.0f} s; tracing {c['trace_s']:.0f} s, "
      f"lowering {c['lower_s']:.0f} s; persistent-cache hits {c['hits']} "
      f"(compile time saved {c['saved_s']:.0f} s)")
