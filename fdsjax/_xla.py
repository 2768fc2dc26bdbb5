"""XLA compile options for fdsjax's compiled stages (`solve_pairs` first of all).

On CPU, jaxlib 0.8+ hands reductions and small matmuls to YNNPACK fusions by default. The
pair search is thousands of tiny reductions (sums over 47 segments, maxima over 3 axes,
ranks over 5 key points) and one ``[pairs·pop·3, C] @ [C, S]`` product; as YNNPACK calls
they cost more than XLA's own fused loops: turning the YNNPACK fusions off
(``xla_cpu_experimental_ynn_fusion_type=""``, the value TensorFlow's own AOT compiler
passes) made `solve_pairs` on Experiment 2 ~1.5x faster (measured A/B in one process,
benchmarks/bench.py). Results change only by float rounding (summation order).

The pair search (`solve_pairs`) adds `SEARCH_OPTIONS`: ``xla_cpu_enable_fast_min_max``
emits min/max (``jnp.maximum``, ``jnp.clip``, the min/max reductions) as plain compare-and-
select instead of NaN-propagating code. The values are the same whenever no operand is NaN
(bit-identical results on Experiment 2, checked), and the evaluation ran ~10 % faster (A/B in
one process). With a NaN operand the result may be the other operand instead of NaN (a min
reduction drops a NaN): `path_report` therefore calls a route with a non-finite fitness,
sample or key point infeasible, `plan()` judges every route by its own host-side checks
(`fdsjax._pairs.check_pairs`), and the search's guard that maps a NaN fitness to +inf stays. Only the pair search gets it: the polish, the assignment stage and
the checks keep NaN-propagating min/max.

Every stage also compiles at ``xla_backend_optimization_level=2`` (XLA's CPU default is 3)
but the pair search, which keeps 3 (in `SEARCH_OPTIONS`): LLVM's optimisation of the
generated loops is a large part of a stage's compile. Measured A/B in one process (levels
3 / 2, CPU seconds, medians of 2, the 2-core machine shared, load 6-8): Experiment 2's
assignment stage compiles in 19.9 / 17.2 s and runs in 3.58 / 3.65 s; the demo's polish
compiles in 12.7 / 12.1 s and runs in 0.40 / 0.42 s; `solve_pairs` on Experiment 2 would
compile in 13.1 / 10.8 s but run in 7.15 / 8.15 s (+14 %), so it keeps level 3 (round 11,
with the population-last fitness, 200 generations, medians of 5, load ~9: levels 3 / 2 / 1
compile in 13.0 / 11.4 / 11.9 CPU-s and run in 0.91 / 1.48 / 1.48).

The check stage (`fdsjax._plan._check`) adds `CHECK_OPTIONS`: ``xla_cpu_use_fusion_emitters
=False``, XLA's classic CPU emitters instead of its MLIR fusion emitters (about a quarter of a
stage's compile is those emitters). Its program is only +, -, x, /, sqrt, min/max, selects,
gathers and sums (no transcendental function): both emitters gave the same outputs bit for
bit on the demo, Experiments 1-4 and the geo example, each on its own inputs and on 20 to 40
random perturbations of them with random assignments, and a test checks it
(tests/test_xla.py). It compiled in 1.48 / 1.40 s of CPU instead of 2.57 / 2.36 s on the
demo and 1.78 / 1.73 s instead of 2.77 / 2.79 s on Experiment 2 (A/B in one process, the
machine shared, load 7); the run is 1-5 ms either way. The polish and the assignment stage
would compile ~1/3 faster too (the demo's polish 11.4 -> 7.8 s, Experiment 2's assignment
14.5 -> 9.0 s of CPU) but with other floats (their programs have atan2, cos, powers, rsqrt and
dots), so the classic emitters change their floats (by rounding: the demo's polished key
points by up to ~1e-5 relative). Taken anyway, as a results-changing change approved for
round 8: `POLISH_OPTIONS` (on `fdsjax.polish`, which `plan()` compiles as its polish stage)
and `ASSIGN_OPTIONS` (on `fdsjax._plan._assign_stage`), the same option, named per purpose
(the check stage keeps it for the same floats, these two for the compile alone). Their
measured effect on compile, run and plan quality is in README's Speed section.
`fdsjax.polish` traced inside a caller's jit (experiments/sensitivity.py) is compiled with the
caller's options as before. The pair search keeps the fusion emitters: with the classic ones its run is
1.6-1.7x slower (round 9, Experiment 2, 500 generations, one process, alternated, medians of
5: run 8.23 against 4.86 CPU-s, compile 11.7 against 14.6 CPU-s; other floats), a loss on
every run for a compile saving paid once. Round 8's A/B that saw no difference was wrong.

The options are passed per compilation (``jax.jit(..., compiler_options=...)``), so a user's
own programs keep XLA's defaults. JAX accepts them only on a top-level jit: called inside
a caller's jit/vmap, a stage is traced into the caller's program and compiled with the
caller's options. They are checked once per process by compiling a trivial function, every
stage's options in one probe where this jaxlib takes them all (a
jaxlib that does not know the option gets none), only on the CPU backend, and
``FDSJAX_XLA_DEFAULTS=1`` turns them off.

``FDSJAX_XLA_OPT_LEVEL=N`` (0-3) is a hook for the test suite (``tests/conftest.py`` sets it
to 0, beside ``XLA_FLAGS=--xla_backend_optimization_level=0`` for the tests' own jits): every
stage then compiles at level N instead of its own, which cuts the suite's compile time at some
run time. Results may change by float rounding against the users' options; the tests that
compare two programs compile both the same way, and a test that pins the users' compiled
outputs removes the variable in its subprocess. Not meant for users (unset: no effect).
"""

