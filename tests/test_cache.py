"""The persistent compilation cache of `fdsjax run`: where it lives, that it is written and
reused, and that the flag and the environment variable turn it off. Each check runs in a
subprocess with its own temporary cache folder (never the user's)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from fdsjax.cli import _parser

ROOT = Path(__file__).resolve().parents[1]

SNIPPET = """
import json, time
from fdsjax._cache import enable_compile_cache
folder = enable_compile_cache()
import jax, jax.numpy as jnp
f = jax.jit(lambda x: jnp.sin(x) @ jnp.cos(x).T + 1)
t0 = time.perf_counter()
f.lower(jnp.ones((64, 64))).compile()
print(json.dumps({"folder": None if folder is None else str(folder),
                  "compile_s": time.perf_counter() - t0}))
"""


def _run(env_extra: dict, tmp_path: Path) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("FDSJAX_NO_CACHE", "FDSJAX_CACHE_DIR")}
    env.update(XDG_CACHE_HOME=str(tmp_path / "xdg"), PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu")
    env.update(env_extra)
    out = subprocess.run([sys.executable, "-c", SNIPPET], env=env, capture_output=True,
                         text=True, check=True, timeout=300)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_cache_in_xdg_folder_written_and_reused(tmp_path):
    first = _run({}, tmp_path)
    folder = tmp_path / "xdg" / "fdsjax" / "jax"
    assert first["folder"] == str(folder)
    entries = sorted(p.name for p in folder.iterdir())
    assert entries, "nothing was written to the cache"
    _run({}, tmp_path)
    assert sorted(p.name for p in folder.iterdir()) == entries  # reused, not rewritten


def test_env_var_turns_cache_off(tmp_path):
    got = _run({"FDSJAX_NO_CACHE": "1"}, tmp_path)
    assert got["folder"] is None
    assert not (tmp_path / "xdg").exists()


def test_explicit_cache_dir(tmp_path):
    got = _run({"FDSJAX_CACHE_DIR": str(tmp_path / "mine")}, tmp_path)
    assert got["folder"] == str(tmp_path / "mine")
    assert any((tmp_path / "mine").iterdir())


def test_no_cache_flag_parses():
    args = _parser().parse_args(["run", "--out", "x", "--no-cache"])
    assert args.no_cache
    assert not _parser().parse_args(["run", "--out", "x"]).no_cache


STAGE_SNIPPET = """
import json, sys
import equinox as eqx, jax, jax.numpy as jnp, jax.random as jr
from fdsjax._cache import STAGE_ERRORS, compile_stage, enable_compile_cache, stage_call
enable_compile_cache()
traced = []
traced_g = []

@eqx.filter_jit
def g(x):
    traced_g.append(1)
    return x * 2

class M(eqx.Module):
    a: jax.Array
    k: int = eqx.field(static=True)

@eqx.filter_jit
def f(m, key, n: int, flag: bool):
    traced.append(1)
    x = m.a * m.k + jr.normal(key, m.a.shape) + n
    return {"x": x if flag else -x, "n": n, "m": M(x.sum(), m.k)}

args = (M(jnp.arange(3.0), 2), jr.key(0), 5, True)
c = compile_stage(f, *args)
out = c(*args)
n_traced = len(traced)
# Compiled once per process: the same shapes and statics give the same compiled stage.
reused = compile_stage(f, *args) is c and compile_stage(f, args[0], args[1], 6, True) is not c
ref = f(*args)
# stage_call: a host call through the stage cache (check_pairs' route checks), memoised.
ys = [stage_call(g, jnp.arange(3.0)) for _ in range(2)]
print(json.dumps({"traced": n_traced, "traced_g": len(traced_g),
                  "g_ok": all(bool((y == 2 * jnp.arange(3.0)).all()) for y in ys), "errors": STAGE_ERRORS, "n": out["n"], "k": out["m"].k,
                  "reused": reused,
                  "same": bool((out["x"] == ref["x"]).all() and out["m"].a == ref["m"].a)}))
"""


def test_stage_cache_skips_tracing_on_a_second_run(tmp_path):
    """`compile_stage` exports a stage's lowered program; a second process with the same
    arguments runs it without tracing the function, with the same results (arrays, static
    outputs, a PRNG key argument); within a process a stage is compiled once."""
    env = {k: v for k, v in os.environ.items() if k not in ("FDSJAX_NO_CACHE", "FDSJAX_CACHE_DIR")}
    env.update(XDG_CACHE_HOME=str(tmp_path / "xdg"), PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu")

    def run():
        out = subprocess.run([sys.executable, "-c", STAGE_SNIPPET], env=env, capture_output=True,
                             text=True, check=True, timeout=300)
        return json.loads(out.stdout.strip().splitlines()[-1])

    first = run()
    assert first["errors"] == {} and first["same"] and first["n"] == 5 and first["k"] == 2
    assert first["traced"] == 1  # traced to export it
    assert first["traced_g"] == 1 and first["g_ok"]  # stage_call: exported once, then memoised
    assert first["reused"]  # a second compile_stage in the process: the first's callable
    stages = list((tmp_path / "xdg" / "fdsjax" / "jax" / "stages").iterdir())
    assert len(stages) == 3  # n = 5, the n = 6 variant and g
    second = run()
    assert second["same"] and second["n"] == 5 and second["k"] == 2
    assert second["traced"] == 0  # read from the stage cache: never traced
    assert second["traced_g"] == 0 and second["g_ok"]
