"""JAX's persistent compilation cache for the command line (compiled stages reused across runs).

The cache lives in a per-user folder: ``$FDSJAX_CACHE_DIR`` if set, else
``$XDG_CACHE_HOME/fdsjax/jax`` (``~/.cache/fdsjax/jax`` when ``XDG_CACHE_HOME`` is unset).
``FDSJAX_NO_CACHE=1`` (or ``fdsjax run --no-cache``) turns it off. XLA keys each entry by the
program, its shapes, the JAX/XLA versions and the device, so a stale entry is never reused.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["cache_dir", "cache_disabled", "enable_compile_cache"]

_FALSE = ("", "0", "false", "no", "off")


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

    Every compiled program is stored, however quick its compilation. Returns the folder, or
    ``None`` when ``FDSJAX_NO_CACHE`` turns the cache off or the folder cannot be created
    (planning then just compiles as usual).
    """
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
    return folder