from __future__ import annotations

import functools
import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["ASSIGN_OPTIONS", "CHECK_OPTIONS", "CPU_OPTIONS", "POLISH_OPTIONS", "SEARCH_OPTIONS",
           "clip", "compiler_options", "filter_jit", "host_put", "where"]

#: The options fdsjax's stages compile with on CPU.
CPU_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": "", "xla_backend_optimization_level": 2}

#: Added to `CPU_OPTIONS` for the pair search (`filter_jit(options=SEARCH_OPTIONS)`); it keeps
#: XLA's default optimisation level 3, whose loops run ~14 % faster there.
SEARCH_OPTIONS = {"xla_cpu_enable_fast_min_max": True, "xla_backend_optimization_level": 3}

#: Added to `CPU_OPTIONS` for the check stage (`fdsjax._plan._check`): the classic emitters,
#: the same floats there and a cheaper compile (module docstring).
CHECK_OPTIONS = {"xla_cpu_use_fusion_emitters": False}

#: Added to `CPU_OPTIONS` for the gradient polish (`fdsjax.polish`, `plan()`'s polish stage):
#: the classic emitters, a cheaper compile, floats changed by rounding (module docstring).
POLISH_OPTIONS = {"xla_cpu_use_fusion_emitters": False}

#: Added to `CPU_OPTIONS` for the assignment stage (`fdsjax._plan._assign_stage`): the classic
#: emitters, a cheaper compile, floats changed by rounding (module docstring).
ASSIGN_OPTIONS = {"xla_cpu_use_fusion_emitters": False}


_LEVEL_ENV = "FDSJAX_XLA_OPT_LEVEL"


def _level_override() -> int | None:
    # The test suite's optimisation level (FDSJAX_XLA_OPT_LEVEL), None where unset.
    raw = os.environ.get(_LEVEL_ENV, "").strip()
    if not raw:
        return None
    if raw not in ("0", "1", "2", "3"):
        raise ValueError(f"{_LEVEL_ENV}={raw!r}: must be an XLA optimisation level, 0 to 3")
    return int(raw)


def _leveled(opts: dict) -> dict:
    level = _level_override()
    if not opts or level is None:
        return opts
    return {**opts, "xla_backend_optimization_level": level}


def compiler_options() -> dict:
    """`CPU_OPTIONS` where they apply (CPU backend, a jaxlib that accepts them), else ``{}``."""
    return _leveled(_cpu_options())


