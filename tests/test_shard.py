"""Sharding the pair axis and the seed axis over 8 virtual CPU devices gives the unsharded
results. In a subprocess: the device-count flag must be set before jax is imported."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

SNIPPET = """
import dataclasses, json, re
import equinox as eqx
import jax, jax.numpy as jnp, jax.random as jr, numpy as np
import fdsjax
from fdsjax import ADEA, PairsProblem, solve_pairs
from fdsjax._shard import SplitSearch, device_mesh, solve_pairs_seeds, solve_pairs_sharded
assert jax.device_count() == 8, jax.devices()

def same(a, b):
    # Every leaf bit for bit but the device-side report's floats (fitness, range cost,
    # clearance, ...: XLA may round a pair's report differently in a batch of another size),
    # those to float32 rounding.
    rep = lambda x: eqx.tree_at(lambda q: (q.report, q.fitness), x, (None, None))
    floats = lambda x: (x.report, x.fitness)
    return (all(np.array_equal(x, y) for x, y in zip(jax.tree_util.tree_leaves(rep(a)),
                                                     jax.tree_util.tree_leaves(rep(b))))
            and all(np.array_equal(x, y) if x.dtype == bool else
                    np.allclose(x, y, rtol=1e-6, atol=1e-5)
                    for x, y in zip(jax.tree_util.tree_leaves(floats(a)),
                                    jax.tree_util.tree_leaves(floats(b)))))

s = fdsjax.load_scenario("configs/experiment2.toml")
s = s.replace(planner=dataclasses.replace(s.planner, samples=16))
prob = PairsProblem.from_scenario(s)
solver = ADEA(population=10, groups=5)
ref = solve_pairs(prob, solver, key=jr.key(3), generations=3)
# The collective-free split (what plan() runs) over 3 devices (64 slots padded to 66),
# AOT-compiled so its optimised HLO can be read.
aot = lambda fn, *a: fn.lower(*a).compile()
sp = SplitSearch(prob, solver, key=jr.key(3), generations=3, mesh=device_mesh(jax.devices()[:3]),
                 compile=aot)
hlo = sp._search.compiled.as_text()
out = {"collectives": sum(len(re.findall(k, hlo)) for k in (
           "all-reduce", "all-gather", "collective-permute", "all-to-all", "reduce-scatter")),
       "three_equal": same(ref, sp(prob, solver, key=jr.key(3), generations=3))}
# Domain growth (the demo's 9 pairs, every pair re-searched in every rung: 27 rung searches in
# 3 stages of the loop's 9 slots): chosen on the host between calls as solve_pairs' loop
# chooses them, over 3 devices (9 slots padded to 9, the rung searches to 27).
d = fdsjax.load_scenario("configs/demo.toml")
d = d.replace(planner=dataclasses.replace(d.planner, samples=16))
dprob = dataclasses.replace(PairsProblem.from_scenario(d), growth_batch=9)
dref = solve_pairs(dprob, solver, key=jr.key(1), generations=3)
out["grown"] = int(np.sum(np.asarray(dref.rung) > 0))
out["growth_equal"] = same(dref, solve_pairs_sharded(dprob, solver, key=jr.key(1), generations=3,
                                                     mesh=device_mesh(jax.devices()[:3])))
keys = jr.split(jr.key(5), 8)
many = solve_pairs_seeds(prob, solver, keys=keys, generations=3)
one = solve_pairs(prob, solver, key=keys[6], generations=3)
out["seeds_equal"] = bool(np.allclose(many.fitness[6], one.fitness, rtol=1e-6, atol=1e-6))
out["seed_devices"] = len(many.fitness.sharding.device_set)
# plan() splits its pair search over every device, at most one per 4 searched pairs (8 of 8
# here): the same plan as on one device: assignment, objective and every pair's genes, route,
# length and the DE's own best fitness per generation (`history`) bit for bit.
from fdsjax._shard import pair_mesh
out["mesh"] = [pair_mesh(64).devices.size, pair_mesh(9).devices.size, pair_mesh(7)]
small = s.replace(planner=dataclasses.replace(s.planner, population=10, groups=5, generations=3))
a = fdsjax.plan(small, devices=jax.devices()[:1])
b = fdsjax.plan(small)
out["plan_equal"] = bool(
    np.array_equal(a.perm, b.perm) and float(a.assignment.total) == float(b.assignment.total)
    and same(a.pairs, b.pairs))
