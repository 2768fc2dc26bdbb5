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
import dataclasses, json
import jax, jax.numpy as jnp, jax.random as jr, numpy as np
import fdsjax
from fdsjax import ADEA, PairsProblem, solve_pairs
from fdsjax._shard import device_mesh, solve_pairs_seeds, solve_pairs_sharded
assert jax.device_count() == 8, jax.devices()
s = fdsjax.load_scenario("configs/experiment2.toml")
s = s.replace(planner=dataclasses.replace(s.planner, samples=16))
prob = PairsProblem.from_scenario(s)
solver = ADEA(population=10, groups=5)
ref = solve_pairs(prob, solver, key=jr.key(3), generations=3)
sh = solve_pairs_sharded(prob, solver, key=jr.key(3), generations=3, mesh=device_mesh())
out = {"devices_used": len(sh.fitness.sharding.device_set),
       "pairs_equal": bool(np.allclose(ref.fitness, sh.fitness, rtol=1e-6, atol=1e-6)
                           and np.allclose(ref.genes, sh.genes, rtol=1e-6, atol=1e-6))}
keys = jr.split(jr.key(5), 8)
many = solve_pairs_seeds(prob, solver, keys=keys, generations=3)
one = solve_pairs(prob, solver, key=keys[6], generations=3)
out["seeds_equal"] = bool(np.allclose(many.fitness[6], one.fitness, rtol=1e-6, atol=1e-6))
out["seed_devices"] = len(many.fitness.sharding.device_set)
print(json.dumps(out))
"""


@pytest.mark.slow
def test_sharded_equals_unsharded_on_8_cpu_devices():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=8",
               JAX_PLATFORMS="cpu", PYTHONPATH=str(ROOT))
    p = subprocess.run([sys.executable, "-c", SNIPPET], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=900, check=False)
    assert p.returncode == 0, p.stderr[-3000:]
    got = json.loads(p.stdout.strip().splitlines()[-1])
    assert got == {"devices_used": 8, "pairs_equal": True, "seeds_equal": True,
                   "seed_devices": 8}, got
