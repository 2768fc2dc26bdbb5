"""JAX's persistent compilation cache for the command line (compiled stages reused across runs).

The cache lives in a per-user folder: ``$FDSJAX_CACHE_DIR`` if set, else
``$XDG_CACHE_HOME/fdsjax/jax`` (``~/.cache/fdsjax/jax`` when ``XDG_CACHE_HOME`` is unset).
``FDSJAX_NO_CACHE=1`` (or ``fdsjax run --no-cache``) turns it off. XLA keys each entry by the
program, its shapes, the JAX/XLA versions and the device, so a stale entry is never reused.

XLA's cache alone skips only XLA's compilation: a run still traces every stage to a jaxpr and
lowers it to StableHLO, which for the pair stage is most of the time a cached run spends (about
7 of its 8 s). So, with the cache on, :func:`compile_stage` also keeps each stage's lowered
program (``jax.export``, serialised) under ``stages/`` in the same folder, keyed by the stage,
the structure, shapes and dtypes of its array arguments, its static (non-array) arguments, the
source of every fdsjax module and the JAX/jaxlib/equinox versions. A later run with the same
key deserialises the program instead of tracing it; its compilation then hits XLA's cache.
Any change of the code or of a static setting gives a new key, so a stale program is never run.
"""

from __future__ import annotations

import functools
import hashlib
import os
import pickle
from pathlib import Path

__all__ = ["cache_dir", "cache_disabled", "compile_stage", "enable_compile_cache", "stage_call"]

_FALSE = ("", "0", "false", "no", "off")
# Where compile_stage keeps lowered programs; None: the cache is off (plain lower + compile).
_STAGES: Path | None = None
#: Stages :func:`compile_stage` could not export (name -> error); they compile as usual.
STAGE_ERRORS: dict[str, str] = {}


def cache_disabled() -> bool:
    """True when the environment turns the cache off (``FDSJAX_NO_CACHE`` set, not 0/false)."""
    return os.environ.get("FDSJAX_NO_CACHE", "").strip().lower() not in _FALSE


def cache_dir() -> Path:
    """The per-user cache folder (see the module docstring); not created."""
    explicit = os.environ.get("FDSJAX_CACHE_DIR")
    if explicit:
        return Path(explicit).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base).expanduser() / "fdsjax" / "jax"


def enable_compile_cache(path: str | os.PathLike | None = None) -> Path | None:
    """Turn on JAX's persistent compilation cache in ``path`` (default :func:`cache_dir`).

    Every compiled program is stored, however quick its compilation, and
    :func:`compile_stage` keeps lowered stages there too. Returns the folder, or ``None`` when
    ``FDSJAX_NO_CACHE`` turns the cache off or the folder cannot be created (planning then
    just compiles as usual).
    """
    global _STAGES
    if cache_disabled():
        return None
    folder = Path(path).expanduser() if path is not None else cache_dir()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    import jax

    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    _STAGES = folder / "stages"
    return folder


def disable_stage_cache() -> None:
    """Stop :func:`compile_stage` from reading or writing lowered stages (tests)."""
    global _STAGES
    _STAGES = None


@functools.cache
def _code_version() -> str:
    """A hash of every fdsjax source file and of the versions that shape a lowered program."""
    import equinox
    import jax
    import jaxlib

    h = hashlib.sha256()
    for v in (jax.__version__, jaxlib.__version__, equinox.__version__):
        h.update(v.encode())
    root = Path(__file__).resolve().parent
    for f in sorted(root.rglob("*.py")):
        h.update(str(f.relative_to(root)).encode())
        h.update(f.read_bytes())
    return h.hexdigest()


class _Slot:
    """Placeholder of the ``i``-th array output in a pickled output skeleton."""

    def __init__(self, i: int):
        self.i = i


def _is_key(x) -> bool:
    import jax

    return jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def _stage_key(fn, args, kwargs):
    """The stage cache's entry for ``fn(*args, **kwargs)``: (path, input tree, static part,
    which leaves are PRNG keys, their implementations, the flat array inputs); None where
    the key would not be stable (an object without a stable repr)."""
    import equinox as eqx
    import jax
    import jax.random as jr

    dyn, static = eqx.partition((args, kwargs), eqx.is_array)
    leaves, in_tree = jax.tree_util.tree_flatten(dyn)
    keys = [_is_key(x) for x in leaves]
    impls = [jr.key_impl(x) if k else None for x, k in zip(leaves, keys)]
    flat_in = [jr.key_data(x) if k else x for x, k in zip(leaves, keys)]
    name = f"{getattr(fn, '__module__', '')}.{getattr(fn, '__qualname__', repr(fn))}"
    key_src = repr((
        _code_version(), name, jax.default_backend(), jax.config.jax_enable_x64, str(in_tree),
        [(tuple(x.shape), str(x.dtype)) for x in flat_in], [str(i) for i in impls],
        jax.tree_util.tree_flatten(static),
    ))
    if " at 0x" in key_src:
        return None
    digest = hashlib.sha256(key_src.encode()).hexdigest()[:32]
    return _STAGES / f"{digest}.jaxexport", in_tree, static, keys, impls, flat_in