print(json.dumps(out))
"""


@pytest.mark.slow
def test_sharded_equals_unsharded_on_8_cpu_devices():
    # The users' compile options (not the suite's FDSJAX_XLA_OPT_LEVEL, tests/conftest.py):
    # the plan's bit-for-bit equality across the split and the unsplit program is the users'.
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=8",
               JAX_PLATFORMS="cpu", PYTHONPATH=str(ROOT), FDSJAX_XLA_OPT_LEVEL="")
    p = subprocess.run([sys.executable, "-c", SNIPPET], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=1200, check=False)
    assert p.returncode == 0, p.stderr[-3000:]
    got = json.loads(p.stdout.strip().splitlines()[-1])
    assert got == {"collectives": 0, "three_equal": True, "grown": got["grown"],
                   "growth_equal": True, "seeds_equal": True, "seed_devices": 8,
                   "mesh": [8, 2, None], "plan_equal": True}, got
    assert got["grown"] > 0, got  # the growth path ran


CPU_SNIPPET = """
import json, sys
from fdsjax.cli import _cpu_devices
n = _cpu_devices(int(sys.argv[1]) if len(sys.argv) > 1 else None)
import jax
print(json.dumps([n, jax.device_count()]))
"""


@pytest.mark.parametrize("argv, env, want", [
    # default: one device per usable core, at most CPU_DEVICES_MAX (the split is on)
    ([], {}, [min(len(os.sched_getaffinity(0)), 4)] * 2),
    (["3"], {}, [3, 3]),  # --cpu-devices 3
    ([], {"FDSJAX_CPU_DEVICES": "2"}, [2, 2]),
    ([], {"FDSJAX_CPU_DEVICES": "1"}, [1, 1]),
    # The user's own flag wins: nothing set.
    (["3"], {"XLA_FLAGS": "--xla_force_host_platform_device_count=4"}, [None, 4]),
])
def test_cli_cpu_devices(argv, env, want):
    """`fdsjax run` sets the CPU device count before JAX starts (no JAX program runs here)."""
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "FDSJAX_CPU_DEVICES")
           } | env | {"JAX_PLATFORMS": "cpu", "PYTHONPATH": str(ROOT)}
    p = subprocess.run([sys.executable, "-c", CPU_SNIPPET, *argv], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=300, check=False)
    assert p.returncode == 0, p.stderr[-3000:]
    assert json.loads(p.stdout.strip().splitlines()[-1]) == want


def test_cli_cpu_devices_bad_values(tmp_path, capsys, monkeypatch):
    """A count below 1 or a non-integer is bad input (exit 2), named, before any work."""
    from fdsjax.cli import main

    assert main(["run", "--out", str(tmp_path / "o"), "--cpu-devices", "0"]) == 2
    assert "--cpu-devices: must be >= 1, got 0" in capsys.readouterr().err
    monkeypatch.setenv("FDSJAX_CPU_DEVICES", "two")
    assert main(["run", "--out", str(tmp_path / "o"), "--cpu-devices", "-1"]) == 2
    assert "must be >= 1, got -1" in capsys.readouterr().err
    from fdsjax.cli import _cpu_devices

    with pytest.raises(ValueError, match="FDSJAX_CPU_DEVICES: must be an integer, got 'two'"):
        _cpu_devices(None)
    assert not (tmp_path / "o").exists()