@functools.cache
def _cpu_options() -> dict:
    # CPU_OPTIONS where they apply, checked once per process (before any level override).
    if os.environ.get("FDSJAX_XLA_DEFAULTS", "") not in ("", "0"):
        return {}
    try:
        if jax.default_backend() != "cpu":
            return {}
        if not _all_known():
            _probe(CPU_OPTIONS)
    except Exception:  # noqa: BLE001 (an unknown option or an old jax: compile with defaults)
        return {}
    return dict(CPU_OPTIONS)


#: Every option a stage adds to `CPU_OPTIONS` (their keys, with values XLA accepts).
_EXTRA = {**SEARCH_OPTIONS, **CHECK_OPTIONS, **POLISH_OPTIONS, **ASSIGN_OPTIONS}


def _probe(opts: dict) -> None:
    # Compile a trivial program with `opts` (raises where this jaxlib rejects one). Its
    # argument is a host scalar: `jnp.float32(0)` would compile a conversion program too.
    jax.jit(lambda x: jnp.maximum(x, 1), compiler_options=opts).lower(np.float32(0)).compile()


@functools.cache
def _all_known() -> bool:
    # Whether this jaxlib accepts `CPU_OPTIONS` and every stage's extra option at once: one
    # probe instead of one per set of options (each ~30-100 ms of a cold run).
    try:
        _probe({**CPU_OPTIONS, **_EXTRA})
    except Exception:  # noqa: BLE001
        return False
    return True


def _clear() -> None:
    _cpu_options.cache_clear()
    _all_known.cache_clear()


compiler_options.cache_clear = _clear  # re-check (after an env change)


def _with_extra(extra: tuple) -> dict:
    # compiler_options() plus a stage's own extra options, where the base options apply and
    # this jaxlib accepts the extra ones (else the base options alone).
    base = _cpu_options()
    if not base or not extra:
        return _leveled(base)
    if _all_known() and all(k in CPU_OPTIONS or k in _EXTRA for k, _ in extra):
        return _leveled({**base, **dict(extra)})  # accepted: probed with the others
    return _leveled(_accepted(tuple(sorted(base.items())) + extra))


@functools.cache
def _accepted(items: tuple) -> dict:
    opts = dict(items)
    try:
        _probe(opts)
    except Exception:  # noqa: BLE001 (an option this jaxlib does not know)
        return _cpu_options()
    return opts


def _traced(args, kwargs) -> bool:
    # Inside a caller's jit/vmap/grad: JAX accepts compiler options only on a top-level jit.
    try:
        from jax._src.core import trace_state_clean

        if not trace_state_clean():
            return True
    except ImportError:  # pragma: no cover (older/newer jax: the leaves tell)
        pass
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves((args, kwargs)))


class _LazyJit:
    # eqx.filter_jit with `compiler_options()` for top-level calls, built at the first use
    # (not at import: the check compiles, and the backend must not be chosen at import
    # time); a plain eqx.filter_jit when called inside a caller's trace.
    # One jit per set of options (each with its own trace/compile cache): the options are
    # those of the first use, unless FDSJAX_XLA_OPT_LEVEL changes between calls (the test
    # suite's per-test level, tests/conftest.py), which then reaches stages already built.
    def __init__(self, fn, kwargs, options=None):
        self._fn = fn
        self._kwargs = kwargs
        self._extra = tuple(sorted((options or {}).items()))
        self._jits = {}
        self._nested = eqx.filter_jit(fn, **kwargs)
        functools.update_wrapper(self, fn)

    def _get(self):
        opts = _with_extra(self._extra)
        key = tuple(sorted(opts.items()))
        jit = self._jits.get(key)
        if jit is None:
            jit = self._jits.setdefault(key, (
                eqx.filter_jit(self._fn, **self._kwargs, compiler_options=opts)
                if opts else self._nested))
        return jit

    @property
    def xla_options(self) -> dict:
        """The compile options of top-level calls (for a caller that compiles an export)."""
        return _with_extra(self._extra)

    def __call__(self, *args, **kwargs):
        if _traced(args, kwargs):
            return self._nested(*args, **kwargs)
        return self._get()(*args, **kwargs)

    def __getattr__(self, name):  # .lower, ._cached, ...
        if name.startswith("__"):
            raise AttributeError(name)
        return getattr(self._get(), name)


