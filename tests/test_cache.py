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
from fdsjax._cache import STAGE_ERRORS, compile_stage, enable_compile_cache, stage_shapes
enable_compile_cache()
traced = []

class M(eqx.Module):
    a: jax.Array
    k: int = eqx.field(static=True)

@eqx.filter_jit
def f(m, key, n: int, flag: bool):
    traced.append(1)
    x = m.a * m.k + jr.normal(key, m.a.shape) + n
    return {"x": x if flag else -x, "n": n, "m": M(x.sum(), m.k)}

args = (M(jnp.arange(3.0), 2), jr.key(0), 5, True)
shapes = stage_shapes(f, *args)  # None before the entry exists; no trace either way
c = compile_stage(f, *args)
out = c(*args)
n_traced = len(traced)
ref = f(*args)
got = stage_shapes(f, *args)
want = eqx.filter_eval_shape(f, *args)  # by tracing, as plan() does without the entry
print(json.dumps({"traced": n_traced, "errors": STAGE_ERRORS, "n": out["n"], "k": out["m"].k,
                  "same": bool((out["x"] == ref["x"]).all() and out["m"].a == ref["m"].a),
                  "shapes_before": None if shapes is None else str(shapes),
                  "shapes": str(got) == str(want) and got["n"] == 5 and got["m"].k == 2}))
"""


def test_stage_cache_skips_tracing_on_a_second_run(tmp_path):
    """`compile_stage` exports a stage's lowered program; a second process with the same
    arguments runs it without tracing the function, with the same results (arrays, static
    outputs, a PRNG key argument)."""
    env = {k: v for k, v in os.environ.items() if k not in ("FDSJAX_NO_CACHE", "FDSJAX_CACHE_DIR")}
    env.update(XDG_CACHE_HOME=str(tmp_path / "xdg"), PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu")

    def run():
        out = subprocess.run([sys.executable, "-c", STAGE_SNIPPET], env=env, capture_output=True,
                             text=True, check=True, timeout=300)
        return json.loads(out.stdout.strip().splitlines()[-1])

    first = run()
    assert first["errors"] == {} and first["same"] and first["n"] == 5 and first["k"] == 2
    assert first["traced"] == 1  # traced to export it
    assert first["shapes_before"] is None and first["shapes"]  # stage_shapes: from the entry
    stages = list((tmp_path / "xdg" / "fdsjax" / "jax" / "stages").iterdir())
    assert len(stages) == 1
    second = run()
    assert second["same"] and second["n"] == 5 and second["k"] == 2
    assert second["traced"] == 0  # read from the stage cache: never traced
    assert second["shapes_before"] is not None and second["shapes"]


def test_compile_ahead_is_used_and_gives_the_same_plan(monkeypatch):
    """With ``FDSJAX_COMPILE_AHEAD=1`` `plan()` compiles the polish, assignment and check
    stages in the background (`_plan._Ahead`) and uses those programs (``compile_ahead_s`` in
    their timing), with the same plan as compiling each stage when it is needed (the
    default)."""
    import tomllib

    from test_cli import TINY

    from fdsjax import Scenario, plan, plan_document

    scen = Scenario.from_dict(tomllib.loads(TINY.format(range0=500)))
    assert scen.planner.gradient_polish
    monkeypatch.setenv("FDSJAX_COMPILE_AHEAD", "1")
    timing: dict = {}
    ahead = plan_document(plan(scen, timing=timing), scen)
    assert ({k for k, v in timing["stages"].items() if "compile_ahead_s" in v}
            == {"polish", "assignment", "checks"})
    monkeypatch.delenv("FDSJAX_COMPILE_AHEAD")  # the default: off
    timing = {}
    now = plan_document(plan(scen, timing=timing), scen)
    assert not any("compile_ahead_s" in v for v in timing["stages"].values())
    ahead.pop("timing"), now.pop("timing")
    assert ahead == now


def test_compile_ahead_falls_back_on_other_inputs():
    """A background program is used only for the function and input signature it was
    compiled for; anything else (other shapes, other static values, a failed build) is
    compiled when asked, with its own result."""
    import equinox as eqx
    import numpy as np

    from fdsjax._plan import _Ahead

    @eqx.filter_jit
    def f(x, k: int):
        return x * k

    def boom():
        raise RuntimeError("no stand-in")

    ahead = _Ahead([("f", lambda: (f, (np.zeros(3, np.float32), 2), {})), ("g", boom)])
    # Other shape: compiled anew (and the right result).
    assert np.asarray(_Ahead.get(ahead, "f", f, (np.ones(4, np.float32), 2), {})(
        np.ones(4, np.float32), 2)).tolist() == [2.0] * 4
    assert "f" not in ahead.seconds
    ahead = _Ahead([("f", lambda: (f, (np.zeros(3, np.float32), 2), {}))])
    # Another static value: compiled anew.
    assert np.asarray(_Ahead.get(ahead, "f", f, (np.ones(3, np.float32), 3), {})(
        np.ones(3, np.float32), 3)).tolist() == [3.0] * 3
    assert "f" not in ahead.seconds
    ahead = _Ahead([("f", lambda: (f, (np.zeros(3, np.float32), 2), {})), ("g", boom)])
    x = np.arange(3, dtype=np.float32)
    assert np.asarray(_Ahead.get(ahead, "f", f, (x, 2), {})(x, 2)).tolist() == [0.0, 2.0, 4.0]
    assert "f" in ahead.seconds  # the same signature: the background program
    assert np.asarray(_Ahead.get(ahead, "g", f, (x, 2), {})(x, 2)).tolist() == [0.0, 2.0, 4.0]
    assert "g" not in ahead.seconds
    assert _Ahead.get(None, "f", f, (x, 2), {})(x, 2).shape == (3,)


def test_compile_ahead_cancel_skips_the_jobs_not_started():
    """After `cancel` (plan() raised or was interrupted) the thread starts no further job,
    so the process does not wait for every queued stage's compilation before it ends; a
    cancelled stage is compiled when asked, as without the thread."""
    import threading

    import equinox as eqx
    import numpy as np

    from fdsjax._plan import _Ahead

    @eqx.filter_jit
    def f(x, k: int):
        return x * k

    gate, built = threading.Event(), []

    def first():
        gate.wait(30)
        built.append("a")
        return f, (np.zeros(2, np.float32), 1), {}

    def second():
        built.append("b")
        return f, (np.zeros(2, np.float32), 2), {}

    ahead = _Ahead([("a", first), ("b", second)], warm=[lambda: built.append("warm")])
    ahead.cancel()
    gate.set()
    ahead._thread.join(30)
    assert not ahead._thread.is_alive()
    assert "b" not in built and "warm" not in built
    x = np.ones(2, np.float32)
    assert np.asarray(_Ahead.get(ahead, "b", f, (x, 2), {})(x, 2)).tolist() == [2.0, 2.0]
    assert "b" not in ahead.seconds
