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
import equinox as eqx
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
# plan() splits its pair search over every device that divides the UAV count (8 of 8 here):
# the same plan as on one device: assignment, objective and every pair's genes, fitness and
# route bit for bit. (The device-side report's float32 clearance may differ by rounding: the
# split program fuses differently; the plan's own clearances are float64 on the host. So may
# the DE's own best fitness per generation, `history`: the search sums its ~100 terms per
# individual in one float32 product, a few ulps apart between the two programs.)
from fdsjax._shard import pair_mesh
out["mesh"] = [pair_mesh(8).devices.size, pair_mesh(12).devices.size, pair_mesh(11)]
small = s.replace(planner=dataclasses.replace(s.planner, population=10, groups=5, generations=3))
a = fdsjax.plan(small, devices=jax.devices()[:1])
b = fdsjax.plan(small)
out["plan_equal"] = bool(
    np.array_equal(a.perm, b.perm) and float(a.assignment.total) == float(b.assignment.total)
    and all(np.array_equal(getattr(a.pairs, f), getattr(b.pairs, f))
            for f in ("genes", "fitness", "feasible", "length", "trajectory"))
    and np.allclose(a.pairs.history, b.pairs.history, rtol=1e-5, atol=1e-5)
    and all(np.allclose(x, y, rtol=1e-6, atol=1e-5) for x, y in
            zip(jax.tree_util.tree_leaves(eqx.tree_at(lambda p: p.history, a.pairs, 0.0)),
                jax.tree_util.tree_leaves(eqx.tree_at(lambda p: p.history, b.pairs, 0.0)))))
print(json.dumps(out))
"""


@pytest.mark.slow
def test_sharded_equals_unsharded_on_8_cpu_devices():
    # The users' compile options (not the suite's FDSJAX_XLA_OPT_LEVEL, tests/conftest.py):
    # the plan's bit-for-bit equality across the split and the unsplit program is the users'.
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=8",
               JAX_PLATFORMS="cpu", PYTHONPATH=str(ROOT), FDSJAX_XLA_OPT_LEVEL="")
    p = subprocess.run([sys.executable, "-c", SNIPPET], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=900, check=False)
    assert p.returncode == 0, p.stderr[-3000:]
    got = json.loads(p.stdout.strip().splitlines()[-1])
    assert got == {"devices_used": 8, "pairs_equal": True, "seeds_equal": True,
                   "seed_devices": 8, "mesh": [8, 6, None], "plan_equal": True}, got


CPU_SNIPPET = """
import json, sys
from fdsjax.cli import _cpu_devices
n = _cpu_devices(int(sys.argv[1]) if len(sys.argv) > 1 else None)
import jax
print(json.dumps([n, jax.device_count()]))
"""


@pytest.mark.parametrize("argv, env, want", [
    ([], {}, [None, 1]),  # default: JAX's one CPU device, no split (the split is opt-in)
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