def filter_jit(fn=None, *, options: dict | None = None, **kwargs):
    """`equinox.filter_jit` compiled with `compiler_options()` (decorator, with or without
    keyword arguments for ``filter_jit``); ``options``: extra XLA options of this stage, added
    where `compiler_options()` apply (e.g. `SEARCH_OPTIONS`)."""
    if fn is None:
        return lambda f: _LazyJit(f, kwargs, options)
    return _LazyJit(fn, kwargs, options)


def host_put(x, dtype=None):
    """``jnp.asarray(x, dtype)`` without compiling: a host value (numpy array, Python or numpy
    scalar, list) is converted in numpy and transferred (``jax.device_put``), where
    ``jnp.asarray`` compiles a small program (``jit(convert_element_type)``, ``jit(stage)``)
    for every new shape and dtype, ~10-50 ms each in every cold process. The same dtype and
    values (numpy's float64 -> float32 rounds to nearest even, as XLA's convert does; XLA's
    CPU flush of a float32 subnormal to zero is the one difference); a Python scalar without
    ``dtype`` weakly typed, as there. A JAX array or tracer goes to ``jnp.asarray``."""
    if isinstance(x, (jax.Array, jax.core.Tracer)):
        return jnp.asarray(x, dtype)
    if dtype is None and isinstance(x, (bool, int, float, complex)):
        return jax.device_put(x)  # weakly typed, as jnp.asarray makes it
    a = np.asarray(x) if dtype is None else np.asarray(x, dtype)
    return jax.device_put(a.astype(jax.dtypes.canonicalize_dtype(a.dtype), copy=False))


try:  # jnp's own dtype promotion (weak types kept), the conversion jnp.where's promotion uses
    from jax._src.core import trace_state_clean as _trace_state_clean
    from jax._src.lax.lax import _convert_element_type
except ImportError:  # pragma: no cover (another jax: `where`/`clip` are jnp's)
    _convert_element_type = _trace_state_clean = None


def _inline() -> bool:
    # Inside a trace (jit, vmap, grad, ...) with this jax's internals at hand: the inline forms.
    return _convert_element_type is not None and not _trace_state_clean()


def where(condition, x, y):
    """``jnp.where(condition, x, y)`` (the three-argument form) traced inline: ``jnp.where`` is
    a nested non-inline jit (``pjit[_where]``), which every call adds to its caller's jaxpr and
    lowers as a function of its own; the pair search traced 133 on Experiment 2, the polish 82,
    the refinement 45, and tracing and lowering them cost ~0.1-0.5 CPU-s per cold stage.
    The same program otherwise: ``condition`` made bool (``!= 0``), ``x`` and ``y`` promoted as
    ``jnp`` promotes them (weak types too), all three broadcast (a scalar ``condition`` not),
    then ``lax.select``; the same values, dtype, weak type and gradients. Outside a trace
    (eager) it is ``jnp.where`` itself (one compiled program, not one per primitive)."""
    if not _inline():
        return jnp.where(condition, x, y)
    condition = jnp.asarray(condition)
    if condition.dtype != np.bool_:
        condition = condition != 0
    dtype, weak = jax.dtypes.result_type(x, y, return_weak_type_flag=True)
    x, y = (_convert_element_type(v, dtype, weak) for v in (x, y))
    shape = jnp.broadcast_shapes(x.shape, y.shape, *([condition.shape] if condition.ndim else []))
    if condition.ndim:
        condition = jnp.broadcast_to(condition, shape)
    x, y = jnp.broadcast_to(x, shape), jnp.broadcast_to(y, shape)
    return jax.lax.select(condition, x, y)


def clip(x, lo=None, hi=None):
    """``jnp.clip(x, lo, hi)`` traced inline (``jnp.clip`` is a nested non-inline jit, like
    ``jnp.where``: see `where`): ``jnp.minimum(hi, jnp.maximum(lo, x))``, jnp.clip's own body,
    in its operand order (the same values, NaNs, dtype promotion, weak types and gradients).
    Outside a trace it is ``jnp.clip`` itself."""
    if not _inline():
        return jnp.clip(x, lo, hi)
    if lo is not None:
        x = jnp.maximum(lo, x)
    if hi is not None:
        x = jnp.minimum(hi, x)
    return jnp.asarray(x)