#: Stage entries read in this process (path -> (exported, skeleton)), so a stage compiled
#: again in the same process (a second `plan()`) reads its file once.
_READ: dict = {}
#: Stages compiled in this process ((path, XLA options) -> the callable `compile_stage`
#: returned): a later `plan()` of the same shapes neither lowers the exported program again
#: nor reads XLA's cache (~1 s of every warm `plan()` of Experiment 2 with the cache on).
_COMPILED: dict = {}


def _load(path):
    # (exported, skeleton) of a stage cache entry, or (None, None) where there is none or it
    # is damaged or foreign (then rebuilt).
    if path in _READ:
        return _READ[path]
    if not path.exists():
        return None, None
    try:
        from jax import export

        blob, skeleton = pickle.loads(path.read_bytes())
        got = export.deserialize(blob), skeleton
    except Exception:  # noqa: BLE001
        return None, None
    _READ[path] = got
    return got


def compile_stage(fn, *args, **kwargs):
    """``fn.lower(*args, **kwargs).compile()`` for an ``eqx.filter_jit`` function, through the
    stage cache when :func:`enable_compile_cache` turned it on.

    Returns a callable taking the same ``(*args, **kwargs)`` (arrays of the same shapes and
    dtypes; the static arguments must be the same as here) and returning ``fn``'s output.
    With the cache on, the lowered program is read from (or written to) the stage cache, so a
    second run with the same key neither traces nor lowers ``fn``. A stage that cannot be
    exported (or a damaged entry) is compiled as usual.
    """
    if _STAGES is None:
        return fn.lower(*args, **kwargs).compile()
    import equinox as eqx
    import jax
    import jax.random as jr
    from jax import export

    got = _stage_key(fn, args, kwargs)
    if got is None:  # an object without a stable repr (a function): no stable key
        return fn.lower(*args, **kwargs).compile()
    path, in_tree, static, keys, impls, flat_in = got
    # The stage's own XLA options (fdsjax._xla.filter_jit), which an export does not carry.
    options = getattr(fn, "xla_options", None) or None
    memo = (path, None if options is None else tuple(sorted(options.items())))
    if memo in _COMPILED:  # compiled before in this process (a later `plan()`)
        return _COMPILED[memo]

    def unflat(xs):
        xs = [jr.wrap_key_data(x, impl=i) if k else x for x, k, i in zip(xs, keys, impls)]
        return eqx.combine(jax.tree_util.tree_unflatten(in_tree, xs), static)

    exported, skeleton = _load(path)
    if exported is None:
        box = {}

        def flat(*xs):
            a, kw = unflat(list(xs))
            out = fn(*a, **kw)
            o_dyn, o_static = eqx.partition(out, eqx.is_array)
            o_leaves, o_tree = jax.tree_util.tree_flatten(o_dyn)
            box["skeleton"] = eqx.combine(
                jax.tree_util.tree_unflatten(o_tree, [_Slot(i) for i in range(len(o_leaves))]),
                o_static, is_leaf=lambda x: isinstance(x, _Slot))
            return o_leaves

        try:
            exported = export.export(jax.jit(flat))(
                *[jax.ShapeDtypeStruct(x.shape, x.dtype) for x in flat_in])
            skeleton = box["skeleton"]
            blob = pickle.dumps((exported.serialize(), skeleton))
        except Exception as e:  # noqa: BLE001  not exportable: compile it the usual way
            name = f"{getattr(fn, '__module__', '')}.{getattr(fn, '__qualname__', repr(fn))}"
            STAGE_ERRORS[name] = f"{type(e).__name__}: {e}"
            return fn.lower(*args, **kwargs).compile()
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f".{os.getpid()}.tmp")
            tmp.write_bytes(blob)
            tmp.replace(path)
        except OSError:
            pass
    compiled = jax.jit(exported.call).lower(*flat_in).compile(options)

    def run(*a, **kw):
        d, _ = eqx.partition((a, kw), eqx.is_array)
        xs = jax.tree_util.tree_leaves(d)
        xs = [jr.key_data(x) if k else x for x, k in zip(xs, keys)]
        out = compiled(*xs)
        return jax.tree_util.tree_map(lambda s: out[s.i] if isinstance(s, _Slot) else s,
                                      skeleton, is_leaf=lambda x: isinstance(x, _Slot))

    _COMPILED[memo] = run
    return run


def stage_call(fn, *args, **kwargs):
    """``fn(*args, **kwargs)`` for an ``eqx.filter_jit`` function called on the host, through
    the stage cache when it is on (:func:`compile_stage`, compiled once per process and key):
    a cached run neither traces nor lowers ``fn`` (`fdsjax._pairs.check_pairs`' route checks:
    ~0.1 CPU-s of every second run). With the cache off, ``fn`` itself (its own jit cache)."""
    if _STAGES is None:
        return fn(*args, **kwargs)
    return compile_stage(fn, *args, **kwargs)(*args, **kwargs)
